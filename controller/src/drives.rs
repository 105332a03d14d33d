//! The CANopen master's view of one CiA 402 drive in cyclic synchronous position mode.
//!
//! A [`DriveMaster`] puts its node into pre-operational (NMT), commissions it by expedited
//! SDO (`docs/design.md`, "Commissioning": checks the device type and the CSP mode, maps
//! RPDO1/TPDO1/TPDO2 to its [`PdoLayout`], sets the heartbeats, the mode and the
//! interpolation period, reads the mode back), starts it (NMT), walks its power state
//! machine to *operation enabled* with the controlword, and from then on carries the target
//! position in RPDO1 every servo cycle. It reads the TPDOs (statusword, position and
//! velocity actual, wherever the layout maps them), heartbeats and EMCY, and latches the
//! first fault it sees until reset.

use core::fmt;
use seam_can_protocol::commission::{Expect, Plan, Settings, Step};
use seam_can_protocol::{
    abort_text, next_command, object, Controlword, Direction, Emcy, Function, JointScale, MapEntry,
    Message, NmtCommand, NmtState, NodeId, PdoLayout, PowerState, SdoResponseOp,
};
use seam_hal::{CanFrame, Duration, Instant};

/// SDO answer timeout. Drives running a CANopen stack in a user-space task answer in tens
/// of milliseconds under load (50 ms measured against python-canopen in the vcan run).
pub const SDO_TIMEOUT: Duration = Duration::from_millis(100);
/// SDO attempts before the drive counts as faulted (the first transfer excepted, which is
/// retried until [`BOOT_TIMEOUT`]).
pub const SDO_ATTEMPTS: u8 = 3;
/// Time allowed for the drive to answer its first SDO (it may still be booting).
pub const BOOT_TIMEOUT: Duration = Duration::from_millis(1_500);
/// Time allowed from NMT start to the operational heartbeat, and again from then to
/// operation enabled.
pub const ENABLE_TIMEOUT: Duration = Duration::from_millis(1_000);
/// Time the mode display (0x6061) is given to show the mode written (read every 10 ms).
pub const MODE_SETTLE: Duration = Duration::from_millis(200);

/// Why commissioning stopped at an object.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Refusal {
    /// The drive aborted the transfer with this code.
    Abort(u32),
    /// The drive did not answer.
    Timeout,
    /// The device type read (0x1000) is not CiA 402.
    NotCia402(u32),
    /// The supported drive modes read (0x6502) lack cyclic synchronous position.
    NoCsp(u32),
    /// The mode of operation read back (0x6061) is not 8.
    WrongMode(i32),
}

/// Where and why commissioning a drive failed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CommissionFailure {
    /// The object index.
    pub index: u16,
    /// The subindex.
    pub subindex: u8,
    /// What went wrong.
    pub refusal: Refusal,
}

impl fmt::Display for CommissionFailure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "commissioning failed at 0x{:04X}:{:02X}",
            self.index, self.subindex
        )?;
        if let Some(name) = object::name(self.index) {
            write!(f, " ({name})")?;
        }
        match self.refusal {
            Refusal::Abort(code) => {
                write!(f, ": SDO abort 0x{code:08X}")?;
                if let Some(text) = abort_text(code) {
                    write!(f, " ({text})")?;
                }
                Ok(())
            }
            Refusal::Timeout => f.write_str(": no answer"),
            Refusal::NotCia402(v) => {
                write!(
                    f,
                    ": read 0x{v:08X}, device profile {}, not 402",
                    v & 0xFFFF
                )
            }
            Refusal::NoCsp(v) => write!(
                f,
                ": read 0x{v:08X}, without cyclic synchronous position (bit 7)"
            ),
            Refusal::WrongMode(v) => write!(f, ": read {v}, not 8 (CSP)"),
        }
    }
}

/// Why a drive is faulted.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DriveFault {
    /// The drive reports the fault state in its statusword.
    PowerFault,
    /// The drive sent an emergency message with this error code.
    Emcy(u16),
    /// No heartbeat within the timeout.
    HeartbeatLost,
    /// The drive left the operational NMT state (or rebooted) while in use.
    NmtState,
    /// Commissioning failed: the drive stays disabled.
    Commissioning(CommissionFailure),
    /// The drive did not reach operation enabled in time.
    EnableTimeout,
    /// An MIT motor reported an error state.
    MotorError(seam_can_protocol::DamiaoState),
    /// An MIT motor reported disabled while in use.
    MotorDisabled,
    /// An MIT motor did not answer a frame within the reply timeout.
    ReplyLost,
}

impl fmt::Display for DriveFault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DriveFault::PowerFault => f.write_str("drive in fault state"),
            DriveFault::Emcy(code) => write!(f, "emergency 0x{code:04X}"),
            DriveFault::HeartbeatLost => f.write_str("heartbeat lost"),
            DriveFault::NmtState => f.write_str("drive left the operational state"),
            DriveFault::Commissioning(c) => c.fmt(f),
            DriveFault::EnableTimeout => f.write_str("drive did not enable in time"),
            DriveFault::MotorError(state) => write!(f, "motor error: {state}"),
            DriveFault::MotorDisabled => f.write_str("motor reported disabled while in use"),
            DriveFault::ReplyLost => f.write_str("motor stopped replying"),
        }
    }
}

/// Where the master is with a drive.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    /// About to put the node into pre-operational.
    Boot,
    /// Commissioning: SDO transfer `n` of the plan.
    Commissioning(u8),
    /// NMT start sent: waiting for the heartbeat that says operational.
    Starting,
    /// Walking the power state machine.
    Enabling,
    /// Operation enabled: targets are followed.
    Enabled,
}

/// Counters of what came from the drive.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DriveCounters {
    /// Frames taken.
    pub frames: u32,
    /// TPDOs carrying the statusword received.
    pub tpdo1: u32,
    /// Servo cycles, once enabled, whose SYNC was not answered by a statusword TPDO before
    /// the next cycle's RPDO1.
    pub tpdo_late: u32,
    /// Heartbeats received.
    pub heartbeats: u32,
    /// EMCY received.
    pub emcy: u32,
    /// SDO transfers made (retries included).
    pub sdo: u32,
    /// Times commissioning started.
    pub commissionings: u32,
    /// Frames that did not decode or did not fit the drive's state.
    pub bad: u32,
}

/// What the master sets up in every drive of a robot.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MasterSettings {
    /// The servo period in µs (the interpolation period written to 0x60C2).
    pub servo_us: u32,
    /// Heartbeat silence after which a drive counts as lost; also the time the drive is
    /// told to allow the master's heartbeat (0x1016).
    pub heartbeat_timeout: Duration,
    /// The drive's heartbeat producer time in ms (0x1017).
    pub drive_heartbeat_ms: u16,
    /// The master's node id (its heartbeat's COB-ID is 0x700 + id).
    pub master: NodeId,
}

/// The master's side of one drive.
#[derive(Clone, Debug)]
pub struct DriveMaster {
    node: NodeId,
    scale: JointScale,
    layout: PdoLayout,
    plan: Plan,
    stage: Stage,
    stage_since: Instant,
    started: Instant,
    power: Option<PowerState>,
    nmt: Option<NmtState>,
    last_heartbeat: Option<Instant>,
    /// When the drive was told its heartbeat time: from then on its heartbeat is watched.
    heartbeat_armed: Option<Instant>,
    position: Option<f64>,
    velocity: Option<f64>,
    sdo_sent: Option<Instant>,
    sdo_attempts: u8,
    last_cw: Controlword,
    last_target: i32,
    nmt_due: Option<NmtCommand>,
    /// The drive rebooted (or lost its configuration) since it was commissioned.
    recommission: bool,
    statusword_seen: bool,
    /// A statusword arrived since the stage began (enabled is judged on it alone).
    fresh_statusword: bool,
    /// A read to repeat no earlier than this (the mode display settling).
    retry_at: Option<Instant>,
    /// The last RPDO1 let the power state machine advance.
    walking: bool,
    fault: Option<DriveFault>,
    last_emcy: Option<Emcy>,
    heartbeat_timeout: Duration,
    disabling: bool,
    counters: DriveCounters,
}

impl DriveMaster {
    /// A master for `node` with `scale` counts per unit and PDO `layout` (checked with
    /// [`PdoLayout::validate`] by the configuration), starting at `now`.
    #[must_use]
    pub fn new(
        node: NodeId,
        scale: JointScale,
        layout: PdoLayout,
        settings: &MasterSettings,
        now: Instant,
    ) -> Self {
        let interpolation =
            seam_can_protocol::sdo::interpolation_period_for(settings.servo_us).unwrap_or((4, -3));
        let consumer_ms =
            u16::try_from(settings.heartbeat_timeout.as_micros() / 1000).unwrap_or(u16::MAX);
        let plan = Plan::new(
            node,
            &layout,
            &Settings {
                heartbeat_ms: settings.drive_heartbeat_ms,
                master: settings.master,
                consumer_ms,
                interpolation,
            },
        );
        DriveMaster {
            node,
            scale,
            layout,
            plan,
            stage: Stage::Boot,
            stage_since: now,
            started: now,
            power: None,
            nmt: None,
            last_heartbeat: None,
            heartbeat_armed: None,
            position: None,
            velocity: None,
            sdo_sent: None,
            sdo_attempts: 0,
            last_cw: Controlword::DISABLE_VOLTAGE,
            last_target: 0,
            nmt_due: Some(NmtCommand::EnterPreOperational),
            recommission: false,
            statusword_seen: false,
            fresh_statusword: false,
            retry_at: None,
            walking: true,
            fault: None,
            last_emcy: None,
            heartbeat_timeout: settings.heartbeat_timeout,
            disabling: false,
            counters: DriveCounters::default(),
        }
    }

    /// The node id.
    #[must_use]
    pub const fn node(&self) -> NodeId {
        self.node
    }

    /// The PDO layout the drive is given.
    #[must_use]
    pub const fn layout(&self) -> &PdoLayout {
        &self.layout
    }

    /// The commissioning transfers, in order.
    #[must_use]
    pub fn commissioning_plan(&self) -> &[Step] {
        self.plan.steps()
    }

    /// Where the master is.
    #[must_use]
    pub const fn stage(&self) -> Stage {
        self.stage
    }

    /// The drive's power state from its last statusword.
    #[must_use]
    pub const fn power(&self) -> Option<PowerState> {
        self.power
    }

    /// The latched fault.
    #[must_use]
    pub const fn fault(&self) -> Option<DriveFault> {
        self.fault
    }

    /// The last emergency message.
    #[must_use]
    pub const fn last_emcy(&self) -> Option<Emcy> {
        self.last_emcy
    }

    /// Position actual in joint units, once a TPDO carried it.
    #[must_use]
    pub const fn position(&self) -> Option<f64> {
        self.position
    }

    /// Velocity actual in joint units per second, once a TPDO carried it.
    #[must_use]
    pub const fn velocity(&self) -> Option<f64> {
        self.velocity
    }

    /// Counters.
    #[must_use]
    pub const fn counters(&self) -> &DriveCounters {
        &self.counters
    }

    /// `true` when the drive follows targets.
    #[must_use]
    pub fn is_enabled(&self) -> bool {
        self.stage == Stage::Enabled
            && self.fault.is_none()
            && !self.disabling
            && self.nmt == Some(NmtState::Operational)
    }

    /// Switches the drive off in order from the next RPDO1 on: shutdown, then disable
    /// voltage, to switch-on disabled (`docs/design.md`, CiA 402), where it stays.
    pub fn disable(&mut self) {
        self.disabling = true;
    }

    /// `true` once a drive asked to switch off reports switch-on disabled (or a fault), or
    /// never got as far as a power state.
    #[must_use]
    pub fn is_disabled(&self) -> bool {
        self.disabling
            && matches!(
                self.power,
                None | Some(PowerState::SwitchOnDisabled | PowerState::Fault)
            )
    }

    /// The NMT command this drive needs now, addressed to it (pre-operational before
    /// commissioning, start after it), if any.
    pub fn take_nmt(&mut self, now: Instant) -> Option<NmtCommand> {
        let cmd = self.nmt_due.take()?;
        if cmd == NmtCommand::EnterPreOperational && self.stage == Stage::Boot {
            self.begin_commissioning(now);
        }
        Some(cmd)
    }

    /// Starts commissioning over: nothing known of the drive's state is kept (it may have
    /// rebooted), and its heartbeat is not watched until the plan sets it again.
    fn begin_commissioning(&mut self, now: Instant) {
        self.set_stage(Stage::Commissioning(0), now);
        self.started = now;
        self.sdo_sent = None;
        self.sdo_attempts = 0;
        self.retry_at = None;
        self.heartbeat_armed = None;
        self.last_heartbeat = None;
        self.power = None;
        self.position = None;
        self.velocity = None;
        self.statusword_seen = false;
        self.fresh_statusword = false;
        self.recommission = false;
        self.counters.commissionings = self.counters.commissionings.saturating_add(1);
    }

    fn set_stage(&mut self, stage: Stage, now: Instant) {
        self.stage = stage;
        self.stage_since = now;
        self.fresh_statusword = false;
    }

    fn latch(&mut self, fault: DriveFault) {
        if self.fault.is_none() {
            self.fault = Some(fault);
        }
        // Lost or restarted communication: the drive may have rebooted unseen (a boot-up
        // lost, a reboot within a heartbeat gap) into its own defaults.
        if matches!(fault, DriveFault::HeartbeatLost | DriveFault::NmtState) {
            self.recommission = true;
        }
    }

    fn refuse(&mut self, step: &Step, refusal: Refusal) {
        self.sdo_sent = None;
        self.latch(DriveFault::Commissioning(CommissionFailure {
            index: step.request.index,
            subindex: step.request.subindex,
            refusal,
        }));
    }

    /// Clears the latched fault. A drive that was not commissioned, that rebooted, or whose
    /// communication was lost (heartbeat, NMT state) is commissioned again from the start;
    /// otherwise its power state machine is walked to operation enabled again (a fault
    /// reset edge first, if it reports a fault), from a statusword received after the reset.
    pub fn reset(&mut self, now: Instant) {
        self.fault = None;
        self.disabling = false;
        let commissioned = matches!(
            self.stage,
            Stage::Starting | Stage::Enabling | Stage::Enabled
        );
        if !commissioned || self.recommission {
            self.set_stage(Stage::Boot, now);
            self.heartbeat_armed = None;
            self.nmt_due = Some(NmtCommand::EnterPreOperational);
        } else if self.nmt != Some(NmtState::Operational) {
            // Commissioned but never seen operational (an enable timeout at start).
            self.nmt_due = Some(NmtCommand::Start);
            self.set_stage(Stage::Starting, now);
        } else {
            self.set_stage(Stage::Enabling, now);
        }
        self.started = now;
        self.sdo_sent = None;
        self.sdo_attempts = 0;
        self.retry_at = None;
    }

    /// Takes a frame sent by this drive (the caller routes by node id).
    pub fn on_frame(&mut self, now: Instant, frame: &CanFrame) {
        self.counters.frames = self.counters.frames.saturating_add(1);
        if self.on_tpdo(frame) {
            return;
        }
        let Ok(msg) = Message::parse(frame, Direction::FromNodes) else {
            self.counters.bad = self.counters.bad.saturating_add(1);
            return;
        };
        match msg {
            Message::Heartbeat(hb) if hb.node == self.node => self.on_heartbeat(now, hb.state),
            Message::Emcy(e) if e.node == self.node => {
                self.counters.emcy = self.counters.emcy.saturating_add(1);
                self.last_emcy = Some(e);
                // Drives report stale errors at power-up: only an EMCY once the drive is
                // commissioned latches (a fault it is in shows in its statusword, and the
                // walk resets it).
                let commissioned = matches!(
                    self.stage,
                    Stage::Starting | Stage::Enabling | Stage::Enabled
                );
                if !e.is_reset() && commissioned {
                    self.latch(DriveFault::Emcy(e.error_code));
                }
            }
            Message::SdoResponse(r) if r.node == self.node => self.on_sdo(now, r),
            _ => self.counters.bad = self.counters.bad.saturating_add(1),
        }
    }

    /// Decodes a TPDO of this drive by its layout; `false` if the frame is not one.
    fn on_tpdo(&mut self, frame: &CanFrame) -> bool {
        let Ok((id, data)) = seam_can_protocol::wire::standard(frame) else {
            return false;
        };
        let function = id
            .classify()
            .ok()
            .and_then(|(f, node)| (node == Some(self.node)).then_some(f));
        let Some(mapping) = function
            .filter(|f| matches!(f, Function::Tpdo1 | Function::Tpdo2))
            .and_then(|f| self.layout.mapping(f))
        else {
            return false;
        };
        if mapping.is_empty() || data.len() != mapping.byte_len() {
            self.counters.bad = self.counters.bad.saturating_add(1);
            return true;
        }
        if let Some(p) = mapping.read_signed(data, object::POSITION_ACTUAL) {
            self.position = Some(self.scale.from_counts(p));
        }
        if let Some(v) = mapping.read_signed(data, object::VELOCITY_ACTUAL) {
            self.velocity = Some(self.scale.velocity_from_counts(v));
        }
        if let Some(sw) = mapping.read_unsigned(data, object::STATUSWORD) {
            self.counters.tpdo1 = self.counters.tpdo1.saturating_add(1);
            self.statusword_seen = true;
            self.fresh_statusword = true;
            self.on_statusword(seam_can_protocol::Statusword(sw as u16));
        }
        true
    }

    fn on_statusword(&mut self, sw: seam_can_protocol::Statusword) {
        match sw.power_state() {
            Ok(state) => {
                self.power = Some(state);
                if state.is_fault() && self.stage == Stage::Enabled {
                    self.latch(DriveFault::PowerFault);
                }
                if self.stage == Stage::Enabled
                    && state != PowerState::OperationEnabled
                    && !self.disabling
                {
                    // Left operation enabled without a fault (quick stop by the drive,
                    // disable) unasked: it no longer follows targets.
                    self.latch(DriveFault::PowerFault);
                }
            }
            Err(_) => self.counters.bad = self.counters.bad.saturating_add(1),
        }
    }

    fn on_heartbeat(&mut self, now: Instant, state: NmtState) {
        self.counters.heartbeats = self.counters.heartbeats.saturating_add(1);
        self.last_heartbeat = Some(now);
        let was = self.nmt.replace(state);
        let in_use = matches!(self.stage, Stage::Enabling | Stage::Enabled);
        match state {
            NmtState::BootUp => {
                // A boot-up: the drive restarted with its own defaults.
                match self.stage {
                    Stage::Commissioning(_) | Stage::Starting if self.fault.is_none() => {
                        // Put it (back) into pre-operational: a drive may start itself.
                        self.begin_commissioning(now);
                        self.nmt_due = Some(NmtCommand::EnterPreOperational);
                    }
                    Stage::Boot => {}
                    _ => {
                        self.recommission = true;
                        if in_use {
                            self.latch(DriveFault::NmtState);
                        }
                    }
                }
            }
            NmtState::PreOperational => {
                if in_use && was == Some(NmtState::Operational) {
                    self.latch(DriveFault::NmtState);
                }
            }
            NmtState::Operational => {
                if self.stage == Stage::Starting {
                    self.set_stage(Stage::Enabling, now);
                }
            }
            NmtState::Stopped => {
                if in_use {
                    self.latch(DriveFault::NmtState);
                }
            }
        }
    }

    fn on_sdo(&mut self, now: Instant, r: seam_can_protocol::SdoResponse) {
        let Stage::Commissioning(n) = self.stage else {
            self.counters.bad = self.counters.bad.saturating_add(1);
            return;
        };
        let Some(&step) = self.plan.steps().get(usize::from(n)) else {
            return;
        };
        if !r.answers(&step.request) || self.sdo_sent.is_none() || self.fault.is_some() {
            self.counters.bad = self.counters.bad.saturating_add(1);
            return;
        }
        let data = match r.op {
            SdoResponseOp::Abort(code) => return self.refuse(&step, Refusal::Abort(code)),
            SdoResponseOp::Upload(d) => Some(d),
            SdoResponseOp::Download => None,
        };
        if !step.accepts(data) {
            if matches!(step.expect, Expect::Equals(_)) && now - self.stage_since < MODE_SETTLE {
                // The mode display may follow the mode a few milliseconds late: read again.
                self.sdo_sent = None;
                self.sdo_attempts = 0;
                self.retry_at = Some(now + Duration::from_millis(10));
                return;
            }
            let v = data.map_or(0, |d| d.to_u32());
            let refusal = match step.expect {
                Expect::Profile402 => Refusal::NotCia402(v),
                Expect::CspSupported => Refusal::NoCsp(v),
                Expect::Equals(_) | Expect::Ack => {
                    Refusal::WrongMode(data.map_or(0, |d| d.to_i32()))
                }
            };
            return self.refuse(&step, refusal);
        }
        if step.request.index == object::PRODUCER_HEARTBEAT_TIME {
            self.heartbeat_armed = Some(now);
        }
        self.sdo_sent = None;
        self.sdo_attempts = 0;
        let next = n.saturating_add(1);
        if usize::from(next) >= self.plan.steps().len() {
            self.nmt_due = Some(NmtCommand::Start);
            self.set_stage(Stage::Starting, now);
        } else {
            self.set_stage(Stage::Commissioning(next), now);
        }
    }

    /// Checks timeouts at `now`.
    pub fn check(&mut self, now: Instant) {
        if let Some(armed) = self.heartbeat_armed {
            let last = self.last_heartbeat.map_or(armed, |t| t.max(armed));
            if now - last > self.heartbeat_timeout {
                self.latch(DriveFault::HeartbeatLost);
            }
        }
        // A walk the controller holds (`rpdo`'s `walk`) is not late.
        let enabling =
            self.stage == Stage::Starting || self.stage == Stage::Enabling && self.walking;
        if enabling && now - self.stage_since > ENABLE_TIMEOUT {
            self.latch(DriveFault::EnableTimeout);
        }
        if self.power == Some(PowerState::OperationEnabled)
            && self.stage == Stage::Enabling
            && self.fresh_statusword
            && self.nmt == Some(NmtState::Operational)
            && self.fault.is_none()
        {
            self.set_stage(Stage::Enabled, now);
        }
    }

    /// The commissioning SDO to send now, if any (first try or retry).
    pub fn poll_sdo(&mut self, now: Instant) -> Option<CanFrame> {
        let Stage::Commissioning(n) = self.stage else {
            return None;
        };
        if self.fault.is_some() {
            return None;
        }
        let step = *self.plan.steps().get(usize::from(n))?;
        if self.retry_at.is_some_and(|t| now < t) {
            return None;
        }
        self.retry_at = None;
        if let Some(sent) = self.sdo_sent {
            if now - sent < SDO_TIMEOUT {
                return None;
            }
            // The first transfer waits for a drive that may still be booting.
            let gave_up = if n == 0 {
                now - self.started >= BOOT_TIMEOUT
            } else {
                self.sdo_attempts >= SDO_ATTEMPTS
            };
            if gave_up {
                self.refuse(&step, Refusal::Timeout);
                return None;
            }
        }
        self.sdo_sent = Some(now);
        self.sdo_attempts = self.sdo_attempts.saturating_add(1);
        self.counters.sdo = self.counters.sdo.saturating_add(1);
        Some(step.request.emit())
    }

    /// The RPDO1 for this cycle: the controlword the stage calls for and the target
    /// position (a torque offset, where the layout carries one, is zero).
    ///
    /// `quick_stop` asks the drive for its own quick stop. `walk` lets the power state
    /// machine advance towards operation enabled; the controller allows it only while it
    /// makes the targets follow the drives' positions, so that a drive never enables onto a
    /// target it is not at (without it the last controlword is repeated and the drive stays
    /// where it is in the walk). Before the drive is commissioned and operational nothing
    /// is sent (PDOs are not valid then).
    pub fn rpdo(&mut self, target: f64, quick_stop: bool, walk: bool) -> Option<CanFrame> {
        if !matches!(self.stage, Stage::Enabling | Stage::Enabled)
            || self.nmt != Some(NmtState::Operational)
        {
            return None;
        }
        if self.stage == Stage::Enabled && !core::mem::take(&mut self.statusword_seen) {
            self.counters.tpdo_late = self.counters.tpdo_late.saturating_add(1);
        }
        // The controller holds the walk: the drive stays where it is in it.
        let held = !walk && self.stage == Stage::Enabling;
        self.walking = !held;
        let cw = if self.disabling {
            seam_can_protocol::disable_command(self.power.unwrap_or(PowerState::SwitchOnDisabled))
        } else if quick_stop {
            seam_can_protocol::quick_stop(self.power.unwrap_or(PowerState::SwitchOnDisabled))
        } else if self.fault.is_some() && self.stage == Stage::Enabled {
            // Latched fault on an enabled drive: keep holding the (stopping) target.
            Controlword::ENABLE_OPERATION
        } else if held {
            self.last_cw
        } else {
            match self.power {
                Some(state) => next_command(state, self.last_cw),
                None => Controlword::DISABLE_VOLTAGE,
            }
        };
        self.last_cw = cw;
        // A non-finite target never reaches the drive: the last one is repeated.
        if let Some(counts) = self.scale.to_counts_saturating(target) {
            self.last_target = counts;
        }
        let target_counts = self.last_target;
        let (data, len) = self.layout.rpdo1.pack(|e: MapEntry| match e.index {
            object::CONTROLWORD => u32::from(cw.0),
            object::TARGET_POSITION => target_counts as u32,
            _ => 0,
        });
        let id = seam_can_protocol::CobId::of(Function::Rpdo1, self.node)?;
        seam_hal::embedded_can::Frame::new(id.standard_id(), data.get(..len)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use seam_can_protocol::commission::accepting_answer;
    use seam_can_protocol::{Heartbeat, SdoData, SdoRequest, SdoRequestOp, SdoResponse};
    use seam_hal::embedded_can::Frame as _;

    const NODE: u8 = 5;

    fn node() -> NodeId {
        NodeId::new(NODE).unwrap()
    }

    fn settings() -> MasterSettings {
        MasterSettings {
            servo_us: 4_000,
            heartbeat_timeout: Duration::from_millis(350),
            drive_heartbeat_ms: 100,
            master: NodeId::new(127).unwrap(),
        }
    }

    fn master(layout: PdoLayout) -> DriveMaster {
        DriveMaster::new(
            node(),
            JointScale::new(1_000.0).unwrap(),
            layout,
            &settings(),
            Instant::ZERO,
        )
    }

    fn ms(t: i64) -> Instant {
        Instant::ZERO + Duration::from_millis(t)
    }

    fn heartbeat(m: &mut DriveMaster, t: Instant, state: NmtState) {
        m.on_frame(
            t,
            &Heartbeat {
                node: node(),
                state,
            }
            .emit(),
        );
    }

    /// Runs commissioning against `answer`, one transfer per 4 ms tick, until the master
    /// stops asking; returns the requests made and the time reached.
    fn commission(
        m: &mut DriveMaster,
        mut answer: impl FnMut(&SdoRequest) -> Option<SdoResponse>,
    ) -> (std::vec::Vec<SdoRequest>, Instant) {
        assert_eq!(m.take_nmt(ms(0)), Some(NmtCommand::EnterPreOperational));
        let mut asked = std::vec::Vec::new();
        let mut t = ms(0);
        for _ in 0..2_000 {
            if let Some(f) = m.poll_sdo(t) {
                let req = SdoRequest::parse(&f).unwrap();
                asked.push(req);
                if let Some(r) = answer(&req) {
                    m.on_frame(t, &r.emit());
                }
            }
            if !matches!(m.stage(), Stage::Commissioning(_)) || m.fault().is_some() {
                break;
            }
            t += Duration::from_millis(4);
        }
        (asked, t)
    }

    #[test]
    fn commissions_in_plan_order_then_starts_and_enables() {
        let mut m = master(PdoLayout::CSP);
        let (asked, t) = commission(&mut m, |r| Some(accepting_answer(r)));
        let plan: std::vec::Vec<SdoRequest> =
            m.commissioning_plan().iter().map(|s| s.request).collect();
        assert_eq!(asked, plan, "one transfer each, in order, no retry");
        assert_eq!(m.stage(), Stage::Starting);
        assert_eq!(m.take_nmt(t), Some(NmtCommand::Start));
        assert_eq!(m.take_nmt(t), None);
        assert_eq!(m.rpdo(0.0, false, true), None, "no PDO before operational");
        heartbeat(&mut m, t, NmtState::Operational);
        assert_eq!(m.stage(), Stage::Enabling);
        let f = m.rpdo(0.25, false, true).unwrap();
        assert_eq!(f.standard_id(), Some(0x200 + u16::from(NODE)));
        assert_eq!(
            f.data(),
            &[0x00, 0x00, 250, 0, 0, 0],
            "disable voltage, 250 counts"
        );
        assert_eq!(m.counters().commissionings, 1);
        assert_eq!(m.counters().sdo, plan.len() as u32);
    }

    #[test]
    fn an_abort_names_the_object_and_the_code_and_leaves_the_drive_disabled() {
        let mut m = master(PdoLayout::CSP);
        let (asked, t) = commission(&mut m, |r| {
            Some(if (r.index, r.subindex) == (0x1600, 1) {
                SdoResponse {
                    node: r.node,
                    index: r.index,
                    subindex: r.subindex,
                    op: SdoResponseOp::Abort(0x0604_0041),
                }
            } else {
                accepting_answer(r)
            })
        });
        let last = asked.last().unwrap();
        assert_eq!((last.index, last.subindex), (0x1600, 1));
        let fault = m.fault().unwrap();
        assert_eq!(
            fault,
            DriveFault::Commissioning(CommissionFailure {
                index: 0x1600,
                subindex: 1,
                refusal: Refusal::Abort(0x0604_0041),
            })
        );
        assert_eq!(
            fault.to_string(),
            "commissioning failed at 0x1600:01 (RPDO mapping parameter): SDO abort 0x06040041 \
             (object cannot be mapped to the PDO)"
        );
        assert_eq!(
            m.poll_sdo(t + Duration::from_secs(1)),
            None,
            "nothing more is asked"
        );
        assert_eq!(m.take_nmt(t), None, "never started");
        heartbeat(&mut m, t, NmtState::PreOperational);
        assert_eq!(m.rpdo(0.0, false, true), None, "never enabled");
        assert!(!m.is_enabled());
    }

    #[test]
    fn values_read_back_are_checked() {
        for (index, data, refusal, text) in [
            (
                0x1000,
                SdoData::from_u32(0x0000_0191),
                Refusal::NotCia402(0x191),
                "(device type): read 0x00000191, device profile 401, not 402",
            ),
            (
                0x6502,
                SdoData::from_u32(0x0000_0005),
                Refusal::NoCsp(5),
                "(supported drive modes): read 0x00000005, without cyclic synchronous position (bit 7)",
            ),
            (
                0x6061,
                SdoData::from_i8(1),
                Refusal::WrongMode(1),
                "(modes of operation display): read 1, not 8 (CSP)",
            ),
        ] {
            let mut m = master(PdoLayout::CSP);
            commission(&mut m, |r| {
                let mut a = accepting_answer(r);
                if r.index == index {
                    a.op = SdoResponseOp::Upload(data);
                }
                Some(a)
            });
            match m.fault() {
                Some(DriveFault::Commissioning(c)) => {
                    assert_eq!((c.index, c.refusal), (index, refusal));
                    assert!(c.to_string().ends_with(text), "{c}");
                }
                other => panic!("{other:?}"),
            }
        }
    }

    #[test]
    fn a_silent_drive_is_waited_for_then_named() {
        // Nothing answers: the first transfer is retried every 100 ms until 1.5 s.
        let mut m = master(PdoLayout::CSP);
        let (asked, t) = commission(&mut m, |_| None);
        assert!(asked.iter().all(|r| r.index == 0x1000));
        // A retry goes out at the first 4 ms tick 100 ms after the last: every 100 ms.
        assert_eq!(asked.len(), 15, "1.5 s / 100 ms");
        assert!(t >= ms(1_500) && t < ms(1_560), "{t}");
        assert!(matches!(
            m.fault(),
            Some(DriveFault::Commissioning(CommissionFailure {
                index: 0x1000,
                refusal: Refusal::Timeout,
                ..
            }))
        ));
        // A drive that stops answering later gets three attempts.
        let mut m = master(PdoLayout::CSP);
        let (asked, _) = commission(&mut m, |r| (r.index != 0x1017).then(|| accepting_answer(r)));
        let tries = asked.iter().filter(|r| r.index == 0x1017).count();
        assert_eq!(tries, usize::from(SDO_ATTEMPTS));
        assert!(matches!(
            m.fault(),
            Some(DriveFault::Commissioning(CommissionFailure {
                index: 0x1017,
                ..
            }))
        ));
    }

    #[test]
    fn heartbeat_is_watched_from_its_configuration_on() {
        let mut m = master(PdoLayout::CSP);
        assert_eq!(m.take_nmt(ms(0)), Some(NmtCommand::EnterPreOperational));
        // No heartbeat for 2 s while the drive is slow to answer: no heartbeat fault.
        m.check(ms(2_000));
        assert_eq!(m.fault(), None);
        let (_, t) = commission(&mut master(PdoLayout::CSP), |r| Some(accepting_answer(r)));
        let mut m = master(PdoLayout::CSP);
        commission(&mut m, |r| Some(accepting_answer(r)));
        m.check(t + Duration::from_millis(300));
        assert_eq!(m.fault(), None);
        m.check(t + Duration::from_millis(400));
        assert_eq!(m.fault(), Some(DriveFault::HeartbeatLost));
    }

    fn enabled(
        layout: PdoLayout,
        tpdo: impl Fn(&DriveMaster) -> std::vec::Vec<CanFrame>,
    ) -> DriveMaster {
        let mut m = master(layout);
        let (_, t) = commission(&mut m, |r| Some(accepting_answer(r)));
        let _ = m.take_nmt(t);
        heartbeat(&mut m, t, NmtState::Operational);
        for f in tpdo(&m) {
            m.on_frame(t, &f);
        }
        m.check(t);
        assert_eq!(m.stage(), Stage::Enabled);
        m
    }

    /// A drive of the default layout, enabled: its TPDO1 said operation enabled (0x37).
    fn operating() -> DriveMaster {
        let n = u16::from(NODE);
        enabled(PdoLayout::CSP, |_| {
            vec![frame(0x180 + n, &[0x37, 0, 0, 0, 0, 0])]
        })
    }

    /// An [`operating`] drive whose heartbeat at `t` says `state`: the fault latched, and
    /// reset 100 ms later, back to boot (commissioned again).
    fn left_operational(state: NmtState, t: Instant) -> DriveMaster {
        let mut m = operating();
        heartbeat(&mut m, t, state);
        assert_eq!(m.fault(), Some(DriveFault::NmtState), "{state:?}");
        m.reset(t + Duration::from_millis(100));
        assert_eq!(m.stage(), Stage::Boot, "{state:?}");
        m
    }

    fn vendor_layout() -> PdoLayout {
        use MapEntry as E;
        PdoLayout::new(
            &[E::CONTROLWORD, E::TARGET_POSITION, E::TORQUE_OFFSET],
            &[E::STATUSWORD, E::MODE_DISPLAY],
            &[E::POSITION_ACTUAL, E::VELOCITY_ACTUAL],
        )
        .unwrap()
    }

    fn frame(id: u16, data: &[u8]) -> CanFrame {
        CanFrame::new(seam_hal::embedded_can::StandardId::new(id).unwrap(), data).unwrap()
    }

    #[test]
    fn another_layout_is_written_and_decoded() {
        let layout = vendor_layout();
        let m = master(layout);
        let writes: std::vec::Vec<(u16, u8, u32)> = m
            .commissioning_plan()
            .iter()
            .filter_map(|s| match s.request.op {
                SdoRequestOp::Download(d) if matches!(s.request.index, 0x1600..=0x1A01) => {
                    Some((s.request.index, s.request.subindex, d.to_u32()))
                }
                _ => None,
            })
            .collect();
        assert!(writes.contains(&(0x1600, 3, 0x60B2_0010)));
        assert!(writes.contains(&(0x1A00, 2, 0x6061_0008)));
        assert!(writes.contains(&(0x1A01, 1, 0x6064_0020)));
        let n = u16::from(NODE);
        let mut m = enabled(layout, |_| {
            vec![
                frame(0x180 + n, &[0x37, 0x00, 0x08]),
                frame(0x280 + n, &[0xE8, 0x03, 0, 0, 0x0C, 0xFE, 0xFF, 0xFF]),
            ]
        });
        assert_eq!(m.power(), Some(PowerState::OperationEnabled));
        assert_eq!(m.position(), Some(1.0));
        assert_eq!(m.velocity(), Some(-0.5));
        // The default TPDO1 (6 bytes) is not this layout's: refused and counted.
        let bad = m.counters().bad;
        m.on_frame(ms(9_000), &frame(0x180 + n, &[0x37, 0, 0, 0, 0, 0]));
        assert_eq!(m.counters().bad, bad + 1);
        let f = m.rpdo(-0.002, false, true).unwrap();
        assert_eq!(f.data(), &[0x0F, 0x00, 0xFE, 0xFF, 0xFF, 0xFF, 0x00, 0x00]);
    }

    #[test]
    fn a_reset_commissions_a_failed_or_rebooted_drive_again_and_walks_the_others() {
        // Failed commissioning: the reset starts it over.
        let mut m = master(PdoLayout::CSP);
        commission(&mut m, |_| None);
        assert!(matches!(m.fault(), Some(DriveFault::Commissioning(_))));
        m.reset(ms(5_000));
        assert_eq!(m.fault(), None);
        assert_eq!(m.take_nmt(ms(5_000)), Some(NmtCommand::EnterPreOperational));
        let first = SdoRequest::parse(&m.poll_sdo(ms(5_000)).unwrap()).unwrap();
        assert_eq!(first, m.commissioning_plan()[0].request);
        assert_eq!(m.counters().commissionings, 2);

        // A drive that rebooted while enabled (boot-up, then its own defaults): latched,
        // and the reset commissions it again.
        let mut m = left_operational(NmtState::BootUp, ms(6_000));
        assert_eq!(m.take_nmt(ms(6_100)), Some(NmtCommand::EnterPreOperational));
        let n = u16::from(NODE);

        // A drive that faulted while enabled: walked again, fault-reset edge first.
        let mut m = operating();
        m.on_frame(ms(7_000), &frame(0x180 + n, &[0x08, 0, 0, 0, 0, 0]));
        assert_eq!(m.fault(), Some(DriveFault::PowerFault));
        m.reset(ms(7_010));
        assert_eq!(m.stage(), Stage::Enabling);
        // The last word was enable operation (0x0F, bit 7 clear): the edge comes at once.
        assert_eq!(m.rpdo(0.0, false, true).unwrap().data()[0], 0x80);
    }

    #[test]
    fn a_held_walk_repeats_the_controlword_and_does_not_time_out() {
        let mut m = master(PdoLayout::CSP);
        let (_, t) = commission(&mut m, |r| Some(accepting_answer(r)));
        let _ = m.take_nmt(t);
        heartbeat(&mut m, t, NmtState::Operational);
        let n = u16::from(NODE);
        // Switch-on disabled: walking would send shutdown (0x06); held, it repeats 0x00.
        m.on_frame(t, &frame(0x180 + n, &[0x40, 0, 0, 0, 0, 0]));
        for _ in 0..3 {
            assert_eq!(m.rpdo(0.0, false, false).unwrap().data()[0], 0x00);
        }
        let later = t + Duration::from_secs(5);
        heartbeat(&mut m, later, NmtState::Operational);
        m.check(later);
        assert_eq!(m.fault(), None, "a held walk is not late");
        assert_eq!(m.rpdo(0.0, false, true).unwrap().data()[0], 0x06);
    }

    #[test]
    fn a_boot_up_while_start_is_pending_commissions_again_from_pre_operational() {
        let mut m = master(PdoLayout::CSP);
        let (_, t) = commission(&mut m, |r| Some(accepting_answer(r)));
        assert_eq!(m.stage(), Stage::Starting);
        // The drive reboots before the tick takes the NMT start.
        heartbeat(&mut m, t, NmtState::BootUp);
        assert_eq!(m.stage(), Stage::Commissioning(0));
        assert_eq!(
            m.take_nmt(t),
            Some(NmtCommand::EnterPreOperational),
            "not start"
        );
        assert_eq!(m.take_nmt(t), None);
        assert_eq!(m.counters().commissionings, 2);
        assert_eq!(m.power(), None, "nothing of before the boot is kept");
    }

    #[test]
    fn a_reset_walks_from_a_fresh_statusword_only() {
        let n = u16::from(NODE);
        // Leaves operational (pre-operational heartbeat): latched, commissioned again.
        let m = left_operational(NmtState::PreOperational, ms(8_000));
        assert!(!m.is_enabled());
        // A drive faulted in operation: after the reset the old "operation enabled" does
        // not count; only a statusword received since does.
        let mut m = operating();
        heartbeat(&mut m, ms(9_000), NmtState::Operational);
        m.on_emcy_for_test(ms(9_000), 0x2310);
        assert_eq!(m.fault(), Some(DriveFault::Emcy(0x2310)));
        m.reset(ms(9_010));
        m.check(ms(9_010));
        assert_eq!(
            m.stage(),
            Stage::Enabling,
            "not enabled from the old statusword"
        );
        m.on_frame(ms(9_014), &frame(0x180 + n, &[0x37, 0, 0, 0, 0, 0]));
        m.check(ms(9_014));
        assert!(m.is_enabled());
    }

    #[test]
    fn a_silent_drive_reset_is_commissioned_again_once_it_answers() {
        let mut m = operating();
        let t = ms(20_000);
        m.check(t);
        assert_eq!(m.fault(), Some(DriveFault::HeartbeatLost));
        m.reset(t);
        m.check(t);
        assert_eq!(m.fault(), None, "the old heartbeat is not held against it");
        assert_eq!(m.take_nmt(t), Some(NmtCommand::EnterPreOperational));
        let req = SdoRequest::parse(&m.poll_sdo(t).unwrap()).unwrap();
        assert_eq!(req.index, 0x1000);
    }

    #[test]
    fn an_emcy_before_the_start_does_not_stop_commissioning() {
        let mut m = master(PdoLayout::CSP);
        assert_eq!(m.take_nmt(ms(0)), Some(NmtCommand::EnterPreOperational));
        m.on_emcy_for_test(ms(1), 0x3220); // undervoltage at power-up
        assert_eq!(m.fault(), None);
        assert_eq!(m.counters().emcy, 1);
        assert!(m.poll_sdo(ms(1)).is_some());
    }

    #[test]
    fn the_mode_display_is_given_time_to_follow() {
        let mut m = master(PdoLayout::CSP);
        let mut reads = 0;
        commission(&mut m, |r| {
            let mut a = accepting_answer(r);
            if r.index == 0x6061 {
                reads += 1;
                if reads < 4 {
                    a.op = SdoResponseOp::Upload(SdoData::from_i8(0));
                }
            }
            Some(a)
        });
        assert_eq!(m.fault(), None);
        assert_eq!(m.stage(), Stage::Starting);
        assert_eq!(reads, 4);
        // One that never shows 8 is refused after the settling time.
        let mut m = master(PdoLayout::CSP);
        let (asked, t) = commission(&mut m, |r| {
            let mut a = accepting_answer(r);
            if r.index == 0x6061 {
                a.op = SdoResponseOp::Upload(SdoData::from_i8(0));
            }
            Some(a)
        });
        assert!(matches!(
            m.fault(),
            Some(DriveFault::Commissioning(CommissionFailure {
                refusal: Refusal::WrongMode(0),
                ..
            }))
        ));
        let tries = asked.iter().filter(|r| r.index == 0x6061).count();
        assert!((10..=20).contains(&tries), "{tries} reads before {t}");
    }

    #[test]
    fn a_duplicate_or_stray_answer_is_counted_not_taken() {
        let mut m = master(PdoLayout::CSP);
        assert!(m.take_nmt(ms(0)).is_some());
        let first = SdoRequest::parse(&m.poll_sdo(ms(0)).unwrap()).unwrap();
        let ack = accepting_answer(&first).emit();
        m.on_frame(ms(1), &ack);
        assert_eq!(m.stage(), Stage::Commissioning(1));
        let bad = m.counters().bad;
        m.on_frame(ms(2), &ack); // a late duplicate of the first answer
        assert_eq!(m.stage(), Stage::Commissioning(1));
        assert_eq!(m.counters().bad, bad + 1);
    }

    impl DriveMaster {
        fn on_emcy_for_test(&mut self, t: Instant, code: u16) {
            let e = Emcy {
                node: self.node,
                error_code: code,
                error_register: 1,
                vendor: [0; 5],
            };
            self.on_frame(t, &e.emit());
        }
    }
}
