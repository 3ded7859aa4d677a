//! `crease dataset export --format lerobot` end to end on recorded simulator episodes, the
//! export imported back with `crease dataset import`, and the export loaded with LeRobot's own
//! `LeRobotDataset` (in its own environment, `.venv-lerobot`, which
//! `scripts/check-lerobot-export` creates and runs the ignored test with).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use serde_json::{Value, json};

use crate::common::CREASE;

fn crease(args: &[&str]) -> Output {
    Command::new(CREASE).args(args).output().unwrap()
}

fn ok(args: &[&str]) -> String {
    let output = crease(args);
    assert!(
        output.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    String::from_utf8(output.stdout).unwrap()
}

/// Two scripted pref_1 episodes of trousers at 32x32, the first labelled win, the second lose.
fn labelled_dataset(dir: &Path) -> (PathBuf, Vec<String>) {
    let dataset = dir.join("dataset");
    let data = dataset.to_str().unwrap();
    let more = ["--seed", "3", "--image-size", "32"];
    crate::common::record_sim(&dataset, "trousers", "pref_1", 2, &more);
    let listed: Value = serde_json::from_str(&ok(&["dataset", "ls", data, "--json"])).unwrap();
    let ids: Vec<String> = (listed.as_array().unwrap().iter())
        .map(|e| e["id"].as_str().unwrap().to_string())
        .collect();
    for (id, label) in ids.iter().zip(["--win", "--lose"]) {
        ok(&["dataset", "label", data, id, "--pref", "pref_1", label]);
    }
    (dataset, ids)
}

fn info(out: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("meta/info.json")).unwrap()).unwrap()
}

#[test]
fn recorded_episodes_export_with_their_labels_tasks_and_videos() {
    let dir = tempfile::tempdir().unwrap();
    let (dataset, _) = labelled_dataset(dir.path());
    let (data, out) = (dataset.to_str().unwrap(), dir.path().join("lerobot"));
    let printed = ok(&[
        "dataset",
        "export",
        data,
        "--out",
        out.to_str().unwrap(),
        "--pref",
        "pref_1",
    ]);
    assert!(printed.contains("exported 2 episodes"), "{printed}");
    assert!(
        printed.contains("task: legs first, then in half"),
        "{printed}"
    );
    let exported = info(&out);
    assert_eq!(exported["fps"], 10);
    assert_eq!(exported["total_episodes"], 2);
    let features = exported["features"].as_object().unwrap();
    let videos: Vec<&String> = features
        .keys()
        .filter(|k| features[*k]["dtype"] == "video")
        .collect();
    assert!(
        videos.contains(&&"observation.images.birdseye".to_string()),
        "{videos:?}"
    );
    for key in videos {
        assert_eq!(features[key]["shape"], json!([32, 32, 3]), "{key}");
        assert!(
            out.join(format!("videos/{key}/chunk-000/file-000.mp4"))
                .is_file()
        );
    }

    let wins = dir.path().join("wins");
    let printed = ok(&[
        "dataset",
        "export",
        data,
        "--out",
        wins.to_str().unwrap(),
        "--label",
        "win",
        "--fps",
        "5",
    ]);
    assert!(printed.contains("exported 1 episodes"), "{printed}");
    assert_eq!(info(&wins)["fps"], 5);

    // Bad input: an existing folder, a label filter that matches nothing, a wrong size.
    let again = crease(&["dataset", "export", data, "--out", out.to_str().unwrap()]);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("already exists"));
    let none = dir.path().join("none");
    let output = crease(&[
        "dataset",
        "export",
        data,
        "--out",
        none.to_str().unwrap(),
        "--pref",
        "pref_2",
        "--label",
        "win",
    ]);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("no complete or recovered episode is labelled win for pref_2"),
        "{stderr}"
    );
    assert!(!none.exists());
    let output = crease(&[
        "dataset",
        "export",
        data,
        "--out",
        "x",
        "--image-size",
        "32",
    ]);
    assert!(String::from_utf8_lossy(&output.stderr).contains("WxH"));
}

#[test]
fn an_export_imports_back_as_the_same_labelled_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let (dataset, ids) = labelled_dataset(dir.path());
    let out = dir.path().join("lerobot");
    let (data, lerobot) = (dataset.to_str().unwrap(), out.to_str().unwrap());
    ok(&[
        "dataset", "export", data, "--out", lerobot, "--pref", "pref_1",
    ]);
    let imported = dir.path().join("imported");
    let into = imported.to_str().unwrap();
    let printed = ok(&["dataset", "import", lerobot, "--dataset", into]);
    assert!(printed.contains("imported 2 episodes"), "{printed}");
    assert!(printed.contains("and 2 labels"), "{printed}");
    let listed = |dir: &str| -> Value {
        serde_json::from_str(&ok(&["dataset", "ls", dir, "--json"])).unwrap()
    };
    let (before, after) = (listed(data), listed(into));
    for key in ["id", "task", "source", "operator", "seed"] {
        let column = |v: &Value| {
            (v.as_array().unwrap().iter())
                .map(|e| e[key].clone())
                .collect::<Vec<_>>()
        };
        assert_eq!(column(&before), column(&after), "{key}");
    }
    let again = ok(&["dataset", "import", lerobot, "--dataset", into]);
    assert!(again.contains("imported 0 episodes"), "{again}");
    assert!(
        again.contains(&format!(
            "skipped 2 episodes already in the dataset: {}",
            ids.join(", ")
        )),
        "{again}"
    );

    // The imported episodes train as recorded ones do.
    let checkpoint = dir.path().join("run");
    let trained = crease(&[
        "train",
        "--dataset",
        into,
        "--method",
        "ddpm",
        "--pref",
        "pref_1",
        "--garment",
        "trousers",
        "--preset",
        "lite-lowdim",
        "--steps",
        "2",
        "--batch",
        "4",
        "--eval-every",
        "2",
        "--out",
        checkpoint.to_str().unwrap(),
    ]);
    assert!(
        trained.status.success(),
        "{}",
        String::from_utf8_lossy(&trained.stderr)
    );
    assert!(checkpoint.join("last/config.json").is_file());

    let refused = crease(&[
        "dataset",
        "import",
        dir.path().to_str().unwrap(),
        "--dataset",
        into,
    ]);
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success());
    assert!(stderr.contains("meta/info.json"), "{stderr}");
}

/// What crease's own reader gives for each episode at 10 Hz: states, actions and, for the
/// first, middle and last frame, every camera's image.
fn crease_reading(dataset: &Path, ids: &[String]) -> Value {
    let dataset = recorder::Dataset::open(dataset).unwrap();
    let episodes: Vec<Value> = (ids.iter())
        .map(|id| {
            let reader = dataset.open_episode(id).unwrap();
            let steps = reader.training_steps(10.0, None, 0).unwrap();
            let n = steps.steps.len();
            let mut images = serde_json::Map::new();
            for (c, camera) in steps.cameras.iter().enumerate() {
                let frames: serde_json::Map<String, Value> = ([0, n / 2, n - 1].iter())
                    .map(|&k| (k.to_string(), json!(steps.steps[k].images[c].data)))
                    .collect();
                images.insert(camera.clone(), Value::Object(frames));
            }
            json!({
                "states": steps.steps.iter().map(|s| s.state.to_vec()).collect::<Vec<_>>(),
                "actions": steps.steps.iter().map(|s| s.action.to_vec()).collect::<Vec<_>>(),
                "images": images,
            })
        })
        .collect();
    json!({"episodes": episodes, "task": "legs first, then in half"})
}

/// LeRobot reads every frame of the export as crease does. Needs `.venv-lerobot`:
/// `bash scripts/check-lerobot-export` creates it and runs this test.
#[test]
#[ignore = "needs LeRobot's environment (.venv-lerobot): run bash scripts/check-lerobot-export"]
fn lerobot_loads_every_frame_as_crease_reads_it() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let python = root.join(".venv-lerobot/bin/python");
    assert!(
        python.is_file(),
        "{} is missing: run bash scripts/check-lerobot-export",
        python.display()
    );
    let dir = tempfile::tempdir().unwrap();
    let (dataset, ids) = labelled_dataset(dir.path());
    let out = dir.path().join("lerobot");
    ok(&[
        "dataset",
        "export",
        dataset.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--pref",
        "pref_1",
    ]);
    let expected = dir.path().join("crease.json");
    std::fs::write(&expected, crease_reading(&dataset, &ids).to_string()).unwrap();
    let output = Command::new(&python)
        .arg(root.join("scripts/lerobot_check_export.py"))
        .args([&out, &expected])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    // The script prints what it compared; the test's output keeps it for the record.
    println!("{stdout}");
    let report: Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(report["frames"], report["expected_frames"]);
    assert_eq!(report["max_state_error"], 0.0);
    assert_eq!(report["max_action_error"], 0.0);
    // Mean absolute difference per pixel and channel, 0 to 255. At 32x32 it was 7.40 with the
    // QP range 4..24 and the same with 0..12: 4:2:0 chroma on small, sharp simulator images,
    // not quantisation.
    assert!(
        report["max_image_error"].as_f64().unwrap() < 10.0,
        "{report}"
    );
    assert_eq!(report["task"], "legs first, then in half");
}
