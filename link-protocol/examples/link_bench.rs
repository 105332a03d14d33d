//! Prints the cost of encoding and receiving messages on this machine.
//!
//! `cargo run -p seam-link-protocol --example link_bench --release`
#![allow(clippy::indexing_slicing)]

use std::hint::black_box;
use std::time::Instant as WallClock;

use seam_hal::Instant;
use seam_link_protocol::serial::{encode_frame, Feed, FrameDecoder, MAX_ENCODED, MAX_FRAME};
use seam_link_protocol::*;

fn main() {
    let key = Key::new([7; 32]);
    let mut frames = heapless::Vec::new();
    for k in 0..480 {
        frames.push((k % 13) as f32 * 0.1).unwrap_or_default();
    }
    let chunk = Message::Chunk(Chunk {
        request_id: 1,
        t_obs_us: 1_000_000,
        dof: 20,
        h: 24,
        flags: 0,
        frames,
    });
    let Ok(cfg) = LinkConfig::new(20, 24) else {
        return;
    };
    let mut buf = [0u8; 4096];
    let iters = 20_000u32;

    let mut s = Sender::new(key.clone(), 2, 1);
    let t = WallClock::now();
    let mut used = 0;
    for _ in 0..iters {
        used = s.encode(black_box(&chunk), &mut buf).unwrap_or(0);
    }
    let enc = t.elapsed().as_secs_f64() / f64::from(iters);

    // Re-encode with increasing counters so every datagram passes the replay window.
    let mut s = Sender::new(key.clone(), 2, 1);
    let mut all = Vec::new();
    for _ in 0..iters {
        let n = s.encode(&chunk, &mut buf).unwrap_or(0);
        all.push(buf[..n].to_vec());
    }
    let mut r = Receiver::new(key.clone(), cfg).with_session(key);
    let t = WallClock::now();
    for e in &all {
        for d in datagrams(e) {
            let _ = black_box(r.receive(Instant::ZERO, d));
        }
    }
    let dec = t.elapsed().as_secs_f64() / f64::from(iters);

    let mut frame = [0u8; MAX_FRAME];
    let dg = &all[0][..MAX_DATAGRAM];
    let t = WallClock::now();
    let mut dec_frames = 0u32;
    let mut fd: FrameDecoder<MAX_ENCODED> = FrameDecoder::new();
    for _ in 0..iters {
        let n = encode_frame(dg, &mut frame).unwrap_or(0);
        if let Feed::Frame { .. } = fd.feed(&frame[..n]) {
            dec_frames += 1;
        }
    }
    let cobs = t.elapsed().as_secs_f64() / f64::from(iters);

    println!("default chunk (20 DoF x 24 frames): {used} bytes in 2 datagrams");
    println!("encode chunk:  {:.1} us", enc * 1e6);
    println!(
        "receive chunk: {:.1} us (MAC, replay, reassembly, postcard, validation); {} delivered",
        dec * 1e6,
        r.counters().messages
    );
    println!(
        "COBS encode+decode of a 1472-byte datagram: {:.1} us ({dec_frames} frames)",
        cobs * 1e6
    );
}
