//! Isoparametric interpolation: VTK's shape functions and a robust inverse mapping.

use shellmarch_mesh::ElemType;

/// Shape-function weights at parametric point `r` (VTK's functions and vertex order).
pub fn weights(t: ElemType, r: [f64; 3]) -> [f64; 8] {
    let [u, v, w] = r;
    let mut n = [0.0; 8];
    match t {
        ElemType::Tet => {
            n[0] = 1.0 - u - v - w;
            n[1] = u;
            n[2] = v;
            n[3] = w;
        }
        ElemType::Pyramid => {
            n[0] = (1.0 - u) * (1.0 - v) * (1.0 - w);
            n[1] = u * (1.0 - v) * (1.0 - w);
            n[2] = u * v * (1.0 - w);
            n[3] = (1.0 - u) * v * (1.0 - w);
            n[4] = w;
        }
        ElemType::Wedge => {
            n[0] = (1.0 - u - v) * (1.0 - w);
            n[1] = u * (1.0 - w);
            n[2] = v * (1.0 - w);
            n[3] = (1.0 - u - v) * w;
            n[4] = u * w;
            n[5] = v * w;
        }
        ElemType::Hex => {
            let (a, b, c) = (1.0 - u, 1.0 - v, 1.0 - w);
            n[0] = a * b * c;
            n[1] = u * b * c;
            n[2] = u * v * c;
            n[3] = a * v * c;
            n[4] = a * b * w;
            n[5] = u * b * w;
            n[6] = u * v * w;
            n[7] = a * v * w;
        }
    }
    n
}

/// Derivatives of the weights: `d[i] = [∂N_i/∂u, ∂N_i/∂v, ∂N_i/∂w]`.
pub fn derivatives(t: ElemType, r: [f64; 3]) -> [[f64; 3]; 8] {
    let [u, v, w] = r;
    let mut d = [[0.0; 3]; 8];
    match t {
        ElemType::Tet => {
            d[0] = [-1.0, -1.0, -1.0];
            d[1] = [1.0, 0.0, 0.0];
            d[2] = [0.0, 1.0, 0.0];
            d[3] = [0.0, 0.0, 1.0];
        }
        ElemType::Pyramid => {
            let (a, b, c) = (1.0 - u, 1.0 - v, 1.0 - w);
            d[0] = [-b * c, -a * c, -a * b];
            d[1] = [b * c, -u * c, -u * b];
            d[2] = [v * c, u * c, -u * v];
            d[3] = [-v * c, a * c, -a * v];
            d[4] = [0.0, 0.0, 1.0];
        }
        ElemType::Wedge => {
            let s = 1.0 - u - v;
            d[0] = [-(1.0 - w), -(1.0 - w), -s];
            d[1] = [1.0 - w, 0.0, -u];
            d[2] = [0.0, 1.0 - w, -v];
            d[3] = [-w, -w, s];
            d[4] = [w, 0.0, u];
            d[5] = [0.0, w, v];
        }
        ElemType::Hex => {
            let (a, b, c) = (1.0 - u, 1.0 - v, 1.0 - w);
            d[0] = [-b * c, -a * c, -a * b];
            d[1] = [b * c, -u * c, -u * b];
            d[2] = [v * c, u * c, -u * v];
            d[3] = [-v * c, a * c, -a * v];
            d[4] = [-b * w, -a * w, a * b];
            d[5] = [b * w, -u * w, u * b];
            d[6] = [v * w, u * w, u * v];
            d[7] = [-v * w, a * w, a * v];
        }
    }
    d
}

/// Parametric centre used as the Newton start.
pub(crate) fn centre(t: ElemType) -> [f64; 3] {
    match t {
        ElemType::Tet => [0.25, 0.25, 0.25],
        ElemType::Pyramid => [0.5, 0.5, 0.2],
        ElemType::Wedge => [1.0 / 3.0, 1.0 / 3.0, 0.5],
        ElemType::Hex => [0.5, 0.5, 0.5],
    }
}

/// Inverse isoparametric map: the parametric coordinates of physical point `q` in the element
/// with vertices `p` (VTK order). Damped Newton from the centre, at most 16 iterations; the
/// result is clamped to the reference element (the sample is known to lie in the element, so
/// clamping only absorbs round-off and the pyramid apex singularity). Returns the weights.
pub fn locate(t: ElemType, p: &[[f64; 3]], q: [f64; 3]) -> [f64; 8] {
    if t == ElemType::Tet {
        // Linear map: one solve, relative to vertex 0 (precise far from the origin).
        let d = |a: [f64; 3]| [a[0] - p[0][0], a[1] - p[0][1], a[2] - p[0][2]];
        let (e1, e2, e3, r) = (d(p[1]), d(p[2]), d(p[3]), d(q));
        let j = [
            [e1[0], e2[0], e3[0]],
            [e1[1], e2[1], e3[1]],
            [e1[2], e2[2], e3[2]],
        ];
        if let Some(x) = solve3(&j, r) {
            return weights(t, clamp_reference(t, x));
        }
    }
    locate_from(t, p, q, centre(t)).0
}

/// [`locate`] for a pyramid, wedge or hex from the start `r0` (the parametric point of a nearby
/// point: the previous sample of the same chord), with the same iteration and stopping rule;
/// also returns the parametric point found (clamped to the reference element), the next start.
pub fn locate_from(t: ElemType, p: &[[f64; 3]], q: [f64; 3], r0: [f64; 3]) -> ([f64; 8], [f64; 3]) {
    let n = t.num_vertices();
    let mut r = r0;
    for _ in 0..16 {
        let wts = weights(t, r);
        let der = derivatives(t, r);
        let mut x = [0.0; 3];
        let mut j = [[0.0; 3]; 3]; // j[row=x comp][col=param]
        for i in 0..n {
            for k in 0..3 {
                x[k] += wts[i] * p[i][k];
                for m in 0..3 {
                    j[k][m] += p[i][k] * der[i][m];
                }
            }
        }
        let f = [x[0] - q[0], x[1] - q[1], x[2] - q[2]];
        let Some(dr) = solve3(&j, f) else { break };
        let mut step = 1.0;
        // Damp steps that would leave the element's neighbourhood (keeps the pyramid sane).
        let lim = 0.5;
        let mx = dr.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        if mx > lim {
            step = lim / mx;
        }
        for k in 0..3 {
            r[k] -= step * dr[k];
        }
        if mx * step < 1e-12 {
            break;
        }
    }
    let r = clamp_reference(t, r);
    (weights(t, r), r)
}

fn clamp_reference(t: ElemType, r: [f64; 3]) -> [f64; 3] {
    let c = |x: f64| x.clamp(0.0, 1.0);
    let [u, v, w] = [c(r[0]), c(r[1]), c(r[2])];
    match t {
        ElemType::Tet => {
            let s = u + v + w;
            if s > 1.0 {
                [u / s, v / s, w / s]
            } else {
                [u, v, w]
            }
        }
        ElemType::Wedge => {
            let s = u + v;
            if s > 1.0 {
                [u / s, v / s, w]
            } else {
                [u, v, w]
            }
        }
        _ => [u, v, w],
    }
}

/// Solves `j · x = f` by Cramer's rule; `None` when singular.
// `!(|d| > …)` on purpose: a NaN determinant is singular too.
#[allow(clippy::neg_cmp_op_on_partial_ord)]
pub fn solve3(j: &[[f64; 3]; 3], f: [f64; 3]) -> Option<[f64; 3]> {
    let det = |m: &[[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det(j);
    if !(d.abs() > 1e-300) || !d.is_finite() {
        return None;
    }
    let mut out = [0.0; 3];
    for c in 0..3 {
        let mut m = *j;
        for r in 0..3 {
            m[r][c] = f[r];
        }
        out[c] = det(&m) / d;
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_are_a_partition_of_unity_and_interpolate_vertices() {
        for t in ElemType::ALL {
            let rp = t.reference_points();
            for (i, &r) in rp.iter().enumerate() {
                // The pyramid apex is (.5,.5,1) in VTK's reference; its functions give N4 = 1 there.
                let w = weights(t, r);
                assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-14);
                assert!((w[i] - 1.0).abs() < 1e-14, "{t:?} vertex {i}: {w:?}");
            }
        }
    }

    #[test]
    fn locate_recovers_linear_fields_in_distorted_elements() {
        // A linear field is reproduced exactly by every shape-function set; check the inverse
        // map on sheared, scaled elements, far from the origin.
        let f = |p: [f64; 3]| 1.0 + 2.0 * p[0] - 3.0 * p[1] + 0.5 * p[2];
        for t in ElemType::ALL {
            let rp = t.reference_points();
            let map = |r: [f64; 3]| {
                [
                    1e5 + 2.0 * r[0] + 0.3 * r[1],
                    -7.0 + 0.5 * r[1] + 0.1 * r[2],
                    3.0 * r[2] + 0.2 * r[0],
                ]
            };
            let p: Vec<[f64; 3]> = rp.iter().map(|&r| map(r)).collect();
            let vals: Vec<f64> = p.iter().map(|&q| f(q)).collect();
            for s in [[0.2, 0.2, 0.3], [0.05, 0.05, 0.05], [0.3, 0.3, 0.1]] {
                let q = map(s);
                let w = locate(t, &p, q);
                let v: f64 = (0..t.num_vertices()).map(|i| w[i] * vals[i]).sum();
                assert!(
                    (v - f(q)).abs() < 1e-8 * f(q).abs().max(1.0),
                    "{t:?} {s:?}: {v} vs {}",
                    f(q)
                );
            }
        }
    }
}
