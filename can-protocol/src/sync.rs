//! SYNC (0x080), with or without the 1-byte counter.

use seam_hal::CanFrame;

use crate::id::CobId;
use crate::wire::{fixed_id_frame, frame, ParseError};

/// A SYNC counter value, 1..=240 (CiA 301).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct SyncCounter(u8);

impl SyncCounter {
    /// The first counter value, 1.
    pub const FIRST: SyncCounter = SyncCounter(1);
    /// The largest counter overflow value allowed, 240.
    pub const MAX: u8 = 240;

    /// The counter `raw`, or `None` unless 1 <= `raw` <= 240.
    #[must_use]
    pub const fn new(raw: u8) -> Option<Self> {
        if raw >= 1 && raw <= Self::MAX {
            Some(SyncCounter(raw))
        } else {
            None
        }
    }

    /// The raw counter value.
    #[must_use]
    pub const fn get(self) -> u8 {
        self.0
    }

    /// The next value for a counter overflow value `overflow` (2..=240, the
    /// synchronous counter overflow value 0x1019): wraps from `overflow` to 1. An
    /// `overflow` outside 2..=240 is taken as 240.
    #[must_use]
    pub const fn next(self, overflow: u8) -> Self {
        let top = if overflow >= 2 && overflow <= Self::MAX {
            overflow
        } else {
            Self::MAX
        };
        if self.0 >= top {
            SyncCounter(1)
        } else {
            SyncCounter(self.0 + 1)
        }
    }
}

/// A SYNC frame: COB-ID 0x080, no data or a 1-byte counter.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub struct SyncFrame {
    /// The counter, if the frame carries one.
    pub counter: Option<SyncCounter>,
}

impl SyncFrame {
    /// Decodes a SYNC frame.
    ///
    /// # Errors
    ///
    /// A [`ParseError`] for a non-standard or remote frame, a COB-ID other than 0x080, a
    /// length other than 0 or 1, or a counter outside 1..=240.
    pub fn parse(f: &CanFrame) -> Result<Self, ParseError> {
        let data = fixed_id_frame(f, CobId::SYNC)?;
        match *data {
            [] => Ok(SyncFrame { counter: None }),
            [c] => Ok(SyncFrame {
                counter: Some(SyncCounter::new(c).ok_or(ParseError::InvalidSyncCounter(c))?),
            }),
            _ => Err(ParseError::BadLength {
                expected: 1,
                actual: data.len() as u8,
            }),
        }
    }

    /// Encodes the SYNC frame.
    #[must_use]
    pub fn emit(&self) -> CanFrame {
        match self.counter {
            None => frame(CobId::SYNC, &[]),
            Some(c) => frame(CobId::SYNC, &[c.get()]),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::{assert_refused, test_frame as f};

    #[test]
    fn sync_without_counter() {
        let s = SyncFrame::parse(&f(0x080, &[])).unwrap();
        assert_eq!(s.counter, None);
        assert_eq!(s.emit(), f(0x080, &[]));
    }

    #[test]
    fn sync_with_counter() {
        for c in [1u8, 17, 240] {
            let s = SyncFrame::parse(&f(0x080, &[c])).unwrap();
            assert_eq!(s.counter.map(SyncCounter::get), Some(c));
            assert_eq!(s.emit(), f(0x080, &[c]));
        }
    }

    #[test]
    fn sync_rejects_bad_frames() {
        assert_refused(
            SyncFrame::parse,
            &[
                (0x080, &[0], ParseError::InvalidSyncCounter(0)),
                (0x080, &[241], ParseError::InvalidSyncCounter(241)),
                (
                    0x080,
                    &[1, 2],
                    ParseError::BadLength {
                        expected: 1,
                        actual: 2,
                    },
                ),
                (0x081, &[], ParseError::UnexpectedCobId(0x081)),
            ],
        );
    }

    #[test]
    fn counter_wraps() {
        let c = SyncCounter::new(240).unwrap();
        assert_eq!(c.next(240), SyncCounter::FIRST);
        assert_eq!(SyncCounter::FIRST.next(240).get(), 2);
        assert_eq!(SyncCounter::new(4).unwrap().next(4), SyncCounter::FIRST);
        assert_eq!(SyncCounter::new(4).unwrap().next(0).get(), 5);
        assert_eq!(SyncCounter::new(0), None);
        assert_eq!(SyncCounter::new(241), None);
    }
}
