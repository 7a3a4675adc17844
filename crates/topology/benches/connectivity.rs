//! Connectivity + shell build on structured tet blocks (Kuhn split of a hex grid), radix sort
//! against rayon's `par_sort_unstable`, side by side.
//!
//! `cargo bench -p shellmarch-topology --bench connectivity` (sizes: env `SIZES`, comma-separated
//! element counts, default `1000000,10000000`; repetitions: env `REPS`, default 3, best taken).

use std::time::Instant;

use shellmarch_topology::{build_with, synth, BuildParams, FaceSort};

fn main() {
    let sizes: Vec<usize> = std::env::var("SIZES")
        .unwrap_or_else(|_| "1000000,10000000".into())
        .split(',')
        .filter_map(|s| s.trim().parse().ok())
        .collect();
    let reps: usize = std::env::var("REPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3);
    println!("threads: {}", rayon::current_num_threads());
    println!(
        "{:>10} {:>9} {:>11} | {:>8} {:>8} {:>8} {:>8} {:>8} | {:>9}",
        "elements", "vertices", "sort", "gather", "sort", "match", "shell", "total", "Melem/s"
    );
    for n in sizes {
        let t = Instant::now();
        let c = synth::tet_block_of(n);
        let gen = t.elapsed().as_secs_f64();
        let ne = c.elements.tets.len();
        let sorts = [
            FaceSort::Bucket,
            FaceSort::Radix,
            FaceSort::RadixLsd,
            FaceSort::Comparison,
        ];
        let mut reference = None;
        let mut best: Vec<Option<shellmarch_topology::TopologyReport>> = vec![None; sorts.len()];
        // Round-robin over the sorts so that load from elsewhere hits them alike; best of REPS.
        for _ in 0..reps {
            for (k, &sort) in sorts.iter().enumerate() {
                let topo = build_with(
                    &c,
                    &BuildParams {
                        sort,
                        bucket_bits: 0,
                    },
                )
                .unwrap();
                match &reference {
                    None => reference = Some((topo.conn.neighbors.clone(), topo.shell.tris.len())),
                    Some((nb, st)) => {
                        assert!(*nb == topo.conn.neighbors && *st == topo.shell.tris.len())
                    }
                }
                if best[k]
                    .as_ref()
                    .is_none_or(|b| topo.report.seconds < b.seconds)
                {
                    best[k] = Some(topo.report);
                }
            }
        }
        for (sort, r) in sorts.iter().zip(best) {
            let r = r.unwrap();
            let p = r.phases;
            println!(
                "{:>10} {:>9} {:>11} | {:>8.3} {:>8.3} {:>8.3} {:>8.3} {:>8.3} | {:>9.2}",
                ne,
                c.positions.len(),
                format!("{sort:?}"),
                p.gather,
                p.sort,
                p.matching,
                p.shell,
                r.seconds,
                ne as f64 / r.seconds / 1e6
            );
        }
        eprintln!("  (generated in {gen:.2} s)");
    }
    // Hex-only blocks and the mixed lander (one cluster), default sort, best of REPS.
    println!(
        "\n{:>10} {:>22} | {:>8} {:>9}",
        "elements", "mesh", "total s", "Melem/s"
    );
    for n in std::env::var("SIZES")
        .unwrap_or_else(|_| "1000000,10000000".into())
        .split(',')
        .filter_map(|s| s.trim().parse::<usize>().ok())
    {
        let side = (n as f64).cbrt().round().max(1.0) as usize;
        let hex = synth::hex_block(side, side, side);
        let lander = shellmarch_generate::lander(&shellmarch_generate::LanderParams {
            elements: n,
            clusters: 1,
            partition: shellmarch_generate::Partition::Sfc,
            seed: 1,
        })
        .unwrap()
        .clusters
        .remove(0);
        for (name, c) in [("hex block", &hex), ("lander (all 4 types)", &lander)] {
            let ne = c.elements.total();
            let best = (0..reps)
                .map(|_| {
                    build_with(c, &BuildParams::default())
                        .unwrap()
                        .report
                        .seconds
                })
                .fold(f64::INFINITY, f64::min);
            println!(
                "{ne:>10} {name:>22} | {best:>8.3} {:>9.2}",
                ne as f64 / best / 1e6
            );
        }
    }
}
