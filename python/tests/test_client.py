"""The client against a Python controller peer over loopback UDP and a socket pair: the
handshake of section 13, the session's keys, the session timeout, then requests, chunks,
clock sync and Rejects in the session."""

from __future__ import annotations

import os
import socket
import threading
import time
import unittest

import numpy as np

from seam_client import (
    Chunk,
    Client,
    DropReason,
    Hello,
    HelloRefused,
    NoSession,
    Reject,
    RejectReason,
    RobotShape,
    RunState,
    Status,
    StreamTransport,
    TimeSyncRequest,
    monotonic_us,
    serve,
)
from seam_client.constants import NO_SESSION, Kind
from seam_client.header import Header
from seam_client.mac import load_key, mac
from seam_client.session import Role, session_key

from .fake_controller import OFFSET_US, ControllerPeer, FakeController, kinds

KEY = bytes(range(100, 132))
FAST = dict(hello_period_s=0.1, session_timeout_s=0.5)
"""A client that repeats its Hello every 100 ms and gives a silent session up after 0.5 s."""


def client_for(ctl: FakeController, **kw) -> Client:
    return Client(ctl.addr, KEY, bind=("127.0.0.1", 0), **kw)


class Handshake(unittest.TestCase):
    def setUp(self) -> None:
        self.ctls: list[FakeController] = []
        self.clients: list[Client] = []

    def tearDown(self) -> None:
        for c in self.clients:
            c.close()
        for ctl in self.ctls:
            ctl.close()

    def pair(self, ctl_kw: dict | None = None, **client_kw) -> tuple[FakeController, Client]:
        ctl = FakeController(KEY, **(ctl_kw or {}))
        self.ctls.append(ctl)
        client = client_for(ctl, **client_kw)
        self.clients.append(client)
        return ctl, client

    def test_hello_then_session_opened_by_the_first_time_sync(self) -> None:
        ctl, client = self.pair()
        self.assertFalse(client.has_session)
        self.assertEqual(client.connect(sync_samples=4), 4)
        self.assertTrue(client.has_session)
        self.assertTrue(ctl.wait_for(lambda: len(ctl.hellos) == 1))
        theirs, ours = ctl.hellos[0], client.shape.hello(client.nonce)
        self.assertEqual(theirs, ours)
        self.assertNotEqual(theirs.nonce, NO_SESSION)
        self.assertEqual(theirs.echo, NO_SESSION)
        # The Hello went out under counter 0; the session's first datagram is a
        # TimeSyncRequest with counter 1, and it opened the session at the controller.
        hello_datagram = ctl.peer_state.raw[0][1]
        self.assertEqual(Header.parse(hello_datagram).counter, 0)
        self.assertEqual(ctl.sessions, 1)
        first, counter = ctl.peer_state.first_in_session[0]
        self.assertIsInstance(first, TimeSyncRequest)
        self.assertEqual(counter, 1)
        np_, nc = client.session_nonces
        self.assertEqual(np_, theirs.nonce)
        self.assertEqual(ctl.peer_state.responder.open, (np_, nc))
        self.assertEqual(client.peer_hello, Hello(*ctl.peer_state.hello.shape(), nc, np_))
        self.assertEqual((client.stats.sessions, client.stats.handshakes, client.stats.hellos_sent), (1, 1, 1))

    def test_hello_repeated_with_the_same_nonce_and_nothing_else(self) -> None:
        ctl, client = self.pair({"answer_hellos": False}, **FAST)
        t0 = time.monotonic()
        with self.assertRaises(TimeoutError):
            client.connect(handshake_timeout=0.55)
        self.assertLess(time.monotonic() - t0, 2.0)
        self.assertTrue(ctl.wait_for(lambda: len(ctl.hellos) >= 5))
        raw = list(ctl.peer_state.raw)
        self.assertEqual(set(kinds(raw)), {Kind.HELLO}, "nothing but Hellos before the session")
        self.assertIn(len(raw), (5, 6, 7))
        self.assertEqual({h.nonce for h in ctl.hellos}, {client.nonce})
        self.assertEqual({Header.parse(d).counter for _, d in raw}, {0})
        with self.assertRaises(NoSession):
            client.send_sync_request()
        with self.assertRaises(NoSession):
            client.send_chunk(1, 0, np.zeros((24, 20)))

    def test_nonces_are_random_and_never_zero(self) -> None:
        zero_then_one = iter([NO_SESSION, NO_SESSION, b"\x01" * 16])
        c = Client(("127.0.0.1", 9), KEY, bind=("127.0.0.1", 0), nonce_source=lambda n: next(zero_then_one))
        try:
            self.assertEqual(c.nonce, b"\x01" * 16)
        finally:
            c.close()
        ctl, a = self.pair()
        b = client_for(ctl)
        self.clients.append(b)
        self.assertNotEqual(a.nonce, b.nonce)
        self.assertEqual(len(a.nonce), 16)

    def test_refused_for_another_shape(self) -> None:
        ctl, client = self.pair(shape=RobotShape(dof=7), **FAST)
        with self.assertRaises(HelloRefused) as cm:
            client.connect(sync_samples=2)
        e = cm.exception
        self.assertIsInstance(e, ConnectionError)
        self.assertEqual((e.theirs.dof, e.theirs.h, e.theirs.s, e.theirs.nonce), (20, 24, 4, NO_SESSION))
        self.assertEqual(e.differ, ["dof"])
        self.assertIn("controller protocol 4, dof 20, h 24, s 4, frame period 100000 us, servo period 4000 us", str(e))
        self.assertIn("this policy protocol 4, dof 7", str(e))
        self.assertEqual(ctl.peer_state.refused, {RejectReason.WrongShape: 1})
        self.assertIs(client.refusal, e)
        self.assertEqual(client.stats.hellos_refused, 1)
        # The client stops there: no further Hello.
        sent = client.stats.hellos_sent
        client.poll(0.35)
        self.assertEqual(client.stats.hellos_sent, sent)
        self.assertFalse(client.has_session)
        self.assertEqual(ctl.sessions, 0)

    def test_refused_with_a_zero_nonce_whatever_the_shape(self) -> None:
        ctl, client = self.pair({"refuse_all": True})
        with self.assertRaises(HelloRefused) as cm:
            client.connect()
        self.assertEqual(cm.exception.differ, [])
        self.assertIn("offered no session", str(cm.exception))

    def test_an_answer_to_another_nonce_opens_nothing(self) -> None:
        ctl, client = self.pair({"answer_hellos": False}, **FAST)
        client.start_handshake()
        client.poll(0.05)
        self.assertTrue(ctl.wait_for(lambda: len(ctl.hellos) == 1))
        # Correctly signed, this robot, but echoing another nonce (an old attempt's).
        ctl.send_raw(ctl.peer_state.hello_datagram(os.urandom(16), bytes([7]) * 16))
        client.poll(0.2)
        self.assertFalse(client.has_session)
        self.assertEqual((client.stats.hellos_received, client.stats.hellos_unsolicited), (1, 1))
        self.assertIsNone(client.refusal)
        # A refusal of another attempt says nothing about this one either.
        ctl.send_raw(ctl.peer_state.hello_datagram(NO_SESSION, bytes([7]) * 16))
        client.poll(0.05)
        self.assertIsNone(client.refusal)
        self.assertEqual(client.stats.hellos_unsolicited, 2)
        # The Hello under the policy's own key (a reflection) fails the MAC.
        ctl.send_raw(ctl.peer_state.raw[0][1])
        client.poll(0.05)
        self.assertEqual(client.receiver.counters.dropped[DropReason.BadMac], 1)
        # And the real answer opens the session.
        for to, d in ctl.peer_state.answer(ctl.now(), client.nonce, ctl.last_source):
            ctl.send_raw(d, to)
        deadline = time.monotonic() + 1.0
        while not client.has_session and time.monotonic() < deadline:
            client.poll(0.05)
        self.assertTrue(client.has_session)

    def test_duplicate_answer_changes_nothing(self) -> None:
        ctl, client = self.pair()
        client.connect(sync_samples=1)
        answer = ctl.peer_state.hello_answers[-1]
        before = client.session_nonces
        ctl.send_raw(answer)
        client.poll(0.1)
        self.assertEqual(client.session_nonces, before)
        self.assertEqual((client.stats.sessions, client.stats.hellos_received), (1, 2))
        self.assertIsNotNone(client.sync_once(1.0))

    def test_an_answer_with_another_controller_nonce_opens_that_session(self) -> None:
        # The controller restarted and answered a repeat of the same Hello: the client
        # takes the new session (section 13, step 3).
        ctl, client = self.pair()
        client.connect(sync_samples=1)
        np_, nc1 = client.session_nonces
        ctl.restart()
        for to, d in ctl.peer_state.answer(ctl.now(), np_, ctl.last_source):
            ctl.send_raw(d, to)
        deadline = time.monotonic() + 1.0
        while ctl.sessions == 0 and time.monotonic() < deadline:
            client.poll(0.05)
        self.assertEqual(ctl.sessions, 1)
        np2, nc2 = client.session_nonces
        self.assertEqual(np2, np_)
        self.assertNotEqual(nc2, nc1)
        self.assertEqual(client.stats.sessions, 2)
        self.assertIsNotNone(client.sync_once(1.0))

    def test_reflected_datagrams_fail_the_mac(self) -> None:
        ctl, client = self.pair()
        client.connect(sync_samples=3)
        own = [d for k, d in ctl.peer_state.raw if k != Kind.HELLO]
        self.assertGreaterEqual(len(own), 3)
        accepted = client.receiver.counters.datagrams_accepted
        for d in own:
            ctl.send_raw(d)
        client.poll(0.2)
        self.assertEqual(client.receiver.counters.dropped[DropReason.BadMac], len(own))
        self.assertEqual(client.stats.rejects_sent, 0, "no Reject answers an unauthenticated datagram")
        self.assertLessEqual(client.receiver.counters.datagrams_accepted - accepted, 10)  # Telemetry only

    def test_a_silent_controller_closes_the_session_and_a_restarted_one_opens_another(self) -> None:
        ctl, client = self.pair(**FAST)
        client.connect(sync_samples=2)
        old_np, old_nc = client.session_nonces
        old = ctl.send(Status(RunState.Running, ctl.now()))  # of the old session, kept aside
        client.poll(0.1)
        # Telemetry every 100 ms keeps a session alive well past the timeout.
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            client.poll(0.05)
        self.assertEqual(client.stats.sessions_lost, 0)
        self.assertGreaterEqual(client.stats.telemetry_received, 5)
        with ctl.lock:
            ctl.silent = True
        end = time.monotonic() + 0.7
        while time.monotonic() < end and client.has_session:
            client.poll(0.05)
        self.assertFalse(client.has_session)
        self.assertEqual(client.stats.sessions_lost, 1)
        self.assertNotEqual(client.nonce, old_np, "a new handshake draws a new nonce")
        ctl.restart()
        with ctl.lock:
            ctl.silent = False
        client.connect(sync_samples=2, handshake_timeout=2.0)
        new_np, new_nc = client.session_nonces
        self.assertNotEqual((new_np, new_nc), (old_np, old_nc))
        self.assertEqual((client.stats.sessions, ctl.sessions), (2, 1))
        self.assertEqual(ctl.hellos[-1].nonce, new_np)
        # Datagrams of the old session no longer verify.
        dropped = client.receiver.counters.dropped[DropReason.BadMac]
        for d in old:
            ctl.send_raw(d)
        client.poll(0.1)
        self.assertEqual(client.receiver.counters.dropped[DropReason.BadMac], dropped + len(old))
        # Requests and chunks flow in the new session; counters restarted at 1.
        ctl.request(3)
        req = client.recv_request(timeout=2.0)
        assert req is not None
        counters = client.send_chunk(req.request_id, req.t_obs_us, req.hold_chunk())
        self.assertTrue(ctl.wait_for(lambda: len(ctl.chunks) == 1))
        self.assertEqual(ctl.chunks[0][1], counters[-1])
        self.assertLess(counters[0], 10)


class OverUdp(unittest.TestCase):
    def setUp(self) -> None:
        self.ctl = FakeController(KEY)
        self.client = client_for(self.ctl)

    def tearDown(self) -> None:
        self.client.close()
        self.ctl.close()

    def test_connect_syncs_to_controller_time(self) -> None:
        ok = self.client.connect(sync_samples=16)
        self.assertEqual(ok, 16)
        err = self.client.controller_time_us() - self.ctl.now()
        self.assertLess(abs(err), 2_000, f"offset error {err} µs")
        # The 16 exchanges and the one that opened the session.
        self.assertEqual(self.client.stats.sync_replies, 17)
        self.assertTrue(all(s.delay_us >= 0 for s in self.client.sync_samples()))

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
        got, counter = self.ctl.chunks[0]
        self.assertEqual(got, Chunk.from_frames(17, sent.t_obs_us, frames))
        self.assertEqual(counter, counters[-1])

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
        bad = self.ctl.send(Chunk(1, 0, 3, 3, np.zeros(9)))  # wrong shape, valid MAC
        for d in bad:  # replay: Duplicate, answered but rate-limited
            self.ctl.send_raw(d)
        self.client.poll(0.3)
        c = self.client.receiver.counters
        self.assertEqual(c.dropped[DropReason.WrongShape], 1)
        self.assertEqual(c.dropped[DropReason.Duplicate], 1)
        self.assertEqual(c.total_dropped(), 3)
        self.assertEqual(self.client.stats.rejects_sent, 2)  # WrongShape and Duplicate, not the garbage
        self.assertTrue(self.ctl.wait_for(lambda: len([m for m in self.ctl.received if isinstance(m, Reject)]) == 2))
        got = {m.reason for m in self.ctl.received if isinstance(m, Reject)}
        self.assertEqual(got, {RejectReason.WrongShape, RejectReason.Duplicate})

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
        self.assertEqual((stats.requests, stats.chunks_sent, stats.policy_errors, stats.no_session), (n, n, 0, 0))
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
    def test_handshake_sync_and_chunk_over_a_socket_pair(self) -> None:
        a, b = socket.socketpair()
        shape = RobotShape(dof=2, h=4, s=1)
        client = Client(("stream", 0), KEY, transport=StreamTransport.from_fd(a.fileno()), shape=shape)
        peer: ControllerPeer[None] = ControllerPeer(KEY, 2, 4, 1)
        ctl = StreamTransport.from_fd(b.fileno())
        done = threading.Event()

        def controller() -> None:
            while not done.is_set():
                d = ctl.recv(0.05)
                if d is not None:
                    for _, out in peer.handle(d, None):
                        ctl.send(out)

        t = threading.Thread(target=controller, daemon=True)
        t.start()
        try:
            self.assertEqual(client.connect(sync_samples=5), 5)
            self.assertLess(abs(client.controller_time_us() - (monotonic_us() + OFFSET_US)), 5_000)
            client.send_chunk(3, 10, np.ones((4, 2)))
            deadline = monotonic_us() + 2_000_000
            while not peer.chunks and monotonic_us() < deadline:
                threading.Event().wait(0.01)
            self.assertEqual([h.nonce for h in peer.hellos], [client.nonce])
            self.assertEqual(peer.sessions, 1)
            self.assertEqual(client.peer_hello.shape(), shape.hello().shape())
            self.assertEqual(peer.chunks[0][0], Chunk.from_frames(3, 10, np.ones((4, 2))))
            # Under the session key of the policy's direction, and no other.
            d = peer.raw[-1][1]
            np_, nc = client.session_nonces
            self.assertEqual(Header.parse(d).kind, Kind.CHUNK)
            self.assertEqual(d[-16:], mac(session_key(KEY, Role.POLICY, np_, nc), d[:-16]))
        finally:
            done.set()
            t.join(1.0)
            a.close()
            b.close()


if __name__ == "__main__":
    unittest.main()
