//! What every GPU traversal shares, below them all (so that no traversal module imports
//! another's): a cluster's shell on the device ([`GpuShell`], with its acceleration structures
//! built on first ray-tracing use), the traversal shaders' push constants ([`TravParams`]), the
//! knobs, errors and counters of a traversal. The traversals themselves: the compute walk in
//! [`crate::traverse`] (which also picks one), the ray-tracing pipeline in
//! [`crate::traverse_rt`], ray queries in [`crate::traverse_rq`].

use bytemuck::{Pod, Zeroable};
use core::mem::size_of;
use std::sync::OnceLock;

use crate::rays::Rays;
use shellmarch_mesh::{Cluster, GpuFrame};
use shellmarch_shell_bvh::gpu::{gid_ranks, BvhTri, GpuBvhLayout, TriAttrs};
use shellmarch_shell_bvh::{corners, ShellBvh};
use shellmarch_topology::Topology;
use shellmarch_vk::{
    AccelerationStructure, Buffer, Context, Timings, TlasInstance, VkError, IDENTITY_3X4,
};

/// Flag in [`GpuSegment::face`]: the eye is inside the cluster (no entry face before the first
/// exit, and not a touch). Such a segment starts at `t_in = 0` and carries the *exit* triangle's
/// element (`rec`) and face (`face & !SEGMENT_EYE_INSIDE`), from which the marcher locates the
/// eye's element by walking back (the CPU path's `locate_origin`).
pub const SEGMENT_EYE_INSIDE: u32 = 1 << 31;

/// Stack entries of the shader's walk (`STACK` in `shaders/traverse_bvh.wgsl`).
pub const WALK_STACK: u32 = 64;

/// Why traversal failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TraverseError {
    /// A Vulkan call failed.
    #[error(transparent)]
    Vk(#[from] VkError),
    /// The shell's BVH is deeper than the shader's stack.
    #[error("cluster {cluster}: shell BVH depth {depth} exceeds the GPU walk's stack of {max}")]
    TooDeep {
        /// Cluster id.
        cluster: u32,
        /// Tree depth.
        depth: u32,
        /// Stack size.
        max: u32,
    },
    /// A buffer would exceed the device's `maxStorageBufferRange`.
    #[error("{what} needs {bytes} bytes, more than one binding may cover ({limit})")]
    TooLarge {
        /// Which buffer.
        what: &'static str,
        /// Its size.
        bytes: u64,
        /// The device limit.
        limit: u64,
    },
    /// Ray-tracing traces were skipped by the shader's argument guard (a bug: non-finite ray,
    /// tmin > tmax, ...).
    #[error("{count} ray-tracing traces were skipped by naga's traceRay argument guard")]
    SkippedTraces {
        /// How many.
        count: u32,
    },
}

/// Push constants of the traversal shaders (WGSL `TravParams`, 80 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct TravParams {
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// Rays (width · height).
    pub pixel_count: u32,
    /// This dispatch's cluster (index in the frame's list).
    pub cluster: u32,
    /// Clusters in the frame.
    pub n_clusters: u32,
    /// Bound on exits visited per ray and cluster.
    pub max_segments: u32,
    /// Bound on nodes popped per walk.
    pub max_iters: u32,
    /// Segments the output holds.
    pub capacity: u32,
    /// Eye relative to the cluster's origin.
    pub eye: [f32; 3],
    /// Absolute box padding against rounding of the f32 ray.
    pub ray_pad: f32,
    /// Nodes in the cluster's BVH.
    pub node_count: u32,
    /// Triangles.
    pub tri_count: u32,
    /// Options: `pad[0]` bit 2 [`TraverseParams::rewalk`]; bits 0 and 1 and `pad[1]` the RT
    /// pipeline's diagnostics.
    pub pad: [u32; 2],
    /// Slot order of the counts: 0 = (pixel, cluster), 1 = (cluster, pixel) (the device
    /// frame's: each cluster's segments contiguous).
    pub slot_layout: u32,
    /// First pixel of the traced rectangle: x in the low 16 bits, y in the high 16.
    pub rect_x0y0: u32,
    /// Width of the traced rectangle; 0 = every pixel.
    pub rect_width: u32,
    /// Height of the traced rectangle.
    pub rect_height: u32,
}
/// Bytes of [`TravParams`] (the push-constant block of the traversal shaders).
pub const TRAV_PARAMS_BYTES: usize = 80;
const _: () = assert!(size_of::<TravParams>() == TRAV_PARAMS_BYTES);
const _: () = assert!(core::mem::offset_of!(TravParams, eye) == 32);

/// One cluster's shell on the device: the flat BVH of [`GpuBvhLayout`].
pub struct GpuShell {
    nodes: Buffer,
    tris: Buffer,
    origin: [f64; 3],
    n_nodes: u32,
    n_tris: u32,
    /// Largest |coordinate| of a box corner (relative to the origin), for the ray padding.
    extent: f64,
    /// The cluster's id.
    pub cluster_id: u32,
    rt: OnceLock<RtShell>,
}

impl GpuShell {
    /// The flat layout of cluster `cluster`'s shell BVH `bvh` (built over the cluster's positions
    /// and `topo.shell`), f32 relative to `frame`'s origin (positions snapped by the frame).
    pub fn layout(
        bvh: &ShellBvh,
        cluster: &Cluster,
        topo: &Topology,
        frame: &GpuFrame,
    ) -> GpuBvhLayout {
        let rank = gid_ranks(&cluster.global_ids);
        let shell = &topo.shell;
        GpuBvhLayout::build(
            bvh,
            |j| corners(&cluster.positions, shell.tris[j as usize].v),
            frame.origin,
            |p| frame.to_gpu(p),
            |j| {
                let t = shell.tris[j as usize];
                TriAttrs {
                    gid_rank: t.v.map(|v| rank[v as usize]),
                    rec: t.rec,
                    face: shell.face[j as usize] as u32,
                }
            },
        )
    }

    /// Builds the layout and uploads it.
    pub fn upload(
        ctx: &Context,
        bvh: &ShellBvh,
        cluster: &Cluster,
        topo: &Topology,
        frame: &GpuFrame,
    ) -> Result<GpuShell, TraverseError> {
        GpuShell::from_layout(
            ctx,
            &GpuShell::layout(bvh, cluster, topo, frame),
            cluster.id,
        )
    }

    /// Uploads a layout.
    pub fn from_layout(
        ctx: &Context,
        layout: &GpuBvhLayout,
        cluster_id: u32,
    ) -> Result<GpuShell, TraverseError> {
        if layout.depth > WALK_STACK - 1 {
            return Err(TraverseError::TooDeep {
                cluster: cluster_id,
                depth: layout.depth,
                max: WALK_STACK - 1,
            });
        }
        let limit = ctx.features().max_storage_buffer_range;
        let tri_bytes = std::mem::size_of_val(layout.tris.as_slice()) as u64;
        if tri_bytes > limit {
            return Err(TraverseError::TooLarge {
                what: "shell triangles",
                bytes: tri_bytes,
                limit,
            });
        }
        let extent = layout
            .nodes
            .first()
            .map(|n| {
                n.lo.iter()
                    .chain(&n.hi)
                    .fold(0f64, |m, &x| m.max((x as f64).abs()))
            })
            .unwrap_or(0.0);
        // Zero-length buffers are padded by the context; keep one element so indices clamp.
        let nodes = if layout.nodes.is_empty() {
            ctx.alloc(32)?
        } else {
            ctx.upload(&layout.nodes)?
        };
        let tris = if layout.tris.is_empty() {
            ctx.alloc(64)?
        } else {
            ctx.upload(&layout.tris)?
        };
        Ok(GpuShell {
            nodes,
            tris,
            origin: layout.origin,
            n_nodes: layout.nodes.len() as u32,
            n_tris: layout.tris.len() as u32,
            extent,
            cluster_id,
            rt: OnceLock::new(),
        })
    }

    /// The triangle buffer (leaf order).
    pub(crate) fn tris(&self) -> &Buffer {
        &self.tris
    }

    /// The flat BVH node buffer.
    pub(crate) fn nodes(&self) -> &Buffer {
        &self.nodes
    }

    /// The acceleration structures, built on first use from the triangle buffer (build
    /// timings then, empty after).
    pub(crate) fn rt(&self, ctx: &Context) -> Result<(&RtShell, Timings), TraverseError> {
        if let Some(r) = self.rt.get() {
            return Ok((r, Timings::default()));
        }
        if !ctx.ray_tracing() {
            return Err(TraverseError::Vk(VkError::Unsupported {
                what: "ray-tracing traversal: the device has no ray tracing".into(),
            }));
        }
        // The triangles come back from the device buffer (leaf order) once, for the build:
        // no host copy is kept for a traversal that may never run.
        let mut tris: Vec<BvhTri> = ctx.download(&self.tris)?;
        tris.truncate(self.n_tris as usize);
        let (r, t) = RtShell::build(ctx, &tris)?;
        let _ = self.rt.set(r);
        Ok((self.rt.get().expect("just set"), t))
    }

    /// The push constants of one dispatch over this shell (cluster index `c` of `nc`).
    pub(crate) fn params(
        &self,
        rays: &Rays,
        c: u32,
        nc: u32,
        params: &TraverseParams,
        capacity: u32,
    ) -> TravParams {
        self.params_at(rays.eye, rays.width, rays.height, c, nc, params, capacity)
    }

    /// [`GpuShell::params`] for a frame of `width × height` rays from `eye` (world, f64).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn params_at(
        &self,
        eye: [f64; 3],
        width: u32,
        height: u32,
        c: u32,
        nc: u32,
        params: &TraverseParams,
        capacity: u32,
    ) -> TravParams {
        let eye = [
            eye[0] - self.origin[0],
            eye[1] - self.origin[1],
            eye[2] - self.origin[2],
        ];
        let far = eye.iter().fold(0f64, |m, x| m.max(x.abs()));
        TravParams {
            width,
            height,
            pixel_count: width * height,
            cluster: c,
            n_clusters: nc,
            max_segments: params.max_segments,
            max_iters: self.n_nodes.max(1),
            capacity,
            eye: eye.map(|x| x as f32),
            // f32 rounding of the eye and direction moves the ray by ~1e-7 of the distances
            // involved; pad boxes by ten times that.
            ray_pad: (1e-6 * (2.0 * far + 2.0 * self.extent)) as f32,
            node_count: self.n_nodes,
            tri_count: self.n_tris,
            pad: [if params.rewalk { TRAV_OPT_REWALK } else { 0 }, 0],
            slot_layout: 0,
            rect_x0y0: 0,
            rect_width: 0,
            rect_height: 0,
        }
    }

    /// Triangles in the shell.
    pub fn triangles(&self) -> u32 {
        self.n_tris
    }
}

/// What a traversal counted besides its segments ([`crate::traverse::Traverser::run_stats`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TraverseStats {
    /// Segments the traversal knows it lost: for the ray-tracing pipeline
    /// [`crate::traverse_rt::RtDiag::lost`] (exits dropped with no entry, searches that gave
    /// up, missed exits); 0 for the compute walk and ray queries, which count none (the compute
    /// walk drops only exits with no entry within 2.5e-7·t before them: sub-ε slivers).
    pub lost: u64,
    /// (pixel, cluster) slots where the write pass found a different number of segments than the
    /// count pass (their segments are shifted or dropped; 0 unless the two passes compute
    /// differently, see [`TRAVERSE_SPLIT_ENV`]). Compute walk and RT pipeline.
    pub pass_mismatches: u64,
}

/// Knobs of a traversal.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TraverseParams {
    /// Exit crossings visited per ray and cluster (the CPU path's `MAX_SEGMENTS_PER_CLUSTER`).
    pub max_segments: u32,
    /// The write pass walks every ray again instead of copying what the count pass kept (the
    /// traversal before the hit list; the same segments, for A/B runs:
    /// [`crate::options::TraversalOptions::rewalk`]).
    pub rewalk: bool,
}

impl Default for TraverseParams {
    fn default() -> Self {
        TraverseParams {
            max_segments: 100_000,
            rewalk: false,
        }
    }
}

/// `TravParams.pad[0]` bit: keep nothing in the count pass, walk again in the write pass
/// (`OPT_REWALK` in the shaders' prelude).
pub(crate) const TRAV_OPT_REWALK: u32 = crate::consts::diag::OPT_REWALK;

/// A cluster's acceleration structures.
pub(crate) struct RtShell {
    _blas: AccelerationStructure,
    pub(crate) tlas: AccelerationStructure,
}

impl RtShell {
    /// Builds the BLAS (leaf order) and the one-instance TLAS.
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
        Ok((RtShell { _blas: blas, tlas }, timings))
    }
}
