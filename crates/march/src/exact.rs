//! Exact emission–absorption along a chord over which the scalar is linear (the `exact` mode).
//!
//! The model is the renderer's one optical model: colour c(s) and opacity a(s) piecewise linear
//! in the normalised scalar, extinction σ = −ln(1 − a) / unit_distance, emission density c σ.
//! Along a chord of length `len` over which s is linear, the chord is cut at the transfer
//! function's break points; on each piece c and a are linear in the chord parameter g ∈ [0, 1].
//!
//! - **Values on a piece** come from the transfer-function segment that contains the piece's
//!   midpoint, evaluated at both ends by that segment's linear formula. Evaluating the transfer
//!   function *at* a break point would take the value of whichever side the search lands on —
//!   wrong for a piece that starts at a step (two points with the same x).
//! - **Optical depth** τ(g) = (l/u) · g · mean(−ln(1 − a)) over [a(0), a(g)], the mean written as
//!   −ln(1 − a_lo) + D(y), y = 1 − (1 − a_hi)/(1 − a_lo), D(y) = 1 + (1 − y) ln(1 − y) / y
//!   = Σ_{j≥1} y^j / (j (j + 1)) — a series of positive terms for small y, so nothing divides a
//!   cancellation by a small Δa (the closed form (P(w_b) − P(w_a)) / Δa does).
//! - **Emission** ∫ c σ l e^{−τ} dg by 5-point Gauss–Legendre on adaptive sub-pieces over each
//!   of which τ grows by at most [`MAX_SUB_TAU`] and 1 − a changes by at most a factor
//!   [`MAX_W_RATIO`] (σ = −ln(1 − a) is logarithmically singular at a = 1), so the integrand is
//!   close to a low-degree polynomial on each and the rule is accurate to ~1e-10 relative. Sub-pieces stop once the piece's
//!   transmittance is below e^{−[`TAU_CUTOFF`]}: nothing behind contributes at f64 precision.
//!   An optically thick piece is therefore neither under-resolved (one 5-point rule over a τ of
//!   hundreds gave errors of tens of per cent) nor expensive (≤ [`MAX_SUB_PIECES`] sub-pieces).
//!
//! The GPU shader (`shaders/march.wgsl`, `exact_piece`) follows the same rules in f32.

use crate::optics::{Accum, TransferFunction, MAX_OPACITY};

/// Largest growth of the optical depth over one Gauss–Legendre sub-piece.
pub const MAX_SUB_TAU: f64 = 0.5;
/// Largest ratio of 1 − a between the ends of one sub-piece: −ln(1 − a) has a logarithmic
/// singularity at a = 1, so near it sub-pieces shrink geometrically; at a ratio of 1.5 the
/// singularity lies 2/(R − 1) = 4 half-lengths away and the 5-point rule is accurate to ~1e-10.
pub const MAX_W_RATIO: f64 = 1.5;
/// Optical depth behind which a piece contributes nothing (e^{−40} ≈ 4e-18).
pub const TAU_CUTOFF: f64 = 40.0;
/// At most this many sub-pieces per piece. Each adaptive sub-piece adds ~MAX_SUB_TAU/2 or more
/// to τ (its length is halved only until the growth fits), so the cut-off is reached well before.
pub const MAX_SUB_PIECES: usize = 256;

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

/// −ln(1 − a), with a clamped to [0, MAX_OPACITY].
#[inline]
fn neg_log1m(a: f64) -> f64 {
    -(-a.clamp(0.0, MAX_OPACITY)).ln_1p()
}

/// Mean of −ln(1 − a) over a linear in [p, q] (either order), without cancellation.
#[cfg(test)]
fn mean_neg_log1m(p: f64, q: f64) -> f64 {
    mean_nl(p, neg_log1m(p), q, neg_log1m(q))
}

/// [`mean_neg_log1m`] given n_p = −ln(1 − p) and n_q = −ln(1 − q): with lo ≤ hi and w = 1 − a
/// it is n_lo + D(y), y = 1 − w_hi / w_lo, D(y) = 1 + (1 − y) ln(1 − y) / y, where
/// ln(1 − y) = n_lo − n_hi (no further logarithm); a series for small y.
#[inline]
fn mean_nl(p: f64, np: f64, q: f64, nq: f64) -> f64 {
    let (lo, n_lo, hi, n_hi) = if p <= q {
        (p, np, q, nq)
    } else {
        (q, nq, p, np)
    };
    let (lo, hi) = (lo.clamp(0.0, MAX_OPACITY), hi.clamp(0.0, MAX_OPACITY));
    let y = (hi - lo) / (1.0 - lo);
    let d = if y < 0.01 {
        // Σ_{j=1}^{8} y^j / (j (j + 1)); truncation < y^9 / 90 < 2e-20 (the closed form above
        // loses ~1e-15 / y to the difference of logarithms).
        const C: [f64; 8] = {
            let mut c = [0.0; 8];
            let mut j = 0;
            while j < 8 {
                c[j] = 1.0 / ((j + 1) as f64 * (j + 2) as f64);
                j += 1;
            }
            c
        };
        let mut s = 0.0;
        for c in C.iter().rev() {
            s = y * (c + s);
        }
        s
    } else {
        1.0 + (1.0 - y) * (n_lo - n_hi) / y
    };
    n_lo + d
}

/// The transfer-function segment containing normalised `x`: `Some(k)` for [x_k, x_{k+1}],
/// `None` outside the points (constant extension of the nearer end point).
// `!(x > …)` on purpose: NaN lies in no segment.
#[allow(clippy::neg_cmp_op_on_partial_ord)]
fn region(tf: &TransferFunction, x: f64) -> Option<usize> {
    let p = &tf.points;
    if p.len() < 2 || !(x > p[0][0]) || x >= p[p.len() - 1][0] {
        return None;
    }
    let mut k = 0;
    while k + 2 < p.len() && p[k + 1][0] < x {
        k += 1;
    }
    Some(k)
}

/// Colour and opacity at `x` by region `r`'s linear formula (x may lie on the region's ends);
/// outside the points, the nearer end point's values.
fn eval_in(tf: &TransferFunction, r: Option<usize>, x: f64) -> ([f64; 3], f64) {
    let p = &tf.points;
    let (c, a) = match r {
        Some(k) => {
            let (p0, p1) = (p[k], p[k + 1]);
            let w = p1[0] - p0[0];
            let f = if w > 0.0 {
                ((x - p0[0]) / w).clamp(0.0, 1.0)
            } else {
                1.0
            };
            (
                [
                    p0[1] + f * (p1[1] - p0[1]),
                    p0[2] + f * (p1[2] - p0[2]),
                    p0[3] + f * (p1[3] - p0[3]),
                ],
                p0[4] + f * (p1[4] - p0[4]),
            )
        }
        None => {
            let q = if x.is_finite() && x >= p[p.len() - 1][0] {
                p[p.len() - 1]
            } else {
                p[0]
            };
            ([q[1], q[2], q[3]], q[4])
        }
    };
    (c, a.clamp(0.0, MAX_OPACITY))
}

/// One piece of length `l` over which c and a go linearly from (ca, aa) to (cb, ab).
// Colour channels of several arrays indexed alike.
#[allow(clippy::needless_range_loop)]
fn piece(ca: [f64; 3], aa: f64, cb: [f64; 3], ab: f64, l: f64, u: f64, acc: &mut Accum) {
    let lu = l / u;
    let (na, nb) = (neg_log1m(aa), neg_log1m(ab));
    let total = lu * mean_nl(aa, na, ab, nb);
    if total <= 0.0 {
        return; // no extinction: no emission either (emission density is c σ)
    }
    let a_at = |g: f64| aa + (ab - aa) * g;
    let w_of = |a: f64| 1.0 - a.clamp(0.0, MAX_OPACITY);
    // Is [g0, g1] (with −ln(1 − a) = n0, n1 at its ends) short enough? dτ/dg = lu·n is monotone
    // over the piece, so the larger end bounds it; 1 − a may change by at most MAX_W_RATIO.
    let fits = |a0: f64, n0: f64, a1: f64, n1: f64, dg: f64| {
        let (w0, w1) = (w_of(a0), w_of(a1));
        lu * n0.max(n1) * dg <= MAX_SUB_TAU && w0.max(w1) <= MAX_W_RATIO * w0.min(w1)
    };
    // Sub-piece start: g, a, −ln(1 − a), and the optical depth there.
    let (mut g0, mut a0, mut n0, mut tau0) = (0.0f64, aa, na, 0.0f64);
    for it in 0..MAX_SUB_PIECES {
        // The longest sub-piece that fits (the whole piece in the common thin case); the last
        // allowed one takes the rest.
        let (mut g1, mut a1, mut n1) = (1.0, ab, nb);
        if it + 1 < MAX_SUB_PIECES && !fits(a0, n0, a1, n1, 1.0 - g0) {
            let mut dg = 0.5 * (1.0 - g0);
            for _ in 0..80 {
                g1 = g0 + dg;
                a1 = a_at(g1);
                n1 = neg_log1m(a1);
                if fits(a0, n0, a1, n1, dg) {
                    break;
                }
                dg *= 0.5;
            }
        }
        let mut rgb = [0.0; 3];
        for k in 0..5 {
            let g = g0 + (g1 - g0) * 0.5 * (GX[k] + 1.0);
            let a = a_at(g);
            let n = neg_log1m(a);
            let tau = tau0 + lu * (g - g0) * mean_nl(a0, n0, a, n);
            let wgt = 0.5 * GW[k] * (g1 - g0) * lu * n * (-tau).exp();
            for c in 0..3 {
                rgb[c] += wgt * (ca[c] + (cb[c] - ca[c]) * g);
            }
        }
        for c in 0..3 {
            acc.rgb[c] += acc.trans * rgb[c];
        }
        tau0 += lu * (g1 - g0) * mean_nl(a0, n0, a1, n1);
        (g0, a0, n0) = (g1, a1, n1);
        if g0 >= 1.0 || tau0 > TAU_CUTOFF {
            break;
        }
    }
    // Transmittance of the whole piece from the closed form (not the sum of sub-pieces).
    acc.trans *= (-total).exp();
}

/// Integrates emission–absorption exactly along a chord of length `len` over which the scalar
/// goes linearly from `s0` to `s1` (see the module doc for the rules and their accuracy).
pub fn exact_linear(tf: &TransferFunction, s0: f64, s1: f64, len: f64, acc: &mut Accum) {
    if len <= 0.0 || tf.points.is_empty() {
        return;
    }
    let (mut x0, mut x1) = (tf.normalise(s0), tf.normalise(s1));
    if !x0.is_finite() || !x1.is_finite() {
        // A non-finite scalar takes the first point's value (as `eval_normalised` does).
        x0 = tf.points[0][0] - 1.0;
        x1 = x0;
    }
    // Cut points in (0, 1) along the chord, on the stack for up to 14 transfer-function points
    // (this runs once per element).
    let mut buf = [0.0f64; 16];
    let mut heap: Vec<f64> = Vec::new();
    let on_stack = tf.points.len() + 2 <= buf.len();
    let mut n = 2;
    buf[1] = 1.0;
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
    for w in cuts.windows(2) {
        let (fa, fb) = (w[0], w[1]);
        let l = (fb - fa) * len;
        if l <= 0.0 {
            continue;
        }
        let xa = x0 + (x1 - x0) * fa;
        let xb = x0 + (x1 - x0) * fb;
        let r = region(tf, 0.5 * (xa + xb));
        let (ca, aa) = eval_in(tf, r, xa);
        let (cb, ab) = eval_in(tf, r, xb);
        piece(ca, aa, cb, ab, l, tf.unit_distance, acc);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Independent reference: `n` midpoint slabs of the same model (colour and opacity by
    /// `TransferFunction::eval` at each slab's midpoint, α = 1 − (1 − a)^(dt/u)); converges as
    /// O(dt²), so n = 4e6 puts it ~1e-10 from the integral for the cases below.
    fn dense(tf: &TransferFunction, s0: f64, s1: f64, len: f64, n: usize) -> Accum {
        let dt = len / n as f64;
        let mut r = Accum::new();
        for k in 0..n {
            let f = (k as f64 + 0.5) / n as f64;
            let (c, a) = tf.eval(s0 + (s1 - s0) * f);
            r.add(c, 1.0 - (1.0 - a).powf(dt / tf.unit_distance));
        }
        r
    }

    fn close(ex: &Accum, r: &Accum, tol: f64, what: &str) {
        for m in 0..3 {
            assert!(
                (ex.rgb[m] - r.rgb[m]).abs() < tol,
                "{what}: channel {m}: exact {} vs dense {}",
                ex.rgb[m],
                r.rgb[m]
            );
        }
        assert!(
            (ex.trans - r.trans).abs() < tol,
            "{what}: transmittance exact {} vs dense {}",
            ex.trans,
            r.trans
        );
    }

    /// A transfer function with a step (two points at x = 0.5): opacity jumps from 0.05 to 0.7
    /// and colour from blue to red. The piece starting at the step must take the right-hand
    /// values (crossing upwards) or the left-hand ones (crossing downwards).
    fn step_tf(u: f64) -> TransferFunction {
        TransferFunction {
            range: [0.0, 1.0],
            points: vec![
                [0.0, 0.0, 0.0, 1.0, 0.05],
                [0.5, 0.0, 0.2, 1.0, 0.05],
                [0.5, 1.0, 0.2, 0.0, 0.7],
                [1.0, 1.0, 0.8, 0.0, 0.4],
            ],
            unit_distance: u,
        }
    }

    #[test]
    fn a_step_in_the_transfer_function_is_taken_from_the_right_side() {
        let tf = step_tf(1.0);
        for (s0, s1) in [(0.2, 0.8), (0.8, 0.2), (0.5, 0.9), (0.9, 0.5), (0.1, 0.5)] {
            let mut ex = Accum::new();
            exact_linear(&tf, s0, s1, 1.3, &mut ex);
            let r = dense(&tf, s0, s1, 1.3, 400_000);
            close(&ex, &r, 1e-8, &format!("step, s {s0} → {s1}"));
        }
    }

    #[test]
    fn optically_thick_pieces_are_resolved() {
        // unit_distance 1e-2 over a chord of 1: σ·len up to ~2e3 at a → 1 − 1e-9; colour varying
        // fast. A single 5-point rule per piece is off by tens of per cent here.
        let tf = TransferFunction {
            range: [0.0, 1.0],
            points: vec![
                [0.0, 0.0, 0.0, 1.0, 0.0],
                [0.3, 0.0, 1.0, 0.0, 0.9],
                [1.0, 1.0, 0.0, 0.0, 1.0],
            ],
            unit_distance: 1e-2,
        };
        for (s0, s1, len) in [
            (0.0, 1.0, 1.0),
            (1.0, 0.0, 1.0),
            (0.05, 0.25, 0.5),
            (0.6, 0.2, 2.0),
        ] {
            let mut ex = Accum::new();
            exact_linear(&tf, s0, s1, len, &mut ex);
            let r = dense(&tf, s0, s1, len, 4_000_000);
            close(&ex, &r, 1e-7, &format!("thick, s {s0} → {s1}, len {len}"));
        }
    }

    #[test]
    fn nearly_constant_opacity_has_no_cancellation() {
        // Δa of 1e-12 over the piece: the mean of −ln(1 − a) must equal −ln(1 − a) to ~1e-15.
        let a = 0.37;
        let m = mean_neg_log1m(a, a + 1e-12);
        let want = -(1.0f64 - a).ln();
        assert!(
            ((m - want) / want).abs() < 1e-11,
            "mean {m} vs {want} (rel {:e})",
            (m - want) / want
        );
        // Against the closed form where it is well conditioned.
        let (p, q) = (0.1, 0.8);
        let prim = |w: f64| w * w.ln() - w;
        let closed = (prim(1.0 - q) - prim(1.0 - p)) / (q - p);
        assert!((mean_neg_log1m(p, q) - closed).abs() < 1e-14);
        assert!((mean_neg_log1m(q, p) - closed).abs() < 1e-14);
    }

    #[test]
    fn transparent_pieces_add_nothing_and_keep_transmittance() {
        let tf = step_tf(1.0);
        let mut tf0 = tf.clone();
        for p in &mut tf0.points {
            p[4] = 0.0;
        }
        let mut acc = Accum::new();
        exact_linear(&tf0, 0.0, 1.0, 5.0, &mut acc);
        assert_eq!(acc, Accum::new());
    }
}
