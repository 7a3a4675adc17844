//! One frame on the CPU path: per ray, the shell traversal of each cluster
//! (`shellmarch_shell_bvh::traverse`), marching per segment, fragments.
//!
//! (Over 800 lines: the tiles, the scalar and SIMD lanes, the per-segment fallback and the frame
//! counters share the frame's private per-ray state.)

use crate::camera::Camera;
use crate::prepare::{PreparedCluster, Reorder};
use crate::screen::{BandCandidates, ScreenBins};
use rayon::prelude::*;
use shellmarch_composite::{Fragment, FragmentPolicy, FragmentStore, Image, PixelLists, RowMut};
use shellmarch_march::{
    ElemState, MarchCluster, MarchLane, MarchParams, Mode, SampleTable, SegmentResult, WalkBlock,
    WALK_LANES,
};
use shellmarch_shell_bvh::traverse::{
    slab, Crossings, Step, TraversalRay, TraverseOptions, MAX_CROSSINGS, MAX_STEPS_PER_CLUSTER,
};
use std::sync::atomic::{AtomicU64, Ordering};

/// Counters of one frame on one rank.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct FrameStats {
    pub segments: u64,
    pub element_steps: u64,
    /// Segments where the march lost its way (no exit face, step limit) or no entry face was found.
    pub lost_segments: u64,
    /// Segments the march recovered: it lost its way in an element (no exit face, or a cycle
    /// caught by the mailbox) and went on in a neighbour the ray crosses there
    /// (`SegmentResult::recovered`), or it went past the shell exit the traversal found (the
    /// next search resumes from where the march left).
    pub recovered_segments: u64,
    /// Element exits the march took behind its entry point by rounding (counted, never hidden:
    /// `SegmentResult::nudges` summed over the frame's segments).
    #[serde(default)]
    pub nudges: u64,
    /// Of `lost_segments`, those the traversal itself reported: the RT pipeline's dropped exits
    /// and give-ups (`RtDiag::lost`) and slots whose count and write passes disagreed (Vulkan
    /// path only; 0 on the CPU path).
    #[serde(default)]
    pub traversal_lost_segments: u64,
    /// The most element steps one segment took (bounded by the step limit,
    /// `shellmarch_render::default_step_limit`, or `render.max_steps`).
    #[serde(default)]
    pub max_segment_steps: u32,
    pub traversal_s: f64,
    pub marching_s: f64,
}

/// Per-pixel diagnostics of one rank.
pub struct FrameDiag {
    pub steps: Vec<u32>,
}

/// One rank's frame as per-pixel fragment lists (compositing follows), with its diagnostics and
/// counts.
pub struct FrameFragments {
    pub lists: PixelLists,
    pub diag: FrameDiag,
    pub stats: FrameStats,
}

/// One rank's frame rendered and composited (the whole frame on the device), with its
/// diagnostics and counts.
pub struct RankImage {
    pub image: Image,
    pub diag: FrameDiag,
    pub stats: FrameStats,
}

/// Side of the square pixel tiles the CPU frame walks (rays of a tile share elements in cache).
const TILE: usize = 8;

/// Options of the CPU frame and of the preparation of its clusters: data, with presets; the
/// CLI reads them from the environment once ([`CpuOptions::from_env`], the variables of
/// `docs/cli.md`), the library never does.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CpuOptions {
    /// Overrides the scene's `mesh.reorder` (`None`: the scene's).
    pub reorder: Option<Reorder>,
    /// The scalar tet walk even where the CPU has AVX-512 (the same bits; A/B timing).
    pub scalar_walk: bool,
    /// How the shell traversal finds segments (crossing lists or two queries per segment).
    pub traverse: TraverseOptions,
    /// The crossing lists' candidates from the frame's screen bins (`crate::screen`) rather
    /// than a BVH walk per ray and cluster (the same segments; A/B timing).
    pub screen_bins: bool,
    /// Print each lost segment (pixel, cluster, t) to stderr.
    pub debug_lost: bool,
}

impl Default for CpuOptions {
    fn default() -> Self {
        CpuOptions::FAST
    }
}

impl CpuOptions {
    /// The default: the SIMD tet walk where the CPU has AVX-512, one crossing list per ray and
    /// cluster.
    pub const FAST: CpuOptions = CpuOptions {
        reorder: None,
        scalar_walk: false,
        traverse: TraverseOptions {
            per_segment: false,
            list_max: MAX_CROSSINGS,
        },
        screen_bins: true,
        debug_lost: false,
    };
    /// The plain paths the fast ones must match bit for bit: the scalar walk and two BVH
    /// queries per segment.
    pub const REFERENCE: CpuOptions = CpuOptions {
        scalar_walk: true,
        traverse: TraverseOptions {
            per_segment: true,
            list_max: MAX_CROSSINGS,
        },
        screen_bins: false,
        ..CpuOptions::FAST
    };
    /// [`CpuOptions::FAST`], printing each lost segment.
    pub const DEBUG: CpuOptions = CpuOptions {
        debug_lost: true,
        ..CpuOptions::FAST
    };

    /// [`CpuOptions::FAST`] with the environment's overrides: `SHELLMARCH_REORDER`
    /// (`none` / `morton` / `shuffle`), `SHELLMARCH_SCALAR_WALK`,
    /// `SHELLMARCH_TRAVERSE_PER_SEGMENT`, `SHELLMARCH_TRAVERSE_LIST_MAX=n`,
    /// `SHELLMARCH_TRAVERSE_BVH_WALK` (crossing lists from a BVH walk, not the screen bins),
    /// `SHELLMARCH_DEBUG_LOST` (set = on). Values that do not parse are ignored with a warning.
    /// For the CLI and for tests that want the variables; the library never calls it.
    pub fn from_env() -> CpuOptions {
        let set = |k: &str| std::env::var_os(k).is_some();
        let mut o = CpuOptions::FAST;
        o.reorder = match std::env::var("SHELLMARCH_REORDER").as_deref() {
            Ok("none") => Some(Reorder::None),
            Ok("morton") => Some(Reorder::Morton),
            Ok("shuffle") => Some(Reorder::Shuffle),
            Ok(other) => {
                tracing::warn!(
                    "SHELLMARCH_REORDER={other:?} is not none, morton or shuffle: ignored, \
                     mesh.reorder applies"
                );
                None
            }
            Err(_) => None,
        };
        o.scalar_walk = set("SHELLMARCH_SCALAR_WALK");
        o.traverse.per_segment = set("SHELLMARCH_TRAVERSE_PER_SEGMENT");
        if let Ok(v) = std::env::var("SHELLMARCH_TRAVERSE_LIST_MAX") {
            match v.parse::<usize>() {
                Ok(n) => o.traverse.list_max = n.min(MAX_CROSSINGS),
                Err(_) => tracing::warn!(
                    "SHELLMARCH_TRAVERSE_LIST_MAX={v:?} is not a count; using {MAX_CROSSINGS}"
                ),
            }
        }
        o.screen_bins = !set("SHELLMARCH_TRAVERSE_BVH_WALK");
        o.debug_lost = set("SHELLMARCH_DEBUG_LOST");
        o
    }
}

/// Renders this rank's clusters into per-pixel fragment lists. The tet walk steps sixteen
/// lanes at once where the CPU has AVX-512 (`shellmarch_march::WalkBlock`) unless
/// `opts.scalar_walk` (the same bits).
pub fn render_fragments(
    clusters: &[PreparedCluster],
    cam: &Camera,
    prm: &MarchParams,
    policy: FragmentPolicy,
    opts: &CpuOptions,
) -> FrameFragments {
    static WALK_LOG: std::sync::Once = std::sync::Once::new();
    WALK_LOG.call_once(|| {
        let avx512 = shellmarch_march::WalkBlock::new().is_some();
        match (!opts.scalar_walk, avx512) {
            (true, true) => tracing::info!("CPU marcher: AVX-512 tet walk (16 lanes)"),
            (true, false) => tracing::info!(
                "CPU marcher: scalar tet walk (this CPU or build has no AVX-512 F+VL)"
            ),
            (false, _) => tracing::info!("CPU marcher: scalar tet walk (CpuOptions::scalar_walk)"),
        }
    });
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        if opts.traverse.per_segment {
            tracing::info!(
                "CPU traversal: two BVH queries per segment (TraverseOptions::per_segment)"
            )
        } else if opts.screen_bins {
            tracing::info!(
                "CPU traversal: crossing lists from screen bins of the shells (a BVH walk per \
                 ray for clusters with a shell triangle's plane next to the eye)"
            )
        } else {
            tracing::info!("CPU traversal: crossing lists from a BVH walk per ray and cluster")
        }
    });
    render_fragments_walk(clusters, cam, prm, policy, opts)
}

/// Per cluster, the element holding the eye when the eye is strictly inside one
/// ([`MarchCluster::strictly_contains`]): then every ray that starts in that cluster starts
/// there, and the frame need not walk back from each ray's exit. Found from one fixed ray (the
/// centre pixel's), before the rays run, so the choice never depends on thread timing.
fn eye_elements(
    clusters: &[PreparedCluster],
    marchers: &[MarchCluster<'_>],
    cam: &Camera,
    gen: &crate::camera::RayGen,
    prm: &MarchParams,
) -> Vec<Option<ElemState>> {
    let eye = gen.eye;
    let d = gen.dir(cam.width / 2, cam.height / 2);
    let ray = TraversalRay::new(eye, d);
    clusters
        .iter()
        .zip(marchers)
        .map(|(pc, mc)| {
            let (t0, t1) = slab(&pc.bounds, eye, d)?;
            if t0 > 0.0 {
                return None;
            }
            let exit = pc.shell_view().first_exit(&ray, t1)?;
            let st = mc.locate_origin(&ray.frame, exit.tri as usize, exit.t, prm.max_steps)?;
            mc.strictly_contains(&st, eye).then_some(st)
        })
        .collect()
}

/// [`render_fragments`] without its log lines.
fn render_fragments_walk(
    clusters: &[PreparedCluster],
    cam: &Camera,
    prm: &MarchParams,
    policy: FragmentPolicy,
    opts: &CpuOptions,
) -> FrameFragments {
    let w = cam.width as usize;
    let gen = cam.basis();
    let mut store = FragmentStore::new(cam.width, cam.height, policy);
    let mut steps = vec![0u32; w * cam.height as usize];
    let segs = AtomicU64::new(0);
    let lost = AtomicU64::new(0);
    let rec = AtomicU64::new(0);
    let nudges = AtomicU64::new(0);
    let max_steps = std::sync::atomic::AtomicU32::new(0);
    // `volume` samples take colour and opacity from a table at this frame's dt (no `powf` per
    // sample; error ≤ 1e-8 per sample, see `SampleTable`).
    let table = match prm.mode {
        Mode::Volume { dt } if dt > 0.0 => {
            Some(SampleTable::new(&prm.tf, dt / prm.tf.unit_distance))
        }
        _ => None,
    };
    let marchers: Vec<MarchCluster> = clusters
        .iter()
        .map(|c| {
            let mut m = c.marcher();
            m.sample_table = table.as_ref();
            m
        })
        .collect();
    let eye_elem = eye_elements(clusters, &marchers, cam, &gen, prm);
    let t0 = std::time::Instant::now();
    let band_rows = band_rows(cam.height as usize, rayon::current_num_threads());
    let screen = (opts.screen_bins && !opts.traverse.per_segment)
        .then(|| ScreenBins::new(clusters, &gen, band_rows));
    if let Some(sb) = &screen {
        tracing::debug!(
            "screen bins: {} of {} clusters walk their BVH (a shell triangle's plane next to the \
             eye), {} bytes",
            sb.bvh_clusters(),
            clusters.len(),
            sb.bytes()
        );
    }
    // Bands of TILE rows (fewer where that would leave less than four bands per thread: the
    // bands are the units the threads share), walked in tiles of TILE columns: neighbouring
    // rays visit the same elements, so a tile's rays find them in cache. Within a tile, LANES
    // rays march at once, one element each in turn, so the dependent loads of one ray's step
    // overlap with another's (each lane computes exactly what a lone march would). Where the
    // CPU has AVX-512, WALK_LANES rays march at once, those on the tet walk taking their steps
    // together (`WalkBlock`, the same bits), and a finished lane takes the band's next pixel in
    // tile order (`BandJob::run_simd`). Fragments go to their own pixel in that pixel's segment
    // order, so neither order changes the result.
    store
        .par_rows_mut()
        .zip(steps.par_chunks_mut(w.max(1)))
        .chunks(band_rows)
        .for_each(|mut band| {
            let job = BandJob {
                clusters,
                marchers: &marchers,
                eye_elem: &eye_elem,
                cam,
                gen: &gen,
                prm,
                traverse: opts.traverse,
                screen: screen.as_ref(),
                simd_walk: !opts.scalar_walk,
                debug_lost: opts.debug_lost,
            };
            let c = job.run(&mut band);
            segs.fetch_add(c.seg, Ordering::Relaxed);
            lost.fetch_add(c.lost, Ordering::Relaxed);
            rec.fetch_add(c.rec, Ordering::Relaxed);
            nudges.fetch_add(c.nudges, Ordering::Relaxed);
            max_steps.fetch_max(c.max_steps, Ordering::Relaxed);
        });
    let elapsed = t0.elapsed().as_secs_f64();
    let element_steps = steps.iter().map(|&s| s as u64).sum();
    let lists = store.finish();
    let stats = FrameStats {
        segments: segs.into_inner(),
        element_steps,
        lost_segments: lost.into_inner(),
        recovered_segments: rec.into_inner(),
        nudges: nudges.into_inner(),
        traversal_lost_segments: 0,
        max_segment_steps: max_steps.into_inner(),
        // Traversal and marching are interleaved per ray on the CPU path; reported together.
        traversal_s: elapsed,
        marching_s: elapsed,
    };
    FrameFragments {
        lists,
        diag: FrameDiag { steps },
        stats,
    }
}

/// Rows per band for an image of `height` rows on `threads` threads: TILE, or fewer (down to
/// 1) so that there are at least four bands per thread to share (a small image on many cores).
fn band_rows(height: usize, threads: usize) -> usize {
    let want = 4 * threads.max(1);
    if height.div_ceil(TILE) >= want {
        TILE
    } else {
        (height / want).clamp(1, TILE)
    }
}

/// What one band of rows needs ([`render_fragments`]).
struct BandJob<'a, 'b> {
    clusters: &'a [PreparedCluster],
    marchers: &'b [MarchCluster<'a>],
    /// Per cluster: the element holding the eye, where it is strictly inside one.
    eye_elem: &'b [Option<ElemState>],
    cam: &'a Camera,
    gen: &'a crate::camera::RayGen,
    prm: &'a MarchParams,
    /// How the shell traversal finds segments (crossing lists or per-segment queries).
    traverse: TraverseOptions,
    /// The frame's screen bins, where the crossing lists take their candidates from them.
    screen: Option<&'b ScreenBins>,
    /// Step the lanes on the tet walk together ([`WalkBlock`], where the CPU has AVX-512).
    simd_walk: bool,
    /// Print each lost segment to stderr.
    debug_lost: bool,
}

impl<'a> BandJob<'a, '_> {
    /// Marches one band of rows in tiles of TILE columns, LANES rays at once.
    fn run(&self, band: &mut [(RowMut<'_>, &mut [u32])]) -> Counts {
        let mut cands = BandCandidates::default();
        if let (Some(sb), Some(first)) = (self.screen, band.first()) {
            sb.band(first.0.y, &mut cands);
        }
        let cands = self.screen.map(|sb| (sb, &cands));
        if self.simd_walk {
            if let Some(c) = self.run_simd(band, cands) {
                return c;
            }
        }
        self.run_any(band, cands)
    }

    /// Ends `job`'s segment (its result into the pixel's fragments) and seeks the pixel's
    /// next one; `None` when the pixel is done (its step count then written).
    #[inline(always)]
    fn next_segment(
        &self,
        job: &mut RayJob,
        lane: &MarchLane,
        xs: &mut Crossings,
        band: &mut [(RowMut<'_>, &mut [u32])],
        c: &mut Counts,
        cands: Cands<'_>,
    ) -> Option<MarchLane> {
        let r = self.marchers[job.ci].lane_result(lane, self.prm);
        finish(
            job,
            r,
            self.clusters,
            self.prm,
            &mut band[job.r].0,
            c,
            self.debug_lost,
        );
        let next = seek(
            job,
            xs,
            self.clusters,
            self.marchers,
            self.eye_elem,
            self.prm,
            &mut band[job.r].0,
            c,
            self.debug_lost,
            cands,
        );
        if next.is_none() {
            band[job.r].1[job.x as usize] = job.px_steps;
        }
        next
    }

    /// The first segment of the first pixel from `pixels[*next..]` whose ray has one (pixels
    /// passed over have their step counts written); `None` when the pixels run out.
    #[inline(always)]
    fn first_segment(
        &self,
        pixels: &[(usize, u32)],
        next: &mut usize,
        xs: &mut Crossings,
        band: &mut [(RowMut<'_>, &mut [u32])],
        c: &mut Counts,
        cands: Cands<'_>,
    ) -> Option<(RayJob, MarchLane)> {
        let gen = self.gen;
        while *next < pixels.len() {
            let (r, x) = pixels[*next];
            *next += 1;
            let d = gen.dir(x, band[r].0.y);
            let (cand, cand_end) = cands.map_or((0, 0), |(_, bc)| bc.range(x, band[r].0.y));
            let mut job = RayJob {
                x,
                r,
                ray: TraversalRay::new(gen.eye, d),
                ci: 0,
                seg: 0,
                t: 0.0,
                in_cluster: false,
                px_steps: 0,
                t_in: 0.0,
                exit_t: 0.0,
                cand,
                cand_end,
            };
            match seek(
                &mut job,
                xs,
                self.clusters,
                self.marchers,
                self.eye_elem,
                self.prm,
                &mut band[r].0,
                c,
                self.debug_lost,
                cands,
            ) {
                Some(l) => return Some((job, l)),
                None => band[r].1[x as usize] = job.px_steps,
            }
        }
        None
    }

    #[inline(always)]
    fn run_any(&self, band: &mut [(RowMut<'_>, &mut [u32])], cands: Cands<'_>) -> Counts {
        let (marchers, cam, prm) = (self.marchers, self.cam, self.prm);
        let mut c = Counts::default();
        // One crossing list per lane (the ray in it, the cluster it is in).
        let mut xs = [Crossings::new(self.traverse); LANES];
        let mut pixels = Vec::with_capacity(TILE * TILE);
        for x0 in (0..cam.width).step_by(TILE) {
            pixels.clear();
            for r in 0..band.len() {
                for x in x0..(x0 + TILE as u32).min(cam.width) {
                    pixels.push((r, x));
                }
            }
            let mut next = 0;
            let mut slots: [Option<(RayJob, MarchLane)>; LANES] = Default::default();
            loop {
                let mut active = false;
                for (slot, xs) in slots.iter_mut().zip(xs.iter_mut()) {
                    if let Some((job, lane)) = slot {
                        let mc = &marchers[job.ci];
                        if mc.lane_advance_one(lane, prm) {
                            active = true;
                            continue;
                        }
                        match self.next_segment(job, lane, xs, band, &mut c, cands) {
                            Some(l) => {
                                *lane = l;
                                active = true;
                                continue;
                            }
                            None => *slot = None,
                        }
                    }
                    // Refill the free lane from the next pixels.
                    if let Some(s) = self.first_segment(&pixels, &mut next, xs, band, &mut c, cands)
                    {
                        *slot = Some(s);
                        active = true;
                    }
                }
                if !active {
                    break;
                }
            }
        }
        c
    }

    /// [`BandJob::run_any`] with WALK_LANES lanes, those on the tet walk held in `blk` and
    /// stepped together; lanes are refilled from the whole band in tile order, so the block
    /// stays full until the band's last rays.
    /// `None` where the CPU has no AVX-512. Out of line, so that the scalar loop compiles as
    /// it does without it.
    #[inline(never)]
    fn run_simd(&self, band: &mut [(RowMut<'_>, &mut [u32])], cands: Cands<'_>) -> Option<Counts> {
        let mut blk: WalkBlock<'a> = WalkBlock::new()?;
        let (marchers, cam, prm) = (self.marchers, self.cam, self.prm);
        let mut c = Counts::default();
        // One crossing list per lane (the ray in it, the cluster it is in).
        let mut xs = [Crossings::new(self.traverse); WALK_LANES];
        let mut pixels = Vec::with_capacity(band.len() * cam.width as usize);
        // The band's pixels tile by tile; a lane that finishes takes the next one, also from
        // the next tile (no lanes idle while a tile's last rays finish).
        for x0 in (0..cam.width).step_by(TILE) {
            for r in 0..band.len() {
                for x in x0..(x0 + TILE as u32).min(cam.width) {
                    pixels.push((r, x));
                }
            }
        }
        {
            let mut next = 0;
            let mut slots: [Option<(RayJob, MarchLane)>; WALK_LANES] = Default::default();
            loop {
                let mut active = false;
                // The lanes held in the block take their walk step together; those it leaves
                // (anything unusual) go back to their `MarchLane` and take it one by one.
                let ev = blk.step(prm);
                for (k, (slot, xs)) in slots.iter_mut().zip(xs.iter_mut()).enumerate() {
                    if let Some((job, lane)) = slot {
                        let mc = &marchers[job.ci];
                        if blk.holds(k) {
                            if ev.evict >> k & 1 != 0 {
                                blk.export(k, lane);
                            } else if ev.settle >> k & 1 == 0 || blk.settle(k, mc, lane, prm) {
                                active = true;
                                continue;
                            }
                        }
                        if mc.lane_advance_one(lane, prm) {
                            mc.walk_import(&mut blk, k, lane, prm);
                            active = true;
                            continue;
                        }
                        match self.next_segment(job, lane, xs, band, &mut c, cands) {
                            Some(l) => {
                                *lane = l;
                                active = true;
                                continue;
                            }
                            None => *slot = None,
                        }
                    }
                    // Refill the free lane from the next pixels.
                    if let Some(s) = self.first_segment(&pixels, &mut next, xs, band, &mut c, cands)
                    {
                        *slot = Some(s);
                        active = true;
                    }
                }
                if !active {
                    break;
                }
            }
        }
        Some(c)
    }
}

/// Rays marched at once per thread by the scalar walk (see `render_fragments`); with AVX-512,
/// [`WALK_LANES`], a [`WalkBlock`]'s.
const LANES: usize = 8;

#[derive(Default)]
struct Counts {
    seg: u64,
    lost: u64,
    rec: u64,
    nudges: u64,
    max_steps: u32,
}

/// One pixel's ray between segments: which cluster and where along the ray it is.
struct RayJob {
    x: u32,
    /// Row within the band.
    r: usize,
    ray: TraversalRay,
    /// Cluster being traversed, traversal steps taken in it so far and the search position
    /// (valid once `in_cluster`).
    ci: usize,
    seg: usize,
    t: f64,
    in_cluster: bool,
    px_steps: u32,
    /// The segment being marched: entry t and the shell exit t.
    t_in: f64,
    exit_t: f64,
    /// The pixel's screen-bin candidates not yet used (a range of `BandCandidates::items`,
    /// cluster by cluster).
    cand: usize,
    cand_end: usize,
}

/// The frame's screen bins and the band's candidates, where the crossing lists use them.
type Cands<'a> = Option<(&'a ScreenBins, &'a BandCandidates)>;

/// Advances `job` through its clusters' shells to the next segment to march and returns its
/// lane; segments that need no lane (eye inside a cluster, holes) are handled here. `None`:
/// the ray is finished.
#[allow(clippy::too_many_arguments)]
fn seek<'a>(
    job: &mut RayJob,
    xs: &mut Crossings,
    clusters: &[PreparedCluster],
    marchers: &[MarchCluster<'a>],
    eye_elem: &[Option<ElemState>],
    prm: &MarchParams,
    row: &mut RowMut<'_>,
    c: &mut Counts,
    debug_lost: bool,
    cands: Cands<'_>,
) -> Option<MarchLane> {
    let ray = job.ray;
    while job.ci < clusters.len() {
        let (pc, mc) = (&clusters[job.ci], &marchers[job.ci]);
        let shell = pc.shell_view();
        if !job.in_cluster {
            let entered = match cands {
                Some((sb, bc)) if sb.uses(job.ci) => {
                    // The pixel's candidates of this cluster (those of clusters the ray
                    // passed by are skipped).
                    let items = bc.items();
                    let ci = job.ci as u32;
                    while job.cand < job.cand_end && items[job.cand].0 < ci {
                        job.cand += 1;
                    }
                    let s = job.cand;
                    while job.cand < job.cand_end && items[job.cand].0 == ci {
                        job.cand += 1;
                    }
                    xs.enter_from(&shell, &ray, items[s..job.cand].iter().map(|&(_, t)| t))
                }
                _ => xs.enter(&shell, &ray),
            };
            if !entered {
                job.ci += 1;
                continue;
            }
            job.t = 0.0;
            job.seg = 0;
            job.in_cluster = true;
        }
        if job.seg >= MAX_STEPS_PER_CLUSTER {
            job.in_cluster = false;
            job.ci += 1;
            continue;
        }
        job.seg += 1;
        let (i, y) = (job.x, row.y);
        let Some(step) = xs.next(&shell, &ray, job.t) else {
            job.in_cluster = false;
            job.ci += 1;
            continue;
        };
        let (back, exit) = match step {
            Step::Segment { t_in, entry, exit } => ((t_in, entry), exit),
            Step::Touch { exit } => {
                job.t = exit.t;
                continue;
            }
            Step::EyeInside { exit } | Step::Hole { exit } => {
                if matches!(step, Step::EyeInside { .. }) {
                    // The eye is inside the cluster. Its element: found once per cluster where
                    // the eye is strictly inside it (every ray starts there), else per ray by
                    // walking back from the exit; the segment is marched from the eye.
                    let st0 = eye_elem[job.ci].or_else(|| {
                        mc.locate_origin(&ray.frame, exit.tri as usize, exit.t, prm.max_steps)
                    });
                    if let Some(st0) = st0 {
                        let r = mc.march_from_origin(&ray.frame, &st0, prm);
                        c.seg += 1;
                        c.max_steps = c.max_steps.max(r.steps);
                        job.px_steps = job.px_steps.saturating_add(r.steps);
                        c.lost += r.lost as u64;
                        c.rec += (r.recovered > 0) as u64;
                        c.nudges += r.nudges as u64;
                        let rgba = [
                            r.rgba[0] as f32,
                            r.rgba[1] as f32,
                            r.rgba[2] as f32,
                            r.rgba[3] as f32,
                        ];
                        row.push(i, Fragment::new(0.0, rgba, pc.cluster.id));
                        job.t = exit.t.max(r.t_out);
                        continue;
                    }
                }
                // No entry face between the previous exit and this one, and the eye is not
                // inside this cluster: the shell has a hole.
                c.lost += 1;
                if debug_lost {
                    eprintln!(
                        "lost: no entry face, pixel ({i},{y}), cluster {}, exit t {}",
                        pc.cluster.id, exit.t
                    );
                }
                job.t = exit.t;
                continue;
            }
        };
        let (t_in, entry) = back;
        job.t_in = t_in;
        job.exit_t = exit.t;
        // The entry face's vertex ids come from the shell (the whole face).
        match mc.lane_shell(&ray.frame, entry as usize, t_in, prm) {
            Some(lane) => return Some(lane),
            None => {
                let r = SegmentResult {
                    rgba: [0.0; 4],
                    t_out: t_in,
                    steps: 0,
                    lost: true,
                    nudges: 0,
                    recovered: 0,
                };
                finish(job, r, clusters, prm, row, c, debug_lost);
            }
        }
    }
    None
}

/// Records the marched segment of `job` (fragment, counters) and sets where its next search
/// starts.
#[allow(clippy::too_many_arguments)]
fn finish(
    job: &mut RayJob,
    r: SegmentResult,
    clusters: &[PreparedCluster],
    prm: &MarchParams,
    row: &mut RowMut<'_>,
    c: &mut Counts,
    debug_lost: bool,
) {
    let pc = &clusters[job.ci];
    let (t_in, exit_t) = (job.t_in, job.exit_t);
    c.seg += 1;
    c.max_steps = c.max_steps.max(r.steps);
    c.nudges += r.nudges as u64;
    job.px_steps = job.px_steps.saturating_add(r.steps);
    if r.lost {
        c.lost += 1;
        if debug_lost {
            eprintln!(
                "lost: march, pixel ({},{}), cluster {}, t_in {t_in}, t_out {}, exit t {exit_t}, steps {}",
                job.x, row.y, pc.cluster.id, r.t_out, r.steps
            );
        }
    }
    let rgba = [
        r.rgba[0] as f32,
        r.rgba[1] as f32,
        r.rgba[2] as f32,
        r.rgba[3] as f32,
    ];
    // Additive modes (path length, element count) are carried as emission-only fragments
    // (A = 0), which `over` sums.
    row.push(job.x, Fragment::new(t_in as f32, rgba, pc.cluster.id));
    // Continue past the exit; if the march went further (a shell face the traversal missed),
    // continue from there so nothing is counted twice.
    let stopped_early = r.rgba[3] >= prm.early_termination;
    let went_past = !stopped_early && r.t_out > exit_t * (1.0 + 1e-12);
    c.rec += (went_past || r.recovered > 0) as u64;
    job.t = if went_past { r.t_out } else { exit_t };
}

#[cfg(test)]
mod tests {
    use super::*;
    use shellmarch_generate::{hard_case, lander, LanderParams, Partition, HARD_CASES};
    use shellmarch_march::TransferFunction;
    use shellmarch_mesh::Mesh;

    /// Fragments, per-pixel steps and counters as bits.
    type Out = (Vec<u32>, Vec<(u32, [u32; 4], u32)>, Vec<u32>, [u64; 4]);

    fn render(clusters: &[PreparedCluster], cam: &Camera, prm: &MarchParams, simd: bool) -> Out {
        let opts = CpuOptions {
            scalar_walk: !simd,
            ..CpuOptions::FAST
        };
        let FrameFragments {
            lists: l,
            diag: d,
            stats: s,
        } = render_fragments_walk(clusters, cam, prm, FragmentPolicy::All, &opts);
        let frags = l
            .frags
            .iter()
            .map(|f| (f.depth.to_bits(), f.rgba.map(f32::to_bits), f.cluster))
            .collect();
        let counts = [s.segments, s.lost_segments, s.recovered_segments, s.nudges];
        (l.offsets, frags, d.steps, counts)
    }

    /// The SIMD walk (where the CPU has AVX-512) renders the scalar walk's fragments, bit
    /// for bit, on the lander (four types, several clusters) and on every hard case.
    #[test]
    fn simd_walk_renders_the_scalar_walks_fragments() {
        if shellmarch_march::WalkBlock::new().is_none() {
            // Both renders would take the scalar walk: nothing compared.
            let msg = "SKIP simd_walk_renders_the_scalar_walks_fragments: no AVX-512 (F and VL) \
                       on this CPU or in this build (rustc < 1.89)";
            assert!(
                std::env::var("SHELLMARCH_REQUIRE_AVX512").as_deref() != Ok("1"),
                "{msg}, and SHELLMARCH_REQUIRE_AVX512=1"
            );
            // Past libtest's capture, so that the skip shows in CI logs.
            let _ = std::io::Write::write_fmt(&mut std::io::stderr(), format_args!("{msg}\n"));
            return;
        }
        let mut meshes: Vec<(String, Mesh, &str)> = vec![(
            "lander".into(),
            lander(&LanderParams {
                elements: 20_000,
                clusters: 3,
                partition: Partition::Graph,
                seed: 7,
            })
            .unwrap(),
            "pressure",
        )];
        for &h in HARD_CASES {
            meshes.push((h.into(), hard_case(h).unwrap(), "linear"));
        }
        for (name, m, field) in meshes {
            let b = m.bounds().unwrap();
            let mut cam = Camera::framing(&b, 64, 48);
            cam.eye = [
                cam.eye[0] + 0.17 * (b[3] - b[0]),
                cam.eye[1] + 0.23 * (b[4] - b[1]),
                cam.eye[2] + 0.11 * (b[5] - b[2]),
            ];
            let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
            for c in &m.clusters {
                for &v in &c.field(field).unwrap().values {
                    lo = lo.min(v);
                    hi = hi.max(v);
                }
            }
            let clusters: Vec<PreparedCluster> = m
                .clusters
                .iter()
                .map(|c| PreparedCluster::new(c.clone(), field).unwrap())
                .collect();
            let diag =
                ((b[3] - b[0]).powi(2) + (b[4] - b[1]).powi(2) + (b[5] - b[2]).powi(2)).sqrt();
            for (div, et) in [(300.0, 0.99), (40.0, 0.99), (300.0, 0.4)] {
                let prm = MarchParams {
                    mode: Mode::Volume { dt: diag / div },
                    tf: TransferFunction {
                        range: [lo, hi],
                        points: vec![
                            [0.0, 0.1, 0.2, 0.9, 0.0],
                            [0.3, 0.1, 0.3, 0.9, 0.2],
                            [0.6, 0.9, 0.9, 0.9, 0.05],
                            [1.0, 0.8, 0.05, 0.02, 0.6],
                        ],
                        unit_distance: diag / 20.0,
                    },
                    early_termination: et,
                    max_steps: 1_000_000,
                };
                let a = render(&clusters, &cam, &prm, true);
                let s = render(&clusters, &cam, &prm, false);
                assert!(!s.1.is_empty(), "{name}: no fragments");
                assert!(
                    a == s,
                    "{name}: dt = diag/{div}, et {et}: SIMD and scalar walks differ"
                );
            }
        }
    }

    /// Bands are TILE rows unless that leaves fewer than four per thread.
    #[test]
    fn band_rows_leave_four_bands_per_thread() {
        assert_eq!(band_rows(128, 2), 8);
        assert_eq!(band_rows(128, 16), 2);
        assert_eq!(band_rows(1024, 16), 8);
        assert_eq!(band_rows(100, 4), 6);
        assert_eq!(band_rows(5, 64), 1);
        assert_eq!(band_rows(0, 8), 1);
    }

    /// The frame's fragments, per-pixel steps and counters do not depend on the thread count,
    /// which sets the band height (8 rows on 1 thread, 1 row on 16 threads at 48 rows).
    #[test]
    fn thread_count_and_band_height_change_no_bit() {
        let m = lander(&LanderParams {
            elements: 12_000,
            clusters: 3,
            partition: Partition::Graph,
            seed: 5,
        })
        .unwrap();
        let b = m.bounds().unwrap();
        // Eye inside the mesh's box, so some rays start inside a cluster.
        let mut cam = Camera::framing(&b, 64, 48);
        cam.eye = [
            0.5 * (b[0] + b[3]) - 0.3 * (b[3] - b[0]),
            0.5 * (b[1] + b[4]),
            0.5 * (b[2] + b[5]),
        ];
        let clusters: Vec<PreparedCluster> = m
            .clusters
            .iter()
            .map(|c| PreparedCluster::new(c.clone(), "pressure").unwrap())
            .collect();
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for c in &m.clusters {
            for &v in &c.field("pressure").unwrap().values {
                lo = lo.min(v);
                hi = hi.max(v);
            }
        }
        let prm = MarchParams {
            mode: Mode::Volume { dt: 0.05 },
            tf: TransferFunction {
                range: [lo, hi],
                points: vec![[0.0, 0.1, 0.2, 0.9, 0.05], [1.0, 0.8, 0.05, 0.02, 0.4]],
                unit_distance: 2.0,
            },
            early_termination: 0.99,
            max_steps: 1_000_000,
        };
        let on = |n: usize| {
            assert!(band_rows(48, n) == if n == 1 { 8 } else { 1 });
            rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .build()
                .unwrap()
                .install(|| render(&clusters, &cam, &prm, false))
        };
        let (a, b) = (on(1), on(16));
        assert!(a.1.len() > 1000, "{} fragments", a.1.len());
        assert!(a == b, "1 and 16 threads differ");
    }
}
