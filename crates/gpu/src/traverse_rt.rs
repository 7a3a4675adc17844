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
//! - **Stages**: one ray-generation shader for both passes (`traverse_rg`; `count_rg` and
//!   `write_rg` for A/B runs), running `trace_pixel` / `pass_pixel` of
//!   `shaders/traverse_common.wgsl`, one miss, one closest hit (records `primitive_index` and the hit distance); geometry is opaque.
//!   The raygen confirms every hardware hit with the compute walk's exact BVH walk
//!   (`exact_walk`, over the flat layout bound at binding 2) between the search's start and the
//!   hit plus slack, so the crossing it stands for is decided by the exact test on whichever
//!   triangle owns it; a hit with no exact crossing there is skipped. (Until then the hit was
//!   re-decided on its edge neighbours and vertex fans and otherwise taken at its plane t: on the
//!   10 M-element lander that lost segments of 0.06–2.5 and cut one short by 0.8, on lavapipe
//!   as on the H100.) Ray queries (`traverse_rq.wgsl`) confirm their candidates the same way;
//!   the exact walk is `exact_walk` in `shaders/traverse_common.wgsl`, shared by all three.
//! - **Passes**: count (ray tracing) → [`Scanner`] (compute) → write (ray tracing), timings
//!   under `rt.count`, `scan.*`, `rt.write` (and `rt.build_blas` / `rt.build_tlas` once per
//!   shell, host time).

use core::mem::size_of;

use crate::{shaders, GpuSegment, Scanner};
use shellmarch_vk::{spirv_words, Buffer, Context, RtPipeline, RtShaders, Timings, Trace};

use crate::options::TraversalOptions;
use crate::rays::Rays;
use crate::shell::{
    GpuShell, RtShell, TravParams, TraverseError, TraverseParams, TraverseStats, TRAV_PARAMS_BYTES,
};

/// Bindings after the TLAS of `shaders/traverse_rt.wgsl` and `shaders/traverse_rq.wgsl`:
/// triangles, nodes, camera, counts, segments, totals, hit list, hit index.
pub(crate) const RT_BINDINGS: usize = 8;

/// Hardware hits one search may skip before giving up (each skip passes one hit: the previous
/// exit found again, or a graze the exact test rejects).
pub const RT_MAX_SKIPS: u32 = 32;

/// First word of the per-(pixel, cluster) diagnostic flags in the `total` buffer (words 2..16
/// are event counters, see [`RtDiag`]).
const DIAG_BASE: u64 = crate::consts::diag::BASE as u64;

/// Diagnostics of one ray-tracing-pipeline traversal, counted by `shaders/traverse_rt.wgsl` in
/// the count pass (each event once). `exit_gave_up`, `entry_gave_up`, `dropped_exits` and
/// `dropped_first_exits` are segments (or whole rest-of-ray lists) the traversal lost; the rest
/// explain how hardware hits were handled. All zero for ray queries (traverse_rq.wgsl has no
/// counters).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RtDiag {
    /// Exit searches that ended at `max_iters` skips (the rest of that (pixel, cluster) is lost).
    pub exit_gave_up: u32,
    /// Entry searches that ended at `max_iters` skips.
    pub entry_gave_up: u32,
    /// Exits after the first with no entry since the previous exit: dropped.
    pub dropped_exits: u32,
    /// First exits with no entry, no touch, and the eye not inside: dropped.
    pub dropped_first_exits: u32,
    /// Entries the hardware search missed and the exact walk over the whole window found.
    pub fan_rescues: u32,
    /// Skips (tmin = next_up(t)) after which the hardware reported the same primitive again.
    pub same_again: u32,
    /// Skips after which the hardware reported a hit with t below the new tmin.
    pub below_tmin: u32,
    /// Exit searches that skipped at least one hit and then missed.
    pub skipped_to_miss: u32,
    /// First exits taken as "eye inside".
    pub eye_inside: u32,
    /// Searches whose hardware hits were all skipped, one away from the window's start, answered
    /// by the exact walk over the whole window (a grazing crossing whose hardware t lies farther
    /// than the slack from the exact one).
    pub wide_rescues: u32,
    /// Slots where the write pass found a different number of segments than the count pass
    /// (RT pipeline; see `crate::traverse::TraverseStats::pass_mismatches`).
    pub pass_mismatches: u32,
    /// With a log pixel: every hardware trace and search result of that pixel's count pass.
    pub log: Vec<RtLogEntry>,
    /// Per (pixel, cluster) slot (`pixel * n_clusters + cluster`): OR of `1 << event`, events
    /// numbered as [`RtDiag::EVENTS`] (0 = exit_gave_up ... 10 = wide_rescue; 4 is unused since
    /// hardware hits are only hints).
    pub flags: Vec<u32>,
}

/// One entry of the count pass's trace log of one pixel (`shaders/traverse_rt.wgsl`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RtLogEntry {
    /// Cluster (dispatch).
    pub cluster: u32,
    /// 1 exit trace, 2 entry trace (t, prim, kind: the hardware hit, prim u32::MAX on a miss);
    /// 17 exit result, 18 entry result (tmin, tmax = the search's t_lo, t_hi; t, prim = the
    /// accepted crossing and triangle, u32::MAX for none).
    pub code: u32,
    /// Trace tmin (ray of the trace: forward from the eye for exits, backward for entries).
    pub tmin: f32,
    /// Trace tmax.
    pub tmax: f32,
    /// Hit t (trace) or accepted t (result).
    pub t: f32,
    /// Primitive (leaf-order triangle).
    pub prim: u32,
    /// hit_kind (0xFE front, 0xFF back).
    pub kind: u32,
    /// Iteration of the search.
    pub it: u32,
}

/// Capacity of the trace log (entries; LOG_CAP in the shader's prelude).
const LOG_CAP: u64 = crate::consts::diag::LOG_CAP as u64;

impl RtDiag {
    /// Names of the flag bits, bit 0 first (bit 4, "accepted as is", is no longer raised).
    pub const EVENTS: [&'static str; 11] = crate::consts::diag::EVENTS;

    fn from_total(total: &[u32], slots: usize) -> RtDiag {
        let c = |k: usize| total.get(2 + k).copied().unwrap_or(0);
        let base = DIAG_BASE as usize;
        let lb = base + slots + 1;
        let n_log = total.get(lb).map_or(0, |&n| n.min(LOG_CAP as u32)) as usize;
        let log = (0..n_log)
            .filter_map(|k| total.get(lb + 1 + 8 * k..lb + 9 + 8 * k))
            .map(|w| RtLogEntry {
                cluster: w[0],
                code: w[1],
                tmin: f32::from_bits(w[2]),
                tmax: f32::from_bits(w[3]),
                t: f32::from_bits(w[4]),
                prim: w[5],
                kind: w[6],
                it: w[7],
            })
            .collect();
        RtDiag {
            exit_gave_up: c(0),
            entry_gave_up: c(1),
            dropped_exits: c(2),
            dropped_first_exits: c(3),
            fan_rescues: c(5),
            same_again: c(6),
            below_tmin: c(7),
            skipped_to_miss: c(8),
            eye_inside: c(9),
            wide_rescues: c(10),
            pass_mismatches: 0,
            log,
            flags: total
                .get(base..base + slots)
                .map_or_else(Vec::new, <[u32]>::to_vec),
        }
    }

    /// Searches that gave up plus exits dropped with no entry: segments (at least) lost.
    pub fn lost(&self) -> u64 {
        self.exit_gave_up as u64
            + self.entry_gave_up as u64
            + self.dropped_exits as u64
            + self.dropped_first_exits as u64
    }

    /// The event names set in `flags`.
    pub fn describe(flags: u32) -> String {
        let v: Vec<&str> = (0..Self::EVENTS.len())
            .filter(|&b| flags & (1 << b) != 0)
            .map(|b| Self::EVENTS[b])
            .collect();
        v.join("|")
    }

    /// One line of counters.
    pub fn summary(&self) -> String {
        format!(
            "exit_gave_up {} entry_gave_up {} dropped_exits {} dropped_first_exits {} \
             fan_rescues {} same_again {} below_tmin {} skipped_to_miss {} eye_inside {} \
             wide_rescues {} pass_mismatches {}",
            self.exit_gave_up,
            self.entry_gave_up,
            self.dropped_exits,
            self.dropped_first_exits,
            self.fan_rescues,
            self.same_again,
            self.below_tmin,
            self.skipped_to_miss,
            self.eye_inside,
            self.wide_rescues,
            self.pass_mismatches
        )
    }
}

/// A ray-tracing-pipeline traversal (as [`crate::traverse::Traverser::run`] with
/// [`crate::traverse::Traversal::RtPipeline`]) that also returns its [`RtDiag`]; for diagnostics
/// (`crates/gpu/tests/rt_pipeline_nvidia.rs`), with per-slot flags and, for `log_pixel`, the
/// trace log of that pixel. `max_skips` overrides [`RT_MAX_SKIPS`]; `uncull` selects the
/// experimental traces without `RAY_FLAG_CULL_FRONT_FACING` (the exact test decides the kind;
/// also [`TraversalOptions::rt_uncull`] for [`crate::traverse::Traverser::run`]).
pub fn run_with_diag(
    ctx: &Context,
    shells: &[GpuShell],
    rays: &Rays,
    params: &TraverseParams,
    max_skips: u32,
    log_pixel: Option<u32>,
    uncull: bool,
) -> Result<(Vec<GpuSegment>, Timings, RtDiag), TraverseError> {
    let p = RtPipelines::new(ctx, &TraversalOptions::default())?;
    let scanner = Scanner::new(ctx)?;
    p.run_diag(
        ctx,
        &scanner,
        shells,
        rays,
        params,
        Some((max_skips, log_pixel, uncull)),
    )
}

/// The two ray-tracing pipelines of `shaders/traverse_rt.wgsl`, or the two ray-query compute
/// pipelines of `shaders/traverse_rq.wgsl` ([`crate::traverse_rq`]): same bindings, same passes.
pub(crate) struct RtPipelines {
    pub(crate) count: RtPipeline,
    pub(crate) write: RtPipeline,
    /// Ray-query compute pipelines (launched in workgroups of 64 pixels) instead of raygen.
    pub(crate) ray_query: bool,
    /// Traces without front-face culling (experimental, [`TraversalOptions::rt_uncull`]).
    pub(crate) uncull: bool,
}

impl RtPipelines {
    pub(crate) fn new(
        ctx: &Context,
        opts: &TraversalOptions,
    ) -> Result<RtPipelines, TraverseError> {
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
                RT_BINDINGS,
                push,
            )
        };
        let split = opts.split_passes;
        Ok(RtPipelines {
            count: make(crate::traverse::pass_entry("count_rg", split))?,
            write: make(crate::traverse::pass_entry("write_rg", split))?,
            ray_query: false,
            uncull: opts.rt_uncull,
        })
    }

    /// As [`crate::traverse::Traverser::run_stats`] with ray tracing: the lost count
    /// ([`RtDiag::lost`], logged as a warning when not 0) and the pass disagreements as
    /// [`TraverseStats`].
    pub(crate) fn run_stats(
        &self,
        ctx: &Context,
        scanner: &Scanner,
        shells: &[GpuShell],
        rays: &Rays,
        params: &TraverseParams,
    ) -> Result<(Vec<GpuSegment>, Timings, TraverseStats), TraverseError> {
        let (segs, timings, diag) = self.run_diag(ctx, scanner, shells, rays, params, None)?;
        let stats = TraverseStats {
            lost: diag.lost(),
            pass_mismatches: diag.pass_mismatches as u64,
        };
        crate::traverse::warn_pass_mismatches("ray-tracing traversal", &stats);
        if diag.lost() > 0 {
            tracing::warn!(
                lost = diag.lost(),
                counters = %diag.summary(),
                "shellmarch-gpu: ray-tracing traversal lost segments"
            );
        }
        Ok((segs, timings, stats))
    }

    /// Binding 2: the flat BVH the shaders' exact walk reads.
    fn table<'a>(&self, shells: &'a [GpuShell], c: usize, _rt: &'a RtShell) -> &'a Buffer {
        shells[c].nodes()
    }

    /// [`RtPipelines::run_stats`] plus the shader's diagnostic counters.
    pub(crate) fn run_diag(
        &self,
        ctx: &Context,
        scanner: &Scanner,
        shells: &[GpuShell],
        rays: &Rays,
        params: &TraverseParams,
        diagnose: Option<(u32, Option<u32>, bool)>,
    ) -> Result<(Vec<GpuSegment>, Timings, RtDiag), TraverseError> {
        // Per-slot flags and the log only when diagnosing: they double `counts`.
        let per_slot = diagnose.is_some();
        let max_skips = diagnose.map(|d| d.0);
        let log_pixel = diagnose.and_then(|d| d.1);
        // Experimental uncull traces: asked for by the diagnostic, or by the options (A/B runs
        // of the renderer's tests on a device).
        let uncull = diagnose.map_or(self.uncull, |d| d.2);
        let mut timings = Timings::default();
        let pixels = rays.len() as u64;
        let nc = shells.len() as u64;
        let active: Vec<usize> = (0..shells.len())
            .filter(|&c| shells[c].triangles() > 0)
            .collect();
        if pixels == 0 || active.is_empty() {
            return Ok((Vec::new(), timings, RtDiag::default()));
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
        let mut rts = Vec::with_capacity(active.len());
        for &c in &active {
            let (rt, t) = shells[c].rt(ctx)?;
            timings.0.extend(t.0);
            rts.push(rt);
        }
        let camera = ctx.upload(&[rays.camera][..])?;
        let counts = ctx.alloc(slots * 4)?;
        // total[0] segments, total[1] skipped traces, [2..13) diagnostic counters, [14] pass
        // mismatches, [15] the hit-list cursor, then the per-slot diagnostic flags.
        let total =
            ctx.alloc(4 * (DIAG_BASE + if per_slot { slots + 1 + 8 * LOG_CAP } else { 0 }))?;
        let hits = ctx
            .alloc(crate::traverse::hit_capacity(pixels, limit) * size_of::<GpuSegment>() as u64)?;
        let hit_at = ctx.alloc(slots * 4)?;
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
        let push = |c: usize, capacity: u32| -> [u8; TRAV_PARAMS_BYTES] {
            let mut p = shells[c].params(rays, c as u32, nc as u32, params, capacity);
            p.max_iters = if self.ray_query {
                crate::traverse_rq::max_candidates(shells[c].triangles())
            } else {
                max_skips.unwrap_or(RT_MAX_SKIPS)
            };
            // traverse_rt.wgsl: pad0 != 0 enables the per-slot diagnostic flags.
            use crate::consts::diag::{OPT_DIAG, OPT_UNCULL};
            p.pad[0] |=
                (if per_slot { OPT_DIAG } else { 0 }) | (if uncull { OPT_UNCULL } else { 0 });
            // pad1 = pixel + 1: log that pixel's traces.
            p.pad[1] = log_pixel.map_or(0, |x| x + 1);
            bytemuck::cast(p)
        };
        let count_push: Vec<[u8; TRAV_PARAMS_BYTES]> = active.iter().map(|&c| push(c, 0)).collect();
        let bufs: Vec<[&Buffer; RT_BINDINGS]> = active
            .iter()
            .zip(&rts)
            .map(|(&c, rt)| {
                [
                    shells[c].tris(),
                    self.table(shells, c, rt),
                    &camera,
                    &counts,
                    &none,
                    &total,
                    &hits,
                    &hit_at,
                ]
            })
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
        let diag = RtDiag::from_total(&tot, if per_slot { (slots - 1) as usize } else { 0 });
        let n = tot[0] as u64;
        if n == 0 {
            return Ok((Vec::new(), timings, diag));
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
        let write_push: Vec<[u8; TRAV_PARAMS_BYTES]> =
            active.iter().map(|&c| push(c, n as u32)).collect();
        let bufs: Vec<[&Buffer; RT_BINDINGS]> = active
            .iter()
            .zip(&rts)
            .map(|(&c, rt)| {
                [
                    shells[c].tris(),
                    self.table(shells, c, rt),
                    &camera,
                    &counts,
                    &segs,
                    &total,
                    &hits,
                    &hit_at,
                ]
            })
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
        let mut diag = diag;
        // Counter 12, written by the write pass.
        diag.pass_mismatches = ctx.download::<u32>(&total)?.get(14).copied().unwrap_or(0);
        Ok((out, timings, diag))
    }
}
