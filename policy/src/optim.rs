//! AdamW with state that can be saved (so `--resume` continues exactly), the learning-rate
//! schedule, and the EMA of the weights.

use std::collections::HashMap;

use anyhow::{Result, bail};
use tch::Tensor;
use tch::nn::VarStore;

/// AdamW (PyTorch semantics, decoupled weight decay) over a var store's trainable variables.
#[derive(Debug)]
pub struct AdamW {
    params: Vec<(String, Tensor)>,
    exp_avg: Vec<Tensor>,
    exp_avg_sq: Vec<Tensor>,
    step: i64,
    pub betas: (f64, f64),
    pub eps: f64,
    pub weight_decay: f64,
}

impl AdamW {
    /// Chi et al.'s settings: betas (0.95, 0.999), eps 1e-8, weight decay 1e-6.
    pub fn new(vs: &VarStore) -> Self {
        let variables = vs.variables();
        let trainable: Vec<Tensor> = vs.trainable_variables();
        let mut params: Vec<(String, Tensor)> = variables
            .into_iter()
            .filter(|(_, t)| trainable.iter().any(|p| p.data_ptr() == t.data_ptr()))
            .collect();
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let zeros = || {
            params
                .iter()
                .map(|(_, p)| p.zeros_like())
                .collect::<Vec<_>>()
        };
        AdamW {
            exp_avg: zeros(),
            exp_avg_sq: zeros(),
            params,
            step: 0,
            betas: (0.95, 0.999),
            eps: 1e-8,
            weight_decay: 1e-6,
        }
    }

    /// Steps taken so far.
    pub fn steps_taken(&self) -> i64 {
        self.step
    }

    /// Clears gradients, back-propagates `loss` and applies one update at learning rate `lr`.
    pub fn backward_step(&mut self, loss: &Tensor, lr: f64) {
        for (_, p) in &mut self.params {
            p.zero_grad();
        }
        loss.backward();
        self.step += 1;
        let (b1, b2) = self.betas;
        let bias1 = 1.0 - b1.powi(self.step as i32);
        let bias2 = 1.0 - b2.powi(self.step as i32);
        tch::no_grad(|| {
            for (((_, p), m), v) in self
                .params
                .iter_mut()
                .zip(&mut self.exp_avg)
                .zip(&mut self.exp_avg_sq)
            {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let _ = p.g_mul_scalar_(1.0 - lr * self.weight_decay);
                let _ = m.lerp_(&g, 1.0 - b1);
                let _ = v.g_mul_scalar_(b2);
                let _ = v.addcmul_(&(&g * (1.0 - b2)), &g);
                let denom = v.sqrt() / bias2.sqrt() + self.eps;
                let _ = p.addcdiv_(&(&*m * (-lr / bias1)), &denom);
            }
        });
    }

    /// The optimiser state as named tensors (`exp_avg.<param>`, `exp_avg_sq.<param>`, `step`).
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut state = vec![("step".to_string(), Tensor::from_slice(&[self.step]))];
        for ((name, _), (m, v)) in self
            .params
            .iter()
            .zip(self.exp_avg.iter().zip(&self.exp_avg_sq))
        {
            state.push((format!("exp_avg.{name}"), m.shallow_clone()));
            state.push((format!("exp_avg_sq.{name}"), v.shallow_clone()));
        }
        state
    }

    /// Restores a state written by [`AdamW::state`]; every parameter must be present with its
    /// shape.
    pub fn load_state(&mut self, state: &HashMap<String, Tensor>) -> Result<()> {
        let Some(step) = state.get("step") else {
            bail!("optimiser state has no `step`");
        };
        let step = i64::try_from(step.view([-1]).get(0))?;
        for ((name, p), (m, v)) in self
            .params
            .iter()
            .zip(self.exp_avg.iter_mut().zip(self.exp_avg_sq.iter_mut()))
        {
            for (prefix, target) in [("exp_avg", m), ("exp_avg_sq", v)] {
                let key = format!("{prefix}.{name}");
                let Some(saved) = state.get(&key) else {
                    bail!("optimiser state lacks `{key}`");
                };
                if saved.size() != p.size() {
                    bail!(
                        "optimiser state `{key}` has shape {:?}, the parameter {:?}",
                        saved.size(),
                        p.size()
                    );
                }
                tch::no_grad(|| target.copy_(saved));
            }
        }
        self.step = step;
        Ok(())
    }
}

/// Linear warm-up then cosine decay to zero over `total` steps (diffusers' `cosine` schedule).
pub fn learning_rate(base: f64, step: usize, warmup: usize, total: usize) -> f64 {
    if step < warmup {
        return base * (step + 1) as f64 / warmup as f64;
    }
    let progress = (step - warmup) as f64 / (total.saturating_sub(warmup)).max(1) as f64;
    base * 0.5 * (1.0 + (std::f64::consts::PI * progress.min(1.0)).cos())
}

/// Exponential moving average of one var store's weights into another with the same names.
#[derive(Debug)]
pub struct Ema {
    pairs: Vec<(Tensor, Tensor)>,
}

impl Ema {
    /// Pairs every variable of `ema` with the one of the same name in `source`.
    pub fn new(ema: &VarStore, source: &VarStore) -> Result<Self> {
        let source = source.variables();
        let mut pairs = Vec::new();
        for (name, target) in ema.variables() {
            let Some(s) = source.get(&name) else {
                bail!("EMA variable `{name}` has no counterpart");
            };
            pairs.push((target, s.shallow_clone()));
        }
        Ok(Ema { pairs })
    }

    /// Chi et al.'s decay after `step` optimiser steps: 1 - (1 + step)^-0.75, clamped to
    /// [0, 0.9999].
    pub fn decay(step: i64) -> f64 {
        (1.0 - (1.0 + step as f64).powf(-0.75)).clamp(0.0, 0.9999)
    }

    /// ema = decay * ema + (1 - decay) * weights.
    pub fn update(&mut self, step: i64) {
        let decay = Ema::decay(step);
        tch::no_grad(|| {
            for (target, source) in &mut self.pairs {
                let _ = target.lerp_(source, 1.0 - decay);
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind, nn};

    #[test]
    fn adamw_matches_a_hand_computed_first_and_second_step() {
        let vs = nn::VarStore::new(Device::Cpu);
        let w = vs.root().var("w", &[2], nn::Init::Const(1.0));
        let mut opt = AdamW::new(&vs);
        opt.weight_decay = 0.0;
        // loss = sum(w * [1, -2]): constant gradient [1, -2].
        let coefficients = Tensor::from_slice(&[1.0f32, -2.0]);
        opt.backward_step(&(&w * &coefficients).sum(Kind::Float), 0.1);
        // First Adam step moves each weight by lr * sign(gradient) (up to eps).
        let got: Vec<f32> = Vec::try_from(&w).unwrap();
        assert!(
            (got[0] - 0.9).abs() < 1e-5 && (got[1] - 1.1).abs() < 1e-5,
            "{got:?}"
        );
        opt.backward_step(&(&w * &coefficients).sum(Kind::Float), 0.1);
        let got: Vec<f32> = Vec::try_from(&w).unwrap();
        assert!(
            (got[0] - 0.8).abs() < 1e-5 && (got[1] - 1.2).abs() < 1e-5,
            "{got:?}"
        );
        assert_eq!(opt.steps_taken(), 2);
    }

    #[test]
    fn optimiser_state_round_trips_and_mismatches_are_named() {
        let vs = nn::VarStore::new(Device::Cpu);
        let w = (vs.root() / "layer").var("w", &[3], nn::Init::Const(1.0));
        let mut opt = AdamW::new(&vs);
        opt.backward_step(&w.square().sum(Kind::Float), 0.01);
        let state: HashMap<String, Tensor> = opt.state().into_iter().collect();
        let mut fresh = AdamW::new(&vs);
        fresh.load_state(&state).unwrap();
        assert_eq!(fresh.steps_taken(), 1);
        let mut broken = state;
        broken.remove("exp_avg_sq.layer.w");
        let error = fresh.load_state(&broken).unwrap_err().to_string();
        assert!(error.contains("exp_avg_sq.layer.w"), "{error}");
    }

    #[test]
    fn ema_decay_follows_the_power_schedule_and_moves_towards_the_weights() {
        assert_eq!(Ema::decay(0), 0.0);
        assert!((Ema::decay(15) - (1.0 - 16f64.powf(-0.75))).abs() < 1e-12);
        assert_eq!(Ema::decay(10_000_000), 0.9999);
        let source = nn::VarStore::new(Device::Cpu);
        let ema = nn::VarStore::new(Device::Cpu);
        let _s = source.root().var("w", &[1], nn::Init::Const(2.0));
        let e = ema.root().var("w", &[1], nn::Init::Const(0.0));
        let mut averager = Ema::new(&ema, &source).unwrap();
        averager.update(15);
        let expected = 2.0 * (1.0 - Ema::decay(15));
        assert!((f64::try_from(&e).unwrap() - expected).abs() < 1e-6);
    }

    #[test]
    fn the_schedule_warms_up_then_decays_to_zero() {
        assert!((learning_rate(1.0, 0, 10, 100) - 0.1).abs() < 1e-12);
        assert!((learning_rate(1.0, 10, 10, 100) - 1.0).abs() < 1e-12);
        assert!(learning_rate(1.0, 100, 10, 100).abs() < 1e-12);
    }
}
