//! The jerk limiter of one actuator group.
//!
//! Every tick the limiter receives the reference for the next tick and emits the commanded
//! position. Per DoF, two stages (derivation and measurements in `docs/limiter.md`):
//!
//! - **Seam offset** (`offset.rs`). A seam (a jump of the reference where the scheduler
//!   switches chunks, declared through [`Limiter::track`], or detected from the samples by
//!   [`Limiter::step`]) is not chased: an offset `e_o`, planned once with Ruckig from the
//!   output's state less the new reference's to zero, with the headroom the reference
//!   leaves, is added to the reference. The modified reference `r̃ = r + e_o` continues the
//!   output across the seam and equals `r` bit for bit once the plan ends.
//! - **Follower** (`follower.rs`). A finite-gain tracker of `r̃`: pass-through when
//!   `r̃` is admissible (so a feasible reference is emitted unchanged), a linear law with a
//!   triple pole for small corrections, a minimum-time law for large ones; every sample is
//!   clamped into the admissible interval of the finite-difference limits.
//!
//! **Stopping / Holding**: a jerk-limited Ruckig stop (velocity interface, target v = 0,
//! a = 0) from the current state, then holding the reached position. The next valid
//! reference after a stop is joined by an offset from the output's state to it.
//!
//! Ruckig is always started from the continuous state of the quadratic through the last
//! three emitted samples (`p`, `v + a·dt/2`, `a`), so the spliced trajectory is C² with
//! bounded jerk and its samples keep the finite-difference limits at the junction.

use crate::follower::{Follower, Law};
use crate::limits::{JointLimits, LimitsError};
use crate::offset::{Lookahead, Offset, State};
use crate::reference::{RefEvent, Tracker};
use crate::sample::{Bounds, History};
use alloc::boxed::Box;
use core::fmt;
use rsruckig::prelude::{
    ControlInterface, DataArrayOrVec, InputParameter, Ruckig, RuckigResult, Synchronization,
    ThrowErrorHandler, Trajectory,
};

/// What the limiter is doing.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// The reference is emitted unchanged.
    PassThrough,
    /// A seam offset is running or the follower is correcting: the output differs from the
    /// reference.
    Rejoin,
    /// A jerk-limited stop is in progress.
    Stopping,
    /// At rest, holding the last position.
    Holding,
}

/// Counters of a [`Limiter`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize))]
pub struct LimiterStats {
    /// Ticks that ended in pass-through.
    pub pass_through_ticks: u64,
    /// Ticks that ended in rejoin.
    pub rejoin_ticks: u64,
    /// Ticks that ended stopping.
    pub stopping_ticks: u64,
    /// Ticks that ended holding.
    pub holding_ticks: u64,
    /// Seam offsets planned (one per DoF and seam, and one per DoF joining a reference
    /// after a stop).
    pub offsets_planned: u64,
    /// Seams: declared by the caller or detected in the samples, per DoF.
    pub jumps: u64,
    /// DoF-ticks the follower corrected with its linear law.
    pub linear_ticks: u64,
    /// DoF-ticks the follower corrected with its minimum-time law.
    pub min_time_ticks: u64,
    /// DoF-samples of the follower's laws clamped into the admissible interval.
    pub clamped: u64,
    /// Stop plans recomputed after a clamped sample.
    pub replans: u64,
    /// Stops started.
    pub stops_started: u64,
    /// References refused: wrong length or a non-finite value.
    pub invalid_references: u64,
    /// Ruckig calculations that failed (the tick then falls back to the follower or clamp).
    pub ruckig_errors: u64,
    /// Samples of a stop plan replaced by the clamp because they would have broken a limit.
    pub fallbacks: u64,
    /// Samples changed by the last-resort position clamp (expected to stay zero).
    pub position_clamps: u64,
}

impl core::ops::AddAssign for LimiterStats {
    /// Adds another limiter's counters (the counters of several groups, summed).
    fn add_assign(&mut self, o: LimiterStats) {
        let LimiterStats {
            pass_through_ticks,
            rejoin_ticks,
            stopping_ticks,
            holding_ticks,
            offsets_planned,
            jumps,
            linear_ticks,
            min_time_ticks,
            clamped,
            replans,
            stops_started,
            invalid_references,
            ruckig_errors,
            fallbacks,
            position_clamps,
        } = o;
        self.pass_through_ticks = self.pass_through_ticks.saturating_add(pass_through_ticks);
        self.rejoin_ticks = self.rejoin_ticks.saturating_add(rejoin_ticks);
        self.stopping_ticks = self.stopping_ticks.saturating_add(stopping_ticks);
        self.holding_ticks = self.holding_ticks.saturating_add(holding_ticks);
        self.offsets_planned = self.offsets_planned.saturating_add(offsets_planned);
        self.jumps = self.jumps.saturating_add(jumps);
        self.linear_ticks = self.linear_ticks.saturating_add(linear_ticks);
        self.min_time_ticks = self.min_time_ticks.saturating_add(min_time_ticks);
        self.clamped = self.clamped.saturating_add(clamped);
        self.replans = self.replans.saturating_add(replans);
        self.stops_started = self.stops_started.saturating_add(stops_started);
        self.invalid_references = self.invalid_references.saturating_add(invalid_references);
        self.ruckig_errors = self.ruckig_errors.saturating_add(ruckig_errors);
        self.fallbacks = self.fallbacks.saturating_add(fallbacks);
        self.position_clamps = self.position_clamps.saturating_add(position_clamps);
    }
}

impl core::iter::Sum for LimiterStats {
    /// The counters of several limiters (a robot's groups), added up.
    fn sum<I: Iterator<Item = LimiterStats>>(iter: I) -> LimiterStats {
        iter.fold(LimiterStats::default(), |mut sum, s| {
            sum += s;
            sum
        })
    }
}

/// Why [`Limiter::new`] refused its arguments.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum LimiterError {
    /// No joint limits were given.
    #[error("no joint limits given")]
    NoDof,
    /// More joints than the group's capacity `N`.
    #[error("more joints than the limiter's capacity")]
    TooManyDof,
    /// The servo period is not a finite positive number.
    #[error("servo period must be finite and positive")]
    InvalidPeriod,
    /// The limits of one joint are invalid.
    #[error("joint {dof}: {error}")]
    InvalidLimits {
        /// Index of the joint.
        dof: usize,
        /// What is wrong with them.
        error: LimitsError,
    },
}

/// Ruckig and its buffers for the group's stops, allocated once in [`Limiter::new`].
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

impl<const N: usize> Planner<N> {
    fn new(dt: f64) -> Self {
        let mut input = InputParameter::<N>::new(None);
        input.synchronization = Synchronization::None;
        input.control_interface = ControlInterface::Velocity;
        input.min_velocity = Some(DataArrayOrVec::new(None, -1.0));
        input.min_acceleration = Some(DataArrayOrVec::new(None, -1.0));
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

/// Everything the limiter keeps of one DoF.
struct Dof {
    bounds: Bounds,
    /// The last three commanded samples.
    out: History,
    /// The reference's samples, with detected jumps removed (the [`Limiter::step`] path).
    tracker: Tracker,
    /// The reference's state at the last tick (for its jerk).
    last: State,
    offset: Offset,
    follower: Follower,
    /// The sample emitted at this tick.
    next: f64,
    /// The modified reference `r̃ = r + e_o` of this tick.
    modified: f64,
}

/// Placeholder limits of unused DoFs.
const UNUSED: JointLimits = JointLimits {
    min: -1.0,
    max: 1.0,
    vmax: 1.0,
    amax: 1.0,
    jmax: 1.0,
};

impl Dof {
    /// A DoF with limits `lim` at period `dt`; `None` for an unused slot (placeholder
    /// limits, no Ruckig buffers).
    fn new(lim: Option<JointLimits>, dt: f64) -> Self {
        Self {
            bounds: Bounds {
                lim: lim.unwrap_or(UNUSED),
                dt,
            },
            out: History::rest(0.0),
            tracker: Tracker::rest(0.0),
            last: State::default(),
            offset: lim.map_or_else(Offset::unused, |_| Offset::new(dt)),
            follower: Follower::new(History::rest(0.0)),
            next: 0.0,
            modified: 0.0,
        }
    }

    /// Restarts everything at history `h` (no error, no offset).
    fn set_history(&mut self, h: History) {
        let dt = self.bounds.dt;
        let s = h.fd(dt);
        self.out = h;
        self.tracker = Tracker::with_history(h);
        self.last = State {
            p: s.p,
            v: s.continuous_velocity(dt),
            a: s.a,
        };
        self.offset.clear();
        self.follower.restart(h);
        self.next = s.p;
        self.modified = s.p;
    }

    /// The output's zero-jerk continuation at the next tick, as a continuous state.
    fn coasting(&self) -> State {
        let dt = self.bounds.dt;
        let s = self.out.fd(dt);
        let (n, _) = s.next(s.position_for_jerk(0.0, dt), dt);
        State {
            p: n.p,
            v: n.continuous_velocity(dt),
            a: n.a,
        }
    }
}

/// The reference of one DoF at the next tick.
#[derive(Clone, Copy, Debug, Default)]
struct RefTick {
    /// Its continuous state.
    state: State,
    /// Its own jerk (0 when unknown, e.g. at a seam).
    jerk: f64,
    /// It jumps here (a seam).
    seam: bool,
}

/// One actuator group of up to `N` DoF with per-DoF limits.
///
/// `N` is the capacity; `dof() ≤ N` joints are used.
pub struct Limiter<const N: usize> {
    dof: usize,
    dt: f64,
    dofs: [Dof; N],
    pos: [f64; N],
    vel: [f64; N],
    acc: [f64; N],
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
        for (i, l) in limits.iter().enumerate() {
            l.validate()
                .map_err(|error| LimiterError::InvalidLimits { dof: i, error })?;
        }
        let dofs = core::array::from_fn(|i| Dof::new(limits.get(i).copied(), dt));
        let mut limiter = Self {
            dof: limits.len(),
            dt,
            dofs,
            pos: [0.0; N],
            vel: [0.0; N],
            acc: [0.0; N],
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
        self.dofs.iter().take(self.dof).map(|d| d.bounds.lim)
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
        let Some(d) = self.dofs.get_mut(i) else {
            return;
        };
        let h = make(&d.bounds);
        d.set_history(h);
        let s = h.fd(dt);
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

    /// One servo tick from reference *positions* for the next tick (length `dof`). Returns
    /// the commanded positions for the next tick.
    ///
    /// The reference's velocity and acceleration are taken from its samples, and a seam is
    /// recognised in them: a sample whose jerk exceeds the limit *and* that departs from the
    /// reference's zero-jerk continuation by more than `amax·dt²`. Prefer [`Limiter::track`]
    /// where the reference's derivatives and its seams are known.
    ///
    /// A reference of the wrong length or with a non-finite value counts as no reference:
    /// the group stops (Stopping, then Holding) and the event is counted.
    pub fn step(&mut self, reference: &[f64]) -> &[f64] {
        self.tick(
            reference,
            |x| x.is_finite(),
            None,
            |d, x, dt| {
                let l = d.bounds.lim;
                let x = l.clamp_position(*x);
                let seen = d
                    .tracker
                    .observe(x, l.jmax * (1.0 + 1e-9), l.amax * dt * dt, dt);
                d.tracker.commit(x);
                let s = d.tracker.state(dt);
                RefTick {
                    state: State {
                        p: x,
                        v: s.continuous_velocity(dt),
                        a: s.a,
                    },
                    jerk: d.tracker.jerk(),
                    seam: matches!(seen, RefEvent::Jump(j) if libm::fabs(j) > l.amax * dt * dt),
                }
            },
        )
    }

    /// One servo tick from the reference's continuous *state* at the next tick (position,
    /// velocity, acceleration per DoF; length `dof`), e.g. the analytic derivatives of the
    /// plan's interpolant. `seam` says that the reference switches plans at this tick (a
    /// new chunk, or the plan starting or ending a hold): its jump is then rejoined by a
    /// planned offset instead of being detected from the samples. Returns the commanded
    /// positions for the next tick.
    ///
    /// A reference of the wrong length or with a non-finite value counts as no reference:
    /// the group stops (Stopping, then Holding) and the event is counted.
    pub fn track(&mut self, reference: &[State], seam: bool) -> &[f64] {
        self.track_with(reference, seam, None)
    }

    /// [`Limiter::track`] at a seam whose reference's future the caller knows: the seam
    /// offsets are planned with the headroom the reference will leave while they run
    /// (`ahead`'s [`Usage`](crate::Usage) from this tick on), instead of the headroom it
    /// left before the seam.
    pub fn track_seam(&mut self, reference: &[State], ahead: &dyn Lookahead) -> &[f64] {
        self.track_with(reference, true, Some(ahead))
    }

    fn track_with(
        &mut self,
        reference: &[State],
        seam: bool,
        ahead: Option<&dyn Lookahead>,
    ) -> &[f64] {
        self.tick(reference, State::is_finite, ahead, |d, r, dt| {
            let l = d.bounds.lim;
            let p = l.clamp_position(r.p);
            let state = if p == r.p { *r } else { State::rest(p) };
            // Kept for a later `step`: the positions-only path reads the samples' history.
            d.tracker.commit(p);
            RefTick {
                state,
                jerk: (state.a.clamp(-l.amax, l.amax) - d.last.a) / dt,
                seam,
            }
        })
    }

    /// One tick from a reference of one `R` per DoF: refused (the group stops) unless it
    /// has `dof` values that are all `finite`; else `per_dof` turns each DoF's value into
    /// its reference tick (given the DoF and the servo period), and the follower runs.
    fn tick<R>(
        &mut self,
        reference: &[R],
        finite: impl Fn(&R) -> bool,
        ahead: Option<&dyn Lookahead>,
        mut per_dof: impl FnMut(&mut Dof, &R, f64) -> RefTick,
    ) -> &[f64] {
        let ok = reference.len() == self.dof && reference.iter().all(finite);
        if !ok {
            return self.refuse();
        }
        let dt = self.dt;
        let mut ticks = [RefTick::default(); N];
        for ((d, r), t) in self.dofs.iter_mut().zip(reference).zip(ticks.iter_mut()) {
            *t = per_dof(d, r, dt);
        }
        self.follow(&ticks, ahead);
        self.finish()
    }

    /// A refused reference: the group stops.
    fn refuse(&mut self) -> &[f64] {
        self.stats.invalid_references += 1;
        for d in self.dofs.iter_mut() {
            d.tracker.invalidate();
        }
        self.stop_tick();
        self.finish()
    }

    /// Offsets and follower, per DoF, for this tick's reference.
    fn follow(&mut self, ticks: &[RefTick; N], ahead: Option<&dyn Lookahead>) {
        let dt = self.dt;
        // From a stop or hold, every DoF joins the reference afresh.
        let join = matches!(self.mode, Mode::Stopping | Mode::Holding);
        let mut following = false;
        for (i, (d, t)) in self.dofs.iter_mut().zip(ticks).take(self.dof).enumerate() {
            let lim = d.bounds.lim;
            // The reference's motion as far as the joint can follow it: a reference faster
            // than the limits is rejoined and measured as if it moved at them.
            let r = State {
                p: t.state.p,
                v: t.state.v.clamp(-lim.vmax, lim.vmax),
                a: t.state.a.clamp(-lim.amax, lim.amax),
            };
            let (eo, jerk) = if join || t.seam {
                if join {
                    // Nothing is known of the reference's motion before it.
                    d.offset.clear();
                    d.offset.observe(&r, 0.0, dt);
                } else {
                    self.stats.jumps += 1;
                }
                // The offset starts where the output coasts to, so the follower starts with
                // no error, whatever it was doing.
                d.follower.restart(d.out);
                let start = d.coasting().minus(&r);
                let (eo, ok) = d.offset.start(&start, &lim, ahead.map(|a| (a, i)));
                if d.offset.active() {
                    self.stats.offsets_planned += 1;
                }
                if !ok {
                    self.stats.ruckig_errors += 1;
                }
                (eo, 0.0)
            } else {
                let j = t.jerk.clamp(-lim.jmax, lim.jmax);
                d.offset.observe(&r, j, dt);
                let eo = d.offset.advance(dt).unwrap_or_else(|_| {
                    self.stats.ruckig_errors += 1;
                    0.0
                });
                (eo, j)
            };
            d.last = r;
            let x = r.p + eo;
            d.modified = x;
            let em = d.follower.step(&d.bounds, &d.out, x, jerk);
            d.next = em.x;
            match em.law {
                Law::PassThrough => {}
                Law::Linear => self.stats.linear_ticks += 1,
                Law::MinTime => self.stats.min_time_ticks += 1,
            }
            if em.clamped {
                self.stats.clamped += 1;
            }
            if em.position_clamped {
                self.stats.position_clamps += 1;
            }
            following |= d.offset.active() || em.law != Law::PassThrough;
        }
        self.mode = if following {
            Mode::Rejoin
        } else {
            Mode::PassThrough
        };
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

    /// The modified reference `r̃` of the last tick per DoF: the reference plus the seam
    /// offsets in force, what the follower tracked. `|output − r̃|` is the follower's error,
    /// `|r̃ − reference|` the part of a rejoin that was planned.
    pub fn modified_reference(&self) -> impl Iterator<Item = f64> + '_ {
        self.dofs.iter().take(self.dof).map(|d| d.modified)
    }

    /// Counters.
    pub fn stats(&self) -> LimiterStats {
        self.stats
    }

    /// Duration (s) of the plan in force, from when it was computed: the stop while
    /// stopping, the longest seam offset while rejoining; `None` otherwise. Right after a
    /// seam this finishes the seam's planning, which the next tick would otherwise do.
    pub fn plan_duration(&mut self) -> Option<f64> {
        match self.mode {
            Mode::Stopping if self.plan_valid => Some(self.planner.traj.get_duration()),
            Mode::Rejoin => {
                let mut longest: Option<f64> = None;
                for d in self.dofs.iter_mut().take(self.dof) {
                    match d.offset.duration() {
                        Ok(Some(t)) => longest = Some(longest.map_or(t, |l| l.max(t))),
                        Ok(None) => {}
                        Err(_) => self.stats.ruckig_errors += 1,
                    }
                }
                longest
            }
            _ => None,
        }
    }

    /// Emits `x` for DoF `i` if admissible, else its clamp; returns whether it fell back.
    fn emit(&mut self, i: usize, x: f64) -> bool {
        let dt = self.dt;
        let Some(d) = self.dofs.get_mut(i) else {
            return false;
        };
        let s = d.out.fd(dt);
        if d.bounds.admissible(&s, x) {
            d.next = x;
            d.modified = x;
            return false;
        }
        let c = d.bounds.clamp(&s, x);
        d.next = c.x;
        d.modified = c.x;
        self.stats.fallbacks += 1;
        if c.position_clamped {
            self.stats.position_clamps += 1;
        }
        true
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
        for (i, d) in self.dofs.iter_mut().enumerate() {
            let on = i < self.dof;
            if let Some(e) = pl.input.enabled.get_mut(i) {
                *e = on;
            }
            if !on {
                continue;
            }
            d.offset.clear();
            let s = d.out.fd(dt);
            let l = d.bounds.lim;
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
        }
        self.plan_valid = pl.calculate();
        if !self.plan_valid {
            self.stats.ruckig_errors += 1;
        }
    }

    /// One tick of stopping or holding.
    fn stop_tick(&mut self) {
        let dt = self.dt;
        match self.mode {
            Mode::Holding => {
                for i in 0..self.dof {
                    let x = self.dofs.get(i).map_or(0.0, |d| d.out.fd(dt).p);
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
        self.plan_tick = self.plan_tick.saturating_add(1);
        let t = self.plan_tick as f64 * dt;
        let in_plan = self.plan_valid && t < self.planner.traj.get_duration();
        if in_plan {
            self.planner.sample(t);
        }
        let mut fell_back = false;
        for i in 0..self.dof {
            let hold = self.dofs.get(i).map_or(0.0, |d| d.out.fd(dt).p);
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
            let at_rest = self.dofs.iter().take(self.dof).all(|d| {
                let (n, _) = d.out.fd(dt).next(d.next, dt);
                libm::fabs(n.v) <= 1e-9 * d.bounds.lim.vmax
                    && libm::fabs(n.a) <= 1e-6 * d.bounds.lim.amax
            });
            if at_rest {
                self.mode = Mode::Holding;
            }
        }
    }

    /// Appends the emitted samples to the history, updates the state and the counters.
    fn finish(&mut self) -> &[f64] {
        let dt = self.dt;
        for (((d, p), v), a) in self
            .dofs
            .iter_mut()
            .zip(self.pos.iter_mut())
            .zip(self.vel.iter_mut())
            .zip(self.acc.iter_mut())
            .take(self.dof)
        {
            d.out.push(d.next);
            let s = d.out.fd(dt);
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
    const J: JointLimits = crate::limits::TEST_JOINT;

    #[test]
    fn stats_add_field_by_field_and_saturate() {
        let mut sum = LimiterStats {
            pass_through_ticks: 3,
            min_time_ticks: u64::MAX - 1,
            ..LimiterStats::default()
        };
        sum += LimiterStats {
            pass_through_ticks: 4,
            position_clamps: 1,
            min_time_ticks: 5,
            ..LimiterStats::default()
        };
        let want = LimiterStats {
            pass_through_ticks: 7,
            position_clamps: 1,
            min_time_ticks: u64::MAX,
            ..LimiterStats::default()
        };
        assert_eq!(sum, want);
        let one = LimiterStats {
            rejoin_ticks: 2,
            ..LimiterStats::default()
        };
        assert_eq!(
            [one, one, one]
                .into_iter()
                .sum::<LimiterStats>()
                .rejoin_ticks,
            6
        );
    }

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
        let mut lim = Limiter::<4>::new(&[J, high], DT).unwrap();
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
        assert!((0.0..1e-5).contains(&out), "{out}");
        assert_eq!(lim.mode(), Mode::Rejoin);
        let t = lim.plan_duration().unwrap();
        assert!(t > 0.2 && t < 0.4, "{t}");
        // Joined from holding: an offset, not a seam.
        assert_eq!(lim.stats().offsets_planned, 1);
        assert_eq!(lim.stats().jumps, 0);
    }
}
