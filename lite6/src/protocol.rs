//! The controller's wire format: command frames on port 502 and the 30003 report.
//!
//! A request is `u16 transaction id, u16 protocol id, u16 length = 1 + parameters, u8 register,
//! parameters`; its reply repeats id, protocol and register, with `length = 2 + data` and a
//! state byte before the data. Header fields and u16 values are big-endian, f32 parameters
//! little-endian. A report frame starts with its u32 big-endian total length.

use std::io::{self, Read, Write};

/// The protocol id of requests (the SDK's first one; every firmware answers it).
pub const PROTOCOL_ID: u16 = 2;
/// The command port.
pub const COMMAND_PORT: u16 = 502;
/// The 100 Hz "real" report port.
pub const REPORT_PORT: u16 = 30003;
/// Length of a 30003 report without a force-torque sensor, bytes.
pub const REPORT_LEN: usize = 87;
/// The register of asynchronous motion feedback frames, which a client skips.
pub const FEEDBACK_REGISTER: u8 = 0xFF;

/// The registers crease uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Register {
    GetVersion = 1,
    MotionEnable = 11,
    SetState = 12,
    GetState = 13,
    GetErrorWarning = 15,
    CleanError = 16,
    CleanWarning = 17,
    SetMode = 19,
    ServoCartesian = 30,
    GetTcpPose = 41,
    ToolGpioWrite = 127,
    ToolGpioRead = 128,
}

impl Register {
    /// The register of code `code`, if crease knows it.
    pub fn from_code(code: u8) -> Option<Register> {
        use Register::*;
        [
            GetVersion,
            MotionEnable,
            SetState,
            GetState,
            GetErrorWarning,
            CleanError,
            CleanWarning,
            SetMode,
            ServoCartesian,
            GetTcpPose,
            ToolGpioWrite,
            ToolGpioRead,
        ]
        .into_iter()
        .find(|r| *r as u8 == code)
    }
}

/// Bits of a reply's state byte.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StateByte(pub u8);

impl StateByte {
    /// The controller has an error (its code: [`Register::GetErrorWarning`]).
    pub const ERROR: u8 = 0x40;
    /// The controller has a warning.
    pub const WARNING: u8 = 0x20;
    /// The arm cannot move (stopped, mode changed, motors off).
    pub const NOT_READY: u8 = 0x10;

    pub fn error(self) -> bool {
        self.0 & Self::ERROR != 0
    }

    pub fn warning(self) -> bool {
        self.0 & Self::WARNING != 0
    }

    pub fn not_ready(self) -> bool {
        self.0 & Self::NOT_READY != 0
    }
}

/// The arm's motion state ([`Register::SetState`], [`Register::GetState`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MotionState {
    /// `set_state(0)`: start; the controller then reports moving or ready.
    Start,
    Moving,
    Ready,
    Paused,
    /// Stopped: after an error, an e-stop, or `set_state(4)` (which also clears the queue).
    Stopped,
    /// Reset or mode changed: `set_state(0)` is needed before moving.
    ModeChanged,
    Decelerating,
}

impl MotionState {
    /// The state's number on the wire.
    pub fn code(self) -> u8 {
        match self {
            MotionState::Start => 0,
            MotionState::Moving => 1,
            MotionState::Ready => 2,
            MotionState::Paused => 3,
            MotionState::Stopped => 4,
            MotionState::ModeChanged => 5,
            MotionState::Decelerating => 6,
        }
    }

    /// The state numbered `code`.
    pub fn from_code(code: u8) -> Option<MotionState> {
        [
            MotionState::Start,
            MotionState::Moving,
            MotionState::Ready,
            MotionState::Paused,
            MotionState::Stopped,
            MotionState::ModeChanged,
            MotionState::Decelerating,
        ]
        .into_iter()
        .find(|s| s.code() == code)
    }
}

/// A decoded request (what a controller reads).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Request {
    pub transaction: u16,
    pub protocol: u16,
    pub register: u8,
    pub parameters: Vec<u8>,
}

/// A decoded reply (what a client reads).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Reply {
    pub transaction: u16,
    pub protocol: u16,
    pub register: u8,
    pub state: StateByte,
    pub data: Vec<u8>,
}

/// Writes one request.
pub fn write_request(out: &mut impl Write, request: &Request) -> io::Result<()> {
    let mut frame = header(
        request.transaction,
        request.protocol,
        1 + request.parameters.len(),
    );
    frame.push(request.register);
    frame.extend_from_slice(&request.parameters);
    out.write_all(&frame)
}

/// Writes one reply.
pub fn write_reply(out: &mut impl Write, reply: &Reply) -> io::Result<()> {
    let mut frame = header(reply.transaction, reply.protocol, 2 + reply.data.len());
    frame.push(reply.register);
    frame.push(reply.state.0);
    frame.extend_from_slice(&reply.data);
    out.write_all(&frame)
}

/// Reads one request.
pub fn read_request(input: &mut impl Read) -> io::Result<Request> {
    let (transaction, protocol, body) = read_frame(input)?;
    let (&register, parameters) = body.split_first().ok_or_else(|| bad("empty request"))?;
    Ok(Request {
        transaction,
        protocol,
        register,
        parameters: parameters.to_vec(),
    })
}

/// Reads one reply.
pub fn read_reply(input: &mut impl Read) -> io::Result<Reply> {
    let (transaction, protocol, body) = read_frame(input)?;
    let [register, state, data @ ..] = body.as_slice() else {
        return Err(bad("a reply shorter than its register and state"));
    };
    Ok(Reply {
        transaction,
        protocol,
        register: *register,
        state: StateByte(*state),
        data: data.to_vec(),
    })
}

fn header(transaction: u16, protocol: u16, length: usize) -> Vec<u8> {
    let length = u16::try_from(length).expect("frames are far shorter than 64 KiB");
    let mut frame = Vec::with_capacity(6 + length as usize);
    frame.extend_from_slice(&transaction.to_be_bytes());
    frame.extend_from_slice(&protocol.to_be_bytes());
    frame.extend_from_slice(&length.to_be_bytes());
    frame
}

/// Transaction id, protocol id and the `length` bytes after the header.
fn read_frame(input: &mut impl Read) -> io::Result<(u16, u16, Vec<u8>)> {
    let mut head = [0u8; 6];
    input.read_exact(&mut head)?;
    let be = |i: usize| u16::from_be_bytes([head[i], head[i + 1]]);
    let mut body = vec![0u8; be(4) as usize];
    input.read_exact(&mut body)?;
    Ok((be(0), be(2), body))
}

fn bad(what: &str) -> io::Error {
    io::Error::new(io::ErrorKind::InvalidData, what.to_string())
}

/// f32 parameters, little-endian, as the controller reads them.
pub fn f32_parameters(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// The f32 values of little-endian `bytes`.
pub fn read_f32s(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

/// A 30003 report: the arm's state and mode, its joints and its TCP pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RealReport {
    pub state: u8,
    pub mode: u8,
    /// Commands queued in the controller.
    pub queued: u16,
    /// Joint angles, rad (J7 = 0 on a six-axis arm).
    pub joints: [f32; 7],
    /// TCP pose in the arm's base frame: x, y, z mm, roll, pitch, yaw rad.
    pub pose: [f32; 6],
}

impl RealReport {
    /// The frame as the controller sends it.
    pub fn encode(&self) -> Vec<u8> {
        let mut frame = Vec::with_capacity(REPORT_LEN);
        frame.extend_from_slice(&(REPORT_LEN as u32).to_be_bytes());
        frame.push((self.mode << 4) | (self.state & 0x0F));
        frame.extend_from_slice(&self.queued.to_be_bytes());
        frame.extend_from_slice(&f32_parameters(&self.joints));
        frame.extend_from_slice(&f32_parameters(&self.pose));
        frame.extend_from_slice(&f32_parameters(&[0.0; 7]));
        frame
    }

    /// Reads one report frame (a longer one, with force-torque data, is read whole and its
    /// extra fields ignored).
    pub fn read(input: &mut impl Read) -> io::Result<RealReport> {
        let mut size = [0u8; 4];
        input.read_exact(&mut size)?;
        let len = u32::from_be_bytes(size) as usize;
        if !(REPORT_LEN..=4096).contains(&len) {
            return Err(bad(&format!(
                "a report of {len} bytes (a 30003 report has {REPORT_LEN} or more)"
            )));
        }
        let mut rest = vec![0u8; len - 4];
        input.read_exact(&mut rest)?;
        let at = |offset: usize| offset - 4;
        let joints = read_f32s(&rest[at(7)..at(35)]);
        let pose = read_f32s(&rest[at(35)..at(59)]);
        Ok(RealReport {
            state: rest[0] & 0x0F,
            mode: rest[0] >> 4,
            queued: u16::from_be_bytes([rest[1], rest[2]]),
            joints: std::array::from_fn(|k| joints[k]),
            pose: std::array::from_fn(|k| pose[k]),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_request_is_framed_as_the_controller_reads_it() {
        let request = Request {
            transaction: 0x0102,
            protocol: PROTOCOL_ID,
            register: Register::SetMode as u8,
            parameters: vec![1],
        };
        let mut bytes = Vec::new();
        write_request(&mut bytes, &request).unwrap();
        assert_eq!(bytes, [0x01, 0x02, 0x00, 0x02, 0x00, 0x02, 19, 1]);
        assert_eq!(read_request(&mut bytes.as_slice()).unwrap(), request);
    }

    #[test]
    fn a_reply_carries_its_state_byte_before_the_data() {
        let reply = Reply {
            transaction: 7,
            protocol: PROTOCOL_ID,
            register: Register::GetErrorWarning as u8,
            state: StateByte(StateByte::ERROR | StateByte::NOT_READY),
            data: vec![31, 0],
        };
        let mut bytes = Vec::new();
        write_reply(&mut bytes, &reply).unwrap();
        assert_eq!(bytes, [0, 7, 0, 2, 0, 4, 15, 0x50, 31, 0]);
        let read = read_reply(&mut bytes.as_slice()).unwrap();
        assert_eq!(read, reply);
        assert!(read.state.error() && read.state.not_ready() && !read.state.warning());
    }

    #[test]
    fn f32_parameters_are_little_endian() {
        assert_eq!(f32_parameters(&[1.0]), [0x00, 0x00, 0x80, 0x3F]);
        assert_eq!(read_f32s(&f32_parameters(&[257.0, -1.5])), [257.0, -1.5]);
    }

    #[test]
    fn a_report_reads_back_at_the_documented_offsets() {
        let report = RealReport {
            state: 1,
            mode: 1,
            queued: 3,
            joints: [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.0],
            pose: [87.0, 0.0, 154.2, 2.5, 0.0, 0.0],
        };
        let bytes = report.encode();
        assert_eq!(bytes.len(), REPORT_LEN);
        assert_eq!(&bytes[0..4], &87u32.to_be_bytes());
        assert_eq!(bytes[4], 0x11);
        assert_eq!(read_f32s(&bytes[35..39]), [87.0]);
        assert_eq!(RealReport::read(&mut bytes.as_slice()).unwrap(), report);
        let mut short = bytes.clone();
        short[3] = 20;
        assert!(RealReport::read(&mut short.as_slice()).is_err());
    }
}
