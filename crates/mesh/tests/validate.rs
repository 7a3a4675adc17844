//! Validation's volume classes: flat by round-off (kept) vs inverted (reported).

use shellmarch_mesh::{Cluster, ElemType};

fn cluster(p: Vec<[f64; 3]>, tets: Vec<[u32; 4]>) -> Cluster {
    let mut c = Cluster::new(0);
    c.positions = p;
    c.elements.tets = tets;
    c.derive_global_ids_from_positions();
    c
}

#[test]
fn a_small_inverted_tet_in_a_large_mesh_is_inverted_not_degenerate() {
    // A 1000-unit tet and, far away, an inverted 1e-3-unit one (volume −1.7e-10). A tolerance
    // relative to the cluster (1e-12 × diagonal³ ≈ 5e-3) would call the small one degenerate.
    let s = 1e-3;
    let c = cluster(
        vec![
            [0.0, 0.0, 0.0],
            [1e3, 0.0, 0.0],
            [0.0, 1e3, 0.0],
            [0.0, 0.0, 1e3],
            [5.0, 5.0, 5.0],
            [5.0 + s, 5.0, 5.0],
            [5.0, 5.0 + s, 5.0],
            [5.0, 5.0, 5.0 + s],
        ],
        vec![[0, 1, 2, 3], [4, 6, 5, 7]],
    );
    assert!(c.element_volume(ElemType::Tet, 1) < -1e-10);
    let v = c.validate();
    assert_eq!(v.inverted.tetra, 1, "{v:?}");
    assert_eq!(v.degenerate_total(), 0, "{v:?}");
    assert!(c.element_is_inverted(ElemType::Tet, 1));
    assert!(!c.element_is_inverted(ElemType::Tet, 0));
}

#[test]
fn a_flat_tet_far_from_the_origin_is_degenerate_whatever_its_sign() {
    // Four points of the plane z = x·√2/10 + y·√3/10 at x, y ≈ 1e5 + small: the stored z
    // carries rounding of ulp(1e5) ≈ 1.5e-11, so the computed volume is round-off. Both windings
    // must be "degenerate", neither "inverted", and the repair must leave them alone.
    let o = 1e5;
    let z = |x: f64, y: f64| o + x * 2f64.sqrt() / 10.0 + y * 3f64.sqrt() / 10.0;
    let pts: Vec<[f64; 3]> = [(0.13, 0.0), (1.07, 0.21), (0.91, 1.33), (0.05, 0.97)]
        .iter()
        .map(|&(x, y)| [o + x, o + y, z(x, y)])
        .collect();
    let mut c = cluster(pts, vec![[0, 1, 2, 3], [0, 2, 1, 3]]);
    let (v0, v1) = (
        c.element_volume(ElemType::Tet, 0),
        c.element_volume(ElemType::Tet, 1),
    );
    // Exact volume is 0: both computed volumes are rounding, about (face area ≈ 1) × ulp(1e5)
    // = 1.5e-11 at most; a thickness the stored coordinates cannot resolve.
    assert!(v0.abs() < 1.5e-11 && v1.abs() < 1.5e-11, "{v0:e} {v1:e}");
    assert!(v0 != 0.0, "the case must carry rounding");
    let v = c.validate();
    assert_eq!(v.inverted_total(), 0, "{v:?}");
    assert_eq!(v.degenerate.tetra, 2, "{v:?}");
    assert_eq!(c.reorient_inverted(), 0);
    assert_eq!(c.elements.tets, vec![[0, 1, 2, 3], [0, 2, 1, 3]]);
}

/// One pyramid over the unit square, apex `apex`, global ids 0..5 (the base's diagonal is
/// 0–2: vertex 0 has the smallest id).
fn pyramid(base_z: [f64; 4], apex: [f64; 3]) -> Cluster {
    let mut c = Cluster::new(0);
    c.positions = vec![
        [0.0, 0.0, base_z[0]],
        [1.0, 0.0, base_z[1]],
        [1.0, 1.0, base_z[2]],
        [0.0, 1.0, base_z[3]],
        apex,
    ];
    c.global_ids = (0..5).collect();
    c.elements.pyramids.push([0, 1, 2, 3, 4]);
    c
}

#[test]
fn orientation_classes_as_the_marcher_sees_them() {
    use shellmarch_mesh::Orientation;
    // Every reference element is positive; its vertex order mirrored, it is mirrored as a whole,
    // and `reorient_mirrored` gives the original order back.
    for t in ElemType::ALL {
        let mut c = Cluster::new(0);
        c.positions = t.reference_points().to_vec();
        c.global_ids = (0..c.positions.len() as u64).collect();
        let mut v: Vec<u32> = (0..t.num_vertices() as u32).collect();
        let orig = v.clone();
        t.reorient(&mut v);
        match t {
            ElemType::Tet => c.elements.tets.push(v.clone().try_into().unwrap()),
            ElemType::Pyramid => c.elements.pyramids.push(v.clone().try_into().unwrap()),
            ElemType::Wedge => c.elements.wedges.push(v.clone().try_into().unwrap()),
            ElemType::Hex => c.elements.hexes.push(v.clone().try_into().unwrap()),
        }
        assert_eq!(c.orientation(t, 0), Orientation::Mirrored, "{t:?}");
        assert_eq!(c.validate().mirrored.get(t), 1, "{t:?}");
        assert_eq!(c.reorient_mirrored(), 1);
        assert_eq!(c.elements.vertices(t, 0), &orig[..], "{t:?}");
        assert_eq!(c.orientation(t, 0), Orientation::Positive, "{t:?}");
        assert_eq!(
            c.validate().mirrored.total() + c.validate().tangled.total(),
            0
        );
    }
    // A pyramid on a warped base (corners 1 and 3 raised by 0.2) with its apex at height 0.05
    // over the centre. The marcher's split (diagonal 0–2) is a valley, at height 0 over the
    // centre; the other split (diagonal 1–3) a ridge at 0.2. The apex is above the one and below
    // the other: the corner tets at 0 and 2 (base triangles of the 1–3 split) are negative, the
    // others positive. Tangled, not mirrored, and left as it is.
    let mut c = pyramid([0.0, 0.2, 0.0, 0.2], [0.5, 0.5, 0.05]);
    assert_eq!(c.orientation(ElemType::Pyramid, 0), Orientation::Tangled);
    let r = c.validate();
    assert_eq!((r.tangled.pyramid, r.mirrored.pyramid), (1, 0));
    assert_eq!(c.reorient_mirrored(), 0);
    // The same base with the apex well above it: positive.
    let c = pyramid([0.0, 0.2, 0.0, 0.2], [0.5, 0.5, 1.0]);
    assert_eq!(c.orientation(ElemType::Pyramid, 0), Orientation::Positive);
    // Flat: the apex on a planar base.
    let c = pyramid([0.0; 4], [0.5, 0.5, 0.0]);
    assert_eq!(c.orientation(ElemType::Pyramid, 0), Orientation::Flat);
}
