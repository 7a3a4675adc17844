//! Validation: reports problems, never fixes them.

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
    /// Elements with negative signed volume, per type.
    pub inverted: TypeCounts,
    /// Elements with |volume| ≤ 1e-12 × (bounding-box diagonal)³.
    pub degenerate: TypeCounts,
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

impl Cluster {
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
        let diag = self
            .bounds()
            .map(|b| ((b[3] - b[0]).powi(2) + (b[4] - b[1]).powi(2) + (b[5] - b[2]).powi(2)).sqrt())
            .unwrap_or(0.0);
        let tol = 1e-12 * diag.powi(3);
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
                let vol = self.element_volume(t, i);
                if !vol.is_finite() {
                    continue; // counted as non-finite coordinates already
                }
                if vol.abs() <= tol {
                    *r.degenerate.get_mut(t) += 1;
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

    /// The explicit repair: reorients every element with negative volume. Returns how many.
    pub fn reorient_inverted(&mut self) -> usize {
        let mut fixed = 0;
        let n = self.positions.len();
        for t in ElemType::ALL {
            for i in 0..self.elements.count(t) {
                let v = self.elements.vertices(t, i);
                if v.iter().any(|&x| x as usize >= n) {
                    continue;
                }
                if self.element_volume(t, i) < 0.0 {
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
