//! Shared by the render tests: a scene rendered in process (one rank, `LocalComm`) to an EXR
//! and read back, so each test compares what a user's `shellmarch render -o` would write.
// Each test binary uses a subset.
#![allow(dead_code)]

use shellmarch_composite::LocalComm;
use shellmarch_mesh::Mesh;
use shellmarch_render::scene::Scene;
use shellmarch_render::{render_clusters, RenderError, RenderOptions, Report};
use std::collections::BTreeMap;
use std::time::Instant;

/// The EXR's channels by name.
pub type Channels = BTreeMap<String, Vec<f32>>;

/// Renders `mesh` with scene `sc`: the report and the EXR's channels, or the renderer's refusal.
pub fn try_render(mesh: &Mesh, sc: &Scene) -> Result<(Report, Channels), RenderError> {
    let dir = tempfile::tempdir().unwrap();
    let exr = dir.path().join("o.exr");
    // The tests that set the CLI's variables (reorder, traversal) read them as the CLI does.
    let opts = RenderOptions {
        exr: Some(exr.clone()),
        device: shellmarch_testkit::device_options(),
        cpu: shellmarch_render::frame::CpuOptions::from_env(),
        ..Default::default()
    };
    let rep = render_clusters(
        mesh.clusters.clone(),
        sc,
        &LocalComm,
        &opts,
        None,
        Instant::now(),
    )?
    .expect("one rank writes the report");
    let ch = shellmarch_render::output::read_exr_channels(&exr)
        .unwrap()
        .channels;
    Ok((rep, ch))
}

/// Renders `mesh` with scene `sc`; the report (as its JSON) and the EXR's channels.
pub fn render_exr(mesh: &Mesh, sc: &Scene) -> (serde_json::Value, Channels) {
    let (rep, ch) = try_render(mesh, sc).unwrap();
    (serde_json::to_value(&rep).unwrap(), ch)
}

/// Premultiplied RGBA per pixel.
pub fn rgba(ch: &Channels) -> Vec<[f32; 4]> {
    (0..ch["R"].len())
        .map(|i| [ch["R"][i], ch["G"][i], ch["B"][i], ch["A"][i]])
        .collect()
}

/// Every channel as bits (for bitwise comparisons).
pub fn bits(ch: &Channels) -> BTreeMap<String, Vec<u32>> {
    ch.iter()
        .map(|(k, v)| (k.clone(), v.iter().map(|x| x.to_bits()).collect()))
        .collect()
}

/// PSNR in dB of premultiplied RGBA `a` against `b` (peak 1; all four channels).
pub fn psnr(a: &[[f32; 4]], b: &[[f32; 4]]) -> f64 {
    let mse: f64 = a
        .iter()
        .zip(b)
        .flat_map(|(x, y)| (0..4).map(move |k| ((x[k] - y[k]) as f64).powi(2)))
        .sum::<f64>()
        / (4 * a.len().max(1)) as f64;
    10.0 * (1.0 / mse.max(1e-30)).log10()
}
