//! End-to-end: a rig file whose arms name the `memory` driver is listed, checked, jogged and
//! driven from a headset by the same commands as a Lite6 rig, with no controller anywhere.

use std::path::PathBuf;
use std::process::Command;

use crate::common::{self, CREASE};

fn memory_arms() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../assets/rigs/memory-arms.toml")
}

#[test]
fn rig_drivers_lists_every_arm_driver() {
    let out = Command::new(CREASE)
        .args(["rig", "drivers"])
        .output()
        .unwrap();
    let listing = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{listing}");
    for driver in ["lite6", "memory"] {
        assert!(listing.lines().any(|l| l.starts_with(driver)), "{listing}");
    }
}

#[test]
fn rig_check_jogs_memory_arms_and_rig_bench_says_they_keep_no_figures() {
    let rig = memory_arms();
    for arm in common::rig_check_and_jog(&rig) {
        assert_eq!(arm["controller"], "memory", "{arm}");
    }
    let out = Command::new(CREASE)
        .args(["rig", "bench", "--rig"])
        .arg(&rig)
        .args(["--duration", "0.2"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("left arm: its driver keeps no streaming figures"),
        "{stderr}"
    );
}

#[test]
fn a_headset_drives_memory_arms_through_crease_teleop() {
    let dir = tempfile::tempdir().unwrap();
    let summary = common::reach_right_on_rig_file(&memory_arms(), dir.path());
    let travel = summary["right_arm_travel_m"].as_f64().unwrap();
    assert!(
        (0.03..0.2).contains(&travel),
        "right arm moved {travel} m: {summary}"
    );
    assert!(
        summary["left_arm_travel_m"].as_f64().unwrap() < 0.002,
        "{summary}"
    );
    let episode = recorder::EpisodeReader::open(summary["episode"].as_str().unwrap()).unwrap();
    assert_eq!(episode.meta().rig.arms.right.model, "memory");
}
