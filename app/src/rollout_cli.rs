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
use policy::DiffusionPolicy;
use policy::executor::{POLICY_RATE_HZ, SteppedExecutor};
use recorder::{Dataset, EpisodeMeta, EpisodeSource, EpisodeWriter, WriterOptions};
use rig::{ACTION_DIM, RigCommand, Robot};
use serde::Serialize;
use sim::driver::SimDriver;
use sim::{Expert, SimRig};
use teleop::arbiter::{PolicySource, SourceError, TickContext};
use teleop::control::{ControlLoop, LoopConfig, Pacing};
use teleop::supervisor::{AutoTakeover, AutoTakeoverConfig};
use teleop::takeover::TakeoverSegment;

use crate::episode_sink::EpisodeSink;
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
    #[arg(long, default_value = "f32", value_parser = crate::eval_cli::parse_precision)]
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
    let (loaded, task, image_size) = crate::eval_cli::load_for_sim(
        &args.checkpoint,
        args.assets.as_deref(),
        garment,
        preference,
        args.precision,
    )?;
    let mut dataset = Dataset::create_or_open(&args.dataset)
        .with_context(|| format!("opening dataset {}", args.dataset.display()))?;
    let policy = Arc::new(Mutex::new(ChunkPolicy::new(loaded)));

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
            crate::eval_cli::sim_options(image_size),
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
        policy
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .reset(writer.clone());
        let mut control = ControlLoop::new(
            rig,
            LoopConfig::fixed_periods(sim::CONTROL_RATE_HZ, Pacing::Stepped),
        )
        .with_policy(Box::new(policy.clone()))
        .with_sink(Box::new(EpisodeSink::new(writer.clone())));
        if args.auto_takeover {
            let supervisor = AutoTakeover::new(
                Expert::new(&task, seed),
                AutoTakeoverConfig {
                    stall_s: args.stall_s,
                },
            );
            control = control.with_operator(Box::new(supervisor));
        }
        let mut ticks = 0;
        let segments = control.run(|_, rig| {
            ticks += 1;
            !rig.sim().is_done()
        })?;
        if let Some(error) = policy
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .error
            .take()
        {
            bail!("episode {seed}: the policy failed: {error}");
        }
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
            inferences: policy
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .executor
                .inferences(),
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

/// The diffusion policy in the stepped executor, on the loop's observations: on a stepped
/// simulation the loop waits for each inference instead of running ahead of it. Each predicted
/// chunk is recorded into the episode.
struct ChunkPolicy {
    executor: SteppedExecutor,
    error: Option<String>,
    /// The episode each predicted chunk is recorded into (`/policy/action_chunk`).
    writer: Option<Arc<Mutex<Option<EpisodeWriter>>>>,
}

impl ChunkPolicy {
    fn new(policy: DiffusionPolicy) -> Self {
        ChunkPolicy {
            executor: SteppedExecutor::new(policy),
            error: None,
            writer: None,
        }
    }

    /// Forgets everything of the previous episode; chunks go into `writer` from now on.
    fn reset(&mut self, writer: Arc<Mutex<Option<EpisodeWriter>>>) {
        self.executor.reset();
        self.writer = Some(writer);
    }

    /// Keeps a predicted chunk in the episode, one action per policy period from `time_ns`.
    fn record_chunk(&mut self, time_ns: u64, chunk: &[Vec<f64>]) {
        let Some(writer) = &self.writer else {
            return;
        };
        let mut guard = writer.lock().unwrap_or_else(|e| e.into_inner());
        let Some(writer) = guard.as_mut() else {
            return;
        };
        let actions: Vec<[f32; ACTION_DIM]> = chunk
            .iter()
            .map(|a| std::array::from_fn(|k| a.get(k).map_or(f32::NAN, |v| *v as f32)))
            .collect();
        if let Err(error) = writer.record_action_chunk(time_ns, 1.0 / POLICY_RATE_HZ, &actions) {
            self.error = Some(format!("recording the action chunk: {error}"));
        }
    }
}

impl PolicySource<SimDriver> for ChunkPolicy {
    fn observe(&mut self, context: &TickContext<'_, SimDriver>) {
        let observation = self.executor.builder().build(
            context.state,
            &context.rig.sim().landmarks(),
            context.frames,
        );
        match observation {
            Ok(step) => self.executor.observe(context.state.time_ns, step),
            Err(e) => self.error = Some(e.to_string()),
        }
    }

    fn act(
        &mut self,
        context: &TickContext<'_, SimDriver>,
    ) -> Result<Option<RigCommand>, SourceError> {
        let step = self
            .executor
            .act(context.state.time_ns)
            .inspect_err(|e| self.error = Some(format!("{e:#}")))?;
        if let Some((time_ns, chunk)) = &step.new_chunk {
            self.record_chunk(*time_ns, chunk);
        }
        Ok(step.command)
    }

    fn discard_pending(&mut self) {
        self.executor.discard_pending();
    }
}
