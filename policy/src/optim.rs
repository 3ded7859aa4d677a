//! AdamW with state that can be saved (so `--resume` continues exactly), the learning-rate
//! schedule, and the EMA of the weights, which the optimiser updates in the same pass.

use std::collections::HashMap;

use anyhow::{Result, bail};
use tch::nn::VarStore;
use tch::{Kind, Tensor};

/// AdamW (PyTorch semantics, decoupled weight decay) over a var store's trainable variables.
#[derive(Debug)]
pub struct AdamW {
    params: Vec<(String, Tensor)>,
    exp_avg: Vec<Tensor>,
    exp_avg_sq: Vec<Tensor>,
    /// Each parameter's exponential moving average ([`AdamW::averaging_into`]), if kept.
    averages: Option<Vec<Tensor>>,
    step: i64,
    pub betas: (f64, f64),
    pub eps: f64,
    pub weight_decay: f64,
    /// Gradients whose global norm is above this are scaled down to it (the reference
    /// preference codes clip at 1.0); `None`: no clipping, Chi et al.'s setting.
    pub max_grad_norm: Option<f64>,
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
            averages: None,
            params,
            step: 0,
            betas: (0.95, 0.999),
            eps: 1e-8,
            weight_decay: 1e-6,
            max_grad_norm: None,
        }
    }

    /// Also keeps `ema`'s variables, named as the trained ones, the exponential moving average
    /// of the weights after every step, with decay [`ema_decay`] of the steps taken before it.
    /// The average is updated in the weights' own pass over memory: for the `paper` preset's
    /// 102 M weights (both threads of the development machine) the update took 82 to 97 ms
    /// and a separate EMA pass 43 to 49 ms; the two in one pass take 103 to 110 ms.
    pub fn averaging_into(mut self, ema: &VarStore) -> Result<Self> {
        // Every trained weight has its average; the EMA's buffers (a frozen BatchNorm's running
        // statistics) are not trained, so not averaged.
        let ema = ema.variables();
        let averages = self
            .params
            .iter()
            .map(|(name, p)| match ema.get(name) {
                Some(average) if average.size() == p.size() => Ok(average.shallow_clone()),
                Some(average) => bail!(
                    "EMA variable `{name}` has shape {:?}, the weight {:?}",
                    average.size(),
                    p.size()
                ),
                None => bail!("the EMA has no variable `{name}`"),
            })
            .collect::<Result<_>>()?;
        self.averages = Some(averages);
        Ok(self)
    }

    /// Steps taken so far.
    pub fn steps_taken(&self) -> i64 {
        self.step
    }

    /// Back-propagates `loss`, applies one update at learning rate `lr` and moves the average
    /// (if kept) towards the new weights.
    pub fn backward_step(&mut self, loss: &Tensor, lr: f64) {
        // The gradients come back as fresh tensors rather than accumulating into each
        // parameter's `.grad`: that would cost a pass to zero them and one to add into them.
        let params: Vec<&Tensor> = self.params.iter().map(|(_, p)| p).collect();
        let mut grads = Tensor::run_backward(&[loss], &params, false, false);
        if let Some(max) = self.max_grad_norm {
            clip_by_global_norm(&mut grads, max);
        }
        self.step += 1;
        let (b1, b2) = self.betas;
        let bias1 = 1.0 - b1.powi(self.step as i32);
        let bias2 = 1.0 - b2.powi(self.step as i32);
        let update = Update {
            decay: (1.0 - lr * self.weight_decay) as f32,
            beta1: b1 as f32,
            beta2: b2 as f32,
            step_size: (lr / bias1) as f32,
            bias2_sqrt: bias2.sqrt() as f32,
            eps: self.eps as f32,
            average_weight: (1.0 - ema_decay(self.step - 1)) as f32,
        };
        tch::no_grad(|| {
            let mut fused = Vec::new();
            for (index, g) in grads.into_iter().enumerate() {
                let p = &self.params[index].1;
                let tensors = ParamTensors {
                    p: p.shallow_clone(),
                    m: self.exp_avg[index].shallow_clone(),
                    v: self.exp_avg_sq[index].shallow_clone(),
                    average: self.averages.as_ref().map(|a| a[index].shallow_clone()),
                    g,
                };
                // Undefined: the loss does not depend on this parameter; its average still
                // decays towards it.
                if !tensors.g.defined() {
                    if let Some(average) = &tensors.average {
                        let _ = average
                            .shallow_clone()
                            .lerp_(p, update.average_weight as f64);
                    }
                } else if tensors.g.size() == p.size() && tensors.all(is_plain_cpu_f32) {
                    fused.push(tensors);
                } else {
                    update.apply_tensors(tensors);
                }
            }
            update.apply_fused(&fused);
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

/// One AdamW step's coefficients, in the form both update paths use.
#[derive(Debug, Clone, Copy)]
struct Update {
    /// 1 - lr * weight_decay: the decoupled decay of the weights.
    decay: f32,
    beta1: f32,
    beta2: f32,
    /// lr / (1 - beta1^t).
    step_size: f32,
    /// sqrt(1 - beta2^t).
    bias2_sqrt: f32,
    eps: f32,
    /// 1 - EMA decay: how far the average moves towards the new weights.
    average_weight: f32,
}

/// One parameter's tensors for an update: the weights, their gradient, the two moments and
/// the moving average, when the optimiser keeps one.
struct ParamTensors {
    p: Tensor,
    g: Tensor,
    m: Tensor,
    v: Tensor,
    average: Option<Tensor>,
}

impl ParamTensors {
    fn all(&self, test: fn(&Tensor) -> bool) -> bool {
        [&self.p, &self.g, &self.m, &self.v]
            .into_iter()
            .chain(&self.average)
            .all(test)
    }
}

impl Update {
    /// The update as libtorch operations, for parameters the fused loop cannot read (CUDA).
    fn apply_tensors(&self, tensors: ParamTensors) {
        let ParamTensors {
            mut p,
            g,
            mut m,
            mut v,
            average,
        } = tensors;
        let _ = p.g_mul_scalar_(self.decay as f64);
        let _ = m.lerp_(&g, 1.0 - self.beta1 as f64);
        let _ = v.g_mul_scalar_(self.beta2 as f64);
        let _ = v.addcmul_(&(&g * (1.0 - self.beta2 as f64)), &g);
        let denom = v.sqrt() / self.bias2_sqrt as f64 + self.eps as f64;
        let _ = p.addcdiv_(&(&m * -(self.step_size as f64)), &denom);
        if let Some(mut average) = average {
            let _ = average.lerp_(&p, self.average_weight as f64);
        }
    }

    /// The update of each element of one parameter (and its average), reading and writing it
    /// once.
    fn apply_slice(&self, slot: Slot<'_>) {
        let elements = slot.p.iter_mut().zip(slot.g).zip(slot.m).zip(slot.v);
        match slot.average {
            Some(average) => {
                for ((((p, &g), m), v), a) in elements.zip(average) {
                    self.apply_element(p, g, m, v);
                    *a += (*p - *a) * self.average_weight;
                }
            }
            None => {
                for (((p, &g), m), v) in elements {
                    self.apply_element(p, g, m, v);
                }
            }
        }
    }

    #[inline(always)]
    fn apply_element(&self, p: &mut f32, g: f32, m: &mut f32, v: &mut f32) {
        *m += (g - *m) * (1.0 - self.beta1);
        *v = *v * self.beta2 + (1.0 - self.beta2) * g * g;
        let denom = v.sqrt() / self.bias2_sqrt + self.eps;
        *p = *p * self.decay - self.step_size * *m / denom;
    }

    /// The update of contiguous f32 CPU tensors in one pass over memory, split evenly over
    /// libtorch's thread count. The libtorch operations pass over the 100 M weights of the
    /// `paper` preset about ten times and allocate temporaries of their size; this was most of
    /// a training step's optimiser time.
    fn apply_fused(&self, tensors: &[ParamTensors]) {
        let slots = tensors.iter().map(|t| {
            let n = t.p.numel();
            // SAFETY: `is_plain_cpu_f32` checked each tensor is a contiguous f32 CPU tensor of
            // its parameter's size, so its storage holds `n` floats; they are distinct
            // allocations (a parameter, its gradient, two state buffers and the average's
            // variable), the caller holds them alive for the duration, and no libtorch
            // operation runs on them meanwhile.
            unsafe {
                Slot {
                    p: std::slice::from_raw_parts_mut(t.p.data_ptr() as *mut f32, n),
                    g: std::slice::from_raw_parts(t.g.data_ptr() as *const f32, n),
                    m: std::slice::from_raw_parts_mut(t.m.data_ptr() as *mut f32, n),
                    v: std::slice::from_raw_parts_mut(t.v.data_ptr() as *mut f32, n),
                    average: t
                        .average
                        .as_ref()
                        .map(|a| std::slice::from_raw_parts_mut(a.data_ptr() as *mut f32, n)),
                }
            }
        });
        let workers = tch::get_num_threads().max(1) as usize;
        let shares = split_evenly(slots.collect(), workers);
        std::thread::scope(|scope| {
            for share in shares {
                scope.spawn(move || share.into_iter().for_each(|slot| self.apply_slice(slot)));
            }
        });
    }
}

/// The same stretch of a parameter, its gradient, its two moment buffers and its average.
struct Slot<'a> {
    p: &'a mut [f32],
    g: &'a [f32],
    m: &'a mut [f32],
    v: &'a mut [f32],
    average: Option<&'a mut [f32]>,
}

impl<'a> Slot<'a> {
    fn len(&self) -> usize {
        self.p.len()
    }

    fn split_at(self, mid: usize) -> (Slot<'a>, Slot<'a>) {
        let (p0, p1) = self.p.split_at_mut(mid);
        let (g0, g1) = self.g.split_at(mid);
        let (m0, m1) = self.m.split_at_mut(mid);
        let (v0, v1) = self.v.split_at_mut(mid);
        let (a0, a1) = self.average.map(|a| a.split_at_mut(mid)).unzip();
        (
            Slot {
                p: p0,
                g: g0,
                m: m0,
                v: v0,
                average: a0,
            },
            Slot {
                p: p1,
                g: g1,
                m: m1,
                v: v1,
                average: a1,
            },
        )
    }
}

/// Splits slots into `workers` shares of (nearly) equal element counts, cutting slots where a
/// share fills up.
fn split_evenly(slots: Vec<Slot<'_>>, workers: usize) -> Vec<Vec<Slot<'_>>> {
    let total: usize = slots.iter().map(Slot::len).sum();
    let share = total.div_ceil(workers).max(1);
    let mut shares: Vec<Vec<Slot<'_>>> = Vec::new();
    let mut room = 0;
    for mut slot in slots {
        while !slot.p.is_empty() {
            if room == 0 {
                shares.push(Vec::new());
                room = share;
            }
            let take = room.min(slot.len());
            let (head, tail) = slot.split_at(take);
            room -= head.len();
            shares.last_mut().expect("a share was opened").push(head);
            slot = tail;
        }
    }
    shares
}

fn is_plain_cpu_f32(t: &Tensor) -> bool {
    t.device() == tch::Device::Cpu && t.kind() == tch::Kind::Float && t.is_contiguous()
}

/// Linear warm-up then cosine decay to zero over `total` steps (diffusers' `cosine` schedule).
pub fn learning_rate(base: f64, step: usize, warmup: usize, total: usize) -> f64 {
    if step < warmup {
        return base * (step + 1) as f64 / warmup as f64;
    }
    let progress = (step - warmup) as f64 / (total.saturating_sub(warmup)).max(1) as f64;
    base * 0.5 * (1.0 + (std::f64::consts::PI * progress.min(1.0)).cos())
}

/// Chi et al.'s EMA decay after `step` optimiser steps: 1 - (1 + step)^-0.75, clamped to
/// [0, 0.9999].
pub fn ema_decay(step: i64) -> f64 {
    (1.0 - (1.0 + step as f64).powf(-0.75)).clamp(0.0, 0.9999)
}

/// Scales `grads` (undefined ones are skipped) so that their global L2 norm is at most `max`;
/// returns the norm they had.
pub fn clip_by_global_norm(grads: &mut [Tensor], max: f64) -> f64 {
    tch::no_grad(|| {
        let squares: f64 = (grads.iter())
            .filter(|g| g.defined())
            .map(|g| g.square().sum(Kind::Double).double_value(&[]))
            .sum();
        let norm = squares.sqrt();
        if norm > max {
            let scale = max / (norm + 1e-6);
            for g in grads.iter_mut().filter(|g| g.defined()) {
                let _ = g.g_mul_scalar_(scale);
            }
        }
        norm
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind, nn};

    #[test]
    fn gradients_above_the_norm_are_scaled_to_it_and_others_kept() {
        let mut grads = vec![Tensor::from_slice(&[3.0f32]), Tensor::from_slice(&[4.0f32])];
        assert!((clip_by_global_norm(&mut grads, 1.0) - 5.0).abs() < 1e-9);
        let clipped: Vec<f32> = grads.iter().map(|g| g.double_value(&[0]) as f32).collect();
        assert!(
            (clipped[0] - 0.6).abs() < 1e-5 && (clipped[1] - 0.8).abs() < 1e-5,
            "{clipped:?}"
        );
        clip_by_global_norm(&mut grads, 10.0);
        let kept: Vec<f32> = grads.iter().map(|g| g.double_value(&[0]) as f32).collect();
        assert_eq!(kept, clipped, "under the norm nothing changes");
    }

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
    fn ema_decay_follows_the_power_schedule() {
        assert_eq!(ema_decay(0), 0.0);
        assert!((ema_decay(15) - (1.0 - 16f64.powf(-0.75))).abs() < 1e-12);
        assert_eq!(ema_decay(10_000_000), 0.9999);
    }

    #[test]
    fn each_step_moves_the_average_towards_the_new_weights() {
        let weights = nn::VarStore::new(Device::Cpu);
        let ema = nn::VarStore::new(Device::Cpu);
        let w = weights.root().var("w", &[1000], nn::Init::Const(1.0));
        // A weight the loss does not use still has its average follow it.
        let _unused = weights.root().var("unused", &[1], nn::Init::Const(3.0));
        let average = ema.root().var("w", &[1000], nn::Init::Const(0.0));
        let unused_average = ema.root().var("unused", &[1], nn::Init::Const(0.0));
        let mut opt = AdamW::new(&weights).averaging_into(&ema).unwrap();
        let mut expected = 0.0;
        for step in 0..3 {
            opt.backward_step(&w.square().sum(Kind::Float), 0.1);
            let now = f64::try_from(w.get(0)).unwrap();
            expected += (now - expected) * (1.0 - ema_decay(step));
            let got: Vec<f32> = Vec::try_from(&average).unwrap();
            assert!(
                got.iter().all(|&a| (a as f64 - expected).abs() < 1e-6),
                "step {step}: {} against {expected}",
                got[0]
            );
        }
        // The first step copies the weights (decay 0); later ones keep them there.
        assert!((f64::try_from(&unused_average).unwrap() - 3.0).abs() < 1e-6);

        let other = nn::VarStore::new(Device::Cpu);
        let _ = other.root().var("w", &[3], nn::Init::Const(0.0));
        let _ = other.root().var("unused", &[1], nn::Init::Const(0.0));
        let error = AdamW::new(&weights)
            .averaging_into(&other)
            .unwrap_err()
            .to_string();
        assert!(error.contains("`w` has shape [3]"), "{error}");
    }

    #[test]
    fn the_schedule_warms_up_then_decays_to_zero() {
        assert!((learning_rate(1.0, 0, 10, 100) - 0.1).abs() < 1e-12);
        assert!((learning_rate(1.0, 10, 10, 100) - 1.0).abs() < 1e-12);
        assert!(learning_rate(1.0, 100, 10, 100).abs() < 1e-12);
    }

    #[test]
    fn the_fused_update_matches_the_libtorch_operations() {
        tch::manual_seed(4);
        let update = Update {
            decay: 1.0 - 1e-3 * 0.1,
            beta1: 0.95,
            beta2: 0.999,
            step_size: 1e-3 / (1.0 - 0.95f32.powi(3)),
            bias2_sqrt: (1.0 - 0.999f32.powi(3)).sqrt(),
            eps: 1e-8,
            average_weight: 0.3,
        };
        let options = (Kind::Float, Device::Cpu);
        // Parameters of odd sizes, so shares cut through them, with and without an average.
        let shapes: [(&[i64], bool); 3] = [(&[1001, 37], true), (&[13], true), (&[301], false)];
        let mut fused = Vec::new();
        let mut reference = Vec::new();
        for (shape, averaged) in shapes {
            let tensors = ParamTensors {
                p: Tensor::randn(shape, options),
                g: Tensor::randn(shape, options),
                m: Tensor::randn(shape, options) * 0.1,
                v: Tensor::rand(shape, options) * 0.01,
                average: averaged.then(|| Tensor::randn(shape, options)),
            };
            reference.push(ParamTensors {
                p: tensors.p.copy(),
                g: tensors.g.shallow_clone(),
                m: tensors.m.copy(),
                v: tensors.v.copy(),
                average: tensors.average.as_ref().map(Tensor::copy),
            });
            fused.push(tensors);
        }
        update.apply_fused(&fused);
        for (f, r) in fused.iter().zip(reference) {
            let expected_tensors = [&r.p, &r.m, &r.v]
                .map(Tensor::shallow_clone)
                .into_iter()
                .chain(r.average.as_ref().map(Tensor::shallow_clone))
                .collect::<Vec<_>>();
            update.apply_tensors(r);
            let got_tensors = [&f.p, &f.m, &f.v].into_iter().chain(&f.average);
            for (got, expected) in got_tensors.zip(&expected_tensors) {
                let diff = f64::try_from((got - expected).abs().max()).unwrap();
                let scale = f64::try_from(expected.abs().max()).unwrap();
                assert!(diff <= 1e-6 * scale.max(1.0), "{diff} at scale {scale}");
            }
        }
    }

    #[test]
    fn work_splits_into_equal_shares_in_order() {
        let mut buffers: Vec<Vec<Vec<f32>>> = [7usize, 2, 12]
            .iter()
            .map(|&n| (0..3).map(|_| vec![0.0; n]).collect())
            .collect();
        let gradient: Vec<Vec<f32>> = [7usize, 2, 12]
            .iter()
            .map(|&n| (0..n).map(|i| i as f32).collect())
            .collect();
        let slots = buffers
            .iter_mut()
            .zip(&gradient)
            .map(|(b, g)| {
                let [p, m, v] = b.as_mut_slice() else {
                    unreachable!()
                };
                Slot {
                    p,
                    g,
                    m,
                    v,
                    average: None,
                }
            })
            .collect();
        let shares = split_evenly(slots, 3);
        let lengths: Vec<Vec<usize>> = shares
            .iter()
            .map(|s| s.iter().map(Slot::len).collect())
            .collect();
        assert_eq!(lengths, vec![vec![7], vec![2, 5], vec![7]]);
        // The cut keeps each stretch of the gradient with its own parameter elements.
        assert_eq!(shares[2][0].g[0], 5.0);
    }
}
