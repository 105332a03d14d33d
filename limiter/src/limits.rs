//! Per-joint kinematic limits.

/// Kinematic limits of one joint (one DoF), in the joint's unit (rad or m) and seconds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct JointLimits {
    /// Lowest allowed position.
    pub min: f64,
    /// Highest allowed position.
    pub max: f64,
    /// Largest allowed |velocity|, unit/s.
    pub vmax: f64,
    /// Largest allowed |acceleration|, unit/s².
    pub amax: f64,
    /// Largest allowed |jerk|, unit/s³.
    pub jmax: f64,
}

/// Why a [`JointLimits`] was refused by [`JointLimits::validate`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum LimitsError {
    /// A field is NaN or infinite.
    #[error("joint limit is not a finite number")]
    NonFinite,
    /// `vmax`, `amax` or `jmax` is zero or negative.
    #[error("velocity, acceleration and jerk limits must be positive")]
    NonPositiveRate,
    /// `min` is not strictly below `max`.
    #[error("position range is empty (min must be below max)")]
    EmptyRange,
}

impl JointLimits {
    /// Checks that every field is finite, the rate limits are positive and `min < max`.
    pub fn validate(&self) -> Result<(), LimitsError> {
        let all = [self.min, self.max, self.vmax, self.amax, self.jmax];
        if all.iter().any(|x| !x.is_finite()) {
            return Err(LimitsError::NonFinite);
        }
        if self.vmax <= 0.0 || self.amax <= 0.0 || self.jmax <= 0.0 {
            return Err(LimitsError::NonPositiveRate);
        }
        if self.min >= self.max {
            return Err(LimitsError::EmptyRange);
        }
        Ok(())
    }

    /// Clamps a position into `[min, max]`.
    #[must_use]
    pub fn clamp_position(&self, p: f64) -> f64 {
        p.clamp(self.min, self.max)
    }
}

/// The joint of the crate's unit tests: ±1, vmax 2, amax 10, jmax 100.
#[cfg(test)]
pub(crate) const TEST_JOINT: JointLimits = JointLimits {
    min: -1.0,
    max: 1.0,
    vmax: 2.0,
    amax: 10.0,
    jmax: 100.0,
};

#[cfg(test)]
mod tests {
    use super::*;

    const OK: JointLimits = TEST_JOINT;

    #[test]
    fn accepts_sane_limits() {
        assert_eq!(OK.validate(), Ok(()));
    }

    #[test]
    fn refuses_bad_limits() {
        let nan = JointLimits {
            vmax: f64::NAN,
            ..OK
        };
        assert_eq!(nan.validate(), Err(LimitsError::NonFinite));
        let inf = JointLimits {
            max: f64::INFINITY,
            ..OK
        };
        assert_eq!(inf.validate(), Err(LimitsError::NonFinite));
        let zero = JointLimits { jmax: 0.0, ..OK };
        assert_eq!(zero.validate(), Err(LimitsError::NonPositiveRate));
        let neg = JointLimits { amax: -1.0, ..OK };
        assert_eq!(neg.validate(), Err(LimitsError::NonPositiveRate));
        let empty = JointLimits { min: 1.0, ..OK };
        assert_eq!(empty.validate(), Err(LimitsError::EmptyRange));
    }

    #[test]
    fn clamps_position() {
        assert_eq!(OK.clamp_position(3.0), 1.0);
        assert_eq!(OK.clamp_position(-3.0), -1.0);
        assert_eq!(OK.clamp_position(0.25), 0.25);
    }
}
