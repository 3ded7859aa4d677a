//! `meta/info.json`: the version, the frame rate and the features an import reads.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use serde_json::Value;

use crate::{Result, invalid, io_at};

/// What `info.json` says of a dataset.
#[derive(Debug, Clone)]
pub struct DatasetInfo {
    /// The `info.json` file, for errors.
    pub path: PathBuf,
    pub fps: u32,
    pub robot_type: Option<String>,
    pub features: BTreeMap<String, Feature>,
}

/// One feature: `{dtype, shape, names}`.
#[derive(Debug, Clone, Deserialize)]
pub struct Feature {
    pub dtype: String,
    pub shape: Vec<usize>,
    #[serde(default)]
    pub names: Value,
    /// A video's `video.codec`, `video.height`, ...
    #[serde(default)]
    pub info: Value,
}

#[derive(Deserialize)]
struct InfoJson {
    codebase_version: String,
    fps: f64,
    #[serde(default)]
    robot_type: Option<String>,
    features: BTreeMap<String, Feature>,
}

impl DatasetInfo {
    /// Reads `ROOT/meta/info.json`, refusing versions before 3.
    pub fn read(root: &Path) -> Result<DatasetInfo> {
        let path = root.join("meta").join("info.json");
        let text = std::fs::read_to_string(&path).map_err(io_at(&path))?;
        let info: InfoJson = serde_json::from_str(&text)
            .map_err(|e| invalid(&path, format!("not a LeRobot info.json: {e}")))?;
        let major = (info
            .codebase_version
            .trim_start_matches('v')
            .split('.')
            .next())
        .and_then(|major| major.parse::<u32>().ok());
        match major {
            Some(3) => {}
            Some(2) => {
                return Err(invalid(
                    &path,
                    format!(
                        "is a LeRobotDataset {} (episodes in a file each); crease imports v3: \
                         convert it first with LeRobot's convert_dataset_v21_to_v30",
                        info.codebase_version
                    ),
                ));
            }
            _ => {
                return Err(invalid(
                    &path,
                    format!(
                        "codebase_version {:?} is not a LeRobotDataset version crease reads (v3.x)",
                        info.codebase_version
                    ),
                ));
            }
        }
        if !(info.fps >= 1.0 && info.fps.fract() == 0.0) {
            return Err(invalid(
                &path,
                format!(
                    "fps {} is not a whole number of frames per second",
                    info.fps
                ),
            ));
        }
        Ok(DatasetInfo {
            path,
            fps: info.fps as u32,
            robot_type: info.robot_type,
            features: info.features,
        })
    }

    /// The feature named `key`, or an error that lists the dataset's keys.
    pub fn feature(&self, key: &str, role: &str) -> Result<&Feature> {
        self.features.get(key).ok_or_else(|| {
            crate::ImportError::Mapping(format!(
                "{role} is `{key}`, which {} does not have; its features are {}",
                self.path.display(),
                self.keys()
            ))
        })
    }

    /// The features' keys, comma-separated.
    pub fn keys(&self) -> String {
        self.features.keys().cloned().collect::<Vec<_>>().join(", ")
    }
}

impl Feature {
    /// The names of a vector's entries, when the feature gives them as a list of strings.
    pub fn names(&self) -> Option<Vec<String>> {
        let list = match &self.names {
            Value::Array(list) => list,
            // Some datasets nest them: {"motors": [...]}.
            Value::Object(map) if map.len() == 1 => map.values().next()?.as_array()?,
            _ => return None,
        };
        list.iter().map(|n| n.as_str().map(String::from)).collect()
    }

    /// Values per frame: the product of the shape.
    pub fn width(&self) -> usize {
        self.shape.iter().product()
    }
}
