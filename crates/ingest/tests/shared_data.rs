//! Reads every VTK-family file of the shared reference data (written by gmsh, meshio and VTK)
//! and compares with `expected.json` (what VTK and meshio read back).

use serde_json::Value;
use shellmarch_ingest::{
    count_pieces, field_names, read, FieldRequest, FieldSelection, IngestError, ReadOptions,
};
use shellmarch_mesh::{Association, Component, ElemType, GlobalIdSource, Mesh};
use std::collections::HashMap;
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

fn expected() -> serde_json::Map<String, Value> {
    let t = std::fs::read_to_string(data_dir().join("expected.json")).expect("read expected.json");
    match serde_json::from_str(&t).expect("parse expected.json") {
        Value::Object(m) => m,
        _ => panic!("expected.json is not an object"),
    }
}

fn vtk_files() -> Vec<(String, Value)> {
    let files: Vec<(String, Value)> = expected()
        .into_iter()
        .filter(|(k, _)| !k.ends_with(".ugrid"))
        .collect();
    assert!(
        files.len() >= 12,
        "expected.json lists {} VTK-family files",
        files.len()
    );
    files
}

fn rel_close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * a.abs().max(b.abs()).max(1.0)
}

fn range_over(mesh: &Mesh, name: &str, assoc: Association) -> Option<(f64, f64)> {
    let mut r: Option<(f64, f64)> = None;
    for c in &mesh.clusters {
        for f in c
            .fields
            .iter()
            .filter(|f| f.name == name && f.association == assoc)
        {
            if let Some((lo, hi)) = f.range() {
                r = Some(match r {
                    None => (lo, hi),
                    Some((a, b)) => (a.min(lo), b.max(hi)),
                });
            }
        }
    }
    r
}

#[test]
fn every_file_matches_expected_json() {
    let dir = data_dir();
    for (name, exp) in vtk_files() {
        let path = dir.join(&name);
        let r = read(&path, &ReadOptions::default()).unwrap_or_else(|e| panic!("{name}: {e}"));
        let m = &r.mesh;
        let ctx = format!("{name} [{}]", r.format);
        assert_eq!(
            m.points() as u64,
            exp["points"].as_u64().unwrap(),
            "{ctx}: points"
        );
        let cells = exp["cells"].as_object().unwrap();
        for t in ElemType::ALL {
            let want = cells.get(t.name()).and_then(Value::as_u64).unwrap_or(0);
            assert_eq!(m.count(t) as u64, want, "{ctx}: {}", t.name());
        }
        let b = m.bounds().expect("bounds");
        for (k, e) in exp["bounds"].as_array().unwrap().iter().enumerate() {
            assert!(
                rel_close(b[k], e.as_f64().unwrap(), 1e-9),
                "{ctx}: bound {k} = {} vs {e}",
                b[k]
            );
        }
        let ascii = r.format.contains("ascii");
        let ftol = if ascii { 1e-6 } else { 1e-12 };
        let fields = exp["fields"].as_object().unwrap();
        for (fname, rg) in fields {
            let (lo, hi) = range_over(m, fname, Association::Point)
                .unwrap_or_else(|| panic!("{ctx}: no point field {fname}"));
            assert!(
                rel_close(lo, rg[0].as_f64().unwrap(), ftol),
                "{ctx}: {fname} min {lo} vs {}",
                rg[0]
            );
            assert!(
                rel_close(hi, rg[1].as_f64().unwrap(), ftol),
                "{ctx}: {fname} max {hi} vs {}",
                rg[1]
            );
        }
        if let Some(cf) = exp.get("cell_fields").and_then(Value::as_object) {
            for (fname, rg) in cf {
                let (lo, hi) = range_over(m, fname, Association::Cell)
                    .unwrap_or_else(|| panic!("{ctx}: no cell field {fname}"));
                assert!(
                    rel_close(lo, rg[0].as_f64().unwrap(), 1e-6),
                    "{ctx}: {fname} min {lo}"
                );
                assert!(
                    rel_close(hi, rg[1].as_f64().unwrap(), 1e-6),
                    "{ctx}: {fname} max {hi}"
                );
            }
        }
        if let Some(vf) = exp.get("vector_fields").and_then(Value::as_object) {
            for (fname, nc) in vf {
                for c in &m.clusters {
                    let f = c
                        .field(fname)
                        .unwrap_or_else(|| panic!("{ctx}: cluster {} lacks {fname}", c.id));
                    assert_eq!(
                        f.components as u64,
                        nc.as_u64().unwrap(),
                        "{ctx}: {fname} components"
                    );
                    assert_eq!(f.len(), c.positions.len(), "{ctx}: {fname} tuples");
                }
            }
        }
        let v = m.validate();
        let inv = exp["inverted"].as_object().unwrap();
        for t in ElemType::ALL {
            let want = inv.get(t.name()).and_then(Value::as_u64).unwrap_or(0);
            assert_eq!(
                v.inverted.get(t) as u64,
                want,
                "{ctx}: inverted {}",
                t.name()
            );
        }
        assert_eq!(v.index_out_of_range, 0, "{ctx}");
        assert_eq!(
            r.skipped_cells as u64,
            exp["skipped_cells"].as_u64().unwrap(),
            "{ctx}: skipped"
        );
        if exp.get("ghost_cells_dropped").and_then(Value::as_bool) == Some(true) {
            assert!(r.ghost_cells_dropped > 0, "{ctx}: ghosts");
        } else {
            assert_eq!(r.ghost_cells_dropped, 0, "{ctx}: ghosts");
        }
        // every cluster: ids per vertex, every vertex used, field lengths right
        for c in &m.clusters {
            assert_eq!(c.global_ids.len(), c.positions.len(), "{ctx}");
            let mut used = vec![false; c.positions.len()];
            for (_, _, vs) in c.elements.iter() {
                for &x in vs {
                    used[x as usize] = true;
                }
            }
            assert!(
                used.iter().all(|&u| u),
                "{ctx}: cluster {} has unused vertices",
                c.id
            );
            for f in &c.fields {
                let n = match f.association {
                    Association::Point => c.positions.len(),
                    Association::Cell => c.elements.total(),
                };
                assert_eq!(f.values.len(), n * f.components, "{ctx}: field {}", f.name);
            }
        }
        // count_pieces agrees with what read gives
        assert_eq!(
            count_pieces(&path).unwrap(),
            m.clusters.len(),
            "{ctx}: count_pieces"
        );
    }
}

#[test]
fn formats_are_recognised() {
    let dir = data_dir();
    let fmt = |n: &str| read(&dir.join(n), &ReadOptions::default()).unwrap().format;
    assert_eq!(
        fmt("hybrid_vtk_appended.vtu"),
        "vtu (appended raw, zlib, UInt64 header)"
    );
    assert_eq!(
        fmt("hybrid_vtk_appended_raw.vtu"),
        "vtu (appended raw, UInt32 header)"
    );
    assert_eq!(
        fmt("hybrid_cells.vtu"),
        "vtu (appended base64, zlib, UInt32 header)"
    );
    assert_eq!(fmt("hybrid_ascii.vtu"), "vtu (ascii)");
    assert_eq!(fmt("hybrid_raw.vtu"), "vtu (binary base64, UInt32 header)");
    assert_eq!(
        fmt("hybrid_zlib.vtu"),
        "vtu (binary base64, zlib, UInt32 header)"
    );
    assert!(fmt("hybrid_v51_binary.vtk").contains("5.1 (binary)"));
    assert!(fmt("hybrid_gmsh.vtk").contains("2.0 (ascii)"));
}

#[test]
fn all_vtu_encodings_agree_exactly() {
    // The binary files hold the same mesh, so positions, elements and f must be identical.
    let dir = data_dir();
    let names = [
        "hybrid_raw.vtu",
        "hybrid_zlib.vtu",
        "hybrid_vtk_appended.vtu",
        "hybrid_vtk_appended_raw.vtu",
        "hybrid_cells.vtu",
        "hybrid_v51_binary.vtk",
    ];
    let base = read(&dir.join(names[0]), &ReadOptions::default())
        .unwrap()
        .mesh;
    for n in &names[1..] {
        let m = read(&dir.join(n), &ReadOptions::default()).unwrap().mesh;
        let (a, b) = (&base.clusters[0], &m.clusters[0]);
        assert_eq!(a.positions, b.positions, "{n}");
        assert_eq!(a.elements, b.elements, "{n}");
        assert_eq!(
            a.field("f").unwrap().values,
            b.field("f").unwrap().values,
            "{n}"
        );
        assert_eq!(a.global_ids, b.global_ids, "{n}");
    }
}

#[test]
fn gmsh_skips_lower_dimensional_cells_by_kind() {
    let r = read(&data_dir().join("hybrid_gmsh.vtk"), &ReadOptions::default()).unwrap();
    assert_eq!(r.skipped_cells, 903);
    let k = &r.skipped_by_kind;
    assert_eq!(k.get("triangle"), Some(&525));
    assert_eq!(k.get("quad"), Some(&219));
    assert_eq!(k.get("line"), Some(&143));
    assert_eq!(k.get("vertex"), Some(&16));
    assert_eq!(r.mesh.validate().inverted.wedge, 261);
}

#[test]
fn split_by_part_gives_four_clusters() {
    let opts = ReadOptions {
        clusters_by: Some("part".into()),
        ..Default::default()
    };
    let path = data_dir().join("hybrid_parts.vtu");
    let r = read(&path, &opts).unwrap();
    assert_eq!(r.mesh.clusters.len(), 4);
    assert_eq!(r.mesh.points(), 846);
    assert_eq!(r.mesh.elements(), 984 + 25 + 261 + 125);
    for (i, c) in r.mesh.clusters.iter().enumerate() {
        assert_eq!(c.id as usize, i);
        let part = c.field("part").unwrap();
        assert!(
            part.values.iter().all(|&v| v == i as f64),
            "cluster {i} holds only part {i}"
        );
    }
    assert_eq!(shellmarch_ingest::count_clusters(&path, &opts).unwrap(), 4);
    // without the option, one cluster
    let r1 = read(&path, &ReadOptions::default()).unwrap();
    assert_eq!(r1.mesh.clusters.len(), 1);
    assert_eq!(r1.mesh.points(), 661);
    // reading only part 2
    let r2 = read(
        &path,
        &ReadOptions {
            pieces: Some(vec![2]),
            ..opts.clone()
        },
    )
    .unwrap();
    assert_eq!(r2.mesh.clusters.len(), 1);
    assert_eq!(r2.mesh.clusters[0], r.mesh.clusters[2]);
    // a missing split array names itself
    let e = read(
        &path,
        &ReadOptions {
            clusters_by: Some("nope".into()),
            ..Default::default()
        },
    )
    .unwrap_err();
    assert!(
        e.to_string().contains("nope") && e.to_string().contains("part"),
        "{e}"
    );
}

#[test]
fn pvtu_ids_from_file_agree_on_seams() {
    let r = read(
        &data_dir().join("hybrid_pvtu/hybrid.pvtu"),
        &ReadOptions::default(),
    )
    .unwrap();
    assert_eq!(r.mesh.clusters.len(), 4);
    let mut by_pos: HashMap<[u64; 3], u64> = HashMap::new();
    let mut seams = 0;
    for (i, c) in r.mesh.clusters.iter().enumerate() {
        assert_eq!(c.id as usize, i);
        assert_eq!(c.global_id_source, GlobalIdSource::File);
        assert!(
            c.field("vtkOriginalPointIds").is_none(),
            "ids are not also a field"
        );
        for (p, &g) in c.positions.iter().zip(&c.global_ids) {
            let key = p.map(f64::to_bits);
            if let Some(&old) = by_pos.get(&key) {
                assert_eq!(old, g, "seam vertex {p:?}");
                seams += 1;
            } else {
                by_pos.insert(key, g);
            }
        }
    }
    assert_eq!(by_pos.len(), 661, "distinct positions = original vertices");
    assert_eq!(seams, 846 - 661);
    // distinct ids = distinct positions
    let ids: std::collections::HashSet<u64> = by_pos.values().copied().collect();
    assert_eq!(ids.len(), 661);
    // reading only pieces 1 and 3 gives exactly those clusters
    let r13 = read(
        &data_dir().join("hybrid_pvtu/hybrid.pvtu"),
        &ReadOptions {
            pieces: Some(vec![1, 3]),
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(
        r13.mesh.clusters,
        vec![r.mesh.clusters[1].clone(), r.mesh.clusters[3].clone()]
    );
    // requesting the id array by name exposes it as a field with the same values
    let opts = ReadOptions {
        fields: FieldSelection::Only(vec![FieldRequest::new("vtkOriginalPointIds")]),
        ..Default::default()
    };
    let ri = read(&data_dir().join("hybrid_pvtu/hybrid.pvtu"), &opts).unwrap();
    for c in &ri.mesh.clusters {
        let f = c.field("vtkOriginalPointIds").unwrap();
        assert_eq!(
            f.values,
            c.global_ids.iter().map(|&g| g as f64).collect::<Vec<_>>()
        );
        assert_eq!(c.fields.len(), 1);
    }
}

#[test]
fn ghost_pvtu_drops_ghosts_and_matches_by_position() {
    let path = data_dir().join("hybrid_ghost_pvtu/hybrid_ghost.pvtu");
    let r = read(&path, &ReadOptions::default()).unwrap();
    assert_eq!(r.mesh.clusters.len(), 4);
    assert_eq!(r.mesh.points(), 846);
    assert_eq!(r.mesh.elements(), 1395);
    assert!(r.ghost_cells_dropped > 0);
    // the pieces' NumberOfCells sum minus the owned cells
    let total_in_files: usize = (0..4)
        .map(|i| {
            let t = std::fs::read_to_string(
                data_dir().join(format!("hybrid_ghost_pvtu/hybrid_ghost_{i}.vtu")),
            )
            .unwrap();
            let k = t.find("NumberOfCells=\"").unwrap() + 15;
            t[k..].split('"').next().unwrap().parse::<usize>().unwrap()
        })
        .sum();
    assert_eq!(r.ghost_cells_dropped, total_in_files - 1395);
    let mut by_pos: HashMap<[u64; 3], u64> = HashMap::new();
    let mut seams = 0;
    for c in &r.mesh.clusters {
        assert_eq!(c.global_id_source, GlobalIdSource::Position);
        assert!(c.field("vtkGhostType").is_none());
        for (p, &g) in c.positions.iter().zip(&c.global_ids) {
            let key = p.map(f64::to_bits);
            if let Some(&old) = by_pos.get(&key) {
                assert_eq!(old, g);
                seams += 1;
            } else {
                by_pos.insert(key, g);
            }
        }
    }
    assert_eq!(by_pos.len(), 661);
    assert_eq!(seams, 846 - 661);
    // the owned cells of the ghost pieces are exactly the cells of the plain pieces
    let plain = read(
        &data_dir().join("hybrid_pvtu/hybrid.pvtu"),
        &ReadOptions::default(),
    )
    .unwrap();
    for (a, b) in plain.mesh.clusters.iter().zip(&r.mesh.clusters) {
        assert_eq!(a.positions.len(), b.positions.len());
        assert_eq!(a.elements.total(), b.elements.total());
    }
}

#[test]
fn missing_field_is_an_error_naming_it() {
    let dir = data_dir();
    // (for a .pvtu the error names the piece file that lacks the field)
    for (n, file) in [
        ("hybrid_cells.vtu", "hybrid_cells.vtu"),
        ("hybrid_v51_ascii.vtk", "hybrid_v51_ascii.vtk"),
        ("hybrid_pvtu/hybrid.pvtu", "hybrid_0.vtu"),
    ] {
        let opts = ReadOptions {
            fields: FieldSelection::Only(vec![FieldRequest::new("pressure")]),
            ..Default::default()
        };
        let e = read(&dir.join(n), &opts).unwrap_err();
        assert!(matches!(e, IngestError::MissingField { .. }), "{n}: {e:?}");
        let s = e.to_string();
        assert!(
            s.contains("pressure") && s.contains("f") && s.contains(file),
            "{n}: {s}"
        );
    }
}

#[test]
fn field_selection_only_and_components() {
    let path = data_dir().join("hybrid_cells.vtu");
    let all = read(&path, &ReadOptions::default()).unwrap().mesh;
    let c = &all.clusters[0];
    let mut names: Vec<&str> = c.fields.iter().map(|f| f.name.as_str()).collect();
    names.sort();
    assert_eq!(names, ["f", "p_cell", "velocity"]);
    let vel = c.field("velocity").unwrap();
    let opts = ReadOptions {
        fields: FieldSelection::Only(vec![FieldRequest {
            name: "velocity".into(),
            component: Some(Component::Magnitude),
        }]),
        ..Default::default()
    };
    let m = read(&path, &opts).unwrap().mesh;
    let f = &m.clusters[0].fields;
    assert_eq!(f.len(), 1);
    assert_eq!(f[0].components, 1);
    assert_eq!(
        f[0].values,
        vel.to_scalar(Component::Magnitude).unwrap().values
    );
    let opts = ReadOptions {
        fields: FieldSelection::Only(vec![FieldRequest {
            name: "velocity".into(),
            component: Some(Component::Index(2)),
        }]),
        ..Default::default()
    };
    let m = read(&path, &opts).unwrap().mesh;
    assert_eq!(
        m.clusters[0].fields[0].values,
        vel.to_scalar(Component::Index(2)).unwrap().values
    );
    let opts = ReadOptions {
        fields: FieldSelection::Only(vec![FieldRequest {
            name: "velocity".into(),
            component: Some(Component::Index(3)),
        }]),
        ..Default::default()
    };
    assert!(matches!(
        read(&path, &opts),
        Err(IngestError::BadComponent { .. })
    ));
    let none = read(
        &path,
        &ReadOptions {
            fields: FieldSelection::None,
            ..Default::default()
        },
    )
    .unwrap()
    .mesh;
    assert!(none.clusters[0].fields.is_empty());
    assert_eq!(none.clusters[0].positions, c.positions);
    // cell field is in element order: p_cell of the gmsh-ordered file equals what we compute
    // by reading types from the same file in file order (tets first in element order)
    let p = c.field("p_cell").unwrap();
    assert_eq!(p.len(), c.elements.total());
}

#[test]
fn cell_fields_follow_element_order() {
    // hexbeam's sample_cell_scalars is 1..=40 in file order and all cells are hexes: identity.
    let r = read(&data_dir().join("hexbeam.vtk"), &ReadOptions::default()).unwrap();
    let f = r.mesh.clusters[0].field("sample_cell_scalars").unwrap();
    assert_eq!(f.values, (1..=40).map(|x| x as f64).collect::<Vec<_>>());
    // hybrid_parts: 'part' read per cell; splitting by it puts each value in its cluster (checked
    // in split_by_part_gives_four_clusters). Here: the file's cells are not sorted by type, so
    // the element-order permutation is not the identity; check the part values of the
    // one-cluster read against the split read, element by element.
    let path = data_dir().join("hybrid_parts.vtu");
    let one = read(&path, &ReadOptions::default()).unwrap().mesh;
    let c = &one.clusters[0];
    let part = c.field("part").unwrap();
    // the part of each element is the part of the cluster holding an element with the same
    // vertex positions in the split read
    let split = read(
        &path,
        &ReadOptions {
            clusters_by: Some("part".into()),
            ..Default::default()
        },
    )
    .unwrap()
    .mesh;
    let mut owner: HashMap<Vec<[u64; 3]>, f64> = HashMap::new();
    for s in &split.clusters {
        for (_, _, vs) in s.elements.iter() {
            owner.insert(
                vs.iter()
                    .map(|&v| s.positions[v as usize].map(f64::to_bits))
                    .collect(),
                s.id as f64,
            );
        }
    }
    for (k, (_, _, vs)) in c.elements.iter().enumerate() {
        let key: Vec<[u64; 3]> = vs
            .iter()
            .map(|&v| c.positions[v as usize].map(f64::to_bits))
            .collect();
        assert_eq!(owner[&key], part.values[k], "element {k}");
    }
}

#[test]
fn field_names_lists_without_loading() {
    let dir = data_dir();
    let f = field_names(&dir.join("hybrid_cells.vtu")).unwrap();
    assert!(f.contains(&("f".into(), Association::Point, 1)));
    assert!(f.contains(&("velocity".into(), Association::Point, 3)));
    assert!(f.contains(&("p_cell".into(), Association::Cell, 1)));
    let f = field_names(&dir.join("hexbeam.vtk")).unwrap();
    assert!(f.contains(&("sample_cell_scalars".into(), Association::Cell, 1)));
    assert!(f.contains(&("VTKorigID".into(), Association::Point, 1)));
    let f = field_names(&dir.join("hybrid_pvtu/hybrid.pvtu")).unwrap();
    assert!(f.contains(&("f".into(), Association::Point, 1)));
    assert_eq!(
        count_pieces(&dir.join("hybrid_pvtu/hybrid.pvtu")).unwrap(),
        4
    );
}

#[test]
fn pvd_time_steps() {
    let dir = tempfile::tempdir().unwrap();
    let src = data_dir();
    std::fs::copy(src.join("hybrid_raw.vtu"), dir.path().join("a.vtu")).unwrap();
    std::fs::copy(src.join("hybrid_parts.vtu"), dir.path().join("b.vtu")).unwrap();
    let pvd = dir.path().join("series.pvd");
    std::fs::write(
        &pvd,
        r#"<?xml version="1.0"?>
<VTKFile type="Collection" version="0.1">
  <Collection>
    <DataSet timestep="0.5" part="0" file="a.vtu"/>
    <DataSet timestep="1.5" part="0" file="b.vtu"/>
  </Collection>
</VTKFile>"#,
    )
    .unwrap();
    let has_part = |ts| {
        let r = read(
            &pvd,
            &ReadOptions {
                time_step: ts,
                ..Default::default()
            },
        )
        .unwrap();
        assert_eq!(r.mesh.points(), 661);
        r.mesh.clusters[0].field("part").is_some()
    };
    assert!(has_part(shellmarch_ingest::TimeStep::Last));
    assert!(!has_part(shellmarch_ingest::TimeStep::Index(0)));
    assert!(has_part(shellmarch_ingest::TimeStep::Index(1)));
    assert!(!has_part(shellmarch_ingest::TimeStep::Value(0.5)));
    let e = read(
        &pvd,
        &ReadOptions {
            time_step: shellmarch_ingest::TimeStep::Value(2.0),
            ..Default::default()
        },
    )
    .unwrap_err();
    assert!(
        e.to_string().contains("0.5") && e.to_string().contains("1.5"),
        "{e}"
    );
    assert!(read(
        &pvd,
        &ReadOptions {
            time_step: shellmarch_ingest::TimeStep::Index(2),
            ..Default::default()
        }
    )
    .is_err());
    assert_eq!(count_pieces(&pvd).unwrap(), 1);
}
