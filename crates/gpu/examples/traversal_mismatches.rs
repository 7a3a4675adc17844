//! Classifies every disagreement of a shell traversal with the CPU reference (the renderer's
//! f64 traversal), on the lander and pixels of the traversal benchmark (the same arguments as
//! `benches/traversal.rs`, plus `--show-mismatches N` and `--write-mismatches FILE`).
//!
//! ```text
//! cargo run --release -p shellmarch-gpu --example traversal_mismatches -- [bench arguments]
//!     [--show-mismatches N] [--write-mismatches FILE]
//! ```
//!
//! Every mismatching (pixel, cluster) slot of every row (CPU variants and GPU traversals) is
//! printed as one `CLASS {json}` line (the first `--show-mismatches N` also as a readable
//! `MISMATCH` line): the lost (or extra) segment, the distance of the f64 ray from the nearest
//! shell edge of that cluster along it and from the edges of its entry / exit triangles (over
//! the diameter), the grazing cosines |d·n| of the entry and exit triangles, and the pixel's
//! total path length over all clusters, reference − traversal (≈ 0 when a neighbour took the
//! segment across a seam). `len` is the unmatched segment's length: a merge of two touching
//! segments (or a split of one) shows a long unmatched segment with a path-length Δ ≈ 0, so
//! judge losses by `dpath_slot` / `dpath_pixel`. A `SUMMARY` line per row buckets them.
//! `--write-mismatches FILE` writes the union of the mismatching pixels (for a later
//! `--pixels FILE` run).

#[path = "../benches/common/mod.rs"]
mod common;

use clap::Parser;
use common::{compare, cpu_variant_rows, gpu_rows, reference, Mismatch, Prep, Seg, Setup};
use rayon::prelude::*;
use shellmarch_render::camera::RayGen;
use shellmarch_shell_bvh::corners;

#[derive(Parser)]
#[command(about = "Classifies the disagreements of shell traversals with the CPU reference")]
struct Cli {
    #[command(flatten)]
    args: common::Args,
    /// Also print the first N mismatches as readable `MISMATCH` lines.
    #[arg(long, default_value_t = 0)]
    show_mismatches: usize,
    /// Write the union of the mismatching pixels to this file.
    #[arg(long)]
    write_mismatches: Option<String>,
}

fn main() {
    let cli = Cli::parse();
    let a = &cli.args;
    let s = Setup::new(a);
    let (cpu, _) = reference(&s, 1);
    let want = cpu.segs;
    let mut bad_pixels: Vec<u32> = Vec::new();
    for r in cpu_variant_rows(&s, a)
        .into_iter()
        .chain(gpu_rows(&s, a, &want))
    {
        let (_, mism) = compare(&want, &r.segs);
        report(
            &r.name,
            &mism,
            &want,
            &r.segs,
            &s.preps,
            &s.g,
            s.cam.width,
            s.diam,
            cli.show_mismatches,
        );
        bad_pixels.extend(mism.iter().map(|m| m.pixel));
    }
    if let Some(file) = &cli.write_mismatches {
        bad_pixels.sort_unstable();
        bad_pixels.dedup();
        let text: String = bad_pixels.iter().map(|p| format!("{p}\n")).collect();
        std::fs::write(file, text).unwrap_or_else(|e| panic!("{file}: {e}"));
        println!("wrote {} mismatching pixels to {file}", bad_pixels.len());
    }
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
    let triangle = |t: u32| corners(&pc.cluster.positions, pc.topo.shell.tris[t as usize].v);
    let (p0, p1) = (at(s.t_in), at(s.t_exit));
    let edges_of = |tri: &[[f64; 3]; 3], q0: [f64; 3], q1: [f64; 3]| {
        (0..3)
            .map(|k| seg_seg(q0, q1, tri[k], tri[(k + 1) % 3]))
            .fold(f64::INFINITY, f64::min)
    };
    c.edge_any = (0..pc.bvh.len() as u32)
        .map(|t| edges_of(&triangle(t), p0, p1))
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
        let tri = &triangle(s.tri_in);
        c.edge_in = edges_of(tri, at(s.t_in - span), at(s.t_in + span)) / diam;
        c.cos_in = cosn(tri);
    }
    if s.tri_exit != u32::MAX {
        let tri = &triangle(s.tri_exit);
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
