//! The clutch between controllers and arms: holding a hand's grip engages its arm. On every
//! engage the controller pose and the arm's commanded pose are re-anchored, so the arm moves by
//! the controller's displacement since the engage and never jumps; releasing holds the arm where
//! it was commanded. The trigger drives the gripper only while engaged.

use serde::{Deserialize, Serialize};

use rig::{ArmCommand, ArmSide, EePose, PerArm, RigCommand};

use crate::calibration::Calibration;
use crate::quest::{ControllerPose, Hand, HeadsetState};

/// Which hand drives which arm and how the grip is read.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClutchConfig {
    /// The hand that drives each arm; `None` leaves an arm to nobody.
    pub hand_for_arm: PerArm<Option<Hand>>,
    /// Grip above this engages.
    pub engage_at: f32,
    /// Grip below this releases (below `engage_at`, so a wavering grip does not chatter).
    pub release_at: f32,
}

impl Default for ClutchConfig {
    /// Right hand drives the right arm, left the left; engage above 0.6, release below 0.4.
    fn default() -> Self {
        ClutchConfig {
            hand_for_arm: PerArm {
                left: Some(Hand::Left),
                right: Some(Hand::Right),
            },
            engage_at: 0.6,
            release_at: 0.4,
        }
    }
}

/// What the clutch produced this tick.
#[derive(Debug, Clone, PartialEq)]
pub struct ClutchOutput {
    /// Targets for both arms: engaged arms follow their hand, the others hold.
    pub command: RigCommand,
    /// Which arms are engaged now.
    pub engaged: PerArm<bool>,
    /// Arms that engaged this tick.
    pub engaged_now: Vec<ArmSide>,
}

impl ClutchOutput {
    /// Whether any arm is engaged.
    pub fn any_engaged(&self) -> bool {
        self.engaged.left || self.engaged.right
    }
}

/// Per-arm clutch state.
#[derive(Debug, Clone)]
pub struct Clutch {
    config: ClutchConfig,
    calibration: Calibration,
    anchors: PerArm<Option<Anchor>>,
}

/// The controller and arm poses captured at engage.
#[derive(Debug, Clone, Copy)]
struct Anchor {
    controller: ControllerPose,
    arm: EePose,
}

impl Clutch {
    /// A released clutch.
    pub fn new(config: ClutchConfig, calibration: Calibration) -> Self {
        Clutch {
            config,
            calibration,
            anchors: PerArm::default(),
        }
    }

    /// The hand mapping and thresholds in use.
    pub fn config(&self) -> &ClutchConfig {
        &self.config
    }

    /// The calibration in use.
    pub fn calibration(&self) -> &Calibration {
        &self.calibration
    }

    /// Releases every arm (e.g. when the headset disconnects or the e-stop latches): the next
    /// engage re-anchors.
    pub fn release_all(&mut self) {
        self.anchors = PerArm::default();
    }

    /// One tick: reads both hands and the targets currently commanded to the rig (the last
    /// filtered command, which is where an engage must start from to avoid a jump).
    pub fn update(&mut self, headset: &HeadsetState, commanded: &RigCommand) -> ClutchOutput {
        let mut output = ClutchOutput {
            command: *commanded,
            engaged: PerArm::default(),
            engaged_now: Vec::new(),
        };
        for arm in ArmSide::BOTH {
            let hand = self
                .config
                .hand_for_arm
                .get(arm)
                .map(|hand| headset.hands.get(hand));
            let current = *commanded.arms.get(arm);
            let anchor = self.anchors.get_mut(arm);
            let (pose, grip, trigger) = match hand {
                Some(h) => (h.pose, h.inputs.press_middle, h.inputs.press_index),
                None => (None, 0.0, 0.0),
            };
            let held = match anchor {
                Some(_) => grip >= self.config.release_at,
                None => grip > self.config.engage_at,
            };
            let Some(pose) = pose.filter(|_| held) else {
                *anchor = None;
                continue;
            };
            let anchored = *anchor.get_or_insert_with(|| {
                output.engaged_now.push(arm);
                Anchor {
                    controller: pose,
                    arm: current.target,
                }
            });
            *output.engaged.get_mut(arm) = true;
            let moved = [0, 1, 2].map(|i| pose.position[i] - anchored.controller.position[i]);
            let moved = self.calibration.map_vector(moved);
            let yaw = self
                .calibration
                .yaw_change(anchored.controller.orientation, pose.orientation);
            *output.command.arms.get_mut(arm) = ArmCommand {
                target: EePose {
                    position: [0, 1, 2].map(|i| anchored.arm.position[i] + moved[i]),
                    yaw: anchored.arm.yaw + yaw,
                },
                // Trigger pressed closes the gripper: 1 open, 0 closed.
                gripper: 1.0 - f64::from(trigger.clamp(0.0, 1.0)),
            };
        }
        output
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::quest::HandState;
    use std::time::Instant;

    fn headset(position: [f64; 3], grip: f32, trigger: f32) -> HeadsetState {
        let mut h = HeadsetState::default();
        h.hands.right = HandState {
            pose: Some(ControllerPose {
                position,
                orientation: [0.0, 0.0, 0.0, 1.0],
                received: Instant::now(),
            }),
            inputs: crate::quest::ros1::Ovr2RosInputs {
                press_middle: grip,
                press_index: trigger,
                ..Default::default()
            },
            ..Default::default()
        };
        h
    }

    fn commanded() -> RigCommand {
        let mut c = RigCommand::default();
        c.arms.right.target = EePose::new(0.2, 0.0, 0.15, 0.1);
        c.arms.right.gripper = 1.0;
        c.arms.left.target = EePose::new(-0.2, 0.0, 0.15, 0.0);
        c
    }

    #[test]
    fn engaging_anchors_without_a_jump_and_the_arm_follows_the_displacement() {
        let mut clutch = Clutch::new(ClutchConfig::default(), Calibration::default());
        let out = clutch.update(&headset([5.0, 1.0, 3.0], 1.0, 0.0), &commanded());
        assert_eq!(out.engaged_now, vec![ArmSide::Right]);
        assert_eq!(
            out.command.arms.right.target,
            commanded().arms.right.target,
            "no jump"
        );
        // Move 10 cm right and 5 cm forward: robot +x 0.1, +y 0.05.
        let out = clutch.update(&headset([5.1, 1.0, 3.05], 1.0, 1.0), &commanded());
        let p = out.command.arms.right.target.position;
        assert!(
            (p[0] - 0.3).abs() < 1e-12
                && (p[1] - 0.05).abs() < 1e-12
                && (p[2] - 0.15).abs() < 1e-12,
            "{p:?}"
        );
        assert_eq!(
            out.command.arms.right.gripper, 0.0,
            "trigger closes while engaged"
        );
        assert_eq!(
            out.command.arms.left,
            commanded().arms.left,
            "the other arm holds"
        );
    }

    #[test]
    fn release_holds_and_re_engage_re_anchors_at_the_commanded_pose() {
        let mut clutch = Clutch::new(ClutchConfig::default(), Calibration::default());
        clutch.update(&headset([0.0, 1.0, 0.0], 1.0, 0.0), &commanded());
        let mut moved = commanded();
        moved.arms.right.target.position[0] = 0.3;
        // Grip between the thresholds keeps it engaged (hysteresis).
        assert!(
            clutch
                .update(&headset([0.1, 1.0, 0.0], 0.5, 0.0), &moved)
                .any_engaged()
        );
        let released = clutch.update(&headset([0.4, 1.0, 0.0], 0.1, 1.0), &moved);
        assert!(!released.any_engaged());
        assert_eq!(
            released.command, moved,
            "release holds; trigger ignored while released"
        );
        // Re-engage far from where the hand was: the arm stays put at the engage tick.
        let again = clutch.update(&headset([-3.0, 2.0, 1.0], 1.0, 0.0), &moved);
        assert_eq!(again.engaged_now, vec![ArmSide::Right]);
        assert_eq!(again.command.arms.right.target, moved.arms.right.target);
        assert!(
            !clutch
                .update(&headset([0.0, 1.0, 0.0], 0.5, 0.0), &moved)
                .engaged_now
                .contains(&ArmSide::Right)
        );
    }

    #[test]
    fn the_hand_to_arm_mapping_is_configurable() {
        let config = ClutchConfig {
            hand_for_arm: PerArm {
                left: Some(Hand::Right),
                right: None,
            },
            ..ClutchConfig::default()
        };
        let mut clutch = Clutch::new(config, Calibration::default());
        clutch.update(&headset([0.0, 1.0, 0.0], 1.0, 0.0), &commanded());
        let out = clutch.update(&headset([0.1, 1.0, 0.0], 1.0, 0.0), &commanded());
        assert_eq!(
            out.engaged,
            PerArm {
                left: true,
                right: false
            }
        );
        assert!((out.command.arms.left.target.position[0] + 0.1).abs() < 1e-12);
        assert_eq!(out.command.arms.right, commanded().arms.right);
    }
}
