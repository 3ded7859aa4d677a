//! Checkpoints: a folder with `config.json` (policy configuration, normalisers, what the
//! weights were trained on and how), `model.safetensors` and `ema.safetensors` (PyTorch dotted
//! names), `losers.safetensors` for a policy guided away from the losers (its model of them),
//! and `optimizer.safetensors` for `--resume`. Written into a temporary folder and
//! renamed into place, so a reader never sees half a checkpoint.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::{Device, Tensor};

use crate::config::PolicyConfig;
use crate::diffusion_policy::DiffusionPolicy;
use crate::loss::Method;
use crate::model::Precision;
use crate::normalizer::Normalizers;
use crate::optim::AdamW;

/// The format tag in `config.json`.
pub const FORMAT: &str = "crease-policy-checkpoint/1";
const CONFIG: &str = "config.json";
const MODEL: &str = "model.safetensors";
const EMA: &str = "ema.safetensors";
const OPTIMIZER: &str = "optimizer.safetensors";
const LOSERS: &str = "losers.safetensors";

/// The JSON half of a checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointInfo {
    pub format: String,
    pub policy: PolicyConfig,
    pub normalizers: Normalizers,
    pub training: TrainingRecord,
}

/// How the weights were trained.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingRecord {
    pub method: Method,
    /// Optimiser steps taken.
    pub step: usize,
    /// Training loss at the last step (NaN before the first, written `null`).
    #[serde(deserialize_with = "nan_when_null")]
    pub loss: f64,
    /// The preference the data was labelled for.
    pub preference: Option<String>,
    /// The dataset folder.
    pub dataset: Option<String>,
    /// The training data (winners and losers for preference methods).
    pub training_episodes: Vec<crate::data::DataId>,
    /// The data held out for validation.
    pub validation_episodes: Vec<crate::data::DataId>,
    /// The frozen reference checkpoint of a preference method, or a distilled student's teacher.
    pub reference: Option<String>,
    /// The checkpoint training started from (`--init`).
    pub init: Option<String>,
    /// Held-out loss of the EMA weights (DDPM's; a distilled student's distance from its
    /// teacher's chunks), when measured.
    pub validation_loss: Option<f64>,
    /// Held-out win-lose implicit reward margin of the EMA weights (preference methods).
    pub validation_reward_margin: Option<f64>,
    /// Mean squared error (normalised units) between actions the EMA weights sample with DDIM
    /// and the held-out demonstrations' actions: whether the sampler, not only the denoiser,
    /// has learnt the data.
    /// For preference methods, of the held-out winners.
    #[serde(default)]
    pub validation_action_mse: Option<f64>,
    /// The two sides of the reward margin and the losers' action error (preference methods):
    /// whether a margin grew by fitting the winners or by unlearning the losers.
    #[serde(default)]
    pub validation_preference: Option<PreferenceHeldOut>,
    /// The held-out winners' action error of the policy a preference run started from: a
    /// checkpoint that samples the winners worse is never selected as `best`.
    #[serde(default)]
    pub starting_action_mse: Option<f64>,
    /// The number format the training steps computed in; records written before it existed
    /// were f32.
    #[serde(default)]
    pub precision: Precision,
    /// The side a DDPM run fitted. A model of the losers (`crease train --fit-losers`) is a part
    /// of a guided policy, not a policy to deploy; records written before it fitted winners.
    #[serde(default, skip_serializing_if = "crate::data::Outcome::is_win")]
    pub fitted: crate::data::Outcome,
}

impl TrainingRecord {
    /// A run of `method` before its first step: nothing learnt from, nothing measured.
    pub fn before_training(method: Method) -> TrainingRecord {
        TrainingRecord {
            method,
            step: 0,
            loss: f64::NAN,
            preference: None,
            dataset: None,
            training_episodes: Vec::new(),
            validation_episodes: Vec::new(),
            reference: None,
            init: None,
            validation_loss: None,
            validation_reward_margin: None,
            validation_action_mse: None,
            validation_preference: None,
            starting_action_mse: None,
            precision: Precision::F32,
            fitted: crate::data::Outcome::Win,
        }
    }
}

/// A number that JSON wrote as `null` because it was NaN.
fn nan_when_null<'de, D: serde::Deserializer<'de>>(numbers: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(numbers)?.unwrap_or(f64::NAN))
}

/// Held-out measures of a preference method beyond the reward margin, EMA weights.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PreferenceHeldOut {
    /// Mean implicit reward (reference error minus policy error) of the held-out winners:
    /// positive when the policy denoises them better than the reference.
    pub winner_reward: f64,
    /// The same for the held-out losers.
    pub loser_reward: f64,
    /// Action error of DDIM chunks against the held-out losers' actions.
    pub loser_action_mse: f64,
}

/// Writes a checkpoint folder atomically, replacing one already at `dir`.
pub fn save(
    dir: &Path,
    policy: &DiffusionPolicy,
    training: &TrainingRecord,
    optimizer: Option<&AdamW>,
) -> Result<()> {
    if policy.inference_precision() != Precision::F32 {
        bail!(
            "{}: not saving weights cast to {} for inference; checkpoints keep f32",
            dir.display(),
            policy.inference_precision()
        );
    }
    let name = dir
        .file_name()
        .with_context(|| format!("checkpoint path {} has no folder name", dir.display()))?
        .to_string_lossy()
        .into_owned();
    let parent = dir
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    let staging = parent.join(format!(".{name}.tmp-{}", std::process::id()));
    if staging.exists() {
        std::fs::remove_dir_all(&staging)?;
    }
    std::fs::create_dir_all(&staging).with_context(|| format!("creating {}", staging.display()))?;
    let info = CheckpointInfo {
        format: FORMAT.into(),
        policy: policy.config.clone(),
        normalizers: policy.normalizers.clone(),
        training: training.clone(),
    };
    std::fs::write(staging.join(CONFIG), serde_json::to_string_pretty(&info)?)?;
    write_weights(&policy.network.vs, &staging.join(MODEL))?;
    write_weights(&policy.ema.vs, &staging.join(EMA))?;
    if let Some(losers) = &policy.losers {
        write_weights(&losers.vs, &staging.join(LOSERS))?;
    }
    if let Some(optimizer) = optimizer {
        Tensor::write_safetensors(&optimizer.state(), staging.join(OPTIMIZER))?;
    }
    for file in std::fs::read_dir(&staging)? {
        std::fs::File::open(file?.path())?.sync_all()?;
    }
    let old = parent.join(format!(".{name}.old-{}", std::process::id()));
    if dir.exists() {
        std::fs::rename(dir, &old)
            .with_context(|| format!("moving the old {} aside", dir.display()))?;
    }
    std::fs::rename(&staging, dir)
        .with_context(|| format!("renaming {} to {}", staging.display(), dir.display()))?;
    if old.exists() {
        std::fs::remove_dir_all(&old)?;
    }
    Ok(())
}

/// Reads `config.json` only (and a LeRobot checkpoint's normaliser statistics).
pub fn read_info(dir: &Path) -> Result<CheckpointInfo> {
    if crate::lerobot::is_lerobot_checkpoint(dir) {
        return crate::lerobot::read_info(dir);
    }
    let path = dir.join(CONFIG);
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "{} is not a checkpoint: cannot read {}",
            dir.display(),
            path.display()
        )
    })?;
    let info: CheckpointInfo = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a valid checkpoint configuration", path.display()))?;
    if info.format != FORMAT {
        bail!(
            "{}: format `{}`, this build reads `{FORMAT}`",
            path.display(),
            info.format
        );
    }
    Ok(info)
}

/// Loads a checkpoint onto `device`: its configuration, normalisers, weights and EMA. A
/// LeRobot DiffusionPolicy checkpoint loads too ([`crate::lerobot`]).
pub fn load(dir: &Path, device: Device) -> Result<(DiffusionPolicy, CheckpointInfo)> {
    if crate::lerobot::is_lerobot_checkpoint(dir) {
        return crate::lerobot::load(dir, device);
    }
    let info = read_info(dir)?;
    let mut policy = DiffusionPolicy::new(info.policy.clone(), info.normalizers.clone(), device)
        .with_context(|| format!("{}", dir.join(CONFIG).display()))?;
    load_weights(&mut policy.network.vs, &dir.join(MODEL))?;
    load_weights(&mut policy.ema.vs, &dir.join(EMA))?;
    if let Some(losers) = &mut policy.losers {
        load_weights(&mut losers.vs, &dir.join(LOSERS))?;
    }
    Ok((policy, info))
}

/// Restores the optimiser state saved with a checkpoint; `false` when it has none.
pub fn load_optimizer(dir: &Path, optimizer: &mut AdamW) -> Result<bool> {
    let path = dir.join(OPTIMIZER);
    if !path.exists() {
        return Ok(false);
    }
    let state: HashMap<String, Tensor> = Tensor::read_safetensors(&path)
        .with_context(|| {
            format!(
                "{}: unreadable (corrupt or truncated safetensors file)",
                path.display()
            )
        })?
        .into_iter()
        .collect();
    optimizer
        .load_state(&state)
        .with_context(|| format!("{}", path.display()))?;
    Ok(true)
}

/// The path of a checkpoint's EMA weights, for tools that read it directly.
pub fn ema_path(dir: &Path) -> PathBuf {
    dir.join(EMA)
}

/// Writes a var store's weights as safetensors, in PyTorch's contiguous layout whatever layout
/// inference gave them (see [`DiffusionPolicy::prepare_for_inference`]).
fn write_weights(vs: &VarStore, path: &Path) -> Result<()> {
    let weights: Vec<(String, Tensor)> = vs
        .variables()
        .into_iter()
        .map(|(name, weight)| (name, weight.contiguous()))
        .collect();
    Tensor::write_safetensors(&weights, path).with_context(|| format!("writing {}", path.display()))
}

/// Copies a safetensors file into a var store, checking that the names and shapes are exactly
/// the store's.
pub fn load_weights(vs: &mut VarStore, path: &Path) -> Result<()> {
    let tensors = Tensor::read_safetensors(path).with_context(|| {
        format!(
            "{}: unreadable (missing, corrupt or truncated safetensors file)",
            path.display()
        )
    })?;
    load_named(vs, tensors.into_iter().collect(), path)
}

/// Copies named tensors into a var store, checking that the names and shapes are exactly the
/// store's; `path` is where they came from, for errors.
pub(crate) fn load_named(
    vs: &mut VarStore,
    mut saved: HashMap<String, Tensor>,
    path: &Path,
) -> Result<()> {
    let mut variables: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    variables.sort_by(|a, b| a.0.cmp(&b.0));
    for (name, variable) in &mut variables {
        let Some(tensor) = saved.remove(name) else {
            bail!(
                "{}: lacks tensor `{name}` that the checkpoint's configuration needs",
                path.display()
            );
        };
        if tensor.size() != variable.size() {
            bail!(
                "{}: tensor `{name}` has shape {:?}, the configuration needs {:?}",
                path.display(),
                tensor.size(),
                variable.size()
            );
        }
        tch::no_grad(|| variable.copy_(&tensor));
    }
    if let Some(extra) = saved.keys().min() {
        bail!(
            "{}: holds tensor `{extra}` (and {} more) that the configuration does not have",
            path.display(),
            saved.len() - 1
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::diffusion_policy::tests::tiny_policy;

    fn record() -> TrainingRecord {
        TrainingRecord {
            step: 12,
            loss: 0.5,
            preference: Some("pref_1".into()),
            training_episodes: vec![crate::data::DataId::episode("ep-1")],
            validation_loss: Some(0.4),
            ..TrainingRecord::before_training(Method::Ddpm)
        }
    }

    #[test]
    fn a_checkpoint_round_trips_weights_ema_and_config_exactly() {
        tch::manual_seed(4);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ckpt");
        let policy = tiny_policy();
        tch::no_grad(|| {
            for (_, mut v) in policy.ema.vs.variables() {
                let _ = v.g_add_scalar_(0.25);
            }
        });
        save(&path, &policy, &record(), None).unwrap();
        // Saving again over it replaces it atomically.
        save(&path, &policy, &record(), None).unwrap();
        let (loaded, info) = load(&path, Device::Cpu).unwrap();
        assert_eq!(info.training, record());
        assert_eq!(loaded.config, policy.config);
        for (store, original) in [
            (&loaded.network.vs, &policy.network.vs),
            (&loaded.ema.vs, &policy.ema.vs),
        ] {
            let a = store.variables();
            for (name, b) in original.variables() {
                assert!(a[&name].equal(&b), "{name} differs");
            }
        }
        // Weights, EMA and config are equal above; the normaliser completes what `act` uses.
        // (Comparing two seeded `act` calls would race other tests for torch's global RNG.)
        assert_eq!(loaded.normalizers, policy.normalizers);
        let leftovers: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(leftovers, vec![std::ffi::OsString::from("ckpt")]);
        // A policy readied for f32 inference (channels-last trunks) saves the same weights.
        let mut prepared = loaded;
        prepared.prepare_for_inference(Precision::F32);
        save(&path, &prepared, &record(), None).unwrap();
        let (reloaded, _) = load(&path, Device::Cpu).unwrap();
        let reloaded_ema = reloaded.ema.vs.variables();
        for (name, weight) in policy.ema.vs.variables() {
            assert!(reloaded_ema[&name].equal(&weight), "{name} differs");
        }
        // Weights cast for inference are not written over the f32 checkpoint.
        let mut inference_only = prepared;
        inference_only.prepare_for_inference(Precision::Bf16);
        let error = save(&path, &inference_only, &record(), None)
            .unwrap_err()
            .to_string();
        assert!(error.contains("bf16"), "{error}");
        assert!(
            load(&path, Device::Cpu).is_ok(),
            "the checkpoint is untouched"
        );
    }

    #[test]
    fn corrupt_and_mismatched_checkpoints_name_the_file_and_the_problem() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ckpt");
        let policy = tiny_policy();
        save(&path, &policy, &record(), None).unwrap();

        // Truncated weights.
        let model = path.join(MODEL);
        let bytes = std::fs::read(&model).unwrap();
        std::fs::write(&model, &bytes[..bytes.len() / 2]).unwrap();
        let error = format!("{:#}", load(&path, Device::Cpu).unwrap_err());
        assert!(
            error.contains("model.safetensors") && error.contains("corrupt"),
            "{error}"
        );

        // Weights of another shape: the config asks for wider U-Net levels.
        save(&path, &policy, &record(), None).unwrap();
        let mut info = read_info(&path).unwrap();
        info.policy.unet.down_dims = vec![24, 32];
        std::fs::write(path.join(CONFIG), serde_json::to_string(&info).unwrap()).unwrap();
        let error = format!("{:#}", load(&path, Device::Cpu).unwrap_err());
        assert!(
            error.contains("model.safetensors") && error.contains("shape"),
            "{error}"
        );

        // Broken JSON.
        std::fs::write(path.join(CONFIG), "{\"format\": ").unwrap();
        let error = format!("{:#}", load(&path, Device::Cpu).unwrap_err());
        assert!(
            error.contains("config.json") && error.contains("not a valid"),
            "{error}"
        );

        // Not a checkpoint at all.
        let error = format!("{:#}", load(dir.path(), Device::Cpu).unwrap_err());
        assert!(error.contains("is not a checkpoint"), "{error}");
    }

    #[test]
    fn optimizer_state_is_saved_for_resume() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ckpt");
        let policy = tiny_policy();
        let mut optimizer = AdamW::new(&policy.network.vs);
        let loss = policy.network.vs.trainable_variables()[0]
            .square()
            .sum(tch::Kind::Float);
        optimizer.backward_step(&loss, 1e-3);
        save(&path, &policy, &record(), Some(&optimizer)).unwrap();
        let (loaded, _) = load(&path, Device::Cpu).unwrap();
        let mut restored = AdamW::new(&loaded.network.vs);
        assert!(load_optimizer(&path, &mut restored).unwrap());
        assert_eq!(restored.steps_taken(), 1);
    }
}
