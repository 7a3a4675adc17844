//! `shellmarch demo` and `shellmarch view`: the demo lander's scene (generated and cached on
//! first use), its render, and the viewer's command line.

use crate::{generate_mesh, gpu_env, summary, write_mesh};
use anyhow::{Context, Result};
use clap::Args;
use shellmarch_composite::Comm;
use std::path::PathBuf;

/// The demo lander's options, shared by `demo` and `view` (without a scene).
#[derive(Args)]
struct DemoLander {
    /// Where the generated lander is cached.
    #[arg(long, default_value = "demo-cache")]
    cache: PathBuf,
    /// Elements of the generated lander.
    #[arg(long, default_value_t = 200_000)]
    elements: usize,
    /// Image width and height.
    #[arg(long, default_value_t = 384)]
    size: u32,
}

#[derive(Args)]
pub struct DemoArgs {
    #[command(flatten)]
    lander: DemoLander,
    #[arg(short, long, default_value = "demo.png")]
    output: PathBuf,
}

#[derive(Args)]
pub struct ViewArgs {
    /// Scene file; without it, the demo lander (generated into --cache as `demo` does).
    scene: Option<PathBuf>,
    /// No window and no display: the same wgpu passes into an offscreen texture.
    #[arg(long)]
    headless: bool,
    /// Play this script (keyframes, transfer-function changes, waits; docs/cli.md), then exit.
    #[arg(long)]
    script: Option<PathBuf>,
    /// Save every scripted frame at full quality, without the panel, as DIR/frame_0000.png, ...
    #[arg(long)]
    screenshot: Option<PathBuf>,
    /// Print the run's summary (frame rates, time to full quality) as JSON on stdout.
    #[arg(long)]
    json: bool,
    /// While the view moves, render at 1/N of the size per axis.
    #[arg(long, default_value_t = 4)]
    reduce: u32,
    /// Where the save key writes view_NNNN.png, .exr, .toml and .json (ParaView colormap).
    #[arg(long, default_value = ".")]
    save_dir: PathBuf,
    /// Start with this ParaView colormap JSON as the transfer function (points and range).
    #[arg(long)]
    colormap: Option<PathBuf>,
    /// Start with the [camera] of this TOML (a saved camera_NNNN.toml or a scene).
    #[arg(long)]
    camera: Option<PathBuf>,
    /// Draw the colour legend (a scalar bar with the range) into every --screenshot frame.
    #[arg(long)]
    legend: bool,
    /// The demo lander (no scene), as for `demo`.
    #[command(flatten)]
    lander: DemoLander,
}

/// The demo lander's scene (generated into `cache` on first use, by rank 0), as `demo` renders
/// it and `view` opens it; writes `cache/demo.toml`.
fn demo_scene(lander: &DemoLander, comm: &dyn Comm) -> Result<shellmarch_render::scene::Scene> {
    let (cache, elements, size) = (lander.cache.as_path(), lander.elements, lander.size);
    std::fs::create_dir_all(cache)
        .with_context(|| format!("{}: cannot create cache folder", cache.display()))?;
    let mesh_path = cache.join(format!("lander_{elements}_8_graph_1.pvtu"));
    if comm.rank() == 0 && !mesh_path.exists() {
        tracing::info!(
            "generating the demo lander ({elements} elements) into {}",
            mesh_path.display()
        );
        let mesh = generate_mesh("lander", elements, 8, "graph", 1)?;
        write_mesh(&mesh, &mesh_path, false)?;
    }
    let scene_path = cache.join("demo.toml");
    // The lander's far field is the box [-4, 10] x [-5, 5]^2 with the capsule near the origin,
    // flow towards +x. The view is from the side and a little upstream, far enough that the
    // whole post-shock cone (it reaches the box's downstream end) fits with a margin. The field
    // is `pressure` (its shock is smeared over about two elements, so its linear interpolation
    // reads as a smooth layer; `shock` is a step thinner than an element and shows the facets):
    // a broad opacity peak on the shock front and the wake (normalised pressure about 0.3), the
    // uniform post-shock region clear, the stagnation region red.
    let scene_text = format!(
        "# Written by `shellmarch demo`.\n[mesh]\npath = \"{}\"\nfield = \"pressure\"\n\n[camera]\neye = [-1.0, -26.0, 8.0]\ntarget = [4.5, 0.0, 0.0]\nfovy_deg = 40.0\nwidth = {size}\nheight = {size}\n\n[transfer_function]\npoints = [[0.0, 0.1, 0.2, 0.6, 0.0], [0.15, 0.1, 0.3, 0.9, 0.0], [0.3, 0.3, 0.7, 1.0, 0.3], [0.45, 0.6, 0.8, 0.9, 0.0], [0.7, 1.0, 0.7, 0.2, 0.0], [0.85, 1.0, 0.5, 0.1, 0.3], [1.0, 1.0, 0.15, 0.05, 0.9]]\nunit_distance = 0.5\n\n[render]\nmode = \"volume\"\nbackground = [0.02, 0.02, 0.03, 1.0]\n",
        mesh_path.file_name().unwrap().to_string_lossy(),
    );
    if comm.rank() == 0 {
        std::fs::write(&scene_path, &scene_text)
            .with_context(|| format!("{}: cannot write", scene_path.display()))?;
    }
    let mut scene = shellmarch_render::scene::Scene::parse(&scene_text, &scene_path)?;
    scene.mesh.path = cache.join(&scene.mesh.path);
    Ok(scene)
}

pub fn cmd_demo(
    a: &DemoArgs,
    comm: &dyn Comm,
    device: shellmarch_vk::ContextOptions,
    cpu: shellmarch_render::frame::CpuOptions,
) -> Result<()> {
    let scene = demo_scene(&a.lander, comm)?;
    let opts = shellmarch_render::RenderOptions {
        png: Some(a.output.clone()),
        exr: Some(a.output.with_extension("exr")),
        default_size: Some((a.lander.size, a.lander.size)),
        traversal: gpu_env(),
        device,
        cpu,
        ..Default::default()
    };
    if let Some(r) = shellmarch_render::render(&scene, comm, &opts)? {
        summary(&r);
        eprintln!(
            "wrote {} and {}",
            a.output.display(),
            a.output.with_extension("exr").display()
        );
    }
    Ok(())
}

pub fn cmd_view(
    a: &ViewArgs,
    comm: &dyn Comm,
    device: shellmarch_vk::ContextOptions,
    cpu: shellmarch_render::frame::CpuOptions,
) -> Result<()> {
    let scene = match &a.scene {
        Some(p) => shellmarch_render::scene::Scene::load(p)?,
        None => demo_scene(&a.lander, comm)?,
    };
    let script = match &a.script {
        Some(p) => Some((shellmarch_view::script::Script::load(p)?, p.clone())),
        None => None,
    };
    let colormap = a
        .colormap
        .as_deref()
        .map(shellmarch_view::load_colormap)
        .transpose()?;
    let camera = a
        .camera
        .as_deref()
        .map(shellmarch_view::load_camera)
        .transpose()?;
    if a.screenshot.is_some() && script.is_none() {
        tracing::info!(
            "--screenshot without --script: the opening view is saved as frame_0000.png"
        );
    }
    let opts = shellmarch_view::ViewOptions {
        scene,
        script,
        screenshot: a.screenshot.clone(),
        headless: a.headless,
        reduce: a.reduce.clamp(1, 64),
        save_dir: a.save_dir.clone(),
        colormap,
        camera,
        legend: a.legend,
        traversal: gpu_env(),
        device,
        cpu,
    };
    if let Some(s) = shellmarch_view::run(comm, opts)? {
        eprintln!(
            "shellmarch view: {}x{} px, {} rank(s), backend {} ({}), traversal {}, wgpu {}",
            s.width, s.height, s.ranks, s.backend, s.device, s.traversal, s.wgpu_adapter
        );
        eprintln!(
            "  {} full-quality frame(s), {} moving frame(s) at {}; time to full quality {}; {} screenshot(s); lost segments {}",
            s.frames,
            s.moving_frames,
            s.moving_fps.map(|f| format!("{f:.1} fps")).unwrap_or_else(|| "-".into()),
            s.full_quality_s.map(|t| format!("{t:.3}s mean, {:.3}s max", s.full_quality_s_max.unwrap_or(t))).unwrap_or_else(|| "-".into()),
            s.screenshots,
            s.lost_segments
        );
        if a.json {
            println!("{}", serde_json::to_string_pretty(&s)?);
        }
    }
    Ok(())
}
