//! Serial framing: each datagram is COBS-encoded and followed by a `0x00` delimiter.
//!
//! The decoder resynchronises on the next `0x00` after garbage, an invalid encoding or an
//! overlong frame; empty frames (two delimiters in a row) are skipped, so a sender may
//! precede each frame with a delimiter to flush line noise.

use crate::MAX_DATAGRAM;

/// Largest COBS encoding of a [`MAX_DATAGRAM`]-byte datagram, delimiter excluded: the
/// buffer size for a [`FrameDecoder`].
pub const MAX_ENCODED: usize = cobs::max_encoding_length(MAX_DATAGRAM);
/// Largest frame on the wire, delimiter included: the buffer size for [`encode_frame`].
pub const MAX_FRAME: usize = MAX_ENCODED + 1;

/// Why a frame could not be encoded or was dropped.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    /// Encoding: the output buffer is too small.
    #[error("frame buffer too small")]
    BufferTooSmall,
    /// Decoding: more bytes than the buffer holds arrived before a delimiter; they were
    /// discarded up to the next delimiter.
    #[error("frame longer than the buffer")]
    Overlong,
    /// Decoding: the bytes between two delimiters are not valid COBS.
    #[error("invalid COBS encoding")]
    BadEncoding,
}

/// Writes `datagram` COBS-encoded plus the `0x00` delimiter into `out`; returns the length.
pub fn encode_frame(datagram: &[u8], out: &mut [u8]) -> Result<usize, FrameError> {
    let n = cobs::try_encode(datagram, out).map_err(|_| FrameError::BufferTooSmall)?;
    let end = out.get_mut(n).ok_or(FrameError::BufferTooSmall)?;
    *end = 0;
    Ok(n + 1)
}

/// The result of [`FrameDecoder::feed`].
#[derive(Debug, PartialEq, Eq)]
pub enum Feed<'a, 'b> {
    /// Every byte was consumed; no frame completed.
    Consumed,
    /// A frame completed: the decoded datagram and the input bytes not yet consumed.
    Frame {
        /// The decoded datagram (borrowed from the decoder's buffer).
        datagram: &'a [u8],
        /// Input after the frame's delimiter.
        remaining: &'b [u8],
    },
    /// A frame was dropped: why, and the input bytes not yet consumed.
    Error {
        /// Why the frame was dropped.
        error: FrameError,
        /// Input after the point of the error.
        remaining: &'b [u8],
    },
}

/// Accumulates a byte stream into frames, with an `N`-byte buffer for the encoded frame
/// without its delimiter (use [`MAX_ENCODED`] for full-size datagrams); a longer frame is
/// [`FrameError::Overlong`].
pub struct FrameDecoder<const N: usize> {
    buf: [u8; N],
    len: usize,
    discarding: bool,
}

impl<const N: usize> Default for FrameDecoder<N> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const N: usize> FrameDecoder<N> {
    /// An empty decoder.
    #[must_use]
    pub const fn new() -> Self {
        FrameDecoder {
            buf: [0; N],
            len: 0,
            discarding: false,
        }
    }

    /// Feeds bytes until a frame completes, a frame is dropped, or the input is consumed.
    /// Call again with `remaining` until [`Feed::Consumed`].
    pub fn feed<'a, 'b>(&'a mut self, input: &'b [u8]) -> Feed<'a, 'b> {
        let mut rest = input;
        while let Some((&byte, tail)) = rest.split_first() {
            rest = tail;
            if byte == 0 {
                let len = core::mem::replace(&mut self.len, 0);
                if core::mem::replace(&mut self.discarding, false) || len == 0 {
                    continue;
                }
                let Some(frame) = self.buf.get_mut(..len) else {
                    return Feed::Error {
                        error: FrameError::Overlong,
                        remaining: rest,
                    };
                };
                return match cobs::decode_in_place(frame) {
                    Ok(n) => Feed::Frame {
                        datagram: frame.get(..n).unwrap_or(&[]),
                        remaining: rest,
                    },
                    Err(_) => Feed::Error {
                        error: FrameError::BadEncoding,
                        remaining: rest,
                    },
                };
            }
            if self.discarding {
                continue;
            }
            match self.buf.get_mut(self.len) {
                Some(slot) => {
                    *slot = byte;
                    self.len += 1;
                }
                None => {
                    self.len = 0;
                    self.discarding = true;
                    return Feed::Error {
                        error: FrameError::Overlong,
                        remaining: rest,
                    };
                }
            }
        }
        Feed::Consumed
    }

    /// Feeds all of `input`: [`feed`](Self::feed) until [`Feed::Consumed`], calling `each`
    /// with every decoded datagram (`Ok`) and every dropped frame's reason (`Err`), in order.
    pub fn feed_all(&mut self, input: &[u8], mut each: impl FnMut(Result<&[u8], FrameError>)) {
        let mut input = input;
        loop {
            match self.feed(input) {
                Feed::Consumed => return,
                Feed::Frame {
                    datagram,
                    remaining,
                } => {
                    each(Ok(datagram));
                    input = remaining;
                }
                Feed::Error { error, remaining } => {
                    each(Err(error));
                    input = remaining;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn literal_frame() {
        let mut out = [0u8; 16];
        let n = encode_frame(&[0x11, 0x00, 0x22, 0x33], &mut out).unwrap();
        assert_eq!(&out[..n], &[0x02, 0x11, 0x03, 0x22, 0x33, 0x00]);
        let mut d: FrameDecoder<16> = FrameDecoder::new();
        match d.feed(&out[..n]) {
            Feed::Frame {
                datagram,
                remaining,
            } => {
                assert_eq!(datagram, &[0x11, 0x00, 0x22, 0x33]);
                assert!(remaining.is_empty());
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn resync_after_garbage_and_overlong() {
        let mut d: FrameDecoder<8> = FrameDecoder::new();
        // Garbage that is not valid COBS (code 0x05 promises 4 bytes, 1 follows).
        let stream = [0x05, 0x01, 0x00, 0x02, 0xaa, 0x00];
        let Feed::Error { error, remaining } = d.feed(&stream) else {
            panic!("expected an error")
        };
        assert_eq!(error, FrameError::BadEncoding);
        let Feed::Frame {
            datagram,
            remaining,
        } = d.feed(remaining)
        else {
            panic!("expected a frame")
        };
        assert_eq!(datagram, &[0xaa]);
        assert!(remaining.is_empty());
        // Nine non-zero bytes overflow an 8-byte buffer; the rest up to 0x00 is skipped.
        let stream = [1, 1, 1, 1, 1, 1, 1, 1, 1, 7, 7, 0, 0, 0x02, 0xbb, 0x00];
        let Feed::Error { error, remaining } = d.feed(&stream) else {
            panic!("expected an error")
        };
        assert_eq!(error, FrameError::Overlong);
        let Feed::Frame { datagram, .. } = d.feed(remaining) else {
            panic!("expected a frame")
        };
        assert_eq!(datagram, &[0xbb]);
    }

    #[test]
    fn split_across_feeds() {
        let mut out = [0u8; MAX_FRAME];
        let datagram: std::vec::Vec<u8> = (0..1472u32).map(|i| (i % 7) as u8).collect();
        let n = encode_frame(&datagram, &mut out).unwrap();
        let mut d: FrameDecoder<MAX_ENCODED> = FrameDecoder::new();
        assert_eq!(d.feed(&out[..100]), Feed::Consumed);
        match d.feed(&out[100..n]) {
            Feed::Frame { datagram: got, .. } => assert_eq!(got, &datagram[..]),
            other => panic!("{other:?}"),
        }
        // The worst case (no zero byte) fills the decoder exactly; one byte more overflows.
        let full = [0x5au8; MAX_DATAGRAM];
        let n = encode_frame(&full, &mut out).unwrap();
        assert_eq!(n, MAX_FRAME);
        assert!(matches!(d.feed(&out[..n]), Feed::Frame { datagram, .. } if datagram == full));
        let mut long = out[..n - 1].to_vec();
        long.push(0x01);
        long.push(0x00);
        assert!(matches!(
            d.feed(&long),
            Feed::Error {
                error: FrameError::Overlong,
                ..
            }
        ));
        let mut small = [0u8; 4];
        assert_eq!(
            encode_frame(&[1, 2, 3, 4], &mut small),
            Err(FrameError::BufferTooSmall)
        );
    }
}
