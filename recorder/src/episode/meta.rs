//! What an episode is about: stored as the `crease.episode` metadata record of its file and as
//! its row in the catalog.

use std::collections::BTreeMap;
use std::hash::{BuildHasher, Hasher};
use std::time::SystemTime;

use rig::task::TaskKey;
use serde::{Deserialize, Serialize};

use crate::error::{RecorderError, Result};

/// An episode's id: UTC start time to the millisecond plus a random suffix, so ids sort by time
/// and two recorders never collide (e.g. `20261213T145152123Z-3f9a`).
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct EpisodeId(pub String);

impl EpisodeId {
    /// A fresh id for an episode starting at `at`.
    pub fn new(at: SystemTime) -> Self {
        let random = std::collections::hash_map::RandomState::new()
            .build_hasher()
            .finish();
        EpisodeId::with_suffix(at, random as u16)
    }

    /// The id of an episode starting at `at` with a chosen suffix: the same episode brought in
    /// twice (an import run again) gets the same id.
    pub fn with_suffix(at: SystemTime, suffix: u16) -> Self {
        let stamp: String = humantime::format_rfc3339_millis(at)
            .to_string()
            .chars()
            .filter(|c| !matches!(c, '-' | ':' | '.'))
            .collect();
        EpisodeId(format!("{stamp}-{suffix:04x}"))
    }
}

impl std::fmt::Display for EpisodeId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

/// How an episode came about.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EpisodeSource {
    /// A human (or the simulated expert) demonstrated the task.
    Demonstration,
    /// A policy ran, possibly with takeover segments.
    Rollout,
}

impl EpisodeSource {
    /// `"demonstration"` or `"rollout"`, as stored.
    pub fn name(self) -> &'static str {
        match self {
            EpisodeSource::Demonstration => "demonstration",
            EpisodeSource::Rollout => "rollout",
        }
    }

    /// Parses a stored name.
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "demonstration" => Ok(EpisodeSource::Demonstration),
            "rollout" => Ok(EpisodeSource::Rollout),
            other => Err(RecorderError::Invalid {
                what: "episode source".into(),
                detail: format!("{other:?} is neither demonstration nor rollout"),
            }),
        }
    }
}

impl std::fmt::Display for EpisodeSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Everything known about an episode when it starts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMeta {
    pub id: EpisodeId,
    /// Garment name, e.g. `trousers`: the task's garment.
    pub garment: String,
    /// The task, written `GARMENT/PREFERENCE` (e.g. `trousers/pref_1`), as the simulator keys it.
    pub task: TaskKey,
    /// The preference the episode demonstrates, if known when recording.
    pub preference: Option<String>,
    /// Who operated the rig (or `expert` for the simulated expert).
    pub operator: String,
    pub source: EpisodeSource,
    pub rig: rig::RigDescription,
    /// Camera intrinsics/extrinsics and arm offsets, free-form JSON. `cameras.<name>` may hold
    /// `parent`, `translation` `[x, y, z]` and `rotation` `[x, y, z, w]` to place a camera in 3D.
    pub calibration: serde_json::Value,
    /// Random seed of a simulated episode.
    pub seed: Option<u64>,
    /// Wall-clock start time.
    pub started_at: SystemTime,
    /// Set when the episode is of a robot crease does not drive (an imported dataset's own arm
    /// layout): its state and action are then that robot's numbers, on the `/robot/vectors`
    /// channel, instead of the arms' poses.
    pub foreign_robot: Option<ForeignRobot>,
}

/// A robot crease does not drive: what its recorded numbers are.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ForeignRobot {
    /// The robot's kind as its dataset names it (LeRobot's `robot_type`), e.g. `aloha`.
    pub robot_type: String,
    /// The name of each state value, in order.
    pub state_names: Vec<String>,
    /// The name of each action value, in order.
    pub action_names: Vec<String>,
}

impl EpisodeMeta {
    /// A demonstration starting now, with a fresh id and empty calibration.
    pub fn new(
        task: TaskKey,
        operator: impl Into<String>,
        source: EpisodeSource,
        rig: rig::RigDescription,
    ) -> Self {
        let started_at = SystemTime::now();
        EpisodeMeta {
            id: EpisodeId::new(started_at),
            garment: task.garment.clone(),
            task,
            preference: None,
            operator: operator.into(),
            source,
            rig,
            calibration: serde_json::Value::Object(Default::default()),
            seed: None,
            started_at,
            foreign_robot: None,
        }
    }

    /// The started-at time in RFC 3339, UTC.
    pub fn started_at_rfc3339(&self) -> String {
        rfc3339(self.started_at)
    }

    /// The metadata record's key/value map.
    pub fn to_record(&self) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        m.insert("id".into(), self.id.0.clone());
        m.insert("garment".into(), self.garment.clone());
        m.insert("task".into(), self.task.to_string());
        m.insert(
            "preference".into(),
            self.preference.clone().unwrap_or_default(),
        );
        m.insert("operator".into(), self.operator.clone());
        m.insert("source".into(), self.source.name().into());
        m.insert(
            "rig_description".into(),
            serde_json::to_string(&self.rig).expect("a rig description serialises"),
        );
        m.insert("calibration".into(), self.calibration.to_string());
        m.insert(
            "control_rate_hz".into(),
            self.rig.control_rate_hz.to_string(),
        );
        m.insert("crease_version".into(), env!("CARGO_PKG_VERSION").into());
        m.insert("start_time".into(), self.started_at_rfc3339());
        m.insert(
            "seed".into(),
            self.seed.map(|s| s.to_string()).unwrap_or_default(),
        );
        if let Some(robot) = &self.foreign_robot {
            let json = serde_json::to_string(robot).expect("a robot's names serialise");
            m.insert("foreign_robot".into(), json);
        }
        m
    }

    /// Parses a `crease.episode` metadata record back.
    pub fn from_record(m: &BTreeMap<String, String>) -> Result<Self> {
        let get = |key: &str| {
            m.get(key).cloned().ok_or_else(|| RecorderError::Invalid {
                what: "episode metadata".into(),
                detail: format!("key {key:?} is missing"),
            })
        };
        let invalid = |key: &str, e: &dyn std::fmt::Display| RecorderError::Invalid {
            what: format!("episode metadata {key:?}"),
            detail: e.to_string(),
        };
        let preference = Some(get("preference")?).filter(|p| !p.is_empty());
        let seed = get("seed")?;
        let garment = get("garment")?;
        let task = task_key(&garment, &get("task")?);
        Ok(EpisodeMeta {
            id: EpisodeId(get("id")?),
            garment,
            task,
            preference,
            operator: get("operator")?,
            source: EpisodeSource::parse(&get("source")?)?,
            rig: serde_json::from_str(&get("rig_description")?)
                .map_err(|e| invalid("rig_description", &e))?,
            calibration: serde_json::from_str(&get("calibration")?)
                .map_err(|e| invalid("calibration", &e))?,
            seed: if seed.is_empty() {
                None
            } else {
                Some(seed.parse().map_err(|e| invalid("seed", &e))?)
            },
            started_at: humantime::parse_rfc3339(&get("start_time")?)
                .map_err(|e| invalid("start_time", &e))?,
            // Absent in every episode of crease's own rig.
            foreign_robot: (m
                .get("foreign_robot")
                .map(|json| serde_json::from_str(json)))
            .transpose()
            .map_err(|e| invalid("foreign_robot", &e))?,
        })
    }
}

/// The task an episode's `task` field names. Episodes written before tasks were always keys
/// (`crease recorder bench`'s `bench`) name the garment's task `GARMENT/TASK`, as the catalog's
/// migration 8 does.
pub fn task_key(garment: &str, task: &str) -> TaskKey {
    task.parse()
        .unwrap_or_else(|_| TaskKey::new(garment, task.replace('/', "_")))
}

/// A time as the catalog and the episode files write it: RFC 3339, UTC, to the millisecond.
pub fn rfc3339(time: SystemTime) -> String {
    humantime::format_rfc3339_millis(time).to_string()
}
