//! A simulated CiA 402 servo drive in cyclic synchronous position mode.
//!
//! The drive speaks the default seam mapping (see the crate README): NMT, SYNC, heartbeat,
//! EMCY, expedited SDO, RPDO1 (controlword + target position), TPDO1 (statusword + position
//! actual) and TPDO2 (velocity actual). It runs outside a [`crate::SimWorld`] as well: feed
//! it frames with [`Cia402Drive::handle`], call [`Cia402Drive::poll`] at
//! [`Cia402Drive::next_deadline`], and put what it hands to `tx` on any bus.
//!
//! **An independent oracle.** The drive encodes and decodes its frames by hand, from the
//! COB-IDs and byte layouts of `docs/design.md` §4 (`0x180 + node`, `0x600 + node`, the
//! statusword bits), and does not use `seam-can-protocol`, the master's codecs: a mistake in
//! those codecs shows up as a drive that does not follow, instead of being made twice and
//! cancelling out. The DBC cross-check (`tools/dbc_check.py`) is a third reading of the same
//! layouts.

use embedded_can::Frame;
use seam_hal::can::CanFrame;
use seam_hal::{Duration, Instant};
use std::vec::Vec;

use crate::node::SimNode;
use crate::plant::{Plant, PlantConfig, PositionLoop};

/// EMCY error code: following error.
pub const EMCY_FOLLOWING_ERROR: u16 = 0x8611;
/// EMCY error code: over-temperature of the device.
pub const EMCY_OVER_TEMPERATURE: u16 = 0x4310;
/// EMCY error code: position encoder lost.
pub const EMCY_ENCODER_LOSS: u16 = 0x7305;
/// CiA 301 device type of a CiA 402 servo drive (0x1000).
pub const DEVICE_TYPE: u32 = 0x0002_0192;

/// SDO abort: command specifier not valid or unknown.
pub const ABORT_COMMAND: u32 = 0x0504_0001;
/// SDO abort: object does not exist.
pub const ABORT_NO_OBJECT: u32 = 0x0602_0000;
/// SDO abort: sub-index does not exist.
pub const ABORT_NO_SUBINDEX: u32 = 0x0609_0011;
/// SDO abort: attempt to write a read-only object.
pub const ABORT_READ_ONLY: u32 = 0x0601_0002;
/// SDO abort: data type length does not match.
pub const ABORT_LENGTH: u32 = 0x0607_0010;
/// SDO abort: value range exceeded.
pub const ABORT_VALUE_RANGE: u32 = 0x0609_0030;

/// Interval of the drive's internal monitoring (following error, quick-stop ramp) while the
/// power stage is on.
const MONITOR_PERIOD: Duration = Duration::from_micros(1_000);

/// CANopen NMT state of the drive.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NmtState {
    /// Not yet powered up (before the configured boot time).
    Initialising,
    /// SDO and NMT work, PDOs do not.
    PreOperational,
    /// PDOs exchanged.
    Operational,
    /// Only NMT and heartbeat.
    Stopped,
}

impl NmtState {
    /// The heartbeat byte for this state.
    #[must_use]
    pub fn heartbeat_byte(self) -> u8 {
        match self {
            NmtState::Initialising => 0,
            NmtState::Stopped => 4,
            NmtState::Operational => 5,
            NmtState::PreOperational => 127,
        }
    }
}

/// CiA 402 power state machine state.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PowerState {
    /// Initialising; no communication of the state yet.
    NotReadyToSwitchOn,
    /// Power stage off, waiting for shutdown (0x06).
    SwitchOnDisabled,
    /// Waiting for switch on (0x07).
    ReadyToSwitchOn,
    /// Power stage ready, motor not controlled; waiting for enable operation (0x0F).
    SwitchedOn,
    /// The position loop runs.
    OperationEnabled,
    /// Decelerating on the quick-stop ramp; then switch-on disabled.
    QuickStopActive,
    /// A fault stopped the drive; a fault reset (rising bit 7) leaves it once the cause is gone.
    Fault,
}

impl PowerState {
    /// The state bits of the statusword (bits 0–3, 5, 6; bit 4 "voltage enabled").
    #[must_use]
    pub fn statusword_bits(self) -> u16 {
        match self {
            PowerState::NotReadyToSwitchOn => 0x0000,
            PowerState::SwitchOnDisabled => 0x0040,
            PowerState::ReadyToSwitchOn => 0x0021,
            PowerState::SwitchedOn => 0x0033,
            PowerState::OperationEnabled => 0x0037,
            PowerState::QuickStopActive => 0x0017,
            PowerState::Fault => 0x0008,
        }
    }
}

/// Configuration of one simulated drive.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DriveConfig {
    /// CANopen node id, 1–127.
    pub node_id: u8,
    /// Encoder counts per joint unit.
    pub counts_per_unit: f64,
    /// The mechanics.
    pub plant: PlantConfig,
    /// The position loop.
    pub gains: PositionLoop,
    /// Largest allowed |reference − actual| in operation enabled, in units (0x6065); zero or
    /// less disables the check.
    pub following_error_window: f64,
    /// Heartbeat producer period (0x1017); zero disables the heartbeat.
    pub heartbeat_period: Duration,
    /// When the drive powers up and sends its boot-up message.
    pub boot_time: Instant,
    /// Time from receiving a SYNC to sending TPDO1 and TPDO2.
    pub sync_response_delay: Duration,
    /// Plant integration step.
    pub step: Duration,
    /// Deceleration of the quick-stop ramp (unit/s²).
    pub quick_stop_deceleration: f64,
    /// Position of the axis at power-up (unit).
    pub initial_position: f64,
}

impl DriveConfig {
    /// Defaults for node `node_id`: 10,000 counts per unit, the default plant and cascade,
    /// following-error window 0.1 unit, heartbeat 100 ms, boot at time zero, SYNC → TPDO
    /// 50 µs, 100 µs plant step, quick stop at 50 unit/s².
    #[must_use]
    pub fn new(node_id: u8) -> Self {
        DriveConfig {
            node_id,
            counts_per_unit: 10_000.0,
            plant: PlantConfig::default(),
            gains: PositionLoop::default(),
            following_error_window: 0.1,
            heartbeat_period: Duration::from_millis(100),
            boot_time: Instant::ZERO,
            sync_response_delay: Duration::from_micros(50),
            step: Duration::from_micros(100),
            quick_stop_deceleration: 50.0,
            initial_position: 0.0,
        }
    }
}

/// A fault condition that can be injected into a drive.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InjectedFault {
    /// The device is too hot (EMCY 0x4310): fault, resettable once cooled down.
    OverTemperature,
    /// The encoder signal is lost (EMCY 0x7305): position actual freezes; fault, resettable
    /// once the encoder is back.
    EncoderLoss,
    /// The heartbeat producer stops while everything else keeps working (a firmware task
    /// hung): only a heartbeat consumer notices. Only restoring it ends this.
    HeartbeatStop,
    /// The node goes silent: it neither sends nor receives (no heartbeat, no PDO, no SDO),
    /// while its power stage keeps doing what it did. Only restoring it ends this.
    Silent,
}

/// One interpolation segment of the CSP reference.
#[derive(Clone, Copy, Debug)]
struct Segment {
    from: f64,
    to: f64,
    start: Instant,
    duration: Duration,
}

impl Segment {
    fn hold(x: f64, t: Instant) -> Self {
        Segment {
            from: x,
            to: x,
            start: t,
            duration: Duration::from_micros(1),
        }
    }

    fn at(&self, t: Instant) -> (f64, f64) {
        let d = self.duration.as_secs_f64().max(1e-6);
        let s = ((t - self.start).as_secs_f64() / d).clamp(0.0, 1.0);
        let v = if s < 1.0 {
            (self.to - self.from) / d
        } else {
            0.0
        };
        (self.from + (self.to - self.from) * s, v)
    }
}

/// A simulated CiA 402 drive (CSP) with its plant.
#[derive(Clone, Debug)]
pub struct Cia402Drive {
    cfg: DriveConfig,
    nmt: NmtState,
    power: PowerState,
    controlword: u16,
    mode: i8,
    plant: Plant,
    plant_time: Instant,
    /// Reference in operation enabled (CSP interpolation or quick-stop ramp).
    segment: Segment,
    /// Quick-stop ramp: reference position and velocity.
    ramp: Option<(f64, f64)>,
    latched_target: Option<i32>,
    latched_controlword: Option<u16>,
    last_sync: Option<Instant>,
    sync_period: Duration,
    interpolation: Option<(u8, i8)>,
    heartbeat_period: Duration,
    next_heartbeat: Option<Instant>,
    next_monitor: Option<Instant>,
    tpdo_due: Option<(Instant, u16, i32, i32)>,
    fault_code: Option<u16>,
    over_temperature: bool,
    encoder_lost: Option<f64>,
    silent: bool,
    heartbeat_stopped: bool,
    outbox: Vec<CanFrame>,
}

fn frame(id: u16, data: &[u8]) -> Option<CanFrame> {
    CanFrame::new_standard(id, data)
}

impl Cia402Drive {
    /// A drive that powers up at `cfg.boot_time`.
    #[must_use]
    pub fn new(cfg: DriveConfig) -> Self {
        Cia402Drive {
            cfg,
            nmt: NmtState::Initialising,
            power: PowerState::NotReadyToSwitchOn,
            controlword: 0,
            mode: 0,
            plant: Plant::at(cfg.initial_position),
            plant_time: cfg.boot_time,
            segment: Segment::hold(cfg.initial_position, cfg.boot_time),
            ramp: None,
            latched_target: None,
            latched_controlword: None,
            last_sync: None,
            sync_period: Duration::from_millis(4),
            interpolation: None,
            heartbeat_period: cfg.heartbeat_period,
            next_heartbeat: None,
            next_monitor: None,
            tpdo_due: None,
            fault_code: None,
            over_temperature: false,
            encoder_lost: None,
            silent: false,
            heartbeat_stopped: false,
            outbox: Vec::new(),
        }
    }

    /// The configuration.
    #[must_use]
    pub fn config(&self) -> &DriveConfig {
        &self.cfg
    }

    /// True position of the axis (unit).
    #[must_use]
    pub fn position(&self) -> f64 {
        self.plant.position
    }

    /// True velocity (unit/s).
    #[must_use]
    pub fn velocity(&self) -> f64 {
        self.plant.velocity
    }

    /// Motor torque in the last plant step (N·m).
    #[must_use]
    pub fn torque(&self) -> f64 {
        self.plant.torque
    }

    /// The full plant state.
    #[must_use]
    pub fn plant(&self) -> &Plant {
        &self.plant
    }

    /// The power state.
    #[must_use]
    pub fn power_state(&self) -> PowerState {
        self.power
    }

    /// The NMT state.
    #[must_use]
    pub fn nmt_state(&self) -> NmtState {
        self.nmt
    }

    /// Mode of operation (0x6061): 8 once CSP was selected.
    #[must_use]
    pub fn mode(&self) -> i8 {
        self.mode
    }

    /// The error code of the fault in force, if any.
    #[must_use]
    pub fn fault_code(&self) -> Option<u16> {
        self.fault_code
    }

    /// The position the loop is tracking right now (unit).
    #[must_use]
    pub fn reference_position(&self) -> f64 {
        self.reference(self.plant_time)
            .map_or(self.plant.position, |r| r.0)
    }

    /// Measured interval between the last two SYNCs.
    #[must_use]
    pub fn sync_period(&self) -> Duration {
        self.sync_period
    }

    /// The statusword (0x6041).
    #[must_use]
    pub fn statusword(&self) -> u16 {
        let mut sw = self.power.statusword_bits();
        if self.nmt != NmtState::Initialising {
            sw |= 0x0200; // remote
        }
        if self.power == PowerState::OperationEnabled && self.mode == 8 {
            sw |= 0x1000; // CSP: target position followed
        }
        if self.fault_code == Some(EMCY_FOLLOWING_ERROR) {
            sw |= 0x2000; // following error
        }
        if self.over_temperature {
            sw |= 0x0080; // warning
        }
        sw
    }

    /// Position actual (0x6064) in counts; frozen while the encoder is lost.
    #[must_use]
    pub fn position_actual(&self) -> i32 {
        self.to_counts(self.encoder_lost.unwrap_or(self.plant.position))
    }

    /// Velocity actual (0x606C) in counts per second.
    #[must_use]
    pub fn velocity_actual(&self) -> i32 {
        if self.encoder_lost.is_some() {
            0
        } else {
            self.to_counts(self.plant.velocity)
        }
    }

    /// Applies an external load torque (N·m) to the axis, e.g. to block it.
    pub fn set_external_torque(&mut self, torque: f64) {
        self.plant.external_torque = torque;
    }

    /// Injects a fault condition at `now` (the plant is first brought up to `now`).
    pub fn inject(&mut self, now: Instant, fault: InjectedFault) {
        self.advance(now);
        match fault {
            InjectedFault::OverTemperature => {
                self.over_temperature = true;
                self.enter_fault(EMCY_OVER_TEMPERATURE);
            }
            InjectedFault::EncoderLoss => {
                if self.encoder_lost.is_none() {
                    self.encoder_lost = Some(self.plant.position);
                }
                self.enter_fault(EMCY_ENCODER_LOSS);
            }
            InjectedFault::Silent => self.silent = true,
            InjectedFault::HeartbeatStop => self.heartbeat_stopped = true,
        }
    }

    /// Removes the physical cause of an injected fault (cooled down, encoder reconnected,
    /// communication restored). A latched drive fault still needs a fault reset.
    pub fn clear(&mut self, now: Instant, fault: InjectedFault) {
        self.advance(now);
        match fault {
            InjectedFault::OverTemperature => self.over_temperature = false,
            InjectedFault::EncoderLoss => self.encoder_lost = None,
            InjectedFault::Silent | InjectedFault::HeartbeatStop => {
                if fault == InjectedFault::Silent {
                    self.silent = false;
                } else {
                    self.heartbeat_stopped = false;
                }
                if self.nmt != NmtState::Initialising && self.heartbeat_period.as_micros() > 0 {
                    self.next_heartbeat = Some(now);
                }
            }
        }
    }

    /// `true` while the node is silent.
    #[must_use]
    pub fn is_silent(&self) -> bool {
        self.silent
    }

    /// Integrates the plant up to `now` (to the last whole step) without communicating, so
    /// that the true state can be read at `now`. Anything this produces (an EMCY after a
    /// following error) goes out at the next [`Cia402Drive::poll`], which
    /// [`Cia402Drive::next_deadline`] then asks for at once.
    pub fn advance_to(&mut self, now: Instant) {
        self.advance(now);
    }

    /// Processes a frame received at `now`; replies go to `tx`.
    pub fn handle(&mut self, now: Instant, frame: &CanFrame, tx: &mut dyn FnMut(CanFrame)) {
        self.advance(now);
        if self.nmt != NmtState::Initialising && !self.silent && !frame.is_remote_frame() {
            if let Some(id) = frame.standard_id() {
                self.dispatch(now, id, frame.data());
            }
        }
        self.flush(tx);
    }

    /// Does what is due at `now` (boot-up, heartbeat, delayed TPDOs, monitoring).
    pub fn poll(&mut self, now: Instant, tx: &mut dyn FnMut(CanFrame)) {
        self.advance(now);
        if self.nmt == NmtState::Initialising && now >= self.cfg.boot_time {
            self.boot(now);
        }
        if let Some((t, sw, pos, vel)) = self.tpdo_due {
            if t <= now {
                self.tpdo_due = None;
                self.send_tpdos(sw, pos, vel);
            }
        }
        if let Some(t) = self.next_heartbeat {
            if t <= now {
                if !self.heartbeat_stopped {
                    let id = 0x700 + u16::from(self.cfg.node_id);
                    self.send(id, &[self.nmt.heartbeat_byte()]);
                }
                self.next_heartbeat = (self.heartbeat_period.as_micros() > 0)
                    .then(|| t + self.heartbeat_period)
                    .map(|n| {
                        if n <= now {
                            now + self.heartbeat_period
                        } else {
                            n
                        }
                    });
            }
        }
        if self.next_monitor.is_some_and(|t| t <= now) {
            self.next_monitor = None;
        }
        if self.next_monitor.is_none() && self.power_stage_on() {
            self.next_monitor = Some(now + MONITOR_PERIOD);
        }
        self.flush(tx);
    }

    /// When [`Cia402Drive::poll`] is next needed.
    #[must_use]
    pub fn next_deadline(&self) -> Option<Instant> {
        if self.nmt == NmtState::Initialising {
            return Some(self.cfg.boot_time);
        }
        if !self.outbox.is_empty() {
            return Some(self.plant_time);
        }
        let monitor = if self.power_stage_on() {
            Some(self.next_monitor.unwrap_or(self.plant_time))
        } else {
            None
        };
        let comm = if self.silent {
            [None, None]
        } else {
            [self.next_heartbeat, self.tpdo_due.map(|d| d.0)]
        };
        comm.into_iter().chain([monitor]).flatten().min()
    }

    fn power_stage_on(&self) -> bool {
        matches!(
            self.power,
            PowerState::OperationEnabled | PowerState::QuickStopActive
        )
    }

    fn to_counts(&self, units: f64) -> i32 {
        let c = (units * self.cfg.counts_per_unit).round();
        c.clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32
    }

    fn to_units(&self, counts: i32) -> f64 {
        if self.cfg.counts_per_unit == 0.0 {
            0.0
        } else {
            f64::from(counts) / self.cfg.counts_per_unit
        }
    }

    fn send(&mut self, id: u16, data: &[u8]) {
        if self.silent {
            return;
        }
        if let Some(f) = frame(id, data) {
            self.outbox.push(f);
        }
    }

    fn flush(&mut self, tx: &mut dyn FnMut(CanFrame)) {
        for f in self.outbox.drain(..) {
            tx(f);
        }
    }

    fn boot(&mut self, now: Instant) {
        self.nmt = NmtState::PreOperational;
        if self.power == PowerState::NotReadyToSwitchOn {
            self.power = if self.fault_code.is_some() {
                PowerState::Fault
            } else {
                PowerState::SwitchOnDisabled
            };
        }
        self.tpdo_due = None;
        self.latched_target = None;
        self.latched_controlword = None;
        let id = 0x700 + u16::from(self.cfg.node_id);
        self.send(id, &[0x00]);
        self.next_heartbeat =
            (self.heartbeat_period.as_micros() > 0).then(|| now + self.heartbeat_period);
    }

    /// The reference at `t`, or `None` when the motor is not controlled.
    fn reference(&self, t: Instant) -> Option<(f64, f64)> {
        match self.power {
            PowerState::OperationEnabled => Some(self.segment.at(t)),
            PowerState::QuickStopActive => self.ramp,
            _ => None,
        }
    }

    /// Integrates the plant up to `now` in fixed steps, monitoring as it goes.
    fn advance(&mut self, now: Instant) {
        let step = if self.cfg.step.as_micros() > 0 {
            self.cfg.step
        } else {
            Duration::from_micros(100)
        };
        let dt = step.as_secs_f64();
        while self.plant_time + step <= now {
            // A sampled controller: the reference at the start of the step.
            let reference = self.reference(self.plant_time);
            self.plant
                .step(&self.cfg.plant, &self.cfg.gains, dt, reference);
            self.plant_time += step;
            if self.power == PowerState::QuickStopActive {
                self.ramp_step(dt);
            }
            if self.power == PowerState::OperationEnabled {
                if let Some((x_ref, _)) = self.reference(self.plant_time) {
                    let window = self.cfg.following_error_window;
                    if window > 0.0 && (x_ref - self.plant.position).abs() > window {
                        self.enter_fault(EMCY_FOLLOWING_ERROR);
                    }
                }
            }
        }
    }

    fn ramp_step(&mut self, dt: f64) {
        let a = self.cfg.quick_stop_deceleration.abs().max(1e-9);
        if let Some((x, v)) = self.ramp {
            let dv = a * dt;
            let v_next = if v > dv {
                v - dv
            } else if v < -dv {
                v + dv
            } else {
                0.0
            };
            let x_next = x + 0.5 * (v + v_next) * dt;
            self.ramp = Some((x_next, v_next));
            if v_next == 0.0
                && self.plant.velocity.abs() < 0.01 * self.cfg.plant.velocity_limit.abs().max(1e-6)
            {
                self.ramp = None;
                self.power = PowerState::SwitchOnDisabled;
            }
        }
    }

    fn enter_fault(&mut self, code: u16) {
        if self.power == PowerState::Fault && self.fault_code == Some(code) {
            return;
        }
        self.power = PowerState::Fault;
        self.fault_code = Some(code);
        self.ramp = None;
        self.emcy(code);
    }

    fn emcy(&mut self, code: u16) {
        if !matches!(self.nmt, NmtState::PreOperational | NmtState::Operational) {
            return;
        }
        let register = match code {
            0 => 0x00,
            EMCY_OVER_TEMPERATURE => 0x09,
            EMCY_FOLLOWING_ERROR => 0x21,
            _ => 0x01,
        };
        let [lo, hi] = code.to_le_bytes();
        let id = 0x080 + u16::from(self.cfg.node_id);
        self.send(id, &[lo, hi, register, 0, 0, 0, 0, 0]);
    }

    fn dispatch(&mut self, now: Instant, id: u16, data: &[u8]) {
        let node = u16::from(self.cfg.node_id);
        match id {
            0x000 => self.nmt_command(now, data),
            0x080 => self.sync(now),
            _ if id == 0x200 + node && self.nmt == NmtState::Operational => {
                if let (Some(&[c0, c1]), Some(&[t0, t1, t2, t3])) = (
                    data.get(0..2).and_then(|s| <&[u8; 2]>::try_from(s).ok()),
                    data.get(2..6).and_then(|s| <&[u8; 4]>::try_from(s).ok()),
                ) {
                    // Synchronous RPDO: applied at the next SYNC.
                    self.latched_controlword = Some(u16::from_le_bytes([c0, c1]));
                    self.latched_target = Some(i32::from_le_bytes([t0, t1, t2, t3]));
                }
            }
            _ if id == 0x600 + node
                && matches!(self.nmt, NmtState::PreOperational | NmtState::Operational) =>
            {
                self.sdo(now, data);
            }
            _ => {}
        }
    }

    fn nmt_command(&mut self, now: Instant, data: &[u8]) {
        let (Some(&cmd), Some(&target)) = (data.first(), data.get(1)) else {
            return;
        };
        if target != 0 && target != self.cfg.node_id {
            return;
        }
        match cmd {
            1 => self.nmt = NmtState::Operational,
            2 => self.nmt = NmtState::Stopped,
            128 => self.nmt = NmtState::PreOperational,
            129 => {
                // Reset application: the power stage and the objects come back to defaults.
                self.power = if self.over_temperature || self.encoder_lost.is_some() {
                    PowerState::Fault
                } else {
                    self.fault_code = None;
                    PowerState::SwitchOnDisabled
                };
                self.controlword = 0;
                self.mode = 0;
                self.interpolation = None;
                self.heartbeat_period = self.cfg.heartbeat_period;
                self.ramp = None;
                self.boot(now);
            }
            130 => self.boot(now),
            _ => {}
        }
    }

    fn sync(&mut self, now: Instant) {
        if let Some(prev) = self.last_sync {
            let d = now - prev;
            if d.as_micros() > 0 {
                self.sync_period = d;
            }
        }
        self.last_sync = Some(now);
        if self.nmt != NmtState::Operational {
            return;
        }
        if let Some(cw) = self.latched_controlword.take() {
            self.apply_controlword(now, cw);
        }
        let target = self.latched_target.take();
        if self.power == PowerState::OperationEnabled && self.mode == 8 {
            if let Some(target) = target {
                let (from, _) = self.segment.at(now);
                self.segment = Segment {
                    from,
                    to: self.to_units(target),
                    start: now,
                    duration: self.interpolation_period(),
                };
            }
        }
        let sample = (
            self.statusword(),
            self.position_actual(),
            self.velocity_actual(),
        );
        if self.cfg.sync_response_delay.as_micros() <= 0 {
            self.send_tpdos(sample.0, sample.1, sample.2);
        } else {
            self.tpdo_due = Some((
                now + self.cfg.sync_response_delay,
                sample.0,
                sample.1,
                sample.2,
            ));
        }
    }

    fn interpolation_period(&self) -> Duration {
        match self.interpolation {
            Some((value, index)) if value > 0 && (-6..=0).contains(&index) => {
                let scale = 10i64.pow(u32::from((6 + index) as u8));
                Duration::from_micros(i64::from(value) * scale)
            }
            _ => self.sync_period,
        }
    }

    fn send_tpdos(&mut self, sw: u16, pos: i32, vel: i32) {
        if self.nmt != NmtState::Operational {
            return;
        }
        let node = u16::from(self.cfg.node_id);
        let [s0, s1] = sw.to_le_bytes();
        let [p0, p1, p2, p3] = pos.to_le_bytes();
        self.send(0x180 + node, &[s0, s1, p0, p1, p2, p3]);
        self.send(0x280 + node, &vel.to_le_bytes());
    }

    /// The CiA 402 device control state machine.
    fn apply_controlword(&mut self, now: Instant, cw: u16) {
        let previous = self.controlword;
        self.controlword = cw;
        let reset_edge = cw & 0x80 != 0 && previous & 0x80 == 0;
        use PowerState::*;
        if self.power == Fault {
            if reset_edge && !self.over_temperature && self.encoder_lost.is_none() {
                self.power = SwitchOnDisabled;
                self.fault_code = None;
                self.emcy(0);
            }
            return;
        }
        if cw & 0x80 != 0 {
            return; // fault reset bit set: no transition command
        }
        let disable_voltage = cw & 0x02 == 0;
        let quick_stop = cw & 0x06 == 0x02;
        let shutdown = cw & 0x07 == 0x06;
        let switch_on = cw & 0x0F == 0x07;
        let enable = cw & 0x0F == 0x0F;
        let next = match self.power {
            NotReadyToSwitchOn => NotReadyToSwitchOn,
            SwitchOnDisabled if shutdown => ReadyToSwitchOn,
            SwitchOnDisabled => SwitchOnDisabled,
            ReadyToSwitchOn if switch_on => SwitchedOn,
            ReadyToSwitchOn if enable => OperationEnabled,
            ReadyToSwitchOn if disable_voltage || quick_stop => SwitchOnDisabled,
            ReadyToSwitchOn => ReadyToSwitchOn,
            SwitchedOn if enable => OperationEnabled,
            SwitchedOn if shutdown => ReadyToSwitchOn,
            SwitchedOn if disable_voltage || quick_stop => SwitchOnDisabled,
            SwitchedOn => SwitchedOn,
            OperationEnabled if switch_on => SwitchedOn,
            OperationEnabled if shutdown => ReadyToSwitchOn,
            OperationEnabled if disable_voltage => SwitchOnDisabled,
            OperationEnabled if quick_stop => QuickStopActive,
            OperationEnabled => OperationEnabled,
            QuickStopActive if disable_voltage => SwitchOnDisabled,
            QuickStopActive => QuickStopActive,
            Fault => Fault,
        };
        if next == OperationEnabled && self.power != OperationEnabled {
            // Take over from where the axis stands: no jump on enable.
            self.segment = Segment::hold(self.plant.position, now);
        }
        if next == QuickStopActive && self.power != QuickStopActive {
            // The ramp starts from the reference position at the actual speed.
            let (x, _) = self.segment.at(now);
            self.ramp = Some((x, self.plant.velocity));
        }
        if next != QuickStopActive {
            self.ramp = None;
        }
        self.power = next;
        if self.power_stage_on() && self.next_monitor.is_none() {
            self.next_monitor = Some(now + MONITOR_PERIOD);
        }
    }

    fn sdo(&mut self, now: Instant, data: &[u8]) {
        let (Some(&cmd), Some(&i0), Some(&i1), Some(&sub)) =
            (data.first(), data.get(1), data.get(2), data.get(3))
        else {
            return;
        };
        let index = u16::from_le_bytes([i0, i1]);
        let mut payload = [0u8; 4];
        for (dst, src) in payload.iter_mut().zip(data.iter().skip(4)) {
            *dst = *src;
        }
        let node = u16::from(self.cfg.node_id);
        let reply = match cmd & 0xE0 {
            0x20 if cmd & 0x02 != 0 => {
                let size = (cmd & 0x01 != 0).then(|| 4 - usize::from((cmd >> 2) & 0x03));
                match self.sdo_write(now, index, sub, payload, size) {
                    Ok(()) => [0x60, i0, i1, sub, 0, 0, 0, 0],
                    Err(code) => abort(i0, i1, sub, code),
                }
            }
            0x40 => match self.sdo_read(index, sub) {
                Ok((value, size)) => {
                    let n = 4 - size.clamp(1, 4);
                    let [v0, v1, v2, v3] = value.to_le_bytes();
                    [0x43 | ((n as u8) << 2), i0, i1, sub, v0, v1, v2, v3]
                }
                Err(code) => abort(i0, i1, sub, code),
            },
            0x80 => return, // abort from the client
            _ => abort(i0, i1, sub, ABORT_COMMAND),
        };
        self.send(0x580 + node, &reply);
    }

    /// Reads an object: (value as u32 little-endian bits, size in bytes).
    fn sdo_read(&self, index: u16, sub: u8) -> Result<(u32, usize), u32> {
        let (value, size) = match (index, sub) {
            (0x1000, 0) => (DEVICE_TYPE, 4),
            (0x1017, 0) => {
                let ms = self.heartbeat_period.as_micros() / 1000;
                (u32::from(u16::try_from(ms).unwrap_or(u16::MAX)), 2)
            }
            (0x6040, 0) => (u32::from(self.controlword), 2),
            (0x6041, 0) => (u32::from(self.statusword()), 2),
            (0x6060 | 0x6061, 0) => (u32::from(self.mode as u8), 1),
            (0x6064, 0) => (self.position_actual() as u32, 4),
            (0x606C, 0) => (self.velocity_actual() as u32, 4),
            (0x607A, 0) => (self.to_counts(self.segment.to) as u32, 4),
            (0x6065, 0) => {
                let w = self.cfg.following_error_window * self.cfg.counts_per_unit;
                (w.round().clamp(0.0, f64::from(u32::MAX)) as u32, 4)
            }
            (0x60C2, 0) => (2, 1),
            (0x60C2, 1) => (u32::from(self.interpolation.map_or(0, |i| i.0)), 1),
            (0x60C2, 2) => (u32::from(self.interpolation.map_or(-3i8, |i| i.1) as u8), 1),
            (
                0x1000 | 0x1017 | 0x6040 | 0x6041 | 0x6060 | 0x6061 | 0x6064 | 0x606C | 0x607A
                | 0x6065 | 0x60C2,
                _,
            ) => return Err(ABORT_NO_SUBINDEX),
            _ => return Err(ABORT_NO_OBJECT),
        };
        Ok((value, size))
    }

    fn sdo_write(
        &mut self,
        now: Instant,
        index: u16,
        sub: u8,
        payload: [u8; 4],
        size: Option<usize>,
    ) -> Result<(), u32> {
        let (_, expected) = self.sdo_read(index, sub)?;
        if size.is_some_and(|s| s != expected) {
            return Err(ABORT_LENGTH);
        }
        let [b0, b1, b2, b3] = payload;
        let u16v = u16::from_le_bytes([b0, b1]);
        match (index, sub) {
            (0x6040, 0) => self.apply_controlword(now, u16v),
            (0x6060, 0) => {
                if b0 as i8 != 8 {
                    return Err(ABORT_VALUE_RANGE);
                }
                self.mode = 8;
            }
            (0x1017, 0) => {
                self.heartbeat_period = Duration::from_millis(i64::from(u16v));
                self.next_heartbeat = (u16v != 0).then(|| now + self.heartbeat_period);
            }
            (0x607A, 0) => self.latched_target = Some(i32::from_le_bytes([b0, b1, b2, b3])),
            (0x6065, 0) => {
                let counts = u32::from_le_bytes([b0, b1, b2, b3]);
                if self.cfg.counts_per_unit > 0.0 {
                    self.cfg.following_error_window = f64::from(counts) / self.cfg.counts_per_unit;
                }
            }
            (0x60C2, 1) => {
                let index = self.interpolation.map_or(-3, |i| i.1);
                self.interpolation = Some((b0, index));
            }
            (0x60C2, 2) => {
                let idx = b0 as i8;
                if !(-6..=0).contains(&idx) {
                    return Err(ABORT_VALUE_RANGE);
                }
                let value = self.interpolation.map_or(0, |i| i.0);
                self.interpolation = Some((value, idx));
            }
            _ => return Err(ABORT_READ_ONLY),
        }
        Ok(())
    }
}

fn abort(i0: u8, i1: u8, sub: u8, code: u32) -> [u8; 8] {
    let [c0, c1, c2, c3] = code.to_le_bytes();
    [0x80, i0, i1, sub, c0, c1, c2, c3]
}

impl SimNode for Cia402Drive {
    fn handle(&mut self, now: Instant, frame: &CanFrame, tx: &mut dyn FnMut(CanFrame)) {
        Cia402Drive::handle(self, now, frame, tx);
    }

    fn poll(&mut self, now: Instant, tx: &mut dyn FnMut(CanFrame)) {
        Cia402Drive::poll(self, now, tx);
    }

    fn next_deadline(&self) -> Option<Instant> {
        Cia402Drive::next_deadline(self)
    }

    fn advance(&mut self, now: Instant) {
        Cia402Drive::advance_to(self, now);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fr(text: &str) -> CanFrame {
        text.parse().unwrap()
    }

    fn ms(t: u64) -> Instant {
        Instant::from_millis(t)
    }

    fn handle(d: &mut Cia402Drive, now: Instant, text: &str) -> Vec<String> {
        let mut out = Vec::new();
        d.handle(now, &fr(text), &mut |f| out.push(f.to_string()));
        out
    }

    fn poll(d: &mut Cia402Drive, now: Instant) -> Vec<String> {
        let mut out = Vec::new();
        d.poll(now, &mut |f| out.push(f.to_string()));
        out
    }

    fn booted() -> Cia402Drive {
        let mut d = Cia402Drive::new(DriveConfig::new(1));
        assert_eq!(poll(&mut d, ms(0)), vec!["701#00"]);
        d
    }

    #[test]
    fn boots_and_beats() {
        let mut d = Cia402Drive::new(DriveConfig {
            boot_time: ms(5),
            ..DriveConfig::new(1)
        });
        assert_eq!(d.next_deadline(), Some(ms(5)));
        assert_eq!(d.nmt_state(), NmtState::Initialising);
        // Frames before boot are ignored.
        assert!(handle(&mut d, ms(1), "601#4041600000000000").is_empty());
        assert_eq!(poll(&mut d, ms(5)), vec!["701#00"]);
        assert_eq!(d.nmt_state(), NmtState::PreOperational);
        assert_eq!(d.power_state(), PowerState::SwitchOnDisabled);
        assert_eq!(d.next_deadline(), Some(ms(105)));
        assert!(poll(&mut d, ms(50)).is_empty());
        assert_eq!(poll(&mut d, ms(105)), vec!["701#7F"]);
        handle(&mut d, ms(110), "000#0100");
        assert_eq!(poll(&mut d, ms(205)), vec!["701#05"]);
        handle(&mut d, ms(210), "000#0201");
        assert_eq!(poll(&mut d, ms(305)), vec!["701#04"]);
        // Addressed to another node: ignored.
        handle(&mut d, ms(310), "000#0102");
        assert_eq!(d.nmt_state(), NmtState::Stopped);
        // Reset communication: boot-up again.
        assert_eq!(handle(&mut d, ms(320), "000#8201"), vec!["701#00"]);
        assert_eq!(d.nmt_state(), NmtState::PreOperational);
    }

    #[test]
    fn sdo_server() {
        let mut d = booted();
        let t = ms(1);
        // Statusword: switch-on disabled + remote = 0x0240.
        assert_eq!(
            handle(&mut d, t, "601#4041600000000000"),
            vec!["581#4B41600040020000"]
        );
        assert_eq!(
            handle(&mut d, t, "601#4000100000000000"),
            vec!["581#4300100092010200"]
        );
        // Mode 8 accepted, mode 3 refused.
        assert_eq!(
            handle(&mut d, t, "601#2F60600008000000"),
            vec!["581#6060600000000000"]
        );
        assert_eq!(d.mode(), 8);
        assert_eq!(
            handle(&mut d, t, "601#2F60600003000000"),
            vec!["581#8060600030000906"]
        );
        assert_eq!(
            handle(&mut d, t, "601#4061600000000000"),
            vec!["581#4F61600008000000"]
        );
        // Interpolation period 4 ms: 4 · 10^-3 s.
        assert_eq!(
            handle(&mut d, t, "601#2FC2600104000000"),
            vec!["581#60C2600100000000"]
        );
        assert_eq!(
            handle(&mut d, t, "601#2FC26002FD000000"),
            vec!["581#60C2600200000000"]
        );
        assert_eq!(d.interpolation_period(), Duration::from_millis(4));
        assert_eq!(
            handle(&mut d, t, "601#40C2600200000000"),
            vec!["581#4FC26002FD000000"]
        );
        // Position actual 0, velocity actual 0.
        assert_eq!(
            handle(&mut d, t, "601#4064600000000000"),
            vec!["581#4364600000000000"]
        );
        assert_eq!(
            handle(&mut d, t, "601#406C600000000000"),
            vec!["581#436C600000000000"]
        );
        // Errors: unknown object, unknown sub-index, read-only, wrong length, bad command.
        assert_eq!(
            handle(&mut d, t, "601#4000200000000000"),
            vec!["581#8000200000000206"]
        );
        assert_eq!(
            handle(&mut d, t, "601#4041600100000000"),
            vec!["581#8041600111000906"]
        );
        assert_eq!(
            handle(&mut d, t, "601#2B41600000000000"),
            vec!["581#8041600002000106"]
        );
        assert_eq!(
            handle(&mut d, t, "601#2B60600008000000"),
            vec!["581#8060600010000706"]
        );
        assert_eq!(
            handle(&mut d, t, "601#E041600000000000"),
            vec!["581#8041600001000405"]
        );
        // Not for us.
        assert!(handle(&mut d, t, "602#4041600000000000").is_empty());
        // Controlword by SDO drives the state machine: shutdown.
        assert_eq!(
            handle(&mut d, t, "601#2B40600006000000"),
            vec!["581#6040600000000000"]
        );
        assert_eq!(d.power_state(), PowerState::ReadyToSwitchOn);
        // Heartbeat period 0x1017 = 20 ms.
        assert_eq!(
            handle(&mut d, t, "601#2B17100014000000"),
            vec!["581#6017100000000000"]
        );
        assert_eq!(poll(&mut d, ms(21)), vec!["701#7F"]);
    }

    #[test]
    fn enable_sequence_over_pdos() {
        let mut d = booted();
        handle(&mut d, ms(1), "601#2F60600008000000");
        // PDOs are ignored in pre-operational.
        handle(&mut d, ms(2), "201#060000000000");
        assert_eq!(d.power_state(), PowerState::SwitchOnDisabled);
        assert!(handle(&mut d, ms(3), "080#").is_empty());
        handle(&mut d, ms(4), "000#0100");
        let mut t = 10;
        for (cw, state, sw) in [
            ("0600", PowerState::ReadyToSwitchOn, "2102"),
            ("0700", PowerState::SwitchedOn, "3302"),
            ("0F00", PowerState::OperationEnabled, "3712"),
        ] {
            handle(&mut d, ms(t), &format!("201#{cw}00000000"));
            // Synchronous RPDO: nothing changes before the SYNC.
            assert_ne!(d.power_state(), state);
            assert!(handle(&mut d, ms(t + 1), "080#").is_empty());
            assert_eq!(d.power_state(), state);
            // TPDOs 50 µs after the SYNC.
            let due = ms(t + 1) + Duration::from_micros(50);
            assert!(d.next_deadline().is_some_and(|n| n <= due));
            assert_eq!(
                poll(&mut d, due),
                vec![format!("181#{sw}00000000"), "281#00000000".to_string()]
            );
            t += 4;
        }
        // Disable voltage from operation enabled.
        handle(&mut d, ms(t), "201#000000000000");
        handle(&mut d, ms(t), "080#");
        assert_eq!(d.power_state(), PowerState::SwitchOnDisabled);
    }

    #[test]
    fn csp_target_applies_at_sync() {
        let mut d = booted();
        handle(&mut d, ms(1), "601#2F60600008000000");
        handle(&mut d, ms(1), "000#0101");
        for cw in ["06", "07", "0F"] {
            handle(&mut d, ms(2), &format!("201#{cw}0000000000"));
            handle(&mut d, ms(2), "080#");
        }
        assert_eq!(d.power_state(), PowerState::OperationEnabled);
        // Target 1000 counts (0.1 unit) latched, not applied before the SYNC.
        handle(&mut d, ms(3), "201#0F00E8030000");
        d.poll(ms(4), &mut |_| {});
        assert!(d.position().abs() < 1e-9);
        handle(&mut d, ms(4), "080#");
        handle(&mut d, ms(8), "080#");
        d.poll(ms(400), &mut |_| {});
        assert!((d.position() - 0.1).abs() < 2e-5, "{}", d.position());
        assert_eq!(d.position_actual(), 1000);
        assert!(d.torque().abs() < 1.0);
    }

    #[test]
    fn fault_reset_needs_a_rising_edge_and_a_clear_cause() {
        let mut d = booted();
        handle(&mut d, ms(1), "000#0101");
        d.inject(ms(2), InjectedFault::OverTemperature);
        assert_eq!(poll(&mut d, ms(2)), vec!["081#1043090000000000"]);
        assert_eq!(d.power_state(), PowerState::Fault);
        assert_eq!(d.statusword() & 0x4F, 0x08);
        // Still hot: the reset does nothing.
        handle(&mut d, ms(3), "201#800000000000");
        handle(&mut d, ms(3), "080#");
        assert_eq!(d.power_state(), PowerState::Fault);
        d.clear(ms(4), InjectedFault::OverTemperature);
        // Bit 7 still high: no edge.
        handle(&mut d, ms(5), "201#800000000000");
        handle(&mut d, ms(5), "080#");
        assert_eq!(d.power_state(), PowerState::Fault);
        handle(&mut d, ms(6), "201#000000000000");
        handle(&mut d, ms(6), "080#");
        handle(&mut d, ms(7), "201#800000000000");
        assert_eq!(handle(&mut d, ms(7), "080#"), vec!["081#0000000000000000"]);
        assert_eq!(d.power_state(), PowerState::SwitchOnDisabled);
        assert_eq!(d.fault_code(), None);
    }

    #[test]
    fn encoder_loss_freezes_position_actual() {
        let mut d = booted();
        d.inject(ms(1), InjectedFault::EncoderLoss);
        assert_eq!(poll(&mut d, ms(1)), vec!["081#0573010000000000"]);
        assert_eq!(d.fault_code(), Some(EMCY_ENCODER_LOSS));
        assert_eq!(d.velocity_actual(), 0);
    }

    #[test]
    fn silent_node_says_nothing() {
        let mut d = booted();
        d.inject(ms(1), InjectedFault::Silent);
        assert!(d.is_silent());
        assert!(poll(&mut d, ms(100)).is_empty());
        assert!(handle(&mut d, ms(101), "601#4041600000000000").is_empty());
        d.clear(ms(150), InjectedFault::Silent);
        assert_eq!(poll(&mut d, ms(150)), vec!["701#7F"]);
        assert_eq!(d.next_deadline(), Some(ms(250)));
    }

    #[test]
    fn heartbeat_stop_keeps_the_rest_alive() {
        let mut d = booted();
        d.inject(ms(1), InjectedFault::HeartbeatStop);
        assert!(poll(&mut d, ms(100)).is_empty());
        assert!(poll(&mut d, ms(200)).is_empty());
        assert_eq!(
            handle(&mut d, ms(201), "601#4041600000000000"),
            vec!["581#4B41600040020000"]
        );
        d.clear(ms(210), InjectedFault::HeartbeatStop);
        assert_eq!(poll(&mut d, ms(210)), vec!["701#7F"]);
    }

    #[test]
    fn reset_node_restores_defaults() {
        let mut d = booted();
        handle(&mut d, ms(1), "601#2F60600008000000");
        handle(&mut d, ms(1), "601#2B40600006000000");
        assert_eq!(handle(&mut d, ms(2), "000#8100"), vec!["701#00"]);
        assert_eq!(d.mode(), 0);
        assert_eq!(d.power_state(), PowerState::SwitchOnDisabled);
        assert_eq!(d.nmt_state(), NmtState::PreOperational);
    }
}
