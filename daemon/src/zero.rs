//! `seam zero`: makes an MIT motor's current position its zero, on the operator's explicit
//! command only (the controller never does it by itself).
//!
//! Per motor named, on its bus: the disable frame, a reply that says disabled (the zero is
//! written only to a motor without torque), the set-zero frame, then the disable frame again,
//! whose reply must report a position within two quanta of 0. The zero is kept in the
//! motor's flash. On a CAN FD bus the frames are FD frames with bit-rate switch, as in a run.

use std::path::PathBuf;

use seam_can_protocol::{DamiaoCommand, DamiaoState, MitReply};
use seam_controller::config::{JointConfig, RobotConfig};
use seam_hal::embedded_can::{Frame, StandardId};
use seam_hal::{CanFrame, Duration};
use serde::Serialize;

/// Arguments of `seam zero`.
#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// Robot configuration (TOML).
    #[arg(long)]
    pub config: PathBuf,
    /// `socketcan:IFACE[,IFACE...]`: one interface per configured bus, in order.
    #[arg(long)]
    pub can: String,
    /// The MIT joint whose zero to set (repeatable); the motor must be at rest where its
    /// zero belongs.
    #[arg(long, required = true)]
    pub joint: Vec<String>,
    /// Time allowed for each reply, ms.
    #[arg(long, default_value_t = 200)]
    pub timeout_ms: u64,
}

/// What setting one motor's zero did.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct ZeroReport {
    /// The joint.
    pub joint: String,
    /// The motor's command id.
    pub command_id: u16,
    /// The position it reported, disabled, before (rad).
    pub before: f64,
    /// The position it reported after the zero was set (rad).
    pub after: f64,
}

/// What one exchange gives back: the reply, `None` if none came in time, or what failed.
pub type Reply = Result<Option<CanFrame>, String>;

/// One request–reply exchange with a motor: sends `frame`, returns the first frame received
/// on `reply_id` within `timeout` (other frames are skipped), or `None`.
pub trait Exchange {
    /// # Errors
    /// The bus failed (the message says how).
    fn exchange(&mut self, frame: &CanFrame, reply_id: u16, timeout: Duration) -> Reply;
}

/// Sets the zero of `joint`'s motor over `bus` (FD frames if `fd`).
///
/// # Errors
/// The joint is not an MIT joint, the motor does not answer, does not disable, reports an
/// error, or does not report a position near 0 afterwards.
pub fn set_zero(
    bus: &mut dyn Exchange,
    joint: &JointConfig,
    fd: bool,
    timeout: Duration,
) -> Result<ZeroReport, String> {
    let name = joint.name.as_str();
    let m = joint.mit().ok_or_else(|| {
        format!("joint {name} is not an MIT joint: only MIT motors have a zero to set")
    })?;
    let ranges = m.model.ranges();
    let send = |bus: &mut dyn Exchange, c: DamiaoCommand| -> Result<MitReply, String> {
        let id = StandardId::new(u16::from(joint.node)).ok_or("bad command id")?;
        let data = c.data();
        let frame = if fd {
            CanFrame::new_fd(id, &data, true)
        } else {
            CanFrame::new(id, &data)
        }
        .ok_or("frame")?;
        let reply = bus
            .exchange(&frame, m.reply_id, timeout)?
            .ok_or_else(|| format!("joint {name}: no reply to {c:?} on 0x{:03X}", m.reply_id))?;
        let r = MitReply::decode(reply.data(), &ranges)
            .map_err(|e| format!("joint {name}: reply to {c:?}: {e}"))?;
        check_reply(name, joint.node, &r, c)?;
        Ok(r)
    };
    let before = send(bus, DamiaoCommand::Disable)?;
    send(bus, DamiaoCommand::SetZero)?;
    let after = send(bus, DamiaoCommand::Disable)?;
    let after_p = f64::from(after.p);
    if after_p.abs() > 2.0 * ranges.position_step() {
        return Err(format!(
            "joint {name}: the motor reports {after_p:.5} rad after set zero, not 0: the zero may not have been taken"
        ));
    }
    Ok(ZeroReport {
        joint: name.to_string(),
        command_id: u16::from(joint.node),
        before: f64::from(before.p),
        after: after_p,
    })
}

/// A reply to `c` is the motor's own (its id nibble) and says disabled.
fn check_reply(name: &str, node: u8, r: &MitReply, c: DamiaoCommand) -> Result<(), String> {
    if r.id & 0x0F != node & 0x0F {
        return Err(format!(
            "joint {name}: the reply to {c:?} names motor {}, not this one: check the ids",
            r.id & 0x0F
        ));
    }
    match DamiaoState::of_byte0(r.id) {
        DamiaoState::Disabled => Ok(()),
        s if s.is_error() => Err(format!(
            "joint {name}: the motor reports {s}: clear it (a fault reset) before setting its zero"
        )),
        s => Err(format!(
            "joint {name}: the motor reports {s} after {c:?}, not disabled: its zero is not set"
        )),
    }
}

/// The joints named, in the order given, with their buses.
///
/// # Errors
/// A name that is no joint of `config`.
pub fn joints<'a>(
    config: &'a RobotConfig,
    names: &[String],
) -> Result<Vec<(usize, &'a JointConfig)>, String> {
    names
        .iter()
        .map(|n| {
            config
                .joints()
                .find(|j| j.joint.name.as_str() == n)
                .map(|j| (usize::from(j.group.bus), j.joint))
                .ok_or_else(|| format!("no joint named {n:?}"))
        })
        .collect()
}

#[cfg(feature = "socketcan")]
struct Socket(seam_hal::socketcan::SocketCanBus);

#[cfg(feature = "socketcan")]
impl Exchange for Socket {
    fn exchange(&mut self, frame: &CanFrame, reply_id: u16, timeout: Duration) -> Reply {
        let start = std::time::Instant::now();
        let limit = std::time::Duration::from_micros(timeout.as_micros().max(0) as u64);
        while !self.0.try_transmit(frame).map_err(|e| e.to_string())? {
            if start.elapsed() > limit {
                return Err("transmit queue full".into());
            }
        }
        loop {
            let left = limit.saturating_sub(start.elapsed());
            if left.is_zero() {
                return Ok(None);
            }
            match self.0.receive_timeout(left) {
                Ok(f) if f.standard_id() == Some(reply_id) => return Ok(Some(f)),
                Ok(_) | Err(seam_hal::nb::Error::WouldBlock) => {}
                Err(seam_hal::nb::Error::Other(e)) => return Err(e.to_string()),
            }
        }
    }
}

/// `seam zero`.
///
/// # Errors
/// Anything [`set_zero`] refuses, or an interface that cannot be opened.
pub fn main(args: Args) -> Result<(), String> {
    let config = seam_world::config_file::load(Some(&args.config)).map_err(|e| e.to_string())?;
    let names = match crate::CanSpec::parse(&args.can)? {
        crate::CanSpec::SocketCan(n) => n,
        crate::CanSpec::Sim => {
            return Err("seam zero talks to real motors: --can socketcan:IFACE[,IFACE...]".into())
        }
    };
    crate::CanSpec::SocketCan(names.clone()).check(&config)?;
    let targets = joints(&config, &args.joint)?;
    let timeout = Duration::from_millis(i64::try_from(args.timeout_ms).unwrap_or(i64::MAX));
    #[cfg(feature = "socketcan")]
    return run(&config, &names, &targets, timeout);
    #[cfg(not(feature = "socketcan"))]
    {
        let _ = (targets, timeout);
        Err(crate::NO_SOCKETCAN.to_string())
    }
}

#[cfg(feature = "socketcan")]
fn run(
    config: &RobotConfig,
    names: &[String],
    targets: &[(usize, &JointConfig)],
    timeout: Duration,
) -> Result<(), String> {
    for (bus, joint) in targets {
        let iface = names.get(*bus).ok_or("bus")?;
        let fd = config.buses().get(*bus).is_some_and(|b| b.is_fd());
        let socket = seam_hal::socketcan::SocketCanBus::open(iface)
            .map_err(|e| format!("cannot open CAN interface {iface}: {e}"))?;
        let r = set_zero(&mut Socket(socket), joint, fd, timeout)?;
        println!(
            "seam zero: {} (command id 0x{:03X} on {iface}): zero set where it read {:.5} rad; it now reads {:.5} rad",
            r.joint, r.command_id, r.before, r.after
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use seam_hal::Instant;
    use seam_sim_bus::mit::{MitDrive, MitFault};
    use seam_sim_bus::{NodeHandle, SimPort, SimWorld};

    /// A motor on a simulated CAN FD bus, and a port to talk to it.
    struct Bench {
        world: SimWorld,
        port: SimPort,
        motor: NodeHandle,
        now: Instant,
    }

    impl Exchange for Bench {
        fn exchange(&mut self, frame: &CanFrame, reply_id: u16, timeout: Duration) -> Reply {
            self.port.send(*frame).map_err(|e| format!("{e:?}"))?;
            self.now += timeout;
            self.world.run_until(self.now);
            Ok(std::iter::from_fn(|| self.port.receive())
                .map(|(_, f)| f)
                .find(|f| f.standard_id() == Some(reply_id)))
        }
    }

    fn openarm() -> RobotConfig {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/openarm.toml");
        seam_world::config_file::load(Some(std::path::Path::new(path))).unwrap()
    }

    fn bench(config: &RobotConfig, joint: &JointConfig, at: f64) -> Bench {
        let mut world = SimWorld::new(1);
        let buses = seam_world::drives::add_buses(&mut world, config);
        let mut cfg = seam_world::drives::mit_drive_config(joint, joint.mit().unwrap());
        cfg.initial_position = at;
        let motor = world.attach(buses[0], MitDrive::new(cfg));
        let port = world.port(buses[0]);
        Bench {
            world,
            port,
            motor,
            now: Instant::ZERO,
        }
    }

    const T: Duration = Duration::from_millis(5);

    #[test]
    fn the_zero_is_taken_where_the_motor_stands() {
        let c = openarm();
        let (_, j) = joints(&c, &["arm_right_3".into()]).unwrap()[0];
        let mut b = bench(&c, j, 0.7);
        let r = set_zero(&mut b, j, true, T).unwrap();
        assert!((r.before - 0.7).abs() < 1e-3, "{r:?}");
        assert!(r.after.abs() < 1e-3, "{r:?}");
        let m = b.world.node::<MitDrive>(b.motor).unwrap();
        assert!((m.zero_offset() - 0.7).abs() < 1e-3);
        assert_eq!(m.state(), DamiaoState::Disabled);
        assert_eq!(r.command_id, 3);
    }

    #[test]
    fn a_motor_in_error_or_silent_or_a_cia402_joint_is_refused() {
        let c = openarm();
        let (_, j) = joints(&c, &["arm_right_1".into()]).unwrap()[0];
        let mut b = bench(&c, j, 0.2);
        b.world
            .node_mut::<MitDrive>(b.motor)
            .unwrap()
            .inject(Instant::ZERO, MitFault::Error(DamiaoState::OverCurrent));
        let e = set_zero(&mut b, j, true, T).unwrap_err();
        assert!(e.contains("over-current"), "{e}");
        assert_eq!(
            b.world.node::<MitDrive>(b.motor).unwrap().zero_offset(),
            0.0
        );
        let mut b = bench(&c, j, 0.2);
        b.world
            .node_mut::<MitDrive>(b.motor)
            .unwrap()
            .inject(Instant::ZERO, MitFault::Silent);
        let e = set_zero(&mut b, j, true, T).unwrap_err();
        assert!(e.contains("no reply"), "{e}");
        let bimanual = RobotConfig::bimanual();
        let (_, j) = joints(&bimanual, &["arm_left_1".into()]).unwrap()[0];
        let e = set_zero(&mut b, j, false, T).unwrap_err();
        assert!(e.contains("not an MIT joint"), "{e}");
        assert!(joints(&c, &["nope".into()]).is_err());
    }
}
