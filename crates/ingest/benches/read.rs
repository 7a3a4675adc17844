//! Reading speed of the solver formats: a generated lander of `--elements N` (default 10⁷)
//! elements in 8 clusters is written as little-endian f64 UGRID and as a Fun3D dump (8 ranks,
//! ghosts, 3 variables), then each is read back twice; prints MB/s and elements/s.
//! `cargo xtask bench read [--elements N]`. Correctness of what is read lives in
//! tests/convert.rs and tests/roundtrip.rs (the round trips are bit-exact).

use shellmarch_generate::{lander, LanderParams, Partition};
use shellmarch_ingest::{read_fun3d, read_ugrid, write_fun3d_dump, Fun3dWriteOptions, ReadOptions};
use std::path::PathBuf;
use std::time::Instant;

fn elements() -> usize {
    let args: Vec<String> = std::env::args().collect();
    let mut n = 10_000_000;
    for w in args.windows(2) {
        if w[0] == "--elements" {
            n = w[1].parse().expect("--elements N");
        }
    }
    n
}

fn main() {
    let n = elements();
    let t = Instant::now();
    let m = lander(&LanderParams {
        elements: n,
        clusters: 8,
        partition: Partition::Sfc,
        seed: 1,
    })
    .unwrap();
    eprintln!("generated {} elements in {:.1?}", m.elements(), t.elapsed());
    let dir = tempfile::tempdir().unwrap();
    let ug = dir.path().join("big.lb8.ugrid");
    let t = Instant::now();
    shellmarch_ingest::write_ugrid(&ug, &m, &Default::default()).unwrap();
    eprintln!("wrote ugrid in {:.2?}", t.elapsed());
    let prefix = dir.path().join("big");
    let t = Instant::now();
    write_fun3d_dump(&prefix, &m, &[], &Fun3dWriteOptions::default()).unwrap();
    eprintln!("wrote fun3d dump in {:.2?}", t.elapsed());
    let size = |p: &std::path::Path| std::fs::metadata(p).unwrap().len();
    let ug_bytes = size(&ug);
    let mut dump_bytes = 0;
    for e in walk(dir.path()) {
        if e.file_name().unwrap().to_string_lossy().starts_with("big_") {
            dump_bytes += size(&e);
        }
    }
    for _ in 0..2 {
        let t = Instant::now();
        let (r, _) = read_ugrid(&ug, None, &ReadOptions::default()).unwrap();
        let s = t.elapsed().as_secs_f64();
        eprintln!(
            "ugrid lb8: {} elements, {:.0} MB in {s:.2} s: {:.0} MB/s, {:.1} M elements/s",
            r.mesh.elements(),
            ug_bytes as f64 / 1e6,
            ug_bytes as f64 / 1e6 / s,
            r.mesh.elements() as f64 / 1e6 / s
        );
        let t = Instant::now();
        let (r, _) = read_fun3d(&prefix, &ReadOptions::default()).unwrap();
        let s = t.elapsed().as_secs_f64();
        eprintln!(
            "fun3d dump (8 ranks, ghosts, 3 variables): {} owned elements ({} ghosts dropped), {:.0} MB in {s:.2} s: {:.0} MB/s, {:.1} M elements/s",
            r.mesh.elements(),
            r.ghost_cells_dropped,
            dump_bytes as f64 / 1e6,
            dump_bytes as f64 / 1e6 / s,
            (r.mesh.elements() + r.ghost_cells_dropped) as f64 / 1e6 / s
        );
    }
}

fn walk(d: &std::path::Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(d).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}
