//! Teleoperation for crease: the operator's hands on the rig.
//!
//! - [`quest`]: a ROS-free endpoint for the unmodified Quest2ROS app (framing, ROS1 messages,
//!   system commands, the tokio server) and a stand-in headset that plays scripts.
//! - [`clutch`], [`calibration`], [`keyboard`]: from controller (or keys) to arm targets: grip
//!   to engage with re-anchoring, the measured controller-to-robot mapping, keyboard teleop.
//! - [`control`], [`arbiter`], [`takeover`]: the fixed-rate loop that asks who commands,
//!   filters through [`rig::SafetyFilter`], sends to the rig and hands ticks to the recorder;
//!   the takeover state machine and its segments.
//! - [`operator`]: the headset and keyboard as operators; [`supervisor`]: the auto-takeover
//!   supervisor for rigs that score their task; [`waypoints`]: a network-free chunked policy;
//!   [`kinematic`]: an ideal rig for benchmarks and dry runs; [`bench`]: `crease teleop bench`.
//! - [`slot`]: the newest-value-wins slot between the network and the control loop.

pub mod arbiter;
pub mod bench;
pub mod calibration;
pub mod clutch;
pub mod control;
pub mod keyboard;
pub mod kinematic;
pub mod operator;
pub mod quest;
pub mod slot;
pub mod supervisor;
pub mod takeover;
pub mod testing;
pub mod waypoints;
