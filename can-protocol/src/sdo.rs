//! Expedited SDO transfers (requests on 0x600 + node, responses on 0x580 + node).
//!
//! Byte 0 is the command specifier, bytes 1–2 the index (LE), byte 3 the subindex, bytes
//! 4–7 the data (LE) or abort code. Only expedited transfers with the size indicated and
//! aborts are supported: download request 0x2F/0x2B/0x27/0x23 (1/2/3/4 bytes), download
//! response 0x60, upload request 0x40, upload response 0x4F/0x4B/0x47/0x43 (and 0x42, size
//! not indicated, read as 4 bytes; it re-encodes as 0x43), abort 0x80.

use seam_hal::CanFrame;

use crate::id::{CobId, Function, NodeId};
use crate::object;
use crate::wire::{fixed, frame, node_frame, ParseError};

/// Abort code: toggle bit not alternated.
pub const ABORT_TOGGLE_BIT: u32 = 0x0503_0000;
/// Abort code: SDO protocol timed out.
pub const ABORT_TIMEOUT: u32 = 0x0504_0000;
/// Abort code: unsupported access to an object.
pub const ABORT_UNSUPPORTED_ACCESS: u32 = 0x0601_0000;
/// Abort code: object does not exist in the object dictionary.
pub const ABORT_NO_OBJECT: u32 = 0x0602_0000;
/// Abort code: subindex does not exist.
pub const ABORT_NO_SUBINDEX: u32 = 0x0609_0011;
/// Abort code: value range of parameter exceeded.
pub const ABORT_VALUE_RANGE: u32 = 0x0609_0030;
/// Abort code: general error.
pub const ABORT_GENERAL: u32 = 0x0800_0000;

/// 1 to 4 bytes of expedited SDO data, little-endian.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct SdoData {
    len: u8,
    /// Bytes at and beyond `len` are always zero.
    bytes: [u8; 4],
}

impl SdoData {
    /// The data `bytes`, or `None` unless 1 to 4 bytes long.
    #[must_use]
    pub fn new(bytes: &[u8]) -> Option<Self> {
        if bytes.is_empty() || bytes.len() > 4 {
            return None;
        }
        let mut buf = [0u8; 4];
        buf.get_mut(..bytes.len())?.copy_from_slice(bytes);
        Some(SdoData {
            len: bytes.len() as u8,
            bytes: buf,
        })
    }

    /// One byte, unsigned.
    #[must_use]
    pub const fn from_u8(v: u8) -> Self {
        SdoData {
            len: 1,
            bytes: [v, 0, 0, 0],
        }
    }

    /// One byte, signed.
    #[must_use]
    pub const fn from_i8(v: i8) -> Self {
        Self::from_u8(v as u8)
    }

    /// Two bytes, unsigned.
    #[must_use]
    pub const fn from_u16(v: u16) -> Self {
        let [a, b] = v.to_le_bytes();
        SdoData {
            len: 2,
            bytes: [a, b, 0, 0],
        }
    }

    /// Four bytes, unsigned.
    #[must_use]
    pub const fn from_u32(v: u32) -> Self {
        SdoData {
            len: 4,
            bytes: v.to_le_bytes(),
        }
    }

    /// Four bytes, signed.
    #[must_use]
    pub const fn from_i32(v: i32) -> Self {
        Self::from_u32(v as u32)
    }

    /// The data bytes (1 to 4).
    #[must_use]
    pub fn as_bytes(&self) -> &[u8] {
        self.bytes.get(..usize::from(self.len)).unwrap_or(&[])
    }

    /// The number of bytes, 1..=4.
    #[must_use]
    pub const fn len(&self) -> usize {
        self.len as usize
    }

    /// Always false: expedited data has at least one byte.
    #[must_use]
    pub const fn is_empty(&self) -> bool {
        false
    }

    /// The value zero-extended to 32 bits.
    #[must_use]
    pub const fn to_u32(&self) -> u32 {
        u32::from_le_bytes(self.bytes)
    }

    /// The value sign-extended from its length to 32 bits.
    #[must_use]
    pub const fn to_i32(&self) -> i32 {
        let shift = 32 - 8 * (self.len as u32);
        ((self.to_u32() << shift) as i32) >> shift
    }

    /// Reads `n` (1..=4) data bytes from `d`.
    fn read(n: usize, d: [u8; 4]) -> Option<Self> {
        Self::new(d.get(..n)?)
    }
}

/// What a client (the master) asks of an SDO server.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum SdoRequestOp {
    /// Expedited download (write) of the data.
    Download(SdoData),
    /// Upload (read) request.
    Upload,
    /// Abort the transfer with the abort code.
    Abort(u32),
}

/// An SDO request, client to server (COB-ID 0x600 + node, 8 bytes).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct SdoRequest {
    /// The addressed node (the SDO server).
    pub node: NodeId,
    /// The object index.
    pub index: u16,
    /// The object subindex.
    pub subindex: u8,
    /// The operation.
    pub op: SdoRequestOp,
}

/// What an SDO server answers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum SdoResponseOp {
    /// The download was accepted.
    Download,
    /// Expedited upload response with the data.
    Upload(SdoData),
    /// The transfer was aborted with the abort code.
    Abort(u32),
}

/// An SDO response, server to client (COB-ID 0x580 + node, 8 bytes).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct SdoResponse {
    /// The answering node.
    pub node: NodeId,
    /// The object index.
    pub index: u16,
    /// The object subindex.
    pub subindex: u8,
    /// The answer.
    pub op: SdoResponseOp,
}

/// Splits an 8-byte SDO frame of `function` into (node, command, index, subindex, data).
fn split(f: &CanFrame, function: Function) -> Result<SdoFields, ParseError> {
    let (node, data) = node_frame(f, function)?;
    let [cs, i0, i1, sub, d0, d1, d2, d3] = fixed::<8>(data)?;
    Ok((
        node,
        cs,
        u16::from_le_bytes([i0, i1]),
        sub,
        [d0, d1, d2, d3],
    ))
}

/// (node, command, index, subindex, data) of an SDO frame.
type SdoFields = (NodeId, u8, u16, u8, [u8; 4]);

/// The SDO frame of `function` with these fields.
fn join(function: Function, (node, cs, index, subindex, d): SdoFields) -> CanFrame {
    let id = CobId::of(function, node).unwrap_or(CobId::NMT);
    let [i0, i1] = index.to_le_bytes();
    let [d0, d1, d2, d3] = d;
    frame(id, &[cs, i0, i1, subindex, d0, d1, d2, d3])
}

/// The byte count of an expedited command `cs` with base `base` (0x23 or 0x43), if it is
/// one.
fn expedited_len(cs: u8, base: u8) -> Option<usize> {
    (cs & 0xF3 == base).then(|| 4 - usize::from((cs >> 2) & 3))
}

/// The expedited command with base `base` for `n` (1..=4) bytes.
fn expedited_cs(base: u8, n: usize) -> u8 {
    base | (((4 - n.clamp(1, 4)) as u8) << 2)
}

impl SdoRequest {
    /// The request `op` on `index`/`subindex` of `node`.
    #[must_use]
    pub const fn new(node: NodeId, index: u16, subindex: u8, op: SdoRequestOp) -> Self {
        SdoRequest {
            node,
            index,
            subindex,
            op,
        }
    }

    /// An expedited download of `data` to `index`/`subindex`.
    #[must_use]
    pub const fn download(node: NodeId, index: u16, subindex: u8, data: SdoData) -> Self {
        Self::new(node, index, subindex, SdoRequestOp::Download(data))
    }

    /// An upload (read) request for `index`/`subindex`.
    #[must_use]
    pub const fn upload(node: NodeId, index: u16, subindex: u8) -> Self {
        Self::new(node, index, subindex, SdoRequestOp::Upload)
    }

    /// Sets the mode of operation (0x6060) to cyclic synchronous position (8).
    #[must_use]
    pub const fn mode_csp(node: NodeId) -> Self {
        Self::download(
            node,
            object::MODES_OF_OPERATION,
            0,
            SdoData::from_i8(object::MODE_CSP),
        )
    }

    /// Sets the interpolation period (0x60C2) to `units` · 10^`exponent` s: sub 1 = units
    /// (u8), sub 2 = exponent (i8). Send both, sub 1 first.
    #[must_use]
    pub const fn interpolation_period(node: NodeId, units: u8, exponent: i8) -> [Self; 2] {
        [
            Self::download(
                node,
                object::INTERPOLATION_PERIOD,
                1,
                SdoData::from_u8(units),
            ),
            Self::download(
                node,
                object::INTERPOLATION_PERIOD,
                2,
                SdoData::from_i8(exponent),
            ),
        ]
    }

    /// Decodes an SDO request.
    ///
    /// # Errors
    ///
    /// A [`ParseError`] for a non-standard or remote frame, a COB-ID outside
    /// 0x601..=0x67F, a length other than 8 or an unsupported command specifier.
    pub fn parse(f: &CanFrame) -> Result<Self, ParseError> {
        let (node, cs, index, subindex, d) = split(f, Function::SdoRx)?;
        let op = match cs {
            0x40 => SdoRequestOp::Upload,
            0x80 => SdoRequestOp::Abort(u32::from_le_bytes(d)),
            _ => {
                let n = expedited_len(cs, 0x23).ok_or(ParseError::InvalidSdoCommand(cs))?;
                SdoRequestOp::Download(
                    SdoData::read(n, d).ok_or(ParseError::InvalidSdoCommand(cs))?,
                )
            }
        };
        Ok(Self::new(node, index, subindex, op))
    }

    /// Encodes the request.
    #[must_use]
    pub fn emit(&self) -> CanFrame {
        let (cs, d) = match self.op {
            SdoRequestOp::Download(data) => (expedited_cs(0x23, data.len()), data.bytes),
            SdoRequestOp::Upload => (0x40, [0; 4]),
            SdoRequestOp::Abort(code) => (0x80, code.to_le_bytes()),
        };
        join(
            Function::SdoRx,
            (self.node, cs, self.index, self.subindex, d),
        )
    }
}

impl SdoResponse {
    /// The answer `op` from `node` about `index`/`subindex`.
    #[must_use]
    pub const fn new(node: NodeId, index: u16, subindex: u8, op: SdoResponseOp) -> Self {
        SdoResponse {
            node,
            index,
            subindex,
            op,
        }
    }

    /// Decodes an SDO response.
    ///
    /// # Errors
    ///
    /// A [`ParseError`] for a non-standard or remote frame, a COB-ID outside
    /// 0x581..=0x5FF, a length other than 8 or an unsupported command specifier
    /// (segmented and block transfers included).
    pub fn parse(f: &CanFrame) -> Result<Self, ParseError> {
        let (node, cs, index, subindex, d) = split(f, Function::SdoTx)?;
        let op = match cs {
            0x60 => SdoResponseOp::Download,
            0x80 => SdoResponseOp::Abort(u32::from_le_bytes(d)),
            // Expedited without the size indicated (CiA 301 allows it): all four bytes.
            0x42 => {
                SdoResponseOp::Upload(SdoData::read(4, d).ok_or(ParseError::InvalidSdoCommand(cs))?)
            }
            _ => {
                let n = expedited_len(cs, 0x43).ok_or(ParseError::InvalidSdoCommand(cs))?;
                SdoResponseOp::Upload(SdoData::read(n, d).ok_or(ParseError::InvalidSdoCommand(cs))?)
            }
        };
        Ok(Self::new(node, index, subindex, op))
    }

    /// Encodes the response.
    #[must_use]
    pub fn emit(&self) -> CanFrame {
        let (cs, d) = match self.op {
            SdoResponseOp::Download => (0x60, [0; 4]),
            SdoResponseOp::Upload(data) => (expedited_cs(0x43, data.len()), data.bytes),
            SdoResponseOp::Abort(code) => (0x80, code.to_le_bytes()),
        };
        join(
            Function::SdoTx,
            (self.node, cs, self.index, self.subindex, d),
        )
    }

    /// Whether this answers `request` (same node, index and subindex, matching kind or an
    /// abort).
    #[must_use]
    pub fn answers(&self, request: &SdoRequest) -> bool {
        let kind = matches!(
            (self.op, request.op),
            (SdoResponseOp::Download, SdoRequestOp::Download(_))
                | (SdoResponseOp::Upload(_), SdoRequestOp::Upload)
                | (SdoResponseOp::Abort(_), _)
        );
        kind && self.node == request.node
            && self.index == request.index
            && self.subindex == request.subindex
    }
}

/// The interpolation period (units, exponent) for `period_us` microseconds, preferring
/// milliseconds (4000 µs = 4 · 10⁻³ s), or `None` if no u8 units value fits.
#[must_use]
pub fn interpolation_period_for(period_us: u32) -> Option<(u8, i8)> {
    if period_us == 0 {
        return None;
    }
    // (divisor in µs, exponent), ms first, then finer, then coarser.
    const STEPS: [(u32, i8); 7] = [
        (1_000, -3),
        (100, -4),
        (10, -5),
        (1, -6),
        (10_000, -2),
        (100_000, -1),
        (1_000_000, 0),
    ];
    STEPS.iter().find_map(|&(div, exp)| {
        if !period_us.is_multiple_of(div) {
            return None;
        }
        u8::try_from(period_us / div).ok().map(|u| (u, exp))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::{test_frame as f, test_node as node};
    use embedded_can::Frame;

    #[test]
    fn mode_csp_bytes() {
        let req = SdoRequest::mode_csp(node(2));
        let bytes = [0x2F, 0x60, 0x60, 0x00, 0x08, 0x00, 0x00, 0x00];
        assert_eq!(req.emit(), f(0x602, &bytes));
        assert_eq!(SdoRequest::parse(&f(0x602, &bytes)), Ok(req));
    }

    #[test]
    fn interpolation_period_bytes() {
        let [units, exp] = SdoRequest::interpolation_period(node(1), 4, -3);
        assert_eq!(
            units.emit().data(),
            &[0x2F, 0xC2, 0x60, 0x01, 0x04, 0x00, 0x00, 0x00]
        );
        assert_eq!(
            exp.emit().data(),
            &[0x2F, 0xC2, 0x60, 0x02, 0xFD, 0x00, 0x00, 0x00]
        );
        assert_eq!(interpolation_period_for(4_000), Some((4, -3)));
        assert_eq!(interpolation_period_for(2_500), Some((25, -4)));
        assert_eq!(interpolation_period_for(125), Some((125, -6)));
        assert_eq!(interpolation_period_for(1_000_000), Some((100, -2)));
        assert_eq!(interpolation_period_for(0), None);
        assert_eq!(interpolation_period_for(1_234_567), None);
    }

    #[test]
    fn download_sizes() {
        for (cs, data) in [
            (0x2F, SdoData::from_u8(0xAB)),
            (0x2B, SdoData::from_u16(0xABCD)),
            (0x27, SdoData::new(&[1, 2, 3]).unwrap()),
            (0x23, SdoData::from_i32(-2)),
        ] {
            let req = SdoRequest::download(node(9), 0x607A, 0, data);
            let frame = req.emit();
            assert_eq!(frame.data().first(), Some(&cs));
            assert_eq!(frame.standard_id(), Some(0x609));
            assert_eq!(SdoRequest::parse(&frame), Ok(req));
        }
    }

    #[test]
    fn upload_request_and_response_bytes() {
        let req = SdoRequest::upload(node(1), 0x6041, 0);
        assert_eq!(
            req.emit(),
            f(0x601, &[0x40, 0x41, 0x60, 0x00, 0x00, 0x00, 0x00, 0x00])
        );
        let bytes = [0x4B, 0x41, 0x60, 0x00, 0x37, 0x02, 0x00, 0x00];
        let resp = SdoResponse::parse(&f(0x581, &bytes)).unwrap();
        assert_eq!(resp.op, SdoResponseOp::Upload(SdoData::from_u16(0x0237)));
        assert!(resp.answers(&req));
        assert_eq!(resp.emit().data(), &bytes);
        let word = [0x43, 0x64, 0x60, 0x00, 0xFE, 0xFF, 0xFF, 0xFF];
        let resp = SdoResponse::parse(&f(0x581, &word)).unwrap();
        match resp.op {
            SdoResponseOp::Upload(d) => assert_eq!(d.to_i32(), -2),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn download_response_and_abort_bytes() {
        let ack = [0x60, 0x60, 0x60, 0x00, 0x00, 0x00, 0x00, 0x00];
        let resp = SdoResponse::parse(&f(0x582, &ack)).unwrap();
        assert_eq!(resp.op, SdoResponseOp::Download);
        assert!(resp.answers(&SdoRequest::mode_csp(node(2))));
        assert!(!resp.answers(&SdoRequest::mode_csp(node(3))));
        let abort = [0x80, 0x60, 0x60, 0x00, 0x30, 0x00, 0x09, 0x06];
        let resp = SdoResponse::parse(&f(0x582, &abort)).unwrap();
        assert_eq!(resp.op, SdoResponseOp::Abort(ABORT_VALUE_RANGE));
        assert_eq!(resp.emit().data(), &abort);
        let req = SdoRequest::parse(&f(0x602, &abort)).unwrap();
        assert_eq!(req.op, SdoRequestOp::Abort(ABORT_VALUE_RANGE));
    }

    #[test]
    fn sdo_rejects_bad_frames() {
        // Segmented / unsized / block specifiers.
        for cs in [0x00, 0x21, 0x22, 0x41, 0x20, 0xA0, 0xC0, 0x61] {
            let d = [cs, 0x00, 0x10, 0x00, 0, 0, 0, 0];
            assert_eq!(
                SdoResponse::parse(&f(0x581, &d)),
                Err(ParseError::InvalidSdoCommand(cs))
            );
        }
        for cs in [0x60, 0x43, 0x22, 0x21] {
            let d = [cs, 0x00, 0x10, 0x00, 0, 0, 0, 0];
            assert_eq!(
                SdoRequest::parse(&f(0x601, &d)),
                Err(ParseError::InvalidSdoCommand(cs))
            );
        }
        assert_eq!(
            SdoResponse::parse(&f(0x601, &[0x60, 0, 0, 0, 0, 0, 0, 0])),
            Err(ParseError::UnexpectedCobId(0x601))
        );
        assert_eq!(
            SdoResponse::parse(&f(0x581, &[0x60, 0, 0, 0])),
            Err(ParseError::BadLength {
                expected: 8,
                actual: 4
            })
        );
    }

    #[test]
    fn an_upload_without_its_size_is_four_bytes() {
        let d = [0x42, 0x61, 0x60, 0x00, 0x08, 0x00, 0x00, 0x00];
        let r = SdoResponse::parse(&f(0x581, &d)).unwrap();
        assert_eq!(r.op, SdoResponseOp::Upload(SdoData::from_u32(8)));
        assert_eq!(r.emit().data()[0], 0x43);
    }

    #[test]
    fn sdo_data_sign_extension() {
        assert_eq!(SdoData::from_i8(-3).to_i32(), -3);
        assert_eq!(SdoData::from_i8(-3).to_u32(), 0xFD);
        assert_eq!(SdoData::new(&[0xFF, 0x7F]).unwrap().to_i32(), 0x7FFF);
        assert_eq!(SdoData::new(&[0x00, 0x80]).unwrap().to_i32(), -32768);
        assert_eq!(SdoData::new(&[]), None);
        assert_eq!(SdoData::new(&[0; 5]), None);
    }
}
