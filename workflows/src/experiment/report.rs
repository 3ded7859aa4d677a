//! The experiment's report: `results.json` (everything measured) and `report.md` (tables laid
//! out like the paper's Tables I-III, the A/B probabilities, the held-out measures behind the
//! checkpoint choice, the sweep, the improvement loop and the time each stage took).

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use policy::loss::Method;

use super::calibrate::duration;
use super::improvement_loop::LoopRun;
use super::stages::write_json;
use super::{Evaluated, LoopResults, Results, TargetResults, VariantRun};
use crate::ab_test::{SuccessCount, probability_better};
use crate::evaluate::{SUCCESS_SCORE, mean_std};
use crate::train::LoserParts;

/// Writes `results.json` and `report.md` into `out`.
pub fn write(out: &Path, results: &Results) -> Result<()> {
    write_json(&out.join("results.json"), results)?;
    let mut figures = super::figure::write_sample_efficiency(out, &results.targets)?;
    figures.extend(super::figure::write_score_curves(out, &results.targets)?);
    if let Some(improvement_loop) = &results.improvement_loop {
        figures.push(super::figure::write_loop(out, improvement_loop)?);
    }
    let mut text = markdown(results, &stage_times(out)?);
    if !figures.is_empty() {
        text.push_str("\n## Figures\n\n");
    }
    for figure in figures {
        text.push_str(&format!("![{figure}]({figure})\n\n"));
    }
    let path = super::report_path(out);
    std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))
}

/// The report as Markdown.
pub fn markdown(results: &Results, stage_times: &[(String, f64)]) -> String {
    let mut md = String::new();
    let s = &results.settings;
    let _ = writeln!(
        md,
        "# Preference alignment on {} ({} scale)\n\n\
         Preset `{}`; reference {} demonstrations + {} takeover rollouts, {} steps; preference \
         data {} + {} per side; every method {} steps at lr {:e}, batch {}; {} evaluation runs \
         per policy on the same held-out seeds; success is a score of at least {SUCCESS_SCORE}.\n",
        results.garment,
        results.scale.name(),
        s.preset,
        s.reference_demos,
        s.reference_takeovers,
        s.reference_steps,
        s.preference_demos,
        s.preference_takeovers,
        s.method_steps,
        s.method_lr,
        s.batch,
        s.eval_runs,
    );
    data_table(&mut md, results);
    score_tables(&mut md, &results.targets);
    ab_tables(&mut md, &results.targets);
    held_out_table(&mut md, &results.targets);
    sweep_table(&mut md, &results.targets);
    variants_table(&mut md, &results.targets);
    if let Some(improvement_loop) = &results.improvement_loop {
        loop_table(&mut md, improvement_loop);
    }
    let total: f64 = stage_times.iter().map(|(_, t)| t).sum();
    let _ = writeln!(
        md,
        "## Time\n\n{} (measured, all stages); estimated before the start: {}.\n\n\
         | stage | time |\n|---|---|",
        duration(total),
        duration(results.estimate.total_s)
    );
    for (name, seconds) in stage_times {
        let _ = writeln!(md, "| {name} | {} |", duration(*seconds));
    }
    md
}

fn data_table(md: &mut String, results: &Results) {
    let _ = writeln!(
        md,
        "## Data\n\n| preference | demonstrations (mean expert score) | takeover rollouts \
         (segments taken over) | score of the taken-over rollouts |\n|---|---|---|---|"
    );
    for data in &results.data {
        let mean = |episodes: &[super::DataEpisode]| match episodes.len() {
            0 => "-".to_string(),
            n => format!(
                "{:.2}",
                episodes.iter().map(|e| e.score).sum::<f64>() / n as f64
            ),
        };
        let segments: usize = data.takeovers.iter().map(|t| t.takeovers).sum();
        let _ = writeln!(
            md,
            "| {} | {} ({}) | {} ({segments}) | {} |",
            data.preference,
            data.demos.len(),
            mean(&data.demos),
            data.takeovers.len(),
            mean(&data.takeovers),
        );
    }
    md.push('\n');
}

/// Table I (score) and Table II (success rate): a row per policy, a column per task.
fn score_tables(md: &mut String, targets: &[TargetResults]) {
    let header = |md: &mut String, title: &str| {
        let _ = write!(md, "## {title}\n\n| policy |");
        for t in targets {
            let _ = write!(
                md,
                " {} (losers {}, reference {}) |",
                t.roles.winners, t.roles.losers, t.roles.reference
            );
        }
        let _ = writeln!(md, "\n|---|{}", "---|".repeat(targets.len()));
    };
    let rows = policy_names(targets);
    header(md, "Table I: step-wise score, mean +- std");
    for name in &rows {
        let _ = write!(md, "| {name} |");
        for t in targets {
            match find(t, name) {
                Some(e) => {
                    let r = &e.evaluation;
                    let _ = write!(md, " {:.2} +- {:.2} |", r.score_mean, r.score_std);
                }
                None => md.push_str(" - |"),
            }
        }
        md.push('\n');
    }
    md.push('\n');
    header(md, "Table II: success rate");
    for name in &rows {
        let _ = write!(md, "| {name} |");
        for t in targets {
            match find(t, name) {
                Some(e) => {
                    let _ = write!(md, " {:.2} |", e.evaluation.success_rate);
                }
                None => md.push_str(" - |"),
            }
        }
        md.push('\n');
    }
    md.push('\n');
    let _ = writeln!(
        md,
        "The reference on its own preference (how well the starting point folds):\n"
    );
    for t in targets {
        let r = &t.reference_on_own.evaluation;
        let _ = writeln!(
            md,
            "- {} reference on {}: {:.2} +- {:.2}, success {:.2}",
            t.roles.winners, t.roles.reference, r.score_mean, r.score_std, r.success_rate
        );
    }
    md.push('\n');
}

/// Table III: P(method beats DDPM) and P(RKO beats method), Beta(1, 1) priors on success.
fn ab_tables(md: &mut String, targets: &[TargetResults]) {
    let _ = writeln!(
        md,
        "## Table III: Bayesian A/B test on success\n\n| task | method | P(method > DDPM) | \
         P(RKO > method) |\n|---|---|---|---|"
    );
    for t in targets {
        let ddpm = by_method(t, Method::Ddpm).map(|e| e.evaluation.successes());
        let rko = by_method(t, Method::Rko).map(|e| e.evaluation.successes());
        for e in &t.policies {
            let this = e.evaluation.successes();
            let row = row_name(t, e);
            let cell = |other: Option<SuccessCount>, name: Method, this_first: bool| match other {
                _ if row == name.name() => "-".into(),
                Some(o) if this_first => format!("{:.2}", probability_better(this, o)),
                Some(o) => format!("{:.2}", probability_better(o, this)),
                None => "-".into(),
            };
            let _ = writeln!(
                md,
                "| {} | {row} | {} | {} |",
                t.roles.winners,
                cell(ddpm, Method::Ddpm, true),
                cell(rko, Method::Rko, false)
            );
        }
    }
    md.push('\n');
}

/// The held-out measures of each selected checkpoint: how the margin was won.
fn held_out_table(md: &mut String, targets: &[TargetResults]) {
    let _ = writeln!(
        md,
        "## Held-out measures of the selected checkpoints\n\n\
         Implicit reward = reference's denoising error minus the policy's (positive: the policy \
         fits the sample better than the reference). Action error: DDIM chunks against held-out \
         actions, normalised units.\n\n\
         | policy | selected step | val loss | margin | winners' reward | losers' reward | \
         winners' action error (at the start) | losers' action error |\n\
         |---|---|---|---|---|---|---|---|"
    );
    let cell = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.4}"));
    for t in targets {
        let variants = t.variants.iter().map(|v| &v.evaluated);
        for e in t.policies.iter().chain(variants) {
            let h = &e.policy.best;
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} | {} | {} | {} | {} |",
                e.policy.name,
                h.step,
                cell(h.validation_loss),
                cell(h.reward_margin),
                cell(h.winner_reward),
                cell(h.loser_reward),
                match h.starting_action_mse {
                    Some(start) => format!("{} ({start:.4})", cell(h.action_mse)),
                    None => cell(h.action_mse),
                },
                cell(h.loser_action_mse),
            );
        }
    }
    md.push('\n');
}

fn sweep_table(md: &mut String, targets: &[TargetResults]) {
    if targets.iter().all(|t| t.sweep.is_empty()) {
        return;
    }
    let _ = writeln!(
        md,
        "## Sample efficiency\n\n| task | method | winning demonstrations | score | success |\n\
         |---|---|---|---|---|"
    );
    for t in targets {
        for point in &t.sweep {
            let r = &point.evaluated.evaluation;
            let _ = writeln!(
                md,
                "| {} | {} | {} | {:.2} +- {:.2} | {:.2} |",
                t.roles.winners,
                point.method.name(),
                point.winners,
                r.score_mean,
                r.score_std,
                r.success_rate
            );
        }
    }
    md.push('\n');
}

/// A row of the variants table: variant, method, winners count, guidance weight.
type VariantKey<'a> = (&'a str, Method, Option<usize>, Option<f64>);

fn variant_key(run: &VariantRun) -> VariantKey<'_> {
    (run.variant.as_str(), run.method, run.winners, run.guidance)
}

/// The variants: a row per variant, method, winners count and guidance weight, its seeds
/// pooled; P(> DDPM) against every unguided DDPM run on as many winners (the variants', else
/// the main run or the sweep's).
fn variants_table(md: &mut String, targets: &[TargetResults]) {
    if targets.iter().all(|t| t.variants.is_empty()) {
        return;
    }
    let _ = writeln!(
        md,
        "## Variants\n\nEach trained on the same data from the reference (a variant `after` \
         another: from that variant's DDPM run, held as its reference); seeds pooled.\n\n\
         | task | variant | method | winners | seeds | score | success | P(> DDPM) |\n\
         |---|---|---|---|---|---|---|---|"
    );
    for t in targets {
        let mut groups: Vec<VariantKey> = Vec::new();
        for run in &t.variants {
            if !groups.contains(&variant_key(run)) {
                groups.push(variant_key(run));
            }
        }
        for (variant, method, winners, guidance) in groups {
            let runs: Vec<_> = (t.variants.iter())
                .filter(|r| variant_key(r) == (variant, method, winners, guidance))
                .collect();
            let scores: Vec<f64> = (runs.iter())
                .flat_map(|r| r.evaluated.evaluation.runs.iter().map(|run| run.score))
                .collect();
            let (mean, std) = mean_std(&scores);
            let pooled = SuccessCount::of_scores(&scores, SUCCESS_SCORE);
            let p = ddpm_scores(t, winners)
                .filter(|_| method != Method::Ddpm || guidance.is_some())
                .map(|ddpm| SuccessCount::of_scores(&ddpm, SUCCESS_SCORE))
                .map_or("-".into(), |ddpm| {
                    format!("{:.2}", probability_better(pooled, ddpm))
                });
            let _ = writeln!(
                md,
                "| {} | {variant} | {}{} | {} | {} | {mean:.2} +- {std:.2} | {:.2} | {p} |",
                t.roles.winners,
                method.name(),
                guidance.map_or(String::new(), |w| format!(
                    ", guided away from the losers at {w}"
                )),
                winners.map_or("main".into(), |n| n.to_string()),
                runs.len(),
                pooled.successes as f64 / pooled.runs.max(1) as f64,
            );
        }
    }
    md.push('\n');
}

/// Every unguided DDPM evaluation run on `winners` winning demonstrations (`None`: the main
/// runs'): the variants' if any, else the main DDPM run's or the sweep's point.
fn ddpm_scores(t: &TargetResults, winners: Option<usize>) -> Option<Vec<f64>> {
    let scores = |e: &Evaluated| {
        e.evaluation
            .runs
            .iter()
            .map(|r| r.score)
            .collect::<Vec<_>>()
    };
    let variants: Vec<f64> = (t.variants.iter())
        .filter(|r| r.method == Method::Ddpm && r.winners == winners && r.guidance.is_none())
        .flat_map(|r| scores(&r.evaluated))
        .collect();
    if !variants.is_empty() {
        return Some(variants);
    }
    match winners {
        None => (t.policies.iter()).find(|e| e.policy.method == Method::Ddpm),
        Some(n) => (t.sweep.iter())
            .find(|p| p.method == Method::Ddpm && p.winners == n)
            .map(|p| &p.evaluated),
    }
    .map(scores)
}

/// The improvement loop: a table per seed, a row per round, then the rounds pooled over seeds.
fn loop_table(md: &mut String, results: &LoopResults) {
    let l = &results.settings;
    let losers = match l.losers {
        LoserParts::Whole => "every policy segment of a losing rollout".to_string(),
        LoserParts::Marked { window_s } => {
            format!("a losing rollout's policy steps in the {window_s} s before each takeover")
        }
    };
    let _ = writeln!(
        md,
        "## The improvement loop ({}, {})\n\n\
         Round 0: DDPM on {} demonstrations; each round: {} rollouts of the deployed policy \
         with the expert taking over when it stalls, a rollout labelled win when the policy \
         reached a score of at least {SUCCESS_SCORE} with no takeover, then {} steps of {} \
         from the deployed policy on everything so far (a preference method's losers: \
         {losers}). A rollout's score includes what the expert did after taking over.\n",
        l.preference,
        l.method.name(),
        l.demos,
        l.rollouts,
        l.steps,
        l.method.name(),
    );
    for run in &results.runs {
        loop_run_table(md, run, results.runs.len() > 1);
    }
    if results.runs.len() > 1 {
        pooled_loop_table(md, results);
    }
}

/// One seed's loop, a row per round.
fn loop_run_table(md: &mut String, run: &LoopRun, name_seed: bool) {
    if name_seed {
        let _ = writeln!(md, "Seed {}:\n", run.seed);
    }
    md.push_str(
        "| round | rollouts: mean score (wins) | interventions | held-out score | success |\n\
         |---|---|---|---|---|\n",
    );
    for round in &run.rounds {
        let rollouts = match round.rollouts.len() {
            0 => "-".to_string(),
            n => format!(
                "{:.2} ({} of {n})",
                round.rollouts.iter().map(|r| r.score).sum::<f64>() / n as f64,
                round.wins
            ),
        };
        let r = &round.evaluated.evaluation;
        let _ = writeln!(
            md,
            "| {} | {rollouts} | {} | {:.2} +- {:.2} | {:.2} |",
            round.round,
            round.interventions(),
            r.score_mean,
            r.score_std,
            r.success_rate
        );
    }
    md.push('\n');
}

/// The rounds pooled over the seeds: does the loop raise the held-out score every round?
fn pooled_loop_table(md: &mut String, results: &LoopResults) {
    let seeds: Vec<String> = results
        .runs
        .iter()
        .map(|r| format!("s{}", r.seed))
        .collect();
    let _ = writeln!(
        md,
        "Pooled over the {} seeds:\n\n\
         | round | held-out score ({}) | mean | change | interventions so far (mean) | success |\n\
         |---|---|---|---|---|---|",
        seeds.len(),
        seeds.join(" / ")
    );
    let mut previous: Option<f64> = None;
    for pooled in results.pooled() {
        let k = pooled.round;
        let of_seeds: Vec<String> = (results.runs.iter())
            .map(|run| format!("{:.2}", run.rounds[k].evaluated.evaluation.score_mean))
            .collect();
        let success = (results.runs.iter())
            .map(|run| run.rounds[k].evaluated.evaluation.success_rate)
            .sum::<f64>()
            / results.runs.len() as f64;
        let change = previous.map_or("-".into(), |p| format!("{:+.2}", pooled.score - p));
        let _ = writeln!(
            md,
            "| {k} | {} | {:.2} | {change} | {:.1} | {success:.2} |",
            of_seeds.join(" / "),
            pooled.score,
            pooled.interventions_so_far
        );
        previous = Some(pooled.score);
    }
    md.push('\n');
}

/// Row names: the reference, then each method, as the first task orders them.
fn policy_names(targets: &[TargetResults]) -> Vec<String> {
    let mut names: Vec<String> = Vec::new();
    for t in targets {
        for e in &t.policies {
            let name = row_name(t, e);
            if !names.contains(&name) {
                names.push(name);
            }
        }
    }
    names
}

/// A policy's row: its method, or `reference`.
fn row_name(target: &TargetResults, e: &Evaluated) -> String {
    if e.policy.name == format!("reference-{}", target.roles.winners) {
        "reference".into()
    } else {
        e.policy.method.name().into()
    }
}

fn find<'a>(target: &'a TargetResults, row: &str) -> Option<&'a Evaluated> {
    target.policies.iter().find(|e| row_name(target, e) == row)
}

fn by_method(target: &TargetResults, method: Method) -> Option<&Evaluated> {
    find(target, method.name())
}

/// Every finished stage's time, in the order the stages finished.
fn stage_times(out: &Path) -> Result<Vec<(String, f64)>> {
    let dir = out.join("stages");
    let mut times = Vec::new();
    for entry in std::fs::read_dir(&dir).with_context(|| format!("reading {}", dir.display()))? {
        let path = entry?.path();
        let Some(name) = path.file_name().and_then(|n| n.to_str()) else {
            continue;
        };
        let Some(stage) = name
            .strip_suffix(".json")
            .filter(|s| !s.ends_with(".partial"))
        else {
            continue;
        };
        let text = std::fs::read_to_string(&path)?;
        let value: serde_json::Value = serde_json::from_str(&text)?;
        let modified = std::fs::metadata(&path)?.modified()?;
        times.push((
            modified,
            stage.to_string(),
            value["seconds"].as_f64().unwrap_or(0.0),
        ));
    }
    times.sort_by_key(|a| a.0);
    Ok(times.into_iter().map(|(_, n, s)| (n, s)).collect())
}
