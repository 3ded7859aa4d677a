//! A driver for UFactory Lite6 (and xArm) controllers over their TCP protocol, with no vendor
//! SDK, and a fake controller that fails the way the hardware does.
//!
//! - [`protocol`]: command frames (port 502) and the 30003 report, byte for byte.
//! - [`arm`]: one arm driven from the control loop: servo streaming, gripper, faults.
//! - [`client`]: one request, one reply within a deadline; faults with the controller's code.
//! - [`codes`]: what error and warning codes mean.
//! - [`report`]: the report stream on its own thread, reconnected when it drops.
//! - [`rig_file`]: rig files of two Lite6 arms, validated with errors naming file, arm, field.
//! - [`session`]: the start-up sequence (version check, clean, enable, servo mode, start).
//! - [`pair`]: two arms as one `rig::Rig` (faults latch the loop, the e-stop stops both).
//! - [`frames`]: table-frame poses to and from an arm's base frame.
//! - [`fake`]: the fake controller the tests run on loopback (`crease fake-lite6` runs one).

pub mod arm;
pub mod check;
pub mod client;
pub mod codes;
pub mod fake;
pub mod frames;
pub mod pair;
pub mod protocol;
pub mod report;
pub mod rig_file;
pub mod session;

pub use client::{ArmModel, CommandClient, GripperCommand, Lite6Error, Mode, Version};
pub use codes::{ErrorCode, WarningCode};
pub use frames::BasePose;
pub use pair::ArmPair;
pub use rig_file::{Lite6RigFile, RigFileError};
pub use session::{Endpoint, Session};
