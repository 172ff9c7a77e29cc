//! The statistics of the evaluation protocol: Wilson score intervals for success rates, Fisher's
//! exact test for two independent samples, McNemar's exact test for paired trials (two
//! policies on the same episodes), and Holm's correction for a family of such tests (the same
//! comparison across several conditions).

/// z for a two-sided 95 % interval.
const Z95: f64 = 1.959_963_984_540_054;

/// Wilson score interval for `successes` of `trials` at 95 %; `[0, 1]` for no trials.
pub fn wilson95(successes: usize, trials: usize) -> [f64; 2] {
    if trials == 0 {
        return [0.0, 1.0];
    }
    let n = trials as f64;
    let p = successes as f64 / n;
    let z2 = Z95 * Z95;
    let denominator = 1.0 + z2 / n;
    let centre = (p + z2 / (2.0 * n)) / denominator;
    let half = Z95 * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt() / denominator;
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

fn ln_factorial(n: usize) -> f64 {
    (2..=n).map(|k| (k as f64).ln()).sum()
}

fn ln_choose(n: usize, k: usize) -> f64 {
    ln_factorial(n) - ln_factorial(k) - ln_factorial(n - k)
}

/// Two-sided Fisher's exact test of the 2x2 table (successes, failures) of A against B: the sum
/// of the probabilities of every table with the same margins that is no more likely than the
/// observed one.
pub fn fisher_exact(a_success: usize, a_failure: usize, b_success: usize, b_failure: usize) -> f64 {
    let row_a = a_success + a_failure;
    let row_b = b_success + b_failure;
    let successes = a_success + b_success;
    let total = row_a + row_b;
    if total == 0 {
        return 1.0;
    }
    let ln_p = |x: usize| {
        ln_choose(row_a, x) + ln_choose(row_b, successes - x) - ln_choose(total, successes)
    };
    let low = successes.saturating_sub(row_b);
    let high = successes.min(row_a);
    let observed = ln_p(a_success);
    let p: f64 = (low..=high)
        .map(ln_p)
        .filter(|&lp| lp <= observed + 1e-7)
        .map(f64::exp)
        .sum();
    p.min(1.0)
}

/// McNemar's exact (binomial) test on the discordant pairs: `a_only` trials where only A
/// succeeded, `b_only` where only B did. Two-sided; 1 when there is no discordant pair.
pub fn mcnemar_exact(a_only: usize, b_only: usize) -> f64 {
    let n = a_only + b_only;
    if n == 0 {
        return 1.0;
    }
    let k = a_only.min(b_only);
    let tail: f64 = (0..=k)
        .map(|i| (ln_choose(n, i) - n as f64 * std::f64::consts::LN_2).exp())
        .sum();
    (2.0 * tail).min(1.0)
}

/// Holm's step-down adjustment of a family of p-values, in the order given: the k-th smallest
/// of m is multiplied by (m - k + 1), each adjusted value is at least the one before it in
/// that order, and none exceeds 1. Rejecting where the adjusted value is below alpha controls the
/// family-wise error rate at alpha.
pub fn holm(p_values: &[f64]) -> Vec<f64> {
    let m = p_values.len();
    let mut order: Vec<usize> = (0..m).collect();
    order.sort_by(|&i, &j| p_values[i].total_cmp(&p_values[j]));
    let mut adjusted = vec![1.0; m];
    let mut running = 0.0_f64;
    for (rank, &i) in order.iter().enumerate() {
        let scaled = (p_values[i] * (m - rank) as f64).min(1.0);
        running = running.max(scaled);
        adjusted[i] = running;
    }
    adjusted
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn holm_matches_a_worked_example() {
        // Sorted 0.005, 0.01, 0.03, 0.04 times 4, 3, 2, 1, then made non-decreasing.
        let adjusted = holm(&[0.01, 0.04, 0.03, 0.005]);
        let expected = [0.03, 0.06, 0.06, 0.02];
        for (a, e) in adjusted.iter().zip(expected) {
            assert!((a - e).abs() < 1e-12, "{adjusted:?}");
        }
        assert_eq!(holm(&[0.6, 0.9]), vec![1.0, 1.0]);
        assert_eq!(holm(&[0.2]), vec![0.2]);
        assert!(holm(&[]).is_empty());
    }

    #[test]
    fn wilson_matches_published_values() {
        // 19/20: 0.7639–0.9911 (Newcombe 1998 method 3, as statsmodels' proportion_confint).
        let [lo, hi] = wilson95(19, 20);
        assert!(
            (lo - 0.763_9).abs() < 1e-3 && (hi - 0.991_1).abs() < 1e-3,
            "{lo} {hi}"
        );
        let [lo, hi] = wilson95(0, 10);
        assert!(lo == 0.0 && (hi - 0.277_5).abs() < 1e-3, "{hi}");
        let [lo, hi] = wilson95(10, 10);
        assert!(
            (lo - 0.722_5).abs() < 1e-3 && (hi - 1.0).abs() < 1e-12,
            "{lo}"
        );
        assert_eq!(wilson95(0, 0), [0.0, 1.0]);
    }

    #[test]
    fn fisher_matches_scipy() {
        // scipy.stats.fisher_exact([[8, 2], [1, 5]]) -> p = 0.03496503...
        assert!((fisher_exact(8, 2, 1, 5) - 0.034_965_034_965).abs() < 1e-9);
        // [[3, 1], [1, 3]] -> 0.48571428...
        assert!((fisher_exact(3, 1, 1, 3) - 0.485_714_285_714).abs() < 1e-9);
        assert!((fisher_exact(10, 0, 10, 0) - 1.0).abs() < 1e-12);
        assert_eq!(fisher_exact(0, 0, 0, 0), 1.0);
    }

    #[test]
    fn mcnemar_exact_matches_the_binomial_tail() {
        // 2 * P(X <= 1), X ~ Bin(10, 0.5) = 2 * 11/1024.
        assert!((mcnemar_exact(1, 9) - 22.0 / 1024.0).abs() < 1e-12);
        assert!((mcnemar_exact(9, 1) - 22.0 / 1024.0).abs() < 1e-12);
        assert_eq!(mcnemar_exact(0, 0), 1.0);
        assert_eq!(mcnemar_exact(3, 3), 1.0);
    }
}
