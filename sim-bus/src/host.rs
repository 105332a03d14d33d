//! Simulated drives on a real bus.
//!
//! [`DriveHost`] runs [`Cia402Drive`]s and [`MitDrive`]s on any [`seam_hal::CanBus`]: a Linux
//! SocketCAN interface (`vcan0`), or a [`crate::SimCan`] port. The caller owns the clock and
//! calls [`DriveHost::service`] often enough (at least at [`DriveHost::next_deadline`]; a
//! frame is handled at the `now` of the pass that reads it).

use seam_hal::can::{BusError, CanFrame};
use seam_hal::{CanBus, Instant};
use std::collections::VecDeque;
use std::vec::Vec;

use crate::drive::Cia402Drive;
use crate::mit::MitDrive;

/// What one [`DriveHost::service`] pass did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ServiceReport {
    /// Frames read from the bus.
    pub received: usize,
    /// Frames written to the bus.
    pub sent: usize,
    /// Receive overruns the bus reported.
    pub overruns: usize,
}

/// A set of drives served over one bus.
#[derive(Debug)]
pub struct DriveHost {
    drives: Vec<Cia402Drive>,
    mit: Vec<MitDrive>,
    backlog: VecDeque<CanFrame>,
}

impl DriveHost {
    /// Hosts the CiA 402 drives `drives`.
    #[must_use]
    pub fn new(drives: Vec<Cia402Drive>) -> Self {
        DriveHost::with_mit(drives, Vec::new())
    }

    /// Hosts the CiA 402 drives `cia` and the MIT-mode motors `mit` on one bus.
    #[must_use]
    pub fn with_mit(cia: Vec<Cia402Drive>, mit: Vec<MitDrive>) -> Self {
        DriveHost {
            drives: cia,
            mit,
            backlog: VecDeque::new(),
        }
    }

    /// The CiA 402 drives, for reading their true state.
    #[must_use]
    pub fn drives(&self) -> &[Cia402Drive] {
        &self.drives
    }

    /// The CiA 402 drives, for injecting faults.
    pub fn drives_mut(&mut self) -> &mut [Cia402Drive] {
        &mut self.drives
    }

    /// The MIT-mode motors, for reading their true state (as of the last
    /// [`DriveHost::service`]).
    #[must_use]
    pub fn mit_drives(&self) -> &[MitDrive] {
        &self.mit
    }

    /// The MIT-mode motors, for injecting faults.
    pub fn mit_drives_mut(&mut self) -> &mut [MitDrive] {
        &mut self.mit
    }

    /// Frames produced but not yet accepted by the bus.
    #[must_use]
    pub fn backlog(&self) -> usize {
        self.backlog.len()
    }

    /// The earliest deadline of any drive.
    #[must_use]
    pub fn next_deadline(&self) -> Option<Instant> {
        let cia = self.drives.iter().filter_map(Cia402Drive::next_deadline);
        let mit = self.mit.iter().filter_map(MitDrive::next_deadline);
        cia.chain(mit).min()
    }

    /// One pass at `now`: reads every waiting frame and hands it to every drive (CiA 402
    /// drives first, then MIT motors), polls the drives that are due, brings the MIT motors'
    /// plants up to `now`, and writes what they produced (frames the bus does not accept yet
    /// stay in the backlog for the next pass).
    ///
    /// # Errors
    /// A bus error other than an overrun (overruns are counted in the report).
    pub fn service<B: CanBus>(
        &mut self,
        bus: &mut B,
        now: Instant,
    ) -> Result<ServiceReport, BusError> {
        let mut report = ServiceReport::default();
        loop {
            match bus.receive() {
                Ok(frame) => {
                    report.received += 1;
                    for d in &mut self.drives {
                        d.handle(now, &frame, &mut |f| self.backlog.push_back(f));
                    }
                    for m in &mut self.mit {
                        m.handle(now, &frame, &mut |f| self.backlog.push_back(f));
                    }
                }
                Err(nb::Error::WouldBlock) => break,
                Err(nb::Error::Other(BusError::Overrun)) => report.overruns += 1,
                Err(nb::Error::Other(e)) => return Err(e),
            }
        }
        for d in &mut self.drives {
            if d.next_deadline().is_some_and(|t| t <= now) {
                d.poll(now, &mut |f| self.backlog.push_back(f));
            }
        }
        for m in &mut self.mit {
            if m.next_deadline().is_some_and(|t| t <= now) {
                m.poll(now, &mut |f| self.backlog.push_back(f));
            }
            m.advance_to(now);
        }
        while let Some(frame) = self.backlog.front() {
            match bus.transmit(frame) {
                Ok(_) => {
                    report.sent += 1;
                    self.backlog.pop_front();
                }
                Err(nb::Error::WouldBlock) => break,
                Err(nb::Error::Other(e)) => return Err(e),
            }
        }
        Ok(report)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::drive::{DriveConfig, NmtState};
    use crate::{SimPort, SimWorld};
    use seam_hal::Duration;

    /// Runs `host` on a bus `vcan0`, serviced through an embedded-can port every 250 µs
    /// until `end`, calling `step` after each service with the time, the host and a master's
    /// port; returns what the master received.
    fn serve(
        host: &mut DriveHost,
        end: Instant,
        mut step: impl FnMut(Instant, &mut DriveHost, &SimPort),
    ) -> Vec<(Instant, CanFrame)> {
        let mut w = SimWorld::new(0);
        let bus = w.add_bus("vcan0", 1_000_000);
        let mut can = w.port(bus).into_can();
        let master = w.port(bus);
        let mut t = Instant::ZERO;
        while t < end {
            w.run_until(t);
            host.service(&mut can, t).unwrap();
            step(t, host, &master);
            t += Duration::from_micros(250);
        }
        master.drain()
    }

    #[test]
    fn drives_served_through_an_embedded_can_bus() {
        let mut host = DriveHost::new(vec![
            Cia402Drive::new(DriveConfig::new(1)),
            Cia402Drive::new(DriveConfig::new(2)),
        ]);
        let mut sdo_sent = false;
        let rx = serve(&mut host, Instant::from_millis(250), |t, _, master| {
            if t >= Instant::from_millis(10) && !sdo_sent {
                master.send("000#0100".parse().unwrap()).unwrap();
                master
                    .send("602#4041600000000000".parse().unwrap())
                    .unwrap();
                sdo_sent = true;
            }
        });
        let rx: Vec<String> = rx.iter().map(|(_, f)| f.to_string()).collect();
        assert_eq!(rx.first().map(String::as_str), Some("701#00"));
        assert!(rx.contains(&"702#00".to_string()));
        assert!(rx.contains(&"582#4B41600040020000".to_string()), "{rx:?}");
        // Heartbeats at 100 ms and 200 ms, operational after the NMT start.
        assert_eq!(rx.iter().filter(|f| *f == "701#05").count(), 2, "{rx:?}");
        assert_eq!(host.drives()[1].nmt_state(), NmtState::Operational);
        assert_eq!(host.backlog(), 0);
        assert!(host.next_deadline().is_some());
        assert!(host.mit_drives().is_empty());
    }

    #[test]
    fn mit_motors_served_beside_cia402_drives() {
        use crate::mit::{MitDriveConfig, MitFault};
        use seam_can_protocol::{DamiaoCommand, DamiaoState, MitRanges, MitReply};

        let r = MitRanges::DM4310;
        let mut host = DriveHost::with_mit(
            vec![Cia402Drive::new(DriveConfig::new(1))],
            vec![
                MitDrive::new(MitDriveConfig::new(0x011, 0x021, r)),
                MitDrive::new(MitDriveConfig::new(0x012, 0x022, r)),
            ],
        );
        let enable = |id| CanFrame::new_standard(id, &DamiaoCommand::Enable.data()).unwrap();
        let rx = serve(&mut host, Instant::from_millis(20), |t, host, master| {
            if t == Instant::from_millis(5) {
                master.send(enable(0x011)).unwrap();
                master.send(enable(0x012)).unwrap();
            }
            if t == Instant::from_millis(10) {
                host.mit_drives_mut()[1].inject(t, MitFault::Error(DamiaoState::Overload));
                master.send(enable(0x012)).unwrap();
            }
        });
        let replies: Vec<(u32, u8)> = rx
            .iter()
            .filter(|(_, f)| f.raw_id() & 0xFF0 == 0x020)
            .map(|(_, f)| {
                let reply = MitReply::decode(embedded_can::Frame::data(f), &r).unwrap();
                (f.raw_id(), reply.id)
            })
            .collect();
        assert_eq!(replies, vec![(0x021, 0x11), (0x022, 0x12), (0x022, 0xE2)]);
        assert_eq!(host.mit_drives()[0].state(), DamiaoState::Enabled);
        assert_eq!(host.mit_drives()[1].counters().replies, 2);
        assert_eq!(host.drives()[0].nmt_state(), NmtState::PreOperational);
    }
}
