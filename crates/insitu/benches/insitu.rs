//! In-situ session costs on the generated lander (one process): the first `set_mesh`, a plain
//! frame against `set_field` + frame (same session, backend and view), `set_positions`, and the
//! host bytes the session holds beyond the solver's own arrays.
//!
//! The solver's arrays are the lander's positions, per-type connectivity (flat u32) and the
//! field `shock`; the view is the gpu-frame benchmark's camera at SIZE², `Cool to Warm` over
//! the field's range. Each timing is the mean and the minimum over `--frames` frames after one
//! warm-up frame. Rows go to stdout and are appended to the CSV.
//!
//! `cargo xtask bench insitu -- --elements 1000000,10000000 --backend cpu`; on a GPU machine
//! without Rust, the stripped bench binary takes the same flags (`docs/performance.md`).

use clap::Parser;
use shellmarch_generate::{lander, LanderParams, Partition};
use shellmarch_insitu::{
    Association, Backend, Config, Connectivity, LocalComm, Part, Positions, Session, View,
};
use std::io::Write as _;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Parser, Debug)]
#[command(
    about = "In-situ session costs: set_mesh, set_field + frame vs frame, set_positions, bytes"
)]
struct Args {
    /// Lander sizes (elements), comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1000000")]
    elements: Vec<usize>,
    /// Clusters (default 16).
    #[arg(long, default_value_t = 16)]
    clusters: usize,
    /// Image width and height.
    #[arg(long, default_value_t = 1024)]
    size: u32,
    /// Timed frames of each kind (after one warm-up).
    #[arg(long, default_value_t = 3)]
    frames: usize,
    /// cpu, vulkan or auto.
    #[arg(long, default_value = "cpu")]
    backend: String,
    /// Threads (0: one per core).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// CSV file rows are appended to.
    #[arg(long, default_value = "target/insitu.csv")]
    csv: PathBuf,
    /// Passed by `cargo bench` to every bench binary; ignored.
    #[arg(long, hide = true)]
    bench: bool,
}

fn rss_bytes() -> u64 {
    std::fs::read_to_string("/proc/self/statm")
        .ok()
        .and_then(|s| s.split_whitespace().nth(1)?.parse::<u64>().ok())
        .map_or(0, |p| p * 4096)
}

fn stats(v: &[f64]) -> (f64, f64) {
    let mean = v.iter().sum::<f64>() / v.len().max(1) as f64;
    (mean, v.iter().copied().fold(f64::INFINITY, f64::min))
}

fn main() {
    let a = Args::parse();
    let backend = match a.backend.as_str() {
        "vulkan" => Backend::Vulkan,
        "auto" => Backend::Auto,
        _ => Backend::Cpu,
    };
    for &n in &a.elements {
        let mesh = lander(&LanderParams {
            elements: n,
            clusters: a.clusters,
            partition: Partition::Graph,
            seed: 1,
        })
        .expect("lander");
        // The solver's own arrays.
        struct Own {
            id: u32,
            xyz: Vec<f64>,
            conn: [Vec<u32>; 4],
            gids: Vec<u64>,
            field: Vec<f64>,
            assoc: Association,
        }
        let own: Vec<Own> = mesh
            .clusters
            .iter()
            .map(|c| {
                let f = c.field("shock").expect("lander has `shock`");
                Own {
                    id: c.id,
                    xyz: c.positions.as_flattened().to_vec(),
                    conn: [
                        c.elements.tets.as_flattened().to_vec(),
                        c.elements.pyramids.as_flattened().to_vec(),
                        c.elements.wedges.as_flattened().to_vec(),
                        c.elements.hexes.as_flattened().to_vec(),
                    ],
                    gids: c.global_ids.clone(),
                    field: f.values.clone(),
                    assoc: f.association,
                }
            })
            .collect();
        let elements: usize = mesh.clusters.iter().map(|c| c.elements.total()).sum();
        let b = mesh.bounds().expect("bounds");
        drop(mesh);
        let parts: Vec<Part> = own
            .iter()
            .map(|o| Part {
                global_ids: Some(&o.gids),
                ..Part::new(
                    o.id,
                    Positions::F64(&o.xyz),
                    Connectivity::ByType {
                        tets: &o.conn[0],
                        pyramids: &o.conn[1],
                        wedges: &o.conn[2],
                        hexes: &o.conn[3],
                    },
                )
            })
            .collect();
        let cfg = Config {
            backend,
            threads: (a.threads > 0).then_some(a.threads),
            ..Config::default()
        };
        let rss0 = rss_bytes();
        let mut s = Session::new(&LocalComm, cfg).expect("session");
        let t = Instant::now();
        s.set_mesh(&parts).expect("set_mesh");
        let set_mesh_s = t.elapsed().as_secs_f64();
        let fields: Vec<&[f64]> = own.iter().map(|o| &o.field[..]).collect();
        let assoc = own[0].assoc;
        s.set_field("shock", assoc, &fields).expect("set_field");
        let lo = own
            .iter()
            .flat_map(|o| o.field.iter())
            .copied()
            .fold(f64::INFINITY, f64::min);
        let hi = own
            .iter()
            .flat_map(|o| o.field.iter())
            .copied()
            .fold(f64::NEG_INFINITY, f64::max);
        let view = View::builder()
            .camera([-14.0, -16.0, 8.0], [1.0, 0.0, 0.0])
            .fovy_deg(40.0)
            .size(a.size, a.size)
            .preset("Cool to Warm")
            .range(lo, hi)
            .build()
            .expect("view");
        let t = Instant::now();
        let first = s.render(&view).expect("first frame");
        let first_frame_s = t.elapsed().as_secs_f64();
        let first_upload_s = s.timings().get("first_upload").copied().unwrap_or(0.0);
        drop(first);
        let rss1 = rss_bytes();
        let mut plain = Vec::new();
        let mut with_field = Vec::new();
        let mut set_field = Vec::new();
        // A second field state, so each set_field changes the values.
        let shifted: Vec<Vec<f64>> = own
            .iter()
            .map(|o| o.field.iter().map(|x| x * 0.999).collect())
            .collect();
        for k in 0..a.frames {
            let t = Instant::now();
            s.render(&view).expect("frame");
            plain.push(t.elapsed().as_secs_f64());
            let vals: Vec<&[f64]> = if k % 2 == 0 {
                shifted.iter().map(|v| &v[..]).collect()
            } else {
                fields.clone()
            };
            let t = Instant::now();
            s.set_field("shock", assoc, &vals).expect("set_field");
            set_field.push(t.elapsed().as_secs_f64());
            s.render(&view).expect("frame");
            with_field.push(t.elapsed().as_secs_f64());
        }
        // Moving mesh: every vertex shifted by a small fraction of the extent.
        let dx = 1e-4 * (b[3] - b[0]);
        let moved: Vec<Vec<f64>> = own
            .iter()
            .map(|o| o.xyz.iter().map(|x| x + dx).collect())
            .collect();
        let mparts: Vec<Part> = parts
            .iter()
            .zip(&moved)
            .map(|(p, m)| Part {
                positions: Positions::F64(m),
                ..*p
            })
            .collect();
        let t = Instant::now();
        s.set_positions(&mparts).expect("set_positions");
        let set_positions_s = t.elapsed().as_secs_f64();
        let t = Instant::now();
        s.render(&view).expect("frame after set_positions");
        let frame_after_positions_s = t.elapsed().as_secs_f64();
        let k = s.counters();
        assert_eq!(k.topology_builds as usize, own.len(), "topology rebuilt");
        assert_eq!(
            k.bvh_builds as usize,
            own.len(),
            "BVH rebuilt, not refitted"
        );
        assert_eq!(k.bvh_refits as usize, own.len(), "BVH not refitted");
        let bytes = s.bytes();
        let held: u64 = bytes.values().sum();
        let (pm, pmin) = stats(&plain);
        let (fm, fmin) = stats(&with_field);
        let (sm, _) = stats(&set_field);
        println!(
            "insitu: {elements} elements, {} clusters, {}², backend {}: set_mesh {set_mesh_s:.3} s (topology {:.3}, bvh {:.3}), first frame {first_frame_s:.3} s (first upload {first_upload_s:.3} s); frame {pm:.4} s (min {pmin:.4}); set_field + frame {fm:.4} s (min {fmin:.4}; set_field alone {sm:.4}); ratio {:.3} (min/min {:.3}); set_positions {set_positions_s:.3} s (bvh refit {:.3}), next frame {frame_after_positions_s:.3} s; held {:.1} B/element ({}), RSS growth {:.1} B/element",
            own.len(),
            a.size,
            s.backend().unwrap_or("?"),
            s.timings().get("set_mesh.topology").copied().unwrap_or(0.0),
            s.timings().get("set_mesh.bvh_build").copied().unwrap_or(0.0),
            fm / pm,
            fmin / pmin,
            s.timings().get("set_positions.bvh_refit").copied().unwrap_or(0.0),
            held as f64 / elements as f64,
            bytes
                .iter()
                .map(|(k, v)| format!("{k} {:.1}", *v as f64 / elements as f64))
                .collect::<Vec<_>>()
                .join(", "),
            rss1.saturating_sub(rss0) as f64 / elements as f64,
        );
        if let Some(d) = a.csv.parent() {
            let _ = std::fs::create_dir_all(d);
        }
        if let Ok(mut f) = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&a.csv)
        {
            let _ = writeln!(
                f,
                "{elements},{},{},{set_mesh_s:.4},{first_upload_s:.4},{pm:.5},{fm:.5},{:.4},{set_positions_s:.4},{:.2}",
                a.size,
                s.backend().unwrap_or("?"),
                fm / pm,
                held as f64 / elements as f64
            );
        }
    }
}
