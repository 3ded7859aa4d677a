//! What a supervisor needs from a rig that scores its own task (the simulated rig): how far the
//! task has come, and a demonstrator that can do the rest. Real rigs have neither; the traits
//! keep the control loop's crate free of the simulator.

use serde::{Deserialize, Serialize};

use crate::ArmSide;
use crate::state::RigCommand;

/// A task of the simulated rig: a garment and one of its folding preferences, written
/// `GARMENT/PREFERENCE` (e.g. `trousers/pref_1`) in rig specs, episode files and reports.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(into = "String", try_from = "String")]
pub struct TaskKey {
    pub garment: String,
    pub preference: String,
}

/// Why a text names no task.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("`{0}`: a task is written GARMENT/PREFERENCE (e.g. trousers/pref_1)")]
pub struct TaskKeyError(pub String);

impl TaskKey {
    /// Garment `garment` folded the `preference` way.
    pub fn new(garment: impl Into<String>, preference: impl Into<String>) -> Self {
        TaskKey {
            garment: garment.into(),
            preference: preference.into(),
        }
    }
}

impl std::fmt::Display for TaskKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.garment, self.preference)
    }
}

/// A key equals its written form, so `task == "trousers/pref_1"` reads as it is written.
impl PartialEq<&str> for TaskKey {
    fn eq(&self, text: &&str) -> bool {
        text.split_once('/') == Some((self.garment.as_str(), self.preference.as_str()))
    }
}

impl From<TaskKey> for String {
    fn from(key: TaskKey) -> String {
        key.to_string()
    }
}

impl TryFrom<String> for TaskKey {
    type Error = TaskKeyError;

    fn try_from(text: String) -> Result<Self, Self::Error> {
        text.parse()
    }
}

impl std::str::FromStr for TaskKey {
    type Err = TaskKeyError;

    fn from_str(text: &str) -> Result<Self, Self::Err> {
        match text.split_once('/') {
            Some((garment, preference))
                if !garment.is_empty() && !preference.is_empty() && !preference.contains('/') =>
            {
                Ok(TaskKey::new(garment, preference))
            }
            _ => Err(TaskKeyError(text.into())),
        }
    }
}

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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn task_keys_round_trip_and_refuse_anything_else() {
        let key: TaskKey = "trousers/pref_1".parse().unwrap();
        assert_eq!(key, TaskKey::new("trousers", "pref_1"));
        assert_eq!(key.to_string(), "trousers/pref_1");
        for bad in ["trousers", "/pref_1", "trousers/", "a/b/c", ""] {
            assert_eq!(
                bad.parse::<TaskKey>(),
                Err(TaskKeyError(bad.into())),
                "{bad}"
            );
        }
    }
}
