//! Checking commanded positions against their limits, as a drive sees them.
//!
//! A drive in cyclic synchronous position mode interpolates between the targets it receives
//! once per servo period δ, so what it executes is the backward finite differences of the
//! sampled positions: v = Δp/δ, a = Δ²p/δ², j = Δ³p/δ³ (`docs/design.md`, §3
//! "Jerk limiting"). Every check of seam's output, in the simulation, the daemon and the tests,
//! is made of the pieces here:
//!
//! - [`Differences`]: the last four samples of one DoF and their differences;
//! - [`Ratios`]: |v|/vmax, |a|/amax, |j|/jmax of one sample;
//! - [`Tally`]: samples, violations and the worst ratios of a run;
//! - [`first_violation`]: the first sample of a whole sequence beyond a limit, allowing
//!   only float rounding ([`rounding`]).

use core::fmt;

use crate::JointLimits;

/// Relative tolerance of the streaming checks ([`Tally`]): float rounding of the limiter's
/// own arithmetic, far below anything a drive could feel.
pub const REL_TOL: f64 = 1e-6;

/// Velocity, acceleration and jerk of one sample, by backward differences.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Derivatives {
    /// Velocity, unit/s.
    pub v: f64,
    /// Acceleration, unit/s².
    pub a: f64,
    /// Jerk, unit/s³.
    pub j: f64,
}

impl Derivatives {
    /// The largest error the differences of positions rounded to a step `q` can carry:
    /// (q/δ, 2q/δ², 4q/δ³), for positions decoded from integer counts.
    #[must_use]
    pub fn quantisation(q: f64, dt: f64) -> Derivatives {
        Derivatives {
            v: q / dt,
            a: 2.0 * q / (dt * dt),
            j: 4.0 * q / (dt * dt * dt),
        }
    }

    /// `true` if a magnitude exceeds its limit (scaled by 1 + [`REL_TOL`]) plus `slack`.
    #[must_use]
    pub fn exceeds(&self, l: &JointLimits, slack: Derivatives) -> bool {
        let over = |x: f64, limit: f64, s: f64| x.abs() > limit * (1.0 + REL_TOL) + s;
        over(self.v, l.vmax, slack.v)
            || over(self.a, l.amax, slack.a)
            || over(self.j, l.jmax, slack.j)
    }
}

/// The last four samples of one DoF at a fixed period.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Differences {
    p: [f64; 4],
    n: u8,
}

impl Differences {
    /// No samples yet.
    #[must_use]
    pub const fn new() -> Differences {
        Differences { p: [0.0; 4], n: 0 }
    }

    /// Forgets the samples: the next three pushes return `None` (for a trajectory that
    /// restarts, such as targets that follow a drive while it enables).
    pub fn restart(&mut self) {
        *self = Differences::new();
    }

    /// The last four samples, oldest first (zeros before they are pushed).
    #[must_use]
    pub const fn window(&self) -> [f64; 4] {
        self.p
    }

    /// Adds the sample `x`, taken `dt` after the previous one; its derivatives once four
    /// samples are known.
    pub fn push(&mut self, x: f64, dt: f64) -> Option<Derivatives> {
        self.p = [self.p[1], self.p[2], self.p[3], x];
        self.n = self.n.saturating_add(1);
        if self.n < 4 {
            return None;
        }
        let [p0, p1, p2, p3] = self.p;
        Some(Derivatives {
            v: (p3 - p2) / dt,
            a: (p3 - 2.0 * p2 + p1) / (dt * dt),
            j: (p3 - 3.0 * p2 + 3.0 * p1 - p0) / (dt * dt * dt),
        })
    }
}

/// |v|/vmax, |a|/amax and |j|/jmax.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Ratios {
    /// |v|/vmax.
    pub v: f64,
    /// |a|/amax.
    pub a: f64,
    /// |j|/jmax.
    pub j: f64,
}

impl Ratios {
    /// The ratios of `d` to `l`.
    #[must_use]
    pub fn of(d: Derivatives, l: &JointLimits) -> Ratios {
        Ratios {
            v: d.v.abs() / l.vmax,
            a: d.a.abs() / l.amax,
            j: d.j.abs() / l.jmax,
        }
    }

    /// The larger of each.
    #[must_use]
    pub fn max(self, o: Ratios) -> Ratios {
        Ratios {
            v: self.v.max(o.v),
            a: self.a.max(o.a),
            j: self.j.max(o.j),
        }
    }

    /// `true` if one is above 1 + [`REL_TOL`].
    #[must_use]
    pub fn beyond(&self) -> bool {
        let lim = 1.0 + REL_TOL;
        self.v > lim || self.a > lim || self.j > lim
    }
}

/// What a run's samples came to.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Tally {
    /// Samples checked (one per DoF and period, once its differences are known).
    pub samples: u64,
    /// Samples beyond a limit: position outside [min, max] by more than [`REL_TOL`], or a
    /// ratio above 1 + [`REL_TOL`].
    pub violations: u64,
    /// The largest ratios seen.
    pub worst: Ratios,
}

impl Tally {
    /// Records the sample at position `p` with derivatives `d`; its ratios.
    pub fn record(&mut self, l: &JointLimits, p: f64, d: Derivatives) -> Ratios {
        let r = Ratios::of(d, l);
        self.samples += 1;
        self.worst = self.worst.max(r);
        let outside = !(p >= l.min - REL_TOL && p <= l.max + REL_TOL);
        if outside || r.beyond() {
            self.violations += 1;
        }
        r
    }
}

/// The first limit a sequence breaks.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Violation {
    /// A position outside [min, max], or not finite.
    Position {
        /// Its index.
        sample: usize,
        /// The position.
        p: f64,
    },
    /// |v| above vmax.
    Velocity {
        /// Its index.
        sample: usize,
        /// The velocity.
        v: f64,
    },
    /// |a| above amax.
    Acceleration {
        /// Its index.
        sample: usize,
        /// The acceleration.
        a: f64,
    },
    /// |j| above jmax.
    Jerk {
        /// Its index.
        sample: usize,
        /// The jerk.
        j: f64,
    },
}

impl fmt::Display for Violation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Violation::Position { sample, p } => {
                write!(f, "sample {sample}: position {p} out of range")
            }
            Violation::Velocity { sample, v } => {
                write!(f, "sample {sample}: |v| = {v} beyond vmax")
            }
            Violation::Acceleration { sample, a } => {
                write!(f, "sample {sample}: |a| = {a} beyond amax")
            }
            Violation::Jerk { sample, j } => write!(f, "sample {sample}: |j| = {j} beyond jmax"),
        }
    }
}

/// The rounding error the k-th backward difference of positions of magnitude up to `p`
/// can carry at period `dt`, with `limit`'s own relative rounding: 1e-9·limit +
/// 16ε(|p| + 1)/δᵏ.
#[must_use]
pub fn rounding(limit: f64, p: f64, dt: f64, k: u32) -> f64 {
    let mut dtk = 1.0;
    for _ in 0..k {
        dtk *= dt;
    }
    1e-9 * limit + 16.0 * f64::EPSILON * (p.abs() + 1.0) / dtk
}

/// The first sample of `p` (one DoF sampled every `dt`) beyond a limit, allowing only
/// [`rounding`]; the differences start at the fourth sample.
#[must_use]
pub fn first_violation(l: &JointLimits, p: &[f64], dt: f64) -> Option<Violation> {
    if let Some((sample, x)) = p
        .iter()
        .enumerate()
        .find(|(_, x)| !x.is_finite() || **x < l.min || **x > l.max)
    {
        return Some(Violation::Position { sample, p: *x });
    }
    let pm = p.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    let mut diff = Differences::new();
    for (sample, x) in p.iter().enumerate() {
        let Some(d) = diff.push(*x, dt) else { continue };
        if d.v.abs() > l.vmax + rounding(l.vmax, pm, dt, 1) {
            return Some(Violation::Velocity { sample, v: d.v });
        }
        if d.a.abs() > l.amax + rounding(l.amax, pm, dt, 2) {
            return Some(Violation::Acceleration { sample, a: d.a });
        }
        if d.j.abs() > l.jmax + rounding(l.jmax, pm, dt, 3) {
            return Some(Violation::Jerk { sample, j: d.j });
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    const L: JointLimits = crate::limits::TEST_JOINT;
    const DT: f64 = 0.004;

    #[test]
    fn differences_of_a_cubic_are_exact() {
        // p = t³/6 has v = t²/2, a = t, j = 1: backward differences give j exactly.
        let mut d = Differences::new();
        let mut last = None;
        for k in 0..10 {
            let t = k as f64 * DT;
            last = d.push(t * t * t / 6.0, DT);
            if k < 3 {
                assert_eq!(last, None);
            }
        }
        let last = last.unwrap();
        assert!((last.j - 1.0).abs() < 1e-6, "{last:?}");
        d.restart();
        assert_eq!(d.push(0.0, DT), None);
    }

    #[test]
    fn a_step_is_a_violation_and_a_hold_is_not() {
        let hold = [0.5; 20];
        assert_eq!(first_violation(&L, &hold, DT), None);
        let mut step = hold;
        step[10] = 0.5001;
        assert!(matches!(
            first_violation(&L, &step, DT),
            Some(Violation::Jerk { sample: 10, .. })
        ));
        let mut out = hold;
        out[3] = 1.5;
        assert_eq!(
            first_violation(&L, &out, DT),
            Some(Violation::Position { sample: 3, p: 1.5 })
        );
        let mut nan = hold;
        nan[4] = f64::NAN;
        assert!(matches!(
            first_violation(&L, &nan, DT),
            Some(Violation::Position { sample: 4, .. })
        ));
    }

    #[test]
    fn a_tally_counts_what_exceeds() {
        let mut t = Tally::default();
        let fine = Derivatives {
            v: 1.0,
            a: 5.0,
            j: 50.0,
        };
        let r = t.record(&L, 0.0, fine);
        assert_eq!(
            r,
            Ratios {
                v: 0.5,
                a: 0.5,
                j: 0.5
            }
        );
        assert_eq!(t.violations, 0);
        t.record(&L, 0.0, Derivatives { j: 101.0, ..fine });
        t.record(&L, 1.1, fine);
        assert_eq!((t.samples, t.violations), (3, 2));
        assert!((t.worst.j - 1.01).abs() < 1e-12);
        assert!(!fine.exceeds(&L, Derivatives::default()));
        let fast = Derivatives { v: 2.1, ..fine };
        assert!(fast.exceeds(&L, Derivatives::default()));
        assert!(!fast.exceeds(&L, Derivatives::quantisation(0.001, DT)));
    }
}
