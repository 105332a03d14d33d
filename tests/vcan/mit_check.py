#!/usr/bin/env python3
"""Host-side check of the vcan MIT run: one OpenArm arm (Damiao motors in MIT mode) on a
CAN FD vcan, `seam drives` and `seam run` on it, fed by tests/vcan/policy.py.

Usage: mit_check.py OUT_DIR
       mit_check.py --self-test

OUT_DIR holds what the VM wrote for the run: mit-status.txt (the exit statuses of seam run,
seam drives and the policy client), mit-run.json (`seam run --json`), mit-drives.json
(`seam drives --json`), mit-policy.json and mit-candump.log (`candump -L` of the bus), and
what the host wrote: mit-config.json (`seam config show --json` of the robot) and
mit-limits.json (tools/can_limits.py on that log). Checks:

- seam run, seam drives and the policy client exited with status 0;
- the bus log: every frame is a CAN FD frame (`ID##F...`) with bit-rate switch (F & 1; the
  0x4 bit, CANFD_FDF, only marks an FD frame and is not looked at) and without the error
  state indicator, with 8 data bytes, sent to a configured motor's command id or from its
  reply id: no classic frame, nothing else on the bus; every motor was sent to and replied;
- the daemon's summary as tests/vcan/motion_check.py checks the CiA 402 run's (chunks
  executed, time running, no fault, no upstream timeout, 0 limit violations in its own
  check of its commands, at rest after the stop, not in a fault), and per motor: stage
  enabled, no fault, no reply refused, replies accepted; its one bus without errors, its
  frames sent = the command frames in the log, its frames received = the replies in the
  log, less at most those logged after its last command frame and one per motor (replies
  to its last frames come after it stopped reading);
- the drives' summary: the configured motors on the bus, each an MIT motor in no error
  state; frames received = the command frames in the log, frames sent = the replies;
- the policy client connected and sent chunks;
- tools/can_limits.py: no failure, every motor replied enabled and moved (its targets and
  its reported positions).

Prints the figures and "VCAN MIT CHECK: PASS" or "VCAN MIT CHECK: FAIL"; exits 0 on PASS.
"""

import collections
import os
import re
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import motion_check  # noqa: E402 (the CiA 402 run's checks of the same summaries)
from check import load_json, read_file, read_text, report, run_cli  # noqa: E402 (the checkers' shared helpers)

LINE = re.compile(r"^\((\d+)\.(\d{6})\)\s+(\S+)\s+([0-9A-F]{3}|[0-9A-F]{8})(#|##([0-9A-F]))([0-9A-FR]*)$")
FD_BRS, FD_ESI = 0x1, 0x2
MIT_LEN = 8


def motors(cfg):
    """[(name, command id, reply id)] of the configuration's MIT DoFs, and the bus names."""
    ms = [(d["name"], int(d["node"]), int(d["reply_id"])) for d in cfg["dofs"] if d.get("drive") == "mit"]
    return ms, [b["name"] for b in cfg["buses"]]


def check_log(lines, ms, iface):
    """The bus log: returns (failures, figures, {id: frames}, replies after the last command)."""
    fail, figs = [], []
    cmd_ids = {c for _, c, _ in ms}
    reply_ids = {r for _, _, r in ms}
    per_id = collections.Counter()
    bad = collections.Counter()
    first_bad = {}
    t0 = t1 = None
    n = 0
    after_last_command = 0
    for k, raw in enumerate(lines, 1):
        line = raw.strip()
        if not line:
            continue
        n += 1
        m = LINE.match(line)
        if not m:
            bad["not a candump -L line"] += 1
            first_bad.setdefault("not a candump -L line", f"line {k}: {line!r}")
            continue
        t = int(m.group(1)) + int(m.group(2)) / 1e6
        t0 = t if t0 is None else t0
        t1 = t
        why = None
        can_id = int(m.group(4), 16)
        data = m.group(7)
        if m.group(3) != iface:
            why = f"on {m.group(3)}, not {iface}"
        elif m.group(5) == "#":
            why = "classic CAN frame"
        elif not int(m.group(6), 16) & FD_BRS:
            why = "CAN FD frame without bit-rate switch"
        elif int(m.group(6), 16) & FD_ESI:
            why = "CAN FD frame with the error state indicator"
        elif len(m.group(4)) != 3 or can_id not in cmd_ids | reply_ids:
            why = "not a configured motor's command or reply id"
        elif "R" in data or len(data) != 2 * MIT_LEN:
            why = f"not {MIT_LEN} data bytes"
        if why:
            bad[why] += 1
            first_bad.setdefault(why, f"line {k}: {line!r}")
            continue
        per_id[can_id] += 1
        after_last_command = 0 if can_id in cmd_ids else after_last_command + 1
    commands = sum(per_id[c] for c in cmd_ids)
    replies = sum(per_id[r] for r in reply_ids)
    span = (t1 - t0) if t0 is not None else 0.0
    figs.append(f"bus log: {n} frames on {iface} over {span:.2f} s: {commands} commands, {replies} replies, "
                f"every one CAN FD with bit-rate switch: {'yes' if not bad and n else 'no'}")
    figs.append("bus log per motor (command/reply frames): " + ", ".join(
        f"0x{c:02X}/0x{r:02X} {per_id[c]}/{per_id[r]}" for _, c, r in ms))
    if n == 0:
        fail.append(f"the bus log {iface} is empty")
    for why, count in sorted(bad.items()):
        fail.append(f"bus log: {count} frame(s) {why} (first: {first_bad[why]})")
    for name, c, r in ms:
        if per_id[c] == 0 or per_id[r] == 0:
            fail.append(f"bus log: motor {name} (0x{c:02X}/0x{r:02X}) has {per_id[c]} commands, {per_id[r]} replies")
    return fail, figs, per_id, after_last_command


def found(ms, lookup, fail, missing):
    """(name, command id, entry) of each motor of `ms` that `lookup(name, id)` finds; for
    each it does not, the failure `missing(name, id)`."""
    for name, c, _ in ms:
        d = lookup(name, c)
        if d is None:
            fail.append(missing(name, c))
        else:
            yield name, c, d


def check(status, run, drives, policy, limits, cfg, log_lines):
    """Returns (failures, lines of figures)."""
    fail, figs = [], []
    if cfg is None:
        return ["no configuration (mit-config.json)"], figs
    ms, buses = motors(cfg)
    if len(ms) != len(cfg["dofs"]) or not ms:
        fail.append(f"the configuration has {len(cfg['dofs'])} DoFs, {len(ms)} of them MIT motors")
    if len(buses) != 1:
        return fail + [f"the configuration has {len(buses)} buses (the MIT run takes one)"], figs
    iface = buses[0]
    if status is None:
        fail.append("no exit statuses (mit-status.txt)")
    else:
        figs.append(f"exit statuses: {status}")
        for prog in ("run", "drives", "policy"):
            if status.get(prog) != "0":
                fail.append(f"{ {'run': 'seam run', 'drives': 'seam drives', 'policy': 'the policy client'}[prog]} "
                            f"exited with status {status.get(prog)}")
    f, g, per_id, late = check_log(log_lines if log_lines is not None else [], ms, iface)
    if log_lines is None:
        f = ["no bus log (mit-candump.log)"]
    fail += f
    figs += g
    commands = sum(per_id[c] for _, c, _ in ms)
    replies = sum(per_id[r] for _, _, r in ms)

    f, g = motion_check.check(run, drives, policy, limits)
    fail += f
    figs += g
    if run is not None:
        reports = {d.get("node"): d for d in run.get("drives", [])}
        for name, c, d in found(ms, lambda name, c: reports.get(c), fail,
                                lambda name, c: f"seam run reported no motor 0x{c:02X} ({name})"):
            if d.get("joint") != name:
                fail.append(f"seam run's motor 0x{c:02X} is {d.get('joint')!r}, not {name!r}")
            if d.get("stage") != "enabled":
                fail.append(f"seam run: {name} ended in stage {d.get('stage')!r}, not enabled")
            if d.get("fault") is not None:
                fail.append(f"seam run: {name}: fault {d.get('fault')}")
            if d.get("bad_frames") != 0:
                fail.append(f"seam run: {name}: {d.get('bad_frames')} replies refused")
            if not d.get("tpdo"):
                fail.append(f"seam run: {name}: no reply accepted")
        figs.append("seam run, replies accepted per motor: " + ", ".join(
            f"{d.get('joint')} {d.get('tpdo')}" for d in run.get("drives", [])))
        cb = run.get("can_buses", [])
        if len(cb) != 1:
            fail.append(f"seam run reported {len(cb)} buses")
        else:
            b = cb[0]
            figs.append(f"seam run, bus {b.get('name')}: tx {b.get('tx')} rx {b.get('rx')} tx dropped "
                        f"{b.get('tx_dropped')} tx errors {b.get('tx_errors')} rx errors {b.get('rx_errors')}")
            for k in ("tx_dropped", "tx_errors", "rx_errors"):
                if b.get(k) != 0:
                    fail.append(f"seam run, bus {b.get('name')}: {k} {b.get(k)}")
            if log_lines is not None:
                if b.get("tx") != commands:
                    fail.append(f"seam run sent {b.get('tx')} frames, the bus log holds {commands} commands")
                rx = b.get("rx")
                if not isinstance(rx, int) or not replies - late - len(ms) <= rx <= replies:
                    fail.append(f"seam run received {rx} frames, the bus log holds {replies} replies "
                                f"({late} of them after its last command)")
    if drives is not None:
        hb = drives.get("buses", [])
        if len(hb) != 1 or hb[0].get("iface") != iface:
            fail.append(f"seam drives served {[b.get('iface') for b in hb]}, not [{iface!r}]")
        else:
            b = hb[0]
            hosted = {d.get("node"): d for d in b.get("drives", [])}
            if sorted(hosted) != sorted(c for _, c, _ in ms):
                fail.append(f"seam drives hosted {sorted(hosted)}, not the motors {sorted(c for _, c, _ in ms)}")
            for c, d in sorted(hosted.items()):
                if d.get("nmt") != "mit":
                    fail.append(f"seam drives: node {c} is not an MIT motor ({d.get('nmt')!r})")
            figs.append("seam drives, motors at the end: " + ", ".join(
                f"0x{c:02X} {d.get('power')} at {d.get('position', 0):+.3f}" for c, d in sorted(hosted.items())))
            if log_lines is not None:
                if b.get("received") != commands:
                    fail.append(f"seam drives received {b.get('received')} frames, the bus log holds {commands} commands")
                if b.get("sent") != replies:
                    fail.append(f"seam drives sent {b.get('sent')} frames, the bus log holds {replies} replies")
    if limits is not None:
        ld = {d.get("name"): d for d in limits.get("dofs", [])}
        for name, c, d in found(ms, lambda name, c: ld.get(name), fail,
                                lambda name, c: f"tools/can_limits.py has no figures for {name}"):
            if not d.get("op_enabled"):
                fail.append(f"{name} never replied enabled (tools/can_limits.py)")
            if not d.get("moved"):
                fail.append(f"{name} did not move: targets {d.get('travel')}, reported {d.get('actual_travel')} "
                            "(tools/can_limits.py)")
        figs.append("tools/can_limits.py, travel per motor (targets/reported): " + ", ".join(
            f"{n} {d.get('travel', 0):.3f}/{d.get('actual_travel', 0):.3f}" for n, d in ld.items()))
    return fail, figs


def read_status(path):
    """mit-status.txt's `prog=status` words as a dict: (statuses, None) or (None, "NAME: why")."""
    return read_file(path, lambda text: dict(kv.split("=", 1) for kv in text.split()))


def main(out):
    errors = []
    status, e = read_status(os.path.join(out, "mit-status.txt"))
    errors.append(e)
    loaded = {}
    for key, name in (("run", "mit-run.json"), ("drives", "mit-drives.json"), ("policy", "mit-policy.json"),
                      ("limits", "mit-limits.json"), ("cfg", "mit-config.json")):
        loaded[key], e = load_json(os.path.join(out, name))
        errors.append(e)
    log, e = read_text(os.path.join(out, "mit-candump.log"))
    log_lines = None if log is None else log.splitlines()
    errors.append(e)
    for e in errors:
        if e:
            print(f"[mit] cannot read {e}")
    fail, figs = check(status, loaded["run"], loaded["drives"], loaded["policy"], loaded["limits"],
                       loaded["cfg"], log_lines)
    return report("mit", "MIT", fail, figs)


def self_test():
    """An honest run passes; each broken piece fails."""
    ms = [("j1", 1, 0x11), ("j2", 2, 0x12)]
    cfg = {"buses": [{"name": "vcanfd0", "data_bitrate": 5000000}],
           "dofs": [{"name": n, "drive": "mit", "node": c, "reply_id": r} for n, c, r in ms]}
    log = []
    for k in range(20):
        for _, c, r in ms:
            log.append(f"(0000000001.{k * 10000 + c:06d}) vcanfd0 {c:03X}##17FFF7FF33333A7FF")
            log.append(f"(0000000001.{k * 10000 + 100 + c:06d}) vcanfd0 {r:03X}##5118000800080231E")
    run = {
        "servo_hz": 100, "seconds": 8.4,
        "controller": {"ticks": 800, "running_ticks": 500, "chunks_executed": 15, "faults": 0, "timeouts": 0},
        "limits": {"violations": 0, "samples": 4000},
        "timing": {}, "stop": {"at_rest": True, "final_state": "holding (Requested)"},
        "can_buses": [{"name": "vcanfd0", "tx": 40, "rx": 39, "tx_dropped": 0, "tx_errors": 0, "rx_errors": 0}],
        "drives": [{"joint": n, "node": c, "stage": "enabled", "fault": None, "bad_frames": 0, "tpdo": 20}
                   for n, c, _ in ms],
    }
    drives = {"buses": [{"iface": "vcanfd0", "received": 40, "sent": 40,
                         "drives": [{"node": c, "nmt": "mit", "power": "disabled", "position": 0.1, "fault_code": None}
                                    for _, c, _ in ms]}]}
    policy = {"connected": True, "chunks_sent": 15}
    limits = {"failures": [], "dofs": [{"name": n, "op_enabled": True, "moved": True, "travel": 0.3,
                                        "actual_travel": 0.3} for n, _, _ in ms]}
    status = {"run": "0", "drives": "0", "policy": "0"}
    args = (status, run, drives, policy, limits, cfg, log)
    fail, _ = check(*args)
    assert not fail, fail

    def broken(i, value):
        a = list(args)
        a[i] = value
        return a

    classic = [line.replace("##1", "#") for line in log]
    cases = [
        broken(0, {**status, "drives": "1"}),
        broken(0, None),
        broken(6, classic),
        broken(6, [line.replace("##1", "##0").replace("##5", "##4") for line in log]),
        broken(6, log + ["(0000000002.000000) vcanfd0 001#7FFF7FF33333A7FF"]),
        broken(6, log + ["(0000000002.000000) vcanfd0 003##17FFF7FF33333A7FF"]),
        broken(6, log + ["(0000000002.000000) vcanfd0 001##17FFF7FF33333A7"]),
        broken(6, log + ["(0000000002.000000) vcanfd0 001##37FFF7FF33333A7FF"]),
        broken(6, [line for line in log if " 012##" not in line]),
        broken(6, []),
        broken(6, None),
        broken(1, {**run, "drives": run["drives"][:1]}),
        broken(1, {**run, "drives": [{**run["drives"][0], "stage": "enabling"}, run["drives"][1]]}),
        broken(1, {**run, "drives": [{**run["drives"][0], "fault": "reply lost"}, run["drives"][1]]}),
        broken(1, {**run, "drives": [{**run["drives"][0], "bad_frames": 2}, run["drives"][1]]}),
        broken(1, {**run, "limits": {"violations": 1}}),
        broken(1, {**run, "can_buses": [{**run["can_buses"][0], "tx": 39}]}),
        broken(1, {**run, "can_buses": [{**run["can_buses"][0], "rx": 20}]}),
        broken(1, {**run, "can_buses": [{**run["can_buses"][0], "tx_errors": 1}]}),
        broken(2, {"buses": [{**drives["buses"][0], "sent": 39}]}),
        broken(2, {"buses": [{**drives["buses"][0], "received": 41}]}),
        broken(2, {"buses": [{**drives["buses"][0], "iface": "vcan0"}]}),
        broken(2, {"buses": [{**drives["buses"][0], "drives": drives["buses"][0]["drives"][:1]}]}),
        broken(2, {"buses": [{**drives["buses"][0], "drives": [
            {**drives["buses"][0]["drives"][0], "fault_code": 7}, drives["buses"][0]["drives"][1]]}]}),
        broken(4, {**limits, "dofs": [{**limits["dofs"][0], "moved": False}, limits["dofs"][1]]}),
        broken(4, {**limits, "dofs": [{**limits["dofs"][0], "op_enabled": False}, limits["dofs"][1]]}),
        broken(4, {**limits, "failures": ["x"]}),
        broken(3, {"connected": False, "chunks_sent": 0}),
        broken(5, {**cfg, "buses": cfg["buses"] * 2}),
    ]
    for i, a in enumerate(cases):
        fail, _ = check(*a)
        assert fail, f"case {i} passed"
    print(f"[mit] self-test passed ({len(cases)} broken cases caught)")
    return 0


if __name__ == "__main__":
    run_cli(__doc__, main, self_test)
