//! A fake Lite6 controller, written from the protocol facts (`xarm-lite6.md`), that tests and
//! demos run on loopback: it answers the registers the driver uses, moves its reported pose
//! towards the servo target no faster than the arm's speed limit, pushes the 30003 report at
//! 100 Hz, and fails the way the hardware does when asked ([`FaultPlan`]): an error after N
//! servo commands, a dropped connection, slow replies, the e-stop button, and the over-speed
//! error (C24) for a servo step larger than the arm could have moved.

use std::io::{self, BufReader, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use rig::PerArm;

use crate::protocol::{
    self, MotionState, RealReport, Register, Reply, Request, StateByte, f32_parameters, read_f32s,
};
use crate::session::Endpoint;

/// Faults the fake injects, as the hardware would have them.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FaultPlan {
    /// After this many servo commands, raise this error code (31 collision, 24 over-speed, ...).
    pub error_after: Option<(u64, u8)>,
    /// After this many commands on one connection, close it (a cable pulled), reports too.
    pub drop_after: Option<u64>,
    /// Every reply this late.
    pub reply_delay: Duration,
    /// After this many reports on one connection, send no more but keep it open (a hung report
    /// thread on the controller, a congested link).
    pub silence_reports_after: Option<u64>,
}

/// How the fake is set up.
#[derive(Debug, Clone, PartialEq)]
pub struct FakeOptions {
    /// What `get_version` answers: a Lite6 unless a test wants another arm.
    pub version: String,
    /// The TCP speed limit, mm/s.
    pub max_speed_mm_s: f32,
    /// Where the TCP starts, base frame (mm, rad).
    pub start_pose: [f32; 6],
    pub faults: FaultPlan,
}

impl Default for FakeOptions {
    fn default() -> Self {
        FakeOptions {
            version: "6,9,LI1003,DL1000,v2.0.0".into(),
            max_speed_mm_s: 500.0,
            // The zero-joint pose of the D-H parameters, pointing down.
            start_pose: [87.0, 0.0, 154.2, std::f32::consts::PI, 0.0, 0.0],
            faults: FaultPlan::default(),
        }
    }
}

/// What the fake arm is doing, for tests to look at.
#[derive(Debug, Clone, PartialEq)]
pub struct FakeArm {
    pub pose: [f32; 6],
    pub target: [f32; 6],
    pub state: MotionState,
    pub mode: u8,
    pub enabled: bool,
    pub error: u8,
    pub warning: u8,
    /// Bit 0 TO0, bit 1 TO1: open is TO0, close is TO1.
    pub tool_outputs: u8,
    pub servo_commands: u64,
    pub estop_pressed: bool,
}

/// Two healthy fakes on loopback, and the demo rig file pointed at them (replies due
/// within `timeout`), as the tests of everything that drives two arms run them.
pub fn loopback_pair(timeout: Duration) -> io::Result<(PerArm<FakeController>, String)> {
    let fakes = PerArm {
        left: FakeController::loopback(FaultPlan::default())?,
        right: FakeController::loopback(FaultPlan::default())?,
    };
    let text = loopback_rig_file(
        &fakes.left.endpoint(timeout),
        &fakes.right.endpoint(timeout),
    );
    Ok((fakes, text))
}

/// One servo target the fake received, as the driver sent it (base frame, mm and rad).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ServoRecord {
    /// Seconds since the fake started.
    pub t: f64,
    pub pose: [f32; 6],
}

/// The shipped demo rig file for two fakes (`assets/rigs/fake-arms.toml`).
const FAKE_ARMS: &str = include_str!("../../assets/rigs/fake-arms.toml");

/// The demo rig file (`assets/rigs/fake-arms.toml`: the paper's layout, boxes that hold the
/// fakes' start poses, 0.2 m/s) pointed at two fakes on loopback.
pub fn loopback_rig_file(left: &Endpoint, right: &Endpoint) -> String {
    [
        ("command_port = 15020", left.command.port()),
        ("report_port = 15021", left.report.port()),
        ("command_port = 15022", right.command.port()),
        ("report_port = 15023", right.report.port()),
    ]
    .iter()
    .fold(FAKE_ARMS.to_string(), |text, (line, port)| {
        let (key, _) = line.split_once(" = ").expect("key = value");
        text.replace(line, &format!("{key} = {port}"))
    })
}

/// A running fake controller.
pub struct FakeController {
    command_addr: SocketAddr,
    report_addr: SocketAddr,
    shared: Arc<Shared>,
    threads: Vec<JoinHandle<()>>,
}

struct Shared {
    arm: Mutex<FakeArm>,
    options: Mutex<FakeOptions>,
    /// Connections open now, so a drop can close them all.
    connections: Mutex<Vec<TcpStream>>,
    last_servo: Mutex<Option<Instant>>,
    servo_log: Mutex<Vec<ServoRecord>>,
    started: Instant,
    stop: AtomicBool,
}

/// The report period and the motion step, seconds.
const REPORT_PERIOD: Duration = Duration::from_millis(10);
/// Angular speed limit of the fake's wrist, rad/s.
const MAX_ANGULAR_SPEED: f32 = 3.0;

impl FakeController {
    /// Listens for commands on `command` and serves reports on `report` (port 0: any free one).
    pub fn start(
        command: SocketAddr,
        report: SocketAddr,
        options: FakeOptions,
    ) -> io::Result<FakeController> {
        let commands = TcpListener::bind(command)?;
        let reports = TcpListener::bind(report)?;
        let (command_addr, report_addr) = (commands.local_addr()?, reports.local_addr()?);
        let start = options.start_pose;
        let shared = Arc::new(Shared {
            arm: Mutex::new(FakeArm {
                pose: start,
                target: start,
                state: MotionState::Stopped,
                mode: 0,
                enabled: false,
                error: 0,
                warning: 0,
                tool_outputs: 0,
                servo_commands: 0,
                estop_pressed: false,
            }),
            options: Mutex::new(options),
            connections: Mutex::new(Vec::new()),
            last_servo: Mutex::new(None),
            servo_log: Mutex::new(Vec::new()),
            started: Instant::now(),
            stop: AtomicBool::new(false),
        });
        let threads = vec![
            spawn_accept(commands, shared.clone(), serve_commands),
            spawn_accept(reports, shared.clone(), serve_reports),
            {
                let shared = shared.clone();
                std::thread::spawn(move || run_motion(&shared))
            },
        ];
        Ok(FakeController {
            command_addr,
            report_addr,
            shared,
            threads,
        })
    }

    /// A fake with `faults` on free loopback ports, as the tests run it.
    pub fn loopback(faults: FaultPlan) -> io::Result<FakeController> {
        let any = SocketAddr::from(([127, 0, 0, 1], 0));
        let options = FakeOptions {
            faults,
            ..FakeOptions::default()
        };
        FakeController::start(any, any, options)
    }

    /// How a driver reaches this fake, each reply due within `timeout`.
    pub fn endpoint(&self, timeout: Duration) -> Endpoint {
        Endpoint {
            command: self.command_addr,
            report: self.report_addr,
            timeout,
        }
    }

    /// Where commands go.
    pub fn command_addr(&self) -> SocketAddr {
        self.command_addr
    }

    /// Where reports come from.
    pub fn report_addr(&self) -> SocketAddr {
        self.report_addr
    }

    /// The fake arm now.
    pub fn arm(&self) -> FakeArm {
        self.shared.arm().clone()
    }

    /// Every servo target received so far, in order.
    pub fn servo_log(&self) -> Vec<ServoRecord> {
        lock(&self.shared.servo_log).clone()
    }

    /// Replaces the faults to inject from now on.
    pub fn inject(&self, faults: FaultPlan) {
        lock(&self.shared.options).faults = faults;
    }

    /// Presses (or releases) the e-stop button: error 1 that no clean clears while pressed.
    pub fn press_estop(&self, pressed: bool) {
        let mut arm = self.shared.arm();
        arm.estop_pressed = pressed;
        if pressed {
            raise(&mut arm, 1);
        }
    }

    /// Raises controller error `code` now, as a collision or a joint limit would.
    pub fn raise_error(&self, code: u8) {
        raise(&mut self.shared.arm(), code);
    }

    /// Stops serving and closes every connection.
    pub fn shut_down(mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        self.shared.close_all();
        // Wake the accept loops.
        let _ = TcpStream::connect(self.command_addr);
        let _ = TcpStream::connect(self.report_addr);
        for thread in self.threads.drain(..) {
            let _ = thread.join();
        }
    }
}

impl Shared {
    fn arm(&self) -> MutexGuard<'_, FakeArm> {
        lock(&self.arm)
    }

    fn stopping(&self) -> bool {
        self.stop.load(Ordering::SeqCst)
    }

    fn close_all(&self) {
        for stream in lock(&self.connections).drain(..) {
            let _ = stream.shutdown(Shutdown::Both);
        }
    }
}

fn lock<T>(mutex: &Mutex<T>) -> MutexGuard<'_, T> {
    mutex.lock().unwrap_or_else(|e| e.into_inner())
}

/// Accepts connections on `listener`, serving each on a thread of its own with `serve`.
fn spawn_accept(
    listener: TcpListener,
    shared: Arc<Shared>,
    serve: fn(TcpStream, &Shared) -> io::Result<()>,
) -> JoinHandle<()> {
    std::thread::spawn(move || {
        for stream in listener.incoming() {
            if shared.stopping() {
                return;
            }
            let Ok(stream) = stream else { continue };
            if let Ok(copy) = stream.try_clone() {
                lock(&shared.connections).push(copy);
            }
            let shared = shared.clone();
            std::thread::spawn(move || {
                let _ = serve(stream, &shared);
            });
        }
    })
}

/// Answers requests until the client leaves, a drop is injected or the fake stops.
fn serve_commands(stream: TcpStream, shared: &Shared) -> io::Result<()> {
    stream.set_nodelay(true)?;
    let mut reader = BufReader::new(stream.try_clone()?);
    let mut writer = stream;
    let mut served = 0u64;
    while !shared.stopping() {
        let request = protocol::read_request(&mut reader)?;
        served += 1;
        let faults = lock(&shared.options).faults.clone();
        if faults.drop_after.is_some_and(|n| served > n) {
            shared.close_all();
            return Ok(());
        }
        std::thread::sleep(faults.reply_delay);
        let reply = answer(shared, &request);
        protocol::write_reply(&mut writer, &reply)?;
    }
    Ok(())
}

/// Pushes a report every 10 ms until the client leaves or the fake stops (or goes silent, as
/// the fault plan says).
fn serve_reports(mut stream: TcpStream, shared: &Shared) -> io::Result<()> {
    let mut sent = 0u64;
    while !shared.stopping() {
        let silent = lock(&shared.options).faults.silence_reports_after;
        if silent.is_some_and(|n| sent >= n) {
            std::thread::sleep(REPORT_PERIOD);
            continue;
        }
        sent += 1;
        let report = {
            let arm = shared.arm();
            RealReport {
                state: arm.state.code(),
                mode: arm.mode,
                queued: 0,
                joints: [0.0; 7],
                pose: arm.pose,
            }
        };
        stream.write_all(&report.encode())?;
        std::thread::sleep(REPORT_PERIOD);
    }
    Ok(())
}

/// Moves the pose towards the target at no more than the speed limits, while the arm may move.
fn run_motion(shared: &Shared) {
    let mut last = Instant::now();
    while !shared.stopping() {
        std::thread::sleep(REPORT_PERIOD / 4);
        let now = Instant::now();
        let dt = (now - last).as_secs_f32();
        last = now;
        let max_speed = lock(&shared.options).max_speed_mm_s;
        let mut arm = shared.arm();
        if !can_move(&arm) {
            continue;
        }
        let (pose, target) = (arm.pose, arm.target);
        let distance = (0..3)
            .map(|k| (target[k] - pose[k]).powi(2))
            .sum::<f32>()
            .sqrt();
        let step = (max_speed * dt).min(distance);
        for k in 0..3 {
            if distance > 0.0 {
                arm.pose[k] += (target[k] - pose[k]) * step / distance;
            }
        }
        for k in 3..6 {
            let turn = wrap(target[k] - pose[k]);
            let limit = MAX_ANGULAR_SPEED * dt;
            // Settled angles are left as they are (π and -π are the same roll).
            if turn.abs() > 1e-6 {
                arm.pose[k] = wrap(pose[k] + turn.clamp(-limit, limit));
            }
        }
        arm.state = if distance - step > 0.01 {
            MotionState::Moving
        } else {
            MotionState::Ready
        };
    }
}

fn wrap(angle: f32) -> f32 {
    let tau = std::f32::consts::TAU;
    (angle + std::f32::consts::PI).rem_euclid(tau) - std::f32::consts::PI
}

fn can_move(arm: &FakeArm) -> bool {
    arm.enabled
        && arm.error == 0
        && arm.mode == 1
        && matches!(arm.state, MotionState::Moving | MotionState::Ready)
}

/// An error stops the arm where it is.
fn raise(arm: &mut FakeArm, code: u8) {
    arm.error = code;
    arm.state = MotionState::Stopped;
    arm.target = arm.pose;
}

/// The reply to one request, with the state byte as the arm is after it.
fn answer(shared: &Shared, request: &Request) -> Reply {
    let data = match Register::from_code(request.register) {
        Some(register) => apply(shared, register, &request.parameters),
        None => {
            shared.arm().warning = 13;
            Vec::new()
        }
    };
    let arm = shared.arm();
    let mut state = 0;
    if arm.error != 0 {
        state |= StateByte::ERROR;
    }
    if arm.warning != 0 {
        state |= StateByte::WARNING;
    }
    if !arm.enabled || matches!(arm.state, MotionState::Stopped | MotionState::ModeChanged) {
        state |= StateByte::NOT_READY;
    }
    Reply {
        transaction: request.transaction,
        protocol: request.protocol,
        register: request.register,
        state: StateByte(state),
        data,
    }
}

/// Does what a register asks; returns the reply's data.
fn apply(shared: &Shared, register: Register, parameters: &[u8]) -> Vec<u8> {
    let mut arm = shared.arm();
    match register {
        Register::GetVersion => {
            let mut text = lock(&shared.options).version.clone().into_bytes();
            text.resize(40, 0);
            return text;
        }
        Register::MotionEnable => {
            arm.enabled = parameters.get(1) == Some(&1);
            arm.state = MotionState::ModeChanged;
        }
        Register::SetState => set_state(&mut arm, parameters.first().copied()),
        Register::GetState => return vec![arm.state.code()],
        Register::GetErrorWarning => return vec![arm.error, arm.warning],
        Register::CleanError if !arm.estop_pressed => arm.error = 0,
        Register::CleanError => {}
        Register::CleanWarning => arm.warning = 0,
        Register::SetMode => {
            arm.mode = parameters.first().copied().unwrap_or(0);
            arm.state = MotionState::ModeChanged;
        }
        Register::ServoCartesian => {
            drop(arm);
            servo(shared, parameters);
        }
        Register::GetTcpPose => return f32_parameters(&arm.pose),
        Register::ToolGpioWrite => write_tool_output(&mut arm, parameters),
        Register::ToolGpioRead => return (arm.tool_outputs as i32).to_be_bytes().to_vec(),
    }
    Vec::new()
}

fn set_state(arm: &mut FakeArm, code: Option<u8>) {
    match code.and_then(MotionState::from_code) {
        Some(MotionState::Start) if arm.error == 0 && arm.enabled => {
            arm.state = MotionState::Ready;
        }
        Some(MotionState::Stopped) => {
            arm.state = MotionState::Stopped;
            arm.target = arm.pose;
        }
        Some(MotionState::Paused) => arm.state = MotionState::Paused,
        Some(_) => {}
        None => arm.warning = 12,
    }
}

/// A servo target: taken while the arm can move; a step larger than the arm could have moved
/// since the last one is the over-speed error the real arm raises (C24).
fn servo(shared: &Shared, parameters: &[u8]) {
    let values = read_f32s(parameters);
    let (max_speed, error_after) = {
        let options = lock(&shared.options);
        (options.max_speed_mm_s, options.faults.error_after)
    };
    let now = Instant::now();
    let since = lock(&shared.last_servo)
        .replace(now)
        .map_or(REPORT_PERIOD, |t| now - t);
    let mut arm = shared.arm();
    if values.len() < 6 {
        arm.warning = 12;
        return;
    }
    let target: [f32; 6] = std::array::from_fn(|k| values[k]);
    lock(&shared.servo_log).push(ServoRecord {
        t: (now - shared.started).as_secs_f64(),
        pose: target,
    });
    if !can_move(&arm) {
        return;
    }
    arm.servo_commands += 1;
    let step = (0..3)
        .map(|k| (target[k] - arm.target[k]).powi(2))
        .sum::<f32>()
        .sqrt();
    // Generous for scheduling jitter: twice what the arm moves in the time since the last
    // command, and never less than one report period's worth.
    let allowed = 2.0 * max_speed * since.as_secs_f32().max(REPORT_PERIOD.as_secs_f32());
    if step > allowed {
        raise(&mut arm, 24);
        return;
    }
    arm.target = target;
    if let Some((after, code)) = error_after
        && arm.servo_commands >= after
    {
        raise(&mut arm, code);
    }
}

/// A tool-output write: bits 8-9 say which outputs it sets, bits 0-1 their values.
fn write_tool_output(arm: &mut FakeArm, parameters: &[u8]) {
    let [_host, _a, _b, v0, v1, v2, v3, ..] = parameters[..] else {
        arm.warning = 12;
        return;
    };
    let value = f32::from_le_bytes([v0, v1, v2, v3]) as u32;
    let (mask, bits) = ((value >> 8) & 0b11, value & 0b11);
    arm.tool_outputs = (arm.tool_outputs & !(mask as u8)) | (bits & mask) as u8;
}
