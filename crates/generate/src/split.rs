//! Splitting a hexahedral cell into other element types so that neighbours agree.
//!
//! One global rule makes every split conforming: a quad face that is cut into two triangles is
//! always cut along the diagonal through its vertex of **smallest global id**. Both elements that
//! share the face see the same ids, so they cut it the same way. Hexes are given in VTK order
//! (bottom 0‥3 counter-clockwise seen from the top 4‥7, which sits above it).

use shellmarch_mesh::ElemType;

/// Index (0‥3) of the smallest id of a quad.
#[inline]
pub(crate) fn argmin4(q: &[u32]) -> usize {
    let mut m = 0;
    for i in 1..4 {
        if q[i] < q[m] {
            m = i;
        }
    }
    m
}

/// A quad face listed counter-clockwise seen from outside, cut by the min-id rule into two
/// triangles, also counter-clockwise seen from outside.
#[inline]
pub(crate) fn split_quad(f: [u32; 4]) -> [[u32; 3]; 2] {
    let i = argmin4(&f);
    let a = f[i];
    let b = f[(i + 1) % 4];
    let c = f[(i + 2) % 4];
    let d = f[(i + 3) % 4];
    [[a, b, c], [a, c, d]]
}

/// A positive VTK wedge cut into three positive tets; each quad face is cut by the min-id rule.
/// (A total order never produces the cyclic diagonal pattern that has no 3-tet split.)
pub(crate) fn wedge_to_tets(p: [u32; 6]) -> [[u32; 4]; 3] {
    let mut q = p;
    let m = (0..6).min_by_key(|&i| p[i]).unwrap();
    if m >= 3 {
        // Swap the triangles; reversing both keeps the orientation.
        q = [p[3], p[5], p[4], p[0], p[2], p[1]];
    }
    let m = (0..3).min_by_key(|&i| q[i]).unwrap();
    let r = |i: usize| q[(i + m) % 3];
    let s = |i: usize| q[3 + (i + m) % 3];
    let (v0, v1, v2, v3, v4, v5) = (r(0), r(1), r(2), s(0), s(1), s(2));
    if v1.min(v5) < v2.min(v4) {
        [[v0, v1, v2, v5], [v0, v1, v5, v4], [v0, v4, v5, v3]]
    } else {
        [[v0, v1, v2, v4], [v0, v4, v2, v5], [v0, v4, v5, v3]]
    }
}

/// A hex cut into two wedges along the bottom diagonal through the bottom's min-id vertex.
/// Requires the top's min-id vertex to sit above the bottom's (true for layered numberings, where
/// `id = layer * n + column`), so the bottom and top triangles follow the min-id rule.
#[inline]
pub(crate) fn hex_to_wedges(h: [u32; 8]) -> [[u32; 6]; 2] {
    let i = argmin4(&h[..4]);
    debug_assert_eq!(
        argmin4(&h[4..]),
        i,
        "hex top and bottom diagonals must be parallel"
    );
    let b = |j: usize| h[(i + j) % 4];
    let t = |j: usize| h[4 + (i + j) % 4];
    [
        [b(0), b(1), b(2), t(0), t(1), t(2)],
        [b(0), b(2), b(3), t(0), t(2), t(3)],
    ]
}

/// A hex cut into six tets: two wedges ([`hex_to_wedges`]), each into three ([`wedge_to_tets`]).
#[inline]
pub(crate) fn hex_to_tets(h: [u32; 8]) -> [[u32; 4]; 6] {
    let [w0, w1] = hex_to_wedges(h);
    let a = wedge_to_tets(w0);
    let b = wedge_to_tets(w1);
    [a[0], a[1], a[2], b[0], b[1], b[2]]
}

/// The faces of a hex in the mesh crate's order (outward, counter-clockwise).
#[inline]
pub(crate) fn hex_face(h: &[u32; 8], f: usize) -> [u32; 4] {
    let l = ElemType::Hex.faces()[f];
    [
        h[l[0] as usize],
        h[l[1] as usize],
        h[l[2] as usize],
        h[l[3] as usize],
    ]
}

/// A hex split around a centre vertex: every face becomes a pyramid (quad base, apex at the
/// centre) or, where `tri[f]`, two tets (the face cut by the min-id rule). Faces are indexed as in
/// `ElemType::Hex.faces()`: 0 −x, 1 +x, 2 −y, 3 +y, 4 bottom, 5 top.
pub(crate) fn hex_centre_split(
    h: &[u32; 8],
    centre: u32,
    tri: [bool; 6],
    mut pyr: impl FnMut([u32; 5]),
    mut tet: impl FnMut([u32; 4]),
) {
    for (f, &t) in tri.iter().enumerate() {
        let q = hex_face(h, f);
        if t {
            for [a, b, c] in split_quad(q) {
                // Outward triangle reversed: its normal then points at the centre.
                tet([a, c, b, centre]);
            }
        } else {
            pyr([q[0], q[3], q[2], q[1], centre]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn vol(t: ElemType, p: &[[f64; 3]], v: &[u32]) -> f64 {
        let q: Vec<[f64; 3]> = v.iter().map(|&i| p[i as usize]).collect();
        t.signed_volume(&q)
    }

    #[test]
    fn wedge_splits_are_positive_and_fill_the_wedge_for_every_id_order() {
        let p = ElemType::Wedge.reference_points();
        // All 720 id assignments: the volumes must be positive and add up.
        let mut perm: Vec<u32> = (0..6).collect();
        let mut count = 0;
        permute(&mut perm, 0, &mut |ids| {
            // Vertex i gets global id ids[i]; positions are indexed by the id.
            let mut pos = vec![[0.0; 3]; 6];
            for i in 0..6 {
                pos[ids[i] as usize] = p[i];
            }
            let w: [u32; 6] = ids.try_into().unwrap();
            let tets = wedge_to_tets(w);
            let mut total = 0.0;
            for t in tets {
                let v = vol(ElemType::Tet, &pos, &t);
                assert!(v > 0.0, "{ids:?} → {t:?}: {v}");
                total += v;
            }
            assert!((total - 0.5).abs() < 1e-12);
            count += 1;
        });
        assert_eq!(count, 720);
    }

    #[test]
    fn hex_splits_are_positive_and_fill_the_hex() {
        let p = ElemType::Hex.reference_points();
        let h = [0, 1, 2, 3, 4, 5, 6, 7];
        let t: f64 = hex_to_tets(h)
            .iter()
            .map(|t| {
                let v = vol(ElemType::Tet, p, t);
                assert!(v > 0.0);
                v
            })
            .sum();
        assert!((t - 1.0).abs() < 1e-12);
        let w: f64 = hex_to_wedges(h)
            .iter()
            .map(|w| vol(ElemType::Wedge, p, w))
            .sum();
        assert!((w - 1.0).abs() < 1e-12);
        let mut pos = p.to_vec();
        pos.push([0.5, 0.5, 0.5]);
        let total = std::cell::Cell::new(0.0);
        hex_centre_split(
            &h,
            8,
            [true, false, true, false, false, true],
            |y| {
                let v = vol(ElemType::Pyramid, &pos, &y);
                assert!(v > 0.0);
                total.set(total.get() + v)
            },
            |t| {
                let v = vol(ElemType::Tet, &pos, &t);
                assert!(v > 0.0);
                total.set(total.get() + v)
            },
        );
        assert!((total.get() - 1.0).abs() < 1e-12);
    }

    fn permute(v: &mut Vec<u32>, k: usize, f: &mut dyn FnMut(&[u32])) {
        if k == v.len() {
            f(v);
            return;
        }
        for i in k..v.len() {
            v.swap(k, i);
            permute(v, k + 1, f);
            v.swap(k, i);
        }
    }
}
