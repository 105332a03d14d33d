//! End-to-end tests of the datagram path: encode → (network) → receive, every refusal
//! class with its own error and counter, fragmentation and serial framing.
#![allow(clippy::unwrap_used, clippy::indexing_slicing)]

use seam_hal::{Duration, Instant};
use seam_link_protocol::serial::{encode_frame, FrameDecoder, MAX_ENCODED, MAX_FRAME};
use seam_link_protocol::*;

const KEY: [u8; 32] = [0x42; 32];
const DOF: u8 = 20;
const H: u8 = 24;

fn config() -> LinkConfig {
    LinkConfig::new(DOF, H)
        .unwrap()
        .with_limits(&[-3.0; 20], &[3.0; 20], 0.1)
        .unwrap()
}

/// A receiver whose hello key and session key are both `KEY` (the derivation is
/// `session`'s; here one key stands for both).
fn receiver() -> Receiver {
    Receiver::new(Key::new(KEY), config()).with_session(Key::new(KEY))
}

fn sender(first: u64) -> Sender {
    Sender::new(Key::new(KEY), 1, first)
}

/// A chunk of `value(frame, dof)`.
fn chunk_of(value: impl Fn(usize, usize) -> f32) -> Chunk {
    let mut frames = heapless::Vec::new();
    for j in 0..usize::from(H) {
        for i in 0..usize::from(DOF) {
            frames.push(value(j, i)).unwrap();
        }
    }
    Chunk {
        request_id: 9,
        t_obs_us: 1_000_000,
        dof: DOF,
        h: H,
        flags: 0,
        frames,
    }
}

fn chunk(value: impl Fn(usize, usize) -> f32) -> Message {
    Message::Chunk(chunk_of(value))
}

fn request() -> Message {
    let plan_frames = usize::from(H) - 4;
    let mut plan = heapless::Vec::new();
    for k in 0..plan_frames * usize::from(DOF) {
        plan.push((k % 7) as f32 * 0.25).unwrap();
    }
    let mut weights = heapless::Vec::new();
    for k in 0..usize::from(H) {
        weights.push(if k < 8 { 1.0 } else { 0.0 }).unwrap();
    }
    Message::InferenceRequest(InferenceRequest {
        request_id: 9,
        t_obs_us: 1_000_000,
        d_est: 8,
        s: 4,
        h: H,
        method: Method::Train,
        state: heapless::Vec::from_slice(&[0.5; 20]).unwrap(),
        plan,
        weights,
    })
}

fn all_messages() -> Vec<Message> {
    vec![
        Message::Hello(Hello {
            protocol_version: VERSION,
            dof: DOF,
            h: H,
            s: 4,
            frame_period_us: 100_000,
            servo_period_us: 4_000,
            nonce: [1; 16],
            echo: NO_SESSION,
        }),
        request(),
        chunk(|j, i| (j as f32 - i as f32) / 16.0),
        Message::TimeSyncRequest(TimeSyncRequest { t1_us: 123 }),
        Message::TimeSyncReply(TimeSyncReply {
            t1_us: 123,
            t2_us: 5_000_456,
            t3_us: 5_000_500,
        }),
        Message::Status(Status {
            state: RunState::Running,
            t_us: 4_000_000,
            counters: StatusCounters {
                requests_sent: 10,
                chunks_received: 9,
                chunks_executed: 8,
                chunks_stale: 1,
                underruns: 1,
                dropped: core::array::from_fn(|i| i as u32),
                ..StatusCounters::default()
            },
        }),
        Message::Telemetry(Telemetry {
            t_us: 77,
            d_est: 8,
            d_median: 7.5,
            d_p95: 11.0,
            tracking_error_max: 0.002,
            servo_overruns: 0,
        }),
        Message::Reject(Reject {
            reason: RejectReason::Stale,
            counter: 4,
            request_id: 3,
        }),
    ]
}

/// Encodes `msg` and returns its datagrams.
fn encode(s: &mut Sender, msg: &Message) -> Vec<Vec<u8>> {
    let mut out = vec![0u8; 8192];
    let n = s.encode(msg, &mut out).unwrap();
    datagrams(&out[..n]).map(<[u8]>::to_vec).collect()
}

fn deliver(r: &mut Receiver, now: Instant, dgs: &[Vec<u8>]) -> Option<Message> {
    let mut got = None;
    for (k, d) in dgs.iter().enumerate() {
        match r.receive(now, d).unwrap() {
            Some(rx) => {
                assert_eq!(
                    k,
                    dgs.len() - 1,
                    "message released before its last fragment"
                );
                got = Some(rx.message);
            }
            None => assert!(k < dgs.len() - 1),
        }
    }
    got
}

#[test]
fn every_message_round_trips() {
    let (mut s, mut r) = (sender(1), receiver());
    for msg in all_messages() {
        let dgs = encode(&mut s, &msg);
        assert!(dgs.iter().all(|d| d.len() <= MAX_DATAGRAM));
        assert_eq!(deliver(&mut r, Instant::ZERO, &dgs), Some(msg));
    }
    assert_eq!(r.counters().messages, 8);
    assert_eq!(r.counters().total_dropped(), 0);
}

#[test]
fn default_chunk_needs_two_fragments_max_chunk_three() {
    let mut s = sender(1);
    let dgs = encode(&mut s, &chunk(|_, _| 0.0));
    // 24 × 20 × 4 = 1920 float bytes + 9 bytes of fields, flags and lengths.
    assert_eq!(dgs.len(), 2);
    assert_eq!(dgs[0].len(), 1472);
    assert_eq!(dgs[1].len(), 16 + (1929 - 1440) + 16);

    let cfg = LinkConfig::new(32, 32).unwrap();
    let mut r = Receiver::new(Key::new(KEY), cfg).with_session(Key::new(KEY));
    let big = Message::Chunk(Chunk {
        request_id: 1,
        t_obs_us: 2,
        dof: 32,
        h: 32,
        flags: 0,
        frames: heapless::Vec::from_slice(&[1.5; 1024]).unwrap(),
    });
    let dgs = encode(&mut s, &big);
    assert_eq!(dgs.len(), 3);
    // Reverse order: reassembly does not depend on arrival order.
    let rev: Vec<Vec<u8>> = dgs.iter().rev().cloned().collect();
    assert_eq!(r.receive(Instant::ZERO, &rev[0]), Ok(None));
    assert_eq!(r.receive(Instant::ZERO, &rev[1]), Ok(None));
    assert_eq!(
        r.receive(Instant::ZERO, &rev[2]).unwrap().unwrap().message,
        big
    );
}

#[test]
fn lost_fragment_drops_message_after_timeout() {
    let (mut s, mut r) = (sender(1), receiver());
    let dgs = encode(&mut s, &chunk(|_, _| 0.0));
    assert_eq!(r.receive(Instant::from_millis(0), &dgs[0]), Ok(None));
    r.poll(Instant::from_millis(100));
    assert_eq!(r.counters().incomplete_dropped, 1);
    // The late second fragment opens a new (never completed) reassembly, not a message.
    assert_eq!(r.receive(Instant::from_millis(101), &dgs[1]), Ok(None));
    let next = encode(&mut s, &chunk(|_, _| 1.0));
    assert!(deliver(&mut r, Instant::from_millis(110), &next).is_some());
    r.poll(Instant::from_millis(1000));
    assert_eq!(r.counters().incomplete_dropped, 2);
}

fn expect(r: &mut Receiver, d: &[u8], e: DecodeError) {
    let before = r.counters().count(e);
    assert_eq!(r.receive(Instant::ZERO, d), Err(e));
    assert_eq!(r.counters().count(e), before + 1, "{e:?} not counted");
}

fn one(s: &mut Sender, msg: &Message) -> Vec<u8> {
    let mut d = encode(s, msg);
    assert_eq!(d.len(), 1);
    d.remove(0)
}

fn sync_req() -> Message {
    Message::TimeSyncRequest(TimeSyncRequest { t1_us: 1 })
}

#[test]
fn truncated_and_oversized() {
    let (mut s, mut r) = (sender(1), receiver());
    let d = one(&mut s, &sync_req());
    expect(&mut r, &d[..31], DecodeError::Truncated);
    expect(&mut r, &d[..d.len() - 1], DecodeError::Truncated);
    let mut long = d.clone();
    long.push(0);
    expect(&mut r, &long, DecodeError::Oversized);
    expect(&mut r, &vec![0u8; MAX_DATAGRAM + 1], DecodeError::Oversized);
    // The intact datagram still passes: none of the above touched the replay window.
    assert!(r.receive(Instant::ZERO, &d).unwrap().is_some());
}

#[test]
fn header_refusals() {
    let (mut s, mut r) = (sender(1), receiver());
    let d = one(&mut s, &sync_req());
    let mut bad = d.clone();
    bad[0] = 0x00;
    expect(&mut r, &bad, DecodeError::BadMagic);
    let mut bad = d.clone();
    bad[1] = VERSION + 1;
    expect(&mut r, &bad, DecodeError::BadVersion);
    let mut bad = d.clone();
    bad[2] = 99;
    expect(&mut r, &bad, DecodeError::UnknownKind);
    let mut bad = d.clone();
    bad[13] = 2;
    expect(&mut r, &bad, DecodeError::BadFragment);
    assert_eq!(
        r.last_reject(),
        None,
        "unauthenticated garbage is never answered"
    );
}

#[test]
fn bad_mac_does_not_poison_replay_window() {
    let mut s = sender(5);
    let mut r = receiver();
    let good = one(&mut s, &sync_req());
    // A forgery claiming counter 1000 (far ahead) must not move the window.
    let mut forged = one(&mut sender(1000), &sync_req());
    forged[20] ^= 0x01; // MAC byte
    expect(&mut r, &forged, DecodeError::BadMac);
    let mut wrong_key = vec![0u8; 64];
    let n = Sender::new(Key::new([0x43; 32]), 1, 2000)
        .encode(&sync_req(), &mut wrong_key)
        .unwrap();
    expect(&mut r, &wrong_key[..n], DecodeError::BadMac);
    assert!(r.receive(Instant::ZERO, &good).unwrap().is_some());
    assert_eq!(r.last_reject(), None);
}

#[test]
fn duplicate_replay_and_reordering() {
    let (mut s, mut r) = (sender(1), receiver());
    let dgs: Vec<Vec<u8>> = (0..70).map(|_| one(&mut s, &sync_req())).collect();
    // Reordering within the window is accepted.
    assert!(r.receive(Instant::ZERO, &dgs[10]).unwrap().is_some());
    assert!(r.receive(Instant::ZERO, &dgs[3]).unwrap().is_some());
    // Duplicate (network duplication): same datagram twice.
    expect(&mut r, &dgs[10], DecodeError::Duplicate);
    for d in &dgs[11..70] {
        assert!(r.receive(Instant::ZERO, d).unwrap().is_some());
    }
    // Replay of an already accepted datagram, still inside the window.
    expect(&mut r, &dgs[40], DecodeError::Duplicate);
    // Replay of an old datagram, beyond the window (counter 4 vs highest 70).
    expect(&mut r, &dgs[3], DecodeError::TooOld);
    // Reordered beyond the window: never seen, but 64 or more behind (counter 2).
    expect(&mut r, &dgs[1], DecodeError::TooOld);
    // Within the window and unseen is still fine: counter 10 (index 9) is 60 behind.
    assert!(r.receive(Instant::ZERO, &dgs[9]).unwrap().is_some());
    let rej = r.last_reject();
    assert_eq!(rej, None);
    expect(&mut r, &dgs[9], DecodeError::Duplicate);
    assert_eq!(
        r.last_reject(),
        Some(Reject {
            reason: RejectReason::Duplicate,
            counter: 10,
            request_id: 0
        })
    );
}

#[test]
fn too_many_senders() {
    let mut r = receiver();
    for id in 0..4u8 {
        let d = one(&mut Sender::new(Key::new(KEY), id, 1), &sync_req());
        assert!(r.receive(Instant::ZERO, &d).unwrap().is_some());
    }
    let d = one(&mut Sender::new(Key::new(KEY), 4, 1), &sync_req());
    expect(&mut r, &d, DecodeError::TooManySenders);
    // A new session starts with empty windows.
    r.open(Key::new(KEY));
    assert!(r.receive(Instant::ZERO, &d).unwrap().is_some());
}

#[test]
fn hellos_skip_the_replay_window_and_are_one_fragment() {
    let mut r = receiver();
    let hello = all_messages().remove(0);
    let d = one(&mut Sender::new(Key::new(KEY), 1, 0), &hello);
    for _ in 0..3 {
        assert!(r.receive(Instant::ZERO, &d).unwrap().is_some());
    }
    assert_eq!(r.last_reject(), None);
    // A Hello claiming two fragments is refused before the MAC.
    let mut two = d.clone();
    two[13] = 2;
    expect(&mut r, &two, DecodeError::BadFragment);
    // Even when the fragment fields are consistent and the datagram is short of them:
    // fragment 0 of 2 of a 1,441-byte body in 100 bytes is refused as a Hello that is not
    // one fragment, before its length is looked at.
    let mut d2 = vec![0x53, VERSION, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 2];
    d2.extend_from_slice(&1441u16.to_le_bytes());
    d2.resize(100, 0);
    expect(&mut r, &d2, DecodeError::BadFragment);
    // Nor is it ever answered when refused.
    let mut bad = d.clone();
    let last = bad.len() - 1;
    bad[last] ^= 1;
    expect(&mut r, &bad, DecodeError::BadMac);
    assert_eq!(r.last_reject(), None);
}

#[test]
fn an_offered_session_opens_with_its_first_datagram() {
    let hello = Key::new([1; 32]);
    let (old, new) = (Key::new([2; 32]), Key::new([3; 32]));
    let mut r = Receiver::new(hello.clone(), config());
    // No session: data datagrams fail the MAC, Hellos pass.
    let d_old = one(&mut Sender::new(old.clone(), 1, 1), &sync_req());
    expect(&mut r, &d_old, DecodeError::BadMac);
    assert!(r
        .receive(
            Instant::ZERO,
            &one(&mut Sender::new(hello, 1, 0), &all_messages()[0])
        )
        .unwrap()
        .is_some());
    r.open(old.clone());
    assert!(r.receive(Instant::ZERO, &d_old).unwrap().is_some());
    // A session offered in slot 2: the open one goes on until a datagram verifies under
    // the offer, which then is the session, with fresh windows (counter 1 again).
    r.offer(2, new.clone());
    let d_old2 = one(&mut Sender::new(old.clone(), 1, 2), &sync_req());
    assert!(r.receive(Instant::ZERO, &d_old2).unwrap().is_some());
    assert_eq!(r.opened(), None);
    let d_new = one(&mut Sender::new(new.clone(), 1, 1), &sync_req());
    assert!(r.receive(Instant::ZERO, &d_new).unwrap().is_some());
    assert_eq!(r.opened(), Some(2));
    assert!(r.has_session());
    // The old session's datagrams no longer verify; the offer is gone.
    let d_old3 = one(&mut Sender::new(old, 1, 3), &sync_req());
    expect(&mut r, &d_old3, DecodeError::BadMac);
    expect(&mut r, &d_new, DecodeError::Duplicate);
    assert_eq!(r.opened(), None);
    r.close();
    expect(
        &mut r,
        &one(&mut Sender::new(new, 1, 2), &sync_req()),
        DecodeError::BadMac,
    );
}

#[test]
fn malformed_body() {
    // An authenticated datagram whose body is not a TimeSyncRequest (a lone
    // continuation byte), built by hand.
    let key = Key::new(KEY);
    let mut d = vec![
        0x53, VERSION, 4, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 0, 0x80,
    ];
    let tag = key.tag(&d);
    d.extend_from_slice(&tag);
    let mut r = receiver();
    expect(&mut r, &d, DecodeError::Malformed);
    assert_eq!(
        r.last_reject().map(|j| j.reason),
        Some(RejectReason::Malformed)
    );
}

#[test]
fn shape_non_finite_and_limits() {
    let (mut s, mut r) = (sender(1), receiver());
    // Wrong shape: a chunk for 19 DoF.
    let mut c = chunk_of(|_, _| 0.0);
    c.dof = 19;
    c.frames.truncate(19 * 24);
    let dgs = encode(&mut s, &Message::Chunk(c));
    assert_eq!(r.receive(Instant::ZERO, &dgs[0]), Ok(None));
    expect(&mut r, &dgs[1], DecodeError::WrongShape);
    // Counts inconsistent: dof and h right, one frame short.
    let mut c = chunk_of(|_, _| 0.0);
    c.frames.truncate(20 * 23);
    let dgs = encode(&mut s, &Message::Chunk(c));
    assert_eq!(r.receive(Instant::ZERO, &dgs[0]), Ok(None));
    expect(&mut r, &dgs[1], DecodeError::WrongShape);
    assert_eq!(r.last_reject().map(|j| j.request_id), Some(9));
    // NaN and infinity.
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let dgs = encode(
            &mut s,
            &chunk(move |j, i| if j == 23 && i == 19 { bad } else { 0.0 }),
        );
        assert_eq!(r.receive(Instant::ZERO, &dgs[0]), Ok(None));
        expect(&mut r, &dgs[1], DecodeError::NonFinite);
    }
    // Beyond limits: 3.0 + margin 0.1 passes, 3.2 does not.
    let dgs = encode(
        &mut s,
        &chunk(|j, i| if j == 5 && i == 2 { 3.09 } else { 0.0 }),
    );
    assert!(deliver(&mut r, Instant::ZERO, &dgs).is_some());
    let dgs = encode(
        &mut s,
        &chunk(|j, i| if j == 5 && i == 2 { -3.2 } else { 0.0 }),
    );
    assert_eq!(r.receive(Instant::ZERO, &dgs[0]), Ok(None));
    expect(&mut r, &dgs[1], DecodeError::OutOfLimits);
    // A request whose state is beyond limits.
    let Message::InferenceRequest(mut q) = request() else {
        unreachable!()
    };
    q.state[0] = 10.0;
    let dgs = encode(&mut s, &Message::InferenceRequest(q));
    assert_eq!(r.receive(Instant::ZERO, &dgs[0]), Ok(None));
    expect(&mut r, &dgs[1], DecodeError::OutOfLimits);
    // A Hello of another robot passes (the handshake judges it), one with s > h does not.
    let hello = |dof, s| {
        Message::Hello(Hello {
            protocol_version: VERSION,
            dof,
            h: 24,
            s,
            frame_period_us: 100_000,
            servo_period_us: 4_000,
            nonce: [1; 16],
            echo: NO_SESSION,
        })
    };
    assert!(r
        .receive(Instant::ZERO, &one(&mut s, &hello(7, 4)))
        .unwrap()
        .is_some());
    expect(
        &mut r,
        &one(&mut s, &hello(20, 25)),
        DecodeError::WrongShape,
    );
}

#[test]
fn counters_are_per_reason() {
    let (mut s, mut r) = (sender(1), receiver());
    let d = one(&mut s, &sync_req());
    expect(&mut r, &d[..10], DecodeError::Truncated);
    expect(&mut r, &d[..10], DecodeError::Truncated);
    let mut m = d.clone();
    m[30] ^= 0xff;
    expect(&mut r, &m, DecodeError::BadMac);
    let c = r.counters();
    assert_eq!(c.count(DecodeError::Truncated), 2);
    assert_eq!(c.count(DecodeError::BadMac), 1);
    assert_eq!(c.total_dropped(), 3);
    assert_eq!(c.datagrams_accepted, 0);
}

#[test]
fn serial_stream_with_garbage_between_frames() {
    let mut s = sender(1);
    let mut stream = vec![0x13, 0x37, 0x00]; // line noise before the first frame
    let msgs = [chunk(|j, _| j as f32 / 8.0), sync_req()];
    let mut expected = 0;
    for m in &msgs {
        for d in encode(&mut s, m) {
            let mut f = vec![0u8; MAX_FRAME];
            let n = encode_frame(&d, &mut f).unwrap();
            stream.extend_from_slice(&f[..n]);
            stream.extend_from_slice(&[0xde, 0xad, 0x00]); // garbage frame
            expected += 1;
        }
    }
    let mut dec: FrameDecoder<MAX_ENCODED> = FrameDecoder::new();
    let mut r = receiver();
    let (mut frames, mut errors, mut got) = (0, 0, Vec::new());
    // Feed in 7-byte pieces to cross frame boundaries.
    for piece in stream.chunks(7) {
        dec.feed_all(piece, |f| match f {
            Ok(datagram) => {
                frames += 1;
                match r.receive(Instant::ZERO, datagram) {
                    Ok(Some(rx)) => got.push(rx.message),
                    Ok(None) => {}
                    Err(_) => errors += 1,
                }
            }
            Err(_) => errors += 1,
        });
    }
    assert_eq!(got, msgs.to_vec());
    assert!(frames >= expected);
    // 0x13 0x37 and each 0xde 0xad decode as (garbage) frames and fail the length check.
    assert_eq!(errors, 1 + expected);
    let _ = Duration::ZERO;
}

/// A chunk whose flags byte sets a reserved bit is refused as Malformed and counted; the
/// same chunk with only the divergence bit arrives with it.
#[test]
fn a_reserved_chunk_flag_is_malformed_and_counted() {
    let (mut s, mut r) = (sender(1), receiver());
    let mut c = chunk_of(|_, _| 0.25);
    c.flags = Chunk::DIVERGED;
    let marked = Message::Chunk(c.clone());
    assert_eq!(
        deliver(&mut r, Instant::ZERO, &encode(&mut s, &marked)),
        Some(marked)
    );
    c.flags = 0x04;
    let dgs = encode(&mut s, &Message::Chunk(c));
    let mut errors = Vec::new();
    for d in &dgs {
        if let Err(e) = r.receive(Instant::ZERO, d) {
            errors.push(e);
        }
    }
    assert_eq!(errors, [DecodeError::Malformed]);
    assert_eq!(r.counters().count(DecodeError::Malformed), 1);
    assert_eq!(r.counters().messages, 1);
}
