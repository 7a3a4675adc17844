//! Rays/s of every shell traversal on one generated lander (issue 5's benchmark):
//! `cpu` (obvhs `ShellBvh::trace_with` + the exact crossing test, the loop of
//! `shellmarch_render::frame::render_fragments` without marching, rayon over rows),
//! `compute_bvh`, `rt_pipeline` and `ray_query` (where the device has them).
//!
//! ```text
//! cargo xtask bench traversal [--elements N] [--clusters C] [--partition graph|interleaved|sfc]
//!     [--size S | --size WxH] [--traversals cpu,compute_bvh,rt_pipeline,ray_query] [--reps R]
//!     [--threads T] [--no-gpu] [--seed S] [--show-mismatches N]
//!     [--pixels FILE | --rect X,Y,W,H] [--around R] [--cpu-variants f32in,emu,emu_fma]
//!     [--write-mismatches FILE]
//! ```
//!
//! Diagnosis of disagreements (issue 5):
//! - A `PASSES` line per GPU traversal: slots where the write pass found another number of
//!   segments than the count pass (`TraverseStats::pass_mismatches`; both passes share one entry
//!   point unless `SHELLMARCH_TRAVERSE_SPLIT=1`), and the traversal's own lost count.
//! - `--pixels FILE` (pixel indices `y·width + x`, whitespace or comma separated, `#` comments)
//!   or `--rect X,Y,W,H` traces only those pixels of the full-size camera (every traversal, the
//!   reference too), `--around R` adds the (2R+1)² neighbourhood of each; the GPU generates its
//!   rays from the camera and traces the full image, of which only the selected pixels'
//!   segments are compared.
//! - `--cpu-variants`: extra CPU rows compared like the GPU rows: `f32in` = the f64 CPU traversal
//!   on exactly the inputs the GPU gets (per cluster the eye `origin + f32(eye − origin)`, the
//!   f32 direction, the vertices snapped by `GpuFrame`), `emu` = `traverse_bvh.wgsl` emulated
//!   on the CPU in f32 ([`shellmarch_gpu::walk_emu`]), `emu_fma` = the same with the dot
//!   products contracted into FMAs.
//! - Every mismatching (pixel, cluster) slot of every row is classified and printed as one
//!   `CLASS {json}` line (the first `--show-mismatches N` also as a readable `MISMATCH` line):
//!   the lost (or extra) segment, the distance of the f64 ray from the nearest shell edge of
//!   that cluster along it and from the edges of its entry / exit triangles (over the
//!   diameter), the grazing cosines |d·n| of the entry and exit triangles, and the pixel's total
//!   path length over all clusters, reference − traversal (≈ 0 when a neighbour took the
//!   segment across a seam). `len` is the unmatched segment's length: a merge of two touching
//!   segments (or a split of one) shows a long unmatched segment with a path-length Δ ≈ 0, so
//!   judge losses by `dpath_slot` / `dpath_pixel`. A `SUMMARY` line per row buckets them. `--write-mismatches FILE`
//!   writes the union of the mismatching pixels (for a later `--pixels FILE` run).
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
use shellmarch_gpu::walk_emu::{Fma, Walker};
use shellmarch_gpu::GpuSegment;
use shellmarch_march::{crossing, Crossing, RayFrame};
use shellmarch_mesh::{Cluster, GpuFrame};
use shellmarch_render::camera::{Camera, RayGen};
use shellmarch_shell_bvh::gpu::GpuBvhLayout;
use shellmarch_shell_bvh::ShellBvh;
use shellmarch_topology::Topology;
use shellmarch_vk::{Context, DeviceRequest};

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
    pixels: Option<String>,
    rect: Option<[u32; 4]>,
    around: u32,
    cpu_variants: Vec<String>,
    write_mismatches: Option<String>,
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
        pixels: None,
        rect: None,
        around: 0,
        cpu_variants: Vec::new(),
        write_mismatches: None,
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
            "--pixels" => a.pixels = Some(val()),
            "--rect" => {
                let v: Vec<u32> = val()
                    .split(',')
                    .map(|x| x.parse().expect("--rect X,Y,W,H"))
                    .collect();
                assert_eq!(v.len(), 4, "--rect X,Y,W,H");
                a.rect = Some([v[0], v[1], v[2], v[3]]);
            }
            "--around" => a.around = val().parse().expect("--around R"),
            "--cpu-variants" => {
                a.cpu_variants = val().split(',').map(String::from).collect();
                for v in &a.cpu_variants {
                    assert!(
                        ["f32in", "emu", "emu_fma", "emu_rcp"].contains(&v.as_str()),
                        "unknown CPU variant {v} (f32in, emu, emu_fma, emu_rcp)"
                    );
                }
            }
            "--write-mismatches" => a.write_mismatches = Some(val()),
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

/// A segment (pixel, cluster index, t_in, t_exit, entry / exit shell triangles).
#[derive(Clone, Copy, Debug)]
struct Seg {
    pixel: u32,
    cluster: u32,
    t_in: f64,
    t_exit: f64,
    /// Shell index of the entry triangle (`u32::MAX`: unknown (GPU rows) or the eye inside).
    tri_in: u32,
    /// Shell index of the exit triangle (`u32::MAX`: unknown).
    tri_exit: u32,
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
/// marching) over `bvh` (that cluster's shell, world coordinates, bounds `bounds`): pushes its
/// segments, returns the holes (exits with no entry, not the first).
#[allow(clippy::too_many_arguments)]
fn cpu_ray(
    pc: &Prep,
    bvh: &ShellBvh,
    bounds: &[f64; 6],
    c: u32,
    pixel: u32,
    eye: [f64; 3],
    d: [f64; 3],
    out: &mut Vec<Seg>,
) -> u64 {
    let Some((_, tb1)) = slab(bounds, eye, d) else {
        return 0;
    };
    let ray = RayFrame::new(eye, d);
    let gid = &pc.cluster.global_ids;
    let cross = |tri: u32| {
        let st = pc.topo.shell.tris[tri as usize];
        let g = st.v.map(|v| gid[v as usize]);
        crossing(&ray, *bvh.triangle(tri), g)
    };
    let mut holes = 0;
    let mut t = 0.0f64;
    for _ in 0..100_000 {
        let t_prev = t;
        let exit = bvh.trace_with(eye, d, |tri| match cross(tri) {
            Some((tt, Crossing::Exit)) if tt > t_prev && tt <= tb1 * (1.0 + 1e-9) + 1e-9 => {
                Some(tt)
            }
            _ => None,
        });
        let Some(exit) = exit else { break };
        let pe = ray.at(exit.t);
        let eps = 1e-10 * exit.t.abs().max(1.0);
        let nd = [-d[0], -d[1], -d[2]];
        let back = bvh.trace_with(pe, nd, |tri| match cross(tri) {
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
                tri_in: back.tri,
                tri_exit: exit.tri,
            });
        } else if t_prev == 0.0 {
            let touch = bvh.trace_with(pe, nd, |tri| match cross(tri) {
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
                    tri_in: u32::MAX,
                    tri_exit: exit.tri,
                });
            }
        } else {
            holes += 1;
        }
        t = exit.t;
    }
    holes
}

/// How a CPU row traverses.
enum How<'a> {
    /// The reference: f64 rays, f64 positions.
    F64,
    /// f64 arithmetic on the GPU's inputs: per cluster the snapped shell (and its bounds).
    F32In(&'a [(ShellBvh, [f64; 6])]),
    /// `traverse_bvh.wgsl` emulated in f32, one walker per cluster.
    Emu(&'a [Walker<'a>]),
}

/// A CPU traversal of the pixels `sel` (sorted) of a `width`-wide image: segments sorted by
/// (pixel, cluster, t_in), and holes.
fn cpu_traverse(
    preps: &[Prep],
    sel: &[u32],
    g: &RayGen,
    width: u32,
    how: &How<'_>,
) -> (Vec<Seg>, u64) {
    let chunks: Vec<(Vec<Seg>, u64)> = sel
        .par_chunks(256)
        .map(|ps| {
            let mut out = Vec::new();
            let mut holes = 0;
            for &p in ps {
                let d = g.dir(p % width, p / width);
                for (c, pc) in preps.iter().enumerate() {
                    let c32 = c as u32;
                    match how {
                        How::F64 => {
                            holes += cpu_ray(pc, &pc.bvh, &pc.bounds, c32, p, g.eye, d, &mut out)
                        }
                        How::F32In(sn) => {
                            let o = pc.frame.origin;
                            let e = [0, 1, 2].map(|k| o[k] + ((g.eye[k] - o[k]) as f32) as f64);
                            // The f32 direction, renormalised in f64 (same direction; the bounds
                            // slab below and the crossings then measure t alike).
                            let d32 = d.map(|x| (x as f32) as f64);
                            let l = (d32[0] * d32[0] + d32[1] * d32[1] + d32[2] * d32[2]).sqrt();
                            let d32 = d32.map(|x| x / l);
                            let (bvh, b) = &sn[c];
                            holes += cpu_ray(pc, bvh, b, c32, p, e, d32, &mut out);
                        }
                        How::Emu(w) => {
                            let (segs, st) = w[c].trace_stats(d.map(|x| x as f32));
                            if st.holes > 0 || st.max_below_ratio > 0.25 || st.flips > 0 {
                                println!(
                                    "EMU pixel {p} cluster {c}: holes {} (closed by a slack window: {}), entries below the previous exit {}, max (t_prev − t_entry)/eps {:.3}, flips {}",
                                    st.holes, st.holes_closed_by_slack, st.below_prev, st.max_below_ratio, st.flips
                                );
                            }
                            for s in segs {
                                out.push(Seg {
                                    pixel: p,
                                    cluster: c32,
                                    t_in: s.t_in as f64,
                                    t_exit: s.t_exit as f64,
                                    tri_in: s.tri_in,
                                    tri_exit: s.tri_exit,
                                });
                            }
                        }
                    }
                }
            }
            (out, holes)
        })
        .collect();
    let holes = chunks.iter().map(|r| r.1).sum();
    (chunks.into_iter().flat_map(|r| r.0).collect(), holes)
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

/// A (pixel, cluster) slot where a traversal disagrees with the reference.
#[derive(Clone, Debug)]
struct Mismatch {
    pixel: u32,
    cluster: u32,
    /// Reference and traversal segments (t_in, t_exit, tri_in, tri_exit).
    want: Vec<Seg>,
    got: Vec<Seg>,
}

/// The classification of one mismatch (distances over the diameter).
#[derive(Clone, Debug, Default)]
struct Class {
    kind: &'static str,
    /// The unmatched segment (the reference's for `lost` and `dt`, the traversal's for `extra`).
    t_in: f64,
    t_exit: f64,
    /// Nearest shell edge of the cluster to the ray along [t_in, t_exit].
    edge_any: f64,
    /// Nearest edge of the segment's entry / exit triangle to the ray (NaN when unknown).
    edge_in: f64,
    edge_out: f64,
    /// |d · n| of the entry / exit triangle (NaN when unknown).
    cos_in: f64,
    cos_out: f64,
    /// Path length, reference − traversal, of this slot and of the whole pixel (all clusters).
    dpath_slot: f64,
    dpath_pixel: f64,
    /// Largest |Δt| where counts agree.
    dt: f64,
}

fn compare(want: &[Seg], got: &[Seg]) -> (Error, Vec<Mismatch>) {
    let mut e = Error::default();
    let mut mism = Vec::new();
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
        if w.len() != g.len() || pair_dt > 1e-3 {
            mism.push(Mismatch {
                pixel: k.0,
                cluster: k.1,
                want: w.to_vec(),
                got: g.to_vec(),
            });
        }
        if w.len() == g.len() {
            e.max_dt = e.max_dt.max(pair_dt);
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
    (e, mism)
}

/// Distance between segments p0p1 and q0q1 (Ericson, Real-Time Collision Detection 5.1.9).
fn seg_seg(p0: [f64; 3], p1: [f64; 3], q0: [f64; 3], q1: [f64; 3]) -> f64 {
    let sub = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let (d1, d2, r) = (sub(p1, p0), sub(q1, q0), sub(p0, q0));
    let (a, e, f) = (dot(d1, d1), dot(d2, d2), dot(d2, r));
    let (s, t);
    if a <= 1e-300 && e <= 1e-300 {
        return dot(r, r).sqrt();
    }
    if a <= 1e-300 {
        s = 0.0;
        t = (f / e).clamp(0.0, 1.0);
    } else {
        let c = dot(d1, r);
        if e <= 1e-300 {
            t = 0.0;
            s = (-c / a).clamp(0.0, 1.0);
        } else {
            let b = dot(d1, d2);
            let den = a * e - b * b;
            let mut ss = if den > 0.0 {
                ((b * f - c * e) / den).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let mut tt = (b * ss + f) / e;
            if tt < 0.0 {
                tt = 0.0;
                ss = (-c / a).clamp(0.0, 1.0);
            } else if tt > 1.0 {
                tt = 1.0;
                ss = ((b - c) / a).clamp(0.0, 1.0);
            }
            s = ss;
            t = tt;
        }
    }
    let cp = [p0[0] + d1[0] * s, p0[1] + d1[1] * s, p0[2] + d1[2] * s];
    let cq = [q0[0] + d2[0] * t, q0[1] + d2[1] * t, q0[2] + d2[2] * t];
    let dd = sub(cp, cq);
    dot(dd, dd).sqrt()
}

/// Classifies `m` (a mismatch of a traversal whose segments are `got`, reference `want`).
fn classify(
    m: &Mismatch,
    want: &[Seg],
    got: &[Seg],
    preps: &[Prep],
    g: &RayGen,
    width: u32,
    diam: f64,
) -> Class {
    let d = g.dir(m.pixel % width, m.pixel / width);
    let at = |t: f64| [0, 1, 2].map(|k| g.eye[k] + t * d[k]);
    let len = |v: &[Seg]| v.iter().map(|s| s.t_exit - s.t_in).sum::<f64>();
    let tol = 5e-5 * diam;
    let matched = |s: &Seg, other: &[Seg]| {
        other
            .iter()
            .any(|o| (o.t_in - s.t_in).abs() <= tol && (o.t_exit - s.t_exit).abs() <= tol)
    };
    let longest = |v: &[Seg], other: &[Seg]| {
        let un: Vec<&Seg> = v.iter().filter(|s| !matched(s, other)).collect();
        let pool: Vec<&Seg> = if un.is_empty() {
            v.iter().collect()
        } else {
            un
        };
        pool.into_iter()
            .max_by(|a, b| (a.t_exit - a.t_in).total_cmp(&(b.t_exit - b.t_in)))
            .copied()
    };
    let mut c = Class {
        edge_in: f64::NAN,
        edge_out: f64::NAN,
        cos_in: f64::NAN,
        cos_out: f64::NAN,
        ..Default::default()
    };
    let seg = if m.want.len() > m.got.len() {
        c.kind = "lost";
        longest(&m.want, &m.got)
    } else if m.want.len() < m.got.len() {
        c.kind = "extra";
        longest(&m.got, &m.want)
    } else {
        c.kind = "dt";
        let (mut best, mut k) = (0.0, 0);
        for (i, (a, b)) in m.want.iter().zip(&m.got).enumerate() {
            let dt = (a.t_in - b.t_in).abs().max((a.t_exit - b.t_exit).abs());
            if dt > best {
                best = dt;
                k = i;
            }
        }
        c.dt = best;
        m.want.get(k).copied()
    };
    c.dpath_slot = len(&m.want) - len(&m.got);
    let range = |v: &[Seg]| {
        let a = v.partition_point(|s| s.pixel < m.pixel);
        let b = v.partition_point(|s| s.pixel <= m.pixel);
        len(&v[a..b])
    };
    c.dpath_pixel = range(want) - range(got);
    let Some(s) = seg else { return c };
    c.t_in = s.t_in;
    c.t_exit = s.t_exit;
    let pc = &preps[m.cluster as usize];
    let (p0, p1) = (at(s.t_in), at(s.t_exit));
    let edges_of = |tri: &[[f64; 3]; 3], q0: [f64; 3], q1: [f64; 3]| {
        (0..3)
            .map(|k| seg_seg(q0, q1, tri[k], tri[(k + 1) % 3]))
            .fold(f64::INFINITY, f64::min)
    };
    c.edge_any = (0..pc.bvh.len() as u32)
        .map(|t| edges_of(pc.bvh.triangle(t), p0, p1))
        .fold(f64::INFINITY, f64::min)
        / diam;
    let span = 1e-3 * diam;
    let cosn = |tri: &[[f64; 3]; 3]| {
        let e1 = [0, 1, 2].map(|k| tri[1][k] - tri[0][k]);
        let e2 = [0, 1, 2].map(|k| tri[2][k] - tri[0][k]);
        let n = [
            e1[1] * e2[2] - e1[2] * e2[1],
            e1[2] * e2[0] - e1[0] * e2[2],
            e1[0] * e2[1] - e1[1] * e2[0],
        ];
        let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        ((n[0] * d[0] + n[1] * d[1] + n[2] * d[2]) / l).abs()
    };
    if s.tri_in != u32::MAX {
        let tri = pc.bvh.triangle(s.tri_in);
        c.edge_in = edges_of(tri, at(s.t_in - span), at(s.t_in + span)) / diam;
        c.cos_in = cosn(tri);
    }
    if s.tri_exit != u32::MAX {
        let tri = pc.bvh.triangle(s.tri_exit);
        c.edge_out = edges_of(tri, at(s.t_exit - span), at(s.t_exit + span)) / diam;
        c.cos_out = cosn(tri);
    }
    c
}

/// Prints the mismatches of one row: `MISMATCH` lines (the first `show`), a `CLASS` line each,
/// and a `SUMMARY`.
#[allow(clippy::too_many_arguments)]
fn report(
    name: &str,
    mism: &[Mismatch],
    want: &[Seg],
    got: &[Seg],
    preps: &[Prep],
    g: &RayGen,
    width: u32,
    diam: f64,
    show: usize,
) {
    let classes: Vec<Class> = mism
        .par_iter()
        .map(|m| classify(m, want, got, preps, g, width, diam))
        .collect();
    let f = |v: &[Seg]| v.iter().map(|s| (s.t_in, s.t_exit)).collect::<Vec<_>>();
    let j = |x: f64| {
        if x.is_finite() {
            format!("{x:.4e}")
        } else {
            "null".into()
        }
    };
    for (k, (m, c)) in mism.iter().zip(&classes).enumerate() {
        if k < show {
            println!(
                "MISMATCH {name} pixel {} ({}, {}) cluster {}: cpu {:?} vs {:?} | {} [{:.6}, {:.6}] \
                 len {:.3e} | edge/diam any {:.2e} in {:.2e} out {:.2e} | cos in {:.2e} out {:.2e} \
                 | Δpath slot {:.3e} pixel {:.3e}",
                m.pixel,
                m.pixel % width,
                m.pixel / width,
                m.cluster,
                f(&m.want),
                f(&m.got),
                c.kind,
                c.t_in,
                c.t_exit,
                c.t_exit - c.t_in,
                c.edge_any,
                c.edge_in,
                c.edge_out,
                c.cos_in,
                c.cos_out,
                c.dpath_slot,
                c.dpath_pixel,
            );
        }
        println!(
            "CLASS {{\"row\":\"{name}\",\"pixel\":{},\"x\":{},\"y\":{},\"cluster\":{},\"kind\":\"{}\",\
             \"ref\":{},\"got\":{},\"t_in\":{},\"t_exit\":{},\"len\":{},\"edge_any\":{},\"edge_in\":{},\
             \"edge_out\":{},\"cos_in\":{},\"cos_out\":{},\"dpath_slot\":{},\"dpath_pixel\":{},\"dt\":{}}}",
            m.pixel,
            m.pixel % width,
            m.pixel / width,
            m.cluster,
            c.kind,
            m.want.len(),
            m.got.len(),
            j(c.t_in),
            j(c.t_exit),
            j(c.t_exit - c.t_in),
            j(c.edge_any),
            j(c.edge_in),
            j(c.edge_out),
            j(c.cos_in),
            j(c.cos_out),
            j(c.dpath_slot),
            j(c.dpath_pixel),
            j(c.dt),
        );
    }
    // Buckets of the nearest edge (over the diameter), pixel path length kept, grazing.
    let bucket = |x: f64| match x {
        x if x < 1e-7 => 0,
        x if x < 1e-6 => 1,
        x if x < 1e-5 => 2,
        x if x < 1e-4 => 3,
        _ => 4,
    };
    let mut b = [0usize; 5];
    let (mut kept, mut grazing, mut long_far) = (0, 0, 0.0f64);
    let mut near_in_out = 0;
    let (mut max_pix, mut max_slot) = (0.0f64, 0.0f64);
    for c in &classes {
        max_pix = max_pix.max(c.dpath_pixel.abs());
        max_slot = max_slot.max(c.dpath_slot.abs());
        b[bucket(c.edge_any)] += 1;
        if c.dpath_pixel.abs() <= 1e-5 * diam {
            kept += 1;
        }
        if c.cos_in.min(c.cos_out) < 1e-3 {
            grazing += 1;
        }
        let near = c.edge_in.min(c.edge_out);
        if near < 1e-6 {
            near_in_out += 1;
        }
        if c.kind == "lost" && c.edge_any >= 1e-5 {
            long_far = long_far.max(c.t_exit - c.t_in);
        }
    }
    let count = |k: &str| classes.iter().filter(|c| c.kind == k).count();
    println!(
        "SUMMARY {name}: {} mismatching slots (lost {}, extra {}, dt {}); nearest shell edge / \
         diameter <1e-7: {}, <1e-6: {}, <1e-5: {}, <1e-4: {}, >=1e-4: {}; entry/exit triangle \
         edge within 1e-6·diam: {near_in_out}; grazing (cos < 1e-3): {grazing}; pixel path length \
         kept (|Δ| <= 1e-5·diam): {kept}; max |Δ path length| of a slot {max_slot:.3e}, of a pixel \
         {max_pix:.3e}; longest lost segment with no edge within 1e-5·diam: {:.3e}",
        classes.len(),
        count("lost"),
        count("extra"),
        count("dt"),
        b[0],
        b[1],
        b[2],
        b[3],
        b[4],
        long_far
    );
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

/// The selected pixels (sorted, unique): all, or `--pixels` / `--rect`, grown by `--around`.
fn selection(a: &Args) -> Vec<u32> {
    let (w, h) = (a.width, a.height);
    let mut sel: Vec<u32> = Vec::new();
    if let Some(file) = &a.pixels {
        let text = std::fs::read_to_string(file).unwrap_or_else(|e| panic!("{file}: {e}"));
        for line in text.lines() {
            let line = line.split('#').next().unwrap_or("");
            for tok in line.split(|c: char| c.is_whitespace() || c == ',') {
                if !tok.is_empty() {
                    sel.push(
                        tok.parse()
                            .unwrap_or_else(|_| panic!("{file}: bad pixel {tok}")),
                    );
                }
            }
        }
    }
    if let Some([x0, y0, rw, rh]) = a.rect {
        for y in y0..(y0 + rh).min(h) {
            for x in x0..(x0 + rw).min(w) {
                sel.push(y * w + x);
            }
        }
    }
    if a.pixels.is_none() && a.rect.is_none() {
        return (0..w * h).collect();
    }
    let r = a.around as i64;
    if r > 0 {
        let base = sel.clone();
        for p in base {
            let (x, y) = ((p % w) as i64, (p / w) as i64);
            for dy in -r..=r {
                for dx in -r..=r {
                    let (xx, yy) = (x + dx, y + dy);
                    if xx >= 0 && yy >= 0 && xx < w as i64 && yy < h as i64 {
                        sel.push(yy as u32 * w + xx as u32);
                    }
                }
            }
        }
    }
    sel.retain(|&p| p < w * h);
    sel.sort_unstable();
    sel.dedup();
    sel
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
    let sel = selection(&a);
    let rays_n = sel.len() as u64;
    println!(
        "lander {elements} elements ({} requested), {} clusters ({}), {shell_tris} shell triangles, \
         diameter {diam:.4}; {}x{} image, {rays_n} rays{}; generate {gen_s:.2} s, topology+BVH \
         {prep_s:.2} s; CPU threads {threads}",
        a.elements,
        preps.len(),
        a.partition.name(),
        a.width,
        a.height,
        if rays_n == a.width as u64 * a.height as u64 {
            ""
        } else {
            " (selected pixels)"
        },
    );
    let g = cam.basis();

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
        let r = cpu_traverse(&preps, &sel, &g, a.width, &How::F64);
        times.push(t.elapsed().as_secs_f64());
        reference = Some(r);
    }
    let (want, holes) = reference.expect("one run");
    let mut rows = Vec::new();
    let mut bad_pixels: Vec<u32> = Vec::new();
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

    // CPU variants: the reference's arithmetic on the GPU's inputs, and the walk emulated in f32.
    let mut add_row = |rows: &mut Vec<Row>,
                       name: &str,
                       device: String,
                       wall: f64,
                       kernel: Option<f64>,
                       build: Option<f64>,
                       got: &[Seg]| {
        let (err, mism) = compare(&want, got);
        report(name, &mism, &want, got, &preps, &g, a.width, diam, a.show);
        bad_pixels.extend(mism.iter().map(|m| m.pixel));
        rows.push(Row {
            name: name.into(),
            device,
            wall_s: wall,
            kernel_s: kernel,
            build_s: build,
            segments: got.len(),
            err,
        });
    };
    for v in &a.cpu_variants {
        let t = Instant::now();
        let (got, _) = match v.as_str() {
            "f32in" => {
                let snapped: Vec<(ShellBvh, [f64; 6])> = preps
                    .par_iter()
                    .map(|p| {
                        let o = p.frame.origin;
                        let pos: Vec<[f64; 3]> = p
                            .cluster
                            .positions
                            .iter()
                            .map(|&x| {
                                let s = p.frame.to_gpu(x);
                                [0, 1, 2].map(|k| o[k] + s[k] as f64)
                            })
                            .collect();
                        let tris: Vec<[u32; 3]> = p.topo.shell.tris.iter().map(|t| t.v).collect();
                        let mut b = [
                            f64::INFINITY,
                            f64::INFINITY,
                            f64::INFINITY,
                            f64::NEG_INFINITY,
                            f64::NEG_INFINITY,
                            f64::NEG_INFINITY,
                        ];
                        for q in &pos {
                            for k in 0..3 {
                                b[k] = b[k].min(q[k]);
                                b[k + 3] = b[k + 3].max(q[k]);
                            }
                        }
                        (ShellBvh::build(&pos, &tris), b)
                    })
                    .collect();
                cpu_traverse(&preps, &sel, &g, a.width, &How::F32In(&snapped))
            }
            emu => {
                let fma = match emu {
                    "emu_fma" => Fma::Contract,
                    "emu_rcp" => Fma::Reciprocal,
                    _ => Fma::None,
                };
                let layouts: Vec<GpuBvhLayout> = preps
                    .par_iter()
                    .map(|p| GpuShell::layout(&p.bvh, &p.cluster, &p.topo, &p.frame))
                    .collect();
                let walkers: Vec<Walker> =
                    layouts.iter().map(|l| Walker::new(l, g.eye, fma)).collect();
                cpu_traverse(&preps, &sel, &g, a.width, &How::Emu(&walkers))
            }
        };
        let wall = t.elapsed().as_secs_f64();
        add_row(
            &mut rows,
            &format!("cpu_{v}"),
            format!("CPU, {threads} threads ({v})"),
            wall,
            None,
            None,
            &got,
        );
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
                // The shaders generate the rays of the full image; segments of pixels not selected
                // are dropped before the comparison.
                let full = sel.len() as u64 == a.width as u64 * a.height as u64;
                let rays: Rays = g.gpu_rays();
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
                    let mut stats = Vec::new();
                    for _ in 0..a.reps {
                        let t = Instant::now();
                        let (s, tm, st) =
                            tr.run_stats(&ctx, &shells, &rays, &prm).expect("traversal");
                        stats.push(st);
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
                    // Count/write pass disagreements (0 unless the two passes compute
                    // differently: SHELLMARCH_TRAVERSE_SPLIT=1 on a contracting compiler).
                    println!(
                        "PASSES {name}: count/write pass disagreements per run {:?}, lost counted by the traversal {:?}",
                        stats.iter().map(|s| s.pass_mismatches).collect::<Vec<_>>(),
                        stats.iter().map(|s| s.lost).collect::<Vec<_>>(),
                    );
                    let got: Vec<Seg> = segs
                        .iter()
                        .filter(|s| full || sel.binary_search(&s.pixel).is_ok())
                        .map(|s| Seg {
                            pixel: s.pixel,
                            cluster: s.cluster,
                            t_in: s.t_in as f64,
                            t_exit: s.t_exit as f64,
                            tri_in: u32::MAX,
                            tri_exit: u32::MAX,
                        })
                        .collect();
                    if t == Traversal::RtPipeline {
                        // The shader's diagnostic counters and, per mismatching slot, its events.
                        let (_, _, diag) = shellmarch_gpu::traverse_rt::run_with_diag(
                            &ctx,
                            &shells,
                            &rays,
                            &prm,
                            shellmarch_gpu::traverse_rt::RT_MAX_SKIPS,
                            None,
                            false,
                        )
                        .expect("rt diagnostics");
                        println!("RTDIAG lost {}: {}", diag.lost(), diag.summary());
                        let (_, mism) = compare(&want, &got);
                        let nc = shells.len() as u32;
                        for m in &mism {
                            let ray = Some(m.pixel);
                            if let Some(f) =
                                ray.and_then(|r| diag.flags.get((r * nc + m.cluster) as usize))
                            {
                                println!(
                                    "RTDIAG pixel {} cluster {}: {}",
                                    m.pixel,
                                    m.cluster,
                                    shellmarch_gpu::traverse_rt::RtDiag::describe(*f)
                                );
                            }
                        }
                    }
                    add_row(
                        &mut rows,
                        name,
                        dev.clone(),
                        median(walls),
                        Some(median(kernels)),
                        (build_ms > 0.0).then_some(build_ms * 1e-3),
                        &got,
                    );
                }
            }
        }
    }
    if let Some(file) = &a.write_mismatches {
        bad_pixels.sort_unstable();
        bad_pixels.dedup();
        let text: String = bad_pixels.iter().map(|p| format!("{p}\n")).collect();
        std::fs::write(file, text).unwrap_or_else(|e| panic!("{file}: {e}"));
        println!("wrote {} mismatching pixels to {file}", bad_pixels.len());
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
