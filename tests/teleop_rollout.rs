//! `crease rollout --auto-takeover`: a barely trained policy stalls, the scripted expert takes
//! over, finishes the step and hands back; the segments are in the result and in the episode.

use std::path::Path;
use std::process::Command;

use crate::common::CREASE;

fn crease(args: &[&str]) -> String {
    let out = Command::new(CREASE).args(args).output().unwrap();
    assert!(
        out.status.success(),
        "crease {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

#[test]
fn auto_takeover_rollouts_are_recorded_with_their_segments() {
    let dir = tempfile::tempdir().unwrap();
    let path = |name: &str| dir.path().join(name).display().to_string();
    let (demos, checkpoints, rollouts) = (path("demos"), path("checkpoints"), path("rollouts"));
    crate::common::record_sim(
        Path::new(&demos),
        "trousers",
        "pref_1",
        1,
        &["--image-size", "32"],
    );
    crease(&[
        "train",
        "--dataset",
        &demos,
        "--method",
        "ddpm",
        "--pref",
        "pref_1",
        "--preset",
        "lite-lowdim",
        "--steps",
        "3",
        "--batch",
        "4",
        "--eval-every",
        "3",
        "--out",
        &checkpoints,
    ]);
    let out = crease(&[
        "rollout",
        "--rig",
        "sim:trousers/pref_1",
        "--checkpoint",
        &format!("{checkpoints}/best"),
        "--episodes",
        "1",
        "--dataset",
        &rollouts,
        "--auto-takeover",
        "--stall-s",
        "2",
        "--json",
    ]);
    let episodes: serde_json::Value = serde_json::from_str(&out).unwrap();
    let episode = &episodes[0];
    let takeovers = episode["takeovers"].as_array().unwrap();
    assert!(!takeovers.is_empty(), "{episode}");
    for segment in takeovers {
        assert_eq!(segment["by"], "expert");
        assert!(segment["end_ns"].as_u64().unwrap() > segment["start_ns"].as_u64().unwrap());
        assert!(["stalled", "went_wrong"].contains(&segment["reason"].as_str().unwrap()));
    }
    assert!(
        episode["score"].as_f64().unwrap() > 0.0,
        "the expert made progress: {episode}"
    );
    assert!(
        episode["inferences"].as_u64().unwrap() >= 2,
        "fresh inference after hand-back: {episode}"
    );

    let file = std::path::Path::new(episode["episode"].as_str().unwrap());
    let id = file.file_stem().unwrap().to_str().unwrap();
    let shown: serde_json::Value =
        serde_json::from_str(&crease(&["dataset", "show", &rollouts, id, "--json"])).unwrap();
    let text = shown.to_string();
    let stored = &shown["takeovers"][0]["start"]["took"];
    assert!(
        ["stalled", "went_wrong"].contains(&stored["reason"].as_str().unwrap_or_default())
            && stored["by"] == "expert",
        "takeover reasons stored, typed: {text}"
    );
    assert!(text.contains("/control/takeover"), "{text}");
    // Every inference's predicted chunk is kept.
    let chunks = shown["channels"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["topic"] == "/policy/action_chunk")
        .and_then(|c| c["messages"].as_u64());
    assert_eq!(
        chunks,
        episode["inferences"].as_u64(),
        "one /policy/action_chunk per inference: {text}"
    );
}
