//! One arm as crease drives it. The control loop hands over table-frame targets (50 Hz); a
//! thread of the arm's own streams servo targets at the servo rate (100 Hz), each step no longer
//! than the arm's configured speed allows, so no single command asks the controller for more
//! (the controller would move "at once, at maximum speed" and fault with C24). Gripper changes
//! become tool-output transitions. Any fault stops the streaming until [`Lite6Arm::clear_fault`]
//! runs the start-up sequence again; a dropped connection is reconnected in the background, and
//! nothing is queued meanwhile: the arm streams the newest target once it is cleared.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use rig::pose::angle_difference;
use rig::{ArmCommand, ArmState, DeviceStatus, EStopLine, EePose, RigFault, StreamStats};

use crate::client::{GripperCommand, Lite6Error};
use crate::codes::ErrorCode;
use crate::frames::BasePose;
use crate::protocol::MotionState;
use crate::session::{Endpoint, Session};

/// How one arm is reached and driven.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmConfig {
    /// The arm's name in messages (`left`, `right`).
    pub name: String,
    pub endpoint: Endpoint,
    pub base: BasePose,
    /// The fastest the streamed target moves, m/s (keep it under the arm's 0.5 m/s).
    pub max_speed: f64,
    /// The fastest the streamed heading turns, rad/s.
    pub max_yaw_rate: f64,
    /// Servo targets per second.
    pub servo_rate_hz: f64,
    /// How often the control loop sends a new target: each one's move is spread over the servo
    /// periods until the next, so the arm moves evenly rather than in a step and a pause.
    pub control_rate_hz: f64,
    /// A report older than this means the arm's state is unknown.
    pub report_max_age: Duration,
}

/// Why an arm is not being commanded (the arm's name is not in it: whoever shows it names the
/// device).
#[derive(Debug, Clone, PartialEq)]
pub struct ArmFault {
    /// The controller's error code, when the controller raised one.
    pub code: Option<ErrorCode>,
    /// What happened, with the code's meaning.
    pub detail: String,
}

impl ArmFault {
    fn from_error(error: &Lite6Error) -> ArmFault {
        let code = match error {
            Lite6Error::Fault { code, .. } => Some(*code),
            _ => None,
        };
        ArmFault {
            code,
            detail: error.to_string(),
        }
    }
}

/// How an arm's connection is doing, for the window's device list.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmHealth {
    pub fault: Option<ArmFault>,
    /// Age of the newest report.
    pub report_age: Option<Duration>,
    /// Reports per second, as they arrive.
    pub report_rate_hz: Option<f64>,
    /// How long the last servo command took to be answered.
    pub reply_latency: Option<Duration>,
}

/// How many recent reply times [`StreamStats`] keeps.
pub const LATENCIES_KEPT: usize = 4096;

/// A Lite6 arm streaming servo targets on a thread of its own.
pub struct Lite6Arm {
    config: ArmConfig,
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
}

#[derive(Default)]
struct Shared {
    /// The newest target from the control loop.
    target: Mutex<Option<ArmCommand>>,
    status: Mutex<Status>,
    emergency_stop: AtomicBool,
    clear: AtomicBool,
    /// From a clear's request until its start-up sequence has finished, well or not.
    clearing: AtomicBool,
    quit: AtomicBool,
}

#[derive(Default)]
struct Status {
    fault: Option<ArmFault>,
    /// The gripper as last commanded: `true` closed.
    gripper_closed: bool,
    measured: Option<(EePose, Instant)>,
    report_rate_hz: Option<f64>,
    reply_latency: Option<Duration>,
    stream: StreamStats,
}

impl Lite6Arm {
    /// Starts the arm's controller (the start-up sequence; its errors are returned, e.g. a
    /// controller that is not a Lite6) and its streaming thread.
    pub fn start(config: ArmConfig) -> Result<Lite6Arm, Lite6Error> {
        let session = Session::start(config.endpoint)?;
        let shared = Arc::new(Shared::default());
        let thread = {
            let (config, shared) = (config.clone(), shared.clone());
            std::thread::spawn(move || Streamer::new(config, session).run(&shared))
        };
        Ok(Lite6Arm {
            config,
            shared,
            thread: Some(thread),
        })
    }

    /// The arm's name.
    pub fn name(&self) -> &str {
        &self.config.name
    }

    /// The newest target; the streaming thread moves towards it.
    pub fn command(&self, command: ArmCommand) {
        *lock(&self.shared.target) = Some(command);
    }

    /// Stops streaming new targets: the arm stays at the last one it was sent.
    pub fn hold(&self) {
        *lock(&self.shared.target) = None;
    }

    /// The measured pose (table frame) and the gripper as commanded, or why there is none.
    pub fn state(&self) -> Result<ArmState, ArmFault> {
        let status = lock(&self.shared.status);
        if let Some(fault) = &status.fault {
            return Err(fault.clone());
        }
        match status.measured {
            Some((pose, at)) if at.elapsed() <= self.config.report_max_age => Ok(ArmState {
                pose,
                gripper: if status.gripper_closed { 0.0 } else { 1.0 },
            }),
            _ => Err(ArmFault {
                code: None,
                detail: format!(
                    "no report for {} ms",
                    self.config.report_max_age.as_millis()
                ),
            }),
        }
    }

    /// The fault that stopped the streaming, if one did.
    pub fn fault(&self) -> Option<ArmFault> {
        lock(&self.shared.status).fault.clone()
    }

    /// The connection's fault, report age and rate, and reply latency.
    pub fn health(&self) -> ArmHealth {
        let status = lock(&self.shared.status);
        ArmHealth {
            fault: status.fault.clone(),
            report_age: status.measured.map(|(_, at)| at.elapsed()),
            report_rate_hz: status.report_rate_hz,
            reply_latency: status.reply_latency,
        }
    }

    /// What the streaming has sent since the arm started.
    pub fn stream_stats(&self) -> StreamStats {
        StreamStats {
            step_limit_m: self.config.max_speed / self.config.servo_rate_hz,
            ..lock(&self.shared.status).stream.clone()
        }
    }

    /// A fault of this arm as the operator is shown it.
    fn rig_fault(&self, fault: ArmFault) -> RigFault {
        RigFault {
            device: rig::Arm::device(self),
            detail: fault.detail,
        }
    }

    /// Sends the controller's stop state now and stops streaming until cleared.
    pub fn emergency_stop(&self) {
        request_stop(&self.shared);
    }

    /// [`Lite6Arm::emergency_stop`] for another thread: the streaming thread acts on it.
    pub fn estop_line(&self) -> EStopLine {
        let shared = self.shared.clone();
        EStopLine::new(move || request_stop(&shared))
    }

    /// Runs the start-up sequence again on the streaming thread, then streams from where the
    /// arm is measured; returns at once ([`Lite6Arm::clearing`] says when it is done).
    pub fn clear_fault(&self) {
        self.hold();
        self.shared.clearing.store(true, Ordering::SeqCst);
        self.shared.clear.store(true, Ordering::SeqCst);
    }

    /// Whether a clear is on its way: its fault, if any, is the one being cleared.
    pub fn clearing(&self) -> bool {
        self.shared.clearing.load(Ordering::SeqCst)
    }
}

impl rig::Arm for Lite6Arm {
    fn device(&self) -> String {
        format!("{} arm", self.config.name)
    }

    fn state(&self) -> Result<ArmState, RigFault> {
        Lite6Arm::state(self).map_err(|fault| self.rig_fault(fault))
    }

    fn command(&self, command: ArmCommand) {
        Lite6Arm::command(self, command)
    }

    fn hold(&self) {
        Lite6Arm::hold(self)
    }

    fn fault(&self) -> Option<RigFault> {
        Lite6Arm::fault(self).map(|fault| self.rig_fault(fault))
    }

    fn clearing(&self) -> bool {
        Lite6Arm::clearing(self)
    }

    fn status(&self) -> DeviceStatus {
        let health = self.health();
        DeviceStatus {
            device: rig::Arm::device(self),
            fault: health.fault.map(|fault| fault.detail),
            rate_hz: health.report_rate_hz,
            last_heard: health.report_age,
            reply_latency: health.reply_latency,
        }
    }

    fn emergency_stop(&self) {
        Lite6Arm::emergency_stop(self)
    }

    fn estop_line(&self) -> EStopLine {
        Lite6Arm::estop_line(self)
    }

    fn clear_fault(&self) {
        Lite6Arm::clear_fault(self)
    }

    fn stream_stats(&self) -> Option<StreamStats> {
        Some(Lite6Arm::stream_stats(self))
    }
}

impl Drop for Lite6Arm {
    fn drop(&mut self) {
        self.shared.quit.store(true, Ordering::SeqCst);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// No target from now on, and the controller's stop state at the next servo period.
fn request_stop(shared: &Shared) {
    *lock(&shared.target) = None;
    shared.emergency_stop.store(true, Ordering::SeqCst);
}

/// One answered servo command: its reply time and the step it asked for.
fn record_command(status: &mut Status, latency: Duration, step_m: f64) {
    status.reply_latency = Some(latency);
    let stream = &mut status.stream;
    stream.commands += 1;
    stream.largest_step_m = stream.largest_step_m.max(step_m);
    if stream.reply_latencies.len() == LATENCIES_KEPT {
        stream.reply_latencies.pop_front();
    }
    stream.reply_latencies.push_back(latency);
}

fn lock<T>(mutex: &Mutex<T>) -> MutexGuard<'_, T> {
    mutex.lock().unwrap_or_else(|e| e.into_inner())
}

/// The streaming thread's state.
struct Streamer {
    config: ArmConfig,
    session: Option<Session>,
    /// The servo target last sent, table frame; `None` until the arm is measured.
    servo: Option<EePose>,
    /// The control loop's target being moved to, and how far each servo step moves towards it.
    leg: Option<Leg>,
    gripper_closed: Option<bool>,
    /// When a dropped connection was last tried again.
    last_attempt: Option<Instant>,
    /// When the current connection was made: a report stream that never starts is as stale as
    /// one that stopped.
    connected_at: Instant,
}

/// One control target's move, spread over the servo periods until the next target.
#[derive(Debug, Clone, Copy)]
struct Leg {
    to: EePose,
    /// Metres and radians per servo step.
    step_m: f64,
    turn_rad: f64,
}

/// How often a dropped connection is tried again.
const RECONNECT_EVERY: Duration = Duration::from_millis(500);

impl Streamer {
    fn new(config: ArmConfig, session: Session) -> Streamer {
        Streamer {
            config,
            session: Some(session),
            servo: None,
            leg: None,
            gripper_closed: None,
            last_attempt: None,
            connected_at: Instant::now(),
        }
    }

    fn run(mut self, shared: &Shared) {
        let period = Duration::from_secs_f64(1.0 / self.config.servo_rate_hz);
        let mut next = Instant::now();
        while !shared.quit.load(Ordering::SeqCst) {
            self.cycle(shared);
            next += period;
            match next.checked_duration_since(Instant::now()) {
                Some(wait) => std::thread::sleep(wait),
                None => next = Instant::now(),
            }
        }
    }

    /// One servo period: requests first (e-stop before anything), then the measurement, then
    /// a target if the arm may be commanded.
    fn cycle(&mut self, shared: &Shared) {
        if shared.emergency_stop.swap(false, Ordering::SeqCst) {
            self.stop(shared);
        }
        if shared.clear.swap(false, Ordering::SeqCst) {
            self.restart(shared);
            // A clear asked for again meanwhile is still on its way.
            if !shared.clear.load(Ordering::SeqCst) {
                shared.clearing.store(false, Ordering::SeqCst);
            }
        }
        if self.session.is_none() {
            self.reconnect(shared);
            return;
        }
        self.measure(shared);
        if lock(&shared.status).fault.is_some() {
            return;
        }
        let target = *lock(&shared.target);
        if let Some(target) = target
            && let Err(error) = self.stream(target, shared)
        {
            self.fail(shared, &error);
        }
    }

    fn stop(&mut self, shared: &Shared) {
        // Faulted first, so nothing reads the arm as healthy while the stop is on its way.
        lock(&shared.status).fault.get_or_insert(ArmFault {
            code: None,
            detail: "e-stop: the controller is sent its stop state".into(),
        });
        self.servo = None;
        self.leg = None;
        if let Some(session) = &mut self.session {
            // Sent whatever else fails: the controller stops its arm on this.
            let _ = session.client.set_state(MotionState::Stopped);
        }
    }

    /// The start-up sequence again on a live connection (a new one if it dropped).
    fn restart(&mut self, shared: &Shared) {
        self.session = None;
        self.servo = None;
        self.leg = None;
        self.gripper_closed = None;
        match Session::start(self.config.endpoint) {
            Ok(session) => {
                self.session = Some(session);
                self.connected_at = Instant::now();
                lock(&shared.status).fault = None;
            }
            Err(error) => self.fail(shared, &error),
        }
    }

    /// Reconnects a dropped connection in the background: the reports come back, the
    /// commanding waits for the operator's clear.
    fn reconnect(&mut self, shared: &Shared) {
        if self
            .last_attempt
            .is_some_and(|at| at.elapsed() < RECONNECT_EVERY)
        {
            return;
        }
        self.last_attempt = Some(Instant::now());
        if let Ok(session) = Session::connect(self.config.endpoint) {
            self.session = Some(session);
            self.connected_at = Instant::now();
            let mut status = lock(&shared.status);
            let before = status.fault.take();
            status.fault = Some(ArmFault {
                code: before.as_ref().and_then(|f| f.code),
                detail: format!(
                    "{}; reconnected, clear the fault to move",
                    before.map_or_else(|| "the connection dropped".into(), |f| f.detail)
                ),
            });
        }
    }

    /// Reads the newest report; one older than the report deadline is a fault, since every
    /// servo step is taken from a measured pose and the arm must not move on an estimate.
    fn measure(&mut self, shared: &Shared) {
        let Some(session) = &self.session else {
            return;
        };
        let Some(received) = session.reports.latest() else {
            if self.connected_at.elapsed() > self.config.report_max_age {
                self.report_stalled(shared, None);
            }
            return;
        };
        let pose = self.config.base.to_table(received.report.pose);
        // Stamped with the report's arrival, so `state` sees how old the measurement really is.
        let mut status = lock(&shared.status);
        status.measured = Some((pose, received.at));
        status.report_rate_hz = received.rate_hz;
        drop(status);
        let age = received.at.elapsed();
        if age <= self.config.report_max_age {
            self.servo.get_or_insert(pose);
        } else {
            self.report_stalled(shared, Some(age));
        }
    }

    /// Stops commanding an arm whose reports stopped (`age`: of the last one, if any came).
    fn report_stalled(&mut self, shared: &Shared, age: Option<Duration>) {
        self.servo = None;
        self.leg = None;
        let last = age.map_or("none since connecting".into(), |age| {
            format!("the last {} ms ago", age.as_millis())
        });
        lock(&shared.status).fault.get_or_insert(ArmFault {
            code: None,
            detail: format!(
                "no report for {} ms ({last}): stopped commanding the arm",
                self.config.report_max_age.as_millis()
            ),
        });
    }

    /// One servo step towards `target`, and the gripper if it changed.
    fn stream(&mut self, target: ArmCommand, shared: &Shared) -> Result<(), Lite6Error> {
        let Some(from) = self.servo else {
            return Ok(()); // not measured yet: nothing to step from
        };
        let next = self.step(from, &target.target);
        let session = self.session.as_mut().expect("checked by the caller");
        let sent = Instant::now();
        session
            .client
            .servo_cartesian(self.config.base.to_base(&next))?;
        record_command(
            &mut lock(&shared.status),
            sent.elapsed(),
            from.distance(&next),
        );
        self.servo = Some(next);
        let closed = target.gripper < 0.5;
        if self.gripper_closed != Some(closed) {
            let command = if closed {
                GripperCommand::Close
            } else {
                GripperCommand::Open
            };
            session.client.gripper(command)?;
            self.gripper_closed = Some(closed);
            lock(&shared.status).gripper_closed = closed;
        }
        Ok(())
    }

    /// `from` moved towards `to`: a new target's move spread evenly over the servo periods of
    /// one control period, and never more than one period's worth of the speed limits.
    fn step(&mut self, from: EePose, to: &EePose) -> EePose {
        let period = 1.0 / self.config.servo_rate_hz;
        let d = [0, 1, 2].map(|k| to.position[k] - from.position[k]);
        let distance = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let turn = angle_difference(to.yaw, from.yaw);
        if self.leg.is_none_or(|leg| leg.to != *to) {
            let steps = (self.config.servo_rate_hz / self.config.control_rate_hz)
                .round()
                .max(1.0);
            self.leg = Some(Leg {
                to: *to,
                step_m: distance / steps,
                turn_rad: turn.abs() / steps,
            });
        }
        let leg = self.leg.expect("set above");
        let max_step = leg.step_m.min(self.config.max_speed * period);
        let scale = (max_step / distance.max(1e-12)).min(1.0);
        let max_turn = leg.turn_rad.min(self.config.max_yaw_rate * period);
        EePose {
            position: [0, 1, 2].map(|k| from.position[k] + d[k] * scale),
            yaw: from.yaw + turn.clamp(-max_turn, max_turn),
        }
    }

    fn fail(&mut self, shared: &Shared, error: &Lite6Error) {
        if matches!(
            error,
            Lite6Error::Disconnected { .. }
                | Lite6Error::Timeout { .. }
                | Lite6Error::Connect { .. }
        ) {
            self.session = None;
        }
        self.servo = None;
        self.leg = None;
        lock(&shared.status)
            .fault
            .get_or_insert(ArmFault::from_error(error));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fake::{FakeController, FaultPlan};

    /// The right arm of the paper's rig, facing the table.
    const BASE: BasePose = BasePose {
        position: [0.55, 0.0, 0.0],
        yaw: std::f64::consts::PI,
    };

    fn arm(faults: FaultPlan) -> (FakeController, Lite6Arm) {
        let fake = FakeController::loopback(faults).unwrap();
        let config = ArmConfig {
            name: "right".into(),
            endpoint: fake.endpoint(Duration::from_millis(300)),
            base: BASE,
            max_speed: 0.3,
            max_yaw_rate: 2.0,
            servo_rate_hz: 100.0,
            control_rate_hz: 50.0,
            report_max_age: Duration::from_millis(200),
        };
        let arm = Lite6Arm::start(config).unwrap();
        (fake, arm)
    }

    /// Waits until `done` holds, up to `seconds`.
    fn until(seconds: f64, mut done: impl FnMut() -> bool) -> bool {
        let deadline = Instant::now() + Duration::from_secs_f64(seconds);
        while Instant::now() < deadline {
            if done() {
                return true;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        false
    }

    fn measured(arm: &Lite6Arm) -> EePose {
        let mut pose = None;
        assert!(until(2.0, || {
            pose = arm.state().ok().map(|s| s.pose);
            pose.is_some()
        }));
        pose.unwrap()
    }

    /// `from` moved by `dx` metres along the table's x.
    fn shifted(from: EePose, dx: f64) -> ArmCommand {
        let mut target = from;
        target.position[0] += dx;
        ArmCommand {
            target,
            gripper: 1.0,
        }
    }

    fn near(a: &EePose, b: &EePose) -> bool {
        (0..3).all(|k| (a.position[k] - b.position[k]).abs() < 0.001)
    }

    #[test]
    fn each_control_targets_move_is_spread_evenly_over_the_servo_periods() {
        let (fake, arm) = arm(FaultPlan::default());
        let start = measured(&arm);
        // 1 mm more every 20 ms (0.05 m/s, well under the limit): 0.5 mm per 10 ms servo step.
        for tick in 1..=25 {
            arm.command(shifted(start, -0.001 * f64::from(tick)));
            std::thread::sleep(Duration::from_millis(20));
        }
        std::thread::sleep(Duration::from_millis(50));
        let steps: Vec<f32> = fake
            .servo_log()
            .windows(2)
            .map(|w| {
                (0..3)
                    .map(|k| (w[1].pose[k] - w[0].pose[k]).powi(2))
                    .sum::<f32>()
                    .sqrt()
            })
            .collect();
        let mut moving: Vec<f32> = steps.iter().copied().filter(|&s| s > 0.05).collect();
        assert!(moving.len() >= 30, "{steps:?}");
        // Sleeps jitter, so some periods carry more; the typical one carries half a tick's move
        // (a step and a pause would make it the whole 1 mm).
        moving.sort_by(f32::total_cmp);
        let median = moving[moving.len() / 2];
        assert!(
            (0.35..0.65).contains(&median),
            "median step {median} mm: {steps:?}"
        );
        fake.shut_down();
    }

    #[test]
    fn a_far_target_is_streamed_in_steps_the_arm_can_take() {
        let (fake, arm) = arm(FaultPlan::default());
        let start = measured(&arm);
        let command = shifted(start, -0.12);
        let began = Instant::now();
        arm.command(command);
        assert!(until(3.0, || arm
            .state()
            .is_ok_and(|s| near(&s.pose, &command.target))));
        // 12 cm at 0.3 m/s takes 0.4 s at least; the fake faults any step it could not take.
        assert!(
            began.elapsed() >= Duration::from_millis(380),
            "{:?}",
            began.elapsed()
        );
        assert_eq!(arm.fault(), None);
        assert_eq!(fake.arm().error, 0);
        fake.shut_down();
    }

    #[test]
    fn the_gripper_closes_and_opens_on_the_tool_outputs() {
        let (fake, arm) = arm(FaultPlan::default());
        let start = measured(&arm);
        arm.command(ArmCommand {
            target: start,
            gripper: 0.0,
        });
        assert!(until(1.0, || fake.arm().tool_outputs == 0b10));
        assert!(until(1.0, || arm.state().is_ok_and(|s| s.gripper == 0.0)));
        arm.command(ArmCommand {
            target: start,
            gripper: 1.0,
        });
        assert!(until(1.0, || fake.arm().tool_outputs == 0b01));
        fake.shut_down();
    }

    #[test]
    fn a_collision_stops_the_streaming_until_cleared_and_it_resumes_from_where_the_arm_is() {
        let (fake, arm) = arm(FaultPlan {
            error_after: Some((10, 31)),
            ..FaultPlan::default()
        });
        let start = measured(&arm);
        arm.command(shifted(start, -0.1));
        assert!(until(2.0, || arm.fault().is_some()));
        let fault = arm.fault().unwrap();
        assert_eq!(fault.code, Some(ErrorCode(31)));
        assert!(
            fault.detail.contains("C31") && fault.detail.contains("collision"),
            "{fault:?}"
        );
        let sent = fake.arm().servo_commands;
        std::thread::sleep(Duration::from_millis(100));
        assert_eq!(
            fake.arm().servo_commands,
            sent,
            "nothing is sent while faulted"
        );
        assert!(arm.state().is_err());
        fake.inject(FaultPlan::default());
        arm.clear_fault();
        assert!(until(2.0, || arm.fault().is_none()));
        assert_eq!(fake.arm().error, 0);
        // Cleared, it holds until given a target again, then moves without a jump.
        let here = measured(&arm);
        let command = shifted(here, 0.02);
        arm.command(command);
        assert!(until(2.0, || arm
            .state()
            .is_ok_and(|s| near(&s.pose, &command.target))));
        assert_eq!(fake.arm().error, 0);
        fake.shut_down();
    }

    #[test]
    fn the_emergency_stop_stops_the_controller_at_once() {
        let (fake, arm) = arm(FaultPlan::default());
        let start = measured(&arm);
        arm.command(shifted(start, -0.1));
        std::thread::sleep(Duration::from_millis(50));
        arm.emergency_stop();
        assert!(until(0.2, || fake.arm().state == MotionState::Stopped));
        assert!(arm.fault().unwrap().detail.contains("e-stop"));
        let stopped_at = fake.arm().pose;
        std::thread::sleep(Duration::from_millis(100));
        assert_eq!(
            fake.arm().pose,
            stopped_at,
            "the arm does not move after the stop"
        );
        fake.shut_down();
    }

    #[test]
    fn a_silent_report_stream_is_a_fault_that_stops_the_streaming() {
        let (fake, arm) = arm(FaultPlan::default());
        let start = measured(&arm);
        arm.command(shifted(start, -0.1));
        assert!(until(2.0, || fake.arm().servo_commands > 5));
        fake.inject(FaultPlan {
            silence_reports_after: Some(0),
            ..FaultPlan::default()
        });
        assert!(until(10.0, || arm.fault().is_some()));
        let detail = arm.fault().unwrap().detail;
        assert!(detail.contains("no report for 200 ms"), "{detail}");
        let sent = fake.arm().servo_commands;
        std::thread::sleep(Duration::from_millis(100));
        assert_eq!(
            fake.arm().servo_commands,
            sent,
            "nothing is sent unmeasured"
        );
        // Reports back, the clear runs the start-up sequence and the arm is measured again.
        fake.inject(FaultPlan::default());
        arm.clear_fault();
        assert!(until(10.0, || arm.fault().is_none() && arm.state().is_ok()));
        fake.shut_down();
    }

    #[test]
    fn a_dropped_connection_is_a_fault_reconnected_in_the_background() {
        let (fake, arm) = arm(FaultPlan::default());
        let start = measured(&arm);
        fake.inject(FaultPlan {
            drop_after: Some(0),
            ..FaultPlan::default()
        });
        arm.command(shifted(start, -0.05));
        assert!(until(2.0, || arm.fault().is_some()));
        assert!(
            arm.fault().unwrap().detail.contains("dropped"),
            "{:?}",
            arm.fault()
        );
        fake.inject(FaultPlan::default());
        assert!(until(3.0, || arm
            .fault()
            .is_some_and(|f| f.detail.contains("reconnected"))));
        arm.clear_fault();
        assert!(until(2.0, || arm.fault().is_none()));
        fake.shut_down();
    }
}
