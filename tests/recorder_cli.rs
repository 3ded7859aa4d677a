//! `crease dataset ...` and `crease record ...` end to end, including bad input: a truncated
//! episode, a missing one, a catalog from a newer crease and an unknown preference.

use std::path::Path;
use std::process::{Command, Output};

fn crease(args: &[&str], dataset: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_crease"))
        .args(args)
        .arg(dataset)
        .output()
        .unwrap()
}

fn crease_on(dataset: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_crease"))
        .args(&args[..2])
        .arg(dataset)
        .args(&args[2..])
        .output()
        .unwrap()
}

fn ok(output: Output) -> String {
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    String::from_utf8(output.stdout).unwrap()
}

fn failure(output: Output) -> String {
    assert!(
        !output.status.success(),
        "expected a failure: {}",
        String::from_utf8_lossy(&output.stdout)
    );
    String::from_utf8(output.stderr).unwrap()
}

fn episode_ids(dataset: &Path) -> Vec<String> {
    let listing: serde_json::Value =
        serde_json::from_str(&ok(crease(&["dataset", "ls", "--json"], dataset))).unwrap();
    listing
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["id"].as_str().unwrap().to_string())
        .collect()
}

#[test]
fn sim_episodes_are_listed_shown_labelled_and_counted() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = dir.path().join("ds");
    ok(crease(
        &[
            "record",
            "sim",
            "--garment",
            "sleeves",
            "--pref",
            "pref_2",
            "--episodes",
            "2",
            "--seed",
            "5",
            "--dataset",
        ],
        &dataset,
    ));
    let ids = episode_ids(&dataset);
    assert_eq!(ids.len(), 2);
    assert!(ids[0] < ids[1], "ids sort by start time");

    let show: serde_json::Value = serde_json::from_str(&ok(crease_on(
        &dataset,
        &["dataset", "show", &ids[1], "--json"],
    )))
    .unwrap();
    assert_eq!(show["episode"]["status"], "complete");
    assert_eq!(show["episode"]["seed"], 6);
    // The catalog keeps the simulator's score of the outcome, which `ls` lists.
    let score = show["episode"]["score"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&score), "{score}");
    let listing = ok(crease(&["dataset", "ls"], &dataset));
    assert!(
        listing.lines().next().unwrap().ends_with("score"),
        "{listing}"
    );
    assert!(listing.contains(&format!("{score:.2}")), "{listing}");
    assert_eq!(show["metadata"]["preference"], "pref_2");
    assert!(
        show["channels"]
            .as_array()
            .unwrap()
            .iter()
            .any(|c| c["topic"] == "/camera/birdseye")
    );

    ok(crease_on(
        &dataset,
        &["dataset", "label", &ids[0], "--pref", "pref_2", "--win"],
    ));
    ok(crease_on(
        &dataset,
        &[
            "dataset",
            "label",
            &ids[0],
            "--pref",
            "pref_2",
            "--lose",
            "--annotator",
            "bob",
        ],
    ));
    ok(crease_on(
        &dataset,
        &["dataset", "label", &ids[1], "--pref", "pref_1", "--lose"],
    ));
    let error = failure(crease_on(
        &dataset,
        &["dataset", "label", &ids[1], "--pref", "legs_first", "--win"],
    ));
    assert!(
        error.contains("\"legs_first\"") && error.contains("pref_1, pref_2, pref_3"),
        "{error}"
    );
    let error = failure(crease_on(
        &dataset,
        &["dataset", "label", "nope", "--pref", "pref_1", "--win"],
    ));
    assert!(error.contains("\"nope\""), "{error}");

    let stats: serde_json::Value =
        serde_json::from_str(&ok(crease(&["dataset", "stats", "--json"], &dataset))).unwrap();
    assert_eq!(stats["episodes"], 2);
    assert_eq!(stats["by_status"]["complete"], 2);
    assert_eq!(
        stats["labels"]["sleeves/pref_2"],
        serde_json::json!({"lose": 1}),
        "the relabel counts"
    );
    assert_eq!(
        stats["labels"]["sleeves/pref_1"],
        serde_json::json!({"lose": 1})
    );
    let show: serde_json::Value = serde_json::from_str(&ok(crease_on(
        &dataset,
        &["dataset", "show", &ids[0], "--json"],
    )))
    .unwrap();
    assert_eq!(
        show["labels"].as_array().unwrap().len(),
        2,
        "relabelling keeps history"
    );

    // A retraction leaves no label and is the history's third entry; a second one is refused.
    let retract = ["dataset", "label", &ids[0], "--pref", "pref_2", "--retract"];
    ok(crease_on(&dataset, &retract));
    let error = failure(crease_on(&dataset, &retract));
    assert!(
        error.contains("has no label for \"pref_2\" to retract"),
        "{error}"
    );
    let stats: serde_json::Value =
        serde_json::from_str(&ok(crease(&["dataset", "stats", "--json"], &dataset))).unwrap();
    assert!(stats["labels"].get("sleeves/pref_2").is_none(), "{stats}");
    let show: serde_json::Value = serde_json::from_str(&ok(crease_on(
        &dataset,
        &["dataset", "show", &ids[0], "--json"],
    )))
    .unwrap();
    assert_eq!(show["labels"][2]["change"], "retracted");
}

/// Records one scripted trousers/pref_1 episode into `dataset`; its id.
fn record_one_episode(dataset: &Path) -> String {
    crate::common::record_sim(dataset, "trousers", "pref_1", 1, &[]);
    episode_ids(dataset).remove(0)
}

#[test]
fn dataset_rerun_starts_a_viewer_when_none_listens_and_streams_the_episode_to_it() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = dir.path().join("ds");
    let id = record_one_episode(&dataset);
    // The real viewer, saving what it receives instead of opening a window (tests have no
    // display); it writes its pid so the test can close it.
    let (pid, received) = (
        dir.path().join("viewer.pid"),
        dir.path().join("received.rrd"),
    );
    let viewer = dir.path().join("viewer.sh");
    std::fs::write(
        &viewer,
        format!(
            "#!/bin/sh\necho $$ > {}\nexec {} --save {} \"$@\"\n",
            pid.display(),
            crate::common::rerun().display(),
            received.display()
        ),
    )
    .unwrap();
    std::fs::set_permissions(&viewer, std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
    let address = format!("127.0.0.1:{}", crate::common::free_port());
    let output = Command::new(env!("CARGO_BIN_EXE_crease"))
        .args(["dataset", "rerun"])
        .arg(&dataset)
        .args([id.as_str(), "--viewer", address.as_str()])
        .env("CREASE_RERUN", &viewer)
        .output()
        .unwrap();
    // crease gave the viewer its own process group: the pip launcher and the viewer it runs.
    let close_viewer = || {
        let pid = std::fs::read_to_string(&pid).unwrap_or_default();
        let group = format!("-{}", pid.trim());
        let _ = Command::new("kill").args(["--", &group]).status();
    };
    let stderr = String::from_utf8_lossy(&output.stderr).to_string();
    if !output.status.success() {
        close_viewer();
        panic!("{stderr}");
    }
    assert!(stderr.contains(&format!(
        "sent episode {id} to the Rerun viewer on {address}"
    )));
    // The viewer saves as it receives: wait until the cameras are in its file.
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    let printed = loop {
        let printed = Command::new(crate::common::rerun())
            .args(["rrd", "print"])
            .arg(&received)
            .output()
            .map(|o| String::from_utf8_lossy(&o.stdout).to_string())
            .unwrap_or_default();
        if printed.contains("camera/birdseye") || std::time::Instant::now() > deadline {
            break printed;
        }
        std::thread::sleep(std::time::Duration::from_millis(300));
    };
    close_viewer();
    assert!(printed.contains("camera/birdseye"), "{printed}");
}

#[test]
fn an_episode_opens_in_rerun_as_an_rrd_file() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = dir.path().join("ds");
    let id = &record_one_episode(&dataset);
    let rrd = dir.path().join("episode.rrd");
    let rrd_arg = rrd.display().to_string();
    let stderr = String::from_utf8(
        crease_on(&dataset, &["dataset", "rerun", id, "--save", &rrd_arg]).stderr,
    )
    .unwrap();
    assert!(stderr.contains("open it with `rerun"), "{stderr}");
    let bytes = std::fs::read(&rrd).unwrap();
    assert_eq!(&bytes[..4], b"RRF2");
    // Every camera frame of the episode is in it, still JPEG: far more than the states alone.
    let episode = std::fs::read_dir(dataset.join("episodes"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    let mcap = std::fs::metadata(episode).unwrap().len();
    assert!(
        bytes.len() as u64 > mcap / 2,
        "{} bytes of rrd for {mcap} bytes of MCAP",
        bytes.len()
    );
}

#[test]
fn broken_files_and_a_newer_catalog_give_clear_errors_and_keep_everything() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = dir.path().join("ds");
    for _ in 0..3 {
        ok(crease(
            &[
                "record",
                "bench",
                "--seconds",
                "0.5",
                "--width",
                "64",
                "--height",
                "48",
                "--json",
                "--dataset",
            ],
            &dataset,
        ));
    }
    let ids = episode_ids(&dataset);
    let file = |id: &str| dataset.join("episodes").join(format!("{id}.mcap"));
    // Truncated, missing, scrambled.
    let bytes = std::fs::read(file(&ids[0])).unwrap();
    std::fs::write(file(&ids[0]), &bytes[..bytes.len() / 2]).unwrap();
    std::fs::remove_file(file(&ids[1])).unwrap();
    std::fs::write(file(&ids[2]), b"not an episode").unwrap();

    let report: serde_json::Value =
        serde_json::from_str(&ok(crease(&["dataset", "recover", "--json"], &dataset))).unwrap();
    let actions: Vec<_> = report
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            (
                r["id"].as_str().unwrap().to_string(),
                r["action"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    assert_eq!(
        actions,
        vec![
            (ids[0].clone(), "recovered".into()),
            (ids[1].clone(), "corrupt".into()),
            (ids[2].clone(), "corrupt".into())
        ]
    );
    let missing = report[1]["reason"].as_str().unwrap();
    assert!(
        missing.contains("missing") && missing.contains(&ids[1]),
        "{missing}"
    );
    let listing: serde_json::Value =
        serde_json::from_str(&ok(crease(&["dataset", "ls", "--json"], &dataset))).unwrap();
    let statuses: Vec<_> = listing
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["status"].as_str().unwrap())
        .collect();
    assert_eq!(
        statuses,
        vec!["recovered", "corrupt", "corrupt"],
        "nothing is deleted"
    );
    assert_eq!(std::fs::read(file(&ids[2])).unwrap(), b"not an episode");
    let show = ok(crease_on(&dataset, &["dataset", "show", &ids[1]]));
    assert!(
        show.contains("status Corrupt") && show.contains(&format!("{}.mcap is missing", ids[1])),
        "{show}"
    );
    let show: serde_json::Value = serde_json::from_str(&ok(crease_on(
        &dataset,
        &["dataset", "show", &ids[0], "--json"],
    )))
    .unwrap();
    assert!(
        show["file_error"].is_null(),
        "the salvaged file reads: {show}"
    );
    assert!(show["episode"]["duration_s"].as_f64().unwrap() > 0.0);

    // A catalog written by a newer crease is refused, untouched.
    let catalog = dataset.join("catalog.sqlite");
    let db = set_user_version(&catalog, 99);
    let error = failure(crease(&["dataset", "ls"], &dataset));
    assert!(
        error.contains("catalog.sqlite") && error.contains("99") && error.contains("newer"),
        "{error}"
    );
    assert_eq!(std::fs::read(&catalog).unwrap(), db);
    let error = failure(crease(&["dataset", "ls"], &dir.path().join("nowhere")));
    assert!(
        error.contains("nowhere") && error.contains("not a crease dataset"),
        "{error}"
    );
}

/// Sets SQLite's `user_version` (a big-endian u32 at byte 60 of the database header) as a newer
/// crease would, and returns the file's bytes.
fn set_user_version(catalog: &Path, version: u32) -> Vec<u8> {
    // Fold the WAL into the database first, so the header write is the whole truth.
    ok(crease(
        &["dataset", "stats", "--json"],
        catalog.parent().unwrap(),
    ));
    let mut bytes = std::fs::read(catalog).unwrap();
    bytes[60..64].copy_from_slice(&version.to_be_bytes());
    std::fs::write(catalog, &bytes).unwrap();
    bytes
}
