//! The window: tabs for the four jobs, the always-visible e-stop, the status bar, and the glue
//! between the GUI and the rig service.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, channel};
use std::time::{Duration, Instant};

use eframe::egui::{self, Color32, Key, RichText};
use rig::ControlSource;

use super::GuiArgs;
use super::annotate::AnnotateTab;
use super::keys;
use super::operate::OperateTab;
use super::record::RecordTab;
use super::retrain::RetrainTab;
use super::service::{Request, RigService, ServiceRequest, Snapshot};
use super::settings::{Settings, Tab};
use super::views::CameraTextures;
use crate::rerun_stream::RigStream;
use drivers::RigChoice;

/// The e-stop key, shown on the button.
pub const ESTOP_KEY: Key = Key::Escape;
/// Clears a latched e-stop (the teleop crate's keyboard binding too).
pub const CLEAR_ESTOP_KEY: Key = Key::Enter;

/// The crease window's state.
pub struct CreaseApp {
    pub(super) settings: Settings,
    pub(super) service: Option<RigService>,
    /// Why the rig service could not start, with what to do.
    pub(super) service_error: Option<String>,
    pub(super) snapshot: Arc<Snapshot>,
    pub(super) textures: CameraTextures,
    pub(super) record: RecordTab,
    pub(super) annotate: AnnotateTab,
    pub(super) operate: OperateTab,
    pub(super) retrain: RetrainTab,
    /// Garments and preferences offered by the simulator, for the selectors.
    pub(super) tasks: Vec<(String, Vec<(String, String)>)>,
    fps: FpsMeter,
    /// A connection to the Rerun viewer being made on a worker thread.
    rerun_connecting: Option<Receiver<anyhow::Result<RigStream>>>,
    /// Why the last attempt to stream to Rerun failed.
    rerun_error: Option<String>,
    args: GuiArgs,
    started: Instant,
    screenshot: Option<ScreenshotState>,
    /// Whether the key help (`?`) is open.
    key_help: bool,
    /// The window was asked to close and waits for its worker threads.
    pub(super) closing: bool,
}

struct ScreenshotState {
    path: PathBuf,
    requested: bool,
    done: Arc<AtomicBool>,
}

impl CreaseApp {
    /// The window's state, with the rig service started on the remembered (or given) rig.
    pub fn new(cc: &eframe::CreationContext<'_>, args: GuiArgs, tab: Option<Tab>) -> Self {
        let mut settings = Settings::load(cc.storage);
        if let Some(tab) = tab {
            settings.tab = tab;
        }
        if let Some(dataset) = &args.dataset {
            settings.dataset = dataset.clone();
        }
        if let Some(spec) = &args.rig {
            settings.rig = RigChoice::from(spec.clone());
        }
        let (tasks, tasks_error) = match drivers::simulated_tasks() {
            Ok(tasks) => (tasks, None),
            Err(error) => (Vec::new(), Some(format!("{error:#}"))),
        };
        let ctx = cc.egui_ctx.clone();
        let (service, service_error) =
            match RigService::start(settings.rig.clone(), move || ctx.request_repaint()) {
                Ok(service) => (Some(service), tasks_error),
                Err(error) => (
                    None,
                    Some(format!(
                        "{error:#}. Restart crease; if it happens again, report it."
                    )),
                ),
            };
        let screenshot = args.screenshot.clone().map(|path| ScreenshotState {
            path,
            requested: false,
            done: Arc::new(AtomicBool::new(false)),
        });
        let mut operate = OperateTab::default();
        operate.folder = match &args.checkpoints {
            Some(dir) => dir.display().to_string(),
            None => super::operate::default_folder(&settings.dataset),
        };
        CreaseApp {
            settings,
            service,
            service_error,
            snapshot: Arc::new(Snapshot::empty()),
            textures: CameraTextures::default(),
            record: RecordTab::default(),
            annotate: AnnotateTab::default(),
            operate,
            retrain: RetrainTab::default(),
            tasks,
            fps: FpsMeter::new(),
            rerun_connecting: None,
            rerun_error: None,
            args,
            started: Instant::now(),
            key_help: false,
            closing: false,
            screenshot,
        }
    }

    /// Where *Stream to Rerun* and *Open in Rerun* send to.
    pub(super) fn rerun_viewer(&self) -> std::net::SocketAddr {
        self.args
            .rerun
            .unwrap_or_else(crate::rerun_stream::default_viewer)
    }

    /// Sends a request to the rig service, if it runs.
    pub(super) fn request(&self, request: impl Into<ServiceRequest>) {
        if let Some(service) = &self.service {
            service.send(request);
        }
    }

    /// The e-stop, straight to the rig's hardware as well as through the service.
    fn emergency_stop(&self, reason: &str) {
        if let Some(service) = &self.service {
            service.emergency_stop(reason.into());
        }
    }

    /// The newest snapshot shown.
    #[cfg(test)]
    pub fn snapshot(&self) -> &Snapshot {
        &self.snapshot
    }

    fn top_bar(&mut self, ui: &mut egui::Ui) {
        ui.horizontal(|ui| {
            ui.heading("crease");
            ui.separator();
            for tab in Tab::ALL {
                let text = format!("{}  ({})", tab.title(), tab.role());
                if ui
                    .selectable_label(self.settings.tab == tab, RichText::new(text).size(16.0))
                    .clicked()
                {
                    self.settings.tab = tab;
                }
            }
            ui.with_layout(egui::Layout::right_to_left(egui::Align::Center), |ui| {
                self.estop_button(ui);
                if ui
                    .button(format!("Keys  ({})", keys::HELP_KEY.symbol_or_name()))
                    .clicked()
                {
                    self.key_help = !self.key_help;
                }
            });
        });
    }

    /// The clear button's label: clearing a hardware fault also re-runs the arms' start-up.
    fn clear_label(&self) -> &'static str {
        if self.snapshot.devices.iter().any(|d| d.fault.is_some()) {
            "Clear fault  (Enter)"
        } else {
            "Clear e-stop  (Enter)"
        }
    }

    fn estop_button(&mut self, ui: &mut egui::Ui) {
        let latched = self.snapshot.estop.is_some();
        if latched && ui.button(self.clear_label()).clicked() {
            self.request(Request::ClearEStop);
        }
        let text = RichText::new(if latched {
            "E-STOPPED"
        } else {
            "E-STOP  (Esc)"
        })
        .size(18.0)
        .strong()
        .color(Color32::WHITE);
        let button = egui::Button::new(text)
            .fill(Color32::from_rgb(200, 30, 30))
            .min_size(egui::vec2(150.0, 34.0));
        if ui.add(button).clicked() {
            self.emergency_stop("e-stop button");
        }
    }

    fn status_bar(&mut self, ui: &mut egui::Ui) {
        let snapshot = self.snapshot.clone();
        ui.horizontal(|ui| {
            let (text, color) = control_badge(&snapshot);
            ui.label(
                RichText::new(text)
                    .strong()
                    .color(Color32::BLACK)
                    .background_color(color),
            );
            ui.separator();
            match (&snapshot.rig, &snapshot.task) {
                (Some(rig), Some(task)) => {
                    ui.label(format!(
                        "rig: {} · {}/{}",
                        rig.name, task.garment, task.preference
                    ));
                }
                _ => {
                    ui.label("no rig open");
                }
            }
            ui.separator();
            ui.label(format!(
                "rig clock {:.1} s · control {:.1} Hz",
                snapshot.time_ns as f64 * 1e-9,
                snapshot.loop_hz
            ));
            if let Some(score) = snapshot.score {
                ui.separator();
                ui.label(format!("sim score {score:.2}"));
            }
            ui.separator();
            ui.label(format!("window {:.0} fps", self.fps.fps));
            if let Some(recording) = &snapshot.recording {
                ui.separator();
                ui.label(
                    RichText::new(format!(
                        "REC {}",
                        format_duration(recording.started.elapsed())
                    ))
                    .color(Color32::RED)
                    .strong(),
                );
            }
            ui.separator();
            ui.label(format!("dataset: {}", self.settings.dataset.display()));
            ui.separator();
            self.rerun_button(ui);
        });
    }

    /// Starts or stops streaming the live rig to a Rerun viewer; connecting runs on a worker.
    fn rerun_button(&mut self, ui: &mut egui::Ui) {
        if let Some(connecting) = &self.rerun_connecting
            && let Ok(result) = connecting.try_recv()
        {
            self.rerun_connecting = None;
            match result {
                Ok(stream) => {
                    self.rerun_error = None;
                    self.request(ServiceRequest::Rerun(Some(Box::new(stream))));
                }
                Err(error) => self.rerun_error = Some(format!("{error:#}")),
            }
        }
        if self.rerun_connecting.is_some() {
            ui.spinner();
            ui.label("connecting to Rerun…");
        } else if self.snapshot.rerun {
            if ui.button("Stop streaming to Rerun").clicked() {
                self.request(ServiceRequest::Rerun(None));
            }
        } else if ui
            .button("Stream to Rerun")
            .on_hover_text(format!(
                "Cameras, arms, who is in control and the predicted chunk, live, to the viewer on \
                 {}",
                crate::rerun_stream::VIEWER_ADDRESS
            ))
            .clicked()
        {
            let (sender, receiver) = channel();
            let viewer = self.rerun_viewer();
            std::thread::spawn(move || {
                let _ = sender.send(RigStream::connect("live rig", viewer));
            });
            self.rerun_connecting = Some(receiver);
        }
    }

    /// An error banner where the user looks, with what to do next.
    fn error_banner(&mut self, ui: &mut egui::Ui) {
        let errors: Vec<String> = [
            self.service_error.clone(),
            self.snapshot.error.clone(),
            self.rerun_error.clone(),
        ]
        .into_iter()
        .flatten()
        .collect();
        for error in errors {
            egui::Frame::new()
                .fill(Color32::from_rgb(90, 20, 20))
                .inner_margin(6.0)
                .corner_radius(4.0)
                .show(ui, |ui| {
                    ui.label(RichText::new(error).color(Color32::WHITE));
                });
        }
        if let Some(reason) = &self.snapshot.estop {
            egui::Frame::new()
                .fill(Color32::from_rgb(200, 30, 30))
                .inner_margin(6.0)
                .show(ui, |ui| {
                    ui.label(
                        RichText::new(format!(
                            "E-STOP latched ({reason}): the arms hold. Make the workspace safe, then press \"{}\".",
                            self.clear_label()
                        ))
                        .color(Color32::WHITE)
                        .strong(),
                    );
                });
        }
    }

    fn global_keys(&mut self, ctx: &egui::Context) {
        // The e-stop works even while a text field has focus.
        if ctx.input(|i| i.key_pressed(ESTOP_KEY)) {
            self.emergency_stop("e-stop key (Esc)");
        } else if self.snapshot.estop.is_some()
            && !ctx.egui_wants_keyboard_input()
            && ctx.input(|i| i.key_pressed(CLEAR_ESTOP_KEY))
        {
            self.request(Request::ClearEStop);
        }
    }

    /// Closing the window while a worker thread computes stops what can stop and closes once
    /// none computes: libtorch torn down at exit under a computing thread crashes the process
    /// (a segfault, closing during a `paper` run's first step), and a training run killed with
    /// it loses its steps since the last checkpoint and its place in the catalog.
    fn close_when_workers_end(&mut self, ctx: &egui::Context) {
        let requested = ctx.input(|i| i.viewport().close_requested());
        if !requested && !self.closing {
            return;
        }
        let mut busy = self.retrain.busy_with();
        if self.operate.is_loading() {
            busy.push("the checkpoint being loaded is read");
        }
        if requested && !busy.is_empty() {
            self.retrain.stop_for_close();
            self.closing = true;
            ctx.send_viewport_cmd(egui::ViewportCommand::CancelClose);
        }
        if !self.closing {
            return;
        }
        if busy.is_empty() {
            ctx.send_viewport_cmd(egui::ViewportCommand::Close);
            return;
        }
        egui::Modal::new(egui::Id::unique("closing")).show(ctx, |ui| {
            ui.horizontal(|ui| {
                ui.spinner();
                ui.label(RichText::new("Closing once").strong());
            });
            for what in busy {
                ui.label(what);
            }
        });
        ctx.request_repaint_after(Duration::from_millis(100));
    }

    fn screenshot_and_exit(&mut self, ctx: &egui::Context) {
        if let Some(after) = self.args.exit_after
            && self.started.elapsed().as_secs_f64() >= after
        {
            ctx.send_viewport_cmd(egui::ViewportCommand::Close);
        }
        let cameras_live = self
            .snapshot
            .rig
            .as_ref()
            .is_none_or(|rig| rig.cameras.is_empty() || !self.snapshot.frames.is_empty());
        let Some(shot) = &mut self.screenshot else {
            return;
        };
        if shot.done.load(Ordering::SeqCst) {
            ctx.send_viewport_cmd(egui::ViewportCommand::Close);
            return;
        }
        // Give the cameras and the layout a few seconds to settle before the picture.
        let delay = Duration::from_secs_f64(self.args.screenshot_delay.unwrap_or(4.0).max(0.0));
        if !shot.requested && cameras_live && self.started.elapsed() > delay {
            shot.requested = true;
            let path = shot.path.clone();
            let done = shot.done.clone();
            let repaint = ctx.clone();
            ctx.request_screenshot(move |image| {
                if let Err(error) = save_png(&path, &image) {
                    eprintln!("error: cannot save the screenshot: {error:#}");
                } else {
                    eprintln!("screenshot saved to {}", path.display());
                }
                done.store(true, Ordering::SeqCst);
                repaint.request_repaint();
            });
        }
        ctx.request_repaint();
    }
}

impl eframe::App for CreaseApp {
    fn ui(&mut self, ui: &mut egui::Ui, _frame: &mut eframe::Frame) {
        let ctx = ui.ctx().clone();
        if let Some(service) = &self.service {
            self.snapshot = service.latest().0;
        }
        self.global_keys(&ctx);
        if keys::help_pressed(&ctx) {
            self.key_help = !self.key_help;
        }
        keys::help_window(&ctx, &mut self.key_help);
        egui::Panel::top("tabs").show(ui, |ui| self.top_bar(ui));
        egui::Panel::bottom("status").show(ui, |ui| self.status_bar(ui));
        egui::CentralPanel::default_margins().show(ui, |ui| {
            self.error_banner(ui);
            match self.settings.tab {
                Tab::Record => super::record::show(self, ui),
                Tab::Annotate => super::annotate::show(self, ui),
                Tab::Operate => super::operate::show(self, ui),
                Tab::Retrain => super::retrain::show(self, ui),
            }
            // A checkpoint loads for whichever tab asked (Operate or Retrain).
            super::operate::poll_loading(self);
        });
        if self.fps.frame() && self.args.log_fps {
            eprintln!(
                "gui: {:.1} fps, {} cameras live at {} Hz, control {:.1} Hz, {} texture uploads",
                self.fps.fps,
                self.snapshot.frames.len(),
                self.snapshot
                    .camera_fps
                    .iter()
                    .map(|f| format!("{f:.1}"))
                    .collect::<Vec<_>>()
                    .join("/"),
                self.snapshot.loop_hz,
                self.textures.uploads,
            );
        }
        if self.args.log_fps {
            ctx.request_repaint();
        }
        self.screenshot_and_exit(&ctx);
        self.close_when_workers_end(&ctx);
    }

    fn save(&mut self, storage: &mut dyn eframe::Storage) {
        if self.screenshot.is_none() {
            self.settings.save(storage);
        }
    }

    fn on_exit(&mut self, _gl: Option<&eframe::glow::Context>) {
        // Joins the service thread, which finishes an episode being recorded.
        self.service = None;
    }
}

/// Who is in control, as a colour-coded badge.
pub fn control_badge(snapshot: &Snapshot) -> (String, Color32) {
    if snapshot.estop.is_some() {
        return ("  E-STOP: HOLD  ".into(), Color32::from_rgb(230, 60, 60));
    }
    match snapshot.in_control {
        ControlSource::Operator => (
            format!("  OPERATOR ({})  ", snapshot.mode.label()),
            Color32::from_rgb(90, 200, 110),
        ),
        ControlSource::Policy => ("  POLICY  ".into(), Color32::from_rgb(90, 160, 255)),
        ControlSource::Hold => ("  HOLD  ".into(), Color32::from_rgb(230, 200, 70)),
    }
}

/// `mm:ss.s`.
pub fn format_duration(d: Duration) -> String {
    let s = d.as_secs_f64();
    format!("{:02}:{:04.1}", (s / 60.0) as u64, s % 60.0)
}

/// Frames per second of the window, measured over each second.
struct FpsMeter {
    window_start: Instant,
    frames: u32,
    fps: f64,
}

impl FpsMeter {
    fn new() -> Self {
        FpsMeter {
            window_start: Instant::now(),
            frames: 0,
            fps: 0.0,
        }
    }

    /// Counts a frame; true when a new figure is ready.
    fn frame(&mut self) -> bool {
        self.frames += 1;
        let elapsed = self.window_start.elapsed().as_secs_f64();
        if elapsed >= 1.0 {
            self.fps = self.frames as f64 / elapsed;
            self.frames = 0;
            self.window_start = Instant::now();
            true
        } else {
            false
        }
    }
}

/// Writes an egui image as an RGBA PNG.
fn save_png(path: &std::path::Path, image: &egui::ColorImage) -> anyhow::Result<()> {
    use anyhow::Context as _;
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let file =
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut encoder = png::Encoder::new(
        std::io::BufWriter::new(file),
        image.size[0] as u32,
        image.size[1] as u32,
    );
    encoder.set_color(png::ColorType::Rgba);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().context("writing the PNG header")?;
    let bytes: Vec<u8> = image
        .pixels
        .iter()
        .flat_map(|c| c.to_srgba_unmultiplied())
        .collect();
    writer
        .write_image_data(&bytes)
        .context("writing the PNG pixels")?;
    Ok(())
}
