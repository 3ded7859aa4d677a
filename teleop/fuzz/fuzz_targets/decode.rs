//! Feeds arbitrary bytes to every decoder the endpoint runs on network input: the streaming
//! frame parser (as the connection uses it), then each frame's payload as every message type and
//! as a system command. None may panic; lengths must never exceed the caps.
#![no_main]

use bytes::BytesMut;
use libfuzzer_sys::fuzz_target;
use teleop::quest::Frame;
use teleop::quest::frame::{MAX_DESTINATION_LEN, MAX_PAYLOAD_LEN};
use teleop::quest::protocol::{SystemCommand, parse_topic};
use teleop::quest::ros1::{Ovr2RosHapticFeedback, Ovr2RosInputs, PoseStamped, Ros1Message, Twist};

fuzz_target!(|data: &[u8]| {
    let mut buffer = BytesMut::from(data);
    while let Ok(Some(frame)) = Frame::parse(&mut buffer) {
        assert!(frame.destination.len() <= MAX_DESTINATION_LEN);
        assert!(frame.payload.len() <= MAX_PAYLOAD_LEN);
        if frame.is_system_command() {
            let _ = SystemCommand::parse(&frame);
        }
        let _ = parse_topic(&frame.destination);
        if let Ok(pose) = PoseStamped::decode(&frame.payload) {
            assert!(pose.position.iter().all(|v| v.is_finite()));
            assert_eq!(PoseStamped::decode(&pose.to_bytes()), Ok(pose));
        }
        let _ = Twist::decode(&frame.payload);
        let _ = Ovr2RosInputs::decode(&frame.payload);
        let _ = Ovr2RosHapticFeedback::decode(&frame.payload);
    }
    let _ = Frame::decode(data);
});
