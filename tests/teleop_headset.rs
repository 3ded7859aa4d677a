//! `crease quest-sim` drives `crease teleop --headless` over loopback: the right arm of the
//! simulated rig moves with the stand-in controller and one episode is recorded, with the raw
//! controller input.

use std::process::{Command, Stdio};
use std::time::Duration;

use crate::common::{self, CREASE, free_port};

#[test]
fn a_stand_in_headset_drives_the_simulated_arm_and_the_episode_is_recorded() {
    let dir = tempfile::tempdir().unwrap();
    let script = common::reach_right_script(dir.path());
    let dataset = dir.path().join("dataset");
    let listen = format!("127.0.0.1:{}", free_port());
    let teleop = common::spawn_teleop(["sim:trousers/pref_1"], &listen, &dataset);
    std::thread::sleep(Duration::from_millis(700));
    let headset = common::run_headset(&listen, &script);
    assert_eq!(headset["connections"], 1);
    assert!(headset["pose_frames"].as_u64().unwrap() > 100, "{headset}");

    let teleop = teleop.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&teleop.stderr);
    assert!(teleop.status.success(), "{stderr}");
    assert!(
        stderr.contains("in the app enter IP 127.0.0.1 and port"),
        "{stderr}"
    );
    // The endpoint's own log of the connection reaches the terminal.
    assert!(stderr.contains("quest endpoint: 127.0.0.1:"), "{stderr}");
    assert!(stderr.contains("connected"), "{stderr}");
    let summary: serde_json::Value = serde_json::from_slice(&teleop.stdout).unwrap();
    let travel = summary["right_arm_travel_m"].as_f64().unwrap();
    assert!(
        (0.07..0.13).contains(&travel),
        "right arm moved {travel} m: {summary}"
    );
    assert_eq!(summary["left_arm_travel_m"].as_f64().unwrap(), 0.0);
    assert_eq!(summary["frames_dropped"], 0);
    assert!(
        summary["operator_ticks"].as_u64().unwrap() >= 8,
        "{summary}"
    );
    let episode = summary["episode"].as_str().unwrap();
    let reader = recorder::EpisodeReader::open(episode).unwrap();
    // The raw controller input is kept next to the filtered commands, once per tick it changed.
    let inputs = reader.message_counts().get("/teleop/input").copied();
    assert!(
        inputs.is_some_and(|n| n >= 10),
        "{inputs:?} /teleop/input messages: {:?}",
        reader.message_counts()
    );
}

#[test]
fn quest_sim_reports_an_unreachable_endpoint() {
    let out = Command::new(CREASE)
        .args([
            "quest-sim",
            "--connect",
            &format!("127.0.0.1:{}", free_port()),
            "--duration",
            "0.3",
            "--reconnect-delay",
            "0.1",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("never connected") && stderr.contains("cannot connect"),
        "{stderr}"
    );
}

/// Grip-held moves along Unity +x (robot +x) and Unity +z (robot +y), released in between.
const CALIBRATION_SCRIPT: &str = r#"
rate_hz = 72.0
[[key]]
t = 0.0
hand = "right"
position = [0.0, 1.0, 0.0]
[[key]]
t = 0.2
hand = "right"
position = [0.0, 1.0, 0.0]
grip = 1.0
[[key]]
t = 0.8
hand = "right"
position = [0.2, 1.0, 0.0]
grip = 1.0
[[key]]
t = 1.0
hand = "right"
position = [0.2, 1.0, 0.0]
[[key]]
t = 1.2
hand = "right"
position = [0.2, 1.0, 0.0]
grip = 1.0
[[key]]
t = 1.8
hand = "right"
position = [0.2, 1.0, 0.2]
grip = 1.0
[[key]]
t = 2.0
hand = "right"
position = [0.2, 1.0, 0.2]
[[key]]
t = 2.4
hand = "right"
position = [0.2, 1.0, 0.2]
"#;

#[test]
fn the_guided_calibration_is_measured_from_the_headset_and_saved_in_the_rig_configuration() {
    let dir = tempfile::tempdir().unwrap();
    let script = dir.path().join("calibrate.toml");
    std::fs::write(&script, CALIBRATION_SCRIPT).unwrap();
    let config = dir.path().join("rig.toml");
    std::fs::write(&config, "name = \"lab\"\n").unwrap();
    let listen = format!("127.0.0.1:{}", free_port());
    let calibrate = Command::new(CREASE)
        .args([
            "teleop",
            "calibrate",
            "--listen",
            &listen,
            "--timeout",
            "8",
            "--config",
        ])
        .arg(&config)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(500));
    common::run_headset(&listen, &script);
    let out = calibrate.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("+x (right)") && stderr.contains("+y (away from you)"),
        "{stderr}"
    );
    let saved = std::fs::read_to_string(&config).unwrap();
    assert!(
        saved.contains("name = \"lab\"") && saved.contains("[calibration]"),
        "{saved}"
    );
    let fitted: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let expected = [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]];
    for (i, row) in expected.iter().enumerate() {
        for (j, v) in row.iter().enumerate() {
            let got = fitted["rotation"][i][j].as_f64().unwrap();
            assert!(
                (got - v).abs() < 1e-6,
                "rotation[{i}][{j}] = {got}: {fitted}"
            );
        }
    }
}
