//! A GPU-walkable layout of a [`ShellBvh`]: flat nodes and triangles in BVH leaf order, f32
//! relative to the cluster's GPU origin (`shellmarch_mesh::GpuFrame`), as the compute-shader walk
//! in `shaders/traverse_bvh.wgsl` reads them.
//!
//! - [`BvhNode`] (32 bytes) is obvhs' `Bvh2Node` without its metadata: an inner node
//!   (`count == 0`) has its children at `first` and `first + 1`; a leaf has triangles
//!   `first .. first + count` of [`GpuBvhLayout::tris`]. Node 0 is the root. Boxes are rebuilt
//!   from the f32 vertices the GPU sees and padded like the CPU boxes (1e-5 relative), so no
//!   rounding of the box or of the ray can prune a triangle that the exact test would keep.
//! - [`BvhTri`] (64 bytes) holds the three vertices (f32, relative to the origin), each with the
//!   order-preserving rank of its global id in the cluster (the tie rule of
//!   `shellmarch_march::edge_pos` compares global ids; ranks compare the same way and fit a u32),
//!   the packed element record and VTK face behind the triangle, and its index in the shell.
//!
//! [`GpuBvhLayout::trace_with`] walks the flat layout on the CPU the way the shader does (ordered
//! stack walk, nearest first); it must give the same hits as [`ShellBvh::trace_with`].

use crate::{Hit, ShellBvh};
use bytemuck::{Pod, Zeroable};
use core::mem::{offset_of, size_of};

/// One BVH node (WGSL `BvhNode` in `shaders/traverse_bvh.wgsl`, 32 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct BvhNode {
    /// Box minimum, relative to the layout's origin.
    pub lo: [f32; 3],
    /// Triangles in this leaf; 0 for an inner node.
    pub count: u32,
    /// Box maximum.
    pub hi: [f32; 3],
    /// Inner: index of the left child (the right one follows it). Leaf: first triangle.
    pub first: u32,
}
const _: () = assert!(size_of::<BvhNode>() == 32);
const _: () = assert!(offset_of!(BvhNode, hi) == 16);

/// One shell triangle in leaf order (WGSL `BvhTri`, 64 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct BvhTri {
    /// Vertex 0 relative to the origin.
    pub v0: [f32; 3],
    /// Rank of vertex 0's global id in the cluster.
    pub g0: u32,
    /// Vertex 1.
    pub v1: [f32; 3],
    /// Rank of vertex 1's global id.
    pub g1: u32,
    /// Vertex 2.
    pub v2: [f32; 3],
    /// Rank of vertex 2's global id.
    pub g2: u32,
    /// Packed element record behind the triangle.
    pub rec: u32,
    /// VTK face of that element.
    pub face: u32,
    /// Index of the triangle in the shell (ties between equal t go to the smaller one).
    pub shell: u32,
    /// Padding.
    pub pad: u32,
}
const _: () = assert!(size_of::<BvhTri>() == 64);
const _: () = assert!(offset_of!(BvhTri, v1) == 16);
const _: () = assert!(offset_of!(BvhTri, v2) == 32);
const _: () = assert!(offset_of!(BvhTri, rec) == 48);

/// What the layout needs to know about shell triangle `j` besides its position.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TriAttrs {
    /// Global-id ranks of the three vertices (see [`gid_ranks`]).
    pub gid_rank: [u32; 3],
    /// Packed element record.
    pub rec: u32,
    /// VTK face.
    pub face: u32,
}

/// Order-preserving ranks of global ids: `rank[i] < rank[j]` iff `ids[i] < ids[j]`, equal ids get
/// equal ranks.
pub fn gid_ranks(ids: &[u64]) -> Vec<u32> {
    let mut sorted: Vec<u64> = ids.to_vec();
    sorted.sort_unstable();
    sorted.dedup();
    ids.iter()
        .map(|g| sorted.binary_search(g).expect("id is in the list") as u32)
        .collect()
}

/// A flat BVH ready for upload.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GpuBvhLayout {
    /// World position that the f32 coordinates are relative to.
    pub origin: [f64; 3],
    /// Nodes, root first; empty for an empty shell.
    pub nodes: Vec<BvhNode>,
    /// Triangles in leaf order.
    pub tris: Vec<BvhTri>,
    /// Longest root-to-leaf path (nodes); the ordered walk needs at most `depth` stack entries.
    pub depth: u32,
}

/// The next f32 up or down (`f32::next_up` is newer than the MSRV); finite inputs only.
fn step(x: f32, up: bool) -> f32 {
    if x == 0.0 {
        let tiny = f32::from_bits(1);
        return if up { tiny } else { -tiny };
    }
    let b = x.to_bits();
    f32::from_bits(if (x > 0.0) == up { b + 1 } else { b - 1 })
}

/// Pads a box coordinate outward like the CPU boxes (1e-5 relative to the value and extent).
fn pad(lo: f64, hi: f64) -> (f32, f32) {
    let p = |x: f64| 1e-5 * x.abs().max(1e-30) + 1e-30;
    let e = p(hi - lo);
    let l = lo - p(lo) - e;
    let h = hi + p(hi) + e;
    // Round outward: f32 of a value can land on either side.
    let mut lf = l as f32;
    if lf as f64 > l {
        lf = step(lf, false);
    }
    let mut hf = h as f32;
    if (hf as f64) < h {
        hf = step(hf, true);
    }
    (lf, hf)
}

impl GpuBvhLayout {
    /// Flattens `bvh` with the world positions of shell triangle j's vertices from
    /// `triangle(j)` (the positions and triangles the tree was built over, e.g.
    /// `|j| corners(positions, tris[j as usize])`), mapped by `to_gpu` (world → f32 relative
    /// to `origin`, e.g. `GpuFrame::to_gpu`), and per-triangle attributes from
    /// `attrs(shell index)`.
    pub fn build(
        bvh: &ShellBvh,
        triangle: impl Fn(u32) -> [[f64; 3]; 3],
        origin: [f64; 3],
        to_gpu: impl Fn([f64; 3]) -> [f32; 3],
        attrs: impl Fn(u32) -> TriAttrs,
    ) -> GpuBvhLayout {
        let b = &bvh.bvh;
        if bvh.is_empty() || b.nodes.is_empty() {
            return GpuBvhLayout {
                origin,
                ..Default::default()
            };
        }
        let tris: Vec<BvhTri> = b
            .primitive_indices
            .iter()
            .map(|&j| {
                let p = triangle(j);
                let a = attrs(j);
                BvhTri {
                    v0: to_gpu(p[0]),
                    g0: a.gid_rank[0],
                    v1: to_gpu(p[1]),
                    g1: a.gid_rank[1],
                    v2: to_gpu(p[2]),
                    g2: a.gid_rank[2],
                    rec: a.rec,
                    face: a.face,
                    shell: j,
                    pad: 0,
                }
            })
            .collect();
        let mut nodes: Vec<BvhNode> = b
            .nodes
            .iter()
            .map(|n| BvhNode {
                lo: [0.0; 3],
                count: n.prim_count,
                hi: [0.0; 3],
                first: n.first_index,
            })
            .collect();
        // Boxes bottom-up from the f32 vertices (iterative post-order), in f64 then padded.
        let mut boxes = vec![
            [
                f64::INFINITY,
                f64::INFINITY,
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::NEG_INFINITY,
                f64::NEG_INFINITY
            ];
            nodes.len()
        ];
        let mut depth = 0u32;
        let mut stack: Vec<(u32, u32, bool)> = vec![(0, 1, false)];
        while let Some((ni, d, done)) = stack.pop() {
            depth = depth.max(d);
            let n = nodes[ni as usize];
            if n.count > 0 {
                let bx = &mut boxes[ni as usize];
                for t in &tris[n.first as usize..(n.first + n.count) as usize] {
                    for v in [t.v0, t.v1, t.v2] {
                        for k in 0..3 {
                            bx[k] = bx[k].min(v[k] as f64);
                            bx[k + 3] = bx[k + 3].max(v[k] as f64);
                        }
                    }
                }
            } else if done {
                let (l, r) = (boxes[n.first as usize], boxes[n.first as usize + 1]);
                let bx = &mut boxes[ni as usize];
                for k in 0..3 {
                    bx[k] = l[k].min(r[k]);
                    bx[k + 3] = l[k + 3].max(r[k + 3]);
                }
            } else {
                stack.push((ni, d, true));
                stack.push((n.first, d + 1, false));
                stack.push((n.first + 1, d + 1, false));
            }
        }
        for (n, bx) in nodes.iter_mut().zip(&boxes) {
            for k in 0..3 {
                let (l, h) = pad(bx[k], bx[k + 3]);
                n.lo[k] = l;
                n.hi[k] = h;
            }
        }
        GpuBvhLayout {
            origin,
            nodes,
            tris,
            depth,
        }
    }

    /// Bytes on the device.
    pub fn bytes(&self) -> usize {
        self.nodes.len() * size_of::<BvhNode>() + self.tris.len() * size_of::<BvhTri>()
    }

    /// Nearest hit along `o + t·d` (world, `d` unit) decided by `test(leaf index)` returning the
    /// ray parameter; ties go to the smaller shell index. The same ordered stack walk as the
    /// shader, with f64 slabs against the f32 boxes; [`Hit::tri`] is the *shell* index.
    pub fn trace_with(
        &self,
        o: [f64; 3],
        d: [f64; 3],
        mut test: impl FnMut(u32) -> Option<f64>,
    ) -> Option<Hit> {
        if self.nodes.is_empty() {
            return None;
        }
        let ro = [
            o[0] - self.origin[0],
            o[1] - self.origin[1],
            o[2] - self.origin[2],
        ];
        let inv = d.map(|x| 1.0 / if x == 0.0 { 1e-300 } else { x });
        let slab = |n: &BvhNode| -> Option<f64> {
            let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
            for k in 0..3 {
                let a = (n.lo[k] as f64 - ro[k]) * inv[k];
                let b = (n.hi[k] as f64 - ro[k]) * inv[k];
                t0 = t0.max(a.min(b));
                t1 = t1.min(a.max(b));
            }
            (t1 >= t0 && t1 >= 0.0).then_some(t0)
        };
        let mut best: Option<Hit> = None;
        let bound = |best: &Option<Hit>| match best {
            Some(b) => b.t * (1.0 + 1e-9) + 1e-9,
            None => f64::INFINITY,
        };
        let mut stack: Vec<(u32, f64)> = Vec::with_capacity(self.depth as usize + 1);
        if let Some(t) = slab(&self.nodes[0]) {
            stack.push((0, t));
        }
        while let Some((ni, tnear)) = stack.pop() {
            if tnear > bound(&best) {
                continue;
            }
            let n = &self.nodes[ni as usize];
            if n.count > 0 {
                for k in n.first..n.first + n.count {
                    if let Some(t) = test(k) {
                        let tri = self.tris[k as usize].shell;
                        if best.is_none_or(|b| t < b.t || (t == b.t && tri < b.tri)) {
                            best = Some(Hit { tri, t });
                        }
                    }
                }
                continue;
            }
            let (l, r) = (n.first, n.first + 1);
            let (tl, tr) = (slab(&self.nodes[l as usize]), slab(&self.nodes[r as usize]));
            // Farther child first on the stack, so the nearer is visited first.
            let mut kids = [(l, tl), (r, tr)];
            if tl.unwrap_or(f64::INFINITY) < tr.unwrap_or(f64::INFINITY) {
                kids.swap(0, 1);
            }
            for (c, t) in kids {
                if let Some(t) = t {
                    stack.push((c, t));
                }
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{corners, intersect, Cull};

    #[test]
    fn f32_steps_are_one_ulp() {
        for x in [1.0f32, -1.0, 3.5e-3, -7e12, 0.0] {
            let (u, d) = (step(x, true), step(x, false));
            assert!(u > x && d < x, "{x}: {d} {u}");
            assert_eq!(step(u, false), x);
            if x != 0.0 {
                assert_eq!(step(d, true), x);
            }
        }
    }

    #[test]
    fn ranks_preserve_order() {
        assert_eq!(
            gid_ranks(&[50, 7, 50, 1_000_000_000_000, 8]),
            vec![2, 0, 2, 3, 1]
        );
    }

    #[test]
    fn flat_walk_equals_obvhs_walk_on_a_sphere_far_from_the_origin() {
        // Icosphere-ish: a lat-long sphere of triangles, shifted far from zero.
        let (nu, nv) = (24, 12);
        let c = [1e4, -3e3, 7.0];
        let mut p = Vec::new();
        for j in 0..=nv {
            for i in 0..nu {
                let th = std::f64::consts::PI * j as f64 / nv as f64;
                let ph = 2.0 * std::f64::consts::PI * i as f64 / nu as f64;
                p.push([
                    c[0] + th.sin() * ph.cos(),
                    c[1] + th.sin() * ph.sin(),
                    c[2] + th.cos(),
                ]);
            }
        }
        let mut t = Vec::new();
        for j in 0..nv {
            for i in 0..nu {
                let a = (j * nu + i) as u32;
                let b = (j * nu + (i + 1) % nu) as u32;
                let (cc, d) = (a + nu as u32, b + nu as u32);
                t.push([a, cc, d]);
                t.push([a, d, b]);
            }
        }
        let bvh = ShellBvh::build(&p, &t);
        let origin = [1e4, -3e3, 8.0];
        let to_gpu = |x: [f64; 3]| {
            [
                (x[0] - origin[0]) as f32,
                (x[1] - origin[1]) as f32,
                (x[2] - origin[2]) as f32,
            ]
        };
        let tri = |j: u32| corners(&p, t[j as usize]);
        let flat = GpuBvhLayout::build(&bvh, tri, origin, to_gpu, |_| TriAttrs::default());
        assert_eq!(flat.tris.len(), t.len());
        let mut s = 99u64;
        let mut rnd = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut hits = 0;
        for _ in 0..3000 {
            let o = [
                c[0] + 4.0 * rnd() - 2.0,
                c[1] + 4.0 * rnd() - 2.0,
                c[2] + 4.0 * rnd() - 2.0,
            ];
            let tg = [c[0] + rnd() - 0.5, c[1] + rnd() - 0.5, c[2] + rnd() - 0.5];
            let mut d = [tg[0] - o[0], tg[1] - o[1], tg[2] - o[2]];
            let l = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            d.iter_mut().for_each(|x| *x /= l);
            for cull in [Cull::FrontFacing, Cull::BackFacing, Cull::None] {
                let test = |j: u32| intersect(&tri(j), o, d, cull).filter(|&t| t > 0.0);
                let want = bvh.trace_with(o, d, test);
                let got = flat.trace_with(o, d, |k| test(flat.tris[k as usize].shell));
                assert_eq!(got, want, "ray {o:?} {d:?} {cull:?}");
                hits += want.is_some() as u32;
            }
        }
        assert!(hits > 3000, "too few hits to mean anything: {hits}");
    }
}
