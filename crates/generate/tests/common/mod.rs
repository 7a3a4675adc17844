//! Independent checks: face maps by global id, point location by tet decomposition.
#![allow(dead_code)]

use shellmarch_mesh::{ElemType, Mesh};
use std::collections::HashMap;

pub type Key = Vec<u64>;

/// Every element face (as sorted global ids) → how many elements use it, and one face's
/// positions (listed in element order, from the first user).
pub fn face_map(mesh: &Mesh) -> HashMap<Key, (u32, Vec<[f64; 3]>)> {
    let mut m: HashMap<Key, (u32, Vec<[f64; 3]>)> = HashMap::new();
    for c in &mesh.clusters {
        for (t, _, v) in c.elements.iter() {
            for f in t.faces() {
                let mut key: Key = f
                    .iter()
                    .map(|&i| c.global_ids[v[i as usize] as usize])
                    .collect();
                key.sort_unstable();
                let e = m.entry(key).or_insert_with(|| {
                    (
                        0,
                        f.iter()
                            .map(|&i| c.positions[v[i as usize] as usize])
                            .collect(),
                    )
                });
                e.0 += 1;
            }
        }
    }
    m
}

/// Sorted global ids of every element, over all clusters.
pub fn element_keys(mesh: &Mesh) -> Vec<(ElemType, Key)> {
    let mut out = Vec::new();
    for c in &mesh.clusters {
        for (t, _, v) in c.elements.iter() {
            let mut k: Key = v.iter().map(|&i| c.global_ids[i as usize]).collect();
            k.sort_unstable();
            out.push((t, k));
        }
    }
    out.sort();
    out
}

/// Checks conformity: faces used once or twice, and no quad whose triangles also exist.
/// Returns the boundary faces (positions).
pub fn check_conforming(mesh: &Mesh) -> Vec<Vec<[f64; 3]>> {
    let m = face_map(mesh);
    let mut boundary = Vec::new();
    for (k, (n, p)) in &m {
        assert!(*n == 1 || *n == 2, "face {k:?} used by {n} elements");
        if *n == 1 {
            boundary.push(p.clone());
        }
        if k.len() == 4 {
            for skip in 0..4 {
                let tri: Key = (0..4).filter(|&i| i != skip).map(|i| k[i]).collect();
                assert!(
                    !m.contains_key(&tri),
                    "quad {k:?} meets triangle {tri:?}: non-conforming"
                );
            }
        }
    }
    boundary
}

pub fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
pub fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
pub fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
pub fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}
pub fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    norm(sub(a, b))
}

/// Longest over shortest edge of an element (all pairs joined by a face edge).
pub fn edge_range(t: ElemType, p: &[[f64; 3]]) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, 0.0f64);
    for f in t.faces() {
        for i in 0..f.len() {
            let d = dist(p[f[i] as usize], p[f[(i + 1) % f.len()] as usize]);
            lo = lo.min(d);
            hi = hi.max(d);
        }
    }
    (lo, hi)
}

fn in_tet(p: [f64; 3], a: [f64; 3], b: [f64; 3], c: [f64; 3], d: [f64; 3]) -> bool {
    let v = dot(sub(b, a), cross(sub(c, a), sub(d, a)));
    if v == 0.0 {
        return false;
    }
    let s = [
        dot(sub(b, p), cross(sub(c, p), sub(d, p))),
        dot(sub(a, p), cross(sub(d, p), sub(c, p))),
        dot(sub(a, p), cross(sub(b, p), sub(d, p))),
        dot(sub(a, p), cross(sub(c, p), sub(b, p))),
    ];
    s.iter().all(|&x| x * v.signum() >= -1e-14 * v.abs())
}

/// Whether `q` is inside the element with vertex positions `p`: the element is decomposed into
/// tets from its vertex average to each face (quads fanned around their own vertex average).
pub fn element_contains(t: ElemType, p: &[[f64; 3]], q: [f64; 3]) -> bool {
    let n = p.len() as f64;
    let mut c = [0.0; 3];
    for v in p {
        for k in 0..3 {
            c[k] += v[k] / n;
        }
    }
    for f in t.faces() {
        if f.len() == 3 {
            if in_tet(q, p[f[0] as usize], p[f[1] as usize], p[f[2] as usize], c) {
                return true;
            }
        } else {
            let mut fc = [0.0; 3];
            for &i in f.iter() {
                for k in 0..3 {
                    fc[k] += p[i as usize][k] / 4.0;
                }
            }
            for i in 0..4 {
                if in_tet(q, p[f[i] as usize], p[f[(i + 1) % 4] as usize], fc, c) {
                    return true;
                }
            }
        }
    }
    false
}

/// Brute-force point location with bounding boxes: every (cluster, type, index) containing `q`.
type Item = ([f64; 6], u32, ElemType, usize, Vec<[f64; 3]>);

pub struct Locator {
    items: Vec<Item>,
}

impl Locator {
    pub fn new(mesh: &Mesh) -> Locator {
        let mut items = Vec::new();
        for c in &mesh.clusters {
            for (t, i, v) in c.elements.iter() {
                let p: Vec<[f64; 3]> = v.iter().map(|&k| c.positions[k as usize]).collect();
                let b = shellmarch_mesh::bounds_of(&p).unwrap();
                items.push((b, c.id, t, i, p));
            }
        }
        Locator { items }
    }
    pub fn locate(&self, q: [f64; 3]) -> Vec<(u32, ElemType, usize)> {
        self.items
            .iter()
            .filter(|(b, ..)| (0..3).all(|k| q[k] >= b[k] && q[k] <= b[k + 3]))
            .filter(|(_, _, t, _, p)| element_contains(*t, p, q))
            .map(|(_, c, t, i, _)| (*c, *t, *i))
            .collect()
    }
}
