"""seam's commissioning sequence for one drive, as /tmp/commission-spec.md (docs/design.md,
"Commissioning") describes it: the SDO transfers the master makes, in order. Standard
library only (the host-side checker imports it without python-canopen).

Each step is (op, index, subindex, value): op "r" or "w"; value None for a read, an int
for a write whose value is known, or None when the master derives it from its settings
(see `commission_sequence`).
"""

PDO_INVALID = 1 << 31
PDO_NO_RTR = 1 << 30

CONTROLWORD = (0x6040, 0, 16)
TARGET_POSITION = (0x607A, 0, 32)
STATUSWORD = (0x6041, 0, 16)
POSITION_ACTUAL = (0x6064, 0, 32)
VELOCITY_ACTUAL = (0x606C, 0, 32)
DEFAULT_LAYOUT = {
    "rpdo1": [CONTROLWORD, TARGET_POSITION],
    "tpdo1": [STATUSWORD, POSITION_ACTUAL],
    "tpdo2": [VELOCITY_ACTUAL],
}


def map_value(e):
    index, sub, bits = e
    return index << 16 | sub << 8 | bits


def pdo_steps(com, mapidx, cob_id, entries, tpdo):
    base = cob_id | (PDO_NO_RTR if tpdo else 0)
    steps = [("w", com, 1, base | PDO_INVALID), ("w", mapidx, 0, 0)]
    steps += [("w", mapidx, i + 1, map_value(e)) for i, e in enumerate(entries)]
    steps += [("w", mapidx, 0, len(entries)), ("w", com, 2, 1), ("w", com, 1, base)]
    return steps


def commission_sequence(node, master=127, heartbeat_ms=100, consumer_ms=350, period=(4, -3),
                        layout=None):
    """The transfers for `node`. heartbeat_ms (0x1017), consumer_ms (0x1016's time) and
    period (0x60C2: units, exponent) may be None: then the step's value is None (the
    checker of a real run accepts what the master chose, and checks it separately)."""
    layout = layout or DEFAULT_LAYOUT
    seq = [("r", 0x1000, 0, None), ("r", 0x6502, 0, None)]
    seq += pdo_steps(0x1400, 0x1600, 0x200 + node, layout["rpdo1"], False)
    seq += pdo_steps(0x1800, 0x1A00, 0x180 + node, layout["tpdo1"], True)
    seq += pdo_steps(0x1801, 0x1A01, 0x280 + node, layout["tpdo2"], True)
    seq += [
        ("w", 0x1017, 0, heartbeat_ms),
        ("w", 0x1016, 1, None if consumer_ms is None else master << 16 | consumer_ms),
        ("w", 0x6060, 0, 8),
        ("w", 0x60C2, 1, None if period is None else period[0]),
        ("w", 0x60C2, 2, None if period is None else period[1] & 0xFF),
        ("r", 0x6061, 0, None),
    ]
    return seq


def step_text(step):
    """The drive summary's form of a step: 'r 1000:00', 'w 1400:01=80000203' ('=*' if any)."""
    op, index, sub, value = step
    s = f"{op} {index:04X}:{sub:02X}"
    if op == "w":
        s += "=*" if value is None else f"={value:X}"
    return s


def step_matches(step, req):
    """Whether the drive's recorded request `req` ('w 1400:01=80000203') is `step`."""
    want = step_text(step)
    if want.endswith("=*"):
        return req.split("=", 1)[0] == want[:-2] and "=" in req
    return req == want
