#![no_main]
//! The serial frame decoder (`seam_link_protocol::serial::FrameDecoder`) on an arbitrary
//! byte stream fed in pieces, every frame passed on to the datagram receiver; and the
//! round trip `encode_frame` → `FrameDecoder` of the input as one datagram.

use libfuzzer_sys::fuzz_target;
use seam_hal::Instant;
use seam_link_protocol::serial::{encode_frame, Feed, FrameDecoder, MAX_ENCODED, MAX_FRAME};
use seam_link_protocol::*;

fuzz_target!(|data: &[u8]| {
    let Ok(cfg) = LinkConfig::new(4, 6) else {
        return;
    };
    let mut r = Receiver::new(Key::new([0x5a; 32]), cfg).with_session(Key::new([0x5a; 32]));
    let mut dec: FrameDecoder<MAX_ENCODED> = FrameDecoder::new();
    let piece = usize::from(data.first().copied().unwrap_or(1)).max(1);
    for chunk in data.chunks(piece) {
        dec.feed_all(chunk, |f| {
            if let Ok(datagram) = f {
                assert!(datagram.len() <= MAX_ENCODED);
                assert!(r.receive(Instant::ZERO, datagram).is_err());
            }
        });
    }
    if !data.is_empty() && data.len() <= MAX_DATAGRAM {
        let mut buf = [0u8; MAX_FRAME];
        let n = encode_frame(data, &mut buf).unwrap();
        assert!(!buf[..n - 1].contains(&0));
        let mut dec: FrameDecoder<MAX_ENCODED> = FrameDecoder::new();
        match dec.feed(&buf[..n]) {
            Feed::Frame {
                datagram,
                remaining,
            } => {
                assert_eq!(datagram, data);
                assert!(remaining.is_empty());
            }
            _ => panic!("round trip failed"),
        }
    }
});
