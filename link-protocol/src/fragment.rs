//! Reassembly of messages split over several datagrams.
//!
//! Fragment `i` of a message has counter `base + i` and carries body bytes
//! `[i·1440, min((i+1)·1440, body_len))`. Fragments may arrive in any order; a message
//! is released when every fragment has arrived. A message still incomplete after the
//! timeout, or evicted to make room for a newer one, is dropped and counted.

use seam_hal::{Duration, Instant};

use crate::header::{Header, Kind};
use crate::{MAX_BODY, MAX_FRAGMENT_PAYLOAD};

/// Why a fragment was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum FragmentError {
    /// The fragment's kind, count or body length disagrees with the message being
    /// reassembled under the same sender and base counter, or the fragment was already
    /// received.
    #[error("fragment disagrees with the message being reassembled")]
    Mismatch,
}

#[derive(Clone, Copy)]
struct Slot {
    active: bool,
    sender: u8,
    base: u64,
    kind: Kind,
    count: u8,
    body_len: u16,
    received: u8,
    started: Instant,
    buf: [u8; MAX_BODY],
}

impl Slot {
    const EMPTY: Slot = Slot {
        active: false,
        sender: 0,
        base: 0,
        kind: Kind::Hello,
        count: 0,
        body_len: 0,
        received: 0,
        started: Instant::ZERO,
        buf: [0; MAX_BODY],
    };

    fn complete(&self) -> bool {
        let all = (1u16 << self.count).wrapping_sub(1);
        u16::from(self.received) == all
    }
}

/// Fixed-size reassembly: `SLOTS` messages in progress at once, each with a
/// [`MAX_BODY`]-byte buffer.
pub struct Reassembler<const SLOTS: usize> {
    slots: [Slot; SLOTS],
    dropped: u64,
}

impl<const SLOTS: usize> Default for Reassembler<SLOTS> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const SLOTS: usize> Reassembler<SLOTS> {
    /// Empty reassembly buffers.
    #[must_use]
    pub const fn new() -> Self {
        Reassembler {
            slots: [Slot::EMPTY; SLOTS],
            dropped: 0,
        }
    }

    /// Messages dropped incomplete (timed out or evicted) since creation.
    #[must_use]
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Drops every message in progress (counted as dropped).
    pub fn clear(&mut self) {
        for slot in self.slots.iter_mut().filter(|s| s.active) {
            slot.active = false;
            self.dropped = self.dropped.saturating_add(1);
        }
    }

    /// Drops messages whose first fragment arrived more than `timeout` before `now`.
    pub fn expire(&mut self, now: Instant, timeout: Duration) {
        for slot in self.slots.iter_mut().filter(|s| s.active) {
            if now.signed_since(slot.started) > timeout {
                slot.active = false;
                self.dropped = self.dropped.saturating_add(1);
            }
        }
    }

    /// Adds an authenticated fragment. Returns the message kind and its whole body once
    /// the last fragment is in.
    pub fn insert(
        &mut self,
        now: Instant,
        header: &Header,
        payload: &[u8],
    ) -> Result<Option<(Kind, &[u8])>, FragmentError> {
        let base = header.base_counter();
        let idx = match self
            .slots
            .iter()
            .position(|s| s.active && s.sender == header.sender && s.base == base)
        {
            Some(i) => i,
            None => self.allocate(now, header, base),
        };
        let Some(slot) = self.slots.get_mut(idx) else {
            return Err(FragmentError::Mismatch);
        };
        let bit = 1u8 << (header.fragment_index & 7);
        if slot.kind != header.kind
            || slot.count != header.fragment_count
            || slot.body_len != header.body_len
            || slot.received & bit != 0
        {
            return Err(FragmentError::Mismatch);
        }
        let start = usize::from(header.fragment_index) * MAX_FRAGMENT_PAYLOAD;
        let Some(dest) = start
            .checked_add(payload.len())
            .and_then(|end| slot.buf.get_mut(start..end))
        else {
            return Err(FragmentError::Mismatch);
        };
        dest.copy_from_slice(payload);
        slot.received |= bit;
        if !slot.complete() {
            return Ok(None);
        }
        slot.active = false;
        let body = slot.buf.get(..usize::from(slot.body_len)).unwrap_or(&[]);
        Ok(Some((slot.kind, body)))
    }

    fn allocate(&mut self, now: Instant, header: &Header, base: u64) -> usize {
        let idx = match self.slots.iter().position(|s| !s.active) {
            Some(i) => i,
            None => {
                // Evict the oldest message in progress.
                let mut oldest = 0;
                let mut oldest_t = Instant::from_micros(u64::MAX);
                for (i, s) in self.slots.iter().enumerate() {
                    if s.started < oldest_t {
                        oldest = i;
                        oldest_t = s.started;
                    }
                }
                self.dropped = self.dropped.saturating_add(1);
                oldest
            }
        };
        if let Some(s) = self.slots.get_mut(idx) {
            s.active = true;
            s.sender = header.sender;
            s.base = base;
            s.kind = header.kind;
            s.count = header.fragment_count;
            s.body_len = header.body_len;
            s.received = 0;
            s.started = now;
        }
        idx
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(sender: u8, counter: u64, index: u8, body_len: u16) -> Header {
        Header {
            kind: Kind::Chunk,
            sender,
            counter,
            fragment_index: index,
            fragment_count: crate::header::fragment_count_for(usize::from(body_len)) as u8,
            body_len,
        }
    }

    #[test]
    fn out_of_order_reassembly() {
        let body: std::vec::Vec<u8> = (0..3000u32).map(|i| (i % 251) as u8).collect();
        let mut r: Reassembler<2> = Reassembler::new();
        let t = Instant::from_millis(1);
        let h2 = header(1, 12, 2, 3000);
        assert_eq!(r.insert(t, &h2, &body[2880..]), Ok(None));
        let h0 = header(1, 10, 0, 3000);
        assert_eq!(r.insert(t, &h0, &body[..1440]), Ok(None));
        assert_eq!(
            r.insert(t, &h0, &body[..1440]),
            Err(FragmentError::Mismatch)
        );
        let h1 = header(1, 11, 1, 3000);
        let (kind, got) = r.insert(t, &h1, &body[1440..2880]).unwrap().unwrap();
        assert_eq!(kind, Kind::Chunk);
        assert_eq!(got, &body[..]);
        assert_eq!(r.dropped(), 0);
    }

    #[test]
    fn timeout_and_eviction_count_drops() {
        let p = [0u8; 1440];
        let mut r: Reassembler<1> = Reassembler::new();
        r.insert(Instant::from_millis(0), &header(1, 10, 0, 2000), &p)
            .unwrap();
        r.expire(Instant::from_millis(50), Duration::from_millis(50));
        assert_eq!(r.dropped(), 0);
        r.expire(Instant::from_millis(51), Duration::from_millis(50));
        assert_eq!(r.dropped(), 1);
        r.insert(Instant::from_millis(60), &header(1, 20, 0, 2000), &p)
            .unwrap();
        // A different message evicts the one in progress.
        r.insert(Instant::from_millis(61), &header(1, 30, 0, 2000), &p)
            .unwrap();
        assert_eq!(r.dropped(), 2);
        // The evicted message's second fragment now starts a fresh slot, evicting again.
        assert_eq!(
            r.insert(Instant::from_millis(62), &header(1, 21, 1, 2000), &p[..560]),
            Ok(None)
        );
        assert_eq!(r.dropped(), 3);
    }

    #[test]
    fn mismatched_fragment_refused() {
        let p = [0u8; 1440];
        let mut r: Reassembler<1> = Reassembler::new();
        r.insert(Instant::ZERO, &header(1, 10, 0, 2000), &p)
            .unwrap();
        let mut h = header(1, 11, 1, 2001);
        assert_eq!(
            r.insert(Instant::ZERO, &h, &p[..561]),
            Err(FragmentError::Mismatch)
        );
        h.body_len = 2000;
        h.kind = Kind::InferenceRequest;
        assert_eq!(
            r.insert(Instant::ZERO, &h, &p[..560]),
            Err(FragmentError::Mismatch)
        );
    }
}
