//! The default step on a boundary-layer mesh: `volume` images at multiples of the default dt,
//! and `exact`, against a converged reference (`volume` at a fine dt), CPU path.
//!
//! `cargo bench -p shellmarch-render --bench bl_step [-- MESH SIZE [CLUSTERS_BY]] [ref=DT]
//! [dt=DT …]`: MESH defaults to tests/data/boundary_layer/bl_medium.vtu split by `part` (8
//! clusters), seen by the boundary-layer camera; a scene file (`.toml`) instead gives its own mesh,
//! field, camera and transfer function. SIZE defaults to 128 (not for scene files). `ref=DT`: the
//! reference's step (default: the default dt / 16), checked against its half unless `half=no`;
//! `dt=DT`: extra rows at these steps. Prints
//! one line per variant: dt, frame time (second frame), element steps, PSNR of RGB (premultiplied,
//! linear, clamped to [0, 1]). `… -- compare A.exr B.exr …`: PSNR of B (and more) against A.

use shellmarch_composite::LocalComm;
use shellmarch_ingest::{read, ReadOptions};
use shellmarch_render::scene::{BackendKey, ModeKey, Scene};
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
        .channels;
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
    // `ref=DT`: the reference's step (default: the default dt / 16), so that two builds with
    // different default steps are measured against the same reference.
    let ref_dt: Option<f64> = args
        .iter()
        .find_map(|a| a.strip_prefix("ref=").and_then(|v| v.parse().ok()));
    // `half=no`: skip the reference's own convergence check (its half step: slow on big meshes).
    let skip_half = args.iter().any(|a| a == "half=no");
    // `dt=X` (repeatable): rows at these steps too (e.g. another build's default).
    let extra: Vec<f64> = args
        .iter()
        .filter_map(|a| a.strip_prefix("dt=").and_then(|v| v.parse().ok()))
        .collect();
    let args: Vec<String> = args.into_iter().filter(|a| !a.contains('=')).collect();
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/data/boundary_layer");
    let size: u32 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(128);
    // A scene file (its mesh, field, camera and transfer function), or a mesh file seen by the
    // boundary-layer camera.
    let (path, by, scene) = match args.first() {
        Some(p) if p.ends_with(".toml") => {
            let sc = Scene::load(Path::new(p)).unwrap();
            (sc.mesh.path.clone(), sc.mesh.clusters_by.clone(), sc)
        }
        first => {
            let (path, by) = match first {
                Some(p) => (PathBuf::from(p), args.get(2).cloned()),
                None => (root.join("bl_medium.vtu"), Some("part".to_string())),
            };
            let base = format!(
                "[mesh]\npath = \"bench\"\nfield = \"radius\"\n[camera]\neye = [-2.0, -3.0, 1.5]\ntarget = [1.3, 0.0, 0.0]\nfovy_deg = 50.0\nwidth = {size}\nheight = {size}\n[transfer_function]\nrange = [1.0, 4.0]\nunit_distance = 8.0\n"
            );
            let sc = Scene::parse(&base, Path::new("bench.toml")).unwrap();
            (path, by, sc)
        }
    };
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
    let run = |mode: ModeKey, step: Option<f64>| -> (f64, u64, Option<f64>, Vec<f32>) {
        let mut sc = scene.clone();
        sc.render.backend = BackendKey::Cpu;
        sc.render.mode = mode;
        sc.render.step = step;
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
        let rgb = exr_rgb(&exr);
        let steps = rep.per_rank.iter().map(|r| r.frame.element_steps).sum();
        (rep.frame_times_s[1], steps, rep.step, rgb)
    };
    let vol = ModeKey::Volume;
    let (_, _, dt0, _) = run(vol, None);
    let dt0 = dt0.unwrap();
    let r = ref_dt.unwrap_or(dt0 / 16.0);
    let (t_ref, _, _, reference) = run(vol, Some(r));
    if skip_half {
        println!("default dt {dt0:.4e}; reference dt {r:.4e} ({t_ref:.2}s)");
    } else {
        let (_, _, _, ref2) = run(vol, Some(r / 2.0));
        println!(
            "default dt {dt0:.4e}; reference dt {r:.4e} ({t_ref:.2}s); its half vs it: {:.1} dB",
            psnr(&ref2, &reference)
        );
    }
    println!("variant,dt,frame_s,element_steps,psnr_db");
    for f in [1.0, 2.0, 4.0, 8.0, 16.0, 32.0] {
        let (t, steps, _, img) = run(vol, Some(dt0 * f));
        println!(
            "volume {f}x default,{:.4e},{t:.3},{steps},{:.1}",
            dt0 * f,
            psnr(&img, &reference)
        );
    }
    for &d in &extra {
        let (t, steps, _, img) = run(vol, Some(d));
        println!(
            "volume at dt={d},{d:.4e},{t:.3},{steps},{:.1}",
            psnr(&img, &reference)
        );
    }
    let (t, steps, _, img) = run(ModeKey::Exact, None);
    println!("exact,-,{t:.3},{steps},{:.1}", psnr(&img, &reference));
}
