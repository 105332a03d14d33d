#!/usr/bin/env python3
"""Check the commanded targets in a candump log against a robot's joint limits.

Usage:
  python3 tools/can_limits.py --dbc DBC --config CONFIG_JSON LOG [options]
  python3 tools/can_limits.py --self-test

CONFIG_JSON is the output of `seam config show --json`. LOG is a `candump -L` log
("(sec.usec) iface ID#DATA" per line) of every bus of the robot. Every frame whose
identifier the DBC knows is decoded with cantools; the RPDO1 frames of the configured nodes
give each DoF's target position (counts), the SYNC frames give the servo cycles, the TPDO1
frames the drives' statuswords and actual positions.

Interfaces are mapped to the configuration's buses with --bus IFACE=BUS (repeatable); an
interface without a mapping must carry a bus's own name. A frame on an interface that is
neither is an error.

What is checked, per DoF, on the targets sent while the controlword is "enable operation"
(the drive follows them), as backward differences at the servo period delta over runs of
consecutive cycles:

  v_m = D_m p / (m delta),  a_m = D_m^2 p / (m delta)^2,  j_m = D_m^3 p / (m delta)^3

for the stencil spacings m = 1, 2, 4, 8, 16, where D_m p[k] = p[k] - p[k-m]. For a command
that respects |v| <= vmax, |a| <= amax, |j| <= jmax at every cycle, v_m, a_m and j_m are
weighted averages of the per-cycle values and respect the same limits. The targets on the
bus are that command rounded to whole counts (an error of at most half a count q/2 per
sample, q = one count in units), which adds at most q/(m delta), 2q/(m delta)^2 and
4q/(m delta)^3: these are the allowances (for m = 1 they are the bound world/src/sim.rs
documents; larger m make the jerk check tight, since one count at 250 Hz is a jerk step of
1/(cpu delta^3)). A relative tolerance of 1e-6 covers float rounding. Positions must lie
within [min, max] widened by half a count.

On the wire, with the frames' own timestamps: on every bus no two SYNCs closer than
--min-sync-fraction (default 0.9) of the servo period (a missed deadline must be skipped,
never caught up), and each target's speed over the real interval since the previous one,
|Δp|/Δt, within vmax/0.9 (the 0.9-period spacing) plus half a count's worth, q/Δt. The
acceleration and jerk at the frames' times are reported, not checked: across a skipped
period the interval doubles while the increment stays one period's, so they are not
bounded by the period's limits.

Also checked: every configured node's RPDO1 is in the DBC and on the bus, every node reached
"operation enabled" (TPDO1 statusword), at most --max-gaps cycles without a node's RPDO1,
and that motion happened: at least --min-moving DoFs (default: all) moved their targets by at
least --min-travel of their range and their drives' actual positions by at least half that.

Prints figures per bus and per DoF, the largest ratios, and a final line
"CAN LIMITS: PASS ..." or "CAN LIMITS: FAIL ..."; exits 0 on PASS, 1 on FAIL, 2 on bad input.
"""

import argparse
import json
import math
import re
import sys

LINE = re.compile(r"^\((\d+)\.(\d{6})\)\s+(\S+)\s+([0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})#(R\d?|[0-9A-Fa-f]*)$")
SPACINGS = (1, 2, 4, 8, 16)
REL_TOL = 1e-6
SYNC_ID = 0x080
RPDO1_BASE = 0x200
TPDO1_BASE = 0x180
# Controlword bits 0-3 and 7 for "enable operation": switch on, enable voltage, quick stop
# (active low: 1 = no quick stop), enable operation; no fault reset.
CW_MASK, CW_ENABLE_OP = 0x008F, 0x000F
# Statusword (mask, value) of "operation enabled".
SW_MASK, SW_OP_ENABLED = 0x006F, 0x0027


class InputError(Exception):
    """Malformed input: the log, the configuration, the mapping or the DBC."""


def read_log(lines, what="log"):
    """Parses candump -L lines into (time_us, iface, can_id, data or None for remote)."""
    frames = []
    for n, raw in enumerate(lines, 1):
        line = raw.strip()
        if not line:
            continue
        m = LINE.match(line)
        if not m:
            raise InputError(f"{what}:{n}: not a candump -L line: {line!r}")
        data = m.group(5)
        if data.startswith("R"):
            payload = None
        elif len(data) % 2 or len(data) > 16:
            raise InputError(f"{what}:{n}: bad data field: {line!r}")
        else:
            payload = bytes.fromhex(data)
        t_us = int(m.group(1)) * 1_000_000 + int(m.group(2))
        frames.append((t_us, m.group(3), int(m.group(4), 16), payload))
    return frames


def load_config(cfg):
    """Validates the fields of `seam config show --json` that the check uses."""
    try:
        servo_hz = float(cfg["servo_hz"])
        buses = [b["name"] for b in cfg["buses"]]
        dofs = []
        for d in cfg["dofs"]:
            dof = {k: d[k] for k in ("name", "bus", "node", "unit", "counts_per_unit", "min", "max", "vmax", "amax", "jmax")}
            for k in ("counts_per_unit", "min", "max", "vmax", "amax", "jmax"):
                dof[k] = float(dof[k])
            dof["node"] = int(dof["node"])
            dofs.append(dof)
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(f"configuration JSON lacks or mangles a field: {e!r}") from e
    if not servo_hz > 0 or not dofs:
        raise InputError("configuration has no servo rate or no DoF")
    for d in dofs:
        if d["bus"] not in buses:
            raise InputError(f"DoF {d['name']}: unknown bus {d['bus']!r}")
        if not all(d[k] > 0 and math.isfinite(d[k]) for k in ("counts_per_unit", "vmax", "amax", "jmax")):
            raise InputError(f"DoF {d['name']}: non-positive counts_per_unit or limit")
    return servo_hz, buses, dofs


class Diffs:
    """Backward differences of one DoF's targets at one stencil spacing, with their maxima."""

    def __init__(self, m, dt, q, lim):
        self.m, self.h, self.q, self.lim = m, m * dt, q, lim
        self.allow = (q / self.h, 2 * q / self.h**2, 4 * q / self.h**3)
        # max |x|/limit and max excess over the allowance, per (v, a, j); violations.
        self.ratio = [0.0, 0.0, 0.0]
        self.excess = [-math.inf, -math.inf, -math.inf]
        self.worst = [None, None, None]
        self.violations = 0

    def run(self, xs, ts):
        """Checks one run of consecutive cycles (positions in units, timestamps)."""
        m, h = self.m, self.h
        for k in range(3 * m, len(xs)) if len(xs) > 3 * m else ():
            p0, p1, p2, p3 = xs[k - 3 * m], xs[k - 2 * m], xs[k - m], xs[k]
            vals = ((p3 - p2) / h, (p3 - 2 * p2 + p1) / h**2, (p3 - 3 * p2 + 3 * p1 - p0) / h**3)
            bad = False
            for i, x in enumerate(vals):
                r = abs(x) / self.lim[i]
                if r > self.ratio[i]:
                    self.ratio[i] = r
                e = (abs(x) - self.allow[i]) / self.lim[i]
                if e > self.excess[i]:
                    self.excess[i] = e
                    self.worst[i] = (ts[k], x)
                if e > 1.0 + REL_TOL:
                    bad = True
            if bad:
                self.violations += 1


def by_frame_time(xs, ts, q, lim, spacing):
    """Speed, acceleration and jerk ratios of one run over its frames' real intervals (s);
    returns (max ratios [v, a, j], samples whose speed exceeds vmax/spacing + q/Δt)."""
    ratio, beyond = [0.0, 0.0, 0.0], 0
    v_prev = a_prev = None
    for k in range(1, len(xs)):
        dt = (ts[k] - ts[k - 1]) * 1e-6
        if dt <= 0:
            v_prev = a_prev = None
            continue
        v = (xs[k] - xs[k - 1]) / dt
        ratio[0] = max(ratio[0], abs(v) / lim[0])
        if abs(v) > lim[0] / spacing * (1 + REL_TOL) + q / dt:
            beyond += 1
        if v_prev is not None:
            da = (ts[k] - ts[k - 2]) * 0.5e-6
            a = (v - v_prev[0]) / da
            ratio[1] = max(ratio[1], abs(a) / lim[1])
            if a_prev is not None:
                dj = (ts[k] + ts[k - 1] - ts[k - 2] - ts[k - 3]) * 0.25e-6
                ratio[2] = max(ratio[2], abs(a - a_prev) / dj / lim[2])
            a_prev = a
        v_prev = (v,)
    return ratio, beyond


def check(frames, cfg, db, mapping, min_moving=None, min_travel=0.01, max_gaps=0, out=print, min_sync_fraction=0.9):
    """Runs every check; returns (ok, summary dict)."""
    servo_hz, buses, dofs = load_config(cfg)
    dt = 1.0 / servo_hz
    iface_bus = {}
    for iface in sorted({f[1] for f in frames}):
        bus = mapping.get(iface, iface if iface in buses else None)
        if bus is None:
            raise InputError(f"interface {iface} is mapped to no bus (buses: {', '.join(buses)}; use --bus {iface}=BUS)")
        if bus not in buses:
            raise InputError(f"--bus {iface}={bus}: no such bus in the configuration")
        iface_bus[iface] = bus
    by_key = {(d["bus"], d["node"]): i for i, d in enumerate(dofs)}
    messages = {}
    for d in dofs:
        for cob, what in ((RPDO1_BASE, "RPDO1"), (TPDO1_BASE, "TPDO1")):
            try:
                messages[cob + d["node"]] = db.get_message_by_frame_id(cob + d["node"])
            except KeyError as e:
                raise InputError(f"DoF {d['name']}: the DBC has no {what} for node {d['node']} (0x{cob + d['node']:03X})") from e

    failures = []
    n = len(dofs)
    cycle = {b: 0 for b in buses}
    sync_times = {b: [] for b in buses}
    per_bus_frames = {b: 0 for b in buses}
    unknown_ids = {}
    # Per DoF: current run (positions, times, last cycle), finished runs, figures.
    runs = [[] for _ in range(n)]
    cur = [None] * n
    last_cycle = [None] * n
    gaps = [0] * n
    dup = [0] * n
    rpdo_total = [0] * n
    rpdo_enabled = [0] * n
    pos_bad = [0] * n
    tmin = [math.inf] * n
    tmax = [-math.inf] * n
    amin = [math.inf] * n
    amax_ = [-math.inf] * n
    op_enabled = [False] * n
    decode_errors = 0
    for t_us, iface, can_id, data in frames:
        bus = iface_bus[iface]
        per_bus_frames[bus] += 1
        if data is None:
            continue
        if can_id == SYNC_ID:
            cycle[bus] += 1
            sync_times[bus].append(t_us)
            continue
        node = can_id & 0x7F
        i = by_key.get((bus, node))
        base = can_id & 0x780
        if i is None or base not in (RPDO1_BASE, TPDO1_BASE):
            unknown_ids[can_id] = unknown_ids.get(can_id, 0) + 1
            continue
        try:
            sig = messages[can_id].decode(data, decode_choices=False)
        except Exception as e:  # noqa: BLE001 - any decoding failure is counted and reported
            decode_errors += 1
            if decode_errors <= 5:
                out(f"[limits] {iface} {can_id:03X}#{data.hex().upper()}: cantools cannot decode it: {e}")
            continue
        d = dofs[i]
        if base == TPDO1_BASE:
            if (int(sig["Statusword"]) & SW_MASK) == SW_OP_ENABLED:
                op_enabled[i] = True
                x = sig["PositionActual"] / d["counts_per_unit"]
                amin[i] = min(amin[i], x)
                amax_[i] = max(amax_[i], x)
            continue
        rpdo_total[i] += 1
        cw = int(sig["Controlword"])
        c = cycle[bus]
        if (cw & CW_MASK) != CW_ENABLE_OP:
            cur[i] = None
            last_cycle[i] = c
            continue
        rpdo_enabled[i] += 1
        x = sig["TargetPosition"] / d["counts_per_unit"]
        half = 0.5 / d["counts_per_unit"]
        if x < d["min"] - half - REL_TOL or x > d["max"] + half + REL_TOL:
            pos_bad[i] += 1
        tmin[i] = min(tmin[i], x)
        tmax[i] = max(tmax[i], x)
        if last_cycle[i] is not None and c == last_cycle[i]:
            dup[i] += 1
            cur[i] = None
        elif last_cycle[i] is not None and c > last_cycle[i] + 1 and cur[i] is not None:
            gaps[i] += 1
            cur[i] = None
        if cur[i] is None:
            cur[i] = ([], [])
            runs[i].append(cur[i])
        cur[i][0].append(x)
        cur[i][1].append(t_us)
        last_cycle[i] = c

    if decode_errors:
        failures.append(f"{decode_errors} frames cantools could not decode")
    # Cycle timing per bus, from candump's timestamps (informational: it shows how evenly the
    # daemon kept its servo period, not what the drives were commanded).
    bus_figs = {}
    for b in buses:
        st = sync_times[b]
        iv = sorted((y - x) for x, y in zip(st, st[1:]))
        fig = {"frames": per_bus_frames[b], "sync": len(st)}
        if iv:
            fig.update({
                "sync_interval_us_min": iv[0],
                "sync_interval_us_median": iv[len(iv) // 2],
                "sync_interval_us_p99": iv[min(len(iv) - 1, (len(iv) * 99) // 100)],
                "sync_interval_us_max": iv[-1],
                "rate_hz": (len(st) - 1) / ((st[-1] - st[0]) * 1e-6) if st[-1] > st[0] else 0.0,
            })
        bus_figs[b] = fig
        out(f"[limits] bus {b} ({', '.join(k for k, v in iface_bus.items() if v == b) or 'no interface'}): "
            f"{fig['frames']} frames, {fig['sync']} SYNC"
            + (f", SYNC interval min {fig['sync_interval_us_min']} us, median {fig['sync_interval_us_median']} us, "
               f"p99 {fig['sync_interval_us_p99']} us, max {fig['sync_interval_us_max']} us, {fig['rate_hz']:.1f} Hz"
               if iv else ""))
        if iv and iv[0] < min_sync_fraction * dt * 1e6:
            failures.append(f"bus {b}: two SYNCs {iv[0]} us apart, less than {min_sync_fraction} of the "
                            f"{dt * 1e6:.0f} us period")
    if unknown_ids:
        top = sorted(unknown_ids.items(), key=lambda kv: -kv[1])[:8]
        out("[limits] frames not checked (NMT, SDO, heartbeat, EMCY, TPDO2, other nodes): "
            + ", ".join(f"{k:03X} x{v}" for k, v in top) + (" ..." if len(unknown_ids) > 8 else ""))

    worst = {"v": (0.0, None), "a": (0.0, None), "j": (0.0, None)}
    wire = {"v": 0.0, "a": 0.0, "j": 0.0, "speed_beyond": 0}
    tight = {"a": (-math.inf, None), "j": (-math.inf, None)}
    violations_total = 0
    moving = 0
    dof_figs = []
    for i, d in enumerate(dofs):
        q = 1.0 / d["counts_per_unit"]
        lim = (d["vmax"], d["amax"], d["jmax"])
        stencils = [Diffs(m, dt, q, lim) for m in SPACINGS]
        wire_beyond = 0
        for xs, ts in runs[i]:
            for s in stencils:
                s.run(xs, ts)
            r, b = by_frame_time(xs, ts, q, lim, min_sync_fraction)
            for k, name in enumerate("vaj"):
                wire[name] = max(wire[name], r[k])
            wire_beyond += b
        wire["speed_beyond"] += wire_beyond
        if wire_beyond:
            failures.append(f"{d['name']}: {wire_beyond} targets faster than vmax/{min_sync_fraction} by frame time")
        viol = sum(s.violations for s in stencils) + pos_bad[i]
        violations_total += viol
        s1 = stencils[0]
        # The largest excess over the allowance across spacings is the strictest statement.
        ex = [max(s.excess[k] for s in stencils) for k in range(3)]
        for k, name in enumerate("vaj"):
            if s1.ratio[k] > worst[name][0]:
                worst[name] = (s1.ratio[k], d["name"])
        # Tight estimates: the ratio at the largest spacing the data allows, quantisation
        # allowance included in the bound (excess), for a and j.
        for k, name in ((1, "a"), (2, "j")):
            if ex[k] > tight[name][0]:
                tight[name] = (ex[k], d["name"])
        rng = d["max"] - d["min"]
        travel = tmax[i] - tmin[i] if rpdo_enabled[i] else 0.0
        act = amax_[i] - amin[i] if amax_[i] >= amin[i] else 0.0
        need = max(min_travel * rng, 20 * q)
        moved = travel >= need and act >= 0.5 * need
        moving += moved
        fig = {
            "name": d["name"], "bus": d["bus"], "node": d["node"], "rpdo1": rpdo_total[i],
            "rpdo1_enabled": rpdo_enabled[i], "runs": len(runs[i]), "gaps": gaps[i], "duplicates": dup[i],
            "op_enabled": op_enabled[i], "travel": travel, "actual_travel": act, "moved": moved,
            "ratio_m1": s1.ratio, "excess": ex, "violations": viol, "position_violations": pos_bad[i],
            "violations_by_spacing": {s.m: s.violations for s in stencils},
        }
        dof_figs.append(fig)
        out(f"[limits] {d['name']:<14} {d['bus']} node {d['node']}: {rpdo_enabled[i]}/{rpdo_total[i]} RPDO1 enabled, "
            f"{len(runs[i])} run(s), gaps {gaps[i]}, travel {travel:.4f} {d['unit']} (actual {act:.4f}), "
            f"m=1 v/a/j {s1.ratio[0]:.3f}/{s1.ratio[1]:.3f}/{s1.ratio[2]:.3f}, "
            f"beyond quantisation v/a/j {ex[0]:.3f}/{ex[1]:.3f}/{ex[2]:.3f}, violations {viol}")
        if rpdo_total[i] == 0:
            failures.append(f"{d['name']}: no RPDO1 (0x{RPDO1_BASE + d['node']:03X}) on {d['bus']}")
        elif rpdo_enabled[i] == 0:
            failures.append(f"{d['name']}: no RPDO1 with controlword enable operation")
        if not op_enabled[i]:
            failures.append(f"{d['name']}: its drive never reported operation enabled (TPDO1)")
        if gaps[i] + dup[i] > max_gaps:
            failures.append(f"{d['name']}: {gaps[i]} cycles without its RPDO1 and {dup[i]} with two (allowed {max_gaps})")
        if viol:
            failures.append(f"{d['name']}: {viol} limit violations ({pos_bad[i]} position)")
    want = n if min_moving is None else min_moving
    if moving < want:
        failures.append(f"only {moving} of {n} DoFs moved by {min_travel:.1%} of their range (need {want})")
    summary = {
        "frames": len(frames), "buses": bus_figs, "dofs": dof_figs, "moving_dofs": moving,
        "violations": violations_total,
        "max_ratio_m1": {k: v[0] for k, v in worst.items()},
        "max_excess": {"a": tight["a"][0], "j": tight["j"][0]},
        "by_frame_time": wire,
        "failures": failures,
    }
    out(f"[limits] max |v|/vmax {worst['v'][0]:.4f} ({worst['v'][1]}), per-cycle |a|/amax {worst['a'][0]:.4f} "
        f"({worst['a'][1]}), per-cycle |j|/jmax {worst['j'][0]:.4f} ({worst['j'][1]}) (these include quantisation)")
    out(f"[limits] beyond the quantisation allowance, over spacings {SPACINGS}: |a|/amax {tight['a'][0]:.4f} "
        f"({tight['a'][1]}), |j|/jmax {tight['j'][0]:.4f} ({tight['j'][1]})")
    out(f"[limits] by the frames' own times: max |v|/vmax {wire['v']:.4f} (checked against 1/{min_sync_fraction}, "
        f"{wire['speed_beyond']} beyond), |a|/amax {wire['a']:.4f}, |j|/jmax {wire['j']:.4f} (reported)")
    for f in failures:
        out(f"[limits] FAIL: {f}")
    ok = not failures
    out(f"CAN LIMITS: {'PASS' if ok else 'FAIL'}: {len(frames)} frames, {sum(rpdo_enabled)} targets checked on "
        f"{n} DoFs, {moving} moving, {violations_total} violations, max v/a/j ratio "
        f"{worst['v'][0]:.3f}/{max(0.0, tight['a'][0]):.3f}/{max(0.0, tight['j'][0]):.3f}")
    return ok, summary


def parse_mapping(items, buses=None):
    mapping = {}
    for item in items or []:
        for part in item.split(","):
            if not part:
                continue
            iface, sep, bus = part.partition("=")
            if not sep or not iface or not bus:
                raise InputError(f"--bus {part!r}: expected IFACE=BUS")
            mapping[iface] = bus
    return mapping


def load_dbc(path):
    try:
        import cantools
    except ImportError as e:
        raise InputError("the cantools Python package is missing (pip install cantools)") from e
    return cantools.database.load_file(path)


def self_test(dbc):
    """The checker passes a smooth log and fails a broken one, for each kind of break."""
    db = load_dbc(dbc)
    cfg = {
        "servo_hz": 250,
        "buses": [{"name": "can0"}],
        "dofs": [
            {"name": "j1", "bus": "can0", "node": 1, "unit": "rad", "counts_per_unit": 83443.02680376363,
             "min": -3.0, "max": 3.0, "vmax": 2.0, "amax": 10.0, "jmax": 100.0},
            {"name": "j2", "bus": "can0", "node": 2, "unit": "m", "counts_per_unit": 1e6,
             "min": 0.0, "max": 0.5, "vmax": 0.2, "amax": 1.0, "jmax": 10.0},
        ],
    }
    dt = 1 / 250

    def traj(dof, t):
        # A smooth move whose peak v, a, j are about 0.5, 0.3, 0.2 of the limits.
        if dof == 0:
            w = 2.0
            return 0.5 * math.sin(w * t) * (2.0 / w) * 0.5
        return 0.25 + 0.05 * math.sin(1.0 * t)

    def log(n=750, edit=None, cw=0x000F, sw=0x0037, iface="vcan0", shift=lambda k: 0):
        lines, t0 = [], 1_000_000_000
        for k in range(n):
            t = k * dt
            t0 = 1_000_000_000 + shift(k)
            for node in (1, 2):
                d = cfg["dofs"][node - 1]
                x = traj(node - 1, t)
                if edit:
                    x = edit(node - 1, k, x)
                counts = round(x * d["counts_per_unit"])
                data = int(cw).to_bytes(2, "little") + int(counts).to_bytes(4, "little", signed=True)
                lines.append((t0 + k * 4000 + node, f"{0x200 + node:03X}#{data.hex().upper()}"))
            lines.append((t0 + k * 4000 + 10, "080#"))
            for node in (1, 2):
                d = cfg["dofs"][node - 1]
                counts = round(traj(node - 1, max(0.0, t - dt)) * d["counts_per_unit"])
                data = int(sw).to_bytes(2, "little") + int(counts).to_bytes(4, "little", signed=True)
                lines.append((t0 + k * 4000 + 100 + node, f"{0x180 + node:03X}#{data.hex().upper()}"))
        return [f"({t // 1_000_000}.{t % 1_000_000:06d}) {iface} {fr}" for t, fr in lines]

    def run(lines, **kw):
        return check(read_log(lines), cfg, db, {"vcan0": "can0"}, out=lambda *_: None, **kw)

    ok, s = run(log())
    assert ok, s["failures"]
    assert s["violations"] == 0 and s["moving_dofs"] == 2
    cases = {
        "velocity step": lambda d, k, x: x + (0.04 * (k - 400) * dt if d == 0 and k > 400 else 0.0),
        "position jump": lambda d, k, x: x + (0.001 if d == 0 and k > 400 else 0.0),
        "out of range": lambda d, k, x: x + (0.3 if d == 1 and k > 600 else 0.0),
        "jerk spike": lambda d, k, x: x + (3e-5 * (k - 399) ** 2 if d == 0 and 399 < k < 404 else 0.0),
    }
    for name, edit in cases.items():
        ok, s = run(log(edit=edit))
        assert not ok and s["violations"] > 0, (name, s["failures"])
    # On the wire: one cycle sent 1 ms early (two SYNCs 3 ms apart at a 4 ms period) fails
    # the spacing; 0.3 ms early passes it. A ramp at 0.99 vmax sent with one interval of
    # 0.7 period moves 1.41 vmax by frame time: beyond vmax/0.9 as well.
    ok, s = run(log(shift=lambda k: -1000 if k == 400 else 0))
    assert not ok and any("SYNCs" in f for f in s["failures"]), s["failures"]
    assert s["violations"] == 0
    ok, s = run(log(shift=lambda k: -300 if k == 400 else 0))
    assert ok, s["failures"]
    ramp = lambda d, k, x: (0.99 * 2.0 * k * dt if d == 0 else x)  # noqa: E731
    ok, s = run(log(edit=ramp, n=300), min_sync_fraction=0.9)
    assert ok, s["failures"]
    ok, s = run(log(edit=ramp, n=300, shift=lambda k: -1200 if k == 150 else 0))
    assert not ok and s["by_frame_time"]["speed_beyond"] >= 1, s["failures"]
    assert abs(s["by_frame_time"]["v"] - 0.99 / 0.7) < 0.01, s["by_frame_time"]
    # A jerk pulse of +-1.5 jmax for 40 ms each (v and a stay inside their limits): hidden
    # in the quantisation allowance at m = 1 (4 counts/delta^3 is 7.5 jmax here), seen at
    # larger spacings. The same pulse at 0.9 jmax passes.
    def pulse(jerk):
        off, p, v, a = {}, 0.0, 0.0, 0.0
        for k in range(750):
            j = jerk if 400 <= k < 410 else -jerk if 410 <= k < 420 else 0.0
            a += j * dt
            v += a * dt
            p += v * dt
            off[k] = p
        return lambda d, k, x: x + (off[k] if d == 0 else 0.0)

    ok, s = run(log(edit=pulse(150.0)))
    assert not ok and s["violations"] > 0, "a jerk of 1.5 jmax passed"
    by_m = s["dofs"][0]["violations_by_spacing"]
    assert by_m[1] == 0 and by_m[4] > 0, ("the pulse should hide at m = 1 only", by_m)
    ok, s = run(log(edit=pulse(90.0)))
    assert ok, ("a jerk of 0.9 jmax failed", s["failures"])
    # No motion, never enabled, a missing cycle, no drive feedback, unmapped interface.
    ok, s = run(log(edit=lambda d, k, x: 0.1))
    assert not ok and s["moving_dofs"] == 0
    ok, s = run(log(cw=0x0007))
    assert not ok and any("enable operation" in f for f in s["failures"])
    lines = log()
    del lines[5 * 300 + 1]  # node 2's RPDO1 in cycle 300
    ok, s = run(lines)
    assert not ok and any("cycles without" in f for f in s["failures"]), s["failures"]
    ok, s = run(lines, max_gaps=1)
    assert ok, s["failures"]
    ok, s = run(log(sw=0x0033))
    assert not ok and any("operation enabled" in f for f in s["failures"])
    try:
        run(log(iface="vcan7"))
    except InputError:
        pass
    else:
        raise AssertionError("an unmapped interface was accepted")
    for bad in ["(0.1) vcan0 201#00", "vcan0 201#00", "(1.000000) vcan0 201#0", "(1.000000) vcan0 201#" + "00" * 9]:
        try:
            read_log([bad])
        except InputError:
            continue
        raise AssertionError(f"accepted {bad!r}")
    print("[limits] self-test passed")
    return 0


def main(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--dbc", required=True)
    p.add_argument("--config", help="output of `seam config show --json`")
    p.add_argument("--bus", action="append", default=[], help="IFACE=BUS[,IFACE=BUS...]")
    p.add_argument("--min-moving", type=int, help="DoFs that must move (default: all)")
    p.add_argument("--min-travel", type=float, default=0.01, help="fraction of a joint's range (default 0.01)")
    p.add_argument("--max-gaps", type=int, default=0, help="cycles a node's RPDO1 may miss (default 0)")
    p.add_argument("--min-sync-fraction", type=float, default=0.9,
                   help="shortest SYNC interval allowed, as a fraction of the period (default 0.9)")
    p.add_argument("--json", help="write the figures to this file")
    p.add_argument("--self-test", action="store_true")
    p.add_argument("log", nargs="?")
    a = p.parse_args(argv)
    try:
        if a.self_test:
            return self_test(a.dbc)
        if not a.config or not a.log:
            p.error("--config and LOG are required")
        with open(a.config, encoding="utf-8") as f:
            cfg = json.load(f)
        with open(a.log, encoding="ascii", errors="replace") as f:
            frames = read_log(f, a.log)
        if not frames:
            raise InputError(f"{a.log}: no frames")
        ok, summary = check(frames, cfg, load_dbc(a.dbc), parse_mapping(a.bus), a.min_moving, a.min_travel,
                            a.max_gaps, min_sync_fraction=a.min_sync_fraction)
        if a.json:
            with open(a.json, "w", encoding="utf-8") as f:
                json.dump(summary, f, indent=1, default=str)
        return 0 if ok else 1
    except (InputError, OSError, json.JSONDecodeError) as e:
        print(f"[limits] error: {e}", file=sys.stderr)
        print("CAN LIMITS: FAIL: bad input", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
