//! Shape and value validation of decoded messages against the robot configuration, and
//! [`ValidChunk`], the one checked form of a chunk.
//!
//! A chunk is checked once, by [`LinkConfig::check_chunk`]: the receiver runs it on every
//! chunk it delivers ([`crate::Receiver::receive_checked`]), and whoever feeds a chunk to
//! a consumer by another way (a test, a fuzz target, a simulation) runs it too, since a
//! [`ValidChunk`] is made nowhere else. What it certifies, and against which
//! configuration, is in `docs/design.md` ("One check per chunk").

use seam_hal::Duration;

use crate::message::{Chunk, Hello, InferenceRequest, Message, RejectReason, Telemetry};
use crate::{MAX_DOF, MAX_H};

/// The configuration a receiver checks messages against.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LinkConfig {
    dof: u8,
    h: u8,
    lower: [f32; MAX_DOF],
    upper: [f32; MAX_DOF],
    margin: f32,
    /// A fingerprint of `dof`, `h`, the limits and the margin (FNV-1a over their bits, made
    /// once when the configuration is built): what a [`ValidChunk`] records of the check
    /// that made it. Not cryptographic: configurations are the integrator's, never the
    /// peer's, so only an accidental 64-bit collision could pass a chunk checked elsewhere.
    fingerprint: u64,
    /// How long a partly received fragmented message is kept before it is dropped.
    pub reassembly_timeout: Duration,
}

/// Why a [`LinkConfig`] could not be built.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ConfigError {
    /// DoF is 0 or above [`MAX_DOF`], or H is 0 or above [`MAX_H`].
    #[error("dof or H out of range")]
    BadShape,
    /// The limit slices are not `dof` long, a limit is NaN, a lower limit exceeds its
    /// upper limit, or the margin is negative or not finite.
    #[error("invalid position limits or margin")]
    BadLimits,
}

/// Why a decoded message was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ValidationError {
    /// DoF, H or a count does not match the configuration or the other fields.
    #[error("shape does not match the configuration")]
    WrongShape,
    /// A float is NaN or infinite.
    #[error("non-finite value")]
    NonFinite,
    /// A position is outside its limits ± margin, or a weight outside `[0, 1]`.
    #[error("value outside its limits")]
    OutOfLimits,
}

impl ValidationError {
    /// The reason to tell the peer.
    #[must_use]
    pub const fn reason(self) -> RejectReason {
        match self {
            ValidationError::WrongShape => RejectReason::WrongShape,
            ValidationError::NonFinite => RejectReason::NonFinite,
            ValidationError::OutOfLimits => RejectReason::OutOfLimits,
        }
    }
}

/// Why [`LinkConfig::check_chunk`] refused a chunk, and where.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum InvalidChunk {
    /// DoF or H differ from the configuration, or the positions are not H × DoF.
    #[error("chunk shape differs from the configuration")]
    WrongShape,
    /// A position is NaN or infinite (the first, frame-major).
    #[error("non-finite value at frame {frame}, dof {dof}")]
    NonFinite {
        /// The frame.
        frame: usize,
        /// The DoF.
        dof: usize,
    },
    /// A position lies beyond its DoF's limits ± the margin (the first, frame-major; only
    /// once every position is finite).
    #[error("value beyond position limits at frame {frame}, dof {dof}")]
    OutOfLimits {
        /// The frame.
        frame: usize,
        /// The DoF.
        dof: usize,
    },
}

impl InvalidChunk {
    /// The message-level error it is counted and told upstream as.
    #[must_use]
    pub const fn error(self) -> ValidationError {
        match self {
            InvalidChunk::WrongShape => ValidationError::WrongShape,
            InvalidChunk::NonFinite { .. } => ValidationError::NonFinite,
            InvalidChunk::OutOfLimits { .. } => ValidationError::OutOfLimits,
        }
    }
}

impl From<InvalidChunk> for ValidationError {
    fn from(e: InvalidChunk) -> Self {
        e.error()
    }
}

/// A chunk that passed [`LinkConfig::check_chunk`], made by nothing else: its DoF and H
/// are the configuration's, its H × DoF positions are finite and within the per-DoF limits
/// ± the margin of the configuration that checked it, which it records
/// ([`ValidChunk::checked_by`]). A consumer that requires its own limits (the controller's
/// scheduler: the robot's, no margin) takes it without looking at the positions again.
#[derive(Clone, Debug, PartialEq)]
pub struct ValidChunk {
    chunk: Chunk,
    fingerprint: u64,
}

impl ValidChunk {
    /// The chunk.
    #[must_use]
    pub const fn chunk(&self) -> &Chunk {
        &self.chunk
    }

    /// The chunk, for its fields (the certificate is gone with it).
    #[must_use]
    pub fn into_chunk(self) -> Chunk {
        self.chunk
    }

    /// Id of the request it answers.
    #[must_use]
    pub const fn request_id(&self) -> u32 {
        self.chunk.request_id
    }

    /// Observation time, the controller's clock, µs.
    #[must_use]
    pub const fn t_obs_us(&self) -> u64 {
        self.chunk.t_obs_us
    }

    /// Degrees of freedom per frame.
    #[must_use]
    pub const fn dof(&self) -> usize {
        self.chunk.dof as usize
    }

    /// Frames.
    #[must_use]
    pub const fn h(&self) -> usize {
        self.chunk.h as usize
    }

    /// The H × DoF positions, frame-major.
    #[must_use]
    pub fn frames(&self) -> &[f32] {
        &self.chunk.frames
    }

    /// `true` if the chunk is marked [`Chunk::DIVERGED`].
    #[must_use]
    pub const fn diverged(&self) -> bool {
        self.chunk.diverged()
    }

    /// `true` if `config`'s check made it, or one with the same DoF, H, limits and margin.
    #[must_use]
    pub fn checked_by(&self, config: &LinkConfig) -> bool {
        self.fingerprint == config.fingerprint
    }
}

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
            fingerprint: 0,
            reassembly_timeout: Duration::from_millis(50),
        }
        .fingerprinted())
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
        Ok(self.fingerprinted())
    }

    /// FNV-1a (64 bits) over DoF, H, the limits and the margin.
    fn fingerprinted(mut self) -> Self {
        const PRIME: u64 = 0x0000_0100_0000_01b3;
        let words = [
            u32::from(self.dof),
            u32::from(self.h),
            self.margin.to_bits(),
        ]
        .into_iter()
        .chain(
            self.lower
                .iter()
                .chain(self.upper.iter())
                .map(|v| v.to_bits()),
        );
        self.fingerprint = words
            .flat_map(u32::to_le_bytes)
            .fold(0xcbf2_9ce4_8422_2325, |h, b| {
                (h ^ u64::from(b)).wrapping_mul(PRIME)
            });
        self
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
            Message::Chunk(m) => self.chunk(m).map_err(ValidationError::from),
            Message::Telemetry(m) => telemetry(m),
            Message::TimeSyncRequest(_)
            | Message::TimeSyncReply(_)
            | Message::Status(_)
            | Message::Reject(_) => Ok(()),
        }
    }

    /// The one check of a chunk (what [`LinkConfig::validate`] does to one), keeping it
    /// as a [`ValidChunk`]: DoF and H equal to the configuration's and exactly H × DoF
    /// positions, then every position finite, then every position within its DoF's limits
    /// ± the margin.
    ///
    /// # Errors
    /// [`InvalidChunk`], the first check that failed (and where).
    pub fn check_chunk(&self, chunk: Chunk) -> Result<ValidChunk, InvalidChunk> {
        self.chunk(&chunk)?;
        Ok(ValidChunk {
            chunk,
            fingerprint: self.fingerprint,
        })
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
        if self.beyond_limits(&m.state).is_some()
            || self.beyond_limits(&m.plan).is_some()
            || m.weights.iter().any(|w| !(0.0..=1.0).contains(w))
        {
            return Err(ValidationError::OutOfLimits);
        }
        Ok(())
    }

    fn chunk(&self, m: &Chunk) -> Result<(), InvalidChunk> {
        let expected = usize::from(self.dof) * usize::from(self.h);
        if m.dof != self.dof || m.h != self.h || m.frames.len() != expected {
            return Err(InvalidChunk::WrongShape);
        }
        if let Some((frame, dof)) = self.find(&m.frames, |p, _, _| !p.is_finite()) {
            return Err(InvalidChunk::NonFinite { frame, dof });
        }
        match self.beyond_limits(&m.frames) {
            Some((frame, dof)) => Err(InvalidChunk::OutOfLimits { frame, dof }),
            None => Ok(()),
        }
    }

    /// The first frame-major position (`values[j·dof + i]`) beyond the limits of DoF `i`
    /// ± the margin, as (frame, DoF).
    fn beyond_limits(&self, values: &[f32]) -> Option<(usize, usize)> {
        self.find(values, |p, lo, hi| {
            p < lo - self.margin || p > hi + self.margin
        })
    }

    /// The first frame-major position for which `bad(position, lower, upper)` holds, as
    /// (frame, DoF).
    fn find(&self, values: &[f32], bad: impl Fn(f32, f32, f32) -> bool) -> Option<(usize, usize)> {
        let limits = self.lower.iter().zip(self.upper.iter());
        values
            .chunks(usize::from(self.dof).max(1))
            .enumerate()
            .find_map(|(frame, row)| {
                row.iter()
                    .zip(limits.clone())
                    .position(|(p, (lo, hi))| bad(*p, *lo, *hi))
                    .map(|dof| (frame, dof))
            })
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
    fn check_chunk_says_where_and_records_its_configuration() {
        let c = cfg();
        let Message::Chunk(ok) = chunk(&[-1.1, 2.1, 0.0, 0.0, 1.0, 1.0]) else {
            unreachable!()
        };
        let valid = c.check_chunk(ok.clone()).unwrap();
        assert_eq!(valid.chunk(), &ok);
        assert!(valid.checked_by(&c));
        // Another margin, other limits, no limits: another configuration.
        let strict = LinkConfig::new(2, 3)
            .unwrap()
            .with_limits(&[-1.0, 0.0], &[1.0, 2.0], 0.0)
            .unwrap();
        assert!(!valid.checked_by(&strict));
        assert!(!valid.checked_by(&LinkConfig::new(2, 3).unwrap()));
        assert!(valid.checked_by(&cfg()));
        assert_eq!(
            strict.check_chunk(ok),
            Err(InvalidChunk::OutOfLimits { frame: 0, dof: 0 })
        );
        // Finiteness is checked over the whole chunk before any limit.
        let Message::Chunk(bad) = chunk(&[9.0, 0.0, 0.0, 0.0, 0.0, f32::NAN]) else {
            unreachable!()
        };
        assert_eq!(
            c.check_chunk(bad),
            Err(InvalidChunk::NonFinite { frame: 2, dof: 1 })
        );
        let Message::Chunk(bad) = chunk(&[0.0, 0.0, 0.0, 0.0, 0.0, -0.2]) else {
            unreachable!()
        };
        let e = c.check_chunk(bad).unwrap_err();
        assert_eq!(e, InvalidChunk::OutOfLimits { frame: 2, dof: 1 });
        assert_eq!(
            e.to_string(),
            "value beyond position limits at frame 2, dof 1"
        );
        assert_eq!(ValidationError::from(e), ValidationError::OutOfLimits);
        let Message::Chunk(short) = chunk(&[0.0; 5]) else {
            unreachable!()
        };
        assert_eq!(c.check_chunk(short), Err(InvalidChunk::WrongShape));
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
