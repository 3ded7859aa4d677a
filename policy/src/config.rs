//! Policy configurations and the named presets. A configuration is plain data: it is stored in
//! every checkpoint's JSON, and `crease policy presets` prints it with its parameter counts.

use serde::{Deserialize, Serialize};

/// Everything that fixes a policy's shapes and its diffusion process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyConfig {
    /// The preset this configuration came from (`paper`, `lite`, `lite-lowdim`).
    pub preset: String,
    pub observation: ObservationConfig,
    /// Length of one action vector (10: per arm x, y, z, yaw, gripper).
    pub action_dim: usize,
    /// Observation window To.
    pub n_obs_steps: usize,
    /// Prediction horizon H; divisible by 4 for the U-Net's two down-samplings.
    pub horizon: usize,
    /// Actions executed per chunk Ta, starting at index To - 1 of the prediction.
    pub n_action_steps: usize,
    /// Actions per second the policy learnt from and runs at. Checkpoints written before it was
    /// kept ran at the paper's 10.
    #[serde(default = "default_rate_hz")]
    pub rate_hz: f64,
    pub unet: UnetConfig,
    pub diffusion: DiffusionConfig,
    /// The robot crease does not drive whose state and action the policy learnt, by its
    /// dataset's robot type (an imported dataset's own arm layout); `None`: crease's arms.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robot: Option<String>,
}

/// The policy rate of the paper's deployment, and every preset's: one action every 100 ms.
pub const DEFAULT_POLICY_RATE_HZ: f64 = 10.0;

fn default_rate_hz() -> f64 {
    DEFAULT_POLICY_RATE_HZ
}

/// What the policy sees at each observation step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum ObservationConfig {
    /// Camera images plus the robot state.
    Images {
        /// Camera names, in the order images are stacked; one encoder per camera.
        cameras: Vec<String>,
        /// Height and width of the recorded images.
        image_size: [usize; 2],
        /// Height and width after cropping (random in training, centred at inference).
        crop_size: [usize; 2],
        /// Length of the robot state vector.
        state_dim: usize,
        encoder: EncoderConfig,
    },
    /// A low-dimensional vector: robot state plus the simulator's garment landmarks.
    LowDim {
        /// Length of the observation vector.
        obs_dim: usize,
    },
}

/// The image trunk of each camera encoder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum EncoderConfig {
    /// ResNet18 without pooling and fc, GroupNorm (channels / 16 groups) instead of BatchNorm.
    ResNet18 {
        num_keypoints: usize,
        /// BatchNorm with the running statistics of a loaded trunk, never updated, instead of
        /// GroupNorm: a LeRobot policy trained with `use_group_norm` false.
        #[serde(default, skip_serializing_if = "std::ops::Not::not")]
        frozen_batch_norm: bool,
    },
    /// A few 3x3 stride-2 convolutions with GroupNorm and ReLU, one per entry of `channels`.
    SmallCnn {
        channels: Vec<usize>,
        num_keypoints: usize,
    },
}

impl EncoderConfig {
    /// Keypoints of the spatial softmax; the encoder's feature is twice this long.
    pub fn num_keypoints(&self) -> usize {
        match self {
            EncoderConfig::ResNet18 { num_keypoints, .. } => *num_keypoints,
            EncoderConfig::SmallCnn { num_keypoints, .. } => *num_keypoints,
        }
    }
}

/// The conditional 1-D U-Net denoiser.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UnetConfig {
    pub down_dims: Vec<usize>,
    /// Diffusion step embedding size (dsed).
    pub step_embed_dim: usize,
    pub kernel_size: usize,
    pub n_groups: usize,
}

/// The noise schedule and sampler.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DiffusionConfig {
    /// DDPM training steps (squaredcos_cap_v2 schedule, epsilon prediction).
    pub train_steps: usize,
    /// DDIM steps at inference.
    pub inference_steps: usize,
    /// Clip the predicted x0 into [-1, 1].
    pub clip_sample: bool,
    /// A distilled student's network evaluations per chunk (`crease distill`): it samples at
    /// that many of its teacher's DDIM timesteps ([`DiffusionConfig::sampling_timesteps`]);
    /// `None`: a diffusion policy sampling with `inference_steps` DDIM steps.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distilled_steps: Option<usize>,
    /// What the network predicts; checkpoints written before it was kept predict the noise.
    #[serde(default, skip_serializing_if = "Prediction::is_epsilon")]
    pub prediction: Prediction,
    /// Guidance away from the losers (`crease policy guide`): each step predicts `1 + w`
    /// times the policy's output minus `w` times that of a model fitted to the losers, which
    /// the checkpoint carries. `None`: the policy alone.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub loser_guidance: Option<f64>,
}

/// What the denoising network outputs, as diffusers' `prediction_type` names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Prediction {
    /// The noise in its input (DDPM's training target).
    #[default]
    Epsilon,
    /// The clean action chunk. A distilled student predicts it: from nearly pure noise, the
    /// chunk implied by a noise prediction is that prediction's error magnified by
    /// 1 / sqrt(abar) (7 at timestep 90), which slowed distillation (Salimans and Ho 2022
    /// found the same; docs/performance.md has the measurement).
    Sample,
}

impl Prediction {
    fn is_epsilon(&self) -> bool {
        *self == Prediction::Epsilon
    }
}

impl DiffusionConfig {
    /// The sampler of a student of `steps` network evaluations distilled from this one.
    pub fn student(&self, steps: usize) -> DiffusionConfig {
        DiffusionConfig {
            distilled_steps: Some(steps),
            prediction: Prediction::Sample,
            ..self.clone()
        }
    }

    /// The DDIM sampler of the diffusion policy a student learnt from (itself, if it is not a
    /// student).
    pub fn teacher(&self) -> DiffusionConfig {
        DiffusionConfig {
            distilled_steps: None,
            prediction: Prediction::Epsilon,
            ..self.clone()
        }
    }

    /// The DDIM timesteps of `inference_steps` steps (diffusers' `leading` spacing):
    /// T - T/n, ..., 0 in strides of T/n. A student's teacher sampled at these.
    pub fn ddim_timesteps(&self) -> Vec<usize> {
        let stride = self.train_steps / self.inference_steps;
        (0..self.inference_steps)
            .rev()
            .map(|i| i * stride)
            .collect()
    }

    /// The timesteps inference evaluates the network at, from the noisiest: the DDIM ones, or
    /// for a student of k steps k of them, evenly spread from the first (10 DDIM steps: 90;
    /// 90, 40; 90, 60, 20), since a student starts from the noise its teacher started from.
    pub fn sampling_timesteps(&self) -> Vec<usize> {
        let teacher = self.ddim_timesteps();
        match self.distilled_steps {
            None => teacher,
            Some(k) => (0..k)
                .map(|i| teacher[(i * teacher.len() + k / 2) / k])
                .collect(),
        }
    }

    /// Network evaluations per chunk (both networks' at each step of a guided policy).
    pub fn network_evaluations(&self) -> usize {
        let networks = if self.loser_guidance.is_some() { 2 } else { 1 };
        networks * self.distilled_steps.unwrap_or(self.inference_steps)
    }
}

/// Names of the presets, for help texts and errors.
pub const PRESET_NAMES: [&str; 3] = ["paper", "lite", "lite-lowdim"];

/// The default cameras of the paper's rig: bird's eye and both wrists.
pub fn paper_cameras() -> Vec<String> {
    ["birdseye", "left_wrist", "right_wrist"]
        .map(String::from)
        .to_vec()
}

/// Why a policy configuration, or the name of one of its parts, was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// A name that is none of the known ones (a preset, a method, a number format).
    #[error("unknown {what} `{name}`; {what}s: {}", known.join(", "))]
    UnknownName {
        what: &'static str,
        name: String,
        known: Vec<&'static str>,
    },
    /// A field whose value breaks an invariant the model relies on.
    #[error("{field}: {detail}")]
    Invalid { field: &'static str, detail: String },
}

/// An [`ConfigError::Invalid`] of `field`.
fn invalid(field: &'static str, detail: String) -> ConfigError {
    ConfigError::Invalid { field, detail }
}

impl PolicyConfig {
    /// A named preset. `paper` is Chi et al.'s real-robot configuration with three cameras;
    /// `lite` is small enough to train on two CPU cores; `lite-lowdim` replaces images with the
    /// state and garment landmarks (its `obs_dim` is set from the data with
    /// [`PolicyConfig::with_vectors`]).
    pub fn preset(name: &str) -> Result<PolicyConfig, ConfigError> {
        let diffusion = DiffusionConfig {
            train_steps: 100,
            inference_steps: 10,
            clip_sample: true,
            distilled_steps: None,
            prediction: Prediction::Epsilon,
            loser_guidance: None,
        };
        let (observation, unet) = match name {
            "paper" => (
                ObservationConfig::Images {
                    cameras: paper_cameras(),
                    image_size: [96, 96],
                    crop_size: [84, 84],
                    state_dim: rig::ACTION_DIM,
                    encoder: EncoderConfig::ResNet18 {
                        num_keypoints: 32,
                        frozen_batch_norm: false,
                    },
                },
                UnetConfig {
                    down_dims: vec![256, 512, 1024],
                    step_embed_dim: 128,
                    kernel_size: 5,
                    n_groups: 8,
                },
            ),
            "lite" => (
                ObservationConfig::Images {
                    cameras: paper_cameras(),
                    image_size: [96, 96],
                    crop_size: [84, 84],
                    state_dim: rig::ACTION_DIM,
                    encoder: EncoderConfig::SmallCnn {
                        channels: vec![16, 32, 64],
                        num_keypoints: 32,
                    },
                },
                UnetConfig {
                    down_dims: vec![64, 128, 256],
                    step_embed_dim: 64,
                    kernel_size: 5,
                    n_groups: 8,
                },
            ),
            "lite-lowdim" => (
                ObservationConfig::LowDim {
                    obs_dim: rig::ACTION_DIM,
                },
                UnetConfig {
                    down_dims: vec![64, 128, 256],
                    step_embed_dim: 64,
                    kernel_size: 5,
                    n_groups: 8,
                },
            ),
            other => {
                return Err(ConfigError::UnknownName {
                    what: "preset",
                    name: other.into(),
                    known: PRESET_NAMES.to_vec(),
                });
            }
        };
        Ok(PolicyConfig {
            preset: name.to_string(),
            observation,
            action_dim: rig::ACTION_DIM,
            n_obs_steps: 2,
            horizon: 16,
            n_action_steps: 8,
            rate_hz: DEFAULT_POLICY_RATE_HZ,
            unet,
            diffusion,
            robot: None,
        })
    }

    /// The same configuration for another set of cameras (image presets only).
    pub fn with_cameras(mut self, names: Vec<String>) -> Self {
        if let ObservationConfig::Images { cameras, .. } = &mut self.observation {
            *cameras = names;
        }
        self
    }

    /// The same configuration for vectors of other lengths: `state` is the robot state of an
    /// image preset, the state plus landmarks of a low-dimensional one; `action` is another
    /// robot's action (crease's arms': `rig::ACTION_DIM`).
    pub fn with_vectors(mut self, state: usize, action: usize) -> Self {
        match &mut self.observation {
            ObservationConfig::Images { state_dim, .. } => *state_dim = state,
            ObservationConfig::LowDim { obs_dim } => *obs_dim = state,
        }
        self.action_dim = action;
        self
    }

    /// The cameras this policy reads, empty for low-dimensional policies.
    pub fn cameras(&self) -> &[String] {
        match &self.observation {
            ObservationConfig::Images { cameras, .. } => cameras,
            ObservationConfig::LowDim { .. } => &[],
        }
    }

    /// Length of the vector observation of one step (robot state, or state plus landmarks).
    pub fn state_dim(&self) -> usize {
        match &self.observation {
            ObservationConfig::Images { state_dim, .. } => *state_dim,
            ObservationConfig::LowDim { obs_dim } => *obs_dim,
        }
    }

    /// Length of the observation feature of one step: camera features then the state.
    pub fn step_feature_dim(&self) -> usize {
        match &self.observation {
            ObservationConfig::Images {
                cameras,
                state_dim,
                encoder,
                ..
            } => cameras.len() * 2 * encoder.num_keypoints() + state_dim,
            ObservationConfig::LowDim { obs_dim } => *obs_dim,
        }
    }

    /// Length of the U-Net's global condition: the step features over the To steps.
    pub fn global_cond_dim(&self) -> usize {
        self.n_obs_steps * self.step_feature_dim()
    }

    /// Checks the invariants the model relies on, naming the field that breaks one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(self.rate_hz.is_finite() && self.rate_hz > 0.0) {
            return Err(invalid(
                "rate_hz",
                format!(
                    "{} must be a positive number of actions per second",
                    self.rate_hz
                ),
            ));
        }
        if !self.horizon.is_multiple_of(4) || self.horizon == 0 {
            return Err(invalid(
                "horizon",
                format!("{} must be a positive multiple of 4", self.horizon),
            ));
        }
        if self.n_obs_steps == 0 || self.n_obs_steps - 1 + self.n_action_steps > self.horizon {
            return Err(invalid(
                "n_action_steps",
                format!(
                    "n_obs_steps {} and n_action_steps {} do not fit the horizon {}",
                    self.n_obs_steps, self.n_action_steps, self.horizon
                ),
            ));
        }
        if self.unet.down_dims.is_empty()
            || self
                .unet
                .down_dims
                .iter()
                .any(|d| d % self.unet.n_groups != 0)
        {
            return Err(invalid(
                "unet.down_dims",
                format!(
                    "{:?} must be non-empty multiples of n_groups {}",
                    self.unet.down_dims, self.unet.n_groups
                ),
            ));
        }
        if self.unet.kernel_size.is_multiple_of(2) {
            return Err(invalid(
                "unet.kernel_size",
                format!("{} must be odd", self.unet.kernel_size),
            ));
        }
        if self.diffusion.inference_steps == 0
            || !self
                .diffusion
                .train_steps
                .is_multiple_of(self.diffusion.inference_steps)
        {
            return Err(invalid(
                "diffusion.inference_steps",
                format!(
                    "{} must divide train_steps {}",
                    self.diffusion.inference_steps, self.diffusion.train_steps
                ),
            ));
        }
        if let Some(k) = self.diffusion.distilled_steps
            && !(1..=self.diffusion.inference_steps).contains(&k)
        {
            return Err(invalid(
                "diffusion.distilled_steps",
                format!(
                    "{k} must be 1 to the teacher's {} DDIM steps",
                    self.diffusion.inference_steps
                ),
            ));
        }
        if let Some(weight) = self.diffusion.loser_guidance
            && !(weight.is_finite() && weight >= 0.0)
        {
            return Err(invalid(
                "diffusion.loser_guidance",
                format!("{weight} is not a weight of 0 or more"),
            ));
        }
        if let ObservationConfig::Images {
            cameras,
            image_size,
            crop_size,
            ..
        } = &self.observation
        {
            if cameras.is_empty() {
                return Err(invalid(
                    "observation.cameras",
                    "an image policy needs at least one camera".into(),
                ));
            }
            if crop_size[0] > image_size[0] || crop_size[1] > image_size[1] {
                return Err(invalid(
                    "observation.crop_size",
                    format!("{crop_size:?} is larger than image_size {image_size:?}"),
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_configuration_written_before_the_rate_was_kept_runs_at_the_papers_rate() {
        let mut written = serde_json::to_value(PolicyConfig::preset("lite").unwrap()).unwrap();
        written.as_object_mut().unwrap().remove("rate_hz");
        let read: PolicyConfig = serde_json::from_value(written).unwrap();
        assert_eq!(read.rate_hz, DEFAULT_POLICY_RATE_HZ);
        let stopped = PolicyConfig {
            rate_hz: 0.0,
            ..read
        };
        let error = stopped.validate().unwrap_err().to_string();
        assert!(error.contains("rate_hz"), "{error}");
    }

    #[test]
    fn every_preset_is_valid_and_unknown_names_are_refused() {
        for name in PRESET_NAMES {
            let config = PolicyConfig::preset(name).unwrap();
            config.validate().unwrap();
            assert_eq!(config.preset, name);
        }
        let error = PolicyConfig::preset("huge").unwrap_err().to_string();
        assert!(error.contains("huge") && error.contains("paper"), "{error}");
        let mut odd = PolicyConfig::preset("lite").unwrap();
        odd.unet.kernel_size = 4;
        assert!(matches!(
            odd.validate(),
            Err(ConfigError::Invalid {
                field: "unet.kernel_size",
                ..
            })
        ));
    }

    #[test]
    fn a_student_samples_at_evenly_spread_teacher_timesteps_from_the_first() {
        let diffusion = PolicyConfig::preset("lite").unwrap().diffusion;
        assert_eq!(
            diffusion.ddim_timesteps(),
            vec![90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
        );
        assert_eq!(diffusion.sampling_timesteps(), diffusion.ddim_timesteps());
        let student = |k| {
            let student = diffusion.student(k);
            assert_eq!(student.teacher(), diffusion);
            (student.sampling_timesteps(), student.network_evaluations())
        };
        assert_eq!(student(1), (vec![90], 1));
        assert_eq!(student(2), (vec![90, 40], 2));
        assert_eq!(student(3), (vec![90, 60, 20], 3));
        assert_eq!(student(10).0, vec![90, 80, 70, 60, 50, 40, 30, 20, 10, 0]);
        let mut config = PolicyConfig::preset("lite").unwrap();
        config.diffusion.distilled_steps = Some(0);
        let error = config.validate().unwrap_err().to_string();
        assert!(error.contains("distilled_steps"), "{error}");
    }

    #[test]
    fn the_paper_condition_holds_three_cameras_and_the_state_over_two_steps() {
        let config = PolicyConfig::preset("paper").unwrap();
        assert_eq!(config.global_cond_dim(), 2 * (3 * 64 + 10));
        let two = config.with_cameras(vec!["birdseye".into(), "right_wrist".into()]);
        assert_eq!(two.global_cond_dim(), 2 * (2 * 64 + 10));
    }
}
