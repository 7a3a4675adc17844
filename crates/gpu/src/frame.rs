//! The frame on the device: traversal, marching and compositing of one rank's clusters in **one
//! submission**, with no readback in between and one download of the final pixels.
//!
//! ```text
//! upload   camera (staging copy) · zero counts, totals, stats            │ one command buffer,
//! traverse count pass, every cluster   counts[c · P + p], hits kept      │ one fence
//! scan     exclusive, on the device     -> offsets (cluster-major)       │
//! traverse write pass, every cluster    hits copied, by (cluster, pixel) │
//! args     per cluster: its range of the list and first workgroup       │
//! march    ONE indirect dispatch over every cluster's segments (per-     │
//!          cluster buffers as descriptor arrays, no host filter)        │
//! composite per pixel: k-way merge of the clusters' fragments by (depth, │
//!          cluster id), front-to-back `over`; frame totals reduced       │
//! download RGBA, depth, fragment count, steps per pixel + the totals     │
//! ```
//!
//! Under MPI the frame ends in **fragment lists** instead ([`FrameInputs::lists`]): a count pass
//! gives each pixel's kept fragments, a device scan their offsets, and the compositor's merge
//! writes them in depth order (then cluster id) — the exchange layout of
//! `shellmarch_composite::PixelLists`: per pixel, sorted, pixels in order, so each destination
//! rank's pixel range is contiguous. One download of offsets and fragments goes to the MPI
//! compositor; the composited pixels are still written (steps per pixel, the frame's totals).
//!
//! The segment list has a capacity; the count pass's total is read back with the pixels, and a
//! frame whose segments did not fit is redone once with the buffers grown (logged). Buffers are
//! allocated once and kept while the image size and cluster count allow ([`FrameBuffers`]); the
//! transfer function is re-uploaded only when it changes. Rays are generated in the shaders from
//! the camera's pixel rule ([`crate::rays`]): the march sees the traversal's f32 ray per pixel.
//!
//! An eye inside a cluster needs no host work: the traversal flags the segment with the shell
//! face its ray leaves by, and the marcher walks back from there to the eye's element
//! (the march's locating phase in `shaders/march.wgsl`).
//!
//! Scope: the compute-walk traversal ([`crate::traverse::Traversal::ComputeBvh`]), at most
//! [`MAX_FRAME_CLUSTERS`] clusters, and every fragment kept (`fragments = "all"`).
//!
//! (Over 800 lines: the frame buffers, the recording of the one submission and the readback
//! bind the same buffers in one order; split they would need that order in two places.)

use bytemuck::{Pod, Zeroable};
use core::mem::size_of;

use crate::march::{
    march_binds, tf_words, ClusterParams, GpuCluster, GpuMarchParams, MarchError, SLOT_BY_SEGMENT,
};
use crate::rays::{RayCamera, RAY_CAMERA_BYTES};
use crate::traverse::{GpuShell, TraverseParams, TRAV_PARAMS_BYTES, WALK_TOTAL_WORDS};
use crate::{shaders, GpuSegment, ScanScratch, Scanner};
use shellmarch_vk::{spirv_words, Bind, Buffer, Context, Pipeline, VkError};
use std::sync::Arc;

/// Clusters one device frame composites (`MAX_CLUSTERS` in `shaders/composite_frame.wgsl`).
pub const MAX_FRAME_CLUSTERS: usize = crate::consts::MAX_CLUSTERS as usize;
const MARCH_WG: u32 = 64;
const WG: u32 = 64;
/// Words of the totals read back: the compositor's 8 (see [`FrameTotals`]), the scanned total of
/// segments, and the traversal's two counters.
const SMALL_WORDS: u64 = 11;
/// Bytes of one cluster's march parameters.
const CPARAMS_BYTES: u64 = size_of::<ClusterParams>() as u64;
/// Bytes of the transfer-function buffer: the largest table the marcher takes.
const TF_BYTES: u64 = crate::march::MAX_TF_POINTS as u64 * 5 * 4;

/// Why a device frame failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum FrameError {
    /// The Vulkan layer failed.
    #[error(transparent)]
    Vk(#[from] VkError),
    /// The march parameters were refused.
    #[error(transparent)]
    March(#[from] MarchError),
    /// A frame buffer would exceed one binding (`maxStorageBufferRange`).
    #[error("device frame: {what} needs {bytes} bytes, more than one binding may cover ({limit})")]
    TooLarge {
        /// Which buffer.
        what: &'static str,
        /// Its size.
        bytes: u64,
        /// The device limit.
        limit: u64,
    },
    /// More clusters than the compositor merges.
    #[error("device frame: {0} clusters on one rank, at most {MAX_FRAME_CLUSTERS}")]
    TooManyClusters(usize),
    /// Inputs that do not fit together (a bug in the caller).
    #[error("device frame: {0}")]
    Inputs(String),
}

/// Push constants of `shaders/frame_args.wgsl` (WGSL `FrameArgsPush`, 32 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct FrameArgsPush {
    /// Pixels of the frame.
    pub pixel_count: u32,
    /// Clusters of the frame.
    pub n_clusters: u32,
    /// Segments the segment buffer holds.
    pub capacity: u32,
    /// Largest workgroup count per dimension.
    pub max_groups_x: u32,
    /// Invocations per march workgroup.
    pub march_workgroup: u32,
    /// Padding.
    pub pad: [u32; 3],
}
const _: () = assert!(size_of::<FrameArgsPush>() == 32);

/// Push constants of `shaders/composite_frame.wgsl` (WGSL `CompositePush`, 32 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct CompositePush {
    /// Pixels of the frame.
    pub pixel_count: u32,
    /// Clusters of the frame.
    pub n_clusters: u32,
    /// Segments the segment buffer holds.
    pub capacity: u32,
    /// Always 0: the shader XORs the `over` products with it so that no compiler contracts the
    /// multiply and add into an FMA (the CPU compositor rounds the product).
    pub zero: u32,
    /// 1: also write the fragment lists (the lists ending); 0: only composite.
    pub lists: u32,
    /// Fragments the list buffer holds.
    pub list_capacity: u32,
    /// Padding.
    pub pad: [u32; 2],
}
const _: () = assert!(size_of::<CompositePush>() == 32);

/// One fragment of the lists ending, in `shellmarch_composite::Fragment`'s layout (24 bytes):
/// the segment's entry t, its premultiplied colour, its cluster's id.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct ListFragment {
    /// Ray parameter of the segment's entry.
    pub depth: f32,
    /// Premultiplied RGBA.
    pub rgba: [f32; 4],
    /// Cluster id.
    pub cluster: u32,
}
const _: () = assert!(size_of::<ListFragment>() == 24);

/// The lists ending's result: pixel `p`'s fragments are
/// `fragments[offsets[p] as usize..offsets[p + 1] as usize]`, in depth order then cluster id
/// (the order of `shellmarch_composite::PixelLists`).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FrameLists {
    /// `width · height + 1` prefix sums of the list lengths.
    pub offsets: Vec<u32>,
    /// Every pixel's fragments, back to back.
    pub fragments: Vec<ListFragment>,
}

/// One composited pixel (WGSL `PixelOut`, 32 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct PixelOut {
    /// Premultiplied RGBA after front-to-back `over` of every fragment.
    pub rgba: [f32; 4],
    /// Nearest fragment depth (+∞ if none).
    pub depth: f32,
    /// Fragments composited.
    pub fragments: u32,
    /// Element steps of the pixel's segments (saturating).
    pub steps: u32,
    /// Padding.
    pub pad: u32,
}
const _: () = assert!(size_of::<PixelOut>() == 32);

/// The frame's totals, reduced on the device.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FrameTotals {
    /// Segments the traversal found (the count pass's total).
    pub segments: u64,
    /// Segments composited (≤ `segments`; equal unless the buffers were too small).
    pub composited: u64,
    /// Element steps of all segments.
    pub element_steps: u64,
    /// Segments the march lost.
    pub lost: u64,
    /// Segments the march recovered.
    pub recovered: u64,
    /// Nudged exits.
    pub nudges: u64,
    /// The most element steps one segment took.
    pub max_steps_per_segment: u32,
    /// (cluster, pixel) slots where the traversal's write pass found other segments than its
    /// count pass.
    pub pass_mismatches: u64,
}

/// One device frame's result.
#[derive(Clone, Debug, Default)]
pub struct FrameOutput {
    /// Per pixel, row-major.
    pub pixels: Vec<PixelOut>,
    /// The fragment lists, when [`FrameInputs::lists`] asked for them.
    pub lists: Option<FrameLists>,
    /// Totals.
    pub totals: FrameTotals,
    /// GPU time per stage in ms (`upload`, `traverse.count`, `scan`, `traverse.write`, `march`,
    /// `composite`, `download`), of the submission that produced the frame.
    pub stages_ms: Vec<(String, f64)>,
    /// Host wall time of that submission, ms.
    pub submit_ms: f64,
    /// Host time before it (staging writes and recording), ms.
    pub record_ms: f64,
    /// Host time after it (reading the pixels and totals back), ms.
    pub readback_ms: f64,
    /// Frames redone with grown buffers before this one fitted.
    pub regrown: u32,
    /// Queue submissions this frame made: 1, or 2 when it was redone with grown buffers.
    pub submissions: u64,
}

/// The frame-sized device buffers, kept from frame to frame while they fit.
pub struct FrameBuffers {
    width: u32,
    height: u32,
    n_clusters: usize,
    capacity: u64,
    camera_host: Buffer,
    camera: Buffer,
    counts: Buffer,
    hits: Buffer,
    hit_at: Buffer,
    scratch: ScanScratch,
    total: Buffer,
    segments: Buffer,
    fragments: Buffer,
    results: Buffer,
    ranges: Buffer,
    args: Buffer,
    /// Per cluster slot, the march's `ClusterParams` (written each frame: they hold the eye).
    cparams: Buffer,
    cparams_staging: Buffer,
    ids: Buffer,
    ids_staging: Buffer,
    ids_now: Option<Vec<u32>>,
    origins: Buffer,
    pixels: Buffer,
    pixels_host: Buffer,
    stats: Buffer,
    small_host: Buffer,
    tf: Buffer,
    tf_staging: Buffer,
    tf_now: Option<Vec<f32>>,
    /// The lists ending's buffers, made on the first frame that asks for lists.
    lists: Option<ListBuffers>,
    /// A one-word stand-in bound where a frame without lists binds no list buffers.
    no_lists: Buffer,
}

/// Buffers of the lists ending.
struct ListBuffers {
    /// Per pixel the kept fragments, then (scanned in place) their offsets; `pixels + 1` words.
    offsets: Buffer,
    scratch: ScanScratch,
    /// The fragments, 24 bytes each, as many as the segment list holds.
    fragments: Buffer,
    offsets_host: Buffer,
    fragments_host: Buffer,
}

impl ListBuffers {
    fn new(ctx: &Context, pixels: u64, capacity: u64) -> Result<ListBuffers, FrameError> {
        let bytes = capacity.max(1) * size_of::<ListFragment>() as u64;
        let limit = ctx.features().max_storage_buffer_range;
        if bytes > limit {
            return Err(FrameError::TooLarge {
                what: "fragment lists",
                bytes,
                limit,
            });
        }
        Ok(ListBuffers {
            offsets: ctx.alloc_uninit((pixels + 1) * 4, "frame list offsets")?,
            scratch: ScanScratch::new(ctx, pixels + 1)?,
            fragments: ctx.alloc_uninit(bytes, "frame fragment lists")?,
            offsets_host: ctx.staging_buffer(
                (pixels + 1) * 4,
                false,
                "frame list offsets (readback)",
            )?,
            fragments_host: ctx.staging_buffer(bytes, false, "frame fragment lists (readback)")?,
        })
    }

    fn bytes(&self) -> u64 {
        self.offsets.len_bytes() + self.fragments.len_bytes()
    }
}

impl FrameBuffers {
    /// Device bytes held.
    pub fn bytes(&self) -> u64 {
        [
            &self.camera,
            &self.counts,
            &self.hits,
            &self.hit_at,
            &self.total,
            &self.segments,
            &self.fragments,
            &self.results,
            &self.ranges,
            &self.args,
            &self.ids,
            &self.pixels,
            &self.stats,
        ]
        .iter()
        .map(|b| b.len_bytes())
        .sum::<u64>()
            + self.lists.as_ref().map_or(0, ListBuffers::bytes)
    }

    /// Segments the buffers hold.
    pub fn capacity(&self) -> u64 {
        self.capacity
    }

    fn new(
        ctx: &Context,
        width: u32,
        height: u32,
        n_clusters: usize,
        capacity: u64,
    ) -> Result<FrameBuffers, FrameError> {
        let pixels = width as u64 * height as u64;
        let limit = ctx.features().max_storage_buffer_range;
        let slots = n_clusters as u64 * pixels + 1;
        for (what, bytes) in [
            ("per-(cluster, pixel) segment counts", slots * 4),
            ("segment list", capacity * size_of::<GpuSegment>() as u64),
            ("composited pixels", pixels * size_of::<PixelOut>() as u64),
        ] {
            if bytes > limit {
                return Err(FrameError::TooLarge { what, bytes, limit });
            }
        }
        if slots > u32::MAX as u64 || capacity > u32::MAX as u64 {
            return Err(FrameError::TooLarge {
                what: "segment indices (32-bit)",
                bytes: slots.max(capacity) * 4,
                limit: u32::MAX as u64 * 4,
            });
        }
        let nc = n_clusters.max(1) as u64;
        Ok(FrameBuffers {
            width,
            height,
            n_clusters,
            capacity,
            camera_host: ctx.staging_buffer(
                RAY_CAMERA_BYTES as u64,
                true,
                "frame camera (staging)",
            )?,
            camera: ctx.alloc_uninit(RAY_CAMERA_BYTES as u64, "frame camera")?,
            counts: ctx.alloc_uninit(slots * 4, "frame segment counts")?,
            // The traversal's count pass keeps each ray's segments here for the write pass; the
            // frame's capacity holds every segment of a frame that fits.
            hits: ctx.alloc_uninit(capacity.max(1) * 32, "frame traversal hits")?,
            hit_at: ctx.alloc_uninit(slots * 4, "frame traversal hit index")?,
            scratch: ScanScratch::new(ctx, slots)?,
            total: ctx.alloc_uninit(4 * WALK_TOTAL_WORDS, "frame traversal totals")?,
            segments: ctx.alloc_uninit(capacity.max(1) * 32, "frame segments")?,
            fragments: ctx.alloc_uninit(capacity.max(1) * 32, "frame fragments")?,
            results: ctx.alloc_uninit(capacity.max(1) * 32, "frame march results")?,
            ranges: ctx.alloc_uninit((nc + 1) * 16, "frame march ranges")?,
            args: ctx.alloc_uninit(16, "frame march dispatch arguments")?,
            cparams: ctx.alloc_uninit(nc * CPARAMS_BYTES, "frame cluster parameters")?,
            cparams_staging: ctx.staging_buffer(
                nc * CPARAMS_BYTES,
                true,
                "frame cluster parameters (staging)",
            )?,
            ids: ctx.alloc_uninit(nc * 4, "frame cluster ids")?,
            ids_staging: ctx.staging_buffer(nc * 4, true, "frame cluster ids (staging)")?,
            ids_now: None,
            origins: ctx.alloc_uninit(32, "frame eye elements (none)")?,
            pixels: ctx.alloc_uninit(pixels * 32, "frame pixels")?,
            pixels_host: ctx.staging_buffer(pixels * 32, false, "frame pixels (readback)")?,
            stats: ctx.alloc_uninit(32, "frame totals")?,
            small_host: ctx.staging_buffer(SMALL_WORDS * 4, false, "frame totals (readback)")?,
            tf: ctx.alloc_uninit(TF_BYTES, "frame transfer function")?,
            tf_staging: ctx.staging_buffer(TF_BYTES, true, "frame transfer function (staging)")?,
            tf_now: None,
            lists: None,
            no_lists: ctx.alloc_uninit(16, "frame lists (none)")?,
        })
    }
}

/// The device frame's pipelines, made once per context.
pub struct DeviceFrame {
    count: Arc<Pipeline>,
    write: Arc<Pipeline>,
    scanner: Scanner,
    march: Arc<Pipeline>,
    args: Pipeline,
    composite: Pipeline,
    list_count: Pipeline,
}

/// What one device frame renders.
pub struct FrameInputs<'a> {
    /// The clusters' shells (index = cluster index).
    pub shells: &'a [GpuShell],
    /// The clusters' marching data, same order.
    pub clusters: &'a [GpuCluster],
    /// The clusters' ids, same order (the compositor's tie order).
    pub cluster_ids: &'a [u32],
    /// World position of the eye.
    pub eye: [f64; 3],
    /// Image size.
    pub width: u32,
    /// Image size.
    pub height: u32,
    /// The pixel rule of the frame's rays (`width × height`, [`crate::rays::Rays::camera`]).
    pub camera: RayCamera,
    /// Marching parameters.
    pub march: &'a GpuMarchParams,
    /// Traversal bounds.
    pub traverse: TraverseParams,
    /// Per cluster, the pixels whose rays can meet its box (`[x0, y0, width, height]`, width 0:
    /// none), or `None` for every pixel; `None` here: every pixel for every cluster.
    pub pixel_rects: Option<&'a [Option<[u32; 4]>]>,
    /// End in fragment lists for the MPI compositor ([`FrameOutput::lists`]) as well as the
    /// composited pixels.
    pub lists: bool,
}

impl DeviceFrame {
    /// Builds the frame's own pipelines (scan, arguments, compositor) around the compute walk's
    /// and the marcher's, which the per-stage path built already.
    pub fn new(
        ctx: &Context,
        traverser: &crate::traverse::Traverser,
        marcher: &crate::march::Marcher,
    ) -> Result<DeviceFrame, FrameError> {
        let (count, write) = traverser.walk_pipelines();
        Ok(DeviceFrame {
            count,
            write,
            scanner: Scanner::new(ctx)?,
            march: marcher.pipeline(),
            args: ctx.compute_pipeline(
                &spirv_words(shaders::FRAME_ARGS),
                "march_args",
                3,
                size_of::<FrameArgsPush>() as u32,
            )?,
            composite: ctx.compute_pipeline(
                &spirv_words(shaders::COMPOSITE_FRAME),
                "composite",
                8,
                size_of::<CompositePush>() as u32,
            )?,
            list_count: ctx.compute_pipeline(
                &spirv_words(shaders::COMPOSITE_FRAME),
                "list_count",
                8,
                size_of::<CompositePush>() as u32,
            )?,
        })
    }

    /// Renders one frame in one submission (two if the segments outgrew the buffers: the
    /// frame is then redone with them grown). `bufs` holds the frame buffers between calls.
    pub fn render(
        &self,
        ctx: &Context,
        bufs: &mut Option<FrameBuffers>,
        inp: &FrameInputs,
    ) -> Result<FrameOutput, FrameError> {
        let nc = inp.shells.len();
        if nc > MAX_FRAME_CLUSTERS {
            return Err(FrameError::TooManyClusters(nc));
        }
        if inp.clusters.len() != nc || inp.cluster_ids.len() != nc {
            return Err(FrameError::Inputs(format!(
                "{nc} shells, {} clusters, {} ids",
                inp.clusters.len(),
                inp.cluster_ids.len()
            )));
        }
        let pixels = inp.width as u64 * inp.height as u64;
        let mut submissions = 0u64;
        let limit_segments = ctx.features().max_storage_buffer_range / 32;
        let mut regrown = 0;
        loop {
            let fits = bufs.as_ref().is_some_and(|b| {
                b.width == inp.width && b.height == inp.height && b.n_clusters == nc
            });
            if !fits {
                let cap = bufs
                    .as_ref()
                    .map_or(2 * pixels, |b| b.capacity)
                    .clamp(1024, limit_segments.max(1024));
                *bufs = None; // free the old ones first
                *bufs = Some(FrameBuffers::new(ctx, inp.width, inp.height, nc, cap)?);
            }
            let b = bufs.as_mut().expect("allocated above");
            let (mut out, total) = self.record_and_submit(ctx, b, inp)?;
            submissions += 1;
            if total <= b.capacity {
                out.regrown = regrown;
                out.submissions = submissions;
                return Ok(out);
            }
            if regrown >= 2 || b.capacity >= limit_segments {
                return Err(FrameError::TooLarge {
                    what: "segment list",
                    bytes: total * 32,
                    limit: ctx.features().max_storage_buffer_range,
                });
            }
            let cap = (total + total / 4).min(limit_segments);
            tracing::info!(
                segments = total,
                old_capacity = b.capacity,
                new_capacity = cap,
                "shellmarch-gpu: device frame: segments outgrew the frame buffers; regrowing and redoing the frame"
            );
            let (w, h) = (b.width, b.height);
            *bufs = None;
            *bufs = Some(FrameBuffers::new(ctx, w, h, nc, cap)?);
            regrown += 1;
        }
    }

    fn record_and_submit(
        &self,
        ctx: &Context,
        b: &mut FrameBuffers,
        inp: &FrameInputs,
    ) -> Result<(FrameOutput, u64), FrameError> {
        let t_record = std::time::Instant::now();
        let nc = inp.shells.len();
        let (w, h) = (inp.width, inp.height);
        let pixels = w * h;
        let cap = b.capacity as u32;
        // Host-side inputs of this frame, staged and copied in the frame's submission: the
        // camera always, the cluster ids and the transfer function when they changed.
        if inp.camera.width != w || inp.camera.height != h {
            return Err(FrameError::Inputs(format!(
                "camera of {}x{} for an image of {w}x{h}",
                inp.camera.width, inp.camera.height
            )));
        }
        b.camera_host.write(&[inp.camera]);
        let ids_changed = b.ids_now.as_deref() != Some(inp.cluster_ids);
        if ids_changed {
            b.ids_staging.write(inp.cluster_ids);
            b.ids_now = Some(inp.cluster_ids.to_vec());
        }
        let tf = tf_words(inp.march);
        let tf_changed = b.tf_now.as_ref() != Some(&tf);
        if tf_changed {
            if tf.len() as u64 * 4 > TF_BYTES {
                return Err(FrameError::Inputs(format!(
                    "{} transfer-function words, at most {}",
                    tf.len(),
                    TF_BYTES / 4
                )));
            }
            b.tf_staging.write(&tf);
            b.tf_now = Some(tf);
        }
        let cparams: Vec<ClusterParams> = inp
            .clusters
            .iter()
            .map(|c| c.params(inp.eye, inp.march))
            .collect();
        b.cparams_staging.write(&cparams);
        if inp.lists && b.lists.is_none() {
            b.lists = Some(ListBuffers::new(ctx, pixels as u64, b.capacity)?);
        }
        let tf_buf = &b.tf;
        if inp.pixel_rects.is_some_and(|r| r.len() != nc) {
            return Err(FrameError::Inputs("one pixel rectangle per cluster".into()));
        }
        let rect = |c: usize| -> Option<[u32; 4]> {
            let r = inp.pixel_rects.and_then(|r| r[c])?;
            // Clamped to the image (x0, y0 below 2^16: the shader packs them).
            let x0 = r[0].min(w);
            let y0 = r[1].min(h);
            Some([x0, y0, r[2].min(w - x0), r[3].min(h - y0)])
        };
        let active: Vec<usize> = (0..nc)
            .filter(|&c| inp.shells[c].triangles() > 0 && rect(c).is_none_or(|r| r[2] * r[3] > 0))
            .collect();
        if w >= 1 << 16 || h >= 1 << 16 {
            return Err(FrameError::Inputs(format!(
                "image {w}x{h}: at most 65535 a side"
            )));
        }
        let groups_px = ctx.groups_for(pixels as u64, WG);
        let groups_of = |c: usize| match rect(c) {
            Some(r) => ctx.groups_for(r[2] as u64 * r[3] as u64, WG),
            None => groups_px,
        };
        let push_trav = |c: usize, capacity: u32| -> [u8; TRAV_PARAMS_BYTES] {
            let mut p = inp.shells[c].params_at(
                inp.eye,
                w,
                h,
                c as u32,
                nc as u32,
                &inp.traverse,
                capacity,
            );
            p.slot_layout = 1;
            if let Some(r) = rect(c) {
                p.rect_x0y0 = r[0] | r[1] << 16;
                p.rect_width = r[2];
                p.rect_height = r[3];
            }
            bytemuck::cast(p)
        };

        let mut rec = ctx.recording("device frame")?;
        rec.copy(&b.camera_host, 0, &b.camera, 0, RAY_CAMERA_BYTES as u64);
        rec.copy(
            &b.cparams_staging,
            0,
            &b.cparams,
            0,
            nc as u64 * CPARAMS_BYTES,
        );
        if ids_changed {
            rec.copy(&b.ids_staging, 0, &b.ids, 0, nc as u64 * 4);
        }
        if tf_changed {
            rec.copy(&b.tf_staging, 0, &b.tf, 0, TF_BYTES);
        }
        rec.fill(&b.origins, u32::MAX);
        rec.fill(&b.counts, 0);
        rec.fill(&b.total, 0);
        rec.fill(&b.stats, 0);
        rec.barrier();
        rec.mark("upload");
        for &c in &active {
            let s = &inp.shells[c];
            rec.dispatch(
                &self.count,
                &[
                    Bind::from(s.nodes()),
                    Bind::from(s.tris()),
                    Bind::from(&b.camera),
                    Bind::from(&b.counts),
                    Bind::from(&b.segments),
                    Bind::from(&b.total),
                    Bind::from(&b.hits),
                    Bind::from(&b.hit_at),
                ],
                &push_trav(c, 0),
                groups_of(c),
                "traverse.count",
            )?;
        }
        rec.barrier();
        rec.mark("traverse.count");
        self.scanner.record(&mut rec, &b.counts, &b.scratch)?;
        rec.mark("scan");
        for &c in &active {
            let s = &inp.shells[c];
            rec.dispatch(
                &self.write,
                &[
                    Bind::from(s.nodes()),
                    Bind::from(s.tris()),
                    Bind::from(&b.camera),
                    Bind::from(&b.counts),
                    Bind::from(&b.segments),
                    Bind::from(&b.total),
                    Bind::from(&b.hits),
                    Bind::from(&b.hit_at),
                ],
                &push_trav(c, cap),
                groups_of(c),
                "traverse.write",
            )?;
        }
        rec.barrier();
        rec.mark("traverse.write");
        let args_push = FrameArgsPush {
            pixel_count: pixels,
            n_clusters: nc as u32,
            capacity: cap,
            max_groups_x: ctx.features().max_compute_workgroup_count[0].min(65_535),
            march_workgroup: MARCH_WG,
            pad: [0; 3],
        };
        rec.dispatch(
            &self.args,
            &[
                Bind::from(&b.counts),
                Bind::from(&b.ranges),
                Bind::from(&b.args),
            ],
            bytemuck::bytes_of(&args_push),
            [1, 1, 1],
            "march.args",
        )?;
        rec.barrier();
        // One dispatch over every cluster's segments: cluster c in slot c, each workgroup within
        // one cluster.
        if !active.is_empty() {
            let push = GpuCluster::push(cap, pixels, inp.march, SLOT_BY_SEGMENT, nc as u32);
            let clusters: Vec<&GpuCluster> = inp.clusters.iter().collect();
            let bufs = march_binds(
                [&b.segments, &b.camera],
                &clusters,
                [tf_buf, &b.fragments, &b.results],
                [&b.origins, &b.ranges, &b.cparams],
            );
            let binds: Vec<Bind> = bufs.into_iter().map(Bind::from).collect();
            rec.dispatch_indirect(
                &self.march,
                &binds,
                bytemuck::bytes_of(&push),
                &b.args,
                0,
                "march",
            )?;
        }
        rec.barrier();
        rec.mark("march");
        let cpush = CompositePush {
            pixel_count: pixels,
            n_clusters: nc as u32,
            capacity: cap,
            zero: 0,
            lists: inp.lists as u32,
            list_capacity: if inp.lists { cap } else { 0 },
            pad: [0; 2],
        };
        let (list_offsets, list_frags) = match &b.lists {
            Some(l) if inp.lists => (&l.offsets, &l.fragments),
            _ => (&b.no_lists, &b.no_lists),
        };
        let comp_binds = [
            Bind::from(&b.counts),
            Bind::from(&b.fragments),
            Bind::from(&b.results),
            Bind::from(&b.ids),
            Bind::from(&b.pixels),
            Bind::from(&b.stats),
            Bind::from(list_offsets),
            Bind::from(list_frags),
        ];
        if let (true, Some(l)) = (inp.lists, &b.lists) {
            rec.fill(&l.offsets, 0);
            rec.barrier();
            rec.dispatch(
                &self.list_count,
                &comp_binds,
                bytemuck::bytes_of(&cpush),
                groups_px,
                "lists.count",
            )?;
            rec.barrier();
            self.scanner.record(&mut rec, &l.offsets, &l.scratch)?;
            rec.mark("lists.scan");
        }
        rec.dispatch(
            &self.composite,
            &comp_binds,
            bytemuck::bytes_of(&cpush),
            groups_px,
            "composite",
        )?;
        rec.barrier();
        rec.mark("composite");
        if let (true, Some(l)) = (inp.lists, &b.lists) {
            rec.copy(&l.offsets, 0, &l.offsets_host, 0, (pixels as u64 + 1) * 4);
            rec.copy(
                &l.fragments,
                0,
                &l.fragments_host,
                0,
                l.fragments.len_bytes(),
            );
        }
        rec.copy(&b.pixels, 0, &b.pixels_host, 0, pixels as u64 * 32);
        rec.copy(&b.stats, 0, &b.small_host, 0, 32);
        rec.copy(
            &b.counts,
            nc as u64 * pixels as u64 * 4,
            &b.small_host,
            32,
            4,
        );
        rec.copy(&b.total, 0, &b.small_host, 36, 8);
        rec.mark("download");
        let record_ms = t_record.elapsed().as_secs_f64() * 1e3;
        let times = rec.submit()?;
        let t_read = std::time::Instant::now();

        let small: Vec<u32> = b.small_host.read(SMALL_WORDS as usize);
        let total = small[8] as u64;
        let totals = FrameTotals {
            segments: total,
            composited: small[0] as u64,
            element_steps: small[1] as u64 | (small[2] as u64) << 32,
            lost: small[3] as u64,
            recovered: small[4] as u64,
            nudges: small[5] as u64 | (small[6] as u64) << 32,
            max_steps_per_segment: small[7],
            pass_mismatches: small[10] as u64,
        };
        let lists = match &b.lists {
            Some(l) if inp.lists && total <= b.capacity => {
                let offsets: Vec<u32> = l.offsets_host.read(pixels as usize + 1);
                let n = (offsets[pixels as usize] as u64).min(b.capacity) as usize;
                let src: &[ListFragment] = l.fragments_host.mapped_as(n);
                let mut fragments = vec![ListFragment::default(); n];
                {
                    use rayon::prelude::*;
                    fragments
                        .par_chunks_mut(16384)
                        .zip(src.par_chunks(16384))
                        .for_each(|(d, s)| d.copy_from_slice(s));
                }
                Some(FrameLists { offsets, fragments })
            }
            _ => None,
        };
        let out = FrameOutput {
            lists,
            // Read back in parallel: the readback memory is uncached on some devices (NVIDIA:
            // 32 MB took 17-25 ms on one thread).
            pixels: if total <= b.capacity {
                use rayon::prelude::*;
                let src: &[PixelOut] = b.pixels_host.mapped_as(pixels as usize);
                let mut v = vec![PixelOut::default(); src.len()];
                v.par_chunks_mut(16384)
                    .zip(src.par_chunks(16384))
                    .for_each(|(d, s)| d.copy_from_slice(s));
                v
            } else {
                Vec::new()
            },
            totals,
            stages_ms: times
                .stages
                .iter()
                .map(|(k, v)| (k.clone(), v.unwrap_or(0.0)))
                .collect(),
            submit_ms: times.wall_ms,
            record_ms,
            readback_ms: 0.0,
            regrown: 0,
            submissions: 0,
        };
        let mut out = out;
        out.readback_ms = t_read.elapsed().as_secs_f64() * 1e3;
        Ok((out, total))
    }
}
