//! Shell traversal as a **ray-tracing pipeline** (`shaders/traverse_rt.wgsl`): the paper's
//! two-ray scheme over Vulkan acceleration structures, producing the same [`GpuSegment`] list
//! as the compute walk of [`crate::traverse`] (same format, same order, same two passes).
//!
//! - **Clusters**: one BLAS per cluster over its shell triangles in the compute walk's leaf order
//!   (so `primitive_index` indexes the same [`BvhTri`] buffer the walk reads), vertices f32
//!   relative to the cluster's own `GpuFrame` origin, exactly the coordinates the walk uses; one
//!   TLAS per cluster with one identity instance, bound per dispatch, so a trace only ever sees
//!   one cluster (no 8-bit mask limit) and the backward ray cannot hit a coincident seam face of
//!   a neighbour. The eye is taken relative to the cluster origin in f64 on the host, as for the
//!   walk: no precision is lost to a common frame origin.
//! - **Stages**: two ray-generation shaders (`count_rg`, `write_rg`: the exit/entry loop), one
//!   miss, one closest hit (records `primitive_index` and the hit distance); geometry is opaque.
//!   The raygen re-decides every hardware hit with the exact crossing test on the hit triangle
//!   and its three edge neighbours (table built here from global-id ranks).
//! - **Passes**: count (ray tracing) → [`Scanner`] (compute) → write (ray tracing), timings
//!   under `rt.count`, `scan.*`, `rt.write` (and `rt.build_blas` / `rt.build_tlas` once per
//!   shell, host time).

use core::mem::size_of;
use std::collections::HashMap;

use shellmarch_shell_bvh::gpu::BvhTri;
use shellmarch_vk::{
    shaders, spirv_words, AccelerationStructure, Buffer, Context, GpuSegment, RtPipeline,
    RtShaders, Scanner, Timings, TlasInstance, Trace, IDENTITY_3X4,
};

use crate::traverse::{GpuShell, Rays, TravParams, TraverseError, TraverseParams};

/// Hardware hits one search may skip before giving up (each skip passes one hit: the previous
/// exit found again, or a graze the exact test rejects).
pub const RT_MAX_SKIPS: u32 = 32;

/// A cluster's acceleration structures and edge-neighbour table.
pub(crate) struct RtShell {
    _blas: AccelerationStructure,
    pub(crate) tlas: AccelerationStructure,
    pub(crate) nbrs: Buffer,
}

/// For each triangle, the triangles across its edges v0v1, v1v2, v2v0 (first other triangle
/// with the same pair of global-id ranks; `u32::MAX` for none) and a pad: 4 u32 per triangle.
pub fn edge_neighbours(tris: &[BvhTri]) -> Vec<u32> {
    let key = |a: u32, b: u32| (a.min(b), a.max(b));
    let edges = |t: &BvhTri| [key(t.g0, t.g1), key(t.g1, t.g2), key(t.g2, t.g0)];
    let mut by_edge: HashMap<(u32, u32), Vec<u32>> = HashMap::with_capacity(tris.len() * 3 / 2);
    for (k, t) in tris.iter().enumerate() {
        for e in edges(t) {
            by_edge.entry(e).or_default().push(k as u32);
        }
    }
    let mut out = Vec::with_capacity(4 * tris.len());
    for (k, t) in tris.iter().enumerate() {
        for e in edges(t) {
            let other = by_edge[&e].iter().copied().find(|&j| j != k as u32);
            out.push(other.unwrap_or(u32::MAX));
        }
        out.push(u32::MAX);
    }
    out
}

impl RtShell {
    /// Builds the BLAS (leaf order), the one-instance TLAS and the neighbour table.
    pub(crate) fn build(
        ctx: &Context,
        tris: &[BvhTri],
    ) -> Result<(RtShell, Timings), TraverseError> {
        let mut timings = Timings::default();
        let positions: Vec<[f32; 3]> = tris.iter().flat_map(|t| [t.v0, t.v1, t.v2]).collect();
        let indices: Vec<[u32; 3]> = (0..tris.len() as u32)
            .map(|k| [3 * k, 3 * k + 1, 3 * k + 2])
            .collect();
        let (blas, t) = ctx.build_blas(&positions, &indices)?;
        timings.add(&t);
        let (tlas, t) = ctx.build_tlas(&[TlasInstance {
            blas: &blas,
            custom_index: 0,
            mask: 0xff,
            transform: IDENTITY_3X4,
        }])?;
        timings.add(&t);
        let nbrs = ctx.upload(&edge_neighbours(tris))?;
        Ok((
            RtShell {
                _blas: blas,
                tlas,
                nbrs,
            },
            timings,
        ))
    }
}

/// The two ray-tracing pipelines of `shaders/traverse_rt.wgsl`, or the two ray-query compute
/// pipelines of `shaders/traverse_rq.wgsl` ([`crate::traverse_rq`]): same bindings, same passes.
pub(crate) struct RtPipelines {
    pub(crate) count: RtPipeline,
    pub(crate) write: RtPipeline,
    /// Ray-query compute pipelines (launched in workgroups of 64 pixels) instead of raygen.
    pub(crate) ray_query: bool,
}

impl RtPipelines {
    pub(crate) fn new(ctx: &Context) -> Result<RtPipelines, TraverseError> {
        let words = spirv_words(shaders::TRAVERSE_RT);
        let push = size_of::<TravParams>() as u32;
        let hit = [(Some("closest"), None)];
        let make = |raygen: &str| {
            ctx.rt_pipeline(
                &words,
                &RtShaders {
                    raygen,
                    miss: &["miss"],
                    hit_groups: &hit,
                },
                6,
                push,
            )
        };
        Ok(RtPipelines {
            count: make("count_rg")?,
            write: make("write_rg")?,
            ray_query: false,
        })
    }

    /// As [`crate::traverse::Traverser::run`], with ray tracing.
    pub(crate) fn run(
        &self,
        ctx: &Context,
        scanner: &Scanner,
        shells: &[GpuShell],
        rays: &Rays,
        params: &TraverseParams,
    ) -> Result<(Vec<GpuSegment>, Timings), TraverseError> {
        let mut timings = Timings::default();
        let pixels = rays.len() as u64;
        let nc = shells.len() as u64;
        let active: Vec<usize> = (0..shells.len())
            .filter(|&c| shells[c].triangles() > 0)
            .collect();
        if pixels == 0 || active.is_empty() {
            return Ok((Vec::new(), timings));
        }
        assert_eq!(
            rays.dirs.len() as u64,
            3 * pixels,
            "one direction per pixel"
        );
        let limit = ctx.features().max_storage_buffer_range;
        let slots = pixels * nc + 1;
        if slots * 4 > limit || slots > u32::MAX as u64 {
            return Err(TraverseError::TooLarge {
                what: "per-pixel, per-cluster segment counts",
                bytes: slots * 4,
                limit,
            });
        }
        let mut rts = Vec::with_capacity(active.len());
        for &c in &active {
            let (rt, t) = shells[c].rt(ctx)?;
            timings.0.extend(t.0);
            rts.push(rt);
        }
        let dirs = ctx.upload(&rays.dirs)?;
        let counts = ctx.alloc(slots * 4)?;
        let total = ctx.alloc(8)?;
        let none = ctx.alloc(size_of::<GpuSegment>() as u64)?;
        // Raygen: launch rows of `width` (2-D), so the raygen's pixel is id.x + id.y * width.
        // Ray queries: workgroups of 64 pixels, linear.
        let (size, labels) = if self.ray_query {
            (
                ctx.groups_for(pixels, crate::traverse_rq::RQ_WG),
                ["rq.count", "rq.write"],
            )
        } else {
            ([rays.width, rays.height, 1], ["rt.count", "rt.write"])
        };
        let push = |c: usize, capacity: u32| -> [u8; 64] {
            let mut p = shells[c].params(rays, c as u32, nc as u32, params, capacity);
            p.max_iters = if self.ray_query {
                crate::traverse_rq::max_candidates(shells[c].triangles())
            } else {
                RT_MAX_SKIPS
            };
            bytemuck::cast(p)
        };
        let count_push: Vec<[u8; 64]> = active.iter().map(|&c| push(c, 0)).collect();
        let bufs: Vec<[&Buffer; 6]> = active
            .iter()
            .zip(&rts)
            .map(|(&c, rt)| [shells[c].tris(), &rt.nbrs, &dirs, &counts, &none, &total])
            .collect();
        let traces: Vec<Trace> = (0..active.len())
            .map(|k| Trace {
                pipeline: &self.count,
                tlas: &rts[k].tlas,
                buffers: &bufs[k],
                push_constants: &count_push[k],
                size,
                label: labels[0],
            })
            .collect();
        ctx.trace_many(&traces)?.iter().for_each(|t| timings.add(t));
        let tot = ctx.download::<u32>(&total)?;
        if tot[1] != 0 {
            return Err(TraverseError::SkippedTraces { count: tot[1] });
        }
        let n = tot[0] as u64;
        if n == 0 {
            return Ok((Vec::new(), timings));
        }
        let seg_bytes = n * size_of::<GpuSegment>() as u64;
        if seg_bytes > limit {
            return Err(TraverseError::TooLarge {
                what: "segment list",
                bytes: seg_bytes,
                limit,
            });
        }
        scanner
            .scan_in_place(ctx, &counts, slots)?
            .iter()
            .for_each(|t| timings.add(t));
        let segs = ctx.alloc(seg_bytes)?;
        let write_push: Vec<[u8; 64]> = active.iter().map(|&c| push(c, n as u32)).collect();
        let bufs: Vec<[&Buffer; 6]> = active
            .iter()
            .zip(&rts)
            .map(|(&c, rt)| [shells[c].tris(), &rt.nbrs, &dirs, &counts, &segs, &total])
            .collect();
        let traces: Vec<Trace> = (0..active.len())
            .map(|k| Trace {
                pipeline: &self.write,
                tlas: &rts[k].tlas,
                buffers: &bufs[k],
                push_constants: &write_push[k],
                size,
                label: labels[1],
            })
            .collect();
        ctx.trace_many(&traces)?.iter().for_each(|t| timings.add(t));
        let mut out: Vec<GpuSegment> = ctx.download(&segs)?;
        out.truncate(n as usize);
        Ok((out, timings))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn neighbours_of_a_tetrahedron() {
        let t = |g: [u32; 3]| BvhTri {
            g0: g[0],
            g1: g[1],
            g2: g[2],
            ..Default::default()
        };
        let tris = [t([0, 2, 1]), t([0, 1, 3]), t([1, 2, 3]), t([0, 3, 2])];
        let n = edge_neighbours(&tris);
        assert_eq!(&n[0..4], &[3, 2, 1, u32::MAX]);
        assert_eq!(&n[4..8], &[0, 2, 3, u32::MAX]);
    }
}
