//! A planner that behaves like a chunked policy without a network: each "inference" plans a
//! chunk of actions from the current state towards the next waypoint. It stands in for the
//! diffusion policy where the learned behaviour does not matter (the takeover benchmark, loop
//! tests, dry runs of a rig), and counts inferences and discarded chunks so takeover can be
//! checked.

use std::collections::VecDeque;

use rig::{ArmSide, PerArm, RigCommand};

use crate::arbiter::{PolicySource, SourceError, TickContext};

/// Cycles one arm through waypoints, planning `horizon` actions per inference.
#[derive(Debug, Clone)]
pub struct WaypointPolicy {
    arm: ArmSide,
    waypoints: Vec<[f64; 3]>,
    next: usize,
    /// Metres per action.
    step_m: f64,
    horizon: usize,
    chunk: VecDeque<RigCommand>,
    /// Inferences run so far.
    pub inferences: u64,
    /// Chunks discarded before they were used up.
    pub discarded: u64,
}

impl WaypointPolicy {
    /// Drives `arm` through `waypoints` (rig frame, metres) at `step_m` per action.
    pub fn new(arm: ArmSide, waypoints: Vec<[f64; 3]>, step_m: f64, horizon: usize) -> Self {
        assert!(
            !waypoints.is_empty() && horizon > 0,
            "a plan needs waypoints and a horizon"
        );
        WaypointPolicy {
            arm,
            waypoints,
            next: 0,
            step_m,
            horizon,
            chunk: VecDeque::new(),
            inferences: 0,
            discarded: 0,
        }
    }

    /// Plans a chunk from `start`, moving on to the next waypoint when one is reached.
    fn infer(&mut self, start: &RigCommand) {
        self.inferences += 1;
        let mut current = *start;
        for _ in 0..self.horizon {
            let arm = current.arms.get_mut(self.arm);
            let goal = self.waypoints[self.next];
            let to = rig::pose::sub(goal, arm.target.position);
            let distance = rig::pose::norm(to);
            if distance <= self.step_m {
                arm.target.position = goal;
                self.next = (self.next + 1) % self.waypoints.len();
            } else {
                for (p, d) in arm.target.position.iter_mut().zip(to) {
                    *p += d / distance * self.step_m;
                }
            }
            self.chunk.push_back(current);
        }
    }
}

impl<R> PolicySource<R> for WaypointPolicy {
    fn act(&mut self, context: &TickContext<'_, R>) -> Result<Option<RigCommand>, SourceError> {
        if self.chunk.is_empty() {
            let start = RigCommand {
                arms: PerArm::default()
                    .map(|side, _: &()| rig::ArmCommand::hold(context.state.arms.get(side))),
            };
            self.infer(&start);
        }
        Ok(self.chunk.pop_front())
    }

    fn discard_pending(&mut self) {
        if !self.chunk.is_empty() {
            self.discarded += 1;
            self.chunk.clear();
        }
    }
}
