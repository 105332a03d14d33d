"""Two attacks that need no key, against `seam run --can sim` over loopback.

- **Reflection.** The controller's own datagrams (sender id 0), sent back to it from another
  address while the policy is silent, are refused as not the peer's (counted under BadMac),
  the reply address stays the policy's, and the upstream timeout still fires.
- **Replay across a restart.** A session recorded against one daemon and replayed, with its
  timing, into a fresh daemon with the same key executes no chunk: the fresh daemon numbers
  its requests from a random id, so no recorded chunk answers one of them, and every RPDO1
  target stays where the drives started.
"""

from __future__ import annotations

import socket
import time
import unittest
from typing import Optional

import numpy as np

from seam_client import Client, Request, RobotShape, UdpTransport, serve

from .daemon_harness import Daemon, connect, robot_config, rpdo1_targets, seam_bin, sine_policy, udp_bound


class Recording(UdpTransport):
    """A client transport that keeps every datagram sent and received, with its time."""

    def __init__(self, peer: tuple[str, int]) -> None:
        super().__init__(peer, ("127.0.0.1", 0))
        self.sent: list[tuple[float, bytes]] = []
        self.received: list[bytes] = []

    def send(self, datagram: bytes) -> None:
        self.sent.append((time.monotonic(), bytes(datagram)))
        super().send(datagram)

    def recv(self, timeout: float) -> Optional[bytes]:
        d = super().recv(timeout)
        if d is not None:
            self.received.append(bytes(d))
        return d


def shape_of(r) -> RobotShape:
    return RobotShape(r.dof, r.h, r.s, 1_000_000 // r.frame_hz, 1_000_000 // r.servo_hz)


def hold_policy(req: Request) -> np.ndarray:
    """Every chunk at the request's state: the robot holds where it is."""
    return np.tile(req.state.astype(np.float64), (req.h, 1))


class Reflection(unittest.TestCase):
    @classmethod
    def setUpClass(cls) -> None:
        binary = seam_bin()
        r = robot_config(binary)
        cls.daemon = d = Daemon(binary, 8.0)
        try:
            tx = Recording(d.addr)
            client = Client(d.addr, d.key, shape=shape_of(r), transport=tx)
            connect(client, d.port)
            serve(client, hold_policy, duration_s=1.5, resync_interval_s=0.05)
            cls.policy_addr = tx.local_addr
            # The policy falls silent; an attacker sends the controller's own datagrams
            # back to it from another address for 4 s, faster than they came.
            theirs = list(tx.received)
            attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            attacker.bind(("127.0.0.1", 0))
            cls.reflected = 0
            end = time.monotonic() + 4.0
            while time.monotonic() < end:
                for dg in theirs:
                    attacker.sendto(dg, d.addr)
                    cls.reflected += 1
                    time.sleep(0.002)
                    if time.monotonic() >= end:
                        break
            attacker.close()
            cls.summary = d.wait(timeout=30)
            client.close()
        except BaseException:
            d.close()
            raise

    @classmethod
    def tearDownClass(cls) -> None:
        cls.daemon.close()

    def test_reflected_datagrams_are_refused_and_counted(self) -> None:
        link = self.summary["link"]
        print(f"\n  reflected {self.reflected}, refused as BadMac {link['refused']['BadMac']}, "
              f"peer changes {link['transport']['peer_changes']}, "
              f"timeouts {self.summary['controller']['timeouts']}", end=" ")
        self.assertGreater(self.reflected, 100)
        self.assertEqual(link["refused"]["BadMac"], self.reflected, link["refused"])

    def test_the_peer_stays_the_policy(self) -> None:
        link = self.summary["link"]
        self.assertEqual(link["transport"]["peer_changes"], 1)
        self.assertEqual(link["peer"], f"{self.policy_addr[0]}:{self.policy_addr[1]}")

    def test_the_upstream_timeout_fires(self) -> None:
        c = self.summary["controller"]
        self.assertGreater(c["chunks_executed"], 0)
        self.assertGreaterEqual(c["timeouts"], 1, c)


class ReplayAcrossRestart(unittest.TestCase):
    @classmethod
    def setUpClass(cls) -> None:
        binary = seam_bin()
        r = cls.robot = robot_config(binary)
        first = Daemon(binary, 5.0)
        try:
            tx = Recording(first.addr)
            client = Client(first.addr, first.key, shape=shape_of(r), transport=tx)
            connect(client, first.port)
            cls.recorded_stats = serve(client, sine_policy(r), duration_s=3.0, resync_interval_s=0.05)
            cls.first = first.wait(timeout=30)
            cls.first_targets = rpdo1_targets(first.can_log, r)
            client.close()
        finally:
            first.close()
        recording = tx.sent
        # A fresh daemon, same key; the recorded session is replayed into it with its own
        # timing, from an attacker's socket, before any real policy connects.
        cls.daemon = d = Daemon(binary, 6.0, key=first.key)
        try:
            while not udp_bound(d.port):
                time.sleep(0.01)
            attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            attacker.bind(("127.0.0.1", 0))
            t0, start = recording[0][0], time.monotonic()
            for t, dg in recording:
                wait = (t - t0) - (time.monotonic() - start)
                if wait > 0:
                    time.sleep(wait)
                attacker.sendto(dg, d.addr)
            attacker.close()
            cls.replayed = len(recording)
            cls.summary = d.wait(timeout=30)
            cls.targets = rpdo1_targets(d.can_log, r)
        except BaseException:
            d.close()
            raise

    @classmethod
    def tearDownClass(cls) -> None:
        cls.daemon.close()

    def test_the_recorded_session_ran_on_its_own_daemon(self) -> None:
        self.assertGreater(self.first["controller"]["chunks_executed"], 3)
        moved = [i for i, v in self.first_targets.items() if len(v) and v.max() - v.min() > 10]
        self.assertGreater(len(moved), 10, "the recorded session moved the robot")

    def test_no_replayed_chunk_is_executed(self) -> None:
        c = self.summary["controller"]
        print(f"\n  recorded session: {self.first['controller']['chunks_executed']} chunks executed; "
              f"replayed {self.replayed} datagrams, {self.summary['link']['chunks']} chunks offered, "
              f"{c['chunks_executed']} executed, {c['chunks_rejected']} rejected", end=" ")
        self.assertGreater(self.summary["link"]["chunks"], 3, "the replayed chunks reached the scheduler")
        self.assertEqual(c["chunks_executed"], 0, c)
        self.assertEqual(c["chunks_rejected"], self.summary["link"]["chunks"], c)

    def test_the_robot_did_not_move(self) -> None:
        moved = {i: int(v.max() - v.min()) for i, v in self.targets.items() if len(v) and v.max() != v.min()}
        self.assertTrue(any(len(v) for v in self.targets.values()), "no RPDO1 in the log")
        self.assertEqual(moved, {}, "RPDO1 targets moved (counts)")


if __name__ == "__main__":
    unittest.main()
