//! The closed loop in virtual time: a chunk source → the upstream link → the controller →
//! sim-bus CAN buses → simulated CiA 402 drives, and back.
//!
//! ```text
//! ChunkSource ⇄ PolicyHost/PolicyEndpoint ══ Network ══ Uplink ⇄ Controller ⇄ SimWorld (CAN, drives)
//! ```
//!
//! Every request and chunk crosses the real link codec (postcard, fragmentation, HMAC,
//! replay window, validation against the robot's limits) over a seeded simulated network
//! ([`crate::linked`]); the policy host keeps its own clock and synchronises it over the
//! link. Everything runs on one virtual clock that advances one servo period per step, so a
//! run is a pure function of (configuration, method, source, seed): two runs with the same
//! inputs produce the same CAN log byte for byte.
//!
//! # Measurement
//! Limits are checked on the positions the controller commands, as backward finite
//! differences at the servo period (v = Δp/δ, a = Δv/δ, j = Δa/δ). Every RPDO1 put on a bus
//! is decoded as well and compared with the command: they differ by the encoder
//! quantisation only (at most half a count), which is checked. Checking jerk on the counts
//! themselves would measure quantisation noise (one count at 250 Hz is a jerk step of
//! 1/(cpu·δ³)), so the CAN-side check allows exactly that quantisation bound.
// The simulated world indexes the per-DoF arrays it sized itself: a panic here ends a
// simulated run, and never reaches a robot.
#![allow(clippy::indexing_slicing)]

use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha20Rng;
use rsruckig::prelude::{InputParameter, Ruckig, ThrowErrorHandler, Trajectory};
use seam_can_protocol::object;
use seam_controller::config::{JointConfig, RobotConfig, Unit, MAX_DOF};
use seam_controller::node::{Node, NodeIo};
use seam_controller::schedule::Method;
use seam_controller::uplink::{Dropped, Event, To, Uplink, UplinkConfig};
use seam_controller::{Controller, SafetyState};
use seam_hal::embedded_can::Frame as _;
use seam_hal::{CanFrame, Duration, Instant};
use seam_limiter::check::{Derivatives, Differences, Tally};
use seam_limiter::{JointLimits, State};
use seam_policy::ChunkRequest;
use seam_sim_bus::drive::{Cia402Drive, DriveConfig, InjectedFault};
use seam_sim_bus::fault::FaultConfig;
use seam_sim_bus::world::{BusId, NodeHandle, SimWorld};
use seam_sim_bus::SimPort;
use serde::Serialize;
use std::path::{Path, PathBuf};

use crate::drives::{add_buses, attach_drive, true_state};
use crate::faults::{Fault, FaultKind};
use crate::linked::{sim_key, HostStats, NetConfig, NetStats, Network, PolicyHost, Toward};
use crate::record::{self, Description, Recording, Session, Step, StepKind, Taped};
use seam_can_protocol::{DamiaoCommand, DamiaoState, MitCommand};
use seam_sim_bus::mit::{MitDrive, MitFault};

pub use seam_controller::node::Call;

/// A response: the chunk and when it reaches the controller.
#[derive(Clone, Debug, PartialEq)]
pub struct Response {
    /// The request answered.
    pub request_id: u32,
    /// Observation time the chunk claims.
    pub t_obs_us: u64,
    /// H × DoF frames.
    pub frames: Vec<f32>,
    /// Delay from the request's t_obs to arrival, µs.
    pub delay_us: u64,
    /// The policy ignored the committed plan as implausible: the chunk goes out marked
    /// diverged (`seam_policy::divergence`).
    pub diverged: bool,
}

/// Anything that answers requests with chunks: the scripted source, the reference policy.
///
/// It sits on the policy side of the link: requests reach it decoded from the wire (as the
/// policy's [`ChunkRequest`], ids numbered from 1 in the order they come), and its
/// response is encoded and sent back. `delay_us` is the end-to-end delay it intends (from
/// `t_obs` to the chunk's arrival); the simulated network scatters the arrival around it.
pub trait ChunkSource {
    /// Answers `req`, or `None` to drop it (a lost request).
    fn respond(&mut self, req: &ChunkRequest) -> Option<Response>;
}

/// What to run.
#[derive(Clone, Debug)]
pub struct SimOptions {
    /// The method.
    pub method: Method,
    /// Virtual seconds to run.
    pub seconds: f64,
    /// Seed of the buses' fault injector, the simulated network and the link key (the
    /// source has its own).
    pub seed: u64,
    /// Record every CAN frame of every bus.
    pub can_log: bool,
    /// Assert the e-stop during this window (virtual seconds from start).
    pub estop: Option<(f64, f64)>,
    /// Inject a fault into the drive of one DoF at a time (virtual seconds from start).
    pub drive_fault: Option<(f64, usize, InjectedFault)>,
    /// Called with `true` right before and `false` right after every call into the
    /// controller and its uplink (for the allocation-counting test and the tick benchmark).
    pub control_scope: Option<fn(Call, bool)>,
    /// The simulated network between the controller and the policy host.
    pub net: NetConfig,
    /// Lose every datagram in this window (virtual seconds from start): the policy host
    /// goes silent.
    pub link_down: Option<(f64, f64)>,
    /// Faults to inject, each at its time ([`crate::faults`]).
    pub faults: Vec<Fault>,
    /// Changes the simulated drive of a DoF before the run (another device type, drive
    /// modes or shipped mapping), called with the DoF index.
    pub drive_setup: Option<fn(usize, &mut DriveConfig)>,
    /// Record the session ([`crate::record`]): every I/O call of the node, for replay, and
    /// the channels for people.
    pub record: bool,
}

impl SimOptions {
    /// A plain run.
    #[must_use]
    pub fn new(method: Method, seconds: f64, seed: u64) -> Self {
        SimOptions {
            method,
            seconds,
            seed,
            can_log: false,
            estop: None,
            drive_fault: None,
            control_scope: None,
            net: NetConfig::default(),
            link_down: None,
            faults: Vec::new(),
            drive_setup: None,
            record: false,
        }
    }
}

/// Limit checks on a sequence of commanded positions.
#[derive(Clone, Copy, Debug, Default, Serialize, PartialEq)]
pub struct LimitStats {
    /// Samples where a limit was exceeded (position, v, a or j).
    pub violations: u64,
    /// Largest |v|/vmax.
    pub max_v_ratio: f64,
    /// Largest |a|/amax.
    pub max_a_ratio: f64,
    /// Largest |j|/jmax.
    pub max_j_ratio: f64,
}

impl From<Tally> for LimitStats {
    fn from(t: Tally) -> Self {
        LimitStats {
            violations: t.violations,
            max_v_ratio: t.worst.v,
            max_a_ratio: t.worst.a,
            max_j_ratio: t.worst.j,
        }
    }
}

/// Per-group summary.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct GroupStats {
    /// Group name.
    pub name: String,
    /// Unit of its joints (the first joint's).
    pub unit: String,
    /// RMS jerk of the command over the run and the group's DoF, unit/s³.
    pub rms_jerk: f64,
}

/// The scheduler's measured delay and the supervisor's counters at the end of a run, as
/// `seam sim` and the daemon report them.
#[derive(Clone, Copy, Debug, Default, Serialize, PartialEq)]
pub struct LoopCounters {
    /// Median measured delay, frames.
    pub delay_median: Option<f32>,
    /// p95 measured delay, frames.
    pub delay_p95: Option<f32>,
    /// Largest measured delay, frames.
    pub delay_max: f32,
    /// Underruns.
    pub underruns: u32,
    /// Upstream timeouts.
    pub timeouts: u32,
    /// Drive faults latched.
    pub faults: u32,
    /// E-stops.
    pub estops: u32,
}

impl LoopCounters {
    /// `ctl`'s.
    #[must_use]
    pub fn of(ctl: &Controller) -> Self {
        let delay = ctl.scheduler().delay();
        let sv = ctl.supervisor().counters();
        LoopCounters {
            delay_median: delay.median(),
            delay_p95: delay.p95(),
            delay_max: delay.max(),
            underruns: sv.underruns,
            timeouts: sv.timeouts,
            faults: sv.faults,
            estops: sv.estops,
        }
    }
}

/// The summary of one run.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct SimReport {
    /// Method.
    pub method: String,
    /// Virtual seconds.
    pub seconds: f64,
    /// Seed.
    pub seed: u64,
    /// Requests sent.
    pub requests: u32,
    /// Chunks received.
    pub chunks_received: u32,
    /// Chunks executed.
    pub chunks_executed: u32,
    /// Stale chunks.
    pub chunks_stale: u32,
    /// Chunks the scheduler skipped (answers to requests committed to a plan no longer in
    /// force while a chunk committed to the plan in force was on its way).
    pub chunks_skipped: u32,
    /// Executed chunks the policy had marked diverged: divergence seams.
    pub chunks_diverged: u32,
    /// Rejected chunks.
    pub chunks_rejected: u32,
    /// The measured delay and the supervisor's counters.
    #[serde(flatten)]
    pub counters: LoopCounters,
    /// Largest |v|/vmax over all DoF at the last tick (0 when the robot ends at rest).
    pub final_speed_ratio: f64,
    /// Limit checks on the commanded positions (strict).
    pub limits: LimitStats,
    /// Limit violations on the decoded CAN targets, allowing the quantisation bound.
    pub can_violations: u64,
    /// Largest |decoded CAN target − command|, in counts.
    pub can_quantisation_counts: f64,
    /// Seam jump (reference discontinuity at a switch between plans, before the limiter)
    /// over revolute joints, rad: mean.
    pub seam_jump_mean: f64,
    /// Seam jump, rad: max.
    pub seam_jump_max: f64,
    /// Switches measured.
    pub switches: u32,
    /// Largest peak |error| of the time-optimal rejoin (Ruckig at the joint's limits) from
    /// the error state at a switch or at joining a plan from holding (output less the new
    /// reference, in position, velocity and acceleration) over revolute joints, rad: what a
    /// rejoin within the limits costs, for comparison with `tracking_max`.
    pub rejoin_peak_max: f64,
    /// RMS over revolute joints of (command − reference) while running, rad.
    pub tracking_rms: f64,
    /// Largest |command − reference| over revolute joints while running, rad.
    pub tracking_max: f64,
    /// Largest |command − modified reference| (reference plus the limiter's seam offsets)
    /// over revolute joints while running, rad: the follower's error, beyond the rejoins the
    /// limiter planned.
    pub follower_max: f64,
    /// Largest |v|/vmax of the reference itself (the plan's analytic velocity) while
    /// running: above 1 the reference asks for more than the joint can do, and the tracking
    /// error is the reference's fault.
    pub reference_v_ratio: f64,
    /// Largest |a|/amax of the reference itself (the plan's analytic acceleration) while
    /// running.
    pub reference_a_ratio: f64,
    /// RMS over revolute joints of (drive position − command), rad.
    pub following_rms: f64,
    /// Per-group RMS jerk.
    pub groups: Vec<GroupStats>,
    /// Frames put on all buses.
    pub can_frames: u64,
    /// Highest bus utilisation measured, fraction.
    pub bus_utilisation_max: f64,
    /// Final supervisor state.
    pub final_state: String,
    /// From the stop requested at the end of the run to rest, ms (`None`: not at rest
    /// within the limit).
    pub stop_ms: Option<f64>,
    /// Ticks in the running state.
    pub running_ticks: u64,
    /// Ticks.
    pub ticks: u64,
    /// The upstream link.
    pub link: LinkReport,
}

/// What happened on the upstream link.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct LinkReport {
    /// Datagrams on the simulated network.
    pub network: NetStats,
    /// Datagrams the controller's link refused, any reason.
    pub controller_dropped: u64,
    /// Of those, per reason (only reasons that occurred).
    pub controller_dropped_by_reason: Vec<(String, u64)>,
    /// Fragmented messages the controller dropped incomplete (a fragment was lost).
    pub incomplete: u64,
    /// Rejects the controller sent.
    pub rejects_sent: u32,
    /// Status messages the controller sent.
    pub statuses_sent: u32,
    /// Sessions the controller opened (one unless the link broke for longer than the
    /// policy's session timeout).
    pub sessions: u32,
    /// Controller messages not sent before the first session opened (requests, Status,
    /// Telemetry).
    pub no_session: u32,
    /// The policy host.
    pub host: HostStats,
    /// Error of the host's estimate of the controller's clock at the end, µs.
    pub clock_error_us: Option<i64>,
}

/// The result of a run.
#[derive(Debug)]
pub struct SimOutcome {
    /// The summary.
    pub report: SimReport,
    /// The candump log, if asked for.
    pub can_log: Option<String>,
    /// The recorded session, if asked for.
    pub recording: Option<Session>,
}

/// The output state `out` less the reference's `r`, the reference's velocity and
/// acceleration clamped into the limits (as the limiter rejoins a reference faster than the
/// limits: as if it moved at them).
fn rejoin_error(out: State, r: State, lim: &JointLimits) -> State {
    State {
        p: out.p - r.p,
        v: out.v - r.v.clamp(-lim.vmax, lim.vmax),
        a: out.a - r.a.clamp(-lim.amax, lim.amax),
    }
}

/// The peak error of time-optimal rejoins: per switch and joint, Ruckig plans the error
/// state to zero at the joint's limits and the plan's position extremum is kept.
struct RejoinBound {
    otg: Ruckig<1, ThrowErrorHandler>,
    input: InputParameter<1>,
    traj: Trajectory<1>,
    max: f64,
}

impl RejoinBound {
    fn new(dt: f64) -> Self {
        RejoinBound {
            otg: Ruckig::new(None, dt),
            input: InputParameter::new(None),
            traj: Trajectory::new(None),
            max: 0.0,
        }
    }

    fn add(&mut self, e: State, lim: &JointLimits) {
        let i = &mut self.input;
        i.current_position[0] = e.p;
        i.current_velocity[0] = e.v;
        i.current_acceleration[0] = e.a;
        i.target_position[0] = 0.0;
        i.target_velocity[0] = 0.0;
        i.target_acceleration[0] = 0.0;
        i.max_velocity[0] = lim.vmax;
        i.max_acceleration[0] = lim.amax;
        i.max_jerk[0] = lim.jmax;
        let peak = match self.otg.calculate(&self.input, &mut self.traj) {
            Ok(_) => {
                let b = self.traj.get_position_extrema()[0];
                b.max.abs().max(b.min.abs())
            }
            // No plan (a state Ruckig cannot start from): count the jump itself.
            Err(_) => e.p.abs(),
        };
        self.max = self.max.max(peak);
    }
}

/// Datagrams the node sends during one call, held in memory reserved up front so that
/// the call allocates nothing, and handed to the network after it.
struct Outbox {
    bytes: Vec<u8>,
    ends: Vec<(usize, Instant)>,
}

impl Outbox {
    fn new() -> Self {
        // A call sends at most one message of four fragments, a Status and a Telemetry:
        // 16 datagrams leave room to spare (the allocation-counting test would see a
        // reallocation).
        Outbox {
            bytes: Vec::with_capacity(16 * seam_link_protocol::MAX_DATAGRAM),
            ends: Vec::with_capacity(16),
        }
    }

    fn push(&mut self, t: Instant, d: &[u8]) {
        self.bytes.extend_from_slice(d);
        self.ends.push((self.bytes.len(), t));
    }

    fn drain(&mut self, mut to: impl FnMut(Instant, &[u8])) {
        let mut start = 0;
        for (end, t) in self.ends.drain(..) {
            if let Some(d) = self.bytes.get(start..end) {
                to(t, d);
            }
            start = end;
        }
        self.bytes.clear();
    }
}

/// The longest a run goes on after its end to come to rest.
const STOP_LIMIT: Duration = Duration::from_secs(5);

/// What the loop looks like after one servo tick, for observers (task evaluation, plots).
#[derive(Clone, Copy, Debug)]
pub struct TickView<'a> {
    /// Virtual time of the tick (controller clock).
    pub t: Instant,
    /// The drives' true positions, joint units, one per DoF (after the previous tick's
    /// commands took effect on the plant).
    pub actual: &'a [f64],
    /// The commanded positions (limiter output), joint units.
    pub command: &'a [f64],
    /// The reference before the limiter, joint units.
    pub reference: &'a [f64],
    /// The supervisor state after the tick.
    pub state: SafetyState,
    /// The controller after the tick (drives, counters).
    pub controller: &'a Controller,
}

/// Runs one closed loop.
pub fn run(config: &RobotConfig, opts: &SimOptions, source: &mut dyn ChunkSource) -> SimOutcome {
    run_observed(config, opts, source, &mut |_| {})
}

/// The file of `method`'s run for a `base` path named once for several methods: the method
/// name inserted before the extension (`base` itself for a single method).
#[must_use]
pub fn method_path(base: &Path, method: Method, many: bool) -> PathBuf {
    if !many {
        return base.to_path_buf();
    }
    let stem = base.file_stem().and_then(|s| s.to_str()).unwrap_or("seam");
    let ext = base.extension().and_then(|s| s.to_str()).unwrap_or("log");
    base.with_file_name(format!("{stem}.{}.{ext}", method.as_str()))
}

/// `seam sim`: [`run`] for each of `methods` with `opts` (its method replaced) and a fresh
/// source of `kind` seeded with `opts.seed`; each run's candump log written to `can_log` and
/// its session to `record` (see [`method_path`]).
///
/// # Errors
/// A source that cannot be built, a file that cannot be written.
pub fn run_methods(
    config: &RobotConfig,
    methods: &[Method],
    opts: &SimOptions,
    kind: crate::source::SourceKind,
    can_log: Option<&Path>,
    record: Option<&Path>,
) -> Result<Vec<SimReport>, String> {
    let many = methods.len() > 1;
    let mut reports = Vec::new();
    for m in methods {
        let mut opts = opts.clone();
        opts.method = *m;
        opts.can_log = can_log.is_some();
        opts.record = record.is_some();
        let mut source = kind.build(config, opts.seed)?;
        let out = run(config, &opts, source.as_mut());
        if let (Some(base), Some(text)) = (can_log, &out.can_log) {
            let p = method_path(base, *m, many);
            std::fs::write(&p, text).map_err(|e| format!("{}: {e}", p.display()))?;
        }
        if let (Some(base), Some(session)) = (record, &out.recording) {
            record::write_file(session, &method_path(base, *m, many))?;
        }
        reports.push(out.report);
    }
    Ok(reports)
}

/// The [`NodeIo`] of the virtual-time world: sim-bus's CAN buses and drives, the simulated
/// network to the policy host, the e-stop window of [`SimOptions`]; its hooks measure the
/// seam of every chunk switched in and bracket the controller's calls for
/// [`SimOptions::control_scope`].
struct SimIo<'a> {
    ports: Vec<SimPort>,
    net: Network,
    outbox: Outbox,
    /// Frames the tick emitted, handed to the buses after it (memory reserved up front).
    tx: Vec<(u8, CanFrame)>,
    estop: Option<(f64, f64)>,
    start: Instant,
    scope: Option<fn(Call, bool)>,
    /// The tick being run.
    now: Instant,
    seams: Seams<'a>,
}

/// The seam measurement at every chunk switched in while running.
struct Seams<'a> {
    joints: &'a [(u8, JointConfig)],
    revolute: &'a [bool],
    running: bool,
    before: [f64; MAX_DOF],
    after: [f64; MAX_DOF],
    ref_after: [State; MAX_DOF],
    /// The commanded state (p, v, a) of the last tick, by finite differences.
    out_state: Vec<State>,
    rejoin: RejoinBound,
    jump_sum: f64,
    jump_max: f64,
    switches: u32,
}

impl NodeIo for SimIo<'_> {
    fn receive_frame(&mut self, _now: Instant) -> Option<(u8, Instant, CanFrame)> {
        self.ports.iter().enumerate().find_map(|(bus, port)| {
            port.receive()
                .map(|(t, f)| (u8::try_from(bus).unwrap_or(u8::MAX), t, f))
        })
    }

    fn transmit_frame(&mut self, _now: Instant, bus: u8, frame: &CanFrame) {
        // Capacity is reserved up front: pushing here does not allocate.
        if self.tx.len() < self.tx.capacity() {
            self.tx.push((bus, *frame));
        }
    }

    fn receive_datagram(&mut self, now: Instant, buf: &mut [u8]) -> Option<(Instant, usize)> {
        // The replies to the previous datagram go out first, at its arrival time.
        let net = &mut self.net;
        self.outbox.drain(|t, d| net.send(Toward::Policy, t, d));
        let (t, d) = self.net.receive(Toward::Controller, now)?;
        let n = d.len().min(buf.len());
        buf[..n].copy_from_slice(&d[..n]);
        Some((t, n))
    }

    fn send_datagram(&mut self, t: Instant, _to: To, datagram: &[u8]) {
        // One policy host: the peer and every source are the same.
        self.outbox.push(t, datagram);
    }

    fn estop(&mut self, now: Instant) -> bool {
        self.estop.is_some_and(|(a, b)| {
            let t = (now - self.start).as_secs_f64();
            t >= a && t < b
        })
    }

    fn before_datagram(&mut self, ctl: &Controller) {
        let s = &mut self.seams;
        s.running = ctl.state() == SafetyState::Running;
        let _ = ctl
            .scheduler()
            .reference(self.now, ctl.command(), &mut s.before);
    }

    fn after_datagram(
        &mut self,
        ctl: &Controller,
        _t: Instant,
        _datagram: &[u8],
        result: &Result<Event, Dropped>,
    ) {
        let s = &mut self.seams;
        if !(matches!(result, Ok(Event::Chunk(_))) && s.running) {
            return;
        }
        let hold = ctl.command();
        let _ = ctl.scheduler().reference(self.now, hold, &mut s.after);
        let _ = ctl
            .scheduler()
            .reference_state(self.now, hold, &mut s.ref_after);
        let mut jump = 0.0f64;
        for d in (0..s.joints.len()).filter(|d| s.revolute[*d]) {
            let lim = &s.joints[d].1.limits;
            s.rejoin
                .add(rejoin_error(s.out_state[d], s.ref_after[d], lim), lim);
            jump = jump.max((s.after[d] - s.before[d]).abs());
        }
        s.jump_sum += jump;
        s.jump_max = s.jump_max.max(jump);
        s.switches += 1;
    }

    fn enter(&mut self, call: Call) {
        if let Some(f) = self.scope {
            f(call, true);
        }
    }

    fn leave(&mut self, call: Call) {
        if let Some(f) = self.scope {
            f(call, false);
        }
    }
}

/// The true position of the simulated drive or motor `h`.
fn true_position(world: &SimWorld, h: NodeHandle) -> Option<f64> {
    true_state(world, h).map(|(p, _)| p)
}

/// Injects `fault` into the drive or motor `h`. An MIT motor has no heartbeat, EMCY or
/// reboot: a heartbeat stop or a silent node is a motor that stops replying, an
/// over-temperature its MOSFET over-temperature error, an encoder loss an over-current (the
/// drive loses commutation), a reboot a motor that comes back disabled.
fn inject(world: &mut SimWorld, h: NodeHandle, now: Instant, fault: InjectedFault) {
    if let Some(d) = world.node_mut::<Cia402Drive>(h) {
        d.inject(now, fault);
    } else if let Some(m) = world.node_mut::<MitDrive>(h) {
        let mit = match fault {
            InjectedFault::HeartbeatStop | InjectedFault::Silent => MitFault::Silent,
            InjectedFault::OverTemperature => MitFault::Error(DamiaoState::MosOverTemperature),
            InjectedFault::EncoderLoss => MitFault::Error(DamiaoState::OverCurrent),
            InjectedFault::Reboot => MitFault::Reboot,
        };
        m.inject(now, mit);
    }
}

/// Runs one closed loop, calling `observer` once per servo period, after the node's poll.
pub fn run_observed(
    config: &RobotConfig,
    opts: &SimOptions,
    source: &mut dyn ChunkSource,
    observer: &mut dyn FnMut(&TickView<'_>),
) -> SimOutcome {
    let dt_us = config.servo_period_us();
    let dt = dt_us as f64 * 1e-6;
    let start = Instant::from_millis(1_000);
    let mut world = SimWorld::new(opts.seed);
    if opts.can_log {
        world.enable_log();
    }
    let buses: Vec<BusId> = add_buses(&mut world, config);
    let ports: Vec<SimPort> = buses.iter().map(|b| world.port(*b)).collect();
    let joints: Vec<(u8, JointConfig)> = config.joints().map(|j| (j.group.bus, *j.joint)).collect();
    let handles: Vec<NodeHandle> = joints
        .iter()
        .enumerate()
        .map(|(dof, (bus, j))| {
            attach_drive(&mut world, buses[usize::from(*bus)], j, |cfg| {
                if let Some(setup) = opts.drive_setup {
                    setup(dof, cfg);
                }
            })
        })
        .collect();
    let fail = |why: String| {
        // validate() already ran in the caller; report an empty run rather than panic.
        let mut report = empty_report(config, opts);
        report.final_state = format!("init error: {why}");
        SimOutcome {
            report,
            can_log: None,
            recording: None,
        }
    };
    // The link: one key per run; each side's entropy (handshake nonces, the first request
    // id) seeded from the run's seed, so the run stays a function of it.
    let key = sim_key(opts.seed);
    let entropy = |side: u64| ChaCha20Rng::seed_from_u64(opts.seed ^ side);
    let mut node_entropy = Taped::new(entropy(0x0063_746c));
    let mut node = match Node::new(
        *config,
        opts.method,
        key.clone(),
        UplinkConfig::default(),
        start,
        &mut node_entropy,
    ) {
        Ok(n) => n,
        Err(e) => return fail(e.to_string()),
    };
    let mut recording = opts.record.then(|| Session {
        description: Some(Description {
            entropy: node_entropy.bytes,
            ..Description::new(
                config,
                opts.method,
                start,
                format!("sim:{}", opts.seed),
                "seam sim",
            )
        }),
        ..Session::default()
    });
    let mut host = match PolicyHost::new(config, key, &opts.net, start, &mut entropy(0x0070_6f6c)) {
        Ok(h) => h,
        Err(e) => return fail(e),
    };
    let mut net = Network::new(opts.net, opts.seed);
    if let Some((a, b)) = opts.link_down {
        let at = |x: f64| start + Duration::from_micros((x * 1e6) as i64);
        net.set_down(at(a), at(b));
    }
    let dof = config.dof();
    let revolute: Vec<bool> = joints.iter().map(|(_, j)| j.unit == Unit::Rad).collect();
    let node_to_dof =
        |bus: u8, node: u8| joints.iter().position(|(b, j)| *b == bus && j.node == node);
    let group_of: Vec<usize> = config
        .groups()
        .iter()
        .enumerate()
        .flat_map(|(g, grp)| std::iter::repeat_n(g, grp.dof()))
        .collect();

    let mut io = SimIo {
        ports,
        net,
        outbox: Outbox::new(),
        tx: Vec::with_capacity(4 * MAX_DOF + 16),
        estop: opts.estop,
        start,
        scope: opts.control_scope,
        now: start,
        seams: Seams {
            joints: &joints,
            revolute: &revolute,
            running: false,
            before: [0.0; MAX_DOF],
            after: [0.0; MAX_DOF],
            ref_after: [State::default(); MAX_DOF],
            out_state: vec![State::default(); dof],
            rejoin: RejoinBound::new(dt),
            jump_sum: 0.0,
            jump_max: 0.0,
            switches: 0,
        },
    };
    let mut diffs = vec![Differences::new(); dof];
    let mut can_diffs = vec![Differences::new(); dof];
    let mut can_pos = vec![f64::NAN; dof];
    // Whether this tick carried a target for the DoF: a tick without one (a drive not
    // commanded, e.g. rebooted) ends the sequence its limits are checked on.
    let mut can_sent = vec![false; dof];
    let mut limits = Tally::default();
    let mut can_violations = 0u64;
    let mut quant_max = 0.0f64;
    let mut jerk_sq = vec![0.0f64; config.groups().len()];
    let mut jerk_n = vec![0u64; config.groups().len()];
    let (mut track_sq, mut track_n, mut follow_sq, mut follow_n) = (0.0, 0u64, 0.0, 0u64);
    let (mut track_max, mut follow_max) = (0.0f64, 0.0f64);
    let (mut ref_v_ratio, mut ref_a_ratio) = (0.0f64, 0.0f64);
    let mut modified = vec![0.0; dof];
    let (mut running_ticks, mut ticks, mut can_frames) = (0u64, 0u64, 0u64);
    let mut util_max = 0.0f64;
    let end = start + Duration::from_micros((opts.seconds * 1e6) as i64);
    let mut now = start;
    let mut fault_done = false;
    let mut last_speed = 0.0f64;
    let mut held = [0.0f64; MAX_DOF];
    let mut actual = vec![0.0f64; dof];
    // At `end` the run is asked to stop, as the daemon is at the end of `--duration`: the
    // targets come to rest under the jerk limiter, then the run ends (at most STOP_LIMIT
    // later).
    let mut stop_requested_at: Option<Instant> = None;
    let mut rest_at: Option<Instant> = None;
    let mut faults = opts.faults.clone();
    faults.sort_by(|a, b| a.at.total_cmp(&b.at));
    let mut faults = faults.into_iter().peekable();
    let mut bus_faults = vec![FaultConfig::NONE; buses.len()];
    let forever = Instant::from_micros(u64::MAX / 2);
    loop {
        while let Some(f) = faults.next_if(|f| (now - start).as_secs_f64() >= f.at) {
            match f.kind {
                FaultKind::BusOff { bus } => {
                    if let Some(p) = io.ports.get(bus) {
                        world.bus_off_port(p, now, forever);
                    }
                }
                FaultKind::FrameLoss { bus, p } | FaultKind::FrameCorrupt { bus, p } => {
                    if let (Some(c), Some(b)) = (bus_faults.get_mut(bus), buses.get(bus)) {
                        if matches!(f.kind, FaultKind::FrameLoss { .. }) {
                            c.drop_probability = p;
                        } else {
                            c.corrupt_probability = p;
                        }
                        world.set_faults(*b, *c);
                    }
                }
                FaultKind::Babble { bus } => {
                    if let (Some(b), Some(frame)) =
                        (buses.get(bus), CanFrame::new_standard(0x001, &[0xFF; 8]))
                    {
                        world.add_babbler(*b, frame, now, forever);
                    }
                }
                FaultKind::HeartbeatStop { joint } => {
                    if let Some(h) = handles.get(joint) {
                        inject(&mut world, *h, now, InjectedFault::HeartbeatStop);
                    }
                }
                FaultKind::DriveFault { joint, fault } => {
                    if let Some(h) = handles.get(joint) {
                        inject(&mut world, *h, now, fault);
                    }
                }
                FaultKind::EStop => io.estop = Some((f.at, f64::INFINITY)),
                FaultKind::PolicyCrash => host.crash(),
                FaultKind::Reset => {
                    let t = (now - start).as_secs_f64();
                    let estop = io.estop.is_some_and(|(a, b)| t >= a && t < b);
                    let done = node.reset_faults(now, estop);
                    if let Some(session) = recording.as_mut() {
                        session.operator(StepKind::ResetFaults { estop }, now, done);
                    }
                }
                FaultKind::LinkDown { seconds } => {
                    io.net
                        .set_down(now, now + Duration::from_micros((seconds * 1e6) as i64));
                }
                FaultKind::ClockStep { ms } => host.step_clock(ms),
            }
        }
        if now >= end {
            let t0 = *stop_requested_at.get_or_insert_with(|| {
                let done = node.request_stop(now);
                if let Some(session) = recording.as_mut() {
                    session.operator(StepKind::RequestStop, now, done);
                }
                now
            });
            let resting = !matches!(
                node.state(),
                SafetyState::Running | SafetyState::Stopping(_)
            ) && last_speed == 0.0;
            if resting {
                rest_at = Some(now);
                break;
            }
            if now - t0 >= STOP_LIMIT {
                break;
            }
        }
        world.run_until(now);
        if let Some((t, d, fault)) = opts.drive_fault {
            if !fault_done && (now - start).as_secs_f64() >= t {
                fault_done = true;
                if let Some(h) = handles.get(d) {
                    inject(&mut world, *h, now, fault);
                }
            }
        }
        let was_running = node.state() == SafetyState::Running;
        for (p, c) in held.iter_mut().zip(node.controller().command()) {
            *p = *c;
        }
        io.now = now;
        io.tx.clear();
        let state = match recording.as_mut() {
            Some(session) => {
                let mut step = Step::new(StepKind::Poll, now);
                let state = node
                    .poll(now, &mut Recording::new(&mut io, &mut step))
                    .state;
                record::tick_note(node.controller(), &mut step);
                session.steps.push(step);
                state
            }
            None => node.poll(now, &mut io).state,
        };
        let net = &mut io.net;
        io.outbox.drain(|t, d| net.send(Toward::Policy, t, d));
        can_sent.fill(false);
        for (bus, f) in io.tx.iter().copied() {
            can_frames += 1;
            // RPDO1 by the joint's own layout: its target position.
            let rpdo = f
                .standard_id()
                .filter(|id| (0x201..=0x27F).contains(id))
                .and_then(|id| node_to_dof(bus, (id - 0x200) as u8));
            if let Some(d) = rpdo {
                let j = &joints[d].1;
                if let Some(counts) = j.pdo.rpdo1.read_signed(f.data(), object::TARGET_POSITION) {
                    can_pos[d] = f64::from(counts) / j.counts_per_unit;
                    can_sent[d] = true;
                }
            }
            // An MIT command (not a special frame) to a motor's command id: its position,
            // a target only with a stiffness (the e-stop's damping, kp = 0, holds none).
            let mit = f
                .standard_id()
                .and_then(|id| u8::try_from(id).ok())
                .and_then(|id| node_to_dof(bus, id))
                .and_then(|d| joints[d].1.mit().map(|m| (d, m.model.ranges())));
            if let Some((d, r)) = mit {
                if DamiaoCommand::of(f.data()).is_none() {
                    if let Some(c) = MitCommand::unpack(f.data(), &r).ok().filter(|c| c.kp > 0.0) {
                        can_pos[d] = f64::from(c.p);
                        can_sent[d] = true;
                    }
                }
            }
            if let Some(port) = io.ports.get(usize::from(bus)) {
                let _ = port.send(f);
            }
        }
        ticks += 1;
        if state == SafetyState::Running {
            running_ticks += 1;
        }
        let ctl = node.controller();
        let cmd = ctl.command();
        let reference = ctl.reference();
        ctl.modified_reference(&mut modified);
        let seams = &mut io.seams;
        if state == SafetyState::Running && !was_running {
            // Joining a plan from holding (the first chunk, or a chunk after an underrun or
            // a stop) is rejoined like a seam, from the held position.
            for d in (0..dof).filter(|d| revolute[*d]) {
                if let Some(r) = ctl.reference_state().get(d) {
                    let lim = &joints[d].1.limits;
                    seams
                        .rejoin
                        .add(rejoin_error(State::rest(held[d]), *r, lim), lim);
                }
            }
        }
        if state == SafetyState::Enabling {
            // Targets follow the drives' feedback until they are enabled; the limiter takes
            // over from their positions, so measurement starts there.
            for d in diffs.iter_mut().chain(can_diffs.iter_mut()) {
                d.restart();
            }
        }
        let mut follows = [false; MAX_DOF];
        for (f, a) in follows.iter_mut().zip(ctl.drives()) {
            *f = a.is_enabled();
        }
        if state != SafetyState::Enabling {
            // The largest speed ratio commanded this tick to a drive that follows.
            last_speed = 0.0;
        }
        for d in 0..dof {
            let j = &joints[d].1;
            let lim = &j.limits;
            seams.out_state[d] = State::rest(cmd[d]);
            if state == SafetyState::Enabling {
                continue;
            }
            if !follows[d] {
                // A drive in fault (or quick-stopped) does not follow its targets: they are
                // no motion, and its series starts again when it follows.
                diffs[d].restart();
                continue;
            }
            if let Some(dd) = diffs[d].push(cmd[d], dt) {
                seams.out_state[d] = State {
                    p: cmd[d],
                    v: dd.v,
                    a: dd.a,
                };
                let rv = limits.record(lim, cmd[d], dd).v;
                last_speed = last_speed.max(rv);
                let jerk = dd.j;
                jerk_sq[group_of[d]] += jerk * jerk;
                jerk_n[group_of[d]] += 1;
            }
            if !can_sent[d] {
                can_diffs[d].restart();
            } else if can_pos[d].is_finite() {
                let q = j.mit().map_or(1.0 / j.counts_per_unit, |m| {
                    m.model.ranges().position_step()
                });
                quant_max = quant_max.max((can_pos[d] - cmd[d]).abs() / q);
                if let Some(dd) = can_diffs[d].push(can_pos[d], dt) {
                    if dd.exceeds(lim, Derivatives::quantisation(q, dt)) {
                        can_violations += 1;
                    }
                }
            }
            if state == SafetyState::Running {
                if let Some(r) = ctl.reference_state().get(d) {
                    ref_v_ratio = ref_v_ratio.max(r.v.abs() / lim.vmax);
                    ref_a_ratio = ref_a_ratio.max(r.a.abs() / lim.amax);
                }
            }
            if revolute[d] {
                if state == SafetyState::Running {
                    track_sq += (cmd[d] - reference[d]).powi(2);
                    track_n += 1;
                    track_max = track_max.max((cmd[d] - reference[d]).abs());
                    follow_max = follow_max.max((cmd[d] - modified[d]).abs());
                }
                if let Some(p) = true_position(&world, handles[d]) {
                    follow_sq += (p - cmd[d]).powi(2);
                    follow_n += 1;
                }
            }
        }
        for (a, h) in actual.iter_mut().zip(&handles) {
            if let Some(p) = true_position(&world, *h) {
                *a = p;
            }
        }
        observer(&TickView {
            t: now,
            actual: &actual,
            command: cmd,
            reference,
            state,
            controller: ctl,
        });
        host.advance(now, &mut io.net, source);
        now += Duration::from_micros(dt_us as i64);
    }
    world.run_until(now);
    for b in &buses {
        util_max = util_max.max(world.stats(*b).utilisation());
    }
    let ctl = node.controller();
    let sc = ctl.scheduler().counters();
    let uplink = node.uplink();
    let seams = &io.seams;
    let rms = |sq: f64, n: u64| if n == 0 { 0.0 } else { (sq / n as f64).sqrt() };
    let report = SimReport {
        method: opts.method.as_str().into(),
        seconds: opts.seconds,
        seed: opts.seed,
        requests: sc.requests,
        chunks_received: sc.received + uplink.counters().chunks_invalid,
        chunks_executed: sc.executed,
        chunks_stale: sc.stale,
        chunks_skipped: sc.skipped,
        chunks_diverged: sc.diverged,
        chunks_rejected: sc.rejected + uplink.counters().chunks_invalid,
        counters: LoopCounters::of(ctl),
        final_speed_ratio: last_speed,
        limits: limits.into(),
        can_violations,
        can_quantisation_counts: quant_max,
        seam_jump_mean: if seams.switches == 0 {
            0.0
        } else {
            seams.jump_sum / f64::from(seams.switches)
        },
        seam_jump_max: seams.jump_max,
        switches: seams.switches,
        rejoin_peak_max: seams.rejoin.max,
        tracking_rms: rms(track_sq, track_n),
        tracking_max: track_max,
        follower_max: follow_max,
        reference_v_ratio: ref_v_ratio,
        reference_a_ratio: ref_a_ratio,
        following_rms: rms(follow_sq, follow_n),
        groups: config
            .groups()
            .iter()
            .enumerate()
            .map(|(g, grp)| GroupStats {
                name: grp.name.to_string(),
                unit: grp
                    .joints()
                    .first()
                    .map(|j| j.unit.symbol())
                    .unwrap_or("")
                    .into(),
                rms_jerk: rms(jerk_sq[g], jerk_n[g]),
            })
            .collect(),
        can_frames,
        bus_utilisation_max: util_max,
        final_state: ctl.state().to_string(),
        stop_ms: rest_at
            .zip(stop_requested_at)
            .map(|(r, t)| (r - t).as_secs_f64() * 1e3),
        running_ticks,
        ticks,
        link: link_report(uplink, &host, &io.net, now),
    };
    SimOutcome {
        report,
        can_log: opts.can_log.then(|| world.log_text()),
        recording,
    }
}

fn link_report(uplink: &Uplink, host: &PolicyHost, net: &Network, end: Instant) -> LinkReport {
    let lc = uplink.link_counters();
    let by_reason = seam_link_protocol::RejectReason::ALL
        .iter()
        .zip(lc.by_reason())
        .map(|(r, n)| (r.as_str().to_string(), n))
        .filter(|(_, n)| *n > 0)
        .collect();
    LinkReport {
        network: net.stats(),
        controller_dropped: lc.total_dropped(),
        controller_dropped_by_reason: by_reason,
        incomplete: lc.incomplete_dropped,
        rejects_sent: uplink.counters().rejects_sent,
        statuses_sent: uplink.counters().statuses_sent,
        sessions: uplink.counters().sessions,
        no_session: uplink.counters().no_session,
        host: host.stats(),
        clock_error_us: host.clock_error_us(end),
    }
}

fn empty_report(config: &RobotConfig, opts: &SimOptions) -> SimReport {
    SimReport {
        method: opts.method.as_str().into(),
        seconds: opts.seconds,
        seed: opts.seed,
        requests: 0,
        chunks_received: 0,
        chunks_executed: 0,
        chunks_stale: 0,
        chunks_skipped: 0,
        chunks_diverged: 0,
        chunks_rejected: 0,
        counters: LoopCounters::default(),
        final_speed_ratio: 0.0,
        limits: LimitStats::default(),
        can_violations: 0,
        can_quantisation_counts: 0.0,
        seam_jump_mean: 0.0,
        seam_jump_max: 0.0,
        rejoin_peak_max: 0.0,
        switches: 0,
        tracking_rms: 0.0,
        tracking_max: 0.0,
        follower_max: 0.0,
        reference_v_ratio: 0.0,
        reference_a_ratio: 0.0,
        following_rms: 0.0,
        groups: config
            .groups()
            .iter()
            .map(|g| GroupStats {
                name: g.name.to_string(),
                unit: String::new(),
                rms_jerk: 0.0,
            })
            .collect(),
        can_frames: 0,
        bus_utilisation_max: 0.0,
        final_state: String::new(),
        stop_ms: None,
        running_ticks: 0,
        ticks: 0,
        link: LinkReport::default(),
    }
}
