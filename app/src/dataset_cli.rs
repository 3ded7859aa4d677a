//! `crease dataset ...`: list, inspect, label and recover the episodes of a dataset.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Result, bail};
use clap::{Args, Subcommand};
use recorder::{Dataset, EpisodeReader, LabelChange, LabelOutcome};
use serde::Serialize;

use crate::record_cli::report_recovered;

#[derive(Subcommand)]
pub enum DatasetCommand {
    /// List the episodes of a dataset.
    Ls {
        /// Dataset directory.
        dir: PathBuf,
        /// Only the episodes of this status: recording, complete, recovered, corrupt or
        /// discarded.
        #[arg(long)]
        status: Option<recorder::EpisodeStatus>,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Show one episode: catalog row, segments, labels and what its file holds.
    Show {
        /// Dataset directory.
        dir: PathBuf,
        /// Episode id.
        id: String,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Counts and durations by status, source, garment and label.
    Stats {
        /// Dataset directory.
        dir: PathBuf,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Label an episode a win or a loss for a preference of its garment.
    Label(LabelArgs),
    /// List the checkpoints trained on a dataset, with their newest simulator evaluation.
    Checkpoints {
        /// Dataset directory.
        dir: PathBuf,
        /// Print JSON.
        #[arg(long)]
        json: bool,
        /// First record this checkpoint (one trained elsewhere, e.g. a LeRobot
        /// `pretrained_model/`) in the dataset's catalog, so that the window lists it.
        #[arg(long)]
        add: Option<PathBuf>,
        /// With --add: the garment it folds.
        #[arg(long, requires = "add")]
        garment: Option<String>,
    },
    /// Open an episode in a Rerun viewer (cameras, arms, control, takeovers on one timeline), or
    /// write it as an .rrd file.
    Rerun {
        /// Dataset directory.
        dir: PathBuf,
        /// Episode id.
        id: String,
        /// Write this .rrd file instead of streaming to a viewer.
        #[arg(long, conflicts_with = "viewer")]
        save: Option<PathBuf>,
        /// The viewer's address; one is started there when none listens.
        #[arg(long, default_value = crate::rerun_stream::VIEWER_ADDRESS)]
        viewer: std::net::SocketAddr,
    },
    /// Export episodes for other trainers: LeRobotDataset v3 (parquet tables, one H.264 MP4
    /// per camera and file), which LeRobot's `LeRobotDataset(repo_id, root=OUT)` loads.
    Export(ExportArgs),
    /// Import a LeRobotDataset v3 folder: one episode per LeRobot episode (frames decoded from
    /// its H.264 or AV1 videos), with the labels of a crease export. Episodes already in the dataset
    /// are skipped, so an interrupted import run again finishes the rest.
    Import(ImportArgs),
    /// Check every episode file; salvage unfinished ones and report what was kept.
    Recover {
        /// Dataset directory.
        dir: PathBuf,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Args)]
pub struct LabelArgs {
    /// Dataset directory.
    dir: PathBuf,
    /// Episode id.
    id: String,
    /// Preference name, e.g. pref_1.
    #[arg(long)]
    pref: String,
    /// The episode folds the garment the preferred way.
    #[arg(long, conflicts_with = "lose")]
    win: bool,
    /// The episode does not.
    #[arg(long, conflicts_with = "retract")]
    lose: bool,
    /// Take the label back: the episode has none for the preference (the history keeps it).
    #[arg(long, conflicts_with = "win")]
    retract: bool,
    /// With --lose: where the episode went wrong, seconds from its start; only what follows
    /// trains as a loser.
    #[arg(long, requires = "lose")]
    lose_from: Option<f64>,
    /// Who gives the label. Default: $USER.
    #[arg(long)]
    annotator: Option<String>,
}

#[derive(Args)]
pub struct ExportArgs {
    /// Dataset directory.
    dir: PathBuf,
    /// The format to write.
    #[arg(long, value_enum, default_value = "lerobot")]
    format: DatasetFormat,
    /// The folder to create (it must not exist; it appears only once the export is complete).
    #[arg(long)]
    out: PathBuf,
    /// The preference whose labels and description (the task string) the export carries.
    /// Default: each episode's own.
    #[arg(long)]
    pref: Option<String>,
    /// Only episodes labelled win, lose, or all episodes.
    #[arg(long, default_value = "all", value_parser = |s: &str| s.parse::<export::LabelFilter>())]
    label: export::LabelFilter,
    /// Only these episodes (ids as `crease dataset ls` lists them).
    #[arg(long, num_args = 1..)]
    episodes: Vec<String>,
    /// Frames per second; every episode is resampled to it as `crease train` reads it.
    #[arg(long, default_value_t = policy::config::DEFAULT_POLICY_RATE_HZ as u32)]
    fps: u32,
    /// Size of the exported images, WxH (even sides). Default: as recorded.
    #[arg(long, value_parser = |s: &str| s.parse::<export::ImageSize>())]
    image_size: Option<export::ImageSize>,
    /// Leave out the simulator's cloth landmarks (`observation.environment_state`), so that a
    /// LeRobot policy trains on what a real rig sees: cameras and arm state.
    #[arg(long)]
    no_landmarks: bool,
}

#[derive(Args)]
pub struct ImportArgs {
    /// The LeRobot dataset folder (the one holding meta/info.json).
    source: PathBuf,
    /// The format to read.
    #[arg(long, value_enum, default_value = "lerobot")]
    format: DatasetFormat,
    /// The crease dataset to import into; created when missing.
    #[arg(long)]
    dataset: PathBuf,
    /// A TOML file naming which LeRobot features are the cameras, state, action, landmarks and
    /// intervention flag (README, "Importing LeRobot datasets"). Default: crease's names.
    #[arg(long)]
    mapping: Option<PathBuf>,
    /// GARMENT/PREFERENCE of the episodes, for a dataset that crease did not export.
    #[arg(long)]
    task: Option<rig::task::TaskKey>,
}

/// Formats `crease dataset export` writes and `crease dataset import` reads.
#[derive(Clone, Copy, clap::ValueEnum)]
pub enum DatasetFormat {
    /// LeRobotDataset v3.0.
    Lerobot,
}

pub fn run(command: DatasetCommand) -> Result<()> {
    match command {
        DatasetCommand::Ls { dir, status, json } => ls(dir, status, json),
        DatasetCommand::Rerun {
            dir,
            id,
            save,
            viewer,
        } => rerun(dir, &id, save, viewer),
        DatasetCommand::Show { dir, id, json } => show(dir, &id, json),
        DatasetCommand::Stats { dir, json } => stats(dir, json),
        DatasetCommand::Label(args) => label(args),
        DatasetCommand::Checkpoints {
            dir,
            json,
            add,
            garment,
        } => {
            if let Some(checkpoint) = add {
                let dataset = open(&dir)?;
                workflows::checkpoints::register(
                    dataset.catalog(),
                    &checkpoint,
                    garment.as_deref(),
                    &[],
                )?;
                eprintln!("added {}", checkpoint.display());
            }
            checkpoints(dir, json)
        }
        DatasetCommand::Export(args) => export(args),
        DatasetCommand::Import(args) => import(args),
        DatasetCommand::Recover { dir, json } => recover(dir, json),
    }
}

fn export(args: ExportArgs) -> Result<()> {
    let DatasetFormat::Lerobot = args.format;
    let request = export::ExportRequest {
        dataset: args.dir,
        out: args.out,
        selection: export::Selection {
            pref: args.pref,
            label: args.label,
            episodes: args.episodes,
        },
        fps: args.fps,
        image_size: args.image_size,
        landmarks: !args.no_landmarks,
    };
    let summary = with_episode_bar("exporting", |progress| {
        export::export_lerobot(&request, progress).map_err(anyhow::Error::from)
    })?;
    println!(
        "exported {} episodes, {} frames at {} fps, cameras {}, to {}",
        summary.episodes,
        summary.frames,
        request.fps,
        summary.cameras.join(", "),
        summary.out.display()
    );
    for task in &summary.tasks {
        println!("task: {task}");
    }
    Ok(())
}

fn import(args: ImportArgs) -> Result<()> {
    let DatasetFormat::Lerobot = args.format;
    let request = import::ImportRequest {
        source: args.source,
        dataset: args.dataset,
        mapping: args.mapping,
        task: args.task,
    };
    let summary = with_episode_bar("importing", |progress| {
        import::import_lerobot(&request, progress).map_err(anyhow::Error::from)
    })?;
    println!(
        "imported {} episodes ({} frames, cameras {}) and {} labels into {}",
        summary.imported.len(),
        summary.frames,
        summary.cameras.join(", "),
        summary.labels,
        request.dataset.display()
    );
    if !summary.skipped.is_empty() {
        println!(
            "skipped {} episodes already in the dataset: {}",
            summary.skipped.len(),
            summary.skipped.join(", ")
        );
    }
    Ok(())
}

/// Runs `work` with a bar of its episodes (`VERB ... 3/10 episodes [elapsed < eta]`), which
/// `work` moves with (episodes done, episodes in all).
fn with_episode_bar<T>(
    verb: &str,
    work: impl FnOnce(&mut dyn FnMut(usize, usize)) -> Result<T>,
) -> Result<T> {
    let bar = indicatif::ProgressBar::new(0);
    bar.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{verb} {{bar:30}} {{pos}}/{{len}} episodes [{{elapsed_precise}} < {{eta_precise}}]"
        ))
        .expect("a valid template"),
    );
    let result = work(&mut |done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    });
    bar.finish_and_clear();
    result
}

fn open(dir: &PathBuf) -> Result<Dataset> {
    let dataset = Dataset::open(dir)?;
    report_recovered(&dataset);
    Ok(dataset)
}

fn ls(dir: PathBuf, status: Option<recorder::EpisodeStatus>, json: bool) -> Result<()> {
    let dataset = open(&dir)?;
    let episodes = match status {
        Some(status) => dataset.catalog().episodes_with_status(status)?,
        None => dataset.catalog().episodes()?,
    };
    if json {
        println!("{}", serde_json::to_string_pretty(&episodes)?);
        return Ok(());
    }
    println!(
        "{:<26} {:<10} {:<10} {:<8} {:<14} {:>9} {:>9} {:>6}",
        "id", "garment", "preference", "source", "status", "seconds", "takeovers", "score"
    );
    for e in &episodes {
        println!(
            "{:<26} {:<10} {:<10} {:<8} {:<14} {:>9.1} {:>9} {:>6}",
            e.id,
            e.garment,
            e.preference.as_deref().unwrap_or("-"),
            if e.source == recorder::EpisodeSource::Demonstration {
                "demo"
            } else {
                "rollout"
            },
            e.status.name(),
            e.duration_s.unwrap_or(0.0),
            e.takeovers,
            e.score.map_or("-".into(), |s| format!("{s:.2}"))
        );
    }
    println!("{} episodes", episodes.len());
    Ok(())
}

fn checkpoints(dir: PathBuf, json: bool) -> Result<()> {
    let dataset = open(&dir)?;
    let checkpoints = dataset.catalog().checkpoints()?;
    if json {
        println!("{}", serde_json::to_string_pretty(&checkpoints)?);
        return Ok(());
    }
    println!(
        "{:<8} {:<18} {:<6} {:>7} {:>9} {:>10} {:>14}  path",
        "method", "garment/pref", "preset", "step", "episodes", "val", "sim score"
    );
    for row in &checkpoints {
        let c = &row.checkpoint;
        let validation = match (c.validation_reward_margin, c.validation_loss) {
            (Some(margin), _) => format!("{margin:+.4}"),
            (None, Some(loss)) => format!("{loss:.4}"),
            (None, None) => "-".into(),
        };
        let score = row.evaluation.as_ref().map_or("-".into(), |e| {
            format!("{:.2} ± {:.2} {}", e.score_mean, e.score_std, e.precision)
        });
        println!(
            "{:<8} {:<18} {:<6} {:>7} {:>9} {:>10} {:>14}  {}",
            c.method,
            format!(
                "{}/{}",
                c.garment.as_deref().unwrap_or("*"),
                c.preference.as_deref().unwrap_or("-")
            ),
            c.preset,
            c.step,
            row.training_items,
            validation,
            score,
            c.path
        );
    }
    println!("{} checkpoints", checkpoints.len());
    Ok(())
}

/// A channel of an episode file as `show` describes it.
#[derive(Serialize)]
struct ChannelInfo {
    topic: String,
    messages: usize,
    rate_hz: f64,
}

fn rerun(
    dir: PathBuf,
    id: &str,
    save: Option<PathBuf>,
    viewer: std::net::SocketAddr,
) -> Result<()> {
    let dataset = open(&dir)?;
    let row = dataset.catalog().episode(id)?;
    let reader = dataset.open_episode(id)?;
    let name = format!(
        "{} {} {}",
        row.garment,
        row.preference.unwrap_or_default(),
        id
    );
    let mut stream = match &save {
        Some(path) => crate::rerun_stream::RigStream::to_file(&name, path)?,
        None => crate::rerun_stream::RigStream::connect(&name, viewer)?,
    };
    let bar = indicatif::ProgressBar::new(100);
    crate::rerun_stream::log_episode(&mut stream, &reader, &mut |done| {
        bar.set_position((done * 100.0) as u64)
    })?;
    bar.finish_and_clear();
    match save {
        Some(path) => eprintln!(
            "wrote {}; open it with `rerun {}`",
            path.display(),
            path.display()
        ),
        None => eprintln!("sent episode {id} to the Rerun viewer on {viewer}"),
    }
    Ok(())
}

fn show(dir: PathBuf, id: &str, json: bool) -> Result<()> {
    let dataset = open(&dir)?;
    let row = dataset.catalog().episode(id)?;
    let segments = dataset.catalog().segments(id)?;
    let labels = dataset.catalog().label_history(id)?;
    let reader = EpisodeReader::open(dataset.episode_path(&row));
    let (channels, metadata, file_error) = match &reader {
        Ok(reader) => {
            let duration = reader.duration_s().max(f64::MIN_POSITIVE);
            let channels: Vec<ChannelInfo> = reader
                .message_counts()
                .iter()
                .map(|(topic, &messages)| ChannelInfo {
                    topic: topic.clone(),
                    messages,
                    rate_hz: messages.saturating_sub(1) as f64 / duration,
                })
                .collect();
            (channels, Some(reader.meta().to_record()), None)
        }
        Err(e) => (Vec::new(), None, Some(e.to_string())),
    };
    if json {
        let takeovers: Vec<_> = segments
            .iter()
            .map(|s| serde_json::json!({"start_ns": s.start_ns, "end_ns": s.end_ns, "start": s.start, "end": s.end}))
            .collect();
        let out = serde_json::json!({
            "episode": row,
            "takeovers": takeovers,
            "labels": labels,
            "channels": channels,
            "metadata": metadata,
            "outcome": reader.as_ref().ok().map(|r| r.outcome().clone()),
            "file_error": file_error,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    println!(
        "episode {} ({})",
        row.id,
        dataset.episode_path(&row).display()
    );
    println!(
        "  garment {}, task {}, preference {}",
        row.garment,
        row.task,
        row.preference.as_deref().unwrap_or("-")
    );
    println!(
        "  {} by {}, started {}, status {:?}",
        row.source,
        row.operator,
        recorder::rfc3339(row.started_at),
        row.status
    );
    println!(
        "  duration {:.1} s, {} takeovers",
        row.duration_s.unwrap_or(0.0),
        row.takeovers
    );
    if let Some(problem) = &row.problem {
        println!("  problem: {problem}");
    }
    if let Some(robot) = reader
        .as_ref()
        .ok()
        .and_then(|r| r.meta().foreign_robot.as_ref())
    {
        println!(
            "  robot {} (not crease's arms): state {}; action {}",
            robot.robot_type,
            robot.state_names.join(", "),
            robot.action_names.join(", ")
        );
    }
    for (i, s) in segments.iter().enumerate() {
        println!(
            "  takeover {i}: {} ns .. {:?} ns ({} / {})",
            s.start_ns,
            s.end_ns,
            s.start,
            s.end
                .as_ref()
                .map_or("open".to_string(), ToString::to_string)
        );
    }
    for label in &labels {
        println!(
            "  label {}: {} by {} at {}",
            label.preference, label.change, label.annotator, label.labelled_at
        );
    }
    if let Some(error) = file_error {
        println!("  file: {error}");
    }
    for c in &channels {
        println!(
            "  {:<24} {:>7} messages {:>7.1} Hz",
            c.topic, c.messages, c.rate_hz
        );
    }
    if let Ok(reader) = &reader {
        for (key, value) in reader.outcome() {
            println!("  outcome {key}: {value}");
        }
    }
    Ok(())
}

#[derive(Serialize, Default)]
struct Stats {
    episodes: usize,
    total_duration_s: f64,
    by_status: BTreeMap<String, usize>,
    by_source: BTreeMap<String, usize>,
    by_garment: BTreeMap<String, usize>,
    takeovers: i64,
    /// Current labels per `garment/preference`: wins and losses.
    labels: BTreeMap<String, BTreeMap<String, usize>>,
}

fn stats(dir: PathBuf, json: bool) -> Result<()> {
    let dataset = open(&dir)?;
    let mut stats = Stats::default();
    for e in dataset.catalog().episodes()? {
        stats.episodes += 1;
        stats.total_duration_s += e.duration_s.unwrap_or(0.0);
        *stats
            .by_status
            .entry(format!("{:?}", e.status).to_lowercase())
            .or_default() += 1;
        *stats.by_source.entry(e.source.to_string()).or_default() += 1;
        *stats.by_garment.entry(e.garment.clone()).or_default() += 1;
        stats.takeovers += e.takeovers;
    }
    for label in dataset.catalog().current_labels()? {
        let outcome = match label.outcome {
            LabelOutcome::Win => "win",
            LabelOutcome::Lose => "lose",
        };
        *stats
            .labels
            .entry(format!("{}/{}", label.garment, label.preference))
            .or_default()
            .entry(outcome.into())
            .or_default() += 1;
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&stats)?);
    } else {
        println!(
            "{} episodes, {:.1} s in all, {} takeovers",
            stats.episodes, stats.total_duration_s, stats.takeovers
        );
        println!("by status: {:?}", stats.by_status);
        println!("by source: {:?}", stats.by_source);
        println!("by garment: {:?}", stats.by_garment);
        println!("labels: {:?}", stats.labels);
    }
    Ok(())
}

fn label(args: LabelArgs) -> Result<()> {
    let change = match (args.win, args.lose, args.retract) {
        (true, false, false) => LabelChange::Labelled(LabelOutcome::Win),
        (false, true, false) => LabelChange::Labelled(LabelOutcome::Lose),
        (false, false, true) => LabelChange::Retracted,
        _ => bail!("give exactly one of --win, --lose and --retract"),
    };
    let annotator = args
        .annotator
        .or_else(|| std::env::var("USER").ok())
        .unwrap_or_else(|| "unknown".into());
    let dataset = open(&args.dir)?;
    let catalog = dataset.catalog();
    let (id, pref) = (&args.id, &args.pref);
    let (garment, at) = match change {
        LabelChange::Labelled(outcome) => {
            let label = match args.lose_from {
                Some(s) if !(s.is_finite() && s >= 0.0) => {
                    bail!("--lose-from {s}: give the seconds from the episode's start")
                }
                Some(s) => {
                    catalog.label_lose_from(id, pref, (s * 1e9).round() as u64, &annotator)?
                }
                None => catalog.label(id, pref, outcome, &annotator)?,
            };
            (label.garment, label.labelled_at)
        }
        LabelChange::Retracted => {
            let entry = catalog.retract_label(id, pref, &annotator)?;
            (entry.garment, entry.labelled_at)
        }
    };
    let done = match change {
        LabelChange::Labelled(outcome) => match args.lose_from {
            Some(s) => format!("labelled {id} a {outcome:?} from {s:.2} s on"),
            None => format!("labelled {id} a {outcome:?}"),
        },
        LabelChange::Retracted => format!("retracted the label of {id}"),
    };
    println!("{done} for {garment}/{pref} (by {annotator}, {at})");
    Ok(())
}

fn recover(dir: PathBuf, json: bool) -> Result<()> {
    let mut dataset = Dataset::open(&dir)?;
    let reports = dataset.recover_all()?;
    if json {
        println!("{}", serde_json::to_string_pretty(&reports)?);
        return Ok(());
    }
    for report in &reports {
        println!(
            "{} ({}): {:?}",
            report.id,
            report.file.display(),
            report.action
        );
    }
    let total = dataset.catalog().episodes()?.len();
    println!(
        "checked {total} episodes: {} needed attention",
        reports.len()
    );
    Ok(())
}
