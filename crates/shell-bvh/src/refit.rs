//! Refitting a shell BVH after the vertices moved: the tree's topology is kept, only the
//! origin and the boxes change (leaves from their triangles, inner nodes
//! bottom-up as the union of their children). A moving mesh with unchanged connectivity pays
//! this linear pass instead of a rebuild.
//!
//! The tree may prune worse after a large deformation (boxes overlap more), but it never
//! decides a hit: the padded boxes still contain their triangles, the exact test decides and
//! ties go to the smaller triangle index, so a refitted tree answers every query as a freshly
//! built one does.

use crate::build::padded_box;
use crate::{corners, ShellBvh};
use obvhs::aabb::Aabb;

/// Why a refit was refused (the BVH is left as it was).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RefitError {
    /// The triangle list has another length than the one the tree was built over.
    TriangleCount { got: usize, want: usize },
    /// Triangle `tri` names vertex `vertex`, beyond the `positions` given.
    Vertex {
        tri: usize,
        vertex: u32,
        limit: usize,
    },
}

impl std::fmt::Display for RefitError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RefitError::TriangleCount { got, want } => write!(
                f,
                "refit over {got} triangles, the shell BVH was built over {want}"
            ),
            RefitError::Vertex { tri, vertex, limit } => write!(
                f,
                "shell triangle {tri}: vertex {vertex} is out of range 0..{limit}"
            ),
        }
    }
}

impl std::error::Error for RefitError {}

impl ShellBvh {
    /// Refits the tree to moved vertices: `tris` must be the triangles it was built over (same
    /// count and order), `positions` the new vertex positions (the ones the queries read from
    /// now on). Recomputes the origin (the first triangle's first vertex, as
    /// [`ShellBvh::build`] picks it), every leaf's box from its triangles and every inner
    /// node's from its children. No allocation besides obvhs' refit order, no rebuild. On a
    /// mismatch nothing is changed.
    pub fn refit(&mut self, positions: &[[f64; 3]], tris: &[[u32; 3]]) -> Result<(), RefitError> {
        if tris.len() != self.len() {
            return Err(RefitError::TriangleCount {
                got: tris.len(),
                want: self.len(),
            });
        }
        for (i, t) in tris.iter().enumerate() {
            if let Some(&v) = t.iter().find(|&&v| v as usize >= positions.len()) {
                return Err(RefitError::Vertex {
                    tri: i,
                    vertex: v,
                    limit: positions.len(),
                });
            }
        }
        self.origin = tris.first().map_or([0.0; 3], |t| positions[t[0] as usize]);
        let origin = self.origin;
        let (nodes, prims) = (&mut self.bvh.nodes, &self.bvh.primitive_indices);
        for node in nodes.iter_mut().filter(|n| n.is_leaf()) {
            let first = node.first_index as usize;
            let n = node.prim_count as usize;
            let b = prims[first..first + n]
                .iter()
                .map(|&tri| padded_box(&corners(positions, tris[tri as usize]), origin))
                .fold(Aabb::empty(), |a, b| a.union(&b));
            node.set_aabb(b);
        }
        self.bvh.refit_all();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use crate::traverse::{steps, ShellView, TraversalRay, TraverseOptions};
    use crate::{corners, Cull, RefitError, ShellBvh};
    use shellmarch_mesh::Cluster;

    /// An n³ grid of unit hexahedra (VTK order), global ids from the positions' bits.
    fn grid(n: u32) -> Cluster {
        let mut c = Cluster::new(0);
        let m = n + 1;
        let id = |i: u32, j: u32, k: u32| i + m * (j + m * k);
        for k in 0..m {
            for j in 0..m {
                for i in 0..m {
                    c.positions.push([i as f64, j as f64, k as f64]);
                }
            }
        }
        for k in 0..n {
            for j in 0..n {
                for i in 0..n {
                    c.elements.hexes.push([
                        id(i, j, k),
                        id(i + 1, j, k),
                        id(i + 1, j + 1, k),
                        id(i, j + 1, k),
                        id(i, j, k + 1),
                        id(i + 1, j, k + 1),
                        id(i + 1, j + 1, k + 1),
                        id(i, j + 1, k + 1),
                    ]);
                }
            }
        }
        c.derive_global_ids_from_positions();
        c
    }

    /// A smooth deformation large against the cells (a twist about z, a bend and a stretch:
    /// vertices move by up to several cells, so the built tree's boxes no longer fit).
    fn deform(p: [f64; 3], n: f64) -> [f64; 3] {
        let (x, y, z) = (p[0] - n / 2.0, p[1] - n / 2.0, p[2]);
        let a = 0.8 * z / n;
        let (s, c) = a.sin_cos();
        [
            c * x - s * y + 0.3 * n * (z / n).powi(2),
            s * x + c * y,
            1.7 * z + 0.5 * (x / n).sin(),
        ]
    }

    fn rng(mut x: u64) -> impl FnMut() -> f64 {
        move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    /// A refit over the unmoved positions reproduces the built tree bit for bit (the same
    /// padding as the build, the same unions).
    #[test]
    fn refit_over_unmoved_positions_is_the_built_tree() {
        let c = grid(6);
        let topo = shellmarch_topology::build(&c).unwrap();
        let tris: Vec<[u32; 3]> = topo.shell.tris.iter().map(|t| t.v).collect();
        let built = ShellBvh::build(&c.positions, &tris);
        let mut refit = ShellBvh::build(&c.positions, &tris);
        // Move far away and back: a refit, not a leftover, gives the boxes.
        let moved: Vec<[f64; 3]> = c.positions.iter().map(|p| deform(*p, 6.0)).collect();
        refit.refit(&moved, &tris).unwrap();
        refit.refit(&c.positions, &tris).unwrap();
        assert_eq!(built.bvh.nodes.len(), refit.bvh.nodes.len());
        for (a, b) in built.bvh.nodes.iter().zip(&refit.bvh.nodes) {
            assert_eq!(
                (a.aabb.min.to_array(), a.aabb.max.to_array()),
                (b.aabb.min.to_array(), b.aabb.max.to_array())
            );
            assert_eq!((a.prim_count, a.first_index), (b.prim_count, b.first_index));
        }
    }

    /// After a large deformation, the refitted tree finds exactly what a tree built afresh over
    /// the moved positions finds: the library traversal's steps (segments, touches, eye-inside)
    /// on rays from outside and from inside, per crossing list and per segment, and the culled
    /// nearest hits, all compared bitwise. The independent reference is the fresh build.
    #[test]
    fn refitted_tree_traverses_as_a_fresh_build_after_a_deformation() {
        let n = 10u32;
        let c = grid(n);
        let topo = shellmarch_topology::build(&c).unwrap();
        let tris: Vec<[u32; 3]> = topo.shell.tris.iter().map(|t| t.v).collect();
        let mut refit = ShellBvh::build(&c.positions, &tris);
        let moved: Vec<[f64; 3]> = c.positions.iter().map(|p| deform(*p, n as f64)).collect();
        refit.refit(&moved, &tris).unwrap();
        let fresh = ShellBvh::build(&moved, &tris);
        let mut b = [
            f64::INFINITY,
            f64::INFINITY,
            f64::INFINITY,
            -f64::INFINITY,
            -f64::INFINITY,
            -f64::INFINITY,
        ];
        for p in &moved {
            for k in 0..3 {
                b[k] = b[k].min(p[k]);
                b[k + 3] = b[k + 3].max(p[k]);
            }
        }
        let view = |bvh| ShellView {
            bvh,
            positions: &moved,
            tris: &topo.shell.tris,
            global_ids: &c.global_ids,
            bounds: &b,
        };
        let (vr, vf) = (view(&refit), view(&fresh));
        let mut rnd = rng(0x9e37_79b9_7f4a_7c15);
        let centre = [
            (b[0] + b[3]) / 2.0,
            (b[1] + b[4]) / 2.0,
            (b[2] + b[5]) / 2.0,
        ];
        let mut segments = 0;
        for r in 0..600 {
            // Half the rays from a sphere around the mesh aimed at points inside its box, half
            // from inside the box (the eye-inside case).
            let target = [0, 1, 2].map(|k| b[k] + rnd() * (b[k + 3] - b[k]));
            let o = if r % 2 == 0 {
                let u = [rnd() - 0.5, rnd() - 0.5, rnd() - 0.5];
                let l = (u[0] * u[0] + u[1] * u[1] + u[2] * u[2]).sqrt().max(1e-9);
                [0, 1, 2].map(|k| centre[k] + 4.0 * n as f64 * u[k] / l)
            } else {
                [0, 1, 2].map(|k| b[k] + rnd() * (b[k + 3] - b[k]))
            };
            let mut d = [target[0] - o[0], target[1] - o[1], target[2] - o[2] + 0.37];
            let l = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            d = d.map(|x| x / l);
            let ray = TraversalRay::new(o, d);
            for per_segment in [false, true] {
                let opts = TraverseOptions {
                    per_segment,
                    ..Default::default()
                };
                let a = steps(&vr, &ray, opts);
                let f = steps(&vf, &ray, opts);
                assert_eq!(format!("{a:?}"), format!("{f:?}"), "ray {r}: {o:?} {d:?}");
                segments += a.len();
            }
            for cull in [Cull::FrontFacing, Cull::BackFacing, Cull::None] {
                let tri = |j: u32| corners(&moved, tris[j as usize]);
                let a = refit.trace(tri, o, d, 0.0, f64::INFINITY, cull);
                let f = fresh.trace(tri, o, d, 0.0, f64::INFINITY, cull);
                assert_eq!(
                    a.map(|h| (h.tri, h.t.to_bits())),
                    f.map(|h| (h.tri, h.t.to_bits())),
                    "ray {r}, {cull:?}"
                );
            }
        }
        // Rays that mostly miss would prove little.
        assert!(segments > 600, "only {segments} steps");
    }

    #[test]
    fn refit_with_other_triangles_is_refused_and_changes_nothing() {
        let c = grid(2);
        let topo = shellmarch_topology::build(&c).unwrap();
        let tris: Vec<[u32; 3]> = topo.shell.tris.iter().map(|t| t.v).collect();
        let mut bvh = ShellBvh::build(&c.positions, &tris);
        let tree = |b: &ShellBvh| {
            let nodes: Vec<u8> = bytemuck::cast_slice(&b.bvh.nodes).to_vec();
            (
                nodes,
                b.bvh.primitive_indices.clone(),
                b.origin.map(f64::to_bits),
            )
        };
        let before = tree(&bvh);
        assert_eq!(
            bvh.refit(&c.positions, &tris[1..]),
            Err(RefitError::TriangleCount {
                got: tris.len() - 1,
                want: tris.len()
            })
        );
        let moved: Vec<[f64; 3]> = c.positions[..5].iter().map(|p| deform(*p, 2.0)).collect();
        assert!(matches!(
            bvh.refit(&moved, &tris),
            Err(RefitError::Vertex { limit: 5, .. })
        ));
        assert!(tree(&bvh) == before, "a refused refit changed the tree");
    }
}
