//! `shellmarch mesh info --topology`: per cluster the connectivity and the outward shell (built
//! as the render builds them, clusters in parallel) and the bytes of the structures the render
//! keeps. The byte counts are the render report's `bytes` definitions (`connectivity`: 4 bytes
//! per element face; `shell`: 17 bytes per shell triangle; `elements_compact`: the XOR-compacted
//! records), so `mesh info --topology` and a render of the same mesh agree.

use anyhow::{anyhow, Result};
use rayon::prelude::*;
use serde_json::{json, Value};
use shellmarch_mesh::{Cluster, Mesh};
use std::time::Instant;

/// What one cluster's topology gives.
pub struct ClusterTopology {
    pub id: u32,
    pub elements: usize,
    pub points: usize,
    /// Triangular shell faces (before quads are split).
    pub shell_triangle_faces: usize,
    /// Quadrilateral shell faces (each becomes two shell triangles).
    pub shell_quad_faces: usize,
    pub elements_compact: usize,
    pub elements_naive: usize,
    pub connectivity: usize,
    pub shell: usize,
    pub positions: usize,
    pub global_ids: usize,
    pub fields: usize,
    pub nonmanifold_faces: usize,
    pub nonconforming_faces: usize,
    pub build_s: f64,
}

impl ClusterTopology {
    /// Shell triangles after quads are split (the render report's `shell_triangles`).
    pub fn shell_triangles(&self) -> usize {
        self.shell_triangle_faces + 2 * self.shell_quad_faces
    }
}

fn one(c: &Cluster) -> Result<ClusterTopology> {
    let t = Instant::now();
    let topo =
        shellmarch_topology::build(c).map_err(|e| anyhow!("cluster {}: topology: {e}", c.id))?;
    let compact = shellmarch_compact::compact(&c.elements);
    let build_s = t.elapsed().as_secs_f64();
    let halves = (0..topo.shell.tris.len())
        .filter(|&j| topo.shell.is_quad_half(j))
        .count();
    let b = c.bytes();
    Ok(ClusterTopology {
        id: c.id,
        elements: c.elements.total(),
        points: c.positions.len(),
        shell_triangle_faces: topo.shell.tris.len() - halves,
        shell_quad_faces: halves / 2,
        elements_compact: compact.bytes(),
        elements_naive: b.elements,
        connectivity: topo.conn.neighbors.len() * 4,
        shell: topo.shell.tris.len() * 17,
        positions: b.positions,
        global_ids: b.global_ids,
        fields: b.fields,
        nonmanifold_faces: topo.report.nonmanifold.len(),
        nonconforming_faces: topo.report.nonconforming.len(),
        build_s,
    })
}

/// Topology of every cluster, in parallel over clusters; also the wall seconds of the whole.
pub fn build(mesh: &Mesh) -> Result<(Vec<ClusterTopology>, f64)> {
    let t = Instant::now();
    let v = mesh
        .clusters
        .par_iter()
        .map(one)
        .collect::<Result<Vec<_>>>()?;
    Ok((v, t.elapsed().as_secs_f64()))
}

fn object(
    tris: usize,
    quads: usize,
    compact: usize,
    naive: usize,
    conn: usize,
    shell: usize,
    build_s: f64,
) -> Value {
    json!({
        "shell": {"triangles": tris, "quads": quads, "triangles_split": tris + 2 * quads},
        "bytes": {"elements_compact": compact, "elements_naive": naive, "connectivity": conn, "shell": shell},
        "build_s": build_s,
    })
}

/// `(topology, clusters_detail)`: totals over clusters (`build_s` is the wall time of the
/// parallel build) and one entry per cluster.
pub fn json(v: &[ClusterTopology], wall_s: f64) -> (Value, Value) {
    let sum = |f: &dyn Fn(&ClusterTopology) -> usize| v.iter().map(f).sum::<usize>();
    let total = object(
        sum(&|c| c.shell_triangle_faces),
        sum(&|c| c.shell_quad_faces),
        sum(&|c| c.elements_compact),
        sum(&|c| c.elements_naive),
        sum(&|c| c.connectivity),
        sum(&|c| c.shell),
        wall_s,
    );
    let mut total = total;
    total["nonmanifold_faces"] = json!(sum(&|c| c.nonmanifold_faces));
    total["nonconforming_faces"] = json!(sum(&|c| c.nonconforming_faces));
    let detail: Vec<Value> = v
        .iter()
        .map(|c| {
            let mut o = object(
                c.shell_triangle_faces,
                c.shell_quad_faces,
                c.elements_compact,
                c.elements_naive,
                c.connectivity,
                c.shell,
                c.build_s,
            );
            o["id"] = json!(c.id);
            o["elements"] = json!(c.elements);
            o["points"] = json!(c.points);
            o["bytes"]["positions"] = json!(c.positions);
            o["bytes"]["global_ids"] = json!(c.global_ids);
            o["bytes"]["fields"] = json!(c.fields);
            o["nonmanifold_faces"] = json!(c.nonmanifold_faces);
            o["nonconforming_faces"] = json!(c.nonconforming_faces);
            o
        })
        .collect();
    (total, Value::Array(detail))
}

/// The human-readable table.
pub fn print(v: &[ClusterTopology], wall_s: f64) {
    let mib = |b: usize| b as f64 / 1048576.0;
    println!(
        "  topology ({} clusters, built in {wall_s:.3} s wall):",
        v.len()
    );
    println!(
        "  {:>8} {:>12} {:>11} {:>11} {:>11} {:>11} {:>11} {:>9}",
        "cluster",
        "elements",
        "shell tris",
        "shell quads",
        "compact MiB",
        "naive MiB",
        "conn MiB",
        "build s"
    );
    for c in v {
        println!(
            "  {:>8} {:>12} {:>11} {:>11} {:>11.2} {:>11.2} {:>11.2} {:>9.3}",
            c.id,
            c.elements,
            c.shell_triangle_faces,
            c.shell_quad_faces,
            mib(c.elements_compact),
            mib(c.elements_naive),
            mib(c.connectivity),
            c.build_s
        );
    }
    let sum = |f: &dyn Fn(&ClusterTopology) -> usize| v.iter().map(f).sum::<usize>();
    println!(
        "  {:>8} {:>12} {:>11} {:>11} {:>11.2} {:>11.2} {:>11.2}",
        "total",
        sum(&|c| c.elements),
        sum(&|c| c.shell_triangle_faces),
        sum(&|c| c.shell_quad_faces),
        mib(sum(&|c| c.elements_compact)),
        mib(sum(&|c| c.elements_naive)),
        mib(sum(&|c| c.connectivity)),
    );
    println!(
        "  shell records {:.2} MiB ({} triangles after quads are split)",
        mib(sum(&|c| c.shell)),
        sum(&|c| c.shell_triangles())
    );
}
