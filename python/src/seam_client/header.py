"""The fixed 16-byte datagram header (docs/protocol.md, section 3).

```text
off len field
  0   1 magic 0x53
  1   1 version 4
  2   1 kind
  3   1 sender id
  4   8 counter, u64 LE: from 1 in a session, 0 in a Hello
 12   1 fragment index
 13   1 fragment count, 1..=4, minimal for the body length
 14   2 body length of the whole message, u16 LE
```
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from .constants import HEADER_LEN, MAGIC, MAX_BODY, MAX_FRAGMENT_PAYLOAD, MAX_FRAGMENTS, VERSION, Kind
from .errors import DropReason, LinkError

_LAYOUT = struct.Struct("<BBBBQBBH")


def fragment_count_for(body_len: int) -> int:
    """Fragments a body of ``body_len`` bytes needs (at least 1)."""
    return max(1, -(-body_len // MAX_FRAGMENT_PAYLOAD))


def fragment_payload_len(body_len: int, index: int) -> int:
    """Payload bytes carried by fragment ``index`` of a ``body_len``-byte body."""
    start = index * MAX_FRAGMENT_PAYLOAD
    return max(0, min(MAX_FRAGMENT_PAYLOAD, body_len - start))


@dataclass(frozen=True)
class Header:
    """A parsed, internally consistent header."""

    kind: Kind
    sender: int
    counter: int
    fragment_index: int = 0
    fragment_count: int = 1
    body_len: int = 0

    @property
    def payload_len(self) -> int:
        """Payload bytes this datagram carries after the header."""
        return fragment_payload_len(self.body_len, self.fragment_index)

    @property
    def base_counter(self) -> int:
        """Counter of fragment 0 of this message."""
        return self.counter - self.fragment_index

    def emit(self) -> bytes:
        """The 16 header bytes."""
        return _LAYOUT.pack(
            MAGIC,
            VERSION,
            int(self.kind),
            self.sender,
            self.counter,
            self.fragment_index,
            self.fragment_count,
            self.body_len,
        )

    @classmethod
    def parse(cls, data: bytes) -> "Header":
        """Checks, in order, magic, version, kind and the fragment fields of the header at
        the start of ``data`` (a Hello is one fragment, section 10 step 6); raises
        :class:`LinkError`. The MAC is not checked here."""
        if len(data) < HEADER_LEN:
            raise LinkError(DropReason.Truncated, "header truncated")
        magic, version, kind, sender, counter, index, count, body_len = _LAYOUT.unpack_from(data)
        if magic != MAGIC:
            raise LinkError(DropReason.BadMagic, f"magic 0x{magic:02x}")
        if version != VERSION:
            raise LinkError(DropReason.BadVersion, f"version {version}")
        if kind not in Kind._value2member_map_:
            raise LinkError(DropReason.UnknownKind, f"kind {kind}")
        consistent = (
            1 <= count <= MAX_FRAGMENTS
            and index < count
            and body_len <= MAX_BODY
            and fragment_count_for(body_len) == count
            and counter >= index
            and (kind != Kind.HELLO or count == 1)
        )
        if not consistent:
            raise LinkError(
                DropReason.BadFragment,
                f"fragment {index} of {count}, body {body_len}, counter {counter}",
            )
        return cls(Kind(kind), sender, counter, index, count, body_len)
