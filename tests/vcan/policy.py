#!/usr/bin/env python3
"""A policy server for the vcan motion run: answers a seam daemon's inference requests with
smooth chunks, through the seam_client package.

Usage: policy.py --addr HOST:PORT --key FILE --config CONFIG_JSON --duration S
                 [--ready FILE] [--stop-file FILE] [--connect-timeout S] [--out JSON] [--seed N]

CONFIG_JSON is `seam config show --json`. From the state in the first request, every DoF
follows x(t) = x0 + A (1 - cos(w t)) / 2 toward the side of its range with more room, with
A a fraction of its range and w chosen so that the motion uses at most half of its vmax,
amax and jmax. Frame j of a chunk is that trajectory at t_obs + j Δ (controller time, as
the request carries it); each chunk also drifts from the trajectory by a small seeded
amount growing over its frames (the inter-chunk disagreement a model has), so
consecutive chunks differ over their overlap and async-blend has something to blend.
Positions are clipped to the joint limits.

Writes --ready once the imports are done (the VM is slow to import numpy), retries the
connection until --connect-timeout, serves for --duration or until --stop-file exists, and
writes its figures to --out.
Exit 0 only if it connected and sent at least one chunk.
"""

import argparse
import json
import math
import os
import random
import sys
import time

import numpy as np
import seam_client
from seam_client import Client, RobotShape, serve


def trajectories(cfg, x0, fraction):
    """Per DoF (x0, amplitude with sign, w) for the motion from state x0."""
    out = []
    for d, x in zip(cfg["dofs"], x0):
        lo, hi = float(d["min"]), float(d["max"])
        rng = hi - lo
        up, down = hi - x, x - lo
        room = max(up, down)
        amp = min(fraction * rng, 0.8 * room)
        half = max(amp / 2.0, 1e-12)
        w = min(
            0.5 * float(d["vmax"]) / half,
            math.sqrt(0.5 * float(d["amax"]) / half),
            (0.5 * float(d["jmax"]) / half) ** (1.0 / 3.0),
            2.0 * math.pi / 2.5,  # at most one cycle in 2.5 s
        )
        out.append((float(x), amp if up >= down else -amp, w))
    return out


def main(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--addr", required=True)
    p.add_argument("--key", required=True)
    p.add_argument("--config", required=True)
    p.add_argument("--duration", type=float, required=True)
    p.add_argument("--ready")
    p.add_argument("--stop-file", help="stop serving once this file exists")
    p.add_argument("--connect-timeout", type=float, default=60.0)
    p.add_argument("--out")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--fraction", type=float, default=0.15, help="amplitude, fraction of the range")
    p.add_argument("--drift", type=float, default=0.02, help="per-chunk drift, fraction of the amplitude")
    a = p.parse_args(argv)

    with open(a.config, encoding="utf-8") as f:
        cfg = json.load(f)
    dof, h, s = int(cfg["dof"]), int(cfg["H"]), int(cfg["s"])
    frame_us = round(1e6 / float(cfg["frame_hz"]))
    servo_us = round(1e6 / float(cfg["servo_hz"]))
    lower = np.array([float(d["min"]) for d in cfg["dofs"]])
    upper = np.array([float(d["max"]) for d in cfg["dofs"]])
    host, _, port = a.addr.rpartition(":")
    if a.ready:
        with open(a.ready, "w", encoding="ascii") as f:
            f.write(f"seam_client {seam_client.__version__} numpy {np.__version__}\n")

    figs = {"connected": False, "connect_attempts": 0, "chunks_sent": 0}
    shape = RobotShape(dof=dof, h=h, s=s, frame_period_us=frame_us, servo_period_us=servo_us)
    with Client((host, int(port)), key=a.key, shape=shape) as client:
        deadline = time.monotonic() + a.connect_timeout
        t_start = time.monotonic()
        while time.monotonic() < deadline and not (a.stop_file and os.path.exists(a.stop_file)):
            figs["connect_attempts"] += 1
            try:
                figs["sync_samples"] = client.connect(sync_samples=8, timeout=0.25)
            except TimeoutError:
                continue
            if client.peer_hello is not None:
                figs["connected"] = True
                break
        figs["connect_s"] = round(time.monotonic() - t_start, 3)
        print(f"policy: connected={figs['connected']} after {figs['connect_attempts']} attempt(s), "
              f"{figs['connect_s']} s", flush=True)
        if not figs["connected"]:
            print("policy: no Hello from the controller", file=sys.stderr)
            _write(a.out, figs)
            return 1

        plan = {}
        rng = random.Random(a.seed)
        frame_s = frame_us * 1e-6

        def policy(req):
            if not plan:
                plan["t0"] = req.t_obs_us
                plan["traj"] = trajectories(cfg, req.state, a.fraction)
            t0, traj = plan["t0"], plan["traj"]
            rng.seed(a.seed * 1_000_003 + req.request_id)
            frames = np.empty((req.h, dof))
            ramp = np.arange(req.h) / max(1, req.h - 1)
            for i, (x0, amp, w) in enumerate(traj):
                tau = (req.t_obs_us - t0) * 1e-6 + np.arange(req.h) * frame_s
                tau = np.maximum(tau, 0.0)
                x = x0 + amp * (1.0 - np.cos(w * tau)) / 2.0
                x += rng.uniform(-1.0, 1.0) * a.drift * abs(amp) * ramp
                frames[:, i] = x
            return np.clip(frames, lower, upper)

        stop = (lambda: os.path.exists(a.stop_file)) if a.stop_file else None
        stats = serve(client, policy, duration_s=a.duration, stop=stop)
        status = client.status(timeout=0.2)
        ptimes = list(getattr(stats, "policy_us", None) or getattr(stats, "policy_time_us", None) or [])
        figs.update({
            "requests": stats.requests,
            "chunks_sent": stats.chunks_sent,
            "policy_errors": stats.policy_errors,
            "policy_time_us_max": max(ptimes, default=0),
            "policy_time_us_median": sorted(ptimes)[len(ptimes) // 2] if ptimes else 0,
            "requests_superseded": client.stats.requests_superseded,
            "rejects": {r.name: n for r, n in client.stats.rejects_received.items()},
            "statuses_received": client.stats.statuses_received,
            "status": None if status is None else {
                "state": status.state.name,
                **{k: getattr(status.counters, k) for k in (
                    "requests_sent", "chunks_received", "chunks_executed", "chunks_stale",
                    "chunks_rejected", "underruns", "timeouts", "faults", "servo_overruns")
                   if hasattr(status.counters, k)},
            },
        })
    print("policy: " + json.dumps(figs, sort_keys=True), flush=True)
    _write(a.out, figs)
    return 0 if figs["chunks_sent"] > 0 else 1


def _write(path, figs):
    if path:
        with open(path, "w", encoding="utf-8") as f:
            json.dump(figs, f, indent=1, sort_keys=True, default=str)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
