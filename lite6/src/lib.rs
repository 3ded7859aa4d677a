//! A driver for UFactory Lite6 (and xArm) controllers over their TCP protocol, with no vendor
//! SDK, and a fake controller that fails the way the hardware does.
//!
//! - [`protocol`]: command frames (port 502) and the 30003 report, byte for byte.
//! - [`arm`]: one arm as a `rig::Arm` (a rig pairs two): servo streaming, gripper, faults.
//! - [`client`]: one request, one reply within a deadline; faults with the controller's code.
//! - [`codes`]: what error and warning codes mean.
//! - [`report`]: the report stream on its own thread, reconnected when it drops.
//! - [`session`]: the start-up sequence (version check, clean, enable, servo mode, start).
//! - [`frames`]: table-frame poses to and from an arm's base frame.
//! - [`fake`]: the fake controller the tests run on loopback (`crease fake-lite6` runs one).

pub mod arm;
pub mod check;
pub mod client;
pub mod codes;
pub mod fake;
pub mod frames;
pub mod protocol;
pub mod report;
pub mod session;

#[cfg(test)]
mod pair_tests;

pub use client::{ArmModel, CommandClient, GripperCommand, Lite6Error, Mode, Version};
pub use codes::{ErrorCode, WarningCode};
pub use frames::BasePose;
pub use session::{Endpoint, Session};
