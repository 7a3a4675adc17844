//! Shell-BVH build time of the generated lander's clusters, one thread against two (or a given
//! list), interleaved (A, B, A, B …). The clusters are built one after another (`serial`) and in
//! parallel with each other (`across`, as the render builds them), each build itself on a rayon
//! pool of the given size. Prints wall and CPU seconds,
//! M triangles/s, and the trees' quality: SAH cost (summed over clusters), node count, primitive
//! tests per ray of a fixed ray set, and a hash of the trees (equal hashes: the same trees
//! whatever the thread count).
//!
//! `cargo xtask bench bvh [--elements N] [--clusters K] [--reps R] [--threads 1,2] [--dir D]`
//! (defaults: 10⁷ elements, 16 clusters, 3 repetitions, threads 1 and all; the shells are
//! kept in `D` (default `target/bench-bvh`) and reused when the same size is asked again).

use rayon::prelude::*;
use shellmarch_generate::{lander, LanderParams, Partition};
use shellmarch_shell_bvh::ShellBvh;
use std::hash::Hasher;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

struct Args {
    elements: usize,
    clusters: usize,
    reps: usize,
    threads: Vec<usize>,
    dir: PathBuf,
}

fn args() -> Args {
    let a: Vec<String> = std::env::args().collect();
    let all = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut r = Args {
        elements: 10_000_000,
        clusters: 16,
        reps: 3,
        threads: vec![1, all],
        dir: PathBuf::from("target/bench-bvh"),
    };
    let mut i = 1;
    while i < a.len() {
        let v = a.get(i + 1).cloned().unwrap_or_default();
        match a[i].as_str() {
            "--elements" => r.elements = v.parse().expect("--elements N"),
            "--clusters" => r.clusters = v.parse().expect("--clusters K"),
            "--reps" => r.reps = v.parse().expect("--reps R"),
            "--threads" => {
                r.threads = v
                    .split(',')
                    .map(|s| s.parse().expect("--threads 1,2"))
                    .collect()
            }
            "--dir" => r.dir = v.into(),
            "--bench" => {
                i += 1;
                continue;
            }
            "--help" | "-h" => {
                println!("options: --elements N --clusters K --reps R --threads 1,2 --dir D");
                std::process::exit(0);
            }
            other => {
                panic!("unknown option {other} (--elements, --clusters, --reps, --threads, --dir)")
            }
        }
        i += 2;
    }
    r
}

/// CPU seconds (user + system) of this process so far (Linux `/proc/self/stat`, 100 Hz ticks).
fn cpu_s() -> f64 {
    let s = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let rest = s.rsplit(')').next().unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    let tick = |k: usize| f.get(k).and_then(|x| x.parse::<f64>().ok()).unwrap_or(0.0);
    (tick(11) + tick(12)) / 100.0
}

type Shell = (Vec<[f64; 3]>, Vec<[u32; 3]>);

/// The clusters' shells: positions and shell triangles, cached in `path` (native-endian counts
/// and arrays, written by this bench only).
fn shells(a: &Args, path: &Path) -> Vec<Shell> {
    if let Ok(mut f) = std::fs::File::open(path) {
        let mut b = Vec::new();
        f.read_to_end(&mut b).unwrap();
        let mut at = 0usize;
        let mut take = |n: usize| {
            let s = &b[at..at + n];
            at += n;
            s.to_vec()
        };
        let n = u64::from_ne_bytes(take(8).try_into().unwrap()) as usize;
        return (0..n)
            .map(|_| {
                let np = u64::from_ne_bytes(take(8).try_into().unwrap()) as usize;
                let p: Vec<[f64; 3]> = bytemuck::pod_collect_to_vec(&take(np * 24));
                let nt = u64::from_ne_bytes(take(8).try_into().unwrap()) as usize;
                let t: Vec<[u32; 3]> = bytemuck::pod_collect_to_vec(&take(nt * 12));
                (p, t)
            })
            .collect();
    }
    let t = Instant::now();
    let m = lander(&LanderParams {
        elements: a.elements,
        clusters: a.clusters,
        partition: Partition::Graph,
        seed: 1,
    })
    .unwrap();
    eprintln!("generated {} elements in {:.1?}", m.elements(), t.elapsed());
    let out: Vec<Shell> = m
        .clusters
        .par_iter()
        .map(|c| {
            let topo = shellmarch_topology::build(c).unwrap();
            let tris = topo.shell.tris.iter().map(|t| t.v).collect();
            (c.positions.clone(), tris)
        })
        .collect();
    let mut f = std::fs::File::create(path).unwrap();
    f.write_all(&(out.len() as u64).to_ne_bytes()).unwrap();
    for (p, t) in &out {
        f.write_all(&(p.len() as u64).to_ne_bytes()).unwrap();
        f.write_all(bytemuck::cast_slice(p)).unwrap();
        f.write_all(&(t.len() as u64).to_ne_bytes()).unwrap();
        f.write_all(bytemuck::cast_slice(t)).unwrap();
    }
    eprintln!("shells written in {:.1?}", t.elapsed());
    out
}

/// Primitive tests per ray of `rays` fixed rays through the shell's bounding box (a xorshift
/// sequence: origins on a box around it, aimed at points inside).
fn tests_per_ray(bvh: &ShellBvh, pos: &[[f64; 3]], tris: &[[u32; 3]], rays: usize) -> f64 {
    if tris.is_empty() {
        return 0.0;
    }
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for t in tris {
        for &v in t {
            for k in 0..3 {
                lo[k] = lo[k].min(pos[v as usize][k]);
                hi[k] = hi[k].max(pos[v as usize][k]);
            }
        }
    }
    let mut s = 0x9e37_79b9_7f4a_7c15u64;
    let mut rnd = || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut tests = 0usize;
    for _ in 0..rays {
        let mut o = [0.0; 3];
        let mut q = [0.0; 3];
        for k in 0..3 {
            let w = hi[k] - lo[k];
            o[k] = lo[k] - w + 3.0 * w * rnd();
            q[k] = lo[k] + w * rnd();
        }
        let d = [q[0] - o[0], q[1] - o[1], q[2] - o[2]];
        let l = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-300);
        let d = [d[0] / l, d[1] / l, d[2] / l];
        bvh.visit_range(o, d, 0.0, f64::INFINITY, |_| tests += 1);
    }
    tests as f64 / rays as f64
}

fn main() {
    let a = args();
    std::fs::create_dir_all(&a.dir).unwrap();
    let path = a
        .dir
        .join(format!("shells_{}_{}.bin", a.elements, a.clusters));
    let sh = shells(&a, &path);
    let tris: usize = sh.iter().map(|s| s.1.len()).sum();
    println!(
        "machine: {} threads available; lander {} elements, {} clusters, {tris} shell triangles; `serial`: one cluster after another, `across`: clusters in parallel (as the render builds them)",
        std::thread::available_parallelism().map_or(1, |n| n.get()),
        a.elements,
        a.clusters
    );
    println!(
        "threads mode     wall_s   cpu_s  Mtris/s        sah  nodes      tests/ray  tree_hash"
    );
    let mut rows: Vec<(usize, bool, f64)> = Vec::new();
    for rep in 0..a.reps {
        for (&th, across) in a.threads.iter().flat_map(|t| [(t, false), (t, true)]) {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(th)
                .build()
                .unwrap();
            let (c0, t) = (cpu_s(), Instant::now());
            let bvhs: Vec<ShellBvh> = pool.install(|| {
                if across {
                    sh.par_iter()
                        .map(|(p, tr)| ShellBvh::build(p, tr))
                        .collect()
                } else {
                    sh.iter().map(|(p, tr)| ShellBvh::build(p, tr)).collect()
                }
            });
            let (wall, cpu) = (t.elapsed().as_secs_f64(), cpu_s() - c0);
            rows.push((th, across, wall));
            let sah: f64 = bvhs.iter().map(|b| b.sah_cost()).sum();
            let nodes: usize = bvhs.iter().map(|b| b.node_count()).sum();
            let mut h = std::collections::hash_map::DefaultHasher::new();
            for b in &bvhs {
                b.tree_hash(&mut h);
            }
            // The ray statistic on the first repetition only (it costs more than the build).
            let tpr = if rep == 0 && !across {
                let per: Vec<f64> = bvhs
                    .iter()
                    .zip(&sh)
                    .map(|(b, (p, t))| tests_per_ray(b, p, t, 2000))
                    .collect();
                format!("{:>9.1}", per.iter().sum::<f64>() / per.len().max(1) as f64)
            } else {
                "        -".into()
            };
            println!(
                "{th:>7} {:<7} {wall:>8.3} {cpu:>7.2} {:>8.2} {sah:>10.1} {nodes:>6} {tpr:>14}  {:016x}",
                if across { "across" } else { "serial" },
                tris as f64 / 1e6 / wall,
                h.finish()
            );
        }
    }
    let best = |th: usize, across: bool| {
        rows.iter()
            .filter(|r| r.0 == th && r.1 == across)
            .map(|r| r.2)
            .fold(f64::INFINITY, f64::min)
    };
    let base = best(a.threads[0], false);
    for &th in &a.threads[1..] {
        for across in [false, true] {
            println!(
                "best of {}: {} thread(s) {base:.3} s, {th} threads {} {:.3} s: {:.2}x",
                a.reps,
                a.threads[0],
                if across { "across" } else { "serial" },
                best(th, across),
                base / best(th, across)
            );
        }
    }
}
