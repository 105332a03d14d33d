//! The fixed 16-byte datagram header: parse and emit.
//!
//! ```text
//! off len field
//!   0   1 magic 0x53 ('S')
//!   1   1 protocol version (4)
//!   2   1 message kind
//!   3   1 sender id
//!   4   8 counter, u64 little-endian, strictly increasing per sender
//!  12   1 fragment index, 0-based
//!  13   1 fragment count, 1..=MAX_FRAGMENTS
//!  14   2 body length of the whole message, u16 little-endian
//! ```

use crate::{MAX_BODY, MAX_FRAGMENTS, MAX_FRAGMENT_PAYLOAD};

/// First byte of every datagram.
pub const MAGIC: u8 = 0x53;
/// Protocol version carried in byte 1 of every datagram and in [`crate::Hello`].
pub const VERSION: u8 = 4;
/// Length of the header in bytes.
pub const HEADER_LEN: usize = 16;

/// The kind of message a datagram carries (header byte 2).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Kind {
    /// [`crate::Hello`]: version and robot configuration.
    Hello = 1,
    /// [`crate::InferenceRequest`]: controller → policy.
    InferenceRequest = 2,
    /// [`crate::Chunk`]: policy → controller.
    Chunk = 3,
    /// [`crate::TimeSyncRequest`]: first half of a clock-sync exchange.
    TimeSyncRequest = 4,
    /// [`crate::TimeSyncReply`]: second half of a clock-sync exchange.
    TimeSyncReply = 5,
    /// [`crate::Status`]: state and counters.
    Status = 6,
    /// [`crate::Telemetry`]: a few figures from the control loop.
    Telemetry = 7,
    /// [`crate::Reject`]: why a datagram or message was dropped.
    Reject = 8,
}

impl Kind {
    /// The kind for a header byte, or `None` if unknown.
    #[must_use]
    pub const fn from_u8(raw: u8) -> Option<Self> {
        Some(match raw {
            1 => Kind::Hello,
            2 => Kind::InferenceRequest,
            3 => Kind::Chunk,
            4 => Kind::TimeSyncRequest,
            5 => Kind::TimeSyncReply,
            6 => Kind::Status,
            7 => Kind::Telemetry,
            8 => Kind::Reject,
            _ => return None,
        })
    }
}

/// A parsed, internally consistent header.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Header {
    /// Message kind.
    pub kind: Kind,
    /// Sender id; replay protection is kept per sender id.
    pub sender: u8,
    /// This datagram's counter.
    pub counter: u64,
    /// Fragment index (0-based).
    pub fragment_index: u8,
    /// Number of fragments of the message.
    pub fragment_count: u8,
    /// Body length of the whole message in bytes.
    pub body_len: u16,
}

/// Why a header was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum HeaderError {
    /// Fewer than [`HEADER_LEN`] bytes.
    #[error("header truncated")]
    Truncated,
    /// Byte 0 is not [`MAGIC`].
    #[error("bad magic byte")]
    BadMagic,
    /// Byte 1 is not [`VERSION`].
    #[error("unsupported protocol version")]
    BadVersion,
    /// Byte 2 names no known [`Kind`].
    #[error("unknown message kind")]
    UnknownKind,
    /// Fragment index, count and body length are inconsistent, or the counter is smaller
    /// than the fragment index.
    #[error("inconsistent fragment fields")]
    BadFragment,
}

/// Number of fragments a body of `body_len` bytes needs (at least 1).
#[must_use]
pub const fn fragment_count_for(body_len: usize) -> usize {
    if body_len == 0 {
        1
    } else {
        body_len.div_ceil(MAX_FRAGMENT_PAYLOAD)
    }
}

/// Length of the payload carried by fragment `index` of a body of `body_len` bytes.
#[must_use]
pub const fn fragment_payload_len(body_len: usize, index: usize) -> usize {
    let start = index.saturating_mul(MAX_FRAGMENT_PAYLOAD);
    let rest = body_len.saturating_sub(start);
    if rest < MAX_FRAGMENT_PAYLOAD {
        rest
    } else {
        MAX_FRAGMENT_PAYLOAD
    }
}

impl Header {
    /// Parses and checks the header at the start of `bytes` (magic, then version, then
    /// kind and fragment fields). The MAC is not checked here.
    pub fn parse(bytes: &[u8]) -> Result<Self, HeaderError> {
        let Some(h) = bytes.first_chunk::<HEADER_LEN>() else {
            return Err(HeaderError::Truncated);
        };
        let [magic, version, kind, sender, c0, c1, c2, c3, c4, c5, c6, c7, index, count, l0, l1] =
            *h;
        if magic != MAGIC {
            return Err(HeaderError::BadMagic);
        }
        if version != VERSION {
            return Err(HeaderError::BadVersion);
        }
        let kind = Kind::from_u8(kind).ok_or(HeaderError::UnknownKind)?;
        let counter = u64::from_le_bytes([c0, c1, c2, c3, c4, c5, c6, c7]);
        let body_len = u16::from_le_bytes([l0, l1]);
        let header = Header {
            kind,
            sender,
            counter,
            fragment_index: index,
            fragment_count: count,
            body_len,
        };
        if !header.fragments_consistent() {
            return Err(HeaderError::BadFragment);
        }
        Ok(header)
    }

    fn fragments_consistent(&self) -> bool {
        let count = usize::from(self.fragment_count);
        let len = usize::from(self.body_len);
        (1..=MAX_FRAGMENTS).contains(&count)
            && self.fragment_index < self.fragment_count
            && len <= MAX_BODY
            && fragment_count_for(len) == count
            && self.counter >= u64::from(self.fragment_index)
    }

    /// Length of the payload this datagram must carry after the header.
    #[must_use]
    pub fn payload_len(&self) -> usize {
        fragment_payload_len(usize::from(self.body_len), usize::from(self.fragment_index))
    }

    /// Counter of fragment 0 of this message (fragments use consecutive counters).
    #[must_use]
    pub fn base_counter(&self) -> u64 {
        self.counter.saturating_sub(u64::from(self.fragment_index))
    }

    /// The 16 header bytes.
    #[must_use]
    pub fn emit(&self) -> [u8; HEADER_LEN] {
        let c = self.counter.to_le_bytes();
        let l = self.body_len.to_le_bytes();
        [
            MAGIC,
            VERSION,
            self.kind as u8,
            self.sender,
            c[0],
            c[1],
            c[2],
            c[3],
            c[4],
            c[5],
            c[6],
            c[7],
            self.fragment_index,
            self.fragment_count,
            l[0],
            l[1],
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const HEADER_BYTES: [u8; 16] = [
        0x53, 0x04, 0x03, 0x02, 0x10, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x01, 0x02, 0xa0,
        0x07,
    ];

    fn header() -> Header {
        Header {
            kind: Kind::Chunk,
            sender: 2,
            counter: 16,
            fragment_index: 1,
            fragment_count: 2,
            body_len: 1952,
        }
    }

    #[test]
    fn deconstruct() {
        assert_eq!(Header::parse(&HEADER_BYTES), Ok(header()));
        assert_eq!(header().payload_len(), 1952 - 1440);
        assert_eq!(header().base_counter(), 15);
    }

    #[test]
    fn construct() {
        assert_eq!(header().emit(), HEADER_BYTES);
    }

    #[test]
    fn refusals_in_order() {
        assert_eq!(
            Header::parse(&HEADER_BYTES[..15]),
            Err(HeaderError::Truncated)
        );
        let mut b = HEADER_BYTES;
        b[0] = 0x54;
        b[1] = 1; // version 1: refused once the magic is right
        assert_eq!(Header::parse(&b), Err(HeaderError::BadMagic));
        b[0] = MAGIC;
        assert_eq!(Header::parse(&b), Err(HeaderError::BadVersion));
        b[1] = VERSION;
        b[2] = 0;
        assert_eq!(Header::parse(&b), Err(HeaderError::UnknownKind));
        b[2] = 3;
        b[13] = 3; // three fragments for 1952 bytes: not minimal
        assert_eq!(Header::parse(&b), Err(HeaderError::BadFragment));
        b[13] = 2;
        b[12] = 2; // index beyond count
        assert_eq!(Header::parse(&b), Err(HeaderError::BadFragment));
    }

    #[test]
    fn fragment_arithmetic() {
        assert_eq!(fragment_count_for(0), 1);
        assert_eq!(fragment_count_for(1440), 1);
        assert_eq!(fragment_count_for(1441), 2);
        assert_eq!(fragment_payload_len(1441, 0), 1440);
        assert_eq!(fragment_payload_len(1441, 1), 1);
        assert_eq!(fragment_payload_len(0, 0), 0);
    }
}
