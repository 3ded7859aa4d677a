//! The DDPM noise schedule (squaredcos_cap_v2) and the DDIM sampler for epsilon or sample
//! prediction, as in diffusers' `DDPMScheduler`/`DDIMScheduler` with `set_alpha_to_one` and
//! `leading` spacing.

use tch::{Kind, Tensor};

use crate::config::Prediction;

/// Cumulative signal levels abar(t) of the training schedule, in f64.
#[derive(Debug, Clone)]
pub struct NoiseSchedule {
    alphas_cumprod: Vec<f64>,
}

impl NoiseSchedule {
    /// squaredcos_cap_v2 with `train_steps` steps:
    /// beta_i = min(1 - abar((i+1)/n) / abar(i/n), 0.999), abar(t) = cos^2((t + 0.008) / 1.008 * pi/2).
    pub fn squaredcos_cap_v2(train_steps: usize) -> Self {
        let abar = |t: f64| {
            ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2)
                .cos()
                .powi(2)
        };
        let n = train_steps as f64;
        let mut cumprod = 1.0;
        let alphas_cumprod = (0..train_steps)
            .map(|i| {
                let beta = (1.0 - abar((i + 1) as f64 / n) / abar(i as f64 / n)).min(0.999);
                cumprod *= 1.0 - beta;
                cumprod
            })
            .collect();
        NoiseSchedule { alphas_cumprod }
    }

    /// Number of training steps.
    pub fn train_steps(&self) -> usize {
        self.alphas_cumprod.len()
    }

    /// abar(t) for one training step.
    pub fn alpha_cumprod(&self, t: usize) -> f64 {
        self.alphas_cumprod[t]
    }

    /// Forward process: x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps, per sample of the batch.
    /// `timesteps` is an int64 tensor of shape (B,); `x0` and `noise` are (B, ...).
    pub fn add_noise(&self, x0: &Tensor, noise: &Tensor, timesteps: &Tensor) -> Tensor {
        let table = Tensor::from_slice(&self.alphas_cumprod)
            .to_kind(Kind::Float)
            .to_device(x0.device());
        let abar = table.index_select(0, timesteps);
        let mut shape = vec![-1i64];
        shape.extend(std::iter::repeat_n(1, x0.dim() - 1));
        let abar = abar.view(shape.as_slice());
        x0 * abar.sqrt() + noise * (abar.ones_like() - &abar).sqrt()
    }

    /// One deterministic DDIM step (eta 0) from `x_t` with the network's `output` at timestep
    /// `t` (the noise or the clean sample, as `prediction` says), to timestep `prev` (`None`:
    /// the clean end, abar = 1). The predicted x0 is clipped into [-1, 1] when `clip` is set;
    /// the noise direction keeps the raw prediction.
    pub fn ddim_step(
        &self,
        x_t: &Tensor,
        output: &Tensor,
        prediction: Prediction,
        t: usize,
        prev: Option<usize>,
        clip: bool,
    ) -> Tensor {
        let abar_t = self.alphas_cumprod[t];
        let abar_prev = prev.map_or(1.0, |prev| self.alphas_cumprod[prev]);
        let (x0, eps) = match prediction {
            Prediction::Epsilon => (
                (x_t - output * (1.0 - abar_t).sqrt()) / abar_t.sqrt(),
                output.shallow_clone(),
            ),
            Prediction::Sample => (
                output.shallow_clone(),
                (x_t - output * abar_t.sqrt()) / (1.0 - abar_t).sqrt(),
            ),
        };
        let x0 = if clip { x0.clamp(-1.0, 1.0) } else { x0 };
        x0 * abar_prev.sqrt() + eps * (1.0 - abar_prev).sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cosine_schedule_matches_its_closed_form() {
        let schedule = NoiseSchedule::squaredcos_cap_v2(100);
        let abar = |t: f64| {
            ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2)
                .cos()
                .powi(2)
        };
        // Without the 0.999 cap the product telescopes to abar(t+1)/abar(0).
        for t in [0usize, 10, 50, 90] {
            let expected = abar((t + 1) as f64 / 100.0) / abar(0.0);
            assert!((schedule.alpha_cumprod(t) - expected).abs() < 1e-9, "t={t}");
        }
        // The last beta is capped at 0.999.
        let last = schedule.alpha_cumprod(99) / schedule.alpha_cumprod(98);
        assert!((last - 0.001).abs() < 1e-12, "{last}");
    }

    #[test]
    fn a_ddim_step_with_the_true_noise_recovers_the_clean_sample_at_the_last_step() {
        let schedule = NoiseSchedule::squaredcos_cap_v2(100);
        let x0 = Tensor::from_slice(&[0.5f32, -0.25, 0.9]).view([1, 3]);
        let eps = Tensor::from_slice(&[1.0f32, -2.0, 0.3]).view([1, 3]);
        let t = Tensor::from_slice(&[10i64]);
        let x_t = schedule.add_noise(&x0, &eps, &t);
        let back = schedule.ddim_step(&x_t, &eps, Prediction::Epsilon, 10, Some(0), true);
        let expected = &x0 * schedule.alpha_cumprod(0).sqrt()
            + &eps * (1.0 - schedule.alpha_cumprod(0)).sqrt();
        assert!(f64::try_from((back - &expected).abs().max()).unwrap() < 1e-5);
        let x_0 = schedule.add_noise(&x0, &eps, &Tensor::from_slice(&[0i64]));
        let last = schedule.ddim_step(&x_0, &eps, Prediction::Epsilon, 0, None, true);
        assert!(f64::try_from((last - &x0).abs().max()).unwrap() < 1e-5);
        // Predicting the clean sample instead of the noise takes the same step.
        let from_sample = schedule.ddim_step(&x_t, &x0, Prediction::Sample, 10, Some(0), true);
        assert!(f64::try_from((from_sample - expected).abs().max()).unwrap() < 1e-5);
    }
}
