//! A progress bar over the per-cluster preparation (topology, compaction, shell BVH) on stderr:
//! only on rank 0, only when stderr is a terminal, and only for inputs large enough to take more
//! than about a second ([`LARGE_ELEMENTS`]).

use indicatif::{ProgressBar, ProgressStyle};
use std::io::IsTerminal;

/// From this many elements on a rank, preparation takes about a second or more.
pub const LARGE_ELEMENTS: usize = 2_000_000;

/// The bar over `clusters`' elements, if it is to be drawn.
pub fn prepare_bar(rank: usize, clusters: &[shellmarch_mesh::Cluster]) -> Option<ProgressBar> {
    let total: usize = clusters.iter().map(|c| c.elements.total()).sum();
    if rank != 0 || total < LARGE_ELEMENTS || !std::io::stderr().is_terminal() {
        return None;
    }
    let b = ProgressBar::new(total as u64);
    b.set_style(
        ProgressStyle::with_template(
            "topology + BVH [{bar:30}] {human_pos}/{human_len} elements {elapsed} (eta {eta})",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    Some(b)
}
