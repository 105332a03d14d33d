#![no_main]
//! The link datagram decoder (`seam_link_protocol::Receiver::receive_checked`).
//!
//! Byte 0 selects the mode. Even: the rest is one raw datagram, which must be refused
//! (the fuzzer does not know the key). Odd: the rest is a sequence of records
//! `len u16 LE, len bytes` (header and payload); each is signed with one of the receiver's
//! keys (the hello key, the open session's, an offered session's; chosen by the record's
//! length) so the fuzzer reaches the handshake's key choice, the opening of an offered
//! session, replay, reassembly, body decoding and validation. Any message the receiver
//! accepts must pass validation (a chunk: come checked by the receiver's configuration) and
//! survive encode → receive unchanged.

use libfuzzer_sys::fuzz_target;
use seam_hal::Instant;
use seam_link_protocol::*;

const KEY: [u8; 32] = [0x5a; 32];
const HELLO: [u8; 32] = [0x11; 32];
const OFFER: [u8; 32] = [0x22; 32];

fn config() -> LinkConfig {
    let Ok(c) = LinkConfig::new(4, 6) else {
        unreachable!()
    };
    c.with_limits(&[-2.0; 4], &[2.0; 4], 0.1).unwrap_or(c)
}

fuzz_target!(|data: &[u8]| {
    let Some((&mode, mut rest)) = data.split_first() else {
        return;
    };
    let keys = [Key::new(HELLO), Key::new(KEY), Key::new(OFFER)];
    let mut r = Receiver::new(Key::new(HELLO), config()).with_session(Key::new(KEY));
    r.offer(1, Key::new(OFFER));
    if mode & 1 == 0 {
        assert!(r.receive(Instant::ZERO, rest).is_err());
        return;
    }
    let mut now = 0u64;
    while let Some((len, tail)) = rest.split_first_chunk::<2>() {
        let n = usize::from(u16::from_le_bytes(*len)).min(tail.len());
        let (record, tail) = tail.split_at(n);
        rest = tail;
        let mut d = record.to_vec();
        let Some(key) = keys.get(n % keys.len()) else {
            return;
        };
        let tag = key.tag(&d);
        d.extend_from_slice(&tag);
        now += 10_000;
        if let Ok(Some(checked)) = r.receive_checked(Instant::from_micros(now), &d) {
            if let receiver::Checked::Chunk { chunk, .. } = &checked {
                assert!(chunk.checked_by(&config()));
            }
            let rx = checked.into_received();
            assert_eq!(config().validate(&rx.message), Ok(()));
            let mut out = vec![0u8; 8192];
            let mut s = Sender::new(Key::new(KEY), 200, 1);
            let used = s.encode(&rx.message, &mut out).unwrap();
            let mut r2 = Receiver::new(Key::new(KEY), config()).with_session(Key::new(KEY));
            let mut again = None;
            for dg in datagrams(&out[..used]) {
                again = r2.receive(Instant::ZERO, dg).unwrap();
            }
            assert_eq!(again.map(|x| x.message), Some(rx.message));
        }
    }
});
