//! The OpenArm v1 of `configs/openarm.toml`, built in code: two 7-joint arms with a gripper
//! each, Damiao motors in MIT mode, one CAN FD bus per arm (1 Mbit/s nominal, 5 Mbit/s data,
//! bit-rate switch), both arms on the same motor ids.
//!
//! Everything here is the file's: ids (command 0x01..0x08, reply 0x11..0x18), models, gains,
//! limits and timing. `tests/openarm_config.rs` loads the file with the repository's own
//! loader (`world/src/config_file.rs`) and requires the two to be equal, field for field.

use seam_can_protocol::{MitModel, PdoLayout};
use seam_controller::config::{
    BusConfig, Component, DelayMode, DriveKind, GroupConfig, JointConfig, MitJoint, Name,
    RobotConfig, Unit,
};
use seam_limiter::JointLimits;

/// One joint of an arm (or the gripper), as the file gives it.
struct Motor {
    model: MitModel,
    kp: f32,
    kd: f32,
    min: f64,
    max: f64,
    vmax: f64,
    amax: f64,
    jmax: f64,
}

/// Motion limits: vmax (rad/s), amax (rad/s²), jmax (rad/s³), seam's first-deployment figures.
type Motion = (f64, f64, f64);
/// J1–J4 (DM-J8009, DM-J4340).
const SHOULDER: Motion = (2.0, 10.0, 100.0);
/// J5–J7 and the gripper (DM-J4310).
const WRIST: Motion = (3.0, 15.0, 150.0);

/// A motor of `model` with gains (kp, kd), range (min, max) in rad and motion limits.
const fn motor(
    model: MitModel,
    (kp, kd): (f32, f32),
    (min, max): (f64, f64),
    (vmax, amax, jmax): Motion,
) -> Motor {
    Motor {
        model,
        kp,
        kd,
        min,
        max,
        vmax,
        amax,
        jmax,
    }
}

/// J1..J7 of either arm: J1–J2 DM-J8009, J3–J4 DM-J4340, J5–J7 DM-J4310; the limits of
/// openarm_description's joint_limits.yaml. The figures are the file's, to its six decimals
/// (1.570796, not π/2): the host test compares them exactly.
#[allow(clippy::approx_constant)]
#[rustfmt::skip]
const ARM: [Motor; 7] = [
    motor(MitModel::Dm8009, (70.0, 2.75), (-1.396263, 3.490659), SHOULDER),
    motor(MitModel::Dm8009, (70.0, 2.5), (-1.745329, 1.745329), SHOULDER),
    motor(MitModel::Dm4340, (70.0, 2.0), (-1.570796, 1.570796), SHOULDER),
    motor(MitModel::Dm4340, (60.0, 2.0), (0.0, 2.443461), SHOULDER),
    motor(MitModel::Dm4310, (10.0, 0.7), (-1.570796, 1.570796), WRIST),
    motor(MitModel::Dm4310, (10.0, 0.6), (-0.785398, 0.785398), WRIST),
    motor(MitModel::Dm4310, (10.0, 0.5), (-1.570796, 1.570796), WRIST),
];

/// The gripper: a DM-J4310 from 0 rad (closed, its zero) to −1.0472 rad (open).
#[allow(clippy::approx_constant)] // −1.0472, the file's figure, not −π/3
const GRIPPER: Motor = motor(MitModel::Dm4310, (5.0, 0.1), (-1.0472, 0.0), WRIST);

/// Command id of the gripper; J1..J7 are 0x01..0x07.
const GRIPPER_ID: u8 = 0x08;
/// Every motor replies on its command id + 0x10 (Damiao's master id).
const REPLY_OFFSET: u16 = 0x10;

const fn name(s: &str) -> Name {
    match Name::new(s) {
        Some(n) => n,
        None => Name::EMPTY,
    }
}

const fn joint(name: Name, node: u8, m: &Motor) -> JointConfig {
    JointConfig {
        name,
        node,
        unit: Unit::Rad,
        counts_per_unit: 1.0,
        limits: JointLimits {
            min: m.min,
            max: m.max,
            vmax: m.vmax,
            amax: m.amax,
            jmax: m.jmax,
        },
        pdo: PdoLayout::CSP,
        drive: DriveKind::Mit(MitJoint {
            model: m.model,
            reply_id: node as u16 + REPLY_OFFSET,
            kp: m.kp,
            kd: m.kd,
            torque: 0.0,
        }),
    }
}

/// The arm `arm` ("arm_right") on bus `bus`: joints `arm_1`..`arm_7`.
const fn arm(arm: &str, bus: u8) -> GroupConfig {
    let mut g = GroupConfig::new(name(arm), Component::Arm, bus);
    let mut i = 0;
    while i < ARM.len() {
        let n = (i + 1) as u8;
        let joint_name = match Name::with_index(arm, n) {
            Some(x) => x,
            None => Name::EMPTY,
        };
        let _ = g.push(joint(joint_name, n, &ARM[i]));
        i += 1;
    }
    g
}

/// The gripper group `gripper` ("gripper_right") on bus `bus`: one joint of the same name.
const fn gripper(gripper: &str, bus: u8) -> GroupConfig {
    let mut g = GroupConfig::new(name(gripper), Component::Gripper, bus);
    let _ = g.push(joint(name(gripper), GRIPPER_ID, &GRIPPER));
    g
}

/// A CAN FD bus at 1 Mbit/s nominal and 5 Mbit/s data.
const fn fd_bus(bus: &str) -> BusConfig {
    BusConfig {
        name: name(bus),
        bitrate: 1_000_000,
        data_bitrate: 5_000_000,
    }
}

/// The OpenArm: bus 0 `can0` carries the right arm and gripper, bus 1 `can1` the left.
#[must_use]
pub const fn openarm() -> RobotConfig {
    let mut r = RobotConfig::new();
    r.servo_hz = 250;
    r.frame_hz = 10;
    r.h = 24;
    r.s = 4;
    r.d_est = 8;
    r.delay_mode = DelayMode::Fixed;
    r.max_bus_load = 0.7;
    r.upstream_timeout_ms = 2000;
    r.max_chunk_age_ms = 3000;
    r.future_tolerance_ms = 5;
    r.reply_timeout_ms = 50;
    let _ = r.push_bus(fd_bus("can0"));
    let _ = r.push_bus(fd_bus("can1"));
    let _ = r.push_group(arm("arm_right", 0));
    let _ = r.push_group(gripper("gripper_right", 0));
    let _ = r.push_group(arm("arm_left", 1));
    let _ = r.push_group(gripper("gripper_left", 1));
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validates_and_has_16_mit_joints_on_two_fd_buses() {
        let c = openarm();
        c.validate().unwrap();
        assert_eq!(c.dof(), 16);
        assert!(c.buses().iter().all(|b| b.is_fd()));
        assert!(c.joints().all(|j| j.joint.mit().is_some()));
        let names: [&str; 2] = [
            c.joints().nth(6).unwrap().joint.name.as_str(),
            c.joints().nth(15).unwrap().joint.name.as_str(),
        ];
        assert_eq!(names, ["arm_right_7", "gripper_left"]);
    }
}
