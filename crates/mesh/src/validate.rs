//! Validation: reports problems, never fixes them.
//!
//! ## Flat by round-off vs inverted
//! An element's signed volume ([`ElemType::signed_volume`]) is classified against a per-element
//! tolerance ([`Cluster::volume_tolerance`]):
//!
//! `tol = max(1e-12·h³, 4·n·ε·h²·(M + h))`
//!
//! with `h` the largest extent of the element's bounding box along an axis, `M` the largest
//! |coordinate| of its vertices, `n` its vertex count and `ε` = `f64::EPSILON`. The second term
//! bounds what rounding alone can do: every stored coordinate is within `ε·M/2` of the intended
//! one, and moving a vertex by `δ` changes the volume by at most `δ` times the area of the faces
//! around it (`≲ h²`); the `h³` part covers the arithmetic of the determinant itself. So an
//! element meant to be flat (a boundary-layer sliver, vertices on a plane far from the origin)
//! may come out with any sign but stays within `tol`.
//!
//! - `|vol| ≤ tol`: **degenerate** (flat). Counted, kept, never reoriented; those with
//!   `vol ≤ 0` are also counted as [`ValidationReport::flat_nonpositive`]. Consumers trust the
//!   element's VTK winding for them (the shell in `shellmarch-topology` does).
//! - `vol < −tol`: **inverted**. Reported; [`Cluster::reorient_inverted`] is the explicit repair.
//!
//! The tolerance is relative to the element and its position, not to the cluster: a small
//! inverted element inside a large mesh is still reported as inverted.
//!
//! ## Orientation as the marcher sees it
//! The marcher walks the element's faces with every quad split by the global-id rule
//! ([`split_quad`]), not fanned around its centroid. [`Cluster::orientation`] classifies the
//! element by two sets of signed tets, with the tolerance above:
//! - the **cone tets** of that polyhedron: each boundary triangle (outward for VTK's orientation)
//!   coned to the element's vertex average; their sum is the polyhedron's volume `V`;
//! - the **corner tets**: at each vertex, the tet of its three edges (a pyramid's base corners
//!   use its apex; the four of them are the two splits of the base, two tets each).
//!
//! Classes:
//! - all tets ≥ −tol and `V > tol`: **positive**;
//! - all tets ≤ tol and `V < −tol`: **mirrored** as a whole — the vertex order is mirrored;
//!   [`ElemType::reorient`] makes it positive (the splits do not change: they depend on the
//!   face's vertex set only). `mesh.validation = "render"` does that;
//! - some tets > tol and others < −tol: **tangled** — folded or warped so that the signs differ
//!   between corners or between the two splits of a quad (a pyramid whose apex lies between the
//!   two splits of a warped base). Rendered as it is: its faces still match its neighbours'
//!   (reorienting it would not), so the mesh's faces stay consistently oriented;
//! - otherwise **flat** (|V| ≤ tol).
//!
//! All cone tets positive means the polyhedron is star-shaped about its vertex average: a simple
//! closed surface around it. `inverted` above keeps its meaning (the centroid-fan volume, VTK's
//! measure); it and the classes differ only for warped quads.

use crate::elem::{split_quad, triple};
use crate::{Cluster, ElemType};
use serde::Serialize;

/// Counts per element type, keyed like `mesh info --json`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct TypeCounts {
    pub tetra: usize,
    pub pyramid: usize,
    pub wedge: usize,
    pub hexahedron: usize,
}

impl TypeCounts {
    pub fn get_mut(&mut self, t: ElemType) -> &mut usize {
        match t {
            ElemType::Tet => &mut self.tetra,
            ElemType::Pyramid => &mut self.pyramid,
            ElemType::Wedge => &mut self.wedge,
            ElemType::Hex => &mut self.hexahedron,
        }
    }
    pub fn get(&self, t: ElemType) -> usize {
        match t {
            ElemType::Tet => self.tetra,
            ElemType::Pyramid => self.pyramid,
            ElemType::Wedge => self.wedge,
            ElemType::Hex => self.hexahedron,
        }
    }
    pub fn total(&self) -> usize {
        self.tetra + self.pyramid + self.wedge + self.hexahedron
    }
}

/// What [`Cluster::validate`] found. Examples are `(cluster id, type, index)`, at most 8 each.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct ValidationReport {
    /// Elements with negative signed volume beyond round-off (`vol < −tol`, see the module
    /// docs), per type.
    pub inverted: TypeCounts,
    /// Elements with |volume| ≤ tol (flat, see the module docs), per type.
    pub degenerate: TypeCounts,
    /// Degenerate elements whose computed volume is ≤ 0 (flat by round-off: the sign alone would
    /// call them inverted). Subset of `degenerate`.
    pub flat_nonpositive: TypeCounts,
    /// Vertex indices ≥ the vertex count.
    pub index_out_of_range: usize,
    /// Non-finite coordinates (vertices) plus non-finite field values.
    pub nonfinite: usize,
    /// Elements mirrored as a whole, as the marcher sees them ([`Orientation::Mirrored`]).
    pub mirrored: TypeCounts,
    /// Elements whose marcher polyhedron has signs that differ ([`Orientation::Tangled`]).
    pub tangled: TypeCounts,
    pub inverted_examples: Vec<(u32, ElemType, usize)>,
    pub mirrored_examples: Vec<(u32, ElemType, usize)>,
    pub tangled_examples: Vec<(u32, ElemType, usize)>,
    pub degenerate_examples: Vec<(u32, ElemType, usize)>,
    pub out_of_range_examples: Vec<(u32, ElemType, usize)>,
}

const MAX_EXAMPLES: usize = 8;

impl ValidationReport {
    pub fn inverted_total(&self) -> usize {
        self.inverted.total()
    }
    pub fn mirrored_total(&self) -> usize {
        self.mirrored.total()
    }
    pub fn tangled_total(&self) -> usize {
        self.tangled.total()
    }
    pub fn degenerate_total(&self) -> usize {
        self.degenerate.total()
    }
    pub fn merge(&mut self, o: ValidationReport) {
        for t in ElemType::ALL {
            *self.inverted.get_mut(t) += o.inverted.get(t);
            *self.degenerate.get_mut(t) += o.degenerate.get(t);
            *self.flat_nonpositive.get_mut(t) += o.flat_nonpositive.get(t);
            *self.mirrored.get_mut(t) += o.mirrored.get(t);
            *self.tangled.get_mut(t) += o.tangled.get(t);
        }
        self.index_out_of_range += o.index_out_of_range;
        self.nonfinite += o.nonfinite;
        for (dst, src) in [
            (&mut self.inverted_examples, o.inverted_examples),
            (&mut self.degenerate_examples, o.degenerate_examples),
            (&mut self.out_of_range_examples, o.out_of_range_examples),
            (&mut self.mirrored_examples, o.mirrored_examples),
            (&mut self.tangled_examples, o.tangled_examples),
        ] {
            for e in src {
                if dst.len() < MAX_EXAMPLES {
                    dst.push(e);
                }
            }
        }
    }
    pub fn is_clean(&self) -> bool {
        self.inverted_total() == 0
            && self.degenerate_total() == 0
            && self.index_out_of_range == 0
            && self.nonfinite == 0
    }
}

/// Round-off tolerance on the signed volume of the element with vertices `p` (see the module
/// docs): `max(1e-12·h³, 4·n·ε·h²·(M + h))`.
pub(crate) fn volume_tolerance(p: &[[f64; 3]]) -> f64 {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    let mut m = 0.0f64;
    for q in p {
        for k in 0..3 {
            lo[k] = lo[k].min(q[k]);
            hi[k] = hi[k].max(q[k]);
            m = m.max(q[k].abs());
        }
    }
    let h = (0..3).map(|k| hi[k] - lo[k]).fold(0.0, f64::max);
    let n = p.len() as f64;
    (1e-12 * h * h * h).max(4.0 * n * f64::EPSILON * h * h * (m + h))
}

/// An element's orientation as the marcher sees it (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Orientation {
    Positive,
    Flat,
    Mirrored,
    /// Signs differ between corners or between the cone tets.
    Tangled,
}

/// Corner tets per type: `(vertex, a, b, c)` with `triple(a − v, b − v, c − v) > 0` for VTK's
/// orientation.
const CORNERS: [&[[u8; 4]]; 4] = [
    &[[0, 1, 2, 3]],
    &[[0, 1, 3, 4], [1, 2, 0, 4], [2, 3, 1, 4], [3, 0, 2, 4]],
    &[
        [0, 1, 2, 3],
        [1, 2, 0, 4],
        [2, 0, 1, 5],
        [3, 5, 4, 0],
        [4, 3, 5, 1],
        [5, 4, 3, 2],
    ],
    &[
        [0, 1, 3, 4],
        [1, 2, 0, 5],
        [2, 3, 1, 6],
        [3, 0, 2, 7],
        [4, 7, 5, 0],
        [5, 4, 6, 1],
        [6, 5, 7, 2],
        [7, 6, 4, 3],
    ],
];

/// `(V, most negative tet, most positive tet)` (cone and corner tets) of the marcher's polyhedron of an
/// element with vertex positions `p` (VTK order), local vertex ids `v` and global ids `gid`
/// (see the module docs). Relative to the first vertex, for precision far from the origin.
fn marcher_volumes(t: ElemType, p: &[[f64; 3]], v: &[u32], gid: &[u64]) -> (f64, f64, f64) {
    let o = p[0];
    let r = |k: usize| [p[k][0] - o[0], p[k][1] - o[1], p[k][2] - o[2]];
    if t == ElemType::Tet {
        let vol = triple(r(1), r(2), r(3)) / 6.0;
        return (vol, vol, vol);
    }
    let n = p.len() as f64;
    let mut c = [0.0; 3];
    for k in 0..p.len() {
        let q = r(k);
        for j in 0..3 {
            c[j] += q[j] / n;
        }
    }
    let sub = |a: [f64; 3]| [a[0] - c[0], a[1] - c[1], a[2] - c[2]];
    let (mut vol, mut lo, mut hi) = (0.0, f64::INFINITY, f64::NEG_INFINITY);
    let mut cone = |a: usize, b: usize, d: usize| {
        let x = triple(sub(r(a)), sub(r(b)), sub(r(d))) / 6.0;
        vol += x;
        lo = lo.min(x);
        hi = hi.max(x);
    };
    for f in t.faces() {
        if f.len() == 3 {
            cone(f[0] as usize, f[1] as usize, f[2] as usize);
        } else {
            // Split by the global ids of the face's vertices; map the ids back to slots.
            let q = [
                v[f[0] as usize],
                v[f[1] as usize],
                v[f[2] as usize],
                v[f[3] as usize],
            ];
            for tri in split_quad(q, gid) {
                let slot = |id: u32| f[q.iter().position(|&x| x == id).unwrap_or(0)] as usize;
                cone(slot(tri[0]), slot(tri[1]), slot(tri[2]));
            }
        }
    }
    for &[k, a, b, d] in CORNERS[t as usize] {
        let q = r(k as usize);
        let e = |j: u8| {
            let x = r(j as usize);
            [x[0] - q[0], x[1] - q[1], x[2] - q[2]]
        };
        let x = triple(e(a), e(b), e(d)) / 6.0;
        lo = lo.min(x);
        hi = hi.max(x);
    }
    (vol, lo, hi)
}

impl Cluster {
    /// Global ids for the quad split: the cluster's, or the local indices where it has none.
    fn split_ids(&self) -> std::borrow::Cow<'_, [u64]> {
        if self.global_ids.len() == self.positions.len() {
            std::borrow::Cow::Borrowed(&self.global_ids)
        } else {
            std::borrow::Cow::Owned((0..self.positions.len() as u64).collect())
        }
    }

    /// Element `i` of type `t` as the marcher sees it (see the module docs). Indices must be in
    /// range.
    pub fn orientation(&self, t: ElemType, i: usize) -> Orientation {
        self.orientation_with(t, i, &self.split_ids())
    }

    fn orientation_with(&self, t: ElemType, i: usize, gid: &[u64]) -> Orientation {
        let (p, n) = self.element_points(t, i);
        let tol = volume_tolerance(&p[..n]);
        let (vol, lo, hi) = marcher_volumes(t, &p[..n], self.elements.vertices(t, i), gid);
        if !(vol.is_finite() && lo.is_finite() && hi.is_finite()) {
            return Orientation::Flat;
        }
        if lo < -tol && hi > tol {
            Orientation::Tangled
        } else if vol < -tol {
            Orientation::Mirrored
        } else if vol > tol {
            Orientation::Positive
        } else {
            Orientation::Flat
        }
    }

    /// The default repair (`mesh.validation = "render"`): reorients every element mirrored as
    /// a whole ([`Orientation::Mirrored`]); tangled ones stay as they are. Returns how many.
    pub fn reorient_mirrored(&mut self) -> usize {
        let gid = self.split_ids().into_owned();
        let n = self.positions.len();
        let mut mirrored = 0;
        for t in ElemType::ALL {
            for i in 0..self.elements.count(t) {
                let v = self.elements.vertices(t, i);
                if v.iter().any(|&x| x as usize >= n) {
                    continue;
                }
                if self.orientation_with(t, i, &gid) == Orientation::Mirrored {
                    self.reorient_element(t, i);
                    mirrored += 1;
                }
            }
        }
        mirrored
    }

    fn reorient_element(&mut self, t: ElemType, i: usize) {
        match t {
            ElemType::Tet => t.reorient(&mut self.elements.tets[i]),
            ElemType::Pyramid => t.reorient(&mut self.elements.pyramids[i]),
            ElemType::Wedge => t.reorient(&mut self.elements.wedges[i]),
            ElemType::Hex => t.reorient(&mut self.elements.hexes[i]),
        }
    }

    /// [`volume_tolerance`] of element `i` of type `t`.
    pub fn volume_tolerance(&self, t: ElemType, i: usize) -> f64 {
        let (p, n) = self.element_points(t, i);
        volume_tolerance(&p[..n])
    }

    /// Whether element `i` of type `t` is inverted beyond round-off: signed volume below
    /// `−`[`volume_tolerance`]. Flat elements (either sign within the tolerance) are not.
    pub fn element_is_inverted(&self, t: ElemType, i: usize) -> bool {
        let (p, n) = self.element_points(t, i);
        t.signed_volume(&p[..n]) < -volume_tolerance(&p[..n])
    }

    /// Checks index ranges, signed volumes and finiteness. Never modifies the cluster.
    pub fn validate(&self) -> ValidationReport {
        let mut r = ValidationReport::default();
        let gid = self.split_ids();
        let n = self.positions.len();
        r.nonfinite += self
            .positions
            .iter()
            .filter(|p| !p.iter().all(|x| x.is_finite()))
            .count();
        for f in &self.fields {
            r.nonfinite += f.values.iter().filter(|x| !x.is_finite()).count();
        }
        for t in ElemType::ALL {
            for i in 0..self.elements.count(t) {
                let v = self.elements.vertices(t, i);
                if v.iter().any(|&x| x as usize >= n) {
                    r.index_out_of_range += 1;
                    if r.out_of_range_examples.len() < MAX_EXAMPLES {
                        r.out_of_range_examples.push((self.id, t, i));
                    }
                    continue;
                }
                let (p, nv) = self.element_points(t, i);
                let vol = t.signed_volume(&p[..nv]);
                if !vol.is_finite() {
                    continue; // counted as non-finite coordinates already
                }
                if vol.abs() <= volume_tolerance(&p[..nv]) {
                    *r.degenerate.get_mut(t) += 1;
                    if vol <= 0.0 {
                        *r.flat_nonpositive.get_mut(t) += 1;
                    }
                    if r.degenerate_examples.len() < MAX_EXAMPLES {
                        r.degenerate_examples.push((self.id, t, i));
                    }
                } else if vol < 0.0 {
                    *r.inverted.get_mut(t) += 1;
                    if r.inverted_examples.len() < MAX_EXAMPLES {
                        r.inverted_examples.push((self.id, t, i));
                    }
                }
                let (counts, examples) = match self.orientation_with(t, i, &gid) {
                    Orientation::Mirrored => (&mut r.mirrored, &mut r.mirrored_examples),
                    Orientation::Tangled => (&mut r.tangled, &mut r.tangled_examples),
                    _ => continue,
                };
                *counts.get_mut(t) += 1;
                if examples.len() < MAX_EXAMPLES {
                    examples.push((self.id, t, i));
                }
            }
        }
        r
    }

    /// The explicit repair: reorients every inverted element ([`Cluster::element_is_inverted`];
    /// flat elements are left as they are). Returns how many.
    pub fn reorient_inverted(&mut self) -> usize {
        let mut fixed = 0;
        let n = self.positions.len();
        for t in ElemType::ALL {
            for i in 0..self.elements.count(t) {
                let v = self.elements.vertices(t, i);
                if v.iter().any(|&x| x as usize >= n) {
                    continue;
                }
                if self.element_is_inverted(t, i) {
                    self.reorient_element(t, i);
                    fixed += 1;
                }
            }
        }
        fixed
    }
}
