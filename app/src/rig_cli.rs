//! `crease rig check FILE` and `crease rig bench --rig FILE`: a real rig's controllers read,
//! jogged and benchmarked ([`workflows::rig_check`]).

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Result, bail};
use clap::{Args, Subcommand};
use drivers::RigFile;
use indicatif::{ProgressBar, ProgressStyle};
use workflows::rig_check::{self, RigBench, RigCheck};

#[derive(Subcommand)]
pub enum RigCommand {
    /// Connect to every device of a rig file, read each arm's state without changing anything,
    /// save a frame of every camera, and report latency and rates; `--jog` then moves each arm
    /// 1 cm up and back.
    Check(CheckArgs),
    /// Stream both arms round small circles on the control loop and measure the streaming.
    Bench(BenchArgs),
    /// List the arm drivers a rig file's `driver` field may name, with their own fields.
    Drivers,
}

#[derive(Args)]
pub struct CheckArgs {
    /// The rig file (`.toml`).
    file: PathBuf,
    /// Lift each arm 1 cm at 2 cm/s and lower it again (only when every arm is healthy).
    #[arg(long)]
    jog: bool,
    /// Where each camera's frame is saved, as CAMERA.png.
    #[arg(long, default_value = "rig-check")]
    frames: PathBuf,
    /// Print the report as JSON.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
pub struct BenchArgs {
    /// The rig file (`.toml`).
    #[arg(long)]
    rig: PathBuf,
    /// Seconds to stream.
    #[arg(long, default_value_t = 5.0)]
    duration: f64,
    /// Print the figures as JSON.
    #[arg(long)]
    json: bool,
}

pub fn run(command: RigCommand) -> Result<()> {
    match command {
        RigCommand::Check(args) => run_check(args),
        RigCommand::Bench(args) => run_bench(args),
        RigCommand::Drivers => {
            for driver in drivers::registry::arm_drivers() {
                println!("{:8} {}", driver.name, driver.about);
            }
            Ok(())
        }
    }
}

fn run_check(args: CheckArgs) -> Result<()> {
    let file = RigFile::load(&args.file)?;
    let spinner = spinner(if args.jog {
        "checking every controller, then jogging each arm"
    } else {
        "checking every controller (nothing moves)"
    });
    let report = rig_check::check(&file, &args.frames, args.jog)?;
    spinner.finish_and_clear();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_check(&report);
    }
    if !report.healthy() {
        bail!("{}: not every device is ready (above)", args.file.display());
    }
    Ok(())
}

fn print_check(report: &RigCheck) {
    println!("rig {}", report.rig);
    for arm in &report.arms {
        let ms = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.2} ms"));
        println!(
            "  {} at {}: {}",
            arm.arm,
            arm.controller,
            arm.problem.as_deref().unwrap_or("ready")
        );
        if let (Some(version), Some(p)) = (&arm.version, arm.position) {
            println!(
                "    {version}; at ({:.3}, {:.3}, {:.3}) m; reply p50 {} p99 {}; report {}",
                p[0],
                p[1],
                p[2],
                ms(arm.reply_ms_p50),
                ms(arm.reply_ms_p99),
                arm.report_rate_hz
                    .map_or("none".into(), |r| format!("{r:.0} Hz"))
            );
        }
        if let Some(jog) = arm.jog {
            println!(
                "    jog: out {:.1} mm, back to {:.1} mm from the start",
                jog.out_m * 1e3,
                jog.back_m * 1e3
            );
        }
    }
    for camera in &report.cameras {
        let state = match (&camera.problem, &camera.frame) {
            (Some(problem), _) => problem.clone(),
            (None, Some(frame)) => format!("frame saved to {}", frame.display()),
            (None, None) => "no frame".into(),
        };
        let rate = camera
            .frame_rate_hz
            .map_or(String::new(), |r| format!(", {r:.1} fps"));
        println!("  camera {}{rate}: {state}", camera.camera);
    }
}

fn run_bench(args: BenchArgs) -> Result<()> {
    if !(args.duration.is_finite() && args.duration > 0.0) {
        bail!(
            "--duration {} must be a positive number of seconds",
            args.duration
        );
    }
    let file = RigFile::load(&args.rig)?;
    let spinner = spinner(&format!(
        "streaming both arms round 2 cm circles for {} s",
        args.duration
    ));
    let bench = rig_check::bench(&file, Duration::from_secs_f64(args.duration))?;
    spinner.finish_and_clear();
    if args.json {
        println!("{}", crate::bench_output::json(&bench)?);
    } else {
        print_bench(&bench);
    }
    Ok(())
}

fn print_bench(bench: &RigBench) {
    println!(
        "rig {}: {:.1} control ticks/s over {} s",
        bench.rig, bench.control_rate_hz, bench.duration_s
    );
    for arm in &bench.arms {
        println!(
            "  {}: reply p50 {:.2} ms, p99 {:.2} ms; report {}; {:.0} commands/s; largest step {:.2} mm (limit {:.2} mm)",
            arm.arm,
            arm.reply_ms_p50,
            arm.reply_ms_p99,
            arm.report_rate_hz
                .map_or("none".into(), |r| format!("{r:.0} Hz")),
            arm.commands_per_s,
            arm.largest_step_m * 1e3,
            arm.step_limit_m * 1e3
        );
    }
    println!("{}", crate::bench_output::profile_line());
}

fn spinner(message: &str) -> ProgressBar {
    let spinner = ProgressBar::new_spinner();
    spinner.set_style(ProgressStyle::with_template("{spinner} {msg} {elapsed}").expect("valid"));
    spinner.set_message(message.to_string());
    spinner.enable_steady_tick(Duration::from_millis(100));
    spinner
}
