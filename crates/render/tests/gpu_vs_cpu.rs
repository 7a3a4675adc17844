//! The Vulkan path (GPU traversal + GPU marching) against the CPU path through the same
//! pipeline. Runs on whatever Vulkan device exists (lavapipe in CI); without one it prints why
//! and passes, unless SHELLMARCH_REQUIRE_GPU=1.

mod common;

use shellmarch_generate::{hard_case, lander, LanderParams, Partition};
use shellmarch_mesh::Mesh;
use shellmarch_render::scene::Scene;
use std::path::Path;

fn gpu_available(test: &str) -> bool {
    match shellmarch_render::gpu_frame::open_device(true, &shellmarch_testkit::device_options()) {
        Ok(_) => true,
        Err(e) => {
            shellmarch_testkit::skip_no_device(test, &e.to_string());
            false
        }
    }
}

fn render(mesh: &Mesh, text: &str, backend: &str) -> (Vec<[f32; 4]>, serde_json::Value) {
    let sc = Scene::parse(
        &format!("{text}\nbackend = \"{backend}\"\n"),
        Path::new("gpu-test.toml"),
    )
    .unwrap();
    let (rep, ch) = common::render_exr(mesh, &sc);
    (common::rgba(&ch), rep)
}

#[test]
fn vulkan_path_length_matches_the_analytic_chord() {
    if !gpu_available("vulkan_path_length_matches_the_analytic_chord") {
        return;
    }
    let mesh = hard_case("unit_cube_tets").unwrap();
    let text = "[mesh]\npath = \"m\"\nfield = \"linear\"\n[camera]\neye = [2.2, -1.7, 1.9]\ntarget = [0.5, 0.5, 0.5]\nwidth = 40\nheight = 30\n[render]\nmode = \"path_length\"";
    let (gpu, rep) = render(&mesh, text, "vulkan");
    assert_eq!(rep["backend"], "vulkan");
    assert_eq!(rep["lost_segments"], 0);
    let (cpu, _) = render(&mesh, text, "cpu");
    // Both against each other; the CPU one is checked against the slab chord in analytic.rs.
    // f32 positions and rays on the GPU: chords agree to ~1e-6 of the cube size.
    let mut worst = 0.0f32;
    for (g, c) in gpu.iter().zip(&cpu) {
        assert_eq!(g[3], c[3], "the same pixels meet the mesh");
        worst = worst.max((g[0] - c[0]).abs());
    }
    assert!(worst < 1e-5, "worst chord difference {worst}");
}

#[test]
fn vulkan_volume_image_matches_the_cpu_image() {
    if !gpu_available("vulkan_volume_image_matches_the_cpu_image") {
        return;
    }
    let mesh = lander(&LanderParams {
        elements: 8000,
        clusters: 4,
        partition: Partition::Interleaved,
        seed: 5,
    })
    .unwrap();
    let text = "[mesh]\npath = \"m\"\nfield = \"pressure\"\n[camera]\neye = [18.0, -22.0, 9.0]\ntarget = [2.0, 0.0, 0.0]\nwidth = 48\nheight = 40\n[transfer_function]\npoints = [[0.0, 0.1, 0.2, 0.9, 0.05], [0.5, 0.9, 0.9, 0.9, 0.2], [1.0, 0.8, 0.05, 0.02, 0.9]]\nunit_distance = 2.0\n[render]\nmode = \"volume\"";
    let (gpu, rep) = render(&mesh, text, "vulkan");
    assert_eq!(rep["lost_segments"], 0);
    let (cpu, _) = render(&mesh, text, "cpu");
    let mut worst = 0.0f32;
    for (g, c) in gpu.iter().zip(&cpu) {
        for k in 0..4 {
            worst = worst.max((g[k] - c[k]).abs());
        }
    }
    shellmarch_testkit::note(&format!(
        "vulkan volume vs cpu volume: worst |ΔRGBA| {worst:.2e}"
    ));
    // Measured on lavapipe: image within 2.3e-6 (per segment ≤ 7.6e-6, crates/gpu/tests/march.rs,
    // whose per-segment bound is 1e-4). A pixel composites a few fragments, each within the
    // per-segment bound, and `over` does not amplify their errors beyond their sum, so the image
    // bound is the per-segment one: 1e-4 (43× the worst measured image difference).
    assert!(worst < 1e-4, "worst RGBA difference GPU vs CPU: {worst}");
    let lit = cpu.iter().filter(|p| p[3] > 0.0).count();
    assert!(lit > 300, "the lander is visible ({lit})");
}

#[test]
fn vulkan_with_the_eye_inside_the_mesh() {
    if !gpu_available("vulkan_with_the_eye_inside_the_mesh") {
        return;
    }
    let mesh = hard_case("unit_cube_tets").unwrap();
    let text = "[mesh]\npath = \"m\"\nfield = \"linear\"\n[camera]\neye = [0.3, 0.55, 0.4]\ntarget = [0.9, 0.5, 0.6]\nfovy_deg = 100.0\nwidth = 24\nheight = 24\n[render]\nmode = \"path_length\"";
    let (gpu, rep) = render(&mesh, text, "vulkan");
    assert_eq!(rep["lost_segments"], 0);
    let (cpu, _) = render(&mesh, text, "cpu");
    for (g, c) in gpu.iter().zip(&cpu) {
        assert!((g[0] - c[0]).abs() < 1e-5, "{} vs {}", g[0], c[0]);
    }
    assert!(
        cpu.iter().all(|p| p[3] == 1.0),
        "every ray starts inside the cube"
    );
}

/// `mode = "exact"` through the whole Vulkan pipeline (GPU traversal + GPU exact marcher + deep
/// compositing) against the CPU path's exact image, on an interleaved 4-cluster lander (all four
/// element types, many re-entries). Per segment the two agree to ~1e-5 (crates/gpu/tests/
/// march.rs, `exact_gpu_matches_cpu`); measured in the image 2.3e-6 on lavapipe; the bound is
/// the volume image test's 1e-4 (the per-segment bound).
#[test]
fn vulkan_exact_image_matches_the_cpu_image() {
    if !gpu_available("vulkan_exact_image_matches_the_cpu_image") {
        return;
    }
    let mesh = lander(&LanderParams {
        elements: 8000,
        clusters: 4,
        partition: Partition::Interleaved,
        seed: 5,
    })
    .unwrap();
    let text = "[mesh]\npath = \"m\"\nfield = \"pressure\"\n[camera]\neye = [18.0, -22.0, 9.0]\ntarget = [2.0, 0.0, 0.0]\nwidth = 48\nheight = 40\n[transfer_function]\npoints = [[0.0, 0.1, 0.2, 0.9, 0.05], [0.5, 0.9, 0.9, 0.9, 0.2], [1.0, 0.8, 0.05, 0.02, 0.9]]\nunit_distance = 2.0\n[render]\nmode = \"exact\"";
    let (gpu, rep) = render(&mesh, text, "vulkan");
    assert_eq!(rep["backend"], "vulkan");
    assert_eq!(rep["mode"], "exact");
    assert_eq!(rep["lost_segments"], 0);
    let (cpu, crep) = render(&mesh, text, "cpu");
    assert_eq!(crep["lost_segments"], 0);
    let mut worst = 0.0f32;
    for (g, c) in gpu.iter().zip(&cpu) {
        for k in 0..4 {
            assert!(g[k].is_finite(), "{g:?}");
            worst = worst.max((g[k] - c[k]).abs());
        }
    }
    shellmarch_testkit::note(&format!(
        "vulkan exact vs cpu exact: worst |ΔRGBA| {worst:.2e}"
    ));
    assert!(worst < 1e-4, "worst RGBA difference GPU vs CPU: {worst}");
    let lit = cpu.iter().filter(|p| p[3] > 0.05).count();
    assert!(lit > 300, "the lander is visible ({lit})");
}

/// Constant opacity through the Vulkan exact path: every pixel's opacity is
/// 1 − (1 − a)^(chord / unit_distance), the chord of the unit cube from the slab method (f64,
/// the renderer's own camera rays). Tolerance: f32 chords are within 1e-5 of the slab chord
/// (path-length test), which moves the opacity by < σ · 1e-5 ≈ 4e-6 here; f32 exp/log ~1e-6;
/// 2e-5.
#[test]
fn vulkan_exact_constant_opacity_is_beer_lambert() {
    if !gpu_available("vulkan_exact_constant_opacity_is_beer_lambert") {
        return;
    }
    let mesh = hard_case("unit_cube_tets").unwrap();
    let (eye, target, up, fovy, w, h) = (
        [2.2, -1.7, 1.9],
        [0.5, 0.5, 0.5],
        [0.0, 0.0, 1.0],
        40.0,
        40u32,
        30u32,
    );
    let text = format!(
        "[mesh]\npath = \"m\"\nfield = \"linear\"\n[camera]\neye = {eye:?}\ntarget = {target:?}\nup = {up:?}\nfovy_deg = {fovy:?}\nwidth = {w}\nheight = {h}\n[transfer_function]\npoints = [[0.0, 1.0, 0.5, 0.25, 0.4], [1.0, 1.0, 0.5, 0.25, 0.4]]\nunit_distance = 0.5\n[render]\nmode = \"exact\"\nearly_termination = 1.0"
    );
    let (gpu, rep) = render(&mesh, &text, "vulkan");
    assert_eq!(rep["backend"], "vulkan");
    assert_eq!(rep["lost_segments"], 0);
    let cam = shellmarch_render::camera::Camera {
        eye,
        target,
        up,
        fovy_deg: fovy,
        width: w,
        height: h,
    };
    let gen = cam.basis();
    let slab = |o: [f64; 3], d: [f64; 3]| {
        let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
        for k in 0..3 {
            let a = (0.0 - o[k]) / d[k];
            let b = (1.0 - o[k]) / d[k];
            t0 = t0.max(a.min(b));
            t1 = t1.min(a.max(b));
        }
        (t1 - t0).max(0.0)
    };
    let mut worst = 0.0f64;
    let mut hit = 0;
    for j in 0..h {
        for i in 0..w {
            let d = gen.dir(i, j);
            let l = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            let chord = slab(eye, [d[0] / l, d[1] / l, d[2] / l]);
            let want = 1.0 - (1.0f64 - 0.4).powf(chord / 0.5);
            let g = gpu[(j * w + i) as usize];
            let dd = (g[3] as f64 - want)
                .abs()
                .max((g[2] as f64 - 0.25 * want).abs());
            worst = worst.max(dd);
            hit += (chord > 0.0) as usize;
            assert!(dd < 2e-5, "pixel ({i},{j}): chord {chord}: {g:?} vs {want}");
        }
    }
    eprintln!("vulkan exact Beer-Lambert: {hit} pixels hit, worst {worst:.2e}");
    assert!(hit > 250, "only {hit} pixels hit the cube");
}
