//! `crease teleop`: headless teleop of a rig (the simulated one, or a rig file's Lite6 arms) by a
//! Quest (or `crease quest-sim`), recording one episode; `crease teleop bench`: the teleop
//! latency and takeover benchmark.

use std::net::{IpAddr, SocketAddr};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use recorder::EpisodeSource;
use rig::task::TaskKey;
use serde::Serialize;
use teleop::calibration::{Calibration, CalibrationProcedure, CalibrationStep};
use teleop::clutch::ClutchConfig;

use drivers::RigChoice;
use drivers::RigSpec;
use teleop::quest::server::describe_addresses;
use teleop::quest::{EndpointConfig, QuestEndpoint};
use workflows::live_session::{
    ControlMode, Headless, HeadsetLink, LiveSession, RecordingPlan, run_headless,
};

/// Headless teleop with a Quest2ROS headset, or the teleop benchmark.
#[derive(Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct TeleopArgs {
    #[command(subcommand)]
    command: Option<TeleopCommand>,
    #[command(flatten)]
    run: TeleopRunArgs,
}

#[derive(Subcommand)]
enum TeleopCommand {
    /// Stand-in headset frames over loopback at 72 Hz and 1000 Hz: latency, takeover switch,
    /// engage jump, throughput.
    Bench(BenchArgs),
    /// Measure the controller-to-robot mapping with two guided moves and save it into a rig
    /// configuration file.
    Calibrate(CalibrateArgs),
}

#[derive(Args)]
struct CalibrateArgs {
    /// Where the Quest2ROS app connects.
    #[arg(long, default_value = "0.0.0.0:10000")]
    listen: SocketAddr,
    /// The rig configuration file (TOML) to write the [calibration] table into.
    #[arg(long)]
    config: PathBuf,
    /// The hand that calibrates.
    #[arg(long, default_value = "right")]
    hand: String,
    /// Robot metres per controller metre.
    #[arg(long, default_value_t = 1.0)]
    scale: f64,
    /// Give up after this many seconds.
    #[arg(long, default_value_t = 120.0)]
    timeout: f64,
}

#[derive(Args)]
struct BenchArgs {
    /// Print the figures as JSON.
    #[arg(long)]
    json: bool,
    /// Seconds per rate.
    #[arg(long, default_value_t = 5.0)]
    duration: f64,
}

#[derive(Args)]
struct TeleopRunArgs {
    /// The rig to drive: `sim:GARMENT/PREFERENCE`, or a rig file (`.toml`).
    #[arg(long, default_value = "sim:trousers/pref_1")]
    rig: RigSpec,
    /// On a rig file's real arms: the garment and preference being demonstrated,
    /// GARMENT/PREFERENCE (the simulated rig's task is in --rig).
    #[arg(long)]
    task: Option<TaskKey>,
    /// Where the Quest2ROS app connects (the app's default port is 10000).
    #[arg(long, default_value = "0.0.0.0:10000")]
    listen: SocketAddr,
    /// Accept only these client addresses (repeatable).
    #[arg(long = "allow")]
    allow: Vec<IpAddr>,
    /// Record the episode into this dataset directory.
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Run without the window; needs --duration.
    #[arg(long)]
    headless: bool,
    /// Seconds to run.
    #[arg(long)]
    duration: Option<f64>,
    /// Seed of the simulated garment's layout (the simulated rig only).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// A rig configuration file whose [calibration] table maps controller to robot frame.
    #[arg(long)]
    calibration: Option<PathBuf>,
    /// Garment assets directory (default: the built-in assets or CREASE_ASSETS).
    #[arg(long)]
    assets: Option<PathBuf>,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
}

pub fn run(args: TeleopArgs) -> Result<()> {
    match args.command {
        Some(TeleopCommand::Bench(bench)) => run_bench(bench),
        Some(TeleopCommand::Calibrate(calibrate)) => run_calibrate(calibrate),
        None => run_teleop(args.run),
    }
}

fn run_bench(args: BenchArgs) -> Result<()> {
    if !(args.duration.is_finite() && args.duration > 0.0) {
        bail!(
            "--duration {} must be a positive number of seconds",
            args.duration
        );
    }
    let spinner = ProgressBar::new_spinner();
    spinner.set_message(format!(
        "teleop bench: 72 Hz and 1000 Hz, {} s each",
        args.duration
    ));
    spinner.enable_steady_tick(Duration::from_millis(100));
    let report = teleop::bench::run(&[72.0, 1000.0], Duration::from_secs_f64(args.duration))?;
    spinner.finish_and_clear();
    if args.json {
        println!("{}", crate::bench_output::json(&report)?);
    } else {
        for r in &report.runs {
            println!(
                "{:>6.0} Hz: latency p50 {:.0} us, p99 {:.0} us, max {:.0} us ({} samples); takeover switch {} tick(s) over {} takeovers; engage jump {:.4} m (one tick at the speed limit: {:.4} m); {:.0} frames/s",
                r.rate_hz,
                r.latency_us_p50,
                r.latency_us_p99,
                r.latency_us_max,
                r.latency_samples,
                r.takeover_switch_ticks,
                r.takeovers,
                r.engage_jump_m,
                r.velocity_limit_step_m,
                r.frames_per_s
            );
        }
        println!("{}", crate::bench_output::profile_line());
    }
    Ok(())
}

fn run_calibrate(args: CalibrateArgs) -> Result<()> {
    let hand = match args.hand.as_str() {
        "left" => rig::ArmSide::Left,
        "right" => rig::ArmSide::Right,
        other => bail!("--hand {other}: left or right"),
    };
    if !(args.timeout.is_finite() && args.timeout > 0.0) {
        bail!(
            "--timeout {} must be a positive number of seconds",
            args.timeout
        );
    }
    let endpoint = QuestEndpoint::start(EndpointConfig {
        listen: args.listen,
        ..EndpointConfig::default()
    })?;
    eprintln!("{}", describe_addresses(&endpoint.status()));
    let slot = endpoint.headset();
    let mut procedure = CalibrationProcedure::new(args.scale);
    let clutch = ClutchConfig::default();
    let mut shown: Option<(CalibrationStep, Option<String>)> = None;
    let deadline = Instant::now() + Duration::from_secs_f64(args.timeout);
    let (_, mut seen) = slot.get();
    while Instant::now() < deadline {
        slot.wait_for_change(seen, Instant::now() + Duration::from_millis(100));
        let (headset, version) = slot.get();
        seen = version;
        let step = procedure.update_hand(headset.hands.get(hand), &clutch);
        let now_shown = (step, procedure.last_error().map(str::to_owned));
        if shown.as_ref() != Some(&now_shown) {
            if let Some(error) = &now_shown.1
                && shown.as_ref().is_none_or(|s| s.1.as_ref() != Some(error))
            {
                eprintln!("  {error}");
            }
            eprintln!("{}", step.prompt());
            shown = Some(now_shown);
        }
        if let Some(calibration) = procedure.result() {
            calibration.save(&args.config)?;
            println!("{}", serde_json::to_string_pretty(&calibration)?);
            eprintln!("saved to {}", args.config.display());
            return Ok(());
        }
    }
    bail!(
        "calibration not finished within {} s (at: {})",
        args.timeout,
        procedure.step().prompt()
    )
}

/// What `crease teleop` did.
#[derive(Serialize)]
struct TeleopSummary {
    listen: String,
    app_addresses: Vec<String>,
    ticks: u64,
    operator_ticks: u64,
    connections: u64,
    frames_received: u64,
    frames_dropped: u64,
    right_arm_travel_m: f64,
    left_arm_travel_m: f64,
    /// The simulator's step-wise score; none on a real rig.
    score: Option<f64>,
    /// Why the simulated episode ended, if it did.
    end_reason: Option<String>,
    episode: Option<String>,
}

fn run_teleop(args: TeleopRunArgs) -> Result<()> {
    if !args.headless {
        bail!(
            "interactive teleop runs in the window (`crease gui`); on the command line pass --headless --duration S"
        );
    }
    let duration = args.duration.context("--headless needs --duration S")?;
    if !(duration.is_finite() && duration > 0.0) {
        bail!("--duration {duration} must be a positive number of seconds");
    }
    let choice = rig_choice(&args)?;
    let calibration = match &args.calibration {
        Some(path) => Calibration::load(path)?,
        None => crate::calibration::for_rig(&choice, None),
    };
    let mut session = LiveSession::open(&choice, args.assets.as_deref())
        .with_context(|| format!("opening the rig {}", args.rig))?;

    let endpoint = QuestEndpoint::start(EndpointConfig {
        listen: args.listen,
        allow: (!args.allow.is_empty()).then(|| args.allow.clone()),
        ..EndpointConfig::default()
    })?;
    eprintln!("{}", describe_addresses(&endpoint.status()));
    session.set_headset(Some(HeadsetLink {
        state: endpoint.headset(),
        calibration,
        haptics: Some(endpoint.haptics()),
    }));
    session.set_mode(ControlMode::Quest);
    if let Some(dataset) = &args.dataset {
        session.start_recording(&RecordingPlan {
            dataset: dataset.clone(),
            operator: "headset".into(),
            source: EpisodeSource::Demonstration,
        })?;
    }

    let bar = ProgressBar::new((duration * 10.0).ceil() as u64);
    bar.set_style(
        ProgressStyle::with_template("teleop {bar:30} {elapsed_precise} {msg}")
            .expect("a valid template"),
    );
    let mut last_event = None;
    let (session, counted) = run_headless(session, Duration::from_secs_f64(duration), &mut |s| {
        bar.set_position((s * 10.0) as u64);
        let status = endpoint.status();
        // Connects, disconnects and dropped frames, with their reasons (the latest of each
        // 100 ms; the endpoint counts every drop in `frames_dropped`).
        if status.last_event != last_event {
            if let Some(event) = &status.last_event {
                bar.println(format!("quest endpoint: {event}"));
            }
            last_event = status.last_event.clone();
        }
        bar.set_message(match (status.client, status.last_pose_age()) {
            (Some(client), Some(age)) => {
                format!("{client} connected, pose {} ms old", age.as_millis())
            }
            (Some(client), None) => format!("{client} connected, no pose yet"),
            (None, _) => "waiting for the headset".into(),
        });
    })?;
    bar.finish_and_clear();
    if let Some(error) = session.error() {
        bail!("{error}");
    }
    let summary = teleop_summary(&session, &counted, &endpoint)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "{} ticks ({} engaged) from {} connection(s); right arm moved {:.3} m, left {:.3} m{}",
            summary.ticks,
            summary.operator_ticks,
            summary.connections,
            summary.right_arm_travel_m,
            summary.left_arm_travel_m,
            summary
                .episode
                .as_deref()
                .map(|p| format!("; recorded {p}"))
                .unwrap_or_default()
        );
    }
    Ok(())
}

/// What the headless session did, for the summary line.
fn teleop_summary(
    session: &LiveSession,
    counted: &Headless,
    endpoint: &QuestEndpoint,
) -> Result<TeleopSummary> {
    let (Some(start), Some(end)) = (counted.first_state, session.last_tick().map(|t| t.state))
    else {
        bail!("the rig never ticked");
    };
    let end_reason = session
        .episode_end()
        .map(|end| match end.detail.is_empty() {
            true => end.reason.to_string(),
            false => end.detail,
        });
    let status = endpoint.status();
    let travel = |side: rig::ArmSide| end.arms.get(side).pose.distance(&start.arms.get(side).pose);
    Ok(TeleopSummary {
        listen: status.listen.to_string(),
        app_addresses: status.app_addresses.iter().map(|a| a.to_string()).collect(),
        ticks: counted.ticks,
        operator_ticks: counted.operator_ticks,
        connections: status.connections,
        frames_received: status.frames_received,
        frames_dropped: status.frames_dropped,
        right_arm_travel_m: travel(rig::ArmSide::Right),
        left_arm_travel_m: travel(rig::ArmSide::Left),
        score: session
            .rig()
            .and_then(|r| r.episode_score())
            .map(|s| s.score()),
        end_reason,
        episode: (session.last_episode()).map(|e| e.path.display().to_string()),
    })
}

/// The rig `--rig` names, on the task `--task` names for a real rig.
fn rig_choice(args: &TeleopRunArgs) -> Result<RigChoice> {
    let choice = match (&args.rig, &args.task) {
        (RigSpec::Simulated(_), Some(task)) => bail!(
            "--task {task}: the simulated rig's task is part of --rig (e.g. --rig sim:{task})"
        ),
        (RigSpec::Simulated(task), None) => RigChoice::Simulated {
            garment: task.garment.clone(),
            preference: task.preference.clone(),
            seed: args.seed,
        },
        (RigSpec::File(_), task) => {
            let choice = RigChoice::from(args.rig.clone());
            match task {
                Some(task) => choice.with_task(task.clone()),
                None => choice,
            }
        }
    };
    Ok(choice)
}
