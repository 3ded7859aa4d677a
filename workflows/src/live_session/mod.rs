//! The one live session: a rig on the real-time control loop with whoever drives it (the
//! keyboard, a Quest headset, the rig's scripted demonstrator, a policy that an operator may
//! take over), recording episodes with the one metadata builder and the policy's chunks, and
//! ending an episode when the rig says it ended. The window drives it with [`Request`]s from
//! its rig-service thread and draws what it reads back; `crease teleop` and `crease rollout`
//! on real arms run it headless ([`headless`]). The session paces itself ([`pacing`]): ticks at
//! the rig's rate, requests served between ticks, and an early tick when headset input arrives
//! on a rig whose clock is the wall clock.

mod headless;
mod pacing;
mod recording;
mod rollout;

pub use headless::{Headless, run_headless};
pub use pacing::{Inbox, Mailbox, SessionHost, mailbox};
pub use recording::{DISCARDED, FinishedEpisode, RecordingPlan, RecordingStatus};
pub use rollout::{LivePolicy, RolloutStatus};

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use anyhow::{Result, anyhow};
use drivers::{LiveRig, RigChoice, RigDemonstrator};
use policy::DiffusionPolicy;
use rig::{CameraFrame, ControlSource, EStopLine, Rig as _, RigCommand};
use serde::{Deserialize, Serialize};
use teleop::arbiter::{Operator, PolicySource};
use teleop::calibration::Calibration;
use teleop::clutch::{Clutch, ClutchConfig};
use teleop::control::{ControlLoop, LoopConfig, LoopError, Pacing, TickSummary};
use teleop::keyboard::{Key, KeyBindings, KeyboardTeleop};
use teleop::operator::{KeyboardOperator, QuestOperator};
use teleop::quest::HeadsetState;
use teleop::quest::server::HapticSender;
use teleop::slot::LatestSlot;
use teleop::supervisor::ScriptedOperator;

use crate::episode_sink::{EpisodeSink, HeadsetTap};
use recording::Recording;
use rollout::Rollout;

/// The rig a live session drives: whichever was opened.
pub type SessionRig = Box<dyn LiveRig>;

/// Without a keyboard heartbeat for this long, the keyboard's held keys are dropped and the rig
/// holds, so a frozen window never leaves an arm moving.
const KEYBOARD_TIMEOUT: Duration = Duration::from_millis(200);

/// Who commands the rig.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ControlMode {
    /// The arms stay where they were last commanded.
    Hold,
    /// The operator jogs the arms from the keyboard.
    Keyboard,
    /// The rig's scripted demonstrator (the simulator's expert) folds the garment.
    ScriptedExpert,
    /// The Quest headset drives through the clutch: an arm follows its hand while the grip is
    /// held, and holds where it is when released.
    Quest,
    /// The deployed policy drives; the operator takes over by holding a teleop key or the
    /// Quest grip.
    Policy,
}

impl ControlMode {
    /// A label for buttons and the status bar.
    pub fn label(self) -> &'static str {
        match self {
            ControlMode::Hold => "Hold",
            ControlMode::Keyboard => "Keyboard teleop",
            ControlMode::ScriptedExpert => "Scripted expert",
            ControlMode::Quest => "Quest headset (hold grip to move)",
            ControlMode::Policy => "Policy rollout",
        }
    }
}

/// A Quest endpoint's headset as a session drives with it.
#[derive(Clone)]
pub struct HeadsetLink {
    /// The endpoint's newest headset state.
    pub state: Arc<LatestSlot<HeadsetState>>,
    /// The controller-to-robot frame to drive with (and to record with the episode).
    pub calibration: Calibration,
    /// Where the takeover pulse goes, if the endpoint sends haptics.
    pub haptics: Option<HapticSender>,
}

/// What a session is asked to do.
pub enum Request {
    /// Latches the e-stop with this reason (the rig's hardware line is pulled by the caller,
    /// see [`LiveSession::estop_line`]).
    EStop(String),
    ClearEStop,
    SetMode(ControlMode),
    /// Keys that went down (`true`) or up since the last frame, sent every frame while the
    /// keyboard drives (an empty list is the heartbeat), with the jog speed in m/s.
    Keys {
        events: Vec<(Key, bool)>,
        speed: f64,
        at: Instant,
    },
    StartRecording(RecordingPlan),
    /// Ends the recording; `keep: false` deletes the file (discard and re-record).
    StopRecording {
        keep: bool,
    },
    /// A fresh garment on the table (the reset phase between episodes).
    ResetScene {
        seed: u64,
    },
    /// Close the rig and open another.
    Reopen(RigChoice),
    /// Starts a recorded rollout of a running policy.
    StartRollout {
        policy: Box<LivePolicy>,
        plan: RecordingPlan,
    },
    /// Ends the rollout and keeps its recording.
    StopRollout,
    /// Hot-swaps the running policy without stopping the rig.
    Deploy {
        policy: Box<DiffusionPolicy>,
        checkpoint: String,
    },
    /// The headset to drive with, or none when its endpoint stopped.
    Headset(Option<HeadsetLink>),
}

/// How a rig's episode ended, once the rig (the simulator) says it has.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeEnd {
    pub reason: sim::EndReason,
    /// The end in words, with its details.
    pub detail: String,
    /// The rig's step-wise score.
    pub score: f64,
}

impl EpisodeEnd {
    /// How `rig`'s episode ended, once it has; `None` while it runs and on rigs that keep no
    /// score.
    pub fn of(rig: &dyn LiveRig) -> Option<Self> {
        let score = rig.episode_score()?;
        let (reason, detail) = score.end()?;
        Some(EpisodeEnd {
            reason,
            detail,
            score: score.score(),
        })
    }
}

/// A rig, who drives it, and what is being recorded.
pub struct LiveSession {
    /// The control loop and the rig in it. Once a rig has opened it lives as long as the
    /// session: reopening swaps the rig inside it, so its safety filter, the one place the e-stop
    /// latches, carries over.
    control: Option<ControlLoop<SessionRig>>,
    /// An e-stop pressed before the first rig opened: the loop latches it when it is made.
    estop_before_open: Option<String>,
    /// Whether the loop's rig is open; a failed reopen leaves it closed and unticked.
    rig_open: bool,
    /// Garment assets the simulated rig loads (`None`: the built-in ones).
    assets: Option<PathBuf>,
    /// The open rig's hardware stop, kept where a caller's e-stop reaches it without the session.
    estop_line: Arc<Mutex<Option<EStopLine>>>,
    /// Whether headset input ticks the loop early: not on a rig whose every command advances one
    /// fixed period of its own clock.
    wake_on_input: bool,
    mode: ControlMode,
    keyboard: Arc<Mutex<KeyboardTeleop>>,
    /// When the keyboard's driver last said it is live.
    keyboard_alive: Option<Instant>,
    headset: Option<HeadsetLink>,
    /// The headset the episode sink records raw controller input from.
    headset_tap: HeadsetTap,
    last_tick: Option<TickSummary>,
    /// The newest frame of every camera, in the rig's camera order.
    frames: Vec<Arc<CameraFrame>>,
    camera_times: Vec<VecDeque<Instant>>,
    tick_times: VecDeque<Instant>,
    recording: Recording,
    rollout: Option<Rollout>,
    /// The checkpoint the newest rollout on this rig ran, kept after the rollout ends.
    deployed: Option<String>,
    error: Option<String>,
}

impl LiveSession {
    /// A session on `choice`; a rig that fails to open leaves the session closed with the
    /// reason in [`LiveSession::error`] (the window shows it and offers another rig).
    pub fn start(choice: &RigChoice, assets: Option<&Path>) -> LiveSession {
        let mut session = LiveSession::closed(assets);
        session.open_rig(choice);
        session
    }

    /// A session with no rig open yet: [`Request::Reopen`] opens one (on the session's own
    /// thread, so that connecting to real arms never blocks its caller).
    pub fn closed(assets: Option<&Path>) -> LiveSession {
        LiveSession {
            control: None,
            estop_before_open: None,
            rig_open: false,
            assets: assets.map(Path::to_path_buf),
            estop_line: Arc::new(Mutex::new(None)),
            wake_on_input: false,
            mode: ControlMode::Hold,
            keyboard: Arc::new(Mutex::new(KeyboardTeleop::new(KeyBindings::default()))),
            keyboard_alive: None,
            headset: None,
            headset_tap: HeadsetTap::default(),
            last_tick: None,
            frames: Vec::new(),
            camera_times: Vec::new(),
            tick_times: VecDeque::new(),
            recording: Recording::default(),
            rollout: None,
            deployed: None,
            error: None,
        }
    }

    /// A session on `choice`, or why its rig did not open.
    pub fn open(choice: &RigChoice, assets: Option<&Path>) -> Result<LiveSession> {
        let session = LiveSession::start(choice, assets);
        match session.rig_open {
            true => Ok(session),
            false => Err(anyhow!("{}", session.error.unwrap_or_default())),
        }
    }

    /// Does what `request` asks; what fails is kept in [`LiveSession::error`].
    pub fn handle(&mut self, request: Request) {
        let done = match request {
            Request::StartRecording(plan) => self.start_recording(&plan),
            Request::StartRollout { policy, plan } => self.start_rollout(*policy, &plan),
            Request::Deploy { policy, checkpoint } => self.deploy(*policy, checkpoint),
            Request::EStop(reason) => return self.engage_estop(reason),
            Request::ClearEStop => return self.clear_estop(),
            Request::SetMode(mode) => return self.set_mode(mode),
            Request::Keys { events, speed, at } => return self.keys(&events, speed, at),
            Request::StopRecording { keep } => return self.finish_recording(keep),
            Request::ResetScene { seed } => return self.reset_scene(seed),
            Request::Reopen(choice) => return self.reopen(&choice),
            Request::StopRollout => return self.stop_rollout(),
            Request::Headset(link) => return self.set_headset(link),
        };
        if let Err(error) = done {
            self.error = Some(format!("{error:#}"));
        }
    }

    /// Latches the e-stop and ends the runs that drive by themselves (the scripted expert, a
    /// rollout), so that after the clear the rig holds until someone chooses who drives.
    pub fn engage_estop(&mut self, reason: String) {
        match &mut self.control {
            Some(control) => control.engage_estop(reason),
            None => self.estop_before_open = Some(reason),
        }
        self.end_autonomous_runs();
    }

    /// Releases the e-stop latch (what a person presses, never a side effect of anything else).
    pub fn clear_estop(&mut self) {
        match &mut self.control {
            Some(control) => control.clear_estop(),
            None => self.estop_before_open = None,
        }
    }

    /// Hands the rig to `mode`'s sources; leaving the policy mode ends the rollout.
    pub fn set_mode(&mut self, mode: ControlMode) {
        if mode != ControlMode::Policy {
            self.stop_rollout();
        }
        self.mode = mode;
        self.apply_mode();
    }

    /// Keys that went down or up, and the heartbeat that keeps the held ones held.
    pub fn keys(&mut self, events: &[(Key, bool)], speed: f64, at: Instant) {
        let mut keyboard = self.keyboard();
        for &(key, down) in events {
            match down {
                true => keyboard.key_down(key),
                false => keyboard.key_up(key),
            }
        }
        keyboard.speed = speed;
        drop(keyboard);
        self.keyboard_alive = Some(at);
    }

    /// Drives with `link` from now on (or with no headset); the headset modes start afresh.
    pub fn set_headset(&mut self, link: Option<HeadsetLink>) {
        let drives = matches!(self.mode, ControlMode::Quest | ControlMode::Policy);
        *self.headset_tap.lock().unwrap_or_else(|e| e.into_inner()) =
            link.as_ref().map(|l| l.state.clone());
        self.headset = link;
        if self.headset.is_none() && self.mode == ControlMode::Quest {
            self.mode = ControlMode::Hold;
        }
        if drives {
            self.apply_mode();
        }
    }

    /// A fresh garment on the table; an e-stop stays latched.
    pub fn reset_scene(&mut self, seed: u64) {
        self.finish_recording(true);
        if let Some(control) = &mut self.control {
            control.rig_mut().reset(seed);
            control.restart_motion();
        }
        self.frames.clear();
        self.last_tick = None;
        self.apply_mode();
    }

    /// Closes the rig and opens `choice` in its place; the e-stop latch carries over.
    pub fn reopen(&mut self, choice: &RigChoice) {
        self.stop_rollout();
        self.deployed = None;
        self.open_rig(choice);
    }

    fn open_rig(&mut self, choice: &RigChoice) {
        self.finish_recording(true);
        match drivers::open(choice, self.assets.as_deref()) {
            Ok(rig) => {
                *self.estop_line.lock().unwrap_or_else(|e| e.into_inner()) = rig.estop_line();
                self.camera_times = vec![VecDeque::new(); rig.description().cameras.len()];
                self.wake_on_input = !rig.advances_fixed_periods();
                match &mut self.control {
                    Some(control) => drop(control.replace_rig(rig)),
                    None => {
                        let sink = EpisodeSink::new(self.recording.writer())
                            .with_headset(self.headset_tap.clone());
                        let config = loop_config(rig.description().control_rate_hz);
                        let mut control = ControlLoop::new(rig, config).with_sink(Box::new(sink));
                        if let Some(reason) = self.estop_before_open.take() {
                            control.engage_estop(reason);
                        }
                        self.control = Some(control);
                    }
                }
                self.rig_open = true;
                self.error = None;
            }
            Err(error) => {
                self.rig_open = false;
                self.error = Some(format!("{error:#}"));
            }
        }
        self.frames.clear();
        self.last_tick = None;
        self.apply_mode();
    }

    /// Gives the control loop the sources of the current mode: fresh ones, so that no anchor,
    /// held key or expert plan of an earlier mode, scene or rig carries over.
    fn apply_mode(&mut self) {
        let Some(control) = &self.control else {
            return;
        };
        let keyboard = || -> Box<dyn Operator<SessionRig>> {
            Box::new(KeyboardOperator::new(self.keyboard.clone()))
        };
        let quest = self.headset.as_ref().map(|link| {
            let clutch = Clutch::new(ClutchConfig::default(), link.calibration);
            let operator = QuestOperator::new(link.state.clone(), clutch, link.haptics.clone());
            Box::new(operator) as Box<dyn Operator<_>>
        });
        let rig = control.rig();
        self.keyboard().release_all();
        let (operators, policy): (Vec<_>, Option<Box<dyn PolicySource<SessionRig>>>) =
            match (self.mode, &self.rollout) {
                (ControlMode::Hold, _) => (Vec::new(), None),
                (ControlMode::Keyboard, _) => (vec![keyboard()], None),
                (ControlMode::ScriptedExpert, _) => match RigDemonstrator::start(rig.as_ref()) {
                    Some(expert) => (
                        vec![Box::new(ScriptedOperator::new(expert)) as Box<dyn Operator<_>>],
                        None,
                    ),
                    None => {
                        self.error = Some("this rig has no scripted expert".into());
                        self.mode = ControlMode::Hold;
                        (Vec::new(), None)
                    }
                },
                (ControlMode::Quest, _) => (quest.into_iter().collect(), None),
                (ControlMode::Policy, Some(rollout)) => (
                    std::iter::once(keyboard()).chain(quest).collect(),
                    Some(Box::new(rollout.runner())),
                ),
                (ControlMode::Policy, None) => (Vec::new(), None),
            };
        if let Some(control) = &mut self.control {
            control.set_sources(operators, policy);
        }
    }

    /// Back to holding after the runs that drive by themselves.
    fn end_autonomous_runs(&mut self) {
        match self.mode {
            ControlMode::ScriptedExpert => {
                self.mode = ControlMode::Hold;
                self.apply_mode();
            }
            ControlMode::Policy => self.stop_rollout(),
            ControlMode::Hold | ControlMode::Keyboard | ControlMode::Quest => {}
        }
    }

    fn keyboard(&self) -> MutexGuard<'_, KeyboardTeleop> {
        self.keyboard.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// One control tick; returns how many camera frames arrived with it (`None`: no rig is
    /// open, or the tick failed and [`LiveSession::error`] says why).
    pub fn tick(&mut self) -> Option<usize> {
        let control = self.control.as_mut().filter(|_| self.rig_open)?;
        if self
            .keyboard_alive
            .is_none_or(|at| at.elapsed() >= KEYBOARD_TIMEOUT)
        {
            // A frozen window never leaves an arm moving on a held key.
            self.keyboard
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .release_all();
        }
        let was_latched = control.estop_reason().is_some();
        let summary = match control.tick() {
            Ok(summary) => summary,
            Err(error) => {
                self.tick_failed(error);
                return None;
            }
        };
        let newly_latched = !was_latched && control.estop_reason().is_some();
        let now = Instant::now();
        push_rate_sample(&mut self.tick_times, now);
        let new_frames = self.take_new_frames(now);
        self.recording.count_frames(new_frames);
        self.record_chunk();
        if let Some(error) = self.rollout.as_ref().and_then(Rollout::observation_error) {
            self.error = Some(format!("the policy cannot see: {error}"));
        }
        self.last_tick = Some(summary);
        if newly_latched {
            // A key or a fault latched it inside the loop.
            self.end_autonomous_runs();
        }
        self.finish_ended_episode();
        Some(new_frames)
    }

    fn tick_failed(&mut self, error: LoopError) {
        match error {
            LoopError::Sink(error) => {
                self.error = Some(format!(
                    "recording stopped: {error}. Everything up to now is kept; free some disk \
                     space or choose another dataset folder, then start a new episode."
                ));
                self.finish_recording(true);
            }
            LoopError::Rig(error) => {
                self.error = Some(format!(
                    "the rig failed: {error}. Press the e-stop, check the arms' power and \
                     cables, then reopen the rig."
                ));
            }
        }
    }

    /// An episode the rig ended (completed, the time limit, a failure) stops its recording,
    /// kept with its score and end reason, and ends the run that drove it.
    fn finish_ended_episode(&mut self) {
        let Some(end) = self.episode_end() else {
            return;
        };
        if !self.recording.is_recording() {
            return;
        }
        let now_ns = self.now_ns();
        if let Err(error) = self.recording.finish_with_end(end, now_ns) {
            self.error = Some(format!("{error:#}"));
        }
        match self.mode {
            ControlMode::Policy => self.stop_rollout(),
            ControlMode::ScriptedExpert => {
                self.mode = ControlMode::Hold;
                self.apply_mode();
            }
            ControlMode::Hold | ControlMode::Keyboard | ControlMode::Quest => {}
        }
    }

    /// Takes the frames the loop received this tick; returns how many.
    fn take_new_frames(&mut self, now: Instant) -> usize {
        let Some(control) = &self.control else {
            return 0;
        };
        let cameras = &control.rig().description().cameras;
        let mut new = 0;
        for frame in control.latest_frames() {
            let Some(index) = cameras.iter().position(|c| c.name == frame.camera) else {
                continue;
            };
            let seen = self
                .frames
                .get(index)
                // A slot filled by `resize` below may hold another camera's frame.
                .is_some_and(|f| f.capture_ns == frame.capture_ns && f.camera == frame.camera);
            if seen {
                continue;
            }
            new += 1;
            push_rate_sample(&mut self.camera_times[index], now);
            let frame = Arc::new(frame.clone());
            if self.frames.len() <= index {
                self.frames.resize(index + 1, frame.clone());
            }
            self.frames[index] = frame;
        }
        new
    }

    /// The rig clock of the newest tick.
    fn now_ns(&self) -> u64 {
        self.last_tick.as_ref().map_or(0, |t| t.state.time_ns)
    }

    /// Ends the recording, if one runs, closing an open takeover; a discarded one (`keep:
    /// false`) loses its file and stays in the catalog marked as discarded.
    pub fn finish_recording(&mut self, keep: bool) {
        let now_ns = self.now_ns();
        if let Err(error) = self.recording.finish(keep, now_ns) {
            self.error = Some(format!("{error:#}"));
        }
    }

    /// Stops the session after a bug panicked it: e-stops the rig, keeps what was recorded, and
    /// says so in [`LiveSession::error`].
    fn stop_after_panic(&mut self, message: &str) {
        let stopped = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            if let Some(control) = &mut self.control {
                control.engage_estop(format!("the rig service stopped: {message}"));
            }
            self.finish_recording(true);
        }));
        self.error = Some(format!(
            "The rig service stopped on an internal error ({message}). The arms were e-stopped \
             and hold{}. Close crease and start it again; please report the error.",
            if stopped.is_ok() {
                ", and the recording so far is kept"
            } else {
                ""
            }
        ));
    }

    /// The open rig, if one is.
    pub fn rig(&self) -> Option<&dyn LiveRig> {
        (self.control.as_ref())
            .filter(|_| self.rig_open)
            .map(|c| c.rig().as_ref())
    }

    /// Where the open rig's hardware stop is kept: a caller's e-stop pulls it from its own
    /// thread, so a session that is stuck or gone cannot swallow the stop.
    pub fn estop_line(&self) -> Arc<Mutex<Option<EStopLine>>> {
        self.estop_line.clone()
    }

    /// Why the e-stop is latched, if it is.
    pub fn estop_reason(&self) -> Option<&str> {
        match &self.control {
            Some(control) => control.estop_reason(),
            None => self.estop_before_open.as_deref(),
        }
    }

    /// What the newest tick did.
    pub fn last_tick(&self) -> Option<&TickSummary> {
        self.last_tick.as_ref()
    }

    pub fn mode(&self) -> ControlMode {
        self.mode
    }

    /// Who is in control as a person sees it: an operator only while engaged (a released
    /// clutch or an idle keyboard holds), and nobody while e-stopped.
    pub fn in_control(&self) -> ControlSource {
        match &self.last_tick {
            _ if self.estop_reason().is_some() => ControlSource::Hold,
            Some(t) if t.controller == ControlSource::Operator && !t.operator_engaged => {
                ControlSource::Hold
            }
            Some(t) => t.controller,
            None => ControlSource::Hold,
        }
    }

    /// The newest frame of every camera, in the rig's camera order.
    pub fn frames(&self) -> &[Arc<CameraFrame>] {
        &self.frames
    }

    /// Frames per second of each camera over the last second, in the rig's camera order.
    pub fn camera_fps(&self) -> Vec<f64> {
        self.camera_times.iter().map(rate_of).collect()
    }

    /// Control ticks per second over the last second.
    pub fn loop_hz(&self) -> f64 {
        rate_of(&self.tick_times)
    }

    /// How the open rig's episode ended, once it has.
    pub fn episode_end(&self) -> Option<EpisodeEnd> {
        self.rig().and_then(EpisodeEnd::of)
    }

    pub fn recording(&self) -> Option<&RecordingStatus> {
        self.recording.status()
    }

    pub fn last_episode(&self) -> Option<&FinishedEpisode> {
        self.recording.last_episode()
    }

    /// The running rollout's checkpoint and counters.
    pub fn rollout(&self) -> Option<RolloutStatus> {
        let takeovers = self.control.as_ref().map_or(0, |c| c.segments().len());
        self.rollout.as_ref().map(|r| r.status(takeovers))
    }

    /// The policy's coming actions while it is in control (what the window draws and streams).
    pub fn upcoming_chunk(&self) -> Vec<RigCommand> {
        match &self.rollout {
            Some(rollout) if self.in_control() == ControlSource::Policy => rollout.upcoming(),
            _ => Vec::new(),
        }
    }

    /// The checkpoint the newest rollout on this rig ran, kept after the rollout ends: what
    /// "retrain from this loop" starts from and what deploying a new result replaces.
    pub fn deployed(&self) -> Option<&str> {
        self.deployed.as_deref()
    }

    /// The newest problem, with what to do about it.
    pub fn error(&self) -> Option<&str> {
        self.error.as_deref()
    }

    /// Shows a problem found outside the session (a caller's stream that stopped).
    pub fn report_error(&mut self, error: String) {
        self.error = Some(error);
    }
}

/// The session's control loop: real time at the rig's rate; the session paces it, serving
/// requests between ticks.
fn loop_config(rate_hz: f64) -> LoopConfig {
    LoopConfig {
        rate_hz,
        pacing: Pacing::RealTime,
        wake_on_input: false,
        ..LoopConfig::default()
    }
}

/// Keeps the last second of event times.
fn push_rate_sample(times: &mut VecDeque<Instant>, now: Instant) {
    times.push_back(now);
    while times
        .front()
        .is_some_and(|t| now.duration_since(*t) > Duration::from_secs(1))
    {
        times.pop_front();
    }
}

/// Events per second over the kept window.
fn rate_of(times: &VecDeque<Instant>) -> f64 {
    match (times.front(), times.back()) {
        (Some(first), Some(last)) if times.len() > 1 => {
            (times.len() - 1) as f64 / last.duration_since(*first).as_secs_f64().max(1e-9)
        }
        _ => 0.0,
    }
}

#[cfg(test)]
mod tests;
