//! Which LeRobot features are crease's cameras, state, action, landmarks and intervention flag:
//! crease's own names by default, or a TOML file's.
//!
//! State and action named as crease's (per arm x, y, z, yaw, gripper, left first: `left_x`,
//! ...) are crease's arms; any other are a robot crease does not drive, imported as its own
//! numbers for labelling and training.
//!
//! ```toml
//! state = "observation.state"        # crease's arms, or another robot's own numbers
//! action = "action"
//! environment = "observation.environment_state"   # landmarks, named NAME_x, NAME_y, NAME_z
//! intervention = "intervention"      # bool, or a float 0/1 (HIL-SERL's is_intervention)
//! [cameras]                          # crease camera name = video feature
//! birdseye = "observation.images.top"
//! ```

use std::collections::BTreeMap;
use std::path::Path;

use serde::Deserialize;

use recorder::ForeignRobot;

use crate::info::{DatasetInfo, Feature};
use crate::{ImportError, Result};

/// A mapping file; every field may be left out.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Mapping {
    pub state: Option<String>,
    pub action: Option<String>,
    pub environment: Option<String>,
    pub intervention: Option<String>,
    /// Crease camera name to video feature; empty: every video, named after its key.
    #[serde(default)]
    pub cameras: BTreeMap<String, String>,
}

/// A mapping checked against a dataset's features.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    pub state: String,
    pub action: String,
    pub environment: Option<Environment>,
    pub intervention: Option<Intervention>,
    pub cameras: Vec<CameraFeature>,
    /// `None`: the state and action are crease's arms; else another robot's numbers.
    pub foreign_robot: Option<ForeignRobot>,
}

/// The landmarks' feature and the landmark names its x, y, z triples belong to.
#[derive(Debug, Clone, PartialEq)]
pub struct Environment {
    pub key: String,
    pub landmarks: Vec<String>,
}

/// The feature that says a person had control.
#[derive(Debug, Clone, PartialEq)]
pub struct Intervention {
    pub key: String,
    /// `true`: a bool column; `false`: a number, nonzero meaning a person.
    pub is_bool: bool,
}

/// A video feature as one of crease's cameras.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraFeature {
    pub name: String,
    pub key: String,
    pub width: u32,
    pub height: u32,
}

const CREASE_ENVIRONMENT: &str = "observation.environment_state";
const INTERVENTION_KEYS: [&str; 2] = ["intervention", "complementary_info.is_intervention"];

impl Mapping {
    /// Reads a mapping file.
    pub fn read(path: &Path) -> Result<Mapping> {
        let text = std::fs::read_to_string(path).map_err(crate::io_at(path))?;
        toml::from_str(&text).map_err(|e| ImportError::Mapping(format!("{}: {e}", path.display())))
    }

    /// Checks every named feature against the dataset: present, of the right kind and width.
    pub fn resolve(&self, info: &DatasetInfo) -> Result<Layout> {
        let vector =
            |key: &Option<String>, default: &str, role: &str| -> Result<(String, Vec<String>)> {
                let key = key.clone().unwrap_or_else(|| default.to_string());
                let names = value_names(info.feature(&key, role)?, &key, role)?;
                Ok((key, names))
            };
        let (state, state_names) = vector(&self.state, "observation.state", "the state")?;
        let (action, action_names) = vector(&self.action, "action", "the action")?;
        let arms = [&state_names, &action_names]
            .iter()
            .all(|names| is_crease_arms(names));
        Ok(Layout {
            state,
            action,
            environment: self.environment(info)?,
            intervention: self.intervention(info)?,
            cameras: self.cameras(info)?,
            foreign_robot: (!arms).then(|| ForeignRobot {
                robot_type: info.robot_type.clone().unwrap_or_else(|| "unnamed".into()),
                state_names,
                action_names,
            }),
        })
    }

    fn environment(&self, info: &DatasetInfo) -> Result<Option<Environment>> {
        let key = match &self.environment {
            Some(key) => key.as_str(),
            None if info.features.contains_key(CREASE_ENVIRONMENT) => CREASE_ENVIRONMENT,
            None => return Ok(None),
        };
        let feature = info.feature(key, "the environment")?;
        match feature.names().and_then(|names| landmarks(&names)) {
            Some(landmarks) => Ok(Some(Environment {
                key: key.to_string(),
                landmarks,
            })),
            // Another program's environment state is not crease's landmarks: left out.
            None if self.environment.is_none() => Ok(None),
            None => Err(ImportError::Mapping(format!(
                "the environment `{key}` is not named as landmarks (NAME_x, NAME_y, NAME_z for \
                 each): {}",
                feature.names
            ))),
        }
    }

    fn intervention(&self, info: &DatasetInfo) -> Result<Option<Intervention>> {
        let key = match &self.intervention {
            Some(key) => key.as_str(),
            None => match INTERVENTION_KEYS
                .iter()
                .find(|k| info.features.contains_key(**k))
            {
                Some(key) => key,
                None => return Ok(None),
            },
        };
        let feature = info.feature(key, "the intervention flag")?;
        let is_bool = match feature.dtype.as_str() {
            "bool" => true,
            "float32" | "float64" | "int64" => false,
            other => {
                return Err(ImportError::Mapping(format!(
                    "the intervention flag `{key}` is {other}; it must be a bool or a number"
                )));
            }
        };
        Ok(Some(Intervention {
            key: key.to_string(),
            is_bool,
        }))
    }

    fn cameras(&self, info: &DatasetInfo) -> Result<Vec<CameraFeature>> {
        let named: Vec<(String, String)> = match self.cameras.is_empty() {
            false => self.cameras.clone().into_iter().collect(),
            true => (info.features.iter())
                .filter(|(_, f)| f.dtype == "video")
                .map(|(key, _)| (camera_name(key), key.clone()))
                .collect(),
        };
        (named.into_iter())
            .map(|(name, key)| camera(info, name, key))
            .collect()
    }
}

fn camera(info: &DatasetInfo, name: String, key: String) -> Result<CameraFeature> {
    let feature = info.feature(&key, &format!("camera {name}"))?;
    if feature.dtype != "video" {
        return Err(ImportError::Mapping(format!(
            "camera {name} is `{key}`, a {} feature; crease imports cameras stored as videos",
            feature.dtype
        )));
    }
    let codec = feature.info.get("video.codec").and_then(|c| c.as_str());
    if let Some(codec) = codec.filter(|c| !matches!(*c, "h264" | "avc1" | "av1")) {
        return Err(ImportError::Mapping(format!(
            "camera {name} (`{key}`) is {codec} video; crease decodes H.264 and AV1. Re-encode \
             the dataset's videos to either (LeRobot's vcodec=h264) and import that"
        )));
    }
    // Videos are [height, width, channels].
    match feature.shape[..] {
        [height, width, 3] => Ok(CameraFeature {
            name,
            key,
            width: width as u32,
            height: height as u32,
        }),
        _ => Err(ImportError::Mapping(format!(
            "camera {name} (`{key}`) has shape {:?}, not [height, width, 3]",
            feature.shape
        ))),
    }
}

/// `observation.images.top` is camera `top`; dots elsewhere become underscores.
fn camera_name(key: &str) -> String {
    key.strip_prefix("observation.images.")
        .unwrap_or(key)
        .replace('.', "_")
}

/// The name of each value of a float vector feature; `v0, v1, ...` where the dataset names none.
fn value_names(feature: &Feature, key: &str, role: &str) -> Result<Vec<String>> {
    if !matches!(feature.dtype.as_str(), "float32" | "float64") {
        return Err(ImportError::Mapping(format!(
            "{role} `{key}` is {}, not a float vector",
            feature.dtype
        )));
    }
    let width = feature.width();
    match feature.names() {
        Some(names) if names.len() == width => Ok(names),
        Some(names) => Err(ImportError::Mapping(format!(
            "{role} `{key}` has {width} values but {} names ({})",
            names.len(),
            feature.names
        ))),
        None => Ok((0..width).map(|i| format!("v{i}")).collect()),
    }
}

/// Whether values so named are crease's arms: per arm x, y, z, yaw and gripper, left first.
/// Only names say so: ten joint angles of another robot must never be read as two arm poses.
fn is_crease_arms(names: &[String]) -> bool {
    names.iter().map(String::as_str).eq(rig::VECTOR_NAMES)
}

/// `waist_x, waist_y, waist_z, ...` as `waist, ...`; `None` unless every triple is so named.
fn landmarks(names: &[String]) -> Option<Vec<String>> {
    if names.is_empty() || !names.len().is_multiple_of(3) {
        return None;
    }
    (names.chunks(3))
        .map(|triple| {
            let name = triple[0].strip_suffix("_x")?;
            let fits = [1, 2]
                .iter()
                .zip(["_y", "_z"])
                .all(|(&i, axis)| triple[i].strip_suffix(axis) == Some(name));
            fits.then(|| name.to_string())
        })
        .collect()
}
