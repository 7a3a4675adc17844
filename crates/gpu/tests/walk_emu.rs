//! `shellmarch_gpu::walk_emu` (the compute walk emulated on the CPU in f32) against the compute
//! walk itself on lavapipe: the same segments with bitwise equal t's, so the emulation can stand
//! in for lavapipe in diagnosis (issue 5: at 10 M elements the two agree on every one of the
//! 1,048,576 rays of the traversal bench). Lavapipe only (its LLVM does not contract products into
//! FMAs; a GPU that does, e.g. the H100, differs by ulps): elsewhere a visible `SKIP`, and without
//! a device too, unless `SHELLMARCH_REQUIRE_GPU=1`.

use std::collections::BTreeMap;

use shellmarch_generate::{lander, LanderParams, Partition};
use shellmarch_gpu::traverse::{GpuShell, Traversal, TraverseParams, Traverser};
use shellmarch_gpu::walk_emu::{Fma, Walker};
use shellmarch_mesh::GpuFrame;
use shellmarch_render::camera::Camera;
use shellmarch_shell_bvh::ShellBvh;

#[test]
fn emulated_walk_equals_the_compute_walk_on_lavapipe() {
    let test = "emulated_walk_equals_the_compute_walk_on_lavapipe";
    let Some(ctx) = shellmarch_testkit::gpu(test, &[]) else {
        return;
    };
    let f = ctx.features();
    let name = format!("{} {}", f.device_name, f.driver_name).to_ascii_lowercase();
    if !(name.contains("llvmpipe") || name.contains("lavapipe")) {
        // Not a missing feature: the comparison is with lavapipe's own f32 arithmetic.
        return shellmarch_testkit::skip_not_applicable(
            test,
            &f.device_name,
            "not lavapipe (FMA contraction differs, so bitwise equality is not expected)",
        );
    }
    let mesh = lander(&LanderParams {
        elements: 20_000,
        clusters: 4,
        partition: Partition::Interleaved,
        seed: 3,
    })
    .unwrap();
    let b = mesh.bounds().unwrap();
    let qe = GpuFrame::quantum_exp_for_extent((b[3] - b[0]).max(b[4] - b[1]).max(b[5] - b[2]));
    let cam = Camera::framing(&b, 64, 48);
    let g = cam.basis();
    let mut shells = Vec::new();
    let mut layouts = Vec::new();
    for c in &mesh.clusters {
        let topo = shellmarch_topology::build(c).unwrap();
        let tris: Vec<[u32; 3]> = topo.shell.tris.iter().map(|t| t.v).collect();
        let bvh = ShellBvh::build(&c.positions, &tris);
        let frame = GpuFrame::for_cluster(&c.bounds().unwrap(), qe);
        let layout = GpuShell::layout(&bvh, c, &topo, &frame);
        shells.push(GpuShell::from_layout(ctx, &layout, c.id).unwrap());
        layouts.push(layout);
    }
    let rays = g.gpu_rays();
    let (segs, _) = Traverser::with(ctx, Traversal::ComputeBvh)
        .unwrap()
        .run(ctx, &shells, &rays, &TraverseParams::default())
        .unwrap();
    let mut gpu: BTreeMap<(u32, u32), Vec<(u32, u32)>> = BTreeMap::new();
    for s in &segs {
        gpu.entry((s.pixel, s.cluster))
            .or_default()
            .push((s.t_in.to_bits(), s.t_exit.to_bits()));
    }
    let mut emu: BTreeMap<(u32, u32), Vec<(u32, u32)>> = BTreeMap::new();
    let walkers: Vec<Walker> = layouts
        .iter()
        .map(|l| Walker::new(l, g.eye, Fma::None))
        .collect();
    for p in 0..cam.width * cam.height {
        // The shaders' own f32 direction (RayCamera::dir is pixel_dir bit for bit on lavapipe).
        let d = rays.dir_at(p);
        for (c, w) in walkers.iter().enumerate() {
            for s in w.trace(d) {
                emu.entry((p, c as u32))
                    .or_default()
                    .push((s.t_in.to_bits(), s.t_exit.to_bits()));
            }
        }
    }
    assert!(
        segs.len() > 4000,
        "too few segments to mean anything: {}",
        segs.len()
    );
    let differing: Vec<_> = gpu
        .keys()
        .chain(emu.keys())
        .filter(|k| gpu.get(k) != emu.get(k))
        .take(5)
        .map(|k| (k, gpu.get(k), emu.get(k)))
        .collect();
    assert!(
        differing.is_empty(),
        "GPU vs emulation (t bits): {differing:?}"
    );
}

/// The shaders' pixel rule (`pixel_dir` of `shaders/shared.wgsl`, run by the `ray_dirs` probe of
/// `traverse_bvh.wgsl`) against its host twin `RayCamera::dir`, bit for bit, on lavapipe (which
/// rounds +, ·, / and sqrt correctly; the shader blocks FMA contraction itself). Elsewhere the
/// two may differ by the device's division and square-root rounding (Vulkan allows 2.5 and
/// 3 ulp): a visible `SKIP`. Also checks the rays against the f64 rule within the bound of
/// `shellmarch_gpu::rays`' own test (4 f32 ulps of a unit vector).
#[test]
fn shader_pixel_rule_equals_the_host_twin_on_lavapipe() {
    let test = "shader_pixel_rule_equals_the_host_twin_on_lavapipe";
    let Some(ctx) = shellmarch_testkit::gpu(test, &[]) else {
        return;
    };
    let f = ctx.features();
    let name = format!("{} {}", f.device_name, f.driver_name).to_ascii_lowercase();
    if !(name.contains("llvmpipe") || name.contains("lavapipe")) {
        return shellmarch_testkit::skip_not_applicable(
            test,
            &f.device_name,
            "not lavapipe (division and square root need not be correctly rounded)",
        );
    }
    // An off-centre camera, odd width, with pixels in the planes of the axes.
    let cam = Camera {
        eye: [0.3, -7.0, 2.5],
        target: [1.0, 0.5, -0.25],
        up: [0.0, 0.0, 1.0],
        fovy_deg: 47.0,
        width: 97,
        height: 61,
    };
    let g = cam.basis();
    let rays = g.gpu_rays();
    let n = rays.len() as u32;
    let words = shellmarch_vk::spirv_words(shellmarch_gpu::shaders::TRAVERSE_BVH);
    let pipe = ctx
        .compute_pipeline(&words, "ray_dirs", 8, 80)
        .expect("probe pipeline");
    let camera = ctx.upload(&[rays.camera][..]).unwrap();
    let out = ctx.alloc(12 * n as u64).unwrap();
    let dummy = ctx.alloc(64).unwrap();
    let mut push = [0u32; 20];
    push[0] = rays.width;
    push[1] = rays.height;
    push[2] = n;
    ctx.dispatch(
        &pipe,
        &[
            &dummy, &dummy, &camera, &out, &dummy, &dummy, &dummy, &dummy,
        ],
        bytemuck::cast_slice(&push),
        ctx.groups_for(n as u64, 64),
        "ray_dirs",
    )
    .unwrap();
    let got: Vec<u32> = ctx.download(&out).unwrap();
    let mut worst = 0f64;
    for p in 0..n {
        let want = rays.dir_at(p);
        let gpu: [f32; 3] = std::array::from_fn(|k| f32::from_bits(got[3 * p as usize + k]));
        assert_eq!(
            gpu.map(f32::to_bits),
            want.map(f32::to_bits),
            "pixel {p}: shader {gpu:?}, host {want:?}"
        );
        let d64 = g.dir(p % cam.width, p / cam.width);
        for k in 0..3 {
            worst = worst.max((gpu[k] as f64 - d64[k]).abs());
        }
    }
    // 4 f32 ulps of 1: the f32 rule's bound (see shellmarch_gpu::rays).
    assert!(worst <= 4.0 * f32::EPSILON as f64, "vs f64 rule: {worst:e}");
    shellmarch_testkit::assert_no_validation_errors();
}
