//! One frame on the Vulkan path: GPU shell traversal (compute BVH walk) → GPU element marching
//! → fragments in the same per-pixel store as the CPU path, so compositing is shared.

use crate::camera::Camera;
use crate::frame::{FrameDiag, FrameStats};
use crate::prepare::PreparedCluster;
use shellmarch_composite::{Fragment, FragmentPolicy, FragmentStore, PixelLists};
use shellmarch_gpu::march::{GpuCamera, GpuCluster, GpuMarchParams, Marcher};
use shellmarch_gpu::traverse::{
    choose_for, GpuShell, Rays, Traversal, TraversalChoice, TraverseParams, Traverser,
    SEGMENT_EYE_INSIDE,
};
use shellmarch_march::{MarchCluster, MarchParams, RayFrame};
use shellmarch_mesh::GpuFrame;
use shellmarch_vk::{Context, DeviceRequest};
use std::time::Instant;

/// Device and per-cluster device data, made once per loaded mesh.
pub struct GpuScene {
    pub ctx: Context,
    pub traversal: TraversalChoice,
    traverser: Traverser,
    marcher: Marcher,
    shells: Vec<GpuShell>,
    clusters: Vec<GpuCluster>,
    pub upload_s: f64,
    pub device_bytes: u64,
}

/// Devices this process has opened, by what chose them: a process opens each device once and
/// keeps it for later renders (an in-situ solver rendering every N steps, a test binary
/// rendering many scenes). That also keeps the process at one device: the NVIDIA 580 driver
/// crashed (SIGSEGV) with several devices created, used and destroyed by concurrent threads.
static OPENED: std::sync::Mutex<Vec<(String, Context)>> = std::sync::Mutex::new(Vec::new());

/// Opens a Vulkan device for this rank (or returns the one this process opened before with the
/// same choice; a device whose work timed out is replaced). Under `mpirun`, ranks on one host
/// take GPUs by their local rank (`OMPI_COMM_WORLD_LOCAL_RANK`) unless `SHELLMARCH_DEVICE`
/// names one; several ranks may share a GPU. `allow_software`: lavapipe is acceptable (only
/// when asked for).
pub fn open_device(allow_software: bool) -> Result<Context, String> {
    let env = |k: &str| std::env::var(k).ok();
    let key = format!(
        "software={allow_software} device={:?} local_rank={:?}",
        env("SHELLMARCH_DEVICE"),
        env("OMPI_COMM_WORLD_LOCAL_RANK")
    );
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
    let ctx = open_device_uncached(allow_software)?;
    opened.push((key, ctx.clone()));
    Ok(ctx)
}

fn open_device_uncached(allow_software: bool) -> Result<Context, String> {
    let req = DeviceRequest {
        allow_software,
        name_contains: None,
    };
    if std::env::var_os("SHELLMARCH_DEVICE").is_none() {
        if let Ok(lr) = std::env::var("OMPI_COMM_WORLD_LOCAL_RANK") {
            if let Ok(ctx) = Context::with_override(&req, Some(&lr)) {
                if !ctx.features().is_software || allow_software {
                    return Ok(ctx);
                }
            }
            // Fewer GPUs than local ranks: the index wraps onto a shared GPU.
            for k in (0..lr.parse::<usize>().unwrap_or(0)).rev() {
                if let Ok(ctx) = Context::with_override(&req, Some(&k.to_string())) {
                    if !ctx.features().is_software || allow_software {
                        return Ok(ctx);
                    }
                }
            }
        }
    }
    Context::new(&req).map_err(|e| e.to_string())
}

impl GpuScene {
    /// Uploads every prepared cluster (shell BVH layout and marching data). `traversal`: the one
    /// the scene names (`render.traversal`), or `None` for the probe's choice ([`choose_for`]).
    pub fn new(
        ctx: Context,
        prepared: &[PreparedCluster],
        quantum_exp: i32,
        traversal: Option<Traversal>,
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
                Traverser::with(&ctx, want).map_err(|e| e.to_string())?,
            ),
            None => {
                let c = choose_for(&ctx);
                let tr = Traverser::new(&ctx).map_err(|e| e.to_string())?;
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
        Ok(GpuScene {
            ctx,
            traversal,
            traverser,
            marcher,
            shells,
            clusters,
            upload_s: t.elapsed().as_secs_f64(),
            device_bytes,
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
    ) -> Result<(PixelLists, FrameDiag, FrameStats, Vec<(String, f64)>), String> {
        let gen = cam.basis();
        let (w, h) = (cam.width, cam.height);
        let gprm = GpuMarchParams::new(prm).map_err(|e| e.to_string())?;
        let t0 = Instant::now();
        let rays = Rays::from_fn(gen.eye, w, h, |x, y| gen.dir(x, y));
        let (mut segs, timings, tstats) = self
            .traverser
            .run_stats(&self.ctx, &self.shells, &rays, &TraverseParams::default())
            .map_err(|e| e.to_string())?;
        let traversal_s = t0.elapsed().as_secs_f64();
        let mut gpu_ms: Vec<(String, f64)> =
            timings.0.iter().map(|(k, v)| (k.clone(), *v)).collect();
        // Segments the traversal itself knows it lost (the ray-tracing pipeline's dropped exits,
        // give-ups and missed exits, RtDiag::lost) count as lost segments: no entry face found;
        // so do slots whose write pass disagreed with the count pass (segments shifted/dropped).
        let traversal_lost = tstats.lost + tstats.pass_mismatches;
        let mut lost = traversal_lost;
        // Eye inside a cluster: the traversal flags the segment; its element is found on the
        // host by the same backward walk as the CPU path, then the GPU marches from the eye.
        let marchers: Vec<MarchCluster> = prepared.iter().map(PreparedCluster::marcher).collect();
        // The eye elements' ids (the march state the GPU starts from), per cluster; a segment
        // names its row in pad[0].
        let mut origins: Vec<Vec<[u32; 8]>> = vec![Vec::new(); prepared.len()];
        segs.retain_mut(|s| {
            if s.face & SEGMENT_EYE_INSIDE == 0 {
                return true;
            }
            let (x, y) = (s.pixel % w, s.pixel / w);
            let ray = RayFrame::new(gen.eye, gen.dir(x, y));
            let mc = &marchers[s.cluster as usize];
            let face = (s.face & !SEGMENT_EYE_INSIDE) as usize;
            // The exit face's vertex ids from the shell, then the walk back to the eye.
            let found = self.clusters[s.cluster as usize]
                .shell_faces()
                .get(s.rec, face)
                .and_then(|(v, n)| {
                    let (t, i) = shellmarch_topology::unpack(s.rec);
                    mc.reconstruct(t, i as usize, &v[..n])
                })
                .and_then(|st| {
                    mc.locate_origin_from(&ray, st, face, s.t_exit as f64, prm.max_steps)
                });
            match found {
                Some(st) => {
                    let o = &mut origins[s.cluster as usize];
                    s.pad[0] = o.len() as u32;
                    o.push(st.ids);
                    s.rec = st.rec;
                    s.face = u32::MAX;
                    s.t_in = 0.0;
                    true
                }
                None => {
                    lost += 1;
                    false
                }
            }
        });
        let t1 = Instant::now();
        let gcam = GpuCamera::from_fn(gen.eye, w, h, |x, y| gen.dir(x, y));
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
                .march_with_origins(&self.ctx, gc, &mine, &origins[ci], &gcam, &gprm)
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
