"""The client against a Python controller peer over loopback UDP and a socket pair."""

from __future__ import annotations

import os
import socket
import threading
import unittest

import numpy as np

from seam_client import (
    Chunk,
    Hello,
    Client,
    DropReason,
    Reject,
    RejectReason,
    RobotShape,
    RunState,
    Receiver,
    LinkConfig,
    Sender,
    StreamTransport,
    TimeSyncReply,
    TimeSyncRequest,
    monotonic_us,
    serve,
)
from seam_client.mac import load_key

from .fake_controller import OFFSET_US, FakeController

KEY = bytes(range(100, 132))


class OverUdp(unittest.TestCase):
    def setUp(self) -> None:
        self.ctl = FakeController(KEY)
        self.client = Client(self.ctl.addr, KEY, bind=("127.0.0.1", 0))

    def tearDown(self) -> None:
        self.client.close()
        self.ctl.close()

    def test_connect_syncs_to_controller_time(self) -> None:
        ok = self.client.connect(sync_samples=16)
        self.assertEqual(ok, 16)
        self.assertTrue(self.ctl.wait_for(lambda: len(self.ctl.hellos) == 1))
        self.assertEqual(self.ctl.hellos[0], RobotShape().hello())
        err = self.client.controller_time_us() - self.ctl.now()
        self.assertLess(abs(err), 2_000, f"offset error {err} µs")
        self.assertEqual(self.client.stats.sync_replies, 16)
        self.assertTrue(all(s.delay_us >= 0 for s in self.client.sync_samples()))

    def test_peer_hello_kept(self) -> None:
        self.client.connect(sync_samples=2)
        self.assertEqual(self.client.peer_hello, RobotShape().hello())

    def test_refused_hello_raises(self) -> None:
        wrong = Client(self.ctl.addr, KEY, bind=("127.0.0.1", 0), shape=RobotShape(dof=7), counter_start=1)
        try:
            with self.assertRaises(ConnectionError):
                wrong.connect(sync_samples=2)
        finally:
            wrong.close()

    def test_pipelined_sync_requests(self) -> None:
        self.client.connect(sync_samples=1)
        t1s = [self.client.send_sync_request() for _ in range(5)]
        samples = [self.client.wait_sync(t1, timeout=2.0) for t1 in t1s]
        self.assertEqual([s.t1_us for s in samples], t1s)
        self.assertIsNone(self.client.wait_sync(12345, timeout=0.05))  # never sent
        self.assertEqual(self.client.stats.sync_unmatched, 0)

    def test_unsynced_time_raises(self) -> None:
        with self.assertRaises(RuntimeError):
            self.client.controller_time_us()

    def test_request_to_chunk(self) -> None:
        self.client.connect(sync_samples=4)
        sent = self.ctl.request(17)
        req = self.client.recv_request(timeout=2.0)
        assert req is not None
        self.assertEqual((req.request_id, req.t_obs_us, req.d_est, req.s, req.h), (17, sent.t_obs_us, 8, 4, 24))
        self.assertEqual(req.state.shape, (20,))
        self.assertEqual(req.plan.shape, (3, 20))
        self.assertEqual(req.weights.shape, (24,))
        np.testing.assert_array_equal(req.plan[2], sent.state)
        self.assertGreater(req.age_us, 0)
        frames = req.hold_chunk() + np.linspace(0, 0.01, 24, dtype=np.float32)[:, None]
        counters = self.client.send_chunk(req.request_id, req.t_obs_us, frames)
        self.assertEqual(len(counters), 2)
        self.assertTrue(self.ctl.wait_for(lambda: len(self.ctl.chunks) == 1))
        got, _ = self.ctl.chunks[0]
        self.assertEqual(got, Chunk.from_frames(17, sent.t_obs_us, frames))

    def test_send_chunk_checks_shape_and_values(self) -> None:
        with self.assertRaises(ValueError):
            self.client.send_chunk(1, 0, np.zeros((24, 19)))
        bad = np.zeros((24, 20))
        bad[3, 4] = np.nan
        with self.assertRaises(ValueError):
            self.client.send_chunk(1, 0, bad)
        self.assertEqual(self.client.stats.datagrams_sent, 0)

    def test_reject_is_attributed_to_our_chunk(self) -> None:
        self.client.connect(sync_samples=2)
        self.ctl.request(5)
        req = self.client.recv_request(timeout=2.0)
        counters = self.client.send_chunk(req.request_id, req.t_obs_us, req.hold_chunk())
        self.assertTrue(self.ctl.wait_for(lambda: len(self.ctl.chunks) == 1))
        self.ctl.send(Reject(RejectReason.Stale, counters[-1], 5))
        seen = []
        self.client.on_reject = seen.append
        self.client.poll(0.5)
        self.assertEqual(len(seen), 1)
        self.assertEqual((seen[0].reason, seen[0].ours, seen[0].request_id), (RejectReason.Stale, 5, 5))
        self.assertEqual(self.client.stats.rejects_received, {RejectReason.Stale: 1})
        self.assertEqual(len(self.client.take_rejects()), 1)
        self.assertEqual(self.client.take_rejects(), [])

    def test_status_and_latest_request(self) -> None:
        self.client.connect(sync_samples=2)
        for rid in (1, 2, 3):
            self.ctl.request(rid)
        self.ctl.status(7)
        st = self.client.wait_status(2.0)
        self.assertEqual((st.state, st.counters.chunks_executed), (RunState.Running, 7))
        req = self.client.recv_request(timeout=1.0, latest=True)
        self.assertEqual(req.request_id, 3)
        self.assertEqual(self.client.stats.requests_superseded, 2)
        self.assertIsNone(self.client.recv_request(timeout=0.05))

    def test_garbage_and_authenticated_bad_input(self) -> None:
        self.client.connect(sync_samples=2)
        self.ctl.send_raw(os.urandom(100))  # unauthenticated: dropped silently
        bad = self.ctl.sender.encode(Chunk(1, 0, 3, 3, np.zeros(9)))  # wrong shape, valid MAC
        for d in bad:
            self.ctl.send_raw(d)
        for d in bad:  # replay: Duplicate, answered but rate-limited
            self.ctl.send_raw(d)
        self.client.poll(0.3)
        c = self.client.receiver.counters
        self.assertEqual(c.dropped[DropReason.WrongShape], 1)
        self.assertEqual(c.dropped[DropReason.Duplicate], 1)
        self.assertEqual(c.total_dropped(), 3)
        self.assertEqual(self.client.stats.rejects_sent, 2)  # WrongShape and Duplicate, not the garbage
        self.assertTrue(self.ctl.wait_for(lambda: len(self.ctl.rejects) == 2))
        self.assertEqual({r.reason for r in self.ctl.rejects}, {RejectReason.WrongShape, RejectReason.Duplicate})

    def test_serve_answers_every_request(self) -> None:
        self.client.connect(sync_samples=2)
        n = 10

        def feed() -> None:
            for rid in range(1, n + 1):
                self.ctl.request(rid)
                threading.Event().wait(0.02)

        t = threading.Thread(target=feed)
        t.start()
        stats = serve(self.client, lambda r: r.hold_chunk() * 0.5, max_requests=n, duration_s=5.0, resync_interval_s=0.05)
        t.join()
        self.assertEqual((stats.requests, stats.chunks_sent, stats.policy_errors), (n, n, 0))
        self.assertTrue(self.ctl.wait_for(lambda: len(self.ctl.chunks) == n))
        self.assertEqual([c.request_id for c, _ in self.ctl.chunks], list(range(1, n + 1)))
        self.assertGreater(self.client.stats.sync_replies, 2)

    def test_serve_counts_policy_errors(self) -> None:
        self.client.connect(sync_samples=1)
        self.ctl.request(1)
        stats = serve(self.client, lambda r: np.zeros((2, 2)), max_requests=1, duration_s=2.0)
        self.assertEqual((stats.requests, stats.chunks_sent, stats.policy_errors), (1, 0, 1))


class KeyFiles(unittest.TestCase):
    def test_key_file_forms(self) -> None:
        import tempfile

        with tempfile.NamedTemporaryFile("w", suffix=".key", delete=False) as f:
            f.write("  " + KEY.hex() + "\n\n")
        try:
            self.assertEqual(load_key(f.name), KEY)
        finally:
            os.unlink(f.name)
        with self.assertRaises(ValueError):
            load_key(b"short")
        from seam_client.mac import parse_key_text

        self.assertEqual(parse_key_text(KEY.hex().upper()), KEY)
        with self.assertRaises(ValueError):  # 62 digits and two spaces: 64 characters
            parse_key_text(KEY.hex()[:30] + "  " + KEY.hex()[32:])
        with tempfile.NamedTemporaryFile("w", delete=False) as f:
            f.write("zz" * 32)
        try:
            with self.assertRaises(ValueError):
                load_key(f.name)
        finally:
            os.unlink(f.name)


class OverStream(unittest.TestCase):
    def test_sync_and_chunk_over_a_socket_pair(self) -> None:
        a, b = socket.socketpair()
        client = Client(("stream", 0), KEY, transport=StreamTransport.from_fd(a.fileno()), shape=RobotShape(dof=2, h=4, s=1))
        ctl_rx = Receiver(KEY, LinkConfig(2, 4))
        ctl_tx = Sender(KEY, 0, 1)
        ctl = StreamTransport.from_fd(b.fileno())
        got = []
        done = threading.Event()

        def controller() -> None:
            while not done.is_set():
                d = ctl.recv(0.05)
                if d is None:
                    continue
                m = ctl_rx.receive(monotonic_us(), d)
                if m is None:
                    continue
                if isinstance(m.message, TimeSyncRequest):
                    now = monotonic_us() + OFFSET_US
                    ctl.send(ctl_tx.encode(TimeSyncReply(m.message.t1_us, now, now))[0])
                elif isinstance(m.message, Hello):
                    got.append(m.message)
                    ctl.send(ctl_tx.encode(m.message)[0])
                else:
                    got.append(m.message)

        t = threading.Thread(target=controller, daemon=True)
        t.start()
        try:
            self.assertEqual(client.connect(sync_samples=5), 5)
            self.assertLess(abs(client.controller_time_us() - (monotonic_us() + OFFSET_US)), 5_000)
            client.send_chunk(3, 10, np.ones((4, 2)))
            deadline = monotonic_us() + 2_000_000
            while len(got) < 2 and monotonic_us() < deadline:
                threading.Event().wait(0.01)
            self.assertEqual([type(m).__name__ for m in got], ["Hello", "Chunk"])
            self.assertEqual(client.peer_hello, RobotShape(dof=2, h=4, s=1).hello())
            self.assertEqual(got[1], Chunk.from_frames(3, 10, np.ones((4, 2))))
        finally:
            done.set()
            t.join(1.0)
            a.close()
            b.close()


if __name__ == "__main__":
    unittest.main()
