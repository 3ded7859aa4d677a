//! The episode a live session records: begun with the one metadata builder, ended by a person,
//! by the rig's episode end (with its outcome) or by the session's end, and discarded on
//! request without the catalog forgetting it.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, anyhow};
use recorder::{Dataset, EpisodeSource, Outcome, WriterOptions};
use rig::TakeoverEnd;

use super::{EpisodeEnd, LiveSession};
use crate::episode_meta::EpisodeOrigin;
use crate::episode_sink::close_open_takeover;
use crate::record::SharedWriter;

/// The catalog's note on an episode the demonstrator discarded (the catalog's migration 3
/// re-marks the takes earlier crease marked corrupt by this very text).
pub const DISCARDED: &str = "discarded by the demonstrator; file deleted";

/// Where and as whom to record the next episode.
#[derive(Debug, Clone)]
pub struct RecordingPlan {
    /// Dataset root; episodes go to `DIR/episodes/ID.mcap`.
    pub dataset: PathBuf,
    pub operator: String,
    pub source: EpisodeSource,
}

/// The episode being written.
#[derive(Debug, Clone)]
pub struct RecordingStatus {
    pub id: String,
    pub path: PathBuf,
    pub started: Instant,
    /// Camera frames recorded so far.
    pub frames: u64,
}

/// An episode that was just finished.
#[derive(Debug, Clone)]
pub struct FinishedEpisode {
    pub id: String,
    pub path: PathBuf,
    pub duration_s: f64,
    pub frames_written: u64,
    pub frames_dropped: u64,
    /// False when it was discarded (its file deleted).
    pub kept: bool,
    /// How the rig's episode ended, when it ended by itself (and so stopped recording).
    pub end: Option<EpisodeEnd>,
}

/// The dataset recorded into and the episode being written, shared with the loop's sink.
#[derive(Default)]
pub(super) struct Recording {
    /// Opened on the first recording, and again when a plan names another folder.
    dataset: Option<Dataset>,
    writer: SharedWriter,
    status: Option<RecordingStatus>,
    last_episode: Option<FinishedEpisode>,
}

impl LiveSession {
    /// Starts recording an episode of the open rig's task as `plan` says, ending the one before.
    pub fn start_recording(&mut self, plan: &RecordingPlan) -> Result<()> {
        self.finish_recording(true);
        let rig = self
            .rig()
            .context("no rig is open, so there is nothing to record")?;
        let task = rig.task();
        let origin = EpisodeOrigin {
            task: &task,
            operator: &plan.operator,
            source: plan.source,
            rig: rig.description().clone(),
            // The controller-to-robot frame the demonstrator drives with.
            calibration: self.headset.as_ref().map(|link| &link.calibration),
        };
        self.recording.begin(plan, origin)?;
        self.error = None;
        Ok(())
    }
}

impl Recording {
    /// The writer the loop's episode sink records into.
    pub(super) fn writer(&self) -> SharedWriter {
        self.writer.clone()
    }

    pub(super) fn is_recording(&self) -> bool {
        self.status.is_some()
    }

    pub(super) fn status(&self) -> Option<&RecordingStatus> {
        self.status.as_ref()
    }

    pub(super) fn last_episode(&self) -> Option<&FinishedEpisode> {
        self.last_episode.as_ref()
    }

    pub(super) fn count_frames(&mut self, frames: usize) {
        if let Some(status) = &mut self.status {
            status.frames += frames as u64;
        }
    }

    fn begin(&mut self, plan: &RecordingPlan, origin: EpisodeOrigin<'_>) -> Result<()> {
        if self
            .dataset
            .as_ref()
            .is_none_or(|d| d.root() != plan.dataset)
        {
            let dataset = Dataset::create_or_open(&plan.dataset).with_context(|| {
                format!(
                    "cannot open the dataset {}; choose a folder you can write to",
                    plan.dataset.display()
                )
            })?;
            self.dataset = Some(dataset);
        }
        let dataset = self.dataset.as_ref().expect("opened above");
        let meta = origin.meta(dataset.catalog())?;
        let id = meta.id.to_string();
        let writer = dataset
            .begin_episode(meta, WriterOptions::default())
            .with_context(|| format!("cannot start recording episode {id}"))?;
        self.status = Some(RecordingStatus {
            id,
            path: writer.path().to_path_buf(),
            started: Instant::now(),
            frames: 0,
        });
        *self.writer.lock().unwrap_or_else(|e| e.into_inner()) = Some(writer);
        Ok(())
    }

    /// Records how the rig's episode ended, then finishes it, kept.
    pub(super) fn finish_with_end(&mut self, end: EpisodeEnd, now_ns: u64) -> Result<()> {
        let outcome = Outcome {
            score: Some(end.score),
            end_reason: Some(end.reason.to_string()),
            ..Default::default()
        };
        let recorded = match self
            .writer
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .as_mut()
        {
            Some(writer) => writer
                .record_outcome(&outcome)
                .context("recording the episode's outcome failed"),
            None => Ok(()),
        };
        let finished = self.finish(true, now_ns);
        if let Some(last) = &mut self.last_episode {
            last.end = Some(end);
        }
        recorded.and(finished)
    }

    /// Finishes the episode being written, if any, at rig time `now_ns`, closing an open
    /// takeover. A discarded one (`keep: false`) loses its file and stays in the catalog marked
    /// as discarded, since the catalog never forgets rows.
    pub(super) fn finish(&mut self, keep: bool, now_ns: u64) -> Result<()> {
        let taken = self.writer.lock().unwrap_or_else(|e| e.into_inner()).take();
        let (Some(mut writer), Some(status), Some(dataset)) =
            (taken, self.status.take(), self.dataset.as_mut())
        else {
            return Ok(());
        };
        let closed = close_open_takeover(&mut writer, now_ns, TakeoverEnd::RecordingStopped)
            .context("closing the takeover segment failed");
        let summary = dataset.finish_episode(writer).map_err(|error| {
            anyhow!(
                "finishing episode {} failed: {error}. What was written has been salvaged and \
                 the episode is marked recovered.",
                status.path.display()
            )
        })?;
        let discarded = match keep {
            true => Ok(()),
            false => std::fs::remove_file(&summary.path)
                .map_err(anyhow::Error::from)
                .and_then(|()| Ok(dataset.catalog().mark_discarded(&status.id, DISCARDED)?))
                .with_context(|| format!("cannot discard episode {}", summary.path.display())),
        };
        self.last_episode = Some(FinishedEpisode {
            id: status.id,
            path: summary.path.clone(),
            duration_s: summary.duration_s(),
            frames_written: summary.frames_written,
            frames_dropped: summary.frames_dropped,
            kept: keep,
            end: None,
        });
        closed.and(discarded)
    }
}
