//! Integration along an element's chord: `volume` samples on the global grid t_k = k·dt
//! (exact transfer-function evaluation or the [`SampleTable`]), `exact` by
//! [`exact_linear`](crate::exact_linear) (the chord cut into pieces where the field is not
//! linear), path length and element count; and the point field at a point of an element.

use crate::cluster::{Elem, MarchCluster};
use crate::exact::exact_linear;
use crate::exit::ExitHit;
use crate::optics::{Accum, SampleTable, TransferFunction};
use crate::params::{MarchParams, Mode};
use crate::ray::RayFrame;
use crate::shape;
use shellmarch_mesh::{Association, ElemType};

impl<'a> MarchCluster<'a> {
    /// The point field at an exit hit, interpolated on the exit triangle (where the field is
    /// linear: a tet's face); `None` for a grazing exit (no barycentrics).
    #[inline]
    pub(crate) fn scalar_on_exit(&self, e: &Elem, h: &ExitHit) -> Option<f64> {
        // Also `None` for a NaN sum.
        if h.ws.is_nan() || h.ws <= 0.0 {
            return None;
        }
        let s = |k: usize| {
            if e.has_sv {
                e.sv[h.tri[k]]
            } else {
                self.scalar[e.ids[h.tri[k]] as usize]
            }
        };
        Some((h.w[0] * s(0) + h.w[1] * s(1) + h.w[2] * s(2)) / h.ws)
    }

    pub(crate) fn scalar_at(&self, e: &Elem, q_world: [f64; 3], pts_world: &[[f64; 3]]) -> f64 {
        match self.association {
            Association::Cell => self.scalar[self.type_offset[e.t as usize] + e.i],
            Association::Point => {
                let n = e.t.num_vertices();
                let w = shape::locate(e.t, &pts_world[..n], q_world);
                (0..n).map(|k| w[k] * self.scalar[e.ids[k] as usize]).sum()
            }
        }
    }

    /// The point field at world point `q` in `e` (inverse map of its own type).
    // The first n of eight slots, two arrays indexed alike.
    #[allow(clippy::needless_range_loop)]
    pub(crate) fn scalar_at_point(&self, e: &Elem, q: [f64; 3]) -> f64 {
        let mut pw = [[0.0; 3]; 8];
        for k in 0..e.n {
            pw[k] = self.positions[e.ids[k] as usize];
        }
        self.scalar_at(e, q, &pw[..e.n])
    }

    /// Integrates `e` over [t0, t1]. `ends`: the point field at t0 and t1 where it is linear
    /// along the chord (tets), so no inverse map is needed.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    // The first n of eight slots, two arrays indexed alike.
    #[allow(clippy::needless_range_loop)]
    pub(crate) fn integrate(
        &self,
        ray: &RayFrame,
        e: &Elem,
        t0: f64,
        t1: f64,
        ends: Option<(f64, f64)>,
        prm: &MarchParams,
        acc: &mut Accum,
        value: &mut f64,
        k_next: &mut f64,
        table: bool,
    ) {
        let table = self.sample_table.filter(|_| table);
        let n = e.n;
        let gather = || {
            let mut pw = [[0.0; 3]; 8];
            for k in 0..n {
                pw[k] = self.positions[e.ids[k] as usize];
            }
            pw
        };
        match prm.mode {
            Mode::ElementCount => *value += 1.0,
            Mode::PathLength => *value += t1 - t0,
            Mode::Volume { dt } => {
                // Samples with t0 <= k·dt < t1 belong to this element; k = 1, 2, … (none at the
                // eye). The first element of a segment finds its k by `ceil`; each later one
                // starts where the one before stopped (its t0 is that element's t1), so every
                // sample of the segment is taken exactly once.
                let mut k = if k_next.is_nan() {
                    ceil_exact(t0 / dt).max(1.0)
                } else {
                    *k_next
                };
                if k * dt >= t1 {
                    *k_next = k;
                    return;
                }
                // In a tet a point field is linear, so along the chord it is linear in t
                // between the values at the chord's ends (`ends`): the tet walk's loop.
                if let Some((sa, sb)) = ends {
                    sample_linear_slow(dt, t0, t1, sa, sb, prm, acc, k_next, k, table);
                    return;
                }
                let alpha_exp = dt / prm.tf.unit_distance;
                let pw = gather();
                // A pyramid's, wedge's or hex's point field: each sample's inverse map starts
                // from the previous sample's parametric point (the first from the centre), a
                // few Newton steps fewer than from the centre each time.
                let warm = self.association == Association::Point && e.t != ElemType::Tet;
                let mut r_prev = shape::centre(e.t);
                while k * dt < t1 {
                    let ts = k * dt;
                    let s = if warm {
                        let (w, r) = shape::locate_from(e.t, &pw[..n], ray.at(ts), r_prev);
                        r_prev = r;
                        (0..n).map(|k| w[k] * self.scalar[e.ids[k] as usize]).sum()
                    } else {
                        self.scalar_at(e, ray.at(ts), &pw[..n])
                    };
                    k += 1.0;
                    if sample_add(&prm.tf, alpha_exp, s, table, acc)
                        && acc.opacity() >= prm.early_termination
                    {
                        *k_next = k;
                        return;
                    }
                }
                *k_next = k;
            }
            Mode::Exact => {
                // Tets: s is linear along the chord. Other types: the chord is cut into 4 pieces
                // with s linear on each between isoparametric values (documented approximation).
                if let Some((sa, sb)) = ends {
                    exact_linear(&prm.tf, sa, sb, t1 - t0, acc);
                    return;
                }
                let pw = gather();
                let pieces = if e.t == ElemType::Tet || self.association == Association::Cell {
                    1
                } else {
                    4
                };
                let mut ta = t0;
                let mut sa = self.scalar_at(e, ray.at(t0), &pw[..n]);
                for k in 1..=pieces {
                    let tb = t0 + (t1 - t0) * k as f64 / pieces as f64;
                    let sb = self.scalar_at(e, ray.at(tb), &pw[..n]);
                    exact_linear(&prm.tf, sa, sb, tb - ta, acc);
                    ta = tb;
                    sa = sb;
                }
            }
        }
    }
}

/// `volume` samples k·dt in [t0, t1) of a chord along which the field is linear from `sa` to
/// `sb` (a tet with a point field): what [`MarchCluster::integrate`] does with `ends`, bitwise.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub(crate) fn sample_linear(
    dt: f64,
    t0: f64,
    t1: f64,
    sa: f64,
    sb: f64,
    prm: &MarchParams,
    acc: &mut Accum,
    k_next: &mut f64,
    table: Option<&SampleTable>,
) {
    let k = if k_next.is_nan() {
        ceil_exact(t0 / dt).max(1.0)
    } else {
        *k_next
    };
    if k * dt >= t1 {
        *k_next = k;
        return;
    }
    sample_linear_slow(dt, t0, t1, sa, sb, prm, acc, k_next, k, table);
}

/// The sampling loop of [`sample_linear`] (out of line: most elements hold no sample).
#[allow(clippy::too_many_arguments)]
#[inline(never)]
pub(crate) fn sample_linear_slow(
    dt: f64,
    t0: f64,
    t1: f64,
    sa: f64,
    sb: f64,
    prm: &MarchParams,
    acc: &mut Accum,
    k_next: &mut f64,
    mut k: f64,
    table: Option<&SampleTable>,
) {
    let alpha_exp = dt / prm.tf.unit_distance;
    if let Some((c, alpha, ln_keep)) = table.and_then(|t| t.constant_between(&prm.tf, sa, sb)) {
        if let Some(n) = samples_before(k, dt, t1) {
            *k_next = k + constant_run(c, alpha, ln_keep, n, prm.early_termination, acc);
            return;
        }
    }
    // The field's slope along the chord, once per element (no division per sample).
    let g = if t1 > t0 { (sb - sa) / (t1 - t0) } else { 0.0 };
    // The accumulator in locals (not through `acc` per sample: its stores and reloads were
    // the loop's critical path).
    let mut a = *acc;
    while k * dt < t1 {
        let ts = k * dt;
        let s = sa + g * (ts - t0);
        k += 1.0;
        if sample_add(&prm.tf, alpha_exp, s, table, &mut a) && a.opacity() >= prm.early_termination
        {
            break;
        }
    }
    *acc = a;
    *k_next = k;
}

/// How many samples j·dt, j = k, k + 1, …, lie below `t1` (`k·dt < t1`), exactly as the
/// sample loop counts them; `None` where a guess and two corrections do not find it.
#[inline]
pub(crate) fn samples_before(k: f64, dt: f64, t1: f64) -> Option<f64> {
    let mut n = (ceil_exact(t1 / dt) - k).max(1.0);
    for _ in 0..2 {
        if n > 1.0 && (k + n - 1.0) * dt >= t1 {
            n -= 1.0;
        }
    }
    for _ in 0..2 {
        if (k + n) * dt < t1 {
            n += 1.0;
        }
    }
    ((k + n - 1.0) * dt < t1 && (k + n) * dt >= t1).then_some(n)
}

/// `n` samples of one colour `c` and opacity `alpha` (`ln_keep` = ln(1 − α)) composited in
/// closed form: transmittance T·(1 − α)^m and colour c·(T − T·(1 − α)^m), which is what m
/// passes of [`Accum::add`] sum to (up to rounding). Stops after the first sample at which the
/// opacity reaches `early_termination`, as the loop does. Returns the samples taken.
#[inline(never)]
pub(crate) fn constant_run(
    c: [f64; 3],
    alpha: f64,
    ln_keep: f64,
    n: f64,
    early_termination: f64,
    acc: &mut Accum,
) -> f64 {
    if !(alpha > 0.0) {
        return n;
    }
    let t = acc.trans;
    let floor = 1.0 - early_termination;
    let mut m = n;
    let mut t_m = t * (n * ln_keep).exp();
    if 1.0 - t_m >= early_termination {
        // The first sample at which T·(1 − α)^i ≤ 1 − early_termination.
        let i = if t <= floor || !(floor > 0.0) {
            1.0
        } else {
            ceil_exact((floor / t).ln() / ln_keep).max(1.0)
        };
        if i < n {
            m = i;
            t_m = t * (m * ln_keep).exp();
        }
    }
    let w = t - t_m;
    acc.rgb[0] += w * c[0];
    acc.rgb[1] += w * c[1];
    acc.rgb[2] += w * c[2];
    acc.trans = t_m;
    m
}

/// One `volume` sample of scalar `s` added to `acc` (exactly, or from `table`); whether it
/// was visible.
#[inline(always)]
pub(crate) fn sample_add(
    tf: &TransferFunction,
    alpha_exp: f64,
    s: f64,
    table: Option<&SampleTable>,
    acc: &mut Accum,
) -> bool {
    match table {
        Some(t) => {
            let (c, alpha) = t.sample(tf, alpha_exp, s);
            if alpha > 0.0 {
                acc.add(c, alpha);
            }
            alpha > 0.0
        }
        None => {
            let (c, a) = tf.eval(s);
            if a > 0.0 {
                acc.add(c, 1.0 - (1.0 - a).powf(alpha_exp));
            }
            a > 0.0
        }
    }
}

/// `x.ceil()` without a libm call (the baseline x86-64 target has no rounding instruction):
/// exact for |x| < 2^52, where truncation to an integer is exact; other values go to `ceil`.
#[inline]
pub(crate) fn ceil_exact(x: f64) -> f64 {
    if x.abs() < 4.0e15 {
        let i = x as i64 as f64;
        if i < x {
            i + 1.0
        } else if i == 0.0 {
            // ceil(-0.5) is -0.0: keep the sign of zero as `ceil` does.
            i.copysign(x)
        } else {
            i
        }
    } else {
        x.ceil()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn const_tf(c: [f64; 3], a: f64) -> TransferFunction {
        TransferFunction {
            range: [0.0, 1.0],
            points: vec![[0.0, c[0], c[1], c[2], a], [1.0, c[0], c[1], c[2], a]],
            unit_distance: 1.0,
        }
    }

    #[test]
    fn exact_constant_opacity_matches_beer_lambert() {
        let tf = const_tf([1.0, 0.5, 0.25], 0.3);
        for len in [0.1, 1.0, 2.5] {
            let mut acc = Accum::new();
            exact_linear(&tf, 0.2, 0.7, len, &mut acc);
            let alpha = 1.0 - (1.0f64 - 0.3).powf(len);
            assert!(
                (acc.opacity() - alpha).abs() < 1e-12,
                "{} vs {alpha}",
                acc.opacity()
            );
            // Constant colour: premultiplied colour = c · alpha.
            assert!(
                (acc.rgb[1] - 0.5 * alpha).abs() < 1e-9,
                "{} vs {}",
                acc.rgb[1],
                0.5 * alpha
            );
        }
    }

    #[test]
    fn exact_ramp_matches_dense_midpoint_sampling() {
        let tf = TransferFunction {
            range: [0.0, 1.0],
            points: vec![
                [0.0, 0.0, 0.0, 1.0, 0.0],
                [0.4, 0.0, 1.0, 0.0, 0.6],
                [1.0, 1.0, 0.0, 0.0, 0.1],
            ],
            unit_distance: 0.5,
        };
        let (s0, s1, len) = (-0.1, 1.2, 1.7);
        let mut ex = Accum::new();
        exact_linear(&tf, s0, s1, len, &mut ex);
        // Independent reference: 200 000 midpoint slabs.
        let n = 200_000;
        let dt = len / n as f64;
        let mut r = Accum::new();
        for k in 0..n {
            let f = (k as f64 + 0.5) / n as f64;
            let (c, a) = tf.eval(s0 + (s1 - s0) * f);
            r.add(c, 1.0 - (1.0 - a).powf(dt / tf.unit_distance));
        }
        for m in 0..3 {
            assert!(
                (ex.rgb[m] - r.rgb[m]).abs() < 1e-6,
                "channel {m}: {} vs {}",
                ex.rgb[m],
                r.rgb[m]
            );
        }
        assert!((ex.trans - r.trans).abs() < 1e-7);
    }

    #[test]
    fn samples_before_counts_as_the_loop_does() {
        let mut x = 0.3127_f64;
        for _ in 0..20_000 {
            x = (x * 7.919 + 0.37) % 1.0;
            let dt = 1e-3 + x * 0.05;
            let k = (x * 1e4).floor() + 1.0;
            let t1 = k * dt + x * 3.0 + dt * ((x * 1e6) % 1.0);
            if k * dt >= t1 {
                continue;
            }
            let mut n = 0.0;
            while (k + n) * dt < t1 {
                n += 1.0;
            }
            assert_eq!(samples_before(k, dt, t1), Some(n), "k {k} dt {dt} t1 {t1}");
        }
        // t1 exactly on a grid point: that sample is not taken
        assert_eq!(samples_before(3.0, 0.5, 2.5), Some(2.0));
    }

    #[test]
    fn constant_run_equals_the_sample_loop() {
        // The closed form against m passes of `Accum::add`, with and without early termination,
        // from a fresh and a partly opaque accumulator. Tolerance: the loop's m rounding steps
        // against one exp (relative 1e-12 over ≤ 5000 samples).
        for &(alpha, n, et, t0) in &[
            (0.0024, 500.0, 0.99, 1.0),
            (0.0024, 5000.0, 0.99, 1.0),
            (0.3, 40.0, 0.99, 0.5),
            (0.3, 40.0, 2.0, 1.0),
            (0.05, 3.0, 0.99, 0.011),
            (0.05, 1.0, 0.99, 0.005),
        ] {
            let c = [0.2, 0.5, 0.9];
            let mut a = Accum::new();
            a.trans = t0;
            let mut b = a;
            let mut m_loop = 0.0;
            while m_loop < n {
                b.add(c, alpha);
                m_loop += 1.0;
                if b.opacity() >= et {
                    break;
                }
            }
            let m = constant_run(c, alpha, (1.0 - alpha).ln(), n, et, &mut a);
            assert_eq!(m, m_loop, "alpha {alpha} n {n} et {et}");
            assert!((a.trans - b.trans).abs() <= 1e-12 * b.trans.max(1e-300) + 1e-15);
            for k in 0..3 {
                assert!((a.rgb[k] - b.rgb[k]).abs() < 1e-12, "{:?} {:?}", a, b);
            }
        }
        // invisible runs change nothing
        let mut a = Accum::new();
        assert_eq!(constant_run([1.0; 3], 0.0, 0.0, 7.0, 0.99, &mut a), 7.0);
        assert_eq!(a, Accum::new());
    }

    #[test]
    fn ceil_exact_is_ceil() {
        let mut xs = vec![
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.0,
            -1.0,
            1.5,
            -1.5,
            2.0 - 1e-16,
            4e15,
            -4e15,
        ];
        xs.extend([
            1e300,
            -1e300,
            f64::INFINITY,
            f64::NEG_INFINITY,
            4503599627370495.5,
        ]);
        let mut x = 1.234_567f64;
        for _ in 0..10_000 {
            x = (x * 7.919 + 0.37) % 1000.0 - 500.0;
            xs.push(x);
            xs.push(x.round());
            xs.push(f64::from_bits(x.round().to_bits() + 1));
        }
        for &x in &xs {
            assert_eq!(ceil_exact(x).to_bits(), x.ceil().to_bits(), "{x:e}");
        }
        assert!(ceil_exact(f64::NAN).is_nan());
    }
}
