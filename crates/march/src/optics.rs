//! The one optical model: a piecewise-linear transfer function and emission–absorption.

use serde::{Deserialize, Serialize};

/// Piecewise-linear transfer function over the normalised scalar `s' = (s − lo) / (hi − lo)`.
/// Each control point is `[s', r, g, b, a]`; colours are linear RGB; `a` is the opacity of a
/// slab `unit_distance` thick, so the extinction is σ = −ln(1 − a) / unit_distance.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TransferFunction {
    pub range: [f64; 2],
    pub points: Vec<[f64; 5]>,
    pub unit_distance: f64,
}

/// Opacity is clamped below 1 so σ stays finite.
pub const MAX_OPACITY: f64 = 1.0 - 1e-9;

impl TransferFunction {
    /// Normalised scalar.
    #[inline]
    pub fn normalise(&self, s: f64) -> f64 {
        let w = self.range[1] - self.range[0];
        if w > 0.0 {
            (s - self.range[0]) / w
        } else {
            0.5
        }
    }

    /// Colour and opacity at the *normalised* scalar `x` (clamped to the end points).
    #[inline]
    pub fn eval_normalised(&self, x: f64) -> ([f64; 3], f64) {
        let p = &self.points;
        if p.is_empty() {
            return ([0.0; 3], 0.0);
        }
        let (c, a) = if x <= p[0][0] || !x.is_finite() {
            ([p[0][1], p[0][2], p[0][3]], p[0][4])
        } else if x >= p[p.len() - 1][0] {
            let l = p[p.len() - 1];
            ([l[1], l[2], l[3]], l[4])
        } else {
            // p.len() is small (a handful of points): linear search beats anything clever.
            let mut k = 0;
            while k + 1 < p.len() && p[k + 1][0] < x {
                k += 1;
            }
            let (a0, a1) = (p[k], p[k + 1]);
            let w = a1[0] - a0[0];
            let f = if w > 0.0 { (x - a0[0]) / w } else { 1.0 };
            (
                [
                    a0[1] + f * (a1[1] - a0[1]),
                    a0[2] + f * (a1[2] - a0[2]),
                    a0[3] + f * (a1[3] - a0[3]),
                ],
                a0[4] + f * (a1[4] - a0[4]),
            )
        };
        (c, a.clamp(0.0, MAX_OPACITY))
    }

    #[inline]
    pub fn eval(&self, s: f64) -> ([f64; 3], f64) {
        self.eval_normalised(self.normalise(s))
    }

    /// Extinction σ(s) per world unit.
    #[inline]
    pub fn sigma(&self, s: f64) -> f64 {
        -(1.0 - self.eval(s).1).ln() / self.unit_distance
    }

    /// Break points of the transfer function in *un-normalised* scalar units.
    pub fn breakpoints(&self) -> impl Iterator<Item = f64> + '_ {
        let w = self.range[1] - self.range[0];
        self.points.iter().map(move |p| self.range[0] + p[0] * w)
    }

    /// True when the opacity is zero over the whole scalar interval [s0, s1]: elements there
    /// contribute nothing and can be skipped.
    pub fn is_empty_over(&self, s0: f64, s1: f64) -> bool {
        let (lo, hi) = (s0.min(s1), s0.max(s1));
        if self.eval(lo).1 > 0.0 || self.eval(hi).1 > 0.0 {
            return false;
        }
        !self
            .breakpoints()
            .zip(&self.points)
            .any(|(s, p)| s > lo && s < hi && p[4] > 0.0)
    }
}

/// Front-to-back accumulator of premultiplied colour.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Accum {
    /// Premultiplied colour.
    pub rgb: [f64; 3],
    /// Transmittance left (1 − opacity).
    pub trans: f64,
}

impl Accum {
    pub fn new() -> Accum {
        Accum {
            rgb: [0.0; 3],
            trans: 1.0,
        }
    }
    #[inline]
    pub fn opacity(&self) -> f64 {
        1.0 - self.trans
    }
    /// Adds a slab of opacity `alpha` and colour `c` behind what is there.
    #[inline]
    pub fn add(&mut self, c: [f64; 3], alpha: f64) {
        let w = self.trans * alpha;
        self.rgb[0] += w * c[0];
        self.rgb[1] += w * c[1];
        self.rgb[2] += w * c[2];
        self.trans *= 1.0 - alpha;
    }
    pub fn rgba(&self) -> [f64; 4] {
        [self.rgb[0], self.rgb[1], self.rgb[2], 1.0 - self.trans]
    }
}

/// Colour and sample opacity α = 1 − (1 − a)^q of a transfer function at one `volume` dt
/// (q = dt / unit_distance), tabulated on a uniform grid of the normalised scalar with linear
/// interpolation: a sample costs a lookup instead of the piece search and a `powf`.
///
/// Colour is linear within a transfer-function piece, so its interpolation is exact (up to
/// rounding); α is smooth within a piece, so its interpolation error is at most h²/8·max |α''|
/// with h = 1/[`SampleTable::CELLS`] (|α''| = q |q − 1| (1 − a)^(q−2) a'²). Measured on the
/// benchmark's transfer function (`tests/fast_path.rs`): max |Δα| 7.0e-10 at q = 0.98 (its
/// 4 × default dt), 1.3e-8 at q = 0.245 (default dt), 5.1e-8 at q = 2.5. Cells that contain a
/// break point, NaN and infinite scalars, and transfer functions whose opacities need clamping
/// take the exact path ([`TransferFunction::eval`] and `powf`). Finite scalars below or above
/// the range (a far field past the transfer function's end) take the exact path's value there,
/// which is constant (the first or last point, when no point lies outside [0, 1]): computed
/// once by that path, so the same (bitwise, but within rounding of the range's ends, where the
/// cell coordinate `(s − lo) · CELLS / (hi − lo)` may round across them), with no `powf` per
/// sample.
#[derive(Clone, Debug)]
pub struct SampleTable {
    tf: TransferFunction,
    q: f64,
    /// r, g, b, α at node i (normalised scalar i / CELLS).
    rows: Vec<[f64; 4]>,
    /// Cells to take exactly.
    exact: Vec<bool>,
    /// The exact path's colour and α for every finite normalised scalar < 0 / ≥ 1, where it is
    /// constant (`None`: where it is not).
    below: Option<([f64; 3], f64)>,
    above: Option<([f64; 3], f64)>,
    /// ln(1 − α) of `below` and `above` (0 where absent), for runs composited in closed form.
    ln_keep: [f64; 2],
    /// Cells per unit of the scalar (`CELLS / (range[1] − range[0])`; 0 for an empty range):
    /// a sample's cell coordinate is one multiplication, no division.
    scale: f64,
}

impl SampleTable {
    /// Cells over the normalised scalar range.
    pub const CELLS: usize = 4096;

    pub fn new(tf: &TransferFunction, q: f64) -> SampleTable {
        let n = Self::CELLS;
        let rows = (0..=n)
            .map(|i| {
                let (c, a) = tf.eval_normalised(i as f64 / n as f64);
                [c[0], c[1], c[2], 1.0 - (1.0 - a).powf(q)]
            })
            .collect();
        let clamped = tf
            .points
            .iter()
            .any(|p| !(p[4] >= 0.0 && p[4] <= MAX_OPACITY));
        let exact = (0..n)
            .map(|i| {
                let (x0, x1) = (i as f64 / n as f64, (i + 1) as f64 / n as f64);
                clamped || tf.points.iter().any(|p| p[0] > x0 && p[0] < x1)
            })
            .collect();
        // `eval_normalised` returns the first point for x <= p[0].x and the last for
        // x >= p[last].x; below 0 (above 1) that is every x when p[0].x >= 0 (when
        // p[0].x < 1 and p[last].x <= 1).
        let exact_at = |x: f64| {
            let (c, a) = tf.eval_normalised(x);
            (
                c,
                if a > 0.0 {
                    1.0 - (1.0 - a).powf(q)
                } else {
                    0.0
                },
            )
        };
        let (below, above) = match (tf.points.first(), tf.points.last()) {
            (Some(p0), Some(pl)) => (
                (p0[0] >= 0.0).then(|| exact_at(-1.0)),
                (p0[0] < 1.0 && pl[0] <= 1.0).then(|| exact_at(1.0)),
            ),
            _ => (None, None),
        };
        let ln_keep = [below, above].map(|v| v.map_or(0.0, |(_, a)| (1.0 - a).ln()));
        SampleTable {
            tf: tf.clone(),
            q,
            rows,
            exact,
            below,
            above,
            ln_keep,
            scale: {
                let w = tf.range[1] - tf.range[0];
                let sc = n as f64 / w;
                if w > 0.0 && sc.is_finite() {
                    sc
                } else {
                    0.0
                }
            },
        }
    }

    /// The colour, α and ln(1 − α) that [`SampleTable::sample`] returns for every scalar
    /// between `s0` and `s1` when both lie more than one table cell beyond the same end of
    /// the range, where it returns one constant (`tf` is the table's); `None` otherwise
    /// (also for a NaN or infinite end). Runs of such samples are composited in closed form.
    #[inline]
    pub fn constant_between(
        &self,
        tf: &TransferFunction,
        s0: f64,
        s1: f64,
    ) -> Option<([f64; 3], f64, f64)> {
        // A NaN or infinite end: `sample` takes the exact path there (not the constant).
        if !(self.scale > 0.0 && s0.is_finite() && s1.is_finite()) {
            return None;
        }
        let (lo, hi) = (s0.min(s1), s0.max(s1));
        let (xl, xh) = (
            (lo - tf.range[0]) * self.scale,
            (hi - tf.range[0]) * self.scale,
        );
        let (v, ln_keep) = if xl > Self::CELLS as f64 + 1.0 && xh.is_finite() {
            (self.above, self.ln_keep[1])
        } else if xh < -1.0 && xl.is_finite() {
            (self.below, self.ln_keep[0])
        } else {
            (None, 0.0)
        };
        v.map(|(c, a)| (c, a, ln_keep))
    }

    /// Built for this transfer function and exponent?
    pub fn matches(&self, tf: &TransferFunction, q: f64) -> bool {
        self.q.to_bits() == q.to_bits() && self.tf == *tf
    }

    /// Colour and α at scalar `s` (`tf` and `q` are the ones the table was built for).
    #[inline]
    pub fn sample(&self, tf: &TransferFunction, q: f64, s: f64) -> ([f64; 3], f64) {
        let x = if self.scale > 0.0 {
            (s - tf.range[0]) * self.scale
        } else {
            tf.normalise(s) * Self::CELLS as f64
        };
        if x >= 0.0 && x < Self::CELLS as f64 {
            let i = x as usize;
            if !self.exact[i] {
                let f = x - i as f64;
                let (r0, r1) = (&self.rows[i], &self.rows[i + 1]);
                let l = |k: usize| r0[k] + f * (r1[k] - r0[k]);
                return ([l(0), l(1), l(2)], l(3));
            }
        } else if x.is_finite() {
            // Outside the range.
            if let Some(v) = if x >= Self::CELLS as f64 {
                self.above
            } else {
                self.below
            } {
                return v;
            }
        }
        let (c, a) = tf.eval(s);
        (
            c,
            if a > 0.0 {
                1.0 - (1.0 - a).powf(q)
            } else {
                0.0
            },
        )
    }
}
