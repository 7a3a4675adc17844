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

/// The traversal searches' kinds (`traverse_common.wgsl`; the host's emulation in `walk_emu`).
pub mod search {
    /// No crossing found.
    pub const KIND_NONE: u32 = 0;
    /// A crossing leaving the cluster along the ray (an exit face).
    pub const KIND_EXIT: u32 = 1;
    /// A crossing entering the cluster along the ray (an entry face).
    pub const KIND_ENTRY: u32 = 2;
}

/// The RT-pipeline traversal's diagnostics (`traverse_rt.wgsl`, read back by
/// `traverse_rt::RtDiag`): event bit b of a slot's flags and counter `total[2 + b]`.
pub mod diag {
    /// An exit search that ended at max_iters (hardware hits skipped, none accepted).
    pub const EXIT_GAVE_UP: u32 = 0;
    /// An entry search that ended at max_iters.
    pub const ENTRY_GAVE_UP: u32 = 1;
    /// An exit after the first with no entry between it and the previous exit: dropped (lost).
    pub const DROPPED_EXIT: u32 = 2;
    /// A first exit with no entry, no touch, and the eye not inside: dropped (lost).
    pub const DROPPED_FIRST: u32 = 3;
    /// (4: a hardware hit accepted without an exact owner; no longer raised.)
    pub const ACCEPTED_AS_IS: u32 = 4;
    /// An entry the hardware search missed, found by the exact walk over the whole window.
    pub const FAN_RESCUE: u32 = 5;
    /// A skip after which the hardware reported the same primitive again.
    pub const SAME_AGAIN: u32 = 6;
    /// A skip after which the hardware reported a hit below the new tmin.
    pub const BELOW_TMIN: u32 = 7;
    /// An exit search that broke on tmin > tmax or a miss after at least one skip.
    pub const SKIPPED_TO_MISS: u32 = 8;
    /// A first exit with no entry taken as eye inside.
    pub const EYE_INSIDE: u32 = 9;
    /// A search whose hardware hits were all skipped, one away from the window's start, that
    /// the exact walk over the whole window answered.
    pub const WIDE_RESCUE: u32 = 10;
    /// Names of the events, bit 0 first.
    pub const EVENTS: [&str; 11] = [
        "exit_gave_up",
        "entry_gave_up",
        "dropped_exit",
        "dropped_first_exit",
        "accepted_as_is",
        "fan_rescue",
        "same_again",
        "below_tmin",
        "skipped_to_miss",
        "eye_inside",
        "wide_rescue",
    ];
    /// Words of the diagnostic buffer before the per-slot flags.
    pub const BASE: u32 = 16;
    /// Capacity of the per-pixel trace log, entries of 8 words.
    pub const LOG_CAP: u32 = 4096;
    /// `TravParams.pad0` bit: per-slot flags and the trace log on.
    pub const OPT_DIAG: u32 = 1;
    /// `TravParams.pad0` bit: traces without front-face culling (experimental).
    pub const OPT_UNCULL: u32 = 2;
    /// `TravParams.pad0` bit: the write pass walks every ray again instead of copying the count
    /// pass's kept segments (A/B runs; every traversal).
    pub const OPT_REWALK: u32 = 4;
}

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
    ("KIND_NONE", search::KIND_NONE),
    ("KIND_EXIT", search::KIND_EXIT),
    ("KIND_ENTRY", search::KIND_ENTRY),
    ("DIAG_EXIT_GAVE_UP", diag::EXIT_GAVE_UP),
    ("DIAG_ENTRY_GAVE_UP", diag::ENTRY_GAVE_UP),
    ("DIAG_DROPPED_EXIT", diag::DROPPED_EXIT),
    ("DIAG_DROPPED_FIRST", diag::DROPPED_FIRST),
    ("DIAG_FAN_RESCUE", diag::FAN_RESCUE),
    ("DIAG_SAME_AGAIN", diag::SAME_AGAIN),
    ("DIAG_BELOW_TMIN", diag::BELOW_TMIN),
    ("DIAG_SKIPPED_TO_MISS", diag::SKIPPED_TO_MISS),
    ("DIAG_EYE_INSIDE", diag::EYE_INSIDE),
    ("DIAG_WIDE_RESCUE", diag::WIDE_RESCUE),
    ("DIAG_BASE", diag::BASE),
    ("LOG_CAP", diag::LOG_CAP),
    ("OPT_DIAG", diag::OPT_DIAG),
    ("OPT_UNCULL", diag::OPT_UNCULL),
    ("OPT_REWALK", diag::OPT_REWALK),
];
