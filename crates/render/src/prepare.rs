//! Per-cluster preparation, done once per loaded mesh: topology, shell BVH, the rendered scalar.

use shellmarch_march::compact::{compact, Compacted};
use shellmarch_march::{MarchCluster, TransferFunction};
use shellmarch_mesh::{Association, Cluster, ElemType};
use shellmarch_shell_bvh::ShellBvh;
use shellmarch_topology::Topology;
use std::time::Instant;

/// One cluster ready to render.
pub struct PreparedCluster {
    /// Elements per type (tet, pyramid, wedge, hex); `cluster.elements` is emptied once the
    /// compacted records exist.
    pub element_counts: [usize; 4],
    pub cluster: Cluster,
    pub topo: Topology,
    /// The XOR-compacted elements: all the marchers (CPU and GPU) read of the element arrays.
    pub compact: Compacted,
    pub bvh: ShellBvh,
    /// The rendered scalar (point or cell values), taken out of the cluster's fields.
    pub scalar: Vec<f64>,
    pub association: Association,
    pub bounds: [f64; 6],
    pub scalar_range: Option<(f64, f64)>,
    pub topology_s: f64,
    pub bvh_s: f64,
    /// Seconds spent compacting the elements.
    pub compact_s: f64,
    median_edge: Option<f64>,
}

#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PrepareError {
    #[error("cluster {cluster}: field `{field}` is missing")]
    MissingField { cluster: u32, field: String },
    #[error("cluster {cluster}: topology: {message}")]
    Topology { cluster: u32, message: String },
    #[error("cluster {cluster}: field `{field}` has {got} values, expected {want}")]
    FieldSize {
        cluster: u32,
        field: String,
        got: usize,
        want: usize,
    },
}

impl PreparedCluster {
    /// Builds topology and shell BVH; moves the named scalar field out of the cluster.
    pub fn new(mut cluster: Cluster, field: &str) -> Result<PreparedCluster, PrepareError> {
        let idx = cluster
            .fields
            .iter()
            .position(|f| f.name == field)
            .ok_or_else(|| PrepareError::MissingField {
                cluster: cluster.id,
                field: field.into(),
            })?;
        let f = cluster.fields.swap_remove(idx);
        let want = match f.association {
            Association::Point => cluster.positions.len(),
            Association::Cell => cluster.elements.total(),
        };
        if f.values.len() != want || f.components != 1 {
            return Err(PrepareError::FieldSize {
                cluster: cluster.id,
                field: field.into(),
                got: f.values.len(),
                want,
            });
        }
        let t0 = Instant::now();
        let topo = shellmarch_topology::build(&cluster).map_err(|e| PrepareError::Topology {
            cluster: cluster.id,
            message: e.to_string(),
        })?;
        let topology_s = t0.elapsed().as_secs_f64();
        let tc = Instant::now();
        let compact = compact(&cluster.elements);
        let compact_s = tc.elapsed().as_secs_f64();
        let median_edge = median_edge(&cluster);
        let t1 = Instant::now();
        let tris: Vec<[u32; 3]> = topo.shell.tris.iter().map(|t| t.v).collect();
        let bvh = ShellBvh::build(&cluster.positions, &tris);
        let bvh_s = t1.elapsed().as_secs_f64();
        let bounds = cluster.bounds().unwrap_or([0.0; 6]);
        let scalar_range = shellmarch_mesh::finite_range(&f.values);
        // Model only what the scene needs: from here on the marchers read the compacted records,
        // so the full element arrays are dropped.
        let element_counts = ElemType::ALL.map(|t| cluster.elements.count(t));
        cluster.elements = Default::default();
        Ok(PreparedCluster {
            element_counts,
            cluster,
            topo,
            compact,
            bvh,
            scalar: f.values,
            association: f.association,
            bounds,
            scalar_range,
            topology_s,
            bvh_s,
            compact_s,
            median_edge,
        })
    }

    /// True when the transfer function gives zero opacity over the cluster's whole scalar range,
    /// so the cluster cannot contribute to a volume or exact image.
    pub fn invisible(&self, tf: &TransferFunction) -> bool {
        match self.scalar_range {
            Some((lo, hi)) => tf.is_empty_over(lo, hi),
            None => true,
        }
    }

    /// Median edge length over a deterministic sample of at most 4096 elements (first edge of
    /// each), used for the default sampling step.
    pub fn median_edge(&self) -> Option<f64> {
        self.median_edge
    }

    /// The CPU marcher's view of this cluster: compacted records, connectivity, shell,
    /// positions, global ids and the scalar (not the element arrays).
    pub fn marcher(&self) -> MarchCluster<'_> {
        MarchCluster::new(
            &self.cluster.positions,
            &self.cluster.global_ids,
            &self.compact,
            &self.topo.conn,
            &self.topo.shell,
            &self.scalar,
            self.association,
        )
    }

    /// Elements in this cluster.
    pub fn elements(&self) -> usize {
        self.element_counts.iter().sum()
    }

    pub fn bytes(&self) -> usize {
        self.cluster.bytes().total()
            + self.compact.bytes()
            + self.scalar.len() * 8
            + self.topo.conn.neighbors.len() * 4
            + self.topo.shell.tris.len() * 17
            + self.bvh.bytes()
    }
}

pub fn median_edge(c: &Cluster) -> Option<f64> {
    let n = c.elements.total();
    if n == 0 {
        return None;
    }
    let stride = n.div_ceil(4096).max(1);
    let mut lens = Vec::with_capacity(n / stride + 1);
    let mut k = 0;
    for t in ElemType::ALL {
        for i in 0..c.elements.count(t) {
            if k % stride == 0 {
                let v = c.elements.vertices(t, i);
                let f = t.faces()[0];
                for e in 0..f.len() {
                    let a = c.positions[v[f[e] as usize] as usize];
                    let b = c.positions[v[f[(e + 1) % f.len()] as usize] as usize];
                    lens.push(
                        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2))
                            .sqrt(),
                    );
                }
            }
            k += 1;
        }
    }
    lens.retain(|x| x.is_finite() && *x > 0.0);
    if lens.is_empty() {
        return None;
    }
    lens.sort_by(|a, b| a.total_cmp(b));
    Some(lens[lens.len() / 2])
}
