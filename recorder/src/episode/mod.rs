//! One episode, one MCAP file, written as it happens.
//!
//! The control thread calls the `record_*` methods every tick; they only hand messages to
//! bounded queues and never wait for the disk. Raw RGB frames go to a small JPEG encoder pool,
//! everything else straight to the writer thread, which owns the file, closes a compressed chunk
//! and syncs it to disk at least every [`WriterOptions::flush_interval`]. A killed recorder
//! therefore loses at most that interval plus what was queued.

mod encoder;
mod meta;
mod sink;

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::thread::JoinHandle;
use std::time::Duration;

use crossbeam_channel::{Sender, TrySendError};
use foxglove::schemas::{
    CompressedImage, FrameTransform, FrameTransforms, Log, Quaternion, Vector3,
};
use prost::Message as _;
use rig::{ArmSide, CameraMount, FramePixels, RigCommand, RigState, TakeoverEnd, TakeoverStart};

pub use meta::{EpisodeId, EpisodeMeta, EpisodeSource, ForeignRobot, rfc3339, task_key};
pub use sink::Compression;

use crate::error::{RecorderError, Result, io_at};
use crate::schema::{
    SchemaRecord, foxglove_timestamp, metadata_name, proto, proto_timestamp, topic,
};
use encoder::{EncodeJob, EncoderPool};
use sink::{Job, SinkStats, WriterThread};

/// How an episode is written.
#[derive(Debug, Clone)]
pub struct WriterOptions {
    pub compression: Compression,
    /// JPEG quality for raw frames, 1..=100.
    pub jpeg_quality: u8,
    /// Threads encoding raw frames.
    pub jpeg_workers: usize,
    /// Longest time between two closed, synced chunks: the most a crash can lose.
    pub flush_interval: Duration,
    /// Messages waiting for the writer thread before new ones are dropped (and counted).
    pub queue_capacity: usize,
    /// Raw frames waiting for an encoder before new ones are dropped. It absorbs moments when
    /// other processes take the CPU; 36 is 0.4 s of three 30 fps cameras, which with
    /// `flush_interval` stays within the one second a crash may lose.
    pub frame_queue_capacity: usize,
    /// Wait for room instead of dropping when a queue is full. For sources that run faster than
    /// real time (the simulator, conversions); a live rig keeps `false` so its control loop
    /// never waits for the disk.
    pub block_when_full: bool,
}

impl Default for WriterOptions {
    fn default() -> Self {
        WriterOptions {
            compression: Compression::Zstd,
            jpeg_quality: 85,
            jpeg_workers: 2,
            flush_interval: Duration::from_millis(500),
            queue_capacity: 4096,
            frame_queue_capacity: 36,
            block_when_full: false,
        }
    }
}

pub use rig::ControlSource;

/// Severity of an event written to the episode's `/log` channel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogLevel {
    Debug,
    Info,
    Warning,
    Error,
}

/// A takeover segment of a rollout: the operator commanded the rig from `start_ns` to `end_ns`.
#[derive(Debug, Clone, PartialEq)]
pub struct TakeoverSegment {
    pub start_ns: u64,
    /// `None` while the takeover lasts (or when the recording ended during it).
    pub end_ns: Option<u64>,
    /// Why and by whom it began.
    pub start: TakeoverStart,
    /// How it ended, once it has.
    pub end: Option<TakeoverEnd>,
}

/// What was written, returned by [`EpisodeWriter::finish`].
#[derive(Debug, Clone)]
pub struct EpisodeSummary {
    pub id: EpisodeId,
    pub path: PathBuf,
    /// Log time of the first and the last message, nanoseconds on the rig clock.
    pub first_ns: u64,
    pub last_ns: u64,
    pub messages_written: u64,
    pub frames_offered: u64,
    pub frames_written: u64,
    /// Frames not recorded because the encoder or writer queue was full.
    pub frames_dropped: u64,
    /// Non-image messages not recorded because the writer queue was full.
    pub messages_dropped: u64,
    pub bytes_written: u64,
    /// The longest chunk close + sync, milliseconds.
    pub max_flush_ms: f64,
    pub takeovers: Vec<TakeoverSegment>,
    /// The `score` of the recorded outcome, if it had one that reads as a number.
    pub score: Option<f64>,
}

impl EpisodeSummary {
    /// Seconds between the first and the last message.
    pub fn duration_s(&self) -> f64 {
        self.last_ns.saturating_sub(self.first_ns) as f64 * 1e-9
    }
}

/// How an episode ended, as its file's `crease.outcome` record keeps it: the simulator's score,
/// why it ended, and any further figures by name (ticks, duration, takeovers).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Outcome {
    /// The step-wise score, 0..1, where the rig scored the episode.
    pub score: Option<f64>,
    /// Why the episode ended, in words (`completed`, `time limit`).
    pub end_reason: Option<String>,
    pub figures: BTreeMap<String, String>,
}

impl Outcome {
    /// The metadata record's keys: `score` (shortest exact form), `end_reason` and the figures.
    pub fn to_record(&self) -> BTreeMap<String, String> {
        let mut record = self.figures.clone();
        if let Some(score) = self.score {
            record.insert("score".into(), score.to_string());
        }
        if let Some(reason) = &self.end_reason {
            record.insert("end_reason".into(), reason.clone());
        }
        record
    }
}

/// Writes one episode. Create it when the episode starts, call the `record_*` methods from the
/// control loop, and [`finish`](EpisodeWriter::finish) it when the episode ends. Every method
/// returns [`RecorderError::RecordingStopped`] once a write error (e.g. a full disk) stopped the
/// recording; the caller keeps the rig running and reports the error.
pub struct EpisodeWriter {
    meta: EpisodeMeta,
    path: PathBuf,
    channels: ChannelIds,
    jobs: Option<Sender<Job>>,
    encoders: Option<EncoderPool>,
    writer: Option<JoinHandle<()>>,
    stats: Arc<SinkStats>,
    block_when_full: bool,
    camera_frames: Vec<FrameTransform>,
    takeovers: Vec<TakeoverSegment>,
    score: Option<f64>,
}

impl EpisodeWriter {
    /// Creates `path` (which must not exist) and writes the header, schemas, channels and the
    /// episode metadata, synced, before returning. The file stays locked while it is written, so
    /// recovery never touches a live recording.
    pub fn create(
        path: impl AsRef<Path>,
        meta: EpisodeMeta,
        options: WriterOptions,
    ) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let file = File::options()
            .write(true)
            .create_new(true)
            .open(&path)
            .map_err(io_at(&path))?;
        file.try_lock().map_err(|e| RecorderError::Io {
            path: path.clone(),
            source: std::io::Error::other(format!("cannot lock the new episode file: {e}")),
        })?;
        Self::create_on(path, sink::SyncedFile::new(file), meta, options)
    }

    /// Like [`create`](Self::create), on any byte sink (tests use one that fills up).
    pub(crate) fn create_on<S: sink::Sink>(
        path: PathBuf,
        sink: S,
        meta: EpisodeMeta,
        options: WriterOptions,
    ) -> Result<Self> {
        let cameras: Vec<String> = meta.rig.cameras.iter().map(|c| c.name.clone()).collect();
        let (thread, channels) = WriterThread::start(&path, sink, &meta, &cameras, &options)?;
        let stats = thread.stats.clone();
        let encoders = EncoderPool::start(
            options.jpeg_workers,
            options.frame_queue_capacity,
            options.jpeg_quality,
            thread.jobs.clone(),
        );
        let camera_frames = camera_transforms(&meta);
        Ok(EpisodeWriter {
            meta,
            path,
            channels,
            jobs: Some(thread.jobs),
            encoders: Some(encoders),
            writer: Some(thread.handle),
            stats,
            block_when_full: options.block_when_full,
            camera_frames,
            takeovers: Vec::new(),
            score: None,
        })
    }

    /// The episode's metadata.
    pub fn meta(&self) -> &EpisodeMeta {
        &self.meta
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// One camera frame, logged at its capture time. JPEG frames are stored as delivered; raw
    /// frames are encoded by the pool. A frame that finds the queue full is dropped and counted.
    pub fn record_frame(&mut self, frame: &rig::CameraFrame) -> Result<()> {
        self.check()?;
        let channel = *self.channels.cameras.get(&frame.camera).ok_or_else(|| {
            RecorderError::UnknownCamera {
                camera: frame.camera.clone(),
                path: self.path.clone(),
            }
        })?;
        self.stats.frames_offered.fetch_add(1, Ordering::Relaxed);
        let accepted = match &frame.pixels {
            FramePixels::Jpeg(jpeg) => {
                let data = compressed_image(&frame.camera, frame.capture_ns, jpeg.clone());
                self.try_send(Job::message(channel, frame.capture_ns, data))
            }
            FramePixels::Rgb8(rgb) => {
                let job = EncodeJob {
                    channel,
                    camera: frame.camera.clone(),
                    capture_ns: frame.capture_ns,
                    width: frame.width,
                    height: frame.height,
                    rgb: rgb.clone(),
                };
                let encoders = self.encoders.as_ref().expect("encoders live until finish");
                if self.block_when_full {
                    encoders.send(job)
                } else {
                    encoders.try_send(job)
                }
            }
        };
        if !accepted {
            self.stats.frames_dropped.fetch_add(1, Ordering::Relaxed);
        }
        Ok(())
    }

    /// The measured state of both arms, and the transforms that place them in 3D.
    pub fn record_state(&mut self, state: &RigState) -> Result<()> {
        self.check()?;
        let t = state.time_ns;
        let mut transforms = self.camera_frames.clone();
        for (side, arm) in state.arms.iter() {
            let message = proto::ArmState {
                timestamp: Some(proto_timestamp(t)),
                arm: side.name().into(),
                x: arm.pose.position[0],
                y: arm.pose.position[1],
                z: arm.pose.position[2],
                yaw: arm.pose.yaw,
                gripper: arm.gripper,
            };
            self.send(self.channels.arm_state(side), t, message.encode_to_vec());
            transforms.push(FrameTransform {
                timestamp: Some(foxglove_timestamp(t)),
                parent_frame_id: "world".into(),
                child_frame_id: format!("{side}_ee"),
                translation: Some(vector(arm.pose.position)),
                rotation: Some(yaw_rotation(arm.pose.yaw)),
            });
        }
        for transform in &mut transforms {
            transform.timestamp = Some(foxglove_timestamp(t));
        }
        self.send(
            self.channels.transforms,
            t,
            FrameTransforms { transforms }.encode_to_vec(),
        );
        Ok(())
    }

    /// The safety-filtered targets sent to both arms at `time_ns`.
    pub fn record_command(&mut self, time_ns: u64, command: &RigCommand) -> Result<()> {
        self.check()?;
        for (side, arm) in command.arms.iter() {
            let message = proto::ArmTarget {
                timestamp: Some(proto_timestamp(time_ns)),
                arm: side.name().into(),
                x: arm.target.position[0],
                y: arm.target.position[1],
                z: arm.target.position[2],
                yaw: arm.target.yaw,
                gripper: arm.gripper,
            };
            self.send(
                self.channels.arm_target(side),
                time_ns,
                message.encode_to_vec(),
            );
        }
        Ok(())
    }

    /// The state and action of a robot crease does not drive, as the numbers its dataset holds
    /// (named by the episode's [`ForeignRobot`]).
    pub fn record_robot_vectors(
        &mut self,
        time_ns: u64,
        state: &[f64],
        action: &[f64],
    ) -> Result<()> {
        self.check()?;
        let message = proto::RobotVectors {
            timestamp: Some(proto_timestamp(time_ns)),
            state: state.to_vec(),
            action: action.to_vec(),
        };
        self.send(
            self.channels.robot_vectors,
            time_ns,
            message.encode_to_vec(),
        );
        Ok(())
    }

    /// Who commanded the rig on the tick at `time_ns`.
    pub fn record_control(&mut self, time_ns: u64, source: ControlSource) -> Result<()> {
        self.check()?;
        let source = match source {
            ControlSource::Operator => proto::ControlSource::Operator,
            ControlSource::Policy => proto::ControlSource::Policy,
            ControlSource::Hold => proto::ControlSource::Hold,
        };
        let message = proto::ControlTick {
            timestamp: Some(proto_timestamp(time_ns)),
            source: source as i32,
        };
        self.send(self.channels.control, time_ns, message.encode_to_vec());
        Ok(())
    }

    /// The operator takes over from the policy. Returns the segment's index.
    pub fn begin_takeover(&mut self, time_ns: u64, start: &TakeoverStart) -> Result<usize> {
        self.check()?;
        if let Some(open) = self.takeovers.last().filter(|s| s.end_ns.is_none()) {
            return Err(RecorderError::Invalid {
                what: "takeover".into(),
                detail: format!("a takeover started at {} ns has not ended", open.start_ns),
            });
        }
        let segment = self.takeovers.len();
        self.takeovers.push(TakeoverSegment {
            start_ns: time_ns,
            end_ns: None,
            start: start.clone(),
            end: None,
        });
        self.send_takeover(
            time_ns,
            proto::takeover_boundary::Kind::Start,
            segment,
            &start.to_string(),
        );
        Ok(segment)
    }

    /// The operator hands control back.
    pub fn end_takeover(&mut self, time_ns: u64, end: &TakeoverEnd) -> Result<()> {
        self.check()?;
        let segment = self.takeovers.len().checked_sub(1);
        let open = segment
            .and_then(|i| self.takeovers.get_mut(i))
            .filter(|s| s.end_ns.is_none());
        let Some(open) = open else {
            return Err(RecorderError::Invalid {
                what: "takeover".into(),
                detail: "end_takeover without a takeover in progress".into(),
            });
        };
        open.end_ns = Some(time_ns);
        open.end = Some(end.clone());
        let segment = segment.expect("an open segment exists");
        self.send_takeover(
            time_ns,
            proto::takeover_boundary::Kind::End,
            segment,
            &end.to_string(),
        );
        Ok(())
    }

    /// Raw teleop input as received: controller poses and buttons.
    pub fn record_teleop_input(
        &mut self,
        time_ns: u64,
        controllers: &[proto::ControllerInput],
    ) -> Result<()> {
        self.check()?;
        let message = proto::TeleopInput {
            timestamp: Some(proto_timestamp(time_ns)),
            controllers: controllers.to_vec(),
        };
        self.send(self.channels.teleop, time_ns, message.encode_to_vec());
        Ok(())
    }

    /// The action chunk a policy predicted at `time_ns`, one action every `step_s`.
    pub fn record_action_chunk(
        &mut self,
        time_ns: u64,
        step_s: f64,
        actions: &[[f32; rig::ACTION_DIM]],
    ) -> Result<()> {
        self.check()?;
        let message = proto::ActionChunk {
            timestamp: Some(proto_timestamp(time_ns)),
            horizon: actions.len() as u32,
            action_dim: rig::ACTION_DIM as u32,
            step_s,
            actions: actions.iter().flatten().copied().collect(),
        };
        self.send(self.channels.action_chunk, time_ns, message.encode_to_vec());
        Ok(())
    }

    /// Garment landmark positions of a simulated episode, in the rig frame.
    pub fn record_landmarks(
        &mut self,
        time_ns: u64,
        landmarks: &[(String, [f64; 3])],
    ) -> Result<()> {
        self.check()?;
        let message = proto::Landmarks {
            timestamp: Some(proto_timestamp(time_ns)),
            landmarks: landmarks
                .iter()
                .map(|(name, p)| proto::Landmark {
                    name: name.clone(),
                    x: p[0],
                    y: p[1],
                    z: p[2],
                })
                .collect(),
        };
        self.send(self.channels.landmarks, time_ns, message.encode_to_vec());
        Ok(())
    }

    /// An event or error, to the episode's `foxglove.Log` channel.
    pub fn log(&mut self, time_ns: u64, level: LogLevel, message: &str) -> Result<()> {
        self.check()?;
        let level = match level {
            LogLevel::Debug => foxglove::schemas::log::Level::Debug,
            LogLevel::Info => foxglove::schemas::log::Level::Info,
            LogLevel::Warning => foxglove::schemas::log::Level::Warning,
            LogLevel::Error => foxglove::schemas::log::Level::Error,
        };
        let log = Log {
            timestamp: Some(foxglove_timestamp(time_ns)),
            level: level as i32,
            message: message.into(),
            name: "crease".into(),
            file: String::new(),
            line: 0,
        };
        self.send(self.channels.log, time_ns, log.encode_to_vec());
        Ok(())
    }

    /// How the episode ended, written as the `crease.outcome` metadata record; its score goes
    /// into the catalog as the number itself.
    pub fn record_outcome(&mut self, outcome: &Outcome) -> Result<()> {
        self.check()?;
        self.score = outcome.score;
        let record = mcap::records::Metadata {
            name: metadata_name::OUTCOME.into(),
            metadata: outcome.to_record(),
        };
        if !self.try_send(Job::Metadata(record)) {
            self.stats.messages_dropped.fetch_add(1, Ordering::Relaxed);
        }
        Ok(())
    }

    /// Drains the queues, writes the summary and index, syncs and closes the file.
    pub fn finish(mut self) -> Result<EpisodeSummary> {
        self.shut_down();
        self.check()?;
        let stats = &self.stats;
        let bounds = *stats.bounds.lock().expect("stats lock");
        let (first_ns, last_ns) = bounds.unwrap_or((0, 0));
        Ok(EpisodeSummary {
            id: self.meta.id.clone(),
            path: self.path.clone(),
            first_ns,
            last_ns,
            messages_written: stats.messages_written.load(Ordering::Relaxed),
            frames_offered: stats.frames_offered.load(Ordering::Relaxed),
            frames_written: stats.frames_written.load(Ordering::Relaxed),
            frames_dropped: stats.frames_dropped.load(Ordering::Relaxed),
            messages_dropped: stats.messages_dropped.load(Ordering::Relaxed),
            bytes_written: stats.bytes_written.load(Ordering::Relaxed),
            max_flush_ms: stats.max_flush_ns.load(Ordering::Relaxed) as f64 * 1e-6,
            takeovers: std::mem::take(&mut self.takeovers),
            score: self.score,
        })
    }

    /// Frames offered, written and dropped so far.
    pub fn frame_counts(&self) -> (u64, u64, u64) {
        let s = &self.stats;
        (
            s.frames_offered.load(Ordering::Relaxed),
            s.frames_written.load(Ordering::Relaxed),
            s.frames_dropped.load(Ordering::Relaxed),
        )
    }

    /// The takeover segments so far.
    pub fn takeovers(&self) -> &[TakeoverSegment] {
        &self.takeovers
    }

    fn shut_down(&mut self) {
        // Encoders first: they feed the writer thread, which ends when every sender is gone.
        drop(self.encoders.take());
        drop(self.jobs.take());
        if let Some(handle) = self.writer.take()
            && handle.join().is_err()
        {
            self.stats.fail("the writer thread panicked".into());
        }
    }

    fn check(&self) -> Result<()> {
        match self.stats.failure.lock().expect("stats lock").as_ref() {
            Some(reason) => Err(RecorderError::RecordingStopped {
                path: self.path.clone(),
                reason: reason.clone(),
            }),
            None => Ok(()),
        }
    }

    fn send(&self, channel: u16, log_time: u64, data: Vec<u8>) {
        if !self.try_send(Job::message(channel, log_time, data)) {
            self.stats.messages_dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    fn try_send(&self, job: Job) -> bool {
        let jobs = self.jobs.as_ref().expect("the queue lives until finish");
        if self.block_when_full {
            return jobs.send(job).is_ok();
        }
        match jobs.try_send(job) {
            Ok(()) => true,
            Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => false,
        }
    }

    fn send_takeover(
        &self,
        time_ns: u64,
        kind: proto::takeover_boundary::Kind,
        segment: usize,
        reason: &str,
    ) {
        let message = proto::TakeoverBoundary {
            timestamp: Some(proto_timestamp(time_ns)),
            kind: kind as i32,
            segment: segment as u32,
            reason: reason.into(),
        };
        self.send(self.channels.takeover, time_ns, message.encode_to_vec());
    }
}

impl Drop for EpisodeWriter {
    /// An episode dropped without `finish` is still closed properly.
    fn drop(&mut self) {
        self.shut_down();
    }
}

/// MCAP channel ids of one episode file.
#[derive(Debug, Clone)]
pub(crate) struct ChannelIds {
    pub cameras: HashMap<String, u16>,
    pub arm_states: [u16; 2],
    pub arm_targets: [u16; 2],
    pub transforms: u16,
    pub control: u16,
    pub takeover: u16,
    pub teleop: u16,
    pub action_chunk: u16,
    pub log: u16,
    pub landmarks: u16,
    pub robot_vectors: u16,
}

impl ChannelIds {
    fn arm_state(&self, side: ArmSide) -> u16 {
        self.arm_states[side.index()]
    }

    fn arm_target(&self, side: ArmSide) -> u16 {
        self.arm_targets[side.index()]
    }

    /// Registers every channel of an episode with `add`, which returns the channel id for a
    /// topic and its schema.
    pub fn register(
        cameras: &[String],
        mut add: impl FnMut(&str, SchemaRecord) -> Result<u16>,
    ) -> Result<ChannelIds> {
        let mut camera_ids = HashMap::new();
        for camera in cameras {
            let id = add(
                &topic::camera(camera),
                SchemaRecord::foxglove::<CompressedImage>(),
            )?;
            camera_ids.insert(camera.clone(), id);
        }
        let mut per_arm = |name: &str, topic: fn(ArmSide) -> String| -> Result<[u16; 2]> {
            Ok([
                add(&topic(ArmSide::Left), SchemaRecord::crease(name))?,
                add(&topic(ArmSide::Right), SchemaRecord::crease(name))?,
            ])
        };
        let arm_states = per_arm("ArmState", topic::arm_state)?;
        let arm_targets = per_arm("ArmTarget", topic::arm_target)?;
        Ok(ChannelIds {
            cameras: camera_ids,
            arm_states,
            arm_targets,
            transforms: add(
                topic::TRANSFORMS,
                SchemaRecord::foxglove::<FrameTransforms>(),
            )?,
            control: add(topic::CONTROL_SOURCE, SchemaRecord::crease("ControlTick"))?,
            takeover: add(topic::TAKEOVER, SchemaRecord::crease("TakeoverBoundary"))?,
            teleop: add(topic::TELEOP_INPUT, SchemaRecord::crease("TeleopInput"))?,
            action_chunk: add(topic::ACTION_CHUNK, SchemaRecord::crease("ActionChunk"))?,
            log: add(topic::LOG, SchemaRecord::foxglove::<Log>())?,
            landmarks: add(topic::LANDMARKS, SchemaRecord::crease("Landmarks"))?,
            robot_vectors: add(topic::ROBOT_VECTORS, SchemaRecord::crease("RobotVectors"))?,
        })
    }
}

/// A `foxglove.CompressedImage` holding a JPEG, encoded.
pub(crate) fn compressed_image(camera: &str, capture_ns: u64, jpeg: Vec<u8>) -> Vec<u8> {
    CompressedImage {
        timestamp: Some(foxglove_timestamp(capture_ns)),
        frame_id: camera.into(),
        data: jpeg.into(),
        format: "jpeg".into(),
    }
    .encode_to_vec()
}

/// Where each camera sits: from the calibration when it says, else the nominal mount (bird's-eye
/// 1 m above the table looking down, wrist cameras at their end effector looking down).
fn camera_transforms(meta: &EpisodeMeta) -> Vec<FrameTransform> {
    // Looking down: the camera's +z (its optical axis) along the world's -z.
    let looking_down = Quaternion {
        x: 1.0,
        y: 0.0,
        z: 0.0,
        w: 0.0,
    };
    meta.rig
        .cameras
        .iter()
        .map(|camera| {
            let (parent, translation) = match camera.mount {
                CameraMount::BirdsEye => ("world".to_string(), [0.0, 0.0, 1.0]),
                CameraMount::Wrist(side) => (format!("{side}_ee"), [0.0, 0.0, 0.0]),
            };
            let calibrated = &meta.calibration["cameras"][&camera.name];
            let numbers = |key: &str| -> Option<Vec<f64>> {
                calibrated[key]
                    .as_array()?
                    .iter()
                    .map(|v| v.as_f64())
                    .collect()
            };
            let parent = calibrated["parent"]
                .as_str()
                .map(str::to_string)
                .unwrap_or(parent);
            let translation = match numbers("translation").as_deref() {
                Some([x, y, z]) => [*x, *y, *z],
                _ => translation,
            };
            let rotation = match numbers("rotation").as_deref() {
                Some([x, y, z, w]) => Quaternion {
                    x: *x,
                    y: *y,
                    z: *z,
                    w: *w,
                },
                _ => looking_down,
            };
            FrameTransform {
                timestamp: None,
                parent_frame_id: parent,
                child_frame_id: camera.name.clone(),
                translation: Some(vector(translation)),
                rotation: Some(rotation),
            }
        })
        .collect()
}

fn vector(p: [f64; 3]) -> Vector3 {
    Vector3 {
        x: p[0],
        y: p[1],
        z: p[2],
    }
}

fn yaw_rotation(yaw: f64) -> Quaternion {
    let half = yaw / 2.0;
    Quaternion {
        x: 0.0,
        y: 0.0,
        z: half.sin(),
        w: half.cos(),
    }
}

#[cfg(test)]
mod tests {
    use std::io::{Cursor, Seek, SeekFrom, Write};
    use std::sync::{Arc, Mutex};

    use super::*;
    use crate::reader::EpisodeReader;
    use crate::testing::{flat_frame, offline, small_meta, write_small_episode};

    #[test]
    fn every_channel_reads_back_with_its_times() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("e.mcap");
        let summary = write_small_episode(&path, 20);
        assert_eq!(summary.frames_offered, 40);
        assert_eq!(summary.messages_dropped, 0);
        assert_eq!(summary.frames_written, 40);
        assert_eq!(summary.frames_dropped, 0);
        assert_eq!((summary.first_ns, summary.last_ns), (0, 1_900_000_000));

        let reader = EpisodeReader::open(&path).unwrap();
        assert_eq!(reader.meta(), &small_meta_with_id(&reader));
        let counts = reader.message_counts();
        assert_eq!(counts["/camera/cam0"], 20);
        assert_eq!(counts["/arm/left/state"], 20);
        assert_eq!(counts["/arm/right/target"], 20);
        assert_eq!(counts["/tf"], 20);
        assert_eq!(counts["/control/source"], 20);
        assert_eq!(counts["/control/takeover"], 2);
        assert_eq!(counts["/sim/landmarks"], 20);
        let takeovers = reader.takeovers();
        assert_eq!(takeovers.len(), 1);
        assert_eq!(
            (takeovers[0].start_ns, takeovers[0].end_ns),
            (300_000_000, Some(600_000_000))
        );
        assert_eq!(
            takeovers[0].end,
            Some(TakeoverEnd::Described("operator done".into()))
        );
        let frame = reader.frame_at("cam0", 550_000_000).unwrap();
        assert_eq!(frame.capture_ns, 500_000_000);
        let image = frame.decode(&path).unwrap();
        assert_eq!((image.width, image.height), (32, 24));
        assert!(
            image.data.iter().all(|&v| v.abs_diff(50) <= 3),
            "JPEG keeps a flat grey"
        );
        assert_eq!(reader.control_sources()[4].1, ControlSource::Operator);
    }

    fn small_meta_with_id(reader: &EpisodeReader) -> EpisodeMeta {
        EpisodeMeta {
            id: reader.meta().id.clone(),
            started_at: reader.meta().started_at,
            ..small_meta()
        }
    }

    #[test]
    fn jpeg_frames_are_stored_as_delivered_and_the_rest_is_recorded() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("e.mcap");
        let mut writer = EpisodeWriter::create(&path, small_meta(), offline()).unwrap();
        let jpeg = b"\xff\xd8 not decoded by the recorder \xff\xd9".to_vec();
        writer
            .record_frame(&rig::CameraFrame {
                camera: "cam1".into(),
                capture_ns: 42,
                width: 32,
                height: 24,
                pixels: FramePixels::Jpeg(jpeg.clone()),
            })
            .unwrap();
        writer
            .record_action_chunk(42, 0.1, &[[0.5; rig::ACTION_DIM]; 16])
            .unwrap();
        writer.log(43, LogLevel::Error, "gripper stalled").unwrap();
        writer
            .record_teleop_input(
                44,
                &[proto::ControllerInput {
                    hand: "right".into(),
                    trigger: 0.7,
                    ..Default::default()
                }],
            )
            .unwrap();
        let unknown = writer.record_frame(&flat_frame("nope", 45, 0)).unwrap_err();
        assert!(unknown.to_string().contains("\"nope\""), "{unknown}");
        writer.finish().unwrap();
        let reader = EpisodeReader::open(&path).unwrap();
        assert_eq!(reader.frames("cam1")[0].jpeg, jpeg);
        assert_eq!(reader.logs(), &[(43, "gripper stalled".to_string())]);
        assert_eq!(reader.message_counts()["/policy/action_chunk"], 1);
        assert_eq!(reader.message_counts()["/teleop/input"], 1);
    }

    #[test]
    fn a_saturated_live_recorder_drops_frames_and_counts_them_instead_of_waiting() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("e.mcap");
        let options = WriterOptions {
            jpeg_workers: 1,
            ..WriterOptions::default()
        };
        let mut writer = EpisodeWriter::create(&path, small_meta(), options).unwrap();
        let frame = rig::CameraFrame::rgb("cam0", 0, 640, 480, vec![90; 640 * 480 * 3]);
        let started = std::time::Instant::now();
        for k in 0..200u64 {
            writer
                .record_frame(&rig::CameraFrame {
                    capture_ns: k,
                    ..frame.clone()
                })
                .unwrap();
        }
        let offering = started.elapsed();
        let summary = writer.finish().unwrap();
        assert_eq!(summary.frames_offered, 200);
        assert!(
            summary.frames_dropped > 0,
            "one encoder cannot keep up with {offering:?} for 200 frames"
        );
        assert_eq!(summary.frames_written + summary.frames_dropped, 200);
        assert_eq!(
            EpisodeReader::open(&path).unwrap().frames("cam0").len() as u64,
            summary.frames_written
        );
    }

    /// A disk with room for `capacity` bytes, then "No space left on device".
    #[derive(Clone)]
    struct SmallDisk {
        bytes: Arc<Mutex<Cursor<Vec<u8>>>>,
        capacity: usize,
    }

    impl Write for SmallDisk {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            let mut bytes = self.bytes.lock().unwrap();
            if bytes.position() as usize + buf.len() > self.capacity {
                return Err(std::io::Error::from_raw_os_error(libc::ENOSPC));
            }
            bytes.write(buf)
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    impl Seek for SmallDisk {
        fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
            self.bytes.lock().unwrap().seek(pos)
        }
    }

    #[test]
    fn a_full_disk_stops_the_recording_with_a_clear_error_and_keeps_what_was_flushed() {
        let disk = SmallDisk {
            bytes: Default::default(),
            capacity: 60_000,
        };
        let path = PathBuf::from("/data/full.mcap");
        let options = WriterOptions {
            flush_interval: Duration::from_millis(1),
            ..WriterOptions::default()
        };
        let mut writer =
            EpisodeWriter::create_on(path.clone(), disk.clone(), small_meta(), options).unwrap();
        let mut stopped = None;
        for tick in 0..10_000u64 {
            let state = crate::bench::synthetic_state(tick * 10_000_000);
            match writer.record_state(&state) {
                Ok(()) => std::thread::sleep(Duration::from_micros(200)),
                Err(e) => {
                    stopped = Some(e);
                    break;
                }
            }
        }
        let error = stopped.expect("the disk fills up").to_string();
        assert!(error.contains("/data/full.mcap"), "{error}");
        assert!(error.contains("No space left on device"), "{error}");
        assert!(writer.finish().is_err());

        // What reached the disk is a readable prefix.
        let dir = tempfile::tempdir().unwrap();
        let copy = dir.path().join("full.mcap");
        std::fs::write(&copy, disk.bytes.lock().unwrap().get_ref()).unwrap();
        let crate::recover::FileCondition::Recovered(salvage) =
            crate::recover::recover_file(&copy).unwrap()
        else {
            panic!("an unfinished file");
        };
        assert!(salvage.messages > 10, "{salvage:?}");
        EpisodeReader::open(&copy).unwrap();
    }
}
