//! The diffusion policy network: observation encoder plus conditional U-Net, with the noise
//! schedule that trains and samples it.

pub mod encoder;
mod layers;
pub mod schedule;
pub mod unet;

use tch::nn::{self, VarStore};
use tch::{Device, Kind, Tensor};

pub use encoder::{ObservationBatch, ObservationEncoder, PreparedObservation};
pub use schedule::NoiseSchedule;
pub use unet::{ConditionalUnet1D, Conditioning};

use crate::config::{DiffusionConfig, PolicyConfig};

/// The number format a network computes in. Training is f32; inference can run in bfloat16,
/// which halves the weight bytes each denoising step reads (the U-Net at batch 1 is bound by
/// them) and uses the CPU's bf16 matrix units where it has them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    #[default]
    F32,
    Bf16,
    /// bf16, with the U-Net's convolution weights also rounded to int8 per output channel for
    /// the products of at most four rows (batch 1 at the U-Net's deepest levels, most of its
    /// weights), where libtorch's weight-only int8 kernel reads half the bytes. CPU only;
    /// elsewhere it is bf16.
    Int8,
}

impl Precision {
    /// Every format, from the most exact.
    pub const ALL: [Precision; 3] = [Precision::F32, Precision::Bf16, Precision::Int8];

    /// The tensor kind of the format's activations (and of its weights, bar int8 ones).
    pub fn kind(self) -> Kind {
        match self {
            Precision::F32 => Kind::Float,
            Precision::Bf16 | Precision::Int8 => Kind::BFloat16,
        }
    }

    /// The format named `text`, as [`Precision::name`] writes it.
    pub fn parse(text: &str) -> Result<Precision, crate::config::ConfigError> {
        Precision::ALL
            .into_iter()
            .find(|p| p.name() == text)
            .ok_or_else(|| crate::config::ConfigError::UnknownName {
                what: "precision",
                name: text.into(),
                known: Precision::ALL.iter().map(|p| p.name()).collect(),
            })
    }

    /// The name used on the command line and in reports (`f32`, `bf16`, `int8`).
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
            Precision::Int8 => "int8",
        }
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Encoder and denoiser, with variables named `obs_encoder.*` and `model.*` as in Chi et al.'s
/// `DiffusionUnetHybridImagePolicy`.
#[derive(Debug)]
pub struct DiffusionModel {
    pub encoder: ObservationEncoder,
    pub unet: ConditionalUnet1D,
}

impl DiffusionModel {
    /// Builds the network's variables under `root`.
    pub fn new(root: nn::Path, config: &PolicyConfig) -> Self {
        DiffusionModel {
            encoder: ObservationEncoder::new(&root / "obs_encoder", &config.observation),
            unet: ConditionalUnet1D::new(
                &root / "model",
                config.action_dim,
                config.global_cond_dim(),
                &config.unet,
            ),
        }
    }

    /// Denoises from Gaussian noise with DDIM at the sampler's timesteps
    /// ([`DiffusionConfig::sampling_timesteps`]: DDIM's, or a distilled student's few): the
    /// observation condition is computed once, the FiLM parameters of all steps in one batch,
    /// then one U-Net pass per step. The U-Net runs in the condition's number format, the DDIM
    /// update in f32. Returns normalised action sequences (B, H, Da).
    pub fn sample(
        &self,
        global_cond: &Tensor,
        noise: Tensor,
        schedule: &NoiseSchedule,
        sampler: &DiffusionConfig,
    ) -> Tensor {
        let mut path = self.trajectory(global_cond, noise, schedule, sampler);
        path.pop().expect("a trajectory ends in its chunk")
    }

    /// [`DiffusionModel::sample`]'s whole path: the sample before each step (the noise first),
    /// then the chunk, `timesteps.len() + 1` tensors (B, H, Da) in f32. A distilled student
    /// learns from its teacher's.
    pub fn trajectory(
        &self,
        global_cond: &Tensor,
        noise: Tensor,
        schedule: &NoiseSchedule,
        sampler: &DiffusionConfig,
    ) -> Vec<Tensor> {
        let term = SamplerTerm {
            model: self,
            global_cond,
            weight: 1.0,
        };
        mixed_trajectory(&[term], noise, schedule, sampler)
    }
}

/// One network's share of a sampler's prediction: guidance mixes several networks' outputs
/// at every step, each with its own observation condition.
pub struct SamplerTerm<'a> {
    pub model: &'a DiffusionModel,
    /// The observation condition this network's encoder made (B, cond).
    pub global_cond: &'a Tensor,
    /// Its weight in the step's prediction; the weights of a sampler's terms sum to 1.
    pub weight: f64,
}

/// [`DiffusionModel::trajectory`] with each step's prediction the weighted sum of `terms`'
/// outputs at the same point.
pub fn mixed_trajectory(
    terms: &[SamplerTerm],
    noise: Tensor,
    schedule: &NoiseSchedule,
    sampler: &DiffusionConfig,
) -> Vec<Tensor> {
    let timesteps = sampler.sampling_timesteps();
    let first = terms.first().expect("a sampler has a network");
    let (b, steps) = (first.global_cond.size()[0], timesteps.len() as i64);
    let t = timesteps_per_sample(&timesteps, b, first.global_cond.device());
    let conditionings: Vec<Conditioning> = terms
        .iter()
        .map(|term| (term.model.unet).condition(&t, &term.global_cond.repeat([steps, 1])))
        .collect();
    let mut path = vec![noise];
    for (index, &t) in timesteps.iter().enumerate() {
        let x = path.last().expect("starts with the noise");
        let output = terms
            .iter()
            .zip(&conditionings)
            .map(|(term, conditioning)| {
                let output = (term.model.unet)
                    .forward_conditioned(
                        &x.to_kind(term.global_cond.kind()),
                        &conditioning.rows(index as i64 * b, b),
                    )
                    .to_kind(Kind::Float);
                if term.weight == 1.0 {
                    output
                } else {
                    output * term.weight
                }
            })
            .reduce(|sum, output| sum + output)
            .expect("a sampler has a network");
        let prev = timesteps.get(index + 1).copied();
        let (prediction, clip) = (sampler.prediction, sampler.clip_sample);
        path.push(schedule.ddim_step(x, &output, prediction, t, prev, clip));
    }
    path
}

/// A network with its own variable store (the trained weights, their EMA, or a frozen
/// reference).
#[derive(Debug)]
pub struct Network {
    pub vs: VarStore,
    pub model: DiffusionModel,
}

impl Network {
    /// Fresh weights (PyTorch's default initialisation) on `device`.
    pub fn new(config: &PolicyConfig, device: Device) -> Self {
        let vs = VarStore::new(device);
        let model = DiffusionModel::new(vs.root(), config);
        Network { vs, model }
    }

    /// A network with the same weights as `source`.
    pub fn copy_of(config: &PolicyConfig, source: &Network) -> Result<Self, tch::TchError> {
        let mut network = Network::new(config, source.vs.device());
        network.vs.copy(&source.vs)?;
        network.model.encoder.copy_pixels_of(&source.model.encoder);
        Ok(network)
    }

    /// The number format of the weights.
    pub fn precision(&self) -> Precision {
        match self.vs.kind() {
            Kind::BFloat16 if self.model.unet.uses_int8_weights() => Precision::Int8,
            Kind::BFloat16 => Precision::Bf16,
            _ => Precision::F32,
        }
    }

    /// Lays the 2-D convolution weights out channels-last (NHWC strides; same shapes and
    /// values). oneDNN then runs the camera trunks without reordering the weights on every
    /// call: the `paper` preset's encoders took half the time in f32 and two thirds in bf16
    /// on the 2-core development machine.
    pub fn use_channels_last(&mut self) {
        tch::no_grad(|| {
            for (_, mut weight) in self.vs.variables() {
                if weight.dim() == 4 {
                    let channels_last = weight
                        .permute([0, 2, 3, 1])
                        .contiguous()
                        .permute([0, 3, 1, 2]);
                    weight.set_data(&channels_last);
                }
            }
        });
    }

    /// Number of parameters whose names start with `prefix`.
    pub fn param_count(&self, prefix: &str) -> i64 {
        self.vs
            .variables()
            .iter()
            .filter(|(name, _)| name.starts_with(prefix))
            .map(|(_, t)| t.numel() as i64)
            .sum()
    }
}

/// Each of `timesteps` repeated for a batch of `b`, step by step: (steps x b,) int64, the rows
/// of a batch evaluated at every step at once.
pub fn timesteps_per_sample(timesteps: &[usize], b: i64, device: Device) -> Tensor {
    let t: Vec<i64> = timesteps
        .iter()
        .flat_map(|&t| std::iter::repeat_n(t as i64, b as usize))
        .collect();
    Tensor::from_slice(&t).to_device(device)
}

/// Standard normal noise of the action-sequence shape.
pub fn action_noise(config: &PolicyConfig, batch: i64, device: Device) -> Tensor {
    Tensor::randn(
        [batch, config.horizon as i64, config.action_dim as i64],
        (Kind::Float, device),
    )
}
