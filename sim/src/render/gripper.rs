//! What a gripper looks like: a wrist, a palm and two parallel fingers, as boxes in the gripper's
//! frame, placed by its end-effector pose.

use rig::EePose;

use super::math::{Vec3, add, scale};

/// The jaw gap, metres, between the fingers of a fully open gripper (opening 1); closed is 0.
pub const MAX_JAW_GAP_M: f32 = 0.07;

/// Finger length from the tool centre point (the fingertips) up to the palm, metres.
pub const FINGER_LENGTH_M: f32 = 0.05;

const FINGER_WIDTH_M: f32 = 0.02;
const FINGER_THICKNESS_M: f32 = 0.01;
const PALM_HEIGHT_M: f32 = 0.03;
const PALM_HALF_WIDTH_M: f32 = 0.05;
const PALM_HALF_DEPTH_M: f32 = 0.025;
const WRIST_HALF_SIZE_M: f32 = 0.025;
const WRIST_TOP_M: f32 = 0.22;

const FINGER_COLOUR: [f32; 3] = [55.0, 55.0, 62.0];
const PALM_COLOUR: [f32; 3] = [175.0, 175.0, 182.0];
const WRIST_COLOUR: [f32; 3] = [120.0, 124.0, 135.0];

/// A gripper's frame: origin at the tool centre point between the fingertips, x forward along the
/// yaw, y to the left, z up (the grippers point straight down).
#[derive(Debug, Clone, Copy)]
pub(crate) struct GripperFrame {
    origin: Vec3,
    forward: Vec3,
    left: Vec3,
}

impl GripperFrame {
    pub(crate) fn new(pose: &EePose) -> Self {
        let (sin, cos) = (pose.yaw as f32).sin_cos();
        GripperFrame {
            origin: pose.position.map(|v| v as f32),
            forward: [cos, sin, 0.0],
            left: [-sin, cos, 0.0],
        }
    }

    /// A point given in the gripper's frame, in the rig frame.
    pub(crate) fn world_point(&self, local: Vec3) -> Vec3 {
        add(self.origin, self.world_direction(local))
    }

    /// A direction given in the gripper's frame, in the rig frame.
    pub(crate) fn world_direction(&self, local: Vec3) -> Vec3 {
        add(
            add(scale(self.forward, local[0]), scale(self.left, local[1])),
            [0.0, 0.0, local[2]],
        )
    }
}

/// An axis-aligned box in a gripper's frame with its unlit colour.
#[derive(Debug, Clone, Copy)]
pub(crate) struct PartBox {
    pub(crate) min: Vec3,
    pub(crate) max: Vec3,
    pub(crate) colour: [f32; 3],
}

/// The boxes that draw a gripper whose opening is `opening` (0 closed .. 1 open; clamped).
pub(crate) fn parts(opening: f32) -> [PartBox; 4] {
    let half_gap = 0.5 * MAX_JAW_GAP_M * opening.clamp(0.0, 1.0);
    let finger = |side: f32| {
        let inner = side * half_gap;
        let outer = side * (half_gap + FINGER_THICKNESS_M);
        PartBox {
            min: [-0.5 * FINGER_WIDTH_M, inner.min(outer), 0.0],
            max: [0.5 * FINGER_WIDTH_M, inner.max(outer), FINGER_LENGTH_M],
            colour: FINGER_COLOUR,
        }
    };
    let palm_top = FINGER_LENGTH_M + PALM_HEIGHT_M;
    [
        finger(1.0),
        finger(-1.0),
        PartBox {
            min: [-PALM_HALF_DEPTH_M, -PALM_HALF_WIDTH_M, FINGER_LENGTH_M],
            max: [PALM_HALF_DEPTH_M, PALM_HALF_WIDTH_M, palm_top],
            colour: PALM_COLOUR,
        },
        PartBox {
            min: [-WRIST_HALF_SIZE_M, -WRIST_HALF_SIZE_M, palm_top],
            max: [WRIST_HALF_SIZE_M, WRIST_HALF_SIZE_M, WRIST_TOP_M],
            colour: WRIST_COLOUR,
        },
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_frame_turns_with_the_yaw() {
        let frame = GripperFrame::new(&EePose::new(1.0, 2.0, 3.0, std::f64::consts::FRAC_PI_2));
        let p = frame.world_point([0.1, 0.2, 0.3]);
        let expected = [1.0 - 0.2, 2.0 + 0.1, 3.3];
        for i in 0..3 {
            assert!((p[i] - expected[i]).abs() < 1e-6, "{p:?}");
        }
    }

    #[test]
    fn opening_widens_the_jaw_up_to_its_limit() {
        let gap = |opening: f32| {
            let [left, right, ..] = parts(opening);
            left.min[1] - right.max[1]
        };
        assert!(gap(0.0).abs() < 1e-7);
        assert!((gap(0.5) - 0.5 * MAX_JAW_GAP_M).abs() < 1e-7);
        assert!((gap(3.0) - MAX_JAW_GAP_M).abs() < 1e-7);
    }
}
