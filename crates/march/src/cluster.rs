//! One cluster as the marcher sees it ([`MarchCluster`]: compacted records, connectivity,
//! positions, the shell) and the element state of a march: [`ElemState`] (a record and its
//! reconstructed vertex ids), the loaded element with its projected vertices (`Elem`), the shell
//! faces by record and face ([`ShellFaces`]), and the step to a face neighbour.

use crate::optics::SampleTable;
use crate::ray::RayFrame;
use crate::tet::{prefetch, tet_ids, tet_ids_src, FRESH, NO_SRC};
use shellmarch_compact::{reconstruct, Compacted};
use shellmarch_mesh::{Association, ElemType, FACE_NONE};
use shellmarch_topology::{pack, unpack, Connectivity, Shell};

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

pub(crate) fn compact_count(c: &Compacted, t: ElemType) -> usize {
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
    pub(crate) fn face_set(&self, f: usize) -> [u32; 4] {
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

pub(crate) fn sorted_set(ids: &[u32]) -> [u32; 4] {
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

#[derive(Clone, Copy)]
pub(crate) struct Elem {
    pub(crate) t: ElemType,
    pub(crate) i: usize,
    /// Vertex count of the type.
    pub(crate) n: usize,
    pub(crate) ids: [u32; 8],
    /// Ray-centric coordinates of the vertices.
    pub(crate) p: [[f64; 3]; 8],
    /// The point field at the vertices, when `has_sv` (tets marched with a point field).
    pub(crate) sv: [f64; 4],
    pub(crate) has_sv: bool,
    /// The ray's absolute tolerance ([`RayFrame`]'s `tol_abs`).
    pub(crate) tol_abs: f64,
}

/// Slot masks of each type's faces (bit k: slot k is on the face), in `ElemType::faces` order.
pub(crate) const FACE_MASKS: [&[u8]; 4] = [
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
    pub(crate) fn find_face_fast(&self, ids: &[u32]) -> Option<usize> {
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
    // The first n of eight slots, two arrays indexed alike.
    #[allow(clippy::needless_range_loop)]
    pub(crate) fn load(&self, ray: &RayFrame, st: &ElemState) -> Elem {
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
            tol_abs: ray.tol_abs(),
        }
    }

    /// [`MarchCluster::load`], with the vertex values of a tet cached when `want_sv`.
    #[inline]
    pub(crate) fn load_sv(&self, ray: &RayFrame, st: &ElemState, want_sv: bool) -> Elem {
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
    pub(crate) fn load_after(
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
        out.tol_abs = ray.tol_abs();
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
    pub(crate) fn step(&self, e: &Elem, f: usize) -> Result<Option<(ElemState, usize)>, ()> {
        self.step_src(e, f).map(|o| o.map(|(st, nf, _)| (st, nf)))
    }

    /// Asks for the cache lines the general path reads first in element `st` (its face
    /// neighbour row, its vertices' positions, global ids and point values), so that they
    /// arrive while the other lanes take their steps. A hint: no effect on results.
    #[inline]
    pub(crate) fn prefetch_elem(&self, st: &ElemState) {
        let (t, i) = unpack(st.rec);
        let row = self.conn.base[t as usize] + i as usize * t.num_faces();
        if let Some(r) = self.conn.neighbors.get(row) {
            prefetch(r);
        }
        for &id in &st.ids[..t.num_vertices()] {
            if let Some(p) = self.positions.get(id as usize) {
                prefetch(p);
            }
            if let Some(g) = self.global_ids.get(id as usize) {
                prefetch(g);
            }
            if self.association == Association::Point {
                if let Some(s) = self.scalar.get(id as usize) {
                    prefetch(s);
                }
            }
        }
    }

    /// [`MarchCluster::step`], and for a tet neighbour where each of its slots comes from:
    /// `src[k]` is the slot of `e` holding the same vertex, or [`FRESH`] for the vertex not on the
    /// shared face (`[NO_SRC; 4]` for other types). [`MarchCluster::load_after`] copies by it.
    #[inline(always)]
    pub(crate) fn step_src(
        &self,
        e: &Elem,
        f: usize,
    ) -> Result<Option<(ElemState, usize, [u8; 4])>, ()> {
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
}

#[cfg(test)]
mod tests {
    use super::*;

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
}
