//! End-to-end: `crease fake-lite6` serves a controller that the Lite6 driver starts up, streams
//! servo targets to, and that faults on request with the controller's code; `crease teleop`
//! drives two of them from a rig file with `crease quest-sim` as the headset.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use drivers::RigFile;
use drivers::lite6_arm::SERVO_RATE_HZ;
use lite6::{BasePose, Endpoint, ErrorCode, Lite6Error, Session};
use rig::ArmSide;

use crate::common::{self, CREASE, crease_json};

/// Starts `crease fake-lite6` on free loopback ports with `extra` arguments; where it listens.
fn spawn_fake(extra: &[&str]) -> (Child, Endpoint) {
    let mut fake = Command::new(CREASE)
        .args([
            "fake-lite6",
            "--listen",
            "127.0.0.1:0",
            "--report-listen",
            "127.0.0.1:0",
        ])
        .args(extra)
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(fake.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    // "fake Lite6 controller: commands on A, reports on B"
    let addr = |after: &str| {
        let rest = &line[line.find(after).unwrap() + after.len()..];
        rest.split([',', '\n']).next().unwrap().parse().unwrap()
    };
    let endpoint = Endpoint {
        command: addr("commands on "),
        report: addr("reports on "),
        timeout: Duration::from_millis(500),
    };
    (fake, endpoint)
}

#[test]
fn the_driver_starts_up_streams_and_sees_the_injected_collision() {
    let (mut fake, endpoint) = spawn_fake(&["--error-after", "20:31", "--duration", "20"]);
    let mut session = Session::start(endpoint).unwrap();
    let start = session.client.tcp_pose().unwrap();
    let mut sent = 0;
    let error = loop {
        let mut pose = start;
        pose[2] += sent as f32 * 0.5;
        match session.client.servo_cartesian(pose) {
            Ok(()) => sent += 1,
            Err(error) => break error,
        }
        std::thread::sleep(Duration::from_millis(10));
        assert!(sent < 100, "no fault after {sent} commands");
    };
    assert!(
        matches!(
            error,
            Lite6Error::Fault {
                code: ErrorCode(31),
                ..
            }
        ),
        "{error}"
    );
    assert_eq!(sent, 19, "the 20th servo command carries the fault");
    let _ = fake.kill();
    let _ = fake.wait();
}

#[test]
fn a_headset_drives_two_fake_lite6_arms_from_a_rig_file_within_the_limits() {
    let dir = tempfile::tempdir().unwrap();
    let logs = [
        dir.path().join("left.jsonl"),
        dir.path().join("right.jsonl"),
    ];
    let fake = |log: &Path| spawn_fake(&["--duration", "8", "--log", log.to_str().unwrap()]);
    let ((mut left, left_at), (mut right, right_at)) = (fake(&logs[0]), fake(&logs[1]));
    let rig = dir.path().join("loopback.toml");
    std::fs::write(&rig, lite6::fake::loopback_rig_file(&left_at, &right_at)).unwrap();
    let file = RigFile::load(&rig).unwrap();
    let summary = common::reach_right_on_rig_file(&rig, dir.path());
    let travel = summary["right_arm_travel_m"].as_f64().unwrap();
    assert!(
        (0.06..0.13).contains(&travel),
        "right arm moved {travel} m: {summary}"
    );
    assert!(
        summary["left_arm_travel_m"].as_f64().unwrap() < 0.002,
        "{summary}"
    );
    assert_eq!(
        summary["score"],
        serde_json::Value::Null,
        "no simulator, no score"
    );
    let episode = recorder::EpisodeReader::open(summary["episode"].as_str().unwrap()).unwrap();
    assert_eq!(episode.meta().task, "trousers/pref_1");
    assert!(episode.meta().seed.is_none());

    for (fake, log, side) in [
        (&mut left, &logs[0], ArmSide::Left),
        (&mut right, &logs[1], ArmSide::Right),
    ] {
        assert!(fake.wait().unwrap().success());
        let limits = file.description.arms.get(side);
        // The demo file's bases face each other across the table.
        let base = BasePose {
            position: limits.base,
            yaw: if side == ArmSide::Left {
                0.0
            } else {
                std::f64::consts::PI
            },
        };
        let (min, max) = (limits.workspace.min, limits.workspace.max);
        let targets: Vec<[f64; 3]> = std::fs::read_to_string(log)
            .unwrap()
            .lines()
            .map(|line| {
                let record: serde_json::Value = serde_json::from_str(line).unwrap();
                let pose: [f32; 6] = serde_json::from_value(record["pose"].clone()).unwrap();
                base.to_table(pose).position
            })
            .collect();
        assert!(targets.len() > 100, "{} servo targets", targets.len());
        for target in &targets {
            for k in 0..3 {
                assert!(
                    (min[k] - 1e-4..=max[k] + 1e-4).contains(&target[k]),
                    "{target:?} outside the workspace {min:?}..{max:?}"
                );
            }
        }
        // The servo stream runs at 100 Hz: no step longer than the speed limit allows in 10 ms.
        let max_step = limits.limits.max_speed / SERVO_RATE_HZ;
        let largest = targets
            .windows(2)
            .map(|w| {
                (0..3)
                    .map(|k| (w[1][k] - w[0][k]).powi(2))
                    .sum::<f64>()
                    .sqrt()
            })
            .fold(0.0, f64::max);
        assert!(largest <= max_step + 1e-4, "a {largest} m servo step");
    }
}

/// Two `crease fake-lite6` processes for 30 s (the right one with `right_extra` arguments) and
/// a rig file for them in `dir`.
fn spawn_fake_pair(dir: &Path, right_extra: &[&str]) -> ([Child; 2], std::path::PathBuf) {
    let (left, left_at) = spawn_fake(&["--duration", "30"]);
    let right_args: Vec<&str> = ["--duration", "30"]
        .iter()
        .chain(right_extra)
        .copied()
        .collect();
    let (right, right_at) = spawn_fake(&right_args);
    let rig = dir.join("loopback.toml");
    std::fs::write(&rig, lite6::fake::loopback_rig_file(&left_at, &right_at)).unwrap();
    ([left, right], rig)
}

#[test]
fn rig_check_reads_and_jogs_both_fakes_and_rig_bench_measures_the_streaming() {
    let dir = tempfile::tempdir().unwrap();
    let (mut fakes, rig) = spawn_fake_pair(dir.path(), &[]);
    for arm in common::rig_check_and_jog(&rig) {
        assert_eq!(arm["problem"], serde_json::Value::Null, "{arm}");
    }
    let (ok, bench) = crease_json(&[
        "rig".as_ref(),
        "bench".as_ref(),
        "--rig".as_ref(),
        rig.as_os_str(),
        "--duration".as_ref(),
        "1".as_ref(),
        "--json".as_ref(),
    ]);
    assert!(ok, "{bench}");
    for arm in bench["arms"].as_array().unwrap() {
        assert!(arm["commands_per_s"].as_f64().unwrap() > 60.0, "{arm}");
        assert!(arm["largest_step_m"].as_f64().unwrap() <= arm["step_limit_m"].as_f64().unwrap());
    }
    for fake in &mut fakes {
        let _ = (fake.kill(), fake.wait());
    }
}

#[test]
fn rig_check_names_a_controller_that_is_not_a_lite6_and_fails() {
    let dir = tempfile::tempdir().unwrap();
    let (mut fakes, rig) = spawn_fake_pair(dir.path(), &["--version", "6,2,UF1200,AC1300,v1.9.0"]);
    let (ok, check) = crease_json(&[
        "rig".as_ref(),
        "check".as_ref(),
        rig.as_os_str(),
        "--json".as_ref(),
    ]);
    assert!(!ok, "a rig with a device not ready fails the check");
    assert_eq!(check["arms"][0]["problem"], serde_json::Value::Null);
    let problem = check["arms"][1]["problem"].as_str().unwrap();
    assert!(problem.contains("not a Lite6 or an xArm"), "{problem}");
    for fake in &mut fakes {
        let _ = (fake.kill(), fake.wait());
    }
}

/// Runs `crease ARGS`, failing with its stderr if it fails.
fn crease(args: &[&std::ffi::OsStr]) {
    let out = Command::new(CREASE).args(args).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn a_checkpoint_rolls_out_on_two_fake_arms_with_replayed_cameras() {
    let dir = tempfile::tempdir().unwrap();
    let os = |s: &str| std::ffi::OsString::from(s);
    let (source, checkpoints) = (dir.path().join("source"), dir.path().join("checkpoints"));
    crease(&[
        &os("record"),
        &os("sim"),
        &os("--garment"),
        &os("trousers"),
        &os("--pref"),
        &os("pref_1"),
        &os("--episodes"),
        &os("1"),
        &os("--dataset"),
        source.as_os_str(),
    ]);
    crease(&[
        &os("train"),
        &os("--dataset"),
        source.as_os_str(),
        &os("--method"),
        &os("ddpm"),
        &os("--pref"),
        &os("pref_1"),
        &os("--preset"),
        &os("lite"),
        &os("--steps"),
        &os("2"),
        &os("--batch"),
        &os("4"),
        &os("--eval-every"),
        &os("2"),
        &os("--out"),
        checkpoints.as_os_str(),
    ]);
    let (mut fakes, rig) = spawn_fake_pair(dir.path(), &[]);
    let episode = std::fs::read_dir(source.join("episodes"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    let mut text = std::fs::read_to_string(&rig).unwrap();
    for (camera, mount) in [("birdseye", "birds_eye"), ("right_wrist", "right_wrist")] {
        text += &format!(
            "\n[[cameras]]\nname = \"{camera}\"\nmount = \"{mount}\"\nsize = [96, 96]\n\
             replay = {{ episode = \"{}\", camera = \"{camera}\" }}\n",
            episode.display()
        );
    }
    std::fs::write(&rig, text).unwrap();
    let output = dir.path().join("rollouts");
    let (ok, rollout) = crease_json(&[
        &os("rollout"),
        &os("--rig"),
        rig.as_os_str(),
        &os("--task"),
        &os("trousers/pref_1"),
        &os("--checkpoint"),
        checkpoints.join("best").as_os_str(),
        &os("--duration"),
        &os("4"),
        &os("--dataset"),
        output.as_os_str(),
        &os("--json"),
    ]);
    assert!(ok, "{rollout}");
    assert_eq!(
        rollout["policy_error"],
        serde_json::Value::Null,
        "{rollout}"
    );
    assert!(rollout["chunks"].as_u64().unwrap() >= 1, "{rollout}");
    assert!(rollout["ticks"].as_u64().unwrap() >= 150, "{rollout}");
    let reader = recorder::EpisodeReader::open(rollout["episode"].as_str().unwrap()).unwrap();
    assert_eq!(reader.meta().source, recorder::EpisodeSource::Rollout);
    assert_eq!(reader.cameras(), ["birdseye", "right_wrist"]);
    // The policy's predictions are recorded as on the simulated rig and in the window.
    let recorded = reader.message_counts()["/policy/action_chunk"];
    assert!(
        recorded >= 1 && recorded as u64 <= rollout["chunks"].as_u64().unwrap(),
        "{recorded} chunks recorded: {rollout}"
    );
    // The preference rolled out for is known to the catalog, so the episode can be labelled.
    let catalog = recorder::Dataset::open(&output).unwrap();
    let known = catalog.catalog().preferences("trousers").unwrap();
    assert!(known.iter().any(|p| p.name == "pref_1"), "{known:?}");

    // The same checkpoint served from "another machine": the rollout asks it for each chunk.
    let mut server = Command::new(CREASE)
        .args(["policy", "serve", "--listen", "127.0.0.1:0", "--checkpoint"])
        .arg(checkpoints.join("best"))
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut greeting = String::new();
    let mut stderr = std::io::BufReader::new(server.stderr.take().unwrap());
    std::io::BufRead::read_line(&mut stderr, &mut greeting).unwrap();
    let address = greeting.trim().rsplit(' ').next().unwrap().to_string();
    let served = |deadline_ms: &str| {
        crease_json(&[
            &os("rollout"),
            &os("--rig"),
            rig.as_os_str(),
            &os("--task"),
            &os("trousers/pref_1"),
            &os("--policy"),
            &os(&address),
            // Generous: the server shares this loaded host's two cores.
            &os("--policy-deadline-ms"),
            &os(deadline_ms),
            &os("--duration"),
            &os("4"),
            &os("--dataset"),
            output.as_os_str(),
            &os("--json"),
        ])
    };
    let (ok, remote) = served("60000");
    assert!(ok, "{greeting}{remote}");
    assert_eq!(remote["policy_error"], serde_json::Value::Null, "{remote}");
    assert!(remote["chunks"].as_u64().unwrap() >= 1, "{remote}");
    // A server slower than the deadline stops the policy; the arms hold and the run says why.
    let (_, late) = served("1");
    let error = late["policy_error"].as_str().unwrap_or_default();
    assert!(error.contains("no answer within the deadline"), "{late}");
    assert_eq!(late["chunks"], 0, "{late}");
    let _ = (server.kill(), server.wait());
    for fake in &mut fakes {
        let _ = (fake.kill(), fake.wait());
    }
}
