"""postcard primitives: varints, zigzag, f32, lists, enums, trailing bytes."""

from __future__ import annotations

import struct
import unittest

import numpy as np

from seam_client import Kind, decode_body
from seam_client.postcard import BodyDecodeError, Reader, Writer, encode_varint, unzigzag, zigzag


class Varints(unittest.TestCase):
    def test_documented_examples(self) -> None:
        self.assertEqual(encode_varint(100_000).hex(), "a08d06")
        self.assertEqual(encode_varint(4000).hex(), "a01f")
        self.assertEqual(encode_varint(1_000_000).hex(), "c0843d")
        self.assertEqual(encode_varint(0).hex(), "00")
        self.assertEqual(encode_varint(127).hex(), "7f")
        self.assertEqual(encode_varint(128).hex(), "8001")

    def test_round_trip_widths(self) -> None:
        for bits in (16, 32, 64):
            for v in (0, 1, 127, 128, 300, (1 << bits) - 1, (1 << (bits - 1))):
                w = Writer()
                w.uint(v, bits)
                r = Reader(w.bytes())
                self.assertEqual(r.uint(bits), v)
                r.finish()
        self.assertEqual(len(encode_varint((1 << 16) - 1)), 3)
        self.assertEqual(len(encode_varint((1 << 32) - 1)), 5)
        self.assertEqual(len(encode_varint((1 << 64) - 1)), 10)

    def test_too_wide_or_too_long(self) -> None:
        # u32: 5 bytes at most, and the fifth carries 4 bits at most.
        self.assertEqual(Reader(bytes.fromhex("ffffffff0f")).uint(32), 0xFFFFFFFF)
        with self.assertRaises(BodyDecodeError):
            Reader(bytes.fromhex("ffffffff1f")).uint(32)
        with self.assertRaises(BodyDecodeError):
            Reader(bytes.fromhex("ffffffff8f01")).uint(32)
        # u16: 3 bytes, the third carries 2 bits.
        self.assertEqual(Reader(bytes.fromhex("ffff03")).uint(16), 0xFFFF)
        with self.assertRaises(BodyDecodeError):
            Reader(bytes.fromhex("ffff04")).uint(16)
        # u64: 10 bytes, the tenth carries 1 bit.
        self.assertEqual(Reader(bytes.fromhex("ffffffffffffffffff01")).uint(64), (1 << 64) - 1)
        with self.assertRaises(BodyDecodeError):
            Reader(bytes.fromhex("ffffffffffffffffff02")).uint(64)
        with self.assertRaises(BodyDecodeError):
            Reader(bytes.fromhex("80")).uint(64)  # truncated
        with self.assertRaises(ValueError):
            Writer().uint(1 << 32, 32)

    def test_non_minimal_varint_is_accepted_like_postcard(self) -> None:
        # postcard 1.x does not require the shortest form; 0 as 80 00 decodes.
        self.assertEqual(Reader(bytes.fromhex("8000")).uint(32), 0)


class Zigzag(unittest.TestCase):
    def test_mapping(self) -> None:
        for n, z in ((0, 0), (-1, 1), (1, 2), (-2, 3), (2, 4), (-(1 << 63), (1 << 64) - 1), ((1 << 63) - 1, (1 << 64) - 2)):
            self.assertEqual(zigzag(n), z)
            self.assertEqual(unzigzag(z), n)
        self.assertEqual(zigzag(-1, 16), 1)
        with self.assertRaises(ValueError):
            zigzag(1 << 15, 16)

    def test_signed_round_trip(self) -> None:
        for bits in (16, 32, 64):
            for v in (0, -1, 1, -(1 << (bits - 1)), (1 << (bits - 1)) - 1, -300):
                w = Writer()
                w.sint(v, bits)
                self.assertEqual(Reader(w.bytes()).sint(bits), v)


class Floats(unittest.TestCase):
    def test_documented_examples(self) -> None:
        w = Writer()
        w.f32(1.0)
        w.f32(-0.5)
        self.assertEqual(w.bytes().hex(), "0000803f000000bf")

    def test_list_keeps_bit_patterns(self) -> None:
        raw = struct.pack("<4I", 0x7FC00001, 0xFF800000, 0x80000000, 0x00000001)  # NaN payload, -inf, -0, denormal
        vals = np.frombuffer(raw, np.float32)
        w = Writer()
        w.f32_list(vals, 8)
        self.assertEqual(w.bytes(), b"\x04" + raw)
        back = Reader(w.bytes()).f32_list(8)
        self.assertEqual(back.tobytes(), raw)

    def test_list_capacity(self) -> None:
        with self.assertRaises(BodyDecodeError):
            Reader(b"\x03" + bytes(12)).f32_list(2)
        with self.assertRaises(BodyDecodeError):
            Reader(b"\x02" + bytes(7)).f32_list(2)
        with self.assertRaises(ValueError):
            Writer().f32_list(np.zeros(3), 2)


class Bodies(unittest.TestCase):
    def test_trailing_and_truncated(self) -> None:
        with self.assertRaises(BodyDecodeError):
            decode_body(Kind.TIME_SYNC_REQUEST, bytes([0x05, 0x00]))
        with self.assertRaises(BodyDecodeError):
            decode_body(Kind.TIME_SYNC_REQUEST, bytes([0x85]))
        with self.assertRaises(BodyDecodeError):  # RunState index 9 unknown
            decode_body(Kind.STATUS, bytes([0x09, 0, 0, 0, 0, 0]))
        with self.assertRaises(BodyDecodeError):  # u32 wider than 32 bits
            decode_body(Kind.HELLO, bytes([1, 2, 4, 1, 0xFF, 0xFF, 0xFF, 0xFF, 0x7F, 0xA0, 0x1F]))
        with self.assertRaises(BodyDecodeError):  # state list longer than MAX_DOF
            decode_body(Kind.INFERENCE_REQUEST, bytes([0, 0, 0, 0, 0, 0, 33]))
        with self.assertRaises(BodyDecodeError):  # Method index 6
            decode_body(Kind.INFERENCE_REQUEST, bytes([0, 0, 0, 0, 0, 6, 0, 0, 0]))
        with self.assertRaises(BodyDecodeError):  # RejectReason 18
            decode_body(Kind.REJECT, bytes([18, 0, 0]))
        with self.assertRaises(BodyDecodeError):
            decode_body(Kind.CHUNK, b"")

    def test_status_v2_layout(self) -> None:
        from seam_client import RunState, Status, StatusCounters

        dropped = list(range(18))
        dropped[17] = 300
        st = Status(RunState.Holding, 1_000_000, StatusCounters(*range(1, 19), dropped=dropped))
        self.assertEqual((st.counters.chunks_stale, st.counters.chunks_skipped, st.counters.chunks_rejected), (4, 5, 6))
        body = st.encode()
        # state, t_us (3-byte varint), 18 one-byte counters, then 18 varints with no count.
        expected = bytes([2]) + bytes.fromhex("c0843d") + bytes(range(1, 19)) + bytes(range(17)) + bytes.fromhex("ac02")
        self.assertEqual(body, expected)
        self.assertEqual(decode_body(Kind.STATUS, body), st)
        self.assertEqual(st.counters.dropped_for(17), 300)
        with self.assertRaises(BodyDecodeError):
            decode_body(Kind.STATUS, body[:-1])
        with self.assertRaises(ValueError):
            StatusCounters(dropped=[0] * 17)

    def test_rust_unit_vectors(self) -> None:
        # The reference crate's message tests.
        from seam_client import InferenceRequest, Method, TimeSyncReply

        self.assertEqual(TimeSyncReply(1, 300, 0).encode(), bytes([0x01, 0xAC, 0x02, 0x00]))
        m = InferenceRequest(7, 128, 1, 1, 2, Method.Train, [1.0, -0.5], [1.0, -0.5], [1.0, 0.0])
        expected = bytes.fromhex("07800101010205" "020000803f000000bf" "020000803f000000bf" "020000803f00000000")
        self.assertEqual(m.encode(), expected)
        self.assertEqual(decode_body(Kind.INFERENCE_REQUEST, expected), m)


if __name__ == "__main__":
    unittest.main()
