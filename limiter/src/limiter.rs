//! The jerk limiter of one actuator group.
//!
//! Every tick the limiter receives the reference position for the next tick and emits the
//! commanded position. Three regimes:
//!
//! - **Pass-through**: the reference sample is admissible (finite-difference velocity,
//!   acceleration and jerk within the limits, inside `[min, max]`, and viable: the limiter
//!   can still brake within the velocity and position limits from it). It is emitted
//!   unchanged, so the output carries the reference's own jerk.
//! - **Rejoin**: the sample is not admissible (a seam jump, a wild chunk). The limiter plans
//!   a time-optimal Ruckig trajectory of the *error* `e = output − reference` from its
//!   current value to zero, per DoF, in the frame moving with the reference: the error's
//!   velocity and acceleration windows are the joint limits shifted by the reference's
//!   velocity and acceleration, its jerk limit the joint's less the reference's jerk (each
//!   window keeps a floor, see `ErrorWindow`). It then emits `reference + e(t)` every tick.
//!   Because the plan is relative to the actual reference, the output meets the reference
//!   exactly when the plan ends, and `e ≡ 0` afterwards: the hand-back to pass-through
//!   needs no re-targeting. The plan is recomputed when the reference jumps again, when a
//!   sample had to be clamped, and every 25 ticks (`REPLAN_TICKS`) from the state reached,
//!   so that it follows the reference's velocity and acceleration as they change. For a reference at rest (e.g. one clamped at
//!   a position limit) the plan also carries the joint's position range, shifted into error
//!   space, so it approaches a limit at rest.
//! - **Stopping / Holding**: a jerk-limited Ruckig stop (velocity interface, target v = 0,
//!   a = 0) from the current state, then holding the reached position.
//!
//! Whatever the plan proposes, every emitted sample is checked against the
//! finite-difference limits; a sample that fails is replaced by the admissible sample
//! closest in jerk (the clamp of `sample.rs`) and counted as a fallback.
//!
//! Ruckig is always started from the continuous state of the quadratic through the last
//! three emitted samples (`p`, `v + a·dt/2`, `a`), so the spliced trajectory is C² with
//! bounded jerk and its samples keep the finite-difference limits at the junction.

use crate::limits::{JointLimits, LimitsError};
use crate::reference::{RefEvent, Tracker};
use crate::sample::{Bounds, History};
use alloc::boxed::Box;
use core::fmt;
use rsruckig::brake::stop_distance_third_order;
use rsruckig::prelude::{
    ControlInterface, DataArrayOrVec, InputParameter, Ruckig, RuckigResult, Synchronization,
    ThrowErrorHandler, Trajectory,
};

/// What the limiter is doing.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// The reference is emitted unchanged.
    PassThrough,
    /// A time-optimal rejoin of the moving reference is in progress.
    Rejoin,
    /// A jerk-limited stop is in progress.
    Stopping,
    /// At rest, holding the last position.
    Holding,
}

/// Counters of a [`Limiter`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LimiterStats {
    /// Ticks that ended in pass-through.
    pub pass_through_ticks: u64,
    /// Ticks that ended in rejoin.
    pub rejoin_ticks: u64,
    /// Ticks that ended stopping.
    pub stopping_ticks: u64,
    /// Ticks that ended holding.
    pub holding_ticks: u64,
    /// Rejoins started (from pass-through, holding or stopping).
    pub rejoins_started: u64,
    /// Plans recomputed within a rejoin or a stop (new jump, clamped sample, failed hand-back).
    pub replans: u64,
    /// Stops started.
    pub stops_started: u64,
    /// Reference jumps detected (a reference sample whose own jerk exceeds the limit).
    pub jumps: u64,
    /// References refused: wrong length or a non-finite value.
    pub invalid_references: u64,
    /// Ruckig calculations that failed (the tick then falls back to the clamp).
    pub ruckig_errors: u64,
    /// Samples replaced by the clamp because they would have broken a limit.
    pub fallbacks: u64,
    /// Samples changed by the last-resort position clamp (expected to stay zero).
    pub position_clamps: u64,
}

/// Why [`Limiter::new`] refused its arguments.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LimiterError {
    /// No joint limits were given.
    NoDof,
    /// More joints than the group's capacity `N`.
    TooManyDof,
    /// The servo period is not a finite positive number.
    InvalidPeriod,
    /// The limits of one joint are invalid.
    InvalidLimits {
        /// Index of the joint.
        dof: usize,
        /// What is wrong with them.
        error: LimitsError,
    },
}

impl fmt::Display for LimiterError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NoDof => f.write_str("no joint limits given"),
            Self::TooManyDof => f.write_str("more joints than the limiter's capacity"),
            Self::InvalidPeriod => f.write_str("servo period must be finite and positive"),
            Self::InvalidLimits { dof, error } => write!(f, "joint {dof}: {error}"),
        }
    }
}

impl core::error::Error for LimiterError {}

/// Ruckig and its buffers, allocated once in [`Limiter::new`].
struct Planner<const N: usize> {
    otg: Ruckig<N, ThrowErrorHandler>,
    input: InputParameter<N>,
    traj: Trajectory<N>,
    pos: DataArrayOrVec<f64, N>,
}

fn put<const N: usize>(d: &mut DataArrayOrVec<f64, N>, i: usize, x: f64) {
    if let Some(e) = d.get_mut(i) {
        *e = x;
    }
}

fn put_opt<const N: usize>(d: &mut Option<DataArrayOrVec<f64, N>>, i: usize, x: f64) {
    if let Some(d) = d.as_mut() {
        put(d, i, x);
    }
}

/// Smallest fraction of the joint's acceleration and jerk limits a rejoin plans with,
/// however hard the reference accelerates: the output carries the reference's acceleration
/// and jerk on top of the plan's.
const ERROR_FLOOR: f64 = 0.5;

/// A rejoin is replanned at least this often (ticks) from the state it reached, so that it
/// follows the reference's velocity and acceleration as they change.
const REPLAN_TICKS: u64 = 25;

/// Error state and reference figures of one DoF at the start of a rejoin.
#[derive(Clone, Copy, Debug, Default)]
struct ErrorStart {
    on: bool,
    /// Reference position.
    rp: f64,
    p: f64,
    v: f64,
    a: f64,
    vr: f64,
    ar: f64,
    jr: f64,
}

/// Limits of the error `output − reference` during a rejoin: the joint's limits less 2 %,
/// shifted by the reference's current velocity and acceleration (the jerk window less the
/// reference's jerk). The velocity windows keep at least 5 % of the limit on both sides of
/// zero; the acceleration and jerk windows at least [`ERROR_FLOOR`] of it. The reference's
/// acceleration and jerk are momentary figures (a spline through noisy frames swings both
/// at every knot, often beyond the limits), and a window squeezed to nothing by one extreme
/// sample would plan a rejoin of minutes for a reference that is gone a few ticks later.
/// When the reference's own acceleration or jerk adds to the plan's beyond a limit, the
/// sample is inadmissible: the clamp replaces it and the rejoin is replanned from there.
#[derive(Clone, Copy, Debug, PartialEq)]
struct ErrorWindow {
    vmin: f64,
    vmax: f64,
    amin: f64,
    amax: f64,
    jmax: f64,
}

impl ErrorStart {
    /// Position limits of the error, for a reference at rest (then the joint's range shifted
    /// by the reference position is static; infinite otherwise). Widened, where the error
    /// cannot stop inside them with the window's limits, to just contain that stop, so that
    /// Ruckig always finds a profile (the clamp handles the excess, which is a rounding-size
    /// difference between the two stop estimates).
    fn position_window(&self, l: &JointLimits, w: &ErrorWindow) -> (f64, f64) {
        if self.vr != 0.0 || self.ar != 0.0 || self.jr != 0.0 {
            return (f64::NEG_INFINITY, f64::INFINITY);
        }
        let slack = 1e-9 * (1.0 + libm::fabs(l.max) + libm::fabs(l.min));
        let up = stop_distance_third_order(self.v, self.a, w.amin, w.jmax);
        let down = stop_distance_third_order(-self.v, -self.a, -w.amax, w.jmax);
        let hi = (l.max - self.rp).max(self.p + up + slack).max(slack);
        let lo = (l.min - self.rp).min(self.p - down - slack).min(-slack);
        (lo, hi)
    }
}

impl ErrorWindow {
    fn new(l: &JointLimits, e: &ErrorStart) -> Self {
        // The windows contain the current error state as long as it keeps 0.5 % off the
        // joint limits at the reference's current state, so that Ruckig does not brake a
        // state that is fine (e.g. a hard deceleration toward a position limit).
        let (v_in, a_in) = (0.995 * l.vmax, 0.995 * l.amax);
        let ev = e.v.clamp(-v_in - e.vr, v_in - e.vr);
        let ea = e.a.clamp(-a_in - e.ar, a_in - e.ar);
        Self {
            vmin: (-0.98 * l.vmax - e.vr).min(-0.05 * l.vmax).min(ev),
            vmax: (0.98 * l.vmax - e.vr).max(0.05 * l.vmax).max(ev),
            amin: (-0.98 * l.amax - e.ar).min(-ERROR_FLOOR * l.amax).min(ea),
            amax: (0.98 * l.amax - e.ar).max(ERROR_FLOOR * l.amax).max(ea),
            jmax: (0.98 * l.jmax - libm::fabs(e.jr)).max(ERROR_FLOOR * l.jmax),
        }
    }
}

impl<const N: usize> Planner<N> {
    fn new(dt: f64) -> Self {
        let mut input = InputParameter::<N>::new(None);
        input.synchronization = Synchronization::None;
        input.min_velocity = Some(DataArrayOrVec::new(None, -1.0));
        input.min_acceleration = Some(DataArrayOrVec::new(None, -1.0));
        input.min_position = Some(DataArrayOrVec::new(None, f64::NEG_INFINITY));
        input.max_position = Some(DataArrayOrVec::new(None, f64::INFINITY));
        for i in 0..N {
            put(&mut input.max_velocity, i, 1.0);
            put(&mut input.max_acceleration, i, 1.0);
            put(&mut input.max_jerk, i, 1.0);
            if let Some(e) = input.enabled.get_mut(i) {
                *e = false;
            }
        }
        Self {
            otg: Ruckig::new(None, dt),
            input,
            traj: Trajectory::new(None),
            pos: DataArrayOrVec::new(None, 0.0),
        }
    }

    fn set_enabled(&mut self, i: usize, on: bool) {
        if let Some(e) = self.input.enabled.get_mut(i) {
            *e = on;
        }
        if !on {
            put(&mut self.input.current_position, i, 0.0);
            put(&mut self.input.current_velocity, i, 0.0);
            put(&mut self.input.current_acceleration, i, 0.0);
            put(&mut self.input.target_position, i, 0.0);
            put(&mut self.input.target_velocity, i, 0.0);
            put(&mut self.input.target_acceleration, i, 0.0);
            put_opt(&mut self.input.min_position, i, f64::NEG_INFINITY);
            put_opt(&mut self.input.max_position, i, f64::INFINITY);
        }
    }

    /// Runs Ruckig on the prepared input. `true` on success.
    fn calculate(&mut self) -> bool {
        matches!(
            self.otg.calculate(&self.input, &mut self.traj),
            Ok(RuckigResult::Working)
        )
    }

    /// Samples the plan at `t` into `self.pos`.
    fn sample(&mut self, t: f64) {
        let mut section = None;
        self.traj.at_time(
            t,
            &mut Some(&mut self.pos),
            &mut None,
            &mut None,
            &mut None,
            &mut section,
        );
    }
}

/// One actuator group of up to `N` DoF with per-DoF limits.
///
/// `N` is the capacity; `dof() ≤ N` joints are used. Unused DoFs are disabled in Ruckig and
/// cost a few comparisons per tick.
pub struct Limiter<const N: usize> {
    dof: usize,
    dt: f64,
    bounds: [Bounds; N],
    hist: [History; N],
    refs: [Tracker; N],
    target: [f64; N],
    next: [f64; N],
    pos: [f64; N],
    vel: [f64; N],
    acc: [f64; N],
    in_plan: [bool; N],
    mode: Mode,
    stats: LimiterStats,
    planner: Box<Planner<N>>,
    plan_valid: bool,
    plan_tick: u64,
    replan: bool,
}

impl<const N: usize> fmt::Debug for Limiter<N> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Limiter")
            .field("dof", &self.dof)
            .field("dt", &self.dt)
            .field("mode", &self.mode)
            .field("position", &self.position())
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

/// Placeholder limits of unused DoFs.
const UNUSED: JointLimits = JointLimits {
    min: -1.0,
    max: 1.0,
    vmax: 1.0,
    amax: 1.0,
    jmax: 1.0,
};

impl<const N: usize> Limiter<N> {
    /// A limiter for `limits.len()` joints at servo period `dt` seconds, at rest at 0 (clamped
    /// into each joint's range). Allocates Ruckig's buffers; nothing allocates afterwards.
    pub fn new(limits: &[JointLimits], dt: f64) -> Result<Self, LimiterError> {
        if !dt.is_finite() || dt <= 0.0 {
            return Err(LimiterError::InvalidPeriod);
        }
        if limits.is_empty() {
            return Err(LimiterError::NoDof);
        }
        if limits.len() > N {
            return Err(LimiterError::TooManyDof);
        }
        let mut bounds = [Bounds { lim: UNUSED, dt }; N];
        for (i, (b, l)) in bounds.iter_mut().zip(limits).enumerate() {
            l.validate()
                .map_err(|error| LimiterError::InvalidLimits { dof: i, error })?;
            b.lim = *l;
        }
        let mut limiter = Self {
            dof: limits.len(),
            dt,
            bounds,
            hist: [History::default(); N],
            refs: [Tracker::default(); N],
            target: [0.0; N],
            next: [0.0; N],
            pos: [0.0; N],
            vel: [0.0; N],
            acc: [0.0; N],
            in_plan: [false; N],
            mode: Mode::Holding,
            stats: LimiterStats::default(),
            planner: Box::new(Planner::new(dt)),
            plan_valid: false,
            plan_tick: 0,
            replan: false,
        };
        limiter.reset(&[]);
        Ok(limiter)
    }

    /// Number of joints in use.
    pub fn dof(&self) -> usize {
        self.dof
    }

    /// Servo period, s.
    pub fn period(&self) -> f64 {
        self.dt
    }

    /// Limits of the joints in use.
    pub fn limits(&self) -> impl Iterator<Item = JointLimits> + '_ {
        self.bounds.iter().take(self.dof).map(|b| b.lim)
    }

    /// At rest at `position` (clamped into the limits). Missing or non-finite entries keep
    /// the joint's current position. The reference history restarts at the same state.
    pub fn reset(&mut self, position: &[f64]) {
        for i in 0..self.dof {
            let current = self.pos.get(i).copied().unwrap_or(0.0);
            let p = position
                .get(i)
                .copied()
                .filter(|x| x.is_finite())
                .unwrap_or(current);
            self.set_history(i, |b| History::rest(b.lim.clamp_position(p)));
        }
        self.mode = Mode::Holding;
        self.plan_valid = false;
        self.replan = false;
    }

    /// Starts in pass-through at the continuous state (`position`, `velocity`,
    /// `acceleration`), e.g. the reference's state at the current tick, so that a moving
    /// reference is followed from the first tick. Position is clamped into the range,
    /// velocity and acceleration into their limits; missing or non-finite entries count as
    /// 0 (velocity, acceleration) or the current position.
    pub fn reset_state(&mut self, position: &[f64], velocity: &[f64], acceleration: &[f64]) {
        let dt = self.dt;
        let finite = |s: &[f64], i: usize| s.get(i).copied().filter(|x| x.is_finite());
        for i in 0..self.dof {
            let current = self.pos.get(i).copied().unwrap_or(0.0);
            let p = finite(position, i).unwrap_or(current);
            let v = finite(velocity, i).unwrap_or(0.0);
            let a = finite(acceleration, i).unwrap_or(0.0);
            self.set_history(i, |b| {
                let l = b.lim;
                History::from_state(
                    l.clamp_position(p),
                    v.clamp(-l.vmax, l.vmax),
                    a.clamp(-l.amax, l.amax),
                    dt,
                )
            });
        }
        self.mode = Mode::PassThrough;
        self.plan_valid = false;
        self.replan = false;
    }

    fn set_history(&mut self, i: usize, make: impl FnOnce(&Bounds) -> History) {
        let dt = self.dt;
        let Some(b) = self.bounds.get(i) else { return };
        let h = make(b);
        let s = h.fd(dt);
        if let Some(x) = self.hist.get_mut(i) {
            *x = h;
        }
        if let Some(x) = self.refs.get_mut(i) {
            *x = Tracker::with_history(h);
        }
        if let Some(x) = self.pos.get_mut(i) {
            *x = s.p;
        }
        if let Some(x) = self.vel.get_mut(i) {
            *x = s.v;
        }
        if let Some(x) = self.acc.get_mut(i) {
            *x = s.a;
        }
    }

    /// One servo tick. `reference` is the reference position for the next tick (length
    /// `dof`). Returns the commanded positions for the next tick.
    ///
    /// A reference of the wrong length or with a non-finite value counts as no reference:
    /// the group stops (Stopping, then Holding) and the event is counted.
    pub fn step(&mut self, reference: &[f64]) -> &[f64] {
        let ok = reference.len() == self.dof && reference.iter().all(|x| x.is_finite());
        if !ok {
            self.stats.invalid_references += 1;
            for r in self.refs.iter_mut() {
                r.invalidate();
            }
            self.stop_tick();
            return self.finish();
        }
        let dt = self.dt;
        let mut event = false;
        for (((t, r), b), x) in self
            .target
            .iter_mut()
            .zip(self.refs.iter_mut())
            .zip(&self.bounds)
            .zip(reference)
        {
            *t = b.lim.clamp_position(*x);
            let jtol = b.lim.jmax * (1.0 + 1e-9);
            match r.observe(*t, jtol, b.lim.amax * dt * dt, dt) {
                RefEvent::Consistent => {}
                RefEvent::Jump => {
                    event = true;
                    self.stats.jumps += 1;
                }
                RefEvent::Rebased => event = true,
            }
        }
        match self.mode {
            Mode::PassThrough | Mode::Holding => {
                if self.targets_admissible() {
                    self.next = self.target;
                    self.mode = Mode::PassThrough;
                } else {
                    self.plan_rejoin(true);
                    self.rejoin_tick();
                }
            }
            Mode::Rejoin => {
                if event || self.replan || !self.plan_valid || self.plan_tick >= REPLAN_TICKS {
                    self.plan_rejoin(false);
                }
                self.rejoin_tick();
            }
            Mode::Stopping => {
                self.plan_rejoin(true);
                self.rejoin_tick();
            }
        }
        for (r, t) in self.refs.iter_mut().zip(&self.target).take(self.dof) {
            r.commit(*t);
        }
        self.finish()
    }

    /// Jerk-limited stop to rest (v = 0, a = 0) from the current state; call every tick
    /// while stopping (underrun, timeout, faults, e-stop). Holds once at rest.
    pub fn step_stop(&mut self) -> &[f64] {
        self.stop_tick();
        self.finish()
    }

    /// What the limiter is doing.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// Last commanded positions.
    pub fn position(&self) -> &[f64] {
        self.pos.get(..self.dof).unwrap_or(&[])
    }

    /// Finite-difference velocity of the last commanded positions.
    pub fn velocity(&self) -> &[f64] {
        self.vel.get(..self.dof).unwrap_or(&[])
    }

    /// Finite-difference acceleration of the last commanded positions.
    pub fn acceleration(&self) -> &[f64] {
        self.acc.get(..self.dof).unwrap_or(&[])
    }

    /// Counters.
    pub fn stats(&self) -> LimiterStats {
        self.stats
    }

    /// Duration (s) of the plan in force while rejoining or stopping, from when it was
    /// computed; `None` in pass-through, holding, or when no plan could be computed.
    pub fn plan_duration(&self) -> Option<f64> {
        match self.mode {
            Mode::Rejoin | Mode::Stopping if self.plan_valid => {
                Some(self.planner.traj.get_duration())
            }
            _ => None,
        }
    }

    /// Are all reference samples of this tick admissible as they are?
    fn targets_admissible(&self) -> bool {
        let dt = self.dt;
        self.bounds
            .iter()
            .zip(&self.hist)
            .zip(&self.target)
            .take(self.dof)
            .all(|((b, h), x)| b.admissible(&h.fd(dt), *x))
    }

    /// Emits `x` for DoF `i` if admissible, else its clamp; returns whether it fell back.
    fn emit(&mut self, i: usize, x: f64) -> bool {
        let dt = self.dt;
        let (Some(b), Some(h), Some(n)) =
            (self.bounds.get(i), self.hist.get(i), self.next.get_mut(i))
        else {
            return false;
        };
        let s = h.fd(dt);
        if b.admissible(&s, x) {
            *n = x;
            return false;
        }
        let c = b.clamp(&s, x);
        *n = c.x;
        self.stats.fallbacks += 1;
        if c.position_clamped {
            self.stats.position_clamps += 1;
        }
        true
    }

    /// Plans the error `output − reference` to zero (see the module documentation).
    fn plan_rejoin(&mut self, start: bool) {
        if start {
            self.stats.rejoins_started += 1;
        } else {
            self.stats.replans += 1;
        }
        self.mode = Mode::Rejoin;
        self.plan_tick = 0;
        self.replan = false;
        let dt = self.dt;
        let mut starts = [ErrorStart::default(); N];
        for (((e, b), h), r) in starts
            .iter_mut()
            .zip(&self.bounds)
            .zip(&self.hist)
            .zip(&self.refs)
            .take(self.dof)
        {
            let o = h.fd(dt);
            // The reference's state, clamped into the joint limits: a reference moving
            // faster than the joint can is rejoined as if it moved at the limit.
            let mut s = r.state(dt);
            s.v = s.v.clamp(-b.lim.vmax, b.lim.vmax);
            s.a = s.a.clamp(-b.lim.amax, b.lim.amax);
            let (p, v, a) = (o.p - s.p, o.v - s.v, o.a - s.a);
            let tiny = 1e-12 * (1.0 + libm::fabs(o.p));
            e.on =
                libm::fabs(p) > tiny || libm::fabs(v) * dt > tiny || libm::fabs(a) * dt * dt > tiny;
            e.rp = s.p;
            e.p = p;
            e.v = v + 0.5 * a * dt;
            e.a = a;
            e.vr = s.continuous_velocity(dt);
            e.ar = s.a;
            e.jr = r.jerk().clamp(-b.lim.jmax, b.lim.jmax);
        }
        let pl = &mut *self.planner;
        pl.input.control_interface = ControlInterface::Position;
        for (i, (e, b)) in starts.iter().zip(&self.bounds).enumerate() {
            let on = i < self.dof && e.on;
            pl.set_enabled(i, on);
            if let Some(f) = self.in_plan.get_mut(i) {
                *f = on;
            }
            if !on {
                continue;
            }
            let w = ErrorWindow::new(&b.lim, e);
            let inp = &mut pl.input;
            put(&mut inp.current_position, i, e.p);
            put(&mut inp.current_velocity, i, e.v);
            put(&mut inp.current_acceleration, i, e.a);
            put(&mut inp.target_position, i, 0.0);
            put(&mut inp.target_velocity, i, 0.0);
            put(&mut inp.target_acceleration, i, 0.0);
            put(&mut inp.max_jerk, i, w.jmax);
            put(&mut inp.max_acceleration, i, w.amax);
            put_opt(&mut inp.min_acceleration, i, w.amin);
            put(&mut inp.max_velocity, i, w.vmax);
            put_opt(&mut inp.min_velocity, i, w.vmin);
            let (lo, hi) = e.position_window(&b.lim, &w);
            put_opt(&mut inp.min_position, i, lo);
            put_opt(&mut inp.max_position, i, hi);
        }
        self.plan_valid = pl.calculate();
        if !self.plan_valid {
            self.stats.ruckig_errors += 1;
        }
    }

    /// One tick of a rejoin: `reference + e(t)`, or the hand-back once the plan is over.
    fn rejoin_tick(&mut self) {
        let dt = self.dt;
        self.plan_tick += 1;
        if self.plan_valid && self.plan_tick as f64 * dt >= self.planner.traj.get_duration() {
            if self.targets_admissible() {
                self.next = self.target;
                self.mode = Mode::PassThrough;
                return;
            }
            self.plan_rejoin(false);
            self.plan_tick = 1;
        }
        if !self.plan_valid {
            for i in 0..self.dof {
                let x = self.target.get(i).copied().unwrap_or(0.0);
                self.emit(i, x);
            }
            self.replan = true;
            return;
        }
        self.planner.sample(self.plan_tick as f64 * dt);
        let mut fell_back = false;
        for i in 0..self.dof {
            let r = self.target.get(i).copied().unwrap_or(0.0);
            let e = if self.in_plan.get(i).copied().unwrap_or(false) {
                self.planner.pos.get(i).copied().unwrap_or(0.0)
            } else {
                0.0
            };
            fell_back |= self.emit(i, r + e);
        }
        if fell_back {
            self.replan = true;
        }
    }

    /// Plans a jerk-limited stop from the current state.
    fn plan_stop(&mut self, start: bool) {
        if start {
            self.stats.stops_started += 1;
        } else {
            self.stats.replans += 1;
        }
        self.mode = Mode::Stopping;
        self.plan_tick = 0;
        self.replan = false;
        let dt = self.dt;
        let pl = &mut *self.planner;
        pl.input.control_interface = ControlInterface::Velocity;
        for (i, (b, h)) in self.bounds.iter().zip(&self.hist).enumerate() {
            let on = i < self.dof;
            pl.set_enabled(i, on);
            if let Some(f) = self.in_plan.get_mut(i) {
                *f = on;
            }
            if !on {
                continue;
            }
            let s = h.fd(dt);
            let l = b.lim;
            let inp = &mut pl.input;
            put(&mut inp.current_position, i, s.p);
            put(&mut inp.current_velocity, i, s.continuous_velocity(dt));
            put(&mut inp.current_acceleration, i, s.a);
            put(&mut inp.target_position, i, s.p);
            put(&mut inp.target_velocity, i, 0.0);
            put(&mut inp.target_acceleration, i, 0.0);
            put(&mut inp.max_jerk, i, 0.99 * l.jmax);
            put(&mut inp.max_acceleration, i, 0.99 * l.amax);
            put_opt(&mut inp.min_acceleration, i, -0.99 * l.amax);
            put(&mut inp.max_velocity, i, l.vmax);
            put_opt(&mut inp.min_velocity, i, -l.vmax);
            put_opt(&mut inp.min_position, i, f64::NEG_INFINITY);
            put_opt(&mut inp.max_position, i, f64::INFINITY);
        }
        self.plan_valid = pl.calculate();
        if !self.plan_valid {
            self.stats.ruckig_errors += 1;
        }
    }

    /// One tick of stopping or holding.
    fn stop_tick(&mut self) {
        match self.mode {
            Mode::Holding => {
                for i in 0..self.dof {
                    let x = self.hist.get(i).map_or(0.0, |h| h.fd(self.dt).p);
                    self.emit(i, x);
                }
                return;
            }
            Mode::Stopping => {
                if self.replan {
                    self.plan_stop(false);
                }
            }
            Mode::PassThrough | Mode::Rejoin => self.plan_stop(true),
        }
        let dt = self.dt;
        self.plan_tick += 1;
        let t = self.plan_tick as f64 * dt;
        let in_plan = self.plan_valid && t < self.planner.traj.get_duration();
        if in_plan {
            self.planner.sample(t);
        }
        let mut fell_back = false;
        for i in 0..self.dof {
            let hold = self.hist.get(i).map_or(0.0, |h| h.fd(dt).p);
            let x = if in_plan {
                self.planner.pos.get(i).copied().unwrap_or(hold)
            } else {
                hold
            };
            fell_back |= self.emit(i, x);
        }
        if fell_back && in_plan {
            self.replan = true;
        }
        if !in_plan {
            let at_rest = self
                .hist
                .iter()
                .zip(&self.next)
                .zip(&self.bounds)
                .take(self.dof)
                .all(|((h, x), b)| {
                    let (n, _) = h.fd(dt).next(*x, dt);
                    libm::fabs(n.v) <= 1e-9 * b.lim.vmax && libm::fabs(n.a) <= 1e-6 * b.lim.amax
                });
            if at_rest {
                self.mode = Mode::Holding;
            }
        }
    }

    /// Appends the emitted samples to the history, updates the state and the counters.
    fn finish(&mut self) -> &[f64] {
        let dt = self.dt;
        for ((((h, x), p), v), a) in self
            .hist
            .iter_mut()
            .zip(&self.next)
            .zip(self.pos.iter_mut())
            .zip(self.vel.iter_mut())
            .zip(self.acc.iter_mut())
            .take(self.dof)
        {
            h.push(*x);
            let s = h.fd(dt);
            *p = s.p;
            *v = s.v;
            *a = s.a;
        }
        match self.mode {
            Mode::PassThrough => self.stats.pass_through_ticks += 1,
            Mode::Rejoin => self.stats.rejoin_ticks += 1,
            Mode::Stopping => self.stats.stopping_ticks += 1,
            Mode::Holding => self.stats.holding_ticks += 1,
        }
        self.pos.get(..self.dof).unwrap_or(&[])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 0.004;
    const J: JointLimits = JointLimits {
        min: -1.0,
        max: 1.0,
        vmax: 2.0,
        amax: 10.0,
        jmax: 100.0,
    };

    #[test]
    fn new_refuses_bad_arguments() {
        assert_eq!(Limiter::<2>::new(&[], DT).err(), Some(LimiterError::NoDof));
        assert_eq!(
            Limiter::<2>::new(&[J; 3], DT).err(),
            Some(LimiterError::TooManyDof)
        );
        assert_eq!(
            Limiter::<2>::new(&[J], 0.0).err(),
            Some(LimiterError::InvalidPeriod)
        );
        assert_eq!(
            Limiter::<2>::new(&[J], f64::NAN).err(),
            Some(LimiterError::InvalidPeriod)
        );
        let bad = JointLimits { jmax: -1.0, ..J };
        assert_eq!(
            Limiter::<2>::new(&[J, bad], DT).err(),
            Some(LimiterError::InvalidLimits {
                dof: 1,
                error: LimitsError::NonPositiveRate
            })
        );
    }

    #[test]
    fn starts_at_rest_at_zero_clamped() {
        let high = JointLimits {
            min: 0.5,
            max: 2.0,
            ..J
        };
        let lim = Limiter::<4>::new(&[J, high], DT).unwrap();
        assert_eq!(lim.dof(), 2);
        assert_eq!(lim.position(), &[0.0, 0.5]);
        assert_eq!(lim.velocity(), &[0.0, 0.0]);
        assert_eq!(lim.mode(), Mode::Holding);
        assert_eq!(lim.plan_duration(), None);
    }

    #[test]
    fn reset_clamps_and_keeps_non_finite_entries() {
        let mut lim = Limiter::<4>::new(&[J, J], DT).unwrap();
        lim.reset(&[5.0, 0.25]);
        assert_eq!(lim.position(), &[1.0, 0.25]);
        lim.reset(&[f64::NAN]);
        assert_eq!(lim.position(), &[1.0, 0.25]);
    }

    #[test]
    fn holding_reference_passes_through() {
        let mut lim = Limiter::<4>::new(&[J], DT).unwrap();
        assert_eq!(lim.step(&[0.0]), &[0.0]);
        assert_eq!(lim.mode(), Mode::PassThrough);
        // A feasible nudge (jerk 50) passes through unchanged.
        let x = 50.0 * DT * DT * DT;
        assert_eq!(lim.step(&[x]), &[x]);
    }

    #[test]
    fn a_jump_starts_a_rejoin_with_a_plan() {
        let mut lim = Limiter::<4>::new(&[J], DT).unwrap();
        let out = lim.step(&[0.1])[0];
        assert!(out > 0.0 && out < 1e-5, "{out}");
        assert_eq!(lim.mode(), Mode::Rejoin);
        let t = lim.plan_duration().unwrap();
        assert!(t > 0.2 && t < 0.4, "{t}");
        assert_eq!(lim.stats().rejoins_started, 1);
        assert_eq!(lim.stats().jumps, 1);
    }

    #[test]
    fn error_window_shifts_by_the_reference_state_down_to_a_floor() {
        let e = ErrorStart {
            on: true,
            vr: 1.0,
            ar: 2.0,
            ..ErrorStart::default()
        };
        let w = ErrorWindow::new(&J, &e);
        assert!((w.vmax - (1.96 - 1.0)).abs() < 1e-12);
        assert!((w.vmin - (-1.96 - 1.0)).abs() < 1e-12);
        assert!((w.amax - (9.8 - 2.0)).abs() < 1e-12);
        assert!((w.amin - (-9.8 - 2.0)).abs() < 1e-12);
        // A reference at the acceleration limit leaves the plan half of it.
        let hard = ErrorStart { ar: 10.0, ..e };
        assert!((ErrorWindow::new(&J, &hard).amax - 5.0).abs() < 1e-12);
        assert!((w.jmax - 98.0).abs() < 1e-12);
        // A jerky reference leaves the plan less jerk, down to half the limit.
        let jerky = ErrorStart { jr: 30.0, ..e };
        assert!((ErrorWindow::new(&J, &jerky).jmax - 68.0).abs() < 1e-12);
        let wild = ErrorStart { jr: 300.0, ..e };
        assert!((ErrorWindow::new(&J, &wild).jmax - 50.0).abs() < 1e-12);
        // The current error state stays inside (up to 0.5 % off the joint's limit).
        let braking = ErrorStart { a: -11.9, ..e };
        assert!((ErrorWindow::new(&J, &braking).amin + 11.9).abs() < 1e-12);
        // A reference beyond the limits keeps 5 % of each window.
        let fast = ErrorStart { vr: 5.0, ..e };
        assert!((ErrorWindow::new(&J, &fast).vmax - 0.1).abs() < 1e-12);
    }

    #[test]
    fn position_window_only_for_a_reference_at_rest() {
        let w = ErrorWindow::new(&J, &ErrorStart::default());
        let at_rest = ErrorStart {
            rp: 0.5,
            p: -0.1,
            ..ErrorStart::default()
        };
        assert_eq!(at_rest.position_window(&J, &w), (-1.5, 0.5));
        let moving = ErrorStart { vr: 0.1, ..at_rest };
        assert_eq!(
            moving.position_window(&J, &w),
            (f64::NEG_INFINITY, f64::INFINITY)
        );
    }
}
