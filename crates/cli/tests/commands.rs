//! The `shellmarch` binary's commands and options that `cli.rs` does not cover: `demo`,
//! `--heatmap`, `--frames/--orbit`, `--clusters-by` (mesh info, convert, render), `generate
//! <hard case>`, `render.fragments = { max, overflow }` on the CPU and Vulkan backends, atomic
//! output, the Vulkan backend under `mpirun` and a rank failing mid-render.
//!
//! GPU cases print `SKIP` without a Vulkan device (a failure with `SHELLMARCH_REQUIRE_GPU=1`);
//! MPI cases print `SKIP` without `mpirun` or the `mpi` feature (a failure with
//! `SHELLMARCH_REQUIRE_MPI=1`).

use std::collections::BTreeMap;
use std::os::unix::process::CommandExt as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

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

fn ok(args: &[&str], dir: &Path) -> Output {
    let o = run(args, dir);
    assert!(
        o.status.success(),
        "shellmarch {args:?} failed:\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn exr(path: &Path) -> BTreeMap<String, Vec<f32>> {
    shellmarch_render::output::read_exr_channels(path)
        .unwrap()
        .channels
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/data")
        .join(name)
}

/// The interleaved lander of cli.rs (rays re-enter clusters: many fragments per pixel).
fn lander(dir: &Path) -> PathBuf {
    let out = dir.join("lander.pvtu");
    ok(
        &[
            "generate",
            "lander",
            "--elements",
            "8000",
            "--clusters",
            "4",
            "--partition",
            "interleaved",
            "--seed",
            "5",
            "-o",
            out.to_str().unwrap(),
        ],
        dir,
    );
    out
}

const TF: &str = "[transfer_function]\npoints = [[0.0, 0.1, 0.2, 0.9, 0.05], [0.5, 0.9, 0.9, 0.9, 0.2], [1.0, 0.8, 0.05, 0.02, 0.9]]\nunit_distance = 2.0\n";

fn scene(dir: &Path, name: &str, mesh: &Path, eye: [f64; 3], render: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(
        &p,
        format!(
            "[mesh]\npath = \"{}\"\nfield = \"pressure\"\n[camera]\neye = {eye:?}\ntarget = [2.0, 0.0, 0.0]\nup = [0.0, 0.0, 1.0]\nwidth = 64\nheight = 48\n{TF}[render]\n{render}\n",
            mesh.display()
        ),
    )
    .unwrap();
    p
}

const EYE: [f64; 3] = [18.0, -22.0, 9.0];

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// Whether a Vulkan device exists for the renderer; otherwise a SKIP line (a failure with
/// `SHELLMARCH_REQUIRE_GPU=1`).
fn vulkan(test: &str) -> bool {
    match shellmarch_render::gpu_frame::open_device(true, &shellmarch_testkit::device_options()) {
        Ok(_) => true,
        Err(e) => {
            shellmarch_testkit::skip_no_device(test, &e.to_string());
            false
        }
    }
}

fn require_mpi() -> bool {
    std::env::var("SHELLMARCH_REQUIRE_MPI").as_deref() == Ok("1")
}

/// `mpirun`, when the binary has the `mpi` feature and mpirun is on PATH; else a SKIP line (a
/// failure with `SHELLMARCH_REQUIRE_MPI=1`).
fn mpirun(test: &str) -> Option<PathBuf> {
    let why = if !cfg!(feature = "mpi") {
        "the binary was built without the `mpi` feature"
    } else if let Some(p) = std::env::var_os("PATH").and_then(|p| {
        std::env::split_paths(&p)
            .map(|d| d.join("mpirun"))
            .find(|p| p.exists())
    }) {
        return Some(p);
    } else {
        "mpirun not found"
    };
    assert!(!require_mpi(), "{test}: {why} and SHELLMARCH_REQUIRE_MPI=1");
    shellmarch_testkit::note(&format!("SKIP {test}: {why}"));
    None
}

fn mpi_command(mpirun: &Path, np: usize, dir: &Path) -> Command {
    let mut c = Command::new(mpirun);
    c.args(["--oversubscribe", "-np", &np.to_string()])
        .env("OMPI_ALLOW_RUN_AS_ROOT", "1")
        .env("OMPI_ALLOW_RUN_AS_ROOT_CONFIRM", "1")
        .env("OMPI_MCA_mpi_yield_when_idle", "1")
        .env("OMPI_MCA_btl", "self,vader")
        .env("RAYON_NUM_THREADS", "1")
        .current_dir(dir);
    c
}

#[test]
fn demo_writes_a_png_and_an_exr_that_show_the_lander() {
    let dir = tempfile::tempdir().unwrap();
    let o = ok(
        &[
            "demo",
            "--elements",
            "20000",
            "--size",
            "64",
            "--cache",
            "cache",
            "-o",
            "d.png",
        ],
        dir.path(),
    );
    let err = String::from_utf8_lossy(&o.stderr);
    // The summary line: "... lost segments N".
    let lost: u64 = err
        .split("lost segments ")
        .nth(1)
        .and_then(|s| s.split_whitespace().next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no lost-segment count in the demo's summary:\n{err}"));
    assert_eq!(lost, 0, "{err}");
    let png = image::open(dir.path().join("d.png")).unwrap().to_rgb8();
    assert_eq!(png.dimensions(), (64, 64));
    let ch = exr(&dir.path().join("d.exr"));
    let a = &ch["A"];
    assert_eq!(a.len(), 64 * 64);
    // Not blank: the shock layer covers a good part of the view, with visible opacity, and
    // the picture is not one flat colour (a look change may move these, not zero them).
    let seen = a.iter().filter(|&&x| x > 0.02).count();
    assert!(
        seen * 20 >= a.len(),
        "only {seen} of {} pixels show anything",
        a.len()
    );
    let amax = a.iter().copied().fold(0.0, f32::max);
    assert!(amax > 0.1, "max opacity {amax}");
    let mut lum: Vec<u32> = png
        .pixels()
        .map(|p| p.0.iter().map(|&c| c as u32).sum())
        .collect();
    lum.sort_unstable();
    assert!(
        lum[lum.len() * 95 / 100] > lum[lum.len() / 20] + 30,
        "the PNG is nearly flat"
    );
}

#[test]
fn heatmap_shows_each_pixels_fragment_count() {
    let dir = tempfile::tempdir().unwrap();
    let m = lander(dir.path());
    let s = scene(dir.path(), "s.toml", &m, EYE, "fragments = \"all\"");
    let sp = s.to_str().unwrap();
    ok(
        &["render", sp, "-o", "o.exr", "--heatmap", "h.png"],
        dir.path(),
    );
    let counts = &exr(&dir.path().join("o.exr"))["fragments"];
    let h = image::open(dir.path().join("h.png")).unwrap().to_rgb8();
    assert_eq!(h.dimensions(), (64, 48));
    let max = counts.iter().copied().fold(0.0, f32::max);
    assert!(
        max >= 3.0,
        "the interleaved lander gives several fragments per pixel ({max})"
    );
    // Black at 0, white at the maximum, brighter with more fragments (docs/cli.md).
    let mut by_count: BTreeMap<u32, u32> = BTreeMap::new();
    for (p, &c) in h.pixels().zip(counts) {
        let sum: u32 = p.0.iter().map(|&x| x as u32).sum();
        if c == 0.0 {
            assert_eq!(p.0, [0, 0, 0], "a pixel with no fragment is not black");
        }
        if c == max {
            assert_eq!(p.0, [255, 255, 255], "the fullest pixel is not white");
        }
        let e = by_count.entry(c as u32).or_insert(sum);
        assert_eq!(
            *e, sum,
            "two pixels with {c} fragments differ in the heat map"
        );
    }
    let sums: Vec<u32> = by_count.values().copied().collect();
    assert!(sums.windows(2).all(|w| w[0] < w[1]), "{by_count:?}");
}

#[test]
fn frames_with_orbit_end_at_the_orbited_camera() {
    let dir = tempfile::tempdir().unwrap();
    let m = lander(dir.path());
    let s = scene(dir.path(), "s.toml", &m, EYE, "");
    ok(
        &[
            "render",
            s.to_str().unwrap(),
            "-o",
            "orbit.exr",
            "--report",
            "r.json",
            "--frames",
            "2",
            "--orbit",
            "90",
        ],
        dir.path(),
    );
    assert_eq!(
        json(&dir.path().join("r.json"))["frame_times_s"]
            .as_array()
            .unwrap()
            .len(),
        3,
        "a warm-up frame and 2 orbit frames"
    );
    // The last frame's camera: the eye turned by 90° about the up axis (z) through the target
    // (2, 0, 0), counter-clockwise: (x, y) - t -> (-(y - t_y), x - t_x).
    let v = [EYE[0] - 2.0, EYE[1], EYE[2]];
    let turned = [2.0 - v[1], v[0], v[2]];
    let s90 = scene(dir.path(), "s90.toml", &m, turned, "");
    ok(
        &["render", s90.to_str().unwrap(), "-o", "direct.exr"],
        dir.path(),
    );
    ok(
        &["render", s.to_str().unwrap(), "-o", "start.exr"],
        dir.path(),
    );
    let (orbit, direct, start) = (
        exr(&dir.path().join("orbit.exr")),
        exr(&dir.path().join("direct.exr")),
        exr(&dir.path().join("start.exr")),
    );
    // The orbit's eye is the turned one up to f64 rounding of cos/sin (~1e-15): the images agree
    // to f32 rounding except on the few pixels whose ray grazes an edge (allowed: 1 %).
    let n = orbit["A"].len();
    let off = (0..n)
        .filter(|&i| {
            ["R", "G", "B", "A"]
                .iter()
                .any(|k| (orbit[*k][i] - direct[*k][i]).abs() > 1e-5)
        })
        .count();
    assert!(
        off * 100 <= n,
        "{off} of {n} pixels differ from the directly turned camera"
    );
    // And the camera did move: the start view differs a lot.
    assert!(max_abs_diff(&orbit["A"], &start["A"]) > 0.1);
}

#[test]
fn clusters_by_splits_one_file_by_its_cell_array() {
    let dir = tempfile::tempdir().unwrap();
    // tests/data/expected.json: hybrid_parts.vtu (by VTK) has 661 points in one cluster, and
    // 4 clusters with 846 points (seam vertices in each) when split by its `part` array.
    let f = data("hybrid_parts.vtu");
    let fp = f.to_str().unwrap();
    let info = |args: &[&str]| -> serde_json::Value {
        serde_json::from_str(&stdout(&ok(args, dir.path()))).unwrap()
    };
    let one = info(&["mesh", "info", fp, "--json"]);
    assert_eq!(
        (one["clusters"].as_u64(), one["points"].as_u64()),
        (Some(1), Some(661))
    );
    let four = info(&["mesh", "info", fp, "--json", "--clusters-by", "part"]);
    assert_eq!(
        (four["clusters"].as_u64(), four["points"].as_u64()),
        (Some(4), Some(846))
    );
    assert_eq!(four["cells"]["tetra"], 984);
    assert_eq!(four["cells"]["hexahedron"], 125);
    ok(
        &["convert", fp, "p.pvtu", "--clusters-by", "part"],
        dir.path(),
    );
    let conv = info(&["mesh", "info", "p.pvtu", "--json"]);
    assert_eq!(
        (conv["clusters"].as_u64(), conv["points"].as_u64()),
        (Some(4), Some(846))
    );
}

/// With `mesh.clusters_by` every part is rendered (the renderer once asked the reader for
/// piece 0 of the one file and rendered only the first part: 348 of 1395 elements here).
#[test]
fn render_with_clusters_by_renders_every_part() {
    let dir = tempfile::tempdir().unwrap();
    let f = data("hybrid_parts.vtu");
    let fp = f.to_str().unwrap();
    // Rendering split (mesh.clusters_by) or not gives the same path lengths: seams are
    // watertight. f32 output of f64 chords: 1e-5 relative covers the rounding.
    let write = |name: &str, extra: &str| {
        let p = dir.path().join(name);
        std::fs::write(
            &p,
            format!(
                "[mesh]\npath = \"{fp}\"\nfield = \"f\"\n{extra}[camera]\neye = [4.0, -3.0, 3.5]\ntarget = [1.0, 0.5, 0.7]\nwidth = 48\nheight = 40\n[render]\nmode = \"path_length\"\nbackend = \"cpu\"\n"
            ),
        )
        .unwrap();
        p
    };
    let a = write("a.toml", "");
    let b = write("b.toml", "clusters_by = \"part\"\n");
    ok(
        &[
            "render",
            a.to_str().unwrap(),
            "-o",
            "a.exr",
            "--report",
            "a.json",
        ],
        dir.path(),
    );
    ok(
        &[
            "render",
            b.to_str().unwrap(),
            "-o",
            "b.exr",
            "--report",
            "b.json",
        ],
        dir.path(),
    );
    let clusters = |r: &str| {
        json(&dir.path().join(r))["per_rank"][0]["clusters"]
            .as_array()
            .unwrap()
            .len()
    };
    assert_eq!((clusters("a.json"), clusters("b.json")), (1, 4));
    for r in ["a.json", "b.json"] {
        assert_eq!(json(&dir.path().join(r))["lost_segments"], 0, "{r}");
    }
    let (ea, eb) = (
        exr(&dir.path().join("a.exr")),
        exr(&dir.path().join("b.exr")),
    );
    let hits = ea["R"].iter().filter(|&&x| x > 0.0).count();
    assert!(hits > 300, "the view sees the mesh ({hits})");
    for (x, y) in ea["R"].iter().zip(&eb["R"]) {
        assert!((x - y).abs() <= 1e-5 * x.max(1.0), "{x} vs {y}");
    }
}

#[test]
fn generate_writes_every_hard_case_and_each_renders_without_loss() {
    let dir = tempfile::tempdir().unwrap();
    for &name in shellmarch_generate::HARD_CASES {
        let file = format!("{name}.pvtu");
        ok(&["generate", name, "-o", &file], dir.path());
        let v: serde_json::Value =
            serde_json::from_str(&stdout(&ok(&["mesh", "info", &file, "--json"], dir.path())))
                .unwrap();
        // Against the generator called directly: the file holds the same elements.
        let m = shellmarch_generate::hard_case(name).unwrap();
        for t in shellmarch_mesh::ElemType::ALL {
            assert_eq!(
                v["cells"][t.name()],
                m.count(t) as u64,
                "{name}: {}",
                t.name()
            );
        }
        assert_eq!(v["clusters"], m.clusters.len() as u64, "{name}");
        let inverted = if name == "inverted" {
            shellmarch_generate::INVERTED_ELEMENTS.len() as u64
        } else {
            0
        };
        assert_eq!(v["validation"]["inverted"], inverted, "{name}");
        // Rendered through the binary (CPU path, path length; the inverted one repaired).
        let b = m.bounds().unwrap();
        let c = [
            0.5 * (b[0] + b[3]),
            0.5 * (b[1] + b[4]),
            0.5 * (b[2] + b[5]),
        ];
        let r = ((b[3] - b[0]).powi(2) + (b[4] - b[1]).powi(2) + (b[5] - b[2]).powi(2)).sqrt();
        let eye = [c[0] + 1.1 * r, c[1] - 1.3 * r, c[2] + 0.9 * r];
        let sc = dir.path().join(format!("{name}.toml"));
        std::fs::write(
            &sc,
            format!(
                "[mesh]\npath = \"{file}\"\nfield = \"linear\"\nrepair = {}\n[camera]\neye = {eye:?}\ntarget = {c:?}\nwidth = 32\nheight = 32\n[render]\nmode = \"path_length\"\nbackend = \"cpu\"\n",
                name == "inverted"
            ),
        )
        .unwrap();
        let rep = format!("{name}.json");
        ok(
            &[
                "render",
                sc.to_str().unwrap(),
                "--report",
                &rep,
                "-o",
                &format!("{name}.exr"),
            ],
            dir.path(),
        );
        let rj = json(&dir.path().join(&rep));
        assert_eq!(rj["lost_segments"], 0, "{name}: lost segments");
        let hits = exr(&dir.path().join(format!("{name}.exr")))["A"]
            .iter()
            .filter(|&&a| a > 0.0)
            .count();
        assert!(hits >= 32, "{name}: the camera sees it ({hits} pixels)");
    }
}

/// Renders the lander with each fragment policy on `backend`: (all, merge, drop) images and the
/// overflow counts of merge and drop.
fn policies(dir: &Path, backend: &str) -> [(BTreeMap<String, Vec<f32>>, u64); 3] {
    let m = lander(dir);
    [
        "\"all\"",
        "{ max = 2, overflow = \"merge\" }",
        "{ max = 2, overflow = \"drop\" }",
    ]
    .map(|f| {
        let name = format!("{backend}_{}", f.len());
        let s = scene(
            dir,
            &format!("{name}.toml"),
            &m,
            EYE,
            &format!("backend = \"{backend}\"\nfragments = {f}"),
        );
        ok(
            &[
                "render",
                s.to_str().unwrap(),
                "-o",
                &format!("{name}.exr"),
                "--report",
                &format!("{name}.json"),
            ],
            dir,
        );
        let r = json(&dir.join(format!("{name}.json")));
        assert_eq!(r["backend"], backend);
        assert_eq!(r["lost_segments"], 0, "{backend} {f}");
        let over = r["per_rank"][0]["fragments_overflowed"].as_u64().unwrap();
        (exr(&dir.join(format!("{name}.exr"))), over)
    })
}

/// `merge` within a stated error of `all` and much closer than `drop`; `drop` visibly losing,
/// never adding.
fn check_policies(
    backend: &str,
    [(all, _), (merge, m_over), (drop, d_over)]: [(BTreeMap<String, Vec<f32>>, u64); 3],
) {
    assert!(
        m_over > 0 && d_over > 0,
        "{backend}: max = 2 must overflow here"
    );
    let err = |img: &BTreeMap<String, Vec<f32>>| {
        ["R", "G", "B", "A"]
            .iter()
            .map(|k| max_abs_diff(&all[*k], &img[*k]))
            .fold(0.0, f32::max)
    };
    let (merge_err, drop_err) = (err(&merge), err(&drop));
    shellmarch_testkit::note(&format!(
        "{backend}: max = 2 fragments per pixel: merge within {merge_err:.4} of all, drop {drop_err:.4}"
    ));
    // Merge composites the lowest-opacity fragment into its neighbour ahead of time, so the
    // fragments behind it are composited in another order: an error of the order of that
    // fragment's opacity times a colour difference. Measured here 0.0236 (CPU and lavapipe
    // alike); the bound is twice that. It must also be far better than dropping.
    assert!(
        merge_err <= 0.05,
        "{backend}: merge differs from all by {merge_err}"
    );
    assert!(
        merge_err * 3.0 <= drop_err,
        "{backend}: merge ({merge_err}) is not much closer to all than drop ({drop_err})"
    );
    // Drop loses the fragments past the second: less opacity, visibly on some pixels.
    let lost = all["A"]
        .iter()
        .zip(&drop["A"])
        .map(|(a, d)| {
            assert!(
                d <= &(a + 1e-6),
                "{backend}: drop added opacity ({d} > {a})"
            );
            a - d
        })
        .fold(0.0, f32::max);
    assert!(
        lost > 0.05,
        "{backend}: drop lost at most {lost} of opacity"
    );
}

#[test]
fn fragment_policies_merge_and_drop_on_the_cpu() {
    let dir = tempfile::tempdir().unwrap();
    check_policies("cpu", policies(dir.path(), "cpu"));
}

#[test]
fn fragment_policies_merge_and_drop_on_vulkan() {
    if !vulkan("fragment_policies_merge_and_drop_on_vulkan") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    check_policies("vulkan", policies(dir.path(), "vulkan"));
}

#[test]
fn a_failed_write_leaves_the_old_output_and_no_partial_file() {
    let dir = tempfile::tempdir().unwrap();
    let m = lander(dir.path());
    let s = scene(dir.path(), "s.toml", &m, EYE, "");
    ok(
        &[
            "render",
            s.to_str().unwrap(),
            "-o",
            "o.exr",
            "--png",
            "o.png",
        ],
        dir.path(),
    );
    let old_exr = std::fs::read(dir.path().join("o.exr")).unwrap();
    let old_png = std::fs::read(dir.path().join("o.png")).unwrap();
    assert!(
        old_exr.len() > 16 * 1024,
        "the EXR must be larger than the write limit below"
    );
    // Another view, written under a 16 KiB file-size limit (SIGXFSZ ignored, so the write
    // fails with EFBIG part way through instead of killing the process).
    let s2 = scene(dir.path(), "s2.toml", &m, [-10.0, 20.0, 6.0], "");
    let o = Command::new("bash")
        .args(["-c", "ulimit -f 16; trap '' XFSZ; exec \"$0\" \"$@\""])
        .arg(bin())
        .args([
            "render",
            s2.to_str().unwrap(),
            "-o",
            "o.exr",
            "--png",
            "o.png",
        ])
        // An MPI build initialises MPI as a singleton: keep PMIx's shared-memory store (files
        // over the limit) out of it.
        .env("PMIX_MCA_gds", "hash")
        .current_dir(dir.path())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "the write must fail under the limit");
    assert!(
        err.contains("o.exr") && err.contains("cannot write"),
        "{err}"
    );
    assert_eq!(
        std::fs::read(dir.path().join("o.exr")).unwrap(),
        old_exr,
        "o.exr changed"
    );
    assert_eq!(
        std::fs::read(dir.path().join("o.png")).unwrap(),
        old_png,
        "o.png changed"
    );
    let left: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("tmp"))
        .collect();
    assert!(left.is_empty(), "partial files left behind: {left:?}");
}

#[test]
fn vulkan_under_mpirun_one_rank_equals_two_bitwise() {
    let test = "vulkan_under_mpirun_one_rank_equals_two_bitwise";
    let Some(mpirun) = mpirun(test) else { return };
    if !vulkan(test) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let m = lander(dir.path());
    let s = scene(
        dir.path(),
        "s.toml",
        &m,
        EYE,
        "backend = \"vulkan\"\nfragments = \"all\"\ncompositor = \"deep\"",
    );
    let mut imgs = Vec::new();
    for np in [1usize, 2] {
        let out = format!("np{np}.exr");
        let o = mpi_command(&mpirun, np, dir.path())
            .arg(bin())
            .args([
                "render",
                s.to_str().unwrap(),
                "-o",
                &out,
                "--report",
                &format!("{out}.json"),
            ])
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "mpirun -np {np} failed:\n{}",
            String::from_utf8_lossy(&o.stderr)
        );
        let r = json(&dir.path().join(format!("{out}.json")));
        assert_eq!(
            (r["ranks"].as_u64(), r["backend"].as_str()),
            (Some(np as u64), Some("vulkan"))
        );
        assert_eq!(r["lost_segments"], 0);
        imgs.push(exr(&dir.path().join(&out)));
    }
    for k in ["R", "G", "B", "A", "Z", "fragments"] {
        let bits = |i: usize| imgs[i][k].iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert!(bits(0) == bits(1), "channel {k}: np 2 differs from np 1");
    }
    assert!(
        imgs[0]["A"].iter().any(|&a| a > 0.1),
        "the image shows the mesh"
    );
}

#[test]
fn a_rank_failing_mid_render_stops_every_rank_with_a_message() {
    let test = "a_rank_failing_mid_render_stops_every_rank_with_a_message";
    let Some(mpirun) = mpirun(test) else { return };
    let dir = tempfile::tempdir().unwrap();
    let m = lander(dir.path());
    let s = scene(dir.path(), "s.toml", &m, EYE, "");
    // Rank 1 of 2 fails when compositing starts, after rendering its clusters, while rank 0
    // waits for it in the compositor's first collective (the binary's test hook).
    let t = Instant::now();
    let mut child = mpi_command(&mpirun, 2, dir.path())
        .args(["-x", "SHELLMARCH_TEST_FAIL_RANK=1"])
        .arg(bin())
        .args(["render", s.to_str().unwrap(), "-o", "bad.exr"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        // Its own process group, so that a hang is ended with every rank, not only mpirun.
        .process_group(0)
        .spawn()
        .unwrap();
    // Bounded: a hang is a failure, not a stuck test run.
    let limit = Duration::from_secs(90);
    while child.try_wait().unwrap().is_none() {
        if t.elapsed() > limit {
            let _ = Command::new("kill")
                .args(["-KILL", &format!("-{}", child.id())])
                .status();
            let o = child.wait_with_output().unwrap();
            panic!(
                "still running after {limit:?}: the other rank hangs\n{}",
                String::from_utf8_lossy(&o.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let o = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "the run must fail:\n{err}");
    assert!(
        err.contains("rank 1") && err.contains("injected failure"),
        "the message names the rank and the failure:\n{err}"
    );
    assert!(
        !dir.path().join("bad.exr").exists(),
        "no output from a failed run"
    );
}
