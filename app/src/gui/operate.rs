//! The operator's tab: pick a checkpoint, start and stop a recorded rollout, see at a glance who
//! is in control, take over by holding a teleop key (Space, or a foot pedal mapped to it), and
//! deploy another checkpoint into the running policy without stopping the rig, or roll out a
//! policy served from another machine (`crease policy serve`). Checkpoints are loaded, and
//! servers connected to, on a worker thread; inference runs on the policy runner's thread.

use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, channel};
use std::time::{Duration, Instant};

use eframe::egui::{self, Color32, RichText};
use policy::DiffusionPolicy;
use policy::loss::Method;
use recorder::EpisodeSource;

use super::app::{CreaseApp, control_badge};
use super::record;
use super::service::{RecordingPlan, Request};
use drivers::RigChoice;
use recorder::{Catalog, CheckpointRow};
use workflows::live_session::LivePolicy;

/// How often the checkpoint index is re-read (training adds to it while the window is open).
const INDEX_REFRESH: Duration = Duration::from_secs(1);

/// What the operator asked to do with a loaded checkpoint.
pub(super) enum Purpose {
    Rollout,
    Deploy,
}

/// What a worker thread readied: a checkpoint loaded here, or a connected policy server.
pub(super) enum Loaded {
    Checkpoint(Box<DiffusionPolicy>, Purpose),
    Server(Box<LivePolicy>),
}

/// A checkpoint being loaded (or a server connected to) on a worker thread, by name.
type Loading = (String, Receiver<Result<Loaded, String>>);

/// How a policy server is named while it is connected to, and in errors.
const SERVER: &str = "the policy server at";

/// How long a served policy's chunk may take, by default, before the policy stops and the arms
/// hold: a chunk's actions last 0.8 s at the presets' rate.
const SERVER_DEADLINE_MS: u64 = 1000;

/// The Operate tab's own state.
#[derive(Default)]
pub struct OperateTab {
    pub folder: String,
    /// `HOST:PORT` of a policy server (`crease policy serve`).
    pub server: String,
    /// How long its chunks may take, milliseconds; 0 until the tab is first drawn.
    pub server_deadline_ms: u64,
    selected: Option<PathBuf>,
    loading: Option<Loading>,
    pub error: Option<String>,
    /// The checkpoints as last read from the dataset's catalog.
    index: Option<CheckpointIndex>,
    /// The dataset's catalog, kept open between refreshes of the list.
    catalog: Option<(PathBuf, Catalog)>,
}

/// What the dataset's catalog listed under the folder, and when it was read.
struct CheckpointIndex {
    dataset: PathBuf,
    folder: String,
    read_at: Instant,
    rows: Result<Vec<CheckpointRow>, String>,
}

impl OperateTab {
    /// Whether a checkpoint is being loaded on a worker thread.
    pub fn is_loading(&self) -> bool {
        self.loading.is_some()
    }

    /// The checkpoints `dataset`'s catalog lists under the folder, re-read once a second.
    fn entries(&mut self, dataset: &Path) -> Result<Vec<CheckpointRow>, String> {
        let stale = self.index.as_ref().is_none_or(|index| {
            index.dataset != dataset
                || index.folder != self.folder
                || index.read_at.elapsed() >= INDEX_REFRESH
        });
        if stale {
            let rows = self.list_checkpoints(dataset);
            self.index = Some(CheckpointIndex {
                dataset: dataset.to_path_buf(),
                folder: self.folder.clone(),
                read_at: Instant::now(),
                rows: rows.map_err(|e| format!("{e:#}")),
            });
        }
        self.index.as_ref().expect("just filled").rows.clone()
    }

    /// The checkpoints `dataset`'s catalog lists under the folder; none while it has no
    /// catalog. The catalog is opened once per dataset.
    fn list_checkpoints(&mut self, dataset: &Path) -> anyhow::Result<Vec<CheckpointRow>> {
        if self.catalog.as_ref().is_none_or(|(dir, _)| dir != dataset) {
            let file = dataset.join(recorder::dataset::CATALOG_FILE);
            if !file.is_file() {
                return Ok(Vec::new());
            }
            self.catalog = Some((dataset.to_path_buf(), Catalog::open(&file)?));
        }
        let (_, catalog) = self.catalog.as_ref().expect("opened above");
        workflows::checkpoints::listed_under(catalog, Path::new(&self.folder))
    }

    /// Forgets the cached index, so the next frame shows a change at once.
    pub(super) fn refresh(&mut self) {
        self.index = None;
    }
}

/// The checkpoint folder of a dataset: `DATASET/checkpoints`.
pub fn default_folder(dataset: &Path) -> String {
    dataset.join("checkpoints").display().to_string()
}

/// Draws the tab.
pub fn show(app: &mut CreaseApp, ui: &mut egui::Ui) {
    if app.operate.folder.is_empty() {
        // Inside the dataset, not wherever crease happened to be started.
        app.operate.folder = default_folder(&app.settings.dataset);
    }
    record::keyboard_teleop(app, ui.ctx());
    egui::Panel::left("operate_side")
        .resizable(true)
        .default_size(360.0)
        .show(ui, |ui| {
            egui::ScrollArea::vertical().show(ui, |ui| {
                control_panel(app, ui);
                ui.separator();
                checkpoint_list(app, ui);
            })
        });
    egui::CentralPanel::default_margins().show(ui, |ui| record::camera_grid(app, ui));
}

fn control_panel(app: &mut CreaseApp, ui: &mut egui::Ui) {
    let snapshot = app.snapshot.clone();
    let (text, color) = control_badge(&snapshot);
    egui::Frame::new()
        .fill(color)
        .inner_margin(10.0)
        .corner_radius(6.0)
        .show(ui, |ui| {
            ui.label(
                RichText::new(text)
                    .size(26.0)
                    .strong()
                    .color(Color32::BLACK),
            );
        });
    match &snapshot.rollout {
        Some(rollout) => {
            ui.label(RichText::new(format!("takeovers: {}", rollout.takeovers)).size(20.0));
            ui.label(format!(
                "running {} in {} · {} chunks · {} actions queued",
                rollout.checkpoint, rollout.precision, rollout.chunks, rollout.queued
            ));
            if let Some(recording) = &snapshot.recording {
                ui.label(
                    RichText::new(format!("recording rollout {}", recording.id))
                        .color(Color32::LIGHT_RED),
                );
            }
            if ui
                .button(RichText::new("Stop rollout").size(16.0))
                .clicked()
            {
                app.request(Request::StopRollout);
            }
        }
        None => {
            ui.label("No rollout running.");
        }
    }
    ui.label(
        RichText::new(
            "Take over: hold Space (or a pedal mapped to it), or drive with W/A/S/D, R/F, Q/E, \
             hold G to grip. Release to hand back: the policy restarts from fresh observations.",
        )
        .weak(),
    );
}

/// The checkpoints of the folder with their method, data, held-out metric and simulator score;
/// pick one to start a rollout with or deploy into the running policy.
pub(super) fn checkpoint_list(app: &mut CreaseApp, ui: &mut egui::Ui) {
    ui.heading("Checkpoints");
    super::views::text_field(ui, "Folder", &mut app.operate.folder);
    let dataset = app.settings.dataset.clone();
    let entries = match app.operate.entries(&dataset) {
        Ok(entries) if entries.is_empty() => {
            ui.label(format!(
                "No checkpoints in {} yet: train one in the Retrain tab, or with \
                 `crease train --dataset DIR --out {}`.",
                app.operate.folder, app.operate.folder
            ));
            entries
        }
        Ok(entries) => entries,
        Err(error) => {
            ui.label(RichText::new(error).color(Color32::LIGHT_RED));
            Vec::new()
        }
    };
    egui::Grid::new("checkpoints").striped(true).show(ui, |ui| {
        for heading in ["checkpoint", "method", "data", "held-out", "sim score"] {
            ui.label(RichText::new(heading).strong());
        }
        ui.end_row();
        for row in &entries {
            let path = PathBuf::from(&row.checkpoint.path);
            let entry = &row.checkpoint;
            let selected = app.operate.selected.as_ref() == Some(&path);
            if ui.selectable_label(selected, short_name(&path)).clicked() {
                app.operate.selected = Some(path);
            }
            ui.label(method_label(entry));
            ui.label(format!(
                "{} episodes{}",
                row.training_items,
                entry
                    .preference
                    .as_ref()
                    .map(|p| format!(" · {p}"))
                    .unwrap_or_default()
            ));
            ui.label(
                match (entry.validation_loss, entry.validation_reward_margin) {
                    (_, Some(margin)) => format!("margin {margin:+.3}"),
                    (Some(loss), None) => format!("loss {loss:.4}"),
                    (None, None) => "not measured".into(),
                },
            );
            ui.label(row.evaluation.as_ref().map_or("not evaluated".into(), |e| {
                format!("{:.2} ± {:.2} ({} runs)", e.score_mean, e.score_std, e.runs)
            }));
            ui.end_row();
        }
    });
    let running = app.snapshot.rollout.is_some();
    let selected_robot = (entries.iter())
        .find(|row| app.operate.selected.as_deref() == Some(Path::new(&row.checkpoint.path)))
        .and_then(|row| row.checkpoint.robot.clone());
    if let Some(robot) = &selected_robot {
        ui.label(
            RichText::new(format!(
                "This policy learnt robot {robot}'s state and action, not crease's arms: label \
                 and train its episodes here, deploy it on that robot."
            ))
            .color(Color32::LIGHT_RED),
        );
    }
    ui.horizontal(|ui| {
        ui.label("Inference in");
        for precision in policy::Precision::ALL {
            ui.radio_value(
                &mut app.settings.inference_precision,
                precision,
                precision.name(),
            );
        }
        ui.label(RichText::new("(bf16, int8: faster for the paper preset)").weak());
    });
    ui.horizontal(|ui| {
        let chosen = app
            .operate
            .selected
            .clone()
            .filter(|_| selected_robot.is_none());
        if ui
            .add_enabled(
                chosen.is_some() && !running && app.operate.loading.is_none(),
                egui::Button::new("Start rollout"),
            )
            .clicked()
        {
            load(
                app,
                chosen.clone().expect("enabled only with a choice"),
                Purpose::Rollout,
            );
        }
        if ui
            .add_enabled(
                chosen.is_some() && running && app.operate.loading.is_none(),
                egui::Button::new("Deploy to the running policy"),
            )
            .clicked()
        {
            load(
                app,
                chosen.expect("enabled only with a choice"),
                Purpose::Deploy,
            );
        }
    });
    ui.horizontal(|ui| {
        super::views::text_field(ui, "Policy server", &mut app.operate.server);
        if app.operate.server_deadline_ms == 0 {
            app.operate.server_deadline_ms = SERVER_DEADLINE_MS;
        }
        ui.add(
            egui::DragValue::new(&mut app.operate.server_deadline_ms)
                .range(10..=60_000)
                .suffix(" ms"),
        )
        .on_hover_text("How long a chunk may take before the policy stops and the arms hold");
        let address = app.operate.server.trim().to_string();
        if ui
            .add_enabled(
                !address.is_empty() && !running && app.operate.loading.is_none(),
                egui::Button::new("Start rollout from the server"),
            )
            .on_hover_text(
                "A policy served by `crease policy serve` on another machine; a chunk that \
                 takes longer than the deadline stops it and the arms hold.",
            )
            .clicked()
        {
            let deadline = Duration::from_millis(app.operate.server_deadline_ms);
            connect(app, address, deadline);
        }
    });
    if let Some((name, _)) = &app.operate.loading {
        ui.horizontal(|ui| {
            ui.spinner();
            ui.label(format!("loading {name}…"));
        });
    }
    if let Some(error) = &app.operate.error {
        ui.label(RichText::new(error).color(Color32::LIGHT_RED));
    }
}

fn start_rollout(app: &mut CreaseApp, policy: Box<LivePolicy>) {
    // Each simulated rollout starts on the next garment, as each evaluation run does: on the
    // scene left from before (its time limit spent while the operator trained, its cloth moved
    // by an earlier run) it would end within ticks or score that run.
    if matches!(app.settings.rig, RigChoice::Simulated { .. }) {
        record::next_scene(app);
    }
    app.request(Request::StartRollout {
        policy,
        plan: RecordingPlan {
            dataset: app.settings.dataset.clone(),
            operator: app.settings.operator.clone(),
            source: EpisodeSource::Rollout,
        },
    });
}

/// The method, step, network evaluations per chunk and origin of a listed checkpoint:
/// `ddpm · step 1000 · 10 DDIM steps`, `distill · step 2000 · 1 step a chunk`,
/// `ddpm · step 2000 · 10 DDIM steps of 2 networks · guided away from the losers at 1`, with
/// `· LeRobot` for one `lerobot-train` wrote and the robot of one that learnt a robot crease
/// does not drive.
pub(super) fn method_label(entry: &recorder::CheckpointEntry) -> String {
    let mut label = format!("{} · step {}", entry.method, entry.step);
    match (
        entry.method == Method::Distill.name(),
        entry.network_evaluations,
        entry.loser_guidance,
    ) {
        (true, Some(1), _) => label.push_str(" · 1 step a chunk"),
        (true, Some(k), _) => label.push_str(&format!(" · {k} steps a chunk")),
        (false, Some(k), None) => label.push_str(&format!(" · {k} DDIM steps")),
        (false, Some(k), Some(weight)) => label.push_str(&format!(
            " · {} DDIM steps of 2 networks · guided away from the losers at {weight}",
            k / 2
        )),
        (_, None, _) => {}
    }
    if entry.preset.starts_with(policy::lerobot::PRESET_PREFIX) {
        label.push_str(" · LeRobot");
    }
    if let Some(robot) = &entry.robot {
        label.push_str(&format!(" · robot {robot}"));
    }
    label
}

/// A checkpoint's run folder and name (`ddpm-pref_1-2/best`): what tells checkpoints apart.
pub(super) fn short_name(path: &Path) -> String {
    let tail: Vec<_> = path.components().rev().take(2).collect();
    tail.into_iter()
        .rev()
        .collect::<PathBuf>()
        .display()
        .to_string()
}

/// The checkpoint picked in the list, if any.
pub(super) fn selected(app: &CreaseApp) -> Option<&Path> {
    app.operate.selected.as_deref()
}

/// Loads a checkpoint on a worker thread, then starts a rollout with it or deploys it.
pub(super) fn load(app: &mut CreaseApp, dir: PathBuf, purpose: Purpose) {
    let (done, result) = channel();
    let name = dir.display().to_string();
    let precision = app.settings.inference_precision;
    std::thread::spawn(move || {
        let device = policy::device::select_device();
        let loaded = policy::checkpoint::load(&dir, device)
            .map(|(mut policy, _)| {
                policy.prepare_for_inference(precision);
                Loaded::Checkpoint(Box::new(policy), purpose)
            })
            .map_err(|e| format!("{e:#}"));
        let _ = done.send(loaded);
    });
    app.operate.loading = Some((name, result));
    app.operate.error = None;
}

/// Connects to a policy server on a worker thread, then starts a rollout with it.
fn connect(app: &mut CreaseApp, address: String, deadline: Duration) {
    let (done, result) = channel();
    let name = format!("{SERVER} {address}");
    std::thread::spawn(move || {
        let connected = LivePolicy::remote(&address, deadline)
            .map(|policy| Loaded::Server(Box::new(policy)))
            .map_err(|e| format!("{e:#}"));
        let _ = done.send(connected);
    });
    app.operate.loading = Some((name, result));
    app.operate.error = None;
}

/// Hands a loaded checkpoint to the rig service (rollout or deploy), or shows why it failed.
pub(super) fn poll_loading(app: &mut CreaseApp) {
    let Some((name, result)) = &app.operate.loading else {
        return;
    };
    let Ok(loaded) = result.try_recv() else {
        return;
    };
    let name = name.clone();
    app.operate.loading = None;
    if app.closing {
        // A rollout or deployment asked for before the close is not started after it.
        return;
    }
    match loaded {
        Ok(Loaded::Checkpoint(policy, Purpose::Rollout)) => {
            start_rollout(app, Box::new(LivePolicy::start(*policy, name)))
        }
        Ok(Loaded::Server(policy)) => start_rollout(app, policy),
        Ok(Loaded::Checkpoint(policy, Purpose::Deploy)) => app.request(Request::Deploy {
            policy,
            checkpoint: name,
        }),
        Err(error) if name.starts_with(SERVER) => {
            app.operate.error = Some(format!(
                "cannot reach {name}: {error}. Is `crease policy serve` running there?"
            ))
        }
        Err(error) => {
            app.operate.error = Some(format!(
                "cannot load {name}: {error}. Pick another checkpoint or retrain."
            ))
        }
    }
}
