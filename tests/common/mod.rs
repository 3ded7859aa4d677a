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
