"""A small serving loop: answer every request with ``policy_fn(request)``."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

from .client import Client, Request
from .errors import NoSession

PolicyFn = Callable[[Request], np.ndarray]
"""Maps a request to an (H × DoF) chunk (frame j is the target for t_obs + j·Δ)."""


@dataclass
class ServeStats:
    """What :func:`serve` did."""

    requests: int = 0
    chunks_sent: int = 0
    policy_errors: int = 0
    """Requests left unanswered because ``policy_fn`` raised or returned a bad chunk."""
    no_session: int = 0
    """Chunks not sent because the session had closed meanwhile (the controller fell
    silent; the client is handshaking again)."""
    wait_us: list[int] = field(default_factory=list)
    """Per answered request: local time from reading it off the transport to handing it
    to ``policy_fn`` (it may have been queued while the client was busy)."""
    policy_us: list[int] = field(default_factory=list)
    """Per answered request: local time from handing it to ``policy_fn`` to its chunk
    being sent (the policy and the encoding)."""


def serve(
    client: Client,
    policy_fn: PolicyFn,
    *,
    duration_s: Optional[float] = None,
    max_requests: Optional[int] = None,
    resync_interval_s: float = 1.0,
    latest: bool = True,
    stop: Optional[Callable[[], bool]] = None,
) -> ServeStats:
    """Answers requests until ``duration_s`` elapsed, ``max_requests`` were answered, or
    ``stop()`` returns true. With ``latest`` (the default) a policy slower than the request
    rate answers the newest request and skips the older ones. A clock-sync exchange is
    started every ``resync_interval_s`` (its reply is handled while waiting for requests).
    A ``policy_fn`` that raises ``ValueError`` (or returns a chunk of the wrong shape or
    with non-finite values) is counted and the request left unanswered; the controller
    then holds or stops on its own rules. While no session is open (the controller
    restarted, or the link broke) the client handshakes again on its own and serving goes
    on once a new session opens."""
    stats = ServeStats()
    start = time.monotonic()
    next_sync = start + resync_interval_s
    while True:
        now = time.monotonic()
        if duration_s is not None and now - start >= duration_s:
            break
        if max_requests is not None and stats.requests >= max_requests:
            break
        if stop is not None and stop():
            break
        if resync_interval_s > 0 and now >= next_sync:
            if client.has_session:
                client.send_sync_request()
            next_sync = now + resync_interval_s
        wait = 0.05 if duration_s is None else max(0.0, min(0.05, duration_s - (now - start)))
        if resync_interval_s > 0:
            wait = max(0.0, min(wait, next_sync - time.monotonic()))
        req = client.recv_request(timeout=wait, latest=latest)
        if req is None:
            continue
        stats.requests += 1
        picked = client.clock()
        try:
            frames = policy_fn(req)
            client.send_chunk(req.request_id, req.t_obs_us, frames)
        except NoSession:
            stats.no_session += 1
            continue
        except ValueError:
            stats.policy_errors += 1
            continue
        stats.chunks_sent += 1
        stats.wait_us.append(picked - req.received_local_us)
        stats.policy_us.append(client.clock() - picked)
    return stats
