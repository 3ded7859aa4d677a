//! Poses between crease's table frame (metres, the gripper's heading as yaw about +z) and an
//! arm's base frame as its controller takes them (millimetres; roll, pitch, yaw in radians with
//! R = Rz(yaw) Ry(pitch) Rx(roll)). crease's grippers point straight down: roll π, pitch 0.

use rig::EePose;
use rig::pose::angle_difference;

/// Where an arm's base stands in the table frame (a rig file's `base`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BasePose {
    /// The base's origin, table frame, metres.
    pub position: [f64; 3],
    /// The base's rotation about +z, radians.
    pub yaw: f64,
}

impl BasePose {
    /// A table-frame pose as the controller's base-frame target, pointing down.
    pub fn to_base(&self, pose: &EePose) -> [f32; 6] {
        let d = [0, 1, 2].map(|k| pose.position[k] - self.position[k]);
        let (sin, cos) = (-self.yaw).sin_cos();
        let local = [cos * d[0] - sin * d[1], sin * d[0] + cos * d[1], d[2]];
        let yaw = wrap(pose.yaw - self.yaw);
        [
            (local[0] * 1000.0) as f32,
            (local[1] * 1000.0) as f32,
            (local[2] * 1000.0) as f32,
            std::f32::consts::PI,
            0.0,
            yaw as f32,
        ]
    }

    /// A base-frame TCP pose the controller reports, in the table frame. The heading is the
    /// tool's x axis projected on the table, so a slightly tilted tool still reads right.
    pub fn to_table(&self, tcp: [f32; 6]) -> EePose {
        let local = [0, 1, 2].map(|k| tcp[k] as f64 / 1000.0);
        let (sin, cos) = self.yaw.sin_cos();
        let position = [
            self.position[0] + cos * local[0] - sin * local[1],
            self.position[1] + sin * local[0] + cos * local[1],
            self.position[2] + local[2],
        ];
        let (pitch, yaw) = (tcp[4] as f64, tcp[5] as f64);
        // The first column of Rz(yaw) Ry(pitch) Rx(roll) is the tool's x axis.
        let heading = (yaw.sin() * pitch.cos()).atan2(yaw.cos() * pitch.cos());
        EePose {
            position,
            yaw: wrap(heading + self.yaw),
        }
    }
}

fn wrap(angle: f64) -> f64 {
    angle_difference(angle, 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    /// The right arm of the paper's rig: at the table's right edge, facing the table (-x).
    const RIGHT: BasePose = BasePose {
        position: [0.55, 0.0, 0.0],
        yaw: PI,
    };

    #[test]
    fn a_table_pose_becomes_millimetres_in_the_base_frame_pointing_down() {
        let target = EePose::new(0.25, 0.1, 0.05, PI);
        let tcp = RIGHT.to_base(&target);
        let expected = [300.0, -100.0, 50.0, std::f32::consts::PI, 0.0, 0.0];
        for k in 0..6 {
            assert!((tcp[k] - expected[k]).abs() < 1e-3, "{tcp:?}");
        }
    }

    #[test]
    fn the_two_conversions_invert_each_other() {
        let base = BasePose {
            position: [-0.5, 0.2, 0.03],
            yaw: 0.4,
        };
        for pose in [
            EePose::new(0.1, -0.2, 0.15, 0.3),
            EePose::new(-0.3, 0.25, 0.0, -2.9),
        ] {
            let back = base.to_table(base.to_base(&pose));
            for k in 0..3 {
                assert!(
                    (back.position[k] - pose.position[k]).abs() < 1e-6,
                    "{back:?}"
                );
            }
            assert!(
                angle_difference(back.yaw, pose.yaw).abs() < 1e-6,
                "{back:?}"
            );
        }
        // And from the controller's side: a reported pose survives the round trip.
        let reported = [120.0, -40.0, 80.0, std::f32::consts::PI, 0.0, 1.0];
        let again = base.to_base(&base.to_table(reported));
        for k in 0..6 {
            assert!((again[k] - reported[k]).abs() < 1e-3, "{again:?}");
        }
    }
}
