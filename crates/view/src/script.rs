//! Scripts: keyframes of camera and transfer function, and waits, played by `--script`
//! (format in docs/cli.md).

use crate::state::{lerp3, ViewState};
use serde::Deserialize;
use shellmarch_render::scene::ModeKey;
use std::path::Path;

/// Most frames one keyframe may ask for, and most keyframes in a script (bounds on the work a
/// script file can ask for).
pub const MAX_FRAMES: u32 = 100_000;
pub const MAX_KEYFRAMES: usize = 10_000;
/// Most frames of a whole script, and most control points one keyframe may give (the GPU
/// marcher's `MAX_TF_POINTS`): every frame holds its own state, so these bound what a script
/// makes the viewer hold (with [`MAX_POINT_FRAMES`]).
pub const MAX_TOTAL_FRAMES: u64 = 1_000_000;
pub const MAX_POINTS: usize = 4096;
/// Most control points summed over a script's frames (each frame's state holds its points):
/// 10⁷ points are 400 MB.
pub const MAX_POINT_FRAMES: u64 = 10_000_000;
/// Longest wait, seconds.
pub const MAX_WAIT_S: f64 = 3600.0;

/// One keyframe: the keys it sets (the others keep their values), reached over `frames`
/// frames, then held for `wait` seconds.
#[derive(Clone, Debug, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Keyframe {
    pub eye: Option<[f64; 3]>,
    pub target: Option<[f64; 3]>,
    pub up: Option<[f64; 3]>,
    pub fovy_deg: Option<f64>,
    /// Degrees the eye turns about the up axis through the target over the keyframe's frames
    /// (after `eye`, `target` and `up` are set; in equal angle steps).
    pub orbit_deg: Option<f64>,
    /// Transfer-function control points `[s, r, g, b, a]` (replace the current ones at the
    /// keyframe's first frame).
    pub points: Option<Vec<[f64; 5]>>,
    pub range: Option<[f64; 2]>,
    pub opacity_scale: Option<f64>,
    /// Opacity on a logarithmic scalar axis ([`ViewState::log_opacity`]).
    pub log_opacity: Option<bool>,
    pub mode: Option<ModeKey>,
    pub step: Option<f64>,
    /// Frames from the previous keyframe to this one (eye, target, up, fovy, range and
    /// opacity scale interpolated linearly; the last frame is the keyframe exactly). Default 1.
    pub frames: Option<u32>,
    /// Seconds the view is held after the keyframe is reached. Default 0.
    pub wait: Option<f64>,
}

#[derive(Clone, Debug, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Script {
    #[serde(default)]
    pub keyframe: Vec<Keyframe>,
}

/// One frame a script asks for.
#[derive(Clone, Debug, PartialEq)]
pub struct ScriptFrame {
    pub state: ViewState,
    /// The view is moving: the frame before the keyframe's last (rendered at the interactive
    /// quality unless every frame is saved).
    pub moving: bool,
    /// Seconds to hold after this frame (the keyframe's wait, on its last frame).
    pub wait_s: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum ScriptError {
    #[error("{path}: cannot read: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Parse { path: String, message: String },
    #[error("{path}: keyframe {index}: {message}")]
    Invalid {
        path: String,
        index: usize,
        message: String,
    },
}

impl Script {
    pub fn load(path: &Path) -> Result<Script, ScriptError> {
        let text = std::fs::read_to_string(path).map_err(|source| ScriptError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Script::parse(&text, path)
    }

    pub fn parse(text: &str, path: &Path) -> Result<Script, ScriptError> {
        let s: Script = toml::from_str(text).map_err(|e| ScriptError::Parse {
            path: path.display().to_string(),
            message: e.to_string().trim_end().to_string(),
        })?;
        if s.keyframe.is_empty() {
            return Err(ScriptError::Parse {
                path: path.display().to_string(),
                message: "no [[keyframe]] tables".into(),
            });
        }
        if s.keyframe.len() > MAX_KEYFRAMES {
            return Err(ScriptError::Parse {
                path: path.display().to_string(),
                message: format!("{} keyframes (at most {MAX_KEYFRAMES})", s.keyframe.len()),
            });
        }
        let mut total = 0u64;
        for (i, k) in s.keyframe.iter().enumerate() {
            let bad = |message: String| ScriptError::Invalid {
                path: path.display().to_string(),
                index: i,
                message,
            };
            let frames = k.frames.unwrap_or(1);
            if frames == 0 || frames > MAX_FRAMES {
                return Err(bad(format!("frames = {frames} is not in 1..={MAX_FRAMES}")));
            }
            total += frames as u64;
            if total > MAX_TOTAL_FRAMES {
                return Err(bad(format!(
                    "the script reaches {total} frames here (at most {MAX_TOTAL_FRAMES} in all)"
                )));
            }
            if let Some(p) = &k.points {
                if p.len() > MAX_POINTS {
                    return Err(bad(format!("{} points (at most {MAX_POINTS})", p.len())));
                }
            }
            let wait = k.wait.unwrap_or(0.0);
            if !(0.0..=MAX_WAIT_S).contains(&wait) {
                return Err(bad(format!("wait = {wait} is not in [0, {MAX_WAIT_S}] s")));
            }
        }
        Ok(s)
    }

    /// The frames this script asks for, starting from `start`; every state is checked.
    pub fn frames(&self, start: &ViewState, path: &Path) -> Result<Vec<ScriptFrame>, ScriptError> {
        let mut out = Vec::new();
        let mut cur = start.clone();
        let mut point_frames = 0u64;
        for (i, k) in self.keyframe.iter().enumerate() {
            let mut goal = cur.clone();
            goal.eye = k.eye.unwrap_or(goal.eye);
            goal.target = k.target.unwrap_or(goal.target);
            goal.up = k.up.unwrap_or(goal.up);
            goal.fovy_deg = k.fovy_deg.unwrap_or(goal.fovy_deg);
            let orbit = k.orbit_deg.unwrap_or(0.0);
            if !orbit.is_finite() || orbit.abs() > 36_000.0 {
                return Err(ScriptError::Invalid {
                    path: path.display().to_string(),
                    index: i,
                    message: format!("orbit_deg = {orbit} is not in [-36000, 36000]"),
                });
            }
            // The straight part of the move ends where the orbit starts.
            let before_orbit = goal.clone();
            goal.eye = goal.orbited_eye(orbit);
            if let Some(p) = &k.points {
                goal.points = p.clone();
            }
            goal.range = k.range.unwrap_or(goal.range);
            goal.opacity_scale = k.opacity_scale.unwrap_or(goal.opacity_scale);
            goal.mode = k.mode.unwrap_or(goal.mode);
            goal.log_opacity = k.log_opacity.unwrap_or(goal.log_opacity);
            if k.step.is_some() {
                goal.step = k.step;
            }
            goal.check().map_err(|message| ScriptError::Invalid {
                path: path.display().to_string(),
                index: i,
                message,
            })?;
            let n = k.frames.unwrap_or(1);
            point_frames += n as u64 * goal.points.len() as u64;
            if point_frames > MAX_POINT_FRAMES {
                return Err(ScriptError::Invalid {
                    path: path.display().to_string(),
                    index: i,
                    message: format!(
                        "the frames up to here hold {point_frames} control points in all (at \
                         most {MAX_POINT_FRAMES}: fewer frames or points)"
                    ),
                });
            }
            for f in 1..=n {
                let t = f as f64 / n as f64;
                let mut s = goal.clone();
                if f < n {
                    let mut p = before_orbit.clone();
                    p.eye = lerp3(cur.eye, before_orbit.eye, t);
                    p.target = lerp3(cur.target, goal.target, t);
                    p.up = lerp3(cur.up, goal.up, t);
                    s.eye = p.orbited_eye(orbit * t);
                    s.target = p.target;
                    s.up = p.up;
                    s.fovy_deg = cur.fovy_deg + (goal.fovy_deg - cur.fovy_deg) * t;
                    s.range = [
                        cur.range[0] + (goal.range[0] - cur.range[0]) * t,
                        cur.range[1] + (goal.range[1] - cur.range[1]) * t,
                    ];
                    s.opacity_scale =
                        cur.opacity_scale + (goal.opacity_scale - cur.opacity_scale) * t;
                    s.check().map_err(|message| ScriptError::Invalid {
                        path: path.display().to_string(),
                        index: i,
                        message: format!("frame {f} of {n}: {message}"),
                    })?;
                }
                out.push(ScriptFrame {
                    state: s,
                    moving: f < n,
                    wait_s: if f == n { k.wait.unwrap_or(0.0) } else { 0.0 },
                });
            }
            cur = goal;
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn start() -> ViewState {
        ViewState {
            eye: [0.0, -10.0, 0.0],
            target: [0.0; 3],
            up: [0.0, 0.0, 1.0],
            fovy_deg: 30.0,
            width: 8,
            height: 8,
            points: vec![[0.0, 1.0, 1.0, 1.0, 0.5], [1.0, 1.0, 1.0, 1.0, 0.5]],
            range: [0.0, 1.0],
            unit_distance: 1.0,
            opacity_scale: 1.0,
            log_opacity: false,
            mode: ModeKey::Volume,
            step: None,
        }
    }

    #[test]
    fn keyframes_interpolate_and_end_exactly() {
        let text = "[[keyframe]]\neye = [0.0, -20.0, 0.0]\nframes = 4\nwait = 0.25\n\n[[keyframe]]\nopacity_scale = 3.0\n";
        let s = Script::parse(text, "s.toml".as_ref()).unwrap();
        let f = s.frames(&start(), "s.toml".as_ref()).unwrap();
        assert_eq!(f.len(), 5);
        // Eye y goes -12.5, -15, -17.5, -20 over the four frames (exact in binary).
        let ys: Vec<f64> = f.iter().map(|x| x.state.eye[1]).collect();
        assert_eq!(ys, vec![-12.5, -15.0, -17.5, -20.0, -20.0]);
        assert_eq!(
            f.iter().map(|x| x.moving).collect::<Vec<_>>(),
            vec![true, true, true, false, false]
        );
        assert_eq!(f[3].wait_s, 0.25);
        assert_eq!(f[4].state.opacity_scale, 3.0);
    }

    #[test]
    fn orbit_turns_the_eye_in_equal_steps() {
        let text = "[[keyframe]]\norbit_deg = 90.0\nframes = 2\n";
        let s = Script::parse(text, "s.toml".as_ref()).unwrap();
        let f = s.frames(&start(), "s.toml".as_ref()).unwrap();
        // From (0, -10, 0) about +z: 45° gives (7.07, -7.07, 0), 90° gives (10, 0, 0)
        // (1e-9: rounding of sin/cos).
        let h = 10.0 / 2f64.sqrt();
        let want = [[h, -h, 0.0], [10.0, 0.0, 0.0]];
        for (fr, w) in f.iter().zip(want) {
            for k in 0..3 {
                assert!(
                    (fr.state.eye[k] - w[k]).abs() < 1e-9,
                    "{:?} vs {w:?}",
                    fr.state.eye
                );
            }
        }
    }

    #[test]
    fn bad_scripts_are_refused_with_the_keyframe() {
        let p: &Path = "s.toml".as_ref();
        for (text, want) in [
            ("", "no [[keyframe]]"),
            ("[[keyframe]]\nframes = 0\n", "keyframe 0: frames = 0"),
            ("[[keyframe]]\nwait = -1.0\n", "wait = -1"),
            ("[[keyframe]]\nbogus = 1\n", "unknown field"),
        ] {
            let e = Script::parse(text, p).unwrap_err().to_string();
            assert!(e.contains(want) && e.contains("s.toml"), "{text:?}: {e}");
        }
        let s = Script::parse("[[keyframe]]\neye = [0.0, 0.0, 0.0]\n", p).unwrap();
        let e = s.frames(&start(), p).unwrap_err().to_string();
        assert!(e.contains("coincide"), "{e}");
        // Bounds on what a script can make the viewer hold: 11 keyframes of 100 000 frames
        // pass the per-keyframe bound and exceed the script's 10⁶; 4097 points exceed 4096;
        // 3000 points over 5000 frames are 1.5e7 point-frames, over 10⁷.
        let long = "[[keyframe]]\nframes = 100000\n".repeat(11);
        let e = Script::parse(&long, p).unwrap_err().to_string();
        assert!(
            e.contains("keyframe 10") && e.contains("1100000 frames"),
            "{e}"
        );
        let pts = |n: usize| {
            let v: Vec<String> = (0..n)
                .map(|i| format!("[{}, 1.0, 1.0, 1.0, 0.5]", i as f64 / n as f64))
                .collect();
            format!("points = [{}]\n", v.join(", "))
        };
        let e = Script::parse(&format!("[[keyframe]]\n{}", pts(4097)), p)
            .unwrap_err()
            .to_string();
        assert!(e.contains("4097 points"), "{e}");
        let heavy = format!("[[keyframe]]\n{}frames = 5000\n", pts(3000));
        let s = Script::parse(&heavy, p).unwrap();
        let e = s.frames(&start(), p).unwrap_err().to_string();
        assert!(e.contains("15000000 control points"), "{e}");
    }

    #[test]
    fn log_opacity_key_sets_the_mapping_and_needs_a_positive_range() {
        let p: &Path = "s.toml".as_ref();
        let s =
            Script::parse("[[keyframe]]\nrange = [1.0, 10.0]\nlog_opacity = true\n", p).unwrap();
        let f = s.frames(&start(), p).unwrap();
        assert!(f[0].state.log_opacity);
        // The start's range [0, 1] has no logarithmic axis.
        let s = Script::parse("[[keyframe]]\nlog_opacity = true\n", p).unwrap();
        let e = s.frames(&start(), p).unwrap_err().to_string();
        assert!(e.contains("keyframe 0") && e.contains("log-scale"), "{e}");
    }
}
