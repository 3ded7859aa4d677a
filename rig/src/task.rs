//! What a supervisor needs from a rig that scores its own task (the simulated rig): how far the
//! task has come, and a demonstrator that can do the rest. Real rigs have neither; the traits
//! keep the control loop's crate free of the simulator.

use serde::{Deserialize, Serialize};

use crate::ArmSide;
use crate::state::RigCommand;

/// How far the task on the table has come.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskProgress {
    /// The step being worked on (0-based); the number of steps once complete.
    pub step: usize,
    /// The task's score so far, 0..1.
    pub score: f64,
    /// Landmarks lifted out of the preference's order so far.
    pub wrong_lifts: usize,
    /// The newest of them.
    pub last_wrong_lift: Option<WrongLift>,
}

/// A landmark lifted out of the preference's order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WrongLift {
    pub arm: ArmSide,
    /// The landmarks lifted, in words.
    pub lifted: String,
    /// The step (0-based) being worked on.
    pub step: usize,
    /// What that step wanted the arm to pick.
    pub expected: String,
}

impl std::fmt::Display for WrongLift {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} lifted {}, but step {} wants {}",
            self.arm,
            self.lifted,
            self.step + 1,
            self.expected
        )
    }
}

/// A rig that scores the task on it.
pub trait ScoredTask {
    /// The progress now.
    fn progress(&self) -> TaskProgress;
}

/// A scripted demonstrator of the task on rig `R`.
pub trait Demonstrator<R>: Send {
    /// What it would command now; `None` when it cannot command this rig (the rig is not the
    /// one it was made for), so the rig holds.
    fn act(&mut self, rig: &R) -> Option<RigCommand>;
    /// Whether it has nothing left to do (the task is complete or has ended).
    fn is_done(&self, rig: &R) -> bool;
}
