//! `crease policy bench`: parameter counts, inference latency of one action chunk at batch 1
//! (observation encoding and DDIM included) in each number format, the same for distilled
//! students of a few network evaluations, how far the reduced formats' chunks lie from the f32
//! one, and training throughput for DDPM and for RKO (which also runs
//! the frozen reference) in f32 and in bf16 mixed precision, on synthetic data of the preset's
//! shapes.

use std::time::Instant;

use anyhow::Result;
use serde::Serialize;
use tch::{Device, Kind, Tensor};

use crate::config::{ObservationConfig, PolicyConfig};
use crate::diffusion_policy::{DiffusionPolicy, Image, ObservationStep};
use crate::loss::Method;
use crate::model::{Network, ObservationBatch, Precision};
use crate::normalizer::{MinMaxNormalizer, Normalizers};
use crate::trainer::{TrainBatch, Trainer};

/// What to measure.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    /// Timed inference calls (after two warm-up calls).
    pub infer_iterations: usize,
    /// Timed training steps per method (after one warm-up step); the median counts.
    pub train_steps: usize,
    /// Training batch size (the anchor's is 8).
    pub train_batch: usize,
    /// Network evaluations per chunk of the distilled students timed beside DDIM.
    pub student_steps: Vec<usize>,
}

impl Default for BenchOptions {
    fn default() -> Self {
        BenchOptions {
            infer_iterations: 20,
            train_steps: 7,
            train_batch: 8,
            student_steps: vec![1, 2, 3],
        }
    }
}

/// Chunk latency of a distilled student (`crease distill`) of the preset's shapes: the same
/// network, evaluated `steps` times instead of DDIM's.
#[derive(Debug, Clone, Serialize)]
pub struct StudentLatency {
    pub steps: usize,
    pub infer_ms_median: f64,
    pub infer_ms_p95: f64,
    pub infer_ms_median_bf16: f64,
    pub infer_ms_median_int8: f64,
}

/// The measured figures, printed as JSON by `crease policy bench --json`.
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub preset: String,
    pub params_total: i64,
    pub params_unet: i64,
    pub params_encoders: i64,
    /// f32 inference, as trained.
    pub infer_ms_median: f64,
    pub infer_ms_p95: f64,
    /// The same chunk with the weights cast to bfloat16.
    pub infer_ms_median_bf16: f64,
    pub infer_ms_p95_bf16: f64,
    /// Largest difference between the f32 and bfloat16 chunks from the same noise, in
    /// normalised action units (actions span [-1, 1]).
    pub bf16_chunk_max_abs_diff: f64,
    /// The chunk with bf16 weights and int8 U-Net products ([`Precision::Int8`]).
    pub infer_ms_median_int8: f64,
    pub infer_ms_p95_int8: f64,
    /// As `bf16_chunk_max_abs_diff`, for the int8 chunk.
    pub int8_chunk_max_abs_diff: f64,
    pub ddim_steps: usize,
    /// Students of [`BenchOptions::student_steps`] evaluations.
    pub students: Vec<StudentLatency>,
    pub train_batch: usize,
    pub train_samples_per_s: f64,
    pub train_samples_per_s_rko: f64,
    /// The same in bf16 mixed precision (`crease train --precision bf16`).
    pub train_samples_per_s_bf16: f64,
    pub train_samples_per_s_rko_bf16: f64,
    pub device: String,
}

/// Runs the benchmark for `config` on `device`.
pub fn run(config: &PolicyConfig, device: Device, options: &BenchOptions) -> Result<BenchReport> {
    tch::manual_seed(0);
    let normalizers = synthetic_normalizers(config);
    let mut policy = DiffusionPolicy::new(config.clone(), normalizers.clone(), device)?;
    let counts = policy.param_counts();

    let window = synthetic_window(config);
    let mut latency = Vec::new();
    // Per student, its latency in each format.
    let mut student_latency: Vec<Vec<Latency>> =
        options.student_steps.iter().map(|_| Vec::new()).collect();
    let mut chunks = Vec::new();
    let noise = crate::model::action_noise(config, 1, device);
    for precision in Precision::ALL {
        policy.prepare_for_inference(precision);
        latency.push(Latency::measure(
            &policy,
            &window,
            options.infer_iterations,
        )?);
        let batch = policy.window_batch(&window)?;
        chunks.push(tch::no_grad(|| {
            policy.denoise(&batch, noise.shallow_clone())
        }));
        for (&steps, latencies) in options.student_steps.iter().zip(&mut student_latency) {
            policy.config.diffusion = config.diffusion.student(steps);
            let measured = Latency::measure(&policy, &window, options.infer_iterations);
            policy.config.diffusion = config.diffusion.clone();
            latencies.push(measured?);
        }
    }
    let students = (options.student_steps.iter().zip(&student_latency))
        .map(|(&steps, latency)| StudentLatency {
            steps,
            infer_ms_median: latency[0].median_ms,
            infer_ms_p95: latency[0].p95_ms,
            infer_ms_median_bf16: latency[1].median_ms,
            infer_ms_median_int8: latency[2].median_ms,
        })
        .collect();
    let from_f32 = |chunk: &Tensor| f64::try_from((&chunks[0] - chunk).abs().max());
    let bf16_chunk_max_abs_diff = from_f32(&chunks[1])?;
    let int8_chunk_max_abs_diff = from_f32(&chunks[2])?;
    drop(policy);

    let batch = synthetic_batch(config, options.train_batch as i64, device);
    let policy = DiffusionPolicy::new(config.clone(), normalizers.clone(), device)?;
    let ddpm = Trainer::new(policy, None, Method::Ddpm)?;
    let [train_samples_per_s, train_samples_per_s_bf16] = throughput(ddpm, &batch, options)?;
    let policy = DiffusionPolicy::new(config.clone(), normalizers, device)?;
    let reference = Network::copy_of(config, &policy.network)?;
    let rko = Trainer::new(policy, Some(reference), Method::Rko)?;
    let [train_samples_per_s_rko, train_samples_per_s_rko_bf16] = throughput(rko, &batch, options)?;

    Ok(BenchReport {
        preset: config.preset.clone(),
        params_total: counts.total,
        params_unet: counts.unet,
        params_encoders: counts.encoders,
        infer_ms_median: latency[0].median_ms,
        infer_ms_p95: latency[0].p95_ms,
        infer_ms_median_bf16: latency[1].median_ms,
        infer_ms_p95_bf16: latency[1].p95_ms,
        bf16_chunk_max_abs_diff,
        infer_ms_median_int8: latency[2].median_ms,
        infer_ms_p95_int8: latency[2].p95_ms,
        int8_chunk_max_abs_diff,
        ddim_steps: config.diffusion.inference_steps,
        students,
        train_batch: options.train_batch,
        train_samples_per_s,
        train_samples_per_s_rko,
        train_samples_per_s_bf16,
        train_samples_per_s_rko_bf16,
        device: crate::device::describe(device),
    })
}

/// Median and 95th percentile of `act` on one window, after two warm-up calls.
struct Latency {
    median_ms: f64,
    p95_ms: f64,
}

impl Latency {
    fn measure(policy: &DiffusionPolicy, window: &[ObservationStep], n: usize) -> Result<Self> {
        for _ in 0..2 {
            policy.act(window)?;
        }
        let seconds = sorted_durations(n, || policy.act(window).map(drop))?;
        let percentile = |p: f64| seconds[((seconds.len() - 1) as f64 * p).round() as usize] * 1e3;
        Ok(Latency {
            median_ms: percentile(0.5),
            p95_ms: percentile(0.95),
        })
    }
}

/// Samples per second in f32 and in bf16, each at the median step time: one slow step
/// (another process waking up on a 2-core machine) does not move it.
fn throughput(
    mut trainer: Trainer,
    batch: &TrainBatch,
    options: &BenchOptions,
) -> Result<[f64; 2]> {
    let mut rates = [0.0; 2];
    for (rate, precision) in rates.iter_mut().zip([Precision::F32, Precision::Bf16]) {
        let seconds = median_step_seconds(&mut trainer, batch, precision, options.train_steps)?;
        *rate = options.train_batch as f64 / seconds;
    }
    Ok(rates)
}

/// Median seconds of one training step of `method` at `batch` in `precision` on `device`, on
/// synthetic data of `config`'s shapes (after one warm-up step): what a run of that many steps
/// costs on this machine, data loading aside.
pub fn training_step_seconds(
    config: &PolicyConfig,
    device: Device,
    method: Method,
    batch: usize,
    precision: Precision,
    steps: usize,
) -> Result<f64> {
    tch::manual_seed(0);
    let policy = DiffusionPolicy::new(config.clone(), synthetic_normalizers(config), device)?;
    // A preference method's reference, or a student's teacher (of the same shapes).
    let reference = match method.needs_frozen_network() {
        true => Some(Network::copy_of(config, &policy.network)?),
        false => None,
    };
    let mut trainer = Trainer::new(policy, reference, method)?;
    let batch = synthetic_batch(config, batch as i64, device);
    median_step_seconds(&mut trainer, &batch, precision, steps)
}

fn median_step_seconds(
    trainer: &mut Trainer,
    batch: &TrainBatch,
    precision: Precision,
    steps: usize,
) -> Result<f64> {
    trainer.set_precision(precision)?;
    trainer.step(batch, 1e-5)?;
    let seconds = sorted_durations(steps, || trainer.step(batch, 1e-5).map(drop))?;
    Ok(seconds[seconds.len() / 2])
}

/// The seconds each of `n` (at least one) calls of `f` took, shortest first.
fn sorted_durations(n: usize, mut f: impl FnMut() -> Result<()>) -> Result<Vec<f64>> {
    let mut seconds = (0..n.max(1))
        .map(|_| {
            let start = Instant::now();
            f().map(|()| start.elapsed().as_secs_f64())
        })
        .collect::<Result<Vec<f64>>>()?;
    seconds.sort_by(f64::total_cmp);
    Ok(seconds)
}

fn synthetic_normalizers(config: &PolicyConfig) -> Normalizers {
    let fit = |d: usize| {
        let lo = vec![-0.5; d];
        let hi = vec![0.5; d];
        MinMaxNormalizer::fit([lo.as_slice(), hi.as_slice()]).expect("two finite rows")
    };
    Normalizers {
        state: fit(config.state_dim()),
        action: fit(config.action_dim),
        images: Vec::new(),
    }
}

fn synthetic_window(config: &PolicyConfig) -> Vec<ObservationStep> {
    let images = match &config.observation {
        ObservationConfig::Images {
            cameras,
            image_size: [h, w],
            ..
        } => cameras
            .iter()
            .enumerate()
            .map(|(c, _)| Image {
                width: *w,
                height: *h,
                rgb: (0..h * w * 3)
                    .map(|i| ((i * 7 + c * 13) % 256) as u8)
                    .collect(),
            })
            .collect(),
        ObservationConfig::LowDim { .. } => Vec::new(),
    };
    (0..config.n_obs_steps)
        .map(|s| ObservationStep {
            state: (0..config.state_dim())
                .map(|d| 0.01 * (d + s) as f64)
                .collect(),
            images: images.clone(),
        })
        .collect()
}

/// Half winners, half losers, random images, states and actions.
fn synthetic_batch(config: &PolicyConfig, b: i64, device: Device) -> TrainBatch {
    let to = config.n_obs_steps as i64;
    let images = match &config.observation {
        ObservationConfig::Images {
            cameras,
            image_size: [h, w],
            ..
        } => Some(Tensor::randint(
            256,
            [b, to, cameras.len() as i64, 3, *h as i64, *w as i64],
            (Kind::Uint8, device),
        )),
        ObservationConfig::LowDim { .. } => None,
    };
    let options = (Kind::Float, device);
    let half = b / 2;
    let labels = Tensor::cat(
        &[
            Tensor::ones([half], options),
            -Tensor::ones([b - half], options),
        ],
        0,
    );
    TrainBatch {
        observations: ObservationBatch {
            state: Tensor::rand([b, to, config.state_dim() as i64], options) * 2.0 - 1.0,
            images,
        },
        actions: Tensor::rand(
            [b, config.horizon as i64, config.action_dim as i64],
            options,
        ) * 2.0
            - 1.0,
        labels: Some(labels),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::diffusion_policy::tests::tiny_config;

    #[test]
    fn the_bench_measures_every_figure_on_a_tiny_config() {
        let options = BenchOptions {
            infer_iterations: 3,
            train_steps: 1,
            train_batch: 4,
            student_steps: vec![1, 3],
        };
        let report = run(&tiny_config(), Device::Cpu, &options).unwrap();
        assert_eq!(
            report.params_total,
            report.params_unet + report.params_encoders
        );
        assert!(report.infer_ms_median > 0.0 && report.infer_ms_p95 >= report.infer_ms_median);
        assert!(report.infer_ms_median_bf16 > 0.0 && report.infer_ms_median_int8 > 0.0);
        // Random weights: rounding moves the chunk a little; a wrong cast would move it across
        // the action range.
        for diff in [
            report.bf16_chunk_max_abs_diff,
            report.int8_chunk_max_abs_diff,
        ] {
            assert!(diff > 0.0 && diff < 0.5, "{diff}");
        }
        assert!(report.train_samples_per_s > 0.0 && report.train_samples_per_s_rko > 0.0);
        assert!(report.train_samples_per_s_bf16 > 0.0 && report.train_samples_per_s_rko_bf16 > 0.0);
        assert_eq!(report.ddim_steps, 10);
        let steps: Vec<usize> = report.students.iter().map(|s| s.steps).collect();
        assert_eq!(steps, [1, 3]);
        assert!(report.students.iter().all(|s| s.infer_ms_median > 0.0
            && s.infer_ms_median_bf16 > 0.0
            && s.infer_ms_median_int8 > 0.0));
    }

    #[test]
    fn a_step_is_timed_for_ddpm_and_for_a_preference_method_with_its_reference() {
        for method in [Method::Ddpm, Method::Rko] {
            let seconds =
                training_step_seconds(&tiny_config(), Device::Cpu, method, 4, Precision::F32, 2)
                    .unwrap();
            assert!(seconds.is_finite() && seconds > 0.0, "{method}: {seconds}");
        }
    }
}
