//! Emergency messages (0x080 + node).

use seam_hal::CanFrame;

use crate::id::{CobId, Function, NodeId};
use crate::wire::{fixed, frame, node_frame, ParseError};

/// An emergency message: error code u16 LE, error register (0x1001), 5 vendor bytes.
///
/// An error code of 0x0000 signals "error reset / no error".
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Emcy {
    /// The sending node.
    pub node: NodeId,
    /// The emergency error code (CiA 301 / CiA 402 tables).
    pub error_code: u16,
    /// The error register (object 0x1001).
    pub error_register: u8,
    /// Manufacturer-specific bytes 3..=7.
    pub vendor: [u8; 5],
}

impl Emcy {
    /// Decodes an emergency message.
    ///
    /// # Errors
    ///
    /// A [`ParseError`] for a non-standard or remote frame, a COB-ID outside
    /// 0x081..=0x0FF or a length other than 8.
    pub fn parse(f: &CanFrame) -> Result<Self, ParseError> {
        let (node, data) = node_frame(f, Function::Emcy)?;
        let [c0, c1, error_register, v0, v1, v2, v3, v4] = fixed::<8>(data)?;
        Ok(Emcy {
            node,
            error_code: u16::from_le_bytes([c0, c1]),
            error_register,
            vendor: [v0, v1, v2, v3, v4],
        })
    }

    /// Encodes the emergency message.
    #[must_use]
    pub fn emit(&self) -> CanFrame {
        let [c0, c1] = self.error_code.to_le_bytes();
        let [v0, v1, v2, v3, v4] = self.vendor;
        let id = CobId::of(Function::Emcy, self.node).unwrap_or(CobId::NMT);
        frame(id, &[c0, c1, self.error_register, v0, v1, v2, v3, v4])
    }

    /// Whether this is the "error reset / no error" message (code 0x0000).
    #[must_use]
    pub const fn is_reset(&self) -> bool {
        self.error_code == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const BYTES: [u8; 8] = [0x10, 0x23, 0x05, 0xDE, 0xAD, 0xBE, 0xEF, 0x01];

    #[test]
    fn emcy_construct_and_deconstruct() {
        let frame = CanFrame::new_standard(0x083, &BYTES).unwrap();
        let repr = Emcy {
            node: NodeId::new(3).unwrap(),
            error_code: 0x2310,
            error_register: 0x05,
            vendor: [0xDE, 0xAD, 0xBE, 0xEF, 0x01],
        };
        assert_eq!(Emcy::parse(&frame), Ok(repr));
        assert_eq!(repr.emit(), frame);
        assert!(!repr.is_reset());
    }

    #[test]
    fn emcy_rejects_sync_and_short_frames() {
        let sync = CanFrame::new_standard(0x080, &BYTES).unwrap();
        assert_eq!(Emcy::parse(&sync), Err(ParseError::UnexpectedCobId(0x080)));
        let short = CanFrame::new_standard(0x083, &BYTES[..7]).unwrap();
        assert_eq!(
            Emcy::parse(&short),
            Err(ParseError::BadLength {
                expected: 8,
                actual: 7
            })
        );
    }
}
