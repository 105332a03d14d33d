"""COBS framing and the stream decoder."""

from __future__ import annotations

import os
import random
import unittest

from seam_client import FrameDecoder, FrameError, cobs_decode, cobs_encode, encode_frame
from seam_client.constants import MAX_DATAGRAM, MAX_ENCODED


class Cobs(unittest.TestCase):
    def test_documented_example(self) -> None:
        self.assertEqual(encode_frame(bytes.fromhex("11002233")).hex(), "021103223300")

    def test_textbook_examples(self) -> None:
        cases = [
            ("00", "0101"),
            ("0000", "010101"),
            ("001100", "01021101"),
            ("11220033", "0311220233"),
            ("11223344", "0511223344"),
            ("11000000", "02110101 01".replace(" ", "")),
        ]
        for raw, enc in cases:
            self.assertEqual(cobs_encode(bytes.fromhex(raw)).hex(), enc, raw)
            self.assertEqual(cobs_decode(bytes.fromhex(enc)).hex(), raw)
        run254 = bytes(range(1, 255))
        self.assertEqual(cobs_encode(run254), b"\xff" + run254)
        self.assertEqual(cobs_encode(b"\x00" + run254), b"\x01\xff" + run254)
        run255 = bytes(range(1, 256))
        self.assertEqual(cobs_encode(run255), b"\xff" + run255[:254] + b"\x02\xff")
        self.assertEqual(cobs_encode(run254 + b"\x00"), b"\xff" + run254 + b"\x01\x01")
        for raw in (run254, b"\x00" + run254, run255, run254 + b"\x00", run254 * 3):
            self.assertEqual(cobs_decode(cobs_encode(raw)), raw)

    def test_random_round_trips_and_bound(self) -> None:
        rng = random.Random(3)
        for _ in range(500):
            n = rng.randrange(1, MAX_DATAGRAM + 1)
            raw = bytes(rng.choice((0, rng.randrange(256))) for _ in range(n))
            enc = cobs_encode(raw)
            self.assertNotIn(0, enc)
            self.assertLessEqual(len(enc), n + -(-n // 254))
            self.assertEqual(cobs_decode(enc), raw)
        worst = cobs_encode(b"\x01" * MAX_DATAGRAM)
        self.assertEqual(len(worst), MAX_ENCODED)
        self.assertEqual(MAX_ENCODED, 1478)

    def test_invalid(self) -> None:
        for bad in ("", "05112233", "0311", "ff11", "021100"):
            with self.assertRaises(ValueError, msg=bad):
                cobs_decode(bytes.fromhex(bad))


class Stream(unittest.TestCase):
    def test_frames_across_chunks_with_noise(self) -> None:
        dgs = [os.urandom(n) for n in (32, 100, 1472, 40)]
        stream = b"\x17\x99" + b"\x00" + b"".join(b"\x00" + encode_frame(d) for d in dgs) + b"\x00\x00"
        dec = FrameDecoder()
        out = []
        for i in range(0, len(stream), 7):
            out += list(dec.feed(stream[i:i + 7]))
        good = [x for x in out if isinstance(x, bytes)]
        self.assertEqual(good, dgs)
        # The two noise bytes before the first delimiter are one bad frame, or decode to
        # garbage the datagram checks then drop; either way the real frames all come out.
        self.assertLessEqual(len(out) - len(good), 1)

    def test_overlong_resyncs_at_next_delimiter(self) -> None:
        dec = FrameDecoder()
        d = os.urandom(64)
        out = list(dec.feed(b"\x01" * (MAX_ENCODED + 10) + b"\x00" + encode_frame(d)))
        self.assertEqual(out, [FrameError.Overlong, d])
        self.assertEqual(dec.errors[FrameError.Overlong], 1)
        # Exactly MAX_ENCODED bytes is not overlong.
        big = b"\x01" * MAX_DATAGRAM
        self.assertEqual(list(dec.feed(encode_frame(big))), [big])

    def test_bad_encoding_counted(self) -> None:
        dec = FrameDecoder()
        out = list(dec.feed(b"\x05\x11\x00" + encode_frame(b"ok")))
        self.assertEqual(out, [FrameError.BadEncoding, b"ok"])
        self.assertEqual(dec.errors[FrameError.BadEncoding], 1)


if __name__ == "__main__":
    unittest.main()
