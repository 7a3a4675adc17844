//! The egui panel: transfer function (control points over the field's histogram, opacity
//! scale, range, log-scale opacity), mode and step, backend and traversal, the last frame's
//! figures, a colour legend, camera and colormap files.

use crate::server::{Info, Rendered};
use crate::state::{colour_at, mode_name, ViewState};
use egui::{Color32, Pos2, Rect, Sense, Stroke, Vec2};
use shellmarch_render::scene::ModeKey;
use std::collections::BTreeMap;

/// What the panel keeps between frames.
pub struct PanelData {
    pub message: String,
    size: (u32, u32),
    reduce: u32,
    timings: BTreeMap<String, f64>,
    lost: u64,
    frags: (u32, f64),
    /// The step typed while "default" is off.
    step: f64,
    /// The camera file that load reads (the last one saved, or typed).
    pub camera_path: String,
    /// The ParaView colormap JSON that import reads and export writes.
    pub colormap_path: String,
}

/// File buttons pressed this pass.
#[derive(Default)]
pub struct Files {
    pub save_camera: bool,
    pub load_camera: bool,
    pub import_colormap: bool,
    pub export_colormap: bool,
}

impl Files {
    /// Adds the presses of `o`.
    pub fn or(&mut self, o: Files) {
        self.save_camera |= o.save_camera;
        self.load_camera |= o.load_camera;
        self.import_colormap |= o.import_colormap;
        self.export_colormap |= o.export_colormap;
    }
}

/// What the user changed this pass.
pub struct Action {
    pub state: Option<ViewState>,
    pub fit: bool,
    pub files: Files,
}

impl PanelData {
    pub fn new(s: &ViewState, save_dir: &std::path::Path) -> PanelData {
        PanelData {
            message: String::new(),
            size: (s.width, s.height),
            reduce: 1,
            timings: BTreeMap::new(),
            lost: 0,
            frags: (0, 0.0),
            step: s.step.unwrap_or(0.01),
            camera_path: String::new(),
            colormap_path: save_dir.join("colormap.json").display().to_string(),
        }
    }

    pub fn frame(&mut self, r: &Rendered) {
        self.size = (r.width, r.height);
        self.reduce = r.reduce;
        self.timings = r.timings.clone();
        self.lost = r.lost_segments;
        self.frags = (r.fragments_max, r.fragments_mean);
    }
}

fn c32(p: &[f64; 5], alpha: bool) -> Color32 {
    let b = |x: f64| (x.clamp(0.0, 1.0) * 255.0).round() as u8;
    Color32::from_rgba_unmultiplied(b(p[1]), b(p[2]), b(p[3]), if alpha { b(p[4]) } else { 255 })
}

/// Where the scalar `x` lies on the points' axis: s over `range`, linear, or logarithmic with
/// log-scale opacity (the axis the opacities are read on); `None` off a valid axis.
fn axis_position(x: f64, range: [f64; 2], log: bool) -> Option<f64> {
    let [lo, hi] = range;
    if !(hi > lo) {
        return None;
    }
    if log {
        (lo > 0.0).then(|| {
            if x > 0.0 {
                (x / lo).ln() / (hi / lo).ln()
            } else {
                f64::NEG_INFINITY
            }
        })
    } else {
        Some((x - lo) / (hi - lo))
    }
}

/// The transfer-function editor: histogram bars (log counts, each bin where its scalars lie on
/// the points' axis), the opacity curve, points dragged in s and opacity. Returns whether a
/// point moved.
fn tf_editor(
    ui: &mut egui::Ui,
    s: &mut ViewState,
    histogram: &[u64],
    field_range: (f64, f64),
) -> bool {
    let (rect, _) = ui.allocate_exact_size(Vec2::new(ui.available_width(), 110.0), Sense::hover());
    let painter = ui.painter_at(rect);
    painter.rect_filled(rect, 2.0, Color32::from_gray(24));
    let max = histogram.iter().copied().max().unwrap_or(0).max(1) as f64;
    let n = histogram.len().max(1) as f32;
    let fw = (field_range.1 - field_range.0) as f32;
    for (k, &c) in histogram.iter().enumerate() {
        let h = ((1.0 + c as f64).ln() / (1.0 + max).ln()) as f32 * rect.height();
        let at = |j: usize| {
            let x = field_range.0 + (fw * j as f32 / n) as f64;
            axis_position(x, s.range, s.log_opacity).unwrap_or(j as f64 / n as f64)
        };
        let (a, b) = (
            at(k).clamp(0.0, 1.0) as f32,
            at(k + 1).clamp(0.0, 1.0) as f32,
        );
        if b <= a {
            continue;
        }
        let x0 = rect.left() + rect.width() * a;
        let x1 = rect.left() + rect.width() * b;
        painter.rect_filled(
            Rect::from_min_max(
                Pos2::new(x0, rect.bottom() - h),
                Pos2::new(x1, rect.bottom()),
            ),
            0.0,
            Color32::from_gray(70),
        );
    }
    let to_screen = |p: &[f64; 5]| {
        Pos2::new(
            rect.left() + rect.width() * p[0] as f32,
            rect.bottom() - rect.height() * p[4].clamp(0.0, 1.0) as f32,
        )
    };
    let line: Vec<Pos2> = s.points.iter().map(to_screen).collect();
    painter.add(egui::Shape::line(line, Stroke::new(1.5, Color32::WHITE)));
    let mut moved = false;
    let n_points = s.points.len();
    for i in 0..n_points {
        let pos = to_screen(&s.points[i]);
        let id = ui.scope_id().with(("tf point", i));
        let r = ui.interact(
            Rect::from_center_size(pos, Vec2::splat(12.0)),
            id,
            Sense::drag(),
        );
        if r.dragged() {
            let d = r.drag_delta();
            let lo = if i == 0 { 0.0 } else { s.points[i - 1][0] };
            let hi = if i + 1 == n_points {
                1.0
            } else {
                s.points[i + 1][0]
            };
            let p = &mut s.points[i];
            p[0] = (p[0] + (d.x / rect.width()) as f64).clamp(lo, hi);
            p[4] = (p[4] - (d.y / rect.height()) as f64).clamp(0.0, 1.0);
            moved = true;
        }
        painter.circle(
            pos,
            5.0,
            c32(&s.points[i], false),
            Stroke::new(1.0, Color32::BLACK),
        );
    }
    moved
}

/// The colour legend: the colour and opacity over the range, with its end values.
fn legend(ui: &mut egui::Ui, s: &ViewState, field: &str) {
    let (rect, _) = ui.allocate_exact_size(Vec2::new(ui.available_width(), 16.0), Sense::hover());
    let painter = ui.painter_at(rect);
    let steps = 64;
    for k in 0..steps {
        let x = (k as f64 + 0.5) / steps as f64;
        let c = colour_at(&s.points, x);
        let x0 = rect.left() + rect.width() * k as f32 / steps as f32;
        let x1 = rect.left() + rect.width() * (k + 1) as f32 / steps as f32;
        painter.rect_filled(
            Rect::from_min_max(Pos2::new(x0, rect.top()), Pos2::new(x1, rect.bottom())),
            0.0,
            c32(&c, false),
        );
    }
    ui.horizontal(|ui| {
        ui.label(format!("{:.4}", s.range[0]));
        ui.label(egui::RichText::new(field).strong());
        ui.with_layout(egui::Layout::right_to_left(egui::Align::Center), |ui| {
            ui.label(format!("{:.4}", s.range[1]));
        });
    });
}

/// Draws the panel; returns the state the user edited, if any.
pub fn show(
    root: &mut egui::Ui,
    width_pt: f32,
    data: &mut PanelData,
    state: &ViewState,
    info: &Info,
) -> Action {
    let mut s = state.clone();
    let mut fit = false;
    let mut files = Files::default();
    egui::Panel::left("shellmarch panel")
        .resizable(false)
        .exact_size(width_pt)
        .show(root, |ui| {
            egui::ScrollArea::vertical().show(ui, |ui| {
                ui.heading("shellmarch view");
                ui.label(format!(
                    "backend {} / traversal {} on {}",
                    info.backend, info.traversal, info.device
                ));
                ui.label(egui::RichText::new(&info.reason).small());
                ui.label(format!(
                    "{} elements on {} rank(s)",
                    info.elements, info.ranks
                ));
                ui.separator();
                ui.strong("Transfer function");
                tf_editor(ui, &mut s, &info.histogram, info.field_range);
                legend(ui, &s, &info.field);
                ui.horizontal(|ui| {
                    ui.label("range");
                    ui.add(
                        egui::DragValue::new(&mut s.range[0]).speed(
                            0.01 * (info.field_range.1 - info.field_range.0).abs().max(1e-12),
                        ),
                    );
                    ui.add(
                        egui::DragValue::new(&mut s.range[1]).speed(
                            0.01 * (info.field_range.1 - info.field_range.0).abs().max(1e-12),
                        ),
                    );
                });
                ui.add(
                    egui::Slider::new(&mut s.opacity_scale, 0.01..=100.0)
                        .logarithmic(true)
                        .text("opacity scale"),
                );
                let positive = s.range[0] > 0.0 && s.range[1] > s.range[0];
                ui.add_enabled(
                    positive || s.log_opacity,
                    egui::Checkbox::new(&mut s.log_opacity, "log-scale opacity"),
                )
                .on_hover_text(
                    "the points' opacities on a logarithmic scalar axis (colours stay linear); \
                     needs a positive range",
                );
                egui::CollapsingHeader::new("points [s, r, g, b, a]").show(ui, |ui| {
                    let mut remove = None;
                    let n = s.points.len();
                    for (i, p) in s.points.iter_mut().enumerate() {
                        ui.horizontal(|ui| {
                            for v in p.iter_mut() {
                                ui.add(
                                    egui::DragValue::new(v)
                                        .speed(0.005)
                                        .range(0.0..=1.0)
                                        .max_decimals(3),
                                );
                            }
                            if n > 1 && ui.small_button("x").clicked() {
                                remove = Some(i);
                            }
                        });
                    }
                    if let Some(i) = remove {
                        s.points.remove(i);
                    }
                    if ui.button("add point").clicked() {
                        let mid = colour_at(&s.points, 0.5);
                        s.points.push(mid);
                    }
                    s.points.sort_by(|a, b| a[0].total_cmp(&b[0]));
                });
                ui.separator();
                ui.horizontal(|ui| {
                    ui.label("mode");
                    egui::ComboBox::from_id_salt("mode")
                        .selected_text(mode_name(s.mode))
                        .show_ui(ui, |ui| {
                            for m in [
                                ModeKey::Volume,
                                ModeKey::Exact,
                                ModeKey::PathLength,
                                ModeKey::ElementCount,
                            ] {
                                ui.selectable_value(&mut s.mode, m, mode_name(m));
                            }
                        });
                });
                ui.horizontal(|ui| {
                    let mut default = s.step.is_none();
                    ui.checkbox(&mut default, "default step");
                    if !default {
                        let speed = data.step * 0.01;
                        ui.add(
                            egui::DragValue::new(&mut data.step)
                                .speed(speed)
                                .range(1e-9..=1e9),
                        );
                        s.step = Some(data.step);
                    } else {
                        s.step = None;
                    }
                });
                if ui.button("fit visible (f)").clicked() {
                    fit = true;
                }
                ui.separator();
                ui.strong("Files");
                ui.horizontal(|ui| {
                    ui.label("camera");
                    ui.add(egui::TextEdit::singleline(&mut data.camera_path).desired_width(220.0));
                });
                ui.horizontal(|ui| {
                    files.save_camera = ui.button("save camera (c)").clicked();
                    files.load_camera = ui.button("load camera (l)").clicked();
                });
                ui.horizontal(|ui| {
                    ui.label("colormap");
                    ui.add(
                        egui::TextEdit::singleline(&mut data.colormap_path).desired_width(200.0),
                    );
                });
                ui.horizontal(|ui| {
                    files.import_colormap = ui.button("import ParaView JSON").clicked();
                    files.export_colormap = ui.button("export").clicked();
                });
                ui.separator();
                ui.strong("Last frame");
                ui.label(format!(
                    "{}x{}{}",
                    data.size.0,
                    data.size.1,
                    if data.reduce > 1 {
                        format!(" (1/{} while moving)", data.reduce)
                    } else {
                        " (full quality)".into()
                    }
                ));
                ui.label(format!(
                    "fragments per pixel: max {} mean {:.2}",
                    data.frags.0, data.frags.1
                ));
                ui.label(format!("lost segments: {}", data.lost));
                for (k, v) in &data.timings {
                    ui.label(format!("{k}: {:.1} ms", v * 1e3));
                }
                ui.separator();
                ui.label("drag: orbit · right/shift drag: pan · wheel: zoom");
                ui.label("r reset · f fit · s save · c/l camera · h panel · q quit");
                if !data.message.is_empty() {
                    ui.label(egui::RichText::new(&data.message).italics());
                }
            });
        });
    Action {
        state: (s != *state).then_some(s),
        fit,
        files,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_bins_sit_where_their_scalars_are_on_the_axis() {
        // Linear over [2, 6]: the scalar 3 is a quarter along; outside the range, off the ends.
        assert_eq!(axis_position(3.0, [2.0, 6.0], false), Some(0.25));
        assert_eq!(axis_position(8.0, [2.0, 6.0], false), Some(1.5));
        // Logarithmic over [1, 100]: the scalar 10 is halfway (1e-15: rounding of ln).
        let t = axis_position(10.0, [1.0, 100.0], true).unwrap();
        assert!((t - 0.5).abs() < 1e-15, "{t}");
        assert_eq!(
            axis_position(-1.0, [1.0, 100.0], true),
            Some(f64::NEG_INFINITY)
        );
        // No axis: an empty range, or a log axis over a non-positive range.
        assert_eq!(axis_position(1.0, [2.0, 2.0], false), None);
        assert_eq!(axis_position(1.0, [0.0, 2.0], true), None);
    }
}
