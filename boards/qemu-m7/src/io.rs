//! The node's I/O on this board, all in memory: CAN queues to and from the motors, datagram
//! queues to and from the policy, no e-stop. Its hooks time the node's calls.

use heapless::Deque;
use seam_controller::node::{Call, NodeIo};
use seam_controller::uplink::To;
use seam_hal::{CanFrame, Instant};
use seam_link_protocol::MAX_DATAGRAM;

use crate::measure::Clock;

/// A queue of up to `N` datagrams, copied in and out.
pub struct Datagrams<const N: usize> {
    bufs: [[u8; MAX_DATAGRAM]; N],
    lens: [usize; N],
    head: usize,
    len: usize,
    /// Datagrams that found the queue full (or were too large).
    pub overflow: u32,
}

impl<const N: usize> Datagrams<N> {
    /// An empty queue.
    pub const fn new() -> Self {
        Datagrams {
            bufs: [[0; MAX_DATAGRAM]; N],
            lens: [0; N],
            head: 0,
            len: 0,
            overflow: 0,
        }
    }

    /// Queues a copy of `d`.
    pub fn push(&mut self, d: &[u8]) {
        if self.len == N || d.len() > MAX_DATAGRAM {
            self.overflow += 1;
            return;
        }
        let i = (self.head + self.len) % N;
        self.bufs[i][..d.len()].copy_from_slice(d);
        self.lens[i] = d.len();
        self.len += 1;
    }

    /// The oldest datagram.
    pub fn front(&self) -> Option<&[u8]> {
        (self.len > 0).then(|| &self.bufs[self.head][..self.lens[self.head]])
    }

    /// Drops the oldest datagram.
    pub fn pop(&mut self) {
        if self.len > 0 {
            self.head = (self.head + 1) % N;
            self.len -= 1;
        }
    }
}

/// Calls timed separately, as [`Call`] numbers them.
pub const CALLS: [Call; 5] = [
    Call::Frame,
    Call::Datagram,
    Call::Chunk,
    Call::Tick,
    Call::Poll,
];

fn index(call: Call) -> usize {
    match call {
        Call::Frame => 0,
        Call::Datagram => 1,
        Call::Chunk => 2,
        Call::Tick => 3,
        Call::Poll => 4,
    }
}

/// The board's devices.
pub struct BoardIo<'c> {
    /// Frames from the motors, with their bus.
    pub can_rx: Deque<(u8, CanFrame), 64>,
    /// Frames to the motors.
    pub can_tx: Deque<(u8, CanFrame), 64>,
    /// Datagrams from the policy.
    pub downlink: Datagrams<16>,
    /// Datagrams to the policy.
    pub uplink: Datagrams<16>,
    /// Frames that found a CAN queue full.
    pub can_overflow: u32,
    /// A chunk was completed (accepted or not) in this poll.
    pub chunk_taken: bool,
    /// The e-stop input.
    pub estop: bool,
    /// Instructions spent in each [`CALLS`] call since start (frames are not timed: a
    /// reading costs as much as a frame's intake).
    pub call_insns: [u64; 5],
    /// The most instructions one call of each kind took.
    pub call_max: [u32; 5],
    /// Calls of each kind.
    pub calls: [u32; 5],
    clock: &'c Clock,
    mark: u32,
}

impl<'c> BoardIo<'c> {
    /// Empty queues, timed by `clock`.
    pub fn new(clock: &'c Clock) -> Self {
        BoardIo {
            can_rx: Deque::new(),
            can_tx: Deque::new(),
            downlink: Datagrams::new(),
            uplink: Datagrams::new(),
            can_overflow: 0,
            chunk_taken: false,
            estop: false,
            call_insns: [0; 5],
            call_max: [0; 5],
            calls: [0; 5],
            clock,
            mark: 0,
        }
    }
}

impl NodeIo for BoardIo<'_> {
    fn receive_frame(&mut self, now: Instant) -> Option<(u8, Instant, CanFrame)> {
        self.can_rx.pop_front().map(|(bus, f)| (bus, now, f))
    }

    fn transmit_frame(&mut self, _now: Instant, bus: u8, frame: &CanFrame) {
        if self.can_tx.push_back((bus, *frame)).is_err() {
            self.can_overflow += 1;
        }
    }

    fn receive_datagram(&mut self, now: Instant, buf: &mut [u8]) -> Option<(Instant, usize)> {
        let d = self.downlink.front()?;
        let n = d.len().min(buf.len());
        buf[..n].copy_from_slice(&d[..n]);
        self.downlink.pop();
        Some((now, n))
    }

    fn send_datagram(&mut self, _t: Instant, _to: To, datagram: &[u8]) {
        self.uplink.push(datagram);
    }

    fn estop(&mut self, _now: Instant) -> bool {
        self.estop
    }

    fn enter(&mut self, call: Call) {
        if call != Call::Frame {
            self.mark = self.clock.now();
        }
    }

    fn leave(&mut self, call: Call) {
        let i = index(call);
        self.calls[i] += 1;
        if call != Call::Frame {
            let insns = self.clock.insns_since(self.mark);
            self.call_insns[i] += u64::from(insns);
            self.call_max[i] = self.call_max[i].max(insns);
        }
        if call == Call::Chunk {
            self.chunk_taken = true;
        }
    }
}
