//! The default `volume` step (`render.step` unset).
//!
//! The rule: **dt = ½ · min over clusters of the cluster's volume-weighted median element
//! size**, where an element's size is the mean length of its edges and the median is taken by
//! volume: half of the cluster's volume lies in elements no larger than it. A ray spends path
//! length in each element in proportion to the element's volume (averaged over directions), so
//! this is the element size along the typical stretch of a ray, whatever the element counts: a
//! boundary layer of many thin cells holds many elements but little volume, and no longer sets
//! the step of the whole far field. On a mesh of uniform size it is the median size, as before.
//!
//! Each cluster's size depends on that cluster alone (all its elements, in an order that does
//! not depend on their numbering), and the minimum over clusters is an all-reduce, so the step
//! is the same on 1 rank and on N ranks.

use shellmarch_mesh::{Cluster, ElemType};

/// The cluster's volume-weighted median element size (see the module doc); `None` for a
/// cluster with no element of finite positive size and volume.
pub fn cluster_size(c: &Cluster) -> Option<f64> {
    let mut hv: Vec<(f64, f64)> = Vec::with_capacity(c.elements.total());
    let mut p = [[0.0; 3]; 8];
    for t in ElemType::ALL {
        let n = t.num_vertices();
        for i in 0..c.elements.count(t) {
            let v = c.elements.vertices(t, i);
            let mut ok = v.len() == n;
            for (pk, &vk) in p.iter_mut().zip(v) {
                match c.positions.get(vk as usize) {
                    Some(&q) => *pk = q,
                    None => ok = false,
                }
            }
            if !ok {
                continue;
            }
            // Every face edge once per face it bounds: each edge counts twice, uniformly.
            let (mut sum, mut m) = (0.0, 0usize);
            for f in t.faces() {
                for e in 0..f.len() {
                    let (a, b) = (p[f[e] as usize], p[f[(e + 1) % f.len()] as usize]);
                    sum += ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2))
                        .sqrt();
                    m += 1;
                }
            }
            let h = sum / m as f64;
            let vol = t.signed_volume(&p[..n]).abs();
            if h.is_finite() && h > 0.0 && vol.is_finite() && vol > 0.0 {
                hv.push((h, vol));
            }
        }
    }
    weighted_median(hv)
}

/// The default step from the smallest [`cluster_size`] over all clusters.
pub fn default_dt(smallest_cluster_size: f64) -> f64 {
    0.5 * smallest_cluster_size
}

/// The smallest `h` such that the weights of the pairs with `h' <= h` reach half the total.
/// Sorted by (h, weight) in total order first, so the answer (and the summation order) does not
/// depend on the pairs' order.
fn weighted_median(mut hv: Vec<(f64, f64)>) -> Option<f64> {
    hv.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
    let total: f64 = hv.iter().map(|x| x.1).sum();
    (total.is_finite() && total > 0.0).then_some(())?;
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
        // Independent of the order.
        hv.reverse();
        assert_eq!(weighted_median(hv), Some(1.4));
        // Equal weights: the plain (lower) median.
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
        let h = cluster_size(&c).unwrap();
        // Mean edge of a unit cube from its corners' differences: 1 to rounding.
        assert!((h - 1.0).abs() < 1e-12, "{h}");
        // Without the large cubes, the small ones' size.
        let mut small = Cluster::new(1);
        for k in 0..10 {
            push_cube(&mut small, [k as f64, 0.0, 0.0], 0.01);
        }
        let hs = cluster_size(&small).unwrap();
        assert!((hs - 0.01).abs() < 1e-12, "{hs}");
        assert_eq!(cluster_size(&Cluster::new(2)), None);
    }
}
