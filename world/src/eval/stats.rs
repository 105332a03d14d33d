//! Uncertainty of the per-cell figures: percentile bootstrap intervals of a mean, and of the
//! mean paired difference between two methods run on the same trial seeds.
//!
//! The resampling is seeded from the cell's name, so intervals are as deterministic as the
//! trials themselves.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Bootstrap resamples per interval.
pub const RESAMPLES: usize = 4000;

/// A mean with its 95 % percentile bootstrap interval.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Estimate {
    /// The sample mean.
    pub mean: f64,
    /// 2.5th percentile of the bootstrap means.
    pub lo: f64,
    /// 97.5th percentile of the bootstrap means.
    pub hi: f64,
    /// Values it rests on.
    pub n: usize,
}

impl Estimate {
    /// Does the interval exclude `x`?
    #[must_use]
    pub fn excludes(&self, x: f64) -> bool {
        x < self.lo || x > self.hi
    }
}

/// A seed from a label (FNV-1a).
#[must_use]
pub fn seed_of(label: &str) -> u64 {
    label.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}

/// The mean of `xs` with its 95 % bootstrap interval (`RESAMPLES` resamples seeded by
/// `seed`); `None` without values. One value gives a zero-width interval.
#[must_use]
pub fn bootstrap_mean(xs: &[f64], seed: u64) -> Option<Estimate> {
    let n = xs.len();
    if n == 0 {
        return None;
    }
    let mean = xs.iter().sum::<f64>() / n as f64;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut means: Vec<f64> = (0..RESAMPLES)
        .map(|_| (0..n).map(|_| xs[rng.gen_range(0..n)]).sum::<f64>() / n as f64)
        .collect();
    means.sort_by(f64::total_cmp);
    let at = |q: f64| means[((q * (RESAMPLES - 1) as f64).round() as usize).min(RESAMPLES - 1)];
    Some(Estimate {
        mean,
        lo: at(0.025),
        hi: at(0.975),
        n,
    })
}

/// The mean of the paired differences `a[i] − b[i]` (trial `i` of both on the same seed)
/// with its 95 % bootstrap interval; `None` if the lengths differ or are zero.
#[must_use]
pub fn paired_difference(a: &[f64], b: &[f64], seed: u64) -> Option<Estimate> {
    if a.len() != b.len() {
        return None;
    }
    let d: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
    bootstrap_mean(&d, seed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interval_covers_the_mean_and_shrinks_with_more_data() {
        let few: Vec<f64> = (0..10).map(|i| f64::from(i % 3)).collect();
        let many: Vec<f64> = (0..160).map(|i| f64::from(i % 3)).collect();
        let a = bootstrap_mean(&few, 1).unwrap();
        let b = bootstrap_mean(&many, 1).unwrap();
        assert!(a.lo <= a.mean && a.mean <= a.hi);
        assert!(b.lo <= b.mean && b.mean <= b.hi);
        assert!((b.hi - b.lo) < 0.5 * (a.hi - a.lo), "{a:?} vs {b:?}");
        // Known spread: the mean of 160 values of variance 2/3 has a standard error of
        // 0.0645, so the 95 % interval is about ±0.126.
        let half = 0.5 * (b.hi - b.lo);
        assert!((half - 0.126).abs() < 0.02, "{half}");
    }

    #[test]
    fn constant_data_and_determinism() {
        let e = bootstrap_mean(&[0.5; 7], 3).unwrap();
        assert_eq!((e.mean, e.lo, e.hi, e.n), (0.5, 0.5, 0.5, 7));
        let xs = [0.1, 0.9, 0.3, 0.4];
        assert_eq!(bootstrap_mean(&xs, 9), bootstrap_mean(&xs, 9));
        assert!(bootstrap_mean(&[], 1).is_none());
    }

    #[test]
    fn paired_difference_sees_a_shift_that_unpaired_spread_hides() {
        // Trials vary a lot, but method a is always 0.1 better on the same trial.
        let b: Vec<f64> = (0..20).map(|i| f64::from(i % 5) * 0.2).collect();
        let a: Vec<f64> = b.iter().map(|x| x + 0.1).collect();
        let d = paired_difference(&a, &b, 4).unwrap();
        assert!((d.mean - 0.1).abs() < 1e-12 && d.excludes(0.0));
        let wa = bootstrap_mean(&a, 4).unwrap();
        let wb = bootstrap_mean(&b, 4).unwrap();
        assert!(wa.lo < wb.hi, "the unpaired intervals overlap");
        assert!(paired_difference(&a, &b[..3], 4).is_none());
    }
}
