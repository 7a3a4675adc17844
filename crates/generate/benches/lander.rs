//! Times `lander()` at 10⁵, 10⁶ and 10⁷ elements and prints a table.
//! `cargo bench -p shellmarch-generate` (or pass sizes: `-- 100000 1000000`).

use shellmarch_generate::{lander, lander_stats, LanderParams, Partition};
use shellmarch_mesh::ElemType;
use std::time::Instant;

fn main() {
    let mut sizes: Vec<usize> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    if sizes.is_empty() {
        sizes = vec![100_000, 1_000_000, 10_000_000];
    }
    let parts: Vec<Partition> = match std::env::var("PARTITION") {
        Ok(s) => s
            .split(',')
            .map(|x| x.parse().expect("partition name"))
            .collect(),
        Err(_) => vec![Partition::Graph],
    };
    println!("threads: {}", rayon::current_num_threads());
    println!(
        "{:>11} {:>11} {:>11} {:>6} {:>6} {:>6} {:>6} {:>9} {:>9}",
        "requested", "elements", "vertices", "tet%", "pyr%", "wdg%", "hex%", "partition", "seconds"
    );
    for &n in &sizes {
        for &part in &parts {
            let p = LanderParams {
                elements: n,
                clusters: 8,
                partition: part,
                seed: 1,
            };
            let t0 = Instant::now();
            let mesh = lander(&p).expect("lander");
            let dt = t0.elapsed().as_secs_f64();
            let e = mesh.elements();
            let pct = |t: ElemType| 100.0 * mesh.count(t) as f64 / e as f64;
            println!(
                "{:>11} {:>11} {:>11} {:>6.2} {:>6.2} {:>6.2} {:>6.2} {:>9} {:>9.2}",
                n,
                e,
                mesh.points(),
                pct(ElemType::Tet),
                pct(ElemType::Pyramid),
                pct(ElemType::Wedge),
                pct(ElemType::Hex),
                part.name(),
                dt
            );
            if std::env::var("VALIDATE").is_ok() {
                let r = mesh.validate();
                println!(
                    "{:>11} validate: inverted {} degenerate {}",
                    "",
                    r.inverted_total(),
                    r.degenerate_total()
                );
            }
            if std::env::var("REPARTITION").is_ok() {
                let t0 = Instant::now();
                let m2 = shellmarch_generate::partition(&mesh, 16, Partition::Graph, 1)
                    .expect("partition");
                println!(
                    "{:>11} partition(graph, 16) of the mesh: {:.2} s",
                    "",
                    t0.elapsed().as_secs_f64()
                );
                drop(m2);
            }
            drop(mesh);
            let s = lander_stats(&p);
            println!(
                "{:>11} n={} layers bl/hex/tet={}/{}/{} h0={:.2e} growth={:.3} BL aspect {:.1}..{:.1}",
                "", s.n, s.layers_bl, s.layers_hex, s.layers_tet, s.first_layer_height, s.bl_growth,
                s.min_aspect_ratio_bl, s.max_aspect_ratio_bl
            );
        }
    }
}
