//! Classification of any frame on a CANopen bus.

use seam_hal::CanFrame;

use crate::emcy::Emcy;
use crate::id::Function;
use crate::nmt::{Heartbeat, Nmt};
use crate::pdo::{Rpdo1, Tpdo1, Tpdo2};
use crate::sdo::{SdoRequest, SdoResponse};
use crate::sync::SyncFrame;
use crate::wire::{standard, ParseError};

/// Which side of the bus the frames come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Direction {
    /// Frames the drives send and the master receives: TPDO1, TPDO2, EMCY, heartbeat,
    /// SDO responses.
    FromNodes,
    /// Frames the master sends and the drives receive: NMT, SYNC, RPDO1, SDO requests
    /// (what a simulated drive or a bus monitor decodes).
    ToNodes,
}

/// Any message seam understands.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Message {
    /// NMT command.
    Nmt(Nmt),
    /// SYNC.
    Sync(SyncFrame),
    /// RPDO1 (controlword, target position).
    Rpdo1(Rpdo1),
    /// SDO request.
    SdoRequest(SdoRequest),
    /// TPDO1 (statusword, position actual).
    Tpdo1(Tpdo1),
    /// TPDO2 (velocity actual).
    Tpdo2(Tpdo2),
    /// Emergency.
    Emcy(Emcy),
    /// Heartbeat or boot-up.
    Heartbeat(Heartbeat),
    /// SDO response.
    SdoResponse(SdoResponse),
}

impl Message {
    /// Classifies and decodes `frame` as a message travelling in `direction`.
    ///
    /// # Errors
    ///
    /// [`ParseError::UnexpectedCobId`] for a COB-ID that carries nothing seam expects in
    /// that direction (including TPDO3/4, RPDO2..4 and unassigned ids), otherwise the
    /// decoder's error.
    pub fn parse(frame: &CanFrame, direction: Direction) -> Result<Self, ParseError> {
        let (id, _) = standard(frame)?;
        let function = id
            .classify()
            .map_err(|_| ParseError::UnexpectedCobId(id.raw()))?
            .0;
        match (direction, function) {
            (Direction::FromNodes, Function::Tpdo1) => Tpdo1::parse(frame).map(Message::Tpdo1),
            (Direction::FromNodes, Function::Tpdo2) => Tpdo2::parse(frame).map(Message::Tpdo2),
            (Direction::FromNodes, Function::Emcy) => Emcy::parse(frame).map(Message::Emcy),
            (Direction::FromNodes, Function::Heartbeat) => {
                Heartbeat::parse(frame).map(Message::Heartbeat)
            }
            (Direction::FromNodes, Function::SdoTx) => {
                SdoResponse::parse(frame).map(Message::SdoResponse)
            }
            (Direction::ToNodes, Function::Nmt) => Nmt::parse(frame).map(Message::Nmt),
            (Direction::ToNodes, Function::Sync) => SyncFrame::parse(frame).map(Message::Sync),
            (Direction::ToNodes, Function::Rpdo1) => Rpdo1::parse(frame).map(Message::Rpdo1),
            (Direction::ToNodes, Function::SdoRx) => {
                SdoRequest::parse(frame).map(Message::SdoRequest)
            }
            _ => Err(ParseError::UnexpectedCobId(id.raw())),
        }
    }

    /// Encodes the message.
    #[must_use]
    pub fn emit(&self) -> CanFrame {
        match self {
            Message::Nmt(m) => m.emit(),
            Message::Sync(m) => m.emit(),
            Message::Rpdo1(m) => m.emit(),
            Message::SdoRequest(m) => m.emit(),
            Message::Tpdo1(m) => m.emit(),
            Message::Tpdo2(m) => m.emit(),
            Message::Emcy(m) => m.emit(),
            Message::Heartbeat(m) => m.emit(),
            Message::SdoResponse(m) => m.emit(),
        }
    }

    /// The direction the message travels in.
    #[must_use]
    pub const fn direction(&self) -> Direction {
        match self {
            Message::Nmt(_) | Message::Sync(_) | Message::Rpdo1(_) | Message::SdoRequest(_) => {
                Direction::ToNodes
            }
            _ => Direction::FromNodes,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cia402::Statusword;
    use crate::nmt::NmtState;
    use crate::wire::test_frame as f;

    #[test]
    fn master_receives_node_frames() {
        let m = Message::parse(&f(0x183, &[0x37, 0x02, 1, 0, 0, 0]), Direction::FromNodes);
        match m {
            Ok(Message::Tpdo1(t)) => {
                assert_eq!(t.statusword, Statusword(0x0237));
                assert_eq!(t.position_actual, 1);
            }
            other => panic!("{other:?}"),
        }
        assert!(matches!(
            Message::parse(&f(0x703, &[0x7F]), Direction::FromNodes),
            Ok(Message::Heartbeat(Heartbeat {
                state: NmtState::PreOperational,
                ..
            }))
        ));
        assert!(matches!(
            Message::parse(&f(0x283, &[0; 4]), Direction::FromNodes),
            Ok(Message::Tpdo2(_))
        ));
        assert!(matches!(
            Message::parse(&f(0x083, &[0; 8]), Direction::FromNodes),
            Ok(Message::Emcy(_))
        ));
        assert!(matches!(
            Message::parse(
                &f(0x583, &[0x60, 0, 0, 0, 0, 0, 0, 0]),
                Direction::FromNodes
            ),
            Ok(Message::SdoResponse(_))
        ));
    }

    #[test]
    fn direction_matters() {
        let rpdo = f(0x203, &[0x0F, 0, 0, 0, 0, 0]);
        assert_eq!(
            Message::parse(&rpdo, Direction::FromNodes),
            Err(ParseError::UnexpectedCobId(0x203))
        );
        let m = Message::parse(&rpdo, Direction::ToNodes).unwrap();
        assert_eq!(m.direction(), Direction::ToNodes);
        assert_eq!(m.emit(), rpdo);
        assert_eq!(
            Message::parse(&f(0x080, &[]), Direction::FromNodes),
            Err(ParseError::UnexpectedCobId(0x080))
        );
        assert!(matches!(
            Message::parse(&f(0x080, &[]), Direction::ToNodes),
            Ok(Message::Sync(_))
        ));
        assert!(matches!(
            Message::parse(&f(0x000, &[0x81, 0]), Direction::ToNodes),
            Ok(Message::Nmt(_))
        ));
    }

    #[test]
    fn unassigned_and_unused_ids_are_unexpected() {
        for id in [0x100, 0x381, 0x481, 0x301, 0x680, 0x7E5] {
            for dir in [Direction::FromNodes, Direction::ToNodes] {
                assert_eq!(
                    Message::parse(&f(id, &[0; 8]), dir),
                    Err(ParseError::UnexpectedCobId(id))
                );
            }
        }
    }
}
