//! One frame on the Vulkan path: GPU shell traversal (compute BVH walk) → GPU element marching
//! → fragments in the same per-pixel store as the CPU path, so compositing is shared.

use crate::camera::Camera;
use crate::frame::{FrameDiag, FrameStats};
use crate::prepare::PreparedCluster;
use shellmarch_composite::{Fragment, FragmentPolicy, FragmentStore, Image, PixelLists};
use shellmarch_gpu::frame::{DeviceFrame, FrameBuffers, FrameInputs, MAX_FRAME_CLUSTERS};
use shellmarch_gpu::march::{GpuCluster, GpuMarchParams, Marcher};
use shellmarch_gpu::options::TraversalOptions;
use shellmarch_gpu::traverse::{
    choose_for, GpuShell, Traversal, TraversalChoice, TraverseParams, Traverser,
};
use shellmarch_march::MarchParams;
use shellmarch_mesh::GpuFrame;
use shellmarch_vk::{Context, ContextOptions, DeviceRequest};
use std::time::Instant;

mod lists;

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
/// rendering many scenes). That also keeps the process at one device: the NVIDIA 580 driver
/// crashed (SIGSEGV) with several devices created, used and destroyed by concurrent threads.
static OPENED: std::sync::Mutex<Vec<(String, Context)>> = std::sync::Mutex::new(Vec::new());

/// Opens a Vulkan device for this rank (or returns the one this process opened before with the
/// same choice; a device whose work timed out is replaced). Under `mpirun`, ranks on one host
/// take GPUs by their local rank ([`ContextOptions::local_rank`]) unless `options.device` names
/// one; several ranks may share a GPU. `allow_software`: lavapipe is acceptable (only when
/// asked for). `options` come from [`ContextOptions::from_env`] in the program.
pub fn open_device(allow_software: bool, options: &ContextOptions) -> Result<Context, String> {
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

fn open_device_uncached(allow_software: bool, options: &ContextOptions) -> Result<Context, String> {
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
    Context::with_options(&req, options).map_err(|e| e.to_string())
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
    ) -> Result<GpuScene, String> {
        let t = Instant::now();
        let (traversal, traverser) = match traversal {
            Some(want) => (
                TraversalChoice {
                    traversal: want,
                    reason: if want == Traversal::RtPipeline
                        && !shellmarch_gpu::traverse::rt_pipeline_proven_on(ctx.features())
                    {
                        let why = format!(
                            "rt_pipeline on {} (render.traversal; NOT validated on this device: \
                             on NVIDIA it lost segments in the path-length checks, see \
                             docs/performance.md; `auto` would pick the compute walk)",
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
                Traverser::with_options(&ctx, want, opts).map_err(|e| e.to_string())?,
            ),
            None => {
                let c = choose_for(&ctx, opts);
                let tr = Traverser::new(&ctx, opts).map_err(|e| e.to_string())?;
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
        let marcher = Marcher::new(&ctx).map_err(|e| e.to_string())?;
        let mut shells = Vec::new();
        let mut clusters = Vec::new();
        let mut device_bytes = 0;
        for p in prepared {
            let frame = GpuFrame::for_cluster(&p.bounds, quantum_exp);
            shells.push(
                GpuShell::upload(&ctx, &p.bvh, &p.cluster, &p.topo, &frame)
                    .map_err(|e| format!("cluster {}: shell upload: {e}", p.cluster.id))?,
            );
            // The compacted records, connectivity and shell faces; no element arrays.
            let gc = GpuCluster::upload(&ctx, p.cluster.id, &p.marcher(), &frame)
                .map_err(|e| format!("cluster {}: upload: {e}", p.cluster.id))?;
            device_bytes += gc.bytes();
            clusters.push(gc);
        }
        let device_frame =
            DeviceFrame::new(&ctx, &traverser, &marcher).map_err(|e| e.to_string())?;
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

    /// Renders and composites this rank's clusters wholly on the device, in one submission
    /// (`shellmarch_gpu::frame`), for a single rank with `fragments = "all"` and the deep
    /// compositor; see [`GpuScene::device_frame_blocker`] for when it cannot.
    pub fn render_image(
        &self,
        prepared: &[PreparedCluster],
        cam: &Camera,
        prm: &MarchParams,
    ) -> Result<
        (
            Image,
            FrameDiag,
            FrameStats,
            Vec<(String, f64)>,
            DeviceFrameReport,
        ),
        String,
    > {
        let gen = cam.basis();
        let (w, h) = (cam.width, cam.height);
        let gprm = GpuMarchParams::new(prm).map_err(|e| e.to_string())?;
        let t0 = Instant::now();
        let ids: Vec<u32> = prepared.iter().map(|p| p.cluster.id).collect();
        // Rays are traced only where a cluster's box can be seen: 2 pixels of margin cover the
        // f32 rounding of rays and the BVH's padded boxes many times over.
        let rects: Vec<Option<[u32; 4]>> = prepared
            .iter()
            .map(|p| gen.pixel_rect(&p.bounds, 2.0))
            .collect();
        let mut bufs = self.frame_buffers.lock().unwrap_or_else(|e| e.into_inner());
        let out = self
            .device_frame
            .render(
                &self.ctx,
                &mut bufs,
                &FrameInputs {
                    shells: &self.shells,
                    clusters: &self.clusters,
                    cluster_ids: &ids,
                    eye: gen.eye,
                    width: w,
                    height: h,
                    camera: gen.gpu_rays().camera,
                    march: &gprm,
                    traverse: self.traverse,
                    pixel_rects: Some(&rects),
                    lists: false,
                },
            )
            .map_err(|e| e.to_string())?;
        let frame_buffer_bytes = bufs.as_ref().map_or(0, |b| b.bytes());
        drop(bufs);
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
        let rep = DeviceFrameReport {
            submissions: out.submissions,
            frame_wall_s: t0.elapsed().as_secs_f64(),
            frame_kernels_s: kernels_ms / 1e3,
            regrown: out.regrown,
            max_steps_per_segment: t.max_steps_per_segment,
            frame_buffer_bytes,
            submit_s: out.submit_ms / 1e3,
            record_s: out.record_ms / 1e3,
            readback_s: out.readback_ms / 1e3,
            host_image_s,
        };
        Ok((img, FrameDiag { steps }, stats, out.stages_ms, rep))
    }

    /// Renders this rank's clusters into per-pixel fragment lists on the GPU. Returns also the
    /// GPU stage times (ms) by name.
    pub fn render_fragments(
        &self,
        prepared: &[PreparedCluster],
        cam: &Camera,
        prm: &MarchParams,
        policy: FragmentPolicy,
    ) -> Result<(PixelLists, FrameDiag, FrameStats, Vec<(String, f64)>), String> {
        let gen = cam.basis();
        let (w, h) = (cam.width, cam.height);
        let gprm = GpuMarchParams::new(prm).map_err(|e| e.to_string())?;
        let t0 = Instant::now();
        let rays = gen.gpu_rays();
        let (segs, timings, tstats) = self
            .traverser
            .run_stats(&self.ctx, &self.shells, &rays, &self.traverse)
            .map_err(|e| e.to_string())?;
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
                .map_err(|e| format!("cluster {}: march: {e}", prepared[ci].cluster.id))?;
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
        Ok((store.finish(), FrameDiag { steps }, stats, gpu_ms))
    }
}

impl GpuScene {
    /// Replaces cluster `i`'s scalar on the device (as many values as uploaded, same
    /// association); nothing else is uploaded again.
    pub fn set_scalar(&mut self, i: usize, scalar: &[f64]) -> Result<(), String> {
        let c = self
            .clusters
            .get_mut(i)
            .ok_or_else(|| format!("no uploaded cluster {i}"))?;
        c.set_scalar(&self.ctx, scalar).map_err(|e| e.to_string())
    }
}
