//! The `shellmarch` binary end to end: generated data, scene files, EXR checks, and the same
//! scene under `mpirun -np 1..4` (when the binary is built with `--features mpi`).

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

fn exr(path: &Path) -> std::collections::BTreeMap<String, Vec<f32>> {
    shellmarch_render::output::read_exr_channels(path)
        .unwrap()
        .channels
}

/// A small interleaved lander (rays re-enter clusters) with 4 clusters, shared by the tests.
fn lander(dir: &Path, partition: &str) -> PathBuf {
    let out = dir.join(format!("lander_{partition}.pvtu"));
    ok(
        &[
            "generate",
            "lander",
            "--elements",
            "8000",
            "--clusters",
            "4",
            "--partition",
            partition,
            "--seed",
            "5",
            "-o",
            out.to_str().unwrap(),
        ],
        dir,
    );
    out
}

const TF_SOFT: &str = "points = [[0.0, 0.1, 0.2, 0.9, 0.05], [0.5, 0.9, 0.9, 0.9, 0.2], [1.0, 0.8, 0.05, 0.02, 0.9]]\nunit_distance = 2.0";
/// Opaque and strongly coloured: the order of fragments matters (for the icet comparison).
const TF_OPAQUE: &str = "points = [[0.0, 1.0, 0.0, 0.0, 0.7], [0.5, 0.0, 1.0, 0.0, 0.7], [1.0, 0.0, 0.0, 1.0, 0.7]]\nunit_distance = 0.3";

fn write_scene(dir: &Path, name: &str, mesh: &Path, render: &str) -> PathBuf {
    write_scene_tf(dir, name, mesh, render, TF_SOFT)
}

fn write_scene_tf(dir: &Path, name: &str, mesh: &Path, render: &str, tf: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(
        &p,
        format!(
            "[mesh]\npath = \"{}\"\nfield = \"pressure\"\n[camera]\neye = [18.0, -22.0, 9.0]\ntarget = [2.0, 0.0, 0.0]\nwidth = 64\nheight = 48\n[transfer_function]\n{tf}\n[render]\n{render}\n",
            mesh.display()
        ),
    )
    .unwrap();
    p
}

#[test]
fn mesh_info_json_has_the_stable_keys() {
    let dir = tempfile::tempdir().unwrap();
    let m = lander(dir.path(), "graph");
    let out = ok(&["mesh", "info", m.to_str().unwrap(), "--json"], dir.path());
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    for k in [
        "points",
        "cells",
        "clusters",
        "bounds",
        "fields",
        "validation",
    ] {
        assert!(v.get(k).is_some(), "missing key {k}");
    }
    assert_eq!(v["clusters"], 4);
    for t in ["tetra", "pyramid", "wedge", "hexahedron"] {
        assert!(v["cells"][t].as_u64().unwrap() > 0, "{t}");
    }
    for k in ["inverted", "degenerate", "nonfinite", "skipped_cells"] {
        assert_eq!(v["validation"][k], 0, "{k}");
    }
    assert_eq!(v["bounds"].as_array().unwrap().len(), 6);
    assert!(v["fields"]["pressure"].as_array().is_some());
}

#[test]
fn render_writes_exr_png_and_report() {
    let dir = tempfile::tempdir().unwrap();
    let m = lander(dir.path(), "graph");
    let s = write_scene(dir.path(), "s.toml", &m, "");
    ok(
        &[
            "render",
            s.to_str().unwrap(),
            "-o",
            "o.exr",
            "--png",
            "o.png",
            "--report",
            "r.json",
        ],
        dir.path(),
    );
    let ch = exr(&dir.path().join("o.exr"));
    for c in ["R", "G", "B", "A", "Z", "fragments", "steps"] {
        assert_eq!(ch[c].len(), 64 * 48, "channel {c}");
    }
    let lit = ch["A"].iter().filter(|&&a| a > 0.0).count();
    assert!(lit > 200, "the lander is visible ({lit} pixels)");
    // Premultiplied: colour never exceeds opacity × the brightest transfer-function colour.
    for i in 0..ch["A"].len() {
        assert!(ch["R"][i] <= ch["A"][i] * 0.9 + 1e-6);
        assert_eq!(
            ch["A"][i] > 0.0,
            ch["Z"][i].is_finite(),
            "depth where and only where something was hit"
        );
    }
    let img = image::open(dir.path().join("o.png")).unwrap();
    assert_eq!((img.width(), img.height()), (64, 48));
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("r.json")).unwrap()).unwrap();
    assert_eq!(r["backend"], "cpu");
    assert!(r["per_rank"][0]["elements"].as_u64().unwrap() > 7000);
    // The documented frame counters (docs/cli.md) are all there; the CPU path's traversal
    // reports nothing lost of its own, and the top-level lost count is the ranks' sum.
    let f = &r["per_rank"][0]["frame"];
    for k in [
        "segments",
        "element_steps",
        "lost_segments",
        "recovered_segments",
        "nudges",
        "traversal_lost_segments",
        "traversal_s",
        "marching_s",
    ] {
        assert!(f[k].is_number(), "per_rank[0].frame.{k} missing: {f}");
    }
    assert!(f["segments"].as_u64().unwrap() > 200);
    assert_eq!(f["traversal_lost_segments"], 0);
    assert_eq!(r["lost_segments"], f["lost_segments"]);
}

#[test]
fn bad_scene_files_name_the_key_and_leave_no_output() {
    let dir = tempfile::tempdir().unwrap();
    let m = lander(dir.path(), "graph");
    let mp = m.display().to_string();
    let cases: Vec<(String, &str)> = vec![
        ("[mesh]\nfield = \"pressure\"\n".into(), "path"),
        (format!("[mesh]\npath = \"{mp}\"\n"), "field"),
        (format!("[mesh]\npath = \"{mp}\"\nfield = \"pressure\"\nbogus = 1\n"), "bogus"),
        (format!("[mesh]\npath = \"{mp}\"\nfield = \"pressure\"\n[render]\nstep = \"x\"\n"), "step"),
        ("[mesh]\npath = \"/nonexistent/mesh.pvtu\"\nfield = \"pressure\"\n".into(), "/nonexistent/mesh.pvtu"),
        (format!("[mesh]\npath = \"{mp}\"\nfield = \"no_such_field\"\n"), "no_such_field"),
        (format!("[mesh]\npath = \"{mp}\"\nfield = \"pressure\"\n[camera]\neye = [1,2,3]\ntarget = [1,2,3]\n"), "camera.target"),
    ];
    for (k, (text, key)) in cases.iter().enumerate() {
        let s = dir.path().join(format!("bad{k}.toml"));
        std::fs::write(&s, text).unwrap();
        let out = format!("bad{k}.exr");
        let o = run(
            &[
                "render",
                s.to_str().unwrap(),
                "-o",
                &out,
                "--png",
                &format!("bad{k}.png"),
            ],
            dir.path(),
        );
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "case {k} should fail");
        assert!(
            err.contains(key),
            "case {k}: message should name `{key}`:\n{err}"
        );
        assert!(!err.contains("panicked"), "case {k} panicked:\n{err}");
        let leftovers: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| {
                e.file_name()
                    .to_string_lossy()
                    .starts_with(&format!("bad{k}."))
            })
            .filter(|e| !e.file_name().to_string_lossy().ends_with(".toml"))
            .collect();
        assert!(leftovers.is_empty(), "case {k} left {leftovers:?}");
    }
}

fn mpirun() -> Option<PathBuf> {
    let found = std::env::var_os("PATH").and_then(|p| {
        std::env::split_paths(&p)
            .map(|d| d.join("mpirun"))
            .find(|p| p.exists())
    });
    if found.is_none() {
        let why = "mpirun not found";
        if std::env::var("SHELLMARCH_REQUIRE_MPI").as_deref() == Ok("1") {
            panic!("{why} and SHELLMARCH_REQUIRE_MPI=1");
        }
        eprintln!("SKIP mpi tests: {why}");
    }
    found
}

fn built_with_mpi() -> bool {
    let o = Command::new(bin()).arg("--version").output().unwrap();
    let _ = o;
    cfg!(feature = "mpi")
}

fn mpi_render(np: usize, scene: &Path, out: &str, dir: &Path) -> serde_json::Value {
    let mpirun = mpirun().unwrap();
    let o = Command::new(mpirun)
        .args(["--oversubscribe", "-np", &np.to_string()])
        .arg(bin())
        .args([
            "render",
            scene.to_str().unwrap(),
            "-o",
            out,
            "--report",
            &format!("{out}.json"),
        ])
        .env("OMPI_ALLOW_RUN_AS_ROOT", "1")
        .env("OMPI_ALLOW_RUN_AS_ROOT_CONFIRM", "1")
        .env("OMPI_MCA_mpi_yield_when_idle", "1")
        .env("OMPI_MCA_btl", "self,vader")
        .env("RAYON_NUM_THREADS", "1")
        .current_dir(dir)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "mpirun -np {np} failed:\n{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_str(&std::fs::read_to_string(dir.join(format!("{out}.json"))).unwrap())
        .unwrap()
}

#[test]
fn one_rank_and_n_ranks_are_bitwise_identical_and_icet_is_not() {
    if !built_with_mpi() {
        let why = "the binary was built without the `mpi` feature";
        if std::env::var("SHELLMARCH_REQUIRE_MPI").as_deref() == Ok("1") {
            panic!("{why} and SHELLMARCH_REQUIRE_MPI=1");
        }
        eprintln!("SKIP mpi tests: {why}");
        return;
    }
    if mpirun().is_none() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let m = lander(dir.path(), "interleaved");
    let deep = write_scene(
        dir.path(),
        "deep.toml",
        &m,
        "fragments = \"all\"\ncompositor = \"deep\"",
    );
    let icet = write_scene(
        dir.path(),
        "icet.toml",
        &m,
        "fragments = \"all\"\ncompositor = \"icet\"",
    );
    // Reference: the plain single-process run.
    ok(
        &["render", deep.to_str().unwrap(), "-o", "ref.exr"],
        dir.path(),
    );
    let reference = exr(&dir.path().join("ref.exr"));
    let total_elements: u64 = {
        let v: serde_json::Value = serde_json::from_str(&ok(
            &["mesh", "info", m.to_str().unwrap(), "--json"],
            dir.path(),
        ))
        .unwrap();
        ["tetra", "pyramid", "wedge", "hexahedron"]
            .iter()
            .map(|t| v["cells"][t].as_u64().unwrap())
            .sum()
    };
    for np in 1..=4 {
        let out = format!("np{np}.exr");
        let rep = mpi_render(np, &deep, &out, dir.path());
        let img = exr(&dir.path().join(&out));
        for c in ["R", "G", "B", "A", "Z", "fragments"] {
            let same = reference[c]
                .iter()
                .zip(&img[c])
                .all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(
                same,
                "np {np}: channel {c} differs from the 1-process image"
            );
        }
        // Elements loaded per rank: disjoint clusters that sum to the mesh.
        let ranks = rep["per_rank"].as_array().unwrap();
        assert_eq!(ranks.len(), np);
        let mut seen = std::collections::BTreeSet::new();
        let mut sum = 0;
        for r in ranks {
            for c in r["clusters"].as_array().unwrap() {
                assert!(seen.insert(c.as_u64().unwrap()), "cluster {c} on two ranks");
            }
            sum += r["elements"].as_u64().unwrap();
        }
        assert_eq!(
            sum, total_elements,
            "np {np}: elements per rank sum to the mesh"
        );
    }
    // IceT-style compositing is wrong where clusters interleave along rays.
    mpi_render(4, &icet, "icet.exr", dir.path());
    let ic = exr(&dir.path().join("icet.exr"));
    let differ = reference["R"]
        .iter()
        .zip(&ic["R"])
        .filter(|(a, b)| (*a - *b).abs() > 1e-3)
        .count();
    assert!(
        differ > 50,
        "icet should differ from deep on an interleaved partition ({differ} pixels)"
    );
    // And by how much, against the graph partition of the same mesh (paper Fig. 11): on graph
    // clusters a ray re-enters a cluster rarely, so icet is closer to right. Measured on the dev
    // box (64x48, 8000 elements, opaque colourful transfer function): graph 25.0 dB, interleaved
    // 22.2 dB; asserted: interleaved < 30 dB and at least 1 dB below graph.
    let ideep = write_scene_tf(
        dir.path(),
        "ideep.toml",
        &m,
        "compositor = \"deep\"",
        TF_OPAQUE,
    );
    let iicet = write_scene_tf(
        dir.path(),
        "iicet.toml",
        &m,
        "compositor = \"icet\"",
        TF_OPAQUE,
    );
    mpi_render(4, &ideep, "ideep.exr", dir.path());
    mpi_render(4, &iicet, "iicet.exr", dir.path());
    let psnr_interleaved = psnr(
        &exr(&dir.path().join("ideep.exr")),
        &exr(&dir.path().join("iicet.exr")),
    );
    let g = lander(dir.path(), "graph");
    let gdeep = write_scene_tf(
        dir.path(),
        "gdeep.toml",
        &g,
        "compositor = \"deep\"",
        TF_OPAQUE,
    );
    let gicet = write_scene_tf(
        dir.path(),
        "gicet.toml",
        &g,
        "compositor = \"icet\"",
        TF_OPAQUE,
    );
    mpi_render(4, &gdeep, "gdeep.exr", dir.path());
    mpi_render(4, &gicet, "gicet.exr", dir.path());
    let psnr_graph = psnr(
        &exr(&dir.path().join("gdeep.exr")),
        &exr(&dir.path().join("gicet.exr")),
    );
    eprintln!("icet vs deep, 4 ranks: graph partition {psnr_graph:.1} dB, interleaved {psnr_interleaved:.1} dB");
    assert!(
        psnr_interleaved < 30.0,
        "icet on the interleaved partition is visibly wrong: {psnr_interleaved:.1} dB"
    );
    assert!(
        psnr_graph > psnr_interleaved + 1.0,
        "graph {psnr_graph:.1} dB vs interleaved {psnr_interleaved:.1} dB"
    );
}

/// PSNR of premultiplied RGB (clamped to [0, 1]) between two EXR channel sets.
fn psnr(
    a: &std::collections::BTreeMap<String, Vec<f32>>,
    b: &std::collections::BTreeMap<String, Vec<f32>>,
) -> f64 {
    let mut se = 0.0f64;
    let mut n = 0usize;
    for c in ["R", "G", "B"] {
        for (x, y) in a[c].iter().zip(&b[c]) {
            se += ((x.clamp(0.0, 1.0) - y.clamp(0.0, 1.0)) as f64).powi(2);
            n += 1;
        }
    }
    if se == 0.0 {
        f64::INFINITY
    } else {
        10.0 * ((n as f64) / se).log10()
    }
}

#[test]
fn convert_ugrid_to_pvtu_keeps_the_reference_counts() {
    // tests/data/hybrid.lb8.ugrid, written by meshio: counts from tests/data/expected.json.
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/data/hybrid.lb8.ugrid");
    let dir = tempfile::tempdir().unwrap();
    ok(&["convert", data.to_str().unwrap(), "h.pvtu"], dir.path());
    let v: serde_json::Value =
        serde_json::from_str(&ok(&["mesh", "info", "h.pvtu", "--json"], dir.path())).unwrap();
    assert_eq!(v["points"], 661);
    assert_eq!(v["cells"]["tetra"], 984);
    assert_eq!(v["cells"]["pyramid"], 25);
    assert_eq!(v["cells"]["wedge"], 261);
    assert_eq!(v["cells"]["hexahedron"], 125);
    assert_eq!(v["validation"]["inverted"], 0);
    ok(
        &["convert", "h.pvtu", "h4.pvtu", "--repartition", "4"],
        dir.path(),
    );
    let v: serde_json::Value =
        serde_json::from_str(&ok(&["mesh", "info", "h4.pvtu", "--json"], dir.path())).unwrap();
    assert_eq!(v["clusters"], 4);
    assert_eq!(v["cells"]["tetra"], 984);
}

#[test]
fn a_bad_piece_on_one_rank_aborts_every_rank_with_a_message() {
    if !built_with_mpi() || mpirun().is_none() {
        if std::env::var("SHELLMARCH_REQUIRE_MPI").as_deref() == Ok("1") && !built_with_mpi() {
            panic!("the binary was built without the `mpi` feature and SHELLMARCH_REQUIRE_MPI=1");
        }
        eprintln!(
            "SKIP a_bad_piece_on_one_rank_aborts_every_rank_with_a_message: no MPI build or mpirun"
        );
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let m = lander(dir.path(), "graph");
    // Piece 1 (read by rank 1 of 2) is truncated: only that rank fails while reading.
    let piece = dir.path().join("lander_graph_1.vtu");
    let bytes = std::fs::read(&piece).unwrap();
    std::fs::write(&piece, &bytes[..bytes.len() / 2]).unwrap();
    let s = write_scene(dir.path(), "s.toml", &m, "");
    let t = std::time::Instant::now();
    let o = Command::new(mpirun().unwrap())
        .args(["--oversubscribe", "-np", "2"])
        .arg(bin())
        .args(["render", s.to_str().unwrap(), "-o", "bad.exr"])
        .env("OMPI_ALLOW_RUN_AS_ROOT", "1")
        .env("OMPI_ALLOW_RUN_AS_ROOT_CONFIRM", "1")
        .env("OMPI_MCA_mpi_yield_when_idle", "1")
        .current_dir(dir.path())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "the run must fail");
    assert!(
        err.contains("rank 1") && err.contains("lander_graph_1.vtu"),
        "message names the rank and the file:\n{err}"
    );
    assert!(
        t.elapsed().as_secs() < 60,
        "aborted within seconds, not a hang ({:?})",
        t.elapsed()
    );
    assert!(!dir.path().join("bad.exr").exists(), "no partial output");
}

#[test]
fn binary_exact_mode_constant_opacity_matches_beer_lambert_over_independent_chords() {
    // The unit cube as 48 tets, written and read back through the binary; constant colour and
    // opacity: A = 1 − (1 − a)^(chord / unit_distance) per pixel, chord by the slab method.
    let dir = tempfile::tempdir().unwrap();
    ok(
        &["generate", "unit_cube_tets", "-o", "cube.vtu"],
        dir.path(),
    );
    let (a, unit) = (0.4, 0.7);
    let s = dir.path().join("exact.toml");
    std::fs::write(
        &s,
        format!(
            "[mesh]\npath = \"cube.vtu\"\nfield = \"linear\"\n[camera]\neye = [2.3, -1.6, 1.9]\ntarget = [0.5, 0.5, 0.5]\nwidth = 31\nheight = 27\n[transfer_function]\nrange = [0.0, 1.0]\npoints = [[0.0, 0.5, 0.5, 0.5, {a}], [1.0, 0.5, 0.5, 0.5, {a}]]\nunit_distance = {unit}\n[render]\nmode = \"exact\"\nearly_termination = 1.0\n"
        ),
    )
    .unwrap();
    ok(
        &["render", s.to_str().unwrap(), "-o", "exact.exr"],
        dir.path(),
    );
    let ch = exr(&dir.path().join("exact.exr"));
    let cam = shellmarch_render::camera::Camera {
        eye: [2.3, -1.6, 1.9],
        target: [0.5, 0.5, 0.5],
        up: [0.0, 0.0, 1.0],
        fovy_deg: 35.0,
        width: 31,
        height: 27,
    };
    let g = cam.basis();
    let mut hit = 0;
    for j in 0..27u32 {
        for i in 0..31u32 {
            let d = g.dir(i, j);
            let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
            for k in 0..3 {
                let (p, q) = ((0.0 - cam.eye[k]) / d[k], (1.0 - cam.eye[k]) / d[k]);
                t0 = t0.max(p.min(q));
                t1 = t1.min(p.max(q));
            }
            let chord = (t1 - t0).max(0.0);
            let want = 1.0 - (1.0f64 - a).powf(chord / unit);
            let got = ch["A"][(j * 31 + i) as usize] as f64;
            // f32 output; 2e-6 absolute.
            assert!(
                (got - want).abs() < 2e-6,
                "pixel ({i},{j}): {got} vs {want}"
            );
            hit += (chord > 0.0) as usize;
        }
    }
    assert!(hit > 100, "the cube fills part of the image ({hit})");
}

#[test]
fn a_gmsh_boundary_layer_mesh_renders_by_default_and_strict_refuses_it() {
    // tests/data/boundary_layer/bl_gmsh_small.vtu, written by gmsh 4.15.2 + meshio: 5 pyramids
    // on warped quads are inverted by VTK's centroid-fan volume (counted by the script that made
    // the file, see its README), and tangled as the marcher splits them.
    let data = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/data/boundary_layer/bl_gmsh_small.vtu");
    let dir = tempfile::tempdir().unwrap();
    let v: serde_json::Value = serde_json::from_str(&ok(
        &["mesh", "info", data.to_str().unwrap(), "--json"],
        dir.path(),
    ))
    .unwrap();
    assert_eq!(v["cells"]["pyramid"], 768);
    assert_eq!(v["validation"]["inverted"], 5);
    assert_eq!(v["validation"]["inverted_by_type"]["pyramid"], 5);
    assert_eq!(v["validation"]["mirrored"], 0);
    assert!(
        v["validation"]["tangled_by_type"]["pyramid"]
            .as_u64()
            .unwrap()
            >= 5,
        "{v}"
    );
    std::fs::write(
        dir.path().join("s.toml"),
        format!(
            "[mesh]\npath = {:?}\nfield = \"radius\"\n[camera]\neye = [-14.0, -17.0, 9.0]\ntarget = [1.3, 0.0, 0.0]\nfovy_deg = 9.0\nwidth = 16\nheight = 16\n[render]\nmode = \"path_length\"\nbackend = \"cpu\"\n",
            data.to_str().unwrap()
        ),
    )
    .unwrap();
    ok(&["render", "s.toml", "--report", "r.json"], dir.path());
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("r.json")).unwrap()).unwrap();
    assert!(
        r["per_rank"][0]["validation"]["tangled"].as_u64().unwrap() >= 5,
        "{r}"
    );
    let o = run(
        &["render", "s.toml", "--report", "r2.json", "--strict"],
        dir.path(),
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("5 inverted") && err.contains("pyramid"),
        "{err}"
    );
}
