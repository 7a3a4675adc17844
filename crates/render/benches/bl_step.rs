//! The default step on a boundary-layer mesh: `volume` images at multiples of the default dt,
//! and `exact`, against a converged reference (`volume` at dt = default/16), CPU path.
//!
//! `cargo bench -p shellmarch-render --bench bl_step [-- MESH SIZE [CLUSTERS_BY]]`: MESH defaults
//! to tests/data/boundary_layer/bl_medium.vtu split by `part` (8 clusters); SIZE to 128. Prints
//! one line per variant: dt, frame time (second frame), element steps, PSNR of RGB (premultiplied,
//! linear, clamped to [0, 1]). `… -- compare A.exr B.exr …`: PSNR of B (and more) against A.

use shellmarch_composite::LocalComm;
use shellmarch_ingest::{read, ReadOptions};
use shellmarch_render::scene::Scene;
use shellmarch_render::{render_clusters, RenderOptions};
use std::path::{Path, PathBuf};
use std::time::Instant;

fn psnr(a: &[f32], b: &[f32]) -> f64 {
    let mse: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| ((x.clamp(0.0, 1.0) - y.clamp(0.0, 1.0)) as f64).powi(2))
        .sum::<f64>()
        / a.len() as f64;
    if mse == 0.0 {
        f64::INFINITY
    } else {
        10.0 * (1.0 / mse).log10()
    }
}

/// RGB (R, then G, then B planes) of an EXR written by `shellmarch render -o`.
fn exr_rgb(path: &Path) -> Vec<f32> {
    let ch = shellmarch_render::output::read_exr_channels(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .2;
    ch["R"]
        .iter()
        .chain(&ch["G"])
        .chain(&ch["B"])
        .copied()
        .collect()
}

fn main() {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with('-'))
        .collect();
    // `compare A.exr B.exr [C.exr …]`: PSNR of each later image against the first (images of
    // two builds of the renderer, or against a converged reference).
    if args.first().map(String::as_str) == Some("compare") && args.len() >= 3 {
        let a = exr_rgb(Path::new(&args[1]));
        for b in &args[2..] {
            let img = exr_rgb(Path::new(b));
            assert_eq!(img.len(), a.len(), "{b}: not the size of {}", args[1]);
            let dmax = a
                .iter()
                .zip(&img)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0f32, f32::max);
            println!(
                "{b} vs {}: {:.1} dB, max |d| {dmax:.3e}",
                args[1],
                psnr(&img, &a)
            );
        }
        return;
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/data/boundary_layer");
    let (path, by) = match args.first() {
        Some(p) => (PathBuf::from(p), args.get(2).cloned()),
        None => (root.join("bl_medium.vtu"), Some("part".to_string())),
    };
    let size: u32 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(128);
    let t = Instant::now();
    let opts = ReadOptions {
        clusters_by: by,
        ..Default::default()
    };
    let mesh = read(&path, &opts).unwrap().mesh;
    eprintln!(
        "{}: {} elements, {} clusters ({:.2}s)",
        path.display(),
        mesh.elements(),
        mesh.clusters.len(),
        t.elapsed().as_secs_f64()
    );
    let dir = std::env::temp_dir().join(format!("shellmarch-blstep-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let base = format!(
        "[mesh]\npath = \"bench\"\nfield = \"radius\"\n[camera]\neye = [-2.0, -3.0, 1.5]\ntarget = [1.3, 0.0, 0.0]\nfovy_deg = 50.0\nwidth = {size}\nheight = {size}\n[transfer_function]\nrange = [1.0, 4.0]\nunit_distance = 8.0\n"
    );
    let run = |render: &str| -> (f64, u64, Option<f64>, Vec<f32>) {
        let sc = Scene::parse(
            &format!("{base}[render]\nbackend = \"cpu\"\n{render}\n"),
            Path::new("bench.toml"),
        )
        .unwrap();
        let exr = dir.join("b.exr");
        let opts = RenderOptions {
            exr: Some(exr.clone()),
            frames: 1,
            ..Default::default()
        };
        let rep = render_clusters(
            mesh.clusters.clone(),
            &sc,
            &LocalComm,
            &opts,
            None,
            Instant::now(),
        )
        .unwrap()
        .unwrap();
        let rgb = exr_rgb(&exr);
        let steps = rep.per_rank.iter().map(|r| r.frame.element_steps).sum();
        (rep.frame_times_s[1], steps, rep.step, rgb)
    };
    let (_, _, dt0, _) = run("mode = \"volume\"");
    let dt0 = dt0.unwrap();
    let (t_ref, _, _, reference) = run(&format!("mode = \"volume\"\nstep = {}", dt0 / 16.0));
    let (_, _, _, ref32) = run(&format!("mode = \"volume\"\nstep = {}", dt0 / 32.0));
    println!(
        "default dt {dt0:.4e}; reference dt/16 ({t_ref:.2}s); dt/32 vs dt/16: {:.1} dB",
        psnr(&ref32, &reference)
    );
    println!("variant,dt,frame_s,element_steps,psnr_db");
    for f in [1.0, 2.0, 4.0, 8.0, 16.0, 32.0] {
        let (t, steps, _, img) = run(&format!("mode = \"volume\"\nstep = {}", dt0 * f));
        println!(
            "volume {f}x default,{:.4e},{t:.3},{steps},{:.1}",
            dt0 * f,
            psnr(&img, &reference)
        );
    }
    let (t, steps, _, img) = run("mode = \"exact\"");
    println!("exact,-,{t:.3},{steps},{:.1}", psnr(&img, &reference));
}
