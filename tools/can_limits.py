#!/usr/bin/env python3
"""Check the commanded targets in a candump log against a robot's joint limits.

Usage:
  python3 tools/can_limits.py --dbc DBC --config CONFIG_JSON LOG [options]
  python3 tools/can_limits.py --dbc DBC --self-test [--mit-dbc DBC]

CONFIG_JSON is the output of `seam config show --json`. LOG is a `candump -L` log
("(sec.usec) iface ID#DATA" per line, "(sec.usec) iface ID##FDATA" for a CAN FD frame, F
one hex digit of flags, 1 = bit-rate switch) of every bus of the robot. Every frame whose
identifier the DBC knows is decoded with cantools. --dbc DBC applies to every bus; --dbc
BUS=DBC (repeatable) to one bus (one DBC describes one bus where two buses use one id for
different frames: `seam config dbc --bus BUS`).

A bus is of one kind, CiA 402 or MIT, by the "drive" of its DoFs ("cia402" when absent).

CiA 402 buses: the RPDO1 frames of the configured nodes give each DoF's target position
(counts), the SYNC frames give the servo cycles, the TPDO1 frames the drives' statuswords
and actual positions. A target is checked while the controlword is "enable operation" (the
drive follows it).

MIT buses (Damiao DM-J and alike, `can-protocol/src/mit.rs`): the MIT commands sent to a
DoF's command id ("node") give its target position (rad), its replies on "reply_id" its
state and actual position. A frame to the command id whose first seven bytes are FF is a
Damiao special command (enable, disable, set zero, clear error), not an MIT command: it
carries no target. There is no SYNC: a servo cycle is one burst of frames to the motors, a
new cycle starting with a frame to a motor already sent to in the current one (a burst the
sender's scheduling stretches stays one cycle; a period skipped altogether is no cycle, as a
skipped SYNC is none on a CiA 402 bus). A target is checked from the first command sent after
the motor's first reply with state 1 (enabled); a reply with another state, or a disable
frame, stops the checks until the next enabled reply (the motor does not follow). A command
with kp = 0 is damping only (the e-stop: the motor holds no position) and carries no
target either. The quantum of a target is q = 2 p_max / 65535; the codec packs in f32,
which can add up to 0.014 q to the half quantum of rounding, so the error bound per target
is taken as q (1/2 + 1/64), in every allowance below. The velocity field is checked too:
|v| <= vmax plus its own error bound, qv (1/2 + 1/64), qv = 2 v_max / 4095.

What is checked, per DoF, on the targets checked, as backward differences at the servo
period delta over runs of consecutive cycles:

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

On the wire, with the frames' own timestamps: on every CiA 402 bus no two SYNCs closer than
--min-sync-fraction (default 0.9) of the servo period (a missed deadline must be skipped,
never caught up), on every MIT bus no two frames to one motor closer than that; and each
target's speed over the real interval since the previous one, |dp|/dt, within vmax/0.9
(the 0.9-period spacing) plus half a count's worth, q/dt. The acceleration and jerk at the
frames' times are reported, not checked: across a skipped period the interval doubles while
the increment stays one period's, so they are not bounded by the period's limits.

Also checked: every configured node's RPDO1 (MIT: command and reply) is in the DBC, and for
MIT with the configuration's ranges, and on the bus; every CiA 402 node reached "operation
enabled" (TPDO1 statusword), every MIT motor replied enabled; every MIT frame on a CAN FD
bus is a CAN FD frame with bit-rate switch (a classic one on a classic bus), every reply
names its motor (MotorId = the command id's low nibble); at most --max-gaps cycles without
a node's RPDO1 (MIT: frame); and that motion happened: at least --min-moving DoFs (default:
all) moved their targets by at least --min-travel of their range and their drives' actual
positions by at least half that. A DoF without any target-carrying frame fails.

Prints figures per bus and per DoF, the largest ratios, and a final line
"CAN LIMITS: PASS ..." or "CAN LIMITS: FAIL ..."; exits 0 on PASS, 1 on FAIL, 2 on bad input.
"""

import argparse
import json
import math
import os
import re
import sys

LINE = re.compile(r"^\((\d+)\.(\d{6})\)\s+(\S+)\s+([0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})"
                  r"(?:#(R\d?|[0-9A-Fa-f]*)|##([0-9A-Fa-f])([0-9A-Fa-f]*))$")
# The data lengths a CAN FD frame can have.
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
FD_BRS = 0x1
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
# MIT: the Damiao special commands (seven FF bytes and a code), the reply states.
MIT_SPECIAL_PREFIX = b"\xff" * 7
MIT_SPECIAL = {0xFC: "enable", 0xFD: "disable", 0xFE: "set zero", 0xFB: "clear error"}
MIT_DISABLE = 0xFD
MIT_ENABLED = 1
# The error bound of one packed MIT value, in quanta: half of one for rounding, and a margin
# for the codec's f32 arithmetic (at most 0.014 of a quantum; see the docstring).
MIT_HALF = 0.5 + 1.0 / 64


class InputError(Exception):
    """Malformed input: the log, the configuration, the mapping or the DBC."""


def read_log(lines, what="log"):
    """Parses candump -L lines into (time_us, iface, can_id, data or None for remote,
    None for a classic frame or the CAN FD flags)."""
    frames = []
    for n, raw in enumerate(lines, 1):
        line = raw.strip()
        if not line:
            continue
        m = LINE.match(line)
        if not m:
            raise InputError(f"{what}:{n}: not a candump -L line: {line!r}")
        t_us = int(m.group(1)) * 1_000_000 + int(m.group(2))
        if m.group(6) is not None:
            data = m.group(7)
            if len(data) % 2 or len(data) // 2 not in FD_LENGTHS:
                raise InputError(f"{what}:{n}: bad CAN FD data field: {line!r}")
            frames.append((t_us, m.group(3), int(m.group(4), 16), bytes.fromhex(data), int(m.group(6), 16)))
            continue
        data = m.group(5)
        if data.startswith("R"):
            payload = None
        elif len(data) % 2 or len(data) > 16:
            raise InputError(f"{what}:{n}: bad data field: {line!r}")
        else:
            payload = bytes.fromhex(data)
        frames.append((t_us, m.group(3), int(m.group(4), 16), payload, None))
    return frames


def load_config(cfg):
    """Validates the fields of `seam config show --json` that the check uses; returns the
    servo rate, the bus names, per bus {"mit": bool, "fd": bool}, and the DoFs."""
    try:
        servo_hz = float(cfg["servo_hz"])
        buses = [b["name"] for b in cfg["buses"]]
        fd = {b["name"]: int(b.get("data_bitrate", 0) or 0) > 0 for b in cfg["buses"]}
        protocol = {b["name"]: b.get("protocol") for b in cfg["buses"]}
        dofs = []
        for d in cfg["dofs"]:
            drive = d.get("drive", "cia402")
            if drive not in ("cia402", "mit"):
                raise InputError(f"DoF {d.get('name')}: unknown drive {drive!r}")
            keys = ["name", "bus", "node", "unit", "min", "max", "vmax", "amax", "jmax"]
            if drive == "cia402":
                keys.append("counts_per_unit")
            dof = {k: d[k] for k in keys}
            for k in keys[4:]:
                dof[k] = float(dof[k])
            dof["node"] = int(dof["node"])
            dof["drive"] = drive
            if drive == "mit":
                dof["reply_id"] = int(d["reply_id"])
                dof["model"] = str(d.get("model", "?"))
                dof["ranges"] = {k: float(d["ranges"][k]) for k in ("p_max", "v_max", "kp_max")}
            dofs.append(dof)
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(f"configuration JSON lacks or mangles a field: {e!r}") from e
    if not servo_hz > 0 or not dofs:
        raise InputError("configuration has no servo rate or no DoF")
    for d in dofs:
        if d["bus"] not in buses:
            raise InputError(f"DoF {d['name']}: unknown bus {d['bus']!r}")
        need = ("vmax", "amax", "jmax") + (("counts_per_unit",) if d["drive"] == "cia402" else ())
        if not all(d[k] > 0 and math.isfinite(d[k]) for k in need):
            raise InputError(f"DoF {d['name']}: non-positive counts_per_unit or limit")
        if d["drive"] == "mit" and not all(x > 0 and math.isfinite(x) for x in d["ranges"].values()):
            raise InputError(f"DoF {d['name']}: non-positive MIT range")
    kinds = {}
    for b in buses:
        drives = {d["drive"] for d in dofs if d["bus"] == b}
        if len(drives) > 1:
            raise InputError(f"bus {b} carries both CiA 402 drives and MIT motors")
        mit = drives == {"mit"} or (not drives and protocol[b] == "mit")
        if protocol[b] is not None and protocol[b] != ("mit" if mit else "cia402"):
            raise InputError(f"bus {b}: protocol {protocol[b]!r} but its DoFs are {'MIT' if mit else 'CiA 402'}")
        kinds[b] = {"mit": mit, "fd": fd[b]}
    return servo_hz, buses, kinds, dofs


def mit_quanta(d):
    """An MIT DoF's position and velocity quanta (the step of one code)."""
    r = d["ranges"]
    return 2 * r["p_max"] / 65535, 2 * r["v_max"] / 4095


def check_mit_dbc(d, cmd, reply):
    """The DBC's MIT messages of DoF `d` carry the fields the check decodes, scaled for the
    configuration's ranges (a DBC of another motor model would silently misread them)."""
    r = d["ranges"]
    want = {
        ("command", "Position"): (16, 2 * r["p_max"] / 65535, -r["p_max"]),
        ("command", "Velocity"): (12, 2 * r["v_max"] / 4095, -r["v_max"]),
        ("command", "Kp"): (12, r["kp_max"] / 4095, 0.0),
        ("reply", "Position"): (16, 2 * r["p_max"] / 65535, -r["p_max"]),
        ("reply", "State"): (4, 1.0, 0.0),
        ("reply", "MotorId"): (4, 1.0, 0.0),
    }
    for (which, name), (bits, scale, offset) in want.items():
        msg = cmd if which == "command" else reply
        try:
            sig = msg.get_signal_by_name(name)
        except KeyError as e:
            raise InputError(f"DoF {d['name']}: the DBC's {msg.name} (0x{msg.frame_id:03X}) has no {name}") from e
        if (sig.length != bits or not math.isclose(sig.scale, scale, rel_tol=1e-9)
                or not math.isclose(sig.offset, offset, rel_tol=1e-9, abs_tol=1e-12)):
            raise InputError(f"DoF {d['name']}: the DBC's {msg.name}.{name} is {sig.length} bits x {sig.scale} "
                             f"+ {sig.offset}, the configuration's {d['model']} ranges give {bits} bits x {scale} "
                             f"+ {offset}")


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


def interval_figures(iv):
    """min, median, p99, max of sorted intervals (us)."""
    return {
        "min": iv[0], "median": iv[len(iv) // 2], "p99": iv[min(len(iv) - 1, (len(iv) * 99) // 100)], "max": iv[-1],
    }


def check(frames, cfg, db, mapping, min_moving=None, min_travel=0.01, max_gaps=0, out=print, min_sync_fraction=0.9):
    """Runs every check; returns (ok, summary dict). `db` is one cantools database for
    every bus, or a dict bus -> database (None: the one for the other buses)."""
    servo_hz, buses, kinds, dofs = load_config(cfg)
    dt = 1.0 / servo_hz
    dbs = db if isinstance(db, dict) else {None: db}
    for b in dbs:
        if b is not None and b not in buses:
            raise InputError(f"--dbc {b}=...: no such bus in the configuration")

    def db_of(bus):
        got = dbs.get(bus, dbs.get(None))
        if got is None:
            raise InputError(f"no DBC for bus {bus} (give --dbc DBC or --dbc {bus}=DBC)")
        return got

    iface_bus = {}
    for iface in sorted({f[1] for f in frames}):
        bus = mapping.get(iface, iface if iface in buses else None)
        if bus is None:
            raise InputError(f"interface {iface} is mapped to no bus (buses: {', '.join(buses)}; use --bus {iface}=BUS)")
        if bus not in buses:
            raise InputError(f"--bus {iface}={bus}: no such bus in the configuration")
        iface_bus[iface] = bus
    # (bus, id) -> (DoF index, what the frame is), and the cantools message.
    role = {}
    messages = {}
    for i, d in enumerate(dofs):
        bus = d["bus"]
        if d["drive"] == "mit":
            ids = ((d["node"], "command"), (d["reply_id"], "reply"))
        else:
            ids = ((RPDO1_BASE + d["node"], "rpdo1"), (TPDO1_BASE + d["node"], "tpdo1"))
        for can_id, what in ids:
            try:
                messages[(bus, can_id)] = db_of(bus).get_message_by_frame_id(can_id)
            except KeyError as e:
                name = {"rpdo1": "RPDO1", "tpdo1": "TPDO1", "command": "MIT command", "reply": "MIT reply"}[what]
                raise InputError(f"DoF {d['name']}: the DBC has no {name} for node {d['node']} (0x{can_id:03X})") from e
            role[(bus, can_id)] = (i, what)
        if d["drive"] == "mit":
            check_mit_dbc(d, messages[(bus, d["node"])], messages[(bus, d["reply_id"])])

    failures = []
    n = len(dofs)
    cycle = {b: 0 for b in buses}
    sync_times = {b: [] for b in buses}
    per_bus_frames = {b: 0 for b in buses}
    # MIT buses: the motors sent to in the current cycle and when it began.
    burst = {b: (set(), None) for b in buses}
    fd_bad = {b: 0 for b in buses}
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
    # MIT only: the motor follows (an enabled reply since the last disable or error), frames
    # sent to it (times), special commands by code, damping commands, velocity field.
    follows = [False] * n
    sent_times = [[] for _ in range(n)]
    specials = [{} for _ in range(n)]
    damping = [0] * n
    vel_bad = [0] * n
    vel_ratio = [0.0] * n
    replies = [0] * n
    reply_states = [{} for _ in range(n)]
    wrong_motor = [0] * n
    decode_errors = 0

    def decode(bus, iface, can_id, data):
        nonlocal decode_errors
        try:
            if kinds[bus]["mit"] and len(data) != 8:
                raise ValueError(f"an MIT frame of {len(data)} bytes, not 8")
            return messages[(bus, can_id)].decode(data, decode_choices=False)
        except Exception as e:  # noqa: BLE001 - any decoding failure is counted and reported
            decode_errors += 1
            if decode_errors <= 5:
                out(f"[limits] {iface} {can_id:03X}#{data.hex().upper()}: cantools cannot decode it: {e}")
            return None

    def target(i, c, x, t_us, half):
        """Records a checked target of DoF i in cycle c."""
        d = dofs[i]
        rpdo_enabled[i] += 1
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

    def untracked(i, c):
        """A frame of DoF i in cycle c that carries no target: it ends the run."""
        if last_cycle[i] is not None and c > last_cycle[i] + 1 and cur[i] is not None:
            gaps[i] += 1
        cur[i] = None
        last_cycle[i] = c

    for t_us, iface, can_id, data, fd in frames:
        bus = iface_bus[iface]
        per_bus_frames[bus] += 1
        if data is None:
            continue
        mit = kinds[bus]["mit"]
        if not mit and can_id == SYNC_ID:
            cycle[bus] += 1
            sync_times[bus].append(t_us)
            continue
        i, what = role.get((bus, can_id), (None, None))
        if i is None:
            unknown_ids[can_id] = unknown_ids.get(can_id, 0) + 1
            continue
        d = dofs[i]
        if mit and ((fd is None or not fd & FD_BRS) if kinds[bus]["fd"] else fd is not None):
            fd_bad[bus] += 1
        if what == "command":
            seen, start = burst[bus]
            if start is None or d["node"] in seen:
                cycle[bus] += 1
                sync_times[bus].append(t_us)
                seen, start = set(), t_us
            seen.add(d["node"])
            burst[bus] = (seen, start)
            sent_times[i].append(t_us)
            c = cycle[bus]
            if data[:7] == MIT_SPECIAL_PREFIX and len(data) == 8:
                specials[i][data[7]] = specials[i].get(data[7], 0) + 1
                if data[7] == MIT_DISABLE:
                    follows[i] = False
                untracked(i, c)
                continue
            sig = decode(bus, iface, can_id, data)
            if sig is None:
                continue
            rpdo_total[i] += 1
            q, qv = mit_quanta(d)
            if sig["Kp"] < 0.5 * d["ranges"]["kp_max"] / 4095:
                damping[i] += 1
                untracked(i, c)
                continue
            if not follows[i]:
                untracked(i, c)
                continue
            v = sig["Velocity"]
            vel_ratio[i] = max(vel_ratio[i], abs(v) / d["vmax"])
            if abs(v) > d["vmax"] * (1 + REL_TOL) + MIT_HALF * qv:
                vel_bad[i] += 1
            target(i, c, sig["Position"], t_us, MIT_HALF * q)
            continue
        sig = decode(bus, iface, can_id, data)
        if sig is None:
            continue
        if what == "reply":
            replies[i] += 1
            state = int(sig["State"])
            reply_states[i][state] = reply_states[i].get(state, 0) + 1
            if int(sig["MotorId"]) != d["node"] & 0xF:
                wrong_motor[i] += 1
            if state == MIT_ENABLED:
                follows[i] = op_enabled[i] = True
                x = sig["Position"]
                amin[i] = min(amin[i], x)
                amax_[i] = max(amax_[i], x)
            else:
                follows[i] = False
            continue
        if what == "tpdo1":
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
        target(i, c, sig["TargetPosition"] / d["counts_per_unit"], t_us, 0.5 / d["counts_per_unit"])

    if decode_errors:
        failures.append(f"{decode_errors} frames cantools could not decode")
    # Cycle timing per bus, from candump's timestamps (informational: it shows how evenly the
    # daemon kept its servo period, not what the drives were commanded). The shortest SYNC
    # interval (MIT: between two frames to one motor) is checked.
    bus_figs = {}
    for b in buses:
        st = sync_times[b]
        iv = sorted((y - x) for x, y in zip(st, st[1:]))
        mit = kinds[b]["mit"]
        fig = {"frames": per_bus_frames[b], "protocol": "mit" if mit else "cia402", "fd": kinds[b]["fd"],
               "sync": 0 if mit else len(st), "cycles": len(st)}
        if iv:
            fig.update({
                "sync_interval_us_min": iv[0],
                "sync_interval_us_median": iv[len(iv) // 2],
                "sync_interval_us_p99": iv[min(len(iv) - 1, (len(iv) * 99) // 100)],
                "sync_interval_us_max": iv[-1],
                "rate_hz": (len(st) - 1) / ((st[-1] - st[0]) * 1e-6) if st[-1] > st[0] else 0.0,
            })
        where = ", ".join(k for k, v in iface_bus.items() if v == b) or "no interface"
        if not mit:
            bus_figs[b] = fig
            out(f"[limits] bus {b} ({where}): "
                f"{fig['frames']} frames, {fig['sync']} SYNC"
                + (f", SYNC interval min {fig['sync_interval_us_min']} us, median {fig['sync_interval_us_median']} us, "
                   f"p99 {fig['sync_interval_us_p99']} us, max {fig['sync_interval_us_max']} us, {fig['rate_hz']:.1f} Hz"
                   if iv else ""))
            if iv and iv[0] < min_sync_fraction * dt * 1e6:
                failures.append(f"bus {b}: two SYNCs {iv[0]} us apart, less than {min_sync_fraction} of the "
                                f"{dt * 1e6:.0f} us period")
            continue
        sent = sorted(y - x for i, d in enumerate(dofs) if d["bus"] == b
                      for x, y in zip(sent_times[i], sent_times[i][1:]))
        if sent:
            fig["command_interval_us"] = interval_figures(sent)
        fig["fd_format_errors"] = fd_bad[b]
        bus_figs[b] = fig
        ci = fig.get("command_interval_us")
        out(f"[limits] bus {b} ({where}): MIT{' CAN FD' if kinds[b]['fd'] else ''}, {fig['frames']} frames, "
            f"{fig['cycles']} cycles"
            + (f" ({fig['rate_hz']:.1f} Hz)" if iv else "")
            + (f", frames to one motor min {ci['min']} us, median {ci['median']} us, p99 {ci['p99']} us, "
               f"max {ci['max']} us apart" if ci else ""))
        if ci and ci["min"] < min_sync_fraction * dt * 1e6:
            failures.append(f"bus {b}: two frames to one motor {ci['min']} us apart, less than {min_sync_fraction} "
                            f"of the {dt * 1e6:.0f} us period")
        if fd_bad[b]:
            failures.append(f"bus {b}: {fd_bad[b]} MIT frames are not "
                            + ("CAN FD frames with bit-rate switch" if kinds[b]["fd"] else "classic CAN frames"))
    if unknown_ids:
        top = sorted(unknown_ids.items(), key=lambda kv: -kv[1])[:8]
        out("[limits] frames not checked (NMT, SDO, heartbeat, EMCY, TPDO2, other nodes): "
            + ", ".join(f"{k:03X} x{v}" for k, v in top) + (" ..." if len(unknown_ids) > 8 else ""))

    worst = {"v": (0.0, None), "a": (0.0, None), "j": (0.0, None)}
    wire = {"v": 0.0, "a": 0.0, "j": 0.0, "speed_beyond": 0}
    tight = {"a": (-math.inf, None), "j": (-math.inf, None)}
    vfield = (0.0, None)
    violations_total = 0
    moving = 0
    dof_figs = []
    for i, d in enumerate(dofs):
        mit = d["drive"] == "mit"
        # q: twice the error bound of one target (one count for CiA 402, where rounding to a
        # whole count errs by at most half of one).
        q = 2 * MIT_HALF * mit_quanta(d)[0] if mit else 1.0 / d["counts_per_unit"]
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
        viol = sum(s.violations for s in stencils) + pos_bad[i] + vel_bad[i]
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
        if vel_ratio[i] > vfield[0]:
            vfield = (vel_ratio[i], d["name"])
        rng = d["max"] - d["min"]
        travel = tmax[i] - tmin[i] if rpdo_enabled[i] else 0.0
        act = amax_[i] - amin[i] if amax_[i] >= amin[i] else 0.0
        need = max(min_travel * rng, 20 * q)
        moved = travel >= need and act >= 0.5 * need
        moving += moved
        fig = {
            "name": d["name"], "bus": d["bus"], "node": d["node"], "drive": d["drive"], "rpdo1": rpdo_total[i],
            "rpdo1_enabled": rpdo_enabled[i], "runs": len(runs[i]), "gaps": gaps[i], "duplicates": dup[i],
            "op_enabled": op_enabled[i], "travel": travel, "actual_travel": act, "moved": moved,
            "ratio_m1": s1.ratio, "excess": ex, "violations": viol, "position_violations": pos_bad[i],
            "violations_by_spacing": {s.m: s.violations for s in stencils},
        }
        if mit:
            fig.update({
                "reply_id": d["reply_id"], "commands": rpdo_total[i], "commands_checked": rpdo_enabled[i],
                "special": {MIT_SPECIAL.get(k, f"0x{k:02X}"): v for k, v in specials[i].items()},
                "damping": damping[i], "replies": replies[i], "reply_states": reply_states[i],
                "wrong_motor_id": wrong_motor[i], "velocity_field_ratio": vel_ratio[i],
                "velocity_violations": vel_bad[i],
            })
        dof_figs.append(fig)
        if mit:
            sp = ", ".join(f"{MIT_SPECIAL.get(k, f'0x{k:02X}')} x{v}" for k, v in sorted(specials[i].items()))
            out(f"[limits] {d['name']:<14} {d['bus']} MIT 0x{d['node']:03X}/0x{d['reply_id']:03X}: "
                f"{rpdo_enabled[i]}/{rpdo_total[i]} commands checked ({sp or 'no special frames'}"
                f"{f', {damping[i]} damping' if damping[i] else ''}), {replies[i]} replies, "
                f"{len(runs[i])} run(s), gaps {gaps[i]}, travel {travel:.4f} {d['unit']} (actual {act:.4f}), "
                f"m=1 v/a/j {s1.ratio[0]:.3f}/{s1.ratio[1]:.3f}/{s1.ratio[2]:.3f}, "
                f"beyond quantisation v/a/j {ex[0]:.3f}/{ex[1]:.3f}/{ex[2]:.3f}, velocity field {vel_ratio[i]:.3f}, "
                f"violations {viol}")
        else:
            out(f"[limits] {d['name']:<14} {d['bus']} node {d['node']}: {rpdo_enabled[i]}/{rpdo_total[i]} RPDO1 enabled, "
                f"{len(runs[i])} run(s), gaps {gaps[i]}, travel {travel:.4f} {d['unit']} (actual {act:.4f}), "
                f"m=1 v/a/j {s1.ratio[0]:.3f}/{s1.ratio[1]:.3f}/{s1.ratio[2]:.3f}, "
                f"beyond quantisation v/a/j {ex[0]:.3f}/{ex[1]:.3f}/{ex[2]:.3f}, violations {viol}")
        # The same checks for both kinds of actuator, each in its own words.
        if mit:
            said = (f"no MIT command (0x{d['node']:03X}) on {d['bus']}",
                    "no MIT command after an enabled reply",
                    f"its motor never replied enabled (0x{d['reply_id']:03X})",
                    f"{gaps[i]} cycles without a frame to it (allowed {max_gaps})",
                    f"{viol} limit violations ({pos_bad[i]} position, {vel_bad[i]} velocity field)")
            if wrong_motor[i]:
                failures.append(f"{d['name']}: {wrong_motor[i]} replies whose MotorId is not the command id's")
        else:
            said = (f"no RPDO1 (0x{RPDO1_BASE + d['node']:03X}) on {d['bus']}",
                    "no RPDO1 with controlword enable operation",
                    "its drive never reported operation enabled (TPDO1)",
                    f"{gaps[i]} cycles without its RPDO1 and {dup[i]} with two (allowed {max_gaps})",
                    f"{viol} limit violations ({pos_bad[i]} position)")
        no_command, never_enabled_command, never_enabled, too_many_gaps, violated = said
        failed = [(rpdo_total[i] == 0, no_command),
                  (rpdo_total[i] != 0 and rpdo_enabled[i] == 0, never_enabled_command),
                  (not op_enabled[i], never_enabled),
                  (gaps[i] + dup[i] > max_gaps, too_many_gaps),
                  (bool(viol), violated)]
        failures += [f"{d['name']}: {text}" for bad, text in failed if bad]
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
    if any(d["drive"] == "mit" for d in dofs):
        summary["max_velocity_field_ratio"] = vfield[0]
    out(f"[limits] max |v|/vmax {worst['v'][0]:.4f} ({worst['v'][1]}), per-cycle |a|/amax {worst['a'][0]:.4f} "
        f"({worst['a'][1]}), per-cycle |j|/jmax {worst['j'][0]:.4f} ({worst['j'][1]}) (these include quantisation)")
    out(f"[limits] beyond the quantisation allowance, over spacings {SPACINGS}: |a|/amax {tight['a'][0]:.4f} "
        f"({tight['a'][1]}), |j|/jmax {tight['j'][0]:.4f} ({tight['j'][1]})")
    out(f"[limits] by the frames' own times: max |v|/vmax {wire['v']:.4f} (checked against 1/{min_sync_fraction}, "
        f"{wire['speed_beyond']} beyond), |a|/amax {wire['a']:.4f}, |j|/jmax {wire['j']:.4f} (reported)")
    if "max_velocity_field_ratio" in summary:
        out(f"[limits] MIT velocity field: max |v|/vmax {vfield[0]:.4f} ({vfield[1]})")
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


def load_dbcs(items):
    """--dbc DBC (every bus) or BUS=DBC (one bus), repeatable: bus (None: the others) -> database."""
    dbs = {}
    for item in items:
        bus, sep, path = item.partition("=")
        key, path = (bus, path) if sep and bus and os.sep not in bus and not os.path.exists(item) else (None, item)
        if key in dbs:
            raise InputError(f"--dbc {item!r}: a second DBC for {'bus ' + key if key else 'every bus'}")
        dbs[key] = load_dbc(path)
    return dbs


def mit_pack(x, lo, hi, bits):
    """The MIT codec's quantisation: x clamped to [lo, hi], rounded to nearest (half away
    from zero, as libm's roundf) on 2^bits - 1 steps."""
    top = (1 << bits) - 1
    return int(math.floor((min(max(x, lo), hi) - lo) / (hi - lo) * top + 0.5))


def mit_command(r, p, v, kp, kd, t):
    """An MIT command's 8 bytes for ranges r (p_max, v_max, kp_max, kd_max, t_max)."""
    pu = mit_pack(p, -r[0], r[0], 16)
    vu = mit_pack(v, -r[1], r[1], 12)
    ku = mit_pack(kp, 0.0, r[2], 12)
    du = mit_pack(kd, 0.0, r[3], 12)
    tu = mit_pack(t, -r[4], r[4], 12)
    return bytes([pu >> 8, pu & 0xFF, vu >> 4, ((vu & 0xF) << 4) | (ku >> 8), ku & 0xFF, du >> 4,
                  ((du & 0xF) << 4) | (tu >> 8), tu & 0xFF])


def mit_reply(r, byte0, p, v, t, mos=35, rotor=30):
    pu = mit_pack(p, -r[0], r[0], 16)
    vu = mit_pack(v, -r[1], r[1], 12)
    tu = mit_pack(t, -r[4], r[4], 12)
    return bytes([byte0, pu >> 8, pu & 0xFF, vu >> 4, ((vu & 0xF) << 4) | (tu >> 8), tu & 0xFF, mos, rotor])


def candump_lines(frames, iface):
    """The self-tests' candump -L lines of (time in µs, "ID#DATA") frames on iface."""
    return [f"({t // 1_000_000}.{t % 1_000_000:06d}) {iface} {fr}" for t, fr in frames]


def jerk_pulse(jerk, up, down, dt, n=750):
    """A self-test's edit of DoF 0's targets: the offset of a jerk pulse from rest, jerk over
    the cycles in `up`, -jerk over those in `down` (n cycles dt apart), added at each cycle."""
    off, p, v, a = {}, 0.0, 0.0, 0.0
    for k in range(n):
        j = jerk if k in up else -jerk if k in down else 0.0
        a += j * dt
        v += a * dt
        p += v * dt
        off[k] = p
    return lambda i, k, x: x + (off[k] if i == 0 else 0.0)


def self_test_mit(dbc, cia_db):
    """The MIT cases: the checker passes a smooth MIT log and fails each kind of break."""
    db = load_dbc(dbc)
    # Motors 1 (DM-J8009) and 5 (DM-J4310) of the OpenArm's bus can0, as damiao_mit.dbc has them.
    ranges = {1: (12.5, 45.0, 500.0, 5.0, 54.0), 5: (12.5, 30.0, 500.0, 5.0, 10.0)}
    models = {1: "DM-J8009", 5: "DM-J4310"}

    def dof(name, node, lo, hi, vmax, amax, jmax, model_ranges=None):
        r = model_ranges or ranges[node]
        return {"name": name, "bus": "can0", "node": node, "drive": "mit", "reply_id": 0x10 + node,
                "model": models[node], "unit": "rad", "counts_per_unit": 1.0,
                "ranges": {"p_max": r[0], "v_max": r[1], "kp_max": r[2], "kd_max": r[3], "t_max": r[4]},
                "min": lo, "max": hi, "vmax": vmax, "amax": amax, "jmax": jmax}

    cfg = {
        "servo_hz": 250,
        "buses": [{"name": "can0", "protocol": "mit", "bitrate": 1000000, "data_bitrate": 5000000}],
        "dofs": [dof("m1", 1, -1.396263, 3.490659, 2.0, 10.0, 100.0),
                 dof("m5", 5, -1.570796, 1.570796, 3.0, 15.0, 150.0)],
    }
    dt = 1 / 250
    nodes = (1, 5)

    def traj(m, t):
        # Peak v, a, j about 0.25, 0.1, 0.02 of the limits (m1); 0.19, 0.11, 0.04 (m5).
        if m == 0:
            return 0.25 * math.sin(2.0 * t), 0.5 * math.cos(2.0 * t)
        return 0.3 * math.sin(1.9 * t), 0.57 * math.cos(1.9 * t)

    def log(n=750, edit=None, vedit=None, enable_at=3, flags="##1", iface="can0", shift=lambda k: 0,
            state=lambda m, k, enabled: 1 if enabled else 0, motor_id=lambda node: node & 0xF,
            kp=lambda m, k: 70.0, early=False, skip=()):
        lines = []
        for k in range(n):
            t = k * dt
            t0 = 1_000_000_000 + k * 4000 + shift(k)
            for m, node in enumerate(nodes):
                if node in skip:
                    continue
                r = ranges[node]
                x, v = traj(m, t)
                if edit:
                    x = edit(m, k, x)
                if vedit:
                    v = vedit(m, k, v)
                if k < enable_at and not early:
                    data = MIT_SPECIAL_PREFIX + b"\xfc"
                else:
                    data = mit_command(r, x if k >= enable_at else 0.0, v, kp(m, k), 2.0, 0.0)
                lines.append((t0 + 56 * (m + 1), f"{node:03X}{flags}{data.hex().upper()}"))
                enabled = k >= enable_at - 1
                px, pv = traj(m, max(0.0, t - dt))
                rep = mit_reply(r, (state(m, k, enabled) << 4) | motor_id(node), px, pv, 0.0)
                lines.append((t0 + 500 + 56 * m, f"{0x10 + node:03X}{flags}{rep.hex().upper()}"))
        return candump_lines(sorted(lines), iface)

    def run(lines, c=cfg, d=db, **kw):
        return check(read_log(lines), c, d, {}, out=lambda *_: None, **kw)

    ok, s = run(log())
    assert ok, s["failures"]
    assert s["violations"] == 0 and s["moving_dofs"] == 2, s
    f0 = s["dofs"][0]
    assert f0["commands_checked"] == 747 and f0["special"] == {"enable": 3}, f0
    assert s["buses"]["can0"]["cycles"] == 750 and s["buses"]["can0"]["command_interval_us"]["min"] == 4000
    assert 0.2 < s["max_velocity_field_ratio"] < 0.3, s["max_velocity_field_ratio"]
    # Must FAIL: a target jump beyond the limits, a range excursion, a velocity field
    # beyond vmax, a jerk pulse hidden at m = 1.
    cases = {
        "target jump": lambda m, k, x: x + (0.02 if m == 0 and k > 400 else 0.0),
        "out of range": lambda m, k, x: (1.6 if m == 1 and k > 600 else x),
    }
    for name, edit in cases.items():
        ok, s = run(log(edit=edit))
        assert not ok and s["violations"] > 0, (name, s["failures"])
    ok, s = run(log(edit=cases["out of range"]))
    assert s["dofs"][1]["position_violations"] > 0, s["dofs"][1]
    ok, s = run(log(vedit=lambda m, k, v: (2.2 if m == 0 and k == 500 else v)))
    assert not ok and s["dofs"][0]["velocity_violations"] == 1 and s["dofs"][0]["position_violations"] == 0, s
    # Within the velocity field's error bound: 2.0 packs to at most vmax + qv/2.
    ok, s = run(log(vedit=lambda m, k, v: (2.0 if m == 0 and k == 500 else v)))
    assert ok, s["failures"]

    # A jerk pulse of +-1.5 jmax for 60 ms each, 40 ms apart (a reaches 0.9 amax, v 0.7
    # vmax): the position quantum is 32 times coarser than the CiA 402 case's count, so it
    # hides up to m = 4 and shows at m = 8. The same pulse at 0.9 jmax passes.
    def pulse(jerk):
        return jerk_pulse(jerk, range(400, 415), range(425, 440), dt)

    ok, s = run(log(edit=pulse(150.0)))
    by_m = s["dofs"][0]["violations_by_spacing"]
    assert not ok and by_m[1] == by_m[2] == by_m[4] == 0 and by_m[8] > 0, by_m
    ok, s = run(log(edit=pulse(90.0)))
    assert ok, ("a jerk of 0.9 jmax failed", s["failures"])
    # Never lenient: a DoF without commands (not on the bus; only enable frames), never
    # enabled, a reply of another motor, no motion.
    ok, s = run(log(skip=(5,)))
    assert not ok and any("m5: no MIT command" in f for f in s["failures"]), s["failures"]
    ok, s = run(log(enable_at=10_000))
    assert not ok and any("m1: no MIT command" in f for f in s["failures"]), s["failures"]
    assert s["dofs"][0]["special"] == {"enable": 750}
    ok, s = run(log(state=lambda m, k, e: 0))
    assert not ok and any("never replied enabled" in f for f in s["failures"]), s["failures"]
    assert s["dofs"][0]["commands_checked"] == 0
    ok, s = run(log(motor_id=lambda node: 2))
    assert not ok and any("MotorId" in f for f in s["failures"]), s["failures"]
    ok, s = run(log(edit=lambda m, k, x: 0.1))
    assert not ok and s["moving_dofs"] == 0
    # Not checked, so passing: commands sent before the first enabled reply (far from the
    # trajectory), damping commands (kp = 0: the e-stop) at any position, a disable.
    ok, s = run(log(early=True))
    assert ok and s["dofs"][0]["commands"] == 750 and s["dofs"][0]["commands_checked"] == 747, s["failures"]
    damp = log(kp=lambda m, k: 0.0 if 300 <= k < 310 else 70.0, edit=lambda m, k, x: 1.0 if 300 <= k < 310 else x)
    ok, s = run(damp)
    assert ok and s["dofs"][0]["damping"] == 10, s["failures"]
    # An error reply stops the checks until the motor replies enabled again.
    ok, s = run(log(state=lambda m, k, e: (0xD if 300 <= k < 305 else int(e)),
                    edit=lambda m, k, x: x + (0.5 if 300 <= k < 305 else 0.0)))
    assert not ok, "commands sent after the fault reply but before it were checked"
    ok, s = run(log(state=lambda m, k, e: (0xD if 299 <= k < 305 else int(e)),
                    edit=lambda m, k, x: x + (0.5 if 300 <= k < 305 else 0.0)))
    assert ok, s["failures"]
    # On the wire: one cycle 1 ms early; classic frames on the FD bus; FD without BRS.
    ok, s = run(log(shift=lambda k: -1000 if k == 400 else 0))
    assert not ok and any("two frames to one motor" in f for f in s["failures"]), s["failures"]
    assert s["violations"] == 0
    ok, s = run(log(shift=lambda k: -300 if k == 400 else 0))
    assert ok, s["failures"]
    for flags in ("#", "##0"):
        ok, s = run(log(flags=flags))
        assert not ok and s["buses"]["can0"]["fd_format_errors"] == 3000, (flags, s["failures"])
    classic = {**cfg, "buses": [{"name": "can0", "protocol": "mit", "data_bitrate": 0}]}
    ok, s = run(log(flags="#"), c=classic)
    assert ok, s["failures"]
    # Bad input: the DBC of another model (the configuration says DM-J4310 for motor 1),
    # malformed CAN FD lines.
    wrong = {**cfg, "dofs": [dof("m1", 1, -1.396263, 3.490659, 2.0, 10.0, 100.0, ranges[5]), cfg["dofs"][1]]}
    try:
        run(log(n=10), c=wrong)
    except InputError as e:
        assert "Velocity" in str(e), e
    else:
        raise AssertionError("a DBC of another motor model was accepted")
    for bad in ["(1.000000) can0 001##18000800000000800F", "(1.000000) can0 001##" + "80" * 8,
                "(1.000000) can0 001##1" + "00" * 9, "(1.000000) can0 001##G8000800000000800",
                "(1.000000) can0 001###18000800000000800", "(1.000000) can0 001#1" + "00" * 8]:
        try:
            read_log([bad])
        except InputError:
            continue
        raise AssertionError(f"accepted {bad!r}")
    assert read_log(["(1.000056) can0 001##1FFFFFFFFFFFFFFFC"]) == [
        (1_000_056, "can0", 1, MIT_SPECIAL_PREFIX + b"\xfc", 1)]
    # MIT frames of another length than 8 are decoding failures (not bad input).
    for short in ("FFFF", "80" * 12):
        ok, s = run(log() + [f"(1002.999000) can0 001##1{short}"])
        assert not ok and any("could not decode" in f for f in s["failures"]), (short, s["failures"])
    # Both kinds: a CiA 402 bus and an MIT bus in one configuration, a DBC per bus.
    mixed = {"servo_hz": 250, "buses": [{"name": "can0", "protocol": "mit", "data_bitrate": 5000000},
                                        {"name": "vcan0", "protocol": "cia402"}],
             "dofs": cfg["dofs"] + [{"name": "c1", "bus": "vcan0", "node": 1, "unit": "rad",
                                     "counts_per_unit": 1000.0, "min": -1.0, "max": 1.0, "vmax": 2.0,
                                     "amax": 10.0, "jmax": 100.0}]}
    cia = []
    for k in range(750):
        t0 = 1_000_000_000 + k * 4000 + 2000
        counts = round(0.25 * math.sin(2.0 * k * dt) * 1000.0)
        cia.append((t0, f"201#0F00{int(counts).to_bytes(4, 'little', signed=True).hex().upper()}"))
        cia.append((t0 + 10, "080#"))
        cia.append((t0 + 100, f"181#3700{int(counts).to_bytes(4, 'little', signed=True).hex().upper()}"))
    cia_lines = candump_lines(cia, "vcan0")
    both = sorted(log() + cia_lines, key=lambda line: line.split(")")[0])
    ok, s = run(both, c=mixed, d={"can0": db, "vcan0": cia_db})
    assert ok, s["failures"]
    assert s["buses"]["vcan0"]["sync"] == 750 and s["buses"]["can0"]["sync"] == 0, s["buses"]
    try:
        run(both, c=mixed, d={"can0": db})
    except InputError as e:
        assert "no DBC for bus vcan0" in str(e), e
    else:
        raise AssertionError("a bus without a DBC was accepted")


def self_test(dbc, mit_dbc):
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

    def log(n=750, edit=None, cw=0x000F, sw=0x0037, iface="vcan0", shift=lambda k: 0, fd=False):
        lines, t0 = [], 1_000_000_000
        sep = "##0" if fd else "#"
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
                lines.append((t0 + k * 4000 + node, f"{0x200 + node:03X}{sep}{data.hex().upper()}"))
            lines.append((t0 + k * 4000 + 10, "080#"))
            for node in (1, 2):
                d = cfg["dofs"][node - 1]
                counts = round(traj(node - 1, max(0.0, t - dt)) * d["counts_per_unit"])
                data = int(sw).to_bytes(2, "little") + int(counts).to_bytes(4, "little", signed=True)
                lines.append((t0 + k * 4000 + 100 + node, f"{0x180 + node:03X}#{data.hex().upper()}"))
        return candump_lines(lines, iface)

    def run(lines, **kw):
        return check(read_log(lines), cfg, db, {"vcan0": "can0"}, out=lambda *_: None, **kw)

    ok, s = run(log())
    assert ok, s["failures"]
    assert s["violations"] == 0 and s["moving_dofs"] == 2
    # CAN FD lines of CiA 402 frames read the same.
    ok, s = run(log(fd=True))
    assert ok and s["violations"] == 0 and s["moving_dofs"] == 2, s["failures"]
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
        return jerk_pulse(jerk, range(400, 410), range(410, 420), dt)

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
    if mit_dbc is None:
        print("[limits] self-test passed (CiA 402 only: no MIT DBC)")
        return 0
    self_test_mit(mit_dbc, db)
    print("[limits] self-test passed (CiA 402 and MIT)")
    return 0


def main(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--dbc", required=True, action="append",
                   help="DBC for every bus, or BUS=DBC for one bus (repeatable)")
    p.add_argument("--config", help="output of `seam config show --json`")
    p.add_argument("--bus", action="append", default=[], help="IFACE=BUS[,IFACE=BUS...]")
    p.add_argument("--min-moving", type=int, help="DoFs that must move (default: all)")
    p.add_argument("--min-travel", type=float, default=0.01, help="fraction of a joint's range (default 0.01)")
    p.add_argument("--max-gaps", type=int, default=0, help="cycles a node's RPDO1 may miss (default 0)")
    p.add_argument("--min-sync-fraction", type=float, default=0.9,
                   help="shortest SYNC interval (MIT: between frames to one motor) allowed, as a fraction of "
                        "the period (default 0.9)")
    p.add_argument("--json", help="write the figures to this file")
    p.add_argument("--self-test", action="store_true")
    p.add_argument("--mit-dbc", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "..",
                                                     "can-protocol", "damiao_mit.dbc"),
                   help="the MIT DBC of the self-test (default: can-protocol/damiao_mit.dbc)")
    p.add_argument("log", nargs="?")
    a = p.parse_args(argv)
    try:
        if a.self_test:
            if len(a.dbc) != 1:
                p.error("--self-test takes one --dbc (the CiA 402 DBC) and --mit-dbc")
            if not os.path.exists(a.mit_dbc):
                raise InputError(f"the self-test's MIT DBC {a.mit_dbc} does not exist (give --mit-dbc)")
            return self_test(a.dbc[0], a.mit_dbc)
        if not a.config or not a.log:
            p.error("--config and LOG are required")
        with open(a.config, encoding="utf-8") as f:
            cfg = json.load(f)
        with open(a.log, encoding="ascii", errors="replace") as f:
            frames = read_log(f, a.log)
        if not frames:
            raise InputError(f"{a.log}: no frames")
        ok, summary = check(frames, cfg, load_dbcs(a.dbc), parse_mapping(a.bus), a.min_moving, a.min_travel,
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
