"""Serial framing (section 9): ``COBS(datagram) ‖ 0x00``, and a stream decoder that
resynchronises on the next delimiter after garbage."""

from __future__ import annotations

import enum
from typing import Iterator, Optional, Union

from .constants import MAX_ENCODED


class FrameError(enum.Enum):
    """Why a frame was dropped by :class:`FrameDecoder`."""

    Overlong = "more than MAX_ENCODED bytes before a delimiter"
    BadEncoding = "not valid COBS"


def cobs_encode(data: bytes) -> bytes:
    """COBS encoding of ``data`` (no ``0x00`` in the output, delimiter not included).

    A full 254-byte group that ends the data gets no trailing ``01`` group, as in the
    reference implementation."""
    out = bytearray(b"\x00")
    code_idx: Optional[int] = 0
    code = 1
    last = len(data) - 1
    for i, byte in enumerate(data):
        if byte:
            out.append(byte)
            code += 1
        if byte == 0 or code == 0xFF:
            assert code_idx is not None
            out[code_idx] = code
            code = 1
            if byte == 0 or i < last:
                code_idx = len(out)
                out.append(0)
            else:
                code_idx = None
    if code_idx is not None:
        out[code_idx] = code
    return bytes(out)


def cobs_decode(frame: bytes) -> bytes:
    """Decodes one COBS frame (without its delimiter); raises ``ValueError`` if invalid
    (a zero byte, an empty frame, or a group running past the end)."""
    if not frame:
        raise ValueError("empty frame")
    if 0 in frame:
        raise ValueError("zero byte inside a frame")
    out = bytearray()
    i, n = 0, len(frame)
    while i < n:
        code = frame[i]
        if i + code > n:
            raise ValueError("group runs past the end of the frame")
        out += frame[i + 1:i + code]
        i += code
        if code != 255 and i < n:
            out.append(0)
    return bytes(out)


def encode_frame(datagram: bytes) -> bytes:
    """A frame on the wire: the COBS encoding followed by the ``0x00`` delimiter."""
    return cobs_encode(datagram) + b"\x00"


class FrameDecoder:
    """Accumulates a byte stream into datagrams. Empty frames are skipped; a frame over
    ``max_encoded`` bytes is dropped as Overlong up to the next delimiter; an invalid one as
    BadEncoding. :attr:`errors` counts drops per :class:`FrameError`."""

    def __init__(self, max_encoded: int = MAX_ENCODED) -> None:
        self.max_encoded = max_encoded
        self._buf = bytearray()
        self._discarding = False
        self.errors = {e: 0 for e in FrameError}

    def feed(self, data: bytes) -> Iterator[Union[bytes, FrameError]]:
        """Yields each completed datagram (``bytes``) or dropped frame (:class:`FrameError`)
        found in ``data``; incomplete bytes are kept for the next call."""
        for byte in data:
            if byte == 0:
                frame, discarding = bytes(self._buf), self._discarding
                self._buf.clear()
                self._discarding = False
                if discarding or not frame:
                    continue
                try:
                    yield cobs_decode(frame)
                except ValueError:
                    self.errors[FrameError.BadEncoding] += 1
                    yield FrameError.BadEncoding
                continue
            if self._discarding:
                continue
            if len(self._buf) >= self.max_encoded:
                self._buf.clear()
                self._discarding = True
                self.errors[FrameError.Overlong] += 1
                yield FrameError.Overlong
                continue
            self._buf.append(byte)
