//! One frame on the Vulkan path: GPU shell traversal (compute BVH walk) → GPU element marching
//! → fragments in the same per-pixel store as the CPU path, so compositing is shared.

use crate::camera::Camera;
use crate::frame::{FrameDiag, FrameStats};
use crate::prepare::PreparedCluster;
use shellmarch_composite::{Fragment, FragmentPolicy, FragmentStore, Image, PixelLists};
use shellmarch_gpu::frame::{
    DeviceFrame, FrameBuffers, FrameError, FrameInputs, MAX_FRAME_CLUSTERS,
};
use shellmarch_gpu::march::{GpuCluster, GpuMarchParams, MarchError, Marcher};
use shellmarch_gpu::options::TraversalOptions;
use shellmarch_gpu::traverse::{
    choose_for, GpuShell, Traversal, TraversalChoice, TraverseError, TraverseParams, Traverser,
};
use shellmarch_march::MarchParams;
use shellmarch_mesh::GpuFrame;
use shellmarch_vk::{Context, ContextOptions, DeviceRequest, VkError};
use std::time::Instant;

mod lists;

/// Why opening the device, uploading a scene or rendering a frame on it failed. Each variant's
/// text says only its own part; the error it wraps is its source.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum GpuFrameError {
    /// The Vulkan layer failed (opening the device).
    #[error(transparent)]
    Vk(#[from] VkError),
    /// The traversal failed (its pipelines or a traversal run).
    #[error(transparent)]
    Traverse(#[from] TraverseError),
    /// The marcher failed (its pipeline, the march parameters, a scalar replacement).
    #[error(transparent)]
    March(#[from] MarchError),
    /// The whole-frame-on-the-device path failed.
    #[error(transparent)]
    Frame(#[from] FrameError),
    /// A cluster's shell (BVH layout) could not be uploaded.
    #[error("cluster {cluster}: shell upload")]
    ShellUpload { cluster: u32, source: TraverseError },
    /// A cluster's marching data could not be uploaded.
    #[error("cluster {cluster}: upload")]
    ClusterUpload { cluster: u32, source: MarchError },
    /// Marching a cluster's segments failed.
    #[error("cluster {cluster}: march")]
    ClusterMarch { cluster: u32, source: MarchError },
    /// A cluster index past the uploaded clusters.
    #[error("no uploaded cluster {0}")]
    NoCluster(usize),
    /// A frame was asked for before any cluster was uploaded.
    #[error("no clusters uploaded")]
    NotUploaded,
    /// The device frame's fragment lists broke the compositor's invariants.
    #[error("device frame: fragment lists")]
    Lists(#[source] shellmarch_composite::ListsError),
    /// A device frame that was to end in fragment lists brought none back.
    #[error("device frame: no fragment lists came back")]
    NoLists,
}

/// A frame rendered and composited wholly on the device ([`GpuScene::render_image`]).
pub struct DeviceImage {
    pub image: Image,
    pub diag: FrameDiag,
    pub stats: FrameStats,
    /// GPU stage times (ms) by name.
    pub stages_ms: Vec<(String, f64)>,
    pub report: DeviceFrameReport,
}

/// This rank's fragment lists from the GPU ([`GpuScene::render_fragments`]).
pub struct GpuFragments {
    pub lists: PixelLists,
    pub diag: FrameDiag,
    pub stats: FrameStats,
    /// GPU stage times (ms) by name.
    pub stages_ms: Vec<(String, f64)>,
}

/// A device frame's counters and report entries, from its totals and stage times (`t0`: when
/// the frame began; `host_s`: host time turning the download into the frame's result).
fn frame_accounts(
    out: &shellmarch_gpu::frame::FrameOutput,
    t0: Instant,
    frame_buffer_bytes: u64,
    host_s: f64,
) -> (FrameStats, DeviceFrameReport) {
    let t = &out.totals;
    let kernels_ms: f64 = out.stages_ms.iter().map(|(_, v)| v).sum();
    let stage = |names: &[&str]| -> f64 {
        out.stages_ms
            .iter()
            .filter(|(k, _)| names.contains(&k.as_str()))
            .map(|(_, v)| v / 1e3)
            .sum()
    };
    let stats = FrameStats {
        segments: t.segments,
        element_steps: t.element_steps,
        lost_segments: t.lost + t.pass_mismatches + (t.segments - t.composited.min(t.segments)),
        recovered_segments: t.recovered,
        nudges: t.nudges,
        traversal_lost_segments: t.pass_mismatches,
        max_segment_steps: t.max_steps_per_segment,
        traversal_s: stage(&["traverse.count", "scan", "traverse.write"]),
        marching_s: stage(&["march"]),
    };
    let report = DeviceFrameReport {
        submissions: out.submissions,
        frame_wall_s: t0.elapsed().as_secs_f64(),
        frame_kernels_s: kernels_ms / 1e3,
        regrown: out.regrown,
        max_steps_per_segment: t.max_steps_per_segment,
        frame_buffer_bytes,
        submit_s: out.submit_ms / 1e3,
        record_s: out.record_ms / 1e3,
        readback_s: out.readback_ms / 1e3,
        host_image_s: host_s,
    };
    (stats, report)
}

/// Device and per-cluster device data, made once per loaded mesh.
pub struct GpuScene {
    pub ctx: Context,
    pub traversal: TraversalChoice,
    traverser: Traverser,
    /// The traversal's knobs (`TraversalOptions::rewalk`).
    traverse: TraverseParams,
    marcher: Marcher,
    shells: Vec<GpuShell>,
    clusters: Vec<GpuCluster>,
    /// The whole-frame-on-the-device pipelines and their frame buffers (kept between frames).
    device_frame: DeviceFrame,
    frame_buffers: std::sync::Mutex<Option<FrameBuffers>>,
    pub upload_s: f64,
    pub device_bytes: u64,
}

/// What a device frame ([`GpuScene::render_image`]) adds to the report.
#[derive(Clone, Debug, Default)]
pub struct DeviceFrameReport {
    /// Queue submissions of the frame (1, or 2 when the buffers were regrown).
    pub submissions: u64,
    /// Host wall time of the frame's submission, s.
    pub frame_wall_s: f64,
    /// Sum of the frame's GPU stage times, s.
    pub frame_kernels_s: f64,
    /// Frames redone with grown buffers.
    pub regrown: u32,
    /// The most element steps one segment took.
    pub max_steps_per_segment: u32,
    /// Device bytes of the frame buffers.
    pub frame_buffer_bytes: u64,
    /// Host wall time of the frame's submission (staging writes, submit, fence), s.
    pub submit_s: f64,
    /// Host time turning the downloaded pixels into the image, s.
    pub host_image_s: f64,
    /// Host time staging (the pixel directions made in place) and recording the frame, s.
    pub record_s: f64,
    /// Host time reading the pixels back from the staging buffer, s.
    pub readback_s: f64,
}

/// Devices this process has opened, by what chose them: a process opens each device once and
/// keeps it for later renders (an in-situ solver rendering every N steps, a test binary
/// rendering many scenes). That also keeps the process at one device: a driver has crashed
/// (SIGSEGV) with several devices created, used and destroyed by concurrent threads.
static OPENED: std::sync::Mutex<Vec<(String, Context)>> = std::sync::Mutex::new(Vec::new());

/// Opens a Vulkan device for this rank (or returns the one this process opened before with the
/// same choice; a device whose work timed out is replaced). Under `mpirun`, ranks on one host
/// take GPUs by their local rank ([`ContextOptions::local_rank`]) unless `options.device` names
/// one; several ranks may share a GPU. `allow_software`: lavapipe is acceptable (only when
/// asked for). `options` come from [`ContextOptions::from_env`] in the program.
pub fn open_device(
    allow_software: bool,
    options: &ContextOptions,
) -> Result<Context, GpuFrameError> {
    let key = format!("software={allow_software} {options:?}");
    let mut opened = OPENED.lock().unwrap_or_else(|e| e.into_inner());
    opened.retain(|(_, c)| !c.is_hung());
    if let Some((_, c)) = opened.iter().find(|(k, _)| *k == key) {
        tracing::info!(
            "Vulkan device {} ({}), opened earlier in this process, reused",
            c.features().device_name,
            c.features().driver_name
        );
        return Ok(c.clone());
    }
    let ctx = open_device_uncached(allow_software, options)?;
    opened.push((key, ctx.clone()));
    Ok(ctx)
}

fn open_device_uncached(
    allow_software: bool,
    options: &ContextOptions,
) -> Result<Context, GpuFrameError> {
    let req = DeviceRequest {
        allow_software,
        name_contains: None,
    };
    if let (None, Some(lr)) = (&options.device, options.local_rank) {
        // Device index = local rank; with fewer GPUs than local ranks the index wraps down
        // onto a shared GPU.
        for k in (0..=lr).rev() {
            let by_rank = ContextOptions {
                device: Some(k.to_string()),
                ..options.clone()
            };
            if let Ok(ctx) = Context::with_options(&req, &by_rank) {
                if !ctx.features().is_software || allow_software {
                    return Ok(ctx);
                }
            }
        }
    }
    Ok(Context::with_options(&req, options)?)
}

impl GpuScene {
    /// Uploads every prepared cluster (shell BVH layout and marching data). `traversal`: the one
    /// the scene names (`render.traversal`), or `None` for the probe's choice ([`choose_for`],
    /// with the traversal `opts` names); `opts` also says how it runs.
    pub fn new(
        ctx: Context,
        prepared: &[PreparedCluster],
        quantum_exp: i32,
        traversal: Option<Traversal>,
        opts: &TraversalOptions,
    ) -> Result<GpuScene, GpuFrameError> {
        let t = Instant::now();
        let (traversal, traverser) = match traversal {
            Some(want) => (
                TraversalChoice {
                    traversal: want,
                    reason: if want == Traversal::RtPipeline
                        && !shellmarch_gpu::traverse::rt_pipeline_proven_on(ctx.features())
                    {
                        let why = format!(
                            "rt_pipeline on {} (render.traversal; not preferred on this device: \
                             on NVIDIA it is slower than the compute walk, runs outside the \
                             device frame and differs from the CPU traversal on a few segments \
                             per million at scale, see docs/performance.md; `auto` would pick \
                             the compute walk)",
                            ctx.features().device_name
                        );
                        tracing::warn!("{why}");
                        why
                    } else {
                        format!(
                            "{} on {} (render.traversal)",
                            want.name(),
                            ctx.features().device_name
                        )
                    },
                },
                Traverser::with_options(&ctx, want, opts)?,
            ),
            None => {
                let c = choose_for(&ctx, opts);
                let tr = Traverser::new(&ctx, opts)?;
                let c = if tr.traversal() == c.traversal {
                    c
                } else {
                    TraversalChoice {
                        traversal: tr.traversal(),
                        reason: format!(
                            "{} on {} ({} listed but could not be enabled)",
                            tr.traversal().name(),
                            ctx.features().device_name,
                            c.traversal.name()
                        ),
                    }
                };
                (c, tr)
            }
        };
        let marcher = Marcher::new(&ctx)?;
        let mut shells = Vec::new();
        let mut clusters = Vec::new();
        let mut device_bytes = 0;
        for p in prepared {
            let frame = GpuFrame::for_cluster(&p.bounds, quantum_exp);
            shells.push(
                GpuShell::upload(&ctx, &p.bvh, &p.cluster, &p.topo, &frame).map_err(|source| {
                    GpuFrameError::ShellUpload {
                        cluster: p.cluster.id,
                        source,
                    }
                })?,
            );
            // The compacted records, connectivity and shell faces; no element arrays.
            let gc =
                GpuCluster::upload(&ctx, p.cluster.id, &p.marcher(), &frame).map_err(|source| {
                    GpuFrameError::ClusterUpload {
                        cluster: p.cluster.id,
                        source,
                    }
                })?;
            device_bytes += gc.bytes();
            clusters.push(gc);
        }
        let device_frame = DeviceFrame::new(&ctx, &traverser, &marcher)?;
        Ok(GpuScene {
            ctx,
            traversal,
            traverser,
            traverse: TraverseParams {
                rewalk: opts.rewalk,
                ..TraverseParams::default()
            },
            marcher,
            shells,
            clusters,
            device_frame,
            frame_buffers: std::sync::Mutex::new(None),
            upload_s: t.elapsed().as_secs_f64(),
            device_bytes,
        })
    }

    /// Why this frame cannot run wholly on the device ([`GpuScene::render_image`]), or `None`.
    pub fn device_frame_blocker(&self, prepared: &[PreparedCluster]) -> Option<String> {
        if self.traversal.traversal != Traversal::ComputeBvh {
            return Some(format!(
                "the device frame runs the compute walk; traversal {} runs the per-stage path",
                self.traversal.traversal.name()
            ));
        }
        if prepared.len() > MAX_FRAME_CLUSTERS {
            return Some(format!(
                "{} clusters on this rank, the device compositor merges at most {MAX_FRAME_CLUSTERS}",
                prepared.len()
            ));
        }
        None
    }

    /// One device frame of this rank's clusters (`lists`: ending in fragment lists as well),
    /// and the bytes of the frame buffers it used.
    fn run_device_frame(
        &self,
        prepared: &[PreparedCluster],
        cam: &Camera,
        prm: &MarchParams,
        lists: bool,
    ) -> Result<(shellmarch_gpu::frame::FrameOutput, u64), GpuFrameError> {
        let gen = cam.basis();
        let gprm = GpuMarchParams::new(prm)?;
        let ids: Vec<u32> = prepared.iter().map(|p| p.cluster.id).collect();
        // Rays are traced only where a cluster's box can be seen: 2 pixels of margin cover the
        // f32 rounding of rays and the BVH's padded boxes many times over.
        let rects: Vec<Option<[u32; 4]>> = prepared
            .iter()
            .map(|p| gen.pixel_rect(&p.bounds, 2.0))
            .collect();
        let mut bufs = self.frame_buffers.lock().unwrap_or_else(|e| e.into_inner());
        let out = self.device_frame.render(
            &self.ctx,
            &mut bufs,
            &FrameInputs {
                shells: &self.shells,
                clusters: &self.clusters,
                cluster_ids: &ids,
                eye: gen.eye,
                width: cam.width,
                height: cam.height,
                camera: gen.gpu_rays().camera,
                march: &gprm,
                traverse: self.traverse,
                pixel_rects: Some(&rects),
                lists,
            },
        )?;
        Ok((out, bufs.as_ref().map_or(0, |b| b.bytes())))
    }

    /// Renders and composites this rank's clusters wholly on the device, in one submission
    /// (`shellmarch_gpu::frame`), for a single rank with `fragments = "all"` and the deep
    /// compositor; see [`GpuScene::device_frame_blocker`] for when it cannot.
    pub fn render_image(
        &self,
        prepared: &[PreparedCluster],
        cam: &Camera,
        prm: &MarchParams,
    ) -> Result<DeviceImage, GpuFrameError> {
        let (w, h) = (cam.width, cam.height);
        let t0 = Instant::now();
        let (out, frame_buffer_bytes) = self.run_device_frame(prepared, cam, prm, false)?;
        let t_read = Instant::now();
        let img = {
            use rayon::prelude::*;
            Image {
                width: w,
                height: h,
                rgba: out.pixels.par_iter().map(|p| p.rgba).collect(),
                depth: out.pixels.par_iter().map(|p| p.depth).collect(),
                fragments: out.pixels.par_iter().map(|p| p.fragments).collect(),
            }
        };
        let steps: Vec<u32> = {
            use rayon::prelude::*;
            out.pixels.par_iter().map(|p| p.steps).collect()
        };
        let host_image_s = t_read.elapsed().as_secs_f64();
        let (stats, rep) = frame_accounts(&out, t0, frame_buffer_bytes, host_image_s);
        Ok(DeviceImage {
            image: img,
            diag: FrameDiag { steps },
            stats,
            stages_ms: out.stages_ms,
            report: rep,
        })
    }

    /// Renders this rank's clusters into per-pixel fragment lists on the GPU. Returns also the
    /// GPU stage times (ms) by name.
    pub fn render_fragments(
        &self,
        prepared: &[PreparedCluster],
        cam: &Camera,
        prm: &MarchParams,
        policy: FragmentPolicy,
    ) -> Result<GpuFragments, GpuFrameError> {
        let gen = cam.basis();
        let (w, h) = (cam.width, cam.height);
        let gprm = GpuMarchParams::new(prm)?;
        let t0 = Instant::now();
        let rays = gen.gpu_rays();
        let (segs, timings, tstats) =
            self.traverser
                .run_stats(&self.ctx, &self.shells, &rays, &self.traverse)?;
        let traversal_s = t0.elapsed().as_secs_f64();
        let mut gpu_ms: Vec<(String, f64)> =
            timings.0.iter().map(|(k, v)| (k.clone(), *v)).collect();
        // Segments the traversal itself knows it lost (the ray-tracing pipeline's dropped exits,
        // give-ups and missed exits, RtDiag::lost) count as lost segments: no entry face found;
        // so do slots whose write pass disagreed with the count pass (segments shifted/dropped).
        let traversal_lost = tstats.lost + tstats.pass_mismatches;
        let mut lost = traversal_lost;
        // Eye inside a cluster: the traversal flags the segment (SEGMENT_EYE_INSIDE with the
        // shell face the ray leaves by) and the marcher walks back from there to the eye's
        // element on the device, then marches from the eye.
        let t1 = Instant::now();
        let gcam = rays;
        let mut store = FragmentStore::new(w, h, policy);
        let mut steps = vec![0u32; (w * h) as usize];
        let mut element_steps = 0u64;
        let mut max_segment_steps = 0u32;
        let mut n_seg = 0u64;
        let mut recovered = 0u64;
        let mut nudges = 0u64;
        // Segments come sorted by (pixel, cluster, t_in); march them cluster by cluster.
        for (ci, gc) in self.clusters.iter().enumerate() {
            let mine: Vec<_> = segs
                .iter()
                .copied()
                .filter(|s| s.cluster as usize == ci)
                .collect();
            if mine.is_empty() {
                continue;
            }
            let out = self
                .marcher
                .march(&self.ctx, gc, &mine, &gcam, &gprm)
                .map_err(|source| GpuFrameError::ClusterMarch {
                    cluster: prepared[ci].cluster.id,
                    source,
                })?;
            if let Some(t) = &out.timing {
                if let Some(ms) = t.gpu_ms {
                    gpu_ms.push((format!("march.cluster{}", prepared[ci].cluster.id), ms));
                }
            }
            let id = prepared[ci].cluster.id;
            for (k, s) in mine.iter().enumerate() {
                let f = out.fragments[k];
                store.push(s.pixel as usize, Fragment::new(s.t_in, f.rgba, id));
                steps[s.pixel as usize] = steps[s.pixel as usize].saturating_add(out.steps[k]);
                element_steps += out.steps[k] as u64;
                max_segment_steps = max_segment_steps.max(out.steps[k]);
                lost += (out.lost[k] != 0) as u64;
                recovered += (out.recovered[k] != 0) as u64;
                nudges += out.nudges[k] as u64;
            }
            n_seg += mine.len() as u64;
        }
        let marching_s = t1.elapsed().as_secs_f64();
        let stats = FrameStats {
            segments: n_seg,
            element_steps,
            lost_segments: lost,
            recovered_segments: recovered,
            nudges,
            traversal_lost_segments: traversal_lost,
            max_segment_steps,
            traversal_s,
            marching_s,
        };
        Ok(GpuFragments {
            lists: store.finish(),
            diag: FrameDiag { steps },
            stats,
            stages_ms: gpu_ms,
        })
    }
}

impl GpuScene {
    /// Replaces the scalars of clusters `updates[..].0` on the device (as many values as
    /// uploaded, same association), in place and in one submission; nothing else is uploaded
    /// again.
    pub fn set_scalars(&mut self, updates: &[(usize, &[f64])]) -> Result<(), GpuFrameError> {
        let n = self.clusters.len();
        let mut new: Vec<Option<&[f64]>> = vec![None; n];
        for &(i, s) in updates {
            *new.get_mut(i).ok_or(GpuFrameError::NoCluster(i))? = Some(s);
        }
        let mut batch: Vec<(&mut GpuCluster, &[f64])> = self
            .clusters
            .iter_mut()
            .zip(new)
            .filter_map(|(c, s)| s.map(|s| (c, s)))
            .collect();
        Ok(shellmarch_gpu::march::update_scalars(
            &self.ctx, &mut batch,
        )?)
    }
}
