//! [`Config`] (per session) and [`View`] (per frame): what a solver sets in code, with
//! defaults; environment overrides only through [`Config::from_env`].

use crate::Error;
use shellmarch_render::scene::{
    BackendKey, CameraSection, FragmentsKey, MeshSection, ModeKey, OverflowKey, RenderSection,
    Scene, TfSection, TraversalKey, Validation,
};
use std::path::{Path, PathBuf};

/// Which renderer runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Backend {
    /// A hardware GPU through Vulkan if there is one, else the CPU (logged).
    #[default]
    Auto,
    /// Vulkan (a software device such as lavapipe is accepted).
    Vulkan,
    Cpu,
}

/// How rays find the cluster shells (see `docs/scene.md`, `render.traversal`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Traversal {
    #[default]
    Auto,
    ComputeBvh,
    RayQuery,
    RtPipeline,
    Cpu,
}

/// Fragments kept per pixel before compositing.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Fragments {
    /// Every fragment (exact compositing).
    #[default]
    All,
    /// At most `max`; further fragments merged into the last (`merge = true`) or dropped.
    Max { max: usize, merge: bool },
}

/// What a frame shows.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Mode {
    /// Ray marching with a fixed step (`View::step`, default: the renderer's default step, `shellmarch_render::step`).
    #[default]
    Volume,
    /// Exact integration of the piecewise-linear transfer function per element.
    Exact,
    /// Length of the ray inside the mesh.
    PathLength,
    /// Elements crossed per ray.
    ElementCount,
}

/// Session settings.
#[derive(Clone, Debug)]
pub struct Config {
    pub backend: Backend,
    pub traversal: Traversal,
    /// The default of views that do not set their own.
    pub fragments: Fragments,
    /// Threads of the session's own rayon pool (`None`: rayon's default, one per core). A
    /// solver running OpenMP threads beside it sets this to what it leaves free.
    pub threads: Option<usize>,
    /// `mesh.validation = "strict"`: refuse inverted, mirrored or tangled elements (default:
    /// reorient mirrored ones, render tangled ones as they are).
    pub strict: bool,
    /// Reorient inverted elements before rendering (`mesh.repair`).
    pub repair: bool,
    /// Name used for the session in messages.
    pub name: String,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            backend: Backend::Auto,
            traversal: Traversal::Auto,
            fragments: Fragments::All,
            threads: None,
            strict: false,
            repair: false,
            name: "in-situ".into(),
        }
    }
}

impl Config {
    /// The defaults, overridden by `SHELLMARCH_BACKEND` (`auto`, `vulkan`, `cpu`),
    /// `SHELLMARCH_TRAVERSAL` (`auto`, `compute_bvh`, `ray_query`, `rt_pipeline`, `cpu`) and
    /// `SHELLMARCH_THREADS` (a count). The only place this crate reads the environment; an
    /// unusable value is an error naming the variable.
    pub fn from_env() -> Result<Config, Error> {
        let mut c = Config::default();
        let var = |k: &'static str| std::env::var(k).ok().filter(|v| !v.is_empty());
        let bad = |variable: &'static str, value: String, expected: &'static str| Error::Env {
            variable,
            value,
            expected,
        };
        if let Some(v) = var("SHELLMARCH_BACKEND") {
            c.backend = match v.as_str() {
                "auto" => Backend::Auto,
                "vulkan" => Backend::Vulkan,
                "cpu" => Backend::Cpu,
                _ => return Err(bad("SHELLMARCH_BACKEND", v, "auto, vulkan or cpu")),
            };
        }
        if let Some(v) = var("SHELLMARCH_TRAVERSAL") {
            c.traversal = match v.as_str() {
                "auto" => Traversal::Auto,
                "compute_bvh" => Traversal::ComputeBvh,
                "ray_query" => Traversal::RayQuery,
                "rt_pipeline" => Traversal::RtPipeline,
                "cpu" => Traversal::Cpu,
                _ => {
                    return Err(bad(
                        "SHELLMARCH_TRAVERSAL",
                        v,
                        "auto, compute_bvh, ray_query, rt_pipeline or cpu",
                    ))
                }
            };
        }
        if let Some(v) = var("SHELLMARCH_THREADS") {
            c.threads = Some(
                v.parse::<usize>()
                    .ok()
                    .filter(|&n| n > 0)
                    .ok_or_else(|| bad("SHELLMARCH_THREADS", v, "a thread count > 0"))?,
            );
        }
        Ok(c)
    }

    pub(crate) fn backend_key(&self) -> BackendKey {
        match self.backend {
            Backend::Auto => BackendKey::Auto,
            Backend::Vulkan => BackendKey::Vulkan,
            Backend::Cpu => BackendKey::Cpu,
        }
    }

    pub(crate) fn traversal_key(&self) -> TraversalKey {
        match self.traversal {
            Traversal::Auto => TraversalKey::Auto,
            Traversal::ComputeBvh => TraversalKey::ComputeBvh,
            Traversal::RayQuery => TraversalKey::RayQuery,
            Traversal::RtPipeline => TraversalKey::RtPipeline,
            Traversal::Cpu => TraversalKey::Cpu,
        }
    }

    pub(crate) fn validation(&self) -> Validation {
        if self.strict {
            Validation::Strict
        } else {
            Validation::Render
        }
    }
}

/// One frame's camera, transfer function, mode, step and fragments. Build it with
/// [`View::builder`] or read it from a scene file's text with [`View::from_toml`].
#[derive(Clone, Debug, PartialEq)]
pub struct View {
    pub(crate) camera: Option<CameraSection>,
    pub(crate) tf: TfSection,
    pub(crate) render: RenderSection,
    /// `None`: the config's.
    pub(crate) fragments: Option<Fragments>,
    pub(crate) size: (u32, u32),
}

impl Default for View {
    fn default() -> Self {
        View {
            camera: None,
            tf: TfSection::default(),
            render: RenderSection::default(),
            fragments: None,
            size: (512, 512),
        }
    }
}

/// Builds a [`View`]; [`ViewBuilder::build`] checks it as a scene file is checked.
#[derive(Clone, Debug, Default)]
pub struct ViewBuilder {
    view: View,
}

impl View {
    pub fn builder() -> ViewBuilder {
        ViewBuilder::default()
    }

    /// A view from the text of a scene file (`docs/scene.md`): its `[camera]`,
    /// `[transfer_function]` and `[render]` sections. A `[mesh]` section may be there and is
    /// ignored (the session has the mesh); `render.backend` and `render.traversal` are the
    /// session's. `name` is used in messages.
    pub fn from_toml(text: &str, name: &str) -> Result<View, Error> {
        let path = Path::new(name);
        let mut v: toml::Table = text.parse().map_err(|e: toml::de::Error| {
            Error::Scene(shellmarch_render::scene::SceneError::Parse {
                path: path.into(),
                message: e.to_string().trim_end().into(),
            })
        })?;
        let mut mesh = toml::Table::new();
        mesh.insert("path".into(), "in-situ".into());
        mesh.insert("field".into(), "field".into());
        v.insert("mesh".into(), toml::Value::Table(mesh));
        let scene = Scene::parse(&v.to_string(), path)?;
        let fragments = match scene.render.fragments {
            FragmentsKey::All(_) => Fragments::All,
            FragmentsKey::Fixed { max, overflow } => Fragments::Max {
                max,
                merge: overflow == OverflowKey::Merge,
            },
        };
        Ok(View {
            size: scene
                .camera
                .as_ref()
                .map_or((512, 512), |c| (c.width, c.height)),
            camera: scene.camera,
            tf: scene.transfer_function,
            render: scene.render,
            fragments: Some(fragments),
        })
    }

    /// The scene this view renders with: `field` and the session's backend settings.
    pub(crate) fn scene(&self, field: &str, cfg: &Config) -> Scene {
        let mut render = self.render.clone();
        render.backend = cfg.backend_key();
        render.traversal = cfg.traversal_key();
        render.fragments = match self.fragments.unwrap_or(cfg.fragments) {
            Fragments::All => FragmentsKey::All("all".into()),
            Fragments::Max { max, merge } => FragmentsKey::Fixed {
                max,
                overflow: if merge {
                    OverflowKey::Merge
                } else {
                    OverflowKey::Drop
                },
            },
        };
        Scene {
            mesh: MeshSection {
                path: PathBuf::from(&cfg.name),
                field: field.into(),
                component: Default::default(),
                time_step: Default::default(),
                clusters_by: None,
                validation: cfg.validation(),
                repair: cfg.repair,
                reorder: Default::default(),
                memory_check: false,
            },
            camera: self.camera.clone(),
            transfer_function: self.tf.clone(),
            render,
        }
    }

    /// Image size (the camera's, or the size a framing camera gets).
    pub fn size(&self) -> (u32, u32) {
        self.size
    }
}

impl ViewBuilder {
    /// A pinhole camera at `eye` looking at `target`, z up, 35° vertical field of view. Without
    /// one, the view frames the mesh's bounds.
    pub fn camera(mut self, eye: [f64; 3], target: [f64; 3]) -> Self {
        let (w, h) = self.view.size;
        self.view.camera = Some(CameraSection {
            eye,
            target,
            up: [0.0, 0.0, 1.0],
            fovy_deg: 35.0,
            width: w,
            height: h,
        });
        self
    }

    /// The camera's up direction.
    pub fn up(mut self, up: [f64; 3]) -> Self {
        if let Some(c) = &mut self.view.camera {
            c.up = up;
        }
        self
    }

    /// Vertical field of view, degrees.
    pub fn fovy_deg(mut self, fovy: f64) -> Self {
        if let Some(c) = &mut self.view.camera {
            c.fovy_deg = fovy;
        }
        self
    }

    /// Image size in pixels (default 512 × 512).
    pub fn size(mut self, width: u32, height: u32) -> Self {
        self.view.size = (width, height);
        if let Some(c) = &mut self.view.camera {
            c.width = width;
            c.height = height;
        }
        self
    }

    /// Transfer-function control points `[s, r, g, b, a]`, `s` over [0, 1] of the range.
    pub fn points(mut self, points: Vec<[f64; 5]>) -> Self {
        self.view.tf.points = Some(points);
        self.view.tf.preset = None;
        self
    }

    /// A named colormap (`docs/scene.md`), e.g. `"Cool to Warm"`.
    pub fn preset(mut self, name: &str) -> Self {
        self.view.tf.preset = Some(name.into());
        self.view.tf.points = None;
        self
    }

    /// The scalar range mapped to [0, 1] (default: the field's range over all ranks).
    pub fn range(mut self, lo: f64, hi: f64) -> Self {
        self.view.tf.range = Some([lo, hi]);
        self
    }

    /// The distance over which an opacity of `a` absorbs a fraction `a` (default 1).
    pub fn unit_distance(mut self, d: f64) -> Self {
        self.view.tf.unit_distance = d;
        self
    }

    pub fn mode(mut self, mode: Mode) -> Self {
        self.view.render.mode = match mode {
            Mode::Volume => ModeKey::Volume,
            Mode::Exact => ModeKey::Exact,
            Mode::PathLength => ModeKey::PathLength,
            Mode::ElementCount => ModeKey::ElementCount,
        };
        self
    }

    /// Sampling distance of the volume mode, world units.
    pub fn step(mut self, step: f64) -> Self {
        self.view.render.step = Some(step);
        self
    }

    pub fn fragments(mut self, f: Fragments) -> Self {
        self.view.fragments = Some(f);
        self
    }

    /// Background the PNG helper composites over (straight RGBA, linear).
    pub fn background(mut self, rgba: [f64; 4]) -> Self {
        self.view.render.background = rgba;
        self
    }

    /// Checks the view: a non-empty image, a camera whose eye is not its target, a known
    /// preset, control points in [0, 1], an increasing range, positive distances.
    pub fn build(self) -> Result<View, Error> {
        let v = self.view;
        let bad = |key: &'static str, problem: String| Err(Error::View { key, problem });
        if v.size.0 == 0 || v.size.1 == 0 {
            return bad("size", format!("{}x{} pixels", v.size.0, v.size.1));
        }
        if let Some(c) = &v.camera {
            let all = c.eye.iter().chain(&c.target).chain(&c.up);
            if !all.into_iter().all(|x| x.is_finite()) || c.eye == c.target {
                return bad("camera", "eye and target must be finite and differ".into());
            }
            if !(c.fovy_deg > 0.0 && c.fovy_deg < 180.0) {
                return bad("fovy_deg", format!("{} is not in (0, 180)", c.fovy_deg));
            }
        }
        if let Some(name) = &v.tf.preset {
            if shellmarch_render::presets::preset(name).is_none() {
                return bad("preset", format!("no preset named {name:?}"));
            }
        }
        if let Some(p) = &v.tf.points {
            if p.is_empty() || p.iter().any(|q| !q.iter().all(|x| (0.0..=1.0).contains(x))) {
                return bad(
                    "points",
                    "need at least one point, every value in [0, 1]".into(),
                );
            }
        }
        if let Some([lo, hi]) = v.tf.range {
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return bad("range", format!("[{lo}, {hi}] is not an increasing range"));
            }
        }
        if !(v.tf.unit_distance > 0.0 && v.tf.unit_distance.is_finite()) {
            return bad(
                "unit_distance",
                format!("{} is not > 0", v.tf.unit_distance),
            );
        }
        if let Some(s) = v.render.step {
            if !(s > 0.0 && s.is_finite()) {
                return bad("step", format!("{s} is not > 0"));
            }
        }
        if let Some(Fragments::Max { max: 0, .. }) = v.fragments {
            return bad("fragments", "max must be > 0".into());
        }
        Ok(v)
    }
}
