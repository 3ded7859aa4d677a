//! Rig files (`assets/rigs/*.toml`) for two Lite6 arms: where each controller is, where its base
//! stands on the table, the box its gripper may go in and how fast. Validated on load, with
//! errors that name the file, the arm and the field.
//!
//! ```toml
//! name = "paper"
//! control_rate_hz = 50.0
//! [arms.left]
//! address = "192.168.1.185"        # command port 502 and report port 30003 unless given
//! base = { position = [-0.55, 0.0, 0.0], yaw_deg = 0.0 }
//! workspace = { min = [-0.45, -0.32, -0.005], max = [0.28, 0.32, 0.30] }
//! limits = { max_speed = 0.25, max_acceleration = 2.0, max_yaw_rate = 1.5, max_gripper_rate = 4.0 }
//! [arms.right]
//! ...
//! ```

use std::net::{IpAddr, SocketAddr};
use std::path::{Path, PathBuf};
use std::time::Duration;

use rig::{ArmDescription, ArmSide, MotionLimits, PerArm, RigDescription, WorkspaceBox};
use serde::Deserialize;

use crate::arm::ArmConfig;
use crate::frames::BasePose;
use crate::protocol::{COMMAND_PORT, REPORT_PORT};
use crate::session::Endpoint;

/// The Lite6's own TCP speed limit, m/s; a rig file may only ask for less.
pub const LITE6_MAX_SPEED: f64 = 0.5;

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
    #[error("{file}: arms.{arm}.{field}: {detail}")]
    Invalid {
        file: PathBuf,
        arm: ArmSide,
        field: &'static str,
        detail: String,
    },
}

/// A rig file of two Lite6 arms.
#[derive(Debug, Clone, PartialEq)]
pub struct Lite6RigFile {
    pub file: PathBuf,
    /// The arms only: the cameras are added by whoever opens them.
    pub description: RigDescription,
    pub arms: PerArm<ArmConfig>,
    /// The `[[cameras]]` tables, as written: the camera driver (`cameras::config`) reads them.
    pub cameras: Vec<toml::Value>,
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
    left: RawArm,
    right: RawArm,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawArm {
    address: IpAddr,
    #[serde(default = "default_command_port")]
    command_port: u16,
    #[serde(default = "default_report_port")]
    report_port: u16,
    base: RawBase,
    workspace: WorkspaceBox,
    limits: MotionLimits,
    #[serde(default = "default_timeout_ms")]
    reply_timeout_ms: u64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawBase {
    position: [f64; 3],
    yaw_deg: f64,
}

fn default_rate() -> f64 {
    50.0
}

fn default_command_port() -> u16 {
    COMMAND_PORT
}

fn default_report_port() -> u16 {
    REPORT_PORT
}

fn default_timeout_ms() -> u64 {
    // The vendor's SDK waits 2 s; a 50 Hz loop cannot wait that long for one arm.
    200
}

impl Lite6RigFile {
    /// Reads and validates `file`.
    pub fn load(file: &Path) -> Result<Lite6RigFile, RigFileError> {
        let text = std::fs::read_to_string(file).map_err(|source| RigFileError::Read {
            file: file.into(),
            source,
        })?;
        Lite6RigFile::parse(file, &text)
    }

    /// Validates the text of `file`.
    pub fn parse(file: &Path, text: &str) -> Result<Lite6RigFile, RigFileError> {
        let raw: RawFile = toml::from_str(text).map_err(|e| RigFileError::Parse {
            file: file.into(),
            detail: e.to_string(),
        })?;
        let raw_rate = raw.control_rate_hz;
        let arm = |side: ArmSide, raw: &RawArm| validate(file, side, raw, raw_rate);
        let arms = PerArm {
            left: arm(ArmSide::Left, &raw.arms.left)?,
            right: arm(ArmSide::Right, &raw.arms.right)?,
        };
        let description = RigDescription {
            name: raw.name,
            arms: PerArm {
                left: arms.left.1.clone(),
                right: arms.right.1.clone(),
            },
            cameras: Vec::new(),
            control_rate_hz: raw.control_rate_hz,
        };
        Ok(Lite6RigFile {
            file: file.into(),
            description,
            arms: PerArm {
                left: arms.left.0,
                right: arms.right.0,
            },
            cameras: raw.cameras,
        })
    }
}

/// One arm's entry as the driver's configuration and the rig's description.
fn validate(
    file: &Path,
    side: ArmSide,
    raw: &RawArm,
    control_rate_hz: f64,
) -> Result<(ArmConfig, ArmDescription), RigFileError> {
    let invalid = |field, detail: String| RigFileError::Invalid {
        file: file.into(),
        arm: side,
        field,
        detail,
    };
    let limits = raw.limits;
    if !(limits.max_speed > 0.0 && limits.max_speed <= LITE6_MAX_SPEED) {
        return Err(invalid(
            "limits.max_speed",
            format!(
                "{} m/s; it must be above 0 and at most the Lite6's {LITE6_MAX_SPEED} m/s",
                limits.max_speed
            ),
        ));
    }
    let positive = [
        ("limits.max_acceleration", limits.max_acceleration),
        ("limits.max_yaw_rate", limits.max_yaw_rate),
        ("limits.max_gripper_rate", limits.max_gripper_rate),
    ];
    for (field, value) in positive {
        if !(value.is_finite() && value > 0.0) {
            return Err(invalid(
                field,
                format!("{value}; it must be a positive number"),
            ));
        }
    }
    let workspace = raw.workspace;
    if (0..3)
        .any(|k| workspace.min[k].partial_cmp(&workspace.max[k]) != Some(std::cmp::Ordering::Less))
    {
        return Err(invalid(
            "workspace",
            format!(
                "min {:?} must lie below max {:?} on every axis",
                workspace.min, workspace.max
            ),
        ));
    }
    let config = ArmConfig {
        name: side.name().into(),
        endpoint: Endpoint {
            command: SocketAddr::new(raw.address, raw.command_port),
            report: SocketAddr::new(raw.address, raw.report_port),
            timeout: Duration::from_millis(raw.reply_timeout_ms),
        },
        base: BasePose {
            position: raw.base.position,
            yaw: raw.base.yaw_deg.to_radians(),
        },
        max_speed: limits.max_speed,
        max_yaw_rate: limits.max_yaw_rate,
        servo_rate_hz: 100.0,
        control_rate_hz,
        report_max_age: Duration::from_millis(200),
    };
    let description = ArmDescription {
        model: "lite6".into(),
        base: raw.base.position,
        workspace,
        limits,
    };
    Ok((config, description))
}

#[cfg(test)]
mod tests {
    use super::*;

    const FILE: &str = r#"
name = "two arms"
[arms.left]
address = "127.0.0.1"
command_port = 5020
report_port = 5021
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

    fn parse(text: &str) -> Result<Lite6RigFile, RigFileError> {
        Lite6RigFile::parse(Path::new("rigs/lab.toml"), text)
    }

    #[test]
    fn a_rig_file_gives_each_arm_its_controller_base_and_limits() {
        let rig = parse(FILE).unwrap();
        assert_eq!(rig.description.name, "two arms");
        assert_eq!(rig.description.control_rate_hz, 50.0);
        let right = &rig.arms.right;
        assert_eq!(right.endpoint.command, "127.0.0.1:5022".parse().unwrap());
        assert!((right.base.yaw - std::f64::consts::PI).abs() < 1e-12);
        assert_eq!(right.max_speed, 0.25);
        assert_eq!(rig.description.arms.left.model, "lite6");
    }

    #[test]
    fn the_shipped_rig_files_are_valid() {
        let rigs = Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/rigs");
        let paper = Lite6RigFile::load(&rigs.join("paper-arms.toml")).unwrap();
        assert_eq!(paper.arms.left.endpoint.command.port(), COMMAND_PORT);
        assert_eq!(paper.arms.left.endpoint.report.port(), REPORT_PORT);
        assert_eq!(paper.cameras.len(), 3, "the paper's three D435s");
        // The demo file's boxes hold the fake controllers' start poses.
        let fake = Lite6RigFile::load(&rigs.join("fake-arms.toml")).unwrap();
        let start = crate::fake::FakeOptions::default().start_pose;
        for side in ArmSide::BOTH {
            let pose = fake.arms.get(side).base.to_table(start);
            assert!(
                fake.description
                    .arms
                    .get(side)
                    .workspace
                    .contains(pose.position)
            );
        }
    }

    #[test]
    fn errors_name_the_file_the_arm_and_the_field() {
        let fast = FILE.replacen("max_speed = 0.25", "max_speed = 0.8", 1);
        let error = parse(&fast).unwrap_err().to_string();
        assert!(
            error.starts_with("rigs/lab.toml: arms.left.limits.max_speed: 0.8 m/s"),
            "{error}"
        );
        let inverted = FILE.replace("max = [0.45,", "max = [-0.5,");
        let error = parse(&inverted).unwrap_err().to_string();
        assert!(error.contains("arms.right.workspace"), "{error}");
        let typo = FILE.replacen("report_port", "reprot_port", 1);
        let error = parse(&typo).unwrap_err().to_string();
        assert!(
            error.contains("rigs/lab.toml") && error.contains("reprot_port"),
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
