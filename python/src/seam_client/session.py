"""Sessions: the keys of each direction and the policy's half of the handshake
(docs/protocol.md, sections 4 and 13).

```text
policy                                              controller
  Hello { nonce: Np, echo: 0 }   ── hello key p2c ──►  offers (Np, Nc)
  Initiator.on_hello             ◄── hello key c2p ──  Hello { nonce: Nc, echo: Np }
  session keys from (Np, Nc)
  TimeSyncRequest (counter 1)    ── session key p2c ─► the offer verifies: session open
```

Every key comes from the pre-shared link key by HKDF-SHA256 with the direction in its
label, so a datagram never verifies on the side that sent it; session keys also take both
nonces as salt, so a datagram of one session never verifies in another.
"""

from __future__ import annotations

import enum
import os
from dataclasses import dataclass
from typing import Callable, Optional

from .constants import NO_SESSION, NONCE_LEN
from .mac import hkdf


class Role(enum.Enum):
    """Which end of the link; the value is the direction of what it sends, as in the key
    labels."""

    CONTROLLER = "c2p"
    POLICY = "p2c"

    @property
    def peer(self) -> "Role":
        """The other end."""
        return Role.POLICY if self is Role.CONTROLLER else Role.CONTROLLER


def hello_key(link_key: bytes, sender: Role) -> bytes:
    """The key of the Hellos ``sender`` sends: HKDF of the link key, empty salt, info
    ``seam v3 hello c2p`` / ``seam v3 hello p2c``."""
    return hkdf(link_key, b"", f"seam v3 hello {sender.value}".encode("ascii"))


def session_key(link_key: bytes, sender: Role, policy_nonce: bytes, controller_nonce: bytes) -> bytes:
    """The key of every other datagram ``sender`` sends in the session of the two nonces:
    HKDF of the link key, salt ``Np ‖ Nc``, info ``seam v3 data c2p`` / ``seam v3 data p2c``."""
    if len(policy_nonce) != NONCE_LEN or len(controller_nonce) != NONCE_LEN:
        raise ValueError(f"nonces must be {NONCE_LEN} bytes")
    return hkdf(link_key, bytes(policy_nonce) + bytes(controller_nonce), f"seam v3 data {sender.value}".encode("ascii"))


@dataclass(frozen=True)
class SessionKeys:
    """The two session keys of one end."""

    tx: bytes
    """The key of the datagrams this end sends."""
    rx: bytes
    """The key of the datagrams it receives."""

    @classmethod
    def derive(cls, link_key: bytes, me: Role, policy_nonce: bytes, controller_nonce: bytes) -> "SessionKeys":
        """The keys of ``me`` in the session of the two nonces."""
        return cls(
            session_key(link_key, me, policy_nonce, controller_nonce),
            session_key(link_key, me.peer, policy_nonce, controller_nonce),
        )


def fresh_nonce(source: Callable[[int], bytes] = os.urandom) -> bytes:
    """A random nonce from ``source`` (``os.urandom``), never all zero."""
    while True:
        n = bytes(source(NONCE_LEN))
        if len(n) != NONCE_LEN:
            raise ValueError(f"nonce source gave {len(n)} bytes, not {NONCE_LEN}")
        if n != NO_SESSION:
            return n


class HandshakeError(Exception):
    """A controller Hello that opened no session."""


class Unsolicited(HandshakeError):
    """It echoes another nonce than this attempt's: an old Hello, replayed or late."""


class Initiator:
    """The policy's half of the handshake: one attempt at a time, under its own nonce."""

    def __init__(self, link_key: bytes, nonce: bytes) -> None:
        self.link_key = link_key
        self.nonce = self._check(nonce)
        """This attempt's nonce ``Np``: the ``nonce`` of the policy's Hello."""
        self.controller_nonce: Optional[bytes] = None
        """``Nc`` of the session opened in this attempt, if any."""

    @staticmethod
    def _check(nonce: bytes) -> bytes:
        nonce = bytes(nonce)
        if len(nonce) != NONCE_LEN or nonce == NO_SESSION:
            raise ValueError(f"a policy nonce is {NONCE_LEN} bytes, not all zero")
        return nonce

    @property
    def is_open(self) -> bool:
        """True once a controller Hello opened the session."""
        return self.controller_nonce is not None

    def restart(self, nonce: bytes) -> None:
        """Starts a new attempt under ``nonce``; the session, if one was open, is closed."""
        self.nonce = self._check(nonce)
        self.controller_nonce = None

    def on_hello(self, echo: bytes, controller_nonce: bytes) -> Optional[SessionKeys]:
        """A controller Hello echoing ``echo`` and offering ``controller_nonce`` (its shape
        already checked): the policy's keys of a session opened now, or ``None`` for the
        session already open under that nonce (a duplicate). A Hello with another ``Nc``
        (the controller restarted and answered a repeat) opens that session instead.
        Raises :class:`Unsolicited` for an answer to another attempt and
        :class:`HandshakeError` for a refusal (``nonce`` all zero)."""
        if bytes(echo) != self.nonce:
            raise Unsolicited("controller Hello answering another handshake")
        if bytes(controller_nonce) == NO_SESSION:
            raise HandshakeError("the controller refused the Hello")
        if self.controller_nonce == bytes(controller_nonce):
            return None
        self.controller_nonce = bytes(controller_nonce)
        return SessionKeys.derive(self.link_key, Role.POLICY, self.nonce, self.controller_nonce)


__all__ = [
    "Role", "hello_key", "session_key", "SessionKeys", "fresh_nonce",
    "HandshakeError", "Unsolicited", "Initiator",
]
