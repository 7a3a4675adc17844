mod common;
use common::*;
use shellmarch_generate::{hard_case, lander, partition, LanderGeometry, LanderParams, Partition};
use shellmarch_mesh::Mesh;
use std::collections::HashSet;

fn mesh(how: Partition, clusters: usize) -> Mesh {
    lander(&LanderParams {
        elements: 20_000,
        clusters,
        partition: how,
        seed: 5,
    })
    .unwrap()
}

/// Clusters are disjoint and together hold exactly the single-cluster mesh's elements.
fn same_elements(a: &Mesh, b: &Mesh) {
    let ka = element_keys(a);
    let kb = element_keys(b);
    let set: HashSet<_> = ka.iter().collect();
    assert_eq!(set.len(), ka.len(), "an element appears in two clusters");
    assert_eq!(ka, kb, "element sets differ");
}

#[test]
fn every_partition_covers_all_elements_once() {
    let whole = mesh(Partition::Sfc, 1);
    for how in Partition::ALL {
        let m = mesh(how, 6);
        assert_eq!(m.clusters.len(), 6);
        for (i, c) in m.clusters.iter().enumerate() {
            assert_eq!(c.id, i as u32);
            assert!(c.elements.total() > 0, "{how}: cluster {i} empty");
        }
        same_elements(&m, &whole);
        check_conforming(&m);
    }
}

fn balance(m: &Mesh) -> f64 {
    let sizes: Vec<f64> = m
        .clusters
        .iter()
        .map(|c| c.elements.total() as f64)
        .collect();
    let mean = sizes.iter().sum::<f64>() / sizes.len() as f64;
    sizes
        .iter()
        .map(|s| (s - mean).abs() / mean)
        .fold(0.0, f64::max)
}

#[test]
fn graph_and_sfc_are_balanced() {
    for k in [2, 5, 8, 13] {
        let g = mesh(Partition::Graph, k);
        eprintln!("k={k}: graph imbalance {:.4}", balance(&g));
        assert!(
            balance(&g) <= 0.10,
            "graph k={k}: imbalance {}",
            balance(&g)
        );
        let s = mesh(Partition::Sfc, k);
        assert!(balance(&s) <= 0.01, "sfc k={k}: imbalance {}", balance(&s));
    }
}

/// Cluster ids met by point samples along a line (points in no element skipped), with the
/// number of changes and how many clusters are entered more than once.
fn ray_transitions(m: &Mesh, a: [f64; 3], b: [f64; 3], samples: usize) -> (usize, usize) {
    let loc = Locator::new(m);
    let mut seq: Vec<u32> = Vec::new();
    for s in 0..=samples {
        let t = s as f64 / samples as f64;
        let q = [
            a[0] + t * (b[0] - a[0]),
            a[1] + t * (b[1] - a[1]),
            a[2] + t * (b[2] - a[2]),
        ];
        if let Some(&(c, _, _)) = loc.locate(q).first() {
            if seq.last() != Some(&c) {
                seq.push(c);
            }
        }
    }
    let mut entries = vec![0usize; m.clusters.len()];
    for &c in &seq {
        entries[c as usize] += 1;
    }
    (seq.len() - 1, entries.iter().filter(|&&e| e >= 2).count())
}

#[test]
fn interleaved_rays_reenter_clusters_many_times() {
    let (a, b) = ([-3.9, 1.3, 0.7], [9.9, -1.1, -0.4]);
    let g = LanderGeometry::standard();
    let il = mesh(Partition::Interleaved, 4);
    let (changes, reentered) = ray_transitions(&il, a, b, 400);
    assert!(
        changes >= 20,
        "interleaved: only {changes} cluster changes along the ray"
    );
    assert_eq!(
        reentered, 4,
        "interleaved: only {reentered} clusters re-entered"
    );
    let gr = mesh(Partition::Graph, 4);
    let (gc, _) = ray_transitions(&gr, a, b, 400);
    eprintln!("cluster changes along the ray: interleaved {changes}, graph {gc}");
    assert!(
        gc < changes / 2,
        "graph partition is as fragmented as interleaved ({gc} vs {changes})"
    );
    assert!(!g.body_contains(a) && !g.body_contains(b));
}

#[test]
fn repartitioning_keeps_elements_fields_and_ids() {
    let src = mesh(Partition::Graph, 4);
    for (how, k) in [
        (Partition::Graph, 3),
        (Partition::Sfc, 7),
        (Partition::Interleaved, 5),
    ] {
        let m = partition(&src, k, how, 9).unwrap();
        assert_eq!(m.clusters.len(), k);
        same_elements(&m, &src);
        check_conforming(&m);
        if how == Partition::Graph {
            assert!(
                balance(&m) <= 0.10,
                "repartition graph imbalance {}",
                balance(&m)
            );
        }
        for c in &m.clusters {
            let lin = c.field("linear").unwrap();
            for (p, v) in c.positions.iter().zip(&lin.values) {
                assert_eq!(*v, p[0] + 2.0 * p[1] + 3.0 * p[2]);
            }
            assert_eq!(c.field("velocity").unwrap().len(), c.positions.len());
        }
        assert_eq!(
            partition(&src, k, how, 9).unwrap(),
            m,
            "repartition not deterministic"
        );
    }
    // A hard case too, and the errors.
    let cube = hard_case("unit_cube_tets").unwrap();
    let m = partition(&cube, 4, Partition::Graph, 0).unwrap();
    same_elements(&m, &cube);
    assert!(partition(&cube, 0, Partition::Sfc, 0).is_err());
    assert!(partition(&cube, 49, Partition::Sfc, 0).is_err());
    assert!(partition(&Mesh::default(), 2, Partition::Sfc, 0).is_err());
}

#[test]
fn partition_names_parse() {
    for p in Partition::ALL {
        assert_eq!(p.name().parse::<Partition>().unwrap(), p);
        assert_eq!(p.to_string(), p.name());
    }
    assert!("metis".parse::<Partition>().is_err());
}
