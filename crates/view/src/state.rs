//! What the viewer shows: camera, transfer function and render settings, the scene they make
//! (the frame's input, and the TOML the save key writes), and the mouse's camera moves.

use serde::{Deserialize, Serialize};
use shellmarch_render::scene::{check_points, check_range, CameraSection, ModeKey, Scene};

/// The state every frame is rendered from (broadcast to every rank under MPI).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ViewState {
    pub eye: [f64; 3],
    pub target: [f64; 3],
    pub up: [f64; 3],
    pub fovy_deg: f64,
    /// Full-quality frame size in pixels.
    pub width: u32,
    pub height: u32,
    /// `[s, r, g, b, a]` control points over s in [0, 1].
    pub points: Vec<[f64; 5]>,
    /// Scalar values mapped to s = 0 and s = 1.
    pub range: [f64; 2],
    /// The scene's transfer-function unit distance (before the opacity scale).
    pub unit_distance: f64,
    /// Multiplies every point's extinction: the frame's unit distance is
    /// `unit_distance / opacity_scale` (the march's extinction is −ln(1 − a) / unit distance).
    pub opacity_scale: f64,
    /// The points' opacities lie on a logarithmic scalar axis (a point at s holds the opacity
    /// of the scalar `lo·(hi/lo)^s`); colours stay on the linear one. The scene carries the
    /// result as linear points ([`log_opacity_points`]), so `shellmarch render` reproduces it.
    #[serde(default)]
    pub log_opacity: bool,
    pub mode: ModeKey,
    /// Volume step; `None`: the library's default (`shellmarch_render::step`).
    pub step: Option<f64>,
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
fn scale(a: [f64; 3], s: f64) -> [f64; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}
fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
fn norm(a: [f64; 3]) -> [f64; 3] {
    let l = dot(a, a).sqrt();
    if l > 0.0 {
        scale(a, 1.0 / l)
    } else {
        a
    }
}
/// `v` rotated by `rad` about the unit axis `k` (Rodrigues).
fn rotate(v: [f64; 3], k: [f64; 3], rad: f64) -> [f64; 3] {
    let (s, c) = rad.sin_cos();
    let kxv = cross(k, v);
    let kdv = dot(k, v);
    [
        v[0] * c + kxv[0] * s + k[0] * kdv * (1.0 - c),
        v[1] * c + kxv[1] * s + k[1] * kdv * (1.0 - c),
        v[2] * c + kxv[2] * s + k[2] * kdv * (1.0 - c),
    ]
}

/// Linear interpolation of `a` to `b` at `t`.
pub(crate) fn lerp3(a: [f64; 3], b: [f64; 3], t: f64) -> [f64; 3] {
    add(a, scale(sub(b, a), t))
}

impl ViewState {
    /// The state a scene describes, with `camera` (the scene's, or one the caller chose when
    /// the scene has none) and the field range `field_range` for a scene without a range.
    pub fn from_scene(scene: &Scene, camera: &CameraSection, field_range: (f64, f64)) -> Self {
        let tf = shellmarch_render::transfer_function(scene, field_range);
        ViewState {
            eye: camera.eye,
            target: camera.target,
            up: camera.up,
            fovy_deg: camera.fovy_deg,
            width: camera.width,
            height: camera.height,
            points: tf.points,
            range: tf.range,
            unit_distance: tf.unit_distance,
            opacity_scale: 1.0,
            log_opacity: false,
            mode: scene.render.mode,
            step: scene.render.step,
        }
    }

    /// `base` with this state's camera, transfer function and mode, rendering at
    /// `1/reduce` of the full size (at least one pixel) with the same field of view.
    pub fn scene(&self, base: &Scene, reduce: u32) -> Scene {
        let mut s = base.clone();
        let r = reduce.max(1);
        s.camera = Some(CameraSection {
            eye: self.eye,
            target: self.target,
            up: self.up,
            fovy_deg: self.fovy_deg,
            width: self.width.div_ceil(r).max(1),
            height: self.height.div_ceil(r).max(1),
        });
        s.transfer_function.points = Some(self.render_points());
        s.transfer_function.preset = None;
        s.transfer_function.range = Some(self.range);
        s.transfer_function.unit_distance = self.unit_distance / self.opacity_scale;
        s.render.mode = self.mode;
        s.render.step = self.step;
        s
    }

    /// The control points the renderer gets: the points, or with [`ViewState::log_opacity`]
    /// their linear resampling.
    pub fn render_points(&self) -> Vec<[f64; 5]> {
        if self.log_opacity {
            log_opacity_points(&self.points, self.range)
        } else {
            self.points.clone()
        }
    }

    /// This state with the camera of `c` (eye, target, up and field of view; the frame size
    /// stays).
    pub fn with_camera(&self, c: &CameraSection) -> ViewState {
        ViewState {
            eye: c.eye,
            target: c.target,
            up: c.up,
            fovy_deg: c.fovy_deg,
            ..self.clone()
        }
    }

    /// The camera as the scene's `[camera]` section (at the full frame size).
    pub fn camera(&self) -> CameraSection {
        CameraSection {
            eye: self.eye,
            target: self.target,
            up: self.up,
            fovy_deg: self.fovy_deg,
            width: self.width,
            height: self.height,
        }
    }

    /// Rotates the eye about the target: `dx` radians about the up axis, `dy` about the
    /// camera's right axis (kept short of the poles).
    pub fn orbit(&mut self, dx: f64, dy: f64) {
        let up = norm(self.up);
        let v = sub(self.eye, self.target);
        let v = rotate(v, up, -dx);
        let right = norm(cross(v, up));
        let v2 = rotate(v, right, dy);
        // Refuse a pitch that would pass over the pole (the view would flip).
        let keep = dot(norm(v2), up).abs() < 0.995;
        self.eye = add(self.target, if keep { v2 } else { v });
    }

    /// The eye rotated by `deg` degrees about the up axis through the target.
    pub fn orbited_eye(&self, deg: f64) -> [f64; 3] {
        shellmarch_render::camera::Camera::from_section(&self.camera())
            .orbit(deg)
            .eye
    }

    /// Moves eye and target across the view by `dx`, `dy` pixels of the full frame.
    pub fn pan(&mut self, dx: f64, dy: f64) {
        let v = sub(self.target, self.eye);
        let dist = dot(v, v).sqrt();
        let f = norm(v);
        let r = norm(cross(f, self.up));
        let u = cross(r, f);
        let per_px = 2.0 * dist * (self.fovy_deg.to_radians() * 0.5).tan() / self.height as f64;
        let m = add(scale(r, -dx * per_px), scale(u, dy * per_px));
        self.eye = add(self.eye, m);
        self.target = add(self.target, m);
    }

    /// Moves the eye towards the target: the distance is multiplied by `factor`.
    pub fn zoom(&mut self, factor: f64) {
        let f = factor.clamp(1e-3, 1e3);
        self.eye = add(self.target, scale(sub(self.eye, self.target), f));
    }

    /// Keeps the view direction and frames the box `b` (its bounding sphere fits the narrower
    /// field of view with a 5 % margin).
    pub fn fit(&mut self, b: &[f64; 6]) {
        let c = [
            0.5 * (b[0] + b[3]),
            0.5 * (b[1] + b[4]),
            0.5 * (b[2] + b[5]),
        ];
        let d = sub([b[3], b[4], b[5]], [b[0], b[1], b[2]]);
        let r = 0.5 * dot(d, d).sqrt();
        let half_v = (self.fovy_deg.to_radians() * 0.5).tan();
        let aspect = self.width as f64 / self.height.max(1) as f64;
        let half = half_v.min(half_v * aspect);
        let dist = r.max(1e-300) / half.atan().sin() * 1.05;
        let dir = norm(sub(self.eye, self.target));
        self.target = c;
        self.eye = add(c, scale(dir, dist));
    }

    /// Checks what a script or the panel may set: finite numbers, a positive size and scale.
    pub fn check(&self) -> Result<(), String> {
        // The scene's own checks: a state that passes saves as a scene `render` accepts.
        self.camera()
            .check()
            .map_err(|(key, message)| format!("{key}: {message}"))?;
        if !(self.opacity_scale > 0.0 && self.opacity_scale.is_finite()) {
            return Err(format!(
                "opacity_scale {} must be positive",
                self.opacity_scale
            ));
        }
        check_range(self.range).map_err(|m| format!("transfer_function.range: {m}"))?;
        if self.log_opacity && !(self.range[0] > 0.0 && self.range[1] > self.range[0]) {
            return Err(format!(
                "log-scale opacity needs a positive, increasing range, not {:?}",
                self.range
            ));
        }
        check_points(&self.points).map_err(|m| format!("transfer_function.points: {m}"))?;
        if let Some(s) = self.step {
            if !(s > 0.0 && s.is_finite()) {
                return Err(format!("step {s} must be positive"));
            }
        }
        Ok(())
    }
}

/// The transfer function's value at normalised `s`: linear between points, clamped to the
/// first and last point outside them (as the renderer evaluates it).
pub fn colour_at(points: &[[f64; 5]], s: f64) -> [f64; 5] {
    let first = points[0];
    let last = points[points.len() - 1];
    if s <= first[0] {
        return [s, first[1], first[2], first[3], first[4]];
    }
    if s >= last[0] {
        return [s, last[1], last[2], last[3], last[4]];
    }
    for w in points.windows(2) {
        if s <= w[1][0] {
            let t = if w[1][0] > w[0][0] {
                (s - w[0][0]) / (w[1][0] - w[0][0])
            } else {
                0.0
            };
            let mut out = [s; 5];
            for k in 1..5 {
                out[k] = w[0][k] + (w[1][k] - w[0][k]) * t;
            }
            return out;
        }
    }
    [s, last[1], last[2], last[3], last[4]]
}

/// Positions on the logarithmic axis sampled evenly by [`log_opacity_points`].
pub const LOG_SAMPLES: usize = 256;

/// Linear control points for a transfer function whose opacity follows `points` on a
/// logarithmic scalar axis over `range` (`0 < lo < hi`): at the scalar x, the colour is the
/// points' at the linear s = (x − lo)/(hi − lo) and the opacity the points' at the logarithmic
/// t = ln(x/lo)/ln(hi/lo). Sampled at the points' own positions, at their positions mapped from
/// t to s, and at [`LOG_SAMPLES`] + 1 positions evenly spaced in t (the colour is exact, the
/// opacity linear between samples).
pub fn log_opacity_points(points: &[[f64; 5]], range: [f64; 2]) -> Vec<[f64; 5]> {
    let [lo, hi] = range;
    if points.is_empty() || !(lo > 0.0 && hi > lo) {
        return points.to_vec();
    }
    let ratio = (hi / lo).ln();
    // The ends map exactly (exp(ln(hi/lo)) need not give hi/lo back).
    let s_of_t = |t: f64| {
        if t <= 0.0 {
            0.0
        } else if t >= 1.0 {
            1.0
        } else {
            ((lo * (t * ratio).exp() - lo) / (hi - lo)).clamp(0.0, 1.0)
        }
    };
    let t_of_s = |s: f64| ((lo + s * (hi - lo)) / lo).ln() / ratio;
    let mut xs: Vec<f64> = points
        .iter()
        .map(|p| p[0].clamp(0.0, 1.0))
        .chain(points.iter().map(|p| s_of_t(p[0])))
        .chain((0..=LOG_SAMPLES).map(|i| s_of_t(i as f64 / LOG_SAMPLES as f64)))
        .collect();
    xs.sort_by(f64::total_cmp);
    xs.dedup();
    xs.iter()
        .map(|&s| {
            let c = colour_at(points, s);
            [s, c[1], c[2], c[3], colour_at(points, t_of_s(s))[4]]
        })
        .collect()
}

/// The camera file the camera-save key writes: the scene's `[camera]` section.
pub fn camera_toml(state: &ViewState) -> String {
    #[derive(Serialize)]
    struct File {
        camera: CameraSection,
    }
    let body = toml::to_string(&File {
        camera: state.camera(),
    })
    .expect("numbers serialise");
    format!(
        "# Written by `shellmarch view`: a scene's [camera] section (--camera reads it).\n{body}"
    )
}

/// The `[camera]` section of a TOML file (a camera file or a whole scene: other tables are
/// ignored), checked as a scene's camera is (`CameraSection::check`).
pub fn parse_camera(text: &str, path: &std::path::Path) -> Result<CameraSection, String> {
    #[derive(Deserialize)]
    struct File {
        camera: Option<CameraSection>,
    }
    let named = |m: String| format!("{}: {m}", path.display());
    let f: File = toml::from_str(text).map_err(|e| named(e.to_string().trim_end().into()))?;
    let c = f.camera.ok_or_else(|| named("no [camera] table".into()))?;
    // The size is the view's, not the file's: only the camera proper is checked.
    CameraSection {
        width: 1,
        height: 1,
        ..c.clone()
    }
    .check()
    .map_err(|(key, message)| named(format!("{key}: {message}")))?;
    Ok(c)
}

/// The scene TOML that `shellmarch render` reproduces this view with: the mesh section as
/// `base` has it (the mesh path made absolute), camera, transfer function and render settings
/// from `state`.
pub fn scene_toml(base: &Scene, state: &ViewState) -> Result<String, String> {
    let mut s = state.scene(base, 1);
    if s.mesh.path.is_relative() {
        if let Ok(abs) = std::path::absolute(&s.mesh.path) {
            s.mesh.path = abs;
        }
    }
    let mut out =
        String::from("# Written by `shellmarch view`: render it with `shellmarch render`.\n");
    // The mesh section by hand: its "default" enum variants have no TOML spelling.
    let m = &s.mesh;
    out.push_str("[mesh]\n");
    out.push_str(&format!("path = {}\n", toml_str(&m.path.to_string_lossy())));
    out.push_str(&format!("field = {}\n", toml_str(&m.field)));
    match &m.component {
        shellmarch_render::scene::ComponentKey::Default => {}
        shellmarch_render::scene::ComponentKey::Index(k) => {
            out.push_str(&format!("component = {k}\n"))
        }
        shellmarch_render::scene::ComponentKey::Name(n) => {
            out.push_str(&format!("component = {}\n", toml_str(n)))
        }
    }
    match &m.time_step {
        shellmarch_render::scene::TimeStepKey::Default => {}
        shellmarch_render::scene::TimeStepKey::Index(k) => {
            out.push_str(&format!("time_step = {k}\n"))
        }
        shellmarch_render::scene::TimeStepKey::Name(n) => {
            out.push_str(&format!("time_step = {}\n", toml_str(n)))
        }
    }
    if let Some(c) = &m.clusters_by {
        out.push_str(&format!("clusters_by = {}\n", toml_str(c)));
    }
    out.push_str(&format!("validation = {}\n", value_text(&m.validation)?));
    out.push_str(&format!("repair = {}\n", m.repair));
    out.push_str(&format!("reorder = {}\n", value_text(&m.reorder)?));
    out.push_str(&format!("memory_check = {}\n", m.memory_check));
    #[derive(Serialize)]
    struct Rest<'a> {
        camera: &'a Option<CameraSection>,
        transfer_function: &'a shellmarch_render::scene::TfSection,
        render: &'a shellmarch_render::scene::RenderSection,
    }
    let rest = toml::to_string(&Rest {
        camera: &s.camera,
        transfer_function: &s.transfer_function,
        render: &s.render,
    })
    .map_err(|e| e.to_string())?;
    out.push('\n');
    out.push_str(&rest);
    Ok(out)
}

fn toml_str(s: &str) -> String {
    toml::Value::String(s.to_string()).to_string()
}

/// A value as one TOML value (the enums of the mesh section).
fn value_text<T: Serialize>(v: &T) -> Result<String, String> {
    toml::Value::try_from(v)
        .map(|v| v.to_string())
        .map_err(|e| e.to_string())
}

/// ModeKey as the scene spells it.
pub fn mode_name(m: ModeKey) -> &'static str {
    match m {
        ModeKey::Volume => "volume",
        ModeKey::Exact => "exact",
        ModeKey::PathLength => "path_length",
        ModeKey::ElementCount => "element_count",
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn state() -> ViewState {
        ViewState {
            eye: [10.0, 0.0, 0.0],
            target: [0.0, 0.0, 0.0],
            up: [0.0, 0.0, 1.0],
            fovy_deg: 40.0,
            width: 64,
            height: 48,
            points: vec![[0.0, 1.0, 0.0, 0.0, 0.5], [1.0, 0.0, 0.0, 1.0, 0.5]],
            range: [0.0, 1.0],
            unit_distance: 0.5,
            opacity_scale: 2.0,
            log_opacity: false,
            mode: ModeKey::Volume,
            step: Some(0.1),
        }
    }

    #[test]
    fn orbit_keeps_distance_and_zoom_scales_it() {
        let mut s = state();
        s.orbit(std::f64::consts::FRAC_PI_2, 0.0);
        // Dragging by +π/2 turns the eye by −π/2 about +z (the scene turns with the mouse):
        // +x goes to −y at the same distance (by hand: cos(−π/2) = 0, sin(−π/2) = −1; 1e-12
        // for the rounding of both).
        assert!(
            s.eye[0].abs() < 1e-12 && (s.eye[1] + 10.0).abs() < 1e-12 && s.eye[2].abs() < 1e-12,
            "{:?}",
            s.eye
        );
        s.zoom(0.5);
        let d = dot(s.eye, s.eye).sqrt();
        assert!((d - 5.0).abs() < 1e-12, "{d}");
    }

    #[test]
    fn opacity_scale_divides_the_unit_distance() {
        let base = Scene::parse(
            "[mesh]\npath = \"m.vtu\"\nfield = \"f\"\n",
            "t.toml".as_ref(),
        )
        .unwrap();
        let s = state().scene(&base, 4);
        assert_eq!(s.transfer_function.unit_distance, 0.25);
        let c = s.camera.unwrap();
        assert_eq!((c.width, c.height), (16, 12));
    }

    #[test]
    fn saved_scene_parses_back_to_the_same_view() {
        let base = Scene::parse(
            "[mesh]\npath = \"/x/m.vtu\"\nfield = \"f\"\n",
            "t.toml".as_ref(),
        )
        .unwrap();
        let st = state();
        let text = scene_toml(&base, &st).unwrap();
        let back = Scene::parse(&text, "saved.toml".as_ref()).unwrap();
        assert_eq!(back, st.scene(&base, 1), "{text}");
    }

    #[test]
    fn log_opacity_puts_the_opacities_on_a_log_axis() {
        // Red, transparent at 1 to blue, opaque at 100: on the log axis the opacity at the
        // scalar x is log10(x) / 2, the colour stays linear in x.
        let pts = [[0.0, 1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 1.0, 1.0]];
        let lin = log_opacity_points(&pts, [1.0, 100.0]);
        // Ends kept; sorted positions.
        assert_eq!(lin[0], [0.0, 1.0, 0.0, 0.0, 0.0]);
        assert_eq!(*lin.last().unwrap(), [1.0, 0.0, 0.0, 1.0, 1.0]);
        assert!(lin.windows(2).all(|w| w[0][0] < w[1][0]));
        // Scalar 10 (s = 9/99 = 1/11): opacity 0.5, red 10/11, blue 1/11. It is a sample
        // (t = 1/2 of 256 steps), so only rounding of exp/ln remains: 1e-12.
        let a = colour_at(&lin, 1.0 / 11.0);
        for (k, want) in [(1, 10.0 / 11.0), (3, 1.0 / 11.0), (4, 0.5)] {
            assert!((a[k] - want).abs() < 1e-12, "{k}: {a:?}");
        }
        // Scalar 50.5 (s = 1/2): opacity log10(50.5)/2 = 0.851645689, red 1/2. Between samples
        // the opacity is linear in s: the error is at most |a''| ds² / 8 with a'' ≈ -0.84 and
        // ds ≈ 0.0092 there, about 1e-5: tolerance 1e-4.
        let a = colour_at(&lin, 0.5);
        assert!((a[4] - 0.851645689).abs() < 1e-4, "{a:?}");
        assert!((a[1] - 0.5).abs() < 1e-12, "{a:?}");
        // Linear opacity would be 1/2 there: the mapping changed something.
        assert!(a[4] > 0.8);
    }

    #[test]
    fn log_opacity_reaches_the_scene_and_needs_a_positive_range() {
        let base = Scene::parse(
            "[mesh]\npath = \"/x/m.vtu\"\nfield = \"f\"\n",
            "t.toml".as_ref(),
        )
        .unwrap();
        let mut st = state();
        st.range = [1.0, 100.0];
        st.log_opacity = true;
        assert_eq!(st.check(), Ok(()));
        let pts = st.scene(&base, 1).transfer_function.points.unwrap();
        // 2 points + their 2 log positions (the same ends) + 257 samples, ends shared.
        assert_eq!(pts.len(), 257);
        // The constant opacity 0.5 stays 0.5 everywhere (exact: equal endpoints).
        assert!(pts.iter().all(|p| p[4] == 0.5), "{pts:?}");
        // The saved scene carries the resampled points: `render` draws the same.
        let text = scene_toml(&base, &st).unwrap();
        let back = Scene::parse(&text, "saved.toml".as_ref()).unwrap();
        assert_eq!(back, st.scene(&base, 1));
        st.range = [0.0, 1.0];
        assert!(st.check().unwrap_err().contains("log-scale"));
    }

    #[test]
    fn a_saved_camera_reads_back_as_written() {
        let mut st = state();
        st.eye = [1.5, -2.25, 3.0];
        st.target = [0.5, 0.0, -1.0];
        st.up = [0.0, 1.0, 0.0];
        st.fovy_deg = 27.5;
        let text = camera_toml(&st);
        assert!(text.contains("[camera]"), "{text}");
        let c = parse_camera(&text, "camera_0000.toml".as_ref()).unwrap();
        assert_eq!(c.eye, [1.5, -2.25, 3.0]);
        assert_eq!(c.target, [0.5, 0.0, -1.0]);
        assert_eq!(c.up, [0.0, 1.0, 0.0]);
        assert_eq!(c.fovy_deg, 27.5);
        assert_eq!((c.width, c.height), (64, 48));
        // Restoring keeps the frame size and everything but the camera.
        let mut other = state();
        (other.width, other.height) = (100, 80);
        let back = other.with_camera(&c);
        assert_eq!((back.eye, back.fovy_deg), ([1.5, -2.25, 3.0], 27.5));
        assert_eq!((back.width, back.height), (100, 80));
        assert_eq!(back.points, other.points);
        // A scene file's camera is read too; bad files name themselves.
        let scene = "[mesh]\npath = \"m.vtu\"\nfield = \"f\"\n[camera]\neye = [0.0, -5.0, 0.0]\ntarget = [0.0, 0.0, 0.0]\n";
        let c = parse_camera(scene, "s.toml".as_ref()).unwrap();
        assert_eq!(
            (c.eye, c.up, c.fovy_deg),
            ([0.0, -5.0, 0.0], [0.0, 0.0, 1.0], 35.0)
        );
        for (text, want) in [
            ("[mesh]\n", "no [camera]"),
            (
                "[camera]\neye = [1.0, 1.0, 1.0]\ntarget = [1.0, 1.0, 1.0]\n",
                "coincide",
            ),
            (
                "[camera]\neye = [1.0, 0.0, 0.0]\ntarget = [0.0, 0.0, 0.0]\nfovy_deg = 180.0\n",
                "fovy_deg",
            ),
            // The default up (z) along the view direction: what `render` refuses too.
            (
                "[camera]\neye = [0.0, 0.0, 5.0]\ntarget = [0.0, 0.0, 0.0]\n",
                "parallel",
            ),
            (
                "[camera]\neye = [1.0, 0.0, 0.0]\ntarget = [0.0, 0.0, 0.0]\nzoom = 2\n",
                "unknown field",
            ),
        ] {
            let e = parse_camera(text, "c.toml".as_ref()).unwrap_err();
            assert!(e.contains(want) && e.contains("c.toml"), "{text}: {e}");
        }
    }
}
