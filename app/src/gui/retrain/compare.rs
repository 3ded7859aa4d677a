//! The side-by-side evaluation the tab offers after a retrain, before deploying: the deployed
//! checkpoint and the new one on the same simulator seeds, score mean ± std of each, and the
//! posterior probability that the new one succeeds more often ([`workflows::ab_test`], the
//! Bayesian A/B test of the paper's evaluation).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};

use eframe::egui::{self, Color32, RichText};
use rig::task::TaskKey;
use workflows::ab_test::probability_better;
use workflows::evaluate::{self, EvalPlan, Report, SUCCESS_SCORE};

/// Simulator runs per checkpoint the tab proposes.
pub const DEFAULT_RUNS: u64 = 10;

/// What the checkpoint the new one is compared with is to the operator.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Baseline {
    /// The checkpoint the running policy uses.
    Deployed,
    /// The checkpoint the run started from (nothing is deployed).
    RunStart,
}

impl Baseline {
    pub fn name(self) -> &'static str {
        match self {
            Baseline::Deployed => "deployed",
            Baseline::RunStart => "start",
        }
    }
}

/// Two checkpoints evaluated one after the other on a worker thread.
pub struct SideBySide {
    /// The checkpoint the new one would replace.
    pub baseline: PathBuf,
    baseline_role: Baseline,
    /// The new checkpoint.
    pub candidate: PathBuf,
    state: Arc<Mutex<CompareState>>,
    /// Set to fail the evaluation before its next run.
    stop: Arc<AtomicBool>,
    /// Whether [`SideBySide::newly_finished`] has told of the end.
    told: bool,
}

#[derive(Default)]
struct CompareState {
    runs_done: u64,
    runs_total: u64,
    baseline: Option<Report>,
    candidate: Option<Report>,
    error: Option<String>,
}

impl SideBySide {
    /// Starts evaluating `baseline` (with its role), then `candidate`, `runs` times each on
    /// `task`. Each evaluation also lands in the checkpoint list, like the tab's single one.
    pub fn start(
        baseline: PathBuf,
        baseline_role: Baseline,
        candidate: PathBuf,
        task: TaskKey,
        runs: u64,
    ) -> SideBySide {
        let state = Arc::new(Mutex::new(CompareState {
            runs_total: 2 * runs,
            ..CompareState::default()
        }));
        let shared = state.clone();
        let stop = Arc::new(AtomicBool::new(false));
        let thread_stop = stop.clone();
        let dirs = [baseline.clone(), candidate.clone()];
        std::thread::spawn(move || {
            let ran = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                evaluate_both(&dirs, &task, runs, &thread_stop, &shared)
            }));
            // A worker that panicked still finishes: the window shows why, and can close.
            if let Err(payload) = ran {
                lock(&shared).error = Some(format!(
                    "the side-by-side evaluation stopped on an internal error: {}",
                    workflows::panics::message(payload.as_ref())
                ));
            }
        });
        SideBySide {
            baseline,
            baseline_role,
            candidate,
            state,
            stop,
            told: false,
        }
    }

    /// Ends the evaluation before its next run (it then reports that it stopped).
    pub fn stop(&self) {
        self.stop.store(true, Ordering::Relaxed);
    }

    /// Whether it compares `candidate` with `baseline`.
    pub fn compares(&self, baseline: &Path, candidate: &Path) -> bool {
        self.baseline == baseline && self.candidate == candidate
    }

    /// Whether both evaluations have ended, or one failed.
    pub fn finished(&self) -> bool {
        let state = lock(&self.state);
        state.error.is_some() || state.candidate.is_some()
    }

    /// True once, on the first call after it finished.
    pub fn newly_finished(&mut self) -> bool {
        let newly = !self.told && self.finished();
        self.told |= newly;
        newly
    }
}

/// Evaluates the baseline, then the candidate, into `shared`; stops at the first failure.
fn evaluate_both(
    dirs: &[PathBuf; 2],
    task: &TaskKey,
    runs: u64,
    stop: &AtomicBool,
    shared: &Mutex<CompareState>,
) {
    for (index, dir) in dirs.iter().enumerate() {
        match evaluate_one(dir, task, runs, stop, shared) {
            Ok(report) if index == 0 => lock(shared).baseline = Some(report),
            Ok(report) => lock(shared).candidate = Some(report),
            Err(error) => {
                lock(shared).error = Some(format!("evaluating {}: {error:#}", dir.display()));
                return;
            }
        }
    }
}

fn lock(state: &Mutex<CompareState>) -> MutexGuard<'_, CompareState> {
    state.lock().unwrap_or_else(|e| e.into_inner())
}

fn evaluate_one(
    dir: &Path,
    task: &TaskKey,
    runs: u64,
    stop: &AtomicBool,
    shared: &Mutex<CompareState>,
) -> anyhow::Result<Report> {
    let plan = EvalPlan {
        checkpoint: dir,
        assets: None,
        garment: &task.garment,
        pref: &task.preference,
        runs,
        first_seed: evaluate::FIRST_SEED,
        precision: policy::Precision::F32,
        stop: Some(stop),
    };
    let report = evaluate::evaluate(&plan, &mut |_| lock(shared).runs_done += 1)?;
    workflows::checkpoints::record_evaluation(dir, &report.record())?;
    Ok(report)
}

/// Progress while it runs; then the two scores and the probability that the new one is better.
pub fn show(ui: &mut egui::Ui, side_by_side: &SideBySide) {
    let state = lock(&side_by_side.state);
    if let Some(error) = &state.error {
        ui.label(RichText::new(error).color(Color32::LIGHT_RED));
        return;
    }
    let (Some(baseline), Some(candidate)) = (&state.baseline, &state.candidate) else {
        ui.add(
            egui::ProgressBar::new(state.runs_done as f32 / state.runs_total.max(1) as f32).text(
                format!(
                    "evaluating side by side: run {} of {}",
                    state.runs_done, state.runs_total
                ),
            ),
        );
        return;
    };
    egui::Grid::new("side_by_side")
        .striped(true)
        .show(ui, |ui| {
            for heading in ["", "checkpoint", "score", "success"] {
                ui.label(RichText::new(heading).strong());
            }
            ui.end_row();
            for (role, report) in [
                (side_by_side.baseline_role.name(), baseline),
                ("new", candidate),
            ] {
                ui.label(role);
                ui.label(&report.checkpoint);
                ui.label(format!(
                    "{:.2} ± {:.2}",
                    report.score_mean, report.score_std
                ));
                let successes = report.successes();
                ui.label(format!("{} of {}", successes.successes, successes.runs));
                ui.end_row();
            }
        });
    let better = probability_better(candidate.successes(), baseline.successes());
    ui.label(
        RichText::new(format!(
            "P(the new checkpoint succeeds more often) = {better:.2} ({} runs each on the same \
             seeds; success is a score of at least {SUCCESS_SCORE}; Beta(1, 1) priors)",
            baseline.runs.len()
        ))
        .strong(),
    );
}
