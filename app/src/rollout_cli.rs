//! `crease rollout`: headless policy rollouts on the simulated rig through the control loop and
//! safety filter, each recorded into a dataset and scored; with `--auto-takeover` the scripted
//! expert takes over when the policy stalls or goes wrong, and the takeover segments are marked
//! in the episode.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use policy::executor::SteppedExecutor;
use recorder::{Dataset, EpisodeMeta, EpisodeSource, WriterOptions};
use rig::Robot;
use serde::Serialize;
use sim::driver::SimDriver;
use sim::{Expert, SimRig};
use teleop::supervisor::{AutoTakeover, AutoTakeoverConfig};
use teleop::takeover::TakeoverSegment;

use crate::rig_spec::RigSpec;
use workflows::episode_sink::EpisodeSink;
use workflows::stepped_policy::{self, SteppedPolicy};

/// Roll a checkpoint out on a rig, recorded and scored.
#[derive(Args)]
pub struct RolloutArgs {
    /// The rig: `sim:GARMENT/PREFERENCE` (the task rolled out and scored), or a rig file.
    #[arg(long)]
    rig: RigSpec,
    /// Checkpoint directory (as written by `crease train`).
    #[arg(long)]
    checkpoint: PathBuf,
    #[arg(long, default_value_t = 1)]
    episodes: u64,
    /// Dataset directory the episodes are recorded into.
    #[arg(long)]
    dataset: PathBuf,
    /// Let the scripted expert take over when the policy stalls or undoes progress.
    #[arg(long)]
    auto_takeover: bool,
    /// Seconds without score progress that count as a stall.
    #[arg(long, default_value_t = 8.0)]
    stall_s: f64,
    /// Seed of the first episode; episode k uses seed + k.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Garment assets directory (default: the built-in assets or CREASE_ASSETS).
    #[arg(long)]
    assets: Option<PathBuf>,
    /// Number format of inference: f32 as trained, bf16 or int8 (see `crease eval --help`).
    #[arg(long, default_value = "f32", value_parser = policy::Precision::parse)]
    precision: policy::Precision,
    #[arg(long)]
    json: bool,
}

/// One recorded rollout.
#[derive(Serialize)]
struct RolloutEpisode {
    seed: u64,
    score: f64,
    end_reason: String,
    sim_seconds: f64,
    ticks: u64,
    takeovers: Vec<TakeoverSegment>,
    inferences: u64,
    episode: String,
}

pub fn run(args: RolloutArgs) -> Result<()> {
    let (garment, preference) = args.rig.simulated_task()?;
    if args.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    if !(args.stall_s.is_finite() && args.stall_s > 0.0) {
        bail!(
            "--stall-s {} must be a positive number of seconds",
            args.stall_s
        );
    }
    let (loaded, task, image_size) = workflows::evaluate::load_for_sim(
        &args.checkpoint,
        args.assets.as_deref(),
        garment,
        preference,
        args.precision,
    )?;
    let mut dataset = Dataset::create_or_open(&args.dataset)
        .with_context(|| format!("opening dataset {}", args.dataset.display()))?;
    let policy = Arc::new(Mutex::new(SteppedPolicy::new(SteppedExecutor::new(loaded))));

    let bar = ProgressBar::new(args.episodes);
    bar.set_style(
        ProgressStyle::with_template(
            "rollout {bar:30} {pos}/{len} episodes [{elapsed_precise} < {eta_precise}] {msg}",
        )
        .expect("a valid template"),
    );
    let mut episodes = Vec::new();
    for k in 0..args.episodes {
        let seed = args.seed + k;
        let rig = SimDriver::new(SimRig::new(
            &task,
            seed,
            sim::SimOptions::with_image_size(image_size),
        ));
        let mut meta = EpisodeMeta::new(
            garment,
            task.key(),
            if args.auto_takeover {
                "expert"
            } else {
                "policy"
            },
            EpisodeSource::Rollout,
            rig.description().clone(),
        );
        meta.preference = Some(preference.to_string());
        meta.seed = Some(seed);
        // Stepped rollouts run faster than real time: the recorder must keep up, not drop.
        let options = WriterOptions {
            block_when_full: true,
            ..WriterOptions::default()
        };
        let writer = Arc::new(Mutex::new(Some(dataset.begin_episode(meta, options)?)));
        let sink = EpisodeSink::new(writer.clone());
        let supervisor = args.auto_takeover.then(|| {
            let config = AutoTakeoverConfig {
                stall_s: args.stall_s,
            };
            AutoTakeover::new(Expert::new(&task, seed), config)
        });
        let mut ticks = 0;
        let (control, segments) = stepped_policy::run_episode(
            &policy,
            rig,
            Some(writer.clone()),
            |control| {
                let control = control.with_sink(Box::new(sink));
                match supervisor {
                    Some(supervisor) => control.with_operator(Box::new(supervisor)),
                    None => control,
                }
            },
            |_| ticks += 1,
        )
        .with_context(|| format!("episode {seed}"))?;
        let sim = control.rig().sim();
        let report = sim.score().clone();
        let end_reason = report.end.map_or("none".into(), |r| r.to_string());
        let mut writer = writer
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .take()
            .expect("the sink leaves the writer in place");
        let mut outcome = BTreeMap::new();
        outcome.insert("score".to_string(), format!("{:.6}", report.score));
        outcome.insert("end_reason".to_string(), end_reason.clone());
        outcome.insert("takeovers".to_string(), segments.len().to_string());
        writer.record_outcome(outcome)?;
        let summary = dataset.finish_episode(writer)?;
        bar.set_message(format!(
            "last score {:.2}, {} takeover(s)",
            report.score,
            segments.len()
        ));
        bar.inc(1);
        episodes.push(RolloutEpisode {
            seed,
            score: report.score,
            end_reason,
            sim_seconds: sim.time_s(),
            ticks,
            takeovers: segments,
            inferences: stepped_policy::lock(&policy).executor.inferences(),
            episode: summary.path.display().to_string(),
        });
    }
    bar.finish_and_clear();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&episodes)?);
    } else {
        for e in &episodes {
            println!(
                "seed {:>6}  score {:.3}  {:>6.1} s  {} takeover(s)  {}  {}",
                e.seed,
                e.score,
                e.sim_seconds,
                e.takeovers.len(),
                e.end_reason,
                e.episode
            );
        }
    }
    Ok(())
}
