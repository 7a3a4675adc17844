//! Shared by the march tests: the lander and every hard case as marchable clusters with a
//! smooth point field, the `volume` parameters they run with, and lanes for rays into their
//! shell triangles.
// Each test binary uses a subset.
#![allow(dead_code)]

use shellmarch_generate::{hard_case, lander, LanderParams, Partition, HARD_CASES};
use shellmarch_march::compact::{compact, Compacted};
use shellmarch_march::{
    crossing, Crossing, MarchCluster, MarchLane, MarchParams, Mode, RayFrame, TransferFunction,
};
use shellmarch_mesh::Cluster;
use shellmarch_topology::Topology;

/// One cluster to march: its topology, compacted elements and point field.
pub struct Case {
    pub name: String,
    pub c: Cluster,
    pub topo: Topology,
    pub compact: Compacted,
    pub scalar: Vec<f64>,
}

pub fn cases() -> Vec<Case> {
    let mut clusters = Vec::new();
    let m = lander(&LanderParams {
        elements: 6000,
        clusters: 2,
        partition: Partition::Graph,
        seed: 5,
    })
    .expect("lander");
    for (ci, c) in m.clusters.into_iter().enumerate() {
        clusters.push((format!("lander cluster {ci}"), c));
    }
    for &h in HARD_CASES {
        for (ci, c) in hard_case(h)
            .expect("hard case")
            .clusters
            .into_iter()
            .enumerate()
        {
            clusters.push((format!("{h} cluster {ci}"), c));
        }
    }
    clusters
        .into_iter()
        .filter_map(|(name, c)| {
            let topo = shellmarch_topology::build(&c).ok()?;
            let compact = compact(&c.elements);
            // A smooth field with some structure (so samples and exits differ everywhere).
            let scalar = c
                .positions
                .iter()
                .map(|p| (0.7 * p[0] + 0.3 * p[1] - 0.2 * p[2]).sin() * 0.5 + 0.5)
                .collect();
            Some(Case {
                name,
                c,
                topo,
                compact,
                scalar,
            })
        })
        .collect()
}

pub fn params(dt: f64) -> MarchParams {
    MarchParams {
        mode: Mode::Volume { dt },
        tf: TransferFunction {
            range: [0.0, 1.0],
            points: vec![
                [0.0, 0.1, 0.2, 0.9, 0.0],
                [0.3, 0.1, 0.3, 0.9, 0.2],
                [0.6, 0.9, 0.9, 0.9, 0.05],
                [1.0, 0.8, 0.05, 0.02, 0.6],
            ],
            unit_distance: 0.5,
        },
        early_termination: 0.99,
        max_steps: 100_000,
    }
}

/// Lanes for rays into the shell triangles (several directions each), with their entries.
pub fn lanes(c: &Case, mc: &MarchCluster, prm: &MarchParams) -> Vec<MarchLane> {
    let n = c.topo.shell.tris.len();
    let stride = n.div_ceil(400).max(1);
    let mut out = Vec::new();
    for j in (0..n).step_by(stride) {
        let p = c.topo.shell.tris[j].v.map(|v| c.c.positions[v as usize]);
        let g = c.topo.shell.tris[j].v.map(|v| c.c.global_ids[v as usize]);
        let q = [0, 1, 2].map(|m| (p[0][m] + p[1][m] + p[2][m]) / 3.0);
        let e1 = [0, 1, 2].map(|m| p[1][m] - p[0][m]);
        let e2 = [0, 1, 2].map(|m| p[2][m] - p[0][m]);
        let nn = [
            e1[1] * e2[2] - e1[2] * e2[1],
            e1[2] * e2[0] - e1[0] * e2[2],
            e1[0] * e2[1] - e1[1] * e2[0],
        ];
        let l = (nn[0] * nn[0] + nn[1] * nn[1] + nn[2] * nn[2]).sqrt();
        if l.is_nan() || l <= 0.0 {
            continue;
        }
        for tilt in [[0.013, 0.007, -0.011], [-0.2, 0.3, 0.1], [0.35, -0.1, 0.25]] {
            let d = [0, 1, 2].map(|m| -nn[m] / l + tilt[m]);
            let o = [0, 1, 2].map(|m| q[m] - 3.0 * d[m]);
            let ray = RayFrame::new(o, d);
            if let Some((t_in, Crossing::Entry)) = crossing(&ray, p, g) {
                if let Some(l) = mc.lane_shell(&ray, j, t_in, prm) {
                    out.push(l);
                }
            }
        }
    }
    out
}
