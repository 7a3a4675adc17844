//! Loading rate of the generated lander, one thread against all, interleaved (A, B, A, B …):
//! PVTU in three encodings (appended raw, inline base64, zlib-compressed appended) and binary
//! UGRID (`lb8`), with the topology (connectivity + shell) and shell-BVH build rates of the
//! loaded clusters beside. Prints wall and CPU seconds, GB/s of file bytes and M elements/s,
//! and whether the page cache was warm (every file is read once, untimed, first; so it is warm
//! unless the files exceed the free memory).
//!
//! `cargo xtask bench load [--elements N] [--clusters K] [--reps R] [--dir D] [--only raw,base64,zlib,ugrid] [--threads 1,2]`
//! (defaults: 10⁷ elements, 16 clusters, 3 repetitions, `target/bench-load`, threads 1 and
//! all; only the asked encodings are written; the files are kept there and reused when the same
//! size is asked again).

use base64::Engine;
use rayon::prelude::*;
use shellmarch_generate::{lander, LanderParams, Partition};
use shellmarch_ingest::{read, read_ugrid, write_pvtu, write_ugrid, ReadOptions, WriteOptions};
use std::path::{Path, PathBuf};
use std::time::Instant;

struct Args {
    elements: usize,
    clusters: usize,
    reps: usize,
    dir: PathBuf,
    only: Vec<String>,
    threads: Vec<usize>,
}

fn args() -> Args {
    let a: Vec<String> = std::env::args().collect();
    let mut r = Args {
        elements: 10_000_000,
        clusters: 16,
        reps: 3,
        dir: PathBuf::from("target/bench-load"),
        only: ["raw", "base64", "zlib", "ugrid"]
            .map(String::from)
            .to_vec(),
        threads: vec![
            1,
            std::thread::available_parallelism().map_or(1, |n| n.get()),
        ],
    };
    let mut i = 1;
    while i < a.len() {
        let v = a.get(i + 1).cloned().unwrap_or_default();
        match a[i].as_str() {
            "--elements" => r.elements = v.parse().expect("--elements N"),
            "--clusters" => r.clusters = v.parse().expect("--clusters K"),
            "--reps" => r.reps = v.parse().expect("--reps R"),
            "--dir" => r.dir = v.into(),
            "--only" => r.only = v.split(',').map(String::from).collect(),
            "--threads" => {
                r.threads = v
                    .split(',')
                    .map(|s| s.parse().expect("--threads 1,2"))
                    .collect()
            }
            "--bench" => {
                i += 1;
                continue;
            }
            other => {
                panic!("unknown option {other} (--elements, --clusters, --reps, --dir, --only, --threads)")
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
    // fields 14 and 15 of the file; 12 and 13 after the command name
    (tick(11) + tick(12)) / 100.0
}

fn bytes_of(paths: &[PathBuf]) -> u64 {
    paths
        .iter()
        .map(|p| std::fs::metadata(p).map_or(0, |m| m.len()))
        .sum()
}

/// The files of a PVTU: the index and its pieces.
fn pvtu_files(index: &Path) -> Vec<PathBuf> {
    let text = std::fs::read_to_string(index).unwrap();
    let dir = index.parent().unwrap();
    let mut v = vec![index.to_path_buf()];
    for s in text.split("Source=\"").skip(1) {
        v.push(dir.join(s.split('"').next().unwrap()));
    }
    v
}

/// Rewrites an appended-raw VTU written by this crate as inline base64 (`format="binary"`,
/// header and data one base64 stream).
fn to_inline_base64(src: &Path, dst: &Path) {
    let data = std::fs::read(src).unwrap();
    let mark = data
        .windows(13)
        .position(|w| w == b"<AppendedData")
        .unwrap();
    let us = mark + data[mark..].iter().position(|&b| b == b'_').unwrap() + 1;
    let end = data
        .windows(15)
        .rposition(|w| w == b"</AppendedData>")
        .unwrap();
    let app = &data[us..end];
    let head = std::str::from_utf8(&data[..mark]).unwrap();
    // offsets in order of appearance, to know where each array ends
    let mut offs: Vec<usize> = head
        .split("offset=\"")
        .skip(1)
        .map(|s| s.split('"').next().unwrap().parse().unwrap())
        .collect();
    offs.sort_unstable();
    let mut out = String::with_capacity(app.len() * 4 / 3 + head.len());
    let mut rest = head;
    while let Some(i) = rest.find("format=\"appended\" offset=\"") {
        out.push_str(&rest[..i]);
        let after = &rest[i + 26..];
        let q = after.find('"').unwrap();
        let off: usize = after[..q].parse().unwrap();
        let next = offs
            .iter()
            .copied()
            .find(|&o| o > off)
            .unwrap_or(app.len())
            .min(app.len());
        // the writer's arrays: a u64 byte count, then the bytes
        let n = u64::from_le_bytes(app[off..off + 8].try_into().unwrap()) as usize;
        assert!(off + 8 + n <= next);
        let b64 = base64::engine::general_purpose::STANDARD.encode(&app[off..off + 8 + n]);
        let close = after[q..].find("/>").unwrap();
        out.push_str("format=\"binary\"");
        out.push_str(&after[q + 1..q + close]);
        out.push('>');
        out.push_str(&b64);
        out.push_str("</DataArray>");
        rest = &after[q + close + 2..];
    }
    out.push_str(rest);
    out.push_str("</VTKFile>\n");
    std::fs::write(dst, out).unwrap();
}

fn pool(threads: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
}

fn main() {
    let a = args();
    let all = std::thread::available_parallelism().map_or(1, |n| n.get());
    let dir = a.dir.join(format!("lander_{}_{}", a.elements, a.clusters));
    std::fs::create_dir_all(&dir).unwrap();
    let raw = dir.join("raw.pvtu");
    let zlib = dir.join("zlib").join("zlib.pvtu");
    let b64 = dir.join("base64").join("base64.pvtu");
    let ug = dir.join("lander.lb8.ugrid");
    let want = |k: &str| a.only.iter().any(|o| o == k);
    // raw is written whenever base64 is asked (base64 is rewritten from it)
    let missing = (want("raw") || want("base64")) && !raw.exists()
        || want("zlib") && !zlib.exists()
        || want("base64") && !b64.exists()
        || want("ugrid") && !ug.exists();
    if missing {
        let t = Instant::now();
        let m = lander(&LanderParams {
            elements: a.elements,
            clusters: a.clusters,
            partition: Partition::Graph,
            seed: 1,
        })
        .unwrap();
        eprintln!("generated {} elements in {:.1?}", m.elements(), t.elapsed());
        if (want("raw") || want("base64")) && !raw.exists() {
            write_pvtu(&raw, &m, &WriteOptions { zlib: false }).unwrap();
        }
        if want("zlib") && !zlib.exists() {
            std::fs::create_dir_all(zlib.parent().unwrap()).unwrap();
            write_pvtu(&zlib, &m, &WriteOptions { zlib: true }).unwrap();
        }
        if want("ugrid") && !ug.exists() {
            write_ugrid(&ug, &m, &Default::default()).unwrap();
        }
        if want("base64") && !b64.exists() {
            // inline base64: the raw pieces rewritten, the index copied with its sources
            std::fs::create_dir_all(b64.parent().unwrap()).unwrap();
            let files = pvtu_files(&raw);
            for f in &files[1..] {
                to_inline_base64(f, &b64.parent().unwrap().join(f.file_name().unwrap()));
            }
            let idx = std::fs::read_to_string(&raw).unwrap();
            std::fs::write(&b64, idx).unwrap();
        }
        eprintln!("wrote the files in {:.1?}", t.elapsed());
    }
    let mut cases: Vec<(&str, PathBuf, Vec<PathBuf>)> = Vec::new();
    for (name, p) in [
        ("raw", &raw),
        ("base64", &b64),
        ("zlib", &zlib),
        ("ugrid", &ug),
    ] {
        if want(name) {
            let files = if name == "ugrid" {
                vec![p.clone()]
            } else {
                pvtu_files(p)
            };
            cases.push((name, p.clone(), files));
        }
    }
    println!(
        "machine: {all} threads available; lander {} elements, {} clusters; page cache warm (each file read once, untimed, before timing)",
        a.elements, a.clusters
    );
    println!(
        "encoding   threads  bytes_GB   wall_s   cpu_s   GB/s  Mel/s   (interleaved, {} reps)",
        a.reps
    );
    let load = |name: &str, p: &Path| -> shellmarch_mesh::Mesh {
        if name == "ugrid" {
            read_ugrid(p, None, &ReadOptions::default()).unwrap().0.mesh
        } else {
            read(p, &ReadOptions::default()).unwrap().mesh
        }
    };
    let mut last_mesh = None;
    for (name, p, files) in &cases {
        if !a.only.iter().any(|o| o == name) {
            continue;
        }
        let bytes = bytes_of(files);
        drop(load(name, p)); // warm the page cache
        let mut rows: Vec<(usize, f64, f64)> = Vec::new();
        for _ in 0..a.reps {
            for &threads in &a.threads {
                let pl = pool(threads);
                let (c0, t) = (cpu_s(), Instant::now());
                let m = pl.install(|| load(name, p));
                let (wall, cpu) = (t.elapsed().as_secs_f64(), cpu_s() - c0);
                let el = m.elements();
                println!(
                    "{name:<10} {threads:>7} {:>9.3} {wall:>8.3} {cpu:>7.2} {:>6.2} {:>6.1}",
                    bytes as f64 / 1e9,
                    bytes as f64 / 1e9 / wall,
                    el as f64 / 1e6 / wall
                );
                rows.push((threads, wall, cpu));
                if *name != "ugrid" {
                    // the PVTU's clusters (a UGRID is one cluster) for the rates below
                    last_mesh = Some(m);
                }
            }
        }
        let best = |th: usize| {
            rows.iter()
                .filter(|r| r.0 == th)
                .map(|r| r.1)
                .fold(f64::INFINITY, f64::min)
        };
        let base = a.threads[0];
        for &th in &a.threads[1..] {
            println!(
                "{name:<10} best of {}: {base} thread(s) {:.3} s, {th} threads {:.3} s: {:.2}x",
                a.reps,
                best(base),
                best(th),
                best(base) / best(th)
            );
        }
        if a.threads.len() == 1 {
            println!(
                "{name:<10} best of {}: {base} thread(s) {:.3} s",
                a.reps,
                best(base)
            );
        }
    }
    // topology and BVH rates of the loaded PVTU clusters, beside
    let Some(m) = last_mesh else { return };
    let el = m.elements() as f64;
    for &threads in &a.threads {
        let pl = pool(threads);
        let t = Instant::now();
        let topos: Vec<_> = pl.install(|| {
            m.clusters
                .par_iter()
                .map(|c| shellmarch_topology::build(c).unwrap())
                .collect()
        });
        let topo_s = t.elapsed().as_secs_f64();
        let tris: usize = topos.iter().map(|t| t.shell.tris.len()).sum();
        let t = Instant::now();
        pl.install(|| {
            m.clusters.par_iter().zip(&topos).for_each(|(c, tp)| {
                let tr: Vec<[u32; 3]> = tp.shell.tris.iter().map(|t| t.v).collect();
                std::hint::black_box(shellmarch_shell_bvh::ShellBvh::build(&c.positions, &tr));
            })
        });
        let bvh_s = t.elapsed().as_secs_f64();
        println!(
            "topology {threads:>2} threads: {topo_s:.3} s, {:.1} M el/s; shell BVH: {bvh_s:.3} s, {:.2} M tris/s ({tris} triangles)",
            el / 1e6 / topo_s,
            tris as f64 / 1e6 / bvh_s
        );
    }
}
