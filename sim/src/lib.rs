//! The simulated cloth-folding rig: the embedded default whenever no hardware is attached.
//!
//! Modelled on the paper's rig: two arms (left, right) reaching over a table from its sides, each
//! with an end-effector position, yaw and a parallel gripper; three cameras (`birdseye` above the
//! table centre looking down, `left_wrist` and `right_wrist` on the end effectors looking down past
//! the gripper). Units and frames are `rig`'s: metres, radians, table frame with x to the right
//! seen from the bird's-eye camera, y away from the operator, z up, origin at the table centre.
//!
//! # API
//! ```text
//! sim::TaskLibrary::load_default() -> Result<TaskLibrary, SimError>  // $CREASE_ASSETS, ./assets, or built in
//! library.task("trousers", "pref_1") -> Result<Task, SimError>       // trousers, sleeves, tshirt x pref_1..3
//! task.garment_name(), task.preference_name(), task.is_bimanual(), task.cameras() -> &[String]
//! sim::SimOptions { image_width, image_height, control_rate_hz }  // Default: 96x96, 50 Hz
//! sim::SimRig::new(&task, seed, options) -> SimRig                    // impl rig::Robot
//! rig.advance(dt_s)               // physics towards the targets last sent; sim clock starts at 0 ns
//! sim::driver::SimDriver::new(rig)   // impl rig::Rig: what the control loop drives
//! rig.time_ns() -> u64
//! rig.render_all() -> Result<Vec<rig::CameraFrame>, RigFault>  // RGB, capture_ns = sim time
//! rig.render(camera, width, height)          // any camera at any size (512x512 for people)
//! rig.landmarks() -> Vec<(String, [f64; 3])> // named landmarks, fixed (name) order
//! rig.score() -> ScoreReport                 // { score, steps, end, end_detail, events, .. }
//! rig.end_reason() -> Option<EndReason>      // Completed, TableCollision{arm}, Singularity{arm}, Unrecoverable, Timeout
//! sim::Expert::new(&task, seed); expert.act(&rig) -> RigCommand; expert.is_done(&rig)
//! ```
//! - [`TaskLibrary`]: garments and preferences from `assets/garments/*.toml`
//!   ([`TaskLibrary::load_dir`]) or compiled in ([`TaskLibrary::builtin`]), validated on load with
//!   [`SimError`]s that name file, garment, preference and field.
//! - [`SimRig`]: one episode of one task from a seed. As a [`rig::Robot`], commands arrive only as
//!   [`rig::SafeCommand`]s ([`rig::Robot::send`] sets the targets) and [`SimRig::advance`] runs the
//!   physics. [`driver::SimDriver`] is the rig as the control loop drives it (the `workflows` crate runs
//!   whole episodes so); cameras deliver at [`CAMERA_RATE_HZ`], whatever the control rate.
//! - [`Expert`]: the scripted, closed-loop expert: [`Expert::act`] reads the rig (cloth, arms,
//!   scorer progress) every tick, so it can take over from any state. It, the scorer and the
//!   grasp model count in seconds, so the control rate changes none of them.
//! - [`score`]: the paper's step-wise score ([`Scorer`], [`ScoreReport`], [`EndReason`]).
//! - [`cloth`]: the XPBD particle cloth; [`arm`]: arm kinematics and limits; [`render`]: the CPU
//!   rasteriser behind the cameras.
//!
//! Everything random (initial pose, wrinkles, grasp misses and slips, the expert's style) is drawn
//! from the episode's seed: one seed, one episode, bit for bit.

pub mod arm;
pub mod assets;
pub mod cloth;
pub mod driver;
pub mod expert;
pub mod geometry;
pub mod render;
pub mod rng;
pub mod score;
pub mod simrig;

pub use assets::{Departure, Garment, Preference, SimError, Target, Task, TaskLibrary};
pub use expert::Expert;
pub use rig::task::WrongLift;
pub use score::{
    AfterRelease, ArmStepResult, EndReason, ScoreEvent, ScoreEventKind, ScoreReport, Scorer,
    StepResult,
};
pub use simrig::{
    CAMERA_NAMES, CAMERA_RATE_HZ, DEFAULT_CONTROL_RATE_HZ, DEFAULT_IMAGE_SIZE, GraspChances,
    GraspStats, SimOptions, SimRig,
};
