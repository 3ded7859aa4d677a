//! Crash safety for real: `crease record bench` is killed with SIGKILL at random moments, and the
//! next start (and `crease dataset recover`) must salvage every episode to within one second of
//! the kill, as a file that reads end to end, with the catalog intact.

use std::collections::hash_map::RandomState;
use std::hash::{BuildHasher, Hasher};
use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use recorder::{Catalog, EpisodeReader, EpisodeStatus};

const TRIALS: usize = 20;

#[test]
fn a_recorder_killed_at_random_moments_loses_at_most_one_second() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = dir.path().join("dataset");
    let mut random = RandomState::new().build_hasher();
    let mut killed = Vec::new();
    for trial in 0..TRIALS {
        random.write_usize(trial);
        let delay = Duration::from_millis(150 + random.finish() % 2350);
        let mut child = Command::new(env!("CARGO_BIN_EXE_crease"))
            .args([
                "record",
                "bench",
                "--seconds",
                "30",
                "--width",
                "160",
                "--height",
                "120",
                "--dataset",
            ])
            .arg(&dataset)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        // The bench's clock starts just before it prints the episode's path.
        let mut stderr = BufReader::new(child.stderr.take().unwrap());
        let path = loop {
            let mut line = String::new();
            assert!(
                stderr.read_line(&mut line).unwrap() > 0,
                "the recorder exited before recording"
            );
            if let Some(path) = line.trim().strip_prefix("recording ") {
                break PathBuf::from(path);
            }
        };
        let started = Instant::now();
        std::thread::sleep(delay);
        let elapsed = started.elapsed();
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        killed.push((path, elapsed));
    }

    // The next start recovers automatically; `recover` then finds nothing left to do but reports.
    let output = Command::new(env!("CARGO_BIN_EXE_crease"))
        .args(["dataset", "recover", "--json"])
        .arg(&dataset)
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );

    let catalog = Catalog::open(dataset.join("catalog.sqlite")).unwrap();
    catalog.integrity_check().unwrap();
    let rows = catalog.episodes().unwrap();
    assert_eq!(
        rows.len(),
        TRIALS,
        "one row per recording, none lost or duplicated"
    );
    let mut worst = 0.0f64;
    for (path, elapsed) in &killed {
        let reader = EpisodeReader::open(path).unwrap_or_else(|e| panic!("{e}"));
        let last_state_s = reader
            .states()
            .last()
            .map_or(0.0, |s| s.time_ns as f64 * 1e-9);
        let lost = elapsed.as_secs_f64() - last_state_s;
        worst = worst.max(lost);
        assert!(
            lost <= 1.0,
            "{}: killed after {elapsed:?}, kept {last_state_s:.3} s",
            path.display()
        );
        let row = rows
            .iter()
            .find(|r| path.ends_with(&r.file))
            .expect("the episode has its row");
        assert_eq!(row.status, EpisodeStatus::Recovered, "{row:?}");
        let duration = row.duration_s.unwrap();
        assert!(
            (duration - reader.duration_s()).abs() < 1e-6,
            "{row:?} vs {}",
            reader.duration_s()
        );
        assert!(
            reader.frames("cam0").len() as f64 >= (last_state_s - 0.5) * 30.0 - 2.0,
            "frames kept up"
        );
    }
    eprintln!("{TRIALS} kills: worst loss {:.3} s", worst);
}
