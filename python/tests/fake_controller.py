"""A minimal controller peer in Python for testing the client without the daemon.

:class:`ControllerPeer` is the controller's end of the link, transport-agnostic: it plays
the responder of the handshake (docs/protocol.md, section 13: a session offered per new
policy nonce, ``CANDIDATES`` offers at most, one new offer per ``OFFER_INTERVAL``, a
refusal answered with a Hello whose nonce is all zero, the session opened by the first
datagram under an offered key), answers time sync with a clock offset, and records what it
receives. :class:`FakeController` runs one over loopback UDP on a thread, sends requests,
Status, Telemetry (every 100 ms in the session, as the daemon does) and Rejects on demand,
and can restart (forget every session and offer, as a new run of the daemon would).
"""

from __future__ import annotations

import os
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Generic, Optional, TypeVar

import numpy as np

from seam_client import (
    Chunk,
    Hello,
    InferenceRequest,
    LinkConfig,
    LinkError,
    Message,
    Method,
    Receiver,
    Reject,
    RejectReason,
    RunState,
    Sender,
    Status,
    StatusCounters,
    Telemetry,
    TimeSyncReply,
    TimeSyncRequest,
    encode_datagrams,
    monotonic_us,
)
from seam_client.constants import CANDIDATES, NO_SESSION, OFFER_INTERVAL_US, VERSION, Kind
from seam_client.session import Role, SessionKeys, fresh_nonce, hello_key, session_key

OFFSET_US = 5_000_000
"""The fake controller's clock runs this far ahead of the local monotonic clock."""

A = TypeVar("A")


@dataclass
class Responder:
    """The controller's half of the handshake (``session::Responder`` of the link crate)."""

    link_key: bytes
    nonce_source: Callable[[int], bytes] = os.urandom
    offers: list[Optional[tuple[bytes, bytes]]] = field(default_factory=lambda: [None] * CANDIDATES)
    next_slot: int = 0
    last_offer_us: Optional[int] = None
    open: Optional[tuple[bytes, bytes]] = None
    """(Np, Nc) of the open session."""

    def answer(self, now_us: int, policy_nonce: bytes) -> tuple[str, Optional[int], Optional[bytes]]:
        """(``"open"`` | ``"repeat"`` | ``"new"`` | ``"suppressed"``, the new offer's slot,
        the controller nonce to answer with)."""
        if self.open is not None and self.open[0] == policy_nonce:
            return "open", None, self.open[1]
        for offer in self.offers:
            if offer is not None and offer[0] == policy_nonce:
                return "repeat", None, offer[1]
        if self.last_offer_us is not None and now_us - self.last_offer_us < OFFER_INTERVAL_US:
            return "suppressed", None, None
        nc = fresh_nonce(self.nonce_source)
        slot = self.next_slot
        self.next_slot = (slot + 1) % CANDIDATES
        self.offers[slot] = (policy_nonce, nc)
        self.last_offer_us = now_us
        return "new", slot, nc

    def take_up(self, slot: int) -> SessionKeys:
        """The offer in ``slot`` was taken up: it is the session, the others are withdrawn."""
        offer = self.offers[slot]
        assert offer is not None, f"no offer in slot {slot}"
        self.offers = [None] * CANDIDATES
        self.open = offer
        return SessionKeys.derive(self.link_key, Role.CONTROLLER, *offer)


class ControllerPeer(Generic[A]):
    """The controller's end of one link. :meth:`handle` takes a datagram and its source
    address and returns what to send where (a Hello's answer and a time-sync reply go to
    the source, everything else to the peer: the source of the datagram that opened the
    session)."""

    def __init__(
        self,
        key: bytes,
        dof: int = 20,
        h: int = 24,
        s: int = 4,
        frame_period_us: int = 100_000,
        servo_period_us: int = 4_000,
        *,
        clock: Callable[[], int] = lambda: monotonic_us() + OFFSET_US,
        nonce_source: Callable[[int], bytes] = os.urandom,
        answer_hellos: bool = True,
        refuse_all: bool = False,
    ) -> None:
        self.key = key
        self.hello = Hello(VERSION, dof, h, s, frame_period_us, servo_period_us)
        self.dof, self.h = dof, h
        self.now = clock
        self.nonce_source = nonce_source
        self.answer_hellos = answer_hellos
        """False: Hellos are received and recorded, never answered (a mute controller)."""
        self.refuse_all = refuse_all
        """True: every Hello is refused (answered with a zero nonce) whatever its shape."""
        self.hello_tx = hello_key(key, Role.CONTROLLER)
        self.hellos: list[Hello] = []
        """Every policy Hello that passed the link."""
        self.hello_answers: list[bytes] = []
        """Every Hello this controller sent."""
        self.refused: dict[RejectReason, int] = {}
        """Policy Hellos refused, by reason (section 13, step 2)."""
        self.suppressed = 0
        """Policy Hellos not answered: a new offer too soon after the last."""
        self.first_in_session: list[tuple[Message, int]] = []
        """The first message of every session opened, with its counter."""
        self.chunks: list[tuple[Chunk, int]] = []
        self.received: list[Message] = []
        """Every other message received in a session."""
        self.drops: list[LinkError] = []
        self.raw: list[tuple[int, bytes]] = []
        """Every datagram received (its kind byte, -1 if it has none; its bytes)."""
        self.restart()

    def restart(self) -> None:
        """A new run: no session, no offer, empty replay windows (what was received so far
        stays recorded)."""
        self.responder = Responder(self.key, self.nonce_source)
        self.receiver = Receiver(hello_key(self.key, Role.POLICY), LinkConfig(self.dof, self.h))
        self.sender: Optional[Sender] = None
        self.peer: Optional[A] = None
        self.sessions = 0
        """Sessions opened in this run."""

    # ------------------------------------------------------------ receiving

    def handle(self, data: bytes, source: A) -> list[tuple[A, bytes]]:
        """Handles one datagram from ``source``; returns the datagrams to send, with where."""
        out: list[tuple[A, bytes]] = []
        now = self.now()
        self.raw.append((data[2] if len(data) > 2 else -1, bytes(data)))
        try:
            got = self.receiver.receive(now, data)
        except LinkError as e:
            self._opened(source)
            self.drops.append(e)
            if e.authenticated and self.sender is not None:
                out += [(source, d) for d in self.sender.encode(Reject(e.reason, e.counter, e.request_id))]
            return out
        first = self._opened(source)
        if got is None:
            return out
        m = got.message
        if first:
            self.first_in_session.append((m, got.header.counter))
        if isinstance(m, Hello):
            return self._on_hello(now, m, source)
        if isinstance(m, TimeSyncRequest):
            assert self.sender is not None
            out += [(source, d) for d in self.sender.encode(TimeSyncReply(m.t1_us, now, self.now()))]
        elif isinstance(m, Chunk):
            self.chunks.append((m, got.header.counter))
        else:
            self.received.append(m)
        return out

    def _opened(self, source: A) -> bool:
        """Takes up the offer the last datagram opened, if it opened one."""
        slot = self.receiver.opened
        if slot is None:
            return False
        keys = self.responder.take_up(slot)
        self.sender = Sender(keys.tx, 0, 1)
        self.peer = source
        self.sessions += 1
        return True

    def _on_hello(self, now: int, theirs: Hello, source: A) -> list[tuple[A, bytes]]:
        self.hellos.append(theirs)
        if not self.answer_hellos:
            return []
        reason: Optional[RejectReason] = None
        if theirs.protocol_version != VERSION:
            reason = RejectReason.BadVersion
        elif theirs.shape()[1:] != self.hello.shape()[1:] or theirs.nonce == NO_SESSION or self.refuse_all:
            reason = RejectReason.WrongShape
        if reason is not None:
            self.refused[reason] = self.refused.get(reason, 0) + 1
            return [(source, self.hello_datagram(NO_SESSION, theirs.nonce))]
        return self.answer(now, theirs.nonce, source)

    def answer(self, now: int, policy_nonce: bytes, source: A) -> list[tuple[A, bytes]]:
        """The answer to a policy Hello of this shape with ``policy_nonce``."""
        what, slot, nc = self.responder.answer(now, policy_nonce)
        if what == "suppressed":
            self.suppressed += 1
            return []
        assert nc is not None
        if what == "new":
            assert slot is not None
            self.receiver.offer(slot, session_key(self.key, Role.POLICY, policy_nonce, nc))
        return [(source, self.hello_datagram(nc, policy_nonce))]

    def hello_datagram(self, nonce: bytes, echo: bytes, hello: Optional[Hello] = None) -> bytes:
        """This controller's Hello (or ``hello``'s fields) with ``nonce`` and ``echo``,
        counter 0, under the hello key c2p."""
        base = hello if hello is not None else self.hello
        d = encode_datagrams(self.hello_tx, Hello(*base.shape(), nonce, echo), 0, 0)[0]
        self.hello_answers.append(d)
        return d

    # --------------------------------------------------------------- sending

    def encode(self, message: Message) -> list[bytes]:
        """``message``'s datagrams in the session."""
        assert self.sender is not None, "no session open"
        return self.sender.encode(message)


class FakeController:
    """A :class:`ControllerPeer` on a loopback UDP socket, run on a thread."""

    def __init__(self, key: bytes, *, telemetry_period_s: Optional[float] = 0.1, **kw) -> None:
        """``key`` and ``kw`` (the robot's shape, how Hellos are answered) as
        :class:`ControllerPeer` takes them."""
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.02)
        self.addr = self.sock.getsockname()
        self.peer_state: ControllerPeer[tuple[str, int]] = ControllerPeer(key, **kw)
        self.dof, self.h = self.peer_state.dof, self.peer_state.h
        self.telemetry_period_s = telemetry_period_s
        self.silent = False
        """True: nothing is received or sent (a controller gone)."""
        self.last_source: Optional[tuple[str, int]] = None
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    # The recorded traffic, under the lock's protection when read via wait_for.
    @property
    def hellos(self) -> list[Hello]:
        return self.peer_state.hellos

    @property
    def chunks(self) -> list[tuple[Chunk, int]]:
        return self.peer_state.chunks

    @property
    def received(self) -> list[Message]:
        return self.peer_state.received

    @property
    def sessions(self) -> int:
        return self.peer_state.sessions

    def now(self) -> int:
        """Controller clock, µs."""
        return self.peer_state.now()

    def _run(self) -> None:
        next_telemetry = time.monotonic()
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(2048)
            except socket.timeout:
                data, addr = None, None
            except OSError:
                return
            with self.lock:
                if data is not None and not self.silent:
                    self.last_source = addr
                    for to, d in self.peer_state.handle(data, addr):
                        self.sock.sendto(d, to)
                period = self.telemetry_period_s
                if period is not None and time.monotonic() >= next_telemetry:
                    next_telemetry = time.monotonic() + period
                    if self.peer_state.sender is not None and not self.silent:
                        self._send(Telemetry(self.now(), 8, 7.5, 11.0, 0.001, 0))

    def _send(self, message: Message) -> list[bytes]:
        assert self.peer_state.peer is not None, "no peer yet"
        datagrams = self.peer_state.encode(message)
        for d in datagrams:
            self.sock.sendto(d, self.peer_state.peer)
        return datagrams

    def send(self, message: Message) -> list[bytes]:
        """Sends ``message`` in the session to the peer; returns the datagrams."""
        with self.lock:
            return self._send(message)

    def send_raw(self, datagram: bytes, to: Optional[tuple[str, int]] = None) -> None:
        """Sends bytes as they are, to the peer (or the last source, or ``to``)."""
        dest = to or self.peer_state.peer or self.last_source
        assert dest is not None, "nowhere to send"
        self.sock.sendto(datagram, dest)

    def restart(self) -> None:
        """Forgets every session and offer, as a new run of the daemon would."""
        with self.lock:
            self.peer_state.restart()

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
        self.send(Status(RunState.Running, self.now(), StatusCounters(executed + 1, executed, executed, datagrams_accepted=7)))

    def wait_for(self, predicate: Callable[[], bool], timeout: float = 2.0) -> bool:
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


def kinds(raw: list[tuple[int, bytes]]) -> list[Optional[Kind]]:
    """The kinds of recorded datagrams (``None`` for an unknown kind byte)."""
    return [Kind(k) if k in Kind._value2member_map_ else None for k, _ in raw]
