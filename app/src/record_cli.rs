//! `crease record ...`: record expert episodes of the simulated rig into a dataset, and benchmark
//! the recorder with synthetic cameras.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use recorder::bench::{BenchOptions, run_bench};
use recorder::{Dataset, EpisodeMeta, EpisodeSource, LogLevel, Preference, WriterOptions};
use sim::{SimOptions, SimRig, Task, TaskLibrary};
use workflows::episode::run_expert;
use workflows::episode_sink::EpisodeSink;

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
    let library = match &args.assets {
        Some(dir) => TaskLibrary::load_dir(dir)
            .with_context(|| format!("loading garments from {}", dir.display()))?,
        None => TaskLibrary::load_default()?,
    };
    let task = library.task(&args.garment, &args.pref)?;
    let mut dataset = Dataset::create_or_open(&args.dataset)?;
    report_recovered(&dataset);
    for preference in &task.garment.preferences {
        dataset.catalog().upsert_preference(&Preference {
            garment: task.garment_name().to_string(),
            name: preference.name.clone(),
            description: preference.description.clone(),
        })?;
    }
    let progress = ProgressBar::new(args.episodes).with_style(
        ProgressStyle::with_template(
            "{prefix} [{bar:30}] {pos}/{len} episodes, {elapsed} ({eta} left) {msg}",
        )
        .expect("a valid template")
        .progress_chars("=> "),
    );
    progress.set_prefix(format!("recording {}", task.key()));
    for seed in args.seed..args.seed + args.episodes {
        let options = SimOptions::with_image_size(args.image_size);
        let (id, score) = record_sim_episode(&mut dataset, &task, seed, options)?;
        progress.set_message(format!("{id}: score {score:.2}"));
        progress.inc(1);
    }
    progress.finish();
    println!(
        "recorded {} episodes of {} into {}",
        args.episodes,
        task.key(),
        args.dataset.display()
    );
    Ok(())
}

/// Runs the expert for one episode on the control loop, recording every tick (state, command,
/// source; frames and landmarks at the cameras' rate), then its outcome. Returns the episode id
/// and the score.
fn record_sim_episode(
    dataset: &mut Dataset,
    task: &Task,
    seed: u64,
    options: SimOptions,
) -> Result<(String, f64)> {
    let mut meta = EpisodeMeta::new(
        task.garment_name(),
        task.key(),
        "expert",
        EpisodeSource::Demonstration,
        SimRig::describe(task, options),
    );
    meta.preference = Some(task.preference_name().to_string());
    meta.seed = Some(seed);
    // The simulator runs faster than real time: wait for the encoders rather than drop frames.
    let options_out = WriterOptions {
        block_when_full: true,
        ..WriterOptions::default()
    };
    let writer = Arc::new(Mutex::new(Some(dataset.begin_episode(meta, options_out)?)));
    let sink = EpisodeSink::new(writer.clone());
    let result = run_expert(task, seed, options, vec![Box::new(sink)]);
    let mut writer = writer
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .take()
        .expect("the sink leaves the writer in place");
    let outcome = match result {
        Ok(outcome) => outcome,
        Err(error) => {
            // Salvage what was written before reporting the error.
            let _ = dataset.finish_episode(writer);
            return Err(error.context(format!("recording {} seed {seed}", task.key())));
        }
    };
    let report = &outcome.score;
    let mut fields = BTreeMap::new();
    fields.insert("score".to_string(), report.score.to_string());
    let end_reason = report
        .end
        .as_ref()
        .map_or("none".to_string(), |e| format!("{e:?}"));
    fields.insert("end_reason".to_string(), end_reason.clone());
    fields.insert("ticks".to_string(), outcome.ticks.to_string());
    fields.insert("duration_s".to_string(), outcome.duration_s.to_string());
    writer.record_outcome(fields)?;
    let end_ns = (outcome.duration_s * 1e9) as u64;
    writer.log(
        end_ns,
        LogLevel::Info,
        &format!("episode ended: {end_reason}, score {:.3}", report.score),
    )?;
    let summary = dataset.finish_episode(writer)?;
    Ok((summary.id.0, report.score))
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
        println!("{}", serde_json::to_string_pretty(&report)?);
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
        let (id, _) = record_sim_episode(&mut dataset, &task, 3, options).unwrap();
        let reader = dataset.open_episode(&id).unwrap();
        let first = &reader.training_steps(10.0, None, 0).unwrap().steps[0];
        let rig = SimRig::new(&task, 3, options);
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
