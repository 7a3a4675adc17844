//! Deep compositing over virtual ranks: 512² pixels, R = 2..64 ranks, 1..16 fragments per pixel
//! (all ranks together), scan vs heap merge, Full vs Compact8 encoding. Prints a table of the
//! best of 3 runs: total, exchange (packing, counters, offsets, encode/decode, copies) and merge
//! times, bytes that would cross the network, and Compact8's error against Full.
//!
//! `cargo bench -p shellmarch-composite`; `SHELLMARCH_BENCH_SIZE` (frame edge),
//! `SHELLMARCH_BENCH_F` and `SHELLMARCH_BENCH_R` (comma lists) change the sweep.

use shellmarch_composite::synth::SynthScene;
use shellmarch_composite::*;

fn max_abs_diff(a: &Image, b: &Image) -> f32 {
    a.rgba
        .iter()
        .zip(&b.rgba)
        .flat_map(|(x, y)| (0..4).map(move |k| (x[k] - y[k]).abs()))
        .fold(0.0, f32::max)
}

fn main() {
    let size: u32 = std::env::var("SHELLMARCH_BENCH_SIZE")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(512);
    let list = |var: &str, default: &[u32]| -> Vec<u32> {
        std::env::var(var)
            .ok()
            .map(|s| s.split(',').filter_map(|v| v.trim().parse().ok()).collect())
            .unwrap_or_else(|| default.to_vec())
    };
    let fs = list("SHELLMARCH_BENCH_F", &[1, 4, 8, 16]);
    let rs = list("SHELLMARCH_BENCH_R", &[2, 4, 8, 16, 32, 64]);
    let reps = 3;
    println!(
        "# deep compositing, {size}x{size} pixels, virtual ranks in one process, {} rayon threads, best of {reps}",
        rayon::current_num_threads()
    );
    println!(
        "| R | F | frags | merge | encoding | total ms | exchange ms | merge ms | network MB | counter bits | max err vs Full |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    for &f in &fs {
        for &nr in &rs {
            let scene = SynthScene {
                width: size,
                height: size,
                clusters: 256,
                frags_per_pixel: f,
                depth_levels: 64,
                unique_depths: true,
                seed: 42,
            };
            let ranks = scene.all_ranks(nr, FragmentPolicy::All);
            let total: usize = ranks.iter().map(|l| l.frags.len()).sum();
            let full = composite_virtual(&ranks, Mode::Deep, &[]);
            for encoding in [Encoding::Full, Encoding::Compact8] {
                for merge in [Merge::Scan, Merge::Heap] {
                    let params = CompositeParams {
                        mode: Mode::Deep,
                        encoding,
                        merge,
                    };
                    let mut best: Option<Composited<Image>> = None;
                    for _ in 0..reps {
                        let r = composite_virtual_with(&ranks, &params, &[]).unwrap();
                        if best
                            .as_ref()
                            .is_none_or(|b| r.stats.seconds < b.stats.seconds)
                        {
                            best = Some(r);
                        }
                    }
                    let Composited {
                        image: img,
                        stats: st,
                    } = best.unwrap();
                    let err = max_abs_diff(&img, &full);
                    if encoding == Encoding::Full {
                        assert_eq!(err, 0.0, "merge algorithms must agree bitwise");
                    }
                    println!(
                        "| {nr} | {f} | {total} | {merge:?} | {encoding:?} | {:.1} | {:.1} | {:.1} | {:.2} | {} | {:.2e} |",
                        st.seconds * 1e3,
                        st.seconds_exchange * 1e3,
                        st.seconds_merge * 1e3,
                        st.bytes_sent as f64 / 1e6,
                        st.counter_bits,
                        err
                    );
                }
            }
        }
    }
    // IceT-style baseline for scale (one configuration per F).
    for f in [4u32, 16].into_iter().filter(|f| fs.contains(f)) {
        let nr = 16;
        let scene = SynthScene {
            width: size,
            height: size,
            clusters: 256,
            frags_per_pixel: f,
            depth_levels: 64,
            unique_depths: true,
            seed: 42,
        };
        let ranks = scene.all_ranks(nr, FragmentPolicy::All);
        let keys: Vec<f64> = (0..nr).map(|r| r as f64).collect();
        let full = composite_virtual(&ranks, Mode::Deep, &[]);
        let Composited {
            image: img,
            stats: st,
        } = composite_virtual_with(&ranks, &CompositeParams::icet(), &keys).unwrap();
        println!(
            "icet R={nr} F={f}: {:.1} ms, network {:.2} MB, max |IceT - Deep| = {:.3} (interleaved clusters)",
            st.seconds * 1e3,
            st.bytes_sent as f64 / 1e6,
            max_abs_diff(&img, &full)
        );
    }
}
