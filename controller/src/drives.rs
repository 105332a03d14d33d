//! The CANopen master's view of one CiA 402 drive in cyclic synchronous position mode.
//!
//! A [`DriveMaster`] starts the node (NMT), configures it by expedited SDO (mode of operation
//! 0x6060 = 8, interpolation period 0x60C2 = the servo period), walks its power state machine
//! to *operation enabled* with the controlword, and from then on carries the target position
//! in RPDO1 every servo cycle. It reads TPDO1/TPDO2 (statusword, position and velocity
//! actual), heartbeats and EMCY, and latches the first fault it sees until reset.

use core::fmt;
use seam_can_protocol::{
    next_command, Controlword, Direction, Emcy, JointScale, Message, NmtState, NodeId, PowerState,
    Rpdo1, SdoRequest, SdoResponseOp,
};
use seam_hal::{CanFrame, Duration, Instant};

/// SDO answer timeout.
pub const SDO_TIMEOUT: Duration = Duration::from_millis(50);
/// SDO attempts before the drive counts as faulted.
pub const SDO_ATTEMPTS: u8 = 3;
/// Time allowed from start to the first heartbeat.
pub const BOOT_TIMEOUT: Duration = Duration::from_millis(1_500);
/// Time allowed for the power state machine to reach operation enabled.
pub const ENABLE_TIMEOUT: Duration = Duration::from_millis(1_000);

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
    /// An SDO was aborted with this code.
    SdoAbort(u32),
    /// An SDO went unanswered.
    SdoTimeout,
    /// The drive did not reach operation enabled in time.
    EnableTimeout,
}

impl fmt::Display for DriveFault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DriveFault::PowerFault => f.write_str("drive in fault state"),
            DriveFault::Emcy(code) => write!(f, "emergency 0x{code:04X}"),
            DriveFault::HeartbeatLost => f.write_str("heartbeat lost"),
            DriveFault::NmtState => f.write_str("drive left the operational state"),
            DriveFault::SdoAbort(code) => write!(f, "SDO aborted with 0x{code:08X}"),
            DriveFault::SdoTimeout => f.write_str("SDO unanswered"),
            DriveFault::EnableTimeout => f.write_str("drive did not enable in time"),
        }
    }
}

/// Where the master is with a drive.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    /// Waiting for the drive's first heartbeat.
    Boot,
    /// Writing SDO configuration step `n`.
    Configuring(u8),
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
    /// TPDO1 received.
    pub tpdo1: u32,
    /// Heartbeats received.
    pub heartbeats: u32,
    /// EMCY received.
    pub emcy: u32,
    /// Frames that did not decode or did not fit the drive's state.
    pub bad: u32,
}

/// The master's side of one drive.
#[derive(Clone, Debug)]
pub struct DriveMaster {
    node: NodeId,
    scale: JointScale,
    sdo_steps: [SdoRequest; 3],
    stage: Stage,
    stage_since: Instant,
    started: Instant,
    power: Option<PowerState>,
    nmt: Option<NmtState>,
    last_heartbeat: Option<Instant>,
    position: Option<f64>,
    velocity: Option<f64>,
    sdo_sent: Option<Instant>,
    sdo_attempts: u8,
    last_cw: Controlword,
    last_target: i32,
    nmt_start_due: bool,
    fault: Option<DriveFault>,
    last_emcy: Option<Emcy>,
    heartbeat_timeout: Duration,
    disabling: bool,
    counters: DriveCounters,
}

impl DriveMaster {
    /// A master for `node` with `scale` counts per unit, whose servo period is `servo_us`.
    #[must_use]
    pub fn new(
        node: NodeId,
        scale: JointScale,
        servo_us: u32,
        heartbeat_timeout: Duration,
        now: Instant,
    ) -> Self {
        let (units, exp) =
            seam_can_protocol::sdo::interpolation_period_for(servo_us).unwrap_or((4, -3));
        let [ip1, ip2] = SdoRequest::interpolation_period(node, units, exp);
        DriveMaster {
            node,
            scale,
            sdo_steps: [SdoRequest::mode_csp(node), ip1, ip2],
            stage: Stage::Boot,
            stage_since: now,
            started: now,
            power: None,
            nmt: None,
            last_heartbeat: None,
            position: None,
            velocity: None,
            sdo_sent: None,
            sdo_attempts: 0,
            last_cw: Controlword::DISABLE_VOLTAGE,
            last_target: 0,
            nmt_start_due: true,
            fault: None,
            last_emcy: None,
            heartbeat_timeout,
            disabling: false,
            counters: DriveCounters::default(),
        }
    }

    /// The node id.
    #[must_use]
    pub const fn node(&self) -> NodeId {
        self.node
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

    /// Position actual in joint units, once a TPDO1 arrived.
    #[must_use]
    pub const fn position(&self) -> Option<f64> {
        self.position
    }

    /// Velocity actual in joint units per second, once a TPDO2 arrived.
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
        self.stage == Stage::Enabled && self.fault.is_none() && !self.disabling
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

    /// `true` when this drive needs an NMT start (at boot, or after it rebooted).
    pub fn take_nmt_start(&mut self) -> bool {
        core::mem::take(&mut self.nmt_start_due)
    }

    fn set_stage(&mut self, stage: Stage, now: Instant) {
        self.stage = stage;
        self.stage_since = now;
    }

    fn latch(&mut self, fault: DriveFault) {
        if self.fault.is_none() {
            self.fault = Some(fault);
        }
    }

    /// Clears the latched fault and walks the drive to operation enabled again.
    pub fn reset(&mut self, now: Instant) {
        self.fault = None;
        let stage = match self.stage {
            Stage::Boot | Stage::Configuring(_) => Stage::Boot,
            Stage::Enabling | Stage::Enabled => Stage::Enabling,
        };
        self.set_stage(stage, now);
        self.started = now;
        self.sdo_sent = None;
        self.sdo_attempts = 0;
    }

    /// Takes a frame sent by this drive (the caller routes by node id).
    pub fn on_frame(&mut self, now: Instant, frame: &CanFrame) {
        self.counters.frames = self.counters.frames.saturating_add(1);
        let Ok(msg) = Message::parse(frame, Direction::FromNodes) else {
            self.counters.bad = self.counters.bad.saturating_add(1);
            return;
        };
        match msg {
            Message::Tpdo1(p) if p.node == self.node => {
                self.counters.tpdo1 = self.counters.tpdo1.saturating_add(1);
                self.position = Some(self.scale.from_counts(p.position_actual));
                match p.statusword.power_state() {
                    Ok(state) => {
                        self.power = Some(state);
                        if state.is_fault() && self.stage == Stage::Enabled {
                            self.latch(DriveFault::PowerFault);
                        }
                        if self.stage == Stage::Enabled
                            && state != PowerState::OperationEnabled
                            && !self.disabling
                        {
                            // Left operation enabled without a fault (quick stop by the
                            // drive, disable) unasked: it no longer follows targets.
                            self.latch(DriveFault::PowerFault);
                        }
                    }
                    Err(_) => self.counters.bad = self.counters.bad.saturating_add(1),
                }
            }
            Message::Tpdo2(p) if p.node == self.node => {
                self.velocity = Some(self.scale.velocity_from_counts(p.velocity_actual));
            }
            Message::Heartbeat(hb) if hb.node == self.node => {
                self.counters.heartbeats = self.counters.heartbeats.saturating_add(1);
                self.last_heartbeat = Some(now);
                let was = self.nmt.replace(hb.state);
                match hb.state {
                    NmtState::BootUp | NmtState::PreOperational => {
                        if matches!(self.stage, Stage::Enabling | Stage::Enabled)
                            && was == Some(NmtState::Operational)
                        {
                            self.latch(DriveFault::NmtState);
                        }
                        self.nmt_start_due = true;
                        if self.stage == Stage::Boot {
                            self.set_stage(Stage::Configuring(0), now);
                        }
                    }
                    NmtState::Operational => {
                        if self.stage == Stage::Boot {
                            self.set_stage(Stage::Configuring(0), now);
                        }
                    }
                    NmtState::Stopped => {
                        if self.stage == Stage::Enabled {
                            self.latch(DriveFault::NmtState);
                        }
                    }
                }
            }
            Message::Emcy(e) if e.node == self.node => {
                self.counters.emcy = self.counters.emcy.saturating_add(1);
                self.last_emcy = Some(e);
                if !e.is_reset() {
                    self.latch(DriveFault::Emcy(e.error_code));
                }
            }
            Message::SdoResponse(r) if r.node == self.node => {
                let Stage::Configuring(step) = self.stage else {
                    self.counters.bad = self.counters.bad.saturating_add(1);
                    return;
                };
                let Some(req) = self.sdo_steps.get(usize::from(step)) else {
                    return;
                };
                if !r.answers(req) {
                    self.counters.bad = self.counters.bad.saturating_add(1);
                    return;
                }
                match r.op {
                    SdoResponseOp::Abort(code) => self.latch(DriveFault::SdoAbort(code)),
                    _ => {
                        self.sdo_sent = None;
                        self.sdo_attempts = 0;
                        let next = step + 1;
                        if usize::from(next) >= self.sdo_steps.len() {
                            self.set_stage(Stage::Enabling, now);
                        } else {
                            self.set_stage(Stage::Configuring(next), now);
                        }
                    }
                }
            }
            _ => self.counters.bad = self.counters.bad.saturating_add(1),
        }
    }

    /// Checks timeouts at `now`.
    pub fn check(&mut self, now: Instant) {
        match self.last_heartbeat {
            Some(t) if now - t > self.heartbeat_timeout => self.latch(DriveFault::HeartbeatLost),
            None if now - self.started > BOOT_TIMEOUT => self.latch(DriveFault::HeartbeatLost),
            _ => {}
        }
        if self.stage == Stage::Enabling && now - self.stage_since > ENABLE_TIMEOUT {
            self.latch(DriveFault::EnableTimeout);
        }
        if self.power == Some(PowerState::OperationEnabled)
            && self.stage == Stage::Enabling
            && self.fault.is_none()
        {
            self.set_stage(Stage::Enabled, now);
        }
    }

    /// The configuration SDO to send now, if any (first try or retry).
    pub fn poll_sdo(&mut self, now: Instant) -> Option<CanFrame> {
        let Stage::Configuring(step) = self.stage else {
            return None;
        };
        if self.fault.is_some() {
            return None;
        }
        if let Some(sent) = self.sdo_sent {
            if now - sent < SDO_TIMEOUT {
                return None;
            }
            if self.sdo_attempts >= SDO_ATTEMPTS {
                self.latch(DriveFault::SdoTimeout);
                return None;
            }
        }
        let req = self.sdo_steps.get(usize::from(step))?;
        self.sdo_sent = Some(now);
        self.sdo_attempts = self.sdo_attempts.saturating_add(1);
        Some(req.emit())
    }

    /// The RPDO1 for this cycle: the controlword the stage calls for and the target.
    ///
    /// `quick_stop` asks the drive for its own quick stop. Before the drive is configured
    /// and operational nothing is sent (PDOs are not valid then).
    pub fn rpdo(&mut self, target: f64, quick_stop: bool) -> Option<CanFrame> {
        if matches!(self.stage, Stage::Boot | Stage::Configuring(_))
            || self.nmt != Some(NmtState::Operational)
        {
            return None;
        }
        let cw = if self.disabling {
            seam_can_protocol::disable_command(self.power.unwrap_or(PowerState::SwitchOnDisabled))
        } else if quick_stop {
            seam_can_protocol::quick_stop(self.power.unwrap_or(PowerState::SwitchOnDisabled))
        } else if self.fault.is_some() && self.stage == Stage::Enabled {
            // Latched fault on an enabled drive: keep holding the (stopping) target.
            Controlword::ENABLE_OPERATION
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
        let frame = Rpdo1 {
            node: self.node,
            controlword: cw,
            target_position: self.last_target,
        }
        .emit();
        Some(frame)
    }
}
