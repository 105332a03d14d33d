//! The seam offset of one DoF: the open-loop, time-optimal removal of a jump.
//!
//! At a seam the reference jumps. Instead of chasing the new reference, the limiter adds an
//! offset `e_o(t)` that starts at the output's state less the new reference's (so the
//! modified reference `r̃ = r + e_o` continues the output across the seam) and is planned
//! once, with Ruckig, from there to zero in position, velocity and acceleration. Its limits
//! are the joint's less what the reference uses itself (peak-held |v|, |a|, |j|), each with a floor,
//! so that `r̃` stays admissible while the reference moves. Once the plan ends, `e_o` is 0
//! and `r̃` is the reference bit for bit. Nothing but a new seam re-plans.
//!
//! The work of a seam is split across two ticks. The seam's own tick emits the offset's start,
//! which no plan changes, and makes the first plan (which tells how long the rejoin takes, so
//! how far ahead the headroom must hold). The next tick, which is the first to sample the
//! plan, refines it with that headroom. The offsets are the same as if everything ran at
//! the seam; a tick just never carries more than half of the Ruckig calculations of a seam.

use crate::limits::JointLimits;
use alloc::boxed::Box;
use rsruckig::prelude::{
    DataArrayOrVec, InputParameter, Ruckig, RuckigResult, ThrowErrorHandler, Trajectory,
};

/// Fraction of the velocity and acceleration limits the offset and the reference may use
/// together,
const SHARE: f64 = 0.98;
/// ... and of the jerk limit (more room: the reference's jerk is what changes fastest while
/// a plan runs).
const SHARE_J: f64 = 0.95;
/// Smallest share of the velocity limit left to the offset, however fast the reference moves,
const FLOOR_V: f64 = 0.1;
/// ... of the acceleration limit,
const FLOOR_A: f64 = 0.3;
/// ... and of the jerk limit.
const FLOOR_J: f64 = 0.3;
/// Time constant of the peak-holds of the reference's |v|, |a|, |j|, s.
const PEAK_TAU: f64 = 0.2;
/// Horizon of the reference's known future for the first of the two plans at a seam, s (a
/// typical rejoin's duration).
const FIRST_HORIZON: f64 = 0.3;
/// How much further from zero than the plan with the whole shared limits a plan with the
/// headroom may take the offset. A seam whose velocity mismatch is large brakes over
/// `v²/2a`: with the floor's acceleration alone that is several times the distance the
/// joint needs, and an offset that strays that far carries the output away from a reference
/// it could have stayed near. Beyond this ratio the offset takes the whole shared limits
/// and the follower absorbs what `r̃` then asks beyond the joint's.
const EXCURSION: f64 = 1.25;

/// A seam's plan could not be refined: Ruckig found no trajectory.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct PlanFailed;

/// Below this, an offset is nothing: relative to the joint's range.
fn tiny(lim: &JointLimits) -> f64 {
    1e-12 * (1.0 + libm::fabs(lim.max) + libm::fabs(lim.min))
}

/// A continuous state (position, velocity, acceleration) in a joint's unit and seconds.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct State {
    /// Position.
    pub p: f64,
    /// Velocity, unit/s.
    pub v: f64,
    /// Acceleration, unit/s².
    pub a: f64,
}

impl State {
    /// At rest at `p`.
    #[must_use]
    pub const fn rest(p: f64) -> Self {
        Self { p, v: 0.0, a: 0.0 }
    }

    /// All three values finite?
    #[must_use]
    pub fn is_finite(&self) -> bool {
        self.p.is_finite() && self.v.is_finite() && self.a.is_finite()
    }

    pub(crate) fn minus(&self, o: &State) -> State {
        State {
            p: self.p - o.p,
            v: self.v - o.v,
            a: self.a - o.a,
        }
    }
}

/// What a reference uses of the limits over a span of time: its peak |v|, |a| and |j|.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Usage {
    /// Peak |velocity|, unit/s.
    pub v: f64,
    /// Peak |acceleration|, unit/s².
    pub a: f64,
    /// Peak |jerk|, unit/s³.
    pub j: f64,
}

impl Usage {
    /// The larger of each component.
    #[must_use]
    pub fn max(self, o: Usage) -> Usage {
        Usage {
            v: self.v.max(o.v),
            a: self.a.max(o.a),
            j: self.j.max(o.j),
        }
    }

    fn is_finite(&self) -> bool {
        self.v.is_finite() && self.a.is_finite() && self.j.is_finite()
    }
}

/// The reference's future, where the caller knows it (the plan's spline): what it uses of the
/// limits from the seam on. A seam offset planned with it leaves exactly the headroom the
/// reference will need while the offset runs.
pub trait Lookahead {
    /// The reference's [`Usage`] of DoF `dof` (index within the group) over the next
    /// `horizon` seconds from the tick being computed.
    fn usage(&self, dof: usize, horizon: f64) -> Usage;
}

/// Peak-holds of the reference's |v|, |a|, |j|: what the reference has used of the limits.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct Peaks {
    held: Usage,
    /// The reference's last state, for its extrapolation over a plan.
    now: State,
}

impl Peaks {
    /// Takes the reference's state and jerk of one tick.
    pub(crate) fn update(&mut self, s: &State, j: f64, dt: f64) {
        let k = libm::exp(-dt / PEAK_TAU);
        let h = &mut self.held;
        h.v = libm::fabs(s.v).max(h.v * k);
        h.a = libm::fabs(s.a).max(h.a * k);
        h.j = libm::fabs(j).max(h.j * k);
        self.now = *s;
    }

    /// The peaks raised to what the reference's acceleration reaches over the next `t`
    /// seconds if it keeps changing at the peak jerk. Only for a reference whose jerk is
    /// within `jmax/2`: the jerk of a jerky one (a ripple) oscillates, and extrapolating it
    /// would leave the offset no room.
    fn over(&self, t: f64, lim: &JointLimits) -> Usage {
        let h = self.held;
        if h.j > 0.5 * lim.jmax {
            return h;
        }
        Usage {
            a: h.a.max(libm::fabs(self.now.a) + h.j * t),
            ..h
        }
    }
}

/// Ruckig and its buffers for one DoF, allocated once.
struct Plan {
    otg: Ruckig<1, ThrowErrorHandler>,
    input: InputParameter<1>,
    traj: Trajectory<1>,
    p: DataArrayOrVec<f64, 1>,
    v: DataArrayOrVec<f64, 1>,
    a: DataArrayOrVec<f64, 1>,
}

fn set(d: &mut DataArrayOrVec<f64, 1>, x: f64) {
    if let Some(e) = d.get_mut(0) {
        *e = x;
    }
}

fn first(d: &DataArrayOrVec<f64, 1>) -> f64 {
    d.get(0).copied().unwrap_or(0.0)
}

/// What the tick after a seam still has to plan: the offset's start, the joint's limits and
/// the headroom the reference needs over the first plan's duration (`wider`; the first
/// plan's own when they are the same, so no second plan is due).
#[derive(Clone, Copy, Debug)]
struct Refine {
    start: State,
    lim: JointLimits,
    wider: Usage,
    replan: bool,
}

/// The seam offset of one DoF.
pub(crate) struct Offset {
    /// Ruckig's state and buffers; `None` for a DoF slot the limiter does not use, which
    /// never plans (and so costs no memory).
    plan: Option<Box<Plan>>,
    active: bool,
    /// The seam's plan, still to be refined before its first sample.
    pending: Option<Refine>,
    /// Time since the plan's start, s.
    t: f64,
    peaks: Peaks,
}

impl Offset {
    pub(crate) fn new(dt: f64) -> Self {
        let mut input = InputParameter::<1>::new(None);
        input.min_velocity = Some(DataArrayOrVec::new(None, -1.0));
        input.min_acceleration = Some(DataArrayOrVec::new(None, -1.0));
        Self {
            plan: Some(Box::new(Plan {
                otg: Ruckig::new(None, dt),
                input,
                traj: Trajectory::new(None),
                p: DataArrayOrVec::new(None, 0.0),
                v: DataArrayOrVec::new(None, 0.0),
                a: DataArrayOrVec::new(None, 0.0),
            })),
            active: false,
            pending: None,
            t: 0.0,
            peaks: Peaks::default(),
        }
    }

    /// The offset of an unused DoF slot: it allocates nothing and never plans.
    pub(crate) fn unused() -> Self {
        Self {
            plan: None,
            active: false,
            pending: None,
            t: 0.0,
            peaks: Peaks::default(),
        }
    }

    /// The plan's duration, s (0 without a plan).
    fn plan_duration(&self) -> f64 {
        self.plan.as_ref().map_or(0.0, |p| p.traj.get_duration())
    }

    /// Is a plan running?
    pub(crate) fn active(&self) -> bool {
        self.active
    }

    /// Duration of the plan in force, s (refined first if a seam's plan still waits for it).
    /// `Err` if that refinement failed.
    pub(crate) fn duration(&mut self) -> Result<Option<f64>, PlanFailed> {
        self.refine()?;
        Ok(self.active.then(|| self.plan_duration()))
    }

    /// Drops the plan and the peak-holds.
    pub(crate) fn clear(&mut self) {
        self.active = false;
        self.pending = None;
        self.t = 0.0;
        self.peaks = Peaks::default();
    }

    /// Takes the reference's state and jerk of the tick (not on a seam's own tick).
    pub(crate) fn observe(&mut self, s: &State, j: f64, dt: f64) {
        self.peaks.update(s, j, dt);
    }

    fn sample(&mut self, t: f64) -> State {
        let Some(pl) = self.plan.as_deref_mut() else {
            return State::default();
        };
        let mut section = None;
        pl.traj.at_time(
            t,
            &mut Some(&mut pl.p),
            &mut Some(&mut pl.v),
            &mut Some(&mut pl.a),
            &mut None,
            &mut section,
        );
        State {
            p: first(&pl.p),
            v: first(&pl.v),
            a: first(&pl.a),
        }
    }

    /// The offset at the next tick: the plan (refined first, on the tick after its seam)
    /// advanced by `dt`, exactly 0 once it is over. `Err` if the refinement failed: the
    /// offset is then dropped (0 from this tick on) and the follower takes the rest of the
    /// jump within the limits.
    pub(crate) fn advance(&mut self, dt: f64) -> Result<f64, PlanFailed> {
        self.refine()?;
        if !self.active {
            return Ok(0.0);
        }
        self.t += dt;
        if self.t >= self.plan_duration() {
            self.active = false;
            return Ok(0.0);
        }
        Ok(self.sample(self.t).p)
    }

    /// The second half of a seam's planning ([`Offset::start`] made the first): the plan with
    /// the headroom over its own duration, then the check of its excursion.
    fn refine(&mut self) -> Result<(), PlanFailed> {
        let Some(Refine {
            start,
            lim,
            wider,
            replan,
        }) = self.pending.take()
        else {
            return Ok(());
        };
        let ok = self.finish(&start, &lim, &wider, replan);
        self.active = ok;
        if ok {
            Ok(())
        } else {
            Err(PlanFailed)
        }
    }

    fn finish(&mut self, start: &State, lim: &JointLimits, wider: &Usage, replan: bool) -> bool {
        if replan && !self.plan_with(start, lim, wider) {
            return false;
        }
        let tiny = tiny(lim);
        let headroom = self.excursion();
        if headroom > EXCURSION * libm::fabs(start.p) + tiny {
            // The offset moves away from zero first: compare with the whole shared limits.
            if !self.plan_with(start, lim, &Usage::default()) {
                return false;
            }
            if headroom <= EXCURSION * self.excursion() + tiny && !self.plan_with(start, lim, wider)
            {
                return false;
            }
        }
        true
    }

    /// Plans the offset from `start` to zero. Returns the offset at the next tick (the
    /// plan's start) and whether a plan was found.
    ///
    /// The headroom is planned twice. With the reference's future known (`ahead`: the
    /// caller's [`Lookahead`] and this DoF's index in it): once with its usage over
    /// [`FIRST_HORIZON`], then with its usage over the first plan's duration and a margin.
    /// Without it: once from the peak-holds of its past, then with the acceleration it
    /// reaches over that plan's duration (see [`Peaks::over`]). Either way the reference and
    /// the offset together stay inside the limits while the reference keeps moving. The
    /// second plan (and the excursion check) waits for the next tick, the first to sample
    /// the plan (see the module's documentation).
    pub(crate) fn start(
        &mut self,
        start: &State,
        lim: &JointLimits,
        ahead: Option<(&dyn Lookahead, usize)>,
    ) -> (f64, bool) {
        self.t = 0.0;
        self.active = false;
        self.pending = None;
        let tiny = tiny(lim);
        if !start.is_finite() {
            return (0.0, false);
        }
        if libm::fabs(start.p) <= tiny
            && libm::fabs(start.v) * 1e-3 <= tiny
            && libm::fabs(start.a) * 1e-6 <= tiny
        {
            return (0.0, true);
        }
        let first = match ahead {
            Some((a, dof)) => a.usage(dof, FIRST_HORIZON),
            None => self.peaks.held,
        };
        if !self.plan_with(start, lim, &first) {
            return (0.0, false);
        }
        let t = self.plan_duration();
        let wider = match ahead {
            Some((a, dof)) => a.usage(dof, t * 1.25 + 0.02).max(first),
            None => self.peaks.over(t, lim),
        };
        self.pending = Some(Refine {
            start: *start,
            lim: *lim,
            wider,
            replan: wider != first,
        });
        self.active = true;
        (start.p, true)
    }

    /// The largest |offset| of the plan just made.
    fn excursion(&mut self) -> f64 {
        self.plan
            .as_mut()
            .and_then(|p| p.traj.get_position_extrema().get(0).copied())
            .map_or(f64::INFINITY, |b| libm::fabs(b.min).max(libm::fabs(b.max)))
    }

    /// One Ruckig plan from `start` to zero with the headroom the peaks `pk` leave.
    fn plan_with(&mut self, start: &State, lim: &JointLimits, pk: &Usage) -> bool {
        if !pk.is_finite() {
            return false;
        }
        // A start beyond these (the output still carrying the old plan's motion) is braked
        // into them first, by Ruckig.
        // A usage below zero (a caller's mistake) leaves no more than the shared limits.
        let vmax = (SHARE * lim.vmax - pk.v.max(0.0)).max(FLOOR_V * lim.vmax);
        let amax = (SHARE * lim.amax - pk.a.max(0.0)).max(FLOOR_A * lim.amax);
        let jmax = (SHARE_J * lim.jmax - pk.j.max(0.0)).max(FLOOR_J * lim.jmax);
        if !vmax.is_finite() || !amax.is_finite() || !jmax.is_finite() {
            return false;
        }
        let Some(pl) = self.plan.as_deref_mut() else {
            return false;
        };
        let inp = &mut pl.input;
        set(&mut inp.current_position, start.p);
        set(&mut inp.current_velocity, start.v);
        set(&mut inp.current_acceleration, start.a);
        set(&mut inp.target_position, 0.0);
        set(&mut inp.target_velocity, 0.0);
        set(&mut inp.target_acceleration, 0.0);
        set(&mut inp.max_velocity, vmax);
        set(&mut inp.max_acceleration, amax);
        set(&mut inp.max_jerk, jmax);
        if let Some(m) = inp.min_velocity.as_mut() {
            set(m, -vmax);
        }
        if let Some(m) = inp.min_acceleration.as_mut() {
            set(m, -amax);
        }
        matches!(
            pl.otg.calculate(&pl.input, &mut pl.traj),
            Ok(RuckigResult::Working)
        )
    }
}
