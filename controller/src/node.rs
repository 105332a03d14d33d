//! The servo node: the whole controller, one servo period per call.
//!
//! ```text
//!            ┌──────────────────────────── Node::poll(now, io) ─────────────────────────────┐
//! CAN rx ───►│ Controller::on_can_frame ─┐                                                  │
//! datagrams ►│ Uplink::on_datagram ──────┼─► Controller::tick ──► CAN tx ─► Uplink::poll ──►│ datagrams
//! e-stop ───►│ ──────────────────────────┘                                                  │
//!            └──────────────────────────────────────────────────────────────────────────────┘
//! ```
//!
//! [`Node`] owns the [`Controller`] and its [`Uplink`] and fixes the order of one period:
//! every CAN frame received, then every datagram (each at its own receive time), the e-stop
//! input, the tick (RPDO1s and SYNC out), and last the uplink's poll (the request the tick
//! prepared, Status, Telemetry). That order is the controller's contract and lives here
//! only: the Linux daemon, the virtual-time simulation, the tests and the benches all run
//! this loop, each with its own [`NodeIo`]. A real-time loop may instead run the period
//! without the link ([`Node::servo`]) and serve the link alone ([`Node::serve_link`]) after
//! the period's frames are out, so that a chunk's intake never delays them.
//!
//! [`HalIo`] is the [`NodeIo`] made of hal's traits: CAN buses ([`CanBus`]), a datagram
//! link ([`DatagramLink`]) and an e-stop input ([`EStop`]), as a board has them.
//!
//! Like the controller, the node allocates nothing after [`Node::new`] and never panics.

use core::fmt;

use seam_hal::nb;
use seam_hal::{CanBus, CanFrame, CryptoRng, DatagramLink, EStop, Instant, RngCore};
use seam_link_protocol::{Key, MAX_DATAGRAM};

use crate::config::RobotConfig;
use crate::controller::{Controller, InitError, TickInput};
use crate::safety::SafetyState;
use crate::schedule::Method;
use crate::uplink::{Dropped, Event, SetupError, To, Uplink, UplinkConfig};

/// Most datagrams one call takes from the link: a flood cannot hold the servo period.
pub const MAX_DATAGRAMS_PER_POLL: usize = 256;

/// Bytes of the receive buffer: one more than the largest datagram, so that an oversized
/// datagram, truncated by the transport to this, is still seen as too large.
pub const RX_BUFFER: usize = MAX_DATAGRAM + 1;

/// Which of the controller's calls a [`NodeIo::enter`] / [`NodeIo::leave`] pair brackets.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Call {
    /// [`Controller::on_can_frame`].
    Frame,
    /// [`Uplink::on_datagram`] on a datagram that carried no chunk.
    Datagram,
    /// [`Uplink::on_datagram`] on the datagram that completed a chunk (accepted or not).
    Chunk,
    /// [`Controller::tick`].
    Tick,
    /// [`Uplink::poll`].
    Poll,
}

/// What a [`Node`] reads and writes: the CAN buses, the upstream link and the e-stop input,
/// plus optional hooks around the controller's calls (for measurement; they do nothing by
/// default).
///
/// The hooks [`NodeIo::enter`] and [`NodeIo::leave`] bracket the controller's own work;
/// `transmit_frame` and `send_datagram` are called inside the brackets (from the tick and
/// the uplink), the `receive_*` calls outside.
pub trait NodeIo {
    /// The next CAN frame received on any bus since the last call, with its bus index and
    /// its receive time (`now`, the period's start, if the bus gives none); `None` once
    /// every bus is empty.
    fn receive_frame(&mut self, now: Instant) -> Option<(u8, Instant, CanFrame)>;
    /// Queues `frame` on bus `bus` at `now`.
    fn transmit_frame(&mut self, now: Instant, bus: u8, frame: &CanFrame);
    /// The next datagram from upstream, copied into `buf`, with its receive time; `None`
    /// when none waits.
    fn receive_datagram(&mut self, now: Instant, buf: &mut [u8]) -> Option<(Instant, usize)>;
    /// Sends one datagram upstream, to the peer or to the source of the datagram being
    /// handled ([`To`]; a link with one peer ignores it); `t` is the time it was made.
    fn send_datagram(&mut self, t: Instant, to: To, datagram: &[u8]);
    /// Is the e-stop input asserted at `now`?
    fn estop(&mut self, now: Instant) -> bool;
    /// Called before each datagram is handled.
    fn before_datagram(&mut self, _ctl: &Controller) {}
    /// Called when the datagram just handled, received at `t`, opened a session: its
    /// source is the peer from now on (a UDP transport moves its peer address there).
    fn session_opened(&mut self, _t: Instant) {}
    /// Called after each datagram was handled, with its outcome.
    fn after_datagram(
        &mut self,
        _ctl: &Controller,
        _t: Instant,
        _datagram: &[u8],
        _result: &Result<Event, Dropped>,
    ) {
    }
    /// Called as the controller's call `call` begins.
    fn enter(&mut self, _call: Call) {}
    /// Called as it ends.
    fn leave(&mut self, _call: Call) {}
}

/// Why a [`Node`] could not be made.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
pub enum NodeError {
    /// The controller refused the configuration.
    #[error("controller: {0}")]
    Controller(InitError),
    /// The uplink refused it.
    #[error("uplink: {0}")]
    Uplink(SetupError),
}

/// What one [`Node::poll`] (or [`Node::servo`]) did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Outcome {
    /// The safety state after the tick.
    pub state: SafetyState,
    /// CAN frames received and handed to the controller.
    pub frames_in: u32,
    /// CAN frames the tick emitted.
    pub frames_out: u32,
    /// Datagrams taken from the link.
    pub datagrams_in: u32,
}

/// The controller and its uplink, run one servo period at a time.
pub struct Node {
    ctl: Controller,
    uplink: Uplink,
    rx: [u8; RX_BUFFER],
}

impl fmt::Debug for Node {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Node")
            .field("controller", &self.ctl)
            .field("uplink", &self.uplink)
            .finish_non_exhaustive()
    }
}

impl Node {
    /// A node for `config` executing `method`, on the upstream link key `key`, started at
    /// `now`. `entropy` (the board's hardware random number generator; `getrandom` on
    /// Linux) seeds the handshake's nonces and draws the first request id, so a session
    /// recorded earlier and replayed into this run answers nothing. The only call that
    /// allocates (the limiters' buffers).
    ///
    /// # Errors
    /// [`NodeError`] if the configuration does not fit the controller or the link.
    pub fn new(
        config: RobotConfig,
        method: Method,
        key: Key,
        uplink: UplinkConfig,
        now: Instant,
        entropy: &mut (impl RngCore + CryptoRng),
    ) -> Result<Self, NodeError> {
        let first_request_id = entropy.next_u32();
        let uplink = Uplink::new(key, &config, uplink, entropy).map_err(NodeError::Uplink)?;
        let mut ctl = Controller::new(config, method, now).map_err(NodeError::Controller)?;
        ctl.set_next_request_id(first_request_id);
        Ok(Node {
            ctl,
            uplink,
            rx: [0; RX_BUFFER],
        })
    }

    /// One servo period at `now`: CAN frames in, datagrams in, e-stop, tick, CAN frames
    /// out, then the uplink's request, Status and Telemetry out.
    pub fn poll(&mut self, now: Instant, io: &mut impl NodeIo) -> Outcome {
        let frames_in = self.take_frames(io, now);
        let datagrams_in = self.serve_link(now, io);
        self.tick(now, io, frames_in, datagrams_in)
    }

    /// [`Node::poll`] without the link: CAN frames in, e-stop, tick, CAN frames out, the
    /// uplink's poll. For a real-time loop that serves the link itself
    /// ([`Node::serve_link`]) in the rest of the period, after the frames are out: a chunk's
    /// intake (MAC, reassembly, decoding, validation, alignment) then never delays a
    /// period's frames. A datagram served after the period's tick is taken by the next tick,
    /// as [`Node::poll`] at the next period would take it.
    pub fn servo(&mut self, now: Instant, io: &mut impl NodeIo) -> Outcome {
        let frames_in = self.take_frames(io, now);
        self.tick(now, io, frames_in, 0)
    }

    fn take_frames(&mut self, io: &mut impl NodeIo, now: Instant) -> u32 {
        let mut frames_in = 0u32;
        while let Some((bus, t, frame)) = io.receive_frame(now) {
            io.enter(Call::Frame);
            self.ctl.on_can_frame(t, bus, &frame);
            io.leave(Call::Frame);
            frames_in = frames_in.saturating_add(1);
        }
        frames_in
    }

    /// The e-stop input, the tick, CAN frames out, the uplink's poll.
    fn tick(
        &mut self,
        now: Instant,
        io: &mut impl NodeIo,
        frames_in: u32,
        datagrams_in: u32,
    ) -> Outcome {
        let estop = io.estop(now);
        let mut frames_out = 0u32;
        io.enter(Call::Tick);
        let input = TickInput {
            estop,
            upstream_closed: !self.uplink.has_session(),
        };
        self.ctl.tick(now, input, &mut |bus, frame| {
            frames_out = frames_out.saturating_add(1);
            io.transmit_frame(now, bus, &frame);
        });
        io.leave(Call::Tick);
        io.enter(Call::Poll);
        self.uplink.poll(now, &mut self.ctl, &mut |to, d| {
            io.send_datagram(now, to, d)
        });
        io.leave(Call::Poll);
        Outcome {
            state: self.ctl.state(),
            frames_in,
            frames_out,
            datagrams_in,
        }
    }

    /// Takes every waiting datagram (at most [`MAX_DATAGRAMS_PER_POLL`]), each at its own
    /// receive time, and sends the replies. Returns how many were taken. [`Node::poll`]
    /// calls it; a real-time loop may call it between periods too.
    pub fn serve_link(&mut self, now: Instant, io: &mut impl NodeIo) -> u32 {
        let mut n = 0u32;
        while (n as usize) < MAX_DATAGRAMS_PER_POLL {
            let Some((t, len)) = io.receive_datagram(now, &mut self.rx) else {
                break;
            };
            n += 1;
            let datagram = self.rx.get(..len).unwrap_or(&[]);
            io.before_datagram(&self.ctl);
            let counters = self.uplink.counters();
            let chunks_before = counters.chunks + counters.chunks_invalid;
            let sessions_before = counters.sessions;
            io.enter(Call::Datagram);
            let r = self
                .uplink
                .on_datagram(t, datagram, &mut self.ctl, &mut |to, d| {
                    io.send_datagram(t, to, d);
                });
            let counters = self.uplink.counters();
            if counters.sessions != sessions_before {
                io.session_opened(t);
            }
            io.leave(
                if counters.chunks + counters.chunks_invalid == chunks_before {
                    Call::Datagram
                } else {
                    Call::Chunk
                },
            );
            io.after_datagram(&self.ctl, t, datagram, &r);
        }
        n
    }

    /// The controller.
    #[must_use]
    pub const fn controller(&self) -> &Controller {
        &self.ctl
    }

    /// The uplink.
    #[must_use]
    pub const fn uplink(&self) -> &Uplink {
        &self.uplink
    }

    /// The safety state.
    #[must_use]
    pub fn state(&self) -> SafetyState {
        self.ctl.state()
    }

    /// Asks for an orderly stop ([`Controller::request_stop`]); takes effect at the next
    /// period.
    pub fn request_stop(&mut self, now: Instant) -> bool {
        self.ctl.request_stop(now)
    }

    /// Switches every drive off in order once the robot holds at rest
    /// ([`Controller::disable_drives`]).
    pub fn disable_drives(&mut self) -> bool {
        self.ctl.disable_drives()
    }

    /// Clears a requested stop ([`Controller::resume`]).
    pub fn resume(&mut self, now: Instant) -> bool {
        self.ctl.resume(now)
    }

    /// Clears latched faults ([`Controller::reset_faults`]); refused while `estop` is
    /// asserted.
    pub fn reset_faults(&mut self, now: Instant, estop: bool) -> bool {
        self.ctl.reset_faults(now, estop)
    }

    /// Sets the servo-overrun count reported upstream ([`Uplink::set_servo_overruns`]).
    pub fn set_servo_overruns(&mut self, overruns: u32) {
        self.uplink.set_servo_overruns(overruns);
    }
}

/// Counters of a [`HalIo`]'s devices.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct HalIoCounters {
    /// Frames not queued: the bus's transmit queue was full.
    pub tx_full: u32,
    /// Lower-priority frames a transmit displaced from the queue (and dropped).
    pub tx_displaced: u32,
    /// Transmit or receive errors reported by a bus.
    pub bus_errors: u32,
    /// Datagrams not sent: the link refused or was busy.
    pub send_errors: u32,
    /// Receive errors reported by the link.
    pub receive_errors: u32,
}

/// A [`NodeIo`] made of hal's traits: `N` CAN buses (bus `i` is the configuration's bus
/// `i`), one datagram link and one e-stop input. Frames and datagrams are stamped with the
/// period's start.
#[derive(Debug)]
pub struct HalIo<B, L, E, const N: usize> {
    /// The CAN buses.
    pub buses: [B; N],
    /// The upstream link.
    pub link: L,
    /// The e-stop input.
    pub estop: E,
    /// What went wrong on the devices.
    pub counters: HalIoCounters,
    /// The bus being drained.
    rx_bus: usize,
}

impl<B: CanBus, L: DatagramLink, E: EStop, const N: usize> HalIo<B, L, E, N> {
    /// The devices of a node.
    pub const fn new(buses: [B; N], link: L, estop: E) -> Self {
        HalIo {
            buses,
            link,
            estop,
            counters: HalIoCounters {
                tx_full: 0,
                tx_displaced: 0,
                bus_errors: 0,
                send_errors: 0,
                receive_errors: 0,
            },
            rx_bus: 0,
        }
    }
}

fn bump(c: &mut u32) {
    *c = c.saturating_add(1);
}

impl<B: CanBus, L: DatagramLink, E: EStop, const N: usize> NodeIo for HalIo<B, L, E, N> {
    fn receive_frame(&mut self, now: Instant) -> Option<(u8, Instant, CanFrame)> {
        while let Some(bus) = self.buses.get_mut(self.rx_bus) {
            match bus.receive() {
                Ok(f) => return Some((u8::try_from(self.rx_bus).unwrap_or(u8::MAX), now, f)),
                Err(nb::Error::WouldBlock) => self.rx_bus += 1,
                Err(nb::Error::Other(_)) => {
                    bump(&mut self.counters.bus_errors);
                    self.rx_bus += 1;
                }
            }
        }
        self.rx_bus = 0;
        None
    }

    fn transmit_frame(&mut self, _now: Instant, bus: u8, frame: &CanFrame) {
        let Some(b) = self.buses.get_mut(usize::from(bus)) else {
            bump(&mut self.counters.bus_errors);
            return;
        };
        match b.transmit(frame) {
            Ok(None) => {}
            Ok(Some(_)) => bump(&mut self.counters.tx_displaced),
            Err(nb::Error::WouldBlock) => bump(&mut self.counters.tx_full),
            Err(nb::Error::Other(_)) => bump(&mut self.counters.bus_errors),
        }
    }

    fn receive_datagram(&mut self, now: Instant, buf: &mut [u8]) -> Option<(Instant, usize)> {
        match self.link.receive(buf) {
            Ok(n) => Some((now, n)),
            Err(nb::Error::WouldBlock) => None,
            Err(nb::Error::Other(_)) => {
                bump(&mut self.counters.receive_errors);
                None
            }
        }
    }

    fn send_datagram(&mut self, _t: Instant, _to: To, datagram: &[u8]) {
        if self.link.send(datagram).is_err() {
            bump(&mut self.counters.send_errors);
        }
    }

    fn estop(&mut self, _now: Instant) -> bool {
        self.estop.is_asserted()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::safety::FaultReason;
    use seam_hal::estop::SoftEStop;
    use seam_hal::link::LinkError;
    use seam_hal::BusError;
    use std::collections::VecDeque;
    use std::vec::Vec;

    /// A bus that records what is sent and yields what was queued for receipt.
    #[derive(Default)]
    struct Bus {
        rx: VecDeque<CanFrame>,
        tx: Vec<CanFrame>,
        full: bool,
    }

    impl seam_hal::embedded_can::nb::Can for Bus {
        type Frame = CanFrame;
        type Error = BusError;
        fn transmit(&mut self, f: &CanFrame) -> nb::Result<Option<CanFrame>, BusError> {
            if self.full {
                return Err(nb::Error::WouldBlock);
            }
            self.tx.push(*f);
            Ok(None)
        }
        fn receive(&mut self) -> nb::Result<CanFrame, BusError> {
            self.rx.pop_front().ok_or(nb::Error::WouldBlock)
        }
    }

    #[derive(Default)]
    struct Link {
        rx: VecDeque<Vec<u8>>,
        tx: Vec<Vec<u8>>,
    }

    impl DatagramLink for Link {
        fn send(&mut self, d: &[u8]) -> nb::Result<(), LinkError> {
            self.tx.push(d.to_vec());
            Ok(())
        }
        fn receive(&mut self, buf: &mut [u8]) -> nb::Result<usize, LinkError> {
            let d = self.rx.pop_front().ok_or(nb::Error::WouldBlock)?;
            let b = buf
                .get_mut(..d.len())
                .ok_or(nb::Error::Other(LinkError::Truncated))?;
            b.copy_from_slice(&d);
            Ok(d.len())
        }
    }

    /// The default robot's three buses.
    type Io = HalIo<Bus, Link, SoftEStop, 3>;

    fn node() -> (Node, Io) {
        let node = Node::new(
            RobotConfig::bimanual(),
            Method::AsyncBlend,
            Key::new([7; 32]),
            UplinkConfig::default(),
            Instant::from_millis(1),
            &mut <rand_chacha::ChaCha20Rng as rand_chacha::rand_core::SeedableRng>::seed_from_u64(
                1,
            ),
        )
        .unwrap();
        let io = HalIo::new(
            [Bus::default(), Bus::default(), Bus::default()],
            Link::default(),
            SoftEStop::default(),
        );
        (node, io)
    }

    #[test]
    fn a_period_emits_frames_on_every_bus_and_a_status_upstream() {
        let (mut node, mut io) = node();
        let out = node.poll(Instant::from_millis(1), &mut io);
        assert_eq!(out.state, SafetyState::Enabling);
        let sent: usize = io.buses.iter().map(|b| b.tx.len()).sum();
        assert_eq!(out.frames_out as usize, sent);
        assert!(
            io.buses.iter().all(|b| !b.tx.is_empty()),
            "a bus got nothing"
        );
        // Status and Telemetry are due at the first poll, but no session is open: nothing
        // goes upstream, and both are counted as not sent.
        assert!(io.link.tx.is_empty());
        assert_eq!(node.uplink().counters().no_session, 2);
    }

    /// Queues a policy's Hello (under the hello key, fresh nonce `nonce`) on the link.
    fn queue_policy_hello(node: &Node, io: &mut Io, nonce: u8) {
        use seam_link_protocol::session::{hello_key, Role};
        use seam_link_protocol::{Message, Sender, NO_SESSION};
        let hello = seam_link_protocol::Hello {
            nonce: [nonce; 16],
            echo: NO_SESSION,
            ..node.uplink().hello()
        };
        let mut buf = [0u8; MAX_DATAGRAM];
        let n = Sender::new(hello_key(&Key::new([7; 32]), Role::Policy), 1, 0)
            .encode(&Message::Hello(hello), &mut buf)
            .unwrap();
        io.link.rx.push_back(buf[..n].to_vec());
    }

    #[test]
    fn a_hello_on_the_link_is_answered_on_it() {
        let (mut node, mut io) = node();
        queue_policy_hello(&node, &mut io, 0x33);
        node.poll(Instant::from_millis(1), &mut io);
        assert_eq!(
            io.link.tx.len(),
            1,
            "the controller's Hello, and nothing else"
        );
        assert_eq!(io.link.tx[0][2], 1);
        assert_eq!(node.uplink().counters().hellos, 1);
    }

    #[test]
    fn servo_leaves_the_link_to_serve_link() {
        let (mut node, mut io) = node();
        queue_policy_hello(&node, &mut io, 0x44);
        let out = node.servo(Instant::from_millis(1), &mut io);
        assert_eq!(out.datagrams_in, 0);
        assert!(out.frames_out > 0, "the period's frames still go out");
        assert_eq!(io.link.rx.len(), 1, "the Hello waits for serve_link");
        assert_eq!(node.uplink().counters().hellos, 0);
        assert_eq!(node.serve_link(Instant::from_millis(2), &mut io), 1);
        assert_eq!(node.uplink().counters().hellos, 1);
        assert_eq!(io.link.tx.len(), 1, "the controller's Hello");
    }

    #[test]
    fn the_estop_input_latches_a_fault() {
        let (mut node, mut io) = node();
        node.poll(Instant::from_millis(1), &mut io);
        io.estop.asserted = true;
        let out = node.poll(Instant::from_millis(5), &mut io);
        assert_eq!(out.state, SafetyState::Fault(FaultReason::EStop));
        // Released, it stays latched until reset.
        io.estop.asserted = false;
        let out = node.poll(Instant::from_millis(9), &mut io);
        assert_eq!(out.state, SafetyState::Fault(FaultReason::EStop));
        assert!(node.reset_faults(Instant::from_millis(10), false));
    }

    #[test]
    fn received_frames_and_datagrams_are_taken_and_counted() {
        let (mut node, mut io) = node();
        let f = CanFrame::new_standard(0x701, &[0x7F]).unwrap();
        io.buses[0].rx.push_back(f);
        io.buses[1].rx.push_back(f);
        io.buses[1]
            .rx
            .push_back(CanFrame::new_standard(0x7F0, &[0]).unwrap());
        io.link.rx.push_back(vec![0xA5; 40]);
        io.link.rx.push_back(vec![]);
        let out = node.poll(Instant::from_millis(1), &mut io);
        assert_eq!((out.frames_in, out.datagrams_in), (3, 2));
        let can = node.controller().can_counters();
        assert_eq!((can.rx, can.unrouted), (2, 1));
        let dropped: u64 = node.uplink().link_counters().dropped.iter().sum();
        assert_eq!(dropped, 2);
        // Nothing from upstream was authenticated: no reply.
        assert!(io.link.tx.is_empty());
    }

    #[test]
    fn a_full_transmit_queue_is_counted() {
        let (mut node, mut io) = node();
        io.buses[1].full = true;
        let out = node.poll(Instant::from_millis(1), &mut io);
        let queued = (io.buses[0].tx.len() + io.buses[2].tx.len()) as u32;
        assert_eq!(io.counters.tx_full, out.frames_out - queued);
        assert!(io.counters.tx_full > 0);
    }

    #[test]
    fn a_datagram_flood_is_cut_at_the_cap() {
        let (mut node, mut io) = node();
        for _ in 0..MAX_DATAGRAMS_PER_POLL + 10 {
            io.link.rx.push_back(vec![1, 2, 3]);
        }
        let out = node.poll(Instant::from_millis(1), &mut io);
        assert_eq!(out.datagrams_in as usize, MAX_DATAGRAMS_PER_POLL);
        assert_eq!(io.link.rx.len(), 10);
    }
}
