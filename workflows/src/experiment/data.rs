//! The experiment's data stages: scripted demonstrations of each preference, early policies,
//! and the rollouts of those policies that the scripted expert takes over.

use std::path::Path;

use anyhow::{Context, Result};
use policy::Precision;
use recorder::{Dataset, LabelOutcome};
use rig::{ArmSide, RigCommand};
use serde::{Deserialize, Serialize};
use sim::{SimOptions, TaskLibrary};
use teleop::supervisor::AutoTakeoverConfig;

use super::plan::{CheckedPlan, Roles};
use super::stages::ExperimentObserver;
use super::training::{TrainStage, TrainedPolicy, Tuning};
use crate::record::record_expert_episode;
use crate::rollout::{RolloutRequest, roll_out};

/// One recorded episode of the experiment's data.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DataEpisode {
    pub id: String,
    pub seed: u64,
    /// The simulator's step-wise score of the whole episode.
    pub score: f64,
    /// Takeover segments (rollouts only).
    pub takeovers: usize,
}

/// The data of one preference: demonstrations, then takeover rollouts.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PreferenceData {
    pub preference: String,
    pub demos: Vec<DataEpisode>,
    /// The early policy whose rollouts were taken over (none when the plan asks for none).
    pub early: Option<TrainedPolicy>,
    pub takeovers: Vec<DataEpisode>,
}

/// The sizes of one preference's data, as its roles need them.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Needs {
    pub demos: usize,
    pub takeovers: usize,
}

/// Records (or reads back) every preference's data that the plan's roles need.
pub fn preference_data(
    plan: &CheckedPlan,
    context: &super::Context,
    observer: &mut dyn ExperimentObserver,
) -> Result<Vec<PreferenceData>> {
    let all = &context.library.garment(&plan.garment)?.preferences;
    let mut data = Vec::new();
    for (name, needs) in needed_preferences(plan) {
        let index = all
            .iter()
            .position(|p| p.name == name)
            .expect("checked plan") as u64;
        data.push(one_preference(
            plan, context, index, &name, needs, observer,
        )?);
    }
    Ok(data)
}

/// The preferences the plan's roles use (in role order), with how much data of each.
pub fn needed_preferences(plan: &CheckedPlan) -> Vec<(String, Needs)> {
    let mut names: Vec<&String> = Vec::new();
    for roles in &plan.targets {
        for name in [&roles.winners, &roles.losers, &roles.reference] {
            if !names.contains(&name) {
                names.push(name);
            }
        }
    }
    names
        .into_iter()
        .map(|n| (n.clone(), needs(plan, n)))
        .collect()
}

fn one_preference(
    plan: &CheckedPlan,
    context: &super::Context,
    index: u64,
    pref: &str,
    needs: Needs,
    observer: &mut dyn ExperimentObserver,
) -> Result<PreferenceData> {
    let first_seed = 10_000 * (index + 1);
    let demos = record_demos(plan, context, pref, needs.demos, first_seed, observer)?;
    if needs.takeovers == 0 {
        return Ok(PreferenceData {
            preference: pref.to_string(),
            demos,
            early: None,
            takeovers: Vec::new(),
        });
    }
    let early_demos = &demos[..plan.settings.preference_demos.min(demos.len())];
    let early = TrainStage {
        name: format!("early-{pref}"),
        method: policy::loss::Method::Ddpm,
        pref: pref.to_string(),
        episodes: early_demos.iter().map(|e| e.id.clone()).collect(),
        steps: plan.settings.early_steps,
        lr: plan.settings.scratch_lr,
        init: None,
        reference: None,
        tuning: Tuning::default(),
    }
    .run(plan, context, observer)?;
    let rollouts = Rollouts {
        stage: format!("takeovers-{pref}"),
        pref,
        policy: &early,
        count: needs.takeovers,
        first_seed: first_seed + 5_000,
    };
    let takeovers = rollouts.record(plan, context, observer)?;
    Ok(PreferenceData {
        preference: pref.to_string(),
        demos,
        early: Some(early),
        takeovers,
    })
}

/// `count` scripted demonstrations of `pref`, seeds `first_seed`, +1, ... (a stage).
fn record_demos(
    plan: &CheckedPlan,
    context: &super::Context,
    pref: &str,
    count: usize,
    first_seed: u64,
    observer: &mut dyn ExperimentObserver,
) -> Result<Vec<DataEpisode>> {
    let task = context.library.task(&plan.garment, pref)?;
    let options = SimOptions::with_image_size(plan.settings.image_size);
    let name = format!("demos-{pref}");
    context.stages.items(&name, count, observer, |k| {
        let mut dataset = context.dataset()?;
        let episode = record_expert_episode(&mut dataset, &task, first_seed + k as u64, options)?;
        Ok(DataEpisode {
            id: episode.id,
            seed: episode.seed,
            score: episode.outcome.score.score,
            takeovers: 0,
        })
    })
}

/// Recorded rollouts of a policy that the expert takes over when the score stalls (a stage).
pub struct Rollouts<'a> {
    pub stage: String,
    pub pref: &'a str,
    pub policy: &'a TrainedPolicy,
    pub count: usize,
    /// Seeds `first_seed`, +1, ...
    pub first_seed: u64,
}

impl Rollouts<'_> {
    /// Records the rollouts (or reads back those a finished or killed run kept).
    pub fn record(
        &self,
        plan: &CheckedPlan,
        context: &super::Context,
        observer: &mut dyn ExperimentObserver,
    ) -> Result<Vec<DataEpisode>> {
        (context.stages).items(&self.stage, self.count, observer, |k| {
            self.one(plan, context, self.first_seed + k as u64)
        })
    }

    fn one(&self, plan: &CheckedPlan, context: &super::Context, seed: u64) -> Result<DataEpisode> {
        let request = RolloutRequest {
            checkpoint: context.out.join(&self.policy.checkpoint),
            assets: context.assets.clone(),
            garment: plan.garment.clone(),
            preference: self.pref.to_string(),
            episodes: 1,
            first_seed: seed,
            auto_takeover: Some(AutoTakeoverConfig {
                stall_s: plan.settings.stall_s,
            }),
            precision: Precision::F32,
        };
        let mut dataset = context.dataset()?;
        let rollout = roll_out(&mut dataset, &request, &mut |_| {})?
            .pop()
            .context("a rollout of one episode made none")?;
        Ok(DataEpisode {
            id: rollout.id,
            seed: rollout.seed,
            score: rollout.score,
            takeovers: rollout.takeovers.len(),
        })
    }
}

/// How much data of `pref` the plan's roles use: the reference's, each side's of the
/// preference data, the sweep's winners and the loop's demonstrations.
fn needs(plan: &CheckedPlan, pref: &str) -> Needs {
    let s = &plan.settings;
    let sweep_max = s.sweep_winners.iter().copied().max().unwrap_or(0);
    let mut needs = Needs::default();
    let mut need = |demos: usize, takeovers: usize| {
        needs.demos = needs.demos.max(demos);
        needs.takeovers = needs.takeovers.max(takeovers);
    };
    for roles in &plan.targets {
        if roles.reference == pref {
            need(s.reference_demos, s.reference_takeovers);
        }
        if roles.losers == pref {
            need(s.preference_demos, s.preference_takeovers);
        }
        if roles.winners == pref {
            need(s.preference_demos, s.preference_takeovers);
            if plan.sweep.iter().any(|(p, _)| p == pref) {
                need(sweep_max, 0);
            }
            if let Some(improvement_loop) =
                (plan.improvement_loop.as_ref()).filter(|l| l.preference == pref)
            {
                need(improvement_loop.demos, 0);
            }
        }
    }
    needs
}

/// The episodes of one role: the first `demos` demonstrations and `takeovers` rollouts.
pub fn role_episodes(data: &PreferenceData, demos: usize, takeovers: usize) -> Vec<String> {
    (data.demos.iter().take(demos))
        .chain(data.takeovers.iter().take(takeovers))
        .map(|e| e.id.clone())
        .collect()
}

/// Labels the losers' episodes `lose` for the winners' preference (once; a stage).
pub fn label_losers(
    roles: &Roles,
    losers: &[String],
    context: &super::Context,
    observer: &mut dyn ExperimentObserver,
) -> Result<usize> {
    context
        .stages
        .once(&format!("labels-{}", roles.winners), observer, |_| {
            let dataset = context.dataset()?;
            for id in losers {
                dataset.catalog().label(
                    id,
                    &roles.winners,
                    LabelOutcome::Lose,
                    "crease experiment",
                )?;
            }
            Ok(losers.len())
        })
}

/// Marks where each loser departs from the winners' preference (once; a stage), as the
/// simulator's step comparison says (`sim::Preference::departures_from`): the time of the
/// departing arm's gripper change in the episode's commands, the earliest over arms. Before it
/// the loser folded as a winner would, so it is neither win nor lose there. A loser that never
/// makes that change keeps its whole-episode label. Returns how many were marked.
pub fn mark_lose_from(
    garment: &str,
    roles: &Roles,
    losers: &[String],
    context: &super::Context,
    observer: &mut dyn ExperimentObserver,
) -> Result<usize> {
    let name = format!("lose-from-{}", roles.winners);
    context.stages.once(&name, observer, |_| {
        let garment = context.library.garment(garment)?;
        let departures = (garment.preference(&roles.losers)?)
            .departures_from(garment.preference(&roles.winners)?);
        let dataset = context.dataset()?;
        let mut marked = 0;
        for id in losers {
            let reader = dataset.open_episode(id)?;
            let start = reader.time_range().0;
            let departed = (departures.iter())
                .filter_map(|d| nth_gripper_change(reader.commands(), d.arm, d.gripper_changes))
                .min();
            if let Some(at) = departed {
                let from_ns = at.saturating_sub(start);
                let annotator = "crease experiment (the scorer's departure)";
                (dataset.catalog()).label_lose_from(id, &roles.winners, from_ns, annotator)?;
                marked += 1;
            }
        }
        Ok(marked)
    })
}

/// When `arm`'s commanded gripper crosses half open for the `n`th time (the first command's
/// time for n = 0); `None` if it changes fewer times.
fn nth_gripper_change(commands: &[(u64, RigCommand)], arm: ArmSide, n: usize) -> Option<u64> {
    let closed = |command: &RigCommand| command.arms.get(arm).gripper < 0.5;
    let (first_time, first) = commands.first()?;
    if n == 0 {
        return Some(*first_time);
    }
    let mut state = closed(first);
    (commands.iter())
        .filter(|(_, command)| {
            let changed = closed(command) != state;
            state = closed(command);
            changed
        })
        .nth(n - 1)
        .map(|(time, _)| *time)
}

/// Opens the experiment's dataset, creating it (with the garment's preferences) the first time.
pub fn open_dataset(path: &Path, library: &TaskLibrary, garment: &str) -> Result<Dataset> {
    let dataset = Dataset::create_or_open(path)?;
    for preference in &library.garment(garment)?.preferences {
        dataset.catalog().upsert_preference(&recorder::Preference {
            garment: garment.to_string(),
            name: preference.name.clone(),
            description: preference.description.clone(),
        })?;
    }
    Ok(dataset)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rig::{ArmCommand, EePose, PerArm};

    #[test]
    fn the_nth_gripper_change_is_found_in_an_arms_commands() {
        let command = |right_gripper: f64| RigCommand {
            arms: PerArm {
                left: ArmCommand {
                    target: EePose::default(),
                    gripper: 1.0,
                },
                right: ArmCommand {
                    target: EePose::default(),
                    gripper: right_gripper,
                },
            },
        };
        // Open, closing over two commands, closed, opening: changes at 30 and 60.
        let commands: Vec<_> = [(10, 1.0), (20, 0.7), (30, 0.3), (40, 0.0), (60, 0.9)]
            .into_iter()
            .map(|(t, g)| (t, command(g)))
            .collect();
        let change = |arm, n| nth_gripper_change(&commands, arm, n);
        assert_eq!(change(ArmSide::Right, 0), Some(10));
        assert_eq!(change(ArmSide::Right, 1), Some(30));
        assert_eq!(change(ArmSide::Right, 2), Some(60));
        assert_eq!(change(ArmSide::Right, 3), None);
        assert_eq!(change(ArmSide::Left, 1), None);
    }
}
