//! Compaction rate and bytes per element: `cargo run --release -p shellmarch-compact --example
//! rate [millions]`. Synthetic elements with random-ish distinct ids (the rate does not depend
//! on the mesh's geometry), per type; prints elements/s of `compact` and bytes per element of
//! the record + tag against the full vertex array.
use shellmarch_compact::compact;
use shellmarch_mesh::Elements;
use std::time::Instant;

fn ids<const N: usize>(k: u64) -> [u32; N] {
    // A cheap mix: distinct within an element, spread over 2^32.
    let mut out = [0u32; N];
    let mut x = k.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ 0x1234_5678;
    for (j, o) in out.iter_mut().enumerate() {
        x ^= x >> 29;
        x = x.wrapping_mul(0xbf58_476d_1ce4_e5b9);
        *o = ((x >> 32) as u32 & !7) | j as u32;
    }
    out
}

fn main() {
    let m: f64 = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(10.0);
    let n = (m * 1e6) as usize;
    println!(
        "{} threads, {n} elements per run",
        rayon::current_num_threads()
    );
    for (name, fill) in [
        ("tets", 0usize),
        ("pyramids", 1),
        ("wedges", 2),
        ("hexes", 3),
    ] {
        let mut e = Elements::default();
        match fill {
            0 => e.tets = (0..n as u64).map(ids::<4>).collect(),
            1 => e.pyramids = (0..n as u64).map(ids::<5>).collect(),
            2 => e.wedges = (0..n as u64).map(ids::<6>).collect(),
            _ => e.hexes = (0..n as u64).map(ids::<8>).collect(),
        }
        let _ = compact(&e); // warm-up
        let t = Instant::now();
        let reps = 3;
        let mut bytes = 0;
        for _ in 0..reps {
            bytes = compact(&e).bytes();
        }
        let s = t.elapsed().as_secs_f64() / reps as f64;
        let full = [16, 20, 24, 32][fill];
        println!(
            "{name:9} {:7.1} M elements/s   {:.2} B/element compact (record + tag) vs {full} B full",
            n as f64 / s / 1e6,
            bytes as f64 / n as f64
        );
    }
}
