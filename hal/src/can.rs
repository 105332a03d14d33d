//! The CAN bus interface, built on `embedded-can`.
//!
//! [`CanFrame`] is a classic CAN 2.0 frame (standard or extended identifier, 0–8 data bytes)
//! or a CAN FD frame (0–64 data bytes, with or without bit-rate switch), and implements
//! [`embedded_can::Frame`]; [`CanBus`] is any non-blocking [`embedded_can::nb::Can`] over it
//! whose error is [`BusError`].
//!
//! Time on the wire is counted in bits per phase ([`WireBits`]): a classic frame, and an FD
//! frame without bit-rate switch, is all arbitration phase (the nominal bit rate); an FD
//! frame with it sends ESI through the CRC delimiter at the data bit rate.

use core::fmt;
use embedded_can::{ErrorKind, ExtendedId, Frame, Id, StandardId};

/// The data lengths a CAN FD frame can have: DLC 0–8 are 0–8 bytes, 9–15 are these.
pub const FD_LENGTHS: [u8; 7] = [12, 16, 20, 24, 32, 48, 64];

/// The largest data field, of a CAN FD frame.
pub const MAX_DATA: usize = 64;

/// The data length code of a data field of `len` bytes, or `None` if no frame has that
/// length (9–11, 13–15, ... bytes, or over 64).
#[must_use]
pub fn dlc_of_len(len: usize) -> Option<u8> {
    if len <= 8 {
        return Some(len as u8);
    }
    FD_LENGTHS
        .iter()
        .position(|&l| usize::from(l) == len)
        .map(|i| 9 + i as u8)
}

/// The data length of DLC `dlc` in a CAN FD frame (0–8: itself; 9–15: [`FD_LENGTHS`]), or
/// `None` above 15.
#[must_use]
pub fn len_of_dlc(dlc: u8) -> Option<usize> {
    match dlc {
        0..=8 => Some(usize::from(dlc)),
        _ => FD_LENGTHS
            .get(usize::from(dlc) - 9)
            .map(|&l| usize::from(l)),
    }
}

/// A CAN data or remote frame: classic (CAN 2.0, up to 8 bytes) or CAN FD (up to 64, never
/// remote).
#[derive(Clone, Copy)]
pub struct CanFrame {
    id: Id,
    remote: bool,
    fd: bool,
    brs: bool,
    len: u8,
    data: [u8; MAX_DATA],
}

/// Frames are equal when everything sent on the wire is: the bytes beyond the length do not
/// count.
impl PartialEq for CanFrame {
    fn eq(&self, other: &Self) -> bool {
        self.id == other.id
            && self.remote == other.remote
            && self.fd == other.fd
            && self.brs == other.brs
            && self.len == other.len
            && self.data() == other.data()
    }
}

impl Eq for CanFrame {}

impl core::hash::Hash for CanFrame {
    fn hash<H: core::hash::Hasher>(&self, state: &mut H) {
        (self.id, self.remote, self.fd, self.brs, self.len).hash(state);
        self.data().hash(state);
    }
}

/// Bits a frame occupies on the wire, by phase.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct WireBits {
    /// Bits at the nominal (arbitration) bit rate, the 3-bit interframe space included.
    pub nominal: u32,
    /// Bits at the data bit rate (an FD frame with bit-rate switch: ESI through the CRC
    /// delimiter); 0 otherwise.
    pub data: u32,
}

impl WireBits {
    /// All bits at the nominal rate.
    #[must_use]
    pub const fn nominal(nominal: u32) -> Self {
        WireBits { nominal, data: 0 }
    }

    /// The time on the wire in nanoseconds at `nominal` and `data` bit/s (the data rate is
    /// used only for data-phase bits); 0 for a zero rate.
    #[must_use]
    pub const fn nanos(&self, nominal: u32, data: u32) -> u64 {
        phase_nanos(self.nominal, nominal) + phase_nanos(self.data, data)
    }
}

const fn phase_nanos(bits: u32, rate: u32) -> u64 {
    if rate == 0 {
        0
    } else {
        (bits as u64 * 1_000_000_000).div_ceil(rate as u64)
    }
}

impl CanFrame {
    /// A CAN FD data frame, with bit-rate switch if `brs`, or `None` if `data` is not a
    /// length an FD frame has (0–8, 12, 16, 20, 24, 32, 48 or 64 bytes).
    #[must_use]
    pub fn new_fd(id: impl Into<Id>, data: &[u8], brs: bool) -> Option<Self> {
        dlc_of_len(data.len())?;
        Self::data_frame(id.into(), data, true, brs)
    }

    /// A data frame carrying `data` (at most [`MAX_DATA`] bytes; the callers check the
    /// lengths their kind of frame has).
    fn data_frame(id: Id, data: &[u8], fd: bool, brs: bool) -> Option<Self> {
        let mut buf = [0u8; MAX_DATA];
        buf.get_mut(..data.len())?.copy_from_slice(data);
        Some(CanFrame {
            id,
            remote: false,
            fd,
            brs,
            len: data.len() as u8,
            data: buf,
        })
    }

    /// `true` for a CAN FD frame.
    #[must_use]
    pub const fn is_fd(&self) -> bool {
        self.fd
    }

    /// `true` for a CAN FD frame sent with bit-rate switch (its data phase at the data bit
    /// rate).
    #[must_use]
    pub const fn bit_rate_switch(&self) -> bool {
        self.brs
    }

    /// The 4-bit data length code on the wire (for an FD frame of more than 8 bytes, 9–15).
    #[must_use]
    pub fn dlc_code(&self) -> u8 {
        dlc_of_len(usize::from(self.len)).unwrap_or(15)
    }

    /// The same identifier and data as a frame of the other kind: `fd` with bit-rate switch
    /// `brs`, or classic; `None` if the data does not fit a classic frame, or for a remote
    /// frame asked to be FD.
    #[must_use]
    pub fn with_format(&self, fd: bool, brs: bool) -> Option<Self> {
        if fd {
            if self.remote {
                return None;
            }
            CanFrame::new_fd(self.id, self.data(), brs)
        } else if self.remote {
            Some(CanFrame {
                fd: false,
                brs: false,
                ..*self
            })
        } else {
            CanFrame::new(self.id, self.data())
        }
    }

    /// A data frame with an 11-bit identifier, or `None` if `raw` > 0x7FF or `data` > 8 bytes.
    #[must_use]
    pub fn new_standard(raw: u16, data: &[u8]) -> Option<Self> {
        Self::new(StandardId::new(raw)?, data)
    }

    /// The identifier as a raw number (11 or 29 bits).
    #[must_use]
    pub fn raw_id(&self) -> u32 {
        match self.id {
            Id::Standard(s) => u32::from(s.as_raw()),
            Id::Extended(e) => e.as_raw(),
        }
    }

    /// The 11-bit identifier, or `None` for an extended frame.
    #[must_use]
    pub fn standard_id(&self) -> Option<u16> {
        match self.id {
            Id::Standard(s) => Some(s.as_raw()),
            Id::Extended(_) => None,
        }
    }

    /// Bits on the wire in the worst case (with maximal bit stuffing), including the 3-bit
    /// interframe space: 135 for an 8-byte standard frame. For an FD frame, the bits of
    /// both phases together ([`worst_case_wire_bits`](Self::worst_case_wire_bits) splits
    /// them).
    ///
    /// Stuff bits are counted over the 34 + 8·n bits that stuffing applies to (SOF through
    /// CRC), one every four bits after the first: ⌊(34 + 8n − 1)/4⌋.
    #[must_use]
    pub fn worst_case_bits(&self) -> u32 {
        let w = self.worst_case_wire_bits();
        w.nominal + w.data
    }

    /// Bits on the wire in the worst case, by phase (see [`fd_worst_case_bits`]).
    #[must_use]
    pub fn worst_case_wire_bits(&self) -> WireBits {
        let n = u32::from(if self.remote { 0 } else { self.len });
        if self.fd {
            fd_worst_case_bits(n, self.is_extended(), self.brs)
        } else {
            WireBits::nominal(worst_case_bits(n, self.is_extended()))
        }
    }
}

/// Worst-case bits on the wire for a CAN FD frame with `n` data bytes (ISO 11898-1:2015),
/// by phase.
///
/// - Arbitration phase: SOF, identifier, RRS, IDE, FDF, res, BRS: 17 bits (standard), 36
///   (extended: SRR and 18 more identifier bits).
/// - Data phase: ESI, DLC 4, data 8n, stuff count 4, CRC 17 (n ≤ 16) or 21, the fixed stuff
///   bits of the stuff count and CRC (one before the stuff count and one every four bits
///   after: 6 with CRC-17, 7 with CRC-21), CRC delimiter.
/// - Dynamic stuff bits, one every four bits after the first over SOF through the data:
///   ⌊(a + 5 + 8n − 1)/4⌋ for an arbitration field of a bits; ⌊(a − 1)/4⌋ of them fall in
///   the arbitration phase, the rest in the data phase.
/// - Back at the nominal rate: ACK slot, ACK delimiter, 7 EOF bits, 3 interframe bits.
///
/// Without bit-rate switch every bit is nominal. n = 8, standard, with switch: 33 nominal +
/// 114 data bits; n = 64: 33 + 601.
#[must_use]
pub const fn fd_worst_case_bits(n: u32, extended: bool, brs: bool) -> WireBits {
    let arb = if extended { 36 } else { 17 };
    let stuff_all = (arb + 5 + 8 * n - 1) / 4;
    let stuff_arb = (arb - 1) / 4;
    let (crc, fixed) = if n <= 16 { (17, 6) } else { (21, 7) };
    let nominal = arb + stuff_arb + 12;
    let data = 1 + 4 + 8 * n + (stuff_all - stuff_arb) + 4 + crc + fixed + 1;
    if brs {
        WireBits { nominal, data }
    } else {
        WireBits::nominal(nominal + data)
    }
}

/// Worst-case bits on the wire for a classic frame with `n` data bytes.
///
/// Standard: 47 fixed bits + 8n + ⌊(34 + 8n − 1)/4⌋ stuff bits (n = 8: 111 + 24 = 135).
/// Extended: 67 fixed bits + 8n + ⌊(54 + 8n − 1)/4⌋.
#[must_use]
pub const fn worst_case_bits(n: u32, extended: bool) -> u32 {
    let (fixed, stuffed) = if extended { (67, 54) } else { (47, 34) };
    fixed + 8 * n + (stuffed + 8 * n - 1) / 4
}

impl Frame for CanFrame {
    fn new(id: impl Into<Id>, data: &[u8]) -> Option<Self> {
        if data.len() > 8 {
            return None;
        }
        Self::data_frame(id.into(), data, false, false)
    }

    fn new_remote(id: impl Into<Id>, dlc: usize) -> Option<Self> {
        if dlc > 8 {
            return None;
        }
        Some(CanFrame {
            id: id.into(),
            remote: true,
            fd: false,
            brs: false,
            len: dlc as u8,
            data: [0; MAX_DATA],
        })
    }

    fn is_extended(&self) -> bool {
        matches!(self.id, Id::Extended(_))
    }

    fn is_remote_frame(&self) -> bool {
        self.remote
    }

    fn id(&self) -> Id {
        self.id
    }

    /// The data length in bytes (for a classic frame also its DLC; for an FD frame the
    /// code on the wire is [`CanFrame::dlc_code`]).
    fn dlc(&self) -> usize {
        usize::from(self.len)
    }

    fn data(&self) -> &[u8] {
        if self.remote {
            &[]
        } else {
            self.data.get(..usize::from(self.len)).unwrap_or(&[])
        }
    }
}

impl fmt::Debug for CanFrame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Display::fmt(self, f)
    }
}

/// The flags digit of candump's FD notation: bit-rate switch.
const CANDUMP_BRS: u8 = 0x1;

/// candump's compact notation: `123#DEADBEEF`, `12345678#00`, `123#R`, and for CAN FD
/// `123##1DEADBEEF` (`##`, then one hex digit of flags: 1 = bit-rate switch, 2 = error state
/// indicator, then the data).
impl fmt::Display for CanFrame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.id {
            Id::Standard(s) => write!(f, "{:03X}#", s.as_raw())?,
            Id::Extended(e) => write!(f, "{:08X}#", e.as_raw())?,
        }
        if self.fd {
            let flags = if self.brs { CANDUMP_BRS } else { 0 };
            write!(f, "#{flags:X}")?;
        }
        if self.remote {
            return write!(f, "R");
        }
        for b in self.data() {
            write!(f, "{b:02X}")?;
        }
        Ok(())
    }
}

/// Parses candump's compact notation (`123#DEADBEEF`, `12345678#00`, `123#R`,
/// `123##1DEADBEEF`). The error state indicator of an FD frame is not kept.
impl core::str::FromStr for CanFrame {
    type Err = ParseFrameError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let (id, data) = s.split_once('#').ok_or(ParseFrameError)?;
        let raw = u32::from_str_radix(id, 16).map_err(|_| ParseFrameError)?;
        let id: Id = match id.len() {
            3 => StandardId::new(u16::try_from(raw).map_err(|_| ParseFrameError)?)
                .ok_or(ParseFrameError)?
                .into(),
            8 => ExtendedId::new(raw).ok_or(ParseFrameError)?.into(),
            _ => return Err(ParseFrameError),
        };
        if data == "R" {
            return CanFrame::new_remote(id, 0).ok_or(ParseFrameError);
        }
        let (fd, data) = match data.strip_prefix('#') {
            Some(rest) => {
                let flags = rest.get(..1).ok_or(ParseFrameError)?;
                let flags = u8::from_str_radix(flags, 16).map_err(|_| ParseFrameError)?;
                (Some(flags), rest.get(1..).ok_or(ParseFrameError)?)
            }
            None => (None, data),
        };
        let max = if fd.is_some() { MAX_DATA } else { 8 };
        if data.len() % 2 != 0 || data.len() > 2 * max || !data.is_ascii() {
            return Err(ParseFrameError);
        }
        let mut buf = [0u8; MAX_DATA];
        let n = data.len() / 2;
        for (i, slot) in buf.iter_mut().take(n).enumerate() {
            let pair = data.get(2 * i..2 * i + 2).ok_or(ParseFrameError)?;
            *slot = u8::from_str_radix(pair, 16).map_err(|_| ParseFrameError)?;
        }
        let bytes = buf.get(..n).ok_or(ParseFrameError)?;
        match fd {
            Some(flags) => CanFrame::new_fd(id, bytes, flags & CANDUMP_BRS != 0),
            None => CanFrame::new(id, bytes),
        }
        .ok_or(ParseFrameError)
    }
}

/// The text is not a frame in candump's compact notation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("not a CAN frame in candump notation (ID#DATA)")]
pub struct ParseFrameError;

/// An error on a CAN bus.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum BusError {
    /// The controller went bus-off after too many transmit errors; it sends nothing until
    /// it recovers.
    #[error("CAN controller is bus-off")]
    BusOff,
    /// Received frames were lost because the receive queue was full.
    #[error("CAN receive overrun")]
    Overrun,
    /// A protocol error reported by the controller (bit, stuff, CRC, form, acknowledge).
    #[error("CAN protocol error: {0}")]
    Protocol(ErrorKind),
    /// The operating system reported an error on the interface.
    #[error("CAN interface I/O error")]
    Io,
}

impl embedded_can::Error for BusError {
    fn kind(&self) -> ErrorKind {
        match self {
            BusError::Overrun => ErrorKind::Overrun,
            BusError::Protocol(k) => *k,
            BusError::BusOff | BusError::Io => ErrorKind::Other,
        }
    }
}

/// A non-blocking CAN bus carrying [`CanFrame`]s.
///
/// `transmit` returns `nb::Error::WouldBlock` when the transmit queue is full; `receive`
/// returns it when no frame is waiting.
pub trait CanBus: embedded_can::nb::Can<Frame = CanFrame, Error = BusError> {}

impl<T: embedded_can::nb::Can<Frame = CanFrame, Error = BusError>> CanBus for T {}

#[cfg(test)]
mod tests {
    use super::*;
    use std::string::ToString;

    #[test]
    fn worst_case_bits_of_a_full_standard_frame_is_135() {
        assert_eq!(worst_case_bits(8, false), 135);
        let f = CanFrame::new_standard(0x201, &[0; 8]).unwrap();
        assert_eq!(f.worst_case_bits(), 135);
        // SYNC without counter: 47 + ⌊33/4⌋ = 55.
        assert_eq!(worst_case_bits(0, false), 55);
    }

    #[test]
    fn fd_worst_case_bits_by_phase() {
        // 8 bytes, standard, switched: arbitration 17 + 4 stuff + 12 tail; data 1 + 4 + 64 +
        // (21 − 4) stuff + 4 + 17 + 6 + 1.
        assert_eq!(
            fd_worst_case_bits(8, false, true),
            WireBits {
                nominal: 33,
                data: 114
            }
        );
        // 64 bytes: CRC-21 with 7 fixed stuff bits; (22 + 512)/4 = 133 dynamic stuff bits.
        assert_eq!(
            fd_worst_case_bits(64, false, true).data,
            1 + 4 + 512 + 129 + 4 + 21 + 7 + 1
        );
        let off = fd_worst_case_bits(8, false, false);
        assert_eq!((off.nominal, off.data), (147, 0));
        let f = CanFrame::new_fd(StandardId::new(0x001).unwrap(), &[0; 8], true).unwrap();
        assert_eq!(f.worst_case_wire_bits(), fd_worst_case_bits(8, false, true));
        // At 1 Mbit/s and 5 Mbit/s: 33 µs + 22.8 µs, against 135 µs classic.
        assert_eq!(f.worst_case_wire_bits().nanos(1_000_000, 5_000_000), 55_800);
    }

    #[test]
    fn fd_lengths() {
        for (len, dlc) in [
            (0, 0),
            (8, 8),
            (12, 9),
            (16, 10),
            (24, 12),
            (48, 14),
            (64, 15),
        ] {
            assert_eq!(dlc_of_len(len), Some(dlc));
            assert_eq!(len_of_dlc(dlc), Some(len));
        }
        for len in [9, 11, 13, 63, 65] {
            assert_eq!(dlc_of_len(len), None, "{len}");
            assert!(CanFrame::new_fd(StandardId::ZERO, &[0; 65][..len], false).is_none());
        }
        assert_eq!(len_of_dlc(16), None);
        let f = CanFrame::new_fd(StandardId::new(0x11).unwrap(), &[7; 12], true).unwrap();
        assert_eq!((f.dlc(), f.dlc_code(), f.is_fd()), (12, 9, true));
        assert!(f.with_format(false, false).is_none());
        let c = CanFrame::new_standard(0x11, &[1, 2]).unwrap();
        let fd = c.with_format(true, true).unwrap();
        assert!(fd.is_fd() && fd.bit_rate_switch() && fd.data() == c.data() && fd != c);
        assert_eq!(fd.with_format(false, false), Some(c));
    }

    #[test]
    fn candump_notation_round_trip() {
        for text in [
            "201#0F0001020304",
            "080#",
            "12345678#00",
            "701#R",
            "7FF#0102030405060708",
            "001##18000800000000800",
            "011##0",
            "12345678##1000102030405060708090A0B",
        ] {
            let f: CanFrame = text.parse().unwrap();
            assert_eq!(f.to_string(), text);
        }
    }

    #[test]
    fn candump_notation_rejects_garbage() {
        for text in [
            "",
            "201",
            "800#00",
            "201#0",
            "201#GG",
            "201#000102030405060708",
            "1234#00",
            "201#é0",
            "201##",
            "201##G00",
            "201##1000102030405060708090A",
            "201##10",
        ] {
            assert!(text.parse::<CanFrame>().is_err(), "{text}");
        }
    }

    #[test]
    fn frame_limits() {
        assert!(CanFrame::new_standard(0x800, &[]).is_none());
        assert!(CanFrame::new_standard(0x1, &[0; 9]).is_none());
        let f = CanFrame::new_standard(0x181, &[1, 2, 3]).unwrap();
        assert_eq!(f.data(), &[1, 2, 3]);
        assert_eq!(f.dlc(), 3);
        assert_eq!(f.raw_id(), 0x181);
        assert_eq!(f.standard_id(), Some(0x181));
    }
}
