//! Rays/s of every shell traversal on one generated lander: `cpu` (the renderer's f64 CPU
//! traversal, `shellmarch_shell_bvh::traverse`, without marching; rayon over pixels),
//! `compute_bvh`, `rt_pipeline` and `ray_query` (where the device has them).
//!
//! ```text
//! cargo xtask bench traversal [--elements N] [--clusters C] [--partition graph|interleaved|sfc]
//!     [--size S | --size WxH] [--traversals cpu,compute_bvh,rt_pipeline,ray_query] [--reps R]
//!     [--threads T] [--no-gpu] [--seed S] [--pixels FILE | --rect X,Y,W,H] [--around R]
//!     [--cpu-variants f32in,emu,emu_fma,emu_rcp]
//! ```
//!
//! - A `PASSES` line per GPU traversal: slots where the write pass found another number of
//!   segments than the count pass (`TraverseStats::pass_mismatches`; both passes share one entry
//!   point unless `SHELLMARCH_TRAVERSE_SPLIT=1`), and the traversal's own lost count.
//! - `--pixels FILE` (pixel indices `y·width + x`, whitespace or comma separated, `#` comments)
//!   or `--rect X,Y,W,H` traces only those pixels of the full-size camera (every traversal, the
//!   reference too), `--around R` adds the (2R+1)² neighbourhood of each; the GPU then sees one
//!   row of the selected rays (same f32 directions as in the full image).
//! - `--cpu-variants`: extra CPU rows compared like the GPU rows: `f32in` = the f64 CPU traversal
//!   on exactly the inputs the GPU gets (per cluster the eye `origin + f32(eye − origin)`, the
//!   f32 direction, the vertices snapped by `GpuFrame`), `emu` = `traverse_bvh.wgsl` emulated
//!   on the CPU in f32 ([`shellmarch_gpu::walk_emu`]), `emu_fma` = the same with the dot
//!   products contracted into FMAs, `emu_rcp` with reciprocal directions.
//!
//! Per traversal it prints one `RESULT {json}` line and a table row: median wall time over
//! `--reps` runs after one warm-up (which builds the acceleration structures; their build time
//! is reported apart), rays/s and segments/s on that wall time and on the summed GPU timestamps
//! of the traversal dispatches (count, scan, write), and the error against the CPU traversal
//! (the reference, f64): per (pixel, cluster) segment-count differences (`lost` = CPU segments
//! missing, `extra` = surplus) and, where counts agree, the largest |Δt| of entry and exit
//! (absolute, and over the scene diameter). The CPU row's `lost` counts exits for which its own
//! backward trace found no entry (holes). A traversal the device lacks prints
//! `SKIP <name>: <reason>`. Each disagreement is classified by the example
//! `traversal_mismatches` (the same arguments).
//!
//! The GPU is the device `shellmarch_vk` picks (a hardware GPU first; `SHELLMARCH_DEVICE`
//! overrides; lavapipe when it is the only one).

mod common;

use clap::Parser;
use common::{compare, cpu_variant_rows, gpu_rows, reference, Error, Setup};

#[derive(Parser)]
#[command(about = "Rays/s of every shell traversal on one generated lander")]
struct Cli {
    #[command(flatten)]
    args: common::Args,
}

fn main() {
    let a = Cli::parse().args;
    let s = Setup::new(&a);
    let rays_n = s.sel.len() as u64;
    // The reference: the CPU traversal (timed as the `cpu` row when asked for).
    let with_cpu = a.traversals.iter().any(|t| t == "cpu");
    let (cpu, holes) = reference(&s, if with_cpu { a.reps } else { 1 });
    let want = cpu.segs.clone();
    let mut rows: Vec<(common::Row, Error)> = Vec::new();
    if with_cpu {
        let err = Error {
            lost: holes,
            ..Error::default()
        };
        rows.push((cpu, err));
    }
    for r in cpu_variant_rows(&s, &a)
        .into_iter()
        .chain(gpu_rows(&s, &a, &want))
    {
        let (err, _) = compare(&want, &r.segs);
        rows.push((r, err));
    }

    println!(
        "| traversal | device | wall s | rays/s | kernel s | rays/s (kernel) | segments | \
         segments/s | lost (max path-length Δ) | extra | max abs Δt | max abs Δt / diameter | AS build s |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    let fmt = |x: Option<f64>, p: usize| x.map_or("–".to_string(), |v| format!("{v:.p$}"));
    let (diam, elements, shell_tris) = (s.diam, s.elements, s.shell_tris);
    for (r, err) in &rows {
        let rps = rays_n as f64 / r.wall_s;
        let krps = r.kernel_s.map(|k| rays_n as f64 / k);
        let segments = r.segs.len();
        println!(
            "| {} | {} | {:.4} | {:.3e} | {} | {} | {} | {:.3e} | {} ({:.1e}) | {} | {:.2e} | {:.2e} | {} |",
            r.name,
            r.device,
            r.wall_s,
            rps,
            fmt(r.kernel_s, 4),
            krps.map_or("–".into(), |v| format!("{v:.3e}")),
            segments,
            segments as f64 / r.wall_s,
            err.lost,
            err.lost_len,
            err.extra,
            err.max_dt,
            err.max_dt / diam,
            fmt(r.build_s, 4),
        );
        println!(
            "RESULT {{\"traversal\":\"{}\",\"device\":{:?},\"elements\":{elements},\"clusters\":{},\
             \"shell_triangles\":{shell_tris},\"width\":{},\"height\":{},\"rays\":{rays_n},\
             \"wall_s\":{},\"rays_per_s\":{},\"kernel_s\":{},\"segments\":{},\"segments_per_s\":{},\
             \"lost\":{},\"lost_path_length_delta\":{},\"extra\":{},\"max_abs_dt\":{},\"diameter\":{diam},\"reference\":\"cpu f64\"}}",
            r.name,
            r.device,
            s.preps.len(),
            a.width(),
            a.height(),
            r.wall_s,
            rps,
            r.kernel_s.map_or("null".into(), |k| k.to_string()),
            segments,
            segments as f64 / r.wall_s,
            err.lost,
            err.lost_len,
            err.extra,
            err.max_dt,
        );
    }
}
