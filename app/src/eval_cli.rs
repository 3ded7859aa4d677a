//! `crease eval`: the arguments of [`workflows::evaluate`], a progress bar and the report.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use policy::Precision;
use workflows::evaluate::{EvalPlan, FIRST_SEED, evaluate};

#[derive(Args)]
pub struct EvalArgs {
    /// Checkpoint folder.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Garment: trousers, sleeves or tshirt.
    #[arg(long)]
    garment: String,
    /// Preference whose folding sequence is scored.
    #[arg(long)]
    pref: String,
    /// Number of evaluation episodes (seeds SEED, SEED+1, ...).
    #[arg(long, default_value_t = 10)]
    runs: u64,
    /// First seed; the default keeps clear of the seeds demonstrations are recorded with.
    #[arg(long, default_value_t = FIRST_SEED)]
    seed: u64,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
    /// Folder with garment files. Default: $CREASE_ASSETS, else ./assets, else built in.
    #[arg(long)]
    assets: Option<PathBuf>,
    /// Number format of inference: f32 as trained; bf16 (for the paper preset about half the
    /// time on CPUs with bf16 units); int8, bf16 with int8 U-Net weights (faster again there).
    #[arg(long, default_value = "f32", value_parser = Precision::parse)]
    precision: Precision,
}

/// `crease eval`: evaluates with a progress bar, prints the report and keeps the score in the
/// checkpoint index next to the checkpoint.
pub fn run(args: EvalArgs) -> Result<()> {
    let bar = ProgressBar::new(args.runs);
    bar.set_style(
        ProgressStyle::with_template(
            "evaluating {bar:30} {pos}/{len} runs [{elapsed_precise} < {eta_precise}] {msg}",
        )
        .expect("a valid template"),
    );
    let plan = EvalPlan {
        checkpoint: &args.checkpoint,
        assets: args.assets.as_deref(),
        garment: &args.garment,
        pref: &args.pref,
        runs: args.runs,
        first_seed: args.seed,
        precision: args.precision,
        stop: None,
    };
    let report = evaluate(&plan, &mut |run| {
        bar.set_message(format!("last score {:.2}", run.score));
        bar.inc(1);
    })?;
    bar.finish_and_clear();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        for run in &report.runs {
            println!(
                "seed {:>8}  score {:.3}  {:>6.1} s  {}",
                run.seed, run.score, run.sim_seconds, run.end_reason
            );
        }
        println!(
            "{}: score {:.3} +- {:.3} over {} runs, success rate {:.2}",
            report.task,
            report.score_mean,
            report.score_std,
            report.runs.len(),
            report.success_rate
        );
        for (reason, count) in &report.end_reasons {
            println!("  {count} x {reason}");
        }
    }
    // After printing: a broken catalog must not cost the user the evaluation they waited for.
    if !workflows::checkpoints::record_evaluation(&args.checkpoint, &report.record())? {
        eprintln!(
            "note: the score is not kept: the dataset {} was trained on is gone, or its catalog \
             does not list it",
            args.checkpoint.display()
        );
    }
    Ok(())
}
