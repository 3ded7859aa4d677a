//! `crease teleop bench --json` prints the measured figures for both frame rates.

use std::process::Command;

#[test]
fn the_teleop_bench_prints_its_figures() {
    let out = Command::new(env!("CARGO_BIN_EXE_crease"))
        .args(["teleop", "bench", "--json", "--duration", "1.2"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for key in [
        "latency_us_p50",
        "latency_us_p99",
        "takeover_switch_ticks",
        "engage_jump_m",
        "frames_per_s",
    ] {
        assert!(report[key].is_number(), "{key} missing: {report}");
    }
    assert!(
        matches!(report["build_profile"].as_str(), Some("dev" | "release")),
        "{report}"
    );
    let runs = report["runs"].as_array().unwrap();
    assert_eq!(
        runs.iter()
            .map(|r| r["rate_hz"].as_f64().unwrap())
            .collect::<Vec<_>>(),
        vec![72.0, 1000.0]
    );
    for run in runs {
        assert!(run["takeovers"].as_u64().unwrap() >= 2, "{run}");
        assert!(run["takeover_switch_ticks"].as_u64().unwrap() >= 1);
        assert!(
            run["engage_jump_m"].as_f64().unwrap()
                <= run["velocity_limit_step_m"].as_f64().unwrap()
        );
        assert!(run["latency_samples"].as_u64().unwrap() > 0);
    }
}
