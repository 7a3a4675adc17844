//! # shellmarch-render — the pipeline users run
//!
//! `scene file → load this rank's clusters (only the rendered field) → per cluster: topology and
//! shell BVH → per frame: shell traversal + element marching → fragments → deep compositing →
//! EXR / PNG / JSON report`. The same code runs alone ([`shellmarch_composite::LocalComm`]) and
//! under `mpirun` (`MpiComm`, feature `mpi`); clusters are assigned to ranks round-robin.
//!
//! Both backends, the CPU path (the shell traversal from per-frame screen bins of the shells,
//! obvhs BVH walks where the eye is next to a shell triangle's plane, and the CPU marcher) and
//! the Vulkan path, sit behind one trait ([`backend::Backend`]) driven by
//! [`backend::PreparedScene`], which `shellmarch render` and embedding solvers share. `backend = "auto"` logs what it chose and why.

pub mod backend;
pub mod camera;
pub mod frame;
pub mod gpu_frame;
pub mod memory;
pub mod output;
pub mod prepare;
pub mod presets;
pub mod progress;
pub mod scene;
mod screen;
pub mod step;

use scene::{ComponentKey, Scene, TimeStepKey};
use serde::Serialize;
use shellmarch_composite::{Comm, FragmentPolicy, Image};
use shellmarch_march::{Mode, TransferFunction};
use std::path::PathBuf;
use std::time::Instant;
use tracing::info;

/// What can go wrong rendering. Variants that wrap another error name only the context in
/// their message; the source's text comes from [`std::error::Error::source`] (the CLI prints the
/// chain).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RenderError {
    #[error(transparent)]
    Scene(#[from] scene::SceneError),
    #[error("reading the mesh")]
    Ingest(#[from] shellmarch_ingest::IngestError),
    #[error("{path}")]
    Prepare {
        path: PathBuf,
        source: prepare::PrepareError,
    },
    #[error(transparent)]
    Output(#[from] output::OutputError),
    #[error("rank {rank}: compositing")]
    Composite {
        rank: usize,
        source: shellmarch_composite::CompositeError,
    },
    /// A Vulkan call failed (device setup, upload or a frame).
    #[error("rank {rank}: GPU {stage} on {device}")]
    Device {
        rank: usize,
        device: String,
        stage: &'static str,
        source: Box<gpu_frame::GpuFrameError>,
    },
    /// The scene asks for something this build or device cannot do.
    #[error("{0}")]
    Unsupported(String),
    /// `mesh.validation = "strict"` and the mesh has inverted elements.
    #[error("{path}: {count} inverted elements (e.g. {examples}); set mesh.repair = true to reorient them, or fix the mesh", path = path.display())]
    Inverted {
        path: PathBuf,
        count: usize,
        examples: String,
    },
    /// `mesh.validation = "strict"` and the mesh has mirrored or tangled elements.
    #[error("{path}: {mirrored} mirrored and {tangled} tangled elements as the marcher sees them (e.g. {examples}); mesh.validation = \"strict\" refuses them (\"render\" reorients mirrored ones and renders tangled ones as they are)", path = path.display())]
    MirroredOrTangled {
        path: PathBuf,
        mirrored: usize,
        tangled: usize,
        examples: String,
    },
    /// No rank has a volume element.
    #[error("{path}: the mesh has no volume elements", path = path.display())]
    NoVolume { path: PathBuf },
    /// The memory estimate exceeds the memory available.
    #[error("rank {}: loading {} needs an estimated {} of host memory at its {} peak ({}), {} available; use more ranks, or set mesh.memory_check = false (--no-memory-check) if you know it fits", .0.rank, .0.path.display(), .0.needed, .0.phase, .0.parts, .0.available)]
    Memory(Box<MemoryRefusal>),
    /// Another rank failed; its message.
    #[error("rank {rank} failed: {message}")]
    OtherRank { rank: usize, message: String },
    /// A cluster index past this rank's clusters.
    #[error("cluster index {index}: this rank has {count} clusters")]
    NoSuchCluster { index: usize, count: usize },
    /// New positions of a cluster, not as many as it has vertices.
    #[error("cluster {cluster}: {got} positions, the cluster has {want} vertices")]
    PositionCount {
        cluster: u32,
        got: usize,
        want: usize,
    },
    /// The report could not be written.
    #[error("{path}: cannot write report", path = path.display())]
    Report {
        path: PathBuf,
        source: std::io::Error,
    },
    /// A rank's report could not be encoded or decoded.
    #[error("report of rank {rank}")]
    ReportJson {
        rank: usize,
        source: serde_json::Error,
    },
}

/// A refused load: the estimate, its peak phase and parts, and the memory available.
#[derive(Debug)]
pub struct MemoryRefusal {
    pub rank: usize,
    pub path: PathBuf,
    pub needed: String,
    pub phase: String,
    pub parts: String,
    pub available: String,
}

pub use shellmarch_gpu::options::TraversalOptions;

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
    /// How the GPU shell traversal is chosen and run (the CLI reads them from the environment,
    /// `TraversalOptions::from_env`).
    pub traversal: TraversalOptions,
    /// How to open the Vulkan device (the program reads them: `ContextOptions::from_env`).
    pub device: shellmarch_vk::ContextOptions,
    /// The CPU frame's options (the CLI reads them from the environment).
    pub cpu: frame::CpuOptions,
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

/// The alpha the outputs carry: in `path_length` and `element_count` modes a pixel is opaque
/// where a ray met the mesh (any fragment) and clear elsewhere, whatever the composited alpha.
pub fn output_alpha(img: &mut Image, mode: Mode) {
    if matches!(mode, Mode::PathLength | Mode::ElementCount) {
        for (p, &n) in img.rgba.iter_mut().zip(&img.fragments) {
            p[3] = if n > 0 { 1.0 } else { 0.0 };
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
    let gpu = !matches!(
        backend::choose_backend(scene.render.backend, scene.render.traversal)?,
        backend::Plan::Cpu
    );
    // The scene's renumbering (`CpuOptions::reorder` overrides it only for A/B runs).
    let reorder = scene.mesh.reorder != prepare::Reorder::None;
    let est = memory::estimate(&pieces, rayon::current_num_threads(), pixels, gpu, reorder);
    let avail = mem_available();
    info!(
        "rank {rank}: memory estimate {} at {} ({}){}",
        memory::gib(est.bytes),
        est.phase,
        est.describe(),
        avail.map_or(String::new(), |a| format!("; {} available", memory::gib(a)))
    );
    match avail {
        Some(a) if est.bytes > a && scene.mesh.memory_check => {
            Err(RenderError::Memory(Box::new(MemoryRefusal {
                rank,
                path: path.clone(),
                needed: memory::gib(est.bytes),
                phase: est.phase.to_string(),
                parts: est.describe(),
                available: memory::gib(a),
            })))
        }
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
    // Fail before loading if the scene asks for a backend combination that does not exist.
    backend::choose_backend(scene.render.backend, scene.render.traversal)?;
    let (clusters, load_s) = load_rank_clusters(scene, comm)?;
    render_clusters(clusters, scene, comm, opts, Some(load_s), t_total)
}

/// Loads this rank's share of the scene's clusters (round robin by piece) with only the
/// rendered field, as [`render`] does; returns them and the seconds it took.
pub fn load_rank_clusters(
    scene: &Scene,
    comm: &dyn Comm,
) -> Result<(Vec<shellmarch_mesh::Cluster>, f64), RenderError> {
    let (rank, size) = (comm.rank(), comm.size());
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
    Ok((mesh.clusters, t_load.elapsed().as_secs_f64()))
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
    let reorder = match opts.cpu.reorder {
        Some(r) => {
            tracing::info!("CpuOptions::reorder overrides mesh.reorder: {r:?}");
            r
        }
        None => scene.mesh.reorder,
    };
    let mut ps = backend::PreparedScene::new(
        clusters,
        backend::PrepareSpec {
            traversal_options: opts.traversal.clone(),
            device_options: opts.device.clone(),
            cpu_options: opts.cpu,
            ..backend::PrepareSpec::from_scene(scene, reorder)
        },
        comm,
    )?;
    if let Some(l) = load_s {
        ps.report.stages_s.insert("load".into(), l);
    }
    let spec = ps.frame_spec(scene, opts.default_size.unwrap_or((512, 512)), comm)?;
    let (camera, prm, policy, cmode) = (spec.camera, &spec.params, spec.policy, spec.compositor);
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
    let mut fs = spec.clone();
    for f in 0..n_frames {
        fs.camera = if f == 0 || opts.frames == 0 {
            camera
        } else {
            camera.orbit(opts.orbit_deg * f as f64 / opts.frames as f64)
        };
        let tf0 = Instant::now();
        let out = ps.render(&fs, comm)?;
        composite_s = out.composite_s;
        last_counts = out.counts;
        frame_times.push(tf0.elapsed().as_secs_f64());
        if let Some(r) = out.image {
            result = Some(r);
        }
    }
    let rr = ps.report.clone();
    let (backend, traversal, device) = {
        let b = ps.backend();
        (b.name(), b.traversal(), b.device().to_string())
    };

    // Per-rank fragment heat maps (paper Fig. 15): every rank's counts gathered on rank 0.
    let rank_counts = if opts.heatmap.is_some() {
        Some(gather_counts(comm, &last_counts)?)
    } else {
        None
    };
    // Gather every rank's report on rank 0.
    let mine_json =
        serde_json::to_vec(&rr).map_err(|source| RenderError::ReportJson { rank, source })?;
    let per_rank = gather_reports(comm, &mine_json)?;
    let Some((mut img, diag)) = result else {
        return Ok(None);
    };
    output_alpha(&mut img, prm.mode);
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
        let text = serde_json::to_string_pretty(&report)
            .map_err(|source| RenderError::ReportJson { rank, source })?;
        let tmp = p.with_extension("json.tmp");
        std::fs::write(&tmp, text)
            .and_then(|_| std::fs::rename(&tmp, p))
            .map_err(|source| RenderError::Report {
                path: p.clone(),
                source,
            })?;
    }
    Ok(Some(report))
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
                serde_json::from_slice(&buf[off..off + s]).map_err(|source| {
                    RenderError::ReportJson {
                        rank: out.len(),
                        source,
                    }
                })?,
            );
            off += s;
        }
        Ok(out)
    } else {
        comm.gather_v(mine, None);
        Ok(Vec::new())
    }
}
