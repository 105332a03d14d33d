//! A scripted chunk source for closed-loop simulation: chunks cut from a smooth reference
//! trajectory, with seeded per-chunk disagreement and a seeded arrival delay.
//!
//! The reference of DoF `d` is `q_d(t) = c_d + A·h_d·Σₘ aₘ·sin(ωₘ,d·t + φₘ,d)` (centre `c_d`,
//! half-range `h_d`, `Σ aₘ = 1`, so it stays inside the range). Frame `j` of a chunk observed
//! at `t_obs` is `q(t_obs + j·Δ)` plus the chunk's error: a constant offset, a drift growing
//! linearly over the chunk and, occasionally, a mode switch that eases in a larger offset
//! over the first half of the chunk. Values are clamped to the range.
//!
//! The source has no denoiser, so the policy-side methods act in their deterministic
//! (point-mass) limit: `simple` returns `w·Y + (1 − w)·x` (exactly what blending at every
//! step yields for a point mass), `infer` is treated the same way (the strong-guidance
//! limit), and `train` keeps the prefix in the delay region and continues with the chunk
//! conditioned on it under a squared-exponential prior of the configured length scale, so
//! there is no step at the seam. [`ReferencePolicy`](crate::model::ReferencePolicy) is the
//! source on which the methods differ by construction.

use core::fmt;

use nalgebra::{Cholesky, DMatrix, DVector};
use rand::Rng;

use crate::chunk::{Chunk, ChunkRequest, DenoiseMethod, RequestError};
use crate::delay::DelayModel;
use crate::noise::{rng_for, standard_normal};

/// Parameters of [`ScriptedSource`].
#[derive(Clone, Debug, PartialEq)]
pub struct ScriptConfig {
    /// Frames per chunk `H`.
    pub frames: usize,
    /// Frame period `Δ`, µs.
    pub frame_period_us: u64,
    /// `(lower, upper)` position range per DoF.
    pub ranges: Vec<(f64, f64)>,
    /// Sines per DoF.
    pub harmonics: usize,
    /// Period of the slowest sine, s.
    pub base_period_s: f64,
    /// Fraction `A` of the half-range the reference may use.
    pub amplitude: f64,
    /// Standard deviation of a chunk's constant offset, fraction of the range.
    pub offset_std: f64,
    /// Standard deviation of a chunk's drift at its last frame, fraction of the range.
    pub drift_std: f64,
    /// Probability that a chunk switches mode.
    pub mode_switch_probability: f64,
    /// Size of a mode switch, fraction of the range (sign drawn per DoF).
    pub mode_offset: f64,
    /// Length scale of the prior used to continue a `train` prefix, frames.
    pub length_scale_frames: f64,
}

impl ScriptConfig {
    /// The default robot of [`ModelConfig::default_robot`](crate::model::ModelConfig::default_robot):
    /// 20 DoF, `H = 24` at 10 Hz.
    #[must_use]
    pub fn default_robot() -> Self {
        let mut ranges = Vec::new();
        ranges.extend(core::iter::repeat_n((-2.5, 2.5), 14));
        ranges.extend(core::iter::repeat_n((-0.5, 0.5), 2));
        ranges.extend(core::iter::repeat_n((-1.0, 1.0), 2));
        ranges.extend(core::iter::repeat_n((0.0, 1.0), 2));
        ScriptConfig {
            frames: 24,
            frame_period_us: 100_000,
            ranges,
            harmonics: 3,
            base_period_s: 8.0,
            amplitude: 0.5,
            offset_std: 0.002,
            drift_std: 0.004,
            mode_switch_probability: 0.1,
            mode_offset: 0.02,
            length_scale_frames: 4.0,
        }
    }
}

/// Why a [`ScriptConfig`] is unusable.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ScriptConfigError {
    /// No frames, no DoFs or no harmonics.
    Empty,
    /// A range is empty or not finite.
    Range,
    /// A period, amplitude, spread, probability or length scale is out of range.
    Parameter,
}

impl fmt::Display for ScriptConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            ScriptConfigError::Empty => "script has no frames, DoFs or harmonics",
            ScriptConfigError::Range => "empty or non-finite position range",
            ScriptConfigError::Parameter => "script parameter out of range",
        })
    }
}

impl core::error::Error for ScriptConfigError {}

/// One sine of the reference.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Sine {
    weight: f64,
    omega: f64,
    phase: f64,
}

/// The scripted source.
#[derive(Clone, Debug)]
pub struct ScriptedSource {
    config: ScriptConfig,
    seed: u64,
    /// `harmonics` sines per DoF, DoF-major.
    sines: Vec<Sine>,
    delay: DelayModel,
}

impl ScriptedSource {
    /// A source drawing its reference and chunk errors from `seed` and its delays from
    /// `delay`.
    ///
    /// # Errors
    /// See [`ScriptConfigError`].
    pub fn new(
        config: ScriptConfig,
        delay: DelayModel,
        seed: u64,
    ) -> Result<Self, ScriptConfigError> {
        if config.frames == 0 || config.ranges.is_empty() || config.harmonics == 0 {
            return Err(ScriptConfigError::Empty);
        }
        if config
            .ranges
            .iter()
            .any(|(lo, hi)| !(lo.is_finite() && hi.is_finite() && lo < hi))
        {
            return Err(ScriptConfigError::Range);
        }
        let nonneg = |x: f64| x.is_finite() && x >= 0.0;
        if !(config.base_period_s.is_finite()
            && config.base_period_s > 0.0
            && (0.0..=1.0).contains(&config.amplitude)
            && nonneg(config.offset_std)
            && nonneg(config.drift_std)
            && (0.0..=1.0).contains(&config.mode_switch_probability)
            && nonneg(config.mode_offset)
            && config.length_scale_frames.is_finite()
            && config.length_scale_frames > 0.0
            && config.frame_period_us > 0)
        {
            return Err(ScriptConfigError::Parameter);
        }
        let mut rng = rng_for(seed, u64::MAX);
        let mut sines = Vec::with_capacity(config.ranges.len() * config.harmonics);
        for _ in &config.ranges {
            let raw: Vec<f64> = (0..config.harmonics)
                .map(|m| 1.0 / (m as f64 + 1.0))
                .collect();
            let total: f64 = raw.iter().sum();
            for (m, w) in raw.iter().enumerate() {
                let stretch = rng.gen_range(0.8..1.25);
                sines.push(Sine {
                    weight: w / total,
                    omega: core::f64::consts::TAU * (m as f64 + 1.0)
                        / (config.base_period_s * stretch),
                    phase: rng.gen_range(0.0..core::f64::consts::TAU),
                });
            }
        }
        Ok(ScriptedSource {
            config,
            seed,
            sines,
            delay,
        })
    }

    /// The configuration.
    #[must_use]
    pub fn config(&self) -> &ScriptConfig {
        &self.config
    }

    /// DoFs per frame.
    #[must_use]
    pub fn dof(&self) -> usize {
        self.config.ranges.len()
    }

    /// The reference position of every DoF at `t_us`.
    #[must_use]
    pub fn reference(&self, t_us: u64) -> Vec<f64> {
        let t = t_us as f64 * 1e-6;
        self.config
            .ranges
            .iter()
            .zip(self.sines.chunks(self.config.harmonics))
            .map(|(&(lo, hi), sines)| {
                let s: f64 = sines
                    .iter()
                    .map(|s| s.weight * (s.omega * t + s.phase).sin())
                    .sum();
                0.5 * (lo + hi) + self.config.amplitude * 0.5 * (hi - lo) * s
            })
            .collect()
    }

    /// The chunk answering `req`, without a delay.
    ///
    /// # Errors
    /// [`RequestError`] if `req` does not fit this source.
    pub fn chunk(&self, req: &ChunkRequest) -> Result<Chunk, RequestError> {
        let c = &self.config;
        let (h, dof) = (c.frames, self.dof());
        req.validate(h, dof)?;
        let mut rng = rng_for(self.seed, u64::from(req.request_id));
        let offset: Vec<f64> = c
            .ranges
            .iter()
            .map(|(lo, hi)| c.offset_std * (hi - lo) * standard_normal(&mut rng))
            .collect();
        let drift: Vec<f64> = c
            .ranges
            .iter()
            .map(|(lo, hi)| c.drift_std * (hi - lo) * standard_normal(&mut rng))
            .collect();
        let switch = rng.gen::<f64>() < c.mode_switch_probability;
        let mode: Vec<f64> = c
            .ranges
            .iter()
            .map(|(lo, hi)| {
                let sign = if rng.gen::<bool>() { 1.0 } else { -1.0 };
                if switch {
                    sign * c.mode_offset * (hi - lo)
                } else {
                    0.0
                }
            })
            .collect();
        let span = (h.max(2) - 1) as f64;
        let mut frames = Vec::with_capacity(h * dof);
        for j in 0..h {
            let t = req
                .t_obs_us
                .saturating_add((j as u64).saturating_mul(c.frame_period_us));
            let ease = smoothstep((j as f64 / (0.5 * span)).min(1.0));
            for (d, q) in self.reference(t).into_iter().enumerate() {
                let (lo, hi) = c.ranges.get(d).copied().unwrap_or((q, q));
                let o = offset.get(d).copied().unwrap_or(0.0);
                let dr = drift.get(d).copied().unwrap_or(0.0) * j as f64 / span;
                let m = mode.get(d).copied().unwrap_or(0.0) * ease;
                frames.push((q + o + dr + m).clamp(lo, hi));
            }
        }
        self.apply_method(req, &mut frames);
        Ok(Chunk {
            t_obs_us: req.t_obs_us,
            h,
            dof,
            frames,
        })
    }

    /// The chunk answering `req` and its arrival delay after `t_obs`, µs.
    ///
    /// # Errors
    /// [`RequestError`] if `req` does not fit this source; no delay is drawn then.
    pub fn respond(&mut self, req: &ChunkRequest) -> Result<(Chunk, u64), RequestError> {
        let chunk = self.chunk(req)?;
        Ok((chunk, self.delay.delay_us(req.request_id)))
    }

    /// The delay model.
    #[must_use]
    pub fn delay_model(&self) -> &DelayModel {
        &self.delay
    }

    fn apply_method(&self, req: &ChunkRequest, frames: &mut [f64]) {
        let dof = self.dof();
        let pf = req.prefix_frames().min(self.config.frames);
        match req.method {
            DenoiseMethod::None => {}
            DenoiseMethod::Simple | DenoiseMethod::Infer { .. } => {
                for (j, (frame, plan)) in frames
                    .chunks_exact_mut(dof)
                    .zip(req.prefix.chunks_exact(dof))
                    .enumerate()
                {
                    let w = req.weights.get(j).copied().unwrap_or(0.0);
                    for (x, y) in frame.iter_mut().zip(plan) {
                        *x = w * y + (1.0 - w) * *x;
                    }
                }
            }
            DenoiseMethod::Train => {
                let p = req.d_est.min(pf);
                if p == 0 {
                    return;
                }
                let h = self.config.frames;
                let ell = self.config.length_scale_frames;
                let k = |i: usize, j: usize| {
                    let d = i as f64 - j as f64;
                    (-0.5 * d * d / (ell * ell)).exp()
                };
                let kaa = DMatrix::from_fn(p, p, |i, j| k(i, j) + if i == j { 1e-6 } else { 0.0 });
                let Some(chol) = Cholesky::new(kaa) else {
                    return;
                };
                let kba = DMatrix::from_fn(h - p, p, |i, j| k(i + p, j));
                for d in 0..dof {
                    let resid = DVector::from_iterator(
                        p,
                        (0..p).map(|j| {
                            let y = req.prefix.get(j * dof + d).copied().unwrap_or(0.0);
                            let x = frames.get(j * dof + d).copied().unwrap_or(0.0);
                            y - x
                        }),
                    );
                    let shift = &kba * chol.solve(&resid);
                    for j in 0..p {
                        if let (Some(x), Some(y)) =
                            (frames.get_mut(j * dof + d), req.prefix.get(j * dof + d))
                        {
                            *x = *y;
                        }
                    }
                    for (i, s) in shift.iter().enumerate() {
                        if let Some(x) = frames.get_mut((i + p) * dof + d) {
                            *x += s;
                        }
                    }
                }
            }
        }
    }
}

fn smoothstep(u: f64) -> f64 {
    u * u * (3.0 - 2.0 * u)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::delay::DelayConfig;
    use crate::weights::Schedule;

    fn source(seed: u64) -> ScriptedSource {
        let delay = DelayModel::new(DelayConfig::default(), seed).unwrap();
        ScriptedSource::new(ScriptConfig::default_robot(), delay, seed).unwrap()
    }

    fn request(id: u32, t_obs_us: u64, method: DenoiseMethod) -> ChunkRequest {
        ChunkRequest {
            request_id: id,
            t_obs_us,
            state: vec![0.0; 20],
            d_est: 8,
            s: 4,
            h: 24,
            prefix: Vec::new(),
            weights: Vec::new(),
            method,
        }
    }

    #[test]
    fn chunks_follow_the_reference_within_range() {
        let src = source(3);
        let chunk = src
            .chunk(&request(0, 2_000_000, DenoiseMethod::None))
            .unwrap();
        assert!(chunk.is_well_formed());
        let ranges = &src.config().ranges;
        for j in 0..24 {
            let q = src.reference(2_000_000 + j as u64 * 100_000);
            for d in 0..20 {
                let (lo, hi) = ranges[d];
                let x = chunk.get(j, d).unwrap();
                assert!((lo..=hi).contains(&x));
                // Offset + drift + mode: a few percent of the range at most.
                assert!((x - q[d]).abs() < 0.06 * (hi - lo), "frame {j} dof {d}");
            }
        }
    }

    #[test]
    fn reference_is_smooth() {
        let src = source(4);
        // Second difference at 4 ms stays tiny: the reference has bounded acceleration.
        for k in 1..500u64 {
            let a = src.reference((k - 1) * 4_000);
            let b = src.reference(k * 4_000);
            let c = src.reference((k + 1) * 4_000);
            for d in 0..20 {
                assert!((a[d] - 2.0 * b[d] + c[d]).abs() < 1e-3);
            }
        }
    }

    #[test]
    fn consecutive_chunks_disagree_a_little() {
        let src = source(5);
        let a = src.chunk(&request(1, 0, DenoiseMethod::None)).unwrap();
        let b = src
            .chunk(&request(2, 400_000, DenoiseMethod::None))
            .unwrap();
        // b's frame j lines up with a's frame j + 4.
        let diff: f64 = (0..20)
            .flat_map(|j| (0..20).map(move |d| (j, d)))
            .map(|(j, d)| (a.get(j + 4, d).unwrap() - b.get(j, d).unwrap()).abs())
            .sum::<f64>()
            / 400.0;
        assert!(diff > 1e-4 && diff < 0.2, "mean disagreement {diff}");
    }

    #[test]
    fn deterministic_per_seed() {
        let mut a = source(9);
        let mut b = source(9);
        let mut c = source(10);
        let r = request(3, 100_000, DenoiseMethod::None);
        let ra = a.respond(&r).unwrap();
        assert_eq!(ra, b.respond(&r).unwrap());
        assert_ne!(ra.0, c.respond(&r).unwrap().0);
    }

    #[test]
    fn methods_in_the_point_mass_limit() {
        let src = source(6);
        let prev = src.chunk(&request(1, 0, DenoiseMethod::None)).unwrap();
        let prefix = prev.frames[4 * 20..24 * 20].to_vec();
        let mut simple = request(2, 400_000, DenoiseMethod::Simple);
        simple.prefix = prefix.clone();
        simple.weights = crate::weights::weights(Schedule::Linear, 24, 4, 8);
        let raw = src
            .chunk(&request(2, 400_000, DenoiseMethod::None))
            .unwrap();
        let got = src.chunk(&simple).unwrap();
        for j in 0..24 {
            let w = simple.weights[j];
            for d in 0..20 {
                let want = if j < 20 {
                    w * prefix[j * 20 + d] + (1.0 - w) * raw.get(j, d).unwrap()
                } else {
                    raw.get(j, d).unwrap()
                };
                assert!((got.get(j, d).unwrap() - want).abs() < 1e-12);
            }
        }
        let mut train = simple.clone();
        train.method = DenoiseMethod::Train;
        let t = src.chunk(&train).unwrap();
        assert_eq!(&t.frames[..160], &prefix[..160]);
        // The continuation rejoins the raw chunk far from the seam.
        for d in 0..20 {
            assert!((t.get(23, d).unwrap() - raw.get(23, d).unwrap()).abs() < 1e-3);
        }
    }

    #[test]
    fn rejects_bad_requests_and_configs() {
        let mut src = source(1);
        let mut r = request(0, 0, DenoiseMethod::None);
        r.h = 10;
        assert_eq!(src.respond(&r), Err(RequestError::Horizon));
        let delay = DelayModel::new(DelayConfig::default(), 0).unwrap();
        let mut cfg = ScriptConfig::default_robot();
        cfg.ranges[3] = (1.0, 1.0);
        assert_eq!(
            ScriptedSource::new(cfg, delay.clone(), 0).unwrap_err(),
            ScriptConfigError::Range
        );
        let mut cfg = ScriptConfig::default_robot();
        cfg.mode_switch_probability = 2.0;
        assert_eq!(
            ScriptedSource::new(cfg, delay, 0).unwrap_err(),
            ScriptConfigError::Parameter
        );
    }
}
