"""The eight link messages and their postcard bodies (docs/protocol.md, section 8).

Each message's ``LAYOUT`` lists its fields in wire order with their encodings: the one
table the encoder and the decoder both follow. Float lists are held
as 1-D ``float32`` numpy arrays exactly as they travel (frame-major for plans and chunks);
:meth:`InferenceRequest.plan_2d` and :meth:`Chunk.frames_2d` give the (frames × DoF) view.
Enum member names are the protocol's variant names.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field, fields
from typing import Any, Callable, ClassVar, Union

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


@dataclass(frozen=True)
class _Wire:
    """How one field travels: its writer and its reader."""

    write: Callable[[Writer, Any], None]
    read: Callable[[Reader], Any]


_U8 = _Wire(Writer.u8, Reader.u8)
_U32 = _Wire(lambda w, v: w.uint(v, 32), lambda r: r.uint(32))
_U64 = _Wire(lambda w, v: w.uint(v, 64), lambda r: r.uint(64))
_F32 = _Wire(Writer.f32, Reader.f32)


def _f32_list(capacity: int) -> _Wire:
    """A counted list of f32, at most ``capacity`` long."""
    return _Wire(lambda w, v: w.f32_list(v, capacity), lambda r: r.f32_list(capacity))


def _byte_array(length: int) -> _Wire:
    """A fixed-length ``[u8; length]``."""
    return _Wire(lambda w, v: w.byte_array(v, length), lambda r: r.byte_array(length))


def _u32_array(length: int) -> _Wire:
    """A fixed-length ``[u32; length]`` (no count)."""

    def write(w: Writer, values: list[int]) -> None:
        for x in values:
            w.uint(x, 32)

    return _Wire(write, lambda r: [r.uint(32) for _ in range(length)])


def _enum(cls: type[enum.IntEnum]) -> _Wire:
    """A unit-variant enum: its index as a u32 varint."""
    return _Wire(lambda w, v: w.uint(int(v), 32), lambda r: cls(r.enum(len(cls))))


def _nested(cls: type["_Body"]) -> _Wire:
    """Another body's fields inline."""
    return _Wire(lambda w, v: v._write(w), cls._read)


class _Body:
    """Shared equality for message dataclasses (numpy fields compared bitwise), and the
    postcard body from :attr:`LAYOUT`."""

    KIND: ClassVar[Kind]
    LAYOUT: ClassVar[tuple[tuple[str, _Wire], ...]]
    """(field name, encoding) in wire order."""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(_same(getattr(self, f.name), getattr(other, f.name)) for f in fields(self))  # type: ignore[arg-type]

    def encode(self) -> bytes:
        """The postcard body."""
        w = Writer()
        self._write(w)
        return w.bytes()

    def _write(self, w: Writer) -> None:
        for name, wire in self.LAYOUT:
            wire.write(w, getattr(self, name))

    @classmethod
    def _read(cls, r: Reader) -> Any:
        return cls(**{name: wire.read(r) for name, wire in cls.LAYOUT})


@dataclass(eq=False)
class Hello(_Body):
    """The handshake (section 13): version, robot configuration and two nonces.

    The policy's Hello carries its nonce ``Np`` for this attempt and a zero ``echo``; the
    controller's answer carries the nonce ``Nc`` of the session it offers (all zero if it
    refused the policy's Hello) and, in ``echo``, the ``Np`` it answers."""

    KIND: ClassVar[Kind] = Kind.HELLO
    LAYOUT = (
        ("protocol_version", _U8), ("dof", _U8), ("h", _U8), ("s", _U8),
        ("frame_period_us", _U32), ("servo_period_us", _U32),
        ("nonce", _byte_array(NONCE_LEN)), ("echo", _byte_array(NONCE_LEN)),
    )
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


@dataclass(eq=False)
class _RequestFields:
    """What every inference request carries ahead of its committed plan: shared by the
    wire message :class:`InferenceRequest` and the client's
    :class:`~seam_client.client.Request`."""

    request_id: int
    t_obs_us: int
    """Observation time, controller clock, µs: copy it into the chunk."""
    d_est: int
    s: int
    h: int
    method: Method
    state: np.ndarray
    """(DoF,) robot positions."""


@dataclass(eq=False)
class InferenceRequest(_RequestFields, _Body):
    """Controller → policy: predict a chunk from this observation."""

    KIND: ClassVar[Kind] = Kind.INFERENCE_REQUEST
    LAYOUT = (
        ("request_id", _U32), ("t_obs_us", _U64), ("d_est", _U8), ("s", _U8), ("h", _U8),
        ("method", _enum(Method)), ("state", _f32_list(MAX_DOF)),
        ("plan", _f32_list(MAX_PLAN)), ("weights", _f32_list(MAX_H)),
    )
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


def _read_chunk_flags(r: Reader) -> int:
    """Chunk flags, refused if they set a reserved bit."""
    flags = r.u8()
    if flags & ~Chunk.DIVERGED:
        raise BodyDecodeError(f"chunk flags {flags:#04x} set a reserved bit")
    return flags


@dataclass(eq=False)
class Chunk(_Body):
    """Policy → controller: the predicted chunk, frame-major."""

    KIND: ClassVar[Kind] = Kind.CHUNK
    #: ``flags`` bit 0: sampled without the committed plan, which the policy found
    #: implausible under its observation (docs/protocol.md, Chunk). Bits 1-7 are reserved.
    DIVERGED: ClassVar[int] = 0x01
    LAYOUT = (
        ("request_id", _U32), ("t_obs_us", _U64), ("dof", _U8), ("h", _U8),
        ("flags", _Wire(Writer.u8, _read_chunk_flags)), ("frames", _f32_list(MAX_PLAN)),
    )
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


@dataclass(eq=False)
class TimeSyncRequest(_Body):
    """First half of a clock-sync exchange."""

    KIND: ClassVar[Kind] = Kind.TIME_SYNC_REQUEST
    LAYOUT = (("t1_us", _U64),)
    t1_us: int


@dataclass(eq=False)
class TimeSyncReply(_Body):
    """Second half of a clock-sync exchange (t2, t3 in the responder's clock)."""

    KIND: ClassVar[Kind] = Kind.TIME_SYNC_REPLY
    LAYOUT = (("t1_us", _U64), ("t2_us", _U64), ("t3_us", _U64))
    t1_us: int
    t2_us: int
    t3_us: int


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


# Every counter a u32 in declaration order, then `dropped` with no count.
StatusCounters.LAYOUT = tuple((f.name, _U32) for f in fields(StatusCounters)[:-1]) + (
    ("dropped", _u32_array(REJECT_REASONS)),
)


@dataclass(eq=False)
class Status(_Body):
    """State and counters, sent periodically (once a second by the controller)."""

    KIND: ClassVar[Kind] = Kind.STATUS
    LAYOUT = (("state", _enum(RunState)), ("t_us", _U64), ("counters", _nested(StatusCounters)))
    state: RunState
    t_us: int = 0
    """Sender's clock when the Status was made, µs."""
    counters: StatusCounters = field(default_factory=StatusCounters)

    def __post_init__(self) -> None:
        self.state = RunState(self.state)


@dataclass(eq=False)
class Telemetry(_Body):
    """A few figures from the control loop."""

    KIND: ClassVar[Kind] = Kind.TELEMETRY
    LAYOUT = (
        ("t_us", _U64), ("d_est", _U8), ("d_median", _F32), ("d_p95", _F32),
        ("tracking_error_max", _F32), ("servo_overruns", _U32),
    )
    t_us: int
    d_est: int
    d_median: float
    d_p95: float
    tracking_error_max: float
    servo_overruns: int


@dataclass(eq=False)
class Reject(_Body):
    """Tells the peer a datagram or message was dropped, and why."""

    KIND: ClassVar[Kind] = Kind.REJECT
    LAYOUT = (("reason", _enum(RejectReason)), ("counter", _U64), ("request_id", _U32))
    reason: RejectReason
    counter: int = 0
    request_id: int = 0

    def __post_init__(self) -> None:
        self.reason = RejectReason(self.reason)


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
