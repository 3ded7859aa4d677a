//! What the frames mean: the Quest2ROS topics, the ROS-TCP system commands and the handshake.

use serde::Deserialize;

use super::frame::Frame;

/// Which controller. The same two values as an arm side; which hand drives which arm is the
/// clutch's configurable mapping, not this type.
pub type Hand = rig::ArmSide;

/// The protocol version the server announces (the app's ROS-TCP-Connector is v0.7.0).
pub const PROTOCOL_VERSION: &str = "v0.7.0";

/// What a data topic of the app carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TopicKind {
    /// `geometry_msgs/PoseStamped`, headset -> server.
    Pose,
    /// `geometry_msgs/Twist`, headset -> server.
    Twist,
    /// `quest2ros/OVR2ROSInputs`, headset -> server.
    Inputs,
    /// `quest2ros/OVR2ROSHapticFeedback`, server -> headset.
    HapticFeedback,
}

impl TopicKind {
    const ALL: [TopicKind; 4] = [
        TopicKind::Pose,
        TopicKind::Twist,
        TopicKind::Inputs,
        TopicKind::HapticFeedback,
    ];

    fn suffix(self) -> &'static str {
        match self {
            TopicKind::Pose => "pose",
            TopicKind::Twist => "twist",
            TopicKind::Inputs => "inputs",
            TopicKind::HapticFeedback => "haptic_feedback",
        }
    }

    /// The ROS type name carried on this kind of topic.
    pub fn message_type(self) -> &'static str {
        use super::ros1::{Ovr2RosHapticFeedback, Ovr2RosInputs, PoseStamped, Ros1Message, Twist};
        match self {
            TopicKind::Pose => PoseStamped::TYPE,
            TopicKind::Twist => Twist::TYPE,
            TopicKind::Inputs => Ovr2RosInputs::TYPE,
            TopicKind::HapticFeedback => Ovr2RosHapticFeedback::TYPE,
        }
    }
}

/// The app's topic for this hand and kind, without a leading `/` (e.g. `q2r_left_hand_inputs`).
pub fn topic_name(hand: Hand, kind: TopicKind) -> String {
    format!("q2r_{}_hand_{}", hand.name(), kind.suffix())
}

/// The hand and kind of one of the app's topics; a leading `/` is accepted.
pub fn parse_topic(topic: &str) -> Option<(Hand, TopicKind)> {
    let rest = topic
        .strip_prefix('/')
        .unwrap_or(topic)
        .strip_prefix("q2r_")?;
    let (hand, rest) = if let Some(rest) = rest.strip_prefix("left_hand_") {
        (Hand::Left, rest)
    } else {
        (Hand::Right, rest.strip_prefix("right_hand_")?)
    };
    let kind = TopicKind::ALL.into_iter().find(|k| k.suffix() == rest)?;
    Some((hand, kind))
}

/// A system command from the client.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SystemCommand {
    /// The client will publish `message_name` on `topic`.
    Publish { topic: String, message_name: String },
    /// The client wants frames on `topic`.
    Subscribe { topic: String, message_name: String },
    /// The client asks which topics exist.
    TopicList,
    /// The client stops publishing on `topic`.
    RemovePublisher { topic: String },
    /// The client stops listening on `topic`.
    RemoveSubscriber { topic: String },
    /// A command this server does not act on (services, `__request`, future ones): logged and
    /// ignored, unlike the reference endpoint which drops the connection.
    Ignored { name: String },
}

/// Why a system command could not be understood. The frame is dropped; the connection stays.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SystemCommandError {
    #[error("{command}: payload is not valid UTF-8")]
    NotUtf8 { command: String },
    #[error("{command}: payload is not the expected JSON: {detail}")]
    BadJson { command: String, detail: String },
}

#[derive(Deserialize)]
struct TopicAndType {
    topic: String,
    #[serde(default)]
    message_name: String,
}

#[derive(Deserialize)]
struct TopicOnly {
    topic: String,
}

impl SystemCommand {
    /// Parses a system-command frame (destination starting with `__`). Trailing NULs are removed
    /// before the JSON is read.
    pub fn parse(frame: &Frame) -> Result<SystemCommand, SystemCommandError> {
        let command = frame.destination.as_str();
        let text = std::str::from_utf8(frame.payload_without_trailing_nuls()).map_err(|_| {
            SystemCommandError::NotUtf8 {
                command: command.to_owned(),
            }
        })?;
        let bad_json = |e: serde_json::Error| SystemCommandError::BadJson {
            command: command.to_owned(),
            detail: e.to_string(),
        };
        Ok(match command {
            "__publish" | "__subscribe" => {
                let t: TopicAndType = serde_json::from_str(text).map_err(bad_json)?;
                if command == "__publish" {
                    SystemCommand::Publish {
                        topic: t.topic,
                        message_name: t.message_name,
                    }
                } else {
                    SystemCommand::Subscribe {
                        topic: t.topic,
                        message_name: t.message_name,
                    }
                }
            }
            "__topic_list" => {
                // The payload is `{}`; anything that is JSON at all is accepted.
                serde_json::from_str::<serde_json::Value>(text).map_err(bad_json)?;
                SystemCommand::TopicList
            }
            "__remove_publisher" | "__remove_subscriber" => {
                let t: TopicOnly = serde_json::from_str(text).map_err(bad_json)?;
                if command == "__remove_publisher" {
                    SystemCommand::RemovePublisher { topic: t.topic }
                } else {
                    SystemCommand::RemoveSubscriber { topic: t.topic }
                }
            }
            other => SystemCommand::Ignored {
                name: other.to_owned(),
            },
        })
    }

    /// The frame a client sends for this command.
    pub fn to_frame(&self) -> Frame {
        let (destination, json) = match self {
            SystemCommand::Publish {
                topic,
                message_name,
            } => (
                "__publish",
                serde_json::json!({"topic": topic, "message_name": message_name, "queue_size": 10, "latch": false}),
            ),
            SystemCommand::Subscribe {
                topic,
                message_name,
            } => (
                "__subscribe",
                serde_json::json!({"topic": topic, "message_name": message_name}),
            ),
            SystemCommand::TopicList => ("__topic_list", serde_json::json!({})),
            SystemCommand::RemovePublisher { topic } => {
                ("__remove_publisher", serde_json::json!({"topic": topic}))
            }
            SystemCommand::RemoveSubscriber { topic } => {
                ("__remove_subscriber", serde_json::json!({"topic": topic}))
            }
            SystemCommand::Ignored { name } => (name.as_str(), serde_json::json!({})),
        };
        Frame::new(destination, json.to_string().into_bytes())
    }
}

/// The first frame the server sends on every connection.
pub fn handshake_frame() -> Frame {
    let metadata = serde_json::json!({"protocol": "ROS1"}).to_string();
    let json = serde_json::json!({"version": PROTOCOL_VERSION, "metadata": metadata});
    Frame::new("__handshake", json.to_string().into_bytes())
}

/// A `__log` / `__warn` / `__error` frame that the app shows in its console.
pub fn log_frame(level: &str, text: &str) -> Frame {
    Frame::new(
        format!("__{level}"),
        serde_json::json!({ "text": text }).to_string().into_bytes(),
    )
}

/// The answer to `__topic_list`.
pub fn topic_list_frame(topics: &[(String, String)]) -> Frame {
    let names: Vec<&str> = topics.iter().map(|(t, _)| t.as_str()).collect();
    let types: Vec<&str> = topics.iter().map(|(_, ty)| ty.as_str()).collect();
    Frame::new(
        "__topic_list",
        serde_json::json!({"topics": names, "types": types})
            .to_string()
            .into_bytes(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn topics_parse_with_or_without_a_leading_slash() {
        for hand in Hand::BOTH {
            for kind in TopicKind::ALL {
                let name = topic_name(hand, kind);
                assert_eq!(parse_topic(&name), Some((hand, kind)));
                assert_eq!(parse_topic(&format!("/{name}")), Some((hand, kind)));
            }
        }
        assert_eq!(parse_topic("q2r_middle_hand_pose"), None);
        assert_eq!(parse_topic("//q2r_left_hand_pose"), None);
        assert_eq!(parse_topic("q2r_left_hand_posed"), None);
    }

    #[test]
    fn system_commands_parse_with_trailing_nuls_and_unknown_ones_are_ignored() {
        let frame = Frame::new(
            "__publish",
            b"{\"topic\":\"/q2r_right_hand_pose\",\"message_name\":\"geometry_msgs/PoseStamped\",\"queue_size\":10,\"latch\":false}\0".to_vec(),
        );
        assert_eq!(
            SystemCommand::parse(&frame),
            Ok(SystemCommand::Publish {
                topic: "/q2r_right_hand_pose".into(),
                message_name: "geometry_msgs/PoseStamped".into()
            })
        );
        for command in [
            SystemCommand::Subscribe {
                topic: "a".into(),
                message_name: "b".into(),
            },
            SystemCommand::TopicList,
            SystemCommand::RemoveSubscriber { topic: "c".into() },
        ] {
            assert_eq!(SystemCommand::parse(&command.to_frame()), Ok(command));
        }
        let service = Frame::new("__ros_service", b"{\"topic\":\"x\"}".to_vec());
        assert_eq!(
            SystemCommand::parse(&service),
            Ok(SystemCommand::Ignored {
                name: "__ros_service".into()
            })
        );
        let bad = Frame::new("__subscribe", b"{\"topic\":".to_vec());
        assert!(matches!(
            SystemCommand::parse(&bad),
            Err(SystemCommandError::BadJson { .. })
        ));
        let bad = Frame::new("__subscribe", vec![0xff, b'{']);
        assert!(matches!(
            SystemCommand::parse(&bad),
            Err(SystemCommandError::NotUtf8 { .. })
        ));
    }

    #[test]
    fn the_handshake_carries_the_metadata_as_a_json_string() {
        let frame = handshake_frame();
        let json: serde_json::Value = serde_json::from_slice(&frame.payload).unwrap();
        assert_eq!(json["version"], "v0.7.0");
        let metadata: serde_json::Value =
            serde_json::from_str(json["metadata"].as_str().unwrap()).unwrap();
        assert_eq!(metadata["protocol"], "ROS1");
    }
}
