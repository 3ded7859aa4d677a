//! How a live session keeps time: it serves its host's messages until the next tick is due,
//! ticks at the rig's rate, ticks early when headset input arrives (on a rig whose clock is the
//! wall clock), and survives its own bugs: a panic e-stops the rig and keeps the recording.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender, channel};
use std::sync::{Arc, Weak};
use std::time::{Duration, Instant};

use teleop::quest::HeadsetState;
use teleop::slot::LatestSlot;

use super::LiveSession;

/// Ticks per second while no rig is open (the session then only serves messages); an open
/// rig's loop ticks at the rig's own control rate.
const IDLE_RATE_HZ: f64 = 50.0;

/// How long the input waker sleeps between looks at whether it should stop.
const WAKER_POLL: Duration = Duration::from_millis(100);

/// What a session's thread is driven by: its host's messages, and what the host shows.
pub trait SessionHost {
    /// What the host's caller sends (for a headless run, plain session [`super::Request`]s).
    type Message: Send + 'static;

    /// Serves one message between ticks.
    fn handle(&mut self, session: &mut LiveSession, message: Self::Message);

    /// After every turn of the loop, with the number of camera frames that arrived with its
    /// tick (`None` when no tick ran: no rig is open, the tick failed, or the session stopped
    /// on a panic); returns whether the session goes on.
    fn ticked(&mut self, session: &mut LiveSession, new_frames: Option<usize>) -> bool;
}

/// Where a host's caller sends messages; dropping it ends the session (which finishes its
/// recording first).
pub struct Mailbox<M> {
    sender: Arc<Sender<Envelope<M>>>,
}

/// The session's end of the mailbox.
pub struct Inbox<M> {
    receiver: Receiver<Envelope<M>>,
    /// For the input waker, which must not keep the mailbox open once its owner dropped it.
    sender: Weak<Sender<Envelope<M>>>,
}

/// A mailbox and the inbox a session serves it from.
pub fn mailbox<M>() -> (Mailbox<M>, Inbox<M>) {
    let (sender, receiver) = channel();
    let sender = Arc::new(sender);
    let inbox = Inbox {
        receiver,
        sender: Arc::downgrade(&sender),
    };
    (Mailbox { sender }, inbox)
}

impl<M> Mailbox<M> {
    /// Sends a message; a session that ended ignores it (returns false).
    pub fn send(&self, message: M) -> bool {
        self.sender.send(Envelope::Message(message)).is_ok()
    }
}

enum Envelope<M> {
    Message(M),
    /// Headset input arrived.
    Input,
}

impl LiveSession {
    /// Runs the session on this thread until the mailbox is dropped or the host stops it, then
    /// finishes the recording; returns the session and the host. A panic of the session or the
    /// host (a bug) e-stops the rig, keeps the recording and says so in [`LiveSession::error`],
    /// which the host is shown once more.
    pub fn run<H: SessionHost>(mut self, inbox: Inbox<H::Message>, mut host: H) -> (Self, H) {
        let mut pacer = Pacer::new(inbox);
        pacer.follow_headset(&self);
        loop {
            match catch_unwind(AssertUnwindSafe(|| pacer.cycle(&mut self, &mut host))) {
                Ok(true) => {}
                Ok(false) => {
                    self.finish_recording(true);
                    break;
                }
                Err(payload) => {
                    self.stop_after_panic(crate::panics::message(payload.as_ref()));
                    let _ = catch_unwind(AssertUnwindSafe(|| host.ticked(&mut self, None)));
                    break;
                }
            }
        }
        (self, host)
    }
}

/// The session's schedule and its inbox.
pub(super) struct Pacer<M> {
    inbox: Inbox<M>,
    next_tick: Instant,
    /// Forwards headset input into the inbox while a headset drives a wall-clock rig.
    waker: Option<InputWaker>,
}

impl<M: Send + 'static> Pacer<M> {
    pub(super) fn new(inbox: Inbox<M>) -> Self {
        Pacer {
            inbox,
            next_tick: Instant::now(),
            waker: None,
        }
    }

    /// Whether headset input now ticks the loop early.
    #[cfg(test)]
    pub(super) fn wakes_on_input(&self) -> bool {
        self.waker.is_some()
    }

    /// Serves messages until a tick is due (or input arrived), then ticks; false once the
    /// mailbox is gone or the host stops.
    fn cycle<H: SessionHost<Message = M>>(
        &mut self,
        session: &mut LiveSession,
        host: &mut H,
    ) -> bool {
        let on_schedule = loop {
            let now = Instant::now();
            if now >= self.next_tick {
                break true;
            }
            match self.inbox.receiver.recv_timeout(self.next_tick - now) {
                Ok(Envelope::Message(message)) => {
                    host.handle(session, message);
                    self.follow_headset(session);
                }
                Ok(Envelope::Input) => {
                    if let Some(waker) = &self.waker {
                        waker.pending.store(false, Ordering::Release);
                        break false;
                    }
                }
                Err(RecvTimeoutError::Timeout) => break true,
                Err(RecvTimeoutError::Disconnected) => return false,
            }
        };
        let new_frames = session.tick();
        if !host.ticked(session, new_frames) {
            return false;
        }
        if on_schedule {
            // An early tick on input leaves the fixed schedule as it was.
            let rate_hz = session
                .control
                .as_ref()
                .map_or(IDLE_RATE_HZ, |c| c.rate_hz());
            self.next_tick += Duration::from_secs_f64(1.0 / rate_hz);
            // After a stall, skip the missed ticks instead of racing to catch up.
            self.next_tick = self.next_tick.max(Instant::now());
        }
        true
    }

    /// Starts, replaces or stops the input waker as the session's headset and rig now need.
    pub(super) fn follow_headset(&mut self, session: &LiveSession) {
        let wanted = (session.headset.as_ref())
            .filter(|_| session.wake_on_input && session.rig_open)
            .map(|link| &link.state);
        let current = self.waker.as_ref().map(|w| &w.slot);
        let same = match (wanted, current) {
            (Some(wanted), Some(current)) => Arc::ptr_eq(wanted, current),
            (None, None) => true,
            _ => false,
        };
        if !same {
            self.waker =
                wanted.map(|slot| InputWaker::start(slot.clone(), self.inbox.sender.clone()));
        }
    }
}

/// A thread that turns each new headset state into one pending [`Envelope::Input`].
struct InputWaker {
    slot: Arc<LatestSlot<HeadsetState>>,
    /// Set while an input message waits in the inbox, so a stuck session gets one, not a flood.
    pending: Arc<AtomicBool>,
    stop: Arc<AtomicBool>,
}

impl InputWaker {
    fn start<M: Send + 'static>(
        slot: Arc<LatestSlot<HeadsetState>>,
        sender: Weak<Sender<Envelope<M>>>,
    ) -> InputWaker {
        let waker = InputWaker {
            slot,
            pending: Arc::new(AtomicBool::new(false)),
            stop: Arc::new(AtomicBool::new(false)),
        };
        let (slot, pending, stop) = (
            waker.slot.clone(),
            waker.pending.clone(),
            waker.stop.clone(),
        );
        // Without the thread the session still ticks on schedule; only the early wake is lost.
        let _ = std::thread::Builder::new()
            .name("input-waker".into())
            .spawn(move || {
                let mut seen = slot.version();
                while !stop.load(Ordering::Acquire) {
                    if !slot.wait_for_change(seen, Instant::now() + WAKER_POLL) {
                        continue;
                    }
                    seen = slot.version();
                    if pending.swap(true, Ordering::AcqRel) {
                        continue;
                    }
                    let sent = sender
                        .upgrade()
                        .is_some_and(|s| s.send(Envelope::Input).is_ok());
                    if !sent {
                        return;
                    }
                }
            });
        waker
    }
}

impl Drop for InputWaker {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
    }
}
