#![no_main]
//! Every CANopen decoder on a sequence of arbitrary frames.

use libfuzzer_sys::fuzz_target;
use seam_can_protocol::*;
use seam_hal::CanFrame;

fn check(f: &CanFrame) {
    if let Ok(m) = Nmt::parse(f) {
        assert_eq!(&m.emit(), f);
    }
    if let Ok(m) = SyncFrame::parse(f) {
        assert_eq!(&m.emit(), f);
    }
    if let Ok(m) = Rpdo1::parse(f) {
        assert_eq!(&m.emit(), f);
    }
    if let Ok(m) = Tpdo1::parse(f) {
        assert_eq!(&m.emit(), f);
        if let Ok(state) = m.statusword.power_state() {
            let _ = next_command(state, Controlword::FAULT_RESET);
            let _ = quick_stop(state);
        }
    }
    if let Ok(m) = Tpdo2::parse(f) {
        assert_eq!(&m.emit(), f);
    }
    if let Ok(m) = Emcy::parse(f) {
        assert_eq!(&m.emit(), f);
    }
    if let Ok(m) = Heartbeat::parse(f) {
        assert_eq!(&m.emit(), f);
    }
    for dir in [Direction::FromNodes, Direction::ToNodes] {
        if let Ok(m) = Message::parse(f, dir) {
            assert_eq!(m.direction(), dir);
            assert_eq!(Message::parse(&m.emit(), dir), Ok(m));
        }
    }
    if let Some(id) = f.standard_id().and_then(CobId::new) {
        if let Ok((function, Some(node))) = id.classify() {
            assert_eq!(CobId::of(function, node), Some(id));
        }
    }
}

fuzz_target!(|data: &[u8]| {
    let mut rest = data;
    while let Some((frame, tail)) = seam_fuzz::can_frame(rest) {
        check(&frame);
        rest = tail;
    }
});
