//! The training loop shared by every method: batches, learning-rate schedule, held-out
//! validation, checkpoint selection (for DDPM the held-out action error of sampled chunks, for
//! preference methods the win-lose implicit reward margin, for a distilled student its
//! held-out distance from the teacher's chunks) and `last`/`best` checkpoints that `--resume`
//! continues from.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use tch::{Kind, Tensor};

use crate::checkpoint::{self, PreferenceHeldOut, TrainingRecord};
use crate::data::{BatchSampler, EpisodeSet, preference_batch};
use crate::loss::Method;
use crate::optim::learning_rate;
use crate::trainer::{TrainBatch, Trainer, draw_noise};

/// Name of the checkpoint written at every evaluation, with optimiser state (for `--resume`).
pub const LAST: &str = "last";
/// Name of the checkpoint with the best held-out metric.
pub const BEST: &str = "best";
/// The run folder's log of every held-out evaluation, one JSON object a line.
pub const METRICS: &str = "metrics.jsonl";

/// How to train.
#[derive(Debug, Clone)]
pub struct TrainOptions {
    /// Total optimiser steps (a resumed run continues up to this).
    pub steps: usize,
    pub batch_size: usize,
    pub learning_rate: f64,
    pub warmup_steps: usize,
    /// Validate and write checkpoints every this many steps (and at the end).
    pub eval_every: usize,
    /// Also keep the weights at every multiple of this many steps, as `step-N` (a
    /// score-against-steps curve evaluates them); `None`: only `last` and `best`.
    pub keep_every: Option<usize>,
    /// Held-out samples used for validation, per role.
    pub validation_samples: usize,
    /// DPO and RPO: pair each winner with the nearest of this many random losers (by current
    /// state); `None`: random pairs.
    pub nearest_pairs: Option<usize>,
    pub seed: u64,
    /// Folder for the `last` and `best` checkpoints.
    pub out: PathBuf,
    /// Set from another thread to stop after the current step; `last` is written first, so
    /// `--resume` continues from there.
    pub stop: Option<Arc<AtomicBool>>,
}

/// The data of a run, already split.
#[derive(Debug)]
pub enum TrainData {
    /// Demonstrations for DDPM.
    Demonstrations {
        train: EpisodeSet,
        validation: Option<EpisodeSet>,
    },
    /// Winners and losers for a preference method.
    Preference {
        winners: EpisodeSet,
        losers: EpisodeSet,
        /// Held-out winners and losers.
        validation: Option<Box<(EpisodeSet, EpisodeSet)>>,
    },
}

/// What the progress bar shows after each step.
#[derive(Debug, Clone, Copy)]
pub struct Progress {
    pub step: usize,
    pub total: usize,
    pub loss: f64,
    pub reward_margin: f64,
    pub implicit_accuracy: f64,
    /// The latest held-out metric (validation loss or reward margin).
    pub validation: Option<f64>,
    /// The latest held-out action error of sampled chunks (of the winners, for preference
    /// methods).
    pub action_mse: Option<f64>,
    pub steps_per_s: f64,
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct TrainSummary {
    /// Steps taken in all (fewer than asked when stopped).
    pub steps: usize,
    /// Whether `options.stop` ended the run early.
    pub stopped: bool,
    pub last: PathBuf,
    pub best: PathBuf,
    /// `best`'s selection metric: DDPM's held-out action error, or the reward margin.
    pub best_metric: Option<f64>,
    pub final_loss: f64,
    /// A preference run none of whose checkpoints sampled the held-out winners as well as the
    /// policy it started from: `best` is that starting policy (the run only unlearnt).
    pub kept_start: bool,
}

/// Seeds the noise of every held-out evaluation, so that two checkpoints' sampled action
/// errors differ by their weights, not by their draws.
const VALIDATION_SEED: i64 = 0x5EED;

/// Trains from `trainer`'s current step to `options.steps`, writing checkpoints into
/// `options.out`. `record` describes the run (data ids, method, ...); its step, loss and
/// metrics are filled in per checkpoint. `progress` is called after every step.
pub fn train(
    trainer: &mut Trainer,
    data: &TrainData,
    options: &TrainOptions,
    mut record: TrainingRecord,
    progress: &mut dyn FnMut(&Progress),
) -> Result<TrainSummary> {
    let method = trainer.method;
    match (method.is_preference(), data) {
        (true, TrainData::Demonstrations { .. }) => bail!("{method} needs winners and losers"),
        (false, TrainData::Preference { .. }) => bail!("{method} trains on demonstrations"),
        _ => {}
    }
    for set in sets(data) {
        if set.is_empty() {
            bail!("a training set has no samples (episodes {:?})", set.ids());
        }
    }
    let device = trainer.policy.device();
    let config = trainer.policy.config.clone();
    tch::manual_seed(options.seed as i64);
    let validation =
        validation_batch(data, options.validation_samples, &config, device).map(|batch| {
            let (t, eps) = draw_noise(
                method,
                &batch.actions,
                trainer.policy.schedule.train_steps(),
            );
            (batch, t, eps)
        });
    let mut sampler = BatchSampler::new(
        options
            .seed
            .wrapping_add(trainer.optimizer.steps_taken() as u64),
    );
    let last = options.out.join(LAST);
    let best = options.out.join(BEST);
    let mut best_metric = read_best_metric(&best, method);
    let mut latest_validation = best_metric;
    let mut latest_action_mse = None;
    let start_step = trainer.optimizer.steps_taken() as usize;
    if start_step >= options.steps {
        bail!(
            "{} is already at step {start_step} of {}",
            last.display(),
            options.steps
        );
    }
    // The guard: the policy a preference run starts from is its first `best`, and a later
    // checkpoint replaces it only if it samples the held-out winners no worse.
    record.starting_action_mse = match &validation {
        Some((batch, t, eps)) if method.is_preference() => {
            let kept = checkpoint::read_info(&last).ok();
            match kept.and_then(|info| info.training.starting_action_mse) {
                Some(mse) => Some(mse),
                None => {
                    let start = held_out(trainer, batch, t, eps, options.seed)?;
                    record.step = start_step;
                    record.starting_action_mse = Some(start.action_mse);
                    start.write_into(&mut record, method);
                    checkpoint::save(&best, &trainer.policy, &record, None)?;
                    best_metric = Some(start.selection(method));
                    Some(start.action_mse)
                }
            }
        }
        _ => None,
    };
    let started = Instant::now();
    let mut final_loss = f64::NAN;
    let mut steps_done = start_step;
    let mut stopped = false;
    for step in start_step..options.steps {
        let batch = match data {
            TrainData::Demonstrations { train, .. } => {
                sampler.plain(train, options.batch_size, &config, device)
            }
            TrainData::Preference {
                winners, losers, ..
            } => match options.nearest_pairs.filter(|_| method.is_paired()) {
                Some(pool) => sampler.nearest_pairs(
                    winners,
                    losers,
                    options.batch_size,
                    pool,
                    &config,
                    device,
                ),
                None => sampler.preference(winners, losers, options.batch_size, &config, device),
            },
        };
        let lr = learning_rate(
            options.learning_rate,
            step,
            options.warmup_steps,
            options.steps,
        );
        let stats = trainer.step(&batch, lr)?;
        if !stats.loss.is_finite() {
            bail!("the loss diverged at step {} ({})", step + 1, stats.loss);
        }
        final_loss = stats.loss;
        let done = step + 1;
        steps_done = done;
        stopped = options
            .stop
            .as_ref()
            .is_some_and(|stop| stop.load(Ordering::Relaxed));
        let keep = options.keep_every.is_some_and(|every| done % every == 0);
        if done % options.eval_every == 0 || keep || done == options.steps || stopped {
            let held_out = match &validation {
                Some((batch, t, eps)) => Some(held_out(trainer, batch, t, eps, options.seed)?),
                None => None,
            };
            let metric = held_out.as_ref().map(|h| h.metric);
            let selected = held_out.as_ref().map(|h| h.selection(method));
            latest_validation = metric.or(latest_validation);
            latest_action_mse = held_out
                .as_ref()
                .map(|h| h.action_mse)
                .or(latest_action_mse);
            record.step = done;
            record.loss = stats.loss;
            record.validation_action_mse = latest_action_mse;
            record.validation_preference = held_out.as_ref().and_then(|h| h.preference);
            match method.is_preference() {
                true => record.validation_reward_margin = metric,
                false => record.validation_loss = metric,
            }
            checkpoint::save(&last, &trainer.policy, &record, Some(&trainer.optimizer))?;
            if keep {
                checkpoint::save(
                    &options.out.join(kept_step(done)),
                    &trainer.policy,
                    &record,
                    None,
                )?;
            }
            append_metrics(&options.out, &record, lr)?;
            let guarded = (record.starting_action_mse)
                .zip(latest_action_mse)
                .is_none_or(|(start, now)| now <= start);
            let improved = guarded
                && match (selected, best_metric) {
                    (Some(m), Some(b)) => is_better(method, m, b),
                    (Some(_), None) => true,
                    (None, _) => true,
                };
            if improved {
                checkpoint::save(&best, &trainer.policy, &record, None)?;
                best_metric = selected;
            }
        }
        let elapsed = started.elapsed().as_secs_f64();
        progress(&Progress {
            step: done,
            total: options.steps,
            loss: stats.loss,
            reward_margin: stats.reward_margin,
            implicit_accuracy: stats.implicit_accuracy,
            validation: latest_validation,
            action_mse: latest_action_mse,
            steps_per_s: (done - start_step) as f64 / elapsed.max(1e-9),
        });
        if stopped {
            break;
        }
    }
    let kept_start = record.starting_action_mse.is_some()
        && checkpoint::read_info(&best).is_ok_and(|info| info.training.step == 0);
    Ok(TrainSummary {
        steps: steps_done,
        stopped,
        last,
        best,
        best_metric,
        final_loss,
        kept_start,
    })
}

fn sets(data: &TrainData) -> Vec<&EpisodeSet> {
    match data {
        TrainData::Demonstrations { train, .. } => vec![train],
        TrainData::Preference {
            winners, losers, ..
        } => vec![winners, losers],
    }
}

/// A lower action error is better for DDPM; a larger reward margin for preference methods.
fn is_better(method: Method, candidate: f64, best: f64) -> bool {
    if method.is_preference() {
        candidate > best
    } else {
        candidate < best
    }
}

fn read_best_metric(best: &Path, method: Method) -> Option<f64> {
    let info = checkpoint::read_info(best).ok()?;
    match method {
        Method::Ddpm => info.training.validation_action_mse,
        Method::Distill => info.training.validation_loss,
        _ => info.training.validation_reward_margin,
    }
}

/// Up to `samples` held-out samples per role, evenly spread, in one fixed batch.
fn validation_batch(
    data: &TrainData,
    samples: usize,
    config: &crate::PolicyConfig,
    device: tch::Device,
) -> Option<TrainBatch> {
    let spread = |set: &EpisodeSet| -> Vec<usize> {
        let n = set.len().min(samples).max(1);
        (0..n).map(|k| k * set.len() / n).collect()
    };
    match data {
        TrainData::Demonstrations {
            validation: Some(set),
            ..
        } if !set.is_empty() => {
            let (observations, actions) = set.batch(&spread(set), config);
            Some(TrainBatch {
                observations: observations.to_device(device),
                actions: actions.to_device(device),
                labels: None,
            })
        }
        TrainData::Preference {
            validation: Some(held_out),
            ..
        } if !held_out.0.is_empty() && !held_out.1.is_empty() => {
            let (w, l) = (&held_out.0, &held_out.1);
            let (iw, il) = (spread(w), spread(l));
            let n = iw.len().min(il.len());
            Some(preference_batch(w, &iw[..n], l, &il[..n], config, device))
        }
        _ => None,
    }
}

/// What one held-out evaluation measured, with the EMA weights.
struct HeldOut {
    /// Validation loss (DDPM, distillation) or win-lose reward margin.
    metric: f64,
    /// Action error of DDIM chunks against the demonstrations (the winners).
    action_mse: f64,
    preference: Option<PreferenceHeldOut>,
}

impl HeldOut {
    /// What checkpoint selection compares. DDPM: the action error of sampled chunks, since its
    /// held-out loss kept early checkpoints that folded worse than later ones of lower action
    /// error (docs/experiments.md, the sleeves screen). Preference methods: the reward margin,
    /// the paper's rule, under the guard on the winners' action error. A student: its distance
    /// from the teacher's chunks, what it is trained to close.
    fn selection(&self, method: Method) -> f64 {
        match method {
            Method::Ddpm => self.action_mse,
            _ => self.metric,
        }
    }

    /// Fills a checkpoint record's held-out fields.
    fn write_into(&self, record: &mut TrainingRecord, method: Method) {
        record.validation_action_mse = Some(self.action_mse);
        record.validation_preference = self.preference;
        match method.is_preference() {
            true => record.validation_reward_margin = Some(self.metric),
            false => record.validation_loss = Some(self.metric),
        }
    }
}

/// DDPM: the loss; preference methods: mean implicit reward of held-out winners minus losers,
/// and each side on its own. Both: the action error of sampled chunks, with the same noise at
/// every evaluation; training's noise then continues from `seed` and the step.
fn held_out(
    trainer: &Trainer,
    batch: &TrainBatch,
    t: &Tensor,
    eps: &Tensor,
    seed: u64,
) -> Result<HeldOut> {
    tch::manual_seed(VALIDATION_SEED);
    let measured = held_out_measures(trainer, batch, t, eps);
    let step = trainer.optimizer.steps_taken() as u64;
    tch::manual_seed(seed.wrapping_add(step).wrapping_mul(0x9E37_79B9) as i64);
    measured
}

fn held_out_measures(
    trainer: &Trainer,
    batch: &TrainBatch,
    t: &Tensor,
    eps: &Tensor,
) -> Result<HeldOut> {
    let model = &trainer.policy.ema.model;
    let action_errors = sampled_action_errors(trainer, batch);
    let Some(labels) = batch
        .labels
        .as_ref()
        .filter(|_| trainer.method.is_preference())
    else {
        let output = tch::no_grad(|| trainer.loss(model, batch, t, eps, false))?;
        return Ok(HeldOut {
            metric: f64::try_from(&output.loss)?,
            action_mse: f64::try_from(action_errors.mean(Kind::Float))?,
            preference: None,
        });
    };
    let rewards = trainer.implicit_rewards(model, batch, t, eps)?;
    let (winners, losers) = (labels.gt(0.0), labels.lt(0.0));
    let mean_of = |values: &Tensor, mask: &Tensor| {
        f64::try_from(values.masked_select(mask).mean(Kind::Float))
    };
    let (winner_reward, loser_reward) = (mean_of(&rewards, &winners)?, mean_of(&rewards, &losers)?);
    Ok(HeldOut {
        metric: winner_reward - loser_reward,
        action_mse: mean_of(&action_errors, &winners)?,
        preference: Some(PreferenceHeldOut {
            winner_reward,
            loser_reward,
            loser_action_mse: mean_of(&action_errors, &losers)?,
        }),
    })
}

/// Per sample (B,), the mean squared error between DDIM chunks of the EMA weights and the
/// batch's actions, in normalised units (Chi et al.'s `train_action_mse_error`).
fn sampled_action_errors(trainer: &Trainer, batch: &TrainBatch) -> Tensor {
    let policy = &trainer.policy;
    let chunk = tch::no_grad(|| policy.sample_chunk(&batch.observations));
    (chunk - &batch.actions)
        .square()
        .mean_dim(&[1i64, 2][..], false, Kind::Float)
}

/// One line per held-out evaluation in `OUT/metrics.jsonl`, so a run's curves outlive the
/// checkpoints that replace each other.
/// The folder name of the weights kept at `step` ([`TrainOptions::keep_every`]).
pub fn kept_step(step: usize) -> String {
    format!("step-{step}")
}

fn append_metrics(out: &Path, record: &TrainingRecord, learning_rate: f64) -> Result<()> {
    use std::io::Write;
    let line = serde_json::json!({
        "step": record.step,
        "loss": record.loss,
        "learning_rate": learning_rate,
        "validation_loss": record.validation_loss,
        "validation_reward_margin": record.validation_reward_margin,
        "validation_action_mse": record.validation_action_mse,
        "validation_preference": record.validation_preference,
    });
    let path = out.join(METRICS);
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
        .with_context(|| format!("opening {}", path.display()))?;
    writeln!(file, "{line}").with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::fit_normalizers;
    use crate::data::tests::counting_episode;
    use crate::diffusion_policy::DiffusionPolicy;
    use crate::diffusion_policy::tests::tiny_config;
    use crate::model::Network;
    use tch::Device;

    fn record(method: Method) -> TrainingRecord {
        TrainingRecord::before_training(method)
    }

    fn options(out: &Path, steps: usize) -> TrainOptions {
        TrainOptions {
            stop: None,
            steps,
            batch_size: 8,
            learning_rate: 1e-3,
            warmup_steps: 2,
            eval_every: 5,
            keep_every: None,
            validation_samples: 8,
            nearest_pairs: None,
            seed: 3,
            out: out.to_path_buf(),
        }
    }

    /// A fresh DDPM trainer of the tiny config and its data: `episodes` counting episodes, the
    /// last `held_out` of them for validation.
    fn ddpm_run(episodes: usize, held_out: usize) -> (Trainer, TrainData) {
        tch::manual_seed(0);
        let config = tiny_config();
        let episodes: Vec<_> = (0..episodes)
            .map(|i| counting_episode(&format!("e{i}"), 12, 0, &config))
            .collect();
        let refs: Vec<_> = episodes.iter().collect();
        let normalizers = fit_normalizers(&refs).unwrap();
        let (train, validation) = refs.split_at(refs.len() - held_out);
        let data = TrainData::Demonstrations {
            train: EpisodeSet::new(train, &config, &normalizers).unwrap(),
            validation: (held_out > 0)
                .then(|| EpisodeSet::new(validation, &config, &normalizers).unwrap()),
        };
        let policy = DiffusionPolicy::new(config, normalizers, Device::Cpu).unwrap();
        (Trainer::new(policy, None, Method::Ddpm).unwrap(), data)
    }

    #[test]
    fn weights_are_kept_at_every_multiple_of_keep_every_with_their_step() {
        let (mut trainer, data) = ddpm_run(2, 0);
        let dir = tempfile::tempdir().unwrap();
        // Every 3 steps, which the validation every 5 does not meet.
        let options = TrainOptions {
            keep_every: Some(3),
            ..options(dir.path(), 10)
        };
        train(
            &mut trainer,
            &data,
            &options,
            record(Method::Ddpm),
            &mut |_| {},
        )
        .unwrap();
        for step in [3, 6, 9] {
            let info = checkpoint::read_info(&dir.path().join(kept_step(step))).unwrap();
            assert_eq!(info.training.step, step);
        }
        assert!(!dir.path().join(kept_step(10)).exists());
    }

    /// The column of `metrics.jsonl` at every held-out evaluation of a run in `dir`.
    fn logged(dir: &Path, column: &str) -> Vec<f64> {
        let metrics = std::fs::read_to_string(dir.join(METRICS)).unwrap();
        (metrics.lines())
            .map(|line| serde_json::from_str::<serde_json::Value>(line).unwrap()[column].clone())
            .map(|value| value.as_f64().unwrap())
            .collect()
    }

    #[test]
    fn ddpm_selects_the_checkpoint_of_the_lowest_held_out_action_error() {
        let (mut trainer, data) = ddpm_run(3, 1);
        let dir = tempfile::tempdir().unwrap();
        let summary = train(
            &mut trainer,
            &data,
            &options(dir.path(), 20),
            record(Method::Ddpm),
            &mut |_| {},
        )
        .unwrap();
        let best = checkpoint::read_info(&summary.best).unwrap().training;
        let errors = logged(dir.path(), "validation_action_mse");
        let lowest = errors.iter().copied().fold(f64::INFINITY, f64::min);
        assert_eq!(errors.len(), 4, "a validation every 5 of 20 steps");
        // Read back from two JSON files: serde_json's parse may differ in the last bit.
        let near = |value: Option<f64>| value.is_some_and(|v| (v - lowest).abs() <= 1e-12 * lowest);
        assert!(near(best.validation_action_mse), "{best:?} of {errors:?}");
        assert!(
            near(summary.best_metric),
            "{:?} of {errors:?}",
            summary.best_metric
        );
    }

    #[test]
    fn ddpm_training_writes_last_and_best_and_resumes_to_the_target_step() {
        let (mut trainer, data) = ddpm_run(3, 1);
        let dir = tempfile::tempdir().unwrap();
        let mut seen = Vec::new();
        let summary = train(
            &mut trainer,
            &data,
            &options(dir.path(), 10),
            record(Method::Ddpm),
            &mut |p| seen.push(p.step),
        )
        .unwrap();
        assert_eq!(seen, (1..=10).collect::<Vec<_>>());
        assert!(summary.best_metric.is_some());
        let info = checkpoint::read_info(&summary.last).unwrap();
        assert_eq!(info.training.step, 10);
        assert!(info.training.validation_loss.is_some());

        // Resume: a fresh trainer from `last` with its optimiser continues from step 10.
        let (policy, _) = checkpoint::load(&summary.last, Device::Cpu).unwrap();
        let mut resumed = Trainer::new(policy, None, Method::Ddpm).unwrap();
        assert!(checkpoint::load_optimizer(&summary.last, &mut resumed.optimizer).unwrap());
        let mut steps = Vec::new();
        train(
            &mut resumed,
            &data,
            &options(dir.path(), 15),
            record(Method::Ddpm),
            &mut |p| steps.push(p.step),
        )
        .unwrap();
        assert_eq!(steps, (11..=15).collect::<Vec<_>>());
        assert_eq!(
            checkpoint::read_info(&summary.last).unwrap().training.step,
            15
        );

        // Stopped from outside at step 17 of 40 (between checkpoints): `last` is written there.
        let stop = Arc::new(AtomicBool::new(false));
        let mut stopping = options(dir.path(), 40);
        stopping.stop = Some(stop.clone());
        let (policy, _) = checkpoint::load(&summary.last, Device::Cpu).unwrap();
        let mut resumed = Trainer::new(policy, None, Method::Ddpm).unwrap();
        checkpoint::load_optimizer(&summary.last, &mut resumed.optimizer).unwrap();
        let stopped = train(
            &mut resumed,
            &data,
            &stopping,
            record(Method::Ddpm),
            &mut |p| {
                if p.step == 16 {
                    stop.store(true, Ordering::Relaxed);
                }
            },
        )
        .unwrap();
        assert!(stopped.stopped);
        assert_eq!(stopped.steps, 17);
        let info = checkpoint::read_info(&stopped.last).unwrap();
        assert_eq!(info.training.step, 17);
        assert!(info.training.validation_action_mse.is_some());

        // Every held-out evaluation of the three runs is a line of the metrics log.
        let log = std::fs::read_to_string(dir.path().join(METRICS)).unwrap();
        let steps: Vec<u64> = log
            .lines()
            .map(|l| {
                serde_json::from_str::<serde_json::Value>(l).unwrap()["step"]
                    .as_u64()
                    .unwrap()
            })
            .collect();
        assert_eq!(steps, [5, 10, 15, 17]);
    }

    #[test]
    fn preference_training_selects_by_held_out_reward_margin() {
        tch::manual_seed(1);
        let config = tiny_config();
        let w: Vec<_> = (0..2)
            .map(|i| counting_episode(&format!("w{i}"), 10, 0, &config))
            .collect();
        let mut l: Vec<_> = (0..2)
            .map(|i| counting_episode(&format!("l{i}"), 10, 0, &config))
            .collect();
        for step in l.iter_mut().flat_map(|e| e.steps.iter_mut()) {
            step.action.iter_mut().for_each(|a| *a = -*a);
        }
        let all: Vec<_> = w.iter().chain(l.iter()).collect();
        let normalizers = fit_normalizers(&all).unwrap();
        let set = |e: &[crate::data::Episode]| {
            EpisodeSet::new(&e.iter().collect::<Vec<_>>(), &config, &normalizers).unwrap()
        };
        let data = TrainData::Preference {
            winners: set(&w[..1]),
            losers: set(&l[..1]),
            validation: Some(Box::new((set(&w[1..]), set(&l[1..])))),
        };
        let policy = DiffusionPolicy::new(config.clone(), normalizers, Device::Cpu).unwrap();
        let reference = Network::copy_of(&config, &policy.network).unwrap();
        let mut trainer = Trainer::new(policy, Some(reference), Method::Rko).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let summary = train(
            &mut trainer,
            &data,
            &options(dir.path(), 10),
            record(Method::Rko),
            &mut |_| {},
        )
        .unwrap();
        let best = checkpoint::read_info(&summary.best).unwrap();
        let (stored, reported) = (
            best.training.validation_reward_margin.unwrap(),
            summary.best_metric.unwrap(),
        );
        assert!((stored - reported).abs() < 1e-9, "{stored} vs {reported}");
        let last = checkpoint::read_info(&summary.last).unwrap();
        let start = last
            .training
            .starting_action_mse
            .expect("measured at the start");
        // `best` has the highest margin of the validations that the guard let through (those
        // that sample the held-out winners no worse than the start).
        let action_errors = logged(dir.path(), "validation_action_mse");
        let margins = logged(dir.path(), "validation_reward_margin");
        let guarded_margins = (action_errors.iter().zip(margins))
            .filter_map(|(&action_mse, margin)| (action_mse <= start).then_some(margin));
        for margin in guarded_margins {
            assert!(
                stored >= margin,
                "best {stored} below a guarded validation's {margin}"
            );
        }
        // The margin is the winners' reward minus the losers'.
        let sides = last.training.validation_preference.unwrap();
        let margin = last.training.validation_reward_margin.unwrap();
        assert!((sides.winner_reward - sides.loser_reward - margin).abs() < 1e-6);
        assert!(sides.loser_action_mse > 0.0);
        assert!(last.training.validation_action_mse.unwrap() > 0.0);
        // The guard: `best` samples the held-out winners no worse than the starting policy.
        assert!(best.training.validation_action_mse.unwrap() <= start);
        assert_eq!(summary.kept_start, best.training.step == 0);
    }

    #[test]
    fn no_checkpoint_that_samples_the_winners_worse_than_the_start_replaces_best() {
        tch::manual_seed(2);
        let config = tiny_config();
        let episodes: Vec<_> = (0..4)
            .map(|i| counting_episode(&format!("e{i}"), 10, 0, &config))
            .collect();
        let normalizers = fit_normalizers(&episodes.iter().collect::<Vec<_>>()).unwrap();
        let set = |e: &[crate::data::Episode]| {
            EpisodeSet::new(&e.iter().collect::<Vec<_>>(), &config, &normalizers).unwrap()
        };
        let data = TrainData::Preference {
            winners: set(&episodes[..1]),
            losers: set(&episodes[1..2]),
            validation: Some(Box::new((set(&episodes[2..3]), set(&episodes[3..])))),
        };
        let policy =
            DiffusionPolicy::new(config.clone(), normalizers.clone(), Device::Cpu).unwrap();
        let references = [(); 2].map(|_| Network::copy_of(&config, &policy.network).unwrap());
        let [reference, reference_again] = references;
        let mut trainer = Trainer::new(policy, Some(reference), Method::Kto).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let first = train(
            &mut trainer,
            &data,
            &options(dir.path(), 10),
            record(Method::Kto),
            &mut |_| {},
        )
        .unwrap();
        let best = checkpoint::read_info(&first.best).unwrap().training;
        let start = best.starting_action_mse.expect("the start measured");
        if best.step == 0 {
            assert!(first.kept_start);
            assert_eq!(
                best.validation_action_mse,
                Some(start),
                "the start is the first best"
            );
        }

        // A bar no policy reaches (a perfect start) and a `best` whose margin every checkpoint
        // beats: only the guard keeps a resumed run from replacing it.
        let edit = |dir: &Path, field: &str, value: f64| {
            let info = dir.join("config.json");
            let mut json: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&info).unwrap()).unwrap();
            json["training"][field] = serde_json::json!(value);
            std::fs::write(&info, json.to_string()).unwrap();
        };
        edit(&first.last, "starting_action_mse", 0.0);
        edit(&first.best, "validation_reward_margin", -1e9);
        let (resumed_policy, _) = checkpoint::load(&first.last, Device::Cpu).unwrap();
        let mut resumed = Trainer::new(resumed_policy, Some(reference_again), Method::Kto).unwrap();
        checkpoint::load_optimizer(&first.last, &mut resumed.optimizer).unwrap();
        let second = train(
            &mut resumed,
            &data,
            &options(dir.path(), 20),
            record(Method::Kto),
            &mut |_| {},
        )
        .unwrap();
        let last = checkpoint::read_info(&second.last).unwrap().training;
        assert_eq!((last.step, last.starting_action_mse), (20, Some(0.0)));
        let kept = checkpoint::read_info(&second.best).unwrap().training;
        assert_eq!(kept.step, best.step, "no later checkpoint passed the bar");
    }
}
