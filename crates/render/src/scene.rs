//! Scene files (TOML). Every key is documented in `docs/scene.md`; unknown keys are errors.

use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SceneError {
    /// The file could not be read.
    #[error("{path}: cannot read scene file")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// TOML syntax, a missing or unknown key, or a value of the wrong type.
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
    /// A value with the right type but an unusable value.
    #[error("{path}: key `{key}`: {message}")]
    Invalid {
        path: PathBuf,
        key: String,
        message: String,
    },
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Scene {
    pub mesh: MeshSection,
    #[serde(default)]
    pub camera: Option<CameraSection>,
    #[serde(default)]
    pub transfer_function: TfSection,
    #[serde(default)]
    pub render: RenderSection,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MeshSection {
    /// Mesh file (relative paths are relative to the scene file).
    pub path: PathBuf,
    /// Point or cell array to render.
    pub field: String,
    /// For vectors: "magnitude" or a component index 0, 1, 2.
    #[serde(default)]
    pub component: ComponentKey,
    /// For .pvd and Fun3D dumps: "last" or an index.
    #[serde(default)]
    pub time_step: TimeStepKey,
    /// Cell array that splits a single file into clusters (e.g. "part").
    #[serde(default)]
    pub clusters_by: Option<String>,
    /// What to do with elements that are not positively oriented (see [`Validation`]).
    #[serde(default)]
    pub validation: Validation,
    /// Reorient every inverted element (negative signed volume by VTK's measure) before
    /// rendering: the explicit full reorientation, under either validation policy.
    #[serde(default)]
    pub repair: bool,
    /// Renumber each cluster's vertices and elements along a Morton curve before rendering
    /// ("morton", the default) or keep the file's numbering ("none"). Images are bitwise the
    /// same either way; only memory locality (speed) changes.
    #[serde(default)]
    pub reorder: crate::prepare::Reorder,
    /// Refuse to load when the memory estimate exceeds the memory available (default true);
    /// `false` loads regardless.
    #[serde(default = "default_true")]
    pub memory_check: bool,
}

fn default_true() -> bool {
    true
}

/// `mesh.validation`: how elements that are not positively oriented are handled
/// (classes in `shellmarch_mesh::Orientation`, counted per cluster before rendering).
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Validation {
    /// Elements mirrored as a whole are reoriented; tangled and warped ones are rendered as
    /// they are; counts and examples go to the log and the report.
    #[default]
    Render,
    /// A mesh with inverted, mirrored or tangled elements is refused, naming examples.
    Strict,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, Default)]
#[serde(untagged)]
pub enum ComponentKey {
    #[default]
    #[serde(skip)]
    Default,
    Index(usize),
    Name(String),
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, Default)]
#[serde(untagged)]
pub enum TimeStepKey {
    #[default]
    #[serde(skip)]
    Default,
    Index(usize),
    Name(String),
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CameraSection {
    pub eye: [f64; 3],
    pub target: [f64; 3],
    #[serde(default = "default_up")]
    pub up: [f64; 3],
    #[serde(default = "default_fovy")]
    pub fovy_deg: f64,
    #[serde(default = "default_size")]
    pub width: u32,
    #[serde(default = "default_size")]
    pub height: u32,
}

fn default_up() -> [f64; 3] {
    [0.0, 0.0, 1.0]
}
fn default_fovy() -> f64 {
    35.0
}
fn default_size() -> u32 {
    512
}

impl CameraSection {
    /// The checks a scene's camera passes (the viewer's states pass them too): eye and target
    /// finite and apart, `up` not parallel to the view direction, field of view in (0, 179),
    /// image size 1..=16384 per side. Err: the key and the problem.
    pub fn check(&self) -> Result<(), (&'static str, String)> {
        let c = self;
        if c.eye
            .iter()
            .chain(&c.target)
            .chain(&c.up)
            .any(|x| !x.is_finite())
        {
            return Err(("camera.eye", "eye, target and up must be finite".into()));
        }
        let d = [
            c.target[0] - c.eye[0],
            c.target[1] - c.eye[1],
            c.target[2] - c.eye[2],
        ];
        let dl = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        if !(dl > 0.0) || !dl.is_finite() {
            return Err((
                "camera.target",
                "must differ from camera.eye (eye and target coincide: degenerate camera)".into(),
            ));
        }
        let cr = [
            d[1] * c.up[2] - d[2] * c.up[1],
            d[2] * c.up[0] - d[0] * c.up[2],
            d[0] * c.up[1] - d[1] * c.up[0],
        ];
        let cl = (cr[0] * cr[0] + cr[1] * cr[1] + cr[2] * cr[2]).sqrt();
        if !(cl > 1e-12 * dl) {
            return Err((
                "camera.up",
                "must not be parallel to the view direction (degenerate camera)".into(),
            ));
        }
        if !(c.fovy_deg > 0.0 && c.fovy_deg < 179.0) {
            return Err((
                "camera.fovy_deg",
                format!("must be in (0, 179), got {}", c.fovy_deg),
            ));
        }
        if c.width == 0 || c.height == 0 || c.width > 16384 || c.height > 16384 {
            return Err((
                "camera.width",
                format!(
                    "image size {}x{} must be 1..16384 on each side",
                    c.width, c.height
                ),
            ));
        }
        Ok(())
    }
}

/// The check a transfer function's `range` passes: finite, lo < hi.
pub fn check_range(r: [f64; 2]) -> Result<(), String> {
    if !(r[0].is_finite() && r[1].is_finite() && r[1] > r[0]) {
        return Err(format!("must be [lo, hi] with lo < hi, got {r:?}"));
    }
    Ok(())
}

/// The checks transfer-function control points `[s, r, g, b, a]` pass: at least one, finite,
/// a in [0, 1], s not decreasing.
pub fn check_points(p: &[[f64; 5]]) -> Result<(), String> {
    if p.is_empty() {
        return Err("needs at least one point".into());
    }
    for (k, q) in p.iter().enumerate() {
        if q.iter().any(|x| !x.is_finite()) || q[4] < 0.0 || q[4] > 1.0 {
            return Err(format!(
                "point {k} {q:?}: values must be finite and a in [0, 1]"
            ));
        }
        if k > 0 && q[0] < p[k - 1][0] {
            return Err(format!("point {k}: s must not decrease"));
        }
    }
    Ok(())
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TfSection {
    /// Scalar values mapped to [0, 1]; default: the field's range over the mesh.
    #[serde(default)]
    pub range: Option<[f64; 2]>,
    /// `[s, r, g, b, a]` control points over s in [0, 1].
    #[serde(default)]
    pub points: Option<Vec<[f64; 5]>>,
    /// A named colormap instead of points.
    #[serde(default)]
    pub preset: Option<String>,
    #[serde(default = "one")]
    pub unit_distance: f64,
}

fn one() -> f64 {
    1.0
}

impl Default for TfSection {
    fn default() -> Self {
        TfSection {
            range: None,
            points: None,
            preset: None,
            unit_distance: 1.0,
        }
    }
}

#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum ModeKey {
    #[default]
    Volume,
    Exact,
    PathLength,
    ElementCount,
}

#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum CompositorKey {
    #[default]
    Deep,
    Icet,
}

#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum BackendKey {
    #[default]
    Auto,
    Vulkan,
    Cpu,
}

#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum TraversalKey {
    #[default]
    Auto,
    RayQuery,
    RtPipeline,
    ComputeBvh,
    Cpu,
}

#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum OverflowKey {
    Merge,
    Drop,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(untagged)]
pub enum FragmentsKey {
    /// Only "all" is accepted.
    All(String),
    Fixed {
        max: usize,
        overflow: OverflowKey,
    },
}

impl Default for FragmentsKey {
    fn default() -> Self {
        FragmentsKey::All("all".into())
    }
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RenderSection {
    #[serde(default)]
    pub mode: ModeKey,
    /// World-space sampling distance; default: [`crate::step::default_dt`].
    #[serde(default)]
    pub step: Option<f64>,
    #[serde(default = "default_et")]
    pub early_termination: f64,
    #[serde(default)]
    pub background: [f64; 4],
    #[serde(default)]
    pub compositor: CompositorKey,
    #[serde(default)]
    pub fragments: FragmentsKey,
    #[serde(default)]
    pub backend: BackendKey,
    #[serde(default)]
    pub traversal: TraversalKey,
    /// Elements visited per segment before the march gives up (counted as lost rays); `None`:
    /// from the largest cluster's size (`crate::default_step_limit`).
    #[serde(default)]
    pub max_steps: Option<u32>,
}

fn default_et() -> f64 {
    0.99
}

impl Default for RenderSection {
    fn default() -> Self {
        RenderSection {
            mode: ModeKey::Volume,
            step: None,
            early_termination: default_et(),
            background: [0.0; 4],
            compositor: CompositorKey::Deep,
            fragments: FragmentsKey::default(),
            backend: BackendKey::Auto,
            traversal: TraversalKey::Auto,
            max_steps: None,
        }
    }
}

impl Scene {
    /// Reads and validates a scene file; relative mesh paths become relative to the file.
    pub fn load(path: &Path) -> Result<Scene, SceneError> {
        let text = std::fs::read_to_string(path).map_err(|source| SceneError::Io {
            path: path.into(),
            source,
        })?;
        let mut s = Scene::parse(&text, path)?;
        if s.mesh.path.is_relative() {
            if let Some(dir) = path.parent() {
                s.mesh.path = dir.join(&s.mesh.path);
            }
        }
        Ok(s)
    }

    /// Parses and validates scene text; `path` is only used in messages.
    pub fn parse(text: &str, path: &Path) -> Result<Scene, SceneError> {
        let s: Scene = toml::from_str(text).map_err(|e| SceneError::Parse {
            path: path.into(),
            message: e.to_string().trim_end().to_string(),
        })?;
        s.validate(path)?;
        Ok(s)
    }

    fn validate(&self, path: &Path) -> Result<(), SceneError> {
        let bad = |key: &str, message: String| {
            Err(SceneError::Invalid {
                path: path.into(),
                key: key.into(),
                message,
            })
        };
        if self.mesh.field.is_empty() {
            return bad("mesh.field", "must name a point or cell array".into());
        }
        match &self.mesh.component {
            ComponentKey::Name(n) if n != "magnitude" => {
                return bad(
                    "mesh.component",
                    format!("expected \"magnitude\" or 0, 1, 2; got \"{n}\""),
                )
            }
            _ => {}
        }
        if let TimeStepKey::Name(n) = &self.mesh.time_step {
            if n != "last" {
                return bad(
                    "mesh.time_step",
                    format!("expected \"last\" or an index; got \"{n}\""),
                );
            }
        }
        if let Some(c) = &self.camera {
            if let Err((key, message)) = c.check() {
                return bad(key, message);
            }
        }
        let tf = &self.transfer_function;
        if let Some(r) = tf.range {
            if let Err(message) = check_range(r) {
                return bad("transfer_function.range", message);
            }
        }
        if tf.points.is_some() && tf.preset.is_some() {
            return bad(
                "transfer_function.preset",
                "give either `points` or `preset`, not both".into(),
            );
        }
        if let Some(p) = &tf.points {
            if let Err(message) = check_points(p) {
                return bad("transfer_function.points", message);
            }
        }
        if let Some(name) = &tf.preset {
            if crate::presets::preset(name).is_none() {
                return bad(
                    "transfer_function.preset",
                    format!(
                        "unknown preset \"{name}\"; known: {}",
                        crate::presets::NAMES.join(", ")
                    ),
                );
            }
        }
        if !(tf.unit_distance > 0.0 && tf.unit_distance.is_finite()) {
            return bad(
                "transfer_function.unit_distance",
                format!("must be > 0, got {}", tf.unit_distance),
            );
        }
        let r = &self.render;
        if let Some(s) = r.step {
            if !(s > 0.0 && s.is_finite()) {
                return bad("render.step", format!("must be > 0, got {s}"));
            }
        }
        if !(r.early_termination > 0.0 && r.early_termination <= 1.0) {
            return bad(
                "render.early_termination",
                format!("must be in (0, 1], got {}", r.early_termination),
            );
        }
        match &r.fragments {
            FragmentsKey::All(s) if s != "all" => {
                return bad("render.fragments", format!("expected \"all\" or {{ max = N, overflow = \"merge\" | \"drop\" }}, got \"{s}\""))
            }
            FragmentsKey::Fixed { max, .. } if *max == 0 || *max > 1024 => {
                return bad("render.fragments.max", format!("must be 1..1024, got {max}"))
            }
            _ => {}
        }
        if r.max_steps == Some(0) {
            return bad("render.max_steps", "must be > 0".into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Result<Scene, SceneError> {
        Scene::parse(s, Path::new("test.toml"))
    }

    #[test]
    fn minimal_scene_gets_the_documented_defaults() {
        let s = parse("[mesh]\npath = \"a.vtu\"\nfield = \"p\"\n").unwrap();
        assert_eq!(s.render.mode, ModeKey::Volume);
        assert_eq!(s.render.early_termination, 0.99);
        assert_eq!(s.render.fragments, FragmentsKey::All("all".into()));
        assert_eq!(s.transfer_function.unit_distance, 1.0);
        assert!(s.camera.is_none());
    }

    #[test]
    fn full_example_from_the_docs_parses() {
        let text = include_str!("../../../docs/scene-example.toml");
        let s = parse(text).unwrap();
        assert_eq!(
            s.render.fragments,
            FragmentsKey::Fixed {
                max: 8,
                overflow: OverflowKey::Merge
            }
        );
        assert_eq!(s.camera.unwrap().width, 512);
    }

    #[test]
    fn mesh_reorder_key() {
        use crate::prepare::Reorder;
        let base = "[mesh]\npath = \"a\"\nfield = \"p\"\n";
        assert_eq!(parse(base).unwrap().mesh.reorder, Reorder::Morton);
        let m = parse(&format!("{base}reorder = \"none\"\n")).unwrap();
        assert_eq!(m.mesh.reorder, Reorder::None);
        assert!(parse(&format!("{base}reorder = \"shuffle\"\n")).is_err());
        assert!(parse(&format!("{base}reorder = \"hilbert\"\n")).is_err());
    }

    #[test]
    fn errors_name_the_key() {
        let cases = [
            ("[mesh]\nfield = \"p\"\n", "path"),
            ("[mesh]\npath = \"a\"\n", "field"),
            (
                "[mesh]\npath = \"a\"\nfield = \"p\"\ncolour = 1\n",
                "colour",
            ),
            (
                "[mesh]\npath = \"a\"\nfield = \"p\"\n[render]\nstep = \"big\"\n",
                "step",
            ),
            (
                "[mesh]\npath = \"a\"\nfield = \"p\"\n[camera]\neye = [0,0,0]\ntarget = [0,0,0]\n",
                "camera.target",
            ),
            (
                "[mesh]\npath = \"a\"\nfield = \"p\"\n[camera]\neye = [0,0,0]\ntarget = [0,0,1]\n",
                "camera.up",
            ),
            (
                "[mesh]\npath = \"a\"\nfield = \"p\"\n[render]\nfragments = \"some\"\n",
                "render.fragments",
            ),
            (
                "[mesh]\npath = \"a\"\nfield = \"p\"\n[transfer_function]\nunit_distance = -1\n",
                "unit_distance",
            ),
            (
                "[mesh]\npath = \"a\"\nfield = \"p\"\n[transfer_function]\npreset = \"nope\"\n",
                "preset",
            ),
        ];
        for (text, key) in cases {
            let e = parse(text).expect_err(text).to_string();
            assert!(
                e.contains(key),
                "error for {text:?} should name `{key}`: {e}"
            );
            assert!(e.contains("test.toml"), "error should name the file: {e}");
        }
    }
}
