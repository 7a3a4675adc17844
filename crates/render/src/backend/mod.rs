//! The prepared scene and the backends that render it.
//!
//! [`PreparedScene`] holds what a rank builds once per mesh: per cluster the validation result,
//! topology, compacted elements, shell BVH and the rendered scalar, and the backend's state (the
//! CPU backend needs none; the Vulkan backend holds the device and the uploaded
//! [`GpuScene`]). Frames render from it any number of times, with any camera, transfer
//! function, mode and fragment policy; [`PreparedScene::set_scalar`] replaces a cluster's
//! scalar without rebuilding anything else, and [`PreparedScene::set_positions`] moves its
//! vertices, rebuilding only the shell BVH. `shellmarch render` ([`crate::render_clusters`])
//! and embedding solvers (`shellmarch-insitu`) both go through it: there is one pipeline.
//!
//! Every step that can fail on one rank while the others go on to a collective agrees on the
//! outcome first ([`agree`]): an error on any rank is returned on every rank.

mod prepared;
pub use prepared::{PrepareSpec, PreparedScene};

use crate::camera::Camera;
use crate::frame::{FrameDiag, FrameFragments, FrameStats, RankImage};
use crate::gpu_frame::{DeviceFrameReport, DeviceImage, GpuFragments, GpuFrameError, GpuScene};
use crate::prepare::PreparedCluster;
use crate::scene::{BackendKey, TraversalKey};
use crate::{RankReport, RenderError};
use shellmarch_composite::{Comm, FragmentPolicy, Image, Mode as CMode};
use shellmarch_march::MarchParams;
use tracing::info;

/// How often the prepared scene rebuilt or replaced each structure (for embedding solvers and
/// tests that check nothing is rebuilt per step).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Counters {
    /// Clusters whose topology (connectivity, shell) was built.
    pub topology_builds: u64,
    /// Clusters whose shell BVH was built (at preparation; by `set_positions` only when a
    /// refit is refused).
    pub bvh_builds: u64,
    /// Clusters whose shell BVH was refitted to moved vertices (`set_positions`).
    pub bvh_refits: u64,
    /// Scalar replacements ([`PreparedScene::set_scalar`]), per cluster.
    pub scalar_updates: u64,
    /// Position replacements ([`PreparedScene::set_positions`]), per cluster.
    pub position_updates: u64,
    /// Whole uploads of the rank's clusters to the device (0 on the CPU backend).
    pub device_uploads: u64,
    /// Clusters whose new scalar went to the device (0 on the CPU backend); the changed
    /// clusters of a frame go in one upload before it.
    pub device_scalar_uploads: u64,
    /// Frames rendered.
    pub frames: u64,
}

/// What every rank agrees on before a frame: bounds, the field range, the default step and the
/// step limit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Globals {
    pub bounds: [f64; 6],
    pub field_range: (f64, f64),
    /// Smallest cluster size and largest cluster gradient of the default volume step
    /// ([`crate::step`]).
    pub step_size: f64,
    pub step_gradient: f64,
    /// Elements of the largest cluster on any rank (for the default step limit).
    pub max_cluster_elements: usize,
}

/// What one frame is: camera, how to march, fragments and compositor.
#[derive(Clone, Debug)]
pub struct FrameSpec {
    /// All ranks' bounds when the spec was made (the device frame's quantisation uses them).
    pub bounds: [f64; 6],
    pub camera: Camera,
    pub params: MarchParams,
    pub policy: FragmentPolicy,
    pub compositor: CMode,
}

/// A rendered frame: the image on rank 0 (`None` elsewhere) and the per-pixel step counts of
/// this rank.
pub struct FrameImage {
    pub image: Option<(Image, FrameDiag)>,
    pub composite_s: f64,
    /// Per-pixel fragment counts of this rank (for heat maps).
    pub counts: Vec<u32>,
}

/// One way of rendering a rank's prepared clusters. The CPU path and the Vulkan path implement
/// it; [`PreparedScene`] drives either through it, and compositing is shared.
pub trait Backend: Send + Sync {
    /// `"cpu"` or `"vulkan"`.
    fn name(&self) -> &'static str;
    /// The traversal that runs (`"cpu"`, `"compute_bvh"`, ...).
    fn traversal(&self) -> &'static str;
    /// The device, in words.
    fn device(&self) -> &str;
    /// Makes the backend's state match `clusters` (the clusters the next frames render, in
    /// order), after the set or their positions changed. `bounds`: all ranks' bounds.
    fn upload(
        &mut self,
        clusters: &[PreparedCluster],
        bounds: &[f64; 6],
        rr: &mut RankReport,
    ) -> Result<(), RenderError>;
    /// Clusters `changed` (positions in the uploaded set) have new scalars: the backend's
    /// copies are replaced, all together.
    fn set_scalars(
        &mut self,
        clusters: &[PreparedCluster],
        changed: &[usize],
    ) -> Result<(), RenderError>;
    /// Renders and composites the whole frame on the device, if this frame can
    /// (`Ok(None)`: it cannot, `rr.device_frame` says why when that matters).
    fn image(
        &self,
        clusters: &[PreparedCluster],
        frame: &FrameSpec,
        ranks: usize,
        rr: &mut RankReport,
    ) -> Result<Option<RankImage>, RenderError>;
    /// This rank's fragment lists (compositing follows, shared by the backends).
    fn fragments(
        &self,
        clusters: &[PreparedCluster],
        frame: &FrameSpec,
        rr: &mut RankReport,
    ) -> Result<FrameFragments, RenderError>;
    /// Queue submissions made so far (0 where there is no device).
    fn submissions(&self) -> u64 {
        0
    }
}

/// The CPU backend: obvhs shell traversal and the CPU marcher on the rayon pool.
pub struct CpuBackend {
    device: String,
    options: crate::frame::CpuOptions,
}

impl CpuBackend {
    pub fn new() -> CpuBackend {
        Self::with_options(Default::default())
    }

    /// The backend with the CPU frame's options `options` (walk, traversal, diagnostics).
    pub fn with_options(options: crate::frame::CpuOptions) -> CpuBackend {
        CpuBackend {
            device: format!("CPU ({} threads)", rayon::current_num_threads()),
            options,
        }
    }
}

impl Default for CpuBackend {
    fn default() -> Self {
        Self::new()
    }
}

impl Backend for CpuBackend {
    fn name(&self) -> &'static str {
        "cpu"
    }
    fn traversal(&self) -> &'static str {
        "cpu"
    }
    fn device(&self) -> &str {
        &self.device
    }
    fn upload(
        &mut self,
        _: &[PreparedCluster],
        _: &[f64; 6],
        _: &mut RankReport,
    ) -> Result<(), RenderError> {
        Ok(())
    }
    fn set_scalars(&mut self, _: &[PreparedCluster], _: &[usize]) -> Result<(), RenderError> {
        Ok(())
    }
    fn image(
        &self,
        _: &[PreparedCluster],
        _: &FrameSpec,
        _: usize,
        _: &mut RankReport,
    ) -> Result<Option<RankImage>, RenderError> {
        Ok(None)
    }
    fn fragments(
        &self,
        clusters: &[PreparedCluster],
        f: &FrameSpec,
        rr: &mut RankReport,
    ) -> Result<FrameFragments, RenderError> {
        let frame =
            crate::frame::render_fragments(clusters, &f.camera, &f.params, f.policy, &self.options);
        // Interleaved per ray on the CPU path.
        rr.stages_s
            .insert("traversal_and_marching".into(), frame.stats.traversal_s);
        Ok(frame)
    }
}

/// The Vulkan backend: the device opened once per process, the rank's clusters uploaded once
/// (again only when the set of rendered clusters or their positions change).
pub struct VulkanBackend {
    ctx: shellmarch_vk::Context,
    wanted: Option<shellmarch_gpu::traverse::Traversal>,
    options: crate::TraversalOptions,
    gpu: Option<GpuScene>,
    device: String,
    rank: usize,
}

impl VulkanBackend {
    /// The backend on `ctx` (this process's device, [`gpu_frame::open_device`]); checks that
    /// the traversal asked for exists on it.
    pub fn with_context(
        ctx: shellmarch_vk::Context,
        traversal: TraversalKey,
        options: crate::TraversalOptions,
        rank: usize,
    ) -> Result<VulkanBackend, RenderError> {
        let device = format!(
            "{} ({})",
            ctx.features().device_name,
            ctx.features().driver_name
        );
        let wanted = gpu_traversal(traversal);
        if let Some(why) =
            wanted.and_then(|t| shellmarch_gpu::traverse::Traverser::unavailable(&ctx, t))
        {
            return Err(RenderError::Unsupported(format!(
                "rank {rank}: render.traversal = {:?}: {why}",
                wanted.map_or("?", |t| t.name())
            )));
        }
        Ok(VulkanBackend {
            ctx,
            wanted,
            options,
            gpu: None,
            device,
            rank,
        })
    }

    fn scene(&self) -> Result<&GpuScene, RenderError> {
        self.gpu.as_ref().ok_or_else(|| RenderError::Device {
            rank: self.rank,
            device: self.device.clone(),
            stage: "frame",
            source: Box::new(GpuFrameError::NotUploaded),
        })
    }

    fn err(&self, stage: &'static str, e: GpuFrameError) -> RenderError {
        RenderError::Device {
            rank: self.rank,
            device: self.device.clone(),
            stage,
            source: Box::new(e),
        }
    }
}

impl Backend for VulkanBackend {
    fn name(&self) -> &'static str {
        "vulkan"
    }
    fn traversal(&self) -> &'static str {
        self.gpu
            .as_ref()
            .map(|g| g.traversal.traversal.name())
            .or(self.wanted.map(|t| t.name()))
            .unwrap_or("auto")
    }
    fn device(&self) -> &str {
        &self.device
    }
    fn submissions(&self) -> u64 {
        self.ctx.submissions()
    }
    fn upload(
        &mut self,
        clusters: &[PreparedCluster],
        bounds: &[f64; 6],
        rr: &mut RankReport,
    ) -> Result<(), RenderError> {
        let qe = shellmarch_mesh::GpuFrame::quantum_exp_for_extent(
            (bounds[3] - bounds[0])
                .max(bounds[4] - bounds[1])
                .max(bounds[5] - bounds[2]),
        );
        // The previous upload's buffers go before the new ones are made.
        self.gpu = None;
        let g = GpuScene::new(self.ctx.clone(), clusters, qe, self.wanted, &self.options)
            .map_err(|e| self.err("setup", e))?;
        info!(
            "rank {}: backend vulkan on {}: {}; {:.1} MiB on the device",
            self.rank,
            self.device,
            g.traversal.reason,
            g.device_bytes as f64 / 1048576.0
        );
        rr.stages_s.insert("gpu_upload".into(), g.upload_s);
        rr.bytes.insert("device".into(), g.device_bytes);
        self.gpu = Some(g);
        Ok(())
    }
    fn set_scalars(
        &mut self,
        clusters: &[PreparedCluster],
        changed: &[usize],
    ) -> Result<(), RenderError> {
        let Some(g) = self.gpu.as_mut() else {
            return Ok(());
        };
        let updates: Vec<(usize, &[f64])> = changed
            .iter()
            .map(|&i| (i, clusters[i].scalar.as_slice()))
            .collect();
        let r = g.set_scalars(&updates);
        r.map_err(|e| self.err("scalar upload", e))
    }
    fn image(
        &self,
        clusters: &[PreparedCluster],
        f: &FrameSpec,
        ranks: usize,
        rr: &mut RankReport,
    ) -> Result<Option<RankImage>, RenderError> {
        let g = self.scene()?;
        // One rank, every fragment, deep compositing: the whole frame on the device. Otherwise
        // `fragments` runs the frame (on the device ending in fragment lists where it can) and
        // says how.
        if ranks > 1
            || f.policy != FragmentPolicy::All
            || f.compositor != CMode::Deep
            || g.device_frame_blocker(clusters).is_some()
        {
            return Ok(None);
        }
        let DeviceImage {
            image: img,
            diag,
            stats,
            stages_ms: stages,
            report: dr,
        } = g
            .render_image(clusters, &f.camera, &f.params)
            .map_err(|e| self.err("device frame", e))?;
        report_device_frame(self.rank, rr, "yes", "", &stages, &stats, &dr);
        Ok(Some(RankImage {
            image: img,
            diag,
            stats,
        }))
    }
    fn fragments(
        &self,
        clusters: &[PreparedCluster],
        f: &FrameSpec,
        rr: &mut RankReport,
    ) -> Result<FrameFragments, RenderError> {
        let g = self.scene()?;
        // Every fragment kept: the frame on the device, ending in fragment lists in the MPI
        // compositor's exchange layout (one submission, one download).
        let blocker = if f.policy != FragmentPolicy::All {
            Some("fragments with a maximum per pixel: the host's fragment store".into())
        } else {
            g.device_frame_blocker(clusters)
        };
        let Some(why) = blocker else {
            let dl = g
                .render_lists(clusters, &f.camera, &f.params)
                .map_err(|e| self.err("device frame", e))?;
            report_device_frame(
                self.rank,
                rr,
                DEVICE_FRAME_LISTS,
                ", ending in fragment lists for the compositor",
                &dl.stages_ms,
                &dl.stats,
                &dl.report,
            );
            return Ok(FrameFragments {
                lists: dl.lists,
                diag: dl.diag,
                stats: dl.stats,
            });
        };
        let no = format!("no: {why}");
        if rr.device_frame != no {
            info!(
                "rank {}: frame in stages (GPU traversal and march, host fragment store): {why}",
                self.rank
            );
        }
        rr.device_frame = no;
        let GpuFragments {
            lists: l,
            diag: d,
            stats: st,
            stages_ms: gpu_ms,
        } = g
            .render_fragments(clusters, &f.camera, &f.params, f.policy)
            .map_err(|e| self.err("frame", e))?;
        for (k, v) in gpu_ms {
            rr.stages_s.insert(format!("gpu.{k}"), v / 1000.0);
        }
        rr.stages_s.insert("traversal".into(), st.traversal_s);
        rr.stages_s.insert("marching".into(), st.marching_s);
        Ok(FrameFragments {
            lists: l,
            diag: d,
            stats: st,
        })
    }
}

/// A device frame's entries in the rank's report (GPU stage times, host times, frame-buffer
/// bytes, submissions, `device_frame = kind`), logged when `kind` changes.
fn report_device_frame(
    rank: usize,
    rr: &mut RankReport,
    kind: &str,
    ending: &str,
    stages_ms: &[(String, f64)],
    stats: &FrameStats,
    dr: &DeviceFrameReport,
) {
    for (k, v) in stages_ms {
        rr.stages_s.insert(format!("gpu.{k}"), v / 1000.0);
    }
    if rr.device_frame != kind {
        info!(
            "rank {rank}: frame on the device{ending}: {} submission(s), {:.1} MiB of frame buffers",
            dr.submissions,
            dr.frame_buffer_bytes as f64 / 1048576.0
        );
    }
    for (k, v) in [
        ("frame_submit_s", dr.submit_s),
        ("frame_record_s", dr.record_s),
        ("frame_readback_s", dr.readback_s),
        ("frame_host_image_s", dr.host_image_s),
        ("frame_wall_s", dr.frame_wall_s),
        ("frame_kernels_s", dr.frame_kernels_s),
        ("traversal", stats.traversal_s),
        ("marching", stats.marching_s),
    ] {
        rr.stages_s.insert(k.into(), v);
    }
    rr.bytes
        .insert("device_frame_buffers".into(), dr.frame_buffer_bytes);
    rr.submissions = dr.submissions;
    rr.device_frame = kind.into();
}

/// The report's `device_frame` for a frame that ran on the device and ended in fragment lists
/// for the MPI compositor.
pub const DEVICE_FRAME_LISTS: &str = "yes: fragment lists";

/// What the scene asks of the backend, checked before loading.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Plan {
    Cpu,
    /// Vulkan: `required` when the scene says `backend = "vulkan"` (then a software device is
    /// acceptable too, since it was asked for); otherwise (`auto`) a hardware GPU or the CPU.
    Gpu {
        required: bool,
        allow_software: bool,
    },
}

/// Backend choice: validated here, logged when made, never silent.
pub fn choose_backend(backend: BackendKey, traversal: TraversalKey) -> Result<Plan, RenderError> {
    let unsupported = |m: String| Err(RenderError::Unsupported(m));
    match (backend, traversal) {
        (BackendKey::Cpu, t @ (TraversalKey::ComputeBvh | TraversalKey::RtPipeline | TraversalKey::RayQuery)) => {
            unsupported(format!("render.traversal = \"{}\" runs on the GPU: it needs render.backend = \"vulkan\" or \"auto\"", gpu_traversal(t).map_or("?", |t| t.name())))
        }
        (BackendKey::Vulkan, TraversalKey::Cpu) => unsupported(
            "render.traversal = \"cpu\" with render.backend = \"vulkan\": CPU traversal feeding GPU marching is not built; use backend = \"cpu\" or traversal = \"auto\"".into(),
        ),
        (BackendKey::Cpu, _) | (BackendKey::Auto, TraversalKey::Cpu) => Ok(Plan::Cpu),
        (BackendKey::Vulkan, _) => Ok(Plan::Gpu { required: true, allow_software: true }),
        (BackendKey::Auto, TraversalKey::Auto) => Ok(Plan::Gpu { required: false, allow_software: false }),
        // A GPU traversal named explicitly asks for a GPU: no silent fall-back to the CPU.
        (BackendKey::Auto, _) => Ok(Plan::Gpu { required: true, allow_software: true }),
    }
}

/// The GPU traversal a scene's `render.traversal` names, if it names one.
fn gpu_traversal(t: TraversalKey) -> Option<shellmarch_gpu::traverse::Traversal> {
    use shellmarch_gpu::traverse::Traversal;
    match t {
        TraversalKey::RayQuery => Some(Traversal::RayQuery),
        TraversalKey::RtPipeline => Some(Traversal::RtPipeline),
        TraversalKey::ComputeBvh => Some(Traversal::ComputeBvh),
        TraversalKey::Auto | TraversalKey::Cpu => None,
    }
}

/// Every rank learns whether any rank failed: `Ok` on every rank when none did; otherwise the
/// failing rank gets its own error back and every other rank [`RenderError::OtherRank`] with the
/// lowest failing rank's message. One `all_reduce_max_u32`, plus one exchange of the messages
/// when something failed.
pub fn agree<T>(comm: &dyn Comm, local: Result<T, RenderError>) -> Result<T, RenderError> {
    agree_with(comm, local, |rank, message| RenderError::OtherRank {
        rank,
        message,
    })
}

/// [`agree`] for any error type: `other(rank, message)` makes the error the ranks that did not
/// fail return (`rank`: the lowest failing rank; `message`: its error with its sources).
pub fn agree_with<T, E: std::error::Error>(
    comm: &dyn Comm,
    local: Result<T, E>,
    other: impl FnOnce(usize, String) -> E,
) -> Result<T, E> {
    if comm.size() == 1 {
        return local;
    }
    let failed = comm.all_reduce_max_u32(local.is_err() as u32);
    if failed == 0 {
        return local;
    }
    let mine = match &local {
        // A failing rank always sends at least one byte, so a zero length means "no failure".
        Err(e) => format!(" {}", error_chain(e)).into_bytes(),
        Ok(_) => Vec::new(),
    };
    let n = comm.size();
    // Lengths first, so every rank can size its receive buffer.
    let len = (mine.len() as u64).to_le_bytes();
    let send: Vec<u8> = (0..n).flat_map(|_| len).collect();
    let mut recv = vec![0u8; 8 * n];
    comm.all_to_all_v(&send, &vec![8; n], &mut recv, &vec![8; n]);
    let sizes: Vec<usize> = recv
        .chunks_exact(8)
        .map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes")) as usize)
        .collect();
    let send: Vec<u8> = (0..n).flat_map(|_| mine.iter().copied()).collect();
    let mut recv = vec![0u8; sizes.iter().sum()];
    comm.all_to_all_v(&send, &vec![mine.len(); n], &mut recv, &sizes);
    let local = local?;
    let mut off = 0;
    for (r, &s) in sizes.iter().enumerate() {
        if s > 0 {
            let m = String::from_utf8_lossy(&recv[off + 1..off + s]).into_owned();
            return Err(other(r, m));
        }
        off += s;
    }
    // Unreachable: some rank failed, so some length is non-zero.
    drop(local);
    Err(other(usize::MAX, "a rank failed without a message".into()))
}

/// `e` and its sources, joined by `: `.
pub fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        s.push_str(": ");
        s.push_str(&c.to_string());
        cur = c.source();
    }
    s
}
