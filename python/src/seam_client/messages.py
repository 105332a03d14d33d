"""The eight link messages and their postcard bodies (docs/protocol.md, section 8).

Field order on the wire is the declaration order of each dataclass. Float lists are held
as 1-D ``float32`` numpy arrays exactly as they travel (frame-major for plans and chunks);
:meth:`InferenceRequest.plan_2d` and :meth:`Chunk.frames_2d` give the (frames × DoF) view.
Enum member names are the protocol's variant names.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, Union

import numpy as np

from .constants import MAX_DOF, MAX_H, MAX_PLAN, NO_SESSION, NONCE_LEN, Kind
from .postcard import F32, BodyDecodeError, Reader, Writer


class Method(enum.IntEnum):
    """How the policy and the controller reconcile consecutive chunks."""

    Sync = 0
    Async = 1
    AsyncBlend = 2
    Simple = 3
    Infer = 4
    Train = 5


class RunState(enum.IntEnum):
    """Coarse state of a sender."""

    Idle = 0
    Running = 1
    Holding = 2
    Fault = 3
    EStop = 4


class RejectReason(enum.IntEnum):
    """Why a datagram or message was refused (section 8, Reject)."""

    Truncated = 0
    Oversized = 1
    BadMagic = 2
    BadVersion = 3
    UnknownKind = 4
    BadFragment = 5
    BadMac = 6
    Duplicate = 7
    TooOld = 8
    TooManySenders = 9
    FragmentMismatch = 10
    Malformed = 11
    WrongShape = 12
    NonFinite = 13
    OutOfLimits = 14
    Stale = 15
    FromFuture = 16
    UnknownRequest = 17


def _f32_array(values: object) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(values, dtype=F32).reshape(-1))


def _same(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        # Compare bit patterns, so NaN payloads and -0.0 count as what they are on the wire.
        return _f32_array(a).tobytes() == _f32_array(b).tobytes()
    return a == b


class _Body:
    """Shared equality for message dataclasses (numpy fields compared bitwise)."""

    KIND: ClassVar[Kind]

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(_same(getattr(self, f.name), getattr(other, f.name)) for f in fields(self))  # type: ignore[arg-type]

    def encode(self) -> bytes:
        """The postcard body."""
        w = Writer()
        self._write(w)
        return w.bytes()

    def _write(self, w: Writer) -> None:  # pragma: no cover - every subclass overrides
        raise NotImplementedError

    @classmethod
    def _read(cls, r: Reader) -> Any:  # pragma: no cover - every subclass overrides
        raise NotImplementedError


@dataclass(eq=False)
class Hello(_Body):
    """The handshake (section 13): version, robot configuration and two nonces.

    The policy's Hello carries its nonce ``Np`` for this attempt and a zero ``echo``; the
    controller's answer carries the nonce ``Nc`` of the session it offers (all zero if it
    refused the policy's Hello) and, in ``echo``, the ``Np`` it answers."""

    KIND: ClassVar[Kind] = Kind.HELLO
    protocol_version: int
    dof: int
    h: int
    s: int
    frame_period_us: int
    servo_period_us: int
    nonce: bytes = NO_SESSION
    """The sender's handshake nonce (16 bytes)."""
    echo: bytes = NO_SESSION
    """The controller's: the policy nonce it answers. The policy's: 16 zero bytes."""

    def __post_init__(self) -> None:
        self.nonce = bytes(self.nonce)
        self.echo = bytes(self.echo)
        if len(self.nonce) != NONCE_LEN or len(self.echo) != NONCE_LEN:
            raise ValueError(f"nonce and echo must be {NONCE_LEN} bytes")

    def shape(self) -> tuple[int, int, int, int, int, int]:
        """(version, DoF, H, s, Δ µs, δ µs): what both ends of a session must agree on."""
        return (self.protocol_version, self.dof, self.h, self.s, self.frame_period_us, self.servo_period_us)

    def _write(self, w: Writer) -> None:
        w.u8(self.protocol_version)
        w.u8(self.dof)
        w.u8(self.h)
        w.u8(self.s)
        w.uint(self.frame_period_us, 32)
        w.uint(self.servo_period_us, 32)
        w.byte_array(self.nonce, NONCE_LEN)
        w.byte_array(self.echo, NONCE_LEN)

    @classmethod
    def _read(cls, r: Reader) -> "Hello":
        return cls(
            r.u8(), r.u8(), r.u8(), r.u8(), r.uint(32), r.uint(32),
            r.byte_array(NONCE_LEN), r.byte_array(NONCE_LEN),
        )


@dataclass(eq=False)
class InferenceRequest(_Body):
    """Controller → policy: predict a chunk from this observation."""

    KIND: ClassVar[Kind] = Kind.INFERENCE_REQUEST
    request_id: int
    t_obs_us: int
    d_est: int
    s: int
    h: int
    method: Method
    state: np.ndarray
    plan: np.ndarray = field(default_factory=lambda: np.zeros(0, F32))
    weights: np.ndarray = field(default_factory=lambda: np.zeros(0, F32))

    def __post_init__(self) -> None:
        self.method = Method(self.method)
        self.state = _f32_array(self.state)
        self.plan = _f32_array(self.plan)
        self.weights = _f32_array(self.weights)

    def plan_2d(self) -> np.ndarray:
        """The committed plan as (frames × DoF); (0 × DoF) when empty.

        Raises ``ValueError`` if the plan length is not a multiple of the state's DoF.
        """
        dof = self.state.size
        if dof == 0 or self.plan.size % dof:
            if self.plan.size == 0:
                return self.plan.reshape(0, dof)
            raise ValueError(f"plan of {self.plan.size} values for {dof} DoF")
        return self.plan.reshape(-1, dof)

    def _write(self, w: Writer) -> None:
        w.uint(self.request_id, 32)
        w.uint(self.t_obs_us, 64)
        w.u8(self.d_est)
        w.u8(self.s)
        w.u8(self.h)
        w.uint(int(self.method), 32)
        w.f32_list(self.state, MAX_DOF)
        w.f32_list(self.plan, MAX_PLAN)
        w.f32_list(self.weights, MAX_H)

    @classmethod
    def _read(cls, r: Reader) -> "InferenceRequest":
        request_id, t_obs = r.uint(32), r.uint(64)
        d_est, s, h = r.u8(), r.u8(), r.u8()
        method = Method(r.enum(len(Method)))
        state = r.f32_list(MAX_DOF)
        plan = r.f32_list(MAX_PLAN)
        weights = r.f32_list(MAX_H)
        return cls(request_id, t_obs, d_est, s, h, method, state, plan, weights)


@dataclass(eq=False)
class Chunk(_Body):
    """Policy → controller: the predicted chunk, frame-major."""

    KIND: ClassVar[Kind] = Kind.CHUNK
    #: ``flags`` bit 0: sampled without the committed plan, which the policy found
    #: implausible under its observation (docs/protocol.md, Chunk). Bits 1-7 are reserved.
    DIVERGED: ClassVar[int] = 0x01
    request_id: int
    t_obs_us: int
    dof: int
    h: int
    frames: np.ndarray
    flags: int = 0  # on the wire between ``h`` and ``frames``

    def __post_init__(self) -> None:
        self.frames = _f32_array(self.frames)
        if not 0 <= self.flags <= 0xFF or self.flags & ~Chunk.DIVERGED:
            raise ValueError(f"chunk flags {self.flags:#x}: only bit 0 (DIVERGED) may be set")

    @property
    def diverged(self) -> bool:
        """The chunk is marked :attr:`DIVERGED`."""
        return bool(self.flags & Chunk.DIVERGED)

    @classmethod
    def from_frames(
        cls, request_id: int, t_obs_us: int, frames: np.ndarray, *, diverged: bool = False
    ) -> "Chunk":
        """A chunk from an (H × DoF) array, marked :attr:`DIVERGED` if ``diverged``."""
        arr = np.asarray(frames, dtype=F32)
        if arr.ndim != 2:
            raise ValueError(f"frames must be (H, DoF), got shape {arr.shape}")
        h, dof = arr.shape
        return cls(request_id, t_obs_us, dof, h, arr, Chunk.DIVERGED if diverged else 0)

    def frames_2d(self) -> np.ndarray:
        """The frames as (H × DoF). Raises ``ValueError`` if the count is not H·DoF."""
        if self.frames.size != self.h * self.dof:
            raise ValueError(f"{self.frames.size} positions for {self.h} × {self.dof}")
        return self.frames.reshape(self.h, self.dof)

    def _write(self, w: Writer) -> None:
        w.uint(self.request_id, 32)
        w.uint(self.t_obs_us, 64)
        w.u8(self.dof)
        w.u8(self.h)
        w.u8(self.flags)
        w.f32_list(self.frames, MAX_PLAN)

    @classmethod
    def _read(cls, r: Reader) -> "Chunk":
        request_id, t_obs, dof, h, flags = r.uint(32), r.uint(64), r.u8(), r.u8(), r.u8()
        if flags & ~Chunk.DIVERGED:
            raise BodyDecodeError(f"chunk flags {flags:#04x} set a reserved bit")
        return cls(request_id, t_obs, dof, h, r.f32_list(MAX_PLAN), flags)


@dataclass(eq=False)
class TimeSyncRequest(_Body):
    """First half of a clock-sync exchange."""

    KIND: ClassVar[Kind] = Kind.TIME_SYNC_REQUEST
    t1_us: int

    def _write(self, w: Writer) -> None:
        w.uint(self.t1_us, 64)

    @classmethod
    def _read(cls, r: Reader) -> "TimeSyncRequest":
        return cls(r.uint(64))


@dataclass(eq=False)
class TimeSyncReply(_Body):
    """Second half of a clock-sync exchange (t2, t3 in the responder's clock)."""

    KIND: ClassVar[Kind] = Kind.TIME_SYNC_REPLY
    t1_us: int
    t2_us: int
    t3_us: int

    def _write(self, w: Writer) -> None:
        w.uint(self.t1_us, 64)
        w.uint(self.t2_us, 64)
        w.uint(self.t3_us, 64)

    @classmethod
    def _read(cls, r: Reader) -> "TimeSyncReply":
        return cls(r.uint(64), r.uint(64), r.uint(64))


REJECT_REASONS = 18
"""Number of :class:`RejectReason` values: the length of :attr:`StatusCounters.dropped`."""


def _zeros() -> list[int]:
    return [0] * REJECT_REASONS


@dataclass(eq=False)
class StatusCounters(_Body):
    """Counters carried inline by :class:`Status` (all u32, saturating)."""

    requests_sent: int = 0
    """Inference requests sent."""
    chunks_received: int = 0
    """Chunks that passed the link and were offered to the scheduler."""
    chunks_executed: int = 0
    """Chunks that became the plan."""
    chunks_stale: int = 0
    """Stale chunks (too late, too old, or overtaken by a newer one)."""
    chunks_skipped: int = 0
    """Chunks not executed because their request committed to a plan no longer in force
    while a chunk committed to the plan in force is on its way (answered as Stale)."""
    chunks_rejected: int = 0
    """Chunks refused by the scheduler (future t_obs, unknown request, shape or values)."""
    requests_lost: int = 0
    """Requests given up unanswered."""
    underruns: int = 0
    """Plan ran out while running."""
    timeouts: int = 0
    """Upstream silent past the timeout."""
    faults: int = 0
    """Faults latched (drive fault, EMCY, heartbeat, e-stop)."""
    estops: int = 0
    """Emergency stops."""
    servo_overruns: int = 0
    """Servo ticks that overran their period."""
    datagrams_accepted: int = 0
    """Datagrams that passed the MAC and the replay window."""
    messages: int = 0
    """Messages delivered by the link."""
    incomplete_dropped: int = 0
    """Fragmented messages dropped incomplete."""
    rejects_sent: int = 0
    """Reject messages sent."""
    rejects_suppressed: int = 0
    """Rejects not sent because of the rate limit."""
    rejects_received: int = 0
    """Reject messages received from the peer."""
    dropped: list[int] = field(default_factory=_zeros)
    """Refusals per :class:`RejectReason` (index = wire number), fixed length 18 on the
    wire with no count prefix: link drops (0–14) and scheduler refusals (12–17)."""

    def __post_init__(self) -> None:
        self.dropped = [int(x) for x in self.dropped]
        if len(self.dropped) != REJECT_REASONS:
            raise ValueError(f"dropped must have {REJECT_REASONS} entries")

    def dropped_for(self, reason: RejectReason) -> int:
        """Refusals counted for ``reason``."""
        return self.dropped[int(reason)]

    def _write(self, w: Writer) -> None:
        for f in fields(self)[:-1]:
            w.uint(getattr(self, f.name), 32)
        for x in self.dropped:
            w.uint(x, 32)

    @classmethod
    def _read(cls, r: Reader) -> "StatusCounters":
        values: dict[str, Any] = {f.name: r.uint(32) for f in fields(cls)[:-1]}
        values["dropped"] = [r.uint(32) for _ in range(REJECT_REASONS)]
        return cls(**values)


@dataclass(eq=False)
class Status(_Body):
    """State and counters, sent periodically (once a second by the controller)."""

    KIND: ClassVar[Kind] = Kind.STATUS
    state: RunState
    t_us: int = 0
    """Sender's clock when the Status was made, µs."""
    counters: StatusCounters = field(default_factory=StatusCounters)

    def __post_init__(self) -> None:
        self.state = RunState(self.state)

    def _write(self, w: Writer) -> None:
        w.uint(int(self.state), 32)
        w.uint(self.t_us, 64)
        self.counters._write(w)

    @classmethod
    def _read(cls, r: Reader) -> "Status":
        state = RunState(r.enum(len(RunState)))
        t_us = r.uint(64)
        return cls(state, t_us, StatusCounters._read(r))


@dataclass(eq=False)
class Telemetry(_Body):
    """A few figures from the control loop."""

    KIND: ClassVar[Kind] = Kind.TELEMETRY
    t_us: int
    d_est: int
    d_median: float
    d_p95: float
    tracking_error_max: float
    servo_overruns: int

    def _write(self, w: Writer) -> None:
        w.uint(self.t_us, 64)
        w.u8(self.d_est)
        w.f32(self.d_median)
        w.f32(self.d_p95)
        w.f32(self.tracking_error_max)
        w.uint(self.servo_overruns, 32)

    @classmethod
    def _read(cls, r: Reader) -> "Telemetry":
        return cls(r.uint(64), r.u8(), r.f32(), r.f32(), r.f32(), r.uint(32))


@dataclass(eq=False)
class Reject(_Body):
    """Tells the peer a datagram or message was dropped, and why."""

    KIND: ClassVar[Kind] = Kind.REJECT
    reason: RejectReason
    counter: int = 0
    request_id: int = 0

    def __post_init__(self) -> None:
        self.reason = RejectReason(self.reason)

    def _write(self, w: Writer) -> None:
        w.uint(int(self.reason), 32)
        w.uint(self.counter, 64)
        w.uint(self.request_id, 32)

    @classmethod
    def _read(cls, r: Reader) -> "Reject":
        return cls(RejectReason(r.enum(len(RejectReason))), r.uint(64), r.uint(32))


Message = Union[
    Hello, InferenceRequest, Chunk, TimeSyncRequest, TimeSyncReply, Status, Telemetry, Reject
]
"""Any link message."""

MESSAGE_TYPES: dict[Kind, type[_Body]] = {
    Kind.HELLO: Hello,
    Kind.INFERENCE_REQUEST: InferenceRequest,
    Kind.CHUNK: Chunk,
    Kind.TIME_SYNC_REQUEST: TimeSyncRequest,
    Kind.TIME_SYNC_REPLY: TimeSyncReply,
    Kind.STATUS: Status,
    Kind.TELEMETRY: Telemetry,
    Kind.REJECT: Reject,
}
"""Message class per header kind."""


def encode_body(message: Message) -> bytes:
    """The postcard body of ``message``."""
    return message.encode()


def decode_body(kind: Kind, body: bytes) -> Message:
    """Decodes a whole body of ``kind``; raises :class:`BodyDecodeError` if it does not
    decode, bytes are left over, or the bytes are not the canonical encoding of what they
    decode to (an overlong varint: every message has exactly one body, section 7)."""
    r = Reader(body)
    try:
        msg: Message = MESSAGE_TYPES[Kind(kind)]._read(r)
    except ValueError as e:  # an enum value outside a Python enum
        if isinstance(e, BodyDecodeError):
            raise
        raise BodyDecodeError(str(e)) from e
    r.finish()
    if msg.encode() != bytes(body):
        raise BodyDecodeError("body is not the canonical encoding of its message")
    return msg


def request_id_of(message: Message) -> int | None:
    """Request id carried by the message, if it has one."""
    if isinstance(message, (InferenceRequest, Chunk, Reject)):
        return message.request_id
    return None
