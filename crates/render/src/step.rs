//! The default `volume` step (`render.step` unset).
//!
//! **dt = min(½ · S, W / (2 · G))**, where
//! - **S** is the smallest over clusters of the cluster's *volume-weighted median element size*
//!   (an element's size is the mean length of its face edges; half of the sampled volume lies in
//!   elements no larger). A ray spends path length in each element in proportion to its volume,
//!   so this is the element size along the typical stretch of a ray: a boundary layer of many thin
//!   cells holds many elements but little volume and no longer sets the step of the far field.
//! - **W** is the transfer function's narrowest visible feature, in scalar units: the narrowest
//!   interval between neighbouring control points of which one has a non-zero opacity, times the
//!   range's width.
//! - **G** is the largest over clusters of the 99th percentile of the sampled elements' scalar
//!   change per length (the spread of the point field over an element's vertices divided by its
//!   size). W / G is the length along which a ray through the field's steep parts crosses one
//!   feature of the transfer function; two samples per feature resolve it. This term sets the step
//!   where a narrow transfer-function feature meets a steep field (a shock), whatever the
//!   elements' sizes there. A cell field has no such term.
//!
//! Each cluster's statistics come from a deterministic sample of its elements (every
//! ⌈n/4096⌉-th in the file's type order, [`StepSample`]) and depend on that cluster alone; the
//! clusters are combined by min and max reductions, so 1 and N ranks get the same dt. The
//! sample keeps vertex ids, so the statistics follow moved positions and new scalars.

use shellmarch_march::TransferFunction;
use shellmarch_mesh::{Cluster, ElemType};

/// Elements sampled per cluster (at most).
pub const SAMPLE: usize = 4096;
/// Quantile of the scalar change per length over a cluster's sampled elements.
pub const GRADIENT_QUANTILE: f64 = 0.99;
/// Samples per transfer-function feature crossed at the steep quantile's rate.
pub const SAMPLES_PER_FEATURE: f64 = 2.0;

/// A deterministic sample of a cluster's elements: type and vertex ids.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StepSample {
    elems: Vec<(ElemType, [u32; 8])>,
    /// Per sampled element its size and volume (NaN where not measurable), from the positions
    /// last measured: a new scalar needs only the spreads of its values.
    sizes: Vec<(f64, f64)>,
}

/// One cluster's step statistics (see the module doc).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepStats {
    /// Volume-weighted median element size.
    pub size: Option<f64>,
    /// The [`GRADIENT_QUANTILE`] of the point field's change per length (`None` for a cell
    /// field or no sample).
    pub gradient: Option<f64>,
}

impl StepSample {
    /// Every `⌈n/SAMPLE⌉`-th element of `c` in type order, measured over `c`'s positions.
    pub fn of(c: &Cluster) -> StepSample {
        let n = c.elements.total();
        let stride = n.div_ceil(SAMPLE).max(1);
        let mut elems = Vec::with_capacity(n.min(SAMPLE) + 1);
        let mut k = 0;
        for t in ElemType::ALL {
            for i in 0..c.elements.count(t) {
                if k % stride == 0 {
                    let v = c.elements.vertices(t, i);
                    let mut ids = [0u32; 8];
                    for (d, &s) in ids.iter_mut().zip(v) {
                        *d = s;
                    }
                    elems.push((t, ids));
                }
                k += 1;
            }
        }
        let mut s = StepSample {
            elems,
            sizes: Vec::new(),
        };
        s.measure(&c.positions);
        s
    }

    /// Renames the vertices: `new_of_old[old] = new` (the same elements: sizes unchanged).
    pub fn renumber(&mut self, new_of_old: &[u32]) {
        for (t, ids) in &mut self.elems {
            for v in &mut ids[..t.num_vertices()] {
                *v = new_of_old[*v as usize];
            }
        }
    }

    /// Measures the sampled elements' sizes (mean face-edge length) and volumes over
    /// `positions` (after they moved).
    pub fn measure(&mut self, positions: &[[f64; 3]]) {
        let mut p = [[0.0; 3]; 8];
        self.sizes = self
            .elems
            .iter()
            .map(|(t, ids)| {
                let n = t.num_vertices();
                for k in 0..n {
                    match positions.get(ids[k] as usize) {
                        Some(&q) => p[k] = q,
                        None => return (f64::NAN, f64::NAN),
                    }
                }
                // Every face edge once per face it bounds: each edge counts twice, uniformly.
                let (mut sum, mut m) = (0.0, 0usize);
                for f in t.faces() {
                    for e in 0..f.len() {
                        let (a, b) = (p[f[e] as usize], p[f[(e + 1) % f.len()] as usize]);
                        sum +=
                            ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2))
                                .sqrt();
                        m += 1;
                    }
                }
                (sum / m as f64, t.signed_volume(&p[..n]).abs())
            })
            .collect();
    }

    /// The statistics over the measured sizes and, for a point field, its values.
    pub fn stats(&self, point_scalar: Option<&[f64]>) -> StepStats {
        let mut hv: Vec<(f64, f64)> = Vec::with_capacity(self.elems.len());
        let mut grads: Vec<f64> = Vec::with_capacity(self.elems.len());
        for ((t, ids), &(h, vol)) in self.elems.iter().zip(&self.sizes) {
            if !(h.is_finite() && h > 0.0) {
                continue;
            }
            if vol.is_finite() && vol > 0.0 {
                hv.push((h, vol));
            }
            if let Some(s) = point_scalar {
                let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
                for &v in &ids[..t.num_vertices()] {
                    if let Some(&x) = s.get(v as usize) {
                        lo = lo.min(x);
                        hi = hi.max(x);
                    }
                }
                let g = (hi - lo) / h;
                if g.is_finite() {
                    grads.push(g);
                }
            }
        }
        grads.sort_unstable_by(f64::total_cmp);
        StepStats {
            size: weighted_median(hv),
            gradient: quantile(&grads, GRADIENT_QUANTILE),
        }
    }
}

/// The narrowest interval between neighbouring control points of which one has a non-zero
/// opacity, in scalar units; `None` if none has.
pub fn feature_width(tf: &TransferFunction) -> Option<f64> {
    let w = tf.range[1] - tf.range[0];
    tf.points
        .windows(2)
        .filter(|p| p[0][4] > 0.0 || p[1][4] > 0.0)
        .map(|p| (p[1][0] - p[0][0]) * w)
        .filter(|d| d.is_finite() && *d > 0.0)
        .min_by(f64::total_cmp)
}

/// The default step from the smallest cluster size `size` and the largest cluster gradient
/// `gradient` (0 or NaN: none) for transfer function `tf` (see the module doc).
pub fn default_dt(size: f64, gradient: f64, tf: &TransferFunction) -> f64 {
    let geo = 0.5 * size;
    match feature_width(tf) {
        Some(w) if gradient > 0.0 && gradient.is_finite() => {
            geo.min(w / (SAMPLES_PER_FEATURE * gradient))
        }
        _ => geo,
    }
}

/// The default step the renderer takes for `scene` over these (unprepared) clusters, as
/// [`default_dt`] of their statistics (for benchmarks that run rows at multiples of it).
pub fn default_dt_of(clusters: &[Cluster], scene: &crate::scene::Scene) -> f64 {
    let (mut size, mut grad) = (f64::INFINITY, 0.0f64);
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for c in clusters {
        let f = c.fields.iter().find(|f| f.name == scene.mesh.field);
        if let Some((a, b)) = f.and_then(|f| shellmarch_mesh::finite_range(&f.values)) {
            lo = lo.min(a);
            hi = hi.max(b);
        }
        let point = f
            .filter(|f| f.association == shellmarch_mesh::Association::Point)
            .map(|f| &f.values[..]);
        let st = StepSample::of(c).stats(point);
        if let Some(s) = st.size {
            size = size.min(s);
        }
        if let Some(g) = st.gradient {
            grad = grad.max(g);
        }
    }
    let range = if lo <= hi { (lo, hi) } else { (0.0, 1.0) };
    default_dt(size, grad, &crate::transfer_function(scene, range))
}

/// The value at quantile `q` of sorted `v` (the lower one).
fn quantile(v: &[f64], q: f64) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let i = ((v.len() - 1) as f64 * q).floor() as usize;
    Some(v[i.min(v.len() - 1)])
}

/// The smallest `h` such that the weights of the pairs with `h' <= h` reach half the total.
/// Sorted by (h, weight) in total order first, so the answer (and the summation order) does not
/// depend on the pairs' order.
fn weighted_median(mut hv: Vec<(f64, f64)>) -> Option<f64> {
    hv.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
    let total: f64 = hv.iter().map(|x| x.1).sum();
    if !(total > 0.0) || !total.is_finite() {
        return None;
    }
    let mut acc = 0.0;
    for &(h, w) in &hv {
        acc += w;
        if acc >= 0.5 * total {
            return Some(h);
        }
    }
    hv.last().map(|x| x.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weighted_median_follows_the_weights_not_the_counts() {
        // 1000 small elements of tiny volume and 10 large ones holding most of it.
        let mut hv: Vec<(f64, f64)> = (0..1000).map(|k| (0.01 + 1e-6 * k as f64, 1e-6)).collect();
        hv.extend((0..10).map(|k| (1.0 + 0.1 * k as f64, 1.0)));
        // Half of the volume (≈ 5.0005) is reached at the fifth large element.
        assert_eq!(weighted_median(hv.clone()), Some(1.4));
        hv.reverse();
        assert_eq!(weighted_median(hv), Some(1.4));
        let eq: Vec<(f64, f64)> = [5.0, 1.0, 3.0, 2.0, 4.0]
            .iter()
            .map(|&h| (h, 1.0))
            .collect();
        assert_eq!(weighted_median(eq), Some(3.0));
        assert_eq!(weighted_median(vec![]), None);
        assert_eq!(weighted_median(vec![(1.0, 0.0)]), None);
    }

    /// An axis-aligned box of side `h` at `o`, as a VTK hex.
    fn push_cube(c: &mut Cluster, o: [f64; 3], h: f64) {
        let b = c.positions.len() as u32;
        for &(dx, dy, dz) in &[
            (0., 0., 0.),
            (1., 0., 0.),
            (1., 1., 0.),
            (0., 1., 0.),
            (0., 0., 1.),
            (1., 0., 1.),
            (1., 1., 1.),
            (0., 1., 1.),
        ] {
            c.positions
                .push([o[0] + dx * h, o[1] + dy * h, o[2] + dz * h]);
        }
        c.elements.push(
            ElemType::Hex,
            &[b, b + 1, b + 2, b + 3, b + 4, b + 5, b + 6, b + 7],
        );
    }

    #[test]
    fn a_layer_of_many_small_cells_does_not_set_the_size() {
        // 8 unit cubes (mean edge 1, volume 8) and 4000 cubes of side 0.01 (volume 0.004): by
        // count the median is 0.01, by volume 1.
        let mut c = Cluster::new(0);
        for k in 0..8 {
            push_cube(&mut c, [k as f64, 0.0, 0.0], 1.0);
        }
        for k in 0..4000 {
            push_cube(
                &mut c,
                [0.01 * (k % 100) as f64, -1.0, 0.01 * (k / 100) as f64],
                0.01,
            );
        }
        let st = StepSample::of(&c).stats(None);
        let h = st.size.unwrap();
        assert!((h - 1.0).abs() < 1e-12, "{h}");
        assert_eq!(st.gradient, None);
        let e = StepSample::of(&Cluster::new(2)).stats(None);
        assert_eq!(e, StepStats::default());
    }

    #[test]
    fn sizes_follow_moved_positions_and_a_new_scalar_alone_keeps_them() {
        let mut c = Cluster::new(0);
        for k in 0..10 {
            push_cube(&mut c, [k as f64, 0.0, 0.0], 1.0);
        }
        let mut st = StepSample::of(&c);
        let s: Vec<f64> = c.positions.iter().map(|p| 3.0 * p[0]).collect();
        let a = st.stats(Some(&s));
        assert!((a.size.unwrap() - 1.0).abs() < 1e-12);
        // Each unit cube spans 3 in the field along x: change per length 3 / 1.
        assert!((a.gradient.unwrap() - 3.0).abs() < 1e-12, "{a:?}");
        // The mesh scaled by 2: the sizes double and the change per length halves once
        // measured again; a new scalar alone does not move the sizes.
        let moved: Vec<[f64; 3]> = c.positions.iter().map(|p| p.map(|x| 2.0 * x)).collect();
        let s2: Vec<f64> = s.iter().map(|x| 2.0 * x).collect();
        let b = st.stats(Some(&s2));
        assert_eq!(b.size, a.size);
        assert!((b.gradient.unwrap() - 6.0).abs() < 1e-12);
        st.measure(&moved);
        let m = st.stats(Some(&s));
        assert!((m.size.unwrap() - 2.0).abs() < 1e-12);
        assert!((m.gradient.unwrap() - 1.5).abs() < 1e-12, "{m:?}");
    }

    #[test]
    fn a_steep_field_and_a_narrow_feature_set_the_step() {
        // 100 unit cubes in a row; the field rises by 10 across cube 50 and by 0.1 across the
        // others: the 99th percentile change per length is 10 / 1 (mean edge 1) only if at
        // least 1 % of the cubes are steep, so two steep cubes of 100.
        let mut c = Cluster::new(0);
        for k in 0..100 {
            push_cube(&mut c, [k as f64, 0.0, 0.0], 1.0);
        }
        let s: Vec<f64> = c
            .positions
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let cube = i / 8;
                let x = p[0] - cube as f64;
                let rise = if cube == 50 || cube == 51 { 10.0 } else { 0.1 };
                cube as f64 + rise * x
            })
            .collect();
        let st = StepSample::of(&c).stats(Some(&s));
        assert!((st.size.unwrap() - 1.0).abs() < 1e-12);
        assert!((st.gradient.unwrap() - 10.0).abs() < 1e-12, "{:?}", st);
        // A transfer function over [0, 10] whose narrowest visible piece is 0.05 of it (0.5
        // in scalar units): dt = min(0.5 · 1, 0.5 / (2 · 10)) = 0.025.
        let tf = TransferFunction {
            range: [0.0, 10.0],
            points: vec![
                [0.0, 0.0, 0.0, 0.0, 0.0],
                [0.5, 1.0, 1.0, 1.0, 0.0],
                [0.55, 1.0, 1.0, 1.0, 0.5],
                [1.0, 1.0, 1.0, 1.0, 0.0],
            ],
            unit_distance: 1.0,
        };
        assert!((feature_width(&tf).unwrap() - 0.5).abs() < 1e-12);
        assert!((default_dt(1.0, 10.0, &tf) - 0.025).abs() < 1e-15);
        // No gradient (a cell field) or no visible feature: half the size.
        assert_eq!(default_dt(1.0, f64::NAN, &tf), 0.5);
        let clear = TransferFunction {
            points: vec![[0.0, 0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0, 0.0]],
            ..tf
        };
        assert_eq!(feature_width(&clear), None);
        assert_eq!(default_dt(1.0, 10.0, &clear), 0.5);
    }
}
