//! The upstream link to the policy server: whole datagrams in, whole datagrams out.
//!
//! A UDP socket is one; a serial port with COBS framing (see `link-protocol`) is another.

/// An error on the upstream link.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum LinkError {
    /// A received datagram was larger than the buffer offered; it was discarded.
    #[error("datagram larger than the receive buffer")]
    Truncated,
    /// The datagram is larger than the link can carry.
    #[error("datagram larger than the link carries")]
    TooLarge,
    /// The peer is unreachable or the link is down.
    #[error("peer unreachable")]
    Unreachable,
    /// The operating system reported an error.
    #[error("link I/O error")]
    Io,
}

/// A non-blocking datagram link.
pub trait DatagramLink {
    /// Sends one datagram, or `Err(nb::Error::WouldBlock)` if it cannot be queued now.
    fn send(&mut self, datagram: &[u8]) -> nb::Result<(), LinkError>;

    /// Receives one datagram into `buf` and returns its length, or
    /// `Err(nb::Error::WouldBlock)` if none is waiting.
    fn receive(&mut self, buf: &mut [u8]) -> nb::Result<usize, LinkError>;
}
