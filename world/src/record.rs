//! Recording a node's session to MCAP, and replaying it bit for bit.
//!
//! The [`Node`] meets the world only through its [`NodeIo`], so a session is the sequence of
//! its calls: each [`Node::poll`] (or [`Node::serve_link`]) at its time, and inside it every
//! I/O call in order with its result — the CAN frames and datagrams received (with their
//! receive times), the end of each queue, the e-stop input, the frames and datagrams sent.
//! With the configuration, the method, the link key's source and the entropy the node drew
//! at start, that tape determines everything the node does: [`replay`] feeds its inputs to a
//! new node in virtual time and compares every output with the recorded one, and names the
//! first difference.
//!
//! A recording is an MCAP file ([`write_mcap`]): the tape on `/seam/io` (one postcard
//! message per node call), the session's description in the metadata record `seam`, and
//! channels for people, JSON with a JSON schema so that Foxglove plots them as they are:
//! `/can/rx`, `/can/tx`, `/link/rx`, `/link/tx` (raw bytes as hex, with bus, id, kind),
//! `/seam/chunk` (every datagram that completed a chunk, accepted or refused, with why) and
//! `/seam/tick` (per servo period: the supervisor state, the reference and the command per
//! DoF, the chunk counters). `docs/design.md` ("Recording and replay") lists the channels.

use std::collections::BTreeMap;
use std::fmt;
use std::io::{Seek, Write};
use std::path::Path;

use seam_controller::config::RobotConfig;
use seam_controller::node::{Call, Node, NodeIo};
use seam_controller::schedule::Method;
use seam_controller::uplink::{Dropped, Event, To, UplinkConfig};
use seam_controller::Controller;
use seam_hal::embedded_can::{ExtendedId, Frame as _, Id, StandardId};
use seam_hal::{CanFrame, CryptoRng, Instant, RngCore};
use seam_link_protocol::header::Header;
use seam_link_protocol::Key;
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::config_file::RobotFile;

/// The tape's channel.
pub const IO_TOPIC: &str = "/seam/io";
/// The name of the metadata record that describes the session.
pub const METADATA: &str = "seam";
/// Version of the tape's encoding; [`replay`] refuses others.
pub const TAPE_VERSION: u32 = 1;

/// One I/O call of the node and its result, in the order the node made it.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Io {
    /// A CAN frame received on `bus` at `t_us`.
    RxFrame {
        /// Bus index.
        bus: u8,
        /// Receive time, µs.
        t_us: u64,
        /// The frame.
        frame: WireFrame,
    },
    /// Every bus was empty.
    RxFramesEnd,
    /// A datagram received at `t_us`.
    RxDatagram {
        /// Receive time, µs.
        t_us: u64,
        /// Its bytes.
        data: Vec<u8>,
    },
    /// No datagram waited.
    RxDatagramsEnd,
    /// The e-stop input was read.
    Estop(bool),
    /// A CAN frame sent on `bus`.
    TxFrame {
        /// Bus index.
        bus: u8,
        /// The frame.
        frame: WireFrame,
    },
    /// A datagram sent upstream, made at `t_us`.
    TxDatagram {
        /// Time it was made, µs.
        t_us: u64,
        /// To the source of the datagram being handled (`true`) or to the peer.
        to_source: bool,
        /// Its bytes.
        data: Vec<u8>,
    },
    /// The datagram received at `t_us` opened a session.
    SessionOpened {
        /// Its receive time, µs.
        t_us: u64,
    },
    /// What an operator's call answered.
    Answer(bool),
}

impl Io {
    /// `true` for what the node emits (compared on replay), `false` for what it reads.
    #[must_use]
    pub const fn is_output(&self) -> bool {
        matches!(
            self,
            Io::TxFrame { .. } | Io::TxDatagram { .. } | Io::SessionOpened { .. } | Io::Answer(_)
        )
    }

    fn name(&self) -> &'static str {
        match self {
            Io::RxFrame { .. } => "CAN frame received",
            Io::RxFramesEnd => "end of received CAN frames",
            Io::RxDatagram { .. } => "datagram received",
            Io::RxDatagramsEnd => "end of received datagrams",
            Io::Estop(_) => "e-stop read",
            Io::TxFrame { .. } => "CAN frame sent",
            Io::TxDatagram { .. } => "datagram sent",
            Io::SessionOpened { .. } => "session opened",
            Io::Answer(_) => "an operator's call answered",
        }
    }
}

/// A CAN frame as the tape stores it: the raw identifier with bit 31 set for an extended
/// one, bit 30 for a remote frame, and the data.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct WireFrame {
    /// Identifier and flags.
    pub id: u32,
    /// Data (empty for a remote frame; its length then in `dlc`).
    pub data: Vec<u8>,
    /// Data length code.
    pub dlc: u8,
}

const EXTENDED: u32 = 1 << 31;
const REMOTE: u32 = 1 << 30;

impl WireFrame {
    /// The tape's form of `f`.
    #[must_use]
    pub fn of(f: &CanFrame) -> WireFrame {
        let (raw, ext) = match f.id() {
            Id::Standard(s) => (u32::from(s.as_raw()), 0),
            Id::Extended(e) => (e.as_raw(), EXTENDED),
        };
        let rtr = if f.is_remote_frame() { REMOTE } else { 0 };
        WireFrame {
            id: raw | ext | rtr,
            data: f.data().to_vec(),
            dlc: u8::try_from(f.dlc()).unwrap_or(u8::MAX),
        }
    }

    /// The frame, if the record describes one.
    #[must_use]
    pub fn frame(&self) -> Option<CanFrame> {
        let raw = self.id & !(EXTENDED | REMOTE);
        let id: Id = if self.id & EXTENDED != 0 {
            ExtendedId::new(raw)?.into()
        } else {
            StandardId::new(u16::try_from(raw).ok()?)?.into()
        };
        if self.id & REMOTE != 0 {
            CanFrame::new_remote(id, usize::from(self.dlc))
        } else {
            CanFrame::new(id, &self.data)
        }
    }
}

/// Which of the node's calls a [`Step`] is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum StepKind {
    /// [`Node::poll`]: one servo period.
    Poll,
    /// [`Node::serve_link`]: the link served between two periods.
    ServeLink,
    /// The operator's [`Node::request_stop`] (its answer in [`Io::Answer`]).
    RequestStop,
    /// The operator's [`Node::resume`].
    Resume,
    /// The operator's [`Node::reset_faults`], with the e-stop input as it was read.
    ResetFaults {
        /// The e-stop input.
        estop: bool,
    },
    /// The operator's [`Node::disable_drives`].
    DisableDrives,
}

/// One call of the node and its I/O.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Step {
    /// Which call.
    pub kind: StepKind,
    /// Its `now`, µs.
    pub now_us: u64,
    /// Its I/O, in order.
    pub io: Vec<Io>,
}

/// What a replay needs besides the tape.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Description {
    /// [`TAPE_VERSION`].
    pub version: u32,
    /// The robot, as its TOML configuration file.
    pub config_toml: String,
    /// The method's name.
    pub method: String,
    /// The node's start time, µs.
    pub start_us: u64,
    /// Where the link key comes from: `sim:SEED` (derived from the run's seed), or `file`
    /// (the key file of a real session, which a replay must be given).
    pub key: String,
    /// The bytes the node drew from its entropy source at start (the first request id, the
    /// nonce generator's seed), in order.
    pub entropy: Vec<u8>,
    /// What made the recording (`seam sim`, `seam run`).
    pub source: String,
    /// Records the recorder could not keep (0 in virtual time).
    pub dropped: u64,
}

/// A recorded session: its description, the tape and the channels for people.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Session {
    /// The description; `None` until the node is made.
    pub description: Option<Description>,
    /// The tape.
    pub steps: Vec<Step>,
    /// Decoded messages: (channel, log time in ns, JSON).
    pub decoded: Vec<(Channel, u64, serde_json::Value)>,
}

/// The channels for people.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Channel {
    /// CAN frames received.
    CanRx,
    /// CAN frames sent.
    CanTx,
    /// Datagrams received.
    LinkRx,
    /// Datagrams sent.
    LinkTx,
    /// Datagrams that completed a chunk.
    Chunk,
    /// One per servo period.
    Tick,
}

impl Channel {
    /// Every channel.
    pub const ALL: [Channel; 6] = [
        Channel::CanRx,
        Channel::CanTx,
        Channel::LinkRx,
        Channel::LinkTx,
        Channel::Chunk,
        Channel::Tick,
    ];

    /// Its topic.
    #[must_use]
    pub const fn topic(self) -> &'static str {
        match self {
            Channel::CanRx => "/can/rx",
            Channel::CanTx => "/can/tx",
            Channel::LinkRx => "/link/rx",
            Channel::LinkTx => "/link/tx",
            Channel::Chunk => "/seam/chunk",
            Channel::Tick => "/seam/tick",
        }
    }

    fn schema(self) -> serde_json::Value {
        let num = json!({"type": "number"});
        let int = json!({"type": "integer"});
        let text = json!({"type": "string"});
        let nums = json!({"type": "array", "items": {"type": "number"}});
        let props = match self {
            Channel::CanRx | Channel::CanTx => json!({
                "t_us": int, "bus": int, "id": int, "extended": {"type": "boolean"},
                "dlc": int, "data": text
            }),
            Channel::LinkRx | Channel::LinkTx => json!({
                "t_us": int, "len": int, "kind": text, "data": text
            }),
            Channel::Chunk => json!({"t_us": int, "result": text, "accepted": {"type": "boolean"}}),
            Channel::Tick => json!({
                "t_us": int, "state": text, "reference": nums, "command": nums,
                "chunks_received": int, "chunks_executed": int, "chunks_stale": int,
                "chunks_rejected": int, "underruns": int, "d_est": num
            }),
        };
        json!({"type": "object", "title": self.topic(), "properties": props})
    }
}

impl Session {
    /// Adds the decoded form of `step`'s I/O (CAN and link channels).
    fn decode_io(&mut self, step: &Step) {
        for io in &step.io {
            let (channel, t_us, value) = match io {
                Io::RxFrame { bus, t_us, frame } => {
                    (Channel::CanRx, *t_us, can_json(*t_us, *bus, frame))
                }
                Io::TxFrame { bus, frame } => (
                    Channel::CanTx,
                    step.now_us,
                    can_json(step.now_us, *bus, frame),
                ),
                Io::RxDatagram { t_us, data } => (Channel::LinkRx, *t_us, link_json(*t_us, data)),
                Io::TxDatagram { t_us, data, .. } => {
                    (Channel::LinkTx, *t_us, link_json(*t_us, data))
                }
                _ => continue,
            };
            self.decoded
                .push((channel, t_us.saturating_mul(1_000), value));
        }
    }

    /// Records one servo period's state after the poll at `now`.
    pub fn tick(&mut self, now: Instant, ctl: &Controller) {
        let t_us = now.as_micros();
        let c = ctl.scheduler().counters();
        let value = json!({
            "t_us": t_us,
            "state": format!("{:?}", ctl.state()),
            "reference": ctl.reference(),
            "command": ctl.command(),
            "chunks_received": c.received,
            "chunks_executed": c.executed,
            "chunks_stale": c.stale,
            "chunks_rejected": c.rejected,
            "underruns": ctl.supervisor().counters().underruns,
            "d_est": ctl.scheduler().delay().d_est(),
        });
        self.decoded
            .push((Channel::Tick, t_us.saturating_mul(1_000), value));
    }

    /// Records an operator's call `kind` at `now` and what it answered.
    pub fn operator(&mut self, kind: StepKind, now: Instant, answer: bool) {
        self.steps.push(Step {
            kind,
            now_us: now.as_micros(),
            io: vec![Io::Answer(answer)],
        });
    }

    /// Messages on `channel`.
    #[must_use]
    pub fn count(&self, channel: Channel) -> usize {
        self.decoded
            .iter()
            .filter(|(c, _, _)| *c == channel)
            .count()
    }
}

fn can_json(t_us: u64, bus: u8, f: &WireFrame) -> serde_json::Value {
    json!({
        "t_us": t_us,
        "bus": bus,
        "id": f.id & !(EXTENDED | REMOTE),
        "extended": f.id & EXTENDED != 0,
        "dlc": f.dlc,
        "data": hex(&f.data),
    })
}

fn link_json(t_us: u64, data: &[u8]) -> serde_json::Value {
    let kind =
        Header::parse(data).map_or_else(|_| "unparsable".to_owned(), |h| format!("{:?}", h.kind));
    json!({"t_us": t_us, "len": data.len(), "kind": kind, "data": hex(data)})
}

fn hex(b: &[u8]) -> String {
    use fmt::Write as _;
    let mut s = String::with_capacity(2 * b.len());
    for x in b {
        let _ = write!(s, "{x:02x}");
    }
    s
}

/// An entropy source that keeps what it hands out, so that a replay can hand out the same.
#[derive(Debug)]
pub struct Taped<R> {
    inner: R,
    /// Every byte handed out, in order.
    pub bytes: Vec<u8>,
}

impl<R> Taped<R> {
    /// Wraps `inner`.
    pub const fn new(inner: R) -> Self {
        Taped {
            inner,
            bytes: Vec::new(),
        }
    }
}

impl<R: RngCore> RngCore for Taped<R> {
    fn next_u32(&mut self) -> u32 {
        let x = self.inner.next_u32();
        self.bytes.extend_from_slice(&x.to_le_bytes());
        x
    }
    fn next_u64(&mut self) -> u64 {
        let x = self.inner.next_u64();
        self.bytes.extend_from_slice(&x.to_le_bytes());
        x
    }
    fn fill_bytes(&mut self, dest: &mut [u8]) {
        self.inner.fill_bytes(dest);
        self.bytes.extend_from_slice(dest);
    }
    fn try_fill_bytes(&mut self, dest: &mut [u8]) -> Result<(), rand::Error> {
        self.fill_bytes(dest);
        Ok(())
    }
}

impl<R: CryptoRng> CryptoRng for Taped<R> {}

/// The recorded entropy, handed out again (zeros once it runs out, which a replay reports
/// as a difference in what follows).
#[derive(Debug)]
struct Played<'a> {
    bytes: &'a [u8],
}

impl Played<'_> {
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let mut out = [0u8; N];
        self.fill_bytes(&mut out);
        out
    }
}

impl RngCore for Played<'_> {
    fn next_u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take())
    }
    fn next_u64(&mut self) -> u64 {
        u64::from_le_bytes(self.take())
    }
    fn fill_bytes(&mut self, dest: &mut [u8]) {
        let n = dest.len().min(self.bytes.len());
        let (head, rest) = self.bytes.split_at(n);
        dest[..n].copy_from_slice(head);
        dest[n..].fill(0);
        self.bytes = rest;
    }
    fn try_fill_bytes(&mut self, dest: &mut [u8]) -> Result<(), rand::Error> {
        self.fill_bytes(dest);
        Ok(())
    }
}

impl CryptoRng for Played<'_> {}

/// A [`NodeIo`] that passes every call to `inner` and writes it, with its result, to `step`.
pub struct Recording<'a, I> {
    inner: &'a mut I,
    step: Step,
    /// Chunk outcomes of this step: (receive time, result).
    chunks: Vec<(u64, serde_json::Value)>,
}

impl<'a, I: NodeIo> Recording<'a, I> {
    /// Records the call `kind` at `now` made on `inner`.
    pub fn new(inner: &'a mut I, kind: StepKind, now: Instant) -> Self {
        Recording {
            inner,
            step: Step {
                kind,
                now_us: now.as_micros(),
                io: Vec::new(),
            },
            chunks: Vec::new(),
        }
    }

    /// Ends the step and adds it, decoded, to `session`.
    pub fn finish(self, session: &mut Session) {
        session.decode_io(&self.step);
        for (t_us, v) in self.chunks {
            session
                .decoded
                .push((Channel::Chunk, t_us.saturating_mul(1_000), v));
        }
        session.steps.push(self.step);
    }
}

impl<I: NodeIo> NodeIo for Recording<'_, I> {
    fn receive_frame(&mut self, now: Instant) -> Option<(u8, Instant, CanFrame)> {
        let r = self.inner.receive_frame(now);
        self.step.io.push(match &r {
            Some((bus, t, f)) => Io::RxFrame {
                bus: *bus,
                t_us: t.as_micros(),
                frame: WireFrame::of(f),
            },
            None => Io::RxFramesEnd,
        });
        r
    }

    fn transmit_frame(&mut self, now: Instant, bus: u8, frame: &CanFrame) {
        self.step.io.push(Io::TxFrame {
            bus,
            frame: WireFrame::of(frame),
        });
        self.inner.transmit_frame(now, bus, frame);
    }

    fn receive_datagram(&mut self, now: Instant, buf: &mut [u8]) -> Option<(Instant, usize)> {
        let r = self.inner.receive_datagram(now, buf);
        self.step.io.push(match r {
            Some((t, n)) => Io::RxDatagram {
                t_us: t.as_micros(),
                data: buf.get(..n).unwrap_or(buf).to_vec(),
            },
            None => Io::RxDatagramsEnd,
        });
        r
    }

    fn send_datagram(&mut self, t: Instant, to: To, datagram: &[u8]) {
        self.step.io.push(Io::TxDatagram {
            t_us: t.as_micros(),
            to_source: matches!(to, To::Source),
            data: datagram.to_vec(),
        });
        self.inner.send_datagram(t, to, datagram);
    }

    fn estop(&mut self, now: Instant) -> bool {
        let e = self.inner.estop(now);
        self.step.io.push(Io::Estop(e));
        e
    }

    fn before_datagram(&mut self, ctl: &Controller) {
        self.inner.before_datagram(ctl);
    }

    fn session_opened(&mut self, t: Instant) {
        self.step.io.push(Io::SessionOpened {
            t_us: t.as_micros(),
        });
        self.inner.session_opened(t);
    }

    fn after_datagram(
        &mut self,
        ctl: &Controller,
        t: Instant,
        datagram: &[u8],
        result: &Result<Event, Dropped>,
    ) {
        let chunk = match result {
            Ok(Event::Chunk(a)) => Some(json!({
                "t_us": t.as_micros(), "accepted": true, "result": format!("{a:?}")
            })),
            Err(d) if d.kind == Some(seam_link_protocol::header::Kind::Chunk) => Some(json!({
                "t_us": t.as_micros(), "accepted": false, "result": format!("{d:?}")
            })),
            _ => None,
        };
        if let Some(v) = chunk {
            self.chunks.push((t.as_micros(), v));
        }
        self.inner.after_datagram(ctl, t, datagram, result);
    }

    fn enter(&mut self, call: Call) {
        self.inner.enter(call);
    }

    fn leave(&mut self, call: Call) {
        self.inner.leave(call);
    }
}

/// Where a replay first differs from its recording.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Difference {
    /// Index of the node call on the tape.
    pub step: usize,
    /// Its time, µs.
    pub now_us: u64,
    /// Index of the I/O call within it.
    pub io: usize,
    /// What differs.
    pub what: String,
}

impl fmt::Display for Difference {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "node call {} (t = {:.6} s), I/O call {}: {}",
            self.step,
            self.now_us as f64 * 1e-6,
            self.io,
            self.what
        )
    }
}

/// A [`NodeIo`] that plays one recorded step back and compares what the node emits.
struct Playback<'a> {
    io: &'a [Io],
    at: usize,
    differs: Option<(usize, String)>,
}

impl Playback<'_> {
    fn next(&mut self) -> Option<&Io> {
        let r = self.io.get(self.at);
        self.at += 1;
        r
    }

    fn differ(&mut self, what: String) {
        if self.differs.is_none() {
            self.differs = Some((self.at.saturating_sub(1), what));
        }
    }

    /// Compares an output with the tape.
    fn expect(&mut self, got: Io) {
        match self.next().cloned() {
            Some(want) if want == got => {}
            Some(want) => {
                let what = describe(&want, &got);
                self.differ(what);
            }
            None => self.differ(format!(
                "{} beyond the end of the recorded call",
                got.name()
            )),
        }
    }
}

/// What differs between a recorded output and the replayed one.
fn describe(want: &Io, got: &Io) -> String {
    let bytes = |w: &[u8], g: &[u8]| -> String {
        if w.len() != g.len() {
            return format!("length {} recorded, {} replayed", w.len(), g.len());
        }
        let i = w.iter().zip(g).position(|(a, b)| a != b).unwrap_or(0);
        format!("byte {i}: {:#04x} recorded, {:#04x} replayed", w[i], g[i])
    };
    match (want, got) {
        (Io::TxFrame { bus: wb, frame: wf }, Io::TxFrame { bus: gb, frame: gf }) => {
            if wb != gb {
                format!("CAN frame sent on bus {gb}, recorded on bus {wb}")
            } else if wf.id != gf.id {
                format!("CAN id {:#x} sent, {:#x} recorded", gf.id, wf.id)
            } else {
                format!("CAN frame {:#x} data {}", wf.id, bytes(&wf.data, &gf.data))
            }
        }
        (
            Io::TxDatagram {
                t_us: wt,
                to_source: ws,
                data: wd,
            },
            Io::TxDatagram {
                t_us: gt,
                to_source: gs,
                data: gd,
            },
        ) => {
            if wt != gt || ws != gs {
                format!("datagram made at {gt} µs (to source: {gs}), recorded at {wt} µs ({ws})")
            } else {
                format!("datagram {}", bytes(wd, gd))
            }
        }
        _ => format!("{} where the recording has {}", got.name(), want.name()),
    }
}

impl NodeIo for Playback<'_> {
    fn receive_frame(&mut self, _now: Instant) -> Option<(u8, Instant, CanFrame)> {
        match self.next().cloned() {
            Some(Io::RxFrame { bus, t_us, frame }) => match frame.frame() {
                Some(f) => Some((bus, Instant::from_micros(t_us), f)),
                None => {
                    self.differ(format!("recorded CAN frame {:#x} is not a frame", frame.id));
                    None
                }
            },
            Some(Io::RxFramesEnd) => None,
            other => {
                let what = format!(
                    "the node reads a CAN frame where the recording has {}",
                    other.map_or("the end of the call", |o| o.name())
                );
                self.differ(what);
                None
            }
        }
    }

    fn transmit_frame(&mut self, _now: Instant, bus: u8, frame: &CanFrame) {
        self.expect(Io::TxFrame {
            bus,
            frame: WireFrame::of(frame),
        });
    }

    fn receive_datagram(&mut self, _now: Instant, buf: &mut [u8]) -> Option<(Instant, usize)> {
        match self.next().cloned() {
            Some(Io::RxDatagram { t_us, data }) => {
                let n = data.len().min(buf.len());
                buf[..n].copy_from_slice(&data[..n]);
                Some((Instant::from_micros(t_us), n))
            }
            Some(Io::RxDatagramsEnd) => None,
            other => {
                let what = format!(
                    "the node reads a datagram where the recording has {}",
                    other.map_or("the end of the call", |o| o.name())
                );
                self.differ(what);
                None
            }
        }
    }

    fn send_datagram(&mut self, t: Instant, to: To, datagram: &[u8]) {
        self.expect(Io::TxDatagram {
            t_us: t.as_micros(),
            to_source: matches!(to, To::Source),
            data: datagram.to_vec(),
        });
    }

    fn estop(&mut self, _now: Instant) -> bool {
        match self.next().cloned() {
            Some(Io::Estop(e)) => e,
            other => {
                let what = format!(
                    "the node reads the e-stop where the recording has {}",
                    other.map_or("the end of the call", |o| o.name())
                );
                self.differ(what);
                false
            }
        }
    }

    fn session_opened(&mut self, t: Instant) {
        self.expect(Io::SessionOpened {
            t_us: t.as_micros(),
        });
    }
}

/// What a replay found.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ReplayReport {
    /// Node calls replayed.
    pub steps: usize,
    /// Outputs compared.
    pub outputs: u64,
    /// The first difference, if any.
    pub difference: Option<Difference>,
}

/// Replays `session`: a node made as the recorded one was, fed the recorded inputs at the
/// recorded times; every output is compared with the recording. `key` is the link key of
/// a session recorded with a key file (ignored for a simulated one, whose key follows from
/// its seed).
///
/// # Errors
/// A session that cannot be replayed (no description, another tape version, a
/// configuration or method that does not parse, a key that is missing).
pub fn replay(session: &Session, key: Option<Key>) -> Result<ReplayReport, String> {
    let d = session
        .description
        .as_ref()
        .ok_or("the recording has no seam metadata")?;
    if d.version != TAPE_VERSION {
        return Err(format!(
            "tape version {} (this seam replays version {TAPE_VERSION})",
            d.version
        ));
    }
    let config = RobotFile::parse(&d.config_toml)
        .and_then(|f| f.to_config())
        .map_err(|e| format!("recorded configuration: {e}"))?;
    let method = Method::from_name(&d.method).ok_or(format!("recorded method {:?}", d.method))?;
    let key = match (d.key.strip_prefix("sim:"), key) {
        (Some(seed), _) => crate::linked::sim_key(
            seed.parse()
                .map_err(|_| format!("recorded key source {:?}", d.key))?,
        ),
        (None, Some(k)) => k,
        (None, None) => return Err("the session used a key file: give it with --key".into()),
    };
    let mut entropy = Played { bytes: &d.entropy };
    let mut node = Node::new(
        config,
        method,
        key,
        UplinkConfig::default(),
        Instant::from_micros(d.start_us),
        &mut entropy,
    )
    .map_err(|e| format!("node: {e}"))?;
    let mut outputs = 0u64;
    for (i, step) in session.steps.iter().enumerate() {
        let mut io = Playback {
            io: &step.io,
            at: 0,
            differs: None,
        };
        let now = Instant::from_micros(step.now_us);
        let answer = match step.kind {
            StepKind::Poll => {
                let _ = node.poll(now, &mut io);
                None
            }
            StepKind::ServeLink => {
                let _ = node.serve_link(now, &mut io);
                None
            }
            StepKind::RequestStop => Some(node.request_stop(now)),
            StepKind::Resume => Some(node.resume(now)),
            StepKind::ResetFaults { estop } => Some(node.reset_faults(now, estop)),
            StepKind::DisableDrives => Some(node.disable_drives()),
        };
        if let Some(a) = answer {
            io.expect(Io::Answer(a));
        }
        if io.differs.is_none() && io.at < step.io.len() {
            let rest = &step.io[io.at];
            io.differs = Some((
                io.at,
                format!("the node stopped before the recorded {}", rest.name()),
            ));
        }
        outputs += step.io[..io.at.min(step.io.len())]
            .iter()
            .filter(|x| x.is_output())
            .count() as u64;
        if let Some((at, what)) = io.differs {
            return Ok(ReplayReport {
                steps: i + 1,
                outputs,
                difference: Some(Difference {
                    step: i,
                    now_us: step.now_us,
                    io: at,
                    what,
                }),
            });
        }
    }
    Ok(ReplayReport {
        steps: session.steps.len(),
        outputs,
        difference: None,
    })
}

/// Describes a simulated session about to be recorded.
#[must_use]
pub fn describe_sim(
    config: &RobotConfig,
    method: Method,
    start: Instant,
    seed: u64,
) -> Description {
    Description {
        version: TAPE_VERSION,
        config_toml: toml::to_string(&RobotFile::from_config(config)).unwrap_or_default(),
        method: method.as_str().to_owned(),
        start_us: start.as_micros(),
        key: format!("sim:{seed}"),
        entropy: Vec::new(),
        source: "seam sim".to_owned(),
        dropped: 0,
    }
}

/// Writes `session` as MCAP to `out`.
///
/// # Errors
/// The writer's error, as text.
pub fn write_mcap<W: Write + Seek>(session: &Session, out: W) -> Result<(), String> {
    let e = |e: mcap::McapError| e.to_string();
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Lz4))
        .create(out)
        .map_err(e)?;
    let d = session
        .description
        .as_ref()
        .ok_or("nothing recorded: the node was never made")?;
    let mut meta = BTreeMap::new();
    meta.insert(
        "description".to_owned(),
        serde_json::to_string(d).map_err(|e| e.to_string())?,
    );
    w.write_metadata(&mcap::records::Metadata {
        name: METADATA.to_owned(),
        metadata: meta,
    })
    .map_err(e)?;
    let none = BTreeMap::new();
    let tape = w.add_channel(0, IO_TOPIC, "postcard", &none).map_err(e)?;
    let mut ids = BTreeMap::new();
    for c in Channel::ALL {
        let schema = serde_json::to_vec(&c.schema()).map_err(|e| e.to_string())?;
        let s = w.add_schema(c.topic(), "jsonschema", &schema).map_err(e)?;
        ids.insert(c, w.add_channel(s, c.topic(), "json", &none).map_err(e)?);
    }
    // Messages in time order; the tape's order is its own.
    let mut all: Vec<(u64, u16, Vec<u8>)> = Vec::new();
    for s in &session.steps {
        let bytes = postcard::to_stdvec(s).map_err(|e| e.to_string())?;
        all.push((s.now_us.saturating_mul(1_000), tape, bytes));
    }
    for (c, t, v) in &session.decoded {
        let bytes = serde_json::to_vec(v).map_err(|e| e.to_string())?;
        all.push((*t, ids[c], bytes));
    }
    all.sort_by_key(|(t, _, _)| *t);
    let mut sequence = BTreeMap::<u16, u32>::new();
    for (t, channel_id, data) in &all {
        let seq = sequence.entry(*channel_id).or_insert(0);
        *seq += 1;
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: *channel_id,
                sequence: *seq,
                log_time: *t,
                publish_time: *t,
            },
            data,
        )
        .map_err(e)?;
    }
    w.finish().map_err(e)?;
    Ok(())
}

/// Writes `session` to the file `path`.
///
/// # Errors
/// What failed, with the path.
pub fn write_file(session: &Session, path: &Path) -> Result<(), String> {
    let f = std::fs::File::create(path).map_err(|e| format!("{}: {e}", path.display()))?;
    write_mcap(session, std::io::BufWriter::new(f)).map_err(|e| format!("{}: {e}", path.display()))
}

/// Reads the description and the tape of an MCAP recording (the channels for people are
/// not read back).
///
/// # Errors
/// What is wrong with the file.
pub fn read_mcap(bytes: &[u8]) -> Result<Session, String> {
    let mut session = Session::default();
    let summary = mcap::Summary::read(bytes)
        .map_err(|e| e.to_string())?
        .ok_or("the recording has no summary section")?;
    for index in &summary.metadata_indexes {
        if index.name == METADATA {
            let m = mcap::read::metadata(bytes, index).map_err(|e| e.to_string())?;
            let d = m
                .metadata
                .get("description")
                .ok_or("seam metadata without a description")?;
            session.description =
                Some(serde_json::from_str(d).map_err(|e| format!("seam metadata: {e}"))?);
        }
    }
    for m in mcap::MessageStream::new(bytes).map_err(|e| e.to_string())? {
        let m = m.map_err(|e| e.to_string())?;
        if m.channel.topic == IO_TOPIC {
            let step: Step = postcard::from_bytes(&m.data)
                .map_err(|e| format!("tape message {}: {e}", m.sequence))?;
            session.steps.push(step);
        }
    }
    Ok(session)
}

/// Reads the recording in the file `path`.
///
/// # Errors
/// What failed, with the path.
pub fn read_file(path: &Path) -> Result<Session, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    read_mcap(&bytes).map_err(|e| format!("{}: {e}", path.display()))
}
