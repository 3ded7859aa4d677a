//! `crease rollout`: on the simulated rig, the arguments of [`workflows::rollout`] (scored
//! rollouts, optionally supervised by the expert); on a rig file's real arms, one real-time
//! rollout in the live session ([`workflows::live_session`]) that a Quest headset may take
//! over. A progress bar, then a line (or a JSON object) per rollout.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use recorder::{Dataset, EpisodeSource};
use rig::task::TaskKey;
use serde::Serialize;
use teleop::quest::server::describe_addresses;
use teleop::quest::{EndpointConfig, QuestEndpoint};
use teleop::supervisor::AutoTakeoverConfig;
use workflows::live_session::{
    Headless, HeadsetLink, LivePolicy, LiveSession, RecordingPlan, run_headless,
};
use workflows::rollout::{RolloutRequest, roll_out};

use drivers::RigChoice;
use drivers::RigSpec;

/// Roll a checkpoint out on a rig, recorded and scored.
#[derive(Args)]
pub struct RolloutArgs {
    /// The rig: `sim:GARMENT/PREFERENCE` (the task rolled out and scored), or a rig file's real
    /// arms (one rollout of --duration, unscored).
    #[arg(long)]
    rig: RigSpec,
    /// Checkpoint directory (as written by `crease train`, or a LeRobot `pretrained_model/`).
    #[arg(long, required_unless_present = "policy")]
    checkpoint: Option<PathBuf>,
    /// On a rig file's arms: instead of a checkpoint, the HOST:PORT of `crease policy serve`
    /// on another machine.
    #[arg(long, conflicts_with = "checkpoint")]
    policy: Option<String>,
    /// With --policy: milliseconds a chunk may take to come back before the arms hold.
    #[arg(long, default_value_t = 1000, requires = "policy")]
    policy_deadline_ms: u64,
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
    /// On a rig file's arms: the garment and preference on the table, GARMENT/PREFERENCE.
    #[arg(long)]
    task: Option<TaskKey>,
    /// On a rig file's arms: seconds the rollout runs.
    #[arg(long)]
    duration: Option<f64>,
    /// On a rig file's arms: where a Quest2ROS headset connects to take over (hold grip).
    #[arg(long)]
    listen: Option<SocketAddr>,
    #[arg(long)]
    json: bool,
}

pub fn run(args: RolloutArgs) -> Result<()> {
    let task = match &args.rig {
        RigSpec::Simulated(task) => task.clone(),
        RigSpec::File(_) => return run_on_hardware(args),
    };
    let Some(checkpoint) = args.checkpoint.clone() else {
        bail!("--policy serves a rig file's arms; a simulated rollout takes a --checkpoint");
    };
    let request = RolloutRequest {
        checkpoint,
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

/// One real-time rollout on a rig file's arms, recorded; a headset on `--listen` may take over.
fn run_on_hardware(args: RolloutArgs) -> Result<()> {
    let duration = args
        .duration
        .context("a rollout on real arms needs --duration S")?;
    if !(duration.is_finite() && duration > 0.0) || args.episodes != 1 || args.auto_takeover {
        bail!(
            "on real arms: one rollout (--episodes 1) of --duration S > 0 seconds, taken over \
             by a person (--listen for the headset), not by the simulator's expert"
        );
    }
    let choice = RigChoice::from(args.rig.clone());
    let choice = match &args.task {
        Some(task) => choice.with_task(task.clone()),
        None => choice,
    };
    let mut session = LiveSession::open(&choice, args.assets.as_deref())
        .with_context(|| format!("opening the rig {}", args.rig))?;
    let endpoint = match args.listen {
        Some(listen) => {
            let endpoint = QuestEndpoint::start(EndpointConfig {
                listen,
                ..EndpointConfig::default()
            })?;
            eprintln!("{}", describe_addresses(&endpoint.status()));
            session.set_headset(Some(HeadsetLink {
                state: endpoint.headset(),
                calibration: crate::calibration::for_rig(&choice, None),
                haptics: Some(endpoint.haptics()),
            }));
            Some(endpoint)
        }
        None => None,
    };
    let policy = match (&args.policy, &args.checkpoint) {
        (Some(address), _) => {
            let deadline = std::time::Duration::from_millis(args.policy_deadline_ms);
            LivePolicy::remote(address, deadline)?
        }
        (None, Some(checkpoint)) => LivePolicy::load(checkpoint, args.precision)?,
        (None, None) => unreachable!("clap requires one of --checkpoint and --policy"),
    };
    let plan = RecordingPlan {
        dataset: args.dataset.clone(),
        operator: "operator".into(),
        source: EpisodeSource::Rollout,
    };
    session.start_rollout(policy, &plan)?;
    let bar = ProgressBar::new((duration * 10.0).ceil() as u64);
    bar.set_style(
        ProgressStyle::with_template("rollout {bar:30} {elapsed_precise} of the rollout")
            .expect("a valid template"),
    );
    let (session, counted) = run_headless(session, Duration::from_secs_f64(duration), &mut |s| {
        bar.set_position((s * 10.0) as u64)
    })?;
    bar.finish_and_clear();
    drop(endpoint);
    let rollout = hardware_rollout(&session, &counted)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&rollout)?);
    } else {
        println!(
            "{} ticks, {} chunks, {} takeover(s){}; recorded {}",
            rollout.ticks,
            rollout.chunks,
            rollout.takeovers,
            rollout
                .stopped
                .as_deref()
                .map(|r| format!("; stopped: {r}"))
                .unwrap_or_default(),
            rollout.episode.display()
        );
    }
    Ok(())
}

/// What a rollout on real arms did.
#[derive(Debug, Serialize)]
struct HardwareRollout {
    episode: PathBuf,
    ticks: u64,
    chunks: u64,
    /// Takeover segments the operators recorded.
    takeovers: usize,
    /// Why the rig stopped early (an e-stop or a fault), if it did.
    stopped: Option<String>,
    /// Why the policy did not act at the end, if it did not (an observation it could not build,
    /// an inference that failed).
    policy_error: Option<String>,
}

/// The finished session's rollout, or why it recorded nothing.
fn hardware_rollout(session: &LiveSession, counted: &Headless) -> Result<HardwareRollout> {
    let episode = session
        .last_episode()
        .with_context(|| match session.error() {
            Some(error) => format!("the rollout recorded nothing: {error}"),
            None => "the rollout recorded nothing".to_string(),
        })?;
    let rollout = counted.rollout.as_ref();
    Ok(HardwareRollout {
        episode: episode.path.clone(),
        ticks: counted.ticks,
        chunks: rollout.map_or(0, |r| r.chunks),
        takeovers: rollout.map_or(0, |r| r.takeovers),
        stopped: session.estop_reason().map(str::to_string),
        policy_error: rollout.and_then(|r| r.error.clone()),
    })
}
