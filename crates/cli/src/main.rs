//! `shellmarch` — render huge unstructured meshes where they are.
//!
//! Subcommands: `render`, `mesh info`, `generate`, `demo`, `convert`, `view`. Logs go to stderr
//! (`RUST_LOG` or `-v` for more); machine-readable output goes to stdout (`--json`) or files.

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use serde_json::json;
use shellmarch_composite::Comm;
use shellmarch_mesh::ElemType;
use std::path::{Path, PathBuf};

mod demo_view;
mod test_hooks;
mod topology_info;

use demo_view::{cmd_demo, cmd_view, DemoArgs, ViewArgs};

#[derive(Parser)]
#[command(
    name = "shellmarch",
    version,
    about = "Data-parallel direct volume rendering of huge unstructured meshes"
)]
struct Cli {
    /// More log output (-v: debug, -vv: trace).
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    verbose: u8,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Render a scene file (alone or under mpirun).
    Render(RenderArgs),
    /// Inspect meshes.
    Mesh {
        #[command(subcommand)]
        cmd: MeshCmd,
    },
    /// Generate demo and test meshes (`lander` or a hard case).
    Generate(GenerateArgs),
    /// Generate the demo lander (cached), render it, write demo.png.
    Demo(DemoArgs),
    /// Convert between formats (.vtu .pvtu .vtk .pvd, UGRID variants, Fun3D dumps).
    Convert(ConvertArgs),
    /// Interactive viewer (wgpu): a scene, or the demo lander; scripted and headless runs.
    View(ViewArgs),
}

#[derive(Args)]
struct ConvertArgs {
    input: PathBuf,
    /// Output: .vtu, .pvtu, a UGRID name (e.g. mesh.lb8.ugrid), or a Fun3D prefix with --fun3d.
    output: PathBuf,
    /// Split a single input file into clusters by this cell array.
    #[arg(long)]
    clusters_by: Option<String>,
    /// Repartition into this many clusters (loads the whole mesh).
    #[arg(long)]
    repartition: Option<usize>,
    /// Partitioner for --repartition: graph | interleaved | sfc.
    #[arg(long, default_value = "graph")]
    partition: String,
    /// Write a Fun3D-style dump with this prefix (output path = prefix).
    #[arg(long)]
    fun3d: bool,
    /// zlib-compress VTU/PVTU data blocks.
    #[arg(long)]
    zlib: bool,
}

#[derive(Args)]
struct RenderArgs {
    scene: PathBuf,
    /// EXR output (RGBA premultiplied f32, Z, fragments, steps).
    #[arg(short, long)]
    output: Option<PathBuf>,
    /// PNG output (over the background, sRGB).
    #[arg(long)]
    png: Option<PathBuf>,
    /// JSON report.
    #[arg(long)]
    report: Option<PathBuf>,
    /// PNG heat map of fragments per pixel across ranks.
    #[arg(long)]
    heatmap: Option<PathBuf>,
    /// Frames to render after the warm-up frame.
    #[arg(long, default_value_t = 0)]
    frames: usize,
    /// Refuse meshes with inverted, mirrored or tangled elements (`mesh.validation = "strict"`).
    #[arg(long)]
    strict: bool,
    /// Total orbit angle in degrees over the frames.
    #[arg(long, default_value_t = 0.0)]
    orbit: f64,
    /// Load even when the memory estimate exceeds the memory available (the scene's
    /// `mesh.memory_check = false`).
    #[arg(long)]
    no_memory_check: bool,
}

#[derive(Subcommand)]
enum MeshCmd {
    /// Counts per type, clusters, bounds, fields and ranges, validation, bytes.
    Info {
        path: PathBuf,
        /// Machine-readable output (stable keys, see docs/cli.md).
        #[arg(long)]
        json: bool,
        /// Split a single file into clusters by this cell array.
        #[arg(long)]
        clusters_by: Option<String>,
        /// Also build each cluster's connectivity and shell (in parallel) and report shell
        /// faces and the bytes of the structures the render keeps, per cluster and summed.
        #[arg(long)]
        topology: bool,
    },
}

#[derive(Args)]
struct GenerateArgs {
    /// `lander`, or a hard case: slivers, nonplanar_hex, seam_gap, seam_overlap, inverted, offset_1e5, ...
    what: String,
    #[arg(long, default_value_t = 200_000)]
    elements: usize,
    #[arg(long, default_value_t = 8)]
    clusters: usize,
    /// graph | interleaved | sfc
    #[arg(long, default_value = "graph")]
    partition: String,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Output .pvtu (pieces beside it) or .vtu (single cluster only).
    #[arg(short, long)]
    output: PathBuf,
    /// zlib-compress the data blocks.
    #[arg(long)]
    zlib: bool,
}

/// glibc's malloc raises its mmap threshold to the size of every large block freed, so the
/// decode buffers freed by the loading threads stay in their arenas and the process keeps them
/// (a 1 M-element render peaked at 131 MB instead of 87 MB). A fixed threshold of 1 MiB makes
/// every large buffer its own mapping, returned to the system when freed.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn fixed_mmap_threshold() {
    extern "C" {
        fn mallopt(param: std::ffi::c_int, value: std::ffi::c_int) -> std::ffi::c_int;
    }
    const M_MMAP_THRESHOLD: std::ffi::c_int = -3;
    // SAFETY: mallopt only changes allocator parameters; called before any other thread runs.
    unsafe {
        mallopt(M_MMAP_THRESHOLD, 1 << 20);
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn fixed_mmap_threshold() {}

fn main() {
    fixed_mmap_threshold();
    let cli = Cli::parse();
    let level = match cli.verbose {
        0 => "info",
        1 => "debug",
        _ => "trace",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(level));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .init();
    let comm = make_comm();
    // The GPU crates read no environment: the device variables are read here, once; so are the
    // CPU frame's options (docs/cli.md).
    let device = shellmarch_vk::ContextOptions::from_env();
    let cpu = shellmarch_render::frame::CpuOptions::from_env();
    let res = match cli.cmd {
        Cmd::Render(a) => device
            .map_err(Into::into)
            .and_then(|d| cmd_render(&a, comm.as_ref(), d, cpu)),
        Cmd::Mesh {
            cmd:
                MeshCmd::Info {
                    path,
                    json,
                    clusters_by,
                    topology,
                },
        } => cmd_info(&path, json, clusters_by, topology),
        Cmd::Generate(a) => cmd_generate(&a),
        Cmd::Demo(a) => device
            .map_err(Into::into)
            .and_then(|d| cmd_demo(&a, comm.as_ref(), d, cpu)),
        Cmd::Convert(a) => cmd_convert(&a),
        Cmd::View(a) => device
            .map_err(Into::into)
            .and_then(|d| cmd_view(&a, comm.as_ref(), d, cpu)),
    };
    if let Err(e) = res {
        let msg = format!("error: {}", error_chain(&e));
        if comm.size() > 1 {
            // Other ranks may be waiting in a collective: stop them all.
            comm.abort(&format!("rank {}: {msg}", comm.rank()));
        }
        eprintln!("{msg}");
        std::process::exit(1);
    }
}

/// The GPU options the environment sets: the one place the GPU variables are read (docs/cli.md
/// lists them); the libraries read none.
fn gpu_env() -> shellmarch_render::TraversalOptions {
    shellmarch_render::TraversalOptions::from_env()
}

fn make_comm() -> Box<dyn Comm> {
    #[cfg(feature = "mpi")]
    {
        if let Some(c) = shellmarch_composite::MpiComm::init() {
            return test_hooks::wrap(Box::new(c));
        }
    }
    test_hooks::wrap(Box::new(shellmarch_composite::LocalComm))
}

fn cmd_render(
    a: &RenderArgs,
    comm: &dyn Comm,
    device: shellmarch_vk::ContextOptions,
    cpu: shellmarch_render::frame::CpuOptions,
) -> Result<()> {
    let mut scene = shellmarch_render::scene::Scene::load(&a.scene)?;
    if a.no_memory_check {
        scene.mesh.memory_check = false;
    }
    if a.strict {
        scene.mesh.validation = shellmarch_render::scene::Validation::Strict;
    }
    if a.output.is_none() && a.png.is_none() && a.report.is_none() {
        bail!("nothing to write: give -o out.exr, --png out.png and/or --report report.json");
    }
    let opts = shellmarch_render::RenderOptions {
        exr: a.output.clone(),
        png: a.png.clone(),
        report: a.report.clone(),
        heatmap: a.heatmap.clone(),
        frames: a.frames,
        orbit_deg: a.orbit,
        default_size: None,
        traversal: gpu_env(),
        device,
        cpu,
    };
    let report = shellmarch_render::render(&scene, comm, &opts)?;
    if let Some(r) = report {
        summary(&r);
    }
    Ok(())
}

/// The error and its causes, outermost first, joined by ": " (each error's `Display` says only
/// its own part, so every cause appears once).
fn error_chain(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if text.is_empty() {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&text);
    }
    out
}

/// One screen of human summary on stderr.
fn summary(r: &shellmarch_render::Report) {
    let elements: u64 = r.per_rank.iter().map(|x| x.elements).sum();
    let clusters: usize = r.per_rank.iter().map(|x| x.clusters.len()).sum();
    let skipped: usize = r
        .per_rank
        .iter()
        .map(|x| x.clusters_skipped_empty.len())
        .sum();
    eprintln!(
        "shellmarch render: {}x{} px, {} rank(s), backend {} ({}), traversal {}",
        r.width, r.height, r.ranks, r.backend, r.device, r.traversal
    );
    eprintln!("  mesh: {elements} elements in {clusters} clusters ({skipped} skipped: transparent under the transfer function)");
    eprintln!(
        "  mode {}{}, compositor {}, fragments {}",
        r.mode,
        r.step
            .map(|s| format!(" (step {s:.4e})"))
            .unwrap_or_default(),
        r.compositor,
        r.fragments
    );
    eprintln!(
        "  fragments per pixel: max {} mean {:.2}; lost segments {}",
        r.fragments_max_per_pixel_all_ranks, r.fragments_mean_per_pixel_all_ranks, r.lost_segments
    );
    for p in &r.per_rank {
        let st = |k: &str| p.stages_s.get(k).copied().unwrap_or(0.0);
        eprintln!(
            "  rank {}: {} elements, load {:.2}s topology {:.2}s bvh {:.2}s trace+march {:.2}s (GPU: trace {:.2}s march {:.2}s) composite {:.3}s, {} segments, {} element steps",
            p.rank,
            p.elements,
            st("load"),
            st("topology"),
            st("bvh_build"),
            st("traversal_and_marching") + st("traversal") + st("marching"),
            st("traversal"),
            st("marching"),
            st("compositing"),
            p.frame.segments,
            p.frame.element_steps
        );
    }
    if r.frame_times_s.len() > 1 {
        let f = &r.frame_times_s[1..];
        eprintln!(
            "  frames after warm-up: {} , mean {:.3}s",
            f.len(),
            f.iter().sum::<f64>() / f.len() as f64
        );
    }
    eprintln!("  total {:.2}s", r.total_s);
}

/// Counts per type as a JSON object keyed like `cells`.
fn by_type(c: &shellmarch_mesh::TypeCounts) -> serde_json::Value {
    let mut m = serde_json::Map::new();
    for t in ElemType::ALL {
        m.insert(t.name().into(), json!(c.get(t)));
    }
    serde_json::Value::Object(m)
}

fn cmd_info(path: &Path, as_json: bool, clusters_by: Option<String>, topology: bool) -> Result<()> {
    let opts = shellmarch_ingest::ReadOptions {
        clusters_by,
        progress: !as_json,
        ..Default::default()
    };
    let res = shellmarch_ingest::read(path, &opts)?;
    let mesh = &res.mesh;
    let v = mesh.validate();
    let mut cells = serde_json::Map::new();
    let mut inverted = serde_json::Map::new();
    for t in ElemType::ALL {
        cells.insert(t.name().into(), json!(mesh.count(t)));
        inverted.insert(t.name().into(), json!(v.inverted.get(t)));
    }
    let mut fields = serde_json::Map::new();
    let mut field_info = serde_json::Map::new();
    for name in mesh.field_names() {
        let f = mesh
            .clusters
            .iter()
            .find_map(|c| c.field(&name))
            .expect("listed");
        let r = mesh
            .field_range(&name)
            .map(|(a, b)| json!([a, b]))
            .unwrap_or(json!(null));
        fields.insert(name.clone(), r);
        field_info.insert(
            name.clone(),
            json!({"association": f.association, "components": f.components}),
        );
    }
    let b = mesh.bytes();
    let topo = if topology {
        Some(topology_info::build(mesh).with_context(|| path.display().to_string())?)
    } else {
        None
    };
    let mut out = json!({
        "points": mesh.points(),
        "cells": cells,
        "clusters": mesh.clusters.len(),
        "bounds": mesh.bounds().map(|b| b.to_vec()).unwrap_or_default(),
        "fields": fields,
        "field_info": field_info,
        "validation": {
            "inverted": v.inverted_total(),
            "degenerate": v.degenerate_total(),
            "nonfinite": v.nonfinite,
            "skipped_cells": res.skipped_cells,
            "index_out_of_range": v.index_out_of_range,
            "inverted_by_type": inverted,
            "inverted_examples": v.inverted_examples.iter().map(|(c, t, i)| json!({"cluster": c, "type": t.name(), "index": i})).collect::<Vec<_>>(),
            "mirrored": v.mirrored_total(),
            "tangled": v.tangled_total(),
            "mirrored_by_type": by_type(&v.mirrored),
            "tangled_by_type": by_type(&v.tangled),
            "mirrored_examples": v.mirrored_examples.iter().map(|(c, t, i)| json!({"cluster": c, "type": t.name(), "index": i})).collect::<Vec<_>>(),
            "tangled_examples": v.tangled_examples.iter().map(|(c, t, i)| json!({"cluster": c, "type": t.name(), "index": i})).collect::<Vec<_>>(),
        },
        "skipped_by_kind": res.skipped_by_kind,
        "ghost_cells_dropped": res.ghost_cells_dropped,
        "format": res.format,
        "global_ids": mesh.clusters.first().map(|c| json!(c.global_id_source)).unwrap_or(json!(null)),
        "bytes": {"positions": b.positions, "global_ids": b.global_ids, "elements": b.elements, "fields": b.fields, "total": b.total()},
    });
    if let Some((t, wall)) = &topo {
        let (total, detail) = topology_info::json(t, *wall);
        for k in [
            "elements_compact",
            "elements_naive",
            "connectivity",
            "shell",
        ] {
            out["bytes"][k] = total["bytes"][k].clone();
        }
        out["topology"] = total;
        out["clusters_detail"] = detail;
    }
    if as_json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!("{}: {}", path.display(), res.format);
        println!(
            "  points {}   clusters {}",
            mesh.points(),
            mesh.clusters.len()
        );
        for t in ElemType::ALL {
            println!(
                "  {:<11} {:>12}   inverted {}",
                t.name(),
                mesh.count(t),
                v.inverted.get(t)
            );
        }
        if let Some(b) = mesh.bounds() {
            println!(
                "  bounds [{:.6}, {:.6}, {:.6}] .. [{:.6}, {:.6}, {:.6}]",
                b[0], b[1], b[2], b[3], b[4], b[5]
            );
        }
        for (k, r) in &fields {
            println!("  field {k}: {r}");
        }
        println!(
            "  validation: {} inverted, {} mirrored, {} tangled, {} degenerate, {} non-finite, {} out-of-range indices, {} skipped cells, {} ghost cells dropped",
            v.inverted_total(),
            v.mirrored_total(),
            v.tangled_total(),
            v.degenerate_total(),
            v.nonfinite,
            v.index_out_of_range,
            res.skipped_cells,
            res.ghost_cells_dropped
        );
        println!("  bytes: {:.1} MiB", b.total() as f64 / 1048576.0);
        if let Some((t, wall)) = &topo {
            topology_info::print(t, *wall);
        }
    }
    Ok(())
}

fn generate_mesh(
    what: &str,
    elements: usize,
    clusters: usize,
    partition: &str,
    seed: u64,
) -> Result<shellmarch_mesh::Mesh> {
    if what == "lander" {
        let part: shellmarch_generate::Partition = partition
            .parse()
            .map_err(|e| anyhow::anyhow!("--partition {partition}: {e:?}"))?;
        let p = shellmarch_generate::LanderParams {
            elements,
            clusters,
            partition: part,
            seed,
        };
        // a bar for generations that take more than about a second (drawn only on a terminal)
        let bar = if elements >= 2_000_000 {
            indicatif::ProgressBar::new(1000)
        } else {
            indicatif::ProgressBar::hidden()
        };
        bar.set_style(
            indicatif::ProgressStyle::with_template("{msg:>12} [{bar:40}] {percent}% {elapsed}")
                .unwrap(),
        );
        let mesh = shellmarch_generate::lander_with_progress(&p, &|stage: &str, f: f64| {
            bar.set_message(stage.to_string());
            bar.set_position((f.clamp(0.0, 1.0) * 1000.0) as u64);
        })
        .map_err(|e| anyhow::anyhow!("{e}"))?;
        bar.finish_and_clear();
        Ok(mesh)
    } else if shellmarch_generate::HARD_CASES.contains(&what) {
        shellmarch_generate::hard_case(what).map_err(|e| anyhow::anyhow!("{e}"))
    } else {
        bail!(
            "unknown mesh `{what}`: use `lander` or one of {}",
            shellmarch_generate::HARD_CASES.join(", ")
        )
    }
}

fn write_mesh(mesh: &shellmarch_mesh::Mesh, out: &Path, zlib: bool) -> Result<()> {
    let wo = shellmarch_ingest::WriteOptions { zlib };
    match out.extension().and_then(|e| e.to_str()) {
        Some("pvtu") => shellmarch_ingest::write_pvtu(out, mesh, &wo)?,
        Some("vtu") if mesh.clusters.len() == 1 => {
            shellmarch_ingest::write_vtu(out, &mesh.clusters[0], &wo)?
        }
        Some("vtu") => bail!(
            "{}: a .vtu holds one cluster; this mesh has {} — write a .pvtu",
            out.display(),
            mesh.clusters.len()
        ),
        _ => bail!("{}: output must end in .pvtu or .vtu", out.display()),
    }
    Ok(())
}

fn cmd_generate(a: &GenerateArgs) -> Result<()> {
    let t = std::time::Instant::now();
    let mesh = generate_mesh(&a.what, a.elements, a.clusters, &a.partition, a.seed)?;
    tracing::info!(
        "generated {} elements, {} points, {} clusters in {:.2}s",
        mesh.elements(),
        mesh.points(),
        mesh.clusters.len(),
        t.elapsed().as_secs_f64()
    );
    write_mesh(&mesh, &a.output, a.zlib)?;
    tracing::info!("wrote {}", a.output.display());
    Ok(())
}

fn cmd_convert(a: &ConvertArgs) -> Result<()> {
    let read = shellmarch_ingest::ReadOptions {
        clusters_by: a.clusters_by.clone(),
        progress: true,
        ..Default::default()
    };
    if let Some(k) = a.repartition {
        // Repartitioning needs the whole mesh: read, partition, write.
        let part: shellmarch_generate::Partition = a
            .partition
            .parse()
            .map_err(|e| anyhow::anyhow!("--partition {}: {e:?}", a.partition))?;
        let res = shellmarch_ingest::read(&a.input, &read)?;
        let mesh = shellmarch_generate::partition(&res.mesh, k, part, 1)
            .map_err(|e| anyhow::anyhow!("{}: {e}", a.input.display()))?;
        write_mesh(&mesh, &a.output, a.zlib)?;
        tracing::info!(
            "{} -> {}: {} elements in {} clusters ({} partition)",
            a.input.display(),
            a.output.display(),
            mesh.elements(),
            mesh.clusters.len(),
            a.partition
        );
        return Ok(());
    }
    let opts = shellmarch_ingest::ConvertOptions {
        read,
        format: a.fun3d.then_some(shellmarch_ingest::OutputFormat::Fun3d),
        zlib: a.zlib,
        progress: true,
        ..Default::default()
    };
    let r = shellmarch_ingest::convert(&a.input, &a.output, &opts)?;
    tracing::info!(
        "{} ({}) -> {} ({}): {} clusters, {} points, {} elements, {} inverted, {} files{}",
        a.input.display(),
        r.input_format,
        a.output.display(),
        r.output_format,
        r.clusters,
        r.points,
        r.elements,
        r.inverted,
        r.files.len(),
        if r.streamed {
            ", streamed cluster by cluster"
        } else {
            ""
        }
    );
    Ok(())
}
