//! The simulated rig in the control loop, and the auto-takeover supervisor that produces the
//! paper's takeover demonstrations in simulation: the scripted expert takes over when the
//! policy's progress on the preference sequence stalls or goes backwards, and hands back once it
//! has completed the step it took over in.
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

/// When the supervisor steps in.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AutoTakeoverConfig {
    /// No increase of the score for this long is a stall.
    pub stall_s: f64,
    /// A score drop larger than this (0..1 scale) means the policy is undoing progress.
    pub regression: f64,
}

impl Default for AutoTakeoverConfig {
    fn default() -> Self {
        AutoTakeoverConfig {
            stall_s: 8.0,
            regression: 0.02,
        }
    }
}

/// The scripted expert as a supervising operator.
pub struct AutoTakeover {
    expert: Expert,
    config: AutoTakeoverConfig,
    best_score: f64,
    progress_at_ns: u64,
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
            if report.score > self.best_score + 1e-9 {
                self.best_score = report.score;
                self.progress_at_ns = now;
            } else if report.score < self.best_score - self.config.regression {
                let detail = format!(
                    "score fell from {:.3} to {:.3} at step {}",
                    self.best_score, report.score, report.current_step
                );
                self.driving = Some((report.current_step, TakeoverReason::WentWrong, detail));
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
