//! The loop crease exists for, measured in the simulator: round 0 is a DDPM policy on a few
//! demonstrations of the winners' preference; each later round rolls the deployed policy out
//! with the expert taking over when it stalls, labels every rollout (see [`policy_won`]),
//! retrains from the deployed policy with the loop's method on everything gathered so far, and
//! evaluates the result on the held-out seeds. Training reads the rollouts as `crease train`
//! does: the expert's takeover segments are winners, a losing rollout's policy segments losers;
//! a preference method also gets the plan's losers (the other preference's data, labelled
//! `lose`), as a lab has them. With several training seeds, each seed runs the whole loop
//! from its own round 0 on the same data and rollout seeds.

use anyhow::Result;
use policy::loss::Method;
use recorder::LabelOutcome;
use serde::{Deserialize, Serialize};

use super::data::{DataEpisode, Rollouts};
use super::plan::{CheckedPlan, LoopSettings};
use super::stages::ExperimentObserver;
use super::training::{TrainStage, TrainedPolicy, Tuning};
use super::{Context, Evaluated, evaluate_stage};
use crate::evaluate::SUCCESS_SCORE;
use crate::train::LoserParts;

/// What the loop measured.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LoopResults {
    pub settings: LoopSettings,
    /// A loop per training seed, in the settings' order.
    pub runs: Vec<LoopRun>,
}

/// The loop of one training seed.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LoopRun {
    pub seed: u64,
    /// Round 0 first.
    pub rounds: Vec<LoopRound>,
}

/// One round pooled over the seeds' loops.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PooledRound {
    pub round: usize,
    /// Mean over seeds of the held-out score's mean.
    pub score: f64,
    /// Mean over seeds of the interventions made up to and including this round.
    pub interventions_so_far: f64,
}

impl LoopResults {
    /// Each round's held-out score and interventions so far, averaged over the seeds.
    pub fn pooled(&self) -> Vec<PooledRound> {
        let seeds = self.runs.len().max(1) as f64;
        let rounds = self.runs.iter().map(|r| r.rounds.len()).min().unwrap_or(0);
        (0..rounds)
            .map(|k| {
                let mean =
                    |f: &dyn Fn(&LoopRun) -> f64| self.runs.iter().map(f).sum::<f64>() / seeds;
                PooledRound {
                    round: k,
                    score: mean(&|run| run.rounds[k].evaluated.evaluation.score_mean),
                    interventions_so_far: mean(&|run| run.interventions_to(k) as f64),
                }
            })
            .collect()
    }
}

impl LoopRun {
    /// Interventions in rounds up to and including `round`.
    pub fn interventions_to(&self, round: usize) -> usize {
        self.rounds[..=round]
            .iter()
            .map(LoopRound::interventions)
            .sum()
    }
}

/// One round: the rollouts of the policy deployed when it began, and the policy it trained.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LoopRound {
    pub round: usize,
    /// None in round 0.
    pub rollouts: Vec<DataEpisode>,
    /// Rollouts labelled `win`.
    pub wins: usize,
    /// The round's policy on the held-out seeds.
    pub evaluated: Evaluated,
}

impl LoopRound {
    /// Takeover segments in the round's rollouts: the expert's (a person's) interventions.
    pub fn interventions(&self) -> usize {
        self.rollouts.iter().map(|r| r.takeovers).sum()
    }
}

/// The data the loop starts from: the winners' demonstrations and, for preference methods,
/// the plan's losers.
pub struct LoopData<'a> {
    pub demos: &'a [String],
    pub losers: &'a [String],
}

/// Runs (or continues) the loop's rounds, once per seed.
pub fn run(
    plan: &CheckedPlan,
    settings: &LoopSettings,
    data: LoopData<'_>,
    context: &Context,
    observer: &mut dyn ExperimentObserver,
) -> Result<LoopResults> {
    let runs = (settings.seeds.iter())
        .map(|&seed| run_seed(plan, settings, seed, &data, context, observer))
        .collect::<Result<Vec<_>>>()?;
    Ok(LoopResults {
        settings: settings.clone(),
        runs,
    })
}

/// One seed's loop. Its stages are named as a single-seed loop's, with `-sS` after seed 0's
/// (so a folder run before seeds existed continues), and `-markedWs` after a loop whose losers
/// are only the policy steps before each takeover.
fn run_seed(
    plan: &CheckedPlan,
    settings: &LoopSettings,
    seed: u64,
    data: &LoopData<'_>,
    context: &Context,
    observer: &mut dyn ExperimentObserver,
) -> Result<LoopRun> {
    let pref = settings.preference.as_str();
    let seeded = |name: String| match seed {
        0 => name,
        s => format!("{name}-s{s}"),
    };
    let losers = match settings.losers {
        LoserParts::Whole => String::new(),
        LoserParts::Marked { window_s } => format!("-marked{window_s}s"),
    };
    let method = settings.method.name();
    let name = |round: usize| seeded(format!("loop-{pref}-{method}{losers}-r{round}"));
    let mut episodes: Vec<String> = data.demos.iter().take(settings.demos).cloned().collect();
    let mut deployed = TrainStage {
        // Round 0 is DDPM whatever the method: loops of every method share it.
        name: seeded(format!("loop-{pref}-r0")),
        method: Method::Ddpm,
        pref: pref.to_string(),
        episodes: episodes.clone(),
        steps: plan.settings.early_steps,
        lr: plan.settings.scratch_lr,
        init: None,
        reference: None,
        tuning: Tuning::default(),
    }
    .with_seed(seed)
    .run(plan, context, observer)?;
    let mut rounds = vec![LoopRound {
        round: 0,
        rollouts: Vec::new(),
        wins: 0,
        evaluated: evaluate_stage(plan, deployed.clone(), pref, context, observer)?,
    }];
    for round in 1..=settings.rounds {
        let rollouts = Rollouts {
            stage: format!("{}-rollouts", name(round)),
            pref,
            policy: &deployed,
            count: settings.rollouts,
            first_seed: 50_000 + 1_000 * round as u64,
        }
        .record(plan, context, observer)?;
        let wins = label(
            &format!("{}-labels", name(round)),
            pref,
            &rollouts,
            context,
            observer,
        )?;
        episodes.extend(rollouts.iter().map(|r| r.id.clone()));
        deployed = retrain(plan, settings, &name(round), &episodes, data, &deployed)
            .with_seed(seed)
            .run(plan, context, observer)?;
        rounds.push(LoopRound {
            round,
            rollouts,
            wins,
            evaluated: evaluate_stage(plan, deployed.clone(), pref, context, observer)?,
        });
    }
    Ok(LoopRun { seed, rounds })
}

/// Whether a rollout wins: the policy reached [`SUCCESS_SCORE`] on its own. A takeover means
/// the expert (a person, on a real rig) had to step in, and the score after it is partly the
/// expert's: the expert finishes almost every fold it takes over.
pub fn policy_won(rollout: &DataEpisode) -> bool {
    rollout.takeovers == 0 && rollout.score >= SUCCESS_SCORE
}

/// Labels each rollout `win` or `lose` by [`policy_won`] (once; a stage); returns the wins.
fn label(
    stage: &str,
    pref: &str,
    rollouts: &[DataEpisode],
    context: &Context,
    observer: &mut dyn ExperimentObserver,
) -> Result<usize> {
    context.stages.once(stage, observer, |_| {
        let dataset = context.dataset()?;
        for rollout in rollouts {
            let outcome = match policy_won(rollout) {
                true => LabelOutcome::Win,
                false => LabelOutcome::Lose,
            };
            (dataset.catalog()).label(&rollout.id, pref, outcome, "crease experiment loop")?;
        }
        Ok(rollouts.iter().filter(|r| policy_won(r)).count())
    })
}

/// A round's retraining from the deployed policy: DDPM from its weights, or a preference
/// method against it, frozen; seed 0 (see [`TrainStage::with_seed`]).
fn retrain(
    plan: &CheckedPlan,
    settings: &LoopSettings,
    name: &str,
    episodes: &[String],
    data: &LoopData<'_>,
    deployed: &TrainedPolicy,
) -> TrainStage {
    let mut episodes = episodes.to_vec();
    if settings.method.is_preference() {
        episodes.extend(data.losers.iter().cloned());
    }
    TrainStage {
        name: name.to_string(),
        method: settings.method,
        pref: settings.preference.clone(),
        episodes,
        steps: settings.steps,
        lr: plan.settings.method_lr,
        init: None,
        reference: Some(deployed.checkpoint.clone()),
        tuning: Tuning {
            losers: settings.losers,
            ..Tuning::default()
        },
    }
}
