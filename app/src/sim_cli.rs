//! `crease sim ...`: run one scripted episode of the simulated rig and write what its cameras saw,
//! or benchmark the simulator and its experts over every task.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use serde::Serialize;
use sim::{SimOptions, TaskLibrary};
use teleop::arbiter::SourceError;
use teleop::control::{TickRecord, TickSink};
use teleop::takeover::TakeoverSegment;
use workflows::episode::run_expert;

#[derive(Subcommand)]
pub enum SimCommand {
    /// Run the scripted expert for one episode; write PNG frames per camera and summary.json.
    Run(RunArgs),
    /// Measure the simulator's speed and the experts' scores over every task.
    Bench(BenchArgs),
}

#[derive(Args)]
pub struct AssetArgs {
    /// Folder with the garment files (`garments/*.toml`). Default: $CREASE_ASSETS, else
    /// ./assets (or the source tree's) when it exists, else the garments built into the binary.
    #[arg(long)]
    assets: Option<PathBuf>,
}

#[derive(Args)]
pub struct RunArgs {
    /// Garment: trousers, sleeves or tshirt.
    #[arg(long)]
    garment: String,
    /// Preference: pref_1, pref_2 or pref_3.
    #[arg(long)]
    pref: String,
    /// Seed of the episode (initial pose, grasp chances, the expert's style).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output folder (created): one folder of PNG frames per camera, and summary.json.
    #[arg(long)]
    out: PathBuf,
    /// Width and height of the camera images, pixels.
    #[arg(long, default_value_t = sim::DEFAULT_IMAGE_SIZE)]
    image_size: u32,
    #[command(flatten)]
    assets: AssetArgs,
}

#[derive(Args)]
pub struct BenchArgs {
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
    /// Episodes per task (seeds 0..N).
    #[arg(long, default_value_t = 20)]
    seeds: u64,
    #[command(flatten)]
    assets: AssetArgs,
}

pub fn run(command: SimCommand) -> Result<()> {
    match command {
        SimCommand::Run(args) => run_episode(args),
        SimCommand::Bench(args) => bench(args),
    }
}

fn load_assets(args: &AssetArgs) -> Result<TaskLibrary> {
    TaskLibrary::load(args.assets.as_deref()).context("loading the garments")
}

#[derive(Serialize)]
struct Summary<'a> {
    task: rig::task::TaskKey,
    garment: &'a str,
    pref: &'a str,
    preference: &'a str,
    seed: u64,
    score: f64,
    end_reason: Option<sim::EndReason>,
    end_detail: Option<&'a str>,
    steps: &'a [sim::StepResult],
    events: &'a [sim::ScoreEvent],
    sim_seconds: f64,
    /// Control-loop ticks, at `control_rate_hz`.
    ticks: u64,
    control_rate_hz: f64,
    image_size: u32,
    /// Frames written per camera (at the cameras' 10 Hz).
    frames: BTreeMap<String, usize>,
    grasp: sim::GraspStats,
}

/// Writes every camera frame the loop hands on as `CAMERA/NNNNN.png`, numbered per camera.
struct PngSink {
    out: PathBuf,
    frames: Arc<Mutex<BTreeMap<String, usize>>>,
}

impl TickSink for PngSink {
    fn record(&mut self, tick: &TickRecord<'_>) -> Result<(), SourceError> {
        let mut frames = self.frames.lock().unwrap_or_else(|e| e.into_inner());
        for frame in tick.new_frames {
            let count = frames.entry(frame.camera.clone()).or_default();
            let path = self.out.join(&frame.camera).join(format!("{count:05}.png"));
            let rig::FramePixels::Rgb8(rgb) = &frame.pixels else {
                return Err(format!("camera {} does not deliver RGB", frame.camera).into());
            };
            workflows::png_file::write_rgb(&path, frame.width, frame.height, rgb)
                .map_err(|e| format!("{e:#}"))?;
            *count += 1;
        }
        Ok(())
    }

    fn finish(&mut self, _segments: &[TakeoverSegment]) -> Result<(), SourceError> {
        Ok(())
    }
}

fn run_episode(args: RunArgs) -> Result<()> {
    if args.image_size == 0 || args.image_size > 4096 {
        bail!(
            "--image-size must be between 1 and 4096, not {}",
            args.image_size
        );
    }
    let assets = load_assets(&args.assets)?;
    let task = assets.task(&args.garment, &args.pref)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    for camera in &task.garment.cameras {
        let dir = args.out.join(camera);
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let options = SimOptions::with_image_size(args.image_size);
    let frames = Arc::new(Mutex::new(BTreeMap::new()));
    let sink = PngSink {
        out: args.out.clone(),
        frames: frames.clone(),
    };
    let outcome = run_expert(&task, args.seed, options, vec![Box::new(sink)])?;
    let frames = std::mem::take(&mut *frames.lock().unwrap_or_else(|e| e.into_inner()));
    let report = &outcome.score;
    let summary = Summary {
        task: task.key(),
        garment: &task.garment.name,
        pref: &task.pref().name,
        preference: &task.pref().description,
        seed: args.seed,
        score: report.score,
        end_reason: report.end,
        end_detail: report.end_detail.as_deref(),
        steps: &report.steps,
        events: &report.events,
        sim_seconds: outcome.duration_s,
        ticks: outcome.ticks,
        control_rate_hz: options.control_rate_hz,
        image_size: args.image_size,
        frames,
        grasp: outcome.grasp,
    };
    let path = args.out.join("summary.json");
    std::fs::write(&path, serde_json::to_string_pretty(&summary)? + "\n")
        .with_context(|| format!("writing {}", path.display()))?;
    let end = report
        .end_detail
        .clone()
        .unwrap_or_else(|| "not ended".into());
    println!(
        "score {:.3} for {} (\"{}\"), seed {}: {} after {:.1} s; frames and summary.json in {}",
        report.score,
        task.key(),
        task.pref().description,
        args.seed,
        end,
        outcome.duration_s,
        args.out.display()
    );
    Ok(())
}

#[derive(Serialize)]
struct BenchReport {
    /// Simulated seconds per wall-clock second of the expert's episodes on the control loop at
    /// `control_rate_hz`: physics, grasping, scoring, the safety filter, and the task's 96x96
    /// cameras rendered at `camera_rate_hz`, on one thread.
    realtime_factor: f64,
    control_rate_hz: f64,
    camera_rate_hz: f64,
    episodes: u64,
    seeds_per_task: u64,
    sim_seconds: f64,
    wall_seconds: f64,
    mean_expert_score: std::collections::BTreeMap<String, f64>,
    min_expert_score: std::collections::BTreeMap<String, f64>,
    /// Fraction of episodes per task that completed the whole sequence.
    completed: std::collections::BTreeMap<String, f64>,
}

fn bench(args: BenchArgs) -> Result<()> {
    if args.seeds == 0 {
        bail!("--seeds must be at least 1");
    }
    let assets = load_assets(&args.assets)?;
    let tasks = assets.tasks();
    let total = tasks.len() as u64 * args.seeds;
    let bar = indicatif::ProgressBar::new(total);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} {msg:18} [{bar:30}] {pos}/{len} episodes, {elapsed} elapsed, ~{eta} left",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    let options = SimOptions::default();
    let (mut sim_seconds, mut wall_seconds) = (0.0, 0.0);
    let mut report = BenchReport {
        realtime_factor: 0.0,
        control_rate_hz: options.control_rate_hz,
        camera_rate_hz: sim::CAMERA_RATE_HZ,
        episodes: 0,
        seeds_per_task: args.seeds,
        sim_seconds: 0.0,
        wall_seconds: 0.0,
        mean_expert_score: Default::default(),
        min_expert_score: Default::default(),
        completed: Default::default(),
    };
    for task in &tasks {
        bar.set_message(task.key().to_string());
        let (mut sum, mut min, mut done) = (0.0, f64::INFINITY, 0u64);
        for seed in 0..args.seeds {
            let start = Instant::now();
            let outcome = run_expert(task, seed, options, Vec::new())?;
            wall_seconds += start.elapsed().as_secs_f64();
            sim_seconds += outcome.duration_s;
            sum += outcome.score.score;
            min = min.min(outcome.score.score);
            done += outcome.completed() as u64;
            report.episodes += 1;
            bar.inc(1);
        }
        report
            .mean_expert_score
            .insert(task.key().to_string(), round(sum / args.seeds as f64));
        report
            .min_expert_score
            .insert(task.key().to_string(), round(min));
        report.completed.insert(
            task.key().to_string(),
            round(done as f64 / args.seeds as f64),
        );
    }
    bar.finish_and_clear();
    report.sim_seconds = round(sim_seconds);
    report.wall_seconds = round(wall_seconds);
    report.realtime_factor = round(sim_seconds / wall_seconds.max(1e-9));
    let mut out = std::io::stdout().lock();
    if args.json {
        writeln!(out, "{}", crate::bench_output::json(&report)?)?;
    } else {
        writeln!(
            out,
            "{} episodes ({} seeds per task), {:.0} s simulated in {:.1} s: {:.0}x real time (control loop at {} Hz, the task's 96x96 cameras at {} Hz, one thread)",
            report.episodes,
            args.seeds,
            sim_seconds,
            wall_seconds,
            report.realtime_factor,
            report.control_rate_hz,
            report.camera_rate_hz
        )?;
        writeln!(
            out,
            "{:<18} {:>6} {:>6} {:>9}",
            "task", "mean", "min", "complete"
        )?;
        for (key, mean) in &report.mean_expert_score {
            writeln!(
                out,
                "{key:<18} {mean:>6.3} {:>6.3} {:>8.0}%",
                report.min_expert_score[key],
                report.completed[key] * 100.0
            )?;
        }
        writeln!(out, "{}", crate::bench_output::profile_line())?;
    }
    Ok(())
}

fn round(v: f64) -> f64 {
    (v * 1e4).round() / 1e4
}
