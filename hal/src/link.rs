//! The upstream link to the policy server: whole datagrams in, whole datagrams out.
//!
//! A UDP socket is one; a serial port with COBS framing (see `link-protocol`) is another.

use core::fmt;

/// An error on the upstream link.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LinkError {
    /// A received datagram was larger than the buffer offered; it was discarded.
    Truncated,
    /// The datagram is larger than the link can carry.
    TooLarge,
    /// The peer is unreachable or the link is down.
    Unreachable,
    /// The operating system reported an error.
    Io,
}

impl fmt::Display for LinkError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            LinkError::Truncated => "datagram larger than the receive buffer",
            LinkError::TooLarge => "datagram larger than the link carries",
            LinkError::Unreachable => "peer unreachable",
            LinkError::Io => "link I/O error",
        })
    }
}

impl core::error::Error for LinkError {}

/// A non-blocking datagram link.
pub trait DatagramLink {
    /// Sends one datagram, or `Err(nb::Error::WouldBlock)` if it cannot be queued now.
    fn send(&mut self, datagram: &[u8]) -> nb::Result<(), LinkError>;

    /// Receives one datagram into `buf` and returns its length, or
    /// `Err(nb::Error::WouldBlock)` if none is waiting.
    fn receive(&mut self, buf: &mut [u8]) -> nb::Result<usize, LinkError>;
}
