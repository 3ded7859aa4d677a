//! `crease experiment`: the paper's protocol run end to end in the simulator, resumably.
//!
//! For each winners' preference of the plan, the garment's next preference gives the losers and
//! the one after it the reference, as in the paper's cycle. The stages, in order:
//! 1. `calibrate`: one expert episode, a few training steps and one policy episode, timed, for
//!    the plan's cost estimate.
//! 2. per preference the roles need: `demos-P` (scripted), `early-P` (a DDPM policy on the
//!    first demonstrations) and `takeovers-P` (its rollouts, taken over by the expert when they
//!    stall; only the taken-over segments are data).
//! 3. per winners' preference W: `labels-W` (the losers labelled `lose` for W), `reference-W`
//!    (DDPM on the reference preference's demonstrations and takeovers), `W-METHOD` for every
//!    method (DDPM on the winners, from the reference's weights; the preference methods
//!    against the frozen reference), `eval-W-POLICY` (the same held-out seeds for every
//!    policy), and the sample-efficiency sweep `W-METHOD-nN` with N winning demonstrations.
//!    With the losers labelled, `lose-from-W` marks each where it departs from W's fold (the
//!    scorer's step comparison); the plan's variants then train `W-METHOD-VARIANT[-nN][-sS]`
//!    (N winning demonstrations, seed S) from the same reference on the same data, with
//!    `eval-W-...` each.
//! 4. the improvement loop, when the plan has one (see [`improvement_loop`]): `loop-W-r0` (round
//!    0, shared by loops of every method), then `loop-W-METHOD-rR` for round R's policy, with its
//!    `-rollouts` and `-labels`, and `eval-W-loop-...`.
//! 5. the report: `report.md` and `results.json`, rewritten from the stages every run.
//!
//! Everything lands in one ordinary crease dataset under `OUT/dataset`, checkpoints in its
//! `checkpoints/` folder, so the window opens the experiment's episodes and policies.

pub mod improvement_loop;
pub mod plan;
pub mod report;
pub mod stages;

mod calibrate;
mod data;
mod figure;
mod training;

use std::path::{Path, PathBuf};

use anyhow::{Context as _, Result, bail};
use policy::Precision;
use policy::data::Outcome;
use policy::loss::Method;
use recorder::Dataset;
use serde::{Deserialize, Serialize};
use sim::TaskLibrary;

pub use calibrate::{Calibration, Estimate};
pub use data::{DataEpisode, PreferenceData};
pub use improvement_loop::{LoopResults, LoopRound};
pub use plan::{CheckedPlan, LoopSettings, Plan, Roles, Scale, ScoreCurve, Settings, Variant};
pub use stages::{ExperimentObserver, Stages};
pub use training::{HeldOut, TrainedPolicy};

use crate::evaluate::{EvalPlan, FIRST_SEED, Report, evaluate};
use crate::guide::GuideRequest;
use training::{TrainStage, Tuning};

/// The checkpoints' folder, relative to the experiment folder.
pub const CHECKPOINTS: &str = "dataset/checkpoints";

/// Where an experiment runs.
#[derive(Debug, Clone)]
pub struct ExperimentRequest {
    pub plan: CheckedPlan,
    /// The experiment folder; a folder with stages in it is continued.
    pub out: PathBuf,
    /// Garment folder; `None` for the default assets.
    pub assets: Option<PathBuf>,
}

/// Everything an experiment measured, as `results.json` holds it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Results {
    pub garment: String,
    pub scale: Scale,
    pub settings: Settings,
    pub calibration: Calibration,
    pub estimate: Estimate,
    pub data: Vec<PreferenceData>,
    pub targets: Vec<TargetResults>,
    #[serde(default)]
    pub improvement_loop: Option<LoopResults>,
}

/// The policies of one winners' preference and their evaluations.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TargetResults {
    pub roles: Roles,
    /// The reference on its own preference: how well the starting point folds its own way.
    pub reference_on_own: Evaluated,
    /// The reference, then each method, on the winners' preference.
    pub policies: Vec<Evaluated>,
    /// The sample-efficiency sweep: method, winners, evaluation.
    pub sweep: Vec<SweepPoint>,
    /// The plan's variants, a run per method, winners count and seed.
    #[serde(default)]
    pub variants: Vec<VariantRun>,
}

/// One training run of a variant, evaluated.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct VariantRun {
    pub variant: String,
    pub method: Method,
    /// First N winning demonstrations; `None`: the main runs' winners.
    pub winners: Option<usize>,
    pub seed: u64,
    pub evaluated: Evaluated,
    /// The simulator score of the weights kept during training, if the variant asked for it.
    pub curve: Vec<CurvePoint>,
    /// A DDPM run guided away from the losers at this weight; `None`: the run as trained.
    #[serde(default)]
    pub guidance: Option<f64>,
}

/// The weights of one training step, scored in the simulator beside their held-out measures.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CurvePoint {
    pub step: usize,
    pub held_out: HeldOut,
    pub evaluation: Report,
}

/// A trained policy and its evaluation on a task.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Evaluated {
    pub policy: TrainedPolicy,
    pub evaluation: Report,
}

/// One point of the sample-efficiency sweep.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SweepPoint {
    pub method: Method,
    pub winners: usize,
    pub evaluated: Evaluated,
}

/// What the stages share: the folder, the garments, the stage files.
pub struct Context {
    pub out: PathBuf,
    pub assets: Option<PathBuf>,
    pub library: TaskLibrary,
    pub stages: Stages,
}

impl Context {
    fn dataset_path(&self) -> PathBuf {
        self.out.join("dataset")
    }

    fn dataset(&self) -> Result<Dataset> {
        Ok(Dataset::open(self.dataset_path())?)
    }
}

/// Runs (or continues) the experiment, then writes its report.
pub fn run_experiment(
    request: &ExperimentRequest,
    observer: &mut dyn ExperimentObserver,
) -> Result<Results> {
    let plan = &request.plan;
    std::fs::create_dir_all(&request.out)
        .with_context(|| format!("creating {}", request.out.display()))?;
    let context = Context {
        out: request.out.clone(),
        assets: request.assets.clone(),
        library: TaskLibrary::load(request.assets.as_deref()).context("loading the garments")?,
        stages: Stages::new(&request.out)?,
    };
    check_same_settings(&request.out, plan)?;
    data::open_dataset(&context.dataset_path(), &context.library, &plan.garment)?;
    let calibration = calibrate::calibrate(plan, &context, observer)?;
    let estimate = Estimate::of(plan, &calibration);
    observer.line(&estimate.describe());
    let data = data::preference_data(plan, &context, observer)?;
    let targets = (plan.targets.iter())
        .map(|roles| one_target(plan, roles, &data, &context, observer))
        .collect::<Result<Vec<_>>>()?;
    let improvement_loop = (plan.improvement_loop.as_ref())
        .map(|settings| run_loop(plan, settings, &data, &context, observer))
        .transpose()?;
    let results = Results {
        garment: plan.garment.clone(),
        scale: plan.scale,
        settings: plan.settings.clone(),
        calibration,
        estimate,
        data,
        targets,
        improvement_loop,
    };
    report::write(&request.out, &results)?;
    Ok(results)
}

/// What fixes the meaning of every stage file: the garment and the settings. A folder is only
/// continued with the same ones (methods and preferences may be added: their stages are new).
#[derive(Debug, PartialEq, Serialize, Deserialize)]
struct FolderSettings {
    garment: String,
    settings: Settings,
}

fn check_same_settings(out: &Path, plan: &CheckedPlan) -> Result<()> {
    let path = out.join("settings.json");
    let wanted = FolderSettings {
        garment: plan.garment.clone(),
        settings: plan.settings.clone(),
    };
    let Ok(text) = std::fs::read_to_string(&path) else {
        return stages::write_json(&path, &wanted);
    };
    let kept: FolderSettings = serde_json::from_str(&text)
        .with_context(|| format!("{}: not an experiment's settings", path.display()))?;
    if kept != wanted {
        let (kept, wanted) = (serde_json::to_value(&kept)?, serde_json::to_value(&wanted)?);
        let differs = (kept["settings"].as_object().into_iter().flatten())
            .find(|(k, v)| wanted["settings"].get(k.as_str()) != Some(v))
            .map_or("garment".to_string(), |(k, _)| format!("settings.{k}"));
        bail!(
            "{} was run with other settings ({differs}: {} then, {} now); continue it with \
             the same plan and scale, or use a new --out",
            out.display(),
            setting(&kept, &differs),
            setting(&wanted, &differs)
        );
    }
    Ok(())
}

/// The value at a dotted `path` of a JSON object, as text.
fn setting(value: &serde_json::Value, path: &str) -> String {
    let found = path.split('.').try_fold(value, |v, key| v.get(key));
    found.map_or("none".into(), |v| v.to_string())
}

/// The improvement loop on its preference's demonstrations and losers.
fn run_loop(
    plan: &CheckedPlan,
    settings: &LoopSettings,
    data: &[PreferenceData],
    context: &Context,
    observer: &mut dyn ExperimentObserver,
) -> Result<LoopResults> {
    let of = |pref: &str| data.iter().find(|d| d.preference == pref);
    let roles = (plan.targets.iter())
        .find(|r| r.winners == settings.preference)
        .expect("checked plan: the loop's preference is a target");
    let (winners, losers) = (of(&roles.winners), of(&roles.losers));
    let (winners, losers) = (
        winners.expect("data was recorded for every role"),
        losers.expect("data was recorded for every role"),
    );
    let demos: Vec<String> = winners.demos.iter().map(|d| d.id.clone()).collect();
    let s = &plan.settings;
    let losers = data::role_episodes(losers, s.preference_demos, s.preference_takeovers);
    let start = improvement_loop::LoopData {
        demos: &demos,
        losers: &losers,
    };
    improvement_loop::run(plan, settings, start, context, observer)
}

/// The reference, every method and the sweep for one winners' preference.
fn one_target(
    plan: &CheckedPlan,
    roles: &Roles,
    data: &[PreferenceData],
    context: &Context,
    observer: &mut dyn ExperimentObserver,
) -> Result<TargetResults> {
    let of = |pref: &str| {
        data.iter()
            .find(|d| d.preference == pref)
            .expect("data was recorded for every role")
    };
    let s = &plan.settings;
    let (demos, takeovers) = (s.preference_demos, s.preference_takeovers);
    let winners = data::role_episodes(of(&roles.winners), demos, takeovers);
    let losers = data::role_episodes(of(&roles.losers), demos, takeovers);
    data::label_losers(roles, &losers, context, observer)?;
    data::mark_lose_from(&plan.garment, roles, &losers, context, observer)?;
    let reference = TrainStage {
        name: format!("reference-{}", roles.winners),
        method: Method::Ddpm,
        pref: roles.reference.clone(),
        episodes: data::role_episodes(
            of(&roles.reference),
            s.reference_demos,
            s.reference_takeovers,
        ),
        steps: s.reference_steps,
        lr: s.scratch_lr,
        init: None,
        reference: None,
        tuning: Tuning::default(),
    }
    .run(plan, context, observer)?;
    let evaluate_on = |policy: TrainedPolicy, pref: &str, observer: &mut dyn ExperimentObserver| {
        evaluate_stage(plan, policy, pref, context, observer)
    };
    let reference_on_own = evaluate_on(reference.clone(), &roles.reference, observer)?;
    let mut policies = vec![evaluate_on(reference.clone(), &roles.winners, observer)?];
    for &method in &plan.methods {
        let trained = method_stage(plan, roles, method, &reference, &winners, &losers)
            .run(plan, context, observer)?;
        policies.push(evaluate_on(trained, &roles.winners, observer)?);
    }
    let sweep = sample_efficiency(
        plan,
        roles,
        of(&roles.winners),
        &losers,
        &reference,
        context,
        observer,
    )?;
    let mut variants = Vec::new();
    for variant in &plan.variants {
        let data = (of(&roles.winners), &winners[..], &losers[..]);
        let start = VariantStart {
            reference: &reference,
            earlier: &variants,
        };
        let runs = run_variant(plan, roles, variant, data, start, context, observer)?;
        variants.extend(runs);
    }
    Ok(TargetResults {
        roles: roles.clone(),
        reference_on_own,
        policies,
        sweep,
        variants,
    })
}

/// What a variant's runs start from: the reference policy, or an earlier variant's DDPM run.
struct VariantStart<'a> {
    reference: &'a TrainedPolicy,
    /// The runs of the variants before it.
    earlier: &'a [VariantRun],
}

impl VariantStart<'_> {
    /// The policy a run of `variant` at `winners` and `seed` starts from and is anchored to.
    fn of(&self, variant: &Variant, winners: Option<usize>, seed: u64) -> &TrainedPolicy {
        let Some(after) = &variant.after else {
            return self.reference;
        };
        let run = self.earlier.iter().find(|run| {
            (
                &run.variant,
                run.method,
                run.winners,
                run.seed,
                run.guidance,
            ) == (after, Method::Ddpm, winners, seed, None)
        });
        &run.expect("checked plan: the earlier variant trains DDPM at these winners and seeds")
            .evaluated
            .policy
    }
}

/// A variant's runs: each method at each winners count and seed, trained from the reference
/// (or the earlier variant's DDPM run it names) and evaluated. `data`: the winners' recorded
/// data, the main runs' winners, the losers.
fn run_variant(
    plan: &CheckedPlan,
    roles: &Roles,
    variant: &Variant,
    (recorded, main_winners, losers): (&PreferenceData, &[String], &[String]),
    start: VariantStart<'_>,
    context: &Context,
    observer: &mut dyn ExperimentObserver,
) -> Result<Vec<VariantRun>> {
    let mut runs = Vec::new();
    for &method in &variant.methods {
        for &winners in &variant.winners {
            let demos = match winners {
                Some(n) => data::role_episodes(recorded, n, 0),
                None => main_winners.to_vec(),
            };
            for &seed in &variant.seeds {
                let reference = start.of(variant, winners, seed);
                let mut stage = method_stage(plan, roles, method, reference, &demos, losers);
                stage.name = run_name(&format!("{}-{}", stage.name, variant.name), winners, seed);
                (stage.steps, stage.lr) = (variant.steps, variant.lr);
                stage.tuning = Tuning {
                    beta: variant.beta,
                    ddpm_weight: variant.ddpm_weight,
                    losers: variant.losers,
                    seed,
                    clip_grad_norm: variant.clip_grad_norm,
                    nearest_pairs: variant.nearest_pairs,
                    keep_every: variant.score_curve.map(|curve| curve.every),
                    fit: Outcome::Win,
                };
                let trained = stage.run(plan, context, observer)?;
                let curve = match variant.score_curve {
                    Some(curve) => {
                        let run = CurveRun {
                            start: reference,
                            trained: &trained,
                            method,
                        };
                        score_curve(plan, run, curve, &roles.winners, context, observer)?
                    }
                    None => Vec::new(),
                };
                runs.push(VariantRun {
                    variant: variant.name.clone(),
                    method,
                    winners,
                    seed,
                    evaluated: evaluate_stage(plan, trained, &roles.winners, context, observer)?,
                    curve,
                    guidance: None,
                });
                if method == Method::Ddpm && !variant.guidance.is_empty() {
                    let trained = runs.last().expect("just pushed").evaluated.policy.clone();
                    let run = RunToGuide {
                        variant,
                        stage: &stage,
                        trained: &trained,
                        winners,
                        seed,
                    };
                    runs.extend(guided_runs(plan, roles, run, losers, context, observer)?);
                }
            }
        }
    }
    Ok(runs)
}

/// A variant run's stage name: `base`, then `-nN` for a winners count and `-sS` for a seed
/// other than 0.
fn run_name(base: &str, winners: Option<usize>, seed: u64) -> String {
    let mut name = base.to_string();
    if let Some(n) = winners {
        name = format!("{name}-n{n}");
    }
    if seed != 0 {
        name = format!("{name}-s{seed}");
    }
    name
}

/// A variant's DDPM run that is also scored guided away from the losers.
struct RunToGuide<'a> {
    variant: &'a Variant,
    /// The run's training stage, which the losers' model copies but for its data.
    stage: &'a TrainStage,
    trained: &'a TrainedPolicy,
    winners: Option<usize>,
    seed: u64,
}

/// A model of the losers trained as the DDPM run was (same start, steps, learning rate and
/// seed: where winners and losers agree the two models then agree too), and the run guided
/// away from it at each of the variant's weights, each evaluated.
fn guided_runs(
    plan: &CheckedPlan,
    roles: &Roles,
    run: RunToGuide<'_>,
    losers: &[String],
    context: &Context,
    observer: &mut dyn ExperimentObserver,
) -> Result<Vec<VariantRun>> {
    let (variant, winners, seed) = (run.variant, run.winners, run.seed);
    let base = format!("{}-{}-{}", roles.winners, Method::Ddpm.name(), variant.name);
    let losers_model = TrainStage {
        name: run_name(&format!("{base}-losers"), winners, seed),
        episodes: losers.to_vec(),
        tuning: Tuning {
            fit: Outcome::Lose,
            keep_every: None,
            ..run.stage.tuning
        },
        ..run.stage.clone()
    }
    .run(plan, context, observer)?;
    let mut runs = Vec::new();
    for &weight in &variant.guidance {
        let name = run_name(&format!("{base}-guided-{weight}"), winners, seed);
        let guided = guide_stage(&name, run.trained, &losers_model, weight, context, observer)?;
        runs.push(VariantRun {
            variant: variant.name.clone(),
            method: Method::Ddpm,
            winners,
            seed,
            evaluated: evaluate_stage(plan, guided, &roles.winners, context, observer)?,
            curve: Vec::new(),
            guidance: Some(weight),
        });
    }
    Ok(runs)
}

/// `policy` guided away from `losers` at `weight`, written as the checkpoint of the stage
/// `name`; its held-out measures are the policy's, since guidance changes only sampling.
fn guide_stage(
    name: &str,
    policy: &TrainedPolicy,
    losers: &TrainedPolicy,
    weight: f64,
    context: &Context,
    observer: &mut dyn ExperimentObserver,
) -> Result<TrainedPolicy> {
    context.stages.once(name, observer, |_| {
        let checkpoint = PathBuf::from(CHECKPOINTS).join(name);
        crate::guide::guide(&GuideRequest {
            policy: context.out.join(&policy.checkpoint),
            losers: context.out.join(&losers.checkpoint),
            weight,
            out: context.out.join(&checkpoint),
        })?;
        Ok(TrainedPolicy {
            name: name.to_string(),
            checkpoint,
            ..policy.clone()
        })
    })
}

/// The sweep's methods trained and evaluated with the first N winning demonstrations (no
/// takeovers), for each N of the settings; the losers as in the main runs.
fn sample_efficiency(
    plan: &CheckedPlan,
    roles: &Roles,
    winners: &PreferenceData,
    losers: &[String],
    reference: &TrainedPolicy,
    context: &Context,
    observer: &mut dyn ExperimentObserver,
) -> Result<Vec<SweepPoint>> {
    let mut points = Vec::new();
    let swept = plan.sweep.iter().filter(|(p, _)| *p == roles.winners);
    for &(_, method) in swept {
        for &n in &plan.settings.sweep_winners {
            let demos = data::role_episodes(winners, n, 0);
            let mut stage = method_stage(plan, roles, method, reference, &demos, losers);
            stage.name = format!("{}-n{n}", stage.name);
            let trained = stage.run(plan, context, observer)?;
            points.push(SweepPoint {
                method,
                winners: n,
                evaluated: evaluate_stage(plan, trained, &roles.winners, context, observer)?,
            });
        }
    }
    Ok(points)
}

/// A method's run from the reference: DDPM on the winners from the reference's weights, a
/// preference method on winners and losers against the frozen reference.
fn method_stage(
    plan: &CheckedPlan,
    roles: &Roles,
    method: Method,
    reference: &TrainedPolicy,
    winners: &[String],
    losers: &[String],
) -> TrainStage {
    let mut episodes = winners.to_vec();
    if method.is_preference() {
        episodes.extend(losers.iter().cloned());
    }
    TrainStage {
        name: format!("{}-{}", roles.winners, method.name()),
        method,
        pref: roles.winners.clone(),
        episodes,
        steps: plan.settings.method_steps,
        lr: plan.settings.method_lr,
        init: None,
        // DDPM ignores the reference as a loss term and starts from its weights.
        reference: Some(reference.checkpoint.clone()),
        tuning: Tuning::default(),
    }
}

/// A run whose score curve is drawn: the weights it started from, what it trained, and how.
struct CurveRun<'a> {
    start: &'a TrainedPolicy,
    trained: &'a TrainedPolicy,
    method: Method,
}

/// Scores the weights a run started from (step 0) and those it kept every `curve.every` steps,
/// each on `pref` (a stage each).
fn score_curve(
    plan: &CheckedPlan,
    run: CurveRun<'_>,
    curve: ScoreCurve,
    pref: &str,
    context: &Context,
    observer: &mut dyn ExperimentObserver,
) -> Result<Vec<CurvePoint>> {
    let trained = run.trained;
    let start = {
        let name = format!("eval-{pref}-{}-step-0", trained.name);
        let weights = context.out.join(&run.start.checkpoint);
        let evaluation =
            evaluate_checkpoint(plan, &name, &weights, pref, curve.runs, context, observer)?;
        CurvePoint {
            step: 0,
            held_out: HeldOut::at_start(run.method),
            evaluation,
        }
    };
    let folder = context.out.join(CHECKPOINTS).join(&trained.name);
    let last = trained.last.step;
    let kept = (1..=last / curve.every).map(|k| {
        let step = k * curve.every;
        let weights = folder.join(policy::train::kept_step(step));
        let kept = policy::checkpoint::read_info(&weights).with_context(|| {
            format!(
                "{} kept no weights at step {step}: it was trained before its variant set \
                     score_every; remove its stage file and checkpoint folder to train it again",
                trained.name
            )
        })?;
        let held_out = HeldOut::of(&kept.training);
        let name = format!("eval-{pref}-{}-step-{step}", trained.name);
        let evaluation =
            evaluate_checkpoint(plan, &name, &weights, pref, curve.runs, context, observer)?;
        Ok(CurvePoint {
            step,
            held_out,
            evaluation,
        })
    });
    std::iter::once(Ok(start)).chain(kept).collect()
}

/// Evaluates a policy on `pref` over the plan's held-out seeds (a stage).
fn evaluate_stage(
    plan: &CheckedPlan,
    policy: TrainedPolicy,
    pref: &str,
    context: &Context,
    observer: &mut dyn ExperimentObserver,
) -> Result<Evaluated> {
    let name = format!("eval-{pref}-{}", policy.name);
    let checkpoint = context.out.join(&policy.checkpoint);
    let runs = plan.settings.eval_runs;
    let evaluation = evaluate_checkpoint(plan, &name, &checkpoint, pref, runs, context, observer)?;
    Ok(Evaluated { policy, evaluation })
}

/// Evaluates `checkpoint` on `pref` in `runs` runs from the first held-out seed, as the
/// stage `name`.
fn evaluate_checkpoint(
    plan: &CheckedPlan,
    name: &str,
    checkpoint: &Path,
    pref: &str,
    runs: u64,
    context: &Context,
    observer: &mut dyn ExperimentObserver,
) -> Result<Report> {
    context.stages.once(name, observer, |observer| {
        let eval = EvalPlan {
            checkpoint,
            assets: context.assets.as_deref(),
            garment: &plan.garment,
            pref,
            runs,
            first_seed: FIRST_SEED,
            precision: Precision::F32,
            stop: None,
        };
        let mut done = 0;
        evaluate(&eval, &mut |_| {
            done += 1;
            observer.stage_progress(name, done, runs as usize);
        })
    })
}

/// The experiment folder's report files.
pub fn report_path(out: &Path) -> PathBuf {
    out.join("report.md")
}
