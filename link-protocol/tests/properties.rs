//! Property tests: the decoder never panics on arbitrary input, never accepts a mutated
//! authenticated datagram, and the replay window matches a simple model.
#![allow(clippy::unwrap_used, clippy::indexing_slicing)]

use std::collections::BTreeSet;

use proptest::prelude::*;
use seam_hal::Instant;
use seam_link_protocol::replay::ReplayWindow;
use seam_link_protocol::serial::{encode_frame, Feed, FrameDecoder, MAX_ENCODED, MAX_FRAME};
use seam_link_protocol::*;

const KEY: [u8; 32] = [0x5a; 32];

fn receiver() -> Receiver {
    Receiver::new(Key::new(KEY), LinkConfig::new(4, 6).unwrap()).with_session(Key::new(KEY))
}

fn valid_datagrams() -> Vec<Vec<u8>> {
    let mut s = Sender::new(Key::new(KEY), 3, 1);
    let frames = heapless::Vec::from_slice(&[0.5f32; 24]).unwrap();
    let msgs = [
        Message::TimeSyncRequest(TimeSyncRequest { t1_us: 99 }),
        Message::Chunk(Chunk {
            request_id: 1,
            t_obs_us: 5,
            dof: 4,
            h: 6,
            flags: 0,
            frames,
        }),
        Message::Reject(Reject {
            reason: RejectReason::BadMac,
            counter: 1,
            request_id: 0,
        }),
    ];
    msgs.iter()
        .map(|m| {
            let mut out = vec![0u8; 2048];
            let n = s.encode(m, &mut out).unwrap();
            out.truncate(n);
            out
        })
        .collect()
}

#[derive(Debug, Clone)]
enum Mutation {
    Flip(usize, u8),
    Truncate(usize),
    Append(Vec<u8>),
    Insert(usize, u8),
    Remove(usize),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        (any::<usize>(), 1u8..=255).prop_map(|(p, x)| Mutation::Flip(p, x)),
        any::<usize>().prop_map(Mutation::Truncate),
        proptest::collection::vec(any::<u8>(), 1..40).prop_map(Mutation::Append),
        (any::<usize>(), any::<u8>()).prop_map(|(p, b)| Mutation::Insert(p, b)),
        any::<usize>().prop_map(Mutation::Remove),
    ]
}

fn apply(d: &[u8], m: &Mutation) -> Vec<u8> {
    let mut v = d.to_vec();
    match m {
        Mutation::Flip(p, x) => {
            let i = p % v.len();
            v[i] ^= x;
        }
        Mutation::Truncate(p) => v.truncate(p % v.len()),
        Mutation::Append(b) => v.extend_from_slice(b),
        Mutation::Insert(p, b) => v.insert(p % (v.len() + 1), *b),
        Mutation::Remove(p) => {
            v.remove(p % v.len());
        }
    }
    v
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

    #[test]
    fn arbitrary_bytes_are_refused(bytes in proptest::collection::vec(any::<u8>(), 0..1600)) {
        let mut r = receiver();
        prop_assert!(r.receive(Instant::ZERO, &bytes).is_err());
        prop_assert_eq!(r.counters().total_dropped(), 1);
    }

    #[test]
    fn arbitrary_bytes_with_valid_header_are_refused(
        kind in 1u8..=8, count in 1u8..=4, index in 0u8..4, len in 0u16..6000,
        tail in proptest::collection::vec(any::<u8>(), 16..1460),
    ) {
        let mut d = vec![0x53, VERSION, kind, 3, 9, 0, 0, 0, 0, 0, 0, 0, index, count];
        d.extend_from_slice(&len.to_le_bytes());
        d.extend_from_slice(&tail);
        let mut r = receiver();
        prop_assert!(r.receive(Instant::ZERO, &d).is_err());
    }

    #[test]
    fn mutated_datagrams_are_never_accepted(which in 0usize..3, m in mutation()) {
        let dgs = valid_datagrams();
        let original = &dgs[which];
        let bad = apply(original, &m);
        prop_assume!(bad != *original);
        let mut r = receiver();
        prop_assert!(r.receive(Instant::ZERO, &bad).is_err(), "accepted {:?}", m);
        // The original still passes afterwards: the mutation did not consume its counter.
        prop_assert!(r.receive(Instant::ZERO, original).unwrap().is_some());
    }

    #[test]
    fn mutated_fragment_never_yields_a_message(k in 0usize..2, m in mutation()) {
        let cfg = LinkConfig::new(20, 24).unwrap();
        let chunk = Message::Chunk(Chunk {
            request_id: 1,
            t_obs_us: 5,
            dof: 20,
            h: 24,
            flags: 0,
            frames: heapless::Vec::from_slice(&[0.5f32; 480]).unwrap(),
        });
        let mut out = vec![0u8; 4096];
        let n = Sender::new(Key::new(KEY), 3, 1).encode(&chunk, &mut out).unwrap();
        let mut dgs: Vec<Vec<u8>> = datagrams(&out[..n]).map(<[u8]>::to_vec).collect();
        prop_assert_eq!(dgs.len(), 2);
        let bad = apply(&dgs[k], &m);
        prop_assume!(bad != dgs[k]);
        dgs[k] = bad;
        let mut r = Receiver::new(Key::new(KEY), cfg).with_session(Key::new(KEY));
        for d in &dgs {
            prop_assert!(!matches!(r.receive(Instant::ZERO, d), Ok(Some(_))));
        }
        prop_assert!(r.counters().total_dropped() >= 1);
        prop_assert_eq!(r.counters().messages, 0);
    }

    #[test]
    fn frame_decoder_survives_any_stream(bytes in proptest::collection::vec(any::<u8>(), 0..3000)) {
        let mut dec: FrameDecoder<64> = FrameDecoder::new();
        let mut input = &bytes[..];
        let mut steps = 0;
        loop {
            steps += 1;
            prop_assert!(steps <= bytes.len() + 1);
            match dec.feed(input) {
                Feed::Consumed => break,
                Feed::Frame { datagram, remaining } => {
                    prop_assert!(datagram.len() <= 64);
                    input = remaining;
                }
                Feed::Error { remaining, .. } => input = remaining,
            }
        }
    }

    #[test]
    fn frames_round_trip(d in proptest::collection::vec(any::<u8>(), 1..MAX_DATAGRAM)) {
        let mut buf = vec![0u8; MAX_FRAME];
        let n = encode_frame(&d, &mut buf).unwrap();
        prop_assert!(!buf[..n - 1].contains(&0));
        let mut dec: FrameDecoder<MAX_ENCODED> = FrameDecoder::new();
        match dec.feed(&buf[..n]) {
            Feed::Frame { datagram, remaining } => {
                prop_assert_eq!(datagram, &d[..]);
                prop_assert!(remaining.is_empty());
            }
            other => prop_assert!(false, "{:?}", other),
        }
    }

    #[test]
    fn replay_window_matches_model(counters in proptest::collection::vec(0u64..300, 1..200)) {
        let mut w = ReplayWindow::new();
        let mut seen = BTreeSet::new();
        let mut highest: Option<u64> = None;
        for c in counters {
            let fresh = !seen.contains(&c);
            let in_window = highest.is_none_or(|h| c + 64 > h);
            let ok = w.accept(c).is_ok();
            prop_assert_eq!(ok, fresh && in_window, "counter {}", c);
            if ok {
                seen.insert(c);
                highest = Some(highest.map_or(c, |h| h.max(c)));
            }
        }
    }
}
