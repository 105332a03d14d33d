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

use crate::align::{switch_frame, AlignBounds, AlignError};
use crate::config::{RobotConfig, MAX_DOF, MAX_H};
use crate::delay::{DelayEstimator, InFlight, InFlightTable};
use crate::ring::{Chunk, ChunkRing};
use crate::weights::{Schedule, Weights};
use core::fmt;
use seam_hal::{Duration, Instant};

/// Slots in the chunk ring.
pub const RING_SLOTS: usize = 4;
/// Requests tracked in flight.
pub const MAX_IN_FLIGHT: usize = 8;
/// Delay measurements skipped at start (cold start).
pub const COLD_START_CHUNKS: u32 = 2;

/// A chunk-transition method.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Method {
    /// Execute, hold while inferring, switch at frame 0.
    Sync,
    /// Switch at the aligned frame, no blending.
    Async,
    /// Blend the overlap on the controller, then switch at the aligned frame.
    AsyncBlend,
    /// The policy blends its clean estimate with the committed plan at every denoising step.
    Simple,
    /// The policy guides denoising toward the committed plan (real-time chunking).
    Infer,
    /// The policy conditions on the committed prefix (prefix-conditioned training).
    Train,
}

impl Method {
    /// All six, in the study's order.
    pub const ALL: [Method; 6] = [
        Method::Sync,
        Method::Async,
        Method::AsyncBlend,
        Method::Simple,
        Method::Infer,
        Method::Train,
    ];

    /// The name on the command line (`async-blend`).
    #[must_use]
    pub const fn as_str(self) -> &'static str {
        match self {
            Method::Sync => "sync",
            Method::Async => "async",
            Method::AsyncBlend => "async-blend",
            Method::Simple => "simple",
            Method::Infer => "infer",
            Method::Train => "train",
        }
    }

    /// Parses a command-line name.
    #[must_use]
    pub fn from_name(s: &str) -> Option<Method> {
        Method::ALL.into_iter().find(|m| m.as_str() == s)
    }

    /// `true` for every method that aligns chunks to their observation time.
    #[must_use]
    pub const fn is_aligned(self) -> bool {
        !matches!(self, Method::Sync)
    }

    /// The schedule of the weights sent upstream, for the policy-side methods.
    #[must_use]
    pub const fn upstream_schedule(self) -> Option<Schedule> {
        match self {
            Method::Simple => Some(Schedule::Linear),
            Method::Infer => Some(Schedule::Exp),
            Method::Train => Some(Schedule::Step),
            _ => None,
        }
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A chunk as it arrives from the link (already authenticated and decoded).
#[derive(Clone, Copy, Debug)]
pub struct ChunkIn<'a> {
    /// The request it answers.
    pub request_id: u32,
    /// Observation time, controller clock.
    pub t_obs: Instant,
    /// Frames in it.
    pub h: usize,
    /// DoF per frame.
    pub dof: usize,
    /// H × DoF positions, frame-major, in joint units.
    pub frames: &'a [f32],
}

/// Why a chunk was not executed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ChunkError {
    /// H or DoF differ from the configuration, or the data length does not match them.
    Shape,
    /// A value is NaN or infinite.
    NonFinite {
        /// The frame.
        frame: usize,
        /// The DoF.
        dof: usize,
    },
    /// A value lies beyond the joint's position limits.
    OutOfLimits {
        /// The frame.
        frame: usize,
        /// The DoF.
        dof: usize,
    },
    /// No request with this id is in flight (never sent, answered already, or given up).
    UnknownRequest,
    /// An older observation than the plan in force: a late chunk overtaken by a newer one.
    Superseded,
    /// The timing does not align (stale or from the future).
    Align(AlignError),
}

impl fmt::Display for ChunkError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ChunkError::Shape => f.write_str("chunk shape differs from the configuration"),
            ChunkError::NonFinite { frame, dof } => {
                write!(f, "non-finite value at frame {frame}, dof {dof}")
            }
            ChunkError::OutOfLimits { frame, dof } => {
                write!(
                    f,
                    "value beyond position limits at frame {frame}, dof {dof}"
                )
            }
            ChunkError::UnknownRequest => f.write_str("no such request in flight"),
            ChunkError::Superseded => f.write_str("older than the plan in force"),
            ChunkError::Align(e) => fmt::Display::fmt(e, f),
        }
    }
}

impl core::error::Error for ChunkError {}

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
    /// Stale chunks (k ≥ H − s, too old, or superseded).
    pub stale: u32,
    /// Chunks refused for shape, values, timing in the future or unknown request.
    pub rejected: u32,
    /// Requests dropped from the in-flight table unanswered.
    pub lost_requests: u32,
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

/// The scheduler: chunk ring, weights, alignment, delay estimate, requests.
#[derive(Debug)]
pub struct Scheduler {
    method: Method,
    ring: ChunkRing<RING_SLOTS>,
    blend: Weights,
    upstream: Option<Weights>,
    delay: DelayEstimator,
    in_flight: InFlightTable<MAX_IN_FLIGHT>,
    bounds: AlignBounds,
    dof: usize,
    min: [f32; MAX_DOF],
    max: [f32; MAX_DOF],
    next_id: u32,
    next_request: Option<Instant>,
    /// `sync`: set while its request is in flight.
    sync_pending: bool,
    plan_buf: [f32; MAX_H * MAX_DOF],
    plan_frames: usize,
    request_ready: Option<(u32, Instant)>,
    counters: ScheduleCounters,
}

impl Scheduler {
    /// A scheduler for `config` executing `method`.
    #[must_use]
    pub fn new(config: &RobotConfig, method: Method) -> Scheduler {
        let (h, s, d_est) = (config.h, config.s, config.d_est);
        let mut min = [0.0f32; MAX_DOF];
        let mut max = [0.0f32; MAX_DOF];
        for j in config.joints() {
            if let (Some(lo), Some(hi)) = (min.get_mut(j.index), max.get_mut(j.index)) {
                *lo = j.joint.limits.min as f32;
                *hi = j.joint.limits.max as f32;
            }
        }
        let frame = Duration::from_micros(config.frame_period_us() as i64);
        Scheduler {
            method,
            ring: ChunkRing::new(),
            blend: Weights::new(Schedule::Linear, h, s, d_est),
            upstream: method
                .upstream_schedule()
                .map(|sch| Weights::new(sch, h, s, d_est)),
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
            min,
            max,
            next_id: 1,
            next_request: None,
            sync_pending: false,
            plan_buf: [0.0; MAX_H * MAX_DOF],
            plan_frames: 0,
            request_ready: None,
            counters: ScheduleCounters::default(),
        }
    }

    /// The method.
    #[must_use]
    pub const fn method(&self) -> Method {
        self.method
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
        self.sync_pending = false;
        self.next_request = Some(now);
        self.request_ready = None;
    }

    fn frame_us(&self) -> i64 {
        self.bounds.frame.as_micros().max(1)
    }

    /// The plan's fractional frame index at `t` (before any hold).
    fn plan_x(&self, chunk: &Chunk, t: Instant) -> f64 {
        (t - chunk.t0).as_micros() as f64 / self.frame_us() as f64
    }

    /// The reference at `t` into `out` (DoF values); `hold` is used when there is no plan.
    pub fn reference(&self, t: Instant, hold: &[f64], out: &mut [f64]) -> PlanStatus {
        let Some(plan) = self.ring.active() else {
            for (o, h) in out.iter_mut().zip(hold) {
                *o = *h;
            }
            return PlanStatus::NoPlan;
        };
        let x = self.plan_x(plan, t);
        let (x, status) = match self.method {
            Method::Sync if x >= self.bounds.s as f64 => {
                (self.bounds.s as f64, PlanStatus::Waiting)
            }
            _ if x > plan.last_index() => (plan.last_index(), PlanStatus::Exhausted),
            _ => (x, PlanStatus::Active),
        };
        plan.sample_all(x, out);
        status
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
                !self.sync_pending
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
        let overlap = self.bounds.h.saturating_sub(self.bounds.s);
        let dof = self.dof;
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

    /// The request prepared by the last [`Scheduler::poll`], once.
    pub fn take_request(&mut self) -> Option<RequestView<'_>> {
        let (id, t_obs) = self.request_ready.take()?;
        let dof = self.dof;
        let (plan, weights) = match &self.upstream {
            Some(w) => (
                self.plan_buf.get(..self.plan_frames * dof).unwrap_or(&[]),
                w.as_slice(),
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

    fn validate(&self, c: &ChunkIn<'_>) -> Result<(), ChunkError> {
        if c.h != self.bounds.h || c.dof != self.dof || c.frames.len() != c.h * c.dof {
            return Err(ChunkError::Shape);
        }
        for (frame, row) in c.frames.chunks_exact(c.dof).enumerate() {
            for (dof, v) in row.iter().enumerate() {
                if !v.is_finite() {
                    return Err(ChunkError::NonFinite { frame, dof });
                }
                let lo = self.min.get(dof).copied().unwrap_or(0.0);
                let hi = self.max.get(dof).copied().unwrap_or(0.0);
                if *v < lo || *v > hi {
                    return Err(ChunkError::OutOfLimits { frame, dof });
                }
            }
        }
        Ok(())
    }

    /// Offers a chunk that arrived at `now`. On success it is the plan from now on.
    pub fn on_chunk(&mut self, now: Instant, c: &ChunkIn<'_>) -> Result<Accepted, ChunkError> {
        self.counters.received = self.counters.received.saturating_add(1);
        let r = self.accept(now, c);
        match r {
            Ok(_) => self.counters.executed = self.counters.executed.saturating_add(1),
            Err(ChunkError::Superseded | ChunkError::Align(AlignError::Stale { .. })) => {
                self.counters.stale = self.counters.stale.saturating_add(1);
            }
            Err(_) => self.counters.rejected = self.counters.rejected.saturating_add(1),
        }
        r
    }

    fn accept(&mut self, now: Instant, c: &ChunkIn<'_>) -> Result<Accepted, ChunkError> {
        self.validate(c)?;
        // Shape, values and a future t_obs are checked before the request is consumed, so a
        // broken chunk cannot cancel a genuine request; a stale answer does consume it.
        let k = switch_frame(c.t_obs, now, &self.bounds);
        if let Err(e @ AlignError::Future { .. }) = k {
            return Err(ChunkError::Align(e));
        }
        if self.in_flight.take(c.request_id).is_none() {
            return Err(ChunkError::UnknownRequest);
        }
        if self.method == Method::Sync {
            self.sync_pending = false;
        }
        let delay_frames = (now - c.t_obs).as_micros() as f64 / self.frame_us() as f64;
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
            if self.method.is_aligned() && c.t_obs <= active.t_obs {
                return Err(ChunkError::Superseded);
            }
        }
        let method = self.method;
        let blend = self.blend;
        let frame_us = self.frame_us();
        let (staging, active) = self.ring.staging_and_active();
        let Some(slot) = staging else {
            return Err(ChunkError::Shape);
        };
        if !slot.fill(c.h, c.dof, c.frames) {
            return Err(ChunkError::Shape);
        }
        slot.request_id = c.request_id;
        slot.t_obs = c.t_obs;
        slot.arrival = now;
        slot.t0 = if method.is_aligned() { c.t_obs } else { now };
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

    fn request(s: &mut Scheduler, now: Instant) -> (u32, Instant) {
        s.poll(now, true);
        let r = s.take_request().expect("request due");
        (r.id, r.t_obs)
    }

    #[test]
    fn switch_frame_equals_the_true_delay() {
        let c = cfg();
        for d in (c.d_est - 3)..=(c.d_est + 6) {
            let mut s = Scheduler::new(&c, Method::Async);
            let t0 = Instant::from_millis(1_000);
            let (id, t_obs) = request(&mut s, t0);
            let f = frames(0.1, c.dof(), c.h);
            let arr = t_obs + Duration::from_millis(100 * d as i64);
            let chunk = ChunkIn {
                request_id: id,
                t_obs,
                h: c.h,
                dof: c.dof(),
                frames: &f,
            };
            let a = s.on_chunk(arr, &chunk).unwrap();
            assert!((a.k - d as f64).abs() < 1e-9, "d = {d}: k = {}", a.k);
        }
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
        let mut s = Scheduler::new(&c, Method::Async);
        let (id, t_obs) = request(&mut s, Instant::from_millis(0));
        let arr = Instant::from_millis(800);
        let mut f = frames(0.0, c.dof(), c.h);
        let offer = |s: &mut Scheduler, f: &[f32], id: u32, t_obs: Instant, h: usize| {
            s.on_chunk(
                arr,
                &ChunkIn {
                    request_id: id,
                    t_obs,
                    h,
                    dof: c.dof(),
                    frames: f,
                },
            )
        };
        assert_eq!(
            offer(&mut s, &f, id, t_obs, c.h - 1),
            Err(ChunkError::Shape)
        );
        f[5] = f32::NAN;
        assert_eq!(
            offer(&mut s, &f, id, t_obs, c.h),
            Err(ChunkError::NonFinite { frame: 0, dof: 5 })
        );
        f[5] = 100.0;
        assert_eq!(
            offer(&mut s, &f, id, t_obs, c.h),
            Err(ChunkError::OutOfLimits { frame: 0, dof: 5 })
        );
        f[5] = 0.0;
        assert_eq!(
            offer(&mut s, &f, id + 7, t_obs, c.h),
            Err(ChunkError::UnknownRequest)
        );
        assert!(matches!(
            offer(&mut s, &f, id, Instant::from_millis(900), c.h),
            Err(ChunkError::Align(AlignError::Future { .. }))
        ));
        // None of that consumed the request: the genuine chunk is still executed.
        assert_eq!(offer(&mut s, &f, id, t_obs, c.h).map(|a| a.k), Ok(8.0));
        // A replay of it is unknown now.
        assert_eq!(
            offer(&mut s, &f, id, t_obs, c.h),
            Err(ChunkError::UnknownRequest)
        );
        let n = s.counters();
        assert_eq!((n.received, n.executed, n.rejected, n.stale), (7, 1, 6, 0));
    }

    #[test]
    fn stale_and_superseded_chunks_are_not_executed() {
        let c = cfg();
        let mut s = Scheduler::new(&c, Method::Async);
        let (id0, t0) = request(&mut s, Instant::from_millis(0));
        let (id1, t1) = request(&mut s, Instant::from_millis(400));
        let f = frames(0.0, c.dof(), c.h);
        let chunk = |id, t_obs| ChunkIn {
            request_id: id,
            t_obs,
            h: c.h,
            dof: c.dof(),
            frames: &f,
        };
        assert!(s
            .on_chunk(Instant::from_millis(1_200), &chunk(id1, t1))
            .is_ok());
        assert_eq!(
            s.on_chunk(Instant::from_millis(1_300), &chunk(id0, t0)),
            Err(ChunkError::Superseded)
        );
        let (id2, t2) = request(&mut s, Instant::from_millis(1_300));
        assert!(matches!(
            s.on_chunk(t2 + Duration::from_millis(2_000), &chunk(id2, t2)),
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
        let zeros = frames(0.0, dof, c.h);
        let ch = ChunkIn {
            request_id: id0,
            t_obs: t0,
            h: c.h,
            dof,
            frames: &zeros,
        };
        s.on_chunk(Instant::from_millis(800), &ch).unwrap();
        let (id1, t1) = request(&mut s, Instant::from_millis(1_200));
        let ones = frames(0.4, dof, c.h);
        let ch = ChunkIn {
            request_id: id1,
            t_obs: t1,
            h: c.h,
            dof,
            frames: &ones,
        };
        s.on_chunk(Instant::from_millis(2_000), &ch).unwrap();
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
        let mut s = Scheduler::new(&c, Method::Sync);
        let (id, t_obs) = request(&mut s, Instant::from_millis(0));
        s.poll(Instant::from_millis(10), true);
        assert!(s.take_request().is_none(), "one request at a time");
        let ramp: heapless::Vec<f32, { MAX_H * MAX_DOF }> =
            (0..c.h * dof).map(|i| (i / dof) as f32 * 0.01).collect();
        let arr = Instant::from_millis(900);
        let ch = ChunkIn {
            request_id: id,
            t_obs,
            h: c.h,
            dof,
            frames: &ramp,
        };
        assert_eq!(s.on_chunk(arr, &ch).unwrap().k, 0.0);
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
    fn policy_side_methods_send_the_committed_plan() {
        let c = cfg();
        let dof = c.dof();
        let mut s = Scheduler::new(&c, Method::Train);
        let (id, t_obs) = request(&mut s, Instant::from_millis(0));
        let ramp: heapless::Vec<f32, { MAX_H * MAX_DOF }> =
            (0..c.h * dof).map(|i| (i / dof) as f32 * 0.01).collect();
        let ch = ChunkIn {
            request_id: id,
            t_obs,
            h: c.h,
            dof,
            frames: &ramp,
        };
        s.on_chunk(Instant::from_millis(800), &ch).unwrap();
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
