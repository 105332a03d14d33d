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
/// The largest uncompressed MCAP chunk [`read_mcap`] accepts (the writer's are 768 KiB).
pub const MAX_CHUNK_BYTES: u64 = 64 << 20;
/// Version of the tape's encoding; [`replay`] refuses others.
pub const TAPE_VERSION: u32 = 1;

/// One I/O call of the node and its result, in the order the node made it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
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
    /// A note for people, not compared on replay: the controller after a servo period.
    Tick(TickNote),
    /// A note for people, not compared on replay: a datagram that completed a chunk.
    Chunk(ChunkNote),
}

/// The controller after a servo period, for `/seam/tick`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TickNote {
    /// The supervisor's state.
    pub state: String,
    /// The reference per DoF.
    pub reference: Vec<f64>,
    /// The command per DoF (what went to CAN).
    pub command: Vec<f64>,
    /// Chunks received, executed, stale and rejected so far.
    pub chunks: [u32; 4],
    /// Underruns so far.
    pub underruns: u32,
    /// The delay estimate, frames.
    pub d_est: u32,
}

/// A datagram that completed a chunk, for `/seam/chunk`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ChunkNote {
    /// Its receive time, µs.
    pub t_us: u64,
    /// Executed.
    pub accepted: bool,
    /// `executed`, or why it was refused.
    pub detail: String,
    /// The switch frame k, if executed.
    pub k: Option<f64>,
}

impl Io {
    /// `true` for the notes for people, which a replay passes over.
    #[must_use]
    pub const fn is_note(&self) -> bool {
        matches!(self, Io::Tick(_) | Io::Chunk(_))
    }

    /// `true` for what the node emits (compared on replay), `false` for what it reads.
    #[must_use]
    pub const fn is_output(&self) -> bool {
        matches!(
            self,
            Io::TxFrame { .. } | Io::TxDatagram { .. } | Io::SessionOpened { .. } | Io::Answer(_)
        )
    }

    /// The entry by reference.
    #[must_use]
    pub fn as_ref(&self) -> IoRef<'_> {
        fn frame(f: &WireFrame) -> FrameRef<'_> {
            FrameRef {
                id: f.id,
                data: &f.data,
                dlc: f.dlc,
            }
        }
        match self {
            Io::RxFrame {
                bus,
                t_us,
                frame: f,
            } => IoRef::RxFrame {
                bus: *bus,
                t_us: *t_us,
                frame: frame(f),
            },
            Io::RxFramesEnd => IoRef::RxFramesEnd,
            Io::RxDatagram { t_us, data } => IoRef::RxDatagram { t_us: *t_us, data },
            Io::RxDatagramsEnd => IoRef::RxDatagramsEnd,
            Io::Estop(e) => IoRef::Estop(*e),
            Io::TxFrame { bus, frame: f } => IoRef::TxFrame {
                bus: *bus,
                frame: frame(f),
            },
            Io::TxDatagram {
                t_us,
                to_source,
                data,
            } => IoRef::TxDatagram {
                t_us: *t_us,
                to_source: *to_source,
                data,
            },
            Io::SessionOpened { t_us } => IoRef::SessionOpened { t_us: *t_us },
            Io::Answer(a) => IoRef::Answer(*a),
            Io::Tick(t) => IoRef::Tick {
                state: &t.state,
                reference: &t.reference,
                command: &t.command,
                chunks: t.chunks,
                underruns: t.underruns,
                d_est: t.d_est,
            },
            Io::Chunk(c) => IoRef::Chunk {
                t_us: c.t_us,
                accepted: c.accepted,
                detail: &c.detail,
                k: c.k,
            },
        }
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
            Io::Tick(_) => "tick note",
            Io::Chunk(_) => "chunk note",
        }
    }
}

/// A CAN frame as the tape stores it: the raw identifier with bit 31 set for an extended
/// one, bit 30 for a remote frame, bit 29 for a CAN FD frame (which is never remote: with
/// bit 29, bit 30 is the bit-rate switch), and the data.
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
const FD: u32 = 1 << 29;
/// With [`FD`]: the frame was sent with bit-rate switch.
const BRS: u32 = REMOTE;

impl WireFrame {
    /// The tape's form of `f`.
    #[must_use]
    pub fn of(f: &CanFrame) -> WireFrame {
        FrameRef::of(f).owned()
    }

    /// The frame, if the record describes one.
    #[must_use]
    pub fn frame(&self) -> Option<CanFrame> {
        let raw = self.id & !(EXTENDED | REMOTE | FD);
        let id: Id = if self.id & EXTENDED != 0 {
            ExtendedId::new(raw)?.into()
        } else {
            StandardId::new(u16::try_from(raw).ok()?)?.into()
        };
        if self.id & FD != 0 {
            CanFrame::new_fd(id, &self.data, self.id & BRS != 0)
        } else if self.id & REMOTE != 0 {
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
    /// [`Node::set_servo_overruns`]: the real-time loop's count of late periods, which the
    /// Status messages carry.
    ServoOverruns {
        /// The count.
        count: u32,
    },
}

/// One call of the node and its I/O.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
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
    /// Node calls the recorder could not keep (always 0 in virtual time); a tape with
    /// gaps cannot be replayed.
    pub dropped: u64,
}

impl Description {
    /// A session of `config` running `method` from `start`, keyed by `key` (`sim:SEED` or
    /// `file`), made by `source`; the entropy is filled in once the node is made.
    #[must_use]
    pub fn new(
        config: &RobotConfig,
        method: Method,
        start: Instant,
        key: String,
        source: &str,
    ) -> Self {
        Description {
            version: TAPE_VERSION,
            config_toml: toml::to_string(&RobotFile::from_config(config)).unwrap_or_default(),
            method: method.as_str().to_owned(),
            start_us: start.as_micros(),
            key,
            entropy: Vec::new(),
            source: source.to_owned(),
            dropped: 0,
        }
    }
}

/// A recorded session in memory: its description and the tape.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Session {
    /// The description; `None` until the node is made.
    pub description: Option<Description>,
    /// The tape.
    pub steps: Vec<Step>,
}

impl Session {
    /// Records an operator's call `kind` at `now` and what it answered.
    pub fn operator(&mut self, kind: StepKind, now: Instant, answer: bool) {
        let mut step = Step::new(kind, now);
        step.push(IoRef::Answer(answer));
        self.steps.push(step);
    }

    /// Messages `channel` would carry.
    #[must_use]
    pub fn count(&self, channel: Channel) -> usize {
        self.steps
            .iter()
            .map(|s| {
                s.io.iter()
                    .filter(|io| Channel::of(io) == Some(channel))
                    .count()
            })
            .sum()
    }
}

/// Writes the controller's state as a [`TickNote`] into `sink`.
pub fn tick_note(ctl: &Controller, sink: &mut impl Sink) {
    let c = ctl.scheduler().counters();
    sink.push(IoRef::Tick {
        state: ctl.state().as_str(),
        reference: ctl.reference(),
        command: ctl.command(),
        chunks: [c.received, c.executed, c.stale, c.rejected],
        underruns: ctl.supervisor().counters().underruns,
        d_est: u32::try_from(ctl.scheduler().delay().d_est()).unwrap_or(u32::MAX),
    });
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

    /// The channel a tape entry shows on, if any.
    #[must_use]
    pub const fn of(io: &Io) -> Option<Channel> {
        match io {
            Io::RxFrame { .. } => Some(Channel::CanRx),
            Io::TxFrame { .. } => Some(Channel::CanTx),
            Io::RxDatagram { .. } => Some(Channel::LinkRx),
            Io::TxDatagram { .. } => Some(Channel::LinkTx),
            Io::Chunk(_) => Some(Channel::Chunk),
            Io::Tick(_) => Some(Channel::Tick),
            _ => None,
        }
    }

    fn schema(self) -> serde_json::Value {
        let int = json!({"type": "integer"});
        let text = json!({"type": "string"});
        let nums = json!({"type": "array", "items": {"type": "number"}});
        let props = match self {
            Channel::CanRx | Channel::CanTx => json!({
                "t_us": int, "bus": int, "id": int, "extended": {"type": "boolean"},
                "fd": {"type": "boolean"}, "brs": {"type": "boolean"}, "dlc": int, "data": text
            }),
            Channel::LinkRx | Channel::LinkTx => json!({
                "t_us": int, "len": int, "kind": text, "data": text
            }),
            Channel::Chunk => json!({
                "t_us": int, "accepted": {"type": "boolean"}, "detail": text,
                "k": {"type": ["number", "null"]}
            }),
            Channel::Tick => json!({
                "t_us": int, "state": text, "reference": nums, "command": nums,
                "chunks_received": int, "chunks_executed": int, "chunks_stale": int,
                "chunks_rejected": int, "underruns": int, "d_est": int
            }),
        };
        json!({"type": "object", "title": self.topic(), "properties": props})
    }

    /// The JSON message for `io` of a step at `now_us`: (log time µs, value).
    fn decode(io: &Io, now_us: u64) -> Option<(Channel, u64, serde_json::Value)> {
        let can = |t_us: u64, bus: u8, f: &WireFrame| {
            json!({
                "t_us": t_us, "bus": bus, "id": f.id & !(EXTENDED | REMOTE | FD),
                "extended": f.id & EXTENDED != 0, "fd": f.id & FD != 0,
                "brs": f.id & FD != 0 && f.id & BRS != 0, "dlc": f.dlc, "data": hex(&f.data),
            })
        };
        let link = |t_us: u64, data: &[u8]| {
            let kind = Header::parse(data)
                .map_or_else(|_| "unparsable".to_owned(), |h| format!("{:?}", h.kind));
            json!({"t_us": t_us, "len": data.len(), "kind": kind, "data": hex(data)})
        };
        Some(match io {
            Io::RxFrame { bus, t_us, frame } => (Channel::CanRx, *t_us, can(*t_us, *bus, frame)),
            Io::TxFrame { bus, frame } => (Channel::CanTx, now_us, can(now_us, *bus, frame)),
            Io::RxDatagram { t_us, data } => (Channel::LinkRx, *t_us, link(*t_us, data)),
            Io::TxDatagram { t_us, data, .. } => (Channel::LinkTx, *t_us, link(*t_us, data)),
            Io::Chunk(c) => (
                Channel::Chunk,
                c.t_us,
                json!({"t_us": c.t_us, "accepted": c.accepted, "detail": c.detail, "k": c.k}),
            ),
            Io::Tick(t) => (
                Channel::Tick,
                now_us,
                json!({
                    "t_us": now_us, "state": t.state, "reference": t.reference,
                    "command": t.command, "chunks_received": t.chunks[0],
                    "chunks_executed": t.chunks[1], "chunks_stale": t.chunks[2],
                    "chunks_rejected": t.chunks[3], "underruns": t.underruns, "d_est": t.d_est,
                }),
            ),
            _ => return None,
        })
    }
}

fn hex(b: &[u8]) -> String {
    use fmt::Write as _;
    let mut s = String::with_capacity(2 * b.len());
    for x in b {
        let _ = write!(s, "{x:02x}");
    }
    s
}

/// A tape entry by reference: what a [`Sink`] takes, so that a recorder need not copy.
/// Its postcard encoding is that of the [`Io`] it stands for.
#[derive(Clone, Copy, Debug, Serialize)]
#[allow(missing_docs)] // the fields of `Io`, borrowed
pub enum IoRef<'a> {
    RxFrame {
        bus: u8,
        t_us: u64,
        frame: FrameRef<'a>,
    },
    RxFramesEnd,
    RxDatagram {
        t_us: u64,
        data: &'a [u8],
    },
    RxDatagramsEnd,
    Estop(bool),
    TxFrame {
        bus: u8,
        frame: FrameRef<'a>,
    },
    TxDatagram {
        t_us: u64,
        to_source: bool,
        data: &'a [u8],
    },
    SessionOpened {
        t_us: u64,
    },
    Answer(bool),
    Tick {
        state: &'a str,
        reference: &'a [f64],
        command: &'a [f64],
        chunks: [u32; 4],
        underruns: u32,
        d_est: u32,
    },
    Chunk {
        t_us: u64,
        accepted: bool,
        detail: &'a str,
        k: Option<f64>,
    },
}

/// A [`WireFrame`] by reference.
#[derive(Clone, Copy, Debug, Serialize)]
#[allow(missing_docs)] // the fields of `WireFrame`, borrowed
pub struct FrameRef<'a> {
    pub id: u32,
    pub data: &'a [u8],
    pub dlc: u8,
}

impl<'a> FrameRef<'a> {
    fn of(f: &'a CanFrame) -> Self {
        let (raw, ext) = match f.id() {
            Id::Standard(s) => (u32::from(s.as_raw()), 0),
            Id::Extended(e) => (e.as_raw(), EXTENDED),
        };
        let flags = match (f.is_fd(), f.bit_rate_switch(), f.is_remote_frame()) {
            (true, true, _) => FD | BRS,
            (true, false, _) => FD,
            (false, _, true) => REMOTE,
            (false, _, false) => 0,
        };
        FrameRef {
            id: raw | ext | flags,
            data: f.data(),
            dlc: u8::try_from(f.dlc()).unwrap_or(u8::MAX),
        }
    }

    fn owned(self) -> WireFrame {
        WireFrame {
            id: self.id,
            data: self.data.to_vec(),
            dlc: self.dlc,
        }
    }
}

impl From<IoRef<'_>> for Io {
    fn from(r: IoRef<'_>) -> Io {
        match r {
            IoRef::RxFrame { bus, t_us, frame } => Io::RxFrame {
                bus,
                t_us,
                frame: frame.owned(),
            },
            IoRef::RxFramesEnd => Io::RxFramesEnd,
            IoRef::RxDatagram { t_us, data } => Io::RxDatagram {
                t_us,
                data: data.to_vec(),
            },
            IoRef::RxDatagramsEnd => Io::RxDatagramsEnd,
            IoRef::Estop(e) => Io::Estop(e),
            IoRef::TxFrame { bus, frame } => Io::TxFrame {
                bus,
                frame: frame.owned(),
            },
            IoRef::TxDatagram {
                t_us,
                to_source,
                data,
            } => Io::TxDatagram {
                t_us,
                to_source,
                data: data.to_vec(),
            },
            IoRef::SessionOpened { t_us } => Io::SessionOpened { t_us },
            IoRef::Answer(a) => Io::Answer(a),
            IoRef::Tick {
                state,
                reference,
                command,
                chunks,
                underruns,
                d_est,
            } => Io::Tick(TickNote {
                state: state.to_owned(),
                reference: reference.to_vec(),
                command: command.to_vec(),
                chunks,
                underruns,
                d_est,
            }),
            IoRef::Chunk {
                t_us,
                accepted,
                detail,
                k,
            } => Io::Chunk(ChunkNote {
                t_us,
                accepted,
                detail: detail.to_owned(),
                k,
            }),
        }
    }
}

/// Where a [`Recording`] writes the tape entries of one node call.
pub trait Sink {
    /// Adds one entry.
    fn push(&mut self, io: IoRef<'_>);
}

impl Step {
    /// An empty step: the call `kind` at `now`.
    #[must_use]
    pub fn new(kind: StepKind, now: Instant) -> Step {
        Step {
            kind,
            now_us: now.as_micros(),
            io: Vec::new(),
        }
    }

    /// Its encoding on the tape: the call and its time, then each entry, postcard.
    ///
    /// # Errors
    /// postcard's, as text.
    pub fn encode(&self) -> Result<Vec<u8>, String> {
        let e = |e: postcard::Error| e.to_string();
        let mut out = postcard::to_stdvec(&(self.kind, self.now_us)).map_err(e)?;
        for io in &self.io {
            out.extend_from_slice(&postcard::to_stdvec(io).map_err(e)?);
        }
        Ok(out)
    }

    /// The step a tape message holds.
    ///
    /// # Errors
    /// What does not decode.
    pub fn decode(bytes: &[u8]) -> Result<Step, String> {
        let ((kind, now_us), mut rest) =
            postcard::take_from_bytes::<(StepKind, u64)>(bytes).map_err(|e| e.to_string())?;
        let mut io = Vec::new();
        while !rest.is_empty() {
            let (x, r) = postcard::take_from_bytes::<Io>(rest)
                .map_err(|e| format!("entry {}: {e}", io.len()))?;
            io.push(x);
            rest = r;
        }
        Ok(Step { kind, now_us, io })
    }
}

impl Sink for Step {
    fn push(&mut self, io: IoRef<'_>) {
        self.io.push(io.into());
    }
}

/// A step encoded in place into a buffer of fixed size, for a recorder that may not
/// allocate: the control path of the daemon.
#[derive(Debug)]
pub struct StepBuf {
    bytes: Box<[u8]>,
    len: usize,
    overflow: bool,
}

impl StepBuf {
    /// A buffer of `size` bytes.
    #[must_use]
    pub fn new(size: usize) -> Self {
        StepBuf {
            bytes: vec![0; size].into_boxed_slice(),
            len: 0,
            overflow: false,
        }
    }

    /// Starts the call `kind` at `now`.
    pub fn begin(&mut self, kind: StepKind, now: Instant) {
        self.len = 0;
        self.overflow = false;
        self.put(&(kind, now.as_micros()));
    }

    fn put(&mut self, value: &impl Serialize) {
        if self.overflow {
            return;
        }
        match self
            .bytes
            .get_mut(self.len..)
            .map(|rest| postcard::to_slice(value, rest).map(|used| used.len()))
        {
            Some(Ok(n)) => self.len += n,
            _ => self.overflow = true,
        }
    }

    /// The encoded step, unless it did not fit.
    #[must_use]
    pub fn bytes(&self) -> Option<&[u8]> {
        (!self.overflow)
            .then(|| self.bytes.get(..self.len))
            .flatten()
    }
}

impl Sink for StepBuf {
    fn push(&mut self, io: IoRef<'_>) {
        self.put(&io);
    }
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
        let (taken, left) = dest.split_at_mut(n);
        taken.copy_from_slice(head);
        left.fill(0);
        self.bytes = rest;
    }
    fn try_fill_bytes(&mut self, dest: &mut [u8]) -> Result<(), rand::Error> {
        self.fill_bytes(dest);
        Ok(())
    }
}

impl CryptoRng for Played<'_> {}

/// A [`NodeIo`] that passes every call to `inner` and writes it, with its result, to a
/// [`Sink`].
pub struct Recording<'a, I, S> {
    inner: &'a mut I,
    sink: &'a mut S,
}

impl<'a, I: NodeIo, S: Sink> Recording<'a, I, S> {
    /// Records the calls made on `inner` into `sink`.
    pub fn new(inner: &'a mut I, sink: &'a mut S) -> Self {
        Recording { inner, sink }
    }
}

impl<I: NodeIo, S: Sink> NodeIo for Recording<'_, I, S> {
    fn receive_frame(&mut self, now: Instant) -> Option<(u8, Instant, CanFrame)> {
        let r = self.inner.receive_frame(now);
        self.sink.push(match &r {
            Some((bus, t, f)) => IoRef::RxFrame {
                bus: *bus,
                t_us: t.as_micros(),
                frame: FrameRef::of(f),
            },
            None => IoRef::RxFramesEnd,
        });
        r
    }

    fn transmit_frame(&mut self, now: Instant, bus: u8, frame: &CanFrame) {
        self.sink.push(IoRef::TxFrame {
            bus,
            frame: FrameRef::of(frame),
        });
        self.inner.transmit_frame(now, bus, frame);
    }

    fn receive_datagram(&mut self, now: Instant, buf: &mut [u8]) -> Option<(Instant, usize)> {
        let r = self.inner.receive_datagram(now, buf);
        self.sink.push(match r {
            Some((t, n)) => IoRef::RxDatagram {
                t_us: t.as_micros(),
                data: buf.get(..n).unwrap_or(buf),
            },
            None => IoRef::RxDatagramsEnd,
        });
        r
    }

    fn send_datagram(&mut self, t: Instant, to: To, datagram: &[u8]) {
        self.sink.push(IoRef::TxDatagram {
            t_us: t.as_micros(),
            to_source: matches!(to, To::Source),
            data: datagram,
        });
        self.inner.send_datagram(t, to, datagram);
    }

    fn estop(&mut self, now: Instant) -> bool {
        let e = self.inner.estop(now);
        self.sink.push(IoRef::Estop(e));
        e
    }

    fn before_datagram(&mut self, ctl: &Controller) {
        self.inner.before_datagram(ctl);
    }

    fn session_opened(&mut self, t: Instant) {
        self.sink.push(IoRef::SessionOpened {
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
        let t_us = t.as_micros();
        match result {
            Ok(Event::Chunk(a)) => self.sink.push(IoRef::Chunk {
                t_us,
                accepted: true,
                detail: "executed",
                k: Some(a.k),
            }),
            Err(d) if d.kind == Some(seam_link_protocol::header::Kind::Chunk) => {
                self.sink.push(IoRef::Chunk {
                    t_us,
                    accepted: false,
                    detail: d.reason.as_str(),
                    k: None,
                });
            }
            _ => {}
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
    /// The next entry that is not a note.
    fn next(&mut self) -> Option<&Io> {
        while self.io.get(self.at).is_some_and(Io::is_note) {
            self.at += 1;
        }
        let r = self.io.get(self.at);
        self.at += 1;
        r
    }

    fn differ(&mut self, what: String) {
        if self.differs.is_none() {
            self.differs = Some((self.at.saturating_sub(1), what));
        }
    }

    /// Notes that the node reads `read` where the tape has `found` (`None`: the call's end).
    fn unexpected(&mut self, read: &str, found: Option<&Io>) {
        let what = format!(
            "the node reads {read} where the recording has {}",
            found.map_or("the end of the call", |o| o.name())
        );
        self.differ(what);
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
        match w.iter().zip(g).enumerate().find(|(_, (a, b))| a != b) {
            Some((i, (a, b))) => format!("byte {i}: {a:#04x} recorded, {b:#04x} replayed"),
            None => String::from("the same bytes"),
        }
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
                self.unexpected("a CAN frame", other.as_ref());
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
                if let (Some(to), Some(from)) = (buf.get_mut(..n), data.get(..n)) {
                    to.copy_from_slice(from);
                }
                Some((Instant::from_micros(t_us), n))
            }
            Some(Io::RxDatagramsEnd) => None,
            other => {
                self.unexpected("a datagram", other.as_ref());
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
                self.unexpected("the e-stop", other.as_ref());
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
#[derive(Clone, Debug, PartialEq)]
pub struct ReplayReport {
    /// Node calls replayed.
    pub steps: usize,
    /// Outputs compared.
    pub outputs: u64,
    /// The first difference, if any.
    pub difference: Option<Difference>,
}

impl fmt::Display for ReplayReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.difference {
            None => write!(
                f,
                "identical ({} node calls, {} frames and datagrams compared)",
                self.steps, self.outputs
            ),
            Some(d) => write!(f, "differs at {d}"),
        }
    }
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
    if d.dropped > 0 {
        return Err(format!(
            "the recorder dropped {} node calls: the tape has gaps and cannot be replayed",
            d.dropped
        ));
    }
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
            StepKind::ServoOverruns { count } => {
                node.set_servo_overruns(count);
                None
            }
        };
        if let Some(a) = answer {
            io.expect(Io::Answer(a));
        }
        let left = step.io.get(io.at..).unwrap_or_default();
        if let (None, Some(rest)) = (&io.differs, left.iter().find(|x| !x.is_note())) {
            io.differs = Some((
                io.at,
                format!("the node stopped before the recorded {}", rest.name()),
            ));
        }
        outputs += step.io.iter().take(io.at).filter(|x| x.is_output()).count() as u64;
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

/// Writes a recording as MCAP, one node call at a time: the tape on [`IO_TOPIC`], the
/// channels for people decoded from it, the description last.
pub struct McapWriter<W: Write + Seek> {
    w: mcap::Writer<W>,
    tape: u16,
    channels: BTreeMap<Channel, u16>,
    sequence: u32,
}

fn mcap_err(e: mcap::McapError) -> String {
    e.to_string()
}

impl<W: Write + Seek> McapWriter<W> {
    /// Starts a recording on `out` (LZ4-compressed chunks).
    ///
    /// # Errors
    /// The writer's, as text.
    pub fn new(out: W) -> Result<Self, String> {
        let mut w = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Lz4))
            .create(out)
            .map_err(mcap_err)?;
        let none = BTreeMap::new();
        let tape = w
            .add_channel(0, IO_TOPIC, "postcard", &none)
            .map_err(mcap_err)?;
        let mut channels = BTreeMap::new();
        for c in Channel::ALL {
            let schema = serde_json::to_vec(&c.schema()).map_err(|e| e.to_string())?;
            let s = w
                .add_schema(c.topic(), "jsonschema", &schema)
                .map_err(mcap_err)?;
            channels.insert(
                c,
                w.add_channel(s, c.topic(), "json", &none)
                    .map_err(mcap_err)?,
            );
        }
        Ok(McapWriter {
            w,
            tape,
            channels,
            sequence: 0,
        })
    }

    fn message(&mut self, channel_id: u16, t_us: u64, data: &[u8]) -> Result<(), String> {
        self.sequence = self.sequence.wrapping_add(1);
        let t = t_us.saturating_mul(1_000);
        self.w
            .write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id,
                    sequence: self.sequence,
                    log_time: t,
                    publish_time: t,
                },
                data,
            )
            .map_err(mcap_err)
    }

    /// Writes one step: its tape message, then its entries on the channels for people.
    ///
    /// # Errors
    /// The writer's, as text.
    pub fn step(&mut self, step: &Step, encoded: &[u8]) -> Result<(), String> {
        self.message(self.tape, step.now_us, encoded)?;
        for io in &step.io {
            if let Some((c, t_us, v)) = Channel::decode(io, step.now_us) {
                let data = serde_json::to_vec(&v).map_err(|e| e.to_string())?;
                let channel = self.channels.get(&c).copied();
                let channel = channel.ok_or_else(|| format!("no MCAP channel for {c:?}"))?;
                self.message(channel, t_us, &data)?;
            }
        }
        Ok(())
    }

    /// Writes the description and closes the file.
    ///
    /// # Errors
    /// The writer's, as text.
    pub fn finish(mut self, d: &Description) -> Result<(), String> {
        let mut meta = BTreeMap::new();
        meta.insert(
            "description".to_owned(),
            serde_json::to_string(d).map_err(|e| e.to_string())?,
        );
        self.w
            .write_metadata(&mcap::records::Metadata {
                name: METADATA.to_owned(),
                metadata: meta,
            })
            .map_err(mcap_err)?;
        self.w.finish().map_err(mcap_err)?;
        Ok(())
    }
}

/// Writes `session` as MCAP to `out`.
///
/// # Errors
/// The writer's error, as text.
pub fn write_mcap<W: Write + Seek>(session: &Session, out: W) -> Result<(), String> {
    let d = session
        .description
        .as_ref()
        .ok_or("nothing recorded: the node was never made")?;
    let mut w = McapWriter::new(out)?;
    for s in &session.steps {
        w.step(s, &s.encode()?)?;
    }
    w.finish(d)
}

/// What a [`Recorder`] kept.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RecorderStats {
    /// Node calls written.
    pub steps: u64,
    /// Node calls dropped: no free buffer (the writer fell behind) or too large for one.
    pub dropped: u64,
}

enum ToWriter {
    Step(StepBuf),
    Finish(Box<Description>),
}

/// The recorder of a real-time session. The control path encodes each node call into one
/// of a fixed pool of [`StepBuf`]s and hands it to a writer thread, which decodes it,
/// writes the MCAP file and hands the buffer back: nothing is allocated on the control
/// path, and if the writer falls behind, node calls are dropped and counted, the loop is
/// never delayed.
pub struct Recorder {
    free: std::sync::mpsc::Receiver<StepBuf>,
    full: std::sync::mpsc::SyncSender<ToWriter>,
    current: Option<StepBuf>,
    dropped: u64,
    writer: std::thread::JoinHandle<Result<u64, String>>,
}

impl fmt::Debug for Recorder {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Recorder")
            .field("dropped", &self.dropped)
            .finish_non_exhaustive()
    }
}

impl Recorder {
    /// Buffers in the pool.
    pub const BUFFERS: usize = 256;
    /// Bytes per buffer: a servo period's frames, datagrams and notes with room to spare.
    pub const BUFFER_BYTES: usize = 64 * 1024;

    /// Creates the file `path` and starts the writer thread.
    ///
    /// # Errors
    /// What failed, with the path.
    pub fn create(path: &Path) -> Result<Recorder, String> {
        let file = std::fs::File::create(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let mut out = McapWriter::new(std::io::BufWriter::new(file))?;
        let (full, rx) = std::sync::mpsc::sync_channel::<ToWriter>(Self::BUFFERS + 1);
        let (back, free) = std::sync::mpsc::sync_channel::<StepBuf>(Self::BUFFERS);
        for _ in 0..Self::BUFFERS {
            back.send(StepBuf::new(Self::BUFFER_BYTES))
                .map_err(|_| "recorder pool".to_owned())?;
        }
        let writer = std::thread::Builder::new()
            .name("seam-record".into())
            .spawn(move || -> Result<u64, String> {
                let mut steps = 0u64;
                while let Ok(msg) = rx.recv() {
                    match msg {
                        ToWriter::Step(buf) => {
                            if let Some(bytes) = buf.bytes() {
                                out.step(&Step::decode(bytes)?, bytes)?;
                                steps += 1;
                            }
                            let _ = back.send(buf);
                        }
                        ToWriter::Finish(d) => {
                            out.finish(&d)?;
                            return Ok(steps);
                        }
                    }
                }
                Err("the recorder was dropped without finishing".into())
            })
            .map_err(|e| format!("recorder thread: {e}"))?;
        Ok(Recorder {
            free,
            full,
            current: None,
            dropped: 0,
            writer,
        })
    }

    /// Starts recording the call `kind` at `now`; `None` (counted as dropped) when every
    /// buffer is with the writer.
    pub fn begin(&mut self, kind: StepKind, now: Instant) -> Option<&mut StepBuf> {
        if self.current.is_none() {
            self.current = self.free.try_recv().ok();
        }
        match self.current.as_mut() {
            Some(b) => {
                b.begin(kind, now);
                Some(b)
            }
            None => {
                self.dropped += 1;
                None
            }
        }
    }

    /// Hands the call begun last to the writer.
    pub fn commit(&mut self) {
        let Some(buf) = self.current.take() else {
            return;
        };
        if buf.bytes().is_none() {
            self.dropped += 1;
        }
        if let Err(std::sync::mpsc::TrySendError::Full(ToWriter::Step(b))) =
            self.full.try_send(ToWriter::Step(buf))
        {
            self.dropped += 1;
            self.current = Some(b);
        }
    }

    /// Records an operator's call `kind` at `now` and what it answered.
    pub fn operator(&mut self, kind: StepKind, now: Instant, answer: bool) {
        if let Some(b) = self.begin(kind, now) {
            b.push(IoRef::Answer(answer));
        }
        self.commit();
    }

    /// Writes the description (with the count of dropped calls) and closes the file.
    ///
    /// # Errors
    /// The writer's, as text.
    pub fn finish(self, mut description: Description) -> Result<RecorderStats, String> {
        description.dropped = self.dropped;
        self.full
            .send(ToWriter::Finish(Box::new(description)))
            .map_err(|_| "the recorder's writer stopped".to_owned())?;
        let steps = self
            .writer
            .join()
            .map_err(|_| "the recorder's writer panicked".to_owned())??;
        Ok(RecorderStats {
            steps,
            dropped: self.dropped,
        })
    }
}

/// A chunk as it arrived in a recorded session.
#[derive(Clone, Debug, PartialEq)]
pub struct RecordedChunk {
    /// The request it answers.
    pub request_id: u32,
    /// Its observation time, µs.
    pub t_obs_us: u64,
    /// When its last fragment arrived, µs.
    pub arrival_us: u64,
    /// `h × dof` positions, frame-major.
    pub frames: Vec<f64>,
    /// Frames and DoF.
    pub h: usize,
    /// DoF per frame.
    pub dof: usize,
    /// Executed (otherwise refused: the note's reason).
    pub accepted: bool,
}

/// The chunks of a recorded session: the chunk datagrams received, reassembled and decoded
/// (the MAC is not checked again: only chunks the controller itself took as complete, which
/// it noted on the tape, are kept), in arrival order.
#[must_use]
pub fn chunks(session: &Session) -> Vec<RecordedChunk> {
    use seam_link_protocol::fragment::Reassembler;
    use seam_link_protocol::header::{Kind, HEADER_LEN};
    use seam_link_protocol::Message;
    let mut reassembly: Box<Reassembler<4>> = Box::default();
    let mut out = Vec::new();
    let mut pending: Option<RecordedChunk> = None;
    for io in session.steps.iter().flat_map(|s| &s.io) {
        match io {
            Io::RxDatagram { t_us, data } => {
                pending = None;
                let Ok(h) = Header::parse(data) else { continue };
                let Some(payload) = data.get(HEADER_LEN..HEADER_LEN + h.payload_len()) else {
                    continue;
                };
                let now = Instant::from_micros(*t_us);
                let Ok(Some((Kind::Chunk, body))) = reassembly.insert(now, &h, payload) else {
                    continue;
                };
                if let Ok(Message::Chunk(c)) = Message::decode_body(Kind::Chunk, body) {
                    pending = Some(RecordedChunk {
                        request_id: c.request_id,
                        t_obs_us: c.t_obs_us,
                        arrival_us: *t_us,
                        frames: c.frames.iter().map(|x| f64::from(*x)).collect(),
                        h: usize::from(c.h),
                        dof: usize::from(c.dof),
                        accepted: false,
                    });
                }
            }
            Io::Chunk(note) => {
                if let Some(mut c) = pending.take() {
                    c.accepted = note.accepted;
                    out.push(c);
                }
            }
            _ => {}
        }
    }
    out
}

/// The chunk pairs of a recorded session for the offline analysis: every two chunks that
/// arrived whole and well-formed whose observations lie s frames apart, to the nearest
/// frame (chunk n and n+1 of the request grid), under the session's method, with the
/// robot's groups as components.
///
/// # Errors
/// A session without a description, or whose configuration does not parse.
pub fn pairs(session: &Session) -> Result<Vec<seam_policy::analysis::ChunkPair>, String> {
    use seam_policy::analysis::{reference_layout, ChunkPair};
    use seam_policy::ModelConfig;
    let d = session
        .description
        .as_ref()
        .ok_or("the recording has no seam metadata")?;
    let config = RobotFile::parse(&d.config_toml)
        .and_then(|f| f.to_config())
        .map_err(|e| format!("recorded configuration: {e}"))?;
    let layout = reference_layout(&ModelConfig::for_robot(&config), config.s, config.d_est);
    // In real time a request's t_obs is the clock at its period's start: the grid, within
    // the loop's wake latency. Chunks pair when they are s frames apart to the nearest frame.
    let frame_us = config.frame_period_us().max(1);
    let frames_apart = |a: u64, b: u64| b.checked_sub(a).map(|d| (d + frame_us / 2) / frame_us);
    let mut all: Vec<RecordedChunk> = chunks(session)
        .into_iter()
        .filter(|c| {
            c.h == layout.h && c.dof == layout.dof && c.frames.iter().all(|x| x.is_finite())
        })
        .collect();
    all.sort_by_key(|c| (c.t_obs_us, c.request_id));
    all.dedup_by_key(|c| c.t_obs_us);
    Ok(all
        .iter()
        .zip(all.iter().skip(1))
        .filter(|(a, b)| frames_apart(a.t_obs_us, b.t_obs_us) == Some(config.s as u64))
        .map(|(a, b)| ChunkPair {
            method: d.method.clone(),
            layout: layout.clone(),
            a: a.frames.clone(),
            b: b.frames.clone(),
        })
        .collect())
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
    // A damaged chunk header can declare any uncompressed size, which the reader would
    // allocate before it finds the data short: refuse what no recorder writes first.
    for record in mcap::read::LinearReader::new(bytes).map_err(|e| e.to_string())? {
        if let mcap::records::Record::Chunk { header, data } = record.map_err(|e| e.to_string())? {
            check_chunk(&header, &data)?;
        }
    }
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
            let step =
                Step::decode(&m.data).map_err(|e| format!("tape message {}: {e}", m.sequence))?;
            session.steps.push(step);
        }
    }
    Ok(session)
}

/// Checks that a chunk's records fit in it before the MCAP reader sizes buffers by their
/// length fields: a damaged length would otherwise ask for any amount of memory.
fn check_chunk(header: &mcap::records::ChunkHeader, data: &[u8]) -> Result<(), String> {
    use std::io::Read as _;
    let size = header.uncompressed_size;
    if size > MAX_CHUNK_BYTES {
        return Err(format!(
            "a chunk declares {size} bytes uncompressed (at most {MAX_CHUNK_BYTES} are read)"
        ));
    }
    let plain = match header.compression.as_str() {
        "" => data.to_vec(),
        "lz4" => {
            let mut out = Vec::new();
            lz4::Decoder::new(std::io::Cursor::new(data))
                .and_then(|d| d.take(size + 1).read_to_end(&mut out))
                .map_err(|e| format!("a chunk does not decompress: {e}"))?;
            out
        }
        other => {
            return Err(format!(
                "chunk compression {other:?} (seam reads lz4 or none)"
            ))
        }
    };
    if plain.len() as u64 != size {
        return Err(format!(
            "a chunk holds {} bytes, its header says {size}",
            plain.len()
        ));
    }
    let mut rest = &plain[..];
    while !rest.is_empty() {
        let len = rest
            .get(1..9)
            .and_then(|b| <[u8; 8]>::try_from(b).ok())
            .map(u64::from_le_bytes)
            .ok_or("a record in a chunk is cut short")?;
        rest = usize::try_from(len)
            .ok()
            .and_then(|l| l.checked_add(9))
            .and_then(|end| rest.get(end..))
            .ok_or("a record in a chunk is longer than the chunk")?;
    }
    Ok(())
}

/// Reads the recording in the file `path`.
///
/// # Errors
/// What failed, with the path.
pub fn read_file(path: &Path) -> Result<Session, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    read_mcap(&bytes).map_err(|e| format!("{}: {e}", path.display()))
}
