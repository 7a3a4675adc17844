//! Speed against error on the demo lander, CPU path, one process.
//!
//! Reference: `volume` mode at dt = default/16 (converged: dt/32 against it is printed;
//! see docs/performance.md). Each variant is rendered in the same run, after one warm-up frame,
//! and reported with its frame time and PSNR of RGB (premultiplied, linear, clamped to [0, 1])
//! against the reference. Writes `target/speed_error.csv` and `target/speed_error.png`.
//!
//! `cargo bench -p shellmarch-render --bench speed_error [-- ELEMENTS SIZE]` (or `cargo xtask bench speed-error`).

use shellmarch_composite::LocalComm;
use shellmarch_generate::{lander, LanderParams, Partition};
use shellmarch_render::scene::Scene;
use shellmarch_render::{render_clusters, RenderOptions};
use std::path::Path;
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

fn main() {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with('-'))
        .collect();
    let elements: usize = args.first().and_then(|s| s.parse().ok()).unwrap_or(200_000);
    let size: u32 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(256);
    let t = Instant::now();
    let mesh = lander(&LanderParams {
        elements,
        clusters: 8,
        partition: Partition::Graph,
        seed: 1,
    })
    .unwrap();
    eprintln!(
        "lander: {} elements, {} clusters ({:.2}s)",
        mesh.elements(),
        mesh.clusters.len(),
        t.elapsed().as_secs_f64()
    );
    let dir = std::env::temp_dir().join(format!("shellmarch-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let base = format!(
        "[mesh]\npath = \"bench\"\nfield = \"pressure\"\n[camera]\neye = [16.0, -16.0, 9.0]\ntarget = [1.5, 0.0, 0.0]\nfovy_deg = 40.0\nwidth = {size}\nheight = {size}\n[transfer_function]\npoints = [[0.0, 0.1, 0.2, 0.9, 0.0], [0.3, 0.1, 0.3, 0.9, 0.02], [0.6, 0.9, 0.9, 0.9, 0.1], [1.0, 0.8, 0.05, 0.02, 0.6]]\nunit_distance = 0.5\n"
    );
    // Default dt, as the renderer derives it.
    let dt0 = shellmarch_render::step::default_dt_of(
        &mesh.clusters,
        &Scene::parse(&format!("{base}[render]\n"), Path::new("bench.toml")).unwrap(),
    );
    let run = |render: &str| -> (f64, Vec<f32>) {
        // Variants that name no backend run on the CPU (the reference always does).
        let render = if render.contains("backend") {
            render.to_string()
        } else {
            format!("{render}\nbackend = \"cpu\"")
        };
        let sc = Scene::parse(
            &format!("{base}[render]\n{render}\n"),
            Path::new("bench.toml"),
        )
        .unwrap();
        let exr = dir.join("b.exr");
        let opts = RenderOptions {
            exr: Some(exr.clone()),
            frames: 1,
            device: shellmarch_testkit::device_options(),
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
        let ch = shellmarch_render::output::read_exr_channels(&exr)
            .unwrap()
            .channels;
        let rgb: Vec<f32> = ch["R"]
            .iter()
            .chain(&ch["G"])
            .chain(&ch["B"])
            .copied()
            .collect();
        // The second frame is the timed one (the first is warm-up).
        (rep.frame_times_s[1], rgb)
    };
    let (t_ref, reference) = run(&format!("mode = \"volume\"\nstep = {}", dt0 / 16.0));
    let (_, ref64) = run(&format!("mode = \"volume\"\nstep = {}", dt0 / 32.0));
    eprintln!(
        "reference dt0/16: {t_ref:.2}s; dt0/32 vs dt0/16: PSNR {:.1} dB",
        psnr(&ref64, &reference)
    );
    let mut rows: Vec<(String, f64, f64)> = Vec::new();
    for f in [4.0, 2.0, 1.0, 0.5, 0.25, 0.125] {
        let (t, img) = run(&format!("mode = \"volume\"\nstep = {}", dt0 * f));
        rows.push((format!("volume dt={f}x default"), t, psnr(&img, &reference)));
    }
    let (t, img) = run("mode = \"exact\"");
    rows.push(("exact".into(), t, psnr(&img, &reference)));
    for (m, o) in [
        (1, "merge"),
        (2, "merge"),
        (4, "merge"),
        (8, "merge"),
        (2, "drop"),
        (8, "drop"),
    ] {
        let (t, img) = run(&format!(
            "mode = \"volume\"\nfragments = {{ max = {m}, overflow = \"{o}\" }}"
        ));
        rows.push((
            format!("volume default dt, F_max={m} {o}"),
            t,
            psnr(&img, &reference),
        ));
    }
    // GPU variants, side by side in the same run, when SHELLMARCH_BENCH_GPU=1 (hardware or
    // lavapipe — the log's device line says which).
    if std::env::var("SHELLMARCH_BENCH_GPU").as_deref() == Ok("1") {
        for f in [4.0, 2.0, 1.0, 0.5, 0.25, 0.125] {
            let (t, img) = run(&format!(
                "mode = \"volume\"\nstep = {}\nbackend = \"vulkan\"",
                dt0 * f
            ));
            rows.push((
                format!("vulkan volume dt={f}x default"),
                t,
                psnr(&img, &reference),
            ));
        }
        let (t, img) = run("mode = \"exact\"\nbackend = \"vulkan\"");
        rows.push(("vulkan exact".into(), t, psnr(&img, &reference)));
    }
    let mut csv = String::from("variant,frame_s,psnr_db\n");
    println!("{:<40} {:>10} {:>10}", "variant", "frame s", "PSNR dB");
    for (n, t, p) in &rows {
        println!("{n:<40} {t:>10.3} {p:>10.2}");
        csv.push_str(&format!("{n},{t:.4},{p:.3}\n"));
    }
    let target = std::env::var_os("SHELLMARCH_BENCH_OUT")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../target"));
    std::fs::create_dir_all(&target).unwrap();
    std::fs::write(target.join("speed_error.csv"), csv).unwrap();
    plot(&rows, &target.join("speed_error.png"));
    eprintln!(
        "wrote {}/speed_error.csv and speed_error.png",
        target.display()
    );
}

/// Scatter plot, time (log x) against PSNR (y), dots coloured by family; no plotting crate.
fn plot(rows: &[(String, f64, f64)], path: &Path) {
    let (w, h) = (480u32, 320u32);
    let mut img = image::RgbImage::from_pixel(w, h, image::Rgb([255, 255, 255]));
    let finite: Vec<_> = rows.iter().filter(|r| r.2.is_finite()).collect();
    let (tmin, tmax) = finite.iter().fold((f64::INFINITY, 0.0f64), |(a, b), r| {
        (a.min(r.1), b.max(r.1))
    });
    let (pmin, pmax) = finite.iter().fold((f64::INFINITY, 0.0f64), |(a, b), r| {
        (a.min(r.2), b.max(r.2))
    });
    for x in 40..w - 10 {
        img.put_pixel(x, h - 30, image::Rgb([0, 0, 0]));
    }
    for y in 10..h - 30 {
        img.put_pixel(40, y, image::Rgb([0, 0, 0]));
    }
    for r in finite {
        let fx =
            ((r.1.ln() - tmin.ln()) / (tmax.ln() - tmin.ln()).max(1e-9)) * (w - 70) as f64 + 50.0;
        let fy = (h - 40) as f64 - ((r.2 - pmin) / (pmax - pmin).max(1e-9)) * (h - 60) as f64;
        let c = if r.0.contains("exact") {
            [200, 30, 30]
        } else if r.0.contains("F_max") {
            [30, 140, 30]
        } else {
            [30, 60, 200]
        };
        for dx in -3i32..=3 {
            for dy in -3i32..=3 {
                let (x, y) = (fx as i32 + dx, fy as i32 + dy);
                if x >= 0 && y >= 0 && (x as u32) < w && (y as u32) < h && dx * dx + dy * dy <= 9 {
                    img.put_pixel(x as u32, y as u32, image::Rgb(c));
                }
            }
        }
    }
    img.save(path).unwrap();
}
