//! Finite-difference admissibility of the next commanded sample, and the safe clamp.
//!
//! The limits are defined on backward differences of the commanded positions at the servo
//! period `dt`: `v_k = (p_k − p_{k−1})/dt`, `a_k = (v_k − v_{k−1})/dt`,
//! `j_k = (a_k − a_{k−1})/dt`. A sample is admissible when these stay within the limits,
//! the position stays in `[min, max]`, and the resulting state is *viable*: a jerk-limited
//! brake exists from it that keeps `|v| ≤ vmax` (exact discrete bound) and stops before the
//! position limits (continuous stop distance plus a one-tick margin).

use crate::limits::JointLimits;
use rsruckig::brake::stop_distance_third_order;

/// Relative safety factor on the brake used for viability, so that the brake is strictly
/// inside the jerk/acceleration interval the clamp may use.
const BRAKE_FACTOR: f64 = 1.0 - 1e-6;
/// Fraction of the jerk and acceleration limits the position stop distance assumes. It
/// equals the fraction the limiter's own plans use (`limiter.rs`), so that a state on the
/// edge of viability is exactly one from which a plan can still stop at the limit.
pub(crate) const POSITION_BRAKE: f64 = 0.98;
const MARGIN: f64 = 0.0;
/// Bisection steps of the clamp (interval shrinks by 2^-48).
const BISECT_STEPS: u32 = 48;

/// The last three commanded (or reference) positions, oldest first.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct History {
    /// `[p_{k−2}, p_{k−1}, p_k]`.
    pub(crate) q: [f64; 3],
}

/// Finite-difference state at tick k.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct FdState {
    /// Position `p_k`.
    pub(crate) p: f64,
    /// Backward-difference velocity `v_k`.
    pub(crate) v: f64,
    /// Backward-difference acceleration `a_k`.
    pub(crate) a: f64,
}

impl History {
    /// At rest at `p`.
    pub(crate) const fn rest(p: f64) -> Self {
        Self { q: [p, p, p] }
    }

    /// Samples of the quadratic `p + v·t + a·t²/2` at `t = −2dt, −dt, 0`, so that the
    /// finite-difference state is `(p, v − a·dt/2, a)`, i.e. the continuous state `(p, v, a)`.
    pub(crate) fn from_state(p: f64, v: f64, a: f64, dt: f64) -> Self {
        let at = |t: f64| p + t * (v + 0.5 * a * t);
        Self {
            q: [at(-2.0 * dt), at(-dt), p],
        }
    }

    /// Finite-difference state at the newest sample.
    pub(crate) fn fd(&self, dt: f64) -> FdState {
        let [q0, q1, q2] = self.q;
        let v1 = (q1 - q0) / dt;
        let v = (q2 - q1) / dt;
        FdState {
            p: q2,
            v,
            a: (v - v1) / dt,
        }
    }

    /// Appends a sample, dropping the oldest.
    pub(crate) fn push(&mut self, x: f64) {
        let [_, q1, q2] = self.q;
        self.q = [q1, q2, x];
    }

    /// Shifts every sample by `d`.
    pub(crate) fn shift(&mut self, d: f64) {
        for q in &mut self.q {
            *q += d;
        }
    }
}

impl FdState {
    /// Finite-difference state and jerk after commanding `x` next.
    pub(crate) fn next(&self, x: f64, dt: f64) -> (FdState, f64) {
        let v = (x - self.p) / dt;
        let a = (v - self.v) / dt;
        let j = (a - self.a) / dt;
        (FdState { p: x, v, a }, j)
    }

    /// The next position that yields finite-difference jerk `j`.
    pub(crate) fn position_for_jerk(&self, j: f64, dt: f64) -> f64 {
        self.p + dt * (self.v + dt * (self.a + dt * j))
    }

    /// Continuous velocity of the quadratic through the last three samples, at tick k.
    pub(crate) fn continuous_velocity(&self, dt: f64) -> f64 {
        self.v + 0.5 * self.a * dt
    }
}

/// Limits of one DoF prepared for per-tick checks.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Bounds {
    /// The joint's limits.
    pub(crate) lim: JointLimits,
    /// Servo period, s.
    pub(crate) dt: f64,
}

/// Which side of the viability check to evaluate.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Side {
    Up,
    Down,
}

/// Outcome of [`Bounds::clamp`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Clamped {
    /// The emitted position.
    pub(crate) x: f64,
    /// The last-resort position clamp into `[min, max]` changed the sample.
    pub(crate) position_clamped: bool,
}

impl Bounds {
    /// Tolerance for float rounding of the finite differences at position magnitude `p`,
    /// divided by `dt^k`.
    fn rounding(&self, p: f64, k: i32) -> f64 {
        16.0 * f64::EPSILON * (libm::fabs(p) + 1.0) / libm::pow(self.dt, f64::from(k))
    }

    /// Is commanding `x` after state `s` within every limit (exact limits, no tolerance)?
    pub(crate) fn admissible(&self, s: &FdState, x: f64) -> bool {
        if !x.is_finite() || x < self.lim.min || x > self.lim.max {
            return false;
        }
        let (n, j) = s.next(x, self.dt);
        libm::fabs(n.v) <= self.lim.vmax
            && libm::fabs(n.a) <= self.lim.amax
            && libm::fabs(j) <= self.lim.jmax
            && self.viable(&n, j, Side::Up)
            && self.viable(&n, j, Side::Down)
    }

    /// Largest velocity reached (beyond `v`) when braking acceleration `a > 0` with jerk
    /// `−jb` per tick: `dt·Σ_{n≥1} max(a − n·jb·dt, 0)` (exact for the discrete dynamics).
    fn discrete_overshoot(&self, a: f64, jb: f64) -> f64 {
        if a <= 0.0 {
            return 0.0;
        }
        let u = jb * self.dt;
        let m = libm::floor(a / u).min(1e9);
        self.dt * (m * a - 0.5 * u * m * (m + 1.0))
    }

    /// Viability of state `n` (reached with jerk `j`) on one side: the velocity can be held
    /// within `vmax` (exact discrete bound) and the motion stopped before the position limit
    /// with a brake strictly inside the limits. The stop distance is the continuous one from
    /// the cubic continuation of the last samples (`v + a·dt/2 + j·dt²/3`, `a + j·dt`),
    /// which is exact along a constant-jerk phase; a margin of `2·jmax·dt³` (less when
    /// nearly at rest) covers the switches between phases.
    fn viable(&self, n: &FdState, j: f64, side: Side) -> bool {
        let jb = self.lim.jmax * BRAKE_FACTOR;
        let sign = match side {
            Side::Up => 1.0,
            Side::Down => -1.0,
        };
        let dt = self.dt;
        let v = sign * n.v;
        let a = sign * n.a;
        if v + self.discrete_overshoot(a, jb) > self.lim.vmax {
            return false;
        }
        let j = sign * j;
        let vc = v + 0.5 * a * dt + j * dt * dt / 3.0;
        let ac = a + j * dt;
        let margin = MARGIN
            * (2.0 * self.lim.jmax * dt * dt * dt)
                .min(libm::fabs(vc) * dt + libm::fabs(ac) * dt * dt);
        let stop = stop_distance_third_order(
            vc,
            ac,
            -self.lim.amax * POSITION_BRAKE,
            self.lim.jmax * POSITION_BRAKE,
        );
        match side {
            Side::Up => n.p + stop + margin <= self.lim.max,
            Side::Down => n.p - stop - margin >= self.lim.min,
        }
    }

    fn side_ok(&self, s: &FdState, j: f64, side: Side) -> bool {
        let x = s.position_for_jerk(j, self.dt);
        let (n, jn) = s.next(x, self.dt);
        self.viable(&n, jn, side)
    }

    /// Jerk interval of the next sample allowed by the jerk, acceleration and velocity limits
    /// (less the rounding tolerance at position magnitude `p`); empty (`lo > hi`) only for a
    /// state already outside the limits.
    fn raw_interval(&self, s: &FdState, p: f64) -> (f64, f64) {
        let dt = self.dt;
        let l = &self.lim;
        let jm = l.jmax * (1.0 - 1e-9) - self.rounding(p, 3);
        let am = l.amax * (1.0 - 1e-9) - self.rounding(p, 2);
        let vm = l.vmax * (1.0 - 1e-9) - self.rounding(p, 1);
        let lo = (-jm)
            .max((-am - s.a) / dt)
            .max(((-vm - s.v) / dt - s.a) / dt);
        let hi = jm.min((am - s.a) / dt).min(((vm - s.v) / dt - s.a) / dt);
        (lo, hi)
    }

    /// Jerk interval of the next sample allowed by the jerk, acceleration and velocity
    /// limits, never empty (a state outside the limits gets the midpoint); viability is left
    /// to [`Bounds::clamp`].
    pub(crate) fn jerk_interval(&self, s: &FdState) -> (f64, f64) {
        let (lo, hi) = self.raw_interval(s, libm::fabs(s.p));
        if lo <= hi {
            (lo, hi)
        } else {
            let mid = 0.5 * (lo + hi);
            (mid, mid)
        }
    }

    /// The admissible sample closest (in jerk) to `x_des`: the jerk is clamped into the
    /// interval allowed by the jerk, acceleration and velocity limits, then lowered (raised)
    /// by bisection until the upper (lower) viability holds. The result is finally clamped
    /// into `[min, max]` as a last resort.
    pub(crate) fn clamp(&self, s: &FdState, x_des: f64) -> Clamped {
        let dt = self.dt;
        let l = &self.lim;
        let p = libm::fabs(s.p).max(libm::fabs(x_des));
        let jm = l.jmax * (1.0 - 1e-9) - self.rounding(p, 3);
        let (mut lo, mut hi) = self.raw_interval(s, p);
        let j_des = if x_des.is_finite() {
            s.next(x_des, dt).1
        } else {
            0.0
        };
        let mut j = if lo <= hi {
            j_des.clamp(lo, hi)
        } else {
            // The state is already outside the limits (only after a last-resort clamp):
            // honour the jerk limit and move toward the velocity/acceleration interval.
            let mid = 0.5 * (lo + hi);
            lo = mid;
            hi = mid;
            mid.clamp(-jm, jm)
        };
        if !j.is_finite() {
            j = 0.0;
        }
        if !self.side_ok(s, j, Side::Up) {
            j = if self.side_ok(s, lo, Side::Up) {
                self.bisect(s, lo, j, Side::Up)
            } else {
                lo
            };
        }
        if !self.side_ok(s, j, Side::Down) {
            j = if self.side_ok(s, hi, Side::Down) {
                self.bisect(s, hi, j, Side::Down)
            } else {
                hi
            };
        }
        let x = s.position_for_jerk(j, dt);
        let xc = x.clamp(l.min, l.max);
        Clamped {
            x: xc,
            position_clamped: xc != x,
        }
    }

    /// `good` satisfies the side, `bad` does not; returns the point nearest `bad` found good.
    fn bisect(&self, s: &FdState, mut good: f64, mut bad: f64, side: Side) -> f64 {
        for _ in 0..BISECT_STEPS {
            let mid = 0.5 * (good + bad);
            if self.side_ok(s, mid, side) {
                good = mid;
            } else {
                bad = mid;
            }
        }
        good
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 0.004;
    const LIM: JointLimits = crate::limits::TEST_JOINT;
    const B: Bounds = Bounds { lim: LIM, dt: DT };

    #[test]
    fn finite_differences_of_literal_samples() {
        let h = History {
            q: [0.0, 0.001, 0.003],
        };
        let s = h.fd(DT);
        assert_eq!(s.p, 0.003);
        assert!((s.v - 0.5).abs() < 1e-12);
        assert!((s.a - 62.5).abs() < 1e-9);
        let (n, j) = s.next(0.006, DT);
        assert!((n.v - 0.75).abs() < 1e-12);
        assert!((n.a - 62.5).abs() < 1e-9);
        assert!(j.abs() < 1e-6);
    }

    #[test]
    fn from_state_reproduces_the_continuous_state() {
        let h = History::from_state(0.2, 1.0, 2.0, DT);
        let s = h.fd(DT);
        assert!((s.p - 0.2).abs() < 1e-15);
        assert!((s.continuous_velocity(DT) - 1.0).abs() < 1e-9);
        assert!((s.a - 2.0).abs() < 1e-6);
    }

    #[test]
    fn rest_is_admissible_and_a_jump_is_not() {
        let s = History::rest(0.0).fd(DT);
        assert!(B.admissible(&s, 0.0));
        assert!(B.admissible(&s, 100.0 * DT * DT * DT * 0.5));
        assert!(!B.admissible(&s, 0.01));
        assert!(!B.admissible(&s, f64::NAN));
        assert!(!B.admissible(&s, 1.5));
    }

    #[test]
    fn clamp_limits_the_jerk() {
        let s = History::rest(0.0).fd(DT);
        let c = B.clamp(&s, 0.5);
        let (_, j) = s.next(c.x, DT);
        assert!(j > 99.0 && j <= 100.0, "jerk {j}");
        assert!(B.admissible(&s, c.x));
        assert!(!c.position_clamped);
    }

    #[test]
    fn clamp_brakes_before_the_position_limit() {
        // Moving up at 1.5 rad/s, 0.05 rad below the limit: must not keep accelerating.
        let h = History::from_state(0.95, 1.5, 0.0, DT);
        let s = h.fd(DT);
        let c = B.clamp(&s, 2.0);
        let (n, j) = s.next(c.x, DT);
        assert!(j < 0.0, "jerk {j}");
        assert!(n.a <= 0.0);
    }

    #[test]
    fn discrete_overshoot_is_below_the_continuous_one() {
        let a = 10.0;
        let d = B.discrete_overshoot(a, 100.0);
        assert!(d > 0.0 && d <= a * a / 200.0, "{d}");
        assert_eq!(B.discrete_overshoot(-1.0, 100.0), 0.0);
    }

    #[test]
    fn history_shift_and_push() {
        let mut h = History { q: [1.0, 2.0, 3.0] };
        h.shift(0.5);
        assert_eq!(h.q, [1.5, 2.5, 3.5]);
        h.push(9.0);
        assert_eq!(h.q, [2.5, 3.5, 9.0]);
    }
}
