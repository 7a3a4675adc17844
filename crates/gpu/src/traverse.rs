//! GPU shell traversal (paper §III-B): per pixel ray and per cluster, the entry/exit segments the
//! CPU path (`shellmarch_render::frame::render_fragments`) finds, as a list of [`GpuSegment`]s.
//!
//! - **Compute-shader BVH walk** (`shaders/traverse_bvh.wgsl`, works on every device): one
//!   invocation per pixel ray, an ordered stack walk over the flat layout of
//!   [`shellmarch_shell_bvh::gpu`], for each exit crossing (t > t_prev, nearest first) a second
//!   walk for the farthest entry crossing in [t_prev, t_exit], then on past the exit. The crossing
//!   test is `shellmarch_march::crossing` ported to f32 (same tie rule, global-id ranks), so the
//!   GPU agrees with the marcher on rays through shell edges and vertices.
//! - **Two passes, one walk, no sort**: a count pass walks every ray, writes
//!   `counts[slot]` (slot = (pixel, cluster) or (cluster, pixel)) and keeps the ray's segments
//!   (up to `KEEP` = 8 per ray) in an unordered hit list; an exclusive scan
//!   ([`crate::Scanner`]) turns the counts into offsets, and a write pass copies each
//!   ray's kept segments to its offset, walking again only rays with more segments (or whose
//!   segments did not fit the hit list). The list is therefore sorted by (pixel, cluster, t_in)
//!   and deterministic. The per-pixel loop and both passes are `trace_pixel` / `pass_pixel` of
//!   `shaders/traverse_common.wgsl`, shared by the three traversals.
//! - **Rays** ([`Rays`], [`crate::rays`]): generated in the shaders from the camera's pinhole
//!   rule (`pixel_dir` in `shaders/shared.wgsl`, the marcher's too); per cluster the eye is taken
//!   relative to the cluster's GPU origin in f64 on the host, then rounded to f32.
//! - **Bounds**: segments per ray and cluster ([`TraverseParams::max_segments`]), nodes per walk
//!   (the node count: each node is pushed at most once per walk), stack depth 64 (checked on
//!   upload).
//! - **Choice** ([`choose`], [`choose_for`]): `ray_query` > `rt_pipeline` > `compute_bvh` among
//!   what the device exposes *and* this build implements, overridable by name
//!   ([`TraversalOptions::traversal`], from [`TRAVERSAL_ENV`] in the CLI), logged with its reason. All three are implemented (`rt_pipeline` in
//!   [`crate::traverse_rt`], `ray_query` in [`crate::traverse_rq`]), so lavapipe (both
//!   extensions) runs ray queries. `rt_pipeline` is preferred only on lavapipe
//!   ([`rt_pipeline_proven_on`]); on an NVIDIA H100/H200 (RT pipelines, no ray queries) it passes
//!   the GPU tests but its kernels take 5.6–16× the compute walk's and it runs outside the
//!   one-submission device frame, so `auto` gives the compute walk there and `rt_pipeline` only
//!   when asked for by name. `SHELLMARCH_TRAVERSAL=compute_bvh` forces the walk. [`Traverser::new`] follows
//!   the choice, [`Traverser::with`] takes one explicitly.
//! - **Limits**: one binding each for a cluster's triangles (64 B each), the per-pixel,
//!   per-cluster counts (4 B each) and the segment list (32 B each), so all must fit
//!   `maxStorageBufferRange` (128 MiB on lavapipe, 4 GiB on an H100); [`TraverseError::TooLarge`]
//!   says which did not.

use core::mem::size_of;

use crate::traverse_rt::RtPipelines;
use crate::{shaders, GpuSegment, Scanner};
use shellmarch_vk::{spirv_words, Buffer, Context, Dispatch, Features, Pipeline, Timings, VkError};

pub use crate::options::{TraversalOptions, TRAVERSAL_ENV, TRAVERSE_SPLIT_ENV};
pub use crate::rays::{RayCamera, Rays};
pub use crate::shell::{
    GpuShell, TravParams, TraverseError, TraverseParams, TraverseStats, SEGMENT_EYE_INSIDE,
    TRAV_PARAMS_BYTES, WALK_STACK,
};

/// Bindings of the compute walk (`shaders/traverse_bvh.wgsl`): nodes, triangles, camera,
/// counts, segments, totals, hit list, hit index.
pub(crate) const WALK_BINDINGS: usize = 8;
/// Words of the compute walk's totals: segments, pass mismatches, the hit-list cursor, spare.
pub(crate) const WALK_TOTAL_WORDS: u64 = 4;
/// Hit-list entries a traversal allocates for `pixels` rays when it cannot know the segment
/// count yet: four per pixel (all clusters together), at most `limit` bytes. Rays whose segments
/// do not fit are walked again by the write pass (slower, the same segments).
pub(crate) fn hit_capacity(pixels: u64, limit: u64) -> u64 {
    (4 * pixels)
        .min(limit / size_of::<GpuSegment>() as u64)
        .max(1)
}

const WG: u32 = 64;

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
    /// The traversal [`choose`] picks for this device and `opts` (a traversal asked for by
    /// name), without logging (the renderer logs [`choose_for`]).
    pub fn new(ctx: &Context, opts: &TraversalOptions) -> Result<Traverser, TraverseError> {
        let mut t = choose(ctx.features(), opts.traversal.as_deref()).traversal;
        if t == Traversal::RayQuery && !ctx.ray_query() {
            // Extensions listed but a required feature (e.g. rayQuery) missing.
            t = Traversal::RtPipeline;
        }
        if t == Traversal::RtPipeline && !ctx.ray_tracing() {
            // Extensions listed but a required feature (e.g. buffer device address) missing.
            t = Traversal::ComputeBvh;
        }
        Traverser::with_options(ctx, t, opts)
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

    /// A given traversal with the default options; one this build or device cannot run is an
    /// error.
    pub fn with(ctx: &Context, traversal: Traversal) -> Result<Traverser, TraverseError> {
        Traverser::with_options(ctx, traversal, &TraversalOptions::default())
    }

    /// A given traversal, run as `opts` says ([`TraversalOptions::split_passes`],
    /// [`TraversalOptions::rt_uncull`]; its `traversal` name is not looked at here).
    pub fn with_options(
        ctx: &Context,
        traversal: Traversal,
        opts: &TraversalOptions,
    ) -> Result<Traverser, TraverseError> {
        if let Some(what) = Traverser::unavailable(ctx, traversal) {
            return Err(TraverseError::Vk(VkError::Unsupported { what }));
        }
        let words = spirv_words(shaders::TRAVERSE_BVH);
        let push = size_of::<TravParams>() as u32;
        let split = opts.split_passes;
        Ok(Traverser {
            count: std::sync::Arc::new(ctx.compute_pipeline(
                &words,
                pass_entry("count_segments", split),
                WALK_BINDINGS,
                push,
            )?),
            write: std::sync::Arc::new(ctx.compute_pipeline(
                &words,
                pass_entry("write_segments", split),
                WALK_BINDINGS,
                push,
            )?),
            scanner: Scanner::new(ctx)?,
            rt: match traversal {
                Traversal::RtPipeline => Some(RtPipelines::new(ctx, opts)?),
                Traversal::RayQuery => Some(RtPipelines::new_ray_query(ctx, opts)?),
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
        if pixels == 0 || shells.iter().all(|s| s.triangles() == 0) {
            return Ok((Vec::new(), timings, TraverseStats::default()));
        }
        let limit = ctx.features().max_storage_buffer_range;
        let slots = pixels * nc + 1;
        if slots * 4 > limit || slots > u32::MAX as u64 {
            return Err(TraverseError::TooLarge {
                what: "per-pixel, per-cluster segment counts",
                bytes: slots * 4,
                limit,
            });
        }
        let camera = ctx.upload(&[rays.camera][..])?;
        let counts = ctx.alloc(slots * 4)?;
        // traverse_bvh.wgsl's totals: segments (count pass), slots where the write pass found
        // another number of segments than the count pass, the hit-list cursor.
        let total = ctx.alloc(4 * WALK_TOTAL_WORDS)?;
        let hits = ctx.alloc(hit_capacity(pixels, limit) * size_of::<GpuSegment>() as u64)?;
        let hit_at = ctx.alloc(slots * 4)?;
        let none = ctx.alloc(size_of::<GpuSegment>() as u64)?;
        let groups = ctx.groups_for(pixels, WG);
        let push = |c: usize, capacity: u32| -> [u8; TRAV_PARAMS_BYTES] {
            bytemuck::cast(shells[c].params(rays, c as u32, nc as u32, params, capacity))
        };
        let active: Vec<usize> = (0..shells.len())
            .filter(|&c| shells[c].triangles() > 0)
            .collect();
        let count_push: Vec<[u8; TRAV_PARAMS_BYTES]> = active.iter().map(|&c| push(c, 0)).collect();
        let bufs: Vec<[&Buffer; WALK_BINDINGS]> = active
            .iter()
            .map(|&c| {
                [
                    shells[c].nodes(),
                    shells[c].tris(),
                    &camera,
                    &counts,
                    &none,
                    &total,
                    &hits,
                    &hit_at,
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
        let bufs: Vec<[&Buffer; WALK_BINDINGS]> = active
            .iter()
            .map(|&c| {
                [
                    shells[c].nodes(),
                    shells[c].tris(),
                    &camera,
                    &counts,
                    &segs,
                    &total,
                    &hits,
                    &hit_at,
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

/// The entry point of pass `split` (`count_segments`, `write_segments`, `count_rg`,
/// `write_rg`): its own with `split_passes`, else the one both passes share.
pub(crate) fn pass_entry(split: &'static str, split_passes: bool) -> &'static str {
    if split_passes {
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
/// one by name and is honoured when possible. Pure: [`choose_for`] adds the log line.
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
            // Preferred on lavapipe only, where it is proven exact (and CI exercises it). On
            // NVIDIA it passes the GPU tests but is slower than the compute walk and outside the
            // one-submission device frame (docs/performance.md). Still available by name.
            notes.push(format!(
                "rt_pipeline not chosen on {}: rt_pipeline is slower than the compute walk on \
                 NVIDIA (its traversal kernels 5.6-16x the walk's on an H200) and runs outside \
                 the device frame, see docs/performance.md",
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

/// Whether [`choose`] may prefer the ray-tracing-pipeline traversal on this kind of device
/// without being asked: lavapipe only (proven exact there). On NVIDIA it is exact in the GPU
/// tests but slower than the compute walk (docs/performance.md).
pub fn rt_pipeline_proven_on(f: &Features) -> bool {
    let lavapipe = |s: &str| {
        let s = s.to_ascii_lowercase();
        s.contains("llvmpipe") || s.contains("lavapipe")
    };
    lavapipe(&f.device_name) || lavapipe(&f.driver_name)
}

/// [`choose`] with the traversal `opts` asks for by name, logged at info level.
pub fn choose_for(ctx: &Context, opts: &TraversalOptions) -> TraversalChoice {
    let c = choose(ctx.features(), opts.traversal.as_deref());
    tracing::info!(traversal = c.traversal.name(), reason = %c.reason, "shellmarch-gpu: shell traversal");
    c
}

/// One-shot traversal with the probe's choice ([`Traverser::new`], default options): builds the
/// pipelines, runs [`Traverser::run`].
pub fn traverse(
    ctx: &Context,
    shells: &[GpuShell],
    rays: &Rays,
) -> Result<(Vec<GpuSegment>, Timings), TraverseError> {
    Traverser::new(ctx, &TraversalOptions::default())?.run(
        ctx,
        shells,
        rays,
        &TraverseParams::default(),
    )
}
