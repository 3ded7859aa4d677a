//! Recording simulated episodes into a dataset: the scripted expert's demonstrations
//! (`crease record sim`), and the one way any stepped episode is recorded (rollouts too).

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};

use anyhow::{Context, Result};
use drivers::TaskInfo;
use recorder::{
    Dataset, EpisodeMeta, EpisodeSource, EpisodeSummary, EpisodeWriter, LogLevel, Outcome,
    Preference, WriterOptions,
};
use sim::{SimOptions, SimRig, Task};

use crate::episode::{EpisodeOutcome, run_expert};
use crate::episode_meta::EpisodeOrigin;
use crate::episode_sink::EpisodeSink;

/// The episode being written, shared by the loop's sink and the caller that finishes it.
pub type SharedWriter = Arc<Mutex<Option<EpisodeWriter>>>;

/// Expert demonstrations of one task, seeds `first_seed`, +1, ...
#[derive(Debug, Clone)]
pub struct RecordRequest {
    pub task: Task,
    pub first_seed: u64,
    pub episodes: u64,
    pub options: SimOptions,
}

/// How a recorded run ended: the value for the caller, the outcome fields for the catalog, and
/// the rig time it ended at.
pub struct RunEnd<T> {
    pub value: T,
    pub outcome: Outcome,
    pub end_ns: u64,
}

/// One recorded demonstration.
#[derive(Debug, Clone)]
pub struct RecordedEpisode {
    pub id: String,
    pub seed: u64,
    pub outcome: EpisodeOutcome,
}

/// Records the request's demonstrations into `dataset` (its preferences upserted into the
/// catalog first, so the annotator can label for any of them), `on_episode` seeing each.
pub fn record_expert_episodes(
    dataset: &mut Dataset,
    request: &RecordRequest,
    on_episode: &mut dyn FnMut(&RecordedEpisode),
) -> Result<Vec<RecordedEpisode>> {
    let task = &request.task;
    for preference in &task.garment.preferences {
        dataset.catalog().upsert_preference(&Preference {
            garment: task.garment_name().to_string(),
            name: preference.name.clone(),
            description: preference.description.clone(),
        })?;
    }
    let seeds = request.first_seed..request.first_seed + request.episodes;
    seeds
        .map(|seed| {
            let episode = record_expert_episode(dataset, task, seed, request.options)?;
            on_episode(&episode);
            Ok(episode)
        })
        .collect()
}

/// Runs the expert for one episode on the control loop, recording every tick (state, command,
/// source; frames and landmarks at the cameras' rate), then its outcome.
pub fn record_expert_episode(
    dataset: &mut Dataset,
    task: &Task,
    seed: u64,
    options: SimOptions,
) -> Result<RecordedEpisode> {
    let meta = EpisodeOrigin {
        task: &TaskInfo::of(task, Some(seed)),
        operator: "expert",
        source: EpisodeSource::Demonstration,
        rig: SimRig::describe(task, options),
        calibration: None,
    }
    .meta(dataset.catalog())?;
    let (outcome, summary) = record_stepped_episode(dataset, meta, |writer| {
        let sink = EpisodeSink::new(writer);
        let outcome = run_expert(task, seed, options, vec![Box::new(sink)])?;
        Ok(RunEnd {
            outcome: recorded_outcome(&outcome),
            end_ns: (outcome.duration_s * 1e9).round() as u64,
            value: outcome,
        })
    })
    .with_context(|| format!("recording {} seed {seed}", task.key()))?;
    Ok(RecordedEpisode {
        id: summary.id.0,
        seed,
        outcome,
    })
}

/// One expert episode of trousers/pref_1 (seed 0) recorded into a new dataset at `dir`; its
/// file: a recorded source for cameras replayed on a rig without hardware.
pub fn record_sample_episode(dir: &std::path::Path) -> Result<std::path::PathBuf> {
    let mut dataset = Dataset::create_or_open(dir)?;
    let task = sim::TaskLibrary::load_default()?.task("trousers", "pref_1")?;
    let recorded = record_expert_episode(&mut dataset, &task, 0, SimOptions::default())?;
    Ok(dir.join("episodes").join(format!("{}.mcap", recorded.id)))
}

/// Records one stepped simulated episode into `dataset`: begins it with `meta`, hands `run` the
/// shared writer for its sinks, then records the outcome fields `run` returns, logs the end and
/// finishes the episode. An error from `run` still finishes the episode, so what was written
/// is kept.
pub fn record_stepped_episode<T>(
    dataset: &mut Dataset,
    meta: EpisodeMeta,
    run: impl FnOnce(SharedWriter) -> Result<RunEnd<T>>,
) -> Result<(T, EpisodeSummary)> {
    // A stepped simulation runs faster than real time: wait for the encoders rather than drop
    // frames.
    let options = WriterOptions {
        block_when_full: true,
        ..WriterOptions::default()
    };
    let writer: SharedWriter = Arc::new(Mutex::new(Some(dataset.begin_episode(meta, options)?)));
    let result = run(writer.clone());
    let mut writer = writer
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .take()
        .expect("the sinks leave the writer in place");
    let RunEnd {
        value,
        outcome,
        end_ns,
    } = match result {
        Ok(end) => end,
        Err(error) => {
            // Salvage what was written before reporting the error.
            let _ = dataset.finish_episode(writer);
            return Err(error);
        }
    };
    let line = (outcome.to_record().iter())
        .map(|(k, v)| format!("{k} {v}"))
        .collect::<Vec<_>>()
        .join(", ");
    writer.record_outcome(&outcome)?;
    writer.log(end_ns, LogLevel::Info, &format!("episode ended: {line}"))?;
    let summary = dataset.finish_episode(writer)?;
    Ok((value, summary))
}

/// What the catalog keeps of a simulated episode's outcome.
pub fn recorded_outcome(outcome: &EpisodeOutcome) -> Outcome {
    let report = &outcome.score;
    Outcome {
        score: Some(report.score),
        end_reason: Some(report.end.map_or("none".into(), |e| e.to_string())),
        figures: BTreeMap::from([
            ("ticks".to_string(), outcome.ticks.to_string()),
            ("duration_s".to_string(), outcome.duration_s.to_string()),
        ]),
    }
}
