//! A seeded model of the end-to-end delay of a chunk: capture and uplink, inference, downlink.
//!
//! Inference time is log-normal around a median (heavy right tail), with occasional late
//! chunks (a stall adding a uniform extra) and a slow cold start for the first requests;
//! each network leg is a fixed latency plus exponential jitter. Every draw comes from a
//! generator seeded by `(seed, request_id)`, so a request's delay does not depend on the
//! order in which requests are made; only the cold start counts calls.

use rand::Rng;

use crate::noise::{rng_for, standard_normal};

/// The distribution of the inference time.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum LatencyShape {
    /// Log-normal around the median with `inference_log_sigma`, plus the late chunks.
    #[default]
    LogNormal,
    /// Exactly the median, every time: no spread, no late chunks.
    Fixed,
    /// Normal around the median with standard deviation `inference_log_sigma × median`
    /// (cut at 0), plus the late chunks.
    Normal,
    /// Heavy-tailed: log-normal with three times the spread, and late chunks three times as
    /// often.
    HeavyTail,
    /// Log-normal as the default, without late chunks, but requests 20 to 29 take
    /// `late_extra_max_us` longer: one sustained spike (a loaded policy host) a few seconds
    /// into a run.
    Spike,
}

impl LatencyShape {
    /// Every shape, in order.
    pub const ALL: [LatencyShape; 5] = [
        LatencyShape::LogNormal,
        LatencyShape::Fixed,
        LatencyShape::Normal,
        LatencyShape::HeavyTail,
        LatencyShape::Spike,
    ];

    /// The name on the command line.
    #[must_use]
    pub const fn as_str(self) -> &'static str {
        match self {
            LatencyShape::LogNormal => "lognormal",
            LatencyShape::Fixed => "fixed",
            LatencyShape::Normal => "normal",
            LatencyShape::HeavyTail => "heavy",
            LatencyShape::Spike => "spike",
        }
    }

    /// Parses a command-line name.
    #[must_use]
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.as_str() == name)
    }
}

/// Requests that [`LatencyShape::Spike`] slows down.
const SPIKE_REQUESTS: core::ops::Range<u32> = 20..30;

/// Parameters of [`DelayModel`].
#[derive(Clone, Debug, PartialEq)]
pub struct DelayConfig {
    /// Shape of the inference time's distribution.
    pub shape: LatencyShape,
    /// Factor on the inference time (before stalls), e.g. a method's extra computation
    /// per chunk; 1 for plain sampling.
    pub inference_factor: f64,
    /// Median inference time, µs.
    pub inference_median_us: u64,
    /// Standard deviation of the logarithm of the inference time.
    pub inference_log_sigma: f64,
    /// Probability that a chunk is late (a stall on the policy host).
    pub late_probability: f64,
    /// Smallest extra delay of a late chunk, µs.
    pub late_extra_min_us: u64,
    /// Largest extra delay of a late chunk, µs.
    pub late_extra_max_us: u64,
    /// Requests answered slowly at start-up (model warm-up).
    pub cold_start_requests: u32,
    /// Extra delay of a cold-start request, µs.
    pub cold_start_extra_us: u64,
    /// Fixed latency of each network leg (capture to server, server to controller), µs.
    pub network_latency_us: u64,
    /// Mean of the exponential jitter added to each leg, µs.
    pub network_jitter_mean_us: u64,
}

impl Default for DelayConfig {
    /// Median end-to-end delay near 8 frames of 100 ms (the paper's d_est).
    fn default() -> Self {
        DelayConfig {
            shape: LatencyShape::LogNormal,
            inference_factor: 1.0,
            inference_median_us: 760_000,
            inference_log_sigma: 0.12,
            late_probability: 0.03,
            late_extra_min_us: 300_000,
            late_extra_max_us: 1_200_000,
            cold_start_requests: 2,
            cold_start_extra_us: 1_500_000,
            network_latency_us: 15_000,
            network_jitter_mean_us: 4_000,
        }
    }
}

/// Why a [`DelayConfig`] is unusable.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum DelayConfigError {
    /// `inference_log_sigma` is negative or not finite.
    #[error("inference log sigma negative or not finite")]
    Sigma,
    /// `late_probability` is outside `[0, 1]`.
    #[error("late probability outside [0, 1]")]
    Probability,
    /// `late_extra_min_us > late_extra_max_us`.
    #[error("late extra minimum above maximum")]
    LateRange,
    /// `inference_factor` is not a finite positive number.
    #[error("inference factor not a finite positive number")]
    Factor,
}

/// One drawn delay, by part.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Delay {
    /// Capture to policy host, µs.
    pub uplink_us: u64,
    /// Inference, including any stall or cold start, µs.
    pub inference_us: u64,
    /// Policy host to controller, µs.
    pub downlink_us: u64,
    /// `true` if this chunk hit a stall.
    pub late: bool,
}

impl Delay {
    /// End-to-end delay from observation to arrival, µs.
    #[must_use]
    pub fn total_us(&self) -> u64 {
        self.uplink_us
            .saturating_add(self.inference_us)
            .saturating_add(self.downlink_us)
    }
}

/// The seeded delay model.
#[derive(Clone, Debug)]
pub struct DelayModel {
    config: DelayConfig,
    seed: u64,
    answered: u32,
}

impl DelayModel {
    /// A model drawing from `config` with `seed`.
    ///
    /// # Errors
    /// See [`DelayConfigError`].
    pub fn new(config: DelayConfig, seed: u64) -> Result<Self, DelayConfigError> {
        if !(config.inference_log_sigma.is_finite() && config.inference_log_sigma >= 0.0) {
            return Err(DelayConfigError::Sigma);
        }
        if !(0.0..=1.0).contains(&config.late_probability) {
            return Err(DelayConfigError::Probability);
        }
        if config.late_extra_min_us > config.late_extra_max_us {
            return Err(DelayConfigError::LateRange);
        }
        if !(config.inference_factor.is_finite() && config.inference_factor > 0.0) {
            return Err(DelayConfigError::Factor);
        }
        Ok(DelayModel {
            config,
            seed,
            answered: 0,
        })
    }

    /// The configuration.
    #[must_use]
    pub fn config(&self) -> &DelayConfig {
        &self.config
    }

    /// The delay of `request_id` without counting it toward the cold start.
    #[must_use]
    pub fn peek(&self, request_id: u32) -> Delay {
        let c = &self.config;
        // Stream 2³² + id keeps these draws apart from the chunk streams.
        let mut rng = rng_for(self.seed, (1u64 << 32) | u64::from(request_id));
        let z = standard_normal(&mut rng);
        let median = c.inference_median_us as f64 * c.inference_factor;
        let sigma = c.inference_log_sigma;
        let (inference, late_p) = match c.shape {
            LatencyShape::LogNormal | LatencyShape::Spike => {
                (median * (sigma * z).exp(), c.late_probability)
            }
            LatencyShape::Fixed => (median, 0.0),
            LatencyShape::Normal => ((median * (1.0 + sigma * z)).max(0.0), c.late_probability),
            LatencyShape::HeavyTail => (
                median * (3.0 * sigma * z).exp(),
                (3.0 * c.late_probability).min(1.0),
            ),
        };
        let u: f64 = rng.gen();
        let late = match c.shape {
            LatencyShape::Spike => SPIKE_REQUESTS.contains(&request_id),
            _ => u < late_p,
        };
        let extra = match c.shape {
            LatencyShape::Spike if late => c.late_extra_max_us,
            _ if late => rng.gen_range(c.late_extra_min_us..=c.late_extra_max_us),
            _ => 0,
        };
        let leg = |rng: &mut rand_chacha::ChaCha8Rng| {
            let u: f64 = rng.gen();
            let jitter = -(c.network_jitter_mean_us as f64) * (1.0 - u).ln();
            c.network_latency_us.saturating_add(to_us(jitter))
        };
        let uplink_us = leg(&mut rng);
        let downlink_us = leg(&mut rng);
        Delay {
            uplink_us,
            inference_us: to_us(inference).saturating_add(extra),
            downlink_us,
            late,
        }
    }

    /// The delay of the next answered request, `request_id`; the first
    /// `cold_start_requests` calls add the cold-start extra.
    pub fn draw(&mut self, request_id: u32) -> Delay {
        let mut d = self.peek(request_id);
        if self.answered < self.config.cold_start_requests {
            d.inference_us = d
                .inference_us
                .saturating_add(self.config.cold_start_extra_us);
        }
        self.answered = self.answered.saturating_add(1);
        d
    }

    /// [`DelayModel::draw`]'s end-to-end delay, µs.
    pub fn delay_us(&mut self, request_id: u32) -> u64 {
        self.draw(request_id).total_us()
    }
}

/// A non-negative finite time in µs, rounded; anything else saturates.
fn to_us(x: f64) -> u64 {
    if x.is_finite() && x > 0.0 {
        // `as` saturates at u64::MAX for huge values.
        x.round() as u64
    } else {
        0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_near_eight_frames_with_heavy_tail() {
        let m = DelayModel::new(DelayConfig::default(), 17).unwrap();
        let mut d: Vec<u64> = (0..3000).map(|id| m.peek(id).total_us()).collect();
        d.sort_unstable();
        let median = d[d.len() / 2] as f64 / 100_000.0;
        let p95 = d[d.len() * 95 / 100] as f64 / 100_000.0;
        let p99 = d[d.len() * 99 / 100] as f64 / 100_000.0;
        assert!((7.5..8.5).contains(&median), "median {median} frames");
        assert!(p95 > median + 1.5, "p95 {p95}");
        assert!(p99 > 11.0, "p99 {p99}");
        let late = (0..3000).filter(|&id| m.peek(id).late).count();
        assert!((50..130).contains(&late), "late {late}");
    }

    fn inference(shape: LatencyShape, factor: f64) -> Vec<u64> {
        let m = DelayModel::new(
            DelayConfig {
                shape,
                inference_factor: factor,
                cold_start_requests: 0,
                ..DelayConfig::default()
            },
            11,
        )
        .unwrap();
        (0..400).map(|id| m.peek(id).inference_us).collect()
    }

    fn spread(xs: &[u64]) -> f64 {
        let logs: Vec<f64> = xs.iter().map(|x| (*x as f64).ln()).collect();
        let mean = logs.iter().sum::<f64>() / logs.len() as f64;
        (logs.iter().map(|l| (l - mean).powi(2)).sum::<f64>() / logs.len() as f64).sqrt()
    }

    #[test]
    fn latency_shapes() {
        let median = DelayConfig::default().inference_median_us;
        // Fixed: the median, every time, scaled by the factor.
        assert!(inference(LatencyShape::Fixed, 1.0)
            .iter()
            .all(|x| *x == median));
        assert!(inference(LatencyShape::Fixed, 1.5)
            .iter()
            .all(|x| *x == median * 3 / 2));
        // The factor scales the log-normal draws, stalls aside.
        let one = inference(LatencyShape::LogNormal, 1.0);
        let two = inference(LatencyShape::LogNormal, 2.0);
        let doubled = one
            .iter()
            .zip(&two)
            .filter(|(a, b)| (**b as f64 / **a as f64 - 2.0).abs() < 1e-3);
        assert!(doubled.count() > 360);
        // Heavy tail: three times the spread of the log.
        let heavy = inference(LatencyShape::HeavyTail, 1.0);
        assert!(spread(&heavy) > 2.0 * spread(&one));
        // Spike: requests 20..30 take the longest stall on top, the others none.
        let spike = inference(LatencyShape::Spike, 1.0);
        let extra = DelayConfig::default().late_extra_max_us;
        for (id, x) in spike.iter().enumerate() {
            if (20..30).contains(&id) {
                assert!(*x > extra, "request {id}: {x}");
            } else {
                assert!(*x < median * 2, "request {id}: {x}");
            }
        }
        // Normal: centred on the median.
        let normal = inference(LatencyShape::Normal, 1.0);
        let mut sorted = normal.clone();
        sorted.sort_unstable();
        let mid = sorted[200] as f64;
        assert!((mid / median as f64 - 1.0).abs() < 0.03, "{mid}");
        assert_eq!(
            LatencyShape::from_name("heavy"),
            Some(LatencyShape::HeavyTail)
        );
        assert_eq!(LatencyShape::from_name("gauss"), None);
        let bad = DelayConfig {
            inference_factor: 0.0,
            ..DelayConfig::default()
        };
        assert_eq!(
            DelayModel::new(bad, 1).unwrap_err(),
            DelayConfigError::Factor
        );
    }

    #[test]
    fn deterministic_and_order_independent() {
        let a = DelayModel::new(DelayConfig::default(), 5).unwrap();
        let b = DelayModel::new(DelayConfig::default(), 5).unwrap();
        let c = DelayModel::new(DelayConfig::default(), 6).unwrap();
        assert_eq!(a.peek(10), b.peek(10));
        let _ = b.peek(3);
        assert_eq!(a.peek(11), b.peek(11));
        assert_ne!(a.peek(10), c.peek(10));
    }

    #[test]
    fn cold_start_then_warm() {
        let mut m = DelayModel::new(DelayConfig::default(), 1).unwrap();
        let warm = m.peek(0).total_us();
        assert_eq!(m.delay_us(0), warm + 1_500_000);
        let _ = m.delay_us(1);
        assert_eq!(m.delay_us(2), m.peek(2).total_us());
    }

    #[test]
    fn config_errors_and_parts() {
        let late_probability = DelayConfig {
            late_probability: 1.5,
            ..DelayConfig::default()
        };
        let late_range = DelayConfig {
            late_extra_min_us: 2,
            late_extra_max_us: 1,
            ..DelayConfig::default()
        };
        for (bad, want) in [
            (late_probability, DelayConfigError::Probability),
            (late_range, DelayConfigError::LateRange),
        ] {
            assert_eq!(DelayModel::new(bad, 0).unwrap_err(), want);
        }
        let d = Delay {
            uplink_us: 1,
            inference_us: 2,
            downlink_us: 3,
            late: false,
        };
        assert_eq!(d.total_us(), 6);
        // Network legs are never shorter than the fixed latency.
        let m = DelayModel::new(DelayConfig::default(), 2).unwrap();
        assert!((0..200).all(|i| m.peek(i).uplink_us >= 15_000));
    }
}
