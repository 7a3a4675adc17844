mod common;
use common::*;
use shellmarch_generate::{
    hard_case, GenerateError, HARD_CASES, INVERTED_ELEMENTS, NONPLANAR_JITTER, OFFSET_1E5,
    SEAM_OFFSET, SLIVERS,
};
use shellmarch_mesh::{ElemType, GlobalIdSource, Mesh};
use std::collections::HashSet;

fn total_volume(m: &Mesh) -> f64 {
    m.clusters
        .iter()
        .map(|c| {
            c.elements
                .iter()
                .map(|(t, i, _)| c.element_volume(t, i))
                .sum::<f64>()
        })
        .sum()
}

#[test]
fn every_case_builds_with_linear_field_and_global_ids() {
    for name in HARD_CASES {
        let m = hard_case(name).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert!(m.elements() > 0, "{name}");
        for c in &m.clusters {
            assert_eq!(c.global_id_source, GlobalIdSource::File, "{name}");
            assert_eq!(c.global_ids.len(), c.positions.len(), "{name}");
            let ids: HashSet<u64> = c.global_ids.iter().copied().collect();
            assert_eq!(
                ids.len(),
                c.positions.len(),
                "{name}: duplicate ids in a cluster"
            );
            let lin = c
                .field("linear")
                .unwrap_or_else(|| panic!("{name}: no linear field"));
            for (p, v) in c.positions.iter().zip(&lin.values) {
                assert_eq!(*v, p[0] + 2.0 * p[1] + 3.0 * p[2], "{name}");
            }
        }
        if *name != "inverted" {
            assert_eq!(
                m.validate().inverted_total(),
                0,
                "{name}: {:?}",
                m.validate()
            );
        }
    }
    assert!(matches!(
        hard_case("nope"),
        Err(GenerateError::UnknownHardCase(_))
    ));
}

#[test]
fn single_elements_and_unit_cube() {
    let t = hard_case("single_tet").unwrap();
    assert_eq!(t.count(ElemType::Tet), 1);
    assert!((total_volume(&t) - 1.0 / 6.0).abs() < 1e-15);
    let h = hard_case("single_hex").unwrap();
    assert_eq!(h.count(ElemType::Hex), 1);
    assert!((total_volume(&h) - 1.0).abs() < 1e-15);
    let c = hard_case("unit_cube_tets").unwrap();
    assert_eq!(c.elements(), c.count(ElemType::Tet));
    assert!((total_volume(&c) - 1.0).abs() < 1e-14);
    // Exactly fills the cube: boundary faces all on the cube's surface, total area 6.
    let mut area = 0.0;
    for f in check_conforming(&c) {
        assert!((0..3).any(|k| f.iter().all(|p| p[k] == 0.0) || f.iter().all(|p| p[k] == 1.0)));
        area += 0.5 * norm(cross(sub(f[1], f[0]), sub(f[2], f[0])));
    }
    assert!((area - 6.0).abs() < 1e-13);
    let loc = Locator::new(&c);
    assert_eq!(loc.locate([0.3, 0.61, 0.27]).len(), 1);
    assert!(loc.locate([1.01, 0.5, 0.5]).is_empty());
}

#[test]
fn slivers_are_flat_positive_and_conforming() {
    let m = hard_case("slivers").unwrap();
    check_conforming(&m);
    let c = &m.clusters[0];
    let mut flat = 0;
    let mut flattest = f64::INFINITY;
    for i in 0..c.elements.tets.len() {
        let (p, _) = c.element_points(ElemType::Tet, i);
        let v = c.element_volume(ElemType::Tet, i);
        assert!(v > 0.0);
        let (shortest, longest) = edge_range(ElemType::Tet, &p[..4]);
        // Normalised volume: 1 for a regular tet; a sliver has no short edge but no volume.
        let q = v / (longest.powi(3) / (6.0 * 2f64.sqrt()));
        if q < 1e-2 {
            flat += 1;
            assert!(
                shortest >= 1.0,
                "a sliver, not a needle or cap: shortest edge {shortest}"
            );
        }
        flattest = flattest.min(q);
    }
    assert_eq!(flat, SLIVERS);
    assert!(flattest < 1e-5, "flattest normalised volume {flattest}");
    assert!(m.validate().is_clean(), "{:?}", m.validate());
}

#[test]
fn nonplanar_hex_faces_are_warped() {
    let m = hard_case("nonplanar_hex").unwrap();
    check_conforming(&m);
    assert!(m.validate().is_clean());
    assert!((total_volume(&m) - 1.0).abs() < 0.05);
    let c = &m.clusters[0];
    let mut warps = Vec::new();
    for (t, _, v) in c.elements.iter() {
        assert_eq!(t, ElemType::Hex);
        for f in t.faces() {
            let p: Vec<[f64; 3]> = f
                .iter()
                .map(|&i| c.positions[v[i as usize] as usize])
                .collect();
            let n = cross(sub(p[1], p[0]), sub(p[2], p[0]));
            let off = dot(sub(p[3], p[0]), n).abs() / norm(n);
            warps.push(off / 0.25);
        }
    }
    warps.sort_by(f64::total_cmp);
    let max = *warps.last().unwrap();
    let median = warps[warps.len() / 2];
    eprintln!("out-of-plane / edge: median {median:.4}, max {max:.4} (jitter {NONPLANAR_JITTER})");
    assert!(max > 0.3, "largest warp {max}");
    assert!(median > 0.1, "median warp {median}");
    assert!(warps[0] > 1e-6, "a planar quad");
}

#[test]
fn seams_gap_and_overlap() {
    for (name, sign) in [("seam_gap", 1.0), ("seam_overlap", -1.0)] {
        let m = hard_case(name).unwrap();
        assert_eq!(m.clusters.len(), 2);
        let ids0: HashSet<u64> = m.clusters[0].global_ids.iter().copied().collect();
        assert!(
            m.clusters[1].global_ids.iter().all(|i| !ids0.contains(i)),
            "{name}: shared ids"
        );
        let max0 = m.clusters[0]
            .positions
            .iter()
            .map(|p| p[0])
            .fold(f64::MIN, f64::max);
        let min1 = m.clusters[1]
            .positions
            .iter()
            .map(|p| p[0])
            .fold(f64::MAX, f64::min);
        assert_eq!(max0, 0.5);
        assert!(
            ((min1 - max0) - sign * SEAM_OFFSET).abs() < 1e-15,
            "{name}: {}",
            min1 - max0
        );
        assert!(m.validate().is_clean());
        // Each cluster is conforming on its own; the seam faces are boundary in both.
        check_conforming(&m);
    }
}

#[test]
fn inverted_has_the_documented_elements() {
    let mut m = hard_case("inverted").unwrap();
    for t in ElemType::ALL {
        assert!(m.count(t) > 0, "{t:?} missing");
    }
    let r = m.validate();
    for t in ElemType::ALL {
        let want = INVERTED_ELEMENTS.iter().filter(|(u, _)| *u == t).count();
        assert_eq!(r.inverted.get(t), want, "{t:?}");
    }
    let mut ex: Vec<(ElemType, usize)> = r
        .inverted_examples
        .iter()
        .map(|&(_, t, i)| (t, i))
        .collect();
    ex.sort();
    let mut want = INVERTED_ELEMENTS.to_vec();
    want.sort();
    assert_eq!(ex, want);
    // Every face matches up once the inverted ones are repaired (the repair keeps vertex sets).
    check_conforming(&m);
    assert_eq!(m.clusters[0].reorient_inverted(), INVERTED_ELEMENTS.len());
    assert!(m.validate().is_clean());
}

#[test]
fn offset_lander_is_far_from_the_origin() {
    let m = hard_case("offset_1e5").unwrap();
    let b = m.bounds().unwrap();
    assert!(b[0] > OFFSET_1E5 - 5.0 && b[3] < OFFSET_1E5 + 11.0, "{b:?}");
    for t in ElemType::ALL {
        assert!(m.count(t) > 0);
    }
    assert!(m.validate().is_clean(), "{:?}", m.validate());
    check_conforming(&m);
}

#[test]
fn roundoff_slivers_are_flat_by_roundoff_only_and_kept() {
    use shellmarch_generate::{ROUNDOFF_BOXES, ROUNDOFF_OFFSET, ROUNDOFF_TOP};
    let m = hard_case("roundoff_slivers").unwrap();
    check_conforming(&m);
    let c = &m.clusters[0];
    // Scale of the mesh: the largest box side.
    let l = 8.0f64;
    // Which region a local x lies in.
    let region = |x: f64| {
        ROUNDOFF_BOXES
            .iter()
            .find(|b| x >= b[0] - 1e-9 && x <= b[1] + 1e-9)
            .expect("every vertex in a region")
    };
    let (mut flat, mut zero, mut negative) = ([0usize; 4], [0usize; 4], [0usize; 4]);
    for (t, i, v) in c.elements.iter() {
        let vol = c.element_volume(t, i);
        let tol = c.volume_tolerance(t, i);
        // Flat elements: every vertex on the wall plane of its region.
        let on_wall = v.iter().all(|&k| {
            let p = c.positions[k as usize];
            let (x, y) = (p[0] - ROUNDOFF_OFFSET, p[1] - ROUNDOFF_OFFSET);
            let [x0, _, sx, sy] = *region(x);
            // Within rounding of the offset coordinate (ulp(1e5) = 1.5e-11).
            (p[2] - ROUNDOFF_OFFSET - (sx * (x - x0) + sy * y)).abs() < 1e-10
        });
        if on_wall {
            flat[t as usize] += 1;
            // Round-off only: far below anything an element of this size could have.
            assert!(vol.abs() <= 1e-12 * l.powi(3), "{t:?} {i}: vol {vol:e}");
            assert!(vol.abs() <= tol, "{t:?} {i}: vol {vol:e} tol {tol:e}");
            zero[t as usize] += (vol == 0.0) as usize;
            negative[t as usize] += (vol < 0.0) as usize;
        } else {
            assert!(
                vol > tol && vol > 1e-3,
                "{t:?} {i}: thick element vol {vol:e}"
            );
        }
    }
    eprintln!("flat {flat:?} zero {zero:?} negative {negative:?}");
    assert_eq!(flat, [32, 0, 32, 0], "32 flat tets and 32 flat wedges");
    for t in [ElemType::Tet, ElemType::Wedge] {
        assert!(
            zero[t as usize] >= 16,
            "{t:?}: volumes exactly 0 on the dyadic walls"
        );
        assert!(
            negative[t as usize] > 0,
            "{t:?}: some volumes negative by round-off"
        );
    }
    let v = m.validate();
    assert_eq!(v.inverted_total(), 0, "{v:?}");
    assert_eq!(v.degenerate_total(), 64, "{v:?}");
    assert_eq!(
        v.flat_nonpositive.tetra,
        zero[0] + negative[0],
        "flat tets with volume ≤ 0"
    );
    assert_eq!(v.flat_nonpositive.wedge, zero[2] + negative[2]);
    // The mesh fills the regions exactly: ∫∫ (top − wall) dx dy over x ∈ [x0, x1], y ∈ [0, 4].
    let mut want = 0.0;
    for [x0, x1, sx, sy] in ROUNDOFF_BOXES {
        let lx = x1 - x0;
        want += lx * 4.0 * ROUNDOFF_TOP - sx * 0.5 * lx * lx * 4.0 - sy * lx * 8.0;
    }
    // Element volumes are exact to ~1e-11 each at this offset; ~700 elements.
    assert!(
        (total_volume(&m) - want).abs() < 1e-8,
        "{} vs {want}",
        total_volume(&m)
    );
    // A grossly inverted element among the flat ones is still reported, and the repair
    // touches only it.
    let mut bad = m.clone();
    ElemType::Hex.reorient(&mut bad.clusters[0].elements.hexes[5]);
    let v = bad.validate();
    assert_eq!(v.inverted.hexahedron, 1, "{v:?}");
    assert_eq!(v.inverted_total(), 1);
    assert_eq!(bad.clusters[0].reorient_inverted(), 1);
    assert_eq!(bad, m);
}
