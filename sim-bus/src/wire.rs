//! Time a frame takes on the wire.
//!
//! Two models: the worst case with maximal bit stuffing ([`seam_hal::can::worst_case_bits`],
//! the figure bus-load budgets are made with), and the exact count for the frame's actual bits
//! (the stuff bits a real controller inserts after five equal bits, computed over SOF through
//! the CRC with the CRC-15 of ISO 11898-1).

use embedded_can::{Frame, Id};
use seam_hal::can::CanFrame;
use seam_hal::Duration;

/// How many bits a frame occupies on the bus.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum BitTiming {
    /// Worst case with maximal bit stuffing: 135 bits for an 8-byte standard frame.
    #[default]
    WorstCase,
    /// The exact bit count of this frame, with its real stuff bits.
    Exact,
}

impl BitTiming {
    /// Bits on the wire for `frame`, including the 3-bit interframe space.
    #[must_use]
    pub fn bits(self, frame: &CanFrame) -> u32 {
        match self {
            BitTiming::WorstCase => frame.worst_case_bits(),
            BitTiming::Exact => exact_bits(frame),
        }
    }
}

/// Bits after the CRC that are never stuffed: CRC delimiter, ACK slot, ACK delimiter, 7 EOF
/// bits and the 3-bit interframe space.
const TAIL_BITS: u32 = 13;

/// Bits of an error frame that follow a corrupted frame: 6-bit error flag, 8-bit delimiter
/// and the 3-bit interframe space.
pub const ERROR_FRAME_BITS: u32 = 17;

/// The exact number of bits `frame` occupies on the wire, stuff bits and interframe space
/// included.
#[must_use]
pub fn exact_bits(frame: &CanFrame) -> u32 {
    let mut bits = BitWriter::default();
    bits.push(false); // SOF
    match frame.id() {
        Id::Standard(s) => {
            bits.push_value(u32::from(s.as_raw()), 11);
            bits.push(frame.is_remote_frame()); // RTR
            bits.push(false); // IDE
            bits.push(false); // r0
        }
        Id::Extended(e) => {
            let raw = e.as_raw();
            bits.push_value(raw >> 18, 11);
            bits.push(true); // SRR
            bits.push(true); // IDE
            bits.push_value(raw & 0x3_FFFF, 18);
            bits.push(frame.is_remote_frame()); // RTR
            bits.push(false); // r1
            bits.push(false); // r0
        }
    }
    bits.push_value(frame.dlc() as u32, 4);
    for &b in frame.data() {
        bits.push_value(u32::from(b), 8);
    }
    let crc = bits.crc;
    bits.push_value_no_crc(u32::from(crc), 15);
    bits.count + bits.stuffed + TAIL_BITS
}

/// Serialises bits while counting stuff bits and running the CAN CRC-15.
#[derive(Default)]
struct BitWriter {
    count: u32,
    stuffed: u32,
    last: Option<bool>,
    run: u32,
    crc: u16,
}

impl BitWriter {
    fn push(&mut self, bit: bool) {
        self.crc_bit(bit);
        self.stuff_bit(bit);
    }

    fn push_value(&mut self, value: u32, width: u32) {
        for i in (0..width).rev() {
            self.push((value >> i) & 1 == 1);
        }
    }

    fn push_value_no_crc(&mut self, value: u32, width: u32) {
        for i in (0..width).rev() {
            self.stuff_bit((value >> i) & 1 == 1);
        }
    }

    fn crc_bit(&mut self, bit: bool) {
        let next = bit ^ ((self.crc >> 14) & 1 == 1);
        self.crc = (self.crc << 1) & 0x7FFF;
        if next {
            self.crc ^= 0x4599;
        }
    }

    fn stuff_bit(&mut self, bit: bool) {
        self.count += 1;
        if self.last == Some(bit) {
            self.run += 1;
        } else {
            self.last = Some(bit);
            self.run = 1;
        }
        if self.run == 5 {
            // The stuff bit is the complement and starts a new run of length one.
            self.stuffed += 1;
            self.last = Some(!bit);
            self.run = 1;
        }
    }
}

/// Time `bits` take at `bitrate` bit/s, rounded up to whole microseconds.
#[must_use]
pub fn wire_time(bits: u32, bitrate: u32) -> Duration {
    let rate = u64::from(bitrate.max(1));
    let us = (u64::from(bits) * 1_000_000).div_ceil(rate);
    Duration::from_micros(i64::try_from(us).unwrap_or(i64::MAX))
}

/// The arbitration priority of a frame: lower wins. The key follows the arbitration field
/// bit by bit (base identifier, RTR/SRR, IDE, extension, RTR), so a standard frame beats an
/// extended frame with the same base identifier and a data frame beats a remote frame.
#[must_use]
pub fn arbitration_key(frame: &CanFrame) -> u64 {
    let (base, b12, ide, ext, rtr) = match frame.id() {
        Id::Standard(s) => (
            u64::from(s.as_raw()),
            frame.is_remote_frame(),
            false,
            0,
            false,
        ),
        Id::Extended(e) => {
            let raw = u64::from(e.as_raw());
            (
                raw >> 18,
                true,
                true,
                raw & 0x3_FFFF,
                frame.is_remote_frame(),
            )
        }
    };
    (base << 21) | (u64::from(b12) << 20) | (u64::from(ide) << 19) | (ext << 1) | u64::from(rtr)
}

#[cfg(test)]
mod tests {
    use super::*;
    use embedded_can::{ExtendedId, StandardId};

    #[test]
    fn exact_bits_of_all_zero_frames_include_stuffing() {
        // 8 zero bytes at id 0: long runs of dominant bits, heavy stuffing.
        let f = CanFrame::new_standard(0x000, &[0; 8]).unwrap();
        let bits = exact_bits(&f);
        assert!(bits > 111 && bits <= 135, "{bits}");
        // Alternating pattern, no stuffing in the data field.
        let g = CanFrame::new_standard(0x555, &[0x55; 8]).unwrap();
        assert!(exact_bits(&g) < bits);
        assert!(exact_bits(&g) >= 111);
    }

    #[test]
    fn exact_never_exceeds_worst_case() {
        for id in [0x000u16, 0x080, 0x181, 0x2AA, 0x7FF] {
            for n in 0..=8usize {
                for fill in [0x00u8, 0xFF, 0x0F, 0xA5] {
                    let data = [fill; 8];
                    let f = CanFrame::new_standard(id, &data[..n]).unwrap();
                    let exact = exact_bits(&f);
                    let unstuffed = 47 + 8 * n as u32;
                    assert!(exact >= unstuffed, "{f} {exact}");
                    assert!(exact <= f.worst_case_bits(), "{f} {exact}");
                }
            }
        }
    }

    #[test]
    fn crc15_of_a_known_frame() {
        // Standard id 0x123, one data byte 0x45: 1+11+1+1+1+4+8 = 27 bits before the CRC.
        let mut w = BitWriter::default();
        w.push(false);
        w.push_value(0x123, 11);
        w.push_value(0, 3);
        w.push_value(1, 4);
        w.push_value(0x45, 8);
        // Reference value computed bit by bit with polynomial 0x4599 from a zero register.
        let mut crc: u16 = 0;
        let stream: u64 = (0x123 << 15) | (1 << 8) | 0x45;
        for i in (0..27).rev() {
            let bit = (stream >> i) & 1 == 1;
            let next = bit ^ ((crc >> 14) & 1 == 1);
            crc = (crc << 1) & 0x7FFF;
            if next {
                crc ^= 0x4599;
            }
        }
        assert_eq!(w.crc, crc);
        assert_ne!(crc, 0);
    }

    #[test]
    fn wire_time_rounds_up() {
        assert_eq!(wire_time(135, 1_000_000), Duration::from_micros(135));
        assert_eq!(wire_time(135, 500_000), Duration::from_micros(270));
        assert_eq!(wire_time(135, 800_000), Duration::from_micros(169));
    }

    #[test]
    fn arbitration_order() {
        let std_frame = |id| CanFrame::new_standard(id, &[1]).unwrap();
        assert!(arbitration_key(&std_frame(0x080)) < arbitration_key(&std_frame(0x181)));
        let ext = CanFrame::new(ExtendedId::new(0x080 << 18).unwrap(), &[1]).unwrap();
        assert!(arbitration_key(&std_frame(0x080)) < arbitration_key(&ext));
        assert!(arbitration_key(&ext) < arbitration_key(&std_frame(0x081)));
        let remote = CanFrame::new_remote(StandardId::new(0x080).unwrap(), 0).unwrap();
        assert!(arbitration_key(&std_frame(0x080)) < arbitration_key(&remote));
    }
}
