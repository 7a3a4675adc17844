//! `mesh.reorder`: renumbering each cluster (Morton order, or a spatially random order) changes
//! only memory layout — the CPU images are bitwise the same, and the reordered cluster is the
//! same mesh (same elements by global ids, same values).

mod common;

use shellmarch_generate::{lander, LanderParams, Partition};
use shellmarch_mesh::{Association, Cluster, ElemType, Field, Mesh};
use shellmarch_render::prepare::{PreparedCluster, Reorder};
use shellmarch_render::scene::Scene;
use std::collections::BTreeMap;
use std::path::Path;

/// The lander in 4 graph-grown clusters with an extra cell field `cellp` (mean vertex
/// pressure plus a per-element wiggle, so neighbouring cells differ).
fn mesh() -> Mesh {
    let mut m = lander(&LanderParams {
        elements: 12_000,
        clusters: 4,
        partition: Partition::Graph,
        seed: 3,
    })
    .unwrap();
    for c in &mut m.clusters {
        let p = c.field("pressure").unwrap().values.clone();
        let vals: Vec<f64> = c
            .elements
            .iter()
            .map(|(_, _, v)| {
                let mean = v.iter().map(|&k| p[k as usize]).sum::<f64>() / v.len() as f64;
                let g = c.global_ids[v[0] as usize];
                mean + 0.05 * ((g % 7) as f64 - 3.0)
            })
            .collect();
        c.fields
            .push(Field::scalar("cellp", Association::Cell, vals));
    }
    assert!(m.clusters.len() >= 4);
    m
}

/// Renders on the CPU with `SHELLMARCH_REORDER = mode`; returns the EXR's channels as bits.
fn render(mesh: &Mesh, text: &str, mode: &str) -> BTreeMap<String, Vec<u32>> {
    std::env::set_var("SHELLMARCH_REORDER", mode);
    let sc = Scene::parse(text, Path::new("reorder-test.toml")).unwrap();
    let (rep, ch) = common::render_exr(mesh, &sc);
    std::env::remove_var("SHELLMARCH_REORDER");
    assert_eq!(rep["lost_segments"], 0, "{mode}");
    common::bits(&ch)
}

/// Every image through the same process (the env var is process-wide, so one test function).
#[test]
fn reordered_clusters_render_bitwise_identical_images() {
    let m = mesh();
    let cam = "[camera]\neye = [18.0, -22.0, 9.0]\ntarget = [2.0, 0.0, 0.0]\nwidth = 64\nheight = 48\n[transfer_function]\npoints = [[0.0, 0.1, 0.2, 0.9, 0.05], [0.5, 0.9, 0.9, 0.9, 0.2], [1.0, 0.8, 0.05, 0.02, 0.9]]\nunit_distance = 2.0";
    for (field, mode) in [
        ("pressure", "volume"),
        ("pressure", "exact"),
        ("cellp", "volume"),
        ("cellp", "exact"),
        ("pressure", "path_length"),
        ("pressure", "element_count"),
    ] {
        let text = format!(
            "[mesh]\npath = \"m\"\nfield = \"{field}\"\n{cam}\n[render]\nmode = \"{mode}\"\nbackend = \"cpu\"\nfragments = \"all\"\n"
        );
        let base = render(&m, &text, "none");
        let lit = base["A"]
            .iter()
            .filter(|&&a| f32::from_bits(a) > 0.0)
            .count();
        assert!(lit > 500, "{field} {mode}: the lander is visible ({lit})");
        for order in ["morton", "shuffle"] {
            let img = render(&m, &text, order);
            assert_eq!(
                img.keys().collect::<Vec<_>>(),
                base.keys().collect::<Vec<_>>()
            );
            for (ch, v) in &base {
                let diff = v.iter().zip(&img[ch]).filter(|(a, b)| a != b).count();
                assert_eq!(
                    diff, 0,
                    "{field} {mode} {order}: channel {ch}: {diff} pixels differ"
                );
            }
        }
    }
}

/// Each element as (type, global ids in VTK order, cell values' bits): the mesh as a multiset.
fn element_multiset(c: &Cluster) -> Vec<(usize, Vec<u64>, Vec<u64>)> {
    let cells: Vec<&Field> = c
        .fields
        .iter()
        .filter(|f| f.association == Association::Cell)
        .collect();
    let mut v: Vec<_> = c
        .elements
        .iter()
        .enumerate()
        .map(|(k, (t, _, vs))| {
            (
                t as usize,
                vs.iter().map(|&x| c.global_ids[x as usize]).collect(),
                cells.iter().map(|f| f.values[k].to_bits()).collect(),
            )
        })
        .collect();
    v.sort();
    v
}

#[test]
fn reordered_cluster_is_a_permutation() {
    let m = mesh();
    for c in &m.clusters {
        let mut r = c.clone();
        let perm = r.reorder_morton();
        assert_ne!(r.elements, c.elements, "the numbering changed");
        // Same element multiset by global ids, with their cell values.
        assert_eq!(element_multiset(&r), element_multiset(c));
        for t in ElemType::ALL {
            assert_eq!(r.elements.count(t), c.elements.count(t));
            let mut p = perm.elements[t as usize].clone();
            p.sort_unstable();
            assert!(p.iter().enumerate().all(|(i, &x)| x as usize == i));
        }
        // Vertices: a permutation carrying position, global id and every point field.
        let mut p = perm.vertices.clone();
        p.sort_unstable();
        assert!(p.iter().enumerate().all(|(i, &x)| x as usize == i));
        for (new, &old) in perm.vertices.iter().enumerate() {
            let old = old as usize;
            assert_eq!(r.positions[new], c.positions[old]);
            assert_eq!(r.global_ids[new], c.global_ids[old]);
            for (f, g) in r.fields.iter().zip(&c.fields) {
                if f.association == Association::Point {
                    let w = f.components;
                    assert_eq!(
                        f.values[new * w..new * w + w],
                        g.values[old * w..old * w + w]
                    );
                }
            }
        }
        // Elements: the same vertex list (by global id) and cell values, through the permutation.
        let mut off = 0;
        for t in ElemType::ALL {
            for (new, &old) in perm.elements[t as usize].iter().enumerate() {
                let a: Vec<u64> = r
                    .elements
                    .vertices(t, new)
                    .iter()
                    .map(|&x| r.global_ids[x as usize])
                    .collect();
                let b: Vec<u64> = c
                    .elements
                    .vertices(t, old as usize)
                    .iter()
                    .map(|&x| c.global_ids[x as usize])
                    .collect();
                assert_eq!(a, b);
                let (cf, cg) = (r.field("cellp").unwrap(), c.field("cellp").unwrap());
                assert_eq!(cf.values[off + new], cg.values[off + old as usize]);
            }
            off += c.elements.count(t);
        }
        // Through prepare: the rendered scalar follows its elements, the counts stay.
        let pn = PreparedCluster::with_reorder(c.clone(), "cellp", Reorder::None).unwrap();
        let pm = PreparedCluster::with_reorder(c.clone(), "cellp", Reorder::Morton).unwrap();
        assert!(pn.reordering.is_none());
        assert_eq!(pm.element_counts, pn.element_counts);
        assert_eq!(pm.step_stats(), pn.step_stats());
        assert!(pm.step_stats().size.is_some());
        assert_eq!(pm.topo.shell.tris.len(), pn.topo.shell.tris.len());
        assert_eq!(pm.topo.shell.face, pn.topo.shell.face);
        let pr = pm.reordering.as_ref().unwrap();
        let mut off = 0;
        for t in ElemType::ALL {
            for (new, &old) in pr.elements[t as usize].iter().enumerate() {
                assert_eq!(pm.scalar[off + new], pn.scalar[off + old as usize]);
            }
            off += c.elements.count(t);
        }
        // The shell keeps the file numbering's triangle order: same triangles (by global ids).
        for (a, b) in pm.topo.shell.tris.iter().zip(&pn.topo.shell.tris) {
            let ga = a.v.map(|x| pm.cluster.global_ids[x as usize]);
            let gb = b.v.map(|x| pn.cluster.global_ids[x as usize]);
            assert_eq!(ga, gb);
        }
    }
}
