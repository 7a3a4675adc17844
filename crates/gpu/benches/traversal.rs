//! Rays/s of every shell traversal on one generated lander (issue 5's benchmark):
//! `cpu` (obvhs `ShellBvh::trace_with` + the exact crossing test, the loop of
//! `shellmarch_render::frame::render_fragments` without marching, rayon over rows),
//! `compute_bvh`, `rt_pipeline` and `ray_query` (where the device has them).
//!
//! ```text
//! cargo xtask bench traversal [--elements N] [--clusters C] [--partition graph|interleaved|sfc]
//!     [--size S | --size WxH] [--traversals cpu,compute_bvh,rt_pipeline,ray_query] [--reps R]
//!     [--threads T] [--no-gpu] [--seed S] [--show-mismatches N]
//! ```
//!
//! Per traversal it prints one `RESULT {json}` line and a table row: median wall time of
//! `Traverser::run` over `--reps` runs after one warm-up (which builds the acceleration
//! structures; their build time is reported apart), rays/s and segments/s on that wall time and on
//! the summed GPU timestamps of the traversal dispatches (count, scan, write), and the error
//! against the CPU traversal (the reference, f64): per (pixel, cluster) segment-count differences
//! (`lost` = CPU segments missing, `extra` = surplus) and, where counts agree, the largest
//! |Δt| of entry and exit (absolute, and over the scene diameter). The CPU row's `lost` counts
//! exits for which its own backward trace found no entry (holes). A traversal the device lacks
//! prints `SKIP <name>: <reason>`.
//!
//! The GPU is the device `shellmarch_vk` picks (a hardware GPU first; `SHELLMARCH_DEVICE`
//! overrides; lavapipe when it is the only one).

use std::time::Instant;

use rayon::prelude::*;
use shellmarch_generate::{lander, LanderParams, Partition};
use shellmarch_gpu::traverse::{GpuShell, Rays, Traversal, TraverseParams, Traverser};
use shellmarch_march::{crossing, Crossing, RayFrame};
use shellmarch_mesh::{Cluster, GpuFrame};
use shellmarch_render::camera::Camera;
use shellmarch_shell_bvh::ShellBvh;
use shellmarch_topology::Topology;
use shellmarch_vk::{Context, DeviceRequest, GpuSegment};

struct Args {
    elements: usize,
    clusters: usize,
    partition: Partition,
    width: u32,
    height: u32,
    traversals: Vec<String>,
    reps: usize,
    threads: Option<usize>,
    no_gpu: bool,
    seed: u64,
    show: usize,
}

fn parse() -> Args {
    let mut a = Args {
        elements: 8000,
        clusters: 4,
        partition: Partition::Graph,
        width: 128,
        height: 128,
        traversals: ["cpu", "compute_bvh", "rt_pipeline", "ray_query"]
            .map(String::from)
            .to_vec(),
        reps: 3,
        threads: None,
        no_gpu: false,
        seed: 1,
        show: 0,
    };
    let mut it = std::env::args().skip(1);
    while let Some(k) = it.next() {
        let mut val = || {
            it.next()
                .unwrap_or_else(|| panic!("{k} needs a value (see the bench's doc comment)"))
        };
        match k.as_str() {
            // `cargo bench` passes --bench to harness = false binaries.
            "--bench" => {}
            "--elements" => a.elements = val().parse().expect("--elements N"),
            "--clusters" => a.clusters = val().parse().expect("--clusters C"),
            "--seed" => a.seed = val().parse().expect("--seed S"),
            "--partition" => {
                let v = val();
                a.partition = *Partition::ALL
                    .iter()
                    .find(|p| p.name() == v)
                    .unwrap_or_else(|| panic!("unknown partition {v}"));
            }
            "--size" => {
                let v = val();
                let (w, h) = v.split_once('x').unwrap_or((&v, &v));
                a.width = w.parse().expect("--size S or WxH");
                a.height = h.parse().expect("--size S or WxH");
            }
            "--traversals" => a.traversals = val().split(',').map(String::from).collect(),
            "--reps" => a.reps = val().parse::<usize>().expect("--reps R").max(1),
            "--threads" => a.threads = Some(val().parse().expect("--threads T")),
            "--no-gpu" => a.no_gpu = true,
            "--show-mismatches" => a.show = val().parse().expect("--show-mismatches N"),
            other => panic!("unknown argument {other} (see the bench's doc comment)"),
        }
    }
    a
}

/// One cluster prepared as the renderer does.
struct Prep {
    cluster: Cluster,
    topo: Topology,
    bvh: ShellBvh,
    frame: GpuFrame,
    bounds: [f64; 6],
}

/// A segment (pixel, cluster index, rec, face, t_in, t_exit).
#[derive(Clone, Copy, Debug)]
struct Seg {
    pixel: u32,
    cluster: u32,
    t_in: f64,
    t_exit: f64,
}

/// `render_fragments`' slab test on the cluster bounds.
fn slab(b: &[f64; 6], o: [f64; 3], d: [f64; 3]) -> Option<(f64, f64)> {
    let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
    for k in 0..3 {
        let pad = 1e-9
            * (b[k + 3] - b[k])
                .abs()
                .max(b[k].abs().max(b[k + 3].abs()) * 1e-6);
        let (lo, hi) = (b[k] - pad, b[k + 3] + pad);
        if d[k] == 0.0 {
            if o[k] < lo || o[k] > hi {
                return None;
            }
            continue;
        }
        let a = (lo - o[k]) / d[k];
        let c = (hi - o[k]) / d[k];
        t0 = t0.max(a.min(c));
        t1 = t1.min(a.max(c));
    }
    (t1 >= t0).then_some((t0, t1))
}

/// The CPU traversal of one ray through one cluster (the loop of `render_fragments` without
/// marching): pushes its segments, returns the holes (exits with no entry, not the first).
fn cpu_ray(pc: &Prep, c: u32, pixel: u32, eye: [f64; 3], d: [f64; 3], out: &mut Vec<Seg>) -> u64 {
    let Some((_, tb1)) = slab(&pc.bounds, eye, d) else {
        return 0;
    };
    let ray = RayFrame::new(eye, d);
    let gid = &pc.cluster.global_ids;
    let cross = |tri: u32| {
        let st = pc.topo.shell.tris[tri as usize];
        let g = st.v.map(|v| gid[v as usize]);
        crossing(&ray, *pc.bvh.triangle(tri), g)
    };
    let mut holes = 0;
    let mut t = 0.0f64;
    for _ in 0..100_000 {
        let t_prev = t;
        let exit = pc.bvh.trace_with(eye, d, |tri| match cross(tri) {
            Some((tt, Crossing::Exit)) if tt > t_prev && tt <= tb1 * (1.0 + 1e-9) + 1e-9 => {
                Some(tt)
            }
            _ => None,
        });
        let Some(exit) = exit else { break };
        let pe = ray.at(exit.t);
        let eps = 1e-10 * exit.t.abs().max(1.0);
        let nd = [-d[0], -d[1], -d[2]];
        let back = pc.bvh.trace_with(pe, nd, |tri| match cross(tri) {
            Some((tt, Crossing::Entry)) if tt >= t_prev - eps && tt < exit.t - eps => {
                Some(exit.t - tt)
            }
            _ => None,
        });
        if let Some(back) = back {
            let t_in = cross(back.tri)
                .map_or(exit.t - back.t, |c| c.0)
                .max(t_prev)
                .min(exit.t);
            out.push(Seg {
                pixel,
                cluster: c,
                t_in,
                t_exit: exit.t,
            });
        } else if t_prev == 0.0 {
            let touch = pc.bvh.trace_with(pe, nd, |tri| match cross(tri) {
                Some((tt, Crossing::Entry)) if (tt - exit.t).abs() <= eps => {
                    Some((exit.t - tt).abs())
                }
                _ => None,
            });
            if touch.is_none() {
                out.push(Seg {
                    pixel,
                    cluster: c,
                    t_in: 0.0,
                    t_exit: exit.t,
                });
            }
        } else {
            holes += 1;
        }
        t = exit.t;
    }
    holes
}

/// The CPU traversal of every ray: segments sorted by (pixel, cluster, t_in), and holes.
fn cpu_traverse(preps: &[Prep], cam: &Camera) -> (Vec<Seg>, u64) {
    let g = cam.basis();
    let rows: Vec<(Vec<Seg>, u64)> = (0..cam.height)
        .into_par_iter()
        .map(|y| {
            let mut out = Vec::new();
            let mut holes = 0;
            for x in 0..cam.width {
                let d = g.dir(x, y);
                let p = y * cam.width + x;
                for (c, pc) in preps.iter().enumerate() {
                    holes += cpu_ray(pc, c as u32, p, g.eye, d, &mut out);
                }
            }
            (out, holes)
        })
        .collect();
    let holes = rows.iter().map(|r| r.1).sum();
    (rows.into_iter().flat_map(|r| r.0).collect(), holes)
}

/// The error of `got` against the CPU reference `want` (both sorted by pixel, cluster, t).
#[derive(Default, Debug)]
struct Error {
    lost: u64,
    extra: u64,
    max_dt: f64,
    /// Over the (pixel, cluster) pairs whose segment counts differ: the largest path-length
    /// difference (Σ reference lengths − Σ lengths); ≲ 1e-5 means the f32 traversals' designed
    /// drop of segments shorter than 2.5e-7·t (zero-length touches) or two touching segments
    /// merged.
    lost_len: f64,
}

fn compare(want: &[Seg], got: &[Seg], show: usize, name: &str) -> Error {
    let mut shown = 0;
    let mut e = Error::default();
    let key = |s: &Seg| (s.pixel, s.cluster);
    let (mut i, mut j) = (0, 0);
    while i < want.len() || j < got.len() {
        let k = match (want.get(i), got.get(j)) {
            (Some(a), Some(b)) => key(a).min(key(b)),
            (Some(a), None) => key(a),
            (None, Some(b)) => key(b),
            (None, None) => unreachable!(),
        };
        let i0 = i;
        while i < want.len() && key(&want[i]) == k {
            i += 1;
        }
        let j0 = j;
        while j < got.len() && key(&got[j]) == k {
            j += 1;
        }
        let (w, g) = (&want[i0..i], &got[j0..j]);
        let pair_dt = if w.len() == g.len() {
            w.iter()
                .zip(g)
                .map(|(a, b)| (a.t_in - b.t_in).abs().max((a.t_exit - b.t_exit).abs()))
                .fold(0.0, f64::max)
        } else {
            0.0
        };
        if (w.len() != g.len() || pair_dt > 1e-3) && shown < show {
            shown += 1;
            let f = |v: &[Seg]| v.iter().map(|s| (s.t_in, s.t_exit)).collect::<Vec<_>>();
            println!(
                "MISMATCH {name} pixel {} cluster {}: cpu {:?} vs {:?}",
                k.0,
                k.1,
                f(w),
                f(g)
            );
        }
        if w.len() == g.len() {
            for (a, b) in w.iter().zip(g) {
                e.max_dt = e
                    .max_dt
                    .max((a.t_in - b.t_in).abs())
                    .max((a.t_exit - b.t_exit).abs());
            }
        } else {
            let len = |v: &[Seg]| v.iter().map(|s| s.t_exit - s.t_in).sum::<f64>();
            e.lost_len = e.lost_len.max((len(w) - len(g)).abs());
            if w.len() > g.len() {
                e.lost += (w.len() - g.len()) as u64;
            } else {
                e.extra += (g.len() - w.len()) as u64;
            }
        }
    }
    e
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

struct Row {
    name: String,
    device: String,
    wall_s: f64,
    kernel_s: Option<f64>,
    build_s: Option<f64>,
    segments: usize,
    err: Error,
}

fn main() {
    let a = parse();
    if let Some(t) = a.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build_global()
            .expect("rayon pool");
    }
    let threads = rayon::current_num_threads();
    let t0 = Instant::now();
    let mesh = lander(&LanderParams {
        elements: a.elements,
        clusters: a.clusters,
        partition: a.partition,
        seed: a.seed,
    })
    .expect("lander");
    let gen_s = t0.elapsed().as_secs_f64();
    let bounds = mesh.bounds().expect("non-empty mesh");
    let diam = ((bounds[3] - bounds[0]).powi(2)
        + (bounds[4] - bounds[1]).powi(2)
        + (bounds[5] - bounds[2]).powi(2))
    .sqrt();
    let qe = GpuFrame::quantum_exp_for_extent(
        (bounds[3] - bounds[0])
            .max(bounds[4] - bounds[1])
            .max(bounds[5] - bounds[2]),
    );
    let elements = mesh.elements();
    let t0 = Instant::now();
    let preps: Vec<Prep> = mesh
        .clusters
        .into_par_iter()
        .map(|cluster| {
            let topo = shellmarch_topology::build(&cluster).expect("topology");
            let tris: Vec<[u32; 3]> = topo.shell.tris.iter().map(|t| t.v).collect();
            let bvh = ShellBvh::build(&cluster.positions, &tris);
            let bounds = cluster.bounds().expect("non-empty cluster");
            let frame = GpuFrame::for_cluster(&bounds, qe);
            Prep {
                cluster,
                topo,
                bvh,
                frame,
                bounds,
            }
        })
        .collect();
    let prep_s = t0.elapsed().as_secs_f64();
    let shell_tris: usize = preps.iter().map(|p| p.topo.shell.tris.len()).sum();
    let cam = Camera::framing(&bounds, a.width, a.height);
    let rays_n = a.width as u64 * a.height as u64;
    println!(
        "lander {elements} elements ({} requested), {} clusters ({}), {shell_tris} shell triangles, \
         diameter {diam:.4}; {}x{} = {rays_n} rays; generate {gen_s:.2} s, topology+BVH {prep_s:.2} \
         s; CPU threads {threads}",
        a.elements,
        preps.len(),
        a.partition.name(),
        a.width,
        a.height,
    );

    // The reference: the CPU traversal (timed as the `cpu` row when asked for).
    let mut times = Vec::new();
    let mut reference = None;
    let reps = if a.traversals.iter().any(|t| t == "cpu") {
        a.reps
    } else {
        1
    };
    for _ in 0..reps {
        let t = Instant::now();
        let r = cpu_traverse(&preps, &cam);
        times.push(t.elapsed().as_secs_f64());
        reference = Some(r);
    }
    let (want, holes) = reference.expect("one run");
    let mut rows = Vec::new();
    if a.traversals.iter().any(|t| t == "cpu") {
        rows.push(Row {
            name: "cpu".into(),
            device: format!("CPU, {threads} threads (obvhs)"),
            wall_s: median(times),
            kernel_s: None,
            build_s: None,
            segments: want.len(),
            err: Error {
                lost: holes,
                extra: 0,
                max_dt: 0.0,
                lost_len: 0.0,
            },
        });
    }

    let gpu_names: Vec<&String> = a.traversals.iter().filter(|t| *t != "cpu").collect();
    if !gpu_names.is_empty() && !a.no_gpu {
        match Context::new(&DeviceRequest::ANY) {
            Err(e) => println!("SKIP gpu traversals: no Vulkan device: {e}"),
            Ok(ctx) => {
                let dev = format!(
                    "{} ({})",
                    ctx.features().device_name,
                    ctx.features().driver_info
                );
                let shells: Vec<GpuShell> = preps
                    .iter()
                    .map(|p| {
                        GpuShell::upload(&ctx, &p.bvh, &p.cluster, &p.topo, &p.frame)
                            .expect("shell upload")
                    })
                    .collect();
                let g = cam.basis();
                let rays = Rays::from_fn(g.eye, cam.width, cam.height, |x, y| g.dir(x, y));
                for name in gpu_names {
                    let t = match name.as_str() {
                        "compute_bvh" => Traversal::ComputeBvh,
                        "rt_pipeline" => Traversal::RtPipeline,
                        "ray_query" => Traversal::RayQuery,
                        other => panic!("unknown traversal {other}"),
                    };
                    if let Some(why) = Traverser::unavailable(&ctx, t) {
                        println!("SKIP {name}: {why}");
                        continue;
                    }
                    let tr = Traverser::with(&ctx, t).expect("traverser");
                    let prm = TraverseParams::default();
                    // Warm-up: builds the acceleration structures (timed apart).
                    let (_, warm) = tr.run(&ctx, &shells, &rays, &prm).expect("traversal");
                    let build_ms: f64 = warm
                        .0
                        .iter()
                        .filter(|(k, _)| k.contains("build"))
                        .map(|(_, v)| v)
                        .sum();
                    let mut walls = Vec::new();
                    let mut kernels = Vec::new();
                    let mut segs: Vec<GpuSegment> = Vec::new();
                    for _ in 0..a.reps {
                        let t = Instant::now();
                        let (s, tm) = tr.run(&ctx, &shells, &rays, &prm).expect("traversal");
                        walls.push(t.elapsed().as_secs_f64());
                        kernels.push(
                            tm.0.iter()
                                .filter(|(k, _)| !k.contains("build"))
                                .map(|(_, v)| v)
                                .sum::<f64>()
                                * 1e-3,
                        );
                        segs = s;
                    }
                    let got: Vec<Seg> = segs
                        .iter()
                        .map(|s| Seg {
                            pixel: s.pixel,
                            cluster: s.cluster,
                            t_in: s.t_in as f64,
                            t_exit: s.t_exit as f64,
                        })
                        .collect();
                    rows.push(Row {
                        name: name.clone(),
                        device: dev.clone(),
                        wall_s: median(walls),
                        kernel_s: Some(median(kernels)),
                        build_s: (build_ms > 0.0).then_some(build_ms * 1e-3),
                        segments: got.len(),
                        err: compare(&want, &got, a.show, name),
                    });
                }
            }
        }
    }

    println!(
        "| traversal | device | wall s | rays/s | kernel s | rays/s (kernel) | segments | \
         segments/s | lost (max path-length Δ) | extra | max abs Δt | max abs Δt / diameter | AS build s |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    let fmt = |x: Option<f64>, p: usize| x.map_or("–".to_string(), |v| format!("{v:.p$}"));
    for r in &rows {
        let rps = rays_n as f64 / r.wall_s;
        let krps = r.kernel_s.map(|k| rays_n as f64 / k);
        println!(
            "| {} | {} | {:.4} | {:.3e} | {} | {} | {} | {:.3e} | {} ({:.1e}) | {} | {:.2e} | {:.2e} | {} |",
            r.name,
            r.device,
            r.wall_s,
            rps,
            fmt(r.kernel_s, 4),
            krps.map_or("–".into(), |v| format!("{v:.3e}")),
            r.segments,
            r.segments as f64 / r.wall_s,
            r.err.lost,
            r.err.lost_len,
            r.err.extra,
            r.err.max_dt,
            r.err.max_dt / diam,
            fmt(r.build_s, 4),
        );
        println!(
            "RESULT {{\"traversal\":\"{}\",\"device\":{:?},\"elements\":{elements},\"clusters\":{},\
             \"shell_triangles\":{shell_tris},\"width\":{},\"height\":{},\"rays\":{rays_n},\
             \"wall_s\":{},\"rays_per_s\":{},\"kernel_s\":{},\"segments\":{},\"segments_per_s\":{},\
             \"lost\":{},\"lost_path_length_delta\":{},\"extra\":{},\"max_abs_dt\":{},\"diameter\":{diam},\"reference\":\"cpu f64\"}}",
            r.name,
            r.device,
            preps.len(),
            a.width,
            a.height,
            r.wall_s,
            rps,
            r.kernel_s.map_or("null".into(), |k| k.to_string()),
            r.segments,
            r.segments as f64 / r.wall_s,
            r.err.lost,
            r.err.lost_len,
            r.err.extra,
            r.err.max_dt,
        );
    }
}
