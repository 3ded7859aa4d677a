//! The vocabulary every other crease crate speaks: where an end effector is, what an arm is told
//! to do, what a camera delivered, what a rig looks like, and the traits that hardware (the
//! simulated rig, a Lite6 arm, a UVC camera) implements: [`Robot`] and [`Camera`] for devices,
//! [`Rig`] for a whole rig as the control loop drives it, and [`task`] for a rig that scores
//! its own task (the simulator).
//!
//! Units: metres, radians, nanoseconds. The base frame of the rig is the table frame: x to the
//! right as seen from the bird's-eye camera, y away from the operator, z up, origin at the table
//! centre on its surface.
//!
//! Commands reach hardware only as [`SafeCommand`]s, which only the [`SafetyFilter`] makes.

pub mod arm;
pub mod camera;
pub mod description;
pub mod hardware;
pub mod pose;
pub mod safety;
pub mod state;
pub mod takeover;
pub mod task;

pub use arm::{Arm, ArmPair, StreamStats};
pub use camera::{CameraFrame, FramePixels};
pub use description::{
    ArmDescription, CameraDescription, CameraMount, MotionLimits, RigDescription, WorkspaceBox,
};
pub use hardware::{Camera, DeviceStatus, EStopLine, Rig, RigError, RigFault, Robot};
pub use pose::{ArmSide, EePose, PerArm};
pub use safety::{Intervention, SafeCommand, SafetyFilter, SafetyOutput};
pub use state::{
    ACTION_DIM, ArmCommand, ArmState, ControlSource, EpisodePart, RigCommand, RigState,
    VECTOR_NAMES,
};
pub use takeover::{TakeoverEnd, TakeoverReason, TakeoverStart};
