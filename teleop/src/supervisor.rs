//! The auto-takeover supervisor that produces the paper's takeover demonstrations in
//! simulation: a scripted demonstrator takes over when the policy's progress on the preference
//! sequence stalls or goes wrong (it lifts a landmark out of order), and hands back once it has
//! completed the step it took over in. It works on any rig that scores its task
//! ([`rig::task::ScoredTask`]), so this crate needs no simulator.

use rig::task::{Demonstrator, ScoredTask};

use crate::arbiter::{Operator, OperatorInput, TickContext};
use crate::takeover::{EngageSignal, TakeoverReason};

/// A scripted demonstrator as an operator that is always engaged: it drives every tick, for
/// scripted demonstrations (`crease sim run`, `crease record sim`, the window's expert mode).
pub struct ScriptedOperator<D> {
    demonstrator: D,
}

impl<D> ScriptedOperator<D> {
    /// Drives with `demonstrator` (made for the same task and seed as the rig).
    pub fn new(demonstrator: D) -> Self {
        ScriptedOperator { demonstrator }
    }
}

impl<R, D: Demonstrator<R>> Operator<R> for ScriptedOperator<D> {
    fn poll(&mut self, context: &TickContext<'_, R>) -> OperatorInput {
        OperatorInput {
            signal: EngageSignal {
                engaged: true,
                reason: TakeoverReason::Key,
                by: "expert".into(),
                detail: String::new(),
            },
            proposal: self.demonstrator.act(context.rig),
            received_at: None,
            safety: Vec::new(),
        }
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

/// The scripted demonstrator as a supervising operator.
pub struct AutoTakeover<D> {
    demonstrator: D,
    config: AutoTakeoverConfig,
    best_score: f64,
    progress_at_ns: u64,
    /// Wrong lifts already answered.
    wrong_lifts: usize,
    /// While the demonstrator drives: the step it took over in, and why.
    driving: Option<(usize, TakeoverReason, String)>,
}

impl<D> AutoTakeover<D> {
    /// Supervises with `demonstrator` (made for the same task and seed as the rig).
    pub fn new(demonstrator: D, config: AutoTakeoverConfig) -> Self {
        AutoTakeover {
            demonstrator,
            config,
            best_score: 0.0,
            progress_at_ns: 0,
            wrong_lifts: 0,
            driving: None,
        }
    }
}

impl<R: ScoredTask, D: Demonstrator<R>> Operator<R> for AutoTakeover<D> {
    fn poll(&mut self, context: &TickContext<'_, R>) -> OperatorInput {
        let rig = context.rig;
        let progress = rig.progress();
        let now = context.now_ns;
        if let Some((step, _, _)) = &self.driving
            && (progress.step > *step || self.demonstrator.is_done(rig))
        {
            // The demonstrator finished the step it took over in: hand back, with a fresh
            // stall clock.
            self.driving = None;
            self.best_score = progress.score;
            self.progress_at_ns = now;
        }
        if self.driving.is_none() {
            // A wrong lift seen while the demonstrator drove is its own business.
            let seen = self.wrong_lifts;
            self.wrong_lifts = progress.wrong_lifts;
            if progress.wrong_lifts > seen {
                let detail = progress.last_wrong_lift.as_ref().map_or_else(
                    || "a landmark lifted out of order".into(),
                    ToString::to_string,
                );
                self.driving = Some((progress.step, TakeoverReason::WentWrong, detail));
            } else if progress.score > self.best_score + 1e-9 {
                self.best_score = progress.score;
                self.progress_at_ns = now;
            } else if now.saturating_sub(self.progress_at_ns) as f64 * 1e-9 > self.config.stall_s {
                let detail = format!(
                    "no progress for {:.1} s at step {} (score {:.3})",
                    self.config.stall_s, progress.step, progress.score
                );
                self.driving = Some((progress.step, TakeoverReason::Stalled, detail));
            }
        }
        let (engaged, reason, detail, proposal) = match &self.driving {
            Some((_, reason, detail)) => {
                (true, *reason, detail.clone(), self.demonstrator.act(rig))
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
