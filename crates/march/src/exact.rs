//! Exact emission–absorption along a chord over which the scalar is linear (the `exact` mode).

use crate::optics::{Accum, TransferFunction};

/// Integrates emission–absorption exactly along a chord of length `len` over which the scalar
/// goes linearly from `s0` to `s1`: the chord is cut at the transfer function's break points;
/// on each piece a is linear in s, so the optical depth is closed-form
/// (∫ ln(1 − a) ds = −((1 − a) ln(1 − a) − (1 − a)) / a'), and the emission ∫ c σ e^{−τ} dt is
/// 5-point Gauss–Legendre per piece (exact to ~1e-10 relative for the smooth integrand).
pub fn exact_linear(tf: &TransferFunction, s0: f64, s1: f64, len: f64, acc: &mut Accum) {
    if len <= 0.0 {
        return;
    }
    let (x0, x1) = (tf.normalise(s0), tf.normalise(s1));
    // Cut points in [0, 1] along the chord (on the stack for up to 14 transfer-function
    // points: this runs once per element).
    let mut buf = [0.0f64; 16];
    let mut heap: Vec<f64> = Vec::new();
    let mut n = 2;
    buf[1] = 1.0;
    let on_stack = tf.points.len() + 2 <= buf.len();
    if !on_stack {
        heap = vec![0.0, 1.0];
    }
    if x1 != x0 {
        for p in &tf.points {
            let f = (p[0] - x0) / (x1 - x0);
            if f > 0.0 && f < 1.0 {
                if on_stack {
                    buf[n] = f;
                    n += 1;
                } else {
                    heap.push(f);
                }
            }
        }
    }
    let cuts: &mut [f64] = if on_stack {
        &mut buf[..n]
    } else {
        &mut heap[..]
    };
    cuts.sort_by(|a, b| a.total_cmp(b));
    const GX: [f64; 5] = [
        -0.906_179_845_938_664,
        -0.538_469_310_105_683,
        0.0,
        0.538_469_310_105_683,
        0.906_179_845_938_664,
    ];
    const GW: [f64; 5] = [
        0.236_926_885_056_189,
        0.478_628_670_499_366,
        0.568_888_888_888_889,
        0.478_628_670_499_366,
        0.236_926_885_056_189,
    ];
    let u = tf.unit_distance;
    for w in cuts.windows(2) {
        let (fa, fb) = (w[0], w[1]);
        let l = (fb - fa) * len;
        if l <= 0.0 {
            continue;
        }
        let xa = x0 + (x1 - x0) * fa;
        let xb = x0 + (x1 - x0) * fb;
        let aa = tf.eval_normalised(xa).1;
        let ab = tf.eval_normalised(xb).1;
        // Optical depth from the piece start to fraction g in [0, 1] of the piece: a is linear
        // in g here, a(g) = aa + (ab − aa) g.
        let tau = |g: f64| -> f64 {
            let da = ab - aa;
            if da.abs() < 1e-9 {
                let am = aa + 0.5 * da * g;
                -(1.0 - am).ln() * l * g / u
            } else {
                let ua = 1.0 - aa;
                let ug = 1.0 - (aa + da * g);
                // ∫_0^g −ln(1 − a) dg' = [(u ln u − u)]_{ua}^{ug} / da  with u = 1 − a
                let prim = |x: f64| x * x.ln() - x;
                (prim(ug) - prim(ua)) / da * l / u
            }
        };
        let mut rgb = [0.0; 3];
        for k in 0..5 {
            let g = 0.5 * (GX[k] + 1.0);
            let (c, a) = tf.eval_normalised(xa + (xb - xa) * g);
            let sigma = -(1.0 - a).ln() / u;
            let wgt = 0.5 * GW[k] * l * sigma * (-tau(g)).exp();
            for m in 0..3 {
                rgb[m] += wgt * c[m];
            }
        }
        let tr = (-tau(1.0)).exp();
        for m in 0..3 {
            acc.rgb[m] += acc.trans * rgb[m];
        }
        acc.trans *= tr;
    }
}
