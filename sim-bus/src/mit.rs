//! A simulated MIT-mode motor drive with the Damiao life cycle.
//!
//! The motor listens on one command id. An 8-byte frame there is either one of Damiao's
//! special commands ([`DamiaoCommand`]: enable, disable, set zero, clear error) or an MIT
//! command ([`MitCommand`]: target position and velocity, stiffness kp, damping kd,
//! feed-forward torque). While enabled the motor applies
//!
//! `τ = kp·(p − x) + kd·(v − ẋ) + τ_ff`, saturated at ±`t_max` of its ranges and at the
//! plant's torque limit,
//!
//! sampled at every plant step, with x the position in the motor's zeroed frame (the plant
//! position minus the offset taken by set zero). Disabled, or in an error state, the torque
//! is off and the axis coasts; MIT commands are still stored, and apply once enabled.
//!
//! Every frame to the command id with 8 data bytes is answered `reply_delay` later on the
//! reply id with the state at that instant: byte 0 the state nibble ([`DamiaoState`]) over
//! the low nibble of the command id, then position, velocity and torque, MOSFET and rotor
//! temperatures ([`MitReply`], 8 bytes). The reply has the format of the frame it answers:
//! CAN FD with the same bit-rate switch, or classic. Frames of another length to the command
//! id are counted and not answered; frames to other ids are ignored.

use seam_can_protocol::{DamiaoCommand, DamiaoState, MitCommand, MitRanges, MitReply};
use seam_hal::can::CanFrame;
use seam_hal::{Duration, Instant};
use std::collections::VecDeque;

use crate::plant::{Plant, PlantConfig};

/// The plant integration step of a [`MitDrive`] (its control law is sampled at it too).
pub const MIT_STEP: Duration = Duration::from_micros(100);

/// The configuration of a [`MitDrive`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MitDriveConfig {
    /// The standard identifier the motor takes commands on.
    pub command_id: u16,
    /// The standard identifier it replies on.
    pub reply_id: u16,
    /// The value ranges of the MIT codec (the motor model).
    pub ranges: MitRanges,
    /// The mechanics of the axis.
    pub plant: PlantConfig,
    /// The plant position at power-up (rad).
    pub initial_position: f64,
    /// Time from a frame's arrival to its reply being queued (0: queued at once).
    pub reply_delay: Duration,
    /// An enabled motor that receives no frame for this long latches
    /// [`DamiaoState::CommunicationLost`]; `None` never times out.
    pub comm_timeout: Option<Duration>,
    /// MOSFET temperature reported (°C).
    pub mos_temperature: u8,
    /// Rotor temperature reported (°C).
    pub rotor_temperature: u8,
}

impl MitDriveConfig {
    /// A motor commanded on `command_id`, replying on `reply_id`, with `ranges`: the default
    /// plant at position 0, replies 100 µs after each frame, no communication timeout,
    /// MOSFET 35 °C and rotor 30 °C.
    #[must_use]
    pub fn new(command_id: u16, reply_id: u16, ranges: MitRanges) -> Self {
        MitDriveConfig {
            command_id,
            reply_id,
            ranges,
            plant: PlantConfig::default(),
            initial_position: 0.0,
            reply_delay: Duration::from_micros(100),
            comm_timeout: None,
            mos_temperature: 35,
            rotor_temperature: 30,
        }
    }
}

/// A fault injected into a [`MitDrive`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MitFault {
    /// An error condition (an error [`DamiaoState`]: over-current, over-temperature, ...): the
    /// state latches, the torque goes off and every reply carries the nibble. Clear error is
    /// refused while the condition is present. A state that is not an error does nothing.
    Error(DamiaoState),
    /// The motor sends no replies at all; it still acts on commands and the plant runs.
    Silent,
    /// Replies are cut to 5 bytes (too short to decode).
    BadReplyLength,
    /// The motor power-cycles (a supply dip): it comes back disabled, its last command and
    /// any latched error forgotten, replies pending lost. Nothing to clear.
    Reboot,
}

/// What a [`MitDrive`] has received and sent.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MitDriveCounters {
    /// MIT commands received.
    pub commands: u64,
    /// Special commands (enable, disable, set zero, clear error) received.
    pub specials: u64,
    /// Replies sent.
    pub replies: u64,
    /// Frames to the command id that were not 8-byte data frames (not answered).
    pub bad_frames: u64,
}

/// A reply waiting for its time: when, and the format (FD, bit-rate switch).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct PendingReply {
    due: Instant,
    fd: bool,
    brs: bool,
}

/// A simulated MIT-mode (Damiao) motor with its plant.
#[derive(Clone, Debug)]
pub struct MitDrive {
    cfg: MitDriveConfig,
    plant: Plant,
    plant_time: Instant,
    state: DamiaoState,
    command: Option<MitCommand>,
    offset: f64,
    /// The injected error condition, present until [`MitDrive::clear`].
    condition: Option<DamiaoState>,
    silent: bool,
    short_replies: bool,
    last_frame: Instant,
    pending: VecDeque<PendingReply>,
    counters: MitDriveCounters,
    mos_temperature: u8,
    rotor_temperature: u8,
}

impl MitDrive {
    /// A disabled motor at rest at `cfg.initial_position`.
    #[must_use]
    pub fn new(cfg: MitDriveConfig) -> Self {
        MitDrive {
            cfg,
            plant: Plant::at(cfg.initial_position),
            plant_time: Instant::ZERO,
            state: DamiaoState::Disabled,
            command: None,
            offset: 0.0,
            condition: None,
            silent: false,
            short_replies: false,
            last_frame: Instant::ZERO,
            pending: VecDeque::new(),
            counters: MitDriveCounters::default(),
            mos_temperature: cfg.mos_temperature,
            rotor_temperature: cfg.rotor_temperature,
        }
    }

    /// The configuration.
    #[must_use]
    pub fn config(&self) -> &MitDriveConfig {
        &self.cfg
    }

    /// True plant position (rad), before the zero offset (see
    /// [`MitDrive::reported_position`]).
    #[must_use]
    pub fn position(&self) -> f64 {
        self.plant.position
    }

    /// The position in the motor's zeroed frame, as its replies carry it (before
    /// quantisation): [`MitDrive::position`] − [`MitDrive::zero_offset`].
    #[must_use]
    pub fn reported_position(&self) -> f64 {
        self.plant.position - self.offset
    }

    /// The full plant state: true velocity (rad/s), and the motor torque in the last plant
    /// step (N·m), 0 from the moment the torque goes off.
    #[must_use]
    pub fn plant(&self) -> &Plant {
        &self.plant
    }

    /// The state its replies report.
    #[must_use]
    pub fn state(&self) -> DamiaoState {
        self.state
    }

    /// The last MIT command received, as the motor decoded it.
    #[must_use]
    pub fn last_command(&self) -> Option<MitCommand> {
        self.command
    }

    /// The plant position taken as zero by the last set-zero command (0 before any).
    #[must_use]
    pub fn zero_offset(&self) -> f64 {
        self.offset
    }

    /// What the motor has received and sent.
    #[must_use]
    pub fn counters(&self) -> MitDriveCounters {
        self.counters
    }

    /// Sets an external load torque on the axis (N·m).
    pub fn set_external_torque(&mut self, t: f64) {
        self.plant.external_torque = t;
    }

    /// Sets the MOSFET and rotor temperatures the replies report (°C).
    pub fn set_temperatures(&mut self, mos: u8, rotor: u8) {
        self.mos_temperature = mos;
        self.rotor_temperature = rotor;
    }

    /// Injects `fault` at `now` (the plant is first brought up to `now`).
    pub fn inject(&mut self, now: Instant, fault: MitFault) {
        self.advance_to(now);
        match fault {
            MitFault::Error(state) if state.is_error() => {
                self.condition = Some(state);
                self.latch(state);
            }
            MitFault::Error(_) => {}
            MitFault::Silent => self.silent = true,
            MitFault::BadReplyLength => self.short_replies = true,
            MitFault::Reboot => {
                self.state = DamiaoState::Disabled;
                self.command = None;
                self.pending.clear();
            }
        }
    }

    /// Removes an injected fault at `now`. For [`MitFault::Error`], the injected condition
    /// goes (whichever it is) but the error stays latched until a clear-error command.
    pub fn clear(&mut self, now: Instant, fault: MitFault) {
        self.advance_to(now);
        match fault {
            MitFault::Error(_) => self.condition = None,
            MitFault::Silent => self.silent = false,
            MitFault::BadReplyLength => self.short_replies = false,
            MitFault::Reboot => {}
        }
    }

    /// `true` while the motor sends nothing.
    #[must_use]
    pub fn is_silent(&self) -> bool {
        self.silent
    }

    /// Integrates the plant up to `now` (to the last whole [`MIT_STEP`]) without
    /// communicating, so that the true state can be read at `now`; a communication timeout
    /// that has run out by then latches.
    pub fn advance_to(&mut self, now: Instant) {
        while self.plant_time + MIT_STEP <= now {
            self.check_timeout(self.plant_time);
            let torque = self.control_torque();
            self.plant
                .step_torque(&self.cfg.plant, MIT_STEP.as_secs_f64(), torque);
            self.plant_time += MIT_STEP;
        }
        self.check_timeout(now);
    }

    /// Processes a frame received at `now`; a reply goes to `tx` at once if the reply delay
    /// is zero, otherwise at the [`MitDrive::poll`] it is due at.
    pub fn handle(&mut self, now: Instant, frame: &CanFrame, tx: &mut dyn FnMut(CanFrame)) {
        if frame.standard_id() != Some(self.cfg.command_id) {
            return;
        }
        self.advance_to(now);
        let data = embedded_can::Frame::data(frame);
        if embedded_can::Frame::is_remote_frame(frame) || data.len() != 8 {
            self.counters.bad_frames += 1;
            return;
        }
        self.last_frame = now;
        match DamiaoCommand::of(data) {
            Some(special) => {
                self.counters.specials += 1;
                self.special(special);
            }
            None => {
                self.counters.commands += 1;
                if let Ok(c) = MitCommand::unpack(data, &self.cfg.ranges) {
                    self.command = Some(c);
                }
            }
        }
        let reply = PendingReply {
            due: now + self.cfg.reply_delay,
            fd: frame.is_fd(),
            brs: frame.bit_rate_switch(),
        };
        if self.cfg.reply_delay.as_micros() <= 0 {
            self.send_reply(reply, tx);
        } else {
            self.pending.push_back(reply);
        }
    }

    /// Does what is due at `now`: replies whose time has come, the communication timeout.
    pub fn poll(&mut self, now: Instant, tx: &mut dyn FnMut(CanFrame)) {
        self.advance_to(now);
        while let Some(reply) = self.pending.front().copied() {
            if reply.due > now {
                break;
            }
            self.pending.pop_front();
            self.send_reply(reply, tx);
        }
    }

    /// When [`MitDrive::poll`] is next needed: the next reply, or the communication timeout
    /// of an enabled motor.
    #[must_use]
    pub fn next_deadline(&self) -> Option<Instant> {
        let reply = self.pending.front().map(|r| r.due);
        [reply, self.timeout_deadline()].into_iter().flatten().min()
    }

    /// Acts on a special command.
    fn special(&mut self, command: DamiaoCommand) {
        match command {
            DamiaoCommand::Enable => {
                if self.state == DamiaoState::Disabled {
                    self.state = DamiaoState::Enabled;
                }
            }
            DamiaoCommand::Disable => {
                if self.state == DamiaoState::Enabled {
                    self.state = DamiaoState::Disabled;
                    self.plant.torque = 0.0;
                }
            }
            DamiaoCommand::ClearError => {
                if self.state.is_error() && self.condition.is_none() {
                    self.state = DamiaoState::Disabled;
                }
            }
            DamiaoCommand::SetZero => self.offset = self.plant.position,
        }
    }

    /// Latches the error `state`: torque off.
    fn latch(&mut self, state: DamiaoState) {
        self.state = state;
        self.plant.torque = 0.0;
    }

    /// When an enabled motor's communication times out, if it can.
    fn timeout_deadline(&self) -> Option<Instant> {
        let timeout = self.cfg.comm_timeout?;
        (self.state == DamiaoState::Enabled).then(|| self.last_frame + timeout)
    }

    fn check_timeout(&mut self, t: Instant) {
        if self.timeout_deadline().is_some_and(|d| d <= t) {
            self.latch(DamiaoState::CommunicationLost);
        }
    }

    /// The MIT control law at the current plant state, or 0 with the torque off.
    fn control_torque(&self) -> f64 {
        let Some(c) = self.command.filter(|_| self.state == DamiaoState::Enabled) else {
            return 0.0;
        };
        let x = self.plant.position - self.offset;
        let tau = f64::from(c.kp) * (f64::from(c.p) - x)
            + f64::from(c.kd) * (f64::from(c.v) - self.plant.velocity)
            + f64::from(c.t);
        let t_max = f64::from(self.cfg.ranges.t_max());
        tau.clamp(-t_max, t_max)
    }

    /// The reply frame with the state now, in the format of `reply`; `None` if the state
    /// does not encode (a NaN) or the reply id is not a standard identifier.
    fn reply_frame(&self, reply: PendingReply) -> Option<CanFrame> {
        let byte0 = (self.state.nibble() << 4) | (self.cfg.command_id & 0x0F) as u8;
        let state = MitReply {
            id: byte0,
            p: self.reported_position() as f32,
            v: self.plant.velocity as f32,
            t: self.plant.torque as f32,
            temperature: Some(self.mos_temperature),
            status: Some(self.rotor_temperature),
        };
        let mut buf = [0u8; 8];
        let n = state.encode(&self.cfg.ranges, &mut buf).ok()?;
        let n = if self.short_replies { n.min(5) } else { n };
        let classic = CanFrame::new_standard(self.cfg.reply_id, buf.get(..n)?)?;
        if reply.fd {
            classic.with_format(true, reply.brs)
        } else {
            Some(classic)
        }
    }

    fn send_reply(&mut self, reply: PendingReply, tx: &mut dyn FnMut(CanFrame)) {
        if self.silent {
            return;
        }
        if let Some(frame) = self.reply_frame(reply) {
            self.counters.replies += 1;
            tx(frame);
        }
    }
}

crate::node::sim_node_by_inherent!(MitDrive);

#[cfg(test)]
mod tests {
    use super::*;

    const R: MitRanges = MitRanges::DM4310;

    fn drive() -> MitDrive {
        MitDrive::new(MitDriveConfig {
            reply_delay: Duration::ZERO,
            ..MitDriveConfig::new(0x001, 0x011, R)
        })
    }

    fn us(t: u64) -> Instant {
        Instant::from_micros(t)
    }

    fn send(d: &mut MitDrive, now: Instant, data: &[u8]) -> Vec<CanFrame> {
        let mut out = Vec::new();
        let f = CanFrame::new_standard(0x001, data).unwrap();
        d.handle(now, &f, &mut |r| out.push(r));
        out
    }

    #[test]
    fn reply_bytes_at_rest() {
        let mut d = drive();
        let out = send(&mut d, us(0), &DamiaoCommand::Enable.data());
        // Enabled, id 1; p = 0 → 0x8000, v = 0 → 0x800, τ = 0 → 0x800; 35 °C, 30 °C.
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].to_string(), "011#118000800800231E");
        assert_eq!(d.state(), DamiaoState::Enabled);
        assert_eq!(d.counters().specials, 1);
    }

    #[test]
    fn other_ids_and_lengths() {
        let mut d = drive();
        let mut out = Vec::new();
        let other = CanFrame::new_standard(0x002, &DamiaoCommand::Enable.data()).unwrap();
        d.handle(us(0), &other, &mut |r| out.push(r));
        let ext = <CanFrame as embedded_can::Frame>::new(
            embedded_can::ExtendedId::new(0x001).unwrap(),
            &DamiaoCommand::Enable.data(),
        )
        .unwrap();
        d.handle(us(0), &ext, &mut |r| out.push(r));
        assert!(out.is_empty());
        assert!(send(&mut d, us(0), &[0; 7]).is_empty());
        assert_eq!(d.counters().bad_frames, 1);
        assert_eq!(d.state(), DamiaoState::Disabled);
    }

    #[test]
    fn holds_a_stiff_setpoint() {
        let mut d = drive();
        send(&mut d, us(0), &DamiaoCommand::Enable.data());
        let c = MitCommand {
            p: 1.0,
            v: 0.0,
            kp: 20.0,
            kd: 1.0,
            t: 0.0,
        };
        send(&mut d, us(0), &c.pack(&R).unwrap());
        d.advance_to(Instant::from_millis(1_000));
        assert!((d.position() - 1.0).abs() < 1e-3, "{}", d.position());
        assert!(d.plant().torque.abs() < 0.05, "{}", d.plant().torque);
    }
}
