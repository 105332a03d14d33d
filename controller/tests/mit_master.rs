//! The master of one MIT motor against hand-made replies: its life cycle (enable, commands,
//! disable, clear error), every Damiao error state as a fault, the reply timeout, refused
//! replies, the zero set only on request; and under arbitrary frames it never panics, never
//! sets the zero, and sends no MIT command before the motor said it is enabled.
#![allow(clippy::unwrap_used, clippy::indexing_slicing)]

use proptest::prelude::*;
use seam_can_protocol::{DamiaoCommand, DamiaoState, MitCommand, MitModel, MitReply};
use seam_controller::config::MitJoint;
use seam_controller::drives::{DriveFault, Stage};
use seam_controller::mit::{MitMaster, MitTarget};
use seam_hal::embedded_can::{Frame as _, StandardId};
use seam_hal::{CanFrame, Duration, Instant};

const ID: u8 = 3;
const REPLY: u16 = 0x13;
const JOINT: MitJoint = MitJoint {
    model: MitModel::Dm4340,
    reply_id: REPLY,
    kp: 70.0,
    kd: 2.0,
    torque: 0.5,
};
const TIMEOUT: Duration = Duration::from_millis(50);
const PERIOD: Duration = Duration::from_millis(4);

/// The start of cycle `k`.
fn at(k: i64) -> Instant {
    Instant::ZERO + Duration::from_millis(4 * k)
}

fn master(fd: bool) -> MitMaster {
    MitMaster::new(ID, &JOINT, fd, TIMEOUT, Instant::ZERO).unwrap()
}

fn target(p: f64) -> MitTarget {
    MitTarget {
        position: p,
        velocity: 0.25,
        damp: false,
    }
}

/// A reply of motor `ID` in `state` at position `p`, 8 bytes.
fn reply(state: DamiaoState, p: f32) -> CanFrame {
    let r = MitReply {
        id: (state.nibble() << 4) | ID,
        p,
        v: 0.0,
        t: 0.0,
        temperature: Some(40),
        status: Some(33),
    };
    let mut buf = [0u8; 8];
    let n = r.encode(&JOINT.model.ranges(), &mut buf).unwrap();
    CanFrame::new(StandardId::new(REPLY).unwrap(), &buf[..n]).unwrap()
}

/// One cycle at `now`: the frame sent, then `answer` taken.
fn cycle(m: &mut MitMaster, now: Instant, p: f64, answer: Option<&CanFrame>) -> Option<CanFrame> {
    m.check(now);
    let f = m.frame(now, &target(p));
    if let Some(a) = answer {
        m.on_frame(now + Duration::from_micros(300), a);
    }
    f
}

/// Enables `m` at t = 0 with a reply at position `p`; returns the time of the next cycle.
fn enable(m: &mut MitMaster, p: f32) -> Instant {
    let f = cycle(m, Instant::ZERO, 0.0, Some(&reply(DamiaoState::Enabled, p))).unwrap();
    assert_eq!(DamiaoCommand::of(f.data()), Some(DamiaoCommand::Enable));
    assert_eq!(m.stage(), Stage::Enabled);
    Instant::ZERO + PERIOD
}

#[test]
fn enables_then_commands_the_target_with_the_joints_gains() {
    for fd in [false, true] {
        let mut m = master(fd);
        assert_eq!(m.stage(), Stage::Enabling);
        assert!(!m.is_enabled());
        // Until the motor answers, the enable frame, every cycle, on the command id.
        for k in 0..3i64 {
            let f = cycle(&mut m, at(k), 0.0, None).unwrap();
            assert_eq!(f.standard_id(), Some(u16::from(ID)));
            assert_eq!(f.data(), DamiaoCommand::Enable.data());
            assert_eq!((f.is_fd(), f.bit_rate_switch()), (fd, fd));
        }
        m.on_frame(at(3), &reply(DamiaoState::Enabled, 0.4));
        assert!(m.is_enabled());
        assert!((m.position().unwrap() - 0.4).abs() < 1e-3);
        assert_eq!(m.temperatures(), Some((40, 33)));
        let f = cycle(&mut m, at(4), 0.5, None).unwrap();
        let c = MitCommand::unpack(f.data(), &JOINT.model.ranges()).unwrap();
        assert!((c.p - 0.5).abs() < 4e-4, "{c:?}");
        assert!((c.v - 0.25).abs() < 0.01, "{c:?}");
        assert!(
            (c.kp - 70.0).abs() < 0.1 && (c.kd - 2.0).abs() < 0.01,
            "{c:?}"
        );
        assert!((c.t - 0.5).abs() < 0.01, "{c:?}");
        assert_eq!(m.counters().tpdo1, 1);
    }
}

#[test]
fn every_error_state_latches_a_fault_naming_it() {
    for n in 8..=0xE {
        let state = DamiaoState::of_nibble(n);
        let mut m = master(false);
        let now = enable(&mut m, 0.0);
        cycle(&mut m, now, 0.0, Some(&reply(state, 0.0)));
        assert_eq!(m.fault(), Some(DriveFault::MotorError(state)), "{state}");
        assert!(!m.is_enabled());
        // The first fault stays.
        cycle(
            &mut m,
            now + PERIOD,
            0.0,
            Some(&reply(DamiaoState::Overload, 0.0)),
        );
        assert_eq!(m.fault(), Some(DriveFault::MotorError(state)));
    }
}

#[test]
fn a_motor_that_reports_disabled_while_in_use_is_a_fault() {
    let mut m = master(false);
    let now = enable(&mut m, 0.0);
    cycle(&mut m, now, 0.0, Some(&reply(DamiaoState::Disabled, 0.0)));
    assert_eq!(m.fault(), Some(DriveFault::MotorDisabled));
}

#[test]
fn no_reply_within_the_timeout_is_a_lost_motor() {
    let mut m = master(false);
    let mut now = enable(&mut m, 0.0);
    // The first unanswered frame at 4 ms; by the check at 52 ms, 48 ms: inside the 50 ms
    // timeout; at 56 ms, 52 ms: beyond it.
    for _ in 0..13 {
        cycle(&mut m, now, 0.0, None);
        now += PERIOD;
    }
    assert_eq!(m.fault(), None);
    cycle(&mut m, now, 0.0, None);
    assert_eq!(m.fault(), Some(DriveFault::ReplyLost));
}

#[test]
fn a_motor_that_never_enables_times_out() {
    let mut m = master(false);
    let mut now = Instant::ZERO;
    while now < Instant::from_millis(1_100) {
        // Answers, but disabled: the timeout on replies never runs out.
        cycle(&mut m, now, 0.0, Some(&reply(DamiaoState::Disabled, 0.0)));
        now += PERIOD;
    }
    assert_eq!(m.fault(), Some(DriveFault::EnableTimeout));
    assert_eq!(m.frame(now, &target(0.0)), None);
}

#[test]
fn bad_replies_are_refused_and_change_nothing() {
    let mut m = master(false);
    let now = enable(&mut m, 0.2);
    let good = reply(DamiaoState::Enabled, 0.2);
    let id = StandardId::new(REPLY).unwrap();
    let mut wrong_motor = good.data().to_vec();
    wrong_motor[0] = 0x10 | (ID + 1);
    let mut unknown_state = good.data().to_vec();
    unknown_state[0] = 0x30 | ID;
    let bad = [
        CanFrame::new(id, &good.data()[..5]).unwrap(),
        CanFrame::new(id, &[]).unwrap(),
        CanFrame::new_fd(id, &[0x11; 12], true).unwrap(),
        CanFrame::new(id, &wrong_motor).unwrap(),
        CanFrame::new(id, &unknown_state).unwrap(),
        CanFrame::new_remote(id, 8).unwrap(),
    ];
    for f in &bad {
        cycle(&mut m, now, 1.0, Some(f));
    }
    assert_eq!(m.counters().bad, bad.len() as u32);
    assert_eq!(m.fault(), None);
    assert!((m.position().unwrap() - 0.2).abs() < 1e-3);
    assert!(m.is_enabled());
}

#[test]
fn reset_clears_the_error_first_then_enables() {
    let mut m = master(false);
    let now = enable(&mut m, 0.0);
    cycle(
        &mut m,
        now,
        0.0,
        Some(&reply(DamiaoState::OverCurrent, 0.0)),
    );
    m.reset(now + PERIOD);
    let f = cycle(
        &mut m,
        now + PERIOD,
        0.0,
        Some(&reply(DamiaoState::Disabled, 0.0)),
    )
    .unwrap();
    assert_eq!(DamiaoCommand::of(f.data()), Some(DamiaoCommand::ClearError));
    let f = cycle(
        &mut m,
        now + PERIOD + PERIOD,
        0.0,
        Some(&reply(DamiaoState::Enabled, 0.0)),
    )
    .unwrap();
    assert_eq!(DamiaoCommand::of(f.data()), Some(DamiaoCommand::Enable));
    assert!(m.is_enabled());
}

#[test]
fn disable_then_set_zero_only_on_request_and_only_disabled() {
    let mut m = master(false);
    let now = enable(&mut m, 0.0);
    assert!(
        !m.request_set_zero(),
        "an enabled motor's zero is never set"
    );
    m.disable();
    let f = cycle(&mut m, now, 0.0, None).unwrap();
    assert_eq!(DamiaoCommand::of(f.data()), Some(DamiaoCommand::Disable));
    assert!(!m.is_disabled(), "not before the motor says so");
    assert!(!m.request_set_zero());
    m.on_frame(now, &reply(DamiaoState::Disabled, 0.0));
    assert!(m.is_disabled());
    assert_eq!(m.fault(), None, "disabled when asked is no fault");
    assert!(m.request_set_zero());
    let f = cycle(&mut m, now + PERIOD, 0.0, None).unwrap();
    assert_eq!(DamiaoCommand::of(f.data()), Some(DamiaoCommand::SetZero));
    let f = cycle(&mut m, now + PERIOD + PERIOD, 0.0, None).unwrap();
    assert_eq!(DamiaoCommand::of(f.data()), Some(DamiaoCommand::Disable));
}

#[test]
fn the_estop_sends_damping_only() {
    let mut m = master(false);
    let now = enable(&mut m, 0.3);
    m.check(now);
    let f = m
        .frame(
            now,
            &MitTarget {
                position: 1.0,
                velocity: 1.0,
                damp: true,
            },
        )
        .unwrap();
    let c = MitCommand::unpack(f.data(), &JOINT.model.ranges()).unwrap();
    // Zero torque and velocity are the middle of their 12-bit ranges: within half a step.
    assert_eq!(c.kp, 0.0);
    assert!(
        c.t.abs() < 0.01 && c.v.abs() < 0.01 && (c.kd - 2.0).abs() < 0.01,
        "{c:?}"
    );
    assert!((c.p - 0.3).abs() < 1e-3, "holds no target: {c:?}");
}

fn any_frame() -> impl Strategy<Value = CanFrame> {
    let id = prop_oneof![Just(REPLY), 0u16..0x800];
    (
        id,
        proptest::collection::vec(any::<u8>(), 0..=8),
        any::<bool>(),
    )
        .prop_map(|(id, data, fd)| {
            let id = StandardId::new(id).unwrap();
            if fd {
                CanFrame::new_fd(id, &data, true).unwrap()
            } else {
                CanFrame::new(id, &data).unwrap()
            }
        })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn arbitrary_replies_never_set_the_zero_nor_command_a_disabled_motor(
        steps in proptest::collection::vec(
            (any_frame(), -20.0f64..20.0, any::<bool>(), 0u8..20), 1..300)
    ) {
        let mut m = master(false);
        let mut now = Instant::ZERO;
        let mut seen_enabled = false;
        for (f, p, damp, op) in steps {
            m.check(now);
            match op {
                0 => m.reset(now),
                1 => m.disable(),
                2 => { m.request_set_zero(); }
                _ => {}
            }
            let zero_asked = op == 2 && m.is_disabled();
            if let Some(out) = m.frame(now, &MitTarget { position: p, velocity: p, damp }) {
                prop_assert_eq!(out.standard_id(), Some(u16::from(ID)));
                prop_assert_eq!(out.dlc(), 8);
                match DamiaoCommand::of(out.data()) {
                    Some(DamiaoCommand::SetZero) => prop_assert!(zero_asked),
                    Some(_) => {}
                    None => prop_assert!(seen_enabled, "an MIT command before any enabled reply"),
                }
            }
            m.on_frame(now, &f);
            if m.state() == Some(DamiaoState::Enabled) {
                seen_enabled = true;
            }
            prop_assert!(m.position().is_none_or(f64::is_finite));
            now += PERIOD;
        }
    }
}
