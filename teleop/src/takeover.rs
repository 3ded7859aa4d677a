//! Who is in control when a policy runs: the takeover state machine and the segments it marks.
//!
//! Policy running -> the operator engages -> the operator commands from the next tick, the
//! policy is paused and its pending chunk discarded -> the operator releases -> the policy
//! resumes from a fresh inference on the current observations. Each stretch of operator control
//! is a [`TakeoverSegment`] (start, end, reason) that the recorder stores.

use rig::{ControlSource, TakeoverStart};
use serde::{Deserialize, Serialize};

pub use rig::TakeoverReason;

/// One stretch of operator control during a policy rollout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TakeoverSegment {
    /// First tick commanded by the operator, and its time on the loop clock.
    pub start_tick: u64,
    pub start_ns: u64,
    /// First tick commanded by the policy again, if the segment has ended.
    pub end_tick: Option<u64>,
    pub end_ns: Option<u64>,
    pub reason: TakeoverReason,
    /// Who took over (`headset`, `keyboard`, `expert`).
    pub by: String,
    /// Free text from the source, e.g. what the supervisor saw.
    pub detail: String,
}

impl TakeoverSegment {
    /// How the segment began, as an episode records it.
    pub fn start(&self) -> TakeoverStart {
        TakeoverStart::Took {
            reason: self.reason,
            by: self.by.clone(),
            detail: self.detail.clone(),
        }
    }
}

/// A change of control, for the loop to act on and the recorder to store.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "event")]
pub enum TakeoverEvent {
    Started(TakeoverSegment),
    Ended(TakeoverSegment),
}

/// What the operator side says this tick.
#[derive(Debug, Clone, PartialEq)]
pub struct EngageSignal {
    pub engaged: bool,
    pub reason: TakeoverReason,
    pub by: String,
    pub detail: String,
}

/// The takeover state machine.
#[derive(Debug, Clone, Default)]
pub struct TakeoverState {
    open: Option<TakeoverSegment>,
    closed: Vec<TakeoverSegment>,
}

impl TakeoverState {
    /// A machine with the policy in control.
    pub fn new() -> Self {
        TakeoverState::default()
    }

    /// Whether the operator is in control.
    pub fn is_taken_over(&self) -> bool {
        self.open.is_some()
    }

    /// Decides who commands tick `tick` at `now_ns`, given the operator's signal read at the
    /// start of that tick. An engage seen now takes effect now, i.e. on the first tick after the
    /// event; the returned event tells the loop to discard the policy's pending chunk.
    pub fn step(
        &mut self,
        tick: u64,
        now_ns: u64,
        signal: &EngageSignal,
    ) -> (ControlSource, Option<TakeoverEvent>) {
        match (&mut self.open, signal.engaged) {
            (None, true) => {
                let segment = TakeoverSegment {
                    start_tick: tick,
                    start_ns: now_ns,
                    end_tick: None,
                    end_ns: None,
                    reason: signal.reason,
                    by: signal.by.clone(),
                    detail: signal.detail.clone(),
                };
                self.open = Some(segment.clone());
                (
                    ControlSource::Operator,
                    Some(TakeoverEvent::Started(segment)),
                )
            }
            (Some(_), true) => (ControlSource::Operator, None),
            (Some(_), false) => {
                let event = self.close(tick, now_ns).map(TakeoverEvent::Ended);
                (ControlSource::Policy, event)
            }
            (None, false) => (ControlSource::Policy, None),
        }
    }

    /// Ends an open segment at `tick` (also used when the rollout ends during a takeover).
    pub fn close(&mut self, tick: u64, now_ns: u64) -> Option<TakeoverSegment> {
        let mut segment = self.open.take()?;
        segment.end_tick = Some(tick);
        segment.end_ns = Some(now_ns);
        self.closed.push(segment.clone());
        Some(segment)
    }

    /// Every segment so far, the open one last.
    pub fn segments(&self) -> Vec<TakeoverSegment> {
        self.closed.iter().chain(&self.open).cloned().collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn signal(engaged: bool) -> EngageSignal {
        EngageSignal {
            engaged,
            reason: TakeoverReason::Grip,
            by: "headset".into(),
            detail: String::new(),
        }
    }

    #[test]
    fn engage_switches_on_the_same_tick_and_release_hands_back_with_a_closed_segment() {
        let mut state = TakeoverState::new();
        assert_eq!(
            state.step(0, 0, &signal(false)),
            (ControlSource::Policy, None)
        );
        let (who, event) = state.step(1, 20, &signal(true));
        assert_eq!(who, ControlSource::Operator);
        assert!(matches!(event, Some(TakeoverEvent::Started(ref s)) if s.start_tick == 1));
        assert_eq!(
            state.step(2, 40, &signal(true)),
            (ControlSource::Operator, None)
        );
        let (who, event) = state.step(3, 60, &signal(false));
        assert_eq!(who, ControlSource::Policy);
        let Some(TakeoverEvent::Ended(segment)) = event else {
            panic!("no end event")
        };
        assert_eq!(
            (segment.start_tick, segment.end_tick, segment.end_ns),
            (1, Some(3), Some(60))
        );
        assert_eq!(state.segments(), vec![segment]);
        assert!(!state.is_taken_over());
    }

    #[test]
    fn an_open_segment_is_closed_at_the_end_of_a_rollout() {
        let mut state = TakeoverState::new();
        state.step(5, 100, &signal(true));
        assert!(state.is_taken_over());
        assert_eq!(state.segments()[0].end_tick, None);
        let closed = state.close(9, 180).unwrap();
        assert_eq!(closed.end_tick, Some(9));
        assert!(state.close(10, 200).is_none());
    }
}
