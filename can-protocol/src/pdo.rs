//! The default CSP PDO mapping.
//!
//! | PDO | COB-ID | bytes | content |
//! |---|---|---|---|
//! | RPDO1 | 0x200 + node | 6 | controlword (0x6040) u16 LE, target position (0x607A) i32 LE |
//! | TPDO1 | 0x180 + node | 6 | statusword (0x6041) u16 LE, position actual (0x6064) i32 LE |
//! | TPDO2 | 0x280 + node | 4 | velocity actual (0x606C) i32 LE |
//!
//! Positions are drive counts, velocities counts per second (see [`crate::units`]).

use seam_hal::CanFrame;

use crate::cia402::{Controlword, Statusword};
use crate::id::{CobId, Function, NodeId};
use crate::wire::{fixed, frame, node_frame, ParseError};

/// RPDO1 (master to drive): controlword and target position.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Rpdo1 {
    /// The addressed drive.
    pub node: NodeId,
    /// The controlword.
    pub controlword: Controlword,
    /// The target position in counts.
    pub target_position: i32,
}

/// TPDO1 (drive to master): statusword and position actual.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Tpdo1 {
    /// The sending drive.
    pub node: NodeId,
    /// The statusword.
    pub statusword: Statusword,
    /// The actual position in counts.
    pub position_actual: i32,
}

/// TPDO2 (drive to master): velocity actual.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Tpdo2 {
    /// The sending drive.
    pub node: NodeId,
    /// The actual velocity in counts per second.
    pub velocity_actual: i32,
}

fn word_and_i32(data: &[u8]) -> Result<(u16, i32), ParseError> {
    let [a, b, c, d, e, f] = fixed::<6>(data)?;
    Ok((u16::from_le_bytes([a, b]), i32::from_le_bytes([c, d, e, f])))
}

fn word_and_i32_bytes(word: u16, value: i32) -> [u8; 6] {
    let [a, b] = word.to_le_bytes();
    let [c, d, e, f] = value.to_le_bytes();
    [a, b, c, d, e, f]
}

fn id(function: Function, node: NodeId) -> CobId {
    CobId::of(function, node).unwrap_or(CobId::NMT)
}

impl Rpdo1 {
    /// Decodes an RPDO1.
    ///
    /// # Errors
    ///
    /// A [`ParseError`] for a non-standard or remote frame, a COB-ID outside
    /// 0x201..=0x27F or a length other than 6.
    pub fn parse(f: &CanFrame) -> Result<Self, ParseError> {
        let (node, data) = node_frame(f, Function::Rpdo1)?;
        let (cw, target_position) = word_and_i32(data)?;
        Ok(Rpdo1 {
            node,
            controlword: Controlword(cw),
            target_position,
        })
    }

    /// Encodes the RPDO1.
    #[must_use]
    pub fn emit(&self) -> CanFrame {
        let data = word_and_i32_bytes(self.controlword.0, self.target_position);
        frame(id(Function::Rpdo1, self.node), &data)
    }
}

impl Tpdo1 {
    /// Decodes a TPDO1.
    ///
    /// # Errors
    ///
    /// A [`ParseError`] for a non-standard or remote frame, a COB-ID outside
    /// 0x181..=0x1FF or a length other than 6.
    pub fn parse(f: &CanFrame) -> Result<Self, ParseError> {
        let (node, data) = node_frame(f, Function::Tpdo1)?;
        let (sw, position_actual) = word_and_i32(data)?;
        Ok(Tpdo1 {
            node,
            statusword: Statusword(sw),
            position_actual,
        })
    }

    /// Encodes the TPDO1.
    #[must_use]
    pub fn emit(&self) -> CanFrame {
        let data = word_and_i32_bytes(self.statusword.0, self.position_actual);
        frame(id(Function::Tpdo1, self.node), &data)
    }
}

impl Tpdo2 {
    /// Decodes a TPDO2.
    ///
    /// # Errors
    ///
    /// A [`ParseError`] for a non-standard or remote frame, a COB-ID outside
    /// 0x281..=0x2FF or a length other than 4.
    pub fn parse(f: &CanFrame) -> Result<Self, ParseError> {
        let (node, data) = node_frame(f, Function::Tpdo2)?;
        let velocity_actual = i32::from_le_bytes(fixed::<4>(data)?);
        Ok(Tpdo2 {
            node,
            velocity_actual,
        })
    }

    /// Encodes the TPDO2.
    #[must_use]
    pub fn emit(&self) -> CanFrame {
        frame(
            id(Function::Tpdo2, self.node),
            &self.velocity_actual.to_le_bytes(),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::{assert_refused, test_frame as f};

    const RPDO1_BYTES: [u8; 6] = [0x0F, 0x00, 0x18, 0xFC, 0xFF, 0xFF];
    const TPDO1_BYTES: [u8; 6] = [0x37, 0x12, 0x40, 0xE2, 0x01, 0x00];
    const TPDO2_BYTES: [u8; 4] = [0x00, 0x00, 0x00, 0x80];

    #[test]
    fn rpdo1_construct_and_deconstruct() {
        let repr = Rpdo1 {
            node: NodeId::new(1).unwrap(),
            controlword: Controlword::ENABLE_OPERATION,
            target_position: -1000,
        };
        assert_eq!(repr.emit(), f(0x201, &RPDO1_BYTES));
        assert_eq!(Rpdo1::parse(&f(0x201, &RPDO1_BYTES)), Ok(repr));
    }

    #[test]
    fn tpdo1_construct_and_deconstruct() {
        let repr = Tpdo1 {
            node: NodeId::new(7).unwrap(),
            statusword: Statusword(0x1237),
            position_actual: 123_456,
        };
        assert_eq!(repr.emit(), f(0x187, &TPDO1_BYTES));
        assert_eq!(Tpdo1::parse(&f(0x187, &TPDO1_BYTES)), Ok(repr));
    }

    #[test]
    fn tpdo2_construct_and_deconstruct() {
        let repr = Tpdo2 {
            node: NodeId::new(127).unwrap(),
            velocity_actual: i32::MIN,
        };
        assert_eq!(repr.emit(), f(0x2FF, &TPDO2_BYTES));
        assert_eq!(Tpdo2::parse(&f(0x2FF, &TPDO2_BYTES)), Ok(repr));
    }

    #[test]
    fn pdos_reject_wrong_id_and_length() {
        assert_refused(
            Rpdo1::parse,
            &[(0x181, &RPDO1_BYTES, ParseError::UnexpectedCobId(0x181))],
        );
        assert_refused(
            Tpdo1::parse,
            &[
                (0x180, &TPDO1_BYTES, ParseError::UnexpectedCobId(0x180)),
                (
                    0x181,
                    &[0; 8],
                    ParseError::BadLength {
                        expected: 6,
                        actual: 8,
                    },
                ),
            ],
        );
        assert_refused(
            Tpdo2::parse,
            &[(
                0x281,
                &[0; 6],
                ParseError::BadLength {
                    expected: 4,
                    actual: 6,
                },
            )],
        );
    }
}
