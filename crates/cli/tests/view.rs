//! `shellmarch view` scripted with `--screenshot`: headless, in a real window under Xvfb, and
//! under `mpirun -np 2`. The last saved frame (8-bit sRGB, no panel) must equal the PNG that
//! `shellmarch render` writes for a scene of the same final view, and the viewer must exit 0 at
//! the end of the script. One small lander (8000 elements, 4 clusters) at 64×48; the headless
//! run on the Vulkan backend (lavapipe in CI: wgpu's device beside the backend's ash device),
//! the others on the CPU backend (wgpu still presents through Vulkan). With `--legend` only the
//! legend's rows change, and `--camera` opens on a scene file's camera.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_shellmarch"))
}

fn ok(o: Output, what: &str) -> Output {
    assert!(
        o.status.success(),
        "{what} failed ({}):\n{}",
        o.status,
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

fn shellmarch(args: &[&str], dir: &Path) -> Output {
    let o = Command::new(bin())
        .args(args)
        .current_dir(dir)
        .output()
        .unwrap();
    ok(o, &format!("shellmarch {args:?}"))
}

fn on_path(name: &str) -> Option<PathBuf> {
    std::env::var_os("PATH").and_then(|p| {
        std::env::split_paths(&p)
            .map(|d| d.join(name))
            .find(|p| p.exists())
    })
}

fn skip(test: &str, why: &str, var: &str) {
    if !var.is_empty() && std::env::var(var).as_deref() == Ok("1") {
        panic!("{test}: {why} and {var}=1");
    }
    eprintln!("SKIP {test}: {why}");
}

const MESH: &str = "[mesh]\npath = \"m.pvtu\"\nfield = \"pressure\"\n";
/// The render section: the Vulkan backend (lavapipe in CI: wgpu's device and the backend's ash
/// device in one process) or the CPU one (ten times faster there).
fn render_section(vulkan: bool) -> String {
    let (b, t) = if vulkan {
        ("vulkan", "compute_bvh")
    } else {
        ("cpu", "cpu")
    };
    format!("[render]\nbackend = \"{b}\"\ntraversal = \"{t}\"\nfragments = \"all\"\ncompositor = \"deep\"\nbackground = [0.1, 0.1, 0.15, 1.0]\n")
}
const TF: &str = "[transfer_function]\npoints = [[0.0, 0.1, 0.2, 0.9, 0.05], [0.5, 0.9, 0.9, 0.9, 0.2], [1.0, 0.8, 0.05, 0.02, 0.9]]\n";

/// The mesh, the opening scene, the script and the scene of the script's last view, in a
/// temporary folder; `None` (after SKIP) without a Vulkan device.
fn setup(test: &str, vulkan: bool) -> Option<tempfile::TempDir> {
    if let Err(e) =
        shellmarch_render::gpu_frame::open_device(true, &shellmarch_testkit::device_options())
    {
        skip(
            test,
            &format!("no Vulkan device: {e}"),
            "SHELLMARCH_REQUIRE_GPU",
        );
        return None;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    shellmarch(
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
            "m.pvtu",
        ],
        d,
    );
    std::fs::write(
        d.join("s.toml"),
        format!("{MESH}{}[camera]\neye = [18.0, -22.0, 9.0]\ntarget = [2.0, 0.0, 0.0]\nwidth = 64\nheight = 48\n{TF}unit_distance = 2.0\n", render_section(vulkan)),
    )
    .unwrap();
    // Two camera frames towards a new eye, then the opacity doubled (unit distance 2 → 1).
    std::fs::write(
        d.join("path.toml"),
        "[[keyframe]]\neye = [22.0, -14.0, 12.0]\nframes = 2\n\n[[keyframe]]\nopacity_scale = 2.0\n",
    )
    .unwrap();
    std::fs::write(
        d.join("last.toml"),
        format!("{MESH}{}[camera]\neye = [22.0, -14.0, 12.0]\ntarget = [2.0, 0.0, 0.0]\nwidth = 64\nheight = 48\n{TF}unit_distance = 1.0\n", render_section(vulkan)),
    )
    .unwrap();
    shellmarch(&["render", "last.toml", "--png", "ref.png"], d);
    Some(dir)
}

fn rgba(p: &Path) -> image::RgbaImage {
    image::open(p)
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
        .to_rgba8()
}

/// The run's screenshots: three (one per scripted frame), the last equal to `ref.png`.
fn check_frames(d: &Path, shots: &str) {
    let names: Vec<PathBuf> = (0..3)
        .map(|i| d.join(shots).join(format!("frame_{i:04}.png")))
        .collect();
    for n in &names {
        assert!(n.exists(), "{} missing", n.display());
    }
    assert!(
        !d.join(shots).join("frame_0003.png").exists(),
        "more frames than the script has"
    );
    let last = rgba(&names[2]);
    let want = rgba(&d.join("ref.png"));
    assert_eq!(last.dimensions(), (64, 48));
    assert_eq!(last.dimensions(), want.dimensions());
    // Same prepared pipeline on the same device as `shellmarch render`, and the wgpu pass
    // copies texels (textureLoad into an RGBA8 UNORM target, read back unchanged): the bytes
    // are expected to be identical. Tolerance 0 levels.
    let worst = last
        .as_raw()
        .iter()
        .zip(want.as_raw())
        .map(|(a, b)| a.abs_diff(*b))
        .max()
        .unwrap();
    assert_eq!(
        worst, 0,
        "{shots}: the last frame differs from `shellmarch render` by {worst} levels"
    );
    // The script moved the view: the first frame is another picture.
    let first = rgba(&names[0]);
    let changed = first
        .as_raw()
        .iter()
        .zip(want.as_raw())
        .filter(|(a, b)| a != b)
        .count();
    assert!(
        changed > 100,
        "{shots}: the first frame is (nearly) the last one: {changed} bytes differ"
    );
}

fn summary(o: &Output) -> serde_json::Value {
    serde_json::from_slice(&o.stdout)
        .unwrap_or_else(|e| panic!("--json: {e}: {}", String::from_utf8_lossy(&o.stdout)))
}

#[test]
fn view_headless_script_ends_on_the_render_frame() {
    let Some(dir) = setup("view_headless_script_ends_on_the_render_frame", true) else {
        return;
    };
    let d = dir.path();
    let o = shellmarch(
        &[
            "view",
            "s.toml",
            "--headless",
            "--script",
            "path.toml",
            "--screenshot",
            "shots",
            "--json",
        ],
        d,
    );
    check_frames(d, "shots");
    let s = summary(&o);
    assert_eq!(s["screenshots"], 3);
    assert_eq!(s["frames"], 3);
    // One moving frame (the first camera frame) at the reduced size before its full frame.
    assert_eq!(s["moving_frames"], 1);
    assert_eq!(s["backend"], "vulkan");
    assert_eq!(s["lost_segments"], 0);
    assert!(s["full_quality_s"].as_f64().unwrap() > 0.0);
}

#[test]
fn view_in_a_window_under_xvfb() {
    let test = "view_in_a_window_under_xvfb";
    let Some(xvfb) = on_path("xvfb-run") else {
        return skip(test, "xvfb-run not found (apt-get install xvfb)", "");
    };
    let Some(dir) = setup(test, false) else {
        return;
    };
    let d = dir.path();
    let o = Command::new(xvfb)
        .args(["-a", "-s", "-screen 0 640x480x24"])
        .arg(bin())
        .args([
            "view",
            "s.toml",
            "--script",
            "path.toml",
            "--screenshot",
            "shots",
            "--json",
        ])
        .current_dir(d)
        .output()
        .unwrap();
    let o = ok(o, "xvfb-run shellmarch view");
    check_frames(d, "shots");
    assert_eq!(summary(&o)["screenshots"], 3);
}

#[test]
fn view_under_mpirun_two_ranks() {
    let test = "view_under_mpirun_two_ranks";
    if !cfg!(feature = "mpi") {
        return skip(
            test,
            "the binary was built without the `mpi` feature",
            "SHELLMARCH_REQUIRE_MPI",
        );
    }
    let Some(mpirun) = on_path("mpirun") else {
        return skip(test, "mpirun not found", "SHELLMARCH_REQUIRE_MPI");
    };
    let Some(dir) = setup(test, false) else {
        return;
    };
    let d = dir.path();
    let o = Command::new(mpirun)
        .args(["--oversubscribe", "-np", "2"])
        .arg(bin())
        .args([
            "view",
            "s.toml",
            "--headless",
            "--script",
            "path.toml",
            "--screenshot",
            "shots",
            "--json",
        ])
        .env("OMPI_ALLOW_RUN_AS_ROOT", "1")
        .env("OMPI_ALLOW_RUN_AS_ROOT_CONFIRM", "1")
        .env("OMPI_MCA_mpi_yield_when_idle", "1")
        .env("OMPI_MCA_btl", "self,vader")
        .env("RAYON_NUM_THREADS", "1")
        .current_dir(d)
        .output()
        .unwrap();
    let o = ok(o, "mpirun -np 2 shellmarch view");
    // With fragments = "all" the deep compositor over two ranks gives the one-rank image's
    // bits (the same fragments merged in the same order), so the same tolerance of 0 holds.
    check_frames(d, "shots");
    let s = summary(&o);
    assert_eq!(s["ranks"], 2);
    assert_eq!(s["screenshots"], 3);
}

/// Premultiplied RGBA of an EXR `render` wrote.
fn exr_rgba(p: &Path) -> Vec<[f32; 4]> {
    let ch = shellmarch_render::output::read_exr_channels(p)
        .unwrap()
        .channels;
    (0..ch["A"].len())
        .map(|i| [ch["R"][i], ch["G"][i], ch["B"][i], ch["A"][i]])
        .collect()
}

#[test]
fn demo_frames_the_whole_shock_layer_and_its_step_is_converged() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    shellmarch(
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
        d,
    );
    let img = exr_rgba(&d.join("d.exr"));
    let (w, h) = (64usize, 64usize);
    // Uncut, with a margin: nothing visible on the outer two pixel rows and columns
    // (opacity 0.01: below one 8-bit level over the dark background's contrast).
    let mut edge_max = 0.0f32;
    for y in 0..h {
        for x in 0..w {
            if x < 2 || y < 2 || x >= w - 2 || y >= h - 2 {
                edge_max = edge_max.max(img[y * w + x][3]);
            }
        }
    }
    assert!(
        edge_max < 0.01,
        "the demo's layer reaches the image edge (opacity {edge_max})"
    );
    let seen = img.iter().filter(|p| p[3] > 0.02).count();
    assert!(seen * 10 >= img.len(), "only {seen} pixels show the layer");
    // The default step against a sixteenth of it: the layers are resolved (PSNR of the
    // premultiplied linear RGBA, peak 1).
    shellmarch(
        &[
            "render",
            "cache/demo.toml",
            "--report",
            "r.json",
            "-o",
            "a.exr",
        ],
        d,
    );
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("r.json")).unwrap()).unwrap();
    let step = r["step"].as_f64().unwrap();
    let text = std::fs::read_to_string(d.join("cache/demo.toml")).unwrap();
    let fine = text.replace(
        "mode = \"volume\"",
        &format!("mode = \"volume\"\nstep = {}", step / 16.0),
    );
    assert_ne!(fine, text);
    std::fs::write(d.join("cache/fine.toml"), fine).unwrap();
    shellmarch(&["render", "cache/fine.toml", "-o", "f.exr"], d);
    let (a, b) = (exr_rgba(&d.join("a.exr")), exr_rgba(&d.join("f.exr")));
    let mse = a
        .iter()
        .zip(&b)
        .flat_map(|(x, y)| (0..4).map(move |k| ((x[k] - y[k]) as f64).powi(2)))
        .sum::<f64>()
        / (4 * a.len()) as f64;
    let psnr = 10.0 * (1.0 / mse.max(1e-30)).log10();
    eprintln!(
        "demo at 64x64, 20000 elements: default step {step:.4e}, PSNR vs step/16 {psnr:.1} dB"
    );
    assert!(
        psnr >= 45.0,
        "the demo's default step is not converged: {psnr:.1} dB vs step/16"
    );
}

#[test]
fn view_without_a_camera_frames_what_the_transfer_function_shows() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    shellmarch(
        &[
            "generate",
            "lander",
            "--elements",
            "8000",
            "--clusters",
            "4",
            "-o",
            "m.pvtu",
        ],
        d,
    );
    // Only the top of the pressure range (the stagnation region at the capsule's nose) is
    // opaque; the whole box's centre is x = 3.
    let tf_top = "[transfer_function]\npoints = [[0.0, 1.0, 1.0, 1.0, 0.0], [0.9, 1.0, 1.0, 1.0, 0.0], [1.0, 1.0, 0.0, 0.0, 1.0]]\n";
    let all =
        "[transfer_function]\npoints = [[0.0, 1.0, 1.0, 1.0, 0.5], [1.0, 1.0, 0.0, 0.0, 0.5]]\n";
    let mut target_x = Vec::new();
    for (name, tf) in [("top.toml", tf_top), ("all.toml", all)] {
        std::fs::write(d.join(name), format!("{MESH}{}{tf}", render_section(false))).unwrap();
        let o = Command::new(bin())
            .args(["view", name, "--headless", "--json"])
            .current_dir(d)
            .output()
            .unwrap();
        if !o.status.success() {
            let err = String::from_utf8_lossy(&o.stderr);
            if err.contains("no wgpu adapter") {
                return skip(
                    "view_without_a_camera_frames_what_the_transfer_function_shows",
                    &err,
                    "SHELLMARCH_REQUIRE_GPU",
                );
            }
            panic!("view {name} failed:\n{err}");
        }
        target_x.push(summary(&o)["target"][0].as_f64().unwrap());
    }
    eprintln!("opening targets x: {target_x:?}");
    // The whole box: its centre, x = 3 (-4 … 10). The nose region: well upstream of it.
    assert!((target_x[1] - 3.0).abs() < 1e-9, "{target_x:?}");
    assert!(
        target_x[0] < 1.0,
        "the camera does not frame the visible region: {target_x:?}"
    );
}

#[test]
fn view_legend_and_camera_file_in_a_headless_screenshot() {
    let Some(dir) = setup(
        "view_legend_and_camera_file_in_a_headless_screenshot",
        false,
    ) else {
        return;
    };
    let d = dir.path();
    // The camera of last.toml (a scene file's [camera]) and one keyframe doubling the opacity:
    // the one frame is last.toml's view, whose `render` PNG is ref.png.
    std::fs::write(d.join("op.toml"), "[[keyframe]]\nopacity_scale = 2.0\n").unwrap();
    let o = shellmarch(
        &[
            "view",
            "s.toml",
            "--headless",
            "--camera",
            "last.toml",
            "--script",
            "op.toml",
            "--legend",
            "--screenshot",
            "shots",
            "--json",
        ],
        d,
    );
    assert_eq!(summary(&o)["eye"], serde_json::json!([22.0, -14.0, 12.0]));
    let got = rgba(&d.join("shots/frame_0000.png"));
    let want = rgba(&d.join("ref.png"));
    assert_eq!(got.dimensions(), (64, 48));
    // 64 × 48: the legend's frame starts at row 36 (docs/cli.md, crates/view/src/legend.rs):
    // every row above it is render's bytes exactly (tolerance 0, as in check_frames).
    let above = 4 * 64 * 36;
    assert_eq!(
        got.as_raw()[..above],
        want.as_raw()[..above],
        "the legend run changed the picture outside the legend"
    );
    // The bar's middle row (38) across columns 12 … 51: the transfer function's colours, not
    // the picture (a near-background blue-grey there).
    let changed = (12..52)
        .filter(|&x| got.get_pixel(x, 38) != want.get_pixel(x, 38))
        .count();
    assert!(
        changed >= 30,
        "only {changed} of 40 bar pixels differ from the picture"
    );
    // The frame's top edge is white.
    assert_eq!(got.get_pixel(30, 36).0, [255, 255, 255, 255]);
}

#[test]
fn view_refuses_bad_colormap_and_camera_files_naming_them() {
    // Read before the mesh is loaded: no mesh, no device needed.
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(
        d.join("s.toml"),
        "[mesh]\npath = \"none.vtu\"\nfield = \"f\"\n",
    )
    .unwrap();
    std::fs::write(
        d.join("bad.json"),
        r#"[{"RGBPoints": [1, 0, 0, 0, 0, 1, 1, 1]}]"#,
    )
    .unwrap();
    std::fs::write(
        d.join("cam.toml"),
        "[camera]\neye = [1.0, 1.0, 1.0]\ntarget = [1.0, 1.0, 1.0]\n",
    )
    .unwrap();
    for (flag, file, want) in [
        ("--colormap", "bad.json", "not increasing"),
        ("--camera", "cam.toml", "coincide"),
        ("--camera", "missing.toml", "cannot read"),
    ] {
        let o = Command::new(bin())
            .args(["view", "s.toml", "--headless", flag, file])
            .current_dir(d)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{flag} {file} was accepted");
        assert!(
            err.contains(file) && err.contains(want),
            "{flag} {file}: {err}"
        );
    }
}
