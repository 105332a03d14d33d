//! The upstream link over a UDP socket (std).

use crate::link::{DatagramLink, LinkError};
use std::io;
use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};

/// A non-blocking UDP socket talking to one peer.
///
/// Datagrams from any other address are discarded and counted in [`UdpLink::foreign`].
#[derive(Debug)]
pub struct UdpLink {
    socket: UdpSocket,
    peer: SocketAddr,
    /// Datagrams received from an address other than the peer.
    pub foreign: u64,
}

impl UdpLink {
    /// Binds `local` and talks to `peer`.
    pub fn bind(local: impl ToSocketAddrs, peer: impl ToSocketAddrs) -> io::Result<Self> {
        let socket = UdpSocket::bind(local)?;
        socket.set_nonblocking(true)?;
        let peer = peer
            .to_socket_addrs()?
            .next()
            .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "no peer address"))?;
        Ok(UdpLink {
            socket,
            peer,
            foreign: 0,
        })
    }

    /// The local address.
    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.socket.local_addr()
    }

    /// The peer's address.
    #[must_use]
    pub fn peer(&self) -> SocketAddr {
        self.peer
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
        self.socket
            .send_to(datagram, self.peer)
            .map(|_| ())
            .map_err(|e| map_io(&e))
    }

    fn receive(&mut self, buf: &mut [u8]) -> nb::Result<usize, LinkError> {
        loop {
            let (n, from) = self.socket.recv_from(buf).map_err(|e| map_io(&e))?;
            if from != self.peer {
                self.foreign += 1;
                continue;
            }
            if n > buf.len() {
                return Err(nb::Error::Other(LinkError::Truncated));
            }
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
    }
}
