//! The robot the firmware runs: the default 20-DoF robot ([`RobotConfig::bimanual`]: its
//! groups, buses, limits and 250 Hz timing) with every joint an MIT motor.
//!
//! Arms take OpenArm's motors and gains (configs/openarm.toml): J1–J2 DM-J8009, J3–J4
//! DM-J4340, J5–J7 DM-J4310, kp 70 70 70 60 10 10 10, kd 2.75 2.5 2.0 2.0 0.7 0.6 0.5. The
//! torso takes a DM-J4340 (lift, in m) and a DM-J8009 (pitch), the head two DM-J4310. The
//! grippers run 0–100 % at up to 200 %/s, beyond a Damiao model's ±12.5 rad and ±30 rad/s:
//! they get a custom range (p ±128, v ±256). Each motor replies on its command id + 0x10.

use seam_can_protocol::{MitModel, MitRanges};
use seam_controller::config::{DriveKind, MitJoint, RobotConfig, Unit};

/// Model, kp and kd of the motor of joint `i` (0-based) of group `group`.
fn motor(group: &str, unit: Unit, i: usize) -> (MitModel, f32, f32) {
    const ARM: [(MitModel, f32, f32); 7] = [
        (MitModel::Dm8009, 70.0, 2.75),
        (MitModel::Dm8009, 70.0, 2.5),
        (MitModel::Dm4340, 70.0, 2.0),
        (MitModel::Dm4340, 60.0, 2.0),
        (MitModel::Dm4310, 10.0, 0.7),
        (MitModel::Dm4310, 10.0, 0.6),
        (MitModel::Dm4310, 10.0, 0.5),
    ];
    match (group, unit) {
        (_, Unit::Percent) => match MitRanges::new(128.0, 256.0, 500.0, 5.0, 10.0) {
            Some(r) => (MitModel::Custom(r), 5.0, 0.1),
            None => (MitModel::Dm4310, 5.0, 0.1),
        },
        ("torso", Unit::M) => (MitModel::Dm4340, 70.0, 2.5),
        ("torso", _) => (MitModel::Dm8009, 70.0, 2.5),
        ("head", _) => (MitModel::Dm4310, 10.0, 0.7),
        _ => ARM.get(i).copied().unwrap_or((MitModel::Dm4310, 10.0, 0.5)),
    }
}

/// The default robot with MIT motors everywhere.
pub fn robot() -> RobotConfig {
    let mut r = RobotConfig::bimanual();
    for g in r.groups_mut() {
        let name = g.name;
        for (i, j) in g.joints_mut().iter_mut().enumerate() {
            let (model, kp, kd) = motor(name.as_str(), j.unit, i);
            j.drive = DriveKind::Mit(MitJoint {
                model,
                reply_id: u16::from(j.node) + 0x10,
                kp,
                kd,
                torque: 0.0,
            });
        }
    }
    r
}
