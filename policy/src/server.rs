//! The policy side of the link: decodes inference requests, answers with chunks, keeps the
//! clock in sync.
//!
//! [`PolicyEndpoint`] is transport-agnostic: datagrams in through
//! [`PolicyEndpoint::on_datagram`], datagrams out through a `tx` callback, time passed in on
//! the policy host's own clock. It
//!
//! - opens a session ([`Initiator`]): sends its [`Hello`] with a fresh nonce until the
//!   controller's Hello answers it, then sends every message under the session's keys,
//!   and starts a new handshake when the controller has been silent for the session
//!   timeout (it restarted, or the link broke);
//! - sends a [`TimeSyncRequest`] every sync period in the session; the replies feed a
//!   [`ClockSync`] that maps the host's clock to the controller's (the controller is the
//!   time master);
//! - decodes and checks every datagram with a [`Receiver`] (MAC, replay window, shape,
//!   values), handing up [`InferenceRequest`]s, the controller's [`Status`] and [`Reject`]s;
//! - encodes [`Chunk`]s, fragmented as needed.
//!
//! [`serve_udp`] runs it over a UDP socket with a caller-supplied answer function: the loop
//! behind `seam serve`. [`chunk_request`] and [`wire_chunk`] convert between the wire
//! messages and the policy's [`ChunkRequest`] and [`crate::Chunk`].

use core::fmt;
use std::sync::atomic::{AtomicBool, Ordering};

use rand_chacha::rand_core::{RngCore, SeedableRng};
use rand_chacha::ChaCha20Rng;
use seam_hal::time::{Clock, SystemClock};
use seam_hal::udp::UdpLink;
use seam_hal::CryptoRng;
use seam_hal::{Duration, Instant};
use seam_link_protocol::header::Kind;
use seam_link_protocol::session::{hello_key, HandshakeError, Initiator, Role};
use seam_link_protocol::timesync::{ClockSync, Sample, SyncError};
use seam_link_protocol::{
    datagrams, Chunk, DecodeError, EncodeError, Hello, InferenceRequest, Key, LinkConfig,
    LinkCounters, Message, Receiver, Reject, Sender, Status, TimeSyncRequest, MAX_DATAGRAM,
    MAX_FRAGMENTS, MAX_PLAN, NO_SESSION,
};

use crate::chunk::{ChunkRequest, DenoiseMethod};

/// Clock-sync samples kept.
pub const SYNC_WINDOW: usize = 64;
/// Lowest-delay samples fitted.
pub const SYNC_BEST: usize = 8;
/// Time-sync requests remembered while their replies are outstanding.
const OUTSTANDING: usize = 16;

/// Settings of a [`PolicyEndpoint`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EndpointConfig {
    /// Sender id of the policy's datagrams (1 by convention; the controller uses 0).
    pub sender_id: u8,
    /// How often the Hello is repeated until the controller's Hello arrives.
    pub hello_period: Duration,
    /// A session the controller has been silent in for this long is closed and a new
    /// handshake begins (the controller sends Telemetry every 100 ms and Status every
    /// second).
    pub session_timeout: Duration,
    /// Period of the time-sync requests.
    pub sync_period: Duration,
}

impl Default for EndpointConfig {
    fn default() -> Self {
        EndpointConfig {
            sender_id: 1,
            hello_period: Duration::from_secs(1),
            session_timeout: Duration::from_secs(3),
            sync_period: Duration::from_millis(500),
        }
    }
}

/// What an accepted datagram was.
#[derive(Clone, Debug, PartialEq)]
pub enum PolicyEvent {
    /// An authenticated fragment of a message not yet complete.
    Fragment,
    /// The controller's Hello: the session is open.
    Hello(Hello),
    /// A request to answer with a chunk.
    Request(Box<InferenceRequest>),
    /// A time-sync reply, folded into the clock estimate.
    TimeSync(Sample),
    /// The controller's state and counters.
    Status(Status),
    /// The controller refused something this endpoint sent.
    Reject(Reject),
    /// An authenticated message the policy has no use for.
    Ignored(Kind),
}

/// Why a datagram was not used.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum EndpointError {
    /// The link refused it (see [`DecodeError`]).
    #[error("link: {0}")]
    Decode(DecodeError),
    /// A time-sync reply to no request this endpoint has outstanding.
    #[error("time-sync reply to no request")]
    UnsolicitedSync,
    /// A time-sync reply with inconsistent timestamps.
    #[error("time sync: {0}")]
    Sync(SyncError),
    /// The controller's Hello names another robot (DoF, H, s, periods) or version: the
    /// controller refused ours, or would.
    #[error(
        "the controller is another robot: protocol {}, dof {}, h {}, s {}, frame period {} us, servo period {} us",
        .0.protocol_version, .0.dof, .0.h, .0.s, .0.frame_period_us, .0.servo_period_us
    )]
    HelloMismatch(Hello),
    /// A controller Hello that opened no session (it answers another handshake, or the
    /// controller refused without saying why).
    #[error("handshake: {0}")]
    Handshake(HandshakeError),
}

impl From<DecodeError> for EndpointError {
    fn from(e: DecodeError) -> Self {
        EndpointError::Decode(e)
    }
}

/// Counters of a [`PolicyEndpoint`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EndpointCounters {
    /// Hellos sent.
    pub hellos_sent: u64,
    /// Sessions opened.
    pub sessions: u64,
    /// Sessions closed because the controller fell silent.
    pub sessions_lost: u64,
    /// Time-sync requests sent.
    pub syncs_sent: u64,
    /// Time-sync replies folded into the clock estimate.
    pub syncs_used: u64,
    /// Time-sync replies refused (unsolicited or inconsistent).
    pub syncs_refused: u64,
    /// Inference requests received.
    pub requests: u64,
    /// Chunks sent.
    pub chunks_sent: u64,
    /// Status messages received.
    pub statuses: u64,
    /// Reject messages received.
    pub rejects: u64,
    /// Messages that could not be encoded.
    pub send_errors: u64,
}

/// The policy end of the upstream link.
pub struct PolicyEndpoint {
    config: EndpointConfig,
    initiator: Initiator,
    hello_key: Key,
    rng: ChaCha20Rng,
    sender: Option<Sender>,
    last_heard: Option<Instant>,
    receiver: Receiver,
    hello: Hello,
    peer_hello: Option<Hello>,
    sync: ClockSync<SYNC_WINDOW>,
    outstanding: [Option<u64>; OUTSTANDING],
    next_outstanding: usize,
    next_hello: Option<Instant>,
    next_sync: Option<Instant>,
    last_status: Option<Status>,
    last_reject: Option<Reject>,
    buf: Vec<u8>,
    counters: EndpointCounters,
}

impl fmt::Debug for PolicyEndpoint {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("PolicyEndpoint")
            .field("hello", &self.hello)
            .field("peer_hello", &self.peer_hello)
            .field("counters", &self.counters)
            .finish_non_exhaustive()
    }
}

impl PolicyEndpoint {
    /// An endpoint on the link key `key` that checks the controller's messages against
    /// `link` and introduces itself with `hello` (its nonces are the handshake's). Its
    /// handshake nonces come from a generator seeded from `entropy` (`OsRng` on a host).
    #[must_use]
    pub fn new(
        key: Key,
        link: LinkConfig,
        hello: Hello,
        config: EndpointConfig,
        entropy: &mut (impl RngCore + CryptoRng),
    ) -> Self {
        let mut seed = [0u8; 32];
        entropy.fill_bytes(&mut seed);
        let mut rng = ChaCha20Rng::from_seed(seed);
        let nonce = fresh_nonce(&mut rng);
        PolicyEndpoint {
            config,
            hello_key: hello_key(&key, Role::Policy),
            receiver: Receiver::new(hello_key(&key, Role::Controller), link),
            initiator: Initiator::new(key, nonce),
            rng,
            sender: None,
            last_heard: None,
            hello,
            peer_hello: None,
            sync: ClockSync::new(SYNC_BEST),
            outstanding: [None; OUTSTANDING],
            next_outstanding: 0,
            next_hello: None,
            next_sync: None,
            last_status: None,
            last_reject: None,
            buf: vec![0; MAX_FRAGMENTS * MAX_DATAGRAM],
            counters: EndpointCounters::default(),
        }
    }

    /// The controller's Hello of the open session.
    #[must_use]
    pub fn peer_hello(&self) -> Option<Hello> {
        self.peer_hello
    }

    /// `true` while a session is open.
    #[must_use]
    pub fn has_session(&self) -> bool {
        self.sender.is_some()
    }

    /// The latest Status from the controller.
    #[must_use]
    pub fn last_status(&self) -> Option<Status> {
        self.last_status
    }

    /// The latest Reject from the controller.
    #[must_use]
    pub fn last_reject(&self) -> Option<Reject> {
        self.last_reject
    }

    /// Counters.
    #[must_use]
    pub fn counters(&self) -> &EndpointCounters {
        &self.counters
    }

    /// The link's counters (drops per reason).
    #[must_use]
    pub fn link_counters(&self) -> &LinkCounters {
        self.receiver.counters()
    }

    /// The clock estimate (controller − local).
    #[must_use]
    pub fn clock(&self) -> &ClockSync<SYNC_WINDOW> {
        &self.sync
    }

    /// The controller's clock, µs, at local time `local`, once synchronised.
    #[must_use]
    pub fn to_controller(&self, local: Instant) -> Option<u64> {
        self.sync.to_remote(local)
    }

    /// The local time at which the controller's clock reads `controller_us`.
    #[must_use]
    pub fn to_local(&self, controller_us: u64) -> Option<Instant> {
        self.sync.to_local(controller_us)
    }

    /// Sends what is due at local time `now`: the Hello (until a session is open), and
    /// in the session a time-sync request; closes a session the controller has been silent
    /// in for the session timeout. Call often (every few milliseconds).
    ///
    /// # Errors
    /// [`EncodeError`] if a message could not be encoded (the counter ran out).
    pub fn poll(&mut self, now: Instant, tx: &mut dyn FnMut(&[u8])) -> Result<(), EncodeError> {
        self.receiver.poll(now);
        let silent = self
            .last_heard
            .is_some_and(|t| now.signed_since(t) > self.config.session_timeout);
        if self.sender.is_some() && silent {
            self.sender = None;
            self.receiver.close();
            self.peer_hello = None;
            self.last_heard = None;
            self.initiator.restart(fresh_nonce(&mut self.rng));
            self.next_hello = None;
            self.counters.sessions_lost += 1;
        }
        if self.sender.is_none() {
            if self.next_hello.is_none_or(|t| now >= t) {
                let hello = Message::Hello(Hello {
                    nonce: self.initiator.nonce(),
                    echo: NO_SESSION,
                    ..self.hello
                });
                let mut sender = Sender::new(self.hello_key.clone(), self.config.sender_id, 0);
                self.emit(&mut sender, &hello, tx)?;
                self.counters.hellos_sent += 1;
                self.next_hello = Some(now + self.config.hello_period);
            }
            return Ok(());
        }
        if self.next_sync.is_none_or(|t| now >= t) {
            let t1 = now.as_micros();
            self.send(&Message::TimeSyncRequest(TimeSyncRequest { t1_us: t1 }), tx)?;
            self.counters.syncs_sent += 1;
            if let Some(slot) = self.outstanding.get_mut(self.next_outstanding) {
                *slot = Some(t1);
            }
            self.next_outstanding = (self.next_outstanding + 1) % OUTSTANDING;
            self.next_sync = Some(now + self.config.sync_period);
        }
        Ok(())
    }

    /// Sends a time-sync request at the next [`PolicyEndpoint::poll`].
    pub fn sync_now(&mut self) {
        self.next_sync = None;
    }

    /// Handles one datagram received at local time `now`.
    ///
    /// # Errors
    /// [`EndpointError`] for a refused datagram or an unusable time-sync reply.
    pub fn on_datagram(
        &mut self,
        now: Instant,
        datagram: &[u8],
    ) -> Result<PolicyEvent, EndpointError> {
        let Some(rx) = self.receiver.receive(now, datagram)? else {
            self.last_heard = Some(now);
            return Ok(PolicyEvent::Fragment);
        };
        if rx.header.kind != Kind::Hello {
            self.last_heard = Some(now);
        }
        Ok(match rx.message {
            Message::Hello(h) => {
                let mine = self.hello;
                let same = |x: &Hello| {
                    (
                        x.protocol_version,
                        x.dof,
                        x.h,
                        x.s,
                        x.frame_period_us,
                        x.servo_period_us,
                    )
                };
                if same(&h) != same(&mine) {
                    // Only an answer to this attempt says the controller is another robot;
                    // an old Hello of another configuration, replayed, says nothing.
                    if h.echo == self.initiator.nonce() {
                        return Err(EndpointError::HelloMismatch(h));
                    }
                    return Err(EndpointError::Handshake(HandshakeError::Unsolicited));
                }
                match self.initiator.on_hello(&h.echo, &h.nonce) {
                    Ok(Some(keys)) => {
                        self.receiver.open(keys.rx);
                        self.sender = Some(Sender::new(keys.tx, self.config.sender_id, 1));
                        self.last_heard = Some(now);
                        self.peer_hello = Some(h);
                        self.outstanding = [None; OUTSTANDING];
                        self.next_sync = None;
                        self.counters.sessions += 1;
                    }
                    Ok(None) => {}
                    Err(e) => return Err(EndpointError::Handshake(e)),
                }
                PolicyEvent::Hello(h)
            }
            Message::InferenceRequest(r) => {
                self.counters.requests += 1;
                PolicyEvent::Request(Box::new(r))
            }
            Message::TimeSyncReply(r) => {
                let Some(slot) = self.outstanding.iter_mut().find(|t| **t == Some(r.t1_us)) else {
                    self.counters.syncs_refused += 1;
                    return Err(EndpointError::UnsolicitedSync);
                };
                *slot = None;
                match self
                    .sync
                    .add_exchange(Instant::from_micros(r.t1_us), r.t2_us, r.t3_us, now)
                {
                    Ok(s) => {
                        self.counters.syncs_used += 1;
                        PolicyEvent::TimeSync(s)
                    }
                    Err(e) => {
                        self.counters.syncs_refused += 1;
                        return Err(EndpointError::Sync(e));
                    }
                }
            }
            Message::Status(s) => {
                self.counters.statuses += 1;
                self.last_status = Some(s);
                PolicyEvent::Status(s)
            }
            Message::Reject(r) => {
                self.counters.rejects += 1;
                self.last_reject = Some(r);
                PolicyEvent::Reject(r)
            }
            other => PolicyEvent::Ignored(other.kind()),
        })
    }

    /// Sends `chunk`, fragmented as needed; returns the number of datagrams.
    ///
    /// # Errors
    /// [`EncodeError`] if it could not be encoded.
    pub fn send_chunk(
        &mut self,
        chunk: Chunk,
        tx: &mut dyn FnMut(&[u8]),
    ) -> Result<usize, EncodeError> {
        let n = self.send(&Message::Chunk(chunk), tx)?;
        self.counters.chunks_sent += 1;
        Ok(n)
    }

    /// Sends any message; returns the number of datagrams.
    ///
    /// # Errors
    /// [`EncodeError`] if it could not be encoded.
    pub fn send(&mut self, msg: &Message, tx: &mut dyn FnMut(&[u8])) -> Result<usize, EncodeError> {
        let Some(mut sender) = self.sender.take() else {
            self.counters.send_errors += 1;
            return Err(EncodeError::NoSession);
        };
        let r = self.emit(&mut sender, msg, tx);
        self.sender = Some(sender);
        r
    }

    fn emit(
        &mut self,
        sender: &mut Sender,
        msg: &Message,
        tx: &mut dyn FnMut(&[u8]),
    ) -> Result<usize, EncodeError> {
        let used = match sender.encode(msg, &mut self.buf) {
            Ok(n) => n,
            Err(e) => {
                self.counters.send_errors += 1;
                return Err(e);
            }
        };
        let mut n = 0;
        for d in datagrams(self.buf.get(..used).unwrap_or(&[])) {
            tx(d);
            n += 1;
        }
        Ok(n)
    }
}

fn fresh_nonce(rng: &mut ChaCha20Rng) -> [u8; 16] {
    let mut n = NO_SESSION;
    while n == NO_SESSION {
        rng.fill_bytes(&mut n);
    }
    n
}

/// The policy's request for a wire request (`beta` for `infer`).
#[must_use]
pub fn chunk_request(r: &InferenceRequest, beta: f64) -> ChunkRequest {
    let wide = |v: &[f32]| v.iter().map(|x| f64::from(*x)).collect();
    ChunkRequest {
        request_id: r.request_id,
        t_obs_us: r.t_obs_us,
        state: wide(&r.state),
        d_est: usize::from(r.d_est),
        s: usize::from(r.s),
        h: usize::from(r.h),
        prefix: wide(&r.plan),
        weights: wide(&r.weights),
        method: DenoiseMethod::of(r.method, beta),
    }
}

/// Why a chunk cannot go on the wire.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum WireChunkError {
    /// DoF or H do not fit a byte, or the frames exceed the protocol's capacity.
    #[error("chunk larger than the protocol carries")]
    TooLarge,
    /// The frame count does not match H × DoF.
    #[error("frame count differs from H × DoF")]
    Shape,
}

/// The wire chunk answering `request_id` (positions rounded to f32).
///
/// # Errors
/// [`WireChunkError`] if the chunk does not fit the protocol.
pub fn wire_chunk(request_id: u32, c: &crate::Chunk) -> Result<Chunk, WireChunkError> {
    if c.h.checked_mul(c.dof) != Some(c.frames.len()) {
        return Err(WireChunkError::Shape);
    }
    if c.frames.len() > MAX_PLAN {
        return Err(WireChunkError::TooLarge);
    }
    Ok(Chunk {
        request_id,
        t_obs_us: c.t_obs_us,
        dof: u8::try_from(c.dof).map_err(|_| WireChunkError::TooLarge)?,
        h: u8::try_from(c.h).map_err(|_| WireChunkError::TooLarge)?,
        flags: if c.diverged { Chunk::DIVERGED } else { 0 },
        frames: c.frames.iter().map(|x| *x as f32).collect(),
    })
}

/// What a [`serve_udp`] run did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ServeReport {
    /// Requests received.
    pub requests: u64,
    /// Chunks sent.
    pub chunks: u64,
    /// Requests the answer function declined.
    pub unanswered: u64,
    /// Datagrams refused by the endpoint.
    pub refused: u64,
    /// Datagrams the socket could not send.
    pub send_failures: u64,
    /// Controller − local clock offset at the end, µs, once synchronised.
    pub offset_us: Option<i64>,
}

/// Options of [`serve_udp`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ServeOptions {
    /// Stop after this many chunks.
    pub max_chunks: Option<u64>,
    /// Sleep when nothing was received.
    pub idle_sleep: std::time::Duration,
}

impl Default for ServeOptions {
    fn default() -> Self {
        ServeOptions {
            max_chunks: None,
            idle_sleep: std::time::Duration::from_micros(500),
        }
    }
}

/// Runs `endpoint` over `link` (a UDP socket with the daemon as its peer) until `stop` is
/// set or `options.max_chunks` chunks were sent. Every request is passed to `answer`; the
/// chunk it returns is sent back. `log` sees every event and refusal.
///
/// # Errors
/// A socket error other than a full send buffer or an unreachable peer.
pub fn serve_udp(
    link: &mut UdpLink,
    endpoint: &mut PolicyEndpoint,
    clock: &SystemClock,
    answer: &mut dyn FnMut(&InferenceRequest) -> Option<Chunk>,
    stop: &AtomicBool,
    options: ServeOptions,
    log: &mut dyn FnMut(Instant, &Result<PolicyEvent, EndpointError>),
) -> Result<ServeReport, seam_hal::link::LinkError> {
    let mut report = ServeReport::default();
    // One byte more than the longest datagram: a datagram that fills it is oversized.
    let mut rx = vec![0u8; MAX_DATAGRAM + 1];
    let mut out: Vec<Vec<u8>> = Vec::new();
    while !stop.load(Ordering::Relaxed) {
        let now = clock.now();
        if endpoint.poll(now, &mut |d| out.push(d.to_vec())).is_err() {
            report.send_failures += 1;
        }
        let mut idle = true;
        while let Some(n) = link.try_receive(&mut rx)? {
            idle = false;
            let now = clock.now();
            let r = endpoint.on_datagram(now, rx.get(..n).unwrap_or(&[]));
            log(now, &r);
            match r {
                Ok(PolicyEvent::Request(req)) => {
                    report.requests += 1;
                    match answer(&req) {
                        Some(c) => {
                            if endpoint
                                .send_chunk(c, &mut |d| out.push(d.to_vec()))
                                .is_ok()
                            {
                                report.chunks += 1;
                            }
                        }
                        None => report.unanswered += 1,
                    }
                }
                Ok(_) => {}
                Err(_) => report.refused += 1,
            }
            for d in out.drain(..) {
                send_one(link, &d, &mut report)?;
            }
            if options.max_chunks.is_some_and(|m| report.chunks >= m) {
                report.offset_us = endpoint.clock().offset_at(clock.now());
                return Ok(report);
            }
        }
        for d in out.drain(..) {
            send_one(link, &d, &mut report)?;
        }
        if idle {
            std::thread::sleep(options.idle_sleep);
        }
    }
    report.offset_us = endpoint.clock().offset_at(clock.now());
    Ok(report)
}

/// Sends one datagram; a full buffer or an unreachable peer (the daemon not up yet) is
/// counted, not fatal.
fn send_one(
    link: &mut UdpLink,
    d: &[u8],
    report: &mut ServeReport,
) -> Result<(), seam_hal::link::LinkError> {
    use seam_hal::link::LinkError;
    match link.try_send(d) {
        Ok(true) => Ok(()),
        Ok(false) | Err(LinkError::Unreachable) => {
            report.send_failures += 1;
            Ok(())
        }
        Err(e) => Err(e),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_chacha::rand_core::SeedableRng;
    use seam_link_protocol::session::{Answer, Responder};
    use seam_link_protocol::{Method, TimeSyncReply, VERSION};

    const KEY: [u8; 32] = [0x42; 32];
    const DOF: u8 = 3;
    const H: u8 = 6;

    fn hello() -> Hello {
        Hello {
            protocol_version: VERSION,
            dof: DOF,
            h: H,
            s: 2,
            frame_period_us: 100_000,
            servo_period_us: 4_000,
            nonce: NO_SESSION,
            echo: NO_SESSION,
        }
    }

    fn endpoint() -> PolicyEndpoint {
        PolicyEndpoint::new(
            Key::new(KEY),
            LinkConfig::new(DOF, H).unwrap(),
            hello(),
            EndpointConfig::default(),
            &mut ChaCha20Rng::seed_from_u64(1),
        )
    }

    fn polled(ep: &mut PolicyEndpoint, ms: u64) -> Vec<Vec<u8>> {
        let mut out = Vec::new();
        ep.poll(Instant::from_millis(ms), &mut |d| out.push(d.to_vec()))
            .unwrap();
        out
    }

    /// The controller's end, built from the link crate alone (its handshake responder).
    struct Controller {
        responder: Responder,
        hello_tx: Key,
        tx: Option<Sender>,
        rx: Receiver,
        next_nonce: u8,
    }

    impl Controller {
        fn new() -> Self {
            let link = LinkConfig::new(DOF, H)
                .unwrap()
                .with_limits(&[-1.0; 3], &[1.0; 3], 0.0)
                .unwrap();
            Controller {
                responder: Responder::new(Key::new(KEY)),
                hello_tx: hello_key(&Key::new(KEY), Role::Controller),
                tx: None,
                rx: Receiver::new(hello_key(&Key::new(KEY), Role::Policy), link),
                next_nonce: 0x70,
            }
        }
        fn encode(&mut self, m: &Message) -> Vec<Vec<u8>> {
            let mut buf = vec![0u8; MAX_FRAGMENTS * MAX_DATAGRAM];
            let n = self.tx.as_mut().unwrap().encode(m, &mut buf).unwrap();
            datagrams(&buf[..n]).map(<[u8]>::to_vec).collect()
        }
        /// The controller's Hello with `nonce`, answering `echo`.
        fn hello(&self, nonce: [u8; 16], echo: [u8; 16]) -> Vec<u8> {
            let mut buf = vec![0u8; MAX_DATAGRAM];
            let m = Message::Hello(Hello {
                nonce,
                echo,
                ..hello()
            });
            let n = Sender::new(self.hello_tx.clone(), 0, 0)
                .encode(&m, &mut buf)
                .unwrap();
            buf[..n].to_vec()
        }
        /// Decodes `ds`: a policy Hello is answered with an offer (into `replies`), the
        /// first datagram under an offered key opens the session.
        fn receive(&mut self, ds: &[Vec<u8>], replies: &mut Vec<Vec<u8>>) -> Vec<Message> {
            let mut got = Vec::new();
            for d in ds {
                let r = self.rx.receive(Instant::ZERO, d);
                if let Some(slot) = self.rx.opened() {
                    let keys = self.responder.take_up(slot).unwrap();
                    self.tx = Some(Sender::new(keys.tx, 0, 1));
                }
                let Ok(Some(r)) = r else { continue };
                if let Message::Hello(h) = r.message {
                    let n = self.next_nonce;
                    let answer = self
                        .responder
                        .answer(Instant::ZERO, &h.nonce, &mut || [n; 16]);
                    let nonce = match answer {
                        Answer::New { slot, nonce, rx } => {
                            self.rx.offer(slot, rx);
                            self.next_nonce += 1;
                            Some(nonce)
                        }
                        Answer::Open(n) | Answer::Repeat(n) => Some(n),
                        Answer::Suppressed => None,
                    };
                    if let Some(nonce) = nonce {
                        replies.push(self.hello(nonce, h.nonce));
                    }
                }
                got.push(r.message);
            }
            got
        }
        fn decode(&mut self, ds: &[Vec<u8>]) -> Vec<Message> {
            self.receive(ds, &mut Vec::new())
        }
    }

    /// Runs the handshake at `ms`: Hello, the controller's answer, the first time-sync
    /// request in the session (which opens it at the controller).
    fn open(ep: &mut PolicyEndpoint, ctl: &mut Controller, ms: u64) {
        let mut replies = Vec::new();
        let sent = ctl.receive(&polled(ep, ms), &mut replies);
        assert!(matches!(sent[..], [Message::Hello(_)]), "{sent:?}");
        for d in &replies {
            assert!(matches!(
                ep.on_datagram(Instant::from_millis(ms), d),
                Ok(PolicyEvent::Hello(_))
            ));
        }
        assert!(ep.has_session());
        let sent = ctl.decode(&polled(ep, ms));
        assert!(
            matches!(sent[..], [Message::TimeSyncRequest(_)]),
            "{sent:?}"
        );
        assert!(ctl.tx.is_some(), "the session opened at the controller");
    }

    #[test]
    fn hello_until_answered_then_clock_sync() {
        let mut ep = endpoint();
        let mut ctl = Controller::new();
        // No session: the Hello alone, repeated every second with the same nonce.
        let first = ctl.decode(&polled(&mut ep, 0));
        let [Message::Hello(h0)] = first[..] else {
            panic!("{first:?}");
        };
        assert_ne!(h0.nonce, NO_SESSION);
        assert_eq!(
            Hello {
                nonce: NO_SESSION,
                ..h0
            },
            hello()
        );
        assert!(polled(&mut ep, 600).is_empty());
        let again = ctl.decode(&polled(&mut ep, 1_000));
        assert!(matches!(again[..], [Message::Hello(h)] if h.nonce == h0.nonce));
        // A controller Hello answering another nonce opens nothing.
        let stray = ctl.hello([9; 16], [1; 16]);
        assert_eq!(
            ep.on_datagram(Instant::from_millis(1_000), &stray),
            Err(EndpointError::Handshake(HandshakeError::Unsolicited))
        );
        assert!(!ep.has_session());
        let mut ep = endpoint();
        let mut ctl = Controller::new();
        open(&mut ep, &mut ctl, 0);
        // The controller's clock runs 5 s ahead; 2 ms each way, 0.1 ms turnaround.
        let reply = TimeSyncReply {
            t1_us: 0,
            t2_us: 5_002_000,
            t3_us: 5_002_100,
        };
        let d = ctl.encode(&Message::TimeSyncReply(reply));
        let ev = ep.on_datagram(Instant::from_micros(4_100), &d[0]).unwrap();
        let PolicyEvent::TimeSync(s) = ev else {
            panic!("{ev:?}");
        };
        assert_eq!((s.offset_us, s.delay_us), (5_000_000, 4_000));
        assert_eq!(ep.to_controller(Instant::from_millis(10)), Some(5_010_000));
        assert_eq!(ep.to_local(5_010_000), Some(Instant::from_millis(10)));
        // The same reply again answers no outstanding request.
        let d = ctl.encode(&Message::TimeSyncReply(reply));
        assert_eq!(
            ep.on_datagram(Instant::from_micros(4_200), &d[0]),
            Err(EndpointError::UnsolicitedSync)
        );
        // In the session: time sync every 0.5 s, no Hello.
        assert!(matches!(
            ctl.decode(&polled(&mut ep, 600))[..],
            [Message::TimeSyncRequest(_)]
        ));
        assert_eq!(ep.counters().hellos_sent, 1);
        assert_eq!(ep.counters().syncs_used, 1);
        assert_eq!(ep.counters().syncs_refused, 1);
    }

    #[test]
    fn a_silent_controller_closes_the_session() {
        let mut ep = endpoint();
        let mut ctl = Controller::new();
        open(&mut ep, &mut ctl, 0);
        let first = ctl.rx.counters().messages;
        let late = ctl.encode(&Message::TimeSyncReply(TimeSyncReply {
            t1_us: 0,
            t2_us: 1,
            t3_us: 1,
        }));
        // 3 s of silence: the next poll starts a new handshake under a new nonce.
        let sent = ctl.decode(&polled(&mut ep, 3_001));
        let [Message::Hello(h)] = sent[..] else {
            panic!("{sent:?}");
        };
        assert!(!ep.has_session());
        assert_eq!(ep.counters().sessions_lost, 1);
        assert_ne!(h.nonce, NO_SESSION);
        // Datagrams of the closed session no longer verify.
        assert_eq!(
            ep.on_datagram(Instant::from_millis(3_002), &late[0]),
            Err(EndpointError::Decode(DecodeError::BadMac))
        );
        assert!(ctl.rx.counters().messages > first);
    }

    #[test]
    fn a_controller_of_another_robot_is_reported() {
        let mut ep = endpoint();
        let ctl = Controller::new();
        let mine = polled(&mut ep, 0);
        let nonce = match Message::decode_body(Kind::Hello, &mine[0][16..mine[0].len() - 16]) {
            Ok(Message::Hello(h)) => h.nonce,
            other => panic!("{other:?}"),
        };
        let other = Hello {
            s: 3,
            nonce: NO_SESSION,
            echo: nonce,
            ..hello()
        };
        let mut buf = vec![0u8; MAX_DATAGRAM];
        let n = Sender::new(ctl.hello_tx.clone(), 0, 0)
            .encode(&Message::Hello(other), &mut buf)
            .unwrap();
        assert_eq!(
            ep.on_datagram(Instant::from_millis(1), &buf[..n]),
            Err(EndpointError::HelloMismatch(other))
        );
        // The same Hello answering another attempt says nothing about this one.
        let stale = Hello {
            echo: [3; 16],
            ..other
        };
        let n = Sender::new(ctl.hello_tx.clone(), 0, 0)
            .encode(&Message::Hello(stale), &mut buf)
            .unwrap();
        assert_eq!(
            ep.on_datagram(Instant::from_millis(1), &buf[..n]),
            Err(EndpointError::Handshake(HandshakeError::Unsolicited))
        );
        assert!(!ep.has_session());
    }

    fn request(id: u32) -> InferenceRequest {
        InferenceRequest {
            request_id: id,
            t_obs_us: 7_000_000,
            d_est: 2,
            s: 2,
            h: H,
            method: Method::Infer,
            state: seam_link_protocol::heapless::Vec::from_slice(&[0.1, -0.2, 0.3]).unwrap(),
            plan: seam_link_protocol::heapless::Vec::from_slice(&[0.1, -0.2, 0.3, 0.2, -0.1, 0.3])
                .unwrap(),
            weights: seam_link_protocol::heapless::Vec::from_slice(&[1.0, 1.0, 0.5, 0.0, 0.0, 0.0])
                .unwrap(),
        }
    }

    #[test]
    fn request_in_chunk_out() {
        let mut ep = endpoint();
        let mut ctl = Controller::new();
        open(&mut ep, &mut ctl, 0);
        let d = ctl.encode(&Message::InferenceRequest(request(9)));
        let ev = ep.on_datagram(Instant::from_millis(1), &d[0]).unwrap();
        let PolicyEvent::Request(r) = ev else {
            panic!("{ev:?}");
        };
        assert_eq!(*r, request(9));
        let cr = chunk_request(&r, 5.0);
        assert_eq!(cr.method, DenoiseMethod::Infer { beta: 5.0 });
        assert_eq!(cr.prefix_frames(), 2);
        assert_eq!(cr.weights[2], 0.5);
        let c = crate::Chunk {
            t_obs_us: cr.t_obs_us,
            h: 6,
            dof: 3,
            frames: (0..18).map(|i| f64::from(i) / 32.0).collect(),
            diverged: false,
            clearance_m: None,
        };
        let w = wire_chunk(r.request_id, &c).unwrap();
        assert_eq!(w.flags, 0);
        let marked = crate::Chunk {
            diverged: true,
            ..c.clone()
        };
        assert_eq!(wire_chunk(1, &marked).map(|m| m.flags), Ok(Chunk::DIVERGED));
        let mut out = Vec::new();
        assert_eq!(
            ep.send_chunk(w.clone(), &mut |d| out.push(d.to_vec())),
            Ok(1)
        );
        assert_eq!(ctl.decode(&out), [Message::Chunk(w)]);
        let bad = crate::Chunk {
            frames: vec![0.0; 17],
            ..c
        };
        assert_eq!(wire_chunk(1, &bad), Err(WireChunkError::Shape));
    }

    #[test]
    fn forged_and_foreign_datagrams_are_refused() {
        let mut ep = endpoint();
        let mut ctl = Controller::new();
        open(&mut ep, &mut ctl, 0);
        // Its own datagrams reflected back: the other direction's key.
        let own = polled(&mut ep, 500);
        assert_eq!(
            ep.on_datagram(Instant::from_millis(500), &own[0]),
            Err(EndpointError::Decode(DecodeError::BadMac))
        );
        let mut d = ctl.encode(&Message::InferenceRequest(request(1))).remove(0);
        let last = d.len() - 1;
        d[last] ^= 1;
        assert_eq!(
            ep.on_datagram(Instant::ZERO, &d),
            Err(EndpointError::Decode(DecodeError::BadMac))
        );
        let mut other = Sender::new(Key::new([1; 32]), 0, 1);
        let mut buf = vec![0u8; 4096];
        let n = other
            .encode(&Message::InferenceRequest(request(2)), &mut buf)
            .unwrap();
        assert_eq!(
            ep.on_datagram(Instant::ZERO, &buf[..n]),
            Err(EndpointError::Decode(DecodeError::BadMac))
        );
        let mut wrong = request(3);
        wrong.state.push(0.0).unwrap();
        let d = ctl.encode(&Message::InferenceRequest(wrong));
        assert_eq!(
            ep.on_datagram(Instant::ZERO, &d[0]),
            Err(EndpointError::Decode(DecodeError::WrongShape))
        );
        assert_eq!(ep.counters().requests, 0);
        assert_eq!(ep.link_counters().total_dropped(), 4);
    }

    /// The UDP loop on loopback: Hello and time sync reach the "daemon", a request is
    /// answered, and the loop stops after its one chunk.
    #[test]
    fn serve_udp_answers_over_loopback() {
        let mut daemon = UdpLink::listen("127.0.0.1:0").unwrap();
        let addr = daemon.local_addr().unwrap();
        let server = std::thread::spawn(move || {
            let mut link = UdpLink::bind("127.0.0.1:0", addr).unwrap();
            let mut ep = endpoint();
            let clock = SystemClock::new();
            let stop = AtomicBool::new(false);
            let options = ServeOptions {
                max_chunks: Some(1),
                ..ServeOptions::default()
            };
            let mut answer = |r: &InferenceRequest| {
                let c = crate::Chunk {
                    t_obs_us: r.t_obs_us,
                    h: 6,
                    dof: 3,
                    frames: vec![0.25; 18],
                    diverged: false,
                    clearance_m: None,
                };
                wire_chunk(r.request_id, &c).ok()
            };
            serve_udp(
                &mut link,
                &mut ep,
                &clock,
                &mut answer,
                &stop,
                options,
                &mut |_, _| {},
            )
        });
        let mut ctl = Controller::new();
        let mut buf = vec![0u8; 2048];
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
        let mut got_hello = false;
        let mut chunk = None;
        while chunk.is_none() && std::time::Instant::now() < deadline {
            let Some(n) = daemon.try_receive(&mut buf).unwrap() else {
                std::thread::sleep(std::time::Duration::from_millis(1));
                continue;
            };
            daemon.set_peer(daemon.last_source().unwrap());
            let mut replies = Vec::new();
            for m in ctl.receive(&[buf[..n].to_vec()], &mut replies) {
                match m {
                    Message::TimeSyncRequest(_) if !got_hello => {
                        // The first datagram of the session: it is open.
                        got_hello = true;
                        replies.extend(ctl.encode(&Message::InferenceRequest(request(5))));
                    }
                    Message::Chunk(c) => chunk = Some(c),
                    _ => {}
                }
            }
            for d in replies {
                assert!(daemon.try_send(&d).unwrap());
            }
        }
        let report = server.join().unwrap().unwrap();
        let chunk = chunk.expect("a chunk within 20 s");
        assert_eq!(chunk.request_id, 5);
        assert_eq!(chunk.frames.len(), 18);
        assert_eq!((report.requests, report.chunks), (1, 1));
    }
}
