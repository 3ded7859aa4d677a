//! What several end-to-end tests share: the binary, free ports, and a stand-in headset run.

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

/// The `crease` binary under test.
pub const CREASE: &str = env!("CARGO_BIN_EXE_crease");

/// The project's Python (`scripts/setup`'s `.venv`), as the build saw it.
pub fn python() -> PathBuf {
    std::env::var("CREASE_PYTHON")
        .unwrap_or_else(|_| env!("CREASE_PYTHON").to_string())
        .into()
}

/// The Rerun viewer and CLI `scripts/setup` installs next to that Python.
pub fn rerun() -> PathBuf {
    python().with_file_name("rerun")
}

/// A loopback port nothing listens on now.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The `crease quest-sim` script that engages the right hand and moves it 10 cm towards the
/// table centre, written into `dir`.
pub fn reach_right_script(dir: &Path) -> PathBuf {
    let path = dir.join("reach_right.toml");
    std::fs::write(&path, include_str!("reach_right.toml")).unwrap();
    path
}

/// Records `episodes` scripted simulator episodes of `garment`/`pref` into `dataset` with
/// `crease record sim`, `more` arguments after (`--seed`, `--image-size`); fails with crease's
/// error.
pub fn record_sim(dataset: &Path, garment: &str, pref: &str, episodes: u32, more: &[&str]) {
    let output = Command::new(CREASE)
        .args([
            "record",
            "sim",
            "--garment",
            garment,
            "--pref",
            pref,
            "--episodes",
        ])
        .arg(episodes.to_string())
        .arg("--dataset")
        .arg(dataset)
        .args(more)
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "crease record sim: {}",
        String::from_utf8_lossy(&output.stderr)
    );
}

/// Runs `crease quest-sim` with `script` against the endpoint at `listen`; its JSON summary.
pub fn run_headset(listen: &str, script: &Path) -> serde_json::Value {
    let headset = Command::new(CREASE)
        .args(["quest-sim", "--connect", listen, "--json", "--script"])
        .arg(script)
        .output()
        .unwrap();
    assert!(
        headset.status.success(),
        "{}",
        String::from_utf8_lossy(&headset.stderr)
    );
    serde_json::from_slice(&headset.stdout).unwrap()
}

/// Starts `crease teleop --headless` for 3.5 s on `rig` (the `--rig` value and any more
/// arguments), the endpoint on `listen`, recording into `dataset`; its summary is JSON.
pub fn spawn_teleop<S: AsRef<OsStr>>(
    rig: impl IntoIterator<Item = S>,
    listen: &str,
    dataset: &Path,
) -> Child {
    Command::new(CREASE)
        .args(["teleop", "--rig"])
        .args(rig)
        .args(["--listen", listen, "--headless", "--duration", "3.5"])
        .args(["--json", "--dataset"])
        .arg(dataset)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// Runs `crease teleop` on rig file `rig` (task trousers/pref_1, recording into `dir`) while
/// `crease quest-sim` reaches with the right hand; the teleop's JSON summary.
pub fn reach_right_on_rig_file(rig: &Path, dir: &Path) -> serde_json::Value {
    let script = reach_right_script(dir);
    let listen = format!("127.0.0.1:{}", free_port());
    let rig_args = [
        rig.as_os_str(),
        "--task".as_ref(),
        "trousers/pref_1".as_ref(),
    ];
    let teleop = spawn_teleop(rig_args, &listen, &dir.join("dataset"));
    std::thread::sleep(std::time::Duration::from_millis(700));
    run_headset(&listen, &script);
    let teleop = teleop.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&teleop.stderr);
    assert!(teleop.status.success(), "{stderr}");
    serde_json::from_slice(&teleop.stdout).unwrap()
}

/// Runs `crease rig check RIG --jog` and checks that it passed and that each arm went 1 cm out
/// and came back; the report of each arm.
pub fn rig_check_and_jog(rig: &Path) -> Vec<serde_json::Value> {
    let (ok, check) = crease_json(&[
        "rig".as_ref(),
        "check".as_ref(),
        rig.as_os_str(),
        "--jog".as_ref(),
        "--json".as_ref(),
    ]);
    assert!(ok, "{check}");
    let arms = check["arms"].as_array().unwrap().clone();
    for arm in &arms {
        let out = arm["jog"]["out_m"].as_f64().unwrap();
        assert!((0.008..0.012).contains(&out), "{arm}");
        assert!(arm["jog"]["back_m"].as_f64().unwrap() < 0.001, "{arm}");
    }
    arms
}

/// Runs `crease ARGS` and parses its JSON output; the exit status too.
pub fn crease_json(args: &[&std::ffi::OsStr]) -> (bool, serde_json::Value) {
    let out = Command::new(CREASE).args(args).output().unwrap();
    let json = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stderr)));
    (out.status.success(), json)
}

/// `crease eval` of `checkpoint` on trousers/pref_1, then `extra`.
pub fn eval_args<'a>(checkpoint: &'a str, extra: &[&'a str]) -> Vec<&'a str> {
    let mut args = vec![
        "eval",
        "--checkpoint",
        checkpoint,
        "--garment",
        "trousers",
        "--pref",
        "pref_1",
    ];
    args.extend(extra);
    args
}
