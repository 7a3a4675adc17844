//! `shellmarch_gpu::walk_emu` (the compute walk emulated on the CPU in f32) against the compute
//! walk itself on lavapipe: the same segments with bitwise equal t's, so the emulation can stand
//! in for lavapipe in diagnosis (issue 5: at 10 M elements the two agree on every one of the
//! 1,048,576 rays of the traversal bench). Lavapipe only (its LLVM does not contract products into
//! FMAs; a GPU that does, e.g. the H100, differs by ulps): elsewhere a visible `SKIP`, and without
//! a device too, unless `SHELLMARCH_REQUIRE_GPU=1`.

use std::collections::BTreeMap;

use shellmarch_generate::{lander, LanderParams, Partition};
use shellmarch_gpu::traverse::{GpuShell, Rays, Traversal, TraverseParams, Traverser};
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
        shells.push(GpuShell::from_layout(&ctx, &layout, c.id).unwrap());
        layouts.push(layout);
    }
    let rays = Rays::from_fn(g.eye, cam.width, cam.height, |x, y| g.dir(x, y));
    let (segs, _) = Traverser::with(&ctx, Traversal::ComputeBvh)
        .unwrap()
        .run(&ctx, &shells, &rays, &TraverseParams::default())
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
        let d = rays.dirs[3 * p as usize..3 * p as usize + 3].to_vec();
        for (c, w) in walkers.iter().enumerate() {
            for s in w.trace([d[0], d[1], d[2]]) {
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
