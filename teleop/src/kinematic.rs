//! An ideal rig: two arms that reach every filtered target at once and no cameras. It stands
//! in for hardware where the arm's own dynamics do not matter (the teleop benchmark, loop tests,
//! dry runs of a headset set-up) and accepts only [`SafeCommand`]s like any rig.

use rig::{
    ArmDescription, ArmState, CameraFrame, MotionLimits, PerArm, Rig, RigDescription, RigError,
    RigState, Robot, SafeCommand, WorkspaceBox,
};

/// Arms that track commands exactly.
#[derive(Debug, Clone)]
pub struct KinematicRig {
    description: RigDescription,
    state: RigState,
    commands_received: u64,
}

impl KinematicRig {
    /// A rig of this description with both arms at rest at `start`.
    pub fn new(description: RigDescription, start: PerArm<ArmState>) -> Self {
        KinematicRig {
            description,
            state: RigState {
                time_ns: 0,
                arms: start,
            },
            commands_received: 0,
        }
    }

    /// A table-top pair like the simulated rig's: arms 0.6 m apart, 0.5 m/s, 50 Hz.
    pub fn tabletop() -> Self {
        let arm = |x: f64| ArmDescription {
            model: "kinematic".into(),
            base: [x, -0.35, 0.0],
            workspace: WorkspaceBox {
                min: [-0.5, -0.35, 0.0],
                max: [0.5, 0.35, 0.4],
            },
            limits: MotionLimits {
                max_speed: 0.5,
                max_acceleration: 4.0,
                max_yaw_rate: 2.0,
                max_gripper_rate: 4.0,
            },
        };
        let description = RigDescription {
            name: "kinematic".into(),
            arms: PerArm {
                left: arm(-0.3),
                right: arm(0.3),
            },
            cameras: Vec::new(),
            control_rate_hz: 50.0,
        };
        let rest = |x: f64| ArmState {
            pose: rig::EePose::new(x, 0.0, 0.15, 0.0),
            gripper: 1.0,
        };
        KinematicRig::new(
            description,
            PerArm {
                left: rest(-0.2),
                right: rest(0.2),
            },
        )
    }

    /// How many commands the rig has been sent.
    pub fn commands_received(&self) -> u64 {
        self.commands_received
    }
}

impl Robot for KinematicRig {
    fn description(&self) -> &RigDescription {
        &self.description
    }

    fn read_state(&mut self) -> Result<RigState, RigError> {
        Ok(self.state)
    }

    fn send(&mut self, command: &SafeCommand) -> Result<(), RigError> {
        let command = command.command();
        for side in rig::ArmSide::BOTH {
            let target = command.arms.get(side);
            *self.state.arms.get_mut(side) = ArmState {
                pose: target.target,
                gripper: target.gripper,
            };
        }
        self.commands_received += 1;
        Ok(())
    }
}

impl Rig for KinematicRig {
    fn advance(&mut self, dt_s: f64) {
        self.state.time_ns += (dt_s * 1e9) as u64;
    }

    fn capture(&mut self) -> Result<Vec<CameraFrame>, RigError> {
        Ok(Vec::new())
    }
}
