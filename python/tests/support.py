"""Shared helpers for the tests: the golden vectors and small builders."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from seam_client import Chunk, InferenceRequest, LinkConfig, Method, Receiver, Sender

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent
VECTORS = Path(os.environ.get("SEAM_LINK_VECTORS", REPO / "link-protocol/tests/vectors/link_vectors.json"))

KEY = bytes(range(32))
"""The golden vectors' key: 00 01 .. 1f."""


def load_vectors() -> dict:
    """The golden vectors; fails with the path if they are missing."""
    if not VECTORS.is_file():
        raise FileNotFoundError(f"golden vectors not found at {VECTORS} (set SEAM_LINK_VECTORS)")
    with open(VECTORS) as f:
        return json.load(f)


def receiver(dof: int = 2, h: int = 4, **kw) -> Receiver:
    """A receiver for the golden vectors' configuration."""
    return Receiver(KEY, LinkConfig(dof, h, **kw))


def chunk(dof: int = 2, h: int = 4, request_id: int = 42, t_obs: int = 2_000_000, fill: float = 0.25) -> Chunk:
    """A chunk of constant positions."""
    return Chunk(request_id, t_obs, dof, h, np.full(dof * h, fill, np.float32))


def request(dof: int = 2, h: int = 4, request_id: int = 7) -> InferenceRequest:
    """A valid request with a one-frame plan."""
    w = np.linspace(1, 0, h).astype(np.float32)
    return InferenceRequest(request_id, 123_456, 1, 1, h, Method.AsyncBlend, np.zeros(dof), np.ones(dof) * 0.5, w)


def sender(sender_id: int = 2, counter: int = 1) -> Sender:
    """A sender with the golden key."""
    return Sender(KEY, sender_id, counter)
