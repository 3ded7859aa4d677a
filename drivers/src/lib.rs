//! Rigs by driver. A rig file names each arm's driver ([`rig_file`]); the [`registry`] maps
//! driver names to constructors (the Lite6 controller, an in-memory arm); [`choice`] opens
//! whichever rig a session chose, the simulated one or a rig file's, as a [`live::LiveRig`], the
//! one way the window, `crease teleop`, `crease rollout`, `rig check` and `rig bench` open a rig.
//! What only some rigs can do (a scene view, a score, a scripted demonstrator) is a capability
//! [`live::LiveRig`] answers for.
//!
//! A new kind of arm is one module here that makes a [`registry::ArmDriver`], and its line in
//! the registry.

pub mod choice;
pub mod hardware;
pub mod lite6_arm;
pub mod live;
pub mod memory_arm;
pub mod registry;
pub mod rig_file;
pub mod simulated;
pub mod spec;

pub use choice::{GarmentChoice, RigChoice, open, simulated_tasks};
pub use hardware::HardwareRig;
pub use live::{EpisodeScore, LiveRig, RigDemonstrator, SceneView, ScriptedDemonstrator, TaskInfo};
pub use registry::{ArmDriver, ArmProbe, ConfiguredArm};
pub use rig_file::{ArmSetup, FieldError, RigFile, RigFileError};
pub use simulated::SCENE_VIEW_SIZE;
pub use spec::{RigSpec, RigSpecError};
