//! The simulated drives of a configuration: one [`Cia402Drive`] per CiA 402 joint and one
//! [`MitDrive`] per MIT joint, with a plant sized from the joint's limits, as `seam sim`
//! sets them up. Used in process by `seam run --can sim` and on real interfaces by
//! `seam drives`.

use seam_controller::config::{JointConfig, MitJoint, RobotConfig};
use seam_hal::Instant;
use seam_sim_bus::drive::{
    Cia402Drive, DriveConfig, PdoDefaults, PdoMap, MAP_CONTROLWORD, MAP_MODE_DISPLAY,
    MAP_POSITION_ACTUAL, MAP_STATUSWORD, MAP_TARGET_POSITION, MAP_TORQUE_OFFSET,
    MAP_VELOCITY_ACTUAL,
};
use seam_sim_bus::mit::{MitDrive, MitDriveConfig};
use seam_sim_bus::plant::PlantConfig;
use seam_sim_bus::{BusId, NodeHandle, SimWorld};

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
    cfg.plant = plant_config(joint);
    cfg.following_error_window = following_error_window(lim.max - lim.min, lim.vmax);
    cfg.quick_stop_deceleration = lim.amax;
    cfg.boot_time = boot_time;
    (cfg.pdo_defaults, cfg.pdos_valid_at_boot) = shipped_pdos(joint.node);
    cfg
}

/// The plant of a joint's simulated drive: inertia 0.01, damping 0.1, and a motor that can
/// follow the joint's limits with margin (twice the velocity limit, four times the
/// acceleration).
#[must_use]
pub fn plant_config(joint: &JointConfig) -> PlantConfig {
    let lim = &joint.limits;
    let inertia = 0.01;
    PlantConfig {
        inertia,
        damping: 0.1,
        torque_limit: inertia * lim.amax * 4.0 + 0.1 * lim.vmax * 2.0,
        velocity_limit: lim.vmax * 2.0,
    }
}

/// The simulated MIT motor of an MIT joint: its ids and model's ranges, at mid-range, with
/// the plant of [`plant_config`] (its torque limited by the model's range too, in the
/// motor), answering 100 µs after each frame. Its command timeout is off, as Damiao ships
/// it.
#[must_use]
pub fn mit_drive_config(joint: &JointConfig, mit: &MitJoint) -> MitDriveConfig {
    let lim = &joint.limits;
    let mut cfg = MitDriveConfig::new(u16::from(joint.node), mit.reply_id, mit.model.ranges());
    cfg.plant = plant_config(joint);
    cfg.initial_position = (lim.min + lim.max) / 2.0;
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

/// Adds `config`'s buses to `world`, in order (a CAN FD bus with its data bit rate).
pub fn add_buses(world: &mut SimWorld, config: &RobotConfig) -> Vec<BusId> {
    config
        .buses()
        .iter()
        .map(|b| {
            if b.is_fd() {
                world.add_fd_bus(b.name.as_str(), b.bitrate, b.data_bitrate)
            } else {
                world.add_bus(b.name.as_str(), b.bitrate)
            }
        })
        .collect()
}

/// Attaches the simulated drive of `joint` to `bus`: an [`MitDrive`] for an MIT joint, else
/// a [`Cia402Drive`] powering up at 0 whose configuration `setup` may change first.
pub fn attach_drive(
    world: &mut SimWorld,
    bus: BusId,
    joint: &JointConfig,
    setup: impl FnOnce(&mut DriveConfig),
) -> NodeHandle {
    if let Some(m) = joint.mit() {
        return world.attach(bus, MitDrive::new(mit_drive_config(joint, m)));
    }
    let mut cfg = drive_config(joint, Instant::ZERO);
    setup(&mut cfg);
    world.attach(bus, Cia402Drive::new(cfg))
}

/// The true position and velocity of the simulated drive or motor `h`.
#[must_use]
pub fn true_state(world: &SimWorld, h: NodeHandle) -> Option<(f64, f64)> {
    world
        .node::<Cia402Drive>(h)
        .map(|d| (d.position(), d.plant().velocity))
        .or_else(|| {
            world
                .node::<MitDrive>(h)
                .map(|m| (m.position(), m.plant().velocity))
        })
}

/// The simulated drives of one bus.
#[derive(Debug, Default)]
pub struct BusDrives {
    /// The CiA 402 drives, in DoF order.
    pub cia402: Vec<Cia402Drive>,
    /// The MIT motors, in DoF order.
    pub mit: Vec<MitDrive>,
}

/// The drives of every joint, grouped by bus index (in configuration order).
#[must_use]
pub fn drives_per_bus(config: &RobotConfig, boot_time: Instant) -> Vec<BusDrives> {
    let mut buses: Vec<BusDrives> = config
        .buses()
        .iter()
        .map(|_| BusDrives::default())
        .collect();
    for j in config.joints() {
        if let Some(bus) = buses.get_mut(usize::from(j.group.bus)) {
            match j.joint.mit() {
                Some(m) => bus.mit.push(MitDrive::new(mit_drive_config(j.joint, m))),
                None => bus
                    .cia402
                    .push(Cia402Drive::new(drive_config(j.joint, boot_time))),
            }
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
    fn an_mit_joint_gets_an_mit_motor_with_its_ids() {
        let c = crate::config_file::load(Some(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../configs/openarm.toml"
        ))))
        .unwrap();
        let per_bus = drives_per_bus(&c, Instant::from_millis(0));
        assert_eq!(per_bus.len(), 2);
        for bus in &per_bus {
            assert!(bus.cia402.is_empty());
            let ids: Vec<_> = bus
                .mit
                .iter()
                .map(|m| (m.config().command_id, m.config().reply_id))
                .collect();
            assert_eq!(ids, (1..=8).map(|i| (i, i + 0x10)).collect::<Vec<_>>());
        }
    }

    #[test]
    fn one_drive_per_joint_on_its_bus_at_mid_range() {
        let c = RobotConfig::bimanual();
        let per_bus = drives_per_bus(&c, Instant::from_millis(5));
        assert_eq!(per_bus.len(), c.buses().len());
        assert_eq!(
            per_bus.iter().map(|b| b.cia402.len()).sum::<usize>(),
            c.dof()
        );
        for j in c.joints() {
            let list = &per_bus[usize::from(j.group.bus)].cia402;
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
