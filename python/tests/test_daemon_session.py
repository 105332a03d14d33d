"""Attacks on the session, against `seam run --can sim` over loopback (docs/protocol.md,
sections 4, 5 and 13, "What this stops").

- **Reflection** (no key needed). The controller's own datagrams, recorded ones and those it
  sends while the policy is silent, are sent back to it from another address: they fail
  the MAC (the directions' keys differ), counted under BadMac, the daemon's peer stays the
  policy, and they are no sign of life: the upstream timeout fires while they keep flowing.
- **Replay across a restart** (no key needed). Every datagram of a legitimate session
  against one daemon run is replayed, with its timing, into a fresh run with the same key
  before any policy connects: the replayed Hello gets an offer under a fresh controller
  nonce that nobody takes up, every other datagram fails the MAC, no session opens, no
  chunk executes and nothing moves.
- **Huge and wrapped observation times** (in the session). Chunks answering a request with
  a ``t_obs_us`` 2^63 µs or more ahead, of 2^63, of u64::MAX, of 0, and of the request's
  minus 100 ms: the future ones are refused as FromFuture, the others as UnknownRequest
  (the request stays in flight), and the valid chunk sent right after each executes.
"""

from __future__ import annotations

import select
import socket
import time
import unittest
from typing import Optional

import numpy as np

from seam_client import Client, Hello, LinkError, Receiver, Request, RejectReason, RunState, Status, UdpTransport, serve
from seam_client.codec import LinkConfig
from seam_client.constants import NO_SESSION, Kind
from seam_client.session import Role, hello_key

from .daemon_harness import Daemon, OneDaemonCase, Robot, connect, robot_shape, rpdo1_targets, sine_policy, udp_bound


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


def recorded_client(d: Daemon, robot: Robot) -> tuple[Client, Recording]:
    """A client of ``d`` on a :class:`Recording` transport, connected."""
    tx = Recording(d.addr)
    client = Client(d.addr, d.key, shape=robot_shape(robot), transport=tx)
    connect(client, d.port)
    return client, tx


def hold_policy(req: Request) -> np.ndarray:
    """Every chunk at the request's state: the robot holds where it is."""
    return np.tile(req.state.astype(np.float64), (req.h, 1))


def kind_of(d: bytes) -> Optional[Kind]:
    return Kind(d[2]) if len(d) > 2 and d[2] in Kind._value2member_map_ else None


def nonzero(refused: dict) -> dict:
    return {k: v for k, v in refused.items() if v}


class Reflection(OneDaemonCase):
    SILENT_S = 4.5
    """How long the policy stays silent while its peer's datagrams are reflected."""

    DURATION_S = 9.0

    @classmethod
    def _run(cls, r, d: Daemon) -> None:
        client, tx = recorded_client(d, r)
        serve(client, hold_policy, duration_s=1.5, resync_interval_s=0.05)
        cls.policy_addr = tx.local_addr
        cls.legit_sent = len(tx.sent)
        cls.legit_chunks = client.stats.chunks_sent
        recorded = list(tx.received)
        # The policy falls silent (it is never polled again). An attacker sends everything
        # the controller sent to it back to the controller from another address: what was
        # recorded, round-robin, and whatever the controller sends meanwhile, at once.
        attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        attacker.bind(("127.0.0.1", 0))
        cls.silent_at = start = time.monotonic()
        cls.reflected_at: list[float] = []
        cls.reflected_kinds: dict[Optional[Kind], int] = {}
        cls.statuses: list[tuple[float, Status]] = []
        cls.live = 0
        i = 0
        while time.monotonic() - start < cls.SILENT_S:
            batch = []
            while select.select([tx.sock], [], [], 0)[0]:
                live = tx.sock.recv(2048)
                batch.append(live)
                cls.live += 1
                # Read the controller's Status as the policy would (nothing is sent back).
                try:
                    got = client.receiver.receive(client.clock(), live)
                except LinkError:
                    got = None
                if got is not None and isinstance(got.message, Status):
                    cls.statuses.append((time.monotonic() - start, got.message))
            batch.append(recorded[i % len(recorded)])
            i += 1
            for dg in batch:
                attacker.sendto(dg, d.addr)
                cls.reflected_at.append(time.monotonic() - start)
                k = kind_of(dg)
                cls.reflected_kinds[k] = cls.reflected_kinds.get(k, 0) + 1
            time.sleep(0.002)
        attacker.close()
        cls.summary = d.wait(timeout=30)
        client.close()

    def test_reflected_datagrams_are_refused_as_bad_mac(self) -> None:
        link = self.summary["link"]
        n = len(self.reflected_at)
        kinds = {k.name if k else "?": v for k, v in self.reflected_kinds.items()}
        print(f"\n  reflected {n} ({self.live} live, kinds {kinds}), refused {nonzero(link['refused'])}, "
              f"peer changes {link['transport']['peer_changes']}, peer {link['peer']}, sessions {link['sessions']}, "
              f"timeouts {self.summary['controller']['timeouts']}", end=" ")
        self.assertGreater(n, 1000)
        self.assertGreater(self.live, 20, "the controller kept sending to the silent policy")
        self.assertGreater(self.reflected_kinds.get(Kind.HELLO, 0), 0, "its Hello answer was reflected too")
        self.assertEqual(nonzero(link["refused"]), {"BadMac": n})
        # Nothing reflected passed: every datagram accepted is one the policy sent.
        self.assertEqual(link["datagrams_accepted"], self.legit_sent)
        self.assertEqual((link["sessions"], link["hellos"]), (1, 1))

    def test_the_peer_stays_the_policy(self) -> None:
        link = self.summary["link"]
        self.assertEqual(link["transport"]["peer_changes"], 1)
        self.assertEqual(link["peer"], f"{self.policy_addr[0]}:{self.policy_addr[1]}")

    def test_the_upstream_timeout_fires_while_reflections_flow(self) -> None:
        c = self.summary["controller"]
        self.assertGreater(c["chunks_executed"], 0)
        self.assertEqual(c["chunks_executed"] + c["chunks_stale"], self.legit_chunks)
        self.assertGreaterEqual(c["timeouts"], 1, c)
        # The controller's own Status says so while it is being flooded with its own
        # datagrams: the first Status counting the timeout is holding, 2 s (the upstream
        # timeout) to 3 s (one Status period later) after the policy fell silent.
        timed_out = [(t, s) for t, s in self.statuses if s.counters.timeouts >= 1]
        self.assertTrue(timed_out, [(round(t, 2), s.state.name) for t, s in self.statuses])
        t, st = timed_out[0]
        print(f"\n  first Status counting the timeout: {t:.2f} s after the policy fell silent, state {st.state.name}, "
              f"timeouts {st.counters.timeouts}; reflections in the second before it "
              f"{sum(1 for x in self.reflected_at if t - 1 <= x <= t)}", end=" ")
        self.assertEqual(st.state, RunState.Holding)
        self.assertGreater(t, 1.9)
        self.assertLess(t, 3.5)
        before = [s for x, s in self.statuses if x < 1.9]
        self.assertTrue(before and all(s.counters.timeouts == 0 for s in before), "no timeout before 2 s of silence")
        self.assertGreater(sum(1 for x in self.reflected_at if t - 1 <= x <= t), 200, "reflections flowed meanwhile")
        self.assertGreater(sum(1 for x in self.reflected_at if x > t), 200, "and after")


class ReplayAcrossRestart(OneDaemonCase):
    DURATION_S = 5.0

    @classmethod
    def _start(cls, binary: str, r: Robot) -> Daemon:
        """A first daemon serves the session that is recorded; the daemon under test is a
        fresh run with the same key."""
        first = Daemon(binary, 5.0)
        try:
            client, tx = recorded_client(first, r)
            cls.recorded_nonces = client.session_nonces
            cls.recorded_stats = serve(client, sine_policy(r), duration_s=3.0, resync_interval_s=0.05)
            cls.first = first.wait(timeout=30)
            cls.first_targets = rpdo1_targets(first.can_log, r)
            client.close()
        finally:
            first.close()
        cls.recording = tx.sent
        return Daemon(binary, cls.DURATION_S, key=first.key)

    @classmethod
    def _run(cls, r, d: Daemon) -> None:
        # The recorded session is replayed into the fresh daemon with its own timing, from
        # an attacker's socket, before any real policy connects.
        recording = cls.recording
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
        cls.answers: list[bytes] = []
        while select.select([attacker], [], [], 0.5)[0]:
            cls.answers.append(attacker.recv(2048))
        attacker.close()
        cls.summary = d.wait(timeout=30)
        cls.targets = rpdo1_targets(d.can_log, r)

    def hellos_replayed(self) -> int:
        return sum(1 for _, d in self.recording if kind_of(d) == Kind.HELLO)

    def test_the_recorded_session_ran_on_its_own_daemon(self) -> None:
        self.assertGreater(self.first["controller"]["chunks_executed"], 3)
        self.assertEqual(self.first["link"]["sessions"], 1)
        moved = [i for i, v in self.first_targets.items() if len(v) and v.max() - v.min() > 10]
        self.assertGreater(len(moved), 10, "the recorded session moved the robot")

    def test_no_session_opens_and_nothing_verifies(self) -> None:
        link, c = self.summary["link"], self.summary["controller"]
        hellos = self.hellos_replayed()
        print(f"\n  recorded session: {self.first['controller']['chunks_executed']} chunks executed; "
              f"replayed {len(self.recording)} datagrams ({hellos} Hello); fresh run: sessions {link['sessions']}, "
              f"hellos answered {link['hellos']}, refused {nonzero(link['refused'])}, chunks offered {link['chunks']}, "
              f"executed {c['chunks_executed']}, peer {link['peer']}, peer changes {link['transport']['peer_changes']}", end=" ")
        self.assertGreaterEqual(hellos, 1)
        self.assertGreater(len(self.recording) - hellos, 50)
        self.assertEqual(link["sessions"], 0)
        self.assertEqual(nonzero(link["refused"]), {"BadMac": len(self.recording) - hellos})
        self.assertEqual(link["datagrams_accepted"], hellos)  # the Hellos' MAC, nothing else
        self.assertEqual((link["chunks"], c["chunks_received"], c["chunks_executed"]), (0, 0, 0))
        self.assertEqual((link["requests_sent"], link["statuses_sent"], link["time_syncs"]), (0, 0, 0))
        self.assertGreater(link["no_session"], 0)
        self.assertIsNone(link["peer"])
        self.assertEqual(link["transport"]["peer_changes"], 0)

    def test_the_replayed_hello_gets_a_fresh_offer_nobody_takes_up(self) -> None:
        link = self.summary["link"]
        self.assertEqual(link["hellos"] + link["hellos_suppressed"], self.hellos_replayed())
        self.assertEqual(len(self.answers), link["hellos"])
        r = Receiver(hello_key(self.daemon.key, Role.CONTROLLER), LinkConfig(self.robot.dof, self.robot.h))
        offers = [r.receive(0, a).message for a in self.answers]
        np_, old_nc = self.recorded_nonces
        self.assertTrue(all(isinstance(h, Hello) and h.echo == np_ for h in offers), offers)
        fresh = {h.nonce for h in offers}
        self.assertEqual(len(fresh), 1, "one offer, repeated")
        self.assertNotIn(old_nc, fresh)
        self.assertNotIn(NO_SESSION, fresh)

    def test_the_robot_did_not_move(self) -> None:
        moved = {i: int(v.max() - v.min()) for i, v in self.targets.items() if len(v) and v.max() != v.min()}
        self.assertTrue(any(len(v) for v in self.targets.values()), "no RPDO1 in the log")
        self.assertEqual(moved, {}, "RPDO1 targets moved (counts)")


U64_MAX = (1 << 64) - 1


class HugeObservationTimes(OneDaemonCase):
    """Each request is first answered with chunks of hostile ``t_obs_us`` (positions that
    would move the arms), then with the valid chunk (the hold position)."""

    REQUESTS = 8

    DURATION_S = 7.0

    @classmethod
    def _run(cls, r, d: Daemon) -> None:
        client = Client(d.addr, d.key, shape=robot_shape(r), bind=("127.0.0.1", 0))
        connect(client, d.port)
        cls.sent: dict[str, int] = {}
        cls.want: dict[RejectReason, int] = {RejectReason.FromFuture: 0, RejectReason.UnknownRequest: 0}
        cls.legit = 0
        cls.hold: Optional[np.ndarray] = None
        deadline = time.monotonic() + 5.0
        while cls.legit < cls.REQUESTS and time.monotonic() < deadline:
            req = client.recv_request(timeout=0.5)
            if req is None:
                continue
            if cls.hold is None:
                cls.hold = req.state.astype(np.float64)
            moving = cls.hold.copy()
            arm = [j.index for j in r.joints if j.name.startswith("arm")]
            moving[arm] = np.clip(moving[arm] + 0.2, r.lower[arm], r.upper[arm])
            now = client.controller_time_us()
            hostile = [
                ("2^63 us ahead and more", now + (1 << 63) + 1_000_000, RejectReason.FromFuture),
                ("2^63", 1 << 63, RejectReason.FromFuture),
                ("u64::MAX", U64_MAX, RejectReason.FromFuture),
                ("0", 0, RejectReason.UnknownRequest),
                ("the request's minus 100 ms", req.t_obs_us - 100_000, RejectReason.UnknownRequest),
            ]
            for name, t_obs, reason in hostile:
                assert 0 <= t_obs <= U64_MAX
                client.send_chunk(req.request_id, t_obs, np.tile(moving, (req.h, 1)))
                cls.sent[name] = cls.sent.get(name, 0) + 1
                cls.want[reason] += 1
            client.send_chunk(req.request_id, req.t_obs_us, np.tile(cls.hold, (req.h, 1)))
            cls.legit += 1
        cls.hostile_rounds = cls.legit
        # Then valid chunks only, until shortly before the daemon's --duration ends (a chunk
        # after its stop would be refused): no timeout, no underrun.
        cls.served = serve(client, hold_policy, duration_s=max(0.0, d.started + 6.2 - time.monotonic()), resync_interval_s=0.2)
        cls.legit += cls.served.chunks_sent
        cls.client_stats = client.stats
        cls.summary = d.wait(timeout=30)
        client.poll(0.2)
        cls.rejects = list(client.rejects)
        client.close()

    def test_refused_under_the_right_reason(self) -> None:
        link, c = self.summary["link"], self.summary["controller"]
        print(f"\n  sent {self.sent} + {self.legit} valid; refused {nonzero(link['refused'])}; "
              f"chunks offered {c['chunks_received']}, executed {c['chunks_executed']}, rejected {c['chunks_rejected']}, "
              f"stale {c['chunks_stale']}", end=" ")
        self.assertEqual(self.hostile_rounds, self.REQUESTS)
        self.assertGreater(self.served.chunks_sent, 3)
        self.assertEqual(
            nonzero(link["refused"]),
            {"FromFuture": self.want[RejectReason.FromFuture], "UnknownRequest": self.want[RejectReason.UnknownRequest]},
        )
        rounds = self.hostile_rounds
        self.assertEqual(self.want, {RejectReason.FromFuture: 3 * rounds, RejectReason.UnknownRequest: 2 * rounds})
        hostile = sum(self.want.values())
        self.assertEqual(c["chunks_received"], hostile + self.legit)
        self.assertEqual(c["chunks_rejected"], hostile)
        self.assertEqual(link["rejects_sent"] + link["rejects_suppressed"], hostile)
        self.assertEqual({n.reason for n in self.rejects}, {RejectReason.FromFuture, RejectReason.UnknownRequest})

    def test_every_valid_chunk_after_them_executes(self) -> None:
        c = self.summary["controller"]
        self.assertEqual(c["chunks_executed"], self.legit)
        self.assertEqual((c["chunks_stale"], c["timeouts"], c["faults"], c["underruns"]), (0, 0, 0, 0), c)
        st = self.summary["stop"]
        self.assertEqual((st["reason"], st["at_rest"]), ("duration", True))

    def test_the_arms_never_moved(self) -> None:
        targets = rpdo1_targets(self.daemon.can_log, self.robot)
        assert self.hold is not None
        for j in self.robot.joints:
            t = targets[j.index]
            want = round(float(self.hold[j.index]) * j.counts_per_unit)
            self.assertGreater(len(t), 100, j.name)
            self.assertEqual((int(t.min()), int(t.max())), (want, want), j.name)


if __name__ == "__main__":
    unittest.main()
