//! Simulated MIT-mode (Damiao) motors on a virtual bus, driven by a master through a port.
#![allow(clippy::unwrap_used, clippy::indexing_slicing)]

use seam_can_protocol::{DamiaoCommand, DamiaoState, MitCommand, MitRanges, MitReply};
use seam_hal::{CanFrame, Duration, Instant};
use seam_sim_bus::{
    BusId, MitDrive, MitDriveConfig, MitDriveCounters, MitFault, NodeHandle, SimPort, SimWorld,
};

const R: MitRanges = MitRanges::DM4310;
const COMMAND_ID: u16 = 0x003;
const REPLY_ID: u16 = 0x013;

fn us(t: u64) -> Instant {
    Instant::from_micros(t)
}

/// A world with one motor and a master port on a classic 1 Mbit/s bus.
struct Rig {
    world: SimWorld,
    bus: BusId,
    motor: NodeHandle,
    master: SimPort,
}

impl Rig {
    fn new(cfg: MitDriveConfig) -> Self {
        let mut world = SimWorld::new(1);
        let bus = world.add_bus("can0", 1_000_000);
        Rig::on(world, bus, cfg)
    }

    fn on(mut world: SimWorld, bus: BusId, cfg: MitDriveConfig) -> Self {
        let motor = world.attach(bus, MitDrive::new(cfg));
        let master = world.port(bus);
        Rig {
            world,
            bus,
            motor,
            master,
        }
    }

    fn standard() -> Self {
        Rig::new(MitDriveConfig::new(COMMAND_ID, REPLY_ID, R))
    }

    fn motor(&self) -> &MitDrive {
        self.world.node::<MitDrive>(self.motor).unwrap()
    }

    fn motor_mut(&mut self) -> &mut MitDrive {
        self.world.node_mut::<MitDrive>(self.motor).unwrap()
    }

    fn send(&self, data: &[u8]) {
        let f = CanFrame::new_standard(COMMAND_ID, data).unwrap();
        self.master.send(f).unwrap();
    }

    fn special(&self, c: DamiaoCommand) {
        self.send(&c.data());
    }

    fn command(&self, c: MitCommand) {
        self.send(&c.pack(&R).unwrap());
    }

    fn run_ms(&mut self, ms: i64) {
        self.world.run_for(Duration::from_millis(ms));
    }

    /// The standard motor enabled and holding `hold(p, kp, kd)` for `ms`, the replies so
    /// far taken.
    fn holding(p: f32, kp: f32, kd: f32, ms: i64) -> Self {
        let mut rig = Rig::standard();
        rig.special(DamiaoCommand::Enable);
        rig.command(hold(p, kp, kd));
        rig.run_ms(ms);
        rig.frames();
        rig
    }

    /// Injects `fault` into the motor now.
    fn inject(&mut self, fault: MitFault) {
        let now = self.world.now();
        self.motor_mut().inject(now, fault);
    }

    /// Clears `fault`'s condition now.
    fn clear(&mut self, fault: MitFault) {
        let now = self.world.now();
        self.motor_mut().clear(now, fault);
    }

    /// Everything the master received, as delivered.
    fn frames(&self) -> Vec<(Instant, CanFrame)> {
        self.master.drain()
    }

    /// The replies the master received, decoded.
    fn replies(&self) -> Vec<MitReply> {
        self.frames()
            .iter()
            .map(|(_, f)| {
                assert_eq!(f.standard_id(), Some(REPLY_ID));
                MitReply::decode(embedded_can::Frame::data(f), &R).unwrap()
            })
            .collect()
    }

    /// Sends `data`, runs 1 ms and returns the one reply.
    fn exchange(&mut self, data: &[u8]) -> MitReply {
        self.send(data);
        self.run_ms(1);
        let r = self.replies();
        assert_eq!(r.len(), 1, "{r:?}");
        r[0]
    }
}

fn hold(p: f32, kp: f32, kd: f32) -> MitCommand {
    MitCommand {
        p,
        v: 0.0,
        kp,
        kd,
        t: 0.0,
    }
}

#[test]
fn enable_is_answered_with_the_state_nibble() {
    let mut rig = Rig::standard();
    assert_eq!(rig.motor().state(), DamiaoState::Disabled);
    rig.special(DamiaoCommand::Enable);
    rig.run_ms(1);
    let rx = rig.frames();
    assert_eq!(rx.len(), 1);
    let (t, f) = rx[0];
    // Enable 135 µs on the wire, 100 µs reply delay, reply 135 µs.
    assert_eq!(t, us(135 + 100 + 135));
    assert_eq!(f.standard_id(), Some(REPLY_ID));
    assert!(!f.is_fd());
    let data = embedded_can::Frame::data(&f);
    assert_eq!(data.len(), 8);
    assert_eq!(data[0], 0x13);
    let reply = MitReply::decode(data, &R).unwrap();
    assert_eq!(DamiaoState::of_byte0(reply.id), DamiaoState::Enabled);
    assert!(reply.p.abs() < 1e-3 && reply.t.abs() < 0.01, "{reply:?}");
    assert_eq!((reply.temperature, reply.status), (Some(35), Some(30)));
    assert_eq!(rig.motor().state(), DamiaoState::Enabled);
    assert_eq!(
        rig.motor().counters(),
        MitDriveCounters {
            commands: 0,
            specials: 1,
            replies: 1,
            bad_frames: 0
        }
    );
}

#[test]
fn mit_commands_track_a_moving_target() {
    let mut rig = Rig::standard();
    rig.special(DamiaoCommand::Enable);
    rig.run_ms(1);
    rig.frames();
    // 0.5 rad at 0.5 Hz, commanded at 1 kHz with velocity feed-forward.
    let omega = core::f64::consts::PI;
    let target = |t: f64| (0.5 * (omega * t).sin(), 0.5 * omega * (omega * t).cos());
    let mut worst = 0.0f64;
    for k in 0..2_000u32 {
        let t = f64::from(k) * 1e-3;
        let (p, v) = target(t);
        rig.command(MitCommand {
            p: p as f32,
            v: v as f32,
            kp: 50.0,
            kd: 1.0,
            t: 0.0,
        });
        rig.run_ms(1);
        let replies = rig.replies();
        assert_eq!(replies.len(), 1);
        if k >= 500 {
            // The reply samples the motor 235 µs after the command was sent.
            let (p_then, _) = target(t + 235e-6);
            worst = worst.max((f64::from(replies[0].p) - p_then).abs());
            assert!(replies[0].t.abs() <= 10.0);
        }
    }
    println!("largest tracking error {worst} rad");
    assert!(worst < 0.01, "largest tracking error {worst} rad");
    let (p_end, _) = target(2.0);
    assert!((rig.motor().reported_position() - p_end).abs() < 0.01);
    assert_eq!(rig.motor().counters().commands, 2_000);
}

#[test]
fn torque_saturates_at_t_max() {
    let mut rig = Rig::standard();
    rig.special(DamiaoCommand::Enable);
    rig.command(hold(10.0, 500.0, 0.0));
    rig.run_ms(1);
    // kp · 10 rad = 5000 N·m asked, 10 N·m (the DM4310's t_max) given.
    assert_eq!(rig.motor().plant().torque, 10.0);
    let replies = rig.replies();
    assert_eq!(replies.len(), 2);
    assert_eq!(replies[1].t, 10.0);

    // A range above the plant's 20 N·m: the plant's limit holds.
    let wide = MitRanges::new(12.5, 30.0, 500.0, 5.0, 50.0).unwrap();
    let mut rig = Rig::new(MitDriveConfig::new(COMMAND_ID, REPLY_ID, wide));
    rig.special(DamiaoCommand::Enable);
    let blocked = MitCommand {
        t: -40.0,
        ..hold(0.0, 0.0, 0.0)
    };
    rig.send(&blocked.pack(&wide).unwrap());
    rig.run_ms(1);
    assert_eq!(rig.motor().plant().torque, -20.0);
}

#[test]
fn disable_turns_the_torque_off() {
    let mut rig = Rig::holding(1.0, 20.0, 0.2, 50);
    assert!(rig.motor().plant().torque.abs() > 0.1);
    let moving = rig.motor().plant().velocity;
    assert!(moving.abs() > 0.1, "{moving}");

    let reply = rig.exchange(&DamiaoCommand::Disable.data());
    assert_eq!(reply.id, 0x03);
    // Zero torque is the code 0x800, half a step off zero.
    assert!(reply.t.abs() < 20.0 / 4095.0, "{reply:?}");
    assert_eq!(rig.motor().state(), DamiaoState::Disabled);
    // Commands are stored but apply no torque: the axis coasts to rest.
    let reply = rig.exchange(&hold(1.0, 20.0, 0.2).pack(&R).unwrap());
    assert_eq!(reply.id, 0x03);
    // J/b = 0.1 s: after 1 s the speed is e^-10 of what it was.
    rig.run_ms(1_000);
    assert_eq!(rig.motor().plant().torque, 0.0);
    assert!(rig.motor().plant().velocity.abs() < 1e-3);
    assert!(rig.motor().last_command().is_some());
    // Enabled again, the stored command takes over.
    rig.special(DamiaoCommand::Enable);
    rig.run_ms(1_000);
    assert!((rig.motor().reported_position() - 1.0).abs() < 0.01);
}

#[test]
fn set_zero_shifts_the_reported_position() {
    let mut rig = Rig::holding(1.0, 20.0, 1.0, 1_000);
    let before = rig.motor().position();
    assert!((before - 1.0).abs() < 1e-3, "{before}");

    assert_eq!(rig.exchange(&DamiaoCommand::Disable.data()).id, 0x03);
    let reply = rig.exchange(&DamiaoCommand::SetZero.data());
    assert!(reply.p.abs() < 1e-3, "{reply:?}");
    let offset = rig.motor().zero_offset();
    assert!((offset - before).abs() < 1e-3);
    // A target in the zeroed frame: 0.5 rad past the new zero.
    rig.special(DamiaoCommand::Enable);
    rig.command(hold(0.5, 20.0, 1.0));
    rig.run_ms(1_000);
    rig.frames();
    assert!((rig.motor().position() - (offset + 0.5)).abs() < 1e-3);
    assert!((rig.motor().reported_position() - 0.5).abs() < 1e-3);
}

#[test]
fn injected_over_current_latches_until_cleared() {
    let mut rig = Rig::holding(1.0, 20.0, 1.0, 20);
    rig.inject(MitFault::Error(DamiaoState::OverCurrent));
    assert_eq!(rig.motor().plant().torque, 0.0);

    let reply = rig.exchange(&hold(1.0, 20.0, 1.0).pack(&R).unwrap());
    assert_eq!(reply.id, 0xA3);
    assert!(reply.t.abs() < 20.0 / 4095.0, "{reply:?}");
    // Enable and clear error are refused while the condition is there.
    assert_eq!(rig.exchange(&DamiaoCommand::Enable.data()).id, 0xA3);
    assert_eq!(rig.exchange(&DamiaoCommand::ClearError.data()).id, 0xA3);
    rig.clear(MitFault::Error(DamiaoState::OverCurrent));
    // Still latched until the clear-error command, which now leaves it disabled.
    assert_eq!(rig.motor().state(), DamiaoState::OverCurrent);
    assert_eq!(rig.exchange(&DamiaoCommand::ClearError.data()).id, 0x03);
    assert_eq!(rig.exchange(&DamiaoCommand::Enable.data()).id, 0x13);
    rig.run_ms(100);
    assert!(rig.motor().plant().torque.abs() > 0.0);
}

#[test]
fn communication_timeout_latches() {
    let mut rig = Rig::new(MitDriveConfig {
        comm_timeout: Some(Duration::from_millis(10)),
        ..MitDriveConfig::new(COMMAND_ID, REPLY_ID, R)
    });
    // Disabled, it never times out.
    rig.run_ms(50);
    assert_eq!(rig.motor().state(), DamiaoState::Disabled);
    rig.special(DamiaoCommand::Enable);
    for _ in 0..30 {
        rig.command(hold(0.5, 20.0, 1.0));
        rig.run_ms(5);
        assert_eq!(rig.motor().state(), DamiaoState::Enabled);
    }
    rig.frames();
    // The last command arrived 135 µs into the last 5 ms: it times out 10 ms later.
    let last = rig.world.now() + Duration::from_micros(135 - 5_000);
    rig.world.run_until(last + Duration::from_micros(9_999));
    assert_eq!(rig.motor().state(), DamiaoState::Enabled);
    rig.world.run_until(last + Duration::from_millis(10));
    assert_eq!(rig.motor().state(), DamiaoState::CommunicationLost);
    assert_eq!(rig.motor().plant().torque, 0.0);
    rig.run_ms(100);
    assert_eq!(rig.motor().plant().torque, 0.0);

    let reply = rig.exchange(&hold(0.5, 20.0, 1.0).pack(&R).unwrap());
    assert_eq!(reply.id, 0xD3);
    assert_eq!(rig.exchange(&DamiaoCommand::ClearError.data()).id, 0x03);
}

#[test]
fn a_silent_motor_still_moves() {
    let mut rig = Rig::standard();
    rig.inject(MitFault::Silent);
    rig.special(DamiaoCommand::Enable);
    rig.command(hold(1.0, 20.0, 1.0));
    rig.run_ms(1_000);
    assert!(rig.frames().is_empty());
    assert!((rig.motor().position() - 1.0).abs() < 1e-3);
    assert_eq!(rig.motor().counters().replies, 0);
    assert_eq!(rig.motor().counters().specials, 1);
    rig.clear(MitFault::Silent);
    assert_eq!(
        rig.exchange(&hold(1.0, 20.0, 1.0).pack(&R).unwrap()).id,
        0x13
    );
}

#[test]
fn bad_lengths_are_counted_and_not_answered() {
    let mut rig = Rig::standard();
    rig.send(&[0xFF; 7]);
    rig.send(&[]);
    let other = CanFrame::new_standard(COMMAND_ID + 1, &DamiaoCommand::Enable.data()).unwrap();
    rig.master.send(other).unwrap();
    let long = CanFrame::new_fd(
        embedded_can::StandardId::new(COMMAND_ID).unwrap(),
        &[0; 12],
        true,
    )
    .unwrap();
    rig.master.send(long).unwrap();
    rig.run_ms(2);
    assert!(rig.frames().is_empty());
    let c = rig.motor().counters();
    assert_eq!(
        (c.bad_frames, c.commands, c.specials, c.replies),
        (3, 0, 0, 0)
    );
    assert_eq!(rig.motor().state(), DamiaoState::Disabled);

    // Replies cut to five bytes.
    rig.inject(MitFault::BadReplyLength);
    rig.special(DamiaoCommand::Enable);
    rig.run_ms(1);
    let rx = rig.frames();
    assert_eq!(rx.len(), 1);
    let data = embedded_can::Frame::data(&rx[0].1);
    assert_eq!(data.len(), 5);
    assert!(MitReply::decode(data, &R).is_err());
}

/// When the reply to an enable sent at 0 is delivered, and the reply.
fn enable_reply_on(world: SimWorld, bus: BusId, frame: CanFrame) -> (Instant, CanFrame) {
    let mut rig = Rig::on(world, bus, MitDriveConfig::new(COMMAND_ID, REPLY_ID, R));
    rig.master.send(frame).unwrap();
    rig.run_ms(1);
    let rx = rig.frames();
    assert_eq!(rx.len(), 1);
    assert_eq!(rig.world.bus_name(rig.bus), Some("can0"));
    rx[0]
}

#[test]
fn fd_commands_get_fd_replies_sooner() {
    let id = embedded_can::StandardId::new(COMMAND_ID).unwrap();
    let enable = DamiaoCommand::Enable.data();

    let mut fd_world = SimWorld::new(0);
    let fd_bus = fd_world.add_fd_bus("can0", 1_000_000, 5_000_000);
    let fd_enable = CanFrame::new_fd(id, &enable, true).unwrap();
    let (t_fd, reply) = enable_reply_on(fd_world, fd_bus, fd_enable);
    assert!(reply.is_fd() && reply.bit_rate_switch());
    assert_eq!(embedded_can::Frame::data(&reply)[0], 0x13);

    let mut classic_world = SimWorld::new(0);
    let classic_bus = classic_world.add_bus("can0", 1_000_000);
    let classic_enable = CanFrame::new_standard(COMMAND_ID, &enable).unwrap();
    let (t_classic, reply) = enable_reply_on(classic_world, classic_bus, classic_enable);
    assert!(!reply.is_fd());

    // Worst case, 8 bytes: FD 33 µs + 114 bits at 5 Mbit/s = 56 µs, classic 135 µs; each
    // way, plus the 100 µs reply delay.
    assert_eq!(t_fd, us(56 + 100 + 56));
    assert_eq!(t_classic, us(135 + 100 + 135));

    // FD without bit-rate switch: an FD reply without it, all at the nominal rate.
    let mut world = SimWorld::new(0);
    let bus = world.add_fd_bus("can0", 1_000_000, 5_000_000);
    let slow = CanFrame::new_fd(id, &enable, false).unwrap();
    let (t, reply) = enable_reply_on(world, bus, slow);
    assert!(reply.is_fd() && !reply.bit_rate_switch());
    assert_eq!(t, us(147 + 100 + 147));
}

#[test]
fn runs_are_reproducible() {
    let run = || {
        let mut rig = Rig::standard();
        rig.world.enable_log();
        rig.special(DamiaoCommand::Enable);
        for k in 0..200u16 {
            rig.command(hold(f32::from(k) * 0.005, 30.0, 1.0));
            rig.run_ms(1);
        }
        rig.world.log_text()
    };
    let a = run();
    assert_eq!(a, run());
    assert_eq!(a.lines().count(), 2 * 201);
}
