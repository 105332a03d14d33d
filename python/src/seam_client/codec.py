"""Datagrams: the sending side (counters, fragmentation, MAC) and the receiving side (every
check of docs/protocol.md section 10, in order, each failure counted; the keys of section 4:
a Hello under the peer's hello key, every other kind under the session's)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

from .constants import (
    CANDIDATES,
    HEADER_LEN,
    MAC_LEN,
    MAX_BODY,
    MAX_DATAGRAM,
    MAX_FRAGMENT_PAYLOAD,
    MAX_SENDERS,
    REASSEMBLY_SLOTS,
    Kind,
)
from .errors import DropReason, LinkError
from .fragment import Reassembler
from .header import Header, fragment_count_for
from .mac import load_key, mac, verify, KeySource
from .messages import Message, decode_body, encode_body
from .postcard import BodyDecodeError
from .replay import ReplayTable
from .validate import LinkConfig

RECEIVER_DROPS = tuple(DropReason)[: DropReason.OutOfLimits + 1]
"""The reasons a :class:`Receiver` drops a datagram for, in check order."""


def encode_datagrams(key: bytes, message: Message, sender: int, counter: int) -> list[bytes]:
    """The datagrams of ``message``: fragment ``i`` uses counter ``counter + i``."""
    body = encode_body(message)
    if len(body) > MAX_BODY:
        raise ValueError(f"body of {len(body)} bytes exceeds {MAX_BODY}")
    count = fragment_count_for(len(body))
    out = []
    for i in range(count):
        payload = body[i * MAX_FRAGMENT_PAYLOAD:(i + 1) * MAX_FRAGMENT_PAYLOAD]
        header = Header(message.KIND, sender, counter + i, i, count, len(body)).emit()
        out.append(header + payload + mac(key, header + payload))
    return out


class Sender:
    """Encodes messages into authenticated datagrams with fresh counters.

    Counters must never repeat under one key: in a session, start at 1 under the session
    key (section 5; every handshake makes a new key). A Hello carries counter 0 under the
    hello key: build it with :func:`encode_datagrams` instead.
    """

    def __init__(self, key: KeySource, sender_id: int, counter_start: int = 1) -> None:
        if not 0 <= sender_id <= 0xFF:
            raise ValueError("sender id must fit a byte")
        self.key = load_key(key)
        self.sender_id = sender_id
        self.next_counter = counter_start
        """Counter of the next datagram."""

    def encode(self, message: Message) -> list[bytes]:
        """The datagrams of ``message``, consuming one counter per fragment."""
        out = encode_datagrams(self.key, message, self.sender_id, self.next_counter)
        self.next_counter += len(out)
        return out


@dataclass
class LinkCounters:
    """Counts per outcome of :meth:`Receiver.receive`."""

    datagrams_seen: int = 0
    """Every datagram handed to the receiver."""
    datagrams_accepted: int = 0
    """Datagrams that passed the MAC and the replay window (a Hello: the MAC)."""
    messages: int = 0
    """Messages delivered."""
    incomplete_dropped: int = 0
    """Fragmented messages dropped incomplete (timeout or eviction)."""
    dropped: dict[DropReason, int] = field(default_factory=lambda: {r: 0 for r in RECEIVER_DROPS})
    """Drops per reason."""

    def total_dropped(self) -> int:
        """All drops, whatever the reason (incomplete messages not included)."""
        return sum(self.dropped.values())


@dataclass
class Received:
    """A message that passed every check, with the header of the datagram that completed
    it."""

    header: Header
    message: Message


class Receiver:
    """Keys, replay windows, reassembly, configuration and counters of the receiving side.

    A Hello is verified with ``hello_key`` (the peer's, :func:`seam_client.session.hello_key`)
    and skips the replay window (its freshness is its nonce); every other kind with the key
    of the open session, then with the key of each session offered (:meth:`offer`, the
    controller's side): the first datagram that verifies under an offered key opens that
    session (:attr:`opened`). With no session open and none offered, every datagram but a
    Hello fails the MAC. Opening a session starts the replay windows and the reassembly
    buffers afresh (counters restart with every session's keys).
    """

    def __init__(
        self,
        hello_key: KeySource,
        config: LinkConfig,
        max_senders: int = MAX_SENDERS,
        reassembly_slots: int = REASSEMBLY_SLOTS,
        *,
        session_key: Optional[bytes] = None,
    ) -> None:
        self.hello_key = load_key(hello_key)
        self.config = config
        self.max_senders = max_senders
        self.session_key: Optional[bytes] = None
        """The peer's session key, while a session is open."""
        self.offers: list[Optional[bytes]] = [None] * CANDIDATES
        """Keys of the sessions offered to the peer (the controller's side)."""
        self.opened: Optional[int] = None
        """The slot of the offer the last datagram opened, if it opened one (whatever
        became of its message afterwards)."""
        self.replay = ReplayTable(max_senders)
        self.reassembly = Reassembler(reassembly_slots)
        self.counters = LinkCounters()
        if session_key is not None:
            self.open(session_key)

    @property
    def has_session(self) -> bool:
        """True while a session is open."""
        return self.session_key is not None

    def open(self, key: bytes) -> None:
        """Opens a session under ``key`` (the peer's session key): offers are withdrawn,
        the replay windows and the reassembly buffers start afresh (a message in progress
        is dropped, counted as incomplete)."""
        self.session_key = load_key(key)
        self.offers = [None] * len(self.offers)
        self.replay = ReplayTable(self.max_senders)
        self.reassembly.clear()
        self.counters.incomplete_dropped = self.reassembly.dropped

    def close(self) -> None:
        """Closes the session: until another opens, only Hellos verify."""
        self.session_key = None
        self.offers = [None] * len(self.offers)

    def offer(self, slot: int, key: bytes) -> None:
        """Offers a session in ``slot`` (``< CANDIDATES``): datagrams the open session's
        key does not verify are tried under ``key``, and the first that verifies opens it."""
        self.offers[slot] = load_key(key)

    def poll(self, now_us: int) -> None:
        """Drops partly reassembled messages older than the reassembly timeout."""
        self.reassembly.expire(now_us, self.config.reassembly_timeout_us)
        self.counters.incomplete_dropped = self.reassembly.dropped

    def receive(self, now_us: int, datagram: bytes) -> Optional[Received]:
        """Checks one datagram received at ``now_us`` (local µs). Returns the message, or
        ``None`` for an authenticated fragment of a message not yet complete; raises
        :class:`LinkError` (counted under its reason) otherwise."""
        self.poll(now_us)
        self.counters.datagrams_seen += 1
        self.opened = None
        try:
            got = self._receive(now_us, bytes(datagram))
        except LinkError as e:
            self.counters.dropped[e.reason] += 1
            raise
        finally:
            self.counters.incomplete_dropped = self.reassembly.dropped
        if got is not None:
            self.counters.messages += 1
        return got

    def _receive(self, now_us: int, data: bytes) -> Optional[Received]:
        if len(data) < HEADER_LEN + MAC_LEN:
            raise LinkError(DropReason.Truncated, f"{len(data)} bytes")
        if len(data) > MAX_DATAGRAM:
            raise LinkError(DropReason.Oversized, f"{len(data)} bytes")
        header = Header.parse(data)
        payload_len = len(data) - HEADER_LEN - MAC_LEN
        if payload_len < header.payload_len:
            raise LinkError(DropReason.Truncated, f"payload {payload_len} < {header.payload_len}")
        if payload_len > header.payload_len:
            raise LinkError(DropReason.Oversized, f"payload {payload_len} > {header.payload_len}")
        signed, tag = data[:-MAC_LEN], data[-MAC_LEN:]
        payload = signed[HEADER_LEN:]
        if header.kind == Kind.HELLO:
            return self._hello(header, signed, tag, payload)
        if self.session_key is None or not verify(self.session_key, signed, tag):
            slot = next((i for i, k in enumerate(self.offers) if k is not None and verify(k, signed, tag)), None)
            if slot is None:
                raise LinkError(DropReason.BadMac, f"counter {header.counter}")
            key = self.offers[slot]
            assert key is not None
            self.open(key)
            self.opened = slot
        try:
            return self._authenticated(now_us, header, payload)
        except LinkError as e:
            e.authenticated = True
            e.counter = header.counter
            raise

    def _hello(self, header: Header, signed: bytes, tag: bytes, payload: bytes) -> Received:
        """A Hello: the hello key, no replay window, never answered with a Reject (it is
        outside any session, so its refusals are not ``authenticated``)."""
        if not verify(self.hello_key, signed, tag):
            raise LinkError(DropReason.BadMac, "hello")
        self.counters.datagrams_accepted += 1
        try:
            message = decode_body(Kind.HELLO, payload)
        except BodyDecodeError as e:
            raise LinkError(DropReason.Malformed, str(e)) from e
        self.config.validate(message)
        return Received(header, message)

    def _authenticated(self, now_us: int, header: Header, payload: bytes) -> Optional[Received]:
        self.replay.accept(header.sender, header.counter)
        self.counters.datagrams_accepted += 1
        kind, body = header.kind, payload
        if header.fragment_count > 1:
            whole = self.reassembly.insert(now_us, header, payload)
            if whole is None:
                return None
            kind, body = whole
        try:
            message = decode_body(kind, body)
        except BodyDecodeError as e:
            raise LinkError(DropReason.Malformed, str(e)) from e
        self.config.validate(message)
        return Received(header, message)


__all__ = [
    "encode_datagrams",
    "Sender",
    "Receiver",
    "Received",
    "LinkCounters",
    "RECEIVER_DROPS",
]
