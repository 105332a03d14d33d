"""The link key, key derivation (HKDF-SHA256) and the datagram MAC: HMAC-SHA256 truncated
to 16 bytes (section 4)."""

from __future__ import annotations

import hashlib
import hmac
import os
import string
from typing import Union

from .constants import MAC_LEN

KEY_LEN = 32
"""Bytes in a link key."""

KeySource = Union[bytes, bytearray, str, "os.PathLike[str]"]
"""A key as raw 32 bytes, or a path to a key file."""


def parse_key_text(text: str) -> bytes:
    """A key from its file form: 64 hex digits, surrounding whitespace ignored."""
    digits = text.strip()
    if len(digits) != 2 * KEY_LEN:
        raise ValueError(f"key must be {2 * KEY_LEN} hex digits, got {len(digits)} characters")
    if not all(c in string.hexdigits for c in digits):
        raise ValueError("key contains a character that is not a hexadecimal digit")
    return bytes.fromhex(digits)


def load_key(source: KeySource) -> bytes:
    """The 32-byte key from raw bytes or from a key file path."""
    if isinstance(source, (bytes, bytearray)):
        if len(source) != KEY_LEN:
            raise ValueError(f"key must be {KEY_LEN} bytes, got {len(source)}")
        return bytes(source)
    with open(source, encoding="ascii") as f:
        return parse_key_text(f.read())


def hkdf(link_key: bytes, salt: bytes, info: bytes) -> bytes:
    """HKDF-SHA256 (RFC 5869) with one 32-byte output block:
    ``HMAC(PRK, info ‖ 0x01)`` where ``PRK = HMAC(salt, link_key)`` (an empty salt is the
    same as 32 zero bytes)."""
    prk = hmac.new(salt, link_key, hashlib.sha256).digest()
    return hmac.new(prk, info + b"\x01", hashlib.sha256).digest()


def mac(key: bytes, signed: bytes) -> bytes:
    """The 16-byte tag over ``signed`` (header ‖ payload)."""
    return hmac.new(key, signed, hashlib.sha256).digest()[:MAC_LEN]


def verify(key: bytes, signed: bytes, tag: bytes) -> bool:
    """Constant-time check of ``tag`` against ``signed``."""
    return hmac.compare_digest(mac(key, signed), tag)
