//! GPU shell traversal against the CPU traversal (the spec: the loop of
//! `shellmarch_render::frame::render_fragments`) and against analytic chords.
//!
//! GPU tests print `SKIP <test>: <reason> (adapter: ...)` to stderr and pass when no Vulkan
//! device exists, unless `SHELLMARCH_REQUIRE_GPU=1`. The flat-layout test needs no GPU.
//!
//! (Over 800 lines: the traversals' comparisons against the CPU share the cluster preparation
//! and the matching helpers of this file.)

mod common;

use std::collections::BTreeMap;

use common::{cpu_segments, prepare, Prep};

use shellmarch_generate::{hard_case, lander, LanderParams, Partition};
use shellmarch_gpu::traverse::{
    choose, rt_pipeline_proven_on, unavailable_on, GpuShell, Rays, Traversal, TraversalOptions,
    TraverseParams, Traverser, SEGMENT_EYE_INSIDE,
};
use shellmarch_gpu::GpuSegment;
use shellmarch_march::{crossing, Crossing, RayFrame};
use shellmarch_mesh::Mesh;
use shellmarch_render::camera::Camera;
use shellmarch_shell_bvh::corners;
use shellmarch_testkit::{assert_no_validation_errors, note, skip_lacking, Feature};
use shellmarch_vk::Context;

fn gpu(test: &str) -> Option<&'static Context> {
    shellmarch_testkit::gpu(test, &[])
}

/// The feature a traversal needs, for its SKIP line.
fn feature_of(t: Traversal) -> Feature {
    match t {
        Traversal::RayQuery => Feature::RayQuery,
        _ => Feature::RtPipeline,
    }
}

fn upload(ctx: &Context, p: &[Prep]) -> Vec<GpuShell> {
    p.iter()
        .map(|c| GpuShell::upload(ctx, &c.bvh, &c.cluster, &c.topo, &c.frame).unwrap())
        .collect()
}

/// Checks the GPU list is sorted by (pixel, cluster, t_in) and groups it.
fn group(segs: &[GpuSegment]) -> BTreeMap<(u32, u32), Vec<GpuSegment>> {
    for w in segs.windows(2) {
        let (a, b) = (w[0], w[1]);
        assert!(
            (a.pixel, a.cluster) < (b.pixel, b.cluster)
                || ((a.pixel, a.cluster) == (b.pixel, b.cluster) && a.t_in <= b.t_in),
            "segments out of order: {a:?} then {b:?}"
        );
    }
    let mut m: BTreeMap<(u32, u32), Vec<GpuSegment>> = BTreeMap::new();
    for s in segs {
        m.entry((s.pixel, s.cluster)).or_default().push(*s);
    }
    m
}

#[test]
fn flat_layout_walk_equals_obvhs_walk_on_random_rays() {
    // No GPU: the CPU walk of the uploaded layout must find exactly what ShellBvh finds.
    let preps = prepare(
        lander(&LanderParams {
            elements: 8000,
            clusters: 4,
            partition: Partition::Interleaved,
            seed: 5,
        })
        .unwrap(),
    );
    let mut s = 7u64;
    let mut rnd = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    let (mut rays, mut hits) = (0, 0);
    for pc in &preps {
        let flat = GpuShell::layout(&pc.bvh, &pc.cluster, &pc.topo, &pc.frame);
        assert_eq!(flat.tris.len(), pc.topo.shell.tris.len());
        assert!(
            flat.depth < shellmarch_gpu::traverse::WALK_STACK,
            "depth {}",
            flat.depth
        );
        let b = pc.bounds;
        let gid = &pc.cluster.global_ids;
        for _ in 0..400 {
            let pick = |r: f64, k: usize| b[k] + (b[k + 3] - b[k]) * (1.6 * r - 0.3);
            let o = [pick(rnd(), 0), pick(rnd(), 1), pick(rnd(), 2)];
            let tg = [pick(rnd(), 0), pick(rnd(), 1), pick(rnd(), 2)];
            let mut d = [tg[0] - o[0], tg[1] - o[1], tg[2] - o[2]];
            let l = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            d.iter_mut().for_each(|x| *x /= l);
            let ray = RayFrame::new(o, d);
            for want_kind in [Crossing::Exit, Crossing::Entry] {
                let test = |tri: u32| {
                    let st = pc.topo.shell.tris[tri as usize];
                    let g = st.v.map(|v| gid[v as usize]);
                    match crossing(&ray, corners(&pc.cluster.positions, st.v), g) {
                        Some((t, k)) if k == want_kind && t > 0.0 => Some(t),
                        _ => None,
                    }
                };
                let want = pc.bvh.trace_with(o, d, test);
                let got = flat.trace_with(o, d, |k| test(flat.tris[k as usize].shell));
                assert_eq!(
                    got, want,
                    "cluster {} ray {o:?} {d:?} {want_kind:?}",
                    pc.cluster.id
                );
                rays += 1;
                hits += want.is_some() as u32;
            }
        }
    }
    assert!(
        hits * 4 > rays,
        "too few hits to mean anything: {hits} of {rays}"
    );
}

#[test]
fn unit_cube_segments_match_the_analytic_chord() {
    let Some(ctx) = gpu("unit_cube_segments_match_the_analytic_chord") else {
        return;
    };
    let preps = prepare(hard_case("unit_cube_tets").unwrap());
    let shells = upload(ctx, &preps);
    for traversal in traversals(ctx, "unit_cube_segments_match_the_analytic_chord") {
        unit_cube_with(ctx, &shells, &Traverser::with(ctx, traversal).unwrap());
    }
    assert_no_validation_errors();
}

fn unit_cube_with(ctx: &Context, shells: &[GpuShell], tr: &Traverser) {
    let kind = tr.traversal().name();
    // An axis-aligned pinhole camera with odd sizes: the centre column and row lie exactly in
    // the planes x = 0.5 and y = 0.5 (shell edges), the centre ray through shell vertices; and
    // rays aimed from the same eye at the 1/8 grid of the z = 0 face, the face's edges and
    // corners included.
    let cam = Camera {
        eye: [0.5, 0.5, -2.0],
        target: [0.5, 0.5, 0.5],
        up: [0.0, 1.0, 0.0],
        fovy_deg: 40.0,
        width: 33,
        height: 31,
    };
    let g = cam.basis();
    let pinhole = g.gpu_rays();
    // Pixel (x, y) of 13 × 13 looks at ((x − 2) / 8, (y − 2) / 8, 0) from the eye: the pinhole
    // rule's x = 2 (x + ½) / 13 − 1 times right (13/16, 0, 0) plus forward (0, 0, 2) gives
    // x / 8 − 3/4, the same with up (0, −13/16, 0) for rows (exact in f32, as the steps are).
    let aimed = Rays::pinhole(
        cam.eye,
        13,
        13,
        [0.0, 0.0, 2.0],
        [13.0 / 16.0, 0.0, 0.0],
        [0.0, -13.0 / 16.0, 0.0],
    );
    for (name, rays) in [("pinhole", &pinhole), ("aimed", &aimed)] {
        let (segs, _) = tr
            .run(ctx, shells, rays, &TraverseParams::default())
            .unwrap();
        let by = group(&segs);
        let (mut inside, mut degenerate) = (0, 0);
        let mut worst = 0f64;
        for p in 0..rays.len() as u32 {
            // The ray as the GPU sees it: the f32 direction.
            let d: [f64; 3] = rays.dir_at(p).map(|c| c as f64);
            let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
            #[allow(clippy::needless_range_loop)] // three axes of two arrays
            for k in 0..3 {
                if d[k] == 0.0 {
                    if !(0.0..=1.0).contains(&rays.eye[k]) {
                        t1 = f64::NEG_INFINITY;
                    }
                    continue;
                }
                let a = (0.0 - rays.eye[k]) / d[k];
                let b = (1.0 - rays.eye[k]) / d[k];
                t0 = t0.max(a.min(b));
                t1 = t1.min(a.max(b));
            }
            let got = by.get(&(p, 0)).map_or(&[][..], |v| &v[..]);
            if t1 - t0 > 1e-4 {
                inside += 1;
                assert_eq!(
                    got.len(),
                    1,
                    "{name} pixel {p}: chord [{t0}, {t1}], got {got:?}"
                );
                let s = got[0];
                let e = ((s.t_in as f64 - t0).abs()).max((s.t_exit as f64 - t1).abs());
                worst = worst.max(e);
                assert!(e <= 1e-5, "{name} pixel {p}: {s:?} vs [{t0}, {t1}]");
                assert!(
                    s.face < 4 && s.rec & 3 == 0,
                    "a tet behind the entry: {s:?}"
                );
            } else if t1 >= t0 {
                // Grazing an edge or corner: at most one zero-length segment there.
                degenerate += 1;
                assert!(got.len() <= 1, "{name} pixel {p}: {got:?}");
                for s in got {
                    assert!(
                        (s.t_in as f64 - t0).abs() <= 1e-4 && (s.t_exit as f64 - t1).abs() <= 1e-4,
                        "{kind} {name} pixel {p}: {s:?} vs [{t0}, {t1}]"
                    );
                }
            } else {
                assert!(got.is_empty(), "{name} pixel {p} misses the cube: {got:?}");
            }
        }
        assert!(
            inside > rays.len() / 4,
            "{name}: only {inside} rays hit the cube"
        );
        note(&format!(
            "unit cube ({kind}, {name}): {inside} hitting rays, {degenerate} grazing, max |Δt| \
             {worst:.2e}"
        ));
    }
}

/// The traversals to test on this device: the compute walk always, the ray-tracing pipeline and
/// ray queries where the device has them (a missing one is a visible skip; CI, on lavapipe,
/// which has both, makes it a failure with `SHELLMARCH_REQUIRE_FEATURES`).
fn traversals(ctx: &Context, test: &str) -> Vec<Traversal> {
    let mut v = vec![Traversal::ComputeBvh];
    for t in [Traversal::RtPipeline, Traversal::RayQuery] {
        match Traverser::unavailable(ctx, t) {
            None => v.push(t),
            Some(why) => skip_lacking(
                &format!("{test} ({})", t.name()),
                &ctx.features().device_name,
                feature_of(t),
                &why,
            ),
        }
    }
    v
}

/// What a GPU-vs-CPU comparison measured.
struct Agreement {
    cpu: usize,
    gpu: usize,
    mismatched: Vec<(u32, usize, usize, usize)>,
    rec_face_rate: f64,
    worst_t: f64,
    t_close_rate: f64,
}

/// Traverses `mesh` from `cam` on the GPU with `traversal` and with the CPU loop, and compares
/// segment by segment.
fn compare_with(
    ctx: &Context,
    traversal: Traversal,
    name: &str,
    mesh: Mesh,
    cam: &Camera,
) -> Agreement {
    let name = &format!("{name} [{}]", traversal.name());
    let preps = prepare(mesh);
    let shells = upload(ctx, &preps);
    let g = cam.basis();
    let rays = g.gpu_rays();
    let t0 = std::time::Instant::now();
    let (segs, timings) = Traverser::with(ctx, traversal)
        .unwrap()
        .run(ctx, &shells, &rays, &TraverseParams::default())
        .unwrap();
    let gpu_s = t0.elapsed().as_secs_f64();
    let by = group(&segs);
    let (mut n_cpu, mut pairs, mut same_rf, mut compared) = (0, 0, 0, 0);
    let mut worst_t = 0f64;
    let (mut t_values, mut t_close) = (0usize, 0usize);
    let mut mismatched = Vec::new();
    for y in 0..cam.height {
        for x in 0..cam.width {
            let p = y * cam.width + x;
            let d = g.dir(x, y);
            for (c, pc) in preps.iter().enumerate() {
                let want = cpu_segments(pc, g.eye, d);
                let got = by.get(&(p, c as u32)).map_or(&[][..], |v| &v[..]);
                n_cpu += want.len();
                if want.is_empty() && got.is_empty() {
                    continue;
                }
                pairs += 1;
                if want.len() != got.len() {
                    note(&format!(
                        "{name}: count mismatch pixel {p} cluster {c}: cpu {want:?}, gpu {got:?}"
                    ));
                    mismatched.push((p, c, want.len(), got.len()));
                    continue;
                }
                for (w, s) in want.iter().zip(got) {
                    compared += 1;
                    same_rf += (w.rec == s.rec && w.face == s.face) as usize;
                    for (a, b) in [(w.t_in, s.t_in), (w.t_exit, s.t_exit)] {
                        let e = (a - b as f64).abs() / a.abs().max(1e-6);
                        worst_t = worst_t.max(e);
                        t_values += 1;
                        t_close += (e <= 1e-5) as usize;
                    }
                }
            }
        }
    }
    let a = Agreement {
        cpu: n_cpu,
        gpu: segs.len(),
        rec_face_rate: same_rf as f64 / compared.max(1) as f64,
        worst_t,
        t_close_rate: t_close as f64 / t_values.max(1) as f64,
        mismatched,
    };
    note(&format!(
        "{name} {}x{}: {} GPU / {} CPU segments, {}/{pairs} (pixel, cluster) pairs with equal \
         counts, rec/face equal {same_rf}/{compared} ({:.4} %), t within 1e-5 relative \
         {t_close}/{t_values}, max relative |Δt| {worst_t:.2e}; GPU {gpu_s:.2} s, timings {:?}",
        cam.width,
        cam.height,
        a.gpu,
        a.cpu,
        pairs - a.mismatched.len(),
        100.0 * a.rec_face_rate,
        timings.0
    ));
    a
}

/// The agreement the GPU walk must reach: equal counts everywhere, rec/face on 99.9 % of the
/// segments, every t within 1e-4 relative and 99.9 % within 1e-5.
///
/// f32 rays: the eye (relative to the cluster origin) and the direction are rounded by ~1e-7 of
/// the distances, which at a grazing seam moves the crossing by that over tan(angle); on the
/// interleaved lander one seam crossing (2 of 28,960 t values) differs by 1.04e-5 (lavapipe).
fn assert_agrees(name: &str, a: &Agreement, min_segments: usize) {
    assert!(a.cpu >= min_segments, "{name}: too few segments: {}", a.cpu);
    assert!(
        a.mismatched.is_empty(),
        "{name}: segment counts differ (pixel, cluster, cpu, gpu): {:?}",
        a.mismatched
    );
    assert_eq!(a.gpu, a.cpu, "{name}");
    assert!(
        a.rec_face_rate >= 0.999,
        "{name}: rec/face agree on only {:.4} %",
        100.0 * a.rec_face_rate
    );
    assert!(
        a.worst_t <= 1e-4,
        "{name}: t differs by {:.2e} relative",
        a.worst_t
    );
    assert!(
        a.t_close_rate >= 0.999,
        "{name}: only {:.4} % of t within 1e-5 relative",
        100.0 * a.t_close_rate
    );
}

#[test]
fn interleaved_lander_equals_cpu_traversal() {
    let Some(ctx) = gpu("interleaved_lander_equals_cpu_traversal") else {
        return;
    };
    let mesh = lander(&LanderParams {
        elements: 8000,
        clusters: 4,
        partition: Partition::Interleaved,
        seed: 5,
    })
    .unwrap();
    let cam = Camera::framing(&mesh.bounds().unwrap(), 64, 48);
    for t in traversals(ctx, "interleaved_lander_equals_cpu_traversal") {
        let a = compare_with(ctx, t, "interleaved lander", mesh.clone(), &cam);
        // An interleaved ray re-enters every cluster: well over one segment per ray.
        assert_agrees("interleaved lander", &a, 2 * 64 * 48);
    }
    assert_no_validation_errors();
}

#[test]
fn hard_cases_equal_cpu_traversal() {
    let Some(ctx) = gpu("hard_cases_equal_cpu_traversal") else {
        return;
    };
    // Far from the origin (per-cluster origins in f64 on the host), warped quads (shell quad
    // halves), slivers, and seams that do not match.
    for name in [
        "offset_1e5",
        "nonplanar_hex",
        "slivers",
        "seam_gap",
        "seam_overlap",
    ] {
        let mesh = hard_case(name).unwrap();
        let cam = Camera::framing(&mesh.bounds().unwrap(), 40, 32);
        for t in traversals(ctx, "hard_cases_equal_cpu_traversal") {
            let a = compare_with(ctx, t, name, mesh.clone(), &cam);
            assert_agrees(name, &a, 40 * 32 / 4);
        }
    }
    assert_no_validation_errors();
}

#[test]
fn eye_inside_gives_a_flagged_segment_from_the_eye() {
    let Some(ctx) = gpu("eye_inside_gives_a_flagged_segment_from_the_eye") else {
        return;
    };
    let preps = prepare(hard_case("unit_cube_tets").unwrap());
    let shells = upload(ctx, &preps);
    // The eye inside the unit cube, off every element face; the whole view exits the cube.
    let cam = Camera {
        eye: [0.3, 0.4, 0.35],
        target: [0.9, 0.6, 0.7],
        up: [0.0, 0.0, 1.0],
        fovy_deg: 60.0,
        width: 24,
        height: 20,
    };
    let g = cam.basis();
    let rays = g.gpu_rays();
    for t in traversals(ctx, "eye_inside_gives_a_flagged_segment_from_the_eye") {
        eye_inside_with(ctx, t, &preps, &shells, &cam, &rays);
        let a = compare_with(
            ctx,
            t,
            "eye inside the interleaved lander",
            inside_lander(),
            &inside_cam(),
        );
        assert_agrees("eye inside the interleaved lander", &a, 24 * 20);
    }
    assert_no_validation_errors();
}

fn eye_inside_with(
    ctx: &Context,
    t: Traversal,
    preps: &[Prep],
    shells: &[GpuShell],
    cam: &Camera,
    rays: &Rays,
) {
    let g = cam.basis();
    let (segs, _) = Traverser::with(ctx, t)
        .unwrap()
        .run(ctx, shells, rays, &TraverseParams::default())
        .unwrap();
    assert_eq!(segs.len(), rays.len(), "one segment per ray");
    for (p, s) in segs.iter().enumerate() {
        assert_eq!(s.pixel, p as u32);
        assert!(s.face & SEGMENT_EYE_INSIDE != 0 && s.t_in == 0.0, "{s:?}");
        let d: [f64; 3] = rays.dir_at(p as u32).map(|c| c as f64);
        let t1 = (0..3)
            .map(|k| ((if d[k] > 0.0 { 1.0 } else { 0.0 }) - cam.eye[k]) / d[k])
            .fold(f64::INFINITY, f64::min);
        assert!((s.t_exit as f64 - t1).abs() <= 1e-5, "{s:?} vs exit {t1}");
        let want = cpu_segments(
            &preps[0],
            g.eye,
            g.dir(p as u32 % cam.width, p as u32 / cam.width),
        );
        assert_eq!(want.len(), 1);
        assert_eq!((want[0].rec, want[0].face), (s.rec, s.face), "pixel {p}");
    }
}

fn inside_lander() -> Mesh {
    lander(&LanderParams {
        elements: 8000,
        clusters: 4,
        partition: Partition::Interleaved,
        seed: 5,
    })
    .unwrap()
}

/// A camera with its eye inside the lander's bounds (some rays start inside a cluster).
fn inside_cam() -> Camera {
    let b = inside_lander().bounds().unwrap();
    let c = [
        0.5 * (b[0] + b[3]),
        0.5 * (b[1] + b[4]),
        0.5 * (b[2] + b[5]),
    ];
    Camera {
        eye: [c[0] + 0.31 * (b[3] - b[0]), c[1] + 0.07, c[2] + 0.013],
        target: c,
        up: [0.0, 0.0, 1.0],
        fovy_deg: 70.0,
        width: 24,
        height: 20,
    }
}

/// Runs the compute walk and `other` on `mesh` from `cam`; asserts equal segment counts per
/// (pixel, cluster), t within 1e-4 relative (99.9 % within 1e-5); returns (segments, rec/face
/// equal).
fn rt_vs_walk(
    ctx: &Context,
    other: Traversal,
    name: &str,
    mesh: Mesh,
    cam: &Camera,
) -> (usize, usize) {
    let preps = prepare(mesh);
    let shells = upload(ctx, &preps);
    let g = cam.basis();
    let rays = g.gpu_rays();
    let run = |t| {
        let t0 = std::time::Instant::now();
        let (segs, timings) = Traverser::with(ctx, t)
            .unwrap()
            .run(ctx, &shells, &rays, &TraverseParams::default())
            .unwrap();
        (segs, timings, t0.elapsed().as_secs_f64())
    };
    let (walk, wt, ws) = run(Traversal::ComputeBvh);
    let (rt, rtt, rs) = run(other);
    let (a, b) = (group(&walk), group(&rt));
    let keys: std::collections::BTreeSet<_> = a.keys().chain(b.keys()).collect();
    let (mut same, mut n, mut close, mut tn) = (0, 0, 0, 0);
    for k in keys {
        let (x, y) = (
            a.get(k).map_or(&[][..], |v| &v[..]),
            b.get(k).map_or(&[][..], |v| &v[..]),
        );
        assert_eq!(
            x.len(),
            y.len(),
            "{name}: (pixel, cluster) {k:?}: walk {x:?}, rt {y:?}"
        );
        for (s, r) in x.iter().zip(y) {
            n += 1;
            same += (s.rec == r.rec && s.face == r.face) as usize;
            for (p, q) in [(s.t_in, r.t_in), (s.t_exit, r.t_exit)] {
                let e = (p - q).abs() as f64 / (p.abs() as f64).max(1e-6);
                assert!(e <= 1e-4, "{name}: {s:?} vs {r:?}");
                tn += 1;
                close += (e <= 1e-5) as usize;
            }
        }
    }
    assert!(
        close * 1000 >= tn * 999,
        "{name}: t within 1e-5 for {close}/{tn}"
    );
    note(&format!(
        "{} vs compute_bvh, {name} {}x{}: {n} segments, rec/face equal {same}/{n}, t within \
         1e-5 {close}/{tn}; walk {ws:.2} s {:?}; {} {rs:.2} s {:?}",
        other.name(),
        cam.width,
        cam.height,
        wt.0,
        other.name(),
        rtt.0
    ));
    (n, same)
}

#[test]
fn rt_pipeline_equals_compute_walk() {
    let Some(ctx) =
        shellmarch_testkit::gpu("rt_pipeline_equals_compute_walk", &[Feature::RtPipeline])
    else {
        return;
    };
    let cube = Camera {
        eye: [0.5, 0.5, -2.0],
        target: [0.5, 0.5, 0.5],
        up: [0.0, 1.0, 0.0],
        fovy_deg: 40.0,
        width: 33,
        height: 31,
    };
    let lander = inside_lander();
    let lander_cam = Camera::framing(&lander.bounds().unwrap(), 64, 48);
    let mut cases = vec![
        ("unit_cube_tets", hard_case("unit_cube_tets").unwrap(), cube),
        ("interleaved lander", lander, lander_cam),
        ("eye inside the lander", inside_lander(), inside_cam()),
    ];
    for name in [
        "offset_1e5",
        "nonplanar_hex",
        "slivers",
        "seam_gap",
        "seam_overlap",
    ] {
        let m = hard_case(name).unwrap();
        let c = Camera::framing(&m.bounds().unwrap(), 40, 32);
        cases.push((name, m, c));
    }
    let others: Vec<Traversal> = traversals(ctx, "rt_pipeline_equals_compute_walk")
        .into_iter()
        .filter(|&t| t != Traversal::ComputeBvh)
        .collect();
    for other in others {
        let (mut n, mut same) = (0, 0);
        for (name, mesh, cam) in &cases {
            let (a, b) = rt_vs_walk(ctx, other, name, mesh.clone(), cam);
            n += a;
            same += b;
        }
        note(&format!(
            "{} vs compute_bvh overall: rec/face equal {same}/{n}",
            other.name()
        ));
        assert!(
            same * 1000 >= n * 999,
            "{}: rec/face equal for only {same}/{n}",
            other.name()
        );
    }
    assert_no_validation_errors();
}

#[test]
fn traversal_choice_follows_the_probe() {
    let Some(ctx) = gpu("traversal_choice_follows_the_probe") else {
        return;
    };
    let mut f = ctx.features().clone();
    // lavapipe without ray queries (RT pipelines and acceleration structures): the RT pipeline,
    // which has passed the exactness checks there.
    f.device_name = "llvmpipe (LLVM 15.0.6, 256 bits)".into();
    f.driver_name = "llvmpipe".into();
    f.ray_query = false;
    f.ray_tracing_pipeline = true;
    f.acceleration_structure = true;
    let c = choose(&f, None);
    assert!(Traversal::RtPipeline.implemented());
    assert_eq!(c.traversal, Traversal::RtPipeline, "{}", c.reason);
    assert!(c.reason.contains("no ray_query"), "{}", c.reason);
    // An H100 has the same features, but the RT pipeline is not proven on NVIDIA: the compute
    // walk, unless the RT pipeline is asked for by name.
    let mut nv = f.clone();
    nv.device_name = "NVIDIA H100 80GB HBM3".into();
    nv.driver_name = "NVIDIA".into();
    let c = choose(&nv, None);
    assert_eq!(c.traversal, Traversal::ComputeBvh, "{}", c.reason);
    assert_eq!(
        choose(&nv, Some("rt_pipeline")).traversal,
        Traversal::RtPipeline
    );
    // Nothing but compute.
    f.ray_tracing_pipeline = false;
    f.acceleration_structure = false;
    let c = choose(&f, Some("rt_pipeline"));
    assert_eq!(c.traversal, Traversal::ComputeBvh);
    assert!(c.reason.contains("lacks it"), "{}", c.reason);
    assert_eq!(
        choose(&f, Some("compute_bvh")).traversal,
        Traversal::ComputeBvh
    );
    // An H100 asked for ray queries: the error names the device and the extension.
    let mut h100 = ctx.features().clone();
    h100.device_name = "NVIDIA H100 80GB HBM3".into();
    h100.ray_query = false;
    h100.ray_tracing_pipeline = true;
    h100.acceleration_structure = true;
    let why = unavailable_on(&h100, true, false, Traversal::RayQuery).expect("no ray queries");
    assert!(
        why.contains("NVIDIA H100 80GB HBM3") && why.contains("VK_KHR_ray_query"),
        "{why}"
    );
    assert_eq!(
        unavailable_on(&h100, true, false, Traversal::RtPipeline),
        None
    );
    assert_eq!(
        unavailable_on(&h100, true, false, Traversal::ComputeBvh),
        None
    );
    h100.ray_tracing_pipeline = false;
    let why = unavailable_on(&h100, false, false, Traversal::RtPipeline).unwrap();
    assert!(why.contains("VK_KHR_ray_tracing_pipeline"), "{why}");
    // Ray queries come first where the device lists them.
    f.ray_query = true;
    f.ray_tracing_pipeline = true;
    f.acceleration_structure = true;
    assert_eq!(choose(&f, None).traversal, Traversal::RayQuery);
    assert_eq!(
        choose(&f, Some("rt_pipeline")).traversal,
        Traversal::RtPipeline
    );
    // This device as probed (lavapipe: ray queries and RT pipelines, so ray queries), and the
    // environment override.
    let own = ctx.features();
    let want = if ctx.ray_query() {
        Traversal::RayQuery
    } else if ctx.ray_tracing() && rt_pipeline_proven_on(own) {
        Traversal::RtPipeline
    } else {
        Traversal::ComputeBvh
    };
    let env = std::env::var("SHELLMARCH_TRAVERSAL").ok();
    let env_choice = choose(own, env.as_deref()).traversal;
    if env.is_none() {
        assert_eq!(env_choice, want, "{}", choose(own, None).reason);
    }
    let opts = TraversalOptions {
        traversal: env.clone(),
        ..Default::default()
    };
    assert_eq!(Traverser::new(ctx, &opts).unwrap().traversal(), env_choice);
    if !ctx.ray_query() {
        // Asking for ray queries where there are none is an error naming device and extension.
        let e = Traverser::with(ctx, Traversal::RayQuery)
            .err()
            .expect("no ray queries");
        let msg = e.to_string();
        assert!(
            msg.contains(&own.device_name) && msg.contains("ray"),
            "{msg}"
        );
    }
    if own.is_software && !ctx.ray_query() {
        skip_lacking(
            "traversal_choice_follows_the_probe (ray_query on lavapipe)",
            &own.device_name,
            Feature::RayQuery,
            "lavapipe without VK_KHR_ray_query: Mesa < 25?",
        );
    }
    let forced = choose(own, Some("compute_bvh"));
    assert_eq!(forced.traversal, Traversal::ComputeBvh, "{}", forced.reason);
    note(&format!(
        "traversal on this device: {}",
        shellmarch_gpu::traverse::choose_for(ctx, &TraversalOptions::default()).reason
    ));
}
