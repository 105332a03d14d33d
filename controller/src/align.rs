//! Temporal alignment: where in a chunk the robot is when the chunk arrives.
//!
//! Chunk n is predicted from the observation taken at t_obs; its frame j is the target for
//! t_obs + j·Δ. When it arrives at t_arr the robot is at frame k = (t_arr − t_obs)/Δ
//! (fractional), computed from the timestamps, never assumed to be d_est. A chunk with
//! k ≥ H − s, or older than a configured bound, is stale; one whose t_obs lies in the
//! future beyond the clock-sync tolerance is refused.

use seam_hal::{Duration, Instant};

/// The bounds a chunk's timing must meet.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AlignBounds {
    /// Frame period Δ.
    pub frame: Duration,
    /// Frames per chunk, H.
    pub h: usize,
    /// Execution horizon, s.
    pub s: usize,
    /// Oldest acceptable age (t_arr − t_obs).
    pub max_age: Duration,
    /// How far t_obs may lie after t_arr (clock-sync tolerance).
    pub future_tolerance: Duration,
}

/// Why a chunk cannot be aligned.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
pub enum AlignError {
    /// t_obs lies in the future beyond the tolerance.
    #[error("t_obs lies {ahead_us} us in the future")]
    Future {
        /// How far ahead, in microseconds.
        ahead_us: i64,
    },
    /// The robot is already past the chunk's overlap (k ≥ H − s) or the chunk is too old.
    #[error("stale chunk: robot already at frame {k:.2}")]
    Stale {
        /// The switch frame it would have had.
        k: f64,
    },
}

/// The switch frame k = (t_arr − t_obs)/Δ of a chunk, checked against `bounds`.
/// A t_obs within the tolerance after t_arr aligns to k = 0.
pub fn switch_frame(
    t_obs: Instant,
    t_arr: Instant,
    bounds: &AlignBounds,
) -> Result<f64, AlignError> {
    // Saturating: a t_obs 2^63 µs or more ahead gives i64::MIN, whose negation saturates
    // to i64::MAX (beyond any tolerance) instead of wrapping to a negative "ahead".
    let age = t_arr - t_obs;
    if age.is_negative() {
        let ahead = age.as_micros().saturating_neg();
        if ahead > bounds.future_tolerance.as_micros() {
            return Err(AlignError::Future { ahead_us: ahead });
        }
        return Ok(0.0);
    }
    let frame = bounds.frame.as_micros().max(1) as f64;
    let k = age.as_micros() as f64 / frame;
    if k >= bounds.h.saturating_sub(bounds.s) as f64 || age > bounds.max_age {
        return Err(AlignError::Stale { k });
    }
    Ok(k)
}

#[cfg(test)]
mod tests {
    use super::*;

    const B: AlignBounds = AlignBounds {
        frame: Duration::from_millis(100),
        h: 24,
        s: 4,
        max_age: Duration::from_secs(3),
        future_tolerance: Duration::from_millis(5),
    };

    #[test]
    fn any_future_t_obs_is_refused_whatever_its_size() {
        let t_arr = Instant::from_millis(10_000);
        for t_obs in [
            t_arr.as_micros() + 5_001,
            1 << 62,
            (1 << 63) + t_arr.as_micros(),
            u64::MAX - 1,
            u64::MAX,
        ] {
            assert!(
                matches!(
                    switch_frame(Instant::from_micros(t_obs), t_arr, &B),
                    Err(AlignError::Future { ahead_us }) if ahead_us > 5_000
                ),
                "t_obs {t_obs}"
            );
        }
        // And the other way: an arrival 2^63 µs or more after t_obs is stale.
        assert!(matches!(
            switch_frame(Instant::ZERO, Instant::from_micros(u64::MAX), &B),
            Err(AlignError::Stale { .. })
        ));
    }

    #[test]
    fn k_comes_from_timestamps() {
        let t_obs = Instant::from_millis(10_000);
        for d in 5..=14u64 {
            let k = switch_frame(t_obs, Instant::from_millis(10_000 + d * 100), &B).unwrap();
            assert!((k - d as f64).abs() < 1e-12);
        }
        let k = switch_frame(t_obs, Instant::from_millis(10_850), &B).unwrap();
        assert!((k - 8.5).abs() < 1e-12);
    }

    #[test]
    fn stale_at_h_minus_s() {
        let t_obs = Instant::from_millis(10_000);
        assert!(switch_frame(t_obs, Instant::from_millis(11_999), &B).is_ok());
        assert_eq!(
            switch_frame(t_obs, Instant::from_millis(12_000), &B),
            Err(AlignError::Stale { k: 20.0 })
        );
    }

    #[test]
    fn too_old_is_stale_even_for_long_chunks() {
        let b = AlignBounds { h: 1000, ..B };
        assert!(matches!(
            switch_frame(Instant::ZERO, Instant::from_millis(3_001), &b),
            Err(AlignError::Stale { .. })
        ));
    }

    #[test]
    fn future_beyond_tolerance_is_refused() {
        let t_arr = Instant::from_millis(10_000);
        assert_eq!(
            switch_frame(Instant::from_millis(10_004), t_arr, &B),
            Ok(0.0)
        );
        assert_eq!(
            switch_frame(Instant::from_millis(10_006), t_arr, &B),
            Err(AlignError::Future { ahead_us: 6_000 })
        );
    }
}
