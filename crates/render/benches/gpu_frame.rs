//! Whole GPU frames against their kernels, and against the CPU backend, on the generated lander.
//!
//! Per size: the lander (graph partition) rendered with field `shock` at SIZE², the default dt,
//! eye [-14, -16, 8], target [1, 0, 0], fovy 40°, and the transfer function below (the demo's as
//! the benchmark was written, kept here so that the demo may change). Reported after one
//! warm-up frame: wall per frame (mean, min), the frame's GPU kernels (sum of the per-stage
//! timestamps) and wall / kernels, march element steps/s, rays/s, device memory, PSNR of the
//! Vulkan image against the CPU backend's, lost segments and submissions per frame. Rows are
//! printed and appended to the CSV.
//!
//! `--baseline-cli PATH` also renders the same scene files with another `shellmarch` binary (an
//! older commit's) in the same run, on the same device, and reports its frame times.
//!
//! Runs alone (a GPU machine without Rust takes the built binary and the same flags):
//! `cargo xtask bench gpu-frame -- --elements 1000000,10000000` or
//! `gpu_frame-<hash> --elements 1000000`.

use clap::Parser;
use shellmarch_composite::LocalComm;
use shellmarch_generate::{lander, LanderParams, Partition};
use shellmarch_render::scene::Scene;
use shellmarch_render::{render_clusters, RenderOptions, Report};
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Parser, Debug)]
#[command(about = "Whole GPU frames vs kernels vs the CPU backend on the generated lander")]
struct Args {
    /// Lander sizes (elements), comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1000000")]
    elements: Vec<usize>,
    /// Clusters per size (comma-separated, one per size); default 16 up to 2 M elements, 32 up
    /// to 20 M, 64 above.
    #[arg(long, value_delimiter = ',')]
    clusters: Vec<usize>,
    /// Image width and height.
    #[arg(long, default_value_t = 1024)]
    size: u32,
    /// Frames after the warm-up frame.
    #[arg(long, default_value_t = 3)]
    frames: usize,
    /// Traversals of the Vulkan backend, comma-separated, rendered side by side on the same mesh
    /// (the first is the `vulkan` row; others are `vulkan-<traversal>` rows).
    #[arg(long, value_delimiter = ',', default_value = "compute_bvh")]
    traversal: Vec<String>,
    /// Skip the CPU backend (then no PSNR).
    #[arg(long)]
    no_cpu: bool,
    /// Another `shellmarch` binary to render the same scenes with (before/after in one run).
    #[arg(long)]
    baseline_cli: Option<PathBuf>,
    /// Where meshes (PVTU, for the baseline binary) and scenes are written.
    #[arg(long, default_value = "target/gpu-frame-bench")]
    work_dir: PathBuf,
    /// CSV file rows are appended to.
    #[arg(long, default_value = "target/gpu_frame.csv")]
    csv: PathBuf,
}

const TF: &str = "[transfer_function]\npoints = [[0.0, 0.2, 0.4, 1.0, 0.0], [0.3, 0.2, 0.4, 1.0, 0.0], [0.5, 1.0, 0.7, 0.2, 0.5], [0.7, 0.9, 0.2, 0.1, 0.02], [1.0, 0.9, 0.1, 0.1, 0.02]]\nunit_distance = 0.5\n";

fn scene_text(mesh_path: &str, size: u32, backend: &str) -> String {
    format!(
        "[mesh]\npath = \"{mesh_path}\"\nfield = \"shock\"\n[camera]\neye = [-14.0, -16.0, 8.0]\ntarget = [1.0, 0.0, 0.0]\nfovy_deg = 40.0\nwidth = {size}\nheight = {size}\n{TF}[render]\nmode = \"volume\"\n{backend}\n"
    )
}

fn psnr(a: &[f32], b: &[f32]) -> f64 {
    let mse: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| ((x.clamp(0.0, 1.0) - y.clamp(0.0, 1.0)) as f64).powi(2))
        .sum::<f64>()
        / a.len().max(1) as f64;
    if mse == 0.0 {
        f64::INFINITY
    } else {
        10.0 * (1.0 / mse).log10()
    }
}

fn rgba(path: &Path) -> Vec<f32> {
    let ch = shellmarch_render::output::read_exr_channels(path)
        .unwrap()
        .channels;
    (0..ch["R"].len())
        .flat_map(|i| [ch["R"][i], ch["G"][i], ch["B"][i], ch["A"][i]])
        .collect()
}

fn after_warmup(r: &Report) -> (f64, f64) {
    let t = &r.frame_times_s[1.min(r.frame_times_s.len() - 1)..];
    (
        t.iter().sum::<f64>() / t.len() as f64,
        t.iter().cloned().fold(f64::INFINITY, f64::min),
    )
}

fn main() {
    let a = Args::parse();
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .init();
    std::fs::create_dir_all(&a.work_dir).unwrap();
    let new_csv = !a.csv.exists();
    let mut csv = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&a.csv)
        .unwrap();
    if new_csv {
        writeln!(csv, "elements,clusters,size,device,variant,wall_mean_s,wall_min_s,kernels_s,wall_over_kernels,march_steps_per_s,rays_per_s,device_bytes,psnr_vs_cpu_db,lost_segments,submissions").unwrap();
    }
    for (k, &n) in a.elements.iter().enumerate() {
        let clusters = a.clusters.get(k).copied().unwrap_or(match n {
            0..=2_000_000 => 16,
            2_000_001..=20_000_000 => 32,
            _ => 64,
        });
        let t = Instant::now();
        let mesh = lander(&LanderParams {
            elements: n,
            clusters,
            partition: Partition::Graph,
            seed: 1,
        })
        .unwrap();
        eprintln!(
            "lander: {} elements, {} clusters ({:.1}s)",
            mesh.elements(),
            mesh.clusters.len(),
            t.elapsed().as_secs_f64()
        );
        let dir = a.work_dir.join(format!("lander_{n}"));
        std::fs::create_dir_all(&dir).unwrap();
        let exr_of = |v: &str| dir.join(format!("{v}.exr"));
        let render = |variant: &str, backend: &str| -> Report {
            let sc = Scene::parse(
                &scene_text("lander.pvtu", a.size, backend),
                &dir.join(format!("{variant}.toml")),
            )
            .unwrap();
            let opts = RenderOptions {
                exr: Some(exr_of(variant)),
                frames: a.frames,
                orbit_deg: 0.0,
                device: shellmarch_testkit::device_options(),
                // The GPU variables (SHELLMARCH_TRAVERSE_REWALK=1 for the two-walk traversal).
                traversal: shellmarch_render::TraversalOptions::from_env(),
                ..Default::default()
            };
            render_clusters(
                mesh.clusters.clone(),
                &sc,
                &LocalComm,
                &opts,
                None,
                Instant::now(),
            )
            .unwrap()
            .expect("one rank")
        };
        let vk_of = |t: &str| format!("backend = \"vulkan\"\ntraversal = \"{t}\"");
        let vk = vk_of(&a.traversal[0]);
        let cpu = (!a.no_cpu).then(|| render("cpu", "backend = \"cpu\""));
        let gpu = render("vulkan", &vk);
        let cpu_img = cpu.as_ref().map(|_| rgba(&exr_of("cpu")));
        let pixels = a.size as f64 * a.size as f64;
        let mut row = |variant: &str, r: &Report, img: Option<Vec<f32>>| {
            let (mean, min) = after_warmup(r);
            let p = &r.per_rank[0];
            let kernels = p
                .stages_s
                .get("frame_kernels_s")
                .copied()
                .unwrap_or(f64::NAN);
            let march = p.stages_s.get("gpu.march").copied().unwrap_or(f64::NAN);
            let steps_per_s = p.frame.element_steps as f64 / march;
            let dev = p.bytes.get("device").copied().unwrap_or(0)
                + p.bytes.get("device_frame_buffers").copied().unwrap_or(0);
            let db = match (&cpu_img, img) {
                (Some(c), Some(g)) => psnr(c, &g),
                _ => f64::NAN,
            };
            let segments_vs_cpu = cpu.as_ref().map_or(String::new(), |c| {
                format!(
                    " | segments {} (CPU {}, traversal lost {})",
                    p.frame.segments, c.per_rank[0].frame.segments, p.frame.traversal_lost_segments
                )
            });
            println!(
                "{n:>11} el {clusters:>3} cl {}² {variant:<10} wall {mean:.4} s (min {min:.4}) kernels {kernels:.4} s ratio {:.2} | march {:.3} G steps/s | {:.1} M rays/s | device {:.2} GiB | PSNR vs CPU {db:.1} dB | lost {} | submissions {}{segments_vs_cpu} | {}",
                a.size,
                mean / kernels,
                steps_per_s / 1e9,
                pixels / mean / 1e6,
                dev as f64 / (1u64 << 30) as f64,
                r.lost_segments,
                p.submissions,
                r.device,
            );
            let stages: Vec<String> = p
                .stages_s
                .iter()
                .filter(|(k, _)| k.starts_with("gpu.") || k.starts_with("frame_"))
                .map(|(k, v)| format!("{k} {:.2} ms", v * 1e3))
                .collect();
            if !stages.is_empty() {
                println!("    last frame: {}", stages.join(", "));
            }
            writeln!(
                csv,
                "{n},{clusters},{},\"{}\",{variant},{mean},{min},{kernels},{},{steps_per_s},{},{dev},{db},{},{}",
                a.size,
                r.device,
                mean / kernels,
                pixels / mean,
                r.lost_segments,
                p.submissions
            )
            .unwrap();
        };
        if let Some(c) = &cpu {
            row("cpu", c, None);
        }
        let gimg = rgba(&exr_of("vulkan"));
        row("vulkan", &gpu, Some(gimg));
        for t in &a.traversal[1..] {
            let v = format!("vulkan-{t}");
            let r = render(&v, &vk_of(t));
            let img = rgba(&exr_of(&v));
            row(&v, &r, Some(img));
        }
        if let Some(cli) = &a.baseline_cli {
            // The older binary reads files: write the mesh and the scene once.
            let pvtu = dir.join("lander.pvtu");
            if !pvtu.exists() {
                shellmarch_ingest::write_pvtu(&pvtu, &mesh, &Default::default()).unwrap();
            }
            let scene = dir.join("baseline.toml");
            std::fs::write(&scene, scene_text("lander.pvtu", a.size, &vk)).unwrap();
            let report = dir.join("baseline.json");
            let st = std::process::Command::new(cli)
                .arg("render")
                .arg(&scene)
                .arg("-o")
                .arg(dir.join("baseline.exr"))
                .arg("--report")
                .arg(&report)
                .arg("--frames")
                .arg(a.frames.to_string())
                .status()
                .expect("baseline binary runs");
            assert!(st.success(), "baseline render failed");
            let j: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
            let times: Vec<f64> = j["frame_times_s"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect();
            let t = &times[1.min(times.len() - 1)..];
            let mean = t.iter().sum::<f64>() / t.len() as f64;
            let min = t.iter().cloned().fold(f64::INFINITY, f64::min);
            let p = &j["per_rank"][0]["stages_s"];
            let kernels: f64 = p
                .as_object()
                .unwrap()
                .iter()
                .filter(|(k, _)| k.starts_with("gpu.") && !k.starts_with("gpu.rt.build"))
                .map(|(_, v)| v.as_f64().unwrap_or(0.0))
                .sum();
            let db = cpu_img
                .as_ref()
                .map_or(f64::NAN, |c| psnr(c, &rgba(&dir.join("baseline.exr"))));
            println!(
                "{n:>11} el {clusters:>3} cl {}² baseline   wall {mean:.4} s (min {min:.4}) kernels (last frame's gpu.* timers) {kernels:.4} s ratio {:.2} | PSNR vs CPU {db:.1} dB | lost {}",
                a.size,
                mean / kernels,
                j["lost_segments"]
            );
            writeln!(
                csv,
                "{n},{clusters},{},\"{}\",baseline,{mean},{min},{kernels},{},,{},,{db},{},",
                a.size,
                gpu.device,
                mean / kernels,
                pixels / mean,
                j["lost_segments"]
            )
            .unwrap();
        }
    }
}
