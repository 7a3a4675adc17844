//! Connectivity + shell, phases per run, the default bucketed sort alternating with the packed
//! radix sort so that load from elsewhere hits both alike (for profiling and A/B checks):
//! `cargo run --release -p shellmarch-topology --example tet_rate -- [elements] [reps] [tets|hexes]`.
use shellmarch_topology::{build_with, synth, BuildParams};

fn main() {
    let mut a = std::env::args().skip(1);
    let n: usize = a.next().and_then(|s| s.parse().ok()).unwrap_or(10_000_000);
    let reps: usize = a.next().and_then(|s| s.parse().ok()).unwrap_or(5);
    let c = match a.next().as_deref() {
        Some("hexes") => {
            let s = (n as f64).cbrt().round() as usize;
            synth::hex_block(s, s, s)
        }
        _ => synth::tet_block_of(n),
    };
    let ne = c.elements.total();
    println!(
        "{ne} elements, {} vertices, {} threads",
        c.positions.len(),
        rayon::current_num_threads()
    );
    let mut best = [f64::INFINITY; 2];
    for _ in 0..reps {
        for (k, p) in [BuildParams::bucket(), BuildParams::radix()]
            .iter()
            .enumerate()
        {
            let t = build_with(&c, p).unwrap();
            let ph = t.report.phases;
            println!(
                "{:?}: gather {:.3} sort {:.3} match {:.3} shell {:.3} total {:.3} s  {:.2} M/s",
                p.sort,
                ph.gather,
                ph.sort,
                ph.matching,
                ph.shell,
                t.report.seconds,
                ne as f64 / t.report.seconds / 1e6
            );
            best[k] = best[k].min(t.report.seconds);
        }
    }
    for (k, name) in ["Bucket", "Radix"].iter().enumerate() {
        println!(
            "{name}: best {:.3} s = {:.2} M elements/s",
            best[k],
            ne as f64 / best[k] / 1e6
        );
    }
}
