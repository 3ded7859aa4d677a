//! `crease train`: trains a policy on a dataset's catalog with DDPM or a preference loss.
//!
//! Data per preference P: winners are episodes labelled `win` for P, plus unlabelled episodes
//! recorded as demonstrations of P; losers are episodes labelled `lose` for P. DDPM trains on the
//! winners (a reference policy is a DDPM policy on another preference's demonstrations). Rollouts
//! count only through their operator-controlled takeover segments, with To - 1 steps of
//! observation context before each. Episodes are decoded once into memory.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use policy::checkpoint::{self, TrainingRecord};
use policy::data::{Episode, EpisodeSet, Outcome, Step, fit_normalizers};
use policy::loss::{self, Method};
use policy::model::Network;
use policy::train::{self, TrainData, TrainOptions};
use policy::trainer::Trainer;
use policy::{DiffusionPolicy, Image, ObservationConfig, PolicyConfig};
use recorder::{Dataset, EpisodeSource, LabelOutcome};
use serde::{Deserialize, Serialize};

/// Policy rate of every preset, Hz.
const POLICY_RATE_HZ: f64 = 10.0;

#[derive(Args)]
pub struct TrainArgs {
    /// Dataset directory (with its catalog).
    #[arg(long)]
    dataset: PathBuf,
    /// ddpm, dpo, rpo, kto, rko or rko-norw.
    #[arg(long, value_parser = |s: &str| Method::parse(s))]
    method: Method,
    /// The preference to train for, e.g. pref_1.
    #[arg(long)]
    pref: String,
    /// Frozen reference checkpoint (preference methods); the policy starts from it unless
    /// --init says otherwise.
    #[arg(long)]
    reference: Option<PathBuf>,
    /// Warm-start from this checkpoint (incremental retraining).
    #[arg(long)]
    init: Option<PathBuf>,
    /// Preset for a policy trained from scratch: paper, lite or lite-lowdim.
    #[arg(long, default_value = "lite")]
    preset: String,
    /// Optimiser steps.
    #[arg(long, default_value_t = 20_000)]
    steps: usize,
    /// Batch size (the paper's is 64).
    #[arg(long, default_value_t = loss::BATCH_SIZE)]
    batch: usize,
    /// Learning rate. Default: 1e-4 from scratch (Chi et al.), 3e-5 when fine-tuning (paper).
    #[arg(long)]
    lr: Option<f64>,
    /// Loss temperature beta. Default: the paper's for the method.
    #[arg(long)]
    beta: Option<f64>,
    /// Validate and checkpoint every this many steps.
    #[arg(long, default_value_t = 500)]
    eval_every: usize,
    /// Output folder for the `best` and `last` checkpoints and checkpoints.json.
    #[arg(long, default_value = "checkpoints")]
    out: PathBuf,
    /// Continue from OUT/last (weights, EMA, optimiser, data split).
    #[arg(long)]
    resume: bool,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

/// One line of `checkpoints.json`: the checkpoint index kept next to the checkpoints (the
/// catalog has no checkpoint table yet).
#[derive(Debug, Serialize, Deserialize)]
struct IndexEntry {
    path: String,
    method: String,
    preference: Option<String>,
    step: usize,
    validation_loss: Option<f64>,
    validation_reward_margin: Option<f64>,
    dataset: Option<String>,
    episodes: usize,
}

pub fn run(args: TrainArgs) -> Result<()> {
    let device = policy::device::select_device();
    eprintln!("device: {}", policy::device::describe(device));
    let started = Instant::now();

    let last = args.out.join(train::LAST);
    let resume_info = if args.resume {
        Some(
            checkpoint::read_info(&last)
                .with_context(|| format!("--resume needs {}", last.display()))?,
        )
    } else {
        None
    };
    // The starting point of the weights, and the configuration it fixes.
    let start_from = match (&resume_info, &args.init, &args.reference) {
        (Some(_), _, _) => Some(last.clone()),
        (None, Some(init), _) => Some(init.clone()),
        (None, None, Some(reference)) => Some(reference.clone()),
        (None, None, None) => None,
    };
    if args.method.is_preference() && args.reference.is_none() {
        bail!("--method {} needs --reference CHECKPOINT", args.method);
    }
    let base_config = match &start_from {
        Some(dir) => Some(checkpoint::read_info(dir)?.policy),
        None => None,
    };

    let dataset = Dataset::open(&args.dataset)
        .with_context(|| format!("opening dataset {}", args.dataset.display()))?;
    let preset = PolicyConfig::preset(&args.preset).map_err(anyhow::Error::msg)?;
    let mut episodes = load_episodes(
        &dataset,
        &args.pref,
        base_config.as_ref().unwrap_or(&preset),
        base_config.is_none(),
    )?;
    let config = match &base_config {
        Some(config) => config.clone(),
        None => fit_config(preset, &episodes)?,
    };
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
    eprintln!(
        "data: {} winners, {} losers for {} ({} + {} held out), {} samples",
        winners.len(),
        losers.len(),
        args.pref,
        val_winners.len(),
        val_losers.len(),
        train_eps
            .iter()
            .map(|e| e.episode.steps.iter().filter(|s| !s.context).count())
            .sum::<usize>()
    );
    if winners.is_empty() {
        bail!(
            "{}: no winning demonstrations for {}",
            args.dataset.display(),
            args.pref
        );
    }
    if args.method.is_preference() && losers.is_empty() {
        bail!(
            "{}: no losing demonstrations for {} (label some with `crease dataset label --lose`)",
            args.dataset.display(),
            args.pref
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
    if start_from.is_some() && resume_info.is_none() && args.init.is_none() {
        // Initialised from the reference: its EMA is the policy the reference stands for.
        policy.network.vs.copy(&policy.ema.vs)?;
    }
    let normalizers = policy.normalizers.clone();
    let set = |list: &[&Episode]| EpisodeSet::new(list, &config, &normalizers);
    let data = if args.method.is_preference() {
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
        TrainData::Demonstrations {
            train: set(&winners)?,
            validation: (!val_winners.is_empty())
                .then(|| set(&val_winners))
                .transpose()?,
        }
    };
    eprintln!(
        "decoded into memory in {:.1} s",
        started.elapsed().as_secs_f64()
    );

    let reference = match &args.reference {
        Some(dir) if args.method.is_preference() => {
            let (reference, _) = checkpoint::load(dir, device)?;
            if reference.config != config {
                bail!(
                    "{}: the reference's configuration differs from the policy's",
                    dir.display()
                );
            }
            Some(Network::copy_of(&reference.config, &reference.ema)?)
        }
        _ => None,
    };
    let mut trainer = Trainer::new(policy, reference, args.method)?;
    if let Some(beta) = args.beta {
        trainer.beta = beta;
    }
    if let Some(dir) = &init_optimizer {
        checkpoint::load_optimizer(dir, &mut trainer.optimizer)?;
    }
    let counts = trainer.policy.param_counts();
    eprintln!(
        "policy: preset {}, {} parameters ({} U-Net, {} encoders), cameras [{}]",
        config.preset,
        counts.total,
        counts.unet,
        counts.encoders,
        config.cameras().join(", ")
    );

    let fine_tuning = start_from.is_some();
    let options = TrainOptions {
        steps: args.steps,
        batch_size: args.batch,
        learning_rate: args.lr.unwrap_or(if fine_tuning {
            loss::LEARNING_RATE
        } else {
            1e-4
        }),
        warmup_steps: if fine_tuning {
            0
        } else {
            500.min(args.steps / 10)
        },
        eval_every: args.eval_every.max(1),
        validation_samples: 64,
        seed: args.seed,
        out: args.out.clone(),
    };
    let ids = |list: &[&LoadedEpisode]| {
        list.iter()
            .map(|e| e.episode.id.clone())
            .collect::<Vec<_>>()
    };
    let record = TrainingRecord {
        method: args.method,
        step: 0,
        loss: f64::NAN,
        preference: Some(args.pref.clone()),
        dataset: Some(args.dataset.display().to_string()),
        training_episodes: ids(&train_eps),
        validation_episodes: ids(&validation_eps),
        reference: args.reference.as_ref().map(|p| p.display().to_string()),
        init: args.init.as_ref().map(|p| p.display().to_string()),
        validation_loss: None,
        validation_reward_margin: None,
    };

    let bar = ProgressBar::new(args.steps as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{bar:30} {pos}/{len} [{elapsed_precise} < {eta_precise}] {msg}",
        )
        .expect("a valid template"),
    );
    bar.set_position(trainer.optimizer.steps_taken() as u64);
    let preference = args.method.is_preference();
    let summary = train::train(&mut trainer, &data, &options, record, &mut |p| {
        bar.set_position(p.step as u64);
        let validation = p.validation.map_or("-".into(), |v| format!("{v:.4}"));
        bar.set_message(if preference {
            format!(
                "{:.2} steps/s loss {:.4} margin {:+.4} acc {:.2} val margin {validation}",
                p.steps_per_s, p.loss, p.reward_margin, p.implicit_accuracy
            )
        } else {
            format!(
                "{:.2} steps/s loss {:.4} val loss {validation}",
                p.steps_per_s, p.loss
            )
        });
    })?;
    bar.finish();
    for dir in [&summary.last, &summary.best] {
        register(&args.out, dir)?;
    }
    eprintln!(
        "trained {} steps in {:.0} s; best {} ({}), last {}",
        summary.steps,
        started.elapsed().as_secs_f64(),
        summary.best.display(),
        summary
            .best_metric
            .map_or("no validation data".into(), |m| format!("{m:.4}")),
        summary.last.display()
    );
    Ok(())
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

/// Reads winners and losers of `pref` from the catalog, resampled to the policy rate.
fn load_episodes(
    dataset: &Dataset,
    pref: &str,
    config: &PolicyConfig,
    fitting: bool,
) -> Result<Vec<LoadedEpisode>> {
    let catalog = dataset.catalog();
    let labels: BTreeMap<String, LabelOutcome> = catalog
        .current_labels()?
        .into_iter()
        .filter(|l| l.preference == pref)
        .map(|l| (l.episode_id, l.outcome))
        .collect();
    let mut rows = catalog.episodes_with_status(recorder::EpisodeStatus::Complete)?;
    rows.extend(catalog.episodes_with_status(recorder::EpisodeStatus::Recovered)?);
    let bar = ProgressBar::new(rows.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("decoding {bar:30} {pos}/{len} episodes {msg}")
            .expect("a valid template"),
    );
    let mut episodes = Vec::new();
    for row in rows {
        bar.inc(1);
        let outcome = match labels.get(&row.id) {
            Some(LabelOutcome::Win) => Outcome::Win,
            Some(LabelOutcome::Lose) => Outcome::Lose,
            None if row.preference.as_deref() == Some(pref) => Outcome::Win,
            None => continue,
        };
        let reader = dataset.open_episode(&row.id)?;
        let segments: Vec<Option<(u64, u64)>> = if reader.meta().source == EpisodeSource::Rollout {
            let end = reader.time_range().1;
            reader
                .takeovers()
                .iter()
                .map(|s| Some((s.start_ns, s.end_ns.unwrap_or(end))))
                .collect()
        } else {
            vec![None]
        };
        for (index, segment) in segments.into_iter().enumerate() {
            let context = if segment.is_some() {
                config.n_obs_steps - 1
            } else {
                0
            };
            let steps = reader
                .training_steps(POLICY_RATE_HZ, segment, context)
                .with_context(|| format!("reading episode {}", row.id))?;
            let id = if segment.is_some() {
                format!("{}#takeover{index}", row.id)
            } else {
                row.id.clone()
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
                });
            }
        }
        bar.set_message(row.id);
    }
    bar.finish_and_clear();
    if !fitting {
        for episode in &mut episodes {
            episode.order_cameras(config)?;
        }
    }
    Ok(episodes)
}

/// A preset adapted to the data: the recorded cameras (in recording order) and image size, or
/// the low-dimensional observation length.
fn fit_config(preset: PolicyConfig, episodes: &[LoadedEpisode]) -> Result<PolicyConfig> {
    let Some(first) = episodes.first() else {
        bail!("no episodes to train on");
    };
    let step = &first.episode.steps[0];
    let mut config = match &preset.observation {
        ObservationConfig::LowDim { .. } => preset.clone().with_obs_dim(step.state.len()),
        ObservationConfig::Images { .. } => preset.clone().with_cameras(first.cameras.clone()),
    };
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
    config.validate().map_err(anyhow::Error::msg)?;
    Ok(config)
}

/// Holds out about one episode in ten per outcome, chosen by a hash of the id so the split is
/// stable as new episodes arrive; `fixed` (from a resumed checkpoint) wins.
fn split<'a>(
    episodes: &'a [LoadedEpisode],
    fixed: Option<&Vec<String>>,
) -> (Vec<&'a LoadedEpisode>, Vec<&'a LoadedEpisode>) {
    let held_out = |e: &LoadedEpisode| match fixed {
        Some(ids) => ids.contains(&e.episode.id),
        None => {
            let same = episodes
                .iter()
                .filter(|o| o.episode.outcome == e.episode.outcome)
                .count();
            same >= 5 && fnv(&e.episode.id).is_multiple_of(10)
        }
    };
    episodes.iter().partition(|e| !held_out(e))
}

fn fnv(text: &str) -> u64 {
    text.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

/// Adds or updates a checkpoint in `OUT/checkpoints.json`.
fn register(out: &Path, dir: &Path) -> Result<()> {
    let info = checkpoint::read_info(dir)?;
    let index_path = out.join("checkpoints.json");
    let mut index: Vec<IndexEntry> = match std::fs::read_to_string(&index_path) {
        Ok(text) => serde_json::from_str(&text)
            .with_context(|| format!("{}: not a checkpoint index", index_path.display()))?,
        Err(_) => Vec::new(),
    };
    let path = dir.display().to_string();
    index.retain(|e| e.path != path);
    index.push(IndexEntry {
        path,
        method: info.training.method.name().into(),
        preference: info.training.preference.clone(),
        step: info.training.step,
        validation_loss: info.training.validation_loss,
        validation_reward_margin: info.training.validation_reward_margin,
        dataset: info.training.dataset.clone(),
        episodes: info.training.training_episodes.len(),
    });
    let staging = out.join(".checkpoints.json.tmp");
    std::fs::write(&staging, serde_json::to_string_pretty(&index)?)?;
    std::fs::rename(&staging, &index_path)?;
    Ok(())
}
