//! Time a frame takes on the wire.
//!
//! Two models: the worst case with maximal bit stuffing ([`seam_hal::can::worst_case_bits`],
//! the figure bus-load budgets are made with), and the exact count for the frame's actual bits
//! (the stuff bits a real controller inserts after five equal bits).
//!
//! A classic frame is stuffed from SOF through the CRC, so its exact count runs the CRC-15 of
//! ISO 11898-1 over the frame. A CAN FD frame is stuffed dynamically only from SOF through the
//! data field; the stuff count and the CRC that follow carry stuff bits at fixed places, so
//! their length does not depend on their value ([`exact_fd_bits`]).
//!
//! Bits are counted by phase ([`WireBits`]): everything of a classic frame, and of an FD frame
//! without bit-rate switch, is at the nominal bit rate; an FD frame with bit-rate switch sends
//! ESI through the CRC delimiter at the data bit rate.

use embedded_can::{Frame, Id};
use seam_hal::can::{CanFrame, WireBits};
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
    /// Bits on the wire for `frame`, including the 3-bit interframe space: both phases
    /// together (see [`BitTiming::wire_bits`]).
    #[must_use]
    pub fn bits(self, frame: &CanFrame) -> u32 {
        let w = self.wire_bits(frame);
        w.nominal + w.data
    }

    /// Bits on the wire for `frame` by phase, including the 3-bit interframe space (nominal).
    #[must_use]
    pub fn wire_bits(self, frame: &CanFrame) -> WireBits {
        match self {
            BitTiming::WorstCase => frame.worst_case_wire_bits(),
            BitTiming::Exact if frame.is_fd() => exact_fd_bits(frame),
            BitTiming::Exact => WireBits::nominal(exact_bits(frame)),
        }
    }
}

/// Bits after the CRC that are never stuffed: CRC delimiter, ACK slot, ACK delimiter, 7 EOF
/// bits and the 3-bit interframe space.
const TAIL_BITS: u32 = 13;

/// Bits of an FD frame after the CRC delimiter, all nominal: ACK slot, ACK delimiter, 7 EOF
/// bits and the 3-bit interframe space.
const FD_TAIL_BITS: u32 = 12;

/// Bits of an error frame that follow a corrupted frame: 6-bit error flag, 8-bit delimiter
/// and the 3-bit interframe space.
pub const ERROR_FRAME_BITS: u32 = 17;

/// Writes the identifier bits after SOF as `(value, width)` fields, in order: for a
/// standard `id` the 11 bits, `rtr` (RTR; RRS in CAN FD) and IDE = 0; for an extended one
/// the 11 base bits, SRR = 1, IDE = 1, the 18 extension bits and `rtr`.
fn arbitration(id: Id, rtr: bool, mut field: impl FnMut(u32, u32)) {
    match id {
        Id::Standard(s) => {
            field(u32::from(s.as_raw()), 11);
            field(u32::from(rtr), 1);
            field(0, 1); // IDE
        }
        Id::Extended(e) => {
            let raw = e.as_raw();
            field(raw >> 18, 11);
            field(1, 1); // SRR
            field(1, 1); // IDE
            field(raw & 0x3_FFFF, 18);
            field(u32::from(rtr), 1);
        }
    }
}

/// The exact number of bits `frame` occupies on the wire, stuff bits and interframe space
/// included.
#[must_use]
pub fn exact_bits(frame: &CanFrame) -> u32 {
    let mut bits = BitWriter::default();
    bits.push(false); // SOF
    arbitration(frame.id(), frame.is_remote_frame(), |v, n| {
        bits.push_value(v, n)
    });
    if frame.is_extended() {
        bits.push(false); // r1
    }
    bits.push(false); // r0
    bits.push_value(frame.dlc() as u32, 4);
    for &b in frame.data() {
        bits.push_value(u32::from(b), 8);
    }
    let crc = bits.crc;
    bits.push_value_no_crc(u32::from(crc), 15);
    bits.count + bits.stuffed + TAIL_BITS
}

/// The exact number of bits the CAN FD frame `frame` occupies on the wire, by phase
/// (ISO 11898-1:2015 format).
///
/// - Dynamic stuff bits, after five equal bits, over SOF through the data field: SOF, the
///   identifier, RRS, IDE, FDF, res and BRS (with SRR, IDE and the 18 more identifier bits of
///   an extended frame in between), then ESI, the 4-bit DLC code and the data. A stuff bit
///   that the last data bit would call for is not added: the fixed stuff bit that opens the
///   stuff count takes its place.
/// - Then, fixed-stuffed and so of constant length: stuff count 4 bits and CRC 17 bits with 6
///   fixed stuff bits for up to 16 data bytes, CRC 21 bits with 7 above; the CRC delimiter.
/// - Then ACK slot, ACK delimiter, 7 EOF bits and the 3-bit interframe space.
///
/// With bit-rate switch, SOF through BRS and the stuff bits they call for (one may follow
/// BRS) are nominal, as are ACK through the interframe space, and ESI through the CRC
/// delimiter is at the data bit rate, as in [`seam_hal::can::fd_worst_case_bits`]. Without
/// it every bit is nominal. A classic frame is counted as by [`exact_bits`].
#[must_use]
pub fn exact_fd_bits(frame: &CanFrame) -> WireBits {
    if !frame.is_fd() {
        return WireBits::nominal(exact_bits(frame));
    }
    let mut bits = BitWriter::default();
    bits.stuff_bit(false); // SOF
    arbitration(frame.id(), false, |v, n| bits.stuff_value(v, n)); // RRS: 0
    bits.stuff_bit(true); // FDF
    bits.stuff_bit(false); // res
    bits.stuff_bit(frame.bit_rate_switch()); // BRS
    let arbitration = bits.count + bits.stuffed;
    bits.stuff_bit(false); // ESI
    bits.stuff_value(u32::from(frame.dlc_code()), 4);
    for &b in frame.data() {
        bits.stuff_value(u32::from(b), 8);
    }
    if bits.run_ended_by_stuff {
        // The fixed stuff bit before the stuff count stands in for it.
        bits.stuffed = bits.stuffed.saturating_sub(1);
    }
    let (crc, fixed) = if frame.data().len() <= 16 {
        (17, 6)
    } else {
        (21, 7)
    };
    let data = bits.count + bits.stuffed - arbitration + 4 + crc + fixed + 1;
    let nominal = arbitration + FD_TAIL_BITS;
    if frame.bit_rate_switch() {
        WireBits { nominal, data }
    } else {
        WireBits::nominal(nominal + data)
    }
}

/// Serialises bits while counting stuff bits and running the CAN CRC-15.
#[derive(Default)]
struct BitWriter {
    count: u32,
    stuffed: u32,
    last: Option<bool>,
    run: u32,
    crc: u16,
    /// The last bit written called for a stuff bit.
    run_ended_by_stuff: bool,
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
        self.stuff_value(value, width);
    }

    fn stuff_value(&mut self, value: u32, width: u32) {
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
        self.run_ended_by_stuff = self.run == 5;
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

/// Time `bits` take with the nominal phase at `nominal` bit/s and the data phase at `data`
/// bit/s, rounded up to whole microseconds. For bits all in the nominal phase this is
/// [`wire_time`] exactly.
#[must_use]
pub fn wire_time_fd(bits: WireBits, nominal: u32, data: u32) -> Duration {
    let ns = bits.nanos(nominal.max(1), data.max(1));
    let us = ns.div_ceil(1_000);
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

    fn fd(id: u16, data: &[u8], brs: bool) -> CanFrame {
        CanFrame::new_fd(StandardId::new(id).unwrap(), data, brs).unwrap()
    }

    /// Bits of an FD frame without any dynamic stuff bit.
    fn fd_unstuffed(n: u32, extended: bool) -> u32 {
        let arbitration = if extended { 36 } else { 17 };
        let (crc, fixed) = if n <= 16 { (17, 6) } else { (21, 7) };
        arbitration + 1 + 4 + 8 * n + 4 + crc + fixed + 1 + FD_TAIL_BITS
    }

    #[test]
    fn fd_frame_without_stuff_bits() {
        // 0x555 and 0x55 bytes alternate; RRS IDE FDF res BRS = 0 0 1 0 1, ESI 0, DLC 1000:
        // no run reaches five. Nominal: 17 + 12; data: 1 + 4 + 64 + 4 + 17 + 6 + 1.
        let f = fd(0x555, &[0x55; 8], true);
        let bits = exact_fd_bits(&f);
        assert_eq!(
            bits,
            WireBits {
                nominal: 29,
                data: 97
            }
        );
        assert_eq!(BitTiming::Exact.wire_bits(&f), bits);
        assert_eq!(BitTiming::Exact.bits(&f), 126);
        // 29 µs at 1 Mbit/s and 19.4 µs at 5 Mbit/s.
        assert_eq!(bits.nanos(1_000_000, 5_000_000), 48_400);
        assert_eq!(
            wire_time_fd(bits, 1_000_000, 5_000_000),
            Duration::from_micros(49)
        );
        let slow = exact_fd_bits(&fd(0x555, &[0x55; 8], false));
        assert_eq!(slow, WireBits::nominal(126));
    }

    #[test]
    fn fd_stuff_bits_by_phase() {
        // SOF, id 0 and RRS IDE: 14 dominant bits, stuffed after the 5th and the 10th; FDF
        // breaks the run. ESI and DLC 0000 make five dominant bits again, but the stuff bit
        // they call for is the fixed one before the stuff count.
        let f = fd(0x000, &[], true);
        assert_eq!(
            exact_fd_bits(&f),
            WireBits {
                nominal: 31,
                data: 33
            }
        );
        // One data byte 0x00: ESI and DLC 0001 end on a recessive bit, then the byte's eight
        // dominant bits are stuffed once, after the fifth.
        let g = fd(0x000, &[0x00], true);
        let bits = exact_fd_bits(&g);
        assert_eq!(bits.nominal, 31);
        assert_eq!(bits.data, 33 + 8 + 1);
        assert_eq!(BitTiming::WorstCase.wire_bits(&f), f.worst_case_wire_bits());
    }

    #[test]
    fn fd_crc_field_grows_above_16_bytes() {
        let a = exact_fd_bits(&fd(0x555, &[0x55; 16], true));
        let b = exact_fd_bits(&fd(0x555, &[0x55; 20], true));
        // 4 more bytes, 4 more CRC bits and one more fixed stuff bit.
        assert_eq!(b.data - a.data, 32 + 4 + 1);
        assert_eq!(a.nominal, b.nominal);
    }

    #[test]
    fn classic_frames_keep_their_exact_count() {
        let f = CanFrame::new_standard(0x181, &[1, 2, 3]).unwrap();
        assert_eq!(
            BitTiming::Exact.wire_bits(&f),
            WireBits::nominal(exact_bits(&f))
        );
        assert_eq!(exact_fd_bits(&f), WireBits::nominal(exact_bits(&f)));
        assert_eq!(
            BitTiming::WorstCase.wire_bits(&f),
            WireBits::nominal(f.worst_case_bits())
        );
    }

    proptest::proptest! {
        #[test]
        fn exact_fd_within_worst_case(
            raw in 0u32..0x2000_0000,
            extended: bool,
            len_index in 0usize..16,
            bytes in proptest::collection::vec(
                proptest::prop_oneof![
                    proptest::strategy::Just(0x00u8),
                    proptest::strategy::Just(0xFF),
                    proptest::strategy::Just(0xF0),
                    proptest::num::u8::ANY,
                ],
                64,
            ),
            brs: bool,
        ) {
            let len = [0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64][len_index];
            let id: Id = if extended {
                ExtendedId::new(raw).unwrap().into()
            } else {
                StandardId::new((raw & 0x7FF) as u16).unwrap().into()
            };
            let f = CanFrame::new_fd(id, &bytes[..len], brs).unwrap();
            let exact = exact_fd_bits(&f);
            let worst = f.worst_case_wire_bits();
            proptest::prop_assert!(exact.nominal <= worst.nominal, "{} {:?} {:?}", f, exact, worst);
            proptest::prop_assert!(exact.data <= worst.data, "{} {:?} {:?}", f, exact, worst);
            proptest::prop_assert!(
                exact.nominal + exact.data >= fd_unstuffed(len as u32, extended),
                "{} {:?}", f, exact
            );
            proptest::prop_assert_eq!(exact.data == 0, !brs);
            proptest::prop_assert!(
                exact.nanos(1_000_000, 5_000_000) <= worst.nanos(1_000_000, 5_000_000)
            );
        }

        #[test]
        fn nominal_time_is_classic_time(bits in 0u32..10_000, rate in 1u32..10_000_000) {
            proptest::prop_assert_eq!(
                wire_time_fd(WireBits::nominal(bits), rate, 5_000_000),
                wire_time(bits, rate)
            );
        }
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
