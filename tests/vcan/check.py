#!/usr/bin/env python3
"""Host-side check of a vcan test VM's console output.

Usage: check.py CONSOLE_LOG OUT_DIR
       check.py --self-test

Extracts the candump log and the frames each sender recorded (sent-*.log, candump -L format)
from the console, writes them to OUT_DIR/candump.log and OUT_DIR/sent.log, and checks that
on every interface the frames candump saw are exactly an interleaving of what the senders
sent: the same frames, each sender's in the order it sent them, nothing missing, nothing
extra. CAN FD frames (`ID##FDATA`) count as the same when their data and their flags F less
CANFD_FDF (bit-rate switch, error state indicator) are. Prints a summary (frames per interface and COB-ID, first lines) and exits 0 only if
the VM's result line is PASS and the check holds.

Also the module the host-side summary checkers (motion_check.py, mit_check.py,
canopen_check.py) share: reading their files, tools/can_limits.py's verdict, the report and
the command line.
"""

import collections
import json
import os
import re
import sys

LINE = re.compile(r"^\((\d+\.\d+)\)\s+(\S+)\s+([0-9A-F]{3}|[0-9A-F]{8})"
                  r"(?:#(R\d?|(?:[0-9A-F]{2}){0,8})|##([0-9A-F])((?:[0-9A-F]{2}){0,64}))$")
# The data lengths a CAN FD frame can have.
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
# The flags of a CAN FD frame that tell two frames apart: bit-rate switch and error state
# indicator. CANFD_FDF (0x4) only marks the frame as FD, which `##` says already: the
# socketcan crate sets it on every FD frame it sends and a kernel may set or keep it, so
# whether candump prints it depends on the sender and the kernel, not on the frame.
FD_FLAGS = 0x3


def parse(lines, what):
    """Parses candump -L lines into (iface, 'ID#DATA') tuples ('ID##FDATA' for a CAN FD
    frame, F its flags less CANFD_FDF)."""
    frames = []
    for n, line in enumerate(lines, 1):
        m = LINE.match(line.strip())
        if not m:
            raise ValueError(f"{what} line {n} is not candump -L format: {line!r}")
        if m.group(5) is not None:
            if len(m.group(6)) // 2 not in FD_LENGTHS:
                raise ValueError(f"{what} line {n}: {len(m.group(6)) // 2} bytes is no CAN FD length: {line!r}")
            frames.append((m.group(2), f"{m.group(3)}##{int(m.group(5), 16) & FD_FLAGS:X}{m.group(6)}"))
        else:
            frames.append((m.group(2), f"{m.group(3)}#{m.group(4)}"))
    return frames


def blocks(console):
    """The candump block, the sent blocks by sender and the result line of a console log."""
    candump, sent, result = None, {}, None
    current, name = None, None
    for raw in console.splitlines():
        line = raw.rstrip()
        if line == "=== VCAN CANDUMP BEGIN ===":
            current, name = [], "candump"
        elif line.startswith("=== VCAN SENT BEGIN ") and line.endswith(" ==="):
            current, name = [], line[len("=== VCAN SENT BEGIN ") : -len(" ===")]
        elif line in ("=== VCAN CANDUMP END ===", "=== VCAN SENT END ===") and current is not None:
            if name == "candump":
                candump = current
            else:
                sent[name] = current
            current, name = None, None
        elif current is not None:
            if line:
                current.append(line)
        elif line.startswith("VCAN RESULT: "):
            result = line[len("VCAN RESULT: ") :].strip()
    return candump, sent, result


def interleaves(seen, senders):
    """True if `seen` is an interleaving of the sequences in `senders` (all of them, fully).

    Breadth-first over the senders' positions; the frontier stays tiny unless several
    senders send identical frames at the same time.
    """
    names = sorted(senders)
    frontier = {tuple(0 for _ in names)}
    for k, frame in enumerate(seen):
        nxt = set()
        for state in frontier:
            for i, name in enumerate(names):
                seq = senders[name]
                if state[i] < len(seq) and seq[state[i]] == frame:
                    nxt.add(state[:i] + (state[i] + 1,) + state[i + 1 :])
        if not nxt:
            return False, k
        frontier = nxt
    full = tuple(len(senders[n]) for n in names)
    return full in frontier, len(seen)


def main(console_path, out_dir):
    with open(console_path, errors="replace") as f:
        console = f.read()
    candump_lines, sent_lines, result = blocks(console)
    ok = True
    if result is None:
        print("[check] no 'VCAN RESULT:' line on the console")
        return 1
    print(f"[check] VM result: {result}")
    if result != "PASS":
        ok = False
    if candump_lines is None:
        print("[check] no candump block on the console")
        return 1
    try:
        seen = parse(candump_lines, "candump")
        sent = {name: parse(lines, f"sent-{name}") for name, lines in sent_lines.items()}
    except ValueError as e:
        print(f"[check] {e}")
        return 1
    with open(f"{out_dir}/candump.log", "w") as f:
        f.write("".join(line + "\n" for line in candump_lines))
    with open(f"{out_dir}/sent.log", "w") as f:
        for name in sorted(sent_lines):
            f.write(f"# {name}\n")
            f.write("".join(line + "\n" for line in sent_lines[name]))

    ifaces = sorted({i for i, _ in seen} | {i for s in sent.values() for i, _ in s})
    for iface in ifaces:
        on_iface = [fr for i, fr in seen if i == iface]
        senders = {n: [fr for i, fr in s if i == iface] for n, s in sent.items()}
        senders = {n: s for n, s in senders.items() if s}
        total = sum(len(s) for s in senders.values())
        good, upto = interleaves(on_iface, senders)
        verdict = "OK" if good and total == len(on_iface) else "MISMATCH"
        print(
            f"[check] {iface}: candump saw {len(on_iface)} frames, senders sent {total} "
            f"({', '.join(f'{n} {len(s)}' for n, s in sorted(senders.items()))}): {verdict}"
        )
        if verdict != "OK":
            ok = False
            if upto < len(on_iface):
                print(f"[check]   first unexplained frame: #{upto} {on_iface[upto]}")
            else:
                print("[check]   candump is missing frames at the end")
        per_id = collections.Counter(fr.split("#")[0] for fr in on_iface)
        print("[check]   frames per COB-ID: " + ", ".join(f"{k} x{v}" for k, v in sorted(per_id.items())))
    for iface in ifaces:
        lines = [line for line in candump_lines if f") {iface} " in line]
        print(f"[check] {iface}, first frames:")
        for line in lines[:10]:
            print("[check]   " + line)
        if len(lines) > 10:
            print(f"[check]   ... ({len(lines) - 12} more) ...")
            for line in lines[-2:]:
                print("[check]   " + line)
    if not seen:
        print("[check] candump logged nothing")
        ok = False
    print(f"[check] {'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


def self_test():
    """The checker accepts an honest log and rejects a reordered, short or padded one."""
    a = ["(0.000001) vcan0 000#0101", "(0.000002) vcan0 201#0F0000000000", "(0.000003) vcan0 080#"]
    b = ["(0.000004) vcan0 181#370200000000", "(0.000005) vcan0 281#00000000"]
    seen = [a[0], a[1], b[0], a[2], b[1]]
    senders = {"a": [fr for _, fr in parse(a, "a")], "b": [fr for _, fr in parse(b, "b")]}

    def ok(lines):
        return interleaves([fr for _, fr in parse(lines, "t")], senders)

    cases = [
        (seen, (True, 5)),
        ([a[1], a[0], b[0], a[2], b[1]], (False, 0)),  # one sender's order swapped
        (seen[:-1], (False, 4)),  # a frame missing
        (seen + [b[1]], (False, 5)),  # a frame extra
        ([b[0], b[1]] + a, (True, 5)),  # senders interleaved differently: fine
    ]
    for lines, want in cases:
        got = ok(lines)
        assert got == want, (lines, got, want)
    console = "\n".join(
        ["noise", "=== VCAN CANDUMP BEGIN ===", *seen, "=== VCAN CANDUMP END ===",
         "=== VCAN SENT BEGIN x-a ===", *a, "=== VCAN SENT END ===", "VCAN RESULT: PASS"]
    )
    candump, sent, result = blocks(console)
    assert candump == seen and sent == {"x-a": a} and result == "PASS", (candump, sent, result)
    # CAN FD: the flags digit counts (bit-rate switch or not), CANFD_FDF does not.
    fd_sent = ["(0.000006) vcanfd1 001##17FFF7FF33333A7FF", "(0.000007) vcanfd1 002##0" + "0A" * 12,
               "(0.000008) vcanfd1 1ABCDEF0##1" + "5A" * 64, "(0.000009) vcanfd1 201#0F00"]
    fd_seen = [line.replace("##1", "##5").replace("##0", "##4") for line in fd_sent]
    fd_senders = {"fd": [fr for _, fr in parse(fd_sent, "fd")]}
    assert interleaves([fr for _, fr in parse(fd_seen, "t")], fd_senders) == (True, 4)
    assert interleaves([fr for _, fr in parse(fd_sent, "t")], fd_senders) == (True, 4)
    no_brs = [fd_sent[0].replace("##1", "##0")] + fd_sent[1:]
    assert interleaves([fr for _, fr in parse(no_brs, "t")], fd_senders) == (False, 0)
    as_classic = [fd_sent[0].replace("##1", "#")] + fd_sent[1:]
    assert interleaves([fr for _, fr in parse(as_classic, "t")], fd_senders) == (False, 0)
    for bad in ["(0.1) vcan0 201#0", "vcan0 201#00", "(0.1) vcan0 1234#00", "(0.1) vcan0 201#" + "00" * 9,
                "(0.1) vcan0 201##" + "00" * 9, "(0.1) vcan0 201##1" + "00" * 9, "(0.1) vcan0 201##1" + "00" * 65,
                "(0.1) vcan0 201##10"]:
        try:
            parse([bad], "t")
        except ValueError:
            continue
        raise AssertionError(f"accepted {bad!r}")
    print("[check] self-test passed")
    return 0


# --- Shared by the summary checkers ---------------------------------------------------------

def read_file(path, parse=lambda text: text, errors="strict"):
    """(parse(the text of path), None), or (None, "NAME: why") when it cannot be read or
    parse raises ValueError; `errors` as open() takes it."""
    try:
        with open(path, encoding="utf-8", errors=errors) as f:
            return parse(f.read()), None
    except (OSError, ValueError) as e:
        return None, f"{os.path.basename(path)}: {e}"


def load_json(path):
    """The JSON value in path: (value, None) or (None, "NAME: why")."""
    return read_file(path, json.loads)


def read_text(path):
    """The text of path, bytes that are not UTF-8 replaced: (text, None) or (None, "NAME: why")."""
    return read_file(path, errors="replace")


def limits_failures(limits):
    """What fails in tools/can_limits.py's figures (its --json; None when it wrote none)."""
    if limits is None:
        return ["no figures from tools/can_limits.py"]
    if limits.get("failures"):
        return ["tools/can_limits.py: " + "; ".join(limits["failures"])]
    return []


def report(tag, title, fail, figs):
    """Prints the figures, the failures and "VCAN <title> CHECK: PASS" (no failure) or
    "... FAIL"; returns the exit status, 0 on PASS."""
    for f in figs:
        print(f"[{tag}] {f}")
    for f in fail:
        print(f"[{tag}] FAIL: {f}")
    print(f"VCAN {title} CHECK: {'PASS' if not fail else 'FAIL'}")
    return 0 if not fail else 1


def run_cli(usage, main, self_test, nargs=1):
    """A checker's command line: `--self-test`, or `nargs` arguments for main; exits with
    their status, or with the usage."""
    if sys.argv[1:] == ["--self-test"]:
        sys.exit(self_test())
    if len(sys.argv) != nargs + 1:
        sys.exit(usage)
    sys.exit(main(*sys.argv[1:]))


if __name__ == "__main__":
    run_cli(__doc__, main, self_test, nargs=2)
