#![no_main]
//! Every CANopen and MIT decoder on a sequence of arbitrary frames, checked by the oracle of
//! the property tests.

use libfuzzer_sys::fuzz_target;

#[path = "../../can-protocol/tests/oracle/mod.rs"]
mod oracle;

fuzz_target!(|data: &[u8]| {
    let mut rest = data;
    while let Some((frame, tail)) = seam_fuzz::can_frame(rest) {
        oracle::decode_everything(&frame);
        rest = tail;
    }
});
