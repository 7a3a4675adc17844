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
    pub inverted_examples: Vec<(u32, ElemType, usize)>,
    pub degenerate_examples: Vec<(u32, ElemType, usize)>,
    pub out_of_range_examples: Vec<(u32, ElemType, usize)>,
}

const MAX_EXAMPLES: usize = 8;

impl ValidationReport {
    pub fn inverted_total(&self) -> usize {
        self.inverted.total()
    }
    pub fn degenerate_total(&self) -> usize {
        self.degenerate.total()
    }
    pub fn merge(&mut self, o: ValidationReport) {
        for t in ElemType::ALL {
            *self.inverted.get_mut(t) += o.inverted.get(t);
            *self.degenerate.get_mut(t) += o.degenerate.get(t);
            *self.flat_nonpositive.get_mut(t) += o.flat_nonpositive.get(t);
        }
        self.index_out_of_range += o.index_out_of_range;
        self.nonfinite += o.nonfinite;
        for (dst, src) in [
            (&mut self.inverted_examples, o.inverted_examples),
            (&mut self.degenerate_examples, o.degenerate_examples),
            (&mut self.out_of_range_examples, o.out_of_range_examples),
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

impl Cluster {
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
                    let mut w: Vec<u32> = v.to_vec();
                    t.reorient(&mut w);
                    match t {
                        ElemType::Tet => self.elements.tets[i].copy_from_slice(&w),
                        ElemType::Pyramid => self.elements.pyramids[i].copy_from_slice(&w),
                        ElemType::Wedge => self.elements.wedges[i].copy_from_slice(&w),
                        ElemType::Hex => self.elements.hexes[i].copy_from_slice(&w),
                    }
                    fixed += 1;
                }
            }
        }
        fixed
    }
}
