"""Header parse/emit and the order of its checks."""

from __future__ import annotations

import unittest

from seam_client import DropReason, Header, Kind, LinkError
from seam_client.header import fragment_count_for, fragment_payload_len

# The reference crate's header test bytes: chunk, sender 2, counter 16, fragment 1 of 2, 1952 B.
HEADER_BYTES = bytes([0x53, 0x04, 0x03, 0x02, 0x10, 0, 0, 0, 0, 0, 0, 0, 0x01, 0x02, 0xA0, 0x07])


class HeaderTests(unittest.TestCase):
    def test_parse_and_emit(self) -> None:
        h = Header.parse(HEADER_BYTES)
        self.assertEqual(h, Header(Kind.CHUNK, 2, 16, 1, 2, 1952))
        self.assertEqual(h.payload_len, 1952 - 1440)
        self.assertEqual(h.base_counter, 15)
        self.assertEqual(h.emit(), HEADER_BYTES)

    def reason(self, data: bytes) -> DropReason:
        with self.assertRaises(LinkError) as cm:
            Header.parse(data)
        return cm.exception.reason

    def test_refusals_in_order(self) -> None:
        self.assertEqual(self.reason(HEADER_BYTES[:15]), DropReason.Truncated)
        b = bytearray(HEADER_BYTES)
        b[0], b[1] = 0x54, 1
        self.assertEqual(self.reason(bytes(b)), DropReason.BadMagic)
        b[0] = 0x53
        self.assertEqual(self.reason(bytes(b)), DropReason.BadVersion)  # version 1 is refused
        b[1] = 2
        self.assertEqual(self.reason(bytes(b)), DropReason.BadVersion)  # and version 2
        b[1] = 3
        self.assertEqual(self.reason(bytes(b)), DropReason.BadVersion)  # and version 3
        b[1] = 4
        for kind in (0, 9, 255):
            b[2] = kind
            self.assertEqual(self.reason(bytes(b)), DropReason.UnknownKind)
        b[2] = 3
        b[13] = 3  # three fragments for 1952 bytes: not minimal
        self.assertEqual(self.reason(bytes(b)), DropReason.BadFragment)
        b[13] = 2
        b[12] = 2  # index beyond count
        self.assertEqual(self.reason(bytes(b)), DropReason.BadFragment)

    def test_fragment_field_rules(self) -> None:
        def raw(counter: int, index: int, count: int, body_len: int) -> bytes:
            return Header(Kind.CHUNK, 1, counter, index, count, body_len).emit()

        Header.parse(raw(0, 0, 1, 0))
        Header.parse(raw(3, 3, 4, 5760))
        self.assertEqual(self.reason(raw(3, 0, 5, 5761)), DropReason.BadFragment)  # count > 4
        self.assertEqual(self.reason(raw(3, 0, 4, 5761)), DropReason.BadFragment)  # body > 5760
        self.assertEqual(self.reason(raw(0, 0, 0, 0)), DropReason.BadFragment)  # count 0
        self.assertEqual(self.reason(raw(0, 1, 2, 1441)), DropReason.BadFragment)  # counter < index
        self.assertEqual(self.reason(raw(5, 0, 2, 1440)), DropReason.BadFragment)  # 1440 B needs 1

    def test_a_hello_is_one_fragment(self) -> None:
        # Section 10, step 6: a Hello of two (otherwise consistent) fragments is BadFragment,
        # before the length check of step 7.
        Header.parse(Header(Kind.HELLO, 1, 0, 0, 1, 41).emit())
        for index in (0, 1):
            d = Header(Kind.HELLO, 1, 1, index, 2, 1441).emit()
            self.assertEqual(self.reason(d), DropReason.BadFragment)
            Header.parse(Header(Kind.CHUNK, 1, 1, index, 2, 1441).emit())

    def test_fragment_arithmetic(self) -> None:
        self.assertEqual(fragment_count_for(0), 1)
        self.assertEqual(fragment_count_for(1440), 1)
        self.assertEqual(fragment_count_for(1441), 2)
        self.assertEqual(fragment_count_for(5760), 4)
        self.assertEqual(fragment_payload_len(1441, 0), 1440)
        self.assertEqual(fragment_payload_len(1441, 1), 1)
        self.assertEqual(fragment_payload_len(0, 0), 0)


if __name__ == "__main__":
    unittest.main()
