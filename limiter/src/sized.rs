//! A limiter sized to its group: [`Limiter`]'s capacity `N` fixes the size of its Ruckig
//! buffers (the boxed stop planner holds `N` DoF whether they are used or not), so a gripper
//! in a `Limiter<8>` carries seven DoF of buffers it never uses and plans its stops with an
//! 8-DoF Ruckig. [`SizedLimiter`] picks the smallest of `Limiter<1>`, `<2>`, `<4>` and `<8>`
//! that holds the group.

use crate::limiter::{Limiter, LimiterError, LimiterStats, Mode};
use crate::offset::{Lookahead, State};

/// The largest group a [`SizedLimiter`] takes.
pub const MAX_SIZED_DOF: usize = 8;

/// A [`Limiter`] of the smallest capacity (1, 2, 4 or 8) that holds its DoF.
#[allow(clippy::large_enum_variant)] // the variants differ by design; none is boxed
pub enum SizedLimiter {
    /// One DoF.
    One(Limiter<1>),
    /// Two DoF.
    Two(Limiter<2>),
    /// Three or four DoF.
    Four(Limiter<4>),
    /// Five to eight DoF.
    Eight(Limiter<8>),
}

macro_rules! each {
    ($self:expr, $l:ident => $e:expr) => {
        match $self {
            SizedLimiter::One($l) => $e,
            SizedLimiter::Two($l) => $e,
            SizedLimiter::Four($l) => $e,
            SizedLimiter::Eight($l) => $e,
        }
    };
}

impl SizedLimiter {
    /// [`Limiter::new`] with the smallest capacity that holds `limits`.
    ///
    /// # Errors
    /// As [`Limiter::new`]; [`LimiterError::TooManyDof`] beyond [`MAX_SIZED_DOF`].
    pub fn new(limits: &[crate::JointLimits], dt: f64) -> Result<Self, LimiterError> {
        Ok(match limits.len() {
            0 | 1 => SizedLimiter::One(Limiter::new(limits, dt)?),
            2 => SizedLimiter::Two(Limiter::new(limits, dt)?),
            3 | 4 => SizedLimiter::Four(Limiter::new(limits, dt)?),
            _ => SizedLimiter::Eight(Limiter::new(limits, dt)?),
        })
    }

    /// The capacity chosen.
    #[must_use]
    pub fn capacity(&self) -> usize {
        match self {
            SizedLimiter::One(_) => 1,
            SizedLimiter::Two(_) => 2,
            SizedLimiter::Four(_) => 4,
            SizedLimiter::Eight(_) => 8,
        }
    }

    /// [`Limiter::dof`].
    #[must_use]
    pub fn dof(&self) -> usize {
        each!(self, l => l.dof())
    }

    /// [`Limiter::reset`].
    pub fn reset(&mut self, position: &[f64]) {
        each!(self, l => l.reset(position));
    }

    /// [`Limiter::track`].
    pub fn track(&mut self, reference: &[State], seam: bool) -> &[f64] {
        each!(self, l => l.track(reference, seam))
    }

    /// [`Limiter::track_seam`].
    pub fn track_seam(&mut self, reference: &[State], ahead: &dyn Lookahead) -> &[f64] {
        each!(self, l => l.track_seam(reference, ahead))
    }

    /// [`Limiter::step_stop`].
    pub fn step_stop(&mut self) -> &[f64] {
        each!(self, l => l.step_stop())
    }

    /// [`Limiter::mode`].
    #[must_use]
    pub fn mode(&self) -> Mode {
        each!(self, l => l.mode())
    }

    /// [`Limiter::position`].
    #[must_use]
    pub fn position(&self) -> &[f64] {
        each!(self, l => l.position())
    }

    /// [`Limiter::velocity`].
    #[must_use]
    pub fn velocity(&self) -> &[f64] {
        each!(self, l => l.velocity())
    }

    /// [`Limiter::modified_reference`] into `out` (as many as both hold).
    pub fn modified_reference_into(&self, out: &mut [f64]) {
        each!(self, l => {
            for (o, x) in out.iter_mut().zip(l.modified_reference()) {
                *o = x;
            }
        });
    }

    /// [`Limiter::stats`].
    #[must_use]
    pub fn stats(&self) -> LimiterStats {
        each!(self, l => l.stats())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::JointLimits;

    const J: JointLimits = crate::limits::TEST_JOINT;

    #[test]
    fn the_smallest_capacity_that_holds_the_group() {
        let caps: std::vec::Vec<usize> = (1..=8)
            .map(|n| SizedLimiter::new(&[J; 8][..n], 0.004).unwrap().capacity())
            .collect();
        assert_eq!(caps, [1, 2, 4, 4, 8, 8, 8, 8]);
        assert!(matches!(
            SizedLimiter::new(&[J; 9], 0.004),
            Err(LimiterError::TooManyDof)
        ));
    }

    #[test]
    fn follows_like_the_limiter_it_holds() {
        let mut sized = SizedLimiter::new(&[J; 2], 0.004).unwrap();
        let mut wide = Limiter::<8>::new(&[J; 2], 0.004).unwrap();
        for k in 0..200 {
            let t = f64::from(k) * 0.004;
            let r = [
                State {
                    p: 0.5 * (2.0 * t).sin(),
                    v: (2.0 * t).cos(),
                    a: -2.0 * (2.0 * t).sin(),
                },
                State::rest(if k < 100 { 0.0 } else { 0.3 }),
            ];
            let a = sized.track(&r, k == 100).to_vec();
            let b = wide.track(&r, k == 100).to_vec();
            assert_eq!(a, b, "tick {k}");
        }
        for k in 0..100 {
            assert_eq!(sized.step_stop(), wide.step_stop(), "stop tick {k}");
        }
        assert_eq!(sized.mode(), wide.mode());
        assert_eq!(sized.mode(), Mode::Holding);
    }
}
