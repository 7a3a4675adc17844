//! # shellmarch-march — element marching and volume integration (paper §III-C)
//!
//! From a ray segment's entry (a shell triangle's element and face), the marcher walks element to
//! element through the connectivity, finds each element's exit face with 2D orientation tests in
//! a ray-centric frame, and integrates the one optical model ([`TransferFunction`]) along the
//! chord, returning the segment's premultiplied RGBA — a *fragment*.
//!
//! Watertightness: a vertex's ray-centric coordinates depend only on the vertex and the ray, and
//! the edge function `E(a, b) = a.x·b.y − a.y·b.x` is exactly antisymmetric in floating point, so
//! two faces sharing an edge always disagree about which side of it the ray passes; an exact zero
//! (ray through an edge or vertex) is broken by the global ids of the edge's end points, the same
//! way on both sides. Quads are split by `shellmarch_topology::split_quad`, the rule the shell
//! uses, so a ray can never slip between two elements or be claimed by neither.
//!
//! ## Element ids without the element array
//! The marcher never sees the cluster's full element vertex arrays: it holds the XOR-compacted
//! records of `shellmarch-compact` (1, 4, 4 or 8 words plus a one-byte order tag per element),
//! the connectivity, positions, global ids and the shell. The march state ([`ElemState`]) keeps
//! the current element's full vertex ids once reconstructed (the paper's march state, §III-C);
//! the next element is reconstructed from its compact record and the vertex ids of the face it
//! is entered through, which the state already holds:
//! - **shell entry** ([`MarchCluster::march_shell`]): the entry face's ids come from the shell,
//!   [`Shell::face_vertices`] (a quad's fourth vertex is in the partner triangle `j ^ 1`), the face
//!   index from `Shell::face`;
//! - **neighbour step**: the exit face's ids are read from the current element's reconstructed
//!   ids; the neighbour's face with that vertex set is found in *its* reconstruction;
//! - **entry named by record and face only** (GPU traversal segments): [`ShellFaces`] maps
//!   `(record, face)` of every shell face to its vertex ids;
//! - **eye inside** ([`MarchCluster::locate_origin`]): the backward walk starts from the exit
//!   shell face (shell ids again) and steps as above; it returns the eye's element as an
//!   [`ElemState`] (ids included), from which [`MarchCluster::march_from_origin`] starts with no
//!   entry face.
//!
//! ## Robustness
//! - The exit tolerance behind `t_in` is `1e-12·(|t_in| + 1)` plus `1e-13·max |o_k|` (projected
//!   coordinates are differences of world coordinates of about the eye's magnitude); exit t is
//!   clamped to the exit triangle's depth range.
//! - An element whose only exits by the exact test lie behind `t_in − tol` (flat or
//!   round-off-folded elements) is left through the latest of them, t clamped to `t_in`, counted
//!   in [`SegmentResult::nudges`].
//! - An element with no exit at all is *recovered*: among its face neighbours and theirs (two
//!   rings), the first the ray crosses at the current t by the exact tests goes on the march,
//!   counted in [`SegmentResult::recovered`]; failing that the segment is lost (the renderer
//!   goes on with the next segment).
//! - A mailbox of the last [`MAILBOX`] elements: a revisit with no progress along the ray (a
//!   cycle from inconsistent winding or nudges) is treated as no exit (recovery, else lost);
//!   `max_steps` stays the last resort. [`MarchCluster::locate_origin`] follows the same rules.
//!
//! ## Pyramids, wedges and hexes
//! Their exit is found by one test of three edge functions per face triangle, each quad's split
//! (`split_quad`: the diagonal through its smallest global id) read from the element's own ids
//! once; an exactly zero edge function sends the element to the general loop, where the tie
//! rule lives (the same choice and t either way). With a point field their `volume` samples
//! invert the isoparametric map, each starting from the previous sample's parametric point.
//!
//! ## The tet fast path (CPU)
//! Most steps of a `volume` march with a point field go tet to tet. There [`MarchCluster::lane_step`]
//! runs a dedicated step, a *walk* on the entry face: three slots (x, y, z and the field value)
//! kept counter-clockwise as the ray sees them, with their three edge functions. The tet's
//! fourth vertex is the XOR of its 4-byte record with the three ids; three new edge functions
//! pick the exit face, which is the entry face with one slot replaced (so it stays
//! counter-clockwise: nothing is re-sorted); t and the field on the exit face come from its
//! barycentrics; the neighbour is looked up by the rank of the vertex left behind and the order
//! tag. Its decisions are the general path's (the same elements, counters and tie handling,
//! tested on every hard case), its values the same sums in another order (≤ 3e-15 apart in the
//! test); anything the general path must decide — an exactly zero edge function (the tie rule),
//! no single exit face, an inverted tet, a mailbox cycle, a non-tet neighbour — goes to the
//! general path before any state changes. The sample index is carried from element to element.
//! `volume` samples read colour and opacity from a [`SampleTable`] where the caller set one for
//! the march's transfer function and dt ([`MarchCluster::sample_table`]; the CPU frame does),
//! else evaluate the transfer function and `powf` exactly.
//!
//! ## The SIMD walk (AVX-512)
//! [`WalkBlock`] holds the walk state of up to [`WALK_LANES`] (16) lanes as a structure of
//! arrays, with each lane's ray frame and the addresses of its cluster's arrays, and takes one
//! walk step for all of them at once ([`WalkBlock::step`]): two vectors of eight lanes side by
//! side (a step is a chain of three dependent gathers — record and order tag, the fourth
//! vertex, the neighbour — so one half computes while the other waits). Per lane it is the
//! same operations in the same order as `MarchCluster::tet_step` (no FMA; `minpd`/`maxpd`
//! are its `mn`/`mx` exactly, `f64::max` only differs at ±0, which goes scalar), so the bits
//! are the scalar walk's (`tests/simd_walk.rs`, and the render test of the CPU frame). A lane
//! commits only where the scalar step would commit and move on to a tet; anything else — every
//! `None` of `tet_step`, no or a non-tet neighbour, the step limit, t = t0 = 0 — leaves it
//! unchanged and *evicts* it: [`WalkBlock::export`] writes the state back to its [`MarchLane`]
//! and the scalar `lane_advance_one` takes that step. A step with samples commits and is
//! *settled* per lane ([`WalkBlock::settle`]: the scalar sample loop, early termination). A
//! lane moves in with [`MarchCluster::walk_import`] once it is on the walk with its first
//! sample index known. Without AVX-512 (F, VL) there is no block: the scalar walk as before.
//!
//! This crate is the shared math and the CPU path; the compute shader in `shaders/` follows it.
//!
//! ## Modules
//! - the ray frame and the crossing test live in `shellmarch_mesh::ray` (the shell traversal
//!   uses them too) and are re-exported here;
//! - `cluster`: [`MarchCluster`], the element state ([`ElemState`], the loaded element) and the
//!   step to a face neighbour; [`ShellFaces`];
//! - `exit`: exit selection;
//! - `lane`: [`MarchLane`] and the marches built on it;
//! - `tet`: the tet walk and its tables; `simd`: the walk for sixteen lanes ([`WalkBlock`]);
//! - `recover`: lost-ray recovery;
//! - `integrate` (and `exact`, `optics`): integration along a chord;
//! - `origin`: the element holding the ray origin;
//! - `params`: [`Mode`], [`MarchParams`], [`SegmentResult`].

mod cluster;
mod exact;
mod exit;
mod integrate;
mod lane;
mod optics;
mod origin;
mod params;
mod recover;
pub mod shape;
mod simd;
mod tet;

pub use cluster::{type_offsets, ElemState, MarchCluster, ShellFaces};
pub use exact::exact_linear;
pub use lane::{MarchLane, MAILBOX};
pub use optics::{Accum, SampleTable, TransferFunction, MAX_OPACITY};
pub use params::{MarchParams, Mode, SegmentResult};
/// The compacted records the marcher reads (re-exported so users need no direct dependency).
pub use shellmarch_compact as compact;
use shellmarch_mesh::ray;
pub use shellmarch_mesh::ray::{crossing, edge_pos, Crossing, RayFrame};
pub use simd::{WalkBlock, WalkEvents, WALK_LANES};

/// `entry_face` for a march that has no entry face (it starts at the ray origin).
pub const NO_FACE: usize = usize::MAX;
