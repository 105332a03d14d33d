//! External ports: how code under test (the controller) talks to a virtual bus.
//!
//! A port is not a simulated node: it has no deadlines of its own. The caller sends frames
//! (stamped with the world's current time), advances the world with
//! [`crate::SimWorld::run_until`], and reads what was delivered to it, with the delivery
//! time. [`SimCan`] wraps a port as an `embedded_can::nb::Can`, i.e. a [`seam_hal::CanBus`].
//!
//! Ports share their queues with the world through `Rc<RefCell<..>>`: a world and its ports
//! live on one thread, and every test owns its own world.

use core::cell::{Cell, RefCell};
use seam_hal::can::{BusError, CanFrame};
use seam_hal::Instant;
use std::collections::VecDeque;
use std::rc::Rc;
use std::vec::Vec;

use crate::world::BusId;

/// Default number of frames a port may have waiting for the bus.
pub const DEFAULT_TX_CAPACITY: usize = 64;
/// Default number of received frames a port buffers before it overruns.
pub const DEFAULT_RX_CAPACITY: usize = 4096;

/// The queues a port shares with the world.
#[derive(Debug)]
pub(crate) struct PortShared {
    pub(crate) clock: Rc<Cell<Instant>>,
    /// Sent, not yet taken by the world.
    pub(crate) tx: VecDeque<(Instant, CanFrame)>,
    /// Delivered, not yet read.
    pub(crate) rx: VecDeque<(Instant, CanFrame)>,
    /// Frames sent and not yet finished on the bus (including `tx`).
    pub(crate) outstanding: usize,
    pub(crate) tx_capacity: usize,
    pub(crate) rx_capacity: usize,
    /// Frames lost because `rx` was full.
    pub(crate) rx_overruns: u64,
    /// An overrun not yet reported through [`SimCan`].
    pub(crate) overrun_pending: bool,
    /// Bus-off windows `[from, until)`.
    pub(crate) bus_off: Vec<(Instant, Instant)>,
}

impl PortShared {
    pub(crate) fn is_bus_off(&self, t: Instant) -> bool {
        self.bus_off.iter().any(|&(a, b)| a <= t && t < b)
    }

    pub(crate) fn deliver(&mut self, t: Instant, frame: CanFrame) {
        if self.rx.len() >= self.rx_capacity {
            self.rx_overruns += 1;
            self.overrun_pending = true;
        } else {
            self.rx.push_back((t, frame));
        }
    }
}

/// A handle to an external port on a virtual bus. Clones share the same port.
#[derive(Clone, Debug)]
pub struct SimPort {
    pub(crate) shared: Rc<RefCell<PortShared>>,
    pub(crate) bus: BusId,
}

/// Why a port could not send a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum SendError {
    /// The port is bus-off (a fault window is in force).
    #[error("port is bus-off")]
    BusOff,
    /// The port's transmit queue is full; advance the world and try again.
    #[error("port transmit queue is full")]
    QueueFull,
}

impl SimPort {
    pub(crate) fn new(bus: BusId, clock: Rc<Cell<Instant>>) -> Self {
        SimPort {
            shared: Rc::new(RefCell::new(PortShared {
                clock,
                tx: VecDeque::new(),
                rx: VecDeque::new(),
                outstanding: 0,
                tx_capacity: DEFAULT_TX_CAPACITY,
                rx_capacity: DEFAULT_RX_CAPACITY,
                rx_overruns: 0,
                overrun_pending: false,
                bus_off: Vec::new(),
            })),
            bus,
        }
    }

    /// Queues `frame` for transmission at the world's current time. It competes for the bus
    /// at the next [`crate::SimWorld::run_until`].
    ///
    /// # Errors
    /// [`SendError::BusOff`] inside a bus-off window, [`SendError::QueueFull`] when the
    /// transmit queue holds its capacity of unsent frames.
    pub fn send(&self, frame: CanFrame) -> Result<(), SendError> {
        let mut s = self.shared.borrow_mut();
        let now = s.clock.get();
        if s.is_bus_off(now) {
            return Err(SendError::BusOff);
        }
        if s.outstanding >= s.tx_capacity {
            return Err(SendError::QueueFull);
        }
        s.outstanding += 1;
        s.tx.push_back((now, frame));
        Ok(())
    }

    /// The oldest frame delivered to this port, with the time its transmission ended.
    #[must_use]
    pub fn receive(&self) -> Option<(Instant, CanFrame)> {
        self.shared.borrow_mut().rx.pop_front()
    }

    /// Every frame delivered and not yet read, oldest first.
    #[must_use]
    pub fn drain(&self) -> Vec<(Instant, CanFrame)> {
        self.shared.borrow_mut().rx.drain(..).collect()
    }

    /// The world's current time.
    #[must_use]
    pub fn now(&self) -> Instant {
        self.shared.borrow().clock.get()
    }

    /// The bus this port is attached to.
    #[must_use]
    pub fn bus(&self) -> BusId {
        self.bus
    }

    /// Frames lost because the receive queue was full.
    #[must_use]
    pub fn rx_overruns(&self) -> u64 {
        self.shared.borrow().rx_overruns
    }

    /// Sets the transmit and receive queue capacities (at least one frame each).
    pub fn set_capacity(&self, tx: usize, rx: usize) {
        let mut s = self.shared.borrow_mut();
        s.tx_capacity = tx.max(1);
        s.rx_capacity = rx.max(1);
    }

    /// This port as an `embedded_can::nb::Can` bus.
    #[must_use]
    pub fn into_can(self) -> SimCan {
        SimCan { port: self }
    }
}

/// A [`SimPort`] as a non-blocking `embedded_can` bus ([`seam_hal::CanBus`]).
///
/// `transmit` never replaces a queued frame: it returns `WouldBlock` when the queue is full
/// and `BusError::BusOff` inside a bus-off window. `receive` returns `BusError::Overrun` once
/// after frames were lost to a full receive queue.
#[derive(Clone, Debug)]
pub struct SimCan {
    port: SimPort,
}

impl SimCan {
    /// The underlying port (for delivery times and the world's clock).
    #[must_use]
    pub fn port(&self) -> &SimPort {
        &self.port
    }
}

impl embedded_can::nb::Can for SimCan {
    type Frame = CanFrame;
    type Error = BusError;

    fn transmit(&mut self, frame: &CanFrame) -> nb::Result<Option<CanFrame>, BusError> {
        match self.port.send(*frame) {
            Ok(()) => Ok(None),
            Err(SendError::QueueFull) => Err(nb::Error::WouldBlock),
            Err(SendError::BusOff) => Err(nb::Error::Other(BusError::BusOff)),
        }
    }

    fn receive(&mut self) -> nb::Result<CanFrame, BusError> {
        let mut s = self.port.shared.borrow_mut();
        if s.overrun_pending {
            s.overrun_pending = false;
            return Err(nb::Error::Other(BusError::Overrun));
        }
        s.rx.pop_front()
            .map(|(_, f)| f)
            .ok_or(nb::Error::WouldBlock)
    }
}
