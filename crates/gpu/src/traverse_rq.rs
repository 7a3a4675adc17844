//! Shell traversal with **ray queries** in a compute shader (`shaders/traverse_rq.wgsl`,
//! `VK_KHR_ray_query`): the paper's two-ray scheme over the same acceleration structures as the
//! ray-tracing pipeline of [`crate::traverse_rt`], producing the same [`GpuSegment`] list as the
//! compute walk of [`crate::traverse`] (same format, same order, same two passes).
//!
//! - **Clusters**: the RT pipeline's per-cluster BLAS (leaf order, f32 relative to the cluster's
//!   `GpuFrame` origin) and one-instance TLAS per cluster, bound per dispatch, so the backward
//!   ray only ever sees faces of the exit face's cluster.
//! - **Queries**: `RAY_FLAG_CULL_FRONT_FACING | RAY_FLAG_FORCE_NO_OPAQUE`, so every hardware hit
//!   is a candidate, only a hint: the exact BVH walk (`exact_walk`, shared with the compute walk)
//!   over the window between the search's start and the candidate (plus slack) decides, and the
//!   first candidate whose window holds an exact crossing ends the query. The backward query is
//!   bounded by the previous exit or the eye. With the eye inside,
//!   the segment starts at the eye and carries [`crate::traverse::SEGMENT_EYE_INSIDE`], as the
//!   other traversals do.
//! - **Passes**: count (compute, ray queries; the segments kept) → [`crate::Scanner`] → write
//!   (the kept segments copied; `pass_pixel` of `shaders/traverse_common.wgsl`), timings
//!   under `rq.count`, `scan.*`, `rq.write` (and `rt.build_blas` / `rt.build_tlas` once per
//!   shell).
//! - **Devices**: lavapipe (Mesa 25) has ray queries; an NVIDIA H100 does not (its driver
//!   exposes RT pipelines only), where [`crate::traverse::Traversal::RayQuery`] is an error that
//!   names the device and the missing extension.

use crate::shaders;
#[cfg(doc)]
use crate::GpuSegment;
use shellmarch_vk::{spirv_words, Context};

use crate::options::TraversalOptions;
use crate::shell::{TravParams, TraverseError};
use crate::traverse_rt::{RtPipelines, RT_BINDINGS};

/// Pixels per workgroup of `traverse_rq.wgsl`.
pub(crate) const RQ_WG: u32 = 64;

/// Bound on the candidates one query hands back before the shader gives up (counted as an
/// error): every shell triangle can be a candidate once; twice plus a margin allows the
/// duplicate candidates Vulkan permits for non-opaque geometry.
pub(crate) fn max_candidates(triangles: u32) -> u32 {
    triangles.saturating_mul(2).saturating_add(16)
}

impl RtPipelines {
    /// The ray-query compute pipelines of both passes (one entry point, `traverse_segments`, or
    /// `count_segments` and `write_segments` with [`TraversalOptions::split_passes`]).
    pub(crate) fn new_ray_query(
        ctx: &Context,
        opts: &TraversalOptions,
    ) -> Result<RtPipelines, TraverseError> {
        let words = spirv_words(shaders::TRAVERSE_RQ);
        let push = core::mem::size_of::<TravParams>() as u32;
        let entry = |e| crate::traverse::pass_entry(e, opts.split_passes);
        Ok(RtPipelines {
            count: ctx.ray_query_pipeline(&words, entry("count_segments"), RT_BINDINGS, push)?,
            write: ctx.ray_query_pipeline(&words, entry("write_segments"), RT_BINDINGS, push)?,
            ray_query: true,
            uncull: false,
        })
    }
}
