"""Errors raised by the codec and the client."""

from __future__ import annotations

from .messages import RejectReason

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
