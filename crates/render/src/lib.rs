//! # shellmarch-render — the pipeline users run
//!
//! `scene file → load this rank's clusters (only the rendered field) → per cluster: topology and
//! shell BVH → per frame: shell traversal + element marching → fragments → deep compositing →
//! EXR / PNG / JSON report`. The same code runs alone ([`shellmarch_composite::LocalComm`]) and
//! under `mpirun` (`MpiComm`, feature `mpi`); clusters are assigned to ranks round-robin.
//!
//! The CPU path (obvhs traversal + the CPU marcher) is what runs today; the Vulkan stages plug in
//! behind the same [`frame`] interface. `backend = "auto"` logs what it chose and why.

pub mod camera;
pub mod frame;
pub mod gpu_frame;
pub mod memory;
pub mod output;
pub mod prepare;
pub mod presets;
pub mod progress;
pub mod scene;
pub mod step;

use camera::Camera;
use prepare::PreparedCluster;
use scene::{
    BackendKey, ComponentKey, CompositorKey, FragmentsKey, ModeKey, OverflowKey, Scene,
    TimeStepKey, TraversalKey,
};
use serde::Serialize;
use shellmarch_composite::{Comm, FragmentPolicy, Image, Mode as CMode, Overflow};
use shellmarch_march::{MarchParams, Mode, TransferFunction};
use std::path::PathBuf;
use std::time::Instant;
use tracing::info;

#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RenderError {
    #[error(transparent)]
    Scene(#[from] scene::SceneError),
    #[error("{0}")]
    Ingest(#[from] shellmarch_ingest::IngestError),
    #[error("{path}: {source}")]
    Prepare {
        path: PathBuf,
        source: prepare::PrepareError,
    },
    #[error(transparent)]
    Output(#[from] output::OutputError),
    #[error("{0}")]
    Composite(String),
    /// The scene asks for something this build or device cannot do.
    #[error("{0}")]
    Unsupported(String),
    #[error("{0}")]
    Other(String),
}

/// Where outputs go and how many frames to render.
#[derive(Clone, Debug, Default)]
pub struct RenderOptions {
    pub exr: Option<PathBuf>,
    pub png: Option<PathBuf>,
    pub report: Option<PathBuf>,
    pub heatmap: Option<PathBuf>,
    /// Frames after the first (warm-up) one, orbiting by `orbit_deg` in total.
    pub frames: usize,
    pub orbit_deg: f64,
    /// Image size when the scene has no `[camera]` (default 512 × 512).
    pub default_size: Option<(u32, u32)>,
}

/// Per-rank facts for the report.
#[derive(Clone, Debug, Serialize, serde::Deserialize, Default)]
pub struct RankReport {
    pub rank: usize,
    pub clusters: Vec<u32>,
    pub clusters_skipped_empty: Vec<u32>,
    pub elements: u64,
    pub points: u64,
    pub shell_triangles: u64,
    pub bytes: std::collections::BTreeMap<String, u64>,
    pub stages_s: std::collections::BTreeMap<String, f64>,
    pub frame: frame::FrameStats,
    pub fragments_max_per_pixel: u32,
    pub fragments_mean_per_pixel: f64,
    pub fragments_overflowed: u64,
    pub device: String,
    /// The compositing exchange of the last frame (staged through host memory).
    pub composite: CompositeReport,
    /// Elements reoriented by `mesh.repair`.
    pub repaired_elements: u64,
    /// Vulkan queue submissions of the last frame (0 on the CPU backend): counted by the device
    /// frame itself; for a per-stage frame, the device's counter over the frame (work of other
    /// threads on the same device included).
    #[serde(default)]
    pub submissions: u64,
    /// Whether the last frame ran wholly on the device (one submission, GPU compositing), and
    /// if not on the Vulkan backend, why not.
    #[serde(default)]
    pub device_frame: String,
    /// What `mesh.validation` found and did on this rank.
    #[serde(default)]
    pub validation: ValidationSummary,
}

/// Per rank: elements reoriented because they were mirrored as a whole, and tangled elements
/// rendered as they are (`mesh.validation = "render"`), with up to 4 examples each
/// (`"cluster C type I"`).
#[derive(Clone, Debug, Serialize, serde::Deserialize, Default, PartialEq)]
pub struct ValidationSummary {
    pub mirrored: u64,
    pub tangled: u64,
    pub mirrored_examples: Vec<String>,
    pub tangled_examples: Vec<String>,
}

fn examples(ex: &[(u32, shellmarch_mesh::ElemType, usize)]) -> Vec<String> {
    ex.iter()
        .take(4)
        .map(|(cl, t, i)| format!("cluster {cl} {} {i}", t.name()))
        .collect()
}

/// Applies `mesh.repair` and `mesh.validation` to one cluster before it is prepared: the
/// explicit repair reorients inverted elements; `strict` refuses inverted, mirrored or tangled
/// elements; `render` reorients elements mirrored as a whole and keeps tangled ones.
fn check_orientation(
    c: &mut shellmarch_mesh::Cluster,
    scene: &Scene,
    sum: &mut ValidationSummary,
    repaired: &mut usize,
) -> Result<(), RenderError> {
    use crate::scene::Validation;
    let path = &scene.mesh.path;
    // Elements whose volume is ≤ 0 only by round-off count as degenerate (not inverted) and are
    // kept.
    let mut v = c.validate();
    if v.inverted_total() > 0 && scene.mesh.repair {
        *repaired += c.reorient_inverted();
        v = c.validate();
    }
    let strict = scene.mesh.validation == Validation::Strict;
    if strict && v.inverted_total() > 0 {
        return Err(RenderError::Other(format!(
            "{}: {} inverted elements (e.g. {}); set mesh.repair = true to reorient them, or fix the mesh",
            path.display(),
            v.inverted_total(),
            examples(&v.inverted_examples).join(", ")
        )));
    }
    if strict && v.mirrored_total() + v.tangled_total() > 0 {
        return Err(RenderError::Other(format!(
            "{}: {} mirrored and {} tangled elements as the marcher sees them (e.g. {}); mesh.validation = \"strict\" refuses them (\"render\" reorients mirrored ones and renders tangled ones as they are)",
            path.display(),
            v.mirrored_total(),
            v.tangled_total(),
            examples(&[v.mirrored_examples.clone(), v.tangled_examples.clone()].concat())
                .join(", ")
        )));
    }
    if v.mirrored_total() > 0 {
        let n = c.reorient_mirrored();
        sum.mirrored += n as u64;
        for e in examples(&v.mirrored_examples) {
            if sum.mirrored_examples.len() < 4 {
                sum.mirrored_examples.push(e);
            }
        }
    }
    sum.tangled += v.tangled_total() as u64;
    for e in examples(&v.tangled_examples) {
        if sum.tangled_examples.len() < 4 {
            sum.tangled_examples.push(e);
        }
    }
    Ok(())
}

/// What this rank's compositing moved (last frame).
#[derive(Clone, Debug, Serialize, serde::Deserialize, Default)]
pub struct CompositeReport {
    pub bytes_sent: u64,
    pub bytes_received: u64,
    pub host_copies: u64,
    pub host_copy_bytes: u64,
    pub counter_bits: u32,
    pub fragments_sent: u64,
    pub fragments_received: u64,
    pub exchange_s: f64,
    pub merge_s: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub ranks: usize,
    pub backend: String,
    pub traversal: String,
    pub device: String,
    pub mode: String,
    pub step: Option<f64>,
    pub compositor: String,
    pub fragments: String,
    pub width: u32,
    pub height: u32,
    /// Rank 0's own facts; `per_rank` holds every rank's (gathered on rank 0).
    pub per_rank: Vec<RankReport>,
    pub fragments_max_per_pixel_all_ranks: u32,
    pub fragments_mean_per_pixel_all_ranks: f64,
    pub lost_segments: u64,
    pub composite_s: f64,
    pub frame_times_s: Vec<f64>,
    pub total_s: f64,
}

/// The default `render.max_steps`: `max(4096, 64·⌈n^(1/3)⌉)` for the largest cluster's `n`
/// elements (over all ranks, so the limit is the same whatever the rank count). A ray crosses
/// about `c·n^(1/3)` elements of a cluster (c ≈ 4 on the boundary-layer fixtures, measured:
/// docs/performance.md); a march that needs 16× more is cycling or lost, and stops.
pub fn default_step_limit(n: usize) -> u32 {
    let c = (n as f64).cbrt().ceil();
    (64.0 * c).clamp(4096.0, u32::MAX as f64) as u32
}

/// Union of f64 min/max vectors over ranks (`mins` reduced by min, `maxs` by max), through the
/// communicator's Alltoallv (every rank sends its values to every rank).
pub fn all_reduce_minmax(comm: &dyn Comm, mins: &mut [f64], maxs: &mut [f64]) {
    let n = comm.size();
    let mut mine: Vec<u8> = Vec::new();
    for v in mins.iter().chain(maxs.iter()) {
        mine.extend_from_slice(&v.to_le_bytes());
    }
    let len = mine.len();
    let send: Vec<u8> = (0..n).flat_map(|_| mine.iter().copied()).collect();
    let mut recv = vec![0u8; len * n];
    comm.all_to_all_v(&send, &vec![len; n], &mut recv, &vec![len; n]);
    for r in 0..n {
        let block = &recv[r * len..(r + 1) * len];
        let val = |k: usize| f64::from_le_bytes(block[8 * k..8 * k + 8].try_into().unwrap());
        for k in 0..mins.len() {
            mins[k] = mins[k].min(val(k));
        }
        for k in 0..maxs.len() {
            maxs[k] = maxs[k].max(val(mins.len() + k));
        }
    }
}

/// Clusters of rank `rank` out of `n` when `size` ranks share them round-robin.
pub fn assign_round_robin(n: usize, size: usize, rank: usize) -> Vec<usize> {
    (rank..n).step_by(size.max(1)).collect()
}

/// The memory estimate of this rank's pieces ([`memory::estimate`]) against the memory
/// available: refused only when it cannot fit, naming the estimate's parts; logged either way.
/// `mesh.memory_check = false` (or `--no-memory-check`) skips the refusal.
fn check_memory(
    scene: &Scene,
    ropts: &shellmarch_ingest::ReadOptions,
    rank: usize,
) -> Result<(), RenderError> {
    let path = &scene.mesh.path;
    let pieces = shellmarch_ingest::piece_counts(path, ropts)?;
    let pixels = scene
        .camera
        .as_ref()
        .map_or(512 * 512, |c| c.width as u64 * c.height as u64);
    let gpu = !matches!(choose_backend(scene)?, Plan::Cpu);
    let est = memory::estimate(&pieces, rayon::current_num_threads(), pixels, gpu);
    let avail = mem_available();
    info!(
        "rank {rank}: memory estimate {} at {} ({}){}",
        memory::gib(est.bytes),
        est.phase,
        est.describe(),
        avail.map_or(String::new(), |a| format!("; {} available", memory::gib(a)))
    );
    match avail {
        Some(a) if est.bytes > a && scene.mesh.memory_check => Err(RenderError::Other(format!(
            "rank {rank}: loading {} needs an estimated {} of host memory at its {} peak ({}), {} available; use more ranks, or set mesh.memory_check = false (--no-memory-check) if you know it fits",
            path.display(),
            memory::gib(est.bytes),
            est.phase,
            est.describe(),
            memory::gib(a)
        ))),
        _ => Ok(()),
    }
}

fn mem_available() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = s.lines().find(|l| l.starts_with("MemAvailable:"))?;
    line.split_whitespace()
        .nth(1)?
        .parse::<u64>()
        .ok()
        .map(|kb| kb * 1024)
}

/// The transfer function of a scene, given the field range used by default.
pub fn transfer_function(scene: &Scene, field_range: (f64, f64)) -> TransferFunction {
    let tfs = &scene.transfer_function;
    let range = tfs.range.unwrap_or([field_range.0, field_range.1]);
    let range = if range[1] > range[0] {
        range
    } else {
        [range[0] - 0.5, range[0] + 0.5]
    };
    let points = match (&tfs.points, &tfs.preset) {
        (Some(p), _) => p.clone(),
        (None, Some(name)) => presets::preset(name).expect("validated"),
        (None, None) => presets::preset("Cool to Warm").expect("built in"),
    };
    TransferFunction {
        range,
        points,
        unit_distance: tfs.unit_distance,
    }
}

/// Renders a scene: loads this rank's clusters, renders, composites, writes outputs on rank 0.
pub fn render(
    scene: &Scene,
    comm: &dyn Comm,
    opts: &RenderOptions,
) -> Result<Option<Report>, RenderError> {
    let t_total = Instant::now();
    let (rank, size) = (comm.rank(), comm.size());

    // Fail before loading if the scene asks for a backend combination that does not exist.
    choose_backend(scene)?;

    // Load only this rank's clusters and only the rendered field.
    let t_load = Instant::now();
    let path = &scene.mesh.path;
    let mut ropts = shellmarch_ingest::ReadOptions::default();
    let component = match &scene.mesh.component {
        ComponentKey::Default => None,
        ComponentKey::Index(k) => Some(shellmarch_mesh::Component::Index(*k)),
        ComponentKey::Name(_) => Some(shellmarch_mesh::Component::Magnitude),
    };
    ropts.fields = shellmarch_ingest::FieldSelection::Only(vec![shellmarch_ingest::FieldRequest {
        name: scene.mesh.field.clone(),
        // Vectors default to the magnitude so the renderer always gets a scalar.
        component: Some(component.unwrap_or(shellmarch_mesh::Component::Magnitude)),
    }]);
    ropts.clusters_by = scene.mesh.clusters_by.clone();
    // a bar on large inputs, drawn by rank 0 only (and only on a terminal)
    ropts.progress = rank == 0;
    ropts.time_step = match scene.mesh.time_step {
        TimeStepKey::Index(k) => shellmarch_ingest::TimeStep::Index(k),
        _ => shellmarch_ingest::TimeStep::Last,
    };
    let mesh = if scene.mesh.clusters_by.is_some() {
        // The split's clusters are known only once the file is read: every rank reads it and
        // keeps its share of the clusters (round robin by position, as pieces are dealt).
        ropts.pieces = None;
        check_memory(scene, &ropts, rank)?;
        let mut m = shellmarch_ingest::read(path, &ropts)?.mesh;
        let mine = assign_round_robin(m.clusters.len(), size, rank);
        let mut k = 0usize;
        m.clusters.retain(|_| {
            k += 1;
            mine.contains(&(k - 1))
        });
        m
    } else {
        let n_pieces = shellmarch_ingest::count_pieces(path)?;
        let mine = assign_round_robin(n_pieces, size, rank);
        ropts.pieces = Some(mine.clone());
        check_memory(scene, &ropts, rank)?;
        if mine.is_empty() {
            shellmarch_mesh::Mesh::default()
        } else {
            shellmarch_ingest::read(path, &ropts)?.mesh
        }
    };
    let load_s = t_load.elapsed().as_secs_f64();
    render_clusters(mesh.clusters, scene, comm, opts, Some(load_s), t_total)
}

/// Renders clusters already in memory (what an embedding solver calls every N steps): the
/// same pipeline as [`render`] after loading. `scene.mesh.path` is used only in messages.
pub fn render_clusters(
    clusters: Vec<shellmarch_mesh::Cluster>,
    scene: &Scene,
    comm: &dyn Comm,
    opts: &RenderOptions,
    load_s: Option<f64>,
    t_total: Instant,
) -> Result<Option<Report>, RenderError> {
    let (rank, size) = (comm.rank(), comm.size());
    let plan = choose_backend(scene)?;
    let mut rr = RankReport {
        rank,
        ..Default::default()
    };
    let path = &scene.mesh.path;
    if let Some(l) = load_s {
        rr.stages_s.insert("load".into(), l);
    }
    let mut prepared = Vec::with_capacity(clusters.len());
    let reorder = crate::prepare::Reorder::from_env_or(scene.mesh.reorder);
    let mut repaired = 0usize;
    let bar = progress::prepare_bar(rank, &clusters);
    let mut checked = ValidationSummary::default();
    for mut c in clusters {
        let n = c.elements.total() as u64;
        check_orientation(&mut c, scene, &mut checked, &mut repaired)?;
        prepared.push(
            PreparedCluster::with_reorder(c, &scene.mesh.field, reorder).map_err(|source| {
                RenderError::Prepare {
                    path: path.clone(),
                    source,
                }
            })?,
        );
        if let Some(b) = &bar {
            b.inc(n);
        }
    }
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    if repaired > 0 {
        info!("rank {rank}: mesh.repair: reoriented {repaired} inverted elements");
    }
    if checked.mirrored > 0 {
        info!(
            "rank {rank}: mesh.validation = \"render\": reoriented {} elements mirrored as a whole (e.g. {})",
            checked.mirrored,
            checked.mirrored_examples.join(", ")
        );
    }
    if checked.tangled > 0 {
        info!(
            "rank {rank}: mesh.validation = \"render\": {} tangled elements rendered as they are (e.g. {})",
            checked.tangled,
            checked.tangled_examples.join(", ")
        );
    }
    rr.repaired_elements = repaired as u64;
    rr.validation = checked;
    let (mut topo_s, mut bvh_s) = (0.0, 0.0);
    for p in &prepared {
        topo_s += p.topology_s;
        bvh_s += p.bvh_s;
        rr.clusters.push(p.cluster.id);
        rr.elements += p.elements() as u64;
        rr.points += p.cluster.positions.len() as u64;
        rr.shell_triangles += p.topo.shell.tris.len() as u64;
        // Positions, global ids and fields left in the cluster (element arrays are dropped).
        *rr.bytes.entry("mesh".into()).or_default() += p.cluster.bytes().total() as u64;
        *rr.bytes.entry("elements_compacted".into()).or_default() += p.compact.bytes() as u64;
        *rr.bytes.entry("connectivity".into()).or_default() +=
            p.topo.conn.neighbors.len() as u64 * 4;
        *rr.bytes.entry("shell".into()).or_default() += p.topo.shell.tris.len() as u64 * 17;
        *rr.bytes.entry("shell_bvh".into()).or_default() += p.bvh.bytes() as u64;
        *rr.bytes.entry("scalar".into()).or_default() += p.scalar.len() as u64 * 8;
    }
    rr.stages_s.insert("topology".into(), topo_s);
    rr.stages_s.insert("bvh_build".into(), bvh_s);

    // Agree on bounds, field range and the default step with every rank.
    let mut mins = [f64::INFINITY; 6];
    let mut maxs = [f64::NEG_INFINITY; 6];
    for p in &prepared {
        // The largest cluster's element count (for the default step limit).
        maxs[5] = maxs[5].max(p.elements() as f64);
        for k in 0..3 {
            mins[k] = mins[k].min(p.bounds[k]);
            maxs[k] = maxs[k].max(p.bounds[k + 3]);
        }
        if let Some((lo, hi)) = p.scalar_range {
            mins[3] = mins[3].min(lo);
            maxs[3] = maxs[3].max(hi);
        }
        if let Some(m) = p.median_edge() {
            // Smallest per-cluster median edge (as −max of −x).
            maxs[4] = maxs[4].max(-m);
        }
    }
    all_reduce_minmax(comm, &mut mins, &mut maxs);
    if !(mins[0] <= maxs[0]) {
        return Err(RenderError::Other(format!(
            "{}: the mesh has no volume elements",
            path.display()
        )));
    }
    let bounds = [mins[0], mins[1], mins[2], maxs[0], maxs[1], maxs[2]];
    let field_range = if mins[3] <= maxs[3] {
        (mins[3], maxs[3])
    } else {
        (0.0, 1.0)
    };
    let median_edge = -maxs[4];
    let tf = transfer_function(scene, field_range);
    let mode = match scene.render.mode {
        ModeKey::Volume => {
            let dt = scene.render.step.unwrap_or(step::default_dt(median_edge));
            Mode::Volume { dt }
        }
        ModeKey::Exact => Mode::Exact,
        ModeKey::PathLength => Mode::PathLength,
        ModeKey::ElementCount => Mode::ElementCount,
    };
    // Model only what the scene needs: clusters the transfer function makes fully transparent.
    if matches!(mode, Mode::Volume { .. } | Mode::Exact) {
        let (keep, skip): (Vec<_>, Vec<_>) = prepared.into_iter().partition(|p| !p.invisible(&tf));
        rr.clusters_skipped_empty = skip.iter().map(|p| p.cluster.id).collect();
        prepared = keep;
    }
    let camera = match &scene.camera {
        Some(c) => Camera::from_section(c),
        None => {
            let (w, h) = opts.default_size.unwrap_or((512, 512));
            Camera::framing(&bounds, w, h)
        }
    };
    let prm = MarchParams {
        mode,
        tf,
        early_termination: scene.render.early_termination,
        max_steps: scene
            .render
            .max_steps
            .unwrap_or_else(|| default_step_limit(maxs[5].max(0.0) as usize)),
    };
    let policy = match &scene.render.fragments {
        FragmentsKey::All(_) => FragmentPolicy::All,
        FragmentsKey::Fixed { max, overflow } => FragmentPolicy::Fixed {
            max: *max,
            overflow: match overflow {
                OverflowKey::Merge => Overflow::Merge,
                OverflowKey::Drop => Overflow::Drop,
            },
        },
    };
    let cmode = match scene.render.compositor {
        CompositorKey::Deep => CMode::Deep,
        CompositorKey::Icet => CMode::Icet,
    };
    // The device: opened after loading, so a rank that has no GPU still knows its clusters.
    let cpu_name = format!("CPU ({} threads)", rayon::current_num_threads());
    let gpu = match plan {
        Plan::Cpu => {
            if rank == 0 {
                info!("backend cpu: obvhs shell traversal and the CPU marcher on {cpu_name}");
            }
            None
        }
        Plan::Gpu {
            required,
            allow_software,
        } => match gpu_frame::open_device(allow_software) {
            Ok(ctx) => {
                let name = format!(
                    "{} ({})",
                    ctx.features().device_name,
                    ctx.features().driver_name
                );
                let qe = shellmarch_mesh::GpuFrame::quantum_exp_for_extent(
                    (bounds[3] - bounds[0])
                        .max(bounds[4] - bounds[1])
                        .max(bounds[5] - bounds[2]),
                );
                let wanted = gpu_traversal(scene.render.traversal);
                if let Some(why) =
                    wanted.and_then(|t| shellmarch_gpu::traverse::Traverser::unavailable(&ctx, t))
                {
                    return Err(RenderError::Unsupported(format!(
                        "rank {rank}: render.traversal = {:?}: {why}",
                        wanted.map_or("?", |t| t.name())
                    )));
                }
                let g = gpu_frame::GpuScene::new(ctx, &prepared, qe, wanted).map_err(|e| {
                    RenderError::Other(format!("rank {rank}: GPU setup on {name}: {e}"))
                })?;
                info!(
                    "rank {rank}: backend vulkan on {name}: {}; {:.1} MiB on the device",
                    g.traversal.reason,
                    g.device_bytes as f64 / 1048576.0
                );
                rr.stages_s.insert("gpu_upload".into(), g.upload_s);
                rr.bytes.insert("device".into(), g.device_bytes);
                Some((g, name))
            }
            Err(e) if required => {
                return Err(RenderError::Unsupported(format!(
                    "rank {rank}: render.backend = \"vulkan\": no usable Vulkan device: {e}"
                )))
            }
            Err(e) => {
                info!("rank {rank}: backend auto: no hardware GPU ({e}); using obvhs traversal and the CPU marcher on {cpu_name}");
                None
            }
        },
    };
    let (backend, traversal, device) = match &gpu {
        Some((g, name)) => ("vulkan", g.traversal.traversal.name(), name.clone()),
        None => ("cpu", "cpu", cpu_name),
    };
    rr.device = device.clone();
    if rank == 0 {
        info!(
            "rendering {}x{} on {size} rank(s), mode {:?}, {} fragments, compositor {:?}",
            camera.width,
            camera.height,
            prm.mode,
            match policy {
                FragmentPolicy::All => "all".to_string(),
                FragmentPolicy::Fixed { max, .. } => format!("max {max}"),
            },
            cmode
        );
    }

    // Frames: the first is the warm-up; `frames` more orbit the target.
    let mut frame_times = Vec::new();
    let mut result: Option<(Image, frame::FrameDiag)> = None;
    let mut composite_s = 0.0;
    let mut last_counts: Vec<u32> = Vec::new();
    let n_frames = 1 + opts.frames;
    for f in 0..n_frames {
        let cam = if f == 0 || opts.frames == 0 {
            camera
        } else {
            camera.orbit(opts.orbit_deg * f as f64 / opts.frames as f64)
        };
        let tf0 = Instant::now();
        // One rank, every fragment, deep compositing: the whole frame on the device.
        if let Some((g, _)) = &gpu {
            let blocker = if size > 1 {
                Some(format!(
                    "{size} ranks: fragments go through the MPI compositor"
                ))
            } else if policy != FragmentPolicy::All {
                Some("fragments with a maximum per pixel: the host's fragment store".into())
            } else if cmode != CMode::Deep {
                Some("compositor icet: the host's compositor".into())
            } else {
                g.device_frame_blocker(&prepared, &cam)
            };
            if let Some(why) = &blocker {
                if f == 0 {
                    info!("rank {rank}: frame in stages (GPU traversal and march, host compositing): {why}");
                }
                rr.device_frame = format!("no: {why}");
            } else {
                let (img, diag, stats, stages, dr) = g
                    .render_image(&prepared, &cam, &prm)
                    .map_err(|e| RenderError::Other(format!("rank {rank}: {e}")))?;
                for (k, v) in stages {
                    rr.stages_s.insert(format!("gpu.{k}"), v / 1000.0);
                }
                if f == 0 {
                    info!(
                        "rank {rank}: frame on the device: {} submission(s), {:.1} MiB of frame buffers",
                        dr.submissions,
                        dr.frame_buffer_bytes as f64 / 1048576.0
                    );
                }
                rr.stages_s.insert("frame_submit_s".into(), dr.submit_s);
                rr.stages_s.insert("frame_record_s".into(), dr.record_s);
                rr.stages_s.insert("frame_readback_s".into(), dr.readback_s);
                rr.stages_s
                    .insert("frame_host_image_s".into(), dr.host_image_s);
                rr.stages_s.insert("frame_wall_s".into(), dr.frame_wall_s);
                rr.stages_s
                    .insert("frame_kernels_s".into(), dr.frame_kernels_s);
                rr.stages_s.insert("traversal".into(), stats.traversal_s);
                rr.stages_s.insert("marching".into(), stats.marching_s);
                rr.bytes
                    .insert("device_frame_buffers".into(), dr.frame_buffer_bytes);
                rr.submissions = dr.submissions;
                rr.device_frame = "yes".into();
                last_counts = img.fragments.clone();
                rr.fragments_max_per_pixel = img.fragments.iter().copied().max().unwrap_or(0);
                rr.fragments_mean_per_pixel = img.fragments.iter().map(|&x| x as f64).sum::<f64>()
                    / img.fragments.len().max(1) as f64;
                rr.fragments_overflowed = 0;
                rr.frame = stats;
                composite_s = 0.0;
                rr.composite = CompositeReport::default();
                rr.stages_s.insert("compositing".into(), 0.0);
                frame_times.push(tf0.elapsed().as_secs_f64());
                result = Some((img, diag));
                continue;
            }
        }
        let s0 = gpu.as_ref().map_or(0, |(g, _)| g.ctx.submissions());
        let (lists, diag, stats) = match &gpu {
            None => frame::render_fragments(&prepared, &cam, &prm, policy),
            Some((g, _)) => {
                let (l, d, st, gpu_ms) = g
                    .render_fragments(&prepared, &cam, &prm, policy)
                    .map_err(|e| RenderError::Other(format!("rank {rank}: {e}")))?;
                for (k, v) in gpu_ms {
                    rr.stages_s.insert(format!("gpu.{k}"), v / 1000.0);
                }
                (l, d, st)
            }
        };
        last_counts = lists.offsets.windows(2).map(|w| w[1] - w[0]).collect();
        rr.fragments_max_per_pixel = lists.max_list();
        rr.fragments_mean_per_pixel =
            lists.frags.len() as f64 / (lists.offsets.len().max(2) - 1) as f64;
        rr.fragments_overflowed = lists.overflowed;
        if gpu.is_some() {
            rr.stages_s.insert("traversal".into(), stats.traversal_s);
            rr.stages_s.insert("marching".into(), stats.marching_s);
        } else {
            // Interleaved per ray on the CPU path.
            rr.stages_s
                .insert("traversal_and_marching".into(), stats.traversal_s);
        }
        rr.frame = stats;
        rr.submissions = gpu.as_ref().map_or(0, |(g, _)| g.ctx.submissions() - s0);
        // icet ordering key: this rank's clusters' nearest bounding-box distance to the eye.
        let key = prepared
            .iter()
            .map(|p| box_distance(&p.bounds, cam.eye))
            .fold(f64::INFINITY, f64::min);
        let tc = Instant::now();
        let (img, cstats) = shellmarch_composite::composite(comm, &lists, cmode, key)
            .map_err(|e| RenderError::Composite(e.to_string()))?;
        composite_s = tc.elapsed().as_secs_f64();
        rr.composite = CompositeReport {
            bytes_sent: cstats.bytes_sent,
            bytes_received: cstats.bytes_received,
            host_copies: cstats.host_copies,
            host_copy_bytes: cstats.host_copy_bytes,
            counter_bits: cstats.counter_bits,
            fragments_sent: cstats.fragments_sent,
            fragments_received: cstats.fragments_received,
            exchange_s: cstats.seconds_exchange,
            merge_s: cstats.seconds_merge,
        };
        rr.stages_s.insert("compositing".into(), composite_s);
        frame_times.push(tf0.elapsed().as_secs_f64());
        if let Some(img) = img {
            result = Some((img, diag));
        }
    }

    // Per-rank fragment heat maps (paper Fig. 15): every rank's counts gathered on rank 0.
    let rank_counts = if opts.heatmap.is_some() {
        Some(gather_counts(comm, &last_counts)?)
    } else {
        None
    };
    // Gather every rank's report on rank 0.
    let mine_json = serde_json::to_vec(&rr).map_err(|e| RenderError::Other(e.to_string()))?;
    let per_rank = gather_reports(comm, &mine_json)?;
    let Some((mut img, diag)) = result else {
        return Ok(None);
    };
    if matches!(prm.mode, Mode::PathLength | Mode::ElementCount) {
        for (p, &n) in img.rgba.iter_mut().zip(&img.fragments) {
            p[3] = if n > 0 { 1.0 } else { 0.0 };
        }
    }
    if let Some(p) = &opts.exr {
        output::write_exr(
            p,
            &img,
            &output::Diagnostics {
                steps: (size == 1).then_some(&diag.steps[..]),
            },
        )?;
    }
    if let Some(p) = &opts.png {
        output::write_png(p, &img, scene.render.background)?;
    }
    if let Some(p) = &opts.heatmap {
        output::write_heatmap(p, img.width, img.height, &img.fragments)?;
        for (r, counts) in rank_counts.iter().flatten().enumerate() {
            let stem = p
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            output::write_heatmap(
                &p.with_file_name(format!("{stem}_rank{r}.png")),
                img.width,
                img.height,
                counts,
            )?;
        }
    }
    let lost = per_rank.iter().map(|r| r.frame.lost_segments).sum();
    let report = Report {
        ranks: size,
        backend: backend.into(),
        traversal: traversal.into(),
        device,
        mode: format!("{:?}", scene.render.mode).to_lowercase(),
        step: match prm.mode {
            Mode::Volume { dt } => Some(dt),
            _ => None,
        },
        compositor: format!("{:?}", scene.render.compositor).to_lowercase(),
        fragments: match policy {
            FragmentPolicy::All => "all".into(),
            FragmentPolicy::Fixed { max, overflow } => {
                format!("max {max}, {overflow:?}").to_lowercase()
            }
        },
        width: img.width,
        height: img.height,
        fragments_max_per_pixel_all_ranks: img.fragments.iter().copied().max().unwrap_or(0),
        fragments_mean_per_pixel_all_ranks: img.fragments.iter().map(|&x| x as f64).sum::<f64>()
            / img.fragments.len().max(1) as f64,
        per_rank,
        lost_segments: lost,
        composite_s,
        frame_times_s: frame_times,
        total_s: t_total.elapsed().as_secs_f64(),
    };
    if let Some(p) = &opts.report {
        let text =
            serde_json::to_string_pretty(&report).map_err(|e| RenderError::Other(e.to_string()))?;
        let tmp = p.with_extension("json.tmp");
        std::fs::write(&tmp, text)
            .and_then(|_| std::fs::rename(&tmp, p))
            .map_err(|e| {
                RenderError::Other(format!("{}: cannot write report: {e}", p.display()))
            })?;
    }
    Ok(Some(report))
}

/// What the scene asks of the backend, checked before loading.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Plan {
    Cpu,
    /// Vulkan: `required` when the scene says `backend = "vulkan"` (then a software device is
    /// acceptable too, since it was asked for); otherwise (`auto`) a hardware GPU or the CPU.
    Gpu {
        required: bool,
        allow_software: bool,
    },
}

/// Backend choice: validated here, logged when made, never silent.
fn choose_backend(scene: &Scene) -> Result<Plan, RenderError> {
    let unsupported = |m: String| Err(RenderError::Unsupported(m));
    match (scene.render.backend, scene.render.traversal) {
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

fn box_distance(b: &[f64; 6], p: [f64; 3]) -> f64 {
    let mut d2 = 0.0;
    for k in 0..3 {
        let e = (b[k] - p[k]).max(0.0).max(p[k] - b[k + 3]);
        d2 += e * e;
    }
    d2.sqrt()
}

/// Every rank's per-pixel counts on rank 0 (empty on the others).
fn gather_counts(comm: &dyn Comm, mine: &[u32]) -> Result<Vec<Vec<u32>>, RenderError> {
    let bytes: Vec<u8> = mine.iter().flat_map(|c| c.to_le_bytes()).collect();
    let n = comm.size();
    if comm.rank() == 0 {
        let sizes = vec![bytes.len(); n];
        let mut buf = vec![0u8; bytes.len() * n];
        comm.gather_v(&bytes, Some((&mut buf, &sizes)));
        Ok(buf
            .chunks_exact(bytes.len().max(1))
            .map(|c| {
                c.chunks_exact(4)
                    .map(|w| u32::from_le_bytes(w.try_into().unwrap()))
                    .collect()
            })
            .collect())
    } else {
        comm.gather_v(&bytes, None);
        Ok(Vec::new())
    }
}

fn gather_reports(comm: &dyn Comm, mine: &[u8]) -> Result<Vec<RankReport>, RenderError> {
    // Sizes first (through Alltoallv, so every rank knows every size), then the bytes.
    let n = comm.size();
    let len = (mine.len() as u64).to_le_bytes();
    let send: Vec<u8> = (0..n).flat_map(|_| len).collect();
    let mut recv = vec![0u8; 8 * n];
    comm.all_to_all_v(&send, &vec![8; n], &mut recv, &vec![8; n]);
    let sizes: Vec<usize> = recv
        .chunks_exact(8)
        .map(|c| u64::from_le_bytes(c.try_into().unwrap()) as usize)
        .collect();
    if comm.rank() == 0 {
        let mut buf = vec![0u8; sizes.iter().sum()];
        comm.gather_v(mine, Some((&mut buf, &sizes)));
        let mut out = Vec::new();
        let mut off = 0;
        for s in sizes {
            out.push(
                serde_json::from_slice(&buf[off..off + s])
                    .map_err(|e| RenderError::Other(e.to_string()))?,
            );
            off += s;
        }
        Ok(out)
    } else {
        comm.gather_v(mine, None);
        Ok(Vec::new())
    }
}
