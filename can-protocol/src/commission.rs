//! Commissioning a CiA 402 drive for cyclic synchronous position: the PDO layout, and the
//! SDO sequence that checks the drive and configures it (`docs/design.md`, "Commissioning").
//!
//! A [`PdoLayout`] says which objects RPDO1, TPDO1 and TPDO2 carry; [`Plan::new`] turns it
//! and the [`Settings`] into the ordered list of expedited SDO transfers the master makes
//! before it starts the node: read the device type (0x1000) and the supported drive modes
//! (0x6502); map each PDO as CiA 301 prescribes (disable it through bit 31 of its COB-ID,
//! zero the mapping count, write the entries, the count, the transmission type, enable it);
//! set the drive's heartbeat (0x1017) and its consumer of the master's heartbeat (0x1016);
//! set the mode (0x6060) and the interpolation period (0x60C2), and read the mode back
//! (0x6061).

use core::fmt;

use heapless::Vec;

use crate::id::{Function, NodeId};
use crate::object;
use crate::sdo::{SdoData, SdoRequest};

/// Objects a PDO may carry at most (CiA 301: eight mapping entries).
pub const MAX_ENTRIES: usize = 8;
/// SDO transfers of the longest plan: four checks, four settings, three PDOs of
/// `MAX_ENTRIES` entries and five transfers each.
pub const MAX_STEPS: usize = 8 + 3 * (MAX_ENTRIES + 5);
/// CiA 402's device profile number, the low 16 bits of the device type (0x1000).
pub const PROFILE_402: u16 = 402;
/// The bit of the supported drive modes (0x6502) that says cyclic synchronous position.
pub const CSP_SUPPORTED: u32 = 1 << 7;
/// Transmission type "synchronous, every SYNC" (0x14xx:02 / 0x18xx:02).
pub const SYNC_CYCLIC: u8 = 1;
/// Bit 31 of a PDO COB-ID (0x14xx:01 / 0x18xx:01): the PDO is not valid.
pub const PDO_INVALID: u32 = 1 << 31;
/// Bit 30 of a TPDO COB-ID: no remote request (RTR) answered; seam never sends one.
pub const PDO_NO_RTR: u32 = 1 << 30;

/// One object mapped into a PDO: its index, subindex and length in bits.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct MapEntry {
    /// The object index.
    pub index: u16,
    /// The subindex.
    pub subindex: u8,
    /// The length in bits: 8, 16 or 32.
    pub bits: u8,
}

impl MapEntry {
    /// Controlword, 16 bits.
    pub const CONTROLWORD: Self = Self::new(object::CONTROLWORD, 0, 16);
    /// Target position, 32 bits.
    pub const TARGET_POSITION: Self = Self::new(object::TARGET_POSITION, 0, 32);
    /// Torque offset, 16 bits.
    pub const TORQUE_OFFSET: Self = Self::new(object::TORQUE_OFFSET, 0, 16);
    /// Statusword, 16 bits.
    pub const STATUSWORD: Self = Self::new(object::STATUSWORD, 0, 16);
    /// Position actual value, 32 bits.
    pub const POSITION_ACTUAL: Self = Self::new(object::POSITION_ACTUAL, 0, 32);
    /// Velocity actual value, 32 bits.
    pub const VELOCITY_ACTUAL: Self = Self::new(object::VELOCITY_ACTUAL, 0, 32);
    /// Modes of operation display, 8 bits.
    pub const MODE_DISPLAY: Self = Self::new(object::MODES_OF_OPERATION_DISPLAY, 0, 8);

    /// An entry.
    #[must_use]
    pub const fn new(index: u16, subindex: u8, bits: u8) -> Self {
        MapEntry {
            index,
            subindex,
            bits,
        }
    }

    /// The value written to a mapping subindex: index << 16 | subindex << 8 | bits.
    #[must_use]
    pub const fn to_u32(self) -> u32 {
        (self.index as u32) << 16 | (self.subindex as u32) << 8 | self.bits as u32
    }

    /// Its length in bytes.
    #[must_use]
    pub const fn bytes(self) -> usize {
        self.bits as usize / 8
    }

    const fn is_whole_bytes(self) -> bool {
        matches!(self.bits, 8 | 16 | 32)
    }
}

impl fmt::Display for MapEntry {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "0x{:04X}:{:02X}/{}",
            self.index, self.subindex, self.bits
        )
    }
}

/// Why a PDO mapping or layout is refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum LayoutError {
    /// More than eight entries.
    #[error("a PDO maps at most 8 objects")]
    TooManyEntries,
    /// The entries add up to more than eight bytes.
    #[error("a PDO carries at most 8 bytes")]
    TooLong,
    /// An entry's length is not 8, 16 or 32 bits.
    #[error("{0}: a mapped object has 8, 16 or 32 bits")]
    BadLength(MapEntry),
    /// An object appears twice in the layout.
    #[error("{0} is mapped twice")]
    Duplicate(MapEntry),
    /// An RPDO entry the master cannot fill (it fills the controlword, the target position
    /// and a torque offset of zero).
    #[error("{0}: RPDO1 carries only 0x6040, 0x607A and 0x60B2 (what the master fills)")]
    UnknownRpdoObject(MapEntry),
    /// A known object mapped with a length other than its own.
    #[error("{0}: the object has another length")]
    WrongLength(MapEntry),
    /// An object the master needs is in no PDO: the index.
    #[error("object 0x{0:04X} is in no PDO")]
    Missing(u16),
}

/// The objects one PDO carries, in order: up to eight, eight bytes in all. Empty means the
/// PDO is not used (it is left disabled).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct PdoMapping {
    entries: [MapEntry; MAX_ENTRIES],
    len: u8,
}

impl PdoMapping {
    /// No object: the PDO is switched off.
    pub const EMPTY: Self = PdoMapping {
        entries: [MapEntry::new(0, 0, 8); MAX_ENTRIES],
        len: 0,
    };

    /// The mapping of `entries`.
    ///
    /// # Errors
    ///
    /// More than eight entries or bytes, or an entry that is not 8, 16 or 32 bits long.
    pub fn new(entries: &[MapEntry]) -> Result<Self, LayoutError> {
        if entries.len() > MAX_ENTRIES {
            return Err(LayoutError::TooManyEntries);
        }
        let mut m = Self::EMPTY;
        let mut bytes = 0;
        for (slot, &e) in m.entries.iter_mut().zip(entries) {
            if !e.is_whole_bytes() {
                return Err(LayoutError::BadLength(e));
            }
            bytes += e.bytes();
            *slot = e;
        }
        if bytes > 8 {
            return Err(LayoutError::TooLong);
        }
        m.len = entries.len() as u8;
        Ok(m)
    }

    /// The entries.
    #[must_use]
    pub fn entries(&self) -> &[MapEntry] {
        self.entries.get(..usize::from(self.len)).unwrap_or(&[])
    }

    /// `true` when the PDO carries nothing.
    #[must_use]
    pub const fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The frame's data length.
    #[must_use]
    pub fn byte_len(&self) -> usize {
        self.entries().iter().map(|e| e.bytes()).sum()
    }

    /// The offset of object `index` (subindex 0) in the frame, and its entry.
    #[must_use]
    pub fn find(&self, index: u16) -> Option<(usize, MapEntry)> {
        let mut at = 0;
        for &e in self.entries() {
            if e.index == index && e.subindex == 0 {
                return Some((at, e));
            }
            at += e.bytes();
        }
        None
    }

    /// The frame data: each entry's value from `value` (its low `bits`, little-endian).
    /// Returns the bytes and their count.
    #[must_use]
    pub fn pack(&self, mut value: impl FnMut(MapEntry) -> u32) -> ([u8; 8], usize) {
        let mut out = [0u8; 8];
        let mut at = 0;
        for &e in self.entries() {
            let bytes = value(e).to_le_bytes();
            let n = e.bytes();
            if let (Some(dst), Some(src)) = (out.get_mut(at..at + n), bytes.get(..n)) {
                dst.copy_from_slice(src);
            }
            at += n;
        }
        (out, at)
    }

    /// Object `index` (subindex 0) read from `data`, sign-extended from its length, if the
    /// mapping carries it and `data` has the mapping's length.
    #[must_use]
    pub fn read_signed(&self, data: &[u8], index: u16) -> Option<i32> {
        if data.len() != self.byte_len() {
            return None;
        }
        let (at, e) = self.find(index)?;
        let field = data.get(at..at + e.bytes())?;
        let mut raw = [0u8; 4];
        raw.get_mut(..field.len())?.copy_from_slice(field);
        let shift = 32 - u32::from(e.bits);
        Some(((u32::from_le_bytes(raw) << shift) as i32) >> shift)
    }

    /// Object `index` read from `data`, zero-extended.
    #[must_use]
    pub fn read_unsigned(&self, data: &[u8], index: u16) -> Option<u32> {
        let bits = self.find(index)?.1.bits;
        let v = self.read_signed(data, index)? as u32;
        Some(if bits == 32 {
            v
        } else {
            v & ((1u32 << bits) - 1)
        })
    }
}

/// The three PDOs the master uses, and what each carries.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct PdoLayout {
    /// RPDO1, master to drive (0x200 + node): must carry the controlword and the target
    /// position; may carry the torque offset (written as zero).
    pub rpdo1: PdoMapping,
    /// TPDO1, drive to master (0x180 + node).
    pub tpdo1: PdoMapping,
    /// TPDO2, drive to master (0x280 + node). Between them the TPDOs carry the statusword
    /// and the position actual; the velocity actual where the drive reports it.
    pub tpdo2: PdoMapping,
}

impl Default for PdoLayout {
    fn default() -> Self {
        Self::CSP
    }
}

/// The length of a known object the master reads or writes through a PDO.
const fn known_bits(index: u16) -> Option<u8> {
    match index {
        object::CONTROLWORD | object::STATUSWORD | object::TORQUE_OFFSET => Some(16),
        object::TARGET_POSITION | object::POSITION_ACTUAL | object::VELOCITY_ACTUAL => Some(32),
        object::MODES_OF_OPERATION_DISPLAY => Some(8),
        _ => None,
    }
}

impl PdoLayout {
    /// The default: RPDO1 = controlword, target position; TPDO1 = statusword, position
    /// actual; TPDO2 = velocity actual (the layout of [`crate::pdo`]).
    pub const CSP: PdoLayout = {
        let mut rpdo1 = PdoMapping::EMPTY;
        rpdo1.entries[0] = MapEntry::CONTROLWORD;
        rpdo1.entries[1] = MapEntry::TARGET_POSITION;
        rpdo1.len = 2;
        let mut tpdo1 = PdoMapping::EMPTY;
        tpdo1.entries[0] = MapEntry::STATUSWORD;
        tpdo1.entries[1] = MapEntry::POSITION_ACTUAL;
        tpdo1.len = 2;
        let mut tpdo2 = PdoMapping::EMPTY;
        tpdo2.entries[0] = MapEntry::VELOCITY_ACTUAL;
        tpdo2.len = 1;
        PdoLayout {
            rpdo1,
            tpdo1,
            tpdo2,
        }
    };

    /// The layout of three mappings, checked: each as [`PdoMapping::new`] takes it, the
    /// whole as [`PdoLayout::validate`] does.
    ///
    /// # Errors
    ///
    /// The first [`LayoutError`] found.
    pub fn new(
        rpdo1: &[MapEntry],
        tpdo1: &[MapEntry],
        tpdo2: &[MapEntry],
    ) -> Result<PdoLayout, LayoutError> {
        let layout = PdoLayout {
            rpdo1: PdoMapping::new(rpdo1)?,
            tpdo1: PdoMapping::new(tpdo1)?,
            tpdo2: PdoMapping::new(tpdo2)?,
        };
        layout.validate()?;
        Ok(layout)
    }

    /// The PDOs with their communication and mapping indices and COB-ID function.
    #[must_use]
    pub fn pdos(&self) -> [(Pdo, &PdoMapping); 3] {
        [
            (Pdo::RPDO1, &self.rpdo1),
            (Pdo::TPDO1, &self.tpdo1),
            (Pdo::TPDO2, &self.tpdo2),
        ]
    }

    /// The mapping carried under COB-ID function `f`, if one of the three.
    #[must_use]
    pub fn mapping(&self, f: Function) -> Option<&PdoMapping> {
        self.pdos()
            .into_iter()
            .find_map(|(p, m)| (p.function == f).then_some(m))
    }

    /// Checks that the master can fill RPDO1 and finds what it needs in the TPDOs.
    ///
    /// # Errors
    ///
    /// The first [`LayoutError`] found.
    pub fn validate(&self) -> Result<(), LayoutError> {
        let all = self.pdos();
        for (i, (_, m)) in all.iter().enumerate() {
            for (j, &e) in m.entries().iter().enumerate() {
                let again = all.iter().enumerate().any(|(k, (_, o))| {
                    o.entries().iter().enumerate().any(|(l, x)| {
                        (k, l) != (i, j) && x.index == e.index && x.subindex == e.subindex
                    })
                });
                if again {
                    return Err(LayoutError::Duplicate(e));
                }
                if known_bits(e.index).is_some_and(|b| b != e.bits) && e.subindex == 0 {
                    return Err(LayoutError::WrongLength(e));
                }
            }
        }
        for &e in self.rpdo1.entries() {
            let fillable = matches!(
                e.index,
                object::CONTROLWORD | object::TARGET_POSITION | object::TORQUE_OFFSET
            ) && e.subindex == 0;
            if !fillable {
                return Err(LayoutError::UnknownRpdoObject(e));
            }
        }
        for index in [object::CONTROLWORD, object::TARGET_POSITION] {
            if self.rpdo1.find(index).is_none() {
                return Err(LayoutError::Missing(index));
            }
        }
        for index in [object::STATUSWORD, object::POSITION_ACTUAL] {
            if self.tpdo1.find(index).is_none() && self.tpdo2.find(index).is_none() {
                return Err(LayoutError::Missing(index));
            }
        }
        Ok(())
    }
}

/// One of the PDOs: its communication and mapping parameter indices and its COB-ID function.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Pdo {
    /// Communication parameter (0x1400 + n − 1 for RPDOs, 0x1800 + n − 1 for TPDOs).
    pub communication: u16,
    /// Mapping parameter (0x1600 + n − 1, 0x1A00 + n − 1).
    pub mapping: u16,
    /// The COB-ID function (default COB-ID 0x200/0x180/0x280 + node).
    pub function: Function,
    /// `true` for a TPDO (the drive sends it).
    pub transmit: bool,
}

impl Pdo {
    /// RPDO1.
    pub const RPDO1: Self = Pdo {
        communication: 0x1400,
        mapping: 0x1600,
        function: Function::Rpdo1,
        transmit: false,
    };
    /// TPDO1.
    pub const TPDO1: Self = Pdo {
        communication: 0x1800,
        mapping: 0x1A00,
        function: Function::Tpdo1,
        transmit: true,
    };
    /// TPDO2.
    pub const TPDO2: Self = Pdo {
        communication: 0x1801,
        mapping: 0x1A01,
        function: Function::Tpdo2,
        transmit: true,
    };

    /// The COB-ID value written to sub 1 for `node`: valid or not, no RTR for a TPDO.
    #[must_use]
    pub const fn cob_id(self, node: NodeId, valid: bool) -> u32 {
        let mut v = (self.function.base() + node.get() as u16) as u32;
        if self.transmit {
            v |= PDO_NO_RTR;
        }
        if !valid {
            v |= PDO_INVALID;
        }
        v
    }
}

/// What the master requires of a value it reads back.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Expect {
    /// A download: the acknowledgement is enough.
    Ack,
    /// The device type's low 16 bits are 402.
    Profile402,
    /// Bit 7 (cyclic synchronous position) of the supported drive modes is set.
    CspSupported,
    /// The value read equals this, sign-extended from its length.
    Equals(i32),
}

/// One transfer of a commissioning plan.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Step {
    /// The request.
    pub request: SdoRequest,
    /// What the answer must say.
    pub expect: Expect,
}

impl Step {
    const fn write(node: NodeId, index: u16, sub: u8, data: SdoData) -> Self {
        Step {
            request: SdoRequest::download(node, index, sub, data),
            expect: Expect::Ack,
        }
    }

    const fn read(node: NodeId, index: u16, sub: u8, expect: Expect) -> Self {
        Step {
            request: SdoRequest::upload(node, index, sub),
            expect,
        }
    }

    /// Whether an upload's data meets the expectation (a download's ack always does).
    #[must_use]
    pub fn accepts(&self, data: Option<SdoData>) -> bool {
        match (self.expect, data) {
            (Expect::Ack, _) => true,
            (Expect::Profile402, Some(d)) => d.to_u32() & 0xFFFF == u32::from(PROFILE_402),
            (Expect::CspSupported, Some(d)) => d.to_u32() & CSP_SUPPORTED != 0,
            (Expect::Equals(v), Some(d)) => d.to_i32() == v,
            (_, None) => false,
        }
    }
}

/// What the master sets in each drive besides the PDOs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Settings {
    /// The drive's heartbeat producer time in ms (0x1017).
    pub heartbeat_ms: u16,
    /// The master's node id, whose heartbeat the drive consumes (0x1016:01).
    pub master: NodeId,
    /// The drive's consumer time for the master's heartbeat in ms; 0 turns it off.
    pub consumer_ms: u16,
    /// The interpolation period (0x60C2): units and exponent of ten seconds.
    pub interpolation: (u8, i8),
}

/// The ordered SDO transfers that commission one drive.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Plan {
    steps: Vec<Step, MAX_STEPS>,
}

impl Plan {
    /// The plan for `node` with `layout` and `settings`: checks, PDOs, heartbeats, mode.
    #[must_use]
    pub fn new(node: NodeId, layout: &PdoLayout, settings: &Settings) -> Self {
        let mut s: Vec<Step, MAX_STEPS> = Vec::new();
        let mut push = |step: Step| {
            // MAX_STEPS holds the longest plan a valid layout makes.
            let _ = s.push(step);
        };
        push(Step::read(node, object::DEVICE_TYPE, 0, Expect::Profile402));
        push(Step::read(
            node,
            object::SUPPORTED_DRIVE_MODES,
            0,
            Expect::CspSupported,
        ));
        for (pdo, m) in layout.pdos() {
            let cob = |valid| SdoData::from_u32(pdo.cob_id(node, valid));
            push(Step::write(node, pdo.communication, 1, cob(false)));
            if m.is_empty() {
                continue;
            }
            push(Step::write(node, pdo.mapping, 0, SdoData::from_u8(0)));
            for (i, e) in m.entries().iter().enumerate() {
                let sub = i as u8 + 1;
                push(Step::write(
                    node,
                    pdo.mapping,
                    sub,
                    SdoData::from_u32(e.to_u32()),
                ));
            }
            push(Step::write(
                node,
                pdo.mapping,
                0,
                SdoData::from_u8(m.entries().len() as u8),
            ));
            push(Step::write(
                node,
                pdo.communication,
                2,
                SdoData::from_u8(SYNC_CYCLIC),
            ));
            push(Step::write(node, pdo.communication, 1, cob(true)));
        }
        push(Step::write(
            node,
            object::PRODUCER_HEARTBEAT_TIME,
            0,
            SdoData::from_u16(settings.heartbeat_ms),
        ));
        let consumer = u32::from(settings.master.get()) << 16 | u32::from(settings.consumer_ms);
        push(Step::write(
            node,
            object::CONSUMER_HEARTBEAT_TIME,
            1,
            SdoData::from_u32(consumer),
        ));
        push(Step::write(
            node,
            object::MODES_OF_OPERATION,
            0,
            SdoData::from_i8(object::MODE_CSP),
        ));
        let (units, exp) = settings.interpolation;
        for req in SdoRequest::interpolation_period(node, units, exp) {
            push(Step {
                request: req,
                expect: Expect::Ack,
            });
        }
        push(Step::read(
            node,
            object::MODES_OF_OPERATION_DISPLAY,
            0,
            Expect::Equals(i32::from(object::MODE_CSP)),
        ));
        Plan { steps: s }
    }

    /// The transfers, in order.
    #[must_use]
    pub fn steps(&self) -> &[Step] {
        &self.steps
    }
}

/// What a CiA 402 drive that supports CSP and accepts every setting answers to `request`:
/// a download is acknowledged, an upload of the device type, the supported drive modes or
/// the mode display reads what commissioning expects, any other upload reads zero. For
/// in-memory drives in tests and on boards without drives (an echo, not a drive).
#[must_use]
pub fn accepting_answer(request: &SdoRequest) -> crate::sdo::SdoResponse {
    use crate::sdo::{SdoRequestOp, SdoResponseOp};
    let op = match request.op {
        SdoRequestOp::Download(_) | SdoRequestOp::Abort(_) => SdoResponseOp::Download,
        SdoRequestOp::Upload => SdoResponseOp::Upload(match request.index {
            object::DEVICE_TYPE => SdoData::from_u32(u32::from(PROFILE_402)),
            object::SUPPORTED_DRIVE_MODES => SdoData::from_u32(CSP_SUPPORTED),
            object::MODES_OF_OPERATION_DISPLAY => SdoData::from_i8(object::MODE_CSP),
            _ => SdoData::from_u32(0),
        }),
    };
    crate::sdo::SdoResponse::new(request.node, request.index, request.subindex, op)
}

/// The CiA 301 text of an SDO abort code, or `None` for a code it does not define.
#[must_use]
pub const fn abort_text(code: u32) -> Option<&'static str> {
    Some(match code {
        0x0503_0000 => "toggle bit not alternated",
        0x0504_0000 => "SDO protocol timed out",
        0x0504_0001 => "client/server command specifier not valid or unknown",
        0x0504_0002 => "invalid block size",
        0x0504_0003 => "invalid sequence number",
        0x0504_0004 => "CRC error",
        0x0504_0005 => "out of memory",
        0x0601_0000 => "unsupported access to an object",
        0x0601_0001 => "attempt to read a write only object",
        0x0601_0002 => "attempt to write a read only object",
        0x0602_0000 => "object does not exist in the object dictionary",
        0x0604_0041 => "object cannot be mapped to the PDO",
        0x0604_0042 => "the number and length of the objects to be mapped would exceed PDO length",
        0x0604_0043 => "general parameter incompatibility",
        0x0604_0047 => "general internal incompatibility in the device",
        0x0606_0000 => "access failed due to a hardware error",
        0x0607_0010 => "data type does not match, length of service parameter does not match",
        0x0607_0012 => "data type does not match, length of service parameter too high",
        0x0607_0013 => "data type does not match, length of service parameter too low",
        0x0609_0011 => "sub-index does not exist",
        0x0609_0030 => "invalid value for parameter",
        0x0609_0031 => "value of parameter written too high",
        0x0609_0032 => "value of parameter written too low",
        0x0609_0036 => "maximum value is less than minimum value",
        0x060A_0023 => "resource not available: SDO connection",
        0x0800_0000 => "general error",
        0x0800_0020 => "data cannot be transferred or stored to the application",
        0x0800_0021 => "data cannot be transferred or stored because of local control",
        0x0800_0022 => "data cannot be transferred or stored because of the present device state",
        0x0800_0023 => {
            "object dictionary dynamic generation fails or no object dictionary is present"
        }
        0x0800_0024 => "no data available",
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sdo::SdoRequestOp;
    use crate::wire::test_node as node;

    fn settings() -> Settings {
        Settings {
            heartbeat_ms: 100,
            master: node(127),
            consumer_ms: 350,
            interpolation: (4, -3),
        }
    }

    fn describe(step: &Step) -> String {
        let r = step.request;
        match r.op {
            SdoRequestOp::Download(d) => {
                format!("w {:04X}:{:02X}={:X}", r.index, r.subindex, d.to_u32())
            }
            SdoRequestOp::Upload => format!("r {:04X}:{:02X}", r.index, r.subindex),
            SdoRequestOp::Abort(_) => unreachable!(),
        }
    }

    #[test]
    fn default_plan_in_order() {
        let plan = Plan::new(node(3), &PdoLayout::default(), &settings());
        let got: std::vec::Vec<String> = plan.steps().iter().map(describe).collect();
        let want = [
            "r 1000:00",
            "r 6502:00",
            "w 1400:01=80000203",
            "w 1600:00=0",
            "w 1600:01=60400010",
            "w 1600:02=607A0020",
            "w 1600:00=2",
            "w 1400:02=1",
            "w 1400:01=203",
            "w 1800:01=C0000183",
            "w 1A00:00=0",
            "w 1A00:01=60410010",
            "w 1A00:02=60640020",
            "w 1A00:00=2",
            "w 1800:02=1",
            "w 1800:01=40000183",
            "w 1801:01=C0000283",
            "w 1A01:00=0",
            "w 1A01:01=606C0020",
            "w 1A01:00=1",
            "w 1801:02=1",
            "w 1801:01=40000283",
            "w 1017:00=64",
            "w 1016:01=7F015E",
            "w 6060:00=8",
            "w 60C2:01=4",
            "w 60C2:02=FD",
            "r 6061:00",
        ];
        assert_eq!(got, want);
        assert_eq!(PdoLayout::default().validate(), Ok(()));
    }

    #[test]
    fn an_empty_pdo_is_only_disabled() {
        let layout = PdoLayout {
            tpdo2: PdoMapping::EMPTY,
            ..PdoLayout::CSP
        };
        let plan = Plan::new(node(1), &layout, &settings());
        let tpdo2: std::vec::Vec<String> = plan
            .steps()
            .iter()
            .filter(|s| matches!(s.request.index, 0x1801 | 0x1A01))
            .map(describe)
            .collect();
        assert_eq!(tpdo2, ["w 1801:01=C0000281"]);
        assert_eq!(layout.validate(), Ok(()));
    }

    #[test]
    fn longest_plan_fits() {
        let eight = [MapEntry::new(0x2000, 1, 8); 8];
        let mut m = PdoMapping::new(&eight).unwrap();
        for (i, e) in m.entries.iter_mut().enumerate() {
            e.subindex = i as u8;
        }
        let layout = PdoLayout {
            rpdo1: m,
            tpdo1: m,
            tpdo2: m,
        };
        assert_eq!(
            Plan::new(node(1), &layout, &settings()).steps().len(),
            MAX_STEPS
        );
    }

    #[test]
    fn layouts_refused() {
        let d = PdoLayout::default();
        let e = |l: PdoLayout| l.validate().unwrap_err();
        let mut l = d;
        l.rpdo1 = PdoMapping::new(&[MapEntry::CONTROLWORD]).unwrap();
        assert_eq!(e(l), LayoutError::Missing(0x607A));
        let mut l = d;
        l.tpdo1 = PdoMapping::new(&[MapEntry::STATUSWORD]).unwrap();
        assert_eq!(e(l), LayoutError::Missing(0x6064));
        let mut l = d;
        l.rpdo1 = PdoMapping::new(&[
            MapEntry::CONTROLWORD,
            MapEntry::TARGET_POSITION,
            MapEntry::MODE_DISPLAY,
        ])
        .unwrap();
        assert_eq!(e(l), LayoutError::UnknownRpdoObject(MapEntry::MODE_DISPLAY));
        let mut l = d;
        l.tpdo2 = PdoMapping::new(&[MapEntry::STATUSWORD]).unwrap();
        assert_eq!(e(l), LayoutError::Duplicate(MapEntry::STATUSWORD));
        let mut l = d;
        l.tpdo2 = PdoMapping::new(&[MapEntry::new(0x606C, 0, 16)]).unwrap();
        assert!(matches!(e(l), LayoutError::WrongLength(_)));
        assert_eq!(
            PdoMapping::new(&[MapEntry::new(0x6040, 0, 12)]),
            Err(LayoutError::BadLength(MapEntry::new(0x6040, 0, 12)))
        );
        assert_eq!(
            PdoMapping::new(&[MapEntry::TARGET_POSITION; 3]),
            Err(LayoutError::TooLong)
        );
        assert_eq!(
            PdoMapping::new(&[MapEntry::MODE_DISPLAY; 9]),
            Err(LayoutError::TooManyEntries)
        );
    }

    #[test]
    fn pack_and_read() {
        let m = PdoMapping::new(&[
            MapEntry::STATUSWORD,
            MapEntry::MODE_DISPLAY,
            MapEntry::POSITION_ACTUAL,
        ])
        .unwrap();
        let (data, n) = m.pack(|e| match e.index {
            0x6041 => 0x1237,
            0x6061 => 0xF8, // -8 as an i8
            _ => (-5i32) as u32,
        });
        assert_eq!(n, 7);
        let d = &data[..n];
        assert_eq!(d, &[0x37, 0x12, 0xF8, 0xFB, 0xFF, 0xFF, 0xFF]);
        assert_eq!(m.read_unsigned(d, 0x6041), Some(0x1237));
        assert_eq!(m.read_signed(d, 0x6061), Some(-8));
        assert_eq!(m.read_unsigned(d, 0x6061), Some(0xF8));
        assert_eq!(m.read_signed(d, 0x6064), Some(-5));
        assert_eq!(m.read_signed(d, 0x606C), None);
        assert_eq!(m.read_signed(&d[..6], 0x6041), None, "wrong length");
    }

    proptest::proptest! {
        #[test]
        fn what_is_packed_reads_back(
            bits in proptest::collection::vec(proptest::sample::select(vec![8u8, 16, 32]), 0..=8),
            values in proptest::collection::vec(proptest::prelude::any::<u32>(), 8),
            data in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..=9),
        ) {
            let entries: std::vec::Vec<MapEntry> = bits
                .iter()
                .enumerate()
                .map(|(i, &b)| MapEntry::new(0x2000 + i as u16, 0, b))
                .collect();
            let Ok(m) = PdoMapping::new(&entries) else {
                let total: usize = bits.iter().map(|&b| usize::from(b) / 8).sum();
                proptest::prop_assert!(total > 8);
                return Ok(());
            };
            let (packed, n) = m.pack(|e| values[usize::from(e.index - 0x2000)]);
            proptest::prop_assert_eq!(n, m.byte_len());
            for e in m.entries() {
                let v = values[usize::from(e.index - 0x2000)];
                let mask = if e.bits == 32 { u32::MAX } else { (1 << e.bits) - 1 };
                proptest::prop_assert_eq!(m.read_unsigned(&packed[..n], e.index), Some(v & mask));
            }
            // Arbitrary data: read only at the mapping's length, never a panic.
            for e in m.entries() {
                let got = m.read_signed(&data, e.index);
                proptest::prop_assert_eq!(got.is_some(), data.len() == n);
            }
        }
    }

    #[test]
    fn checks_of_values_read() {
        let plan = Plan::new(node(1), &PdoLayout::default(), &settings());
        let [dev, modes, ..] = plan.steps() else {
            panic!()
        };
        assert!(dev.accepts(Some(SdoData::from_u32(0x0002_0192))));
        assert!(!dev.accepts(Some(SdoData::from_u32(0x0002_0191))));
        assert!(!dev.accepts(None));
        assert!(modes.accepts(Some(SdoData::from_u32(0x0000_03A5))));
        assert!(!modes.accepts(Some(SdoData::from_u32(0x0000_0005))));
        let last = plan.steps().last().unwrap();
        assert!(last.accepts(Some(SdoData::from_i8(8))));
        assert!(!last.accepts(Some(SdoData::from_i8(1))));
        assert_eq!(
            abort_text(0x0602_0000),
            Some("object does not exist in the object dictionary")
        );
        assert_eq!(abort_text(0x1234_5678), None);
        for step in plan.steps() {
            let answer = accepting_answer(&step.request);
            assert!(answer.answers(&step.request));
            let data = match answer.op {
                crate::sdo::SdoResponseOp::Upload(d) => Some(d),
                _ => None,
            };
            assert!(step.accepts(data), "{step:?}");
        }
    }
}
