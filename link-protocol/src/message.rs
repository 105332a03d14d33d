//! The messages and their postcard bodies.
//!
//! A body is the postcard encoding of one of the structs below; its kind travels in the
//! header, so a body carries no enum tag of its own. Field order on the wire is the
//! declaration order here (see `docs/protocol.md`).

use heapless::Vec;
use serde::{Deserialize, Serialize};

use crate::header::Kind;
pub use crate::method::Method;
use crate::{MAX_DOF, MAX_H, MAX_PLAN};

/// The handshake: version, robot configuration and the two nonces (`docs/protocol.md`,
/// section 13). Authenticated with the static hello key of its direction; never replay
/// checked, its freshness is the nonces'.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Hello {
    /// Protocol version of the sender ([`crate::VERSION`]).
    pub protocol_version: u8,
    /// Robot degrees of freedom.
    pub dof: u8,
    /// Frames per chunk.
    pub h: u8,
    /// Execution horizon in frames.
    pub s: u8,
    /// Frame period Δ in µs.
    pub frame_period_us: u32,
    /// Servo period δ in µs.
    pub servo_period_us: u32,
    /// The sender's handshake nonce: the policy's for this attempt, or the controller's
    /// for the session it offers ([`crate::session::NO_SESSION`] if it offers none).
    pub nonce: crate::session::Nonce,
    /// The controller's Hello: the policy nonce it answers. The policy's: zeros.
    pub echo: crate::session::Nonce,
}

/// Controller → policy: predict a chunk from this observation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct InferenceRequest {
    /// Request id, echoed by the chunk.
    pub request_id: u32,
    /// Observation time in the controller's clock, µs.
    pub t_obs_us: u64,
    /// Delay in frames the controller plans with.
    pub d_est: u8,
    /// Execution horizon in frames.
    pub s: u8,
    /// Frames per chunk.
    pub h: u8,
    /// Method in force.
    pub method: Method,
    /// Robot state: one position per DoF.
    pub state: Vec<f32, MAX_DOF>,
    /// Committed plan over the new chunk's first frames, frame-major
    /// (`plan[j·dof + i]`), at most `h − s` frames; empty when the method needs none.
    pub plan: Vec<f32, MAX_PLAN>,
    /// Weight per frame of the new chunk (`h` values in `[0, 1]`), or empty with an empty plan.
    pub weights: Vec<f32, MAX_H>,
}

impl InferenceRequest {
    /// Number of frames in the committed plan (0 if the state is empty).
    #[must_use]
    pub fn plan_frames(&self) -> usize {
        self.plan.len().checked_div(self.state.len()).unwrap_or(0)
    }
}

/// Policy → controller: the predicted chunk.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Chunk {
    /// Id of the request this answers.
    pub request_id: u32,
    /// Observation time in the controller's clock, µs (copied from the request).
    pub t_obs_us: u64,
    /// Degrees of freedom per frame.
    pub dof: u8,
    /// Number of frames.
    pub h: u8,
    /// Flag bits ([`Chunk::DIVERGED`]); every other bit is reserved and must be 0.
    pub flags: u8,
    /// `h × dof` positions, frame-major (`frames[j·dof + i]` is DoF i at frame j).
    pub frames: Vec<f32, MAX_PLAN>,
}

impl Chunk {
    /// Flag bit 0: the policy found the committed plan implausible under the new
    /// observation and sampled this chunk without it (`docs/design.md`, "Divergence").
    pub const DIVERGED: u8 = 0x01;
    /// The flag bits a sender may set.
    pub const KNOWN_FLAGS: u8 = Chunk::DIVERGED;

    /// `true` if the chunk is marked [`Chunk::DIVERGED`].
    #[must_use]
    pub const fn diverged(&self) -> bool {
        self.flags & Chunk::DIVERGED != 0
    }

    /// Frame `j` as a slice of `dof` positions, or `None` if out of range.
    #[must_use]
    pub fn frame(&self, j: usize) -> Option<&[f32]> {
        let dof = usize::from(self.dof);
        let start = j.checked_mul(dof)?;
        self.frames.get(start..start.checked_add(dof)?)
    }
}

/// First half of a clock-sync exchange.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct TimeSyncRequest {
    /// Requester's clock when sending, µs.
    pub t1_us: u64,
}

/// Second half of a clock-sync exchange.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct TimeSyncReply {
    /// Echo of the request's `t1`.
    pub t1_us: u64,
    /// Responder's clock on receiving the request, µs.
    pub t2_us: u64,
    /// Responder's clock on sending this reply, µs.
    pub t3_us: u64,
}

/// Coarse state of the sender.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum RunState {
    /// Started, not executing.
    Idle,
    /// Executing chunks.
    Running,
    /// Holding position (no fresh chunk).
    Holding,
    /// A fault stopped execution.
    Fault,
    /// The emergency stop is asserted.
    EStop,
}

/// Number of [`RejectReason`]s: the length of [`StatusCounters::dropped`].
pub const REJECT_REASONS: usize = 18;

/// Counters carried by [`Status`]. All saturate at `u32::MAX`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct StatusCounters {
    /// Inference requests sent.
    pub requests_sent: u32,
    /// Chunks that passed the link and were offered to the scheduler.
    pub chunks_received: u32,
    /// Chunks that became the plan.
    pub chunks_executed: u32,
    /// Chunks discarded as stale (too late, too old, or overtaken by a newer chunk).
    pub chunks_stale: u32,
    /// Chunks not executed because they answer a request committed to a plan no longer in
    /// force while one committed to the plan in force is on its way (policy-side methods).
    pub chunks_skipped: u32,
    /// Chunks refused by the scheduler (future observation time, unknown request); shape
    /// and values are the link's to refuse, once, before a chunk is offered.
    pub chunks_rejected: u32,
    /// Requests given up unanswered.
    pub requests_lost: u32,
    /// Plan ran out while running.
    pub underruns: u32,
    /// Upstream silent past the timeout.
    pub timeouts: u32,
    /// Faults latched (drive fault, EMCY, lost heartbeat, e-stop).
    pub faults: u32,
    /// Emergency stops.
    pub estops: u32,
    /// Servo ticks that overran their period (measured by the real-time loop).
    pub servo_overruns: u32,
    /// Datagrams that passed the MAC and the replay window.
    pub datagrams_accepted: u32,
    /// Messages delivered by the link.
    pub messages: u32,
    /// Fragmented messages dropped incomplete.
    pub incomplete_dropped: u32,
    /// [`Reject`] messages sent.
    pub rejects_sent: u32,
    /// Rejects not sent because of the rate limit.
    pub rejects_suppressed: u32,
    /// [`Reject`] messages received from the peer.
    pub rejects_received: u32,
    /// Refusals per [`RejectReason`] (indexed by its wire number): drops by the link
    /// (0–14) and refusals of chunks by the scheduler (15–17).
    pub dropped: [u32; REJECT_REASONS],
}

impl StatusCounters {
    /// Refusals counted for `reason`.
    #[must_use]
    pub fn dropped_for(&self, reason: RejectReason) -> u32 {
        self.dropped.get(reason as usize).copied().unwrap_or(0)
    }
}

/// State and counters, sent periodically.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Status {
    /// Coarse state.
    pub state: RunState,
    /// Sender's clock when the status was made, µs.
    pub t_us: u64,
    /// Counters since start.
    pub counters: StatusCounters,
}

/// A few figures from the control loop.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Telemetry {
    /// Sender's clock, µs.
    pub t_us: u64,
    /// Delay in frames in force.
    pub d_est: u8,
    /// Median measured delay, frames.
    pub d_median: f32,
    /// 95th percentile of the measured delay, frames.
    pub d_p95: f32,
    /// Largest tracking error over the last frame, in position units.
    pub tracking_error_max: f32,
    /// Servo ticks that overran their period.
    pub servo_overruns: u32,
}

/// Declares [`RejectReason`] and [`DecodeError`](crate::receiver::DecodeError) from one
/// table, so that they cannot drift apart: the reasons a receiver drops a datagram for
/// (`docs/protocol.md` section 10, in check order), each a `DecodeError` and the
/// `RejectReason` of the same name and wire number, with its meaning and the `DecodeError`'s
/// text; then the reasons only the controller's scheduler refuses a chunk for.
macro_rules! reasons {
    (
        receiver: { $($(#[doc = $doc:tt])+ $name:ident => $text:tt,)+ }
        scheduler: { $($(#[doc = $sdoc:tt])+ $sname:ident,)+ }
    ) => {
        /// Why a datagram or message was refused.
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
        pub enum RejectReason {
            $($(#[doc = $doc])+ $name,)+
            $($(#[doc = $sdoc])+ $sname,)+
        }

        impl RejectReason {
            /// Every reason, in wire order (index = wire number).
            pub const ALL: [RejectReason; REJECT_REASONS] =
                [$(RejectReason::$name,)+ $(RejectReason::$sname,)+];

            /// Short name (the variant's).
            #[must_use]
            pub const fn as_str(self) -> &'static str {
                match self {
                    $(RejectReason::$name => stringify!($name),)+
                    $(RejectReason::$sname => stringify!($sname),)+
                }
            }
        }

        /// Why the receiver dropped a datagram: the [`RejectReason`] of the same name.
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
        pub enum DecodeError {
            $($(#[doc = $doc])+ $name,)+
        }

        impl DecodeError {
            /// All variants, in check order.
            pub const ALL: [DecodeError; DECODE_ERRORS] = [$(DecodeError::$name),+];

            /// The reason to tell the peer.
            #[must_use]
            pub const fn reason(self) -> RejectReason {
                match self {
                    $(DecodeError::$name => RejectReason::$name,)+
                }
            }
        }

        impl core::fmt::Display for DecodeError {
            fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
                f.write_str(match self {
                    $(DecodeError::$name => $text,)+
                })
            }
        }

        impl core::error::Error for DecodeError {}
    };
}

/// Number of [`DecodeError`]s: the reasons a receiver finds, the first of [`RejectReason`].
pub const DECODE_ERRORS: usize = 15;

reasons! {
    receiver: {
        /// Shorter than header and MAC, or than the header declares.
        Truncated => "datagram truncated",
        /// Longer than [`MAX_DATAGRAM`](crate::MAX_DATAGRAM) or than the header declares.
        Oversized => "datagram oversized",
        /// Byte 0 is not the magic byte.
        BadMagic => "bad magic byte",
        /// Unsupported protocol version.
        BadVersion => "unsupported protocol version",
        /// Unknown message kind.
        UnknownKind => "unknown message kind",
        /// Fragment index, count and body length are inconsistent.
        BadFragment => "inconsistent fragment fields",
        /// The MAC did not verify (under the hello key for a Hello; under the open or an
        /// offered session's key otherwise).
        BadMac => "MAC did not verify",
        /// Authenticated, but the counter was already accepted (duplicate or replay inside
        /// the window).
        Duplicate => "duplicate counter",
        /// Authenticated, but the counter is older than the replay window (replay, or
        /// reordering by 64 or more).
        TooOld => "counter older than the replay window",
        /// Authenticated, but no replay window is free for this sender id.
        TooManySenders => "too many senders",
        /// A fragment disagrees with the message reassembled under its base counter.
        FragmentMismatch => "fragment mismatch",
        /// The body does not decode, or bytes are left over.
        Malformed => "malformed body",
        /// DoF, H or counts do not match the configuration.
        WrongShape => "wrong shape",
        /// A value is NaN or infinite.
        NonFinite => "non-finite value",
        /// A value is outside its limits.
        OutOfLimits => "value out of limits",
    }
    scheduler: {
        /// The chunk arrived too late to execute.
        Stale,
        /// The chunk's observation time lies in the future.
        FromFuture,
        /// The chunk answers no outstanding request.
        UnknownRequest,
    }
}

impl core::fmt::Display for RejectReason {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Tells the peer a datagram or message was dropped, and why.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Reject {
    /// Why.
    pub reason: RejectReason,
    /// Counter of the offending datagram (0 if unknown).
    pub counter: u64,
    /// Request id of the offending message (0 if none).
    pub request_id: u32,
}

/// Any message.
#[allow(clippy::large_enum_variant)] // no allocator: variants are held by value on purpose
#[derive(Clone, Debug, PartialEq)]
pub enum Message {
    /// See [`Hello`].
    Hello(Hello),
    /// See [`InferenceRequest`].
    InferenceRequest(InferenceRequest),
    /// See [`Chunk`].
    Chunk(Chunk),
    /// See [`TimeSyncRequest`].
    TimeSyncRequest(TimeSyncRequest),
    /// See [`TimeSyncReply`].
    TimeSyncReply(TimeSyncReply),
    /// See [`Status`].
    Status(Status),
    /// See [`Telemetry`].
    Telemetry(Telemetry),
    /// See [`Reject`].
    Reject(Reject),
}

impl Message {
    /// The header kind of this message.
    #[must_use]
    pub fn kind(&self) -> Kind {
        match self {
            Message::Hello(_) => Kind::Hello,
            Message::InferenceRequest(_) => Kind::InferenceRequest,
            Message::Chunk(_) => Kind::Chunk,
            Message::TimeSyncRequest(_) => Kind::TimeSyncRequest,
            Message::TimeSyncReply(_) => Kind::TimeSyncReply,
            Message::Status(_) => Kind::Status,
            Message::Telemetry(_) => Kind::Telemetry,
            Message::Reject(_) => Kind::Reject,
        }
    }

    /// Request id carried by the message, if it has one.
    #[must_use]
    pub fn request_id(&self) -> Option<u32> {
        match self {
            Message::InferenceRequest(r) => Some(r.request_id),
            Message::Chunk(c) => Some(c.request_id),
            Message::Reject(r) => Some(r.request_id),
            _ => None,
        }
    }

    /// Writes the postcard body into `out` and returns its length.
    pub fn encode_body(&self, out: &mut [u8]) -> Result<usize, postcard::Error> {
        let used = match self {
            Message::Hello(m) => postcard::to_slice(m, out)?.len(),
            Message::InferenceRequest(m) => postcard::to_slice(m, out)?.len(),
            Message::Chunk(m) => postcard::to_slice(m, out)?.len(),
            Message::TimeSyncRequest(m) => postcard::to_slice(m, out)?.len(),
            Message::TimeSyncReply(m) => postcard::to_slice(m, out)?.len(),
            Message::Status(m) => postcard::to_slice(m, out)?.len(),
            Message::Telemetry(m) => postcard::to_slice(m, out)?.len(),
            Message::Reject(m) => postcard::to_slice(m, out)?.len(),
        };
        Ok(used)
    }

    /// Decodes a body of `kind`. The whole of `body` must be consumed.
    pub fn decode_body(kind: Kind, body: &[u8]) -> Result<Self, BodyError> {
        Ok(match kind {
            Kind::Hello => Message::Hello(whole(body)?),
            Kind::InferenceRequest => Message::InferenceRequest(whole(body)?),
            Kind::Chunk => {
                let c: Chunk = whole(body)?;
                if c.flags & !Chunk::KNOWN_FLAGS != 0 {
                    return Err(BodyError::ReservedFlags);
                }
                Message::Chunk(c)
            }
            Kind::TimeSyncRequest => Message::TimeSyncRequest(whole(body)?),
            Kind::TimeSyncReply => Message::TimeSyncReply(whole(body)?),
            Kind::Status => Message::Status(whole(body)?),
            Kind::Telemetry => Message::Telemetry(whole(body)?),
            Kind::Reject => Message::Reject(whole(body)?),
        })
    }
}

/// Why a body did not decode.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BodyError {
    /// postcard refused the bytes (truncated, bad varint, bad enum index, overlong list).
    Malformed,
    /// Bytes were left over after the message.
    TrailingBytes,
    /// The bytes decode, but are not the encoding of what they decode to (an overlong
    /// varint, say): every message has exactly one body.
    NonCanonical,
    /// A chunk's flags byte sets a reserved bit (any but [`Chunk::DIVERGED`]).
    ReservedFlags,
}

impl core::fmt::Display for BodyError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(match self {
            BodyError::Malformed => "body does not decode",
            BodyError::TrailingBytes => "bytes left after the body",
            BodyError::NonCanonical => "body is not the canonical encoding of its message",
            BodyError::ReservedFlags => "chunk flags set a reserved bit",
        })
    }
}

impl core::error::Error for BodyError {}

fn whole<'de, T: Deserialize<'de> + Serialize>(body: &'de [u8]) -> Result<T, BodyError> {
    let (value, rest) = postcard::take_from_bytes(body).map_err(|_| BodyError::Malformed)?;
    if !rest.is_empty() {
        return Err(BodyError::TrailingBytes);
    }
    // Re-encoded without a buffer: each byte is compared with the body as it is made.
    match postcard::serialize_with_flavor(&value, Same { body, at: 0 }) {
        Ok(n) if n == body.len() => Ok(value),
        _ => Err(BodyError::NonCanonical),
    }
}

/// A postcard flavor that writes nothing and checks each byte against `body`.
struct Same<'a> {
    body: &'a [u8],
    at: usize,
}

impl postcard::ser_flavors::Flavor for Same<'_> {
    type Output = usize;

    fn try_push(&mut self, b: u8) -> postcard::Result<()> {
        if self.body.get(self.at) == Some(&b) {
            self.at += 1;
            Ok(())
        } else {
            Err(postcard::Error::SerializeBufferFull)
        }
    }

    fn finalize(self) -> postcard::Result<usize> {
        Ok(self.at)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn body(m: &Message) -> std::vec::Vec<u8> {
        let mut buf = [0u8; crate::MAX_BODY];
        let n = m.encode_body(&mut buf).unwrap();
        buf[..n].to_vec()
    }

    /// An overlong varint decodes in postcard, but it is not the body of its message.
    #[test]
    fn an_overlong_varint_is_refused() {
        let m = Message::TimeSyncRequest(TimeSyncRequest { t1_us: 5 });
        assert_eq!(body(&m), [5]);
        assert_eq!(Message::decode_body(Kind::TimeSyncRequest, &[5]), Ok(m));
        for overlong in [&[0x85, 0x00][..], &[0x85, 0x80, 0x00][..]] {
            assert_eq!(
                Message::decode_body(Kind::TimeSyncRequest, overlong),
                Err(BodyError::NonCanonical),
                "{overlong:02x?}"
            );
        }
        // A request id of 300 in two bytes is canonical, in three it is not.
        let r = Message::Reject(Reject {
            reason: RejectReason::Stale,
            counter: 1,
            request_id: 300,
        });
        let b = body(&r);
        assert_eq!(Message::decode_body(Kind::Reject, &b), Ok(r));
        let mut long = b.clone();
        let at = long.len() - 2;
        long[at + 1] |= 0x80;
        long.push(0x00);
        assert_eq!(
            Message::decode_body(Kind::Reject, &long),
            Err(BodyError::NonCanonical)
        );
    }

    #[test]
    fn hello_bytes() {
        let m = Message::Hello(Hello {
            protocol_version: 3,
            dof: 20,
            h: 24,
            s: 4,
            frame_period_us: 100_000,
            servo_period_us: 4_000,
            nonce: [0xa5; 16],
            echo: [0x5a; 16],
        });
        // 100000 = 0x186a0 → a0 8d 06; 4000 = 0xfa0 → a0 1f; the nonces raw, no count.
        let b = body(&m);
        let mut expected = vec![3, 20, 24, 4, 0xa0, 0x8d, 0x06, 0xa0, 0x1f];
        expected.extend([0xa5; 16]);
        expected.extend([0x5a; 16]);
        assert_eq!(b, expected);
        assert_eq!(Message::decode_body(Kind::Hello, &b), Ok(m));
    }

    #[test]
    fn time_sync_bytes() {
        let m = Message::TimeSyncReply(TimeSyncReply {
            t1_us: 1,
            t2_us: 300,
            t3_us: 0,
        });
        let b = body(&m);
        assert_eq!(b, [0x01, 0xac, 0x02, 0x00]);
        assert_eq!(Message::decode_body(Kind::TimeSyncReply, &b), Ok(m));
    }

    #[test]
    fn request_bytes() {
        let mut state = Vec::new();
        state.extend_from_slice(&[1.0f32, -0.5]).unwrap();
        let mut plan = Vec::new();
        plan.extend_from_slice(&[1.0f32, -0.5]).unwrap();
        let mut weights = Vec::new();
        weights.extend_from_slice(&[1.0f32, 0.0]).unwrap();
        let m = Message::InferenceRequest(InferenceRequest {
            request_id: 7,
            t_obs_us: 128,
            d_est: 1,
            s: 1,
            h: 2,
            method: Method::Train,
            state,
            plan,
            weights,
        });
        let b = body(&m);
        #[rustfmt::skip]
        let expected = [
            0x07, 0x80, 0x01, 0x01, 0x01, 0x02, 0x05,
            0x02, 0x00, 0x00, 0x80, 0x3f, 0x00, 0x00, 0x00, 0xbf,
            0x02, 0x00, 0x00, 0x80, 0x3f, 0x00, 0x00, 0x00, 0xbf,
            0x02, 0x00, 0x00, 0x80, 0x3f, 0x00, 0x00, 0x00, 0x00,
        ];
        assert_eq!(b, expected);
        assert_eq!(Message::decode_body(Kind::InferenceRequest, &b), Ok(m));
    }

    #[test]
    fn every_kind_round_trips() {
        let mut frames = Vec::new();
        frames.extend_from_slice(&[0.25f32; 6]).unwrap();
        let msgs = [
            Message::Chunk(Chunk {
                request_id: 300,
                t_obs_us: u64::MAX,
                dof: 3,
                h: 2,
                flags: Chunk::DIVERGED,
                frames,
            }),
            Message::TimeSyncRequest(TimeSyncRequest { t1_us: 5 }),
            Message::Status(Status {
                state: RunState::Holding,
                t_us: 12_345_678,
                counters: StatusCounters {
                    requests_sent: 1,
                    chunks_received: 2,
                    chunks_executed: 3,
                    chunks_stale: 4,
                    chunks_skipped: 40,
                    chunks_rejected: 5,
                    requests_lost: 6,
                    underruns: 7,
                    timeouts: 8,
                    faults: 9,
                    estops: 10,
                    servo_overruns: 11,
                    datagrams_accepted: 12,
                    messages: 13,
                    incomplete_dropped: 14,
                    rejects_sent: 15,
                    rejects_suppressed: 16,
                    rejects_received: 17,
                    dropped: core::array::from_fn(|i| u32::MAX - i as u32),
                },
            }),
            Message::Telemetry(Telemetry {
                t_us: 9,
                d_est: 8,
                d_median: 7.5,
                d_p95: 9.25,
                tracking_error_max: 0.001,
                servo_overruns: 0,
            }),
            Message::Reject(Reject {
                reason: RejectReason::UnknownRequest,
                counter: 77,
                request_id: 3,
            }),
        ];
        for m in msgs {
            let b = body(&m);
            assert_eq!(Message::decode_body(m.kind(), &b), Ok(m.clone()));
        }
    }

    /// The flags byte follows `h`; bit 0 is the divergence mark, every other bit refused.
    #[test]
    fn chunk_flags_byte() {
        let mut frames = Vec::new();
        frames.extend_from_slice(&[1.0f32]).unwrap();
        let mut c = Chunk {
            request_id: 1,
            t_obs_us: 2,
            dof: 1,
            h: 1,
            flags: 0,
            frames,
        };
        let plain = body(&Message::Chunk(c.clone()));
        assert_eq!(plain, [1, 2, 1, 1, 0, 1, 0x00, 0x00, 0x80, 0x3f]);
        assert!(!c.diverged());
        c.flags = Chunk::DIVERGED;
        assert!(c.diverged());
        let marked = body(&Message::Chunk(c.clone()));
        assert_eq!(marked[4], 0x01);
        assert_eq!(
            Message::decode_body(Kind::Chunk, &marked),
            Ok(Message::Chunk(c))
        );
        for reserved in [0x02u8, 0x80, 0xff] {
            let mut bad = plain.clone();
            bad[4] = reserved;
            assert_eq!(
                Message::decode_body(Kind::Chunk, &bad),
                Err(BodyError::ReservedFlags),
                "{reserved:#04x}"
            );
        }
    }

    #[test]
    fn trailing_and_truncated_bodies() {
        assert_eq!(
            Message::decode_body(Kind::TimeSyncRequest, &[0x05, 0x00]),
            Err(BodyError::TrailingBytes)
        );
        assert_eq!(
            Message::decode_body(Kind::TimeSyncRequest, &[0x85]),
            Err(BodyError::Malformed)
        );
        // RunState index 9 does not exist.
        let mut status = [0u8; 2 + 18 + REJECT_REASONS];
        status[0] = 0x09;
        assert_eq!(
            Message::decode_body(Kind::Status, &status),
            Err(BodyError::Malformed)
        );
        status[0] = 0x01;
        assert!(Message::decode_body(Kind::Status, &status).is_ok());
        // One dropped counter short.
        assert_eq!(
            Message::decode_body(Kind::Status, &status[..status.len() - 1]),
            Err(BodyError::Malformed)
        );
        // A u32 varint wider than 32 bits (frame_period_us = 2^35 − 1).
        assert_eq!(
            Message::decode_body(
                Kind::Hello,
                &[1, 2, 4, 1, 0xff, 0xff, 0xff, 0xff, 0x7f, 0xa0, 0x1f]
            ),
            Err(BodyError::Malformed)
        );
        // A state list longer than MAX_DOF.
        assert_eq!(
            Message::decode_body(Kind::InferenceRequest, &[0, 0, 0, 0, 0, 0, 33]),
            Err(BodyError::Malformed)
        );
    }
}
