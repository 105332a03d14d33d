//! Simulated CiA 402 drives served on a real CAN interface: `seam drives`.
//!
//! The drives of the configuration (one [`seam_sim_bus::Cia402Drive`] per joint, with the
//! plant `seam run --can sim` uses, see [`seam_world::drives`]) run in real time on
//! one SocketCAN interface per configured bus, in configuration order, so that a daemon on
//! the same interfaces has drives to talk to. The loop sleeps until a frame arrives on any
//! interface or a drive has something due (a TPDO after a SYNC, a heartbeat, its monitor),
//! whichever comes first, then reads every waiting frame, lets each drive do what is due,
//! and writes what they produced ([`seam_sim_bus::DriveHost::service`]). The drives boot
//! when the command starts.
//! SIGINT/SIGTERM or `--duration` end it with a summary (JSON with `--json`).

use crate::{flush_logging, init_logging, CanSpec};
use seam_controller::config::RobotConfig;
use seam_hal::{CanBus, Instant};
use seam_sim_bus::{DriveHost, NmtState, PowerState};
use seam_world::drives::drives_per_bus;
use serde::Serialize;
use tracing::warn;

/// Arguments of `seam drives`.
#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// The robot configuration.
    #[command(flatten)]
    pub config: crate::ConfigArg,
    /// `socketcan:IFACE[,IFACE...]`: one interface per configured bus, in order.
    #[arg(long)]
    pub can: String,
    /// Stop after this many seconds.
    #[arg(long)]
    pub duration: Option<f64>,
    /// Longest sleep between two passes, µs.
    #[arg(long, default_value_t = 10_000, value_parser = clap::value_parser!(u64).range(50..=1_000_000))]
    pub max_wait_us: u64,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

/// A pass this late after its deadline counts as an overrun, µs.
pub const LATE_US: u64 = 500;

/// One drive at the end.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct DriveSummary {
    /// Node id (CiA 402) or command id (MIT).
    pub node: u16,
    /// NMT state (`mit` for an MIT motor, which has none).
    pub nmt: String,
    /// Power state (an MIT motor's Damiao state).
    pub power: String,
    /// True position, joint units.
    pub position: f64,
    /// Latched fault code.
    pub fault_code: Option<u16>,
}

/// One bus at the end.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct HostBusSummary {
    /// Interface.
    pub iface: String,
    /// Frames read.
    pub received: u64,
    /// Frames written.
    pub sent: u64,
    /// Receive overruns reported.
    pub overruns: u64,
    /// Bus errors (the pass was abandoned and retried next period).
    pub errors: u64,
    /// Frames waiting for the bus at the end.
    pub backlog: usize,
    /// The drives.
    pub drives: Vec<DriveSummary>,
}

/// The summary of `seam drives`.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct HostSummary {
    /// Seconds served.
    pub seconds: f64,
    /// Service passes.
    pub periods: u64,
    /// Passes that began more than [`LATE_US`] after the drive deadline they slept to.
    pub overruns: u64,
    /// How late passes began after the drive deadline they slept to, µs.
    pub deadline_lateness_us: crate::Quantiles,
    /// Per bus.
    pub buses: Vec<HostBusSummary>,
}

/// The drives of every bus with their counters: the host side, independent of the bus type.
pub struct Hosted {
    hosts: Vec<DriveHost>,
    stats: Vec<HostBusSummary>,
}

impl Hosted {
    /// The drives of `config`, booting at `boot`; `names[bus]` names each bus.
    #[must_use]
    pub fn new(config: &RobotConfig, names: &[String], boot: Instant) -> Self {
        let hosts: Vec<DriveHost> = drives_per_bus(config, boot)
            .into_iter()
            .map(|b| DriveHost::with_mit(b.cia402, b.mit))
            .collect();
        let stats = names
            .iter()
            .map(|n| HostBusSummary {
                iface: n.clone(),
                received: 0,
                sent: 0,
                overruns: 0,
                errors: 0,
                backlog: 0,
                drives: Vec::new(),
            })
            .collect();
        Hosted { hosts, stats }
    }

    /// One pass over every bus at `now`.
    pub fn service<B: CanBus>(&mut self, buses: &mut [B], now: Instant) {
        for ((host, bus), st) in self
            .hosts
            .iter_mut()
            .zip(buses.iter_mut())
            .zip(&mut self.stats)
        {
            match host.service(bus, now) {
                Ok(r) => {
                    st.received += r.received as u64;
                    st.sent += r.sent as u64;
                    st.overruns += r.overruns as u64;
                }
                Err(e) => {
                    if st.errors == 0 {
                        warn!(iface = %st.iface, error = %e, "bus error");
                    }
                    st.errors += 1;
                }
            }
        }
    }

    /// The drives' state now.
    #[must_use]
    pub fn summary(&self) -> Vec<HostBusSummary> {
        self.hosts
            .iter()
            .zip(&self.stats)
            .map(|(h, s)| HostBusSummary {
                backlog: h.backlog(),
                drives: h
                    .drives()
                    .iter()
                    .map(|d| DriveSummary {
                        node: u16::from(d.config().node_id),
                        nmt: nmt_name(d.nmt_state()).into(),
                        power: format!("{:?}", d.power_state()),
                        position: d.position(),
                        fault_code: d.fault_code(),
                    })
                    .chain(h.mit_drives().iter().map(|m| DriveSummary {
                        node: m.config().command_id,
                        nmt: "mit".into(),
                        power: m.state().to_string(),
                        position: m.position(),
                        fault_code: m.state().is_error().then(|| u16::from(m.state().nibble())),
                    }))
                    .collect(),
                ..s.clone()
            })
            .collect()
    }

    /// The earliest deadline of any drive.
    #[must_use]
    pub fn next_deadline(&self) -> Option<Instant> {
        self.hosts.iter().filter_map(DriveHost::next_deadline).min()
    }

    /// The hosts (drives and backlogs).
    #[must_use]
    pub fn hosts(&self) -> &[DriveHost] {
        &self.hosts
    }

    /// Every drive is operational and in operation enabled, every MIT motor enabled.
    #[must_use]
    pub fn all_enabled(&self) -> bool {
        let cia = self.hosts.iter().flat_map(DriveHost::drives).all(|d| {
            d.nmt_state() == NmtState::Operational
                && d.power_state() == PowerState::OperationEnabled
        });
        let mit = self
            .hosts
            .iter()
            .flat_map(DriveHost::mit_drives)
            .all(|m| m.state() == seam_can_protocol::DamiaoState::Enabled);
        cia && mit
    }
}

fn nmt_name(s: NmtState) -> &'static str {
    match s {
        NmtState::Initialising => "initialising",
        NmtState::PreOperational => "pre-operational",
        NmtState::Operational => "operational",
        NmtState::Stopped => "stopped",
    }
}

#[cfg(feature = "socketcan")]
fn serve(args: &Args, config: &RobotConfig, names: &[String]) -> Result<HostSummary, String> {
    use crate::{wait_any_readable, Histogram, MonoClock};
    use seam_hal::socketcan::SocketCanBus;
    use seam_hal::{Clock, Duration};
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;
    use tracing::info;
    let mut buses = Vec::new();
    for n in names {
        buses.push(
            SocketCanBus::open(n).map_err(|e| format!("cannot open CAN interface {n}: {e}"))?,
        );
    }
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&stop))
            .map_err(|e| format!("cannot install the signal handler: {e}"))?;
    }
    let fds: Vec<std::os::fd::RawFd> = buses
        .iter()
        .map(|b| std::os::fd::AsRawFd::as_raw_fd(b.socket()))
        .collect();
    let clock = MonoClock::new();
    let start = clock.now();
    let mut hosted = Hosted::new(config, names, start);
    let max_wait = Duration::from_micros(args.max_wait_us as i64);
    let end = args
        .duration
        .map(|d| start + Duration::from_micros((d * 1e6) as i64));
    let mut lateness = Histogram::new(100_000);
    let (mut passes, mut late) = (0u64, 0u64);
    let mut enabled_logged = false;
    info!(
        drives = config.dof(),
        ifaces = %names.join(","),
        "seam drives serving"
    );
    let mut now = start;
    while !stop.load(Ordering::Relaxed) && end.is_none_or(|e| now < e) {
        hosted.service(&mut buses, now);
        passes += 1;
        if !enabled_logged && hosted.all_enabled() {
            enabled_logged = true;
            info!(t = %now, "every drive in operation enabled");
        }
        let cap = now + max_wait;
        let due = hosted.next_deadline().map_or(cap, |d| d.min(cap));
        let left = due - clock.now();
        let frame = left > Duration::ZERO
            && wait_any_readable(
                &fds,
                std::time::Duration::from_micros(left.as_micros().unsigned_abs()),
            )
            .map_err(|e| format!("ppoll: {e}"))?;
        now = clock.now();
        if !frame && due < cap && now >= due {
            let us = (now - due).as_micros().max(0).unsigned_abs();
            lateness.record(us);
            if us > LATE_US {
                late += 1;
            }
        }
    }
    Ok(HostSummary {
        seconds: (now - start).as_secs_f64(),
        periods: passes,
        overruns: late,
        deadline_lateness_us: lateness.summary(),
        buses: hosted.summary(),
    })
}

#[cfg(not(feature = "socketcan"))]
fn serve(_: &Args, _: &RobotConfig, _: &[String]) -> Result<HostSummary, String> {
    Err(crate::NO_SOCKETCAN.into())
}

/// Runs `seam drives`.
///
/// # Errors
/// A message for the user.
pub fn main(args: Args) -> Result<(), String> {
    init_logging();
    let config = args.config.load()?;
    if let Some(d) = args.duration {
        if !(d > 0.0 && d.is_finite()) {
            return Err("--duration must be positive".into());
        }
    }
    let names = match CanSpec::parse(&args.can)? {
        CanSpec::SocketCan(n) => n,
        CanSpec::Sim => {
            return Err("seam drives serves real interfaces: --can socketcan:IFACE[,IFACE...] (seam run --can sim has the drives in process)".into())
        }
    };
    CanSpec::SocketCan(names.clone()).check(&config)?;
    let summary = serve(&args, &config, &names);
    flush_logging();
    let summary = summary?;
    if args.json {
        crate::print_json(&summary)?;
    } else {
        println!(
            "seam drives: {:.3} s, {} passes, {} more than {LATE_US} µs late; lateness after a deadline {}",
            summary.seconds,
            summary.periods,
            summary.overruns,
            crate::quantiles_text(&summary.deadline_lateness_us)
        );
        for b in &summary.buses {
            println!(
                "  {:<10} rx {} tx {} overruns {} errors {} backlog {}",
                b.iface, b.received, b.sent, b.overruns, b.errors, b.backlog
            );
            for d in &b.drives {
                println!(
                    "    node {:>3}  {:<15} {:<18} position {:>10.5}{}",
                    d.node,
                    d.nmt,
                    d.power,
                    d.position,
                    d.fault_code
                        .map(|c| format!("  fault 0x{c:04X}"))
                        .unwrap_or_default()
                );
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use seam_controller::node::{Node, NodeIo};
    use seam_controller::uplink::To;
    use seam_controller::{Method, SafetyState, UplinkConfig};
    use seam_hal::{CanFrame, Duration};
    use seam_link_protocol::Key;
    use seam_sim_bus::{SimCan, SimPort, SimWorld};

    /// The controller's side of the buses, and no upstream link.
    struct Buses(Vec<SimPort>);

    impl NodeIo for Buses {
        fn receive_frame(&mut self, _now: Instant) -> Option<(u8, Instant, CanFrame)> {
            self.0
                .iter()
                .enumerate()
                .find_map(|(i, p)| p.receive().map(|(t, f)| (i as u8, t, f)))
        }
        fn transmit_frame(&mut self, _now: Instant, bus: u8, frame: &CanFrame) {
            let _ = self.0[usize::from(bus)].send(*frame);
        }
        fn receive_datagram(&mut self, _now: Instant, _buf: &mut [u8]) -> Option<(Instant, usize)> {
            None
        }
        fn send_datagram(&mut self, _t: Instant, _to: To, _datagram: &[u8]) {}
        fn estop(&mut self, _now: Instant) -> bool {
            false
        }
    }

    #[test]
    fn hosted_drives_answer_a_controller() {
        let config = RobotConfig::bimanual();
        let mut world = SimWorld::new(3);
        let ids: Vec<_> = config
            .buses()
            .iter()
            .map(|b| world.add_bus(b.name.as_str(), b.bitrate))
            .collect();
        let mut host_side: Vec<SimCan> = ids.iter().map(|b| world.port(*b).into_can()).collect();
        let mut ctl_side = Buses(ids.iter().map(|b| world.port(*b)).collect());
        let names: Vec<String> = config
            .buses()
            .iter()
            .map(|b| b.name.as_str().into())
            .collect();
        let start = Instant::from_millis(1_000);
        let mut hosted = Hosted::new(&config, &names, start);
        let key = Key::new([0; 32]);
        let mut entropy =
            <rand_chacha::ChaCha20Rng as rand_chacha::rand_core::SeedableRng>::seed_from_u64(3);
        let mut node = Node::new(
            config,
            Method::Async,
            key,
            UplinkConfig::default(),
            start,
            &mut entropy,
        )
        .unwrap();
        let servo = Duration::from_micros(config.servo_period_us() as i64);
        let step = Duration::from_micros(500);
        let mut t = start;
        let mut next_tick = start;
        while t < start + Duration::from_secs(3) {
            world.run_until(t);
            hosted.service(&mut host_side, t);
            if t >= next_tick {
                node.poll(t, &mut ctl_side);
                next_tick += servo;
            }
            t += step;
        }
        assert!(
            matches!(node.state(), SafetyState::Holding(_)),
            "{}",
            node.state()
        );
        assert!(hosted.all_enabled());
        let s = hosted.summary();
        assert_eq!(
            s.iter().map(|b| b.drives.len()).sum::<usize>(),
            config.dof()
        );
        for b in &s {
            assert!(b.received > 0 && b.sent > 0, "{b:?}");
            assert_eq!((b.errors, b.overruns, b.backlog), (0, 0, 0), "{b:?}");
        }
    }
}
