//! `crease rollout`: the arguments of [`workflows::rollout`], a progress bar and a line (or a
//! JSON object) per rollout.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use recorder::Dataset;
use teleop::supervisor::AutoTakeoverConfig;
use workflows::rollout::{RolloutRequest, roll_out};

use crate::rig_spec::RigSpec;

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

pub fn run(args: RolloutArgs) -> Result<()> {
    let task = args.rig.simulated_task()?;
    let request = RolloutRequest {
        checkpoint: args.checkpoint.clone(),
        assets: args.assets.clone(),
        garment: task.garment.clone(),
        preference: task.preference.clone(),
        episodes: args.episodes,
        first_seed: args.seed,
        auto_takeover: args.auto_takeover.then_some(AutoTakeoverConfig {
            stall_s: args.stall_s,
        }),
        precision: args.precision,
    };
    let mut dataset = Dataset::create_or_open(&args.dataset)
        .with_context(|| format!("opening dataset {}", args.dataset.display()))?;
    let bar = ProgressBar::new(args.episodes);
    bar.set_style(
        ProgressStyle::with_template(
            "rollout {bar:30} {pos}/{len} episodes [{elapsed_precise} < {eta_precise}] {msg}",
        )
        .expect("a valid template"),
    );
    let episodes = roll_out(&mut dataset, &request, &mut |episode| {
        bar.set_message(format!(
            "last score {:.2}, {} takeover(s)",
            episode.score,
            episode.takeovers.len()
        ));
        bar.inc(1);
    })?;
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
