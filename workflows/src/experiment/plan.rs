//! The plan of `crease experiment`: which garment and preferences, which methods, at which
//! scale, read from a TOML file and checked before anything runs.

use std::path::Path;

use anyhow::{Context, Result, bail};
use policy::loss::Method;
use serde::{Deserialize, Serialize};

use crate::train::LoserParts;

/// An experiment plan, as written in its file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Plan {
    /// The garment whose preferences take the paper's roles.
    pub garment: String,
    /// The winners' preferences to align for. For each, the garment's next preference (in file
    /// order, wrapping round) gives the losers and the one after it the reference.
    pub preferences: Vec<String>,
    pub scale: Scale,
    /// Methods by their command-line names; default: all six.
    #[serde(default = "all_methods")]
    pub methods: Vec<String>,
    /// The sample-efficiency sweep, if any.
    #[serde(default)]
    pub sample_efficiency: Option<SweepPlan>,
    /// The improvement loop, if any.
    #[serde(default, rename = "loop")]
    pub improvement_loop: Option<LoopPlan>,
    /// Values that replace the scale's (any field of [`Settings`]).
    #[serde(default)]
    pub settings: toml::Table,
    /// Configurations run beside the main runs on the same data and reference.
    #[serde(default)]
    pub variants: Vec<VariantPlan>,
}

/// A configuration of training settings for some methods, trained from the folder's reference
/// on its data, as `[[variants]]` in a plan. Unset fields take the main runs' values.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VariantPlan {
    /// Part of its stages' names: letters, digits, `-` and `_`.
    pub name: String,
    pub methods: Vec<String>,
    /// Which parts of the losers train: `{ mode = "whole" }` or `{ mode = "marked", window_s =
    /// 2.0 }` (the default: from the scorer's lose-from marks on).
    pub losers: Option<LoserParts>,
    /// Loss temperature; default: the paper's for the method.
    pub beta: Option<f64>,
    /// Weight of a DDPM term on the winners (preference methods only).
    #[serde(default)]
    pub ddpm_weight: f64,
    pub lr: Option<f64>,
    pub steps: Option<usize>,
    /// Training seeds, one run each; default `[0]`.
    pub seeds: Option<Vec<u64>>,
    /// Train on only the first N winning demonstrations (no takeovers), one run per N, as the
    /// sample-efficiency sweep does; default: the main runs' winners.
    pub winners: Option<Vec<usize>>,
    /// Clip the gradients' global norm to this (the reference codes use 1.0); default: none.
    pub clip_grad_norm: Option<f64>,
    /// DPO and RPO: pair each winner with the loser nearest in state; default: random pairs.
    #[serde(default)]
    pub nearest_pairs: bool,
    /// Start from, and for preference methods hold as the frozen reference, the DDPM run of
    /// this earlier variant at the same winners and seed, instead of the reference policy.
    /// DPO's authors do this when the reference did not produce the data ("Preferred-FT"):
    /// here the reference folds another preference, and a loss anchored to it cannot move far
    /// from it. DDPM after it is the control: as many more steps on the winners alone.
    pub after: Option<String>,
    /// Also score the weights every this many steps in the simulator (a score-against-steps
    /// curve beside the held-out margin); default: only the selected checkpoint.
    pub score_every: Option<usize>,
    /// Simulator runs per point of that curve; default [`CURVE_RUNS`].
    pub score_runs: Option<u64>,
    /// Guidance weights: each DDPM run also gets a model of the losers, fitted from the same
    /// start with the same settings, and is scored guided away from it at each weight
    /// (`crease policy guide`); default: none.
    #[serde(default)]
    pub guidance: Vec<f64>,
}

/// Simulator runs per point of a score-against-steps curve: a fifth of a full evaluation's
/// time each, enough to see a trend that the final 20 runs then measure.
pub const CURVE_RUNS: u64 = 4;

/// When a variant's weights are scored during training.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScoreCurve {
    /// Steps between points.
    pub every: usize,
    /// Simulator runs per point.
    pub runs: u64,
}

/// A checked variant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Variant {
    pub name: String,
    pub methods: Vec<Method>,
    pub losers: LoserParts,
    pub beta: Option<f64>,
    pub ddpm_weight: f64,
    pub lr: f64,
    pub steps: usize,
    pub seeds: Vec<u64>,
    /// `None`: the main runs' winners.
    pub winners: Vec<Option<usize>>,
    pub clip_grad_norm: Option<f64>,
    pub nearest_pairs: bool,
    /// The earlier variant whose DDPM runs this one starts from and is anchored to.
    pub after: Option<String>,
    pub score_curve: Option<ScoreCurve>,
    /// Loser-guidance weights its DDPM runs are also scored at.
    #[serde(default)]
    pub guidance: Vec<f64>,
}

/// The sweep over the number of winning demonstrations.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepPlan {
    /// Winners' preferences to sweep (a subset of the plan's).
    pub preferences: Vec<String>,
    /// Methods to sweep; default: the plan's.
    #[serde(default)]
    pub methods: Vec<String>,
}

/// The loop crease exists for: round 0 a policy on a few demonstrations, then each round its
/// rollouts taken over by the expert, labelled by score, and a retraining from it.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoopPlan {
    /// The winners' preference the loop folds for (one of the plan's).
    pub preference: String,
    /// The method each round retrains with.
    pub method: String,
    /// Sizes that replace the scale's (see [`LoopSettings`]).
    pub rounds: Option<usize>,
    pub demos: Option<usize>,
    pub rollouts: Option<usize>,
    pub steps: Option<usize>,
    /// Training seeds, one loop each from its own round 0; default `[0]`.
    pub seeds: Option<Vec<u64>>,
    /// Which parts of a losing rollout a preference method trains on; default `{ mode =
    /// "whole" }`, every policy segment.
    pub losers: Option<LoserParts>,
}

/// The improvement loop of a checked plan, with its sizes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LoopSettings {
    pub preference: String,
    pub method: Method,
    /// Rounds after round 0.
    pub rounds: usize,
    /// Scripted demonstrations round 0's policy trains on.
    pub demos: usize,
    /// Rollouts of the deployed policy per round.
    pub rollouts: usize,
    /// Training steps of each round's retraining.
    pub steps: usize,
    /// Training seeds, one loop each.
    #[serde(default = "first_seed")]
    pub seeds: Vec<u64>,
    #[serde(default = "whole_losers")]
    pub losers: LoserParts,
}

fn first_seed() -> Vec<u64> {
    vec![0]
}

fn whole_losers() -> LoserParts {
    LoserParts::Whole
}

/// How big an experiment is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Scale {
    /// Seconds to minutes: every stage runs, on tiny data; what CI runs.
    Smoke,
    /// What a 2-core machine finishes in a few hours per task, low-dimensional observations.
    Cpu,
    /// The paper's settings, for a GPU.
    Paper,
}

/// Every count and training setting of a run, fixed by the scale and the plan's overrides.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Settings {
    /// Policy preset: paper, lite or lite-lowdim.
    pub preset: String,
    /// Camera image size the simulator renders and records, pixels (square).
    pub image_size: u32,
    /// Scripted demonstrations in the reference's data.
    pub reference_demos: usize,
    /// Takeover rollouts in the reference's data.
    pub reference_takeovers: usize,
    /// Scripted demonstrations per side (winners, losers) of the preference data.
    pub preference_demos: usize,
    /// Takeover rollouts per side of the preference data.
    pub preference_takeovers: usize,
    /// Training steps of the early policies whose rollouts the expert takes over.
    pub early_steps: usize,
    /// Training steps of the reference policy.
    pub reference_steps: usize,
    /// Training steps of each method.
    pub method_steps: usize,
    pub batch: usize,
    /// Learning rate of policies trained from scratch (early, reference).
    pub scratch_lr: f64,
    /// Learning rate of every method, fine-tuned from the reference.
    pub method_lr: f64,
    /// Held-out evaluation and checkpoint every this many steps.
    pub eval_every: usize,
    /// Evaluation runs per policy.
    pub eval_runs: u64,
    /// Numbers of winning demonstrations of the sample-efficiency sweep.
    pub sweep_winners: Vec<usize>,
    /// Seconds without score progress before the expert takes over.
    pub stall_s: f64,
}

impl Scale {
    /// The scale's name in plan files and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Scale::Smoke => "smoke",
            Scale::Cpu => "cpu",
            Scale::Paper => "paper",
        }
    }

    /// Parses a scale's name.
    pub fn parse(name: &str) -> Result<Scale> {
        [Scale::Smoke, Scale::Cpu, Scale::Paper]
            .into_iter()
            .find(|s| s.name() == name)
            .with_context(|| format!("`{name}` is not a scale: smoke, cpu or paper"))
    }

    /// The scale's own settings.
    pub fn settings(self) -> Settings {
        match self {
            Scale::Smoke => Settings {
                preset: "lite-lowdim".into(),
                image_size: 16,
                reference_demos: 2,
                reference_takeovers: 1,
                preference_demos: 2,
                preference_takeovers: 1,
                early_steps: 4,
                reference_steps: 6,
                method_steps: 4,
                batch: 8,
                scratch_lr: 1e-4,
                method_lr: 3e-5,
                eval_every: 2,
                eval_runs: 1,
                sweep_winners: vec![1, 2],
                stall_s: 2.0,
            },
            Scale::Cpu => Settings {
                preset: "lite-lowdim".into(),
                image_size: 32,
                reference_demos: 70,
                reference_takeovers: 30,
                preference_demos: 40,
                preference_takeovers: 20,
                early_steps: 1500,
                reference_steps: 6000,
                method_steps: 2000,
                batch: 64,
                scratch_lr: 4e-4,
                method_lr: 1e-4,
                eval_every: 250,
                eval_runs: 10,
                sweep_winners: vec![20, 35, 50, 65, 80, 95],
                stall_s: 8.0,
            },
            Scale::Paper => Settings {
                preset: "paper".into(),
                image_size: 96,
                reference_demos: 70,
                reference_takeovers: 30,
                preference_demos: 40,
                preference_takeovers: 20,
                early_steps: 20_000,
                reference_steps: 100_000,
                method_steps: 100_000,
                batch: 64,
                scratch_lr: 1e-4,
                method_lr: 3e-5,
                eval_every: 5000,
                eval_runs: 10,
                sweep_winners: vec![20, 35, 50, 65, 80, 95],
                stall_s: 8.0,
            },
        }
    }
}

/// A plan checked against the garment library: methods parsed, settings merged, roles known.
#[derive(Debug, Clone)]
pub struct CheckedPlan {
    pub garment: String,
    pub scale: Scale,
    pub settings: Settings,
    pub methods: Vec<Method>,
    pub targets: Vec<Roles>,
    /// (winners' preference, method) pairs of the sample-efficiency sweep.
    pub sweep: Vec<(String, Method)>,
    pub improvement_loop: Option<LoopSettings>,
    pub variants: Vec<Variant>,
}

/// The paper's roles for one winners' preference.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Roles {
    pub winners: String,
    pub losers: String,
    pub reference: String,
}

impl Plan {
    /// Reads a plan file.
    pub fn read(path: &Path) -> Result<Plan> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        toml::from_str(&text).with_context(|| format!("{}: not a valid plan", path.display()))
    }

    /// Checks the plan against the garment's preferences (in their file order).
    pub fn check(&self, garment_preferences: &[String]) -> Result<CheckedPlan> {
        let methods = parse_methods(&self.methods, "methods")?;
        if methods.is_empty() {
            bail!("methods: name at least one of ddpm, dpo, rpo, kto, rko, rko-norw");
        }
        if garment_preferences.len() < 3 {
            bail!(
                "{} has {} preferences; the paper's roles need three",
                self.garment,
                garment_preferences.len()
            );
        }
        if self.preferences.is_empty() {
            bail!(
                "preferences: name at least one of {}",
                garment_preferences.join(", ")
            );
        }
        let targets = (self.preferences.iter())
            .map(|p| roles(p, &self.garment, garment_preferences))
            .collect::<Result<Vec<_>>>()?;
        let sweep = match &self.sample_efficiency {
            None => Vec::new(),
            Some(plan) => {
                let swept = match plan.methods.is_empty() {
                    true => methods.clone(),
                    false => parse_methods(&plan.methods, "sample_efficiency.methods")?,
                };
                let mut pairs = Vec::new();
                for pref in &plan.preferences {
                    if !self.preferences.contains(pref) {
                        bail!("sample_efficiency.preferences: {pref} is not one of preferences");
                    }
                    pairs.extend(swept.iter().map(|&m| (pref.clone(), m)));
                }
                pairs
            }
        };
        let settings = merge_settings(self.scale, &self.settings)?;
        let improvement_loop = (self.improvement_loop.as_ref())
            .map(|l| l.check(self.scale, &self.preferences))
            .transpose()?;
        let mut variants: Vec<Variant> = Vec::new();
        for plan in &self.variants {
            let variant = plan.check(&settings)?;
            if variants.iter().any(|v| v.name == variant.name) {
                bail!("variants: two are named {}", variant.name);
            }
            if let Some(after) = &variant.after {
                check_after(&variant, variants.iter().find(|v| &v.name == after))?;
            }
            variants.push(variant);
        }
        Ok(CheckedPlan {
            garment: self.garment.clone(),
            scale: self.scale,
            settings,
            methods,
            targets,
            sweep,
            improvement_loop,
            variants,
        })
    }
}

impl VariantPlan {
    fn check(&self, settings: &Settings) -> Result<Variant> {
        let at = format!("variants.{}", self.name);
        let named = |c: char| c.is_ascii_alphanumeric() || c == '-' || c == '_';
        if self.name.is_empty() || !self.name.chars().all(named) {
            bail!("{at}: a variant's name is letters, digits, `-` and `_`");
        }
        let methods = parse_methods(&self.methods, &format!("{at}.methods"))?;
        if methods.is_empty() {
            bail!("{at}.methods: name at least one method");
        }
        if self.ddpm_weight != 0.0 && methods.contains(&Method::Ddpm) {
            bail!("{at}.ddpm_weight: adds a DDPM term to a preference loss; ddpm has no other");
        }
        check_window(self.losers.unwrap_or_default(), &at)?;
        let seeds = self.seeds.clone().unwrap_or_else(|| vec![0]);
        let winners = match &self.winners {
            None => vec![None],
            Some(counts) => counts.iter().map(|&n| Some(n)).collect(),
        };
        if let Some(norm) = self.clip_grad_norm
            && !(norm.is_finite() && norm > 0.0)
        {
            bail!("{at}.clip_grad_norm: {norm} is not a positive norm");
        }
        if seeds.is_empty() || winners.is_empty() || winners.contains(&Some(0)) {
            bail!("{at}: seeds and winners need at least one entry, and winners no 0");
        }
        if !self.guidance.is_empty() && !methods.contains(&Method::Ddpm) {
            bail!("{at}.guidance: guides the variant's DDPM runs; add ddpm to its methods");
        }
        if let Some(weight) = (self.guidance.iter()).find(|w| !(w.is_finite() && **w > 0.0)) {
            bail!("{at}.guidance: {weight} is not a positive weight");
        }
        let steps = self.steps.unwrap_or(settings.method_steps);
        let score_curve = match (self.score_every, self.score_runs) {
            (None, None) => None,
            (None, Some(_)) => bail!("{at}.score_runs: set score_every too"),
            (Some(every), runs) => {
                if every == 0 || every >= steps || runs == Some(0) {
                    bail!(
                        "{at}.score_every: {every} is not a step count between 1 and the \
                         run's {steps} steps, or score_runs is 0"
                    );
                }
                Some(ScoreCurve {
                    every,
                    runs: runs.unwrap_or(CURVE_RUNS),
                })
            }
        };
        Ok(Variant {
            name: self.name.clone(),
            methods,
            losers: self.losers.unwrap_or_default(),
            beta: self.beta,
            ddpm_weight: self.ddpm_weight,
            lr: self.lr.unwrap_or(settings.method_lr),
            steps,
            seeds,
            winners,
            clip_grad_norm: self.clip_grad_norm,
            nearest_pairs: self.nearest_pairs,
            after: self.after.clone(),
            score_curve,
            guidance: self.guidance.clone(),
        })
    }
}

/// Checks that `variant` can start from `earlier`'s DDPM runs: at winners counts and seeds that
/// `earlier` trained DDPM at.
fn check_after(variant: &Variant, earlier: Option<&Variant>) -> Result<()> {
    let at = format!("variants.{}.after", variant.name);
    let after = variant.after.as_deref().unwrap_or_default();
    let Some(earlier) = earlier else {
        bail!("{at}: {after} is not a variant named before this one");
    };
    if !earlier.methods.contains(&Method::Ddpm) {
        bail!("{at}: {after} trains no ddpm run to start from");
    }
    let covered = |w: &Option<usize>| earlier.winners.contains(w);
    if !variant.winners.iter().all(covered)
        || !variant.seeds.iter().all(|s| earlier.seeds.contains(s))
    {
        bail!("{at}: {after} trains other winners counts or seeds than this variant");
    }
    Ok(())
}

impl LoopPlan {
    /// The loop's sizes: the scale's, with the plan's in their place.
    fn check(&self, scale: Scale, preferences: &[String]) -> Result<LoopSettings> {
        if !preferences.contains(&self.preference) {
            bail!(
                "loop.preference: {} is not one of preferences",
                self.preference
            );
        }
        let method =
            Method::parse(&self.method).with_context(|| format!("loop.method: {}", self.method))?;
        let (rounds, demos, rollouts, steps) = match scale {
            Scale::Smoke => (2, 2, 2, 4),
            Scale::Cpu => (3, 10, 10, 1000),
            Scale::Paper => (3, 10, 10, 20_000),
        };
        let sizes = [
            ("rounds", self.rounds.unwrap_or(rounds)),
            ("demos", self.demos.unwrap_or(demos)),
            ("rollouts", self.rollouts.unwrap_or(rollouts)),
            ("steps", self.steps.unwrap_or(steps)),
        ];
        if let Some((name, _)) = sizes.iter().find(|(_, v)| *v == 0) {
            bail!("loop.{name} must be at least 1");
        }
        let seeds = self.seeds.clone().unwrap_or_else(first_seed);
        if seeds.is_empty() {
            bail!("loop.seeds: name at least one seed");
        }
        let losers = self.losers.unwrap_or(LoserParts::Whole);
        check_window(losers, "loop")?;
        Ok(LoopSettings {
            preference: self.preference.clone(),
            method,
            rounds: sizes[0].1,
            demos: sizes[1].1,
            rollouts: sizes[2].1,
            steps: sizes[3].1,
            seeds,
            losers,
        })
    }
}

/// A marked losers' window must be a number of seconds; `at` names the table it is in.
fn check_window(losers: LoserParts, at: &str) -> Result<()> {
    if let LoserParts::Marked { window_s } = losers
        && !(window_s.is_finite() && window_s >= 0.0)
    {
        bail!("{at}.losers.window_s: {window_s} is not a number of seconds");
    }
    Ok(())
}

fn all_methods() -> Vec<String> {
    Method::ALL.iter().map(|m| m.name().to_string()).collect()
}

fn parse_methods(names: &[String], field: &str) -> Result<Vec<Method>> {
    (names.iter())
        .map(|name| Method::parse(name).with_context(|| format!("{field}: {name}")))
        .collect()
}

/// Winners `pref`, losers the next preference, reference the one after.
fn roles(pref: &str, garment: &str, all: &[String]) -> Result<Roles> {
    let Some(k) = all.iter().position(|p| p == pref) else {
        bail!(
            "preferences: {garment} has no {pref} (it has {})",
            all.join(", ")
        );
    };
    Ok(Roles {
        winners: pref.to_string(),
        losers: all[(k + 1) % all.len()].clone(),
        reference: all[(k + 2) % all.len()].clone(),
    })
}

/// The scale's settings with the plan's `[settings]` values in their place.
fn merge_settings(scale: Scale, overrides: &toml::Table) -> Result<Settings> {
    let mut table = toml::Table::try_from(scale.settings()).context("settings as a table")?;
    for (key, value) in overrides {
        table.insert(key.clone(), value.clone());
    }
    let settings: Settings = table
        .try_into()
        .context("[settings]: a value of the wrong type or an unknown key")?;
    let counts = [
        ("reference_demos", settings.reference_demos),
        ("preference_demos", settings.preference_demos),
        ("reference_steps", settings.reference_steps),
        ("method_steps", settings.method_steps),
        ("early_steps", settings.early_steps),
        ("batch", settings.batch),
        ("eval_every", settings.eval_every),
        ("eval_runs", settings.eval_runs as usize),
        ("image_size", settings.image_size as usize),
    ];
    if let Some((name, _)) = counts.iter().find(|(_, v)| *v == 0) {
        bail!("[settings]: {name} must be at least 1");
    }
    if !(settings.stall_s.is_finite() && settings.stall_s > 0.0) {
        bail!("[settings]: stall_s must be a positive number of seconds");
    }
    Ok(settings)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn prefs() -> Vec<String> {
        ["pref_1", "pref_2", "pref_3"].map(String::from).to_vec()
    }

    fn plan(text: &str) -> Result<CheckedPlan> {
        toml::from_str::<Plan>(text)?.check(&prefs())
    }

    #[test]
    fn roles_cycle_through_the_garments_preferences() {
        let checked = plan(
            r#"garment = "trousers"
               preferences = ["pref_1", "pref_3"]
               scale = "smoke""#,
        )
        .unwrap();
        let roles: Vec<_> = checked
            .targets
            .iter()
            .map(|r| (r.winners.as_str(), r.losers.as_str(), r.reference.as_str()))
            .collect();
        assert_eq!(
            roles,
            [
                ("pref_1", "pref_2", "pref_3"),
                ("pref_3", "pref_1", "pref_2")
            ]
        );
        assert_eq!(checked.methods, Method::ALL);
        assert_eq!(checked.settings, Scale::Smoke.settings());
    }

    #[test]
    fn settings_override_the_scale_and_sweeps_pair_preferences_with_methods() {
        let checked = plan(
            r#"garment = "trousers"
               preferences = ["pref_1"]
               scale = "cpu"
               methods = ["ddpm", "rko-norw"]
               sample_efficiency = { preferences = ["pref_1"], methods = ["rko"] }
               [settings]
               method_steps = 500
               method_lr = 3e-4"#,
        )
        .unwrap();
        assert_eq!(checked.settings.method_steps, 500);
        assert_eq!(checked.settings.method_lr, 3e-4);
        assert_eq!(
            checked.settings.reference_steps,
            Scale::Cpu.settings().reference_steps
        );
        assert_eq!(checked.methods, [Method::Ddpm, Method::RkoNoRw]);
        assert_eq!(checked.sweep, [("pref_1".to_string(), Method::Rko)]);
        assert_eq!(checked.improvement_loop, None);

        let looped = plan(
            r#"garment = "trousers"
               preferences = ["pref_1"]
               scale = "cpu"
               loop = { preference = "pref_1", method = "kto", rounds = 5 }"#,
        )
        .unwrap();
        let settings = looped.improvement_loop.unwrap();
        assert_eq!((settings.method, settings.rounds), (Method::Kto, 5));
        assert_eq!((settings.demos, settings.rollouts), (10, 10), "the scale's");
        assert_eq!(
            (settings.seeds, settings.losers),
            (vec![0], LoserParts::Whole)
        );
    }

    #[test]
    fn the_shipped_plans_are_valid() {
        for text in [
            include_str!("../../../assets/experiments/trousers-pref_1.toml"),
            include_str!("../../../assets/experiments/trousers-pref_1-diagnosis.toml"),
            include_str!("../../../assets/experiments/trousers-pref_1-screen.toml"),
            include_str!("../../../assets/experiments/tshirt-pref_1-screen.toml"),
            include_str!("../../../assets/experiments/sleeves-pref_1-screen.toml"),
            include_str!("../../../assets/experiments/trousers-pref_1-seeds.toml"),
            include_str!("../../../assets/experiments/trousers-pref_1-loop.toml"),
            include_str!("../../../assets/experiments/trousers-pref_1-loop-kto.toml"),
        ] {
            let checked = plan(text).unwrap();
            assert_eq!(checked.targets[0].winners, "pref_1");
        }
    }

    #[test]
    fn ddpm_and_preference_methods_can_go_on_from_an_earlier_ddpm_variant() {
        let checked = plan(
            r#"garment = "trousers"
               preferences = ["pref_1"]
               scale = "cpu"
               [[variants]]
               name = "base"
               methods = ["ddpm"]
               winners = [20]
               seeds = [0, 1]
               [[variants]]
               name = "after-base"
               methods = ["ddpm", "kto"]
               after = "base"
               winners = [20]
               seeds = [1]"#,
        )
        .unwrap();
        let after = &checked.variants[1];
        assert_eq!(after.methods, [Method::Ddpm, Method::Kto]);
        assert_eq!(after.after.as_deref(), Some("base"));
    }

    #[test]
    fn variants_take_the_main_runs_settings_where_they_set_none() {
        let checked = plan(
            r#"garment = "trousers"
               preferences = ["pref_1"]
               scale = "cpu"
               [[variants]]
               name = "kto-beta120"
               methods = ["kto", "rko"]
               beta = 120.0
               seeds = [0, 1, 2]
               winners = [20]
               [[variants]]
               name = "whole"
               methods = ["ddpm"]
               losers = { mode = "whole" }"#,
        )
        .unwrap();
        let [marked, whole] = &checked.variants[..] else {
            panic!("{:?}", checked.variants);
        };
        assert_eq!(marked.methods, [Method::Kto, Method::Rko]);
        assert_eq!(marked.losers, LoserParts::default());
        assert_eq!((marked.beta, marked.lr), (Some(120.0), 1e-4));
        assert_eq!((marked.seeds.len(), &marked.winners), (3, &vec![Some(20)]));
        assert_eq!(whole.losers, LoserParts::Whole);
        assert_eq!((&whole.seeds, &whole.winners), (&vec![0], &vec![None]));
        assert_eq!(whole.steps, Scale::Cpu.settings().method_steps);
    }

    #[test]
    fn bad_plans_say_what_is_wrong() {
        let error = |text: &str| format!("{:#}", plan(text).unwrap_err());
        let base = "garment = \"trousers\"\nscale = \"smoke\"\n";
        assert!(error(&format!("{base}preferences = [\"pref_9\"]")).contains("has no pref_9"));
        assert!(
            error(&format!(
                "{base}preferences = [\"pref_1\"]\nmethods = [\"ppo\"]"
            ))
            .contains("methods: ppo")
        );
        assert!(
            error(&format!(
                "{base}preferences = [\"pref_1\"]\n[settings]\nbatch = 0"
            ))
            .contains("batch must be at least 1")
        );
        assert!(
            error(&format!(
                "{base}preferences = [\"pref_1\"]\n[settings]\nbatchh = 3"
            ))
            .contains("unknown key")
        );
        let sweep = format!(
            "{base}preferences = [\"pref_1\"]\nsample_efficiency = {{ preferences = [\"pref_2\"] }}"
        );
        assert!(error(&sweep).contains("pref_2 is not one of preferences"));
        let of_pref_1 = |rest: &str| error(&format!("{base}preferences = [\"pref_1\"]\n{rest}"));
        let looped = |fields: &str| of_pref_1(&format!("loop = {{ {fields} }}"));
        assert!(
            looped("preference = \"pref_3\", method = \"rko\"")
                .contains("loop.preference: pref_3 is not one of preferences")
        );
        assert!(looped("preference = \"pref_1\", method = \"sft\"").contains("loop.method: sft"));
        assert!(
            looped("preference = \"pref_1\", method = \"rko\", rounds = 0")
                .contains("loop.rounds must be at least 1")
        );
        assert!(
            looped("preference = \"pref_1\", method = \"kto\", seeds = []")
                .contains("loop.seeds: name at least one seed")
        );
        let window = "losers = { mode = \"marked\", window_s = -1.0 }";
        assert!(
            looped(&format!(
                "preference = \"pref_1\", method = \"kto\", {window}"
            ))
            .contains("loop.losers.window_s: -1 is not a number of seconds")
        );
        let variant = |fields: &str| of_pref_1(&format!("[[variants]]\n{fields}"));
        assert!(
            variant("name = \"a b\"\nmethods = [\"kto\"]")
                .contains("variants.a b: a variant's name is letters")
        );
        assert!(
            variant("name = \"x\"\nmethods = [\"ddpm\"]\nddpm_weight = 10.0")
                .contains("variants.x.ddpm_weight")
        );
        assert!(
            variant("name = \"x\"\nmethods = [\"kto\"]\nwinners = [0]").contains("winners no 0")
        );
        let base = "[[variants]]\nname = \"base\"\nmethods = [\"ddpm\"]\nwinners = [20]\n";
        let after =
            |fields: &str| of_pref_1(&format!("{base}[[variants]]\nname = \"y\"\n{fields}"));
        assert!(
            after("methods = [\"kto\"]\nafter = \"sft\"")
                .contains("variants.y.after: sft is not a variant named before this one")
        );
        assert!(
            after("methods = [\"kto\"]\nwinners = [40]\nafter = \"base\"")
                .contains("base trains other winners counts or seeds")
        );
        assert!(
            variant("name = \"x\"\nmethods = [\"kto\"]\nscore_every = 5000")
                .contains("variants.x.score_every: 5000 is not a step count")
        );
        assert!(
            variant("name = \"x\"\nmethods = [\"kto\"]\nscore_runs = 3")
                .contains("variants.x.score_runs: set score_every too")
        );
        assert!(
            variant("name = \"x\"\nmethods = [\"kto\"]\nguidance = [1.0]")
                .contains("variants.x.guidance: guides the variant's DDPM runs")
        );
        assert!(
            variant("name = \"x\"\nmethods = [\"ddpm\"]\nguidance = [1.0, -0.5]")
                .contains("variants.x.guidance: -0.5 is not a positive weight")
        );
    }
}
