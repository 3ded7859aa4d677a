//! The simulated rig in the control loop, and the auto-takeover supervisor that produces the
//! paper's takeover demonstrations in simulation: the scripted expert takes over when the
//! policy's progress on the preference sequence stalls or goes wrong (it lifts a landmark out of
//! order), and hands back once it has completed the step it took over in.
//!
//! The simulation's expert and scorer count in its own control periods (10 Hz,
//! [`sim::CONTROL_RATE_HZ`]), so a loop driving it runs at that rate ([`sim_loop_config`]).

use rig::{CameraFrame, RigDescription, RigError, RigState, Robot, SafeCommand};
use sim::{Expert, SimRig};

use crate::arbiter::{Operator, OperatorInput, TickContext};
use crate::control::{LoopConfig, Pacing, RigDriver};
use crate::takeover::{EngageSignal, TakeoverReason};

/// A [`SimRig`] as the control loop drives it: physics after each command, every camera once
/// per frame period.
pub struct SimDriver {
    rig: SimRig,
    next_capture_ns: u64,
    /// Time owed to the physics, run in whole control periods (the scorer and expert count in
    /// them, and the cloth solver is tuned for them).
    pending_s: f64,
}

impl SimDriver {
    /// Drives `rig`.
    pub fn new(rig: SimRig) -> Self {
        SimDriver {
            rig,
            next_capture_ns: 0,
            pending_s: 0.0,
        }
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

/// Loop settings for the simulated rig: its control rate, no early wake on input (every tick
/// is one simulated control period).
pub fn sim_loop_config(pacing: Pacing) -> LoopConfig {
    LoopConfig {
        rate_hz: sim::CONTROL_RATE_HZ,
        pacing,
        wake_on_input: false,
        ..LoopConfig::default()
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

impl RigDriver for SimDriver {
    fn advance(&mut self, dt_s: f64) {
        let period = 1.0 / sim::CONTROL_RATE_HZ;
        self.pending_s += dt_s;
        // A little slack so a real-time tick that comes a hair early still steps.
        while self.pending_s >= period * 0.98 {
            self.rig.advance(period);
            self.pending_s -= period;
        }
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
        Ok(self.rig.render_all())
    }
}

/// When the supervisor steps in (besides a wrong lift, at once).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AutoTakeoverConfig {
    /// No increase of the score for this long is a stall.
    pub stall_s: f64,
}

impl Default for AutoTakeoverConfig {
    fn default() -> Self {
        AutoTakeoverConfig { stall_s: 8.0 }
    }
}

/// The scripted expert as a supervising operator.
pub struct AutoTakeover {
    expert: Expert,
    config: AutoTakeoverConfig,
    best_score: f64,
    progress_at_ns: u64,
    /// Wrong lifts already answered.
    wrong_lifts: usize,
    /// While the expert drives: the step it took over in, and why.
    driving: Option<(usize, TakeoverReason, String)>,
}

impl AutoTakeover {
    /// Supervises with `expert` (made for the same task and seed as the rig).
    pub fn new(expert: Expert, config: AutoTakeoverConfig) -> Self {
        AutoTakeover {
            expert,
            config,
            best_score: 0.0,
            progress_at_ns: 0,
            wrong_lifts: 0,
            driving: None,
        }
    }
}

impl Operator<SimDriver> for AutoTakeover {
    fn poll(&mut self, context: &TickContext<'_, SimDriver>) -> OperatorInput {
        let sim = context.rig.sim();
        let report = sim.score();
        let now = context.now_ns;
        if let Some((step, _, _)) = &self.driving
            && (report.current_step > *step || self.expert.is_done(sim))
        {
            // The expert finished the step it took over in: hand back, with a fresh stall clock.
            self.driving = None;
            self.best_score = report.score;
            self.progress_at_ns = now;
        }
        if self.driving.is_none() {
            // A wrong lift seen while the expert drove is the expert's own business.
            let seen = self.wrong_lifts;
            self.wrong_lifts = report.wrong_lifts;
            if report.wrong_lifts > seen {
                let detail = report
                    .events
                    .iter()
                    .rev()
                    .find(|e| e.contains("but step"))
                    .cloned()
                    .unwrap_or_else(|| "a landmark lifted out of order".into());
                self.driving = Some((report.current_step, TakeoverReason::WentWrong, detail));
            } else if report.score > self.best_score + 1e-9 {
                self.best_score = report.score;
                self.progress_at_ns = now;
            } else if now.saturating_sub(self.progress_at_ns) as f64 * 1e-9 > self.config.stall_s {
                let detail = format!(
                    "no progress for {:.1} s at step {} (score {:.3})",
                    self.config.stall_s, report.current_step, report.score
                );
                self.driving = Some((report.current_step, TakeoverReason::Stalled, detail));
            }
        }
        let (engaged, reason, detail, proposal) = match &self.driving {
            Some((_, reason, detail)) => {
                (true, *reason, detail.clone(), Some(self.expert.act(sim)))
            }
            None => (false, TakeoverReason::Stalled, String::new(), None),
        };
        OperatorInput {
            signal: EngageSignal {
                engaged,
                reason,
                by: "expert".into(),
                detail,
            },
            proposal,
            received_at: None,
            safety: Vec::new(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibration::Calibration;
    use crate::clutch::{Clutch, ClutchConfig};
    use crate::control::ControlLoop;
    use crate::operator::QuestOperator;
    use crate::quest::{ControllerPose, HeadsetState};
    use crate::slot::LatestSlot;
    use std::sync::Arc;
    use std::time::Instant;

    fn task() -> sim::Task {
        sim::TaskLibrary::load_default()
            .unwrap()
            .task("trousers", "pref_1")
            .unwrap()
    }

    /// A policy that goes for the wrong hem: trousers/pref_1 picks hem_left first, this one
    /// grasps and lifts hem_right. Each plan entry: right gripper position, gripper, ticks.
    struct WrongHem {
        plan: std::collections::VecDeque<([f64; 3], f64)>,
    }

    impl WrongHem {
        fn new(hem: [f64; 3]) -> Self {
            let (x, y) = (hem[0], hem[1]);
            let segments = [
                ([x, y, 0.05], 1.0, 15),
                ([x, y, 0.0], 1.0, 8),
                ([x, y, 0.0], 0.0, 5),
                ([x, y, 0.12], 0.0, 30),
            ];
            WrongHem {
                plan: segments
                    .into_iter()
                    .flat_map(|(p, g, n)| std::iter::repeat_n((p, g), n))
                    .collect(),
            }
        }
    }

    impl crate::arbiter::PolicySource<SimDriver> for WrongHem {
        fn act(
            &mut self,
            context: &TickContext<'_, SimDriver>,
        ) -> Result<Option<rig::RigCommand>, String> {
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
        let mut sim = SimRig::new(&task, 2, sim::SimOptions::default());
        sim.set_grasp_chances(sim::GraspChances {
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
        let mut control = ControlLoop::new(SimDriver::new(sim), sim_loop_config(Pacing::Stepped))
            .with_policy(Box::new(WrongHem::new(hem)))
            .with_operator(Box::new(supervisor));
        let took_over_at = (0..60)
            .find(|_| control.tick().unwrap().controller == crate::takeover::Controller::Operator);
        // Within 60 ticks, well before the stall clock (8 s = 80 ticks), and before the end.
        took_over_at.expect("the expert takes over");
        assert!(!control.rig().sim().is_done());
        let segment = &control.segments()[0];
        assert_eq!(segment.reason, TakeoverReason::WentWrong);
        assert!(segment.detail.contains("hem_right"), "{}", segment.detail);
        assert_eq!(control.rig().sim().score().wrong_lifts, 1);
    }

    #[test]
    fn the_headset_moves_the_simulated_arm() {
        let slot = Arc::new(LatestSlot::new(HeadsetState::default()));
        let operator = QuestOperator::new(
            slot.clone(),
            Clutch::new(ClutchConfig::default(), Calibration::default()),
            None,
        );
        let rig = SimDriver::new(SimRig::new(&task(), 1, sim::SimOptions::default()));
        let mut control = ControlLoop::new(rig, sim_loop_config(Pacing::Stepped))
            .with_operator(Box::new(operator));
        let start = control
            .rig_mut()
            .read_state()
            .unwrap()
            .arms
            .right
            .pose
            .position;
        let mut frames = 0;
        for k in 0..30 {
            slot.update(|h| {
                h.client = Some("127.0.0.1:1".parse().unwrap());
                h.hands.right.pose = Some(ControllerPose {
                    position: [0.005 * k as f64, 1.0, 0.0],
                    orientation: [0.0, 0.0, 0.0, 1.0],
                    received: Instant::now(),
                });
                h.hands.right.inputs.press_middle = 1.0;
            });
            let summary = control.tick().unwrap();
            assert!(summary.operator_engaged);
            frames += control.rig_mut().capture().unwrap().len();
        }
        let end = control
            .rig_mut()
            .read_state()
            .unwrap()
            .arms
            .right
            .pose
            .position;
        assert!(end[0] - start[0] > 0.1, "{start:?} -> {end:?}");
        assert!((end[1] - start[1]).abs() < 0.01, "{start:?} -> {end:?}");
        assert_eq!(
            control.rig().sim().time_ns(),
            3_000_000_000,
            "30 ticks of 0.1 s"
        );
        let _ = frames;
    }
}
