//! End-to-end: the policy commands of the `crease` binary: presets, bench, and a short
//! train -> resume -> eval -> preference fine-tuning run on a freshly recorded sim dataset.

use std::path::Path;
use std::process::{Command, Output};

use crate::common::eval_args;

fn crease(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_crease"))
        .args(args)
        .output()
        .expect("running crease")
}

fn ok(args: &[&str]) -> String {
    let output = crease(args);
    assert!(
        output.status.success(),
        "crease {} failed:\n{}",
        args.join(" "),
        String::from_utf8_lossy(&output.stderr)
    );
    String::from_utf8(output.stdout).expect("UTF-8 output")
}

/// The row `crease dataset checkpoints` lists for the checkpoint folder named `name`.
fn catalog_checkpoint(dataset: &str, name: &str) -> serde_json::Value {
    let listed = ok(&["dataset", "checkpoints", dataset, "--json"]);
    let rows: serde_json::Value = serde_json::from_str(&listed).unwrap();
    rows.as_array()
        .unwrap()
        .iter()
        .find(|c| c["path"].as_str().unwrap().ends_with(name))
        .unwrap_or_else(|| panic!("no checkpoint {name} in {listed}"))
        .clone()
}

#[test]
fn presets_are_printed_with_parameter_counts() {
    let text = ok(&["policy", "presets", "--json"]);
    let presets: serde_json::Value = serde_json::from_str(&text).unwrap();
    let paper = presets
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["config"]["preset"] == "paper")
        .expect("paper preset");
    assert_eq!(
        paper["config"]["unet"]["down_dims"],
        serde_json::json!([256, 512, 1024])
    );
    let params = &paper["params"];
    let total = params["total"].as_i64().unwrap();
    assert_eq!(
        total,
        params["unet"].as_i64().unwrap() + params["encoders"].as_i64().unwrap()
    );
    // Three ResNet18 encoders (about 11.2 M each) and the real-robot U-Net.
    assert!((90_000_000..110_000_000).contains(&total), "{total}");
}

#[test]
fn bench_prints_every_figure_as_json() {
    let text = ok(&[
        "policy",
        "bench",
        "--preset",
        "lite",
        "--json",
        "--iterations",
        "2",
        "--train-steps",
        "1",
        "--train-batch",
        "4",
    ]);
    let report: serde_json::Value = serde_json::from_str(&text).unwrap();
    for key in [
        "params_total",
        "params_unet",
        "params_encoders",
        "infer_ms_median",
        "infer_ms_p95",
        "infer_ms_median_bf16",
        "infer_ms_p95_bf16",
        "bf16_chunk_max_abs_diff",
        "infer_ms_median_int8",
        "infer_ms_p95_int8",
        "int8_chunk_max_abs_diff",
        "train_samples_per_s",
        "train_samples_per_s_rko",
        "train_samples_per_s_bf16",
        "train_samples_per_s_rko_bf16",
    ] {
        assert!(
            report[key].as_f64().unwrap() > 0.0,
            "{key}: {}",
            report[key]
        );
    }
    assert!(
        matches!(report["build_profile"].as_str(), Some("dev" | "release")),
        "{report}"
    );
    assert_eq!(report["ddim_steps"], 10);
    let students = report["students"].as_array().unwrap();
    let steps: Vec<_> = students
        .iter()
        .map(|s| s["steps"].as_u64().unwrap())
        .collect();
    assert_eq!(steps, [1, 2, 3], "{report}");
    assert!(
        students
            .iter()
            .all(|s| s["infer_ms_median"].as_f64().unwrap() > 0.0)
    );
    assert_eq!(report["train_batch"], 4);
    assert!(
        report["device"].as_str().unwrap().starts_with("cpu")
            || report["device"].as_str().unwrap().starts_with("cuda")
    );
}

#[test]
fn unknown_presets_and_methods_are_refused_clearly() {
    let output = crease(&["policy", "bench", "--preset", "giant"]);
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("unknown preset `giant`"));
    let output = crease(&[
        "train",
        "--dataset",
        "nowhere",
        "--method",
        "ppo",
        "--pref",
        "pref_1",
    ]);
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("rko-norw"));
    let output = crease(&[
        "train",
        "--dataset",
        "nowhere",
        "--method",
        "ddpm",
        "--pref",
        "pref_1",
        "--precision",
        "int8",
    ]);
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("`int8` is an inference format"), "{stderr}");
}

#[test]
fn a_corrupt_checkpoint_is_reported_with_its_file() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("ckpt");
    std::fs::create_dir(&ckpt).unwrap();
    std::fs::write(ckpt.join("config.json"), "{ not json").unwrap();
    let output = crease(&eval_args(ckpt.to_str().unwrap(), &["--runs", "1"]));
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("config.json") && stderr.contains("not a valid checkpoint"),
        "{stderr}"
    );
}

fn record(dataset: &Path, pref: &str, episodes: u32, seed: &str) {
    crate::common::record_sim(dataset, "trousers", pref, episodes, &["--seed", seed]);
}

/// `crease train` of a `lite` DDPM policy on `data`'s pref_1 for `steps` at batch 4, into `out`.
fn lite_ddpm_args<'a>(data: &'a str, out: &'a str, steps: &'a str) -> Vec<&'a str> {
    vec![
        "train",
        "--dataset",
        data,
        "--method",
        "ddpm",
        "--pref",
        "pref_1",
        "--steps",
        steps,
        "--preset",
        "lite",
        "--batch",
        "4",
        "--eval-every",
        "2",
        "--out",
        out,
    ]
}

#[test]
fn train_resume_eval_and_fine_tune_with_a_preference_loss() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = dir.path().join("data");
    record(&dataset, "pref_1", 2, "0");
    record(&dataset, "pref_2", 1, "10");
    let out = dir.path().join("ref");
    let out_s = out.to_str().unwrap();
    let data = dataset.to_str().unwrap();
    ok(&lite_ddpm_args(data, out_s, "2"));
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("last/config.json")).unwrap())
            .unwrap();
    assert_eq!(info["training"]["step"], 2);
    assert_eq!(info["training"]["precision"], "f32");
    assert_eq!(
        info["training"]["training_episodes"]
            .as_array()
            .unwrap()
            .len(),
        2
    );

    // Resume continues to the new target from the saved step.
    let mut args = lite_ddpm_args(data, out_s, "4");
    args.push("--resume");
    ok(&args);
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("last/config.json")).unwrap())
            .unwrap();
    assert_eq!(info["training"]["step"], 4);
    let index: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("checkpoints.json")).unwrap())
            .unwrap();
    assert_eq!(
        index.as_array().unwrap().len(),
        2,
        "best and last are registered once each"
    );
    // The catalog keeps every registration; it lists each path's newest, with its data.
    let listed = ok(&["dataset", "checkpoints", data, "--json"]);
    let checkpoints: serde_json::Value = serde_json::from_str(&listed).unwrap();
    assert_eq!(checkpoints.as_array().unwrap().len(), 2, "{listed}");
    let last = catalog_checkpoint(data, "last");
    assert_eq!(last["step"], 4);
    assert_eq!(last["method"], "ddpm");
    assert_eq!(last["preference"], "pref_1");
    assert_eq!(last["training_items"], 2);
    assert_eq!(last["evaluation"], serde_json::Value::Null);

    // One short evaluation episode with the trained checkpoint.
    let best = out.join("best");
    let best_s = best.to_str().unwrap();
    let text = ok(&eval_args(best_s, &["--runs", "1", "--json"]));
    let report: serde_json::Value = serde_json::from_str(&text).unwrap();
    let score = report["score_mean"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&score), "{score}");
    assert_eq!(report["precision"], "f32");
    assert_eq!(report["runs"].as_array().unwrap().len(), 1);
    assert!(
        report["end_reasons"]
            .as_object()
            .unwrap()
            .values()
            .map(|v| v.as_u64().unwrap())
            .sum::<u64>()
            == 1
    );
    // The score lands in the catalog of the dataset the checkpoint was trained on.
    let evaluated = catalog_checkpoint(data, "best");
    assert_eq!(evaluated["evaluation"]["score_mean"].as_f64(), Some(score));
    assert_eq!(evaluated["evaluation"]["runs"], 1);
    // ... and in the index written from that catalog, next to the checkpoints.
    let index: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("checkpoints.json")).unwrap())
            .unwrap();
    let indexed = (index.as_array().unwrap().iter())
        .find(|e| e["path"].as_str().unwrap().ends_with("best"))
        .unwrap();
    assert_eq!(indexed["evaluation"]["score_mean"].as_f64(), Some(score));
    assert_eq!(indexed["training_items"], evaluated["training_items"]);
    // bfloat16 and int8 inference run the same episode and say so.
    for precision in ["bf16", "int8"] {
        let text = ok(&eval_args(
            best_s,
            &["--runs", "1", "--precision", precision, "--json"],
        ));
        let report: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(report["precision"], precision);
        assert_eq!(report["runs"].as_array().unwrap().len(), 1);
    }
    let output = crease(&eval_args(best_s, &["--precision", "f16"]));
    let error = String::from_utf8_lossy(&output.stderr);
    assert!(
        !output.status.success()
            && error.contains("unknown precision `f16`; precisions: f32, bf16, int8"),
        "{error}"
    );

    // RKO from the reference: pref_1 demonstrations win, the pref_2 one is labelled a loser.
    let ids = ok(&["dataset", "ls", data, "--json"]);
    let rows: serde_json::Value = serde_json::from_str(&ids).unwrap();
    let loser = rows
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["preference"] == "pref_2")
        .expect("the pref_2 episode")["id"]
        .as_str()
        .unwrap()
        .to_string();
    ok(&[
        "dataset", "label", data, &loser, "--pref", "pref_1", "--lose",
    ]);
    let tuned = dir.path().join("rko");
    ok(&[
        "train",
        "--dataset",
        data,
        "--method",
        "rko",
        "--pref",
        "pref_1",
        "--reference",
        best.to_str().unwrap(),
        "--steps",
        "2",
        "--batch",
        "4",
        "--eval-every",
        "2",
        "--out",
        tuned.to_str().unwrap(),
        "--precision",
        "bf16",
    ]);
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tuned.join("best/config.json")).unwrap())
            .unwrap();
    assert_eq!(info["training"]["method"], "rko");
    assert_eq!(info["training"]["precision"], "bf16");
    assert_eq!(
        info["policy"],
        serde_json::from_str::<serde_json::Value>(
            &std::fs::read_to_string(best.join("config.json")).unwrap()
        )
        .unwrap()["policy"]
    );
}

/// The config.json of checkpoint `dir`.
fn checkpoint_info(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap()
}

#[test]
fn a_trained_policy_distils_into_a_two_step_student_that_resumes_and_evaluates() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = dir.path().join("data");
    record(&dataset, "pref_1", 2, "0");
    let data = dataset.to_str().unwrap();
    let teacher = dir.path().join("teacher");
    ok(&lite_ddpm_args(data, teacher.to_str().unwrap(), "2"));
    let teacher_best = teacher.join("best");
    let student = dir.path().join("student");
    let distill = |teacher: &Path, more: &[&str]| {
        let mut args = vec![
            "distill",
            "--dataset",
            data,
            "--teacher",
            teacher.to_str().unwrap(),
            "--pref",
            "pref_1",
            "--batch",
            "4",
            "--eval-every",
            "2",
            "--out",
            student.to_str().unwrap(),
        ];
        args.extend(more);
        crease(&args)
    };
    let output = distill(&teacher_best, &["--student-steps", "2", "--steps", "2"]);
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let info = checkpoint_info(&student.join("last"));
    assert_eq!(info["training"]["method"], "distill");
    assert_eq!(info["policy"]["diffusion"]["distilled_steps"], 2);
    let learnt_from = info["training"]["reference"].as_str().unwrap();
    assert!(learnt_from.ends_with("teacher/best"), "{learnt_from}");
    let teacher_policy = checkpoint_info(&teacher_best)["policy"].clone();
    assert_eq!(info["policy"]["unet"], teacher_policy["unet"]);
    assert_eq!(teacher_policy["diffusion"].get("distilled_steps"), None);

    let output = distill(
        &teacher_best,
        &["--student-steps", "2", "--steps", "4", "--resume"],
    );
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    assert_eq!(
        checkpoint_info(&student.join("last"))["training"]["step"],
        4
    );
    let listed = catalog_checkpoint(data, "student/best");
    assert_eq!(listed["method"], "distill");
    assert_eq!(listed["network_evaluations"], 2);
    assert_eq!(
        catalog_checkpoint(data, "teacher/best")["network_evaluations"],
        10
    );

    let best = student.join("best");
    let text = ok(&eval_args(
        best.to_str().unwrap(),
        &["--runs", "1", "--json"],
    ));
    let report: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert!((0.0..=1.0).contains(&report["score_mean"].as_f64().unwrap()));

    // A student is not distilled again, and a student takes at most its teacher's steps.
    let output = distill(&best, &["--steps", "2"]);
    let error = String::from_utf8_lossy(&output.stderr);
    assert!(
        !output.status.success() && error.contains("already a distilled student"),
        "{error}"
    );
    let output = distill(&teacher_best, &["--student-steps", "11", "--steps", "2"]);
    let error = String::from_utf8_lossy(&output.stderr);
    assert!(
        !output.status.success() && error.contains("distilled_steps"),
        "{error}"
    );
    // Nor fine-tuned as a diffusion policy, which would unlearn its few-step sampler.
    let tuned = dir.path().join("tuned");
    let mut args = lite_ddpm_args(data, tuned.to_str().unwrap(), "2");
    args.extend(["--init", best.to_str().unwrap()]);
    let output = crease(&args);
    let error = String::from_utf8_lossy(&output.stderr);
    assert!(
        !output.status.success() && error.contains("is a distilled student"),
        "{error}"
    );
}
