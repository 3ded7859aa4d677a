//! The command sources and the arbiter that picks one each tick.
//!
//! Sources: operators (headset, keyboard, the simulation's auto-takeover expert), a policy, and
//! hold. In teleop the operator always commands; with a policy, the policy commands until an
//! operator engages (see [`crate::takeover`]).

use std::sync::Arc;
use std::time::Instant;

use rig::{CameraFrame, RigCommand, RigState};

use crate::keyboard::SafetyRequest;
use crate::slot::LatestSlot;
use rig::ControlSource;

use crate::takeover::{EngageSignal, TakeoverEvent, TakeoverSegment, TakeoverState};

/// Why a source or sink behind the loop failed, with its own error as the source: the loop's
/// crate knows nothing of the policy's or the recorder's error types.
pub type SourceError = Box<dyn std::error::Error + Send + Sync>;

/// What every source sees at the start of a tick.
pub struct TickContext<'a, R> {
    /// The rig, for sources that need more than the state (the simulation's expert).
    pub rig: &'a R,
    pub state: &'a RigState,
    /// The targets the rig was last sent (the filter's last output).
    pub commanded: &'a RigCommand,
    /// The newest frame of every camera.
    pub frames: &'a [CameraFrame],
    /// The rig's landmarks as seen with the newest frames ([`rig::Rig::landmarks`]).
    pub landmarks: &'a [(String, [f64; 3])],
    pub tick: u64,
    /// The loop clock, nanoseconds since the loop started.
    pub now_ns: u64,
    /// Seconds since the previous tick.
    pub dt_s: f64,
}

/// What an operator says at the start of a tick.
#[derive(Debug, Clone, PartialEq)]
pub struct OperatorInput {
    /// Whether they want control, and why.
    pub signal: EngageSignal,
    /// A new command, or `None` when nothing new arrived (the previous one stays in force until
    /// the watchdog fires).
    pub proposal: Option<RigCommand>,
    /// When the input behind `proposal` came off the network, for latency figures.
    pub received_at: Option<Instant>,
    /// E-stop requests.
    pub safety: Vec<SafetyRequest>,
}

/// Something a loop can sleep on until new operator input arrives.
pub trait Doorbell: Send + Sync {
    /// The current input version.
    fn version(&self) -> u64;
    /// Sleeps until the version differs from `seen` or `deadline` passes.
    fn wait_for_change(&self, seen: u64, deadline: Instant) -> bool;
}

impl<T: Clone + Send> Doorbell for LatestSlot<T> {
    fn version(&self) -> u64 {
        LatestSlot::version(self)
    }

    fn wait_for_change(&self, seen: u64, deadline: Instant) -> bool {
        LatestSlot::wait_for_change(self, seen, deadline)
    }
}

/// A person, or a stand-in for one, who can take control.
pub trait Operator<R>: Send {
    /// Polls the operator at the start of a tick.
    fn poll(&mut self, context: &TickContext<'_, R>) -> OperatorInput;

    /// Control just passed to this operator (e.g. pulse the controller).
    fn takeover_started(&mut self) {}

    /// Forgets engagement anchors (after an e-stop is engaged or cleared), so the next engage
    /// re-anchors at wherever the rig is commanded then.
    fn release(&mut self) {}

    /// A doorbell the loop can wait on so input is acted on when it arrives, not at the next
    /// fixed tick. `None` for local sources polled each tick.
    fn doorbell(&self) -> Option<Arc<dyn Doorbell>> {
        None
    }
}

/// A live policy: the policy crate's runner behind a small adapter.
pub trait PolicySource<R>: Send {
    /// Sees every tick's observation, also while an operator is in control, so that on resume
    /// it infers from current observations.
    fn observe(&mut self, context: &TickContext<'_, R>) {
        let _ = context;
    }

    /// The action for this tick, or `None` to keep the previous one in force.
    fn act(&mut self, context: &TickContext<'_, R>) -> Result<Option<RigCommand>, SourceError>;

    /// Drops any queued actions, so the next `act` infers afresh from current observations.
    fn discard_pending(&mut self);

    /// An operator took over: stop computing until [`PolicySource::resume`].
    fn pause(&mut self) {}

    /// Control is back: compute again.
    fn resume(&mut self) {}
}

/// A shared policy (so a GUI or a test can look at it while the loop runs it).
impl<R, P: PolicySource<R>> PolicySource<R> for Arc<std::sync::Mutex<P>> {
    fn observe(&mut self, context: &TickContext<'_, R>) {
        self.lock()
            .unwrap_or_else(|e| e.into_inner())
            .observe(context)
    }

    fn pause(&mut self) {
        self.lock().unwrap_or_else(|e| e.into_inner()).pause()
    }

    fn resume(&mut self) {
        self.lock().unwrap_or_else(|e| e.into_inner()).resume()
    }

    fn act(&mut self, context: &TickContext<'_, R>) -> Result<Option<RigCommand>, SourceError> {
        self.lock().unwrap_or_else(|e| e.into_inner()).act(context)
    }

    fn discard_pending(&mut self) {
        self.lock()
            .unwrap_or_else(|e| e.into_inner())
            .discard_pending()
    }
}

/// Who commands, and what changed.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    pub controller: ControlSource,
    pub event: Option<TakeoverEvent>,
}

/// Picks the commanding source each tick.
#[derive(Debug, Clone)]
pub struct Arbiter {
    supervised: bool,
    takeover: TakeoverState,
}

impl Arbiter {
    /// Teleop: the operator commands whenever one is present; there is no policy to take over
    /// from, so there are no segments.
    pub fn teleop() -> Self {
        Arbiter {
            supervised: false,
            takeover: TakeoverState::new(),
        }
    }

    /// A policy rollout with operator takeover.
    pub fn supervised() -> Self {
        Arbiter {
            supervised: true,
            takeover: TakeoverState::new(),
        }
    }

    /// Decides tick `tick` from the engaged operator's signal (if any operator is present).
    pub fn decide(&mut self, tick: u64, now_ns: u64, signal: Option<&EngageSignal>) -> Decision {
        if !self.supervised {
            let controller = if signal.is_some() {
                ControlSource::Operator
            } else {
                ControlSource::Hold
            };
            return Decision {
                controller,
                event: None,
            };
        }
        let released = EngageSignal {
            engaged: false,
            reason: crate::takeover::TakeoverReason::Key,
            by: String::new(),
            detail: String::new(),
        };
        let (controller, event) = self
            .takeover
            .step(tick, now_ns, signal.unwrap_or(&released));
        Decision { controller, event }
    }

    /// Ends an open takeover (the rollout is over).
    pub fn finish(&mut self, tick: u64, now_ns: u64) -> Option<TakeoverEvent> {
        self.takeover.close(tick, now_ns).map(TakeoverEvent::Ended)
    }

    /// Every takeover segment so far.
    pub fn segments(&self) -> Vec<TakeoverSegment> {
        self.takeover.segments()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::takeover::TakeoverReason;

    fn engaged(on: bool) -> EngageSignal {
        EngageSignal {
            engaged: on,
            reason: TakeoverReason::Key,
            by: "keyboard".into(),
            detail: String::new(),
        }
    }

    #[test]
    fn teleop_gives_the_operator_control_and_holds_without_one() {
        let mut arbiter = Arbiter::teleop();
        assert_eq!(arbiter.decide(0, 0, None).controller, ControlSource::Hold);
        assert_eq!(
            arbiter.decide(1, 1, Some(&engaged(false))).controller,
            ControlSource::Operator
        );
        assert!(arbiter.segments().is_empty());
    }

    #[test]
    fn supervised_runs_the_policy_until_an_operator_engages() {
        let mut arbiter = Arbiter::supervised();
        assert_eq!(arbiter.decide(0, 0, None).controller, ControlSource::Policy);
        assert_eq!(
            arbiter.decide(1, 1, Some(&engaged(false))).controller,
            ControlSource::Policy
        );
        let d = arbiter.decide(2, 2, Some(&engaged(true)));
        assert_eq!(d.controller, ControlSource::Operator);
        assert!(matches!(d.event, Some(TakeoverEvent::Started(_))));
        let end = arbiter.finish(3, 3);
        assert!(matches!(end, Some(TakeoverEvent::Ended(ref s)) if s.end_tick == Some(3)));
    }
}
