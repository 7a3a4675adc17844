//! `cargo xtask scaling`: strong and weak scaling of `mpirun -np N shellmarch render`.
//!
//! Generates a lander (graph and interleaved partitions, K clusters, K a multiple of every rank
//! count), renders it under `mpirun -np N` for each N with `fragments = "all"`, excludes the
//! warm-up frame, and writes per-stage times per rank, bytes exchanged, and whether each image is
//! bitwise identical to the N = 1 image (PSNR otherwise). Runs wherever the `shellmarch` binary
//! and `mpirun` are: pass `--bin` to use a prebuilt binary (e.g. on a GPU host without Rust).

use anyhow::{bail, Context, Result};
use std::path::PathBuf;
use std::process::Command;

/// Options of `cargo xtask scaling`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The `shellmarch` binary to run (prebuilt, e.g. on a GPU host without Rust).
    #[arg(long, default_value = "target/release/shellmarch")]
    pub bin: PathBuf,
    /// Elements of the generated lander.
    #[arg(long, default_value_t = 1_000_000)]
    pub elements: usize,
    /// Rank counts, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2,4")]
    pub ranks: Vec<usize>,
    /// Image width and height in pixels.
    #[arg(long, default_value_t = 1024)]
    pub size: u32,
    /// `render.backend` of the scenes (auto, cpu, vulkan).
    #[arg(long, default_value = "auto")]
    pub backend: String,
    /// Where the meshes, images and the table go.
    #[arg(long, default_value = "target/scaling")]
    pub out: PathBuf,
    /// Weak scaling: elements grow with the rank count.
    #[arg(long)]
    pub weak: bool,
    /// Frames per run (the first, warm-up frame is excluded).
    #[arg(long, default_value_t = 2)]
    pub frames: usize,
}

fn sh(cmd: &mut Command) -> Result<String> {
    let o = cmd.output().with_context(|| format!("running {cmd:?}"))?;
    if !o.status.success() {
        bail!(
            "{cmd:?} failed:\n{}\n{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
    }
    Ok(String::from_utf8_lossy(&o.stderr).into_owned())
}

fn lcm(a: usize, b: usize) -> usize {
    let g = (1..=a.min(b))
        .rev()
        .find(|d| a.is_multiple_of(*d) && b.is_multiple_of(*d))
        .unwrap_or(1);
    a / g * b
}

fn psnr(a: &[f32], b: &[f32]) -> f64 {
    let se: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| ((x.clamp(0.0, 1.0) - y.clamp(0.0, 1.0)) as f64).powi(2))
        .sum();
    if se == 0.0 {
        f64::INFINITY
    } else {
        10.0 * (a.len() as f64 / se).log10()
    }
}

pub fn run(a: &Args) -> Result<()> {
    std::fs::create_dir_all(&a.out)?;
    let kmul = a.ranks.iter().fold(1, |k, &n| lcm(k, n));
    let k = kmul * (16 / kmul).max(1);
    let mut rows = vec!["partition,ranks,elements,clusters,frame_s_mean,max_rank_trace_march_s,composite_s,bytes_sent_total,identical_to_n1,psnr_vs_n1_db,devices".to_string()];
    for part in ["graph", "interleaved"] {
        let mut reference: Option<Vec<f32>> = None;
        for &n in &a.ranks {
            let elements = if a.weak { a.elements * n } else { a.elements };
            let mesh = a.out.join(format!("lander_{part}_{elements}.pvtu"));
            if !mesh.exists() {
                sh(Command::new(&a.bin)
                    .args([
                        "generate",
                        "lander",
                        "--elements",
                        &elements.to_string(),
                        "--clusters",
                        &k.to_string(),
                        "--partition",
                        part,
                        "-o",
                    ])
                    .arg(&mesh))?;
            }
            let scene = a.out.join(format!("scene_{part}_{elements}.toml"));
            std::fs::write(
                &scene,
                format!(
                    "[mesh]\npath = \"{}\"\nfield = \"shock\"\n[camera]\neye = [-14.0, -16.0, 8.0]\ntarget = [1.0, 0.0, 0.0]\nfovy_deg = 40.0\nwidth = {s}\nheight = {s}\n[transfer_function]\npoints = [[0.0, 0.2, 0.4, 1.0, 0.0], [0.3, 0.2, 0.4, 1.0, 0.0], [0.5, 1.0, 0.7, 0.2, 0.5], [0.7, 0.9, 0.2, 0.1, 0.02], [1.0, 0.9, 0.1, 0.1, 0.02]]\nunit_distance = 0.5\n[render]\nfragments = \"all\"\nbackend = \"{}\"\n",
                    mesh.file_name().unwrap().to_string_lossy(),
                    a.backend,
                    s = a.size
                ),
            )?;
            let exr = a.out.join(format!("img_{part}_{n}.exr"));
            let rep = a.out.join(format!("report_{part}_{n}.json"));
            let threads = (std::thread::available_parallelism()
                .map(|x| x.get())
                .unwrap_or(2)
                / n)
                .max(1);
            sh(Command::new("mpirun")
                .args([
                    "--oversubscribe",
                    "--bind-to",
                    "none",
                    "-np",
                    &n.to_string(),
                ])
                .arg(&a.bin)
                .args(["render"])
                .arg(&scene)
                .arg("-o")
                .arg(&exr)
                .arg("--report")
                .arg(&rep)
                .args(["--frames", &a.frames.to_string()])
                .env("OMPI_ALLOW_RUN_AS_ROOT", "1")
                .env("OMPI_ALLOW_RUN_AS_ROOT_CONFIRM", "1")
                .env("OMPI_MCA_mpi_yield_when_idle", "1")
                .env("RAYON_NUM_THREADS", threads.to_string()))?;
            let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&rep)?)?;
            let ft: Vec<f64> = r["frame_times_s"]
                .as_array()
                .unwrap()
                .iter()
                .skip(1)
                .filter_map(|x| x.as_f64())
                .collect();
            let mean = ft.iter().sum::<f64>() / ft.len().max(1) as f64;
            let per = r["per_rank"].as_array().cloned().unwrap_or_default();
            let st = |p: &serde_json::Value, k: &str| p["stages_s"][k].as_f64().unwrap_or(0.0);
            let tm = per
                .iter()
                .map(|p| st(p, "traversal_and_marching") + st(p, "traversal") + st(p, "marching"))
                .fold(0.0, f64::max);
            let cs = per.iter().map(|p| st(p, "compositing")).fold(0.0, f64::max);
            let bytes: u64 = per
                .iter()
                .map(|p| p["composite"]["bytes_sent"].as_u64().unwrap_or(0))
                .sum();
            let devices: Vec<String> = per
                .iter()
                .map(|p| p["device"].as_str().unwrap_or("").to_string())
                .collect();
            let ch = shellmarch_render::output::read_exr_channels(&exr)?.channels;
            let img: Vec<f32> = ["R", "G", "B", "A"]
                .iter()
                .flat_map(|c| ch[*c].clone())
                .collect();
            let (same, p) = match &reference {
                None => {
                    reference = Some(img);
                    (true, f64::INFINITY)
                }
                Some(r0) => (
                    !a.weak && r0.iter().zip(&img).all(|(x, y)| x.to_bits() == y.to_bits()),
                    if a.weak { f64::NAN } else { psnr(r0, &img) },
                ),
            };
            let line = format!(
                "{part},{n},{elements},{k},{mean:.4},{tm:.4},{cs:.4},{bytes},{same},{p:.2},{}",
                devices.join(";")
            );
            println!("{line}");
            rows.push(line);
        }
    }
    let csv = a.out.join(if a.weak { "weak.csv" } else { "strong.csv" });
    std::fs::write(&csv, rows.join("\n") + "\n")?;
    eprintln!("wrote {}", csv.display());
    Ok(())
}
