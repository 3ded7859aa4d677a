//! Helpers for the recorder's tests: small synthetic episodes.

use std::path::Path;

use rig::{CameraFrame, RigCommand};

pub(crate) use crate::bench::offline;
use crate::bench::{synthetic_rig, synthetic_state};
use crate::episode::{ControlSource, EpisodeMeta, EpisodeSource, EpisodeSummary, EpisodeWriter};

/// A two-camera 32x24 rig at 10 Hz.
pub fn small_meta() -> EpisodeMeta {
    let mut meta = EpisodeMeta::new(
        rig::task::TaskKey::new("trousers", "pref_1"),
        "tester",
        EpisodeSource::Rollout,
        synthetic_rig(2, 32, 24, 10.0, 10.0),
    );
    meta.preference = Some("pref_1".into());
    meta.seed = Some(7);
    meta
}

/// A raw frame whose pixels all equal `value`.
pub fn flat_frame(camera: &str, capture_ns: u64, value: u8) -> CameraFrame {
    CameraFrame::rgb(camera, capture_ns, 32, 24, vec![value; 32 * 24 * 3])
}

/// Records `ticks` ticks at 10 Hz (state, command, control, frames of both cameras) with a
/// takeover from tick 3 to tick 6, and finishes.
pub fn write_small_episode(path: &Path, ticks: u64) -> EpisodeSummary {
    let mut writer = EpisodeWriter::create(path, small_meta(), offline()).unwrap();
    record_ticks(&mut writer, 0..ticks);
    writer.finish().unwrap()
}

/// Records ticks `range` of the small episode into `writer`.
pub fn record_ticks(writer: &mut EpisodeWriter, range: std::ops::Range<u64>) {
    for tick in range {
        let t = tick * 100_000_000;
        let state = synthetic_state(t);
        writer.record_state(&state).unwrap();
        writer.record_command(t, &RigCommand::hold(&state)).unwrap();
        let source = if (3..6).contains(&tick) {
            ControlSource::Operator
        } else {
            ControlSource::Policy
        };
        writer.record_control(t, source).unwrap();
        if tick == 3 {
            writer
                .begin_takeover(t, &rig::TakeoverStart::Described("policy drifted".into()))
                .unwrap();
        }
        if tick == 6 {
            writer
                .end_takeover(t, &rig::TakeoverEnd::Described("operator done".into()))
                .unwrap();
        }
        writer
            .record_frame(&flat_frame("cam0", t, (tick * 10 % 250) as u8))
            .unwrap();
        writer.record_frame(&flat_frame("cam1", t, 200)).unwrap();
        writer
            .record_landmarks(t, &[("waist".into(), [0.1, 0.2, tick as f64 * 0.01])])
            .unwrap();
    }
}
