//! The decoding error shared by every CANopen frame decoder, and frame helpers.

use embedded_can::Frame;
use seam_hal::CanFrame;

use crate::id::{CobId, Function, NodeId};

/// A frame could not be decoded as the expected message.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ParseError {
    /// The frame has a 29-bit identifier; CANopen uses 11-bit ids.
    #[error("extended (29-bit) identifier")]
    ExtendedFrame,
    /// The frame is a remote frame (RTR); seam neither sends nor answers them.
    #[error("remote frame")]
    RemoteFrame,
    /// The frame is a CAN FD frame; seam's CANopen is classic CAN (CiA 301).
    #[error("CAN FD frame (CANopen here is classic CAN)")]
    FdFrame,
    /// The COB-ID is not the one this decoder handles (the raw COB-ID).
    #[error("unexpected COB-ID 0x{0:03X}")]
    UnexpectedCobId(u16),
    /// The data length is wrong for the message.
    #[error("data length {actual}, expected {expected}")]
    BadLength {
        /// The length the message has.
        expected: u8,
        /// The length the frame has.
        actual: u8,
    },
    /// A node id field is outside 1..=127 (0 is allowed only where it means "all").
    #[error("invalid node id {0}")]
    InvalidNodeId(u8),
    /// The NMT command specifier is not start, stop, pre-operational, reset node or reset
    /// communication.
    #[error("invalid NMT command 0x{0:02X}")]
    InvalidNmtCommand(u8),
    /// The heartbeat state is not boot-up, stopped, operational or pre-operational.
    #[error("invalid heartbeat state 0x{0:02X}")]
    InvalidNmtState(u8),
    /// The SYNC counter is outside 1..=240.
    #[error("SYNC counter {0} outside 1..=240")]
    InvalidSyncCounter(u8),
    /// The SDO command specifier is not an expedited transfer or abort seam understands.
    #[error("unsupported SDO command specifier 0x{0:02X}")]
    InvalidSdoCommand(u8),
}

/// The COB-ID and data of a classic data frame with an 11-bit id.
pub fn standard(frame: &CanFrame) -> Result<(CobId, &[u8]), ParseError> {
    if frame.is_fd() {
        return Err(ParseError::FdFrame);
    }
    if frame.is_extended() {
        return Err(ParseError::ExtendedFrame);
    }
    if frame.is_remote_frame() {
        return Err(ParseError::RemoteFrame);
    }
    let raw = frame.standard_id().ok_or(ParseError::ExtendedFrame)?;
    let id = CobId::new(raw).ok_or(ParseError::UnexpectedCobId(raw))?;
    Ok((id, frame.data()))
}

/// The data of a frame that must be on the fixed COB-ID `id` (NMT, SYNC).
pub(crate) fn fixed_id_frame(frame: &CanFrame, id: CobId) -> Result<&[u8], ParseError> {
    match standard(frame)? {
        (got, data) if got == id => Ok(data),
        (got, _) => Err(ParseError::UnexpectedCobId(got.raw())),
    }
}

/// The node of a frame that must carry the per-node `function`, and its data.
pub(crate) fn node_frame(
    frame: &CanFrame,
    function: Function,
) -> Result<(NodeId, &[u8]), ParseError> {
    let (id, data) = standard(frame)?;
    match id.classify() {
        Ok((f, Some(node))) if f == function => Ok((node, data)),
        _ => Err(ParseError::UnexpectedCobId(id.raw())),
    }
}

/// `data` as exactly `N` bytes.
pub(crate) fn fixed<const N: usize>(data: &[u8]) -> Result<[u8; N], ParseError> {
    <[u8; N]>::try_from(data).map_err(|_| ParseError::BadLength {
        expected: N as u8,
        actual: data.len() as u8,
    })
}

/// A data frame on `id` carrying `data` (at most 8 bytes; longer data is cut to 8).
pub(crate) fn frame(id: CobId, data: &[u8]) -> CanFrame {
    let mut n = data.len().min(8);
    // `CanFrame::new` fails only for more than 8 bytes, so the first pass succeeds; the
    // loop keeps this total without a panic path.
    loop {
        if let Some(f) = data
            .get(..n)
            .and_then(|d| CanFrame::new(id.standard_id(), d))
        {
            return f;
        }
        n = n.saturating_sub(1);
    }
}

/// The classic frame on 11-bit `id` with `data`, for the decoders' unit tests.
#[cfg(test)]
pub(crate) fn test_frame(id: u16, data: &[u8]) -> CanFrame {
    CanFrame::new_standard(id, data).unwrap()
}

/// Node `n`, for the unit tests.
#[cfg(test)]
pub(crate) fn test_node(n: u8) -> NodeId {
    NodeId::new(n).unwrap()
}

/// Asserts that `parse` refuses each frame `(id, data)` with its error, for the decoders'
/// unit tests.
#[cfg(test)]
pub(crate) fn assert_refused<T: core::fmt::Debug>(
    parse: impl Fn(&CanFrame) -> Result<T, ParseError>,
    cases: &[(u16, &[u8], ParseError)],
) {
    for &(id, data, error) in cases {
        assert_eq!(
            parse(&test_frame(id, data)).err(),
            Some(error),
            "{id:03X}#{data:02X?}"
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn standard_rejects_extended_and_remote() {
        let ext = CanFrame::new(embedded_can::ExtendedId::new(0x181).unwrap(), &[0]).unwrap();
        assert_eq!(standard(&ext), Err(ParseError::ExtendedFrame));
        let ext_rtr = CanFrame::new_remote(embedded_can::ExtendedId::new(0x181).unwrap(), 1);
        assert_eq!(standard(&ext_rtr.unwrap()), Err(ParseError::ExtendedFrame));
        let rtr = CanFrame::new_remote(embedded_can::StandardId::new(0x181).unwrap(), 6);
        assert_eq!(standard(&rtr.unwrap()), Err(ParseError::RemoteFrame));
    }

    #[test]
    fn standard_rejects_fd_frames() {
        let id = embedded_can::StandardId::new(0x701).unwrap();
        let fd = CanFrame::new_fd(id, &[0x05], true).unwrap();
        assert_eq!(standard(&fd), Err(ParseError::FdFrame));
        let classic = fd.with_format(false, false).unwrap();
        assert!(standard(&classic).is_ok());
    }

    #[test]
    fn fixed_reports_lengths() {
        assert_eq!(fixed::<2>(&[1, 2]), Ok([1, 2]));
        assert_eq!(
            fixed::<2>(&[1, 2, 3]),
            Err(ParseError::BadLength {
                expected: 2,
                actual: 3
            })
        );
    }

    #[test]
    fn frame_truncates_to_eight_bytes() {
        let f = frame(CobId::SYNC, &[1, 2, 3, 4, 5, 6, 7, 8, 9]);
        assert_eq!(f.data(), &[1, 2, 3, 4, 5, 6, 7, 8]);
        assert_eq!(f.standard_id(), Some(0x080));
    }
}
