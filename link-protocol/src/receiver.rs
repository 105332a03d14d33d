//! Decoding and checking received datagrams.
//!
//! Order of checks, each failure with its own [`DecodeError`] and counter:
//! length → header (magic, version, kind, fragment fields) → payload length → MAC
//! (constant time) → replay window → reassembly → body (postcard) → shape → values.
//! The replay window advances only once the MAC verified, so forged datagrams cannot
//! move it. A chunk's shape and values are checked by [`LinkConfig::check_chunk`], once:
//! [`Receiver::receive_checked`] delivers it as the [`ValidChunk`] that check made.
//!
//! A Hello is verified with the static hello key of the peer's direction and skips the
//! replay window (its freshness is its nonce); every other kind with the key of the open
//! session, or of a session offered to the peer ([`Receiver::offer`]): the first datagram
//! that verifies under an offered key opens that session ([`Receiver::opened`]), with
//! fresh replay windows and reassembly buffers.

use seam_hal::Instant;

use crate::fragment::{FragmentError, Reassembler};
use crate::header::{Header, HeaderError, Kind, HEADER_LEN};
use crate::mac::{Key, MAC_LEN};
pub use crate::message::DecodeError;
use crate::message::{BodyError, Message, Reject, DECODE_ERRORS};
use crate::replay::{ReplayError, ReplayTable};
use crate::session::CANDIDATES;
use crate::validate::{LinkConfig, ValidChunk, ValidationError};
use crate::MAX_DATAGRAM;

/// Sender ids a [`Receiver`] keeps replay windows for.
pub const MAX_SENDERS: usize = 4;
/// Fragmented messages a [`Receiver`] reassembles at once.
pub const REASSEMBLY_SLOTS: usize = 2;

impl From<HeaderError> for DecodeError {
    fn from(e: HeaderError) -> Self {
        match e {
            HeaderError::Truncated => DecodeError::Truncated,
            HeaderError::BadMagic => DecodeError::BadMagic,
            HeaderError::BadVersion => DecodeError::BadVersion,
            HeaderError::UnknownKind => DecodeError::UnknownKind,
            HeaderError::BadFragment => DecodeError::BadFragment,
        }
    }
}

impl From<ReplayError> for DecodeError {
    fn from(e: ReplayError) -> Self {
        match e {
            ReplayError::Duplicate => DecodeError::Duplicate,
            ReplayError::TooOld => DecodeError::TooOld,
            ReplayError::TooManySenders => DecodeError::TooManySenders,
        }
    }
}

impl From<FragmentError> for DecodeError {
    fn from(_: FragmentError) -> Self {
        DecodeError::FragmentMismatch
    }
}

impl From<BodyError> for DecodeError {
    fn from(_: BodyError) -> Self {
        DecodeError::Malformed
    }
}

impl From<ValidationError> for DecodeError {
    fn from(e: ValidationError) -> Self {
        match e {
            ValidationError::WrongShape => DecodeError::WrongShape,
            ValidationError::NonFinite => DecodeError::NonFinite,
            ValidationError::OutOfLimits => DecodeError::OutOfLimits,
        }
    }
}

/// Counts per outcome.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LinkCounters {
    /// Datagrams that passed MAC and replay checks.
    pub datagrams_accepted: u64,
    /// Messages delivered.
    pub messages: u64,
    /// Fragmented messages dropped incomplete (timeout or eviction).
    pub incomplete_dropped: u64,
    /// Drops per [`DecodeError`], indexed as [`DecodeError::ALL`].
    pub dropped: [u64; DECODE_ERRORS],
}

impl LinkCounters {
    /// Drops counted for `e`.
    #[must_use]
    pub fn count(&self, e: DecodeError) -> u64 {
        self.dropped.get(e as usize).copied().unwrap_or(0)
    }

    /// Drops per [`RejectReason`](crate::message::RejectReason) (indexed by its wire
    /// number): each [`DecodeError`] counted under the reason it is told as.
    #[must_use]
    pub fn by_reason(&self) -> [u64; crate::message::REJECT_REASONS] {
        let mut out = [0u64; crate::message::REJECT_REASONS];
        for e in DecodeError::ALL {
            if let Some(o) = out.get_mut(e.reason() as usize) {
                *o = o.saturating_add(self.count(e));
            }
        }
        out
    }

    /// All drops, whatever the reason (incomplete messages not included).
    #[must_use]
    pub fn total_dropped(&self) -> u64 {
        self.dropped.iter().fold(0u64, |a, b| a.saturating_add(*b))
    }

    fn record(&mut self, e: DecodeError) {
        if let Some(c) = self.dropped.get_mut(e as usize) {
            *c = c.saturating_add(1);
        }
    }
}

/// A message that passed every check.
#[derive(Clone, Debug, PartialEq)]
pub struct Received {
    /// Header of the datagram that completed the message (for a fragmented message, its
    /// last-arriving fragment).
    pub header: Header,
    /// The message.
    pub message: Message,
}

/// A message that passed every check, a chunk as the [`ValidChunk`] its check made.
#[allow(clippy::large_enum_variant)] // no allocator: held by value, as `Message` is
#[derive(Clone, Debug, PartialEq)]
pub enum Checked {
    /// A chunk.
    Chunk {
        /// Header of the datagram that completed it.
        header: Header,
        /// The chunk, checked.
        chunk: ValidChunk,
    },
    /// Any other message.
    Message(Received),
}

impl Checked {
    /// Header of the datagram that completed the message.
    #[must_use]
    pub const fn header(&self) -> &Header {
        match self {
            Checked::Chunk { header, .. } | Checked::Message(Received { header, .. }) => header,
        }
    }

    /// The message as [`Receiver::receive`] delivers it.
    #[must_use]
    pub fn into_received(self) -> Received {
        match self {
            Checked::Chunk { header, chunk } => Received {
                header,
                message: Message::Chunk(chunk.into_chunk()),
            },
            Checked::Message(r) => r,
        }
    }
}

/// The receiving side: keys, replay windows, reassembly, configuration and counters.
pub struct Receiver {
    hello_key: Key,
    session: Option<Key>,
    offers: [Option<Key>; CANDIDATES],
    opened: Option<usize>,
    config: LinkConfig,
    replay: ReplayTable<MAX_SENDERS>,
    reassembly: Reassembler<REASSEMBLY_SLOTS>,
    counters: LinkCounters,
    last_reject: Option<Reject>,
    pending_request_id: Option<u32>,
    refused_kind: Option<Kind>,
}

impl Receiver {
    /// A receiver checking against `config` that verifies Hellos with `hello_key` (the
    /// peer's, [`crate::session::hello_key`]); no session is open yet.
    #[must_use]
    pub fn new(hello_key: Key, config: LinkConfig) -> Self {
        Receiver {
            hello_key,
            session: None,
            offers: [None, None, None, None],
            opened: None,
            config,
            replay: ReplayTable::new(),
            reassembly: Reassembler::new(),
            counters: LinkCounters::default(),
            last_reject: None,
            pending_request_id: None,
            refused_kind: None,
        }
    }

    /// This receiver with a session open under `key` (the peer's session key).
    #[must_use]
    pub fn with_session(mut self, key: Key) -> Self {
        self.open(key);
        self
    }

    /// Opens a session under `key` (the peer's session key): offers are withdrawn, the
    /// replay windows and the reassembly buffers start afresh (counters restart per
    /// session; a message in progress is dropped, counted as incomplete).
    pub fn open(&mut self, key: Key) {
        self.session = Some(key);
        self.offers = [None, None, None, None];
        self.replay = ReplayTable::new();
        self.reassembly.clear();
        self.counters.incomplete_dropped = self.reassembly.dropped();
    }

    /// Closes the session: until another opens, only Hellos verify.
    pub fn close(&mut self) {
        self.session = None;
        self.offers = [None, None, None, None];
    }

    /// Offers a session in `slot` (`< CANDIDATES`): datagrams the open session's key does
    /// not verify are tried under `key`, and the first that verifies opens it.
    pub fn offer(&mut self, slot: usize, key: Key) {
        if let Some(o) = self.offers.get_mut(slot) {
            *o = Some(key);
        }
    }

    /// `true` while a session is open.
    #[must_use]
    pub const fn has_session(&self) -> bool {
        self.session.is_some()
    }

    /// The slot of the offer the last datagram opened, if it opened one (whatever became
    /// of its message afterwards).
    #[must_use]
    pub const fn opened(&self) -> Option<usize> {
        self.opened
    }

    /// Counters so far.
    #[must_use]
    pub fn counters(&self) -> &LinkCounters {
        &self.counters
    }

    /// The configuration in force.
    #[must_use]
    pub fn config(&self) -> &LinkConfig {
        &self.config
    }

    /// A [`Reject`] to answer the last dropped datagram with, if it came from an
    /// authenticated peer (its MAC verified); `None` for unauthenticated garbage, which is
    /// never answered.
    #[must_use]
    pub fn last_reject(&self) -> Option<Reject> {
        self.last_reject
    }

    /// The kind of the last message that decoded but failed validation (shape, finite
    /// values, limits), or `None` if the last datagram failed earlier or passed.
    #[must_use]
    pub fn last_refused_kind(&self) -> Option<Kind> {
        self.refused_kind
    }

    /// Drops partly reassembled messages older than the reassembly timeout.
    pub fn poll(&mut self, now: Instant) {
        self.reassembly.expire(now, self.config.reassembly_timeout);
        self.counters.incomplete_dropped = self.reassembly.dropped();
    }

    /// Checks one datagram received at `now`. `Ok(None)`: an authenticated fragment of a
    /// message not yet complete.
    pub fn receive(
        &mut self,
        now: Instant,
        datagram: &[u8],
    ) -> Result<Option<Received>, DecodeError> {
        self.receive_checked(now, datagram)
            .map(|m| m.map(Checked::into_received))
    }

    /// [`Receiver::receive`], a chunk delivered as the [`ValidChunk`] its check made (the
    /// same checks, counters and Rejects).
    pub fn receive_checked(
        &mut self,
        now: Instant,
        datagram: &[u8],
    ) -> Result<Option<Checked>, DecodeError> {
        self.poll(now);
        self.last_reject = None;
        self.pending_request_id = None;
        self.refused_kind = None;
        self.opened = None;
        let mut authenticated: Option<Header> = None;
        let result = self.receive_inner(now, datagram, &mut authenticated);
        self.counters.incomplete_dropped = self.reassembly.dropped();
        match &result {
            Ok(Some(_)) => self.counters.messages = self.counters.messages.saturating_add(1),
            Ok(None) => {}
            Err(e) => {
                self.counters.record(*e);
                if let Some(h) = authenticated {
                    self.last_reject = Some(Reject {
                        reason: e.reason(),
                        counter: h.counter,
                        request_id: self.pending_request_id.unwrap_or(0),
                    });
                }
            }
        }
        result
    }

    fn receive_inner(
        &mut self,
        now: Instant,
        datagram: &[u8],
        authenticated: &mut Option<Header>,
    ) -> Result<Option<Checked>, DecodeError> {
        if datagram.len() < HEADER_LEN + MAC_LEN {
            return Err(DecodeError::Truncated);
        }
        if datagram.len() > MAX_DATAGRAM {
            return Err(DecodeError::Oversized);
        }
        let header = Header::parse(datagram)?;
        if header.kind == Kind::Hello && header.fragment_count != 1 {
            return Err(DecodeError::BadFragment);
        }
        let payload_len = datagram.len() - HEADER_LEN - MAC_LEN;
        let expected = header.payload_len();
        if payload_len < expected {
            return Err(DecodeError::Truncated);
        }
        if payload_len > expected {
            return Err(DecodeError::Oversized);
        }
        let (signed, tag) = datagram.split_at(HEADER_LEN + payload_len);
        let payload = signed.get(HEADER_LEN..).unwrap_or(&[]);
        if header.kind == Kind::Hello {
            return self.hello(header, signed, tag, payload).map(Some);
        }
        if !self.session.as_ref().is_some_and(|k| k.verify(signed, tag)) {
            let slot = self
                .offers
                .iter()
                .position(|o| o.as_ref().is_some_and(|k| k.verify(signed, tag)));
            match slot.and_then(|i| {
                self.offers
                    .get_mut(i)
                    .and_then(Option::take)
                    .map(|k| (i, k))
            }) {
                Some((i, key)) => {
                    self.open(key);
                    self.opened = Some(i);
                }
                None => return Err(DecodeError::BadMac),
            }
        }
        *authenticated = Some(header);
        self.replay.accept(header.sender, header.counter)?;
        self.counters.datagrams_accepted = self.counters.datagrams_accepted.saturating_add(1);
        let message = if header.fragment_count == 1 {
            Message::decode_body(header.kind, payload)?
        } else {
            match self.reassembly.insert(now, &header, payload)? {
                None => return Ok(None),
                Some((kind, body)) => Message::decode_body(kind, body)?,
            }
        };
        self.check(header, message).map(Some)
    }

    /// A Hello: one fragment, the hello key, no replay window (its nonces make it fresh),
    /// never answered with a Reject (it is outside any session).
    fn hello(
        &mut self,
        header: Header,
        signed: &[u8],
        tag: &[u8],
        payload: &[u8],
    ) -> Result<Checked, DecodeError> {
        if !self.hello_key.verify(signed, tag) {
            return Err(DecodeError::BadMac);
        }
        self.counters.datagrams_accepted = self.counters.datagrams_accepted.saturating_add(1);
        let message = Message::decode_body(Kind::Hello, payload)?;
        self.check(header, message)
    }

    /// Shape and values: a chunk by [`LinkConfig::check_chunk`], any other message by
    /// [`LinkConfig::validate`].
    fn check(&mut self, header: Header, message: Message) -> Result<Checked, DecodeError> {
        let (request_id, kind) = (message.request_id(), message.kind());
        let checked = match message {
            Message::Chunk(c) => match self.config.check_chunk(c) {
                Ok(chunk) => Ok(Checked::Chunk { header, chunk }),
                Err(e) => Err(e.error()),
            },
            message => match self.config.validate(&message) {
                Ok(()) => Ok(Checked::Message(Received { header, message })),
                Err(e) => Err(e),
            },
        };
        checked.map_err(|e| {
            self.pending_request_id = request_id;
            self.refused_kind = Some(kind);
            e.into()
        })
    }
}
