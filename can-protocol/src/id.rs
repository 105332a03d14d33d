//! Node ids and COB-IDs with CANopen function-code classification (predefined connection
//! set, CiA 301).

use core::fmt;
use embedded_can::StandardId;

/// A CANopen node id, 1..=127.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct NodeId(u8);

impl NodeId {
    /// The lowest node id, 1.
    pub const MIN: NodeId = NodeId(1);
    /// The highest node id, 127.
    pub const MAX: NodeId = NodeId(127);

    /// The node id `raw`, or `None` unless 1 <= `raw` <= 127.
    #[must_use]
    pub const fn new(raw: u8) -> Option<Self> {
        if raw >= 1 && raw <= 127 {
            Some(NodeId(raw))
        } else {
            None
        }
    }

    /// The raw id, 1..=127.
    #[must_use]
    pub const fn get(self) -> u8 {
        self.0
    }
}

impl fmt::Display for NodeId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "node {}", self.0)
    }
}

/// What a COB-ID carries, by its function code (bits 10..7).
///
/// SDO directions are named from the node (the SDO server): `SdoTx` (0x580 + node) carries
/// the node's responses, `SdoRx` (0x600 + node) the master's requests.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Function {
    /// Network management command, 0x000 (broadcast).
    Nmt,
    /// SYNC, 0x080 (broadcast).
    Sync,
    /// Emergency, 0x080 + node.
    Emcy,
    /// Transmit PDO 1, 0x180 + node.
    Tpdo1,
    /// Receive PDO 1, 0x200 + node.
    Rpdo1,
    /// Transmit PDO 2, 0x280 + node.
    Tpdo2,
    /// Receive PDO 2, 0x300 + node.
    Rpdo2,
    /// Transmit PDO 3, 0x380 + node.
    Tpdo3,
    /// Receive PDO 3, 0x400 + node.
    Rpdo3,
    /// Transmit PDO 4, 0x480 + node.
    Tpdo4,
    /// Receive PDO 4, 0x500 + node.
    Rpdo4,
    /// SDO server to client (responses), 0x580 + node.
    SdoTx,
    /// SDO client to server (requests), 0x600 + node.
    SdoRx,
    /// Heartbeat / boot-up (NMT error control), 0x700 + node.
    Heartbeat,
}

impl Function {
    /// The COB-ID of the function for node 0 (0x000, 0x080, 0x180, ...).
    #[must_use]
    pub const fn base(self) -> u16 {
        match self {
            Function::Nmt => 0x000,
            Function::Sync | Function::Emcy => 0x080,
            Function::Tpdo1 => 0x180,
            Function::Rpdo1 => 0x200,
            Function::Tpdo2 => 0x280,
            Function::Rpdo2 => 0x300,
            Function::Tpdo3 => 0x380,
            Function::Rpdo3 => 0x400,
            Function::Tpdo4 => 0x480,
            Function::Rpdo4 => 0x500,
            Function::SdoTx => 0x580,
            Function::SdoRx => 0x600,
            Function::Heartbeat => 0x700,
        }
    }

    /// Whether the function is addressed to or sent by one node (all but NMT and SYNC).
    #[must_use]
    pub const fn is_per_node(self) -> bool {
        !matches!(self, Function::Nmt | Function::Sync)
    }
}

/// An 11-bit CAN identifier (COB-ID).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct CobId(StandardId);

impl CobId {
    /// The NMT command COB-ID, 0x000.
    pub const NMT: CobId = CobId(StandardId::ZERO);
    /// The SYNC COB-ID, 0x080.
    pub const SYNC: CobId = match StandardId::new(0x080) {
        Some(id) => CobId(id),
        None => CobId(StandardId::ZERO),
    };

    /// The COB-ID `raw`, or `None` if it does not fit in 11 bits.
    #[must_use]
    pub const fn new(raw: u16) -> Option<Self> {
        match StandardId::new(raw) {
            Some(id) => Some(CobId(id)),
            None => None,
        }
    }

    /// The COB-ID of a per-node `function` for `node`, or `None` for NMT and SYNC.
    #[must_use]
    pub const fn of(function: Function, node: NodeId) -> Option<Self> {
        if !function.is_per_node() {
            return None;
        }
        // base <= 0x700 and node <= 0x7F: always 11 bits.
        Self::new(function.base() + node.0 as u16)
    }

    /// The raw identifier.
    #[must_use]
    pub fn raw(self) -> u16 {
        self.0.as_raw()
    }

    /// The identifier as an `embedded-can` standard id.
    #[must_use]
    pub const fn standard_id(self) -> StandardId {
        self.0
    }

    /// The function and, for per-node functions, the node.
    ///
    /// # Errors
    ///
    /// [`ClassifyError::MissingNode`] for a per-node function code with node 0 (e.g. 0x180),
    /// [`ClassifyError::Unassigned`] for ids outside the predefined connection set (TIME
    /// 0x100, 0x001..=0x07F, 0x680..=0x6FF, 0x780..=0x7FF).
    pub fn classify(self) -> Result<(Function, Option<NodeId>), ClassifyError> {
        let raw = self.raw();
        let node = NodeId::new((raw & 0x7F) as u8);
        let function = match raw >> 7 {
            0 => {
                return if raw == 0 {
                    Ok((Function::Nmt, None))
                } else {
                    Err(ClassifyError::Unassigned(raw))
                }
            }
            1 => {
                return match node {
                    None => Ok((Function::Sync, None)),
                    Some(n) => Ok((Function::Emcy, Some(n))),
                }
            }
            3 => Function::Tpdo1,
            4 => Function::Rpdo1,
            5 => Function::Tpdo2,
            6 => Function::Rpdo2,
            7 => Function::Tpdo3,
            8 => Function::Rpdo3,
            9 => Function::Tpdo4,
            10 => Function::Rpdo4,
            11 => Function::SdoTx,
            12 => Function::SdoRx,
            14 => Function::Heartbeat,
            _ => return Err(ClassifyError::Unassigned(raw)),
        };
        match node {
            Some(n) => Ok((function, Some(n))),
            None => Err(ClassifyError::MissingNode(raw)),
        }
    }
}

impl fmt::Display for CobId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "0x{:03X}", self.raw())
    }
}

/// A COB-ID could not be classified.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ClassifyError {
    /// A per-node function code with node id 0 (the raw COB-ID is given).
    #[error("COB-ID 0x{0:03X} has node id 0")]
    MissingNode(u16),
    /// The id is outside the predefined connection set used by seam (the raw COB-ID).
    #[error("COB-ID 0x{0:03X} is not in the predefined connection set")]
    Unassigned(u16),
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cob(raw: u16) -> CobId {
        CobId::new(raw).unwrap()
    }

    #[test]
    fn node_id_range() {
        assert_eq!(NodeId::new(0), None);
        assert_eq!(NodeId::new(1).map(NodeId::get), Some(1));
        assert_eq!(NodeId::new(127).map(NodeId::get), Some(127));
        assert_eq!(NodeId::new(128), None);
        assert_eq!(NodeId::new(255), None);
    }

    #[test]
    fn cob_id_range() {
        assert!(CobId::new(0x7FF).is_some());
        assert!(CobId::new(0x800).is_none());
        assert_eq!(CobId::SYNC.raw(), 0x080);
        assert_eq!(CobId::NMT.raw(), 0x000);
    }

    #[test]
    fn classify_predefined_connection_set() {
        let n5 = NodeId::new(5);
        let cases: [(u16, Function, Option<NodeId>); 15] = [
            (0x000, Function::Nmt, None),
            (0x080, Function::Sync, None),
            (0x085, Function::Emcy, n5),
            (0x185, Function::Tpdo1, n5),
            (0x205, Function::Rpdo1, n5),
            (0x285, Function::Tpdo2, n5),
            (0x305, Function::Rpdo2, n5),
            (0x385, Function::Tpdo3, n5),
            (0x405, Function::Rpdo3, n5),
            (0x485, Function::Tpdo4, n5),
            (0x505, Function::Rpdo4, n5),
            (0x585, Function::SdoTx, n5),
            (0x605, Function::SdoRx, n5),
            (0x705, Function::Heartbeat, n5),
            (0x77F, Function::Heartbeat, NodeId::new(127)),
        ];
        for (raw, function, node) in cases {
            assert_eq!(cob(raw).classify(), Ok((function, node)), "0x{raw:03X}");
            if let Some(n) = node {
                assert_eq!(CobId::of(function, n), Some(cob(raw)));
            }
        }
    }

    #[test]
    fn classify_rejects_unassigned_and_node_zero() {
        for raw in [
            0x001, 0x07F, 0x100, 0x17F, 0x680, 0x6FF, 0x780, 0x7E5, 0x7FF,
        ] {
            assert_eq!(
                cob(raw).classify(),
                Err(ClassifyError::Unassigned(raw)),
                "0x{raw:03X}"
            );
        }
        for raw in [0x180, 0x200, 0x580, 0x600, 0x700] {
            assert_eq!(cob(raw).classify(), Err(ClassifyError::MissingNode(raw)));
        }
    }

    #[test]
    fn of_refuses_broadcast_functions() {
        assert_eq!(CobId::of(Function::Nmt, NodeId::MIN), None);
        assert_eq!(CobId::of(Function::Sync, NodeId::MIN), None);
        assert_eq!(
            CobId::of(Function::Emcy, NodeId::MAX).map(CobId::raw),
            Some(0x0FF)
        );
    }
}
