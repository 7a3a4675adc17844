//! What a segment computes and what it returns: the mode, the frame's march parameters, the
//! segment result.

use crate::optics::TransferFunction;
use serde::{Deserialize, Serialize};

/// What a ray segment computes.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Samples at t_k = k·dt on one global grid along each ray.
    Volume { dt: f64 },
    /// The same model integrated along each element's chord without dt.
    Exact,
    /// Total length of the ray inside the mesh.
    PathLength,
    /// Number of elements the ray visits.
    ElementCount,
}

/// Parameters shared by all segments of a frame.
#[derive(Clone, Debug)]
pub struct MarchParams {
    pub mode: Mode,
    pub tf: TransferFunction,
    /// Stop a segment once its opacity reaches this.
    pub early_termination: f64,
    /// Hard limit on elements visited per segment (bad meshes never hang the renderer).
    pub max_steps: u32,
}

/// What one segment produced.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SegmentResult {
    /// Premultiplied RGBA (for `PathLength`/`ElementCount`: the value in RGB, A = 0).
    pub rgba: [f64; 4],
    /// Ray parameter where the march left the cluster (or stopped).
    pub t_out: f64,
    pub steps: u32,
    /// The march could not find an exit face (numerical failure) or hit the step limit.
    pub lost: bool,
    /// Exits taken behind the entry t (by rounding; clamped to it), see `exit_face_hit`.
    pub nudges: u32,
    /// Elements with no exit face (or revisited without progress) whose march went on in a
    /// neighbour the ray crosses at that t (lost-ray recovery, two rings of neighbours).
    pub recovered: u32,
}
