//! NMT commands (0x000) and heartbeats (0x700 + node).

use seam_hal::CanFrame;

use crate::id::{CobId, Function, NodeId};
use crate::wire::{fixed, fixed_id_frame, frame, node_frame, ParseError};

/// An NMT command specifier (byte 0 of an NMT frame).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum NmtCommand {
    /// Start remote node (1): enter operational.
    Start,
    /// Stop remote node (2): enter stopped.
    Stop,
    /// Enter pre-operational (128).
    EnterPreOperational,
    /// Reset node (129): application reset.
    ResetNode,
    /// Reset communication (130).
    ResetCommunication,
}

impl NmtCommand {
    /// The command specifier byte.
    #[must_use]
    pub const fn code(self) -> u8 {
        match self {
            NmtCommand::Start => 1,
            NmtCommand::Stop => 2,
            NmtCommand::EnterPreOperational => 128,
            NmtCommand::ResetNode => 129,
            NmtCommand::ResetCommunication => 130,
        }
    }

    /// The command for a specifier byte, or `None`.
    #[must_use]
    pub const fn from_code(code: u8) -> Option<Self> {
        match code {
            1 => Some(NmtCommand::Start),
            2 => Some(NmtCommand::Stop),
            128 => Some(NmtCommand::EnterPreOperational),
            129 => Some(NmtCommand::ResetNode),
            130 => Some(NmtCommand::ResetCommunication),
            _ => None,
        }
    }
}

/// An NMT command frame: COB-ID 0x000, 2 bytes (command, node; node 0 = all nodes).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Nmt {
    /// The command.
    pub command: NmtCommand,
    /// The addressed node, or `None` for all nodes.
    pub target: Option<NodeId>,
}

impl Nmt {
    /// Decodes an NMT command frame.
    ///
    /// # Errors
    ///
    /// A [`ParseError`] for a non-standard or remote frame, a COB-ID other than 0x000, a
    /// length other than 2, an unknown command or a node byte above 127.
    pub fn parse(f: &CanFrame) -> Result<Self, ParseError> {
        let data = fixed_id_frame(f, CobId::NMT)?;
        let [cs, node] = fixed::<2>(data)?;
        let command = NmtCommand::from_code(cs).ok_or(ParseError::InvalidNmtCommand(cs))?;
        let target = match node {
            0 => None,
            n => Some(NodeId::new(n).ok_or(ParseError::InvalidNodeId(n))?),
        };
        Ok(Nmt { command, target })
    }

    /// Encodes the command.
    #[must_use]
    pub fn emit(&self) -> CanFrame {
        let node = self.target.map_or(0, NodeId::get);
        frame(CobId::NMT, &[self.command.code(), node])
    }
}

/// An NMT state as reported in a heartbeat.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum NmtState {
    /// Boot-up (0): the node has just started and enters pre-operational.
    BootUp,
    /// Stopped (4).
    Stopped,
    /// Operational (5): PDOs are exchanged.
    Operational,
    /// Pre-operational (127): SDO only.
    PreOperational,
}

impl NmtState {
    /// The state byte.
    #[must_use]
    pub const fn code(self) -> u8 {
        match self {
            NmtState::BootUp => 0,
            NmtState::Stopped => 4,
            NmtState::Operational => 5,
            NmtState::PreOperational => 127,
        }
    }

    /// The state for a heartbeat byte, or `None`.
    #[must_use]
    pub const fn from_code(code: u8) -> Option<Self> {
        match code {
            0 => Some(NmtState::BootUp),
            4 => Some(NmtState::Stopped),
            5 => Some(NmtState::Operational),
            127 => Some(NmtState::PreOperational),
            _ => None,
        }
    }
}

/// A heartbeat (or boot-up message): COB-ID 0x700 + node, 1 byte state.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Heartbeat {
    /// The sending node.
    pub node: NodeId,
    /// Its NMT state.
    pub state: NmtState,
}

impl Heartbeat {
    /// Decodes a heartbeat.
    ///
    /// # Errors
    ///
    /// A [`ParseError`] for a non-standard or remote frame, a COB-ID outside
    /// 0x701..=0x77F, a length other than 1 or an unknown state.
    pub fn parse(f: &CanFrame) -> Result<Self, ParseError> {
        let (node, data) = node_frame(f, Function::Heartbeat)?;
        let [s] = fixed::<1>(data)?;
        let state = NmtState::from_code(s).ok_or(ParseError::InvalidNmtState(s))?;
        Ok(Heartbeat { node, state })
    }

    /// Encodes the heartbeat.
    #[must_use]
    pub fn emit(&self) -> CanFrame {
        let id = CobId::of(Function::Heartbeat, self.node).unwrap_or(CobId::NMT);
        frame(id, &[self.state.code()])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::{assert_refused, test_frame as f};
    use embedded_can::Frame;

    #[test]
    fn nmt_start_all_bytes() {
        let nmt = Nmt::parse(&f(0x000, &[0x01, 0x00])).unwrap();
        assert_eq!(
            nmt,
            Nmt {
                command: NmtCommand::Start,
                target: None
            }
        );
        assert_eq!(nmt.emit(), f(0x000, &[0x01, 0x00]));
    }

    #[test]
    fn nmt_commands_round_trip() {
        for (code, cmd) in [
            (1, NmtCommand::Start),
            (2, NmtCommand::Stop),
            (128, NmtCommand::EnterPreOperational),
            (129, NmtCommand::ResetNode),
            (130, NmtCommand::ResetCommunication),
        ] {
            let bytes = [code, 0x7F];
            let nmt = Nmt::parse(&f(0, &bytes)).unwrap();
            assert_eq!(nmt.command, cmd);
            assert_eq!(nmt.target, NodeId::new(127));
            assert_eq!(nmt.emit().data(), &bytes);
        }
    }

    #[test]
    fn nmt_rejects_bad_frames() {
        assert_refused(
            Nmt::parse,
            &[
                (0, &[3, 0], ParseError::InvalidNmtCommand(3)),
                (0, &[1, 128], ParseError::InvalidNodeId(128)),
                (
                    0,
                    &[1],
                    ParseError::BadLength {
                        expected: 2,
                        actual: 1,
                    },
                ),
                (0x001, &[1, 0], ParseError::UnexpectedCobId(0x001)),
            ],
        );
    }

    #[test]
    fn heartbeat_bytes() {
        let hb = Heartbeat::parse(&f(0x705, &[0x05])).unwrap();
        assert_eq!(hb.node.get(), 5);
        assert_eq!(hb.state, NmtState::Operational);
        assert_eq!(hb.emit(), f(0x705, &[0x05]));
        for (b, s) in [
            (0x00, NmtState::BootUp),
            (0x04, NmtState::Stopped),
            (0x7F, NmtState::PreOperational),
        ] {
            let hb = Heartbeat::parse(&f(0x77F, &[b])).unwrap();
            assert_eq!(hb.state, s);
            assert_eq!(hb.emit().data(), &[b]);
        }
    }

    #[test]
    fn heartbeat_rejects_bad_frames() {
        assert_refused(
            Heartbeat::parse,
            &[
                (0x705, &[0x85], ParseError::InvalidNmtState(0x85)),
                (0x700, &[0x05], ParseError::UnexpectedCobId(0x700)),
                (0x185, &[0x05], ParseError::UnexpectedCobId(0x185)),
                (
                    0x705,
                    &[],
                    ParseError::BadLength {
                        expected: 1,
                        actual: 0,
                    },
                ),
            ],
        );
    }
}
