//! `crease quest-sim`: a stand-in Quest headset that connects to a crease teleop endpoint (or
//! any ROS-TCP endpoint), registers the Quest2ROS app's topics and plays a controller script.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use teleop::quest::{HeadsetOptions, HeadsetScript, StandInHeadset};

/// Play a controller trajectory into a teleop endpoint as the Quest2ROS app would.
#[derive(Args)]
pub struct QuestSimArgs {
    /// The endpoint, HOST:PORT (e.g. 127.0.0.1:10000).
    #[arg(long)]
    connect: String,
    /// A TOML headset script (format: `teleop::quest::headset`); without it a built-in demo
    /// engages the right hand, moves, releases and re-engages.
    #[arg(long)]
    script: Option<PathBuf>,
    /// Frames per second on each topic, overriding the script's rate.
    #[arg(long)]
    rate: Option<f64>,
    /// Stop after this many seconds (a repeating script otherwise plays forever).
    #[arg(long)]
    duration: Option<f64>,
    /// Seconds to wait before reconnecting after a lost connection.
    #[arg(long, default_value_t = 1.0)]
    reconnect_delay: f64,
    /// Print the report as JSON.
    #[arg(long)]
    json: bool,
}

pub fn run(args: QuestSimArgs) -> Result<()> {
    let script = match &args.script {
        Some(path) => HeadsetScript::load(path)?,
        None => HeadsetScript::demo(),
    };
    if let Some(rate) = args.rate
        && !(rate.is_finite() && rate > 0.0 && rate <= 10_000.0)
    {
        bail!("--rate {rate} is not in (0, 10000]");
    }
    let seconds = args.duration.unwrap_or(script.duration_s());
    if !(seconds.is_finite() && seconds >= 0.0) || (script.repeat && args.duration.is_none()) {
        bail!("--duration must be given (and non-negative) for a repeating script");
    }
    if !(args.reconnect_delay.is_finite() && args.reconnect_delay >= 0.0) {
        bail!(
            "--reconnect-delay {} is not a non-negative number of seconds",
            args.reconnect_delay
        );
    }
    let options = HeadsetOptions {
        rate_hz: args.rate,
        reconnect_delay: Duration::from_secs_f64(args.reconnect_delay),
        max_duration: Some(Duration::from_secs_f64(seconds)),
        ..HeadsetOptions::new(args.connect.clone())
    };
    let headset =
        StandInHeadset::spawn(options, script).context("starting the stand-in headset")?;
    let bar = ProgressBar::new((seconds * 10.0).ceil() as u64);
    bar.set_style(
        ProgressStyle::with_template("headset -> {msg} {bar:30} {elapsed_precise}")
            .expect("a valid template"),
    );
    bar.set_message(args.connect.clone());
    let started = Instant::now();
    while started.elapsed().as_secs_f64() < seconds {
        std::thread::sleep(Duration::from_millis(100));
        bar.set_position((started.elapsed().as_secs_f64() * 10.0) as u64);
    }
    let report = headset.join();
    bar.finish_and_clear();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "sent {} frames ({} poses) over {} connection(s); received {} haptic frames",
            report.frames_sent, report.pose_frames, report.connections, report.haptic_frames
        );
        for reason in &report.disconnects {
            println!("  disconnected: {reason}");
        }
    }
    if report.connections == 0 {
        bail!(
            "never connected to {}: {}",
            args.connect,
            report
                .disconnects
                .last()
                .map_or("no attempt finished", String::as_str)
        );
    }
    Ok(())
}
