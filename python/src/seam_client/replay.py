"""Replay protection: a sliding 64-counter window per sender id (section 5). A receiver
starts a fresh table with every session (counters restart with the session's keys)."""

from __future__ import annotations

from typing import Optional

from .constants import MAX_SENDERS, WINDOW
from .errors import DropReason, LinkError

_MASK = (1 << WINDOW) - 1


class ReplayWindow:
    """The highest counter accepted and a bitmap of the 64 counters at and below it
    (bit ``k`` set: counter ``highest − k`` was accepted)."""

    def __init__(self) -> None:
        self.highest: Optional[int] = None
        self.bitmap = 0

    def check(self, counter: int) -> None:
        """Raises :class:`LinkError` (Duplicate / TooOld) without changing the window."""
        if self.highest is None or counter > self.highest:
            return
        age = self.highest - counter
        if age >= WINDOW:
            raise LinkError(DropReason.TooOld, f"counter {counter}, highest {self.highest}")
        if self.bitmap >> age & 1:
            raise LinkError(DropReason.Duplicate, f"counter {counter}")

    def accept(self, counter: int) -> None:
        """Checks ``counter`` and marks it accepted. Call only after the MAC verified."""
        self.check(counter)
        if self.highest is None:
            self.highest, self.bitmap = counter, 1
        elif counter > self.highest:
            shift = counter - self.highest
            self.bitmap = ((self.bitmap << shift) & _MASK if shift < WINDOW else 0) | 1
            self.highest = counter
        else:
            self.bitmap |= 1 << (self.highest - counter)


class ReplayTable:
    """Windows for up to ``max_senders`` sender ids, assigned on first authenticated
    datagram."""

    def __init__(self, max_senders: int = MAX_SENDERS) -> None:
        self.max_senders = max_senders
        self._windows: dict[int, ReplayWindow] = {}

    def accept(self, sender: int, counter: int) -> None:
        """Checks and records ``counter`` for ``sender``; raises :class:`LinkError`."""
        window = self._windows.get(sender)
        if window is None:
            if len(self._windows) >= self.max_senders:
                raise LinkError(DropReason.TooManySenders, f"sender {sender}")
            window = ReplayWindow()
            window.accept(counter)
            self._windows[sender] = window
            return
        window.accept(counter)

    def highest(self, sender: int) -> Optional[int]:
        """The highest counter accepted from ``sender``, if any."""
        window = self._windows.get(sender)
        return None if window is None else window.highest
