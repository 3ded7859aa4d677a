//! One LeRobot episode as a crease episode: its metadata (from the `crease/` columns, else the
//! request's task), its frames written through crease's recorder, and its label in the catalog.

use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use recorder::{
    ControlSource, Dataset, EpisodeId, EpisodeMeta, EpisodeSource, EpisodeWriter, LabelOutcome,
    Preference, RgbImage, WriterOptions,
};
use rig::task::TaskKey;
use rig::{
    ArmDescription, ArmSide, CameraDescription, CameraFrame, CameraMount, MotionLimits, PerArm,
    RigCommand, RigDescription, RigState, TakeoverEnd, TakeoverStart, WorkspaceBox,
};

use crate::info::DatasetInfo;
use crate::mapping::Layout;
use crate::tables::{EpisodeEntry, EpisodeRows};
use crate::{Result, invalid};

/// Who the catalog says labelled and recorded what an import brought in.
const IMPORTER: &str = "lerobot-import";

/// Where the source episodes come from: an episode without a crease id gets the same id, and
/// so is skipped, each time the same folder is imported.
pub struct Provenance {
    root: PathBuf,
    /// When `meta/info.json` was written: the imported episodes' start times count from it.
    written_at: SystemTime,
    /// FNV-1a of `meta/info.json`.
    fingerprint: u64,
}

impl Provenance {
    pub fn of(root: &Path, info: &DatasetInfo) -> Result<Provenance> {
        let bytes = std::fs::read(&info.path).map_err(crate::io_at(&info.path))?;
        let written_at = (std::fs::metadata(&info.path).and_then(|m| m.modified()))
            .map_err(crate::io_at(&info.path))?;
        let fingerprint = bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |hash, &byte| {
            (hash ^ byte as u64).wrapping_mul(0x0100_0000_01b3)
        });
        Ok(Provenance {
            root: root.to_path_buf(),
            written_at,
            fingerprint,
        })
    }

    /// Episode `index`'s start (a millisecond per index after the folder was written, so ids
    /// sort in episode order) and id.
    fn episode(&self, index: i64) -> (SystemTime, String) {
        let at = self.written_at + Duration::from_millis(index.max(0) as u64);
        let suffix = (self.fingerprint ^ (index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)) as u16;
        (at, EpisodeId::with_suffix(at, suffix).0)
    }
}

/// What is known of a source episode before its frames are read.
#[derive(Debug, Clone)]
pub struct SourceEpisode {
    pub index: i64,
    /// Its crease id when a crease export carried one, else one made from where it comes from.
    pub id: String,
    pub task: TaskKey,
    /// The LeRobot task string: the description of the label's preference in a crease export.
    pub description: Option<String>,
    pub source: Option<EpisodeSource>,
    pub operator: Option<String>,
    pub started_at: SystemTime,
    pub seed: Option<u64>,
    pub label: Option<SourceLabel>,
}

/// A label a crease export carried.
#[derive(Debug, Clone)]
pub struct SourceLabel {
    pub preference: String,
    pub outcome: LabelOutcome,
    pub lose_from_ns: Option<u64>,
}

/// What writing an episode did.
pub struct Written {
    pub id: String,
    pub labels: usize,
}

impl SourceEpisode {
    /// The episode's metadata; `task` stands in where the dataset names none of crease's.
    pub fn of(
        entry: &EpisodeEntry,
        task: Option<&TaskKey>,
        provenance: &Provenance,
    ) -> Result<SourceEpisode> {
        let episodes = provenance.root.join("meta").join("episodes");
        let at = |detail: String| invalid(&episodes, detail);
        let crease = &entry.crease;
        let task = match (&crease.task, task) {
            (Some(text), _) => text.parse::<TaskKey>().map_err(|_| {
                at(format!(
                    "episode {}: crease/task {text:?} is not GARMENT/PREFERENCE",
                    entry.index
                ))
            })?,
            (None, Some(task)) => task.clone(),
            (None, None) => {
                return Err(at(format!(
                    "episode {} names no crease task (the dataset is not a crease export): \
                     give the task of its episodes with --task GARMENT/PREFERENCE",
                    entry.index
                )));
            }
        };
        let source = (crease.source.as_deref())
            .map(|name| EpisodeSource::parse(name).map_err(|e| at(e.to_string())))
            .transpose()?;
        let started_at = (crease.started_at.as_deref())
            .map(|text| {
                humantime::parse_rfc3339(text).map_err(|e| {
                    at(format!(
                        "episode {}: crease/started_at {text:?}: {e}",
                        entry.index
                    ))
                })
            })
            .transpose()?;
        let (imported_at, imported_id) = provenance.episode(entry.index);
        let outcome = match crease.label.as_deref() {
            None => None,
            Some("win") => Some(LabelOutcome::Win),
            Some("lose") => Some(LabelOutcome::Lose),
            Some(other) => {
                return Err(at(format!(
                    "episode {}: crease/label {other:?} is neither win nor lose",
                    entry.index
                )));
            }
        };
        let label = outcome.map(|outcome| SourceLabel {
            preference: (crease.preference.clone()).unwrap_or_else(|| task.preference.clone()),
            outcome,
            lose_from_ns: crease.lose_from_ns.map(|ns| ns.max(0) as u64),
        });
        Ok(SourceEpisode {
            index: entry.index,
            id: crease.id.clone().unwrap_or(imported_id),
            task,
            description: entry.task.clone(),
            source,
            operator: crease.operator.clone(),
            started_at: started_at.unwrap_or(imported_at),
            seed: crease.seed.map(|s| s as u64),
            label,
        })
    }
}

/// Records the episode into `dataset` (frame k at k / fps) and labels it.
pub fn write(
    dataset: &mut Dataset,
    episode: &SourceEpisode,
    layout: &Layout,
    rows: &EpisodeRows,
    images: Vec<Vec<RgbImage>>,
    info: &DatasetInfo,
) -> Result<Written> {
    let meta = meta(episode, layout, rows, info);
    let is_rollout = meta.source == EpisodeSource::Rollout;
    let options = WriterOptions {
        block_when_full: true,
        ..WriterOptions::default()
    };
    let mut writer = dataset.begin_episode(meta, options)?;
    let period_ns = 1_000_000_000 / info.fps as u64;
    let mut taken_over = false;
    for k in 0..rows.len() {
        let t = k as u64 * period_ns;
        let person = rows.intervention.as_ref().is_none_or(|flags| flags[k]);
        if is_rollout {
            control(&mut writer, t, taken_over, person)?;
            taken_over = person;
        }
        record_frame(&mut writer, t, k, (layout, rows, &images))?;
    }
    if taken_over {
        writer.end_takeover(rows.len() as u64 * period_ns, &TakeoverEnd::EpisodeEnded)?;
    }
    let id = dataset.finish_episode(writer)?.id.0;
    let labels = label(dataset, episode, &id)?;
    Ok(Written { id, labels })
}

/// Who had control at `t`, and a takeover segment's start or end where that changed.
fn control(writer: &mut EpisodeWriter, t: u64, taken_over: bool, person: bool) -> Result<()> {
    match (taken_over, person) {
        (false, true) => {
            writer.begin_takeover(t, &TakeoverStart::Described(IMPORTED_TAKEOVER.into()))?;
        }
        (true, false) => writer.end_takeover(t, &TakeoverEnd::Described(HANDED_BACK.into()))?,
        _ => {}
    }
    let source = match person {
        true => ControlSource::Operator,
        false => ControlSource::Policy,
    };
    Ok(writer.record_control(t, source)?)
}

/// Frame `k` at `t`: the state, the action as the command (another robot's: both as its own
/// numbers), each camera's image, the landmarks.
fn record_frame(
    writer: &mut EpisodeWriter,
    t: u64,
    k: usize,
    (layout, rows, images): (&Layout, &EpisodeRows, &[Vec<RgbImage>]),
) -> Result<()> {
    match layout.foreign_robot {
        Some(_) => writer.record_robot_vectors(t, &rows.states[k], &rows.actions[k])?,
        None => {
            writer.record_state(&state(t, &arm_vector(&rows.states[k])))?;
            writer.record_command(t, &RigCommand::from_vector(&arm_vector(&rows.actions[k])))?;
        }
    }
    for (camera, frames) in layout.cameras.iter().zip(images) {
        let image = &frames[k];
        let pixels = image.data.clone();
        writer.record_frame(&CameraFrame::rgb(
            &camera.name,
            t,
            image.width,
            image.height,
            pixels,
        ))?;
    }
    if let (Some(all), Some(environment)) = (&rows.landmarks, &layout.environment) {
        let named: Vec<(String, [f64; 3])> = (environment.landmarks.iter().cloned())
            .zip(all[k].iter().copied())
            .collect();
        writer.record_landmarks(t, &named)?;
    }
    Ok(())
}

/// How an imported takeover's start and end read in the episode and the catalog.
const IMPORTED_TAKEOVER: &str = "intervention in the imported LeRobot dataset";
const HANDED_BACK: &str = "intervention ended in the imported LeRobot dataset";

fn meta(
    episode: &SourceEpisode,
    layout: &Layout,
    rows: &EpisodeRows,
    info: &DatasetInfo,
) -> EpisodeMeta {
    // Without a recorded source: a person throughout is a demonstration.
    let source = episode.source.unwrap_or_else(|| {
        match rows
            .intervention
            .as_ref()
            .is_none_or(|flags| flags.iter().all(|&f| f))
        {
            true => EpisodeSource::Demonstration,
            false => EpisodeSource::Rollout,
        }
    });
    let operator = episode.operator.clone().unwrap_or_else(|| IMPORTER.into());
    let mut meta = EpisodeMeta::new(
        episode.task.clone(),
        operator,
        source,
        rig(layout, rows, info),
    );
    meta.started_at = episode.started_at;
    meta.foreign_robot = layout.foreign_robot.clone();
    meta.id = EpisodeId(episode.id.clone());
    meta.preference = Some(episode.task.preference.clone());
    meta.seed = episode.seed;
    meta.calibration = serde_json::json!({
        "imported_from": {"format": "lerobot", "episode_index": episode.index,
                          "robot_type": info.robot_type},
    });
    meta
}

/// The rig as far as the data shows it: its cameras, and arms whose workspace and limits are
/// the range and the fastest motion the recording covers (LeRobot records neither); another
/// robot's arms, which crease cannot know, as empty boxes that allow no motion.
fn rig(layout: &Layout, rows: &EpisodeRows, info: &DatasetInfo) -> RigDescription {
    let arm = |side: ArmSide| {
        let (workspace, limits) = match layout.foreign_robot {
            Some(_) => (
                WorkspaceBox {
                    min: [0.0; 3],
                    max: [0.0; 3],
                },
                still(),
            ),
            None => (covered(rows, side), fastest(rows, side, info.fps as f64)),
        };
        ArmDescription {
            model: info.robot_type.clone().unwrap_or_else(|| "imported".into()),
            base: [0.0; 3],
            workspace,
            limits,
        }
    };
    let cameras = (layout.cameras.iter())
        .map(|camera| CameraDescription {
            name: camera.name.clone(),
            width: camera.width,
            height: camera.height,
            fps: info.fps as f64,
            mount: mount(&camera.name),
        })
        .collect();
    RigDescription {
        name: format!(
            "imported from LeRobot ({})",
            info.robot_type.as_deref().unwrap_or("robot type not given")
        ),
        arms: PerArm {
            left: arm(ArmSide::Left),
            right: arm(ArmSide::Right),
        },
        cameras,
        control_rate_hz: info.fps as f64,
    }
}

/// The box around every state and action position of one arm.
fn covered(rows: &EpisodeRows, side: ArmSide) -> WorkspaceBox {
    let o = side.index() * 5;
    let mut workspace = WorkspaceBox {
        min: [f64::MAX; 3],
        max: [f64::MIN; 3],
    };
    for vector in rows.states.iter().chain(&rows.actions) {
        for axis in 0..3 {
            workspace.min[axis] = workspace.min[axis].min(vector[o + axis]);
            workspace.max[axis] = workspace.max[axis].max(vector[o + axis]);
        }
    }
    workspace
}

/// The largest speed, yaw rate and gripper rate between the states of consecutive frames; the
/// acceleration from consecutive speeds.
fn fastest(rows: &EpisodeRows, side: ArmSide, fps: f64) -> MotionLimits {
    let o = side.index() * 5;
    let mut limits = still();
    let mut last_speed = None;
    for pair in rows.states.windows(2) {
        let (a, b) = (&pair[0], &pair[1]);
        let distance = (0..3)
            .map(|i| (b[o + i] - a[o + i]).powi(2))
            .sum::<f64>()
            .sqrt();
        let speed = distance * fps;
        limits.max_speed = limits.max_speed.max(speed);
        if let Some(last) = last_speed {
            let acceleration: f64 = (speed - last) * fps;
            limits.max_acceleration = limits.max_acceleration.max(acceleration.abs());
        }
        last_speed = Some(speed);
        limits.max_yaw_rate = limits.max_yaw_rate.max((b[o + 3] - a[o + 3]).abs() * fps);
        limits.max_gripper_rate = limits
            .max_gripper_rate
            .max((b[o + 4] - a[o + 4]).abs() * fps);
    }
    limits
}

/// Limits that allow no motion at all.
fn still() -> MotionLimits {
    MotionLimits {
        max_speed: 0.0,
        max_acceleration: 0.0,
        max_yaw_rate: 0.0,
        max_gripper_rate: 0.0,
    }
}

/// `left_wrist` and `right_wrist` are on the arms, as on crease's rig; anything else above.
fn mount(camera: &str) -> CameraMount {
    match camera {
        name if name.contains("wrist") && name.contains("left") => {
            CameraMount::Wrist(ArmSide::Left)
        }
        name if name.contains("wrist") && name.contains("right") => {
            CameraMount::Wrist(ArmSide::Right)
        }
        _ => CameraMount::BirdsEye,
    }
}

/// A row of crease's arms (the layout's check made it `rig::ACTION_DIM` wide).
fn arm_vector(values: &[f64]) -> [f64; rig::ACTION_DIM] {
    values
        .try_into()
        .expect("crease's arms' rows are checked for width")
}

fn state(time_ns: u64, vector: &[f64; rig::ACTION_DIM]) -> RigState {
    let command = RigCommand::from_vector(vector);
    RigState {
        time_ns,
        arms: command.arms.map(|_, arm| rig::ArmState {
            pose: arm.target,
            gripper: arm.gripper,
        }),
    }
}

/// Writes the episode's label, registering its preference (described by the LeRobot task)
/// when the garment lacks it. Returns the labels written.
fn label(dataset: &Dataset, episode: &SourceEpisode, id: &str) -> Result<usize> {
    let catalog = dataset.catalog();
    let garment = &episode.task.garment;
    let known = catalog.preferences(garment)?;
    // A crease export's task string describes the label's preference, else the episode's own.
    let named = episode
        .label
        .as_ref()
        .map_or(&episode.task.preference, |l| &l.preference);
    for name in [&episode.task.preference, named] {
        if !known.iter().any(|p| &p.name == name) {
            catalog.upsert_preference(&Preference {
                garment: garment.clone(),
                name: name.clone(),
                description: match name == named {
                    true => episode.description.clone().unwrap_or_else(|| name.clone()),
                    false => name.clone(),
                },
            })?;
        }
    }
    let Some(label) = &episode.label else {
        return Ok(0);
    };
    match (label.outcome, label.lose_from_ns) {
        (LabelOutcome::Lose, Some(from_ns)) => {
            catalog.label_lose_from(id, &label.preference, from_ns, IMPORTER)?
        }
        (outcome, _) => catalog.label(id, &label.preference, outcome, IMPORTER)?,
    };
    Ok(1)
}
