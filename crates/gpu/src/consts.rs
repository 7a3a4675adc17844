//! Constants the shaders share with the host, in one place: `build.rs` includes this file and
//! writes [`WGSL_U32`] (with the face table of `shellmarch_mesh::ElemType::faces` and the tet
//! permutations of `shellmarch_compact::TET_PERMS`) as the WGSL prelude pasted in front of every
//! shader (`shaders::PRELUDE`). A shader that defined one of these itself would not compile
//! (naga rejects the redefinition). Self-contained: `build.rs` compiles it on its own.

/// "No value" in `u32` slots (no face, no record, no neighbour).
pub const NONE: u32 = u32::MAX;

/// Why a segment was lost (the march's `lost` output; 0 = not lost).
pub mod lost {
    /// No exit face found (numerical failure or a broken element).
    pub const NO_EXIT: u32 = 1;
    /// The neighbour across the exit face has no face with that face's vertex set.
    pub const NO_MATCH: u32 = 2;
    /// `max_steps` elements visited and the segment not done.
    pub const STEP_LIMIT: u32 = 3;
    /// The segment's record, face, pixel or t_in is invalid.
    pub const BAD_INPUT: u32 = 4;
    /// `max_samples` samples taken and the segment not done.
    pub const SAMPLE_LIMIT: u32 = 5;
}

/// The march shader's mode codes (`MarchPush.mode`).
pub mod mode {
    /// Volume rendering on the k·dt sample grid.
    pub const VOLUME: u32 = 0;
    /// Path length through the volume.
    pub const PATH_LENGTH: u32 = 1;
    /// Elements crossed.
    pub const ELEMENT_COUNT: u32 = 2;
    /// Closed-form integration of the piecewise-linear transfer function (`dt` holds
    /// `unit_distance`, `alpha_exp` its inverse).
    pub const EXACT: u32 = 3;
}

/// Flag in a segment's `face`: the eye is inside the cluster (no entry face before the first
/// exit; the segment starts at t = 0).
pub const EYE_INSIDE: u32 = 1 << 31;

/// Clusters one device frame (`composite_frame.wgsl`) merges per pixel.
pub const MAX_CLUSTERS: u32 = 64;

/// Threads of one `scan_blocks` workgroup (`scan.wgsl`).
pub const SCAN_THREADS: u32 = 256;
/// Elements each scan thread handles.
pub const SCAN_ITEMS: u32 = 4;
/// Elements one `scan_blocks` workgroup scans.
pub const SCAN_BLOCK: u32 = SCAN_THREADS * SCAN_ITEMS;

/// Descriptor-array slots of `big_gather.wgsl` (chunks of a `BigBuffer`).
pub const BIG_MAX_CHUNKS: u32 = 4;

/// Every `u32` constant of the WGSL prelude, by its WGSL name.
pub const WGSL_U32: &[(&str, u32)] = &[
    ("NONE", NONE),
    ("LOST_NO_EXIT", lost::NO_EXIT),
    ("LOST_NO_MATCH", lost::NO_MATCH),
    ("LOST_STEP_LIMIT", lost::STEP_LIMIT),
    ("LOST_BAD_INPUT", lost::BAD_INPUT),
    ("LOST_SAMPLE_LIMIT", lost::SAMPLE_LIMIT),
    ("MODE_VOLUME", mode::VOLUME),
    ("MODE_PATH_LENGTH", mode::PATH_LENGTH),
    ("MODE_ELEMENT_COUNT", mode::ELEMENT_COUNT),
    ("MODE_EXACT", mode::EXACT),
    ("EYE_INSIDE", EYE_INSIDE),
    ("MAX_CLUSTERS", MAX_CLUSTERS),
    ("SCAN_THREADS", SCAN_THREADS),
    ("SCAN_ITEMS", SCAN_ITEMS),
    ("SCAN_BLOCK", SCAN_BLOCK),
    ("BIG_MAX_CHUNKS", BIG_MAX_CHUNKS),
];
