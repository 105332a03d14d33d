//! The discrete-event world: buses, nodes, ports, virtual time.
//!
//! Time jumps from event to event (a transmission ending, a node deadline, a delayed frame
//! entering its queue, a babbler starting). Each bus carries one frame at a time for its
//! real duration on the wire ([`BitTiming`] bits at the bus's bitrate, rounded up to whole
//! microseconds). A CAN FD bus ([`SimWorld::add_fd_bus`]) has a second, data bit rate: the
//! data phase of an FD frame with bit-rate switch runs at it, everything else (arbitration,
//! ACK through the interframe space, error frames) at the nominal rate. When the bus becomes
//! idle, the pending frame with the lowest arbitration
//! key wins (lowest identifier; a standard frame beats an extended one with the same base
//! identifier); frames with equal keys go in the order they were queued. A node's or port's
//! frames therefore compete with each other by identifier too, as in a controller with
//! several transmit mailboxes. At its end the frame is delivered to every node and port on
//! the bus except its sender and except those in a bus-off window.
//!
//! Within one instant the order is fixed: transmissions end and deliver (buses in the order
//! they were added, receivers in the order they were attached), delayed frames enter their
//! queues, due nodes are polled, then idle buses start their next frame. Everything is owned
//! by the world, and all randomness comes from per-bus ChaCha streams of the world's seed, so
//! the same inputs give the same run.

use core::any::Any;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use seam_hal::can::CanFrame;
use seam_hal::{Duration, Instant};
use std::boxed::Box;
use std::cell::Cell;
use std::collections::BTreeMap;
use std::rc::Rc;
use std::string::String;
use std::vec::Vec;

use crate::candump::{format_log, LogEntry};
use crate::fault::{CorruptModel, FaultConfig};
use crate::node::SimNode;
use crate::port::SimPort;
use crate::wire::{arbitration_key, wire_time_fd, BitTiming, ERROR_FRAME_BITS};

/// A bus in a [`SimWorld`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct BusId(usize);

impl BusId {
    /// Index of the bus in the order buses were added.
    #[must_use]
    pub fn index(self) -> usize {
        self.0
    }
}

/// A node attached to a [`SimWorld`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct NodeHandle(usize);

/// Who put a frame on the bus.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Sender {
    Node(usize),
    Port(usize),
    Babbler,
}

#[derive(Clone, Copy, Debug)]
struct Pending {
    frame: CanFrame,
    sender: Sender,
    queued: Instant,
    attempts: u32,
}

#[derive(Clone, Copy, Debug)]
enum Outcome {
    Deliver(CanFrame),
    Lost,
    Retry,
}

#[derive(Clone, Copy, Debug)]
struct InFlight {
    pending: Pending,
    key: (u64, u64),
    start: Instant,
    end: Instant,
    outcome: Outcome,
}

#[derive(Clone, Copy, Debug)]
struct Babbler {
    frame: CanFrame,
    from: Instant,
    until: Instant,
}

/// Traffic figures of one bus since the world started or since [`SimWorld::reset_stats`].
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BusStats {
    /// Frames delivered to the receivers.
    pub delivered: u64,
    /// Frames sent but lost (dropped, or corrupted beyond the retry limit).
    pub lost: u64,
    /// Transmissions corrupted (retransmitted or delivered with a flipped bit).
    pub corrupted: u64,
    /// Retransmissions after corruption.
    pub retransmissions: u64,
    /// Frames discarded because their sender was bus-off.
    pub discarded_bus_off: u64,
    /// Frames sent by babblers.
    pub babbled: u64,
    /// Time the bus was carrying bits.
    pub busy: Duration,
    /// Time covered by these figures.
    pub elapsed: Duration,
    /// Longest wait between a frame entering its queue and its transmission starting.
    pub max_queue_delay: Duration,
    /// Longest time between a frame entering its queue and its delivery.
    pub max_latency: Duration,
}

impl BusStats {
    /// Fraction of the elapsed time the bus was busy (0 when no time has elapsed).
    #[must_use]
    pub fn utilisation(&self) -> f64 {
        if self.elapsed.as_micros() <= 0 {
            0.0
        } else {
            self.busy.as_secs_f64() / self.elapsed.as_secs_f64()
        }
    }
}

struct Bus {
    name: String,
    bitrate: u32,
    /// The data-phase bit rate of a CAN FD bus.
    data_bitrate: Option<u32>,
    timing: BitTiming,
    faults: FaultConfig,
    rng: ChaCha8Rng,
    pending: BTreeMap<(u64, u64), Pending>,
    delayed: BTreeMap<(Instant, u64), Pending>,
    in_flight: Option<InFlight>,
    babblers: Vec<Babbler>,
    stats: BusStats,
    stats_since: Instant,
}

struct NodeSlot {
    bus: BusId,
    node: Box<dyn SimNode>,
    polled_at: Option<Instant>,
    bus_off: Vec<(Instant, Instant)>,
}

/// A deterministic world of virtual CAN buses.
pub struct SimWorld {
    now: Instant,
    seed: u64,
    clock: Rc<Cell<Instant>>,
    buses: Vec<Bus>,
    nodes: Vec<NodeSlot>,
    ports: Vec<SimPort>,
    seq: u64,
    log: Option<Vec<LogEntry>>,
}

impl core::fmt::Debug for SimWorld {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("SimWorld")
            .field("now", &self.now)
            .field("seed", &self.seed)
            .field("buses", &self.buses.len())
            .field("nodes", &self.nodes.len())
            .field("ports", &self.ports.len())
            .finish()
    }
}

fn in_window(windows: &[(Instant, Instant)], t: Instant) -> bool {
    windows.iter().any(|&(a, b)| a <= t && t < b)
}

/// `frame` with data bit `bit` (counted from the first byte's least significant bit) flipped,
/// in the same format (classic or FD, with its bit-rate switch).
fn flip_bit(frame: &CanFrame, bit: usize) -> CanFrame {
    let data = embedded_can::Frame::data(frame);
    let mut bytes = [0u8; seam_hal::can::MAX_DATA];
    let n = data.len();
    if let Some(dst) = bytes.get_mut(..n) {
        dst.copy_from_slice(data);
    }
    if let Some(byte) = bytes.get_mut(bit / 8) {
        *byte ^= 1 << (bit % 8);
    }
    let id = embedded_can::Frame::id(frame);
    bytes
        .get(..n)
        .and_then(|d| {
            if frame.is_fd() {
                CanFrame::new_fd(id, d, frame.bit_rate_switch())
            } else {
                embedded_can::Frame::new(id, d)
            }
        })
        .unwrap_or(*frame)
}

impl SimWorld {
    /// An empty world at time zero whose random faults derive from `seed`.
    #[must_use]
    pub fn new(seed: u64) -> Self {
        SimWorld {
            now: Instant::ZERO,
            seed,
            clock: Rc::new(Cell::new(Instant::ZERO)),
            buses: Vec::new(),
            nodes: Vec::new(),
            ports: Vec::new(),
            seq: 0,
            log: None,
        }
    }

    /// Adds a bus named `name` (the interface name in logs) running at `bitrate` bit/s.
    ///
    /// It carries CAN FD frames too, all of their bits at `bitrate` (as if sent without
    /// bit-rate switch); [`SimWorld::set_data_bitrate`] gives it a data phase.
    pub fn add_bus(&mut self, name: &str, bitrate: u32) -> BusId {
        let index = self.buses.len();
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        rng.set_stream(index as u64);
        self.buses.push(Bus {
            name: name.into(),
            bitrate: bitrate.max(1),
            data_bitrate: None,
            timing: BitTiming::WorstCase,
            faults: FaultConfig::NONE,
            rng,
            pending: BTreeMap::new(),
            delayed: BTreeMap::new(),
            in_flight: None,
            babblers: Vec::new(),
            stats: BusStats::default(),
            stats_since: self.now,
        });
        BusId(index)
    }

    /// Adds a CAN FD bus named `name` with the arbitration phase at `nominal` bit/s and the
    /// data phase of frames with bit-rate switch at `data` bit/s.
    pub fn add_fd_bus(&mut self, name: &str, nominal: u32, data: u32) -> BusId {
        let bus = self.add_bus(name, nominal);
        self.set_data_bitrate(bus, data);
        bus
    }

    /// Gives `bus` a data bit rate of `rate` bit/s: from now on the data phase of an FD frame
    /// with bit-rate switch is timed at it.
    pub fn set_data_bitrate(&mut self, bus: BusId, rate: u32) {
        if let Some(b) = self.buses.get_mut(bus.0) {
            b.data_bitrate = Some(rate.max(1));
        }
    }

    /// The nominal bit rate of `bus`, or `None` for a bus of another world.
    #[must_use]
    pub fn bitrate(&self, bus: BusId) -> Option<u32> {
        self.buses.get(bus.0).map(|b| b.bitrate)
    }

    /// The data bit rate of `bus`, or `None` if it has none (a classic bus, or a bus of
    /// another world).
    #[must_use]
    pub fn data_bitrate(&self, bus: BusId) -> Option<u32> {
        self.buses.get(bus.0).and_then(|b| b.data_bitrate)
    }

    /// The bus's name, or `None` for a bus of another world.
    #[must_use]
    pub fn bus_name(&self, bus: BusId) -> Option<&str> {
        self.buses.get(bus.0).map(|b| b.name.as_str())
    }

    /// Chooses how frame durations are counted on `bus` (worst case by default).
    pub fn set_bit_timing(&mut self, bus: BusId, timing: BitTiming) {
        if let Some(b) = self.buses.get_mut(bus.0) {
            b.timing = timing;
        }
    }

    /// Sets the random faults of `bus`.
    pub fn set_faults(&mut self, bus: BusId, faults: FaultConfig) {
        if let Some(b) = self.buses.get_mut(bus.0) {
            b.faults = faults;
        }
    }

    /// Attaches `node` to `bus`.
    ///
    /// # Panics
    /// If `bus` does not belong to this world.
    pub fn attach<N: SimNode>(&mut self, bus: BusId, node: N) -> NodeHandle {
        assert!(bus.0 < self.buses.len(), "bus {bus:?} is not in this world");
        self.nodes.push(NodeSlot {
            bus,
            node: Box::new(node),
            polled_at: None,
            bus_off: Vec::new(),
        });
        NodeHandle(self.nodes.len() - 1)
    }

    /// The node behind `handle`, if it is an `N`.
    #[must_use]
    pub fn node<N: SimNode>(&self, handle: NodeHandle) -> Option<&N> {
        let slot = self.nodes.get(handle.0)?;
        let any: &dyn Any = slot.node.as_ref();
        any.downcast_ref::<N>()
    }

    /// The node behind `handle`, mutably, if it is an `N` (to inject faults or read state).
    #[must_use]
    pub fn node_mut<N: SimNode>(&mut self, handle: NodeHandle) -> Option<&mut N> {
        let slot = self.nodes.get_mut(handle.0)?;
        let any: &mut dyn Any = slot.node.as_mut();
        any.downcast_mut::<N>()
    }

    /// A new external port on `bus`.
    ///
    /// # Panics
    /// If `bus` does not belong to this world.
    pub fn port(&mut self, bus: BusId) -> SimPort {
        assert!(bus.0 < self.buses.len(), "bus {bus:?} is not in this world");
        let port = SimPort::new(bus, Rc::clone(&self.clock));
        self.ports.push(port.clone());
        port
    }

    /// Puts `port` bus-off during `[from, until)`: it cannot send, its queued frames are
    /// discarded when they would win arbitration, and it receives nothing.
    pub fn bus_off_port(&mut self, port: &SimPort, from: Instant, until: Instant) {
        port.shared.borrow_mut().bus_off.push((from, until));
    }

    /// Puts a node bus-off during `[from, until)` (see [`SimWorld::bus_off_port`]).
    pub fn bus_off_node(&mut self, node: NodeHandle, from: Instant, until: Instant) {
        if let Some(slot) = self.nodes.get_mut(node.0) {
            slot.bus_off.push((from, until));
        }
    }

    /// A babbling node on `bus`: during `[from, until)` it keeps `frame` permanently pending,
    /// so whenever its identifier wins arbitration it is sent again, back to back.
    pub fn add_babbler(&mut self, bus: BusId, frame: CanFrame, from: Instant, until: Instant) {
        if let Some(b) = self.buses.get_mut(bus.0) {
            b.babblers.push(Babbler { frame, from, until });
        }
    }

    /// Starts recording every delivered frame (see [`SimWorld::log`]).
    pub fn enable_log(&mut self) {
        if self.log.is_none() {
            self.log = Some(Vec::new());
        }
    }

    /// The frames delivered since the log was enabled, in delivery order.
    #[must_use]
    pub fn log(&self) -> &[LogEntry] {
        self.log.as_deref().unwrap_or(&[])
    }

    /// Takes the recorded entries, leaving the log enabled and empty.
    pub fn take_log(&mut self) -> Vec<LogEntry> {
        self.log.as_mut().map(core::mem::take).unwrap_or_default()
    }

    /// The recorded log in `candump -L` format.
    #[must_use]
    pub fn log_text(&self) -> String {
        format_log(self.log())
    }

    /// The current virtual time.
    #[must_use]
    pub fn now(&self) -> Instant {
        self.now
    }

    /// Traffic figures of `bus` up to now.
    #[must_use]
    pub fn stats(&self, bus: BusId) -> BusStats {
        self.buses
            .get(bus.0)
            .map(|b| BusStats {
                elapsed: self.now - b.stats_since,
                ..b.stats
            })
            .unwrap_or_default()
    }

    /// Restarts the figures of `bus` from now.
    pub fn reset_stats(&mut self, bus: BusId) {
        let now = self.now;
        if let Some(b) = self.buses.get_mut(bus.0) {
            b.stats = BusStats::default();
            b.stats_since = now;
        }
    }

    /// Advances by `d` (see [`SimWorld::run_until`]).
    pub fn run_for(&mut self, d: Duration) {
        self.run_until(self.now + d);
    }

    /// Processes every event up to and including `t`, then stands at `t` (or stays at now if
    /// `t` is in the past).
    pub fn run_until(&mut self, t: Instant) {
        self.ingest_ports();
        loop {
            self.step();
            match self.next_event() {
                Some(next) if next <= t => self.set_now(next),
                _ => break,
            }
        }
        if t > self.now {
            self.set_now(t);
        }
        let now = self.now;
        for slot in &mut self.nodes {
            slot.node.advance(now);
        }
    }

    fn set_now(&mut self, t: Instant) {
        self.now = t;
        self.clock.set(t);
    }

    fn next_seq(&mut self) -> u64 {
        self.seq += 1;
        self.seq
    }

    /// Moves frames that ports sent since the last run onto their buses.
    fn ingest_ports(&mut self) {
        for p in 0..self.ports.len() {
            let Some(port) = self.ports.get(p) else {
                continue;
            };
            let bus = port.bus;
            let frames: Vec<_> = port.shared.borrow_mut().tx.drain(..).collect();
            for (t, frame) in frames {
                self.enqueue(bus, Sender::Port(p), t, frame);
            }
        }
    }

    /// Puts `frame` into `bus`'s queue at `t`, possibly late (delay fault).
    fn enqueue(&mut self, bus: BusId, sender: Sender, t: Instant, frame: CanFrame) {
        let seq = self.next_seq();
        let Some(b) = self.buses.get_mut(bus.0) else {
            return;
        };
        let mut queued = t;
        let f = b.faults;
        if f.delay_probability > 0.0 && b.rng.gen_bool(f.delay_probability.min(1.0)) {
            let max = u64::try_from(f.max_extra_delay.as_micros()).unwrap_or(0);
            let extra = b.rng.gen_range(0..=max);
            queued = t + Duration::from_micros(i64::try_from(extra).unwrap_or(0));
        }
        let pending = Pending {
            frame,
            sender,
            queued,
            attempts: 0,
        };
        if queued > t {
            b.delayed.insert((queued, seq), pending);
        } else {
            b.pending.insert((arbitration_key(&frame), seq), pending);
        }
    }

    fn sender_bus_off(&self, sender: Sender, t: Instant) -> bool {
        match sender {
            Sender::Node(n) => self.nodes.get(n).is_some_and(|s| in_window(&s.bus_off, t)),
            Sender::Port(p) => self
                .ports
                .get(p)
                .is_some_and(|s| s.shared.borrow().is_bus_off(t)),
            Sender::Babbler => false,
        }
    }

    fn port_done(&self, sender: Sender) {
        if let Sender::Port(p) = sender {
            if let Some(port) = self.ports.get(p) {
                let mut s = port.shared.borrow_mut();
                s.outstanding = s.outstanding.saturating_sub(1);
            }
        }
    }

    /// Processes everything due at `self.now`.
    fn step(&mut self) {
        let now = self.now;
        let mut outbox: Vec<(BusId, Sender, CanFrame)> = Vec::new();

        // 1. Transmissions that end now.
        for bi in 0..self.buses.len() {
            let done = match self.buses.get_mut(bi) {
                Some(b) if b.in_flight.is_some_and(|f| f.end <= now) => b.in_flight.take(),
                _ => None,
            };
            if let Some(flight) = done {
                self.finish(BusId(bi), flight, &mut outbox);
            }
        }

        // 2. Delayed frames whose time has come.
        for b in &mut self.buses {
            while let Some(entry) = b.delayed.first_entry() {
                if entry.key().0 > now {
                    break;
                }
                let ((_, seq), pending) = entry.remove_entry();
                b.pending
                    .insert((arbitration_key(&pending.frame), seq), pending);
            }
        }

        // 3. Nodes whose deadline has come, once per instant.
        for (ni, slot) in self.nodes.iter_mut().enumerate() {
            let due = slot.node.next_deadline().is_some_and(|d| d <= now);
            if due && slot.polled_at != Some(now) {
                slot.polled_at = Some(now);
                let bus = slot.bus;
                slot.node
                    .poll(now, &mut |f| outbox.push((bus, Sender::Node(ni), f)));
            }
        }
        for (bus, sender, frame) in outbox {
            if let Sender::Node(n) = sender {
                if self.sender_bus_off(Sender::Node(n), now) {
                    if let Some(b) = self.buses.get_mut(bus.0) {
                        b.stats.discarded_bus_off += 1;
                    }
                    continue;
                }
            }
            self.enqueue(bus, sender, now, frame);
        }

        // 4. Idle buses start their next frame.
        for bi in 0..self.buses.len() {
            self.start_next(bi);
        }
    }

    /// Ends a transmission: delivers, retries or counts the loss.
    fn finish(
        &mut self,
        bus: BusId,
        flight: InFlight,
        outbox: &mut Vec<(BusId, Sender, CanFrame)>,
    ) {
        let now = self.now;
        let sender = flight.pending.sender;
        let Some(b) = self.buses.get_mut(bus.0) else {
            return;
        };
        b.stats.busy = b.stats.busy + (flight.end - flight.start);
        match flight.outcome {
            Outcome::Retry => {
                b.stats.retransmissions += 1;
                let mut p = flight.pending;
                p.attempts += 1;
                if sender == Sender::Babbler {
                    // A babbler's frame is pending anyway while its window lasts.
                } else if p.attempts >= b.faults.max_attempts.max(1) {
                    b.stats.lost += 1;
                    self.port_done(sender);
                } else {
                    b.pending.insert(flight.key, p);
                }
            }
            Outcome::Lost => {
                b.stats.lost += 1;
                self.port_done(sender);
            }
            Outcome::Deliver(frame) => {
                b.stats.delivered += 1;
                let latency = now - flight.pending.queued;
                if latency > b.stats.max_latency {
                    b.stats.max_latency = latency;
                }
                if let Some(log) = self.log.as_mut() {
                    log.push(LogEntry {
                        time: now,
                        iface: b.name.clone(),
                        frame,
                    });
                }
                self.port_done(sender);
                for (ni, slot) in self.nodes.iter_mut().enumerate() {
                    if slot.bus != bus
                        || sender == Sender::Node(ni)
                        || in_window(&slot.bus_off, now)
                    {
                        continue;
                    }
                    slot.node.handle(now, &frame, &mut |f| {
                        outbox.push((bus, Sender::Node(ni), f))
                    });
                }
                for (pi, port) in self.ports.iter().enumerate() {
                    if port.bus != bus || sender == Sender::Port(pi) {
                        continue;
                    }
                    let mut s = port.shared.borrow_mut();
                    if !s.is_bus_off(now) {
                        s.deliver(now, frame);
                    }
                }
            }
        }
    }

    /// Starts the winner of arbitration on an idle bus.
    fn start_next(&mut self, bi: usize) {
        let now = self.now;
        loop {
            let Some(b) = self.buses.get(bi) else {
                return;
            };
            if b.in_flight.is_some() {
                return;
            }
            let babbler = b
                .babblers
                .iter()
                .filter(|x| x.from <= now && now < x.until)
                .map(|x| (arbitration_key(&x.frame), x.frame))
                .min_by_key(|x| x.0);
            let head = b.pending.first_key_value().map(|(k, p)| (*k, *p));
            let (key, pending) = match (head, babbler) {
                (Some((k, p)), Some((bk, _))) if k.0 < bk => (k, p),
                (_, Some((bk, frame))) => (
                    (bk, 0),
                    Pending {
                        frame,
                        sender: Sender::Babbler,
                        queued: now,
                        attempts: 0,
                    },
                ),
                (Some((k, p)), None) => (k, p),
                (None, None) => return,
            };
            if pending.sender != Sender::Babbler {
                if let Some(b) = self.buses.get_mut(bi) {
                    b.pending.remove(&key);
                }
                if self.sender_bus_off(pending.sender, now) {
                    if let Some(b) = self.buses.get_mut(bi) {
                        b.stats.discarded_bus_off += 1;
                    }
                    self.port_done(pending.sender);
                    continue;
                }
            }
            let Some(b) = self.buses.get_mut(bi) else {
                return;
            };
            let mut bits = b.timing.wire_bits(&pending.frame);
            let f = b.faults;
            let mut outcome = Outcome::Deliver(pending.frame);
            let mut extra_bits = 0;
            if f.corrupt_probability > 0.0 && b.rng.gen_bool(f.corrupt_probability.min(1.0)) {
                b.stats.corrupted += 1;
                let data = embedded_can::Frame::data(&pending.frame);
                if f.corrupt_model == CorruptModel::DeliverFlipped && !data.is_empty() {
                    let bit = b.rng.gen_range(0..data.len() * 8);
                    outcome = Outcome::Deliver(flip_bit(&pending.frame, bit));
                } else {
                    outcome = Outcome::Retry;
                    extra_bits = ERROR_FRAME_BITS;
                }
            } else if f.drop_probability > 0.0 && b.rng.gen_bool(f.drop_probability.min(1.0)) {
                outcome = Outcome::Lost;
            }
            if pending.sender == Sender::Babbler {
                b.stats.babbled += 1;
            }
            let wait = now - pending.queued;
            if wait > b.stats.max_queue_delay {
                b.stats.max_queue_delay = wait;
            }
            // Error frames are at the nominal rate.
            bits.nominal += extra_bits;
            let data_rate = b.data_bitrate.unwrap_or(b.bitrate);
            let end = now + wire_time_fd(bits, b.bitrate, data_rate);
            b.in_flight = Some(InFlight {
                pending,
                key,
                start: now,
                end,
                outcome,
            });
            return;
        }
    }

    /// The earliest event after the current instant's processing.
    fn next_event(&self) -> Option<Instant> {
        let now = self.now;
        let mut next: Option<Instant> = None;
        let mut consider = |t: Instant| {
            next = Some(next.map_or(t, |n| n.min(t)));
        };
        for b in &self.buses {
            if let Some(f) = b.in_flight {
                consider(f.end);
            }
            if let Some(((t, _), _)) = b.delayed.first_key_value() {
                consider(*t);
            }
            for x in &b.babblers {
                if x.from > now {
                    consider(x.from);
                }
            }
        }
        for slot in &self.nodes {
            if let Some(d) = slot.node.next_deadline() {
                if d > now {
                    consider(d);
                } else if slot.polled_at == Some(now) {
                    consider(now + Duration::from_micros(1));
                } else {
                    consider(now);
                }
            }
        }
        next
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use embedded_can::Frame;

    /// Records what it receives; answers a SYNC with one frame at `reply_id`.
    struct Recorder {
        seen: Vec<(Instant, CanFrame)>,
        reply: Option<CanFrame>,
        wake: Option<(Instant, CanFrame)>,
    }

    impl Recorder {
        fn new() -> Self {
            Recorder {
                seen: Vec::new(),
                reply: None,
                wake: None,
            }
        }
        fn replying(id: u16, len: usize) -> Self {
            Recorder {
                reply: CanFrame::new_standard(id, &[0u8; 8][..len]),
                ..Self::new()
            }
        }
    }

    impl SimNode for Recorder {
        fn handle(&mut self, now: Instant, frame: &CanFrame, tx: &mut dyn FnMut(CanFrame)) {
            self.seen.push((now, *frame));
            if frame.raw_id() == 0x080 {
                if let Some(r) = self.reply {
                    tx(r);
                }
            }
        }
        fn poll(&mut self, _now: Instant, tx: &mut dyn FnMut(CanFrame)) {
            if let Some((_, f)) = self.wake.take() {
                tx(f);
            }
        }
        fn next_deadline(&self) -> Option<Instant> {
            self.wake.map(|w| w.0)
        }
    }

    fn f(id: u16, data: &[u8]) -> CanFrame {
        CanFrame::new_standard(id, data).unwrap()
    }

    fn us(t: u64) -> Instant {
        Instant::from_micros(t)
    }

    #[test]
    fn delivered_to_everyone_but_the_sender() {
        let mut w = SimWorld::new(1);
        let bus = w.add_bus("can0", 1_000_000);
        let other = w.add_bus("can1", 1_000_000);
        let a = w.attach(bus, Recorder::new());
        let mut sender = Recorder::new();
        sender.wake = Some((us(500), f(0x123, &[0xAA])));
        let b = w.attach(bus, sender);
        let c = w.attach(other, Recorder::new());
        let p = w.port(bus);
        let q = w.port(bus);
        p.send(f(0x201, &[1, 2])).unwrap();
        w.run_until(us(1_000));

        let seen = |h| w.node::<Recorder>(h).unwrap().seen.clone();
        // 2 data bytes: 47 + 16 + ⌊49/4⌋ = 75 bits = 75 µs; 1 byte: 65 µs.
        assert_eq!(
            seen(a),
            vec![
                (us(75), f(0x201, &[1, 2])),
                (us(500 + 65), f(0x123, &[0xAA]))
            ]
        );
        assert_eq!(seen(b), vec![(us(75), f(0x201, &[1, 2]))]);
        assert!(seen(c).is_empty());
        assert_eq!(p.drain(), vec![(us(565), f(0x123, &[0xAA]))]);
        assert_eq!(
            q.drain(),
            vec![(us(75), f(0x201, &[1, 2])), (us(565), f(0x123, &[0xAA]))]
        );
        assert_eq!(w.now(), us(1_000));
        assert!(w.node::<Recorder>(NodeHandle(99)).is_none());
    }

    #[test]
    fn wire_time_follows_the_bitrate() {
        for (rate, t) in [
            (1_000_000, 135),
            (500_000, 270),
            (250_000, 540),
            (125_000, 1080),
        ] {
            let mut w = SimWorld::new(0);
            let bus = w.add_bus("can0", rate);
            let p = w.port(bus);
            let r = w.port(bus);
            p.send(f(0x181, &[0; 8])).unwrap();
            w.run_until(us(10_000));
            assert_eq!(r.receive(), Some((us(t), f(0x181, &[0; 8]))), "{rate}");
        }
    }

    #[test]
    fn seven_tpdos_after_a_sync_queue_behind_each_other() {
        let mut w = SimWorld::new(0);
        let bus = w.add_bus("arm", 1_000_000);
        let nodes: Vec<_> = (1..=7u16)
            .map(|n| w.attach(bus, Recorder::replying(0x180 + n, 8)))
            .collect();
        let master = w.port(bus);
        master.send(f(0x080, &[])).unwrap();
        w.run_until(us(5_000));
        let rx = master.drain();
        assert_eq!(rx.len(), 7);
        // SYNC takes 55 µs; then seven 135-bit frames back to back, lowest id first.
        for (i, (t, frame)) in rx.iter().enumerate() {
            assert_eq!(*t, us(55 + 135 * (i as u64 + 1)));
            assert_eq!(frame.raw_id(), 0x181 + i as u32);
        }
        let s = w.stats(bus);
        assert_eq!(s.delivered, 8);
        assert_eq!(s.busy, Duration::from_micros(55 + 7 * 135));
        assert_eq!(s.max_queue_delay, Duration::from_micros(6 * 135));
        assert_eq!(s.max_latency, Duration::from_micros(7 * 135));
        assert!((s.utilisation() - 1_000.0 / 5_000.0).abs() < 1e-9);
        assert_eq!(w.node::<Recorder>(nodes[0]).unwrap().seen.len(), 7);
        w.reset_stats(bus);
        assert_eq!(w.stats(bus).delivered, 0);
    }

    #[test]
    fn lowest_id_wins_but_never_preempts() {
        let (mut w, bus) = one_bus(0, false, FaultConfig::NONE);
        let p = w.port(bus);
        let r = w.port(bus);
        p.send(f(0x300, &[])).unwrap();
        w.run_until(us(10));
        p.send(f(0x200, &[])).unwrap();
        p.send(f(0x050, &[])).unwrap();
        p.send(f(0x100, &[])).unwrap();
        w.run_until(us(1_000));
        let order: Vec<u32> = r.drain().iter().map(|(_, f)| f.raw_id()).collect();
        assert_eq!(order, vec![0x300, 0x050, 0x100, 0x200]);
    }

    fn faulty_run(seed: u64) -> (String, BusStats) {
        let faults = FaultConfig {
            drop_probability: 0.05,
            corrupt_probability: 0.05,
            delay_probability: 0.2,
            max_extra_delay: Duration::from_micros(300),
            ..FaultConfig::NONE
        };
        let (mut w, bus) = one_bus(seed, false, faults);
        w.enable_log();
        for n in 1..=4u16 {
            w.attach(bus, Recorder::replying(0x180 + n, 6));
        }
        let master = w.port(bus);
        for cycle in 0..250u64 {
            master.send(f(0x080, &[])).unwrap();
            master
                .send(f(0x201, &(cycle as u32).to_le_bytes()))
                .unwrap();
            w.run_until(us((cycle + 1) * 4_000));
            let _ = master.drain();
        }
        (w.log_text(), w.stats(bus))
    }

    #[test]
    fn faults_are_deterministic_per_seed() {
        let (a, sa) = faulty_run(7);
        let (b, sb) = faulty_run(7);
        let (c, _) = faulty_run(8);
        assert_eq!(a, b);
        assert_eq!(sa, sb);
        assert_ne!(a, c);
        assert!(sa.lost > 0 && sa.retransmissions > 0, "{sa:?}");
        // 250 cycles × (SYNC + RPDO) sent, and 4 replies to every SYNC that arrived.
        let syncs = a.lines().filter(|l| l.ends_with(" 080#")).count() as u64;
        assert!(syncs < 250);
        assert_eq!(sa.delivered + sa.lost, 250 * 2 + 4 * syncs);
        assert_eq!(a.lines().count() as u64, sa.delivered);
    }

    /// A world of `seed` with one bus `can0` at 1 Mbit/s (`fd_bus`: CAN FD, its data phase
    /// at 5 Mbit/s) and the faults `faults` on it ([`FaultConfig::NONE`]: a clean bus).
    fn one_bus(seed: u64, fd_bus: bool, faults: FaultConfig) -> (SimWorld, BusId) {
        let mut w = SimWorld::new(seed);
        let bus = if fd_bus {
            w.add_fd_bus("can0", 1_000_000, 5_000_000)
        } else {
            w.add_bus("can0", 1_000_000)
        };
        w.set_faults(bus, faults);
        (w, bus)
    }

    #[test]
    fn corruption_is_retransmitted_then_given_up() {
        let (mut w, bus) = one_bus(
            3,
            false,
            FaultConfig {
                corrupt_probability: 1.0,
                max_attempts: 3,
                ..FaultConfig::NONE
            },
        );
        let p = w.port(bus);
        let r = w.port(bus);
        p.send(f(0x181, &[0; 8])).unwrap();
        w.run_until(us(10_000));
        assert_eq!(r.receive(), None);
        let s = w.stats(bus);
        assert_eq!((s.delivered, s.lost, s.retransmissions), (0, 1, 3));
        assert_eq!(s.busy, Duration::from_micros(3 * (135 + 17)));
    }

    /// Sends `sent` through a bus that delivers every frame with one bit flipped, and
    /// returns what arrived and how many data bits differ.
    fn through_a_flipping_bus(fd_bus: bool, sent: CanFrame) -> (CanFrame, u32) {
        let (mut w, bus) = one_bus(
            3,
            fd_bus,
            FaultConfig {
                corrupt_probability: 1.0,
                corrupt_model: CorruptModel::DeliverFlipped,
                ..FaultConfig::NONE
            },
        );
        let p = w.port(bus);
        let r = w.port(bus);
        p.send(sent).unwrap();
        w.run_until(us(1_000));
        let (_, got) = r.receive().unwrap();
        let flipped = got
            .data()
            .iter()
            .zip(sent.data())
            .map(|(a, b)| (a ^ b).count_ones())
            .sum();
        (got, flipped)
    }

    #[test]
    fn corruption_can_be_delivered_with_a_flipped_bit() {
        let sent = f(0x181, &[0x12, 0x34, 0x56, 0x78, 0x9A, 0xBC, 0xDE, 0xF0]);
        let (got, flipped) = through_a_flipping_bus(false, sent);
        assert_eq!(flipped, 1);
        assert_eq!(got.raw_id(), 0x181);
    }

    #[test]
    fn bus_off_port_neither_sends_nor_receives() {
        let (mut w, bus) = one_bus(0, false, FaultConfig::NONE);
        let p = w.port(bus);
        let other = w.port(bus);
        w.bus_off_port(&p, us(1_000), us(2_000));
        p.send(f(0x100, &[])).unwrap(); // queued at 0, before the window
        w.run_until(us(1_000));
        assert_eq!(p.send(f(0x101, &[])), Err(crate::SendError::BusOff));
        other.send(f(0x102, &[])).unwrap();
        w.run_until(us(2_000));
        assert_eq!(p.receive(), None);
        p.send(f(0x103, &[])).unwrap();
        w.run_until(us(3_000));
        let got: Vec<u32> = other.drain().iter().map(|(_, f)| f.raw_id()).collect();
        assert_eq!(got, vec![0x100, 0x103]);
    }

    #[test]
    fn bus_off_node_frames_are_discarded() {
        let (mut w, bus) = one_bus(0, false, FaultConfig::NONE);
        let n = w.attach(bus, Recorder::replying(0x181, 2));
        w.bus_off_node(n, us(0), us(1_000));
        let m = w.port(bus);
        m.send(f(0x080, &[])).unwrap();
        w.run_until(us(2_000));
        m.send(f(0x080, &[])).unwrap();
        w.run_until(us(3_000));
        assert_eq!(m.drain().len(), 1);
        assert_eq!(w.node::<Recorder>(n).unwrap().seen.len(), 1);
    }

    #[test]
    fn babbler_starves_higher_ids() {
        let (mut w, bus) = one_bus(0, false, FaultConfig::NONE);
        w.add_babbler(bus, f(0x001, &[0xFF; 8]), us(1_000), us(11_000));
        let p = w.port(bus);
        let r = w.port(bus);
        w.run_until(us(2_000));
        p.send(f(0x181, &[1])).unwrap();
        w.run_until(us(20_000));
        let rx = r.drain();
        let (t, last) = rx.last().copied().unwrap();
        assert_eq!(last.raw_id(), 0x181);
        // Held back until the babbling stops (the frame on the wire at 11 ms ends first).
        assert!(t > us(11_000) && t < us(11_300), "{t}");
        let s = w.stats(bus);
        assert!(s.babbled >= 74, "{s:?}");
        assert!(s.max_queue_delay > Duration::from_millis(9));
    }

    #[test]
    fn corrupted_babbler_stops_with_its_window() {
        let (mut w, bus) = one_bus(
            5,
            false,
            FaultConfig {
                corrupt_probability: 0.5,
                ..FaultConfig::NONE
            },
        );
        w.add_babbler(bus, f(0x001, &[0; 8]), us(0), us(2_000));
        let r = w.port(bus);
        w.run_until(us(10_000));
        let last = r.drain().last().map(|(t, _)| *t).unwrap();
        assert!(last <= us(2_200), "{last}");
        let s = w.stats(bus);
        assert!(s.corrupted > 0 && s.corrupted == s.retransmissions, "{s:?}");
        // Nothing after the window but the frame that straddles its end (and its error frame).
        assert!(s.busy <= Duration::from_micros(2_000 + 135 + 17), "{s:?}");
    }

    #[test]
    fn port_as_embedded_can_bus() {
        use embedded_can::nb::Can;
        fn assert_bus<B: seam_hal::CanBus>(_: &B) {}
        let (mut w, bus) = one_bus(0, false, FaultConfig::NONE);
        let mut a = w.port(bus).into_can();
        let mut b = w.port(bus).into_can();
        assert_bus(&a);
        assert_eq!(a.transmit(&f(0x201, &[7])), Ok(None));
        assert_eq!(b.receive(), Err(nb::Error::WouldBlock));
        w.run_until(us(1_000));
        assert_eq!(b.receive(), Ok(f(0x201, &[7])));
        a.port().set_capacity(1, 1);
        assert_eq!(a.transmit(&f(0x202, &[])), Ok(None));
        assert_eq!(a.transmit(&f(0x203, &[])), Err(nb::Error::WouldBlock));
        b.port().set_capacity(1, 1);
        w.run_until(us(2_000));
        a.transmit(&f(0x204, &[])).unwrap();
        w.run_until(us(3_000));
        assert_eq!(
            b.receive(),
            Err(nb::Error::Other(seam_hal::can::BusError::Overrun))
        );
        assert_eq!(b.receive(), Ok(f(0x202, &[])));
        assert_eq!(b.port().rx_overruns(), 1);
    }

    #[test]
    fn exact_timing_is_shorter() {
        let (mut w, bus) = one_bus(0, false, FaultConfig::NONE);
        w.set_bit_timing(bus, BitTiming::Exact);
        let p = w.port(bus);
        let r = w.port(bus);
        p.send(f(0x555, &[0x55; 8])).unwrap();
        w.run_until(us(1_000));
        let (t, _) = r.receive().unwrap();
        assert!(t >= us(111) && t < us(135), "{t}");
    }

    fn fd(id: u16, data: &[u8], brs: bool) -> CanFrame {
        CanFrame::new_fd(embedded_can::StandardId::new(id).unwrap(), data, brs).unwrap()
    }

    /// When a frame sent at 0 on a fresh bus is delivered.
    fn delivery_time(w: &mut SimWorld, bus: BusId, frame: CanFrame) -> Instant {
        let p = w.port(bus);
        let r = w.port(bus);
        p.send(frame).unwrap();
        w.run_until(us(10_000));
        r.receive().unwrap().0
    }

    /// A world with one CAN FD bus `can0`, 1 Mbit/s nominal and 5 Mbit/s data.
    fn fd_world() -> (SimWorld, BusId) {
        let mut w = SimWorld::new(0);
        let bus = w.add_fd_bus("can0", 1_000_000, 5_000_000);
        (w, bus)
    }

    /// [`delivery_time`] on a fresh [`fd_world`].
    fn fd_delivery_time(frame: CanFrame) -> Instant {
        let (mut w, bus) = fd_world();
        delivery_time(&mut w, bus, frame)
    }

    #[test]
    fn fd_data_phase_runs_at_the_data_bitrate() {
        let frame = fd(0x001, &[0; 8], true);
        let (mut w, fast) = fd_world();
        assert_eq!(w.data_bitrate(fast), Some(5_000_000));
        assert_eq!(w.bitrate(fast), Some(1_000_000));
        // Worst case: 33 nominal bits (33 µs) + 114 data bits (22.8 µs), rounded up.
        assert_eq!(delivery_time(&mut w, fast, frame), us(56));
        assert_eq!(w.stats(fast).busy, Duration::from_micros(56));

        // Without bit-rate switch, or on a bus without a data rate, all 147 bits are nominal.
        assert_eq!(fd_delivery_time(fd(0x001, &[0; 8], false)), us(147));
        let mut w = SimWorld::new(0);
        let classic = w.add_bus("can0", 1_000_000);
        assert_eq!(w.data_bitrate(classic), None);
        assert_eq!(delivery_time(&mut w, classic, frame), us(147));

        // 64 bytes at 1/5 Mbit/s: 33 µs + 679 data bits / 5 = 168.8 µs, rounded up.
        assert_eq!(fd_delivery_time(fd(0x001, &[0; 64], true)), us(169));

        // Exact timing of an unstuffed frame: 29 µs + 97 / 5 µs = 48.4 µs.
        let (mut w, fast) = fd_world();
        w.set_bit_timing(fast, BitTiming::Exact);
        assert_eq!(
            delivery_time(&mut w, fast, fd(0x555, &[0x55; 8], true)),
            us(49)
        );
    }

    #[test]
    fn fd_error_frames_are_nominal() {
        let (mut w, bus) = one_bus(
            3,
            true,
            FaultConfig {
                corrupt_probability: 1.0,
                max_attempts: 2,
                ..FaultConfig::NONE
            },
        );
        let p = w.port(bus);
        p.send(fd(0x181, &[0; 8], true)).unwrap();
        w.run_until(us(10_000));
        // Each attempt: 33 + 17 nominal bits and 114 data bits = 72.8 µs, rounded up.
        assert_eq!(w.stats(bus).busy, Duration::from_micros(2 * 73));
    }

    #[test]
    fn flipped_fd_frames_stay_fd() {
        let (got, flipped) = through_a_flipping_bus(true, fd(0x181, &[0xA5; 48], true));
        assert!(got.is_fd() && got.bit_rate_switch());
        assert_eq!(flipped, 1);
    }

    /// The world's log as candump text, checked to read back as the log.
    fn log_text_read_back(w: &SimWorld) -> String {
        let text = w.log_text();
        assert_eq!(crate::candump::parse_log(&text).unwrap(), w.log());
        text
    }

    #[test]
    fn fd_frames_in_the_log() {
        let (mut w, bus) = fd_world();
        w.enable_log();
        let p = w.port(bus);
        p.send(fd(0x001, &[0x80, 0, 0x80, 0, 0, 0, 0x08, 0], true))
            .unwrap();
        p.send(f(0x002, &[1])).unwrap();
        w.run_until(us(1_000));
        assert_eq!(
            log_text_read_back(&w),
            "(0.000056) can0 001##18000800000000800\n(0.000121) can0 002#01\n"
        );
    }

    #[test]
    fn log_records_deliveries_and_reads_back() {
        let mut w = SimWorld::new(0);
        let bus = w.add_bus("arm", 1_000_000);
        w.attach(bus, Recorder::replying(0x181, 6));
        w.enable_log();
        let p = w.port(bus);
        p.send(f(0x080, &[])).unwrap();
        w.run_until(us(1_000));
        assert_eq!(
            log_text_read_back(&w),
            "(0.000055) arm 080#\n(0.000170) arm 181#000000000000\n"
        );
        assert_eq!(w.take_log().len(), 2);
        assert!(w.log().is_empty());
    }
}
