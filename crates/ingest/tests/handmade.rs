//! Hand-made inputs for the cases the reference files do not cover: legacy 4.2 BINARY with
//! ghosts/METADATA/FIELD ids, big-endian VTU with UInt64 zlib headers, unsupported cells,
//! inconsistent cells, voxels, several pieces in one file.

use base64::Engine;
use shellmarch_ingest::{read, IngestError, ReadOptions};
use shellmarch_mesh::{Association, ElemType, GlobalIdSource};
use std::io::Write;
use std::path::{Path, PathBuf};

const TET: [[f64; 3]; 4] = [
    [0.0, 0.0, 0.0],
    [1.0, 0.0, 0.0],
    [0.0, 1.0, 0.0],
    [0.0, 0.0, 1.0],
];

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

fn be_f32(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_be_bytes()).collect()
}
fn be_i32(v: &[i32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_be_bytes()).collect()
}

#[test]
fn legacy_42_binary_with_ghosts_metadata_and_ids() {
    let dir = tempfile::tempdir().unwrap();
    let mut f: Vec<u8> = b"# vtk DataFile Version 4.2\nhand made\nBINARY\nDATASET UNSTRUCTURED_GRID\nPOINTS 6 float\n".to_vec();
    let pts = [
        0., 0., 0., 1., 0., 0., 0., 1., 0., 0., 0., 1., 5., 5., 5., 1., 1., 1.,
    ];
    f.extend(be_f32(&pts));
    f.extend(b"\nMETADATA\nINFORMATION 1\nNAME L2_NORM_RANGE LOCATION vtkDataArray\nDATA 2 0 1.73205\n\n");
    // tet, triangle, ghost tet using vertex 5; vertex 4 unused
    f.extend(b"CELLS 3 14\n");
    f.extend(be_i32(&[4, 0, 1, 2, 3, 3, 0, 1, 2, 4, 1, 2, 3, 5]));
    f.extend(b"\nCELL_TYPES 3\n");
    f.extend(be_i32(&[10, 5, 10]));
    f.extend(b"\nCELL_DATA 3\nSCALARS vtkGhostType unsigned_char 1\nLOOKUP_TABLE default\n");
    f.extend([0u8, 0, 1]);
    f.extend(b"\nSCALARS c double\nLOOKUP_TABLE default\n");
    f.extend([7.0f64, 8.0, 9.0].iter().flat_map(|x| x.to_be_bytes()));
    f.extend(b"\nPOINT_DATA 6\nVECTORS vel float\n");
    f.extend(be_f32(&(0..18).map(|i| i as f32).collect::<Vec<_>>()));
    f.extend(b"\nFIELD FieldData 1\nGlobalNodeId 1 6 vtktypeint64\n");
    f.extend(
        [100i64, 101, 102, 103, 104, 105]
            .iter()
            .flat_map(|x| x.to_be_bytes()),
    );
    f.extend(b"\n");
    let p = write(dir.path(), "h.vtk", &f);
    let r = read(&p, &ReadOptions::default()).unwrap();
    assert_eq!(r.format, "legacy vtk 4.2 (binary)");
    assert_eq!(r.ghost_cells_dropped, 1);
    assert_eq!(r.skipped_cells, 1);
    assert_eq!(r.skipped_by_kind.get("triangle"), Some(&1));
    let c = &r.mesh.clusters[0];
    assert_eq!(
        c.positions,
        TET.to_vec(),
        "vertices 4 (unused) and 5 (ghost only) dropped"
    );
    assert_eq!(c.elements.tets, vec![[0, 1, 2, 3]]);
    assert_eq!(c.global_ids, vec![100, 101, 102, 103]);
    assert_eq!(c.global_id_source, GlobalIdSource::File);
    let vel = c.field("vel").unwrap();
    assert_eq!(vel.components, 3);
    assert_eq!(vel.values, (0..12).map(|i| i as f64).collect::<Vec<_>>());
    assert_eq!(c.field("c").unwrap().values, vec![7.0]);
    assert!(c.field("GlobalNodeId").is_none() && c.field("vtkGhostType").is_none());
    assert_eq!(c.validate().inverted_total(), 0);
    // truncated binary block: an error with an offset, not a panic
    let e = read(
        &write(dir.path(), "t.vtk", &f[..120]),
        &ReadOptions::default(),
    )
    .unwrap_err();
    assert!(
        e.to_string().contains("t.vtk") && e.to_string().contains("byte"),
        "{e}"
    );
}

/// Inline binary array, big-endian, UInt64 header, zlib, header and data as separate base64.
fn be_zlib_b64(bytes: &[u8], split: bool) -> String {
    let mut enc = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
    enc.write_all(bytes).unwrap();
    let comp = enc.finish().unwrap();
    let mut h = Vec::new();
    for v in [
        1u64,
        bytes.len().max(1) as u64,
        bytes.len() as u64,
        comp.len() as u64,
    ] {
        h.extend_from_slice(&v.to_be_bytes());
    }
    let e = base64::engine::general_purpose::STANDARD;
    if split {
        format!("{}{}", e.encode(&h), e.encode(&comp))
    } else {
        h.extend_from_slice(&comp);
        e.encode(&h)
    }
}

#[test]
fn big_endian_uint64_zlib_inline() {
    let dir = tempfile::tempdir().unwrap();
    for split in [true, false] {
        let pts: Vec<u8> = TET.iter().flatten().flat_map(|x| x.to_be_bytes()).collect();
        let conn: Vec<u8> = [0i32, 1, 2, 3]
            .iter()
            .flat_map(|x| x.to_be_bytes())
            .collect();
        let offs: Vec<u8> = 4i32.to_be_bytes().to_vec();
        let ids: Vec<u8> = [7u64, 8, 9, 10]
            .iter()
            .flat_map(|x| x.to_be_bytes())
            .collect();
        let s = format!(
            r#"<?xml version="1.0"?>
<VTKFile type="UnstructuredGrid" version="1.0" byte_order="BigEndian" header_type="UInt64" compressor="vtkZLibDataCompressor">
<UnstructuredGrid><Piece NumberOfPoints="4" NumberOfCells="1">
<PointData><DataArray type="UInt64" Name="vtkOriginalPointIds" format="binary">
{}
</DataArray></PointData>
<Points><DataArray type="Float64" NumberOfComponents="3" format="binary">{}</DataArray></Points>
<Cells>
<DataArray type="Int32" Name="connectivity" format="binary">{}</DataArray>
<DataArray type="Int32" Name="offsets" format="binary">{}</DataArray>
<DataArray type="UInt8" Name="types" format="ascii"> 10 </DataArray>
</Cells></Piece></UnstructuredGrid></VTKFile>"#,
            be_zlib_b64(&ids, split),
            be_zlib_b64(&pts, split),
            be_zlib_b64(&conn, split),
            be_zlib_b64(&offs, split)
        );
        let p = write(dir.path(), "be.vtu", s.as_bytes());
        let r = read(&p, &ReadOptions::default()).unwrap_or_else(|e| panic!("split={split}: {e}"));
        assert!(
            r.format.contains("big-endian") && r.format.contains("UInt64"),
            "{}",
            r.format
        );
        let c = &r.mesh.clusters[0];
        assert_eq!(c.positions, TET.to_vec());
        assert_eq!(c.global_ids, vec![7, 8, 9, 10]);
        assert_eq!(c.elements.tets, vec![[0, 1, 2, 3]]);
    }
}

fn ascii_vtu(
    points: &[[f64; 3]],
    conn: &[i64],
    offsets: &[i64],
    types: &[i64],
    ncells: usize,
) -> String {
    let j = |v: &[i64]| {
        v.iter()
            .map(|x| x.to_string())
            .collect::<Vec<_>>()
            .join(" ")
    };
    let pts: Vec<String> = points.iter().flatten().map(|x| x.to_string()).collect();
    format!(
        r#"<VTKFile type="UnstructuredGrid" version="0.1">
<UnstructuredGrid><Piece NumberOfPoints="{}" NumberOfCells="{ncells}">
<Points><DataArray type="Float64" NumberOfComponents="3" format="ascii">{}</DataArray></Points>
<Cells>
<DataArray type="Int64" Name="connectivity" format="ascii">{}</DataArray>
<DataArray type="Int64" Name="offsets" format="ascii">{}</DataArray>
<DataArray type="UInt8" Name="types" format="ascii">{}</DataArray>
</Cells></Piece></UnstructuredGrid></VTKFile>"#,
        points.len(),
        pts.join(" "),
        j(conn),
        j(offsets),
        j(types)
    )
}

fn eleven_points() -> Vec<[f64; 3]> {
    (0..11)
        .map(|i| [i as f64, (i * i) as f64, (i % 3) as f64])
        .collect()
}

#[test]
fn unsupported_cells_error_or_counted_skip() {
    let dir = tempfile::tempdir().unwrap();
    let pts = eleven_points();
    let mut conn: Vec<i64> = vec![0, 1, 2, 3];
    conn.extend(0..10);
    let s = ascii_vtu(&pts, &conn, &[4, 14], &[10, 24], 2);
    let p = write(dir.path(), "q.vtu", s.as_bytes());
    let e = read(&p, &ReadOptions::default()).unwrap_err();
    match &e {
        IngestError::UnsupportedCell {
            cell,
            vtk_type,
            kind,
            ..
        } => {
            assert_eq!(
                (*cell, *vtk_type, kind.as_str()),
                (1, 24, "quadratic_tetra")
            );
        }
        o => panic!("{o:?}"),
    }
    let msg = e.to_string();
    assert!(
        msg.contains("q.vtu") && msg.contains("cell 1") && msg.contains("24"),
        "{msg}"
    );
    let r = read(
        &p,
        &ReadOptions {
            skip_unsupported: true,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(r.skipped_cells, 1);
    assert_eq!(r.skipped_by_kind.get("quadratic_tetra"), Some(&1));
    assert_eq!(r.mesh.elements(), 1);
    assert_eq!(r.mesh.points(), 4);
    // polyhedron
    let s = ascii_vtu(&pts, &conn[..8], &[4, 8], &[10, 42], 2);
    let e = read(
        &write(dir.path(), "ph.vtu", s.as_bytes()),
        &ReadOptions::default(),
    )
    .unwrap_err();
    assert!(e.to_string().contains("polyhedron"), "{e}");
}

#[test]
fn inconsistent_cells_are_errors_naming_the_cell() {
    let dir = tempfile::tempdir().unwrap();
    let pts = eleven_points();
    let cases: Vec<(&str, String, &str)> = vec![
        (
            "tet with 5 vertices",
            ascii_vtu(&pts, &[0, 1, 2, 3, 4], &[5], &[10], 1),
            "cell 0",
        ),
        (
            "offsets decrease",
            ascii_vtu(&pts, &[0, 1, 2, 3, 4, 5, 6, 7], &[8, 4], &[10, 10], 2),
            "cell 1: offsets decrease",
        ),
        (
            "index out of range",
            ascii_vtu(&pts, &[0, 1, 2, 11], &[4], &[10], 1),
            "connectivity",
        ),
        (
            "negative index",
            ascii_vtu(&pts, &[0, 1, 2, -1], &[4], &[10], 1),
            "connectivity",
        ),
        (
            "too many types",
            ascii_vtu(&pts, &[0, 1, 2, 3], &[4], &[10, 10], 1),
            "types",
        ),
        (
            "too few offsets",
            ascii_vtu(&pts, &[0, 1, 2, 3], &[4], &[10, 10], 2),
            "offsets",
        ),
        (
            "offset past connectivity",
            ascii_vtu(&pts, &[0, 1, 2, 3], &[40], &[10], 1),
            "connectivity",
        ),
    ];
    for (what, s, needle) in cases {
        let e = read(
            &write(dir.path(), "bad.vtu", s.as_bytes()),
            &ReadOptions::default(),
        )
        .unwrap_err();
        let m = e.to_string();
        assert!(m.contains("bad.vtu") && m.contains(needle), "{what}: {m}");
    }
}

#[test]
fn voxel_becomes_hex_and_pieces_merge() {
    let dir = tempfile::tempdir().unwrap();
    let cube: Vec<[f64; 3]> = (0..8)
        .map(|i| [(i & 1) as f64, ((i >> 1) & 1) as f64, ((i >> 2) & 1) as f64])
        .collect();
    let s = ascii_vtu(&cube, &(0..8).collect::<Vec<_>>(), &[8], &[11], 1);
    let r = read(
        &write(dir.path(), "vox.vtu", s.as_bytes()),
        &ReadOptions::default(),
    )
    .unwrap();
    let c = &r.mesh.clusters[0];
    assert_eq!(c.elements.hexes, vec![[0, 1, 3, 2, 4, 5, 7, 6]]);
    assert!((c.element_volume(ElemType::Hex, 0) - 1.0).abs() < 1e-12);
    // two <Piece>s in one file: one cluster, indices shifted
    let one = ascii_vtu(&TET, &[0, 1, 2, 3], &[4], &[10], 1);
    let piece = &one[one.find("<Piece").unwrap()..one.find("</UnstructuredGrid>").unwrap()];
    let shifted = piece.replace("0 0 0 1 0 0 0 1 0 0 0 1", "10 0 0 11 0 0 10 1 0 10 0 1");
    let two = one.replacen(
        "</UnstructuredGrid>",
        &format!("{shifted}</UnstructuredGrid>"),
        1,
    );
    let r = read(
        &write(dir.path(), "two.vtu", two.as_bytes()),
        &ReadOptions::default(),
    )
    .unwrap();
    assert_eq!(r.mesh.clusters.len(), 1);
    let c = &r.mesh.clusters[0];
    assert_eq!(c.elements.tets, vec![[0, 1, 2, 3], [4, 5, 6, 7]]);
    assert_eq!(c.positions[4], [10.0, 0.0, 0.0]);
    assert_eq!(c.validate().inverted_total(), 0);
}

#[test]
fn cell_fields_are_permuted_into_element_order() {
    // file order: hex, tet, wedge, pyramid, tet -> element order: tet(1), tet(4), pyr(3), wedge(2), hex(0)
    let dir = tempfile::tempdir().unwrap();
    let pts = eleven_points();
    let conn: Vec<i64> = vec![
        0, 1, 2, 3, 4, 5, 6, 7, 0, 1, 2, 3, 0, 1, 2, 3, 4, 5, 0, 1, 2, 3, 4, 6, 7, 8, 9,
    ];
    let s = ascii_vtu(&pts, &conn, &[8, 12, 18, 23, 27], &[12, 10, 13, 14, 10], 5)
        .replace("</Cells>", "</Cells><CellData><DataArray type=\"Float64\" Name=\"k\" NumberOfComponents=\"2\" format=\"ascii\">0 0.5 1 1.5 2 2.5 3 3.5 4 4.5</DataArray></CellData>");
    let r = read(
        &write(dir.path(), "perm.vtu", s.as_bytes()),
        &ReadOptions::default(),
    )
    .unwrap();
    let c = &r.mesh.clusters[0];
    let k = c.field("k").unwrap();
    assert_eq!(k.association, Association::Cell);
    assert_eq!(
        k.values,
        vec![1.0, 1.5, 4.0, 4.5, 3.0, 3.5, 2.0, 2.5, 0.0, 0.5]
    );
    assert_eq!(c.elements.tets.len(), 2);
    assert_eq!(c.elements.tets[1], [6, 7, 8, 9]);
    assert_eq!(c.positions.len(), 10, "point 10 is unused");
}

#[test]
fn bad_paths_and_extensions() {
    let e = read(Path::new("/nonexistent/x.vtu"), &ReadOptions::default()).unwrap_err();
    assert!(matches!(e, IngestError::Io { .. }) && e.to_string().contains("/nonexistent/x.vtu"));
    let e = read(Path::new("x.obj"), &ReadOptions::default()).unwrap_err();
    assert!(matches!(e, IngestError::UnsupportedFormat { .. }));
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "i.pvtu", br#"<VTKFile type="PUnstructuredGrid"><PUnstructuredGrid><Piece Source="missing.vtu"/></PUnstructuredGrid></VTKFile>"#);
    let e = read(&p, &ReadOptions::default()).unwrap_err();
    assert!(e.to_string().contains("missing.vtu"), "{e}");
    assert_eq!(shellmarch_ingest::count_pieces(&p).unwrap(), 1);
}

fn shared(name: &str) -> PathBuf {
    // The reader fixtures live in the repository (tests/data, provenance in its README).
    let here = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/data");
    assert!(
        here.join("expected.json").exists(),
        "test fixtures not found: {} has no expected.json",
        here.display()
    );
    here.join(name)
}

#[test]
fn unrequested_arrays_are_not_decoded() {
    use shellmarch_ingest::{FieldRequest, FieldSelection};
    let dir = tempfile::tempdir().unwrap();
    let only_f = ReadOptions {
        fields: FieldSelection::Only(vec![FieldRequest::new("f")]),
        ..Default::default()
    };
    // VTU, appended base64: break the bytes of 'velocity' (offset 6528 after '_')
    let mut b = std::fs::read(shared("hybrid_cells.vtu")).unwrap();
    let us = b.windows(2).position(|w| w == b" _").unwrap() + 2;
    b[us + 6528 + 40] = b'*';
    let p = write(dir.path(), "c.vtu", &b);
    let e = read(&p, &ReadOptions::default()).unwrap_err();
    assert!(e.to_string().contains("velocity"), "{e}");
    let r = read(&p, &only_f).unwrap();
    assert_eq!(r.mesh.clusters[0].fields.len(), 1);
    // legacy ASCII: garbage in an unrequested array is skipped, not parsed
    let t = std::fs::read_to_string(shared("hexbeam.vtk")).unwrap();
    let k = t.find("sample_point_scalars 1 99").unwrap();
    let j = k + t[k..].find('\n').unwrap() + 1;
    let bad = format!("{}xx{}", &t[..j], &t[j + 1..]);
    let p = write(dir.path(), "h.vtk", bad.as_bytes());
    assert!(read(&p, &ReadOptions::default()).is_err());
    let only = ReadOptions {
        fields: FieldSelection::Only(vec![FieldRequest::new("VTKorigID")]),
        ..Default::default()
    };
    let r = read(&p, &only).unwrap();
    assert_eq!(
        r.mesh.clusters[0].field("VTKorigID").unwrap().range(),
        Some((0.0, 98.0))
    );
}
