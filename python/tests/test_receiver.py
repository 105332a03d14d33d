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
    Receiver,
    Telemetry,
    TimeSyncRequest,
    encode_datagrams,
)
from seam_client.constants import CANDIDATES, HEADER_LEN
from seam_client.session import Role, hello_key, session_key

from .support import KEY, NC, NP, SESSION_C2P, SESSION_P2C, chunk, receiver, request, resign, sender


def controller_hello(hello: Hello, key: bytes = hello_key(KEY, Role.CONTROLLER)) -> bytes:
    """``hello`` as the controller sends it: counter 0, hello key c2p."""
    return encode_datagrams(key, hello, 0, 0)[0]


class Keys(unittest.TestCase):
    """Section 4: a Hello under the peer's hello key, everything else under the open
    session's key of the peer's direction (or, at the controller, an offer's)."""

    def reason(self, r, d: bytes) -> DropReason:
        with self.assertRaises(LinkError) as cm:
            r.receive(0, d)
        self.assertFalse(cm.exception.authenticated)
        return cm.exception.reason

    def test_hello_only_under_the_peers_hello_key(self) -> None:
        r = receiver()  # the policy's: verifies what the controller sends
        hello = Hello(3, 2, 4, 1, 100_000, 4_000, NC, NP)
        self.assertEqual(r.receive(0, controller_hello(hello)).message, hello)
        for key in (hello_key(KEY, Role.POLICY), SESSION_C2P, SESSION_P2C, KEY):
            self.assertEqual(self.reason(r, controller_hello(hello, key)), DropReason.BadMac)

    def test_hellos_skip_the_replay_window(self) -> None:
        r = receiver()
        d = controller_hello(Hello(3, 2, 4, 1, 100_000, 4_000, NC, NP))
        for _ in range(3):  # counter 0 every time, never Duplicate
            r.receive(0, d)
        self.assertEqual((r.counters.messages, r.counters.total_dropped()), (3, 0))
        self.assertIsNone(r.replay.highest(0))

    def test_data_only_under_the_session_key_of_the_peers_direction(self) -> None:
        r = receiver()
        r.receive(0, sender(0, 1).encode(TimeSyncRequest(1))[0])
        # Reflected (the policy's own direction), another session, the link key, the hello key.
        other = session_key(KEY, Role.CONTROLLER, NP, bytes(range(0xC0, 0xD0)))
        for key in (SESSION_P2C, other, KEY, hello_key(KEY, Role.CONTROLLER)):
            d = encode_datagrams(key, TimeSyncRequest(2), 0, 2)[0]
            self.assertEqual(self.reason(r, d), DropReason.BadMac)
        self.assertEqual(r.replay.highest(0), 1, "forged datagrams do not move the window")

    def test_no_session_no_data(self) -> None:
        r = receiver()
        r.close()
        self.assertFalse(r.has_session)
        self.assertEqual(self.reason(r, sender(0, 1).encode(TimeSyncRequest(1))[0]), DropReason.BadMac)
        r.receive(0, controller_hello(Hello(3, 2, 4, 1, 100_000, 4_000, NC, NP)))  # Hellos still verify

    def test_the_first_datagram_under_an_offer_opens_its_session(self) -> None:
        # The controller's receiver: it verifies the policy's datagrams.
        r = Receiver(hello_key(KEY, Role.POLICY), receiver().config)
        keys = [session_key(KEY, Role.POLICY, bytes([i + 1]) * 16, NC) for i in range(CANDIDATES)]
        for slot, k in enumerate(keys):
            r.offer(slot, k)
        self.assertFalse(r.has_session)
        with self.assertRaises(LinkError):
            r.receive(0, encode_datagrams(SESSION_C2P, TimeSyncRequest(1), 1, 1)[0])
        self.assertIsNone(r.opened)
        got = r.receive(0, encode_datagrams(keys[2], TimeSyncRequest(1), 1, 1)[0])
        self.assertIsInstance(got.message, TimeSyncRequest)
        self.assertEqual((r.opened, r.session_key, r.offers), (2, keys[2], [None] * CANDIDATES))
        # The other offers were withdrawn; the next datagram opens nothing.
        with self.assertRaises(LinkError):
            r.receive(0, encode_datagrams(keys[1], TimeSyncRequest(2), 1, 2)[0])
        r.receive(0, encode_datagrams(keys[2], TimeSyncRequest(2), 1, 2)[0])
        self.assertIsNone(r.opened)

    def test_a_datagram_opens_its_session_whatever_its_body(self) -> None:
        r = Receiver(hello_key(KEY, Role.POLICY), receiver().config)
        r.offer(0, SESSION_P2C)
        with self.assertRaises(LinkError) as cm:
            r.receive(0, encode_datagrams(SESSION_P2C, Chunk(1, 0, 3, 3, [0.0] * 9), 1, 1)[0])
        self.assertEqual(cm.exception.reason, DropReason.WrongShape)
        self.assertTrue(cm.exception.authenticated)
        self.assertEqual((r.opened, r.session_key), (0, SESSION_P2C))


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
        d[1] = 2  # version 2, re-signed: still BadVersion, no cryptography spent on it
        self.assertEqual(self.reason(r, resign(bytes(d))).reason, DropReason.BadVersion)
        d[1], d[2] = 4, 42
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

    def test_hello_checks_after_mac(self) -> None:
        # A Hello is checked for consistency only (its robot is the handshake's to judge),
        # and its refusals are never authenticated: no Reject answers a Hello.
        r = receiver()
        nonce = bytes(range(1, 17))
        cases = [
            (Hello(3, 2, 4, 5, 100_000, 4_000, nonce), DropReason.WrongShape),  # s > h
            (Hello(3, 0, 4, 1, 100_000, 4_000, nonce), DropReason.WrongShape),  # dof 0
            (Hello(3, 2, 0, 1, 100_000, 4_000, nonce), DropReason.WrongShape),  # h 0
            (Hello(3, 2, 4, 1, 100_000, 3_000, nonce), DropReason.OutOfLimits),  # δ does not divide Δ
            (Hello(3, 2, 4, 1, 100_000, 0, nonce), DropReason.OutOfLimits),
        ]
        for msg, want in cases:
            with self.subTest(msg=msg):
                e = self.reason(r, controller_hello(msg))
                self.assertEqual(e.reason, want)
                self.assertFalse(e.authenticated)
        # Another robot's Hello, another version in the body, a zero nonce: all pass the link.
        for other in (Hello(3, 7, 9, 3, 50_000, 5_000, nonce), Hello(2, 2, 4, 1, 100_000, 4_000), Hello(3, 32, 32, 32, 1, 1)):
            self.assertEqual(r.receive(0, controller_hello(other)).message, other)
        self.assertEqual(r.counters.messages, 3)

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
        d = bytearray(encode_datagrams(SESSION_C2P, c, 2, 0)[1])
        struct.pack_into("<Q", d, 4, 0)
        with self.assertRaises(LinkError) as cm:
            receiver(20, 24).receive(0, resign(bytes(d)))
        self.assertEqual(cm.exception.reason, DropReason.BadFragment)


if __name__ == "__main__":
    unittest.main()
