//! The memory check before loading: a mesh whose headers announce far more than any machine
//! holds is refused before anything is decoded, with a message naming the estimate's parts;
//! `--no-memory-check` and `mesh.memory_check = false` skip the refusal (the load then fails on
//! the file's real content instead). A mesh that fits renders, with the estimate logged.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn run(args: &[&str], dir: &Path) -> Output {
    Command::new(PathBuf::from(env!("CARGO_BIN_EXE_shellmarch")))
        .args(args)
        .current_dir(dir)
        .output()
        .expect("run shellmarch")
}

/// One tet, but headers announcing 2·10⁹ points and 3·10⁹ cells (≈ 300 GB once loaded).
const HUGE: &str = r#"<?xml version="1.0"?>
<VTKFile type="UnstructuredGrid" version="0.1">
<UnstructuredGrid><Piece NumberOfPoints="2000000000" NumberOfCells="3000000000">
<PointData><DataArray type="Float64" Name="f" format="ascii">0 1 2 3</DataArray></PointData>
<Points><DataArray type="Float64" NumberOfComponents="3" format="ascii">0 0 0 1 0 0 0 1 0 0 0 1</DataArray></Points>
<Cells>
<DataArray type="Int64" Name="connectivity" format="ascii">0 1 2 3</DataArray>
<DataArray type="Int64" Name="offsets" format="ascii">4</DataArray>
<DataArray type="UInt8" Name="types" format="ascii">10</DataArray>
</Cells></Piece></UnstructuredGrid></VTKFile>
"#;

fn scene(dir: &Path, name: &str, extra: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(
        &p,
        format!(
            "[mesh]\npath = \"huge.vtu\"\nfield = \"f\"\n{extra}\n[render]\nbackend = \"cpu\"\n"
        ),
    )
    .unwrap();
    p
}

#[test]
fn refuses_what_cannot_fit_and_the_override_skips_it() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("huge.vtu"), HUGE).unwrap();
    let s = scene(dir.path(), "s.toml", "");
    let o = run(
        &["render", s.to_str().unwrap(), "--report", "r.json"],
        dir.path(),
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(err.contains("needs an estimated"), "{err}");
    for part in [
        "positions",
        "global_ids",
        "elements",
        "preparing one cluster",
    ] {
        assert!(err.contains(part), "the refusal names {part}: {err}");
    }
    assert!(err.contains("--no-memory-check"), "{err}");
    // the override: past the check, the load itself fails on the file's real content
    for (args, sc) in [
        (vec!["--no-memory-check"], s.clone()),
        (
            vec![],
            scene(dir.path(), "off.toml", "memory_check = false"),
        ),
    ] {
        let mut a = vec!["render", sc.to_str().unwrap(), "--report", "r.json"];
        a.extend(args);
        let o = run(&a, dir.path());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success());
        assert!(!err.contains("needs an estimated"), "{err}");
        assert!(err.contains("huge.vtu"), "{err}");
    }
}
