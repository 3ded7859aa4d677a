//! ROS-TCP framing: `u32 LE` destination length, destination bytes, `u32 LE` payload length,
//! payload bytes. Both directions use it. Limits are checked on the length fields, before any
//! bytes are buffered, so a hostile peer cannot make the server allocate more than one capped frame.

use bytes::{Buf, BytesMut};

/// The longest destination (topic or system command) accepted, in bytes.
pub const MAX_DESTINATION_LEN: usize = 256;
/// The longest payload accepted, in bytes. The app's messages are under 100 bytes and its system
/// commands a few hundred; 64 KiB leaves room for `__topic_list` answers and odd clients.
pub const MAX_PAYLOAD_LEN: usize = 64 * 1024;
/// The most bytes one frame can occupy on the wire.
pub const MAX_FRAME_LEN: usize = 8 + MAX_DESTINATION_LEN + MAX_PAYLOAD_LEN;

/// One framed message: a destination (topic, or a system command starting with `__`) and its
/// payload (a serialised ROS message, or JSON for system commands).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    /// Topic or system command, trailing NULs removed.
    pub destination: String,
    pub payload: Vec<u8>,
}

/// Why bytes on the wire are not a frame. Every variant but `Incomplete` is a protocol violation
/// after which the stream cannot be resynchronised, so the connection closes.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error("destination length {len} exceeds the cap of {MAX_DESTINATION_LEN} bytes")]
    DestinationTooLong { len: usize },
    #[error("payload length {len} for {destination:?} exceeds the cap of {MAX_PAYLOAD_LEN} bytes")]
    PayloadTooLong { destination: String, len: usize },
    #[error("destination is not valid UTF-8: {bytes:?}")]
    DestinationNotUtf8 { bytes: Vec<u8> },
    #[error("the stream ended inside a frame ({buffered} bytes of it received)")]
    Truncated { buffered: usize },
}

impl Frame {
    /// A frame for `destination` carrying `payload`.
    pub fn new(destination: impl Into<String>, payload: Vec<u8>) -> Self {
        Frame {
            destination: destination.into(),
            payload,
        }
    }

    /// The keepalive frame: empty destination, empty payload (8 zero bytes on the wire).
    pub fn keepalive() -> Self {
        Frame::new("", Vec::new())
    }

    /// Whether this is a keepalive.
    pub fn is_keepalive(&self) -> bool {
        self.destination.is_empty() && self.payload.is_empty()
    }

    /// Whether the destination is a system command (`__publish`, `__handshake`, ...).
    pub fn is_system_command(&self) -> bool {
        self.destination.starts_with("__")
    }

    /// The payload with trailing NULs removed, as some clients terminate JSON with one.
    pub fn payload_without_trailing_nuls(&self) -> &[u8] {
        trim_trailing_nuls(&self.payload)
    }

    /// Appends the wire form of this frame to `out`.
    pub fn encode(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&(self.destination.len() as u32).to_le_bytes());
        out.extend_from_slice(self.destination.as_bytes());
        out.extend_from_slice(&(self.payload.len() as u32).to_le_bytes());
        out.extend_from_slice(&self.payload);
    }

    /// The wire form of this frame.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(8 + self.destination.len() + self.payload.len());
        self.encode(&mut out);
        out
    }

    /// Takes one complete frame off the front of `buffer`. `Ok(None)` means more bytes are
    /// needed; the buffer is left untouched then. Length fields are checked against the caps
    /// as soon as they are readable.
    pub fn parse(buffer: &mut BytesMut) -> Result<Option<Frame>, FrameError> {
        match Frame::check(buffer)? {
            None => Ok(None),
            Some((destination_len, payload_len)) => {
                buffer.advance(4);
                let destination = buffer.split_to(destination_len);
                buffer.advance(4);
                let payload = buffer.split_to(payload_len).to_vec();
                let destination = std::str::from_utf8(trim_trailing_nuls(&destination))
                    .map_err(|_| FrameError::DestinationNotUtf8 {
                        bytes: destination.to_vec(),
                    })?
                    .to_owned();
                Ok(Some(Frame {
                    destination,
                    payload,
                }))
            }
        }
    }

    /// Decodes exactly one frame from a complete byte slice (used by the fuzz target and
    /// tests); bytes after the frame are ignored, a short slice is `Truncated`.
    pub fn decode(bytes: &[u8]) -> Result<Frame, FrameError> {
        let mut buffer = BytesMut::from(bytes);
        Frame::parse(&mut buffer)?.ok_or(FrameError::Truncated {
            buffered: bytes.len(),
        })
    }

    /// Whether `buffer` starts with a whole frame (or with a length that is already an error).
    pub fn is_complete(buffer: &[u8]) -> bool {
        !matches!(Frame::check(buffer), Ok(None))
    }

    /// The destination and payload lengths of the frame at the front of `buffer`, once all of
    /// it has arrived.
    fn check(buffer: &[u8]) -> Result<Option<(usize, usize)>, FrameError> {
        let Some(destination_len) = read_u32(buffer, 0) else {
            return Ok(None);
        };
        if destination_len > MAX_DESTINATION_LEN {
            return Err(FrameError::DestinationTooLong {
                len: destination_len,
            });
        }
        let Some(payload_len) = read_u32(buffer, 4 + destination_len) else {
            return Ok(None);
        };
        if payload_len > MAX_PAYLOAD_LEN {
            let destination = &buffer[4..4 + destination_len];
            return Err(FrameError::PayloadTooLong {
                destination: String::from_utf8_lossy(destination).into_owned(),
                len: payload_len,
            });
        }
        if buffer.len() < 8 + destination_len + payload_len {
            return Ok(None);
        }
        Ok(Some((destination_len, payload_len)))
    }
}

/// `bytes` without its trailing NUL bytes.
pub fn trim_trailing_nuls(bytes: &[u8]) -> &[u8] {
    let end = bytes.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
    &bytes[..end]
}

fn read_u32(buffer: &[u8], at: usize) -> Option<usize> {
    let bytes = buffer.get(at..at + 4)?;
    Some(u32::from_le_bytes(bytes.try_into().expect("4 bytes")) as usize)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frame_round_trips_and_partial_input_waits_for_more() {
        let frame = Frame::new("q2r_right_hand_pose", vec![1, 2, 3]);
        let wire = frame.to_bytes();
        let mut buffer = BytesMut::new();
        for (i, byte) in wire.iter().enumerate() {
            assert_eq!(Frame::parse(&mut buffer), Ok(None), "after {i} bytes");
            buffer.extend_from_slice(&[*byte]);
        }
        assert_eq!(Frame::parse(&mut buffer), Ok(Some(frame)));
        assert!(buffer.is_empty());
    }

    #[test]
    fn keepalive_is_eight_zero_bytes() {
        assert_eq!(Frame::keepalive().to_bytes(), vec![0; 8]);
        assert!(Frame::decode(&[0; 8]).unwrap().is_keepalive());
    }

    #[test]
    fn oversized_lengths_are_refused_before_the_bytes_arrive() {
        let mut buffer = BytesMut::from(&u32::MAX.to_le_bytes()[..]);
        assert_eq!(
            Frame::parse(&mut buffer),
            Err(FrameError::DestinationTooLong {
                len: u32::MAX as usize
            })
        );
        let mut wire = Vec::new();
        wire.extend_from_slice(&3u32.to_le_bytes());
        wire.extend_from_slice(b"abc");
        wire.extend_from_slice(&(MAX_PAYLOAD_LEN as u32 + 1).to_le_bytes());
        assert!(matches!(
            Frame::decode(&wire),
            Err(FrameError::PayloadTooLong { len, .. }) if len == MAX_PAYLOAD_LEN + 1
        ));
    }

    #[test]
    fn trailing_nuls_are_stripped_and_bad_utf8_is_refused() {
        let frame = Frame::decode(&Frame::new("topic\0\0", b"{}\0".to_vec()).to_bytes()).unwrap();
        assert_eq!(frame.destination, "topic");
        assert_eq!(frame.payload_without_trailing_nuls(), b"{}");
        let mut wire = vec![2, 0, 0, 0, 0xff, 0xfe, 0, 0, 0, 0];
        assert!(matches!(
            Frame::decode(&wire),
            Err(FrameError::DestinationNotUtf8 { .. })
        ));
        wire.truncate(5);
        assert_eq!(
            Frame::decode(&wire),
            Err(FrameError::Truncated { buffered: 5 })
        );
    }
}
