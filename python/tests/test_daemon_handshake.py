"""The handshake against `seam run --can sim` over loopback (docs/protocol.md, section 13).

- **Refusals.** A policy of another robot shape gets the controller's Hello with a zero
  nonce and a clear error naming the controller's values, and stops; a Hello whose body
  names version 2, or whose nonce is zero, is answered the same way; a datagram of version 2
  is not answered at all. Each is counted under its reason and no session opens.
- **A policy restart.** A second policy (a new client: new socket, new nonce) connects
  while the daemon still holds the first one's session: a second session opens, the peer
  moves to the new policy, chunks flow again, and the first session's datagrams no longer
  verify.
- **A daemon restart.** The daemon a policy serves exits and a new run starts on the same
  port with the same key: the policy hears nothing valid for 3 s (its session timeout),
  handshakes again under a new nonce, and the new run executes its chunks.
"""

from __future__ import annotations

import select
import socket
import time
import unittest
from typing import Optional

import numpy as np

from seam_client import Client, Hello, HelloRefused, LinkConfig, Receiver, Request, RobotShape, serve
from seam_client.codec import encode_datagrams
from seam_client.constants import NO_SESSION, Kind
from seam_client.session import Role, fresh_nonce, hello_key

from .daemon_harness import Daemon, OneDaemonCase, connect, robot_config, robot_shape, seam_bin, udp_bound
from .test_daemon_session import hold_policy, kind_of, nonzero, recorded_client


class Refusals(OneDaemonCase):
    DURATION_S = 4.0

    @classmethod
    def _run(cls, r, d: Daemon) -> None:
        cls.shape = robot_shape(r)
        while not udp_bound(d.port):
            time.sleep(0.01)
        # A policy of another shape (s one more than the robot's).
        other = RobotShape(cls.shape.dof, cls.shape.h, cls.shape.s + 1, cls.shape.frame_period_us, cls.shape.servo_period_us)
        wrong = Client(d.addr, d.key, shape=other, bind=("127.0.0.1", 0))
        try:
            wrong.connect(handshake_timeout=3.0)
        except HelloRefused as e:
            cls.error = e
        else:  # pragma: no cover - the assertion below reports it
            cls.error = None
        # It stops there: a second and more of silence, no Hello more.
        wrong.poll(1.2)
        cls.wrong_hellos = wrong.stats.hellos_sent
        cls.wrong_session = wrong.has_session
        wrong.close()
        # Hand-made Hellos (with the key) from a socket of their own, each waiting for its
        # answer: version 2 in the body, a zero nonce, then a datagram of version 2.
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        key = hello_key(d.key, Role.POLICY)
        cls.v2_nonce = fresh_nonce()
        v2_body = Hello(2, *cls.shape.hello().shape()[1:], cls.v2_nonce)
        zero_nonce = cls.shape.hello(NO_SESSION)
        whole_v2 = bytearray(encode_datagrams(key, cls.shape.hello(fresh_nonce()), 1, 0)[0])
        whole_v2[1] = 2
        cls.answers: dict[str, list[bytes]] = {}
        for name, dg in (
            ("body v2", encode_datagrams(key, v2_body, 1, 0)[0]),
            ("zero nonce", encode_datagrams(key, zero_nonce, 1, 0)[0]),
            ("datagram v2", bytes(whole_v2)),
        ):
            sock.sendto(dg, d.addr)
            got = []
            while select.select([sock], [], [], 0.3)[0]:
                got.append(sock.recv(2048))
            cls.answers[name] = got
        sock.close()
        cls.summary = d.wait(timeout=30)

    def decode(self, datagram: bytes) -> Hello:
        r = Receiver(hello_key(self.daemon.key, Role.CONTROLLER), LinkConfig(self.robot.dof, self.robot.h))
        m = r.receive(0, datagram).message
        assert isinstance(m, Hello)
        return m

    def test_another_shape_gets_a_clear_refusal(self) -> None:
        e = self.error
        self.assertIsNotNone(e, "connect() did not raise HelloRefused")
        print(f"\n  {e}", end=" ")
        self.assertEqual(e.theirs.shape(), self.shape.hello().shape())
        self.assertEqual(e.theirs.nonce, NO_SESSION)
        self.assertEqual(e.differ, ["s"])
        sh = self.shape
        self.assertIn(
            f"controller protocol 4, dof {sh.dof}, h {sh.h}, s {sh.s}, frame period {sh.frame_period_us} us, "
            f"servo period {sh.servo_period_us} us", str(e),
        )
        self.assertEqual(self.wrong_hellos, 1, "the refused policy stops sending Hellos")
        self.assertFalse(self.wrong_session)

    def test_version_2_in_the_body_and_a_zero_nonce_are_answered_with_no_session(self) -> None:
        for name in ("body v2", "zero nonce"):
            with self.subTest(name):
                self.assertEqual(len(self.answers[name]), 1)
                h = self.decode(self.answers[name][0])
                self.assertEqual(h.nonce, NO_SESSION)
                self.assertEqual(h.shape(), self.shape.hello().shape())
        self.assertEqual(self.decode(self.answers["body v2"][0]).echo, self.v2_nonce)
        self.assertEqual(self.decode(self.answers["zero nonce"][0]).echo, NO_SESSION)
        # A datagram of another version is refused before any cryptography: no answer.
        self.assertEqual(self.answers["datagram v2"], [])

    def test_counted_under_their_reasons_and_no_session(self) -> None:
        link = self.summary["link"]
        print(f"\n  refused {nonzero(link['refused'])}, hellos {link['hellos']}, sessions {link['sessions']}, "
              f"peer {link['peer']}", end=" ")
        # WrongShape: the other robot's Hello and the zero nonce; BadVersion: the body's and
        # the datagram's version.
        self.assertEqual(nonzero(link["refused"]), {"WrongShape": self.wrong_hellos + 1, "BadVersion": 2})
        self.assertEqual((link["sessions"], link["hellos"], link["hellos_suppressed"]), (0, 0, 0))
        self.assertEqual(link["datagrams_accepted"], self.wrong_hellos + 2)  # the Hellos' MACs
        self.assertIsNone(link["peer"])
        self.assertEqual(link["transport"]["peer_changes"], 0)
        self.assertEqual(self.summary["controller"]["chunks_received"], 0)


class PolicyRestart(OneDaemonCase):
    DURATION_S = 9.0

    @classmethod
    def _run(cls, r, d: Daemon) -> None:
        first, first_tx = recorded_client(d, r)
        cls.first_stats = serve(first, hold_policy, duration_s=2.0, resync_interval_s=0.1)
        cls.first_nonce = first.nonce
        cls.first_addr = first_tx.local_addr
        first.close()  # the policy process goes away: its session stays open at the daemon
        old_chunks = [dg for _, dg in first_tx.sent if kind_of(dg) == Kind.CHUNK]
        # A new policy, a new client: new socket, new nonce.
        second = Client(d.addr, d.key, shape=robot_shape(r), bind=("127.0.0.1", 0))
        t0 = time.monotonic()
        connect(second, d.port)
        cls.handshake_s = time.monotonic() - t0
        cls.second_nonce = second.nonce
        cls.second_addr = second.transport.local_addr  # type: ignore[attr-defined]
        cls.second_sessions = second.stats.sessions
        requests_before = second.stats.requests_received
        executed: list[int] = []

        def policy(req: Request) -> np.ndarray:
            st = second.latest_status
            if st is not None:
                executed.append(st.counters.chunks_executed)
            return hold_policy(req)

        # Halfway, the first session's chunk datagrams are replayed into the daemon from an
        # attacker's socket: they belong to a closed session and fail the MAC.
        cls.second_stats = serve(second, policy, duration_s=1.5, resync_interval_s=0.1)
        attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        attacker.bind(("127.0.0.1", 0))
        cls.old_replayed = old_chunks[-10:]
        for dg in cls.old_replayed:
            attacker.sendto(dg, d.addr)
        attacker.close()
        # Served until shortly before the daemon's --duration ends: no timeout, no chunk after
        # the stop.
        more = serve(second, policy, duration_s=max(1.0, d.started + 8.2 - time.monotonic()), resync_interval_s=0.1)
        cls.second_chunks = cls.second_stats.chunks_sent + more.chunks_sent
        cls.second_requests = second.stats.requests_received - requests_before
        second.poll(0.2)
        cls.final_status = second.latest_status
        cls.executed_seen = executed
        cls.summary = d.wait(timeout=30)
        second.close()

    def test_a_second_session_opens(self) -> None:
        link = self.summary["link"]
        print(f"\n  first policy: {self.first_stats.chunks_sent} chunks; second connected in {1e3 * self.handshake_s:.1f} ms, "
              f"{self.second_chunks} chunks; sessions {link['sessions']}, hellos {link['hellos']}, "
              f"peer changes {link['transport']['peer_changes']}, refused {nonzero(link['refused'])}", end=" ")
        self.assertNotEqual(self.first_nonce, self.second_nonce)
        self.assertEqual(self.second_sessions, 1)
        self.assertEqual((link["sessions"], link["hellos"]), (2, 2))
        self.assertEqual(link["transport"]["peer_changes"], 2)
        self.assertEqual(link["peer"], f"{self.second_addr[0]}:{self.second_addr[1]}")
        self.assertNotEqual(self.first_addr, self.second_addr)

    def test_chunks_flow_again(self) -> None:
        c = self.summary["controller"]
        self.assertGreater(self.first_stats.chunks_sent, 3)
        self.assertGreater(self.second_requests, 5)
        self.assertGreater(self.second_chunks, 5)
        # Every chunk of both policies reached the scheduler, none refused.
        self.assertEqual(c["chunks_received"], self.first_stats.chunks_sent + self.second_chunks)
        self.assertEqual(c["chunks_rejected"], 0)
        self.assertEqual(c["chunks_executed"] + c["chunks_stale"], c["chunks_received"])
        # The second policy's chunks were executed while it served (its Status says so).
        self.assertIsNotNone(self.final_status)
        self.assertGreater(self.final_status.counters.chunks_executed, self.executed_seen[0])
        self.assertEqual((c["timeouts"], c["faults"]), (0, 0), "the restart was seamless")

    def test_the_first_sessions_datagrams_no_longer_verify(self) -> None:
        link = self.summary["link"]
        self.assertGreater(len(self.old_replayed), 3)
        self.assertEqual(nonzero(link["refused"]), {"BadMac": len(self.old_replayed)})


class DaemonRestart(unittest.TestCase):
    FIRST_S = 3.0
    SECOND_S = 7.0

    @classmethod
    def setUpClass(cls) -> None:
        binary = seam_bin()
        r = robot_config(binary)
        first = Daemon(binary, cls.FIRST_S)
        cls.second: Optional[Daemon] = None
        try:
            client = Client(first.addr, first.key, shape=robot_shape(r), bind=("127.0.0.1", 0))
            connect(client, first.port)
            cls.first_nonce = client.nonce
            serve(client, hold_policy, duration_s=max(0.5, first.started + cls.FIRST_S - 0.3 - time.monotonic()))
            cls.first_summary = first.wait(timeout=30)
            # The same port and key, a new run: the client keeps serving all along.
            cls.second = second = Daemon(binary, cls.SECOND_S, key=first.key, port=first.port)
            restarted = time.monotonic()
            cls.reconnect_s: Optional[float] = None

            def policy(req: Request) -> np.ndarray:
                if cls.reconnect_s is None and client.stats.sessions == 2:
                    cls.reconnect_s = time.monotonic() - restarted
                return hold_policy(req)

            cls.served = serve(client, policy, duration_s=max(1.0, second.started + cls.SECOND_S - 0.5 - time.monotonic()))
            cls.stats = client.stats
            cls.second_nonce = client.nonce
            cls.summary = second.wait(timeout=30)
            client.close()
        except BaseException:
            if cls.second is not None:
                cls.second.close()
            raise
        finally:
            first.close()

    @classmethod
    def tearDownClass(cls) -> None:
        if cls.second is not None:
            cls.second.close()

    def test_the_policy_finds_the_new_run(self) -> None:
        st, link, c = self.stats, self.summary["link"], self.summary["controller"]
        print(f"\n  first run: {self.first_summary['controller']['chunks_executed']} chunks executed; new run: first request "
              f"answered {self.reconnect_s:.2f} s after it started, sessions {link['sessions']}, "
              f"chunks executed {c['chunks_executed']}; client: handshakes {st.handshakes}, sessions {st.sessions}, "
              f"sessions lost {st.sessions_lost}, Hellos sent {st.hellos_sent}; new run refused {nonzero(link['refused'])}", end=" ")
        self.assertGreater(self.first_summary["controller"]["chunks_executed"], 3)
        self.assertEqual((st.sessions, st.sessions_lost, st.handshakes), (2, 1, 2))
        self.assertNotEqual(self.first_nonce, self.second_nonce)
        self.assertEqual(link["sessions"], 1)
        self.assertGreater(c["chunks_executed"], 3)
        self.assertEqual(c["chunks_rejected"], 0)
        # Until its session timed out the client went on in the old one: the new run
        # refused those datagrams (time-sync requests, a chunk) as BadMac, and nothing else.
        self.assertEqual(set(nonzero(link["refused"])) - {"BadMac"}, set())
        # The session timeout (3 s) plus at most a Hello period (1 s) and the start-up.
        self.assertIsNotNone(self.reconnect_s)
        self.assertLess(self.reconnect_s, 5.0)


if __name__ == "__main__":
    unittest.main()
