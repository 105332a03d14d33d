//! The CAN bus interface, built on `embedded-can`.
//!
//! [`CanFrame`] is a classic CAN 2.0 frame (standard or extended identifier, 0–8 data bytes)
//! that implements [`embedded_can::Frame`]; [`CanBus`] is any non-blocking
//! [`embedded_can::nb::Can`] over it whose error is [`BusError`].

use core::fmt;
use embedded_can::{ErrorKind, ExtendedId, Frame, Id, StandardId};

/// A classic CAN 2.0 data or remote frame.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct CanFrame {
    id: Id,
    remote: bool,
    len: u8,
    data: [u8; 8],
}

impl CanFrame {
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
    /// interframe space: 135 for an 8-byte standard frame.
    ///
    /// Stuff bits are counted over the 34 + 8·n bits that stuffing applies to (SOF through
    /// CRC), one every four bits after the first: ⌊(34 + 8n − 1)/4⌋.
    #[must_use]
    pub fn worst_case_bits(&self) -> u32 {
        let n = u32::from(if self.remote { 0 } else { self.len });
        worst_case_bits(n, self.is_extended())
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
        let mut buf = [0u8; 8];
        buf.get_mut(..data.len())?.copy_from_slice(data);
        Some(CanFrame {
            id: id.into(),
            remote: false,
            len: data.len() as u8,
            data: buf,
        })
    }

    fn new_remote(id: impl Into<Id>, dlc: usize) -> Option<Self> {
        if dlc > 8 {
            return None;
        }
        Some(CanFrame {
            id: id.into(),
            remote: true,
            len: dlc as u8,
            data: [0; 8],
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

/// candump's compact notation: `123#DEADBEEF`, `12345678#00`, `123#R`.
impl fmt::Display for CanFrame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.id {
            Id::Standard(s) => write!(f, "{:03X}#", s.as_raw())?,
            Id::Extended(e) => write!(f, "{:08X}#", e.as_raw())?,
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

/// Parses candump's compact notation (`123#DEADBEEF`, `12345678#00`, `123#R`).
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
        if data.len() % 2 != 0 || data.len() > 16 || !data.is_ascii() {
            return Err(ParseFrameError);
        }
        let mut buf = [0u8; 8];
        let n = data.len() / 2;
        for (i, slot) in buf.iter_mut().take(n).enumerate() {
            let pair = data.get(2 * i..2 * i + 2).ok_or(ParseFrameError)?;
            *slot = u8::from_str_radix(pair, 16).map_err(|_| ParseFrameError)?;
        }
        CanFrame::new(id, buf.get(..n).ok_or(ParseFrameError)?).ok_or(ParseFrameError)
    }
}

/// The text is not a frame in candump's compact notation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ParseFrameError;

impl fmt::Display for ParseFrameError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("not a CAN frame in candump notation (ID#DATA)")
    }
}

impl core::error::Error for ParseFrameError {}

/// An error on a CAN bus.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BusError {
    /// The controller went bus-off after too many transmit errors; it sends nothing until
    /// it recovers.
    BusOff,
    /// Received frames were lost because the receive queue was full.
    Overrun,
    /// A protocol error reported by the controller (bit, stuff, CRC, form, acknowledge).
    Protocol(ErrorKind),
    /// The operating system reported an error on the interface.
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

impl fmt::Display for BusError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BusError::BusOff => f.write_str("CAN controller is bus-off"),
            BusError::Overrun => f.write_str("CAN receive overrun"),
            BusError::Protocol(k) => write!(f, "CAN protocol error: {k}"),
            BusError::Io => f.write_str("CAN interface I/O error"),
        }
    }
}

impl core::error::Error for BusError {}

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
    fn candump_notation_round_trip() {
        for text in [
            "201#0F0001020304",
            "080#",
            "12345678#00",
            "701#R",
            "7FF#0102030405060708",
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
