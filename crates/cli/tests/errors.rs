//! The wording of the common errors of `shellmarch render` and `shellmarch mesh info`, pinned:
//! exit status 1 and one line `error: <message>: <cause>…` on stderr in which every cause
//! appears once (an error whose text already holds its source's is not followed by the source
//! again). Expected lines are written out here by hand, not taken from the code under test.
//! The CLI joins the whole chain as it is (it drops nothing), so a `Display` that repeats its
//! source's text shows up here twice.

use std::path::{Path, PathBuf};
use std::process::Command;

fn bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_shellmarch"))
}

/// Runs `shellmarch args` in `dir`; asserts it fails with status 1 and returns the last line of
/// stderr (the error; log lines come before it).
fn error_line(args: &[&str], dir: &Path) -> String {
    let o = Command::new(bin())
        .args(args)
        .current_dir(dir)
        .env_remove("RUST_LOG")
        .output()
        .expect("run shellmarch");
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "shellmarch {args:?}:\n{stderr}");
    stderr
        .lines()
        .last()
        .unwrap_or_else(|| panic!("shellmarch {args:?}: nothing on stderr"))
        .to_string()
}

/// Asserts that no `: `-separated piece of the error line (a path, a context, a cause) comes
/// twice: what an error whose `Display` holds its source's text, followed by that source in the
/// chain, looks like.
fn assert_each_cause_once(line: &str) {
    let body = line
        .strip_prefix("error: ")
        .unwrap_or_else(|| panic!("not an error line: {line}"));
    let pieces: Vec<&str> = body.split(": ").collect();
    for (k, p) in pieces.iter().enumerate() {
        assert!(
            !pieces[k + 1..].contains(p),
            "'{p}' appears twice in: {line}"
        );
    }
}

/// Asserts that no error in `e`'s chain holds the text of its source (the chain adds it).
fn assert_no_display_repeats_its_source(e: &(dyn std::error::Error + 'static)) {
    let mut cur = Some(e);
    while let Some(err) = cur {
        if let Some(src) = err.source() {
            let (outer, inner) = (err.to_string(), src.to_string());
            assert!(
                !outer.contains(&inner),
                "'{outer}' already holds its source's text '{inner}'"
            );
        }
        cur = err.source();
    }
}

/// One tet with a point field `p`, as VTU.
const TET_VTU: &str = r#"<?xml version="1.0"?>
<VTKFile type="UnstructuredGrid" version="1.0" byte_order="LittleEndian">
  <UnstructuredGrid>
    <Piece NumberOfPoints="4" NumberOfCells="1">
      <PointData>
        <DataArray type="Float64" Name="p" format="ascii">0 1 2 3</DataArray>
      </PointData>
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

fn tmp() -> tempfile::TempDir {
    tempfile::tempdir().expect("temp dir")
}

/// The error line of `shellmarch render` on a CPU scene in `dir` reading `mesh` (relative to
/// the scene) and its field `field`.
fn render_error(dir: &Path, mesh: &str, field: &str) -> String {
    let scene = dir.join("scene.toml");
    std::fs::write(
        &scene,
        format!("[mesh]\npath = \"{mesh}\"\nfield = \"{field}\"\n[render]\nbackend = \"cpu\"\n"),
    )
    .unwrap();
    error_line(&["render", scene.to_str().unwrap(), "-o", "out.exr"], dir)
}

#[test]
fn a_missing_scene_file_is_named_once_with_its_cause() {
    let dir = tmp();
    let scene = dir.path().join("nope.toml");
    let line = error_line(
        &["render", scene.to_str().unwrap(), "-o", "out.exr"],
        dir.path(),
    );
    assert_eq!(
        line,
        format!(
            "error: {}: cannot read scene file: No such file or directory (os error 2)",
            scene.display()
        )
    );
}

#[test]
fn a_missing_field_is_named_once_with_the_fields_there_are() {
    let dir = tmp();
    let mesh = dir.path().join("tet.vtu");
    std::fs::write(&mesh, TET_VTU).unwrap();
    let line = render_error(dir.path(), "tet.vtu", "nope");
    assert_eq!(
        line,
        format!(
            "error: reading the mesh: {}: no field named 'nope'; available: [p]",
            mesh.display()
        )
    );
}

#[test]
fn a_mesh_file_that_is_not_a_mesh_is_named_once_with_the_place() {
    let dir = tmp();
    let mesh = dir.path().join("bad.vtu");
    std::fs::write(&mesh, "garbage\n").unwrap();
    let want = format!(
        "error: {}: XML error at line 1 (byte 0): text before the root element",
        mesh.display()
    );
    // Read by `mesh info` and by `render` (which says at which stage): the same cause, once.
    let info = error_line(&["mesh", "info", mesh.to_str().unwrap()], dir.path());
    assert_eq!(info, want);
    assert_eq!(
        render_error(dir.path(), "bad.vtu", "p"),
        want.replacen("error: ", "error: reading the mesh: ", 1)
    );
}

#[test]
fn a_missing_mesh_file_is_named_once_with_its_cause() {
    let dir = tmp();
    let line = render_error(dir.path(), "missing.vtu", "p");
    assert_eq!(
        line,
        format!(
            "error: reading the mesh: {}: I/O error: No such file or directory (os error 2)",
            dir.path().join("missing.vtu").display()
        )
    );
}

#[test]
fn no_cause_appears_twice_in_the_error_line() {
    let dir = tmp();
    std::fs::write(dir.path().join("tet.vtu"), TET_VTU).unwrap();
    // A malformed mesh: the points array holds 2 values for 4 points.
    std::fs::write(
        dir.path().join("short.vtu"),
        TET_VTU.replace("0 0 0 1 0 0 0 1 0 0 0 1", "0 0"),
    )
    .unwrap();
    std::fs::write(dir.path().join("garbage.vtu"), "garbage\n").unwrap();
    let missing_scene = dir.path().join("nope.toml");
    let lines = [
        error_line(
            &["render", missing_scene.to_str().unwrap(), "-o", "out.exr"],
            dir.path(),
        ),
        render_error(dir.path(), "missing.vtu", "p"),
        render_error(dir.path(), "tet.vtu", "nope"),
        render_error(dir.path(), "short.vtu", "p"),
        render_error(dir.path(), "garbage.vtu", "p"),
    ];
    for line in &lines {
        assert_each_cause_once(line);
    }
    // The malformed mesh is refused as such, naming the file.
    assert!(
        lines[3].starts_with("error: reading the mesh: ") && lines[3].contains("short.vtu"),
        "{}",
        lines[3]
    );
}

#[test]
fn library_errors_do_not_repeat_their_source() {
    let dir = tmp();
    let missing = dir.path().join("missing");
    let scene = shellmarch_render::scene::Scene::load(&missing.with_extension("toml"))
        .expect_err("no scene file");
    assert!(std::error::Error::source(&scene).is_some(), "{scene}");
    assert_no_display_repeats_its_source(&scene);
    let Err(mesh) = shellmarch_ingest::read(
        &missing.with_extension("vtu"),
        &shellmarch_ingest::ReadOptions::default(),
    ) else {
        panic!("no mesh file, yet it was read");
    };
    assert!(std::error::Error::source(&mesh).is_some(), "{mesh}");
    assert_no_display_repeats_its_source(&mesh);
    let dump =
        shellmarch_composite::load(missing.with_extension("dump")).expect_err("no dump file");
    assert!(std::error::Error::source(&dump).is_some(), "{dump}");
    assert_no_display_repeats_its_source(&dump);
}
