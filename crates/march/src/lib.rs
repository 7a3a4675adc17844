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
//! ## Robustness (issue 6)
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

mod exact;
mod optics;
pub mod shape;
mod simd;

pub use exact::exact_linear;
pub use optics::{Accum, SampleTable, TransferFunction, MAX_OPACITY};
/// The compacted records the marcher reads (re-exported so users need no direct dependency).
pub use shellmarch_compact as compact;
pub use simd::{WalkBlock, WalkEvents, WALK_LANES};

/// `entry_face` for a march that has no entry face (it starts at the ray origin).
pub const NO_FACE: usize = usize::MAX;

use serde::{Deserialize, Serialize};
use shellmarch_compact::{reconstruct, Compacted};
use shellmarch_mesh::{Association, ElemType, FACE_NONE};
use shellmarch_topology::{pack, split_quad, unpack, Connectivity, Shell};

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

/// A ray with its ray-centric frame: `u`, `v`, `d` right-handed and orthonormal.
#[derive(Clone, Copy, Debug)]
pub struct RayFrame {
    pub o: [f64; 3],
    pub d: [f64; 3],
    u: [f64; 3],
    v: [f64; 3],
    /// Absolute rounding scale of the projection: projected coordinates are differences
    /// `p − o` of world coordinates of about `|o|`, so they carry errors of a few ulps of `|o|`
    /// whatever t is (1e-13·max |o_k|, ~450 ulps).
    tol_abs: f64,
}

impl RayFrame {
    /// `d` must be non-zero; it is normalised.
    pub fn new(o: [f64; 3], d: [f64; 3]) -> RayFrame {
        let l = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let d = [d[0] / l, d[1] / l, d[2] / l];
        // Duff et al.'s branchless orthonormal basis.
        let sign = 1f64.copysign(d[2]);
        let a = -1.0 / (sign + d[2]);
        let b = d[0] * d[1] * a;
        let u = [1.0 + sign * d[0] * d[0] * a, sign * b, -sign * d[0]];
        let v = [b, sign + d[1] * d[1] * a, -d[1]];
        let m = o[0].abs().max(o[1].abs()).max(o[2].abs());
        RayFrame {
            o,
            d,
            u,
            v,
            tol_abs: 1e-13 * m,
        }
    }

    /// Ray-centric coordinates of a world point: (x, y) across the ray, z along it.
    #[inline]
    pub fn project(&self, p: [f64; 3]) -> [f64; 3] {
        let q = [p[0] - self.o[0], p[1] - self.o[1], p[2] - self.o[2]];
        [
            q[0] * self.u[0] + q[1] * self.u[1] + q[2] * self.u[2],
            q[0] * self.v[0] + q[1] * self.v[1] + q[2] * self.v[2],
            q[0] * self.d[0] + q[1] * self.d[1] + q[2] * self.d[2],
        ]
    }

    #[inline]
    pub fn at(&self, t: f64) -> [f64; 3] {
        [
            self.o[0] + t * self.d[0],
            self.o[1] + t * self.d[1],
            self.o[2] + t * self.d[2],
        ]
    }
}

/// One cluster as the marcher needs it: compacted elements, no full element arrays.
pub struct MarchCluster<'a> {
    pub positions: &'a [[f64; 3]],
    pub global_ids: &'a [u64],
    /// The XOR-compacted element records and order tags.
    pub compact: &'a Compacted,
    pub conn: &'a Connectivity,
    /// The cluster's shell: entry faces of segments that start on it.
    pub shell: &'a Shell,
    /// The rendered scalar: per vertex or per element (element order).
    pub scalar: &'a [f64],
    pub association: Association,
    /// Element-order offsets of each type (for cell scalars).
    pub type_offset: [usize; 4],
    /// `volume` samples from this table where it was built for the march's transfer function
    /// and dt ([`SampleTable`]; `None`: exact `powf` per sample).
    pub sample_table: Option<&'a SampleTable>,
}

impl<'a> MarchCluster<'a> {
    pub fn new(
        positions: &'a [[f64; 3]],
        global_ids: &'a [u64],
        compact: &'a Compacted,
        conn: &'a Connectivity,
        shell: &'a Shell,
        scalar: &'a [f64],
        association: Association,
    ) -> Self {
        MarchCluster {
            positions,
            global_ids,
            compact,
            conn,
            shell,
            scalar,
            association,
            type_offset: type_offsets(compact),
            sample_table: None,
        }
    }

    /// Number of elements of type `t`.
    pub fn count(&self, t: ElemType) -> usize {
        compact_count(self.compact, t)
    }

    /// The element (t, i) entered through a face with vertex ids `entry` (any rotation or
    /// direction), reconstructed from its compact record; `None` when the face is not one of
    /// its faces as far as the record can tell (see `shellmarch_compact::reconstruct`).
    pub fn reconstruct(&self, t: ElemType, i: usize, entry: &[u32]) -> Option<ElemState> {
        if i >= self.count(t) {
            return None;
        }
        let ids = reconstruct(t, &self.compact.record(t, i), entry)?;
        Some(ElemState {
            rec: pack(t, i as u32),
            ids,
        })
    }

    /// The march state of the element behind shell triangle `tri`, entered through the whole
    /// element face the triangle lies on, and that face's index.
    pub fn shell_entry(&self, tri: usize) -> Option<(ElemState, usize)> {
        let (fv, n) = self.shell.face_vertices(tri);
        let (t, i) = unpack(self.shell.tris[tri].rec);
        let face = self.shell.face[tri] as usize;
        let st = self.reconstruct(t, i as usize, &fv[..n])?;
        // The face index must name that vertex set in the reconstruction.
        (st.face_set(face) == sorted_set(&fv[..n])).then_some((st, face))
    }
}

/// Element-order offset of each type in a compacted cluster.
pub fn type_offsets(c: &Compacted) -> [usize; 4] {
    let mut out = [0; 4];
    let mut acc = 0;
    for t in ElemType::ALL {
        out[t as usize] = acc;
        acc += compact_count(c, t);
    }
    out
}

fn compact_count(c: &Compacted, t: ElemType) -> usize {
    match t {
        ElemType::Tet => c.tets.len(),
        ElemType::Pyramid => c.pyramids.len(),
        ElemType::Wedge => c.wedges.len(),
        ElemType::Hex => c.hexes.len(),
    }
}

/// The march state's element: its packed record and its full vertex ids in VTK order
/// (reconstructed; slots past the type's vertex count are zero).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct ElemState {
    pub rec: u32,
    pub ids: [u32; 8],
}

impl ElemState {
    pub fn elem_type(&self) -> ElemType {
        unpack(self.rec).0
    }
    pub fn index(&self) -> usize {
        unpack(self.rec).1 as usize
    }
    /// Vertex ids of face `f` (VTK order, `u32::MAX` in a triangle's 4th place) and its size.
    pub fn face_ids(&self, f: usize) -> ([u32; 4], usize) {
        let fv = self.elem_type().faces()[f];
        let mut w = [u32::MAX; 4];
        for (k, &s) in fv.iter().enumerate() {
            w[k] = self.ids[s as usize];
        }
        (w, fv.len())
    }
    fn face_set(&self, f: usize) -> [u32; 4] {
        let (w, n) = self.face_ids(f);
        sorted_set(&w[..n])
    }
    /// The face with the vertex set of `ids` (any order), if any.
    pub fn find_face(&self, ids: &[u32]) -> Option<usize> {
        let want = sorted_set(ids);
        let faces = self.elem_type().faces();
        (0..faces.len()).find(|&f| faces[f].len() == ids.len() && self.face_set(f) == want)
    }
}

fn sorted_set(ids: &[u32]) -> [u32; 4] {
    let mut w = [u32::MAX; 4];
    w[..ids.len()].copy_from_slice(ids);
    w.sort_unstable();
    w
}

/// Every shell face by `(packed record, face)`, with its vertex ids: the entry face of a segment
/// that names only its element and face (the GPU traversal's segments). Sorted by key, so a
/// lookup is a binary search (the GPU marcher uploads the same table).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct ShellFaces {
    /// `[rec, face, v0, v1, v2, v3]` per face, sorted by `(rec, face)`; `v3 = u32::MAX` for a
    /// triangle. Vertex ids are outward (counter-clockwise seen from outside).
    pub rows: Vec<[u32; 6]>,
}

impl ShellFaces {
    pub fn new(shell: &Shell) -> ShellFaces {
        let mut rows = Vec::with_capacity(shell.tris.len());
        for j in 0..shell.tris.len() {
            // One row per face: a quad's two halves give the same face; keep the first.
            if shell.is_quad_half(j) && j & 1 == 1 {
                continue;
            }
            let (v, _) = shell.face_vertices(j);
            rows.push([
                shell.tris[j].rec,
                shell.face[j] as u32,
                v[0],
                v[1],
                v[2],
                v[3],
            ]);
        }
        rows.sort_unstable_by_key(|r| (r[0], r[1]));
        rows.dedup_by_key(|r| (r[0], r[1]));
        ShellFaces { rows }
    }
    /// The vertex ids of face `face` of element `rec` if it is a shell face, and their count.
    pub fn get(&self, rec: u32, face: usize) -> Option<([u32; 4], usize)> {
        let k = self
            .rows
            .binary_search_by_key(&(rec, face as u32), |r| (r[0], r[1]))
            .ok()?;
        let r = self.rows[k];
        let v = [r[2], r[3], r[4], r[5]];
        Some((v, if v[3] == u32::MAX { 3 } else { 4 }))
    }
    pub fn bytes(&self) -> usize {
        self.rows.len() * 24
    }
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

/// Elements remembered per lane to break cycles ([`MarchCluster::lane_step`]).
pub const MAILBOX: usize = 4;

/// One segment's march in progress (see [`MarchCluster::lane`]).
#[derive(Clone)]
pub struct MarchLane {
    ray: RayFrame,
    st: ElemState,
    entry: usize,
    t0: f64,
    acc: Accum,
    value: f64,
    steps: u32,
    lost: bool,
    nudges: u32,
    recovered: u32,
    /// Mailbox: the last [`MAILBOX`] elements visited and the t each was entered at.
    mbox: [u32; MAILBOX],
    mbox_t: [f64; MAILBOX],
    mpos: usize,
    scalars: bool,
    s_in: Option<f64>,
    /// `Volume`: the index k of the next sample t_k = k·dt not yet taken (NaN before the first
    /// element): the sample grid is walked once per segment, no `ceil` per element.
    k_next: f64,
    /// `Volume`'s dt when the tet fast path applies (a point field), else 0.
    dt: f64,
    /// The cluster's [`SampleTable`] fits this march (its transfer function and dt).
    table: bool,
    /// Two element buffers, alternating: the current element and the one before it.
    bufs: [Elem; 2],
    cur: usize,
    have_prev: bool,
    /// Where the current tet's slots come from in the previous element ([`FRESH`], [`NO_SRC`]).
    src: [u8; 4],
    /// The current element is a tet held in `tet` (the fast path's state, [`MarchCluster::tet_step`]).
    tet_on: bool,
    tet: TetWalk,
    /// `bufs[cur]` already holds the current element (handed over by the fast path).
    loaded: bool,
    fast_steps: u32,
    done: bool,
}

/// The tet fast path's element in VTK order: per slot the ray-centric x, y, z and the field
/// value, the ids and the element index (what the general path's [`Elem`] is built from).
#[derive(Clone, Copy)]
struct TetFast {
    q: [[f64; 4]; 4],
    ids: [u32; 4],
    i: u32,
}

impl TetFast {
    /// The general path's element for this tet (the same values).
    fn elem(&self, tol_abs: f64) -> Elem {
        let mut p = [[0.0; 3]; 8];
        let mut sv = [0.0; 4];
        for k in 0..4 {
            p[k] = [self.q[k][0], self.q[k][1], self.q[k][2]];
            sv[k] = self.q[k][3];
        }
        let mut ids = [0; 8];
        ids[..4].copy_from_slice(&self.ids);
        Elem {
            t: ElemType::Tet,
            i: self.i as usize,
            n: 4,
            ids,
            p,
            sv,
            has_sv: true,
            tol_abs,
        }
    }
}

/// The tet fast path's state ([`MarchCluster::tet_step`]): the face through which the ray
/// entered tet `i`, as three slots in counter-clockwise order as the ray sees them, so that
/// the three edge functions `e = [E(q0,q1), E(q1,q2), E(q2,q0)]` are all > 0. The tet's
/// fourth vertex is `vx ⊕ id0 ⊕ id1 ⊕ id2` from its 4-byte XOR record; the exit face is the
/// entry face with one slot replaced by it, which keeps the counter-clockwise order — no
/// reconstruction of the VTK order, no permutation of slots per step.
#[derive(Clone, Copy)]
struct TetWalk {
    /// Per slot: ray-centric x, y, z and the field value.
    q: [[f64; 4]; 3],
    id: [u32; 3],
    e: [f64; 3],
    i: u32,
}

impl MarchLane {
    /// Whether the march has finished.
    pub fn is_done(&self) -> bool {
        self.done
    }
    /// Elements this lane marched on the tet fast path ([`MarchCluster::lane_step`]).
    pub fn fast_steps(&self) -> u32 {
        self.fast_steps
    }
    /// Turns the tet fast path off for this lane (tests: the general path must give the same
    /// bits).
    pub fn general_only(mut self) -> MarchLane {
        self.dt = 0.0;
        self.tet_on = false;
        self
    }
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

#[derive(Clone, Copy)]
struct Elem {
    t: ElemType,
    i: usize,
    /// Vertex count of the type.
    n: usize,
    ids: [u32; 8],
    /// Ray-centric coordinates of the vertices.
    p: [[f64; 3]; 8],
    /// The point field at the vertices, when `has_sv` (tets marched with a point field).
    sv: [f64; 4],
    has_sv: bool,
    /// The ray's absolute tolerance ([`RayFrame`]'s `tol_abs`).
    tol_abs: f64,
}

/// The exit found by [`MarchCluster::exit_face_hit`]: face, t, and the exit triangle's slots with
/// their (unnormalised) barycentric weights `w` (sum `ws`; `ws <= 0` for a grazing exit).
#[derive(Clone, Copy)]
struct ExitHit {
    f: usize,
    t: f64,
    tri: [usize; 3],
    w: [f64; 3],
    ws: f64,
    /// Taken although behind `t_in − tol` (no exit ahead; its t is rounding): a "nudge".
    nudge: bool,
}

/// The exit choice among an element's candidate faces: the nearest exit at or past `t_in − tol`,
/// else (unless `strict`) the latest one behind it, taken as a nudge.
#[derive(Default)]
struct ExitPick {
    best: Option<ExitHit>,
    back: Option<ExitHit>,
}

impl ExitPick {
    #[inline]
    fn offer(&mut self, h: ExitHit, t_in: f64, tol: f64) {
        if h.t >= t_in - tol {
            if self.best.is_none_or(|b| h.t < b.t) {
                self.best = Some(h);
            }
        } else if self.back.is_none_or(|b| h.t > b.t) {
            self.back = Some(ExitHit { nudge: true, ..h });
        }
    }

    #[inline]
    fn finish(self, strict: bool) -> Option<ExitHit> {
        if self.best.is_none() && !strict {
            return self.back;
        }
        self.best
    }
}

/// Slot masks of each type's faces (bit k: slot k is on the face), in `ElemType::faces` order.
const FACE_MASKS: [&[u8]; 4] = [
    &[0b1011, 0b1110, 0b1101, 0b0111],
    &[0b01111, 0b10011, 0b10110, 0b11100, 0b11001],
    &[0b000111, 0b111000, 0b011011, 0b110110, 0b101101],
    &[
        0b1001_1001,
        0b0110_0110,
        0b0011_0011,
        0b1100_1100,
        0b0000_1111,
        0b1111_0000,
    ],
];

impl ElemState {
    /// [`ElemState::find_face`] without sorting: the face whose slots are exactly the slots
    /// holding an id of `ids`, accepted when its ids are pairwise distinct (then, and only then,
    /// its vertex set equals `ids` as a multiset, and no other face can match); any other case
    /// falls back to the sorted comparison, so the answer is always `find_face`'s.
    #[inline(always)]
    fn find_face_fast(&self, ids: &[u32]) -> Option<usize> {
        let t = self.elem_type();
        let mut m = 0u8;
        for k in 0..t.num_vertices() {
            if ids.contains(&self.ids[k]) {
                m |= 1 << k;
            }
        }
        if m.count_ones() as usize == ids.len() {
            if let Some(f) = FACE_MASKS[t as usize].iter().position(|&fm| fm == m) {
                let fv = t.faces()[f];
                let distinct = (1..fv.len())
                    .all(|a| (0..a).all(|b| self.ids[fv[a] as usize] != self.ids[fv[b] as usize]));
                if distinct {
                    return Some(f);
                }
            }
        }
        self.find_face(ids)
    }
}

impl<'a> MarchCluster<'a> {
    fn load(&self, ray: &RayFrame, st: &ElemState) -> Elem {
        let (t, i) = (st.elem_type(), st.index());
        let n = t.num_vertices();
        let mut p = [[0.0; 3]; 8];
        for k in 0..n {
            p[k] = ray.project(self.positions[st.ids[k] as usize]);
        }
        Elem {
            t,
            i,
            n,
            ids: st.ids,
            p,
            sv: [0.0; 4],
            has_sv: false,
            tol_abs: ray.tol_abs,
        }
    }

    /// [`MarchCluster::load`], with the vertex values of a tet cached when `want_sv`.
    #[inline]
    fn load_sv(&self, ray: &RayFrame, st: &ElemState, want_sv: bool) -> Elem {
        let mut e = self.load(ray, st);
        if want_sv && e.t == ElemType::Tet {
            for k in 0..4 {
                e.sv[k] = self.scalar[e.ids[k] as usize];
            }
            e.has_sv = true;
        }
        e
    }

    /// [`MarchCluster::load`] reusing the projections (and cached vertex values) of the
    /// vertices `prev` shares with `st` (a vertex's ray-centric coordinates depend only on the
    /// vertex and the ray, so the copy is bitwise what projecting again would give; a
    /// tet-to-tet step projects one vertex). Writes into `out` in place (the march
    /// double-buffers its elements; no copies per step).
    #[inline]
    fn load_after(
        &self,
        ray: &RayFrame,
        st: &ElemState,
        prev: &Elem,
        out: &mut Elem,
        want_sv: bool,
        src: [u8; 4],
    ) {
        let (t, i) = (st.elem_type(), st.index());
        let n = t.num_vertices();
        out.t = t;
        out.i = i;
        out.n = n;
        out.ids = st.ids;
        out.has_sv = false;
        out.tol_abs = ray.tol_abs;
        if src[0] != NO_SRC {
            // A tet entered from `prev`: the step's tagged reconstruction says where each slot
            // comes from; exactly one vertex (`FRESH`) is new.
            let mut fresh = 0usize;
            for (k, &sk) in src.iter().enumerate() {
                let j = sk as usize & 7;
                out.p[k] = prev.p[j];
                out.sv[k] = prev.sv[j & 3];
                if sk == FRESH {
                    fresh = k;
                }
            }
            let id = st.ids[fresh] as usize;
            out.p[fresh] = ray.project(self.positions[id]);
            if want_sv {
                if prev.has_sv {
                    out.sv[fresh] = self.scalar[id];
                } else {
                    for k in 0..4 {
                        out.sv[k] = self.scalar[st.ids[k] as usize];
                    }
                }
                out.has_sv = true;
            }
            return;
        }
        for k in 0..n {
            let id = st.ids[k];
            out.p[k] = match prev.ids[..prev.n].iter().position(|&x| x == id) {
                Some(j) => prev.p[j],
                None => ray.project(self.positions[id as usize]),
            };
        }
        if want_sv && t == ElemType::Tet {
            for k in 0..4 {
                out.sv[k] = self.scalar[st.ids[k] as usize];
            }
            out.has_sv = true;
        }
    }

    /// The neighbour across face `f` of `e`, reconstructed from its record and the shared
    /// face's ids, and its face with that vertex set. `Ok(None)`: no neighbour (shell face);
    /// `Err(())`: the record does not fit the face (broken topology or record).
    #[allow(clippy::result_unit_err)]
    #[inline(always)]
    fn step(&self, e: &Elem, f: usize) -> Result<Option<(ElemState, usize)>, ()> {
        self.step_src(e, f).map(|o| o.map(|(st, nf, _)| (st, nf)))
    }

    /// [`MarchCluster::step`], and for a tet neighbour where each of its slots comes from:
    /// `src[k]` is the slot of `e` holding the same vertex, or [`FRESH`] for the vertex not on the
    /// shared face (`[NO_SRC; 4]` for other types). [`MarchCluster::load_after`] copies by it.
    #[inline(always)]
    fn step_src(&self, e: &Elem, f: usize) -> Result<Option<(ElemState, usize, [u8; 4])>, ()> {
        let nb = self.conn.neighbor(e.t, e.i, f);
        if nb == FACE_NONE {
            return Ok(None);
        }
        let (nt, ni) = unpack(nb);
        let fs = e.t.faces()[f];
        let n = fs.len();
        let mut fv = [u32::MAX; 4];
        for (k, &s) in fs.iter().enumerate() {
            fv[k] = e.ids[s as usize];
        }
        let ni = ni as usize;
        let next = if nt == ElemType::Tet {
            // The tet record read in place (what `reconstruct` does through a `Record` copy).
            let tet = self.compact.tets.get(ni).ok_or(())?;
            let order = self.compact.order[0].get(ni).copied().unwrap_or(0);
            if n != 3 {
                return Err(());
            }
            let (v, src) = tet_ids_src(tet.vx, order, [fv[0], fv[1], fv[2]], [fs[0], fs[1], fs[2]])
                .ok_or(())?;
            debug_assert_eq!(
                Some(v),
                tet_ids(tet.vx, order, [fv[0], fv[1], fv[2]]),
                "tagged network = sorting network"
            );
            // The four ids are distinct (`tet_ids_src` checks), so the face with the entry's
            // vertex set is the one opposite the new vertex — what `find_face` finds by comparison.
            let kd = ((src[1] == FRESH) as usize)
                | (((src[2] == FRESH) as usize) << 1)
                | ((src[3] == FRESH) as usize * 3);
            const OPPOSITE: [usize; 4] = [1, 2, 0, 3];
            let next = ElemState {
                rec: nb,
                ids: [v[0], v[1], v[2], v[3], 0, 0, 0, 0],
            };
            debug_assert_eq!(next.find_face(&fv[..3]), Some(OPPOSITE[kd]));
            return Ok(Some((next, OPPOSITE[kd], src)));
        } else {
            self.reconstruct(nt, ni, &fv[..n]).ok_or(())?
        };
        let nf = next.find_face_fast(&fv[..n]).ok_or(())?;
        Ok(Some((next, nf, [NO_SRC; 4])))
    }

    /// Positive side of directed edge a→b, see [`edge_pos`] (global ids read only on a tie).
    #[inline]
    fn pos(&self, e: &Elem, a: usize, b: usize) -> bool {
        let (pa, pb) = (e.p[a], e.p[b]);
        let ev = pa[0] * pb[1] - pa[1] * pb[0];
        if ev != 0.0 {
            return ev > 0.0;
        }
        let g = self.global_ids;
        edge_pos(pa, pb, g[e.ids[a] as usize], g[e.ids[b] as usize])
    }

    /// Does the ray leave through triangle (a,b,c) (slots, CCW from outside)? Returns its t and
    /// barycentric weights.
    #[inline]
    fn exit_tri(&self, e: &Elem, a: usize, b: usize, c: usize) -> Option<(f64, [f64; 3], f64)> {
        if !(self.pos(e, a, b) && self.pos(e, b, c) && self.pos(e, c, a)) {
            return None;
        }
        let ed = |x: usize, y: usize| e.p[x][0] * e.p[y][1] - e.p[x][1] * e.p[y][0];
        let (wa, wb, wc) = (ed(b, c), ed(c, a), ed(a, b));
        let s = wa + wb + wc;
        let t = if s > 0.0 {
            // Clamped to the face's depth range: the weights are positive, so t is a convex
            // combination of the vertices' z, and anything outside is rounding.
            let (za, zb, zc) = (e.p[a][2], e.p[b][2], e.p[c][2]);
            ((wa * za + wb * zb + wc * zc) / s)
                .max(za.min(zb).min(zc))
                .min(za.max(zb).max(zc))
        } else {
            // Ray in the face's plane (grazing): leave at the face's farthest point.
            e.p[a][2].max(e.p[b][2]).max(e.p[c][2])
        };
        Some((t, [wa, wb, wc], s))
    }

    /// The exit face (VTK face index) and t, ignoring `entry`; the nearest one past `t_in`.
    fn exit_face(&self, e: &Elem, entry: usize, t_in: f64) -> Option<(usize, f64, bool)> {
        self.exit_face_hit(e, entry, t_in, false)
            .map(|h| (h.f, h.t, h.nudge))
    }

    /// [`MarchCluster::exit_face`] with the exit triangle and its barycentric weights.
    ///
    /// The tolerance behind `t_in` is relative to t and absolute in the coordinates' magnitude
    /// (`Elem::tol_abs`). When no exit lies ahead but the exact test passes a face behind
    /// `t_in − tol` (a flat or round-off-folded element, a face nearly containing the ray), the
    /// latest such face is taken with `nudge` set (the march clamps t to `t_in`), unless
    /// `strict` (recovery probes).
    #[inline]
    fn exit_face_hit(&self, e: &Elem, entry: usize, t_in: f64, strict: bool) -> Option<ExitHit> {
        let tol = 1e-12 * (t_in.abs() + 1.0) + e.tol_abs;
        if e.t == ElemType::Tet {
            if let Some(h) = self.exit_tet(e, entry, t_in, tol, strict) {
                return h;
            }
        }
        let mut pick = ExitPick::default();
        let g = self.global_ids;
        for (f, fv) in e.t.faces().iter().enumerate() {
            // The entry triangle can never pass the exit test (it is seen clockwise), so the
            // entry face is skipped only as a shortcut, and only when it is a triangle: a warped
            // quad split into two triangles can fold so that the ray leaves through the other
            // half of the face it came in by.
            if f == entry && fv.len() == 3 {
                continue;
            }
            let mut consider = |tri: [usize; 3]| {
                if let Some((t, w, ws)) = self.exit_tri(e, tri[0], tri[1], tri[2]) {
                    let h = ExitHit {
                        f,
                        t,
                        tri,
                        w,
                        ws,
                        nudge: false,
                    };
                    pick.offer(h, t_in, tol);
                }
            };
            if fv.len() == 3 {
                consider([fv[0] as usize, fv[1] as usize, fv[2] as usize]);
            } else {
                let slots = [
                    fv[0] as usize,
                    fv[1] as usize,
                    fv[2] as usize,
                    fv[3] as usize,
                ];
                for tri in split_slots(slots, &e.ids, g) {
                    consider(tri);
                }
            }
        }
        pick.finish(strict)
    }

    /// [`MarchCluster::exit_face_hit`] for a tet, from its six edge functions computed once and
    /// tested without branching per edge. `E(b, a) = −E(a, b)` exactly, so each face's three
    /// directed edges and barycentric weights are bitwise those of [`MarchCluster::exit_tri`].
    /// Returns `None` (decide with the general path) when an edge function is exactly zero: the
    /// symbolic-perturbation tie rule lives there.
    #[inline]
    fn exit_tet(
        &self,
        e: &Elem,
        entry: usize,
        t_in: f64,
        tol: f64,
        strict: bool,
    ) -> Option<Option<ExitHit>> {
        let p = &e.p;
        let ed = |a: usize, b: usize| p[a][0] * p[b][1] - p[a][1] * p[b][0];
        let (e01, e02, e03) = (ed(0, 1), ed(0, 2), ed(0, 3));
        let (e12, e13, e23) = (ed(1, 2), ed(1, 3), ed(2, 3));
        if (e01 == 0.0) | (e02 == 0.0) | (e03 == 0.0) | (e12 == 0.0) | (e13 == 0.0) | (e23 == 0.0) {
            return None;
        }
        // Which faces pass, from the edge functions' sign bits (bit k of `ps`/`ng`: edge k of
        // e01, e02, e03, e12, e13, e23 is > 0 / < 0; NaN is neither, so it passes nothing).
        // Face f (VTK order, counter-clockwise from outside) has the weights
        // (E(b,c), E(c,a), E(a,b)) of `TET_W[f]` (indices into `ew`: the six edge functions, then
        // their negations); it passes when all three are > 0.
        let ev = [e01, e02, e03, e12, e13, e23];
        let (mut ps, mut ng) = (0u32, 0u32);
        for (k, &x) in ev.iter().enumerate() {
            ps |= ((x > 0.0) as u32) << k;
            ng |= ((x < 0.0) as u32) << k;
        }
        let pass = |w: [u8; 3]| {
            let bit = |i: u8| {
                if i < 6 {
                    ps >> i
                } else {
                    ng >> (i - 6)
                }
            };
            bit(w[0]) & bit(w[1]) & bit(w[2]) & 1
        };
        let skip = if entry < 4 { 1u32 << entry } else { 0 };
        let mask =
            (pass(TET_W[0]) | pass(TET_W[1]) << 1 | pass(TET_W[2]) << 2 | pass(TET_W[3]) << 3)
                & !skip;
        let ew = [
            e01, e02, e03, e12, e13, e23, -e01, -e02, -e03, -e12, -e13, -e23,
        ];
        let weights = |f: usize| {
            let wi = TET_W[f];
            [
                ew[wi[0] as usize % 12],
                ew[wi[1] as usize % 12],
                ew[wi[2] as usize % 12],
            ]
        };
        if mask.count_ones() == 1 {
            // The usual case: one exit face; the loop below would pick it (or none).
            let f = mask.trailing_zeros() as usize & 3;
            let tri = TET_TRI[f];
            let w = weights(f);
            let ws = w[0] + w[1] + w[2];
            let t = tet_face_t(p, tri, w, ws);
            let ahead = t >= t_in - tol;
            return Some((ahead || !strict).then_some(ExitHit {
                f,
                t,
                tri,
                w,
                ws,
                nudge: !ahead,
            }));
        }
        let faces: [([usize; 3], [f64; 3]); 4] = [0, 1, 2, 3].map(|f| (TET_TRI[f], weights(f)));
        let mut pick = ExitPick::default();
        for (f, (tri, w)) in faces.into_iter().enumerate() {
            if f == entry || !((w[0] > 0.0) & (w[1] > 0.0) & (w[2] > 0.0)) {
                continue;
            }
            let ws = w[0] + w[1] + w[2];
            let t = tet_face_t(p, tri, w, ws);
            let h = ExitHit {
                f,
                t,
                tri,
                w,
                ws,
                nudge: false,
            };
            pick.offer(h, t_in, tol);
        }
        Some(pick.finish(strict))
    }

    /// The point field at an exit hit, interpolated on the exit triangle (where the field is
    /// linear: a tet's face); `None` for a grazing exit (no barycentrics).
    #[inline]
    fn scalar_on_exit(&self, e: &Elem, h: &ExitHit) -> Option<f64> {
        // Also `None` for a NaN sum.
        if h.ws.is_nan() || h.ws <= 0.0 {
            return None;
        }
        let s = |k: usize| {
            if e.has_sv {
                e.sv[h.tri[k]]
            } else {
                self.scalar[e.ids[h.tri[k]] as usize]
            }
        };
        Some((h.w[0] * s(0) + h.w[1] * s(1) + h.w[2] * s(2)) / h.ws)
    }

    fn scalar_at(&self, e: &Elem, q_world: [f64; 3], pts_world: &[[f64; 3]]) -> f64 {
        match self.association {
            Association::Cell => self.scalar[self.type_offset[e.t as usize] + e.i],
            Association::Point => {
                let n = e.t.num_vertices();
                let w = shape::locate(e.t, &pts_world[..n], q_world);
                (0..n).map(|k| w[k] * self.scalar[e.ids[k] as usize]).sum()
            }
        }
    }

    /// Finds the element that contains the ray origin (the eye inside the cluster), walking
    /// backwards from the shell face where the ray leaves: the reversed ray enters through that
    /// face and is marched until it passes the origin. Returns the element's march state, or
    /// `None` when the walk leaves the cluster first (the origin is in a hole of this cluster)
    /// or gets lost. `exit_tri` is the shell triangle where the ray leaves, `t_exit` its t.
    pub fn locate_origin(
        &self,
        ray: &RayFrame,
        exit_tri: usize,
        t_exit: f64,
        max_steps: u32,
    ) -> Option<ElemState> {
        let (st, face) = self.shell_entry(exit_tri)?;
        self.locate_origin_from(ray, st, face, t_exit, max_steps)
    }

    /// Whether `p` lies strictly inside every face plane of element `st` (quads split by the
    /// global-id rule), each by more than `1e-9` of the element's size: then `p` is in the
    /// element's kernel, so every ray from `p` starts in it and [`MarchCluster::locate_origin`]
    /// would find it for any direction (in a conforming mesh). Frames locate the eye's element
    /// once per cluster with it instead of once per ray.
    pub fn strictly_contains(&self, st: &ElemState, p: [f64; 3]) -> bool {
        let t = st.elem_type();
        let n = t.num_vertices();
        let mut q = [[0.0; 3]; 8];
        for (qk, &id) in q.iter_mut().zip(&st.ids[..n]) {
            let Some(&x) = self.positions.get(id as usize) else {
                return false;
            };
            *qk = [x[0] - p[0], x[1] - p[1], x[2] - p[2]];
        }
        let h = q[1..n]
            .iter()
            .flat_map(|qk| (0..3).map(move |j| (qk[j] - q[0][j]).abs()))
            .fold(0.0f64, f64::max);
        // Outward (counter-clockwise from outside) triangle (a, b, c): p is inside its plane
        // when det(a − p, b − p, c − p) > 0, here by more than 1e-9·h³.
        let inside = |a: usize, b: usize, c: usize| {
            let (a, b, c) = (q[a], q[b], q[c]);
            let det = a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
                + a[2] * (b[0] * c[1] - b[1] * c[0]);
            det > 1e-9 * h * h * h
        };
        t.faces().iter().all(|fv| {
            if fv.len() == 3 {
                inside(fv[0] as usize, fv[1] as usize, fv[2] as usize)
            } else {
                let slots = [
                    fv[0] as usize,
                    fv[1] as usize,
                    fv[2] as usize,
                    fv[3] as usize,
                ];
                split_slots(slots, &st.ids, self.global_ids)
                    .iter()
                    .all(|tri| inside(tri[0], tri[1], tri[2]))
            }
        })
    }

    /// [`MarchCluster::locate_origin`] from a shell exit named by its element's state (e.g.
    /// reconstructed from [`ShellFaces`]) and face.
    pub fn locate_origin_from(
        &self,
        ray: &RayFrame,
        exit: ElemState,
        exit_face: usize,
        t_exit: f64,
        max_steps: u32,
    ) -> Option<ElemState> {
        let back = RayFrame::new(ray.o, [-ray.d[0], -ray.d[1], -ray.d[2]]);
        let mut st = exit;
        let mut entry = exit_face;
        // On the reversed ray the exit point is at s = −t_exit; the origin at s = 0.
        let mut s0 = -t_exit;
        // The march's mailbox and recovery (see `lane_step`), on the reversed ray.
        let mut mbox = [FACE_NONE; MAILBOX];
        let mut mbox_t = [0.0; MAILBOX];
        for step in 0..max_steps as usize {
            let e = self.load(&back, &st);
            let cycle = (0..MAILBOX).any(|k| mbox[k] == st.rec && s0 <= mbox_t[k]);
            mbox[step % MAILBOX] = st.rec;
            mbox_t[step % MAILBOX] = s0;
            let hit = if cycle {
                None
            } else {
                self.exit_face(&e, entry, s0)
            };
            let Some((f, s1, _)) = hit else {
                let (next, nf) = self.recover(&back, &e, s0, &mbox)?;
                st = next;
                entry = nf;
                continue;
            };
            if s1 >= 0.0 {
                return Some(st);
            }
            s0 = s1.max(s0);
            match self.step(&e, f).ok()? {
                Some((next, nf)) => {
                    st = next;
                    entry = nf;
                }
                // Leaving the cluster within rounding of the origin (an eye on a shell face,
                // e.g. on the wall of a flat element at large coordinates): the origin is here.
                None if s1 >= -(1e-12 * (s1.abs() + 1.0) + back.tol_abs) => return Some(st),
                None => return None,
            }
        }
        None
    }

    /// Like [`MarchCluster::march`] for a segment that starts at the ray origin inside element
    /// `st` (from [`MarchCluster::locate_origin`]): no entry face, t from 0.
    pub fn march_from_origin(
        &self,
        ray: &RayFrame,
        st: &ElemState,
        prm: &MarchParams,
    ) -> SegmentResult {
        self.march_state(ray, *st, NO_FACE, 0.0, prm)
    }

    /// Marches a segment that enters the cluster through shell triangle `tri` at `t_in`: the
    /// element behind it is reconstructed from its compact record and the whole shell face.
    pub fn march_shell(
        &self,
        ray: &RayFrame,
        tri: usize,
        t_in: f64,
        prm: &MarchParams,
    ) -> SegmentResult {
        match self.shell_entry(tri) {
            Some((st, face)) => self.march_state(ray, st, face, t_in, prm),
            None => lost_at(t_in),
        }
    }

    /// Marches one segment that enters element `rec` (packed) through face `entry_face` at
    /// `t_in`, whose vertex ids are `entry_ids` (any rotation or direction); the element is
    /// reconstructed from its compact record and those ids. The caller supplies the ray.
    pub fn march(
        &self,
        ray: &RayFrame,
        rec: u32,
        entry_face: usize,
        entry_ids: &[u32],
        t_in: f64,
        prm: &MarchParams,
    ) -> SegmentResult {
        let (t, i) = unpack(rec);
        match self.reconstruct(t, i as usize, entry_ids) {
            Some(st)
                if entry_face < t.num_faces() && st.find_face(entry_ids) == Some(entry_face) =>
            {
                self.march_state(ray, st, entry_face, t_in, prm)
            }
            _ => lost_at(t_in),
        }
    }

    /// Marches from a known march state entered through `entry_face` ([`NO_FACE`]: from the
    /// ray origin inside it).
    pub fn march_state(
        &self,
        ray: &RayFrame,
        start: ElemState,
        entry_face: usize,
        t_in: f64,
        prm: &MarchParams,
    ) -> SegmentResult {
        // No visitor: `lane_advance_one`, which skips rebuilding each tet of the fast path in
        // VTK order for the visitor (the same results).
        let mut lane = self.lane(ray, start, entry_face, t_in, prm);
        while self.lane_advance_one(&mut lane, prm) {}
        self.lane_result(&lane, prm)
    }

    /// [`MarchCluster::march_state`] calling `visit` with the march state of every element
    /// visited, in order (tests compare the reconstructed ids with the original elements).
    pub fn march_visit(
        &self,
        ray: &RayFrame,
        start: ElemState,
        entry_face: usize,
        t_in: f64,
        prm: &MarchParams,
        mut visit: impl FnMut(&ElemState),
    ) -> SegmentResult {
        let mut lane = self.lane(ray, start, entry_face, t_in, prm);
        while self.lane_step(&mut lane, prm, &mut visit) {}
        self.lane_result(&lane, prm)
    }

    /// A segment's march as a resumable state ([`MarchLane`]): the caller advances several
    /// lanes (rays) in turn, so the dependent loads of one ray's step overlap with another's.
    /// Each lane computes exactly what [`MarchCluster::march_state`] computes.
    pub fn lane(
        &self,
        ray: &RayFrame,
        start: ElemState,
        entry_face: usize,
        t_in: f64,
        prm: &MarchParams,
    ) -> MarchLane {
        let blank = Elem {
            t: ElemType::Tet,
            i: 0,
            n: 0,
            ids: [0; 8],
            p: [[0.0; 3]; 8],
            sv: [0.0; 4],
            has_sv: false,
            tol_abs: 0.0,
        };
        MarchLane {
            ray: *ray,
            st: start,
            entry: entry_face,
            t0: t_in,
            acc: Accum::new(),
            value: 0.0,
            steps: 0,
            lost: false,
            nudges: 0,
            recovered: 0,
            mbox: [FACE_NONE; MAILBOX],
            mbox_t: [0.0; MAILBOX],
            mpos: 0,
            // Tets with a point field: the field is linear in the element, so the march carries
            // the value where the ray crosses the face into the next element (interpolated on
            // that face from the exit triangle's barycentrics) instead of inverse-mapping both
            // chord ends.
            scalars: matches!(prm.mode, Mode::Volume { .. } | Mode::Exact)
                && self.association == Association::Point,
            s_in: None,
            k_next: f64::NAN,
            dt: match prm.mode {
                Mode::Volume { dt } if self.association == Association::Point && dt > 0.0 => dt,
                _ => 0.0,
            },
            table: match (prm.mode, self.sample_table) {
                (Mode::Volume { dt }, Some(t)) => t.matches(&prm.tf, dt / prm.tf.unit_distance),
                _ => false,
            },
            bufs: [blank, blank],
            cur: 0,
            have_prev: false,
            src: [NO_SRC; 4],
            tet_on: false,
            tet: TetWalk {
                q: [[0.0; 4]; 3],
                id: [0; 3],
                e: [0.0; 3],
                i: 0,
            },
            loaded: false,
            fast_steps: 0,
            done: false,
        }
    }

    /// The lane of a segment entering through shell triangle `tri` at `t_in`
    /// ([`MarchCluster::march_shell`] as a lane).
    pub fn lane_shell(
        &self,
        ray: &RayFrame,
        tri: usize,
        t_in: f64,
        prm: &MarchParams,
    ) -> Option<MarchLane> {
        let (st, face) = self.shell_entry(tri)?;
        Some(self.lane(ray, st, face, t_in, prm))
    }

    /// One element of `lane`'s march; `false` once the lane is finished (then
    /// [`MarchCluster::lane_result`] gives its segment result). `visit` sees the march state
    /// of the element about to be crossed (rebuilt in VTK order on the tet fast path, so
    /// [`MarchCluster::lane_advance_one`] is the renderer's cheaper call).
    #[inline(always)]
    pub fn lane_step(
        &self,
        lane: &mut MarchLane,
        prm: &MarchParams,
        visit: &mut impl FnMut(&ElemState),
    ) -> bool {
        self.lane_step_impl::<true>(lane, prm, visit)
    }

    /// [`MarchCluster::lane_step`] with no visitor (the same results).
    #[inline(always)]
    pub fn lane_advance_one(&self, lane: &mut MarchLane, prm: &MarchParams) -> bool {
        self.lane_step_impl::<false>(lane, prm, &mut |_| {})
    }

    #[inline(always)]
    fn lane_step_impl<const VISIT: bool>(
        &self,
        lane: &mut MarchLane,
        prm: &MarchParams,
        visit: &mut impl FnMut(&ElemState),
    ) -> bool {
        if lane.done {
            return false;
        }
        if lane.steps >= prm.max_steps {
            lane.lost = true;
            lane.done = true;
            return false;
        }
        lane.steps += 1;
        if VISIT && lane.tet_on {
            if let Some((_, entry, st)) = self.tet_export(lane) {
                lane.st = st;
                lane.entry = entry;
            }
        }
        visit(&lane.st);
        if lane.tet_on {
            if let Some(go) = self.tet_step(lane, prm) {
                return go;
            }
            // Not for the fast path: the general path takes this element over.
            if !self.tet_handover(lane) {
                return false;
            }
        }
        self.general_step(lane, prm)
    }

    /// One element of the general path (every type; the tet fast path's fallback). Out of
    /// line: it runs for a few per cent of the steps, and keeping it out of the walk's loop
    /// keeps that loop small.
    #[inline(never)]
    fn general_step(&self, lane: &mut MarchLane, prm: &MarchParams) -> bool {
        let ray = &lane.ray;
        let (b0, b1) = lane.bufs.split_at_mut(1);
        let (e, p) = if lane.cur == 0 {
            (&mut b0[0], &b1[0])
        } else {
            (&mut b1[0], &b0[0])
        };
        if lane.loaded {
            // Already in place (handed over by the tet fast path).
            lane.loaded = false;
        } else if lane.have_prev {
            self.load_after(ray, &lane.st, p, e, lane.scalars, lane.src);
        } else {
            *e = self.load_sv(ray, &lane.st, lane.scalars);
        }
        let e = &*e;
        let t0 = lane.t0;
        // Mailbox: an element revisited within the last MAILBOX steps with no progress along
        // the ray since (a cycle from inconsistent winding or round-off nudges) is treated as
        // lost here and recovered. A revisit with progress (a warped quad face left through its
        // other half) is a real one.
        let rec = lane.st.rec;
        let mut cycle = false;
        for k in 0..MAILBOX {
            cycle |= (lane.mbox[k] == rec) & (t0 <= lane.mbox_t[k]);
        }
        lane.mbox[lane.mpos] = rec;
        lane.mbox_t[lane.mpos] = t0;
        lane.mpos = (lane.mpos + 1) % MAILBOX;
        let hit = if cycle {
            None
        } else {
            self.exit_face_hit(e, lane.entry, t0, false)
        };
        let Some(hit) = hit else {
            // No exit at all: go on in a neighbour (two rings) that the ray crosses at t0.
            if let Some((st, en)) = self.recover(ray, e, t0, &lane.mbox) {
                lane.recovered += 1;
                lane.st = st;
                lane.entry = en;
                lane.have_prev = false;
                return true;
            }
            lane.lost = true;
            lane.done = true;
            return false;
        };
        lane.nudges += hit.nudge as u32;
        let (f, t1) = (hit.f, hit.t.max(t0));
        let ends = if lane.scalars && e.t == ElemType::Tet {
            let sa = match lane.s_in {
                Some(s) => s,
                None => self.scalar_at_point(e, ray.at(t0)),
            };
            let sb = match self.scalar_on_exit(e, &hit) {
                Some(s) => s,
                None => self.scalar_at_point(e, ray.at(t1)),
            };
            Some((sa, sb))
        } else {
            None
        };
        lane.s_in = ends.map(|x| x.1);
        self.integrate(
            ray,
            e,
            t0,
            t1,
            ends,
            prm,
            &mut lane.acc,
            &mut lane.value,
            &mut lane.k_next,
            lane.table,
        );
        lane.t0 = t1;
        if lane.acc.opacity() >= prm.early_termination {
            lane.done = true;
            return false;
        }
        self.lane_advance(lane, f)
    }

    /// One tet of a `volume` march with a point field, from the lane's [`TetWalk`] state: the
    /// bulk of every march. The tet's fourth vertex from its XOR record, three edge functions
    /// (the new vertex against the entry face's three), the exit face from their signs, the
    /// exit t and field value from the exit face's barycentrics, the samples, and the step to
    /// the neighbour across the exit face (looked up by the rank of the vertex it leaves
    /// behind, with the order tag). The decisions are the general path's (`exit_tet`'s
    /// one-face case: the same edge functions, exactly negated where the vertex order
    /// differs); the exit t and field value are the same weighted sums taken in another order
    /// (within a few ulps, `tests/fast_path.rs`). `None` before any state has changed when the
    /// general path must decide (a zero edge function — the tie rule —, no single exit face, an
    /// inverted tet, a mailbox cycle, a grazing exit, no field value carried in); the march
    /// then goes on in the general path from the same element ([`MarchCluster::tet_export`]).
    // `!(x > y)` on purpose: NaN goes to the general path.
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    #[inline(always)]
    fn tet_step(&self, lane: &mut MarchLane, prm: &MarchParams) -> Option<bool> {
        let i = lane.tet.i as usize;
        let vx = self.compact.tets.get(i)?.vx;
        let order = *self.compact.order[0].get(i)? as usize;
        let [a, b, c] = lane.tet.id;
        let d = vx ^ a ^ b ^ c;
        let pw = *self.positions.get(d as usize)?;
        let sd = *self.scalar.get(d as usize)?;
        let row = *TET_WALK_ROW.get(order)?;
        let gt = |x: u32, y: u32| (x > y) as u32;
        let (ab, ac, ad) = (gt(a, b), gt(a, c), gt(a, d));
        let (bc, bd, cd) = (gt(b, c), gt(b, d), gt(c, d));
        // The slot order (a, b, c, d) is an even permutation of the VTK order exactly when
        // the tet is positively oriented as the ray sees it (the general path's exit faces are
        // then this walk's). Odd — an inverted tet — goes to the general path, as do repeated
        // ids (a corrupt record).
        if (ab ^ ac ^ ad ^ bc ^ bd ^ cd ^ row) & 1 != 0 || (d == a) | (d == b) | (d == c) {
            return None;
        }
        let rec = (i as u32) << 2;
        let t0 = lane.t0;
        let mut cycle = false;
        for k in 0..MAILBOX {
            cycle |= (lane.mbox[k] == rec) & (t0 <= lane.mbox_t[k]);
        }
        let sa = lane.s_in?;
        if cycle {
            return None;
        }
        let pd = lane.ray.project(pw);
        // E(q_j, d) = q_j.x·d.y − q_j.y·d.x: bitwise the general path's E of that edge, or
        // its exact negation.
        let q = &lane.tet.q;
        let ed = |j: usize| q[j][0] * pd[1] - q[j][1] * pd[0];
        let (c0, c1, c2) = (ed(0), ed(1), ed(2));
        let nz = |x: f64| (x > 0.0) | (x < 0.0);
        if !(nz(c0) & nz(c1) & nz(c2) & pd[2].is_finite()) {
            return None;
        }
        let (p0, p1, p2) = (c0 > 0.0, c1 > 0.0, c2 > 0.0);
        // The exit face (q0, q1, d), (d, q1, q2) or (q0, d, q2) contains the ray's point when
        // its edge functions are > 0; given the entry face's, at most one does. `s` is the slot
        // d takes, `ne` the exit face's edge functions in slot order, `r` the rank of the
        // vertex left behind among the four.
        let e = lane.tet.e;
        // Branch-free: which face it is varies from step to step at random (a branch on it is
        // mispredicted about once per step). Selections are sums of products with 0.0 / 1.0
        // (exact: every operand is finite and the unselected products are ±0), which the
        // compiler cannot turn back into branches.
        let (m2, m0, m1) = (!p0 & p1, !p1 & p2, p0 & !p2);
        if (m0 as u32 + m1 as u32 + m2 as u32) != 1 {
            return None;
        }
        let (f2, f0, f1) = (m2 as u8 as f64, m0 as u8 as f64, m1 as u8 as f64);
        let s = 2 * m2 as usize + m1 as usize;
        let ne = [
            f2 * e[0] - f0 * c1 + f1 * c0,
            f2 * c1 + f0 * e[1] - f1 * c2,
            -(f2 * c0) + f0 * c2 + f1 * e[2],
        ];
        let r = m2 as u32 * (2 + cd - ac - bc)
            + m0 as u32 * (ab + ac + ad)
            + m1 as u32 * (1 + bc + bd - ab);
        // Barycentric weight of slot j: the edge function of the opposite edge.
        let wt = [ne[1], ne[2], ne[0]];
        let ws = wt[0] + wt[1] + wt[2];
        if !(ws > 0.0) {
            return None;
        }
        // Committed: from here on this is the element's march. Slot s takes the new vertex
        // (the exit face is the next tet's entry face, still counter-clockwise).
        let q = lane.tet.q;
        // Slot j's z and field value after the replacement (the same sums of products).
        let fs = [f0, f1, f2];
        let pick = |j: usize, k: usize| (1.0 - fs[j]) * q[j][k] + fs[j] * [pd[2], sd][k - 2];
        let (za, zb, zc) = (pick(0, 2), pick(1, 2), pick(2, 2));
        let (sa0, sb0, sc0) = (pick(0, 3), pick(1, 3), pick(2, 3));
        let q_old = q[s];
        lane.tet.q[s] = [pd[0], pd[1], pd[2], sd];
        lane.tet.id[s] = d;
        lane.tet.e = ne;
        // `f64::min`/`max` for finite z (a NaN quotient yields the bound, as `max` does).
        let (mn, mx) = (
            |a: f64, b: f64| if a < b { a } else { b },
            |a: f64, b: f64| {
                if a > b {
                    a
                } else {
                    b
                }
            },
        );
        let t = mn(
            mx(
                (wt[0] * za + wt[1] * zb + wt[2] * zc) / ws,
                mn(mn(za, zb), zc),
            ),
            mx(mx(za, zb), zc),
        );
        let sb = (wt[0] * sa0 + wt[1] * sb0 + wt[2] * sc0) / ws;
        lane.fast_steps += 1;
        lane.mbox[lane.mpos] = rec;
        lane.mbox_t[lane.mpos] = t0;
        lane.mpos = (lane.mpos + 1) % MAILBOX;
        let tol = 1e-12 * (t0.abs() + 1.0) + lane.ray.tol_abs;
        lane.nudges += !(t >= t0 - tol) as u32;
        let t1 = t.max(t0);
        lane.s_in = Some(sb);
        sample_linear(
            lane.dt,
            t0,
            t1,
            sa,
            sb,
            prm,
            &mut lane.acc,
            &mut lane.k_next,
            self.sample_table.filter(|_| lane.table),
        );
        lane.t0 = t1;
        if lane.acc.opacity() >= prm.early_termination {
            lane.done = true;
            return Some(false);
        }
        // The neighbour across the exit face: the face opposite the vertex left behind.
        let f = row_face(row, r as usize);
        let nb = self.conn.neighbors[self.conn.base[0] + i * 4 + f];
        if nb == FACE_NONE {
            lane.done = true;
            return Some(false);
        }
        if nb & 3 != ElemType::Tet as u32 {
            // Into another type: the general path from here, with this tet (as it was, the
            // left-behind vertex in slot s, d fourth) as its element.
            let mut w = lane.tet;
            w.q[s] = q_old;
            w.id[s] = [a, b, c][s];
            lane.bufs[lane.cur] = self.tet_vtk(&w, d, pd, sd, order).elem(lane.ray.tol_abs);
            lane.tet_on = false;
            return Some(self.lane_advance(lane, f));
        }
        let ni = (nb >> 2) as usize;
        // Its record and neighbour row: the next step starts with the one and ends with the
        // other.
        if let Some(r) = self.compact.tets.get(ni) {
            prefetch(r);
        }
        if let Some(r) = self.conn.neighbors.get(self.conn.base[0] + ni * 4) {
            prefetch(r);
        }
        lane.tet.i = ni as u32;
        Some(true)
    }

    /// Tet `w.i` of a walk in VTK order, with its fourth vertex `d` (projected `pd`, field
    /// value `sd`) and order tag `order` (< 24).
    #[inline(always)]
    fn tet_vtk(&self, w: &TetWalk, d: u32, pd: [f64; 3], sd: f64, order: usize) -> TetFast {
        let ids = [w.id[0], w.id[1], w.id[2], d];
        let qs = [w.q[0], w.q[1], w.q[2], [pd[0], pd[1], pd[2], sd]];
        let rank = |k: usize| (0..4).filter(|&j| ids[j] < ids[k]).count() as u8;
        let r = [rank(0), rank(1), rank(2), rank(3)];
        let perm = shellmarch_compact::TET_PERMS[order];
        let mut out = TetFast {
            q: [[0.0; 4]; 4],
            ids: [0; 4],
            i: w.i,
        };
        for k in 0..4 {
            // VTK slot k holds the id of rank perm[k].
            let j = (0..4).find(|&j| r[j] == perm[k]).unwrap_or(k);
            out.q[k] = qs[j];
            out.ids[k] = ids[j];
        }
        out
    }

    /// The walk's current tet as the general path's element, entry face and march state
    /// (`None`: its record does not give four distinct valid vertices).
    fn tet_export(&self, lane: &MarchLane) -> Option<(Elem, usize, ElemState)> {
        let w = &lane.tet;
        let i = w.i as usize;
        let vx = self.compact.tets.get(i)?.vx;
        let order = *self.compact.order[0].get(i)? as usize;
        let d = vx ^ w.id[0] ^ w.id[1] ^ w.id[2];
        if order >= 24 || w.id.contains(&d) {
            return None;
        }
        let pd = lane.ray.project(*self.positions.get(d as usize)?);
        let sd = *self.scalar.get(d as usize)?;
        let tf = self.tet_vtk(w, d, pd, sd, order);
        let rd = w.id.iter().filter(|&&x| x < d).count();
        let entry = tet_face_opp_rank(order, rd);
        let mut ids = [0; 8];
        ids[..4].copy_from_slice(&tf.ids);
        Some((
            tf.elem(lane.ray.tol_abs),
            entry,
            ElemState {
                rec: (i as u32) << 2,
                ids,
            },
        ))
    }

    /// Hands the walk's current tet to the general path (`false`: it cannot be rebuilt; the
    /// lane is lost).
    fn tet_handover(&self, lane: &mut MarchLane) -> bool {
        lane.tet_on = false;
        match self.tet_export(lane) {
            Some((e, entry, st)) => {
                lane.bufs[lane.cur] = e;
                lane.entry = entry;
                lane.st = st;
                lane.loaded = true;
                true
            }
            None => {
                lane.lost = true;
                lane.done = true;
                false
            }
        }
    }

    /// The end of a lane step: on to the neighbour across face `f` of the current element.
    #[inline(always)]
    fn lane_advance(&self, lane: &mut MarchLane, f: usize) -> bool {
        let e = &lane.bufs[lane.cur];
        match self.step_src(e, f) {
            Ok(Some((next, nf, src))) => {
                if lane.dt > 0.0 && src[0] != NO_SRC && nf < 4 {
                    // A tet next, in `volume` mode with a point field: the fast path's state,
                    // its entry face counter-clockwise as the ray sees it.
                    let tri = TET_TRI[nf];
                    let mut q = [[0.0; 4]; 3];
                    let mut id = [0; 3];
                    for (j, &k) in tri.iter().enumerate() {
                        let vid = next.ids[k];
                        let sj = src[k] as usize & 7;
                        let pk = if src[k] == FRESH {
                            lane.ray.project(self.positions[vid as usize])
                        } else {
                            e.p[sj]
                        };
                        let sk = if src[k] != FRESH && e.has_sv {
                            e.sv[sj & 3]
                        } else {
                            self.scalar[vid as usize]
                        };
                        q[j] = [pk[0], pk[1], pk[2], sk];
                        id[j] = vid;
                    }
                    let ed = |a: [f64; 4], b: [f64; 4]| a[0] * b[1] - a[1] * b[0];
                    let ev = [ed(q[0], q[1]), ed(q[1], q[2]), ed(q[2], q[0])];
                    let finite = q.iter().all(|x| x[2].is_finite());
                    let walk = if !finite {
                        None
                    } else if ev.iter().all(|&x| x > 0.0) {
                        Some(TetWalk {
                            q,
                            id,
                            e: ev,
                            i: next.rec >> 2,
                        })
                    } else if ev.iter().all(|&x| x < 0.0) {
                        // Clockwise: slots 1 and 2 swapped; E(a, b) = −E(b, a) exactly.
                        Some(TetWalk {
                            q: [q[0], q[2], q[1]],
                            id: [id[0], id[2], id[1]],
                            e: [-ev[2], -ev[1], -ev[0]],
                            i: next.rec >> 2,
                        })
                    } else {
                        // On an edge or a vertex of the entry face: the general path.
                        None
                    };
                    if let Some(w) = walk {
                        lane.tet = w;
                        lane.tet_on = true;
                    }
                }
                lane.st = next;
                lane.entry = nf;
                lane.src = src;
                lane.cur ^= 1;
                lane.have_prev = true;
                true
            }
            Ok(None) => {
                lane.done = true;
                false
            }
            Err(()) => {
                lane.lost = true;
                lane.done = true;
                false
            }
        }
    }

    /// Lost-ray recovery: `e` has no exit for the ray at `t0` (or was revisited without
    /// progress). Among its face neighbours, then theirs (two rings), skipping `avoid` (the
    /// mailbox: recently visited elements), the first that the ray crosses at `t0`
    /// ([`MarchCluster::crosses_at`]), with the face it enters through.
    #[cold]
    #[inline(never)]
    fn recover(
        &self,
        ray: &RayFrame,
        e: &Elem,
        t0: f64,
        avoid: &[u32],
    ) -> Option<(ElemState, usize)> {
        let here = pack(e.t, e.i as u32);
        let nf = e.t.num_faces();
        let mut ring1: [Option<ElemState>; 6] = [None; 6];
        for (f, r) in ring1.iter_mut().enumerate().take(nf) {
            let Ok(Some((n1, _))) = self.step(e, f) else {
                continue;
            };
            *r = Some(n1);
            if n1.rec == here || avoid.contains(&n1.rec) {
                continue;
            }
            let e1 = self.load(ray, &n1);
            if let Some(en) = self.crosses_at(&e1, t0) {
                return Some((n1, en));
            }
        }
        for n1 in ring1.iter().flatten() {
            let e1 = self.load(ray, n1);
            for f in 0..e1.t.num_faces() {
                let Ok(Some((n2, _))) = self.step(&e1, f) else {
                    continue;
                };
                if n2.rec == here || avoid.contains(&n2.rec) {
                    continue;
                }
                let e2 = self.load(ray, &n2);
                if let Some(en) = self.crosses_at(&e2, t0) {
                    return Some((n2, en));
                }
            }
        }
        None
    }

    /// Does the ray cross `e` at `t0`: an entry face by the exact test (reversed triangles) at
    /// or before `t0` (within slack), and an exit by the exact test at or after `t0 − tol`
    /// (no nudges)? Returns the entry face (the latest one).
    fn crosses_at(&self, e: &Elem, t0: f64) -> Option<usize> {
        let tol = 1e-12 * (t0.abs() + 1.0) + e.tol_abs;
        let t_max = t0 + 64.0 * tol;
        let mut best: Option<(usize, f64)> = None;
        for (f, fv) in e.t.faces().iter().enumerate() {
            let mut consider = |tri: [usize; 3]| {
                // Reversed: passes the exit test where the ray comes in.
                if let Some((t, _, _)) = self.exit_tri(e, tri[0], tri[2], tri[1]) {
                    if t <= t_max && best.is_none_or(|b| t > b.1) {
                        best = Some((f, t));
                    }
                }
            };
            if fv.len() == 3 {
                consider([fv[0] as usize, fv[1] as usize, fv[2] as usize]);
            } else {
                let slots = [
                    fv[0] as usize,
                    fv[1] as usize,
                    fv[2] as usize,
                    fv[3] as usize,
                ];
                for tri in split_slots(slots, &e.ids, self.global_ids) {
                    consider(tri);
                }
            }
        }
        let (en, _) = best?;
        self.exit_face_hit(e, en, t0, true)?;
        Some(en)
    }

    /// The segment result of a finished lane.
    pub fn lane_result(&self, lane: &MarchLane, prm: &MarchParams) -> SegmentResult {
        let v = lane.value;
        let rgba = match prm.mode {
            Mode::PathLength | Mode::ElementCount => [v, v, v, 0.0],
            _ => lane.acc.rgba(),
        };
        SegmentResult {
            rgba,
            t_out: lane.t0,
            steps: lane.steps,
            lost: lane.lost,
            nudges: lane.nudges,
            recovered: lane.recovered,
        }
    }

    /// The point field at world point `q` in `e` (inverse map of its own type).
    fn scalar_at_point(&self, e: &Elem, q: [f64; 3]) -> f64 {
        let mut pw = [[0.0; 3]; 8];
        for k in 0..e.n {
            pw[k] = self.positions[e.ids[k] as usize];
        }
        self.scalar_at(e, q, &pw[..e.n])
    }

    /// Integrates `e` over [t0, t1]. `ends`: the point field at t0 and t1 where it is linear
    /// along the chord (tets), so no inverse map is needed.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    fn integrate(
        &self,
        ray: &RayFrame,
        e: &Elem,
        t0: f64,
        t1: f64,
        ends: Option<(f64, f64)>,
        prm: &MarchParams,
        acc: &mut Accum,
        value: &mut f64,
        k_next: &mut f64,
        table: bool,
    ) {
        let table = self.sample_table.filter(|_| table);
        let n = e.n;
        let gather = || {
            let mut pw = [[0.0; 3]; 8];
            for k in 0..n {
                pw[k] = self.positions[e.ids[k] as usize];
            }
            pw
        };
        match prm.mode {
            Mode::ElementCount => *value += 1.0,
            Mode::PathLength => *value += t1 - t0,
            Mode::Volume { dt } => {
                // Samples with t0 <= k·dt < t1 belong to this element; k = 1, 2, … (none at the
                // eye). The first element of a segment finds its k by `ceil`; each later one
                // starts where the one before stopped (its t0 is that element's t1), so every
                // sample of the segment is taken exactly once.
                let mut k = if k_next.is_nan() {
                    ceil_exact(t0 / dt).max(1.0)
                } else {
                    *k_next
                };
                if k * dt >= t1 {
                    *k_next = k;
                    return;
                }
                let alpha_exp = dt / prm.tf.unit_distance;
                // In a tet a point field is linear, so along the chord it is linear in t
                // between the values at the chord's ends (`ends`).
                let pw = if ends.is_none() {
                    gather()
                } else {
                    [[0.0; 3]; 8]
                };
                while k * dt < t1 {
                    let ts = k * dt;
                    let s = match ends {
                        Some((sa, sb)) => {
                            if t1 > t0 {
                                sa + (sb - sa) * ((ts - t0) / (t1 - t0))
                            } else {
                                sa
                            }
                        }
                        None => self.scalar_at(e, ray.at(ts), &pw[..n]),
                    };
                    k += 1.0;
                    if sample_add(&prm.tf, alpha_exp, s, table, acc)
                        && acc.opacity() >= prm.early_termination
                    {
                        *k_next = k;
                        return;
                    }
                }
                *k_next = k;
            }
            Mode::Exact => {
                // Tets: s is linear along the chord. Other types: the chord is cut into 4 pieces
                // with s linear on each between isoparametric values (documented approximation).
                if let Some((sa, sb)) = ends {
                    exact_linear(&prm.tf, sa, sb, t1 - t0, acc);
                    return;
                }
                let pw = gather();
                let pieces = if e.t == ElemType::Tet || self.association == Association::Cell {
                    1
                } else {
                    4
                };
                let mut ta = t0;
                let mut sa = self.scalar_at(e, ray.at(t0), &pw[..n]);
                for k in 1..=pieces {
                    let tb = t0 + (t1 - t0) * k as f64 / pieces as f64;
                    let sb = self.scalar_at(e, ray.at(tb), &pw[..n]);
                    exact_linear(&prm.tf, sa, sb, tb - ta, acc);
                    ta = tb;
                    sa = sb;
                }
            }
        }
    }
}

/// `volume` samples k·dt in [t0, t1) of a chord along which the field is linear from `sa` to
/// `sb` (a tet with a point field): what [`MarchCluster::integrate`] does with `ends`, bitwise.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn sample_linear(
    dt: f64,
    t0: f64,
    t1: f64,
    sa: f64,
    sb: f64,
    prm: &MarchParams,
    acc: &mut Accum,
    k_next: &mut f64,
    table: Option<&SampleTable>,
) {
    let k = if k_next.is_nan() {
        ceil_exact(t0 / dt).max(1.0)
    } else {
        *k_next
    };
    if k * dt >= t1 {
        *k_next = k;
        return;
    }
    sample_linear_slow(dt, t0, t1, sa, sb, prm, acc, k_next, k, table);
}

/// The sampling loop of [`sample_linear`] (out of line: most elements hold no sample).
#[allow(clippy::too_many_arguments)]
#[inline(never)]
fn sample_linear_slow(
    dt: f64,
    t0: f64,
    t1: f64,
    sa: f64,
    sb: f64,
    prm: &MarchParams,
    acc: &mut Accum,
    k_next: &mut f64,
    mut k: f64,
    table: Option<&SampleTable>,
) {
    let alpha_exp = dt / prm.tf.unit_distance;
    while k * dt < t1 {
        let ts = k * dt;
        let s = if t1 > t0 {
            sa + (sb - sa) * ((ts - t0) / (t1 - t0))
        } else {
            sa
        };
        k += 1.0;
        if sample_add(&prm.tf, alpha_exp, s, table, acc) && acc.opacity() >= prm.early_termination {
            *k_next = k;
            return;
        }
    }
    *k_next = k;
}

/// One `volume` sample of scalar `s` added to `acc` (exactly, or from `table`); whether it
/// was visible.
#[inline(always)]
fn sample_add(
    tf: &TransferFunction,
    alpha_exp: f64,
    s: f64,
    table: Option<&SampleTable>,
    acc: &mut Accum,
) -> bool {
    match table {
        Some(t) => {
            let (c, alpha) = t.sample(tf, alpha_exp, s);
            if alpha > 0.0 {
                acc.add(c, alpha);
            }
            alpha > 0.0
        }
        None => {
            let (c, a) = tf.eval(s);
            if a > 0.0 {
                acc.add(c, 1.0 - (1.0 - a).powf(alpha_exp));
            }
            a > 0.0
        }
    }
}

/// A tet's faces as slot triangles (`ElemType::Tet.faces()`, counter-clockwise from outside).
const TET_TRI: [[usize; 3]; 4] = [[0, 1, 3], [1, 2, 3], [2, 0, 3], [0, 2, 1]];
/// Their barycentric weights (E(b,c), E(c,a), E(a,b)) as indices into
/// `[e01, e02, e03, e12, e13, e23, −e01, …, −e23]` ([`MarchCluster::exit_tet`]).
const TET_W: [[u8; 3]; 4] = [[4, 8, 0], [5, 10, 3], [2, 11, 7], [9, 6, 1]];

/// Per tet order tag p (`shellmarch_compact::TET_PERMS[p]`: VTK slot k holds the id of rank
/// `PERM[p][k]` among the four), packed for the walk ([`MarchCluster::tet_step`]): bit 0 the
/// permutation's parity; bits `8r + 4 ..= 8r + 5` the face opposite the vertex of rank r
/// (VTK: face 1 is opposite v0, face 2 opposite v1, face 0 opposite v2, face 3 opposite v3).
const TET_WALK_ROW: [u32; 24] = {
    const OPP: [u32; 4] = [1, 2, 0, 3];
    let mut out = [0u32; 24];
    let mut p = 0;
    while p < 24 {
        let m = shellmarch_compact::TET_PERMS[p];
        let mut row = 0u32;
        let mut inv = 0u32;
        let mut k = 0;
        while k < 4 {
            row |= OPP[k] << (8 * m[k] as u32 + 4);
            let mut j = k + 1;
            while j < 4 {
                inv += (m[k] > m[j]) as u32;
                j += 1;
            }
            k += 1;
        }
        out[p] = row | (inv & 1);
        p += 1;
    }
    out
};

/// The face of tet order tag `order` opposite its vertex of rank `r` ([`TET_WALK_ROW`]).
#[inline]
fn tet_face_opp_rank(order: usize, r: usize) -> usize {
    row_face(TET_WALK_ROW[order], r)
}

/// The face opposite the vertex of rank `r`, from a [`TET_WALK_ROW`] entry.
#[inline(always)]
fn row_face(row: u32, r: usize) -> usize {
    (row >> (8 * r + 4)) as usize & 3
}

/// An exit triangle's t from its positive weights, clamped to its depth range: bitwise what
/// [`MarchCluster::exit_tri`] computes.
#[inline(always)]
fn tet_face_t(p: &[[f64; 3]; 8], tri: [usize; 3], w: [f64; 3], ws: f64) -> f64 {
    let (za, zb, zc) = (p[tri[0] & 7][2], p[tri[1] & 7][2], p[tri[2] & 7][2]);
    ((w[0] * za + w[1] * zb + w[2] * zc) / ws)
        .max(za.min(zb).min(zc))
        .min(za.max(zb).max(zc))
}

fn lost_at(t: f64) -> SegmentResult {
    SegmentResult {
        rgba: [0.0; 4],
        t_out: t,
        steps: 0,
        lost: true,
        nudges: 0,
        recovered: 0,
    }
}

/// Is the ray (the ray-centric z axis) on the positive (left) side of the directed edge a→b of
/// projected points? `E(a, b) = a.x·b.y − a.y·b.x`, exactly antisymmetric in floating point.
/// An exact zero (ray through the edge or a vertex) is decided by symbolic perturbation: the ray
/// is moved by (ε, ε²) across itself, the same for every edge of every element, so the decision
/// stays antisymmetric and consistent around vertices too (simulation of simplicity). Only an
/// edge seen end-on (a = b in projection) falls back to the global ids.
#[inline]
pub fn edge_pos(a: [f64; 3], b: [f64; 3], ga: u64, gb: u64) -> bool {
    let e = a[0] * b[1] - a[1] * b[0];
    if e != 0.0 {
        return e > 0.0;
    }
    // E at origin (ε, ε²) = E − ε (b.y − a.y) + ε² (b.x − a.x).
    let dy = b[1] - a[1];
    if dy != 0.0 {
        return dy < 0.0;
    }
    let dx = b[0] - a[0];
    if dx != 0.0 {
        return dx > 0.0;
    }
    ga < gb
}

/// How a ray crosses a triangle that is counter-clockwise seen from outside.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Crossing {
    /// The outward normal points along the ray: the ray leaves here.
    Exit,
    /// The ray comes in here.
    Entry,
}

/// The crossing of `ray` with triangle (a, b, c) (world positions, counter-clockwise seen from
/// outside; global ids for ties), with the marcher's exact edge rule, so shell traversal and
/// marching agree on every ray through an edge or a vertex. Returns t and the kind.
#[inline]
pub fn crossing(ray: &RayFrame, p: [[f64; 3]; 3], g: [u64; 3]) -> Option<(f64, Crossing)> {
    let (a, b, c) = (ray.project(p[0]), ray.project(p[1]), ray.project(p[2]));
    let kind = if edge_pos(a, b, g[0], g[1])
        && edge_pos(b, c, g[1], g[2])
        && edge_pos(c, a, g[2], g[0])
    {
        Crossing::Exit
    } else if edge_pos(b, a, g[1], g[0]) && edge_pos(c, b, g[2], g[1]) && edge_pos(a, c, g[0], g[2])
    {
        Crossing::Entry
    } else {
        return None;
    };
    let ed = |x: [f64; 3], y: [f64; 3]| x[0] * y[1] - x[1] * y[0];
    let (wa, wb, wc) = (ed(b, c), ed(c, a), ed(a, b));
    let s = wa + wb + wc;
    let t = if s != 0.0 {
        (wa * a[2] + wb * b[2] + wc * c[2]) / s
    } else {
        a[2].min(b[2]).min(c[2])
    };
    Some((t, kind))
}

/// `x.ceil()` without a libm call (the baseline x86-64 target has no rounding instruction):
/// exact for |x| < 2^52, where truncation to an integer is exact; other values go to `ceil`.
#[inline]
fn ceil_exact(x: f64) -> f64 {
    if x.abs() < 4.0e15 {
        let i = x as i64 as f64;
        if i < x {
            i + 1.0
        } else if i == 0.0 {
            // ceil(-0.5) is -0.0: keep the sign of zero as `ceil` does.
            i.copysign(x)
        } else {
            i
        }
    } else {
        x.ceil()
    }
}

/// `shellmarch_compact::reconstruct_tet` for a tet record `vx` entered through face `f`, with a
/// sorting network instead of a slice sort (the march's hottest reconstruction).
#[inline]
fn tet_ids(vx: u32, order: u8, f: [u32; 3]) -> Option<[u32; 4]> {
    let [a, b, c] = f;
    let d = vx ^ a ^ b ^ c;
    if (a == b) | (a == c) | (a == d) | (b == c) | (b == d) | (c == d) {
        return None;
    }
    let p = shellmarch_compact::TET_PERMS.get(order as usize)?;
    let mut s = [a, b, c, d];
    // Compare-exchange by min/max: no data-dependent branches.
    let mut cs = |i: usize, j: usize| {
        let (x, y) = (s[i], s[j]);
        s[i] = x.min(y);
        s[j] = x.max(y);
    };
    cs(0, 1);
    cs(2, 3);
    cs(0, 2);
    cs(1, 3);
    cs(1, 2);
    Some([
        s[p[0] as usize],
        s[p[1] as usize],
        s[p[2] as usize],
        s[p[3] as usize],
    ])
}

/// Asks for the cache line of `x` ahead of its use (a hint; no effect on results).
#[inline(always)]
fn prefetch<T>(x: &T) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: a prefetch never faults and reads nothing architecturally.
    unsafe {
        core::arch::x86_64::_mm_prefetch::<{ core::arch::x86_64::_MM_HINT_T0 }>(
            x as *const T as *const i8,
        );
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = x;
}

/// Source tag of the vertex of a tet neighbour that is not on the shared face ([`tet_ids_src`]).
const FRESH: u8 = 8;
/// No source map (the neighbour is not a tet).
const NO_SRC: u8 = 0xff;

/// [`tet_ids`] with, per slot, where its id comes from: the entry face's ids `f` come with the
/// slots `fs` they hold in the element before, the fourth id with [`FRESH`]. Returns the ids in
/// VTK order and the source of each slot. No sort: each id's rank among the four (six
/// comparisons; the ids are distinct) says which slot the order tag's permutation puts it in;
/// the slots are filled by selects on `id << 8 | tag` keys (a scatter through memory stalls the
/// reload of the four slots as one vector).
#[inline(always)]
fn tet_ids_src(vx: u32, order: u8, f: [u32; 3], fs: [u8; 3]) -> Option<([u32; 4], [u8; 4])> {
    let [a, b, c] = f;
    let d = vx ^ a ^ b ^ c;
    if (a == b) | (a == c) | (a == d) | (b == c) | (b == d) | (c == d) || order >= 24 {
        return None;
    }
    let (ab, ac, ad) = ((a > b) as u8, (a > c) as u8, (a > d) as u8);
    let (bc, bd, cd) = ((b > c) as u8, (b > d) as u8, (c > d) as u8);
    let ra = ab + ac + ad;
    let rb = (1 - ab) + bc + bd;
    let rc = (1 - ac) + (1 - bc) + cd;
    let perm = shellmarch_compact::TET_PERMS[order as usize];
    let key = |id: u32, tag: u8| (id as u64) << 8 | tag as u64;
    let (ka, kb, kc, kd) = (key(a, fs[0]), key(b, fs[1]), key(c, fs[2]), key(d, FRESH));
    let pick = |r: u8| {
        let mut x = kd;
        x = if ra == r { ka } else { x };
        x = if rb == r { kb } else { x };
        if rc == r {
            kc
        } else {
            x
        }
    };
    let k4 = [pick(perm[0]), pick(perm[1]), pick(perm[2]), pick(perm[3])];
    Some((k4.map(|x| (x >> 8) as u32), k4.map(|x| x as u8)))
}

/// Splits a quad face given by element slots with the shared diagonal rule, in slot space.
#[inline]
fn split_slots(s: [usize; 4], ids: &[u32; 8], gid: &[u64]) -> [[usize; 3]; 2] {
    let q = [ids[s[0]], ids[s[1]], ids[s[2]], ids[s[3]]];
    let tris = split_quad(q, gid);
    let slot = |v: u32| {
        s[q.iter()
            .position(|&x| x == v)
            .expect("split_quad returns the quad's vertices")]
    };
    [
        [slot(tris[0][0]), slot(tris[0][1]), slot(tris[0][2])],
        [slot(tris[1][0]), slot(tris[1][1]), slot(tris[1][2])],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn const_tf(c: [f64; 3], a: f64) -> TransferFunction {
        TransferFunction {
            range: [0.0, 1.0],
            points: vec![[0.0, c[0], c[1], c[2], a], [1.0, c[0], c[1], c[2], a]],
            unit_distance: 1.0,
        }
    }

    #[test]
    fn exact_constant_opacity_matches_beer_lambert() {
        let tf = const_tf([1.0, 0.5, 0.25], 0.3);
        for len in [0.1, 1.0, 2.5] {
            let mut acc = Accum::new();
            exact_linear(&tf, 0.2, 0.7, len, &mut acc);
            let alpha = 1.0 - (1.0f64 - 0.3).powf(len);
            assert!(
                (acc.opacity() - alpha).abs() < 1e-12,
                "{} vs {alpha}",
                acc.opacity()
            );
            // Constant colour: premultiplied colour = c · alpha.
            assert!(
                (acc.rgb[1] - 0.5 * alpha).abs() < 1e-9,
                "{} vs {}",
                acc.rgb[1],
                0.5 * alpha
            );
        }
    }

    #[test]
    fn exact_ramp_matches_dense_midpoint_sampling() {
        let tf = TransferFunction {
            range: [0.0, 1.0],
            points: vec![
                [0.0, 0.0, 0.0, 1.0, 0.0],
                [0.4, 0.0, 1.0, 0.0, 0.6],
                [1.0, 1.0, 0.0, 0.0, 0.1],
            ],
            unit_distance: 0.5,
        };
        let (s0, s1, len) = (-0.1, 1.2, 1.7);
        let mut ex = Accum::new();
        exact_linear(&tf, s0, s1, len, &mut ex);
        // Independent reference: 200 000 midpoint slabs.
        let n = 200_000;
        let dt = len / n as f64;
        let mut r = Accum::new();
        for k in 0..n {
            let f = (k as f64 + 0.5) / n as f64;
            let (c, a) = tf.eval(s0 + (s1 - s0) * f);
            r.add(c, 1.0 - (1.0 - a).powf(dt / tf.unit_distance));
        }
        for m in 0..3 {
            assert!(
                (ex.rgb[m] - r.rgb[m]).abs() < 1e-6,
                "channel {m}: {} vs {}",
                ex.rgb[m],
                r.rgb[m]
            );
        }
        assert!((ex.trans - r.trans).abs() < 1e-7);
    }

    #[test]
    fn tet_ids_is_reconstruct_tet() {
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        let mut rnd = |m: u32| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x % m as u64) as u32
        };
        let mut some = 0;
        for _ in 0..20_000 {
            // Small ids so that repeats (the None case) occur too.
            let v = [rnd(12), rnd(12), rnd(12), rnd(12)];
            let vx = v[0] ^ v[1] ^ v[2] ^ v[3] ^ (rnd(4) == 0) as u32;
            let order = rnd(26) as u8;
            let f = [v[rnd(4) as usize], v[1], v[2]];
            let rec = shellmarch_compact::Tet { vx };
            let want = shellmarch_compact::reconstruct_tet(&rec, order, &f);
            assert_eq!(tet_ids(vx, order, f), want, "{v:?} {vx} {order} {f:?}");
            // The tagged variant: the same ids, and each slot's tag is its id's source.
            let got = tet_ids_src(vx, order, f, [5, 6, 7]);
            assert_eq!(got.map(|g| g.0), want, "{v:?} {vx} {order} {f:?}");
            if let (Some((ids, src)), Some(_)) = (got, want) {
                let d = vx ^ f[0] ^ f[1] ^ f[2];
                for k in 0..4 {
                    let expect = match (0..3).find(|&j| f[j] == ids[k]) {
                        Some(j) => 5 + j as u8,
                        None => {
                            assert_eq!(ids[k], d);
                            FRESH
                        }
                    };
                    assert_eq!(src[k], expect, "{v:?} {vx} {order} {f:?} slot {k}");
                }
            }
            some += want.is_some() as u32;
        }
        assert!(some > 1000, "the test must exercise the Some case ({some})");
    }

    #[test]
    fn ceil_exact_is_ceil() {
        let mut xs = vec![
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.0,
            -1.0,
            1.5,
            -1.5,
            2.0 - 1e-16,
            4e15,
            -4e15,
        ];
        xs.extend([
            1e300,
            -1e300,
            f64::INFINITY,
            f64::NEG_INFINITY,
            4503599627370495.5,
        ]);
        let mut x = 1.234_567f64;
        for _ in 0..10_000 {
            x = (x * 7.919 + 0.37) % 1000.0 - 500.0;
            xs.push(x);
            xs.push(x.round());
            xs.push(f64::from_bits(x.round().to_bits() + 1));
        }
        for &x in &xs {
            assert_eq!(ceil_exact(x).to_bits(), x.ceil().to_bits(), "{x:e}");
        }
        assert!(ceil_exact(f64::NAN).is_nan());
    }

    /// The walk's packed table against a brute force over every order tag: the face opposite
    /// the vertex of each rank is the VTK face (`TET_TRI`) without that vertex's slot, and bit 0
    /// is the permutation's parity (by counting transpositions of a selection sort).
    #[test]
    fn tet_walk_rows_name_the_opposite_faces_and_parities() {
        for (p, perm) in shellmarch_compact::TET_PERMS.iter().enumerate() {
            for r in 0..4u8 {
                let k = perm.iter().position(|&x| x == r).unwrap();
                let f = TET_TRI.iter().position(|t| !t.contains(&k)).unwrap();
                assert_eq!(tet_face_opp_rank(p, r as usize), f, "tag {p} rank {r}");
            }
            let mut a = *perm;
            let mut swaps = 0;
            for i in 0..4 {
                let j = (i..4).min_by_key(|&j| a[j]).unwrap();
                if j != i {
                    a.swap(i, j);
                    swaps += 1;
                }
            }
            assert_eq!(TET_WALK_ROW[p] & 1, swaps & 1, "tag {p} parity");
        }
    }

    #[test]
    fn face_masks_name_the_faces_slots() {
        for t in ElemType::ALL {
            let faces = t.faces();
            assert_eq!(FACE_MASKS[t as usize].len(), faces.len(), "{t:?}");
            for (f, fv) in faces.iter().enumerate() {
                let m = fv.iter().fold(0u8, |m, &s| m | 1 << s);
                assert_eq!(FACE_MASKS[t as usize][f], m, "{t:?} face {f}");
            }
        }
    }

    #[test]
    fn find_face_fast_agrees_with_the_sorted_comparison() {
        // Distinct ids, and degenerate elements with repeated ids (where the fast path must
        // fall back), entry sets in every rotation and some that are no face at all.
        let cases: [(ElemType, [u32; 8]); 6] = [
            (ElemType::Tet, [5, 9, 2, 7, 0, 0, 0, 0]),
            (ElemType::Pyramid, [3, 8, 1, 6, 4, 0, 0, 0]),
            (ElemType::Wedge, [10, 11, 12, 13, 14, 15, 0, 0]),
            (ElemType::Hex, [1, 2, 3, 4, 5, 6, 7, 8]),
            (ElemType::Hex, [1, 2, 3, 4, 1, 6, 7, 8]),
            (ElemType::Wedge, [10, 11, 10, 13, 14, 15, 0, 0]),
        ];
        for (t, ids) in cases {
            let st = ElemState {
                rec: pack(t, 0),
                ids,
            };
            let mut tried = 0;
            for f in 0..t.num_faces() {
                let (w, n) = st.face_ids(f);
                for r in 0..n {
                    let mut q: Vec<u32> = (0..n).map(|k| w[(k + r) % n]).collect();
                    assert_eq!(
                        st.find_face_fast(&q),
                        st.find_face(&q),
                        "{t:?} {ids:?} {q:?}"
                    );
                    q.reverse();
                    assert_eq!(
                        st.find_face_fast(&q),
                        st.find_face(&q),
                        "{t:?} {ids:?} {q:?}"
                    );
                    q[0] = 99;
                    assert_eq!(
                        st.find_face_fast(&q),
                        st.find_face(&q),
                        "{t:?} {ids:?} {q:?}"
                    );
                    tried += 1;
                }
            }
            assert!(tried >= 12);
        }
    }

    #[test]
    fn ray_frame_is_orthonormal_and_right_handed() {
        for d in [
            [0.0, 0.0, 1.0],
            [0.0, 0.0, -1.0],
            [1.0, 2.0, -3.0],
            [-1e-9, 1.0, 0.0],
        ] {
            let r = RayFrame::new([0.0; 3], d);
            let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
            assert!(
                dot(r.u, r.v).abs() < 1e-14
                    && dot(r.u, r.d).abs() < 1e-14
                    && dot(r.v, r.d).abs() < 1e-14
            );
            let c = [
                r.u[1] * r.v[2] - r.u[2] * r.v[1],
                r.u[2] * r.v[0] - r.u[0] * r.v[2],
                r.u[0] * r.v[1] - r.u[1] * r.v[0],
            ];
            assert!((dot(c, r.d) - 1.0).abs() < 1e-14, "u × v must be d");
        }
    }
}
