//! The six chunk-transition methods and the plan they execute.
//!
//! The controller owns `sync`, `async` and `async+blend`. For `simple`, `infer` and `train`
//! it sends the committed plan over the new chunk's overlap, with its weights, upstream with
//! every request and switches hard at the aligned frame; the policy applies the method while
//! denoising.
//!
//! - `sync`: execute s frames, hold the last action while inference runs, start the new
//!   chunk at its frame 0 when it arrives (the robot has not moved since the observation).
//! - every other method requests every s frames on a fixed grid, so several requests can be
//!   in flight, and switches at k = (t_arr − t_obs)/Δ: frame j of the chunk is the target for
//!   t_obs + j·Δ.
//! - `async+blend`: on arrival the new chunk's overlap is blended with the plan in force:
//!   new(i) ← w(i)·plan(t_i) + (1 − w(i))·new(i), with t_i = t_obs + i·Δ and w the
//!   precomputed blend weights.
//!
//! # Requests in flight (policy-side methods)
//! With d_est > s a request goes out before the answer to the previous one has arrived
//! (two in flight with the defaults). The plan in force at request n+1 is then chunk n−1,
//! but by the time chunk n+1 is switched in the robot executes chunk n, which conformed to
//! the older plan only in its own delay region: chunk n+1 matches a plan that is no longer
//! executed, and the seam is as large as with `async`. [`Pipeline`] chooses what to do:
//!
//! - [`Pipeline::Conditioned`] (the default): commit to the plan in force and switch only to
//!   chunks whose request committed to the plan in force at arrival. Another chunk is not
//!   executed (counted as `skipped`, answered as superseded) while a request committed to
//!   the plan in force is still expected in time (by t_obs + (d_est + s)·Δ, before the plan
//!   runs out); otherwise it is switched in as usual. Requests still go out every s frames;
//!   with two in flight every other chunk is executed (for s frames more each) and the
//!   others cover the loss of one.
//! - [`Pipeline::InForce`]: commit to the plan in force and switch to every chunk, for a
//!   policy server that composes the prior itself (request ids are consecutive; it knows the
//!   chunks it sent and when they arrive, and can lay them over the plan from their arrival
//!   on): `Conditioned` would skip the very chunks it composed for.
//!
//! The controller-side methods ignore the choice: `sync` has one request in flight by
//! construction, `async` and `async+blend` execute every chunk.
//!
//! `tests/schedule_pipeline.rs` measures both, and `docs/design.md` ("Requests in flight")
//! the schemes that were measured and not kept.
//!
//! # Chunks in
//! The scheduler takes a chunk only as a [`ValidChunk`]: checked once, against the robot's
//! DoF, H and joint position limits with no margin ([`link_config`]), by the uplink's
//! receiver for a chunk from the link, by [`Scheduler::check`] for any other. It does not
//! look at the positions again; it refuses a chunk another configuration checked
//! ([`ChunkError::OtherConfiguration`]). `docs/design.md`, "One check per chunk".

use crate::align::{switch_frame, AlignBounds, AlignError};
use crate::config::{RobotConfig, MAX_DOF, MAX_H};
use crate::delay::{DelayEstimator, InFlight, InFlightTable};
use crate::ring::{Chunk, ChunkRing};
use crate::weights::{Schedule, Weights};
use core::fmt;
use seam_hal::{Duration, Instant};
use seam_limiter::{State, Usage};
use seam_link_protocol::{Chunk as WireChunk, ConfigError, LinkConfig};

pub use seam_link_protocol::validate::{InvalidChunk, ValidChunk};

/// Slots in the chunk ring.
pub const RING_SLOTS: usize = 4;
/// Requests tracked in flight.
pub const MAX_IN_FLIGHT: usize = 8;
/// Delay measurements skipped at start (cold start).
pub const COLD_START_CHUNKS: u32 = 2;

pub use seam_link_protocol::Method;

/// How the policy-side methods handle requests in flight (see the module documentation).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum Pipeline {
    /// Commit to the plan in force; switch to every chunk.
    InForce,
    /// Commit to the plan in force; switch only to chunks conditioned on the plan in force
    /// while one is expected in time.
    #[default]
    Conditioned,
}

impl Pipeline {
    /// Both.
    pub const ALL: [Pipeline; 2] = [Pipeline::InForce, Pipeline::Conditioned];

    /// Lower-case name (`in-force`).
    #[must_use]
    pub const fn as_str(self) -> &'static str {
        match self {
            Pipeline::InForce => "in-force",
            Pipeline::Conditioned => "conditioned",
        }
    }

    /// Parses a name.
    #[must_use]
    pub fn from_name(s: &str) -> Option<Pipeline> {
        Pipeline::ALL.into_iter().find(|p| p.as_str() == s)
    }
}

impl fmt::Display for Pipeline {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The one check a chunk passes before the scheduler takes it: `robot`'s DoF and H, and its
/// joints' position limits (as `f32`) with no margin. The uplink's receiver checks with it,
/// and [`Scheduler::check`].
///
/// # Errors
/// [`ConfigError`] if the robot does not fit the link protocol (DoF or H above 32, limits
/// that are NaN or inverted).
pub fn link_config(robot: &RobotConfig) -> Result<LinkConfig, ConfigError> {
    let dof = u8::try_from(robot.dof()).map_err(|_| ConfigError::BadShape)?;
    let h = u8::try_from(robot.h).map_err(|_| ConfigError::BadShape)?;
    let mut lower = [0.0f32; MAX_DOF];
    let mut upper = [0.0f32; MAX_DOF];
    for (j, (lo, hi)) in robot.joints().zip(lower.iter_mut().zip(upper.iter_mut())) {
        *lo = j.joint.limits.min as f32;
        *hi = j.joint.limits.max as f32;
    }
    let n = usize::from(dof);
    LinkConfig::new(dof, h).and_then(|c| {
        c.with_limits(
            lower.get(..n).unwrap_or(&[]),
            upper.get(..n).unwrap_or(&[]),
            0.0,
        )
    })
}

/// Why a chunk was not executed.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
pub enum ChunkError {
    /// The check refused it ([`Scheduler::check`]; on the link, the receiver's check): shape
    /// or values.
    #[error("{0}")]
    Invalid(InvalidChunk),
    /// A configuration other than this scheduler's checked it (another robot, other
    /// limits, a margin): its positions were never checked against this robot's limits.
    #[error("chunk checked against another configuration")]
    OtherConfiguration,
    /// No request with this id is in flight (never sent, answered already, or given up).
    #[error("no such request in flight")]
    UnknownRequest,
    /// The chunk's t_obs is not its request's: it answers no request in flight (told
    /// upstream as [`UnknownRequest`](ChunkError::UnknownRequest)); the request stays in
    /// flight.
    #[error("t_obs differs from its request's: answers no request in flight")]
    ObservationMismatch,
    /// Not executed because the plan in force supersedes it: an older observation than the
    /// plan in force (a late chunk overtaken by a newer one), or, with
    /// [`Pipeline::Conditioned`], a chunk conditioned on a plan no longer in force while one
    /// conditioned on the plan in force is on its way.
    #[error("older than the plan in force")]
    Superseded,
    /// The timing does not align (stale or from the future).
    #[error("{0}")]
    Align(AlignError),
}

/// What became of an accepted chunk.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Accepted {
    /// The frame the switch happened at (0 for `sync`).
    pub k: f64,
    /// The measured delay in frames (arrival − t_obs)/Δ.
    pub delay_frames: f64,
}

/// Chunk counters.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ScheduleCounters {
    /// Requests sent.
    pub requests: u32,
    /// Chunks offered.
    pub received: u32,
    /// Chunks that became the plan.
    pub executed: u32,
    /// Stale chunks (k ≥ H − s, too old, or superseded by a newer plan).
    pub stale: u32,
    /// Chunks not executed because they were conditioned on a plan no longer in force while
    /// one conditioned on the plan in force was expected ([`Pipeline::Conditioned`]).
    pub skipped: u32,
    /// Chunks refused: timing in the future, unknown request, or checked against another
    /// configuration (shape and values are the check's: a chunk it refuses is never
    /// offered).
    pub rejected: u32,
    /// Requests dropped from the in-flight table unanswered.
    pub lost_requests: u32,
    /// Executed chunks the policy marked diverged: each switch is a divergence seam.
    pub diverged: u32,
}

/// Where the plan stands at a given time.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PlanStatus {
    /// No chunk executed yet (or cleared after a stop).
    NoPlan,
    /// The reference comes from the plan.
    Active,
    /// `sync` holds its last action while inference runs.
    Waiting,
    /// The plan ran out: the reference holds the last frame.
    Exhausted,
}

/// A request ready to go upstream; borrows the scheduler's buffers.
#[derive(Clone, Copy, Debug)]
pub struct RequestView<'a> {
    /// Its id.
    pub id: u32,
    /// Observation time.
    pub t_obs: Instant,
    /// The method.
    pub method: Method,
    /// The d_est in force.
    pub d_est: usize,
    /// Execution horizon.
    pub s: usize,
    /// Frames per chunk.
    pub h: usize,
    /// DoF.
    pub dof: usize,
    /// The committed plan over the new chunk's overlap: `plan_frames` × DoF, frame-major
    /// (frame i is the plan at t_obs + i·Δ); empty for the controller-side methods.
    pub plan: &'a [f32],
    /// Frames in `plan`.
    pub plan_frames: usize,
    /// The weight vector over the new chunk (H values); empty for controller-side methods.
    pub weights: &'a [f32],
}

/// A request in flight, as the pipeline sees it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Pending {
    id: u32,
    /// Request id of the plan in force when it was sent (0: none).
    base: u32,
    t_obs: Instant,
}

/// The scheduler: chunk ring, weights, alignment, delay estimate, requests.
#[derive(Debug)]
pub struct Scheduler {
    method: Method,
    pipeline: Pipeline,
    ring: ChunkRing<RING_SLOTS>,
    blend: Weights,
    upstream: Option<Weights>,
    /// The weights of the request being handed out: `upstream`, its ramp ending where the
    /// committed plan does.
    request_weights: Weights,
    pending: heapless::Vec<Pending, MAX_IN_FLIGHT>,
    delay: DelayEstimator,
    in_flight: InFlightTable<MAX_IN_FLIGHT>,
    bounds: AlignBounds,
    dof: usize,
    /// The check a chunk must have passed ([`link_config`]); `None` if the robot does not
    /// fit it, and then every chunk is refused.
    check: Option<LinkConfig>,
    next_id: u32,
    next_request: Option<Instant>,
    /// `sync`: set while its request is in flight.
    sync_pending: bool,
    plan_buf: [f32; MAX_H * MAX_DOF],
    plan_frames: usize,
    request_ready: Option<(u32, Instant)>,
    /// When the last diverged chunk was switched in, until a chunk observed since then is
    /// executed unmarked: requests meanwhile commit only the delay region of the plan.
    recovering_since: Option<Instant>,
    counters: ScheduleCounters,
}

impl Scheduler {
    /// Numbers the requests from `id` on (0 counts as 1). A controller without storage
    /// starts each run at a random id, so that chunks recorded in an earlier run answer no
    /// request of this one.
    pub fn set_next_request_id(&mut self, id: u32) {
        self.next_id = id.max(1);
    }

    /// A scheduler for `config` executing `method`, with the default [`Pipeline`].
    #[must_use]
    pub fn new(config: &RobotConfig, method: Method) -> Scheduler {
        Scheduler::with_pipeline(config, method, Pipeline::default())
    }

    /// A scheduler for `config` executing `method` with `pipeline` (which only the
    /// policy-side methods use).
    #[must_use]
    pub fn with_pipeline(config: &RobotConfig, method: Method, pipeline: Pipeline) -> Scheduler {
        let (h, s, d_est) = (config.h, config.s, config.d_est);
        let frame = Duration::from_micros(config.frame_period_us() as i64);
        Scheduler {
            method,
            pipeline,
            ring: ChunkRing::new(),
            blend: Weights::new(Schedule::Linear, h, s, d_est),
            upstream: method.schedule().map(|sch| Weights::new(sch, h, s, d_est)),
            request_weights: Weights::new(Schedule::Ones, h, s, d_est),
            pending: heapless::Vec::new(),
            delay: DelayEstimator::new(
                config.delay_mode,
                d_est,
                COLD_START_CHUNKS,
                1,
                h.saturating_sub(s + 1).max(1),
            ),
            in_flight: InFlightTable::new(),
            bounds: AlignBounds {
                frame,
                h,
                s,
                max_age: Duration::from_millis(i64::from(config.max_chunk_age_ms)),
                future_tolerance: Duration::from_millis(i64::from(config.future_tolerance_ms)),
            },
            dof: config.dof(),
            check: link_config(config).ok(),
            next_id: 1,
            next_request: None,
            sync_pending: false,
            plan_buf: [0.0; MAX_H * MAX_DOF],
            plan_frames: 0,
            request_ready: None,
            recovering_since: None,
            counters: ScheduleCounters::default(),
        }
    }

    /// The method.
    #[must_use]
    pub const fn method(&self) -> Method {
        self.method
    }

    /// The pipeline.
    #[must_use]
    pub const fn pipeline(&self) -> Pipeline {
        self.pipeline
    }

    /// Counters.
    #[must_use]
    pub const fn counters(&self) -> &ScheduleCounters {
        &self.counters
    }

    /// The delay estimator.
    #[must_use]
    pub const fn delay(&self) -> &DelayEstimator {
        &self.delay
    }

    /// The controller-side blend weights in force.
    #[must_use]
    pub const fn blend_weights(&self) -> &Weights {
        &self.blend
    }

    /// The plan in force.
    #[must_use]
    pub fn plan(&self) -> Option<&Chunk> {
        self.ring.active()
    }

    /// Requests in flight.
    #[must_use]
    pub fn in_flight(&self) -> usize {
        self.in_flight.len()
    }

    /// Forgets the plan and every request (after a stop); requests start again at `now`.
    pub fn reset(&mut self, now: Instant) {
        self.ring.clear();
        self.counters.lost_requests = self
            .counters
            .lost_requests
            .saturating_add(self.in_flight.len() as u32);
        self.in_flight.clear();
        self.pending.clear();
        self.sync_pending = false;
        self.next_request = Some(now);
        self.request_ready = None;
        self.recovering_since = None;
    }

    /// `true` while the scheduler recovers from a diverged chunk: from its switch until a
    /// chunk observed since is executed unmarked. Requests commit only the delay region then.
    #[must_use]
    pub const fn recovering(&self) -> bool {
        self.recovering_since.is_some()
    }

    fn frame_us(&self) -> i64 {
        self.bounds.frame.as_micros().max(1)
    }

    /// The plan's fractional frame index at `t` (before any hold).
    fn plan_x(&self, chunk: &Chunk, t: Instant) -> f64 {
        (t - chunk.t0).as_micros() as f64 / self.frame_us() as f64
    }

    /// The plan in force at `t`, the fractional frame it is sampled at (after any hold) and
    /// its status; `None` without a plan.
    fn locate(&self, t: Instant) -> Option<(&Chunk, f64, PlanStatus)> {
        let plan = self.ring.active()?;
        let x = self.plan_x(plan, t);
        let (x, status) = match self.method {
            Method::Sync if x >= self.bounds.s as f64 => {
                (self.bounds.s as f64, PlanStatus::Waiting)
            }
            _ if x > plan.last_index() => (plan.last_index(), PlanStatus::Exhausted),
            _ => (x, PlanStatus::Active),
        };
        Some((plan, x, status))
    }

    /// The reference at `t` into `out` (DoF values); `hold` is used when there is no plan.
    pub fn reference(&self, t: Instant, hold: &[f64], out: &mut [f64]) -> PlanStatus {
        let Some((plan, x, status)) = self.locate(t) else {
            for (o, h) in out.iter_mut().zip(hold) {
                *o = *h;
            }
            return PlanStatus::NoPlan;
        };
        plan.sample_all(x, out);
        status
    }

    /// The reference at `t` with its velocity and acceleration (per second) into `out`: the
    /// plan's spline and its analytic derivatives; held values (no plan, `sync` waiting, an
    /// exhausted plan) are at rest. `hold` is used when there is no plan.
    pub fn reference_state(&self, t: Instant, hold: &[f64], out: &mut [State]) -> PlanStatus {
        let Some((plan, x, status)) = self.locate(t) else {
            for (o, h) in out.iter_mut().zip(hold) {
                *o = State::rest(*h);
            }
            return PlanStatus::NoPlan;
        };
        let frame_s = self.frame_us() as f64 * 1e-6;
        for (d, o) in out.iter_mut().enumerate().take(plan.dof()) {
            let (p, v, a) = plan.sample_derivatives(d, x);
            *o = if status == PlanStatus::Active {
                State {
                    p,
                    v: v / frame_s,
                    a: a / (frame_s * frame_s),
                }
            } else {
                State::rest(p)
            };
        }
        status
    }

    /// What the reference uses of DoF `d`'s limits over the `horizon` seconds from `t`: the
    /// peaks of the plan's spline (exact; see [`Chunk::usage`]) up to where it holds. A held
    /// reference uses nothing.
    #[must_use]
    pub fn usage(&self, t: Instant, d: usize, horizon: f64) -> Usage {
        let Some((plan, x, PlanStatus::Active)) = self.locate(t) else {
            return Usage::default();
        };
        let frame_s = self.frame_us() as f64 * 1e-6;
        let end = match self.method {
            Method::Sync => self.bounds.s as f64,
            _ => plan.last_index(),
        };
        let (v, a, j) = plan.usage(d, x, (x + horizon / frame_s).min(end));
        Usage {
            v: v / frame_s,
            a: a / (frame_s * frame_s),
            j: j / (frame_s * frame_s * frame_s),
        }
    }

    /// Decides at `now` whether a request is due; if so it is prepared and
    /// [`Scheduler::take_request`] returns it. `running` is `false` while the robot may not
    /// move (enabling, stopping, fault): no request is made then.
    pub fn poll(&mut self, now: Instant, running: bool) {
        if !running {
            return;
        }
        let due = match self.method {
            Method::Sync => {
                // A request whose answer would now be stale is given up: ask again, so one
                // lost request or chunk cannot stall sync for good.
                let give_up = Duration::from_micros(
                    self.frame_us() * self.bounds.h.saturating_sub(self.bounds.s).max(1) as i64,
                )
                .min(self.bounds.max_age);
                let waiting = self.sync_pending
                    && self.pending.last().is_some_and(|p| now - p.t_obs < give_up);
                !waiting
                    && match self.ring.active() {
                        None => true,
                        Some(p) => self.plan_x(p, now) >= self.bounds.s as f64,
                    }
            }
            _ => match self.next_request {
                None => true,
                Some(t) => now >= t,
            },
        };
        if !due {
            return;
        }
        if self.method.is_aligned() {
            // Keep the request grid: every s frames after the first request.
            let period = Duration::from_micros(self.frame_us() * self.bounds.s as i64);
            let mut next = self.next_request.unwrap_or(now) + period;
            while next <= now {
                next += period;
            }
            self.next_request = Some(next);
        }
        let id = self.next_id;
        self.next_id = self.next_id.wrapping_add(1).max(1);
        let before = self.in_flight.evicted;
        self.in_flight.insert(InFlight {
            id,
            t_obs: now,
            sent: now,
        });
        if self.pending.is_full() && !self.pending.is_empty() {
            self.pending.remove(0);
        }
        let _ = self.pending.push(Pending {
            id,
            base: self.ring.active().map_or(0, |p| p.request_id),
            t_obs: now,
        });
        self.counters.lost_requests = self
            .counters
            .lost_requests
            .saturating_add(self.in_flight.evicted - before);
        self.sync_pending = self.method == Method::Sync;
        self.counters.requests = self.counters.requests.saturating_add(1);
        self.fill_committed_plan(now);
        self.request_ready = Some((id, now));
    }

    /// The committed plan over frames [0, H − s) of a chunk observed at `t_obs`, as far as
    /// the plan in force reaches.
    fn fill_committed_plan(&mut self, t_obs: Instant) {
        self.plan_frames = 0;
        if self.upstream.is_none() {
            return;
        }
        let Some(plan) = self.ring.active() else {
            return;
        };
        let dof = self.dof;
        let mut overlap = self.bounds.h.saturating_sub(self.bounds.s);
        if self.recovering_since.is_some() {
            // After a divergence the plan holds only for the frames the robot executes
            // while the new chunk is computed: commit those alone.
            overlap = overlap.min(self.delay.d_est());
        }
        let x0 = self.plan_x(plan, t_obs);
        let mut frames = 0;
        for i in 0..overlap {
            let x = x0 + i as f64;
            if x > plan.last_index() {
                break;
            }
            let Some(row) = self.plan_buf.get_mut(i * dof..(i + 1) * dof) else {
                break;
            };
            for (d, v) in row.iter_mut().enumerate() {
                *v = plan.sample(d, x) as f32;
            }
            frames = i + 1;
        }
        self.plan_frames = frames;
    }

    /// `true` if a request committed to `active` is still expected in time: by
    /// t_obs + (d_est + s)·Δ, after `now` and before `active` runs out.
    fn conditioned_expected(&self, now: Instant, active: &Chunk) -> bool {
        let frame = self.frame_us();
        let wait = Duration::from_micros(frame * (self.delay.d_est() + self.bounds.s) as i64);
        let end = active.t0 + Duration::from_micros((active.last_index() * frame as f64) as i64);
        self.pending.iter().any(|p| {
            let by = p.t_obs + wait;
            p.base == active.request_id && by > now && by <= end
        })
    }

    /// The request prepared by the last [`Scheduler::poll`], once.
    pub fn take_request(&mut self) -> Option<RequestView<'_>> {
        let (id, t_obs) = self.request_ready.take()?;
        let dof = self.dof;
        if let Some(w) = self.upstream {
            // An empty plan leaves the weights unused: they go out as the schedule has them.
            self.request_weights = if self.plan_frames == 0 {
                w
            } else {
                w.ending_at(self.plan_frames)
            };
        }
        let (plan, weights) = match &self.upstream {
            Some(_) => (
                self.plan_buf.get(..self.plan_frames * dof).unwrap_or(&[]),
                self.request_weights.as_slice(),
            ),
            None => (&[][..], &[][..]),
        };
        Some(RequestView {
            id,
            t_obs,
            method: self.method,
            d_est: self.delay.d_est(),
            s: self.bounds.s,
            h: self.bounds.h,
            dof,
            plan,
            plan_frames: self.plan_frames,
            weights,
        })
    }

    /// The one check ([`link_config`]: the robot's DoF, H and position limits, no margin)
    /// of a chunk that does not come from the link (on the link the receiver makes the
    /// [`ValidChunk`]). Counts nothing: a refused chunk was never offered.
    ///
    /// # Errors
    /// [`ChunkError::Invalid`] (or, for a robot that does not fit the link protocol,
    /// [`ChunkError::OtherConfiguration`]).
    pub fn check(&self, chunk: WireChunk) -> Result<ValidChunk, ChunkError> {
        match &self.check {
            Some(c) => c.check_chunk(chunk).map_err(ChunkError::Invalid),
            None => Err(ChunkError::OtherConfiguration),
        }
    }

    /// [`Scheduler::check`] of a chunk of this robot's shape made of its parts: the answer
    /// to request `request_id` observed at `t_obs`, H × DoF positions frame-major.
    ///
    /// # Errors
    /// As [`Scheduler::check`]; more positions than a chunk carries are a wrong shape.
    pub fn check_frames(
        &self,
        request_id: u32,
        t_obs: Instant,
        frames: &[f32],
        diverged: bool,
    ) -> Result<ValidChunk, ChunkError> {
        let shape = ChunkError::Invalid(InvalidChunk::WrongShape);
        let chunk = WireChunk {
            request_id,
            t_obs_us: t_obs.as_micros(),
            dof: u8::try_from(self.dof).map_err(|_| shape)?,
            h: u8::try_from(self.bounds.h).map_err(|_| shape)?,
            flags: if diverged { WireChunk::DIVERGED } else { 0 },
            frames: heapless::Vec::from_slice(frames).map_err(|_| shape)?,
        };
        self.check(chunk)
    }

    /// Offers a chunk that arrived at `now`. On success it is the plan from now on.
    ///
    /// The chunk's positions are not looked at: its [`ValidChunk`] says they passed the
    /// check of this scheduler's configuration ([`link_config`]); one checked against
    /// another is refused ([`ChunkError::OtherConfiguration`]).
    ///
    /// A diverged chunk ([`ValidChunk::diverged`]) is switched in at its aligned frame like
    /// any other, and never skipped for one conditioned on the plan in force (that plan is
    /// what the policy found obsolete); its switch is counted as a divergence seam, and from
    /// it until a chunk observed since is executed unmarked, requests commit only the delay
    /// region of the plan ([`Scheduler::recovering`]).
    pub fn on_chunk(&mut self, now: Instant, c: &ValidChunk) -> Result<Accepted, ChunkError> {
        self.counters.received = self.counters.received.saturating_add(1);
        match self.accept(now, c) {
            Ok(a) => {
                self.counters.executed = self.counters.executed.saturating_add(1);
                if c.diverged() {
                    self.counters.diverged = self.counters.diverged.saturating_add(1);
                    self.recovering_since = Some(now);
                } else if self
                    .recovering_since
                    .is_some_and(|t| Instant::from_micros(c.t_obs_us()) >= t)
                {
                    self.recovering_since = None;
                }
                Ok(a)
            }
            Err(Refusal::Skipped) => {
                self.counters.skipped = self.counters.skipped.saturating_add(1);
                Err(ChunkError::Superseded)
            }
            Err(Refusal::Error(
                e @ (ChunkError::Superseded | ChunkError::Align(AlignError::Stale { .. })),
            )) => {
                self.counters.stale = self.counters.stale.saturating_add(1);
                Err(e)
            }
            Err(Refusal::Error(e)) => {
                self.counters.rejected = self.counters.rejected.saturating_add(1);
                Err(e)
            }
        }
    }

    fn accept(&mut self, now: Instant, c: &ValidChunk) -> Result<Accepted, Refusal> {
        if !self.check.as_ref().is_some_and(|k| c.checked_by(k)) {
            return Err(ChunkError::OtherConfiguration.into());
        }
        let (request_id, t_obs) = (c.request_id(), Instant::from_micros(c.t_obs_us()));
        // The check and a future t_obs come before the request is consumed, so a broken
        // chunk cannot cancel a genuine request; a stale answer does consume it.
        let k = switch_frame(t_obs, now, &self.bounds);
        if let Err(e @ AlignError::Future { .. }) = k {
            return Err(ChunkError::Align(e).into());
        }
        match self.in_flight.get(request_id) {
            None => return Err(ChunkError::UnknownRequest.into()),
            Some(r) if r.t_obs != t_obs => return Err(ChunkError::ObservationMismatch.into()),
            Some(_) => {}
        }
        let _ = self.in_flight.take(request_id);
        let base = match self.pending.iter().position(|p| p.id == request_id) {
            Some(i) => Some(self.pending.remove(i).base),
            None => None,
        };
        if self.method == Method::Sync {
            self.sync_pending = false;
        }
        let delay_frames = (now - t_obs).as_micros() as f64 / self.frame_us() as f64;
        if delay_frames.is_finite() && delay_frames >= 0.0 && self.delay.record(delay_frames as f32)
        {
            let d = self.delay.d_est();
            self.blend.update_d_est(d);
            if let Some(w) = self.upstream.as_mut() {
                w.update_d_est(d);
            }
        }
        let k = k.map_err(ChunkError::Align)?;
        if let Some(active) = self.ring.active() {
            if self.method.is_aligned() && t_obs <= active.t_obs {
                return Err(ChunkError::Superseded.into());
            }
            if self.pipeline == Pipeline::Conditioned
                && self.upstream.is_some()
                && !c.diverged()
                && base.is_some_and(|b| b != active.request_id)
                && self.conditioned_expected(now, active)
            {
                return Err(Refusal::Skipped);
            }
        }
        let method = self.method;
        let blend = self.blend;
        let frame_us = self.frame_us();
        let (staging, active) = self.ring.staging_and_active();
        let shape = ChunkError::Invalid(InvalidChunk::WrongShape);
        let Some(slot) = staging else {
            return Err(shape.into());
        };
        if !slot.fill(c.h(), c.dof(), c.frames()) {
            return Err(shape.into());
        }
        slot.request_id = request_id;
        slot.t_obs = t_obs;
        slot.arrival = now;
        slot.t0 = if method.is_aligned() { t_obs } else { now };
        if method == Method::AsyncBlend {
            if let Some(old) = active {
                blend_into(slot, old, &blend, frame_us);
            }
        }
        self.ring.commit();
        Ok(Accepted {
            k: if method.is_aligned() { k } else { 0.0 },
            delay_frames,
        })
    }
}

/// Why [`Scheduler::accept`] did not execute a chunk.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Refusal {
    /// Refused or stale.
    Error(ChunkError),
    /// Conditioned on a plan no longer in force ([`Pipeline::Conditioned`]).
    Skipped,
}

impl From<ChunkError> for Refusal {
    fn from(e: ChunkError) -> Self {
        Refusal::Error(e)
    }
}

/// new(i) ← w(i)·old(t_i) + (1 − w(i))·new(i) wherever the old plan reaches t_i.
fn blend_into(new: &mut Chunk, old: &Chunk, w: &Weights, frame_us: i64) {
    let offset = (new.t0 - old.t0).as_micros() as f64 / frame_us as f64;
    let dof = new.dof().min(old.dof());
    for i in 0..new.h() {
        let wi = f64::from(w.get(i));
        let x = offset + i as f64;
        if wi <= 0.0 || x > old.last_index() || x < 0.0 {
            continue;
        }
        let Some(row) = new.frame_mut(i) else {
            continue;
        };
        for (d, v) in row.iter_mut().enumerate().take(dof) {
            *v = (wi * old.sample(d, x) + (1.0 - wi) * f64::from(*v)) as f32;
        }
    }
    new.fit_spline();
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::RobotConfig;

    fn cfg() -> RobotConfig {
        RobotConfig::bimanual()
    }

    fn frames(value: f32, dof: usize, h: usize) -> heapless::Vec<f32, { MAX_H * MAX_DOF }> {
        (0..h * dof).map(|_| value).collect()
    }

    /// Every DoF of frame j at 0.01·j.
    fn ramp(dof: usize, h: usize) -> heapless::Vec<f32, { MAX_H * MAX_DOF }> {
        (0..h * dof).map(|i| (i / dof) as f32 * 0.01).collect()
    }

    /// A scheduler of `method` and its first request, at time 0.
    fn requested(c: &RobotConfig, method: Method) -> (Scheduler, (u32, Instant)) {
        let mut s = Scheduler::new(c, method);
        let first = request(&mut s, Instant::from_millis(0));
        (s, first)
    }

    fn request(s: &mut Scheduler, now: Instant) -> (u32, Instant) {
        s.poll(now, true);
        let r = s.take_request().expect("request due");
        (r.id, r.t_obs)
    }

    /// Offers `f` at `at` as the answer to request `id` observed at `t_obs`, checked as
    /// every chunk is ([`Scheduler::check_frames`]).
    fn offer_at(
        s: &mut Scheduler,
        at: Instant,
        (id, t_obs): (u32, Instant),
        f: &[f32],
        diverged: bool,
    ) -> Result<Accepted, ChunkError> {
        let chunk = s
            .check_frames(id, t_obs, f, diverged)
            .expect("a valid chunk");
        s.on_chunk(at, &chunk)
    }

    /// [`offer_at`] at `at_ms`, unmarked.
    fn offer(
        s: &mut Scheduler,
        at_ms: u64,
        id: u32,
        t_obs: Instant,
        f: &[f32],
    ) -> Result<Accepted, ChunkError> {
        offer_at(s, Instant::from_millis(at_ms), (id, t_obs), f, false)
    }

    #[test]
    fn switch_frame_equals_the_true_delay() {
        let c = cfg();
        for d in (c.d_est - 3)..=(c.d_est + 6) {
            let mut s = Scheduler::new(&c, Method::Async);
            let t0 = Instant::from_millis(1_000);
            let r = request(&mut s, t0);
            let f = frames(0.1, c.dof(), c.h);
            let arr = r.1 + Duration::from_millis(100 * d as i64);
            let a = offer_at(&mut s, arr, r, &f, false).unwrap();
            assert!((a.k - d as f64).abs() < 1e-9, "d = {d}: k = {}", a.k);
        }
    }

    /// A diverged chunk is executed at its aligned frame even where the pipeline would skip
    /// it, counted, and the requests until a chunk observed after its switch is executed
    /// commit the delay region only.
    #[test]
    fn a_diverged_chunk_switches_and_shortens_the_committed_plan() {
        let c = cfg();
        let mut s = Scheduler::new(&c, Method::Train);
        let f = frames(0.1, c.dof(), c.h);
        let ms = Instant::from_millis;
        let r0 = request(&mut s, ms(0));
        assert!(offer_at(&mut s, ms(800), r0, &f, false).is_ok());
        // Two requests committed to chunk 0; the first goes out before the second is answered.
        let r1 = request(&mut s, ms(800));
        let full = s.plan_frames;
        assert!(full > c.d_est);
        let r2 = request(&mut s, ms(1_200));
        assert!(offer_at(&mut s, ms(1_600), r1, &f, false).is_ok());
        // Chunk 2 answers a plan no longer in force; a request committed to chunk 1 is due
        // in time, so unmarked it would be skipped. Marked diverged it is executed.
        let r3 = request(&mut s, ms(1_600));
        let a = offer_at(&mut s, ms(2_000), r2, &f, true).unwrap();
        assert!((a.k - 8.0).abs() < 1e-9);
        assert_eq!(s.counters().diverged, 1);
        assert_eq!(s.counters().skipped, 0);
        assert!(s.recovering());
        // The next request commits the delay region alone, weights 1 there.
        let r = {
            s.poll(ms(2_000), true);
            s.take_request().unwrap()
        };
        let d = r.d_est;
        assert_eq!(r.plan_frames, d.min(full));
        assert!(r.weights[..d].iter().all(|w| *w == 1.0));
        assert!(r.weights[d..].iter().all(|w| *w == 0.0));
        let r4 = (r.id, r.t_obs);
        // Chunk 3 was observed before the switch: recovery goes on.
        let _ = offer_at(&mut s, ms(2_400), r3, &f, false);
        assert!(s.recovering());
        // Chunk 4, observed after it, ends it: the plan is committed whole again.
        assert!(offer_at(&mut s, ms(2_800), r4, &f, false).is_ok());
        assert!(!s.recovering());
        s.poll(ms(2_800), true);
        assert_eq!(s.take_request().unwrap().plan_frames, full);
        assert_eq!(s.counters().diverged, 1);
    }

    #[test]
    fn sync_asks_again_when_its_answer_is_lost() {
        let c = cfg();
        let (mut s, (first, _)) = requested(&c, Method::Sync);
        // Waiting for the answer: no new request while it can still arrive in time.
        let stale_after = 100 * (c.h - c.s) as u64;
        let mut t = Instant::from_millis(4);
        while t < Instant::from_millis(stale_after) {
            s.poll(t, true);
            assert!(s.take_request().is_none(), "asked again at {t}");
            t += Duration::from_millis(4);
        }
        // The answer never came: once it would be stale, sync asks again.
        s.poll(Instant::from_millis(stale_after), true);
        let again = s
            .take_request()
            .expect("a new request after the give-up time");
        assert_ne!(again.id, first);
    }

    #[test]
    fn requests_follow_the_s_frame_grid() {
        let c = cfg();
        let mut s = Scheduler::new(&c, Method::Async);
        let mut ids = heapless::Vec::<u32, 8>::new();
        let mut t = Instant::from_millis(0);
        while t <= Instant::from_millis(1_200) {
            s.poll(t, true);
            if let Some(r) = s.take_request() {
                let _ = ids.push(r.id);
                assert_eq!(r.t_obs.as_micros() % 400_000, 0, "t = {t}");
            }
            t += Duration::from_millis(4);
        }
        assert_eq!(ids.len(), 4); // 0, 400, 800, 1200 ms
        assert_eq!(s.in_flight(), 4);
    }

    #[test]
    fn bad_chunks_are_refused_and_counted() {
        let c = cfg();
        let (mut s, (id, t_obs)) = requested(&c, Method::Async);
        let arr = Instant::from_millis(800);
        let mut f = frames(0.0, c.dof(), c.h);
        // The check refuses shape and values; nothing was offered, nothing counted.
        let invalid = |e| Err(ChunkError::Invalid(e));
        let short = &f[..f.len() - c.dof()];
        assert_eq!(
            s.check_frames(id, t_obs, short, false),
            invalid(InvalidChunk::WrongShape)
        );
        f[5] = f32::NAN;
        f[30] = 100.0;
        assert_eq!(
            s.check_frames(id, t_obs, &f, false),
            invalid(InvalidChunk::NonFinite { frame: 0, dof: 5 })
        );
        f[5] = 0.0;
        assert_eq!(
            s.check_frames(id, t_obs, &f, false),
            invalid(InvalidChunk::OutOfLimits { frame: 1, dof: 10 })
        );
        f[30] = 0.0;
        // A chunk another configuration checked (here: the robot's limits with a margin)
        // is refused as such, without consuming the request.
        let margin = link_config(&c).and_then(|k| {
            let lo: heapless::Vec<f32, MAX_DOF> =
                c.joints().map(|j| j.joint.limits.min as f32).collect();
            let hi: heapless::Vec<f32, MAX_DOF> =
                c.joints().map(|j| j.joint.limits.max as f32).collect();
            k.with_limits(&lo, &hi, 0.1)
        });
        let foreign = margin
            .unwrap()
            .check_chunk(s.check_frames(id, t_obs, &f, false).unwrap().into_chunk())
            .unwrap();
        assert_eq!(
            s.on_chunk(arr, &foreign),
            Err(ChunkError::OtherConfiguration)
        );
        let offer =
            |s: &mut Scheduler, id: u32, t_obs: Instant| offer_at(s, arr, (id, t_obs), &f, false);
        assert_eq!(
            offer(&mut s, id + 7, t_obs),
            Err(ChunkError::UnknownRequest)
        );
        assert!(matches!(
            offer(&mut s, id, Instant::from_millis(900)),
            Err(ChunkError::Align(AlignError::Future { .. }))
        ));
        // None of that consumed the request: the genuine chunk is still executed.
        assert_eq!(offer(&mut s, id, t_obs).map(|a| a.k), Ok(8.0));
        // A replay of it is unknown now.
        assert_eq!(offer(&mut s, id, t_obs), Err(ChunkError::UnknownRequest));
        let n = s.counters();
        assert_eq!((n.received, n.executed, n.rejected, n.stale), (5, 1, 4, 0));
    }

    #[test]
    fn stale_and_superseded_chunks_are_not_executed() {
        let c = cfg();
        let (mut s, (id0, t0)) = requested(&c, Method::Async);
        let (id1, t1) = request(&mut s, Instant::from_millis(400));
        let f = frames(0.0, c.dof(), c.h);
        assert!(offer(&mut s, 1_200, id1, t1, &f).is_ok());
        assert_eq!(
            offer(&mut s, 1_300, id0, t0, &f),
            Err(ChunkError::Superseded)
        );
        let r2 = request(&mut s, Instant::from_millis(1_300));
        assert!(matches!(
            offer_at(&mut s, r2.1 + Duration::from_millis(2_000), r2, &f, false),
            Err(ChunkError::Align(AlignError::Stale { .. }))
        ));
        assert_eq!(s.counters().stale, 2);
        assert_eq!(s.plan().unwrap().request_id, id1);
    }

    #[test]
    fn async_blend_uses_the_weights() {
        let c = cfg();
        let mut s = Scheduler::new(&c, Method::AsyncBlend);
        let dof = c.dof();
        let (id0, t0) = request(&mut s, Instant::from_millis(0));
        offer(&mut s, 800, id0, t0, &frames(0.0, dof, c.h)).unwrap();
        let (id1, t1) = request(&mut s, Instant::from_millis(1_200));
        offer(&mut s, 2_000, id1, t1, &frames(0.4, dof, c.h)).unwrap();
        let plan = s.plan().unwrap();
        let w = s.blend_weights();
        // Old plan is 0 where it reaches (new frames 0..=11, old frames 12..=23): new = 1 − w.
        for i in 0..c.h {
            let got = plan.frame(i).unwrap()[0];
            let want = 0.4 * if i <= 11 { 1.0 - w.get(i) } else { 1.0 };
            assert!((got - want).abs() < 1e-6, "frame {i}: {got} vs {want}");
        }
    }

    #[test]
    fn sync_holds_after_s_frames_and_starts_new_chunks_at_frame_zero() {
        let c = cfg();
        let dof = c.dof();
        let (mut s, (id, t_obs)) = requested(&c, Method::Sync);
        s.poll(Instant::from_millis(10), true);
        assert!(s.take_request().is_none(), "one request at a time");
        let ramp = ramp(dof, c.h);
        let arr = Instant::from_millis(900);
        assert_eq!(offer(&mut s, 900, id, t_obs, &ramp).unwrap().k, 0.0);
        let mut out = [0.0; MAX_DOF];
        assert_eq!(s.reference(arr, &[], &mut out), PlanStatus::Active);
        assert!(out[0].abs() < 1e-6);
        let late = arr + Duration::from_millis(1_000);
        assert_eq!(s.reference(late, &[], &mut out), PlanStatus::Waiting);
        assert!((out[0] - 0.04).abs() < 1e-6, "holds frame s = 4");
        s.poll(late, true);
        assert!(s.take_request().is_some());
    }

    #[test]
    fn pipeline_names_round_trip() {
        for p in Pipeline::ALL {
            assert_eq!(Pipeline::from_name(p.as_str()), Some(p));
        }
        assert_eq!(Pipeline::from_name("every"), None);
        assert_eq!(Pipeline::default(), Pipeline::Conditioned);
    }

    #[test]
    fn conditioned_skips_chunks_made_for_a_replaced_plan() {
        let c = cfg();
        let f = frames(0.1, c.dof(), c.h);
        let (mut s, r1) = requested(&c, Method::Train);
        let r2 = request(&mut s, Instant::from_millis(400)); // no plan yet: base 0
        assert!(offer(&mut s, 740, r1.0, r1.1, &f).is_ok());
        let r3 = request(&mut s, Instant::from_millis(800)); // base: chunk 1
                                                             // Chunk 2 was made for no plan; chunk 3, made for chunk 1, is due by 2 s.
        assert_eq!(
            offer(&mut s, 1_140, r2.0, r2.1, &f),
            Err(ChunkError::Superseded)
        );
        assert_eq!(s.plan().unwrap().request_id, r1.0);
        let r4 = request(&mut s, Instant::from_millis(1_200)); // base: chunk 1
        assert!(offer(&mut s, 1_540, r3.0, r3.1, &f).is_ok());
        let r5 = request(&mut s, Instant::from_millis(1_600)); // base: chunk 3
        assert_eq!(
            offer(&mut s, 1_940, r4.0, r4.1, &f),
            Err(ChunkError::Superseded)
        );
        // Chunk 5 is lost: chunk 6, made for chunk 3 as well, takes over seamlessly.
        let r6 = request(&mut s, Instant::from_millis(2_000)); // base: chunk 3
        let r7 = request(&mut s, Instant::from_millis(2_400)); // base: chunk 3
        assert!(offer(&mut s, 2_740, r6.0, r6.1, &f).is_ok());
        let r8 = request(&mut s, Instant::from_millis(2_800)); // base: chunk 6
        let r9 = request(&mut s, Instant::from_millis(3_200)); // base: chunk 6
                                                               // Chunk 7 (made for chunk 3) comes late, when chunk 8 is overdue (due by 4.0 s) and
                                                               // chunk 9 would be due only after chunk 6 runs out (4.4 s > 4.3 s): it is executed
                                                               // rather than waited for.
        assert!(offer(&mut s, 4_050, r7.0, r7.1, &f).is_ok());
        assert_eq!(s.plan().unwrap().request_id, r7.0);
        let _ = (r5, r8, r9);
        let n = s.counters();
        assert_eq!((n.executed, n.skipped, n.stale, n.rejected), (4, 2, 0, 0));
    }

    #[test]
    fn conditioned_leaves_the_controller_side_methods_alone() {
        let c = cfg();
        let f = frames(0.1, c.dof(), c.h);
        for m in [Method::Async, Method::AsyncBlend] {
            let mut s = Scheduler::with_pipeline(&c, m, Pipeline::Conditioned);
            let r1 = request(&mut s, Instant::from_millis(0));
            let r2 = request(&mut s, Instant::from_millis(400));
            assert!(offer(&mut s, 740, r1.0, r1.1, &f).is_ok());
            let _ = request(&mut s, Instant::from_millis(800));
            assert!(offer(&mut s, 1_140, r2.0, r2.1, &f).is_ok(), "{m}");
            assert_eq!(s.counters().skipped, 0);
        }
    }

    #[test]
    fn policy_side_methods_send_the_committed_plan() {
        let c = cfg();
        let dof = c.dof();
        let (mut s, (id, t_obs)) = requested(&c, Method::Train);
        let ramp = ramp(dof, c.h);
        offer(&mut s, 800, id, t_obs, &ramp).unwrap();
        s.poll(Instant::from_millis(1_200), true);
        let r = s.take_request().unwrap();
        assert_eq!(r.method, Method::Train);
        assert_eq!(r.weights.len(), c.h);
        assert_eq!(r.weights[..c.d_est], [1.0; 8]);
        assert_eq!(r.weights[c.d_est], 0.0);
        // The new chunk starts 12 frames into the plan, which reaches 12 more frames.
        assert_eq!(r.plan_frames, 12);
        for i in 0..12 {
            assert!((r.plan[i * dof] - (12 + i) as f32 * 0.01).abs() < 1e-5);
        }
    }
}
