//! The follower: the finite-gain tracker of the modified reference `r̃` of one DoF.
//!
//! Every tick the follower gets the next sample of `r̃` and emits the next commanded sample.
//! Three laws, chosen per tick (see `docs/limiter.md` for the derivation and measurements):
//!
//! - **Pass-through (deadbeat capture).** If emitting `r̃` is admissible and so are the two
//!   samples after it that continue `r̃` with zero jerk, `r̃` is emitted unchanged. On a
//!   feasible reference the output therefore *is* the reference, bit for bit.
//! - **Linear law.** Otherwise, for small corrections, a discrete linear law with a triple
//!   pole `p` per tick on the error samples `e = y − r̃`: aim for
//!   `y* = r̃ + 3p·e_k − 3p²·e_{k−1} + p³·e_{k−2}`, clamped into the admissible jerk interval.
//!   A finite gain: when the reference's own jerk is beyond the limit (a ripple, a spline
//!   through noisy frames) the clamp cuts the peaks and the error stays bounded instead of
//!   exciting itself.
//! - **Minimum-time law.** On a clean reference (its own peak-held jerk within half the
//!   limit), and on a jerky one for large corrections (the linear law asks for more than
//!   twice the jerk limit beyond the reference's own): the jerk whose braking stop point of
//!   the error lands on zero (bisection on the jerk; braking with 98 % of the jerk limit,
//!   60 % when the reference is jerky). On a jerky reference it hands back to the linear law,
//!   with hysteresis, once the correction is small again; on a clean one pass-through
//!   captures the reference.

use crate::sample::{Bounds, FdState, History};

/// Triple pole of the linear law, per tick.
const POLE: f64 = 0.9;
/// The linear law hands over to the minimum-time law beyond this correction jerk (× jmax).
const ENTER_MIN_TIME: f64 = 2.0;
/// ... and takes over again below this one (× jmax),
const LEAVE_MIN_TIME: f64 = 1.0;
/// ... with an error below this (unit of the joint),
const LEAVE_ERROR: f64 = 0.05;
/// ... on a reference whose peak-held jerk is above this (× jmax).
const JERKY: f64 = 0.5;
/// Braking jerk of the minimum-time law (× jmax) on a clean reference,
const BRAKE_CLEAN: f64 = 0.98;
/// ... and on a jerky one (room left for the reference's own jerk).
const BRAKE_JERKY: f64 = 0.6;
/// Braking acceleration of the minimum-time law (× amax).
const BRAKE_ACC: f64 = 0.98;
/// Time constant of the peak-hold of the reference's |jerk|, s.
const PEAK_TAU: f64 = 0.2;
/// Bisection steps of the minimum-time law.
const BISECT: u32 = 50;

/// Which law corrected the last sample.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub(crate) enum Law {
    /// Emitted `r̃` unchanged.
    #[default]
    PassThrough,
    /// The linear law.
    Linear,
    /// The minimum-time law.
    MinTime,
}

/// What the follower emitted.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Emitted {
    /// The commanded sample.
    pub(crate) x: f64,
    /// The law that produced it.
    pub(crate) law: Law,
    /// The law's sample had to be clamped into the admissible interval.
    pub(crate) clamped: bool,
    /// The last-resort position clamp changed it (expected never to happen).
    pub(crate) position_clamped: bool,
}

/// Follower state of one DoF.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Follower {
    /// The last three samples of `r̃` (aligned with the commanded history).
    pub(crate) r: History,
    min_time: bool,
    jerk_peak: f64,
}

impl Follower {
    /// A follower whose `r̃` history is `h` (equal to the output's: no error).
    pub(crate) const fn new(h: History) -> Self {
        Self {
            r: h,
            min_time: false,
            jerk_peak: 0.0,
        }
    }

    /// Restarts with `r̃` history `h`, keeping nothing of the past corrections.
    pub(crate) fn restart(&mut self, h: History) {
        *self = Self::new(h);
    }

    /// The next commanded sample after the output history `out`, for the next `r̃` sample
    /// `x`; `jerk` is the reference's own jerk (without the seam offset's), which decides
    /// whether the reference is jerky. Appends `x` to the follower's `r̃` history (the caller
    /// appends the result to `out`).
    pub(crate) fn step(&mut self, b: &Bounds, out: &History, x: f64, jerk: f64) -> Emitted {
        let dt = b.dt;
        let jmax = b.lim.jmax;
        let s = out.fd(dt);
        let sr = self.r.fd(dt);
        let (sr1, jr1) = sr.next(x, dt);
        let j = if jerk.is_finite() {
            libm::fabs(jerk)
        } else {
            0.0
        };
        self.jerk_peak = j.max(self.jerk_peak * libm::exp(-dt / PEAK_TAU));
        let exact = self.r == *out;
        // The error samples e_{k−2}, e_{k−1}, e_k (before this tick).
        let [o0, o1, o2] = out.q;
        let [r0, r1, r2] = self.r.q;
        let (e0, e1, e2) = (o0 - r0, o1 - r1, o2 - r2);
        self.r.push(x);
        if deadbeat(b, &s, &sr, x, exact) {
            self.min_time = false;
            return Emitted {
                x,
                law: Law::PassThrough,
                clamped: false,
                position_clamped: false,
            };
        }
        let e_des = 3.0 * POLE * e2 - 3.0 * POLE * POLE * e1 + POLE * POLE * POLE * e0;
        let (_, u_lin) = s.next(x + e_des, dt);
        let w = libm::fabs(u_lin - jr1);
        let jerky = self.jerk_peak > JERKY * jmax;
        if !jerky || (!self.min_time && w > ENTER_MIN_TIME * jmax) {
            // A clean reference is rejoined in minimum time and captured by pass-through; a
            // jerky one only for large corrections.
            self.min_time = true;
        } else if self.min_time && w < LEAVE_MIN_TIME * jmax && libm::fabs(e2) < LEAVE_ERROR {
            self.min_time = false;
        }
        let (u, law) = if self.min_time {
            let brake = if jerky { BRAKE_JERKY } else { BRAKE_CLEAN } * jmax;
            (min_time_jerk(b, &s, &sr1, jr1, brake), Law::MinTime)
        } else {
            (u_lin, Law::Linear)
        };
        let want = s.position_for_jerk(u, dt);
        if b.admissible(&s, want) {
            return Emitted {
                x: want,
                law,
                clamped: false,
                position_clamped: false,
            };
        }
        let c = b.clamp(&s, want);
        Emitted {
            x: c.x,
            law,
            clamped: true,
            position_clamped: c.position_clamped,
        }
    }
}

/// Pass-through test: emitting `x` is admissible, and so are the two zero-jerk continuations
/// of `r̃` after it (so that the error, once zero, can stay zero). When the output already
/// equals `r̃` exactly, the continuation is the output's own and admissibility of `x` (which
/// includes viability) is enough.
fn deadbeat(b: &Bounds, s: &FdState, sr: &FdState, x: f64, exact: bool) -> bool {
    if !b.admissible(s, x) {
        return false;
    }
    if exact {
        return true;
    }
    let dt = b.dt;
    let (mut o, _) = s.next(x, dt);
    let (mut r, _) = sr.next(x, dt);
    for _ in 0..2 {
        let xn = r.position_for_jerk(0.0, dt);
        if !b.admissible(&o, xn) {
            return false;
        }
        o = o.next(xn, dt).0;
        r = r.next(xn, dt).0;
    }
    true
}

/// The jerk whose resulting error state has its braking stop point on zero: the error after
/// commanding jerk `u` from `s` against `r̃`'s next state `sr1` (reached with jerk `jr1`),
/// braked time-optimally with jerk `brake` and the acceleration the reference leaves free.
fn min_time_jerk(b: &Bounds, s: &FdState, sr1: &FdState, jr1: f64, brake: f64) -> f64 {
    let dt = b.dt;
    let ab = BRAKE_ACC * b.lim.amax;
    let arc = (sr1.a + jr1 * dt).clamp(-0.9 * ab, 0.9 * ab);
    let (alo, ahi) = (-ab - arc, ab - arc);
    let stop_point = |u: f64| {
        let (o, _) = s.next(s.position_for_jerk(u, dt), dt);
        let (ep, ev, ea) = (o.p - sr1.p, o.v - sr1.v, o.a - sr1.a);
        let w = u - jr1;
        let vc = ev + 0.5 * ea * dt + w * dt * dt / 3.0;
        let ac = ea + w * dt;
        ep + stop_distance(vc, ac, brake, alo, ahi)
    };
    let (lo, hi) = b.jerk_interval(s);
    if stop_point(hi) <= 0.0 {
        return hi;
    }
    if stop_point(lo) >= 0.0 {
        return lo;
    }
    let (mut a, mut c) = (lo, hi);
    for _ in 0..BISECT {
        let m = 0.5 * (a + c);
        if stop_point(m) < 0.0 {
            a = m;
        } else {
            c = m;
        }
    }
    0.5 * (a + c)
}

/// Signed displacement of the time-optimal stop from the continuous state (v, a) to
/// (0, 0) with jerk bound `j` and acceleration window `[alo, ahi]` (`alo < 0 < ahi`).
pub(crate) fn stop_distance(v: f64, a: f64, j: f64, alo: f64, ahi: f64) -> f64 {
    // Which way the stop brakes: the velocity reached when a is brought to zero.
    let vz = v + a * libm::fabs(a) / (2.0 * j);
    if vz == 0.0 {
        let t = libm::fabs(a) / j;
        let jj = if a > 0.0 { -j } else { j };
        return v * t + a * t * t / 2.0 + jj * t * t * t / 6.0;
    }
    if vz < 0.0 {
        return -brake_positive(-v, -a, j, -ahi);
    }
    brake_positive(v, a, j, alo)
}

/// Displacement of braking a state whose zero-acceleration velocity is positive: jerk −j to
/// the peak deceleration (at most `−alo`), hold, jerk +j back to zero acceleration.
fn brake_positive(v: f64, a: f64, j: f64, alo: f64) -> f64 {
    let am = -alo;
    let mut ap = -libm::sqrt(((a * a + 2.0 * j * v) / 2.0).max(0.0));
    let mut hold = 0.0;
    if ap < -am {
        ap = -am;
        hold = ((-v - (a * a - 2.0 * ap * ap) / (2.0 * j)) / ap).max(0.0);
    }
    let t1 = (a - ap) / j;
    let mut x = v * t1 + a * t1 * t1 / 2.0 - j * t1 * t1 * t1 / 6.0;
    let v1 = v + a * t1 - j * t1 * t1 / 2.0;
    x += v1 * hold + ap * hold * hold / 2.0;
    let v2 = v1 + ap * hold;
    let t3 = -ap / j;
    x + v2 * t3 + ap * t3 * t3 / 2.0 + j * t3 * t3 * t3 / 6.0
}
