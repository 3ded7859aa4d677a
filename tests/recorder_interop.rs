//! Interoperability: episodes written by crease are read with the official Python `mcap` reader
//! and `mcap-protobuf-support`, and every message decodes to its schema's type.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

use recorder::bench::{synthetic_rig, synthetic_state};
use recorder::schema::proto::ControllerInput;
use recorder::{ControlSource, EpisodeMeta, EpisodeSource, EpisodeWriter, LogLevel, WriterOptions};
use rig::{CameraFrame, RigCommand};

const READ_EVERY_MESSAGE: &str = r#"
import json, sys
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

out = {}
for path in sys.argv[1:]:
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        topics = {}
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            entry = topics.setdefault(channel.topic, {"schema": schema.name, "types": [], "count": 0,
                                                      "first_ns": message.log_time, "last_ns": message.log_time})
            entry["count"] += 1
            entry["last_ns"] = max(entry["last_ns"], message.log_time)
            name = decoded.DESCRIPTOR.full_name
            if name not in entry["types"]:
                entry["types"].append(name)
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        compression = sorted({c.compression for c in summary.chunk_indexes})
        out[path] = {"topics": topics, "metadata": metadata, "chunks": len(summary.chunk_indexes),
                     "compression": compression}
print(json.dumps(out))
"#;

/// Writes an episode with every kind of message, as a rollout with a takeover would.
fn write_rollout(path: &Path) {
    let mut meta = EpisodeMeta::new(
        rig::task::TaskKey::new("tshirt", "pref_2"),
        "ann",
        EpisodeSource::Rollout,
        synthetic_rig(3, 64, 48, 10.0, 10.0),
    );
    meta.preference = Some("pref_2".into());
    let options = WriterOptions {
        block_when_full: true,
        ..WriterOptions::default()
    };
    let mut writer = EpisodeWriter::create(path, meta, options).unwrap();
    for tick in 0..30u64 {
        let t = tick * 100_000_000;
        let state = synthetic_state(t);
        writer.record_state(&state).unwrap();
        writer.record_command(t, &RigCommand::hold(&state)).unwrap();
        let operator = (10..20).contains(&tick);
        writer
            .record_control(
                t,
                if operator {
                    ControlSource::Operator
                } else {
                    ControlSource::Policy
                },
            )
            .unwrap();
        for camera in 0..3 {
            let frame = CameraFrame::rgb(
                format!("cam{camera}"),
                t,
                64,
                48,
                vec![(tick * 8) as u8; 64 * 48 * 3],
            );
            writer.record_frame(&frame).unwrap();
        }
        if tick == 10 {
            let start = rig::TakeoverStart::Took {
                reason: rig::TakeoverReason::WentWrong,
                by: "expert".into(),
                detail: "about to drop the sleeve".into(),
            };
            writer.begin_takeover(t, &start).unwrap();
        }
        if tick == 20 {
            let end = rig::TakeoverEnd::HandedBack {
                by: "expert".into(),
            };
            writer.end_takeover(t, &end).unwrap();
        }
        if operator {
            let hand = ControllerInput {
                hand: "right".into(),
                tracked: true,
                qw: 1.0,
                trigger: 0.8,
                pressed_buttons: vec!["a".into()],
                ..Default::default()
            };
            writer.record_teleop_input(t, &[hand]).unwrap();
        } else {
            writer
                .record_action_chunk(t, 0.1, &[[0.25; rig::ACTION_DIM]; 16])
                .unwrap();
        }
        writer
            .record_landmarks(t, &[("collar".into(), [0.0, 0.1, 0.01])])
            .unwrap();
    }
    writer
        .log(3_000_000_000, LogLevel::Info, "rollout ended")
        .unwrap();
    writer.finish().unwrap();
}

#[test]
fn the_official_python_reader_decodes_every_message() {
    let dir = tempfile::tempdir().unwrap();
    let rollout = dir.path().join("rollout.mcap");
    write_rollout(&rollout);
    let dataset = dir.path().join("dataset");
    crate::common::record_sim(&dataset, "trousers", "pref_1", 1, &[]);
    let sim_episode = std::fs::read_dir(dataset.join("episodes"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();

    let script = dir.path().join("read.py");
    std::fs::write(&script, READ_EVERY_MESSAGE).unwrap();
    let output = Command::new(crate::common::python())
        .arg(&script)
        .arg(&rollout)
        .arg(&sim_episode)
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let files: BTreeMap<String, serde_json::Value> =
        serde_json::from_slice(&output.stdout).unwrap();

    let rollout = &files[rollout.to_str().unwrap()];
    let topics = rollout["topics"].as_object().unwrap();
    let expect = [
        ("/camera/cam0", "foxglove.CompressedImage", 30),
        ("/camera/cam2", "foxglove.CompressedImage", 30),
        ("/arm/left/state", "crease.ArmState", 30),
        ("/arm/right/target", "crease.ArmTarget", 30),
        ("/tf", "foxglove.FrameTransforms", 30),
        ("/control/source", "crease.ControlTick", 30),
        ("/control/takeover", "crease.TakeoverBoundary", 2),
        ("/teleop/input", "crease.TeleopInput", 10),
        ("/policy/action_chunk", "crease.ActionChunk", 20),
        ("/log", "foxglove.Log", 1),
        ("/sim/landmarks", "crease.Landmarks", 30),
    ];
    for (topic, schema, count) in expect {
        let entry = &topics[topic];
        assert_eq!(entry["schema"], schema, "{topic}");
        assert_eq!(
            entry["types"],
            serde_json::json!([schema]),
            "{topic} decodes to its schema's type"
        );
        assert_eq!(entry["count"], count, "{topic}");
    }
    assert_eq!(
        topics.len(),
        expect.len() + 3,
        "plus /camera/cam1 and the two other arm channels: {topics:?}"
    );
    assert_eq!(rollout["compression"], serde_json::json!(["zstd"]));
    let meta = &rollout["metadata"]["crease.episode"];
    assert_eq!(meta["garment"], "tshirt");
    assert_eq!(meta["source"], "rollout");
    assert!(meta["rig_description"].as_str().unwrap().contains("cam2"));

    let sim = &files[sim_episode.to_str().unwrap()];
    let topics = sim["topics"].as_object().unwrap();
    let frames = topics["/camera/birdseye"]["count"].as_u64().unwrap();
    let span_s = (topics["/camera/birdseye"]["last_ns"].as_u64().unwrap()
        - topics["/camera/birdseye"]["first_ns"].as_u64().unwrap()) as f64
        * 1e-9;
    assert!(
        frames > 10 && ((frames - 1) as f64 / span_s - 10.0).abs() < 0.5,
        "{frames} frames over {span_s} s"
    );
    assert_eq!(topics["/sim/landmarks"]["count"].as_u64().unwrap(), frames);
    assert_eq!(sim["metadata"]["crease.episode"]["seed"], "0");
    assert_eq!(sim["metadata"]["crease.outcome"]["end_reason"], "completed");
    eprintln!("{}", serde_json::to_string_pretty(&files).unwrap());
}

/// Rerun's own tools accept a crease episode: `rerun mcap check` finds no issue on any topic,
/// and `rerun mcap convert` turns the cameras into images, `/tf` into transforms, `/log` into
/// text logs and crease's own messages into their protobuf types.
#[test]
fn rerun_checks_and_converts_an_episode_with_every_channel() {
    let dir = tempfile::tempdir().unwrap();
    let rollout = dir.path().join("rollout.mcap");
    write_rollout(&rollout);
    let rerun = |args: &[&std::ffi::OsStr]| {
        let output = Command::new(crate::common::rerun())
            .args(args)
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&output.stdout).to_string()
            + &String::from_utf8_lossy(&output.stderr);
        assert!(output.status.success(), "rerun {args:?}: {text}");
        text
    };
    let check = rerun(&[
        "mcap".as_ref(),
        "check".as_ref(),
        "--full".as_ref(),
        rollout.as_ref(),
    ]);
    let rows: Vec<&str> = check.lines().filter(|l| l.contains(" /")).collect();
    assert_eq!(rows.len(), 14, "one row per topic: {check}");
    for row in rows {
        assert!(row.trim_start().starts_with("ok"), "{row}");
    }
    let rrd = dir.path().join("rollout.rrd");
    rerun(&[
        "mcap".as_ref(),
        "convert".as_ref(),
        rollout.as_ref(),
        "-o".as_ref(),
        rrd.as_ref(),
    ]);
    let printed = rerun(&["rrd".as_ref(), "print".as_ref(), rrd.as_ref()]);
    for (entity, column) in [
        ("/camera/cam0", "EncodedImage:blob"),
        ("/tf", "Transform3D:translation"),
        ("/log", "TextLog:text"),
        ("/arm/left/state", "crease.ArmState:message"),
        ("/control/takeover", "crease.TakeoverBoundary:message"),
        ("/policy/action_chunk", "crease.ActionChunk:message"),
    ] {
        assert!(
            printed
                .lines()
                .any(|l| l.contains(&format!("- {entity} -")) && l.contains(column)),
            "{entity} with {column}: {printed}"
        );
    }
}
