//! Per-cluster preparation, done once per loaded mesh: topology, shell BVH, the rendered scalar.

use crate::step::{StepSample, StepStats};
use shellmarch_march::compact::{compact, Compacted};
use shellmarch_march::{MarchCluster, TransferFunction};
use shellmarch_mesh::{Association, Cluster, ElemType, Reordering};
use shellmarch_shell_bvh::traverse::ShellView;
use shellmarch_shell_bvh::ShellBvh;
use shellmarch_topology::Topology;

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
    /// The renumbering applied (`new → old`), if any.
    pub reordering: Option<Reordering>,
    /// The elements the default step is measured on, and its statistics ([`crate::step`]).
    step_sample: StepSample,
    step_stats: StepStats,
}

/// How a cluster's vertices and elements are renumbered before topology (`mesh.reorder`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reorder {
    /// Keep the file's numbering.
    None,
    /// Vertices by the Morton code of their position, elements of each type by the Morton code
    /// of their centroid ([`Cluster::reorder_morton`]); the shell's triangle order is restored
    /// to the file numbering's, so images are bitwise the same. The default: meshes from other
    /// tools are numbered less coherently than the generator's lander (where Morton order
    /// measured the same frame time; on the gmsh boundary-layer fixture it measured −13 %).
    #[default]
    Morton,
    /// Spatially random numbering (a hash of the position / centroid), for measuring how much
    /// locality matters; only through the CLI's `SHELLMARCH_REORDER=shuffle`
    /// (`CpuOptions::reorder`).
    #[serde(skip)]
    Shuffle,
}

#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PrepareError {
    #[error("cluster {cluster}: field `{field}` is missing")]
    MissingField { cluster: u32, field: String },
    /// The cluster's topology could not be built (the cause says why).
    #[error("cluster {cluster}: topology")]
    Topology {
        cluster: u32,
        #[source]
        source: shellmarch_topology::TopologyError,
    },
    #[error("cluster {cluster}: field `{field}` has {got} values, expected {want}")]
    FieldSize {
        cluster: u32,
        field: String,
        got: usize,
        want: usize,
    },
}

impl PreparedCluster {
    /// [`PreparedCluster::with_reorder`] with the default order.
    pub fn new(cluster: Cluster, field: &str) -> Result<PreparedCluster, PrepareError> {
        Self::with_reorder(cluster, field, Reorder::default())
    }

    /// Renumbers the cluster as `reorder` says, builds topology and shell BVH; moves the named
    /// scalar field out of the cluster.
    pub fn with_reorder(
        cluster: Cluster,
        field: &str,
        reorder: Reorder,
    ) -> Result<PreparedCluster, PrepareError> {
        let mut p = Self::without_bvh(cluster, field, reorder)?;
        p.build_bvh();
        Ok(p)
    }

    /// Builds (or rebuilds) the shell BVH over the shell's triangles. The
    /// render's preparation builds its clusters' BVHs in parallel with each other after their
    /// topologies (each build also runs on the current rayon pool).
    pub fn build_bvh(&mut self) {
        let tris: Vec<[u32; 3]> = self.topo.shell.tris.iter().map(|t| t.v).collect();
        self.bvh = ShellBvh::build(&self.cluster.positions, &tris);
    }

    /// [`PreparedCluster::with_reorder`] with an empty shell BVH: call
    /// [`PreparedCluster::build_bvh`] before tracing rays.
    pub(crate) fn without_bvh(
        mut cluster: Cluster,
        field: &str,
        reorder: Reorder,
    ) -> Result<PreparedCluster, PrepareError> {
        let idx = cluster
            .fields
            .iter()
            .position(|f| f.name == field)
            .ok_or_else(|| PrepareError::MissingField {
                cluster: cluster.id,
                field: field.into(),
            })?;
        let mut f = cluster.fields.swap_remove(idx);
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
        // Sampled over the file's element order: the default dt must not depend on the numbering.
        let mut step_sample = StepSample::of(&cluster);
        let mut perm = None;
        if reorder != Reorder::None {
            cluster.fields.push(f);
            perm = Some(match reorder {
                Reorder::Shuffle => cluster.reorder_by(|p, _| shellmarch_mesh::position_id(&p)),
                _ => cluster.reorder_morton(),
            });
            f = cluster.fields.pop().expect("pushed above");
        }
        let mut topo =
            shellmarch_topology::build(&cluster).map_err(|source| PrepareError::Topology {
                cluster: cluster.id,
                source,
            })?;
        if let Some(p) = &perm {
            restore_shell_order(&mut topo.shell, p);
            let mut new_of_old = vec![0u32; p.vertices.len()];
            for (new, &old) in p.vertices.iter().enumerate() {
                new_of_old[old as usize] = new as u32;
            }
            step_sample.renumber(&new_of_old);
        }
        let compact = compact(&cluster.elements);
        let bvh = ShellBvh::build(&[], &[]);
        let bounds = cluster.bounds().unwrap_or([0.0; 6]);
        let scalar_range = shellmarch_mesh::finite_range(&f.values);
        // Model only what the scene needs: from here on the marchers read the compacted records,
        // so the full element arrays are dropped.
        let element_counts = ElemType::ALL.map(|t| cluster.elements.count(t));
        cluster.elements = Default::default();
        // What is kept for the scene's lifetime holds no growth slack.
        cluster.positions.shrink_to_fit();
        cluster.global_ids.shrink_to_fit();
        topo.conn.neighbors.shrink_to_fit();
        topo.shell.tris.shrink_to_fit();
        topo.shell.face.shrink_to_fit();
        let mut compact = compact;
        compact.tets.shrink_to_fit();
        compact.pyramids.shrink_to_fit();
        compact.wedges.shrink_to_fit();
        compact.hexes.shrink_to_fit();
        compact.order.iter_mut().for_each(Vec::shrink_to_fit);
        f.values.shrink_to_fit();
        let step_stats =
            step_sample.stats((f.association == Association::Point).then_some(&f.values[..]));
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
            reordering: perm,
            step_stats,
            step_sample,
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

    /// The default step's statistics of this cluster ([`crate::step`]).
    pub fn step_stats(&self) -> StepStats {
        self.step_stats
    }

    /// Measures the default step's statistics again: after the positions moved (`moved`, the
    /// sampled elements' sizes too) or the scalar changed (only the spreads of its values).
    pub fn refresh_step_stats(&mut self, moved: bool) {
        if moved {
            self.step_sample.measure(&self.cluster.positions);
        }
        self.step_stats = self
            .step_sample
            .stats((self.association == Association::Point).then_some(&self.scalar[..]));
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

    /// The cluster's shell as the traversal reads it.
    pub fn shell_view(&self) -> ShellView<'_> {
        ShellView {
            bvh: &self.bvh,
            positions: &self.cluster.positions,
            tris: &self.topo.shell.tris,
            global_ids: &self.cluster.global_ids,
            bounds: &self.bounds,
        }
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

/// Sorts the shell triangles back into the order `topology::build` gives for the cluster's
/// numbering before `perm` (quad halves first, in pairs, then triangles; each group by element
/// type, old element index, face, half). The shell BVH is built from the triangles in this order,
/// and equal-t hits go to the smaller triangle index on both paths, so with the same order the
/// traversal is the same whatever the numbering.
fn restore_shell_order(shell: &mut shellmarch_topology::Shell, perm: &Reordering) {
    let n = shell.tris.len();
    let mut keys: Vec<(u64, u32)> = (0..n)
        .map(|j| {
            let (t, i) = shellmarch_mesh::unpack(shell.tris[j].rec);
            let old = perm.elements[t as usize][i as usize] as u64;
            let quad = shell.is_quad_half(j);
            let half = if quad { (j & 1) as u64 } else { 0 };
            let key = ((!quad as u64) << 63)
                | ((t as u64) << 60)
                | (old << 8)
                | ((shell.face[j] as u64) << 1)
                | half;
            (key, j as u32)
        })
        .collect();
    keys.sort_unstable();
    shell.tris = keys.iter().map(|&(_, j)| shell.tris[j as usize]).collect();
    shell.face = keys.iter().map(|&(_, j)| shell.face[j as usize]).collect();
}
