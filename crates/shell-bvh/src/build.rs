//! Building the shell BVH: padded f32 boxes of the triangles (in parallel over them), then
//! obvhs's PLOC builder (parallel inside through rayon: Morton codes, radix sort, the
//! clustering passes, reinsertion and leaf collapse). All of it runs on the current
//! rayon pool, so a caller's `ThreadPool::install` sets the thread count.

use crate::{corners, ShellBvh};
use glam::Vec3A;
use obvhs::aabb::Aabb;
use obvhs::bvh2::Bvh2;
use obvhs::{Boundable, BvhBuildParams};
use rayon::prelude::*;
use std::time::Duration;

struct Prim(Aabb);
impl Boundable for Prim {
    fn aabb(&self) -> Aabb {
        self.0
    }
}

/// The f32 box of triangle `t` relative to `origin`, padded by a relative amount well above f32
/// rounding so no triangle can be pruned by the f32 traversal. [`ShellBvh::refit`] pads with it
/// too.
pub(crate) fn padded_box(t: &[[f64; 3]; 3], origin: [f64; 3]) -> Aabb {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in t {
        for k in 0..3 {
            let x = p[k] - origin[k];
            lo[k] = lo[k].min(x);
            hi[k] = hi[k].max(x);
        }
    }
    let pad = |x: f64| 1e-5 * x.abs().max(1e-30) + 1e-30;
    let l = Vec3A::new(
        (lo[0] - pad(lo[0]) - pad(hi[0] - lo[0])) as f32,
        (lo[1] - pad(lo[1]) - pad(hi[1] - lo[1])) as f32,
        (lo[2] - pad(lo[2]) - pad(hi[2] - lo[2])) as f32,
    );
    let h = Vec3A::new(
        (hi[0] + pad(hi[0]) + pad(hi[0] - lo[0])) as f32,
        (hi[1] + pad(hi[1]) + pad(hi[1] - lo[1])) as f32,
        (hi[2] + pad(hi[2]) + pad(hi[2] - lo[2])) as f32,
    );
    Aabb::new(l, h)
}

/// Below this many triangles the boxes are made on the calling thread (splitting costs more
/// than it saves).
const SERIAL_BELOW: usize = 1 << 14;

impl ShellBvh {
    /// Builds over triangles `tris` (indices into `positions`), counter-clockwise seen from outside.
    /// Runs on the current rayon pool; the tree does not depend on the thread count. The tree
    /// keeps no copy of the triangles: queries read them from `positions` through `tris`.
    pub fn build(positions: &[[f64; 3]], tris: &[[u32; 3]]) -> ShellBvh {
        let origin = tris.first().map_or([0.0; 3], |t| positions[t[0] as usize]);
        let prim = |t: &[u32; 3]| Prim(padded_box(&corners(positions, *t), origin));
        let prims: Vec<Prim> = if tris.len() < SERIAL_BELOW {
            tris.iter().map(prim).collect()
        } else {
            tris.par_iter().map(prim).collect()
        };
        let mut bvh = if prims.is_empty() {
            Bvh2::default()
        } else {
            obvhs::bvh2::builder::build_bvh2(
                &prims,
                BvhBuildParams::fast_build(),
                &mut Duration::default(),
            )
        };
        // The builder leaves its parent map's storage (4 bytes per node it ever made, about 8
        // per triangle) allocated; traversal and refit use neither it nor the other optional
        // maps, and obvhs treats empty maps as not initialised.
        bvh.parents = Vec::new();
        bvh.primitives_to_nodes = Vec::new();
        bvh.primitive_indices_freelist = Vec::new();
        bvh.nodes.shrink_to_fit();
        bvh.primitive_indices.shrink_to_fit();
        ShellBvh { bvh, origin }
    }

    /// Surface-area-heuristic cost of the tree (interior node and triangle test both cost 1,
    /// areas relative to the root's): the expected work of a random ray through the root's box.
    /// Reported by the build benchmark to show the tree's quality; 0 for an empty shell.
    pub fn sah_cost(&self) -> f64 {
        let Some(root) = self.bvh.nodes.first() else {
            return 0.0;
        };
        let root_area = root.aabb().half_area() as f64;
        if root_area <= 0.0 {
            return 0.0;
        }
        self.bvh
            .nodes
            .iter()
            .map(|n| {
                let a = n.aabb().half_area() as f64 / root_area;
                if n.is_leaf() {
                    a * n.prim_count as f64
                } else {
                    a
                }
            })
            .sum()
    }

    /// Number of tree nodes (interior and leaves).
    pub fn node_count(&self) -> usize {
        self.bvh.nodes.len()
    }
}

impl ShellBvh {
    /// Feeds the tree's nodes and primitive order to `h` (benchmarks compare trees with it).
    pub fn tree_hash(&self, h: &mut impl std::hash::Hasher) {
        use std::hash::Hash;
        for n in &self.bvh.nodes {
            bytemuck::bytes_of(n).hash(h);
        }
        self.bvh.primitive_indices.hash(h);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::hash::Hasher;

    /// A closed shell above the parallel threshold: a 160 × 160 grid of quads (two triangles
    /// each) folded onto a sphere-like surface with a little deterministic jitter.
    fn bumpy_shell(n: usize) -> (Vec<[f64; 3]>, Vec<[u32; 3]>) {
        let mut s = 0x2545_f491_4f6c_dd1du64;
        let mut rnd = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut p = Vec::new();
        for i in 0..=n {
            for j in 0..=n {
                let th = std::f64::consts::PI * i as f64 / n as f64;
                let ph = 2.0 * std::f64::consts::PI * j as f64 / n as f64;
                let r = 1.0 + 0.01 * rnd();
                p.push([
                    r * th.sin() * ph.cos(),
                    r * th.sin() * ph.sin(),
                    r * th.cos(),
                ]);
            }
        }
        let id = |i: usize, j: usize| (i * (n + 1) + j) as u32;
        let mut t = Vec::new();
        for i in 0..n {
            for j in 0..n {
                t.push([id(i, j), id(i + 1, j), id(i + 1, j + 1)]);
                t.push([id(i, j), id(i + 1, j + 1), id(i, j + 1)]);
            }
        }
        (p, t)
    }

    fn hash_on(threads: usize, p: &[[f64; 3]], t: &[[u32; 3]]) -> (u64, f64) {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let b = pool.install(|| ShellBvh::build(p, t));
        let mut h = std::collections::hash_map::DefaultHasher::new();
        b.tree_hash(&mut h);
        (h.finish(), b.sah_cost())
    }

    #[test]
    fn the_tree_does_not_depend_on_the_thread_count() {
        let (p, t) = bumpy_shell(160);
        assert!(t.len() > SERIAL_BELOW, "the parallel paths must run");
        let one = hash_on(1, &p, &t);
        assert_eq!(one, hash_on(2, &p, &t));
        assert_eq!(one, hash_on(3, &p, &t));
        // The SAH cost of a tree over n > 1 leaves' worth of triangles exceeds the root's
        // interior cost of 1 (a sanity bound independent of the builder).
        assert!(one.1 > 1.0, "SAH cost {}", one.1);
    }
}
