//! The window front end: winit events, progressive requests, the surface and the egui panel.
//!
//! Mouse: left drag orbits, right (or shift + left) drag pans, the wheel zooms. Keys: `r`
//! resets the view, `f` fits what the transfer function shows, `s` saves the view (PNG, EXR,
//! scene TOML, colormap JSON), `c` saves the camera, `l` loads the camera file named in the
//! panel, `h` hides the panel, `q` or Escape quits.

use crate::panel::{self, PanelData};
use crate::present::{Gpu, Presenter};
use crate::server::{Msg, Rendered, Reply};
use crate::state::ViewState;
use crate::{screenshot, Client, Player, Start, Stats, Summary, ViewError, ViewOptions};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;
use winit::application::ApplicationHandler;
use winit::dpi::{PhysicalPosition, PhysicalSize};
use winit::event::{ElementState, MouseButton, MouseScrollDelta, WindowEvent};
use winit::event_loop::{ActiveEventLoop, ControlFlow, EventLoop};
use winit::keyboard::{Key, ModifiersState};
use winit::platform::x11::EventLoopBuilderExtX11;
use winit::window::{Window, WindowId};

struct Surface {
    window: Arc<Window>,
    surface: wgpu::Surface<'static>,
    config: wgpu::SurfaceConfiguration,
    gpu: Gpu,
    presenter: Presenter,
    egui_state: egui_winit::State,
    egui_renderer: egui_wgpu::Renderer,
}

/// The panel's width in points.
const PANEL_PT: f32 = 320.0;

struct App<'a> {
    opts: &'a ViewOptions,
    start: Start,
    tx: std::sync::mpsc::Sender<Msg>,
    next_id: u64,
    state: ViewState,
    home: ViewState,
    ui: Option<Surface>,
    egui_ctx: egui::Context,
    panel: PanelData,
    show_panel: bool,
    /// (id, reduce, sent at) of the frame in flight.
    in_flight: Option<(u64, u32, Instant)>,
    /// The state and reduction the view texture shows.
    shown: Option<(ViewState, u32)>,
    /// When the state last changed (the time to full quality counts from it).
    changed_at: Instant,
    last_full: Option<Rendered>,
    player: Option<Player>,
    hold_until: Option<Instant>,
    drag: Option<(MouseButton, PhysicalPosition<f64>)>,
    cursor: PhysicalPosition<f64>,
    mods: ModifiersState,
    stats: Stats,
    error: Option<ViewError>,
    done: bool,
}

pub(crate) fn run(start: Start, client: Client, opts: &ViewOptions) -> Result<Summary, ViewError> {
    let event_loop = EventLoop::<Reply>::with_user_event()
        .with_any_thread(true)
        .build()
        .map_err(|e| ViewError::Window(format!("no display (use --headless): {e}")))?;
    let proxy = event_loop.create_proxy();
    let Client { tx, rx, next_id } = client;
    // Replies wake the event loop: the window never waits on a frame in flight.
    std::thread::Builder::new()
        .name("shellmarch-view-replies".into())
        .spawn(move || {
            for r in rx {
                if proxy.send_event(r).is_err() {
                    break;
                }
            }
        })
        .map_err(|e| ViewError::Window(e.to_string()))?;
    let player = match &opts.script {
        Some((s, path)) => Some(Player::new(
            &start.state,
            s.frames(&start.state, path)?,
            opts.screenshot.is_some(),
            opts.reduce,
        )),
        None => None,
    };
    if let Some(d) = &opts.screenshot {
        std::fs::create_dir_all(d).map_err(|e| ViewError::Write {
            path: d.clone(),
            message: e.to_string(),
        })?;
    }
    let mut app = App {
        opts,
        panel: PanelData::new(&start.state, &opts.save_dir),
        state: start.state.clone(),
        home: start.state.clone(),
        start,
        tx,
        next_id,
        ui: None,
        egui_ctx: egui::Context::default(),
        show_panel: true,
        in_flight: None,
        shown: None,
        changed_at: Instant::now(),
        last_full: None,
        player,
        hold_until: None,
        drag: None,
        cursor: PhysicalPosition::new(0.0, 0.0),
        mods: ModifiersState::empty(),
        stats: Stats::default(),
        error: None,
        done: false,
    };
    event_loop
        .run_app(&mut app)
        .map_err(|e| ViewError::Window(e.to_string()))?;
    let _ = app.tx.send(Msg::Quit);
    if let Some(e) = app.error {
        return Err(e);
    }
    let adapter = app
        .ui
        .as_ref()
        .map(|u| u.gpu.adapter_info.clone())
        .unwrap_or_default();
    Ok(app.stats.summary(&app.start.info, &adapter, &app.state))
}

impl App<'_> {
    fn fail(&mut self, el: &ActiveEventLoop, e: ViewError) {
        if self.error.is_none() {
            self.error = Some(e);
        }
        self.done = true;
        el.exit();
    }

    /// The panel's width in pixels (0 when hidden).
    fn panel_px(&self) -> u32 {
        let scale = self
            .ui
            .as_ref()
            .map(|u| u.window.scale_factor())
            .unwrap_or(1.0);
        if self.show_panel {
            (PANEL_PT as f64 * scale).round() as u32
        } else {
            0
        }
    }

    /// Interactive: the frame size follows the window's picture area (right of the panel).
    fn follow_window(&mut self) {
        let Some(ui) = self.ui.as_ref() else {
            return;
        };
        if self.player.is_some() {
            return;
        }
        let sz = ui.window.inner_size();
        let w = sz.width.saturating_sub(self.panel_px());
        if w > 0 && sz.height > 0 {
            let mut s = self.state.clone();
            (s.width, s.height) = (w, sz.height);
            self.changed(s);
        }
    }

    fn open(&mut self, el: &ActiveEventLoop) -> Result<(), ViewError> {
        // A script keeps the scene's size (the window shows it letterboxed); interactive views
        // get a picture area of at least 640 x 480, which the frame size then follows.
        let (w, h) = if self.player.is_some() {
            (self.state.width, self.state.height)
        } else {
            (self.state.width.max(640), self.state.height.max(480))
        };
        let size = PhysicalSize::new(w + self.panel_px(), h.max(480));
        let attrs = Window::default_attributes()
            .with_title(format!(
                "shellmarch view — {}",
                self.start.base.mesh.path.display()
            ))
            .with_inner_size(size);
        let window = Arc::new(
            el.create_window(attrs)
                .map_err(|e| ViewError::Window(e.to_string()))?,
        );
        let instance = Gpu::instance(self.opts.device.validation);
        let surface = instance
            .create_surface(window.clone())
            .map_err(|e| ViewError::Wgpu(format!("surface: {e}")))?;
        let gpu = Gpu::new(instance, Some(&surface), &self.start.info.device)?;
        let caps = surface.get_capabilities(&gpu.adapter);
        // The frame's bytes are sRGB already, and egui draws in gamma space: a UNORM surface.
        let format = caps
            .formats
            .iter()
            .copied()
            .find(|f| !f.is_srgb())
            .or_else(|| caps.formats.first().copied())
            .ok_or_else(|| ViewError::Wgpu("the surface has no formats".into()))?;
        let size = window.inner_size();
        let config = wgpu::SurfaceConfiguration {
            usage: wgpu::TextureUsages::RENDER_ATTACHMENT,
            format,
            width: size.width.max(1),
            height: size.height.max(1),
            present_mode: wgpu::PresentMode::Fifo,
            desired_maximum_frame_latency: 2,
            alpha_mode: caps.alpha_modes[0],
            view_formats: vec![],
            color_space: wgpu::SurfaceColorSpace::Auto,
        };
        surface.configure(&gpu.device, &config);
        tracing::info!(
            "view: window {}x{}, surface {:?}",
            config.width,
            config.height,
            format
        );
        let presenter = Presenter::new(&gpu.device);
        let egui_state = egui_winit::State::new(
            self.egui_ctx.clone(),
            egui::ViewportId::ROOT,
            &window,
            Some(window.scale_factor() as f32),
            None,
            Some(gpu.device.limits().max_texture_dimension_2d as usize),
        );
        let egui_renderer = egui_wgpu::Renderer::new(&gpu.device, format, Default::default());
        self.ui = Some(Surface {
            window,
            surface,
            config,
            gpu,
            presenter,
            egui_state,
            egui_renderer,
        });
        Ok(())
    }

    fn send(&mut self, state: ViewState, reduce: u32) {
        self.next_id += 1;
        let _ = self.tx.send(Msg::Frame {
            id: self.next_id,
            state,
            reduce,
        });
        self.in_flight = Some((self.next_id, reduce, Instant::now()));
    }

    /// Asks for the next frame when none is in flight: the script's next, or (interactive)
    /// a reduced frame while the state differs from what is shown, the full frame once not.
    fn pump(&mut self, el: &ActiveEventLoop) {
        if self.in_flight.is_some() || self.ui.is_none() || self.done {
            return;
        }
        if let Some(p) = &self.player {
            if let Some(t) = self.hold_until {
                if Instant::now() < t {
                    el.set_control_flow(ControlFlow::WaitUntil(t));
                    return;
                }
                self.hold_until = None;
            }
            match p.next() {
                Some((s, r)) => {
                    let s = s.clone();
                    self.state = s.clone();
                    self.send(s, r);
                }
                None => {
                    self.done = true;
                    el.exit();
                }
            }
            return;
        }
        let want = match &self.shown {
            Some((s, 1)) if *s == self.state => None,
            Some((s, _)) if *s == self.state => Some(1),
            _ if self.shown.is_none() => Some(1),
            _ => Some(self.opts.reduce.max(1)),
        };
        if let Some(r) = want {
            self.send(self.state.clone(), r);
        }
    }

    fn on_frame(&mut self, el: &ActiveEventLoop, r: Rendered) {
        let Some((id, reduce, sent)) = self.in_flight else {
            return;
        };
        if r.id != id {
            return;
        }
        self.in_flight = None;
        let Some(ui) = self.ui.as_mut() else {
            return;
        };
        let size = (r.state.width, r.state.height);
        ui.presenter
            .show(&ui.gpu, &r.rgba8, r.width, r.height, size);
        let elapsed = sent.elapsed().as_secs_f64();
        if let Some(p) = self.player.as_mut() {
            let shown = p.shown(reduce, elapsed, &mut self.stats);
            if let (Some(n), Some(dir)) = (shown.shot, &self.opts.screenshot) {
                let res = ui
                    .presenter
                    .read_view(&ui.gpu)
                    .and_then(|f| screenshot(dir, n, f, self.opts.legend.then_some(&r.state)));
                if let Err(e) = res {
                    return self.fail(el, e);
                }
                self.stats.screenshots += 1;
            }
            if !shown.wait.is_zero() {
                self.hold_until = Some(Instant::now() + shown.wait);
            }
        } else if reduce > 1 {
            self.stats.moving.push(elapsed);
        } else {
            self.stats.frames += 1;
            // The opening frame (uploads, pipeline builds) is not a stop.
            if r.state == self.state && self.shown.is_some() {
                self.stats
                    .full_after_stop
                    .push(self.changed_at.elapsed().as_secs_f64());
            }
        }
        self.panel.frame(&r);
        self.shown = Some((r.state.clone(), reduce));
        if reduce == 1 {
            self.stats.lost = r.lost_segments;
            self.last_full = Some(r);
        }
        ui.window.request_redraw();
    }

    /// Takes `s` as the view if it differs and passes the checks; an edit that fails them is
    /// not taken and the panel says why.
    fn changed(&mut self, s: ViewState) {
        if s == self.state {
            return;
        }
        match s.check() {
            Ok(()) => {
                self.state = s;
                self.changed_at = Instant::now();
            }
            Err(e) => self.panel.message = format!("not applied: {e}"),
        }
    }

    fn key(&mut self, el: &ActiveEventLoop, key: &Key) {
        let Key::Character(c) = key else {
            if let Key::Named(winit::keyboard::NamedKey::Escape) = key {
                self.done = true;
                el.exit();
            }
            return;
        };
        match c.as_str() {
            "q" => {
                self.done = true;
                el.exit();
            }
            "r" => self.changed(self.home.clone()),
            "f" => {
                let _ = self.tx.send(Msg::VisibleBounds {
                    state: self.state.clone(),
                });
            }
            "h" => {
                self.show_panel = !self.show_panel;
                self.follow_window();
            }
            "c" => self.save_camera(),
            "l" => self.load_camera(),
            "s" => match &self.last_full {
                Some(r) => match crate::save_view(&self.opts.save_dir, &self.start.base, r) {
                    Ok(p) => {
                        self.panel.message = format!(
                            "saved {}",
                            p.with_extension("{png,exr,toml,json}").display()
                        )
                    }
                    Err(e) => self.panel.message = e.to_string(),
                },
                None => self.panel.message = "no full-quality frame to save yet".into(),
            },
            _ => {}
        }
    }

    /// Writes the camera to `camera_NNNN.toml` in the save folder; the panel's camera path
    /// follows it.
    fn save_camera(&mut self) {
        self.panel.message = match crate::save_camera(&self.opts.save_dir, &self.state) {
            Ok(p) => {
                self.panel.camera_path = p.display().to_string();
                format!("saved {}", p.display())
            }
            Err(e) => e.to_string(),
        };
    }

    /// Restores the camera of the panel's camera path (the frame size stays).
    fn load_camera(&mut self) {
        let p = PathBuf::from(self.panel.camera_path.trim());
        self.panel.message = match crate::load_camera(&p) {
            Ok(c) => {
                self.changed(self.state.with_camera(&c));
                format!("camera from {}", p.display())
            }
            Err(e) => e.to_string(),
        };
    }

    /// Replaces the transfer function's points and range with the panel's colormap file's.
    fn import_colormap(&mut self) {
        let p = PathBuf::from(self.panel.colormap_path.trim());
        self.panel.message = match crate::load_colormap(&p) {
            Ok((points, range)) => {
                let mut s = self.state.clone();
                (s.points, s.range) = (points, range);
                match s.check() {
                    Ok(()) => {
                        self.state = s;
                        self.changed_at = Instant::now();
                        format!("colormap from {}", p.display())
                    }
                    Err(e) => format!("{}: {e}", p.display()),
                }
            }
            Err(e) => e.to_string(),
        };
    }

    /// Writes the transfer function the renderer gets to the panel's colormap path.
    fn export_colormap(&mut self) {
        let p = PathBuf::from(self.panel.colormap_path.trim());
        let name = p.file_stem().unwrap_or_default().to_string_lossy();
        let text = crate::colormap::export(&self.state.render_points(), self.state.range, &name);
        self.panel.message = match std::fs::write(&p, text) {
            Ok(()) => format!("wrote {}", p.display()),
            Err(e) => format!("{}: {e}", p.display()),
        };
    }

    fn redraw(&mut self) -> Result<(), ViewError> {
        let Some(ui) = self.ui.as_mut() else {
            return Ok(());
        };
        let frame = match ui.surface.get_current_texture() {
            wgpu::CurrentSurfaceTexture::Success(f)
            | wgpu::CurrentSurfaceTexture::Suboptimal(f) => f,
            wgpu::CurrentSurfaceTexture::Timeout | wgpu::CurrentSurfaceTexture::Occluded => {
                return Ok(())
            }
            _ => {
                ui.surface.configure(&ui.gpu.device, &ui.config);
                ui.window.request_redraw();
                return Ok(());
            }
        };
        let target = frame
            .texture
            .create_view(&wgpu::TextureViewDescriptor::default());
        let device = &ui.gpu.device;
        let mut enc = device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("window"),
        });
        let px = if self.show_panel {
            (PANEL_PT * ui.window.scale_factor() as f32).round()
        } else {
            0.0
        };
        let area = [
            px,
            0.0,
            (ui.config.width as f32 - px).max(1.0),
            ui.config.height as f32,
        ];
        ui.presenter
            .draw_to(device, &mut enc, &target, ui.config.format, area);
        let mut edited = None;
        let mut fit = false;
        let mut files = panel::Files::default();
        if self.show_panel {
            let input = ui.egui_state.take_egui_input(&ui.window);
            let info = &self.start.info;
            let panel = &mut self.panel;
            let state = &self.state;
            let out = self.egui_ctx.run_ui(input, |root| {
                let act = panel::show(root, PANEL_PT, panel, state, info);
                if act.state.is_some() {
                    edited = act.state;
                }
                fit |= act.fit;
                files.or(act.files);
            });
            ui.egui_state
                .handle_platform_output(&ui.window, out.platform_output);
            let jobs = self.egui_ctx.tessellate(out.shapes, out.pixels_per_point);
            let screen = egui_wgpu::ScreenDescriptor {
                size_in_pixels: [ui.config.width, ui.config.height],
                pixels_per_point: out.pixels_per_point,
            };
            let mut textures = out.textures_delta;
            for (id, deltas) in textures.set.drain() {
                for delta in &deltas {
                    ui.egui_renderer
                        .update_texture(device, &ui.gpu.queue, id, delta);
                }
            }
            let extra =
                ui.egui_renderer
                    .update_buffers(device, &ui.gpu.queue, &mut enc, &jobs, &screen);
            {
                let pass = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
                    label: Some("panel"),
                    color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                        view: &target,
                        depth_slice: None,
                        resolve_target: None,
                        ops: wgpu::Operations {
                            load: wgpu::LoadOp::Load,
                            store: wgpu::StoreOp::Store,
                        },
                    })],
                    depth_stencil_attachment: None,
                    timestamp_writes: None,
                    occlusion_query_set: None,
                    multiview_mask: None,
                });
                ui.egui_renderer
                    .render(&mut pass.forget_lifetime(), &jobs, &screen);
            }
            for id in textures.free.drain() {
                ui.egui_renderer.free_texture(&id);
            }
            ui.gpu.queue.submit(extra.into_iter().chain([enc.finish()]));
        } else {
            ui.gpu.queue.submit([enc.finish()]);
        }
        ui.gpu.queue.present(frame);
        if let Some(s) = edited {
            self.changed(s);
        }
        if fit {
            let _ = self.tx.send(Msg::VisibleBounds {
                state: self.state.clone(),
            });
        }
        if files.save_camera {
            self.save_camera();
        }
        if files.load_camera {
            self.load_camera();
        }
        if files.import_colormap {
            self.import_colormap();
        }
        if files.export_colormap {
            self.export_colormap();
        }
        Ok(())
    }
}

impl ApplicationHandler<Reply> for App<'_> {
    fn resumed(&mut self, el: &ActiveEventLoop) {
        if self.ui.is_none() {
            if let Err(e) = self.open(el) {
                return self.fail(el, e);
            }
            self.pump(el);
        }
    }

    fn user_event(&mut self, el: &ActiveEventLoop, r: Reply) {
        match r {
            Reply::Frame(f) => self.on_frame(el, *f),
            Reply::Bounds(Some(b)) => {
                let mut s = self.state.clone();
                s.fit(&b);
                self.changed(s);
            }
            Reply::Bounds(None) => self.panel.message = "nothing is visible to fit".into(),
            Reply::Failed(e) => return self.fail(el, ViewError::Invalid(e)),
        }
        self.pump(el);
    }

    fn window_event(&mut self, el: &ActiveEventLoop, _id: WindowId, ev: WindowEvent) {
        let Some(ui) = self.ui.as_mut() else {
            return;
        };
        let consumed = self.show_panel && ui.egui_state.on_window_event(&ui.window, &ev).consumed;
        if self.show_panel {
            ui.window.request_redraw();
        }
        match ev {
            WindowEvent::CloseRequested => {
                self.done = true;
                el.exit();
            }
            WindowEvent::Resized(sz) => {
                ui.config.width = sz.width.max(1);
                ui.config.height = sz.height.max(1);
                ui.surface.configure(&ui.gpu.device, &ui.config);
                self.follow_window();
            }
            WindowEvent::RedrawRequested => {
                if let Err(e) = self.redraw() {
                    return self.fail(el, e);
                }
            }
            WindowEvent::ModifiersChanged(m) => self.mods = m.state(),
            WindowEvent::KeyboardInput { event, .. }
                if !consumed && event.state == ElementState::Pressed =>
            {
                self.key(el, &event.logical_key);
            }
            WindowEvent::MouseInput { state, button, .. }
                if !consumed || state == ElementState::Released =>
            {
                self.drag = (state == ElementState::Pressed).then_some((button, self.cursor));
            }
            WindowEvent::CursorMoved { position, .. } => {
                self.cursor = position;
                if let (Some((b, from)), true) = (self.drag, self.player.is_none()) {
                    let (dx, dy) = (position.x - from.x, position.y - from.y);
                    let mut s = self.state.clone();
                    let pan = b == MouseButton::Right
                        || (b == MouseButton::Left && self.mods.shift_key());
                    if pan {
                        s.pan(dx, dy);
                    } else if b == MouseButton::Left {
                        s.orbit(dx * 0.01, dy * 0.01);
                    }
                    self.drag = Some((b, position));
                    self.changed(s);
                }
            }
            WindowEvent::MouseWheel { delta, .. } if !consumed && self.player.is_none() => {
                let lines = match delta {
                    MouseScrollDelta::LineDelta(_, y) => y as f64,
                    MouseScrollDelta::PixelDelta(p) => p.y / 40.0,
                };
                let mut s = self.state.clone();
                s.zoom(0.9f64.powf(lines));
                self.changed(s);
            }
            _ => {}
        }
        self.pump(el);
    }
}
