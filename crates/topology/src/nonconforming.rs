//! Non-conforming faces: unmatched quads whose four vertices are covered by two unmatched
//! triangle faces of other elements (a hex, wedge or pyramid against tets).

use crate::build::{canonical, Unmatched};
use crate::connectivity::{face_ref, locate};
use crate::report::NonConformingFace;
use rayon::prelude::*;
use shellmarch_mesh::Elements;

/// Quads (unmatched) whose vertices are covered by two unmatched triangles.
pub(crate) fn nonconforming(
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
