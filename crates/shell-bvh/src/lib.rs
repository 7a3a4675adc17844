//! # shellmarch-shell-bvh — find where rays cross a cluster's shell
//!
//! A cluster's *shell* is its boundary, as outward-facing triangles (from `shellmarch-topology`).
//! This crate builds a BVH over those triangles and answers the two queries that shell traversal
//! (paper §III-B) needs: the nearest **exit** face along a ray (front faces culled) and, tracing
//! back from there, the nearest **entry** face.
//!
//! Design choices:
//! - The tree is an obvhs BVH2 over f32 boxes of the triangles relative to the cluster's own
//!   origin, each box padded by a few ulps so rounding can never drop a triangle from the
//!   traversal. The triangle test itself runs in **f64 in camera-relative coordinates**, so the
//!   f32 tree only prunes and never decides a hit.
//! - The tree holds no copy of the triangles: a query's test reads a triangle's vertices from
//!   the shell's own f64 positions through its vertex ids ([`corners`],
//!   [`traverse::ShellView::triangle`]), so the BVH costs its nodes and triangle order only.
//! - Culling convention (the same as Vulkan's, measured on lavapipe, see TOOLCHAIN.md): a triangle
//!   is *front-facing* when `dot(dir, (v1−v0)×(v2−v0)) < 0`. Shell triangles are counter-clockwise
//!   seen from outside, so front faces are where a ray enters the cluster.
//! - Edges are inclusive with a tiny relative slack: a ray through a shell edge or vertex hits at
//!   least one of the triangles sharing it (a double hit is harmless: the nearest is taken).
//!
//! GPU layouts: [`gpu`] flattens the tree for the compute-shader walk (acceleration structures are
//! built from the same triangles by `shellmarch-gpu`).
//!
//! ```
//! use shellmarch_shell_bvh::{corners, ShellBvh, Cull};
//! // One triangle in the z = 0 plane, normal +z (counter-clockwise seen from +z).
//! let pos = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
//! let tris = [[0, 1, 2]];
//! let bvh = ShellBvh::build(&pos, &tris);
//! // The tree holds no triangles: the queries read them from the shell's positions.
//! let tri = |j: u32| corners(&pos, tris[j as usize]);
//! // A ray going +z leaves through it (normal along the ray: back-facing, kept by front culling).
//! let hit = bvh.trace(tri, [0.2, 0.2, -1.0], [0.0, 0.0, 1.0], 0.0, f64::INFINITY, Cull::FrontFacing);
//! assert_eq!(hit.map(|h| h.tri), Some(0));
//! assert!((hit.unwrap().t - 1.0).abs() < 1e-12);
//! // Going −z it would enter through it: culled.
//! assert!(bvh.trace(tri, [0.2, 0.2, 1.0], [0.0, 0.0, -1.0], 0.0, f64::INFINITY, Cull::FrontFacing).is_none());
//! ```

mod build;
pub mod gpu;
mod refit;
pub mod traverse;

pub use refit::RefitError;

use glam::Vec3A;
use obvhs::bvh2::Bvh2;
use obvhs::ray::{Ray, RayHit};

/// Which faces a trace ignores.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Cull {
    /// Ignore faces whose outward normal points against the ray (`dot(dir, n) < 0`): finds exits.
    FrontFacing,
    /// Ignore faces whose outward normal points along the ray: finds entries.
    BackFacing,
    None,
}

/// A hit: the triangle's index in the shell and the ray parameter.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    pub tri: u32,
    pub t: f64,
}

impl Hit {
    /// The traversal's order of hits: nearer first, equal distances by triangle index (so the
    /// result never depends on the order the tree is walked in).
    #[inline]
    pub fn before(&self, other: &Hit) -> bool {
        self.t < other.t || (self.t == other.t && self.tri < other.tri)
    }
}

/// The world positions of triangle `t`'s vertices (`t` indexes `positions`).
#[inline]
pub fn corners(positions: &[[f64; 3]], t: [u32; 3]) -> [[f64; 3]; 3] {
    [
        positions[t[0] as usize],
        positions[t[1] as usize],
        positions[t[2] as usize],
    ]
}

/// BVH over one cluster's shell. It holds the tree only (boxes and triangle order), no copy of
/// the triangles: the queries read the triangles' vertices from the shell's own positions and
/// vertex ids (the ones the tree was built or last refitted over), through the caller's test.
pub struct ShellBvh {
    bvh: Bvh2,
    origin: [f64; 3],
}

impl ShellBvh {
    /// Number of triangles the tree was built over.
    pub fn len(&self) -> usize {
        self.bvh.primitive_indices.len()
    }
    pub fn is_empty(&self) -> bool {
        self.bvh.primitive_indices.is_empty()
    }

    /// Heap bytes held: the nodes and the triangle order (allocated capacity, with obvhs'
    /// optional maps, which the build leaves empty); the triangles themselves are the shell's.
    pub fn bytes(&self) -> usize {
        let b = &self.bvh;
        b.nodes.capacity() * std::mem::size_of::<obvhs::bvh2::node::Bvh2Node>()
            + (b.primitive_indices.capacity()
                + b.primitive_indices_freelist.capacity()
                + b.primitives_to_nodes.capacity()
                + b.parents.capacity())
                * 4
    }

    /// Nearest hit along `o + t·d` as decided by `test(tri) -> Option<distance>`: the BVH only
    /// prunes boxes (with a padded f32 ray), the caller's exact test decides. `distance` is the
    /// ray parameter from `o` along `d` (unit), and must be ≥ 0; hits are returned nearest first,
    /// ties by triangle index.
    pub fn trace_with(
        &self,
        o: [f64; 3],
        d: [f64; 3],
        test: impl FnMut(u32) -> Option<f64>,
    ) -> Option<Hit> {
        self.trace_with_range(o, d, 0.0, f64::INFINITY, test)
    }

    /// [`Self::trace_with`] where `test` accepts only distances in [tmin, tmax]: boxes wholly
    /// outside that range (padded outward by 1e-5 of the distances and of the f32 ray origin's
    /// magnitude, far more than f32 rounding) are not visited. The range only prunes; `test`
    /// must still reject what lies outside it. A ray that resumes behind earlier segments
    /// (tmin = the previous exit) no longer re-walks every box in front of it.
    pub fn trace_with_range(
        &self,
        o: [f64; 3],
        d: [f64; 3],
        tmin: f64,
        tmax: f64,
        mut test: impl FnMut(u32) -> Option<f64>,
    ) -> Option<Hit> {
        if self.is_empty() || tmin.partial_cmp(&tmax).is_none_or(|o| o.is_gt()) {
            return None;
        }
        let f32_origin = |p: [f64; 3]| {
            Vec3A::new(
                (p[0] - self.origin[0]) as f32,
                (p[1] - self.origin[1]) as f32,
                (p[2] - self.origin[2]) as f32,
            )
        };
        let mag = f32_origin(o).abs().max_element() as f64;
        let pad = |t: f64| 1e-5 * (t.abs() + mag) + 1e-6;
        // obvhs prunes boxes behind the ray origin but not behind `Ray::tmin`, so the f32 ray
        // starts at the padded tmin (in f64) and its distances are shifted by `lo`.
        let lo = if tmin > 0.0 {
            (tmin - pad(tmin)).max(0.0)
        } else {
            0.0
        };
        let start = [o[0] + lo * d[0], o[1] + lo * d[1], o[2] + lo * d[2]];
        let rd = Vec3A::new(d[0] as f32, d[1] as f32, d[2] as f32);
        let hi = if tmax.is_finite() {
            (tmax + pad(tmax) - lo) as f32
        } else {
            f32::INFINITY
        };
        let ray = Ray::new(f32_origin(start), rd, 0.0, hi);
        let mut best: Option<Hit> = None;
        let mut rh = RayHit::none();
        self.bvh.ray_traverse(ray, &mut rh, |_r, id| {
            let tri = self.bvh.primitive_indices[id];
            if let Some(t) = test(tri) {
                let h = Hit { tri, t };
                if best.is_none_or(|b| h.before(&b)) {
                    best = Some(h);
                }
            }
            match best {
                Some(b) => {
                    let cut = (b.t * (1.0 + 1e-5)).abs() + 1e-6 * b.t.abs().max(1.0) + pad(lo);
                    ((cut - lo) as f32).min(hi)
                }
                None => hi,
            }
        });
        best
    }

    /// Calls `visit` once for every triangle whose box the padded f32 ray `o + t·d` meets
    /// for t in [tmin, tmax] (the same padding as [`Self::trace_with_range`]; no early cut):
    /// every triangle an exact test could accept in that range, each once. The renderer
    /// collects a ray's crossings of a cluster's shell in one walk this way.
    pub fn visit_range(
        &self,
        o: [f64; 3],
        d: [f64; 3],
        tmin: f64,
        tmax: f64,
        mut visit: impl FnMut(u32),
    ) {
        self.trace_with_range(o, d, tmin, tmax, |tri| {
            visit(tri);
            None
        });
    }

    /// Nearest hit with `tmin < t < tmax` along `o + t·d` (world coordinates, f64) by
    /// [`intersect`], the triangles' vertices given by `triangle(shell index)` (e.g.
    /// `|j| corners(positions, tris[j as usize])` over the positions and triangles the tree was
    /// built over).
    pub fn trace(
        &self,
        triangle: impl Fn(u32) -> [[f64; 3]; 3],
        o: [f64; 3],
        d: [f64; 3],
        tmin: f64,
        tmax: f64,
        cull: Cull,
    ) -> Option<Hit> {
        self.trace_with(o, d, |tri| {
            intersect(&triangle(tri), o, d, cull).filter(|&t| t > tmin && t < tmax)
        })
    }
}

/// f64 ray/triangle test with culling; inclusive edges with a relative slack of 1e-12.
pub fn intersect(tri: &[[f64; 3]; 3], o: [f64; 3], d: [f64; 3], cull: Cull) -> Option<f64> {
    let sub = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let cross = |a: [f64; 3], b: [f64; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    // Camera-relative vertices keep precision for far-from-origin meshes.
    let a = sub(tri[0], o);
    let b = sub(tri[1], o);
    let c = sub(tri[2], o);
    let n = cross(sub(b, a), sub(c, a));
    let dn = dot(d, n);
    match cull {
        Cull::FrontFacing if dn < 0.0 => return None,
        Cull::BackFacing if dn > 0.0 => return None,
        _ => {}
    }
    if dn == 0.0 {
        return None;
    }
    // Barycentrics via scalar triple products (signed volumes with the ray).
    let w0 = dot(d, cross(b, c));
    let w1 = dot(d, cross(c, a));
    let w2 = dot(d, cross(a, b));
    let sum = w0 + w1 + w2;
    let slack = -1e-12 * (w0.abs() + w1.abs() + w2.abs());
    let inside = if sum > 0.0 {
        w0 >= slack && w1 >= slack && w2 >= slack
    } else {
        -w0 >= slack && -w1 >= slack && -w2 >= slack
    };
    if !inside {
        return None;
    }
    let t = dot(a, n) / dn;
    t.is_finite().then_some(t)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Unit cube shell, 12 triangles, counter-clockwise from outside.
    fn cube() -> (Vec<[f64; 3]>, Vec<[u32; 3]>) {
        let p: Vec<[f64; 3]> = (0..8)
            .map(|i| [(i & 1) as f64, ((i >> 1) & 1) as f64, ((i >> 2) & 1) as f64])
            .collect();
        // quads CCW from outside, bit-indexed vertices
        let quads = [
            [0, 2, 3, 1],
            [4, 5, 7, 6],
            [0, 1, 5, 4],
            [2, 6, 7, 3],
            [0, 4, 6, 2],
            [1, 3, 7, 5],
        ];
        let mut t = Vec::new();
        for q in quads {
            t.push([q[0], q[1], q[2]]);
            t.push([q[0], q[2], q[3]]);
        }
        (p, t)
    }

    #[test]
    fn exit_and_entry_of_a_cube_match_the_analytic_chord() {
        let (p, t) = cube();
        let bvh = ShellBvh::build(&p, &t);
        let tri = |j: u32| corners(&p, t[j as usize]);
        let mut state = 12345u64;
        let mut rnd = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        for _ in 0..2000 {
            let o = [-2.0, rnd() * 3.0 - 1.0, rnd() * 3.0 - 1.0];
            let target = [0.5, rnd(), rnd()];
            let mut d = [target[0] - o[0], target[1] - o[1], target[2] - o[2]];
            let l = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            d.iter_mut().for_each(|x| *x /= l);
            // Slab method: independent analytic chord.
            let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
            for k in 0..3 {
                let a = (0.0 - o[k]) / d[k];
                let b = (1.0 - o[k]) / d[k];
                t0 = t0.max(a.min(b));
                t1 = t1.min(a.max(b));
            }
            let exit = bvh
                .trace(tri, o, d, 0.0, f64::INFINITY, Cull::FrontFacing)
                .expect("ray aimed at the cube");
            assert!((exit.t - t1).abs() < 1e-12, "exit {} vs {}", exit.t, t1);
            let po = [
                o[0] + exit.t * d[0],
                o[1] + exit.t * d[1],
                o[2] + exit.t * d[2],
            ];
            let back = bvh
                .trace(
                    tri,
                    po,
                    [-d[0], -d[1], -d[2]],
                    0.0,
                    exit.t,
                    Cull::FrontFacing,
                )
                .expect("entry");
            assert!(
                (exit.t - back.t - t0).abs() < 1e-12,
                "entry {} vs {}",
                exit.t - back.t,
                t0
            );
        }
    }

    #[test]
    fn rays_through_shared_edges_and_vertices_still_hit() {
        let (p, t) = cube();
        let bvh = ShellBvh::build(&p, &t);
        let tri = |j: u32| corners(&p, t[j as usize]);
        // Through the diagonal edge of the x = 1 face and through corner-adjacent edges.
        for target in [
            [1.0, 0.5, 0.5],
            [1.0, 0.0, 0.5],
            [1.0, 1.0, 1.0],
            [1.0, 0.25, 0.25],
        ] {
            let o = [0.5, 0.5, 0.5];
            let d0 = [target[0] - o[0], target[1] - o[1], target[2] - o[2]];
            let l = (d0.iter().map(|x| x * x).sum::<f64>()).sqrt();
            let d = [d0[0] / l, d0[1] / l, d0[2] / l];
            let h = bvh.trace(tri, o, d, 0.0, f64::INFINITY, Cull::FrontFacing);
            assert!(
                h.is_some_and(|h| (h.t - l).abs() < 1e-12),
                "missed {target:?}: {h:?}"
            );
        }
    }

    #[test]
    fn far_from_origin_keeps_precision() {
        let (mut p, t) = cube();
        for q in &mut p {
            for x in q.iter_mut() {
                *x += 1e5;
            }
        }
        let bvh = ShellBvh::build(&p, &t);
        let tri = |j: u32| corners(&p, t[j as usize]);
        let o = [1e5 - 3.0, 1e5 + 0.3, 1e5 + 0.7];
        let h = bvh
            .trace(
                tri,
                o,
                [1.0, 0.0, 0.0],
                0.0,
                f64::INFINITY,
                Cull::FrontFacing,
            )
            .unwrap();
        assert!((h.t - 4.0).abs() < 1e-9, "{}", h.t);
    }

    /// `trace_with_range` prunes boxes outside [tmin, tmax] but finds exactly what the unpruned
    /// `trace_with` finds with the same range filter: 40 cubes in a row (480 triangles), rays
    /// along the row with jitter, every successive tmin a previous hit (as the renderer
    /// resumes behind its last exit), at the origin and translated by 1e5.
    #[test]
    fn range_pruning_finds_what_the_full_walk_finds() {
        let (cp, ct) = cube();
        for shift in [0.0, 1e5] {
            let (mut p, mut t) = (Vec::new(), Vec::new());
            for k in 0..40u32 {
                for q in &cp {
                    p.push([q[0] + 2.0 * k as f64 + shift, q[1] + shift, q[2] + shift]);
                }
                for tr in &ct {
                    t.push([tr[0] + 8 * k, tr[1] + 8 * k, tr[2] + 8 * k]);
                }
            }
            let bvh = ShellBvh::build(&p, &t);
            let tri = |j: u32| corners(&p, t[j as usize]);
            let mut x = 0x2545_f491_4f6c_dd1du64;
            let mut rnd = || {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                (x >> 11) as f64 / (1u64 << 53) as f64
            };
            let mut hits = 0;
            for _ in 0..200 {
                let o = [-3.0 + shift, rnd() + shift, rnd() + shift];
                let mut d = [1.0, 0.02 * (rnd() - 0.5), 0.02 * (rnd() - 0.5)];
                let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                d = [d[0] / n, d[1] / n, d[2] / n];
                let mut tmin = 0.0;
                for _ in 0..100 {
                    let tmax = tmin + 10.0 * rnd() + 0.5;
                    let filt = |j: u32| {
                        intersect(&tri(j), o, d, Cull::BackFacing)
                            .filter(|&tt| tt > tmin && tt <= tmax)
                    };
                    let full = bvh.trace_with(o, d, filt);
                    let pruned = bvh.trace_with_range(o, d, tmin, tmax, filt);
                    assert_eq!(
                        full.map(|h| (h.tri, h.t.to_bits())),
                        pruned.map(|h| (h.tri, h.t.to_bits())),
                        "shift {shift}, o {o:?}, d {d:?}, range [{tmin}, {tmax}]"
                    );
                    match full {
                        Some(h) => {
                            hits += 1;
                            tmin = h.t;
                        }
                        None => tmin = tmax,
                    }
                    if tmin > 90.0 {
                        break;
                    }
                }
            }
            assert!(hits > 2000, "only {hits} hits: the test would prove little");
        }
    }
}
