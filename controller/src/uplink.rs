//! The controller side of the upstream link: datagrams in, chunks to the scheduler; requests,
//! time-sync replies, status and rejects out.
//!
//! ```text
//! datagram ──► Receiver (length, header, MAC, replay, reassembly, body, shape, limits)
//!                 │ Hello            ──► the controller's Hello: a session offered (or refused)
//!                 │ first datagram under an offered key ──► that session is open
//!                 │ TimeSyncRequest  ──► TimeSyncReply (t2 = t3 = controller time)
//!                 │ ValidChunk       ──► Controller::on_chunk ──► Reject if refused
//!                 │ any refusal      ──► counted; Reject if in the session (rate-limited)
//! poll ──► Controller::take_request ──► InferenceRequest (fragmented) ; Status every period
//! ```
//!
//! The handshake is [`Responder`]'s (`docs/protocol.md`, section 13). Every datagram that
//! passes the open session's MAC and replay window keeps the upstream alive
//! ([`Controller::on_upstream_alive`]); Hellos, replayed, forged and reflected datagrams do
//! not. Nothing that fails a check reaches the scheduler. Output goes through `tx`, one
//! datagram per call, with where it goes ([`To`]); the transport (UDP socket, serial port
//! with COBS) is the caller's. Nothing is sent but Hellos while no session is open.
//!
//! [`Uplink`] allocates nothing and never panics: messages are built in place in fixed
//! buffers owned by the uplink (about 24 KiB with the receiver's reassembly buffers).

use core::fmt;

use rand_chacha::rand_core::{RngCore, SeedableRng};
use rand_chacha::ChaCha20Rng;
use seam_hal::{CryptoRng, Duration, Instant};
use seam_link_protocol::header::Kind;
use seam_link_protocol::receiver::Checked;
use seam_link_protocol::session::{hello_key, Answer, Responder, Role};
use seam_link_protocol::{
    datagrams, DecodeError, EncodeError, Hello, InferenceRequest, Key, LinkCounters, Message,
    Receiver, Reject, RejectReason, RunState, Sender, Status, StatusCounters, Telemetry,
    TimeSyncReply, MAX_DATAGRAM, MAX_FRAGMENTS, NO_SESSION, REJECT_REASONS, VERSION,
};

use crate::align::AlignError;
use crate::config::RobotConfig;
use crate::controller::Controller;
use crate::safety::{FaultReason, SafetyState};
use crate::schedule::{link_config, Accepted, ChunkError, ValidChunk};

/// Bytes of the transmit buffer: the largest message, fragmented.
pub const TX_BUFFER: usize = MAX_FRAGMENTS * MAX_DATAGRAM;

/// Settings of an [`Uplink`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct UplinkConfig {
    /// Sender id of the controller's datagrams (0 by convention; the policy uses 1).
    pub sender_id: u8,
    /// Period of the [`Status`] messages.
    pub status_period: Duration,
    /// Period of the [`Telemetry`] messages (one frame at 10 Hz by default).
    pub telemetry_period: Duration,
    /// Smallest interval between two Rejects with the same reason.
    pub reject_interval: Duration,
}

impl Default for UplinkConfig {
    fn default() -> Self {
        UplinkConfig {
            sender_id: 0,
            status_period: Duration::from_secs(1),
            telemetry_period: Duration::from_millis(100),
            reject_interval: Duration::from_millis(100),
        }
    }
}

/// Why an [`Uplink`] could not be made.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum SetupError {
    /// The robot's DoF, H or position limits do not fit the link protocol.
    #[error("link configuration: {0}")]
    Link(seam_link_protocol::ConfigError),
    /// The frame or servo period, or s, does not fit its field in [`Hello`].
    #[error("frame period, servo period or s out of range")]
    Timing,
}

/// Where a datagram the uplink sends goes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum To {
    /// The peer: the source of the datagram that opened the session (or a configured
    /// address; on a serial link, the other end).
    Peer,
    /// The source of the datagram being handled: the answer to it (a Hello, a time-sync
    /// reply, a Reject).
    Source,
}

/// What an accepted datagram was.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Event {
    /// An authenticated fragment of a message not yet complete.
    Fragment,
    /// The policy's Hello, answered with the controller's (a session offered, or the open
    /// one confirmed), or left unanswered because a new offer came too soon after the last
    /// (counted as `hellos_suppressed`).
    Hello(Hello),
    /// A time-sync request; the reply was sent.
    TimeSync,
    /// A chunk the scheduler accepted: it is the plan from now on.
    Chunk(Accepted),
    /// A Status from the peer.
    Status(Status),
    /// A Reject from the peer (counted).
    Reject(Reject),
    /// An authenticated message the controller has no use for (a request, a time-sync
    /// reply, telemetry).
    Ignored(Kind),
}

/// A datagram or message that was refused (and counted).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dropped {
    /// Why.
    pub reason: RejectReason,
    /// The kind its header names.
    pub kind: Option<Kind>,
    /// The session's MAC verified and the counter was fresh: the datagram comes from the
    /// peer. `false` for unauthenticated, replayed and duplicated datagrams, and Hellos.
    pub fresh: bool,
    /// It was answered: a [`Reject`] (in the session, not rate-limited) or, for a Hello,
    /// the controller's Hello offering no session.
    pub answered: bool,
}

impl fmt::Display for Dropped {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "dropped: {}", self.reason)?;
        if self.answered {
            f.write_str(" (answered)")?;
        }
        Ok(())
    }
}

/// Counters of the uplink, beyond the link's own [`LinkCounters`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize))]
pub struct UplinkCounters {
    /// Hellos received and answered with a session offered or confirmed.
    pub hellos: u32,
    /// Hellos not answered: a new offer less than the offer interval after the last.
    pub hellos_suppressed: u32,
    /// Sessions opened (offers taken up).
    pub sessions: u32,
    /// Messages not sent because no session is open (requests, Status, Telemetry).
    pub no_session: u32,
    /// Time-sync requests answered.
    pub time_syncs: u32,
    /// Chunk messages delivered by the link (accepted or refused by the scheduler).
    pub chunks: u32,
    /// Chunk messages the link refused for their shape or values, the one check of a chunk
    /// (never offered to the scheduler).
    pub chunks_invalid: u32,
    /// Status messages received.
    pub statuses_received: u32,
    /// Reject messages received.
    pub rejects_received: u32,
    /// Authenticated messages of no use to the controller.
    pub ignored: u32,
    /// Inference requests sent.
    pub requests_sent: u32,
    /// Status messages sent.
    pub statuses_sent: u32,
    /// Telemetry messages sent.
    pub telemetry_sent: u32,
    /// Reject messages sent.
    pub rejects_sent: u32,
    /// Rejects not sent because of the rate limit.
    pub rejects_suppressed: u32,
    /// Messages that could not be encoded (counter exhausted, oversized).
    pub send_errors: u32,
    /// Refusals after the link's checks, by [`RejectReason`] wire number: chunks the
    /// scheduler refused, Hellos that do not match (a host prints them by name).
    #[cfg_attr(feature = "serde", serde(skip))]
    pub refused: [u32; REJECT_REASONS],
}

/// The controller end of the upstream link.
pub struct Uplink {
    config: UplinkConfig,
    hello_key: seam_link_protocol::Key,
    responder: Responder,
    rng: ChaCha20Rng,
    sender: Option<Sender>,
    receiver: Receiver,
    hello: Hello,
    peer_hello: Option<Hello>,
    request: Message,
    tx_buf: [u8; TX_BUFFER],
    next_status: Option<Instant>,
    next_telemetry: Option<Instant>,
    /// Largest |command − actual| over every DoF since the last Telemetry.
    tracking_max: f64,
    last_reject: [Option<Instant>; REJECT_REASONS],
    servo_overruns: u32,
    counters: UplinkCounters,
}

impl fmt::Debug for Uplink {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Uplink")
            .field("hello", &self.hello)
            .field("peer_hello", &self.peer_hello)
            .field("counters", &self.counters)
            .finish_non_exhaustive()
    }
}

/// The reason told upstream for a chunk the scheduler refused.
#[must_use]
pub const fn chunk_reason(e: &ChunkError) -> RejectReason {
    match e {
        ChunkError::Invalid(e) => e.error().reason(),
        ChunkError::OtherConfiguration => RejectReason::WrongShape,
        ChunkError::UnknownRequest | ChunkError::ObservationMismatch => {
            RejectReason::UnknownRequest
        }
        ChunkError::Superseded | ChunkError::Align(AlignError::Stale { .. }) => RejectReason::Stale,
        ChunkError::Align(AlignError::Future { .. }) => RejectReason::FromFuture,
    }
}

/// The coarse state sent upstream.
#[must_use]
pub const fn run_state(s: SafetyState) -> RunState {
    match s {
        SafetyState::Enabling => RunState::Idle,
        SafetyState::Running => RunState::Running,
        SafetyState::Holding(_) | SafetyState::Stopping(_) => RunState::Holding,
        SafetyState::Fault(FaultReason::EStop) => RunState::EStop,
        SafetyState::Fault(_) => RunState::Fault,
    }
}

/// `true` if a datagram refused for `e` passed the MAC and the replay window.
const fn is_fresh(e: DecodeError) -> bool {
    matches!(
        e,
        DecodeError::FragmentMismatch
            | DecodeError::Malformed
            | DecodeError::WrongShape
            | DecodeError::NonFinite
            | DecodeError::OutOfLimits
    )
}

fn sat32(x: u64) -> u32 {
    u32::try_from(x).unwrap_or(u32::MAX)
}

fn bump(c: &mut u32) {
    *c = c.saturating_add(1);
}

/// Encodes `msg` and hands its datagrams to `tx`.
fn send(
    sender: &mut Sender,
    buf: &mut [u8],
    msg: &Message,
    to: To,
    tx: &mut dyn FnMut(To, &[u8]),
) -> Result<(), EncodeError> {
    let used = sender.encode(msg, buf)?;
    for d in datagrams(buf.get(..used).unwrap_or(&[])) {
        tx(to, d);
    }
    Ok(())
}

impl Uplink {
    /// An uplink for `robot` on the link key `key`, drawing its handshake nonces from a
    /// generator seeded once from `entropy` (the board's hardware random number generator;
    /// `getrandom` on Linux). Chunks are checked against the robot's DoF, H and per-joint
    /// position limits, no margin ([`link_config`]): the one check, whose [`ValidChunk`]
    /// the scheduler takes as it is.
    ///
    /// # Errors
    /// [`SetupError`] if the robot does not fit the protocol.
    pub fn new(
        key: Key,
        robot: &RobotConfig,
        config: UplinkConfig,
        entropy: &mut (impl RngCore + CryptoRng),
    ) -> Result<Self, SetupError> {
        let link = link_config(robot).map_err(SetupError::Link)?;
        let (dof, h) = (link.dof(), link.h());
        let s = u8::try_from(robot.s).map_err(|_| SetupError::Timing)?;
        let frame_period_us =
            u32::try_from(robot.frame_period_us()).map_err(|_| SetupError::Timing)?;
        let servo_period_us =
            u32::try_from(robot.servo_period_us()).map_err(|_| SetupError::Timing)?;
        if frame_period_us == 0 || servo_period_us == 0 {
            return Err(SetupError::Timing);
        }
        let mut seed = [0u8; 32];
        entropy.fill_bytes(&mut seed);
        Ok(Uplink {
            config,
            hello_key: hello_key(&key, Role::Controller),
            receiver: Receiver::new(hello_key(&key, Role::Policy), link),
            responder: Responder::new(key),
            rng: ChaCha20Rng::from_seed(seed),
            sender: None,
            hello: Hello {
                protocol_version: VERSION,
                dof,
                h,
                s,
                frame_period_us,
                servo_period_us,
                nonce: NO_SESSION,
                echo: NO_SESSION,
            },
            peer_hello: None,
            request: Message::InferenceRequest(InferenceRequest {
                request_id: 0,
                t_obs_us: 0,
                d_est: 0,
                s,
                h,
                method: seam_link_protocol::Method::Sync,
                state: heapless::Vec::new(),
                plan: heapless::Vec::new(),
                weights: heapless::Vec::new(),
            }),
            tx_buf: [0; TX_BUFFER],
            next_status: None,
            next_telemetry: None,
            tracking_max: 0.0,
            last_reject: [None; REJECT_REASONS],
            servo_overruns: 0,
            counters: UplinkCounters::default(),
        })
    }

    /// The controller's Hello (its nonces are those of each answer).
    #[must_use]
    pub const fn hello(&self) -> Hello {
        self.hello
    }

    /// `true` while a session is open.
    #[must_use]
    pub const fn has_session(&self) -> bool {
        self.sender.is_some()
    }

    /// The policy's Hello of the open session (or of the latest offer).
    #[must_use]
    pub const fn peer_hello(&self) -> Option<Hello> {
        self.peer_hello
    }

    /// The uplink's counters.
    #[must_use]
    pub const fn counters(&self) -> &UplinkCounters {
        &self.counters
    }

    /// The link's counters (drops per reason, messages, reassembly).
    #[must_use]
    pub fn link_counters(&self) -> &LinkCounters {
        self.receiver.counters()
    }

    /// Refusals so far per [`RejectReason`] (by wire number): the link's checks and the
    /// controller's (chunks the scheduler refused, Hellos that do not match), what
    /// [`Status`] reports in `dropped`.
    #[must_use]
    pub fn refused_by_reason(&self) -> [u64; REJECT_REASONS] {
        let mut out = self.receiver.counters().by_reason();
        for (o, r) in out.iter_mut().zip(self.counters.refused) {
            *o = o.saturating_add(u64::from(r));
        }
        out
    }

    /// The counter the next datagram sent in the session will carry (`None` with no
    /// session).
    #[must_use]
    pub fn next_counter(&self) -> Option<u64> {
        self.sender.as_ref().map(Sender::next_counter)
    }

    /// Sets the servo-overrun count carried by [`Status`] (the real-time loop measures it).
    pub fn set_servo_overruns(&mut self, overruns: u32) {
        self.servo_overruns = overruns;
    }

    /// Handles one datagram received at `now`. Replies go out through `tx`.
    ///
    /// # Errors
    /// [`Dropped`] when the datagram or its message was refused; it was counted, and
    /// answered with a [`Reject`] if its sender is authenticated.
    pub fn on_datagram(
        &mut self,
        now: Instant,
        datagram: &[u8],
        ctl: &mut Controller,
        tx: &mut dyn FnMut(To, &[u8]),
    ) -> Result<Event, Dropped> {
        let result = self.receiver.receive_checked(now, datagram);
        if let Some(slot) = self.receiver.opened() {
            if let Some(keys) = self.responder.take_up(slot) {
                // Counters restart with every session: its key is new.
                self.sender = Some(Sender::new(keys.tx, self.config.sender_id, 1));
                bump(&mut self.counters.sessions);
            }
        }
        let kind = datagram.get(2).and_then(|k| Kind::from_u8(*k));
        match result {
            Ok(None) => {
                ctl.on_upstream_alive(now);
                Ok(Event::Fragment)
            }
            Ok(Some(rx)) => {
                let header = *rx.header();
                if header.kind != Kind::Hello {
                    ctl.on_upstream_alive(now);
                }
                match rx {
                    Checked::Chunk { chunk, .. } => {
                        self.on_chunk(now, header.counter, &chunk, ctl, tx)
                    }
                    Checked::Message(m) => self.handle(now, &m.message, tx),
                }
            }
            Err(e) => {
                let fresh = is_fresh(e) && kind != Some(Kind::Hello);
                if fresh {
                    ctl.on_upstream_alive(now);
                }
                if self.receiver.last_refused_kind() == Some(Kind::Chunk) {
                    bump(&mut self.counters.chunks_invalid);
                }
                let answered = match self.receiver.last_reject() {
                    Some(r) => self.send_reject(now, r, tx),
                    None => false,
                };
                Err(Dropped {
                    reason: e.reason(),
                    kind,
                    fresh,
                    answered,
                })
            }
        }
    }

    /// Answers a policy Hello: a session offered (or the open one confirmed) if it is this
    /// robot's and this version, the controller's Hello with no session otherwise.
    fn on_hello(
        &mut self,
        now: Instant,
        theirs: &Hello,
        tx: &mut dyn FnMut(To, &[u8]),
    ) -> Result<Event, Dropped> {
        let mine = self.hello;
        let refusal = if theirs.protocol_version != VERSION {
            Some(RejectReason::BadVersion)
        } else if (theirs.dof, theirs.h, theirs.s) != (mine.dof, mine.h, mine.s)
            || (theirs.frame_period_us, theirs.servo_period_us)
                != (mine.frame_period_us, mine.servo_period_us)
            || theirs.nonce == NO_SESSION
        {
            Some(RejectReason::WrongShape)
        } else {
            None
        };
        if let Some(reason) = refusal {
            if let Some(c) = self.counters.refused.get_mut(reason as usize) {
                bump(c);
            }
            let answered = self.send_hello(NO_SESSION, theirs.nonce, tx);
            return Err(Dropped {
                reason,
                kind: Some(Kind::Hello),
                fresh: false,
                answered,
            });
        }
        let rng = &mut self.rng;
        let nonce = match self.responder.answer(now, &theirs.nonce, &mut || {
            let mut n = NO_SESSION;
            rng.fill_bytes(&mut n);
            n
        }) {
            Answer::Open(n) | Answer::Repeat(n) => n,
            Answer::New { slot, nonce, rx } => {
                self.receiver.offer(slot, rx);
                self.peer_hello = Some(*theirs);
                nonce
            }
            Answer::Suppressed => {
                bump(&mut self.counters.hellos_suppressed);
                return Ok(Event::Hello(*theirs));
            }
        };
        bump(&mut self.counters.hellos);
        self.send_hello(nonce, theirs.nonce, tx);
        Ok(Event::Hello(*theirs))
    }

    /// Sends the controller's Hello with `nonce`, answering the policy nonce `echo`, to
    /// the Hello's source (under the hello key; a Hello carries counter 0).
    fn send_hello(
        &mut self,
        nonce: [u8; 16],
        echo: [u8; 16],
        tx: &mut dyn FnMut(To, &[u8]),
    ) -> bool {
        let msg = Message::Hello(Hello {
            nonce,
            echo,
            ..self.hello
        });
        let mut sender = Sender::new(self.hello_key.clone(), self.config.sender_id, 0);
        let ok = send(&mut sender, &mut self.tx_buf, &msg, To::Source, tx).is_ok();
        if !ok {
            bump(&mut self.counters.send_errors);
        }
        ok
    }

    /// Handles an authenticated message other than a chunk.
    fn handle(
        &mut self,
        now: Instant,
        msg: &Message,
        tx: &mut dyn FnMut(To, &[u8]),
    ) -> Result<Event, Dropped> {
        match msg {
            Message::Hello(h) => self.on_hello(now, h, tx),
            Message::TimeSyncRequest(r) => {
                bump(&mut self.counters.time_syncs);
                let t = now.as_micros();
                let reply = Message::TimeSyncReply(TimeSyncReply {
                    t1_us: r.t1_us,
                    t2_us: t,
                    t3_us: t,
                });
                self.emit(&reply, To::Source, tx);
                Ok(Event::TimeSync)
            }
            Message::Status(s) => {
                bump(&mut self.counters.statuses_received);
                Ok(Event::Status(*s))
            }
            Message::Reject(r) => {
                bump(&mut self.counters.rejects_received);
                Ok(Event::Reject(*r))
            }
            // A chunk comes checked, as `Checked::Chunk` (`Uplink::on_chunk`), never here.
            Message::Chunk(_)
            | Message::InferenceRequest(_)
            | Message::TimeSyncReply(_)
            | Message::Telemetry(_) => {
                bump(&mut self.counters.ignored);
                Ok(Event::Ignored(msg.kind()))
            }
        }
    }

    /// Offers a chunk the receiver checked to the scheduler; a refusal is counted and
    /// answered.
    fn on_chunk(
        &mut self,
        now: Instant,
        counter: u64,
        chunk: &ValidChunk,
        ctl: &mut Controller,
        tx: &mut dyn FnMut(To, &[u8]),
    ) -> Result<Event, Dropped> {
        bump(&mut self.counters.chunks);
        match ctl.on_chunk(now, chunk) {
            Ok(a) => Ok(Event::Chunk(a)),
            Err(e) => Err(self.refuse(now, chunk_reason(&e), counter, chunk.request_id(), tx)),
        }
    }

    /// Counts a refusal of an authenticated message and answers it.
    fn refuse(
        &mut self,
        now: Instant,
        reason: RejectReason,
        counter: u64,
        request_id: u32,
        tx: &mut dyn FnMut(To, &[u8]),
    ) -> Dropped {
        if let Some(c) = self.counters.refused.get_mut(reason as usize) {
            bump(c);
        }
        let reject = Reject {
            reason,
            counter,
            request_id,
        };
        Dropped {
            reason,
            kind: Some(Kind::Chunk),
            fresh: true,
            answered: self.send_reject(now, reject, tx),
        }
    }

    /// Sends `r` unless a Reject with the same reason went out less than the reject
    /// interval ago.
    fn send_reject(&mut self, now: Instant, r: Reject, tx: &mut dyn FnMut(To, &[u8])) -> bool {
        let interval = self.config.reject_interval;
        let Some(last) = self.last_reject.get_mut(r.reason as usize) else {
            return false;
        };
        if last.is_some_and(|t| now - t < interval) {
            bump(&mut self.counters.rejects_suppressed);
            return false;
        }
        *last = Some(now);
        if self.emit(&Message::Reject(r), To::Source, tx) {
            bump(&mut self.counters.rejects_sent);
            true
        } else {
            false
        }
    }

    /// Sends `msg` in the session; `false` (counted) with no session or if it could not
    /// be encoded.
    fn emit(&mut self, msg: &Message, to: To, tx: &mut dyn FnMut(To, &[u8])) -> bool {
        let Some(sender) = self.sender.as_mut() else {
            bump(&mut self.counters.no_session);
            return false;
        };
        let ok = send(sender, &mut self.tx_buf, msg, to, tx).is_ok();
        if !ok {
            bump(&mut self.counters.send_errors);
        }
        ok
    }

    /// Call after every [`Controller::tick`]: sends the request the tick prepared, if any,
    /// and a [`Status`] when one is due (the first at the first call), and expires partly
    /// reassembled messages.
    pub fn poll(&mut self, now: Instant, ctl: &mut Controller, tx: &mut dyn FnMut(To, &[u8])) {
        self.receiver.poll(now);
        if let Some((view, state)) = ctl.take_request() {
            let filled = match &mut self.request {
                Message::InferenceRequest(r) => {
                    r.request_id = view.id;
                    r.t_obs_us = view.t_obs.as_micros();
                    r.d_est = u8::try_from(view.d_est).unwrap_or(u8::MAX);
                    r.s = u8::try_from(view.s).unwrap_or(u8::MAX);
                    r.h = u8::try_from(view.h).unwrap_or(u8::MAX);
                    r.method = view.method;
                    r.state.clear();
                    r.plan.clear();
                    r.weights.clear();
                    r.state.extend_from_slice(state).is_ok()
                        && r.plan.extend_from_slice(view.plan).is_ok()
                        && r.weights.extend_from_slice(view.weights).is_ok()
                }
                _ => false,
            };
            match self.sender.as_mut() {
                None => bump(&mut self.counters.no_session),
                Some(sender) => {
                    let sent = filled
                        && send(sender, &mut self.tx_buf, &self.request, To::Peer, tx).is_ok();
                    if sent {
                        bump(&mut self.counters.requests_sent);
                    } else {
                        bump(&mut self.counters.send_errors);
                    }
                }
            }
        }
        if self.next_status.is_none_or(|t| now >= t) {
            let status = Message::Status(self.status(now, ctl));
            if self.emit(&status, To::Peer, tx) {
                bump(&mut self.counters.statuses_sent);
            }
            self.next_status = Some(now + self.config.status_period);
        }
        let tracking = tracking_error(ctl);
        if tracking > self.tracking_max {
            self.tracking_max = tracking;
        }
        if self.next_telemetry.is_none_or(|t| now >= t) {
            let telemetry = Message::Telemetry(self.telemetry(now, ctl));
            if self.emit(&telemetry, To::Peer, tx) {
                bump(&mut self.counters.telemetry_sent);
            }
            self.tracking_max = 0.0;
            self.next_telemetry = Some(now + self.config.telemetry_period);
        }
    }

    /// The [`Telemetry`] at `now`: the delay in force and measured (0 before the first
    /// measurement), the largest |command − actual position| over every DoF since the last
    /// Telemetry (drives that have not reported a position count as 0), and the servo
    /// overruns.
    #[must_use]
    pub fn telemetry(&self, now: Instant, ctl: &Controller) -> Telemetry {
        let delay = ctl.scheduler().delay();
        Telemetry {
            t_us: now.as_micros(),
            d_est: u8::try_from(delay.d_est()).unwrap_or(u8::MAX),
            d_median: delay.median().filter(|x| x.is_finite()).unwrap_or(0.0),
            d_p95: delay.p95().filter(|x| x.is_finite()).unwrap_or(0.0),
            #[allow(clippy::cast_possible_truncation)]
            tracking_error_max: self.tracking_max.max(tracking_error(ctl)) as f32,
            servo_overruns: self.servo_overruns,
        }
    }

    /// The [`Status`] describing the controller and the link at `now`.
    #[must_use]
    pub fn status(&self, now: Instant, ctl: &Controller) -> Status {
        let sc = ctl.scheduler().counters();
        let safety = ctl.supervisor().counters();
        let link = self.receiver.counters();
        let mut dropped = [0u32; REJECT_REASONS];
        for (d, n) in dropped.iter_mut().zip(self.refused_by_reason()) {
            *d = sat32(n);
        }
        Status {
            state: run_state(ctl.state()),
            t_us: now.as_micros(),
            counters: StatusCounters {
                requests_sent: self.counters.requests_sent,
                chunks_received: sc.received,
                chunks_executed: sc.executed,
                chunks_stale: sc.stale,
                chunks_skipped: sc.skipped,
                chunks_rejected: sc.rejected,
                requests_lost: sc.lost_requests,
                underruns: safety.underruns,
                timeouts: safety.timeouts,
                faults: safety.faults,
                estops: safety.estops,
                servo_overruns: self.servo_overruns,
                datagrams_accepted: sat32(link.datagrams_accepted),
                messages: sat32(link.messages),
                incomplete_dropped: sat32(link.incomplete_dropped),
                rejects_sent: self.counters.rejects_sent,
                rejects_suppressed: self.counters.rejects_suppressed,
                rejects_received: self.counters.rejects_received,
                dropped,
            },
        }
    }
}

/// Largest |command − actual position| over the DoFs whose drive has reported a position
/// (0 if none has, or if a value is not finite).
fn tracking_error(ctl: &Controller) -> f64 {
    ctl.command()
        .iter()
        .zip(ctl.drives())
        .filter_map(|(c, d)| d.position().map(|p| libm::fabs(c - p)))
        .filter(|e| e.is_finite())
        .fold(0.0, f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::harness::MemoryIo;
    use crate::node::Node;
    use crate::schedule::Method;
    use rand_chacha::rand_core::SeedableRng;
    use seam_can_protocol::{
        accepting_answer, Direction, Heartbeat, Message as Can, NmtState, NodeId, PowerState, Tpdo1,
    };
    use seam_link_protocol::session::{Initiator, SessionKeys};
    use seam_link_protocol::{Chunk, LinkConfig, Received, TimeSyncRequest};
    use std::vec::Vec;

    const KEY: [u8; 32] = [0x5e; 32];
    /// The policy's handshake nonce.
    const NP: [u8; 16] = [0x51; 16];

    /// A node (the controller and its uplink), fake drives that answer SDOs and report
    /// operation enabled, and the policy's end of the link.
    struct Rig {
        node: Node,
        io: MemoryIo,
        /// The policy's sender: its hello key until the session is open, then its
        /// session key.
        policy: Sender,
        policy_rx: Receiver,
        /// The policy's session keys, once open.
        keys: Option<SessionKeys>,
        /// Every datagram delivered to the node, in order (a recording of the policy).
        delivered: Vec<Vec<u8>>,
        now: Instant,
        nodes: Vec<(u8, u8)>,
    }

    impl Rig {
        /// No session yet.
        fn closed(method: Method) -> Rig {
            Rig::closed_with(method, 7)
        }

        /// No session yet; the controller's entropy seeded with `seed` (another seed: another
        /// run of the controller).
        fn closed_with(method: Method, seed: u64) -> Rig {
            let cfg = RobotConfig::bimanual();
            let now = Instant::from_millis(1_000);
            let node = Node::new(
                cfg,
                method,
                Key::new(KEY),
                UplinkConfig::default(),
                now,
                &mut ChaCha20Rng::seed_from_u64(seed),
            )
            .unwrap();
            let dof = cfg.dof() as u8;
            let link = Key::new(KEY);
            Rig {
                node,
                io: MemoryIo::default(),
                policy: Sender::new(hello_key(&link, Role::Policy), 1, 0),
                policy_rx: Receiver::new(
                    hello_key(&link, Role::Controller),
                    LinkConfig::new(dof, cfg.h as u8).unwrap(),
                ),
                keys: None,
                delivered: Vec::new(),
                now,
                nodes: cfg.joints().map(|j| (j.group.bus, j.joint.node)).collect(),
            }
        }

        /// The policy's Hello under `nonce`.
        fn hello(&self, nonce: [u8; 16]) -> Hello {
            Hello {
                nonce,
                echo: NO_SESSION,
                ..self.up().hello()
            }
        }

        /// The policy's Hello, encoded (under the hello key, counter 0).
        fn hello_datagram(&self, h: Hello) -> Vec<u8> {
            let mut s = Sender::new(hello_key(&Key::new(KEY), Role::Policy), 1, 0);
            encode_with(&mut s, &Message::Hello(h)).remove(0)
        }

        /// Handshake under `NP`, then the first datagram of the session (a time-sync
        /// request, counter 1), which opens it at the controller.
        fn new(method: Method) -> Rig {
            let mut rig = Rig::closed(method);
            let mut initiator = Initiator::new(Key::new(KEY), NP);
            let d = rig.hello_datagram(rig.hello(NP));
            assert!(matches!(rig.deliver(&d), Ok(Event::Hello(_))));
            let answer = rig.replies();
            let [Message::Hello(h)] = answer[..] else {
                panic!("{answer:?}");
            };
            let keys = initiator.on_hello(&h.echo, &h.nonce).unwrap().unwrap();
            rig.policy_rx.open(keys.rx.clone());
            rig.policy = Sender::new(keys.tx.clone(), 1, 1);
            rig.keys = Some(keys);
            let d = rig.encode(&Message::TimeSyncRequest(TimeSyncRequest { t1_us: 1 }));
            assert_eq!(rig.deliver(&d[0]), Ok(Event::TimeSync));
            assert!(rig.up().has_session());
            assert_eq!(rig.io.opened, 1);
            let _ = rig.replies();
            rig
        }

        /// The policy's session key (what it authenticates with).
        fn tx_key(&self) -> Key {
            self.keys.as_ref().unwrap().tx.clone()
        }

        fn ctl(&self) -> &Controller {
            self.node.controller()
        }

        fn up(&self) -> &Uplink {
            self.node.uplink()
        }

        /// One servo period: the drives answer the last period's frames, then the node
        /// polls.
        fn tick(&mut self) {
            for (bus, f) in self.io.can_out.drain(..) {
                match Can::parse(&f, Direction::ToNodes) {
                    Ok(Can::SdoRequest(r)) => self
                        .io
                        .frames_in
                        .push_back((bus, accepting_answer(&r).emit())),
                    Ok(Can::Rpdo1(p)) => self.io.frames_in.push_back((
                        bus,
                        Tpdo1 {
                            node: p.node,
                            statusword: PowerState::OperationEnabled.statusword(),
                            position_actual: p.target_position,
                        }
                        .emit(),
                    )),
                    _ => {}
                }
            }
            for &(bus, node) in &self.nodes {
                let node = NodeId::new(node).unwrap();
                let hb = Heartbeat {
                    node,
                    state: NmtState::Operational,
                };
                self.io.frames_in.push_back((bus, hb.emit()));
            }
            self.node.poll(self.now, &mut self.io);
            self.now += Duration::from_micros(self.ctl().config().servo_period_us() as i64);
        }

        fn deliver(&mut self, d: &[u8]) -> Result<Event, Dropped> {
            self.delivered.push(d.to_vec());
            self.io.datagrams_in.push_back(d.to_vec());
            assert_eq!(self.node.serve_link(self.now, &mut self.io), 1);
            self.io.results.pop().unwrap()
        }

        fn encode(&mut self, m: &Message) -> Vec<Vec<u8>> {
            encode_with(&mut self.policy, m)
        }

        /// Decodes everything the controller sent since the last call.
        fn replies(&mut self) -> Vec<Message> {
            let mut out = Vec::new();
            for d in core::mem::take(&mut self.io.sent) {
                if let Ok(Some(Received { message, .. })) = self.policy_rx.receive(self.now, &d) {
                    out.push(message);
                }
            }
            out
        }

        /// Ticks until the controller has sent an inference request; returns it.
        fn next_request(&mut self) -> InferenceRequest {
            for _ in 0..2_000 {
                self.tick();
                for m in self.replies() {
                    if let Message::InferenceRequest(r) = m {
                        return r;
                    }
                }
            }
            panic!("no request after 2000 ticks");
        }
    }

    fn encode_with(s: &mut Sender, m: &Message) -> Vec<Vec<u8>> {
        let mut buf = [0u8; TX_BUFFER];
        let n = s.encode(m, &mut buf).unwrap();
        datagrams(&buf[..n]).map(<[u8]>::to_vec).collect()
    }

    fn chunk_for(r: &InferenceRequest, value: impl Fn(usize) -> f32) -> Message {
        let dof = r.state.len();
        let frames = (0..usize::from(r.h) * dof)
            .map(|i| value(i % dof))
            .collect();
        Message::Chunk(Chunk {
            request_id: r.request_id,
            t_obs_us: r.t_obs_us,
            dof: dof as u8,
            h: r.h,
            flags: 0,
            frames,
        })
    }

    fn rejects(ms: &[Message]) -> Vec<Reject> {
        ms.iter()
            .filter_map(|m| match m {
                Message::Reject(r) => Some(*r),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn the_handshake_opens_a_session_and_refusals_say_why() {
        let mut rig = Rig::closed(Method::Async);
        let mine = rig.up().hello();
        assert_eq!(mine.protocol_version, VERSION);
        assert_eq!((mine.dof, mine.h, mine.s), (20, 24, 4));
        assert_eq!(
            (mine.frame_period_us, mine.servo_period_us),
            (100_000, 4_000)
        );
        // No session: nothing goes out but Hellos; Status and Telemetry are counted unsent.
        rig.tick();
        assert!(rig.io.sent.is_empty());
        assert!(rig.up().counters().no_session >= 2);
        assert!(!rig.up().has_session());
        // The policy's Hello: an offer, echoing its nonce, at the Hello's source.
        let d = rig.hello_datagram(rig.hello(NP));
        assert_eq!(rig.deliver(&d), Ok(Event::Hello(rig.hello(NP))));
        let answer = rig.replies();
        let [Message::Hello(offer)] = answer[..] else {
            panic!("{answer:?}");
        };
        assert_eq!(offer.echo, NP);
        assert_ne!(offer.nonce, NO_SESSION);
        assert_eq!(
            Hello {
                nonce: NO_SESSION,
                echo: NO_SESSION,
                ..offer
            },
            mine
        );
        // Repeated (the policy missed the answer): the same offer.
        rig.now += Duration::from_secs(1);
        assert!(rig.deliver(&d).is_ok());
        assert!(matches!(rig.replies()[..], [Message::Hello(h)] if h.nonce == offer.nonce));
        // Another robot, version or a zero nonce: refused, counted, answered with no
        // session offered; the offer stands.
        let others = [
            (
                Hello {
                    frame_period_us: 200_000,
                    ..rig.hello([2; 16])
                },
                RejectReason::WrongShape,
            ),
            (
                Hello {
                    servo_period_us: 2_000,
                    ..rig.hello([3; 16])
                },
                RejectReason::WrongShape,
            ),
            (
                Hello {
                    s: 5,
                    ..rig.hello([4; 16])
                },
                RejectReason::WrongShape,
            ),
            (
                Hello {
                    dof: 19,
                    ..rig.hello([5; 16])
                },
                RejectReason::WrongShape,
            ),
            (rig.hello(NO_SESSION), RejectReason::WrongShape),
            (
                Hello {
                    protocol_version: 2,
                    ..rig.hello([6; 16])
                },
                RejectReason::BadVersion,
            ),
        ];
        for (other, reason) in others {
            let e = rig.deliver(&rig.hello_datagram(other)).unwrap_err();
            assert_eq!(e.reason, reason, "{other:?}");
            assert!(e.answered && !e.fresh);
            assert_eq!(
                rig.replies(),
                [Message::Hello(Hello {
                    nonce: NO_SESSION,
                    echo: other.nonce,
                    ..mine
                })]
            );
        }
        assert_eq!(
            rig.up().counters().refused[RejectReason::WrongShape as usize],
            5
        );
        assert_eq!(
            rig.up().counters().refused[RejectReason::BadVersion as usize],
            1
        );
        // Two new offers 10 ms apart: the second Hello is not answered.
        assert!(rig.deliver(&rig.hello_datagram(rig.hello([8; 16]))).is_ok());
        rig.now += Duration::from_millis(10);
        assert!(rig.deliver(&rig.hello_datagram(rig.hello([9; 16]))).is_ok());
        assert_eq!(rig.replies().len(), 1);
        assert_eq!(rig.up().counters().hellos_suppressed, 1);
        // The policy takes the first offer up: the session opens with its first datagram.
        let keys = Initiator::new(Key::new(KEY), NP)
            .on_hello(&offer.echo, &offer.nonce)
            .unwrap()
            .unwrap();
        rig.policy_rx.open(keys.rx.clone());
        rig.policy = Sender::new(keys.tx.clone(), 1, 1);
        assert_eq!(rig.io.opened, 0);
        let d = rig.encode(&Message::TimeSyncRequest(TimeSyncRequest { t1_us: 77 }));
        assert_eq!(rig.deliver(&d[0]), Ok(Event::TimeSync));
        assert_eq!(rig.io.opened, 1);
        assert!(rig.up().has_session());
        let t = rig.now.as_micros();
        assert_eq!(
            rig.replies(),
            [Message::TimeSyncReply(TimeSyncReply {
                t1_us: 77,
                t2_us: t,
                t3_us: t
            })]
        );
        assert_eq!(
            rig.up().next_counter(),
            Some(2),
            "the session's counters start at 1"
        );
        let c = rig.up().counters();
        assert_eq!((c.sessions, c.hellos, c.time_syncs), (1, 3, 1));
        // The same Hello again, now the open session's: its nonce, nothing changes.
        assert!(rig.deliver(&rig.hello_datagram(rig.hello(NP))).is_ok());
        assert!(matches!(rig.replies()[..], [Message::Hello(h)] if h.nonce == offer.nonce));
        assert_eq!(rig.up().counters().sessions, 1);
    }

    #[test]
    fn reflected_datagrams_and_other_sessions_fail_the_mac() {
        let mut rig = Rig::new(Method::Async);
        let r = rig.next_request();
        let c = rig.encode(&chunk_for(&r, |d| r.state[d]));
        for d in &c {
            assert!(rig.deliver(d).is_ok());
        }
        assert_eq!(rig.ctl().scheduler().counters().executed, 1);
        for _ in 0..260 {
            rig.tick();
        }
        // Everything the controller sent, sent back to it: refused, never a sign of life,
        // never answered.
        let own = core::mem::take(&mut rig.io.sent);
        assert!(own.len() > 5);
        let mac_before = rig.up().link_counters().count(DecodeError::BadMac);
        for d in &own {
            let e = rig.deliver(d).unwrap_err();
            assert_eq!(e.reason, RejectReason::BadMac);
            assert!(!e.fresh && !e.answered);
        }
        assert!(rig.io.sent.is_empty());
        assert_eq!(
            rig.up().link_counters().count(DecodeError::BadMac) - mac_before,
            own.len() as u64
        );
        // The policy's recording replayed into another run of the controller (same key,
        // fresh entropy): its Hello gets an offer nobody takes up, the rest fails the MAC.
        let recording = rig.delivered.clone();
        let mut later = Rig::closed_with(Method::Async, 8);
        for d in &recording {
            match later.deliver(d) {
                Ok(Event::Hello(_)) => {}
                Err(e) => assert_eq!(e.reason, RejectReason::BadMac),
                Ok(other) => panic!("replay accepted: {other:?}"),
            }
        }
        assert_eq!(later.up().counters().sessions, 0);
        assert_eq!(later.ctl().scheduler().counters().received, 0);
        assert_eq!(later.io.opened, 0);
    }

    #[test]
    fn request_goes_out_fragmented_and_its_chunk_becomes_the_plan() {
        let mut rig = Rig::new(Method::Train);
        let status = rig
            .replies()
            .into_iter()
            .find(|m| matches!(m, Message::Status(_)));
        assert!(status.is_none(), "nothing sent before the first poll");
        let r = rig.next_request();
        assert_eq!(r.method, seam_link_protocol::Method::Train);
        assert_eq!((r.h, r.s, r.d_est), (24, 4, 8));
        assert_eq!(r.state.len(), 20);
        assert_eq!(r.weights.len(), 24, "train sends its step weights");
        assert_eq!(rig.up().counters().requests_sent, 1);
        let c = chunk_for(&r, |d| r.state[d]);
        let dgs = rig.encode(&c);
        assert_eq!(dgs.len(), 2, "a 24 × 20 chunk takes two datagrams");
        assert_eq!(rig.deliver(&dgs[1]), Ok(Event::Fragment));
        assert!(matches!(rig.deliver(&dgs[0]), Ok(Event::Chunk(_))));
        assert_eq!(rig.ctl().scheduler().counters().executed, 1);
        assert!(rig.ctl().scheduler().plan().is_some());
        // The periodic Status reflects it.
        let st = rig.up().status(rig.now, rig.ctl());
        assert_eq!(st.counters.requests_sent, 1);
        assert_eq!(st.counters.chunks_executed, 1);
        // The handshake's Hello and time-sync request, then the chunk's two fragments.
        assert_eq!(st.counters.messages, 3);
        assert_eq!(st.counters.datagrams_accepted, 4);
        assert_eq!(st.t_us, rig.now.as_micros());
    }

    #[test]
    fn status_is_sent_at_start_and_every_period() {
        let mut rig = Rig::new(Method::Async);
        let mut statuses = Vec::new();
        for _ in 0..(3 * 250 + 1) {
            rig.tick();
            for m in rig.replies() {
                if let Message::Status(s) = m {
                    statuses.push(s);
                }
            }
        }
        // Ticks at 0, 1, 2 and 3 s after start.
        assert_eq!(statuses.len(), 4);
        assert_eq!(statuses[0].t_us, 1_000_000);
        assert_eq!(statuses[3].t_us, 4_000_000);
        let last = statuses[3];
        assert_eq!(last.state, RunState::Holding);
        assert_eq!(
            last.counters.requests_sent,
            rig.up().counters().requests_sent
        );
        assert!(last.counters.requests_sent > 0);
        rig.node.set_servo_overruns(3);
        assert_eq!(
            rig.up().status(rig.now, rig.ctl()).counters.servo_overruns,
            3
        );
    }

    #[test]
    fn telemetry_is_sent_every_frame_with_the_delay_and_tracking_error() {
        let mut rig = Rig::new(Method::Async);
        let mut seen = Vec::new();
        for _ in 0..250 {
            rig.tick();
            for m in rig.replies() {
                if let Message::Telemetry(t) = m {
                    seen.push(t);
                }
            }
        }
        // Ticks at 0, 0.1, ..., 0.9 s after start (250 ticks = 1 s at 250 Hz).
        assert_eq!(seen.len(), 10);
        assert_eq!(seen[1].t_us - seen[0].t_us, 100_000);
        assert_eq!(rig.up().counters().telemetry_sent, 10);
        let last = seen[9];
        assert_eq!(
            usize::from(last.d_est),
            rig.ctl().scheduler().delay().d_est()
        );
        assert!(last.tracking_error_max.is_finite() && last.tracking_error_max >= 0.0);
        rig.node.set_servo_overruns(7);
        assert_eq!(rig.up().telemetry(rig.now, rig.ctl()).servo_overruns, 7);
    }

    /// Every reason a datagram or message can be refused for: counted once, answered with
    /// that reason when (and only when) the sender is authenticated, and nothing of it
    /// becomes the plan.
    #[test]
    fn every_reject_reason_is_answered_and_counted() {
        use RejectReason as R;
        let mut rig = Rig::new(Method::Async);
        let r = rig.next_request();
        let key = rig.tx_key();
        // A hand-built authenticated datagram: header, body, MAC.
        let signed = |sender: u8, counter: u64, kind: u8, body: &[u8]| {
            let mut d = std::vec![0x53, VERSION, kind, sender];
            d.extend_from_slice(&counter.to_le_bytes());
            d.extend_from_slice(&[0, 1]);
            d.extend_from_slice(&(body.len() as u16).to_le_bytes());
            d.extend_from_slice(body);
            let tag = key.tag(&d);
            d.extend_from_slice(&tag);
            d
        };
        // Set-up: counter 2 from the policy (1 opened the session), three more senders fill
        // the receiver's four replay windows, and fragment 0 of a chunk with base counter
        // 500.
        let good = rig.encode(&Message::TimeSyncRequest(TimeSyncRequest { t1_us: 1 }));
        let good = good[0].clone();
        assert_eq!(rig.deliver(&good), Ok(Event::TimeSync));
        for sender in 2..=4u8 {
            assert_eq!(
                rig.deliver(&signed(sender, 1, 4, &[1])),
                Ok(Event::TimeSync)
            );
        }
        let answer = chunk_for(&r, |d| r.state[d]);
        let long = encode_with(&mut Sender::new(rig.tx_key(), 1, 500), &answer);
        let mut longer = r.clone();
        longer.h = 30;
        let other = encode_with(
            &mut Sender::new(rig.tx_key(), 1, 500),
            &chunk_for(&longer, |d| r.state[d]),
        );
        assert_eq!(rig.deliver(&long[0]), Ok(Event::Fragment));
        let _ = rig.replies();

        // (reason, fragments to deliver first, the refused datagram, authenticated)
        type Case = (RejectReason, Vec<Vec<u8>>, Vec<u8>, bool);
        let mut cases: Vec<Case> = Vec::new();
        let mutated = |i: usize, v: u8| {
            let mut d = good.clone();
            d[i] = v;
            d
        };
        cases.push((R::Truncated, std::vec![], good[..20].to_vec(), false));
        cases.push((R::Oversized, std::vec![], std::vec![0x53; 1500], false));
        cases.push((R::BadMagic, std::vec![], mutated(0, 0), false));
        cases.push((R::BadVersion, std::vec![], mutated(1, VERSION + 1), false));
        cases.push((R::UnknownKind, std::vec![], mutated(2, 99), false));
        cases.push((R::BadFragment, std::vec![], mutated(13, 2), false));
        let last = good.len() - 1;
        cases.push((R::BadMac, std::vec![], mutated(last, good[last] ^ 1), false));
        cases.push((R::Duplicate, std::vec![], long[0].clone(), true));
        cases.push((R::TooOld, std::vec![], good.clone(), true));
        cases.push((R::TooManySenders, std::vec![], signed(9, 1, 4, &[1]), true));
        cases.push((R::FragmentMismatch, std::vec![], other[1].clone(), true));
        cases.push((R::Malformed, std::vec![], signed(1, 600, 4, &[0x80]), true));
        let mut s = Sender::new(rig.tx_key(), 1, 700);
        let mut chunk_case = |reason, m: &Message| {
            let d = encode_with(&mut s, m);
            assert_eq!(d.len(), 2);
            (reason, std::vec![d[0].clone()], d[1].clone(), true)
        };
        let mut wrong = answer.clone();
        if let Message::Chunk(c) = &mut wrong {
            c.dof = 19;
            c.frames.truncate(19 * 24);
        }
        cases.push(chunk_case(R::WrongShape, &wrong));
        cases.push(chunk_case(R::NonFinite, &chunk_for(&r, |_| f32::NAN)));
        cases.push(chunk_case(R::OutOfLimits, &chunk_for(&r, |_| 100.0)));
        let mut future = answer.clone();
        if let Message::Chunk(c) = &mut future {
            c.t_obs_us = rig.now.as_micros() + 10_000_000;
        }
        cases.push(chunk_case(R::FromFuture, &future));
        let mut unknown = answer.clone();
        if let Message::Chunk(c) = &mut unknown {
            c.request_id = 999_999;
        }
        cases.push(chunk_case(R::UnknownRequest, &unknown));
        // The genuine answer, last and 2.1 s after its observation (k = 21 ≥ H − s).
        cases.push(chunk_case(R::Stale, &answer));
        let t_stale = Instant::from_micros(r.t_obs_us) + Duration::from_millis(2_100);

        let mut seen = [0u32; REJECT_REASONS];
        for (reason, before, d, authenticated) in &cases {
            if *reason == R::Stale {
                rig.now = t_stale;
            }
            for f in before {
                assert_eq!(rig.deliver(f), Ok(Event::Fragment), "{reason:?}");
            }
            let e = rig.deliver(d).unwrap_err();
            assert_eq!(e.reason, *reason);
            assert_eq!(e.answered, *authenticated, "{reason:?}");
            seen[*reason as usize] += 1;
            let got = rejects(&rig.replies());
            if *authenticated {
                assert_eq!(got.len(), 1, "{reason:?}");
                assert_eq!(got[0].reason, *reason);
            } else {
                assert!(got.is_empty(), "{reason:?} answered");
            }
            if matches!(reason, R::Stale | R::FromFuture) {
                assert_eq!(got[0].request_id, r.request_id);
            }
        }
        assert_eq!(seen.iter().filter(|n| **n == 1).count(), REJECT_REASONS);
        let st = rig.up().status(rig.now, rig.ctl());
        assert_eq!(st.counters.dropped, seen, "every refusal counted once");
        assert_eq!(st.counters.rejects_sent, 11);
        assert_eq!(st.counters.chunks_stale, 1);
        assert_eq!(st.counters.chunks_rejected, 2, "future and unknown request");
        assert_eq!(rig.up().counters().chunks, 3, "offered to the scheduler");
        assert_eq!(
            rig.up().counters().chunks_invalid,
            3,
            "shape, non-finite, limits"
        );
        assert_eq!(rig.ctl().scheduler().counters().executed, 0);
        assert!(
            rig.ctl().scheduler().plan().is_none(),
            "nothing became the plan"
        );
    }

    #[test]
    fn rejects_are_rate_limited_per_reason() {
        let mut rig = Rig::new(Method::Async);
        let key = rig.tx_key();
        let malformed = |counter: u64| {
            let mut d = std::vec![0x53, VERSION, 4, 1];
            d.extend_from_slice(&counter.to_le_bytes());
            d.extend_from_slice(&[0, 1, 1, 0, 0x80]);
            let tag = key.tag(&d);
            d.extend_from_slice(&tag);
            d
        };
        assert!(rig.deliver(&malformed(11)).unwrap_err().answered);
        rig.now += Duration::from_millis(50);
        let e = rig.deliver(&malformed(12)).unwrap_err();
        assert!(!e.answered && e.fresh);
        rig.now += Duration::from_millis(60);
        assert!(rig.deliver(&malformed(13)).unwrap_err().answered);
        let c = rig.up().counters();
        assert_eq!((c.rejects_sent, c.rejects_suppressed), (2, 1));
        assert_eq!(
            rig.up().link_counters().count(DecodeError::Malformed),
            3,
            "suppressed answers are still counted"
        );
    }
}
