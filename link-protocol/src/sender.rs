//! Encoding messages into authenticated datagrams.

use crate::header::{fragment_count_for, fragment_payload_len, Header, HEADER_LEN};
use crate::mac::{Key, MAC_LEN};
use crate::message::Message;
use crate::{MAX_BODY, MAX_DATAGRAM, MAX_FRAGMENT_PAYLOAD};

/// Why a message could not be encoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    /// The output buffer cannot hold the datagrams.
    #[error("output buffer too small")]
    BufferTooSmall,
    /// The body exceeds [`MAX_BODY`] bytes.
    #[error("message body too large")]
    BodyTooLarge,
    /// The counter would pass `u64::MAX`.
    #[error("datagram counter exhausted")]
    CounterExhausted,
    /// No session is open to send in (only Hellos go out before the handshake).
    #[error("no session open")]
    NoSession,
}

/// The sending side of one sender id: key, id and the next counter.
#[derive(Clone, Debug)]
pub struct Sender {
    key: Key,
    id: u8,
    next_counter: u64,
    exhausted: bool,
}

/// Splits the output of [`Sender::encode`] into its datagrams.
pub fn datagrams(encoded: &[u8]) -> core::slice::Chunks<'_, u8> {
    encoded.chunks(MAX_DATAGRAM)
}

/// Bytes [`Sender::encode`] needs for a body of `body_len` bytes.
#[must_use]
pub const fn encoded_len(body_len: usize) -> usize {
    body_len + fragment_count_for(body_len) * (HEADER_LEN + MAC_LEN)
}

impl Sender {
    /// A sender with id `id` whose first datagram carries `first_counter`, authenticating
    /// with `key` (a session key: counters start at 1 with every session; a hello key:
    /// every Hello carries counter 0).
    #[must_use]
    pub const fn new(key: Key, id: u8, first_counter: u64) -> Self {
        Sender {
            key,
            id,
            next_counter: first_counter,
            exhausted: false,
        }
    }

    /// The counter the next datagram will carry.
    #[must_use]
    pub const fn next_counter(&self) -> u64 {
        self.next_counter
    }

    /// The sender id.
    #[must_use]
    pub const fn id(&self) -> u8 {
        self.id
    }

    /// Encodes `msg` into `out` as one or more datagrams laid end to end and returns the
    /// bytes used. Every datagram but the last is exactly [`MAX_DATAGRAM`] bytes, so
    /// [`datagrams`] splits the result. Nothing is consumed on error.
    pub fn encode(&mut self, msg: &Message, out: &mut [u8]) -> Result<usize, EncodeError> {
        // Serialize the body in place after the first header, then spread the fragments
        // out from the last to the first (each moves right, so none is overwritten).
        if self.exhausted {
            return Err(EncodeError::CounterExhausted);
        }
        let room = out.len().saturating_sub(HEADER_LEN);
        let limit = room.min(MAX_BODY);
        let body_region = out
            .get_mut(HEADER_LEN..HEADER_LEN + limit)
            .ok_or(EncodeError::BufferTooSmall)?;
        let body_len = match msg.encode_body(body_region) {
            Ok(n) => n,
            Err(_) if room >= MAX_BODY => return Err(EncodeError::BodyTooLarge),
            Err(_) => return Err(EncodeError::BufferTooSmall),
        };
        let count = fragment_count_for(body_len);
        let total = encoded_len(body_len);
        if total > out.len() {
            return Err(EncodeError::BufferTooSmall);
        }
        let last = self
            .next_counter
            .checked_add(count as u64 - 1)
            .ok_or(EncodeError::CounterExhausted)?;
        let body_len16 = u16::try_from(body_len).map_err(|_| EncodeError::BodyTooLarge)?;
        for i in (1..count).rev() {
            let src = HEADER_LEN + i * MAX_FRAGMENT_PAYLOAD;
            let len = fragment_payload_len(body_len, i);
            out.copy_within(src..src + len, i * MAX_DATAGRAM + HEADER_LEN);
        }
        for i in 0..count {
            let start = i * MAX_DATAGRAM;
            let payload = fragment_payload_len(body_len, i);
            let header = Header {
                kind: msg.kind(),
                sender: self.id,
                counter: self.next_counter + i as u64,
                fragment_index: i as u8,
                fragment_count: count as u8,
                body_len: body_len16,
            };
            let mac_at = start + HEADER_LEN + payload;
            out.get_mut(start..start + HEADER_LEN)
                .ok_or(EncodeError::BufferTooSmall)?
                .copy_from_slice(&header.emit());
            let tag = self
                .key
                .tag(out.get(start..mac_at).ok_or(EncodeError::BufferTooSmall)?);
            out.get_mut(mac_at..mac_at + MAC_LEN)
                .ok_or(EncodeError::BufferTooSmall)?
                .copy_from_slice(&tag);
        }
        match last.checked_add(1) {
            Some(next) => self.next_counter = next,
            None => self.exhausted = true,
        }
        Ok(total)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::message::TimeSyncRequest;

    #[test]
    fn small_message_layout() {
        let mut s = Sender::new(Key::new([7; 32]), 1, 5);
        let mut out = [0u8; 64];
        let n = s
            .encode(
                &Message::TimeSyncRequest(TimeSyncRequest { t1_us: 1 }),
                &mut out,
            )
            .unwrap();
        assert_eq!(n, 16 + 1 + 16);
        assert_eq!(
            &out[..17],
            &[0x53, 4, 4, 1, 5, 0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 0, 1]
        );
        assert_eq!(&out[17..33], &Key::new([7; 32]).tag(&out[..17]));
        assert_eq!(s.next_counter(), 6);
    }

    #[test]
    fn small_buffer_consumes_nothing() {
        let mut s = Sender::new(Key::new([7; 32]), 1, 5);
        let mut out = [0u8; 32];
        assert_eq!(
            s.encode(
                &Message::TimeSyncRequest(TimeSyncRequest { t1_us: 1 }),
                &mut out
            ),
            Err(EncodeError::BufferTooSmall)
        );
        assert_eq!(s.next_counter(), 5);
        let mut s = Sender::new(Key::new([7; 32]), 1, u64::MAX);
        let mut out = [0u8; 64];
        let m = Message::TimeSyncRequest(TimeSyncRequest { t1_us: 1 });
        assert!(s.encode(&m, &mut out).is_ok());
        assert_eq!(s.encode(&m, &mut out), Err(EncodeError::CounterExhausted));
    }
}
