//! The `lite6` arm driver: a UFactory Lite6 (or xArm) controller over its TCP protocol
//! ([`lite6`]). Its fields in a rig file's arm table:
//!
//! ```toml
//! address = "192.168.1.185"
//! command_port = 502           # the defaults
//! report_port = 30003
//! reply_timeout_ms = 200
//! ```

use std::net::{IpAddr, SocketAddr};
use std::time::Duration;

use lite6::arm::{ArmConfig, Lite6Arm};
use lite6::protocol::{COMMAND_PORT, REPORT_PORT};
use lite6::{BasePose, Endpoint, Lite6Error};
use rig::{Arm, RigError};
use serde::Deserialize;

use crate::registry::{ArmDriver, ArmProbe, ConfiguredArm};
use crate::rig_file::{ArmSetup, FieldError};

/// The Lite6's own TCP speed limit, m/s; a rig file may only ask for less.
pub const LITE6_MAX_SPEED: f64 = 0.5;

/// The driver's registry entry.
pub const DRIVER: ArmDriver = ArmDriver {
    name: "lite6",
    about: "a UFactory Lite6 (or xArm) controller over TCP: address, command_port, report_port, reply_timeout_ms",
    configure,
};

/// Servo targets per second the driver streams.
pub const SERVO_RATE_HZ: f64 = 100.0;
/// A report older than this means the arm's state is unknown.
const REPORT_MAX_AGE: Duration = Duration::from_millis(200);

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Options {
    address: IpAddr,
    #[serde(default = "default_command_port")]
    command_port: u16,
    #[serde(default = "default_report_port")]
    report_port: u16,
    #[serde(default = "default_timeout_ms")]
    reply_timeout_ms: u64,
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

/// A Lite6 arm as its rig file configured it.
#[derive(Debug)]
struct Lite6Configured {
    config: ArmConfig,
}

fn configure(setup: &ArmSetup<'_>) -> Result<Box<dyn ConfiguredArm>, FieldError> {
    let options: Options = setup.options()?;
    let limits = setup.description.limits;
    if limits.max_speed > LITE6_MAX_SPEED {
        return Err(FieldError::new(
            "limits.max_speed",
            format!(
                "{} m/s; it must be at most the Lite6's {LITE6_MAX_SPEED} m/s",
                limits.max_speed
            ),
        ));
    }
    let config = ArmConfig {
        name: setup.side.name().into(),
        endpoint: Endpoint {
            command: SocketAddr::new(options.address, options.command_port),
            report: SocketAddr::new(options.address, options.report_port),
            timeout: Duration::from_millis(options.reply_timeout_ms),
        },
        base: BasePose {
            position: setup.description.base,
            yaw: setup.base_yaw,
        },
        max_speed: limits.max_speed,
        max_yaw_rate: limits.max_yaw_rate,
        servo_rate_hz: SERVO_RATE_HZ,
        control_rate_hz: setup.control_rate_hz,
        report_max_age: REPORT_MAX_AGE,
    };
    Ok(Box::new(Lite6Configured { config }))
}

impl Lite6Configured {
    fn error(&self, error: Lite6Error) -> RigError {
        RigError::Disconnected {
            device: format!("{} arm", self.config.name),
            detail: error.to_string(),
        }
    }
}

impl ConfiguredArm for Lite6Configured {
    fn controller(&self) -> String {
        self.config.endpoint.command.to_string()
    }

    fn start(&self) -> Result<Box<dyn Arm>, RigError> {
        let arm = Lite6Arm::start(self.config.clone()).map_err(|e| self.error(e))?;
        Ok(Box::new(arm))
    }

    fn probe(&self, calls: usize) -> Result<ArmProbe, RigError> {
        let probe = lite6::check::probe(&self.config, calls).map_err(|e| self.error(e))?;
        let problem = match (probe.error.0, probe.warning.0) {
            (0, 0) => None,
            (0, _) => Some(format!("warning {}", probe.warning)),
            _ => Some(format!("error {}", probe.error)),
        };
        Ok(ArmProbe {
            version: probe.version,
            problem,
            position: probe.pose.position,
            reply_latencies: probe.reply_latencies,
            report_rate_hz: probe.report_rate_hz,
        })
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use lite6::fake::FakeOptions;
    use rig::ArmSide;

    use crate::rig_file::RigFile;

    fn fake_arms() -> String {
        let rigs = Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/rigs");
        std::fs::read_to_string(rigs.join("fake-arms.toml")).unwrap()
    }

    #[test]
    fn a_lite6_arm_faster_than_the_lite6_is_refused() {
        let fast = fake_arms().replacen("max_speed = 0.2", "max_speed = 0.8", 1);
        let error = RigFile::parse(Path::new("rigs/lab.toml"), &fast)
            .unwrap_err()
            .to_string();
        assert!(
            error.starts_with("rigs/lab.toml: arms.left.limits.max_speed: 0.8 m/s"),
            "{error}"
        );
    }

    #[test]
    fn the_demo_files_boxes_hold_the_fake_controllers_start_poses() {
        let file = RigFile::parse(Path::new("fake-arms.toml"), &fake_arms()).unwrap();
        let start = FakeOptions::default().start_pose;
        for side in ArmSide::BOTH {
            let arm = file.description.arms.get(side);
            let base = lite6::BasePose {
                position: arm.base,
                yaw: if side == ArmSide::Left {
                    0.0
                } else {
                    std::f64::consts::PI
                },
            };
            assert!(
                arm.workspace.contains(base.to_table(start).position),
                "{side}"
            );
        }
        assert_eq!(file.arms.left.controller(), "127.0.0.1:15020");
    }
}
