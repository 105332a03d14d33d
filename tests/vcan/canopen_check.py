#!/usr/bin/env python3
"""Host-side check of the vcan run's CANopen scenario (tests/vcan/motion.sh, canopen_motion).

Usage: canopen_check.py OUT_DIR
       canopen_check.py --self-test

OUT_DIR holds what the VM wrote:
  canopen-config.json        `seam config show --json` of tests/vcan/canopen.toml
  canopen-drive.json         tests/vcan/canopen_drive.py's summary (nodes 1 and 2)
  canopen-run.json/.log      `seam run --json` and its log
  canopen-policy.json        the policy client
  canopen-events.txt         the script's events, with uptimes
  canopen-limits.json        tools/can_limits.py on canopen-candump.log (from the host)
  canopen-nocsp-drive1.json, canopen-nocsp-drive2.json, canopen-nocsp-run.json/.log/.status
                             the refused run: node 1 as before, node 2 without CSP

What must hold, from the drive's side (the drive records every SDO transfer as it came):
- each node was commissioned exactly as /tmp/commission-spec.md says (canopen_spec.py): the
  same transfers in the same order (a retried transfer counts once), every one answered
  without abort, the mapping entries as seam's layout, 0x1017 the configured drive
  heartbeat, 0x1016 the master's node and heartbeat_timeout_ms, 0x60C2 the servo period;
  NMT addressed to the node only (enter pre-operational, then start);
- the mapping in force at the end is seam's layout (RPDO1 controlword + target position,
  TPDO1 statusword + position actual, TPDO2 velocity actual, all synchronous), not the
  drive's default;
- the master's heartbeat was consumed (frames counted) and never lost while enabled;
- each node was enabled for at least MIN_ENABLED cycles, the position followed the target
  in every one of them, it moved, each enable started from the actual position (no jump),
  one RPDO1 per cycle, no RPDO of the wrong length;
- node 2: exactly one EMCY 0x2310 and one fault (0x2310), one fault reset with the cause
  cleared (none refused), then the walk switch-on disabled → ready to switch on → switched
  on → operation enabled, and at least MIN_AFTER_RESET enabled cycles with motion after it;
  node 1: no fault;
and from the daemon's: the drive fault seen (a fault counted, the log naming node 2 or its
joint and 0x2310), the fault reset logged, the run ended by the requested stop at rest, not in
a fault, no limit violation, chunks executed; both drives commissioned; the policy client
connected and sent chunks; tools/can_limits.py passed. The refused run: node 2's drive saw
the reads of 0x1000 and 0x6502 and nothing after them (no write, no NMT start), it never
was enabled; the daemon's summary reports node 2's commissioning as failed, naming 0x6502
and why (CSP), its log names node 2 and 0x6502, and nothing ran.

Prints the figures (commissioning time, cycles enabled and followed, heartbeat gaps, TPDOs
late as the master counted them, ...) and "VCAN CANOPEN CHECK: PASS" or "... FAIL"; exits 0
on PASS.
"""

import json
import os
import re
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import canopen_spec as spec  # noqa: E402
from check import limits_failures, load_json, read_text, report, run_cli  # noqa: E402 (the checkers' shared helpers)

MIN_ENABLED = 800
MIN_AFTER_RESET = 400
FAULT_NODE = 2
NODES = (1, 2)
MAX_ENABLE_JUMP = 2  # counts
SEAM_LAYOUT = {
    "rpdo1": ["6040:00/16", "607A:00/32"],
    "tpdo1": ["6041:00/16", "6064:00/32"],
    "tpdo2": ["606C:00/32"],
}
COB_BASE = {"rpdo1": 0x200, "tpdo1": 0x180, "tpdo2": 0x280}
WALK = ["switch_on_disabled", "ready_to_switch_on", "switched_on", "operation_enabled"]


# The master's settings the drive must have been given: seam's defaults, overridden by the
# top-level keys of tests/vcan/canopen.toml (`seam config show --json` does not show them).
MASTER_DEFAULTS = {"master_node": 127, "master_heartbeat_ms": 100, "drive_heartbeat_ms": 100,
                   "heartbeat_timeout_ms": 350}
CANOPEN_TOML = os.path.join(os.path.dirname(os.path.abspath(__file__)), "canopen.toml")


def master_settings(path=CANOPEN_TOML):
    out = dict(MASTER_DEFAULTS)
    try:
        with open(path, encoding="utf-8") as f:
            for line in f:
                if line.startswith("["):
                    break
                m = re.match(r"^(\w+)\s*=\s*(\d+)\s*(#.*)?$", line.strip())
                if m and m.group(1) in out:
                    out[m.group(1)] = int(m.group(2))
    except OSError:
        pass
    return out


def dedupe(sdo):
    """The SDO log with retries (the same request again at once) folded: (entries, retries)."""
    out, retries = [], 0
    for s in sdo:
        if out and out[-1]["req"] == s["req"] and out[-1]["result"] == s["result"]:
            retries += 1
            continue
        out.append(s)
    return out, retries


def expected_sequence(node, cfg):
    return spec.commission_sequence(
        node,
        master=int(cfg.get("master_node", 127)),
        heartbeat_ms=cfg.get("drive_heartbeat_ms"),
        consumer_ms=cfg.get("heartbeat_timeout_ms"),
        period=None,
    )


def check_commissioning(d, cfg, fail, figs, who):
    node = d["node"]
    sdo, retries = dedupe(d.get("sdo", []))
    want = expected_sequence(node, cfg)
    reqs = [s["req"] for s in sdo]
    for k, step in enumerate(want):
        if k >= len(reqs):
            fail.append(f"{who}: the master stopped after {len(reqs)} SDO transfers; next expected "
                        f"{spec.step_text(step)}")
            break
        if not spec.step_matches(step, reqs[k]):
            fail.append(f"{who}: SDO transfer {k + 1} was {reqs[k]!r}, expected {spec.step_text(step)!r}")
            break
    if len(reqs) > len(want):
        fail.append(f"{who}: {len(reqs) - len(want)} SDO transfers after commissioning: {reqs[len(want):][:4]}")
    aborts = [s for s in sdo if s["result"].startswith("abort") or s["result"] == "no answer"]
    for a in aborts[:4]:
        fail.append(f"{who}: {a['req']} answered {a['result']}")
    res = {s["req"]: s["result"] for s in sdo}
    for req, ok in (("r 1000:00", lambda v: v & 0xFFFF == 402), ("r 6502:00", lambda v: v & 0x80),
                    ("r 6061:00", lambda v: v == 8)):
        r = res.get(req, "")
        m = re.match(r"ok ([0-9A-F]+)$", r)
        if not m or not ok(int(m.group(1), 16)):
            fail.append(f"{who}: {req} answered {r!r}")
    # The settings the master derives.
    w = dict(x[2:].split("=", 1) for x in reqs if x.startswith("w ") and "=" in x)
    try:
        units, exp = int(w["60C2:01"], 16), int(w["60C2:02"], 16)
        exp = exp - 256 if exp > 127 else exp
        period = units * 10.0 ** exp
        servo = 1.0 / float(cfg["servo_hz"])
        if abs(period - servo) > 1e-9:
            fail.append(f"{who}: interpolation period {units}e{exp} s, servo period {servo} s")
    except (KeyError, ValueError):
        period = None
    hb = int(w.get("1017:00", "0"), 16)
    cons = int(w.get("1016:01", "0"), 16)
    if hb <= 0:
        fail.append(f"{who}: producer heartbeat 0x1017 = {hb}")
    if cons >> 16 != int(cfg.get("master_node", 127)) or not cons & 0xFFFF:
        fail.append(f"{who}: 0x1016:01 = 0x{cons:X} (consumer of node {cons >> 16}, {cons & 0xFFFF} ms)")
    t = [s["t"] for s in sdo]
    figs.append(f"{who}: {len(sdo)} SDO transfers ({retries} retried) in "
                f"{(t[-1] - t[0]) * 1e3 if t else 0:.0f} ms; first SDO → NMT start "
                f"{fmt_s(d.get('commission_s'))}, → operation enabled {fmt_s(d.get('enable_after_first_sdo_s'))}; "
                f"0x1017 {hb} ms, 0x1016 node {cons >> 16} {cons & 0xFFFF} ms, period "
                f"{'-' if period is None else f'{period * 1e3:g} ms'}")
    # Mapping in force.
    mp = d.get("mapping", {})
    for name, entries in SEAM_LAYOUT.items():
        got = mp.get(name)
        want_m = {"cob_id": f"0x{COB_BASE[name] + node:03X}", "valid": True, "trans_type": 1, "entries": entries}
        if got != want_m:
            fail.append(f"{who}: {name} in force is {got}, expected {want_m}")
    for name, got in mp.items():
        if name not in SEAM_LAYOUT and got.get("valid"):
            fail.append(f"{who}: {name} is valid: {got}")
    # NMT.
    nmt = d.get("nmt", [])
    cmds = [(n["cmd"], n["to"]) for n in nmt]
    if any(to != node for _, to in cmds):
        fail.append(f"{who}: NMT commands not addressed to the node: {cmds}")
    seq = [c for c, _ in cmds]
    if "0x80" not in seq or "0x01" not in seq or seq.index("0x80") > seq.index("0x01"):
        fail.append(f"{who}: NMT commands {seq} (expected enter pre-operational, then start)")


def fmt_s(x):
    return "-" if x is None else f"{x * 1e3:.0f} ms"


def check_drive_run(d, cfg, fail, figs, who, dof):
    node = d["node"]
    hb = d.get("heartbeat", {})
    cons = hb.get("consumers", [])
    if cons != [{"node": int(cfg.get("master_node", 127)), "ms": cfg.get("heartbeat_timeout_ms", cons and cons[0].get("ms"))}]:
        fail.append(f"{who}: heartbeat consumers {cons}")
    if not hb.get("frames"):
        fail.append(f"{who}: no master heartbeat consumed")
    if "drive_heartbeat_ms" in cfg and hb.get("producer_ms") != cfg["drive_heartbeat_ms"]:
        fail.append(f"{who}: producer heartbeat {hb.get('producer_ms')} ms, configured {cfg['drive_heartbeat_ms']}")
    hb_faults = [f for f in d.get("faults", []) if f["code"] == "0x8130"]
    if hb_faults:
        fail.append(f"{who}: the master's heartbeat was lost while enabled: {hb_faults[0]}")
    if (hb.get("timeouts") or 0) > 1:
        fail.append(f"{who}: {hb.get('timeouts')} heartbeat timeouts (one, after the daemon exits, is allowed)")
    en, fo = d.get("enabled_cycles", 0), d.get("followed_cycles", 0)
    if en < MIN_ENABLED:
        fail.append(f"{who}: enabled for {en} cycles (need {MIN_ENABLED})")
    if fo != en:
        fail.append(f"{who}: the position followed the target in {fo} of {en} enabled cycles")
    for k in ("rpdo_overwritten", "rpdo_length_errors", "rpdo_bad_mode", "rpdo_ignored"):
        if d.get(k):
            fail.append(f"{who}: {k} = {d[k]}")
    sent = d.get("tpdo_sent", {})
    if sent.get("tpdo1") != d.get("syncs") or sent.get("tpdo2") != d.get("syncs"):
        fail.append(f"{who}: TPDOs sent {sent} for {d.get('syncs')} SYNCs")
    jumps = [e for e in d.get("enables", []) if e["error_counts"] > MAX_ENABLE_JUMP]
    if jumps:
        fail.append(f"{who}: enabled with the target {jumps[0]['error_counts']} counts from the actual position")
    pos = d.get("position", {})
    cpu = float(dof["counts_per_unit"])
    travel = (pos.get("max") or 0) - (pos.get("min") or 0)
    need = 0.005 * (float(dof["max"]) - float(dof["min"])) * cpu
    if travel < need:
        fail.append(f"{who}: moved {travel} counts (need {need:.0f})")
    figs.append(f"{who}: {d.get('syncs')} SYNCs, {en} cycles enabled, {fo} followed (max following error "
                f"{d.get('max_following_error')} counts, lag {d.get('lag_ms')} ms), travel {travel / cpu:.3f} "
                f"{dof.get('unit', '')}, {len(d.get('enables', []))} enables, master heartbeats {hb.get('frames')} "
                f"(max gap {hb.get('max_gap_ms')} ms, {hb.get('timeouts')} timeouts), RPDOs {d.get('rpdo_received')}, "
                f"TPDOs {sent}, EMCY {[e['code'] for e in d.get('emcy', [])]}")
    codes = [e["code"] for e in d.get("emcy", []) if e["code"] != "0x8130"]
    faults = [f["code"] for f in d.get("faults", [])]
    if node == FAULT_NODE:
        if codes != ["0x2310", "0x0000"]:
            fail.append(f"{who}: EMCY codes {codes} (expected 0x2310, then the error reset 0x0000)")
        if faults != ["0x2310"]:
            fail.append(f"{who}: faults {faults} (expected one, 0x2310)")
        if d.get("fault_resets") != 1 or d.get("fault_resets_refused"):
            fail.append(f"{who}: {d.get('fault_resets')} fault resets, {d.get('fault_resets_refused')} refused "
                        "(expected one, none refused)")
        changes = d.get("state_changes", [])
        k = next((i for i, c in enumerate(changes) if c.get("why") == "fault reset"), None)
        if k is None:
            fail.append(f"{who}: no fault reset among the state changes")
        else:
            walk = [changes[k]["to"]] + [c["to"] for c in changes[k + 1:k + 4]]
            if walk != WALK:
                fail.append(f"{who}: after the fault reset the drive went {walk}, expected {WALK}")
            cws = [c["cw"] for c in changes[k:k + 4]]
            figs.append(f"{who}: fault reset by controlword {cws[0]}, then {cws[1:]}")
        a = d.get("after_last_reset") or {}
        if (a.get("enabled_cycles") or 0) < MIN_AFTER_RESET:
            fail.append(f"{who}: {a.get('enabled_cycles')} cycles enabled after the reset (need {MIN_AFTER_RESET})")
        if (a.get("moved_counts") or 0) < need:
            fail.append(f"{who}: moved {a.get('moved_counts')} counts after the reset (need {need:.0f})")
        figs.append(f"{who}: after the fault reset {a.get('enabled_cycles')} cycles enabled, "
                    f"{a.get('followed_cycles')} followed, moved {(a.get('moved_counts') or 0) / cpu:.3f} {dof.get('unit', '')}")
    else:
        if codes or faults or d.get("fault_resets"):
            fail.append(f"{who}: EMCY {codes}, faults {faults}, resets {d.get('fault_resets')} (expected none)")


def check_daemon(run, log, fail, figs, cfg, retries):
    if run is None:
        fail.append("no summary from seam run")
        return
    c, st, lim = run.get("controller", {}), run.get("stop", {}), run.get("limits", {})
    figs.append(f"seam run: {run.get('seconds', 0):.2f} s, chunks executed {c.get('chunks_executed')}, faults "
                f"{c.get('faults')}, stop {st.get('reason')} at rest {st.get('at_rest')}, final state "
                f"{st.get('final_state')}, violations {lim.get('violations')}")
    if (c.get("faults") or 0) < 1:
        fail.append("seam run counted no fault (the drive's EMCY 0x2310 / fault)")
    if (c.get("chunks_executed") or 0) < 3:
        fail.append(f"seam run executed {c.get('chunks_executed')} chunks")
    if lim.get("violations") != 0:
        fail.append(f"seam run counted {lim.get('violations')} limit violations")
    if st.get("reason") != "signal" or not st.get("at_rest"):
        fail.append(f"seam run stopped by {st.get('reason')}, at rest {st.get('at_rest')} (expected the SIGTERM stop, at rest)")
    final = st.get("final_state") or ""
    if not final or final.startswith("fault"):
        fail.append(f"seam run ended in {final!r}")
    drives = run.get("drives")
    if not isinstance(drives, list) or len(drives) != len(NODES):
        fail.append(f"seam run's summary reports drives {drives!r}")
    else:
        for r in drives:
            figs.append(f"seam run, drive {r.get('joint')} (node {r.get('node')}): stage {r.get('stage')}, "
                        f"commissionings {r.get('commissionings')}, SDO {r.get('sdo_transfers')}, TPDO {r.get('tpdo')} "
                        f"late {r.get('tpdo_late')}, heartbeats {r.get('heartbeats')}, EMCY {r.get('emcy')}, "
                        f"bad frames {r.get('bad_frames')}, fault {r.get('fault')}")
            if not r.get("commissioned") or r.get("commissioning_failed") or r.get("commissionings") != 1:
                fail.append(f"seam run: drive node {r.get('node')} commissioned {r.get('commissioned')}, "
                            f"failed {r.get('commissioning_failed')}, {r.get('commissionings')} commissionings")
            if r.get("node") == FAULT_NODE and not r.get("emcy"):
                fail.append(f"seam run: no EMCY counted from node {FAULT_NODE}")
            # The answers to the master's own SDO retries arrive after it moved on, and it
            # counts them as bad frames: those (the drive saw each retried request) are not.
            extra = (r.get("bad_frames") or 0) - retries.get(r.get("node"), 0)
            if extra > 0:
                fail.append(f"seam run: {r.get('bad_frames')} bad frames from node {r.get('node')}, "
                            f"{retries.get(r.get('node'), 0)} of them answers to retried SDO requests")
    if log is None:
        fail.append("no log from seam run")
    else:
        joint = cfg["dofs"][NODES.index(FAULT_NODE)]["name"]
        lines = [ln for ln in log.splitlines() if "2310" in ln and (f"node {FAULT_NODE}" in ln or joint in ln
                                                                   or f"node={FAULT_NODE}" in ln)]
        if not lines:
            fail.append(f"seam run's log names no fault 0x2310 of node {FAULT_NODE} ({joint})")
        else:
            figs.append(f"seam run's log: {lines[0].strip()[:200]}")
        if "faults reset" not in log:
            fail.append("seam run's log shows no fault reset (SIGUSR1)")


def check_events(text, fail, figs):
    if text is None:
        fail.append("no canopen-events.txt")
        return
    kinds = [ln.split()[1] for ln in text.splitlines() if len(ln.split()) >= 2]
    for k in ("enabled", "fault-file-created", "drive-fault", "fault-file-removed", "sigusr1", "drive-reset",
              "moving-again", "seam-exit", "nocsp-seam-exit", "done"):
        if k not in kinds:
            fail.append(f"the scenario did not get to {k!r}")
    for ln in text.splitlines():
        if " timeout " in f" {ln} " or " error " in f" {ln} ":
            fail.append(f"the scenario: {ln}")
    m = re.search(r"^\S+ seam-exit status (\d+)", text, re.M)
    if m and m.group(1) != "0":
        fail.append(f"seam run exited with status {m.group(1)}")
    ev = {}
    for ln in text.splitlines():
        p = ln.split()
        if len(p) >= 2 and p[1] not in ev:
            try:
                ev[p[1]] = float(p[0])
            except ValueError:
                pass
    if "seam-run" in ev and "enabled" in ev and "drive-reset" in ev and "moving-again" in ev:
        figs.append(f"scenario: seam run → both drives enabled long enough in {ev['enabled'] - ev['seam-run']:.1f} s, "
                    f"fault file → drive fault {ev.get('drive-fault', 0) - ev.get('fault-file-created', 0):.1f} s, "
                    f"SIGUSR1 → drive reset {ev['drive-reset'] - ev.get('sigusr1', 0):.1f} s, "
                    f"→ {MIN_AFTER_RESET} cycles again {ev['moving-again'] - ev['drive-reset']:.1f} s")




REFUSED_READS = ["r 1000:00", "r 6502:00"]


def refused_requests(d):
    """The SDO requests (retries folded) and the NMT commands a drive of the refused run saw."""
    sdo, _ = dedupe(d.get("sdo", []))
    return [s["req"] for s in sdo], [n["cmd"] for n in d.get("nmt", [])]


def check_not_started(d, node, nmt, fail):
    """The refused run's drive of NODE was neither started (NMT 0x01) nor enabled."""
    if "0x01" in nmt:
        fail.append(f"refused run: node {node} was started (NMT 0x01)")
    if d.get("enabled_cycles") or d.get("first_enabled_t") is not None:
        fail.append(f"refused run: node {node} was enabled")


def check_nocsp(d1, d2, run, log, status, fail, figs, cfg):
    if d2 is None:
        fail.append("no summary from the drive without CSP")
    else:
        d = d2["drives"][0]
        reqs, nmt = refused_requests(d)
        figs.append(f"refused run, node 2 (no CSP, 0x6502 = {d.get('supported_modes')}): SDO {reqs}, "
                    f"NMT {nmt}, state {d.get('state')}")
        if d.get("csp_supported"):
            fail.append("the refused run's node 2 drive supports CSP")
        if reqs != REFUSED_READS:
            fail.append(f"refused run: node 2's drive saw {reqs}, expected only the reads of 0x1000 and 0x6502")
        check_not_started(d, 2, nmt, fail)
    if d1 is not None:
        d = d1["drives"][0]
        reqs, nmt = refused_requests(d)
        aborts = [s["result"] for s in d.get("sdo_aborts", [])]
        figs.append(f"refused run, node 1 (no 0x6502 object): SDO {reqs}, aborts {aborts}, "
                    f"NMT {nmt}, state {d.get('state')}")
        if reqs != REFUSED_READS:
            fail.append(f"refused run: node 1's drive saw {reqs}, expected only the reads of 0x1000 and 0x6502")
        if not aborts or not all("06020000" in a for a in aborts):
            fail.append(f"refused run: node 1's drive did not abort the 0x6502 read with 0x06020000 ({aborts})")
        check_not_started(d, 1, nmt, fail)
    else:
        fail.append("no summary from the refused run's node 1 drive")
    st = None if status is None else status.strip()
    figs.append(f"refused run: seam run exit status {st}")
    if st in (None, "", "0"):
        fail.append(f"refused run: seam run exited with status {st!r} (expected an error: a drive did not commission)")
    if run is None:
        fail.append("no summary from the refused seam run")
    else:
        c = run.get("controller", {})
        if c.get("chunks_executed") or c.get("running_ticks"):
            fail.append(f"refused run: seam run executed {c.get('chunks_executed')} chunks, "
                        f"{c.get('running_ticks')} running ticks")
        # seam's report of each drive: its commissioning failed, naming 0x6502 and why.
        for node, names_why, want in (
            (1, lambda t: "0x6502" in t and "0x06020000" in t, "naming 0x6502 and the abort code 0x06020000"),
            (2, lambda t: "6502" in t and re.search(r"CSP|cyclic synchronous", t, re.I), "naming 0x6502 and CSP"),
        ):
            r = next((r for r in run.get("drives") or [] if r.get("node") == node), None)
            if r is None:
                fail.append(f"refused run: the summary has no drive node {node}")
                continue
            figs.append(f"refused run, seam's report of node {node}: {r.get('fault')!r}")
            if not r.get("commissioning_failed") or not names_why(r.get("fault") or ""):
                fail.append(f"refused run: node {node} reported {r!r}; expected a failed commissioning {want}")
    if log is None:
        fail.append("no log from the refused seam run")
    else:
        hits = [ln for ln in log.splitlines() if "6502" in ln and ("node 2" in ln or "node=2" in ln
                                                                 or cfg["dofs"][1]["name"] in ln)]
        if not hits:
            fail.append("refused run: seam run's log does not name node 2 and 0x6502")
        else:
            figs.append(f"refused run, seam run's log: {hits[0].strip()[:240]}")
        never = [ln for ln in log.splitlines() if "never ran" in ln]
        if (not never or "6502" not in never[-1] or cfg["dofs"][1]["name"] not in never[-1]
                or cfg["dofs"][0]["name"] not in never[-1] or "0x06020000" not in never[-1]):
            fail.append(f"refused run: no 'never ran' line naming {cfg['dofs'][0]['name']}, {cfg['dofs'][1]['name']}, "
                        f"0x6502 and 0x06020000 ({never})")
        else:
            figs.append(f"refused run, seam run's error: {never[-1].strip()[:300]}")


def check(out):
    fail, figs = [], []
    cfg, e = load_json(os.path.join(out, "canopen-config.json"))
    if cfg is None:
        return [f"cannot read {e}"], figs
    cfg = {**master_settings(), **cfg}
    drive, e = load_json(os.path.join(out, "canopen-drive.json"))
    if drive is None:
        fail.append(f"cannot read {e}")
    else:
        if drive.get("internal_errors"):
            fail.append(f"the drive counted {drive['internal_errors']} internal errors")
        by_node = {d["node"]: d for d in drive.get("drives", [])}
        figs.append(f"drive: canopen {drive.get('versions', {}).get('canopen')}, python-can "
                    f"{drive.get('versions', {}).get('python-can')}, {drive.get('seconds')} s")
        for i, n in enumerate(NODES):
            d = by_node.get(n)
            if d is None:
                fail.append(f"the drive's summary has no node {n}")
                continue
            who = f"node {n} ({cfg['dofs'][i]['name']})"
            check_commissioning(d, cfg, fail, figs, who)
            check_drive_run(d, cfg, fail, figs, who, cfg["dofs"][i])
    retries = {}
    if drive is not None:
        retries = {d["node"]: dedupe(d.get("sdo", []))[1] for d in drive.get("drives", [])}
    run, _ = load_json(os.path.join(out, "canopen-run.json"))
    check_daemon(run, read_text(os.path.join(out, "canopen-run.log"))[0], fail, figs, cfg, retries)
    policy, _ = load_json(os.path.join(out, "canopen-policy.json"))
    if policy is None or not policy.get("connected") or (policy.get("chunks_sent") or 0) < 3:
        fail.append(f"the policy client: {policy}")
    else:
        figs.append(f"policy client: requests {policy.get('requests')}, chunks sent {policy.get('chunks_sent')}")
    limits, _ = load_json(os.path.join(out, "canopen-limits.json"))
    fail += limits_failures(limits)
    check_events(read_text(os.path.join(out, "canopen-events.txt"))[0], fail, figs)
    d1, _ = load_json(os.path.join(out, "canopen-nocsp-drive1.json"))
    d2, _ = load_json(os.path.join(out, "canopen-nocsp-drive2.json"))
    nrun, _ = load_json(os.path.join(out, "canopen-nocsp-run.json"))
    check_nocsp(d1, d2, nrun, read_text(os.path.join(out, "canopen-nocsp-run.log"))[0],
                read_text(os.path.join(out, "canopen-nocsp-run.status"))[0], fail, figs, cfg)
    return fail, figs


def main(out):
    fail, figs = check(out)
    return report("canopen", "CANOPEN", fail, figs)


# --- self-test ----------------------------------------------------------------------------

def _good(tmp):
    """A consistent set of files, as a correct run would leave them."""
    cfg = {"servo_hz": 100, "heartbeat_timeout_ms": 1000, "drive_heartbeat_ms": 100, "master_node": 127,
           "dofs": [{"name": "shoulder", "node": 1, "counts_per_unit": 83443.0, "min": -3.0, "max": 3.0, "unit": "rad"},
                    {"name": "elbow", "node": 2, "counts_per_unit": 83443.0, "min": -2.0, "max": 2.0, "unit": "rad"}]}

    def sdo(node):
        out = []
        for k, st in enumerate(spec.commission_sequence(node, 127, 100, 1000, (10, -3))):
            if st[0] == "r":
                v = {0x1000: "20192", 0x6502: "A5", 0x6061: "8"}[st[1]]
                out.append({"t": 0.01 * k, "req": spec.step_text(st), "result": f"ok {v}"})
            else:
                out.append({"t": 0.01 * k, "req": spec.step_text(st), "result": "ok"})
        return out

    def drive(node):
        n = 1200
        d = {
            "node": node, "csp_supported": True, "lag_ms": 5.0, "sdo": sdo(node), "sdo_aborts": [],
            "mapping": {k: {"cob_id": f"0x{COB_BASE[k] + node:03X}", "valid": True, "trans_type": 1, "entries": v}
                        for k, v in SEAM_LAYOUT.items()},
            "nmt": [{"t": 0, "cmd": "0x80", "to": node}, {"t": 1, "cmd": "0x01", "to": node}],
            "heartbeat": {"producer_ms": 100, "consumers": [{"node": 127, "ms": 1000}], "frames": 150,
                          "max_gap_ms": 120.0, "timeouts": 1},
            "syncs": n + 10, "enabled_cycles": n, "followed_cycles": n, "max_following_error": 300,
            "rpdo_received": {"rpdo1": n + 10}, "rpdo_overwritten": 0, "rpdo_length_errors": 0,
            "rpdo_bad_mode": 0, "rpdo_ignored": 0, "tpdo_sent": {"tpdo1": n + 10, "tpdo2": n + 10},
            "enables": [{"t": 1, "error_counts": 0}], "position": {"min": -20000, "max": 20000},
            "emcy": [{"code": "0x8130"}], "faults": [], "fault_resets": 0, "fault_resets_refused": 0,
            "state_changes": [], "commission_s": 0.4, "enable_after_first_sdo_s": 0.6,
        }
        if node == FAULT_NODE:
            d["emcy"] = [{"code": "0x2310"}, {"code": "0x0000"}, {"code": "0x8130"}]
            d["faults"] = [{"code": "0x2310"}]
            d["fault_resets"] = 1
            d["enables"].append({"t": 9, "error_counts": 1})
            d["state_changes"] = [{"to": "fault", "cw": "0x000F"}, {"to": "switch_on_disabled", "cw": "0x0080", "why": "fault reset"},
                                  {"to": "ready_to_switch_on", "cw": "0x0006"}, {"to": "switched_on", "cw": "0x0007"},
                                  {"to": "operation_enabled", "cw": "0x000F"}]
            d["after_last_reset"] = {"enabled_cycles": 500, "followed_cycles": 500, "moved_counts": 9000}
        return d

    files = {
        "canopen-config.json": cfg,
        "canopen-drive.json": {"internal_errors": 0, "drives": [drive(1), drive(2)]},
        "canopen-run.json": {"seconds": 20.0, "controller": {"chunks_executed": 90, "faults": 1},
                             "stop": {"reason": "signal", "at_rest": True, "final_state": "holding (Requested)"},
                             "limits": {"violations": 0},
                             "drives": [{"node": n, "joint": j, "commissioned": True, "commissioning_failed": False,
                                         "commissionings": 1, "emcy": 2 if n == 2 else 0, "bad_frames": 0}
                                        for n, j in ((1, "shoulder"), (2, "elbow"))]},
        "canopen-policy.json": {"connected": True, "chunks_sent": 90},
        "canopen-limits.json": {"failures": []},
        "canopen-nocsp-drive1.json": {"drives": [{"node": 1, "csp_supported": False, "supported_modes": None,
                                                  "sdo": [{"t": 0, "req": "r 1000:00", "result": "ok 20192"},
                                                          {"t": 0.1, "req": "r 6502:00", "result": "abort 0x06020000"}],
                                                  "sdo_aborts": [{"t": 0.1, "req": "r 6502:00",
                                                                  "result": "abort 0x06020000"}],
                                                  "nmt": [{"cmd": "0x80", "to": 1}], "enabled_cycles": 0,
                                                  "first_enabled_t": None}]},
        "canopen-nocsp-drive2.json": {"drives": [{"node": 2, "csp_supported": False, "supported_modes": "0x00000025",
                                                  "sdo": [{"t": 0, "req": "r 1000:00", "result": "ok 20192"},
                                                          {"t": 0.05, "req": "r 1000:00", "result": "ok 20192"},
                                                          {"t": 0.1, "req": "r 6502:00", "result": "ok 25"}],
                                                  "nmt": [{"cmd": "0x80", "to": 2}], "enabled_cycles": 0,
                                                  "first_enabled_t": None}]},
        "canopen-nocsp-run.json": {"controller": {"chunks_executed": 0, "running_ticks": 0},
                                   "drives": [{"node": 1, "commissioning_failed": True,
                                               "fault": "commissioning failed at 0x6502:00: SDO abort 0x06020000"},
                                              {"node": 2, "commissioning_failed": True,
                                               "fault": "commissioning: 0x6502:00 supported drive modes lack CSP (bit 7)"}]},
    }
    texts = {
        "canopen-run.log": "WARN drive fault node 2 (elbow): EMCY 0x2310 over-current\nINFO faults reset: the drives ...\n",
        "canopen-nocsp-run.log": "ERROR node 2: commissioning refused: 0x6502 has no CSP\n"
                                 "seam: never ran: 2 drive(s) did not commission: shoulder (node 1 on can0): "
                                 "commissioning failed at 0x6502:00: SDO abort 0x06020000; elbow (node 2 on can0): "
                                 "commissioning failed at 0x6502:00\n",
        "canopen-nocsp-run.status": "1\n",
        "canopen-events.txt": "\n".join(f"{t} {k} x" for t, k in enumerate(
            ("start", "drive-up", "seam-run", "enabled", "fault-file-created", "drive-fault", "fault-file-removed",
             "sigusr1", "drive-reset", "moving-again", "sigterm")))
        + "\n20 seam-exit status 0\n21 drive-exit status 0, policy 0\n22 nocsp-seam-exit status 1\n23 done x\n",
    }
    for name, content in {**files, **texts}.items():
        _write(tmp, name, content)
    return files, texts


def _write(tmp, name, content):
    """Writes tmp/NAME: a str as it is, anything else as JSON."""
    with open(os.path.join(tmp, name), "w", encoding="utf-8") as f:
        if isinstance(content, str):
            f.write(content)
        else:
            json.dump(content, f)


def self_test():
    import copy
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        files, texts = _good(tmp)
        fail, _ = check(tmp)
        assert not fail, fail

        def drive_sdo_swap(x):
            s = x["drives"][1]["sdo"]
            s[3], s[4] = s[4], s[3]  # two mapping entries in the other order

        def drive_mapping_default(x):
            x["drives"][0]["mapping"]["tpdo1"]["entries"] = ["6041:00/16", "6061:00/8"]

        def drive_abort(x):
            x["drives"][0]["sdo"][5]["result"] = "abort 0x06010000 (Unsupported access to an object)"

        def drive_extra_write(x):
            x["drives"][0]["sdo"].append({"t": 9, "req": "w 6060:00=8", "result": "ok"})

        def drive_broadcast_nmt(x):
            x["drives"][0]["nmt"][1]["to"] = "all"

        def drive_few_cycles(x):
            x["drives"][0]["enabled_cycles"] = x["drives"][0]["followed_cycles"] = 100

        def drive_not_followed(x):
            x["drives"][1]["followed_cycles"] -= 3

        def drive_no_emcy(x):
            x["drives"][1]["emcy"] = [{"code": "0x8130"}]

        def drive_no_reset(x):
            x["drives"][1]["fault_resets"] = 0

        def drive_refused_reset(x):
            x["drives"][1]["fault_resets_refused"] = 1

        def drive_no_motion_after(x):
            x["drives"][1]["after_last_reset"]["moved_counts"] = 10

        def drive_bad_walk(x):
            x["drives"][1]["state_changes"][3]["to"] = "operation_enabled"

        def drive_jump(x):
            x["drives"][1]["enables"][1]["error_counts"] = 5000

        def drive_hb_fault(x):
            x["drives"][0]["faults"] = [{"code": "0x8130"}]

        def drive_wrong_consumer(x):
            x["drives"][0]["heartbeat"]["consumers"] = [{"node": 127, "ms": 350}]

        def drive_period(x):
            for s in x["drives"][0]["sdo"]:
                if s["req"].startswith("w 60C2:01="):
                    s["req"] = "w 60C2:01=4"

        def drive_overwritten(x):
            x["drives"][0]["rpdo_overwritten"] = 2

        def run_no_fault(x):
            x["controller"]["faults"] = 0

        def run_final_fault(x):
            x["stop"]["final_state"] = "fault (drive 2)"

        def run_no_drives(x):
            del x["drives"]

        def run_bad_frames(x):
            x["drives"][0]["bad_frames"] = 1

        def nocsp_written(x):
            x["drives"][0]["sdo"].append({"t": 1, "req": "w 1400:01=80000202", "result": "ok"})

        def nocsp_started(x):
            x["drives"][0]["nmt"].append({"cmd": "0x01", "to": 2})

        def nocsp_report(x):
            x["drives"][0]["fault"] = "commissioning failed"

        def nocsp_ran(x):
            x["controller"]["chunks_executed"] = 4

        def nocsp1_no_abort(x):
            x["drives"][0]["sdo_aborts"] = []

        def nocsp1_started(x):
            x["drives"][0]["nmt"].append({"cmd": "0x01", "to": 1})

        def nocsp_report2(x):
            x["drives"][1]["fault"] = "commissioning failed"

        mutations = [
            ("canopen-drive.json", f) for f in (
                drive_sdo_swap, drive_mapping_default, drive_abort, drive_extra_write, drive_broadcast_nmt,
                drive_few_cycles, drive_not_followed, drive_no_emcy, drive_no_reset, drive_refused_reset,
                drive_no_motion_after, drive_bad_walk, drive_jump, drive_hb_fault, drive_wrong_consumer,
                drive_period, drive_overwritten)
        ] + [("canopen-run.json", f) for f in (run_no_fault, run_final_fault, run_no_drives, run_bad_frames)] + [
            ("canopen-nocsp-drive2.json", nocsp_written), ("canopen-nocsp-drive2.json", nocsp_started),
            ("canopen-nocsp-run.json", nocsp_report), ("canopen-nocsp-run.json", nocsp_ran),
            ("canopen-nocsp-run.json", nocsp_report2),
            ("canopen-nocsp-drive1.json", nocsp1_no_abort), ("canopen-nocsp-drive1.json", nocsp1_started),
            ("canopen-limits.json", lambda x: x.update(failures=["a jerk spike"])),
            ("canopen-policy.json", lambda x: x.update(connected=False)),
        ]
        for name, mutate in mutations:
            x = copy.deepcopy(files[name])
            mutate(x)
            _write(tmp, name, x)
            fail, _ = check(tmp)
            assert fail, f"{name}: {getattr(mutate, '__name__', 'lambda')} passed"
            _write(tmp, name, files[name])
        text_mutations = [
            ("canopen-run.log", "INFO all fine\n"),
            ("canopen-nocsp-run.log", "ERROR something failed\n"),
            ("canopen-nocsp-run.log", "ERROR node 2: 0x6502 without CSP\n"),
            ("canopen-nocsp-run.status", "0\n"),
            ("canopen-events.txt", texts["canopen-events.txt"].replace("moving-again", "timeout")),
            ("canopen-events.txt", texts["canopen-events.txt"].replace("seam-exit status 0", "seam-exit status 1")),
        ]
        for name, text in text_mutations:
            _write(tmp, name, text)
            fail, _ = check(tmp)
            assert fail, f"{name}: {text[:40]!r} passed"
            _write(tmp, name, texts[name])
        os.unlink(os.path.join(tmp, "canopen-drive.json"))
        assert check(tmp)[0]
    print(f"[canopen] self-test passed ({len(mutations) + len(text_mutations) + 1} broken cases caught)")
    return 0


if __name__ == "__main__":
    run_cli(__doc__, main, self_test)
