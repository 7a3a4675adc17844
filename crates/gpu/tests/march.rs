//! GPU element marcher (`shaders/march.wgsl`) against the analytic chord and the CPU marcher.
//!
//! Segments are made on the CPU by the renderer's f64 traversal (`shellmarch_shell_bvh::traverse`:
//! the entry's shell triangle, its `rec` and `face`), then marched by both
//! `MarchCluster::march_shell` (f64) and the GPU (f32).
//!
//! Both marchers work from the XOR-compacted records only: each scene's cluster has its element
//! arrays **cleared** once topology and compaction are built, before anything is marched or
//! uploaded.
//!
//! Convention of `crates/vk/tests/gpu.rs`: without a Vulkan device each test prints
//! `SKIP <test>: <reason>` to stderr and passes, unless `SHELLMARCH_REQUIRE_GPU=1`.
//!
//! (Over 800 lines: one test binary for the GPU marcher, whose cases share the scene builders,
//! the CPU reference marching and the comparison helpers.)

use std::sync::OnceLock;

use shellmarch_generate::{hard_case, lander, LanderParams, Partition};
use shellmarch_gpu::march::{
    lost, GpuCamera, GpuCluster, GpuMarchParams, MarchOutput, Marcher, MAX_TF_POINTS,
};
use shellmarch_gpu::GpuSegment;
use shellmarch_march::compact::{compact, Compacted};
use shellmarch_march::{
    MarchCluster, MarchParams, Mode, RayFrame, SegmentResult, TransferFunction,
};
use shellmarch_mesh::{Association, Cluster, ElemType, GpuFrame, Mesh};
use shellmarch_shell_bvh::traverse::{steps, ShellView, Step, TraversalRay, TraverseOptions};
use shellmarch_shell_bvh::ShellBvh;
use shellmarch_topology::Topology;
use shellmarch_vk::Context;

// ---------------------------------------------------------------------------------------------
// Device and skips

/// The shared device (shellmarch-testkit) and the march pipeline built once on it.
fn shared() -> &'static Result<(&'static Context, Marcher), String> {
    static CTX: OnceLock<Result<(&'static Context, Marcher), String>> = OnceLock::new();
    CTX.get_or_init(|| {
        let ctx = shellmarch_testkit::context().map_err(str::to_string)?;
        log(format!(
            "device: {} (software: {})",
            ctx.features().device_name,
            ctx.features().is_software
        ));
        // The device exists: a pipeline that does not build is a failure, not a skip.
        let m = Marcher::new(ctx).unwrap_or_else(|e| panic!("march pipeline: {e}"));
        Ok((ctx, m))
    })
}

fn gpu(test: &str) -> Option<(&'static Context, &'static Marcher)> {
    match shared() {
        Ok((c, m)) => Some((c, m)),
        Err(e) => {
            shellmarch_testkit::skip_no_device(test, e);
            None
        }
    }
}

fn log(msg: String) {
    use std::io::Write as _;
    let _ = writeln!(std::io::stderr(), "{msg}");
}

// ---------------------------------------------------------------------------------------------
// Camera: the renderer's own pinhole (crates/render/src/camera.rs), so the GPU marcher is tested
// on exactly the rays `shellmarch render` makes.

#[derive(Clone, Copy)]
struct Pinhole {
    eye: [f64; 3],
    gen: shellmarch_render::camera::RayGen,
    w: u32,
    h: u32,
}

impl Pinhole {
    fn from(cam: shellmarch_render::camera::Camera) -> Self {
        Pinhole {
            eye: cam.eye,
            gen: cam.basis(),
            w: cam.width,
            h: cam.height,
        }
    }
    fn new(eye: [f64; 3], target: [f64; 3], up: [f64; 3], fovy_deg: f64, w: u32, h: u32) -> Self {
        Self::from(shellmarch_render::camera::Camera {
            eye,
            target,
            up,
            fovy_deg,
            width: w,
            height: h,
        })
    }
    /// `Camera::framing`: bounds seen from (1, −1.5, 0.75), z up, fovy 35°.
    fn framing(b: &[f64; 6], w: u32, h: u32) -> Self {
        Self::from(shellmarch_render::camera::Camera::framing(b, w, h))
    }
    /// The direction the shaders generate for pixel (i, j) (`pixel_dir`, f32), widened: the CPU
    /// reference marches the same ray as the GPU, so the comparison isolates the marchers'
    /// arithmetic (the f32 pinhole rule itself differs from the f64 one by ~1e-7 in direction,
    /// enough to move a volume sample across a segment end at these step sizes).
    fn dir(&self, i: u32, j: u32) -> [f64; 3] {
        let d = self.gen.gpu_rays().dir(i, j);
        [d[0] as f64, d[1] as f64, d[2] as f64]
    }
    fn gpu(&self) -> GpuCamera {
        self.gen.gpu_rays()
    }
}

// ---------------------------------------------------------------------------------------------
// Scene: one cluster with topology, shell BVH, scalar, GPU frame.

struct Scene {
    /// Element arrays cleared (positions, global ids, id only).
    cluster: Cluster,
    topo: Topology,
    compact: Compacted,
    bvh: ShellBvh,
    scalar: Vec<f64>,
    association: Association,
    bounds: [f64; 6],
    frame: GpuFrame,
}

impl Scene {
    fn new(mesh: Mesh, field: &str) -> Scene {
        let mut cluster = mesh.clusters.into_iter().next().expect("one cluster");
        let f = cluster
            .fields
            .iter()
            .position(|f| f.name == field)
            .expect("field");
        let f = cluster.fields.swap_remove(f);
        Scene::with_scalar(cluster, f.values, f.association)
    }
    fn with_scalar(mut cluster: Cluster, scalar: Vec<f64>, association: Association) -> Scene {
        let topo = shellmarch_topology::build(&cluster).expect("topology");
        let compact = compact(&cluster.elements);
        // Nothing below may use the element arrays.
        cluster.elements = Default::default();
        let tris: Vec<[u32; 3]> = topo.shell.tris.iter().map(|t| t.v).collect();
        let bvh = ShellBvh::build(&cluster.positions, &tris);
        let bounds = cluster.bounds().unwrap();
        let extent = (0..3)
            .map(|k| bounds[k + 3] - bounds[k])
            .fold(0.0, f64::max);
        let frame = GpuFrame::for_cluster(&bounds, GpuFrame::quantum_exp_for_extent(extent));
        Scene {
            cluster,
            topo,
            compact,
            bvh,
            scalar,
            association,
            bounds,
            frame,
        }
    }
    fn marcher(&self) -> MarchCluster<'_> {
        MarchCluster::new(
            &self.cluster.positions,
            &self.cluster.global_ids,
            &self.compact,
            &self.topo.conn,
            &self.topo.shell,
            &self.scalar,
            self.association,
        )
    }
    fn upload(&self, ctx: &Context) -> GpuCluster {
        GpuCluster::upload(ctx, self.cluster.id, &self.marcher(), &self.frame).expect("upload")
    }

    /// Segments of every pixel, as the renderer finds them: the library's f64 traversal
    /// (`shellmarch_shell_bvh::traverse`, one cluster).
    fn segments(&self, cam: &Pinhole) -> Vec<Seg> {
        let shell = ShellView {
            bvh: &self.bvh,
            positions: &self.cluster.positions,
            tris: &self.topo.shell.tris,
            global_ids: &self.cluster.global_ids,
            bounds: &self.bounds,
        };
        let sh = &self.topo.shell;
        let mc = self.marcher();
        let mut out = Vec::new();
        for j in 0..cam.h {
            for i in 0..cam.w {
                // The traversal takes a unit direction (the box's far end and the crossings
                // share its t); the widened f32 direction is off unit length by ~1e-7, enough
                // to put an exit past the box.
                let d = cam.dir(i, j);
                let l = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                let ray = TraversalRay::new(cam.eye, d.map(|c| c / l));
                let pixel = j * cam.w + i;
                for step in steps(&shell, &ray, TraverseOptions::default()) {
                    match step {
                        Step::Segment { t_in, entry, exit } => out.push(Seg {
                            pixel,
                            ray: ray.frame,
                            rec: sh.tris[entry as usize].rec,
                            tri: entry as usize,
                            origin: [0; 8],
                            face: sh.face[entry as usize] as u32,
                            t_in,
                            t_exit: exit.t,
                        }),
                        // The eye is inside the cluster: a segment from the eye, no entry face;
                        // its element is located from the exit, as the renderer does.
                        Step::EyeInside { exit } => {
                            if let Some(st) =
                                mc.locate_origin(&ray.frame, exit.tri as usize, exit.t, 100_000)
                            {
                                out.push(Seg {
                                    pixel,
                                    ray: ray.frame,
                                    rec: st.rec,
                                    tri: usize::MAX,
                                    origin: st.ids,
                                    face: u32::MAX,
                                    t_in: 0.0,
                                    t_exit: exit.t,
                                });
                            }
                        }
                        Step::Touch { .. } | Step::Hole { .. } => {}
                    }
                }
            }
        }
        out
    }
}

#[derive(Clone, Copy)]
struct Seg {
    pixel: u32,
    ray: RayFrame,
    rec: u32,
    /// The shell triangle of the entry (`usize::MAX` for a segment from the eye).
    tri: usize,
    /// Segments from the eye: the eye element's ids (the CPU march state).
    origin: [u32; 8],
    face: u32,
    t_in: f64,
    t_exit: f64,
}

/// The GPU segments and the eye elements' ids they index (`pad[0]`).
fn gpu_segments(segs: &[Seg]) -> (Vec<GpuSegment>, Vec<[u32; 8]>) {
    let mut origins = Vec::new();
    let g = segs
        .iter()
        .map(|s| {
            let mut pad = [0; 2];
            if s.face == u32::MAX {
                pad[0] = origins.len() as u32;
                origins.push(s.origin);
            }
            GpuSegment {
                pixel: s.pixel,
                cluster: 0,
                rec: s.rec,
                face: s.face,
                t_in: s.t_in as f32,
                t_exit: s.t_exit as f32,
                pad,
            }
        })
        .collect();
    (g, origins)
}

fn cpu_march(sc: &Scene, segs: &[Seg], prm: &MarchParams) -> Vec<SegmentResult> {
    let mc = sc.marcher();
    segs.iter()
        .map(|s| {
            if s.face == u32::MAX {
                let st = shellmarch_march::ElemState {
                    rec: s.rec,
                    ids: s.origin,
                };
                mc.march_from_origin(&s.ray, &st, prm)
            } else {
                mc.march_shell(&s.ray, s.tri, s.t_in, prm)
            }
        })
        .collect()
}

fn gpu_march(
    ctx: &Context,
    m: &Marcher,
    sc: &Scene,
    segs: &[Seg],
    cam: &Pinhole,
    prm: &MarchParams,
) -> MarchOutput {
    let gc = sc.upload(ctx);
    let gp = GpuMarchParams::new(prm).expect("gpu params");
    let (gs, origins) = gpu_segments(segs);
    let out = m
        .march_with_origins(ctx, &gc, &gs, &origins, &cam.gpu(), &gp)
        .expect("march");
    assert_eq!(out.fragments.len(), segs.len());
    for (k, (f, s)) in out.fragments.iter().zip(segs).enumerate() {
        assert_eq!(f.depth, s.t_in as f32, "segment {k}: depth is t_in");
        assert_eq!(f.cluster, 0, "segment {k}: cluster");
    }
    out
}

fn params(mode: Mode, tf: TransferFunction) -> MarchParams {
    MarchParams {
        mode,
        tf,
        early_termination: 0.99,
        max_steps: 100_000,
    }
}

/// A ramp over the scalar's range, opaque enough that many rays get to alpha ~0.3–0.99.
fn ramp_tf(values: &[f64], unit_distance: f64) -> TransferFunction {
    let (lo, hi) = shellmarch_mesh::finite_range(values).unwrap();
    TransferFunction {
        range: [lo, hi],
        points: vec![
            [0.0, 0.1, 0.2, 1.0, 0.05],
            [0.3, 0.0, 1.0, 0.3, 0.2],
            [0.6, 1.0, 0.8, 0.0, 0.05],
            [1.0, 1.0, 0.0, 0.0, 0.6],
        ],
        unit_distance,
    }
}

fn unit_tf() -> TransferFunction {
    TransferFunction {
        range: [0.0, 1.0],
        points: vec![[0.0, 1.0, 1.0, 1.0, 0.5], [1.0, 1.0, 1.0, 1.0, 0.5]],
        unit_distance: 1.0,
    }
}

/// The chord of the ray through the box `b` (slab method, f64).
fn slab_chord(b: &[f64; 6], o: [f64; 3], d: [f64; 3]) -> f64 {
    let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
    for k in 0..3 {
        if d[k] == 0.0 {
            if o[k] < b[k] || o[k] > b[k + 3] {
                return 0.0;
            }
            continue;
        }
        let a = (b[k] - o[k]) / d[k];
        let c = (b[k + 3] - o[k]) / d[k];
        t0 = t0.max(a.min(c));
        t1 = t1.min(a.max(c));
    }
    (t1 - t0).max(0.0)
}

fn lander_mesh() -> Mesh {
    lander(&LanderParams {
        elements: 5000,
        clusters: 1,
        partition: Partition::Sfc,
        seed: 1,
    })
    .expect("lander")
}

fn lander_scene() -> Scene {
    Scene::new(lander_mesh(), "pressure")
}

fn extent(b: &[f64; 6]) -> f64 {
    (0..3).map(|k| b[k + 3] - b[k]).fold(0.0, f64::max)
}

// ---------------------------------------------------------------------------------------------
// Tests

/// PathLength through the unit cube (48 tets; one hex) equals the analytic slab chord to 1e-5,
/// also for an axis-aligned camera whose centre row and column run exactly through grid edges,
/// faces and vertices (exact zeros in f32 too: the eye and those vertices project to x or y = 0
/// exactly, so the symbolic-perturbation tie rule decides). f32 budget: t ≈ 2–4 has an ulp of
/// 2.4e-7; t_in is rounded to f32, the direction to f32 (relative 6e-8), the eye relative to the
/// origin to f32, and each element's exit t adds a few ulp: a few 1e-6 at worst, so 1e-5.
#[test]
fn path_length_unit_cube_matches_analytic_chord() {
    let Some((ctx, m)) = gpu("path_length_unit_cube_matches_analytic_chord") else {
        return;
    };
    let cube = [0.0, 0.0, 0.0, 1.0, 1.0, 1.0];
    for name in ["unit_cube_tets", "single_hex"] {
        let sc = Scene::new(hard_case(name).unwrap(), "linear");
        let cams = [
            ("oblique", Pinhole::framing(&cube, 24, 20)),
            (
                "axis z",
                Pinhole::new(
                    [0.5, 0.5, -2.0],
                    [0.5, 0.5, 0.5],
                    [0.0, 1.0, 0.0],
                    30.0,
                    17,
                    17,
                ),
            ),
            (
                "axis x",
                Pinhole::new(
                    [3.0, 0.5, 0.5],
                    [0.5, 0.5, 0.5],
                    [0.0, 0.0, 1.0],
                    25.0,
                    15,
                    15,
                ),
            ),
        ];
        for (cname, cam) in cams {
            let segs = sc.segments(&cam);
            // Every pixel whose ray clearly hits the cube has exactly one segment.
            let mut per_pixel = vec![0u32; (cam.w * cam.h) as usize];
            for s in &segs {
                per_pixel[s.pixel as usize] += 1;
            }
            let mut hit = 0;
            for j in 0..cam.h {
                for i in 0..cam.w {
                    let c = slab_chord(&cube, cam.eye, cam.dir(i, j));
                    let n = per_pixel[(j * cam.w + i) as usize];
                    if c > 1e-6 {
                        hit += 1;
                        assert_eq!(n, 1, "{name} {cname}: pixel ({i},{j}) chord {c}");
                    } else {
                        assert_eq!(n, 0, "{name} {cname}: pixel ({i},{j}) misses");
                    }
                }
            }
            assert!(hit > 50, "{name} {cname}: only {hit} pixels hit the cube");
            let prm = params(Mode::PathLength, unit_tf());
            let out = gpu_march(ctx, m, &sc, &segs, &cam, &prm);
            let mut worst = 0.0f64;
            for (k, s) in segs.iter().enumerate() {
                assert_eq!(out.lost[k], 0, "{name} {cname}: segment {k} lost");
                assert!(out.steps[k] >= 1);
                let want = slab_chord(&cube, cam.eye, s.ray.d);
                let got = out.fragments[k].rgba[0] as f64;
                assert_eq!(out.fragments[k].rgba[3], 0.0);
                let d = (got - want).abs();
                worst = worst.max(d);
                assert!(
                    d <= 1e-5,
                    "{name} {cname}: pixel {} chord {got} vs {want}",
                    s.pixel
                );
                // The march ends at the shell exit.
                assert!((out.t_out[k] as f64 - s.t_exit).abs() <= 1e-5);
            }
            let nudged = out.nudges.iter().filter(|&&n| n > 0).count();
            log(format!(
                "{name} {cname}: {} segments, max |chord − analytic| {worst:.2e}, {nudged} \
                 nudged",
                segs.len()
            ));
            if cname == "axis z" {
                // Ties exact in f64 and f32 alike: the CPU's entries are the GPU's.
                assert_eq!(nudged, 0, "{name} {cname}");
            }
        }
    }
}

/// Volume mode, GPU (f32) vs CPU (f64) per segment, on the lander (tets, pyramids, wedges,
/// hexes; point pressure, and a cell scalar) and on nonplanar_hex (warped quads split by the
/// smallest-gid diagonal). Tolerance: the GPU's sample positions differ from the CPU's by f32
/// rounding (~1e-7 relative to the eye distance), so a sample within that of an element face
/// may be taken in the neighbour (the same point-field value up to interpolation error), and a
/// near-tie edge test may send the f32 ray through a different element sequence. Measured on
/// lavapipe (Mesa 25.0.7 llvmpipe, 40×32 rays): max |ΔRGBA| 2.7e-6 (lander, point pressure),
/// 2.0e-6 (lander, cell scalar), 1.6e-6 (nonplanar_hex), p99 ≤ 2.6e-6, step counts equal for
/// 100 %. Bounds (the same in `exact_gpu_matches_cpu`), from the worst values measured on
/// lavapipe over every per-segment march test (max 7.6e-6, in the transparent-bump and exact
/// tests; p99 4.1e-6, exact thick pieces): ≤ 1e-4 for every segment (13× the worst; other GPUs'
/// f32 contract products into FMAs and round pow/exp differently, a few ulps per operation over
/// ~100 operations per sample) and ≤ 1e-5 for 99 % (2.4× the worst p99); steps equal for ≥ 99 %,
/// nothing lost. A GPU that exceeds them prints its measured values (see docs/testing.md).
#[test]
fn volume_gpu_matches_cpu() {
    let Some((ctx, m)) = gpu("volume_gpu_matches_cpu") else {
        return;
    };
    let lander = lander_scene();
    // A cell scalar on the same mesh: smooth in the element centroid (from a fresh copy: the
    // scene's element arrays are cleared).
    let mut fresh = lander_mesh().clusters.remove(0);
    let cell: Vec<f64> = fresh
        .elements
        .iter()
        .map(|(_, _, v)| {
            let mut c = [0.0; 3];
            for &i in v {
                for (ck, pk) in c.iter_mut().zip(lander.cluster.positions[i as usize]) {
                    *ck += pk / v.len() as f64;
                }
            }
            c[0] + 0.5 * c[1] - 0.25 * c[2]
        })
        .collect();
    fresh.fields.clear();
    let lander_cell = Scene::with_scalar(fresh, cell, Association::Cell);
    let hexes = Scene::new(hard_case("nonplanar_hex").unwrap(), "linear");
    for (name, sc) in [
        ("lander", &lander),
        ("lander cell", &lander_cell),
        ("nonplanar_hex", &hexes),
    ] {
        let e = extent(&sc.bounds);
        let cam = Pinhole::framing(&sc.bounds, 40, 32);
        let segs = sc.segments(&cam);
        assert!(segs.len() > 400, "{name}: {} segments", segs.len());
        let prm = params(
            Mode::Volume { dt: e / 300.0 },
            ramp_tf(&sc.scalar, e / 20.0),
        );
        let cpu = cpu_march(sc, &segs, &prm);
        let t0 = std::time::Instant::now();
        let gpu = gpu_march(ctx, m, sc, &segs, &cam, &prm);
        let secs = t0.elapsed().as_secs_f64();
        let mut diffs = Vec::with_capacity(segs.len());
        let mut same_steps = 0;
        let mut opaque = 0;
        // A sample point within f32 rounding of a face where the scalar's slope changes (or of
        // the segment's end) may fall on the other side on the GPU: that segment then differs by
        // up to one sample's worth of colour, at most 1 − exp(−dt/unit_distance · a) ≤ 0.07 here
        // (dt = e/300, unit_distance e/20, a ≤ 1). Such flips are allowed on at most 1 segment in
        // 200 (measured on lavapipe: segment 318 of nonplanar_hex, Δ 1.6e-3, once the rays came
        // from the shaders); every
        // other segment agrees to 1e-4.
        let mut flips = 0usize;
        for (k, c) in cpu.iter().enumerate() {
            assert!(!c.lost, "{name}: CPU lost segment {k}");
            let g = gpu.fragments[k].rgba;
            let d = (0..4)
                .map(|q| (g[q] as f64 - c.rgba[q]).abs())
                .fold(0.0, f64::max);
            if d > 1e-4 {
                flips += 1;
                log(format!(
                    "{name}: segment {k} GPU {g:?} vs CPU {:?} (one-sample flip?)",
                    c.rgba
                ));
            }
            assert!(
                d <= 0.07,
                "{name}: segment {k} GPU {g:?} vs CPU {:?}",
                c.rgba
            );
            diffs.push(d);
            same_steps += (gpu.steps[k] == c.steps) as usize;
            opaque += (c.rgba[3] > 0.3) as usize;
        }
        diffs.sort_by(f64::total_cmp);
        let p99 = diffs[diffs.len() * 99 / 100];
        let frac = same_steps as f64 / segs.len() as f64;
        log(format!(
            "{name}: {} segments, {} with alpha > 0.3, max |ΔRGBA| {:.2e}, p99 {p99:.2e}, \
             median {:.2e}, steps equal {:.2} %, {} nudged, GPU march {secs:.2} s (with upload)",
            segs.len(),
            opaque,
            diffs[diffs.len() - 1],
            diffs[diffs.len() / 2],
            100.0 * frac,
            gpu.nudges.iter().filter(|&&n| n > 0).count()
        ));
        assert!(p99 <= 1e-5, "{name}: p99 |ΔRGBA| {p99}");
        assert!(
            flips * 200 <= segs.len(),
            "{name}: {flips} segments differ by more than 1e-4"
        );
        assert!(frac >= 0.99, "{name}: steps equal for only {frac}");
        assert!(
            opaque * 5 > segs.len(),
            "{name}: too few visible segments ({opaque}) for the test to mean much"
        );
    }
}

/// ElementCount equals the CPU's exactly for ≥ 99.9 % of segments (a miss needs an f32 ray on
/// the other side of an edge than the f64 ray).
#[test]
fn element_count_matches_cpu() {
    let Some((ctx, m)) = gpu("element_count_matches_cpu") else {
        return;
    };
    let lander = lander_scene();
    let hexes = Scene::new(hard_case("nonplanar_hex").unwrap(), "linear");
    let tets = Scene::new(hard_case("unit_cube_tets").unwrap(), "linear");
    for (name, sc) in [
        ("lander", &lander),
        ("nonplanar_hex", &hexes),
        ("unit_cube_tets", &tets),
    ] {
        let cam = Pinhole::framing(&sc.bounds, 48, 40);
        let segs = sc.segments(&cam);
        let prm = params(Mode::ElementCount, unit_tf());
        let cpu = cpu_march(sc, &segs, &prm);
        let gpu = gpu_march(ctx, m, sc, &segs, &cam, &prm);
        let mut equal = 0;
        let mut total_steps = 0u64;
        for (k, c) in cpu.iter().enumerate() {
            assert!(!c.lost);
            assert_eq!(gpu.lost[k], 0, "{name}: GPU lost segment {k}");
            let g = gpu.fragments[k].rgba[0];
            assert_eq!(g, gpu.steps[k] as f32, "count = steps");
            equal += (g as f64 == c.rgba[0]) as usize;
            total_steps += c.steps as u64;
        }
        let frac = equal as f64 / segs.len() as f64;
        log(format!(
            "{name}: {} segments, {total_steps} element steps, counts equal {:.3} %, {} nudged",
            segs.len(),
            100.0 * frac,
            gpu.nudges.iter().filter(|&&n| n > 0).count()
        ));
        assert!(
            total_steps > 2 * segs.len() as u64,
            "{name}: rays too short"
        );
        assert!(frac >= 0.999, "{name}: counts equal for only {frac}");
    }
}

/// `max_steps = 3`: segments that need more elements are flagged lost (step limit) after
/// exactly 3 steps and the dispatch terminates; shorter ones are not. Bad records are flagged.
#[test]
fn step_limit_flags_long_segments() {
    let Some((ctx, m)) = gpu("step_limit_flags_long_segments") else {
        return;
    };
    let sc = lander_scene();
    let cam = Pinhole::framing(&sc.bounds, 32, 24);
    let segs = sc.segments(&cam);
    let mut prm = params(Mode::ElementCount, unit_tf());
    let full = cpu_march(&sc, &segs, &prm);
    prm.max_steps = 3;
    let gpu = gpu_march(ctx, m, &sc, &segs, &cam, &prm);
    let mut long = 0;
    for (k, f) in full.iter().enumerate() {
        if f.steps > 3 {
            long += 1;
            assert_eq!(
                gpu.lost[k],
                lost::STEP_LIMIT,
                "segment {k} ({} steps)",
                f.steps
            );
            assert_eq!(gpu.steps[k], 3);
            assert_eq!(gpu.fragments[k].rgba[0], 3.0);
        } else {
            assert_eq!(gpu.lost[k], 0, "segment {k} ({} steps)", f.steps);
            assert_eq!(gpu.steps[k], f.steps);
        }
    }
    assert!(long * 2 > segs.len(), "only {long} long segments");

    // Invalid inputs: an element index past the end, an entry face past the type's faces.
    let gc = sc.upload(ctx);
    let gp = GpuMarchParams::new(&prm).unwrap();
    let (mut bad, _) = gpu_segments(&segs[..4]);
    let ntets = sc.compact.tets.len() as u32;
    bad[0].rec = shellmarch_topology::pack(ElemType::Tet, ntets);
    bad[1].face = 6;
    // A face of the right element that is not on the shell (no entry ids for it).
    let f = (0..6u32)
        .find(|&f| {
            f < shellmarch_topology::unpack(bad[2].rec).0.num_faces() as u32
                && gc.shell_faces().get(bad[2].rec, f as usize).is_none()
        })
        .expect("an interior face");
    bad[2].face = f;
    // From the eye, with no origin ids given.
    bad[3].face = u32::MAX;
    let out = m.march(ctx, &gc, &bad, &cam.gpu(), &gp).unwrap();
    assert_eq!(out.lost, vec![lost::BAD_INPUT; 4]);
    assert_eq!(out.steps, vec![0; 4]);
}

/// Bad parameters are refused up front; every mode (exact included) is accepted.
#[test]
fn unsupported_parameters_are_rejected() {
    let mut prm = params(Mode::Exact, unit_tf());
    assert!(GpuMarchParams::new(&prm).is_ok(), "Exact runs on the GPU");
    prm.tf.unit_distance = 0.0;
    assert!(GpuMarchParams::new(&prm).is_err(), "unit_distance 0");
    prm.tf = unit_tf();
    prm.mode = Mode::Volume { dt: 0.0 };
    assert!(GpuMarchParams::new(&prm).is_err());
    prm.mode = Mode::PathLength;
    prm.tf.points = vec![[0.0, 0.0, 0.0, 0.0, 0.0]; MAX_TF_POINTS + 1];
    assert!(GpuMarchParams::new(&prm).is_err());
    prm.tf = unit_tf();
    assert!(GpuMarchParams::new(&prm).is_ok());
}

/// The eye inside the lander's far field: the first segment of each ray starts at the eye in the
/// element `MarchCluster::locate_origin` finds (face = u32::MAX, t_in = 0). Element counts and
/// path lengths equal the CPU's.
#[test]
fn eye_inside_segments_match_cpu() {
    let Some((ctx, m)) = gpu("eye_inside_segments_match_cpu") else {
        return;
    };
    let sc = lander_scene();
    let b = sc.bounds;
    let c = [
        0.5 * (b[0] + b[3]),
        0.5 * (b[1] + b[4]),
        0.5 * (b[2] + b[5]),
    ];
    let eye = [c[0] + 0.3 * (b[3] - b[0]), c[1] - 0.2 * (b[4] - b[1]), c[2]];
    let cam = Pinhole::new(eye, c, [0.0, 0.0, 1.0], 60.0, 24, 20);
    let segs = sc.segments(&cam);
    let inside = segs.iter().filter(|s| s.face == u32::MAX).count();
    assert!(
        inside * 2 > (cam.w * cam.h) as usize,
        "only {inside} segments from the eye"
    );
    for (mode, tol) in [(Mode::ElementCount, 0.0), (Mode::PathLength, 1e-5)] {
        let prm = params(mode, unit_tf());
        let cpu = cpu_march(&sc, &segs, &prm);
        let gpu = gpu_march(ctx, m, &sc, &segs, &cam, &prm);
        let mut equal = 0;
        for (k, c) in cpu.iter().enumerate() {
            assert!(!c.lost);
            assert_eq!(gpu.lost[k], 0, "{mode:?}: GPU lost segment {k}");
            let g = gpu.fragments[k].rgba[0] as f64;
            let ok = (g - c.rgba[0]).abs() <= tol * c.rgba[0].abs().max(1.0);
            equal += ok as usize;
        }
        let frac = equal as f64 / segs.len() as f64;
        log(format!(
            "eye inside, {mode:?}: {} segments ({inside} from the eye), equal {:.2} %",
            segs.len(),
            100.0 * frac
        ));
        assert!(frac >= 0.999, "{mode:?}: equal for only {frac}");
    }
}

// ---------------------------------------------------------------------------------------------
// Exact mode

fn max_abs4(g: [f32; 4], c: [f64; 4]) -> f64 {
    (0..4)
        .map(|q| (g[q] as f64 - c[q]).abs())
        .fold(0.0, f64::max)
}

fn finite_fragment(g: [f32; 4]) -> bool {
    g.iter().all(|x| x.is_finite())
        && (0.0..=1.0 + 1e-6).contains(&g[3])
        && g[..3].iter().all(|&x| x >= -1e-7)
}

/// Exact mode, GPU (f32) vs CPU (f64) per segment: the lander (all four types, point
/// pressure; and a cell scalar), nonplanar_hex (4 isoparametric pieces per hex), unit_cube_tets
/// (one linear piece per tet). The transfer function has break points inside elements, so pieces
/// are cut. Tolerance: the GPU's chord ends differ from the CPU's by f32 rounding of positions
/// and rays (~1e-7 of the eye distance), its scalars at them by f32 inverse maps (~1e-6 of the
/// range), and a near-tie edge test may send the f32 ray through another element sequence; the
/// optical model itself is evaluated to ~1e-6 relative in f32 (series forms, see the shader).
/// Measured on lavapipe (Mesa 25.0.7 llvmpipe, 40×32 rays): max 7.3e-6 (nonplanar_hex), p99
/// ≤ 2.6e-6; asserted with the volume test's bounds: ≤ 1e-4 for every segment, ≤ 1e-5 for 99 %,
/// steps equal for ≥ 99 %, nothing lost.
#[test]
fn exact_gpu_matches_cpu() {
    let Some((ctx, m)) = gpu("exact_gpu_matches_cpu") else {
        return;
    };
    let lander = lander_scene();
    let mut fresh = lander_mesh().clusters.remove(0);
    let cell: Vec<f64> = fresh
        .elements
        .iter()
        .map(|(_, _, v)| {
            let mut c = [0.0; 3];
            for &i in v {
                for (ck, pk) in c.iter_mut().zip(lander.cluster.positions[i as usize]) {
                    *ck += pk / v.len() as f64;
                }
            }
            c[0] + 0.5 * c[1] - 0.25 * c[2]
        })
        .collect();
    fresh.fields.clear();
    let lander_cell = Scene::with_scalar(fresh, cell, Association::Cell);
    let hexes = Scene::new(hard_case("nonplanar_hex").unwrap(), "linear");
    let tets = Scene::new(hard_case("unit_cube_tets").unwrap(), "linear");
    for (name, sc) in [
        ("lander", &lander),
        ("lander cell", &lander_cell),
        ("nonplanar_hex", &hexes),
        ("unit_cube_tets", &tets),
    ] {
        let e = extent(&sc.bounds);
        let cam = Pinhole::framing(&sc.bounds, 40, 32);
        let segs = sc.segments(&cam);
        assert!(segs.len() > 400, "{name}: {} segments", segs.len());
        let prm = params(Mode::Exact, ramp_tf(&sc.scalar, e / 20.0));
        let cpu = cpu_march(sc, &segs, &prm);
        let gpu = gpu_march(ctx, m, sc, &segs, &cam, &prm);
        let mut diffs = Vec::with_capacity(segs.len());
        let mut same_steps = 0;
        let mut opaque = 0;
        for (k, c) in cpu.iter().enumerate() {
            assert!(!c.lost, "{name}: CPU lost segment {k}");
            assert_eq!(gpu.lost[k], 0, "{name}: GPU lost segment {k}");
            let g = gpu.fragments[k].rgba;
            assert!(finite_fragment(g), "{name}: segment {k}: {g:?}");
            let d = max_abs4(g, c.rgba);
            assert!(
                d <= 1e-4,
                "{name}: segment {k} GPU {g:?} vs CPU {:?}",
                c.rgba
            );
            diffs.push(d);
            same_steps += (gpu.steps[k] == c.steps) as usize;
            opaque += (c.rgba[3] > 0.3) as usize;
        }
        diffs.sort_by(f64::total_cmp);
        let p99 = diffs[diffs.len() * 99 / 100];
        let frac = same_steps as f64 / segs.len() as f64;
        log(format!(
            "exact {name}: {} segments, {opaque} with alpha > 0.3, max |ΔRGBA| {:.2e}, p99 \
             {p99:.2e}, median {:.2e}, steps equal {:.2} %, {} nudged",
            segs.len(),
            diffs[diffs.len() - 1],
            diffs[diffs.len() / 2],
            100.0 * frac,
            gpu.nudges.iter().filter(|&&n| n > 0).count()
        ));
        assert!(p99 <= 1e-5, "{name}: p99 |ΔRGBA| {p99}");
        assert!(frac >= 0.99, "{name}: steps equal for only {frac}");
        assert!(
            opaque * 5 > segs.len(),
            "{name}: too few visible segments ({opaque}) for the test to mean much"
        );
    }
}

/// Constant opacity a and colour c: exact mode must give opacity 1 − (1 − a)^(chord / u) and
/// premultiplied colour c · opacity for every segment, the chord from the slab method (f64,
/// independent of the mesh): the unit cube as 48 tets (one piece each) and as one hex (four
/// isoparametric pieces). Tolerance: the f32 chord is within 1e-5 (path-length test), which
/// moves the opacity by ≤ σ e^{−τ} · 1e-5 < 1e-5; exp/log/series in f32 add ~1e-6; the
/// 5-point Gauss–Legendre colour on pieces with τ < 1 is exact to ~1e-9. So 2e-5.
#[test]
fn exact_constant_opacity_matches_beer_lambert() {
    let Some((ctx, m)) = gpu("exact_constant_opacity_matches_beer_lambert") else {
        return;
    };
    let cube = [0.0, 0.0, 0.0, 1.0, 1.0, 1.0];
    let (a, c, u) = (0.3f64, [1.0, 0.5, 0.25], 0.7f64);
    for a in [a, 1e-4, 0.999] {
        let tf = TransferFunction {
            range: [0.0, 1.0],
            points: vec![[0.0, c[0], c[1], c[2], a], [1.0, c[0], c[1], c[2], a]],
            unit_distance: u,
        };
        for name in ["unit_cube_tets", "single_hex"] {
            let sc = Scene::new(hard_case(name).unwrap(), "linear");
            let cam = Pinhole::framing(&cube, 24, 20);
            let segs = sc.segments(&cam);
            let prm = params(Mode::Exact, tf.clone());
            let mut prm = prm;
            prm.early_termination = 1.0;
            let out = gpu_march(ctx, m, &sc, &segs, &cam, &prm);
            let mut worst = 0.0f64;
            for (k, s) in segs.iter().enumerate() {
                assert_eq!(out.lost[k], 0, "{name} a={a}: segment {k} lost");
                let chord = slab_chord(&cube, cam.eye, s.ray.d);
                let want = 1.0 - (1.0 - a).powf(chord / u);
                let g = out.fragments[k].rgba;
                let mut d = (g[3] as f64 - want).abs();
                for q in 0..3 {
                    d = d.max((g[q] as f64 - c[q] * want).abs());
                }
                worst = worst.max(d);
                assert!(
                    d <= 2e-5,
                    "{name} a={a}: pixel {} chord {chord}: {g:?} vs alpha {want}",
                    s.pixel
                );
            }
            log(format!(
                "exact Beer-Lambert {name} a={a}: {} segments, max |Δ| {worst:.2e}",
                segs.len()
            ));
        }
    }
}

/// A field linear in space on the unit cube (48 tets): exact mode against volume mode at
/// decreasing dt, both on the GPU. Volume sampling has an O(dt) error (the first sample of a
/// segment lies up to dt past its entry), so the difference must shrink with dt and be small at
/// the finest one; it is a check of the two integrators against each other, neither computed
/// from the other.
#[test]
fn exact_matches_volume_at_small_dt() {
    let Some((ctx, m)) = gpu("exact_matches_volume_at_small_dt") else {
        return;
    };
    let sc = Scene::new(hard_case("unit_cube_tets").unwrap(), "linear");
    let cam = Pinhole::framing(&sc.bounds, 24, 20);
    let segs = sc.segments(&cam);
    let tf = ramp_tf(&sc.scalar, 0.3);
    let ex = gpu_march(ctx, m, &sc, &segs, &cam, &params(Mode::Exact, tf.clone()));
    let mut errs = Vec::new();
    for dt in [1.0 / 250.0, 1.0 / 1000.0, 1.0 / 4000.0] {
        let vo = gpu_march(
            ctx,
            m,
            &sc,
            &segs,
            &cam,
            &params(Mode::Volume { dt }, tf.clone()),
        );
        let worst = (0..segs.len())
            .map(|k| {
                let e = ex.fragments[k].rgba.map(|x| x as f64);
                max_abs4(vo.fragments[k].rgba, e)
            })
            .fold(0.0, f64::max);
        log(format!(
            "exact vs volume dt={dt:.2e}: {} segments, max |ΔRGBA| {worst:.2e}",
            segs.len()
        ));
        errs.push(worst);
    }
    // Halving dt twice per step should cut the O(dt) error by ~4; asserted: by ≥ 2.
    assert!(errs[1] * 2.0 <= errs[0], "no convergence: {errs:?}");
    assert!(
        errs[2] * 2.0 <= errs[1] || errs[2] <= 2e-4,
        "no convergence: {errs:?}"
    );
    assert!(errs[2] <= 1e-3, "exact vs volume at dt = 1/4000: {errs:?}");
}

/// Hard cases in exact mode (GPU): no NaN/Inf, opacity in [0, 1], no negative colour, lost
/// segments counted and equal to zero where the CPU loses none; agreement with the CPU within
/// the `exact_gpu_matches_cpu` bound for 99 % of segments.
#[test]
fn exact_hard_cases() {
    let Some((ctx, m)) = gpu("exact_hard_cases") else {
        return;
    };
    for name in [
        "single_tet",
        "slivers",
        "roundoff_slivers",
        "nonplanar_hex",
        "offset_1e5",
        "seam_gap",
    ] {
        let sc = Scene::new(hard_case(name).unwrap(), "linear");
        let e = extent(&sc.bounds);
        let cam = Pinhole::framing(&sc.bounds, 32, 24);
        let segs = sc.segments(&cam);
        assert!(!segs.is_empty(), "{name}: no segments");
        // Steep: a narrow opaque bump inside the range, so pieces are cut.
        let (lo, hi) = shellmarch_mesh::finite_range(&sc.scalar).unwrap();
        let tf = TransferFunction {
            range: [lo, hi],
            points: vec![
                [0.0, 0.2, 0.2, 1.0, 0.0],
                [0.45, 0.2, 1.0, 0.2, 0.0],
                [0.5, 1.0, 1.0, 0.0, 1.0],
                [0.55, 1.0, 0.2, 0.0, 0.0],
                [1.0, 1.0, 0.0, 0.0, 0.3],
            ],
            unit_distance: e / 10.0,
        };
        let prm = params(Mode::Exact, tf);
        let cpu = cpu_march(&sc, &segs, &prm);
        let gpu = gpu_march(ctx, m, &sc, &segs, &cam, &prm);
        let cpu_lost = cpu.iter().filter(|c| c.lost).count();
        let gpu_lost = gpu.lost.iter().filter(|&&l| l != 0).count();
        let mut close = 0;
        for (k, c) in cpu.iter().enumerate() {
            let g = gpu.fragments[k].rgba;
            assert!(finite_fragment(g), "{name}: segment {k}: {g:?}");
            close += (max_abs4(g, c.rgba) <= 2e-3) as usize;
        }
        log(format!(
            "exact hard case {name}: {} segments, lost CPU {cpu_lost} GPU {gpu_lost}, {} nudged, \
             within 2e-3 of the CPU {close}",
            segs.len(),
            gpu.nudges.iter().filter(|&&n| n > 0).count()
        ));
        if cpu_lost == 0 {
            assert_eq!(gpu_lost, 0, "{name}: GPU lost segments");
        }
        assert!(
            close * 100 >= segs.len() * 99,
            "{name}: only {close} of {} within 2e-3",
            segs.len()
        );
    }
}

// ---------------------------------------------------------------------------------------------
// f32 rays that differ from the f64 rays by an ulp (the H100 failure's configuration)

/// `x` moved by `k` ulps towards +∞ (k > 0) or −∞ (k < 0), through zero and subnormals
/// (`f32::next_up`, which the MSRV 1.85 lacks).
fn ulp_step(x: f32, k: i32) -> f32 {
    let mut y = x;
    for _ in 0..k.unsigned_abs() {
        let up = k > 0;
        y = if y == 0.0 {
            f32::from_bits(1) * if up { 1.0 } else { -1.0 }
        } else if (y > 0.0) == up {
            f32::from_bits(y.to_bits() + 1)
        } else {
            f32::from_bits(y.to_bits() - 1)
        };
    }
    y
}

/// The configuration of the GPU-marcher failure seen on an NVIDIA H100 (axis-x camera on the
/// unit cube, 1 of 225 segments lost with "no exit"): entries found by the f64 CPU traversal,
/// marched by the f32 marcher with a ray that is not the f64 ray rounded the way lavapipe rounds
/// it. Here every f32 direction component is moved by −1, 0 or +1 ulp (27 variants per camera),
/// which covers any ≤ 1-ulp difference in the direction and, through it, in the ray-centric
/// basis a GPU computes (FMA contraction, reciprocal precision); then the f32 eye is moved by
/// −1, 0 or +1 ulp per component (26 more variants). Cameras: axis x and axis z
/// (centre row and column in planes of mesh edges, the centre ray along edges through
/// vertices), and one along the cube's diagonal (rays through vertices). Asserted: no segment is
/// lost, path lengths equal the slab chord to 1e-5 (as in the unperturbed test); nudged and
/// recovered segments are counted and reported.
#[test]
fn perturbed_f32_rays_through_edge_planes_are_not_lost() {
    let Some((ctx, m)) = gpu("perturbed_f32_rays_through_edge_planes_are_not_lost") else {
        return;
    };
    let cube = [0.0, 0.0, 0.0, 1.0, 1.0, 1.0];
    let cams = [
        (
            "axis x",
            Pinhole::new(
                [3.0, 0.5, 0.5],
                [0.5, 0.5, 0.5],
                [0.0, 0.0, 1.0],
                25.0,
                15,
                15,
            ),
        ),
        (
            "axis z",
            Pinhole::new(
                [0.5, 0.5, -2.0],
                [0.5, 0.5, 0.5],
                [0.0, 1.0, 0.0],
                30.0,
                17,
                17,
            ),
        ),
        (
            "diagonal",
            Pinhole::new(
                [2.5, 2.5, 2.5],
                [0.5, 0.5, 0.5],
                [0.0, 0.0, 1.0],
                30.0,
                15,
                15,
            ),
        ),
    ];
    for name in ["unit_cube_tets", "single_hex"] {
        let sc = Scene::new(hard_case(name).unwrap(), "linear");
        let gc = sc.upload(ctx);
        let prm = params(Mode::PathLength, unit_tf());
        let gp = GpuMarchParams::new(&prm).unwrap();
        for (cname, cam) in &cams {
            let segs = sc.segments(cam);
            let (gs, origins) = gpu_segments(&segs);
            let (mut lost_n, mut nudged, mut recovered, mut worst) = (0, 0, 0, 0.0f64);
            // 27 direction variants (the camera's f32 forward vector moved by ±1 ulp per
            // component), then 26 eye variants (the f32 eye relative to the cluster origin moved
            // by ±1 ulp per component, directions as generated).
            for v in 0..53 {
                let w = if v < 27 { v } else { v - 26 };
                let k = [w % 3 - 1, (w / 3) % 3 - 1, w / 9 - 1];
                let mut gcam = cam.gpu();
                if v < 27 {
                    // The rays are generated in the shader: move the camera's forward vector,
                    // which moves every pixel's direction by about an ulp.
                    let f = &mut gcam.camera.forward;
                    for c in 0..3 {
                        f[c] = ulp_step(f[c], k[c]);
                    }
                } else {
                    let o = gc.frame.origin;
                    for c in 0..3 {
                        let e32 = ulp_step((cam.eye[c] - o[c]) as f32, k[c]);
                        gcam.eye[c] = e32 as f64 + o[c];
                    }
                }
                let out = m
                    .march_with_origins(ctx, &gc, &gs, &origins, &gcam, &gp)
                    .expect("march");
                for (q, s) in segs.iter().enumerate() {
                    if out.lost[q] != 0 {
                        lost_n += 1;
                        log(format!(
                            "{name} {cname} variant {k:?}: segment {q} (pixel {}) lost ({}) after \
                             {} steps at t {} (t_in {}, t_exit {})",
                            s.pixel, out.lost[q], out.steps[q], out.t_out[q], s.t_in, s.t_exit
                        ));
                        continue;
                    }
                    nudged += (out.nudges[q] > 0) as usize;
                    recovered += (out.recovered[q] > 0) as usize;
                    let want = slab_chord(&cube, cam.eye, s.ray.d);
                    let d = (out.fragments[q].rgba[0] as f64 - want).abs();
                    worst = worst.max(d);
                }
            }
            log(format!(
                "perturbed {name} {cname}: 53 × {} segments, lost {lost_n}, nudged {nudged}, \
                 recovered {recovered}, max |chord − analytic| {worst:.2e}",
                segs.len()
            ));
            assert_eq!(lost_n, 0, "{name} {cname}: lost segments");
            assert!(worst <= 1e-5, "{name} {cname}: chord error {worst}");
        }
    }
}

/// Lost-ray recovery among the neighbours: every segment's entry is replaced by a shell face of
/// an element the ray does not cross at all (a face neighbour of the true entry element, or a
/// neighbour of one, chosen with the CPU marcher's visit list), so the march finds no exit in
/// it, not even within rounding of a face. The shader must recover: find, among that element's
/// face neighbours and theirs, the element the f32 ray crosses at t_in, and march on from there.
/// Asserted: no segment lost, path lengths equal the slab chord to 1e-5, and the recoveries are
/// counted (≥ 1 in every segment the nudge did not already catch, and in most segments).
#[test]
fn lost_rays_are_recovered_among_neighbours() {
    let Some((ctx, m)) = gpu("lost_rays_are_recovered_among_neighbours") else {
        return;
    };
    let cube = [0.0, 0.0, 0.0, 1.0, 1.0, 1.0];
    let sc = Scene::new(hard_case("unit_cube_tets").unwrap(), "linear");
    let gc = sc.upload(ctx);
    let cam = Pinhole::framing(&cube, 24, 20);
    let segs = sc.segments(&cam);
    let prm = params(Mode::PathLength, unit_tf());
    let mc = sc.marcher();
    let rows = &gc.shell_faces().rows;
    let mut moved = Vec::new();
    let mut kept = Vec::new();
    for s in &segs {
        let mut visited = std::collections::HashSet::new();
        let (st, face) = mc.shell_entry(s.tri).unwrap();
        mc.march_visit(&s.ray, st, face, s.t_in, &prm, |e| {
            visited.insert(e.rec);
        });
        // Candidates: neighbours and their neighbours of the entry element, not crossed, with
        // a shell face.
        let (t, i) = shellmarch_topology::unpack(s.rec);
        let mut cand = Vec::new();
        for f in 0..t.num_faces() {
            let nb = sc.topo.conn.neighbor(t, i as usize, f);
            if nb == shellmarch_mesh::FACE_NONE {
                continue;
            }
            cand.push(nb);
            let (nt, ni) = shellmarch_topology::unpack(nb);
            for g in 0..nt.num_faces() {
                let nb2 = sc.topo.conn.neighbor(nt, ni as usize, g);
                if nb2 != shellmarch_mesh::FACE_NONE {
                    cand.push(nb2);
                }
            }
        }
        let w = cand.into_iter().find_map(|w| {
            if visited.contains(&w) {
                return None;
            }
            rows.iter().find(|r| r[0] == w).map(|r| (r[0], r[1]))
        });
        if let Some((rec, face)) = w {
            let mut g = gpu_segments(std::slice::from_ref(s)).0[0];
            g.rec = rec;
            g.face = face;
            moved.push(g);
            kept.push(*s);
        }
    }
    assert!(
        moved.len() * 2 > segs.len(),
        "only {} of {} segments could be moved",
        moved.len(),
        segs.len()
    );
    let out = m
        .march(
            ctx,
            &gc,
            &moved,
            &cam.gpu(),
            &GpuMarchParams::new(&prm).unwrap(),
        )
        .expect("march");
    let (mut recovered, mut nudged_only, mut worst) = (0, 0, 0.0f64);
    for (k, s) in kept.iter().enumerate() {
        assert_eq!(out.lost[k], 0, "segment {k} (pixel {}) lost", s.pixel);
        let want = slab_chord(&cube, cam.eye, s.ray.d);
        let d = (out.fragments[k].rgba[0] as f64 - want).abs();
        worst = worst.max(d);
        assert!(
            d <= 1e-5,
            "pixel {}: chord {} vs {want}",
            s.pixel,
            out.fragments[k].rgba[0]
        );
        if out.recovered[k] > 0 {
            recovered += 1;
        } else {
            assert!(
                out.nudges[k] > 0,
                "segment {k}: neither recovered nor nudged"
            );
            nudged_only += 1;
        }
    }
    log(format!(
        "wrong entries: {} segments, recovered {recovered}, caught by the nudge only \
         {nudged_only}, max |chord − analytic| {worst:.2e}",
        kept.len()
    ));
    assert!(recovered * 2 > kept.len(), "recovered only {recovered}");
}

/// Elements whose scalar range maps to zero opacity are crossed without sampling — judged over
/// the whole range [min, max] of the vertex values, not at the vertex values: on unit_cube_tets
/// (field x + 2y + 3z, vertex values on a 0.5 grid) a narrow opacity bump at s = 2.75 sits
/// between the vertex values of every element that holds it, where a(s) = 0 at every vertex.
/// GPU (volume and exact) must match the CPU (which samples everything) and see the bump; with
/// the bump moved outside the range, every fragment is exactly transparent.
#[test]
fn transparent_elements_keep_bumps_between_vertex_values() {
    let Some((ctx, m)) = gpu("transparent_elements_keep_bumps_between_vertex_values") else {
        return;
    };
    let sc = Scene::new(hard_case("unit_cube_tets").unwrap(), "linear");
    // Along z, where s = x + 2y + 3z changes by 3 across the cube: most rays cross s = 2.75.
    let cam = Pinhole::new(
        [0.5, 0.5, -2.0],
        [0.5, 0.5, 0.5],
        [0.0, 1.0, 0.0],
        30.0,
        24,
        20,
    );
    let segs = sc.segments(&cam);
    let (lo, hi) = shellmarch_mesh::finite_range(&sc.scalar).unwrap();
    assert_eq!((lo, hi), (0.0, 6.0));
    let bump = |c: f64| TransferFunction {
        range: [lo, hi],
        points: vec![
            [0.0, 1.0, 1.0, 1.0, 0.0],
            [(c - 0.1) / 6.0, 1.0, 1.0, 1.0, 0.0],
            [c / 6.0, 1.0, 0.5, 0.2, 0.9],
            [(c + 0.1) / 6.0, 1.0, 1.0, 1.0, 0.0],
            [1.0, 1.0, 1.0, 1.0, 0.0],
        ],
        unit_distance: 0.05,
    };
    for mode in [Mode::Exact, Mode::Volume { dt: 1.0 / 2000.0 }] {
        let prm = params(mode, bump(2.75));
        let cpu = cpu_march(&sc, &segs, &prm);
        let gpu = gpu_march(ctx, m, &sc, &segs, &cam, &prm);
        let mut seen = 0;
        let mut worst = 0.0f64;
        for (k, c) in cpu.iter().enumerate() {
            let d = max_abs4(gpu.fragments[k].rgba, c.rgba);
            worst = worst.max(d);
            assert!(
                d <= 2e-3,
                "{mode:?}: segment {k}: GPU {:?} vs CPU {:?}",
                gpu.fragments[k].rgba,
                c.rgba
            );
            seen += (c.rgba[3] > 0.01) as usize;
        }
        log(format!(
            "bump between vertex values, {mode:?}: {} segments, {seen} see it, max |ΔRGBA| \
             {worst:.2e}",
            segs.len()
        ));
        assert!(
            seen * 4 > segs.len(),
            "{mode:?}: the bump is seen by only {seen}"
        );
        // Outside the range: nothing at all.
        let prm = params(mode, bump(-1.0));
        let gpu = gpu_march(ctx, m, &sc, &segs, &cam, &prm);
        assert!(gpu.fragments.iter().all(|f| f.rgba == [0.0; 4]));
    }
}

/// Exact mode on optically thick pieces and a transfer-function step, GPU vs CPU per segment.
/// The transfer function jumps at x = 0.5 (opacity 0.05 → 0.9, colour blue → red) and rises to
/// opacity 1 (clamped to 1 − 1e-9) at the top, with unit_distance = extent / 400: pieces reach
/// σ·l in the hundreds, where one 5-point rule per piece was off by up to ~1e-3 on the CPU
/// (crates/march/src/exact.rs tests check the CPU against dense sampling) and a piece starting
/// at the step must take the step's far side. Both sides now cut thick pieces into adaptive
/// sub-pieces. Tolerance as in `exact_gpu_matches_cpu` (f32 chord ends and scalars): ≤ 2e-3 for
/// every segment, ≤ 2e-4 for 99 %.
#[test]
fn exact_thick_pieces_and_tf_steps_match_cpu() {
    let Some((ctx, m)) = gpu("exact_thick_pieces_and_tf_steps_match_cpu") else {
        return;
    };
    let lander = lander_scene();
    let tets = Scene::new(hard_case("unit_cube_tets").unwrap(), "linear");
    for (name, sc) in [("lander", &lander), ("unit_cube_tets", &tets)] {
        let e = extent(&sc.bounds);
        let cam = Pinhole::framing(&sc.bounds, 40, 32);
        let segs = sc.segments(&cam);
        let (lo, hi) = shellmarch_mesh::finite_range(&sc.scalar).unwrap();
        let tf = TransferFunction {
            range: [lo, hi],
            points: vec![
                [0.0, 0.0, 0.2, 1.0, 0.0],
                [0.5, 0.0, 0.6, 1.0, 0.05],
                [0.5, 1.0, 0.6, 0.0, 0.9],
                [1.0, 1.0, 0.0, 0.3, 1.0],
            ],
            unit_distance: e / 400.0,
        };
        let prm = params(Mode::Exact, tf);
        let cpu = cpu_march(sc, &segs, &prm);
        let gpu = gpu_march(ctx, m, sc, &segs, &cam, &prm);
        let mut diffs = Vec::with_capacity(segs.len());
        let mut thick = 0;
        for (k, c) in cpu.iter().enumerate() {
            assert!(!c.lost, "{name}: CPU lost segment {k}");
            assert_eq!(gpu.lost[k], 0, "{name}: GPU lost segment {k}");
            let g = gpu.fragments[k].rgba;
            assert!(finite_fragment(g), "{name}: segment {k}: {g:?}");
            let d = max_abs4(g, c.rgba);
            assert!(
                d <= 2e-3,
                "{name}: segment {k} GPU {g:?} vs CPU {:?}",
                c.rgba
            );
            diffs.push(d);
            thick += (c.rgba[3] > 0.99) as usize;
        }
        diffs.sort_by(f64::total_cmp);
        let p99 = diffs[diffs.len() * 99 / 100];
        log(format!(
            "exact thick {name}: {} segments, {thick} with alpha > 0.99, max |ΔRGBA| {:.2e}, \
             p99 {p99:.2e}",
            segs.len(),
            diffs[diffs.len() - 1],
        ));
        assert!(p99 <= 2e-4, "{name}: p99 |ΔRGBA| {p99}");
        assert!(
            thick * 10 > segs.len(),
            "{name}: too few thick segments ({thick} of {}) for the test to mean much",
            segs.len()
        );
    }
}
