//! Chunk sources for the closed-loop simulation: [`ScriptedChunks`], a scripted source
//! without a model, and [`ReferenceChunks`], the reference world action model
//! ([`seam_policy::ReferencePolicy`]) configured for the robot, with the policy's delay
//! model. Both sit behind the simulated link ([`crate::linked`]).
//!
//! # The scripted source
//!
//! Chunks sample a smooth reference trajectory (a sum of sines per DoF, well inside every
//! joint's limits) at t_obs + j·Δ, plus a seeded per-chunk disagreement that grows along the
//! chunk (the way two predictions from different observations drift apart) and occasional
//! mode switches (a larger offset). For `simple`, `infer` and `train` the source honours the
//! committed plan the way an ideal policy-side method would: frames in the overlap are
//! w·plan + (1 − w)·prediction (exactly the plan where w = 1, as `train` fixes its prefix).
//!
//! The delay model: inference time log-normal around a median of d_est − 0.6 frames, a heavy
//! tail (5 % of chunks take an extra exponential 300 ms), occasional very late chunks (2 %,
//! +1.5 s, which the controller must discard as stale) and network jitter (0–10 ms).
// The simulated world indexes the per-DoF arrays it sized itself: a panic here ends a
// simulated run, and never reaches a robot.
#![allow(clippy::indexing_slicing)]

use crate::sim::{ChunkSource, Response};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use seam_controller::config::RobotConfig;
use seam_policy::{
    ChunkRequest, DelayConfig, DelayModel, ModelConfig, ReferencePolicy, RespondError,
};

#[derive(Clone, Debug)]
struct Wave {
    center: f64,
    terms: [(f64, f64, f64); 3], // amplitude, angular frequency, phase
    min: f64,
    max: f64,
    range: f64,
}

impl Wave {
    fn at(&self, t: f64) -> f64 {
        self.center
            + self
                .terms
                .iter()
                .map(|(a, w, p)| a * (w * t + p).sin())
                .sum::<f64>()
    }
}

/// The scripted source.
#[derive(Clone, Debug)]
pub struct ScriptedChunks {
    waves: Vec<Wave>,
    rng: ChaCha8Rng,
    h: usize,
    frame_s: f64,
    median_delay_s: f64,
    /// Relative size of the per-chunk disagreement (fraction of each joint's range).
    pub disagreement: f64,
    /// Probability that a chunk lands in another mode.
    pub mode_switch: f64,
}

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    // Box–Muller; u1 in (0, 1].
    let u1: f64 = 1.0 - rng.gen::<f64>();
    let u2: f64 = rng.gen::<f64>();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

impl ScriptedChunks {
    /// A source for `config`, seeded.
    #[must_use]
    pub fn new(config: &RobotConfig, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5ea3_c0de);
        let waves = config
            .joints()
            .map(|j| {
                let l = j.joint.limits;
                let range = l.max - l.min;
                let center = (l.min + l.max) / 2.0;
                let mut terms = [(0.0, 0.0, 0.0); 3];
                for (k, t) in terms.iter_mut().enumerate() {
                    let w: f64 = rng.gen_range(0.3..1.2) / (k as f64 + 1.0).sqrt();
                    // Keep the reference feasible with margin: velocity, acceleration and
                    // jerk of each term at most 1/6, 1/6, 1/6 of the limits.
                    let a = (0.12 * range)
                        .min(l.vmax / (6.0 * w))
                        .min(l.amax / (6.0 * w * w))
                        .min(l.jmax / (6.0 * w * w * w));
                    *t = (a, w, rng.gen_range(0.0..std::f64::consts::TAU));
                }
                Wave {
                    center,
                    terms,
                    min: l.min,
                    max: l.max,
                    range,
                }
            })
            .collect();
        ScriptedChunks {
            waves,
            rng,
            h: config.h,
            frame_s: 1.0 / f64::from(config.frame_hz),
            median_delay_s: (config.d_est as f64 - 0.6) / f64::from(config.frame_hz),
            disagreement: 0.01,
            mode_switch: 0.1,
        }
    }

    /// The reference trajectory of DoF `d` at `t` seconds.
    #[must_use]
    pub fn reference(&self, d: usize, t: f64) -> Option<f64> {
        self.waves.get(d).map(|w| w.at(t))
    }

    fn delay_s(&mut self) -> f64 {
        let mut d = self.median_delay_s * (0.08 * normal(&mut self.rng)).exp();
        if self.rng.gen_bool(0.05) {
            d += -0.3 * (1.0 - self.rng.gen::<f64>()).ln();
        }
        if self.rng.gen_bool(0.02) {
            d += 1.5;
        }
        d + self.rng.gen_range(0.0..0.010)
    }
}

impl ChunkSource for ScriptedChunks {
    fn respond(&mut self, req: &ChunkRequest) -> Option<Response> {
        let dof = self.waves.len();
        let t0 = req.t_obs_us as f64 * 1e-6;
        let big = self.rng.gen_bool(self.mode_switch);
        let scale = if big { 5.0 } else { 1.0 } * self.disagreement;
        let offsets: Vec<f64> = self
            .waves
            .iter()
            .map(|w| scale * w.range * normal(&mut self.rng))
            .collect();
        let mut frames = Vec::with_capacity(self.h * dof);
        for j in 0..self.h {
            let grow = 0.3 + 0.7 * j as f64 / self.h as f64;
            for (d, w) in self.waves.iter().enumerate() {
                let mut x = w.at(t0 + j as f64 * self.frame_s) + offsets[d] * grow;
                let plan_frames = req.prefix.len() / dof.max(1);
                if j < plan_frames {
                    let wt = req.weights.get(j).copied().unwrap_or(0.0);
                    x = wt * req.prefix[j * dof + d] + (1.0 - wt) * x;
                }
                frames.push(x.clamp(w.min, w.max) as f32);
            }
        }
        let delay_us = (self.delay_s() * 1e6) as u64;
        Some(Response {
            request_id: req.request_id,
            t_obs_us: req.t_obs_us,
            frames,
            delay_us,
            diverged: false,
        })
    }
}

/// Euler steps of the reference policy unless told otherwise.
pub const DEFAULT_STEPS: usize = 10;

/// The policy's delay model for `robot`: [`DelayConfig::default`] with the median
/// inference time set so that the median end-to-end delay is d_est frames.
#[must_use]
pub fn delay_config(robot: &RobotConfig) -> DelayConfig {
    let d = DelayConfig::default();
    let legs = 2 * (d.network_latency_us + d.network_jitter_mean_us);
    let target = robot.d_est as u64 * robot.frame_period_us();
    DelayConfig {
        inference_median_us: target.saturating_sub(legs).max(1_000),
        ..d
    }
}

/// The reference world action model as a chunk source.
///
/// Every request is answered by [`ReferencePolicy::respond`] with a noise seed drawn from
/// (seed, request id), so a request's chunk does not depend on the order of requests; the
/// arrival delay comes from [`DelayModel`]. Positions are clamped to the joint limits (a
/// sample of the mixture can reach past them near the end of the range); clamps are
/// counted.
#[derive(Debug)]
pub struct ReferenceChunks {
    policy: ReferencePolicy,
    delay: DelayModel,
    seed: u64,
    lower: Vec<f64>,
    upper: Vec<f64>,
    /// Positions clamped to the limits so far.
    pub clamped: u64,
    /// Requests the model refused (malformed for it).
    pub refused: u64,
}

impl ReferenceChunks {
    /// The reference model for `robot` with `steps` Euler steps, seeded.
    ///
    /// # Errors
    /// A message if the model or the delay model refuses the configuration.
    pub fn new(robot: &RobotConfig, seed: u64, steps: usize) -> Result<Self, String> {
        let policy = ReferencePolicy::new(ModelConfig::for_robot(robot), steps)
            .map_err(|e| format!("reference model: {e}"))?;
        let delay =
            DelayModel::new(delay_config(robot), seed).map_err(|e| format!("delay model: {e}"))?;
        let (lower, upper) = robot
            .joints()
            .map(|j| (j.joint.limits.min, j.joint.limits.max))
            .unzip();
        Ok(ReferenceChunks {
            policy,
            delay,
            seed,
            lower,
            upper,
            clamped: 0,
            refused: 0,
        })
    }

    /// The model.
    #[must_use]
    pub fn policy(&self) -> &ReferencePolicy {
        &self.policy
    }

    /// The chunk answering `req` (no delay drawn), clamped to the limits.
    ///
    /// # Errors
    /// [`RespondError`] if the model cannot answer `req`.
    pub fn chunk(&mut self, req: &ChunkRequest) -> Result<seam_policy::Chunk, RespondError> {
        let noise = self.seed.rotate_left(32) ^ u64::from(req.request_id);
        let mut c = self.policy.respond(req, noise)?;
        let dof = c.dof.max(1);
        for (i, x) in c.frames.iter_mut().enumerate() {
            let (lo, hi) = (self.lower[i % dof], self.upper[i % dof]);
            if *x < lo || *x > hi {
                self.clamped += 1;
                *x = x.clamp(lo, hi);
            }
        }
        Ok(c)
    }
}

impl ChunkSource for ReferenceChunks {
    fn respond(&mut self, req: &ChunkRequest) -> Option<Response> {
        let Ok(c) = self.chunk(req) else {
            self.refused += 1;
            return None;
        };
        Some(Response {
            request_id: req.request_id,
            t_obs_us: c.t_obs_us,
            frames: c.frames.iter().map(|x| *x as f32).collect(),
            delay_us: self.delay.delay_us(req.request_id),
            diverged: c.diverged,
        })
    }
}

/// Which source `seam sim` uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SourceKind {
    /// [`ScriptedChunks`].
    Scripted,
    /// [`ReferenceChunks`].
    Reference,
}

impl SourceKind {
    /// Parses a command-line name (`scripted`, `reference`).
    #[must_use]
    pub fn from_name(s: &str) -> Option<Self> {
        match s {
            "scripted" => Some(SourceKind::Scripted),
            "reference" => Some(SourceKind::Reference),
            _ => None,
        }
    }

    /// The name on the command line.
    #[must_use]
    pub const fn as_str(self) -> &'static str {
        match self {
            SourceKind::Scripted => "scripted",
            SourceKind::Reference => "reference",
        }
    }

    /// A fresh source of this kind for `robot`, seeded.
    ///
    /// # Errors
    /// A message if the reference model refuses the robot.
    pub fn build(self, robot: &RobotConfig, seed: u64) -> Result<Box<dyn ChunkSource>, String> {
        Ok(match self {
            SourceKind::Scripted => Box::new(ScriptedChunks::new(robot, seed)),
            SourceKind::Reference => Box::new(ReferenceChunks::new(robot, seed, DEFAULT_STEPS)?),
        })
    }
}
