//! write_vtu / write_pvtu then read: the whole Mesh must come back exactly.

use shellmarch_ingest::{read, write_pvtu, write_vtu, ReadOptions, WriteOptions};
use shellmarch_mesh::{Association, Cluster, Field, GlobalIdSource, Mesh};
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

/// Exact equality including float bit patterns (PartialEq would equate -0.0 and 0.0).
fn assert_exact(a: &Mesh, b: &Mesh, ctx: &str) {
    assert_eq!(a.clusters.len(), b.clusters.len(), "{ctx}: cluster count");
    for (x, y) in a.clusters.iter().zip(&b.clusters) {
        assert_eq!(x.id, y.id, "{ctx}: id");
        let bits = |c: &Cluster| {
            c.positions
                .iter()
                .map(|p| p.map(f64::to_bits))
                .collect::<Vec<_>>()
        };
        assert_eq!(bits(x), bits(y), "{ctx}: position bits");
        assert_eq!(x.global_ids, y.global_ids, "{ctx}: global ids");
        assert_eq!(x.global_id_source, y.global_id_source, "{ctx}: id source");
        assert_eq!(x.elements, y.elements, "{ctx}: elements");
        assert_eq!(x.fields.len(), y.fields.len(), "{ctx}: field count");
        for (f, g) in x.fields.iter().zip(&y.fields) {
            assert_eq!(
                (&f.name, f.association, f.components),
                (&g.name, g.association, g.components),
                "{ctx}"
            );
            let fb: Vec<u64> = f.values.iter().map(|v| v.to_bits()).collect();
            let gb: Vec<u64> = g.values.iter().map(|v| v.to_bits()).collect();
            assert_eq!(fb, gb, "{ctx}: field {} bits", f.name);
        }
    }
}

/// Fields come back grouped point-then-cell (the file's layout); normalise for comparison.
fn normalised(mut m: Mesh) -> Mesh {
    for c in &mut m.clusters {
        c.fields.sort_by_key(|f| f.association == Association::Cell);
    }
    m
}

fn roundtrip_pvtu(m: &Mesh, ctx: &str) {
    for zlib in [false, true] {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("out.pvtu");
        write_pvtu(&p, m, &WriteOptions { zlib }).unwrap();
        let back = read(&p, &ReadOptions::default()).unwrap();
        assert_eq!(back.skipped_cells, 0);
        assert!(back.format.starts_with("pvtu"), "{}", back.format);
        assert_eq!(back.format.contains("zlib"), zlib, "{}", back.format);
        assert_exact(
            &normalised(m.clone()),
            &back.mesh,
            &format!("{ctx} pvtu zlib={zlib}"),
        );
        // and each cluster on its own
        for c in &m.clusters {
            let v = dir.path().join(format!("single_{}.vtu", c.id));
            write_vtu(&v, c, &WriteOptions { zlib }).unwrap();
            let back = read(&v, &ReadOptions::default()).unwrap().mesh;
            let want = normalised(Mesh {
                clusters: vec![c.clone()],
            });
            assert_exact(
                &want,
                &back,
                &format!("{ctx} vtu cluster {} zlib={zlib}", c.id),
            );
        }
        // no temporary files left behind
        for e in std::fs::read_dir(dir.path()).unwrap() {
            let n = e.unwrap().file_name().into_string().unwrap();
            assert!(!n.contains(".tmp"), "{n}");
        }
    }
}

#[test]
fn real_files_roundtrip() {
    let d = data_dir();
    for (n, clusters_by) in [
        ("hybrid_cells.vtu", None),
        ("hybrid_pvtu/hybrid.pvtu", None),
        ("hybrid_ghost_pvtu/hybrid_ghost.pvtu", None),
        ("hybrid_parts.vtu", Some("part")),
        ("hexbeam.vtk", None),
        ("hybrid_gmsh.vtk", None),
        ("hybrid_ascii.vtu", None),
    ] {
        let opts = ReadOptions {
            clusters_by: clusters_by.map(String::from),
            ..Default::default()
        };
        let m = read(&d.join(n), &opts).unwrap().mesh;
        roundtrip_pvtu(&m, n);
    }
}

#[test]
fn synthetic_cluster_roundtrip() {
    // all four types, odd floats, ids beyond i64::MAX, vector and cell fields, id not 0
    let mut c = Cluster::new(7);
    c.positions = vec![
        [0.0, 0.0, 0.0],
        [1.0, -0.0, 0.0],
        [0.0, 1.0, 5e-324],
        [0.0, 0.0, 1.0],
        [1.0, 1.0, 1.0 + f64::EPSILON],
        [1e300, 1.0, 0.0],
        [0.1, 0.2, 0.3],
        [-1.0, -2.0, -3.0],
    ];
    c.elements.tets.push([0, 1, 2, 3]);
    c.elements.pyramids.push([0, 1, 4, 2, 3]);
    c.elements.wedges.push([0, 1, 2, 3, 4, 5]);
    c.elements.hexes.push([0, 1, 2, 3, 4, 5, 6, 7]);
    c.elements.tets.push([7, 6, 5, 4]);
    c.global_ids = vec![u64::MAX, 0, 1, 2, 3, 1 << 63, 42, 9];
    c.global_id_source = GlobalIdSource::File;
    c.fields.push(Field::scalar(
        "s",
        Association::Point,
        (0..8).map(|i| i as f64 * 0.1).collect(),
    ));
    c.fields.push(Field {
        name: "v<&>\"".into(),
        association: Association::Point,
        components: 3,
        values: (0..24).map(|i| (i as f64).sin()).collect(),
    });
    c.fields.push(Field {
        name: "cv".into(),
        association: Association::Cell,
        components: 2,
        values: (0..10).map(|i| i as f64 - 4.5).collect(),
    });
    let mut d = c.clone();
    d.id = 3;
    d.derive_global_ids_from_positions();
    d.fields.clear();
    let m = Mesh {
        clusters: vec![c, d],
    };
    roundtrip_pvtu(&m, "synthetic");
}

#[test]
fn writer_rejects_inconsistent_clusters() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.vtu");
    let mut c = Cluster::new(0);
    c.positions = vec![[0.0; 3]; 3];
    c.elements.tets.push([0, 1, 2, 3]);
    c.derive_global_ids_from_positions();
    assert!(write_vtu(&p, &c, &WriteOptions::default()).is_err());
    c.positions.push([1.0; 3]);
    c.derive_global_ids_from_positions();
    c.fields
        .push(Field::scalar("x", Association::Point, vec![1.0]));
    let e = write_vtu(&p, &c, &WriteOptions::default()).unwrap_err();
    assert!(e.to_string().contains("'x'"), "{e}");
    assert!(!p.exists(), "nothing written on error");
    c.fields[0] = Field::scalar("vtkGhostType", Association::Cell, vec![0.0]);
    assert!(write_vtu(&p, &c, &WriteOptions::default()).is_err());
    c.fields.clear();
    write_vtu(&p, &c, &WriteOptions::default()).unwrap();
    assert!(p.exists());
}
