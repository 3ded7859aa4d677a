//! The channels of an episode file and the Protobuf schemas of their messages.

use std::borrow::Cow;

/// crease's own Protobuf messages, generated from `proto/crease.proto` by `proto/generate`.
pub mod proto {
    #![allow(missing_docs, clippy::all)]
    include!("../proto/crease.rs");
}

/// The FileDescriptorSet of `proto/crease.proto` with its imports, embedded as the schema of every
/// channel that carries a crease message.
pub const CREASE_DESCRIPTORS: &[u8] = include_bytes!("../proto/crease.descriptors.bin");

/// Topic names, shared by the writer, the reader and the tests.
pub mod topic {
    /// `foxglove.CompressedImage` per camera: `/camera/<name>`.
    pub fn camera(name: &str) -> String {
        format!("/camera/{name}")
    }
    /// `crease.ArmState` per arm: `/arm/<side>/state`.
    pub fn arm_state(side: rig::ArmSide) -> String {
        format!("/arm/{side}/state")
    }
    /// `crease.ArmTarget` per arm: `/arm/<side>/target`.
    pub fn arm_target(side: rig::ArmSide) -> String {
        format!("/arm/{side}/target")
    }
    /// `foxglove.FrameTransforms`: world, both end effectors, every camera.
    pub const TRANSFORMS: &str = "/tf";
    /// `crease.ControlTick`: who commanded the rig, every tick.
    pub const CONTROL_SOURCE: &str = "/control/source";
    /// `crease.TakeoverBoundary`: takeover segment starts and ends.
    pub const TAKEOVER: &str = "/control/takeover";
    /// `crease.TeleopInput`: raw controller poses and buttons.
    pub const TELEOP_INPUT: &str = "/teleop/input";
    /// `crease.ActionChunk`: the policy's predicted action chunk.
    pub const ACTION_CHUNK: &str = "/policy/action_chunk";
    /// `foxglove.Log`: events and errors.
    pub const LOG: &str = "/log";
    /// `crease.Landmarks`: garment landmarks of simulated episodes.
    pub const LANDMARKS: &str = "/sim/landmarks";
    /// `crease.RobotVectors`: state and action of a robot crease does not drive.
    pub const ROBOT_VECTORS: &str = "/robot/vectors";
}

/// Names of MCAP metadata records in an episode file.
pub mod metadata_name {
    /// Written when the episode starts: id, garment, task, rig, calibration, ...
    pub const EPISODE: &str = "crease.episode";
    /// Written when the episode ends normally, with its outcome.
    pub const OUTCOME: &str = "crease.outcome";
    /// Added when a broken file was salvaged.
    pub const RECOVERY: &str = "crease.recovery";
}

/// A schema as stored in an MCAP schema record.
#[derive(Debug, Clone)]
pub(crate) struct SchemaRecord {
    pub name: String,
    pub data: Cow<'static, [u8]>,
}

impl SchemaRecord {
    /// One of crease's own messages, by its name in `crease.proto` (e.g. `ArmState`).
    pub fn crease(message: &str) -> Self {
        SchemaRecord {
            name: format!("crease.{message}"),
            data: Cow::Borrowed(CREASE_DESCRIPTORS),
        }
    }

    /// One of Foxglove's well-known schemas.
    pub fn foxglove<T: foxglove::Encode>() -> Self {
        let schema = T::get_schema().expect("foxglove's well-known types carry their schema");
        SchemaRecord {
            name: schema.name,
            data: schema.data,
        }
    }
}

/// A protobuf timestamp from nanoseconds on the rig's clock.
pub(crate) fn proto_timestamp(ns: u64) -> prost_types::Timestamp {
    prost_types::Timestamp {
        seconds: (ns / 1_000_000_000) as i64,
        nanos: (ns % 1_000_000_000) as i32,
    }
}

/// A Foxglove timestamp from nanoseconds on the rig's clock.
pub(crate) fn foxglove_timestamp(ns: u64) -> foxglove::schemas::Timestamp {
    foxglove::schemas::Timestamp::new((ns / 1_000_000_000) as u32, (ns % 1_000_000_000) as u32)
}

#[cfg(test)]
mod tests {
    use prost::Message;

    use super::*;

    #[test]
    fn embedded_descriptors_hold_every_message_and_their_imports() {
        let set = prost_types::FileDescriptorSet::decode(CREASE_DESCRIPTORS).unwrap();
        let files: Vec<_> = set.file.iter().map(|f| f.name().to_string()).collect();
        assert!(
            files.contains(&"google/protobuf/timestamp.proto".to_string()),
            "{files:?}"
        );
        let crease = set.file.iter().find(|f| f.package() == "crease").unwrap();
        let names: Vec<_> = crease
            .message_type
            .iter()
            .map(|m| m.name().to_string())
            .collect();
        for wanted in [
            "ArmState",
            "ArmTarget",
            "ControlTick",
            "TakeoverBoundary",
            "TeleopInput",
            "ActionChunk",
            "Landmarks",
            "RobotVectors",
        ] {
            assert!(
                names.contains(&wanted.to_string()),
                "{wanted} missing from {names:?}"
            );
        }
    }

    #[test]
    fn checked_in_messages_were_generated_from_the_current_schema() {
        let schema = include_bytes!("../proto/crease.proto");
        let hash = schema
            .iter()
            .fold(0xcbf2_9ce4_8422_2325_u64, |hash, &byte| {
                (hash ^ u64::from(byte)).wrapping_mul(0x0100_0000_01b3)
            });
        let header = format!("// Generated from proto/crease.proto (FNV-1a {hash:016x})");
        assert!(
            include_str!("../proto/crease.rs").starts_with(&header),
            "recorder/proto/crease.proto changed after crease.rs was generated from it: run \
             `cargo run --manifest-path recorder/proto/generate/Cargo.toml`"
        );
    }

    #[test]
    fn foxglove_schemas_are_protobuf_descriptors() {
        let image = SchemaRecord::foxglove::<foxglove::schemas::CompressedImage>();
        assert_eq!(image.name, "foxglove.CompressedImage");
        prost_types::FileDescriptorSet::decode(&*image.data).unwrap();
    }
}
