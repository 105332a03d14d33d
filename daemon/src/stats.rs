//! Fixed-memory latency statistics: a histogram with 1 µs bins.
//!
//! All memory is taken at construction, so recording in the loop allocates nothing, and the
//! median and p99 are exact to the microsecond for any run length.

use serde::Serialize;

/// Counts of microsecond values in 1 µs bins up to a ceiling; larger values land in one
/// overflow bin but still count towards the maximum and the mean.
#[derive(Clone, Debug)]
pub struct Histogram {
    bins: Vec<u64>,
    overflow: u64,
    count: u64,
    sum: u128,
    max: u64,
}

/// Figures of a [`Histogram`], µs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Quantiles {
    /// Samples.
    pub count: u64,
    /// Median.
    pub median: u64,
    /// 99th percentile.
    pub p99: u64,
    /// 99.9th percentile.
    pub p999: u64,
    /// Largest.
    pub max: u64,
    /// Mean.
    pub mean: f64,
}

impl Histogram {
    /// Bins for 0..=`ceiling_us`.
    #[must_use]
    pub fn new(ceiling_us: usize) -> Self {
        Histogram {
            bins: vec![0; ceiling_us + 1],
            overflow: 0,
            count: 0,
            sum: 0,
            max: 0,
        }
    }

    /// Records one value.
    pub fn record(&mut self, us: u64) {
        match usize::try_from(us).ok().and_then(|i| self.bins.get_mut(i)) {
            Some(b) => *b += 1,
            None => self.overflow += 1,
        }
        self.count += 1;
        self.sum += u128::from(us);
        self.max = self.max.max(us);
    }

    /// The smallest value v such that at least a fraction `q` of the samples are ≤ v
    /// (nearest rank); the maximum if that rank lies in the overflow bin; 0 when empty.
    #[must_use]
    pub fn quantile(&self, q: f64) -> u64 {
        if self.count == 0 {
            return 0;
        }
        let rank = ((q.clamp(0.0, 1.0) * self.count as f64).ceil() as u64).max(1);
        let mut seen = 0u64;
        for (v, n) in self.bins.iter().enumerate() {
            seen += n;
            if seen >= rank {
                return v as u64;
            }
        }
        self.max
    }

    /// Median, p99, p99.9, max, mean.
    #[must_use]
    pub fn summary(&self) -> Quantiles {
        Quantiles {
            count: self.count,
            median: self.quantile(0.5),
            p99: self.quantile(0.99),
            p999: self.quantile(0.999),
            max: self.max,
            mean: if self.count == 0 {
                0.0
            } else {
                self.sum as f64 / self.count as f64
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_by_nearest_rank() {
        let mut h = Histogram::new(1_000);
        for v in 1..=100 {
            h.record(v);
        }
        let s = h.summary();
        assert_eq!((s.count, s.median, s.p99, s.max), (100, 50, 99, 100));
        assert!((s.mean - 50.5).abs() < 1e-12);
        assert_eq!(h.quantile(0.0), 1);
        assert_eq!(h.quantile(1.0), 100);
    }

    #[test]
    fn overflow_counts_and_reports_the_maximum() {
        let mut h = Histogram::new(10);
        h.record(3);
        h.record(5_000);
        assert_eq!(h.quantile(0.5), 3);
        assert_eq!(h.quantile(0.99), 5_000);
        assert_eq!(h.summary().max, 5_000);
        assert_eq!(Histogram::new(10).summary(), Quantiles::default());
    }
}
