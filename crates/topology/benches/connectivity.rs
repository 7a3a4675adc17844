//! The load-time pipeline, side by side: connectivity, shell, XOR compaction and their
//! total, in elements/s, for tets only (Kuhn-split block), hexes only (block) and the mixed
//! lander (one cluster, all four types), plus bytes per element (compacted element +
//! connectivity) against the paper's 20 B per tet, and an estimate of a smaller connectivity
//! (16-bit neighbour deltas after a Morton reordering, with an escape table).
//!
//! `cargo xtask bench topology` (= `cargo bench -p shellmarch-topology --bench connectivity`).
//! Environment: `SIZES` (comma-separated element counts, default `1000000,10000000`), `REPS`
//! (repetitions, best taken per column, default 5), `MESHES` (subset of `tets,hexes,lander`),
//! `SORTS` (face sorts compared on the tet block, default `bucket,radix`; `all` adds the LSD
//! radix and `par_sort_unstable`), `SHRINK=0` skips the connectivity-shrinking estimate.
//!
//! Columns: `conn` = the whole [`build`] minus its shell phase (checks, face bucketing/sorting,
//! matching, non-conforming check), `shell` = shell extraction, `compact` = `compact()`,
//! `total` = build + compaction. Rates are elements / best seconds of that column.

use std::time::Instant;

use rayon::prelude::*;
use shellmarch_compact::compact;
use shellmarch_mesh::{Cluster, ElemType, FACE_NONE};
use shellmarch_topology::{build_with, synth, unpack, BuildParams, Connectivity, FaceSort};

fn env_list(name: &str, default: &str) -> Vec<String> {
    std::env::var(name)
        .unwrap_or_else(|_| default.into())
        .split(',')
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .collect()
}

fn mesh(kind: &str, n: usize) -> Cluster {
    match kind {
        "tets" => synth::tet_block_of(n),
        "hexes" => {
            let side = (n as f64).cbrt().round().max(1.0) as usize;
            synth::hex_block(side, side, side)
        }
        "lander" => shellmarch_generate::lander(&shellmarch_generate::LanderParams {
            elements: n,
            clusters: 1,
            partition: shellmarch_generate::Partition::Sfc,
            seed: 1,
        })
        .unwrap()
        .clusters
        .remove(0),
        other => panic!("unknown mesh {other}: tets, hexes, lander"),
    }
}

#[derive(Clone, Copy)]
struct Best {
    conn: f64,
    shell: f64,
    compact: f64,
    total: f64,
}

fn run(c: &Cluster, params: &BuildParams, reps: usize) -> (Best, Connectivity, usize) {
    let mut b = Best {
        conn: f64::INFINITY,
        shell: f64::INFINITY,
        compact: f64::INFINITY,
        total: f64::INFINITY,
    };
    let mut keep = None;
    for _ in 0..reps {
        let topo = build_with(c, params).unwrap();
        let t = Instant::now();
        let comp = compact(&c.elements);
        let tc = t.elapsed().as_secs_f64();
        let r = &topo.report;
        b.conn = b.conn.min(r.seconds - r.phases.shell);
        b.shell = b.shell.min(r.phases.shell);
        b.compact = b.compact.min(tc);
        b.total = b.total.min(r.seconds + tc);
        keep = Some((topo.conn, comp.bytes()));
    }
    let (conn, cb) = keep.unwrap();
    (b, conn, cb)
}

/// Per type, the permutation old index -> new index that sorts the elements along a Morton
/// curve of their centroids (21 bits per axis over the cluster's bounding box), and the sorted
/// Morton keys (new order).
fn morton_order(c: &Cluster) -> ([Vec<u32>; 4], [Vec<u64>; 4]) {
    let b = c.bounds().unwrap();
    let scale: Vec<f64> = (0..3)
        .map(|k| ((1u64 << 21) - 1) as f64 / (b[k + 3] - b[k]).max(1e-300))
        .collect();
    let spread = |x: u64| {
        // 21 bits -> every third bit of 63.
        let mut x = x & 0x1f_ffff;
        x = (x | x << 32) & 0x1f00000000ffff;
        x = (x | x << 16) & 0x1f0000ff0000ff;
        x = (x | x << 8) & 0x100f00f00f00f00f;
        x = (x | x << 4) & 0x10c30c30c30c30c3;
        (x | x << 2) & 0x1249249249249249
    };
    let mut out: [Vec<u32>; 4] = Default::default();
    let mut sorted: [Vec<u64>; 4] = Default::default();
    for t in ElemType::ALL {
        let n = c.elements.count(t);
        let mut keys: Vec<(u64, u32)> = (0..n)
            .into_par_iter()
            .map(|i| {
                let (p, nv) = c.element_points(t, i);
                let mut code = 0u64;
                for k in 0..3 {
                    let m = p[..nv].iter().map(|q| q[k]).sum::<f64>() / nv as f64;
                    code |= spread(((m - b[k]) * scale[k]) as u64) << k;
                }
                (code, i as u32)
            })
            .collect();
        keys.par_sort_unstable();
        let mut perm = vec![0u32; n];
        for (new, &(_, old)) in keys.iter().enumerate() {
            perm[old as usize] = new as u32;
        }
        out[t as usize] = perm;
        sorted[t as usize] = keys.iter().map(|k| k.0).collect();
    }
    (out, sorted)
}

/// Block length of the cross-type rank table of [`typed14`].
const BLOCK: usize = 64;

/// Connectivity as one u16 per face after the Morton reordering: 2 bits neighbour type and a
/// 14-bit signed delta (two codes reserved: none, escape). Same type: delta to the element's own
/// index. Other type: delta to a prediction, the number of that type's elements whose Morton key
/// is below the key of the first element of the element's block of [`BLOCK`] (a table of u32,
/// one per block and other type present). Returns (escapes, table bytes).
fn typed14(
    c: &Cluster,
    conn: &Connectivity,
    perm: &[Vec<u32>; 4],
    keys: &[Vec<u64>; 4],
) -> (usize, usize) {
    let present: Vec<ElemType> = ElemType::ALL
        .into_iter()
        .filter(|&t| c.elements.count(t) > 0)
        .collect();
    // pred[t][u][b]: rank in u of the key of block b of t.
    let mut pred: [[Vec<u32>; 4]; 4] = Default::default();
    let mut table = 0usize;
    for &t in &present {
        for &u in &present {
            if u == t {
                continue;
            }
            let kt = &keys[t as usize];
            let ku = &keys[u as usize];
            pred[t as usize][u as usize] = (0..kt.len().div_ceil(BLOCK))
                .map(|b| ku.partition_point(|&k| k < kt[b * BLOCK]) as u32)
                .collect();
            table += 4 * pred[t as usize][u as usize].len();
        }
    }
    let mut esc = 0usize;
    for &t in &present {
        for i in 0..c.elements.count(t) {
            let me = perm[t as usize][i] as i64;
            for f in 0..t.num_faces() {
                let r = conn.neighbor(t, i, f);
                if r == FACE_NONE {
                    continue;
                }
                let (u, j) = unpack(r);
                let j = perm[u as usize][j as usize] as i64;
                let base = if u == t {
                    me
                } else {
                    pred[t as usize][u as usize][me as usize / BLOCK] as i64
                };
                if !(-8190..=8191).contains(&(j - base)) {
                    esc += 1;
                }
            }
        }
    }
    (esc, table)
}

/// Connectivity stored as one i16 per face: a reserved code for "no neighbour", one for
/// "escape" (the full u32 record is in a table of (slot u32, record u32) sorted by slot, 8 B
/// per entry), else the neighbour's index minus the element's own index, same type only.
struct Delta16 {
    faces: usize,
    none: usize,
    fit: usize,
    far: usize,
    cross_type: usize,
    /// Neighbour deltas that fit 8 / 24 bits (for comparison).
    fit8: usize,
    fit24: usize,
}

impl Delta16 {
    fn escapes(&self) -> usize {
        self.far + self.cross_type
    }
    fn bytes(&self) -> usize {
        2 * self.faces + 8 * self.escapes()
    }
}

fn delta16(c: &Cluster, conn: &Connectivity, perm: Option<&[Vec<u32>; 4]>) -> Delta16 {
    let id = |t: ElemType, i: usize| perm.map_or(i as i64, |p| p[t as usize][i] as i64);
    let mut d = Delta16 {
        faces: conn.neighbors.len(),
        none: 0,
        fit: 0,
        far: 0,
        cross_type: 0,
        fit8: 0,
        fit24: 0,
    };
    for t in ElemType::ALL {
        for i in 0..c.elements.count(t) {
            for f in 0..t.num_faces() {
                let r = conn.neighbor(t, i, f);
                if r == FACE_NONE {
                    d.none += 1;
                    continue;
                }
                let (u, j) = unpack(r);
                if u != t {
                    d.cross_type += 1;
                    continue;
                }
                let delta = id(u, j as usize) - id(t, i);
                // i16 with two codes reserved (−32768 none, −32767 escape).
                if (-32766..=32767).contains(&delta) {
                    d.fit += 1;
                } else {
                    d.far += 1;
                }
                d.fit8 += (-126..=127).contains(&delta) as usize;
                d.fit24 += (-(1 << 23) + 2..=(1 << 23) - 1).contains(&delta) as usize;
            }
        }
    }
    d
}

fn main() {
    let sizes: Vec<usize> = env_list("SIZES", "1000000,10000000")
        .iter()
        .filter_map(|s| s.parse().ok())
        .collect();
    let reps: usize = std::env::var("REPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(5);
    let meshes = env_list("MESHES", "tets,hexes,lander");
    let sorts: Vec<FaceSort> = {
        let s = env_list("SORTS", "bucket,radix");
        if s.iter().any(|x| x == "all") {
            vec![
                FaceSort::Bucket,
                FaceSort::Radix,
                FaceSort::RadixLsd,
                FaceSort::Comparison,
            ]
        } else {
            s.iter()
                .map(|x| match x.as_str() {
                    "bucket" => FaceSort::Bucket,
                    "radix" => FaceSort::Radix,
                    "lsd" => FaceSort::RadixLsd,
                    "comparison" => FaceSort::Comparison,
                    o => panic!("unknown sort {o}"),
                })
                .collect()
        }
    };
    let shrink = std::env::var("SHRINK").map_or(true, |s| s != "0");
    println!(
        "threads: {}, best of {reps} per column, load average at start: {}",
        rayon::current_num_threads(),
        std::fs::read_to_string("/proc/loadavg")
            .unwrap_or_default()
            .trim()
    );
    println!(
        "\n{:>7} {:>11} {:>10} | {:>8} {:>8} {:>8} {:>8} M elem/s | {:>7} {:>6} {:>6} B/elem (paper: 20 B/tet)",
        "mesh", "elements", "vertices", "conn", "shell", "compact", "total", "compact", "conn", "sum"
    );
    let mut shrink_rows = Vec::new();
    for &n in &sizes {
        for kind in &meshes {
            let tg = Instant::now();
            let c = mesh(kind, n);
            let gen = tg.elapsed().as_secs_f64();
            let ne = c.elements.total();
            let (b, conn, cbytes) = run(&c, &BuildParams::default(), reps);
            let rate = |s: f64| ne as f64 / s / 1e6;
            let (bc, bn) = (
                cbytes as f64 / ne as f64,
                4.0 * conn.neighbors.len() as f64 / ne as f64,
            );
            println!(
                "{kind:>7} {ne:>11} {:>10} | {:>8.2} {:>8.2} {:>8.2} {:>8.2}          | {bc:>7.2} {bn:>6.2} {:>6.2}",
                c.positions.len(),
                rate(b.conn),
                rate(b.shell),
                rate(b.compact),
                rate(b.total),
                bc + bn
            );
            eprintln!(
                "  ({kind} generated in {gen:.2} s; best s: conn {:.3} shell {:.3} compact {:.3} total {:.3})",
                b.conn, b.shell, b.compact, b.total
            );
            if kind == "tets" && sorts.len() > 1 {
                for &s in &sorts {
                    let p = BuildParams {
                        sort: s,
                        bucket_bits: 0,
                    };
                    let (bs, cs, _) = run(&c, &p, reps);
                    assert_eq!(cs, conn, "{s:?} gives the same connectivity");
                    println!(
                        "{:>7} {:>22} | conn {:>6.2} M/s ({:.3} s), sort {s:?}",
                        "",
                        "",
                        rate(bs.conn),
                        bs.conn
                    );
                }
            }
            if shrink {
                let t = Instant::now();
                let asis = delta16(&c, &conn, None);
                let (perm, keys) = morton_order(&c);
                let morton = delta16(&c, &conn, Some(&perm));
                let typed = typed14(&c, &conn, &perm, &keys);
                shrink_rows.push((
                    kind.clone(),
                    ne,
                    bc,
                    asis,
                    morton,
                    typed,
                    t.elapsed().as_secs_f64(),
                ));
            }
        }
    }
    if shrink {
        println!("\nConnectivity as 16-bit neighbour deltas + escape table (8 B per escape), per element:");
        println!(
            "{:>7} {:>11} {:>16} | {:>7} {:>8} {:>8} {:>7} {:>7} | {:>7} {:>9} {:>7}",
            "mesh",
            "elements",
            "order",
            "fit16 %",
            "far %",
            "xtype %",
            "fit8 %",
            "fit24 %",
            "conn B",
            "+compact",
            "vs u32"
        );
        for (kind, ne, bc, asis, morton, _typed, _s) in &shrink_rows {
            for (name, d) in [("as generated", asis), ("Morton centroids", morton)] {
                let links = (d.faces - d.none) as f64;
                let pct = |x: usize| 100.0 * x as f64 / links;
                let cb = d.bytes() as f64 / *ne as f64;
                println!(
                    "{kind:>7} {ne:>11} {name:>16} | {:>7.2} {:>8.3} {:>8.3} {:>7.1} {:>7.2} | {cb:>7.2} {:>9.2} {:>6.0}%",
                    pct(d.fit),
                    pct(d.far),
                    pct(d.cross_type),
                    pct(d.fit8),
                    pct(d.fit24),
                    bc + cb,
                    100.0 * d.bytes() as f64 / (4 * d.faces) as f64
                );
            }
        }
        println!("(fit/far/xtype: shares of neighbour links, i.e. faces with a neighbour; FACE_NONE costs 2 B, no escape)");
        println!("\nMorton order, u16 = 2-bit type + 14-bit delta (cross-type: to a per-{BLOCK}-element rank table), 8 B per escape:");
        println!(
            "{:>7} {:>11} | {:>8} {:>9} | {:>7} {:>9} {:>7}",
            "mesh", "elements", "escape %", "table B/e", "conn B", "+compact", "vs u32"
        );
        for (kind, ne, bc, asis, _m, (esc, table), _s) in &shrink_rows {
            let links = (asis.faces - asis.none) as f64;
            let bytes = 2 * asis.faces + 8 * esc + table;
            let cb = bytes as f64 / *ne as f64;
            println!(
                "{kind:>7} {ne:>11} | {:>8.3} {:>9.3} | {cb:>7.2} {:>9.2} {:>6.0}%",
                100.0 * *esc as f64 / links,
                *table as f64 / *ne as f64,
                bc + cb,
                100.0 * bytes as f64 / (4 * asis.faces) as f64
            );
        }
    }
}
