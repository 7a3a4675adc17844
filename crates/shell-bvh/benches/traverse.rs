//! CPU shell traversal time on the generated lander's clusters: every step of a fixed ray set
//! through each cluster (`traverse::steps`, the renderer's traversal), on the calling thread,
//! crossing lists and per-segment queries. Prints the best and mean wall seconds over the
//! repetitions, the steps found and a hash of all steps (equal hashes: the same traversal
//! results bit for bit, e.g. before and after a change to the BVH's storage).
//!
//! `cargo bench -p shellmarch-shell-bvh --bench traverse -- [--elements N] [--clusters K]
//! [--rays R] [--reps R]` (defaults: 2·10⁵ elements, 4 clusters, 4096 rays per cluster, 5
//! repetitions).

use shellmarch_generate::{lander, LanderParams, Partition};
use shellmarch_shell_bvh::traverse::{steps, ShellView, Step, TraversalRay, TraverseOptions};
use shellmarch_shell_bvh::ShellBvh;
use std::hash::{Hash, Hasher};
use std::time::Instant;

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let (mut elements, mut clusters, mut rays, mut reps) = (200_000usize, 4usize, 4096usize, 5);
    let mut i = 1;
    while i < a.len() {
        let v = a.get(i + 1).cloned().unwrap_or_default();
        match a[i].as_str() {
            "--elements" => elements = v.parse().expect("--elements N"),
            "--clusters" => clusters = v.parse().expect("--clusters K"),
            "--rays" => rays = v.parse().expect("--rays R"),
            "--reps" => reps = v.parse().expect("--reps R"),
            "--bench" => {
                i += 1;
                continue;
            }
            other => panic!("unknown option {other} (--elements, --clusters, --rays, --reps)"),
        }
        i += 2;
    }
    let m = lander(&LanderParams {
        elements,
        clusters,
        partition: Partition::Graph,
        seed: 1,
    })
    .expect("lander");
    struct Prep {
        c: shellmarch_mesh::Cluster,
        topo: shellmarch_topology::Topology,
        bvh: ShellBvh,
        bounds: [f64; 6],
        rays: Vec<TraversalRay>,
    }
    let mut s = 0x9e37_79b9_7f4a_7c15u64;
    let mut rnd = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    let preps: Vec<Prep> = m
        .clusters
        .into_iter()
        .map(|c| {
            let topo = shellmarch_topology::build(&c).expect("topology");
            let tris: Vec<[u32; 3]> = topo.shell.tris.iter().map(|t| t.v).collect();
            let bvh = ShellBvh::build(&c.positions, &tris);
            let b = c.bounds().expect("bounds");
            // Origins on a sphere around the cluster's box, aimed at points inside it.
            let centre = [0, 1, 2].map(|k| (b[k] + b[k + 3]) / 2.0);
            let r = (0..3).map(|k| b[k + 3] - b[k]).fold(0.0, f64::max);
            let rays = (0..rays)
                .map(|_| {
                    let t = [0, 1, 2].map(|k| b[k] + rnd() * (b[k + 3] - b[k]));
                    let u = [rnd() - 0.5, rnd() - 0.5, rnd() - 0.5];
                    let l = (u[0] * u[0] + u[1] * u[1] + u[2] * u[2]).sqrt().max(1e-9);
                    let o = [0, 1, 2].map(|k| centre[k] + 2.0 * r * u[k] / l);
                    let d = [t[0] - o[0], t[1] - o[1], t[2] - o[2]];
                    let l = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                    TraversalRay::new(o, d.map(|x| x / l))
                })
                .collect();
            Prep {
                c,
                topo,
                bvh,
                bounds: b,
                rays,
            }
        })
        .collect();
    let tris: usize = preps.iter().map(|p| p.topo.shell.tris.len()).sum();
    println!(
        "lander {elements} elements, {clusters} clusters, {tris} shell triangles, {rays} rays per cluster, one thread"
    );
    for per_segment in [false, true] {
        let opts = TraverseOptions {
            per_segment,
            ..Default::default()
        };
        let mut times = Vec::new();
        let mut summary = (0usize, 0u64);
        for _ in 0..reps {
            let t = Instant::now();
            let mut h = std::collections::hash_map::DefaultHasher::new();
            let mut n = 0usize;
            for p in &preps {
                let view = ShellView {
                    bvh: &p.bvh,
                    positions: &p.c.positions,
                    tris: &p.topo.shell.tris,
                    global_ids: &p.c.global_ids,
                    bounds: &p.bounds,
                };
                for r in &p.rays {
                    for st in steps(&view, r, opts) {
                        n += 1;
                        hash_step(&st, &mut h);
                    }
                }
            }
            times.push(t.elapsed().as_secs_f64());
            summary = (n, h.finish());
        }
        let best = times.iter().copied().fold(f64::INFINITY, f64::min);
        let mean = times.iter().sum::<f64>() / times.len().max(1) as f64;
        println!(
            "{}: best {best:.4} s, mean {mean:.4} s over {reps}; {} steps, hash {:016x}",
            if per_segment {
                "per-segment queries"
            } else {
                "crossing lists"
            },
            summary.0,
            summary.1
        );
    }
}

fn hash_step(s: &Step, h: &mut impl Hasher) {
    let e = s.exit();
    let (kind, t_in, entry) = match *s {
        Step::Segment { t_in, entry, .. } => (0u8, t_in.to_bits(), entry),
        Step::EyeInside { .. } => (1, 0, 0),
        Step::Touch { .. } => (2, 0, 0),
        Step::Hole { .. } => (3, 0, 0),
    };
    (kind, t_in, entry, e.tri, e.t.to_bits()).hash(h);
}
