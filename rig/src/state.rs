//! Measured arm state and commanded arm targets, per arm and for the whole rig.

use serde::{Deserialize, Serialize};

use crate::pose::{ArmSide, EePose, PerArm};

/// Length of the rig's action and state vectors: per arm x, y, z, yaw, gripper, left first.
pub const ACTION_DIM: usize = 10;

/// The names of the action and state vectors' entries, in order.
pub const VECTOR_NAMES: [&str; ACTION_DIM] = [
    "left_x",
    "left_y",
    "left_z",
    "left_yaw",
    "left_gripper",
    "right_x",
    "right_y",
    "right_z",
    "right_yaw",
    "right_gripper",
];

/// What one arm reports about itself.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ArmState {
    /// Measured end-effector pose.
    pub pose: EePose,
    /// Measured gripper opening: 0 closed, 1 fully open.
    pub gripper: f64,
}

/// The absolute Cartesian target for one arm.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ArmCommand {
    /// Target end-effector pose.
    pub target: EePose,
    /// Target gripper opening: 0 closed, 1 fully open.
    pub gripper: f64,
}

impl ArmCommand {
    /// The command that keeps an arm where it is measured to be.
    pub fn hold(state: &ArmState) -> Self {
        ArmCommand {
            target: state.pose,
            gripper: state.gripper,
        }
    }

    /// Whether every number is finite.
    pub fn is_finite(&self) -> bool {
        self.target.is_finite() && self.gripper.is_finite()
    }
}

/// The measured state of the whole rig at one instant.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct RigState {
    /// When the state was measured, in nanoseconds on the rig's clock.
    pub time_ns: u64,
    pub arms: PerArm<ArmState>,
}

impl RigState {
    /// The state as the 10-D vector the policy sees (per arm x, y, z, yaw, gripper).
    pub fn to_vector(&self) -> [f64; ACTION_DIM] {
        let mut v = [0.0; ACTION_DIM];
        for side in ArmSide::BOTH {
            let arm = self.arms.get(side);
            write_arm(&mut v, side, &arm.pose, arm.gripper);
        }
        v
    }
}

/// Targets for both arms, issued together so bimanual actions stay synchronised.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct RigCommand {
    pub arms: PerArm<ArmCommand>,
}

impl RigCommand {
    /// The command that keeps the whole rig where it is measured to be.
    pub fn hold(state: &RigState) -> Self {
        RigCommand {
            arms: state.arms.map(|_, arm| ArmCommand::hold(arm)),
        }
    }

    /// The command as the 10-D action vector (per arm x, y, z, yaw, gripper, left first).
    pub fn to_vector(&self) -> [f64; ACTION_DIM] {
        let mut v = [0.0; ACTION_DIM];
        for side in ArmSide::BOTH {
            let arm = self.arms.get(side);
            write_arm(&mut v, side, &arm.target, arm.gripper);
        }
        v
    }

    /// A command from a 10-D action vector.
    pub fn from_vector(v: &[f64; ACTION_DIM]) -> Self {
        let arm = |side: ArmSide| {
            let o = side.index() * 5;
            ArmCommand {
                target: EePose::new(v[o], v[o + 1], v[o + 2], v[o + 3]),
                gripper: v[o + 4],
            }
        };
        RigCommand {
            arms: PerArm {
                left: arm(ArmSide::Left),
                right: arm(ArmSide::Right),
            },
        }
    }
}

fn write_arm(v: &mut [f64; ACTION_DIM], side: ArmSide, pose: &EePose, gripper: f64) {
    let o = side.index() * 5;
    v[o..o + 3].copy_from_slice(&pose.position);
    v[o + 3] = pose.yaw;
    v[o + 4] = gripper;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn action_vector_round_trips_left_first() {
        let v = [1.0, 2.0, 3.0, 0.1, 0.5, -1.0, -2.0, 0.3, -0.2, 1.0];
        let command = RigCommand::from_vector(&v);
        assert_eq!(command.arms.left.target.position, [1.0, 2.0, 3.0]);
        assert_eq!(command.arms.right.gripper, 1.0);
        assert_eq!(command.to_vector(), v);
    }
}

/// Who commands the rig on a tick, from the control loop to the episode file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ControlSource {
    /// The live policy.
    Policy,
    /// A person (headset or keyboard) or, in simulation, the scripted expert standing in for one.
    Operator,
    /// Nobody: the rig holds.
    Hold,
}

impl ControlSource {
    /// The source as a word, for logs and viewers.
    pub fn as_str(self) -> &'static str {
        match self {
            ControlSource::Policy => "policy",
            ControlSource::Operator => "operator",
            ControlSource::Hold => "hold",
        }
    }
}

/// Which part of a recorded episode something uses: all of it, or one segment of a rollout
/// under one control source (segments are counted from 0 in time order, per source).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum EpisodePart {
    /// The whole episode (a demonstration).
    Whole,
    /// Takeover segment `k`: the operator in control.
    Takeover(usize),
    /// Policy segment `k`: the policy in control, before, between or after the takeovers.
    Policy(usize),
}
