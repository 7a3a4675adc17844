//! # shellmarch-generate — deterministic demo and test meshes
//!
//! - [`lander`]: a sphere-cone capsule (the body is a hole) in a box far field, meshed with all
//!   four element types, conforming by construction: a prism boundary layer with wall aspect
//!   ratios of several hundred, a structured hex block, pyramid + tet transition layers and tets
//!   to the box. 10³ to 10⁸ elements from one `elements` parameter. Point fields `pressure`,
//!   `shock`, `linear` (`x + 2y + 3z`) and `velocity` (3 components). Global ids are global vertex
//!   indices ([`GlobalIdSource::File`](shellmarch_mesh::GlobalIdSource)), so seam vertices agree.
//! - [`partition`]: cut any mesh into clusters like a solver does ([`Partition`]).
//! - [`hard_case`]: small meshes for numerical-stability tests ([`HARD_CASES`]).
//!
//! Everything is a pure function of its parameters: the same parameters give a bitwise equal
//! [`Mesh`](shellmarch_mesh::Mesh), whatever the thread count.
//!
//! ```
//! use shellmarch_generate::{lander, LanderParams, Partition};
//! use shellmarch_mesh::ElemType;
//! let p = LanderParams { elements: 5_000, clusters: 3, partition: Partition::Graph, seed: 7 };
//! let mesh = lander(&p).unwrap();
//! assert_eq!(mesh.clusters.len(), 3);
//! assert!(ElemType::ALL.iter().all(|&t| mesh.count(t) > 0));
//! assert_eq!(mesh.validate().inverted_total(), 0);
//! ```

mod hard;
mod lander;
mod partition;
mod split;

pub use hard::{
    hard_case, HARD_CASES, INVERTED_ELEMENTS, NONPLANAR_JITTER, OFFSET_1E5, ROUNDOFF_BOXES,
    ROUNDOFF_OFFSET, ROUNDOFF_TOP, SEAM_OFFSET, SLIVERS,
};
pub use lander::{
    lander, lander_stats, lander_with_progress, LanderGeometry, LanderParams, LanderStats,
};
pub use partition::partition;

use std::fmt;
use std::str::FromStr;

/// How elements are assigned to clusters.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Partition {
    /// Greedy graph growing on the element dual graph (for the lander: on its cell graph),
    /// balanced to within one cell. Compact-ish, non-convex parts like a solver's; up to ~10⁷.
    Graph,
    /// Adversarial helical slabs: a ray re-enters every cluster many times.
    Interleaved,
    /// Morton order of element centroids cut into equal chunks; cheap at any size.
    Sfc,
}

impl Partition {
    pub const ALL: [Partition; 3] = [Partition::Graph, Partition::Interleaved, Partition::Sfc];
    pub const fn name(self) -> &'static str {
        match self {
            Partition::Graph => "graph",
            Partition::Interleaved => "interleaved",
            Partition::Sfc => "sfc",
        }
    }
}

impl fmt::Display for Partition {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Partition {
    type Err = GenerateError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Partition::ALL
            .into_iter()
            .find(|p| p.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| GenerateError::UnknownPartition(s.to_string()))
    }
}

/// Errors of the generators.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum GenerateError {
    /// Zero clusters, or more clusters than elements.
    #[error("cannot cut {elements} elements into {clusters} clusters")]
    BadClusterCount { clusters: usize, elements: usize },
    /// A partition name other than `graph`, `interleaved`, `sfc`.
    #[error("unknown partition method {0:?} (expected graph, interleaved or sfc)")]
    UnknownPartition(String),
    /// A name not in [`HARD_CASES`].
    #[error("unknown hard case {0:?} (known: {known})", known = HARD_CASES.join(", "))]
    UnknownHardCase(String),
    /// Past what indices or memory allow.
    #[error("{elements} elements is too many: {why}")]
    TooLarge { elements: usize, why: &'static str },
    /// Partitioning a mesh without elements.
    #[error("the mesh has no elements")]
    EmptyMesh,
}
