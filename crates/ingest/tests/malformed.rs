//! Malformed XML and structure are errors naming the file and where: unbalanced or unclosed
//! elements, a missing `</VTKFile>`, a `<Piece>` never closed, trailing garbage, appended-data
//! offsets past the end of the appended data. Each case is made from a valid file (written by
//! this crate's writer, or an ASCII VTU written by hand here) that reads back first. The
//! `*-malformed-*` inputs of `tests/corpus/` (replayed for panics by `corrupt.rs`) must be errors
//! too.

use shellmarch_ingest::{read, write_pvtu, write_vtu, IngestError, ReadOptions, WriteOptions};
use shellmarch_mesh::{Association, Cluster, Field, Mesh};
use std::path::{Path, PathBuf};

/// Two tets sharing a face, with a point field `f`.
fn two_tets(id: u32) -> Cluster {
    let mut c = Cluster::new(id);
    let o = id as f64 * 2.0;
    c.positions = vec![
        [o, 0.0, 0.0],
        [o + 1.0, 0.0, 0.0],
        [o, 1.0, 0.0],
        [o, 0.0, 1.0],
        [o + 1.0, 1.0, 1.0],
    ];
    c.elements.tets = vec![[0, 1, 2, 3], [1, 2, 3, 4]];
    c.derive_global_ids_from_positions();
    c.fields.push(Field {
        name: "f".into(),
        association: Association::Point,
        components: 1,
        values: vec![0.0, 1.0, 2.0, 3.0, 4.0],
    });
    c
}

fn written(dir: &Path, zlib: bool) -> Vec<u8> {
    let p = dir.join(format!("src-{zlib}.vtu"));
    write_vtu(&p, &two_tets(0), &WriteOptions { zlib }).unwrap();
    std::fs::read(&p).unwrap()
}

const ASCII: &str = r#"<?xml version="1.0"?>
<VTKFile type="UnstructuredGrid" version="0.1">
  <UnstructuredGrid>
    <Piece NumberOfPoints="4" NumberOfCells="1">
      <Points>
        <DataArray type="Float64" NumberOfComponents="3" format="ascii">0 0 0 1 0 0 0 1 0 0 0 1</DataArray>
      </Points>
      <Cells>
        <DataArray type="Int64" Name="connectivity" format="ascii">0 1 2 3</DataArray>
        <DataArray type="Int64" Name="offsets" format="ascii">4</DataArray>
        <DataArray type="UInt8" Name="types" format="ascii">10</DataArray>
      </Cells>
    </Piece>
  </UnstructuredGrid>
</VTKFile>
"#;

fn replace_first(src: &[u8], what: &str, with: &str) -> Vec<u8> {
    let w = what.as_bytes();
    let i = src
        .windows(w.len())
        .position(|x| x == w)
        .unwrap_or_else(|| panic!("{what} not in the source"));
    let mut v = src[..i].to_vec();
    v.extend_from_slice(with.as_bytes());
    v.extend_from_slice(&src[i + w.len()..]);
    v
}

fn replace_last(src: &[u8], what: &str, with: &str) -> Vec<u8> {
    let w = what.as_bytes();
    let i = src
        .windows(w.len())
        .rposition(|x| x == w)
        .unwrap_or_else(|| panic!("{what} not in the source"));
    let mut v = src[..i].to_vec();
    v.extend_from_slice(with.as_bytes());
    v.extend_from_slice(&src[i + w.len()..]);
    v
}

/// Bytes between the `_` that starts the appended data and `</AppendedData>`.
fn appended_len(src: &[u8]) -> usize {
    let find = |w: &[u8]| src.windows(w.len()).position(|x| x == w).unwrap();
    let rfind = |w: &[u8]| src.windows(w.len()).rposition(|x| x == w).unwrap();
    let start = find(b"<AppendedData");
    let us = start + src[start..].iter().position(|&b| b == b'_').unwrap() + 1;
    rfind(b"</AppendedData>") - us
}

/// The malformed variants of a valid single-file VTU: (case, bytes).
fn vtu_cases(src: &[u8], appended: bool) -> Vec<(String, Vec<u8>)> {
    let mut v = vec![
        (
            // the reported file: one </Piece> replaced by <Piece, the closing </VTKFile> dropped
            "piece_reopened_no_root_end".to_string(),
            replace_last(&replace_first(src, "</Piece>", "<Piece"), "</VTKFile>", ""),
        ),
        ("no_root_end".into(), replace_last(src, "</VTKFile>", "")),
        (
            "piece_never_closed".into(),
            replace_first(src, "</Piece>", ""),
        ),
        (
            "cells_never_closed".into(),
            replace_first(src, "</Cells>", ""),
        ),
        (
            "extra_end_tag".into(),
            replace_first(src, "</Points>", "</Points></DataArray>"),
        ),
        ("trailing_garbage".into(), {
            let mut b = src.to_vec();
            b.extend_from_slice(b"\n  garbage 1 2 3\n");
            b
        }),
        ("trailing_element".into(), {
            let mut b = src.to_vec();
            b.extend_from_slice(b"<VTKFile type=\"UnstructuredGrid\"/>\n");
            b
        }),
        ("truncated".into(), src[..src.len() * 9 / 10].to_vec()),
    ];
    if appended {
        let n = appended_len(src);
        // The last array's offset moved past the appended data: into the closing tags (which the
        // file's length alone would allow), and far past the end of the file.
        let last_off = {
            let head = &src[..src.windows(13).position(|x| x == b"<AppendedData").unwrap()];
            let s = std::str::from_utf8(head).unwrap();
            let i = s.rfind("offset=\"").unwrap() + 8;
            let j = i + s[i..].find('"').unwrap();
            s[i..j].to_string()
        };
        for (case, off) in [
            ("offset_into_closing_tags", n + 2),
            ("offset_past_file_end", src.len() + 1000),
        ] {
            v.push((
                case.into(),
                replace_last(
                    src,
                    &format!("offset=\"{last_off}\""),
                    &format!("offset=\"{off}\""),
                ),
            ));
        }
        v.push((
            "no_appended_end".into(),
            replace_last(src, "</AppendedData>", ""),
        ));
    }
    v
}

/// `read` of `bytes` (written as `name`) is an error naming the file and a line or byte.
fn assert_refused(dir: &Path, name: &str, bytes: &[u8]) -> IngestError {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    let e = match read(&p, &ReadOptions::default()) {
        Ok(r) => panic!(
            "{name}: accepted ({} clusters, {} elements)",
            r.mesh.clusters.len(),
            r.mesh.elements()
        ),
        Err(e) => e,
    };
    let msg = e.to_string();
    assert!(
        msg.contains(name),
        "{name}: message without the file: {msg}"
    );
    assert!(
        msg.contains("line ") || msg.contains("byte "),
        "{name}: message without a line or byte offset: {msg}"
    );
    e
}

#[test]
fn malformed_vtu_is_refused_with_file_and_place() {
    let dir = tempfile::tempdir().unwrap();
    let sources: Vec<(&str, Vec<u8>, bool)> = vec![
        ("ascii", ASCII.as_bytes().to_vec(), false),
        ("raw", written(dir.path(), false), true),
        ("zlib", written(dir.path(), true), true),
    ];
    for (enc, src, appended) in sources {
        // the sources themselves are valid
        let p = dir.path().join(format!("ok-{enc}.vtu"));
        std::fs::write(&p, &src).unwrap();
        let r = read(&p, &ReadOptions::default()).unwrap();
        assert!(r.mesh.elements() >= 1, "{enc}");
        for (case, bytes) in vtu_cases(&src, appended) {
            let name = format!("m-{enc}-{case}.vtu");
            let e = assert_refused(dir.path(), &name, &bytes);
            // structural cases are XML errors with a line; the offset cases name the array
            if case.starts_with("offset_") {
                assert!(matches!(e, IngestError::Array { .. }), "{name}: {e}");
                assert!(e.to_string().contains("past the end"), "{name}: {e}");
            } else if case != "truncated" || appended {
                assert!(matches!(e, IngestError::Xml { .. }), "{name}: {e}");
            }
        }
    }
}

/// The same damage done to every real `.vtu` of the reader fixtures (VTK, meshio and
/// ParaView-written files in `tests/data`; every encoding they hold).
#[test]
fn damaged_real_files_are_refused() {
    let data = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/data");
    let dir = tempfile::tempdir().unwrap();
    let mut n = 0;
    let mut names: Vec<PathBuf> = std::fs::read_dir(&data)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "vtu"))
        .collect();
    names.sort();
    for p in names {
        let src = std::fs::read(&p).unwrap();
        if read(&p, &ReadOptions::default()).is_err() {
            continue; // fixtures that are meant to be refused
        }
        let appended = src.windows(13).any(|w| w == b"<AppendedData");
        let stem = p.file_stem().unwrap().to_string_lossy().into_owned();
        for (case, bytes) in vtu_cases(&src, appended) {
            assert_refused(dir.path(), &format!("{stem}-{case}.vtu"), &bytes);
            n += 1;
        }
    }
    assert!(n >= 40, "{n} damaged files");
}

#[test]
fn the_reported_case_names_the_unclosed_piece_and_its_line() {
    let dir = tempfile::tempdir().unwrap();
    let src = written(dir.path(), false);
    let bytes = replace_last(&replace_first(&src, "</Piece>", "<Piece"), "</VTKFile>", "");
    let e = assert_refused(dir.path(), "reported.vtu", &bytes);
    let IngestError::Xml { line, .. } = e else {
        panic!("{e}")
    };
    // the writer puts one tag per line: the <Piece> tag is on line 4 (after the declaration,
    // <VTKFile> and <UnstructuredGrid>), counted here from the bytes themselves
    let text = String::from_utf8_lossy(&src);
    let piece_line = text[..text.find("<Piece").unwrap()].matches('\n').count() + 1;
    let msg = e.to_string();
    assert!(
        msg.contains(&format!("<Piece> (line {piece_line})")),
        "{msg}"
    );
    assert!(line >= 1, "{msg}");
}

#[test]
fn malformed_pvtu_and_pvd_indexes_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let mesh = Mesh {
        clusters: vec![two_tets(0), two_tets(1)],
    };
    let index = dir.path().join("ok.pvtu");
    write_pvtu(&index, &mesh, &WriteOptions::default()).unwrap();
    assert_eq!(
        read(&index, &ReadOptions::default())
            .unwrap()
            .mesh
            .clusters
            .len(),
        2
    );
    let src = std::fs::read(&index).unwrap();
    let s = String::from_utf8_lossy(&src).into_owned();
    let piece_tag_end = {
        let i = s.find("<Piece").unwrap();
        i + s[i..].find("/>").unwrap()
    };
    let mut unclosed = src.clone();
    unclosed.splice(piece_tag_end..piece_tag_end + 2, *b">");
    let cases: Vec<(&str, Vec<u8>)> = vec![
        ("no_root_end", replace_last(&src, "</VTKFile>", "")),
        ("trailing_garbage", [src.clone(), b"junk".to_vec()].concat()),
        ("piece_never_closed", unclosed),
    ];
    for (case, bytes) in cases {
        let e = assert_refused(dir.path(), &format!("m-{case}.pvtu"), &bytes);
        assert!(matches!(e, IngestError::Xml { .. }), "{case}: {e}");
    }
    let pvd = "<?xml version=\"1.0\"?>\n<VTKFile type=\"Collection\" version=\"0.1\">\n<Collection>\n<DataSet timestep=\"0\" file=\"ok.pvtu\"/>\n</Collection>\n</VTKFile>\n";
    let pvd_ok = dir.path().join("ok.pvd");
    std::fs::write(&pvd_ok, pvd).unwrap();
    assert_eq!(
        read(&pvd_ok, &ReadOptions::default())
            .unwrap()
            .mesh
            .clusters
            .len(),
        2
    );
    let cases: Vec<(&str, Vec<u8>)> = vec![
        (
            "no_root_end",
            replace_last(pvd.as_bytes(), "</VTKFile>", ""),
        ),
        (
            "collection_never_closed",
            replace_last(pvd.as_bytes(), "</Collection>", ""),
        ),
        ("trailing_garbage", format!("{pvd}<x/>").into_bytes()),
    ];
    for (case, bytes) in cases {
        let e = assert_refused(dir.path(), &format!("m-{case}.pvd"), &bytes);
        assert!(matches!(e, IngestError::Xml { .. }), "{case}: {e}");
    }
}

fn corpus_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/corpus")
}

/// The corpus entries for these cases (small: the two-tet files): `vtu-malformed-<enc>-<case>`.
fn corpus_entries() -> Vec<(String, Vec<u8>)> {
    let dir = tempfile::tempdir().unwrap();
    let mut out = Vec::new();
    for (enc, src, appended) in [
        ("ascii", ASCII.as_bytes().to_vec(), false),
        ("raw", written(dir.path(), false), true),
        ("zlib", written(dir.path(), true), true),
    ] {
        for (case, bytes) in vtu_cases(&src, appended) {
            out.push((format!("vtu-malformed-{enc}-{case}"), bytes));
        }
    }
    out
}

#[test]
fn corpus_holds_the_malformed_cases_and_they_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let entries = corpus_entries();
    let mut n = 0;
    for (name, _) in &entries {
        let p = corpus_dir().join(name);
        let bytes = std::fs::read(&p).unwrap_or_else(|e| {
            panic!(
                "{}: {e}; write the corpus entries with `cargo test -p shellmarch-ingest --test malformed -- --ignored write_corpus`",
                p.display()
            )
        });
        assert_refused(dir.path(), &format!("{name}.vtu"), &bytes);
        n += 1;
    }
    assert!(n >= 30, "{n} corpus entries");
}

/// Writes the `vtu-malformed-*` corpus entries (run once when the cases change).
#[test]
#[ignore]
fn write_corpus() {
    for (name, bytes) in corpus_entries() {
        std::fs::write(corpus_dir().join(name), bytes).unwrap();
    }
}
