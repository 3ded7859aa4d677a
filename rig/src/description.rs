//! What a rig is: its arms with their workspace and motion limits, its cameras, its control rate.
//! Stored in every episode, so a recording says what produced it.

use serde::{Deserialize, Serialize};

use crate::pose::{ArmSide, PerArm};

/// A whole rig: two arms and a set of cameras.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RigDescription {
    /// A human-readable name, e.g. `sim` or `lab-lite6-pair`.
    pub name: String,
    pub arms: PerArm<ArmDescription>,
    pub cameras: Vec<CameraDescription>,
    /// The rate of the control loop, in Hz.
    pub control_rate_hz: f64,
}

impl RigDescription {
    /// The camera with this name, if the rig has one.
    pub fn camera(&self, name: &str) -> Option<&CameraDescription> {
        self.cameras.iter().find(|c| c.name == name)
    }
}

/// One arm of the rig.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ArmDescription {
    /// The arm's model, e.g. `lite6` or `sim`.
    pub model: String,
    /// The arm's base position in the rig frame, metres.
    pub base: [f64; 3],
    /// Where the end effector may be commanded to go.
    pub workspace: WorkspaceBox,
    /// How fast the end effector may be commanded to move.
    pub limits: MotionLimits,
}

/// An axis-aligned box in the rig frame, metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WorkspaceBox {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

impl WorkspaceBox {
    /// Whether the point lies inside the box, faces included.
    pub fn contains(&self, p: [f64; 3]) -> bool {
        (0..3).all(|i| p[i] >= self.min[i] && p[i] <= self.max[i])
    }

    /// The nearest point of the box.
    pub fn clamp(&self, p: [f64; 3]) -> [f64; 3] {
        [0, 1, 2].map(|i| p[i].clamp(self.min[i], self.max[i]))
    }
}

/// Limits on commanded end-effector motion.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MotionLimits {
    /// Largest Cartesian speed, m/s.
    pub max_speed: f64,
    /// Largest Cartesian acceleration, m/s^2.
    pub max_acceleration: f64,
    /// Largest yaw rate, rad/s.
    pub max_yaw_rate: f64,
    /// Largest change of gripper opening per second (full range is 1).
    pub max_gripper_rate: f64,
}

/// One camera of the rig.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraDescription {
    /// Unique name, used as the channel name in recordings.
    pub name: String,
    pub width: u32,
    pub height: u32,
    /// Nominal frame rate, Hz.
    pub fps: f64,
    pub mount: CameraMount,
}

/// Where a camera is mounted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CameraMount {
    /// Fixed above the table, looking down.
    BirdsEye,
    /// On an arm's wrist, looking down past the gripper.
    Wrist(ArmSide),
}
