//! Reference tracking: the reference's own finite-difference state, with seam jumps
//! removed so that the reference's velocity and acceleration survive a position step.

use crate::sample::{FdState, History};

/// What [`Tracker::observe`] saw in the new reference sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum RefEvent {
    /// Consistent with the reference's recent samples (jerk within the limit).
    Consistent,
    /// An infeasible jump of this size (from the reference's zero-jerk continuation): the
    /// older samples were shifted by it.
    Jump(f64),
    /// The corrected history was replaced by the raw one (the jump model no longer fits).
    Rebased,
}

/// Raw and jump-corrected reference history of one DoF.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct Tracker {
    raw: History,
    smooth: History,
    jerk: f64,
    valid: bool,
}

impl Tracker {
    /// A reference at rest at `p`.
    pub(crate) const fn rest(p: f64) -> Self {
        Self {
            raw: History::rest(p),
            smooth: History::rest(p),
            jerk: 0.0,
            valid: true,
        }
    }

    /// A reference with history `h`.
    pub(crate) const fn with_history(h: History) -> Self {
        Self {
            raw: h,
            smooth: h,
            jerk: 0.0,
            valid: true,
        }
    }

    /// Forgets the history; the next sample starts a reference at rest.
    pub(crate) fn invalidate(&mut self) {
        self.valid = false;
    }

    /// Looks at the next sample `x` (not yet appended) and corrects the history for it.
    /// `jtol` is the largest jerk a consistent reference may have; `step` the largest
    /// departure (position) from the reference's zero-jerk continuation that still counts as
    /// continuous. A sample beyond `jtol` but within `step` is a continuous reference that
    /// is too jerky (a spline through noisy frames, say): it is taken as it is, so that the
    /// reference's state stays its own. Beyond both, it is a jump.
    pub(crate) fn observe(&mut self, x: f64, jtol: f64, step: f64, dt: f64) -> RefEvent {
        if !self.valid {
            *self = Self::rest(x);
            return RefEvent::Rebased;
        }
        let (_, j_raw) = self.raw.fd(dt).next(x, dt);
        if libm::fabs(j_raw) <= jtol || libm::fabs(j_raw) * dt * dt * dt <= step {
            self.jerk = j_raw;
            if self.smooth != self.raw {
                self.smooth = self.raw;
                return RefEvent::Rebased;
            }
            return RefEvent::Consistent;
        }
        let s = self.smooth.fd(dt);
        let (_, j_s) = s.next(x, dt);
        if libm::fabs(j_s) <= jtol {
            self.jerk = j_s;
            return RefEvent::Consistent;
        }
        let d = x - s.position_for_jerk(0.0, dt);
        self.smooth.shift(d);
        RefEvent::Jump(d)
    }

    /// Jerk of the last consistent sample (kept across jumps).
    pub(crate) fn jerk(&self) -> f64 {
        self.jerk
    }

    /// Finite-difference state of the corrected reference at the current tick.
    pub(crate) fn state(&self, dt: f64) -> FdState {
        self.smooth.fd(dt)
    }

    /// Appends the sample passed to the last [`observe`](Self::observe).
    pub(crate) fn commit(&mut self, x: f64) {
        self.raw.push(x);
        self.smooth.push(x);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 0.004;

    #[test]
    fn a_step_keeps_the_velocity() {
        let mut t = Tracker::with_history(History {
            q: [0.0, 0.004, 0.008],
        });
        // Moving at 1 rad/s; the next sample jumps by 0.1.
        let x = 0.012 + 0.1;
        assert!(
            matches!(t.observe(x, 100.0, 0.0, DT), RefEvent::Jump(d) if (d - 0.1).abs() < 1e-12)
        );
        let s = t.state(DT);
        assert!((s.p - 0.108).abs() < 1e-12);
        assert!((s.v - 1.0).abs() < 1e-9);
        assert!(s.a.abs() < 1e-6);
        t.commit(x);
        // The following samples continue from the jumped position.
        assert_eq!(t.observe(x + 0.004, 100.0, 0.0, DT), RefEvent::Consistent);
        t.commit(x + 0.004);
        assert_eq!(t.observe(x + 0.008, 100.0, 0.0, DT), RefEvent::Consistent);
        t.commit(x + 0.008);
        // Three samples later the raw history is consistent and equal to the corrected one.
        assert_eq!(t.observe(x + 0.012, 100.0, 0.0, DT), RefEvent::Consistent);
    }

    #[test]
    fn a_kink_is_rebased_once_the_raw_samples_agree() {
        let mut t = Tracker::with_history(History {
            q: [0.0, 0.004, 0.008],
        });
        let mut events = [RefEvent::Consistent; 4];
        for e in &mut events {
            *e = t.observe(0.008, 100.0, 0.0, DT);
            t.commit(0.008);
        }
        assert!(matches!(events[0], RefEvent::Jump(_)));
        assert!(matches!(events[1], RefEvent::Jump(_)));
        assert_eq!(events[2], RefEvent::Rebased);
        assert_eq!(events[3], RefEvent::Consistent);
        assert_eq!(t.state(DT).v, 0.0);
    }

    #[test]
    fn a_continuous_but_too_jerky_sample_is_not_a_jump() {
        let mut t = Tracker::with_history(History {
            q: [0.0, 0.004, 0.008],
        });
        // Jerk 500 (beyond jtol 100) but a departure of 500·dt³ = 3.2e-5 from the zero-jerk
        // continuation, below the step tolerance 1.6e-4 (amax 10 at dt 4 ms).
        let x = 0.012 + 500.0 * DT * DT * DT;
        assert_eq!(
            t.observe(x, 100.0, 10.0 * DT * DT, DT),
            RefEvent::Consistent
        );
        assert!((t.jerk() - 500.0).abs() < 1e-6);
        t.commit(x);
        assert_eq!(t.state(DT).p, x);
        // A real step is still one.
        assert!(matches!(
            t.observe(x + 0.01, 100.0, 10.0 * DT * DT, DT),
            RefEvent::Jump(_)
        ));
    }

    #[test]
    fn invalid_restarts_at_rest() {
        let mut t = Tracker::rest(0.3);
        t.invalidate();
        assert_eq!(t.observe(0.7, 100.0, 0.0, DT), RefEvent::Rebased);
        assert_eq!(
            t.state(DT),
            FdState {
                p: 0.7,
                v: 0.0,
                a: 0.0
            }
        );
    }
}
