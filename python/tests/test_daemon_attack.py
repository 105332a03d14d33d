"""Hostile input against a running `seam run --can sim`.

A legitimate client opens a session and holds the robot still (every chunk is the first
request's state); from the same socket (so the daemon's reply address never moves) 10^5
hostile datagrams are sent, flow-controlled so that the daemon's socket buffer never
overflows: random bytes, bit flips, truncations, oversize, bad MACs, wrong
version/kind/fragment fields with a valid MAC, replays of the legitimate datagrams,
malformed bodies, wrong shapes, NaN/Inf and out-of-limit chunks with a valid MAC, chunks
from the future, chunks whose t_obs is not their request's, chunks for unknown requests, reordered, duplicated,
mismatched and lost fragments, too many sender ids, and Hellos (with the key): replays of
the legitimate one (answered with the open session's nonce, nothing changes), floods of
new ones (offers nobody takes up, rate-limited), and Hellos of another shape or version or
with a zero nonce (answered with a zero-nonce Hello, counted under WrongShape/BadVersion)
or out of range (refused by the link, unanswered). The attacker's authenticated data
datagrams use the legitimate session's key (it holds the link key and the session's
nonces, which travel in clear) under a sender id of its own. Every datagram's expected
refusal is tallied as it is sent (the pre-MAC ones by an oracle: this package's own
receiver); then the daemon's summary must match count for count, every legitimate chunk
must have been executed (or its loss explained to the datagram: see ``victims``), the
flood must cost the loop under a quarter of its period in CPU, and every RPDO1 target in
the CAN log must sit at the hold position.
"""

from __future__ import annotations

import os
import random
import signal
import struct
import time
import unittest
from collections import Counter, deque
from typing import Optional

import numpy as np

from seam_client import (
    Chunk,
    Client,
    DropReason,
    Hello,
    LinkConfig,
    LinkError,
    Receiver,
    RejectReason,
    RobotShape,
    RunState,
    Sender,
    Status,
    StatusCounters,
    TimeSyncRequest,
    UdpTransport,
    encode_datagrams,
)
from seam_client.constants import MAX_DATAGRAM, NO_SESSION, Kind
from seam_client.header import Header
from seam_client.mac import mac
from seam_client.session import Role, fresh_nonce, hello_key, session_key

from .daemon_harness import Daemon, connect, robot_config, robot_shape, rpdo1_targets, seam_bin

ATTACK_DATAGRAMS = 100_000
BATCH = 40
"""Attack datagrams between two flow-control barriers."""
WINDOW = 2
"""Batches sent and not yet confirmed read (a 212,992-byte default socket buffer holds
about 90 full-size datagrams)."""
MAX_RATE_PER_S = 6_000
"""Upper bound on the attack rate."""
MAX_ATTACK_S = 50.0
ATTACKER_NICE = -10
BASELINE_S = 3.0
"""Legitimate traffic only, before the attack: the loop's baseline."""
SETTLE_S = 1.5
"""Legitimate traffic only, after the attack: incomplete reassemblies time out."""
SLOW_GAP_S = 0.040
"""A sender descheduled this long between the two fragments of a message may see it
dropped incomplete by the daemon's 50 ms reassembly timeout."""
ATTACKER_ID = 2
"""Sender id of the attacker's authenticated datagrams (the legitimate client is 1)."""
STALE_EVERY = 5
"""Requests whose id is a multiple of this are answered by the attacker with a chunk 3 s
older than the request (refused: its t_obs is not the request's), not by the legitimate
client."""


class RecordingUdp(UdpTransport):
    """A UDP transport that keeps every datagram it sends (its Hellos apart) and the
    controller Hellos it receives, and can send raw bytes."""

    def __init__(self, peer: tuple[str, int]) -> None:
        super().__init__(peer, ("127.0.0.1", 0))
        self.sent_legit: list[bytes] = []
        self.sent_data: list[bytes] = []
        """Of which the datagrams of the session (every one but the Hellos)."""
        self.sent_hellos: list[bytes] = []
        self.hellos_received: list[bytes] = []
        self.raw_sent = 0

    def send(self, datagram: bytes) -> None:
        super().send(datagram)
        self.sent_legit.append(datagram)
        (self.sent_hellos if datagram[2] == Kind.HELLO else self.sent_data).append(datagram)

    def recv(self, timeout: float) -> Optional[bytes]:
        d = super().recv(timeout)
        if d is not None and len(d) > 2 and d[2] == Kind.HELLO:
            self.hellos_received.append(d)
        return d

    def send_raw(self, datagram: bytes) -> None:
        self.sock.sendto(datagram, self.peer)
        self.raw_sent += 1


def resign(key: bytes, d: bytes) -> bytes:
    """``d`` with its MAC recomputed."""
    return d[:-16] + mac(key, d[:-16])


class Attack:
    """Builds hostile datagrams and tallies what the daemon must count for each."""

    def __init__(self, link_key: bytes, robot, hold: np.ndarray, client: Client, transport: RecordingUdp, seed: int) -> None:
        nonces = client.session_nonces
        assert nonces is not None, "no session open"
        self.session_np = nonces[0]
        self.key = session_key(link_key, Role.POLICY, *nonces)
        """The key the daemon verifies the policy's session datagrams with."""
        self.hello_key = hello_key(link_key, Role.POLICY)
        self.robot = robot
        self.hold = hold.astype(np.float32)
        self.client = client
        self.tx = transport
        self.rng = random.Random(seed)
        self.sender = Sender(self.key, ATTACKER_ID, 1)
        self.oracle = Receiver(self.hello_key, LinkConfig(robot.dof, robot.h), session_key=self.key)
        self.expect: Counter = Counter()  # RejectReason (or a category of Hello) → count
        self.hello_refused: Counter = Counter()  # Hellos refused after their MAC, by reason: never answered by a Reject
        self.hello_nonces: set[bytes] = set()  # of the attacker's Hellos
        self.split: Counter = Counter()  # of which messages sent as two fragments
        self.slow: Counter = Counter()  # of which the sender stalled between the fragments
        self.max_gap = 0.0
        self.by_category: Counter = Counter()
        self.accepted = 0  # datagrams that pass MAC + replay
        self.incomplete = 0
        self.offered = 0  # chunk messages the link delivers to the scheduler
        self.datagrams = 0
        self.unknown_id = 1 << 30
        self.extra_senders = 0
        # A chunk that would move the arms if it were ever executed.
        moving = self.hold.copy()
        arm = [j.index for j in robot.joints if j.name.startswith("arm")]
        moving[arm] = np.clip(moving[arm] + 0.2, robot.lower[arm], robot.upper[arm])
        self.moving = moving

    # -------------------------------------------------------------- sending

    def _raw(self, d: bytes, category: str) -> None:
        self.tx.send_raw(d)
        self.datagrams += 1
        self.by_category[category] += 1

    def _unauth(self, d: bytes, category: str) -> None:
        """A datagram refused before or at the MAC: the oracle names the reason."""
        try:
            self.oracle.receive(0, d)
        except LinkError as e:
            assert not e.authenticated, (category, e)
            self.expect[e.reason] += 1
        else:  # pragma: no cover - would be a broken generator
            raise AssertionError(f"{category} datagram passed the oracle")
        self._raw(d, category)

    def _frames(self, base: np.ndarray) -> np.ndarray:
        return np.tile(base, (self.robot.h, 1))

    def _chunk(self, request_id: int, t_obs: int, frames: np.ndarray) -> list[bytes]:
        return self.sender.encode(Chunk.from_frames(request_id, t_obs, frames))

    def _ctl_now(self) -> int:
        return self.client.controller_time_us()

    def legit_sample(self) -> bytes:
        return self.rng.choice(self.tx.sent_legit)

    # ------------------------------------------------------------ categories

    def random_bytes(self) -> None:
        n = self.rng.choice([self.rng.randrange(0, 32), self.rng.randrange(32, 1473), self.rng.randrange(1473, 1600)])
        d = bytearray(os.urandom(n))
        if n and self.rng.random() < 0.5:
            d[0] = 0x53  # get past the magic byte now and then
            if n > 1 and self.rng.random() < 0.5:
                d[1] = 3
        self._unauth(bytes(d), "random")

    def bit_flips(self) -> None:
        d = bytearray(self.legit_sample())
        for i in self.rng.sample(range(len(d) * 8), self.rng.randint(1, 4)):  # distinct bits
            d[i // 8] ^= 1 << (i % 8)
        self._unauth(bytes(d), "bitflip")

    def truncation(self) -> None:
        d = self.legit_sample()
        self._unauth(d[: self.rng.randrange(len(d))], "truncated")

    def oversize(self) -> None:
        d = self.legit_sample()
        extra = self.rng.choice([self.rng.randint(1, 64), MAX_DATAGRAM + 1 - len(d) + self.rng.randint(0, 100)])
        self._unauth(d + os.urandom(extra), "oversize")

    def bad_mac(self) -> None:
        d = bytearray(self.legit_sample())
        d[-16:] = os.urandom(16)
        self._unauth(bytes(d), "badmac")

    def wrong_version(self) -> None:
        d = bytearray(self.sender.encode(TimeSyncRequest(self.rng.randrange(1 << 40)))[0])
        d[1] = self.rng.choice([0, 1, 2, 3] + list(range(5, 256)))
        self._unauth(resign(self.key, bytes(d)), "version")

    def wrong_kind(self) -> None:
        d = bytearray(self.sender.encode(TimeSyncRequest(self.rng.randrange(1 << 40)))[0])
        d[2] = self.rng.choice([0] + list(range(9, 256)))
        self._unauth(resign(self.key, bytes(d)), "kind")

    def bad_fragment(self) -> None:
        d = bytearray(self.sender.encode(TimeSyncRequest(self.rng.randrange(1 << 40)))[0])
        index, count, body_len = self.rng.choice([(1, 1, 3), (0, 0, 3), (0, 5, 3), (0, 2, 3), (2, 2, 3000), (0, 4, 6000)])
        d[12], d[13] = index, count
        struct.pack_into("<H", d, 14, body_len)
        self._unauth(resign(self.key, bytes(d)), "fragment")

    def replay(self) -> None:
        self._raw(self.rng.choice(self.tx.sent_data), "replay")
        self.expect["replay"] += 1  # Duplicate or TooOld, by where the legit window is

    # ---------------------------------------------------------------- Hellos

    def _hello(self, hello: Hello, category: str) -> None:
        """A Hello under the policy's hello key (counter 0): it passes the MAC."""
        self._raw(encode_datagrams(self.hello_key, hello, ATTACKER_ID, 0)[0], category)
        self.accepted += 1

    def _nonce(self) -> bytes:
        n = fresh_nonce()
        self.hello_nonces.add(n)
        return n

    def hello_replay(self) -> None:
        # The legitimate Hello again: answered with the open session's nonce, to its source
        # (the client's socket); nothing changes.
        self._raw(self.rng.choice(self.tx.sent_hellos), "hello-replay")
        self.accepted += 1
        self.expect["hello-replay"] += 1

    def hello_flood(self) -> None:
        # A new policy nonce of this robot: a new offer, or none within 25 ms of the last.
        self._hello(robot_shape(self.robot).hello(self._nonce()), "hello-flood")
        self.expect["hello-offer"] += 1

    def bad_hello(self) -> None:
        r = self.robot
        base = robot_shape(r).hello(self._nonce()).shape()
        v, dof, h, s, frame, servo = base
        case = self.rng.randrange(6)
        if case == 0:  # another robot, in range: the handshake refuses it
            other = self.rng.choice([(v, dof - 1, h, s, frame, servo), (v, dof, h - 1, s, frame, servo),
                                     (v, dof, h, s + 1, frame, servo), (v, dof, h, s, 2 * frame, servo),
                                     (v, dof, h, s, frame, servo // 2)])
            hello, reason, answered = Hello(*other, self._nonce()), RejectReason.WrongShape, True
        elif case == 1:  # another version in the body (the datagram's is 4)
            hello, reason, answered = Hello(self.rng.choice([0, 1, 2, 3, 255]), *base[1:], self._nonce()), RejectReason.BadVersion, True
        elif case == 2:  # a zero nonce
            hello, reason, answered = Hello(*base, NO_SESSION), RejectReason.WrongShape, True
        elif case == 3:  # out of range: s > h, or a zero DoF, H or s
            bad = self.rng.choice([(v, dof, h, h + 1, frame, servo), (v, 0, h, s, frame, servo),
                                   (v, dof, 0, s, frame, servo), (v, dof, h, 0, frame, servo)])
            hello, reason, answered = Hello(*bad, self._nonce()), RejectReason.WrongShape, False
        else:  # periods: δ zero, or not dividing Δ
            bad = self.rng.choice([(v, dof, h, s, frame, 0), (v, dof, h, s, frame, frame - 1), (v, dof, h, s, 0, servo)])
            hello, reason, answered = Hello(*bad, self._nonce()), RejectReason.OutOfLimits, False
        self._hello(hello, "hello-bad")
        self.expect[reason] += 1
        self.hello_refused[reason] += 1
        if answered:
            self.expect["hello-refusal-answered"] += 1

    def _auth_refused(
        self, datagrams: list[bytes], reason: RejectReason, category: str, offered: bool = False,
        split: bool = False, first_sent: Optional[float] = None,
    ) -> None:
        t0 = time.monotonic() if first_sent is None else first_sent
        for d in datagrams:
            self._raw(d, category)
        gap = time.monotonic() - t0
        if split or len(datagrams) > 1:
            self.max_gap = max(self.max_gap, gap)
            if gap > SLOW_GAP_S:
                self.slow[reason] += 1
        self.accepted += len(datagrams)
        self.expect[reason] += 1
        if split or len(datagrams) > 1:
            self.split[reason] += 1
        if offered:
            self.offered += 1

    def malformed(self) -> None:
        full = Chunk.from_frames(1, self._ctl_now(), self._frames(self.hold)).encode()
        body = full[: self.rng.randrange(8, 1440)]  # a truncated list: never decodes
        counter = self.sender.next_counter
        self.sender.next_counter += 1
        header = Header(Kind.CHUNK, ATTACKER_ID, counter, 0, 1, len(body)).emit()
        self._auth_refused([header + body + mac(self.key, header + body)], DropReason.Malformed, "malformed")

    def wrong_shape(self) -> None:
        r = self.robot
        h, dof = self.rng.choice([(r.h - 1, r.dof), (r.h, r.dof - 1), (1, r.dof), (r.h, 1)])
        frames = np.zeros((h, dof), np.float32)
        self._auth_refused(self.sender.encode(Chunk.from_frames(self.unknown(), self._ctl_now(), frames)), DropReason.WrongShape, "shape")

    def non_finite(self) -> None:
        f = self._frames(self.moving)
        f[self.rng.randrange(f.shape[0]), self.rng.randrange(f.shape[1])] = self.rng.choice([np.nan, np.inf, -np.inf])
        self._auth_refused(self._chunk(self.unknown(), self._ctl_now(), f), DropReason.NonFinite, "nonfinite")

    def out_of_limits(self) -> None:
        f = self._frames(self.hold)
        i = self.rng.randrange(self.robot.dof)
        f[self.rng.randrange(f.shape[0]), i] = self.rng.choice([self.robot.upper[i] + 0.01, self.robot.lower[i] - 0.01, 1e9])
        self._auth_refused(self._chunk(self.unknown(), self._ctl_now(), f), DropReason.OutOfLimits, "limits")

    def future(self) -> None:
        t = self._ctl_now() + self.rng.randint(100_000, 10_000_000)
        self._auth_refused(self._chunk(self.unknown(), t, self._frames(self.moving)), RejectReason.FromFuture, "future", offered=True)

    def unknown(self) -> int:
        self.unknown_id += 1
        return self.unknown_id

    def unknown_request(self) -> None:
        t = max(0, self._ctl_now() - self.rng.randint(0, 2_000_000))
        self._auth_refused(self._chunk(self.unknown(), t, self._frames(self.moving)), RejectReason.UnknownRequest, "unknown", offered=True)

    def fragments(self) -> None:
        ds = self._chunk(self.unknown(), self._ctl_now() - 10_000, self._frames(self.moving))
        assert len(ds) == 2
        case = self.rng.randrange(4)
        if case == 0:  # reordered: completes, then unknown request
            self._auth_refused([ds[1], ds[0]], RejectReason.UnknownRequest, "frag-reorder", offered=True)
        elif case == 1:  # duplicated first fragment
            t0 = time.monotonic()
            self._raw(ds[0], "frag-dup")
            self._raw(ds[0], "frag-dup")
            self.expect[DropReason.Duplicate] += 1
            self.expect["dup-fragments"] += 1
            self._auth_refused([ds[1]], RejectReason.UnknownRequest, "frag-dup", offered=True, split=True, first_sent=t0)
            self.accepted += 1
        elif case == 2:  # second fragment disagrees on the body length
            bad = bytearray(ds[1])
            struct.pack_into("<H", bad, 14, struct.unpack_from("<H", bad, 14)[0] + 1)
            bad = bytes(bad[:-16]) + b"\x00"
            bad = bad + mac(self.key, bad)
            self._raw(ds[0], "frag-mismatch")
            self.accepted += 1
            self._auth_refused([bad], DropReason.FragmentMismatch, "frag-mismatch")
            self.incomplete += 1
        else:  # the second fragment is lost
            self._raw(ds[0], "frag-lost")
            self.accepted += 1
            self.incomplete += 1

    def senders(self) -> None:
        sid = 3 + self.extra_senders % 6  # 3 and 4 find the last two windows; 5..8 none
        self.extra_senders += 1
        d = Sender(self.key, sid, self.sender.next_counter).encode(Status(RunState.Idle, 0, StatusCounters()))[0]
        self.sender.next_counter += 1
        self._raw(d, "senders")
        if sid <= 4:
            self.accepted += 1
            self.expect["status-accepted"] += 1
        else:
            self.expect[DropReason.TooManySenders] += 1

    def stale(self, request_id: int, t_obs: int) -> None:
        # A request's id with an older t_obs: it answers no request in flight (section 8,
        # Chunk), whatever its age, and the request stays in flight.
        ds = self._chunk(request_id, t_obs - 3_000_000, self._frames(self.moving))
        self._auth_refused(ds, RejectReason.UnknownRequest, "t_obs-mismatch", offered=True)

    CATEGORIES = [
        (random_bytes, 10), (bit_flips, 15), (truncation, 7), (oversize, 6), (bad_mac, 7),
        (wrong_version, 4), (wrong_kind, 4), (bad_fragment, 3), (replay, 12), (malformed, 4),
        (wrong_shape, 3), (non_finite, 5), (out_of_limits, 5), (future, 3), (unknown_request, 3),
        (fragments, 7), (senders, 2), (hello_replay, 1), (hello_flood, 2), (bad_hello, 2),
    ]

    def one(self) -> None:
        fns, weights = zip(*self.CATEGORIES)
        self.rng.choices(fns, weights)[0](self)


def machine_ticks() -> tuple[int, int, int]:
    """(idle + iowait, steal, total) clock ticks of all CPUs so far, from /proc/stat."""
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:]]
    return v[3] + v[4], v[7], sum(v[:8])


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far, s."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@unittest.skipIf(os.environ.get("SEAM_SKIP_ATTACK"), "SEAM_SKIP_ATTACK set")
class HostileInput(unittest.TestCase):
    @classmethod
    def setUpClass(cls) -> None:
        binary = seam_bin()
        cls.robot = r = robot_config(binary)
        shape = robot_shape(r)
        # Stopped with SIGTERM once done; --duration only bounds a run gone wrong. --rt asks
        # for SCHED_FIFO (granted to root; a refusal is a warning and the loop-period check
        # then relies on the daemon's CPU time alone).
        cls.daemon = d = Daemon(binary, duration_s=150.0, extra=["--rt"])
        # The attacker needs about 50 µs of CPU per datagram; on a busy machine a raised
        # priority keeps the run inside its time budget (refused without privileges).
        nice = os.getpriority(os.PRIO_PROCESS, 0)
        try:
            os.setpriority(os.PRIO_PROCESS, 0, ATTACKER_NICE)
        except PermissionError:
            pass
        try:
            cls._run(shape)
        except BaseException:
            d.close()
            raise
        finally:
            try:
                os.setpriority(os.PRIO_PROCESS, 0, nice)
            except PermissionError:
                pass

    @classmethod
    def _run(cls, shape: RobotShape) -> None:
        d, r = cls.daemon, cls.robot
        tx = RecordingUdp(d.addr)
        client = Client(d.addr, d.key, shape=shape, transport=tx)
        cls.client = client
        connect(client, d.port)
        req = client.recv_request(timeout=5.0)
        assert req is not None, "no request from the daemon"
        hold = req.state.copy()
        cls.hold = hold
        cls.legit_chunks = 0
        cls.legit_slow = 0
        attack = Attack(d.key, r, hold, client, tx, seed=20240601)
        cls.tx = tx
        cls.attack = attack

        def answer(rq) -> None:
            if rq.request_id % STALE_EVERY == 0 and rq.t_obs_us >= 3_000_000:
                attack.stale(rq.request_id, rq.t_obs_us)
                return
            t0 = time.monotonic()
            client.send_chunk(rq.request_id, rq.t_obs_us, np.tile(hold, (rq.h, 1)))
            if time.monotonic() - t0 > SLOW_GAP_S:
                cls.legit_slow += 1
            cls.legit_chunks += 1

        def legit_only(seconds: float) -> None:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                if client.sync_once(timeout=1.0) is None:
                    raise AssertionError("time-sync reply lost")
                while (rq := client.recv_request(timeout=0.0)) is not None:
                    answer(rq)
                client.poll(0.02)

        def mark() -> tuple[float, float, int, tuple[int, int, int]]:
            st = client.latest_status
            overruns = st.counters.servo_overruns if st else 0
            return time.monotonic(), cpu_seconds(d.proc.pid), overruns, machine_ticks()

        answer(req)
        cls.marks = [mark()]
        legit_only(BASELINE_S)
        cls.marks.append(mark())
        start = time.monotonic()
        barriers: deque[int] = deque()
        cls.batches = 0
        while attack.datagrams < ATTACK_DATAGRAMS:
            if time.monotonic() - start > MAX_ATTACK_S:
                raise AssertionError(f"attack too slow: {attack.datagrams} datagrams in {MAX_ATTACK_S} s")
            # Flow control: a sync request follows every batch; its reply proves the daemon
            # has read the batch off its socket. At most WINDOW batches are unconfirmed, so
            # the socket's receive buffer never overflows (the kernel would drop the excess
            # uncounted).
            if len(barriers) >= WINDOW and client.wait_sync(barriers.popleft(), timeout=2.0) is None:
                raise AssertionError("time-sync reply lost during the attack")
            while (rq := client.recv_request(timeout=0.0)) is not None:
                answer(rq)
            for _ in range(min(BATCH, ATTACK_DATAGRAMS - attack.datagrams)):
                attack.one()
            barriers.append(client.send_sync_request())
            cls.batches += 1
            ahead = attack.datagrams / MAX_RATE_PER_S - (time.monotonic() - start)
            if ahead > 0:
                time.sleep(ahead)
        for t1 in barriers:
            if client.wait_sync(t1, timeout=2.0) is None:
                raise AssertionError("time-sync reply lost during the attack")
        cls.attack_seconds = time.monotonic() - start
        cls.barriers = barriers
        cls.marks.append(mark())
        legit_only(SETTLE_S)
        cls.marks.append(mark())
        # A last barrier: everything sent so far has been read before the stop.
        if client.sync_once(timeout=2.0) is None:
            raise AssertionError("time-sync reply lost")
        d.proc.send_signal(signal.SIGTERM)
        cls.summary = d.wait(timeout=60)
        client.poll(0.2)
        client.close()
        cls.legit_datagrams = len(tx.sent_legit)
        cls.raw = tx.raw_sent
        out = os.environ.get("SEAM_ATTACK_SUMMARY")
        if out:  # for a closer look at a failed run
            import json

            with open(out, "w") as f:
                json.dump({"summary": cls.summary, "expect": {str(k): v for k, v in attack.expect.items()},
                           "split": {str(k): v for k, v in attack.split.items()}, "incomplete": attack.incomplete,
                           "legit_chunks": cls.legit_chunks, "marks": cls.marks}, f, indent=1)

    @classmethod
    def tearDownClass(cls) -> None:
        cls.daemon.close()

    def refused(self, reason: RejectReason) -> int:
        return self.summary["link"]["refused"][reason.name]

    def test_every_datagram_arrived(self) -> None:
        self.assertEqual(self.attack.datagrams, self.raw)
        self.assertGreaterEqual(self.raw, ATTACK_DATAGRAMS)
        self.assertEqual(self.summary["link"]["transport"]["rx"], self.raw + self.legit_datagrams)

    def victims(self) -> tuple[dict[str, int], int, int]:
        """Two-fragment messages the daemon dropped incomplete although both fragments were
        sent: per expected reason (attack), and legitimate chunks.

        Under the 50 ms reassembly timeout a message is lost if its second fragment is read
        more than 50 ms after its first: the sender was descheduled between the two sends
        (counted here as a slow pair when over 40 ms), or the daemon was between the two
        reads (a stall its summary shows). The first fragment then expires and the second
        starts a reassembly that expires too: the message counts twice in
        ``incomplete_dropped`` and never reaches its refusal. The accounting must still be
        exact, and every loss explained by a slow pair or a daemon stall."""
        a = self.attack
        t = self.summary["timing"]
        daemon_stall = max(t["work_us"]["max"], t["wake_latency_us"]["max"] + t["period_us"]) > 46_000
        missing = {r.name: a.expect[r] - self.refused(r) for r in RejectReason
                   if r not in (RejectReason.Duplicate, RejectReason.TooOld)}
        for r in RejectReason:
            if r.name in missing:
                self.assertGreaterEqual(missing[r.name], 0, r.name)
                bound = a.split[r] if daemon_stall else a.slow[r]
                self.assertLessEqual(missing[r.name], bound, f"{r.name}: lost {missing[r.name]}, slow pairs {a.slow[r]}")
        legit = self.legit_chunks - self.summary["controller"]["chunks_executed"]
        self.assertGreaterEqual(legit, 0)
        self.assertLessEqual(legit, self.legit_chunks if daemon_stall else self.legit_slow)
        lost = sum(missing.values()) + legit
        self.assertEqual(self.summary["link"]["incomplete_dropped"], a.incomplete + 2 * lost)
        return missing, sum(missing.values()), legit

    def test_refusals_count_for_count(self) -> None:
        a = self.attack
        missing, _, _ = self.victims()
        exact = [r for r in RejectReason if r not in (RejectReason.Duplicate, RejectReason.TooOld)]
        got = {r.name: self.refused(r) + missing[r.name] for r in exact}
        want = {r.name: a.expect[r] for r in exact}
        self.assertEqual(got, want)
        replays = self.refused(RejectReason.Duplicate) + self.refused(RejectReason.TooOld)
        self.assertEqual(replays, a.expect["replay"] + a.expect["dup-fragments"])
        self.assertGreaterEqual(self.refused(RejectReason.Duplicate), a.expect["dup-fragments"])
        # Every attack datagram is refused before the replay window is updated (checks 1–9),
        # or passes it (and may still be refused later: reassembly, body, shape, values,
        # scheduler); a Hello passes its MAC and skips the window, its refusals (BadVersion
        # of the body's version among them) come after.
        before_window = sum(self.refused(r) for r in RejectReason if r <= RejectReason.TooManySenders)
        self.assertEqual(before_window - a.hello_refused[RejectReason.BadVersion] + a.accepted, a.datagrams)

    def test_link_counters_add_up(self) -> None:
        link, a = self.summary["link"], self.attack
        self.victims()  # incomplete_dropped
        self.assertEqual(link["datagrams_accepted"], self.legit_datagrams + a.accepted)
        self.assertEqual(link["statuses_received"], a.expect["status-accepted"])
        pre_mac = (RejectReason.Truncated, RejectReason.Oversized, RejectReason.BadMagic, RejectReason.BadVersion,
                   RejectReason.UnknownKind, RejectReason.BadFragment, RejectReason.BadMac)
        authenticated_refusals = sum(self.refused(r) for r in RejectReason if r not in pre_mac)
        # Every refusal of a datagram of the session is answered by a Reject (or suppressed
        # by the rate limit); no Hello is ever answered with one.
        hello_refusals = sum(n for r, n in a.hello_refused.items() if r not in pre_mac)
        self.assertEqual(link["rejects_sent"] + link["rejects_suppressed"], authenticated_refusals - hello_refusals)
        self.assertEqual(sum(self.client.stats.rejects_received.values()), link["rejects_sent"])

    def test_hellos_answered_as_section_13_says(self) -> None:
        link, a, st = self.summary["link"], self.attack, self.client.stats
        print(f"\n  hellos: answered {link['hellos']} (1 legitimate, {a.expect['hello-replay']} replays of it, "
              f"the rest of {a.expect['hello-offer']} flood offers), suppressed {link['hellos_suppressed']}, "
              f"refusals answered {a.expect['hello-refusal-answered']}; sessions {link['sessions']}; "
              f"client: received {st.hellos_received}, unsolicited {st.hellos_unsolicited}", end=" ")
        self.assertGreater(min(a.expect["hello-replay"], a.expect["hello-offer"], a.expect["hello-refusal-answered"]), 100)
        # The legitimate Hello, its replays and the flood were answered with an offer (or
        # the open session's nonce), except the new offers within 25 ms of another.
        self.assertEqual(link["hellos"] + link["hellos_suppressed"], 1 + a.expect["hello-replay"] + a.expect["hello-offer"])
        self.assertGreater(link["hellos_suppressed"], 0)
        self.assertEqual(link["sessions"], 1)
        self.assertEqual((st.sessions, st.sessions_lost, st.hellos_refused), (1, 0, 0))
        self.assertIsNone(self.client.refusal)
        # Every answer went to the Hello's source (the client's socket).
        self.assertEqual(st.hellos_received, link["hellos"] + a.expect["hello-refusal-answered"])
        self.assertEqual(len(self.tx.hellos_received), st.hellos_received)
        r = Receiver(hello_key(self.daemon.key, Role.CONTROLLER), LinkConfig(self.robot.dof, self.robot.h))
        answers = [r.receive(0, d).message for d in self.tx.hellos_received]
        np_, nc = self.client.session_nonces
        zero = [h for h in answers if h.nonce == NO_SESSION]
        self.assertEqual(len(zero), a.expect["hello-refusal-answered"])
        self.assertTrue(all(h.echo in a.hello_nonces or h.echo == NO_SESSION for h in zero))
        to_session = [h for h in answers if h.echo == np_]
        self.assertEqual(len(to_session), 1 + a.expect["hello-replay"])
        self.assertEqual({h.nonce for h in to_session}, {nc}, "the replays were answered with the open session's nonce")
        offers = [h for h in answers if h.nonce not in (NO_SESSION, nc)]
        self.assertEqual(len(offers), link["hellos"] - 1 - a.expect["hello-replay"])
        self.assertTrue(all(h.echo in a.hello_nonces for h in offers))
        self.assertEqual(st.hellos_unsolicited, st.hellos_received - len(to_session))

    def test_legit_chunks_all_executed(self) -> None:
        c = self.summary["controller"]
        a = self.attack
        missing, _, legit_lost = self.victims()
        self.assertGreater(self.legit_chunks, 10)
        self.assertEqual(c["chunks_executed"], self.legit_chunks - legit_lost)
        offered_lost = sum(missing[r.name] for r in (RejectReason.FromFuture, RejectReason.UnknownRequest, RejectReason.Stale))
        self.assertEqual(c["chunks_received"], c["chunks_executed"] + a.offered - offered_lost)
        self.assertEqual(c["chunks_stale"], a.expect[RejectReason.Stale] - missing["Stale"])
        self.assertEqual(c["chunks_rejected"], a.expect[RejectReason.FromFuture] + a.expect[RejectReason.UnknownRequest]
                         - missing["FromFuture"] - missing["UnknownRequest"])
        # Rejects naming a counter of a legitimate chunk are all answers to the attacker's
        # replays of it (Duplicate/TooOld); none refuses the chunk itself.
        ours = [n for n in self.client.rejects if n.ours is not None]
        self.assertEqual([n for n in ours if n.reason not in (RejectReason.Duplicate, RejectReason.TooOld)], [])
        self.assertEqual((c["faults"], c["timeouts"]), (0, 0))
        if legit_lost == 0:
            self.assertEqual(c["underruns"], 0)

    def test_targets_never_move(self) -> None:
        targets = rpdo1_targets(self.daemon.can_log, self.robot)
        self.assertEqual(self.summary["can_log"]["dropped"], 0)
        for j in self.robot.joints:
            t = targets[j.index]
            want = round(float(self.hold[j.index]) * j.counts_per_unit)
            self.assertGreater(len(t), 1000, j.name)
            self.assertEqual((int(t.min()), int(t.max())), (want, want), j.name)
        self.assertEqual(self.summary["limits"]["violations"], 0)

    def phase(self, i: int) -> tuple[float, float, int]:
        """(seconds, CPU seconds of the daemon, servo overruns per its Status) of phase i:
        0 baseline, 1 attack, 2 settle."""
        (t0, c0, o0, _), (t1, c1, o1, _) = self.marks[i], self.marks[i + 1]
        return t1 - t0, c1 - c0, o1 - o0

    def machine(self, i: int) -> tuple[float, float]:
        """(idle, steal) fraction of the machine's CPU time during phase i."""
        (i0, s0, n0), (i1, s1, n1) = self.marks[i][3], self.marks[i + 1][3]
        total = max(1, n1 - n0)
        return (i1 - i0) / total, (s1 - s0) / total

    def test_loop_keeps_its_period(self) -> None:
        period = self.summary["timing"]["period_us"]
        bt, bc, _ = self.phase(0)
        at, ac, _ = self.phase(1)
        extra_per_period = (ac / at - bc / bt) * period
        # What the flood costs the loop, in CPU per servo period, measured from the
        # daemon's own CPU time (independent of what else the machine runs).
        self.assertLess(extra_per_period, 0.25 * period, f"attack adds {extra_per_period:.0f} µs CPU per {period} µs period")
        idle, steal = self.machine(1)
        if self.summary["rt"]["sched_fifo_priority"] is not None and idle >= 0.2 and steal < 0.02:
            # Under SCHED_FIFO, on a machine with CPU to spare and no hypervisor steal, the
            # loop is not held up by the rest of the machine (the attacker included), so
            # its overruns are its own: at most 1 % of the attack's periods (per its Status
            # counts, 1 s resolution), and the work per period stays well inside it. On a
            # saturated machine (no idle time, steal) the figures are reported only.
            _, _, overruns = self.phase(1)
            self.assertLessEqual(overruns, 0.01 * at * 1e6 / period, f"{overruns} overruns in {at:.1f} s")
            self.assertLess(self.summary["timing"]["work_us"]["p99"], period / 2)
        self.assertTrue(self.summary["stop"]["at_rest"])
        self.assertEqual(self.summary["stop"]["reason"], "signal")

    def test_report(self) -> None:
        t, a = self.summary["timing"], self.attack
        s = self.summary
        period = t["period_us"]
        phases = []
        for i, name in enumerate(("baseline", "attack", "settle")):
            secs, cpu, over = self.phase(i)
            idle, steal = self.machine(i)
            phases.append(f"{name} {secs:.1f} s: daemon CPU {100 * cpu / secs:.1f} % ({1e6 * cpu / secs * period / 1e6:.0f} µs per period), "
                          f"overruns +{over} (Status, 1 s resolution); machine idle {100 * idle:.0f} %, steal {100 * steal:.1f} %")
        bt, bc, _ = self.phase(0)
        at, ac, _ = self.phase(1)
        per_datagram = (ac - bc / bt * at) / a.datagrams * 1e6
        print(
            f"\n  attack: {a.datagrams} datagrams in {self.attack_seconds:.1f} s "
            f"({a.datagrams / self.attack_seconds:.0f}/s, {self.batches} batches of {BATCH}) + {self.legit_datagrams} legitimate"
            f"\n  categories: {dict(sorted(a.by_category.items()))}"
            f"\n  refused: { {k: v for k, v in s['link']['refused'].items() if v} }"
            f"\n  client: {self.client.stats}, its receiver dropped {self.client.receiver.counters.total_dropped()}"
            f"\n  link: rx {s['link']['transport']['rx']}, accepted {s['link']['datagrams_accepted']}, messages {s['link']['messages']}, "
            f"incomplete {s['link']['incomplete_dropped']}, rejects sent {s['link']['rejects_sent']} / suppressed {s['link']['rejects_suppressed']}"
            f"\n  two-fragment messages lost to the 50 ms reassembly timeout: "
            f"{self.victims()[1]} attack, {self.victims()[2]} legitimate; sender stalls over {SLOW_GAP_S * 1e3:.0f} ms "
            f"between fragments: {sum(a.slow.values())} attack, {self.legit_slow} legitimate (longest {a.max_gap * 1e3:.1f} ms)"
            f"\n  controller: received {s['controller']['chunks_received']}, executed {s['controller']['chunks_executed']} "
            f"(legit {self.legit_chunks}), stale {s['controller']['chunks_stale']}, rejected {s['controller']['chunks_rejected']}"
            f"\n  " + "\n  ".join(phases) +
            f"\n  daemon CPU per attack datagram ≈ {per_datagram:.1f} µs"
            f"\n  loop (whole run): {t['periods']} periods, overruns {t['overruns']}, skipped {t['skipped']}, "
            f"work p99 {t['work_us']['p99']} µs, max {t['work_us']['max']} µs; wake latency p99 {t['wake_latency_us']['p99']} µs; "
            f"period error p99 {t['period_error_us']['p99']} µs"
        )
        self.assertGreater(t["periods"], 0)


if __name__ == "__main__":
    unittest.main()
