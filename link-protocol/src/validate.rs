//! Shape and value validation of decoded messages against the robot configuration.

use core::fmt;

use seam_hal::Duration;

use crate::message::{Chunk, Hello, InferenceRequest, Message, Telemetry};
use crate::{MAX_DOF, MAX_H};

/// The configuration a receiver checks messages against.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LinkConfig {
    dof: u8,
    h: u8,
    lower: [f32; MAX_DOF],
    upper: [f32; MAX_DOF],
    margin: f32,
    /// How long a partly received fragmented message is kept before it is dropped.
    pub reassembly_timeout: Duration,
}

/// Why a [`LinkConfig`] could not be built.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConfigError {
    /// DoF is 0 or above [`MAX_DOF`], or H is 0 or above [`MAX_H`].
    BadShape,
    /// The limit slices are not `dof` long, a limit is NaN, a lower limit exceeds its
    /// upper limit, or the margin is negative or not finite.
    BadLimits,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            ConfigError::BadShape => "dof or H out of range",
            ConfigError::BadLimits => "invalid position limits or margin",
        })
    }
}

impl core::error::Error for ConfigError {}

/// Why a decoded message was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ValidationError {
    /// DoF, H or a count does not match the configuration or the other fields.
    WrongShape,
    /// A float is NaN or infinite.
    NonFinite,
    /// A position is outside its limits ± margin, or a weight outside `[0, 1]`.
    OutOfLimits,
}

impl fmt::Display for ValidationError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            ValidationError::WrongShape => "shape does not match the configuration",
            ValidationError::NonFinite => "non-finite value",
            ValidationError::OutOfLimits => "value outside its limits",
        })
    }
}

impl core::error::Error for ValidationError {}

impl LinkConfig {
    /// A configuration for `dof` degrees of freedom and `h` frames per chunk, with no
    /// position limits (any finite position passes) and a 50 ms reassembly timeout.
    pub fn new(dof: u8, h: u8) -> Result<Self, ConfigError> {
        if dof == 0 || usize::from(dof) > MAX_DOF || h == 0 || usize::from(h) > MAX_H {
            return Err(ConfigError::BadShape);
        }
        Ok(LinkConfig {
            dof,
            h,
            lower: [f32::NEG_INFINITY; MAX_DOF],
            upper: [f32::INFINITY; MAX_DOF],
            margin: 0.0,
            reassembly_timeout: Duration::from_millis(50),
        })
    }

    /// The same configuration with per-DoF position limits: a position `p` of DoF `i`
    /// passes if `lower[i] − margin ≤ p ≤ upper[i] + margin`.
    pub fn with_limits(
        mut self,
        lower: &[f32],
        upper: &[f32],
        margin: f32,
    ) -> Result<Self, ConfigError> {
        let dof = usize::from(self.dof);
        if lower.len() != dof || upper.len() != dof || !margin.is_finite() || margin < 0.0 {
            return Err(ConfigError::BadLimits);
        }
        for (i, (lo, hi)) in lower.iter().zip(upper.iter()).enumerate() {
            if lo.is_nan() || hi.is_nan() || lo > hi {
                return Err(ConfigError::BadLimits);
            }
            if let (Some(l), Some(u)) = (self.lower.get_mut(i), self.upper.get_mut(i)) {
                *l = *lo;
                *u = *hi;
            }
        }
        self.margin = margin;
        Ok(self)
    }

    /// Degrees of freedom.
    #[must_use]
    pub fn dof(&self) -> u8 {
        self.dof
    }

    /// Frames per chunk.
    #[must_use]
    pub fn h(&self) -> u8 {
        self.h
    }

    /// Checks shape, then values, of `msg`.
    pub fn validate(&self, msg: &Message) -> Result<(), ValidationError> {
        match msg {
            Message::Hello(m) => self.hello(m),
            Message::InferenceRequest(m) => self.request(m),
            Message::Chunk(m) => self.chunk(m),
            Message::Telemetry(m) => telemetry(m),
            Message::TimeSyncRequest(_)
            | Message::TimeSyncReply(_)
            | Message::Status(_)
            | Message::Reject(_) => Ok(()),
        }
    }

    fn hello(&self, m: &Hello) -> Result<(), ValidationError> {
        // Whether it is this robot's (DoF, H, s, periods) is the handshake's to judge: a
        // Hello of another robot is answered with one that says so.
        if m.dof == 0 || m.h == 0 || m.s == 0 || m.s > m.h {
            return Err(ValidationError::WrongShape);
        }
        if m.servo_period_us == 0
            || m.frame_period_us == 0
            || !m.frame_period_us.is_multiple_of(m.servo_period_us)
        {
            return Err(ValidationError::OutOfLimits);
        }
        Ok(())
    }

    fn request(&self, m: &InferenceRequest) -> Result<(), ValidationError> {
        let dof = usize::from(self.dof);
        let h = usize::from(self.h);
        let overlap = h.saturating_sub(usize::from(m.s));
        let shape_ok = m.h == self.h
            && m.s >= 1
            && m.s <= m.h
            && m.d_est <= m.h
            && m.state.len() == dof
            && m.plan.len().is_multiple_of(dof)
            && m.plan.len() / dof <= overlap
            && (m.weights.len() == h || (m.weights.is_empty() && m.plan.is_empty()));
        if !shape_ok {
            return Err(ValidationError::WrongShape);
        }
        all_finite(&m.state)?;
        all_finite(&m.plan)?;
        all_finite(&m.weights)?;
        self.positions(&m.state)?;
        self.positions(&m.plan)?;
        if m.weights.iter().any(|w| !(0.0..=1.0).contains(w)) {
            return Err(ValidationError::OutOfLimits);
        }
        Ok(())
    }

    fn chunk(&self, m: &Chunk) -> Result<(), ValidationError> {
        let expected = usize::from(self.dof) * usize::from(self.h);
        if m.dof != self.dof || m.h != self.h || m.frames.len() != expected {
            return Err(ValidationError::WrongShape);
        }
        all_finite(&m.frames)?;
        self.positions(&m.frames)
    }

    /// Checks frame-major positions (`values[j·dof + i]`) against the limits of DoF `i`.
    fn positions(&self, values: &[f32]) -> Result<(), ValidationError> {
        let dof = usize::from(self.dof);
        for frame in values.chunks(dof) {
            for ((p, lo), hi) in frame.iter().zip(self.lower.iter()).zip(self.upper.iter()) {
                if *p < lo - self.margin || *p > hi + self.margin {
                    return Err(ValidationError::OutOfLimits);
                }
            }
        }
        Ok(())
    }
}

fn all_finite(values: &[f32]) -> Result<(), ValidationError> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(ValidationError::NonFinite)
    }
}

fn telemetry(m: &Telemetry) -> Result<(), ValidationError> {
    all_finite(&[m.d_median, m.d_p95, m.tracking_error_max])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::message::Method;

    fn cfg() -> LinkConfig {
        LinkConfig::new(2, 3)
            .unwrap()
            .with_limits(&[-1.0, 0.0], &[1.0, 2.0], 0.1)
            .unwrap()
    }

    fn chunk(frames: &[f32]) -> Message {
        Message::Chunk(Chunk {
            request_id: 1,
            t_obs_us: 0,
            dof: 2,
            h: 3,
            flags: 0,
            frames: heapless::Vec::from_slice(frames).unwrap(),
        })
    }

    #[test]
    fn config_refusals() {
        assert_eq!(LinkConfig::new(0, 3), Err(ConfigError::BadShape));
        assert_eq!(LinkConfig::new(33, 3), Err(ConfigError::BadShape));
        assert_eq!(LinkConfig::new(2, 33), Err(ConfigError::BadShape));
        let c = LinkConfig::new(2, 3).unwrap();
        assert_eq!(
            c.with_limits(&[0.0], &[1.0], 0.0),
            Err(ConfigError::BadLimits)
        );
        assert_eq!(
            c.with_limits(&[0.0, 2.0], &[1.0, 1.0], 0.0),
            Err(ConfigError::BadLimits)
        );
        assert_eq!(
            c.with_limits(&[0.0, 0.0], &[1.0, 1.0], -1.0),
            Err(ConfigError::BadLimits)
        );
    }

    #[test]
    fn chunk_limits_with_margin() {
        let c = cfg();
        assert_eq!(c.validate(&chunk(&[-1.1, 2.1, 0.0, 0.0, 1.0, 1.0])), Ok(()));
        assert_eq!(
            c.validate(&chunk(&[-1.2, 0.0, 0.0, 0.0, 0.0, 0.0])),
            Err(ValidationError::OutOfLimits)
        );
        // DoF 1 of frame 2 is below its lower limit 0 − 0.1.
        assert_eq!(
            c.validate(&chunk(&[0.0, 0.0, 0.0, 0.0, 0.0, -0.2])),
            Err(ValidationError::OutOfLimits)
        );
        assert_eq!(
            c.validate(&chunk(&[0.0, 0.0, f32::NAN, 0.0, 0.0, 0.0])),
            Err(ValidationError::NonFinite)
        );
        assert_eq!(
            c.validate(&chunk(&[0.0, 0.0, 0.0, 0.0, 0.0])),
            Err(ValidationError::WrongShape)
        );
    }

    #[test]
    fn request_shape() {
        let c = cfg();
        let mut r = InferenceRequest {
            request_id: 1,
            t_obs_us: 0,
            d_est: 1,
            s: 1,
            h: 3,
            method: Method::Infer,
            state: heapless::Vec::from_slice(&[0.0, 1.0]).unwrap(),
            plan: heapless::Vec::from_slice(&[0.0, 1.0, 0.5, 1.5]).unwrap(),
            weights: heapless::Vec::from_slice(&[1.0, 0.5, 0.0]).unwrap(),
        };
        assert_eq!(c.validate(&Message::InferenceRequest(r.clone())), Ok(()));
        r.s = 2; // overlap is now one frame, the plan has two
        assert_eq!(
            c.validate(&Message::InferenceRequest(r.clone())),
            Err(ValidationError::WrongShape)
        );
        r.s = 1;
        r.weights[1] = 1.5;
        assert_eq!(
            c.validate(&Message::InferenceRequest(r.clone())),
            Err(ValidationError::OutOfLimits)
        );
        r.weights[1] = f32::INFINITY;
        assert_eq!(
            c.validate(&Message::InferenceRequest(r)),
            Err(ValidationError::NonFinite)
        );
    }
}
