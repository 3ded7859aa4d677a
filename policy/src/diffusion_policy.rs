//! A complete policy: configuration, normalisers, trained weights and their EMA, and inference
//! from an observation window to the executed slice of an action chunk.

use anyhow::{Context, Result, bail};
use tch::{Device, Kind, Tensor};

use crate::config::{ObservationConfig, PolicyConfig};
use crate::model::{
    DiffusionModel, Network, NoiseSchedule, ObservationBatch, Precision, SamplerTerm, action_noise,
    mixed_trajectory,
};
use crate::normalizer::Normalizers;

/// One observation step as the policy reads it.
#[derive(Debug, Clone, PartialEq)]
pub struct ObservationStep {
    /// Robot state (10-D), or for low-dimensional policies the state followed by landmarks.
    pub state: Vec<f64>,
    /// One RGB image per camera of the policy, in its camera order; empty for low-dim policies.
    pub images: Vec<Image>,
}

/// A decoded RGB image, row-major, 3 bytes a pixel.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
}

/// Parameter counts of a policy network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct ParamCounts {
    pub total: i64,
    pub unet: i64,
    pub encoders: i64,
}

/// Configuration, normalisers, weights (trained and EMA) and the noise schedule.
#[derive(Debug)]
pub struct DiffusionPolicy {
    pub config: PolicyConfig,
    pub normalizers: Normalizers,
    pub schedule: NoiseSchedule,
    /// The weights the optimiser updates.
    pub network: Network,
    /// The exponential moving average of `network`, used for inference.
    pub ema: Network,
    /// A guided policy's model of the losers (EMA weights of a policy fitted to them from the
    /// same start), which sampling steers away from at `config.diffusion.loser_guidance`.
    /// Classifier-free guidance's extrapolation with the losers as the negative: where winners
    /// and losers act alike the two outputs agree and each step is the policy's own; where
    /// they part, the step moves further from what the losers did.
    pub losers: Option<Network>,
}

impl DiffusionPolicy {
    /// A freshly initialised policy; its EMA starts equal to the weights.
    pub fn new(config: PolicyConfig, normalizers: Normalizers, device: Device) -> Result<Self> {
        config
            .validate()
            .map_err(|e| anyhow::anyhow!("invalid policy configuration: {e}"))?;
        if normalizers.state.dim() != config.state_dim()
            || normalizers.action.dim() != config.action_dim
        {
            bail!(
                "normaliser sizes (state {}, action {}) do not match the configuration (state {}, action {})",
                normalizers.state.dim(),
                normalizers.action.dim(),
                config.state_dim(),
                config.action_dim
            );
        }
        if !normalizers.images.is_empty() && normalizers.images.len() != config.cameras().len() {
            bail!(
                "{} pixel normalisers for {} cameras",
                normalizers.images.len(),
                config.cameras().len()
            );
        }
        let mut network = Network::new(&config, device);
        network.model.encoder.normalize_pixels(&normalizers.images);
        let ema = Network::copy_of(&config, &network)?;
        let losers = (config.diffusion.loser_guidance.is_some())
            .then(|| Network::copy_of(&config, &network))
            .transpose()?;
        Ok(DiffusionPolicy {
            schedule: NoiseSchedule::squaredcos_cap_v2(config.diffusion.train_steps),
            config,
            normalizers,
            network,
            ema,
            losers,
        })
    }

    /// The device the weights live on.
    pub fn device(&self) -> Device {
        self.network.vs.device()
    }

    /// Parameters in total, in the U-Net (`model.*`) and in the camera encoders.
    pub fn param_counts(&self) -> ParamCounts {
        ParamCounts {
            total: self.network.param_count(""),
            unet: self.network.param_count("model."),
            encoders: self.network.param_count("obs_encoder."),
        }
    }

    /// One observation window as a batch of one, normalised and checked against the
    /// configuration.
    pub fn window_batch(&self, window: &[ObservationStep]) -> Result<ObservationBatch> {
        let to = self.config.n_obs_steps;
        if window.len() != to {
            bail!(
                "the policy needs {to} observation steps, got {}",
                window.len()
            );
        }
        let mut state = Vec::with_capacity(to * self.config.state_dim());
        for (index, step) in window.iter().enumerate() {
            if step.state.len() != self.config.state_dim() {
                bail!(
                    "observation step {index}: state has {} values, the policy reads {}",
                    step.state.len(),
                    self.config.state_dim()
                );
            }
            state.extend(
                self.normalizers
                    .state
                    .normalize(&step.state)
                    .iter()
                    .map(|&v| v as f32),
            );
        }
        let state = Tensor::from_slice(&state).view([1, to as i64, -1]);
        let images = match &self.config.observation {
            ObservationConfig::LowDim { .. } => None,
            ObservationConfig::Images {
                cameras,
                image_size: [h, w],
                ..
            } => {
                let mut bytes = Vec::with_capacity(to * cameras.len() * h * w * 3);
                for (index, step) in window.iter().enumerate() {
                    if step.images.len() != cameras.len() {
                        bail!(
                            "observation step {index}: {} images, the policy reads {} cameras ({})",
                            step.images.len(),
                            cameras.len(),
                            cameras.join(", ")
                        );
                    }
                    for (image, camera) in step.images.iter().zip(cameras) {
                        if (image.height, image.width) != (*h, *w) || image.rgb.len() != h * w * 3 {
                            bail!(
                                "observation step {index}, camera {camera}: image is {}x{} ({} bytes), the policy reads {w}x{h} RGB",
                                image.width,
                                image.height,
                                image.rgb.len()
                            );
                        }
                        bytes.extend_from_slice(&image.rgb);
                    }
                }
                let (h, w) = (*h as i64, *w as i64);
                Some(
                    Tensor::from_slice(&bytes)
                        .view([1, to as i64, cameras.len() as i64, h, w, 3])
                        .permute([0, 1, 2, 5, 3, 4]),
                )
            }
        };
        Ok(ObservationBatch { state, images }.to_device(self.device()))
    }

    /// The actions to execute for this window: `n_action_steps` unnormalised action vectors
    /// from index To - 1 of a sampled chunk, using the EMA weights.
    pub fn act(&self, window: &[ObservationStep]) -> Result<Vec<Vec<f64>>> {
        let noise = action_noise(&self.config, 1, self.device());
        self.act_from_noise(window, noise)
    }

    /// [`DiffusionPolicy::act`] from given starting noise (1, H, Da): the same noise gives the
    /// same actions, whatever else draws from torch's generator.
    pub fn act_from_noise(
        &self,
        window: &[ObservationStep],
        noise: Tensor,
    ) -> Result<Vec<Vec<f64>>> {
        let batch = self.window_batch(window)?;
        let chunk = tch::no_grad(|| self.denoise(&batch, noise.to_device(self.device())));
        let start = self.config.n_obs_steps as i64 - 1;
        let executed = chunk
            .get(0)
            .narrow(0, start, self.config.n_action_steps as i64)
            .to_device(Device::Cpu)
            .to_kind(Kind::Double)
            .contiguous();
        let flat: Vec<f64> = Vec::try_from(executed.view([-1])).context("reading actions")?;
        Ok(flat
            .chunks(self.config.action_dim)
            .map(|a| self.normalizers.action.unnormalize(a))
            .collect())
    }

    /// Readies the EMA weights, which inference uses: casts them to `precision` and, on the
    /// CPU, lays the camera trunks' weights out channels-last (and for int8 rounds the U-Net's
    /// convolution weights). The trained weights stay as they are; a policy kept for training
    /// should not be prepared, since the EMA update mixes the two.
    pub fn prepare_for_inference(&mut self, precision: Precision) {
        let on_cpu = self.device() == Device::Cpu;
        for network in std::iter::once(&mut self.ema).chain(&mut self.losers) {
            network.vs.set_kind(precision.kind());
            if on_cpu {
                network.use_channels_last();
            }
            (network.model.unet).use_int8_weights(on_cpu && precision == Precision::Int8);
        }
    }

    /// The number format inference runs in.
    pub fn inference_precision(&self) -> Precision {
        self.ema.precision()
    }

    /// A normalised action chunk (B, H, Da) for a batch of windows with the EMA weights, at
    /// the configuration's sampling timesteps (DDIM's, or a distilled student's).
    pub fn sample_chunk(&self, batch: &ObservationBatch) -> Tensor {
        let noise = action_noise(&self.config, batch.batch_size(), self.device());
        self.denoise(batch, noise)
    }

    /// The chunk [`DiffusionPolicy::sample_chunk`] samples, from given starting noise (B, H, Da):
    /// the same noise gives the same chunk, whatever else draws from torch's generator.
    pub fn denoise(&self, batch: &ObservationBatch, noise: Tensor) -> Tensor {
        let kind = self.inference_precision().kind();
        let condition = |model: &DiffusionModel| {
            let prepared = model.encoder.prepare(batch, false).to_kind(kind);
            model.encoder.encode(&prepared)
        };
        let model = &self.ema.model;
        let cond = condition(model);
        let (Some(losers), Some(weight)) = (&self.losers, self.config.diffusion.loser_guidance)
        else {
            return model.sample(&cond, noise, &self.schedule, &self.config.diffusion);
        };
        let losers_cond = condition(&losers.model);
        let terms = [
            SamplerTerm {
                model,
                global_cond: &cond,
                weight: 1.0 + weight,
            },
            SamplerTerm {
                model: &losers.model,
                global_cond: &losers_cond,
                weight: -weight,
            },
        ];
        let mut path = mixed_trajectory(&terms, noise, &self.schedule, &self.config.diffusion);
        path.pop().expect("a trajectory ends in its chunk")
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::normalizer::{MinMaxNormalizer, PixelNormalizer};

    /// A tiny image configuration (one camera, 16x16 images) for fast tests.
    pub(crate) fn tiny_config() -> PolicyConfig {
        let mut config = PolicyConfig::preset("lite")
            .unwrap()
            .with_cameras(vec!["birdseye".into()]);
        if let ObservationConfig::Images {
            image_size,
            crop_size,
            encoder,
            ..
        } = &mut config.observation
        {
            *image_size = [16, 16];
            *crop_size = [12, 12];
            *encoder = crate::config::EncoderConfig::SmallCnn {
                channels: vec![16],
                num_keypoints: 4,
            };
        }
        config.unet.down_dims = vec![16, 32];
        config.unet.step_embed_dim = 8;
        config.horizon = 8;
        config.n_action_steps = 4;
        config
    }

    pub(crate) fn unit_normalizers(config: &PolicyConfig) -> Normalizers {
        let unit = |d: usize| {
            let lo = vec![-1.0; d];
            let hi = vec![1.0; d];
            MinMaxNormalizer::fit([lo.as_slice(), hi.as_slice()]).unwrap()
        };
        Normalizers {
            state: unit(config.state_dim()),
            action: unit(config.action_dim),
            images: Vec::new(),
        }
    }

    pub(crate) fn tiny_policy() -> DiffusionPolicy {
        let config = tiny_config();
        let normalizers = unit_normalizers(&config);
        DiffusionPolicy::new(config, normalizers, Device::Cpu).unwrap()
    }

    pub(crate) fn tiny_window(config: &PolicyConfig) -> Vec<ObservationStep> {
        let [h, w] = match &config.observation {
            ObservationConfig::Images { image_size, .. } => *image_size,
            ObservationConfig::LowDim { .. } => [0, 0],
        };
        (0..config.n_obs_steps)
            .map(|s| ObservationStep {
                state: vec![0.1 * s as f64; config.state_dim()],
                images: config
                    .cameras()
                    .iter()
                    .map(|_| Image {
                        width: w,
                        height: h,
                        rgb: (0..h * w * 3).map(|i| (i % 251) as u8).collect(),
                    })
                    .collect(),
            })
            .collect()
    }

    #[test]
    fn pixels_enter_the_encoder_as_the_normalisers_say() {
        let policy = tiny_policy();
        let with_pixels = |images: Vec<PixelNormalizer>| {
            let normalizers = Normalizers {
                images,
                ..policy.normalizers.clone()
            };
            let mut other =
                DiffusionPolicy::new(policy.config.clone(), normalizers, Device::Cpu).unwrap();
            other.ema.vs.copy(&policy.ema.vs).unwrap();
            other
        };
        let window = tiny_window(&policy.config);
        let noise = action_noise(&policy.config, 1, Device::Cpu);
        let act = |p: &DiffusionPolicy| p.act_from_noise(&window, noise.copy()).unwrap();
        let unit = with_pixels(vec![PixelNormalizer::UNIT_RANGE]);
        assert_eq!(
            act(&unit),
            act(&policy),
            "the unit range is crease's default"
        );
        let dataset_stats = with_pixels(vec![PixelNormalizer::mean_std([0.4; 3], [0.2; 3])]);
        assert_ne!(act(&dataset_stats), act(&policy));
        let two = Normalizers {
            images: vec![PixelNormalizer::UNIT_RANGE; 2],
            ..policy.normalizers.clone()
        };
        let error = DiffusionPolicy::new(policy.config.clone(), two, Device::Cpu).unwrap_err();
        assert!(
            error
                .to_string()
                .contains("2 pixel normalisers for 1 cameras")
        );
    }

    #[test]
    fn act_returns_the_executed_slice_within_the_action_range() {
        tch::manual_seed(3);
        let policy = tiny_policy();
        let actions = policy.act(&tiny_window(&policy.config)).unwrap();
        assert_eq!(actions.len(), policy.config.n_action_steps);
        // Clipped x0 and a unit normaliser keep every action in [-1, 1].
        assert!(actions.iter().flatten().all(|a| a.abs() <= 1.0 + 1e-6));
        assert!(actions.iter().all(|a| a.len() == 10));
    }

    /// Samples a chunk for `policy`'s tiny window from one fixed noise tensor, for comparing
    /// inference formats (seeding torch's global generator would race other tests).
    fn fixed_noise_sampler(
        policy: &DiffusionPolicy,
    ) -> impl Fn(&DiffusionPolicy) -> Tensor + use<> {
        let batch = policy.window_batch(&tiny_window(&policy.config)).unwrap();
        let noise = action_noise(&policy.config, 1, Device::Cpu);
        move |policy| tch::no_grad(|| policy.denoise(&batch, noise.shallow_clone()))
    }

    #[test]
    fn bf16_inference_samples_close_to_f32_from_the_same_noise() {
        let mut policy = tiny_policy();
        let sample = fixed_noise_sampler(&policy);
        let f32_chunk = sample(&policy);
        policy.prepare_for_inference(Precision::Bf16);
        assert_eq!(policy.inference_precision(), Precision::Bf16);
        let bf16_chunk = sample(&policy);
        assert_eq!(bf16_chunk.kind(), Kind::Float, "DDIM runs in f32");
        let diff = f64::try_from((&bf16_chunk - &f32_chunk).abs().max()).unwrap();
        // bf16 keeps 8 bits of mantissa: the chunk moves, but by rounding, not by a mistake.
        // Random weights here move it by 0.02 to 0.04.
        assert!(diff > 0.0 && diff < 0.2, "{diff}");
    }

    #[test]
    fn int8_inference_rounds_the_unet_weights_and_samples_close_to_bf16() {
        let mut policy = tiny_policy();
        let sample = fixed_noise_sampler(&policy);
        policy.prepare_for_inference(Precision::Bf16);
        let bf16_chunk = sample(&policy);
        policy.prepare_for_inference(Precision::Int8);
        assert_eq!(policy.inference_precision(), Precision::Int8);
        let diff = f64::try_from((sample(&policy) - &bf16_chunk).abs().max()).unwrap();
        assert!(diff > 0.0 && diff < 0.2, "{diff}");
        // Back to bf16, the int8 copies go and the bf16 chunk returns.
        policy.prepare_for_inference(Precision::Bf16);
        assert_eq!(policy.inference_precision(), Precision::Bf16);
        assert!(sample(&policy).equal(&bf16_chunk));
    }

    #[test]
    fn f32_inference_on_channels_last_trunks_samples_the_same_chunk() {
        let mut policy = tiny_policy();
        let sample = fixed_noise_sampler(&policy);
        let before = sample(&policy);
        policy.prepare_for_inference(Precision::F32);
        let trunk_weights: Vec<Tensor> = policy
            .ema
            .vs
            .variables()
            .into_values()
            // A 1x1 kernel's channels-last strides are also contiguous ones.
            .filter(|w| w.dim() == 4 && w.size()[2] > 1)
            .collect();
        assert!(!trunk_weights.is_empty());
        assert!(
            trunk_weights.iter().all(|w| !w.is_contiguous()),
            "laid out channels-last"
        );
        let diff = f64::try_from((sample(&policy) - before).abs().max()).unwrap();
        assert!(diff < 1e-5, "{diff}");
    }

    #[test]
    fn loser_guidance_moves_the_chunk_only_where_the_losers_model_differs() {
        let mut policy = tiny_policy();
        let sample = fixed_noise_sampler(&policy);
        let unguided = sample(&policy);
        let guide = |policy: &mut DiffusionPolicy, losers: &Network, weight: f64| {
            policy.config.diffusion.loser_guidance = Some(weight);
            policy.losers = Some(Network::copy_of(&policy.config, losers).unwrap());
        };
        let largest_move = |chunk: Tensor| f64::try_from((chunk - &unguided).abs().max()).unwrap();
        // A losers' model equal to the policy: (1 + w) x - w x, whatever the weight.
        let same = Network::copy_of(&policy.config, &policy.ema).unwrap();
        guide(&mut policy, &same, 2.0);
        assert!(largest_move(sample(&policy)) < 1e-5);
        // Another model at weight 0 leaves the policy's chunk; at weight 1 it moves it.
        let other = Network::new(&policy.config, Device::Cpu);
        guide(&mut policy, &other, 0.0);
        assert!(largest_move(sample(&policy)) < 1e-5);
        guide(&mut policy, &other, 1.0);
        assert!(largest_move(sample(&policy)) > 1e-3);
    }

    #[test]
    fn a_window_of_the_wrong_shape_is_refused_with_the_reason() {
        let policy = tiny_policy();
        let mut window = tiny_window(&policy.config);
        window[1].images[0].width = 15;
        let error = policy.act(&window).unwrap_err().to_string();
        assert!(
            error.contains("step 1") && error.contains("birdseye"),
            "{error}"
        );
        let error = policy.act(&window[..1]).unwrap_err().to_string();
        assert!(error.contains("2 observation steps"), "{error}");
    }

    #[test]
    fn parameter_counts_split_into_unet_and_encoders() {
        let counts = tiny_policy().param_counts();
        assert_eq!(counts.total, counts.unet + counts.encoders);
        assert!(counts.unet > 0 && counts.encoders > 0);
    }
}
