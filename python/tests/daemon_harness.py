"""Starting `seam run --can sim` on loopback UDP for the daemon tests, and reading back its
JSON summary and its candump log."""

from __future__ import annotations

import json
import math
import os
import secrets
import socket
import subprocess
import tempfile
import time
import unittest
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np


def seam_bin() -> str:
    """The daemon binary from ``SEAM_BIN``; skips the calling test when unset (run the
    tests through ``python/run_tests.sh``, which sets it)."""
    if os.environ.get("SEAM_SKIP_DAEMON"):
        raise unittest.SkipTest("daemon tests disabled (run_tests.sh --unit)")
    path = os.environ.get("SEAM_BIN")
    if not path:
        raise unittest.SkipTest("SEAM_BIN is not set: run python/run_tests.sh to build and test against `seam run`")
    if not os.access(path, os.X_OK):
        raise AssertionError(f"SEAM_BIN={path} is not an executable")
    return path


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Joint:
    """One DoF of `seam config show --json`."""

    index: int
    name: str
    bus: str
    node: int
    counts_per_unit: float
    min: float
    max: float
    vmax: float
    amax: float
    jmax: float


@dataclass
class Robot:
    """The parts of the resolved configuration the tests use."""

    dof: int
    h: int
    s: int
    frame_hz: int
    servo_hz: int
    joints: list[Joint]

    @property
    def lower(self) -> np.ndarray:
        return np.array([j.min for j in self.joints])

    @property
    def upper(self) -> np.ndarray:
        return np.array([j.max for j in self.joints])


def robot_config(binary: str) -> Robot:
    """`seam config show --json` of the default robot."""
    out = subprocess.run([binary, "config", "show", "--json"], check=True, capture_output=True, text=True, timeout=60)
    d = json.loads(out.stdout)
    joints = [
        Joint(j["index"], j["name"], j["bus"], j["node"], j["counts_per_unit"], j["min"], j["max"], j["vmax"], j["amax"], j["jmax"])
        for j in d["dofs"]
    ]
    return Robot(d["dof"], d["H"], d["s"], d["frame_hz"], d["servo_hz"], joints)


class Daemon:
    """`seam run` in a subprocess, with its own key file and CAN log in a temp dir."""

    def __init__(
        self,
        binary: str,
        duration_s: float,
        method: str = "async-blend",
        extra: Optional[list[str]] = None,
        key: Optional[bytes] = None,
        port: Optional[int] = None,
    ) -> None:
        self.dir = Path(tempfile.mkdtemp(prefix="seam-daemon-"))
        self.key = key if key is not None else secrets.token_bytes(32)
        self.key_file = self.dir / "link.key"
        self.key_file.write_text(self.key.hex() + "\n")
        self.can_log = self.dir / "can.log"
        self.port = free_udp_port() if port is None else port
        self.addr = ("127.0.0.1", self.port)
        self.cmd = [
            binary, "run", "--can", "sim", "--method", method,
            "--upstream", f"udp:127.0.0.1:{self.port}", "--key", str(self.key_file),
            "--duration", str(duration_s), "--json", "--can-log", str(self.can_log),
        ] + (extra or [])
        self.stderr_path = self.dir / "stderr.log"
        self._stderr = open(self.stderr_path, "wb")
        self.started = time.monotonic()
        self.proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=self._stderr)
        self.summary: Optional[dict] = None

    def stderr_tail(self, lines: int = 30) -> str:
        """The end of the daemon's log."""
        if not self._stderr.closed:
            self._stderr.flush()
        text = self.stderr_path.read_text(errors="replace").splitlines()
        return "\n".join(text[-lines:])

    def wait(self, timeout: float) -> dict:
        """Waits for the exit and returns the JSON summary; raises with the log if the
        daemon failed."""
        try:
            out, _ = self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, _ = self.proc.communicate()
            raise AssertionError(f"seam run did not exit in {timeout} s\n{self.stderr_tail()}")
        self._stderr.close()
        try:
            self.summary = json.loads(out)
        except json.JSONDecodeError as e:
            raise AssertionError(f"seam run exited {self.proc.returncode} without a JSON summary ({e})\n{self.stderr_tail()}")
        if self.proc.returncode != 0:
            raise AssertionError(f"seam run exited {self.proc.returncode}\n{self.stderr_tail()}")
        return self.summary

    def close(self) -> None:
        """Kills the daemon if still running and removes the temp dir."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate()
        if not self._stderr.closed:
            self._stderr.close()
        for p in self.dir.iterdir():
            p.unlink()
        self.dir.rmdir()


def udp_bound(port: int) -> bool:
    """True once some socket is bound to UDP ``port`` (read from /proc/net/udp)."""
    want = f":{port:04X}"
    with open("/proc/net/udp") as f:
        return any(line.split()[1].endswith(want) for line in f.readlines()[1:])


def connect(client, port: int, timeout_s: float = 10.0, sync_samples: int = 32) -> int:
    """Opens a session with a daemon that may still be starting: waits until the daemon's
    port is bound (so the Hello is not sent into the void), then connects (the Hello is
    repeated every second until answered), retrying until a time-sync reply arrives;
    returns the number of exchanges that succeeded."""
    deadline = time.monotonic() + timeout_s
    while not udp_bound(port):
        if time.monotonic() > deadline:
            raise TimeoutError(f"nothing bound to UDP port {port} after {timeout_s} s")
        time.sleep(0.01)
    while True:
        try:
            return client.connect(sync_samples=sync_samples, timeout=0.5, handshake_timeout=max(0.1, deadline - time.monotonic()))
        except TimeoutError:
            if time.monotonic() > deadline:
                raise


def robot_shape(robot: Robot):
    """The :class:`seam_client.RobotShape` of ``robot`` (what the daemon's Hello names)."""
    from seam_client import RobotShape

    return RobotShape(robot.dof, robot.h, robot.s, 1_000_000 // robot.frame_hz, 1_000_000 // robot.servo_hz)


def rpdo1_targets(log: Path, robot: Robot) -> dict[int, np.ndarray]:
    """Every RPDO1 target position (counts) per DoF index, in log order, from a candump log
    (``(sec.usec) bus 2NN#CCCCTTTTTTTT``)."""
    by_key = {(j.bus, 0x200 + j.node): j.index for j in robot.joints}
    out: dict[int, list[int]] = {j.index: [] for j in robot.joints}
    with open(log) as f:
        for line in f:
            parts = line.split()
            if len(parts) != 3:
                continue
            ident, _, data = parts[2].partition("#")
            idx = by_key.get((parts[1], int(ident, 16)))
            if idx is None or len(data) < 12:
                continue
            raw = bytes.fromhex(data)
            out[idx].append(int.from_bytes(raw[2:6], "little", signed=True))
    return {k: np.array(v, dtype=np.int64) for k, v in out.items()}


def sine_policy(robot: Robot):
    """A policy answering with a slow 0.5 Hz sine around the first request's state, well
    inside every limit (2 % of the range, half the room to either end, a tenth of the
    velocity, acceleration and jerk limits): chunks that move the robot, smoothly."""
    omega = 2 * math.pi * 0.5
    frame_us = 1_000_000 // robot.frame_hz
    state: dict = {}

    def policy(req) -> np.ndarray:
        if "hold" not in state:
            r = robot
            hold = req.state.astype(np.float64)
            room = np.minimum(hold - r.lower, r.upper - hold).clip(min=0)
            vmax = np.array([j.vmax for j in r.joints])
            amax = np.array([j.amax for j in r.joints])
            jmax = np.array([j.jmax for j in r.joints])
            amp = np.minimum.reduce([
                0.02 * (r.upper - r.lower), 0.5 * room, 0.1 * vmax / omega,
                0.1 * amax / omega**2, 0.1 * jmax / omega**3,
            ])
            state.update(hold=hold, amp=amp, t0=req.t_obs_us)
        t = (req.t_obs_us - state["t0"] + frame_us * np.arange(req.h)) * 1e-6
        return state["hold"][None, :] + state["amp"][None, :] * np.sin(omega * t)[:, None]

    return policy


def quantile(values: list[float], q: float) -> float:
    """The ``q`` quantile (nearest rank) of ``values``."""
    s = sorted(values)
    return s[min(len(s) - 1, max(0, int(np.ceil(q * len(s))) - 1))]


class OneDaemonCase(unittest.TestCase):
    """A test class around one daemon run: ``setUpClass`` starts the daemon under test
    (``_start``: ``seam run`` for ``DURATION_S`` with ``EXTRA`` arguments) and calls
    ``_run(robot, daemon)`` once, the daemon is closed whatever happens; the tests then read
    what ``_run`` kept."""

    DURATION_S = 9.0
    EXTRA: list = []

    @classmethod
    def setUpClass(cls) -> None:
        binary = seam_bin()
        cls.robot = r = robot_config(binary)
        cls.daemon = d = cls._start(binary, r)
        try:
            cls._run(r, d)
        except BaseException:
            d.close()
            raise

    @classmethod
    def _start(cls, binary: str, robot: Robot) -> Daemon:
        """The daemon under test."""
        return Daemon(binary, cls.DURATION_S, extra=list(cls.EXTRA))

    @classmethod
    def tearDownClass(cls) -> None:
        cls.daemon.close()

    @classmethod
    def _run(cls, robot: Robot, daemon: Daemon) -> None:
        raise NotImplementedError

