//! In-situ rendering from a Rust solver: the mesh stays in the solver's memory, the field is
//! updated every step, and every N steps the frame is rendered through the same pipeline as
//! `shellmarch render` (here one process; under MPI pass an `MpiComm`).
//!
//! `cargo run --release -p shellmarch-render --example insitu`

use shellmarch_composite::LocalComm;
use shellmarch_generate::{lander, LanderParams, Partition};
use shellmarch_mesh::{Association, Field};
use shellmarch_render::scene::Scene;
use shellmarch_render::{render_clusters, RenderOptions};
use std::path::Path;
use std::time::Instant;

fn main() {
    // The "solver state": a small lander and a time-dependent field on its vertices.
    let mesh = lander(&LanderParams {
        elements: 30_000,
        clusters: 4,
        partition: Partition::Graph,
        seed: 1,
    })
    .unwrap();
    let scene = Scene::parse(
        "[mesh]\npath = \"in-situ\"\nfield = \"wave\"\n[camera]\neye = [16.0, -16.0, 9.0]\ntarget = [1.5, 0.0, 0.0]\nwidth = 160\nheight = 120\n[transfer_function]\nrange = [-1.0, 1.0]\npreset = \"Cool to Warm\"\nunit_distance = 2.0\n",
        Path::new("insitu.toml"),
    )
    .unwrap();
    for step in 0..30 {
        let time = step as f64 * 0.1;
        if step % 10 != 0 {
            continue; // the solver would advance here; render every 10 steps
        }
        let clusters = mesh
            .clusters
            .iter()
            .map(|c| {
                let mut c = c.clone();
                let v = c
                    .positions
                    .iter()
                    .map(|p| (p[0] - 2.0 * time).sin() * (0.5 * p[1]).cos())
                    .collect();
                c.fields = vec![Field::scalar("wave", Association::Point, v)];
                c
            })
            .collect();
        let out = std::env::temp_dir().join(format!("insitu_{step:03}.png"));
        let t = Instant::now();
        let opts = RenderOptions {
            png: Some(out.clone()),
            // The program, not the library, reads the device variables (SHELLMARCH_DEVICE, ...).
            device: shellmarch_vk::ContextOptions::from_env().unwrap(),
            ..Default::default()
        };
        render_clusters(clusters, &scene, &LocalComm, &opts, None, Instant::now()).unwrap();
        println!(
            "step {step}: rendered {} in {:.2}s",
            out.display(),
            t.elapsed().as_secs_f64()
        );
    }
}
