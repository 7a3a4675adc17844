mod common;
use common::*;
use shellmarch_generate::{lander, lander_stats, LanderGeometry, LanderParams, Partition};
use shellmarch_mesh::{ElemType, GlobalIdSource, Mesh};
use std::collections::HashMap;

fn params(elements: usize, clusters: usize, partition: Partition) -> LanderParams {
    LanderParams {
        elements,
        clusters,
        partition,
        seed: 3,
    }
}

fn all_volumes_positive(mesh: &Mesh) {
    for c in &mesh.clusters {
        for (t, i, _) in c.elements.iter() {
            let (p, n) = c.element_points(t, i);
            let v = t.signed_volume(&p[..n]);
            let (_, longest) = edge_range(t, &p[..n]);
            assert!(
                v > 1e-9 * longest.powi(3),
                "cluster {} {t:?} {i}: volume {v}, longest edge {longest}",
                c.id
            );
        }
    }
}

fn on_body(g: &LanderGeometry, p: [f64; 3]) -> bool {
    let o = g.centre;
    let at = |s: f64| {
        [
            o[0] + s * (p[0] - o[0]),
            o[1] + s * (p[1] - o[1]),
            o[2] + s * (p[2] - o[2]),
        ]
    };
    g.body_contains(at(1.0 - 1e-9)) && !g.body_contains(at(1.0 + 1e-9))
}

#[test]
fn conforming_positive_and_all_types_at_1e5() {
    let p = params(100_000, 4, Partition::Graph);
    let mesh = lander(&p).unwrap();
    let n = mesh.elements();
    assert!((n as f64 - 1e5).abs() < 0.3e5, "{n} elements");
    for t in ElemType::ALL {
        let f = mesh.count(t) as f64 / n as f64;
        assert!(f >= 0.01, "{t:?}: {:.2} %", 100.0 * f);
    }
    all_volumes_positive(&mesh);
    assert!(mesh.validate().is_clean(), "{:?}", mesh.validate());

    let g = LanderGeometry::standard();
    let boundary = check_conforming(&mesh);
    let (mut on_box, mut on_wall) = (0, 0);
    for f in &boundary {
        if f.iter().all(|&q| g.on_box(q, 1e-12)) {
            on_box += 1;
        } else if f.iter().all(|&q| on_body(&g, q)) {
            on_wall += 1;
        } else {
            panic!("boundary face {f:?} is neither on the box nor on the body: a crack");
        }
    }
    // Both boundaries are closed triangle surfaces (6 n² quads cut in two each).
    let s = lander_stats(&p);
    assert_eq!(on_box, 12 * s.n * s.n);
    assert_eq!(on_wall, 12 * s.n * s.n);
}

#[test]
fn sizes_land_near_the_request_and_match_the_stats() {
    for req in [
        1_000usize, 3_000, 10_000, 30_000, 100_000, 300_000, 1_000_000,
    ] {
        let p = params(req, 2, Partition::Sfc);
        let s = lander_stats(&p);
        let e = s.elements();
        assert!(
            (e as f64 - req as f64).abs() <= 0.3 * req as f64,
            "requested {req}, got {e}"
        );
        if req <= 100_000 {
            let m = lander(&p).unwrap();
            assert_eq!(
                [
                    m.count(ElemType::Tet),
                    m.count(ElemType::Pyramid),
                    m.count(ElemType::Wedge),
                    m.count(ElemType::Hex)
                ],
                [s.tets, s.pyramids, s.wedges, s.hexes]
            );
            all_volumes_positive(&m);
        }
    }
    // 10⁷ and 10⁸: counts only (the meshes themselves are in the benchmark); all types ≥ 1 %.
    for req in [10_000_000usize, 100_000_000] {
        let s = lander_stats(&params(req, 8, Partition::Sfc));
        let e = s.elements() as f64;
        assert!(
            (e - req as f64).abs() < 0.1 * req as f64,
            "requested {req}, got {e}"
        );
        for c in [s.tets, s.pyramids, s.wedges, s.hexes] {
            assert!(c as f64 >= 0.01 * e, "{req}: {s:?}");
        }
        assert!(s.max_aspect_ratio_bl >= 100.0);
    }
}

#[test]
fn the_body_is_a_hole() {
    let mesh = lander(&params(20_000, 3, Partition::Graph)).unwrap();
    let g = LanderGeometry::standard();
    let loc = Locator::new(&mesh);
    // Centre of the body and points just inside the wall: no element.
    for q in [
        g.centre,
        [0.0, 0.0, 0.0],
        [0.5, 0.1, -0.2],
        [-0.45, 0.0, 0.01],
        [0.05, 0.95, 0.0],
    ] {
        assert!(g.body_contains(q));
        assert!(
            loc.locate(q).is_empty(),
            "{q:?} inside the body is in an element"
        );
    }
    // Far field, just ahead of the nose, behind the base, beside the shoulder: in an element.
    for q in [
        [5.01, 2.03, -1.07],
        [-0.53, 0.011, 0.013],
        [1.2, 0.05, 0.02],
        [0.0513, 1.05, 0.011],
        [-3.9, 4.9, -4.9],
    ] {
        assert!(!g.body_contains(q));
        assert!(
            !loc.locate(q).is_empty(),
            "{q:?} in the domain is in no element"
        );
    }
}

#[test]
fn boundary_layer_wedges_reach_aspect_ratio_100() {
    for req in [10_000, 100_000] {
        let p = params(req, 2, Partition::Graph);
        let mesh = lander(&p).unwrap();
        let mut hi = 0.0f64;
        let mut lo = f64::INFINITY;
        for c in &mesh.clusters {
            for i in 0..c.elements.wedges.len() {
                let (pts, _) = c.element_points(ElemType::Wedge, i);
                let (s, l) = edge_range(ElemType::Wedge, &pts[..6]);
                hi = hi.max(l / s);
                lo = lo.min(l / s);
            }
        }
        assert!(hi >= 100.0, "{req}: largest wedge aspect ratio {hi}");
        let s = lander_stats(&p);
        assert!(
            (s.max_aspect_ratio_bl - hi).abs() <= 1e-9 * hi,
            "stats {} vs measured {hi}",
            s.max_aspect_ratio_bl
        );
        assert!((s.min_aspect_ratio_bl - lo).abs() <= 1e-9 * lo);
    }
}

#[test]
fn deterministic_by_params() {
    for how in Partition::ALL {
        let p = params(8_000, 3, how);
        let a = lander(&p).unwrap();
        let b = lander(&p).unwrap();
        assert!(a == b, "{how}: two runs differ");
        let c = lander(&LanderParams { seed: 4, ..p }).unwrap();
        assert!(a != c, "{how}: the seed changes nothing");
    }
}

#[test]
fn global_ids_and_fields() {
    let mesh = lander(&params(20_000, 5, Partition::Interleaved)).unwrap();
    let mut seen: HashMap<u64, [f64; 3]> = HashMap::new();
    let mut shared = 0;
    for c in &mesh.clusters {
        assert_eq!(c.global_id_source, GlobalIdSource::File);
        assert_eq!(c.global_ids.len(), c.positions.len());
        // Each cluster holds only the vertices it uses.
        let mut used = vec![false; c.positions.len()];
        for (_, _, v) in c.elements.iter() {
            for &i in v {
                used[i as usize] = true;
            }
        }
        assert!(used.iter().all(|&u| u));
        for (id, p) in c.global_ids.iter().zip(&c.positions) {
            if let Some(q) = seen.insert(*id, *p) {
                assert_eq!(&q, p, "seam vertex {id} differs between clusters");
                shared += 1;
            }
        }
        for name in ["pressure", "shock", "linear", "velocity"] {
            let f = c.field(name).unwrap_or_else(|| panic!("no {name}"));
            assert_eq!(f.len(), c.positions.len());
        }
        assert_eq!(c.field("velocity").unwrap().components, 3);
        let lin = c.field("linear").unwrap();
        for (p, v) in c.positions.iter().zip(&lin.values) {
            assert_eq!(*v, p[0] + 2.0 * p[1] + 3.0 * p[2]);
        }
    }
    assert!(shared > 0, "no seam vertices");
    // Shock: 1 upstream, 5 behind, a thin layer in between.
    let (lo, hi) = mesh.field_range("shock").unwrap();
    assert!(lo < 1.01 && hi > 4.99, "{lo}..{hi}");
    // Pressure peaks ahead of the body centre (stagnation at the nose).
    let mut best = (f64::NEG_INFINITY, [0.0; 3]);
    for c in &mesh.clusters {
        for (p, v) in c.positions.iter().zip(&c.field("pressure").unwrap().values) {
            if *v > best.0 {
                best = (*v, *p);
            }
        }
    }
    assert!(
        best.1[0] < 0.0 && best.1[1].hypot(best.1[2]) < 0.5,
        "pressure peak at {:?}",
        best.1
    );
}
