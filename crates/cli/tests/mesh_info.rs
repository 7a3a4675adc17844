//! `shellmarch mesh info --topology [--json]` against an independent count of the shell (faces
//! seen once, by a hash map over every element face) and against a render report of the same
//! mesh; malformed files give a non-zero exit naming the file.

use serde_json::Value;
use shellmarch_mesh::ElemType;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_shellmarch"))
}

fn run(args: &[&str], dir: &Path) -> Output {
    Command::new(bin())
        .args(args)
        .current_dir(dir)
        .output()
        .expect("run shellmarch")
}

fn ok(args: &[&str], dir: &Path) -> String {
    let o = run(args, dir);
    assert!(
        o.status.success(),
        "shellmarch {args:?} failed:\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn lander(dir: &Path) -> PathBuf {
    let out = dir.join("lander.pvtu");
    ok(
        &[
            "generate",
            "lander",
            "--elements",
            "6000",
            "--clusters",
            "3",
            "--seed",
            "3",
            "-o",
            out.to_str().unwrap(),
        ],
        dir,
    );
    out
}

/// (triangle faces, quad faces) seen exactly once among the cluster's element faces.
fn faces_seen_once(c: &shellmarch_mesh::Cluster) -> (u64, u64) {
    let mut seen: HashMap<Vec<u32>, u32> = HashMap::new();
    for t in ElemType::ALL {
        for i in 0..c.elements.count(t) {
            let v = c.elements.vertices(t, i);
            for f in t.faces() {
                let mut k: Vec<u32> = f.iter().map(|&l| v[l as usize]).collect();
                k.sort_unstable();
                *seen.entry(k).or_default() += 1;
            }
        }
    }
    let mut n = (0, 0);
    for (k, count) in seen {
        if count == 1 {
            if k.len() == 3 {
                n.0 += 1;
            } else {
                n.1 += 1;
            }
        }
    }
    n
}

#[test]
fn topology_json_matches_faces_seen_once_and_the_render_report() {
    let dir = tempfile::tempdir().unwrap();
    let m = lander(dir.path());
    let out = ok(
        &["mesh", "info", m.to_str().unwrap(), "--topology", "--json"],
        dir.path(),
    );
    let v: Value = serde_json::from_str(&out).unwrap();
    let t = &v["topology"];
    for k in ["triangles", "quads"] {
        assert!(t["shell"][k].is_u64(), "topology.shell.{k}");
    }
    for k in [
        "elements_compact",
        "elements_naive",
        "connectivity",
        "shell",
    ] {
        assert!(t["bytes"][k].is_u64(), "topology.bytes.{k}");
        assert_eq!(
            v["bytes"][k], t["bytes"][k],
            "bytes.{k} mirrors topology.bytes.{k}"
        );
    }
    assert!(t["build_s"].as_f64().unwrap() >= 0.0);
    let detail = v["clusters_detail"].as_array().unwrap();
    assert_eq!(detail.len(), 3);

    // independent count, cluster by cluster, from the mesh as the reader gives it
    let mesh = shellmarch_ingest::read(&m, &Default::default())
        .unwrap()
        .mesh;
    let (mut tris, mut quads) = (0, 0);
    for c in &mesh.clusters {
        let d = detail
            .iter()
            .find(|d| d["id"] == c.id)
            .unwrap_or_else(|| panic!("cluster {} in clusters_detail", c.id));
        let (nt, nq) = faces_seen_once(c);
        assert_eq!(d["shell"]["triangles"], nt, "cluster {} triangles", c.id);
        assert_eq!(d["shell"]["quads"], nq, "cluster {} quads", c.id);
        assert_eq!(d["elements"], c.elements.total() as u64);
        // naive elements: 4 bytes per vertex id of every element
        let naive: usize = ElemType::ALL
            .iter()
            .map(|&t| c.elements.count(t) * t.num_vertices() * 4)
            .sum();
        assert_eq!(d["bytes"]["elements_naive"], naive as u64);
        tris += nt;
        quads += nq;
    }
    assert!(
        tris > 0 && quads > 0,
        "the lander has both kinds of shell faces"
    );
    assert_eq!(t["shell"]["triangles"], tris);
    assert_eq!(t["shell"]["quads"], quads);
    assert_eq!(t["shell"]["triangles_split"], tris + 2 * quads);

    // the render of the same mesh reports the same shell and bytes
    let scene = dir.path().join("s.toml");
    std::fs::write(
        &scene,
        "[mesh]\npath = \"lander.pvtu\"\nfield = \"pressure\"\n[camera]\neye = [18.0, -22.0, 9.0]\ntarget = [2.0, 0.0, 0.0]\nwidth = 16\nheight = 12\n[render]\nbackend = \"cpu\"\n",
    )
    .unwrap();
    ok(
        &["render", scene.to_str().unwrap(), "--report", "r.json"],
        dir.path(),
    );
    let r: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("r.json")).unwrap()).unwrap();
    let ranks = r["per_rank"].as_array().unwrap();
    let sum = |f: &dyn Fn(&Value) -> u64| ranks.iter().map(f).sum::<u64>();
    assert_eq!(
        sum(&|p| p["shell_triangles"].as_u64().unwrap()),
        t["shell"]["triangles_split"].as_u64().unwrap()
    );
    for (report, info) in [
        ("elements_compacted", "elements_compact"),
        ("connectivity", "connectivity"),
        ("shell", "shell"),
    ] {
        assert_eq!(
            sum(&|p| p["bytes"][report].as_u64().unwrap()),
            t["bytes"][info].as_u64().unwrap(),
            "report bytes.{report} vs mesh info topology.bytes.{info}"
        );
    }

    // the text form prints the table
    let text = ok(
        &["mesh", "info", m.to_str().unwrap(), "--topology"],
        dir.path(),
    );
    assert!(text.contains("shell quads"), "{text}");
}

#[test]
fn topology_of_other_formats_matches_faces_seen_once() {
    let dir = tempfile::tempdir().unwrap();
    let m = lander(dir.path());
    for out in ["lander.lb8.ugrid", "one.vtu"] {
        let o = dir.path().join(out);
        let mut args = vec!["convert", m.to_str().unwrap(), o.to_str().unwrap()];
        if out.ends_with(".vtu") {
            args.extend(["--repartition", "1"]);
        }
        ok(&args, dir.path());
        let v: Value = serde_json::from_str(&ok(
            &["mesh", "info", o.to_str().unwrap(), "--topology", "--json"],
            dir.path(),
        ))
        .unwrap();
        let mesh = shellmarch_ingest::read(&o, &Default::default())
            .unwrap()
            .mesh;
        let detail = v["clusters_detail"].as_array().unwrap();
        assert_eq!(detail.len(), mesh.clusters.len(), "{out}");
        for (c, d) in mesh.clusters.iter().zip(detail) {
            let (nt, nq) = faces_seen_once(c);
            assert_eq!(d["shell"]["triangles"], nt, "{out}");
            assert_eq!(d["shell"]["quads"], nq, "{out}");
        }
    }
}

#[test]
fn malformed_file_exits_non_zero_naming_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let m = lander(dir.path());
    // the reported damage: one </Piece> replaced by <Piece, the closing </VTKFile> dropped
    let piece = dir.path().join("lander_0.vtu");
    let piece = if piece.exists() {
        piece
    } else {
        // whatever the writer names its first piece: the first Source of the index
        let idx = std::fs::read_to_string(&m).unwrap();
        let i = idx.find("Source=\"").unwrap() + 8;
        let j = i + idx[i..].find('"').unwrap();
        dir.path().join(&idx[i..j])
    };
    let text = std::fs::read(&piece).unwrap();
    let s = String::from_utf8_lossy(&text);
    let i = s.find("</Piece>").unwrap();
    let mut bad = text[..i].to_vec();
    bad.extend_from_slice(b"<Piece");
    bad.extend_from_slice(&text[i + 8..]);
    let e = bad.windows(10).rposition(|w| w == b"</VTKFile>").unwrap();
    bad.drain(e..e + 10);
    let damaged = dir.path().join("damaged.vtu");
    std::fs::write(&damaged, &bad).unwrap();
    let o = run(&["mesh", "info", damaged.to_str().unwrap()], dir.path());
    assert!(!o.status.success(), "a damaged file must be refused");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("damaged.vtu"), "{err}");
    assert!(err.contains("line "), "{err}");
    // through the index too
    std::fs::write(&piece, &bad).unwrap();
    let o = run(&["mesh", "info", m.to_str().unwrap(), "--json"], dir.path());
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(piece.file_name().unwrap().to_str().unwrap()),
        "{err}"
    );
}
