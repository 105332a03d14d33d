//! The simulated CiA 402 drives of a configuration: one [`Cia402Drive`] per joint, with a
//! plant sized from the joint's limits, as `seam sim` sets them up. Used in process by
//! `seam run --can sim` and on real interfaces by `seam drives`.

use seam_controller::config::RobotConfig;
use seam_hal::Instant;
use seam_sim_bus::drive::{
    Cia402Drive, DriveConfig, PdoDefaults, PdoMap, MAP_CONTROLWORD, MAP_MODE_DISPLAY,
    MAP_POSITION_ACTUAL, MAP_STATUSWORD, MAP_TARGET_POSITION, MAP_TORQUE_OFFSET,
    MAP_VELOCITY_ACTUAL,
};
use seam_sim_bus::plant::PlantConfig;

/// The drive of one joint: its node id and counts, at mid-range, with a plant that can
/// follow the joint's limits with margin (twice the velocity limit, four times the
/// acceleration), a following-error window and a quick stop at the joint's acceleration
/// limit. It powers up at `boot_time`.
///
/// The window is the larger of 5 % of the range and 100 ms of travel at the velocity limit
/// (at least 0.1 unit): a drive's position loop lags its reference by a few milliseconds,
/// and a late SYNC holds the interpolated reference until the next target arrives, so a
/// fast joint with a short range (a gripper) needs the time-based bound.
#[must_use]
pub fn drive_config(
    joint: &seam_controller::config::JointConfig,
    boot_time: Instant,
) -> DriveConfig {
    let lim = &joint.limits;
    let mut cfg = DriveConfig::new(joint.node);
    cfg.counts_per_unit = joint.counts_per_unit;
    cfg.initial_position = (lim.min + lim.max) / 2.0;
    let inertia = 0.01;
    cfg.plant = PlantConfig {
        inertia,
        damping: 0.1,
        torque_limit: inertia * lim.amax * 4.0 + 0.1 * lim.vmax * 2.0,
        velocity_limit: lim.vmax * 2.0,
    };
    cfg.following_error_window = following_error_window(lim.max - lim.min, lim.vmax);
    cfg.quick_stop_deceleration = lim.amax;
    cfg.boot_time = boot_time;
    (cfg.pdo_defaults, cfg.pdos_valid_at_boot) = shipped_pdos(joint.node);
    cfg
}

/// The PDO mapping a simulated drive ships with, which commissioning must replace: the
/// configured layout on a third of the nodes, a vendor's typical layout on another third
/// (TPDO1 statusword and mode display, TPDO2 position and velocity actual, RPDO1 with a
/// torque offset), and on the rest every PDO shipped disabled. A run that moves proves the
/// master wrote the mapping.
#[must_use]
pub fn shipped_pdos(node: u8) -> (PdoDefaults, bool) {
    match node % 3 {
        0 => (PdoDefaults::default(), true),
        1 => (
            PdoDefaults {
                rpdo1: PdoMap::new(&[MAP_CONTROLWORD, MAP_TARGET_POSITION, MAP_TORQUE_OFFSET])
                    .unwrap_or(PdoMap::EMPTY),
                tpdo1: PdoMap::new(&[MAP_STATUSWORD, MAP_MODE_DISPLAY]).unwrap_or(PdoMap::EMPTY),
                tpdo2: PdoMap::new(&[MAP_POSITION_ACTUAL, MAP_VELOCITY_ACTUAL])
                    .unwrap_or(PdoMap::EMPTY),
            },
            true,
        ),
        _ => (PdoDefaults::default(), false),
    }
}

/// The drives of every joint, grouped by bus index (in configuration order), each list in
/// DoF order.
#[must_use]
pub fn drives_per_bus(config: &RobotConfig, boot_time: Instant) -> Vec<Vec<Cia402Drive>> {
    let mut buses: Vec<Vec<Cia402Drive>> = config.buses().iter().map(|_| Vec::new()).collect();
    for j in config.joints() {
        if let Some(list) = buses.get_mut(usize::from(j.group.bus)) {
            list.push(Cia402Drive::new(drive_config(j.joint, boot_time)));
        }
    }
    buses
}

/// Following-error window of a joint with this range and velocity limit, in its units: see
/// [`drive_config`].
#[must_use]
pub fn following_error_window(range: f64, vmax: f64) -> f64 {
    (0.05 * range).max(0.1 * vmax).max(0.1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_drive_per_joint_on_its_bus_at_mid_range() {
        let c = RobotConfig::bimanual();
        let per_bus = drives_per_bus(&c, Instant::from_millis(5));
        assert_eq!(per_bus.len(), c.buses().len());
        assert_eq!(per_bus.iter().map(Vec::len).sum::<usize>(), c.dof());
        for j in c.joints() {
            let list = &per_bus[usize::from(j.group.bus)];
            let d = list
                .iter()
                .find(|d| d.config().node_id == j.joint.node)
                .expect("drive for joint");
            let mid = (j.joint.limits.min + j.joint.limits.max) / 2.0;
            assert!((d.position() - mid).abs() < 1e-12);
            assert_eq!(d.config().counts_per_unit, j.joint.counts_per_unit);
            assert_eq!(d.config().boot_time, Instant::from_millis(5));
        }
    }
}
