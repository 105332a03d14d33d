#![no_main]
//! MIT-mode codec with arbitrary ranges and data.

use libfuzzer_sys::fuzz_target;
use seam_can_protocol::*;

fuzz_target!(|data: &[u8]| {
    let Some((head, frame)) = data.split_at_checked(20) else {
        return;
    };
    let f = |i: usize| f32::from_le_bytes([head[i], head[i + 1], head[i + 2], head[i + 3]]);
    let frame = &frame[..frame.len().min(8)];
    let dm = MitRanges::DM4310;
    // Exact round trips with the shipped ranges.
    if let Ok(c) = MitCommand::unpack(frame, &dm) {
        assert_eq!(c.pack(&dm).as_ref().map(|b| &b[..]), Ok(frame));
    }
    if let Ok(r) = MitReply::decode(frame, &dm) {
        let mut buf = [0; 8];
        let n = r.encode(&dm, &mut buf).unwrap();
        assert_eq!(&buf[..n], frame);
    }
    // Arbitrary ranges: finite results, no panic.
    if let Some(r) = MitRanges::new(f(0), f(4), f(8), f(12), f(16)) {
        if let Ok(c) = MitCommand::unpack(frame, &r) {
            assert!([c.p, c.v, c.kp, c.kd, c.t].iter().all(|x| x.is_finite()));
            let _ = c.pack(&r).unwrap();
        }
        if let Ok(reply) = MitReply::decode(frame, &r) {
            assert!([reply.p, reply.v, reply.t].iter().all(|x| x.is_finite()));
        }
        let cmd = MitCommand {
            p: f(0),
            v: f(4),
            kp: f(8),
            kd: f(12),
            t: f(16),
        };
        if let Ok(bytes) = cmd.pack(&r) {
            let _ = MitCommand::unpack(&bytes, &r);
        }
    }
});
