//! The recorder of crease: every episode is one crash-safe MCAP file, every dataset a folder with
//! a SQLite catalog, and a reader turns episodes into time-aligned training samples.
//!
//! # Layout of a dataset
//! `DIR/catalog.sqlite` (the [`Catalog`]) next to `DIR/episodes/<id>.mcap`. Ids sort by start
//! time ([`EpisodeId`]); episodes are found by id, never by position.
//!
//! # Recording (the control loop and the GUI, every tick)
//! ```text
//! let mut dataset = Dataset::create_or_open(dir)?;          // recovers killed recordings first
//! let mut meta = EpisodeMeta::new(task_key, operator, EpisodeSource::Rollout, rig_description);
//! meta.preference = Some("pref_1".into());                 // + calibration, seed for sim episodes
//! let mut w = dataset.begin_episode(meta, WriterOptions::default())?;  // catalog: `recording`
//! w.record_frame(&camera_frame)?;          // raw RGB -> JPEG off-thread; JPEG stored as delivered
//! w.record_state(&rig_state)?;             // per arm state + foxglove.FrameTransforms
//! w.record_command(t_ns, &safe.command())?; w.record_control(t_ns, ControlSource::Policy)?;
//! w.begin_takeover(t_ns, &takeover_start)?; ... w.end_takeover(t_ns, &takeover_end)?;
//! w.record_teleop_input(t_ns, &controllers)?; w.record_action_chunk(t_ns, step_s, &chunk)?;
//! w.record_landmarks(t_ns, &landmarks)?;  w.log(t_ns, LogLevel::Warning, "...")?;
//! w.record_outcome(&outcome)?;             // `crease.outcome` metadata (score, end reason)
//! let summary = dataset.finish_episode(w)?;  // catalog: `complete`, duration, takeover segments
//! ```
//! No `record_*` call waits for the disk: messages go to bounded queues, a full queue drops the
//! message and counts it ([`EpisodeSummary::frames_dropped`]); sources faster than real time set
//! [`WriterOptions::block_when_full`]. The writer thread closes a zstd chunk and syncs it at
//! least every [`WriterOptions::flush_interval`] (0.5 s), so a SIGKILL or power loss loses at most
//! that. A write error (full disk) stops the recording: every later call returns
//! [`RecorderError::RecordingStopped`] naming the file, what was flushed is kept and salvaged.
//!
//! # Channels of an episode file (Protobuf; schemas embedded, see [`schema`])
//! `/camera/<name>` `foxglove.CompressedImage` (log time = capture time), `/arm/{left,right}/state`
//! `crease.ArmState`, `/arm/{left,right}/target` `crease.ArmTarget`, `/tf`
//! `foxglove.FrameTransforms` (`world`, `left_ee`, `right_ee`, one frame per camera),
//! `/control/source` `crease.ControlTick`, `/control/takeover` `crease.TakeoverBoundary`,
//! `/teleop/input` `crease.TeleopInput`, `/policy/action_chunk` `crease.ActionChunk`,
//! `/sim/landmarks` `crease.Landmarks`, `/log` `foxglove.Log`. Metadata records:
//! `crease.episode` ([`EpisodeMeta::to_record`]), `crease.outcome`, `crease.recovery`.
//!
//! # Crash recovery
//! [`Dataset::open`] / [`Dataset::create_or_open`] recover every episode still marked
//! `recording` whose file is not locked by a live recorder, and every finished one whose file no
//! longer ends like an MCAP file: [`recover_file`] rewrites everything up to the last complete,
//! CRC-checked chunk into a new indexed file that atomically replaces the broken one, and the
//! catalog marks it `recovered` with the salvaged duration. Unreadable or missing files are
//! marked `corrupt` with the problem; nothing is ever deleted. [`Dataset::recover_all`] checks
//! every file (`crease dataset recover`).
//!
//! # Catalog
//! [`Catalog`]: episodes, takeover segments, preferences per garment, labels (append-only:
//! relabelling keeps history, [`Catalog::current_labels`] gives the newest per episode and
//! preference). WAL mode, synchronous commits, a busy timeout for concurrent GUI and CLI writers,
//! schema version with migrations; a newer catalog is refused.
//!
//! # Reading (the GUI's scrubber and the policy's data loader)
//! ```text
//! let r = EpisodeReader::open(path)?;      // or dataset.open_episode(id)?
//! r.frame_at("birdseye", t_ns) / r.state_at(t_ns) / r.command_at(t_ns)   // latest at or before t
//! r.takeovers()                            // segments: (start_ns, end_ns) are demonstrations
//! let ep = r.training_steps(10.0, None, 0)?;            // whole episode at 10 Hz
//! let ep = r.training_steps(10.0, Some((t0, t1)), 1)?;  // a segment, with 1 step of context
//! for i in ep.sample_indices() {
//!     let s = ep.sample(i, n_obs_steps, horizon);   // s.observations: To steps (images, state,
//! }                                                 // landmarks); s.actions: H x [f32; 10]
//! ```
//! A step holds the latest frame of every camera (decoded RGB) and the latest state at or before
//! its time, landmarks when recorded, and the command issued at or before it as its action.
//! Windows repeat the first step before the start and the last action past the end.

pub mod bench;
pub mod catalog;
pub mod checkpoints;
pub mod dataset;
pub mod episode;
pub mod error;
pub mod reader;
pub mod recover;
pub mod schema;
#[cfg(test)]
mod testing;

pub use catalog::{
    Catalog, EpisodeRow, EpisodeStatus, Label, LabelChange, LabelEntry, LabelOutcome, Preference,
};
pub use checkpoints::{CheckpointEntry, CheckpointRow, DataRole, EvaluationRecord, TrainingData};
pub use dataset::{Dataset, RecoveryAction, RecoveryReport};
pub use episode::{
    Compression, ControlSource, EpisodeId, EpisodeMeta, EpisodeSource, EpisodeSummary,
    EpisodeWriter, ForeignRobot, LogLevel, Outcome, TakeoverSegment, WriterOptions, rfc3339,
    task_key,
};
pub use error::{RecorderError, Result};
pub use reader::{
    EpisodeReader, Landmarks, RgbImage, StoredFrame, TrainingEpisode, TrainingSample, TrainingStep,
};
pub use recover::{FileCondition, Salvage, recover_file};
