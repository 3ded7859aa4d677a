//! Reading episodes back: random access by time for the GUI's scrubber, and time-aligned
//! training samples for the policy.
//!
//! The reader loads an episode's messages once (images stay JPEG until asked for), so lookups by
//! time are binary searches. Observations are chosen causally: the latest camera frame and the
//! latest state at or before a step's time, never one from its future.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use foxglove::schemas::CompressedImage;
use prost::Message as _;
use rig::{ArmCommand, ArmState, EePose, PerArm, RigCommand, RigState, TakeoverEnd, TakeoverStart};

use crate::episode::{ControlSource, EpisodeMeta, TakeoverSegment};
use crate::error::{RecorderError, Result, io_at};
use crate::recover::is_complete;
use crate::schema::{metadata_name, proto, topic};

/// Named garment landmark positions at one instant, rig frame, metres.
pub type Landmarks = Vec<(String, [f64; 3])>;

/// One decoded RGB image, row-major, 3 bytes a pixel.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

/// The numbers a robot crease does not drive recorded at one instant (see
/// [`crate::ForeignRobot`] for their names).
#[derive(Debug, Clone, PartialEq)]
struct RobotVectors {
    time_ns: u64,
    state: Vec<f64>,
    action: Vec<f64>,
}

/// A stored camera frame, still JPEG.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredFrame {
    pub camera: String,
    pub capture_ns: u64,
    pub jpeg: Vec<u8>,
}

impl StoredFrame {
    /// Decodes the JPEG to RGB.
    pub fn decode(&self, path: &Path) -> Result<RgbImage> {
        let mut decoder = jpeg_decoder::Decoder::new(&self.jpeg[..]);
        let data = decoder.decode().map_err(|e| RecorderError::Decode {
            path: path.into(),
            detail: format!(
                "frame of camera {} at {} ns: {e}",
                self.camera, self.capture_ns
            ),
        })?;
        let info = decoder.info().expect("a decoded JPEG has its header");
        Ok(RgbImage {
            width: info.width as u32,
            height: info.height as u32,
            data: to_rgb(data, info.pixel_format),
        })
    }
}

/// An episode opened for reading.
pub struct EpisodeReader {
    path: PathBuf,
    meta: EpisodeMeta,
    outcome: BTreeMap<String, String>,
    recovery: Option<BTreeMap<String, String>>,
    /// Message counts per topic.
    counts: BTreeMap<String, usize>,
    frames: HashMap<String, Vec<StoredFrame>>,
    states: Vec<RigState>,
    commands: Vec<(u64, RigCommand)>,
    controls: Vec<(u64, ControlSource)>,
    takeovers: Vec<TakeoverSegment>,
    landmarks: Vec<(u64, Landmarks)>,
    robot_vectors: Vec<RobotVectors>,
    logs: Vec<(u64, String)>,
    time_range: (u64, u64),
}

impl EpisodeReader {
    /// Opens a complete episode file. An unfinished one is refused with a clear error: recovery
    /// (automatic on opening its dataset) makes it complete first.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        if !path.exists() {
            return Err(RecorderError::MissingFile { path });
        }
        let bytes = std::fs::read(&path).map_err(io_at(&path))?;
        if !is_complete(&bytes) {
            return Err(RecorderError::Unfinished {
                path,
                detail: "it has no footer and summary".into(),
            });
        }
        let summary = mcap::Summary::read(&bytes)
            .map_err(crate::error::mcap_at(&path))?
            .expect("a complete file has a summary");
        let mut records = BTreeMap::new();
        for index in &summary.metadata_indexes {
            let record =
                mcap::read::metadata(&bytes, index).map_err(crate::error::mcap_at(&path))?;
            records.insert(record.name, record.metadata);
        }
        let meta_record =
            records
                .get(metadata_name::EPISODE)
                .ok_or_else(|| RecorderError::Decode {
                    path: path.clone(),
                    detail: format!(
                        "no {} metadata record: not a crease episode",
                        metadata_name::EPISODE
                    ),
                })?;
        let meta = EpisodeMeta::from_record(meta_record).map_err(|e| RecorderError::Decode {
            path: path.clone(),
            detail: e.to_string(),
        })?;
        let mut reader = EpisodeReader {
            path: path.clone(),
            meta,
            outcome: records.remove(metadata_name::OUTCOME).unwrap_or_default(),
            recovery: records.remove(metadata_name::RECOVERY),
            counts: BTreeMap::new(),
            frames: HashMap::new(),
            states: Vec::new(),
            commands: Vec::new(),
            controls: Vec::new(),
            takeovers: Vec::new(),
            landmarks: Vec::new(),
            robot_vectors: Vec::new(),
            logs: Vec::new(),
            time_range: (u64::MAX, 0),
        };
        let mut states: BTreeMap<u64, PerArm<ArmState>> = BTreeMap::new();
        let mut commands: BTreeMap<u64, PerArm<ArmCommand>> = BTreeMap::new();
        let messages = mcap::MessageStream::new(&bytes).map_err(crate::error::mcap_at(&path))?;
        for message in messages {
            let message = message.map_err(crate::error::mcap_at(&path))?;
            reader.add(&message, &mut states, &mut commands)?;
        }
        reader.states = states
            .into_iter()
            .map(|(time_ns, arms)| RigState { time_ns, arms })
            .collect();
        reader.commands = commands
            .into_iter()
            .map(|(t, arms)| (t, RigCommand { arms }))
            .collect();
        for frames in reader.frames.values_mut() {
            frames.sort_by_key(|f| f.capture_ns);
        }
        reader.controls.sort_by_key(|c| c.0);
        reader.landmarks.sort_by_key(|l| l.0);
        reader.robot_vectors.sort_by_key(|v| v.time_ns);
        reader.logs.sort_by_key(|l| l.0);
        if reader.time_range.0 > reader.time_range.1 {
            reader.time_range = (0, 0);
        }
        Ok(reader)
    }

    fn add(
        &mut self,
        message: &mcap::Message,
        states: &mut BTreeMap<u64, PerArm<ArmState>>,
        commands: &mut BTreeMap<u64, PerArm<ArmCommand>>,
    ) -> Result<()> {
        let topic = message.channel.topic.as_str();
        let t = message.log_time;
        *self.counts.entry(topic.to_string()).or_default() += 1;
        self.time_range = (self.time_range.0.min(t), self.time_range.1.max(t));
        let data = &message.data[..];
        let path = self.path.clone();
        let bad = move |e: prost::DecodeError| RecorderError::Decode {
            path: path.clone(),
            detail: format!("message on {topic} at {t} ns: {e}"),
        };
        if let Some(camera) = topic.strip_prefix("/camera/") {
            let image = CompressedImage::decode(data).map_err(bad)?;
            self.frames
                .entry(camera.to_string())
                .or_default()
                .push(StoredFrame {
                    camera: camera.to_string(),
                    capture_ns: t,
                    jpeg: image.data.to_vec(),
                });
        } else if let Some(rest) = topic.strip_prefix("/arm/") {
            let side = if rest.starts_with("left/") {
                rig::ArmSide::Left
            } else {
                rig::ArmSide::Right
            };
            if rest.ends_with("/state") {
                let m = proto::ArmState::decode(data).map_err(bad)?;
                *states.entry(t).or_default().get_mut(side) = ArmState {
                    pose: EePose::new(m.x, m.y, m.z, m.yaw),
                    gripper: m.gripper,
                };
            } else {
                let m = proto::ArmTarget::decode(data).map_err(bad)?;
                *commands.entry(t).or_default().get_mut(side) = ArmCommand {
                    target: EePose::new(m.x, m.y, m.z, m.yaw),
                    gripper: m.gripper,
                };
            }
        } else if topic == topic::CONTROL_SOURCE {
            let m = proto::ControlTick::decode(data).map_err(bad)?;
            let source = match m.source() {
                proto::ControlSource::Operator => ControlSource::Operator,
                proto::ControlSource::Policy => ControlSource::Policy,
                proto::ControlSource::Hold | proto::ControlSource::Unknown => ControlSource::Hold,
            };
            self.controls.push((t, source));
        } else if topic == topic::TAKEOVER {
            let m = proto::TakeoverBoundary::decode(data).map_err(bad)?;
            let index = m.segment as usize;
            if self.takeovers.len() <= index {
                self.takeovers.resize(
                    index + 1,
                    TakeoverSegment {
                        start_ns: t,
                        end_ns: None,
                        start: TakeoverStart::Described(String::new()),
                        end: None,
                    },
                );
            }
            let segment = &mut self.takeovers[index];
            match m.kind() {
                proto::takeover_boundary::Kind::End => {
                    segment.end_ns = Some(t);
                    segment.end = Some(TakeoverEnd::parse(&m.reason));
                }
                _ => {
                    segment.start_ns = t;
                    segment.start = TakeoverStart::parse(&m.reason);
                }
            }
        } else if topic == topic::LANDMARKS {
            let m = proto::Landmarks::decode(data).map_err(bad)?;
            let points = m
                .landmarks
                .into_iter()
                .map(|l| (l.name, [l.x, l.y, l.z]))
                .collect();
            self.landmarks.push((t, points));
        } else if topic == topic::ROBOT_VECTORS {
            let m = proto::RobotVectors::decode(data).map_err(bad)?;
            self.robot_vectors.push(RobotVectors {
                time_ns: t,
                state: m.state,
                action: m.action,
            });
        } else if topic == topic::LOG {
            let m = foxglove::schemas::Log::decode(data).map_err(bad)?;
            self.logs.push((t, m.message));
        }
        Ok(())
    }

    /// The file read.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The `crease.episode` metadata.
    pub fn meta(&self) -> &EpisodeMeta {
        &self.meta
    }

    /// The `crease.outcome` metadata (empty when the episode did not end normally).
    pub fn outcome(&self) -> &BTreeMap<String, String> {
        &self.outcome
    }

    /// The `crease.recovery` note, when the file was salvaged.
    pub fn recovery(&self) -> Option<&BTreeMap<String, String>> {
        self.recovery.as_ref()
    }

    /// Message count per topic.
    pub fn message_counts(&self) -> &BTreeMap<String, usize> {
        &self.counts
    }

    /// Log times of the first and last message.
    pub fn time_range(&self) -> (u64, u64) {
        self.time_range
    }

    /// Seconds from the first to the last message.
    pub fn duration_s(&self) -> f64 {
        (self.time_range.1 - self.time_range.0) as f64 * 1e-9
    }

    /// Cameras that recorded frames, in the rig description's order.
    pub fn cameras(&self) -> Vec<String> {
        self.meta
            .rig
            .cameras
            .iter()
            .map(|c| c.name.clone())
            .filter(|c| self.frames.contains_key(c))
            .collect()
    }

    /// Every frame of one camera, by capture time.
    pub fn frames(&self, camera: &str) -> &[StoredFrame] {
        self.frames.get(camera).map(Vec::as_slice).unwrap_or(&[])
    }

    /// The latest frame of `camera` captured at or before `time_ns`.
    pub fn frame_at(&self, camera: &str, time_ns: u64) -> Option<&StoredFrame> {
        latest(self.frames(camera), time_ns, |f| f.capture_ns)
    }

    /// Every measured state, by time.
    pub fn states(&self) -> &[RigState] {
        &self.states
    }

    /// The latest state measured at or before `time_ns`.
    pub fn state_at(&self, time_ns: u64) -> Option<&RigState> {
        latest(&self.states, time_ns, |s| s.time_ns)
    }

    /// Every commanded target, by time.
    pub fn commands(&self) -> &[(u64, RigCommand)] {
        &self.commands
    }

    /// The latest command issued at or before `time_ns`.
    pub fn command_at(&self, time_ns: u64) -> Option<&RigCommand> {
        latest(&self.commands, time_ns, |c| c.0).map(|c| &c.1)
    }

    /// Who commanded the rig on each tick.
    pub fn control_sources(&self) -> &[(u64, ControlSource)] {
        &self.controls
    }

    /// Who had control at `time_ns`: the latest tick's source at or before it.
    pub fn control_at(&self, time_ns: u64) -> Option<ControlSource> {
        latest(&self.controls, time_ns, |c| c.0).map(|c| c.1)
    }

    /// Takeover segments, in order.
    pub fn takeovers(&self) -> &[TakeoverSegment] {
        &self.takeovers
    }

    /// Landmark positions of a simulated episode, by time.
    pub fn landmarks(&self) -> &[(u64, Landmarks)] {
        &self.landmarks
    }

    /// Log messages, by time.
    pub fn logs(&self) -> &[(u64, String)] {
        &self.logs
    }

    /// The state and the action as numbers, by time: per arm x, y, z, yaw and gripper (left
    /// first) on crease's rig; the recorded vectors of a robot crease does not drive.
    fn vector_tracks(&self) -> (Track, Track) {
        let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
        if self.meta.foreign_robot.is_some() {
            let vectors = self.robot_vectors.iter();
            return (
                vectors
                    .clone()
                    .map(|v| (v.time_ns, f32s(&v.state)))
                    .collect(),
                vectors.map(|v| (v.time_ns, f32s(&v.action))).collect(),
            );
        }
        (
            (self.states.iter())
                .map(|s| (s.time_ns, f32s(&s.to_vector())))
                .collect(),
            (self.commands.iter())
                .map(|(t, c)| (*t, f32s(&c.to_vector())))
                .collect(),
        )
    }

    /// Steps at `policy_rate_hz` for training, over the whole episode or one `segment`
    /// (`(start_ns, end_ns)`, e.g. a takeover). Each step holds the latest frame per camera
    /// (decoded), the latest state and landmarks at or before its time, and the command issued at
    /// or before it as its action. `context_steps` steps before the segment's start are included
    /// for the observation window (flagged `context`); they never start a sample.
    pub fn training_steps(
        &self,
        policy_rate_hz: f64,
        segment: Option<(u64, u64)>,
        context_steps: usize,
    ) -> Result<TrainingEpisode> {
        if !(policy_rate_hz > 0.0 && policy_rate_hz.is_finite()) {
            return Err(RecorderError::Invalid {
                what: "policy rate".into(),
                detail: format!("{policy_rate_hz} Hz is not a positive rate"),
            });
        }
        let period = (1e9 / policy_rate_hz).round() as u64;
        let cameras = self.cameras();
        let (states, actions) = self.vector_tracks();
        // The first time at which every camera has a frame and a state and a command exist.
        let ready = cameras
            .iter()
            .filter_map(|c| self.frames(c).first().map(|f| f.capture_ns))
            .chain(states.first().map(|s| s.0))
            .chain(actions.first().map(|c| c.0))
            .max();
        let (Some(ready), Some(last_command)) = (ready, actions.last().map(|c| c.0)) else {
            return Ok(TrainingEpisode {
                cameras,
                landmark_names: Vec::new(),
                steps: Vec::new(),
            });
        };
        let (start, end) = match segment {
            Some((t0, t1)) => (t0.max(ready), t1.min(last_command)),
            None => (ready, last_command),
        };
        let mut times = Vec::new();
        let mut t = start;
        for _ in 0..context_steps {
            match t.checked_sub(period) {
                Some(earlier) if earlier >= ready => t = earlier,
                _ => break,
            }
        }
        while t <= end {
            times.push(t);
            t += period;
        }
        let landmark_names = self
            .landmarks
            .first()
            .map(|(_, l)| l.iter().map(|(n, _)| n.clone()).collect())
            .unwrap_or_default();
        let mut steps = Vec::with_capacity(times.len());
        for time_ns in times {
            let at = |track: &Track| {
                let latest = latest(track, time_ns, |v| v.0);
                latest
                    .expect("a state and a command exist from `ready` on")
                    .1
                    .clone()
            };
            let images = cameras
                .iter()
                .map(|c| {
                    self.frame_at(c, time_ns)
                        .expect("a frame exists from `ready` on")
                        .decode(&self.path)
                })
                .collect::<Result<Vec<_>>>()?;
            let landmarks = latest(&self.landmarks, time_ns, |l| l.0)
                .map(|(_, points)| points.iter().map(|(_, p)| p.map(|v| v as f32)).collect());
            steps.push(TrainingStep {
                time_ns,
                context: time_ns < start,
                state: at(&states),
                action: at(&actions),
                images,
                landmarks,
            });
        }
        Ok(TrainingEpisode {
            cameras,
            landmark_names,
            steps,
        })
    }
}

/// An episode (or a segment of one) resampled to the policy rate.
#[derive(Debug, Clone)]
pub struct TrainingEpisode {
    /// Camera names, in the order of every step's `images`.
    pub cameras: Vec<String>,
    /// Landmark names, in the order of every step's `landmarks`.
    pub landmark_names: Vec<String>,
    pub steps: Vec<TrainingStep>,
}

/// One policy step.
#[derive(Debug, Clone)]
pub struct TrainingStep {
    pub time_ns: u64,
    /// Observation context before the chosen segment: never the start of a sample.
    pub context: bool,
    /// Measured state: per arm x, y, z, yaw, gripper, left first (`rig::ACTION_DIM` numbers);
    /// a robot crease does not drive: its own recorded state.
    pub state: Vec<f32>,
    /// Commanded target at this step, in the state's layout.
    pub action: Vec<f32>,
    /// One decoded image per camera.
    pub images: Vec<RgbImage>,
    /// Garment landmarks, when the episode recorded them.
    pub landmarks: Option<Vec<[f32; 3]>>,
}

/// One training sample: an observation window and the actions that follow it.
#[derive(Debug)]
pub struct TrainingSample<'a> {
    /// The last `n_obs_steps` steps up to the sample's step, oldest first; the first step is
    /// repeated where the episode starts later.
    pub observations: Vec<&'a TrainingStep>,
    /// `horizon` actions from the sample's step on; the last action is repeated past the end.
    pub actions: Vec<&'a [f32]>,
}

impl TrainingEpisode {
    /// Indices of the steps that may start a sample (all but context steps).
    pub fn sample_indices(&self) -> std::ops::Range<usize> {
        let first = self.steps.iter().take_while(|s| s.context).count();
        first..self.steps.len()
    }

    /// The sample at step `index`: `n_obs_steps` observations ending there and `horizon`
    /// actions starting there.
    pub fn sample(&self, index: usize, n_obs_steps: usize, horizon: usize) -> TrainingSample<'_> {
        let last = self.steps.len() - 1;
        let observations = (0..n_obs_steps)
            .map(|k| &self.steps[(index + k + 1).saturating_sub(n_obs_steps)])
            .collect();
        let actions = (0..horizon)
            .map(|k| self.steps[(index + k).min(last)].action.as_slice())
            .collect();
        TrainingSample {
            observations,
            actions,
        }
    }
}

/// Numbers by time, in time order.
type Track = Vec<(u64, Vec<f32>)>;

/// The last item whose time is at or before `time_ns`.
fn latest<T>(items: &[T], time_ns: u64, time: impl Fn(&T) -> u64) -> Option<&T> {
    let after = items.partition_point(|item| time(item) <= time_ns);
    after.checked_sub(1).map(|i| &items[i])
}

fn to_rgb(data: Vec<u8>, format: jpeg_decoder::PixelFormat) -> Vec<u8> {
    match format {
        jpeg_decoder::PixelFormat::L8 => data.iter().flat_map(|&v| [v, v, v]).collect(),
        jpeg_decoder::PixelFormat::L16 => data.chunks(2).flat_map(|v| [v[0], v[0], v[0]]).collect(),
        jpeg_decoder::PixelFormat::CMYK32 => data
            .chunks(4)
            .flat_map(|p| {
                let k = 255 - p[3] as u32;
                [0, 1, 2].map(|i| ((255 - p[i] as u32) * k / 255) as u8)
            })
            .collect(),
        jpeg_decoder::PixelFormat::RGB24 => data,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ForeignRobot;
    use crate::episode::EpisodeWriter;
    use crate::testing::{flat_frame, offline, small_meta, write_small_episode};

    #[test]
    fn training_steps_align_observations_causally_and_pad_the_ends() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("e.mcap");
        write_small_episode(&path, 20);
        let reader = EpisodeReader::open(&path).unwrap();
        let episode = reader.training_steps(10.0, None, 0).unwrap();
        assert_eq!(episode.cameras, vec!["cam0", "cam1"]);
        assert_eq!(episode.landmark_names, vec!["waist"]);
        assert_eq!(episode.steps.len(), 20);
        let step = &episode.steps[5];
        assert_eq!(step.time_ns, 500_000_000);
        assert_eq!(
            step.state,
            crate::bench::synthetic_state(500_000_000)
                .to_vector()
                .map(|v| v as f32)
        );
        assert!(step.images[0].data.iter().all(|&v| v.abs_diff(50) <= 3));
        assert_eq!(step.landmarks.as_ref().unwrap()[0][2], 0.05);

        let sample = episode.sample(1, 3, 4);
        let times: Vec<_> = sample.observations.iter().map(|s| s.time_ns).collect();
        assert_eq!(
            times,
            vec![0, 0, 100_000_000],
            "the first step is repeated before the start"
        );
        let tail = episode.sample(18, 2, 4);
        assert_eq!(
            tail.actions[3], episode.steps[19].action,
            "the last action is repeated past the end"
        );

        // 5 Hz: every other tick, and observations never from the future.
        let slow = reader.training_steps(5.0, None, 0).unwrap();
        assert_eq!(slow.steps.len(), 10);
        assert_eq!(slow.steps[3].time_ns, 600_000_000);
    }

    #[test]
    fn a_takeover_segment_is_a_demonstration_with_its_context() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("e.mcap");
        write_small_episode(&path, 20);
        let reader = EpisodeReader::open(&path).unwrap();
        let takeover = &reader.takeovers()[0];
        let segment = (takeover.start_ns, takeover.end_ns.unwrap());
        let episode = reader.training_steps(10.0, Some(segment), 2).unwrap();
        let times: Vec<_> = episode
            .steps
            .iter()
            .map(|s| s.time_ns / 100_000_000)
            .collect();
        assert_eq!(times, vec![1, 2, 3, 4, 5, 6]);
        assert_eq!(episode.sample_indices(), 2..6);
        assert!(reader.training_steps(0.0, None, 0).is_err());
    }

    #[test]
    fn scrubbing_finds_the_latest_message_at_or_before_a_time() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("e.mcap");
        write_small_episode(&path, 5);
        let reader = EpisodeReader::open(&path).unwrap();
        assert!(reader.state_at(0).is_some());
        assert_eq!(reader.state_at(399_999_999).unwrap().time_ns, 300_000_000);
        assert_eq!(
            reader.frame_at("cam1", u64::MAX).unwrap().capture_ns,
            400_000_000
        );
        assert!(reader.command_at(0).is_some());
        assert_eq!(reader.time_range(), (0, 400_000_000));
    }

    #[test]
    fn a_foreign_robots_numbers_are_its_training_state_and_action() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("aloha.mcap");
        let names = |prefix: &str| (0..14).map(|i| format!("{prefix}{i}")).collect::<Vec<_>>();
        let robot = ForeignRobot {
            robot_type: "aloha".into(),
            state_names: names("joint_"),
            action_names: names("target_"),
        };
        let mut meta = small_meta();
        meta.foreign_robot = Some(robot.clone());
        let mut writer = EpisodeWriter::create(&path, meta, offline()).unwrap();
        for tick in 0..5u64 {
            let t = tick * 100_000_000;
            let state: Vec<f64> = (0..14).map(|i| (tick * 100 + i) as f64).collect();
            let action: Vec<f64> = state.iter().map(|v| -v).collect();
            writer.record_robot_vectors(t, &state, &action).unwrap();
            for camera in ["cam0", "cam1"] {
                writer.record_frame(&flat_frame(camera, t, 90)).unwrap();
            }
        }
        writer.finish().unwrap();

        let reader = EpisodeReader::open(&path).unwrap();
        assert_eq!(reader.meta().foreign_robot, Some(robot));
        assert!(reader.states().is_empty(), "no arm poses");
        let episode = reader.training_steps(10.0, None, 0).unwrap();
        assert_eq!(episode.steps.len(), 5);
        let step = &episode.steps[3];
        let wanted: Vec<f32> = (300..314).map(|v| v as f32).collect();
        assert_eq!(step.state, wanted);
        assert_eq!(step.action, wanted.iter().map(|v| -v).collect::<Vec<_>>());
    }
}
