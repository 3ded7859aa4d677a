//! The visuomotor diffusion policy of crease (Chi et al.'s Diffusion Policy, CNN variant) in
//! tch: model, checkpoints, preference losses (Diffusion-DPO, -RPO, -KTO, RKO), training and the
//! live runner that feeds the control loop.

pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod data;
pub mod device;
pub mod diffusion_policy;
pub mod executor;
pub mod lerobot;
pub mod loss;
pub mod model;
pub mod normalizer;
pub mod optim;
pub mod remote;
pub mod runner;
pub mod train;
pub mod trainer;

pub use config::{ConfigError, EncoderConfig, ObservationConfig, PolicyConfig, UnetConfig};
pub use diffusion_policy::{DiffusionPolicy, Image, ObservationStep, ParamCounts};
pub use model::{DiffusionModel, Network, NoiseSchedule, ObservationBatch, Precision};
pub use normalizer::{FitError, MinMaxNormalizer, Normalizers};

/// The tch crate this policy is built on, for callers that need its types (devices, tensors).
pub use tch;
