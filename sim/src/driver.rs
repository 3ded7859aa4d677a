//! The simulated rig as the control loop drives it ([`rig::Rig`]): physics in whole control
//! periods, every camera once per frame period, and the task's progress and scripted expert for
//! the auto-takeover supervisor ([`rig::task`]).
//!
//! The expert, the scorer and the grasp model count in seconds, so a loop may drive the rig at
//! any rate; its physics then runs in periods of [`SimOptions::control_rate_hz`] (50 Hz by
//! default, a real rig's rate), and its cameras deliver at [`crate::CAMERA_RATE_HZ`].

use std::cell::RefCell;

use rig::task::{Demonstrator, ScoredTask, TaskProgress};
use rig::{
    CameraFrame, Rig, RigCommand, RigDescription, RigError, RigFault, RigState, Robot, SafeCommand,
};

#[cfg(doc)]
use crate::SimOptions;
use crate::{Expert, SimRig};

/// A [`SimRig`] as the control loop drives it.
pub struct SimDriver {
    rig: SimRig,
    next_capture_ns: u64,
    /// Time owed to the physics, run in whole control periods so that a real-time loop's
    /// uneven ticks still step the cloth by the period it is tuned for.
    pending_s: f64,
    /// A camera the simulator could not render, until the operator clears it.
    render_fault: Option<RigFault>,
    /// The scripted expert a session asked the rig to carry ([`SimDriver::restart_expert`]).
    /// The rig owns its plan so that a session holding the rig only as a trait object can
    /// ask it for commands; only the control thread touches it.
    carried_expert: RefCell<Option<Expert>>,
}

impl SimDriver {
    /// Drives `rig`.
    pub fn new(rig: SimRig) -> Self {
        SimDriver {
            rig,
            next_capture_ns: 0,
            pending_s: 0.0,
            render_fault: None,
            carried_expert: RefCell::new(None),
        }
    }

    /// Plans a fresh run of the task's scripted expert from the scene as it is now, carried by
    /// the rig.
    pub fn restart_expert(&self) {
        *self.carried_expert.borrow_mut() = Some(Expert::new(self.rig.task(), self.rig.seed()));
    }

    /// The carried expert's command now; `None` before [`SimDriver::restart_expert`].
    pub fn expert_command(&self) -> Option<RigCommand> {
        let mut expert = self.carried_expert.borrow_mut();
        expert.as_mut().map(|expert| expert.act(&self.rig))
    }

    /// Whether the carried expert has nothing left to do (or none was started).
    pub fn expert_done(&self) -> bool {
        let expert = self.carried_expert.borrow();
        expert
            .as_ref()
            .is_none_or(|expert| expert.is_done(&self.rig))
    }

    /// The simulated rig (score, landmarks, cloth).
    pub fn sim(&self) -> &SimRig {
        &self.rig
    }

    /// The simulated rig, taken back.
    pub fn into_sim(self) -> SimRig {
        self.rig
    }
}

impl Robot for SimDriver {
    fn description(&self) -> &RigDescription {
        self.rig.description()
    }

    fn read_state(&mut self) -> Result<RigState, RigError> {
        self.rig.read_state()
    }

    fn send(&mut self, command: &SafeCommand) -> Result<(), RigError> {
        self.rig.send(command)
    }
}

impl Rig for SimDriver {
    fn advance(&mut self, dt_s: f64) {
        let period = self.rig.control_period_s();
        self.pending_s += dt_s;
        // A little slack so a real-time tick that comes a hair early still steps.
        while self.pending_s >= period * 0.98 {
            self.rig.advance(period);
            self.pending_s -= period;
        }
    }

    fn landmarks(&self) -> Vec<(String, [f64; 3])> {
        self.rig.landmarks()
    }

    fn capture(&mut self) -> Result<Vec<CameraFrame>, RigError> {
        let now = self.rig.time_ns();
        if now < self.next_capture_ns {
            return Ok(Vec::new());
        }
        let fps = self
            .rig
            .description()
            .cameras
            .iter()
            .map(|c| c.fps)
            .fold(0.0, f64::max);
        let period_ns = if fps > 0.0 {
            (1e9 / fps) as u64
        } else {
            u64::MAX
        };
        // Stay on the frame grid, skipping frames if the loop fell behind.
        self.next_capture_ns = (now / period_ns.max(1) + 1).saturating_mul(period_ns);
        match self.rig.render_all() {
            Ok(frames) => Ok(frames),
            // A fault the loop latches its e-stop on, not a panic of the control thread.
            Err(fault) => {
                self.render_fault = Some(fault);
                Ok(Vec::new())
            }
        }
    }

    fn faults(&self) -> Vec<RigFault> {
        self.render_fault.iter().cloned().collect()
    }

    /// Renders again from the next frame on; a camera that still cannot faults again.
    fn clear_faults(&mut self) -> Result<(), RigError> {
        self.render_fault = None;
        Ok(())
    }
}

impl ScoredTask for SimDriver {
    fn progress(&self) -> TaskProgress {
        let report = self.rig.score();
        TaskProgress {
            step: report.current_step,
            score: report.score,
            wrong_lifts: report.wrong_lifts,
            last_wrong_lift: report.last_wrong_lift,
        }
    }
}

impl Demonstrator<SimDriver> for Expert {
    fn act(&mut self, rig: &SimDriver) -> Option<RigCommand> {
        Some(Expert::act(self, &rig.rig))
    }

    fn is_done(&self, rig: &SimDriver) -> bool {
        Expert::is_done(self, &rig.rig)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Expert, SimOptions};
    use std::sync::Arc;
    use std::time::Instant;
    use teleop::arbiter::TickContext;
    use teleop::calibration::Calibration;
    use teleop::clutch::{Clutch, ClutchConfig};
    use teleop::control::{ControlLoop, LoopConfig, Pacing};
    use teleop::operator::QuestOperator;
    use teleop::quest::{ControllerPose, HeadsetState};
    use teleop::slot::LatestSlot;
    use teleop::supervisor::{AutoTakeover, AutoTakeoverConfig};
    use teleop::takeover::TakeoverReason;

    fn task() -> crate::Task {
        crate::TaskLibrary::load_default()
            .unwrap()
            .task("trousers", "pref_1")
            .unwrap()
    }

    /// The loop rate of these tests, Hz.
    const RATE_HZ: f64 = crate::DEFAULT_CONTROL_RATE_HZ;

    /// Ticks of the test loop in `seconds`.
    fn ticks(seconds: f64) -> usize {
        (seconds * RATE_HZ).round() as usize
    }

    /// A policy that goes for the wrong hem: trousers/pref_1 picks hem_left first, this one
    /// grasps and lifts hem_right. Each plan segment: right gripper position, gripper, seconds.
    struct WrongHem {
        plan: std::collections::VecDeque<([f64; 3], f64)>,
    }

    impl WrongHem {
        fn new(hem: [f64; 3]) -> Self {
            let (x, y) = (hem[0], hem[1]);
            let segments = [
                ([x, y, 0.05], 1.0, 1.5),
                ([x, y, 0.0], 1.0, 0.8),
                ([x, y, 0.0], 0.0, 0.5),
                ([x, y, 0.12], 0.0, 3.0),
            ];
            WrongHem {
                plan: segments
                    .into_iter()
                    .flat_map(|(p, g, s)| std::iter::repeat_n((p, g), ticks(s)))
                    .collect(),
            }
        }
    }

    impl teleop::arbiter::PolicySource<SimDriver> for WrongHem {
        fn act(
            &mut self,
            context: &TickContext<'_, SimDriver>,
        ) -> Result<Option<rig::RigCommand>, teleop::arbiter::SourceError> {
            let Some((p, gripper)) = self.plan.pop_front() else {
                return Ok(None);
            };
            let mut command = rig::RigCommand::hold(context.state);
            command.arms.right.target = rig::EePose::new(p[0], p[1], p[2], std::f64::consts::PI);
            command.arms.right.gripper = gripper;
            Ok(Some(command))
        }

        fn discard_pending(&mut self) {
            self.plan.clear();
        }
    }

    #[test]
    fn a_wrong_lift_hands_control_to_the_expert_at_once() {
        let task = task();
        let mut sim = SimRig::new(&task, 2, SimOptions::default());
        sim.set_grasp_chances(crate::GraspChances {
            miss: 0.0,
            slip: 0.0,
            slip_few: 0.0,
            slip_jerk: 0.0,
            slip_acceleration: 1e9,
        });
        let hem = sim
            .landmarks()
            .iter()
            .find(|(name, _)| name == "hem_right")
            .unwrap()
            .1;
        let supervisor = AutoTakeover::new(Expert::new(&task, 2), AutoTakeoverConfig::default());
        let mut control = ControlLoop::new(
            SimDriver::new(sim),
            LoopConfig::fixed_periods(RATE_HZ, Pacing::Stepped),
        )
        .with_policy(Box::new(WrongHem::new(hem)))
        .with_operator(Box::new(supervisor));
        let took_over_at = (0..ticks(6.0))
            .find(|_| control.tick().unwrap().controller == rig::ControlSource::Operator);
        // Within 6 s, well before the stall clock (8 s), and before the end.
        took_over_at.expect("the expert takes over");
        assert!(!control.rig().sim().is_done());
        let segment = &control.segments()[0];
        assert_eq!(segment.reason, TakeoverReason::WentWrong);
        assert!(segment.detail.contains("hem_right"), "{}", segment.detail);
        assert_eq!(control.rig().sim().score().wrong_lifts, 1);
    }

    #[test]
    fn a_camera_that_cannot_render_latches_the_loop_instead_of_panicking_it() {
        let mut task = task();
        task.garment.cameras.push("ceiling".into());
        let rig = SimDriver::new(SimRig::new(&task, 1, SimOptions::default()));
        let mut control =
            ControlLoop::new(rig, LoopConfig::fixed_periods(RATE_HZ, Pacing::Stepped));
        control.tick().unwrap();
        let reason = control.estop_reason().expect("latched").to_string();
        assert!(
            reason.contains("ceiling camera") && reason.contains("no camera `ceiling`"),
            "{reason}"
        );
        // Cleared, it renders again and faults again while the camera is still missing.
        control.clear_estop();
        for _ in 0..ticks(0.5) {
            control.tick().unwrap();
        }
        assert!(control.estop_reason().is_some());
    }

    #[test]
    fn the_headset_moves_the_simulated_arm() {
        let slot = Arc::new(LatestSlot::new(HeadsetState::default()));
        let operator = QuestOperator::new(
            slot.clone(),
            Clutch::new(ClutchConfig::default(), Calibration::default()),
            None,
        );
        let rig = SimDriver::new(SimRig::new(&task(), 1, SimOptions::default()));
        let mut control =
            ControlLoop::new(rig, LoopConfig::fixed_periods(RATE_HZ, Pacing::Stepped))
                .with_operator(Box::new(operator));
        let start = control.rig().sim().state().arms.right.pose.position;
        let n = ticks(3.0);
        for k in 0..n {
            slot.update(|h| {
                h.client = Some("127.0.0.1:1".parse().unwrap());
                h.hands.right.pose = Some(ControllerPose {
                    // 0.15 m in 3 s.
                    position: [0.15 * k as f64 / n as f64, 1.0, 0.0],
                    orientation: [0.0, 0.0, 0.0, 1.0],
                    received: Instant::now(),
                });
                h.hands.right.inputs.press_middle = 1.0;
            });
            let summary = control.tick().unwrap();
            assert!(summary.operator_engaged);
        }
        let end = control.rig().sim().state().arms.right.pose.position;
        assert!(end[0] - start[0] > 0.1, "{start:?} -> {end:?}");
        assert!((end[1] - start[1]).abs() < 0.01, "{start:?} -> {end:?}");
        assert_eq!(
            control.rig().sim().time_ns(),
            3_000_000_000,
            "{n} ticks of {RATE_HZ} Hz"
        );
    }
}
