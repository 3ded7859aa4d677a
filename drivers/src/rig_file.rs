//! Rig files (`assets/rigs/*.toml`): each arm's driver, where its base stands on the table, the
//! box its gripper may go in and how fast, then the driver's own fields (a Lite6's address), and
//! the cameras. Validated on load, the driver's fields by the driver, with errors that name the
//! file, the arm and the field.
//!
//! ```toml
//! name = "paper"
//! control_rate_hz = 50.0
//! [arms.left]
//! driver = "lite6"                 # the default; an unknown name gets the list of drivers
//! base = { position = [-0.55, 0.0, 0.0], yaw_deg = 0.0 }
//! workspace = { min = [-0.45, -0.32, -0.005], max = [0.28, 0.32, 0.30] }
//! limits = { max_speed = 0.25, max_acceleration = 2.0, max_yaw_rate = 1.5, max_gripper_rate = 4.0 }
//! address = "192.168.1.185"        # the lite6 driver's: command port 502, report port 30003
//! [arms.right]
//! ...
//! ```

use std::path::{Path, PathBuf};

use rig::{ArmDescription, ArmSide, MotionLimits, PerArm, RigDescription, WorkspaceBox};
use serde::Deserialize;

use crate::registry::{self, ConfiguredArm};

/// Why a rig file cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum RigFileError {
    #[error("{file}: cannot read it")]
    Read {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{file}: {detail}")]
    Parse { file: PathBuf, detail: String },
    #[error("{file}: arms.{arm}{dot}{field}: {detail}", dot = if .field.is_empty() { "" } else { "." })]
    Invalid {
        file: PathBuf,
        arm: ArmSide,
        field: String,
        detail: String,
    },
}

/// What is wrong with one field of an arm's table, as a driver reports it (the file and the arm
/// are added by the rig file).
#[derive(Debug, Clone, PartialEq)]
pub struct FieldError {
    pub field: String,
    pub detail: String,
}

impl FieldError {
    /// `field` is wrong for `detail`.
    pub fn new(field: impl Into<String>, detail: impl Into<String>) -> FieldError {
        FieldError {
            field: field.into(),
            detail: detail.into(),
        }
    }
}

/// A validated rig file: the rig's description and each arm configured by its driver.
#[derive(Debug)]
pub struct RigFile {
    pub file: PathBuf,
    /// The arms only: the cameras are added by whoever opens them.
    pub description: RigDescription,
    pub arms: PerArm<Box<dyn ConfiguredArm>>,
    /// The `[[cameras]]` tables, as written: the camera driver (`cameras::config`) reads them.
    pub cameras: Vec<toml::Value>,
}

/// What a rig file says about one arm, for its driver.
#[derive(Debug, Clone)]
pub struct ArmSetup<'a> {
    pub side: ArmSide,
    /// Base position, workspace and limits; `model` is the driver's name.
    pub description: &'a ArmDescription,
    /// The base's heading in the table frame, radians (0: its x axis along the table's).
    pub base_yaw: f64,
    pub control_rate_hz: f64,
    /// The table's fields that are the driver's own.
    pub options: &'a toml::Table,
}

impl ArmSetup<'_> {
    /// The driver's own fields as `T`; an unknown or missing one is named in the error.
    pub fn options<T: serde::de::DeserializeOwned>(&self) -> Result<T, FieldError> {
        // The error names the field itself (`unknown field `reprot_port``), so no field is set.
        toml::Value::Table(self.options.clone())
            .try_into()
            .map_err(|error: toml::de::Error| FieldError::new("", error.message()))
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFile {
    name: String,
    #[serde(default = "default_rate")]
    control_rate_hz: f64,
    arms: RawArms,
    #[serde(default)]
    cameras: Vec<toml::Value>,
    /// The headset-to-table mapping `crease teleop calibrate` writes; teleop reads it.
    #[serde(default, rename = "calibration")]
    _calibration: Option<toml::Table>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawArms {
    left: toml::Table,
    right: toml::Table,
}

/// The fields every arm has, whatever its driver.
#[derive(Deserialize)]
struct RawArm {
    #[serde(default = "default_driver")]
    driver: String,
    base: RawBase,
    workspace: WorkspaceBox,
    limits: MotionLimits,
}

/// The fields of [`RawArm`], taken out of an arm's table before its driver reads the rest.
const COMMON_FIELDS: [&str; 4] = ["driver", "base", "workspace", "limits"];

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawBase {
    position: [f64; 3],
    yaw_deg: f64,
}

fn default_rate() -> f64 {
    50.0
}

fn default_driver() -> String {
    "lite6".into()
}

impl RigFile {
    /// Reads and validates `file`.
    pub fn load(file: &Path) -> Result<RigFile, RigFileError> {
        let text = std::fs::read_to_string(file).map_err(|source| RigFileError::Read {
            file: file.into(),
            source,
        })?;
        RigFile::parse(file, &text)
    }

    /// Validates the text of `file`.
    pub fn parse(file: &Path, text: &str) -> Result<RigFile, RigFileError> {
        let raw: RawFile = toml::from_str(text).map_err(|e| RigFileError::Parse {
            file: file.into(),
            detail: e.to_string(),
        })?;
        let rate = raw.control_rate_hz;
        let arm = |side, table| {
            configure(side, table, rate).map_err(|error| RigFileError::Invalid {
                file: file.into(),
                arm: side,
                field: error.field,
                detail: error.detail,
            })
        };
        let (left, left_description) = arm(ArmSide::Left, raw.arms.left)?;
        let (right, right_description) = arm(ArmSide::Right, raw.arms.right)?;
        Ok(RigFile {
            file: file.into(),
            description: RigDescription {
                name: raw.name,
                arms: PerArm {
                    left: left_description,
                    right: right_description,
                },
                cameras: Vec::new(),
                control_rate_hz: rate,
            },
            arms: PerArm { left, right },
            cameras: raw.cameras,
        })
    }
}

/// One arm's table: its common fields validated, the rest handed to its driver.
fn configure(
    side: ArmSide,
    mut table: toml::Table,
    control_rate_hz: f64,
) -> Result<(Box<dyn ConfiguredArm>, ArmDescription), FieldError> {
    let common: toml::Table = COMMON_FIELDS
        .iter()
        .filter_map(|&field| table.remove(field).map(|value| (field.to_string(), value)))
        .collect();
    let raw: RawArm = toml::Value::Table(common)
        .try_into()
        .map_err(|error: toml::de::Error| FieldError::new("", error.message()))?;
    validate(&raw.workspace, &raw.limits)?;
    let driver = registry::arm_driver(&raw.driver).ok_or_else(|| {
        FieldError::new(
            "driver",
            format!(
                "no arm driver is called `{}`; the drivers are {}",
                raw.driver,
                (registry::arm_drivers().iter())
                    .map(|driver| driver.name)
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        )
    })?;
    let description = ArmDescription {
        model: driver.name.into(),
        base: raw.base.position,
        workspace: raw.workspace,
        limits: raw.limits,
    };
    let setup = ArmSetup {
        side,
        description: &description,
        base_yaw: raw.base.yaw_deg.to_radians(),
        control_rate_hz,
        options: &table,
    };
    let configured = (driver.configure)(&setup)?;
    Ok((configured, description))
}

/// Limits and a box that any arm can be driven within.
fn validate(workspace: &WorkspaceBox, limits: &MotionLimits) -> Result<(), FieldError> {
    let positive = [
        ("limits.max_speed", limits.max_speed),
        ("limits.max_acceleration", limits.max_acceleration),
        ("limits.max_yaw_rate", limits.max_yaw_rate),
        ("limits.max_gripper_rate", limits.max_gripper_rate),
    ];
    for (field, value) in positive {
        if !(value.is_finite() && value > 0.0) {
            return Err(FieldError::new(
                field,
                format!("{value}; it must be a positive number"),
            ));
        }
    }
    if (0..3)
        .any(|k| workspace.min[k].partial_cmp(&workspace.max[k]) != Some(std::cmp::Ordering::Less))
    {
        return Err(FieldError::new(
            "workspace",
            format!(
                "min {:?} must lie below max {:?} on every axis",
                workspace.min, workspace.max
            ),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const FILE: &str = r#"
name = "two arms"
[arms.left]
driver = "memory"
base = { position = [-0.55, 0.0, 0.0], yaw_deg = 0.0 }
workspace = { min = [-0.45, -0.32, -0.005], max = [0.28, 0.32, 0.30] }
limits = { max_speed = 0.25, max_acceleration = 2.0, max_yaw_rate = 1.5, max_gripper_rate = 4.0 }
[arms.right]
address = "127.0.0.1"
command_port = 5022
report_port = 5023
base = { position = [0.55, 0.0, 0.0], yaw_deg = 180.0 }
workspace = { min = [-0.28, -0.32, -0.005], max = [0.45, 0.32, 0.30] }
limits = { max_speed = 0.25, max_acceleration = 2.0, max_yaw_rate = 1.5, max_gripper_rate = 4.0 }
"#;

    fn parse(text: &str) -> Result<RigFile, RigFileError> {
        RigFile::parse(Path::new("rigs/lab.toml"), text)
    }

    #[test]
    fn each_arm_is_configured_by_the_driver_it_names_lite6_by_default() {
        let rig = parse(FILE).unwrap();
        assert_eq!(rig.description.name, "two arms");
        assert_eq!(rig.description.control_rate_hz, 50.0);
        assert_eq!(rig.description.arms.left.model, "memory");
        assert_eq!(rig.description.arms.right.model, "lite6");
        assert_eq!(rig.arms.right.controller(), "127.0.0.1:5022");
        assert_eq!(rig.description.arms.right.base, [0.55, 0.0, 0.0]);
    }

    #[test]
    fn the_shipped_rig_files_are_valid() {
        let rigs = Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/rigs");
        for name in ["paper-arms.toml", "fake-arms.toml", "memory-arms.toml"] {
            let file = RigFile::load(&rigs.join(name)).unwrap_or_else(|e| panic!("{e}"));
            assert!(!file.description.name.is_empty(), "{name}");
        }
        let paper = RigFile::load(&rigs.join("paper-arms.toml")).unwrap();
        assert_eq!(paper.arms.left.controller(), "192.168.1.185:502");
        assert_eq!(paper.cameras.len(), 3, "the paper's three D435s");
    }

    #[test]
    fn errors_name_the_file_the_arm_and_the_field() {
        let slow = FILE.replacen("max_speed = 0.25", "max_speed = -1", 1);
        let error = parse(&slow).unwrap_err().to_string();
        assert!(
            error.starts_with("rigs/lab.toml: arms.left.limits.max_speed: -1"),
            "{error}"
        );
        let inverted = FILE.replace("max = [0.45,", "max = [-0.5,");
        let error = parse(&inverted).unwrap_err().to_string();
        assert!(error.contains("arms.right.workspace"), "{error}");
        let typo = FILE.replacen("report_port", "reprot_port", 1);
        let error = parse(&typo).unwrap_err().to_string();
        assert!(
            error.starts_with("rigs/lab.toml: arms.right: ") && error.contains("reprot_port"),
            "{error}"
        );
        let unknown = FILE.replacen("driver = \"memory\"", "driver = \"kuka\"", 1);
        let error = parse(&unknown).unwrap_err().to_string();
        assert!(
            error.contains("arms.left.driver: no arm driver is called `kuka`")
                && error.contains("lite6, memory"),
            "{error}"
        );
        let cameras = format!("{FILE}\n[[cameras]]\nname = \"birdseye\"\n");
        assert_eq!(
            parse(&cameras).unwrap().cameras.len(),
            1,
            "kept for the camera driver"
        );
    }

    #[test]
    fn a_file_with_the_headsets_calibration_still_loads() {
        let calibrated = format!("{FILE}\n[calibration]\nscale = 1.0\n");
        assert!(parse(&calibrated).is_ok());
    }
}
