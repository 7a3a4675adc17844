//! The frame on the device (`shellmarch_gpu::frame`: traversal, scan, march and deep compositing
//! in one submission) against the per-stage Vulkan frame (GPU traversal and march, host fragment
//! store and compositor) and against the CPU backend. Runs on whatever Vulkan device exists
//! (lavapipe in CI); without one it prints SKIP and why, unless SHELLMARCH_REQUIRE_GPU=1.

mod common;

use shellmarch_composite::LocalComm;
use shellmarch_generate::{lander, LanderParams, Partition};
use shellmarch_mesh::Mesh;
use shellmarch_render::scene::Scene;
use shellmarch_render::{render_clusters, RenderOptions};
use std::path::Path;
use std::time::Instant;

fn gpu(test: &str) -> Option<String> {
    match shellmarch_render::gpu_frame::open_device(true, &shellmarch_testkit::device_options()) {
        Ok(ctx) => Some(ctx.features().driver_name.clone()),
        Err(e) => {
            if std::env::var("SHELLMARCH_REQUIRE_GPU").as_deref() == Ok("1") {
                panic!("{test}: no Vulkan device ({e}) and SHELLMARCH_REQUIRE_GPU=1");
            }
            eprintln!("SKIP {test}: no Vulkan device: {e}");
            None
        }
    }
}

fn mesh(clusters: usize) -> Mesh {
    lander(&LanderParams {
        elements: 8000,
        clusters,
        partition: Partition::Interleaved,
        seed: 5,
    })
    .unwrap()
}

const CAMERA: &str =
    "[camera]\neye = [18.0, -22.0, 9.0]\ntarget = [2.0, 0.0, 0.0]\nwidth = 48\nheight = 40\n";
/// The eye inside the mesh (in the far field beside the body): every cluster whose box holds it
/// gets segments that start at the eye.
const INSIDE: &str =
    "[camera]\neye = [6.0, 0.5, 0.3]\ntarget = [0.0, 0.0, 0.0]\nwidth = 40\nheight = 32\n";
const TF: &str = "[transfer_function]\npoints = [[0.0, 0.1, 0.2, 0.9, 0.05], [0.5, 0.9, 0.9, 0.9, 0.2], [1.0, 0.8, 0.05, 0.02, 0.9]]\nunit_distance = 2.0\n";

/// Renders with `render_keys` appended to the `[render]` table: the report and the EXR channels.
fn render(mesh: &Mesh, camera: &str, render_keys: &str) -> (serde_json::Value, common::Channels) {
    let text = format!(
        "[mesh]\npath = \"m\"\nfield = \"pressure\"\n{camera}{TF}[render]\n{render_keys}\n"
    );
    let sc = Scene::parse(&text, Path::new("device-frame-test.toml")).unwrap();
    // Two frames (the second orbits by 0°: the same view): the report is the second's, after
    // the frame buffers were sized by the first.
    let dir = tempfile::tempdir().unwrap();
    let exr = dir.path().join("o.exr");
    let opts = RenderOptions {
        exr: Some(exr.clone()),
        frames: 1,
        orbit_deg: 0.0,
        device: shellmarch_testkit::device_options(),
        ..Default::default()
    };
    let rep = render_clusters(
        mesh.clusters.clone(),
        &sc,
        &LocalComm,
        &opts,
        None,
        Instant::now(),
    )
    .unwrap()
    .expect("one rank writes the report");
    let ch = shellmarch_render::output::read_exr_channels(&exr)
        .unwrap()
        .channels;
    (serde_json::to_value(&rep).unwrap(), ch)
}

const DEVICE: &str = "backend = \"vulkan\"\ntraversal = \"compute_bvh\"";
/// The same traversal and march, but a bounded fragment policy sends the frame through the
/// per-stage path (host fragment store and compositor); 1024 per pixel never overflows here
/// (the lander's pixels have < 40), so the fragments kept are all of them.
const STAGED: &str =
    "backend = \"vulkan\"\ntraversal = \"compute_bvh\"\nfragments = { max = 1024, overflow = \"drop\" }";

#[test]
fn device_frame_equals_the_staged_frame_in_every_mode() {
    let Some(driver) = gpu("device_frame_equals_the_staged_frame_in_every_mode") else {
        return;
    };
    let m = mesh(4);
    for (mode, camera) in ["volume", "exact", "path_length", "element_count"]
        .into_iter()
        .flat_map(|m| [(m, CAMERA), (m, INSIDE)])
    {
        let (drep, dch) = render(&m, camera, &format!("mode = \"{mode}\"\n{DEVICE}"));
        let (srep, sch) = render(&m, camera, &format!("mode = \"{mode}\"\n{STAGED}"));
        let mode = if camera == INSIDE {
            format!("{mode}, eye inside")
        } else {
            mode.to_owned()
        };
        let d0 = &drep["per_rank"][0];
        assert_eq!(d0["device_frame"], "yes", "{mode}: {}", d0["device_frame"]);
        assert!(
            srep["per_rank"][0]["device_frame"]
                .as_str()
                .unwrap()
                .starts_with("no:"),
            "{mode}: the staged frame ran on the device"
        );
        // One submission per frame: traversal, scan, march and compositing with no readback.
        assert_eq!(d0["submissions"], 1, "{mode}");
        assert_eq!(drep["lost_segments"], 0, "{mode}");
        assert_eq!(srep["lost_segments"], 0, "{mode}");
        assert_eq!(
            d0["frame"]["segments"],
            srep["per_rank"][0]["frame"]["segments"]
        );
        assert_eq!(
            d0["frame"]["element_steps"],
            srep["per_rank"][0]["frame"]["element_steps"]
        );
        // Same segments, same march, same order and arithmetic of `over`: the channels are equal
        // bit for bit where the compiler keeps `acc + t * c` as a multiply and an add (measured
        // on lavapipe). Elsewhere one fused rounding per fragment: < 40 fragments here, each
        // within 2^-24 of values <= 1 (path length: relative), so 1e-5 relative bounds it.
        for (k, d) in &dch {
            let s = &sch[k];
            if driver.contains("llvmpipe") {
                let same = d.iter().zip(s).all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "{mode}: channel {k} differs from the staged frame");
            } else {
                let same = d.iter().zip(s).all(|(a, b)| a.to_bits() == b.to_bits());
                eprintln!(
                    "{mode}: channel {k}: bitwise equal to the staged frame on {driver}: {same}"
                );
                for (a, b) in d.iter().zip(s) {
                    assert!(
                        (a - b).abs() <= 1e-5 * a.abs().max(1.0) || a.to_bits() == b.to_bits(),
                        "{mode}: channel {k}: {a} vs {b}"
                    );
                }
            }
        }
    }
    // With SHELLMARCH_VALIDATION=1 (CI runs these tests so), no validation error.
    shellmarch_testkit::assert_no_validation_errors();
}

#[test]
fn device_frame_matches_the_cpu_backend() {
    if gpu("device_frame_matches_the_cpu_backend").is_none() {
        return;
    }
    let m = mesh(4);
    let (_, dch) = render(&m, CAMERA, &format!("mode = \"volume\"\n{DEVICE}"));
    let (_, cch) = render(&m, CAMERA, "mode = \"volume\"\nbackend = \"cpu\"");
    let psnr = common::psnr(&common::rgba(&dch), &common::rgba(&cch));
    eprintln!("device frame vs CPU backend: {psnr:.1} dB");
    // The bar for the Vulkan image against the CPU image (f32 against f64 marching; the
    // per-stage path measured 66-70 dB on such scenes).
    assert!(psnr >= 60.0, "PSNR {psnr:.1} dB");
    let (_, dpl) = render(&m, CAMERA, &format!("mode = \"path_length\"\n{DEVICE}"));
    let (_, cpl) = render(&m, CAMERA, "mode = \"path_length\"\nbackend = \"cpu\"");
    let mut worst = 0.0f32;
    for (a, b) in dpl["R"].iter().zip(&cpl["R"]) {
        worst = worst.max((a - b).abs());
    }
    // f32 positions and rays: chords agree to ~1e-6 of the lander's size (~30); a ray within
    // rounding of a shell edge may gain or lose a sliver, bounded here by 1e-3.
    assert!(worst < 1e-3, "worst chord difference {worst}");
    // With SHELLMARCH_VALIDATION=1 (CI runs these tests so), no validation error.
    shellmarch_testkit::assert_no_validation_errors();
}

#[test]
fn eye_inside_a_cluster_runs_on_the_device_and_matches_the_cpu() {
    if gpu("eye_inside_a_cluster_runs_on_the_device_and_matches_the_cpu").is_none() {
        return;
    }
    let m = mesh(4);
    let (drep, dch) = render(&m, INSIDE, &format!("mode = \"path_length\"\n{DEVICE}"));
    // The eye's element is found by the marcher's backward walk on the device: no host work,
    // the frame stays on the device.
    assert_eq!(drep["per_rank"][0]["device_frame"], "yes");
    assert_eq!(drep["per_rank"][0]["submissions"], 1);
    let (_, cch) = render(&m, INSIDE, "mode = \"path_length\"\nbackend = \"cpu\"");
    let mut worst = 0.0f32;
    for (a, b) in dch["R"].iter().zip(&cch["R"]) {
        worst = worst.max((a - b).abs());
    }
    assert!(drep["lost_segments"] == 0, "{}", drep["lost_segments"]);
    // As above (f32 against f64 chords).
    assert!(worst < 1e-3, "worst chord difference {worst}");
    let (_, dv) = render(&m, INSIDE, &format!("mode = \"volume\"\n{DEVICE}"));
    let (_, cv) = render(&m, INSIDE, "mode = \"volume\"\nbackend = \"cpu\"");
    let psnr = common::psnr(&common::rgba(&dv), &common::rgba(&cv));
    eprintln!("device frame vs CPU backend, eye inside: {psnr:.1} dB");
    // The 60 dB bar, as for the eye outside.
    assert!(psnr >= 60.0, "PSNR {psnr:.1} dB");
    // With SHELLMARCH_VALIDATION=1 (CI runs these tests so), no validation error.
    shellmarch_testkit::assert_no_validation_errors();
}

#[test]
fn submissions_per_frame_do_not_grow_with_the_cluster_count() {
    if gpu("submissions_per_frame_do_not_grow_with_the_cluster_count").is_none() {
        return;
    }
    for clusters in [2, 8] {
        let m = mesh(clusters);
        let (rep, _) = render(&m, CAMERA, &format!("mode = \"volume\"\n{DEVICE}"));
        let r = &rep["per_rank"][0];
        assert_eq!(r["device_frame"], "yes");
        // After the first frame the buffers fit: exactly one submission.
        assert_eq!(r["submissions"], 1, "{clusters} clusters");
        // The staged path: far more (one per traversal pass, scan, cluster march, download).
        let (srep, _) = render(&m, CAMERA, &format!("mode = \"volume\"\n{STAGED}"));
        let s = srep["per_rank"][0]["submissions"].as_u64().unwrap();
        assert!(s > clusters as u64, "staged frame: {s} submissions");
    }
    // With SHELLMARCH_VALIDATION=1 (CI runs these tests so), no validation error.
    shellmarch_testkit::assert_no_validation_errors();
}

/// The device frame ending in fragment lists (what it does under MPI; here the icet compositor
/// on one rank takes the same path) against the per-stage path's host fragment store: the same
/// lists, so the same image bits and fragment counts, with the eye outside and inside.
#[test]
fn device_fragment_lists_equal_the_host_fragment_store() {
    if gpu("device_fragment_lists_equal_the_host_fragment_store").is_none() {
        return;
    }
    let m = mesh(4);
    for (mode, camera) in [("volume", CAMERA), ("path_length", INSIDE)] {
        let icet = "compositor = \"icet\"";
        let (drep, dch) = render(&m, camera, &format!("mode = \"{mode}\"\n{DEVICE}\n{icet}"));
        let (srep, sch) = render(&m, camera, &format!("mode = \"{mode}\"\n{STAGED}\n{icet}"));
        let d0 = &drep["per_rank"][0];
        assert_eq!(d0["device_frame"], "yes: fragment lists", "{mode}");
        assert_eq!(d0["submissions"], 1, "{mode}");
        assert!(srep["per_rank"][0]["device_frame"]
            .as_str()
            .unwrap()
            .starts_with("no:"));
        assert_eq!(drep["lost_segments"], 0, "{mode}");
        assert_eq!(
            d0["frame"]["element_steps"],
            srep["per_rank"][0]["frame"]["element_steps"]
        );
        assert!(
            d0["fragments_max_per_pixel"].as_u64().unwrap() >= 2,
            "{mode}: too few fragments to test the order"
        );
        assert_eq!(
            d0["fragments_max_per_pixel"],
            srep["per_rank"][0]["fragments_max_per_pixel"]
        );
        // Both run the same compositor on the lists: equal lists (order and bits) give equal
        // channels on any device.
        for (k, d) in &dch {
            let same = d
                .iter()
                .zip(&sch[k])
                .all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(
                same,
                "{mode}: channel {k} differs from the host fragment store's"
            );
        }
    }
    // With SHELLMARCH_VALIDATION=1 (CI runs these tests so), no validation error.
    shellmarch_testkit::assert_no_validation_errors();
}
