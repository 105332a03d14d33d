//! The frames that put every drive of a robot into a safe state, for a panic handler.
//!
//! A panic handler cannot run the controller (its state is what panicked), cannot allocate
//! and should not format: it can only write frames that were ready before. [`SafeFrames::of`]
//! computes them from the [`RobotConfig`] at start-up, one per drive:
//!
//! - **MIT motor** (Damiao DM-J and alike): the damping-only command the controller's own
//!   e-stop sends (`controller/src/mit.rs`): kp 0, the joint's kd, velocity 0, torque 0. With
//!   kp 0 the position field has no effect, so it is 0 here (the controller's e-stop puts the
//!   last reported position there; a panic handler does not know it). The motor brakes and
//!   holds no position, the way a CiA 402 quick stop does, and keeps doing so after the
//!   board has halted: an MIT motor applies its last command until the next one. Damiao's
//!   disable frame is not used: a disabled motor lets go entirely, and an arm under gravity
//!   falls; damping lets it sink slowly.
//! - **CiA 402 drive**: the quick stop controlword (0x0002) as an expedited SDO download to
//!   0x6040 (`2B 40 60 00 02 00 00 00` on 0x600 + node). The SDO acts at once; an RPDO1 would
//!   wait for a SYNC and carry a target position the handler does not have. The drive stops
//!   on its own quick-stop ramp (0x605A decides what follows).
//!
//! Frames go out in the configuration's order, classic or CAN FD (with bit-rate switch) as
//! the bus is, exactly as the controller sends them.

use seam_can_protocol::{Controlword, MitCommand, NodeId, SdoData, SdoRequest};
use seam_controller::config::{DriveKind, RobotConfig, MAX_DOF};
use seam_hal::embedded_can::{Frame, StandardId};
use seam_hal::CanFrame;

/// The controlword object.
const CONTROLWORD: u16 = 0x6040;

/// One frame per drive of a robot, and the bus it goes on.
#[derive(Clone, Debug, Default)]
pub struct SafeFrames {
    frames: heapless::Vec<(u8, CanFrame), MAX_DOF>,
    /// Drives for which no frame could be made (an id that is not a valid 11-bit or CANopen
    /// node id; a configuration that passed `RobotConfig::validate` has none).
    pub missing: u8,
}

impl SafeFrames {
    /// The safe-state frames of every drive of `config`.
    #[must_use]
    pub fn of(config: &RobotConfig) -> Self {
        let mut out = SafeFrames::default();
        for j in config.joints() {
            let bus = j.group.bus;
            let fd = config
                .buses()
                .get(usize::from(bus))
                .is_some_and(|b| b.is_fd());
            let frame = match &j.joint.drive {
                DriveKind::Mit(m) => damping(j.joint.node, m.kd, &m.model.ranges(), fd),
                DriveKind::Cia402 => quick_stop(j.joint.node),
            };
            match frame {
                Some(f) if out.frames.push((bus, f)).is_ok() => {}
                _ => out.missing = out.missing.saturating_add(1),
            }
        }
        out
    }

    /// Every frame with its bus index, in the configuration's joint order.
    #[must_use]
    pub fn frames(&self) -> &[(u8, CanFrame)] {
        &self.frames
    }

    /// The frames for bus `bus`, in order.
    pub fn on_bus(&self, bus: u8) -> impl Iterator<Item = &CanFrame> + '_ {
        self.frames
            .iter()
            .filter(move |(b, _)| *b == bus)
            .map(|(_, f)| f)
    }
}

/// The damping-only MIT command for the motor with command id `node`.
fn damping(node: u8, kd: f32, ranges: &seam_can_protocol::MitRanges, fd: bool) -> Option<CanFrame> {
    let data = MitCommand {
        p: 0.0,
        v: 0.0,
        kp: 0.0,
        kd,
        t: 0.0,
    }
    .pack(ranges)
    .ok()?;
    let id = StandardId::new(u16::from(node))?;
    if fd {
        CanFrame::new_fd(id, &data, true)
    } else {
        CanFrame::new(id, &data)
    }
}

/// The quick stop controlword for CiA 402 drive `node`, as an expedited SDO download.
fn quick_stop(node: u8) -> Option<CanFrame> {
    let node = NodeId::new(node)?;
    Some(
        SdoRequest::download(
            node,
            CONTROLWORD,
            0,
            SdoData::from_u16(Controlword::QUICK_STOP.0),
        )
        .emit(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::openarm::openarm;

    #[test]
    fn openarm_gets_damping_on_every_motor_as_fd_frames() {
        let c = openarm();
        let s = SafeFrames::of(&c);
        assert_eq!((s.frames().len(), s.missing), (16, 0));
        assert_eq!((s.on_bus(0).count(), s.on_bus(1).count()), (8, 8));
        for ((bus, f), j) in s.frames().iter().zip(c.joints()) {
            let m = j.joint.mit().unwrap();
            assert_eq!(*bus, j.group.bus);
            assert_eq!(f.standard_id(), Some(u16::from(j.joint.node)));
            assert!(f.is_fd() && f.bit_rate_switch());
            let r = m.model.ranges();
            let cmd = MitCommand::unpack(f.data(), &r).unwrap();
            assert_eq!(cmd.kp, 0.0);
            assert!((cmd.kd - m.kd).abs() <= r.kd_max() / 4095.0, "{cmd:?}");
            // Zero falls between two 12-bit codes: within one step of it.
            assert!(f64::from(cmd.v.abs()) <= r.velocity_step(), "{cmd:?}");
            assert!(cmd.t.abs() <= 2.0 * r.t_max() / 4095.0, "{cmd:?}");
        }
    }

    #[test]
    fn cia402_drives_get_the_quick_stop_controlword_by_sdo() {
        let c = RobotConfig::bimanual();
        let s = SafeFrames::of(&c);
        assert_eq!((s.frames().len(), s.missing), (c.dof(), 0));
        let (_, first) = s.frames()[0];
        let node = c.joints().next().unwrap().joint.node;
        assert_eq!(first.standard_id(), Some(0x600 + u16::from(node)));
        assert!(!first.is_fd());
        assert_eq!(
            first.data(),
            &[0x2B, 0x40, 0x60, 0x00, 0x02, 0x00, 0x00, 0x00]
        );
    }
}
