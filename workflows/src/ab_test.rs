//! The Bayesian A/B test of the paper's evaluation (Kress-Gazit et al., "Robot learning as an
//! empirical science"): each policy's success rate gets a Beta(1, 1) prior, its posterior after
//! `s` successes in `n` runs is Beta(1 + s, 1 + n - s), and the test reports the posterior
//! probability that one policy's success rate is above the other's.

use serde::Serialize;

/// Successes out of runs, for one policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct SuccessCount {
    pub successes: u64,
    pub runs: u64,
}

impl SuccessCount {
    /// Counts the runs whose score reaches `threshold`.
    pub fn of_scores(scores: &[f64], threshold: f64) -> Self {
        SuccessCount {
            successes: scores.iter().filter(|&&s| s >= threshold).count() as u64,
            runs: scores.len() as u64,
        }
    }

    /// The posterior's parameters (alpha, beta) under the Beta(1, 1) prior.
    pub fn posterior(self) -> (u64, u64) {
        (1 + self.successes, 1 + self.runs - self.successes)
    }

    /// The posterior mean of the success rate.
    pub fn posterior_mean(self) -> f64 {
        let (a, b) = self.posterior();
        a as f64 / (a + b) as f64
    }
}

/// P(success rate of `a` > success rate of `b`) under independent Beta posteriors, exactly.
///
/// With integer posterior parameters the probability is a finite sum (Evan Miller's formula
/// for Beta-distributed rates): P(p_b > p_a) = sum over i < alpha_b of
/// B(alpha_a + i, beta_a + beta_b) / ((beta_b + i) B(1 + i, beta_b) B(alpha_a, beta_a)).
pub fn probability_better(a: SuccessCount, b: SuccessCount) -> f64 {
    let (alpha_a, beta_a) = a.posterior();
    let (alpha_b, beta_b) = b.posterior();
    let b_beats_a: f64 = (0..alpha_b)
        .map(|i| {
            (ln_beta(alpha_a + i, beta_a + beta_b)
                - ((beta_b + i) as f64).ln()
                - ln_beta(1 + i, beta_b)
                - ln_beta(alpha_a, beta_a))
            .exp()
        })
        .sum();
    (1.0 - b_beats_a).clamp(0.0, 1.0)
}

/// ln B(x, y) for positive integers: ln((x-1)! (y-1)! / (x+y-1)!).
fn ln_beta(x: u64, y: u64) -> f64 {
    ln_factorial(x - 1) + ln_factorial(y - 1) - ln_factorial(x + y - 1)
}

fn ln_factorial(n: u64) -> f64 {
    (2..=n).map(|k| (k as f64).ln()).sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn count(successes: u64, runs: u64) -> SuccessCount {
        SuccessCount { successes, runs }
    }

    /// P(A > B) by integrating the density of A against the distribution function of B
    /// (Simpson's rule), for comparison with the closed form.
    fn integrated(a: SuccessCount, b: SuccessCount) -> f64 {
        let density = |c: SuccessCount, x: f64| {
            let (alpha, beta) = c.posterior();
            ((alpha - 1) as f64 * x.ln() + (beta - 1) as f64 * (1.0 - x).ln()
                - ln_beta(alpha, beta))
            .exp()
        };
        let n = 20_000;
        let h = 1.0 / n as f64;
        let (mut cdf_b, mut total) = (0.0, 0.0);
        for k in 1..n {
            let (x0, x1) = ((k - 1) as f64 * h, k as f64 * h);
            let mid = 0.5 * (x0 + x1);
            let f = |x: f64| {
                if x <= 0.0 || x >= 1.0 {
                    0.0
                } else {
                    density(b, x)
                }
            };
            cdf_b += h / 6.0 * (f(x0) + 4.0 * f(mid) + f(x1));
            total += h * density(a, x1) * cdf_b;
        }
        total
    }

    #[test]
    fn equal_counts_are_a_coin_toss() {
        for (s, n) in [(0, 10), (3, 10), (10, 10), (7, 20)] {
            let p = probability_better(count(s, n), count(s, n));
            assert!((p - 0.5).abs() < 1e-9, "{s}/{n}: {p}");
        }
    }

    #[test]
    fn one_success_against_no_runs_is_two_thirds() {
        // A ~ Beta(2, 1), B ~ Beta(1, 1): P(A > B) = integral of 2x * x over [0, 1] = 2/3.
        let p = probability_better(count(1, 1), count(0, 0));
        assert!((p - 2.0 / 3.0).abs() < 1e-12, "{p}");
    }

    #[test]
    fn the_closed_form_matches_numerical_integration() {
        for (a, b) in [
            (count(8, 10), count(4, 10)),
            (count(2, 10), count(3, 10)),
            (count(10, 10), count(0, 10)),
            (count(5, 12), count(9, 20)),
        ] {
            let (exact, numeric) = (probability_better(a, b), integrated(a, b));
            assert!(
                (exact - numeric).abs() < 2e-3,
                "{a:?} {b:?}: {exact} vs {numeric}"
            );
            let swapped = probability_better(b, a);
            assert!((exact + swapped - 1.0).abs() < 1e-9, "{exact} + {swapped}");
        }
    }

    #[test]
    fn successes_count_scores_at_the_threshold() {
        let c = SuccessCount::of_scores(&[0.75, 0.74, 1.0, 0.0], 0.75);
        assert_eq!(c, count(2, 4));
        assert_eq!(c.posterior(), (3, 3));
        assert!((c.posterior_mean() - 0.5).abs() < 1e-12);
    }
}
