//! Topology against hand-counted answers, plus independent checks of the shell (closedness and
//! divergence-theorem volume) and of connectivity (symmetry, same vertex sets).

use std::collections::{HashMap, HashSet};

use proptest::prelude::*;
use shellmarch_mesh::{Cluster, ElemType, FACE_NONE};
use shellmarch_topology::{
    build, build_with, pack, split_quad, synth, unpack, BuildParams, FaceRef, Topology,
    TopologyError,
};

fn cluster(points: &[[f64; 3]]) -> Cluster {
    let mut c = Cluster::new(0);
    c.positions = points.to_vec();
    c.derive_global_ids_from_positions();
    c
}

/// Appends an element, reoriented to positive volume if needed.
fn push_positive(c: &mut Cluster, t: ElemType, v: &[u32]) {
    let mut w = v.to_vec();
    let p: Vec<[f64; 3]> = w.iter().map(|&i| c.positions[i as usize]).collect();
    if t.signed_volume(&p) < 0.0 {
        t.reorient(&mut w);
    }
    c.elements.push(t, &w);
}

fn face_set(c: &Cluster, t: ElemType, i: usize, f: usize) -> Vec<u32> {
    let v = c.elements.vertices(t, i);
    let mut s: Vec<u32> = t.faces()[f].iter().map(|&k| v[k as usize]).collect();
    s.sort_unstable();
    s
}

/// Every neighbour link is mutual and joins faces with the same vertex set.
fn check_symmetry(c: &Cluster, topo: &Topology) {
    let conn = &topo.conn;
    for (t, i, _) in c.elements.iter() {
        for f in 0..t.num_faces() {
            let r = conn.neighbor(t, i, f);
            if r == FACE_NONE {
                continue;
            }
            let (u, j) = unpack(r);
            let j = j as usize;
            assert!(
                j < c.elements.count(u),
                "{t:?} {i} face {f} -> out of range {u:?} {j}"
            );
            let mine = face_set(c, t, i, f);
            let back: Vec<usize> = (0..u.num_faces())
                .filter(|&g| conn.neighbor(u, j, g) == pack(t, i as u32))
                .collect();
            assert!(
                back.iter().any(|&g| face_set(c, u, j, g) == mine),
                "{t:?} {i} face {f} -> {u:?} {j}, which has no face back with the same vertices"
            );
        }
    }
}

/// Directed edge counts of the shell; `strict`: each edge exactly once per direction.
fn check_closed(topo: &Topology, strict: bool) {
    let mut e: HashMap<(u32, u32), i32> = HashMap::new();
    for t in &topo.shell.tris {
        for k in 0..3 {
            *e.entry((t.v[k], t.v[(k + 1) % 3])).or_default() += 1;
        }
    }
    for (&(a, b), &n) in &e {
        let back = e.get(&(b, a)).copied().unwrap_or(0);
        assert_eq!(
            n, back,
            "shell edge ({a},{b}) used {n} times, reverse {back} times"
        );
        if strict {
            assert_eq!(n, 1, "shell edge ({a},{b}) used {n} times");
        }
    }
}

/// Volume enclosed by the shell (divergence theorem) against the sum of |element volumes|.
fn check_volume(c: &Cluster, topo: &Topology) {
    let o = c.positions[0];
    let r = |i: u32| {
        let p = c.positions[i as usize];
        [p[0] - o[0], p[1] - o[1], p[2] - o[2]]
    };
    let mut shell = 0.0;
    for t in &topo.shell.tris {
        let (a, b, d) = (r(t.v[0]), r(t.v[1]), r(t.v[2]));
        shell += a[0] * (b[1] * d[2] - b[2] * d[1])
            + a[1] * (b[2] * d[0] - b[0] * d[2])
            + a[2] * (b[0] * d[1] - b[1] * d[0]);
    }
    shell /= 6.0;
    let elems: f64 = c
        .elements
        .iter()
        .map(|(t, i, _)| c.element_volume(t, i).abs())
        .sum();
    assert!(
        (shell - elems).abs() <= 1e-9 * elems.abs(),
        "shell volume {shell} vs element volume {elems}"
    );
}

/// Shell triangles each lie on the face they name, of the element they name.
fn check_shell_faces(c: &Cluster, topo: &Topology) {
    assert_eq!(topo.shell.tris.len(), topo.shell.face.len());
    for (j, t) in topo.shell.tris.iter().enumerate() {
        let (ty, i) = unpack(t.rec);
        let f = topo.shell.face[j] as usize;
        assert_eq!(topo.conn.neighbor(ty, i as usize, f), FACE_NONE);
        let s = face_set(c, ty, i as usize, f);
        assert!(t.v.iter().all(|v| s.contains(v)), "tri {j} not on face {f}");
        let (fv, n) = topo.shell.face_vertices(j);
        let mut fv = fv[..n].to_vec();
        fv.sort_unstable();
        assert_eq!(fv, s, "face_vertices({j})");
    }
}

/// [`build`] with every face sort (and the bucketed one with 2 buckets): all must give the same
/// connectivity, shell and problem lists. Returns the default build.
fn build_all(c: &Cluster) -> Topology {
    let a = build(c).unwrap();
    let few = BuildParams {
        bucket_bits: 1,
        ..BuildParams::bucket()
    };
    for p in [
        few,
        BuildParams::radix(),
        BuildParams::radix_lsd(),
        BuildParams::comparison(),
    ] {
        let b = build_with(c, &p).unwrap();
        assert_eq!(a.conn, b.conn, "{p:?}");
        assert_eq!(a.shell, b.shell, "{p:?}");
        assert_eq!(a.report.nonmanifold, b.report.nonmanifold, "{p:?}");
        assert_eq!(a.report.nonconforming, b.report.nonconforming, "{p:?}");
        assert_eq!(
            a.report.degenerate_faces, b.report.degenerate_faces,
            "{p:?}"
        );
        assert_eq!(a.report.interior_pairs, b.report.interior_pairs, "{p:?}");
        assert_eq!(a.report.shell_faces, b.report.shell_faces, "{p:?}");
    }
    a
}

fn check_all(c: &Cluster, topo: &Topology) {
    check_symmetry(c, topo);
    check_closed(topo, true);
    check_volume(c, topo);
    check_shell_faces(c, topo);
    let r = &topo.report;
    assert_eq!(r.faces, r.shell_faces + 2 * r.interior_pairs);
    assert_eq!(r.shell_tris, topo.shell.tris.len());
    assert!(r.is_clean(), "{r:?}");
}

#[test]
fn two_tets_sharing_a_face() {
    let mut c = cluster(&[
        [0., 0., 0.],
        [1., 0., 0.],
        [0., 1., 0.],
        [0., 0., 1.],
        [1., 1., 1.],
    ]);
    push_positive(&mut c, ElemType::Tet, &[0, 1, 2, 3]);
    push_positive(&mut c, ElemType::Tet, &[1, 2, 3, 4]);
    let topo = build(&c).unwrap();
    assert_eq!(topo.report.interior_pairs, 1);
    assert_eq!(topo.report.shell_faces, 6);
    assert_eq!(topo.shell.tris.len(), 6);
    assert_eq!(
        topo.conn
            .neighbors
            .iter()
            .filter(|&&r| r != FACE_NONE)
            .count(),
        2
    );
    check_all(&c, &topo);
}

/// The unit cube as one hex whose local ids are its VTK slots (vertex k at reference point k).
fn unit_cube() -> Cluster {
    let mut c = cluster(ElemType::Hex.reference_points());
    c.elements.hexes.push([0, 1, 2, 3, 4, 5, 6, 7]);
    c
}

#[test]
fn hex_as_five_tets() {
    let mut c = unit_cube();
    // The classic split: the central tet (0, 2, 5, 7) and the four corner tets at 1, 3, 4, 6.
    for t in [
        [0, 1, 2, 5],
        [0, 2, 3, 7],
        [0, 5, 7, 4],
        [2, 7, 5, 6],
        [0, 2, 5, 7],
    ] {
        push_positive(&mut c, ElemType::Tet, &t);
    }
    c.elements.hexes.clear();
    let topo = build(&c).unwrap();
    // The central tet shares each of its 4 faces with one corner tet.
    assert_eq!(topo.report.interior_pairs, 4);
    assert_eq!(topo.shell.tris.len(), 12);
    for f in 0..4 {
        assert_ne!(topo.conn.neighbor(ElemType::Tet, 4, f), FACE_NONE);
    }
    check_all(&c, &topo);
}

#[test]
fn hex_as_six_tets() {
    let c = synth::tet_block(1, 1, 1);
    let topo = build(&c).unwrap();
    // 24 faces, 12 on the cube's surface: 12 interior faces = 6 pairs.
    assert_eq!(topo.report.interior_pairs, 6);
    assert_eq!(topo.shell.tris.len(), 12);
    check_all(&c, &topo);
}

#[test]
fn hex_block_2x2x2() {
    let c = synth::hex_block(2, 2, 2);
    let topo = build(&c).unwrap();
    assert_eq!(topo.report.interior_pairs, 12);
    assert_eq!(topo.report.shell_faces, 24);
    assert_eq!(topo.shell.tris.len(), 48);
    assert!(topo.shell.face.iter().all(|&f| f < 6));
    check_all(&c, &topo);
}

#[test]
fn mixed_hex_pyramid_wedge_tet() {
    let mut c = unit_cube();
    let pts = [
        [0.5, 0.5, 1.5],
        [0.5, -0.5, 1.2],
        [2., 0., 0.],
        [2., 1., 0.],
    ];
    c.positions.extend_from_slice(&pts);
    c.derive_global_ids_from_positions();
    // Pyramid on the top face (4 5 6 7), apex 8.
    push_positive(&mut c, ElemType::Pyramid, &[4, 5, 6, 7, 8]);
    // Tet on the pyramid's side (4 5 8), apex 9.
    push_positive(&mut c, ElemType::Tet, &[4, 5, 8, 9]);
    // Wedge on the hex's x = 1 face (1 2 6 5): triangles (1 10 5) and (2 11 6).
    push_positive(&mut c, ElemType::Wedge, &[1, 10, 5, 2, 11, 6]);
    let topo = build(&c).unwrap();
    assert_eq!(topo.report.interior_pairs, 3);
    // Hex: 4 free quads (8 tris); pyramid: 3 free triangles; tet: 3; wedge: 2 tris + 2 quads.
    assert_eq!(topo.shell.tris.len(), 8 + 3 + 3 + 2 + 4);
    assert_eq!(
        topo.conn.neighbor(ElemType::Hex, 0, 5),
        pack(ElemType::Pyramid, 0)
    );
    assert_eq!(
        topo.conn.neighbor(ElemType::Hex, 0, 1),
        pack(ElemType::Wedge, 0)
    );
    assert_eq!(
        topo.conn.neighbor(ElemType::Pyramid, 0, 0),
        pack(ElemType::Hex, 0)
    );
    check_all(&c, &topo);
}

#[test]
fn three_tets_on_one_face_are_reported() {
    let mut c = cluster(&[
        [0., 0., 0.],
        [1., 0., 0.],
        [0., 1., 0.],
        [0., 0., 1.],
        [0., 0., -1.],
        [0.3, 0.3, 2.],
    ]);
    for apex in [3, 4, 5] {
        push_positive(&mut c, ElemType::Tet, &[0, 1, 2, apex]);
    }
    let topo = build_all(&c);
    let r = &topo.report;
    assert_eq!(r.nonmanifold.len(), 1);
    assert_eq!(r.nonmanifold[0].vertices, vec![0, 1, 2]);
    let elems: Vec<usize> = r.nonmanifold[0].faces.iter().map(FaceRef::index).collect();
    assert_eq!(elems, vec![0, 1, 2]);
    assert_eq!(r.interior_pairs, 0);
    // The face stays FACE_NONE on all three and all 12 faces are in the shell.
    assert!(topo.conn.neighbors.iter().all(|&n| n == FACE_NONE));
    assert_eq!(topo.shell.tris.len(), 12);
}

#[test]
fn hex_against_two_tets_is_reported_nonconforming() {
    let mut c = unit_cube();
    c.positions.push([2., 0.5, 0.5]);
    c.derive_global_ids_from_positions();
    // Hex face 1 is (1 2 6 5); cover it with (1 2 6) and (1 6 5).
    push_positive(&mut c, ElemType::Tet, &[1, 2, 6, 8]);
    push_positive(&mut c, ElemType::Tet, &[1, 6, 5, 8]);
    let topo = build_all(&c);
    let r = &topo.report;
    assert_eq!(r.nonconforming.len(), 1, "{r:?}");
    let nc = r.nonconforming[0];
    assert_eq!(
        nc.quad,
        FaceRef {
            elem: pack(ElemType::Hex, 0),
            face: 1
        }
    );
    let mut tets: Vec<usize> = nc.tris.iter().map(FaceRef::index).collect();
    tets.sort_unstable();
    assert_eq!(tets, vec![0, 1]);
    for tr in nc.tris {
        assert_eq!(tr.elem_type(), ElemType::Tet);
        assert_eq!(
            topo.conn
                .neighbor(ElemType::Tet, tr.index(), tr.face as usize),
            FACE_NONE
        );
    }
    assert_eq!(topo.conn.neighbor(ElemType::Hex, 0, 1), FACE_NONE);
    assert_eq!(r.interior_pairs, 1); // the two tets share (1 6 8)
}

#[test]
fn degenerate_faces_are_reported() {
    let mut c = unit_cube();
    // Collapse vertex 7 onto 6: faces 3 (3 7 6 2) and 5 (4 5 6 7) repeat a vertex.
    c.elements.hexes[0][7] = 6;
    let topo = build_all(&c);
    let r = &topo.report;
    let want = vec![
        FaceRef {
            elem: pack(ElemType::Hex, 0),
            face: 3,
        },
        FaceRef {
            elem: pack(ElemType::Hex, 0),
            face: 5,
        },
    ];
    assert_eq!(r.degenerate_faces, want);
    assert!(topo.conn.neighbors.iter().all(|&n| n == FACE_NONE));
}

#[test]
fn two_collapsed_faces_are_not_matched() {
    // Two stacked hexes, both collapsed on their shared face (vertex 7 onto 6): the shared
    // face is degenerate on both sides, so it is reported four times (each hex also loses a
    // side face) and never matched.
    let mut c = synth::hex_block(1, 1, 2);
    for h in c.elements.hexes.iter_mut() {
        for v in h.iter_mut() {
            if *v == 7 {
                *v = 6;
            }
        }
    }
    let topo = build_all(&c);
    assert_eq!(topo.report.interior_pairs, 0);
    let hx = |i, face| FaceRef {
        elem: pack(ElemType::Hex, i),
        face,
    };
    assert_eq!(
        topo.report.degenerate_faces,
        vec![hx(0, 3), hx(0, 5), hx(1, 3), hx(1, 4)]
    );
}

#[test]
fn inverted_elements_still_give_an_outward_shell() {
    let mut c = synth::tet_block(3, 3, 3);
    for (k, t) in c.elements.tets.iter_mut().enumerate() {
        if k % 3 == 0 {
            ElemType::Tet.reorient(t);
        }
    }
    let mut h = synth::hex_block(3, 2, 2);
    for (k, e) in h.elements.hexes.iter_mut().enumerate() {
        if k % 2 == 1 {
            ElemType::Hex.reorient(e);
        }
    }
    for c in [c, h] {
        assert!(c.validate().inverted_total() > 0);
        let topo = build(&c).unwrap();
        check_all(&c, &topo);
    }
}

#[test]
fn radix_and_comparison_sorts_agree() {
    for c in [synth::tet_block(14, 13, 12), synth::hex_block(20, 18, 16)] {
        let a = build_with(&c, &BuildParams::radix()).unwrap();
        let few_buckets = BuildParams {
            bucket_bits: 3,
            ..BuildParams::bucket()
        };
        for p in [
            BuildParams::bucket(),
            few_buckets,
            BuildParams::radix_lsd(),
            BuildParams::comparison(),
        ] {
            let b = build_with(&c, &p).unwrap();
            assert_eq!(a.conn, b.conn, "{p:?}");
            assert_eq!(a.shell, b.shell, "{p:?}");
            assert_eq!(a.report.interior_pairs, b.report.interior_pairs);
            assert_eq!(a.report.shell_faces, b.report.shell_faces);
        }
        check_all(&c, &a);
    }
}

#[test]
fn larger_tet_block_counts() {
    let (nx, ny, nz) = (20, 15, 12);
    let c = synth::tet_block(nx, ny, nz);
    let topo = build(&c).unwrap();
    // Shell: 2 triangles per boundary cube face.
    let boundary = 2 * (nx * ny + ny * nz + nz * nx);
    assert_eq!(topo.shell.tris.len(), 2 * boundary);
    assert_eq!(
        topo.report.interior_pairs,
        (24 * nx * ny * nz - 2 * boundary) / 2
    );
    check_all(&c, &topo);
}

/// Keeps `keep` of the elements of `c` (by index), compacts the vertices and renumbers them by
/// `perm_seed`, so local ids differ from any other cluster cut from `c`.
fn sub_cluster(c: &Cluster, keep: &[(ElemType, usize)], seed: u64) -> Cluster {
    let mut used: Vec<u32> = keep
        .iter()
        .flat_map(|&(t, i)| c.elements.vertices(t, i).to_vec())
        .collect();
    used.sort_unstable();
    used.dedup();
    // Deterministic shuffle.
    let mut s = seed;
    for k in (1..used.len()).rev() {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        used.swap(k, (s >> 33) as usize % (k + 1));
    }
    let map: HashMap<u32, u32> = used
        .iter()
        .enumerate()
        .map(|(n, &o)| (o, n as u32))
        .collect();
    let mut out = Cluster::new(seed as u32);
    out.positions = used.iter().map(|&o| c.positions[o as usize]).collect();
    out.global_ids = used.iter().map(|&o| c.global_ids[o as usize]).collect();
    for &(t, i) in keep {
        let v: Vec<u32> = c.elements.vertices(t, i).iter().map(|o| map[o]).collect();
        out.elements.push(t, &v);
    }
    out
}

/// Triangle as global ids, rotated so the smallest comes first (keeps the orientation).
fn canon(t: [u64; 3]) -> [u64; 3] {
    let k = (0..3).min_by_key(|&k| t[k]).unwrap();
    [t[k], t[(k + 1) % 3], t[(k + 2) % 3]]
}

#[test]
fn seam_quads_split_the_same_way_on_both_sides() {
    let whole = synth::hex_block(4, 3, 3);
    let n = whole.elements.hexes.len();
    let x_of = |i: usize| i % 4;
    let a: Vec<(ElemType, usize)> = (0..n)
        .filter(|&i| x_of(i) < 2)
        .map(|i| (ElemType::Hex, i))
        .collect();
    let b: Vec<(ElemType, usize)> = (0..n)
        .filter(|&i| x_of(i) >= 2)
        .map(|i| (ElemType::Hex, i))
        .collect();
    let ca = sub_cluster(&whole, &a, 11);
    let cb = sub_cluster(&whole, &b, 29);
    let seam = |c: &Cluster| -> HashSet<[u64; 3]> {
        let topo = build(c).unwrap();
        check_all(c, &topo);
        topo.shell
            .tris
            .iter()
            .filter(|t| t.v.iter().all(|&v| c.positions[v as usize][0] == 2.0))
            .map(|t| canon(t.v.map(|v| c.global_ids[v as usize])))
            .collect()
    };
    let sa = seam(&ca);
    let sb: HashSet<[u64; 3]> = seam(&cb)
        .into_iter()
        .map(|t| canon([t[0], t[2], t[1]]))
        .collect();
    assert_eq!(sa.len(), 2 * 3 * 3);
    assert_eq!(sa, sb);
    // And the rule is not trivially satisfied: splitting by local ids would disagree somewhere.
    let by_local = |c: &Cluster| -> HashSet<[u64; 3]> {
        let local: Vec<u64> = (0..c.positions.len() as u64).collect();
        let topo = build(c).unwrap();
        let mut out = HashSet::new();
        for (j, t) in topo.shell.tris.iter().enumerate() {
            if j % 2 == 1 || !t.v.iter().all(|&v| c.positions[v as usize][0] == 2.0) {
                continue;
            }
            let (q, _) = topo.shell.face_vertices(j);
            for tri in split_quad(q, &local) {
                out.insert(canon(tri.map(|v| c.global_ids[v as usize])));
            }
        }
        out
    };
    let la = by_local(&ca);
    let lb: HashSet<[u64; 3]> = by_local(&cb)
        .into_iter()
        .map(|t| canon([t[0], t[2], t[1]]))
        .collect();
    assert_ne!(la, lb, "permutation too weak to test the rule");
}

#[test]
fn split_quad_keeps_orientation_and_uses_global_min() {
    let gid = [50u64, 7, 90, 30];
    let t = split_quad([0, 1, 2, 3], &gid);
    assert_eq!(t, [[1, 2, 3], [1, 3, 0]]);
    let r = split_quad([0, 3, 2, 1], &gid);
    assert_eq!(r, [[1, 0, 3], [1, 3, 2]]);
}

#[test]
fn errors_are_clear() {
    let mut c = synth::hex_block(1, 1, 1);
    c.global_ids.pop();
    let e = build(&c).unwrap_err();
    assert!(matches!(e, TopologyError::GlobalIds { .. }), "{e}");
    let mut c = synth::hex_block(1, 1, 1);
    c.elements.hexes[0][3] = 99;
    let e = build(&c).unwrap_err();
    assert!(
        matches!(
            e,
            TopologyError::IndexOutOfRange {
                vertex: 99,
                index: 0,
                ..
            }
        ),
        "{e}"
    );
    let msg = TopologyError::TooManyElements {
        cluster: 3,
        elem_type: ElemType::Tet,
        count: 1 << 30,
        max: ElemType::MAX_PER_TYPE,
    }
    .to_string();
    assert!(msg.contains("split the cluster"), "{msg}");
}

#[test]
fn pack_roundtrip() {
    for t in ElemType::ALL {
        for i in [0u32, 1, 12345, (1 << 30) - 2] {
            assert_eq!(unpack(pack(t, i)), (t, i));
        }
    }
    assert_ne!(pack(ElemType::Hex, (1 << 30) - 2), FACE_NONE);
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]
    /// Random subsets of a mixed block (some tets inverted, local ids permuted): the shell is
    /// an oriented closed surface enclosing exactly the elements' volume, links are mutual.
    #[test]
    fn random_subsets(seed in any::<u64>(), keep in 1u32..100, invert in 0u32..4) {
        let whole = synth::tet_block(4, 3, 3);
        let mut s = seed | 1;
        let mut pick = Vec::new();
        for i in 0..whole.elements.tets.len() {
            s ^= s << 13; s ^= s >> 7; s ^= s << 17;
            if (s % 100) < keep as u64 { pick.push((ElemType::Tet, i)); }
        }
        prop_assume!(!pick.is_empty());
        let mut c = sub_cluster(&whole, &pick, seed);
        if invert > 0 {
            for (k, t) in c.elements.tets.iter_mut().enumerate() {
                if k as u32 % (invert + 1) == 0 { ElemType::Tet.reorient(t); }
            }
        }
        let topo = build(&c).unwrap();
        check_symmetry(&c, &topo);
        check_closed(&topo, false);
        check_volume(&c, &topo);
        check_shell_faces(&c, &topo);
        prop_assert!(topo.report.is_clean());
    }
}

/// `roundoff_slivers`: flat wedges and tets on tilted walls far from the origin, volumes exactly
/// 0 or round-off of either sign. Their shell faces keep the VTK winding (a round-off sign must
/// not flip them), so the shell is outward everywhere.
#[test]
fn roundoff_flat_elements_keep_an_outward_shell() {
    use shellmarch_generate::{hard_case, ROUNDOFF_BOXES, ROUNDOFF_OFFSET, ROUNDOFF_TOP};
    let m = hard_case("roundoff_slivers").unwrap();
    let c = &m.clusters[0];
    let negative_flat = c
        .elements
        .iter()
        .filter(|&(t, i, _)| {
            let v = c.element_volume(t, i);
            v < 0.0 && v.abs() <= c.volume_tolerance(t, i)
        })
        .count();
    assert!(
        negative_flat > 0,
        "the case has flat elements of negative computed volume"
    );
    let topo = build(c).unwrap();
    check_all(c, &topo);
    // Every shell triangle is its face in the element's VTK winding (no element is inverted).
    for (j, tri) in topo.shell.tris.iter().enumerate() {
        let (t, i) = unpack(tri.rec);
        let v = c.elements.vertices(t, i as usize);
        let face: Vec<u32> = t.faces()[topo.shell.face[j] as usize]
            .iter()
            .map(|&k| v[k as usize])
            .collect();
        let pos = |x: u32| face.iter().position(|&y| y == x).unwrap();
        let (a, b, d) = (pos(tri.v[0]), pos(tri.v[1]), pos(tri.v[2]));
        let n = face.len();
        // a → b → d in the face's cyclic order.
        assert!(
            (b + n - a) % n < (d + n - a) % n,
            "shell tri {j} of {t:?} {i} reverses its face {face:?}: {:?}",
            tri.v
        );
    }
    // And geometrically outward: a step back along the normal from a triangle's centroid is
    // inside the region, a step forward outside (step 1e-4, far above the 1e-11 rounding of the
    // positions, far below the 1-unit cells). Regions from the generator's spec, not the mesh.
    let inside = |p: [f64; 3]| {
        let (x, y, z) = (
            p[0] - ROUNDOFF_OFFSET,
            p[1] - ROUNDOFF_OFFSET,
            p[2] - ROUNDOFF_OFFSET,
        );
        ROUNDOFF_BOXES.iter().any(|&[x0, x1, sx, sy]| {
            x > x0 && x < x1 && y > 0.0 && y < 4.0 && z < ROUNDOFF_TOP && z > sx * (x - x0) + sy * y
        })
    };
    let mut checked = 0;
    for tri in &topo.shell.tris {
        let p = tri.v.map(|k| c.positions[k as usize]);
        let e1 = [p[1][0] - p[0][0], p[1][1] - p[0][1], p[1][2] - p[0][2]];
        let e2 = [p[2][0] - p[0][0], p[2][1] - p[0][1], p[2][2] - p[0][2]];
        let nrm = [
            e1[1] * e2[2] - e1[2] * e2[1],
            e1[2] * e2[0] - e1[0] * e2[2],
            e1[0] * e2[1] - e1[1] * e2[0],
        ];
        let len = (nrm[0] * nrm[0] + nrm[1] * nrm[1] + nrm[2] * nrm[2]).sqrt();
        if len < 1e-6 {
            continue; // the flat wedges' end triangles: collinear, checked by winding above
        }
        let cen = [0, 1, 2].map(|k| (p[0][k] + p[1][k] + p[2][k]) / 3.0);
        let step = |s: f64| [0, 1, 2].map(|k| cen[k] + s * 1e-4 * nrm[k] / len);
        assert!(
            inside(step(-1.0)) && !inside(step(1.0)),
            "tri {:?} not outward",
            tri.v
        );
        checked += 1;
    }
    assert!(
        checked > 100,
        "{checked} shell triangles checked geometrically"
    );
}
