#!/usr/bin/env python3
"""Host-side check of the vcan motion run's summaries.

Usage: motion_check.py OUT_DIR
       motion_check.py --self-test

OUT_DIR holds what the VM wrote: run.json (`seam run --json`), drives.json (`seam drives
--json`), policy.json (tests/vcan/policy.py), estop-press.json and estop-silent.json (two
short `seam run --estop can:0:0x0F0:600` runs: the safety relay's frame, released for 4 s,
then reports pressed, or stops coming) and, from the host, limits.json (tools/can_limits.py).
Each e-stop run must take released frames first (the input not asserted before 2.5 s), then
count one e-stop, end in "fault (e-stop)" at rest, with no limit violation; the pressed run
must have taken pressed frames, the silent one none. Checks that the daemon ran chunks from the client (at least
MIN_EXECUTED executed, at least MIN_RUNNING_S seconds in the running state), saw no fault,
no upstream timeout and no limit violation on its commands, and came to rest after the stop
in a state that is not a fault (the requested stop ends holding, drives enabled); that no
simulated drive latched a fault; that the client connected and sent chunks. Prints
the figures and "VCAN MOTION CHECK: PASS" or "VCAN MOTION CHECK: FAIL"; exits 0 on PASS.
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from check import limits_failures, load_json, report, run_cli  # noqa: E402 (the checkers' shared helpers)

MIN_EXECUTED = 3
MIN_RUNNING_S = 2.0


def check(run, drives, policy, limits):
    """Returns (failures, lines of figures)."""
    fail, figs = [], []
    if run is None:
        fail.append("no summary from seam run")
    else:
        c, lim, t, st = run.get("controller", {}), run.get("limits", {}), run.get("timing", {}), run.get("stop", {})
        hz = float(run.get("servo_hz") or 0) or 250.0
        running_s = c.get("running_ticks", 0) / hz
        figs.append(
            f"seam run: {run.get('seconds', 0):.2f} s, {c.get('ticks', 0)} ticks ({running_s:.2f} s running), "
            f"requests {c.get('requests')}, chunks received {c.get('chunks_received')} executed "
            f"{c.get('chunks_executed')} stale {c.get('chunks_stale')} rejected {c.get('chunks_rejected')}, "
            f"delay median {c.get('delay_median')} p95 {c.get('delay_p95')} frames, underruns {c.get('underruns')}, "
            f"timeouts {c.get('timeouts')}, faults {c.get('faults')}, CAN tx {c.get('can_tx')} rx {c.get('can_rx')}")
        figs.append(
            f"seam run commands: {lim.get('samples')} samples, violations {lim.get('violations')}, "
            f"max v/a/j ratio {lim.get('max_v_ratio', 0):.4f}/{lim.get('max_a_ratio', 0):.4f}/{lim.get('max_j_ratio', 0):.4f}")
        wl = t.get("wake_latency_us", {})
        figs.append(
            f"seam run timing: {t.get('periods')} periods, overruns {t.get('overruns')}, skipped {t.get('skipped')}, "
            f"wake latency median {wl.get('median')} p99 {wl.get('p99')} max {wl.get('max')} us")
        figs.append(
            f"seam run stop: {st.get('reason')} at {st.get('requested_at_s', 0):.2f} s, at rest {st.get('at_rest')} "
            f"after {st.get('stop_ms', 0):.0f} ms, final state {st.get('final_state')}")
        if (c.get("chunks_executed") or 0) < MIN_EXECUTED:
            fail.append(f"seam run executed {c.get('chunks_executed')} chunks (need {MIN_EXECUTED})")
        if running_s < MIN_RUNNING_S:
            fail.append(f"seam run was running for {running_s:.2f} s (need {MIN_RUNNING_S})")
        for k in ("faults", "timeouts"):
            if c.get(k) != 0:
                fail.append(f"seam run counted {c.get(k)} {k}")
        if lim.get("violations") != 0:
            fail.append(f"seam run counted {lim.get('violations')} limit violations on its commands")
        if not st.get("at_rest"):
            fail.append("the robot did not come to rest after the stop")
        final = st.get("final_state")
        if not isinstance(final, str) or not final:
            fail.append("seam run reported no final state")
        elif final.startswith("fault"):
            fail.append(f"seam run ended in a fault: {final}")
    if drives is None:
        fail.append("no summary from seam drives")
    else:
        faulted = [
            f"{b.get('iface')} node {d.get('node')}: 0x{d['fault_code']:04X}"
            for b in drives.get("buses", [])
            for d in b.get("drives", [])
            if d.get("fault_code") is not None
        ]
        n = sum(len(b.get("drives", [])) for b in drives.get("buses", []))
        figs.append(
            f"seam drives: {n} drives on {len(drives.get('buses', []))} buses, {drives.get('periods')} periods, "
            f"overruns {drives.get('overruns')}; "
            + ", ".join(f"{b.get('iface')} rx {b.get('received')} tx {b.get('sent')} rx-overruns {b.get('overruns')} "
                        f"errors {b.get('errors')}" for b in drives.get("buses", [])))
        if n == 0:
            fail.append("seam drives hosted no drive")
        if faulted:
            fail.append("drives latched faults: " + "; ".join(faulted))
    if policy is None:
        fail.append("no summary from the policy client")
    else:
        figs.append(
            f"policy client: connected {policy.get('connected')} in {policy.get('connect_s')} s "
            f"({policy.get('connect_attempts')} attempts), requests {policy.get('requests')}, chunks sent "
            f"{policy.get('chunks_sent')}, policy time median {policy.get('policy_time_us_median')} max "
            f"{policy.get('policy_time_us_max')} us, rejects {policy.get('rejects')}")
        if not policy.get("connected"):
            fail.append("the policy client did not connect")
        if (policy.get("chunks_sent") or 0) < MIN_EXECUTED:
            fail.append(f"the policy client sent {policy.get('chunks_sent')} chunks (need {MIN_EXECUTED})")
    fail += limits_failures(limits)
    return fail, figs


ESTOP_CASES = ("press", "silent")


def check_estop(runs):
    """The CAN e-stop runs, by case: returns (failures, figures)."""
    fail, figs = [], []
    for case in ESTOP_CASES:
        r = runs.get(case)
        if r is None:
            fail.append(f"no summary from the e-stop run ({case})")
            continue
        c, st, lim = r.get("controller", {}), r.get("stop", {}), r.get("limits", {})
        es = r.get("estop", {})
        figs.append(f"e-stop ({case}): input {es.get('input')}, {es.get('frames')} safety frames "
                    f"({es.get('pressed_frames')} pressed), estops {c.get('estops')}, final state "
                    f"{st.get('final_state')}, at rest {st.get('at_rest')}, violations {lim.get('violations')}")
        first = es.get("first_asserted_s")
        if not isinstance(first, (int, float)) or first < 2.5:
            fail.append(f"the e-stop run ({case}) read the input asserted at {first} s (need ≥ 2.5 s: released first)")
        pressed = es.get("pressed_frames") or 0
        if (case == "press") != (pressed > 0):
            fail.append(f"the e-stop run ({case}) took {pressed} pressed frames")
        if c.get("estops") != 1:
            fail.append(f"the e-stop run ({case}) counted {c.get('estops')} e-stops (need 1)")
        if st.get("final_state") != "fault (e-stop)":
            fail.append(f"the e-stop run ({case}) ended in {st.get('final_state')!r}")
        if not st.get("at_rest"):
            fail.append(f"the e-stop run ({case}) did not come to rest")
        if lim.get("violations") != 0:
            fail.append(f"the e-stop run ({case}) counted {lim.get('violations')} limit violations")
    return fail, figs


def main(out):
    run, e1 = load_json(os.path.join(out, "run.json"))
    drives, e2 = load_json(os.path.join(out, "drives.json"))
    policy, e3 = load_json(os.path.join(out, "policy.json"))
    limits, e4 = load_json(os.path.join(out, "limits.json"))
    for e in (e1, e2, e3, e4):
        if e:
            print(f"[motion] cannot read {e}")
    fail, figs = check(run, drives, policy, limits)
    estops = {}
    for case in ESTOP_CASES:
        r, e = load_json(os.path.join(out, f"estop-{case}.json"))
        if e:
            print(f"[motion] cannot read {e}")
        if r is not None:
            estops[case] = r
    f2, g2 = check_estop(estops)
    fail += f2
    figs += g2
    return report("motion", "MOTION", fail, figs)


def self_test():
    run = {
        "servo_hz": 250, "seconds": 8.4,
        "controller": {"ticks": 2100, "running_ticks": 1500, "chunks_executed": 15, "faults": 0, "timeouts": 0},
        "limits": {"violations": 0, "samples": 40000},
        "timing": {}, "stop": {"at_rest": True, "final_state": "holding (Requested)"},
    }
    drives = {"buses": [{"iface": "vcan0", "drives": [{"node": 1, "fault_code": None}]}]}
    policy = {"connected": True, "chunks_sent": 15}
    limits = {"failures": []}
    fail, _ = check(run, drives, policy, limits)
    assert not fail, fail
    bad = [
        ({**run, "controller": {**run["controller"], "faults": 1}}, drives, policy, limits),
        ({**run, "controller": {**run["controller"], "chunks_executed": 1}}, drives, policy, limits),
        ({**run, "controller": {**run["controller"], "running_ticks": 100}}, drives, policy, limits),
        ({**run, "limits": {"violations": 2}}, drives, policy, limits),
        ({**run, "stop": {**run["stop"], "at_rest": False}}, drives, policy, limits),
        ({**run, "stop": {**run["stop"], "final_state": "fault (e-stop)"}}, drives, policy, limits),
        ({**run, "stop": {**run["stop"], "final_state": "fault (dof 3: heartbeat lost)"}}, drives, policy, limits),
        ({**run, "stop": {"at_rest": True}}, drives, policy, limits),
        (run, {"buses": [{"iface": "vcan0", "drives": [{"node": 1, "fault_code": 0x8611}]}]}, policy, limits),
        (run, {"buses": []}, policy, limits),
        (run, drives, {"connected": False, "chunks_sent": 0}, limits),
        (run, drives, policy, {"failures": ["x"]}),
        (None, drives, policy, limits),
    ]
    for i, args in enumerate(bad):
        fail, _ = check(*args)
        assert fail, f"case {i} passed"
    good = {"controller": {"estops": 1}, "stop": {"final_state": "fault (e-stop)", "at_rest": True},
            "limits": {"violations": 0}, "estop": {"frames": 30, "pressed_frames": 0, "first_asserted_s": 4.2}}
    pressed = {**good, "estop": {**good["estop"], "pressed_frames": 5}}
    fail, _ = check_estop({"press": pressed, "silent": good})
    assert not fail, fail
    for broken in ({"press": pressed}, {"press": pressed, "silent": {**good, "controller": {"estops": 0}}},
                   {"press": {**pressed, "stop": {"final_state": "holding (Requested)", "at_rest": True}},
                    "silent": good},
                   {"press": good, "silent": good},
                   {"press": pressed, "silent": {**good, "estop": {**good["estop"], "first_asserted_s": 0.1}}}):
        fail, _ = check_estop(broken)
        assert fail, broken
    print("[motion] self-test passed")
    return 0


if __name__ == "__main__":
    run_cli(__doc__, main, self_test)
