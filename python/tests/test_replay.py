"""The replay window and its interaction with the MAC."""

from __future__ import annotations

import unittest

from seam_client import DropReason, LinkError, TimeSyncRequest
from seam_client.replay import ReplayTable, ReplayWindow

from .support import SESSION_C2P, receiver, sender


class Window(unittest.TestCase):
    def reason(self, w: ReplayWindow, c: int) -> DropReason:
        with self.assertRaises(LinkError) as cm:
            w.accept(c)
        return cm.exception.reason

    def test_reordering_within_window(self) -> None:
        w = ReplayWindow()
        for c in (10, 12, 11, 9, 73):
            w.accept(c)
        self.assertEqual(w.highest, 73)
        # 73 − 63 = 10 is the oldest in the window, seen; 9 fell out.
        self.assertEqual(self.reason(w, 10), DropReason.Duplicate)
        self.assertEqual(self.reason(w, 9), DropReason.TooOld)
        w.accept(72)
        self.assertEqual(self.reason(w, 72), DropReason.Duplicate)
        self.assertEqual(self.reason(w, 73), DropReason.Duplicate)
        w.accept(14)  # unseen, inside the window

    def test_large_jump_clears_window(self) -> None:
        w = ReplayWindow()
        w.accept(0)
        self.assertEqual(self.reason(w, 0), DropReason.Duplicate)
        w.accept(1000)
        w.accept(999)
        self.assertEqual(self.reason(w, 1), DropReason.TooOld)
        w.accept((1 << 64) - 1)
        self.assertEqual(self.reason(w, (1 << 64) - 1), DropReason.Duplicate)

    def test_shift_exactly_window(self) -> None:
        w = ReplayWindow()
        w.accept(100)
        w.accept(164)  # shift 64 clears the bitmap
        self.assertEqual(self.reason(w, 100), DropReason.TooOld)
        w.accept(101)  # age 63: inside, unseen
        self.assertEqual(self.reason(w, 101), DropReason.Duplicate)

    def test_table_senders(self) -> None:
        t = ReplayTable(2)
        t.accept(1, 5)
        t.accept(2, 5)
        with self.assertRaises(LinkError) as cm:
            t.accept(3, 5)
        self.assertEqual(cm.exception.reason, DropReason.TooManySenders)
        self.assertIsNone(t.highest(3))
        t.accept(2, 6)  # the senders already known go on
        self.assertEqual(t.highest(2), 6)


class WithMac(unittest.TestCase):
    def test_forged_datagram_does_not_move_the_window(self) -> None:
        r = receiver()
        s = sender(1, 1000)
        good = s.encode(TimeSyncRequest(1))[0]
        forged = bytearray(sender(1, 5000).encode(TimeSyncRequest(1))[0])
        forged[-1] ^= 1
        with self.assertRaises(LinkError) as cm:
            r.receive(0, bytes(forged))
        self.assertEqual(cm.exception.reason, DropReason.BadMac)
        self.assertFalse(cm.exception.authenticated)
        self.assertIsNone(r.replay.highest(1))
        r.receive(0, good)
        self.assertEqual(r.replay.highest(1), 1000)

    def test_replay_of_legit_datagram(self) -> None:
        r = receiver()
        s = sender(1, 1)
        datagrams = [s.encode(TimeSyncRequest(i))[0] for i in range(100)]
        for d in datagrams:
            r.receive(0, d)
        reasons = []
        for d in datagrams:
            with self.assertRaises(LinkError) as cm:
                r.receive(0, d)
            self.assertTrue(cm.exception.authenticated)
            reasons.append(cm.exception.reason)
        self.assertEqual(reasons.count(DropReason.TooOld), 36)
        self.assertEqual(reasons.count(DropReason.Duplicate), 64)
        self.assertEqual(r.counters.dropped[DropReason.Duplicate], 64)
        self.assertEqual(r.counters.dropped[DropReason.TooOld], 36)
        self.assertEqual(r.counters.messages, 100)

    def test_a_new_session_starts_every_window_afresh(self) -> None:
        # Counters restart at 1 with every session's keys (section 5).
        r = receiver()
        s = sender(0, 1)
        for i in range(3):
            r.receive(0, s.encode(TimeSyncRequest(i))[0])
        self.assertEqual(r.replay.highest(0), 3)
        r.open(SESSION_C2P)  # (a new session has a new key; the windows restart regardless)
        self.assertIsNone(r.replay.highest(0))
        r.receive(0, sender(0, 1).encode(TimeSyncRequest(9))[0])
        self.assertEqual(r.replay.highest(0), 1)

    def test_counter_consumed_even_if_body_fails(self) -> None:
        from seam_client import Chunk

        r = receiver()
        s = sender(2, 50)
        bad = s.encode(Chunk(1, 0, 2, 3, [0.0] * 6))[0]  # h 3 ≠ 4: WrongShape after the window
        with self.assertRaises(LinkError) as cm:
            r.receive(0, bad)
        self.assertEqual(cm.exception.reason, DropReason.WrongShape)
        with self.assertRaises(LinkError) as cm:
            r.receive(0, bad)
        self.assertEqual(cm.exception.reason, DropReason.Duplicate)

    def test_every_bit_flip_is_refused(self) -> None:
        s = sender(1, 7)
        d = s.encode(TimeSyncRequest(1_000_000))[0]
        seen = set()
        for i in range(len(d) * 8):
            r = receiver()
            flipped = bytearray(d)
            flipped[i // 8] ^= 1 << (i % 8)
            with self.assertRaises(LinkError) as cm:
                r.receive(0, bytes(flipped))
            self.assertFalse(cm.exception.authenticated)
            seen.add(cm.exception.reason)
        self.assertLessEqual(seen, {DropReason.BadMac, DropReason.BadMagic, DropReason.BadVersion, DropReason.UnknownKind,
                                    DropReason.BadFragment, DropReason.Truncated, DropReason.Oversized})
        self.assertIn(DropReason.BadMac, seen)


if __name__ == "__main__":
    unittest.main()
