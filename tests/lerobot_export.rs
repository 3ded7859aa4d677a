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

/// Two scripted pref_1 episodes of trousers at `size`x`size`, the first labelled win, the second
/// lose.
fn labelled_dataset(dir: &Path, size: u32) -> (PathBuf, Vec<String>) {
    let dataset = dir.join("dataset");
    let data = dataset.to_str().unwrap();
    let size = size.to_string();
    let more = ["--seed", "3", "--image-size", &size];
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

/// [`labelled_dataset`] exported with `crease dataset export` and `options` into `DIR/lerobot`.
fn exported(dir: &Path, size: u32, options: &[&str]) -> (PathBuf, Vec<String>, PathBuf) {
    let (dataset, ids) = labelled_dataset(dir, size);
    let out = dir.join("lerobot");
    let mut args = vec!["dataset", "export", dataset.to_str().unwrap()];
    args.extend(["--out", out.to_str().unwrap()]);
    args.extend(options);
    ok(&args);
    (dataset, ids, out)
}

fn info(out: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("meta/info.json")).unwrap()).unwrap()
}

#[test]
fn recorded_episodes_export_with_their_labels_tasks_and_videos() {
    let dir = tempfile::tempdir().unwrap();
    let (dataset, _) = labelled_dataset(dir.path(), 32);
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
        "--no-landmarks",
    ]);
    assert!(printed.contains("exported 1 episodes"), "{printed}");
    assert_eq!(info(&wins)["fps"], 5);
    let landmarks = |out: &Path| {
        info(out)["features"]
            .get("observation.environment_state")
            .is_some()
    };
    assert!(
        landmarks(&out) && !landmarks(&wins),
        "--no-landmarks leaves them out"
    );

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
    let (dataset, ids, out) = exported(dir.path(), 32, &["--pref", "pref_1"]);
    let (data, lerobot) = (dataset.to_str().unwrap(), out.to_str().unwrap());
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
    ok(&two_ddpm_steps(
        into,
        "trousers/pref_1",
        "lite-lowdim",
        &checkpoint,
    ));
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

/// `crease train` arguments: two DDPM steps of `preset` on `dataset`'s episodes of `task`
/// (GARMENT/PREFERENCE), into `out`.
fn two_ddpm_steps<'a>(
    dataset: &'a str,
    task: &'a str,
    preset: &'a str,
    out: &'a Path,
) -> Vec<&'a str> {
    let (garment, pref) = task.split_once('/').expect("a task is GARMENT/PREFERENCE");
    let out = out.to_str().unwrap();
    vec![
        "train",
        "--dataset",
        dataset,
        "--method",
        "ddpm",
        "--pref",
        pref,
        "--garment",
        garment,
        "--preset",
        preset,
        "--steps",
        "2",
        "--batch",
        "4",
        "--eval-every",
        "2",
        "--out",
        out,
    ]
}

/// The repository's folder.
fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// LeRobot's environment: `$CREASE_LEROBOT_VENV` (which `scripts/lerobot-env` sets for the
/// version it checks), else `.venv-lerobot`.
fn lerobot_venv() -> PathBuf {
    let root = repo_root();
    let venv = std::env::var_os("CREASE_LEROBOT_VENV")
        .map_or_else(|| root.join(".venv-lerobot"), PathBuf::from);
    assert!(
        venv.join("bin/python").is_file(),
        "{} is missing: run bash scripts/check-lerobot-export",
        venv.display()
    );
    venv
}

/// Runs `scripts/SCRIPT` with LeRobot's Python and `args`; its last line of output, as JSON.
fn lerobot_script(script: &str, args: &[&Path]) -> Value {
    let root = repo_root();
    let output = Command::new(lerobot_venv().join("bin/python"))
        .arg(root.join("scripts").join(script))
        .args(args)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "{stdout}\n{stderr}");
    // The script says what it compared; the test's output keeps it for the record.
    println!("{stdout}");
    serde_json::from_str(stdout.lines().last().unwrap()).unwrap()
}

/// A policy `lerobot-train` trained a few steps on crease's export acts in crease as it does in
/// LeRobot: the same chunk from the same observation and starting noise, and it runs a
/// simulated rollout. Needs `.venv-lerobot`: `bash scripts/check-lerobot-export` runs this too.
#[test]
#[ignore = "needs LeRobot's environment (.venv-lerobot): run bash scripts/check-lerobot-export"]
fn lerobot_policy_acts_in_crease_as_in_lerobot() {
    let venv = lerobot_venv().join("bin");
    let dir = tempfile::tempdir().unwrap();
    // 96x96 with LeRobot's default 84x84 crop: the trunk's feature map is 3x3, so the keypoints
    // depend on the images (at 32x32 it is one pixel, and they do not).
    let (dataset, ids, export) = exported(dir.path(), 96, &["--no-landmarks"]);
    let run = dir.path().join("run");
    let trained = Command::new(venv.join("lerobot-train"))
        .args([
            "--policy.type=diffusion",
            "--dataset.repo_id=local/crease",
            "--dataset.video_backend=pyav",
        ])
        .arg(format!("--dataset.root={}", export.display()))
        .arg(format!("--output_dir={}", run.display()))
        .args([
            "--steps=3",
            "--batch_size=2",
            "--num_workers=0",
            "--policy.device=cpu",
        ])
        .args([
            // Flags both 0.4 and 0.7 take (0.7 renamed the logging and evaluation ones, whose
            // defaults log nowhere and evaluate past 3 steps).
            "--policy.push_to_hub=false",
            "--save_freq=3",
        ])
        .args([
            "--policy.noise_scheduler_type=DDIM",
            "--policy.num_inference_steps=10",
        ])
        .arg("--policy.down_dims=[32,64]")
        // Each version's defaults (0.4: GroupNorm, 84x84 crops; 0.7: BatchNorm, no crops), bar
        // the ImageNet weights 0.7 starts from, which need the network.
        .arg("--policy.pretrained_backbone_weights=null")
        .env("HF_HUB_OFFLINE", "1")
        .env("HF_LEROBOT_HOME", dir.path().join("home"))
        .output()
        .unwrap();
    assert!(
        trained.status.success(),
        "{}",
        String::from_utf8_lossy(&trained.stderr)
    );
    let checkpoint = run.join("checkpoints/000003/pretrained_model");

    // One recorded observation, and starting noise, for both programs.
    let (policy, info) = policy::checkpoint::load(&checkpoint, policy::tch::Device::Cpu).unwrap();
    let reader = recorder::Dataset::open(&dataset)
        .unwrap()
        .open_episode(&ids[0])
        .unwrap();
    let steps = reader.training_steps(10.0, None, 0).unwrap();
    let step = &steps.steps[5];
    let images: Vec<policy::diffusion_policy::Image> = (info.policy.cameras().iter())
        .map(|camera| {
            let index = steps.cameras.iter().position(|c| c == camera).unwrap();
            let image = &step.images[index];
            policy::diffusion_policy::Image {
                width: image.width as usize,
                height: image.height as usize,
                rgb: image.data.clone(),
            }
        })
        .collect();
    let observation = policy::diffusion_policy::ObservationStep {
        state: step.state.iter().map(|&v| v as f64).collect(),
        images: images.clone(),
    };
    policy::tch::manual_seed(7);
    let noise = policy::tch::Tensor::randn(
        [1, info.policy.horizon as i64, info.policy.action_dim as i64],
        (policy::tch::Kind::Float, policy::tch::Device::Cpu),
    );
    let crease_actions = policy
        .act_from_noise(&[observation.clone(), observation.clone()], noise.copy())
        .unwrap();
    let noise_values: Vec<f32> = Vec::try_from(noise.flatten(0, -1)).unwrap();
    let cameras: serde_json::Map<String, Value> = (info.policy.cameras().iter().zip(&images))
        .map(|(camera, image)| {
            let value = json!({"width": image.width, "height": image.height, "rgb": image.rgb});
            (format!("observation.images.{camera}"), value)
        })
        .collect();
    let observation_file = dir.path().join("observation.json");
    let shaped: Vec<Vec<f32>> = noise_values
        .chunks(info.policy.action_dim)
        .map(<[f32]>::to_vec)
        .collect();
    let written = json!({"state": observation.state, "images": cameras, "noise": [shaped]});
    std::fs::write(&observation_file, written.to_string()).unwrap();
    let lerobot = lerobot_script("lerobot_check_policy.py", &[&checkpoint, &observation_file]);
    let lerobot_actions = lerobot["actions"].as_array().unwrap();
    assert_eq!(lerobot_actions.len(), crease_actions.len());
    let mut largest = 0.0f64;
    for (theirs, ours) in lerobot_actions.iter().zip(&crease_actions) {
        for (a, b) in theirs.as_array().unwrap().iter().zip(ours) {
            largest = largest.max((a.as_f64().unwrap() - b).abs());
        }
    }
    println!(
        "LeRobot {}: largest difference of {} actions x 10: {largest:e}",
        lerobot["lerobot"],
        crease_actions.len()
    );
    assert!(
        largest < 1e-4,
        "crease's actions differ from LeRobot's by up to {largest}"
    );

    // Recorded in the dataset's catalog, it is listed as the window lists checkpoints.
    let data = dataset.to_str().unwrap();
    let listed = ok(&[
        "dataset",
        "checkpoints",
        data,
        "--add",
        checkpoint.to_str().unwrap(),
        "--garment",
        "trousers",
        "--json",
    ]);
    let rows: Value = serde_json::from_str(&listed).unwrap();
    assert_eq!(rows[0]["preset"], "lerobot-diffusion", "{listed}");
    assert_eq!(rows[0]["step"], 3, "{listed}");

    // It drives the simulated rig.
    let drives = |checkpoint: &str| {
        let evaluated = ok(&crate::common::eval_args(checkpoint, &["--runs", "1"]));
        assert!(evaluated.contains("over 1 runs"), "{evaluated}");
    };
    drives(checkpoint.to_str().unwrap());

    // It teaches a one-step student as crease's own policies do, and the student drives too.
    let student = dir.path().join("student");
    let teacher = checkpoint.to_str().unwrap();
    ok(&[
        "distill",
        "--dataset",
        data,
        "--teacher",
        teacher,
        "--pref",
        "pref_1",
        "--steps",
        "2",
        "--batch",
        "2",
        "--eval-every",
        "2",
        "--out",
        student.to_str().unwrap(),
    ]);
    let best = student.join("best");
    let info = policy::checkpoint::read_info(&best).unwrap();
    assert_eq!(info.policy.diffusion.distilled_steps, Some(1));
    assert_eq!(info.training.reference.as_deref(), Some(teacher));
    drives(best.to_str().unwrap());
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
    let dir = tempfile::tempdir().unwrap();
    let (dataset, ids, out) = exported(dir.path(), 32, &["--pref", "pref_1"]);
    let expected = dir.path().join("crease.json");
    std::fs::write(&expected, crease_reading(&dataset, &ids).to_string()).unwrap();
    let report = lerobot_script("lerobot_check_export.py", &[&out, &expected]);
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

/// A dataset LeRobot's own `LeRobotDataset.create` wrote for a 14-joint robot, with its own key
/// names, imports with a mapping file as that robot's numbers, is labelled and trains a crease
/// policy of its shapes, which refuses to drive crease's arms. Needs LeRobot's environment:
/// `bash scripts/check-lerobot-export` runs this too.
#[test]
#[ignore = "needs LeRobot's environment (.venv-lerobot): run bash scripts/check-lerobot-export"]
fn a_lerobot_dataset_of_another_robot_imports_with_a_mapping_and_trains() {
    let dir = tempfile::tempdir().unwrap();
    let source = dir.path().join("aloha");
    let written = lerobot_script("lerobot_make_dataset.py", &[&source]);
    let (lerobot, imported) = (source.to_str().unwrap(), dir.path().join("imported"));
    let into = imported.to_str().unwrap();
    let import = |extra: &[&str]| {
        let base = [
            "dataset",
            "import",
            lerobot,
            "--dataset",
            into,
            "--task",
            "towel/half",
        ];
        crease(&[&base[..], extra].concat())
    };
    // Its own key names: without a mapping, crease says which it looked for and what there is.
    let unmapped = import(&[]);
    let stderr = String::from_utf8_lossy(&unmapped.stderr);
    assert!(
        stderr.contains("the state is `observation.state`"),
        "{stderr}"
    );
    assert!(stderr.contains("observation.qpos"), "{stderr}");

    let mapping = dir.path().join("mapping.toml");
    let text = "state = \"observation.qpos\"\n[cameras]\ntop = \"observation.images.cam_high\"\n";
    std::fs::write(&mapping, text).unwrap();
    let mapped = import(&["--mapping", mapping.to_str().unwrap()]);
    let printed = String::from_utf8_lossy(&mapped.stdout);
    assert!(
        mapped.status.success(),
        "{}",
        String::from_utf8_lossy(&mapped.stderr)
    );
    assert!(
        printed.contains("imported 2 episodes (30 frames, cameras top)"),
        "{printed}"
    );
    let ids: Vec<String> = (serde_json::from_str::<Value>(&ok(&["dataset", "ls", into, "--json"]))
        .unwrap()
        .as_array()
        .unwrap()
        .iter())
    .map(|e| e["id"].as_str().unwrap().to_string())
    .collect();
    let reading = crease_reading(&imported, &ids);
    for (ours, theirs) in reading["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .zip(written["episodes"].as_array().unwrap())
    {
        for key in ["states", "actions"] {
            assert_eq!(
                float32s(&ours[key]),
                float32s(&theirs[key]),
                "{key}, exactly"
            );
        }
        // Its AV1 video (LeRobot's default codec) decodes to each frame's grey level.
        for (frame, pixels) in ours["images"]["top"].as_object().unwrap() {
            let level = theirs["levels"][frame.parse::<usize>().unwrap()]
                .as_f64()
                .unwrap();
            let pixels = float32s(pixels);
            let mean = pixels.iter().sum::<f32>() as f64 / pixels.len() as f64;
            assert!(
                (mean - level).abs() < 4.0,
                "frame {frame}: {mean} for {level}"
            );
        }
    }
    let shown = ok(&["dataset", "show", into, &ids[0]]);
    assert!(shown.contains("aloha"), "{shown}");

    ok(&["dataset", "label", into, &ids[0], "--pref", "half", "--win"]);
    let run = dir.path().join("run");
    ok(&two_ddpm_steps(into, "towel/half", "lite", &run));
    let config: Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("last/config.json")).unwrap())
            .unwrap();
    assert_eq!(config["policy"]["action_dim"], 14);
    assert_eq!(config["policy"]["robot"], "aloha");
    let best = run.join("best");
    let eval = [
        "eval",
        "--checkpoint",
        best.to_str().unwrap(),
        "--garment",
        "trousers",
    ];
    let refused = crease(&[&eval[..], &["--pref", "pref_1", "--runs", "1"]].concat());
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success());
    assert!(
        stderr.contains("learnt robot aloha's state and action"),
        "{stderr}"
    );
}

/// Every number of nested JSON arrays, as the f32 it was written from.
fn float32s(value: &Value) -> Vec<f32> {
    match value {
        Value::Array(items) => items.iter().flat_map(float32s).collect(),
        number => vec![number.as_f64().unwrap() as f32],
    }
}
