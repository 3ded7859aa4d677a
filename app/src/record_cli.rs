//! `crease record ...`: record expert episodes of the simulated rig into a dataset, and benchmark
//! the recorder with synthetic cameras.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use recorder::Dataset;
use recorder::bench::{BenchOptions, run_bench};
use sim::{SimOptions, TaskLibrary};
use workflows::record::{RecordRequest, record_expert_episodes};

#[derive(Subcommand)]
pub enum RecordCommand {
    /// Record expert demonstrations of the simulated rig into a dataset.
    Sim(SimArgs),
    /// Record synthetic raw-RGB cameras and arm state in real time; print what was kept.
    Bench(BenchArgs),
}

#[derive(Args)]
pub struct SimArgs {
    /// Garment: trousers, sleeves or tshirt.
    #[arg(long)]
    garment: String,
    /// Preference the expert demonstrates: pref_1, pref_2 or pref_3.
    #[arg(long)]
    pref: String,
    /// Number of episodes, seeds S, S+1, ...
    #[arg(long, default_value_t = 1)]
    episodes: u64,
    /// Dataset directory (created if needed).
    #[arg(long)]
    dataset: PathBuf,
    /// Seed of the first episode.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Width and height of the camera images, pixels.
    #[arg(long, default_value_t = sim::DEFAULT_IMAGE_SIZE)]
    image_size: u32,
    /// The rate the simulated rig is commanded and recorded at, Hz (the cameras stay at 10 Hz;
    /// training resamples to the policy's 10 Hz whatever the rate).
    #[arg(long, default_value_t = sim::DEFAULT_CONTROL_RATE_HZ)]
    control_rate: f64,
    /// Folder with garment files (`garments/*.toml`). Default: $CREASE_ASSETS, else ./assets,
    /// else the garments built into the binary.
    #[arg(long)]
    assets: Option<PathBuf>,
}

#[derive(Args)]
pub struct BenchArgs {
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
    /// How long to record, seconds.
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
    /// Record into this dataset instead of a temporary one that is removed afterwards.
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Camera image width, pixels.
    #[arg(long, default_value_t = 640)]
    width: u32,
    /// Camera image height, pixels.
    #[arg(long, default_value_t = 480)]
    height: u32,
}

pub fn run(command: RecordCommand) -> Result<()> {
    match command {
        RecordCommand::Sim(args) => record_sim(args),
        RecordCommand::Bench(args) => bench(args),
    }
}

fn record_sim(args: SimArgs) -> Result<()> {
    if args.image_size == 0 || args.image_size > 4096 {
        bail!(
            "--image-size must be between 1 and 4096, not {}",
            args.image_size
        );
    }
    if !(args.control_rate.is_finite() && (1.0..=1000.0).contains(&args.control_rate)) {
        bail!(
            "--control-rate must be between 1 and 1000 Hz, not {}",
            args.control_rate
        );
    }
    let library = TaskLibrary::load(args.assets.as_deref()).context("loading the garments")?;
    let task = library.task(&args.garment, &args.pref)?;
    let mut dataset = Dataset::create_or_open(&args.dataset)?;
    report_recovered(&dataset);
    let progress = ProgressBar::new(args.episodes).with_style(
        ProgressStyle::with_template(
            "{prefix} [{bar:30}] {pos}/{len} episodes, {elapsed} ({eta} left) {msg}",
        )
        .expect("a valid template")
        .progress_chars("=> "),
    );
    progress.set_prefix(format!("recording {}", task.key()));
    let request = RecordRequest {
        task,
        first_seed: args.seed,
        episodes: args.episodes,
        options: SimOptions {
            control_rate_hz: args.control_rate,
            ..SimOptions::with_image_size(args.image_size)
        },
    };
    record_expert_episodes(&mut dataset, &request, &mut |episode| {
        progress.set_message(format!(
            "{}: score {:.2}",
            episode.id, episode.outcome.score.score
        ));
        progress.inc(1);
    })?;
    progress.finish();
    println!(
        "recorded {} episodes of {} into {}",
        args.episodes,
        request.task.key(),
        args.dataset.display()
    );
    Ok(())
}

fn bench(args: BenchArgs) -> Result<()> {
    if args.seconds.is_nan() || args.seconds <= 0.0 {
        bail!("--seconds must be positive, not {}", args.seconds);
    }
    let options = BenchOptions {
        seconds: args.seconds,
        width: args.width,
        height: args.height,
        dataset: args.dataset.clone(),
        ..BenchOptions::default()
    };
    let progress = ProgressBar::new((args.seconds * 10.0) as u64).with_style(
        ProgressStyle::with_template("recording [{bar:30}] {msg}")
            .expect("a valid template")
            .progress_chars("=> "),
    );
    let report = run_bench(
        &options,
        &mut |path| eprintln!("recording {}", path.display()),
        &mut |seconds| {
            progress.set_position((seconds * 10.0) as u64);
            progress.set_message(format!("{seconds:.1} s"));
        },
    )?;
    progress.finish_and_clear();
    if args.json {
        println!("{}", crate::bench_output::json(&report)?);
    } else {
        println!(
            "{:.1} s: {} frames offered, {} written, {} dropped; {:.2} MB/s; {:.2} CPU s per s; longest flush {:.1} ms",
            report.seconds,
            report.frames_offered,
            report.frames_written,
            report.frames_dropped,
            report.write_mb_s,
            report.cpu_seconds_per_wall_second,
            report.max_flush_ms
        );
        println!("{}", crate::bench_output::profile_line());
    }
    Ok(())
}

/// Tells what opening the dataset recovered.
pub fn report_recovered(dataset: &Dataset) {
    for report in dataset.recovered_on_open() {
        eprintln!(
            "recovered episode {} ({}): {:?}",
            report.id,
            report.file.display(),
            report.action
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Mean absolute difference of two RGB images of the same size.
    fn mean_difference(a: &[u8], b: &[u8]) -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| x.abs_diff(*y) as f64)
            .sum::<f64>()
            / a.len() as f64
    }

    #[test]
    fn recorded_frames_decode_to_what_the_camera_saw() {
        let dir = tempfile::tempdir().unwrap();
        let mut dataset = Dataset::create_or_open(dir.path()).unwrap();
        let task = TaskLibrary::load_default()
            .unwrap()
            .task("trousers", "pref_1")
            .unwrap();
        let options = SimOptions::default();
        let id = workflows::record::record_expert_episode(&mut dataset, &task, 3, options)
            .unwrap()
            .id;
        let reader = dataset.open_episode(&id).unwrap();
        let first = &reader.training_steps(10.0, None, 0).unwrap().steps[0];
        let rig = sim::SimRig::new(&task, 3, options);
        for (camera, decoded) in reader.cameras().iter().zip(&first.images) {
            let seen = rig
                .render(camera, options.image_width, options.image_height)
                .unwrap();
            let (w, h) = (decoded.width as usize, decoded.height as usize);
            assert_eq!(
                (w as u32, h as u32),
                (options.image_width, options.image_height)
            );
            // JPEG loses a little; a swapped channel order or a transposed image loses a lot.
            let error = mean_difference(&decoded.data, &seen);
            let swapped: Vec<u8> = seen.chunks(3).flat_map(|p| [p[2], p[1], p[0]]).collect();
            let transposed: Vec<u8> = (0..w * h)
                .flat_map(|i| {
                    let (y, x) = (i / w, i % w);
                    let j = (x * w + y) * 3;
                    [seen[j], seen[j + 1], seen[j + 2]]
                })
                .collect();
            assert!(error < 8.0, "{camera}: mean error {error}");
            assert!(
                error * 3.0 < mean_difference(&decoded.data, &swapped),
                "{camera}: channels, {error} vs {}",
                mean_difference(&decoded.data, &swapped)
            );
            assert!(
                error * 3.0 < mean_difference(&decoded.data, &transposed),
                "{camera}: orientation, {error} vs {}",
                mean_difference(&decoded.data, &transposed)
            );
        }
    }
}
