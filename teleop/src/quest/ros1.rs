//! ROS1 serialisation of the four message types the Quest2ROS app exchanges: little-endian,
//! packed, no alignment. Decoding is strict (exact length, finite numbers, unit quaternions) so a
//! garbled message is refused instead of moving an arm.

/// How far a quaternion's norm may be from 1 before the pose is refused. Unity's floats are
/// single precision, so exact unit norm cannot be expected.
pub const QUATERNION_NORM_TOLERANCE: f64 = 1e-3;

/// Why a payload is not the message it was announced as.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    #[error("{message}: payload ended at byte {at} while reading {field}")]
    Truncated {
        message: &'static str,
        field: &'static str,
        at: usize,
    },
    #[error("{message}: {extra} bytes after the end of the message")]
    TrailingBytes { message: &'static str, extra: usize },
    #[error("{message}: {field} is not finite ({value})")]
    NonFinite {
        message: &'static str,
        field: &'static str,
        value: f64,
    },
    #[error("{message}: orientation quaternion has norm {norm}, not 1")]
    NonUnitQuaternion { message: &'static str, norm: f64 },
    #[error("{message}: frame_id is not valid UTF-8")]
    FrameIdNotUtf8 { message: &'static str },
    #[error("{message}: bool field {field} holds {value}, not 0 or 1")]
    BadBool {
        message: &'static str,
        field: &'static str,
        value: u8,
    },
}

/// A message with a ROS1 wire form.
pub trait Ros1Message: Sized {
    /// The ROS type name, as sent in `__publish` / `__subscribe`.
    const TYPE: &'static str;
    /// Parses and validates a payload.
    fn decode(payload: &[u8]) -> Result<Self, DecodeError>;
    /// Appends the wire form.
    fn encode(&self, out: &mut Vec<u8>);

    /// The wire form as a new buffer.
    fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::new();
        self.encode(&mut out);
        out
    }
}

/// `std_msgs/Header`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Header {
    pub seq: u32,
    pub stamp_sec: u32,
    pub stamp_nsec: u32,
    pub frame_id: String,
}

/// `geometry_msgs/PoseStamped`: a controller pose in the app's frame.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PoseStamped {
    pub header: Header,
    pub position: [f64; 3],
    /// x, y, z, w; unit norm (checked on decode).
    pub orientation: [f64; 4],
}

/// `geometry_msgs/Twist`: controller velocity.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Twist {
    pub linear: [f64; 3],
    pub angular: [f64; 3],
}

/// `quest2ros/OVR2ROSInputs`: the buttons and analogue inputs of one controller.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Ovr2RosInputs {
    /// B or Y.
    pub button_upper: bool,
    /// A or X.
    pub button_lower: bool,
    pub thumb_stick_horizontal: f32,
    pub thumb_stick_vertical: f32,
    /// Index trigger, 0..1.
    pub press_index: f32,
    /// Grip (middle finger), 0..1.
    pub press_middle: f32,
}

/// `quest2ros/OVR2ROSHapticFeedback`: a vibration request for one controller.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Ovr2RosHapticFeedback {
    /// 0..1.
    pub frequency: f32,
    /// 0..1; 0 stops the vibration.
    pub amplitude: f32,
}

impl Ros1Message for PoseStamped {
    const TYPE: &'static str = "geometry_msgs/PoseStamped";

    fn decode(payload: &[u8]) -> Result<Self, DecodeError> {
        let mut r = Reader::new(Self::TYPE, payload);
        let header = Header {
            seq: r.u32("header.seq")?,
            stamp_sec: r.u32("header.stamp.sec")?,
            stamp_nsec: r.u32("header.stamp.nsec")?,
            frame_id: r.string("header.frame_id")?,
        };
        let position = [
            r.f64("position.x")?,
            r.f64("position.y")?,
            r.f64("position.z")?,
        ];
        let orientation = [
            r.f64("orientation.x")?,
            r.f64("orientation.y")?,
            r.f64("orientation.z")?,
            r.f64("orientation.w")?,
        ];
        r.finish()?;
        let norm = orientation.iter().map(|q| q * q).sum::<f64>().sqrt();
        if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
            return Err(DecodeError::NonUnitQuaternion {
                message: Self::TYPE,
                norm,
            });
        }
        Ok(PoseStamped {
            header,
            position,
            orientation,
        })
    }

    fn encode(&self, out: &mut Vec<u8>) {
        let h = &self.header;
        for v in [h.seq, h.stamp_sec, h.stamp_nsec] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&(h.frame_id.len() as u32).to_le_bytes());
        out.extend_from_slice(h.frame_id.as_bytes());
        for v in self.position.iter().chain(&self.orientation) {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
}

impl Ros1Message for Twist {
    const TYPE: &'static str = "geometry_msgs/Twist";

    fn decode(payload: &[u8]) -> Result<Self, DecodeError> {
        let mut r = Reader::new(Self::TYPE, payload);
        let twist = Twist {
            linear: [r.f64("linear.x")?, r.f64("linear.y")?, r.f64("linear.z")?],
            angular: [
                r.f64("angular.x")?,
                r.f64("angular.y")?,
                r.f64("angular.z")?,
            ],
        };
        r.finish()?;
        Ok(twist)
    }

    fn encode(&self, out: &mut Vec<u8>) {
        for v in self.linear.iter().chain(&self.angular) {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
}

impl Ros1Message for Ovr2RosInputs {
    const TYPE: &'static str = "quest2ros/OVR2ROSInputs";

    fn decode(payload: &[u8]) -> Result<Self, DecodeError> {
        let mut r = Reader::new(Self::TYPE, payload);
        let inputs = Ovr2RosInputs {
            button_upper: r.bool("button_upper")?,
            button_lower: r.bool("button_lower")?,
            thumb_stick_horizontal: r.f32("thumb_stick_horizontal")?,
            thumb_stick_vertical: r.f32("thumb_stick_vertical")?,
            press_index: r.f32("press_index")?,
            press_middle: r.f32("press_middle")?,
        };
        r.finish()?;
        Ok(inputs)
    }

    fn encode(&self, out: &mut Vec<u8>) {
        out.push(self.button_upper as u8);
        out.push(self.button_lower as u8);
        for v in [
            self.thumb_stick_horizontal,
            self.thumb_stick_vertical,
            self.press_index,
            self.press_middle,
        ] {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
}

impl Ros1Message for Ovr2RosHapticFeedback {
    const TYPE: &'static str = "quest2ros/OVR2ROSHapticFeedback";

    fn decode(payload: &[u8]) -> Result<Self, DecodeError> {
        let mut r = Reader::new(Self::TYPE, payload);
        let haptic = Ovr2RosHapticFeedback {
            frequency: r.f32("frequency")?,
            amplitude: r.f32("amplitude")?,
        };
        r.finish()?;
        Ok(haptic)
    }

    fn encode(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.frequency.to_le_bytes());
        out.extend_from_slice(&self.amplitude.to_le_bytes());
    }
}

/// A cursor over a payload that names the message and field in every error.
struct Reader<'a> {
    message: &'static str,
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn new(message: &'static str, bytes: &'a [u8]) -> Self {
        Reader {
            message,
            bytes,
            at: 0,
        }
    }

    fn take<const N: usize>(&mut self, field: &'static str) -> Result<[u8; N], DecodeError> {
        let bytes = self
            .bytes
            .get(self.at..self.at + N)
            .ok_or(DecodeError::Truncated {
                message: self.message,
                field,
                at: self.at,
            })?;
        self.at += N;
        Ok(bytes.try_into().expect("slice of length N"))
    }

    fn u32(&mut self, field: &'static str) -> Result<u32, DecodeError> {
        self.take::<4>(field).map(u32::from_le_bytes)
    }

    fn bool(&mut self, field: &'static str) -> Result<bool, DecodeError> {
        match self.take::<1>(field)?[0] {
            0 => Ok(false),
            1 => Ok(true),
            value => Err(DecodeError::BadBool {
                message: self.message,
                field,
                value,
            }),
        }
    }

    fn finite(&self, field: &'static str, value: f64) -> Result<f64, DecodeError> {
        if value.is_finite() {
            Ok(value)
        } else {
            Err(DecodeError::NonFinite {
                message: self.message,
                field,
                value,
            })
        }
    }

    fn f64(&mut self, field: &'static str) -> Result<f64, DecodeError> {
        let value = f64::from_le_bytes(self.take::<8>(field)?);
        self.finite(field, value)
    }

    fn f32(&mut self, field: &'static str) -> Result<f32, DecodeError> {
        let value = f32::from_le_bytes(self.take::<4>(field)?);
        self.finite(field, value as f64).map(|_| value)
    }

    fn string(&mut self, field: &'static str) -> Result<String, DecodeError> {
        let len = self.u32(field)? as usize;
        let bytes =
            self.bytes
                .get(self.at..self.at.saturating_add(len))
                .ok_or(DecodeError::Truncated {
                    message: self.message,
                    field,
                    at: self.at,
                })?;
        self.at += len;
        String::from_utf8(bytes.to_vec()).map_err(|_| DecodeError::FrameIdNotUtf8 {
            message: self.message,
        })
    }

    fn finish(&self) -> Result<(), DecodeError> {
        match self.bytes.len() - self.at {
            0 => Ok(()),
            extra => Err(DecodeError::TrailingBytes {
                message: self.message,
                extra,
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose() -> PoseStamped {
        PoseStamped {
            header: Header {
                seq: 7,
                stamp_sec: 1,
                stamp_nsec: 2,
                frame_id: String::new(),
            },
            position: [0.1, 1.2, -0.3],
            orientation: [0.0, 0.0, 0.6, 0.8],
        }
    }

    #[test]
    fn messages_have_the_documented_sizes_and_round_trip() {
        let p = pose();
        assert_eq!(p.to_bytes().len(), 72);
        assert_eq!(PoseStamped::decode(&p.to_bytes()), Ok(p));
        let t = Twist {
            linear: [1.0, 2.0, 3.0],
            angular: [4.0, 5.0, 6.0],
        };
        assert_eq!(t.to_bytes().len(), 48);
        assert_eq!(Twist::decode(&t.to_bytes()), Ok(t));
        let i = Ovr2RosInputs {
            button_upper: true,
            press_index: 0.25,
            press_middle: 1.0,
            ..Default::default()
        };
        assert_eq!(i.to_bytes().len(), 18);
        assert_eq!(Ovr2RosInputs::decode(&i.to_bytes()), Ok(i));
        let h = Ovr2RosHapticFeedback {
            frequency: 0.5,
            amplitude: 1.0,
        };
        assert_eq!(Ovr2RosHapticFeedback::decode(&h.to_bytes()), Ok(h));
    }

    #[test]
    fn a_frame_id_is_read_as_a_length_prefixed_string() {
        let mut p = pose();
        p.header.frame_id = "world".into();
        assert_eq!(p.to_bytes().len(), 77);
        assert_eq!(
            PoseStamped::decode(&p.to_bytes()).unwrap().header.frame_id,
            "world"
        );
    }

    #[test]
    fn garbled_payloads_are_refused_with_the_field_named() {
        let wire = pose().to_bytes();
        assert_eq!(
            PoseStamped::decode(&wire[..36]),
            Err(DecodeError::Truncated {
                message: PoseStamped::TYPE,
                field: "position.z",
                at: 32
            })
        );
        let mut long = wire.clone();
        long.push(0);
        assert!(matches!(
            PoseStamped::decode(&long),
            Err(DecodeError::TrailingBytes { extra: 1, .. })
        ));
        let mut nan = pose();
        nan.position[1] = f64::NAN;
        assert!(matches!(
            PoseStamped::decode(&nan.to_bytes()),
            Err(DecodeError::NonFinite {
                field: "position.y",
                ..
            })
        ));
        let mut skew = pose();
        skew.orientation = [0.0, 0.0, 0.0, 0.5];
        assert!(matches!(
            PoseStamped::decode(&skew.to_bytes()),
            Err(DecodeError::NonUnitQuaternion { .. })
        ));
        let mut huge_string = wire.clone();
        huge_string[12..16].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(matches!(
            PoseStamped::decode(&huge_string),
            Err(DecodeError::Truncated {
                field: "header.frame_id",
                ..
            })
        ));
        let mut inputs = Ovr2RosInputs::default().to_bytes();
        inputs[0] = 2;
        assert!(matches!(
            Ovr2RosInputs::decode(&inputs),
            Err(DecodeError::BadBool { value: 2, .. })
        ));
    }
}
