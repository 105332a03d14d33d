"""Fragmentation and reassembly: order, loss, timeout, eviction, mismatch."""

from __future__ import annotations

import unittest

import numpy as np

from seam_client import Chunk, DropReason, LinkError, encode_datagrams
from seam_client.fragment import Reassembler
from seam_client.header import Header
from seam_client.constants import Kind

from .support import SESSION_C2P, receiver, sender


def big_chunk(request_id: int = 1, dof: int = 20, h: int = 24) -> Chunk:
    frames = np.arange(dof * h, dtype=np.float32) / 1000
    return Chunk(request_id, 5_000_000, dof, h, frames)


class Fragmentation(unittest.TestCase):
    def test_default_chunk_splits_in_two(self) -> None:
        c = big_chunk()
        body = c.encode()
        # request id 1 B, t_obs 4 B, dof 1, h 1, flags 1, count 2 B, 1,920 B of positions.
        self.assertEqual(len(body), 1930)
        d = sender(2, 10).encode(c)
        self.assertEqual([len(x) for x in d], [1472, 1930 - 1440 + 32])
        self.assertEqual([Header.parse(x).counter for x in d], [10, 11])

    def test_four_fragments_any_order(self) -> None:
        c = Chunk(9, 1, 32, 32, np.linspace(-1, 1, 1024, dtype=np.float32))  # 4,103-byte body
        d = sender(2, 100).encode(c)
        self.assertEqual(len(d), 3)
        c_max_body = 5760
        self.assertLessEqual(len(c.encode()), c_max_body)
        for order in ([2, 0, 1], [1, 2, 0], [0, 2, 1]):
            r = receiver(32, 32)
            got = [r.receive(i, d[k]) for i, k in enumerate(order)]
            self.assertIsNone(got[0])
            self.assertIsNone(got[1])
            self.assertEqual(got[2].message, c)

    def test_body_over_max_refused_on_send(self) -> None:
        # A 32 × 32 request plus plan is the largest; an oversize list cannot be encoded.
        with self.assertRaises(ValueError):
            encode_datagrams(SESSION_C2P, Chunk(1, 1, 32, 33, np.zeros(32 * 33)), 1, 1)

    def test_lost_fragment_times_out_and_next_message_passes(self) -> None:
        r = receiver(20, 24)
        s = sender(2, 10)
        first = s.encode(big_chunk(1))
        self.assertIsNone(r.receive(0, first[0]))  # second fragment lost
        r.poll(50_000)
        self.assertEqual(r.counters.incomplete_dropped, 0)
        r.poll(50_001)
        self.assertEqual(r.counters.incomplete_dropped, 1)
        second = s.encode(big_chunk(2))
        self.assertIsNone(r.receive(60_000, second[0]))
        self.assertEqual(r.receive(60_001, second[1]).message.request_id, 2)
        # The late fragment of the first message starts a new reassembly that also times out.
        self.assertIsNone(r.receive(70_000, first[1]))
        r.poll(200_000)
        self.assertEqual(r.counters.incomplete_dropped, 2)
        self.assertEqual(r.counters.messages, 1)

    def test_eviction_of_the_oldest(self) -> None:
        r = receiver(20, 24)
        s = sender(2, 10)
        msgs = [s.encode(big_chunk(i)) for i in range(3)]
        for t, m in enumerate(msgs):
            self.assertIsNone(r.receive(t, m[0]))
        self.assertEqual(r.counters.incomplete_dropped, 1)  # message 0 evicted by message 2
        self.assertEqual(r.receive(10, msgs[2][1]).message.request_id, 2)
        self.assertEqual(r.receive(11, msgs[1][1]).message.request_id, 1)
        self.assertIsNone(r.receive(12, msgs[0][1]))  # starts afresh, never completes
        r.poll(100_000)
        self.assertEqual(r.counters.incomplete_dropped, 2)

    def test_duplicated_fragment_is_a_replay(self) -> None:
        r = receiver(20, 24)
        d = sender(2, 10).encode(big_chunk())
        r.receive(0, d[0])
        with self.assertRaises(LinkError) as cm:
            r.receive(1, d[0])
        self.assertEqual(cm.exception.reason, DropReason.Duplicate)
        self.assertEqual(r.receive(2, d[1]).message, big_chunk())

    def test_mismatched_fragment(self) -> None:
        reasm = Reassembler(1)
        p = bytes(1440)
        reasm.insert(0, Header(Kind.CHUNK, 1, 10, 0, 2, 2000), p)
        for bad in (Header(Kind.CHUNK, 1, 11, 1, 2, 2001), Header(Kind.INFERENCE_REQUEST, 1, 11, 1, 2, 2000)):
            with self.assertRaises(LinkError) as cm:
                reasm.insert(0, bad, p[: bad.payload_len])
            self.assertEqual(cm.exception.reason, DropReason.FragmentMismatch)

    def test_mismatch_through_the_receiver(self) -> None:
        # Two authenticated fragments with the same (sender, base) but different body
        # lengths: the second is refused as FragmentMismatch and counted.
        r = receiver(20, 24)
        a = encode_datagrams(SESSION_C2P, big_chunk(), 2, 10)
        other = Chunk(1, 5_000_000, 20, 24, np.zeros(480, np.float32))
        other.request_id = 300  # one byte longer body (varint 300 takes 2 bytes)
        b = encode_datagrams(SESSION_C2P, other, 2, 10)
        r.receive(0, a[0])
        with self.assertRaises(LinkError) as cm:
            r.receive(0, b[1])
        self.assertEqual(cm.exception.reason, DropReason.FragmentMismatch)
        self.assertTrue(cm.exception.authenticated)
        self.assertEqual(r.counters.dropped[DropReason.FragmentMismatch], 1)

    def test_a_new_session_empties_the_buffers(self) -> None:
        # Counters restart with every session: a fragment of the old one must not complete
        # a message of the new one (section 5), and is dropped, counted as incomplete.
        r = receiver(20, 24)
        old = sender(2, 10).encode(big_chunk(1))
        self.assertIsNone(r.receive(0, old[0]))
        r.open(SESSION_C2P)
        self.assertEqual((r.reassembly.in_progress(), r.counters.incomplete_dropped), (0, 1))
        self.assertIsNone(r.receive(1, old[0]))  # the replay window started afresh as well
        self.assertEqual(r.receive(2, old[1]).message, big_chunk(1))


if __name__ == "__main__":
    unittest.main()
