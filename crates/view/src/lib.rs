//! # shellmarch-view — the interactive viewer
//!
//! `shellmarch view` opens a scene (or the demo lander) and shows frames of the library's own
//! pipeline through wgpu: in a winit window with an egui panel ([`window`]), or offscreen
//! (`--headless`). One [`server::Server`] per rank holds the prepared scene for the whole run,
//! so moving the camera or editing the transfer function never rebuilds mesh state; it runs on
//! the calling thread (where the communicator lives) while rank 0's front end runs on its own
//! thread and never waits for a frame in flight. Under MPI rank 0 broadcasts every request
//! ([`shellmarch_composite::Comm::broadcast`]); all ranks render and the deep compositor
//! assembles the frame on rank 0.
//!
//! While the view moves, frames are rendered at `1/reduce` of the size (bilinear upscaling);
//! once it stops, the full frame follows ([`Player`] for scripts, the window's own loop
//! otherwise).

pub mod colormap;
pub mod legend;
mod panel;
pub mod present;
pub mod script;
pub mod server;
pub mod state;
mod window;

use script::{Script, ScriptFrame};
use serde::Serialize;
use server::{Info, Msg, Rendered, Reply, Server};
use shellmarch_composite::Comm;
use shellmarch_render::backend::PrepareSpec;
use shellmarch_render::scene::Scene;
use state::ViewState;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, Sender};
use std::time::{Duration, Instant};

#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ViewError {
    #[error(transparent)]
    Render(#[from] shellmarch_render::RenderError),
    #[error(transparent)]
    Script(#[from] script::ScriptError),
    #[error(transparent)]
    Colormap(#[from] colormap::ColormapError),
    #[error("wgpu: {0}")]
    Wgpu(String),
    #[error("window: {0}")]
    Window(String),
    #[error("{path}: {message}")]
    Write { path: PathBuf, message: String },
    /// An image file could not be written (the error names it).
    #[error(transparent)]
    Output(#[from] shellmarch_render::output::OutputError),
    #[error("rank {rank}: {message}")]
    Rank { rank: usize, message: String },
    #[error("{0}")]
    Invalid(String),
}

/// How to run the viewer.
pub struct ViewOptions {
    pub scene: Scene,
    /// A script and its path (for messages): played, then the viewer exits.
    pub script: Option<(Script, PathBuf)>,
    /// Save every scripted frame, at full quality and without the panel, as
    /// `DIR/frame_0000.png`, ….
    pub screenshot: Option<PathBuf>,
    /// No window: the same wgpu passes into an offscreen texture.
    pub headless: bool,
    /// While the view moves, frames are rendered at `1/reduce` of the size per axis.
    pub reduce: u32,
    /// Where the save key writes `view_NNNN.{png,exr,toml,json}`.
    pub save_dir: PathBuf,
    /// Transfer-function points and range that replace the scene's (a ParaView colormap,
    /// [`colormap::import`]).
    pub colormap: Option<(Vec<[f64; 5]>, [f64; 2])>,
    /// The opening camera (eye, target, up, field of view) instead of the scene's
    /// ([`state::parse_camera`]).
    pub camera: Option<shellmarch_render::scene::CameraSection>,
    /// Draw the colour legend ([`legend`]) into every screenshot.
    pub legend: bool,
    pub traversal: shellmarch_render::TraversalOptions,
    pub device: shellmarch_vk::ContextOptions,
    pub cpu: shellmarch_render::frame::CpuOptions,
}

/// What a run measured (rank 0), printed by `shellmarch view --json`.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Summary {
    pub width: u32,
    pub height: u32,
    pub ranks: usize,
    pub elements: u64,
    pub backend: String,
    pub traversal: String,
    pub device: String,
    pub wgpu_adapter: String,
    /// Seconds to load and prepare the scene (rank 0).
    pub prepare_s: f64,
    /// Full-quality frames shown.
    pub frames: usize,
    /// Frames shown while the view moved (reduced, or full with `reduce` 1) and their rate
    /// (request to shown).
    pub moving_frames: usize,
    pub moving_fps: Option<f64>,
    /// Seconds from the view stopping to its full-quality frame shown: mean and largest.
    pub full_quality_s: Option<f64>,
    pub full_quality_s_max: Option<f64>,
    /// Lost segments of the last full frame (all ranks).
    pub lost_segments: u64,
    pub screenshots: usize,
    /// The camera at the end (after the script, or where the user left it).
    pub eye: [f64; 3],
    pub target: [f64; 3],
    pub up: [f64; 3],
}

#[derive(Default)]
struct Stats {
    moving: Vec<f64>,
    full_after_stop: Vec<f64>,
    frames: usize,
    screenshots: usize,
    lost: u64,
}

impl Stats {
    fn summary(&self, info: &Info, adapter: &str, last: &ViewState) -> Summary {
        let size = (last.width, last.height);
        let mean = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
        Summary {
            width: size.0,
            height: size.1,
            ranks: info.ranks,
            elements: info.elements,
            backend: info.backend.clone(),
            traversal: info.traversal.clone(),
            device: info.device.clone(),
            wgpu_adapter: adapter.into(),
            prepare_s: info.prepare_s,
            frames: self.frames,
            moving_frames: self.moving.len(),
            moving_fps: mean(&self.moving).map(|m| 1.0 / m.max(1e-12)),
            full_quality_s: mean(&self.full_after_stop),
            full_quality_s_max: self.full_after_stop.iter().copied().reduce(f64::max),
            lost_segments: self.lost,
            screenshots: self.screenshots,
            eye: last.eye,
            target: last.target,
            up: last.up,
        }
    }
}

/// Rank 0's handle on the server: requests out, replies in.
struct Client {
    tx: Sender<Msg>,
    rx: Receiver<Reply>,
    next_id: u64,
}

impl Client {
    fn send(&mut self, state: &ViewState, reduce: u32) -> u64 {
        self.next_id += 1;
        let _ = self.tx.send(Msg::Frame {
            id: self.next_id,
            state: state.clone(),
            reduce,
        });
        self.next_id
    }

    /// Renders and waits (the headless front end has nothing else to do meanwhile).
    fn frame(&mut self, state: &ViewState, reduce: u32) -> Result<Rendered, ViewError> {
        let id = self.send(state, reduce);
        loop {
            match self.rx.recv() {
                Ok(Reply::Frame(r)) if r.id == id => return Ok(*r),
                Ok(Reply::Frame(_)) | Ok(Reply::Bounds(_)) => continue,
                Ok(Reply::Failed(e)) => return Err(ViewError::Invalid(e)),
                Err(_) => return Err(ViewError::Invalid("the render server stopped".into())),
            }
        }
    }
}

/// A script's frames in order: each moving frame at the interactive quality (and also at full
/// quality when every frame is saved), each keyframe's last frame at full quality.
pub struct Player {
    /// The opening view, rendered once at full quality before the script and not counted
    /// (device uploads and pipeline builds happen in it).
    warm_up: Option<ViewState>,
    frames: Vec<ScriptFrame>,
    k: usize,
    full_phase: bool,
    save_all: bool,
    reduce: u32,
}

/// What to do once a frame is shown.
pub(crate) struct Shown {
    /// Save it as screenshot number `n`.
    pub shot: Option<usize>,
    pub wait: Duration,
}

impl Player {
    pub fn new(start: &ViewState, frames: Vec<ScriptFrame>, save_all: bool, reduce: u32) -> Player {
        Player {
            warm_up: Some(start.clone()),
            frames,
            k: 0,
            full_phase: false,
            save_all,
            reduce: reduce.max(1),
        }
    }

    /// The next frame to render (`state`, `reduce`), or `None` at the end.
    pub fn next(&self) -> Option<(&ViewState, u32)> {
        if let Some(w) = &self.warm_up {
            return Some((w, 1));
        }
        let f = self.frames.get(self.k)?;
        if f.moving && !self.full_phase && self.reduce > 1 {
            Some((&f.state, self.reduce))
        } else {
            Some((&f.state, 1))
        }
    }

    /// The frame [`Player::next`] gave was shown after `elapsed` seconds.
    fn shown(&mut self, reduce: u32, elapsed: f64, stats: &mut Stats) -> Shown {
        if self.warm_up.take().is_some() {
            return Shown {
                shot: None,
                wait: Duration::ZERO,
            };
        }
        let f = &self.frames[self.k];
        if reduce > 1 {
            stats.moving.push(elapsed);
            if self.save_all {
                self.full_phase = true;
            } else {
                self.k += 1;
            }
            return Shown {
                shot: None,
                wait: Duration::ZERO,
            };
        }
        if !f.moving {
            stats.full_after_stop.push(elapsed);
        } else if self.reduce == 1 {
            // No reduction: the moving frames are full frames.
            stats.moving.push(elapsed);
        }
        stats.frames += 1;
        let shot = self.save_all.then_some(stats.screenshots);
        let wait = Duration::from_secs_f64(f.wait_s);
        self.k += 1;
        self.full_phase = false;
        Shown { shot, wait }
    }
}

/// A write error naming the file.
fn write_err(path: &Path, e: &dyn std::fmt::Display) -> ViewError {
    ViewError::Write {
        path: path.into(),
        message: e.to_string(),
    }
}

/// Saves screenshot `n` (the view texture, no panel) in `dir`, with the colour legend of
/// `legend` drawn in when given.
fn screenshot(
    dir: &Path,
    n: usize,
    (w, h, mut rgba): (u32, u32, Vec<u8>),
    legend: Option<&ViewState>,
) -> Result<PathBuf, ViewError> {
    if let Some(s) = legend {
        legend::draw(&mut rgba, w, h, &s.points, s.range);
    }
    let p = dir.join(format!("frame_{n:04}.png"));
    shellmarch_render::output::write_rgba8_png(&p, w, h, &rgba)?;
    Ok(p)
}

/// The first unused `dir/{prefix}_NNNN.{ext}`.
fn unused_name(dir: &Path, prefix: &str, ext: &str) -> Result<PathBuf, ViewError> {
    (0..10_000)
        .map(|i| dir.join(format!("{prefix}_{i:04}.{ext}")))
        .find(|p| !p.exists())
        .ok_or_else(|| write_err(dir, &format!("{prefix}_0000 … {prefix}_9999 all exist")))
}

/// The camera-save key: the camera as a `[camera]` TOML, `dir/camera_NNNN.toml` with the
/// first unused number.
pub fn save_camera(dir: &Path, state: &ViewState) -> Result<PathBuf, ViewError> {
    std::fs::create_dir_all(dir).map_err(|e| write_err(dir, &e))?;
    let p = unused_name(dir, "camera", "toml")?;
    std::fs::write(&p, state::camera_toml(state)).map_err(|e| write_err(&p, &e))?;
    Ok(p)
}

/// Reads a camera file (or a scene's `[camera]`): what `--camera` and the camera-load key do.
pub fn load_camera(path: &Path) -> Result<shellmarch_render::scene::CameraSection, ViewError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| ViewError::Invalid(format!("{}: cannot read: {e}", path.display())))?;
    state::parse_camera(&text, path).map_err(ViewError::Invalid)
}

/// Reads a ParaView colormap JSON: what `--colormap` and the panel's import do.
pub fn load_colormap(path: &Path) -> Result<(Vec<[f64; 5]>, [f64; 2]), ViewError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| ViewError::Invalid(format!("{}: cannot read: {e}", path.display())))?;
    Ok(colormap::import(&text, path)?)
}

/// The save key: the frame as PNG and EXR (as `shellmarch render` writes them), the view as a
/// scene TOML that renders it and the transfer function as a ParaView colormap JSON, named
/// `view_NNNN.*` with the first unused number.
pub fn save_view(dir: &Path, base: &Scene, r: &Rendered) -> Result<PathBuf, ViewError> {
    std::fs::create_dir_all(dir).map_err(|e| write_err(dir, &e))?;
    let stem = unused_name(dir, "view", "toml")?.with_extension("");
    let mut state = r.state.clone();
    (state.width, state.height) = (r.width, r.height);
    let png = stem.with_extension("png");
    shellmarch_render::output::write_png(&png, &r.image, base.render.background)?;
    let exr = stem.with_extension("exr");
    shellmarch_render::output::write_exr(
        &exr,
        &r.image,
        &shellmarch_render::output::Diagnostics { steps: None },
    )?;
    let toml_path = stem.with_extension("toml");
    let text = state::scene_toml(base, &state).map_err(|e| write_err(&toml_path, &e))?;
    std::fs::write(&toml_path, text).map_err(|e| write_err(&toml_path, &e))?;
    let json_path = stem.with_extension("json");
    let name = stem.file_name().unwrap_or_default().to_string_lossy();
    std::fs::write(
        &json_path,
        colormap::export(&state.render_points(), state.range, &name),
    )
    .map_err(|e| write_err(&json_path, &e))?;
    tracing::info!(
        "view: saved {}, {} and {}",
        png.display(),
        exr.display(),
        toml_path.display()
    );
    Ok(toml_path)
}

/// What the front end starts from.
pub(crate) struct Start {
    pub info: Info,
    pub base: Scene,
    pub state: ViewState,
}

/// Runs the viewer on every rank of `comm` (collective): rank 0 returns the summary.
pub fn run(comm: &dyn Comm, opts: ViewOptions) -> Result<Option<Summary>, ViewError> {
    let spec = PrepareSpec {
        traversal_options: opts.traversal.clone(),
        device_options: opts.device.clone(),
        cpu_options: opts.cpu,
        ..PrepareSpec::from_scene(&opts.scene, opts.scene.mesh.reorder)
    };
    let mut server = Server::new(&opts.scene, comm, spec)?;
    if comm.rank() != 0 {
        server.serve_other(comm)?;
        return Ok(None);
    }
    let info = server.info.clone();
    tracing::info!(
        "view: {} elements on {} rank(s), backend {} ({}), traversal {}; prepared in {:.2}s",
        info.elements,
        info.ranks,
        info.backend,
        info.device,
        info.traversal,
        info.prepare_s
    );
    let mut state = ViewState::from_scene(&opts.scene, &server.camera, info.field_range);
    if let Some((points, range)) = &opts.colormap {
        state.points = points.clone();
        state.range = *range;
    }
    if let Some(c) = &opts.camera {
        state = state.with_camera(c);
    }
    let start = Start {
        info,
        base: server.base().clone(),
        state,
    };
    let (req_tx, req_rx) = std::sync::mpsc::channel();
    let (rep_tx, rep_rx) = std::sync::mpsc::channel();
    // The front end starts only now: the render backend's device already exists.
    let front = std::thread::Builder::new()
        .name("shellmarch-view".into())
        .spawn(move || {
            let client = Client {
                tx: req_tx,
                rx: rep_rx,
                next_id: 0,
            };
            if opts.headless {
                headless(start, client, &opts)
            } else {
                window::run(start, client, &opts)
            }
        })
        .map_err(|e| ViewError::Window(format!("cannot start the front-end thread: {e}")))?;
    // Serves until the front end sends quit or ends (its request channel closes).
    let served = server.serve_root(comm, req_rx, rep_tx);
    let front = front
        .join()
        .map_err(|_| ViewError::Window("the front-end thread panicked".into()))?;
    served?;
    front.map(Some)
}

/// The script's frames, or the opening view alone.
fn script_frames(opts: &ViewOptions, start: &ViewState) -> Result<Vec<ScriptFrame>, ViewError> {
    Ok(match &opts.script {
        Some((s, path)) => s.frames(start, path)?,
        None => vec![ScriptFrame {
            state: start.clone(),
            moving: false,
            wait_s: 0.0,
        }],
    })
}

/// No window: plays the script (or shows the opening view once) into the offscreen texture.
fn headless(start: Start, mut client: Client, opts: &ViewOptions) -> Result<Summary, ViewError> {
    let instance = present::Gpu::instance(opts.device.validation);
    let gpu = present::Gpu::new(instance, None, &start.info.device)?;
    let mut presenter = present::Presenter::new(&gpu.device);
    let frames = script_frames(opts, &start.state)?;
    let mut player = Player::new(&start.state, frames, opts.screenshot.is_some(), opts.reduce);
    if let Some(d) = &opts.screenshot {
        std::fs::create_dir_all(d).map_err(|e| ViewError::Write {
            path: d.clone(),
            message: e.to_string(),
        })?;
    }
    let mut stats = Stats::default();
    let mut last = start.state.clone();
    while let Some((state, reduce)) = player.next() {
        let state = state.clone();
        let t = Instant::now();
        let r = client.frame(&state, reduce)?;
        presenter.show(
            &gpu,
            &r.rgba8,
            r.width,
            r.height,
            (state.width, state.height),
        );
        let _ = gpu.device.poll(wgpu::PollType::wait_indefinitely());
        let shown = player.shown(reduce, t.elapsed().as_secs_f64(), &mut stats);
        if reduce == 1 {
            stats.lost = r.lost_segments;
        }
        if let (Some(n), Some(dir)) = (shown.shot, &opts.screenshot) {
            screenshot(
                dir,
                n,
                presenter.read_view(&gpu)?,
                opts.legend.then_some(&state),
            )?;
            stats.screenshots += 1;
        }
        last = state;
        std::thread::sleep(shown.wait);
    }
    let _ = client.tx.send(Msg::Quit);
    Ok(stats.summary(&start.info, &gpu.adapter_info, &last))
}

#[cfg(test)]
mod tests {
    use super::*;
    use shellmarch_render::scene::ModeKey;

    #[test]
    fn the_camera_key_writes_numbered_files_that_load_back() {
        let dir = tempfile::tempdir().unwrap();
        let st = ViewState {
            eye: [4.0, -3.0, 2.0],
            target: [1.0, 0.5, 0.0],
            up: [0.0, 0.0, 1.0],
            fovy_deg: 42.0,
            width: 32,
            height: 24,
            points: vec![[0.0, 1.0, 1.0, 1.0, 0.5]],
            range: [0.0, 1.0],
            unit_distance: 1.0,
            opacity_scale: 1.0,
            log_opacity: false,
            mode: ModeKey::Volume,
            step: None,
        };
        let a = save_camera(dir.path(), &st).unwrap();
        let b = save_camera(dir.path(), &st).unwrap();
        assert_eq!(a, dir.path().join("camera_0000.toml"));
        assert_eq!(b, dir.path().join("camera_0001.toml"));
        let c = load_camera(&b).unwrap();
        assert_eq!(
            (c.eye, c.target, c.fovy_deg),
            ([4.0, -3.0, 2.0], [1.0, 0.5, 0.0], 42.0)
        );
        let e = load_camera(&dir.path().join("none.toml")).unwrap_err();
        assert!(e.to_string().contains("none.toml"), "{e}");
    }

    #[test]
    fn the_save_key_writes_a_scene_and_a_colormap_of_the_view() {
        let dir = tempfile::tempdir().unwrap();
        let base = Scene::parse(
            "[mesh]\npath = \"/x/m.vtu\"\nfield = \"f\"\n",
            "t.toml".as_ref(),
        )
        .unwrap();
        // Log-scale opacity over [1, 100]: the files carry the resampled linear points.
        let state = ViewState {
            eye: [4.0, -3.0, 2.0],
            target: [1.0, 0.5, 0.0],
            up: [0.0, 0.0, 1.0],
            fovy_deg: 42.0,
            width: 8,
            height: 4,
            points: vec![[0.0, 1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 1.0, 1.0]],
            range: [1.0, 100.0],
            unit_distance: 1.0,
            opacity_scale: 1.0,
            log_opacity: true,
            mode: ModeKey::Volume,
            step: None,
        };
        let image = shellmarch_composite::Image {
            width: 2,
            height: 1,
            rgba: vec![[0.5, 0.0, 0.0, 0.5], [0.0; 4]],
            depth: vec![1.0, f32::INFINITY],
            fragments: vec![1, 0],
        };
        let r = Rendered {
            id: 1,
            reduce: 1,
            state: state.clone(),
            width: 2,
            height: 1,
            rgba8: vec![0; 8],
            image,
            timings: Default::default(),
            lost_segments: 0,
            fragments_max: 1,
            fragments_mean: 0.5,
        };
        let p = save_view(dir.path(), &base, &r).unwrap();
        assert_eq!(p, dir.path().join("view_0000.toml"));
        for ext in ["png", "exr", "json"] {
            assert!(p.with_extension(ext).exists(), "{ext} missing");
        }
        // The scene renders the view at the frame's size.
        let scene = Scene::load(&p).unwrap();
        let cam = scene.camera.clone().unwrap();
        assert_eq!((cam.eye, cam.width, cam.height), ([4.0, -3.0, 2.0], 2, 1));
        let pts = scene.transfer_function.points.clone().unwrap();
        // 257 samples on the log axis, the two points' positions among them.
        assert_eq!(pts.len(), 257);
        // The colormap has the same points over the same range.
        let text = std::fs::read_to_string(p.with_extension("json")).unwrap();
        let (cm, range) = colormap::import(&text, &p.with_extension("json")).unwrap();
        assert_eq!(range, [1.0, 100.0]);
        assert_eq!(cm.len(), pts.len());
        for (a, b) in cm.iter().zip(&pts) {
            for k in 0..5 {
                // s goes through x = 1 + 99 s and back: 1e-12 covers the rounding.
                assert!((a[k] - b[k]).abs() < 1e-12, "{a:?} vs {b:?}");
            }
        }
        let q = save_view(dir.path(), &base, &r).unwrap();
        assert_eq!(q, dir.path().join("view_0001.toml"));
    }
}
