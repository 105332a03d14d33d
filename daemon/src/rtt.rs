//! Round-trip time of inference: request sent → its chunk received at the daemon.
//!
//! Read from the wire format (`docs/protocol.md`): the header of every datagram the
//! uplink sends or accepts, and the request id, the first field of both the
//! `InferenceRequest` and the `Chunk` body (a postcard varint at the start of fragment 0).
//! Only datagrams the uplink authenticated are looked at on the receive side. A chunk's
//! arrival is the time the daemon read the datagram that completed it: between ticks the
//! daemon waits on the transport and reads each datagram as it comes, so that is within
//! microseconds of its arrival, unless it came while a tick was being computed.

use crate::stats::{Histogram, Quantiles};
use seam_hal::{Duration, Instant};
use seam_link_protocol::header::Kind;
use seam_link_protocol::{Header, HEADER_LEN};

/// Requests remembered (more in flight than this and the oldest are forgotten).
const SENT_SLOTS: usize = 64;
/// Fragmented chunks being reassembled, remembered by base counter.
const CHUNK_SLOTS: usize = 8;

/// The tracker.
#[derive(Clone, Debug)]
pub struct RttTracker {
    sent: [Option<(u32, Instant)>; SENT_SLOTS],
    chunks: [Option<(u64, u32)>; CHUNK_SLOTS],
    next_chunk: usize,
    hist: Histogram,
    /// Chunks whose request was not (or no longer) known.
    pub unmatched: u64,
}

/// Reads a postcard (LEB128) u32 varint.
fn varint_u32(bytes: &[u8]) -> Option<u32> {
    let mut v: u64 = 0;
    for (i, b) in bytes.iter().take(5).enumerate() {
        v |= u64::from(b & 0x7F) << (7 * i);
        if b & 0x80 == 0 {
            return u32::try_from(v).ok();
        }
    }
    None
}

/// The request id of fragment 0 of a request or chunk message.
fn first_fragment_id(d: &[u8], kind: Kind) -> Option<(Header, u32)> {
    let h = Header::parse(d).ok()?;
    if h.kind != kind || h.fragment_index != 0 {
        return None;
    }
    Some((h, varint_u32(d.get(HEADER_LEN..)?)?))
}

impl RttTracker {
    /// An empty tracker; times up to `ceiling` are binned to the microsecond.
    #[must_use]
    pub fn new(ceiling: Duration) -> Self {
        RttTracker {
            sent: [None; SENT_SLOTS],
            chunks: [None; CHUNK_SLOTS],
            next_chunk: 0,
            hist: Histogram::new(usize::try_from(ceiling.as_micros().max(1)).unwrap_or(1)),
            unmatched: 0,
        }
    }

    /// A datagram the uplink sent at `now`.
    pub fn on_sent(&mut self, now: Instant, datagram: &[u8]) {
        if let Some((_, id)) = first_fragment_id(datagram, Kind::InferenceRequest) {
            let slot = id as usize % SENT_SLOTS;
            if let Some(s) = self.sent.get_mut(slot) {
                *s = Some((id, now));
            }
        }
    }

    /// A datagram the uplink authenticated (call before [`RttTracker::on_chunk_complete`]).
    pub fn on_authenticated(&mut self, datagram: &[u8]) {
        if let Some((h, id)) = first_fragment_id(datagram, Kind::Chunk) {
            if h.fragment_count > 1 {
                if let Some(s) = self.chunks.get_mut(self.next_chunk % CHUNK_SLOTS) {
                    *s = Some((h.counter, id));
                }
                self.next_chunk = self.next_chunk.wrapping_add(1);
            }
        }
    }

    /// `datagram`, read at `now`, completed a chunk message (accepted or refused by the
    /// scheduler): records the round trip of its request. Returns it.
    pub fn on_chunk_complete(&mut self, now: Instant, datagram: &[u8]) -> Option<Duration> {
        let h = Header::parse(datagram).ok()?;
        if h.kind != Kind::Chunk {
            return None;
        }
        let id = if h.fragment_count <= 1 {
            varint_u32(datagram.get(HEADER_LEN..)?)
        } else {
            let base = h.counter.checked_sub(u64::from(h.fragment_index))?;
            self.chunks
                .iter_mut()
                .find(|s| s.is_some_and(|(b, _)| b == base))
                .and_then(Option::take)
                .map(|(_, id)| id)
        };
        let found = id.and_then(|id| {
            let slot = self.sent.get_mut(id as usize % SENT_SLOTS)?;
            match *slot {
                Some((sid, t)) if sid == id => {
                    *slot = None;
                    Some(now - t)
                }
                _ => None,
            }
        });
        match found {
            Some(rtt) => self.hist.record(rtt.as_micros().max(0).unsigned_abs()),
            None => self.unmatched += 1,
        }
        found
    }

    /// The round trips so far, µs.
    #[must_use]
    pub fn summary(&self) -> Quantiles {
        self.hist.summary()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use seam_link_protocol::{Chunk, InferenceRequest, Key, Message, Method, Sender};

    fn request(id: u32) -> Message {
        Message::InferenceRequest(InferenceRequest {
            request_id: id,
            t_obs_us: 5,
            d_est: 8,
            s: 4,
            h: 24,
            method: Method::Async,
            state: seam_link_protocol::heapless::Vec::from_slice(&[0.0; 20]).unwrap(),
            plan: seam_link_protocol::heapless::Vec::new(),
            weights: seam_link_protocol::heapless::Vec::new(),
        })
    }

    fn chunk(id: u32, dof: usize) -> Message {
        let mut frames = seam_link_protocol::heapless::Vec::new();
        frames.resize(24 * dof, 0.25).unwrap();
        Message::Chunk(Chunk {
            request_id: id,
            t_obs_us: 5,
            dof: dof as u8,
            h: 24,
            flags: 0,
            frames,
        })
    }

    fn encode(s: &mut Sender, m: &Message) -> Vec<Vec<u8>> {
        let mut buf = vec![0u8; 8192];
        let n = s.encode(m, &mut buf).unwrap();
        seam_link_protocol::datagrams(&buf[..n])
            .map(<[u8]>::to_vec)
            .collect()
    }

    #[test]
    fn varints() {
        assert_eq!(varint_u32(&[0x00]), Some(0));
        assert_eq!(varint_u32(&[0x96, 0x01]), Some(150));
        assert_eq!(varint_u32(&[0xFF, 0xFF, 0xFF, 0xFF, 0x0F]), Some(u32::MAX));
        assert_eq!(varint_u32(&[0x80]), None);
        assert_eq!(varint_u32(&[0xFF, 0xFF, 0xFF, 0xFF, 0x1F]), None);
    }

    #[test]
    fn round_trip_of_single_and_fragmented_chunks() {
        let key = Key::new([3; 32]);
        let mut ctl = Sender::new(key.clone(), 0, 1);
        let mut pol = Sender::new(key, 1, 1);
        let mut rtt = RttTracker::new(Duration::from_secs(10));
        let t0 = Instant::from_millis(1_000);
        for d in encode(&mut ctl, &request(300)) {
            rtt.on_sent(t0, &d);
        }
        for d in encode(&mut ctl, &request(301)) {
            rtt.on_sent(t0 + Duration::from_millis(4), &d);
        }
        // A small robot's chunk fits one datagram.
        let one = encode(&mut pol, &chunk(300, 2));
        assert_eq!(one.len(), 1);
        rtt.on_authenticated(&one[0]);
        let got = rtt.on_chunk_complete(t0 + Duration::from_millis(20), &one[0]);
        assert_eq!(got, Some(Duration::from_millis(20)));
        // 20 DoF: two fragments, arriving last-first.
        let two = encode(&mut pol, &chunk(301, 20));
        assert_eq!(two.len(), 2);
        rtt.on_authenticated(&two[1]);
        rtt.on_authenticated(&two[0]);
        let got = rtt.on_chunk_complete(t0 + Duration::from_millis(30), &two[0]);
        assert_eq!(got, Some(Duration::from_millis(26)));
        // The same chunk again, or one for a request never sent, is unmatched.
        assert_eq!(rtt.on_chunk_complete(t0, &one[0]), None);
        let stray = encode(&mut pol, &chunk(999, 2));
        assert_eq!(rtt.on_chunk_complete(t0, &stray[0]), None);
        assert_eq!(rtt.unmatched, 2);
        let s = rtt.summary();
        assert_eq!((s.count, s.median, s.max), (2, 20_000, 26_000));
    }
}
