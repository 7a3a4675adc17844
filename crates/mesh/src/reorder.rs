//! Spatial renumbering of a cluster: vertices and elements along a Morton (Z-order) curve, so that
//! what is close in space is close in memory (the marchers' dependent loads — neighbour record →
//! element record → vertex positions and scalars — then hit the same cache lines more often).
//!
//! Only local numbering changes: every vertex keeps its position, global id and point values;
//! every element keeps its type, its vertex list (in VTK order, renumbered) and its cell values.
//! Elements stay grouped by type (the element order is still tets, pyramids, wedges, hexes); they
//! are sorted by the Morton code of their centroid *within* their type.

use crate::{Association, Cluster, ElemType};
use rayon::prelude::*;

/// The permutations applied by [`Cluster::reorder_morton`]: `new → old` for vertices and for the
/// elements of each type (indexed by the type code).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Reordering {
    /// `vertices[new] = old` local vertex index.
    pub vertices: Vec<u32>,
    /// `elements[t][new] = old` index among the elements of type `t`.
    pub elements: [Vec<u32>; 4],
}

/// A sort key of a point within bounds `[xmin, ymin, zmin, xmax, ymax, zmax]`.
pub type Key = fn([f64; 3], &[f64; 6]) -> u64;

/// Spreads the low 21 bits of `x` to every third bit of a u64.
fn spread21(x: u64) -> u64 {
    let mut x = x & 0x1f_ffff;
    x = (x | (x << 32)) & 0x001f_0000_0000_ffff;
    x = (x | (x << 16)) & 0x001f_0000_ff00_00ff;
    x = (x | (x << 8)) & 0x100f_00f0_0f00_f00f;
    x = (x | (x << 4)) & 0x10c3_0c30_c30c_30c3;
    x = (x | (x << 2)) & 0x1249_2492_4924_9249;
    x
}

/// The 63-bit Morton code of `p` quantised to 21 bits per axis within `b`
/// (`[xmin, ymin, zmin, xmax, ymax, zmax]`); non-finite coordinates map to 0.
pub fn morton_code(p: [f64; 3], b: &[f64; 6]) -> u64 {
    const MAX: f64 = ((1u64 << 21) - 1) as f64;
    let mut code = 0;
    for k in 0..3 {
        let ext = b[k + 3] - b[k];
        let u = if ext > 0.0 && p[k].is_finite() {
            ((p[k] - b[k]) / ext * MAX).clamp(0.0, MAX) as u64
        } else {
            0
        };
        code |= spread21(u) << k;
    }
    code
}

/// `new → old` order of `codes`: by code, ties by the old index (deterministic).
fn order_by(codes: Vec<u64>) -> Vec<u32> {
    let mut keyed: Vec<(u64, u32)> = codes
        .into_iter()
        .enumerate()
        .map(|(i, c)| (c, i as u32))
        .collect();
    keyed.par_sort_unstable();
    keyed.into_iter().map(|(_, i)| i).collect()
}

fn permute<T: Copy + Send + Sync>(v: &[T], new_to_old: &[u32], width: usize) -> Vec<T> {
    let mut out = Vec::with_capacity(v.len());
    for &o in new_to_old {
        let o = o as usize * width;
        out.extend_from_slice(&v[o..o + width]);
    }
    out
}

fn sort_type<const N: usize>(
    els: &mut Vec<[u32; N]>,
    old_to_new: &[u32],
    pos: &[[f64; 3]],
    b: &[f64; 6],
    key: Key,
) -> Vec<u32> {
    // Renumber first (the centroid does not depend on the numbering).
    els.par_iter_mut().for_each(|e| {
        for v in e.iter_mut() {
            *v = old_to_new[*v as usize];
        }
    });
    let codes: Vec<u64> = els
        .par_iter()
        .map(|e| {
            let mut c = [0.0; 3];
            for &v in e.iter() {
                let p = pos[v as usize];
                for k in 0..3 {
                    c[k] += p[k];
                }
            }
            key(c.map(|x| x / N as f64), b)
        })
        .collect();
    let order = order_by(codes);
    *els = order.iter().map(|&o| els[o as usize]).collect();
    order
}

impl Cluster {
    /// Renumbers vertices by the Morton code of their position and the elements of each type by
    /// the Morton code of their centroid (both quantised within the cluster's bounds, 21 bits per
    /// axis), permuting positions, global ids, point fields, element vertex lists and cell
    /// fields to match. Returns the permutations. The cluster describes the same mesh afterwards
    /// (same vertices with the same global ids and values, same elements with the same vertices
    /// in the same VTK order and the same cell values), only numbered differently.
    pub fn reorder_morton(&mut self) -> Reordering {
        self.reorder_by(morton_code)
    }

    /// [`Cluster::reorder_morton`] with another sort key of a point within the cluster's bounds
    /// (vertex position, element centroid); ties by the old index. E.g. a hash of the point
    /// gives a spatially random numbering, for measuring how much locality matters.
    pub fn reorder_by(&mut self, key: Key) -> Reordering {
        let Some(b) = self.bounds() else {
            return Reordering::default();
        };
        let nv = self.positions.len();
        let vcodes: Vec<u64> = self.positions.par_iter().map(|&p| key(p, &b)).collect();
        let vorder = order_by(vcodes);
        let mut old_to_new = vec![0u32; nv];
        for (new, &old) in vorder.iter().enumerate() {
            old_to_new[old as usize] = new as u32;
        }
        self.positions = permute(&self.positions, &vorder, 1);
        if self.global_ids.len() == nv {
            self.global_ids = permute(&self.global_ids, &vorder, 1);
        }
        let counts = ElemType::ALL.map(|t| self.elements.count(t));
        let pos = &self.positions;
        let e = &mut self.elements;
        let elements = [
            sort_type(&mut e.tets, &old_to_new, pos, &b, key),
            sort_type(&mut e.pyramids, &old_to_new, pos, &b, key),
            sort_type(&mut e.wedges, &old_to_new, pos, &b, key),
            sort_type(&mut e.hexes, &old_to_new, pos, &b, key),
        ];
        // Cell order as one permutation over all types (tets, pyramids, wedges, hexes).
        let mut cell_order = Vec::with_capacity(counts.iter().sum());
        let mut off = 0u32;
        for (t, ord) in elements.iter().enumerate() {
            cell_order.extend(ord.iter().map(|&o| o + off));
            off += counts[t] as u32;
        }
        let ne = cell_order.len();
        for f in &mut self.fields {
            let w = f.components.max(1);
            let (order, n) = match f.association {
                Association::Point => (&vorder, nv),
                Association::Cell => (&cell_order, ne),
            };
            // A field of the wrong size is left alone (validation and prepare report it).
            if f.values.len() == n * w {
                f.values = permute(&f.values, order, w);
            }
        }
        Reordering {
            vertices: vorder,
            elements,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Field;

    #[test]
    fn spread_and_code() {
        assert_eq!(spread21(0b111), 0b1001001);
        let b = [0.0, 0.0, 0.0, 1.0, 1.0, 1.0];
        assert_eq!(morton_code([0.0; 3], &b), 0);
        assert_eq!(morton_code([1.0; 3], &b), (1u64 << 63) - 1);
        assert_eq!(morton_code([1.0, 0.0, 0.0], &b), 0x1249_2492_4924_9249);
    }

    #[test]
    fn reorder_is_a_renumbering() {
        let mut c = Cluster::new(0);
        // Two tets sharing a face, listed far-first.
        c.positions = vec![
            [1.0, 1.0, 1.0],
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
        ];
        c.elements.tets = vec![[0, 2, 3, 4], [1, 2, 3, 4]];
        c.derive_global_ids_from_positions();
        c.fields.push(Field::scalar(
            "p",
            Association::Point,
            vec![5., 1., 2., 3., 4.],
        ));
        c.fields
            .push(Field::scalar("c", Association::Cell, vec![10., 20.]));
        let before = c.clone();
        let r = c.reorder_morton();
        assert_eq!(c.positions[0], [0.0, 0.0, 0.0]);
        assert_eq!(
            c.elements.tets[0].map(|v| c.global_ids[v as usize]),
            before.elements.tets[1].map(|v| before.global_ids[v as usize])
        );
        assert_eq!(c.fields[1].values, vec![20., 10.]);
        for (new, &old) in r.vertices.iter().enumerate() {
            assert_eq!(c.positions[new], before.positions[old as usize]);
            assert_eq!(c.global_ids[new], before.global_ids[old as usize]);
            assert_eq!(
                c.fields[0].values[new],
                before.fields[0].values[old as usize]
            );
        }
    }
}
