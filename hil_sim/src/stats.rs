//! Summary statistics for episode batches.

/// Wilson score interval at 95 % for `k` successes in `n` trials, as `[lo, hi]`.
pub fn wilson95(k: u64, n: u64) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let z = 1.959_963_984_540_054f64;
    let (k, n) = (k as f64, n as f64);
    let p = k / n;
    let den = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / den;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / den;
    // At k = 0 (k = n) the bound is exactly 0 (1); rounding would leave a speck.
    let lo = if k == 0.0 {
        0.0
    } else {
        (centre - half).max(0.0)
    };
    let hi = if k == n {
        1.0
    } else {
        (centre + half).min(1.0)
    };
    [lo, hi]
}

/// Mean and the half-width of its normal-approximation 95 % interval.
pub fn mean_ci95(xs: &[f64]) -> (f64, f64) {
    if xs.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = xs.len() as f64;
    let m = xs.iter().sum::<f64>() / n;
    if xs.len() < 2 {
        return (m, f64::NAN);
    }
    let var = xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0);
    (m, 1.959_963_984_540_054 * (var / n).sqrt())
}

/// The upper median: the middle value of the sorted values (of two middle values, the larger);
/// NaN for none.
pub fn median(xs: &[f64]) -> f64 {
    if xs.is_empty() {
        return f64::NAN;
    }
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// The `p`-th percentile (0 < `p` ≤ 100) by nearest rank: the smallest value with at least
/// `p` % of the values at or below it; NaN for none.
pub fn percentile(xs: &[f64], p: f64) -> f64 {
    debug_assert!(p > 0.0 && p <= 100.0, "percentile {p} out of (0, 100]");
    if xs.is_empty() {
        return f64::NAN;
    }
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    let rank = (p / 100.0 * v.len() as f64).ceil() as usize;
    v[rank.clamp(1, v.len()) - 1]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_are_nearest_rank_and_the_median_is_the_upper_one() {
        let xs: Vec<f64> = (1..=20).rev().map(f64::from).collect();
        assert_eq!(percentile(&xs, 5.0), 1.0);
        assert_eq!(percentile(&xs, 6.0), 2.0);
        assert_eq!(percentile(&xs, 50.0), 10.0);
        assert_eq!(percentile(&xs, 100.0), 20.0);
        assert_eq!(percentile(&[3.0], 5.0), 3.0);
        assert!(percentile(&[], 5.0).is_nan());
        assert_eq!(median(&xs), 11.0);
        assert_eq!(median(&[2.0, 1.0, 3.0]), 2.0);
        assert!(median(&[]).is_nan());
    }

    #[test]
    fn wilson_matches_known_values() {
        // 5 of 100: Wilson interval [0.0215, 0.1118].
        let [lo, hi] = wilson95(5, 100);
        assert!(
            (lo - 0.0215).abs() < 5e-4 && (hi - 0.1118).abs() < 5e-4,
            "{lo} {hi}"
        );
        let [lo, hi] = wilson95(0, 2000);
        assert_eq!(lo, 0.0);
        assert!((hi - 0.00192).abs() < 1e-4, "{hi}");
    }
}
