#![cfg_attr(not(any(test, feature = "std")), no_std)]
#![doc = include_str!("../README.md")]

/// Re-exported: message lists are `heapless::Vec`.
pub use heapless;

pub mod fragment;
pub mod header;
pub mod mac;
pub mod message;
pub mod method;
pub mod receiver;
pub mod replay;
pub mod sender;
pub mod serial;
pub mod session;
pub mod timesync;
pub mod validate;

pub use header::{Header, Kind, HEADER_LEN, MAGIC, VERSION};
pub use mac::{Key, KeyError, KEY_LEN, MAC_LEN};
pub use message::{
    Chunk, Hello, InferenceRequest, Message, Method, Reject, RejectReason, RunState, Status,
    StatusCounters, Telemetry, TimeSyncReply, TimeSyncRequest, REJECT_REASONS,
};
pub use method::{Schedule, UnknownSchedule};
pub use receiver::{DecodeError, LinkCounters, Received, Receiver};
pub use sender::{datagrams, encoded_len, EncodeError, Sender};
pub use session::{Nonce, Role, SessionKeys, NONCE_LEN, NO_SESSION};
pub use validate::{ConfigError, LinkConfig, ValidationError};

/// Largest degrees of freedom a message carries.
pub const MAX_DOF: usize = 32;
/// Largest number of frames per chunk.
pub const MAX_H: usize = 32;
/// Largest number of positions in a chunk or a committed plan (`MAX_H × MAX_DOF`).
pub const MAX_PLAN: usize = MAX_DOF * MAX_H;
/// Largest datagram: the UDP payload of a 1,500-byte MTU (1500 − 20 IPv4 − 8 UDP).
pub const MAX_DATAGRAM: usize = 1472;
/// Body bytes per fragment: [`MAX_DATAGRAM`] less header and MAC.
pub const MAX_FRAGMENT_PAYLOAD: usize = MAX_DATAGRAM - HEADER_LEN - MAC_LEN;
/// Largest number of fragments per message.
pub const MAX_FRAGMENTS: usize = 4;
/// Largest message body in bytes.
pub const MAX_BODY: usize = MAX_FRAGMENTS * MAX_FRAGMENT_PAYLOAD;

// The largest body (an InferenceRequest with a full state, plan and weight vector, every
// varint at its widest) fits the fragments.
const _: () =
    assert!(5 + 10 + 3 + 1 + (1 + 4 * MAX_DOF) + (2 + 4 * MAX_PLAN) + (1 + 4 * MAX_H) <= MAX_BODY);
