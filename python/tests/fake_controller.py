"""A minimal controller peer in Python for testing the client without the daemon: it
answers time sync with a clock offset, sends requests, Status and Rejects on demand, and
records the chunks it receives."""

from __future__ import annotations

import socket
import threading
import time
from typing import Optional

import numpy as np

from seam_client import (
    Chunk,
    Hello,
    InferenceRequest,
    LinkConfig,
    LinkError,
    Method,
    Receiver,
    Reject,
    Sender,
    Status,
    TimeSyncReply,
    TimeSyncRequest,
    monotonic_us,
)

OFFSET_US = 5_000_000
"""The fake controller's clock runs this far ahead of the local monotonic clock."""


class FakeController:
    """Runs a receive loop on a thread; ``send(message)`` goes to the latest peer."""

    def __init__(self, key: bytes, dof: int = 20, h: int = 24) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.addr = self.sock.getsockname()
        self.receiver = Receiver(key, LinkConfig(dof, h))
        self.sender = Sender(key, 0, 1 << 32)
        self.dof, self.h = dof, h
        self.peer: Optional[tuple[str, int]] = None
        self.hellos: list[Hello] = []
        self.chunks: list[tuple[Chunk, int]] = []
        self.drops: list[LinkError] = []
        self.rejects = []
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def now(self) -> int:
        """Controller clock, µs."""
        return monotonic_us() + OFFSET_US

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(2048)
            except socket.timeout:
                continue
            except OSError:
                return
            t2 = self.now()
            try:
                got = self.receiver.receive(t2, data)
            except LinkError as e:
                with self.lock:
                    self.drops.append(e)
                    if e.authenticated:
                        self.peer = addr
                        self.send(Reject(e.reason, e.counter, e.request_id))
                continue
            self.peer = addr
            if got is None:
                continue
            m = got.message
            with self.lock:
                if isinstance(m, TimeSyncRequest):
                    self.send(TimeSyncReply(m.t1_us, t2, self.now()))
                elif isinstance(m, Hello):
                    self.hellos.append(m)
                    self.send(Hello(m.protocol_version, self.dof, self.h, 4, 100_000, 4_000))
                elif isinstance(m, Chunk):
                    self.chunks.append((m, got.header.counter))
                else:
                    self.rejects.append(m)

    def send(self, message) -> list[bytes]:
        """Sends ``message`` to the peer; returns the datagrams."""
        assert self.peer is not None, "no peer yet"
        datagrams = self.sender.encode(message)
        for d in datagrams:
            self.sock.sendto(d, self.peer)
        return datagrams

    def send_raw(self, datagram: bytes) -> None:
        """Sends bytes as they are."""
        assert self.peer is not None
        self.sock.sendto(datagram, self.peer)

    def request(self, request_id: int, plan_frames: int = 3) -> InferenceRequest:
        """Sends a request whose state is ``request_id / 100`` on every DoF."""
        state = np.full(self.dof, request_id / 100, np.float32)
        plan = np.tile(state, plan_frames)
        weights = np.clip(np.linspace(1, 0, self.h), 0, 1).astype(np.float32)
        m = InferenceRequest(request_id, self.now() - 1000, 8, 4, self.h, Method.AsyncBlend, state, plan, weights)
        self.send(m)
        return m

    def status(self, executed: int) -> None:
        """Sends a Status."""
        from seam_client import RunState, StatusCounters

        self.send(Status(RunState.Running, self.now(), StatusCounters(executed + 1, executed, executed, datagrams_accepted=7)))

    def wait_for(self, predicate, timeout: float = 2.0) -> bool:
        """Waits until ``predicate()`` holds."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if predicate():
                    return True
            time.sleep(0.002)
        return False

    def close(self) -> None:
        """Stops the thread and closes the socket."""
        self._stop.set()
        self._thread.join(1.0)
        self.sock.close()
