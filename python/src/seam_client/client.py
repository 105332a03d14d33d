"""The policy-side peer of the seam controller: the handshake, clock sync, requests in,
chunks out (docs/protocol.md, section 13).

Single-threaded and poll-driven: every call that waits (:meth:`Client.poll`,
:meth:`Client.recv_request`, :meth:`Client.sync_clock`, :meth:`Client.status`) reads the
transport and handles whatever arrived (requests are queued, time-sync replies fitted,
Status/Telemetry kept, Rejects recorded), and does what is due: the Hello, repeated every
second until a session is open, and the session timeout (3 s without a valid datagram in
the session closes it and starts a new handshake under a new nonce: that is how the client
finds a controller that restarted). Each datagram is stamped with the local clock the
moment it is read.
"""

from __future__ import annotations

import os
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Deque, Optional, Sequence

import numpy as np

from .codec import Receiver, Sender, encode_datagrams
from .constants import (
    HELLO_PERIOD_US,
    MAX_DOF,
    MAX_H,
    NO_SESSION,
    POLICY_SENDER_ID,
    SESSION_TIMEOUT_US,
    VERSION,
)
from .errors import HelloRefused, LinkError, NoSession
from .mac import KeySource, load_key
from .messages import (
    Chunk,
    Hello,
    InferenceRequest,
    Message,
    Reject,
    RejectReason,
    _RequestFields,
    Status,
    Telemetry,
    TimeSyncReply,
    TimeSyncRequest,
)
from .postcard import F32
from .session import Initiator, Role, SessionKeys, fresh_nonce, hello_key
from .timesync import ClockSync, Sample, SyncError
from .transport import Transport, UdpTransport, monotonic_us
from .validate import LinkConfig

REJECT_INTERVAL_US = 100_000
"""At most one Reject per reason per this interval is sent back to the controller."""


@dataclass(frozen=True)
class RobotShape:
    """What the Hello announces and received messages are checked against. The defaults
    are the default robot (20 DoF, H 24, s 4, Δ 100 ms, δ 4 ms)."""

    dof: int = 20
    h: int = 24
    s: int = 4
    frame_period_us: int = 100_000
    servo_period_us: int = 4_000

    def hello(self, nonce: bytes = NO_SESSION, echo: bytes = NO_SESSION) -> Hello:
        """The Hello announcing this shape (with ``nonce`` and ``echo``, zero by default)."""
        return Hello(VERSION, self.dof, self.h, self.s, self.frame_period_us, self.servo_period_us, nonce, echo)


@dataclass
class Request(_RequestFields):
    """An inference request, ready for a policy."""

    plan: np.ndarray
    """(p × DoF) committed plan over the new chunk's first p frames (p may be 0)."""
    weights: np.ndarray
    """(H,) weight per frame of the new chunk, or (0,) with an empty plan."""
    received_local_us: int
    """Local clock when the request's last datagram was read."""
    received_controller_us: Optional[int]
    """The same instant in controller time, if the clock is synced."""

    @classmethod
    def from_message(
        cls, m: InferenceRequest, local_us: int, controller_us: Optional[int]
    ) -> "Request":
        """Wraps a validated :class:`InferenceRequest`."""
        return cls(
            m.request_id,
            m.t_obs_us,
            m.d_est,
            m.s,
            m.h,
            m.method,
            m.state.copy(),
            m.plan_2d().copy(),
            m.weights.copy(),
            local_us,
            controller_us,
        )

    @property
    def age_us(self) -> Optional[int]:
        """Controller time from the observation to the request's arrival here."""
        if self.received_controller_us is None:
            return None
        return self.received_controller_us - self.t_obs_us

    def hold_chunk(self) -> np.ndarray:
        """An (H × DoF) chunk that holds the current state."""
        return np.tile(self.state, (self.h, 1))


@dataclass(frozen=True)
class RejectNotice:
    """A Reject received from the controller."""

    reason: RejectReason
    counter: int
    """Counter of the datagram the controller refused."""
    request_id: int
    local_us: int
    """When it arrived (local clock)."""
    ours: Optional[int]
    """Request id of the chunk this client sent with that counter, if any."""


@dataclass
class ClientStats:
    """What this client sent and received."""

    datagrams_sent: int = 0
    hellos_sent: int = 0
    handshakes: int = 0
    """Handshake attempts started (each under a new nonce)."""
    sessions: int = 0
    """Sessions opened (a controller Hello answered this client's nonce)."""
    sessions_lost: int = 0
    """Sessions closed because nothing valid arrived in them for the session timeout."""
    chunks_sent: int = 0
    sync_requests_sent: int = 0
    sync_replies: int = 0
    sync_unmatched: int = 0
    """Replies whose t1 matched no outstanding request, or with inconsistent timestamps."""
    requests_received: int = 0
    requests_superseded: int = 0
    """Requests discarded because a newer one was queued (``latest=True``)."""
    requests_orphaned: int = 0
    """Requests still queued when their session closed (never returned: no chunk can
    answer them in another session)."""
    hellos_received: int = 0
    """Controller Hellos that passed the link's checks."""
    hellos_unsolicited: int = 0
    """Of which answered another handshake (an old nonce): ignored."""
    hellos_refused: int = 0
    """Of which refused this client's Hello (no session offered, or another robot)."""
    statuses_received: int = 0
    telemetry_received: int = 0
    rejects_received: dict[RejectReason, int] = field(default_factory=dict)
    rejects_sent: int = 0
    rejects_suppressed: int = 0
    """Rejects not sent because of the rate limit."""


class Client:
    """A policy server's link to one seam controller.

    ``addr`` is the daemon's ``--upstream`` address; ``key`` the 32-byte link key or the
    path of a key file (64 hex digits). No datagram is authenticated with the key itself:
    Hellos use the hello keys derived from it, everything else the keys of the session
    that :meth:`connect` opens (section 4). ``limits`` = (lower, upper, margin) makes
    received requests' positions be checked as well. ``nonce_source`` draws the handshake
    nonces (``os.urandom``; an all-zero draw is drawn again).
    """

    def __init__(
        self,
        addr: tuple[str, int],
        key: KeySource,
        sender_id: int = POLICY_SENDER_ID,
        *,
        shape: RobotShape = RobotShape(),
        limits: Optional[tuple[Sequence[float], Sequence[float], float]] = None,
        transport: Optional[Transport] = None,
        bind: tuple[str, int] = ("0.0.0.0", 0),
        clock: Callable[[], int] = monotonic_us,
        answer_rejects: bool = True,
        sync_window: int = 64,
        sync_best: int = 8,
        hello_period_s: float = HELLO_PERIOD_US / 1e6,
        session_timeout_s: float = SESSION_TIMEOUT_US / 1e6,
        nonce_source: Callable[[int], bytes] = os.urandom,
    ) -> None:
        if not (1 <= shape.dof <= MAX_DOF and 1 <= shape.h <= MAX_H):
            raise ValueError(f"shape {shape} out of range")
        if not 0 <= sender_id <= 0xFF:
            raise ValueError("sender id must fit a byte")
        self.shape = shape
        self.key = load_key(key)
        """The link key."""
        self.sender_id = sender_id
        self.transport: Transport = transport if transport is not None else UdpTransport(addr, bind)
        self.hello_period_us = int(hello_period_s * 1e6)
        self.session_timeout_us = int(session_timeout_s * 1e6)
        self._nonce_source = nonce_source
        self._hello_key = hello_key(self.key, Role.POLICY)
        self.initiator = Initiator(self.key, fresh_nonce(nonce_source))
        """The handshake in progress (or the one that opened the session)."""
        self.sender: Optional[Sender] = None
        """The session's sender (session key p2c, counters from 1); ``None`` with no session."""
        lower, upper, margin = limits if limits is not None else (None, None, 0.0)
        self.receiver = Receiver(hello_key(self.key, Role.CONTROLLER), LinkConfig(shape.dof, shape.h, lower, upper, margin))
        self.clock = clock
        self.sync = ClockSync(sync_window, sync_best)
        self._sync_params = (sync_window, sync_best)
        self.sync_log: Deque[Sample] = deque(maxlen=100_000)
        """Every clock-sync sample so far, every session's (the fit keeps only the last
        ``sync_window`` of the session)."""
        self.answer_rejects = answer_rejects
        self.stats = ClientStats()
        self.peer_hello: Optional[Hello] = None
        """The controller's Hello that opened the session."""
        self.refusal: Optional[HelloRefused] = None
        """Why the controller refused this client's Hello, if it did: the handshake stops
        there (an operator must fix the configuration; :meth:`connect` starts again)."""
        self.latest_status: Optional[Status] = None
        self.latest_status_local_us: Optional[int] = None
        self.latest_telemetry: Optional[Telemetry] = None
        self.rejects: Deque[RejectNotice] = deque(maxlen=1024)
        """The most recent Rejects received."""
        self.last_drop: Optional[LinkError] = None
        """Why the last dropped datagram from the controller was dropped."""
        self.on_reject: Optional[Callable[[RejectNotice], None]] = None
        self._handshaking = False
        self._next_hello_us: Optional[int] = None
        self._last_heard_us: Optional[int] = None
        self._requests: Deque[tuple[InferenceRequest, int]] = deque()
        self._sync_outstanding: set[int] = set()
        self._chunk_counters: Deque[tuple[int, int, int]] = deque(maxlen=256)  # first, last, request id
        self._reject_sent_at: dict[RejectReason, int] = {}

    # ----------------------------------------------------------------- session

    @property
    def has_session(self) -> bool:
        """True while a session is open."""
        return self.sender is not None

    @property
    def nonce(self) -> bytes:
        """The nonce ``Np`` of the current handshake (the session's, once open)."""
        return self.initiator.nonce

    @property
    def session_nonces(self) -> Optional[tuple[bytes, bytes]]:
        """(``Np``, ``Nc``) of the open session."""
        nc = self.initiator.controller_nonce
        return None if self.sender is None or nc is None else (self.initiator.nonce, nc)

    def start_handshake(self) -> None:
        """Starts sending this client's Hello (now, then every hello period until a session
        opens). Does nothing while a session is open; after a refusal, starts a new attempt
        under a new nonce."""
        if self.sender is not None:
            return
        if self.refusal is not None:
            self.refusal = None
            self.initiator.restart(fresh_nonce(self._nonce_source))
            self._handshaking = False
        if not self._handshaking:
            self.stats.handshakes += 1
            self._handshaking = True
            self._next_hello_us = None

    def send_hello(self) -> bytes:
        """Sends this client's Hello now (counter 0, hello key p2c, nonce ``Np``, echo
        zero); returns the datagram."""
        d = encode_datagrams(self._hello_key, self.shape.hello(self.initiator.nonce), self.sender_id, 0)[0]
        self.transport.send(d)
        self.stats.datagrams_sent += 1
        self.stats.hellos_sent += 1
        return d

    def _service(self, now: int) -> None:
        """What is due at ``now``: the session timeout, then the Hello."""
        if (
            self.sender is not None
            and self._last_heard_us is not None
            and now - self._last_heard_us > self.session_timeout_us
        ):
            self._close_session()
        if self.sender is None and self._handshaking and (self._next_hello_us is None or now >= self._next_hello_us):
            self.send_hello()
            self._next_hello_us = now + self.hello_period_us

    def _due_in_s(self, now: int) -> Optional[float]:
        """Seconds until :meth:`_service` has something to do, if anything is scheduled."""
        if self.sender is not None and self._last_heard_us is not None:
            return max(0.0, (self._last_heard_us + self.session_timeout_us + 1 - now) / 1e6)
        if self.sender is None and self._handshaking:
            return 0.0 if self._next_hello_us is None else max(0.0, (self._next_hello_us - now) / 1e6)
        return None

    def _close_session(self) -> None:
        """The controller fell silent: close the session and start a new handshake under a
        new nonce (its datagrams no longer verify)."""
        self.sender = None
        self.receiver.close()
        self.peer_hello = None
        self._last_heard_us = None
        self.stats.sessions_lost += 1
        self._drop_session_requests()
        self.initiator.restart(fresh_nonce(self._nonce_source))
        self.stats.handshakes += 1
        self._handshaking = True
        self._next_hello_us = None

    def _drop_session_requests(self) -> None:
        """The queued requests and the outstanding time-sync requests were the session's
        that is over (closed, or replaced by a new one): dropped, the requests counted as
        orphaned."""
        self.stats.requests_orphaned += len(self._requests)
        self._requests.clear()
        self._sync_outstanding.clear()

    def _open_session(self, keys: SessionKeys, theirs: Hello, now: int) -> None:
        """A controller Hello answered this attempt: the session opens here, and the first
        datagram under its key (a time-sync request, sent at once) opens it at the
        controller."""
        self.receiver.open(keys.rx)
        self.sender = Sender(keys.tx, self.sender_id, 1)
        self.peer_hello = theirs
        self._last_heard_us = now
        self._handshaking = False
        self.stats.sessions += 1
        self._drop_session_requests()
        self._chunk_counters.clear()
        self._reject_sent_at.clear()
        # The controller's clock may have restarted with it: its samples start afresh.
        self.sync = ClockSync(*self._sync_params)
        self.send_sync_request()

    def _on_hello(self, m: Hello, now: int) -> None:
        self.stats.hellos_received += 1
        if m.echo != self.initiator.nonce:
            # An answer to another attempt (an old nonce, replayed or late): says nothing.
            self.stats.hellos_unsolicited += 1
            return
        ours = self.shape.hello(self.initiator.nonce)
        if m.shape() != ours.shape() or m.nonce == NO_SESSION:
            self.stats.hellos_refused += 1
            self.refusal = HelloRefused(m, ours)
            self._handshaking = False
            return
        keys = self.initiator.on_hello(m.echo, m.nonce)
        if keys is not None:  # None: the open session's Hello again (a duplicate)
            self._open_session(keys, m, now)

    # ----------------------------------------------------------------- sending

    def _send(self, message: Message) -> list[int]:
        if self.sender is None:
            raise NoSession(f"no session open with the controller at {getattr(self.transport, 'peer', '?')}: call connect()")
        first = self.sender.next_counter
        datagrams = self.sender.encode(message)
        for d in datagrams:
            self.transport.send(d)
        self.stats.datagrams_sent += len(datagrams)
        return list(range(first, first + len(datagrams)))

    def send_sync_request(self) -> int:
        """Starts one clock-sync exchange without waiting; returns its t1. Raises
        :class:`NoSession` with no session open."""
        if self.sender is None:
            raise NoSession("no session open: call connect()")
        t1 = self.clock()
        while t1 in self._sync_outstanding:
            t1 += 1
        self._sync_outstanding.add(t1)
        if len(self._sync_outstanding) > 64:
            self._sync_outstanding.discard(min(self._sync_outstanding))
        self._send(TimeSyncRequest(t1))
        self.stats.sync_requests_sent += 1
        return t1

    def send_chunk(
        self,
        request_id: int,
        t_obs_us: int,
        frames: np.ndarray,
        *,
        check: bool = True,
        diverged: bool = False,
    ) -> list[int]:
        """Sends an (H × DoF) chunk answering ``request_id``; returns the counters of its
        datagrams. ``diverged`` marks it sampled without the committed plan (the sampler
        found the plan implausible: :func:`seam_client.methods.respond_checked`). With
        ``check`` (the default) a wrong shape or a non-finite value raises ``ValueError``
        here instead of being rejected by the controller; with no session open it raises
        :class:`NoSession`."""
        arr = np.asarray(frames, dtype=F32)
        if check:
            if arr.shape != (self.shape.h, self.shape.dof):
                raise ValueError(f"frames shape {arr.shape}, expected {(self.shape.h, self.shape.dof)}")
            if not np.isfinite(arr).all():
                raise ValueError("frames contain NaN or infinity")
        if arr.ndim != 2:
            raise ValueError(f"frames must be 2-D (H, DoF), got shape {arr.shape}")
        counters = self._send(Chunk.from_frames(request_id, t_obs_us, arr, diverged=diverged))
        self._chunk_counters.append((counters[0], counters[-1], request_id))
        self.stats.chunks_sent += 1
        return counters

    # --------------------------------------------------------------- receiving

    def poll(self, timeout: float = 0.0) -> int:
        """Handles every datagram already waiting, or else waits up to ``timeout`` s for one
        (and those right behind it), doing what falls due meanwhile (the Hello, the session
        timeout); returns how many datagrams were read."""
        deadline = time.monotonic() + max(0.0, timeout)
        n = self._drain(self.transport.recv(0.0))
        while True:
            now = self.clock()
            self._service(now)
            if n:
                return n
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return 0
            due = self._due_in_s(now)
            n = self._drain(self.transport.recv(remaining if due is None else min(remaining, due)))

    def _drain(self, data: Optional[bytes]) -> int:
        n = 0
        while data is not None:
            self._handle(data, self.clock())
            n += 1
            data = self.transport.recv(0.0)
        return n

    def _handle(self, datagram: bytes, now: int) -> None:
        try:
            got = self.receiver.receive(now, datagram)
        except LinkError as e:
            self.last_drop = e
            # Authenticated means it verified under the session's key: the controller's.
            if e.authenticated and self.answer_rejects and self.sender is not None:
                self._answer(e, now)
            return
        if got is None:  # a fragment, authenticated in the session
            self._last_heard_us = now
            return
        m = got.message
        if isinstance(m, Hello):  # under the hello key: no sign of life of the session
            self._on_hello(m, now)
            return
        self._last_heard_us = now
        if isinstance(m, InferenceRequest):
            self._requests.append((m, now))
            self.stats.requests_received += 1
        elif isinstance(m, TimeSyncReply):
            self._on_sync_reply(m, now)
        elif isinstance(m, Status):
            self.latest_status, self.latest_status_local_us = m, now
            self.stats.statuses_received += 1
        elif isinstance(m, Telemetry):
            self.latest_telemetry = m
            self.stats.telemetry_received += 1
        elif isinstance(m, Reject):
            self._on_reject(m, now)
        elif isinstance(m, TimeSyncRequest):
            self._send(TimeSyncReply(m.t1_us, now, self.clock()))

    def _answer(self, e: LinkError, now: int) -> None:
        last = self._reject_sent_at.get(e.reason)
        if last is not None and now - last < REJECT_INTERVAL_US:
            self.stats.rejects_suppressed += 1
            return
        self._reject_sent_at[e.reason] = now
        self._send(Reject(e.reason, e.counter, e.request_id))
        self.stats.rejects_sent += 1

    def _on_sync_reply(self, m: TimeSyncReply, t4: int) -> None:
        if m.t1_us not in self._sync_outstanding:
            self.stats.sync_unmatched += 1
            return
        self._sync_outstanding.discard(m.t1_us)
        try:
            self.sync_log.append(self.sync.add_exchange(m.t1_us, m.t2_us, m.t3_us, t4))
        except SyncError:
            self.stats.sync_unmatched += 1
            return
        self.stats.sync_replies += 1

    def _on_reject(self, m: Reject, now: int) -> None:
        ours = next((rid for first, last, rid in self._chunk_counters if first <= m.counter <= last), None)
        notice = RejectNotice(m.reason, m.counter, m.request_id, now, ours)
        self.rejects.append(notice)
        self.stats.rejects_received[m.reason] = self.stats.rejects_received.get(m.reason, 0) + 1
        if self.on_reject is not None:
            self.on_reject(notice)

    # -------------------------------------------------------------------- API

    def connect(self, sync_samples: int = 16, timeout: float = 0.25, handshake_timeout: float = 5.0) -> int:
        """Opens a session and syncs the clock: sends the Hello (under a fresh nonce, again
        every hello period) until the controller's Hello answers it, which opens the
        session (kept in :attr:`peer_hello`; a time-sync request goes out at once), then
        runs ``sync_samples`` exchanges. Returns the number that succeeded. Raises
        :class:`~seam_client.errors.HelloRefused` (a ``ConnectionError``) if the controller
        refused the Hello (naming its DoF, H, s, periods and version), ``TimeoutError`` if
        no answer came within ``handshake_timeout`` s (the Hello keeps going out while the
        client is polled) or no exchange succeeded. With a session already open it only
        syncs."""
        self.start_handshake()
        deadline = time.monotonic() + handshake_timeout
        while self.sender is None:
            if self.refusal is not None:
                raise self.refusal
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError(
                    f"no answer to the Hello from the controller at {getattr(self.transport, 'peer', '?')} "
                    f"in {handshake_timeout} s ({self.stats.hellos_sent} Hellos sent)"
                )
            self.poll(remaining)
        ok = self.sync_clock(sync_samples, timeout)
        if ok == 0 and sync_samples > 0:
            raise TimeoutError(f"no time-sync reply from the controller at {getattr(self.transport, 'peer', '?')}")
        return ok

    def wait_sync(self, t1: int, timeout: float = 0.25) -> Optional[Sample]:
        """Waits up to ``timeout`` s for the reply to the exchange started at ``t1`` (by
        :meth:`send_sync_request`); returns the sample, or ``None`` if no usable reply came
        (the exchange is then abandoned). Other messages that arrive meanwhile are handled
        as usual. Over UDP a reply also proves that the controller has read every datagram
        this client sent before the request."""
        deadline = time.monotonic() + timeout
        while t1 in self._sync_outstanding:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self._sync_outstanding.discard(t1)
                return None
            self.poll(remaining)
        for k, sample in enumerate(reversed(self.sync_log)):
            if sample.t1_us == t1:
                return sample
            if k >= 64:
                break
        return None

    def sync_once(self, timeout: float = 0.25) -> Optional[Sample]:
        """One clock-sync exchange, waited for (see :meth:`wait_sync`)."""
        return self.wait_sync(self.send_sync_request(), timeout)

    def sync_clock(self, n: int = 16, timeout: float = 0.25, spacing: float = 0.0) -> int:
        """Runs ``n`` exchanges one after the other (each waits up to ``timeout`` s for its
        reply, then ``spacing`` s); returns how many succeeded."""
        ok = 0
        for _ in range(n):
            if self.sync_once(timeout) is not None:
                ok += 1
            if spacing > 0:
                self.poll(spacing)
        return ok

    def is_synced(self) -> bool:
        """True once one clock-sync exchange succeeded."""
        return self.sync.is_synced()

    def controller_time_us(self, local_us: Optional[int] = None) -> int:
        """The controller's clock now (or at local time ``local_us``). Raises
        ``RuntimeError`` before the first successful sync."""
        t = self.sync.to_remote(self.clock() if local_us is None else local_us)
        if t is None:
            raise RuntimeError("clock not synced: call connect() or sync_clock() first")
        return t

    def local_time_us(self, controller_us: int) -> int:
        """The local time at which the controller's clock reads ``controller_us``."""
        t = self.sync.to_local(controller_us)
        if t is None:
            raise RuntimeError("clock not synced: call connect() or sync_clock() first")
        return t

    def sync_samples(self) -> list[Sample]:
        """The clock-sync samples kept."""
        return self.sync.samples

    def recv_request(self, timeout: Optional[float] = None, latest: bool = False) -> Optional[Request]:
        """The next inference request, waiting up to ``timeout`` s (``None``: forever).
        With ``latest``, older queued requests are discarded in favour of the newest."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._requests:
                if latest:
                    while len(self._requests) > 1:
                        self._requests.popleft()
                        self.stats.requests_superseded += 1
                m, local = self._requests.popleft()
                return Request.from_message(m, local, self.sync.to_remote(local))
            remaining = 0.1 if deadline is None else deadline - time.monotonic()
            if remaining <= 0:
                return None
            self.poll(min(remaining, 0.1))

    def pending_requests(self) -> int:
        """Requests received and not yet returned by :meth:`recv_request`."""
        return len(self._requests)

    def status(self, timeout: float = 0.0) -> Optional[Status]:
        """The latest Status from the controller after polling for up to ``timeout`` s."""
        self.poll(timeout)
        return self.latest_status

    def wait_status(self, timeout: float) -> Optional[Status]:
        """Waits up to ``timeout`` s for a Status newer than the current one."""
        seen = self.stats.statuses_received
        deadline = time.monotonic() + timeout
        while self.stats.statuses_received == seen:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            self.poll(remaining)
        return self.latest_status

    def take_rejects(self) -> list[RejectNotice]:
        """The Rejects received since the last call."""
        out = list(self.rejects)
        self.rejects.clear()
        return out

    def close(self) -> None:
        """Closes the transport."""
        self.transport.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
