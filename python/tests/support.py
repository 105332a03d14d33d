"""Shared helpers for the tests: the golden vectors, their keys and small builders."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from seam_client import Chunk, InferenceRequest, LinkConfig, Method, Receiver, Sender
from seam_client.mac import mac
from seam_client.session import Role, hello_key, session_key

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent
VECTORS = Path(os.environ.get("SEAM_LINK_VECTORS", REPO / "link-protocol/tests/vectors/link_vectors.json"))

KEY = bytes(range(32))
"""The golden vectors' link key: 00 01 .. 1f."""
NP = bytes(range(0xA0, 0xB0))
"""The golden vectors' policy nonce."""
NC = bytes(range(0xB0, 0xC0))
"""The golden vectors' controller nonce."""
SESSION_C2P = session_key(KEY, Role.CONTROLLER, NP, NC)
"""The golden session's key of the controller's datagrams."""
SESSION_P2C = session_key(KEY, Role.POLICY, NP, NC)
"""The golden session's key of the policy's datagrams."""


def load_vectors() -> dict:
    """The golden vectors; fails with the path if they are missing."""
    if not VECTORS.is_file():
        raise FileNotFoundError(f"golden vectors not found at {VECTORS} (set SEAM_LINK_VECTORS)")
    with open(VECTORS) as f:
        return json.load(f)


def receiver(dof: int = 2, h: int = 4, *, peer: Role = Role.CONTROLLER, **kw) -> Receiver:
    """A receiver for the golden vectors' configuration, in the golden session, of what
    ``peer`` sends (the controller's datagrams by default: the policy's receiver)."""
    return Receiver(hello_key(KEY, peer), LinkConfig(dof, h, **kw), session_key=session_key(KEY, peer, NP, NC))


def chunk(dof: int = 2, h: int = 4, request_id: int = 42, t_obs: int = 2_000_000, fill: float = 0.25) -> Chunk:
    """A chunk of constant positions."""
    return Chunk(request_id, t_obs, dof, h, np.full(dof * h, fill, np.float32))


def request(dof: int = 2, h: int = 4, request_id: int = 7) -> InferenceRequest:
    """A valid request with a one-frame plan."""
    w = np.linspace(1, 0, h).astype(np.float32)
    return InferenceRequest(request_id, 123_456, 1, 1, h, Method.AsyncBlend, np.zeros(dof), np.ones(dof) * 0.5, w)


def sender(sender_id: int = 2, counter: int = 1, *, role: Role = Role.CONTROLLER) -> Sender:
    """A sender in the golden session, with ``role``'s session key (the controller's by
    default: what :func:`receiver` verifies)."""
    return Sender(session_key(KEY, role, NP, NC), sender_id, counter)


def resign(d: bytes, key: bytes = SESSION_C2P) -> bytes:
    """``d`` with its MAC recomputed over the (modified) header and payload."""
    return d[:-16] + mac(key, d[:-16])
