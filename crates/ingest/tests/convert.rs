//! `convert` between UGRID, Fun3D dumps, VTU and PVTU: what comes out reads back to what went
//! in, and the shared meshio files convert into each other byte for byte.

use shellmarch_generate::{lander, LanderParams, Partition};
use shellmarch_ingest::{
    convert, read, read_fun3d, read_ugrid, write_fun3d_dump, ConvertOptions, Fun3dWriteOptions,
    OutputFormat, ReadOptions, UgridVariant,
};
use shellmarch_mesh::{Cluster, ElemType, GlobalIdSource, Mesh};
use std::path::PathBuf;

fn data_dir() -> PathBuf {
    // The reader fixtures live in the repository (tests/data, provenance in its README).
    let here = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/data");
    assert!(
        here.join("expected.json").exists(),
        "test fixtures not found: {} has no expected.json",
        here.display()
    );
    here
}

fn bits(c: &Cluster) -> Vec<[u64; 3]> {
    c.positions.iter().map(|p| p.map(f64::to_bits)).collect()
}

/// Exact equality, float bits included.
fn assert_same(a: &Mesh, b: &Mesh, ctx: &str) {
    assert_eq!(a.clusters.len(), b.clusters.len(), "{ctx}: clusters");
    for (x, y) in a.clusters.iter().zip(&b.clusters) {
        assert_eq!(x.id, y.id, "{ctx}");
        assert!(bits(x) == bits(y), "{ctx}: cluster {} positions", x.id);
        assert!(x.elements == y.elements, "{ctx}: cluster {} elements", x.id);
        assert_eq!(x.global_ids, y.global_ids, "{ctx}: ids");
        assert_eq!(x.global_id_source, y.global_id_source, "{ctx}");
        assert_eq!(x.fields.len(), y.fields.len(), "{ctx}: fields");
        for (f, g) in x.fields.iter().zip(&y.fields) {
            assert_eq!(
                (&f.name, f.association, f.components),
                (&g.name, g.association, g.components)
            );
            let fb: Vec<u64> = f.values.iter().map(|v| v.to_bits()).collect();
            let gb: Vec<u64> = g.values.iter().map(|v| v.to_bits()).collect();
            assert!(fb == gb, "{ctx}: field {}", f.name);
        }
    }
}

fn sorted_elems(m: &Mesh, t: ElemType) -> Vec<Vec<[u64; 3]>> {
    let mut v: Vec<Vec<[u64; 3]>> = m
        .clusters
        .iter()
        .flat_map(|c| {
            (0..c.elements.count(t)).map(move |i| {
                let mut e: Vec<[u64; 3]> = c
                    .elements
                    .vertices(t, i)
                    .iter()
                    .map(|&x| c.positions[x as usize].map(f64::to_bits))
                    .collect();
                e.sort();
                e
            })
        })
        .collect();
    v.sort();
    v
}

#[test]
fn ugrid_little_to_big_endian_gives_meshio_own_file() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x.b8.ugrid");
    let rep = convert(
        &data_dir().join("hybrid.lb8.ugrid"),
        &out,
        &ConvertOptions::default(),
    )
    .unwrap();
    assert!(rep.streamed);
    assert_eq!((rep.clusters, rep.points, rep.inverted), (1, 661, 0));
    assert!(
        rep.input_format.contains("pyramids: refine"),
        "{}",
        rep.input_format
    );
    assert_eq!(
        std::fs::read(&out).unwrap(),
        std::fs::read(data_dir().join("hybrid.b8.ugrid")).unwrap()
    );
}

#[test]
fn ugrid_to_pvtu_and_back() {
    let dir = tempfile::tempdir().unwrap();
    let src = data_dir().join("hybrid.b8.ugrid");
    let pv = dir.path().join("h.pvtu");
    let rep = convert(&src, &pv, &ConvertOptions::default()).unwrap();
    assert_eq!(rep.files.len(), 2);
    let a = read(&src, &ReadOptions::default()).unwrap();
    let b = read(&pv, &ReadOptions::default()).unwrap();
    assert_same(&a.mesh, &b.mesh, "ugrid -> pvtu");
    // and back to a little-endian UGRID: meshio's other file
    let back = dir.path().join("h.lb8.ugrid");
    convert(&pv, &back, &ConvertOptions::default()).unwrap();
    assert_eq!(
        std::fs::read(&back).unwrap(),
        std::fs::read(data_dir().join("hybrid.lb8.ugrid")).unwrap()
    );
}

#[test]
fn pvtu_to_ugrid_merged_or_single_cluster_and_to_vtu() {
    let dir = tempfile::tempdir().unwrap();
    let src = data_dir().join("hybrid_pvtu/hybrid.pvtu");
    let pv = read(&src, &ReadOptions::default()).unwrap();
    let whole = read(&data_dir().join("hybrid_raw.vtu"), &ReadOptions::default()).unwrap();
    // merged: seams become one node
    let out = dir.path().join("m.lb8l.ugrid");
    let rep = convert(&src, &out, &ConvertOptions::default()).unwrap();
    assert!(rep.streamed, "one piece at a time");
    assert_eq!((rep.clusters, rep.points), (4, 846));
    let (u, _) = read_ugrid(&out, None, &ReadOptions::default()).unwrap();
    assert_eq!(u.mesh.points(), 661);
    for t in ElemType::ALL {
        assert_eq!(
            sorted_elems(&u.mesh, t),
            sorted_elems(&whole.mesh, t),
            "{}",
            t.name()
        );
    }
    // one cluster only
    let one = dir.path().join("p2.b8.ugrid");
    let o = ConvertOptions {
        read: ReadOptions {
            pieces: Some(vec![2]),
            ..Default::default()
        },
        ..Default::default()
    };
    let rep = convert(&src, &one, &o).unwrap();
    assert_eq!(rep.clusters, 1);
    let (u, _) = read_ugrid(&one, None, &ReadOptions::default()).unwrap();
    let piece = &pv.mesh.clusters[2];
    assert!(bits(&u.mesh.clusters[0]) == bits(piece));
    assert!(u.mesh.clusters[0].elements == piece.elements);
    // merged VTU keeps the point field, one value per merged vertex
    let vtu = dir.path().join("m.vtu");
    let rep = convert(&src, &vtu, &ConvertOptions::default()).unwrap();
    assert!(!rep.streamed, "merging holds the mesh");
    let v = read(&vtu, &ReadOptions::default()).unwrap();
    assert_eq!(v.mesh.points(), 661);
    assert_eq!(v.mesh.field_range("f"), whole.mesh.field_range("f"));
    for t in ElemType::ALL {
        assert_eq!(sorted_elems(&v.mesh, t), sorted_elems(&whole.mesh, t));
    }
    let by_pos = |m: &Mesh| {
        let c = &m.clusters[0];
        let f = c.field("f").unwrap();
        let mut v: Vec<([u64; 3], u64)> = c
            .positions
            .iter()
            .zip(&f.values)
            .map(|(p, x)| (p.map(f64::to_bits), x.to_bits()))
            .collect();
        v.sort();
        v
    };
    assert_eq!(by_pos(&v.mesh), by_pos(&whole.mesh));
}

#[test]
fn fun3d_dump_to_pvtu_cluster_by_cluster() {
    let dir = tempfile::tempdir().unwrap();
    let m = lander(&LanderParams {
        elements: 4_000,
        clusters: 3,
        partition: Partition::Sfc,
        seed: 5,
    })
    .unwrap();
    let prefix = dir.path().join("lander");
    write_fun3d_dump(&prefix, &m, &[], &Fun3dWriteOptions::default()).unwrap();
    let pv = dir.path().join("out.pvtu");
    let rep = convert(
        &prefix,
        &pv,
        &ConvertOptions {
            progress: true,
            zlib: true,
            ..Default::default()
        },
    )
    .unwrap();
    assert!(rep.streamed);
    assert_eq!(rep.clusters, 3);
    assert!(rep.ghost_cells_dropped > 0);
    let biggest = m.clusters.iter().map(|c| c.bytes().total()).max().unwrap();
    assert!(rep.max_cluster_bytes <= biggest, "one cluster at a time");
    let (a, _) = read_fun3d(&prefix, &ReadOptions::default()).unwrap();
    let b = read(&pv, &ReadOptions::default()).unwrap();
    assert_same(&a.mesh, &b.mesh, "fun3d -> pvtu");
    assert!(b
        .mesh
        .clusters
        .iter()
        .all(|c| c.global_id_source == GlobalIdSource::File));
    // and a dump again: same owned clusters
    let prefix2 = dir.path().join("again/lander2");
    std::fs::create_dir_all(prefix2.parent().unwrap()).unwrap();
    let o = ConvertOptions {
        format: Some(OutputFormat::Fun3d),
        ..Default::default()
    };
    let rep = convert(&pv, &prefix2, &o).unwrap();
    assert!(!rep.streamed);
    let (c, _) = read_fun3d(&prefix2, &ReadOptions::default()).unwrap();
    assert_same(&a.mesh, &c.mesh, "pvtu -> fun3d");
}

#[test]
fn unknown_output_is_an_error_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x.obj");
    let e = convert(
        &data_dir().join("hybrid.lb8.ugrid"),
        &out,
        &ConvertOptions::default(),
    )
    .unwrap_err();
    assert!(e.to_string().contains("x.obj"));
    assert_eq!(
        OutputFormat::from_path(&dir.path().join("a.lr8.ugrid")),
        Some(OutputFormat::Ugrid(UgridVariant::LR8))
    );
}
