//! End-to-end: `crease experiment` at the smoke scale: every stage makes what the next one
//! reads, the report holds the paper's tables, and a second run keeps every finished stage.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const PLAN: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../assets/experiments/trousers-pref_1.toml"
);

/// `crease experiment` of the shipped plan at `scale` into `out`.
fn experiment(out: &Path, scale: &str) -> Output {
    experiment_of(Path::new(PLAN), out, scale)
}

/// `crease experiment` of `plan` at `scale` into `out`.
fn experiment_of(plan: &Path, out: &Path, scale: &str) -> Output {
    Command::new(env!("CARGO_BIN_EXE_crease"))
        .arg("experiment")
        .arg(plan)
        .args(["--scale", scale, "--out"])
        .arg(out)
        .output()
        .expect("running crease")
}

fn stdout_of(output: Output) -> String {
    assert!(
        output.status.success(),
        "crease experiment failed:\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    String::from_utf8(output.stdout).unwrap()
}

#[test]
fn a_smoke_experiment_runs_every_stage_and_resumes_without_redoing_them() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("smoke");
    let first = stdout_of(experiment(&out, "smoke"));
    assert!(first.contains("calibrate: done in"), "{first}");
    assert!(first.contains("report: "), "{first}");

    let results: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    // Data for all three roles: winners pref_1, losers pref_2, reference pref_3.
    let data = results["data"].as_array().unwrap();
    let prefs: Vec<&str> = data
        .iter()
        .map(|d| d["preference"].as_str().unwrap())
        .collect();
    assert_eq!(prefs, ["pref_1", "pref_2", "pref_3"]);
    for d in data {
        assert!(!d["demos"].as_array().unwrap().is_empty());
        assert_eq!(d["takeovers"].as_array().unwrap().len(), 1);
        assert!(
            out.join(d["early"]["checkpoint"].as_str().unwrap())
                .join("config.json")
                .exists()
        );
    }
    let target = &results["targets"][0];
    assert_eq!(target["roles"]["losers"], "pref_2");
    let policies = target["policies"].as_array().unwrap();
    let names: Vec<&str> = policies
        .iter()
        .map(|p| p["policy"]["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        [
            "reference-pref_1",
            "pref_1-ddpm",
            "pref_1-dpo",
            "pref_1-rpo",
            "pref_1-kto",
            "pref_1-rko",
            "pref_1-rko-norw"
        ]
    );
    for p in policies {
        assert!(
            out.join(p["policy"]["checkpoint"].as_str().unwrap())
                .join("config.json")
                .exists()
        );
        assert_eq!(p["evaluation"]["runs"].as_array().unwrap().len(), 1);
    }
    let sweep = target["sweep"].as_array().unwrap();
    assert_eq!(sweep.len(), 4, "ddpm and rko with 1 and 2 winners");

    check_loop(&out, &results["improvement_loop"]);

    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    for heading in [
        "Table I",
        "Table II",
        "Table III",
        "Sample efficiency",
        "The improvement loop (pref_1, rko)",
        "## Time",
    ] {
        assert!(report.contains(heading), "no {heading} in\n{report}");
    }
    assert!(
        !out.join("calibration").exists(),
        "the scratch dataset is removed"
    );

    // A second run keeps every stage; one removed stage file is the only one run again.
    let second = stdout_of(experiment(&out, "smoke"));
    assert!(!second.contains("done in"), "{second}");
    std::fs::remove_file(out.join("stages/eval-pref_1-pref_1-rko.json")).unwrap();
    let third = stdout_of(experiment(&out, "smoke"));
    let redone: Vec<&str> = third.lines().filter(|l| l.contains("done in")).collect();
    assert_eq!(redone.len(), 1, "{third}");
    assert!(redone[0].starts_with("eval-pref_1-pref_1-rko:"), "{third}");

    // The losers were marked where they part from pref_1's fold (pref_2 places its first pick
    // elsewhere), and a variant added to the plan trains from the same reference on the same
    // data: only its own training and evaluation run.
    let marks: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("stages/lose-from-pref_1.json")).unwrap(),
    )
    .unwrap();
    assert!(marks["output"].as_u64().unwrap() >= 2, "{marks}");
    let with_variant = dir.path().join("with-variant.toml");
    // The second's DDPM run is also guided away from a model of the losers; the third starts
    // from that run unguided and holds it as its reference.
    let variants = "[[variants]]\nname = \"marked\"\nmethods = [\"kto\"]\nwinners = [1]\n\
        [[variants]]\nname = \"sft\"\nmethods = [\"ddpm\"]\nwinners = [1]\nguidance = [1.5]\n\
        [[variants]]\nname = \"after-sft\"\nmethods = [\"kto\"]\nwinners = [1]\nafter = \"sft\"\n\
        score_every = 2\nscore_runs = 1\n";
    let plan = std::fs::read_to_string(PLAN).unwrap();
    std::fs::write(&with_variant, format!("{plan}\n{variants}")).unwrap();
    let fourth = stdout_of(experiment_of(&with_variant, &out, "smoke"));
    let redone: Vec<&str> = fourth.lines().filter(|l| l.contains("done in")).collect();
    let stages: Vec<&str> = redone
        .iter()
        .map(|l| l.split(':').next().unwrap())
        .collect();
    let after_sft = "pref_1-kto-after-sft-n1";
    assert_eq!(
        stages,
        [
            "pref_1-kto-marked-n1",
            "eval-pref_1-pref_1-kto-marked-n1",
            "pref_1-ddpm-sft-n1",
            "eval-pref_1-pref_1-ddpm-sft-n1",
            "pref_1-ddpm-sft-losers-n1",
            "pref_1-ddpm-sft-guided-1.5-n1",
            "eval-pref_1-pref_1-ddpm-sft-guided-1.5-n1",
            after_sft,
            // Its score curve: the weights it started from and those kept at steps 2 and 4, one
            // run each.
            &format!("eval-pref_1-{after_sft}-step-0"),
            &format!("eval-pref_1-{after_sft}-step-2"),
            &format!("eval-pref_1-{after_sft}-step-4"),
            &format!("eval-pref_1-{after_sft}"),
        ],
        "{fourth}"
    );
    let training_of = |stage: &str| -> serde_json::Value {
        let config = out.join(format!("dataset/checkpoints/{stage}/best/config.json"));
        let info: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(config).unwrap()).unwrap();
        info["training"].clone()
    };
    let after = training_of("pref_1-kto-after-sft-n1");
    let sft = out.join("dataset/checkpoints/pref_1-ddpm-sft-n1/best");
    assert_eq!(
        after["reference"].as_str().map(PathBuf::from),
        Some(sft),
        "{after}"
    );
    let guided = out.join("dataset/checkpoints/pref_1-ddpm-sft-guided-1.5-n1/config.json");
    let guided: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(guided).unwrap()).unwrap();
    assert_eq!(guided["policy"]["diffusion"]["loser_guidance"], 1.5);
    let losers = training_of("pref_1-ddpm-sft-losers-n1");
    let learnt = |training: &serde_json::Value| training["training_episodes"].to_string();
    assert_ne!(
        learnt(&losers),
        learnt(&training_of("pref_1-ddpm-sft-n1")),
        "the losers' model learns from the losers"
    );
    let marked = training_of("pref_1-kto-marked-n1");
    assert!(
        marked["reference"]
            .as_str()
            .unwrap()
            .ends_with("reference-pref_1/best")
    );
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(
        report.contains("| pref_1 | marked | kto | 1 | 1 |")
            && report
                .contains("| pref_1 | sft | ddpm, guided away from the losers at 1.5 | 1 | 1 |"),
        "{report}"
    );
    assert!(report.contains("![score-steps-pref_1.png]"), "{report}");
    assert!(out.join("score-steps-pref_1.png").exists());

    // A second loop seed runs its own round 0 and rounds; seed 0's loop is kept.
    let seeded = dir.path().join("seeded-loop.toml");
    let looped = "method = \"rko\" }";
    assert_eq!(
        plan.matches(looped).count(),
        1,
        "the plan's loop line: {plan}"
    );
    let plan = plan.replace(looped, "method = \"rko\", seeds = [0, 1] }");
    std::fs::write(&seeded, format!("{plan}\n{variants}")).unwrap();
    let fifth = stdout_of(experiment_of(&seeded, &out, "smoke"));
    let redone: Vec<&str> = fifth.lines().filter(|l| l.contains("done in")).collect();
    assert!(
        redone.iter().any(|l| l.starts_with("loop-pref_1-r0-s1:")),
        "{fifth}"
    );
    assert!(redone.iter().all(|l| l.contains("-s1")), "{fifth}");
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(report.contains("Pooled over the 2 seeds"), "{report}");

    // The folder's stages mean the smoke settings: another scale is refused, not mixed in.
    let other = experiment(&out, "cpu");
    assert!(!other.status.success());
    let stderr = String::from_utf8_lossy(&other.stderr);
    assert!(
        stderr.contains("was run with other settings (settings."),
        "{stderr}"
    );
}

/// The loop's rounds at the smoke scale: round 0, then two rounds of two rollouts, each
/// labelled by whether the policy folded alone and learnt from by the next policy (a losing
/// rollout through its policy segments, as losers).
fn check_loop(out: &Path, improvement_loop: &serde_json::Value) {
    let rounds = improvement_loop["runs"][0]["rounds"].as_array().unwrap();
    assert_eq!(rounds.len(), 3, "{improvement_loop}");
    assert!(rounds[0]["rollouts"].as_array().unwrap().is_empty());
    for round in &rounds[1..] {
        let rollouts = round["rollouts"].as_array().unwrap();
        assert_eq!(rollouts.len(), 2);
        let checkpoint = out.join(round["evaluated"]["policy"]["checkpoint"].as_str().unwrap());
        let info: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(checkpoint.join("config.json")).unwrap())
                .unwrap();
        assert_eq!(info["training"]["method"], "rko");
        let training = &info["training"];
        let used: Vec<&str> = ["training_episodes", "validation_episodes"]
            .iter()
            .flat_map(|k| training[k].as_array().unwrap())
            .map(|id| id.as_str().unwrap())
            .collect();
        let mut wins = 0;
        for rollout in rollouts {
            let id = rollout["id"].as_str().unwrap();
            // Won: the policy folded it alone, no takeover.
            let won = rollout["score"].as_f64().unwrap() >= 0.75
                && rollout["takeovers"].as_u64().unwrap() == 0;
            wins += won as u64;
            let policy_parts = used.iter().any(|u| u.starts_with(&format!("{id}#policy")));
            assert_eq!(policy_parts, !won, "{id} (won: {won}) in {used:?}");
        }
        assert_eq!(round["wins"].as_u64().unwrap(), wins);
    }
    assert!(out.join("loop-pref_1-rko.png").exists());
}

#[test]
fn a_plan_with_an_unknown_preference_is_refused_with_its_file() {
    let dir = tempfile::tempdir().unwrap();
    let plan = dir.path().join("plan.toml");
    std::fs::write(
        &plan,
        "garment = \"trousers\"\npreferences = [\"pref_7\"]\nscale = \"smoke\"\n",
    )
    .unwrap();
    let output = Command::new(env!("CARGO_BIN_EXE_crease"))
        .arg("experiment")
        .arg(&plan)
        .arg("--out")
        .arg(dir.path().join("out"))
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("plan.toml") && stderr.contains("has no pref_7"),
        "{stderr}"
    );
    assert!(
        !dir.path().join("out").exists(),
        "nothing is made for a bad plan"
    );
}
