"""Shape and value checks of decoded messages against the robot (section 10, steps 12–14)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from .constants import MAX_DOF, MAX_H, REASSEMBLY_TIMEOUT_US
from .errors import DropReason, LinkError
from .messages import Chunk, Hello, InferenceRequest, Message, Telemetry, request_id_of


@dataclass
class LinkConfig:
    """What a receiver checks messages against: DoF, H, optional per-DoF position limits
    (a position ``p`` of DoF ``i`` passes if ``lower[i] − margin ≤ p ≤ upper[i] + margin``)
    and the reassembly timeout."""

    dof: int
    h: int
    lower: Optional[Sequence[float]] = None
    upper: Optional[Sequence[float]] = None
    margin: float = 0.0
    reassembly_timeout_us: int = REASSEMBLY_TIMEOUT_US
    _lo: np.ndarray = field(init=False, repr=False)
    _hi: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not (1 <= self.dof <= MAX_DOF and 1 <= self.h <= MAX_H):
            raise ValueError(f"dof {self.dof} or h {self.h} out of range")
        lo = np.full(self.dof, -np.inf, np.float32) if self.lower is None else np.asarray(self.lower, np.float32)
        hi = np.full(self.dof, np.inf, np.float32) if self.upper is None else np.asarray(self.upper, np.float32)
        if lo.shape != (self.dof,) or hi.shape != (self.dof,):
            raise ValueError("limits must have one value per DoF")
        if np.isnan(lo).any() or np.isnan(hi).any() or (lo > hi).any():
            raise ValueError("limits must be ordered and not NaN")
        if not (np.isfinite(self.margin) and self.margin >= 0):
            raise ValueError("margin must be finite and non-negative")
        m = np.float32(self.margin)
        self._lo, self._hi = lo - m, hi + m

    def validate(self, msg: Message) -> None:
        """Raises :class:`LinkError` (WrongShape, NonFinite, OutOfLimits) for ``msg``."""
        try:
            if isinstance(msg, Hello):
                self._hello(msg)
            elif isinstance(msg, InferenceRequest):
                self._request(msg)
            elif isinstance(msg, Chunk):
                self._chunk(msg)
            elif isinstance(msg, Telemetry):
                _finite(np.array([msg.d_median, msg.d_p95, msg.tracking_error_max], np.float32))
        except LinkError as e:
            e.request_id = request_id_of(msg) or 0
            raise

    def _hello(self, m: Hello) -> None:
        # In range only: whether it is this robot's is the handshake's to judge (section 8).
        if m.dof == 0 or m.h == 0 or not 1 <= m.s <= m.h:
            raise LinkError(DropReason.WrongShape, f"hello dof {m.dof} h {m.h} s {m.s}")
        if m.servo_period_us == 0 or m.frame_period_us == 0 or m.frame_period_us % m.servo_period_us:
            raise LinkError(DropReason.OutOfLimits, "hello periods")

    def _request(self, m: InferenceRequest) -> None:
        overlap = max(0, self.h - m.s)
        ok = (
            m.h == self.h
            and 1 <= m.s <= m.h
            and m.d_est <= m.h
            and m.state.size == self.dof
            and m.plan.size % self.dof == 0
            and m.plan.size // self.dof <= overlap
            and (m.weights.size == self.h or (m.weights.size == 0 and m.plan.size == 0))
        )
        if not ok:
            raise LinkError(DropReason.WrongShape, "request shape")
        for a in (m.state, m.plan, m.weights):
            _finite(a)
        self._positions(m.state)
        self._positions(m.plan)
        if ((m.weights < 0) | (m.weights > 1)).any():
            raise LinkError(DropReason.OutOfLimits, "weight outside [0, 1]")

    def _chunk(self, m: Chunk) -> None:
        if m.dof != self.dof or m.h != self.h or m.frames.size != self.dof * self.h:
            raise LinkError(DropReason.WrongShape, f"chunk {m.h} × {m.dof}, {m.frames.size} values")
        _finite(m.frames)
        self._positions(m.frames)

    def _positions(self, values: np.ndarray) -> None:
        frames = values.reshape(-1, self.dof)
        if ((frames < self._lo) | (frames > self._hi)).any():
            raise LinkError(DropReason.OutOfLimits, "position outside its limits")


def _finite(values: np.ndarray) -> None:
    if not np.isfinite(values).all():
        raise LinkError(DropReason.NonFinite, "non-finite value")
