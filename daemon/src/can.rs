//! The daemon's CAN side: one bus per configured bus, either Linux SocketCAN interfaces or
//! the simulated drives in process on sim-bus buses advanced in real time.

use seam_controller::config::RobotConfig;
use seam_hal::{BusError, CanFrame, Instant};
use seam_sim_bus::port::SendError;
use seam_sim_bus::world::{BusId, NodeHandle, SimWorld};
use seam_sim_bus::SimPort;
use seam_world::drives::{add_buses, attach_drive, true_state};
use serde::Serialize;

/// The error for `socketcan:` in a build without SocketCAN.
pub const NO_SOCKETCAN: &str =
    "this seam was built without SocketCAN support (feature socketcan of seam-cli)";

/// Most frames read from one bus in one period: a babbling bus cannot stall the loop.
pub const MAX_RX_PER_PERIOD: usize = 1_024;

/// Which CAN backend `--can` names.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum CanSpec {
    /// `sim`.
    Sim,
    /// `socketcan:IFACE[,IFACE...]`.
    SocketCan(Vec<String>),
}

impl CanSpec {
    /// Parses `sim` or `socketcan:IFACE[,IFACE...]`.
    ///
    /// # Errors
    /// Anything else, or an empty interface name.
    pub fn parse(s: &str) -> Result<Self, String> {
        if s == "sim" {
            return Ok(CanSpec::Sim);
        }
        let list = s
            .strip_prefix("socketcan:")
            .ok_or_else(|| format!("--can {s:?}: expected sim or socketcan:IFACE[,IFACE...]"))?;
        let names: Vec<String> = list.split(',').map(str::to_string).collect();
        if names.iter().any(String::is_empty) {
            return Err(format!("--can {s:?}: empty interface name"));
        }
        Ok(CanSpec::SocketCan(names))
    }

    /// Checks one interface per configured bus.
    ///
    /// # Errors
    /// The counts differ; the message names the configured buses.
    pub fn check(&self, config: &RobotConfig) -> Result<(), String> {
        if let CanSpec::SocketCan(names) = self {
            let want: Vec<&str> = config.buses().iter().map(|b| b.name.as_str()).collect();
            if names.len() != want.len() {
                return Err(format!(
                    "--can names {} interface(s), the configuration has {} bus(es) ({}): give one interface per bus, in that order",
                    names.len(),
                    want.len(),
                    want.join(", ")
                ));
            }
        }
        Ok(())
    }
}

/// Traffic and errors of one bus.
#[derive(Clone, Debug, Default, Serialize, PartialEq, Eq)]
pub struct BusCounters {
    /// Interface (or simulated bus) name.
    pub name: String,
    /// Frames received.
    pub rx: u64,
    /// Frames sent.
    pub tx: u64,
    /// Frames not sent because the transmit queue was full.
    pub tx_dropped: u64,
    /// Transmit errors (bus-off, I/O).
    pub tx_errors: u64,
    /// Receive errors (bus-off, I/O) and overruns.
    pub rx_errors: u64,
    /// Periods that hit [`MAX_RX_PER_PERIOD`].
    pub rx_capped: u64,
    /// SYNC frames sent.
    pub syncs: u64,
    /// Shortest interval between two SYNCs sent, µs (by the clock when each was sent).
    pub sync_interval_min_us: Option<u64>,
    /// Longest.
    pub sync_interval_max_us: Option<u64>,
    /// When the last SYNC was sent, µs.
    #[serde(skip)]
    pub last_sync_us: Option<u64>,
}

impl BusCounters {
    /// Counts a SYNC sent at `t_us`, with the interval since the last.
    pub fn on_sync(&mut self, t_us: u64) {
        self.syncs += 1;
        if let Some(last) = self.last_sync_us {
            let gap = t_us.saturating_sub(last);
            self.sync_interval_min_us = Some(self.sync_interval_min_us.map_or(gap, |m| m.min(gap)));
            self.sync_interval_max_us = Some(self.sync_interval_max_us.map_or(gap, |m| m.max(gap)));
        }
        self.last_sync_us = Some(t_us);
    }
}

/// The in-process simulated drives.
pub struct SimBackend {
    world: SimWorld,
    buses: Vec<BusId>,
    ports: Vec<SimPort>,
    /// (bus index, node handle) per DoF.
    drives: Vec<(usize, NodeHandle)>,
    vmax: Vec<f64>,
}

impl SimBackend {
    /// The drives of `config` on buses named as configured, their faults seeded by `seed`.
    #[must_use]
    pub fn new(config: &RobotConfig, seed: u64) -> Self {
        let mut world = SimWorld::new(seed);
        let buses: Vec<BusId> = add_buses(&mut world, config);
        let ports = buses.iter().map(|b| world.port(*b)).collect();
        // In DoF order, as the controller numbers its drives.
        let drives = config
            .joints()
            .map(|j| {
                let bus = usize::from(j.group.bus);
                // A checked RobotConfig's groups name its own buses.
                #[allow(clippy::indexing_slicing)]
                let id = buses[bus];
                (bus, attach_drive(&mut world, id, j.joint, |_| {}))
            })
            .collect();
        SimBackend {
            world,
            buses,
            ports,
            drives,
            vmax: config.joints().map(|j| j.joint.limits.vmax).collect(),
        }
    }

    /// The drives' true speed: max over DoF of |v|/vmax.
    #[must_use]
    pub fn speed_ratio(&self) -> f64 {
        self.drives
            .iter()
            .zip(&self.vmax)
            .filter_map(|((_, h), vmax)| true_state(&self.world, *h).map(|(_, v)| v.abs() / vmax))
            .fold(0.0, f64::max)
    }

    /// Highest utilisation of any bus so far.
    #[must_use]
    pub fn utilisation_max(&self) -> f64 {
        self.buses
            .iter()
            .map(|b| self.world.stats(*b).utilisation())
            .fold(0.0, f64::max)
    }
}

/// Open SocketCAN interfaces.
#[cfg(feature = "socketcan")]
pub struct SocketCanBackend {
    buses: Vec<seam_hal::socketcan::SocketCanBus>,
}

/// The CAN side.
pub enum CanBackend {
    /// Simulated drives in process.
    Sim(Box<SimBackend>),
    /// Real interfaces.
    #[cfg(feature = "socketcan")]
    SocketCan(SocketCanBackend),
}

impl CanBackend {
    /// Opens what `spec` names for `config`.
    ///
    /// # Errors
    /// An interface cannot be opened (the message names it and the OS error).
    pub fn open(
        spec: &CanSpec,
        config: &RobotConfig,
        seed: u64,
    ) -> Result<(Self, Vec<BusCounters>), String> {
        spec.check(config)?;
        match spec {
            CanSpec::Sim => {
                let counters = config
                    .buses()
                    .iter()
                    .map(|b| BusCounters {
                        name: b.name.as_str().to_string(),
                        ..BusCounters::default()
                    })
                    .collect();
                Ok((
                    CanBackend::Sim(Box::new(SimBackend::new(config, seed))),
                    counters,
                ))
            }
            #[cfg(feature = "socketcan")]
            CanSpec::SocketCan(names) => {
                let mut buses = Vec::new();
                for n in names {
                    let bus = seam_hal::socketcan::SocketCanBus::open(n)
                        .map_err(|e| format!("cannot open CAN interface {n}: {e}"))?;
                    buses.push(bus);
                }
                let counters = names
                    .iter()
                    .map(|n| BusCounters {
                        name: n.clone(),
                        ..BusCounters::default()
                    })
                    .collect();
                Ok((CanBackend::SocketCan(SocketCanBackend { buses }), counters))
            }
            #[cfg(not(feature = "socketcan"))]
            CanSpec::SocketCan(_) => Err(NO_SOCKETCAN.to_string()),
        }
    }

    /// Brings the simulated world up to `now` (nothing for real interfaces).
    #[allow(irrefutable_let_patterns)]
    pub fn advance(&mut self, now: Instant) {
        if let CanBackend::Sim(s) = self {
            s.world.run_until(now);
        }
    }

    /// Hands every waiting frame to `rx(bus, time, frame)`: for simulated buses the time
    /// the frame's transmission ended, for real ones `now`.
    pub fn receive(
        &mut self,
        now: Instant,
        counters: &mut [BusCounters],
        rx: &mut dyn FnMut(u8, Instant, &CanFrame),
    ) {
        let _ = now;
        match self {
            CanBackend::Sim(s) => {
                for (i, (port, c)) in s.ports.iter().zip(counters.iter_mut()).enumerate() {
                    let mut n = 0;
                    while n < MAX_RX_PER_PERIOD {
                        let Some((t, f)) = port.receive() else { break };
                        n += 1;
                        c.rx += 1;
                        rx(i as u8, t, &f);
                    }
                    if n == MAX_RX_PER_PERIOD {
                        c.rx_capped += 1;
                    }
                }
            }
            #[cfg(feature = "socketcan")]
            CanBackend::SocketCan(s) => {
                for (i, (bus, c)) in s.buses.iter_mut().zip(counters.iter_mut()).enumerate() {
                    let mut n = 0;
                    while n < MAX_RX_PER_PERIOD {
                        match bus.try_receive() {
                            Ok(Some(f)) => {
                                n += 1;
                                c.rx += 1;
                                rx(i as u8, now, &f);
                            }
                            Ok(None) => break,
                            Err(BusError::Overrun) => c.rx_errors += 1,
                            Err(_) => {
                                c.rx_errors += 1;
                                break;
                            }
                        }
                    }
                    if n == MAX_RX_PER_PERIOD {
                        c.rx_capped += 1;
                    }
                }
            }
        }
    }

    /// Sends `frame` on bus `bus` (a full queue drops it, counted).
    ///
    /// Returns `true` if the frame went out.
    pub fn transmit(&mut self, bus: u8, frame: &CanFrame, counters: &mut [BusCounters]) -> bool {
        let Some(c) = counters.get_mut(usize::from(bus)) else {
            return false;
        };
        let r: Result<bool, BusError> = match self {
            CanBackend::Sim(s) => match s.ports.get(usize::from(bus)).map(|p| p.send(*frame)) {
                Some(Ok(())) => Ok(true),
                Some(Err(SendError::QueueFull)) => Ok(false),
                Some(Err(SendError::BusOff)) => Err(BusError::BusOff),
                None => Err(BusError::Io),
            },
            #[cfg(feature = "socketcan")]
            CanBackend::SocketCan(s) => match s.buses.get_mut(usize::from(bus)) {
                Some(b) => b.try_transmit(frame),
                None => Err(BusError::Io),
            },
        };
        match r {
            Ok(true) => {
                c.tx += 1;
                true
            }
            Ok(false) => {
                c.tx_dropped += 1;
                false
            }
            Err(_) => {
                c.tx_errors += 1;
                false
            }
        }
    }

    /// The simulated drives, if this is the simulation.
    #[must_use]
    pub fn sim(&self) -> Option<&SimBackend> {
        match self {
            CanBackend::Sim(s) => Some(s),
            #[cfg(feature = "socketcan")]
            CanBackend::SocketCan(_) => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn can_spec_parsing() {
        assert_eq!(CanSpec::parse("sim"), Ok(CanSpec::Sim));
        assert_eq!(
            CanSpec::parse("socketcan:vcan0,vcan1"),
            Ok(CanSpec::SocketCan(vec!["vcan0".into(), "vcan1".into()]))
        );
        assert!(CanSpec::parse("socketcan:").is_err());
        assert!(CanSpec::parse("socketcan:a,,b").is_err());
        assert!(CanSpec::parse("vcan0").is_err());
        let c = RobotConfig::bimanual();
        let e = CanSpec::SocketCan(vec!["vcan0".into()])
            .check(&c)
            .unwrap_err();
        assert!(e.contains("one interface per bus"), "{e}");
        let all = c
            .buses()
            .iter()
            .map(|b| b.name.as_str().to_string())
            .collect();
        assert!(CanSpec::SocketCan(all).check(&c).is_ok());
    }

    #[test]
    fn sim_backend_boots_the_drives_and_reports_their_heartbeats() {
        let c = RobotConfig::bimanual();
        let (mut be, mut counters) = CanBackend::open(&CanSpec::Sim, &c, 1).unwrap();
        be.advance(Instant::from_millis(250));
        let mut heartbeats = 0;
        be.receive(Instant::from_millis(250), &mut counters, &mut |_, t, f| {
            assert!(t <= Instant::from_millis(250));
            if (0x701..=0x77F).contains(&f.raw_id()) {
                heartbeats += 1;
            }
        });
        // Boot-up plus heartbeats at 100 and 200 ms from every drive.
        assert_eq!(heartbeats, 3 * c.dof());
        assert_eq!(
            counters.iter().map(|c| c.rx).sum::<u64>(),
            3 * c.dof() as u64
        );
        let sync: CanFrame = "080#".parse().unwrap();
        assert!(be.transmit(0, &sync, &mut counters));
        assert!(!be.transmit(99, &sync, &mut counters));
        assert_eq!(counters[0].tx, 1);
        assert_eq!(be.sim().map(SimBackend::speed_ratio), Some(0.0));
    }
}
