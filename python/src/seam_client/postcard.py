"""The subset of postcard 1.x used by link bodies (docs/protocol.md, section 7).

Unsigned integers wider than a byte are LEB128 varints; signed ones are zigzag-encoded
first; ``f32`` is 4 bytes little-endian; lists carry a varint count. Decoding follows
postcard's own rules: a varint may use at most 3/5/10 bytes for u16/u32/u64 and its last
byte may not carry bits beyond the type's width.
"""

from __future__ import annotations

import struct
from typing import Final

import numpy as np

F32: Final = np.dtype("<f4")

_VARINT_MAX = {16: 3, 32: 5, 64: 10}


class BodyDecodeError(ValueError):
    """The bytes are not a valid postcard body (truncated, bad varint, bad enum index,
    list over capacity, or trailing bytes)."""


def encode_varint(value: int) -> bytes:
    """Unsigned LEB128 of a non-negative integer."""
    if value < 0:
        raise ValueError("varint of a negative number")
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def zigzag(value: int, bits: int = 64) -> int:
    """Zigzag map of a signed integer of ``bits`` width: 0, -1, 1, -2 → 0, 1, 2, 3."""
    lo, hi = -(1 << (bits - 1)), (1 << (bits - 1)) - 1
    if not lo <= value <= hi:
        raise ValueError(f"{value} does not fit i{bits}")
    return ((value << 1) ^ (value >> (bits - 1))) & ((1 << bits) - 1)


def unzigzag(value: int) -> int:
    """Inverse of :func:`zigzag`."""
    return (value >> 1) ^ -(value & 1)


class Writer:
    """Appends postcard-encoded values to a byte buffer."""

    def __init__(self) -> None:
        self._out = bytearray()

    def u8(self, value: int) -> None:
        """One raw byte."""
        if not 0 <= value <= 0xFF:
            raise ValueError(f"{value} does not fit u8")
        self._out.append(value)

    def uint(self, value: int, bits: int) -> None:
        """A u16/u32/u64 varint."""
        if not 0 <= value < (1 << bits):
            raise ValueError(f"{value} does not fit u{bits}")
        self._out += encode_varint(value)

    def sint(self, value: int, bits: int) -> None:
        """An i16/i32/i64: zigzag, then varint."""
        self._out += encode_varint(zigzag(value, bits))

    def f32(self, value: float) -> None:
        """IEEE-754 binary32, little-endian."""
        self._out += struct.pack("<f", value)

    def f32_list(self, values: np.ndarray, capacity: int) -> None:
        """A varint count, then the values as f32 (the array is read as float32 bits)."""
        arr = np.ascontiguousarray(values, dtype=F32).reshape(-1)
        if arr.size > capacity:
            raise ValueError(f"{arr.size} values exceed the capacity {capacity}")
        self._out += encode_varint(arr.size)
        self._out += arr.tobytes()

    def byte_array(self, value: bytes, length: int) -> None:
        """A fixed-length ``[u8; length]`` array: the bytes as they are, no count."""
        if len(value) != length:
            raise ValueError(f"{len(value)} bytes for an array of {length}")
        self._out += value

    def bytes(self) -> bytes:
        """Everything written so far."""
        return bytes(self._out)


class Reader:
    """Reads postcard-encoded values from a body; :meth:`finish` checks that the whole
    body was consumed."""

    def __init__(self, data: bytes) -> None:
        self._data = memoryview(data)
        self._pos = 0

    def _take(self, n: int) -> memoryview:
        end = self._pos + n
        if end > len(self._data):
            raise BodyDecodeError("body truncated")
        view = self._data[self._pos:end]
        self._pos = end
        return view

    def u8(self) -> int:
        """One raw byte."""
        return self._take(1)[0]

    def uint(self, bits: int) -> int:
        """A u16/u32/u64 varint with postcard's width checks."""
        max_bytes = _VARINT_MAX[bits]
        last_max = (1 << (bits % 7)) - 1
        out = 0
        for i in range(max_bytes):
            byte = self._take(1)[0]
            out |= (byte & 0x7F) << (7 * i)
            if byte & 0x80 == 0:
                if i == max_bytes - 1 and byte > last_max:
                    raise BodyDecodeError(f"varint wider than {bits} bits")
                return out
        raise BodyDecodeError(f"varint longer than {max_bytes} bytes")

    def sint(self, bits: int) -> int:
        """An i16/i32/i64 (zigzag varint)."""
        return unzigzag(self.uint(bits))

    def f32(self) -> float:
        """IEEE-754 binary32, little-endian."""
        value: float = struct.unpack("<f", self._take(4))[0]
        return value

    def f32_list(self, capacity: int) -> np.ndarray:
        """A varint count (at most ``capacity``), then that many f32, as a float32 array."""
        count = self.uint(64)
        if count > capacity:
            raise BodyDecodeError(f"list of {count} exceeds the capacity {capacity}")
        raw = self._take(4 * count)
        return np.frombuffer(bytes(raw), dtype=F32).copy()

    def byte_array(self, length: int) -> bytes:
        """A fixed-length ``[u8; length]`` array (no count)."""
        return bytes(self._take(length))

    def enum(self, size: int) -> int:
        """A unit-variant enum index below ``size``."""
        index = self.uint(32)
        if index >= size:
            raise BodyDecodeError(f"enum index {index} unknown")
        return index

    def finish(self) -> None:
        """Raises :class:`BodyDecodeError` if bytes are left over."""
        if self._pos != len(self._data):
            raise BodyDecodeError(f"{len(self._data) - self._pos} trailing bytes")
