//! Element types, their VTK ids and their faces.

use serde::Serialize;

/// "No neighbour" in neighbour tables: all ones. Read as a packed record it would be type 3
/// (hex) with index 2³⁰−1, which [`ElemType::MAX_PER_TYPE`] makes invalid.
pub const FACE_NONE: u32 = u32::MAX;

/// Packed element record: `(index << 2) | type code`. `index` must be below 2³⁰.
pub const fn pack(t: ElemType, index: u32) -> u32 {
    (index << 2) | t as u32
}

/// Inverse of [`pack`]. Do not call on [`FACE_NONE`].
pub fn unpack(rec: u32) -> (ElemType, u32) {
    (ElemType::from_code(rec & 3), rec >> 2)
}

/// The four volume element types, in the order used everywhere (2-bit codes).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[repr(u8)]
pub enum ElemType {
    Tet = 0,
    Pyramid = 1,
    Wedge = 2,
    Hex = 3,
}

// Faces in VTK's face order, each listed counter-clockwise seen from outside a positively
// oriented element (VTK's measure: the right-hand normal of the first face points inward).
// Tet, pyramid and hex lists are VTK's own; VTK lists wedge faces inward, so these are reversed.
const TET_FACES: [&[u8]; 4] = [&[0, 1, 3], &[1, 2, 3], &[2, 0, 3], &[0, 2, 1]];
const PYR_FACES: [&[u8]; 5] = [
    &[0, 3, 2, 1],
    &[0, 1, 4],
    &[1, 2, 4],
    &[2, 3, 4],
    &[3, 0, 4],
];
const WEDGE_FACES: [&[u8]; 5] = [
    &[0, 2, 1],
    &[3, 4, 5],
    &[0, 1, 4, 3],
    &[1, 2, 5, 4],
    &[2, 0, 3, 5],
];
const HEX_FACES: [&[u8]; 6] = [
    &[0, 4, 7, 3],
    &[1, 2, 6, 5],
    &[0, 1, 5, 4],
    &[3, 7, 6, 2],
    &[0, 3, 2, 1],
    &[4, 5, 6, 7],
];

impl ElemType {
    pub const ALL: [ElemType; 4] = [
        ElemType::Tet,
        ElemType::Pyramid,
        ElemType::Wedge,
        ElemType::Hex,
    ];
    /// Largest element count of one type in one cluster: indices must fit in 30 bits, and
    /// index 2³⁰−1 of type 3 is reserved for [`FACE_NONE`].
    pub const MAX_PER_TYPE: usize = (1 << 30) - 1;

    pub fn from_code(c: u32) -> ElemType {
        ElemType::ALL[(c & 3) as usize]
    }
    pub const fn num_vertices(self) -> usize {
        match self {
            ElemType::Tet => 4,
            ElemType::Pyramid => 5,
            ElemType::Wedge => 6,
            ElemType::Hex => 8,
        }
    }
    pub const fn num_faces(self) -> usize {
        match self {
            ElemType::Tet => 4,
            ElemType::Pyramid | ElemType::Wedge => 5,
            ElemType::Hex => 6,
        }
    }
    /// VTK cell type id.
    pub const fn vtk_id(self) -> u8 {
        match self {
            ElemType::Tet => 10,
            ElemType::Pyramid => 14,
            ElemType::Wedge => 13,
            ElemType::Hex => 12,
        }
    }
    pub fn from_vtk_id(id: u8) -> Option<ElemType> {
        match id {
            10 => Some(ElemType::Tet),
            14 => Some(ElemType::Pyramid),
            13 => Some(ElemType::Wedge),
            12 => Some(ElemType::Hex),
            _ => None,
        }
    }
    /// The name `mesh info --json` uses (meshio's names).
    pub const fn name(self) -> &'static str {
        match self {
            ElemType::Tet => "tetra",
            ElemType::Pyramid => "pyramid",
            ElemType::Wedge => "wedge",
            ElemType::Hex => "hexahedron",
        }
    }
    /// Faces in VTK face order, each counter-clockwise seen from outside (outward normal by the
    /// right-hand rule) for a positively oriented element.
    pub fn faces(self) -> &'static [&'static [u8]] {
        match self {
            ElemType::Tet => &TET_FACES,
            ElemType::Pyramid => &PYR_FACES,
            ElemType::Wedge => &WEDGE_FACES,
            ElemType::Hex => &HEX_FACES,
        }
    }
    /// Vertex permutation that turns an inverted element into a positive one.
    pub fn reorient(self, v: &mut [u32]) {
        match self {
            ElemType::Tet => v.swap(1, 2),
            ElemType::Pyramid => v.swap(1, 3),
            ElemType::Wedge => {
                v.swap(1, 2);
                v.swap(4, 5);
            }
            ElemType::Hex => {
                for k in 0..4 {
                    v.swap(k, k + 4);
                }
            }
        }
    }
    /// Reference (parametric) coordinates of the vertices, VTK's.
    pub fn reference_points(self) -> &'static [[f64; 3]] {
        match self {
            ElemType::Tet => &[[0., 0., 0.], [1., 0., 0.], [0., 1., 0.], [0., 0., 1.]],
            ElemType::Pyramid => &[
                [0., 0., 0.],
                [1., 0., 0.],
                [1., 1., 0.],
                [0., 1., 0.],
                [0.5, 0.5, 1.],
            ],
            ElemType::Wedge => &[
                [0., 0., 0.],
                [1., 0., 0.],
                [0., 1., 0.],
                [0., 0., 1.],
                [1., 0., 1.],
                [0., 1., 1.],
            ],
            ElemType::Hex => &[
                [0., 0., 0.],
                [1., 0., 0.],
                [1., 1., 0.],
                [0., 1., 0.],
                [0., 0., 1.],
                [1., 0., 1.],
                [1., 1., 1.],
                [0., 1., 1.],
            ],
        }
    }

    /// Signed volume by the divergence theorem over the outward faces, each face fanned around
    /// its vertex average: exact for planar faces, consistent for warped ones, positive for
    /// VTK's orientation. `p` holds the element's vertex positions in VTK order.
    pub fn signed_volume(self, p: &[[f64; 3]]) -> f64 {
        debug_assert_eq!(p.len(), self.num_vertices());
        // Work relative to the first vertex: keeps far-from-origin elements precise.
        let o = p[0];
        let r = |i: usize| [p[i][0] - o[0], p[i][1] - o[1], p[i][2] - o[2]];
        let mut v = 0.0;
        for f in self.faces() {
            if f.len() == 3 {
                v += triple(r(f[0] as usize), r(f[1] as usize), r(f[2] as usize));
            } else {
                let mut c = [0.0; 3];
                for &i in f.iter() {
                    let q = r(i as usize);
                    for k in 0..3 {
                        c[k] += 0.25 * q[k];
                    }
                }
                for k in 0..4 {
                    v += triple(c, r(f[k] as usize), r(f[(k + 1) % 4] as usize));
                }
            }
        }
        v / 6.0
    }
}

/// The quad diagonal rule shared by topology and marching: quad `(q0, q1, q2, q3)` (local ids,
/// cyclic order) is split along the diagonal through the vertex with the smallest **global** id
/// (`gid[q]`); with that vertex at `k` the triangles are `[qk, qk+1, qk+2]` and `[qk, qk+2, qk+3]`,
/// both with the quad's orientation. A seam quad seen reversed from the other side has the same
/// smallest vertex, hence the same diagonal and the reversed triangles.
pub fn split_quad(q: [u32; 4], gid: &[u64]) -> [[u32; 3]; 2] {
    let mut k = 0;
    for j in 1..4 {
        if gid[q[j] as usize] < gid[q[k] as usize] {
            k = j;
        }
    }
    let a = q[k];
    let b = q[(k + 1) & 3];
    let c = q[(k + 2) & 3];
    let d = q[(k + 3) & 3];
    [[a, b, c], [a, c, d]]
}

#[inline]
pub(crate) fn triple(a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> f64 {
    a[0] * (b[1] * c[2] - b[2] * c[1])
        + a[1] * (b[2] * c[0] - b[0] * c[2])
        + a[2] * (b[0] * c[1] - b[1] * c[0])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn centroid(p: &[[f64; 3]]) -> [f64; 3] {
        let mut c = [0.0; 3];
        for q in p {
            for k in 0..3 {
                c[k] += q[k] / p.len() as f64;
            }
        }
        c
    }

    #[test]
    fn reference_volumes_are_the_textbook_ones() {
        let expect = [1.0 / 6.0, 1.0 / 3.0, 0.5, 1.0];
        for (t, e) in ElemType::ALL.into_iter().zip(expect) {
            let v = t.signed_volume(t.reference_points());
            assert!((v - e).abs() < 1e-14, "{t:?}: {v} != {e}");
        }
    }

    #[test]
    fn faces_point_outward_and_cover_every_edge_twice() {
        for t in ElemType::ALL {
            let p = t.reference_points();
            let c = centroid(p);
            let mut edges = std::collections::HashMap::new();
            for f in t.faces() {
                let a = p[f[0] as usize];
                let b = p[f[1] as usize];
                let d = p[f[2] as usize];
                let n = [
                    (b[1] - a[1]) * (d[2] - a[2]) - (b[2] - a[2]) * (d[1] - a[1]),
                    (b[2] - a[2]) * (d[0] - a[0]) - (b[0] - a[0]) * (d[2] - a[2]),
                    (b[0] - a[0]) * (d[1] - a[1]) - (b[1] - a[1]) * (d[0] - a[0]),
                ];
                let out = (0..3).map(|k| n[k] * (a[k] - c[k])).sum::<f64>();
                assert!(out > 0.0, "{t:?} face {f:?} is not outward");
                for k in 0..f.len() {
                    // Each directed edge once; its reverse once in the neighbouring face.
                    let e = (f[k], f[(k + 1) % f.len()]);
                    assert!(
                        edges.insert(e, ()).is_none(),
                        "{t:?} edge {e:?} twice in one direction"
                    );
                }
            }
            for &(a, b) in edges.keys() {
                assert!(
                    edges.contains_key(&(b, a)),
                    "{t:?} edge ({a},{b}) has no twin"
                );
            }
        }
    }

    #[test]
    fn reorient_flips_the_sign() {
        for t in ElemType::ALL {
            let p = t.reference_points();
            let mut idx: Vec<u32> = (0..p.len() as u32).collect();
            t.reorient(&mut idx);
            let q: Vec<[f64; 3]> = idx.iter().map(|&i| p[i as usize]).collect();
            let v = t.signed_volume(&q);
            assert!(v < 0.0, "{t:?} reoriented volume {v}");
        }
    }
}
