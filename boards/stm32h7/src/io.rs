//! The node's I/O on this board ([`NodeIo`]): the two FDCAN queues, the datagram channels of
//! the UART link, the e-stop input.

use embassy_stm32::gpio::Input;
use seam_controller::node::NodeIo;
use seam_controller::uplink::To;
use seam_hal::{CanFrame, Instant};

use crate::can::{self, Bus};
use crate::link::{Datagram, DOWNLINK, UPLINK};

/// What went wrong on the devices, since start.
#[derive(Clone, Copy, Debug, Default, defmt::Format)]
pub struct IoCounters {
    /// Frames not queued: the bus's transmit queue was full.
    pub tx_full: u32,
    /// Frames that could not be made into the controller's format (none expected).
    pub tx_unconvertible: u32,
    /// Bus errors the controllers reported (stuff, form, ack, bit, CRC).
    pub bus_errors: u32,
    /// Frames received that seam's `CanFrame` does not take (none expected).
    pub rx_unconvertible: u32,
    /// Datagrams not sent: the uplink channel was full.
    pub uplink_full: u32,
    /// Datagrams too long for the channel (none expected).
    pub datagram_too_long: u32,
}

/// The board's devices, as the node sees them.
pub struct BoardIo {
    buses: [Bus; 2],
    rx_bus: usize,
    estop: Input<'static>,
    /// What went wrong.
    pub counters: IoCounters,
}

impl BoardIo {
    /// The devices: bus 0 is FDCAN1, bus 1 FDCAN2.
    pub fn new(buses: [Bus; 2], estop: Input<'static>) -> Self {
        BoardIo {
            buses,
            rx_bus: 0,
            estop,
            counters: IoCounters::default(),
        }
    }

    /// The e-stop input: pulled up, held low by the closed e-stop loop; high (the loop open:
    /// a button pressed, a wire cut, a connector off) is the e-stop.
    pub fn estop_asserted(&self) -> bool {
        self.estop.is_high()
    }
}

fn bump(c: &mut u32) {
    *c = c.saturating_add(1);
}

/// A receive time on the embassy clock (µs since start) as seam's Instant, never after `now`.
fn stamped(t_us: u64, now: Instant) -> Instant {
    Instant::from_micros(t_us).min(now)
}

impl NodeIo for BoardIo {
    fn receive_frame(&mut self, now: Instant) -> Option<(u8, Instant, CanFrame)> {
        while let Some(bus) = self.buses.get(self.rx_bus) {
            match bus.rx.try_receive() {
                Ok(Ok(envelope)) => match can::from_hw(&envelope.frame) {
                    Some(f) => {
                        let t = stamped(envelope.ts.as_micros(), now);
                        return Some((self.rx_bus as u8, t, f));
                    }
                    None => bump(&mut self.counters.rx_unconvertible),
                },
                Ok(Err(_)) => bump(&mut self.counters.bus_errors),
                Err(_) => self.rx_bus += 1,
            }
        }
        self.rx_bus = 0;
        None
    }

    fn transmit_frame(&mut self, _now: Instant, bus: u8, frame: &CanFrame) {
        let (Some(b), Some(f)) = (self.buses.get_mut(usize::from(bus)), can::to_hw(frame)) else {
            bump(&mut self.counters.tx_unconvertible);
            return;
        };
        if b.tx.try_write(f).is_err() {
            bump(&mut self.counters.tx_full);
        }
    }

    fn receive_datagram(&mut self, now: Instant, buf: &mut [u8]) -> Option<(Instant, usize)> {
        let d = DOWNLINK.try_receive().ok()?;
        let n = d.bytes.len().min(buf.len());
        buf.get_mut(..n)?.copy_from_slice(d.bytes.get(..n)?);
        Some((stamped(d.t_us, now), n))
    }

    fn send_datagram(&mut self, _t: Instant, _to: To, datagram: &[u8]) {
        let Ok(bytes) = heapless::Vec::from_slice(datagram) else {
            bump(&mut self.counters.datagram_too_long);
            return;
        };
        if UPLINK.try_send(Datagram { t_us: 0, bytes }).is_err() {
            bump(&mut self.counters.uplink_full);
        }
    }

    fn estop(&mut self, _now: Instant) -> bool {
        self.estop_asserted()
    }
}
