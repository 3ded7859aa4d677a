//! The training losses, exactly per `shared/reference/preference-losses.md`: DDPM (MSE),
//! Diffusion-DPO, -RPO, -KTO, RKO and RKO-noRW; and distillation into a few-step student.
//!
//! Notation per sample b: m_b is the trained policy's denoising error (mean over H x Da of
//! (eps - eps_theta)^2), r_b the frozen reference's on the same noisy input, and the implicit
//! reward is r_b - m_b (positive when the policy denoises the sample better than the reference).

use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

/// Paper default beta for Diffusion-DPO.
pub const BETA_DPO: f64 = 10.0;
/// Paper default beta for Diffusion-RPO.
pub const BETA_RPO: f64 = 20.0;
/// Paper default beta for Diffusion-KTO.
pub const BETA_KTO: f64 = 12.0;
/// Paper default beta for RKO (and RKO-noRW).
pub const BETA_RKO: f64 = 12.0;
/// Paper default similarity temperature for RPO and RKO.
pub const TAU: f64 = 0.15;
/// Paper learning rate for every model.
pub const LEARNING_RATE: f64 = 3e-5;
/// Distillation's learning rate: a student's output changes meaning from its teacher's noise
/// to the chunk, and at 5e-4 a trousers student's held-out distance from its teacher fell to
/// 0.044 in 400 steps, against 0.063 at 1e-4.
pub const DISTILL_LEARNING_RATE: f64 = 5e-4;
/// Paper batch size.
pub const BATCH_SIZE: usize = 64;

/// A training objective.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    Ddpm,
    Dpo,
    Rpo,
    Kto,
    Rko,
    RkoNoRw,
    /// A student of a few network evaluations learns its teacher's DDIM chunks
    /// (`crate::trainer`'s distillation loss); `crease distill` runs it, not `--method`.
    Distill,
}

impl Method {
    /// Every method `crease train` and the Retrain tab offer, in the order of the paper.
    pub const ALL: [Method; 6] = [
        Method::Ddpm,
        Method::Dpo,
        Method::Rpo,
        Method::Kto,
        Method::Rko,
        Method::RkoNoRw,
    ];

    /// The command-line name (`ddpm`, `dpo`, `rpo`, `kto`, `rko`, `rko-norw`).
    pub fn name(self) -> &'static str {
        match self {
            Method::Ddpm => "ddpm",
            Method::Dpo => "dpo",
            Method::Rpo => "rpo",
            Method::Kto => "kto",
            Method::Rko => "rko",
            Method::RkoNoRw => "rko-norw",
            Method::Distill => "distill",
        }
    }

    /// Parses a command-line name.
    pub fn parse(name: &str) -> Result<Method, crate::config::ConfigError> {
        Method::ALL
            .into_iter()
            .find(|m| m.name() == name)
            .ok_or_else(|| crate::config::ConfigError::UnknownName {
                what: "method",
                name: name.into(),
                known: Method::ALL.iter().map(|m| m.name()).collect(),
            })
    }

    /// The paper's beta (0 for DDPM and distillation, which have none).
    pub fn default_beta(self) -> f64 {
        match self {
            Method::Ddpm | Method::Distill => 0.0,
            Method::Dpo => BETA_DPO,
            Method::Rpo => BETA_RPO,
            Method::Kto => BETA_KTO,
            Method::Rko | Method::RkoNoRw => BETA_RKO,
        }
    }

    /// Whether the method is a preference loss (needs a frozen reference and win/lose data).
    pub fn is_preference(self) -> bool {
        !matches!(self, Method::Ddpm | Method::Distill)
    }

    /// Whether training runs a frozen second network beside the policy: a preference method's
    /// reference, or the teacher a student distils.
    pub fn needs_frozen_network(self) -> bool {
        self.is_preference() || self == Method::Distill
    }

    /// Whether batches hold winner-loser pairs sharing t and eps (DPO, RPO) rather than
    /// independently noised labelled samples (KTO, RKO).
    pub fn is_paired(self) -> bool {
        matches!(self, Method::Dpo | Method::Rpo)
    }

    /// Whether the loss needs observation embeddings for similarity weights.
    pub fn uses_similarity(self) -> bool {
        matches!(self, Method::Rpo | Method::Rko)
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// m_b: per-sample mean squared error over all but the batch dimension.
pub fn per_sample_mse(prediction: &Tensor, target: &Tensor) -> Tensor {
    (prediction - target)
        .square()
        .flatten(1, -1)
        .mean_dim(1, false, Kind::Float)
}

/// DDPM: MSE between predicted and true noise.
pub fn ddpm_loss(prediction: &Tensor, noise: &Tensor) -> Tensor {
    (prediction - noise).square().mean(Kind::Float)
}

/// Diffusion-DPO over pairs (winner k with loser k):
/// -log_sigmoid(-0.5 beta ((m_w - m_l) - (r_w - r_l))), mean over pairs.
pub fn dpo_loss(m_w: &Tensor, m_l: &Tensor, r_w: &Tensor, r_l: &Tensor, beta: f64) -> Tensor {
    (-dpo_inside(m_w, m_l, r_w, r_l, beta).log_sigmoid()).mean(Kind::Float)
}

fn dpo_inside(m_w: &Tensor, m_l: &Tensor, r_w: &Tensor, r_l: &Tensor, beta: f64) -> Tensor {
    ((m_w - m_l) - (r_w - r_l)) * (-0.5 * beta)
}

/// omega_ij = softmax over j of -(1 - cos(f_i^w, f_j^l)) / tau, for (Nw, F) winner and (Nl, F)
/// loser embeddings; no gradient.
pub fn similarity_weights(winners: &Tensor, losers: &Tensor, tau: f64) -> Tensor {
    tch::no_grad(|| {
        let w = winners / winners.norm_scalaropt_dim(2, [1], true).clamp_min(1e-8);
        let l = losers / losers.norm_scalaropt_dim(2, [1], true).clamp_min(1e-8);
        let cosine = w.matmul(&l.transpose(0, 1));
        ((cosine - 1.0) / tau).softmax(1, Kind::Float)
    })
}

/// Diffusion-RPO: every winner i against every loser j,
/// mean over i of sum over j of omega_ij * -log_sigmoid(inside_ij).
pub fn rpo_loss(
    m_w: &Tensor,
    m_l: &Tensor,
    r_w: &Tensor,
    r_l: &Tensor,
    omega: &Tensor,
    beta: f64,
) -> Tensor {
    let inside = dpo_inside(
        &m_w.unsqueeze(1),
        &m_l.unsqueeze(0),
        &r_w.unsqueeze(1),
        &r_l.unsqueeze(0),
        beta,
    );
    (omega * -inside.log_sigmoid())
        .sum_dim_intlist(1, false, Kind::Float)
        .mean(Kind::Float)
}

/// Q_ref = max(mean over the batch of (r - m), 0), detached.
fn kto_reference_point(g: &Tensor) -> Tensor {
    g.mean(Kind::Float).clamp_min(0.0).detach()
}

/// Diffusion-KTO with labels q = +1 (winner) / -1 (loser):
/// mean over b of (1 - sigmoid(beta q_b (g_b - Q_ref))), g = r - m, lambda_D = lambda_U = 1.
pub fn kto_loss(m: &Tensor, r: &Tensor, q: &Tensor, beta: f64) -> Tensor {
    let g = r - m;
    let utility = (q * (&g - kto_reference_point(&g)) * beta).sigmoid();
    (utility.ones_like() - utility).mean(Kind::Float)
}

/// RKO per-sample weights from the winner x loser similarity matrix: s_i = 1 + max_j omega_ij
/// for winners, s_j = sum_i omega_ij for losers, each group normalised to mean 1; all ones when
/// the batch lacks winners or losers. `q` is the (B,) label vector the rows and columns of
/// `omega` were taken from, in order.
pub fn rko_weights(omega: &Tensor, q: &Tensor) -> Tensor {
    tch::no_grad(|| {
        let winners = q.gt(0.0);
        let losers = q.lt(0.0);
        let mut s = q.ones_like();
        if omega.numel() == 0 {
            return s;
        }
        let pos = omega.amax([1], false) + 1.0;
        let neg = omega.sum_dim_intlist(0, false, Kind::Float);
        let pos = &pos / pos.mean(Kind::Float);
        let neg = &neg / neg.mean(Kind::Float);
        s = s.masked_scatter(&winners, &pos);
        s.masked_scatter(&losers, &neg)
    })
}

/// RKO: A_b = beta (g_b - Q_ref), U_b = sigmoid(q_b A_b), loss = -(sum s_b U_b) / (sum s_b).
/// RKO-noRW passes s = 1.
pub fn rko_loss(m: &Tensor, r: &Tensor, q: &Tensor, s: &Tensor, beta: f64) -> Tensor {
    let g = r - m;
    let advantage = (&g - kto_reference_point(&g)) * beta;
    let utility = (q * advantage).sigmoid();
    -(s * utility).sum(Kind::Float) / s.sum(Kind::Float)
}

/// The loss of one batch and what the progress bar shows about it.
#[derive(Debug)]
pub struct LossOutput {
    pub loss: Tensor,
    /// Mean implicit reward of winners minus that of losers (0 for DDPM).
    pub reward_margin: f64,
    /// Fraction of winner-loser pairs whose winner has the larger implicit reward (the batch's
    /// pairs for DPO; all pairs otherwise).
    pub implicit_accuracy: f64,
}

/// Per-sample terms of a preference batch.
#[derive(Debug)]
pub struct PreferenceTerms {
    /// Policy errors m (B,), with gradient.
    pub m: Tensor,
    /// Reference errors r (B,), without gradient.
    pub r: Tensor,
    /// Labels (B,): +1 winner, -1 loser. For paired methods the winners come first and
    /// winner k is paired with loser k.
    pub q: Tensor,
    /// Frozen reference embeddings (B, F) for similarity weights, when the method uses them.
    pub embeddings: Option<Tensor>,
}

/// The preference loss of `method` on one batch, with its reward margin and implicit accuracy.
pub fn preference_loss(method: Method, beta: f64, tau: f64, terms: &PreferenceTerms) -> LossOutput {
    let winners = terms.q.gt(0.0).nonzero().squeeze_dim(1);
    let losers = terms.q.lt(0.0).nonzero().squeeze_dim(1);
    let pick = |t: &Tensor, idx: &Tensor| t.index_select(0, idx);
    let (m_w, m_l) = (pick(&terms.m, &winners), pick(&terms.m, &losers));
    let (r_w, r_l) = (pick(&terms.r, &winners), pick(&terms.r, &losers));
    let omega = || {
        let f = terms
            .embeddings
            .as_ref()
            .expect("similarity methods are given embeddings");
        similarity_weights(&pick(f, &winners), &pick(f, &losers), tau)
    };
    let loss = match method {
        Method::Ddpm | Method::Distill => panic!("{method} is not a preference loss"),
        Method::Dpo => dpo_loss(&m_w, &m_l, &r_w, &r_l, beta),
        Method::Rpo => rpo_loss(&m_w, &m_l, &r_w, &r_l, &omega(), beta),
        Method::Kto => kto_loss(&terms.m, &terms.r, &terms.q, beta),
        Method::Rko => {
            let s = rko_weights(&omega(), &terms.q);
            rko_loss(&terms.m, &terms.r, &terms.q, &s, beta)
        }
        Method::RkoNoRw => rko_loss(&terms.m, &terms.r, &terms.q, &terms.q.ones_like(), beta),
    };
    let (reward_margin, implicit_accuracy) = tch::no_grad(|| {
        let reward_w = &r_w - &m_w;
        let reward_l = &r_l - &m_l;
        reward_statistics(&reward_w, &reward_l, method == Method::Dpo)
    });
    LossOutput {
        loss,
        reward_margin,
        implicit_accuracy,
    }
}

/// (mean winner reward - mean loser reward, fraction of pairs ranked right). `paired` compares
/// winner k with loser k only.
pub fn reward_statistics(reward_w: &Tensor, reward_l: &Tensor, paired: bool) -> (f64, f64) {
    if reward_w.numel() == 0 || reward_l.numel() == 0 {
        return (0.0, 0.0);
    }
    let margin =
        f64::try_from(reward_w.mean(Kind::Float) - reward_l.mean(Kind::Float)).unwrap_or(0.0);
    let wins = if paired {
        reward_w.gt_tensor(reward_l)
    } else {
        reward_w.unsqueeze(1).gt_tensor(&reward_l.unsqueeze(0))
    };
    let accuracy = f64::try_from(wins.to_kind(Kind::Float).mean(Kind::Float)).unwrap_or(0.0);
    (margin, accuracy)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(values: &[f64]) -> Tensor {
        Tensor::from_slice(values).to_kind(Kind::Float)
    }

    fn scalar(x: &Tensor) -> f64 {
        f64::try_from(x).unwrap()
    }

    fn sigmoid(x: f64) -> f64 {
        1.0 / (1.0 + (-x).exp())
    }

    fn log_sigmoid(x: f64) -> f64 {
        -(1.0 + (-x).exp()).ln()
    }

    fn close(got: f64, expected: f64) {
        assert!(
            (got - expected).abs() < 1e-5,
            "got {got}, expected {expected}"
        );
    }

    #[test]
    fn per_sample_mse_averages_over_horizon_and_action() {
        let pred = t(&[1.0, 2.0, 3.0, 4.0, 0.0, 0.0, 0.0, 0.0]).view([2, 2, 2]);
        let eps = Tensor::zeros([2, 2, 2], (Kind::Float, tch::Device::Cpu));
        let m: Vec<f32> = Vec::try_from(per_sample_mse(&pred, &eps)).unwrap();
        assert_eq!(m, vec![7.5, 0.0]);
        close(scalar(&ddpm_loss(&pred, &eps)), 30.0 / 8.0);
    }

    #[test]
    fn dpo_matches_the_hand_computed_value() {
        let (m_w, m_l, r_w, r_l) = ([0.2, 0.5], [0.4, 0.3], [0.3, 0.5], [0.35, 0.2]);
        let expected: f64 = (0..2)
            .map(|k| -log_sigmoid(-0.5 * 10.0 * ((m_w[k] - m_l[k]) - (r_w[k] - r_l[k]))))
            .sum::<f64>()
            / 2.0;
        // By hand for pair 0: inside = -5 ((0.2 - 0.4) - (0.3 - 0.35)) = 0.75.
        close(-0.5 * 10.0 * ((0.2 - 0.4) - (0.3 - 0.35)), 0.75);
        close(
            scalar(&dpo_loss(&t(&m_w), &t(&m_l), &t(&r_w), &t(&r_l), 10.0)),
            expected,
        );
    }

    #[test]
    fn similarity_weights_are_a_softmax_over_losers_of_cosine_distance() {
        let fw = t(&[1.0, 0.0, 1.0, 1.0]).view([2, 2]);
        let fl = t(&[1.0, 0.0, 0.0, 1.0, -1.0, 0.0]).view([3, 2]);
        let omega: Vec<f32> = Vec::try_from(similarity_weights(&fw, &fl, 0.15).view([-1])).unwrap();
        let s = std::f64::consts::FRAC_1_SQRT_2;
        for (i, cosines) in [[1.0, 0.0, -1.0], [s, s, -s]].iter().enumerate() {
            let e: Vec<f64> = cosines.iter().map(|c| (-(1.0 - c) / 0.15).exp()).collect();
            let z: f64 = e.iter().sum();
            for j in 0..3 {
                close(omega[i * 3 + j] as f64, e[j] / z);
            }
        }
    }

    #[test]
    fn rpo_weights_every_winner_against_every_loser() {
        let (m_w, m_l, r_w, r_l) = ([0.2, 0.6], [0.4, 0.1], [0.25, 0.5], [0.3, 0.2]);
        let omega = [[0.7, 0.3], [0.2, 0.8]];
        let mut expected = 0.0;
        for i in 0..2 {
            for j in 0..2 {
                let inside = -0.5 * 20.0 * ((m_w[i] - m_l[j]) - (r_w[i] - r_l[j]));
                expected += omega[i][j] * -log_sigmoid(inside);
            }
        }
        expected /= 2.0;
        let omega_t = t(&[0.7, 0.3, 0.2, 0.8]).view([2, 2]);
        let got = rpo_loss(&t(&m_w), &t(&m_l), &t(&r_w), &t(&r_l), &omega_t, 20.0);
        close(scalar(&got), expected);
    }

    #[test]
    fn kto_matches_the_hand_computed_value_and_clamps_the_reference_point() {
        let (m, r, q) = ([0.2, 0.5, 0.3], [0.4, 0.3, 0.3], [1.0, -1.0, 1.0]);
        let g: Vec<f64> = (0..3).map(|b| r[b] - m[b]).collect();
        // mean g = 0: Q_ref = 0.
        let q_ref = (g.iter().sum::<f64>() / 3.0).max(0.0);
        let expected = (0..3)
            .map(|b| 1.0 - sigmoid(12.0 * q[b] * (g[b] - q_ref)))
            .sum::<f64>()
            / 3.0;
        close(scalar(&kto_loss(&t(&m), &t(&r), &t(&q), 12.0)), expected);
        // A negative mean reward is clamped to 0, a positive one is subtracted.
        let (m, r) = ([0.5, 0.1], [0.1, 0.4]);
        let g = [-0.4, 0.3];
        let q_ref: f64 = 0.0f64.max((g[0] + g[1]) / 2.0);
        assert_eq!(q_ref, 0.0);
        let expected =
            (1.0 - sigmoid(12.0 * (g[0] - q_ref)) + 1.0 - sigmoid(-12.0 * (g[1] - q_ref))) / 2.0;
        close(
            scalar(&kto_loss(&t(&m), &t(&r), &t(&[1.0, -1.0]), 12.0)),
            expected,
        );
        let (m, r) = ([0.1, 0.1], [0.5, 0.3]);
        let q_ref = 0.3;
        let expected =
            (1.0 - sigmoid(12.0 * (0.4 - q_ref)) + 1.0 - sigmoid(-12.0 * (0.2 - q_ref))) / 2.0;
        close(
            scalar(&kto_loss(&t(&m), &t(&r), &t(&[1.0, -1.0]), 12.0)),
            expected,
        );
    }

    #[test]
    fn rko_weights_follow_max_and_sum_then_mean_one_per_group() {
        // Labels: winner, loser, winner, loser, loser. omega rows: winners 0 and 2; columns:
        // losers 1, 3, 4.
        let q = t(&[1.0, -1.0, 1.0, -1.0, -1.0]);
        let omega = [[0.5, 0.3, 0.2], [0.1, 0.1, 0.8]];
        let s: Vec<f32> = Vec::try_from(rko_weights(
            &t(&[0.5, 0.3, 0.2, 0.1, 0.1, 0.8]).view([2, 3]),
            &q,
        ))
        .unwrap();
        let pos = [1.5, 1.8];
        let pos_mean = (pos[0] + pos[1]) / 2.0;
        let neg = [0.6, 0.4, 1.0];
        let neg_mean = 2.0 / 3.0;
        close(s[0] as f64, pos[0] / pos_mean);
        close(s[2] as f64, pos[1] / pos_mean);
        close(s[1] as f64, neg[0] / neg_mean);
        close(s[3] as f64, neg[1] / neg_mean);
        close(s[4] as f64, neg[2] / neg_mean);
        assert!(omega[0][0] > omega[1][0]);
        // Only winners: every weight is 1.
        let only = rko_weights(
            &Tensor::zeros([2, 0], (Kind::Float, tch::Device::Cpu)),
            &t(&[1.0, 1.0]),
        );
        assert_eq!(Vec::<f32>::try_from(only).unwrap(), vec![1.0, 1.0]);
    }

    #[test]
    fn rko_matches_the_hand_computed_weighted_utility() {
        let (m, r, q, s) = (
            [0.2, 0.5, 0.1],
            [0.3, 0.3, 0.4],
            [1.0, -1.0, -1.0],
            [1.2, 0.5, 1.5],
        );
        let g: Vec<f64> = (0..3).map(|b| r[b] - m[b]).collect();
        let q_ref = (g.iter().sum::<f64>() / 3.0).max(0.0);
        let num: f64 = (0..3)
            .map(|b| s[b] * sigmoid(q[b] * 12.0 * (g[b] - q_ref)))
            .sum();
        let expected = -num / s.iter().sum::<f64>();
        close(
            scalar(&rko_loss(&t(&m), &t(&r), &t(&q), &t(&s), 12.0)),
            expected,
        );
    }

    #[test]
    fn implicit_accuracy_reads_zero_when_policy_equals_reference() {
        let zeros = t(&[0.0, 0.0]);
        assert_eq!(reward_statistics(&zeros, &zeros, true), (0.0, 0.0));
        let (margin, accuracy) = reward_statistics(&t(&[0.3, -0.1]), &t(&[0.0, 0.2]), false);
        close(margin, 0.1 - 0.1);
        close(accuracy, 0.5);
    }

    #[test]
    fn method_names_round_trip() {
        for method in Method::ALL {
            assert_eq!(Method::parse(method.name()).unwrap(), method);
        }
        assert!(
            Method::parse("ppo")
                .unwrap_err()
                .to_string()
                .contains("rko-norw")
        );
    }
}
