//! The CPU frame finds a ray's segments in a cluster from one list of its shell crossings, whose
//! candidates come from the frame's screen bins (the shell triangles binned to pixels) or, with
//! `SHELLMARCH_TRAVERSE_BVH_WALK=1`, from one BVH walk per ray and cluster. Both must give
//! exactly the segments of the two BVH queries per segment they replaced
//! (`SHELLMARCH_TRAVERSE_PER_SEGMENT=1`): the same images, bit for bit, and the same counters —
//! on landers in graph-grown and interleaved clusters (many re-entries per ray and cluster), with
//! the eye inside the mesh (clusters cut by the eye's plane, binned by clipping), with the eye just
//! outside a cluster's box, and on every hard case (seams with gaps and overlaps, slivers,
//! offset 1e5, …); and again with lists of 3 crossings, so that most rays overflow them and
//! take the per-segment queries for that cluster.

mod common;

use shellmarch_generate::{hard_case, lander, LanderParams, Partition, HARD_CASES};
use shellmarch_mesh::Mesh;
use shellmarch_render::scene::Scene;
use std::collections::BTreeMap;
use std::path::Path;

type Channels = BTreeMap<String, Vec<u32>>;

/// Renders on the CPU, per segment (`per_segment`) or from crossing lists; the EXR's channels
/// as bits and the frame counters. `list_max`: the crossing list's capacity (small: most rays
/// and clusters overflow it and take the fallback).
fn render(
    mesh: &Mesh,
    text: &str,
    per_segment: bool,
    bvh_walk: bool,
    list_max: Option<usize>,
) -> (Channels, [u64; 5]) {
    if bvh_walk {
        std::env::set_var("SHELLMARCH_TRAVERSE_BVH_WALK", "1");
    } else {
        std::env::remove_var("SHELLMARCH_TRAVERSE_BVH_WALK");
    }
    if per_segment {
        std::env::set_var("SHELLMARCH_TRAVERSE_PER_SEGMENT", "1");
    } else {
        std::env::remove_var("SHELLMARCH_TRAVERSE_PER_SEGMENT");
    }
    match list_max {
        Some(n) => std::env::set_var("SHELLMARCH_TRAVERSE_LIST_MAX", n.to_string()),
        None => std::env::remove_var("SHELLMARCH_TRAVERSE_LIST_MAX"),
    }
    let sc = Scene::parse(text, Path::new("traversal-list-test.toml")).unwrap();
    let (rep, ch) = common::render_exr(mesh, &sc);
    std::env::remove_var("SHELLMARCH_TRAVERSE_PER_SEGMENT");
    std::env::remove_var("SHELLMARCH_TRAVERSE_LIST_MAX");
    std::env::remove_var("SHELLMARCH_TRAVERSE_BVH_WALK");
    let f = &rep["per_rank"][0]["frame"];
    let n = |k: &str| {
        f[k].as_u64()
            .unwrap_or_else(|| panic!("report key frame.{k}"))
    };
    let counters = [
        n("segments"),
        n("element_steps"),
        n("lost_segments"),
        n("recovered_segments"),
        n("nudges"),
    ];
    (common::bits(&ch), counters)
}

fn lander_mesh(clusters: usize, partition: Partition) -> Mesh {
    lander(&LanderParams {
        elements: 20_000,
        clusters,
        partition,
        seed: 11,
    })
    .unwrap()
}

const TF: &str = "[transfer_function]\npoints = [[0.0, 0.1, 0.2, 0.9, 0.05], [0.5, 0.9, 0.9, 0.9, 0.2], [1.0, 0.8, 0.05, 0.02, 0.9]]\nunit_distance = 2.0\n";

/// Every image through one test function: the switch is a process-wide environment variable.
#[test]
fn crossing_lists_give_the_per_segment_queries_segments() {
    let mut cases: Vec<(String, Mesh, String)> = Vec::new();
    let outside =
        "[camera]\neye = [18.0, -22.0, 9.0]\ntarget = [2.0, 0.0, 0.0]\nwidth = 64\nheight = 48\n";
    let inside = "[camera]\neye = [-3.0, 1.5, 0.5]\ntarget = [6.0, 0.0, 0.0]\nfovy_deg = 70.0\nwidth = 48\nheight = 40\n";
    // Close behind the lander's far end, looking along it: near shell triangles project large.
    let near = "[camera]\neye = [13.0, 0.4, 0.3]\ntarget = [0.0, 0.0, 0.0]\nfovy_deg = 80.0\nwidth = 40\nheight = 40\n";
    for (name, clusters, partition) in [
        ("lander 6 graph", 6, Partition::Graph),
        ("lander 8 interleaved", 8, Partition::Interleaved),
    ] {
        let m = lander_mesh(clusters, partition);
        for (cam, where_) in [
            (outside, "outside"),
            (inside, "eye inside"),
            (near, "eye near"),
        ] {
            for mode in ["volume", "path_length"] {
                let text = format!(
                    "[mesh]\npath = \"unused.pvtu\"\nfield = \"pressure\"\n{cam}{TF}[render]\nmode = \"{mode}\"\nbackend = \"cpu\"\n"
                );
                cases.push((format!("{name}, {where_}, {mode}"), m.clone(), text));
            }
        }
    }
    for &h in HARD_CASES {
        let m = hard_case(h).unwrap();
        let field = m.clusters[0].fields[0].name.clone();
        // The default camera (framing the bounds).
        let text = format!(
            "[mesh]\npath = \"unused.pvtu\"\nfield = \"{field}\"\nrepair = true\n[render]\nmode = \"path_length\"\nbackend = \"cpu\"\n"
        );
        cases.push((format!("hard case {h}"), m, text));
    }
    let mut multi = 0;
    for (name, m, text) in &cases {
        let (a, ca) = render(m, text, false, false, None);
        let (b, cb) = render(m, text, true, false, None);
        let (c, cc) = render(m, text, false, false, Some(3));
        let (d, cd) = render(m, text, false, true, None);
        for (what, o, co) in [
            ("per segment", &b, cb),
            ("lists of 3 + fallback", &c, cc),
            ("BVH walk lists", &d, cd),
        ] {
            assert_eq!(
                ca, co,
                "{name}, {what}: counters [segments, steps, lost, recovered, nudges]"
            );
            assert_eq!(
                a.keys().collect::<Vec<_>>(),
                o.keys().collect::<Vec<_>>(),
                "{name}"
            );
            for (k, va) in &a {
                assert!(va == &o[k], "{name}, {what}: channel {k} differs");
            }
        }
        assert!(ca[0] > 0, "{name}: no segments at all");
        let rays = a.values().next().map_or(0, |v| v.len()) as u64;
        multi += (ca[0] > rays) as usize;
    }
    // The interleaved clusters re-enter many times per ray: the lists are exercised with
    // several segments per ray and cluster.
    assert!(
        multi >= 4,
        "only {multi} cases with more segments than pixels"
    );
}
