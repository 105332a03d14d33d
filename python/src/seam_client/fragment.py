"""Reassembly of messages split over several datagrams (section 6).

Fragment ``i`` has counter ``base + i``; fragments may arrive in any order. A message is
released once complete; one still incomplete after the timeout, or evicted (oldest first)
to make room for a newer one, is dropped and counted in :attr:`Reassembler.dropped`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

from .constants import MAX_FRAGMENT_PAYLOAD, REASSEMBLY_SLOTS, Kind
from .errors import DropReason, LinkError
from .header import Header


@dataclass
class _Slot:
    sender: int
    base: int
    kind: Kind
    count: int
    body_len: int
    started_us: int
    received: int = 0
    buf: bytearray = field(default_factory=bytearray)

    def complete(self) -> bool:
        return self.received == (1 << self.count) - 1


class Reassembler:
    """``slots`` messages in progress at once."""

    def __init__(self, slots: int = REASSEMBLY_SLOTS) -> None:
        self._slots: list[Optional[_Slot]] = [None] * slots
        self.dropped = 0
        """Messages dropped incomplete (timed out or evicted)."""

    def in_progress(self) -> int:
        """Messages being reassembled."""
        return sum(s is not None for s in self._slots)

    def clear(self) -> None:
        """Drops every message in progress (counted in :attr:`dropped`): a new session
        starts with empty buffers."""
        for i, s in enumerate(self._slots):
            if s is not None:
                self._slots[i] = None
                self.dropped += 1

    def expire(self, now_us: int, timeout_us: int) -> None:
        """Drops messages whose first fragment arrived more than ``timeout_us`` ago."""
        for i, s in enumerate(self._slots):
            if s is not None and now_us - s.started_us > timeout_us:
                self._slots[i] = None
                self.dropped += 1

    def insert(self, now_us: int, header: Header, payload: bytes) -> Optional[tuple[Kind, bytes]]:
        """Adds an authenticated fragment; returns (kind, body) once the message is
        complete. Raises :class:`LinkError` (FragmentMismatch) if the fragment disagrees
        with the message in progress under the same (sender, base counter)."""
        base = header.base_counter
        idx = next(
            (
                i
                for i, s in enumerate(self._slots)
                if s is not None and s.sender == header.sender and s.base == base
            ),
            None,
        )
        if idx is None:
            idx = self._allocate(now_us, header, base)
        slot = self._slots[idx]
        assert slot is not None
        bit = 1 << header.fragment_index
        if (
            slot.kind != header.kind
            or slot.count != header.fragment_count
            or slot.body_len != header.body_len
            or slot.received & bit
        ):
            raise LinkError(
                DropReason.FragmentMismatch,
                f"fragment {header.fragment_index} of base {base} disagrees",
            )
        start = header.fragment_index * MAX_FRAGMENT_PAYLOAD
        slot.buf[start:start + len(payload)] = payload
        slot.received |= bit
        if not slot.complete():
            return None
        self._slots[idx] = None
        return slot.kind, bytes(slot.buf[: slot.body_len])

    def _allocate(self, now_us: int, header: Header, base: int) -> int:
        free = next((i for i, s in enumerate(self._slots) if s is None), None)
        if free is None:
            free = min(range(len(self._slots)), key=lambda i: self._slots[i].started_us)  # type: ignore[union-attr]
            self.dropped += 1
        self._slots[free] = _Slot(
            header.sender,
            base,
            header.kind,
            header.fragment_count,
            header.body_len,
            now_us,
            buf=bytearray(header.body_len),
        )
        return free
