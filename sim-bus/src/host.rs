//! Simulated drives on a real bus.
//!
//! [`DriveHost`] runs [`Cia402Drive`]s on any [`seam_hal::CanBus`]: a Linux SocketCAN
//! interface (`vcan0`), or a [`crate::SimCan`] port. The caller owns the clock and calls
//! [`DriveHost::service`] often enough (at least at [`DriveHost::next_deadline`]; a frame is
//! handled at the `now` of the pass that reads it).

use seam_hal::can::{BusError, CanFrame};
use seam_hal::{CanBus, Instant};
use std::collections::VecDeque;
use std::vec::Vec;

use crate::drive::Cia402Drive;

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
    backlog: VecDeque<CanFrame>,
}

impl DriveHost {
    /// Hosts `drives`.
    #[must_use]
    pub fn new(drives: Vec<Cia402Drive>) -> Self {
        DriveHost {
            drives,
            backlog: VecDeque::new(),
        }
    }

    /// The drives, for reading their true state.
    #[must_use]
    pub fn drives(&self) -> &[Cia402Drive] {
        &self.drives
    }

    /// The drives, for injecting faults.
    pub fn drives_mut(&mut self) -> &mut [Cia402Drive] {
        &mut self.drives
    }

    /// Frames produced but not yet accepted by the bus.
    #[must_use]
    pub fn backlog(&self) -> usize {
        self.backlog.len()
    }

    /// The earliest deadline of any drive.
    #[must_use]
    pub fn next_deadline(&self) -> Option<Instant> {
        self.drives
            .iter()
            .filter_map(Cia402Drive::next_deadline)
            .min()
    }

    /// One pass at `now`: reads every waiting frame and hands it to every drive, polls the
    /// drives that are due, and writes what they produced (frames the bus does not accept yet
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
    use crate::SimWorld;
    use seam_hal::Duration;

    #[test]
    fn drives_served_through_an_embedded_can_bus() {
        let mut w = SimWorld::new(0);
        let bus = w.add_bus("vcan0", 1_000_000);
        let mut can = w.port(bus).into_can();
        let master = w.port(bus);
        let mut host = DriveHost::new(vec![
            Cia402Drive::new(DriveConfig::new(1)),
            Cia402Drive::new(DriveConfig::new(2)),
        ]);
        let mut t = Instant::ZERO;
        let step = Duration::from_micros(250);
        let mut sdo_sent = false;
        while t < Instant::from_millis(250) {
            w.run_until(t);
            host.service(&mut can, t).unwrap();
            if t >= Instant::from_millis(10) && !sdo_sent {
                master.send("000#0100".parse().unwrap()).unwrap();
                master
                    .send("602#4041600000000000".parse().unwrap())
                    .unwrap();
                sdo_sent = true;
            }
            t += step;
        }
        let rx: Vec<String> = master.drain().iter().map(|(_, f)| f.to_string()).collect();
        assert_eq!(rx.first().map(String::as_str), Some("701#00"));
        assert!(rx.contains(&"702#00".to_string()));
        assert!(rx.contains(&"582#4B41600040020000".to_string()), "{rx:?}");
        // Heartbeats at 100 ms and 200 ms, operational after the NMT start.
        assert_eq!(rx.iter().filter(|f| *f == "701#05").count(), 2, "{rx:?}");
        assert_eq!(host.drives()[1].nmt_state(), NmtState::Operational);
        assert_eq!(host.backlog(), 0);
        assert!(host.next_deadline().is_some());
    }
}
