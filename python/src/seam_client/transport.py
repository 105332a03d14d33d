"""Datagram transports: UDP, or any byte stream framed with COBS (serial lines, pipes,
socket pairs) without a serial-port dependency."""

from __future__ import annotations

import os
import select
import socket
import time
from typing import Callable, Optional, Protocol

from .cobs import FrameDecoder, FrameError, encode_frame
from .constants import MAX_DATAGRAM


def monotonic_us() -> int:
    """The local clock: ``time.monotonic_ns()`` in µs."""
    return time.monotonic_ns() // 1000


class Transport(Protocol):
    """Sends and receives whole datagrams."""

    def send(self, datagram: bytes) -> None:
        """Sends one datagram."""

    def recv(self, timeout: float) -> Optional[bytes]:
        """One datagram, waiting at most ``timeout`` seconds (0: do not wait); ``None`` if
        none arrived."""

    def close(self) -> None:
        """Releases the transport."""


class UdpTransport:
    """One UDP socket talking to ``peer``; datagrams from other addresses are ignored."""

    def __init__(
        self,
        peer: tuple[str, int],
        bind: tuple[str, int] = ("0.0.0.0", 0),
        recv_buffer: int = 1 << 20,
    ) -> None:
        family = socket.AF_INET6 if ":" in peer[0] else socket.AF_INET
        if family == socket.AF_INET6 and bind[0] == "0.0.0.0":
            bind = ("::", bind[1])
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, recv_buffer)
        self.sock.bind(bind)
        self.peer = (socket.gethostbyname(peer[0]) if family == socket.AF_INET else peer[0], peer[1])
        self.foreign = 0
        """Datagrams received from an address other than the peer (ignored)."""

    @property
    def local_addr(self) -> tuple[str, int]:
        """The bound address."""
        host, port = self.sock.getsockname()[:2]
        return str(host), int(port)

    def send(self, datagram: bytes) -> None:
        """Sends one datagram to the peer."""
        self.sock.sendto(datagram, self.peer)

    def recv(self, timeout: float) -> Optional[bytes]:
        """One datagram from the peer within ``timeout`` seconds, else ``None``."""
        deadline = time.monotonic() + max(0.0, timeout)
        while True:
            remaining = max(0.0, deadline - time.monotonic())
            ready, _, _ = select.select([self.sock], [], [], remaining)
            if not ready:
                return None
            data, addr = self.sock.recvfrom(MAX_DATAGRAM + 1024)
            if addr[:2] == self.peer:
                return data
            self.foreign += 1

    def close(self) -> None:
        """Closes the socket."""
        self.sock.close()


class StreamTransport:
    """COBS-framed datagrams over a byte stream.

    ``read(max_bytes, timeout)`` returns the bytes available within ``timeout`` seconds
    (``b""`` if none, ``EOFError`` at the end of the stream); ``write(data)`` writes all of ``data``. :meth:`from_fd` builds one on
    a file descriptor (a tty opened with ``os.open``, a pipe, a socket pair). Frames that
    do not decode are counted in :attr:`decoder` ``.errors`` and skipped.
    """

    def __init__(
        self,
        read: Callable[[int, float], bytes],
        write: Callable[[bytes], None],
        close: Callable[[], None] = lambda: None,
    ) -> None:
        self._read = read
        self._write = write
        self._close = close
        self.decoder = FrameDecoder()
        self._ready: list[bytes] = []

    @classmethod
    def from_fd(cls, read_fd: int, write_fd: Optional[int] = None) -> "StreamTransport":
        """A transport on raw file descriptors (``write_fd`` defaults to ``read_fd``)."""
        wfd = read_fd if write_fd is None else write_fd

        def read(n: int, timeout: float) -> bytes:
            ready, _, _ = select.select([read_fd], [], [], max(0.0, timeout))
            if not ready:
                return b""
            data = os.read(read_fd, n)
            if not data:
                raise EOFError("stream closed")
            return data

        def write(data: bytes) -> None:
            view = memoryview(data)
            while view:
                view = view[os.write(wfd, view):]

        return cls(read, write)

    def send(self, datagram: bytes) -> None:
        """Writes a delimiter (flushing line noise), then the frame."""
        self._write(b"\x00" + encode_frame(datagram))

    def recv(self, timeout: float) -> Optional[bytes]:
        """The next decoded datagram within ``timeout`` seconds, else ``None``."""
        deadline = time.monotonic() + max(0.0, timeout)
        while not self._ready:
            remaining = deadline - time.monotonic()
            data = self._read(4096, max(0.0, remaining))
            if not data:
                if remaining <= 0:
                    return None
                continue
            for item in self.decoder.feed(data):
                if not isinstance(item, FrameError):
                    self._ready.append(item)
        return self._ready.pop(0)

    def close(self) -> None:
        """Releases the stream."""
        self._close()
