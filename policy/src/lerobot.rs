//! LeRobot's DiffusionPolicy checkpoints (the `pretrained_model/` folder `lerobot-train` writes)
//! as crease policies. crease's network has LeRobot's modules and names (both follow Chi et al.),
//! so a checkpoint maps onto it: `config.json` becomes a [`PolicyConfig`], the normaliser
//! processor's statistics become [`Normalizers`] with LeRobot's formulas, and the names of
//! `model.safetensors` become crease's. A setting crease computes differently is refused, naming
//! it, rather than run as something else.
//!
//! LeRobot trains no EMA: its weights serve as both of crease's sets. It records no control
//! rate: the rate is the training dataset's `fps` when `train_config.json`'s dataset folder is
//! at hand, else crease's default.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::Deserialize;
use serde::de::{MapAccess, Visitor};
use tch::{Device, Tensor};

use crate::checkpoint::{CheckpointInfo, TrainingRecord, load_named};
use crate::config::{
    DEFAULT_POLICY_RATE_HZ, DiffusionConfig, EncoderConfig, ObservationConfig, PolicyConfig,
    UnetConfig,
};
use crate::diffusion_policy::DiffusionPolicy;
use crate::loss::Method;
use crate::normalizer::{MinMaxNormalizer, Normalizers, PixelNormalizer};

/// The format tag of a LeRobot checkpoint's [`CheckpointInfo`].
pub const FORMAT: &str = "lerobot-diffusion";
/// How a LeRobot checkpoint's preset begins (`lerobot-diffusion`): the window says where it
/// came from by it.
pub const PRESET_PREFIX: &str = "lerobot-";
/// LeRobot's `eps` in its normaliser formulas.
const EPS: f64 = 1e-8;
const CONFIG: &str = "config.json";
const MODEL: &str = "model.safetensors";
const PREPROCESSOR: &str = "policy_preprocessor.json";

/// The fields of LeRobot's `DiffusionConfig` that decide what the policy computes.
#[derive(Debug, Deserialize)]
struct LeRobotConfig {
    #[serde(rename = "type")]
    kind: String,
    n_obs_steps: usize,
    horizon: usize,
    n_action_steps: usize,
    input_features: OrderedFeatures,
    output_features: OrderedFeatures,
    normalization_mapping: HashMap<String, String>,
    vision_backbone: String,
    resize_shape: Option<Vec<usize>>,
    crop_shape: Option<[usize; 2]>,
    use_group_norm: bool,
    spatial_softmax_num_keypoints: usize,
    down_dims: Vec<usize>,
    kernel_size: usize,
    n_groups: usize,
    diffusion_step_embed_dim: usize,
    use_film_scale_modulation: bool,
    noise_scheduler_type: String,
    num_train_timesteps: usize,
    beta_schedule: String,
    prediction_type: String,
    clip_sample: bool,
    clip_sample_range: f64,
    num_inference_steps: Option<usize>,
}

/// One input or output feature: `{type, shape}`.
#[derive(Debug, Clone, Deserialize)]
struct Feature {
    #[serde(rename = "type")]
    kind: String,
    shape: Vec<usize>,
}

/// Features in the order the file lists them: LeRobot stacks its cameras in that order.
#[derive(Debug)]
struct OrderedFeatures(Vec<(String, Feature)>);

/// Whether `dir` holds a LeRobot policy checkpoint (its `config.json` has a policy `type`).
pub fn is_lerobot_checkpoint(dir: &Path) -> bool {
    let Ok(text) = std::fs::read_to_string(dir.join(CONFIG)) else {
        return false;
    };
    serde_json::from_str::<serde_json::Value>(&text)
        .is_ok_and(|v| v.get("type").is_some() && v.get("format").is_none())
}

/// What a LeRobot checkpoint is, as crease describes its own: configuration, normalisers and
/// the training it had.
pub fn read_info(dir: &Path) -> Result<CheckpointInfo> {
    let path = dir.join(CONFIG);
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let config: LeRobotConfig = serde_json::from_str(&text).with_context(|| {
        format!(
            "{}: not a LeRobot DiffusionPolicy configuration",
            path.display()
        )
    })?;
    let dataset = training_dataset(dir);
    let policy = policy_config(&config, dataset.as_deref())
        .with_context(|| format!("{}: crease cannot run this policy", path.display()))?;
    let normalizers = normalizers(dir, &config)?;
    Ok(CheckpointInfo {
        format: FORMAT.into(),
        policy,
        normalizers,
        training: training_record(dir, dataset),
    })
}

/// Loads a LeRobot checkpoint onto `device`.
pub fn load(dir: &Path, device: Device) -> Result<(DiffusionPolicy, CheckpointInfo)> {
    let info = read_info(dir)?;
    let mut policy = DiffusionPolicy::new(info.policy.clone(), info.normalizers.clone(), device)?;
    let path = dir.join(MODEL);
    let saved = Tensor::read_safetensors(&path)
        .with_context(|| format!("{}: unreadable safetensors file", path.display()))?;
    let weights = crease_names(saved, info.policy.cameras().len());
    let copies = (weights.iter())
        .map(|(k, v)| (k.clone(), v.shallow_clone()))
        .collect();
    load_named(&mut policy.network.vs, copies, &path)?;
    load_named(&mut policy.ema.vs, weights, &path)?;
    Ok((policy, info))
}

/// The configuration crease runs for `config`, or what it cannot run.
fn policy_config(config: &LeRobotConfig, dataset: Option<&Path>) -> Result<PolicyConfig> {
    if config.kind != "diffusion" {
        bail!(
            "type `{}`: crease runs LeRobot's diffusion policies only",
            config.kind
        );
    }
    if !config.use_film_scale_modulation {
        bail!("use_film_scale_modulation false: crease's U-Net modulates scale and bias");
    }
    if (
        config.beta_schedule.as_str(),
        config.prediction_type.as_str(),
    ) != ("squaredcos_cap_v2", "epsilon")
    {
        bail!(
            "beta_schedule {} with prediction_type {}: crease trains squaredcos_cap_v2 and epsilon",
            config.beta_schedule,
            config.prediction_type
        );
    }
    if config.clip_sample && config.clip_sample_range != 1.0 {
        bail!(
            "clip_sample_range {}: crease clips into [-1, 1]",
            config.clip_sample_range
        );
    }
    let action = config
        .output_features
        .find("ACTION")
        .context("output_features: no ACTION")?;
    let state = config
        .input_features
        .find("STATE")
        .context("input_features: no STATE")?;
    let environment = config.input_features.find("ENV");
    let cameras = config.input_features.all("VISUAL");
    let observation = match (cameras.is_empty(), environment) {
        (true, Some((_, env))) => ObservationConfig::LowDim {
            obs_dim: width(state.1) + width(env),
        },
        (true, None) => {
            bail!("neither cameras nor an environment state among input_features");
        }
        (false, Some((key, _))) => {
            bail!(
                "cameras with `{key}`: crease's image policies read the robot state only \
                 (train without the environment state: `crease dataset export --no-landmarks`)"
            );
        }
        (false, None) => image_observation(config, &cameras, width(state.1))?,
    };
    // DDPM checkpoints sample with DDIM in crease: the same trained denoiser, fewer steps.
    let inference_steps = match config.noise_scheduler_type.as_str() {
        "DDIM" => config
            .num_inference_steps
            .unwrap_or(config.num_train_timesteps),
        "DDPM" => config.num_inference_steps.unwrap_or(10),
        other => bail!("noise_scheduler_type {other}"),
    };
    let policy = PolicyConfig {
        preset: format!("{PRESET_PREFIX}{}", config.kind),
        observation,
        action_dim: width(action.1),
        n_obs_steps: config.n_obs_steps,
        horizon: config.horizon,
        n_action_steps: config.n_action_steps,
        rate_hz: dataset
            .and_then(dataset_fps)
            .unwrap_or(DEFAULT_POLICY_RATE_HZ),
        unet: UnetConfig {
            down_dims: config.down_dims.clone(),
            step_embed_dim: config.diffusion_step_embed_dim,
            kernel_size: config.kernel_size,
            n_groups: config.n_groups,
        },
        diffusion: DiffusionConfig {
            train_steps: config.num_train_timesteps,
            inference_steps,
            clip_sample: config.clip_sample,
            distilled_steps: None,
            prediction: crate::config::Prediction::Epsilon,
            loser_guidance: None,
        },
        // A LeRobot policy of another robot shows in its shapes, which the rig check refuses.
        robot: None,
    };
    policy.validate()?;
    Ok(policy)
}

fn image_observation(
    config: &LeRobotConfig,
    cameras: &[(&String, &Feature)],
    state_dim: usize,
) -> Result<ObservationConfig> {
    if config.vision_backbone != "resnet18" {
        bail!(
            "vision_backbone {}: crease's trunk is resnet18",
            config.vision_backbone
        );
    }
    // Pretrained backbone weights only started the training: model.safetensors holds them.
    if config.resize_shape.is_some() {
        bail!("resize_shape must be unset: crease crops, it does not resize");
    }
    let shapes: Vec<&Vec<usize>> = cameras.iter().map(|(_, f)| &f.shape).collect();
    let [3, h, w] = shapes[0][..] else {
        bail!("camera shape {:?} is not [3, height, width]", shapes[0]);
    };
    if shapes.iter().any(|s| *s != shapes[0]) {
        bail!("cameras of different shapes {shapes:?}");
    }
    Ok(ObservationConfig::Images {
        cameras: cameras.iter().map(|(key, _)| camera_name(key)).collect(),
        image_size: [h, w],
        crop_size: config.crop_shape.unwrap_or([h, w]),
        state_dim,
        encoder: EncoderConfig::ResNet18 {
            num_keypoints: config.spatial_softmax_num_keypoints,
            frozen_batch_norm: !config.use_group_norm,
        },
    })
}

/// `observation.images.birdseye` is crease's camera `birdseye`.
fn camera_name(key: &str) -> String {
    key.strip_prefix("observation.images.")
        .unwrap_or(key)
        .to_string()
}

fn width(feature: &Feature) -> usize {
    feature.shape.iter().product()
}

/// LeRobot's normaliser statistics as crease's normalisers, with LeRobot's formulas:
/// min-max `2 (x - min) / (max - min + eps) - 1`, mean-std `(x - mean) / (std + eps)`.
fn normalizers(dir: &Path, config: &LeRobotConfig) -> Result<Normalizers> {
    let path = dir.join(normalizer_file(dir)?);
    let stats: HashMap<String, Tensor> = Tensor::read_safetensors(&path)
        .with_context(|| format!("{}: unreadable safetensors file", path.display()))?
        .into_iter()
        .collect();
    let stat = |key: &str, name: &str| -> Result<Vec<f64>> {
        let tensor = stats
            .get(&format!("{key}.{name}"))
            .with_context(|| format!("{}: no `{key}.{name}`", path.display()))?;
        Ok(Vec::<f64>::try_from(
            tensor.flatten(0, -1).to_kind(tch::Kind::Double),
        )?)
    };
    let mode = |kind: &str| config.normalization_mapping.get(kind).map(String::as_str);
    let min_max = |keys: &[&String]| -> Result<MinMaxNormalizer> {
        let (mut min, mut max) = (Vec::new(), Vec::new());
        for key in keys {
            min.extend(stat(key, "min")?);
            max.extend(stat(key, "max")?);
        }
        Ok(lerobot_min_max(&min, &max))
    };
    for kind in ["STATE", "ACTION"] {
        if mode(kind) != Some("MIN_MAX") {
            bail!(
                "{}: normalization_mapping {kind} {:?}: crease normalises it MIN_MAX",
                dir.join(CONFIG).display(),
                mode(kind)
            );
        }
    }
    let mut state_keys = vec![config.input_features.find("STATE").expect("checked").0];
    if let Some((key, _)) = config.input_features.find("ENV") {
        state_keys.push(key);
    }
    let action_key = config.output_features.find("ACTION").expect("checked").0;
    let images = (config.input_features.all("VISUAL").iter())
        .map(|(key, _)| match mode("VISUAL") {
            Some("MEAN_STD") => {
                let (mean, std) = (stat(key, "mean")?, stat(key, "std")?);
                let channel = |v: &[f64], c: usize| v.get(c).copied().unwrap_or(0.0);
                Ok(PixelNormalizer::mean_std(
                    [0, 1, 2].map(|c| channel(&mean, c)),
                    [0, 1, 2].map(|c| channel(&std, c) + EPS),
                ))
            }
            Some("IDENTITY") | None => Ok(PixelNormalizer {
                scale: [1.0; 3],
                offset: [0.0; 3],
            }),
            Some(other) => bail!("normalization_mapping VISUAL {other}: crease normalises images MEAN_STD or IDENTITY"),
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(Normalizers {
        state: min_max(&state_keys)?,
        action: min_max(&[action_key])?,
        images,
    })
}

/// The state file of the normaliser step in `policy_preprocessor.json`.
fn normalizer_file(dir: &Path) -> Result<String> {
    let path = dir.join(PREPROCESSOR);
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "reading {} (LeRobot 0.4 and later write the normaliser there)",
            path.display()
        )
    })?;
    let pipeline: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
    let steps = pipeline["steps"]
        .as_array()
        .map(Vec::as_slice)
        .unwrap_or_default();
    (steps.iter())
        .find(|step| step["registry_name"] == "normalizer_processor")
        .and_then(|step| step["state_file"].as_str())
        .map(String::from)
        .with_context(|| {
            format!(
                "{}: no normalizer_processor step with a state_file",
                path.display()
            )
        })
}

/// LeRobot's min-max map, which divides by the range plus eps even where it is zero.
fn lerobot_min_max(min: &[f64], max: &[f64]) -> MinMaxNormalizer {
    let scale: Vec<f64> = min
        .iter()
        .zip(max)
        .map(|(lo, hi)| 2.0 / (hi - lo + EPS))
        .collect();
    MinMaxNormalizer {
        offset: scale.iter().zip(min).map(|(s, lo)| -1.0 - s * lo).collect(),
        constant: vec![false; scale.len()],
        scale,
    }
}

/// crease's names for LeRobot's weights: `diffusion.unet.*` is `model.*` (a residual block's
/// `conv1` and `conv2` are Chi et al.'s `blocks.0` and `blocks.1`, and the down- and
/// up-sampling convolutions sit one level deeper, under `conv`), `diffusion.rgb_encoder.*` each
/// camera's `obs_encoder.<camera>.*` (one shared encoder is every camera's). The spatial
/// softmax's coordinate grid is computed, not loaded.
fn crease_names(saved: Vec<(String, Tensor)>, cameras: usize) -> HashMap<String, Tensor> {
    let mut named = HashMap::new();
    for (name, tensor) in saved {
        let name = name.replace("_orig_mod.", "");
        // Computed, not loaded; and BatchNorm's step counter, which eval mode does not read.
        if name.ends_with(".pool.pos_grid") || name.ends_with(".num_batches_tracked") {
            continue;
        }
        if let Some(rest) = name.strip_prefix("diffusion.unet.") {
            named.insert(format!("model.{}", unet_name(rest)), tensor);
        } else if let Some(rest) = name.strip_prefix("diffusion.rgb_encoder.") {
            let per_camera = rest
                .split_once('.')
                .filter(|(i, _)| i.parse::<usize>().is_ok());
            match per_camera {
                Some((camera, rest)) => {
                    named.insert(format!("obs_encoder.{camera}.{rest}"), tensor);
                }
                None => {
                    for camera in 0..cameras {
                        named.insert(
                            format!("obs_encoder.{camera}.{rest}"),
                            tensor.shallow_clone(),
                        );
                    }
                }
            }
        } else {
            // Left in: the load then names it as a tensor crease has no place for.
            named.insert(name, tensor);
        }
    }
    named
}

/// A U-Net weight's crease name: `down_modules.N.2.weight` (a bare convolution in LeRobot) is
/// `down_modules.N.2.conv.weight`, `...conv1.block...` is `...blocks.0.block...`.
fn unet_name(name: &str) -> String {
    let parts: Vec<&str> = name.split('.').collect();
    match parts[..] {
        [modules @ ("down_modules" | "up_modules"), level, "2", field] => {
            format!("{modules}.{level}.2.conv.{field}")
        }
        _ => (parts.iter())
            .map(|&part| match part {
                "conv1" => "blocks.0",
                "conv2" => "blocks.1",
                other => other,
            })
            .collect::<Vec<_>>()
            .join("."),
    }
}

/// `train_config.json`'s dataset folder, when it is still where LeRobot read it.
fn training_dataset(dir: &Path) -> Option<PathBuf> {
    let text = std::fs::read_to_string(dir.join("train_config.json")).ok()?;
    let config: serde_json::Value = serde_json::from_str(&text).ok()?;
    let root = PathBuf::from(config["dataset"]["root"].as_str()?);
    root.join("meta/info.json").is_file().then_some(root)
}

fn dataset_fps(root: &Path) -> Option<f64> {
    let text = std::fs::read_to_string(root.join("meta/info.json")).ok()?;
    serde_json::from_str::<serde_json::Value>(&text).ok()?["fps"].as_f64()
}

/// DDPM training of the given steps, as `training_state/training_step.json` beside the folder
/// records them.
fn training_record(dir: &Path, dataset: Option<PathBuf>) -> TrainingRecord {
    let step_file = dir
        .parent()
        .map(|p| p.join("training_state/training_step.json"));
    let step = (step_file.and_then(|p| std::fs::read_to_string(p).ok()))
        .and_then(|text| serde_json::from_str::<serde_json::Value>(&text).ok())
        .and_then(|v| v["step"].as_u64())
        .unwrap_or(0) as usize;
    TrainingRecord {
        step,
        dataset: dataset.map(|d| d.display().to_string()),
        ..TrainingRecord::before_training(Method::Ddpm)
    }
}

impl OrderedFeatures {
    /// The first feature of `kind` (`STATE`, `ENV`, `ACTION`).
    fn find(&self, kind: &str) -> Option<(&String, &Feature)> {
        self.0
            .iter()
            .find(|(_, f)| f.kind == kind)
            .map(|(k, f)| (k, f))
    }

    /// Every feature of `kind`, in file order.
    fn all(&self, kind: &str) -> Vec<(&String, &Feature)> {
        (self.0.iter())
            .filter(|(_, f)| f.kind == kind)
            .map(|(k, f)| (k, f))
            .collect()
    }
}

impl<'de> Deserialize<'de> for OrderedFeatures {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct InOrder;
        impl<'de> Visitor<'de> for InOrder {
            type Value = OrderedFeatures;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a map of features")
            }
            fn visit_map<M: MapAccess<'de>>(self, mut map: M) -> Result<Self::Value, M::Error> {
                let mut features = Vec::new();
                while let Some(entry) = map.next_entry::<String, Feature>()? {
                    features.push(entry);
                }
                Ok(OrderedFeatures(features))
            }
        }
        deserializer.deserialize_map(InOrder)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::PolicyConfig;
    use serde_json::json;

    /// A policy with the state (4) and an environment state (3) as LeRobot lays them out.
    fn low_dim_policy() -> (DiffusionPolicy, Vec<f64>, Vec<f64>) {
        tch::manual_seed(3);
        let mut config = PolicyConfig::preset("lite-lowdim")
            .unwrap()
            .with_vectors(7, rig::ACTION_DIM);
        (config.action_dim, config.unet.down_dims) = (4, vec![16, 32]);
        config.unet.step_embed_dim = 8;
        let (min, max) = (
            vec![-2.0, 0.0, 1.0, 0.0, -1.0, 0.5, 3.0],
            vec![2.0, 1.0, 1.0, 4.0, 1.0, 1.5, 5.0],
        );
        let normalizers = Normalizers {
            state: lerobot_min_max(&min, &max),
            action: lerobot_min_max(&min[..4], &max[..4]),
            images: Vec::new(),
        };
        (
            DiffusionPolicy::new(config, normalizers, Device::Cpu).unwrap(),
            min,
            max,
        )
    }

    /// LeRobot's name for a crease U-Net weight (the inverse of [`unet_name`]).
    fn lerobot_name(name: &str) -> String {
        let unet = name.strip_prefix("model.").expect("a U-Net weight");
        let unet = unet
            .replace(".2.conv.", ".2.")
            .replace("blocks.0", "conv1")
            .replace("blocks.1", "conv2");
        format!("diffusion.unet.{unet}")
    }

    /// `policy` written as `lerobot-train` writes a checkpoint (LeRobot 0.4.4's fields and files).
    fn write_lerobot_folder(dir: &Path, policy: &DiffusionPolicy, min: &[f64], max: &[f64]) {
        let config = &policy.config;
        let feature = |kind: &str, n: usize| json!({"type": kind, "shape": [n]});
        let written = json!({
            "type": "diffusion", "n_obs_steps": config.n_obs_steps, "horizon": config.horizon,
            "n_action_steps": config.n_action_steps,
            "input_features": {"observation.environment_state": feature("ENV", 3),
                               "observation.state": feature("STATE", 4)},
            "output_features": {"action": feature("ACTION", 4)},
            "normalization_mapping": {"VISUAL": "MEAN_STD", "STATE": "MIN_MAX", "ACTION": "MIN_MAX"},
            "vision_backbone": "resnet18", "resize_shape": null, "crop_shape": [84, 84],
            "pretrained_backbone_weights": null, "use_group_norm": true,
            "spatial_softmax_num_keypoints": 32, "use_separate_rgb_encoder_per_camera": false,
            "down_dims": config.unet.down_dims, "kernel_size": 5, "n_groups": 8,
            "diffusion_step_embed_dim": config.unet.step_embed_dim,
            "use_film_scale_modulation": true, "noise_scheduler_type": "DDIM",
            "num_train_timesteps": 100, "beta_schedule": "squaredcos_cap_v2",
            "prediction_type": "epsilon", "clip_sample": true, "clip_sample_range": 1.0,
            "num_inference_steps": 10,
        });
        std::fs::write(dir.join(CONFIG), written.to_string()).unwrap();
        let pipeline = json!({"name": "policy_preprocessor", "steps": [
            {"registry_name": "to_batch_processor", "config": {}},
            {"registry_name": "normalizer_processor", "config": {"eps": 1e-8},
             "state_file": "policy_preprocessor_step_3_normalizer_processor.safetensors"}]});
        std::fs::write(dir.join(PREPROCESSOR), pipeline.to_string()).unwrap();
        let stat = |values: &[f64]| {
            Tensor::from_slice(&values.iter().map(|&v| v as f32).collect::<Vec<_>>())
        };
        let stats = [
            ("observation.state.min", stat(&min[..4])),
            ("observation.state.max", stat(&max[..4])),
            ("observation.environment_state.min", stat(&min[4..])),
            ("observation.environment_state.max", stat(&max[4..])),
            ("action.min", stat(&min[..4])),
            ("action.max", stat(&max[..4])),
        ];
        Tensor::write_safetensors(
            &stats,
            dir.join("policy_preprocessor_step_3_normalizer_processor.safetensors"),
        )
        .unwrap();
        let weights: Vec<(String, Tensor)> = (policy.ema.vs.variables().into_iter())
            .map(|(name, tensor)| (lerobot_name(&name), tensor))
            .collect();
        Tensor::write_safetensors(&weights, dir.join(MODEL)).unwrap();
    }

    #[test]
    fn a_lerobot_checkpoint_acts_as_the_policy_it_holds() {
        let (policy, min, max) = low_dim_policy();
        let dir = tempfile::tempdir().unwrap();
        write_lerobot_folder(dir.path(), &policy, &min, &max);
        assert!(is_lerobot_checkpoint(dir.path()));
        let (loaded, info) = crate::checkpoint::load(dir.path(), Device::Cpu).unwrap();
        assert_eq!(info.format, FORMAT);
        assert_eq!(
            info.policy.observation,
            ObservationConfig::LowDim { obs_dim: 7 }
        );
        assert_eq!(info.normalizers, policy.normalizers);
        let step = crate::diffusion_policy::ObservationStep {
            state: vec![0.5, 0.2, 1.0, 3.0, 0.0, 1.0, 4.0],
            images: Vec::new(),
        };
        let window = [step.clone(), step];
        let noise = Tensor::randn([1, 16, 4], (tch::Kind::Float, Device::Cpu));
        let ours = policy.act_from_noise(&window, noise.copy()).unwrap();
        let theirs = loaded.act_from_noise(&window, noise).unwrap();
        assert_eq!(ours, theirs);
    }

    #[test]
    fn what_crease_computes_otherwise_is_refused_by_name() {
        let (policy, min, max) = low_dim_policy();
        let dir = tempfile::tempdir().unwrap();
        write_lerobot_folder(dir.path(), &policy, &min, &max);
        let edit = |change: &dyn Fn(&mut serde_json::Value)| {
            let path = dir.path().join(CONFIG);
            let mut config: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
            change(&mut config);
            std::fs::write(&path, config.to_string()).unwrap();
            read_info(dir.path()).map_err(|e| format!("{e:#}"))
        };
        let film = edit(&|c| c["use_film_scale_modulation"] = json!(false)).unwrap_err();
        assert!(film.contains("use_film_scale_modulation false"), "{film}");
        edit(&|c| c["use_film_scale_modulation"] = json!(true)).unwrap();
        let both = edit(&|c| {
            c["input_features"]["observation.images.top"] =
                json!({"type": "VISUAL", "shape": [3, 96, 96]})
        })
        .unwrap_err();
        assert!(both.contains("--no-landmarks"), "{both}");
        let scheduler = edit(&|c| c["prediction_type"] = json!("sample")).unwrap_err();
        assert!(scheduler.contains("prediction_type sample"), "{scheduler}");
    }
}
