//! A live session without a window (`crease teleop`, `crease rollout` on real arms): it runs on
//! its own thread for a set time, or until the episode it records ends by itself, while the
//! caller shows progress, and it counts what the summary reports.

use std::time::{Duration, Instant};

use anyhow::{Result, anyhow};
use rig::{ControlSource, RigState};

use super::{LiveSession, Request, RolloutStatus, SessionHost, mailbox};

/// What a headless session counted.
#[derive(Debug, Default)]
pub struct Headless {
    pub ticks: u64,
    /// Ticks an engaged operator commanded.
    pub operator_ticks: u64,
    /// The rig's state at the first tick.
    pub first_state: Option<RigState>,
    /// The rollout as of the newest tick it ran in.
    pub rollout: Option<RolloutStatus>,
    /// Whether an episode was being recorded: its end, by itself, ends the run.
    recorded: bool,
}

impl SessionHost for Headless {
    type Message = Request;

    fn handle(&mut self, session: &mut LiveSession, message: Request) {
        session.handle(message);
    }

    fn ticked(&mut self, session: &mut LiveSession, new_frames: Option<usize>) -> bool {
        if let (Some(_), Some(tick)) = (new_frames, session.last_tick()) {
            self.ticks += 1;
            if tick.controller == ControlSource::Operator && tick.operator_engaged {
                self.operator_ticks += 1;
            }
            self.first_state.get_or_insert(tick.state);
        }
        if let Some(rollout) = session.rollout() {
            self.rollout = Some(rollout);
        }
        self.recorded |= session.recording().is_some();
        !(self.recorded && session.recording().is_none())
    }
}

/// Runs `session` on its own thread for `duration`, or until the episode it records ends by
/// itself, `progress` seeing the seconds run every 100 ms; returns the session, its recording
/// finished, and what it counted.
pub fn run_headless(
    session: LiveSession,
    duration: Duration,
    progress: &mut dyn FnMut(f64),
) -> Result<(LiveSession, Headless)> {
    let (mailbox, inbox) = mailbox();
    let thread = std::thread::Builder::new()
        .name("live-session".into())
        .spawn(move || session.run(inbox, Headless::default()))?;
    let started = Instant::now();
    while started.elapsed() < duration && !thread.is_finished() {
        std::thread::sleep(Duration::from_millis(100).min(duration));
        progress(started.elapsed().as_secs_f64());
    }
    drop(mailbox);
    let (session, counted) = thread.join().map_err(|payload| {
        anyhow!(
            "the live session stopped on an internal error: {}",
            crate::panics::message(payload.as_ref())
        )
    })?;
    Ok((session, counted))
}
