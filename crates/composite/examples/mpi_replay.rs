//! Composites a frame over MPI and checks it, on rank 0, against `composite_virtual` over all
//! ranks' lists and against one rank holding every cluster (bitwise).
//!
//! ```text
//! mpirun --oversubscribe -np 4 target/debug/examples/mpi_replay [options]
//!   --width W --height H     frame (default 64 x 48)
//!   --clusters C --frags F   synthetic scene: C clusters (round-robin over ranks), F per pixel
//!   --seed S                 scene seed
//!   --max M                  Fixed { max: M, overflow: Merge } lists instead of All
//!   --dumps DIR              replay DIR/rank<r>.smfrags (written by --write-dumps) instead
//!   --write-dumps DIR        also save each rank's lists there
//!   --bad-rank K             rank K passes unsorted lists: every rank must get the same error
//! ```
//! Prints `ALL OK` on rank 0 when every check passed, and exits non-zero otherwise.

use std::path::PathBuf;
use std::process::ExitCode;

use shellmarch_composite::synth::SynthScene;
use shellmarch_composite::*;

struct Args {
    scene: SynthScene,
    policy: FragmentPolicy,
    dumps: Option<PathBuf>,
    write_dumps: Option<PathBuf>,
    bad_rank: Option<usize>,
}

fn parse() -> Result<Args, String> {
    let mut a = Args {
        scene: SynthScene {
            width: 64,
            height: 48,
            clusters: 13,
            frags_per_pixel: 12,
            depth_levels: 5,
            unique_depths: false,
            seed: 1,
        },
        policy: FragmentPolicy::All,
        dumps: None,
        write_dumps: None,
        bad_rank: None,
    };
    let mut it = std::env::args().skip(1);
    while let Some(k) = it.next() {
        let mut v = || it.next().ok_or(format!("{k} needs a value"));
        let num = |s: String| s.parse::<u64>().map_err(|e| format!("{k} {s}: {e}"));
        match k.as_str() {
            "--width" => a.scene.width = num(v()?)? as u32,
            "--height" => a.scene.height = num(v()?)? as u32,
            "--clusters" => a.scene.clusters = num(v()?)? as u32,
            "--frags" => a.scene.frags_per_pixel = num(v()?)? as u32,
            "--seed" => a.scene.seed = num(v()?)?,
            "--max" => {
                a.policy = FragmentPolicy::Fixed {
                    max: num(v()?)? as usize,
                    overflow: Overflow::Merge,
                }
            }
            "--dumps" => a.dumps = Some(v()?.into()),
            "--write-dumps" => a.write_dumps = Some(v()?.into()),
            "--bad-rank" => a.bad_rank = Some(num(v()?)? as usize),
            _ => return Err(format!("unknown argument {k}")),
        }
    }
    Ok(a)
}

fn lists_of(a: &Args, rank: usize, nranks: usize) -> Result<PixelLists, String> {
    match &a.dumps {
        Some(dir) => {
            let Dump { lists: l, info } = load_with_info(dir.join(format!("rank{rank}.smfrags")))
                .map_err(|e| e.to_string())?;
            if (info.rank as usize, info.nranks as usize) != (rank, nranks) {
                return Err(format!(
                    "dump of rank {} of {} replayed as rank {rank} of {nranks}",
                    info.rank, info.nranks
                ));
            }
            Ok(l)
        }
        None => Ok(a.scene.rank_lists(rank as u32, nranks as u32, a.policy)),
    }
}

fn same_bits(a: &Image, b: &Image) -> Result<(), String> {
    if (a.width, a.height) != (b.width, b.height) {
        return Err("frame size differs".into());
    }
    for p in 0..a.rgba.len() {
        if a.rgba[p].map(f32::to_bits) != b.rgba[p].map(f32::to_bits)
            || a.depth[p].to_bits() != b.depth[p].to_bits()
            || a.fragments[p] != b.fragments[p]
        {
            return Err(format!(
                "pixel {p}: {:?} {} {} vs {:?} {} {}",
                a.rgba[p], a.depth[p], a.fragments[p], b.rgba[p], b.depth[p], b.fragments[p]
            ));
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    let comm = MpiComm::init().expect("MPI initialises once");
    let (me, nr) = (comm.rank(), comm.size());
    let args = match parse() {
        Ok(a) => a,
        Err(e) => comm.abort(&e),
    };
    let mut lists = lists_of(&args, me, nr).unwrap_or_else(|e| comm.abort(&e));
    if let Some(dir) = &args.write_dumps {
        let info = DumpInfo {
            rank: me as u32,
            nranks: nr as u32,
            encoding: Encoding::Full,
        };
        save_with(dir.join(format!("rank{me}.smfrags")), &lists, &info)
            .unwrap_or_else(|e| comm.abort(&e.to_string()));
    }

    if let Some(k) = args.bad_rank {
        if k == me {
            // Reverse the first list of two or more: no longer depth-sorted.
            if let Some(p) = (0..lists.pixels()).find(|&p| {
                let l = lists.list(p);
                l.len() >= 2 && l[0].depth < l[l.len() - 1].depth
            }) {
                let r = lists.offsets[p] as usize..lists.offsets[p + 1] as usize;
                lists.frags[r].reverse();
            }
        }
        return match composite(&comm, &lists, Mode::Deep, 0.0) {
            Err(CompositeError::InvalidLists { rank, .. }) if rank == k => {
                println!("rank {me}: agreed error: lists of rank {rank} invalid");
                if me == 0 {
                    println!("ALL OK np={nr} (error agreed)");
                }
                ExitCode::SUCCESS
            }
            other => {
                println!("rank {me}: expected InvalidLists {{ rank: {k} }}, got {other:?}");
                ExitCode::FAILURE
            }
        };
    }

    let icet_key = me as f64;
    let mut failures = 0;
    let all: Option<Vec<PixelLists>> = (me == 0).then(|| {
        (0..nr)
            .map(|r| lists_of(&args, r, nr).unwrap_or_else(|e| comm.abort(&e)))
            .collect()
    });
    let keys: Vec<f64> = (0..nr).map(|r| r as f64).collect();
    for mode in [Mode::Deep, Mode::Icet] {
        for encoding in [Encoding::Full, Encoding::Compact8] {
            for merge in [Merge::Scan, Merge::Heap] {
                let params = CompositeParams {
                    mode,
                    encoding,
                    merge,
                };
                let Composited {
                    image: img,
                    stats: st,
                } = composite_with(&comm, &lists, &params, icet_key)
                    .unwrap_or_else(|e| comm.abort(&e.to_string()));
                let Some(all) = &all else { continue };
                let img = img.expect("rank 0 gets the image");
                let want = composite_virtual_with(all, &params, &keys)
                    .unwrap_or_else(|e| comm.abort(&e.to_string()))
                    .image;
                let mut verdict = same_bits(&img, &want).map_err(|e| format!("vs virtual: {e}"));
                // One rank holding every cluster: the same bits (deep, full precision, where
                // the per-rank lists are not truncated).
                if verdict.is_ok()
                    && mode == Mode::Deep
                    && encoding == Encoding::Full
                    && args.policy == FragmentPolicy::All
                    && args.dumps.is_none()
                {
                    let union = args.scene.rank_lists(0, 1, FragmentPolicy::All);
                    let one = composite(&LocalComm, &union, Mode::Deep, 0.0)
                        .unwrap()
                        .image
                        .unwrap();
                    verdict = same_bits(&img, &one).map_err(|e| format!("vs 1 rank: {e}"));
                }
                let tag = format!("np={nr} {mode:?} {encoding:?} {merge:?}");
                match verdict {
                    Ok(()) => println!(
                        "ok {tag}: bits {} max_list {} sent {} B recv {} B copies {} ({} B) {:.3} ms",
                        st.counter_bits,
                        st.max_list,
                        st.bytes_sent,
                        st.bytes_received,
                        st.host_copies,
                        st.host_copy_bytes,
                        st.seconds * 1e3
                    ),
                    Err(e) => {
                        failures += 1;
                        println!("FAILED {tag}: {e}");
                    }
                }
            }
        }
    }
    if me == 0 {
        if failures == 0 {
            println!("ALL OK np={nr}");
        } else {
            println!("{failures} checks FAILED");
            return ExitCode::FAILURE;
        }
    }
    ExitCode::SUCCESS
}
