"""Errors raised by the codec and the client."""

from __future__ import annotations

from .messages import Hello, RejectReason

DropReason = RejectReason
"""Why a received datagram was dropped: the first 15 values of :class:`RejectReason`
(``Truncated`` … ``OutOfLimits``), one per receiver check (docs/protocol.md, section 10)."""


class LinkError(Exception):
    """A datagram or message failed a check.

    ``reason`` names the check; ``authenticated`` is true once the MAC verified (only then
    may the peer be answered with a Reject); ``counter`` and ``request_id`` identify the
    offending datagram and message where known (0 otherwise).
    """

    def __init__(
        self,
        reason: RejectReason,
        detail: str = "",
        *,
        authenticated: bool = False,
        counter: int = 0,
        request_id: int = 0,
    ) -> None:
        super().__init__(f"{reason.name}: {detail}" if detail else reason.name)
        self.reason = reason
        self.detail = detail
        self.authenticated = authenticated
        self.counter = counter
        self.request_id = request_id


class NoSession(ConnectionError):
    """Nothing but a Hello may be sent: no session is open (call
    :meth:`seam_client.Client.connect`, or wait for the handshake to finish again)."""


class HelloRefused(ConnectionError):
    """The controller refused this side's Hello (section 13): it answered with its own
    Hello offering no session, or naming another robot or version. ``theirs`` is the
    controller's Hello, ``ours`` the one it answered. An operator must fix the
    configuration."""

    def __init__(self, theirs: Hello, ours: Hello) -> None:
        names = ("protocol", "dof", "h", "s", "frame period", "servo period")
        units = ("", "", "", "", " us", " us")
        differ = [n for n, a, b in zip(names, theirs.shape(), ours.shape()) if a != b]
        values = ", ".join(f"{n} {v}{u}" for n, v, u in zip(names, theirs.shape(), units))
        mine = ", ".join(f"{n} {v}{u}" for n, v, u in zip(names, ours.shape(), units))
        why = f"differs in {', '.join(differ)}" if differ else "offered no session"
        super().__init__(f"the controller refused the Hello ({why}): controller {values}; this policy {mine}")
        self.theirs = theirs
        self.ours = ours
        self.differ = differ
        """Names of the fields that differ (empty if the controller refused for another reason)."""
