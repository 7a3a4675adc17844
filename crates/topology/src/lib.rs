//! # shellmarch-topology — element connectivity and the outward shell of a cluster
//!
//! The pre-process of paper §III-A 2)–3), run once per cluster: which element lies across every
//! element face ([`Connectivity`]), and the faces with nothing across them, turned outward and
//! triangulated ([`Shell`]), which the shell BVH is built over and every ray segment starts from.
//!
//! ## Records
//! Elements are named by a packed 32-bit record in the style of PBRT's BVH nodes
//! ([`pack`]/[`unpack`]): bits 0–1 hold the [`ElemType`] code (0 tet, 1 pyramid, 2 wedge,
//! 3 hex), bits 2–31 the element's index within its type. [`FACE_NONE`] (all ones) is "nothing
//! there"; it would decode as hex 2³⁰−1, which [`ElemType::MAX_PER_TYPE`] keeps out of range, so
//! [`build`] refuses clusters with more elements of one type ([`TopologyError::TooManyElements`]).
//!
//! ## Connectivity
//! One `u32` per element face, faces in VTK order ([`ElemType::faces`]):
//! `neighbors[base[t] + i·t.num_faces() + f]` is the record across face `f` of element `i` of
//! type `t`, or [`FACE_NONE`]. Triangles and quads are matched separately. The default
//! ([`FaceSort::Bucket`]) never materialises face keys for the whole cluster: a counting sort
//! buckets the faces' 4-byte slots by their smallest vertex id (two sweeps over the elements:
//! histogram per thread, then scatter), and each bucket — a vertex's few faces — has its faces'
//! sorted vertex ids read back from the elements, packed into the narrowest integer that holds
//! them and the face's rank in the bucket (`u64` for triangles of clusters below 2²¹ vertices
//! or so, else `u128`), sorted in cache and matched on the spot; every slot is written once, so
//! the table needs no initial fill. Keys are ordered "by vertex set, then by slot", so the
//! result is deterministic and equal to the packed-item sorts kept for comparison
//! ([`FaceSort::Radix`]: faces keyed by their sorted local ids in one `u128` with the slot, an
//! MSD counting pass on the top bits and tiny bucket sorts; [`FaceSort::RadixLsd`];
//! [`FaceSort::Comparison`], rayon's `par_sort_unstable`). Measured rates are in
//! `docs/performance.md` (issue 4).
//!
//! Problems are **reported, not repaired** ([`TopologyReport`]); the faces involved keep
//! [`FACE_NONE`] and therefore also appear in the shell:
//! - a face shared by more than two elements (non-manifold),
//! - a quad face whose four vertices are covered by two unmatched triangle faces of other
//!   elements (non-conforming hex/wedge/pyramid against tets),
//! - a face with a repeated vertex (degenerate); it is never matched.
//!
//! ## Shell
//! Every face with [`FACE_NONE`] is emitted, turned outward by the element's **own** orientation:
//! the face-table order, reversed only if the element is inverted beyond round-off
//! ([`Cluster::element_is_inverted`]: signed volume below minus its round-off tolerance), so
//! grossly inverted elements still give an outward shell. A **flat** element (|volume| within
//! the tolerance, e.g. a boundary-layer sliver whose volume rounds to 0 or slightly below) keeps
//! its VTK winding: the sign of a round-off volume says nothing, and the file's winding agrees
//! with the neighbours' in a conforming mesh. Quads are split by [`split_quad`], whose
//! diagonal goes through the vertex with the smallest *global* id, so the two clusters on either
//! side of a seam triangulate every seam quad identically whatever their local numbering.
//!
//! Each shell triangle is a [`ShellTri`] — the paper's int4: three local vertex ids,
//! counter-clockwise seen from outside, plus the packed record of the element behind it — and a
//! fifth word kept beside it, [`Shell::face`]: which face (VTK order) of that element the
//! triangle lies on. That is how the marcher starting from a shell hit knows its entry face: the
//! record gives type and index, `face` gives the face, and [`ElemType::faces`] the face's vertex
//! slots. All triangles of quad faces come first, in pairs `(2k, 2k+1)` — the halves
//! `[a, b, c]` and `[a, c, d]` of quad `(a, b, c, d)` — so the quad's fourth vertex is in the
//! partner triangle `j ^ 1` ([`Shell::face_vertices`]); triangle faces follow. The XOR-compacted
//! elements of `shellmarch-compact` need the whole entry face, not one half of it.
//!
//! ```
//! use shellmarch_mesh::{Cluster, ElemType, FACE_NONE};
//! use shellmarch_topology::{build, pack};
//! let mut c = Cluster::new(0);
//! c.positions = vec![[0., 0., 0.], [1., 0., 0.], [0., 1., 0.], [0., 0., 1.], [1., 1., 1.]];
//! c.elements.tets = vec![[0, 1, 2, 3], [1, 2, 3, 4]];
//! c.derive_global_ids_from_positions();
//! let topo = build(&c).unwrap();
//! // Face 1 of tet 0 is (1, 2, 3), shared with tet 1.
//! assert_eq!(topo.conn.neighbor(ElemType::Tet, 0, 1), pack(ElemType::Tet, 1));
//! assert_eq!(topo.conn.neighbor(ElemType::Tet, 0, 0), FACE_NONE);
//! assert_eq!(topo.report.interior_pairs, 1);
//! assert_eq!(topo.shell.tris.len(), 6);
//! ```

mod radix;
pub mod synth;

use std::time::Instant;

use rayon::prelude::*;
use shellmarch_mesh::{Cluster, Elements};
pub use shellmarch_mesh::{ElemType, FACE_NONE};

/// Packed element record: `(index << 2) | type code`. `index` must be below 2³⁰.
pub const fn pack(t: ElemType, index: u32) -> u32 {
    (index << 2) | t as u32
}

/// Inverse of [`pack`]. Do not call on [`FACE_NONE`].
pub fn unpack(rec: u32) -> (ElemType, u32) {
    (ElemType::from_code(rec & 3), rec >> 2)
}

/// The quad diagonal rule shared by topology and marching (defined in `shellmarch-mesh`, where
/// validation classifies elements by the same triangulated faces).
pub use shellmarch_mesh::split_quad;

/// Neighbour across every element face.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Connectivity {
    /// One u32 per element face: `neighbors[base[t] + i * t.num_faces() + f]` = packed record of
    /// the element across face f (VTK face order) of element i of type t, or [`FACE_NONE`].
    pub neighbors: Vec<u32>,
    /// Offset of each type's faces in `neighbors`, indexed by the type code.
    pub base: [usize; 4],
}

impl Connectivity {
    /// The record across face `face` of element `i` of type `t`, or [`FACE_NONE`].
    #[inline]
    pub fn neighbor(&self, t: ElemType, i: usize, face: usize) -> u32 {
        self.neighbors[self.slot(t, i, face)]
    }
    /// Index of that face in `neighbors`.
    #[inline]
    pub fn slot(&self, t: ElemType, i: usize, face: usize) -> usize {
        debug_assert!(face < t.num_faces());
        self.base[t as usize] + i * t.num_faces() + face
    }
    /// Inverse of [`Connectivity::slot`]: `(type, element index, face)`.
    pub fn locate(&self, slot: usize) -> (ElemType, usize, usize) {
        locate(&self.base, slot)
    }
}

/// Calls `f(slot, smallest vertex)` for every face listed in `types` of the elements in
/// `piece` (type, element range), in slot order.
#[inline]
fn each_face(
    els: &Elements,
    base: &[usize; 4],
    types: &[(ElemType, Vec<usize>)],
    piece: &[(ElemType, usize, usize)],
    mut f: impl FnMut(u32, u32),
) {
    for &(t, a, b) in piece {
        let fl = &types.iter().find(|x| x.0 == t).unwrap().1;
        let nf = t.num_faces();
        let faces = t.faces();
        let bt = base[t as usize];
        match t {
            // The hot case, with the element's vertices in a fixed-size array.
            ElemType::Tet if fl.len() == 4 => {
                for (i, v) in els.tets[a..b].iter().enumerate() {
                    let s = (bt + (a + i) * 4) as u32;
                    let [v0, v1, v2, v3] = *v;
                    // TET_FACES: (0,1,3) (1,2,3) (2,0,3) (0,2,1).
                    let m01 = v0.min(v1);
                    let m23 = v2.min(v3);
                    f(s, m01.min(v3));
                    f(s + 1, v1.min(m23));
                    f(s + 2, m23.min(v0));
                    f(s + 3, m01.min(v2));
                }
            }
            ElemType::Hex if fl.len() == 6 => {
                for (i, v) in els.hexes[a..b].iter().enumerate() {
                    let s = (bt + (a + i) * 6) as u32;
                    // HEX_FACES: (0 4 7 3) (1 2 6 5) (0 1 5 4) (3 7 6 2) (0 3 2 1) (4 5 6 7).
                    let m03 = v[0].min(v[3]);
                    let m47 = v[4].min(v[7]);
                    let m12 = v[1].min(v[2]);
                    let m56 = v[5].min(v[6]);
                    let m01 = v[0].min(v[1]);
                    let m45 = v[4].min(v[5]);
                    let m23 = v[2].min(v[3]);
                    let m67 = v[6].min(v[7]);
                    f(s, m03.min(m47));
                    f(s + 1, m12.min(m56));
                    f(s + 2, m01.min(m45));
                    f(s + 3, m23.min(m67));
                    f(s + 4, m03.min(m12));
                    f(s + 5, m47.min(m56));
                }
            }
            _ => {
                for i in a..b {
                    let v = els.vertices(t, i);
                    for &k in fl {
                        let mut mn = u32::MAX;
                        for &q in faces[k] {
                            mn = mn.min(v[q as usize]);
                        }
                        f((bt + i * nf + k) as u32, mn);
                    }
                }
            }
        }
    }
}

/// How many faces ahead the bucket phase prefetches elements.
const PREFETCH: usize = 16;

#[inline(always)]
fn prefetch<T>(p: *const T) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: a prefetch is only a hint; it never faults, whatever the address.
    #[allow(unused_unsafe)]
    unsafe {
        std::arch::x86_64::_mm_prefetch(p as *const i8, std::arch::x86_64::_MM_HINT_T0);
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

/// Sorts `q[0..3]` (branch-free network).
#[inline]
fn sort3(q: &mut [u32; 4]) {
    let cs = |q: &mut [u32; 4], a: usize, b: usize| {
        let (x, y) = (q[a].min(q[b]), q[a].max(q[b]));
        q[a] = x;
        q[b] = y;
    };
    cs(q, 0, 1);
    cs(q, 1, 2);
    cs(q, 0, 1);
}

/// Sorts `q[0..4]` (branch-free network).
#[inline]
fn sort4(q: &mut [u32; 4]) {
    let cs = |q: &mut [u32; 4], a: usize, b: usize| {
        let (x, y) = (q[a].min(q[b]), q[a].max(q[b]));
        q[a] = x;
        q[b] = y;
    };
    cs(q, 0, 1);
    cs(q, 2, 3);
    cs(q, 0, 2);
    cs(q, 1, 3);
    cs(q, 1, 2);
}

/// [`locate`] with the divisions by the (constant) face count of each type.
#[inline]
fn locate_fast(base: &[usize; 4], slot: usize) -> (ElemType, usize, usize) {
    let t = if slot >= base[3] {
        ElemType::Hex
    } else if slot >= base[2] {
        ElemType::Wedge
    } else if slot >= base[1] {
        ElemType::Pyramid
    } else {
        ElemType::Tet
    };
    let r = slot - base[t as usize];
    let (i, f) = match t {
        ElemType::Tet => (r / 4, r % 4),
        ElemType::Pyramid | ElemType::Wedge => (r / 5, r % 5),
        ElemType::Hex => (r / 6, r % 6),
    };
    (t, i, f)
}

fn locate(base: &[usize; 4], slot: usize) -> (ElemType, usize, usize) {
    let t = ElemType::ALL
        .into_iter()
        .rev()
        .find(|&t| base[t as usize] <= slot)
        .expect("base[0] is 0");
    let r = slot - base[t as usize];
    (t, r / t.num_faces(), r % t.num_faces())
}

/// One shell triangle: the int4 the shell BVH stores.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ShellTri {
    /// Local vertex ids, counter-clockwise seen from outside the cluster (outward normal by the
    /// right-hand rule).
    pub v: [u32; 3],
    /// Packed record ([`pack`]) of the element behind the triangle.
    pub rec: u32,
}
const _: () = assert!(std::mem::size_of::<ShellTri>() == 16);

/// The outward boundary of a cluster, triangulated.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Shell {
    /// Quad halves first, in pairs `(2k, 2k+1)`; then triangle faces.
    pub tris: Vec<ShellTri>,
    /// Which face (VTK order) of the element `tris[j].rec` triangle `j` lies on.
    pub face: Vec<u8>,
}

impl Shell {
    /// Whether triangle `j` is half of a quad face.
    pub fn is_quad_half(&self, j: usize) -> bool {
        let (t, _) = unpack(self.tris[j].rec);
        t.faces()[self.face[j] as usize].len() == 4
    }
    /// The whole element face triangle `j` lies on, outward (counter-clockwise seen from outside),
    /// and its vertex count (3 or 4): for a quad half the fourth vertex comes from the partner
    /// triangle `j ^ 1`. This is the entry face a marcher starting at triangle `j` holds.
    pub fn face_vertices(&self, j: usize) -> ([u32; 4], usize) {
        let v = self.tris[j].v;
        if !self.is_quad_half(j) {
            return ([v[0], v[1], v[2], u32::MAX], 3);
        }
        let p = self.tris[j ^ 1].v;
        if j & 1 == 0 {
            ([v[0], v[1], v[2], p[2]], 4) // [a b c] + [a c d]
        } else {
            ([v[0], p[1], v[1], v[2]], 4) // [a c d] + [a b c]
        }
    }
}

/// A face of an element: packed record plus face index (VTK order).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct FaceRef {
    /// Packed record of the element.
    pub elem: u32,
    /// Face index in [`ElemType::faces`] order.
    pub face: u8,
}

impl FaceRef {
    pub fn elem_type(&self) -> ElemType {
        unpack(self.elem).0
    }
    pub fn index(&self) -> usize {
        unpack(self.elem).1 as usize
    }
}

/// A face with more than two elements on it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct NonManifoldFace {
    /// The face's local vertex ids, sorted.
    pub vertices: Vec<u32>,
    /// Every element face with that vertex set, in slot order.
    pub faces: Vec<FaceRef>,
}

/// A quad face whose vertices are covered by two triangle faces of other elements.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct NonConformingFace {
    pub quad: FaceRef,
    pub tris: [FaceRef; 2],
}

/// Time spent per phase, seconds.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PhaseSeconds {
    /// Extracting and keying faces.
    pub gather: f64,
    /// Sorting the keys.
    pub sort: f64,
    /// Matching runs, writing `neighbors`, checking non-conforming quads.
    pub matching: f64,
    /// Emitting the shell.
    pub shell: f64,
}

/// What [`build`] found.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TopologyReport {
    /// Element faces (slots in `neighbors`).
    pub faces: usize,
    /// Faces matched with exactly one other face (each pair counted once).
    pub interior_pairs: usize,
    /// Faces left at [`FACE_NONE`], all of which are in the shell.
    pub shell_faces: usize,
    /// Triangles in the shell.
    pub shell_tris: usize,
    /// Faces shared by more than two elements.
    pub nonmanifold: Vec<NonManifoldFace>,
    /// Quads covered by two triangles of other elements.
    pub nonconforming: Vec<NonConformingFace>,
    /// Faces with a repeated vertex, in slot order.
    pub degenerate_faces: Vec<FaceRef>,
    /// Wall time of [`build`].
    pub seconds: f64,
    pub phases: PhaseSeconds,
}

impl TopologyReport {
    /// No non-manifold, non-conforming or degenerate faces.
    pub fn is_clean(&self) -> bool {
        self.nonmanifold.is_empty()
            && self.nonconforming.is_empty()
            && self.degenerate_faces.is_empty()
    }
}

/// Everything [`build`] produces.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Topology {
    pub conn: Connectivity,
    pub shell: Shell,
    pub report: TopologyReport,
}

/// Why [`build`] refused a cluster.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum TopologyError {
    /// More elements of one type than a 30-bit packed record index can name.
    #[error(
        "cluster {cluster} has {count} {} elements, but a packed element record holds at most \
         {max} of one type (30-bit index); split the cluster into smaller clusters",
        .elem_type.name()
    )]
    TooManyElements {
        cluster: u32,
        elem_type: ElemType,
        count: usize,
        max: usize,
    },
    /// An element names a vertex the cluster does not have.
    #[error(
        "cluster {cluster}: {} {index} uses vertex {vertex}, but the cluster has {vertices} vertices",
        .elem_type.name()
    )]
    IndexOutOfRange {
        cluster: u32,
        elem_type: ElemType,
        index: usize,
        vertex: u32,
        vertices: usize,
    },
    /// The quad diagonal rule needs one global id per vertex.
    #[error(
        "cluster {cluster} has {global_ids} global ids for {vertices} vertices; the shell's quad \
         split needs one per vertex (Cluster::derive_global_ids_from_positions makes them)"
    )]
    GlobalIds {
        cluster: u32,
        global_ids: usize,
        vertices: usize,
    },
}

/// How faces are sorted.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum FaceSort {
    /// Faces bucketed by their smallest vertex id with a counting sort that moves only the
    /// 4-byte face slot; each bucket's keys are then rebuilt from the elements, sorted in cache
    /// and matched on the spot (default; fastest measured). Falls back to [`FaceSort::Radix`]
    /// when a cluster has 2³² or more faces or more than 2²⁴ vertices.
    #[default]
    Bucket,
    /// One MSD counting pass on the top key bits (≈ the face's smallest vertex) of packed
    /// 16/24-byte face items, then a comparison sort inside each small bucket.
    Radix,
    /// Parallel LSD radix sort over the key bits only, 8 bits per pass, constant passes skipped.
    RadixLsd,
    /// rayon's `par_sort_unstable` on the packed items.
    Comparison,
}

/// Options of [`build_with`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct BuildParams {
    pub sort: FaceSort,
    /// [`FaceSort::Bucket`]: at most 2^this buckets (0 = the default, 22); faces are bucketed
    /// by `smallest vertex >> (vertex bits − this)`. Small values exercise shared buckets.
    pub bucket_bits: u32,
}

impl BuildParams {
    pub const fn bucket() -> Self {
        BuildParams {
            sort: FaceSort::Bucket,
            bucket_bits: 0,
        }
    }
    pub const fn radix() -> Self {
        BuildParams {
            sort: FaceSort::Radix,
            bucket_bits: 0,
        }
    }
    pub const fn radix_lsd() -> Self {
        BuildParams {
            sort: FaceSort::RadixLsd,
            bucket_bits: 0,
        }
    }
    pub const fn comparison() -> Self {
        BuildParams {
            sort: FaceSort::Comparison,
            bucket_bits: 0,
        }
    }
}

/// Connectivity, shell and report of one cluster, with default parameters.
pub fn build(cluster: &Cluster) -> Result<Topology, TopologyError> {
    build_with(cluster, &BuildParams::default())
}

/// Connectivity, shell and report of one cluster.
pub fn build_with(cluster: &Cluster, params: &BuildParams) -> Result<Topology, TopologyError> {
    let t0 = Instant::now();
    check(cluster)?;
    let els = &cluster.elements;
    let mut base = [0usize; 4];
    let mut total = 0;
    for t in ElemType::ALL {
        base[t as usize] = total;
        total += els.count(t) * t.num_faces();
    }
    // The bucketed keys hold 4 vertex ids of ≤ 24 bits and a 32-bit rank in 128 bits.
    let bucketed = params.sort == FaceSort::Bucket
        && total < u32::MAX as usize
        && cluster.positions.len() <= 1 << 24;
    // The bucketed path writes every slot exactly once (FACE_NONE where unmatched); the others
    // write matched pairs only.
    let mut neighbors: Vec<u32> = if bucketed {
        Vec::with_capacity(total)
    } else {
        vec![FACE_NONE; total]
    };
    let nverts = cluster.positions.len();
    let vbits = bits_for(nverts.saturating_sub(1) as u64);
    let fbits = bits_for(total.saturating_sub(1) as u64);
    let mut phases = PhaseSeconds::default();
    let mut found = Found::default();

    let ctx = Ctx {
        els,
        base: &base,
        sort: params.sort,
        bucket_bits: params.bucket_bits,
    };
    let out = SharedMut(neighbors.as_mut_ptr());
    // Triangles, then quads (the quads' non-conforming check looks up unmatched triangles).
    let (tris, quads) = if bucketed {
        let tris = ctx.run_bucketed(3, nverts, out, &mut found, &mut phases);
        let quads = ctx.run_bucketed(4, nverts, out, &mut found, &mut phases);
        // SAFETY: `run_bucketed` wrote every slot in 0..total (each face has 3 or 4 vertices,
        // and every face of that size went through exactly one bucket).
        unsafe { neighbors.set_len(total) };
        (tris, quads)
    } else {
        ctx.run_sorted(vbits, fbits, out, &mut found, &mut phases)
    };
    let tm = Instant::now();
    found.nonconforming = nonconforming(els, &base, &tris, &quads);
    phases.matching += tm.elapsed().as_secs_f64();

    let ts = Instant::now();
    let shell = build_shell(cluster, &base, &neighbors);
    phases.shell = ts.elapsed().as_secs_f64();

    // Every face not in a pair keeps FACE_NONE.
    let shell_faces = total - 2 * found.pairs;
    debug_assert_eq!(
        shell_faces,
        neighbors.iter().filter(|&&r| r == FACE_NONE).count()
    );
    found.degenerate.sort_unstable();
    let degenerate_faces = found
        .degenerate
        .iter()
        .map(|&s| face_ref(&base, s as usize))
        .collect();
    found
        .nonmanifold
        .sort_unstable_by(|a, b| a.faces.cmp(&b.faces));
    let report = TopologyReport {
        faces: total,
        interior_pairs: found.pairs,
        shell_faces,
        shell_tris: shell.tris.len(),
        nonmanifold: found.nonmanifold,
        nonconforming: found.nonconforming,
        degenerate_faces,
        seconds: t0.elapsed().as_secs_f64(),
        phases,
    };
    Ok(Topology {
        conn: Connectivity { neighbors, base },
        shell,
        report,
    })
}

impl Ctx<'_> {
    /// The packed-item paths ([`FaceSort::Radix`], [`FaceSort::RadixLsd`],
    /// [`FaceSort::Comparison`]): unmatched triangles and quads.
    fn run_sorted(
        &self,
        vbits: u32,
        fbits: u32,
        out: SharedMut<u32>,
        found: &mut Found,
        phases: &mut PhaseSeconds,
    ) -> (Unmatched, Unmatched) {
        let ctx = self;
        let (found, phases) = (found, phases);
        let tris = if 3 * vbits + fbits <= 128 {
            ctx.run(&Narrow { vbits, fbits, m: 3 }, 3, out, found, phases)
        } else {
            ctx.run(&Wide { m: 3 }, 3, out, found, phases)
        };
        let quads = if 4 * vbits + fbits <= 128 {
            ctx.run(&Narrow { vbits, fbits, m: 4 }, 4, out, found, phases)
        } else {
            ctx.run(&Wide { m: 4 }, 4, out, found, phases)
        };
        (tris, quads)
    }
}

fn check(c: &Cluster) -> Result<(), TopologyError> {
    let n = c.positions.len();
    for t in ElemType::ALL {
        let count = c.elements.count(t);
        if count > ElemType::MAX_PER_TYPE {
            return Err(TopologyError::TooManyElements {
                cluster: c.id,
                elem_type: t,
                count,
                max: ElemType::MAX_PER_TYPE,
            });
        }
    }
    if c.global_ids.len() != n {
        return Err(TopologyError::GlobalIds {
            cluster: c.id,
            global_ids: c.global_ids.len(),
            vertices: n,
        });
    }
    for t in ElemType::ALL {
        let bad = (0..c.elements.count(t))
            .into_par_iter()
            .find_first(|&i| c.elements.vertices(t, i).iter().any(|&v| v as usize >= n));
        if let Some(index) = bad {
            let vertex = *c
                .elements
                .vertices(t, index)
                .iter()
                .find(|&&v| v as usize >= n)
                .unwrap();
            return Err(TopologyError::IndexOutOfRange {
                cluster: c.id,
                elem_type: t,
                index,
                vertex,
                vertices: n,
            });
        }
    }
    Ok(())
}

/// Bits needed to write `x` (at least 1).
fn bits_for(x: u64) -> u32 {
    (64 - x.leading_zeros()).max(1)
}

fn face_ref(base: &[usize; 4], slot: usize) -> FaceRef {
    let (t, i, f) = locate(base, slot);
    FaceRef {
        elem: pack(t, i as u32),
        face: f as u8,
    }
}

/// Face indices of each type with `m` vertices.
fn faces_with(t: ElemType, m: usize) -> impl Iterator<Item = usize> {
    t.faces()
        .iter()
        .enumerate()
        .filter(move |(_, f)| f.len() == m)
        .map(|(k, _)| k)
}

fn count_with(t: ElemType, m: usize) -> usize {
    faces_with(t, m).count()
}

#[derive(Clone, Copy)]
struct SharedMut<T>(*mut T);
unsafe impl<T: Send> Send for SharedMut<T> {}
unsafe impl<T: Send> Sync for SharedMut<T> {}

/// How a face (sorted vertex ids + slot) becomes a sortable item.
trait Encoding: Sync {
    type Item: Copy + Send + Sync + bytemuck::Zeroable + Ord;
    fn make(&self, sorted: &[u32], slot: u64) -> Self::Item;
    /// Key (lexicographic in the sorted vertex ids) in bits `key_range()` of this value.
    fn raw(&self, it: &Self::Item) -> u128;
    fn key_range(&self) -> (u32, u32);
    fn slot(&self, it: &Self::Item) -> u64;
    fn key(&self, it: &Self::Item) -> u128 {
        let (lo, bits) = self.key_range();
        let v = self.raw(it) >> lo;
        if bits >= 128 {
            v
        } else {
            v & ((1u128 << bits) - 1)
        }
    }
    fn vertices(&self, it: &Self::Item) -> [u32; 4];
    /// Bits per vertex id in the key.
    fn vertex_bits(&self) -> u32;
}

/// Key and slot packed into one u128: `key << fbits | slot`.
struct Narrow {
    vbits: u32,
    fbits: u32,
    m: u32,
}

impl Encoding for Narrow {
    type Item = u128;
    fn vertex_bits(&self) -> u32 {
        self.vbits
    }
    #[inline]
    fn make(&self, s: &[u32], slot: u64) -> u128 {
        let mut k = 0u128;
        for &v in s {
            k = (k << self.vbits) | v as u128;
        }
        (k << self.fbits) | slot as u128
    }
    fn raw(&self, it: &u128) -> u128 {
        *it
    }
    fn key_range(&self) -> (u32, u32) {
        (self.fbits, self.m * self.vbits)
    }
    fn slot(&self, it: &u128) -> u64 {
        (*it & ((1u128 << self.fbits) - 1)) as u64
    }
    #[allow(clippy::needless_range_loop)]
    fn vertices(&self, it: &u128) -> [u32; 4] {
        let k = self.key(it);
        let mut v = [0u32; 4];
        let mask = (1u128 << self.vbits) - 1;
        for j in 0..self.m as usize {
            v[j] = ((k >> (self.vbits * (self.m - 1 - j as u32))) & mask) as u32;
        }
        v
    }
}

/// Fallback when key and slot do not fit 128 bits: 32 bits per vertex, slot beside.
struct Wide {
    m: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, bytemuck::Pod, bytemuck::Zeroable)]
struct WideItem {
    // Field order makes the derived Ord (hi, lo, slot) = (key, slot).
    hi: u64,
    lo: u64,
    slot: u64,
}

impl Encoding for Wide {
    type Item = WideItem;
    fn vertex_bits(&self) -> u32 {
        32
    }
    fn make(&self, s: &[u32], slot: u64) -> WideItem {
        let mut k = 0u128;
        for &v in s {
            k = (k << 32) | v as u128;
        }
        WideItem {
            hi: (k >> 64) as u64,
            lo: k as u64,
            slot,
        }
    }
    fn raw(&self, it: &WideItem) -> u128 {
        ((it.hi as u128) << 64) | it.lo as u128
    }
    fn key_range(&self) -> (u32, u32) {
        (0, 32 * self.m)
    }
    fn slot(&self, it: &WideItem) -> u64 {
        it.slot
    }
    #[allow(clippy::needless_range_loop)]
    fn vertices(&self, it: &WideItem) -> [u32; 4] {
        let k = self.raw(it);
        let mut v = [0u32; 4];
        for j in 0..self.m as usize {
            v[j] = (k >> (32 * (self.m as usize - 1 - j))) as u32;
        }
        v
    }
}

#[derive(Default)]
struct Found {
    pairs: usize,
    nonmanifold: Vec<NonManifoldFace>,
    nonconforming: Vec<NonConformingFace>,
    degenerate: Vec<u64>,
}

/// Unmatched, non-degenerate faces of one kind: `(canonical key, slot)` sorted by key, the
/// canonical key being the sorted vertex ids at 32 bits each.
type Unmatched = Vec<(u128, u64)>;

fn canonical(s: &[u32]) -> u128 {
    s.iter().fold(0u128, |k, &v| (k << 32) | v as u128)
}

struct Ctx<'a> {
    els: &'a Elements,
    base: &'a [usize; 4],
    sort: FaceSort,
    bucket_bits: u32,
}

#[derive(Default)]
struct ChunkOut {
    pairs: usize,
    nonmanifold: Vec<NonManifoldFace>,
    degenerate: Vec<u64>,
    unmatched: Unmatched,
}

impl Ctx<'_> {
    /// Gathers, sorts and matches all faces with `m` vertices; writes matched pairs through `out`.
    fn run<E: Encoding>(
        &self,
        enc: &E,
        m: usize,
        out: SharedMut<u32>,
        found: &mut Found,
        phases: &mut PhaseSeconds,
    ) -> Unmatched {
        let tg = Instant::now();
        let mut items = self.gather(enc, m);
        phases.gather += tg.elapsed().as_secs_f64();

        let ts = Instant::now();
        match self.sort {
            // Bucket only gets here for clusters with 2^32 or more faces or 2^24+ vertices.
            FaceSort::Radix | FaceSort::Bucket => {
                let (lo, bits) = enc.key_range();
                // About one bucket per vertex: the top key bits are the smallest vertex id.
                let top = enc.vertex_bits().min(bits);
                radix::bucket_sort_by_key(&mut items, lo, bits, top, |x| enc.raw(x));
            }
            FaceSort::RadixLsd => {
                let (lo, bits) = enc.key_range();
                radix::radix_sort_by_key(&mut items, lo, bits, |x| enc.raw(x));
            }
            FaceSort::Comparison => items.par_sort_unstable(),
        }
        phases.sort += ts.elapsed().as_secs_f64();

        let tm = Instant::now();
        let n = items.len();
        let parts = (rayon::current_num_threads() * 8)
            .min(n.div_ceil(1 << 12))
            .max(1);
        let mut cuts: Vec<usize> = (0..=parts).map(|p| p * n / parts).collect();
        for c in cuts.iter_mut().take(parts).skip(1) {
            // Move each cut forward to the start of a run.
            while *c < n && *c > 0 && enc.key(&items[*c]) == enc.key(&items[*c - 1]) {
                *c += 1;
            }
        }
        let ranges: Vec<(usize, usize)> = cuts.windows(2).map(|w| (w[0], w[1].max(w[0]))).collect();
        let items = &items;
        let chunks: Vec<ChunkOut> = ranges
            .into_par_iter()
            .map(|(a, b)| {
                #[allow(clippy::redundant_locals)] // capture the Sync wrapper, not its raw pointer
                let out = out;
                let mut co = ChunkOut::default();
                let mut i = a;
                while i < b {
                    let k = enc.key(&items[i]);
                    let mut j = i + 1;
                    while j < b && enc.key(&items[j]) == k {
                        j += 1;
                    }
                    let verts = enc.vertices(&items[i]);
                    let s = &verts[..m];
                    if s.windows(2).any(|w| w[0] == w[1]) {
                        co.degenerate
                            .extend(items[i..j].iter().map(|x| enc.slot(x)));
                    } else if j - i == 2 {
                        let s0 = enc.slot(&items[i]) as usize;
                        let s1 = enc.slot(&items[i + 1]) as usize;
                        let (r0, r1) = (self.record_of(s0), self.record_of(s1));
                        // SAFETY: every slot occurs in exactly one item, so each index of
                        // `neighbors` (length = number of slots) is written at most once.
                        unsafe {
                            out.0.add(s0).write(r1);
                            out.0.add(s1).write(r0);
                        }
                        co.pairs += 1;
                    } else if j - i == 1 {
                        co.unmatched.push((canonical(s), enc.slot(&items[i])));
                    } else {
                        co.nonmanifold.push(NonManifoldFace {
                            vertices: s.to_vec(),
                            faces: items[i..j]
                                .iter()
                                .map(|x| face_ref(self.base, enc.slot(x) as usize))
                                .collect(),
                        });
                    }
                    i = j;
                }
                co
            })
            .collect();
        let mut unmatched = Vec::new();
        for co in chunks {
            found.pairs += co.pairs;
            found.nonmanifold.extend(co.nonmanifold);
            found.degenerate.extend(co.degenerate);
            unmatched.extend(co.unmatched);
        }
        phases.matching += tm.elapsed().as_secs_f64();
        unmatched
    }

    /// [`FaceSort::Bucket`]: all faces with `m` vertices, bucketed by their smallest vertex id
    /// (`>> shift`, at most 2²² buckets) with a two-sweep counting sort of their `u32` slots;
    /// then per bucket the faces' sorted vertex ids are read back from the elements, sorted in
    /// cache by (vertex ids, slot) and matched. Writes every slot of these faces through `out`
    /// (the record across, or FACE_NONE). Unmatched faces come out sorted by canonical key.
    fn run_bucketed(
        &self,
        m: usize,
        nverts: usize,
        out: SharedMut<u32>,
        found: &mut Found,
        phases: &mut PhaseSeconds,
    ) -> Unmatched {
        let tg = Instant::now();
        // The element ranges (per type) that have faces with m vertices, cut into chunks of
        // about equal face counts; one histogram per chunk.
        let types: Vec<(ElemType, Vec<usize>)> = ElemType::ALL
            .into_iter()
            .filter(|&t| self.els.count(t) > 0 && count_with(t, m) > 0)
            .map(|t| (t, faces_with(t, m).collect()))
            .collect();
        let nfaces: usize = types
            .iter()
            .map(|(t, fl)| self.els.count(*t) * fl.len())
            .sum();
        if nfaces == 0 {
            return Vec::new();
        }
        let cap = if self.bucket_bits == 0 {
            22
        } else {
            self.bucket_bits
        };
        let shift = bits_for(nverts.saturating_sub(1) as u64).saturating_sub(cap);
        let nb = (nverts.saturating_sub(1) >> shift) + 1;
        let vb = bits_for(nverts.saturating_sub(1) as u64);
        let threads = rayon::current_num_threads().max(1);
        let chunks = threads.min(nfaces.div_ceil(1 << 16)).max(1);
        // Chunk c: (type, element range) pieces covering faces [c·F/C, (c+1)·F/C) roughly.
        let mut pieces: Vec<Vec<(ElemType, usize, usize)>> = vec![Vec::new(); chunks];
        {
            let per_chunk = nfaces.div_ceil(chunks);
            let (mut c, mut room) = (0usize, per_chunk);
            for (t, fl) in &types {
                let n = self.els.count(*t);
                let mut i = 0;
                while i < n {
                    let take = (room.div_ceil(fl.len())).min(n - i).max(1);
                    pieces[c].push((*t, i, i + take));
                    i += take;
                    room = room.saturating_sub(take * fl.len());
                    if room == 0 && c + 1 < chunks {
                        c += 1;
                        room = per_chunk;
                    }
                }
            }
        }
        let base = self.base;
        let els = self.els;
        let mut hist: Vec<Vec<u32>> = pieces
            .par_iter()
            .map(|piece| {
                let mut h = vec![0u32; nb];
                each_face(els, base, &types, piece, |_, mn| {
                    h[(mn >> shift) as usize] += 1
                });
                h
            })
            .collect();
        let mut starts = vec![0usize; nb + 1];
        let mut run = 0usize;
        for b in 0..nb {
            starts[b] = run;
            for h in hist.iter_mut() {
                let c = h[b] as usize;
                h[b] = run as u32;
                run += c;
            }
        }
        starts[nb] = run;
        debug_assert_eq!(run, nfaces);
        let mut slots: Vec<u32> = Vec::with_capacity(nfaces);
        let dst = SharedMut(slots.as_mut_ptr());
        hist.par_iter_mut()
            .zip(pieces.par_iter())
            .for_each(|(off, piece)| {
                #[allow(clippy::redundant_locals)] // capture the Sync wrapper, not its raw pointer
                let dst = dst;
                each_face(els, base, &types, piece, |slot, mn| {
                    let b = (mn >> shift) as usize;
                    // SAFETY: the (bucket, chunk) ranges partition 0..nfaces; each index is
                    // written once.
                    unsafe { dst.0.add(off[b] as usize).write(slot) };
                    off[b] += 1;
                });
            });
        // SAFETY: all nfaces entries written above.
        unsafe { slots.set_len(nfaces) };
        drop(hist);
        phases.sort += tg.elapsed().as_secs_f64();

        let tm = Instant::now();
        // Groups of buckets with about equal face counts.
        let groups = threads * 16;
        let mut ranges: Vec<(usize, usize)> = Vec::with_capacity(groups + 1);
        let mut b0 = 0usize;
        while b0 < nb {
            let target = starts[b0] + nfaces.div_ceil(groups);
            let mut b1 = b0 + 1;
            while b1 < nb && starts[b1] < target {
                b1 += 1;
            }
            ranges.push((b0, b1));
            b0 = b1;
        }
        let (slots, starts) = (&slots, &starts);
        let chunks: Vec<ChunkOut> = ranges
            .into_par_iter()
            .map(|(b0, b1)| {
                #[allow(clippy::redundant_locals)] // capture the Sync wrapper, not its raw pointer
                let out = out;
                let mut co = ChunkOut::default();
                let mut faces: Vec<[u32; 4]> = Vec::with_capacity(64);
                let mut k64: Vec<u64> = Vec::with_capacity(64);
                let mut k128: Vec<u128> = Vec::with_capacity(64);
                let mut order: Vec<u32> = Vec::with_capacity(64);
                for b in b0..b1 {
                    let (lo, hi) = (starts[b], starts[b + 1]);
                    if lo == hi {
                        continue;
                    }
                    let bs = &slots[lo..hi];
                    faces.clear();
                    let end = starts[b1];
                    for (p, &slot) in (lo..).zip(bs) {
                        // The elements behind a bucket's slots are scattered: fetch ahead. Only
                        // for quads (hexes, wedges, pyramids: 20–32 B elements, e.g. a hex block's
                        // vertex-per-element ratio of 1); the dev box showed no gain for tets.
                        if m == 4 && p + PREFETCH < end {
                            let (t, i, _) = locate_fast(base, slots[p + PREFETCH] as usize);
                            prefetch(els.vertices(t, i).as_ptr());
                        }
                        let (t, i, f) = locate_fast(base, slot as usize);
                        let v = els.vertices(t, i);
                        let mut q = [0u32; 4];
                        for (d, &k) in q.iter_mut().zip(t.faces()[f].iter()) {
                            *d = v[k as usize];
                        }
                        if m == 3 {
                            sort3(&mut q);
                        } else {
                            sort4(&mut q);
                        }
                        faces.push(q);
                    }
                    // Order the bucket's faces by (vertex ids, slot) with the narrowest sortable
                    // integer: the slots of a bucket ascend, so the local index stands in for
                    // the slot. `order` receives local indices in sorted order.
                    let n = bs.len();
                    let ib = bits_for(n as u64);
                    order.clear();
                    // v0 is the same for the whole bucket when buckets are single vertices.
                    let skip = (shift == 0) as usize;
                    let kbits = (m - skip) as u32 * vb;
                    let pack =
                        |q: &[u32; 4]| q[skip..m].iter().fold(0u128, |k, &v| (k << vb) | v as u128);
                    if kbits + ib <= 64 {
                        k64.clear();
                        k64.extend(
                            faces
                                .iter()
                                .enumerate()
                                .map(|(j, q)| ((pack(q) as u64) << ib) | j as u64),
                        );
                        k64.sort_unstable();
                        let mask = (1u64 << ib) - 1;
                        order.extend(k64.iter().map(|&x| (x & mask) as u32));
                    } else {
                        // kbits + ib ≤ 4·24 + 32: `build_with` sends clusters of more than 2²⁴
                        // vertices to the packed-item sort.
                        debug_assert!(kbits + ib <= 128);
                        k128.clear();
                        k128.extend(
                            faces
                                .iter()
                                .enumerate()
                                .map(|(j, q)| (pack(q) << ib) | j as u128),
                        );
                        k128.sort_unstable();
                        let mask = (1u128 << ib) - 1;
                        order.extend(k128.iter().map(|&x| (x & mask) as u32));
                    }
                    let mut i = 0;
                    while i < n {
                        let q = faces[order[i] as usize];
                        let mut j = i + 1;
                        while j < n && faces[order[j] as usize] == q {
                            j += 1;
                        }
                        let sv = &q[..m];
                        let run = &order[i..j];
                        let slot = |x: u32| bs[x as usize] as usize;
                        let none = |x: &u32| {
                            // SAFETY: each slot is in exactly one bucket entry; written once.
                            unsafe { out.0.add(slot(*x)).write(FACE_NONE) };
                        };
                        if sv.windows(2).any(|w| w[0] == w[1]) {
                            run.iter().for_each(none);
                            co.degenerate.extend(run.iter().map(|&x| slot(x) as u64));
                        } else if j - i == 2 {
                            let (s0, s1) = (slot(run[0]), slot(run[1]));
                            let (r0, r1) = (self.record_of(s0), self.record_of(s1));
                            // SAFETY: as above.
                            unsafe {
                                out.0.add(s0).write(r1);
                                out.0.add(s1).write(r0);
                            }
                            co.pairs += 1;
                        } else if j - i == 1 {
                            none(&run[0]);
                            co.unmatched.push((canonical(sv), slot(run[0]) as u64));
                        } else {
                            run.iter().for_each(none);
                            co.nonmanifold.push(NonManifoldFace {
                                vertices: sv.to_vec(),
                                faces: run.iter().map(|&x| face_ref(base, slot(x))).collect(),
                            });
                        }
                        i = j;
                    }
                }
                co
            })
            .collect();
        let mut unmatched = Vec::new();
        for co in chunks {
            found.pairs += co.pairs;
            found.nonmanifold.extend(co.nonmanifold);
            found.degenerate.extend(co.degenerate);
            unmatched.extend(co.unmatched);
        }
        phases.matching += tm.elapsed().as_secs_f64();
        unmatched
    }

    fn record_of(&self, slot: usize) -> u32 {
        let (t, i, _) = locate(self.base, slot);
        pack(t, i as u32)
    }

    fn gather<E: Encoding>(&self, enc: &E, m: usize) -> Vec<E::Item> {
        let counts: Vec<usize> = ElemType::ALL
            .iter()
            .map(|&t| self.els.count(t) * count_with(t, m))
            .collect();
        let mut items: Vec<E::Item> = bytemuck::zeroed_vec(counts.iter().sum());
        let mut rest = &mut items[..];
        for t in ElemType::ALL {
            let per = count_with(t, m);
            let (mine, r) = rest.split_at_mut(counts[t as usize]);
            rest = r;
            if per == 0 {
                continue;
            }
            let fl: Vec<usize> = faces_with(t, m).collect();
            let nf = t.num_faces();
            let base = self.base[t as usize];
            mine.par_chunks_mut(per * 1024)
                .enumerate()
                .for_each(|(c, block)| {
                    for (e, out) in block.chunks_mut(per).enumerate() {
                        let i = c * 1024 + e;
                        let v = self.els.vertices(t, i);
                        for (o, &f) in out.iter_mut().zip(&fl) {
                            let mut s = [0u32; 4];
                            for (d, &k) in s.iter_mut().zip(t.faces()[f].iter()) {
                                *d = v[k as usize];
                            }
                            let s = &mut s[..m];
                            s.sort_unstable();
                            *o = enc.make(s, (base + i * nf + f) as u64);
                        }
                    }
                });
        }
        items
    }
}

/// Quads (unmatched) whose vertices are covered by two unmatched triangles.
fn nonconforming(
    els: &Elements,
    base: &[usize; 4],
    tris: &Unmatched,
    quads: &Unmatched,
) -> Vec<NonConformingFace> {
    if tris.is_empty() {
        return Vec::new();
    }
    let find = |mut t: [u32; 3]| -> Option<u64> {
        t.sort_unstable();
        let k = canonical(&t);
        tris.binary_search_by_key(&k, |x| x.0)
            .ok()
            .map(|p| tris[p].1)
    };
    let mut v: Vec<NonConformingFace> = quads
        .par_iter()
        .filter_map(|&(_, slot)| {
            let (t, i, f) = locate(base, slot as usize);
            let e = els.vertices(t, i);
            let q: Vec<u32> = t.faces()[f].iter().map(|&k| e[k as usize]).collect();
            for r in 0..2 {
                let a = [q[r], q[r + 1], q[(r + 2) & 3]];
                let b = [q[r], q[(r + 2) & 3], q[(r + 3) & 3]];
                if let (Some(sa), Some(sb)) = (find(a), find(b)) {
                    return Some(NonConformingFace {
                        quad: face_ref(base, slot as usize),
                        tris: [face_ref(base, sa as usize), face_ref(base, sb as usize)],
                    });
                }
            }
            None
        })
        .collect();
    v.sort_unstable_by_key(|x| (x.quad, x.tris));
    v
}

type ShellPart = (Vec<ShellTri>, Vec<u8>, Vec<ShellTri>, Vec<u8>);

fn build_shell(c: &Cluster, base: &[usize; 4], neighbors: &[u32]) -> Shell {
    let gid = &c.global_ids;
    const BLOCK: usize = 4096;
    let mut parts: Vec<ShellPart> = Vec::new();
    for t in ElemType::ALL {
        let n = c.elements.count(t);
        let nf = t.num_faces();
        let b = base[t as usize];
        let p: Vec<ShellPart> = (0..n.div_ceil(BLOCK))
            .into_par_iter()
            .map(|blk| {
                let mut part: ShellPart = Default::default();
                for i in blk * BLOCK..((blk + 1) * BLOCK).min(n) {
                    let nb = &neighbors[b + i * nf..b + (i + 1) * nf];
                    if !nb.contains(&FACE_NONE) {
                        continue;
                    }
                    let outward = !c.element_is_inverted(t, i);
                    let v = c.elements.vertices(t, i);
                    let rec = pack(t, i as u32);
                    for (f, face) in t.faces().iter().enumerate() {
                        if nb[f] != FACE_NONE {
                            continue;
                        }
                        let mut q = [0u32; 4];
                        for (d, &k) in q.iter_mut().zip(face.iter()) {
                            *d = v[k as usize];
                        }
                        let m = face.len();
                        if !outward {
                            q[..m].reverse();
                        }
                        if m == 4 {
                            for tri in split_quad(q, gid) {
                                part.0.push(ShellTri { v: tri, rec });
                                part.1.push(f as u8);
                            }
                        } else {
                            part.2.push(ShellTri {
                                v: [q[0], q[1], q[2]],
                                rec,
                            });
                            part.3.push(f as u8);
                        }
                    }
                }
                part
            })
            .collect();
        parts.extend(p);
    }
    let mut shell = Shell::default();
    for p in &parts {
        shell.tris.extend_from_slice(&p.0);
        shell.face.extend_from_slice(&p.1);
    }
    for p in &parts {
        shell.tris.extend_from_slice(&p.2);
        shell.face.extend_from_slice(&p.3);
    }
    shell
}
