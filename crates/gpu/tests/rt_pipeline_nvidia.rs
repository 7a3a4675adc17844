//! Diagnostic for the ray-tracing-pipeline traversal (`shaders/traverse_rt.wgsl`) on devices
//! whose hardware traversal differs from lavapipe's (an NVIDIA H100 failed
//! `crates/render/tests/path_length_offset.rs` with rt_pipeline only: a segment dropped or
//! shortened, "lost segments 0").
//!
//! On the interleaved lander of path_length_offset.rs (3,000 elements, 4 clusters, seed 3; the
//! same cameras: oblique outside, translated by 1e5, eye inside) this compares, per (pixel,
//! cluster), the segment lists of rt_pipeline and compute_bvh with the CPU traversal (f64, the
//! spec) and prints every mismatch: pixel, cluster, the three lists, the shader's diagnostic flags
//! for that slot ([`RtDiag`]: searches that gave up at max_iters, exits dropped with no entry,
//! hits taken without an exact owner, the same primitive reported again after a skip, ...), and
//! for the first few mismatching pixels the full trace log (every hardware trace: tmin, tmax, hit
//! t, primitive, hit kind; every search result). Then it reruns with 1024 skips per search to
//! show whether give-ups are a skip-budget problem.
//!
//! Fails if rt_pipeline disagrees with the CPU on a (pixel, cluster) where compute_bvh agrees,
//! if any search gave up, or if a lost segment is not counted by the diagnostics.
//!
//! `SHELLMARCH_RT_DIAG_BIG=elements,clusters,width` adds a larger interleaved lander (square
//! image) for real GPUs. GPU absent: prints SKIP (a failure with `SHELLMARCH_REQUIRE_GPU=1`);
//! without the RT pipeline, SKIP.
//!
//! On the H100: build here with `cargo test --release -p shellmarch-gpu --test
//! rt_pipeline_nvidia --no-run` (prints the binary's path), copy it, run it with
//! `SHELLMARCH_REQUIRE_GPU=1 <binary> --nocapture --test-threads 1`.

mod common;

use std::collections::BTreeMap;

use common::{cpu_segments, prepare, CpuSeg as Seg};

use rayon::prelude::*;
use shellmarch_generate::{lander, LanderParams, Partition};
use shellmarch_gpu::traverse::{GpuShell, Traversal, TraverseParams, Traverser};
use shellmarch_gpu::traverse_rt::{run_with_diag, RtDiag, RT_MAX_SKIPS};
use shellmarch_gpu::GpuSegment;
use shellmarch_mesh::Mesh;
use shellmarch_render::camera::Camera;
use shellmarch_vk::Context;

fn note(msg: &str) {
    use std::io::Write as _;
    let _ = writeln!(std::io::stderr(), "{msg}");
}

fn group(segs: &[GpuSegment]) -> BTreeMap<(u32, u32), Vec<Seg>> {
    let mut m: BTreeMap<(u32, u32), Vec<Seg>> = BTreeMap::new();
    for s in segs {
        m.entry((s.pixel, s.cluster)).or_default().push(Seg {
            rec: s.rec,
            face: s.face,
            t_in: s.t_in as f64,
            t_exit: s.t_exit as f64,
        });
    }
    m
}

fn fmt(v: &[Seg]) -> String {
    let s: Vec<String> = v
        .iter()
        .map(|s| format!("[{:.6}, {:.6}]", s.t_in, s.t_exit))
        .collect();
    format!("{} seg {}", v.len(), s.join(" "))
}

/// Whether `got` agrees with `want`: same count, every t within `tol`.
fn agrees(want: &[Seg], got: &[Seg], tol: f64) -> bool {
    want.len() == got.len()
        && want
            .iter()
            .zip(got)
            .all(|(w, g)| (w.t_in - g.t_in).abs() <= tol && (w.t_exit - g.t_exit).abs() <= tol)
}

fn length(v: &[Seg]) -> f64 {
    v.iter().map(|s| s.t_exit - s.t_in).sum()
}

fn translated(mesh: &Mesh, off: f64) -> Mesh {
    let mut m = mesh.clone();
    for c in &mut m.clusters {
        for p in &mut c.positions {
            p.iter_mut().for_each(|x| *x += off);
        }
    }
    m
}

fn shift(cam: &Camera, off: f64) -> Camera {
    Camera {
        eye: cam.eye.map(|x| x + off),
        target: cam.target.map(|x| x + off),
        ..*cam
    }
}

fn mesh(elements: usize, clusters: usize) -> Mesh {
    lander(&LanderParams {
        elements,
        clusters,
        partition: Partition::Interleaved,
        seed: 3,
    })
    .unwrap()
}

fn outside_cam(m: &Mesh, w: u32, h: u32) -> Camera {
    let b = m.bounds().unwrap();
    let mut cam = Camera::framing(&b, w, h);
    cam.eye = [
        cam.eye[0] + 0.17 * (b[3] - b[0]),
        cam.eye[1] + 0.23 * (b[4] - b[1]),
        cam.eye[2] + 0.11 * (b[5] - b[2]),
    ];
    cam
}

fn inside_cam(m: &Mesh) -> Camera {
    let b = m.bounds().unwrap();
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
        width: 32,
        height: 24,
    }
}

/// What one case found.
#[derive(Default, Debug)]
struct Found {
    /// (pixel, cluster) slots where rt_pipeline disagrees with the CPU but compute_bvh agrees.
    rt_only: usize,
    /// Slots where rt_pipeline disagrees with the CPU.
    rt_bad: usize,
    /// Slots where compute_bvh disagrees with the CPU.
    walk_bad: usize,
    /// rt_only slots with fewer rt segments than the CPU whose diagnostic flags show no loss.
    uncounted_losses: usize,
    /// Searches that gave up (RT_MAX_SKIPS).
    gave_up: u32,
}

fn case(ctx: &Context, name: &str, mesh: Mesh, cam: &Camera, uncull: bool) -> Found {
    let name = &format!("{name}{}", if uncull { " [uncull]" } else { "" });
    let b = mesh.bounds().unwrap();
    let diameter = ((b[3] - b[0]).powi(2) + (b[4] - b[1]).powi(2) + (b[5] - b[2]).powi(2)).sqrt();
    let tol = 1e-4 * diameter;
    let preps = prepare(mesh);
    let shells: Vec<GpuShell> = preps
        .iter()
        .map(|c| GpuShell::upload(ctx, &c.bvh, &c.cluster, &c.topo, &c.frame).unwrap())
        .collect();
    let g = cam.basis();
    let rays = g.gpu_rays();
    let params = TraverseParams::default();
    let (walk, _) = Traverser::with(ctx, Traversal::ComputeBvh)
        .unwrap()
        .run(ctx, &shells, &rays, &params)
        .unwrap();
    let (rt, timings, diag) =
        run_with_diag(ctx, &shells, &rays, &params, RT_MAX_SKIPS, None, uncull).unwrap();
    let (walk, rt) = (group(&walk), group(&rt));
    let nc = preps.len() as u32;
    let pixels = cam.width * cam.height;
    let cpu: Vec<Vec<Vec<Seg>>> = (0..pixels)
        .into_par_iter()
        .map(|p| {
            let d = g.dir(p % cam.width, p / cam.width);
            preps.iter().map(|pc| cpu_segments(pc, g.eye, d)).collect()
        })
        .collect();
    let mut f = Found {
        gave_up: diag.exit_gave_up + diag.entry_gave_up,
        ..Found::default()
    };
    let (mut n_cpu, mut n_rt, mut len_cpu, mut len_rt) = (0usize, 0usize, 0f64, 0f64);
    let mut flag_hist: BTreeMap<String, usize> = BTreeMap::new();
    let mut logged = Vec::new();
    for p in 0..pixels {
        for c in 0..nc {
            let want = &cpu[p as usize][c as usize];
            let empty = Vec::new();
            let w = walk.get(&(p, c)).unwrap_or(&empty);
            let r = rt.get(&(p, c)).unwrap_or(&empty);
            n_cpu += want.len();
            n_rt += r.len();
            len_cpu += length(want);
            len_rt += length(r);
            let flags = diag.flags.get((p * nc + c) as usize).copied().unwrap_or(0);
            if flags != 0 {
                *flag_hist.entry(RtDiag::describe(flags)).or_default() += 1;
            }
            let (wok, rok) = (agrees(want, w, tol), agrees(want, r, tol));
            f.walk_bad += !wok as usize;
            f.rt_bad += !rok as usize;
            if rok {
                continue;
            }
            if wok {
                f.rt_only += 1;
            }
            // Bits 0..=3: give-ups and dropped exits.
            let lost_flagged = flags & 0b1111 != 0;
            if r.len() < want.len() && !lost_flagged {
                f.uncounted_losses += 1;
            }
            note(&format!(
                "{name}: MISMATCH pixel {p} ({}, {}) cluster {c}: walk {}, length cpu {:.6} rt \
                 {:.6}, flags [{}]\n    cpu  {}\n    walk {}\n    rt   {}",
                p % cam.width,
                p / cam.width,
                if wok { "agrees" } else { "ALSO differs" },
                length(want),
                length(r),
                RtDiag::describe(flags),
                fmt(want),
                fmt(w),
                fmt(r)
            ));
            if logged.len() < 6 && !logged.contains(&p) {
                logged.push(p);
            }
        }
    }
    note(&format!(
        "{name} {}x{} on {}: cpu {n_cpu} segments (length {len_cpu:.4}), rt {n_rt} ({len_rt:.4}); \
         slots differing from cpu: rt {} (rt only {}), walk {}; uncounted rt losses {}; \
         diag: {}; rt timings {:?}",
        cam.width,
        cam.height,
        ctx.features().device_name,
        f.rt_bad,
        f.rt_only,
        f.walk_bad,
        f.uncounted_losses,
        diag.summary(),
        timings.0
    ));
    note(&format!("{name}: slots by diagnostic flags: {flag_hist:?}"));
    // SHELLMARCH_RT_DIAG_PIXEL=p: also print that pixel's lists and trace log.
    if let Some(p) = std::env::var("SHELLMARCH_RT_DIAG_PIXEL")
        .ok()
        .and_then(|v| v.parse::<u32>().ok())
        .filter(|&p| p < pixels)
    {
        for c in 0..nc {
            let empty = Vec::new();
            note(&format!(
                "{name}: pixel {p} cluster {c}:\n    cpu  {}\n    walk {}\n    rt   {}",
                fmt(&cpu[p as usize][c as usize]),
                fmt(walk.get(&(p, c)).unwrap_or(&empty)),
                fmt(rt.get(&(p, c)).unwrap_or(&empty))
            ));
        }
        if !logged.contains(&p) {
            logged.push(p);
        }
    }
    for &p in &logged {
        let (_, _, d) =
            run_with_diag(ctx, &shells, &rays, &params, RT_MAX_SKIPS, Some(p), uncull).unwrap();
        note(&format!(
            "{name}: trace log of pixel {p} ({} entries; code 1 exit trace, 2 entry trace, 17/18 \
             search result [tmin tmax = t_lo t_hi]):",
            d.log.len()
        ));
        for e in &d.log {
            note(&format!(
                "    c{} code {:2} it {:2} tmin {:.9e} tmax {:.9e} t {:.9e} prim {} kind {:#x}",
                e.cluster,
                e.code,
                e.it,
                e.tmin,
                e.tmax,
                e.t,
                e.prim as i64
                    - if e.prim == u32::MAX {
                        u32::MAX as i64 + 1
                    } else {
                        0
                    },
                e.kind
            ));
        }
    }
    if f.gave_up > 0 || f.rt_bad > 0 {
        // Does a larger skip budget change anything?
        let (rt2, _, d2) = run_with_diag(ctx, &shells, &rays, &params, 1024, None, uncull).unwrap();
        let rt2 = group(&rt2);
        let mut bad2 = 0;
        for p in 0..pixels {
            for c in 0..nc {
                let empty = Vec::new();
                let r = rt2.get(&(p, c)).unwrap_or(&empty);
                bad2 += !agrees(&cpu[p as usize][c as usize], r, tol) as usize;
            }
        }
        note(&format!(
            "{name}: with 1024 skips per search: slots differing from cpu {bad2} (was {}); diag: {}",
            f.rt_bad,
            d2.summary()
        ));
    }
    f
}

#[test]
fn rt_pipeline_segments_equal_cpu_where_the_walk_does() {
    let Some(ctx) = shellmarch_testkit::gpu(
        "rt_pipeline_segments_equal_cpu_where_the_walk_does",
        &[shellmarch_testkit::Feature::RtPipeline],
    ) else {
        return;
    };
    let m = mesh(3000, 4);
    let out = outside_cam(&m, 40, 32);
    let mut cases = vec![
        ("lander, origin", m.clone(), out),
        ("lander, +1e5", translated(&m, 1e5), shift(&out, 1e5)),
        ("lander, eye inside", m.clone(), inside_cam(&m)),
    ];
    if let Ok(big) = std::env::var("SHELLMARCH_RT_DIAG_BIG") {
        let v: Vec<usize> = big.split(',').map(|x| x.trim().parse().unwrap()).collect();
        let bm = mesh(v[0], v[1]);
        let cam = outside_cam(&bm, v[2] as u32, v[2] as u32);
        cases.push(("big lander", bm, cam));
    }
    // Off lavapipe, also the experimental uncull traces (printed, not asserted) for comparison.
    let other = !shellmarch_gpu::traverse::rt_pipeline_proven_on(ctx.features())
        || std::env::var("SHELLMARCH_RT_DIAG_UNCULL").is_ok_and(|v| v == "1");
    let mut all = Vec::new();
    for (name, mesh, cam) in cases {
        if other {
            let f = case(ctx, name, mesh.clone(), &cam, true);
            note(&format!("{name} [uncull]: {f:?}"));
        }
        let f = case(ctx, name, mesh, &cam, false);
        all.push((name, f));
    }
    for (name, f) in &all {
        note(&format!("{name}: {f:?}"));
    }
    for (name, f) in &all {
        assert_eq!(
            f.rt_only, 0,
            "{name}: rt_pipeline disagrees with the CPU where compute_bvh agrees: {f:?}"
        );
        assert_eq!(f.gave_up, 0, "{name}: searches gave up at max_iters: {f:?}");
        assert_eq!(
            f.uncounted_losses, 0,
            "{name}: rt_pipeline lost segments its diagnostics did not count: {f:?}"
        );
    }
}

/// `choose` prefers rt_pipeline on lavapipe only: on NVIDIA it is slower than the compute walk
/// (docs/performance.md), so compute_bvh, with the reason in the log line, unless asked for by
/// name.
#[test]
fn choose_prefers_rt_pipeline_only_where_it_is_proven() {
    let Some(ctx) =
        shellmarch_testkit::gpu("choose_prefers_rt_pipeline_only_where_it_is_proven", &[])
    else {
        return;
    };
    use shellmarch_gpu::traverse::{choose, rt_pipeline_proven_on};
    let mut f = ctx.features().clone();
    f.ray_query = false;
    f.ray_tracing_pipeline = true;
    f.acceleration_structure = true;
    f.device_name = "llvmpipe (LLVM 15.0.6, 256 bits)".into();
    f.driver_name = "llvmpipe".into();
    assert!(rt_pipeline_proven_on(&f));
    assert_eq!(choose(&f, None).traversal, Traversal::RtPipeline);
    f.device_name = "NVIDIA H100 80GB HBM3".into();
    f.driver_name = "NVIDIA".into();
    assert!(!rt_pipeline_proven_on(&f));
    let c = choose(&f, None);
    assert_eq!(c.traversal, Traversal::ComputeBvh, "{}", c.reason);
    assert!(
        c.reason
            .contains("rt_pipeline is slower than the compute walk on NVIDIA"),
        "{}",
        c.reason
    );
    let c = choose(&f, Some("rt_pipeline"));
    assert_eq!(c.traversal, Traversal::RtPipeline, "{}", c.reason);
}
