//! Helpers for tests of the control loop and of the rigs it drives.

use rig::ArmSide;

use crate::arbiter::{Operator, OperatorInput, TickContext};
use crate::takeover::{EngageSignal, TakeoverReason};

/// An always-engaged operator that moves one arm's commanded target `step` metres along x every
/// tick, so a test sees at once whether the arm moves or holds.
pub struct Nudge {
    pub side: ArmSide,
    pub step: f64,
}

impl<R> Operator<R> for Nudge {
    fn poll(&mut self, context: &TickContext<'_, R>) -> OperatorInput {
        let mut command = *context.commanded;
        command.arms.get_mut(self.side).target.position[0] += self.step;
        OperatorInput {
            signal: EngageSignal {
                engaged: true,
                reason: TakeoverReason::Key,
                by: "test".into(),
                detail: String::new(),
            },
            proposal: Some(command),
            received_at: None,
            safety: Vec::new(),
        }
    }
}
