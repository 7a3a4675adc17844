//! The f64 shell traversal of the CPU path: where one ray's segments through one cluster start
//! and end (paper §III-B). The renderer drives it segment by segment (the marcher may move the
//! search position past an exit); the benchmarks and the tests call it too, so there is one
//! traversal and one set of rules.
//!
//! A segment is found from the previous exit `t_prev`: its **exit** is the nearest exit crossing
//! after `t_prev` within the cluster's box (ties: the smaller triangle); its **entry** is the
//! latest entry crossing in `[t_prev − eps, exit − eps)`, found tracing back from the exit.
//! Crossings at one point (a ray through a shell vertex or edge where the shell touches itself)
//! get t values from different triangles' barycentrics that may differ by a few ulps, so both
//! ends have the tolerance `eps = 1e-10·max(|exit|, 1)`: an entry within `eps` of the exit is a
//! zero-length touch ([`Step::Touch`]) and never starts a segment. No entry and no touch before
//! the first exit means the eye is inside the cluster ([`Step::EyeInside`]); later, a hole in
//! the shell ([`Step::Hole`]).
//!
//! Every crossing is decided by the exact test the marcher uses ([`shellmarch_mesh::crossing`],
//! global ids for ties), so traversal and marching agree on rays through shell edges and
//! vertices. The BVH only prunes.
//!
//! By default all of a ray's crossings of a cluster's shell are collected in one BVH walk when
//! the ray enters the cluster's box ([`Crossings`]), and each segment is picked from that list
//! with the very filters and tie rules of the two BVH queries per segment it replaces, so the
//! segments are the same; more than [`TraverseOptions::list_max`] crossings (or
//! [`TraverseOptions::per_segment`]) fall back to those queries for that ray and cluster.

use crate::{corners, Hit, ShellBvh};
use shellmarch_mesh::{crossing, Crossing, RayFrame};
use shellmarch_topology::ShellTri;

/// Crossings a list holds at most ([`Crossings`]); more go to the per-segment queries.
pub const MAX_CROSSINGS: usize = 32;

/// Steps per ray and cluster are bounded: a corrupt shell can never hang a frame.
pub const MAX_STEPS_PER_CLUSTER: usize = 100_000;

/// How the traversal finds segments.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TraverseOptions {
    /// Two BVH queries per segment instead of one crossing list per ray and cluster (the same
    /// segments; for A/B timing).
    pub per_segment: bool,
    /// Crossings a list holds before the ray and cluster fall back to per-segment queries
    /// (at most [`MAX_CROSSINGS`]; smaller values let tests reach the fallback).
    pub list_max: usize,
}

impl Default for TraverseOptions {
    fn default() -> Self {
        TraverseOptions {
            per_segment: false,
            list_max: MAX_CROSSINGS,
        }
    }
}

/// One cluster's shell as the traversal reads it.
#[derive(Clone, Copy)]
pub struct ShellView<'a> {
    /// The BVH over the shell triangles, built (or last refitted) over `positions` and `tris`.
    pub bvh: &'a ShellBvh,
    /// World position of every vertex of the cluster (the triangles' vertices are read from
    /// here: the BVH keeps no copy).
    pub positions: &'a [[f64; 3]],
    /// The shell triangles' vertex ids, in the BVH's triangle order.
    pub tris: &'a [ShellTri],
    /// Global id of every vertex of the cluster (ties of the exact crossing test).
    pub global_ids: &'a [u64],
    /// The cluster's bounds `[min x, min y, min z, max x, max y, max z]`.
    pub bounds: &'a [f64; 6],
}

impl ShellView<'_> {
    /// World positions of shell triangle `tri`'s vertices.
    #[inline]
    pub fn triangle(&self, tri: u32) -> [[f64; 3]; 3] {
        corners(self.positions, self.tris[tri as usize].v)
    }

    /// The exact crossing of `ray` with shell triangle `tri`: t and whether the ray leaves or
    /// enters there.
    #[inline]
    pub fn crossing(&self, ray: &RayFrame, tri: u32) -> Option<(f64, Crossing)> {
        let st = self.tris[tri as usize];
        let gid = self.global_ids;
        let g = [
            gid[st.v[0] as usize],
            gid[st.v[1] as usize],
            gid[st.v[2] as usize],
        ];
        crossing(ray, corners(self.positions, st.v), g)
    }

    /// The first exit of `ray` from the shell at t ≥ 0 within the box's far end `t_far`
    /// (from [`slab`]): where a ray from an eye inside the cluster leaves it.
    pub fn first_exit(&self, ray: &TraversalRay, t_far: f64) -> Option<Hit> {
        self.bvh.trace_with_range(
            ray.frame.o,
            ray.d,
            0.0,
            t_far * (1.0 + 1e-9) + 1e-9,
            |tri| match self.crossing(&ray.frame, tri) {
                Some((t, Crossing::Exit)) if t >= 0.0 => Some(t),
                _ => None,
            },
        )
    }
}

/// A ray as the traversal takes it: the ray-centric frame of the exact tests (origin and unit
/// direction) and the direction the BVH queries walk along, as the caller gave it.
#[derive(Clone, Copy, Debug)]
pub struct TraversalRay {
    pub frame: RayFrame,
    pub d: [f64; 3],
}

impl TraversalRay {
    pub fn new(o: [f64; 3], d: [f64; 3]) -> TraversalRay {
        TraversalRay {
            frame: RayFrame::new(o, d),
            d,
        }
    }

    fn back(&self) -> [f64; 3] {
        [-self.d[0], -self.d[1], -self.d[2]]
    }
}

/// What the traversal found after the previous exit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Step {
    /// A segment entering through shell triangle `entry` at `t_in` (its own crossing's t, so
    /// segments abut exactly, clamped to `[t_prev, exit.t]`) and leaving at `exit`.
    Segment { t_in: f64, entry: u32, exit: Hit },
    /// No entry before the first exit: the eye is inside the cluster, the segment runs from
    /// t = 0 to `exit`.
    EyeInside { exit: Hit },
    /// The exit has an entry within `eps` of it: a zero-length touch, no segment.
    Touch { exit: Hit },
    /// No entry between the previous exit and this one, and not the first: a hole in the shell.
    Hole { exit: Hit },
}

impl Step {
    /// The exit the step ends at (the next search starts from its t).
    pub fn exit(&self) -> Hit {
        match *self {
            Step::Segment { exit, .. }
            | Step::EyeInside { exit }
            | Step::Touch { exit }
            | Step::Hole { exit } => exit,
        }
    }
}

/// One exact crossing of a ray with a shell triangle.
#[derive(Clone, Copy, Default)]
struct Xing {
    t: f64,
    tri: u32,
    exit: bool,
}

/// A segment's exit: an exit crossing after the previous exit `lo`, within the box (`hi`).
#[inline]
fn exit_in(t: f64, lo: f64, hi: f64) -> bool {
    t > lo && t <= hi
}

/// A segment's entry candidates: entry crossings in [lo, hi).
#[inline]
fn entry_in(t: f64, lo: f64, hi: f64) -> bool {
    t >= lo && t < hi
}

/// A crossing at `t` within `eps` of `at` (a touch, never a segment start).
#[inline]
fn touches(t: f64, at: f64, eps: f64) -> bool {
    (t - at).abs() <= eps
}

/// One ray's walk through one cluster's shell: the far end of the cluster's box along the ray
/// and the ray's crossings of the shell, all found in one BVH walk when the ray enters the box
/// ([`Crossings::enter`]); each segment is then picked from the list ([`Crossings::next`]).
/// More than [`TraverseOptions::list_max`] crossings (or `per_segment`) fall back to two BVH
/// queries per segment. Reused from ray to ray and cluster to cluster (no allocation).
#[derive(Clone, Copy)]
pub struct Crossings {
    n: usize,
    cap: usize,
    /// The list is not usable for this ray and cluster: query per segment.
    off: bool,
    per_segment: bool,
    /// The far end of the cluster's box along the ray.
    t_box: f64,
    v: [Xing; MAX_CROSSINGS],
}

impl Crossings {
    pub fn new(opts: TraverseOptions) -> Crossings {
        Crossings {
            n: 0,
            cap: opts.list_max.min(MAX_CROSSINGS),
            off: true,
            per_segment: opts.per_segment,
            t_box: 0.0,
            v: [Xing::default(); MAX_CROSSINGS],
        }
    }

    /// Starts `ray` in the cluster of `shell`: `false` when the ray misses the cluster's box
    /// (nothing to find there). Otherwise collects the ray's crossings of the shell, from a
    /// little behind the eye to a little past the box: every triangle the per-segment queries
    /// could accept, touches included.
    pub fn enter(&mut self, shell: &ShellView<'_>, ray: &TraversalRay) -> bool {
        // The tree's origin is the first triangle's first vertex of the positions it was built
        // or refitted over: a view over other positions would test other triangles.
        debug_assert!(
            shell
                .tris
                .first()
                .is_none_or(|t| shell.positions[t.v[0] as usize] == shell.bvh.origin),
            "shell view: positions are not the ones the BVH was built over"
        );
        if !self.start(shell, ray) {
            return false;
        }
        if !self.off {
            let (eye, d) = (ray.frame.o, ray.d);
            let back = 1e-6 * self.t_box.abs().max(1.0);
            let o = [
                eye[0] - back * d[0],
                eye[1] - back * d[1],
                eye[2] - back * d[2],
            ];
            let t_hi = self.t_hi();
            shell
                .bvh
                .visit_range(o, d, 0.0, t_hi * (1.0 + 1e-9) + 1e-9 + back, |tri| {
                    self.test(shell, ray, tri);
                });
        }
        true
    }

    /// [`Crossings::enter`] with the crossings found among `candidates` instead of a BVH
    /// walk: the caller's superset of the shell triangles `ray` crosses at t ≥ −1e-9·max(t_box, 1)
    /// (the CPU frame bins them to the pixels on the screen). The same segments as `enter`
    /// wherever `candidates` holds every such triangle: [`Crossings::next`] uses no crossing
    /// further behind the eye (its tolerance is 1e-10·max(t, 1)), and the list's order never
    /// matters (ties go by triangle index).
    pub fn enter_from(
        &mut self,
        shell: &ShellView<'_>,
        ray: &TraversalRay,
        candidates: impl IntoIterator<Item = u32>,
    ) -> bool {
        if !self.start(shell, ray) {
            return false;
        }
        if !self.off {
            for tri in candidates {
                self.test(shell, ray, tri);
            }
        }
        true
    }

    /// The box test and an empty list; `false` when the ray misses the cluster's box.
    #[inline]
    fn start(&mut self, shell: &ShellView<'_>, ray: &TraversalRay) -> bool {
        let Some((_, t_box)) = slab(shell.bounds, ray.frame.o, ray.d) else {
            return false;
        };
        self.t_box = t_box;
        self.n = 0;
        self.off = self.per_segment;
        true
    }

    /// The exact crossing test of `tri`, into the list (a full list turns it off).
    #[inline]
    fn test(&mut self, shell: &ShellView<'_>, ray: &TraversalRay, tri: u32) {
        if let Some((t, k)) = shell.crossing(&ray.frame, tri) {
            if self.n >= self.cap {
                self.off = true;
            } else {
                self.v[self.n] = Xing {
                    t,
                    tri,
                    exit: k == Crossing::Exit,
                };
                self.n += 1;
            }
        }
    }

    /// The far end of the cluster's box along the ray (valid after [`Crossings::enter`]).
    pub fn t_box(&self) -> f64 {
        self.t_box
    }

    /// The last t an exit may have: the box's far end with a little slack.
    fn t_hi(&self) -> f64 {
        self.t_box * (1.0 + 1e-9) + 1e-9
    }

    fn items(&self) -> &[Xing] {
        &self.v[..self.n]
    }

    /// The first hit in [`Hit::before`] order among `hit(crossing)` over the list.
    fn first(&self, hit: impl Fn(&Xing) -> Option<f64>) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        for x in self.items() {
            if let Some(t) = hit(x) {
                let h = Hit { tri: x.tri, t };
                if best.is_none_or(|b| h.before(&b)) {
                    best = Some(h);
                }
            }
        }
        best
    }

    /// The next step of `ray` in the cluster of `shell` (the one [`Crossings::enter`] started)
    /// after the previous exit `t_prev` (0 at first); `None` when no exit is left: the ray is
    /// done with this cluster.
    pub fn next(&self, shell: &ShellView<'_>, ray: &TraversalRay, t_prev: f64) -> Option<Step> {
        let cross = |tri: u32| shell.crossing(&ray.frame, tri);
        let (eye, d) = (ray.frame.o, ray.d);
        let t_hi = self.t_hi();
        let exit = if self.off {
            shell
                .bvh
                .trace_with_range(eye, d, t_prev, t_hi, |tri| match cross(tri) {
                    Some((tt, Crossing::Exit)) if exit_in(tt, t_prev, t_hi) => Some(tt),
                    _ => None,
                })
        } else {
            self.first(|x| (x.exit && exit_in(x.t, t_prev, t_hi)).then_some(x.t))
        }?;
        let pe = ray.frame.at(exit.t);
        // Trace back from the exit: the nearest entry face in [t_prev − eps, exit.t − eps).
        let eps = 1e-10 * exit.t.abs().max(1.0);
        let back_range = (exit.t - t_prev + eps).max(0.0);
        let (lo, hi) = (t_prev - eps, exit.t - eps);
        let back = if self.off {
            shell
                .bvh
                .trace_with_range(pe, ray.back(), 0.0, back_range, |tri| match cross(tri) {
                    Some((tt, Crossing::Entry)) if entry_in(tt, lo, hi) => Some(exit.t - tt),
                    _ => None,
                })
        } else {
            // Nearest the exit behind it, as distance `exit.t − t` (ties: smaller triangle).
            self.first(|x| (!x.exit && entry_in(x.t, lo, hi)).then_some(exit.t - x.t))
        };
        let Some(back) = back else {
            let touch = if self.off {
                shell
                    .bvh
                    .trace_with(pe, ray.back(), |tri| match cross(tri) {
                        Some((tt, Crossing::Entry)) if touches(tt, exit.t, eps) => {
                            Some((exit.t - tt).abs())
                        }
                        _ => None,
                    })
                    .is_some()
            } else {
                self.items()
                    .iter()
                    .any(|x| !x.exit && touches(x.t, exit.t, eps))
            };
            return Some(if touch {
                Step::Touch { exit }
            } else if t_prev == 0.0 {
                Step::EyeInside { exit }
            } else {
                Step::Hole { exit }
            });
        };
        // The entry's own t (not exit − distance) so segments abut exactly.
        let t_in = cross(back.tri)
            .map_or(exit.t - back.t, |c| c.0)
            .max(t_prev)
            .min(exit.t);
        Some(Step::Segment {
            t_in,
            entry: back.tri,
            exit,
        })
    }
}

/// Every step of `ray` through the cluster of `shell`, the search going on past each exit (the
/// traversal without a marcher), at most [`MAX_STEPS_PER_CLUSTER`].
pub fn steps(shell: &ShellView<'_>, ray: &TraversalRay, opts: TraverseOptions) -> Vec<Step> {
    let mut out = Vec::new();
    let mut xs = Crossings::new(opts);
    if !xs.enter(shell, ray) {
        return out;
    }
    let mut t = 0.0;
    while out.len() < MAX_STEPS_PER_CLUSTER {
        let Some(s) = xs.next(shell, ray, t) else {
            break;
        };
        t = s.exit().t;
        out.push(s);
    }
    out
}

/// Ray/box slab test: the (t0, t1) interval inside bounds `b` (padded by 1e-9 of the box's
/// extent, and of its coordinates' magnitude over 1e6), if any with t1 > 0 (t0 ≥ 0).
pub fn slab(b: &[f64; 6], o: [f64; 3], d: [f64; 3]) -> Option<(f64, f64)> {
    let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
    for k in 0..3 {
        let pad = 1e-9
            * (b[k + 3] - b[k])
                .abs()
                .max(b[k].abs().max(b[k + 3].abs()) * 1e-6);
        let (lo, hi) = (b[k] - pad, b[k + 3] + pad);
        if d[k] == 0.0 {
            if o[k] < lo || o[k] > hi {
                return None;
            }
            continue;
        }
        let a = (lo - o[k]) / d[k];
        let c = (hi - o[k]) / d[k];
        t0 = t0.max(a.min(c));
        t1 = t1.min(a.max(c));
    }
    (t1 >= t0).then_some((t0, t1))
}
