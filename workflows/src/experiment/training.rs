//! A training run as an experiment stage: resumed from its `last` checkpoint when a killed run
//! left one, summarised by its held-out measures when done.

use std::path::PathBuf;

use anyhow::Result;
use policy::Precision;
use policy::checkpoint::{self, TrainingRecord};
use policy::data::Outcome;
use policy::loss::Method;
use policy::train::{BEST, LAST, Progress};
use serde::{Deserialize, Serialize};

use super::plan::CheckedPlan;
use super::stages::ExperimentObserver;
use crate::train::{LoserParts, TrainObserver, TrainRequest, train_dataset};

/// One training run of the experiment.
#[derive(Debug, Clone)]
pub struct TrainStage {
    /// Stage and checkpoint folder name.
    pub name: String,
    pub method: Method,
    /// The preference the data is read for (winners, and losers labelled for it).
    pub pref: String,
    /// The episodes it trains on (and holds out from).
    pub episodes: Vec<String>,
    pub steps: usize,
    pub lr: f64,
    /// Starting weights, relative to the experiment folder.
    pub init: Option<PathBuf>,
    /// The frozen reference of a preference method, relative to the experiment folder.
    pub reference: Option<PathBuf>,
    pub tuning: Tuning,
}

/// The loss and data settings a variant may change; the default is the main runs'.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tuning {
    /// `None`: the paper's beta for the method.
    pub beta: Option<f64>,
    pub ddpm_weight: f64,
    pub losers: LoserParts,
    pub seed: u64,
    pub clip_grad_norm: Option<f64>,
    pub nearest_pairs: bool,
    /// Keep the weights every this many steps, for a score-against-steps curve.
    pub keep_every: Option<usize>,
    /// The side a DDPM run fits: the winners, or the losers for a guided policy.
    pub fit: Outcome,
}

impl Default for Tuning {
    /// The main runs: the paper's losses, losers whole, seed 0.
    fn default() -> Self {
        Tuning {
            beta: None,
            ddpm_weight: 0.0,
            losers: LoserParts::Whole,
            seed: 0,
            clip_grad_norm: None,
            nearest_pairs: false,
            keep_every: None,
            fit: Outcome::Win,
        }
    }
}

/// A finished training run.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainedPolicy {
    pub name: String,
    pub method: Method,
    /// The selected (`best`) checkpoint, relative to the experiment folder.
    pub checkpoint: PathBuf,
    /// Held-out measures of the selected checkpoint and of the last one.
    pub best: HeldOut,
    pub last: HeldOut,
    pub training_episodes: usize,
    pub validation_episodes: usize,
}

/// What a checkpoint's record says of its held-out data.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct HeldOut {
    pub step: usize,
    pub validation_loss: Option<f64>,
    pub reward_margin: Option<f64>,
    pub winner_reward: Option<f64>,
    pub loser_reward: Option<f64>,
    /// DDIM chunks against the held-out (winning) demonstrations' actions.
    pub action_mse: Option<f64>,
    pub loser_action_mse: Option<f64>,
    /// The winners' action error of the policy a preference run started from (the guard's bar).
    #[serde(default)]
    pub starting_action_mse: Option<f64>,
}

impl HeldOut {
    /// Before the first step: a preference run's policy is its frozen reference, so its
    /// held-out reward margin is zero by definition; nothing else has been measured.
    pub(super) fn at_start(method: Method) -> Self {
        HeldOut {
            step: 0,
            validation_loss: None,
            reward_margin: method.is_preference().then_some(0.0),
            winner_reward: None,
            loser_reward: None,
            action_mse: None,
            loser_action_mse: None,
            starting_action_mse: None,
        }
    }

    pub(super) fn of(record: &TrainingRecord) -> Self {
        let sides = record.validation_preference;
        HeldOut {
            step: record.step,
            validation_loss: record.validation_loss,
            reward_margin: record.validation_reward_margin,
            winner_reward: sides.map(|s| s.winner_reward),
            loser_reward: sides.map(|s| s.loser_reward),
            action_mse: record.validation_action_mse,
            loser_action_mse: sides.map(|s| s.loser_action_mse),
            starting_action_mse: record.starting_action_mse,
        }
    }
}

impl TrainStage {
    /// The same run with another training seed.
    pub fn with_seed(mut self, seed: u64) -> Self {
        self.tuning.seed = seed;
        self
    }

    /// Trains unless the stage finished before; a run killed part-way continues from `last`.
    pub fn run(
        &self,
        plan: &CheckedPlan,
        context: &super::Context,
        observer: &mut dyn ExperimentObserver,
    ) -> Result<TrainedPolicy> {
        context.stages.once(&self.name, observer, |observer| {
            let folder = PathBuf::from(super::CHECKPOINTS).join(&self.name);
            let out = context.out.join(&folder);
            let last = checkpoint::read_info(&out.join(LAST)).ok();
            let finished = last.as_ref().is_some_and(|l| l.training.step >= self.steps);
            if !finished {
                let request = self.request(plan, context, out.clone(), last.is_some());
                let mut progress = StageProgress {
                    name: &self.name,
                    observer,
                };
                train_dataset(&request, None, &mut progress)?;
            }
            let best = checkpoint::read_info(&out.join(BEST))?.training;
            let last = checkpoint::read_info(&out.join(LAST))?.training;
            Ok(TrainedPolicy {
                name: self.name.clone(),
                method: self.method,
                checkpoint: folder.join(BEST),
                best: HeldOut::of(&best),
                last: HeldOut::of(&last),
                training_episodes: last.training_episodes.len(),
                validation_episodes: last.validation_episodes.len(),
            })
        })
    }

    fn request(
        &self,
        plan: &CheckedPlan,
        context: &super::Context,
        out: PathBuf,
        resume: bool,
    ) -> TrainRequest {
        let settings = &plan.settings;
        TrainRequest {
            dataset: context.dataset_path(),
            method: self.method,
            pref: self.pref.clone(),
            garment: Some(plan.garment.clone()),
            episodes: Some(self.episodes.clone()),
            reference: self.reference.as_ref().map(|p| context.out.join(p)),
            init: self.init.as_ref().map(|p| context.out.join(p)),
            preset: settings.preset.clone(),
            steps: self.steps,
            batch: settings.batch,
            lr: Some(self.lr),
            beta: self.tuning.beta,
            ddpm_weight: self.tuning.ddpm_weight,
            eval_every: settings.eval_every,
            keep_every: self.tuning.keep_every,
            out,
            resume,
            seed: self.tuning.seed,
            precision: Precision::F32,
            losers: self.tuning.losers,
            clip_grad_norm: self.tuning.clip_grad_norm,
            nearest_pairs: self.tuning.nearest_pairs,
            distilled_steps: None,
            fit: self.tuning.fit,
        }
    }
}

/// A training run's steps as the stage's progress.
struct StageProgress<'a> {
    name: &'a str,
    observer: &'a mut dyn ExperimentObserver,
}

impl TrainObserver for StageProgress<'_> {
    fn phase(&mut self, line: &str) {
        self.observer.line(&format!("{}: {line}", self.name));
    }

    fn decoding(&mut self, _done: usize, _total: usize) {}

    fn step(&mut self, progress: &Progress) {
        self.observer
            .stage_progress(self.name, progress.step, progress.total);
    }
}
