//! The daemon's upstream transport: a UDP socket, or a serial port carrying COBS frames.
//!
//! Both are polled without blocking once per period. UDP follows the link's session rule
//! (`docs/protocol.md` section 13): the daemon binds `ADDR:PORT`, sends requests, Status and
//! Telemetry to the source of the datagram that opened the session (unless `--peer` pins the
//! address), and answers a datagram (TimeSyncReply, Reject) at its own source. On serial
//! there is one peer, the other end of the line.

use seam_hal::link::LinkError;
use seam_hal::udp::UdpLink;
use seam_link_protocol::serial::{encode_frame, Feed, FrameDecoder, MAX_ENCODED, MAX_FRAME};
use serde::Serialize;
use serialport::SerialPort;
use std::collections::VecDeque;
use std::io::{Read, Write};
use std::net::SocketAddr;
use std::time::Duration as StdDuration;

/// Which transport `--upstream` names.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum UpstreamSpec {
    /// `udp:ADDR:PORT`.
    Udp(SocketAddr),
    /// `serial:DEV:BAUD`.
    Serial {
        /// The device.
        device: String,
        /// Bit rate.
        baud: u32,
    },
}

impl UpstreamSpec {
    /// Parses `udp:ADDR:PORT` (IPv6 as `udp:[::1]:PORT`) or `serial:DEV:BAUD`.
    ///
    /// # Errors
    /// Anything else.
    pub fn parse(s: &str) -> Result<Self, String> {
        if let Some(addr) = s.strip_prefix("udp:") {
            return addr
                .parse()
                .map(UpstreamSpec::Udp)
                .map_err(|e| format!("--upstream {s:?}: {e} (expected udp:ADDR:PORT)"));
        }
        if let Some(rest) = s.strip_prefix("serial:") {
            let (device, baud) = rest
                .rsplit_once(':')
                .ok_or_else(|| format!("--upstream {s:?}: expected serial:DEV:BAUD"))?;
            let baud: u32 = baud
                .parse()
                .ok()
                .filter(|b| *b > 0)
                .ok_or_else(|| format!("--upstream {s:?}: bad baud rate {baud:?}"))?;
            if device.is_empty() {
                return Err(format!("--upstream {s:?}: empty device"));
            }
            return Ok(UpstreamSpec::Serial {
                device: device.to_string(),
                baud,
            });
        }
        Err(format!(
            "--upstream {s:?}: expected udp:ADDR:PORT or serial:DEV:BAUD"
        ))
    }
}

/// Transport counters.
#[derive(Clone, Copy, Debug, Default, Serialize, PartialEq, Eq)]
pub struct TransportCounters {
    /// Datagrams received.
    pub rx: u64,
    /// Datagrams sent.
    pub tx: u64,
    /// Datagrams not sent: no peer yet, buffer full, or an error.
    pub tx_failed: u64,
    /// Receive errors (I/O; on serial also bad or overlong frames).
    pub rx_errors: u64,
    /// Times the reply address changed.
    pub peer_changes: u64,
}

/// Bytes queued for a serial port at most; a frame beyond is dropped.
const SERIAL_TX_QUEUE: usize = 64 * 1024;
/// Bytes the tty may hold unsent before the daemon stops writing in a period (below a UART's
/// 4 KiB transmit buffer, so a write never blocks for long).
const SERIAL_TTY_BACKLOG: u32 = 2_048;
/// Bytes written per write call on serial.
const SERIAL_WRITE_SLICE: usize = 256;

/// A serial port carrying COBS-framed datagrams.
pub struct SerialLink {
    port: serialport::TTYPort,
    decoder: FrameDecoder<MAX_ENCODED>,
    staging: Vec<u8>,
    pos: usize,
    len: usize,
    tx: VecDeque<u8>,
    frame_buf: Vec<u8>,
}

impl SerialLink {
    /// Opens `device` at `baud`, 8N1, no flow control.
    ///
    /// # Errors
    /// The port cannot be opened.
    pub fn open(device: &str, baud: u32) -> Result<Self, String> {
        let port = serialport::new(device, baud)
            .timeout(StdDuration::ZERO)
            .open_native()
            .map_err(|e| format!("cannot open serial port {device}: {e}"))?;
        Ok(SerialLink {
            port,
            decoder: FrameDecoder::new(),
            staging: vec![0; 4096],
            pos: 0,
            len: 0,
            tx: VecDeque::with_capacity(SERIAL_TX_QUEUE),
            frame_buf: vec![0; MAX_FRAME],
        })
    }

    /// The next complete datagram, copied into `buf`.
    fn receive(&mut self, buf: &mut [u8], errors: &mut u64) -> Result<Option<usize>, LinkError> {
        loop {
            if self.pos >= self.len {
                let waiting = self.port.bytes_to_read().map_err(|_| LinkError::Io)? as usize;
                if waiting == 0 {
                    return Ok(None);
                }
                let want = waiting.min(self.staging.len());
                let want = self.staging.get_mut(..want).unwrap_or_default();
                let n = match self.port.read(want) {
                    Ok(n) => n,
                    Err(e) if e.kind() == std::io::ErrorKind::TimedOut => return Ok(None),
                    Err(_) => return Err(LinkError::Io),
                };
                if n == 0 {
                    return Ok(None);
                }
                self.pos = 0;
                self.len = n;
            }
            let input = self.staging.get(self.pos..self.len).unwrap_or_default();
            match self.decoder.feed(input) {
                Feed::Consumed => self.pos = self.len,
                Feed::Frame {
                    datagram,
                    remaining,
                } => {
                    let used = self.len - remaining.len();
                    let n = datagram.len().min(buf.len());
                    if let (Some(to), Some(from)) = (buf.get_mut(..n), datagram.get(..n)) {
                        to.copy_from_slice(from);
                    }
                    self.pos = used;
                    return Ok(Some(n));
                }
                Feed::Error { remaining, .. } => {
                    *errors += 1;
                    self.pos = self.len - remaining.len();
                }
            }
        }
    }

    /// Waits up to `timeout` for bytes; `true` if some are waiting.
    fn wait(&mut self, timeout: StdDuration) -> Result<bool, LinkError> {
        if self.pos < self.len {
            return Ok(true);
        }
        crate::rt::wait_readable(&self.port, timeout).map_err(|_| LinkError::Io)
    }

    /// Queues one datagram; `false` if the queue is full.
    fn queue(&mut self, datagram: &[u8]) -> bool {
        let Ok(n) = encode_frame(datagram, &mut self.frame_buf) else {
            return false;
        };
        let Some(frame) = self.frame_buf.get(..n) else {
            return false;
        };
        if self.tx.len() + n + 1 > SERIAL_TX_QUEUE {
            return false;
        }
        // A leading delimiter flushes line noise at the receiver.
        self.tx.push_back(0);
        self.tx.extend(frame);
        true
    }

    /// Writes queued bytes while the tty has room.
    fn flush(&mut self) -> Result<(), LinkError> {
        while !self.tx.is_empty() {
            let queued = self.port.bytes_to_write().map_err(|_| LinkError::Io)?;
            if queued >= SERIAL_TTY_BACKLOG {
                return Ok(());
            }
            let (a, _) = self.tx.as_slices();
            let slice = a.get(..SERIAL_WRITE_SLICE).unwrap_or(a);
            match self.port.write(slice) {
                Ok(n) => {
                    self.tx.drain(..n);
                }
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => return Ok(()),
                Err(_) => return Err(LinkError::Io),
            }
        }
        Ok(())
    }
}

/// The transport.
pub enum Transport {
    /// UDP.
    Udp {
        /// The socket.
        link: UdpLink,
        /// `--peer` was given: never change the reply address.
        pinned: bool,
    },
    /// Serial.
    Serial(Box<SerialLink>),
}

/// A transport with its counters.
pub struct Upstream {
    transport: Transport,
    /// Counters.
    pub counters: TransportCounters,
}

impl Upstream {
    /// Opens what `spec` names; `peer` pins the UDP reply address.
    ///
    /// # Errors
    /// The socket cannot be bound or the port opened.
    pub fn open(spec: &UpstreamSpec, peer: Option<SocketAddr>) -> Result<Self, String> {
        let transport = match spec {
            UpstreamSpec::Udp(addr) => {
                let mut link =
                    UdpLink::listen(addr).map_err(|e| format!("cannot bind udp {addr}: {e}"))?;
                if let Some(p) = peer {
                    link.set_peer(p);
                }
                Transport::Udp {
                    link,
                    pinned: peer.is_some(),
                }
            }
            UpstreamSpec::Serial { device, baud } => {
                if peer.is_some() {
                    return Err("--peer applies to udp upstreams only".to_string());
                }
                Transport::Serial(Box::new(SerialLink::open(device, *baud)?))
            }
        };
        Ok(Upstream {
            transport,
            counters: TransportCounters::default(),
        })
    }

    /// Where the transport listens, for the log (`udp 127.0.0.1:9000`, `serial /dev/ttyS1`).
    #[must_use]
    pub fn describe(&self) -> String {
        match &self.transport {
            Transport::Udp { link, .. } => match link.local_addr() {
                Ok(a) => format!("udp {a}"),
                Err(_) => "udp".to_string(),
            },
            Transport::Serial(s) => format!(
                "serial {}",
                s.port.name().unwrap_or_else(|| "?".to_string())
            ),
        }
    }

    /// The bound UDP address.
    #[cfg(test)]
    #[must_use]
    pub fn local_addr(&self) -> Option<SocketAddr> {
        match &self.transport {
            Transport::Udp { link, .. } => link.local_addr().ok(),
            Transport::Serial(_) => None,
        }
    }

    /// The reply address (UDP), once known.
    #[must_use]
    pub fn peer(&self) -> Option<SocketAddr> {
        match &self.transport {
            Transport::Udp { link, .. } => link.peer(),
            Transport::Serial(_) => None,
        }
    }

    /// The next datagram, or `None` when nothing (more) is waiting.
    pub fn receive(&mut self, buf: &mut [u8]) -> Option<usize> {
        let r = match &mut self.transport {
            Transport::Udp { link, .. } => link.try_receive(buf),
            Transport::Serial(s) => s.receive(buf, &mut self.counters.rx_errors),
        };
        match r {
            Ok(Some(n)) => {
                self.counters.rx += 1;
                Some(n)
            }
            Ok(None) => None,
            Err(_) => {
                self.counters.rx_errors += 1;
                None
            }
        }
    }

    /// Waits up to `timeout` for a datagram to be waiting; `true` if one may be.
    pub fn wait(&mut self, timeout: StdDuration) -> bool {
        let r = match &mut self.transport {
            Transport::Udp { link, .. } => {
                crate::rt::wait_readable(&std::os::fd::AsFd::as_fd(link), timeout)
                    .map_err(|_| LinkError::Io)
            }
            Transport::Serial(s) => s.wait(timeout),
        };
        r.unwrap_or_else(|_| {
            self.counters.rx_errors += 1;
            false
        })
    }

    /// The datagram last received came from the peer (it authenticated): on UDP, reply to
    /// its source from now on (unless pinned). Returns the new address when it changed.
    pub fn accept_source(&mut self) -> Option<SocketAddr> {
        if let Transport::Udp {
            link,
            pinned: false,
        } = &mut self.transport
        {
            let src = link.last_source()?;
            if link.peer() != Some(src) {
                link.set_peer(src);
                self.counters.peer_changes += 1;
                return Some(src);
            }
        }
        None
    }

    /// Sends (UDP) or queues (serial) one datagram.
    pub fn send(&mut self, datagram: &[u8]) {
        self.send_by(datagram, UdpLink::try_send);
    }

    /// Sends (UDP: to the source of the last datagram, not the peer) or queues (serial) one
    /// datagram: the answer to a datagram that does not move the peer.
    pub fn send_to_source(&mut self, datagram: &[u8]) {
        self.send_by(datagram, UdpLink::try_send_to_source);
    }

    /// Sends `datagram` with `udp_send` (UDP) or queues it (serial), and counts it.
    fn send_by(
        &mut self,
        datagram: &[u8],
        udp_send: fn(&mut UdpLink, &[u8]) -> Result<bool, LinkError>,
    ) {
        let ok = match &mut self.transport {
            Transport::Udp { link, .. } => matches!(udp_send(link, datagram), Ok(true)),
            Transport::Serial(s) => s.queue(datagram),
        };
        if ok {
            self.counters.tx += 1;
        } else {
            self.counters.tx_failed += 1;
        }
    }

    /// Writes what serial has queued, as far as the line takes it now.
    pub fn flush(&mut self) {
        if let Transport::Serial(s) = &mut self.transport {
            if s.flush().is_err() {
                self.counters.tx_failed += 1;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn upstream_spec_parsing() {
        assert_eq!(
            UpstreamSpec::parse("udp:127.0.0.1:9000"),
            Ok(UpstreamSpec::Udp("127.0.0.1:9000".parse().unwrap()))
        );
        assert_eq!(
            UpstreamSpec::parse("udp:[::1]:9000"),
            Ok(UpstreamSpec::Udp("[::1]:9000".parse().unwrap()))
        );
        assert_eq!(
            UpstreamSpec::parse("serial:/dev/ttyUSB0:921600"),
            Ok(UpstreamSpec::Serial {
                device: "/dev/ttyUSB0".into(),
                baud: 921_600
            })
        );
        for bad in [
            "udp:localhost",
            "udp:1.2.3.4",
            "serial:/dev/ttyS0",
            "serial:/dev/ttyS0:fast",
            "serial::115200",
            "tcp:1.2.3.4:5",
        ] {
            assert!(UpstreamSpec::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn udp_replies_to_the_latest_accepted_source_unless_pinned() {
        let spec = UpstreamSpec::parse("udp:127.0.0.1:0").unwrap();
        let mut up = Upstream::open(&spec, None).unwrap();
        let addr = up.local_addr().unwrap();
        let a = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let b = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        up.send(b"early");
        assert_eq!(up.counters.tx_failed, 1);
        a.send_to(b"one", addr).unwrap();
        let mut buf = [0u8; 64];
        let n = wait_receive(&mut up, &mut buf);
        assert_eq!(&buf[..n], b"one");
        assert_eq!(up.accept_source(), Some(a.local_addr().unwrap()));
        assert_eq!(up.accept_source(), None);
        // A datagram from b that is not accepted does not move the reply address.
        b.send_to(b"two", addr).unwrap();
        wait_receive(&mut up, &mut buf);
        up.send(b"reply");
        let (n, _) = a.recv_from(&mut buf).unwrap();
        assert_eq!(&buf[..n], b"reply");
        // Pinned: accepting never moves it.
        let mut pinned = Upstream::open(&spec, Some(b.local_addr().unwrap())).unwrap();
        a.send_to(b"three", pinned.local_addr().unwrap()).unwrap();
        wait_receive(&mut pinned, &mut buf);
        assert_eq!(pinned.accept_source(), None);
        assert_eq!(pinned.peer(), Some(b.local_addr().unwrap()));
    }

    #[test]
    fn serial_frames_cross_a_pty() {
        use serialport::TTYPort;
        let (mut master, slave) = TTYPort::pair().unwrap();
        let name = slave.name().unwrap();
        let spec = UpstreamSpec::parse(&format!("serial:{name}:115200")).unwrap();
        let mut up = Upstream::open(&spec, None).unwrap();
        // Policy → daemon: noise, then two frames in one write.
        let mut wire = vec![0x05, 0x01, 0x00];
        let mut f = [0u8; MAX_FRAME];
        for d in [&[1u8, 0, 2][..], &[9u8; 300][..]] {
            let n = encode_frame(d, &mut f).unwrap();
            wire.extend_from_slice(&f[..n]);
        }
        assert!(!up.wait(StdDuration::from_millis(5)));
        master.write_all(&wire).unwrap();
        assert!(up.wait(StdDuration::from_secs(2)));
        let mut buf = [0u8; 2048];
        let n = wait_receive(&mut up, &mut buf);
        assert_eq!(&buf[..n], &[1, 0, 2]);
        let n = wait_receive(&mut up, &mut buf);
        assert_eq!(&buf[..n], &[9u8; 300][..]);
        assert_eq!(up.counters.rx_errors, 1);
        // Daemon → policy.
        up.send(&[7, 0, 7]);
        up.flush();
        master.set_timeout(StdDuration::from_secs(2)).unwrap();
        let mut dec: FrameDecoder<MAX_ENCODED> = FrameDecoder::new();
        let mut byte = [0u8; 1];
        loop {
            master.read_exact(&mut byte).unwrap();
            if let Feed::Frame { datagram, .. } = dec.feed(&byte) {
                assert_eq!(datagram, &[7, 0, 7]);
                break;
            }
        }
    }

    fn wait_receive(up: &mut Upstream, buf: &mut [u8]) -> usize {
        for _ in 0..2_000 {
            if let Some(n) = up.receive(buf) {
                return n;
            }
            std::thread::sleep(StdDuration::from_millis(1));
        }
        panic!("nothing received");
    }
}
