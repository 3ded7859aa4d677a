//! Starting a Rerun viewer when none listens, so that *Stream to Rerun*, *Open in Rerun* and
//! `crease dataset rerun` work without a hand-started one.
//!
//! The viewer is the `rerun` executable of the `rerun-sdk` Python package whose version matches
//! the SDK crease links (`scripts/setup` installs it into the project's `.venv`). Rerun makes no
//! compatibility promise between versions, so another version is refused rather than started.

use std::fs::File;
use std::net::{SocketAddr, TcpStream};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};

/// Environment variable naming the viewer executable, overriding the search.
pub const VIEWER_ENV: &str = "CREASE_RERUN";

/// How long a starting viewer may take to listen (its first start unpacks and loads a lot).
const START_TIMEOUT: Duration = Duration::from_secs(30);

/// Whether something accepts connections on `address`.
pub fn listening(address: SocketAddr) -> bool {
    TcpStream::connect_timeout(&address, Duration::from_millis(300)).is_ok()
}

/// Makes sure a viewer listens on `address`: starts [`executable`] there when nothing does.
pub fn ensure_listening(address: SocketAddr) -> Result<()> {
    if listening(address) {
        return Ok(());
    }
    start(&executable(), address)
}

/// The viewer to start: `$CREASE_RERUN`, else the one `scripts/setup` installed next to the
/// project's Python, else `rerun` on the PATH.
pub fn executable() -> PathBuf {
    if let Some(path) = std::env::var_os(VIEWER_ENV) {
        return path.into();
    }
    option_env!("CREASE_PYTHON")
        .map(|python| Path::new(python).with_file_name("rerun"))
        .filter(|path| path.is_file())
        .unwrap_or_else(|| "rerun".into())
}

/// Starts `executable` as a viewer listening on `address` and waits until it does. The viewer
/// gets its own process group (it outlives crease, and a Ctrl-C in crease's terminal leaves
/// it open); its output goes to a log file named in any error.
fn start(executable: &Path, address: SocketAddr) -> Result<()> {
    check_version(executable)?;
    let log_path = std::env::temp_dir().join(format!("crease-rerun-viewer-{}.log", address.port()));
    let log = File::create(&log_path)
        .with_context(|| format!("creating the viewer's log {}", log_path.display()))?;
    let mut child = Command::new(executable)
        .args(["--port", &address.port().to_string(), "--expect-data-soon"])
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .process_group(0)
        .spawn()
        .with_context(|| format!("starting the Rerun viewer {}", executable.display()))?;
    let started = Instant::now();
    while !listening(address) {
        // The pip package's `rerun` may hand over to the viewer and exit 0; any other exit is
        // a failed start.
        if let Some(status) = child.try_wait()?
            && !status.success()
        {
            bail!(
                "the Rerun viewer {} exited at start ({status}); its output is in {}",
                executable.display(),
                log_path.display()
            );
        }
        if started.elapsed() > START_TIMEOUT {
            bail!(
                "started the Rerun viewer {}, but after {} s nothing listens on {address}; its \
                 output is in {}",
                executable.display(),
                START_TIMEOUT.as_secs(),
                log_path.display()
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    eprintln!(
        "started the Rerun viewer {} on {address}",
        executable.display()
    );
    Ok(())
}

/// Refuses a viewer missing or of another minor version than the SDK's, saying what to install.
fn check_version(executable: &Path) -> Result<()> {
    let sdk = re_sdk::build_info().version;
    let install = format!(
        "`bash scripts/setup` installs the matching viewer into .venv, or `pip install \
         rerun-sdk=={sdk}`; `{VIEWER_ENV}=PATH` names another executable"
    );
    let output = match Command::new(executable).arg("--version").output() {
        Ok(output) => output,
        Err(error) if error.kind() == std::io::ErrorKind::NotFound => {
            bail!(
                "no Rerun viewer is running, and there is none to start at {}: {install}",
                executable.display()
            )
        }
        Err(error) => {
            return Err(error)
                .with_context(|| format!("running {} --version", executable.display()));
        }
    };
    // `rerun-cli 0.36.3 (features...) [rustc ...] ...`
    let text = String::from_utf8_lossy(&output.stdout);
    let version = text.split_whitespace().nth(1).unwrap_or_default();
    let minor = |v: &str| v.split('.').take(2).collect::<Vec<_>>().join(".");
    if minor(version) != minor(&sdk.to_string()) {
        bail!(
            "{} is Rerun viewer {:?}, but crease streams with Rerun SDK {sdk}: {install}",
            executable.display(),
            text.trim()
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn free_address() -> SocketAddr {
        std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
    }

    /// A stand-in viewer script in `dir`: answers `--version` as `version`, then runs `body`.
    fn script(dir: &Path, version: &str, body: &str) -> PathBuf {
        let path = dir.join("rerun");
        let text = format!(
            "#!/bin/sh\nif [ \"$1\" = --version ]; then echo 'rerun-cli {version} (x)'; exit 0; fi\n{body}\n"
        );
        std::fs::write(&path, text).unwrap();
        std::fs::set_permissions(&path, std::os::unix::fs::PermissionsExt::from_mode(0o755))
            .unwrap();
        path
    }

    #[test]
    fn a_missing_viewer_is_named_with_what_to_install() {
        let error = start(Path::new("/nonexistent/rerun"), free_address()).unwrap_err();
        let text = format!("{error:#}");
        assert!(text.contains("/nonexistent/rerun"), "{text}");
        assert!(text.contains("pip install rerun-sdk==0.36"), "{text}");
    }

    #[test]
    fn a_viewer_of_another_version_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let viewer = script(dir.path(), "0.21.0", "exit 0");
        let text = format!("{:#}", start(&viewer, free_address()).unwrap_err());
        assert!(
            text.contains("0.21.0") && text.contains("SDK 0.36"),
            "{text}"
        );
    }

    #[test]
    fn a_viewer_that_fails_to_start_is_reported_with_its_log() {
        let dir = tempfile::tempdir().unwrap();
        let version = re_sdk::build_info().version.to_string();
        let viewer = script(dir.path(), &version, "echo 'no display' >&2; exit 3");
        let text = format!("{:#}", start(&viewer, free_address()).unwrap_err());
        assert!(text.contains("exited at start") && text.contains("crease-rerun-viewer-"));
    }

    #[test]
    fn setup_installs_the_viewer_of_the_sdk_version_crease_links() {
        let sdk = re_sdk::build_info().version.to_string();
        let setup = include_str!("../../scripts/setup");
        assert!(
            setup.contains(&format!("rerun_version=\"{sdk}\"")),
            "scripts/setup pins another rerun-sdk than {sdk}"
        );
    }
}
