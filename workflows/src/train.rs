//! Training on a dataset's catalog with DDPM or a preference loss, as `crease train` and the
//! window's Retrain tab run it.
//!
//! Data per preference P: winners are episodes labelled `win` for P, plus unlabelled episodes
//! recorded as demonstrations of P; losers are episodes labelled `lose` for P. DDPM trains on the
//! winners (a reference policy is a DDPM policy on another preference's demonstrations). Rollouts
//! count through their segments, each with To - 1 steps of observation context before it: the
//! operator's takeover segments, and, for a rollout of P labelled `lose` for P, the policy's own
//! segments as losers (see `training_parts`). A loser teaches only where it went wrong when the
//! request says so ([`LoserParts::Marked`]): from its label's lose-from mark on, and a losing
//! rollout through the policy's last seconds before each takeover. Episodes are decoded once into
//! memory, resampled to the policy's rate whatever rate they were recorded at.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use policy::checkpoint::{self, TrainingRecord};
use policy::data::{DataId, Episode, EpisodeSet, Outcome, Step, fit_normalizers};
use policy::loss::{self, Method};
use policy::model::Network;
use policy::train::{self, Progress, TrainData, TrainOptions, TrainSummary};
use policy::trainer::Trainer;
use policy::{DiffusionPolicy, Image, ObservationConfig, PolicyConfig, Precision};
use recorder::{Catalog, DataRole, Dataset, EpisodeRow, EpisodeSource, LabelOutcome, TrainingData};
use rig::EpisodePart;
use serde::Serialize;

use crate::checkpoints;

/// One training run.
#[derive(Debug, Clone)]
pub struct TrainRequest {
    /// Dataset directory (with its catalog).
    pub dataset: PathBuf,
    pub method: Method,
    /// The preference to train for, e.g. pref_1.
    pub pref: String,
    /// Only this garment's episodes (preference names repeat across garments).
    pub garment: Option<String>,
    /// Only these episodes of the catalog (by id); `None`: every episode that has a role.
    pub episodes: Option<Vec<String>>,
    /// Frozen reference checkpoint (preference methods); the policy starts from it unless
    /// `init` says otherwise.
    pub reference: Option<PathBuf>,
    /// Warm-start from this checkpoint (incremental retraining).
    pub init: Option<PathBuf>,
    /// Preset for a policy trained from scratch: paper, lite or lite-lowdim.
    pub preset: String,
    /// Optimiser steps.
    pub steps: usize,
    pub batch: usize,
    /// Learning rate. `None`: 1e-4 from scratch (Chi et al.), 3e-5 when fine-tuning (paper),
    /// 5e-4 distilling ([`loss::DISTILL_LEARNING_RATE`]).
    pub lr: Option<f64>,
    /// Loss temperature beta. `None`: the paper's for the method.
    pub beta: Option<f64>,
    /// Weight of a DDPM term on the winners added to a preference loss (0: none).
    pub ddpm_weight: f64,
    /// Validate and checkpoint every this many steps.
    pub eval_every: usize,
    /// Also keep the weights every this many steps, as `step-N` ([`policy::train::kept_step`]).
    pub keep_every: Option<usize>,
    /// Output folder for the `best` and `last` checkpoints (and the index exported there).
    pub out: PathBuf,
    /// Continue from OUT/last (weights, EMA, optimiser, data split).
    pub resume: bool,
    pub seed: u64,
    /// Number format of training (f32, or bf16 mixed precision).
    pub precision: Precision,
    /// Which parts of a losing episode are losers.
    pub losers: LoserParts,
    /// Clip the gradients' global norm to this (`None`: no clipping).
    pub clip_grad_norm: Option<f64>,
    /// DPO and RPO: pair each winner with the loser nearest to it in state (of
    /// [`NEAREST_OF`] random ones) rather than a random loser.
    pub nearest_pairs: bool,
    /// Distillation: the student's network evaluations per chunk (1 to the teacher's DDIM
    /// steps); `reference` is the teacher, which the student starts from.
    pub distilled_steps: Option<usize>,
    /// The side DDPM fits: the winners, or the losers for a model of them that a guided
    /// policy steers away from (`crease policy guide`).
    pub fit: Outcome,
}

/// How many random losers a winner's nearest pair is chosen from: a batch's worth.
pub const NEAREST_OF: usize = 64;

/// Which parts of a losing episode train as losers. Steps left out still serve as the
/// observation context of the first step kept.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case", tag = "mode")]
pub enum LoserParts {
    /// All of it: a losing demonstration whole, a losing rollout's every policy segment.
    Whole,
    /// Where it went wrong: from the label's lose-from mark on, if it has one; else a losing
    /// rollout's policy steps in the `window_s` seconds before each takeover (all of them if
    /// it was never taken over), and a losing demonstration whole.
    Marked { window_s: f64 },
}

impl Default for LoserParts {
    /// The marks, and two seconds before a takeover (the span LeRobot's FlowDAgger drops from
    /// its autonomous frames as the operator's reaction time).
    fn default() -> Self {
        LoserParts::Marked { window_s: 2.0 }
    }
}

/// What a training run tells its caller while it runs.
pub trait TrainObserver {
    /// A line per phase (device, data, model).
    fn phase(&mut self, line: &str);
    /// Episodes decoded so far, of `total`.
    fn decoding(&mut self, done: usize, total: usize);
    /// Every optimiser step.
    fn step(&mut self, progress: &Progress);
}

/// Trains as `request` says: reads the catalog's winners and losers for the preference, holds
/// out a validation split, trains, and registers `last` and `best` in the catalog (and the
/// index exported from it). `observer` hears of every phase and step; `stop` ends the run
/// early with `last` written, or with an error while it still reads the data.
pub fn train_dataset(
    request: &TrainRequest,
    stop: Option<Arc<AtomicBool>>,
    observer: &mut dyn TrainObserver,
) -> Result<TrainSummary> {
    let device = policy::device::select_device();
    observer.phase(&format!("device: {}", policy::device::describe(device)));
    let started = Instant::now();

    let last = request.out.join(train::LAST);
    let resume_info = if request.resume {
        Some(checkpoint::read_info(&last).with_context(|| {
            format!(
                "resuming needs the run's last checkpoint {}",
                last.display()
            )
        })?)
    } else {
        None
    };
    // The starting point of the weights, and the configuration it fixes.
    let start_from = match (&resume_info, &request.init, &request.reference) {
        (Some(_), _, _) => Some(last.clone()),
        (None, Some(init), _) => Some(init.clone()),
        (None, None, Some(reference)) => Some(reference.clone()),
        (None, None, None) => None,
    };
    if request.fit == Outcome::Lose && request.method != Method::Ddpm {
        bail!(
            "only DDPM fits the losers (a model of them to guide away from), not {}",
            request.method
        );
    }
    if request.method.is_preference() && request.reference.is_none() {
        bail!(
            "{} is a preference method: it needs a reference checkpoint to stay near",
            request.method
        );
    }
    match (request.method, request.distilled_steps, &request.reference) {
        (Method::Distill, None, _) => bail!("distillation needs the student's step count"),
        (Method::Distill, _, None) => bail!("distillation needs the teacher checkpoint"),
        (Method::Distill, Some(_), Some(_)) => {}
        (method, Some(_), _) => bail!("a student's step count is for distillation, not {method}"),
        (_, None, _) => {}
    }
    if !request.method.is_preference() && request.ddpm_weight != 0.0 {
        bail!("a DDPM weight adds a DDPM term to a preference loss; DDPM has no other");
    }
    if let Some(norm) = request.clip_grad_norm
        && !(norm.is_finite() && norm > 0.0)
    {
        bail!("a gradient norm of {norm} to clip to is not a positive number");
    }
    if !request.ddpm_weight.is_finite() {
        bail!("a DDPM weight of {} is not a number", request.ddpm_weight);
    }
    let base_config = match (&start_from, request.distilled_steps) {
        (Some(dir), Some(steps)) if resume_info.is_none() => Some(student_config(dir, steps)?),
        (Some(dir), _) => Some(checkpoint::read_info(dir)?.policy),
        (None, _) => None,
    };
    if let Some(config) = &base_config
        && config.diffusion.distilled_steps.is_some()
        && request.method != Method::Distill
    {
        bail!(
            "{} is a distilled student: {} would unlearn its few-step sampler; train its \
             teacher and distil that again",
            start_from
                .as_ref()
                .expect("a configuration comes from a checkpoint")
                .display(),
            request.method
        );
    }

    if let (Some(config), Some(dir)) = (&base_config, &start_from)
        && config.diffusion.loser_guidance.is_some()
    {
        bail!(
            "{} is a policy guided away from the losers: train the policy it guides and \
             guide that again (`crease policy guide`)",
            dir.display()
        );
    }

    let dataset = Dataset::open(&request.dataset)
        .with_context(|| format!("opening dataset {}", request.dataset.display()))?;
    // A run that starts from a checkpoint has its configuration; only a fresh one a preset.
    let read_as = match &base_config {
        Some(config) => config.clone(),
        None => PolicyConfig::preset(&request.preset)?,
    };
    let mut episodes = load_episodes(
        &dataset,
        request,
        &read_as,
        base_config.is_none(),
        stop.as_deref(),
        observer,
    )?;
    let config = match base_config {
        Some(config) => config,
        None => fit_config(read_as, &episodes)?,
    };
    // One policy learns one robot's state and action (a fitted one, its first episode's).
    if let Some(episode) = episodes.iter().find(|e| e.robot != config.robot) {
        bail!(
            "episode {} is {} and the policy it would train {}: train another robot's \
             episodes apart (with --episodes)",
            episode.episode.id,
            robot_name(episode.robot.as_deref()),
            robot_name(config.robot.as_deref())
        );
    }
    // A config fitted now may have chosen the cameras: re-select the images in its order.
    for episode in &mut episodes {
        episode.order_cameras(&config)?;
    }
    let (train_eps, validation_eps) = split(
        &episodes,
        resume_info
            .as_ref()
            .map(|i| &i.training.validation_episodes),
    );
    let (winners, losers) = (
        role(&train_eps, Outcome::Win),
        role(&train_eps, Outcome::Lose),
    );
    let (val_winners, val_losers) = (
        role(&validation_eps, Outcome::Win),
        role(&validation_eps, Outcome::Lose),
    );
    observer.phase(&format!(
        "data: {} winners, {} losers for {} ({} + {} held out), {} samples",
        winners.len(),
        losers.len(),
        request.pref,
        val_winners.len(),
        val_losers.len(),
        train_eps
            .iter()
            .map(|e| e.episode.steps.iter().filter(|s| !s.context).count())
            .sum::<usize>()
    ));
    if winners.is_empty() && request.fit == Outcome::Win {
        bail!(
            "{}: no winning demonstrations for {}",
            request.dataset.display(),
            request.pref
        );
    }
    if (request.method.is_preference() || request.fit == Outcome::Lose) && losers.is_empty() {
        bail!(
            "{}: no losing demonstrations for {} (label some with `crease dataset label --lose`)",
            request.dataset.display(),
            request.pref
        );
    }

    let (mut policy, init_optimizer) = match &start_from {
        Some(dir) => (
            checkpoint::load(dir, device)?.0,
            resume_info.is_some().then(|| dir.clone()),
        ),
        None => {
            let all: Vec<&Episode> = winners.iter().chain(losers.iter()).copied().collect();
            (
                DiffusionPolicy::new(config.clone(), fit_normalizers(&all)?, device)?,
                None,
            )
        }
    };
    if start_from.is_some() && resume_info.is_none() && request.init.is_none() {
        // Initialised from the reference: its EMA is the policy the reference stands for.
        policy.network.vs.copy(&policy.ema.vs)?;
        // A student starts as its teacher with the student's sampler.
        policy.config = config.clone();
    }
    let normalizers = policy.normalizers.clone();
    let set = |list: &[&Episode]| EpisodeSet::new(list, &config, &normalizers);
    let data = if request.method.is_preference() {
        TrainData::Preference {
            winners: set(&winners)?,
            losers: set(&losers)?,
            validation: if val_winners.is_empty() || val_losers.is_empty() {
                None
            } else {
                Some(Box::new((set(&val_winners)?, set(&val_losers)?)))
            },
        }
    } else {
        let (fitted, held_out) = match request.fit {
            Outcome::Win => (&winners, &val_winners),
            Outcome::Lose => (&losers, &val_losers),
        };
        TrainData::Demonstrations {
            train: set(fitted)?,
            validation: (!held_out.is_empty()).then(|| set(held_out)).transpose()?,
        }
    };
    observer.phase(&format!(
        "decoded into memory in {:.1} s",
        started.elapsed().as_secs_f64()
    ));

    let reference = match &request.reference {
        Some(dir) if request.method.needs_frozen_network() => {
            let (reference, _) = checkpoint::load(dir, device)?;
            let mut teacher_of = config.clone();
            teacher_of.diffusion = teacher_of.diffusion.teacher();
            if reference.config != teacher_of {
                bail!(
                    "{}: the reference's configuration differs from the policy's",
                    dir.display()
                );
            }
            Some(Network::copy_of(&reference.config, &reference.ema)?)
        }
        _ => None,
    };
    let mut trainer = Trainer::new(policy, reference, request.method)?;
    trainer.set_precision(request.precision)?;
    if let Some(beta) = request.beta {
        trainer.beta = beta;
    }
    trainer.ddpm_weight = request.ddpm_weight;
    trainer.optimizer.max_grad_norm = request.clip_grad_norm;
    if let Some(dir) = &init_optimizer {
        checkpoint::load_optimizer(dir, &mut trainer.optimizer)?;
    }
    let counts = trainer.policy.param_counts();
    observer.phase(&format!(
        "policy: preset {}, {} parameters ({} U-Net, {} encoders), cameras [{}], training in {}",
        config.preset,
        counts.total,
        counts.unet,
        counts.encoders,
        config.cameras().join(", "),
        request.precision
    ));

    let fine_tuning = start_from.is_some();
    let options = TrainOptions {
        steps: request.steps,
        batch_size: request.batch,
        learning_rate: request.lr.unwrap_or(match request.method {
            Method::Distill => loss::DISTILL_LEARNING_RATE,
            _ if fine_tuning => loss::LEARNING_RATE,
            _ => 1e-4,
        }),
        warmup_steps: if fine_tuning {
            0
        } else {
            500.min(request.steps / 10)
        },
        eval_every: request.eval_every.max(1),
        keep_every: request.keep_every.filter(|&every| every > 0),
        validation_samples: 64,
        nearest_pairs: request.nearest_pairs.then_some(NEAREST_OF),
        seed: request.seed,
        out: request.out.clone(),
        stop,
    };
    let ids = |list: &[&LoadedEpisode]| {
        list.iter()
            .map(|e| e.episode.id.clone())
            .collect::<Vec<_>>()
    };
    let record = TrainingRecord {
        preference: Some(request.pref.clone()),
        dataset: Some(
            std::fs::canonicalize(&request.dataset)
                .unwrap_or_else(|_| request.dataset.clone())
                .display()
                .to_string(),
        ),
        training_episodes: ids(&train_eps),
        validation_episodes: ids(&validation_eps),
        reference: request.reference.as_ref().map(|p| p.display().to_string()),
        init: request.init.as_ref().map(|p| p.display().to_string()),
        precision: request.precision,
        fitted: request.fit,
        ..TrainingRecord::before_training(request.method)
    };

    let summary = train::train(&mut trainer, &data, &options, record, &mut |p| {
        observer.step(p)
    })?;
    if summary.kept_start {
        observer.phase(
            "no checkpoint sampled the held-out winners as well as the starting policy: the run \
             only unlearnt the losers, so `best` is the policy it started from",
        );
    }
    if request.fit == Outcome::Lose {
        observer.phase(
            "a model of the losers is not listed among the policies: `crease policy guide` \
             makes one from it",
        );
        return Ok(summary);
    }
    for dir in [&summary.last, &summary.best] {
        register(dir, dataset.catalog(), request.garment.as_deref())?;
    }
    Ok(summary)
}

/// The configuration of a student of the teacher at `dir` taking `steps` network evaluations.
fn student_config(dir: &std::path::Path, steps: usize) -> Result<PolicyConfig> {
    let mut config = checkpoint::read_info(dir)?.policy;
    if let Some(k) = config.diffusion.distilled_steps {
        bail!(
            "{} is already a distilled student ({k} steps): distil its teacher",
            dir.display()
        );
    }
    config.diffusion = config.diffusion.student(steps);
    config
        .validate()
        .with_context(|| format!("a student of {}", dir.display()))?;
    Ok(config)
}

/// The episodes of `list` with this outcome.
fn role<'a>(list: &[&'a LoadedEpisode], outcome: Outcome) -> Vec<&'a Episode> {
    list.iter()
        .filter(|e| e.episode.outcome == Some(outcome))
        .map(|e| &e.episode)
        .collect()
}

/// An episode with the camera images it was recorded with, by name.
struct LoadedEpisode {
    episode: Episode,
    cameras: Vec<String>,
    /// The robot type of a robot crease does not drive; `None`: crease's arms.
    robot: Option<String>,
}

impl LoadedEpisode {
    /// Keeps the images of the policy's cameras, in its order.
    fn order_cameras(&mut self, config: &PolicyConfig) -> Result<()> {
        let wanted = config.cameras();
        let order: Vec<usize> = wanted
            .iter()
            .map(|name| {
                self.cameras
                    .iter()
                    .position(|c| c == name)
                    .with_context(|| {
                        format!(
                            "episode {} has no camera {name} (it has {})",
                            self.episode.id,
                            self.cameras.join(", ")
                        )
                    })
            })
            .collect::<Result<_>>()?;
        for step in &mut self.episode.steps {
            let images = std::mem::take(&mut step.images);
            step.images = order.iter().map(|&i| images[i].clone()).collect();
        }
        self.cameras = wanted.to_vec();
        Ok(())
    }
}

/// What a run for one preference would train on, counted from the catalog without decoding.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct DataCounts {
    /// Demonstrations that win for the preference (labelled so, or recorded for it).
    pub winning_demonstrations: usize,
    /// Rollouts whose operator takeover segments are winning demonstrations: those that win,
    /// and those of the preference itself that lose (the operator corrected towards it).
    pub winning_rollouts: usize,
    /// Takeover segments of those rollouts.
    pub takeover_segments: usize,
    /// Episodes labelled as losing for the preference (a losing rollout of the preference
    /// itself through its policy segments).
    pub losing: usize,
    /// Finished episodes of the garment that neither win nor lose (e.g. a reference set).
    pub other: usize,
}

/// An episode's role for the preference trained: win or lose, and where a marked loss began.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Role {
    outcome: Outcome,
    /// Nanoseconds from the episode's start.
    lose_from_ns: Option<u64>,
}

/// The finished episodes of the catalog, of `garment` if given, with their role for `pref`.
fn episodes_for(
    catalog: &Catalog,
    garment: Option<&str>,
    pref: &str,
) -> Result<Vec<(EpisodeRow, Option<Role>)>> {
    let labels: BTreeMap<String, (LabelOutcome, Option<u64>)> = catalog
        .current_labels()?
        .into_iter()
        .filter(|l| l.preference == pref)
        .map(|l| (l.episode_id, (l.outcome, l.lose_from_ns)))
        .collect();
    let mut rows = catalog.episodes_with_status(recorder::EpisodeStatus::Complete)?;
    rows.extend(catalog.episodes_with_status(recorder::EpisodeStatus::Recovered)?);
    Ok(rows
        .into_iter()
        .filter(|row| garment.is_none_or(|g| row.garment == g))
        .map(|row| {
            let role = |outcome, lose_from_ns| Role {
                outcome,
                lose_from_ns,
            };
            let role = match labels.get(&row.id) {
                Some(&(LabelOutcome::Win, _)) => Some(role(Outcome::Win, None)),
                Some(&(LabelOutcome::Lose, from)) => Some(role(Outcome::Lose, from)),
                None if row.preference.as_deref() == Some(pref) => Some(role(Outcome::Win, None)),
                None => None,
            };
            (row, role)
        })
        .collect())
}

/// Counts what training for `pref` (of `garment`, if given) would use, from a dataset's catalog.
pub fn data_counts(catalog: &Catalog, garment: Option<&str>, pref: &str) -> Result<DataCounts> {
    let mut counts = DataCounts::default();
    for (row, role) in episodes_for(catalog, garment, pref)? {
        let outcome = role.map(|r| r.outcome);
        let rollout = row.source == EpisodeSource::Rollout;
        match outcome {
            None => counts.other += 1,
            Some(Outcome::Win) if !rollout => counts.winning_demonstrations += 1,
            Some(Outcome::Win) => {}
            Some(Outcome::Lose) => counts.losing += 1,
        }
        // As `training_parts` reads them: a rollout's takeovers win when it wins or when it is
        // of this very preference.
        let own = row.preference.as_deref() == Some(pref);
        if rollout && (outcome == Some(Outcome::Win) || own && outcome.is_some()) {
            counts.winning_rollouts += 1;
            counts.takeover_segments += row.takeovers.max(0) as usize;
        }
    }
    Ok(counts)
}

/// Whose state and action an episode records or a policy learns, in an error.
fn robot_name(robot: Option<&str>) -> String {
    match robot {
        None => "of crease's arms".into(),
        Some(robot) => format!("of robot {robot}"),
    }
}

/// Reads the request's winners and losers from the catalog, resampled to the policy rate;
/// fails between two episodes once `stop` is set.
fn load_episodes(
    dataset: &Dataset,
    request: &TrainRequest,
    config: &PolicyConfig,
    fitting: bool,
    stop: Option<&AtomicBool>,
    observer: &mut dyn TrainObserver,
) -> Result<Vec<LoadedEpisode>> {
    let (garment, only, pref) = (
        request.garment.as_deref(),
        request.episodes.as_deref(),
        request.pref.as_str(),
    );
    let mut rows = episodes_for(dataset.catalog(), garment, pref)?;
    if let Some(only) = only {
        if let Some(missing) = only
            .iter()
            .find(|id| !rows.iter().any(|(r, _)| &r.id == *id))
        {
            bail!(
                "episode {missing} is not a complete episode{} of {}",
                garment.map(|g| format!(" of {g}")).unwrap_or_default(),
                dataset.root().display()
            );
        }
        rows.retain(|(row, _)| only.contains(&row.id));
    }
    let total = rows.len();
    let mut episodes = Vec::new();
    for (done, (row, role)) in rows.into_iter().enumerate() {
        if stop.is_some_and(|stop| stop.load(Ordering::Relaxed)) {
            bail!("stopped while reading the data ({done} of {total} episodes), before any step");
        }
        observer.decoding(done, total);
        let Some(role) = role else {
            continue;
        };
        let reader = dataset.open_episode(&row.id)?;
        let own = row.preference.as_deref() == Some(pref);
        let recorded = EpisodeTimes {
            range: reader.time_range(),
            is_rollout: reader.meta().source == EpisodeSource::Rollout,
            takeovers: (reader.takeovers().iter())
                .map(|s| (s.start_ns, s.end_ns.unwrap_or(reader.time_range().1)))
                .collect(),
        };
        for TrainingPart {
            part,
            range: segment,
            outcome,
        } in training_parts(&recorded, own, role, request.losers)
        {
            // DDPM and distillation learn from one side alone: the other is not even decoded.
            if outcome != request.fit && !request.method.is_preference() {
                continue;
            }
            let context = if segment.is_some() {
                config.n_obs_steps - 1
            } else {
                0
            };
            let steps = reader
                .training_steps(config.rate_hz, segment, context)
                .with_context(|| format!("reading episode {}", row.id))?;
            let id = DataId {
                episode: row.id.clone(),
                part,
            };
            let lowdim = matches!(config.observation, ObservationConfig::LowDim { .. });
            let converted: Vec<Step> = steps
                .steps
                .into_iter()
                .map(|s| {
                    let mut state: Vec<f64> = s.state.iter().map(|&v| v as f64).collect();
                    if lowdim {
                        let landmarks = s.landmarks.with_context(|| {
                            format!(
                                "episode {} recorded no landmarks for a low-dimensional policy",
                                row.id
                            )
                        })?;
                        state.extend(landmarks.iter().flatten().map(|&v| v as f64));
                    }
                    Ok(Step {
                        context: s.context,
                        state,
                        action: s.action.iter().map(|&v| v as f64).collect(),
                        images: if lowdim {
                            Vec::new()
                        } else {
                            s.images
                                .into_iter()
                                .map(|i| Image {
                                    width: i.width as usize,
                                    height: i.height as usize,
                                    rgb: i.data,
                                })
                                .collect()
                        },
                    })
                })
                .collect::<Result<_>>()?;
            if converted.iter().any(|s| !s.context) {
                episodes.push(LoadedEpisode {
                    episode: Episode {
                        id,
                        outcome: Some(outcome),
                        steps: converted,
                    },
                    cameras: if lowdim {
                        Vec::new()
                    } else {
                        steps.cameras.clone()
                    },
                    robot: (reader.meta().foreign_robot.as_ref()).map(|r| r.robot_type.clone()),
                });
            }
        }
    }
    observer.decoding(total, total);
    if !fitting {
        for episode in &mut episodes {
            episode.order_cameras(config)?;
        }
    }
    Ok(episodes)
}

/// One part of an episode that trains: which, its time range (`None`: all of it), its outcome.
#[derive(Debug, Clone, PartialEq)]
struct TrainingPart {
    part: EpisodePart,
    range: Option<(u64, u64)>,
    outcome: Outcome,
}

/// What `training_parts` needs of a recorded episode: its time range (inclusive nanoseconds),
/// whether it is a rollout, and its takeover segments (time-ordered, disjoint).
struct EpisodeTimes {
    range: (u64, u64),
    is_rollout: bool,
    takeovers: Vec<(u64, u64)>,
}

/// The parts of an episode that train for a preference, each with its outcome: a demonstration
/// whole; a rollout through its takeover segments, which carry the episode's outcome unless the
/// rollout was recorded for this very preference (`own`): then the operator was correcting towards
/// it, so they win whatever the label. A losing rollout of its own preference also gives its
/// policy segments as losers: what the policy did that made it lose. `losers` says how much of
/// each losing part counts.
fn training_parts(
    episode: &EpisodeTimes,
    own: bool,
    role: Role,
    losers: LoserParts,
) -> Vec<TrainingPart> {
    let part = |part, range, outcome| TrainingPart {
        part,
        range,
        outcome,
    };
    let outcome = role.outcome;
    let mut parts = if !episode.is_rollout {
        vec![part(EpisodePart::Whole, None, outcome)]
    } else {
        let takeover_outcome = if own { Outcome::Win } else { outcome };
        let mut parts: Vec<_> = (episode.takeovers.iter().enumerate())
            .map(|(k, &s)| part(EpisodePart::Takeover(k), Some(s), takeover_outcome))
            .collect();
        if own && outcome == Outcome::Lose {
            let policy = policy_segments(episode.range, &episode.takeovers);
            parts.extend(
                (policy.into_iter().enumerate())
                    .map(|(k, s)| part(EpisodePart::Policy(k), Some(s), Outcome::Lose)),
            );
        }
        parts
    };
    if let LoserParts::Marked { window_s } = losers {
        let window_ns = (window_s.max(0.0) * 1e9) as u64;
        parts.retain_mut(|p| match (p.outcome, role.lose_from_ns) {
            (Outcome::Win, _) => true,
            (Outcome::Lose, Some(from)) => {
                let (start, end) = p.range.unwrap_or(episode.range);
                p.range = Some((start.max(episode.range.0 + from), end));
                episode.range.0 + from <= end
            }
            (Outcome::Lose, None) => match p.part {
                EpisodePart::Policy(_) if !episode.takeovers.is_empty() => {
                    let (start, end) = p.range.expect("a policy segment has a range");
                    p.range = Some((start.max((end + 1).saturating_sub(window_ns)), end));
                    (episode.takeovers.iter()).any(|&(taken, _)| taken == end + 1)
                }
                _ => true,
            },
        });
    }
    parts
}

/// The stretches of `range` outside the (time-ordered, disjoint) takeover segments, as
/// inclusive nanosecond ranges.
fn policy_segments(range: (u64, u64), takeovers: &[(u64, u64)]) -> Vec<(u64, u64)> {
    let mut segments = Vec::new();
    let mut from = range.0;
    for &(start, end) in takeovers {
        if start > from {
            segments.push((from, start - 1));
        }
        from = from.max(end.saturating_add(1));
    }
    if from <= range.1 {
        segments.push((from, range.1));
    }
    segments
}

/// A preset adapted to the data: the recorded cameras (in recording order) and image size, the
/// state's and the action's lengths (another robot's are its own).
fn fit_config(preset: PolicyConfig, episodes: &[LoadedEpisode]) -> Result<PolicyConfig> {
    let Some(first) = episodes.first() else {
        bail!("no episodes to train on");
    };
    let step = &first.episode.steps[0];
    let mut config = (preset.clone())
        .with_vectors(step.state.len(), step.action.len())
        .with_cameras(first.cameras.clone());
    config.robot = first.robot.clone();
    if let (
        ObservationConfig::Images {
            image_size,
            crop_size,
            ..
        },
        Some(image),
    ) = (&mut config.observation, step.images.first())
    {
        let recorded = [image.height, image.width];
        if recorded != *image_size {
            // Keep the preset's crop ratio (84 of 96) at the recorded size.
            *crop_size = [0, 1].map(|i| recorded[i] * crop_size[i] / image_size[i]);
            *image_size = recorded;
        }
    }
    config.validate()?;
    Ok(config)
}

/// Holds out about one episode in ten per outcome, chosen by a hash of the id so the split is
/// stable as new episodes arrive; `fixed` (from a resumed checkpoint) wins.
fn split<'a>(
    episodes: &'a [LoadedEpisode],
    fixed: Option<&Vec<DataId>>,
) -> (Vec<&'a LoadedEpisode>, Vec<&'a LoadedEpisode>) {
    let held_out = |e: &LoadedEpisode| match fixed {
        Some(ids) => ids.contains(&e.episode.id),
        None => {
            let same = episodes
                .iter()
                .filter(|o| o.episode.outcome == e.episode.outcome)
                .count();
            same >= 5 && fnv(&e.episode.id.to_string()).is_multiple_of(10)
        }
    };
    episodes.iter().partition(|e| !held_out(e))
}

fn fnv(text: &str) -> u64 {
    text.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

/// Registers a checkpoint of this run with the data it learnt from and held out.
fn register(dir: &std::path::Path, catalog: &Catalog, garment: Option<&str>) -> Result<()> {
    let training = checkpoint::read_info(dir)?.training;
    let data: Vec<TrainingData> = (training.training_episodes.iter())
        .map(|id| training_data(id, DataRole::Training))
        .chain(
            (training.validation_episodes.iter()).map(|id| training_data(id, DataRole::Validation)),
        )
        .collect();
    checkpoints::register(catalog, dir, garment, &data)
}

/// The catalog's row of one training item.
fn training_data(id: &DataId, role: DataRole) -> TrainingData {
    TrainingData {
        episode_id: id.episode.clone(),
        part: id.part,
        role,
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// Ignores what a run tells.
    pub(crate) struct Quiet;

    impl TrainObserver for Quiet {
        fn phase(&mut self, _: &str) {}
        fn decoding(&mut self, _: usize, _: usize) {}
        fn step(&mut self, _: &Progress) {}
    }

    /// A dataset in `dir` with one trousers/pref_1 demonstration labelled a win (16x16
    /// cameras), and a one-step DDPM request on it into `dir/run`.
    pub(crate) fn one_winner(dir: &std::path::Path) -> TrainRequest {
        let dataset = dir.join("dataset");
        let mut opened = Dataset::create_or_open(&dataset).unwrap();
        let task = sim::TaskLibrary::load_default().unwrap();
        let record = crate::record::RecordRequest {
            task: task.task("trousers", "pref_1").unwrap(),
            first_seed: 0,
            episodes: 1,
            options: sim::SimOptions::with_image_size(16),
        };
        let recorded =
            crate::record::record_expert_episodes(&mut opened, &record, &mut |_| {}).unwrap();
        let catalog = opened.catalog();
        catalog
            .label(&recorded[0].id, "pref_1", LabelOutcome::Win, "test")
            .unwrap();
        TrainRequest {
            dataset,
            method: Method::Ddpm,
            pref: "pref_1".into(),
            garment: None,
            episodes: None,
            reference: None,
            init: None,
            preset: "lite".into(),
            steps: 1,
            batch: 2,
            lr: None,
            beta: None,
            ddpm_weight: 0.0,
            eval_every: 1,
            keep_every: None,
            out: dir.join("run"),
            resume: false,
            seed: 0,
            precision: Precision::F32,
            losers: LoserParts::default(),
            clip_grad_norm: None,
            nearest_pairs: false,
            distilled_steps: None,
            fit: Outcome::Win,
        }
    }

    /// A 12-tick demonstration of a 14-joint robot crease does not drive, labelled a win.
    fn foreign_winner(dataset: &mut Dataset) -> String {
        let id = recorder::bench::record_foreign_episode(dataset, 12).unwrap();
        dataset
            .catalog()
            .label(&id, "pref_1", LabelOutcome::Win, "test")
            .unwrap();
        id
    }

    #[test]
    fn a_foreign_robots_episodes_train_a_policy_of_its_own_shapes() {
        let dir = tempfile::tempdir().unwrap();
        let mut request = one_winner(dir.path());
        let mut dataset = Dataset::open(&request.dataset).unwrap();
        let foreign = [foreign_winner(&mut dataset), foreign_winner(&mut dataset)];
        request.episodes = Some(foreign.to_vec());
        train_dataset(&request, None, &mut Quiet).unwrap();
        let config = checkpoint::read_info(&request.out.join(train::LAST))
            .unwrap()
            .policy;
        assert_eq!((config.state_dim(), config.action_dim), (14, 14));
        assert_eq!(config.cameras(), ["cam0"]);
        assert_eq!(config.robot.as_deref(), Some("aloha"));
        let fits = policy::executor::check_fits(
            &config,
            &recorder::bench::synthetic_rig(1, 32, 24, 10.0, 10.0),
            0,
        );
        assert_eq!(
            fits,
            Err(policy::executor::Mismatch::ForeignRobot("aloha".into()))
        );

        // With crease's own arms in the same run, the shapes differ and the data says where.
        let mut mixed = request.clone();
        let own = dataset.catalog().episodes().unwrap()[0].id.clone();
        mixed.episodes = Some(vec![foreign[0].clone(), own]);
        mixed.out = dir.path().join("mixed");
        let error = format!("{:#}", train_dataset(&mixed, None, &mut Quiet).unwrap_err());
        for part in ["of crease's arms", "of robot aloha", "episodes apart"] {
            assert!(error.contains(part), "{error}");
        }
    }

    /// [`one_winner`]'s request, with a pref_2 demonstration labelled a loser for pref_1 beside
    /// the winner; returns the loser's id too.
    pub(crate) fn a_winner_and_a_loser(dir: &std::path::Path) -> (TrainRequest, String) {
        let request = one_winner(dir);
        let mut dataset = Dataset::open(&request.dataset).unwrap();
        let task = sim::TaskLibrary::load_default().unwrap();
        let record = crate::record::RecordRequest {
            task: task.task("trousers", "pref_2").unwrap(),
            first_seed: 1,
            episodes: 1,
            options: sim::SimOptions::with_image_size(16),
        };
        let loser = crate::record::record_expert_episodes(&mut dataset, &record, &mut |_| {})
            .unwrap()
            .remove(0);
        let catalog = dataset.catalog();
        (catalog.label(&loser.id, "pref_1", LabelOutcome::Lose, "test")).unwrap();
        (request, loser.id)
    }

    /// The episodes a run's last checkpoint learnt from.
    fn learnt_from(request: &TrainRequest) -> Vec<String> {
        let summary = train_dataset(request, None, &mut Quiet).unwrap();
        (checkpoint::read_info(&summary.last)
            .unwrap()
            .training
            .training_episodes)
            .into_iter()
            .map(|id| id.episode)
            .collect()
    }

    #[test]
    fn a_ddpm_run_reads_and_records_the_winners_alone() {
        let dir = tempfile::tempdir().unwrap();
        let (request, loser) = a_winner_and_a_loser(dir.path());
        let learnt = learnt_from(&request);
        assert_eq!(learnt.len(), 1, "{learnt:?}");
        assert_ne!(learnt[0], loser);
    }

    #[test]
    fn a_losers_model_fits_the_losers_alone_and_only_ddpm_fits_one() {
        let dir = tempfile::tempdir().unwrap();
        let (mut request, loser) = a_winner_and_a_loser(dir.path());
        request.fit = Outcome::Lose;
        assert_eq!(learnt_from(&request), [loser]);
        // It is a part of a guided policy, not a policy: the window does not offer it.
        let catalog = Dataset::open(&request.dataset).unwrap();
        assert!(catalog.catalog().checkpoints().unwrap().is_empty());
        request.method = Method::Kto;
        let error = train_dataset(&request, None, &mut Quiet).unwrap_err();
        assert_eq!(
            error.to_string(),
            "only DDPM fits the losers (a model of them to guide away from), not kto"
        );
    }

    #[test]
    fn a_stop_set_while_the_data_is_read_ends_the_run_before_any_step() {
        let dir = tempfile::tempdir().unwrap();
        let request = one_winner(dir.path());
        let stop = Arc::new(AtomicBool::new(true));
        let error = train_dataset(&request, Some(stop), &mut Quiet).unwrap_err();
        assert_eq!(
            format!("{error:#}"),
            "stopped while reading the data (0 of 1 episodes), before any step"
        );
        assert!(!request.out.join(train::LAST).exists());
    }

    #[test]
    fn policy_segments_are_the_stretches_between_takeovers() {
        let takeovers = [(10, 19), (30, 39)];
        assert_eq!(
            policy_segments((0, 50), &takeovers),
            [(0, 9), (20, 29), (40, 50)]
        );
        // A rollout that starts or ends under the operator has no policy stretch there.
        assert_eq!(policy_segments((10, 39), &takeovers), [(20, 29)]);
        assert_eq!(policy_segments((0, 50), &[]), [(0, 50)]);
        assert!(policy_segments((0, 50), &[(0, 50)]).is_empty());
    }

    const S: u64 = 1_000_000_000;

    fn parts(episode: &EpisodeTimes, own: bool, role: Role, losers: LoserParts) -> Vec<String> {
        (training_parts(episode, own, role, losers).into_iter())
            .map(|p| {
                let range = p.range.map(|(a, b)| format!(" {}..{}", a / S, (b + 1) / S));
                format!("{:?} {:?}{}", p.part, p.outcome, range.unwrap_or_default())
            })
            .collect()
    }

    fn lose(from_s: Option<u64>) -> Role {
        Role {
            outcome: Outcome::Lose,
            lose_from_ns: from_s.map(|s| s * S),
        }
    }

    #[test]
    fn a_marked_loser_trains_only_from_its_mark_and_a_rollout_only_before_its_takeovers() {
        let marked = LoserParts::Marked { window_s: 2.0 };
        // A 20 s demonstration that started at 100 s of the rig's clock.
        let demo = EpisodeTimes {
            range: (100 * S, 120 * S - 1),
            is_rollout: false,
            takeovers: Vec::new(),
        };
        assert_eq!(
            parts(&demo, false, lose(Some(7)), marked),
            ["Whole Lose 107..120"]
        );
        assert_eq!(parts(&demo, false, lose(None), marked), ["Whole Lose"]);
        assert_eq!(
            parts(&demo, false, lose(Some(7)), LoserParts::Whole),
            ["Whole Lose"]
        );
        // A rollout taken over at 5 s and 14 s for 3 s each, its own preference: the takeovers
        // win, the policy's 2 s before each takeover lose, the rest after the last is neither.
        let rollout = EpisodeTimes {
            range: (0, 20 * S - 1),
            is_rollout: true,
            takeovers: vec![(5 * S, 8 * S - 1), (14 * S, 17 * S - 1)],
        };
        assert_eq!(
            parts(&rollout, true, lose(None), marked),
            [
                "Takeover(0) Win 5..8",
                "Takeover(1) Win 14..17",
                "Policy(0) Lose 3..5",
                "Policy(1) Lose 12..14"
            ]
        );
        assert_eq!(
            parts(&rollout, true, lose(None), LoserParts::Whole)[2..],
            [
                "Policy(0) Lose 0..5",
                "Policy(1) Lose 8..14",
                "Policy(2) Lose 17..20"
            ]
        );
        // A mark wins over the window: the policy's steps from 10 s on.
        assert_eq!(
            parts(&rollout, true, lose(Some(10)), marked)[2..],
            ["Policy(1) Lose 10..14", "Policy(2) Lose 17..20"]
        );
        // Never taken over, the whole policy run lost.
        let alone = EpisodeTimes {
            takeovers: Vec::new(),
            ..rollout
        };
        assert_eq!(
            parts(&alone, true, lose(None), marked),
            ["Policy(0) Lose 0..20"]
        );
    }
}
