#!/usr/bin/env python3
"""Host-side self-test of canopen_drive.py (no kernel, no CAN hardware): python-can's
`virtual` interface, the drive in this process, and a scripted master that sends raw
frames (not python-canopen's master side) as /tmp/commission-spec.md says seam's master
does: the SDO sequence of canopen_spec.py for node 3, NMT start, the master heartbeat,
RPDO1 + SYNC per cycle.

Run with the vcan virtualenv (python-canopen and python-can installed):
    tests/vcan/build/venv/bin/python -m unittest -v tests/vcan/test_canopen_drive.py
"""

import itertools
import json
import math
import os
import signal
import struct
import sys
import tempfile
import threading
import time
import unittest

import can

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import canopen_drive as cd  # noqa: E402
import canopen_spec as spec  # noqa: E402

NODE = 3
MASTER = 127
PERIOD_S = 0.004
_channels = itertools.count()


class Master:
    """A scripted CANopen master on a virtual bus: raw frames, a reader thread."""

    def __init__(self, channel, node=NODE):
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.node = node
        self.rx = []
        self.cursor = 0
        self.cond = threading.Condition()
        self.stop = threading.Event()
        self.hb_on = threading.Event()
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()
        self.hb = threading.Thread(target=self._heartbeat, daemon=True)
        self.hb.start()

    def _read(self):
        while not self.stop.is_set():
            m = self.bus.recv(0.05)
            if m is not None:
                with self.cond:
                    self.rx.append(m)
                    self.cond.notify_all()

    def _heartbeat(self):
        while not self.stop.is_set():
            if self.hb_on.is_set():
                self.send(0x700 + MASTER, [0x05])
            self.stop.wait(0.1)

    def close(self):
        self.stop.set()
        self.reader.join()
        self.hb.join()
        self.bus.shutdown()

    def send(self, can_id, data):
        self.bus.send(can.Message(arbitration_id=can_id, data=bytes(data), is_extended_id=False))

    def skip(self):
        """Forget what has been received so far."""
        with self.cond:
            self.cursor = len(self.rx)

    def expect(self, pred, timeout=1.0):
        """The first frame from the cursor on that satisfies pred (moves the cursor past it)."""
        end = time.monotonic() + timeout
        with self.cond:
            while True:
                for i in range(self.cursor, len(self.rx)):
                    if pred(self.rx[i]):
                        self.cursor = i + 1
                        return self.rx[i]
                left = end - time.monotonic()
                if left <= 0:
                    return None
                self.cond.wait(left)

    def since(self, mark):
        with self.cond:
            return list(self.rx[mark:])

    def mark(self):
        with self.cond:
            return len(self.rx)

    def _sdo(self, req):
        self.skip()
        self.send(0x600 + self.node, req)
        return self.expect(lambda m: m.arbitration_id == 0x580 + self.node, 1.0)

    def write(self, index, sub, value, size):
        cmd = {1: 0x2F, 2: 0x2B, 4: 0x23}[size]
        r = self._sdo(bytes([cmd]) + struct.pack("<HB", index, sub) + (value & (1 << 8 * size) - 1).to_bytes(4, "little"))
        if r is None:
            return "no answer"
        if r.data[0] == 0x80:
            return struct.unpack_from("<L", r.data, 4)[0]
        assert r.data[0] == 0x60 and struct.unpack_from("<HB", r.data, 1) == (index, sub), r
        return "ok"

    def read(self, index, sub):
        r = self._sdo(bytes([0x40]) + struct.pack("<HB", index, sub) + bytes(4))
        if r is None:
            return "no answer"
        if r.data[0] == 0x80:
            return ("abort", struct.unpack_from("<L", r.data, 4)[0])
        assert r.data[0] & 0xF3 == 0x43, r
        size = 4 - ((r.data[0] >> 2) & 3)
        return int.from_bytes(r.data[4:4 + size], "little")

    def nmt(self, cmd):
        self.send(0x000, [cmd, self.node])

    def cycle(self, cw, target, tpdo2=True):
        """RPDO1 (controlword, target) then SYNC; returns (statusword, position, velocity, frames)."""
        mark = self.mark()
        self.skip()
        self.send(0x200 + self.node, struct.pack("<Hi", cw, target))
        self.send(0x080, b"")
        t1 = self.expect(lambda m: m.arbitration_id == 0x180 + self.node)
        assert t1 is not None, "no TPDO1 after SYNC"
        assert len(t1.data) == 6, f"TPDO1 has {len(t1.data)} bytes: {t1.data.hex()}"
        sw, pos = struct.unpack("<Hi", t1.data)
        vel = None
        if tpdo2:
            t2 = self.expect(lambda m: m.arbitration_id == 0x280 + self.node)
            assert t2 is not None, "no TPDO2 after SYNC"
            assert len(t2.data) == 4, f"TPDO2 has {len(t2.data)} bytes"
            vel = struct.unpack("<i", t2.data)[0]
        return sw, pos, vel, self.since(mark)


def commission(test, m, node=NODE, period=(4, -3)):
    """Replays the spec's sequence; every transfer acknowledged, the reads as required."""
    for step in spec.commission_sequence(node, MASTER, 100, 350, period):
        op, index, sub, value = step
        if op == "r":
            v = m.read(index, sub)
            test.assertIsInstance(v, int, f"{spec.step_text(step)}: {v}")
            if index == 0x1000:
                test.assertEqual(v & 0xFFFF, 402)
            elif index == 0x6502:
                test.assertTrue(v & 0x80, f"0x6502 = 0x{v:X}")
            elif index == 0x6061:
                test.assertEqual(v, 8)
        else:
            size = {0x1017: 2, 0x6060: 1, 0x60C2: 1}.get(index, 4)
            if index in (0x1600, 0x1A00, 0x1A01) and sub == 0:
                size = 1
            if index in (0x1400, 0x1800, 0x1801) and sub == 2:
                size = 1
            r = m.write(index, sub, value, size)
            test.assertEqual(r, "ok", f"{spec.step_text(step)}: {r if isinstance(r, str) else hex(r)}")


class DriveCase(unittest.TestCase):
    def start(self, **kw):
        self.channel = f"canopen-drive-test-{next(_channels)}"
        self.tmp = tempfile.mkdtemp(prefix="canopen-drive-test-")
        self.fault = os.path.join(self.tmp, "fault")
        self.out = os.path.join(self.tmp, "drive.json")
        kw.setdefault("lag_ms", 0.0)
        self.host = cd.Host(can.Bus(interface="virtual", channel=self.channel), kw.pop("nodes", [NODE]),
                            fault_file=self.fault, out=self.out, channel=self.channel, **kw)
        self.m = Master(self.channel)
        self.host.start()
        self.thread = threading.Thread(target=self.host.run, daemon=True)
        self.thread.start()
        self.addCleanup(self.finish)
        return self.m

    def finish(self):
        if self.thread.is_alive():
            self.stop_drive()
        self.m.close()

    def stop_drive(self):
        self.host.stop_event.set()
        self.thread.join(5)
        self.assertFalse(self.thread.is_alive())
        with open(self.out, encoding="utf-8") as f:
            return json.load(f)

    def walk(self, m, target):
        for cw, want in ((0x06, 0x21), (0x07, 0x23), (0x0F, 0x27)):
            sw, pos, _, _ = m.cycle(cw, target)
            self.assertEqual(sw & 0x6F, want, f"controlword 0x{cw:02X}: statusword 0x{sw:04X}")
        return pos

    def wait_state(self, m, cw, target, mask, want, cycles=40):
        for _ in range(cycles):
            sw, pos, vel, _ = m.cycle(cw, target)
            if sw & mask == want:
                return sw, pos
            time.sleep(0.01)
        self.fail(f"statusword never & 0x{mask:02X} == 0x{want:02X} (last 0x{sw:04X})")


class TestDefaults(DriveCase):
    def test_boot_and_default_mapping(self):
        m = self.start()
        boot = m.expect(lambda f: f.arbitration_id == 0x700 + NODE, 1.0)
        self.assertIsNotNone(boot)
        self.assertEqual(bytes(boot.data), b"\x00", "boot-up first")
        hb = m.expect(lambda f: f.arbitration_id == 0x700 + NODE, 2.0)
        self.assertEqual(bytes(hb.data), b"\x7f", "pre-operational heartbeat")
        # Pre-operational: no PDO on SYNC.
        m.skip()
        m.send(0x080, b"")
        self.assertIsNone(m.expect(lambda f: f.arbitration_id & 0x780 in (0x180, 0x280), 0.2))
        # Operational without commissioning: the drive's own layout (statusword + mode display).
        m.nmt(0x01)
        time.sleep(0.05)
        m.skip()
        m.send(0x080, b"")
        t1 = m.expect(lambda f: f.arbitration_id == 0x180 + NODE)
        self.assertIsNotNone(t1)
        self.assertEqual(bytes(t1.data), struct.pack("<Hb", 0x0240, 1), "default TPDO1: switch-on disabled, mode 1")
        self.assertIsNone(m.expect(lambda f: f.arbitration_id == 0x280 + NODE, 0.2), "TPDO2 is not valid by default")
        # Default RPDO1 (controlword + mode, transmission type 255: applied at once).
        m.send(0x200 + NODE, struct.pack("<Hb", 0x06, 8))
        time.sleep(0.05)
        m.skip()
        m.send(0x080, b"")
        t1 = m.expect(lambda f: f.arbitration_id == 0x180 + NODE)
        self.assertEqual(struct.unpack("<Hb", t1.data)[0] & 0x6F, 0x21)
        self.assertEqual(struct.unpack("<Hb", t1.data)[1], 8)
        self.assertEqual(m.read(0x1017, 0), 1000)
        self.assertEqual(m.read(0x1000, 0), 0x00020192)

    def test_refused_writes(self):
        m = self.start()
        # Mapping of a valid PDO.
        self.assertEqual(m.write(0x1A00, 1, 0x60640020, 4), cd.AB_UNSUPPORTED)
        self.assertEqual(m.write(0x1A00, 0, 0, 1), cd.AB_UNSUPPORTED)
        self.assertEqual(m.write(0x1600, 1, 0x607A0020, 4), cd.AB_UNSUPPORTED)
        # Invalid PDO, count not zero.
        self.assertEqual(m.write(0x1800, 1, 0xC0000183, 4), "ok")
        self.assertEqual(m.write(0x1A00, 1, 0x60640020, 4), cd.AB_UNSUPPORTED)
        self.assertEqual(m.write(0x1A00, 0, 0, 1), "ok")
        # Objects that cannot be mapped, or with the wrong length.
        self.assertEqual(m.write(0x1A00, 1, 0x12340020, 4), cd.AB_CANNOT_MAP)
        self.assertEqual(m.write(0x1A00, 1, 0x60640010, 4), cd.AB_CANNOT_MAP)
        self.assertEqual(m.write(0x1A00, 1, 0x10170010, 4), cd.AB_CANNOT_MAP)
        self.assertEqual(m.write(0x1600, 0, 0, 1), cd.AB_UNSUPPORTED, "RPDO1 still valid")
        self.assertEqual(m.write(0x1400, 1, 0x80000203, 4), "ok")
        self.assertEqual(m.write(0x1600, 0, 0, 1), "ok")
        self.assertEqual(m.write(0x1600, 1, 0x60410010, 4), cd.AB_CANNOT_MAP, "statusword is read-only")
        # Too long: 32 + 32 + 16 bits, and more than 8 entries.
        for i, e in enumerate((0x60640020, 0x606C0020, 0x60410010)):
            self.assertEqual(m.write(0x1A00, i + 1, e, 4), "ok")
        self.assertEqual(m.write(0x1A00, 0, 3, 1), cd.AB_PDO_LENGTH)
        self.assertEqual(m.write(0x1A00, 0, 9, 1), cd.AB_PDO_LENGTH)
        self.assertEqual(m.write(0x1A00, 0, 2, 1), "ok")
        # A valid PDO's COB-ID moved to another id; a reserved transmission type; 29-bit id.
        self.assertEqual(m.write(0x1800, 1, 0x40000183, 4), "ok")
        self.assertEqual(m.write(0x1800, 1, 0x40000190, 4), cd.AB_INVALID_VALUE)
        self.assertEqual(m.write(0x1800, 2, 245, 1), cd.AB_INVALID_VALUE)
        self.assertEqual(m.write(0x1801, 1, 0xA0000283, 4), cd.AB_INVALID_VALUE)
        # Sizes the type does not have (the library's check), read-only objects.
        self.assertEqual(m.write(0x1017, 0, 100, 4), 0x06070010)
        self.assertEqual(m.write(0x6060, 0, 8, 2), 0x06070010)
        self.assertEqual(m.write(0x6041, 0, 0, 2), 0x06010002)
        self.assertEqual(m.write(0x1000, 0, 0, 4), 0x06010002)
        self.assertEqual(m.read(0x1234, 0), ("abort", 0x06020000))
        # Modes the drive does not have.
        self.assertEqual(m.write(0x6060, 0, 10, 1), cd.AB_INVALID_VALUE)
        self.assertEqual(m.write(0x6060, 0, 8, 1), "ok")
        # One heartbeat producer twice in 0x1016.
        self.assertEqual(m.write(0x1016, 1, MASTER << 16 | 350, 4), "ok")
        self.assertEqual(m.write(0x1016, 2, MASTER << 16 | 500, 4), cd.AB_INCOMPATIBLE)
        s = self.stop_drive()["drives"][0]
        self.assertEqual(s["mapping"]["tpdo1"]["entries"], ["6064:00/32", "606C:00/32"])
        self.assertEqual(len(s["sdo_aborts"]), 21)
        self.assertEqual(s["sdo_aborts"][0]["req"], "w 1A00:01=60640020")
        self.assertTrue(s["sdo_aborts"][0]["result"].startswith("abort 0x06010000"))


class TestNoCsp(DriveCase):
    def test_no_csp(self):
        m = self.start(csp=False)
        v = m.read(0x6502, 0)
        self.assertIsInstance(v, int)
        self.assertFalse(v & 0x80, f"0x6502 = 0x{v:X} has CSP")
        self.assertEqual(m.read(0x1000, 0) & 0xFFFF, 402)
        self.assertEqual(m.write(0x6060, 0, 8, 1), cd.AB_INVALID_VALUE)
        self.assertEqual(m.read(0x6061, 0), 1)
        s = self.stop_drive()["drives"][0]
        self.assertFalse(s["csp_supported"])
        self.assertEqual(s["supported_modes"], "0x00000025")


class TestCommissionedRun(DriveCase):
    def test_commission_walk_csp_fault_reset(self):
        m = self.start(lag_ms=0.0)
        m.hb_on.set()
        t0 = time.monotonic()
        commission(self, m)
        commission_s = time.monotonic() - t0
        m.skip()
        m.nmt(0x01)
        hb = m.expect(lambda f: f.arbitration_id == 0x700 + NODE and bytes(f.data) == b"\x05", 0.5)
        self.assertIsNotNone(hb, "no operational heartbeat within 0.5 s (0x1017 = 100 ms)")
        # Seam's layout now: TPDO1 statusword + position (6 bytes), TPDO2 velocity; nothing else.
        sw, pos, vel, frames = m.cycle(0x00, 0)
        self.assertEqual(sw & 0x4F, 0x40, f"switch-on disabled, statusword 0x{sw:04X}")
        ids = {f.arbitration_id for f in frames}
        self.assertLessEqual(ids, {0x180 + NODE, 0x280 + NODE, 0x700 + NODE}, [hex(i) for i in ids])
        start = self.walk(m, 0)
        self.assertEqual(start, 0)
        # CSP: the position follows the target; velocity = change / 4 ms.
        prev = start
        for k in range(1, 101):
            target = int(20000 * (1 - math.cos(k / 100 * 3.14159)) / 2)
            sw, pos, vel, _ = m.cycle(0x0F, target)
            self.assertEqual(sw & 0x6F, 0x27)
            self.assertTrue(sw & 0x1000, "CSP: drive follows the command value")
            self.assertEqual(pos, target)
            self.assertEqual(vel, round((pos - prev) / PERIOD_S))
            prev = pos
        # Fault on command: EMCY 0x2310, then fault; position holds.
        mark = m.mark()
        open(self.fault, "w").close()
        emcy = m.expect(lambda f: f.arbitration_id == 0x80 + NODE, 1.0)
        self.assertIsNotNone(emcy, "no EMCY")
        self.assertEqual(bytes(emcy.data[:3]), bytes([0x10, 0x23, 0x03]), emcy.data.hex())
        sw, held = self.wait_state(m, 0x0F, pos + 5000, 0x4F, 0x08)
        self.assertEqual(held, pos, "position moved in fault")
        self.assertEqual(m.read(0x603F, 0), 0x2310)
        self.assertEqual(m.read(0x1001, 0), 0x03)
        # Reset while the cause is there: refused.
        m.cycle(0x00, held)
        sw, _, _, _ = m.cycle(0x80, held)
        self.assertEqual(sw & 0x4F, 0x08, "reset while the fault file exists")
        # Cause cleared, rising edge of bit 7: switch-on disabled, EMCY error reset.
        os.unlink(self.fault)
        time.sleep(0.1)
        m.cycle(0x00, held)
        sw, _, _, _ = m.cycle(0x80, held)
        self.assertEqual(sw & 0x4F, 0x40, f"after fault reset: statusword 0x{sw:04X}")
        reset = [f for f in m.since(mark) if f.arbitration_id == 0x80 + NODE]
        self.assertEqual([bytes(f.data[:2]) for f in reset], [b"\x10\x23", b"\x00\x00"])
        self.assertEqual(m.read(0x603F, 0), 0)
        self.assertEqual(self.walk(m, held), held)
        for k in range(1, 51):
            sw, pos, _, _ = m.cycle(0x0F, held - 100 * k)
            self.assertEqual(sw & 0x6F, 0x27)
            self.assertEqual(pos, held - 100 * k)
        # Quick stop: to quick stop active, holding, then switch-on disabled.
        sw, qpos, _, _ = m.cycle(0x02, pos + 1000)
        self.assertEqual(sw & 0x6F, 0x07, f"quick stop active, statusword 0x{sw:04X}")
        self.assertEqual(qpos, pos)
        sw, _, _, _ = m.cycle(0x02, pos + 1000)
        self.assertEqual(sw & 0x4F, 0x40)
        # Disable operation and disable voltage.
        self.walk(m, pos)
        sw, _, _, _ = m.cycle(0x07, pos)
        self.assertEqual(sw & 0x6F, 0x23)
        sw, _, _, _ = m.cycle(0x00, pos)
        self.assertEqual(sw & 0x4F, 0x40)
        # The master's heartbeat stops in operation enabled: EMCY 0x8130 and fault.
        self.walk(m, pos)
        mark = m.mark()
        m.hb_on.clear()
        hb_stop = time.monotonic()
        emcy = m.expect(lambda f: f.arbitration_id == 0x80 + NODE, 1.5)
        self.assertIsNotNone(emcy, "no EMCY after the master's heartbeat stopped")
        self.assertEqual(bytes(emcy.data[:2]), b"\x30\x81")
        lost = time.monotonic()
        self.wait_state(m, 0x0F, pos, 0x4F, 0x08)
        m.hb_on.set()
        time.sleep(0.25)
        m.cycle(0x00, pos)
        sw, _, _, _ = m.cycle(0x80, pos)
        self.assertEqual(sw & 0x4F, 0x40, "reset after the heartbeat came back")
        s = self.stop_drive()
        self.assertEqual(s["internal_errors"], 0)
        d = s["drives"][0]
        want = [spec.step_text(st)[2:] for st in spec.commission_sequence(NODE, MASTER, 100, 350, (4, -3))
                if st[0] == "w"]
        self.assertEqual(d["sdo_writes"][:len(want)], want)
        self.assertEqual(d["mapping"]["rpdo1"], {"cob_id": "0x203", "valid": True, "trans_type": 1,
                                                 "entries": ["6040:00/16", "607A:00/32"]})
        self.assertEqual(d["mapping"]["tpdo1"]["entries"], ["6041:00/16", "6064:00/32"])
        self.assertEqual(d["mapping"]["tpdo2"], {"cob_id": "0x283", "valid": True, "trans_type": 1,
                                                 "entries": ["606C:00/32"]})
        self.assertEqual(d["heartbeat"]["consumers"], [{"node": MASTER, "ms": 350}])
        self.assertEqual(d["heartbeat"]["producer_ms"], 100)
        self.assertEqual(d["heartbeat"]["timeouts"], 1)
        self.assertGreaterEqual(d["enabled_cycles"], 150)
        self.assertEqual(d["followed_cycles"], d["enabled_cycles"])
        self.assertEqual([e["code"] for e in d["emcy"]], ["0x2310", "0x0000", "0x8130", "0x0000"])
        self.assertEqual(d["fault_resets"], 2)
        self.assertEqual(d["fault_resets_refused"], 1)
        self.assertEqual(d["rpdo_overwritten"], 0)
        self.assertEqual(d["rpdo_length_errors"], 0)
        self.assertEqual(d["tpdo_sent"]["tpdo1"], d["syncs"])
        self.assertTrue(all(e["error_counts"] == 0 for e in d["enables"]), d["enables"])
        self.assertGreater(d["after_last_reset"]["t"], 0)
        print(f"\n  commissioning by the scripted master: {commission_s * 1e3:.0f} ms for "
              f"{len(want) + 3} transfers; master heartbeat loss seen after {(lost - hb_stop) * 1e3:.0f} ms; "
              f"{d['enabled_cycles']} cycles enabled, {d['followed_cycles']} followed", file=sys.stderr)

    def test_lag_and_rpdo_rules(self):
        m = self.start(lag_ms=5.0, start_positions=[1234])
        commission(self, m)
        m.nmt(0x01)
        time.sleep(0.05)
        self.assertEqual(self.walk(m, 1234), 1234, "the start position is reported")
        sw, pos, _, _ = m.cycle(0x0F, 1234 + 10000)
        self.assertEqual(pos, 1234 + round(10000 * (1 - math.exp(-4 / 5))))
        # A short RPDO1: EMCY 0x8210, not applied.
        m.skip()
        m.send(0x200 + NODE, struct.pack("<H", 0x06))
        e = m.expect(lambda f: f.arbitration_id == 0x80 + NODE, 1.0)
        self.assertEqual(bytes(e.data[:2]), b"\x10\x82")
        # Two RPDO1 in one cycle: the last one counts (and is counted).
        m.send(0x200 + NODE, struct.pack("<Hi", 0x0F, 0))
        sw, _, _, _ = m.cycle(0x0F, pos)
        self.assertEqual(sw & 0x6F, 0x27)
        # NMT pre-operational in operation enabled: PDOs stop, the drive switches off.
        m.send(0x000, [0x80, NODE])
        time.sleep(0.05)
        m.skip()
        m.send(0x080, b"")
        self.assertIsNone(m.expect(lambda f: f.arbitration_id == 0x180 + NODE, 0.2))
        m.nmt(0x01)
        time.sleep(0.05)
        sw, _, _, _ = m.cycle(0x00, pos)
        self.assertEqual(sw & 0x4F, 0x40)
        # NMT reset node: boot-up, defaults back (TPDO1 = statusword + mode display).
        m.skip()
        m.send(0x000, [0x81, NODE])
        boot = m.expect(lambda f: f.arbitration_id == 0x700 + NODE, 1.0)
        self.assertEqual(bytes(boot.data), b"\x00")
        self.assertEqual(m.read(0x1A00, 1), 0x60410010)
        self.assertEqual(m.read(0x1A00, 2), 0x60610008)
        d = self.stop_drive()["drives"][0]
        self.assertEqual(d["rpdo_overwritten"], 1)
        self.assertEqual(d["rpdo_length_errors"], 1)
        self.assertEqual(d["nmt_left_enabled"], 1)
        self.assertEqual([n["cmd"] for n in d["nmt"]], ["0x01", "0x80", "0x01", "0x81"])


class TestTwoNodesCli(unittest.TestCase):
    """The command line: two nodes in one process, --status and --out, --duration."""

    def test_cli(self):
        channel = f"canopen-drive-test-{next(_channels)}"
        tmp = tempfile.mkdtemp(prefix="canopen-drive-test-")
        out, status = os.path.join(tmp, "d.json"), os.path.join(tmp, "status")
        # The virtual bus exists per process: the drive runs here, the master in a thread.
        m = Master(channel, node=2)
        results = {}

        def master():
            time.sleep(0.3)
            results["r1"] = Master.read(m, 0x1000, 0)
            m.node = 1
            results["r2"] = m.read(0x6502, 0)

        th = threading.Thread(target=master)
        th.start()
        handlers = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
        self.addCleanup(lambda: [signal.signal(s, h) for s, h in handlers.items()])
        rc = cd.main(["--interface", "virtual", "--channel", channel, "--node", "1,2", "--no-csp",
                      "--out", out, "--status", status, "--duration", "1.0", "--fault-node", "2"])
        th.join()
        m.close()
        self.assertEqual(rc, 0)
        self.assertEqual(results["r1"], 0x00020192)
        self.assertFalse(results["r2"] & 0x80)
        with open(out, encoding="utf-8") as f:
            s = json.load(f)
        self.assertEqual([d["node"] for d in s["drives"]], [1, 2])
        self.assertEqual([d["fault_node"] for d in s["drives"]], [False, True])
        self.assertEqual(s["drives"][1]["sdo"][0]["req"], "r 1000:00")
        with open(status, encoding="ascii") as f:
            lines = f.read().splitlines()
        self.assertEqual(len(lines), 2)
        self.assertTrue(lines[0].startswith("node=1 nmt=PRE-OPERATIONAL state=switch_on_disabled"), lines[0])


if __name__ == "__main__":
    unittest.main(verbosity=2)
