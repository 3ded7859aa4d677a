//! End-to-end: `crease sim run` writes PNG frames per camera and a summary, and prints the score;
//! bad task names fail with a clear message.

use std::path::Path;
use std::process::Command;

fn crease() -> Command {
    Command::new(env!("CARGO_BIN_EXE_crease"))
}

fn png_size(path: &Path) -> (u32, u32) {
    let bytes = std::fs::read(path).unwrap();
    assert_eq!(
        &bytes[..8],
        b"\x89PNG\r\n\x1a\n",
        "{} is not a PNG",
        path.display()
    );
    let be = |o: usize| u32::from_be_bytes(bytes[o..o + 4].try_into().unwrap());
    (be(16), be(20))
}

#[test]
fn sim_run_writes_frames_and_a_summary_and_prints_the_score() {
    let out = tempfile::tempdir().unwrap();
    let result = crease()
        .args([
            "sim",
            "run",
            "--garment",
            "trousers",
            "--pref",
            "pref_1",
            "--seed",
            "0",
            "--image-size",
            "48",
            "--out",
        ])
        .arg(out.path())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&result.stdout);
    assert!(
        result.status.success(),
        "stdout: {stdout}\nstderr: {}",
        String::from_utf8_lossy(&result.stderr)
    );
    assert!(
        stdout.contains("score 1.000 for trousers/pref_1"),
        "{stdout}"
    );

    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.path().join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(summary["task"], "trousers/pref_1");
    assert_eq!(summary["score"], 1.0);
    assert_eq!(summary["end_reason"]["kind"], "completed");
    let steps = summary["steps"].as_array().unwrap();
    assert_eq!(steps.len(), 2);
    assert!(
        steps
            .iter()
            .all(|s| s["arms"][0]["picked"] == true && s["arms"][0]["placed"] == true),
        "{steps:?}"
    );

    // Trousers are single-arm: bird's-eye and right wrist cameras only. The loop runs at
    // 50 Hz, the cameras at 10 Hz from t = 0.
    let ticks = summary["ticks"].as_u64().unwrap() as usize;
    assert_eq!(summary["control_rate_hz"], 50.0);
    let seconds = summary["sim_seconds"].as_f64().unwrap();
    assert!(
        (ticks as f64 - seconds * 50.0).abs() < 0.5,
        "{ticks} ticks in {seconds} s"
    );
    let expected_frames = ticks.div_ceil(5);
    for camera in ["birdseye", "right_wrist"] {
        let dir = out.path().join(camera);
        let mut frames: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        frames.sort();
        assert_eq!(frames.len(), expected_frames, "{camera}");
        assert_eq!(summary["frames"][camera], expected_frames);
        assert_eq!(png_size(&frames[0]), (48, 48));
        // The scene changes over the episode.
        assert_ne!(
            std::fs::read(&frames[0]).unwrap(),
            std::fs::read(frames.last().unwrap()).unwrap()
        );
    }
    assert!(!out.path().join("left_wrist").exists());
}

#[test]
fn sim_run_names_an_unknown_garment_and_the_known_ones() {
    let out = tempfile::tempdir().unwrap();
    let result = crease()
        .args([
            "sim",
            "run",
            "--garment",
            "socks",
            "--pref",
            "pref_1",
            "--out",
        ])
        .arg(out.path())
        .output()
        .unwrap();
    assert!(!result.status.success());
    let stderr = String::from_utf8_lossy(&result.stderr);
    assert!(
        stderr.contains("no garment `socks`") && stderr.contains("tshirt"),
        "{stderr}"
    );
}

#[test]
fn sim_run_reports_an_invalid_garment_file_by_name() {
    let assets = tempfile::tempdir().unwrap();
    let garments = assets.path().join("garments");
    std::fs::create_dir(&garments).unwrap();
    let source = Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/garments/trousers.toml");
    let text = std::fs::read_to_string(source).unwrap().replacen(
        "pick = \"hem_left\"",
        "pick = \"knee\"",
        1,
    );
    std::fs::write(garments.join("trousers.toml"), text).unwrap();
    let out = tempfile::tempdir().unwrap();
    let result = crease()
        .args([
            "sim",
            "run",
            "--garment",
            "trousers",
            "--pref",
            "pref_1",
            "--assets",
        ])
        .arg(assets.path())
        .arg("--out")
        .arg(out.path())
        .output()
        .unwrap();
    assert!(!result.status.success());
    let stderr = String::from_utf8_lossy(&result.stderr);
    assert!(
        stderr.contains("trousers.toml")
            && stderr.contains("pref_1")
            && stderr.contains("unknown landmark `knee`"),
        "{stderr}"
    );
}
