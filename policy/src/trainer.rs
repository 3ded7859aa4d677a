//! One optimisation step of any method: noise the action sequences, run the policy (and the
//! frozen reference for preference losses) on the same crops, noise and timesteps, take the
//! loss, update the weights and their EMA. Steps compute in f32 or, with f32 weights, in
//! bfloat16 (mixed precision); the losses always take f32 predictions.
//!
//! Distillation runs the frozen teacher's DDIM sampler from a batch's noise instead and trains
//! the student to reach the teacher's chunk from the teacher's own path in one network
//! evaluation per student timestep ([`Trainer::distillation_loss`]).

use anyhow::{Result, bail};
use tch::{Device, Kind, Tensor};

use crate::config::Prediction;
use crate::diffusion_policy::DiffusionPolicy;
use crate::loss::{self, LossOutput, Method, PreferenceTerms};
use crate::model::{
    DiffusionModel, Network, ObservationBatch, Precision, PreparedObservation, timesteps_per_sample,
};
use crate::optim::AdamW;

/// A training batch: observation windows, normalised action sequences and, for preference
/// methods, labels.
#[derive(Debug)]
pub struct TrainBatch {
    pub observations: ObservationBatch,
    /// (B, H, Da), normalised.
    pub actions: Tensor,
    /// (B,) +1 winner / -1 loser. Paired methods expect winners first, winner k paired with
    /// loser k.
    pub labels: Option<Tensor>,
}

impl TrainBatch {
    /// The batch moved to `device`.
    pub fn to_device(&self, device: Device) -> TrainBatch {
        TrainBatch {
            observations: self.observations.to_device(device),
            actions: self.actions.to_device(device),
            labels: self.labels.as_ref().map(|l| l.to_device(device)),
        }
    }
}

/// Timesteps (B,) and noise (B, H, Da) for a batch. Paired methods give loser k the winner k's
/// timestep and noise; the others draw each sample's own.
pub fn draw_noise(method: Method, actions: &Tensor, train_steps: usize) -> (Tensor, Tensor) {
    let b = actions.size()[0];
    let device = actions.device();
    if method.is_paired() {
        let half = b / 2;
        let t = Tensor::randint(train_steps as i64, [half], (Kind::Int64, device));
        let eps = actions.narrow(0, 0, half).randn_like();
        (t.repeat([2]), eps.repeat([2, 1, 1]))
    } else {
        let t = Tensor::randint(train_steps as i64, [b], (Kind::Int64, device));
        (t, actions.randn_like())
    }
}

/// Statistics of one step, for the progress bar and logs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepStats {
    pub loss: f64,
    pub reward_margin: f64,
    pub implicit_accuracy: f64,
}

/// The policy being trained, its optimiser (which also keeps the EMA), and the frozen reference
/// (a student's teacher, for distillation).
#[derive(Debug)]
pub struct Trainer {
    pub policy: DiffusionPolicy,
    pub reference: Option<Network>,
    pub optimizer: AdamW,
    pub method: Method,
    pub beta: f64,
    pub tau: f64,
    /// Weight of a DDPM term on the batch's winners added to a preference loss; 0 (the paper's
    /// losses alone) by default. A preference loss only asks the policy to beat the reference on
    /// winners by less than it loses to it on losers, which getting worse on both satisfies; the
    /// term keeps the winners' own denoising error down.
    pub ddpm_weight: f64,
    /// The number format of a training step's activations ([`Trainer::set_precision`]).
    precision: Precision,
}

impl Trainer {
    /// A trainer for `method`. Preference methods need the frozen reference, which the policy
    /// is expected to have been initialised from; distillation needs the teacher, and a policy
    /// configured as its student (`diffusion.distilled_steps`).
    pub fn new(
        policy: DiffusionPolicy,
        reference: Option<Network>,
        method: Method,
    ) -> Result<Self> {
        if method.is_preference() && reference.is_none() {
            bail!("{method} needs a frozen reference policy to stay near");
        }
        if method == Method::Distill {
            if reference.is_none() {
                bail!("distillation needs the teacher to learn from");
            }
            if policy.config.diffusion.distilled_steps.is_none() {
                bail!("distillation trains a student: set diffusion.distilled_steps");
            }
            if policy.config.diffusion.prediction != Prediction::Sample {
                bail!("a student predicts the clean chunk (diffusion.prediction `sample`)");
            }
        } else if policy.config.diffusion.distilled_steps.is_some() {
            bail!("{method} would unlearn a distilled student's few-step sampler");
        }
        if policy.inference_precision() != Precision::F32 {
            bail!(
                "training needs f32 weights; this policy's were cast to {} for inference \
                 (load the checkpoint again)",
                policy.inference_precision()
            );
        }
        let reference = reference.map(|mut r| {
            r.vs.freeze();
            r
        });
        let optimizer = AdamW::new(&policy.network.vs).averaging_into(&policy.ema.vs)?;
        Ok(Trainer {
            policy,
            reference,
            optimizer,
            method,
            beta: method.default_beta(),
            tau: loss::TAU,
            ddpm_weight: 0.0,
            precision: Precision::F32,
        })
    }

    /// Trains in `precision`: f32, or bf16 activations over the f32 weights, whose products
    /// then use the CPU's bf16 matrix units (the `paper` preset's DDPM steps ran 1.14 to 1.47
    /// times as fast as f32 in eight bench runs on the 2-core development machine, almost all
    /// of it in the camera encoders). Held-out evaluation stays f32. int8 is an inference
    /// format only.
    pub fn set_precision(&mut self, precision: Precision) -> Result<()> {
        if precision == Precision::Int8 {
            bail!("int8 is an inference format; train in f32 or bf16");
        }
        self.precision = precision;
        Ok(())
    }

    /// One optimiser step at learning rate `lr`.
    pub fn step(&mut self, batch: &TrainBatch, lr: f64) -> Result<StepStats> {
        let (t, eps) = draw_noise(
            self.method,
            &batch.actions,
            self.policy.schedule.train_steps(),
        );
        let output = self.loss(&self.policy.network.model, batch, &t, &eps, true)?;
        self.optimizer.backward_step(&output.loss, lr);
        Ok(StepStats {
            loss: f64::try_from(&output.loss)?,
            reward_margin: output.reward_margin,
            implicit_accuracy: output.implicit_accuracy,
        })
    }

    /// The loss of `model` (the trained weights or their EMA) on a batch with given noise, as a
    /// training step takes it (`train`: random crops, the trainer's precision) or as held-out
    /// evaluation does (centre crops, f32).
    pub fn loss(
        &self,
        model: &DiffusionModel,
        batch: &TrainBatch,
        t: &Tensor,
        eps: &Tensor,
        train: bool,
    ) -> Result<LossOutput> {
        let kind = if train {
            self.precision.kind()
        } else {
            Kind::Float
        };
        let prepared = model.encoder.prepare(&batch.observations, train);
        if self.method == Method::Distill {
            return Ok(self.distillation_loss(model, &prepared, eps, kind));
        }
        let prepared = prepared.to_kind(kind);
        let noisy = self
            .policy
            .schedule
            .add_noise(&batch.actions, eps, t)
            .to_kind(kind);
        let prediction = predict(model, &prepared, &noisy, t);
        if !self.method.is_preference() {
            return Ok(LossOutput {
                loss: loss::ddpm_loss(&prediction, eps),
                reward_margin: 0.0,
                implicit_accuracy: 0.0,
            });
        }
        let Some(labels) = &batch.labels else {
            bail!("{} batches need win/lose labels", self.method);
        };
        let reference = &self.reference.as_ref().expect("checked in new").model;
        let (r, embeddings) = tch::no_grad(|| {
            let cond = reference.encoder.encode(&prepared);
            let pred = reference
                .unet
                .forward(&noisy, t, &cond)
                .to_kind(Kind::Float);
            (loss::per_sample_mse(&pred, eps), cond.to_kind(Kind::Float))
        });
        let terms = PreferenceTerms {
            m: loss::per_sample_mse(&prediction, eps),
            r,
            q: labels.shallow_clone(),
            embeddings: self.method.uses_similarity().then_some(embeddings),
        };
        let output = loss::preference_loss(self.method, self.beta, self.tau, &terms);
        if self.ddpm_weight == 0.0 {
            return Ok(output);
        }
        Ok(LossOutput {
            loss: output.loss + winners_ddpm_loss(&terms) * self.ddpm_weight,
            ..output
        })
    }

    /// Distillation, with `noise` (B, H, Da) the batch's starting noise: the teacher samples
    /// its DDIM path from it (f32, as it runs deployed); at each student timestep the student
    /// sees the teacher's sample there and predicts the chunk the teacher ended at. The loss is
    /// the squared error of that (unclipped) prediction, mean over timesteps, samples and
    /// elements. Learning the end of the teacher's own path, rather than a bootstrapped target
    /// as consistency distillation does, costs the teacher's whole sampler per step, but needs
    /// no target network and copies the chunks the teacher deploys.
    fn distillation_loss(
        &self,
        model: &DiffusionModel,
        prepared: &PreparedObservation,
        noise: &Tensor,
        kind: Kind,
    ) -> LossOutput {
        let teacher = &self.reference.as_ref().expect("checked in new").model;
        let (schedule, diffusion) = (&self.policy.schedule, &self.policy.config.diffusion);
        let teacher_sampler = diffusion.teacher();
        let teacher_timesteps = teacher_sampler.sampling_timesteps();
        let mut path = tch::no_grad(|| {
            let cond = teacher.encoder.encode(prepared);
            teacher.trajectory(&cond, noise.shallow_clone(), schedule, &teacher_sampler)
        });
        let chunk = path.pop().expect("a trajectory ends in its chunk");
        let student_timesteps = diffusion.sampling_timesteps();
        let points: Vec<Tensor> = student_timesteps
            .iter()
            .map(|t| {
                let index = teacher_timesteps.iter().position(|s| s == t);
                path[index.expect("a student's timesteps are its teacher's")].shallow_clone()
            })
            .collect();
        let (b, k) = (noise.size()[0], student_timesteps.len() as i64);
        let t = timesteps_per_sample(&student_timesteps, b, noise.device());
        let x = Tensor::cat(&points, 0);
        let cond = model.encoder.encode(&prepared.to_kind(kind)).repeat([k, 1]);
        let predicted = model
            .unet
            .forward(&x.to_kind(kind), &t, &cond)
            .to_kind(Kind::Float);
        LossOutput {
            loss: (predicted - chunk.repeat([k, 1, 1]))
                .square()
                .mean(Kind::Float),
            reward_margin: 0.0,
            implicit_accuracy: 0.0,
        }
    }

    /// Implicit rewards r - m (B,) of `model` against the reference on a batch with given noise,
    /// without gradient and with centre crops.
    pub fn implicit_rewards(
        &self,
        model: &DiffusionModel,
        batch: &TrainBatch,
        t: &Tensor,
        eps: &Tensor,
    ) -> Result<Tensor> {
        let Some(reference) = &self.reference else {
            bail!("implicit rewards need a reference policy");
        };
        Ok(tch::no_grad(|| {
            let prepared = model.encoder.prepare(&batch.observations, false);
            let noisy = self.policy.schedule.add_noise(&batch.actions, eps, t);
            let m = loss::per_sample_mse(&predict(model, &prepared, &noisy, t), eps);
            let r = loss::per_sample_mse(&predict(&reference.model, &prepared, &noisy, t), eps);
            r - m
        }))
    }
}

/// The DDPM loss of a preference batch's winners: the mean of their denoising errors.
fn winners_ddpm_loss(terms: &PreferenceTerms) -> Tensor {
    let winners = terms.q.gt(0.0).to_kind(Kind::Float);
    (&terms.m * &winners).sum(Kind::Float) / winners.sum(Kind::Float).clamp_min(1.0)
}

/// The predicted noise, in f32 whatever the format of the observations and noisy actions.
fn predict(
    model: &DiffusionModel,
    prepared: &PreparedObservation,
    noisy: &Tensor,
    t: &Tensor,
) -> Tensor {
    let cond = model.encoder.encode(prepared);
    model.unet.forward(noisy, t, &cond).to_kind(Kind::Float)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::diffusion_policy::tests::{tiny_config, tiny_policy};

    /// Four winners then four losers with distinct states, images and actions.
    fn fixed_batch() -> TrainBatch {
        let config = tiny_config();
        let (b, to, ds) = (8, config.n_obs_steps as i64, config.state_dim() as i64);
        let sign = Tensor::cat(
            &[
                Tensor::ones([4], (Kind::Float, Device::Cpu)),
                -Tensor::ones([4], (Kind::Float, Device::Cpu)),
            ],
            0,
        );
        let state = sign.view([b, 1, 1]).expand([b, to, ds], false) * 0.5;
        let images = (Tensor::arange(b, (Kind::Int64, Device::Cpu)) * 30)
            .view([b, 1, 1, 1, 1, 1])
            .expand([b, to, 1, 3, 16, 16], false)
            .to_kind(Kind::Uint8);
        let actions = sign
            .view([b, 1, 1])
            .expand([b, config.horizon as i64, 10], false)
            * 0.6;
        TrainBatch {
            observations: ObservationBatch {
                state,
                images: Some(images),
            },
            actions,
            labels: Some(sign),
        }
    }

    fn trainer(method: Method) -> Trainer {
        tch::manual_seed(7);
        let policy = tiny_policy();
        let reference = Network::copy_of(&policy.config, &policy.network).unwrap();
        Trainer::new(policy, Some(reference), method).unwrap()
    }

    #[test]
    fn one_step_of_each_preference_loss_raises_winner_rewards_and_lowers_loser_rewards() {
        let batch = fixed_batch();
        let methods = [
            Method::Dpo,
            Method::Rpo,
            Method::Kto,
            Method::Rko,
            Method::RkoNoRw,
        ];
        for (method, precision) in methods
            .into_iter()
            .flat_map(|m| [(m, Precision::F32), (m, Precision::Bf16)])
        {
            let mut trainer = trainer(method);
            trainer.set_precision(precision).unwrap();
            tch::manual_seed(11);
            let (t, eps) = draw_noise(method, &batch.actions, 100);
            let before = trainer
                .implicit_rewards(&trainer.policy.network.model, &batch, &t, &eps)
                .unwrap();
            assert!(
                f64::try_from(before.abs().max()).unwrap() < 1e-6,
                "policy starts equal to the reference"
            );
            // The step uses the same fixed noise as the measurement, and the images are
            // uniform, so its random crops equal the measurement's centre crops.
            let output = trainer
                .loss(&trainer.policy.network.model, &batch, &t, &eps, true)
                .unwrap();
            assert_eq!(
                output.implicit_accuracy, 0.0,
                "{method} in {precision}: accuracy reads 0 at initialisation"
            );
            trainer.optimizer.backward_step(&output.loss, 1e-3);
            let after = trainer
                .implicit_rewards(&trainer.policy.network.model, &batch, &t, &eps)
                .unwrap();
            let winners = f64::try_from(after.narrow(0, 0, 4).mean(Kind::Float)).unwrap();
            let losers = f64::try_from(after.narrow(0, 4, 4).mean(Kind::Float)).unwrap();
            assert!(
                winners > 0.0,
                "{method} in {precision}: winner reward {winners}"
            );
            assert!(
                losers < 0.0,
                "{method} in {precision}: loser reward {losers}"
            );
        }
    }

    #[test]
    fn a_ddpm_weight_adds_the_winners_denoising_error_to_the_preference_loss() {
        let batch = fixed_batch();
        let mut trainer = trainer(Method::Rko);
        tch::manual_seed(3);
        let (t, eps) = draw_noise(Method::Rko, &batch.actions, 100);
        let model = &trainer.policy.network.model;
        let plain =
            f64::try_from(trainer.loss(model, &batch, &t, &eps, false).unwrap().loss).unwrap();
        // The winners' (the batch's first four samples') mean denoising error, as DDPM has it.
        let noisy = trainer.policy.schedule.add_noise(&batch.actions, &eps, &t);
        let prepared = model.encoder.prepare(&batch.observations, false);
        let m = loss::per_sample_mse(&predict(model, &prepared, &noisy, &t), &eps);
        let winners = f64::try_from(m.narrow(0, 0, 4).mean(Kind::Float)).unwrap();
        trainer.ddpm_weight = 0.5;
        let model = &trainer.policy.network.model;
        let guarded =
            f64::try_from(trainer.loss(model, &batch, &t, &eps, false).unwrap().loss).unwrap();
        assert!(
            (guarded - plain - 0.5 * winners).abs() < 1e-5,
            "{guarded} = {plain} + 0.5 x {winners}"
        );
    }

    #[test]
    fn ddpm_steps_lower_the_loss_on_a_fixed_batch_and_move_the_ema() {
        for precision in [Precision::F32, Precision::Bf16] {
            ddpm_steps_lower_the_loss_in(precision);
        }
    }

    fn ddpm_steps_lower_the_loss_in(precision: Precision) {
        let mut trainer = {
            tch::manual_seed(5);
            Trainer::new(tiny_policy(), None, Method::Ddpm).unwrap()
        };
        trainer.set_precision(precision).unwrap();
        let batch = fixed_batch();
        tch::manual_seed(2);
        let (t, eps) = draw_noise(Method::Ddpm, &batch.actions, 100);
        let measure = |trainer: &Trainer| {
            f64::try_from(
                trainer
                    .loss(&trainer.policy.network.model, &batch, &t, &eps, false)
                    .unwrap()
                    .loss,
            )
            .unwrap()
        };
        let before = measure(&trainer);
        for _ in 0..20 {
            // A training step's loss (the trainer's precision); the measurement is f32.
            let output = trainer
                .loss(&trainer.policy.network.model, &batch, &t, &eps, true)
                .unwrap();
            trainer.optimizer.backward_step(&output.loss, 1e-3);
        }
        let after = measure(&trainer);
        assert!(
            after < 0.7 * before,
            "{precision}: loss {before} -> {after}"
        );
        let ema_loss = f64::try_from(
            trainer
                .loss(&trainer.policy.ema.model, &batch, &t, &eps, false)
                .unwrap()
                .loss,
        )
        .unwrap();
        assert!(
            ema_loss < before,
            "{precision}: EMA follows the weights: {ema_loss} vs {before}"
        );
    }

    /// A teacher of random weights, and its student of `steps` initialised from it.
    fn distillation_trainer(steps: usize) -> Trainer {
        tch::manual_seed(13);
        let teacher = tiny_policy();
        let mut config = teacher.config.clone();
        config.diffusion = config.diffusion.student(steps);
        let mut student =
            DiffusionPolicy::new(config, teacher.normalizers.clone(), Device::Cpu).unwrap();
        student.network.vs.copy(&teacher.ema.vs).unwrap();
        student.ema.vs.copy(&teacher.ema.vs).unwrap();
        let frozen = Network::copy_of(&teacher.config, &teacher.ema).unwrap();
        Trainer::new(student, Some(frozen), Method::Distill).unwrap()
    }

    /// The distillation loss of `trainer`'s trained weights on `batch` from `noise`.
    fn distillation_loss(trainer: &Trainer, batch: &TrainBatch, noise: &Tensor) -> f64 {
        let t = Tensor::zeros([noise.size()[0]], (Kind::Int64, Device::Cpu));
        let model = &trainer.policy.network.model;
        let output = tch::no_grad(|| trainer.loss(model, batch, &t, noise, false)).unwrap();
        f64::try_from(output.loss).unwrap()
    }

    #[test]
    fn a_students_loss_is_its_chunks_error_against_the_end_of_the_teachers_path() {
        let trainer = distillation_trainer(2);
        let batch = fixed_batch();
        let noise = batch.actions.randn_like();
        let schedule = &trainer.policy.schedule;
        let teacher = &trainer.reference.as_ref().unwrap().model;
        let expected = tch::no_grad(|| {
            let cond = teacher
                .encoder
                .encode(&teacher.encoder.prepare(&batch.observations, false));
            let sampler = trainer.policy.config.diffusion.teacher();
            let path = teacher.trajectory(&cond, noise.shallow_clone(), schedule, &sampler);
            let chunk = &path[10];
            // The student starts with its teacher's weights: at each of its timesteps (90 and
            // 40, points 0 and 5 of the teacher's path) its output is read as the chunk.
            let errors: Vec<f64> = [(90, 0), (40, 5)]
                .into_iter()
                .map(|(t, point)| {
                    let t = Tensor::from_slice(&[t as i64]).repeat([8]);
                    let output = teacher.unet.forward(&path[point], &t, &cond);
                    f64::try_from((output - chunk).square().mean(Kind::Float)).unwrap()
                })
                .collect();
            (errors[0] + errors[1]) / 2.0
        });
        let loss = distillation_loss(&trainer, &batch, &noise);
        assert!(
            (loss - expected).abs() < 1e-4 * expected,
            "{loss} vs {expected}"
        );
    }

    #[test]
    fn distillation_steps_bring_a_students_chunk_towards_the_teachers() {
        let mut trainer = distillation_trainer(1);
        let batch = fixed_batch();
        let noise = batch.actions.randn_like();
        let before = distillation_loss(&trainer, &batch, &noise);
        let t = Tensor::zeros([8], (Kind::Int64, Device::Cpu));
        for _ in 0..100 {
            let model = &trainer.policy.network.model;
            let output = trainer.loss(model, &batch, &t, &noise, true).unwrap();
            trainer.optimizer.backward_step(&output.loss, 1e-3);
        }
        let after = distillation_loss(&trainer, &batch, &noise);
        assert!(after < 0.5 * before, "loss {before} -> {after}");
    }

    #[test]
    fn distillation_refuses_to_run_without_a_teacher_or_a_student() {
        let error = Trainer::new(tiny_policy(), None, Method::Distill)
            .unwrap_err()
            .to_string();
        assert!(error.contains("teacher"), "{error}");
        let teacher = tiny_policy();
        let frozen = Network::copy_of(&teacher.config, &teacher.ema).unwrap();
        let error = Trainer::new(teacher, Some(frozen), Method::Distill)
            .unwrap_err()
            .to_string();
        assert!(error.contains("distilled_steps"), "{error}");
    }

    #[test]
    fn preference_methods_refuse_to_run_without_a_reference_or_labels() {
        let error = Trainer::new(tiny_policy(), None, Method::Rko)
            .unwrap_err()
            .to_string();
        assert!(error.contains("reference"), "{error}");
        let mut inference_only = tiny_policy();
        inference_only.prepare_for_inference(Precision::Bf16);
        let error = Trainer::new(inference_only, None, Method::Ddpm)
            .unwrap_err()
            .to_string();
        assert!(error.contains("bf16"), "{error}");
        let error = trainer(Method::Ddpm)
            .set_precision(Precision::Int8)
            .unwrap_err()
            .to_string();
        assert!(error.contains("inference format"), "{error}");
        let mut trainer = trainer(Method::Kto);
        let mut batch = fixed_batch();
        batch.labels = None;
        let error = trainer.step(&batch, 1e-3).unwrap_err().to_string();
        assert!(error.contains("labels"), "{error}");
    }

    #[test]
    fn paired_methods_share_noise_between_winner_and_loser() {
        let actions = Tensor::zeros([6, 8, 10], (Kind::Float, Device::Cpu));
        let (t, eps) = draw_noise(Method::Dpo, &actions, 100);
        assert!(t.narrow(0, 0, 3).equal(&t.narrow(0, 3, 3)));
        assert!(eps.narrow(0, 0, 3).equal(&eps.narrow(0, 3, 3)));
        let (_, eps) = draw_noise(Method::Kto, &actions, 100);
        assert!(!eps.narrow(0, 0, 3).equal(&eps.narrow(0, 3, 3)));
    }
}
