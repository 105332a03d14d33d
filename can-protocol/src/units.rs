//! Joint units (rad, m, ...) to drive counts and back.

/// Counts per joint unit for position, and counts per second per unit per second for
/// velocity, both finite and nonzero (negative inverts the direction).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct JointScale {
    position: f64,
    velocity: f64,
}

/// A scale factor is unusable.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ScaleError {
    /// The factor is NaN or infinite.
    #[error("counts per unit is not finite")]
    NonFinite,
    /// The factor is zero.
    #[error("counts per unit is zero")]
    Zero,
}

/// A value cannot be expressed in counts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum RangeError {
    /// The value is NaN.
    #[error("value is NaN")]
    NotANumber,
    /// The value is infinite.
    #[error("value is infinite")]
    Infinite,
    /// The value in counts lies outside the i32 range.
    #[error("value in counts is outside the i32 range")]
    OutOfRange,
}

fn check_factor(k: f64) -> Result<f64, ScaleError> {
    if !k.is_finite() {
        Err(ScaleError::NonFinite)
    } else if k == 0.0 {
        Err(ScaleError::Zero)
    } else {
        Ok(k)
    }
}

fn to_counts(x: f64, k: f64) -> Result<i32, RangeError> {
    if x.is_nan() {
        return Err(RangeError::NotANumber);
    }
    if x.is_infinite() {
        return Err(RangeError::Infinite);
    }
    let c = libm::round(x * k);
    // Also false for an overflow to infinity.
    if c >= f64::from(i32::MIN) && c <= f64::from(i32::MAX) {
        Ok(c as i32)
    } else {
        Err(RangeError::OutOfRange)
    }
}

fn to_counts_saturating(x: f64, k: f64) -> Option<i32> {
    // `as` saturates at the i32 bounds and maps infinities to them.
    (!x.is_nan()).then(|| libm::round(x * k) as i32)
}

impl JointScale {
    /// A scale of `counts_per_unit`; velocity in counts/s uses the same factor.
    ///
    /// # Errors
    ///
    /// [`ScaleError`] if the factor is not finite or zero.
    pub fn new(counts_per_unit: f64) -> Result<Self, ScaleError> {
        Self::with_velocity(counts_per_unit, counts_per_unit)
    }

    /// A scale with a separate velocity factor (drive velocity counts per unit/s), for
    /// drives whose velocity unit is not position counts per second.
    ///
    /// # Errors
    ///
    /// [`ScaleError`] if either factor is not finite or zero.
    pub fn with_velocity(
        counts_per_unit: f64,
        velocity_counts_per_unit: f64,
    ) -> Result<Self, ScaleError> {
        Ok(JointScale {
            position: check_factor(counts_per_unit)?,
            velocity: check_factor(velocity_counts_per_unit)?,
        })
    }

    /// Position counts per unit.
    #[must_use]
    pub const fn counts_per_unit(&self) -> f64 {
        self.position
    }

    /// Velocity counts per unit per second.
    #[must_use]
    pub const fn velocity_counts_per_unit(&self) -> f64 {
        self.velocity
    }

    /// `position` (units) in counts, rounded to nearest.
    ///
    /// # Errors
    ///
    /// [`RangeError`] for NaN, infinity, or a result outside the i32 range; never wraps.
    pub fn to_counts(&self, position: f64) -> Result<i32, RangeError> {
        to_counts(position, self.position)
    }

    /// `position` in counts clamped to the i32 range, or `None` for NaN.
    #[must_use]
    pub fn to_counts_saturating(&self, position: f64) -> Option<i32> {
        to_counts_saturating(position, self.position)
    }

    /// `counts` in units.
    #[must_use]
    pub fn from_counts(&self, counts: i32) -> f64 {
        f64::from(counts) / self.position
    }

    /// `velocity` (units/s) in drive velocity counts, rounded to nearest.
    ///
    /// # Errors
    ///
    /// [`RangeError`] for NaN, infinity, or a result outside the i32 range.
    pub fn velocity_to_counts(&self, velocity: f64) -> Result<i32, RangeError> {
        to_counts(velocity, self.velocity)
    }

    /// `velocity` in drive counts clamped to the i32 range, or `None` for NaN.
    #[must_use]
    pub fn velocity_to_counts_saturating(&self, velocity: f64) -> Option<i32> {
        to_counts_saturating(velocity, self.velocity)
    }

    /// Drive velocity `counts` in units/s.
    #[must_use]
    pub fn velocity_from_counts(&self, counts: i32) -> f64 {
        f64::from(counts) / self.velocity
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 2^17 counts per revolution, in rad.
    fn rad() -> JointScale {
        JointScale::new(131_072.0 / core::f64::consts::TAU).unwrap()
    }

    #[test]
    fn rejects_bad_factors() {
        assert_eq!(JointScale::new(0.0), Err(ScaleError::Zero));
        assert_eq!(JointScale::new(f64::NAN), Err(ScaleError::NonFinite));
        assert_eq!(JointScale::new(f64::INFINITY), Err(ScaleError::NonFinite));
        assert_eq!(JointScale::with_velocity(1.0, -0.0), Err(ScaleError::Zero));
        assert!(JointScale::new(-10.0).is_ok());
    }

    #[test]
    fn converts_and_rounds() {
        let s = rad();
        assert_eq!(s.to_counts(core::f64::consts::PI), Ok(65_536));
        assert_eq!(s.to_counts(-core::f64::consts::PI), Ok(-65_536));
        assert_eq!(s.to_counts(0.0), Ok(0));
        let k = JointScale::new(1000.0).unwrap();
        assert_eq!(k.to_counts(0.0014), Ok(1));
        assert_eq!(k.to_counts(0.0016), Ok(2));
        assert_eq!(k.to_counts(-0.0016), Ok(-2));
        assert!((k.from_counts(-1500) + 1.5).abs() < 1e-12);
        let back = s.from_counts(s.to_counts(1.234_567).unwrap());
        assert!((back - 1.234_567).abs() <= 0.5 / s.counts_per_unit());
    }

    #[test]
    fn checked_conversion_never_wraps() {
        let k = JointScale::new(1.0).unwrap();
        assert_eq!(k.to_counts(2_147_483_647.0), Ok(i32::MAX));
        assert_eq!(k.to_counts(-2_147_483_648.0), Ok(i32::MIN));
        assert_eq!(k.to_counts(2_147_483_648.0), Err(RangeError::OutOfRange));
        assert_eq!(k.to_counts(-2_147_483_649.0), Err(RangeError::OutOfRange));
        assert_eq!(k.to_counts(f64::NAN), Err(RangeError::NotANumber));
        assert_eq!(k.to_counts(f64::NEG_INFINITY), Err(RangeError::Infinite));
        let big = JointScale::new(1e300).unwrap();
        assert_eq!(big.to_counts(1e300), Err(RangeError::OutOfRange));
    }

    #[test]
    fn saturating_conversion() {
        let k = JointScale::new(1.0).unwrap();
        assert_eq!(k.to_counts_saturating(1e12), Some(i32::MAX));
        assert_eq!(k.to_counts_saturating(-1e12), Some(i32::MIN));
        assert_eq!(k.to_counts_saturating(f64::INFINITY), Some(i32::MAX));
        assert_eq!(k.to_counts_saturating(f64::NAN), None);
        assert_eq!(k.to_counts_saturating(-3.6), Some(-4));
    }

    #[test]
    fn velocity_uses_its_own_factor() {
        let s = JointScale::with_velocity(100.0, 10.0).unwrap();
        assert_eq!(s.velocity_to_counts(2.0), Ok(20));
        assert_eq!(s.to_counts(2.0), Ok(200));
        assert!((s.velocity_from_counts(25) - 2.5).abs() < 1e-12);
        assert_eq!(s.velocity_to_counts(f64::NAN), Err(RangeError::NotANumber));
        assert_eq!(s.velocity_to_counts_saturating(1e300), Some(i32::MAX));
    }
}
