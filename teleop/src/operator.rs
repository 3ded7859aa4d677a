//! The two human operators: a Quest headset (through the endpoint and the clutch) and the
//! keyboard and mouse (through [`KeyboardTeleop`]).

use std::sync::{Arc, Mutex};
use std::time::Duration;

use crate::arbiter::{Doorbell, Operator, OperatorInput, TickContext};
use crate::clutch::Clutch;
use crate::keyboard::KeyboardTeleop;
use crate::quest::{HapticPulse, HapticSender, HeadsetState};
use crate::slot::LatestSlot;
use crate::takeover::{EngageSignal, TakeoverReason};

/// The pulse that marks the start of a takeover on the engaged controllers.
pub const TAKEOVER_PULSE: (f32, f32, Duration) = (0.5, 1.0, Duration::from_millis(120));

/// A headset operator: the newest headset state through the clutch.
pub struct QuestOperator {
    headset: Arc<LatestSlot<HeadsetState>>,
    clutch: Clutch,
    haptics: Option<HapticSender>,
    seen: u64,
    engaged_hands: Vec<rig::ArmSide>,
}

impl QuestOperator {
    /// Reads `headset` (the endpoint's slot) through `clutch`; pulses through `haptics`.
    pub fn new(
        headset: Arc<LatestSlot<HeadsetState>>,
        clutch: Clutch,
        haptics: Option<HapticSender>,
    ) -> Self {
        QuestOperator {
            headset,
            clutch,
            haptics,
            seen: u64::MAX,
            engaged_hands: Vec::new(),
        }
    }
}

impl<R> Operator<R> for QuestOperator {
    fn poll(&mut self, context: &TickContext<'_, R>) -> OperatorInput {
        let (headset, version) = self.headset.get();
        let fresh = version != self.seen;
        self.seen = version;
        let output = self.clutch.update(&headset, context.commanded);
        // The hands driving the engaged arms, for the takeover pulse.
        self.engaged_hands = rig::ArmSide::BOTH
            .into_iter()
            .filter(|&arm| *output.engaged.get(arm))
            .filter_map(|arm| *self.clutch.config().hand_for_arm.get(arm))
            .collect();
        let received_at = rig::ArmSide::BOTH
            .iter()
            .filter_map(|&hand| headset.hands.get(hand).pose.map(|p| p.received))
            .max();
        OperatorInput {
            signal: EngageSignal {
                engaged: output.any_engaged(),
                reason: TakeoverReason::Grip,
                by: "headset".into(),
                detail: String::new(),
            },
            proposal: (fresh && headset.client.is_some()).then_some(output.command),
            received_at: received_at.filter(|_| fresh),
            safety: Vec::new(),
        }
    }

    fn takeover_started(&mut self) {
        let Some(haptics) = &self.haptics else {
            return;
        };
        let (frequency, amplitude, duration) = TAKEOVER_PULSE;
        for &hand in &self.engaged_hands {
            haptics.pulse(HapticPulse {
                hand,
                frequency,
                amplitude,
                duration,
            });
        }
    }

    fn release(&mut self) {
        self.clutch.release_all();
    }

    fn doorbell(&self) -> Option<Arc<dyn Doorbell>> {
        Some(self.headset.clone())
    }
}

/// The keyboard and mouse as an operator; the GUI feeds the shared [`KeyboardTeleop`].
pub struct KeyboardOperator {
    keyboard: Arc<Mutex<KeyboardTeleop>>,
}

impl KeyboardOperator {
    /// Reads the shared keyboard state each tick.
    pub fn new(keyboard: Arc<Mutex<KeyboardTeleop>>) -> Self {
        KeyboardOperator { keyboard }
    }
}

impl<R> Operator<R> for KeyboardOperator {
    fn poll(&mut self, context: &TickContext<'_, R>) -> OperatorInput {
        let mut keyboard = self.keyboard.lock().unwrap_or_else(|e| e.into_inner());
        let engaged = keyboard.engaged();
        // A local source: it speaks every tick, holding when no key is down.
        let proposal = if engaged {
            keyboard.command(context.commanded, context.dt_s)
        } else {
            *context.commanded
        };
        OperatorInput {
            signal: EngageSignal {
                engaged,
                reason: TakeoverReason::Key,
                by: "keyboard".into(),
                detail: String::new(),
            },
            proposal: Some(proposal),
            received_at: None,
            safety: keyboard.take_requests(),
        }
    }

    fn release(&mut self) {
        self.keyboard
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .release_all();
    }
}
