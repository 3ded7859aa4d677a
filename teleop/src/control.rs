//! The control loop: a fixed-rate loop (50 Hz by default) that each tick reads the rig's state
//! and camera frames, asks the arbiter who commands, passes that source's proposal through the
//! [`SafetyFilter`], sends the filtered command to the rig and hands the tick to the recorder.
//!
//! In real time the loop also wakes as soon as new operator input arrives (an operator with a
//! [`Doorbell`]), so a headset frame reaches the arm without waiting for the next fixed tick;
//! the fixed ticks continue regardless, so the watchdog, the policy and the recorder see a
//! steady rate. In stepped mode (headless simulation) ticks follow each other as fast as the
//! machine allows on a simulated clock.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use rig::{
    CameraFrame, ControlSource, Intervention, Rig, RigCommand, RigError, RigFault, RigState,
    SafetyFilter, pose::norm, pose::sub,
};

use crate::arbiter::{
    Arbiter, Doorbell, Operator, OperatorInput, PolicySource, SourceError, TickContext,
};
use crate::keyboard::SafetyRequest;
use crate::takeover::{TakeoverEvent, TakeoverSegment};

/// How the loop keeps time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pacing {
    /// Wall-clock ticks, woken early by operator input.
    RealTime,
    /// Back-to-back ticks on a simulated clock advancing one period a tick.
    Stepped,
}

/// Loop settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopConfig {
    /// Fixed tick rate, Hz.
    pub rate_hz: f64,
    pub pacing: Pacing,
    /// Safety watchdog: a source silent this long means hold.
    pub watchdog_ns: u64,
    /// In real time, tick as soon as operator input arrives as well as at the fixed rate. Off
    /// for rigs whose every command advances a fixed simulated period.
    pub wake_on_input: bool,
}

impl LoopConfig {
    /// Settings for a rig whose every command advances one fixed period of `rate_hz` (the
    /// simulated rig): no early wake on input, so every tick is one period.
    pub fn fixed_periods(rate_hz: f64, pacing: Pacing) -> Self {
        LoopConfig {
            rate_hz,
            pacing,
            wake_on_input: false,
            ..LoopConfig::default()
        }
    }
}

impl Default for LoopConfig {
    fn default() -> Self {
        LoopConfig {
            rate_hz: 50.0,
            pacing: Pacing::RealTime,
            watchdog_ns: rig::safety::DEFAULT_WATCHDOG_NS,
            wake_on_input: true,
        }
    }
}

/// One tick, as handed to the recorder.
pub struct TickRecord<'a> {
    pub tick: u64,
    /// Loop clock, nanoseconds since the loop started.
    pub now_ns: u64,
    pub state: &'a RigState,
    /// Frames that arrived this tick (not every tick has one for every camera).
    pub new_frames: &'a [CameraFrame],
    /// Hardware faults that appeared this tick (each also latches the e-stop).
    pub new_faults: &'a [RigFault],
    /// The rig's landmarks, read with the frames: empty on a tick without new frames.
    pub new_landmarks: &'a [(String, [f64; 3])],
    pub controller: ControlSource,
    /// The commanding source's raw proposal, if it made one this tick.
    pub proposal: Option<&'a RigCommand>,
    /// What the filter let through and the rig was sent.
    pub command: &'a RigCommand,
    pub interventions: &'a [Intervention],
    pub event: Option<&'a TakeoverEvent>,
}

/// Where ticks go: the recorder's episode writer, behind an adapter.
pub trait TickSink: Send {
    /// Stores one tick.
    fn record(&mut self, tick: &TickRecord<'_>) -> Result<(), SourceError>;

    /// The loop ended; `segments` are every takeover segment, all closed.
    fn finish(&mut self, segments: &[TakeoverSegment]) -> Result<(), SourceError>;
}

/// What one tick did, for callers, tests and the benchmark.
#[derive(Debug, Clone, PartialEq)]
pub struct TickSummary {
    pub tick: u64,
    pub now_ns: u64,
    /// The rig's state as measured at the start of the tick.
    pub state: RigState,
    pub controller: ControlSource,
    /// Whether an operator signalled engagement.
    pub operator_engaged: bool,
    pub proposal: Option<RigCommand>,
    pub command: RigCommand,
    /// The command of the previous tick.
    pub previous_command: RigCommand,
    /// When the tick started (polled its sources).
    pub started_at: Instant,
    /// When the operator input behind this tick's proposal came off the network.
    pub input_received_at: Option<Instant>,
    /// When the filtered command was handed to the rig.
    pub handed_at: Instant,
    pub interventions: Vec<Intervention>,
    pub event: Option<TakeoverEvent>,
}

impl TickSummary {
    /// Network input to filtered command at the rig, for operator-driven ticks.
    pub fn latency(&self) -> Option<Duration> {
        self.input_received_at
            .map(|at| self.handed_at.saturating_duration_since(at))
    }

    /// The largest distance any arm's commanded target moved this tick.
    pub fn command_step_m(&self) -> f64 {
        rig::ArmSide::BOTH
            .iter()
            .map(|&side| {
                norm(sub(
                    self.command.arms.get(side).target.position,
                    self.previous_command.arms.get(side).target.position,
                ))
            })
            .fold(0.0, f64::max)
    }

    /// The largest distance between the proposal and the previous command: how far the source
    /// asked the arm to jump.
    pub fn proposal_step_m(&self) -> Option<f64> {
        self.proposal.map(|p| {
            rig::ArmSide::BOTH
                .iter()
                .map(|&side| {
                    norm(sub(
                        p.arms.get(side).target.position,
                        self.previous_command.arms.get(side).target.position,
                    ))
                })
                .fold(0.0, f64::max)
        })
    }
}

/// Why the loop stopped early.
#[derive(Debug, thiserror::Error)]
pub enum LoopError {
    #[error("rig: {0}")]
    Rig(#[from] RigError),
    #[error("recorder: {0}")]
    Sink(#[source] SourceError),
}

/// Requests from other threads (GUI buttons, a terminal): e-stop, clear, stop.
#[derive(Debug, Default)]
pub struct LoopControls {
    requests: Mutex<Vec<SafetyRequest>>,
    stop: AtomicBool,
    status: Mutex<LoopStatus>,
}

/// The loop's state for the GUI.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LoopStatus {
    pub tick: u64,
    pub controller: Option<ControlSource>,
    pub estop: Option<String>,
    pub takeover_segments: usize,
    pub last_interventions: Vec<Intervention>,
}

impl LoopControls {
    /// Latches the e-stop at the next tick.
    pub fn engage_estop(&self) {
        self.push(SafetyRequest::EngageEStop);
    }

    /// Clears a latched e-stop at the next tick.
    pub fn clear_estop(&self) {
        self.push(SafetyRequest::ClearEStop);
    }

    /// Ends [`ControlLoop::run`] after the current tick.
    pub fn stop(&self) {
        self.stop.store(true, Ordering::SeqCst);
    }

    /// Whether a stop was requested.
    pub fn stop_requested(&self) -> bool {
        self.stop.load(Ordering::SeqCst)
    }

    /// A snapshot of the loop's state.
    pub fn status(&self) -> LoopStatus {
        self.status
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    fn push(&self, request: SafetyRequest) {
        self.requests
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .push(request);
    }

    fn take(&self) -> Vec<SafetyRequest> {
        std::mem::take(&mut *self.requests.lock().unwrap_or_else(|e| e.into_inner()))
    }
}

/// The loop and everything it drives.
pub struct ControlLoop<R: Rig> {
    rig: R,
    config: LoopConfig,
    filter: SafetyFilter,
    arbiter: Arbiter,
    operators: Vec<Box<dyn Operator<R>>>,
    policy: Option<Box<dyn PolicySource<R>>>,
    sinks: Vec<Box<dyn TickSink>>,
    controls: Arc<LoopControls>,
    commanded: Option<RigCommand>,
    latest_frames: Vec<CameraFrame>,
    latest_landmarks: Vec<(String, [f64; 3])>,
    /// The rig's faults as last seen, so each is reported once.
    known_faults: Vec<RigFault>,
    tick: u64,
    started: Option<Instant>,
    last_ns: u64,
    advanced_ns: u64,
    finished: bool,
}

impl<R: Rig + 'static> ControlLoop<R> {
    /// A loop that holds the rig until an operator or a policy is added.
    pub fn new(rig: R, config: LoopConfig) -> Self {
        let filter = SafetyFilter::new(rig.description()).with_watchdog_ns(config.watchdog_ns);
        ControlLoop {
            rig,
            config,
            filter,
            arbiter: Arbiter::teleop(),
            operators: Vec::new(),
            policy: None,
            sinks: Vec::new(),
            controls: Arc::new(LoopControls::default()),
            commanded: None,
            latest_frames: Vec::new(),
            latest_landmarks: Vec::new(),
            known_faults: Vec::new(),
            tick: 0,
            started: None,
            last_ns: 0,
            advanced_ns: 0,
            finished: false,
        }
    }

    /// Adds an operator. The first engaged operator (in the order added) commands.
    pub fn with_operator(mut self, operator: Box<dyn Operator<R>>) -> Self {
        self.operators.push(operator);
        self
    }

    /// Adds the policy; operators then take over from it instead of driving directly.
    pub fn with_policy(mut self, policy: Box<dyn PolicySource<R>>) -> Self {
        self.policy = Some(policy);
        self.arbiter = Arbiter::supervised();
        self
    }

    /// Adds a recorder.
    pub fn with_sink(mut self, sink: Box<dyn TickSink>) -> Self {
        self.sinks.push(sink);
        self
    }

    /// The handle other threads use for e-stop, clear and stop.
    pub fn controls(&self) -> Arc<LoopControls> {
        self.controls.clone()
    }

    /// The rig.
    pub fn rig(&self) -> &R {
        &self.rig
    }

    /// The rig, mutably (e.g. to reset a simulation between episodes).
    pub fn rig_mut(&mut self) -> &mut R {
        &mut self.rig
    }

    /// Every takeover segment so far.
    pub fn segments(&self) -> Vec<TakeoverSegment> {
        self.arbiter.segments()
    }

    /// The newest frame of every camera.
    pub fn latest_frames(&self) -> &[CameraFrame] {
        &self.latest_frames
    }

    /// Latches the e-stop now (see also [`LoopControls`] from other threads). Operators forget
    /// their anchors, so none moves an arm after the clear without engaging afresh.
    pub fn engage_estop(&mut self, reason: impl Into<String>) {
        self.filter.engage_estop(reason);
        self.rig.emergency_stop();
        self.operators.iter_mut().for_each(|o| o.release());
    }

    /// Clears a latched e-stop now, bringing faulted hardware up first; the rig holds until a
    /// source proposes afresh. If the hardware cannot be brought up, the e-stop stays latched
    /// with the reason.
    pub fn clear_estop(&mut self) {
        self.filter.clear_estop();
        self.clear_hardware();
        self.operators.iter_mut().for_each(|o| o.release());
    }

    /// The rig's faults cleared after an e-stop clear; a failure latches again.
    fn clear_hardware(&mut self) {
        self.known_faults.clear();
        if let Err(error) = self.rig.clear_faults() {
            self.filter
                .engage_estop(format!("clearing the hardware's faults failed: {error}"));
        }
    }

    /// Latches the e-stop on faults the rig did not have before; returns them.
    fn latch_new_faults(&mut self) -> Vec<RigFault> {
        let faults = self.rig.faults();
        let new: Vec<RigFault> = faults
            .iter()
            .filter(|f| !self.known_faults.contains(f))
            .cloned()
            .collect();
        for fault in &new {
            tracing::error!("hardware fault: {fault}; holding until the operator clears it");
        }
        if let Some(fault) = new.first()
            && self.filter.estop_reason().is_none()
        {
            self.filter.engage_estop(format!("hardware fault: {fault}"));
        }
        self.known_faults = faults;
        new
    }

    /// Why the e-stop is latched, if it is.
    pub fn estop_reason(&self) -> Option<&str> {
        self.filter.estop_reason()
    }

    /// Replaces who may command: the operators and, for a rollout, the policy; the rig holds
    /// until a new source speaks. Going from teleop to a rollout or back starts a fresh arbiter
    /// (an open takeover is dropped: the caller closes it in its recording); within a rollout
    /// (an operator added) the takeover segments so far are kept.
    pub fn set_sources(
        &mut self,
        operators: Vec<Box<dyn Operator<R>>>,
        policy: Option<Box<dyn PolicySource<R>>>,
    ) {
        if policy.is_some() != self.policy.is_some() {
            self.arbiter = if policy.is_some() {
                Arbiter::supervised()
            } else {
                Arbiter::teleop()
            };
        }
        self.operators = operators;
        self.policy = policy;
        self.filter.forget_proposal();
    }

    /// The scene changed under the loop (a simulated rig was reset): motion restarts from where
    /// the rig is measured, and old frames are forgotten. A latched e-stop stays latched.
    pub fn restart_motion(&mut self) {
        self.filter.restart_motion();
        self.commanded = None;
        self.latest_frames.clear();
        self.latest_landmarks.clear();
        self.operators.iter_mut().for_each(|o| o.release());
        if let Some(policy) = self.policy.as_mut() {
            policy.discard_pending();
        }
    }

    /// The rate the loop ticks at, Hz.
    pub fn rate_hz(&self) -> f64 {
        self.config.rate_hz
    }

    /// Drives another rig from the next tick (the rig was reopened), returning the old one. The
    /// loop takes the new rig's control rate, the safety filter its limits; a latched e-stop
    /// stays latched.
    pub fn replace_rig(&mut self, rig: R) -> R {
        self.config.rate_hz = rig.description().control_rate_hz;
        self.filter.reconfigure(rig.description());
        let old = std::mem::replace(&mut self.rig, rig);
        self.restart_motion();
        old
    }

    /// One tick.
    pub fn tick(&mut self) -> Result<TickSummary, LoopError> {
        let started_at = Instant::now();
        let now_ns = self.clock_ns();
        let dt_s = now_ns.saturating_sub(self.last_ns) as f64 * 1e-9;
        let state = self.rig.read_state()?;
        let new_frames = self.rig.capture()?;
        for frame in &new_frames {
            match self
                .latest_frames
                .iter_mut()
                .find(|f| f.camera == frame.camera)
            {
                Some(slot) => *slot = frame.clone(),
                None => self.latest_frames.push(frame.clone()),
            }
        }
        let new_faults = self.latch_new_faults();
        // Landmarks are an observation like the frames, so they are read with them.
        if !new_frames.is_empty() {
            self.latest_landmarks = self.rig.landmarks();
        }
        let previous_command = self.commanded.unwrap_or_else(|| RigCommand::hold(&state));

        // One view of this tick for every source. Every operator is polled each tick so their
        // state (clutch anchors, e-stop keys) stays current; the first engaged one commands.
        let context = TickContext {
            rig: &self.rig,
            state: &state,
            commanded: &previous_command,
            frames: &self.latest_frames,
            landmarks: &self.latest_landmarks,
            tick: self.tick,
            now_ns,
            dt_s,
        };
        let inputs: Vec<OperatorInput> = self
            .operators
            .iter_mut()
            .map(|o| o.poll(&context))
            .collect();
        let mut requests = self.controls.take();
        requests.extend(inputs.iter().flat_map(|i| i.safety.iter().copied()));
        // The context borrows the rig, so the filter and operators are reached field by field
        // here (what `engage_estop` and `clear_estop` do); the rig itself is told below.
        for request in &requests {
            match request {
                SafetyRequest::EngageEStop => self.filter.engage_estop("e-stop requested"),
                SafetyRequest::ClearEStop => self.filter.clear_estop(),
            }
        }
        if !requests.is_empty() {
            self.operators.iter_mut().for_each(|o| o.release());
        }
        let leader = inputs
            .iter()
            .position(|i| i.signal.engaged)
            .or((!inputs.is_empty()).then_some(0));
        let decision = self
            .arbiter
            .decide(self.tick, now_ns, leader.map(|i| &inputs[i].signal));
        if let Some(policy) = self.policy.as_mut() {
            policy.observe(&context);
        }
        match &decision.event {
            Some(TakeoverEvent::Started(_)) => {
                if let Some(policy) = self.policy.as_mut() {
                    policy.pause();
                    policy.discard_pending();
                }
                if let Some(i) = leader {
                    self.operators[i].takeover_started();
                }
                self.filter.forget_proposal();
            }
            Some(TakeoverEvent::Ended(_)) => {
                // The policy resumes from a fresh inference on what the rig looks like now.
                if let Some(policy) = self.policy.as_mut() {
                    policy.discard_pending();
                    policy.resume();
                }
                self.filter.forget_proposal();
            }
            None => {}
        }

        let (proposal, input_received_at) = match decision.controller {
            ControlSource::Operator => {
                let input = &inputs[leader.expect("an operator commands")];
                (
                    input.proposal,
                    input.received_at.filter(|_| input.proposal.is_some()),
                )
            }
            ControlSource::Policy => {
                let policy = self
                    .policy
                    .as_mut()
                    .expect("supervised loops have a policy");
                match policy.act(&context) {
                    Ok(action) => (action, None),
                    Err(why) => {
                        tracing::warn!("policy failed at tick {}: {why}; holding", self.tick);
                        (None, None)
                    }
                }
            }
            ControlSource::Hold => (None, None),
        };

        // The sources are done with the rig: it hears of the e-stop requests now.
        for request in &requests {
            match request {
                SafetyRequest::EngageEStop => self.rig.emergency_stop(),
                SafetyRequest::ClearEStop => self.clear_hardware(),
            }
        }
        let output = self.filter.filter(now_ns, proposal.as_ref(), &state);
        self.rig.send(&output.command)?;
        let handed_at = Instant::now();
        let command = *output.command.command();
        self.commanded = Some(command);

        let record = TickRecord {
            tick: self.tick,
            now_ns,
            state: &state,
            new_frames: &new_frames,
            new_faults: &new_faults,
            new_landmarks: if new_frames.is_empty() {
                &[]
            } else {
                &self.latest_landmarks
            },
            controller: decision.controller,
            proposal: proposal.as_ref(),
            command: &command,
            interventions: &output.interventions,
            event: decision.event.as_ref(),
        };
        for sink in &mut self.sinks {
            sink.record(&record).map_err(LoopError::Sink)?;
        }
        {
            let mut status = self
                .controls
                .status
                .lock()
                .unwrap_or_else(|e| e.into_inner());
            status.tick = self.tick;
            status.controller = Some(decision.controller);
            status.estop = self.filter.estop_reason().map(str::to_owned);
            status.takeover_segments = self.arbiter.segments().len();
            status.last_interventions = output.interventions.clone();
        }

        // Physics after the command is out, so it adds nothing to input latency.
        let advance_to = match self.config.pacing {
            Pacing::Stepped => now_ns + self.period_ns(),
            Pacing::RealTime => now_ns,
        };
        if advance_to > self.advanced_ns {
            self.rig
                .advance((advance_to - self.advanced_ns) as f64 * 1e-9);
            self.advanced_ns = advance_to;
        }
        let summary = TickSummary {
            tick: self.tick,
            now_ns,
            state,
            controller: decision.controller,
            operator_engaged: leader.is_some_and(|i| inputs[i].signal.engaged),
            proposal,
            command,
            previous_command,
            started_at,
            input_received_at,
            handed_at,
            interventions: output.interventions,
            event: decision.event,
        };
        self.tick += 1;
        self.last_ns = now_ns;
        Ok(summary)
    }

    /// Ticks until `on_tick` returns false or a stop is requested, pacing as configured, then
    /// finishes (closing any open takeover segment and the sinks).
    pub fn run(
        &mut self,
        mut on_tick: impl FnMut(&TickSummary, &R) -> bool,
    ) -> Result<Vec<TakeoverSegment>, LoopError> {
        let doorbell: Option<Arc<dyn Doorbell>> = if self.config.wake_on_input {
            self.operators.iter().find_map(|o| o.doorbell())
        } else {
            None
        };
        let period = Duration::from_nanos(self.period_ns());
        let mut next_deadline: Option<Instant> = None;
        loop {
            if self.controls.stop_requested() {
                break;
            }
            let seen = doorbell.as_ref().map(|d| d.version());
            let summary = self.tick()?;
            if !on_tick(&summary, &self.rig) {
                break;
            }
            if self.config.pacing == Pacing::RealTime {
                let now = Instant::now();
                let deadline = next_deadline.unwrap_or(now);
                if now >= deadline {
                    // A fixed tick just ran (or we fell behind): schedule the next one.
                    let mut next = deadline + period;
                    if next <= now {
                        next = now + period;
                    }
                    next_deadline = Some(next);
                }
                let deadline = next_deadline.expect("set above");
                match (&doorbell, seen) {
                    (Some(bell), Some(seen)) => {
                        bell.wait_for_change(seen, deadline);
                    }
                    _ => std::thread::sleep(deadline.saturating_duration_since(Instant::now())),
                }
            }
        }
        self.finish()
    }

    /// Closes any open takeover segment and the sinks; returns every segment.
    pub fn finish(&mut self) -> Result<Vec<TakeoverSegment>, LoopError> {
        if !self.finished {
            self.finished = true;
            self.arbiter.finish(self.tick, self.last_ns);
            let segments = self.arbiter.segments();
            for sink in &mut self.sinks {
                sink.finish(&segments).map_err(LoopError::Sink)?;
            }
        }
        Ok(self.arbiter.segments())
    }

    /// Runs the loop on a thread of its own; join the handle to get the loop back.
    pub fn spawn(
        mut self,
        mut on_tick: impl FnMut(&TickSummary, &R) -> bool + Send + 'static,
    ) -> std::io::Result<LoopThread<R>> {
        let controls = self.controls();
        let thread = std::thread::Builder::new()
            .name("control-loop".into())
            .spawn(move || {
                let result = self.run(&mut on_tick);
                (self, result)
            })?;
        Ok(LoopThread { controls, thread })
    }

    fn period_ns(&self) -> u64 {
        (1e9 / self.config.rate_hz) as u64
    }

    fn clock_ns(&mut self) -> u64 {
        match self.config.pacing {
            Pacing::Stepped => self.tick * self.period_ns(),
            Pacing::RealTime => {
                let started = *self.started.get_or_insert_with(Instant::now);
                started.elapsed().as_nanos() as u64
            }
        }
    }
}

/// A loop running on its own thread.
pub struct LoopThread<R: Rig> {
    controls: Arc<LoopControls>,
    thread: std::thread::JoinHandle<LoopOutcome<R>>,
}

/// What a finished loop thread hands back.
pub type LoopOutcome<R> = (ControlLoop<R>, Result<Vec<TakeoverSegment>, LoopError>);

impl<R: Rig> LoopThread<R> {
    /// The loop's controls.
    pub fn controls(&self) -> Arc<LoopControls> {
        self.controls.clone()
    }

    /// Asks the loop to stop and waits for it.
    pub fn stop(self) -> LoopOutcome<R> {
        self.controls.stop();
        self.join()
    }

    /// Waits for the loop to end by itself.
    pub fn join(self) -> LoopOutcome<R> {
        match self.thread.join() {
            Ok(outcome) => outcome,
            Err(panic) => std::panic::resume_unwind(panic),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibration::Calibration;
    use crate::clutch::{Clutch, ClutchConfig};
    use crate::keyboard::{Key, KeyBindings, KeyboardTeleop};
    use crate::kinematic::KinematicRig;
    use crate::operator::{KeyboardOperator, QuestOperator};
    use crate::quest::{ControllerPose, HeadsetState};
    use crate::slot::LatestSlot;
    use crate::takeover::TakeoverReason;
    use crate::waypoints::WaypointPolicy;
    use rig::Robot;

    const DT: f64 = 0.02;

    fn stepped() -> LoopConfig {
        LoopConfig {
            pacing: Pacing::Stepped,
            ..LoopConfig::default()
        }
    }

    fn right_hand(slot: &LatestSlot<HeadsetState>, position: [f64; 3], grip: f32) {
        slot.update(|h| {
            h.client = Some("127.0.0.1:1".parse().unwrap());
            h.hands.right.pose = Some(ControllerPose {
                position,
                orientation: [0.0, 0.0, 0.0, 1.0],
                received: Instant::now(),
            });
            h.hands.right.inputs.press_middle = grip;
        });
    }

    fn headset_loop() -> (ControlLoop<KinematicRig>, Arc<LatestSlot<HeadsetState>>) {
        let slot = Arc::new(LatestSlot::new(HeadsetState::default()));
        let operator = QuestOperator::new(
            slot.clone(),
            Clutch::new(ClutchConfig::default(), Calibration::default()),
            None,
        );
        let control =
            ControlLoop::new(KinematicRig::tabletop(), stepped()).with_operator(Box::new(operator));
        (control, slot)
    }

    fn has(summary: &TickSummary, f: impl Fn(&Intervention) -> bool) -> bool {
        summary.interventions.iter().any(f)
    }

    #[test]
    fn the_arm_follows_the_controller_from_where_it_was_without_a_jump_at_engage() {
        let (mut control, slot) = headset_loop();
        let start = control
            .rig()
            .clone()
            .read_state()
            .unwrap()
            .arms
            .right
            .pose
            .position;
        let mut steps = Vec::new();
        for k in 0..60 {
            // The hand is far from the arm in the app's frame; only its motion counts.
            right_hand(&slot, [3.0 + 0.001 * k as f64, 1.5, -2.0], 1.0);
            steps.push(control.tick().unwrap());
        }
        assert_eq!(steps[0].command_step_m(), 0.0, "engage tick");
        assert_eq!(steps[0].proposal_step_m(), Some(0.0));
        let end = control
            .rig()
            .clone()
            .read_state()
            .unwrap()
            .arms
            .right
            .pose
            .position;
        assert!(
            (end[0] - start[0] - 0.059).abs() < 2e-3,
            "moved {:?} -> {:?}",
            start,
            end
        );
        assert!((end[1] - start[1]).abs() < 1e-12 && (end[2] - start[2]).abs() < 1e-12);
        assert!(
            steps
                .iter()
                .all(|s| s.controller == ControlSource::Operator)
        );
    }

    #[test]
    fn a_silent_headset_makes_the_rig_hold_after_the_watchdog() {
        let (mut control, slot) = headset_loop();
        for k in 0..10 {
            right_hand(&slot, [0.01 * k as f64, 1.0, 0.0], 1.0);
            control.tick().unwrap();
        }
        // Frames stop; the last proposal (further right) stays in force until the watchdog.
        let summaries: Vec<TickSummary> = (0..20).map(|_| control.tick().unwrap()).collect();
        let fired = summaries
            .iter()
            .position(|s| has(s, |i| matches!(i, Intervention::WatchdogHold { .. })))
            .expect("watchdog fired");
        let silent_s = (fired + 1) as f64 * DT;
        assert!(
            silent_s > 0.2 && silent_s <= 0.2 + DT + 1e-9,
            "fired after {silent_s} s"
        );
        let held = summaries[fired].command;
        assert!(
            summaries[fired..].iter().all(|s| s.command == held),
            "holds still"
        );
    }

    #[test]
    fn targets_outside_the_workspace_are_clamped() {
        let (mut control, slot) = headset_loop();
        for k in 0..80 {
            // Raise the controller 2 m: robot +z, past the box's 0.4 m ceiling.
            right_hand(&slot, [0.0, 1.0 + 0.025 * k as f64, 0.0], 1.0);
            let s = control.tick().unwrap();
            assert!(s.command.arms.right.target.position[2] <= 0.4 + 1e-12);
            if k == 79 {
                assert!(has(&s, |i| matches!(
                    i,
                    Intervention::ClampedToWorkspace {
                        arm: rig::ArmSide::Right
                    }
                )));
                assert!((s.command.arms.right.target.position[2] - 0.4).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn the_estop_key_latches_until_cleared_and_motion_resumes_without_a_jump() {
        let keyboard = Arc::new(Mutex::new(KeyboardTeleop::new(KeyBindings::default())));
        let mut control = ControlLoop::new(KinematicRig::tabletop(), stepped())
            .with_operator(Box::new(KeyboardOperator::new(keyboard.clone())));
        let press = |key| keyboard.lock().unwrap().key_down(key);
        press(Key::Char('d'));
        for _ in 0..10 {
            control.tick().unwrap();
        }
        press(Key::Escape);
        let stopped = control.tick().unwrap();
        assert!(has(&stopped, |i| matches!(
            i,
            Intervention::EStopHold { .. }
        )));
        for _ in 0..20 {
            let s = control.tick().unwrap();
            assert!(
                has(&s, |i| matches!(i, Intervention::EStopHold { .. })),
                "latched"
            );
            assert_eq!(
                s.command, stopped.command,
                "'d' is still held but nothing moves"
            );
        }
        assert!(control.controls().status().estop.is_some());
        press(Key::Enter);
        let cleared = control.tick().unwrap();
        assert!(
            cleared.interventions.is_empty(),
            "{:?}",
            cleared.interventions
        );
        let limits = control.rig().description().arms.right.limits;
        for _ in 0..10 {
            let s = control.tick().unwrap();
            assert!(s.command_step_m() <= limits.max_speed * DT + 1e-12);
        }
        assert!(control.controls().status().estop.is_none());
    }

    #[test]
    fn takeover_switches_on_the_next_tick_discards_the_chunk_and_resumes_from_a_fresh_inference() {
        let keyboard = Arc::new(Mutex::new(KeyboardTeleop::new(KeyBindings::default())));
        let policy = Arc::new(Mutex::new(WaypointPolicy::new(
            rig::ArmSide::Right,
            vec![[0.3, 0.2, 0.15], [0.1, -0.2, 0.15]],
            0.005,
            16,
        )));
        let mut control = ControlLoop::new(KinematicRig::tabletop(), stepped())
            .with_operator(Box::new(KeyboardOperator::new(keyboard.clone())))
            .with_policy(Box::new(policy.clone()));
        for _ in 0..10 {
            assert_eq!(control.tick().unwrap().controller, ControlSource::Policy);
        }
        assert_eq!(
            policy.lock().unwrap().inferences,
            1,
            "one chunk of 16 in use"
        );
        keyboard.lock().unwrap().key_down(Key::Space);
        let first = control.tick().unwrap();
        assert_eq!(
            first.controller,
            ControlSource::Operator,
            "operator from the next tick"
        );
        assert!(
            matches!(first.event, Some(TakeoverEvent::Started(ref s)) if s.reason == TakeoverReason::Key && s.start_tick == 10)
        );
        assert_eq!(policy.lock().unwrap().discarded, 1, "pending chunk dropped");
        for _ in 0..5 {
            let s = control.tick().unwrap();
            assert_eq!(s.controller, ControlSource::Operator);
            assert!(
                s.command_step_m() < 0.02,
                "the operator holds (braking from the policy's motion)"
            );
        }
        keyboard.lock().unwrap().key_up(Key::Space);
        let back = control.tick().unwrap();
        assert_eq!(back.controller, ControlSource::Policy);
        assert!(matches!(back.event, Some(TakeoverEvent::Ended(ref s)) if s.end_tick == Some(16)));
        assert_eq!(
            policy.lock().unwrap().inferences,
            2,
            "fresh inference at resume"
        );
        let segments = control.finish().unwrap();
        assert_eq!(segments.len(), 1);
        assert_eq!(
            (segments[0].start_tick, segments[0].end_tick),
            (10, Some(16))
        );
    }

    #[test]
    fn new_sources_within_a_rollout_keep_its_takeover_segments_and_leaving_it_drops_them() {
        let keyboard = Arc::new(Mutex::new(KeyboardTeleop::new(KeyBindings::default())));
        let policy = || {
            Box::new(Arc::new(Mutex::new(WaypointPolicy::new(
                rig::ArmSide::Right,
                vec![[0.3, 0.2, 0.15]],
                0.005,
                16,
            )))) as Box<dyn PolicySource<KinematicRig>>
        };
        let operator = || Box::new(KeyboardOperator::new(keyboard.clone())) as Box<dyn Operator<_>>;
        let mut control = ControlLoop::new(KinematicRig::tabletop(), stepped())
            .with_operator(operator())
            .with_policy(policy());
        control.tick().unwrap();
        keyboard.lock().unwrap().key_down(Key::Space);
        control.tick().unwrap();
        keyboard.lock().unwrap().key_up(Key::Space);
        control.tick().unwrap();
        assert_eq!(control.segments().len(), 1);
        // An operator joins the rollout (a headset connected): the segment so far stays.
        control.set_sources(vec![operator(), operator()], Some(policy()));
        assert_eq!(control.segments().len(), 1);
        // The rollout ends: teleop has no segments.
        control.set_sources(vec![operator()], None);
        assert!(control.segments().is_empty());
        assert_eq!(control.tick().unwrap().controller, ControlSource::Operator);
    }

    /// A policy whose network output turned to NaN.
    /// A kinematic rig whose hardware faults on request, counting the loop's calls.
    #[derive(Default, Clone)]
    struct Hardware {
        faults: Arc<Mutex<Vec<RigFault>>>,
        stops: Arc<Mutex<usize>>,
        clear_fails: Arc<Mutex<bool>>,
    }

    struct FaultyRig {
        inner: KinematicRig,
        hardware: Hardware,
    }

    impl Robot for FaultyRig {
        fn description(&self) -> &rig::RigDescription {
            self.inner.description()
        }

        fn read_state(&mut self) -> Result<RigState, RigError> {
            self.inner.read_state()
        }

        fn send(&mut self, command: &rig::SafeCommand) -> Result<(), RigError> {
            self.inner.send(command)
        }
    }

    impl Rig for FaultyRig {
        fn advance(&mut self, dt_s: f64) {
            self.inner.advance(dt_s)
        }

        fn capture(&mut self) -> Result<Vec<CameraFrame>, RigError> {
            self.inner.capture()
        }

        fn faults(&self) -> Vec<RigFault> {
            self.hardware.faults.lock().unwrap().clone()
        }

        fn emergency_stop(&mut self) {
            *self.hardware.stops.lock().unwrap() += 1;
        }

        fn clear_faults(&mut self) -> Result<(), RigError> {
            if *self.hardware.clear_fails.lock().unwrap() {
                return Err(RigError::Disconnected {
                    device: "left arm".into(),
                    detail: "connection refused".into(),
                });
            }
            self.hardware.faults.lock().unwrap().clear();
            Ok(())
        }
    }

    /// Keeps the faults each tick hands the sinks.
    struct FaultLog(Arc<Mutex<Vec<RigFault>>>);

    impl TickSink for FaultLog {
        fn record(&mut self, tick: &TickRecord<'_>) -> Result<(), SourceError> {
            self.0.lock().unwrap().extend_from_slice(tick.new_faults);
            Ok(())
        }

        fn finish(&mut self, _: &[TakeoverSegment]) -> Result<(), SourceError> {
            Ok(())
        }
    }

    #[test]
    fn a_hardware_fault_latches_the_estop_until_the_operator_clears_it() {
        let hardware = Hardware::default();
        let logged = Arc::new(Mutex::new(Vec::new()));
        let rig = FaultyRig {
            inner: KinematicRig::tabletop(),
            hardware: hardware.clone(),
        };
        let mut control = ControlLoop::new(rig, stepped())
            .with_operator(Box::new(crate::testing::Nudge {
                side: rig::ArmSide::Right,
                step: 0.001,
            }))
            .with_sink(Box::new(FaultLog(logged.clone())));
        let x = |summary: &TickSummary| summary.command.arms.right.target.position[0];
        let moving = (0..5).map(|_| control.tick().unwrap()).last().unwrap();
        let fault = RigFault {
            device: "left arm (192.168.1.10)".into(),
            detail: "C31: collision detected".into(),
        };
        hardware.faults.lock().unwrap().push(fault.clone());
        let held: Vec<TickSummary> = (0..5).map(|_| control.tick().unwrap()).collect();
        assert!(
            held.iter().all(|s| (x(s) - x(&moving)).abs() < 1e-12),
            "held"
        );
        let reason = control.estop_reason().unwrap().to_string();
        assert!(
            reason.contains("C31") && reason.contains("left arm"),
            "{reason}"
        );
        assert_eq!(
            *logged.lock().unwrap(),
            vec![fault.clone()],
            "reported once"
        );
        // A clear that cannot bring the hardware up leaves the loop latched.
        *hardware.clear_fails.lock().unwrap() = true;
        control.clear_estop();
        control.tick().unwrap();
        assert!(
            control
                .estop_reason()
                .unwrap()
                .contains("connection refused")
        );
        // A clear that can lets the arm move again.
        *hardware.clear_fails.lock().unwrap() = false;
        control.controls().clear_estop();
        let after: Vec<TickSummary> = (0..3).map(|_| control.tick().unwrap()).collect();
        assert!(control.estop_reason().is_none());
        assert!(hardware.faults.lock().unwrap().is_empty());
        assert!(x(after.last().unwrap()) > x(&moving) + 1e-4, "moving again");
        // The e-stop key reaches the hardware too.
        control.controls().engage_estop();
        control.tick().unwrap();
        assert_eq!(*hardware.stops.lock().unwrap(), 1);
    }

    struct NanPolicy;

    impl<R> PolicySource<R> for NanPolicy {
        fn act(&mut self, context: &TickContext<'_, R>) -> Result<Option<RigCommand>, SourceError> {
            let mut command = *context.commanded;
            command.arms.left.target.position[1] = f64::NAN;
            Ok(Some(command))
        }

        fn discard_pending(&mut self) {}
    }

    #[test]
    fn a_non_finite_policy_action_is_dropped_and_the_rig_holds_on_the_watchdog() {
        let mut control =
            ControlLoop::new(KinematicRig::tabletop(), stepped()).with_policy(Box::new(NanPolicy));
        let start = control.tick().unwrap();
        assert!(has(&start, |i| *i == Intervention::NonFinite));
        for _ in 0..20 {
            let s = control.tick().unwrap();
            assert!(has(&s, |i| *i == Intervention::NonFinite));
            assert!(s.command.arms.left.is_finite() && s.command == start.command);
        }
    }

    #[test]
    fn a_loop_on_its_own_thread_runs_at_its_rate_and_stops_on_request() {
        let config = LoopConfig {
            pacing: Pacing::RealTime,
            ..LoopConfig::default()
        };
        let control = ControlLoop::new(KinematicRig::tabletop(), config);
        let started = Instant::now();
        let thread = control.spawn(|_, _| true).unwrap();
        std::thread::sleep(Duration::from_millis(300));
        let (control, result) = thread.stop();
        result.unwrap();
        let ticks = control.rig().commands_received() as f64;
        let expected = started.elapsed().as_secs_f64() * 50.0;
        assert!(
            (ticks - expected).abs() <= 3.0,
            "{ticks} ticks, expected about {expected}"
        );
    }
}
