//! Why a build refuses a cluster.

use shellmarch_mesh::ElemType;

/// Why [`build`] refused a cluster.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum TopologyError {
    /// More elements of one type than a 30-bit packed record index can name.
    #[error(
        "cluster {cluster} has {count} {} elements, but a packed element record holds at most \
         {max} of one type (30-bit index); split the cluster into smaller clusters",
        .elem_type.name()
    )]
    TooManyElements {
        cluster: u32,
        elem_type: ElemType,
        count: usize,
        max: usize,
    },
    /// An element names a vertex the cluster does not have.
    #[error(
        "cluster {cluster}: {} {index} uses vertex {vertex}, but the cluster has {vertices} vertices",
        .elem_type.name()
    )]
    IndexOutOfRange {
        cluster: u32,
        elem_type: ElemType,
        index: usize,
        vertex: u32,
        vertices: usize,
    },
    /// The quad diagonal rule needs one global id per vertex.
    #[error(
        "cluster {cluster} has {global_ids} global ids for {vertices} vertices; the shell's quad \
         split needs one per vertex (Cluster::derive_global_ids_from_positions makes them)"
    )]
    GlobalIds {
        cluster: u32,
        global_ids: usize,
        vertices: usize,
    },
}
