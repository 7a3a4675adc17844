//! GPU shell traversal (paper §III-B): per pixel ray and per cluster, the entry/exit segments the
//! CPU path (`shellmarch_render::frame::render_fragments`) finds, as a list of [`GpuSegment`]s.
//!
//! - **Compute-shader BVH walk** (`shaders/traverse_bvh.wgsl`, works on every device): one
//!   invocation per pixel ray, an ordered stack walk over the flat layout of
//!   [`shellmarch_shell_bvh::gpu`], for each exit crossing (t > t_prev, nearest first) a second
//!   walk for the farthest entry crossing in [t_prev, t_exit], then on past the exit. The crossing
//!   test is `shellmarch_march::crossing` ported to f32 (same tie rule, global-id ranks), so the
//!   GPU agrees with the marcher on rays through shell edges and vertices.
//! - **Two passes, no sort**: a count pass writes `counts[pixel · n_clusters + cluster]`, an
//!   exclusive scan ([`crate::Scanner`]) turns them into offsets, and a write pass (the
//!   same walk again) stores each ray's segments at its offset in increasing t. The list is
//!   therefore sorted by (pixel, cluster, t_in) and deterministic.
//! - **Rays**: the host uploads one f32 direction per pixel ([`Rays::from_fn`], e.g. with
//!   `RayGen::dir` of the CPU camera), so the GPU rays are the CPU rays rounded to f32, not a
//!   reimplementation. Per cluster the eye is taken relative to the cluster's GPU origin in f64 on
//!   the host, then rounded to f32.
//! - **Bounds**: segments per ray and cluster ([`TraverseParams::max_segments`]), nodes per walk
//!   (the node count: each node is pushed at most once per walk), stack depth 64 (checked on
//!   upload).
//! - **Choice** ([`choose`], [`choose_for`]): `ray_query` > `rt_pipeline` > `compute_bvh` among
//!   what the device exposes *and* this build implements, overridable with
//!   [`TRAVERSAL_ENV`], logged with its reason. All three are implemented (`rt_pipeline` in
//!   [`crate::traverse_rt`], `ray_query` in [`crate::traverse_rq`]), so lavapipe (both
//!   extensions) runs ray queries. `rt_pipeline` is preferred only where it has passed the
//!   exactness checks ([`rt_pipeline_proven_on`]: lavapipe); elsewhere, e.g. an NVIDIA H100 (RT
//!   pipelines, no ray queries), `auto` gives the compute walk and `rt_pipeline` only when asked
//!   for by name. `SHELLMARCH_TRAVERSAL=compute_bvh` forces the walk. [`Traverser::new`] follows
//!   the choice, [`Traverser::with`] takes one explicitly.
//! - **Limits**: one binding each for a cluster's triangles (64 B each), the per-pixel,
//!   per-cluster counts (4 B each) and the segment list (32 B each), so all must fit
//!   `maxStorageBufferRange` (128 MiB on lavapipe, 4 GiB on an H100); [`TraverseError::TooLarge`]
//!   says which did not.

use bytemuck::{Pod, Zeroable};
use core::mem::size_of;
use std::sync::OnceLock;

use crate::traverse_rt::{RtPipelines, RtShell};
use crate::{shaders, GpuSegment, Scanner};
use shellmarch_mesh::{Cluster, GpuFrame};
use shellmarch_shell_bvh::gpu::{gid_ranks, BvhTri, GpuBvhLayout, TriAttrs};
use shellmarch_shell_bvh::ShellBvh;
use shellmarch_topology::Topology;
use shellmarch_vk::{spirv_words, Buffer, Context, Dispatch, Features, Pipeline, Timings, VkError};

/// Flag in [`GpuSegment::face`]: the eye is inside the cluster (no entry face before the first
/// exit, and not a touch). Such a segment starts at `t_in = 0` and carries the *exit* triangle's
/// element (`rec`) and face (`face & !SEGMENT_EYE_INSIDE`), from which the marcher locates the
/// eye's element by walking back (the CPU path's `locate_origin`).
pub const SEGMENT_EYE_INSIDE: u32 = crate::consts::EYE_INSIDE;

/// Stack entries of the shader's walk (`STACK` in `shaders/traverse_bvh.wgsl`).
pub const WALK_STACK: u32 = 64;
const WG: u32 = 64;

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
    /// Padding (the RT pipeline's diagnostics use it).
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
    /// Host copy of the triangles (leaf order) where the device can ray trace, for the
    /// acceleration structures built on the first ray-tracing traversal.
    host_tris: Option<Vec<BvhTri>>,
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
            host_tris: ctx.ray_tracing().then(|| layout.tris.clone()),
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

    /// The acceleration structures, built on first use (build timings then, empty after).
    pub(crate) fn rt(&self, ctx: &Context) -> Result<(&RtShell, Timings), TraverseError> {
        if let Some(r) = self.rt.get() {
            return Ok((r, Timings::default()));
        }
        let tris = self.host_tris.as_ref().ok_or_else(|| {
            TraverseError::Vk(VkError::Unsupported {
                what:
                    "ray-tracing traversal: the shell was uploaded to a device without ray tracing"
                        .into(),
            })
        })?;
        let (r, t) = RtShell::build(ctx, tris)?;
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
            pad: [0; 2],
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

/// The primary rays of a frame: one eye, one unit direction per pixel (f32, row-major).
#[derive(Clone, Debug, PartialEq)]
pub struct Rays {
    /// World position of the eye (f64).
    pub eye: [f64; 3],
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// `3 · width · height` direction components, pixel `y · width + x` at `3 · pixel`.
    pub dirs: Vec<f32>,
}

impl Rays {
    /// Rays from `eye` with direction `dir(x, y)` (unit, f64), e.g. `|x, y| raygen.dir(x, y)`.
    pub fn from_fn(
        eye: [f64; 3],
        width: u32,
        height: u32,
        dir: impl Fn(u32, u32) -> [f64; 3],
    ) -> Rays {
        let mut dirs = Vec::with_capacity(3 * width as usize * height as usize);
        for y in 0..height {
            for x in 0..width {
                let d = dir(x, y);
                dirs.extend([d[0] as f32, d[1] as f32, d[2] as f32]);
            }
        }
        Rays {
            eye,
            width,
            height,
            dirs,
        }
    }

    /// Number of rays.
    pub fn len(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// Whether there are no rays.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// What a traversal counted besides its segments ([`Traverser::run_stats`]).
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
}

impl Default for TraverseParams {
    fn default() -> Self {
        TraverseParams {
            max_segments: 100_000,
        }
    }
}

/// The traversal pipelines, made once per context: the compute walk always, the ray-tracing
/// pipelines when the traversal is [`Traversal::RtPipeline`], the ray-query compute pipelines
/// when it is [`Traversal::RayQuery`].
pub struct Traverser {
    count: std::sync::Arc<Pipeline>,
    write: std::sync::Arc<Pipeline>,
    scanner: Scanner,
    rt: Option<RtPipelines>,
    traversal: Traversal,
}

impl Traverser {
    /// The traversal [`choose`] picks for this device (and [`TRAVERSAL_ENV`]), without logging
    /// (the renderer logs [`choose_for`]).
    pub fn new(ctx: &Context) -> Result<Traverser, TraverseError> {
        let wanted = std::env::var(TRAVERSAL_ENV).ok();
        let mut t = choose(ctx.features(), wanted.as_deref()).traversal;
        if t == Traversal::RayQuery && !ctx.ray_query() {
            // Extensions listed but a required feature (e.g. rayQuery) missing.
            t = Traversal::RtPipeline;
        }
        if t == Traversal::RtPipeline && !ctx.ray_tracing() {
            // Extensions listed but a required feature (e.g. buffer device address) missing.
            t = Traversal::ComputeBvh;
        }
        Traverser::with(ctx, t)
    }

    /// Why `traversal` cannot run on this context (`None` if it can): names the device and the
    /// missing extension or feature.
    pub fn unavailable(ctx: &Context, traversal: Traversal) -> Option<String> {
        unavailable_on(
            ctx.features(),
            ctx.ray_tracing(),
            ctx.ray_query(),
            traversal,
        )
    }

    /// A given traversal; one this build or device cannot run is an error.
    pub fn with(ctx: &Context, traversal: Traversal) -> Result<Traverser, TraverseError> {
        if let Some(what) = Traverser::unavailable(ctx, traversal) {
            return Err(TraverseError::Vk(VkError::Unsupported { what }));
        }
        let words = spirv_words(shaders::TRAVERSE_BVH);
        let push = size_of::<TravParams>() as u32;
        Ok(Traverser {
            count: std::sync::Arc::new(ctx.compute_pipeline(
                &words,
                split_entry("count_segments"),
                6,
                push,
            )?),
            write: std::sync::Arc::new(ctx.compute_pipeline(
                &words,
                split_entry("write_segments"),
                6,
                push,
            )?),
            scanner: Scanner::new(ctx)?,
            rt: match traversal {
                Traversal::RtPipeline => Some(RtPipelines::new(ctx)?),
                Traversal::RayQuery => Some(RtPipelines::new_ray_query(ctx)?),
                Traversal::ComputeBvh => None,
            },
            traversal,
        })
    }

    /// The compute walk's count and write pipelines (shared with
    /// [`crate::frame::DeviceFrame`]: built once).
    pub fn walk_pipelines(&self) -> (std::sync::Arc<Pipeline>, std::sync::Arc<Pipeline>) {
        (self.count.clone(), self.write.clone())
    }

    /// The traversal [`Traverser::run`] uses.
    pub fn traversal(&self) -> Traversal {
        self.traversal
    }

    /// [`Traverser::run`] plus what the traversal counted ([`TraverseStats`]: segments the
    /// ray-tracing pipeline knows it lost, slots where the count and write passes disagreed).
    pub fn run_stats(
        &self,
        ctx: &Context,
        shells: &[GpuShell],
        rays: &Rays,
        params: &TraverseParams,
    ) -> Result<(Vec<GpuSegment>, Timings, TraverseStats), TraverseError> {
        if let Some(rt) = &self.rt {
            return rt.run_stats(ctx, &self.scanner, shells, rays, params);
        }
        self.walk(ctx, shells, rays, params)
    }

    /// Traverses `rays` through every shell; segments sorted by (pixel, cluster, t_in), where
    /// `cluster` is the index in `shells`. Timings under `traverse.count`, `scan.*`,
    /// `traverse.write` (compute walk), `rt.build_*`, `rt.count`, `scan.*`, `rt.write` (ray
    /// tracing) or `rt.build_*`, `rq.count`, `scan.*`, `rq.write` (ray queries).
    pub fn run(
        &self,
        ctx: &Context,
        shells: &[GpuShell],
        rays: &Rays,
        params: &TraverseParams,
    ) -> Result<(Vec<GpuSegment>, Timings), TraverseError> {
        let (s, t, _) = self.run_stats(ctx, shells, rays, params)?;
        Ok((s, t))
    }

    /// The compute walk.
    fn walk(
        &self,
        ctx: &Context,
        shells: &[GpuShell],
        rays: &Rays,
        params: &TraverseParams,
    ) -> Result<(Vec<GpuSegment>, Timings, TraverseStats), TraverseError> {
        let mut timings = Timings::default();
        let pixels = rays.len() as u64;
        let nc = shells.len() as u64;
        if pixels == 0 || shells.iter().all(|s| s.n_tris == 0) {
            return Ok((Vec::new(), timings, TraverseStats::default()));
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
        let dirs = ctx.upload(&rays.dirs)?;
        let counts = ctx.alloc(slots * 4)?;
        // total[0]: segments (count pass); total[1]: slots where the write pass found another
        // number of segments than the count pass.
        let total = ctx.alloc(8)?;
        let none = ctx.alloc(size_of::<GpuSegment>() as u64)?;
        let groups = ctx.groups_for(pixels, WG);
        let push = |c: usize, capacity: u32| -> [u8; TRAV_PARAMS_BYTES] {
            bytemuck::cast(shells[c].params(rays, c as u32, nc as u32, params, capacity))
        };
        let active: Vec<usize> = (0..shells.len())
            .filter(|&c| shells[c].n_tris > 0)
            .collect();
        let count_push: Vec<[u8; TRAV_PARAMS_BYTES]> = active.iter().map(|&c| push(c, 0)).collect();
        let bufs: Vec<[&Buffer; 6]> = active
            .iter()
            .map(|&c| {
                [
                    &shells[c].nodes,
                    &shells[c].tris,
                    &dirs,
                    &counts,
                    &none,
                    &total,
                ]
            })
            .collect();
        let ds: Vec<Dispatch> = (0..active.len())
            .map(|k| Dispatch {
                pipeline: &self.count,
                buffers: &bufs[k],
                push_constants: &count_push[k],
                groups,
                label: "traverse.count",
            })
            .collect();
        ctx.dispatch_many(&ds)?.iter().for_each(|t| timings.add(t));
        let n = ctx.download::<u32>(&total)?[0] as u64;
        if n == 0 {
            return Ok((Vec::new(), timings, TraverseStats::default()));
        }
        let seg_bytes = n * size_of::<GpuSegment>() as u64;
        if seg_bytes > limit {
            return Err(TraverseError::TooLarge {
                what: "segment list",
                bytes: seg_bytes,
                limit,
            });
        }
        self.scanner
            .scan_in_place(ctx, &counts, slots)?
            .iter()
            .for_each(|t| timings.add(t));
        let segs = ctx.alloc(seg_bytes)?;
        let write_push: Vec<[u8; TRAV_PARAMS_BYTES]> =
            active.iter().map(|&c| push(c, n as u32)).collect();
        let bufs: Vec<[&Buffer; 6]> = active
            .iter()
            .map(|&c| {
                [
                    &shells[c].nodes,
                    &shells[c].tris,
                    &dirs,
                    &counts,
                    &segs,
                    &total,
                ]
            })
            .collect();
        let ds: Vec<Dispatch> = (0..active.len())
            .map(|k| Dispatch {
                pipeline: &self.write,
                buffers: &bufs[k],
                push_constants: &write_push[k],
                groups,
                label: "traverse.write",
            })
            .collect();
        ctx.dispatch_many(&ds)?.iter().for_each(|t| timings.add(t));
        let mut out: Vec<GpuSegment> = ctx.download(&segs)?;
        out.truncate(n as usize);
        let stats = TraverseStats {
            lost: 0,
            pass_mismatches: ctx.download::<u32>(&total)?[1] as u64,
        };
        warn_pass_mismatches("compute walk", &stats);
        Ok((out, timings, stats))
    }
}

/// Set (to 1) to run the traversals' count and write passes through their two separate entry
/// points (`count_segments` / `write_segments`, `count_rg` / `write_rg`) instead of the one
/// entry point both share by default, for A/B runs on a device whose compiler may round the
/// two differently.
pub const TRAVERSE_SPLIT_ENV: &str = "SHELLMARCH_TRAVERSE_SPLIT";

/// `split` (a pass's own entry point) under [`TRAVERSE_SPLIT_ENV`], else the shared one.
pub(crate) fn split_entry(split: &'static str) -> &'static str {
    if std::env::var(TRAVERSE_SPLIT_ENV).is_ok_and(|v| v == "1") {
        return split;
    }
    match split {
        "count_segments" | "write_segments" => "traverse_segments",
        "count_rg" | "write_rg" => "traverse_rg",
        other => other,
    }
}

/// Logs count/write pass disagreements (their segments are shifted or dropped).
pub(crate) fn warn_pass_mismatches(what: &str, s: &TraverseStats) {
    if s.pass_mismatches > 0 {
        tracing::warn!(
            slots = s.pass_mismatches,
            "shellmarch-gpu: {what}: the write pass found other segments than the count pass"
        );
    }
}

/// The ways shell traversal can run on a device, best first.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Traversal {
    /// Ray queries in a compute shader over BLAS/TLAS (`VK_KHR_ray_query`; lavapipe yes, H100 no).
    RayQuery,
    /// A ray-tracing pipeline (raygen doing the exit/entry scheme) over BLAS/TLAS
    /// (`VK_KHR_ray_tracing_pipeline`; lavapipe and H100).
    RtPipeline,
    /// The compute-shader BVH walk of this module: every device.
    ComputeBvh,
}

impl Traversal {
    /// Name in logs, reports and `SHELLMARCH_TRAVERSAL`.
    pub fn name(self) -> &'static str {
        match self {
            Traversal::RayQuery => "ray_query",
            Traversal::RtPipeline => "rt_pipeline",
            Traversal::ComputeBvh => "compute_bvh",
        }
    }

    /// Whether this build can run it.
    pub fn implemented(self) -> bool {
        true
    }

    /// What the device must expose for it.
    pub fn supported_by(self, f: &Features) -> bool {
        match self {
            Traversal::RayQuery => f.ray_query && f.acceleration_structure,
            Traversal::RtPipeline => f.ray_tracing_pipeline && f.acceleration_structure,
            Traversal::ComputeBvh => true,
        }
    }
}

/// Why `traversal` cannot run on a device with features `f`, where ray tracing / ray queries
/// could (`ray_tracing`, `ray_query`: what the context enabled) or could not be enabled; `None`
/// if it can. The message names the device and the missing extension or feature.
pub fn unavailable_on(
    f: &Features,
    ray_tracing: bool,
    ray_query: bool,
    traversal: Traversal,
) -> Option<String> {
    let missing = match traversal {
        Traversal::ComputeBvh => return None,
        Traversal::RayQuery if !f.ray_query => "the device does not expose VK_KHR_ray_query",
        Traversal::RayQuery | Traversal::RtPipeline if !f.acceleration_structure => {
            "the device does not expose VK_KHR_acceleration_structure"
        }
        Traversal::RtPipeline if !f.ray_tracing_pipeline => {
            "the device does not expose VK_KHR_ray_tracing_pipeline"
        }
        Traversal::RtPipeline if !ray_tracing => {
            "ray tracing could not be enabled (VK_KHR_deferred_host_operations, bufferDeviceAddress or the accelerationStructure/rayTracingPipeline features missing)"
        }
        Traversal::RayQuery if !ray_query => {
            "ray queries could not be enabled (the rayQuery feature, VK_KHR_ray_tracing_pipeline, VK_KHR_deferred_host_operations or bufferDeviceAddress missing)"
        }
        _ if !traversal.implemented() => "not implemented in this build",
        _ => return None,
    };
    Some(format!(
        "traversal {} on {}: {missing}",
        traversal.name(),
        f.device_name
    ))
}

/// Environment variable naming a traversal (`ray_query`, `rt_pipeline`, `compute_bvh`) to use
/// instead of the probe-based choice, if the device and this build can run it.
pub const TRAVERSAL_ENV: &str = "SHELLMARCH_TRAVERSAL";

/// The traversal chosen for a device and why.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TraversalChoice {
    /// The choice.
    pub traversal: Traversal,
    /// One line: what the device has, what was skipped and why.
    pub reason: String,
}

/// Picks the best traversal the device exposes and this build implements, in the order
/// `ray_query` > `rt_pipeline` > `compute_bvh`; `wanted` (e.g. from [`TRAVERSAL_ENV`]) asks for
/// one by name and is honoured when possible. Pure: [`choose_for`] adds the environment and the
/// log line.
pub fn choose(f: &Features, wanted: Option<&str>) -> TraversalChoice {
    let order = [
        Traversal::RayQuery,
        Traversal::RtPipeline,
        Traversal::ComputeBvh,
    ];
    let mut notes = Vec::new();
    if let Some(w) = wanted {
        match order.iter().find(|t| t.name() == w) {
            Some(&t) if t.supported_by(f) && t.implemented() => {
                return TraversalChoice {
                    traversal: t,
                    reason: format!("{w} requested by {TRAVERSAL_ENV}"),
                };
            }
            Some(&t) if !t.supported_by(f) => {
                notes.push(format!("{TRAVERSAL_ENV}={w} ignored: the device lacks it"))
            }
            Some(_) => notes.push(format!(
                "{TRAVERSAL_ENV}={w} ignored: not implemented in this build"
            )),
            None => notes.push(format!("{TRAVERSAL_ENV}={w} ignored: unknown traversal")),
        }
    }
    for t in order {
        if !t.supported_by(f) {
            notes.push(format!("no {}", t.name()));
            continue;
        }
        if t == Traversal::RtPipeline && !rt_pipeline_proven_on(f) {
            // Proven on lavapipe only: on an H100 it lost/shortened segments (path_length_offset.rs,
            // crates/gpu/tests/rt_pipeline_nvidia.rs). Still available by TRAVERSAL_ENV.
            notes.push(format!(
                "rt_pipeline not chosen on {}: rt_pipeline failed the path-length check on NVIDIA, \
                 see docs/performance.md",
                f.device_name
            ));
            continue;
        }
        if !t.implemented() {
            notes.push(format!("{} exposed but not implemented yet", t.name()));
            continue;
        }
        let mut reason = format!("{} on {}", t.name(), f.device_name);
        if !notes.is_empty() {
            reason = format!("{reason} ({})", notes.join("; "));
        }
        return TraversalChoice {
            traversal: t,
            reason,
        };
    }
    unreachable!("compute_bvh is always supported and implemented")
}

/// Whether the ray-tracing-pipeline traversal has passed the exactness checks on this kind of
/// device (lavapipe only so far), so that [`choose`] may prefer it without being asked.
pub fn rt_pipeline_proven_on(f: &Features) -> bool {
    let lavapipe = |s: &str| {
        let s = s.to_ascii_lowercase();
        s.contains("llvmpipe") || s.contains("lavapipe")
    };
    lavapipe(&f.device_name) || lavapipe(&f.driver_name)
}

/// [`choose`] with [`TRAVERSAL_ENV`], logged at info level.
pub fn choose_for(ctx: &Context) -> TraversalChoice {
    let wanted = std::env::var(TRAVERSAL_ENV).ok();
    let c = choose(ctx.features(), wanted.as_deref());
    tracing::info!(traversal = c.traversal.name(), reason = %c.reason, "shellmarch-gpu: shell traversal");
    c
}

/// One-shot traversal with the chosen traversal ([`Traverser::new`]): builds the pipelines, runs
/// [`Traverser::run`].
pub fn traverse(
    ctx: &Context,
    shells: &[GpuShell],
    rays: &Rays,
) -> Result<(Vec<GpuSegment>, Timings), TraverseError> {
    Traverser::new(ctx)?.run(ctx, shells, rays, &TraverseParams::default())
}
