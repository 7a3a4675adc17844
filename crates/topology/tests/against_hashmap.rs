//! Connectivity and shell against an independent slow implementation (a hash map of sorted face
//! vertex sets), on generated mixed-element meshes: every lander partition mixes all four types
//! and has jagged seams; the hard cases add warped quads and slivers.

use shellmarch_generate::{hard_case, lander, LanderParams, Partition};
use shellmarch_mesh::{Cluster, ElemType, FACE_NONE};
use shellmarch_topology::{build, build_with, unpack, BuildParams};
use std::collections::HashMap;

fn check(c: &Cluster, what: &str) {
    // Every face sort, and the bucketed one with few buckets (many vertices per bucket).
    let few = BuildParams {
        bucket_bits: 4,
        ..BuildParams::bucket()
    };
    for p in [
        BuildParams::bucket(),
        few,
        BuildParams::radix(),
        BuildParams::comparison(),
    ] {
        check_with(c, &format!("{what} {p:?}"), &p);
    }
}

fn check_with(c: &Cluster, what: &str, p: &BuildParams) {
    let topo = build_with(c, p).unwrap();
    // Slow reference: face key (sorted local ids) -> list of (type, index, face).
    let mut faces: HashMap<Vec<u32>, Vec<(ElemType, usize, usize)>> = HashMap::new();
    for t in ElemType::ALL {
        for i in 0..c.elements.count(t) {
            let v = c.elements.vertices(t, i);
            for (f, fv) in t.faces().iter().enumerate() {
                let mut key: Vec<u32> = fv.iter().map(|&s| v[s as usize]).collect();
                key.sort_unstable();
                faces.entry(key).or_default().push((t, i, f));
            }
        }
    }
    let mut shell_faces = 0usize;
    let mut shell_quads = 0usize;
    for (key, users) in &faces {
        assert!(
            users.len() <= 2,
            "{what}: face {key:?} used {} times",
            users.len()
        );
        if users.len() == 1 {
            let (t, i, f) = users[0];
            assert_eq!(
                topo.conn.neighbor(t, i, f),
                FACE_NONE,
                "{what}: boundary face has a neighbour"
            );
            shell_faces += 1;
            shell_quads += (key.len() == 4) as usize;
        } else {
            for (a, b) in [(users[0], users[1]), (users[1], users[0])] {
                let (nt, ni) = unpack(topo.conn.neighbor(a.0, a.1, a.2));
                assert_eq!((nt, ni as usize), (b.0, b.1), "{what}: neighbour of {a:?}");
            }
        }
    }
    assert_eq!(topo.report.shell_faces, shell_faces, "{what}: shell faces");
    assert_eq!(
        topo.shell.tris.len(),
        shell_faces + shell_quads,
        "{what}: a quad gives two triangles"
    );
    assert_eq!(
        topo.report.interior_pairs,
        (faces.len() - shell_faces),
        "{what}: interior pairs"
    );
}

#[test]
fn connectivity_equals_a_hash_map_on_mixed_partitions_and_hard_cases() {
    for how in [Partition::Graph, Partition::Interleaved, Partition::Sfc] {
        let m = lander(&LanderParams {
            elements: 20_000,
            clusters: 5,
            partition: how,
            seed: 11,
        })
        .unwrap();
        let most_types = m
            .clusters
            .iter()
            .map(|c| {
                ElemType::ALL
                    .iter()
                    .filter(|&&t| c.elements.count(t) > 0)
                    .count()
            })
            .max()
            .unwrap();
        assert!(most_types >= 3, "{how:?}: some cluster mixes element types");
        for c in &m.clusters {
            check(c, &format!("lander {how:?} cluster {}", c.id));
        }
    }
    for name in [
        "nonplanar_hex",
        "slivers",
        "seam_gap",
        "seam_overlap",
        "offset_1e5",
        "unit_cube_tets",
        "roundoff_slivers",
    ] {
        for c in &hard_case(name).unwrap().clusters {
            check(c, name);
        }
    }
}

#[test]
fn a_structured_hex_block_of_n_cubed_cells_has_6_n_squared_shell_quads() {
    for n in [1usize, 3, 6] {
        let mut c = Cluster::new(0);
        let id = |i: usize, j: usize, k: usize| (i + (n + 1) * (j + (n + 1) * k)) as u32;
        for k in 0..=n {
            for j in 0..=n {
                for i in 0..=n {
                    c.positions.push([i as f64, j as f64, k as f64]);
                }
            }
        }
        for k in 0..n {
            for j in 0..n {
                for i in 0..n {
                    c.elements.hexes.push([
                        id(i, j, k),
                        id(i + 1, j, k),
                        id(i + 1, j + 1, k),
                        id(i, j + 1, k),
                        id(i, j, k + 1),
                        id(i + 1, j, k + 1),
                        id(i + 1, j + 1, k + 1),
                        id(i, j + 1, k + 1),
                    ]);
                }
            }
        }
        c.derive_global_ids_from_positions();
        let topo = build(&c).unwrap();
        assert_eq!(topo.report.shell_faces, 6 * n * n);
        assert_eq!(topo.shell.tris.len(), 12 * n * n);
        check(&c, &format!("hex block {n}"));
    }
}
