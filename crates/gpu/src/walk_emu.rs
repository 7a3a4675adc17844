//! A CPU emulation of the compute-shader walk `shaders/traverse_bvh.wgsl` (its exact walk is
//! `exact_walk` of `shaders/traverse_common.wgsl`, which the RT pipeline and ray queries run on
//! the windows their hardware hits stand for), operation for
//! operation in f32 (same ray frame, same projection, the same exact edge test, the same slab
//! test, the same ordered walk and exit/entry loop), for diagnosing the GPU traversals without a
//! GPU: `crates/gpu/benches/traversal.rs` runs it on every ray (`--cpu-variants emu,emu_fma`) and
//! compares it with the f64 CPU traversal as it compares the GPU rows.
//!
//! Rust does not contract `a * b + c` into a fused multiply-add, so [`Fma::None`] is the shader
//! as written (what lavapipe computes where LLVM does not contract either); [`Fma::Contract`]
//! contracts the projection's dot products and the crossing's 2×2 determinants the way a GPU
//! compiler may (the NVIDIA driver does contract; its exact choices are not visible, so this is
//! one plausible contraction, not the H100's bits).

use shellmarch_shell_bvh::gpu::{BvhNode, BvhTri, GpuBvhLayout};

/// `INF` of the shader.
pub const INF: f32 = 3.0e38;
use crate::consts::search::{KIND_ENTRY, KIND_EXIT, KIND_NONE};
const STACK: usize = 64;

/// Whether products feeding sums are fused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Fma {
    /// As written (separately rounded products and sums).
    None,
    /// Dot products and determinants contracted into fused multiply-adds.
    Contract,
    /// As written, but the crossing's t = n / s computed as n · (1 / s) (two roundings: Vulkan
    /// only requires 2.5 ulp for a division, and GPUs divide through a reciprocal).
    Reciprocal,
}

/// One segment of the emulated walk (shell indices of the entry and exit triangles).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EmuSeg {
    /// Entry t (0 for an eye-inside segment).
    pub t_in: f32,
    /// Exit t.
    pub t_exit: f32,
    /// Shell index of the entry triangle (`u32::MAX` with the eye inside).
    pub tri_in: u32,
    /// Shell index of the exit triangle.
    pub tri_exit: u32,
}

/// Margins of one ray's exit/entry loop (for diagnosis): how close the f32 entry t's came to
/// falling out of the entry window `[t_prev − eps, t_exit − eps)`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EmuStats {
    /// Exits after the first with no entry in the window (the segment is dropped: a hole).
    pub holes: u32,
    /// Entries found below the previous exit (t_in clamped to it).
    pub below_prev: u32,
    /// Largest (t_prev − t_entry) / eps over the entries found (1 = at the window's edge).
    pub max_below_ratio: f32,
    /// Holes that a window down to t_prev − slack(t_prev) would have closed.
    pub holes_closed_by_slack: u32,
    /// Entries within 1e-6·t before their exit while another entry lies between the previous
    /// exit and them: two entries between consecutive exits, which a closed shell cannot have
    /// (the nearer one belongs after the exit: f32 t's of a touching exit and entry in the wrong
    /// order by more than the touch epsilon).
    pub flips: u32,
}

/// The ray of `make_ray`.
#[derive(Clone, Copy, Debug)]
struct Ray {
    o: [f32; 3],
    d: [f32; 3],
    u: [f32; 3],
    v: [f32; 3],
    inv: [f32; 3],
}

fn make_ray(o: [f32; 3], d: [f32; 3]) -> Ray {
    let sign: f32 = if d[2] < 0.0 { -1.0 } else { 1.0 };
    let a = -1.0 / (sign + d[2]);
    let b = d[0] * d[1] * a;
    let u = [1.0 + sign * d[0] * d[0] * a, sign * b, -sign * d[0]];
    let v = [b, sign + d[1] * d[1] * a, -d[1]];
    let dd = d.map(|x| if x == 0.0 { 1e-30 } else { x });
    Ray {
        o,
        d,
        u,
        v,
        inv: dd.map(|x| 1.0 / x),
    }
}

/// The per-cluster walk of `traverse_bvh.wgsl` over one layout.
pub struct Walker<'a> {
    nodes: &'a [BvhNode],
    tris: &'a [BvhTri],
    /// Eye relative to the layout's origin (f32, as `TravParams::eye`).
    pub eye: [f32; 3],
    /// `TravParams::ray_pad`.
    pub ray_pad: f32,
    fma: Fma,
    max_segments: u32,
}

impl<'a> Walker<'a> {
    /// The walk over `layout` for an eye at world position `eye`, with the push constants the
    /// host computes (`GpuShell::params`: eye relative to the origin in f64 then f32, the box
    /// padding from the eye's and the root box's magnitudes).
    pub fn new(layout: &'a GpuBvhLayout, eye: [f64; 3], fma: Fma) -> Walker<'a> {
        let e = [
            eye[0] - layout.origin[0],
            eye[1] - layout.origin[1],
            eye[2] - layout.origin[2],
        ];
        let far = e.iter().fold(0f64, |m, x| m.max(x.abs()));
        let extent = layout
            .nodes
            .first()
            .map(|n| {
                n.lo.iter()
                    .chain(&n.hi)
                    .fold(0f64, |m, &x| m.max((x as f64).abs()))
            })
            .unwrap_or(0.0);
        Walker {
            nodes: &layout.nodes,
            tris: &layout.tris,
            eye: e.map(|x| x as f32),
            ray_pad: (1e-6 * (2.0 * far + 2.0 * extent)) as f32,
            fma,
            max_segments: 100_000,
        }
    }

    fn dot(&self, q: [f32; 3], w: [f32; 3]) -> f32 {
        match self.fma {
            Fma::None | Fma::Reciprocal => q[0] * w[0] + q[1] * w[1] + q[2] * w[2],
            Fma::Contract => q[2].mul_add(w[2], q[1].mul_add(w[1], q[0] * w[0])),
        }
    }

    fn det(&self, a: f32, b: f32, c: f32, d: f32) -> f32 {
        // a·b − c·d
        match self.fma {
            Fma::None | Fma::Reciprocal => a * b - c * d,
            Fma::Contract => a.mul_add(b, -(c * d)),
        }
    }

    fn project(&self, r: &Ray, p: [f32; 3]) -> [f32; 3] {
        let q = [p[0] - r.o[0], p[1] - r.o[1], p[2] - r.o[2]];
        [self.dot(q, r.u), self.dot(q, r.v), self.dot(q, r.d)]
    }

    /// `crossing` of traverse_common.wgsl: (t, kind).
    fn crossing(&self, r: &Ray, tri: &BvhTri) -> (f32, u32) {
        let a = self.project(r, tri.v0);
        let b = self.project(r, tri.v1);
        let c = self.project(r, tri.v2);
        let kind = if edge_pos(a, b, tri.g0, tri.g1)
            && edge_pos(b, c, tri.g1, tri.g2)
            && edge_pos(c, a, tri.g2, tri.g0)
        {
            KIND_EXIT
        } else if edge_pos(b, a, tri.g1, tri.g0)
            && edge_pos(c, b, tri.g2, tri.g1)
            && edge_pos(a, c, tri.g0, tri.g2)
        {
            KIND_ENTRY
        } else {
            return (0.0, KIND_NONE);
        };
        let wa = self.det(b[0], c[1], b[1], c[0]);
        let wb = self.det(c[0], a[1], c[1], a[0]);
        let wc = self.det(a[0], b[1], a[1], b[0]);
        let s = wa + wb + wc;
        let t = if s != 0.0 {
            let n = match self.fma {
                Fma::None | Fma::Reciprocal => wa * a[2] + wb * b[2] + wc * c[2],
                Fma::Contract => wc.mul_add(c[2], wb.mul_add(b[2], wa * a[2])),
            };
            if self.fma == Fma::Reciprocal {
                n * (1.0 / s)
            } else {
                n / s
            }
        } else {
            a[2].min(b[2]).min(c[2])
        };
        (t, kind)
    }

    fn slab(&self, r: &Ray, n: &BvhNode, lo: f32, hi: f32) -> f32 {
        let mut a = f32::NEG_INFINITY;
        let mut b = f32::INFINITY;
        for k in 0..3 {
            let t0 = (n.lo[k] - self.ray_pad - r.o[k]) * r.inv[k];
            let t1 = (n.hi[k] + self.ray_pad - r.o[k]) * r.inv[k];
            a = a.max(t0.min(t1));
            b = b.min(t0.max(t1));
        }
        if b >= a && b >= lo && a <= hi {
            a
        } else {
            INF
        }
    }

    fn slack(&self, t: f32) -> f32 {
        t.abs() * 1e-5 + self.ray_pad
    }

    /// `walk`: (t, leaf index or u32::MAX).
    fn walk(&self, r: &Ray, mode: u32, t_lo: f32, t_hi: f32) -> (f32, u32) {
        let mut best_t = if mode == KIND_ENTRY { -INF } else { INF };
        let mut best_tri = u32::MAX;
        let mut best_shell = u32::MAX;
        if self.nodes.is_empty() {
            return (best_t, best_tri);
        }
        let mut stack_node = [0u32; STACK];
        let mut stack_t = [0f32; STACK];
        let mut sp = 0usize;
        let box_lo = t_lo - self.slack(t_lo);
        let root = self.slab(r, &self.nodes[0], box_lo, t_hi + self.slack(t_hi));
        if root < INF {
            stack_node[0] = 0;
            stack_t[0] = root;
            sp = 1;
        }
        for _ in 0..self.nodes.len().max(1) {
            if sp == 0 {
                break;
            }
            sp -= 1;
            let ni = stack_node[sp] as usize;
            let mut hi = t_hi;
            let mut lo = box_lo;
            if mode == KIND_EXIT {
                hi = best_t;
            } else if best_tri != u32::MAX {
                lo = best_t - self.slack(best_t);
            }
            let hi_pad = hi + self.slack(hi);
            if stack_t[sp] > hi_pad {
                continue;
            }
            let n = &self.nodes[ni];
            if n.count > 0 {
                let end = (n.first + n.count).min(self.tris.len() as u32);
                for k in n.first..end {
                    let tri = &self.tris[k as usize];
                    let (t, kind) = self.crossing(r, tri);
                    if kind != mode {
                        continue;
                    }
                    let take = if mode == KIND_EXIT {
                        t > t_lo && (t < best_t || (t == best_t && tri.shell < best_shell))
                    } else {
                        t >= t_lo
                            && t < t_hi
                            && (t > best_t || (t == best_t && tri.shell < best_shell))
                    };
                    if take {
                        best_t = t;
                        best_tri = k;
                        best_shell = tri.shell;
                    }
                }
                continue;
            }
            let l = n.first;
            let tl = self.slab(r, &self.nodes[l as usize], lo, hi_pad);
            let tr = self.slab(r, &self.nodes[l as usize + 1], lo, hi_pad);
            let swap = if mode == KIND_ENTRY { tl > tr } else { tl < tr };
            let (first, tfirst, second, tsecond) = if swap {
                (l + 1, tr, l, tl)
            } else {
                (l, tl, l + 1, tr)
            };
            if tfirst < INF && sp < STACK {
                stack_node[sp] = first;
                stack_t[sp] = tfirst;
                sp += 1;
            }
            if tsecond < INF && sp < STACK {
                stack_node[sp] = second;
                stack_t[sp] = tsecond;
                sp += 1;
            }
        }
        (best_t, best_tri)
    }

    /// `trace_pixel` for the f32 direction `d`: the segments, in increasing t.
    pub fn trace(&self, d: [f32; 3]) -> Vec<EmuSeg> {
        self.trace_stats(d).0
    }

    /// [`Walker::trace`] with the entry-window margins.
    pub fn trace_stats(&self, d: [f32; 3]) -> (Vec<EmuSeg>, EmuStats) {
        let mut st = EmuStats::default();
        let r = make_ray(self.eye, d);
        let mut out = Vec::new();
        let mut t_prev = 0f32;
        let shell = |k: u32| self.tris[k as usize].shell;
        for _ in 0..self.max_segments {
            let (ex_t, ex) = self.walk(&r, KIND_EXIT, t_prev, INF);
            if ex == u32::MAX {
                break;
            }
            let eps = 2.5e-7 * ex_t.abs().max(1.0);
            let (en_t, en) = self.walk(&r, KIND_ENTRY, t_prev - eps, ex_t - eps);
            if en != u32::MAX && en_t >= ex_t - 4.0 * eps {
                let (_, back) = self.walk(&r, KIND_ENTRY, t_prev, ex_t - 4.0 * eps);
                st.flips += (back != u32::MAX) as u32;
            }
            if en != u32::MAX && t_prev > 0.0 && en_t < t_prev {
                st.below_prev += 1;
                st.max_below_ratio = st.max_below_ratio.max((t_prev - en_t) / eps);
            }
            if en == u32::MAX && t_prev > 0.0 {
                st.holes += 1;
                let (_, wide) = self.walk(&r, KIND_ENTRY, t_prev - self.slack(t_prev), ex_t - eps);
                st.holes_closed_by_slack += (wide != u32::MAX) as u32;
            }
            if en != u32::MAX {
                out.push(EmuSeg {
                    t_in: en_t.max(t_prev).min(ex_t),
                    t_exit: ex_t,
                    tri_in: shell(en),
                    tri_exit: shell(ex),
                });
            } else if t_prev == 0.0 {
                let (_, touch) = self.walk(&r, KIND_ENTRY, ex_t - eps, ex_t + eps);
                if touch == u32::MAX {
                    out.push(EmuSeg {
                        t_in: 0.0,
                        t_exit: ex_t,
                        tri_in: u32::MAX,
                        tri_exit: shell(ex),
                    });
                }
            }
            t_prev = ex_t;
        }
        (out, st)
    }
}

/// `edge_pos` of shared.wgsl: the exact sign of a.x·b.y − a.y·b.x (f32 products are exact in
/// f64), then the symbolic perturbation and the ranks.
fn edge_pos(a: [f32; 3], b: [f32; 3], ra: u32, rb: u32) -> bool {
    // The shader flushes subnormal inputs to zero in the exact comparison.
    let f = |x: f32| if x.is_subnormal() { 0.0 } else { x as f64 };
    let l = f(a[0]) * f(b[1]);
    let r = f(a[1]) * f(b[0]);
    if l != r {
        return l > r;
    }
    if b[1] != a[1] {
        return b[1] < a[1];
    }
    if b[0] != a[0] {
        return b[0] > a[0];
    }
    ra < rb
}
