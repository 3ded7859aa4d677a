//! The arm drivers a rig file may name, by name. A new kind of arm is one module that makes a
//! [`ArmDriver`] and one line in [`ARM_DRIVERS`]; the window, `crease teleop`, `crease rollout`,
//! `rig check` and `rig bench` then open it like any other.

use std::time::Duration;

use rig::{Arm, RigError};

use crate::rig_file::{ArmSetup, FieldError};
use crate::{lite6_arm, memory_arm};

/// Every arm driver, by the name a rig file's `driver` field gives.
const ARM_DRIVERS: &[ArmDriver] = &[lite6_arm::DRIVER, memory_arm::DRIVER];

/// How a rig file's arm table becomes an arm.
#[derive(Debug, Clone, Copy)]
pub struct ArmDriver {
    /// What a rig file's `driver` field says.
    pub name: &'static str,
    /// What the driver drives, in a line, for `crease rig drivers`.
    pub about: &'static str,
    /// Validates the arm's table; its own fields are in [`ArmSetup::options`].
    pub configure: fn(&ArmSetup<'_>) -> Result<Box<dyn ConfiguredArm>, FieldError>,
}

/// One arm as its rig file configured it, ready to be started or looked at.
pub trait ConfiguredArm: std::fmt::Debug + Send + Sync {
    /// Where the arm is reached, as the check shows it (a controller's address).
    fn controller(&self) -> String;

    /// Brings the arm up (its start-up sequence) and starts driving it.
    fn start(&self) -> Result<Box<dyn Arm>, RigError>;

    /// Looks at the arm without changing anything on it, timing `calls` read-only requests.
    fn probe(&self, calls: usize) -> Result<ArmProbe, RigError>;
}

/// What a read-only look at one arm found, for `crease rig check`.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmProbe {
    /// What the arm says it is (a controller's version answer).
    pub version: String,
    /// Why the arm cannot be driven now (an error or warning present); `None` when it can.
    pub problem: Option<String>,
    /// The measured end-effector position, table frame, metres.
    pub position: [f64; 3],
    /// Round trips of the read-only requests, one per call.
    pub reply_latencies: Vec<Duration>,
    /// State reports per second, where the arm streams them.
    pub report_rate_hz: Option<f64>,
}

/// The driver called `name`.
pub fn arm_driver(name: &str) -> Option<&'static ArmDriver> {
    ARM_DRIVERS.iter().find(|driver| driver.name == name)
}

/// Every driver, in the registry's order.
pub fn arm_drivers() -> &'static [ArmDriver] {
    ARM_DRIVERS
}
