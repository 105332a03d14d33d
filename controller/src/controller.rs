//! The servo tick: everything the controller does every δ.
//!
//! ```text
//! chunks ──► Scheduler (ring, weights, alignment) ──► reference(t)
//!                                                        │
//! CAN rx ──► Actuator × DoF ──► Supervisor ──► Limiter per group ──► RPDO1 + SYNC ──► CAN tx
//!            (CiA 402 master                                        or MIT command
//!             or MIT master)
//! ```
//!
//! [`Controller::tick`] takes the time and the inputs and emits CAN frames through a
//! callback; it allocates nothing and never panics. All memory is taken in
//! [`Controller::new`] (the jerk limiters' buffers).
//!
//! Two ways to stop: [`Controller::request_stop`], the orderly stop an operator asks for
//! (targets come to rest under the jerk limiter, the drives stay enabled and hold, the state
//! ends in `Holding(Requested)`, chunks are refused until [`Controller::resume`]), and the
//! e-stop input of [`TickInput`] (a latched fault; every drive in its own quick stop).

use crate::config::DriveKind;
use crate::config::{ConfigError, RobotConfig, MAX_DOF, MAX_GROUPS, MAX_GROUP_DOF};
use crate::drives::{DriveCounters, DriveFault, DriveMaster, MasterSettings, Stage};
use crate::mit::{MitMaster, MitTarget};
use crate::safety::{FaultReason, Observations, SafetyState, Supervisor};
use crate::schedule::{
    Accepted, ChunkError, Method, PlanStatus, RequestView, Scheduler, ValidChunk,
};
use core::fmt;
use heapless::Vec;
use seam_can_protocol::{Heartbeat, JointScale, Nmt, NmtState, NodeId, SyncFrame};
use seam_hal::{CanFrame, Duration, Instant};
use seam_limiter::{LimiterError, LimiterStats, Lookahead, Mode, SizedLimiter, State, Usage};

/// Why a controller could not be made.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
pub enum InitError {
    /// The configuration is invalid.
    #[error("invalid configuration: {0}")]
    Config(ConfigError),
    /// A jerk limiter refused its limits.
    #[error("jerk limiter: {0}")]
    Limiter(LimiterError),
}

impl From<ConfigError> for InitError {
    fn from(e: ConfigError) -> Self {
        InitError::Config(e)
    }
}

/// Inputs sampled once per tick.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TickInput {
    /// The e-stop input is asserted.
    pub estop: bool,
    /// No session is open upstream: no request is made this tick (it could not be sent,
    /// and a lost request costs `sync` its give-up time). The scheduler asks as soon as one
    /// is open.
    pub upstream_closed: bool,
}

/// Counters of the CAN side.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CanCounters {
    /// Frames received and routed to a drive.
    pub rx: u32,
    /// Frames received that no configured drive sent (unknown bus, id, or extended frame).
    pub unrouted: u32,
    /// Frames emitted.
    pub tx: u32,
    /// Ticks.
    pub ticks: u64,
}

const _: () = assert!(MAX_GROUP_DOF <= seam_limiter::sized::MAX_SIZED_DOF);

struct Group {
    /// Sized to the group: a gripper's limiter holds one DoF's Ruckig buffers, not eight.
    limiter: SizedLimiter,
    first: usize,
    dof: usize,
}

/// One joint's drive as the controller drives it: a CiA 402 drive or an MIT motor.
#[derive(Clone, Debug)]
// The drives live in a fixed table with no allocator: an MIT entry takes a CiA 402 entry's
// room, by design.
#[allow(clippy::large_enum_variant)]
pub enum Actuator {
    /// A CiA 402 drive.
    Cia402(DriveMaster),
    /// An MIT-mode motor.
    Mit(MitMaster),
}

impl Actuator {
    /// The drive's id on its bus: the CANopen node id, or the MIT command id.
    #[must_use]
    pub fn id(&self) -> u16 {
        match self {
            Actuator::Cia402(d) => u16::from(d.node().get()),
            Actuator::Mit(m) => m.command_id(),
        }
    }

    /// Where the master is with the drive.
    #[must_use]
    pub fn stage(&self) -> Stage {
        match self {
            Actuator::Cia402(d) => d.stage(),
            Actuator::Mit(m) => m.stage(),
        }
    }

    /// The latched fault.
    #[must_use]
    pub fn fault(&self) -> Option<DriveFault> {
        match self {
            Actuator::Cia402(d) => d.fault(),
            Actuator::Mit(m) => m.fault(),
        }
    }

    /// The drive's position, once it reported one.
    #[must_use]
    pub fn position(&self) -> Option<f64> {
        match self {
            Actuator::Cia402(d) => d.position(),
            Actuator::Mit(m) => m.position(),
        }
    }

    /// The drive's velocity, once it reported one.
    #[must_use]
    pub fn velocity(&self) -> Option<f64> {
        match self {
            Actuator::Cia402(d) => d.velocity(),
            Actuator::Mit(m) => m.velocity(),
        }
    }

    /// Counters (for an MIT motor `tpdo1` counts its replies).
    #[must_use]
    pub fn counters(&self) -> &DriveCounters {
        match self {
            Actuator::Cia402(d) => d.counters(),
            Actuator::Mit(m) => m.counters(),
        }
    }

    /// `true` when the drive follows targets.
    #[must_use]
    pub fn is_enabled(&self) -> bool {
        match self {
            Actuator::Cia402(d) => d.is_enabled(),
            Actuator::Mit(m) => m.is_enabled(),
        }
    }

    /// `true` once a drive asked to switch off has.
    #[must_use]
    pub fn is_disabled(&self) -> bool {
        match self {
            Actuator::Cia402(d) => d.is_disabled(),
            Actuator::Mit(m) => m.is_disabled(),
        }
    }

    /// The CiA 402 master, for a CiA 402 drive.
    #[must_use]
    pub const fn cia402(&self) -> Option<&DriveMaster> {
        match self {
            Actuator::Cia402(d) => Some(d),
            Actuator::Mit(_) => None,
        }
    }

    /// The MIT master, for an MIT motor.
    #[must_use]
    pub const fn mit(&self) -> Option<&MitMaster> {
        match self {
            Actuator::Cia402(_) => None,
            Actuator::Mit(m) => Some(m),
        }
    }

    fn check(&mut self, now: Instant) {
        match self {
            Actuator::Cia402(d) => d.check(now),
            Actuator::Mit(m) => m.check(now),
        }
    }

    fn reset(&mut self, now: Instant) {
        match self {
            Actuator::Cia402(d) => d.reset(now),
            Actuator::Mit(m) => m.reset(now),
        }
    }

    fn disable(&mut self) {
        match self {
            Actuator::Cia402(d) => d.disable(),
            Actuator::Mit(m) => m.disable(),
        }
    }

    /// `true` if `frame` is this drive's: a CANopen frame of its node, or the MIT reply id.
    fn owns(&self, frame: &CanFrame) -> bool {
        let Some(id) = frame.standard_id() else {
            return false;
        };
        match self {
            Actuator::Cia402(d) => id & 0x7F != 0 && (id & 0x7F) as u8 == d.node().get(),
            Actuator::Mit(m) => id == m.reply_id(),
        }
    }

    fn on_frame(&mut self, now: Instant, frame: &CanFrame) {
        match self {
            Actuator::Cia402(d) => d.on_frame(now, frame),
            Actuator::Mit(m) => m.on_frame(now, frame),
        }
    }
}

struct Drive {
    actuator: Actuator,
    bus: u8,
}

/// The controller.
pub struct Controller {
    config: RobotConfig,
    scheduler: Scheduler,
    groups: Vec<Group, MAX_GROUPS>,
    drives: Vec<Drive, MAX_DOF>,
    supervisor: Supervisor,
    reference: [f64; MAX_DOF],
    /// The reference's state at the last running tick, and what it was sampled from (chunks
    /// executed, plan status): a change of either is a seam.
    ref_state: [State; MAX_DOF],
    ref_source: Option<(u32, PlanStatus)>,
    command: [f64; MAX_DOF],
    /// Per DoF: the drive stayed enabled through the last fault reset and holds its target
    /// while the others are walked to enabled (cleared when they all are).
    kept: [bool; MAX_DOF],
    /// The commanded velocity of the last tick (the limiter's), for MIT motors.
    command_v: [f64; MAX_DOF],
    state_buf: [f32; MAX_DOF],
    /// Buses that carry CiA 402 drives: only they get SYNC and the master's heartbeat.
    canopen_bus: [bool; crate::config::MAX_BUSES],
    last_upstream: Instant,
    executed_seen: u32,
    /// The master's node id, and when its next heartbeat is due.
    master: NodeId,
    next_heartbeat: Instant,
    can: CanCounters,
}

impl fmt::Debug for Controller {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Controller")
            .field("method", &self.scheduler.method())
            .field("state", &self.supervisor.state())
            .field("can", &self.can)
            .finish_non_exhaustive()
    }
}

impl Controller {
    /// Validates `config` and builds a controller executing `method`, starting at `now`.
    /// This is the only place that allocates.
    pub fn new(config: RobotConfig, method: Method, now: Instant) -> Result<Self, InitError> {
        config.validate()?;
        let dt = 1.0 / f64::from(config.servo_hz);
        let mut groups = Vec::new();
        let mut drives = Vec::new();
        let mut first = 0;
        let master = NodeId::new(config.master_node).ok_or(ConfigError::BadMasterNode {
            node: config.master_node,
        })?;
        let settings = MasterSettings {
            servo_us: config.servo_period_us() as u32,
            heartbeat_timeout: Duration::from_millis(i64::from(config.heartbeat_timeout_ms)),
            drive_heartbeat_ms: u16::try_from(config.drive_heartbeat_ms)
                .map_err(|_| ConfigError::BadHeartbeat)?,
            master,
        };
        for g in config.groups() {
            let mut limits: Vec<seam_limiter::JointLimits, MAX_GROUP_DOF> = Vec::new();
            for j in g.joints() {
                let _ = limits.push(j.limits);
                let node = NodeId::new(j.node).ok_or(ConfigError::BadNode {
                    joint: j.name,
                    node: j.node,
                })?;
                let actuator = match &j.drive {
                    DriveKind::Cia402 => {
                        let scale = JointScale::new(j.counts_per_unit)
                            .map_err(|_| ConfigError::BadScale { joint: j.name })?;
                        Actuator::Cia402(DriveMaster::new(node, scale, j.pdo, &settings, now))
                    }
                    DriveKind::Mit(m) => {
                        let fd = config
                            .buses()
                            .get(usize::from(g.bus))
                            .is_some_and(|b| b.is_fd());
                        let timeout = Duration::from_millis(i64::from(config.reply_timeout_ms));
                        Actuator::Mit(MitMaster::new(j.node, m, fd, timeout, now).ok_or(
                            ConfigError::BadNode {
                                joint: j.name,
                                node: j.node,
                            },
                        )?)
                    }
                };
                drives
                    .push(Drive {
                        actuator,
                        bus: g.bus,
                    })
                    .map_err(|_| ConfigError::TooManyDof)?;
            }
            let limiter = SizedLimiter::new(&limits, dt).map_err(InitError::Limiter)?;
            groups
                .push(Group {
                    limiter,
                    first,
                    dof: g.dof(),
                })
                .map_err(|_| ConfigError::TooManyDof)?;
            first += g.dof();
        }
        let mut canopen_bus = [false; crate::config::MAX_BUSES];
        for (i, slot) in canopen_bus.iter_mut().enumerate() {
            *slot = !config.is_mit_bus(i);
        }
        Ok(Controller {
            scheduler: Scheduler::new(&config, method),
            config,
            groups,
            drives,
            supervisor: Supervisor::new(),
            reference: [0.0; MAX_DOF],
            ref_state: [State::default(); MAX_DOF],
            ref_source: None,
            command: [0.0; MAX_DOF],
            kept: [false; MAX_DOF],
            command_v: [0.0; MAX_DOF],
            state_buf: [0.0; MAX_DOF],
            canopen_bus,
            last_upstream: now,
            executed_seen: 0,
            master,
            next_heartbeat: now,
            can: CanCounters::default(),
        })
    }

    /// The configuration.
    #[must_use]
    pub const fn config(&self) -> &RobotConfig {
        &self.config
    }

    /// The scheduler (plan, counters, delay estimate).
    #[must_use]
    pub const fn scheduler(&self) -> &Scheduler {
        &self.scheduler
    }

    /// The supervisor's state.
    #[must_use]
    pub const fn state(&self) -> SafetyState {
        self.supervisor.state()
    }

    /// The supervisor (transition counters).
    #[must_use]
    pub const fn supervisor(&self) -> &Supervisor {
        &self.supervisor
    }

    /// CAN counters.
    #[must_use]
    pub const fn can_counters(&self) -> &CanCounters {
        &self.can
    }

    /// The masters of every drive, in DoF order.
    pub fn drives(&self) -> impl Iterator<Item = &Actuator> {
        self.drives.iter().map(|d| &d.actuator)
    }

    /// Asks the MIT motor of DoF `dof` to take its current position as zero. Refused
    /// (`false`) unless the motor is disabled ([`Controller::disable_drives`] first): the
    /// zero is written to the motor's flash and moves the frame every later target is in.
    pub fn request_set_zero(&mut self, dof: usize) -> bool {
        match self.drives.get_mut(dof).map(|d| &mut d.actuator) {
            Some(Actuator::Mit(m)) => m.request_set_zero(),
            _ => false,
        }
    }

    /// The positions commanded in the last tick (DoF values).
    #[must_use]
    pub fn command(&self) -> &[f64] {
        self.command.get(..self.drives.len()).unwrap_or(&[])
    }

    /// The reference (before the limiter) of the last tick.
    #[must_use]
    pub fn reference(&self) -> &[f64] {
        self.reference.get(..self.drives.len()).unwrap_or(&[])
    }

    /// The reference's continuous state (analytic velocity and acceleration of the plan's
    /// spline) at the last running tick, per DoF.
    pub fn reference_state(&self) -> &[State] {
        self.ref_state.get(..self.drives.len()).unwrap_or(&[])
    }

    /// The limiters' modified reference (reference plus seam offsets) per DoF into `out`.
    pub fn modified_reference(&self, out: &mut [f64]) {
        for g in &self.groups {
            if let Some(o) = out.get_mut(g.first..g.first + g.dof) {
                g.limiter.modified_reference_into(o);
            }
        }
    }

    /// Limiter mode of each group.
    pub fn limiter_modes(&self) -> impl Iterator<Item = Mode> + '_ {
        self.groups.iter().map(|g| g.limiter.mode())
    }

    /// The counters of each group's jerk limiter, in group order.
    pub fn limiter_stats(&self) -> impl Iterator<Item = LimiterStats> + '_ {
        self.groups.iter().map(|g| g.limiter.stats())
    }

    /// Numbers the requests from `id` on ([`Scheduler::set_next_request_id`]).
    pub fn set_next_request_id(&mut self, id: u32) {
        self.scheduler.set_next_request_id(id);
    }

    /// Takes a frame received on bus `bus`.
    pub fn on_can_frame(&mut self, now: Instant, bus: u8, frame: &CanFrame) {
        let drive = self
            .drives
            .iter_mut()
            .find(|d| d.bus == bus && d.actuator.owns(frame));
        match drive {
            Some(d) => {
                self.can.rx = self.can.rx.saturating_add(1);
                d.actuator.on_frame(now, frame);
            }
            None => self.can.unrouted = self.can.unrouted.saturating_add(1),
        }
    }

    /// Offers a chunk that arrived at `now`, checked once (by the link's receiver, or by
    /// [`crate::schedule::link_config`]'s `check_chunk` for the robot):
    /// [`Scheduler::on_chunk`].
    pub fn on_chunk(&mut self, now: Instant, chunk: &ValidChunk) -> Result<Accepted, ChunkError> {
        let r = self.scheduler.on_chunk(now, chunk);
        if r.is_ok() {
            self.last_upstream = now;
        }
        r
    }

    /// Notes any other authenticated message from upstream (keeps the link alive).
    pub fn on_upstream_alive(&mut self, now: Instant) {
        if now > self.last_upstream {
            self.last_upstream = now;
        }
    }

    /// Requests an orderly stop at `now`: the commanded targets come to rest under the jerk
    /// limiter (`Stopping(Requested)`, then `Holding(Requested)`), the drives stay enabled and
    /// hold position, and nothing latches. Every request in flight is given up and no new one
    /// is made, so a chunk that arrives from now on is refused by the scheduler (counted as
    /// rejected, an unknown request) until [`Controller::resume`]. A latched fault stays as it
    /// is. Returns `true` if the request is new.
    pub fn request_stop(&mut self, now: Instant) -> bool {
        if !self.supervisor.request_stop() {
            return false;
        }
        self.scheduler.reset(now);
        true
    }

    /// Switches every drive off in order (CiA 402 shutdown, then disable voltage), for the
    /// end of a run: only once the robot holds at rest (a requested or any other stop, or a
    /// latched fault), since a drive switched off no longer holds its axis. Returns `true` if
    /// the drives were asked to switch off.
    pub fn disable_drives(&mut self) -> bool {
        let at_rest = self
            .groups
            .iter()
            .all(|g| matches!(g.limiter.mode(), Mode::Holding));
        let holding = matches!(
            self.supervisor.state(),
            SafetyState::Holding(_) | SafetyState::Fault(_) | SafetyState::Enabling
        );
        if !(at_rest && holding) {
            return false;
        }
        for d in self.drives.iter_mut() {
            d.actuator.disable();
        }
        true
    }

    /// `true` once every drive asked to switch off reports switch-on disabled (or a fault).
    #[must_use]
    pub fn drives_disabled(&self) -> bool {
        self.drives.iter().all(|d| d.actuator.is_disabled())
    }

    /// `true` while a requested stop stands.
    #[must_use]
    pub const fn stop_requested(&self) -> bool {
        self.supervisor.stop_requested()
    }

    /// Clears a requested stop at `now`: requests start again, and the first chunk executed
    /// runs the robot. Returns `true` if a request stood.
    pub fn resume(&mut self, now: Instant) -> bool {
        if !self.supervisor.resume() {
            return false;
        }
        self.scheduler.reset(now);
        self.last_upstream = now;
        true
    }

    /// Clears latched faults (refused while the e-stop is asserted); the drives are walked
    /// to operation enabled again. A drive that stayed enabled under position control (a
    /// fault of another drive) is left as it is and holds its target through the reset;
    /// after an e-stop (every drive quick-stopped or damped) every drive is walked again.
    pub fn reset_faults(&mut self, now: Instant, estop: bool) -> bool {
        let damped = matches!(
            self.supervisor.state(),
            SafetyState::Fault(FaultReason::EStop)
        );
        if !self.supervisor.reset(estop) {
            return false;
        }
        for (d, kept) in self.drives.iter_mut().zip(self.kept.iter_mut()) {
            *kept = !damped && d.actuator.is_enabled();
            if !*kept {
                d.actuator.reset(now);
            }
        }
        self.scheduler.reset(now);
        self.last_upstream = now;
        true
    }

    /// The request prepared by the last tick, if one is due, with the robot state it goes
    /// with (actual positions where known, else commanded).
    pub fn take_request(&mut self) -> Option<(RequestView<'_>, &[f32])> {
        let n = self.drives.len();
        for (i, (slot, d)) in self
            .state_buf
            .iter_mut()
            .zip(self.drives.iter())
            .enumerate()
        {
            let cmd = self.command.get(i).copied().unwrap_or(0.0);
            *slot = d.actuator.position().unwrap_or(cmd) as f32;
        }
        let view = self.scheduler.take_request()?;
        Some((view, self.state_buf.get(..n).unwrap_or(&[])))
    }

    /// One servo tick at `now`: supervise, compute the targets, emit every bus's RPDO1s and
    /// SYNC through `tx(bus, frame)`.
    pub fn tick(&mut self, now: Instant, input: TickInput, tx: &mut dyn FnMut(u8, CanFrame)) {
        self.can.ticks = self.can.ticks.saturating_add(1);
        for d in self.drives.iter_mut() {
            d.actuator.check(now);
        }
        let obs = self.observe(now, input);
        let before = self.supervisor.state();
        let state = self.supervisor.update(&obs);
        if matches!(before, SafetyState::Enabling) && !matches!(state, SafetyState::Enabling) {
            self.start_holding();
        }
        if matches!(state, SafetyState::Fault(_)) && !matches!(before, SafetyState::Fault(_)) {
            self.scheduler.reset(now);
        }
        self.compute_targets(now, state);
        self.emit(now, state, tx);
        self.scheduler
            .poll(now, self.supervisor.may_request() && !input.upstream_closed);
    }

    fn observe(&mut self, now: Instant, input: TickInput) -> Observations {
        let executed = self.scheduler.counters().executed;
        let new_plan = executed != self.executed_seen;
        self.executed_seen = executed;
        let timeout = Duration::from_millis(i64::from(self.config.upstream_timeout_ms));
        let mut hold = [0.0f64; MAX_DOF];
        let status = self
            .scheduler
            .reference(now, self.command.get(..).unwrap_or(&[]), &mut hold);
        let drive_fault = self
            .drives
            .iter()
            .enumerate()
            .find_map(|(i, d)| d.actuator.fault().map(|f| (i as u8, f)));
        Observations {
            drives_enabled: self.drives.iter().all(|d| d.actuator.is_enabled()),
            drive_fault,
            estop: input.estop,
            upstream_silent: now - self.last_upstream > timeout,
            new_plan,
            plan_exhausted: status == PlanStatus::Exhausted,
            at_rest: self
                .groups
                .iter()
                .all(|g| matches!(g.limiter.mode(), Mode::Holding)),
        }
    }

    /// The limiters start holding: each walked drive's position, the target of each drive
    /// kept through a reset.
    fn start_holding(&mut self) {
        self.follow_walked_drives();
        self.kept = [false; MAX_DOF];
        for g in self.groups.iter_mut() {
            if let Some(p) = self.command.get(g.first..g.first + g.dof) {
                g.limiter.reset(p);
            }
        }
    }

    /// The targets of the drives being walked to enabled follow their positions.
    fn follow_walked_drives(&mut self) {
        for ((c, d), kept) in self.command.iter_mut().zip(&self.drives).zip(&self.kept) {
            if let (false, Some(p)) = (kept, d.actuator.position()) {
                *c = p;
            }
        }
    }

    fn compute_targets(&mut self, now: Instant, state: SafetyState) {
        match state {
            SafetyState::Enabling => {
                // Targets follow the drives being walked, so nothing moves when they enable.
                self.follow_walked_drives();
                self.command_v = [0.0; MAX_DOF];
                self.reference = self.command;
                self.ref_source = None;
            }
            SafetyState::Running => {
                let hold = self.command;
                let mut state = [State::default(); MAX_DOF];
                let status = self.scheduler.reference_state(now, &hold, &mut state);
                // A seam: the reference's source changed since the last tick (a chunk was
                // switched in, or the plan began or ended holding), or the limiter joins the
                // plan from holding.
                let source = (self.scheduler.counters().executed, status);
                let seam = self.ref_source != Some(source);
                for ((r, s), old) in self
                    .reference
                    .iter_mut()
                    .zip(&state)
                    .zip(self.ref_state.iter_mut())
                {
                    *r = s.p;
                    *old = *s;
                }
                self.ref_source = Some(source);
                for g in self.groups.iter_mut() {
                    let range = g.first..g.first + g.dof;
                    if let (Some(r), Some(c)) =
                        (state.get(range.clone()), self.command.get_mut(range))
                    {
                        let out = if seam {
                            let ahead = Ahead {
                                scheduler: &self.scheduler,
                                now,
                                first: g.first,
                            };
                            g.limiter.track_seam(r, &ahead)
                        } else {
                            g.limiter.track(r, false)
                        };
                        c.copy_from_slice(out);
                    }
                    copy_velocity(&mut self.command_v, g);
                }
            }
            SafetyState::Holding(_) | SafetyState::Stopping(_) | SafetyState::Fault(_) => {
                self.ref_source = None;
                for g in self.groups.iter_mut() {
                    let range = g.first..g.first + g.dof;
                    if let Some(c) = self.command.get_mut(range.clone()) {
                        c.copy_from_slice(g.limiter.step_stop());
                    }
                    copy_velocity(&mut self.command_v, g);
                    if let (Some(r), Some(c)) = (
                        self.reference.get_mut(range.clone()),
                        self.command.get(range),
                    ) {
                        r.copy_from_slice(c);
                    }
                }
            }
        }
    }

    fn emit(&mut self, now: Instant, state: SafetyState, tx: &mut dyn FnMut(u8, CanFrame)) {
        let mut sent = 0u32;
        let mut send = |bus: u8, f: CanFrame| {
            sent += 1;
            tx(bus, f);
        };
        let buses = self.config.buses().len() as u8;
        let canopen = self.canopen_bus;
        let is_canopen = |bus: u8| canopen.get(usize::from(bus)).copied().unwrap_or(false);
        if now >= self.next_heartbeat {
            let period = Duration::from_millis(i64::from(self.config.master_heartbeat_ms));
            // Due times stay on the grid of the period, one beat per period at most.
            self.next_heartbeat = (self.next_heartbeat + period).max(now);
            let beat = Heartbeat {
                node: self.master,
                state: NmtState::Operational,
            }
            .emit();
            for bus in (0..buses).filter(|&b| is_canopen(b)) {
                send(bus, beat);
            }
        }
        let quick_stop = matches!(state, SafetyState::Fault(FaultReason::EStop));
        // Drives enable only while the targets follow their positions (see `rpdo`).
        let walk = matches!(state, SafetyState::Enabling);
        for (i, d) in self.drives.iter_mut().enumerate() {
            let target = self.command.get(i).copied().unwrap_or(0.0);
            match &mut d.actuator {
                Actuator::Cia402(m) => {
                    if let Some(command) = m.take_nmt(now) {
                        let target = Some(m.node());
                        send(d.bus, Nmt { command, target }.emit());
                    }
                    if let Some(f) = m.poll_sdo(now) {
                        send(d.bus, f);
                    }
                    if let Some(f) = m.rpdo(target, quick_stop, walk) {
                        send(d.bus, f);
                    }
                }
                Actuator::Mit(m) => {
                    let target = MitTarget {
                        position: target,
                        velocity: self.command_v.get(i).copied().unwrap_or(0.0),
                        damp: quick_stop,
                    };
                    if let Some(f) = m.frame(now, &target) {
                        send(d.bus, f);
                    }
                }
            }
        }
        for bus in (0..buses).filter(|&b| is_canopen(b)) {
            send(bus, SyncFrame { counter: None }.emit());
        }
        self.can.tx = self.can.tx.saturating_add(sent);
    }
}

/// The limiter's velocity of group `g` into its DoF of `out`.
fn copy_velocity(out: &mut [f64; MAX_DOF], g: &Group) {
    for (o, v) in out
        .iter_mut()
        .skip(g.first)
        .take(g.dof)
        .zip(g.limiter.velocity())
    {
        *o = *v;
    }
}

/// The plan's future for a group's limiter at a seam: its DoF's usage of the limits, read off
/// the spline.
struct Ahead<'a> {
    scheduler: &'a Scheduler,
    now: Instant,
    /// The group's first DoF.
    first: usize,
}

impl Lookahead for Ahead<'_> {
    fn usage(&self, dof: usize, horizon: f64) -> Usage {
        self.scheduler.usage(self.now, self.first + dof, horizon)
    }
}
