"""The receiver's checks, in the order of section 10, and its counters."""

from __future__ import annotations

import random
import struct
import unittest

import numpy as np

from seam_client import (
    Chunk,
    DropReason,
    Hello,
    InferenceRequest,
    LinkError,
    Method,
    Telemetry,
    TimeSyncRequest,
    encode_datagrams,
)
from seam_client.constants import HEADER_LEN
from seam_client.mac import mac

from .support import KEY, chunk, receiver, request, sender


def resign(d: bytes) -> bytes:
    """``d`` with its MAC recomputed over the (modified) header and payload."""
    return d[:-16] + mac(KEY, d[:-16])


class CheckOrder(unittest.TestCase):
    def reason(self, r, d: bytes) -> LinkError:
        with self.assertRaises(LinkError) as cm:
            r.receive(0, d)
        return cm.exception

    def test_lengths(self) -> None:
        r = receiver()
        d = sender().encode(TimeSyncRequest(1))[0]
        self.assertEqual(self.reason(r, d[:31]).reason, DropReason.Truncated)
        self.assertEqual(self.reason(r, b"").reason, DropReason.Truncated)
        self.assertEqual(self.reason(r, bytes(1473)).reason, DropReason.Oversized)
        # Length checks come before the magic byte.
        self.assertEqual(self.reason(r, b"\x00" * 31).reason, DropReason.Truncated)
        self.assertEqual(self.reason(r, d[:-1]).reason, DropReason.Truncated)  # short of header's length
        self.assertEqual(self.reason(r, d + b"\x00").reason, DropReason.Oversized)

    def test_header_before_mac(self) -> None:
        r = receiver()
        d = bytearray(sender().encode(TimeSyncRequest(1))[0])
        d[1] = 1
        e = self.reason(r, bytes(d))
        self.assertEqual(e.reason, DropReason.BadVersion)
        self.assertFalse(e.authenticated)
        d[1], d[2] = 2, 42
        self.assertEqual(self.reason(r, bytes(d)).reason, DropReason.UnknownKind)
        # Wrong version with a valid MAC is still BadVersion.
        d[2] = 4
        d[1] = 7
        self.assertEqual(self.reason(r, resign(bytes(d))).reason, DropReason.BadVersion)

    def test_body_checks_after_mac(self) -> None:
        r = receiver()
        s = sender(2, 1)
        cases = [
            (Chunk(1, 0, 3, 4, np.zeros(12)), DropReason.WrongShape),
            (Chunk(1, 0, 2, 4, np.zeros(7)), DropReason.WrongShape),
            (Chunk(1, 0, 2, 4, [0, 0, 0, float("nan"), 0, 0, 0, 0]), DropReason.NonFinite),
            (Chunk(1, 0, 2, 4, [0, 0, 0, float("inf"), 0, 0, 0, 0]), DropReason.NonFinite),
            (Hello(2, 2, 4, 5, 100_000, 4_000), DropReason.WrongShape),
            (Hello(2, 2, 4, 1, 100_000, 3_000), DropReason.OutOfLimits),
            (Hello(2, 2, 4, 1, 100_000, 0), DropReason.OutOfLimits),
            (Telemetry(1, 8, float("nan"), 1.0, 0.0, 0), DropReason.NonFinite),
        ]
        for msg, want in cases:
            with self.subTest(msg=msg):
                e = self.reason(r, s.encode(msg)[0])
                self.assertEqual(e.reason, want)
                self.assertTrue(e.authenticated)
        # A chunk's request id is reported for the Reject.
        e = self.reason(r, s.encode(Chunk(99, 0, 2, 4, np.full(8, np.nan)))[0])
        self.assertEqual((e.reason, e.request_id), (DropReason.NonFinite, 99))

    def test_malformed_body_with_valid_mac(self) -> None:
        r = receiver()
        d = bytearray(sender(2, 5).encode(TimeSyncRequest(1))[0])
        d[HEADER_LEN] = 0x80  # unterminated varint
        e = self.reason(r, resign(bytes(d)))
        self.assertEqual(e.reason, DropReason.Malformed)
        self.assertEqual(e.counter, 5)

    def test_request_shape_and_limits(self) -> None:
        lim = receiver(2, 4, lower=[-1, -2], upper=[1, 2], margin=0.1)
        s = sender(1, 1)
        lim.receive(0, s.encode(request())[0])
        bad = [
            (InferenceRequest(1, 0, 1, 1, 4, Method.Sync, [0, 0, 0]), DropReason.WrongShape),  # 3 DoF
            (InferenceRequest(1, 0, 5, 1, 4, Method.Sync, [0, 0]), DropReason.WrongShape),  # d_est > h
            (InferenceRequest(1, 0, 1, 0, 4, Method.Sync, [0, 0]), DropReason.WrongShape),  # s = 0
            (InferenceRequest(1, 0, 1, 1, 4, Method.Sync, [0, 0], [0] * 8, [1] * 4), DropReason.WrongShape),  # p 4 > h−s
            (InferenceRequest(1, 0, 1, 1, 4, Method.Sync, [0, 0], [0] * 3, [1] * 4), DropReason.WrongShape),
            (InferenceRequest(1, 0, 1, 1, 4, Method.Sync, [0, 0], [0] * 2, []), DropReason.WrongShape),
            (InferenceRequest(1, 0, 1, 1, 4, Method.Sync, [1.11, 0]), DropReason.OutOfLimits),
            (InferenceRequest(1, 0, 1, 1, 4, Method.Sync, [0, 0], [0, 2.2], [1] * 4), DropReason.OutOfLimits),
            (InferenceRequest(1, 0, 1, 1, 4, Method.Sync, [0, 0], [], [1, 1, 1, 1.5]), DropReason.OutOfLimits),
            (InferenceRequest(1, 0, 1, 1, 4, Method.Sync, [0, 0], [], [1, 1, 1, -0.0001]), DropReason.OutOfLimits),
        ]
        for msg, want in bad:
            with self.subTest(msg=msg):
                self.assertEqual(self.reason(lim, s.encode(msg)[0]).reason, want)
        # Inside the margin passes; empty weights with an empty plan pass.
        lim.receive(0, s.encode(InferenceRequest(1, 0, 1, 1, 4, Method.Sync, [1.1, -2.1]))[0])
        lim.receive(0, s.encode(InferenceRequest(1, 0, 1, 1, 4, Method.Sync, [0, 0], [], [1, 1, 1, 1]))[0])
        self.assertEqual(lim.counters.messages, 3)

    def test_counters_add_up_under_random_input(self) -> None:
        rng = random.Random(7)
        r = receiver()
        s = sender(2, 1)
        legit = [s.encode(chunk(fill=rng.uniform(-1, 1)))[0] for _ in range(200)]
        sent = 0
        accepted = 0
        for d in legit:
            r.receive(0, d)
            accepted += 1
            for _ in range(20):
                m = bytearray(d)
                op = rng.randrange(4)
                if op == 0:
                    m[rng.randrange(len(m))] ^= 1 << rng.randrange(8)
                elif op == 1:
                    m = m[: rng.randrange(len(m))]
                elif op == 2:
                    m += bytes(rng.randrange(1, 1500))
                else:
                    m = bytearray(rng.randbytes(rng.randrange(0, 1500)))
                sent += 1
                with self.assertRaises(LinkError):
                    r.receive(0, bytes(m))
        self.assertEqual(r.counters.messages, accepted)
        self.assertEqual(r.counters.total_dropped(), sent)
        self.assertEqual(r.counters.datagrams_seen, sent + accepted)

    def test_fragment_counter_below_index(self) -> None:
        # counter < index is BadFragment even with a valid MAC (no base underflow).
        c = Chunk(1, 0, 20, 24, np.zeros(480))
        d = bytearray(encode_datagrams(KEY, c, 2, 0)[1])
        struct.pack_into("<Q", d, 4, 0)
        with self.assertRaises(LinkError) as cm:
            receiver(20, 24).receive(0, resign(bytes(d)))
        self.assertEqual(cm.exception.reason, DropReason.BadFragment)


if __name__ == "__main__":
    unittest.main()
