//! Connectivity + shell on a Kuhn tet block, phases per run (for profiling):
//! `cargo run --release -p shellmarch-topology --example tet_rate -- [elements] [reps]`.
use shellmarch_topology::{build, synth};

fn main() {
    let mut a = std::env::args().skip(1);
    let n: usize = a.next().and_then(|s| s.parse().ok()).unwrap_or(10_000_000);
    let reps: usize = a.next().and_then(|s| s.parse().ok()).unwrap_or(5);
    let c = synth::tet_block_of(n);
    let ne = c.elements.tets.len();
    println!(
        "{ne} tets, {} vertices, {} threads",
        c.positions.len(),
        rayon::current_num_threads()
    );
    let mut best = f64::INFINITY;
    for _ in 0..reps {
        let t = build(&c).unwrap();
        let p = t.report.phases;
        println!(
            "gather {:.3} sort {:.3} match {:.3} shell {:.3} total {:.3} s  {:.2} M/s",
            p.gather,
            p.sort,
            p.matching,
            p.shell,
            t.report.seconds,
            ne as f64 / t.report.seconds / 1e6
        );
        best = best.min(t.report.seconds);
    }
    println!(
        "best {:.3} s = {:.2} M tets/s",
        best,
        ne as f64 / best / 1e6
    );
}
