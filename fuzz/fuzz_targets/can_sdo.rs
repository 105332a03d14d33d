#![no_main]
//! SDO request and response decoders on arbitrary 0..=8-byte payloads.

use libfuzzer_sys::fuzz_target;
use seam_can_protocol::*;
use seam_hal::CanFrame;

fuzz_target!(|data: &[u8]| {
    let Some((&node, payload)) = data.split_first() else {
        return;
    };
    let payload = &payload[..payload.len().min(8)];
    let node = u16::from(node & 0x7F);
    for base in [0x580u16, 0x600] {
        let Some(frame) = CanFrame::new_standard(base + node, payload) else {
            continue;
        };
        if let Ok(req) = SdoRequest::parse(&frame) {
            assert_eq!(base, 0x600);
            assert_eq!(SdoRequest::parse(&req.emit()), Ok(req));
        }
        if let Ok(resp) = SdoResponse::parse(&frame) {
            assert_eq!(base, 0x580);
            assert_eq!(SdoResponse::parse(&resp.emit()), Ok(resp));
        }
    }
});
