"""Protocol constants and message kinds (docs/protocol.md, sections 2 and 3)."""

from __future__ import annotations

import enum

MAGIC = 0x53
"""Byte 0 of every datagram (``'S'``)."""
VERSION = 4
"""Byte 1 of every datagram and ``Hello.protocol_version``."""
HEADER_LEN = 16
"""Header bytes."""
MAC_LEN = 16
"""MAC trailer bytes (HMAC-SHA256 truncated)."""
MAX_DATAGRAM = 1472
"""Largest datagram: the UDP payload of a 1,500-byte Ethernet MTU."""
MAX_FRAGMENT_PAYLOAD = MAX_DATAGRAM - HEADER_LEN - MAC_LEN
"""Body bytes per fragment (1,440)."""
MAX_FRAGMENTS = 4
"""Fragments per message."""
MAX_BODY = MAX_FRAGMENTS * MAX_FRAGMENT_PAYLOAD
"""Largest body (5,760 bytes)."""
MAX_DOF = 32
"""Largest number of degrees of freedom."""
MAX_H = 32
"""Largest number of frames per chunk."""
MAX_PLAN = MAX_DOF * MAX_H
"""Largest number of positions in a chunk or plan (1,024)."""
WINDOW = 64
"""Replay window width in counters."""
NONCE_LEN = 16
"""Bytes of a handshake nonce."""
NO_SESSION = bytes(NONCE_LEN)
"""The nonce of a controller Hello that offers no session (the policy's Hello was
refused), and the ``echo`` of a policy Hello."""
CANDIDATES = 4
"""Session offers a controller keeps open at once."""
OFFER_INTERVAL_US = 25_000
"""Shortest interval between two new offers of a controller, µs."""
SESSION_TIMEOUT_US = 3_000_000
"""A policy that hears nothing valid in its session for this long starts a new handshake, µs."""
HELLO_PERIOD_US = 1_000_000
"""The policy repeats its Hello this often until a session is open, µs."""
MAX_SENDERS = 4
"""Sender ids a receiver keeps replay windows for."""
REASSEMBLY_SLOTS = 2
"""Fragmented messages reassembled at once."""
REASSEMBLY_TIMEOUT_US = 50_000
"""Default time a partly received message is kept, µs."""
MAX_ENCODED = MAX_DATAGRAM + -(-MAX_DATAGRAM // 254)
"""Largest COBS encoding of a datagram, delimiter excluded (1,478)."""

CONTROLLER_SENDER_ID = 0
"""Default sender id of the controller."""
POLICY_SENDER_ID = 1
"""Default sender id of the policy server."""


class Kind(enum.IntEnum):
    """Message kind, header byte 2."""

    HELLO = 1
    INFERENCE_REQUEST = 2
    CHUNK = 3
    TIME_SYNC_REQUEST = 4
    TIME_SYNC_REPLY = 5
    STATUS = 6
    TELEMETRY = 7
    REJECT = 8
