//! A ROS-free Quest2ROS endpoint and a stand-in headset, both speaking the ROS-TCP wire protocol:
//! framing ([`frame`]), ROS1 messages ([`ros1`]), topics and system commands ([`protocol`]),
//! framed streams ([`connection`]), the server ([`server`]) and the headset ([`headset`]).

pub mod connection;
pub mod frame;
pub mod headset;
pub mod protocol;
pub mod ros1;
pub mod server;

pub use frame::{Frame, FrameError};
pub use headset::{HeadsetOptions, HeadsetReport, HeadsetScript, StandInHeadset};
pub use protocol::Hand;
pub use server::{
    ControllerPose, EndpointConfig, EndpointStatus, HandState, HapticPulse, HapticSender,
    HeadsetState, QuestEndpoint,
};
