//! Delay estimation and in-flight request tracking.
//!
//! The measured delay of a chunk is d = (t_arr − t_obs)/Δ in frames. The estimator keeps a
//! window of the latest measurements, skipping the first few (cold start: caches, JIT,
//! connection set-up make them unrepresentative), and reports the window's median and p95.
//! In adaptive mode d_est follows the median, rounded up.

use crate::config::DelayMode;
use heapless::Vec;
use seam_hal::Instant;

/// Measurements kept.
pub const WINDOW: usize = 32;

/// Windowed quantiles of the measured delay.
#[derive(Clone, Debug)]
pub struct DelayEstimator {
    window: [f32; WINDOW],
    len: usize,
    head: usize,
    skip: u32,
    seen: u32,
    mode: DelayMode,
    d_est: usize,
    d_min: usize,
    d_max: usize,
    max_seen: f32,
}

impl DelayEstimator {
    /// An estimator that skips the first `cold_start` measurements and starts at `d_est`;
    /// adaptive values are kept in `[d_min, d_max]`.
    #[must_use]
    pub fn new(mode: DelayMode, d_est: usize, cold_start: u32, d_min: usize, d_max: usize) -> Self {
        DelayEstimator {
            window: [0.0; WINDOW],
            len: 0,
            head: 0,
            skip: cold_start,
            seen: 0,
            mode,
            d_est,
            d_min,
            d_max: d_max.max(d_min),
            max_seen: 0.0,
        }
    }

    /// Records a delay in frames; returns `true` if d_est changed.
    pub fn record(&mut self, frames: f32) -> bool {
        if !frames.is_finite() || frames < 0.0 {
            return false;
        }
        self.seen = self.seen.saturating_add(1);
        if self.seen <= self.skip {
            return false;
        }
        if let Some(slot) = self.window.get_mut(self.head) {
            *slot = frames;
        }
        self.head = (self.head + 1) % WINDOW;
        self.len = (self.len + 1).min(WINDOW);
        self.max_seen = self.max_seen.max(frames);
        if self.mode == DelayMode::Adaptive {
            if let Some(m) = self.quantile(0.5) {
                let d = (libm::ceilf(m) as usize).clamp(self.d_min, self.d_max);
                if d != self.d_est {
                    self.d_est = d;
                    return true;
                }
            }
        }
        false
    }

    /// The d_est in force.
    #[must_use]
    pub const fn d_est(&self) -> usize {
        self.d_est
    }

    /// The `q`-quantile (0..=1, nearest rank) of the window, or `None` while it is empty.
    #[must_use]
    pub fn quantile(&self, q: f32) -> Option<f32> {
        if self.len == 0 {
            return None;
        }
        let mut sorted: Vec<f32, WINDOW> = Vec::new();
        for v in self.window.iter().take(self.len) {
            let _ = sorted.push(*v);
        }
        sorted.sort_unstable_by(f32::total_cmp);
        let rank = libm::ceilf(q.clamp(0.0, 1.0) * self.len as f32) as usize;
        sorted.get(rank.saturating_sub(1)).copied()
    }

    /// Median of the window.
    #[must_use]
    pub fn median(&self) -> Option<f32> {
        self.quantile(0.5)
    }

    /// 95th percentile of the window.
    #[must_use]
    pub fn p95(&self) -> Option<f32> {
        self.quantile(0.95)
    }

    /// Largest delay recorded after the cold start.
    #[must_use]
    pub const fn max(&self) -> f32 {
        self.max_seen
    }
}

/// A request waiting for its chunk.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct InFlight {
    /// Its id.
    pub id: u32,
    /// Its observation time.
    pub t_obs: Instant,
    /// When it was sent.
    pub sent: Instant,
}

/// The requests in flight, oldest first; the oldest is dropped when a new one does not fit.
#[derive(Clone, Debug, Default)]
pub struct InFlightTable<const N: usize> {
    entries: Vec<InFlight, N>,
    /// Requests given up on because the table was full.
    pub evicted: u32,
}

impl<const N: usize> InFlightTable<N> {
    /// An empty table.
    #[must_use]
    pub const fn new() -> Self {
        InFlightTable {
            entries: Vec::new(),
            evicted: 0,
        }
    }

    /// Adds a request, evicting the oldest if full.
    pub fn insert(&mut self, r: InFlight) {
        if self.entries.is_full() && !self.entries.is_empty() {
            self.entries.remove(0);
            self.evicted = self.evicted.saturating_add(1);
        }
        let _ = self.entries.push(r);
    }

    /// The request with `id`, if in flight.
    #[must_use]
    pub fn get(&self, id: u32) -> Option<&InFlight> {
        self.entries.iter().find(|e| e.id == id)
    }

    /// Removes and returns the request with `id`.
    pub fn take(&mut self, id: u32) -> Option<InFlight> {
        let pos = self.entries.iter().position(|e| e.id == id)?;
        Some(self.entries.remove(pos))
    }

    /// Requests in flight.
    #[must_use]
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// `true` if none.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Drops every request.
    pub fn clear(&mut self) {
        self.entries.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_skip_the_cold_start() {
        let mut e = DelayEstimator::new(DelayMode::Fixed, 8, 2, 1, 19);
        e.record(50.0);
        e.record(40.0);
        assert_eq!(e.median(), None);
        for d in [7.0, 8.0, 9.0, 8.0, 10.0] {
            e.record(d);
        }
        assert_eq!(e.median(), Some(8.0));
        assert_eq!(e.p95(), Some(10.0));
        assert_eq!(e.max(), 10.0);
        assert_eq!(e.d_est(), 8);
    }

    #[test]
    fn adaptive_follows_the_median_rounded_up() {
        let mut e = DelayEstimator::new(DelayMode::Adaptive, 8, 0, 1, 19);
        assert!(e.record(5.2));
        assert_eq!(e.d_est(), 6);
        for _ in 0..40 {
            e.record(30.0);
        }
        assert_eq!(e.d_est(), 19);
    }

    #[test]
    fn window_forgets_old_values() {
        let mut e = DelayEstimator::new(DelayMode::Fixed, 8, 0, 1, 19);
        for _ in 0..WINDOW {
            e.record(20.0);
        }
        for _ in 0..WINDOW {
            e.record(3.0);
        }
        assert_eq!(e.p95(), Some(3.0));
    }

    #[test]
    fn garbage_is_ignored() {
        let mut e = DelayEstimator::new(DelayMode::Adaptive, 8, 0, 1, 19);
        assert!(!e.record(f32::NAN));
        assert!(!e.record(-1.0));
        assert_eq!(e.median(), None);
    }

    #[test]
    fn in_flight_table_evicts_oldest() {
        let mut t: InFlightTable<2> = InFlightTable::new();
        for id in 0..3 {
            t.insert(InFlight {
                id,
                t_obs: Instant::ZERO,
                sent: Instant::ZERO,
            });
        }
        assert_eq!(t.evicted, 1);
        assert!(t.take(0).is_none());
        assert_eq!(t.take(2).map(|r| r.id), Some(2));
        assert_eq!(t.len(), 1);
    }
}
