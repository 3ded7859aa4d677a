//! The plan's cost, estimated before it runs from timings measured on this machine: two expert
//! episodes, a few DDPM and RKO steps and one episode of a barely trained policy, in a scratch
//! dataset that is removed afterwards.

use std::path::Path;
use std::time::Instant;

use anyhow::Result;
use policy::Precision;
use policy::data::Outcome;
use policy::loss::Method;
use policy::train::{LAST, Progress};
use recorder::LabelOutcome;
use serde::{Deserialize, Serialize};
use sim::SimOptions;

use super::plan::CheckedPlan;
use super::stages::ExperimentObserver;
use crate::evaluate::{EvalPlan, FIRST_SEED, evaluate};
use crate::record::record_expert_episode;
use crate::train::{TrainObserver, TrainRequest, train_dataset};

/// Timings of the experiment's units on this machine.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct Calibration {
    /// One scripted episode, recorded.
    pub expert_episode_s: f64,
    /// One DDPM step at the plan's batch size.
    pub ddpm_step_s: f64,
    /// One preference step (RKO) at the plan's batch size.
    pub preference_step_s: f64,
    /// One episode of a policy that has barely trained: it runs to the time limit, so
    /// evaluations and takeover rollouts of trained policies take at most this.
    pub policy_episode_s: f64,
}

/// The plan's cost from the calibration, seconds per kind of work.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct Estimate {
    pub recording_s: f64,
    /// Takeover rollouts (at most).
    pub rollouts_s: f64,
    pub training_s: f64,
    /// Evaluation runs (at most).
    pub evaluation_s: f64,
    pub total_s: f64,
}

/// Steps each calibration run trains for.
const STEPS: usize = 5;

/// Measures the calibration (a stage: kept, so a resumed run shows the same estimate).
pub fn calibrate(
    plan: &CheckedPlan,
    context: &super::Context,
    observer: &mut dyn ExperimentObserver,
) -> Result<Calibration> {
    context.stages.once("calibrate", observer, |observer| {
        let scratch = context.out.join("calibration");
        let result = measure(plan, context, &scratch, observer);
        // The scratch data is not the experiment's: never leave it for the window to list.
        let _ = std::fs::remove_dir_all(&scratch);
        result
    })
}

fn measure(
    plan: &CheckedPlan,
    context: &super::Context,
    scratch: &Path,
    observer: &mut dyn ExperimentObserver,
) -> Result<Calibration> {
    let roles = &plan.targets[0];
    let mut dataset = super::data::open_dataset(scratch, &context.library, &plan.garment)?;
    let options = SimOptions::with_image_size(plan.settings.image_size);
    let winners = context.library.task(&plan.garment, &roles.winners)?;
    let started = Instant::now();
    let winner = record_expert_episode(&mut dataset, &winners, 0, options)?;
    let expert_episode_s = started.elapsed().as_secs_f64();
    let losers = context.library.task(&plan.garment, &roles.losers)?;
    let loser = record_expert_episode(&mut dataset, &losers, 1, options)?;
    (dataset.catalog()).label(&loser.id, &roles.winners, LabelOutcome::Lose, "calibration")?;
    drop(dataset);

    let train =
        |method: Method, reference: Option<&Path>, observer: &mut dyn ExperimentObserver| {
            let request = TrainRequest {
                dataset: scratch.to_path_buf(),
                method,
                pref: roles.winners.clone(),
                garment: Some(plan.garment.clone()),
                episodes: Some(vec![winner.id.clone(), loser.id.clone()]),
                reference: reference.map(Path::to_path_buf),
                init: None,
                preset: plan.settings.preset.clone(),
                steps: STEPS,
                batch: plan.settings.batch,
                lr: Some(plan.settings.scratch_lr),
                beta: None,
                ddpm_weight: 0.0,
                eval_every: STEPS,
                keep_every: None,
                out: scratch.join(method.name()),
                resume: false,
                seed: 0,
                precision: Precision::F32,
                losers: crate::train::LoserParts::Whole,
                clip_grad_norm: None,
                nearest_pairs: false,
                distilled_steps: None,
                fit: Outcome::Win,
            };
            let mut rate = StepRate {
                observer,
                per_s: 0.0,
            };
            train_dataset(&request, None, &mut rate)?;
            anyhow::Ok(1.0 / rate.per_s.max(1e-9))
        };
    let ddpm_step_s = train(Method::Ddpm, None, observer)?;
    let ddpm = scratch.join(Method::Ddpm.name()).join(LAST);
    let preference_step_s = train(Method::Rko, Some(&ddpm), observer)?;
    let started = Instant::now();
    evaluate(
        &EvalPlan {
            checkpoint: &ddpm,
            assets: context.assets.as_deref(),
            garment: &plan.garment,
            pref: &roles.winners,
            runs: 1,
            first_seed: FIRST_SEED,
            precision: Precision::F32,
            stop: None,
        },
        &mut |_| {},
    )?;
    Ok(Calibration {
        expert_episode_s,
        ddpm_step_s,
        preference_step_s,
        policy_episode_s: started.elapsed().as_secs_f64(),
    })
}

/// The step rate of a calibration run (its last step's running rate).
struct StepRate<'a> {
    observer: &'a mut dyn ExperimentObserver,
    per_s: f64,
}

impl TrainObserver for StepRate<'_> {
    fn phase(&mut self, line: &str) {
        self.observer.line(&format!("calibrate: {line}"));
    }

    fn decoding(&mut self, _done: usize, _total: usize) {}

    fn step(&mut self, progress: &Progress) {
        self.per_s = progress.steps_per_s;
    }
}

impl Estimate {
    /// The plan's cost: its units counted, each at its calibrated time.
    pub fn of(plan: &CheckedPlan, c: &Calibration) -> Self {
        let s = &plan.settings;
        let preferences = super::data::needed_preferences(plan);
        let demos: usize = preferences.iter().map(|(_, n)| n.demos).sum();
        let mut takeovers: usize = preferences.iter().map(|(_, n)| n.takeovers).sum();
        let targets = plan.targets.len();
        let preference_methods = plan.methods.iter().filter(|m| m.is_preference()).count();
        let ddpm_methods = plan.methods.len() - preference_methods;
        let sweep_runs = plan.sweep.len() * s.sweep_winners.len();
        let sweep_preference =
            plan.sweep.iter().filter(|(_, m)| m.is_preference()).count() * s.sweep_winners.len();
        let mut ddpm_steps = preferences.len() * s.early_steps
            + targets * (s.reference_steps + ddpm_methods * s.method_steps)
            + (sweep_runs - sweep_preference) * s.method_steps;
        let mut preference_steps =
            (targets * preference_methods + sweep_preference) * s.method_steps;
        // Per target: the reference on two tasks, every method, every sweep point.
        let mut evaluations =
            (targets * (2 + plan.methods.len()) + sweep_runs) * s.eval_runs as usize;
        // The variants: every method at every winners count and seed, each evaluated.
        for v in &plan.variants {
            let runs = targets * v.winners.len() * v.seeds.len();
            for method in &v.methods {
                match method.is_preference() {
                    true => preference_steps += runs * v.steps,
                    false => ddpm_steps += runs * v.steps,
                }
                evaluations += runs * s.eval_runs as usize;
            }
        }
        // The loop, per seed: round 0 as an early policy, then per round its rollouts and
        // retraining.
        if let Some(l) = &plan.improvement_loop {
            let seeds = l.seeds.len();
            ddpm_steps += seeds * s.early_steps;
            match l.method.is_preference() {
                true => preference_steps += seeds * l.rounds * l.steps,
                false => ddpm_steps += seeds * l.rounds * l.steps,
            }
            takeovers += seeds * l.rounds * l.rollouts;
            evaluations += seeds * (l.rounds + 1) * s.eval_runs as usize;
        }
        let recording_s = demos as f64 * c.expert_episode_s;
        let rollouts_s = takeovers as f64 * c.policy_episode_s;
        let training_s =
            ddpm_steps as f64 * c.ddpm_step_s + preference_steps as f64 * c.preference_step_s;
        let evaluation_s = evaluations as f64 * c.policy_episode_s;
        Estimate {
            recording_s,
            rollouts_s,
            training_s,
            evaluation_s,
            total_s: recording_s + rollouts_s + training_s + evaluation_s,
        }
    }

    /// One line for the log.
    pub fn describe(&self) -> String {
        format!(
            "estimated cost on this machine, if nothing else runs on it: {} (recording {}, \
             takeover rollouts at most {}, training {}, evaluation at most {})",
            duration(self.total_s),
            duration(self.recording_s),
            duration(self.rollouts_s),
            duration(self.training_s),
            duration(self.evaluation_s)
        )
    }
}

/// Seconds as `42 s`, `12 min` or `3.4 h`.
pub fn duration(seconds: f64) -> String {
    if seconds < 90.0 {
        format!("{seconds:.0} s")
    } else if seconds < 5400.0 {
        format!("{:.0} min", seconds / 60.0)
    } else {
        format!("{:.1} h", seconds / 3600.0)
    }
}
