//! The oracle of every CANopen and MIT decoder on one frame: whatever decodes re-encodes to
//! the frame (or, for SDO frames with don't-care bytes, to the same message), and nothing
//! panics. The property tests (`decoders.rs`) and the fuzz target `can_message` both run it.
#![allow(clippy::unwrap_used, clippy::indexing_slicing)]

use embedded_can::Frame;
use seam_can_protocol::*;
use seam_hal::CanFrame;

/// Whatever each of the message types decodes from frame `$f` re-encodes to it exactly.
macro_rules! assert_exact_reencoding {
    ($f:expr, $($message:ty),+) => {$(
        if let Ok(m) = <$message>::parse($f) {
            assert_eq!(&m.emit(), $f, "{}", stringify!($message));
        }
    )+};
}

/// Runs `f` through every decoder; checks the re-encoding of whatever decodes.
pub fn decode_everything(f: &CanFrame) {
    assert_exact_reencoding!(f, Nmt, SyncFrame, Rpdo1, Tpdo1, Tpdo2, Emcy, Heartbeat);
    // SDO frames carry don't-care bytes: compare the decoded form.
    if let Ok(m) = SdoRequest::parse(f) {
        assert_eq!(SdoRequest::parse(&m.emit()), Ok(m));
    }
    if let Ok(m) = SdoResponse::parse(f) {
        assert_eq!(SdoResponse::parse(&m.emit()), Ok(m));
    }
    for dir in [Direction::FromNodes, Direction::ToNodes] {
        if let Ok(m) = Message::parse(f, dir) {
            assert_eq!(m.direction(), dir);
            assert_eq!(Message::parse(&m.emit(), dir), Ok(m));
        }
    }
    if let Some(id) = f.standard_id().and_then(CobId::new) {
        if let Ok((function, Some(n))) = id.classify() {
            assert_eq!(CobId::of(function, n), Some(id));
        }
    }
    let r = MitRanges::DM4310;
    if let Ok(c) = MitCommand::unpack(f.data(), &r) {
        assert_eq!(c.pack(&r).as_ref().map(|b| &b[..]), Ok(f.data()));
    }
    if let Ok(reply) = MitReply::decode(f.data(), &r) {
        let mut buf = [0; 8];
        let n = reply.encode(&r, &mut buf).unwrap();
        assert_eq!(&buf[..n], f.data());
    }
    if let [a, b, ..] = *f.data() {
        if let Ok(state) = Statusword(u16::from_le_bytes([a, b])).power_state() {
            let _ = next_command(state, Controlword::FAULT_RESET);
            let _ = quick_stop(state);
        }
    }
}
