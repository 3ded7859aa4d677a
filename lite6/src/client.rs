//! The command connection (port 502): one request, one reply, within a deadline.
//!
//! A reply slower than the deadline is a [`Lite6Error::Timeout`], a closed socket a
//! [`Lite6Error::Disconnected`]; either leaves the connection unusable, so nothing is retried
//! or queued here (the arm driver reconnects). Replies whose state byte carries an error or a
//! warning become [`Lite6Error::Fault`] / [`Lite6Error::Warning`] with the controller's code.

use std::io::{self, BufReader};
use std::net::{SocketAddr, TcpStream};
use std::time::{Duration, Instant};

use crate::codes::{ErrorCode, WarningCode};
use crate::protocol::{
    self, FEEDBACK_REGISTER, MotionState, PROTOCOL_ID, Register, Reply, Request, f32_parameters,
    read_f32s,
};

/// Why the controller did not do what was asked.
#[derive(Debug, thiserror::Error)]
pub enum Lite6Error {
    // The I/O error is in the message, not chained as a source: faults and check reports show
    // the message alone, and a chain would print it twice.
    #[error("cannot connect to the Lite6 controller at {addr}: {cause}")]
    Connect { addr: SocketAddr, cause: io::Error },
    #[error("the Lite6 controller at {addr} did not answer {register:?} within {timeout_ms} ms")]
    Timeout {
        addr: SocketAddr,
        register: Register,
        timeout_ms: u64,
    },
    #[error("the connection to the Lite6 controller at {addr} dropped: {detail}")]
    Disconnected { addr: SocketAddr, detail: String },
    #[error("the Lite6 controller at {addr} sent a malformed reply to {register:?}: {detail}")]
    Protocol {
        addr: SocketAddr,
        register: Register,
        detail: String,
    },
    #[error("the arm at {addr} reports error {code}")]
    Fault { addr: SocketAddr, code: ErrorCode },
    #[error("the arm at {addr} reports warning {code}")]
    Warning { addr: SocketAddr, code: WarningCode },
    #[error("the controller at {addr} is {found}, not a Lite6 or an xArm")]
    NotALite6 { addr: SocketAddr, found: String },
    #[error("the arm at {addr} is not ready to move (stopped, reset or motors off)")]
    NotReady { addr: SocketAddr },
    #[error("the controller's report at {addr} sent nothing within {timeout_ms} ms")]
    NoReport { addr: SocketAddr, timeout_ms: u64 },
}

/// What `get_version` says the controller drives.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Version {
    pub axes: u8,
    /// The arm type: 9 is a Lite6.
    pub arm_type: u8,
    /// The whole answer, e.g. `6,9,LI1003,DL1000,v2.0.0`.
    pub text: String,
}

/// The arms this driver speaks to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ArmModel {
    Lite6,
    XArm { axes: u8 },
}

impl Version {
    /// Parses `axes,type,arm,box,vX.Y.Z` (NUL-padded ASCII).
    pub fn parse(data: &[u8]) -> Option<Version> {
        let text = String::from_utf8_lossy(data)
            .trim_end_matches('\0')
            .trim()
            .to_string();
        let mut fields = text.split(',');
        let axes = fields.next()?.trim().parse().ok()?;
        let arm_type = fields.next()?.trim().parse().ok()?;
        Some(Version {
            axes,
            arm_type,
            text,
        })
    }

    /// The arm, if it is one this driver drives (the vendor's SDK knows types 3, 5-9 and 11
    /// as xArms and Lite6; 12 is the 850, which it is not).
    pub fn model(&self) -> Option<ArmModel> {
        match (self.axes, self.arm_type) {
            (6, 9) => Some(ArmModel::Lite6),
            (5..=7, 3 | 5..=8 | 11) => Some(ArmModel::XArm { axes: self.axes }),
            _ => None,
        }
    }
}

/// The controller's mode ([`Register::SetMode`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    Position = 0,
    /// Servo streaming: the latest target, at once.
    Servo = 1,
}

/// The Lite6 gripper, on the tool digital outputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GripperCommand {
    Open,
    Close,
    Stop,
}

/// The tool digital outputs' address for writes and for reading them back.
pub const TOOL_OUTPUT_WRITE: u16 = 0x0A15;
pub const TOOL_OUTPUT_READ: u16 = 0x0A18;
/// The host id of the tool's I/O.
const TOOL_HOST: u8 = 9;

impl GripperCommand {
    /// The two tool-output writes (mask | value for TO0, then TO1) that make this command.
    pub fn writes(self) -> [f32; 2] {
        let (to0, to1) = match self {
            GripperCommand::Open => (1, 0),
            GripperCommand::Close => (0, 1),
            GripperCommand::Stop => (0, 0),
        };
        [(0x0100 | to0) as f32, (0x0200 | (to1 << 1)) as f32]
    }
}

/// A command connection to one controller.
pub struct CommandClient {
    addr: SocketAddr,
    writer: TcpStream,
    reader: BufReader<TcpStream>,
    next_transaction: u16,
    timeout: Duration,
}

impl CommandClient {
    /// Connects to `addr`, every reply due within `timeout`.
    pub fn connect(addr: SocketAddr, timeout: Duration) -> Result<Self, Lite6Error> {
        let connect = |cause| Lite6Error::Connect { addr, cause };
        let stream = TcpStream::connect_timeout(&addr, timeout).map_err(connect)?;
        stream.set_nodelay(true).map_err(connect)?;
        stream.set_read_timeout(Some(timeout)).map_err(connect)?;
        stream.set_write_timeout(Some(timeout)).map_err(connect)?;
        let reader = BufReader::new(stream.try_clone().map_err(connect)?);
        Ok(CommandClient {
            addr,
            writer: stream,
            reader,
            next_transaction: 1,
            timeout,
        })
    }

    /// The controller's address.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Sends one request and waits for its reply, whatever its state byte says. Replies to
    /// other transactions and motion feedback frames are skipped.
    pub fn call(&mut self, register: Register, parameters: &[u8]) -> Result<Reply, Lite6Error> {
        let transaction = self.next_transaction;
        // Ids run 1..=65535 and wrap.
        self.next_transaction = self.next_transaction.checked_add(1).unwrap_or(1);
        let request = Request {
            transaction,
            protocol: PROTOCOL_ID,
            register: register as u8,
            parameters: parameters.to_vec(),
        };
        protocol::write_request(&mut self.writer, &request).map_err(|e| self.io(register, e))?;
        // The socket's timeout bounds each read; this bounds the wait for the right reply,
        // however many other frames arrive meanwhile.
        let deadline = Instant::now() + self.timeout;
        loop {
            let reply = protocol::read_reply(&mut self.reader).map_err(|e| self.io(register, e))?;
            if reply.register != FEEDBACK_REGISTER && reply.transaction == transaction {
                return Ok(reply);
            }
            if Instant::now() > deadline {
                return Err(self.io(register, io::ErrorKind::TimedOut.into()));
            }
        }
    }

    /// [`CommandClient::call`], refusing a reply that reports an error or a warning (with its
    /// code, asked of the controller).
    pub fn command(&mut self, register: Register, parameters: &[u8]) -> Result<Reply, Lite6Error> {
        let reply = self.call(register, parameters)?;
        if reply.state.error() || reply.state.warning() {
            let (error, warning) = self.error_warning()?;
            if error.0 != 0 {
                return Err(Lite6Error::Fault {
                    addr: self.addr,
                    code: error,
                });
            }
            if warning.0 != 0 {
                return Err(Lite6Error::Warning {
                    addr: self.addr,
                    code: warning,
                });
            }
        }
        Ok(reply)
    }

    /// The controller's version and arm type.
    pub fn version(&mut self) -> Result<Version, Lite6Error> {
        let reply = self.call(Register::GetVersion, &[])?;
        Version::parse(&reply.data).ok_or_else(|| Lite6Error::Protocol {
            addr: self.addr,
            register: Register::GetVersion,
            detail: format!("not a version: {:?}", String::from_utf8_lossy(&reply.data)),
        })
    }

    /// The current error and warning codes (0: none).
    pub fn error_warning(&mut self) -> Result<(ErrorCode, WarningCode), Lite6Error> {
        let reply = self.call(Register::GetErrorWarning, &[])?;
        match reply.data[..] {
            [error, warning, ..] => Ok((ErrorCode(error), WarningCode(warning))),
            _ => Err(self.short(Register::GetErrorWarning, &reply)),
        }
    }

    /// Clears the controller's error, then its warning.
    pub fn clean_error_and_warning(&mut self) -> Result<(), Lite6Error> {
        self.call(Register::CleanError, &[])?;
        self.call(Register::CleanWarning, &[])?;
        Ok(())
    }

    /// Enables (or disables) the motors of every joint.
    pub fn motion_enable(&mut self, enable: bool) -> Result<(), Lite6Error> {
        self.command(Register::MotionEnable, &[8, enable as u8])
            .map(drop)
    }

    /// Sets the mode (a system reset: the state must be set to start again).
    pub fn set_mode(&mut self, mode: Mode) -> Result<(), Lite6Error> {
        self.command(Register::SetMode, &[mode as u8]).map(drop)
    }

    /// Sets the motion state. Stop is sent whatever the controller reports, and never refused
    /// for an error already present.
    pub fn set_state(&mut self, state: MotionState) -> Result<(), Lite6Error> {
        let parameters = [state.code()];
        match state {
            MotionState::Stopped => self.call(Register::SetState, &parameters).map(drop),
            _ => self.command(Register::SetState, &parameters).map(drop),
        }
    }

    /// The motion state.
    pub fn state(&mut self) -> Result<MotionState, Lite6Error> {
        let reply = self.call(Register::GetState, &[])?;
        reply
            .data
            .first()
            .and_then(|&code| MotionState::from_code(code))
            .ok_or_else(|| self.short(Register::GetState, &reply))
    }

    /// Streams one servo target: base frame, mm and the controller's roll, pitch, yaw (rad).
    pub fn servo_cartesian(&mut self, pose: [f32; 6]) -> Result<(), Lite6Error> {
        let mut values = pose.to_vec();
        // Speed and acceleration are ignored in servo mode; the tool-frame flag is 0 (base).
        values.extend([0.0, 0.0, 0.0]);
        let reply = self.command(Register::ServoCartesian, &f32_parameters(&values))?;
        if reply.state.not_ready() {
            return Err(Lite6Error::NotReady { addr: self.addr });
        }
        Ok(())
    }

    /// The TCP pose the controller reports (base frame, mm, rad).
    pub fn tcp_pose(&mut self) -> Result<[f32; 6], Lite6Error> {
        let reply = self.call(Register::GetTcpPose, &[])?;
        let values = read_f32s(&reply.data);
        if values.len() < 6 {
            return Err(self.short(Register::GetTcpPose, &reply));
        }
        Ok(std::array::from_fn(|k| values[k]))
    }

    /// Opens, closes or stops the gripper.
    pub fn gripper(&mut self, command: GripperCommand) -> Result<(), Lite6Error> {
        for value in command.writes() {
            let mut parameters = vec![TOOL_HOST];
            parameters.extend_from_slice(&TOOL_OUTPUT_WRITE.to_be_bytes());
            parameters.extend_from_slice(&value.to_le_bytes());
            self.command(Register::ToolGpioWrite, &parameters)?;
        }
        Ok(())
    }

    /// The tool outputs, read back: bit 0 TO0, bit 1 TO1.
    pub fn tool_outputs(&mut self) -> Result<u8, Lite6Error> {
        let mut parameters = vec![TOOL_HOST];
        parameters.extend_from_slice(&TOOL_OUTPUT_READ.to_be_bytes());
        let reply = self.call(Register::ToolGpioRead, &parameters)?;
        match reply.data[..] {
            [a, b, c, d, ..] => Ok((i32::from_be_bytes([a, b, c, d]) & 0b11) as u8),
            _ => Err(self.short(Register::ToolGpioRead, &reply)),
        }
    }

    /// An I/O error as the fault it means: a timeout, or a dropped connection.
    fn io(&self, register: Register, error: io::Error) -> Lite6Error {
        match error.kind() {
            io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut => Lite6Error::Timeout {
                addr: self.addr,
                register,
                timeout_ms: self.timeout.as_millis() as u64,
            },
            io::ErrorKind::InvalidData => Lite6Error::Protocol {
                addr: self.addr,
                register,
                detail: error.to_string(),
            },
            _ => Lite6Error::Disconnected {
                addr: self.addr,
                detail: error.to_string(),
            },
        }
    }

    fn short(&self, register: Register, reply: &Reply) -> Lite6Error {
        Lite6Error::Protocol {
            addr: self.addr,
            register,
            detail: format!("{} data bytes is too short", reply.data.len()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn versions_name_the_arm() {
        let lite6 = Version::parse(b"6,9,LI1003,DL1000,v2.0.0\0\0\0").unwrap();
        assert_eq!(lite6.model(), Some(ArmModel::Lite6));
        assert_eq!(lite6.text, "6,9,LI1003,DL1000,v2.0.0");
        let xarm = Version::parse(b"7,3,XI1303,AC1300,v1.9.0").unwrap();
        assert_eq!(xarm.model(), Some(ArmModel::XArm { axes: 7 }));
        let other = Version::parse(b"6,12,FX1000,DL1000,v2.3.0").unwrap();
        assert_eq!(other.model(), None);
        assert!(Version::parse(b"garbage").is_none());
    }

    #[test]
    fn the_gripper_is_two_tool_output_writes() {
        assert_eq!(GripperCommand::Open.writes(), [257.0, 512.0]);
        assert_eq!(GripperCommand::Close.writes(), [256.0, 514.0]);
        assert_eq!(GripperCommand::Stop.writes(), [256.0, 512.0]);
    }
}

#[cfg(test)]
mod fault_tests {
    use super::*;
    use crate::fake::{FakeController, FaultPlan};
    use crate::session::Session;

    fn started(faults: FaultPlan) -> (FakeController, Session) {
        let fake = FakeController::loopback(faults).unwrap();
        let session = Session::start(fake.endpoint(Duration::from_millis(300))).unwrap();
        (fake, session)
    }

    /// Streams servo targets 1 mm apart every 10 ms (100 mm/s) along +x.
    fn stream(client: &mut CommandClient, from: [f32; 6], steps: usize) -> Result<(), Lite6Error> {
        for k in 1..=steps {
            let mut pose = from;
            pose[0] += k as f32;
            client.servo_cartesian(pose)?;
            std::thread::sleep(Duration::from_millis(10));
        }
        Ok(())
    }

    #[test]
    fn servo_targets_move_the_reported_pose_at_a_bounded_speed() {
        let (fake, mut session) = started(FaultPlan::default());
        let start = fake.arm().pose;
        stream(&mut session.client, start, 30).unwrap();
        std::thread::sleep(Duration::from_millis(100));
        let moved = fake.arm().pose[0] - start[0];
        assert!((moved - 30.0).abs() < 0.5, "moved {moved} mm");
        let reported = session.client.tcp_pose().unwrap();
        assert!((reported[0] - start[0] - 30.0).abs() < 0.5);
        // A burst of targets 40 mm ahead: the arm follows at its 500 mm/s, not at once.
        let at = fake.arm().pose;
        let began = Instant::now();
        for k in 1..=8 {
            let mut pose = at;
            pose[0] += 5.0 * k as f32;
            session.client.servo_cartesian(pose).unwrap();
        }
        let (moved, elapsed) = (fake.arm().pose[0] - at[0], began.elapsed().as_secs_f32());
        assert!(moved <= 500.0 * elapsed + 2.0, "{moved} mm in {elapsed} s");
        assert!(moved < 40.0, "the pose jumped to the target");
        fake.shut_down();
    }

    #[test]
    fn a_servo_step_beyond_the_speed_limit_is_the_over_speed_fault() {
        let (fake, mut session) = started(FaultPlan::default());
        let mut far = fake.arm().pose;
        far[0] += 200.0;
        // The arm cannot move 200 mm in one servo period: the reply already carries the fault.
        let error = session.client.servo_cartesian(far).unwrap_err();
        assert!(
            matches!(
                error,
                Lite6Error::Fault {
                    code: ErrorCode(24),
                    ..
                }
            ),
            "{error}"
        );
        assert_eq!(fake.arm().state, MotionState::Stopped);
        fake.shut_down();
    }

    #[test]
    fn an_injected_collision_stops_the_arm_and_is_reported_with_its_code() {
        let (fake, mut session) = started(FaultPlan {
            error_after: Some((5, 31)),
            ..FaultPlan::default()
        });
        let start = fake.arm().pose;
        let error = stream(&mut session.client, start, 20).unwrap_err();
        assert!(error.to_string().contains("C31: collision"), "{error}");
        let arm = fake.arm();
        assert_eq!((arm.state, arm.error), (MotionState::Stopped, 31));
        // Cleared only by the start-up sequence again.
        session.client.clean_error_and_warning().unwrap();
        session.client.motion_enable(true).unwrap();
        session.client.set_mode(Mode::Servo).unwrap();
        session.client.set_state(MotionState::Start).unwrap();
        assert_eq!(fake.arm().error, 0);
        fake.shut_down();
    }

    #[test]
    fn a_slow_reply_is_a_timeout_not_a_hang() {
        let (fake, mut session) = started(FaultPlan::default());
        fake.inject(FaultPlan {
            reply_delay: Duration::from_millis(800),
            ..FaultPlan::default()
        });
        let began = Instant::now();
        let error = session.client.state().unwrap_err();
        assert!(
            matches!(
                error,
                Lite6Error::Timeout {
                    register: Register::GetState,
                    ..
                }
            ),
            "{error}"
        );
        assert!(began.elapsed() < Duration::from_millis(700));
        fake.shut_down();
    }

    #[test]
    fn a_dropped_connection_is_reported_and_a_new_one_works() {
        let (fake, mut session) = started(FaultPlan::default());
        fake.inject(FaultPlan {
            drop_after: Some(0),
            ..FaultPlan::default()
        });
        let error = session.client.state().unwrap_err();
        assert!(matches!(error, Lite6Error::Disconnected { .. }), "{error}");
        fake.inject(FaultPlan::default());
        let mut again =
            CommandClient::connect(fake.command_addr(), Duration::from_millis(300)).unwrap();
        assert_eq!(again.version().unwrap().model(), Some(ArmModel::Lite6));
        fake.shut_down();
    }

    #[test]
    fn the_gripper_opens_and_closes_through_the_tool_outputs() {
        let (fake, mut session) = started(FaultPlan::default());
        session.client.gripper(GripperCommand::Close).unwrap();
        assert_eq!(fake.arm().tool_outputs, 0b10);
        assert_eq!(session.client.tool_outputs().unwrap(), 0b10);
        session.client.gripper(GripperCommand::Open).unwrap();
        assert_eq!(session.client.tool_outputs().unwrap(), 0b01);
        session.client.gripper(GripperCommand::Stop).unwrap();
        assert_eq!(fake.arm().tool_outputs, 0);
        fake.shut_down();
    }
}
