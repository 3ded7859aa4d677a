//! The loop crease exists for, measured in the simulator: round 0 is a DDPM policy on a few
//! demonstrations of the winners' preference; each later round rolls the deployed policy out
//! with the expert taking over when it stalls, labels every rollout (see [`policy_won`]),
//! retrains from the deployed policy with the loop's method on everything gathered so far, and
//! evaluates the result on the held-out seeds. Training reads the rollouts as `crease train`
//! does: the expert's takeover segments are winners, a losing rollout's policy segments losers;
//! a preference method also gets the plan's losers (the other preference's data, labelled
//! `lose`), as a lab has them.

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

/// What the loop measured.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LoopResults {
    pub settings: LoopSettings,
    /// Round 0 first.
    pub rounds: Vec<LoopRound>,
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

/// Runs (or continues) the loop's rounds.
pub fn run(
    plan: &CheckedPlan,
    settings: &LoopSettings,
    data: LoopData<'_>,
    context: &Context,
    observer: &mut dyn ExperimentObserver,
) -> Result<LoopResults> {
    let pref = settings.preference.as_str();
    let name = |round: usize| format!("loop-{pref}-{}-r{round}", settings.method.name());
    let mut episodes: Vec<String> = data.demos.iter().take(settings.demos).cloned().collect();
    let mut deployed = TrainStage {
        // Round 0 is DDPM whatever the method: loops of every method share it.
        name: format!("loop-{pref}-r0"),
        method: Method::Ddpm,
        pref: pref.to_string(),
        episodes: episodes.clone(),
        steps: plan.settings.early_steps,
        lr: plan.settings.scratch_lr,
        init: None,
        reference: None,
        tuning: Tuning::default(),
    }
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
        deployed = retrain(plan, settings, &name(round), &episodes, &data, &deployed)
            .run(plan, context, observer)?;
        rounds.push(LoopRound {
            round,
            rollouts,
            wins,
            evaluated: evaluate_stage(plan, deployed.clone(), pref, context, observer)?,
        });
    }
    Ok(LoopResults {
        settings: settings.clone(),
        rounds,
    })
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
/// method against it, frozen.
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
        tuning: Tuning::default(),
    }
}
