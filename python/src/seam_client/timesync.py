"""NTP-style clock sync (section 11). The controller is the time master: its
TimeSyncReply carries ``t2``/``t3`` in controller µs; this side ("local") estimates the
remote − local offset and its drift.

One exchange: send at ``t1`` (local), peer receives at ``t2`` and replies at ``t3``
(remote), reply arrives at ``t4`` (local).
``offset = ((t2 − t1) + (t3 − t4)) / 2``, ``delay = (t4 − t1) − (t3 − t2)``.
The last ``window`` samples are kept and the ``best`` lowest-delay ones fitted by least
squares (offset against local time), as the reference ``timesync::ClockSync`` does, with
one difference: a drift is fitted only when the chosen samples span at least
``min_drift_span_us`` (default 1 s) of local time and the slope is physically plausible
(at most ``max_drift_ppm``, default 1000 ppm); otherwise the fit is the mean offset. The
reference fits a slope once the samples spread over about a millisecond, which makes a
burst of exchanges (16 back to back at connect) extrapolate one jittery sample into a
slope of thousands of ppm.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Optional


@dataclass(frozen=True)
class Sample:
    """One exchange, reduced."""

    local_mid_us: int
    """Local time halfway between t1 and t4."""
    offset_us: int
    """Remote minus local clock, µs."""
    delay_us: int
    """Round-trip network delay, the peer's turnaround excluded, µs."""
    rtt_us: int
    """t4 − t1, turnaround included, µs."""
    t1_us: int = 0
    """The exchange's t1 (local clock)."""


class SyncError(ValueError):
    """The timestamps of an exchange are inconsistent (backwards or a turnaround longer
    than the round trip)."""


def _trunc_half(v: int) -> int:
    q = abs(v) // 2
    return q if v >= 0 else -q


def _round(v: float) -> int:
    return int(v + 0.5) if v >= 0 else int(v - 0.5)


class ClockSync:
    """Offset and drift of a remote clock from its lowest-delay exchanges."""

    def __init__(
        self,
        window: int = 64,
        best: int = 8,
        min_drift_span_us: int = 1_000_000,
        max_drift_ppm: float = 1000.0,
    ) -> None:
        self._samples: deque[Sample] = deque(maxlen=max(1, window))
        self.best = max(1, min(best, max(1, window)))
        self.min_drift_span_us = min_drift_span_us
        self.max_drift = max_drift_ppm * 1e-6
        self._fit: Optional[tuple[int, float, float]] = None  # t_ref, offset_ref, drift

    @property
    def samples(self) -> list[Sample]:
        """The samples kept, oldest first."""
        return list(self._samples)

    def add_exchange(self, t1: int, t2: int, t3: int, t4: int) -> Sample:
        """Adds one exchange and refits; raises :class:`SyncError` if inconsistent."""
        rtt = t4 - t1
        turnaround = t3 - t2
        if rtt < 0 or turnaround < 0:
            raise SyncError("timestamps run backwards")
        delay = rtt - turnaround
        if delay < 0:
            raise SyncError("turnaround longer than the round trip")
        sample = Sample(t1 + rtt // 2, _trunc_half((t2 - t1) + (t3 - t4)), delay, rtt, t1)
        self._samples.append(sample)
        self._refit()
        return sample

    def _refit(self) -> None:
        # The `best` lowest-delay samples (stable sort: among equal delays the older wins).
        chosen = sorted(self._samples, key=lambda s: s.delay_us)[: self.best]
        if not chosen:
            self._fit = None
            return
        newest = max(s.local_mid_us for s in chosen)
        n = len(chosen)
        xs = [float(s.local_mid_us - newest) for s in chosen]
        ys = [float(s.offset_us) for s in chosen]
        mx, my = sum(xs) / n, sum(ys) / n
        sxx = sum((x - mx) ** 2 for x in xs)
        sxy = sum((x - mx) * (y - my) for x, y in zip(xs, ys))
        span = max(xs) - min(xs)
        drift = sxy / sxx if n >= 3 and span >= self.min_drift_span_us and sxx > 0 else 0.0
        if abs(drift) > self.max_drift:
            drift = 0.0
        self._fit = (newest, my - drift * mx, drift)

    def is_synced(self) -> bool:
        """True once an exchange was added."""
        return self._fit is not None

    def drift_ppm(self) -> Optional[float]:
        """Estimated drift of the remote clock against the local one, ppm."""
        return None if self._fit is None else self._fit[2] * 1e6

    def offset_at(self, local_us: int) -> Optional[int]:
        """Estimated remote − local offset at local time ``local_us``."""
        if self._fit is None:
            return None
        t_ref, offset_ref, drift = self._fit
        return _round(offset_ref + drift * float(local_us - t_ref))

    def to_remote(self, local_us: int) -> Optional[int]:
        """The remote clock's reading at local time ``local_us``."""
        off = self.offset_at(local_us)
        return None if off is None else local_us + off

    def to_local(self, remote_us: int) -> Optional[int]:
        """The local time at which the remote clock reads ``remote_us``."""
        if self._fit is None:
            return None
        t_ref, offset_ref, drift = self._fit
        x = _round((float(remote_us - t_ref) - offset_ref) / (1.0 + drift))
        return t_ref + x
