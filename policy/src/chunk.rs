//! The plain data exchanged between the controller and a policy: requests and chunks.

use crate::weights::Schedule;

/// The RTC guidance cap β used when nothing else is configured (docs/design.md §2).
pub const DEFAULT_BETA: f64 = 5.0;

/// A chunk of `h` frames × `dof` actions predicted from the observation taken at `t_obs_us`.
///
/// Frame `j` is the target for `t_obs_us + j·Δ`.
#[derive(Clone, Debug, PartialEq)]
pub struct Chunk {
    /// Observation time in the controller's clock, µs.
    pub t_obs_us: u64,
    /// Frames in the chunk.
    pub h: usize,
    /// Actions per frame.
    pub dof: usize,
    /// `h·dof` values, frame-major: frame `j`, DoF `d` at `j·dof + d`.
    pub frames: Vec<f64>,
    /// The committed plan was ruled out by the observation and ignored
    /// ([`crate::divergence`]): the chunk goes out marked diverged.
    pub diverged: bool,
    /// The committed plan's clearance from the obstacles the observation shows, m, when
    /// it was checked ([`crate::divergence::clearance`]).
    pub clearance_m: Option<f64>,
}

impl Chunk {
    /// Frame `j` (`dof` values), or `None` beyond the chunk.
    #[must_use]
    pub fn frame(&self, j: usize) -> Option<&[f64]> {
        let lo = j.checked_mul(self.dof)?;
        self.frames.get(lo..lo.checked_add(self.dof)?)
    }

    /// The value of DoF `d` at frame `j`, or `None` out of range.
    #[must_use]
    pub fn get(&self, j: usize, d: usize) -> Option<f64> {
        if d >= self.dof {
            return None;
        }
        self.frames
            .get(j.checked_mul(self.dof)?.checked_add(d)?)
            .copied()
    }

    /// `true` if the shape fields agree with the data and every value is finite.
    #[must_use]
    pub fn is_well_formed(&self) -> bool {
        self.h.checked_mul(self.dof) == Some(self.frames.len())
            && self.frames.iter().all(|x| x.is_finite())
    }
}

/// How the policy reconciles the new chunk with the committed plan while denoising.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub enum DenoiseMethod {
    /// Plain sampling; the committed plan is ignored.
    #[default]
    None,
    /// At every step the predicted clean chunk is blended with the committed plan by `w`.
    Simple,
    /// Real-time chunking: velocity guidance toward the committed plan, capped by `beta`.
    Infer {
        /// Guidance cap β (docs/design.md §2: 5 by default).
        beta: f64,
    },
    /// Prefix conditioning: the delay region is the committed plan, the rest is sampled
    /// from the model conditioned on it.
    Train,
}

impl DenoiseMethod {
    /// `Infer` with the default β.
    pub const INFER: DenoiseMethod = DenoiseMethod::Infer { beta: DEFAULT_BETA };

    /// Plain sampling, then the three guided methods (`Infer` with the default β).
    pub const ALL: [DenoiseMethod; 4] = [
        DenoiseMethod::None,
        DenoiseMethod::Simple,
        DenoiseMethod::INFER,
        DenoiseMethod::Train,
    ];

    /// What the policy does for a request of `method`: plain sampling for the
    /// controller-side methods, `beta` the guidance cap of `infer`.
    #[must_use]
    pub const fn of(method: seam_link_protocol::Method, beta: f64) -> DenoiseMethod {
        use seam_link_protocol::Method as M;
        match method {
            M::Sync | M::Async | M::AsyncBlend => DenoiseMethod::None,
            M::Simple => DenoiseMethod::Simple,
            M::Infer => DenoiseMethod::Infer { beta },
            M::Train => DenoiseMethod::Train,
        }
    }

    /// The weight schedule the controller pairs with this method by default.
    #[must_use]
    pub const fn default_schedule(self) -> Schedule {
        match self {
            DenoiseMethod::None => Schedule::Ones,
            DenoiseMethod::Simple => Schedule::Linear,
            DenoiseMethod::Infer { .. } => Schedule::Exp,
            DenoiseMethod::Train => Schedule::Step,
        }
    }
}

/// A request for the next chunk (controller → policy).
#[derive(Clone, Debug, PartialEq)]
pub struct ChunkRequest {
    /// Request id, echoed by the link layer with the chunk.
    pub request_id: u32,
    /// Observation time in the controller's clock, µs.
    pub t_obs_us: u64,
    /// Robot state at `t_obs_us`, one value per DoF.
    pub state: Vec<f64>,
    /// Delay in frames the controller plans with.
    pub d_est: usize,
    /// Execution horizon in frames.
    pub s: usize,
    /// Frames wanted in the chunk.
    pub h: usize,
    /// Committed plan over frames `[0, h − s)` of the new chunk, frame-major; it may be
    /// shorter (whole frames) or empty when there is no committed plan.
    pub prefix: Vec<f64>,
    /// Weight of the committed plan per frame (`h` values, or empty for all zero).
    pub weights: Vec<f64>,
    /// Method to apply while denoising.
    pub method: DenoiseMethod,
}

/// Why a [`ChunkRequest`] cannot be answered.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum RequestError {
    /// `state` does not have one value per DoF of the policy.
    #[error("state length differs from the policy's DoF count")]
    StateLength,
    /// `h` differs from the policy's chunk length, or is zero.
    #[error("chunk length differs from the policy's")]
    Horizon,
    /// `prefix` is not a whole number of frames, or is longer than `h` frames.
    #[error("prefix is not a whole number of frames within h")]
    PrefixLength,
    /// `weights` is neither empty nor `h` long.
    #[error("weights are neither empty nor h long")]
    WeightsLength,
    /// A state, prefix or weight value is not finite, a weight lies outside `[0, 1]`, or
    /// `beta` is negative or not finite.
    #[error("non-finite or out-of-range value in the request")]
    NonFinite,
}

impl ChunkRequest {
    /// Checks the request against a policy producing `h × dof` chunks.
    ///
    /// # Errors
    /// The first [`RequestError`] that applies.
    pub fn validate(&self, h: usize, dof: usize) -> Result<(), RequestError> {
        if self.state.len() != dof {
            return Err(RequestError::StateLength);
        }
        if self.h != h || h == 0 {
            return Err(RequestError::Horizon);
        }
        if dof == 0 || !self.prefix.len().is_multiple_of(dof) || self.prefix.len() / dof > h {
            return Err(RequestError::PrefixLength);
        }
        if !self.weights.is_empty() && self.weights.len() != h {
            return Err(RequestError::WeightsLength);
        }
        let finite = self.state.iter().chain(&self.prefix).all(|x| x.is_finite());
        let weights_ok = self
            .weights
            .iter()
            .all(|w| w.is_finite() && (0.0..=1.0).contains(w));
        let beta_ok = match self.method {
            DenoiseMethod::Infer { beta } => beta.is_finite() && beta >= 0.0,
            _ => true,
        };
        if !(finite && weights_ok && beta_ok) {
            return Err(RequestError::NonFinite);
        }
        Ok(())
    }

    /// Frames of committed plan the request carries.
    #[must_use]
    pub fn prefix_frames(&self) -> usize {
        self.prefix.len().checked_div(self.state.len()).unwrap_or(0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request() -> ChunkRequest {
        ChunkRequest {
            request_id: 7,
            t_obs_us: 1_000_000,
            state: vec![0.1, -0.2],
            d_est: 1,
            s: 1,
            h: 3,
            prefix: vec![0.1, -0.2, 0.15, -0.25],
            weights: vec![1.0, 0.5, 0.0],
            method: DenoiseMethod::Simple,
        }
    }

    #[test]
    fn chunk_accessors() {
        let c = Chunk {
            t_obs_us: 5,
            h: 2,
            dof: 3,
            frames: vec![0.0, 1.0, 2.0, 10.0, 11.0, 12.0],
            diverged: false,
            clearance_m: None,
        };
        assert_eq!(c.frame(1), Some(&[10.0, 11.0, 12.0][..]));
        assert_eq!(c.frame(2), None);
        assert_eq!(c.get(1, 2), Some(12.0));
        assert_eq!(c.get(0, 3), None);
        assert!(c.is_well_formed());
        let bad = Chunk {
            frames: vec![0.0, f64::NAN, 2.0, 10.0, 11.0, 12.0],
            ..c.clone()
        };
        assert!(!bad.is_well_formed());
    }

    #[test]
    fn validate_accepts_and_rejects() {
        let r = request();
        assert_eq!(r.validate(3, 2), Ok(()));
        assert_eq!(r.prefix_frames(), 2);
        assert_eq!(r.validate(3, 3), Err(RequestError::StateLength));
        assert_eq!(r.validate(4, 2), Err(RequestError::Horizon));
        let mut p = request();
        p.prefix.push(0.3);
        assert_eq!(p.validate(3, 2), Err(RequestError::PrefixLength));
        let mut w = request();
        w.weights.pop();
        assert_eq!(w.validate(3, 2), Err(RequestError::WeightsLength));
        let mut n = request();
        n.prefix[1] = f64::INFINITY;
        assert_eq!(n.validate(3, 2), Err(RequestError::NonFinite));
        let mut o = request();
        o.weights[0] = 1.5;
        assert_eq!(o.validate(3, 2), Err(RequestError::NonFinite));
        let mut b = request();
        b.method = DenoiseMethod::Infer { beta: -1.0 };
        assert_eq!(b.validate(3, 2), Err(RequestError::NonFinite));
    }

    #[test]
    fn default_schedules() {
        assert_eq!(DenoiseMethod::Train.default_schedule(), Schedule::Step);
        assert_eq!(DenoiseMethod::INFER.default_schedule(), Schedule::Exp);
        assert_eq!(DenoiseMethod::INFER, DenoiseMethod::Infer { beta: 5.0 });
    }
}
