//! Evaluating a checkpoint in the simulated rig with the paper's step-wise score (mean and
//! standard deviation over runs, success rate at 0.75) and the end reason of every run.
//!
//! Each run is `crease rollout`'s episode without the recording: the control loop on a stepped
//! clock at the rig's 50 Hz, the safety filter, and the stepped executor with the same
//! observation builder and action schedule as the window's runner. Simulated time stands still
//! while the policy thinks, so results do not depend on the machine's speed.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use anyhow::{Context, Result, bail};
use policy::executor::{SteppedExecutor, check_fits};
use policy::{ObservationConfig, Precision, checkpoint};
use rig::{ControlSource, RigCommand};
use serde::{Deserialize, Serialize};
use sim::driver::SimDriver;
use sim::{SimOptions, SimRig, Task, TaskLibrary};

use crate::ab_test::SuccessCount;
use crate::stepped_policy::{self, SharedPolicy, SteppedPolicy};

/// What [`evaluate`] rolls out: a checkpoint on one task, `runs` seeds from `first_seed`.
#[derive(Debug, Clone)]
pub struct EvalPlan<'a> {
    pub checkpoint: &'a Path,
    /// Garment folder; `None` for the default assets.
    pub assets: Option<&'a Path>,
    pub garment: &'a str,
    pub pref: &'a str,
    pub runs: u64,
    pub first_seed: u64,
    pub precision: Precision,
    /// Set from another thread to fail before the next run.
    pub stop: Option<&'a AtomicBool>,
}

/// One evaluation episode.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Run {
    pub seed: u64,
    pub score: f64,
    pub end_reason: String,
    /// The end in words, with its details.
    pub end_detail: Option<String>,
    pub sim_seconds: f64,
}

/// A checkpoint's evaluation on one task.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Report {
    pub checkpoint: String,
    pub task: rig::task::TaskKey,
    pub runs: Vec<Run>,
    pub score_mean: f64,
    pub score_std: f64,
    /// Fraction of runs with score >= [`SUCCESS_SCORE`].
    pub success_rate: f64,
    pub end_reasons: BTreeMap<String, usize>,
    pub device: String,
    /// The number format inference ran in.
    pub precision: Precision,
}

impl Report {
    /// Its runs that reached [`SUCCESS_SCORE`], for the Bayesian A/B test.
    pub fn successes(&self) -> SuccessCount {
        let scores: Vec<f64> = self.runs.iter().map(|r| r.score).collect();
        SuccessCount::of_scores(&scores, SUCCESS_SCORE)
    }
}

/// The mean and (population) standard deviation of scores; (0, 0) for none.
pub(crate) fn mean_std(scores: &[f64]) -> (f64, f64) {
    let n = scores.len().max(1) as f64;
    let mean = scores.iter().sum::<f64>() / n;
    let variance = scores.iter().map(|s| (s - mean).powi(2)).sum::<f64>() / n;
    (mean, variance.sqrt())
}

/// The paper's success threshold on the step-wise score.
pub const SUCCESS_SCORE: f64 = 0.75;

/// The first evaluation seed by default: clear of the seeds demonstrations are recorded with.
pub const FIRST_SEED: u64 = 1_000_000;

/// Rolls the plan's checkpoint out `runs` times on its task (seeds `first_seed`, +1, ...) and
/// scores every run; `on_run` sees each as it ends. Fails before the next run once the plan's
/// `stop` is set.
pub fn evaluate(plan: &EvalPlan, on_run: &mut dyn FnMut(&Run)) -> Result<Report> {
    let EvalPlan {
        checkpoint: checkpoint_dir,
        runs,
        first_seed,
        ..
    } = *plan;
    if runs == 0 {
        bail!("an evaluation needs at least 1 run");
    }
    let (policy, task, image_size) = load_for_sim(
        checkpoint_dir,
        plan.assets,
        plan.garment,
        plan.pref,
        plan.precision,
    )?;
    let device = policy.device();
    let precision = policy.inference_precision();
    let policy = Arc::new(Mutex::new(SteppedPolicy::new(SteppedExecutor::new(policy))));
    let runs: Vec<Run> = (0..runs)
        .map(|k| {
            if plan.stop.is_some_and(|stop| stop.load(Ordering::Relaxed)) {
                bail!("stopped after {k} of {runs} runs");
            }
            let run = rollout(&policy, &task, first_seed + k, image_size, &mut |_, _| {})?;
            on_run(&run);
            Ok(run)
        })
        .collect::<Result<_>>()?;
    let n = runs.len() as f64;
    let (mean, std) = mean_std(&runs.iter().map(|r| r.score).collect::<Vec<_>>());
    let mut end_reasons = BTreeMap::new();
    for run in &runs {
        *end_reasons.entry(run.end_reason.clone()).or_insert(0) += 1;
    }
    Ok(Report {
        checkpoint: checkpoint_dir.display().to_string(),
        task: task.key(),
        success_rate: runs.iter().filter(|r| r.score >= SUCCESS_SCORE).count() as f64 / n,
        runs,
        score_mean: mean,
        score_std: std,
        end_reasons,
        device: policy::device::describe(device),
        precision,
    })
}

/// Loads a checkpoint for inference in `precision` and the simulated task it will run on,
/// refusing a policy that does not fit the task's rig (actions, cameras, state); returns the
/// square image size to render.
pub fn load_for_sim(
    checkpoint_dir: &Path,
    assets: Option<&Path>,
    garment: &str,
    pref: &str,
    precision: Precision,
) -> Result<(policy::DiffusionPolicy, sim::Task, u32)> {
    let device = policy::device::select_device();
    let (mut policy, _) = checkpoint::load(checkpoint_dir, device)
        .with_context(|| format!("loading checkpoint {}", checkpoint_dir.display()))?;
    policy.prepare_for_inference(precision);
    let library = TaskLibrary::load(assets).context("loading the garments")?;
    let task = library
        .task(garment, pref)
        .with_context(|| format!("task {garment}/{pref}"))?;
    // Before the shapes: they would only say how another robot's policy differs.
    policy::executor::check_robot(&policy.config).with_context(|| {
        format!(
            "{} cannot drive the simulated rig",
            checkpoint_dir.display()
        )
    })?;
    let image_size = match &policy.config.observation {
        ObservationConfig::Images {
            image_size: [h, w], ..
        } => {
            if h != w {
                bail!(
                    "{}: the simulator renders square images, the policy reads {w}x{h}",
                    checkpoint_dir.display()
                );
            }
            *h as u32
        }
        ObservationConfig::LowDim { .. } => sim::DEFAULT_IMAGE_SIZE,
    };
    let rig = SimRig::describe(&task, SimOptions::with_image_size(image_size));
    check_fits(&policy.config, &rig, task.garment.landmarks.len()).with_context(|| {
        format!(
            "{} cannot drive the simulated rig of {}",
            checkpoint_dir.display(),
            task.key()
        )
    })?;
    Ok((policy, task, image_size))
}

/// One episode driven by the policy: the same stepped control loop and policy source as
/// `crease rollout`, with nothing recorded; simulated time stands still while it infers.
/// `on_action` sees each action of the policy with the rig time it was due at.
pub fn rollout(
    policy: &SharedPolicy,
    task: &Task,
    seed: u64,
    image_size: u32,
    on_action: &mut dyn FnMut(u64, &RigCommand),
) -> Result<Run> {
    // The sampler's noise is drawn from the run's seed too, so a run repeats exactly.
    policy::tch::manual_seed(seed as i64);
    let rig = SimDriver::new(SimRig::new(
        task,
        seed,
        SimOptions::with_image_size(image_size),
    ));
    let (control, _) = stepped_policy::run_episode(
        policy,
        rig,
        None,
        |c| c,
        |tick| {
            if let (ControlSource::Policy, Some(action)) = (tick.controller, &tick.proposal) {
                on_action(tick.state.time_ns, action);
            }
        },
    )?;
    let sim = control.rig().sim();
    let report = sim.score();
    Ok(Run {
        seed,
        score: report.score,
        end_reason: report.end.map_or("none".into(), |r| r.to_string()),
        end_detail: report.end_detail.clone(),
        sim_seconds: sim.time_s(),
    })
}

impl Report {
    /// The report as the catalog keeps an evaluation.
    pub fn record(&self) -> recorder::EvaluationRecord {
        recorder::EvaluationRecord {
            task: self.task.to_string(),
            runs: self.runs.len() as i64,
            score_mean: self.score_mean,
            score_std: self.score_std,
            success_rate: self.success_rate,
            precision: self.precision.name().into(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::tests::{Quiet, one_winner};

    #[test]
    fn a_stop_ends_the_evaluation_before_its_next_run() {
        let dir = tempfile::tempdir().unwrap();
        let request = one_winner(dir.path());
        let trained = crate::train::train_dataset(&request, None, &mut Quiet).unwrap();
        let stop = AtomicBool::new(false);
        let plan = EvalPlan {
            checkpoint: &trained.last,
            assets: None,
            garment: "trousers",
            pref: "pref_1",
            runs: 3,
            first_seed: FIRST_SEED,
            precision: Precision::F32,
            stop: Some(&stop),
        };
        let mut ended = 0;
        let error = evaluate(&plan, &mut |_| {
            ended += 1;
            stop.store(true, Ordering::Relaxed);
        })
        .unwrap_err();
        assert_eq!(format!("{error:#}"), "stopped after 1 of 3 runs");
        assert_eq!(ended, 1);
    }
}
