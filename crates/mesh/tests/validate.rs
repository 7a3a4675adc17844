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
