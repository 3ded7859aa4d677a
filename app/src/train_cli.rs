//! `crease train`: trains a policy on a dataset's catalog with DDPM or a preference loss.
//!
//! Data per preference P: winners are episodes labelled `win` for P, plus unlabelled episodes
//! recorded as demonstrations of P; losers are episodes labelled `lose` for P. DDPM trains on the
//! winners (a reference policy is a DDPM policy on another preference's demonstrations). Rollouts
//! count only through their operator-controlled takeover segments, with To - 1 steps of
//! observation context before each. Episodes are decoded once into memory.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use policy::checkpoint::{self, TrainingRecord};
use policy::data::{Episode, EpisodeSet, Outcome, Step, fit_normalizers};
use policy::executor::POLICY_RATE_HZ;
use policy::loss::{self, Method};
use policy::model::Network;
use policy::train::{self, Progress, TrainData, TrainOptions, TrainSummary};
use policy::trainer::Trainer;
use policy::{DiffusionPolicy, Image, ObservationConfig, PolicyConfig, Precision};
use recorder::{
    Catalog, CheckpointEntry, DataRole, Dataset, EpisodeRow, EpisodeSource, EvaluationRecord,
    LabelOutcome, TrainingData,
};
use serde::{Deserialize, Serialize};

#[derive(Args, Clone, Debug)]
pub struct TrainArgs {
    /// Dataset directory (with its catalog).
    #[arg(long)]
    pub dataset: PathBuf,
    /// ddpm, dpo, rpo, kto, rko or rko-norw.
    #[arg(long, value_parser = |s: &str| Method::parse(s))]
    pub method: Method,
    /// The preference to train for, e.g. pref_1.
    #[arg(long)]
    pub pref: String,
    /// Only this garment's episodes (preference names repeat across garments).
    #[arg(long)]
    pub garment: Option<String>,
    /// Frozen reference checkpoint (preference methods); the policy starts from it unless
    /// --init says otherwise.
    #[arg(long)]
    pub reference: Option<PathBuf>,
    /// Warm-start from this checkpoint (incremental retraining).
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Preset for a policy trained from scratch: paper, lite or lite-lowdim.
    #[arg(long, default_value = "lite")]
    pub preset: String,
    /// Optimiser steps.
    #[arg(long, default_value_t = 20_000)]
    pub steps: usize,
    /// Batch size (the paper's is 64).
    #[arg(long, default_value_t = loss::BATCH_SIZE)]
    pub batch: usize,
    /// Learning rate. Default: 1e-4 from scratch (Chi et al.), 3e-5 when fine-tuning (paper).
    #[arg(long)]
    pub lr: Option<f64>,
    /// Loss temperature beta. Default: the paper's for the method.
    #[arg(long)]
    pub beta: Option<f64>,
    /// Validate and checkpoint every this many steps.
    #[arg(long, default_value_t = 500)]
    pub eval_every: usize,
    /// Output folder for the `best` and `last` checkpoints and checkpoints.json.
    #[arg(long, default_value = "checkpoints")]
    pub out: PathBuf,
    /// Continue from OUT/last (weights, EMA, optimiser, data split).
    #[arg(long)]
    pub resume: bool,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Number format of training: f32, or bf16 (mixed precision: bf16 activations over the
    /// f32 weights; faster for the paper preset on CPUs with bf16 units).
    #[arg(long, default_value = "f32", value_parser = parse_training_precision)]
    pub precision: Precision,
}

/// Parses `f32` or `bf16`; int8 is an inference format.
fn parse_training_precision(text: &str) -> Result<Precision, String> {
    match crate::eval_cli::parse_precision(text)? {
        Precision::Int8 => Err("`int8` is an inference format: train in f32 or bf16".into()),
        precision => Ok(precision),
    }
}

/// The checkpoint index `crease train` keeps in its output folder.
pub const CHECKPOINT_INDEX: &str = "checkpoints.json";

/// One line of `checkpoints.json`: the checkpoint index kept next to the checkpoints (the
/// dataset's catalog records them too, see `register`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct IndexEntry {
    /// Absolute path of the checkpoint folder.
    pub path: PathBuf,
    pub method: String,
    pub preference: Option<String>,
    pub step: usize,
    pub validation_loss: Option<f64>,
    pub validation_reward_margin: Option<f64>,
    pub dataset: Option<String>,
    pub episodes: usize,
    /// The latest simulator evaluation of these weights (`crease eval`, or the GUI).
    #[serde(default)]
    pub evaluation: Option<EvaluationEntry>,
}

/// A checkpoint's score in the simulator.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvaluationEntry {
    pub task: String,
    pub runs: usize,
    pub score_mean: f64,
    pub score_std: f64,
    /// Inference number format; indexes written before it existed were f32.
    #[serde(default)]
    pub precision: policy::Precision,
}

/// The entries of `folder`'s checkpoint index; none if there is no index yet.
pub fn read_index(folder: &Path) -> Result<Vec<IndexEntry>> {
    let path = folder.join(CHECKPOINT_INDEX);
    match std::fs::read_to_string(&path) {
        Ok(text) => serde_json::from_str(&text)
            .with_context(|| format!("{}: not a checkpoint index", path.display())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Vec::new()),
        Err(e) => Err(e).with_context(|| format!("reading {}", path.display())),
    }
}

/// The checkpoints indexed in `folder` and in its immediate subfolders (one per training run,
/// as the GUI makes them), in path order.
pub fn read_indexes_under(folder: &Path) -> Result<Vec<IndexEntry>> {
    let mut entries = read_index(folder)?;
    if let Ok(children) = std::fs::read_dir(folder) {
        for child in children.flatten() {
            if child.path().join(CHECKPOINT_INDEX).is_file() {
                entries.extend(read_index(&child.path())?);
            }
        }
    }
    entries.sort_by(|a, b| a.path.cmp(&b.path));
    Ok(entries)
}

/// Replaces `folder`'s index atomically.
fn write_index(folder: &Path, index: &[IndexEntry]) -> Result<()> {
    let staging = folder.join(format!(".{CHECKPOINT_INDEX}.tmp"));
    std::fs::write(&staging, serde_json::to_string_pretty(index)?)?;
    std::fs::rename(&staging, folder.join(CHECKPOINT_INDEX))?;
    Ok(())
}

/// Keeps `report` as the evaluation of its checkpoint in the index of the checkpoint's folder,
/// when that index lists it (a checkpoint outside any index is left alone), and in the catalog of
/// the dataset it was trained on, when that dataset is still there.
pub fn record_evaluation(checkpoint: &Path, report: &crate::eval_cli::Report) -> Result<()> {
    let dir = std::fs::canonicalize(checkpoint)
        .with_context(|| format!("resolving {}", checkpoint.display()))?;
    let info = checkpoint::read_info(&dir)?;
    let catalog_file = (info.training.dataset.as_ref())
        .map(|d| Path::new(d).join(recorder::dataset::CATALOG_FILE))
        .filter(|f| f.is_file());
    if let Some(file) = catalog_file {
        let evaluation = EvaluationRecord {
            task: report.task.clone(),
            runs: report.runs.len() as i64,
            score_mean: report.score_mean,
            score_std: report.score_std,
            success_rate: report.success_rate,
            precision: report.precision.name().into(),
        };
        match Catalog::open(&file)
            .and_then(|c| c.record_evaluation(&dir.display().to_string(), &evaluation))
        {
            // Trained before checkpoints were catalogued: the index below still keeps it.
            Ok(()) | Err(recorder::RecorderError::UnknownCheckpoint { .. }) => {}
            Err(e) => {
                return Err(e)
                    .with_context(|| format!("recording the evaluation in {}", file.display()));
            }
        }
    }
    let Some(folder) = dir.parent() else {
        return Ok(());
    };
    let mut index = read_index(folder)?;
    let Some(entry) = index.iter_mut().find(|e| e.path == dir) else {
        return Ok(());
    };
    entry.evaluation = Some(EvaluationEntry {
        task: report.task.clone(),
        runs: report.runs.len(),
        score_mean: report.score_mean,
        score_std: report.score_std,
        precision: report.precision,
    });
    write_index(folder, &index)
}

/// `crease train`: [`train_dataset`] with a progress bar, a line per checkpoint and a summary.
pub fn run(args: TrainArgs) -> Result<()> {
    let started = Instant::now();
    let bar = ProgressBar::new(args.steps as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{bar:30} {pos}/{len} [{elapsed_precise} < {eta_precise}] {msg}",
        )
        .expect("a valid template"),
    );
    bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    let preference = args.method.is_preference();
    let eval_every = args.eval_every.max(1);
    let mut shown = false;
    let summary = train_dataset(
        &args,
        None,
        &mut |line| bar.suspend(|| eprintln!("{line}")),
        &mut |p| {
            if !shown {
                // Drawn from the first step on, after the decoding bar has gone.
                bar.set_draw_target(indicatif::ProgressDrawTarget::stderr());
                shown = true;
            }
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
            // A line per checkpoint, so a log (or a terminal scrolled back) keeps the curve.
            if p.step % eval_every == 0 || p.step == p.total {
                let action_mse = p
                    .action_mse
                    .map_or(String::new(), |m| format!(" val action mse {m:.4}"));
                // (`suspend` holds the bar's lock: read the message before.)
                let line = format!("step {}: {}{action_mse}", p.step, bar.message());
                bar.suspend(|| eprintln!("{line}"));
            }
        },
    )?;
    bar.finish();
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

/// Trains as `args` say: reads the catalog's winners and losers for the preference, holds out
/// a validation split, trains, and registers `last` and `best` in `OUT/checkpoints.json`.
/// `log` gets a line per phase (device, data, model); `progress` every step; `stop` ends the
/// run early with `last` written.
pub fn train_dataset(
    args: &TrainArgs,
    stop: Option<Arc<AtomicBool>>,
    log: &mut dyn FnMut(&str),
    progress: &mut dyn FnMut(&Progress),
) -> Result<TrainSummary> {
    let device = policy::device::select_device();
    log(&format!("device: {}", policy::device::describe(device)));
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
        args.garment.as_deref(),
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
    log(&format!(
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
    ));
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
    log(&format!(
        "decoded into memory in {:.1} s",
        started.elapsed().as_secs_f64()
    ));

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
    trainer.set_precision(args.precision)?;
    if let Some(beta) = args.beta {
        trainer.beta = beta;
    }
    if let Some(dir) = &init_optimizer {
        checkpoint::load_optimizer(dir, &mut trainer.optimizer)?;
    }
    let counts = trainer.policy.param_counts();
    log(&format!(
        "policy: preset {}, {} parameters ({} U-Net, {} encoders), cameras [{}], training in {}",
        config.preset,
        counts.total,
        counts.unet,
        counts.encoders,
        config.cameras().join(", "),
        args.precision
    ));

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
        stop,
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
        dataset: Some(
            std::fs::canonicalize(&args.dataset)
                .unwrap_or_else(|_| args.dataset.clone())
                .display()
                .to_string(),
        ),
        training_episodes: ids(&train_eps),
        validation_episodes: ids(&validation_eps),
        reference: args.reference.as_ref().map(|p| p.display().to_string()),
        init: args.init.as_ref().map(|p| p.display().to_string()),
        validation_loss: None,
        validation_reward_margin: None,
        validation_action_mse: None,
        precision: args.precision,
    };

    let summary = train::train(&mut trainer, &data, &options, record, progress)?;
    for dir in [&summary.last, &summary.best] {
        register(&args.out, dir, dataset.catalog(), args.garment.as_deref())?;
    }
    Ok(summary)
}

/// Rollouts train only through their takeover segments; checkpoints name those
/// `<episode id>#takeover<k>`.
const TAKEOVER_MARK: &str = "#takeover";

/// The id a checkpoint's training record gives an episode, or takeover segment `k` of one.
fn data_id(episode: &str, takeover_segment: Option<usize>) -> String {
    match takeover_segment {
        Some(k) => format!("{episode}{TAKEOVER_MARK}{k}"),
        None => episode.to_string(),
    }
}

/// The catalog's view of a training-record id: the episode and the takeover segment.
fn training_data(id: &str, role: DataRole) -> TrainingData {
    let segment = (id.rsplit_once(TAKEOVER_MARK)).and_then(|(e, k)| Some((e, k.parse().ok()?)));
    let (episode_id, takeover_segment) = match segment {
        Some((episode, k)) => (episode, Some(k)),
        None => (id, None),
    };
    TrainingData {
        episode_id: episode_id.to_string(),
        takeover_segment,
        role,
    }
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

/// What a run for one preference would train on, counted from the catalog without decoding.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct DataCounts {
    /// Demonstrations that win for the preference (labelled so, or recorded for it).
    pub winning_demonstrations: usize,
    /// Rollouts that win, whose operator takeover segments are demonstrations.
    pub winning_rollouts: usize,
    /// Takeover segments of the winning rollouts.
    pub takeover_segments: usize,
    /// Episodes labelled as losing for the preference.
    pub losing: usize,
    /// Finished episodes of the garment that neither win nor lose (e.g. a reference set).
    pub other: usize,
}

/// The finished episodes of the catalog, of `garment` if given, with their role for `pref`.
fn episodes_for(
    catalog: &Catalog,
    garment: Option<&str>,
    pref: &str,
) -> Result<Vec<(EpisodeRow, Option<Outcome>)>> {
    let labels: BTreeMap<String, LabelOutcome> = catalog
        .current_labels()?
        .into_iter()
        .filter(|l| l.preference == pref)
        .map(|l| (l.episode_id, l.outcome))
        .collect();
    let mut rows = catalog.episodes_with_status(recorder::EpisodeStatus::Complete)?;
    rows.extend(catalog.episodes_with_status(recorder::EpisodeStatus::Recovered)?);
    Ok(rows
        .into_iter()
        .filter(|row| garment.is_none_or(|g| row.garment == g))
        .map(|row| {
            let outcome = match labels.get(&row.id) {
                Some(LabelOutcome::Win) => Some(Outcome::Win),
                Some(LabelOutcome::Lose) => Some(Outcome::Lose),
                None if row.preference.as_deref() == Some(pref) => Some(Outcome::Win),
                None => None,
            };
            (row, outcome)
        })
        .collect())
}

/// Counts what training for `pref` (of `garment`, if given) would use, from a dataset's catalog.
pub fn data_counts(catalog: &Catalog, garment: Option<&str>, pref: &str) -> Result<DataCounts> {
    let mut counts = DataCounts::default();
    for (row, outcome) in episodes_for(catalog, garment, pref)? {
        let rollout = row.source == EpisodeSource::Rollout.name();
        match outcome {
            Some(Outcome::Win) if rollout => {
                counts.winning_rollouts += 1;
                counts.takeover_segments += row.takeovers.max(0) as usize;
            }
            Some(Outcome::Win) => counts.winning_demonstrations += 1,
            Some(Outcome::Lose) => counts.losing += 1,
            None => counts.other += 1,
        }
    }
    Ok(counts)
}

/// Reads winners and losers of `pref` from the catalog, resampled to the policy rate.
fn load_episodes(
    dataset: &Dataset,
    garment: Option<&str>,
    pref: &str,
    config: &PolicyConfig,
    fitting: bool,
) -> Result<Vec<LoadedEpisode>> {
    let rows = episodes_for(dataset.catalog(), garment, pref)?;
    let bar = ProgressBar::new(rows.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("decoding {bar:30} {pos}/{len} episodes {msg}")
            .expect("a valid template"),
    );
    let mut episodes = Vec::new();
    for (row, outcome) in rows {
        bar.inc(1);
        let Some(outcome) = outcome else {
            continue;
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
            let id = data_id(&row.id, segment.map(|_| index));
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

/// Adds or updates a checkpoint in `OUT/checkpoints.json` (new weights: no evaluation yet),
/// and records it with the data it learnt from in the dataset's catalog.
fn register(out: &Path, dir: &Path, catalog: &Catalog, garment: Option<&str>) -> Result<()> {
    let info = checkpoint::read_info(dir)?;
    let path =
        std::fs::canonicalize(dir).with_context(|| format!("resolving {}", dir.display()))?;
    let training = &info.training;
    let data: Vec<TrainingData> = (training.training_episodes.iter())
        .map(|id| training_data(id, DataRole::Training))
        .chain(
            (training.validation_episodes.iter()).map(|id| training_data(id, DataRole::Validation)),
        )
        .collect();
    let entry = CheckpointEntry {
        path: path.display().to_string(),
        method: training.method.name().into(),
        garment: garment.map(str::to_string),
        preference: training.preference.clone(),
        preset: info.policy.preset.clone(),
        step: training.step as i64,
        validation_loss: training.validation_loss,
        validation_reward_margin: training.validation_reward_margin,
    };
    catalog
        .register_checkpoint(&entry, &data)
        .with_context(|| format!("registering {} in the catalog", path.display()))?;
    let mut index = read_index(out)?;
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
        evaluation: None,
    });
    write_index(out, &index)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn takeover_segment_ids_round_trip_into_catalog_rows() {
        let segment = training_data(&data_id("ep-1", Some(3)), DataRole::Training);
        assert_eq!(
            (segment.episode_id.as_str(), segment.takeover_segment),
            ("ep-1", Some(3))
        );
        let whole = training_data(&data_id("ep-2", None), DataRole::Validation);
        assert_eq!(
            (whole.episode_id.as_str(), whole.takeover_segment),
            ("ep-2", None)
        );
        assert_eq!(whole.role, DataRole::Validation);
        // An id that merely contains the mark is an episode id, not a segment.
        let odd = training_data("ep#takeoverX", DataRole::Training);
        assert_eq!(
            (odd.episode_id.as_str(), odd.takeover_segment),
            ("ep#takeoverX", None)
        );
    }
}
