//! The upstream link over a UDP socket (std).
//!
//! Two ways to use it:
//! - [`UdpLink::bind`]: a fixed peer. Datagrams from any other address are discarded and
//!   counted in [`UdpLink::foreign`].
//! - [`UdpLink::listen`]: the side that waits to be contacted (the controller's daemon).
//!   Every datagram is received, whoever sent it, and its source is kept in
//!   [`UdpLink::last_source`]; the owner decides, once the datagram is authenticated,
//!   whether that source becomes the peer ([`UdpLink::set_peer`]). Until a peer is set,
//!   [`DatagramLink::send`] fails with [`LinkError::Unreachable`].
//!
//! The kernel cuts a datagram longer than the receive buffer to the buffer's length and
//! does not say so: offer a buffer longer than the longest datagram the protocol allows, and
//! a datagram that fills it is known to be oversized.

use crate::link::{DatagramLink, LinkError};
use std::io;
use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};

/// A non-blocking UDP socket talking to one peer.
#[derive(Debug)]
pub struct UdpLink {
    socket: UdpSocket,
    peer: Option<SocketAddr>,
    /// Receive only from the peer (made by [`UdpLink::bind`]).
    filter: bool,
    last_source: Option<SocketAddr>,
    /// Datagrams received from an address other than the peer (fixed-peer links only).
    pub foreign: u64,
}

impl UdpLink {
    /// Binds `local` and talks to `peer`; datagrams from elsewhere are discarded.
    ///
    /// # Errors
    /// The address cannot be bound, or `peer` does not resolve.
    pub fn bind(local: impl ToSocketAddrs, peer: impl ToSocketAddrs) -> io::Result<Self> {
        let mut link = Self::listen(local)?;
        let peer = peer
            .to_socket_addrs()?
            .next()
            .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "no peer address"))?;
        link.peer = Some(peer);
        link.filter = true;
        Ok(link)
    }

    /// Binds `local` with no peer yet; every datagram is received and its source recorded.
    ///
    /// # Errors
    /// The address cannot be bound.
    pub fn listen(local: impl ToSocketAddrs) -> io::Result<Self> {
        let socket = UdpSocket::bind(local)?;
        socket.set_nonblocking(true)?;
        Ok(UdpLink {
            socket,
            peer: None,
            filter: false,
            last_source: None,
            foreign: 0,
        })
    }

    /// The local address.
    ///
    /// # Errors
    /// As [`UdpSocket::local_addr`].
    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.socket.local_addr()
    }

    /// The peer's address, once known.
    #[must_use]
    pub fn peer(&self) -> Option<SocketAddr> {
        self.peer
    }

    /// Sends to `peer` from now on (on a fixed-peer link, also receives only from it).
    pub fn set_peer(&mut self, peer: SocketAddr) {
        self.peer = Some(peer);
    }

    /// The source of the last datagram [`DatagramLink::receive`] returned.
    #[must_use]
    pub fn last_source(&self) -> Option<SocketAddr> {
        self.last_source
    }

    /// Sends `datagram` to the source of the last datagram received, leaving the peer as
    /// it is (the answer to a datagram that must not move the peer). `Ok(false)` if the
    /// socket is busy or nothing was received yet.
    ///
    /// # Errors
    /// As `send`.
    pub fn try_send_to_source(&mut self, datagram: &[u8]) -> Result<bool, LinkError> {
        let Some(to) = self.last_source else {
            return Ok(false);
        };
        match self.socket.send_to(datagram, to) {
            Ok(_) => Ok(true),
            Err(e) => match map_io(&e) {
                nb::Error::WouldBlock => Ok(false),
                nb::Error::Other(e) => Err(e),
            },
        }
    }

    /// [`DatagramLink::receive`] as a plain `Result`: `Ok(None)` when nothing is waiting.
    ///
    /// # Errors
    /// As `receive`.
    pub fn try_receive(&mut self, buf: &mut [u8]) -> Result<Option<usize>, LinkError> {
        match self.receive(buf) {
            Ok(n) => Ok(Some(n)),
            Err(nb::Error::WouldBlock) => Ok(None),
            Err(nb::Error::Other(e)) => Err(e),
        }
    }

    /// [`DatagramLink::send`] as a plain `Result`: `Ok(false)` when the socket's buffer is
    /// full and the datagram was not sent.
    ///
    /// # Errors
    /// As `send`.
    pub fn try_send(&mut self, datagram: &[u8]) -> Result<bool, LinkError> {
        match self.send(datagram) {
            Ok(()) => Ok(true),
            Err(nb::Error::WouldBlock) => Ok(false),
            Err(nb::Error::Other(e)) => Err(e),
        }
    }
}

/// The socket's descriptor, to wait on it (`poll`) alongside other events.
#[cfg(unix)]
impl std::os::fd::AsFd for UdpLink {
    fn as_fd(&self) -> std::os::fd::BorrowedFd<'_> {
        self.socket.as_fd()
    }
}

fn map_io(e: &io::Error) -> nb::Error<LinkError> {
    match e.kind() {
        io::ErrorKind::WouldBlock => nb::Error::WouldBlock,
        io::ErrorKind::ConnectionRefused | io::ErrorKind::HostUnreachable => {
            nb::Error::Other(LinkError::Unreachable)
        }
        _ => nb::Error::Other(LinkError::Io),
    }
}

impl DatagramLink for UdpLink {
    fn send(&mut self, datagram: &[u8]) -> nb::Result<(), LinkError> {
        if datagram.len() > 65_507 {
            return Err(nb::Error::Other(LinkError::TooLarge));
        }
        let peer = self.peer.ok_or(nb::Error::Other(LinkError::Unreachable))?;
        self.socket
            .send_to(datagram, peer)
            .map(|_| ())
            .map_err(|e| map_io(&e))
    }

    fn receive(&mut self, buf: &mut [u8]) -> nb::Result<usize, LinkError> {
        loop {
            let (n, from) = match self.socket.recv_from(buf) {
                Ok(r) => r,
                // An ICMP port-unreachable for an earlier send surfaces here on Linux: it
                // says nothing about the datagrams waiting, so read on.
                Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => continue,
                Err(e) => return Err(map_io(&e)),
            };
            if self.filter && Some(from) != self.peer {
                self.foreign += 1;
                continue;
            }
            self.last_source = Some(from);
            return Ok(n);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loopback_exchange_and_foreign_sender() {
        let a_sock = UdpSocket::bind("127.0.0.1:0").unwrap();
        let a_addr = a_sock.local_addr().unwrap();
        drop(a_sock);
        let mut b = UdpLink::bind("127.0.0.1:0", a_addr).unwrap();
        let mut a = UdpLink::bind(a_addr, b.local_addr().unwrap()).unwrap();
        let stranger = UdpSocket::bind("127.0.0.1:0").unwrap();
        stranger.send_to(b"who", a_addr).unwrap();
        b.send(b"hello").unwrap();
        let mut buf = [0u8; 64];
        let n = nb::block!(a.receive(&mut buf)).unwrap();
        assert_eq!(&buf[..n], b"hello");
        assert_eq!(a.foreign, 1);
        assert_eq!(a.receive(&mut buf), Err(nb::Error::WouldBlock));
        assert_eq!(a.try_receive(&mut buf), Ok(None));
        assert_eq!(b.try_send(b"again"), Ok(true));
        let n = nb::block!(a.receive(&mut buf)).unwrap();
        assert_eq!(&buf[..n], b"again");
    }

    #[test]
    fn listening_link_learns_its_peer() {
        let mut server = UdpLink::listen("127.0.0.1:0").unwrap();
        let server_addr = server.local_addr().unwrap();
        assert_eq!(server.peer(), None);
        assert_eq!(
            server.send(b"nobody"),
            Err(nb::Error::Other(LinkError::Unreachable))
        );
        let one = UdpSocket::bind("127.0.0.1:0").unwrap();
        let two = UdpSocket::bind("127.0.0.1:0").unwrap();
        one.send_to(b"first", server_addr).unwrap();
        let mut buf = [0u8; 64];
        let n = nb::block!(server.receive(&mut buf)).unwrap();
        assert_eq!(&buf[..n], b"first");
        assert_eq!(server.last_source(), Some(one.local_addr().unwrap()));
        two.send_to(b"second", server_addr).unwrap();
        let n = nb::block!(server.receive(&mut buf)).unwrap();
        assert_eq!(&buf[..n], b"second");
        assert_eq!(server.last_source(), Some(two.local_addr().unwrap()));
        assert_eq!(server.foreign, 0);
        server.set_peer(two.local_addr().unwrap());
        server.send(b"reply").unwrap();
        let (n, from) = two.recv_from(&mut buf).unwrap();
        assert_eq!((&buf[..n], from), (&b"reply"[..], server_addr));
    }
}
