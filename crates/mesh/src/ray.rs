//! The ray-centric frame and the exact crossing test of a ray with a triangle: the rule the
//! shell traversal and the marcher share, so that both agree on every ray through an edge or a
//! vertex.
//!
//! A vertex's ray-centric coordinates depend only on the vertex and the ray, and the edge
//! function `E(a, b) = a.x·b.y − a.y·b.x` is exactly antisymmetric in floating point; an exact
//! zero is broken by symbolic perturbation ([`edge_pos`]), the same way on both sides of an edge.

/// A ray with its ray-centric frame: `u`, `v`, `d` right-handed and orthonormal.
#[derive(Clone, Copy, Debug)]
pub struct RayFrame {
    pub o: [f64; 3],
    pub d: [f64; 3],
    u: [f64; 3],
    v: [f64; 3],
    /// Absolute rounding scale of the projection: projected coordinates are differences
    /// `p − o` of world coordinates of about `|o|`, so they carry errors of a few ulps of `|o|`
    /// whatever t is (1e-13·max |o_k|, ~450 ulps).
    tol_abs: f64,
}

impl RayFrame {
    /// `d` must be non-zero; it is normalised.
    pub fn new(o: [f64; 3], d: [f64; 3]) -> RayFrame {
        let l = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let d = [d[0] / l, d[1] / l, d[2] / l];
        // Duff et al.'s branchless orthonormal basis.
        let sign = 1f64.copysign(d[2]);
        let a = -1.0 / (sign + d[2]);
        let b = d[0] * d[1] * a;
        let u = [1.0 + sign * d[0] * d[0] * a, sign * b, -sign * d[0]];
        let v = [b, sign + d[1] * d[1] * a, -d[1]];
        let m = o[0].abs().max(o[1].abs()).max(o[2].abs());
        RayFrame {
            o,
            d,
            u,
            v,
            tol_abs: 1e-13 * m,
        }
    }

    /// Ray-centric coordinates of a world point: (x, y) across the ray, z along it.
    #[inline]
    pub fn project(&self, p: [f64; 3]) -> [f64; 3] {
        let q = [p[0] - self.o[0], p[1] - self.o[1], p[2] - self.o[2]];
        [
            q[0] * self.u[0] + q[1] * self.u[1] + q[2] * self.u[2],
            q[0] * self.v[0] + q[1] * self.v[1] + q[2] * self.v[2],
            q[0] * self.d[0] + q[1] * self.d[1] + q[2] * self.d[2],
        ]
    }

    /// The frame's first axis across the ray.
    #[inline]
    pub fn u(&self) -> [f64; 3] {
        self.u
    }

    /// The frame's second axis across the ray (`u × v = d`).
    #[inline]
    pub fn v(&self) -> [f64; 3] {
        self.v
    }

    /// Absolute rounding scale of [`RayFrame::project`]'s coordinates (1e-13·max |o_k|).
    #[inline]
    pub fn tol_abs(&self) -> f64 {
        self.tol_abs
    }

    /// The point at parameter `t` along the ray.
    #[inline]
    pub fn at(&self, t: f64) -> [f64; 3] {
        [
            self.o[0] + t * self.d[0],
            self.o[1] + t * self.d[1],
            self.o[2] + t * self.d[2],
        ]
    }
}

/// Is the ray (the ray-centric z axis) on the positive (left) side of the directed edge a→b of
/// projected points? `E(a, b) = a.x·b.y − a.y·b.x`, exactly antisymmetric in floating point.
/// An exact zero (ray through the edge or a vertex) is decided by symbolic perturbation: the ray
/// is moved by (ε, ε²) across itself, the same for every edge of every element, so the decision
/// stays antisymmetric and consistent around vertices too (simulation of simplicity). Only an
/// edge seen end-on (a = b in projection) falls back to the global ids.
#[inline]
pub fn edge_pos(a: [f64; 3], b: [f64; 3], ga: u64, gb: u64) -> bool {
    let e = a[0] * b[1] - a[1] * b[0];
    if e != 0.0 {
        return e > 0.0;
    }
    // E at origin (ε, ε²) = E − ε (b.y − a.y) + ε² (b.x − a.x).
    let dy = b[1] - a[1];
    if dy != 0.0 {
        return dy < 0.0;
    }
    let dx = b[0] - a[0];
    if dx != 0.0 {
        return dx > 0.0;
    }
    ga < gb
}

/// How a ray crosses a triangle that is counter-clockwise seen from outside.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Crossing {
    /// The outward normal points along the ray: the ray leaves here.
    Exit,
    /// The ray comes in here.
    Entry,
}

/// The crossing of `ray` with triangle (a, b, c) (world positions, counter-clockwise seen from
/// outside; global ids for ties), with the marcher's exact edge rule, so shell traversal and
/// marching agree on every ray through an edge or a vertex. Returns t and the kind.
#[inline]
pub fn crossing(ray: &RayFrame, p: [[f64; 3]; 3], g: [u64; 3]) -> Option<(f64, Crossing)> {
    let (a, b, c) = (ray.project(p[0]), ray.project(p[1]), ray.project(p[2]));
    let kind = if edge_pos(a, b, g[0], g[1])
        && edge_pos(b, c, g[1], g[2])
        && edge_pos(c, a, g[2], g[0])
    {
        Crossing::Exit
    } else if edge_pos(b, a, g[1], g[0]) && edge_pos(c, b, g[2], g[1]) && edge_pos(a, c, g[0], g[2])
    {
        Crossing::Entry
    } else {
        return None;
    };
    let ed = |x: [f64; 3], y: [f64; 3]| x[0] * y[1] - x[1] * y[0];
    let (wa, wb, wc) = (ed(b, c), ed(c, a), ed(a, b));
    let s = wa + wb + wc;
    let t = if s != 0.0 {
        (wa * a[2] + wb * b[2] + wc * c[2]) / s
    } else {
        a[2].min(b[2]).min(c[2])
    };
    Some((t, kind))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ray_frame_is_orthonormal_and_right_handed() {
        for d in [
            [0.0, 0.0, 1.0],
            [0.0, 0.0, -1.0],
            [1.0, 2.0, -3.0],
            [-1e-9, 1.0, 0.0],
        ] {
            let r = RayFrame::new([0.0; 3], d);
            let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
            assert!(
                dot(r.u, r.v).abs() < 1e-14
                    && dot(r.u, r.d).abs() < 1e-14
                    && dot(r.v, r.d).abs() < 1e-14
            );
            let c = [
                r.u[1] * r.v[2] - r.u[2] * r.v[1],
                r.u[2] * r.v[0] - r.u[0] * r.v[2],
                r.u[0] * r.v[1] - r.u[1] * r.v[0],
            ];
            assert!((dot(c, r.d) - 1.0).abs() < 1e-14, "u × v must be d");
        }
    }
}
