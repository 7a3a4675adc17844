//! The connectivity table: the record across every element face, and the slot arithmetic that
//! names a face by `(type, element, face)`.

use crate::report::FaceRef;
use shellmarch_mesh::{pack, ElemType};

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

/// [`locate`] with the divisions by the (constant) face count of each type.
#[inline]
pub(crate) fn locate_fast(base: &[usize; 4], slot: usize) -> (ElemType, usize, usize) {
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

pub(crate) fn locate(base: &[usize; 4], slot: usize) -> (ElemType, usize, usize) {
    let t = ElemType::ALL
        .into_iter()
        .rev()
        .find(|&t| base[t as usize] <= slot)
        .expect("base[0] is 0");
    let r = slot - base[t as usize];
    (t, r / t.num_faces(), r % t.num_faces())
}

pub(crate) fn face_ref(base: &[usize; 4], slot: usize) -> FaceRef {
    let (t, i, f) = locate(base, slot);
    FaceRef {
        elem: pack(t, i as u32),
        face: f as u8,
    }
}

/// Face indices of each type with `m` vertices.
pub(crate) fn faces_with(t: ElemType, m: usize) -> impl Iterator<Item = usize> {
    t.faces()
        .iter()
        .enumerate()
        .filter(move |(_, f)| f.len() == m)
        .map(|(k, _)| k)
}

pub(crate) fn count_with(t: ElemType, m: usize) -> usize {
    faces_with(t, m).count()
}
