//! # shellmarch-compact — XOR-compacted element records (paper §III-A 4, Fig. 3)
//!
//! The marcher always enters an element through a face it already holds, so most vertex ids of
//! the element being entered are known; the records below store only what is missing, partly as
//! XOR masks (`(a ⊕ b) ⊕ b = a`). Vertices are in VTK order `v0 … v7`.
//!
//! | type    | record                                            | bytes |
//! |---------|---------------------------------------------------|-------|
//! | Tet     | `vx = v0⊕v1⊕v2⊕v3`                                | 4     |
//! | Pyramid | `dx = v0⊕v2`, `diag = [v1, v3]`, `top = v4`         | 16    |
//! | Wedge   | `dx = [v2⊕v3, v1⊕v5]`, `diag = [v0, v4]`            | 16    |
//! | Hex     | `v = [v0 … v7]`                                    | 32    |
//!
//! ## Reconstruction from the entry face's vertex *set*
//! [`reconstruct`] takes the entry face's vertex ids in whatever rotation or direction the
//! marcher holds them and returns the element in VTK order. The records alone cannot always do
//! that — every ambiguity is a relabelling that the record and the face set cannot see:
//! - **Tet**: `vx` and a face give the four ids, but not their order: 24 VTK orders (12 per
//!   orientation) share the record. The order decides which face is "face f" in connectivity, so
//!   it matters to the marcher.
//! - **Pyramid**: `v0` and `v2` enter the record only through `dx`, symmetrically; quad entry gives
//!   `{v0, v2}` as a set, and a triangle entry `{v1|v3, v4, x}` cannot tell whether `x` is `v0` or
//!   `v2` (faces 1 and 2, or 3 and 4, are mirror images). Two candidates, mirror images.
//! - **Wedge**: each entry face leaves one pair of its own vertices unlabelled (face 0: `v1`/`v2`,
//!   face 1: `v3`/`v5`, face 2: `v1`/`v3`, face 3: `v1`/`v5`, face 4: `v2`/`v3`). The wrong
//!   choice has the same record and entry set but XOR-garbage in the other slots.
//! - **Hex**: stored whole; the face set only has to be one of its faces.
//!
//! The minimum extra information is therefore one small **order tag** per compacted element
//! ([`Compacted::order`]), one byte kept beside the record: for a tet, which of the 24
//! permutations of its ascending-sorted ids is its VTK order (5 bits, the information-theoretic
//! minimum `⌈log₂ 24⌉` for a set-only entry); for a pyramid, `v0 > v2` (1 bit); for a wedge, one
//! comparison bit per entry face (5 bits): `v1 > v2`, `v3 > v5`, `v1 > v3`, `v1 > v5`, `v2 > v3`.
//! (If the marcher instead guaranteed the entry face's *direction*, pyramids and wedges would
//! need no tag — but tets still would: a face and its orientation leave 12 orders open.)
//!
//! The rules, with `S` the entry set (all ids distinct or the result is `None`):
//! - Tet, any face: `x = vx ⊕ a ⊕ b ⊕ c`; sort the four ids; apply the tag's permutation.
//! - Pyramid, quad (face 0): `S ∖ {v1, v3} = {p, q}`, `p ⊕ q` must be `dx`; tag picks `v0`.
//! - Pyramid, triangle (faces 1–4): `v4 = top ∈ S`, exactly one of `diag` in `S`, the third id
//!   `x ∈ {v0, v2}` and `x ⊕ dx` is the other; the tag picks which is `v0`.
//! - Wedge, triangle with `v0 = diag[0]` (face 0): `{v1, v2}` by tag bit 0; `v3 = dx[0] ⊕ v2`,
//!   `v5 = dx[1] ⊕ v1`, `v4 = diag[1]`.
//! - Wedge, triangle with `v4 = diag[1]` (face 1): `{v3, v5}` by bit 1; `v2 = dx[0] ⊕ v3`,
//!   `v1 = dx[1] ⊕ v5`, `v0 = diag[0]`.
//! - Wedge, quad holding both diag ids (face 2: v0 v1 v4 v3): `{v1, v3}` by bit 2;
//!   `v5 = dx[1] ⊕ v1`, `v2 = dx[0] ⊕ v3` (this is Fig. 7's quad case; its caption's
//!   "dx[0] ⊕ V0" should read `dx[0] ⊕ V3`).
//! - Wedge, quad holding only `v4` (face 3: v1 v2 v5 v4): the pair with `p ⊕ q = dx[1]` is
//!   `{v1, v5}` (bit 3), the remaining id is `v2`, `v3 = dx[0] ⊕ v2`, `v0 = diag[0]`.
//! - Wedge, quad holding only `v0` (face 4: v2 v0 v3 v5): the pair with `p ⊕ q = dx[0]` is
//!   `{v2, v3}` (bit 4), the remaining id is `v5`, `v1 = dx[1] ⊕ v5`, `v4 = diag[1]`.
//! - Hex: the record, if `S` equals one of its faces' vertex sets.
//!
//! At a shell start the entry face is the whole element face behind the shell triangle, which
//! `shellmarch_topology::Shell::face_vertices` gives (a quad's fourth vertex is in the partner
//! triangle); one half of a wedge's quad is not enough (e.g. `{v0, v4, v1}` leaves `v2 ⊕ v3`).
//!
//! ## A wrong entry face
//! - Hex: always `None`.
//! - Pyramid and wedge: `None` whenever the explicit fields (`top`, `diag`) do not match as the
//!   rules require or a pair fails its XOR check — in particular for any set of foreign ids.
//!   A set holding the right explicit ids but a foreign XOR partner gives `Some` of a *wrong*
//!   element (it contains ids derived by XOR from the foreign one).
//! - Tet: `Some` of a wrong element unless the XOR repeats an entry id (`None`): four ids cannot
//!   check themselves. The result always differs from the original (it holds the foreign id).
//!
//! ```
//! use shellmarch_compact::{compact, reconstruct};
//! use shellmarch_mesh::{ElemType, Elements};
//! let mut e = Elements::default();
//! e.wedges.push([10, 11, 12, 13, 14, 15]);
//! let c = compact(&e);
//! let rec = c.record(ElemType::Wedge, 0);
//! // Entered through the quad (v1, v2, v5, v4), held in some other rotation and direction.
//! let v = reconstruct(ElemType::Wedge, &rec, &[15, 12, 11, 14]).unwrap();
//! assert_eq!(&v[..6], &[10, 11, 12, 13, 14, 15]);
//! ```

use bytemuck::{Pod, Zeroable};
use rayon::prelude::*;
use shellmarch_mesh::{ElemType, Elements};

/// Compacted tetrahedron.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Pod, Zeroable)]
pub struct Tet {
    /// `v0 ⊕ v1 ⊕ v2 ⊕ v3`.
    pub vx: u32,
}

/// Compacted pyramid.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Pod, Zeroable)]
pub struct Pyramid {
    /// `v0 ⊕ v2`: the base diagonal not stored explicitly.
    pub dx: u32,
    /// `[v1, v3]`: the other base diagonal.
    pub diag: [u32; 2],
    /// `v4`, the apex.
    pub top: u32,
}

/// Compacted wedge.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Pod, Zeroable)]
pub struct Wedge {
    /// `[v2 ⊕ v3, v1 ⊕ v5]`.
    pub dx: [u32; 2],
    /// `[v0, v4]`.
    pub diag: [u32; 2],
}

/// Hexahedron, not compacted.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Pod, Zeroable)]
pub struct Hex {
    /// `v0 … v7`, VTK order.
    pub v: [u32; 8],
}

const _: () = assert!(std::mem::size_of::<Tet>() == 4);
const _: () = assert!(std::mem::size_of::<Pyramid>() == 16);
const _: () = assert!(std::mem::size_of::<Wedge>() == 16);
const _: () = assert!(std::mem::size_of::<Hex>() == 32);

/// The compacted elements of a cluster, in the cluster's element order per type.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Compacted {
    pub tets: Vec<Tet>,
    pub pyramids: Vec<Pyramid>,
    pub wedges: Vec<Wedge>,
    pub hexes: Vec<Hex>,
    /// Order tags, indexed by type code (tet, pyramid, wedge; hexes have none, so `order[3]` is
    /// empty): see the crate doc. One byte per element.
    pub order: [Vec<u8>; 4],
}

/// One element's record as the marcher fetches it: the record's words (1, 4, 4 or 8 of them are
/// meaningful, in field order) and its order tag.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub struct Record {
    pub words: [u32; 8],
    pub order: u8,
}

impl Compacted {
    /// The record of element `i` of type `t`.
    pub fn record(&self, t: ElemType, i: usize) -> Record {
        let mut words = [0u32; 8];
        let src: &[u32] = match t {
            ElemType::Tet => bytemuck::cast_slice(std::slice::from_ref(&self.tets[i])),
            ElemType::Pyramid => bytemuck::cast_slice(std::slice::from_ref(&self.pyramids[i])),
            ElemType::Wedge => bytemuck::cast_slice(std::slice::from_ref(&self.wedges[i])),
            ElemType::Hex => bytemuck::cast_slice(std::slice::from_ref(&self.hexes[i])),
        };
        words[..src.len()].copy_from_slice(src);
        let order = self.order[t as usize].get(i).copied().unwrap_or(0);
        Record { words, order }
    }
    /// Bytes held (records plus tags).
    pub fn bytes(&self) -> usize {
        self.tets.len() * 4
            + self.pyramids.len() * 16
            + self.wedges.len() * 16
            + self.hexes.len() * 32
            + self.order.iter().map(Vec::len).sum::<usize>()
    }
}

/// The 24 permutations of `0..4` in lexicographic order: tag `p` means `v[k] = sorted[PERM[p][k]]`.
pub const TET_PERMS: [[u8; 4]; 24] = {
    let mut out = [[0u8; 4]; 24];
    let mut n = 0;
    let mut a = 0;
    while a < 4 {
        let mut b = 0;
        while b < 4 {
            let mut c = 0;
            while c < 4 {
                let d = 6 - a - b - c;
                if a != b && a != c && b != c && d < 4 && d != a && d != b && d != c {
                    out[n] = [a as u8, b as u8, c as u8, d as u8];
                    n += 1;
                }
                c += 1;
            }
            b += 1;
        }
        a += 1;
    }
    out
};

/// Tag of a tet: index in [`TET_PERMS`] of the ranks of its ids.
///
/// Computed directly as the permutation's lexicographic rank (Lehmer code): with `r` the ranks,
/// `6·r0 + 2·#{j > 1 : r_j < r1} + [r3 < r2]`. Ids must be distinct.
#[inline]
pub fn tet_order(v: [u32; 4]) -> u8 {
    let lt = |a: u32, b: u32| (a < b) as u8;
    // Rank of v0 among the four = number of ids below it.
    let r0 = lt(v[1], v[0]) + lt(v[2], v[0]) + lt(v[3], v[0]);
    // Among v1, v2, v3 only (the Lehmer digits).
    let c1 = lt(v[2], v[1]) + lt(v[3], v[1]);
    let c2 = lt(v[3], v[2]);
    6 * r0 + 2 * c1 + c2
}

pub fn compact_tet(v: [u32; 4]) -> (Tet, u8) {
    (
        Tet {
            vx: v[0] ^ v[1] ^ v[2] ^ v[3],
        },
        tet_order(v),
    )
}

pub fn compact_pyramid(v: [u32; 5]) -> (Pyramid, u8) {
    (
        Pyramid {
            dx: v[0] ^ v[2],
            diag: [v[1], v[3]],
            top: v[4],
        },
        (v[0] > v[2]) as u8,
    )
}

/// Bits of the wedge tag: which of each entry face's unlabelled pair is the larger.
pub fn wedge_order(v: [u32; 6]) -> u8 {
    ((v[1] > v[2]) as u8)
        | ((v[3] > v[5]) as u8) << 1
        | ((v[1] > v[3]) as u8) << 2
        | ((v[1] > v[5]) as u8) << 3
        | ((v[2] > v[3]) as u8) << 4
}

pub fn compact_wedge(v: [u32; 6]) -> (Wedge, u8) {
    (
        Wedge {
            dx: [v[2] ^ v[3], v[1] ^ v[5]],
            diag: [v[0], v[4]],
        },
        wedge_order(v),
    )
}

/// Compacts every element. Elements with repeated vertex ids are compacted too, but such an
/// element cannot be reconstructed (its tet tag is meaningless; [`reconstruct`] returns `None`).
pub fn compact(elements: &Elements) -> Compacted {
    // Tets: the hot type; written in place, blockwise (no unzip).
    const BLOCK: usize = 1 << 14;
    let nt = elements.tets.len();
    let mut tets = vec![Tet { vx: 0 }; nt];
    let mut tt = vec![0u8; nt];
    tets.par_chunks_mut(BLOCK)
        .zip(tt.par_chunks_mut(BLOCK))
        .zip(elements.tets.par_chunks(BLOCK))
        .for_each(|((rec, tag), src)| {
            for ((r, g), &v) in rec.iter_mut().zip(tag.iter_mut()).zip(src) {
                r.vx = v[0] ^ v[1] ^ v[2] ^ v[3];
                *g = if distinct(&v) { tet_order(v) } else { u8::MAX };
            }
        });
    let (pyramids, pt): (Vec<Pyramid>, Vec<u8>) = elements
        .pyramids
        .par_iter()
        .map(|&v| compact_pyramid(v))
        .unzip();
    let (wedges, wt): (Vec<Wedge>, Vec<u8>) = elements
        .wedges
        .par_iter()
        .map(|&v| compact_wedge(v))
        .unzip();
    let hexes = elements.hexes.par_iter().map(|&v| Hex { v }).collect();
    Compacted {
        tets,
        pyramids,
        wedges,
        hexes,
        order: [tt, pt, wt, Vec::new()],
    }
}

fn distinct(s: &[u32]) -> bool {
    (1..s.len()).all(|i| !s[..i].contains(&s[i]))
}

/// Picks `(a, b)` as `(smaller, larger)` when `bit` is 0, else `(larger, smaller)`: the element
/// whose tag bit says "first > second" gets the larger first.
#[inline]
fn by_bit(a: u32, b: u32, bit: u8) -> (u32, u32) {
    let (lo, hi) = if a < b { (a, b) } else { (b, a) };
    if bit & 1 == 0 {
        (lo, hi)
    } else {
        (hi, lo)
    }
}

/// Reconstructs a tet entered through the face with vertex set `entry` (3 ids).
pub fn reconstruct_tet(rec: &Tet, order: u8, entry: &[u32]) -> Option<[u32; 4]> {
    let [a, b, c] = *<&[u32; 3]>::try_from(entry).ok()?;
    let d = rec.vx ^ a ^ b ^ c;
    let mut s = [a, b, c, d];
    if !distinct(&s) {
        return None;
    }
    let p = TET_PERMS.get(order as usize)?;
    s.sort_unstable();
    Some([
        s[p[0] as usize],
        s[p[1] as usize],
        s[p[2] as usize],
        s[p[3] as usize],
    ])
}

/// Reconstructs a pyramid entered through the face with vertex set `entry` (4 ids: the base,
/// 3 ids: a side).
pub fn reconstruct_pyramid(rec: &Pyramid, order: u8, entry: &[u32]) -> Option<[u32; 5]> {
    if !distinct(entry) || entry.contains(&rec.top) == (entry.len() == 4) {
        return None;
    }
    let [v1, v3] = rec.diag;
    let (v0, v2) = match entry.len() {
        4 => {
            let mut rest = entry.iter().copied().filter(|&x| x != v1 && x != v3);
            let (p, q) = (rest.next()?, rest.next()?);
            if rest.next().is_some() || p ^ q != rec.dx {
                return None;
            }
            by_bit(p, q, order)
        }
        3 => {
            if entry.contains(&v1) == entry.contains(&v3) {
                return None;
            }
            let x = *entry
                .iter()
                .find(|&&x| x != v1 && x != v3 && x != rec.top)?;
            by_bit(x, x ^ rec.dx, order)
        }
        _ => return None,
    };
    let v = [v0, v1, v2, v3, rec.top];
    distinct(&v).then_some(v)
}

/// Reconstructs a wedge entered through the face with vertex set `entry` (3 or 4 ids).
pub fn reconstruct_wedge(rec: &Wedge, order: u8, entry: &[u32]) -> Option<[u32; 6]> {
    if !distinct(entry) {
        return None;
    }
    let [d0, d1] = rec.dx;
    let [v0, v4] = rec.diag;
    let has0 = entry.contains(&v0);
    let has4 = entry.contains(&v4);
    let others = |skip: &[u32]| -> Vec<u32> {
        entry
            .iter()
            .copied()
            .filter(|x| !skip.contains(x))
            .collect()
    };
    let v = match (entry.len(), has0, has4) {
        (3, true, false) => {
            let o = others(&[v0]);
            let (v1, v2) = by_bit(o[0], o[1], order);
            [v0, v1, v2, d0 ^ v2, v4, d1 ^ v1]
        }
        (3, false, true) => {
            let o = others(&[v4]);
            let (v3, v5) = by_bit(o[0], o[1], order >> 1);
            [v0, d1 ^ v5, d0 ^ v3, v3, v4, v5]
        }
        (4, true, true) => {
            let o = others(&[v0, v4]);
            let (v1, v3) = by_bit(o[0], o[1], order >> 2);
            [v0, v1, d0 ^ v3, v3, v4, d1 ^ v1]
        }
        (4, false, true) => {
            let o = others(&[v4]);
            let (p, q, v2) = xor_pair(&o, d1)?;
            let (v1, v5) = by_bit(p, q, order >> 3);
            [v0, v1, v2, d0 ^ v2, v4, v5]
        }
        (4, true, false) => {
            let o = others(&[v0]);
            let (p, q, v5) = xor_pair(&o, d0)?;
            let (v2, v3) = by_bit(p, q, order >> 4);
            [v0, d1 ^ v5, v2, v3, v4, v5]
        }
        _ => return None,
    };
    distinct(&v).then_some(v)
}

/// Among three ids, the unique pair XOR-ing to `dx` and the remaining one.
fn xor_pair(o: &[u32], dx: u32) -> Option<(u32, u32, u32)> {
    let [a, b, c] = *<&[u32; 3]>::try_from(o).ok()?;
    // Three distinct ids: at most one pair can XOR to a given value.
    if a ^ b == dx {
        Some((a, b, c))
    } else if a ^ c == dx {
        Some((a, c, b))
    } else if b ^ c == dx {
        Some((b, c, a))
    } else {
        None
    }
}

/// Checks that `entry` is the vertex set of a face of hex `rec` and returns it.
pub fn reconstruct_hex(rec: &Hex, entry: &[u32]) -> Option<[u32; 8]> {
    if entry.len() != 4 || !distinct(entry) {
        return None;
    }
    ElemType::Hex
        .faces()
        .iter()
        .any(|f| {
            entry
                .iter()
                .all(|x| f.iter().any(|&k| rec.v[k as usize] == *x))
        })
        .then_some(rec.v)
}

/// The element of type `t` behind record `rec`, entered through the face with vertex ids
/// `entry` (any rotation or direction), as its full VTK-ordered vertex list (slots past
/// `t.num_vertices()` are zero); `None` when the entry face is inconsistent with the record.
/// See the crate doc for the rules and what a wrong entry face gives.
pub fn reconstruct(t: ElemType, rec: &Record, entry: &[u32]) -> Option<[u32; 8]> {
    let w = rec.words;
    let mut out = [0u32; 8];
    match t {
        ElemType::Tet => {
            out[..4].copy_from_slice(&reconstruct_tet(&Tet { vx: w[0] }, rec.order, entry)?)
        }
        ElemType::Pyramid => {
            let r = Pyramid {
                dx: w[0],
                diag: [w[1], w[2]],
                top: w[3],
            };
            out[..5].copy_from_slice(&reconstruct_pyramid(&r, rec.order, entry)?)
        }
        ElemType::Wedge => {
            let r = Wedge {
                dx: [w[0], w[1]],
                diag: [w[2], w[3]],
            };
            out[..6].copy_from_slice(&reconstruct_wedge(&r, rec.order, entry)?)
        }
        ElemType::Hex => out = reconstruct_hex(&Hex { v: w }, entry)?,
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tet_order_is_the_index_of_the_rank_permutation() {
        // Every order of four distinct ids (with gaps, and near 2^32): the tag must be the
        // position in TET_PERMS of the ids' ranks, the definition.
        let ids = [3u32, 17, 0xFFFF_FFF0, 0xFFFF_FFFF];
        for p in TET_PERMS {
            let v = p.map(|k| ids[k as usize]);
            let want = TET_PERMS.iter().position(|q| *q == p).unwrap() as u8;
            assert_eq!(tet_order(v), want, "{v:?}");
        }
    }
}
