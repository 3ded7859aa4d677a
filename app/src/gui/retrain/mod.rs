//! The Retrain tab: pick a method and a preference, see the data it will use, train on a worker
//! thread with a progress bar and live plots, evaluate checkpoints in the simulator and deploy
//! one into the running policy. "Retrain from this loop" warm-starts from the deployed policy
//! with everything the catalog holds now (new demonstrations, takeover segments, labels).
//!
//! Training and evaluation are `crease train`'s and `crease eval`'s own code
//! ([`workflows::train`], [`workflows::evaluate`]); the GUI thread only reads the job's shared
//! progress.

mod compare;
mod estimate;
mod measured;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use eframe::egui::{self, Color32, RichText};
use egui_plot::{Legend, Line, Plot, PlotPoints};
use policy::Precision;
use policy::data::Outcome;
use policy::loss::Method;
use policy::train::{Progress, TrainSummary};
use recorder::Catalog;
use rig::task::TaskKey;

use super::app::{CreaseApp, control_badge};
use super::operate::{self, Purpose};
use super::record;
use drivers::RigChoice;
use workflows::evaluate::{self, EvalPlan};
use workflows::guide::{self, GuidedRun};
use workflows::train::{self, DataCounts, TrainObserver, TrainRequest};

use compare::{Baseline, SideBySide};
use estimate::{ModelSource, StepTimeKey, StepTimeProbe};

/// Presets a policy trained from scratch can use.
const PRESETS: [&str; 3] = ["lite", "lite-lowdim", "paper"];

/// How often the data counts are re-read from the catalog.
const COUNTS_REFRESH: Duration = Duration::from_secs(2);

/// Simulator runs per evaluation from the tab.
const EVAL_RUNS: u64 = 5;

/// Which frozen reference a preference method holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReferenceFrom {
    /// The checkpoint the run starts from: what came closest to DDPM in the measured comparison
    /// (KTO after a DDPM run, anchored to it).
    Start,
    /// The checkpoint folder typed in [`RetrainTab::reference`].
    Folder,
}

/// Where the weights of a new run come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StartFrom {
    /// A fresh policy of the chosen preset.
    Scratch,
    /// The checkpoint the live runner uses now ("retrain from this loop").
    Deployed,
    /// The checkpoint picked in the list.
    Selected,
}

/// The Retrain tab's own state.
pub struct RetrainTab {
    pub method: Method,
    pub preset: String,
    pub steps: usize,
    pub batch: usize,
    /// Number format of training (f32 or bf16).
    pub precision: Precision,
    pub start_from: StartFrom,
    /// Which frozen reference a preference method holds.
    pub reference_from: ReferenceFrom,
    /// The frozen reference's checkpoint folder, when it is not the start checkpoint.
    pub reference: String,
    /// Distillation: the student's network evaluations per chunk.
    pub student_steps: usize,
    /// DDPM: also train a model of the losers and guide the policy away from it at this
    /// weight (`None`: the policy alone).
    pub guidance: Option<f64>,
    counts: Option<(CountsKey, Instant, Result<DataCounts, String>)>,
    /// The dataset's catalog, kept open between refreshes of the counts.
    catalog: Option<(PathBuf, Catalog)>,
    job: Option<Job>,
    evaluation: Option<Job>,
    /// The step time the estimate before a run multiplies.
    step_time: StepTimeProbe,
    /// Simulator runs per checkpoint of a side-by-side evaluation.
    pub compare_runs: u64,
    side_by_side: Option<SideBySide>,
    /// The checkpoint the last run started from, if any: the comparison's baseline when no
    /// policy is deployed.
    started_from: Option<PathBuf>,
    pub error: Option<String>,
}

impl Default for RetrainTab {
    fn default() -> Self {
        RetrainTab {
            method: Method::Ddpm,
            preset: "lite".into(),
            steps: 2000,
            batch: policy::loss::BATCH_SIZE,
            precision: Precision::F32,
            start_from: StartFrom::Scratch,
            reference_from: ReferenceFrom::Start,
            reference: String::new(),
            student_steps: 1,
            guidance: None,
            counts: None,
            catalog: None,
            job: None,
            evaluation: None,
            step_time: StepTimeProbe::default(),
            compare_runs: compare::DEFAULT_RUNS,
            side_by_side: None,
            started_from: None,
            error: None,
        }
    }
}

impl RetrainTab {
    /// The guidance weight a run of the tab's choices uses: only DDPM that fine-tunes a
    /// checkpoint is guided (both models start from its weights).
    fn guidance_weight(&self) -> Option<f64> {
        let guidable = self.method == Method::Ddpm && self.start_from != StartFrom::Scratch;
        self.guidance.filter(|_| guidable)
    }

    /// Stops what can stop because the window is closing: training after its current step
    /// (it writes `last` and registers its checkpoints, which a run killed with the process
    /// would not) and evaluations before their next run.
    pub fn stop_for_close(&self) {
        for job in [&self.job, &self.evaluation].into_iter().flatten() {
            job.request_stop();
        }
        if let Some(side_by_side) = &self.side_by_side {
            side_by_side.stop();
        }
    }

    /// What the tab's worker threads still compute, in words; empty when none does.
    pub fn busy_with(&self) -> Vec<&'static str> {
        let running = |job: &Option<Job>| job.as_ref().is_some_and(|job| !job.finished());
        let comparing = self.side_by_side.as_ref().is_some_and(|s| !s.finished());
        [
            (running(&self.job), "training stops after its current step"),
            (
                running(&self.evaluation),
                "the evaluation stops after its run",
            ),
            (comparing, "the side-by-side evaluation stops after its run"),
            (self.step_time.measuring(), "the step-time measurement ends"),
        ]
        .into_iter()
        .filter_map(|(busy, what)| busy.then_some(what))
        .collect()
    }

    /// Steps the current training run has taken, if it has taken any.
    #[cfg(test)]
    pub fn steps_taken(&self) -> Option<usize> {
        self.job.as_ref()?.state().latest.map(|p| p.step)
    }

    /// How the last training run ended: its best checkpoint, or what went wrong; `None` while
    /// it runs or before the first.
    #[cfg(test)]
    pub fn outcome(&self) -> Option<Result<PathBuf, String>> {
        let state = self.job.as_ref()?.state();
        match state.outcome.clone()? {
            Ok(_) => Some(
                state
                    .best
                    .clone()
                    .ok_or_else(|| "no best checkpoint".into()),
            ),
            Err(error) => Some(Err(error)),
        }
    }
}

/// Dataset, garment and preference the counts were read for.
type CountsKey = (PathBuf, String, String);

/// A worker thread (training or evaluation) and what it shares with the window.
struct Job {
    stop: Arc<AtomicBool>,
    shared: Arc<Mutex<JobState>>,
    started: Instant,
}

/// What a worker reports.
#[derive(Default)]
struct JobState {
    /// Phase lines (device, data, model), newest last.
    log: Vec<String>,
    /// One point per step: step, loss, win-lose margin, implicit accuracy, held-out metric.
    curve: Vec<[f64; 5]>,
    latest: Option<Progress>,
    /// Training: episodes decoded of the episodes to decode.
    decoded: (usize, usize),
    /// Evaluation: runs done of runs.
    runs: (u64, u64),
    /// `Ok(line)` on success, `Err(what went wrong and what to do)`.
    outcome: Option<Result<String, String>>,
    /// The best checkpoint of a finished training run.
    best: Option<PathBuf>,
}

/// A training run's progress, kept for the window to draw.
struct JobObserver<'a>(&'a Mutex<JobState>);

impl JobObserver<'_> {
    fn lock(&self) -> std::sync::MutexGuard<'_, JobState> {
        self.0.lock().unwrap_or_else(|e| e.into_inner())
    }
}

impl TrainObserver for JobObserver<'_> {
    fn phase(&mut self, line: &str) {
        self.lock().log.push(line.to_string());
    }

    fn decoding(&mut self, done: usize, total: usize) {
        self.lock().decoded = (done, total);
    }

    fn step(&mut self, p: &Progress) {
        let mut state = self.lock();
        state.curve.push([
            p.step as f64,
            p.loss,
            p.reward_margin,
            p.implicit_accuracy,
            p.validation.unwrap_or(f64::NAN),
        ]);
        state.latest = Some(*p);
    }
}

impl Job {
    fn spawn(work: impl FnOnce(Arc<AtomicBool>, &Mutex<JobState>) + Send + 'static) -> Job {
        let stop = Arc::new(AtomicBool::new(false));
        let shared = Arc::new(Mutex::new(JobState::default()));
        let (thread_stop, thread_shared) = (stop.clone(), shared.clone());
        std::thread::spawn(move || {
            let ran = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                work(thread_stop, &thread_shared)
            }));
            // A worker that panicked still finishes: the window shows why, and can close.
            if let Err(payload) = ran {
                let mut state = thread_shared.lock().unwrap_or_else(|e| e.into_inner());
                state.outcome = Some(Err(format!(
                    "the worker stopped on an internal error: {}",
                    workflows::panics::message(payload.as_ref())
                )));
            }
        });
        Job {
            stop,
            shared,
            started: Instant::now(),
        }
    }

    fn state(&self) -> std::sync::MutexGuard<'_, JobState> {
        self.shared.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Asks the worker to end: training after its current step, an evaluation before its next
    /// run.
    fn request_stop(&self) {
        self.stop.store(true, Ordering::Relaxed);
    }

    fn finished(&self) -> bool {
        self.state().outcome.is_some()
    }
}

/// The garment and preference the tab evaluates in the simulator: the simulated rig's task;
/// none on a real rig, whose policies the simulator cannot run.
fn simulated_task(app: &CreaseApp) -> Option<TaskKey> {
    match &app.settings.rig {
        RigChoice::Simulated { .. } => Some(app.settings.rig.task()),
        RigChoice::Hardware { .. } => None,
    }
}

/// Draws the tab.
pub fn show(app: &mut CreaseApp, ui: &mut egui::Ui) {
    // The operator may watch training while a rollout runs: the takeover keys work here too.
    record::keyboard_teleop(app, ui.ctx());
    egui::Panel::left("retrain_side")
        .resizable(true)
        .default_size(380.0)
        .show(ui, |ui| {
            egui::ScrollArea::vertical().show(ui, |ui| {
                run_panel(app, ui);
                ui.separator();
                operate::checkpoint_list(app, ui);
                evaluation_panel(app, ui);
            })
        });
    egui::CentralPanel::default_margins().show(ui, |ui| plots(app, ui));
    if app.retrain.job.as_ref().is_some_and(|j| !j.finished())
        || app
            .retrain
            .evaluation
            .as_ref()
            .is_some_and(|j| !j.finished())
        || app
            .retrain
            .side_by_side
            .as_ref()
            .is_some_and(|c| !c.finished())
    {
        ui.ctx().request_repaint_after(Duration::from_millis(200));
    }
}

fn run_panel(app: &mut CreaseApp, ui: &mut egui::Ui) {
    ui.heading("Retrain");
    if app.snapshot.rollout.is_some() {
        let (text, color) = control_badge(&app.snapshot);
        ui.label(RichText::new(text).strong().color(color));
    }
    // The task on the table, the simulator's or the one chosen for the real rig.
    let TaskKey {
        garment,
        preference,
    } = app.settings.rig.task();
    let running = app.retrain.job.as_ref().is_some_and(|j| !j.finished());
    ui.add_enabled_ui(!running, |ui| {
        egui::Grid::new("retrain_options").show(ui, |ui| {
            ui.label("Method");
            egui::ComboBox::from_id_salt("retrain_method")
                .selected_text(app.retrain.method.name())
                .show_ui(ui, |ui| {
                    for method in Method::ALL.into_iter().chain([Method::Distill]) {
                        ui.selectable_value(&mut app.retrain.method, method, method.name());
                    }
                });
            ui.end_row();
            ui.label("Preference");
            ui.label(format!("{garment} / {preference} (the rig's task)"));
            ui.end_row();
            ui.label("Start from");
            ui.vertical(|ui| {
                let tab = &mut app.retrain;
                ui.radio_value(&mut tab.start_from, StartFrom::Scratch, "a new policy");
                ui.radio_value(
                    &mut tab.start_from,
                    StartFrom::Deployed,
                    "the deployed policy (retrain from this loop)",
                );
                ui.radio_value(
                    &mut tab.start_from,
                    StartFrom::Selected,
                    "the checkpoint picked below",
                );
            });
            ui.end_row();
            if app.retrain.start_from == StartFrom::Scratch {
                ui.label("Preset");
                egui::ComboBox::from_id_salt("retrain_preset")
                    .selected_text(app.retrain.preset.clone())
                    .show_ui(ui, |ui| {
                        for preset in PRESETS {
                            ui.selectable_value(&mut app.retrain.preset, preset.into(), preset);
                        }
                    });
                ui.end_row();
            }
            if app.retrain.method.is_preference() {
                ui.label("Reference");
                reference_choice(&mut app.retrain, ui);
                ui.end_row();
            }
            if app.retrain.method == Method::Ddpm {
                ui.label("Losers");
                guidance_choice(&mut app.retrain, ui);
                ui.end_row();
            }
            if app.retrain.method == Method::Distill {
                ui.label("Student steps");
                ui.horizontal(|ui| {
                    ui.add(egui::DragValue::new(&mut app.retrain.student_steps).range(1..=3));
                    ui.label(RichText::new("network evaluations per chunk; the teacher is the checkpoint it starts from").weak());
                });
                ui.end_row();
            }
            ui.label("Steps");
            ui.add(egui::DragValue::new(&mut app.retrain.steps).range(1..=1_000_000));
            ui.end_row();
            ui.label("Batch");
            ui.add(egui::DragValue::new(&mut app.retrain.batch).range(1..=1024));
            ui.end_row();
            ui.label("Precision");
            ui.horizontal(|ui| {
                for precision in [Precision::F32, Precision::Bf16] {
                    ui.radio_value(&mut app.retrain.precision, precision, precision.name());
                }
                ui.label(RichText::new("(bf16: faster for the paper preset)").weak());
            });
            ui.end_row();
        });
    });
    let method = app.retrain.method;
    let line = match app.retrain.guidance_weight() {
        Some(_) => format!("{}, guided: {}", method.name(), measured::GUIDED),
        None => format!("{}: {}", method.name(), measured::line(method)),
    };
    ui.label(RichText::new(line).weak())
        .on_hover_text(measured::MEASURED_ON);
    data_counts(app, ui, &garment, &preference);
    if !running {
        estimate_line(app, ui);
        ui.label(RichText::new(replaced_checkpoint(app)).weak());
    }
    ui.horizontal(|ui| {
        if running {
            if ui
                .button(RichText::new("Stop training").size(16.0))
                .clicked()
                && let Some(job) = &app.retrain.job
            {
                job.request_stop();
            }
        } else if ui
            .button(RichText::new("Start training").size(16.0))
            .clicked()
        {
            start_training(app, garment.clone(), preference.clone());
        }
    });
    training_status(app, ui);
    if let Some(error) = &app.retrain.error {
        ui.label(RichText::new(error).color(Color32::LIGHT_RED));
    }
}

/// The counts of what a run would train on, from the catalog, refreshed every two seconds.
fn data_counts(app: &mut CreaseApp, ui: &mut egui::Ui, garment: &str, preference: &str) {
    let key: CountsKey = (
        app.settings.dataset.clone(),
        garment.to_string(),
        preference.to_string(),
    );
    let stale = app
        .retrain
        .counts
        .as_ref()
        .is_none_or(|(k, at, _)| *k != key || at.elapsed() >= COUNTS_REFRESH);
    if stale {
        let file = key.0.join(recorder::dataset::CATALOG_FILE);
        let tab = &mut app.retrain;
        let mut open_error = None;
        if tab.catalog.as_ref().is_none_or(|(dir, _)| *dir != key.0) && file.is_file() {
            match Catalog::open(&file) {
                Ok(catalog) => tab.catalog = Some((key.0.clone(), catalog)),
                Err(error) => open_error = Some(error.to_string()),
            }
        }
        let counts = match (&tab.catalog, open_error) {
            (_, Some(error)) => Err(format!("{}: {error}", file.display())),
            (Some((dir, catalog)), None) if *dir == key.0 => {
                train::data_counts(catalog, Some(garment), preference)
                    .map_err(|e| format!("{}: {e:#}", file.display()))
            }
            _ => Err(format!("{} has no dataset yet", key.0.display())),
        };
        app.retrain.counts = Some((key, Instant::now(), counts));
    }
    match &app.retrain.counts.as_ref().expect("just filled").2 {
        Ok(c) => {
            ui.label(RichText::new("Data").strong());
            ui.label(format!(
                "winning: {} demonstrations, {} takeover segments (from {} rollouts)",
                c.winning_demonstrations, c.takeover_segments, c.winning_rollouts
            ));
            ui.label(format!(
                "losing: {} episodes · other episodes of the garment: {}",
                c.losing, c.other
            ));
            let reads_losers =
                app.retrain.method.is_preference() || app.retrain.guidance_weight().is_some();
            if reads_losers && c.losing == 0 {
                ui.label(
                    RichText::new("No losing episodes yet: label some in the Annotate tab.")
                        .color(Color32::YELLOW),
                );
            }
        }
        Err(error) => {
            ui.label(
                RichText::new(format!("{error}. Record some episodes first."))
                    .color(Color32::YELLOW),
            );
        }
    }
}

/// Starts a training run on a worker thread with the tab's choices.
fn start_training(app: &mut CreaseApp, garment: String, preference: String) {
    app.retrain.error = None;
    let init = match start_checkpoint(app) {
        Ok(init) => init,
        Err(error) => {
            app.retrain.error = Some(error);
            return;
        }
    };
    let tab = &app.retrain;
    let reference = match frozen_reference(tab, init.as_deref()) {
        Ok(reference) => reference,
        Err(error) => {
            app.retrain.error = Some(error);
            return;
        }
    };
    let out = next_run_folder(Path::new(&app.operate.folder), tab.method, &preference);
    let distilling = tab.method == Method::Distill;
    let request = TrainRequest {
        dataset: app.settings.dataset.clone(),
        method: tab.method,
        pref: preference,
        garment: Some(garment),
        episodes: None,
        reference,
        // A student starts from its teacher, which is the reference.
        init: init.clone().filter(|_| !distilling),
        preset: tab.preset.clone(),
        steps: tab.steps,
        batch: tab.batch,
        lr: None,
        beta: None,
        ddpm_weight: 0.0,
        eval_every: (tab.steps / 10).clamp(1, 500),
        keep_every: None,
        out,
        resume: false,
        seed: 0,
        precision: tab.precision,
        losers: train::LoserParts::default(),
        clip_grad_norm: None,
        nearest_pairs: false,
        distilled_steps: distilling.then_some(tab.student_steps),
        fit: Outcome::Win,
    };
    let guidance = tab.guidance_weight();
    app.retrain.started_from = init;
    app.retrain.side_by_side = None;
    app.retrain.job = Some(Job::spawn(move |stop, shared| {
        let lock = || shared.lock().unwrap_or_else(|e| e.into_inner());
        let observer = &mut JobObserver(shared);
        let result = match guidance {
            None => train::train_dataset(&request, Some(stop), observer).map(trained),
            Some(weight) => guide::train_guided(&request, weight, Some(stop), observer).map(guided),
        };
        let mut state = lock();
        state.outcome = Some(match result {
            Ok((line, best)) => {
                state.best = best;
                Ok(line)
            }
            Err(error) => Err(format!("training failed: {error:#}")),
        });
    }));
    app.operate.refresh();
}

/// A finished run's outcome line and the checkpoint it offers to deploy.
fn trained(summary: TrainSummary) -> (String, Option<PathBuf>) {
    let line = format!(
        "{} at step {}: best {}",
        if summary.stopped { "stopped" } else { "done" },
        summary.steps,
        summary.best.display()
    );
    (line, Some(summary.best))
}

/// A guided run's outcome line and the guided checkpoint, if it was written; a stopped run
/// offers nothing to deploy (the losers' model is not a policy).
fn guided(run: GuidedRun) -> (String, Option<PathBuf>) {
    match run {
        GuidedRun::Stopped(summary) => (
            format!(
                "stopped at step {} of {}: no guided policy was written",
                summary.steps,
                summary.last.display()
            ),
            None,
        ),
        GuidedRun::Done { policy, guided } => (
            format!(
                "done at step {}: guided {} (the policy alone: {})",
                policy.steps,
                guided.display(),
                policy.best.display()
            ),
            Some(guided),
        ),
    }
}

/// Whether a DDPM run is also guided away from a model of the losers, and at which weight.
fn guidance_choice(tab: &mut RetrainTab, ui: &mut egui::Ui) {
    if tab.start_from == StartFrom::Scratch {
        ui.label(RichText::new("guidance fine-tunes a checkpoint: start from one to guide").weak());
        return;
    }
    ui.horizontal(|ui| {
        let mut guided = tab.guidance.is_some();
        ui.checkbox(&mut guided, "guide away from a model of the losers")
            .on_hover_text(
                "Also trains DDPM on the losing episodes from the same start, then samples with \
                 both: each step predicts (1 + weight) times the policy's noise minus weight \
                 times the losers' model's. Twice the training, twice the network evaluations \
                 per chunk.",
            );
        tab.guidance = match (guided, tab.guidance) {
            (true, Some(weight)) => Some(weight),
            (true, None) => Some(guide::DEFAULT_WEIGHT),
            (false, _) => None,
        };
        if let Some(weight) = &mut tab.guidance {
            ui.label("weight");
            ui.add(egui::DragValue::new(weight).range(0.1..=5.0).speed(0.1));
        }
    });
}

/// The progress bar with ETA, the phase lines and the outcome with what to do next.
fn training_status(app: &mut CreaseApp, ui: &mut egui::Ui) {
    let Some(job) = &app.retrain.job else {
        return;
    };
    let state = job.state();
    if let Some(p) = &state.latest {
        let fraction = p.step as f32 / p.total.max(1) as f32;
        let remaining = (p.total - p.step) as f64 / p.steps_per_s.max(1e-9);
        let text = if state.outcome.is_none() {
            format!(
                "step {}/{} · {:.1} steps/s · ETA {}",
                p.step,
                p.total,
                p.steps_per_s,
                format_duration(remaining)
            )
        } else {
            format!("step {}/{}", p.step, p.total)
        };
        ui.add(egui::ProgressBar::new(fraction).text(text));
    } else if state.outcome.is_none() {
        let (done, total) = state.decoded;
        let seconds = job.started.elapsed().as_secs_f64();
        let text = if done == total && total > 0 {
            let plural = if total == 1 { "" } else { "s" };
            format!(
                "{total} episode{plural} read; building the model and taking the first step \
                 ({seconds:.0} s)"
            )
        } else {
            format!("reading and decoding the data: episode {done} of {total} ({seconds:.0} s)")
        };
        ui.add(egui::ProgressBar::new(done as f32 / total.max(1) as f32).text(text));
    }
    // The phase lines (device, data, model) fold away: the new checkpoint's buttons below must
    // stay in sight.
    if !state.log.is_empty() {
        egui::CollapsingHeader::new(format!("Run details ({} lines)", state.log.len()))
            .id_salt("run_details")
            .show(ui, |ui| {
                for line in &state.log {
                    ui.label(RichText::new(line).weak());
                }
            });
    }
    let best = state.best.clone();
    let outcome = state.outcome.clone();
    drop(state);
    match outcome {
        Some(Ok(line)) => {
            ui.label(RichText::new(line).color(Color32::LIGHT_GREEN));
            if let Some(best) = best {
                deploy_buttons(app, ui, best.clone());
                comparison(app, ui, best);
            }
        }
        Some(Err(error)) => {
            ui.label(RichText::new(error).color(Color32::LIGHT_RED));
        }
        None => {}
    }
}

/// The checkpoint a run starts from: none for a new policy, else the deployed or the picked
/// one; what to do instead when that is missing.
fn start_checkpoint(app: &CreaseApp) -> Result<Option<PathBuf>, String> {
    match app.retrain.start_from {
        StartFrom::Scratch => Ok(None),
        StartFrom::Deployed => match &app.snapshot.deployed {
            Some(checkpoint) => Ok(Some(PathBuf::from(checkpoint))),
            None => Err(
                "No policy is deployed: start a rollout in the Operate tab, or start \
                         from a new policy or a picked checkpoint."
                    .into(),
            ),
        },
        StartFrom::Selected => match operate::selected(app) {
            Some(dir) => Ok(Some(dir.to_path_buf())),
            None => Err("Pick a checkpoint in the list below first.".into()),
        },
    }
}

/// The frozen reference a preference method holds: the start checkpoint, or a typed folder.
fn reference_choice(tab: &mut RetrainTab, ui: &mut egui::Ui) {
    ui.vertical(|ui| {
        ui.radio_value(
            &mut tab.reference_from,
            ReferenceFrom::Start,
            "the checkpoint it starts from",
        )
        .on_hover_text(
            "Anchored to where it starts: in the measured comparison, KTO started from and \
             anchored to a DDPM run came closest to DDPM.",
        );
        ui.horizontal(|ui| {
            ui.radio_value(&mut tab.reference_from, ReferenceFrom::Folder, "another:");
            ui.add_enabled(
                tab.reference_from == ReferenceFrom::Folder,
                egui::TextEdit::singleline(&mut tab.reference)
                    .hint_text("checkpoint folder of the frozen reference"),
            );
        });
    });
}

/// The frozen reference of a run of `tab`'s method that starts from `init` (none for DDPM),
/// or what to choose first.
fn frozen_reference(tab: &RetrainTab, init: Option<&Path>) -> Result<Option<PathBuf>, String> {
    let method = tab.method.name();
    if tab.method == Method::Distill {
        return match init {
            Some(teacher) => Ok(Some(teacher.to_path_buf())),
            None => Err(
                "distill makes a fast student of a trained policy, its teacher: start \
                 from the deployed policy or a picked checkpoint."
                    .into(),
            ),
        };
    }
    if !tab.method.is_preference() {
        return Ok(None);
    }
    match (tab.reference_from, init) {
        (ReferenceFrom::Start, Some(init)) => Ok(Some(init.to_path_buf())),
        (ReferenceFrom::Start, None) => Err(format!(
            "{method} holds the checkpoint it starts from as its frozen reference, and a new \
             policy has none: start from the deployed policy or a picked checkpoint, or name \
             another reference."
        )),
        (ReferenceFrom::Folder, _) if tab.reference.trim().is_empty() => Err(format!(
            "{method} needs a frozen reference: enter its checkpoint folder."
        )),
        (ReferenceFrom::Folder, _) => Ok(Some(PathBuf::from(tab.reference.trim()))),
    }
}

/// How long the run the options describe will take, from a step time measured now.
fn estimate_line(app: &mut CreaseApp, ui: &mut egui::Ui) {
    let Ok(start) = start_checkpoint(app) else {
        return;
    };
    let tab = &mut app.retrain;
    let key = StepTimeKey {
        model: match start {
            Some(dir) => ModelSource::Checkpoint(dir),
            None => ModelSource::Preset(tab.preset.clone()),
        },
        method: tab.method,
        student_steps: (tab.method == Method::Distill).then_some(tab.student_steps),
        batch: tab.batch,
        precision: tab.precision,
    };
    match tab.step_time.seconds(&key) {
        Some(Ok(seconds)) => {
            // A guided run trains two models of as many steps.
            let runs = if tab.guidance_weight().is_some() {
                2
            } else {
                1
            };
            ui.label(estimate::describe(runs * tab.steps, seconds))
                .on_hover_text(estimate::HOW_MEASURED);
        }
        Some(Err(error)) => {
            ui.label(RichText::new(format!("No estimate: {error}")).color(Color32::LIGHT_RED));
        }
        None => {
            ui.horizontal(|ui| {
                ui.spinner();
                ui.label("measuring the step time on this machine…");
            });
            ui.ctx().request_repaint_after(Duration::from_millis(200));
        }
    }
}

/// What deploying the run's result would replace.
fn replaced_checkpoint(app: &CreaseApp) -> String {
    match &app.snapshot.deployed {
        Some(checkpoint) => format!(
            "Deploying the result replaces {}.",
            operate::short_name(Path::new(checkpoint))
        ),
        None => "Nothing is deployed: the result can start a rollout.".into(),
    }
}

/// After a run: evaluate the new checkpoint side by side with the one it would replace (the
/// deployed one, else the one the run started from), in the simulator.
fn comparison(app: &mut CreaseApp, ui: &mut egui::Ui, best: PathBuf) {
    let Some(task) = simulated_task(app) else {
        return;
    };
    let baseline = match &app.snapshot.deployed {
        Some(checkpoint) => Some((PathBuf::from(checkpoint), Baseline::Deployed)),
        None => (app.retrain.started_from.clone()).map(|dir| (dir, Baseline::RunStart)),
    };
    let Some((baseline, role)) = baseline.filter(|(b, _)| *b != best) else {
        return;
    };
    let tab = &mut app.retrain;
    let busy =
        (tab.side_by_side.as_ref()).is_some_and(|c| c.compares(&baseline, &best) && !c.finished());
    ui.horizontal(|ui| {
        let button = ui.add_enabled(
            !busy,
            egui::Button::new(format!(
                "Compare with the {} checkpoint side by side",
                role.name()
            )),
        );
        let runs = ui.label("runs each");
        ui.add(egui::DragValue::new(&mut tab.compare_runs).range(1..=200))
            .labelled_by(runs.id);
        if button.clicked() {
            tab.side_by_side = Some(SideBySide::start(
                baseline.clone(),
                role,
                best.clone(),
                task,
                tab.compare_runs,
            ));
        }
    });
    if let Some(side_by_side) = &mut tab.side_by_side
        && side_by_side.compares(&baseline, &best)
    {
        compare::show(ui, side_by_side);
        if side_by_side.newly_finished() {
            // The two evaluations are in the checkpoint list now.
            app.operate.refresh();
        }
    }
}

/// Deploy a new checkpoint into the running policy, or start a rollout with it.
fn deploy_buttons(app: &mut CreaseApp, ui: &mut egui::Ui, best: PathBuf) {
    let running = app.snapshot.rollout.is_some();
    ui.horizontal(|ui| {
        if running {
            if ui.button("Deploy the best checkpoint").clicked() {
                operate::load(app, best, Purpose::Deploy);
            }
        } else if ui
            .button("Start a rollout with the best checkpoint")
            .clicked()
        {
            operate::load(app, best, Purpose::Rollout);
        }
    });
}

/// Evaluate the picked checkpoint in the simulator; the score lands in the checkpoint list.
fn evaluation_panel(app: &mut CreaseApp, ui: &mut egui::Ui) {
    let Some(TaskKey {
        garment,
        preference,
    }) = simulated_task(app)
    else {
        return;
    };
    let busy = app
        .retrain
        .evaluation
        .as_ref()
        .is_some_and(|j| !j.finished());
    let chosen = operate::selected(app).map(Path::to_path_buf);
    if ui
        .add_enabled(
            chosen.is_some() && !busy,
            egui::Button::new(format!(
                "Evaluate the picked checkpoint ({EVAL_RUNS} runs of {garment}/{preference})"
            )),
        )
        .clicked()
        && let Some(dir) = chosen
    {
        app.retrain.evaluation = Some(Job::spawn(move |stop, shared| {
            let lock = || shared.lock().unwrap_or_else(|e| e.into_inner());
            lock().runs = (0, EVAL_RUNS);
            let plan = EvalPlan {
                checkpoint: &dir,
                assets: None,
                garment: &garment,
                pref: &preference,
                runs: EVAL_RUNS,
                first_seed: evaluate::FIRST_SEED,
                precision: policy::Precision::F32,
                stop: Some(&stop),
            };
            let result =
                evaluate::evaluate(&plan, &mut |_| lock().runs.0 += 1).and_then(|report| {
                    workflows::checkpoints::record_evaluation(&dir, &report.record())?;
                    Ok(report)
                });
            lock().outcome = Some(
                result
                    .map(|r| format!("score {:.2} ± {:.2}", r.score_mean, r.score_std))
                    .map_err(|e| format!("evaluation failed: {e:#}")),
            );
        }));
    }
    if let Some(job) = &app.retrain.evaluation {
        let state = job.state();
        match &state.outcome {
            None => {
                let (done, total) = state.runs;
                ui.add(
                    egui::ProgressBar::new(done as f32 / total.max(1) as f32)
                        .text(format!("evaluating: run {done} of {total}")),
                );
            }
            Some(Ok(line)) => {
                ui.label(RichText::new(line).color(Color32::LIGHT_GREEN));
            }
            Some(Err(error)) => {
                ui.label(RichText::new(error).color(Color32::LIGHT_RED));
            }
        }
        if state.outcome.is_some() {
            app.operate.refresh();
        }
    }
}

/// Loss, win-lose reward margin and implicit accuracy of the current run, per step.
fn plots(app: &mut CreaseApp, ui: &mut egui::Ui) {
    let Some(job) = &app.retrain.job else {
        ui.label("Start a training run to see its loss, reward margin and accuracy here.");
        return;
    };
    let state = job.state();
    let series = |column: usize| -> PlotPoints<'static> {
        state
            .curve
            .iter()
            .filter(|p| p[column].is_finite())
            .map(|p| [p[0], p[column]])
            .collect()
    };
    let preference = state
        .latest
        .is_some_and(|_| app.retrain.method.is_preference());
    let height = (ui.available_height() / if preference { 3.0 } else { 1.0 } - 30.0).max(120.0);
    ui.label(RichText::new("Loss").strong());
    Plot::new("loss")
        .height(height)
        .legend(Legend::default())
        .show(ui, |plot| {
            plot.line(Line::new("training loss", series(1)));
            if !preference {
                plot.line(Line::new("held-out loss", series(4)));
            }
        });
    if preference {
        ui.label(RichText::new("Win-lose implicit reward margin").strong());
        Plot::new("margin")
            .height(height)
            .legend(Legend::default())
            .show(ui, |plot| {
                plot.line(Line::new("training batch", series(2)));
                plot.line(Line::new("held out", series(4)));
            });
        ui.label(RichText::new("Implicit accuracy").strong());
        Plot::new("accuracy")
            .height(height)
            .include_y(0.0)
            .include_y(1.0)
            .show(ui, |plot| plot.line(Line::new("training batch", series(3))));
    }
}

/// A new folder for a run's checkpoints inside `folder`: `ddpm-pref_1-1`, `ddpm-pref_1-2`, ...
/// so no run overwrites the checkpoint another one deployed.
fn next_run_folder(folder: &Path, method: Method, preference: &str) -> PathBuf {
    (1..)
        .map(|n| folder.join(format!("{}-{preference}-{n}", method.name())))
        .find(|dir| !dir.exists())
        .expect("some run number is free")
}

/// 95 -> "1 min 35 s".
fn format_duration(seconds: f64) -> String {
    let s = seconds.max(0.0).round() as u64;
    match s {
        0..60 => format!("{s} s"),
        60..3600 => format!("{} min {} s", s / 60, s % 60),
        _ => format!("{} h {} min", s / 3600, (s % 3600) / 60),
    }
}

#[cfg(test)]
mod tests {
    use std::path::{Path, PathBuf};

    use super::{Job, ReferenceFrom, RetrainTab, format_duration, frozen_reference};
    use policy::loss::Method;

    #[test]
    fn a_preference_run_holds_its_start_checkpoint_or_the_named_folder_as_reference() {
        let start = Path::new("/runs/ddpm-pref_1-1/best");
        let mut tab = RetrainTab {
            method: Method::Kto,
            ..RetrainTab::default()
        };
        assert_eq!(frozen_reference(&tab, Some(start)), Ok(Some(start.into())));
        let error = frozen_reference(&tab, None).unwrap_err();
        assert!(error.contains("starts from"), "{error}");
        tab.reference_from = ReferenceFrom::Folder;
        assert!(
            frozen_reference(&tab, Some(start)).is_err(),
            "no folder typed yet"
        );
        tab.reference = " /runs/reference/best ".into();
        let named = frozen_reference(&tab, Some(start));
        assert_eq!(named, Ok(Some(PathBuf::from("/runs/reference/best"))));
        tab.method = Method::Ddpm;
        assert_eq!(frozen_reference(&tab, Some(start)), Ok(None));
    }

    #[test]
    fn a_worker_that_panics_finishes_with_its_message() {
        let job = Job::spawn(|_, _| panic!("tensor shape mismatch"));
        // Generous for a loaded host: the worker only has to unwind.
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
        while !job.finished() {
            assert!(std::time::Instant::now() < deadline, "never finished");
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
        let outcome = job.state().outcome.clone().unwrap();
        assert_eq!(
            outcome,
            Err("the worker stopped on an internal error: tensor shape mismatch".into())
        );
    }

    #[test]
    fn durations_read_in_the_largest_useful_units() {
        assert_eq!(format_duration(42.4), "42 s");
        assert_eq!(format_duration(95.0), "1 min 35 s");
        assert_eq!(format_duration(7260.0), "2 h 1 min");
        assert_eq!(format_duration(-3.0), "0 s");
    }
}
