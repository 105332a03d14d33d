#!/usr/bin/env python3
"""An independent CiA 402 drive for seam's vcan runs, built on python-canopen.

Usage: canopen_drive.py --channel IFACE --node N [--node N ...] [--interface socketcan|virtual]
                        [--no-csp | --no-modes-object] [--fault-file PATH] [--fault-node N ...] [--lag-ms MS]
                        [--start-position COUNTS[,COUNTS...]] [--status FILE] [--out JSON]
                        [--duration S] [--realtime PRIO]

--node takes a comma list too (several nodes in one process, one bus). --realtime runs the
process under SCHED_FIFO (the VM run: a drive is hardware of its own). SIGUSR2 prints every
thread's stack to stderr; an exit that takes over 10 s does so and exits with status 3.

Everything CANopen is the library's: each node is a `canopen.LocalNode` on one
`canopen.Network` (python-can's socketcan interface, or `virtual` for the host self-test),
with an object dictionary built in code below; the library's SDO server answers every SDO
request, its NMT slave takes the NMT commands and produces the heartbeat (through
python-can's periodic tasks: on SocketCAN those are the kernel's broadcast manager, so the
VM needs the `can-bcm` module), its EMCY producer sends the emergencies. This file adds
only what a drive application adds on top:

- checks on the objects' writes (`LocalNode.add_write_callback`: a callback that raises
  `SdoAbortedError` makes the library's server answer with that abort code), as CiA 301
  asks of PDO parameters (and as CANopenNode answers):
    * a mapping entry (0x16xx/0x1Axx sub 1..8) or its count written while the PDO is valid
      (bit 31 of its COB-ID clear): 0x06010000 (unsupported access);
    * a mapping entry written while the mapping count is not 0: 0x06010000;
    * an entry naming an object that does not exist, is not mappable, is of the wrong
      direction (an RPDO maps writable objects, a TPDO readable ones) or has a length
      other than the object's: 0x06040041 (object cannot be mapped);
    * a count above 8, or entries adding up to more than 64 bits: 0x06040042;
    * a valid PDO's COB-ID changed to another CAN id, an extended (29-bit) id, or a
      reserved transmission type (241..251): 0x06090030 (invalid value);
    * a mode of operation (0x6060) the drive does not support (0x6502): 0x06090030;
    * 0x1016 entries that name one producer twice: 0x06040043;
  sizes that do not match the object's type are refused by the library (0x06070010);
- live values of the application objects (`add_read_callback`): statusword, error
  register, error code, positions, velocity, mode display;
- the CiA 402 power state machine, driven by the controlword (from an RPDO, or an SDO
  write of 0x6040): shutdown (0x06), switch on (0x07), enable operation (0x0F, also
  straight from ready to switch on), disable operation (0x07 from operation enabled),
  disable voltage (bit 1 clear), quick stop (bits 1..2 = 01: from operation enabled to
  quick stop active, which holds the position and, quick stop option code 2, falls to
  switch-on disabled at the next cycle), fault reset (rising edge of bit 7 in fault: to
  switch-on disabled if the cause is gone, refused while it is not). A controlword with
  bit 7 set outside fault commands nothing;
- cyclic synchronous position (mode 8): in operation enabled, at each SYNC the position
  actual value follows the target position received since the last SYNC through a
  first-order lag of time constant --lag-ms (0: at once), with the interpolation period
  of 0x60C2; velocity actual is the position's change over that period (counts/s). In any
  other state the position holds and the target is ignored;
- PDOs: the mapping in force is read from the drive's own object dictionary (what the
  SDO server stored) whenever a PDO parameter changes; RPDOs with transmission type
  0..240 are applied at the next SYNC, 254/255 at once; TPDOs with type 1..240 are sent
  after every n-th SYNC, 0/254/255 after a SYNC whose values changed what they would
  carry. PDOs are exchanged only in NMT operational. An RPDO shorter than its mapping
  sends EMCY 0x8210 (and one longer 0x8220), once per PDO;
- the heartbeat consumer (0x1016): once a producer's first heartbeat has come, a gap
  longer than its time sends EMCY 0x8130 and, in operation enabled, the abort connection
  reaction (0x6007, 1 = fault); leaving NMT operational in operation enabled switches
  the drive off (switch-on disabled);
- a fault on command: while --fault-file exists, the drives of --fault-node (default all)
  send EMCY 0x2310 (continuous over-current, error register 0x03) once, set 0x603F and
  go through fault reaction active to fault; the fault stays latched until a fault reset
  after the file is gone; the reset sends the EMCY "error reset" (code 0x0000).

Defaults that differ from seam's layout, so that a run proves the master wrote its own:
RPDO1 (0x200+N, valid, type 255) = controlword + modes of operation (0x6060); TPDO1
(0x180+N, valid, type 1) = statusword + modes of operation display (0x6061); TPDO2
(0x280+N, not valid) = position actual; other PDOs not valid and empty; producer
heartbeat 1000 ms; mode 1 (profile position); interpolation period 1 ms. Device type
0x00020192 (CiA 402, servo); supported modes 0x000000A5 (PP, PV, homing, CSP), 0x00000025
with --no-csp; no 0x6502 object at all with --no-modes-object.

--status FILE is rewritten (atomically) every 0.2 s with one line per node of key=value
pairs, for the VM's shell script to wait on. --out JSON is written at exit (SIGTERM,
SIGINT, --duration): per node every SDO transfer in order with its answer, the writes
per object, the mapping in force and each mapping as it became valid, NMT commands,
heartbeat figures, PDOs received and sent, cycles enabled and cycles the position
followed the target, EMCYs, faults and fault resets, and timings.
"""

import argparse
import faulthandler
import json
import math
import os
import signal
import struct
import sys
import threading
import time
import traceback

import can
import canopen
from canopen import objectdictionary as od
from canopen.sdo import SdoAbortedError

# --- Object dictionary -------------------------------------------------------------------

DEVICE_TYPE = 0x00020192  # CiA 402 (0x0192), servo drive (0x0002)
MODES_SUPPORTED = 0x000000A5  # bit 0 PP, 2 PV, 5 homing, 7 CSP
CSP = 8
CSP_BIT = 1 << 7
MODE_BITS = {1: 0, 2: 1, 3: 2, 4: 3, 6: 5, 7: 6, 8: 7, 9: 8, 10: 9}
N_PDO = 4
PDO_INVALID = 1 << 31
PDO_NO_RTR = 1 << 30
PDO_EXTENDED = 1 << 29

# SDO abort codes (CiA 301).
AB_UNSUPPORTED = 0x06010000
AB_CANNOT_MAP = 0x06040041
AB_PDO_LENGTH = 0x06040042
AB_INCOMPATIBLE = 0x06040043
AB_INVALID_VALUE = 0x06090030
AB_STATE = 0x08000022


def _var(name, index, sub, dtype, access, default=None, mappable=False):
    v = od.ODVariable(name, index, sub)
    v.data_type = dtype
    v.access_type = access
    v.default = default
    v.pdo_mappable = mappable
    return v


def build_od(node_id, csp=True):
    """The drive's object dictionary (CiA 301 communication area, CiA 402 objects)."""
    d = od.ObjectDictionary()
    d.node_id = node_id
    U8, U16, U32 = od.UNSIGNED8, od.UNSIGNED16, od.UNSIGNED32
    I8, I16, I32 = od.INTEGER8, od.INTEGER16, od.INTEGER32

    def add(*args, **kw):
        d.add_object(_var(*args, **kw))

    def record(name, index, members, cls=od.ODRecord):
        r = cls(name, index)
        for m in members:
            r.add_member(_var(m[0], index, *m[1:]))
        d.add_object(r)

    add("Device type", 0x1000, 0, U32, "const", DEVICE_TYPE)
    add("Error register", 0x1001, 0, U8, "ro", 0)
    add("Manufacturer device name", 0x1008, 0, od.VISIBLE_STRING, "const", "seam canopen_drive.py")
    add("COB-ID EMCY", 0x1014, 0, U32, "ro", 0x80 + node_id)
    record("Consumer heartbeat time", 0x1016, [
        ("Number of entries", 0, U8, "const", 2),
        ("Consumer heartbeat time 1", 1, U32, "rw", 0),
        ("Consumer heartbeat time 2", 2, U32, "rw", 0),
    ], od.ODArray)
    add("Producer heartbeat time", 0x1017, 0, U16, "rw", 1000)
    record("Identity object", 0x1018, [
        ("Highest sub-index", 0, U8, "const", 4),
        ("Vendor-ID", 1, U32, "ro", 0x00000000),
        ("Product code", 2, U32, "ro", 0x5EA40402),
        ("Revision number", 3, U32, "ro", 0x00010000),
        ("Serial number", 4, U32, "ro", node_id),
    ])
    defaults = pdo_defaults(node_id)
    for kind, com_base, map_base in (("rpdo", 0x1400, 0x1600), ("tpdo", 0x1800, 0x1A00)):
        for i in range(N_PDO):
            cob, trans, entries = defaults[f"{kind}{i + 1}"]
            com = [("Highest sub-index supported", 0, U8, "const", 2 if kind == "rpdo" else 5),
                   ("COB-ID", 1, U32, "rw", cob),
                   ("Transmission type", 2, U8, "rw", trans)]
            if kind == "tpdo":
                com += [("Inhibit time", 3, U16, "rw", 0), ("Event timer", 5, U16, "rw", 0)]
            record(f"{kind.upper()}{i + 1} communication parameter", com_base + i, com)
            mapping = [("Number of mapped objects", 0, U8, "rw", len(entries))]
            for s in range(1, 9):
                mapping.append((f"Mapped object {s}", s, U32, "rw",
                                entries[s - 1] if s <= len(entries) else 0))
            record(f"{kind.upper()}{i + 1} mapping parameter", map_base + i, mapping)
    add("Abort connection option code", 0x6007, 0, I16, "rw", 1)
    add("Error code", 0x603F, 0, U16, "ro", 0, mappable=True)
    add("Controlword", 0x6040, 0, U16, "rw", 0, mappable=True)
    add("Statusword", 0x6041, 0, U16, "ro", 0, mappable=True)
    add("Quick stop option code", 0x605A, 0, I16, "rw", 2)
    add("Modes of operation", 0x6060, 0, I8, "rw", 1, mappable=True)
    add("Modes of operation display", 0x6061, 0, I8, "ro", 1, mappable=True)
    add("Position demand value", 0x6062, 0, I32, "ro", 0, mappable=True)
    add("Position actual value", 0x6064, 0, I32, "ro", 0, mappable=True)
    add("Following error window", 0x6065, 0, U32, "rw", 20000)
    add("Velocity actual value", 0x606C, 0, I32, "ro", 0, mappable=True)
    add("Torque actual value", 0x6077, 0, I16, "ro", 0, mappable=True)
    add("Target position", 0x607A, 0, I32, "rw", 0, mappable=True)
    add("Velocity offset", 0x60B1, 0, I32, "rw", 0, mappable=True)
    add("Torque offset", 0x60B2, 0, I16, "rw", 0, mappable=True)
    record("Interpolation time period", 0x60C2, [
        ("Highest sub-index supported", 0, U8, "const", 2),
        ("Interpolation time period value", 1, U8, "rw", 1),
        ("Interpolation time index", 2, I8, "rw", -3),
    ])
    if csp is not None:  # None: a drive without the object (its SDO server aborts 0x06020000)
        add("Supported drive modes", 0x6502, 0, U32, "ro", MODES_SUPPORTED if csp else MODES_SUPPORTED & ~CSP_BIT)
    return d


STRUCT_CODE = {od.INTEGER8: "b", od.UNSIGNED8: "B", od.INTEGER16: "h", od.UNSIGNED16: "H",
               od.INTEGER32: "i", od.UNSIGNED32: "I"}


def entry(index, sub, bits):
    return index << 16 | sub << 8 | bits


def pdo_defaults(n):
    """(COB-ID, transmission type, mapping entries) per PDO: deliberately not seam's layout."""
    out = {
        "rpdo1": (0x200 + n, 255, [entry(0x6040, 0, 16), entry(0x6060, 0, 8)]),
        "tpdo1": (PDO_NO_RTR | 0x180 + n, 1, [entry(0x6041, 0, 16), entry(0x6061, 0, 8)]),
        "tpdo2": (PDO_INVALID | PDO_NO_RTR | 0x280 + n, 1, [entry(0x6064, 0, 32)]),
    }
    for i in range(2, N_PDO + 1):
        out.setdefault(f"rpdo{i}", (PDO_INVALID | (0x100 + 0x100 * i) + n, 255, []))
    for i in range(3, N_PDO + 1):
        out.setdefault(f"tpdo{i}", (PDO_INVALID | PDO_NO_RTR | (0x80 + 0x100 * i) + n, 255, []))
    return out


def pdo_of(index):
    """('rpdo'|'tpdo', number 1.., 'com'|'map') for a PDO parameter index, else None."""
    for kind, base, part in (("rpdo", 0x1400, "com"), ("rpdo", 0x1600, "map"),
                             ("tpdo", 0x1800, "com"), ("tpdo", 0x1A00, "map")):
        if base <= index < base + N_PDO:
            return kind, index - base + 1, part
    return None


def fmt_entry(v):
    return f"{v >> 16:04X}:{(v >> 8) & 0xFF:02X}/{v & 0xFF}"


# --- CiA 402 -----------------------------------------------------------------------------

NRTSO, SOD, RTSO, SO, OE, QSA, FRA, FAULT = (
    "not_ready_to_switch_on", "switch_on_disabled", "ready_to_switch_on", "switched_on",
    "operation_enabled", "quick_stop_active", "fault_reaction_active", "fault")
# Statusword per state (bit 9 remote is added): bits 0 ready to switch on, 1 switched on,
# 2 operation enabled, 3 fault, 4 voltage enabled, 5 quick stop (active low), 6 switch on
# disabled.
STATUS_BITS = {NRTSO: 0x00, SOD: 0x40, RTSO: 0x31, SO: 0x33, OE: 0x37, QSA: 0x17, FRA: 0x1F, FAULT: 0x18}
SW_REMOTE = 1 << 9
SW_CSP_FOLLOWING = 1 << 12  # CSP: the drive follows the command value
SW_FOLLOWING_ERROR = 1 << 13


def power_transition(state, cw):
    """The state the controlword cw commands from state (fault reset aside)."""
    if state in (FAULT, FRA, NRTSO) or cw & 0x80:
        return state
    if not cw & 0x02:  # disable voltage: transitions 7, 9, 10, 12
        return SOD if state in (RTSO, SO, OE, QSA) else state
    if not cw & 0x04:  # quick stop: 7, 10, 11
        return {RTSO: SOD, SO: SOD, OE: QSA}.get(state, state)
    if not cw & 0x01:  # shutdown (x110): 2, 6, 8
        return RTSO if state in (SOD, SO, OE) else state
    if not cw & 0x08:  # switch on (0111): 3; disable operation: 5
        return SO if state in (RTSO, OE) else state
    # switch on + enable operation (1111): 3 + 4, 4
    return OE if state in (RTSO, SO) else state


class Cap(list):
    """A list that keeps its first `n` items and counts the rest."""

    def __init__(self, n):
        super().__init__()
        self.n, self.dropped = n, 0

    def add(self, item):
        if len(self) < self.n:
            self.append(item)
        else:
            self.dropped += 1


class Drive:
    """One node: the library's LocalNode plus the CiA 402 application."""

    def __init__(self, host, node_id, csp, lag_ms, start_position, fault_here):
        self.host = host
        self.id = node_id
        self.csp = csp
        self.lag_ms = lag_ms
        self.fault_here = fault_here
        self.lock = threading.RLock()
        self.node = canopen.LocalNode(node_id, build_od(node_id, csp))
        self.node.add_write_callback(self.on_write)
        self.node.add_read_callback(self.on_read)
        # The library's EMCY producer and SDO responses, recorded on their way out.
        send_emcy = self.node.emcy.send

        def emcy(code, register=0, data=b""):
            self.emcy_log.add({"t": host.t(), "code": f"0x{code:04X}", "register": f"0x{register:02X}"})
            send_emcy(code, register, data)

        self.node.emcy.send = emcy
        self.node.emcy.reset = lambda register=0, data=b"": emcy(0, register, data)
        sdo_send = self.node.sdo.send_response

        def sdo_response(data):
            self._sdo_response = bytes(data)
            sdo_send(data)

        self.node.sdo.send_response = sdo_response
        self._sdo_response = None

        self.state = NRTSO
        self.auto_due = None
        self.cw = 0
        self.mode = 1
        self.target = int(start_position)
        self.pos = float(start_position)
        self.reported = int(start_position)
        self.prev_reported = int(start_position)
        self.velocity = 0
        self.error_code = 0
        self.error_register = 0
        self.cause = None  # active fault cause (the fault file)
        self.heartbeat_fault = False
        self.fault_latched_code = None
        self.pending = {}  # RPDO number -> data, applied at the next SYNC
        self.pdos = {}
        self.rpdo_by_cob = {}
        self.subscribed = set()
        self.tpdo_last = {}
        self.consumers = {}  # producer node -> timeout ms
        self.hb_last = {}  # producer node -> monotonic time of the last heartbeat
        self.hb_lost = set()
        self.last_nmt = None
        self.length_error_sent = set()

        # Figures.
        self.sdo_log = Cap(2000)
        self.writes_per_object = {}
        self.emcy_log = Cap(500)
        self.nmt_log = Cap(200)
        self.state_log = Cap(400)
        self.cw_log = Cap(400)
        self.mapping_history = Cap(200)
        self.enables = Cap(200)
        self.faults = Cap(100)
        self.rpdo_received = {}
        self.rpdo_overwritten = 0
        self.rpdo_ignored = 0
        self.rpdo_length_errors = 0
        self.rpdo_bad_mode = 0
        self.tpdo_sent = {}
        self.syncs_total = 0
        self.syncs = 0
        self.enabled_cycles = 0
        self.followed_cycles = 0
        self.max_following_error = 0
        self.pos_min = self.pos_max = None
        self.fault_resets = 0
        self.fault_resets_refused = 0
        self.after_reset = None
        self.hb_frames = 0
        self.hb_max_gap_ms = 0.0
        self.hb_timeouts = 0
        self.hb_kernel_prev = {}
        self.first_sdo_t = None
        self.last_sdo_t = None
        self.nmt_start_t = None
        self.first_enabled_t = None
        self.nmt_left_enabled = 0
        self.internal_errors = 0
        self.vel_offset = 0
        self.torque_offset = 0
        # The application objects' values, by index (SDO reads and TPDOs).
        self.getters = {
            0x1001: lambda: self.error_register, 0x603F: lambda: self.error_code,
            0x6040: lambda: self.cw, 0x6041: self.statusword, 0x6060: lambda: self.mode,
            0x6061: lambda: self.mode, 0x6062: lambda: self.target if self.state == OE else self.reported,
            0x6064: lambda: self.reported, 0x606C: lambda: self.velocity, 0x6077: lambda: 0,
            0x607A: lambda: self.target, 0x60B1: lambda: self.vel_offset, 0x60B2: lambda: self.torque_offset,
        }
        self.refresh_params()
        self.refresh_pdos(initial=True)

    # -- object access -------------------------------------------------------------------

    def od_raw(self, index, sub):
        """A value as stored in the object dictionary (the library's store, else default)."""
        obj = self.node._find_object(index, sub)
        data = self.node.data_store.get(index, {}).get(sub)
        if data is None:
            return obj.default
        return obj.decode_raw(data)

    def refresh_params(self):
        """The parameters the cycle uses, from the object dictionary (after each write)."""
        self.window = self.od_raw(0x6065, 0)
        self.abort_option = self.od_raw(0x6007, 0)
        self.quick_stop_option = self.od_raw(0x605A, 0)
        self.modes = self.od_raw(0x6502, 0) if self.csp is not None else 0
        units, exp = self.od_raw(0x60C2, 1), self.od_raw(0x60C2, 2)
        self.period = units * 10.0 ** exp if units else 1e-3
        self.alpha = 1.0 if self.lag_ms <= 0 else 1.0 - math.exp(-self.period / (self.lag_ms / 1e3))

    def statusword(self):
        sw = STATUS_BITS[self.state] | SW_REMOTE
        if self.state == OE and self.mode == CSP:
            sw |= SW_CSP_FOLLOWING
            if abs(self.target - self.reported) > self.window:
                sw |= SW_FOLLOWING_ERROR
        return sw

    def mode_supported(self, m):
        return m in MODE_BITS and self.modes >> MODE_BITS[m] & 1

    def on_read(self, index, subindex, od, **_):
        g = self.getters.get(index)
        if g is not None:
            with self.lock:
                return g()
        return None

    def on_write(self, index, subindex, od, data, **_):
        """Checks a write (raises SdoAbortedError to refuse it) and acts on it."""
        with self.lock:
            value = od.decode_raw(bytes(data)) if od.fixed_size else bytes(data)
            p = pdo_of(index)
            if p:
                self.check_pdo_write(p, subindex, value)
            elif index == 0x1016:
                others = {(self.od_raw(0x1016, s) >> 16) & 0xFF for s in (1, 2) if s != subindex
                          and self.od_raw(0x1016, s) & 0xFFFF}
                if value & 0xFFFF and (value >> 16) & 0xFF in others:
                    raise SdoAbortedError(AB_INCOMPATIBLE)
            elif index == 0x6060:
                if not self.mode_supported(value):
                    raise SdoAbortedError(AB_INVALID_VALUE)
            # Accepted: commit now (the library stores it again after the last callback,
            # this one) and act on it.
            self.node.data_store.setdefault(index, {})[subindex] = bytes(data)
            if p:
                # Entries are written with the count at 0: only the COB-ID, the
                # transmission type and the count change what is in force.
                kind, num, part = p
                if (part == "com" and subindex in (1, 2)) or (part == "map" and subindex == 0):
                    self.refresh_pdos(only=f"{kind}{num}")
            elif index == 0x1016:
                self.refresh_consumers()
            elif index == 0x6040:
                self.apply_controlword(value)
            elif index == 0x6060:
                self.mode = value
            elif index == 0x607A:
                self.target = value
            elif index == 0x60B1:
                self.vel_offset = value
            elif index == 0x60B2:
                self.torque_offset = value
            else:
                self.refresh_params()

    def check_pdo_write(self, p, sub, value):
        kind, num, part = p
        com = (0x1400 if kind == "rpdo" else 0x1800) + num - 1
        valid = not self.od_raw(com, 1) & PDO_INVALID
        if part == "map":
            mapidx = (0x1600 if kind == "rpdo" else 0x1A00) + num - 1
            if valid:
                raise SdoAbortedError(AB_UNSUPPORTED)
            if sub == 0:
                if value > 8:
                    raise SdoAbortedError(AB_PDO_LENGTH)
                bits = sum(self.od_raw(mapidx, s) & 0xFF for s in range(1, value + 1))
                if bits > 64:
                    raise SdoAbortedError(AB_PDO_LENGTH)
                for s in range(1, value + 1):
                    self.check_entry(kind, self.od_raw(mapidx, s))
            else:
                if self.od_raw(mapidx, 0) != 0:
                    raise SdoAbortedError(AB_UNSUPPORTED)
                if value:
                    self.check_entry(kind, value)
        elif sub == 1:
            if value & PDO_EXTENDED:
                raise SdoAbortedError(AB_INVALID_VALUE)
            old = self.od_raw(com, 1)
            if valid and not value & PDO_INVALID and (value & 0x7FF) != (old & 0x7FF):
                raise SdoAbortedError(AB_INVALID_VALUE)
        elif sub == 2:
            if 241 <= value <= 251:
                raise SdoAbortedError(AB_INVALID_VALUE)

    def check_entry(self, kind, value):
        index, sub, bits = value >> 16, (value >> 8) & 0xFF, value & 0xFF
        try:
            obj = self.node._find_object(index, sub)
        except SdoAbortedError:
            raise SdoAbortedError(AB_CANNOT_MAP) from None
        ok_dir = obj.writable if kind == "rpdo" else obj.readable
        if not obj.pdo_mappable or not ok_dir or len(obj) != bits:
            raise SdoAbortedError(AB_CANNOT_MAP)

    def read_pdo(self, kind, i):
        """PDO kind (rpdo/tpdo) i (0-based) as the object dictionary has it now."""
        cbase, mbase = (0x1400, 0x1600) if kind == "rpdo" else (0x1800, 0x1A00)
        cob = self.od_raw(cbase + i, 1)
        entries = []
        for s in range(1, self.od_raw(mbase + i, 0) + 1):
            v = self.od_raw(mbase + i, s)
            entries.append((v, self.node._find_object(v >> 16, (v >> 8) & 0xFF)))
        return {
            "cob_raw": cob, "valid": not cob & PDO_INVALID, "cob_id": cob & 0x7FF,
            "trans": self.od_raw(cbase + i, 2), "entries": entries,
            # The codec: a struct for the payload, the objects in order.
            "struct": struct.Struct("<" + "".join(STRUCT_CODE[obj.data_type] for _, obj in entries)),
            "index": [obj.index for _, obj in entries],
            "getters": [self.getters[obj.index] for _, obj in entries],
        }

    def refresh_pdos(self, initial=False, only=None):
        """Reads the PDO parameters in force from the object dictionary: every PDO, or
        only the one named (after a write to its parameters)."""
        if only is None:
            names = [(k, i) for k in ("rpdo", "tpdo") for i in range(N_PDO)]
        else:
            names = [(only[:4], int(only[4:]) - 1)]
        new = dict(self.pdos)
        for kind, i in names:
            name = f"{kind}{i + 1}"
            p = self.read_pdo(kind, i)
            old = self.pdos.get(name)
            if p["valid"] and (initial or not old or not old["valid"] or old["entries"] != p["entries"]
                               or old["cob_id"] != p["cob_id"] or old["trans"] != p["trans"]):
                self.mapping_history.add({"t": self.host.t(), "pdo": name, **self.describe(p)})
                self.tpdo_last.pop(name, None)
            new[name] = p
        self.pdos = new
        self.rpdo_by_cob = {p["cob_id"]: n for n, p in new.items() if n.startswith("rpdo") and p["valid"]}
        self.tpdos = [(n, p) for n, p in sorted(new.items()) if n.startswith("tpdo") and p["valid"]]
        if self.host.network is not None:
            self.resubscribe()

    def resubscribe(self):
        want = set(self.rpdo_by_cob)
        for cob in self.subscribed - want:
            self.host.network.unsubscribe(cob, self.on_rpdo)
        for cob in want - self.subscribed:
            self.host.network.subscribe(cob, self.on_rpdo)
        self.subscribed = want

    @staticmethod
    def describe(p):
        return {"cob_id": f"0x{p['cob_id']:03X}", "valid": p["valid"], "trans_type": p["trans"],
                "entries": [fmt_entry(v) for v, _ in p["entries"]]}

    def refresh_consumers(self):
        c = {}
        for s in (1, 2):
            v = self.od_raw(0x1016, s)
            if v & 0xFFFF and (v >> 16) & 0xFF:
                c[(v >> 16) & 0xFF] = v & 0xFFFF
        for prod in list(self.hb_last):
            if prod not in c:
                del self.hb_last[prod]
        self.hb_lost &= set(c)
        self.consumers = c
        for prod in c:
            self.host.watch_heartbeat(prod)

    # -- the application ---------------------------------------------------------------

    def set_state(self, new, why=""):
        if new != self.state:
            self.state_log.add({"t": self.host.t(), "from": self.state, "to": new,
                                "cw": f"0x{self.cw:04X}", **({"why": why} if why else {})})
            if new == OE:
                err = abs(self.target - self.reported)
                self.enables.add({"t": self.host.t(), "error_counts": err})
                if self.first_enabled_t is None:
                    self.first_enabled_t = self.host.t()
                self.pos = float(self.reported)
            self.state = new

    def apply_controlword(self, cw):
        prev = self.cw
        if cw != prev:
            self.cw_log.add({"t": self.host.t(), "cw": f"0x{cw:04X}", "state": self.state})
        self.cw = cw
        if self.state == FAULT:
            if cw & 0x80 and not prev & 0x80:
                if self.cause is None and not self.heartbeat_fault:
                    self.fault_resets += 1
                    self.error_code = 0
                    self.error_register = 0
                    self.fault_latched_code = None
                    self.set_state(SOD, "fault reset")
                    self.after_reset = {"t": self.host.t(), "enabled_cycles": 0, "followed_cycles": 0,
                                        "start": self.reported, "moved_counts": 0}
                    self.node.emcy.reset()
                else:
                    self.fault_resets_refused += 1
            return
        self.set_state(power_transition(self.state, cw))

    def raise_fault(self, code, register, why):
        """Fault reaction (EMCY sent by the caller's choice), then fault at the next cycle."""
        self.error_code = code
        self.error_register = register
        self.fault_latched_code = code
        self.faults.add({"t": self.host.t(), "code": f"0x{code:04X}", "why": why, "state": self.state})
        if self.state != FAULT:
            self.set_state(FRA, why)

    def apply_rpdo(self, name, data):
        p = self.pdos[name]
        values = dict(zip(p["index"], p["struct"].unpack(data)))
        if 0x6060 in values:
            m = values[0x6060]
            if self.mode_supported(m):
                self.mode = m
            else:
                self.rpdo_bad_mode += 1
        if 0x607A in values:
            self.target = values[0x607A]
        if 0x60B1 in values:
            self.vel_offset = values[0x60B1]
        if 0x60B2 in values:
            self.torque_offset = values[0x60B2]
        if 0x6040 in values:
            self.apply_controlword(values[0x6040])

    def on_rpdo(self, can_id, data, timestamp):
        try:
            with self.lock:
                name = self.rpdo_by_cob.get(can_id)
                if name is None:
                    return
                if self.node.nmt.state != "OPERATIONAL":
                    self.rpdo_ignored += 1
                    return
                self.rpdo_received[name] = self.rpdo_received.get(name, 0) + 1
                p = self.pdos[name]
                need = p["struct"].size
                if len(data) != need:
                    self.rpdo_length_errors += 1
                    code = 0x8210 if len(data) < need else 0x8220
                    if (name, code) not in self.length_error_sent:
                        self.length_error_sent.add((name, code))
                        self.node.emcy.send(code, 0x11)
                    return
                if p["trans"] <= 240:
                    if name in self.pending:
                        self.rpdo_overwritten += 1
                    self.pending[name] = bytes(data)
                else:
                    self.apply_rpdo(name, bytes(data))
        except Exception:
            self.host.internal_error()

    def auto_transitions(self):
        """The transitions the drive makes by itself, one cycle after entering the state."""
        if self.state == FRA:
            self.set_state(FAULT, "fault reaction done")
        elif self.state == QSA and self.quick_stop_option in (1, 2, 3, 4):
            self.set_state(SOD, "quick stop done")
        self.auto_due = None

    def on_sync(self):
        with self.lock:
            self.syncs_total += 1
            self.auto_transitions()
            if self.node.nmt.state != "OPERATIONAL":
                self.pending.clear()
                return
            self.syncs += 1
            for name in sorted(self.pending):
                self.apply_rpdo(name, self.pending[name])
            self.pending.clear()
            # CSP.
            self.prev_reported = self.reported
            if self.state == OE and self.mode == CSP:
                self.pos += self.alpha * (self.target - self.pos)
                self.reported = int(round(self.pos))
                err = abs(self.target - self.reported)
                followed = err <= self.window
                self.enabled_cycles += 1
                if err > self.max_following_error:
                    self.max_following_error = err
                if followed:
                    self.followed_cycles += 1
                if self.pos_min is None or self.reported < self.pos_min:
                    self.pos_min = self.reported
                if self.pos_max is None or self.reported > self.pos_max:
                    self.pos_max = self.reported
                a = self.after_reset
                if a is not None:
                    a["enabled_cycles"] += 1
                    if followed:
                        a["followed_cycles"] += 1
                    moved = abs(self.reported - a["start"])
                    if moved > a["moved_counts"]:
                        a["moved_counts"] = moved
            self.velocity = int(round((self.reported - self.prev_reported) / self.period))
            # TPDOs.
            for name, p in self.tpdos:
                data = p["struct"].pack(*[g() for g in p["getters"]])
                trans = p["trans"]
                if 1 <= trans <= 240:
                    due = self.syncs % trans == 0
                else:
                    due = self.tpdo_last.get(name) != data
                if due:
                    self.host.send(p["cob_id"], data)
                    self.tpdo_last[name] = data
                    self.tpdo_sent[name] = self.tpdo_sent.get(name, 0) + 1

    def on_nmt(self, cmd, target):
        with self.lock:
            if target not in (0, self.id):
                return
            self.nmt_log.add({"t": self.host.t(), "cmd": f"0x{cmd:02X}", "to": "all" if target == 0 else target})
            if cmd == 0x01 and self.nmt_start_t is None:
                self.nmt_start_t = self.host.t()
            if cmd in (0x81, 0x82):
                self.reset(application=cmd == 0x81)
            now = self.node.nmt.state
            if self.last_nmt == "OPERATIONAL" and now != "OPERATIONAL" and self.state in (OE, QSA):
                self.nmt_left_enabled += 1
                self.set_state(SOD, f"NMT {now.lower()}")
            self.last_nmt = self.node.nmt.state

    def reset(self, application):
        """NMT reset node / reset communication: defaults back, boot-up, pre-operational."""
        for index in list(self.node.data_store):
            if application or index < 0x2000:
                del self.node.data_store[index]
        if application:
            self.cw, self.mode, self.pending = 0, 1, {}
            self.vel_offset = self.torque_offset = 0
            if self.state not in (FAULT, FRA):
                self.set_state(SOD, "reset node")
        self.refresh_params()
        self.refresh_pdos()
        self.refresh_consumers()
        self.node.nmt.send_command(0x81)  # boot-up message
        self.node.nmt.send_command(0x80)  # pre-operational, heartbeat from 0x1017

    def on_heartbeat(self, producer, data, kernel_ts):
        with self.lock:
            if producer not in self.consumers:
                return
            self.hb_frames += 1
            prev = self.hb_kernel_prev.get(producer)
            if prev is not None:
                self.hb_max_gap_ms = max(self.hb_max_gap_ms, (kernel_ts - prev) * 1e3)
            self.hb_kernel_prev[producer] = kernel_ts
            self.hb_last[producer] = time.monotonic()
            if producer in self.hb_lost:
                self.hb_lost.discard(producer)
                if not self.hb_lost:
                    self.heartbeat_fault = False

    def poll(self, fault_file_present):
        """The main thread's look at the fault file and the heartbeat consumer."""
        with self.lock:
            if self.state in (FRA, QSA):
                if self.auto_due is None:
                    self.auto_due = time.monotonic() + 0.05
                elif time.monotonic() >= self.auto_due:
                    self.auto_transitions()
            if self.fault_here:
                if fault_file_present and self.cause is None:
                    self.cause = "fault file"
                    self.node.emcy.send(0x2310, 0x03, b"\x00" * 5)
                    self.raise_fault(0x2310, 0x03, "fault file: over-current")
                elif not fault_file_present and self.cause is not None:
                    self.cause = None
            now = time.monotonic()
            for prod, ms in self.consumers.items():
                last = self.hb_last.get(prod)
                if last is None or prod in self.hb_lost:
                    continue
                if (now - last) * 1e3 > ms:
                    self.hb_lost.add(prod)
                    self.hb_timeouts += 1
                    self.node.emcy.send(0x8130, 0x11, bytes([prod, 0, 0, 0, 0]))
                    if self.state == OE and self.abort_option == 1:
                        self.heartbeat_fault = True
                        self.raise_fault(0x8130, 0x11, f"heartbeat of node {prod} lost")
                    elif self.state == OE and self.abort_option == 2:
                        self.set_state(SOD, f"heartbeat of node {prod} lost")
                    elif self.state == OE and self.abort_option == 3:
                        self.set_state(QSA, f"heartbeat of node {prod} lost")

    def on_sdo_request(self, can_id, data, timestamp):
        """Records each SDO request with the library's answer (sent just before)."""
        try:
            resp, self._sdo_response = self._sdo_response, None
            data = bytes(data)
            if len(data) < 4:
                return
            t = self.host.t()
            cmd = data[0]
            ccs = cmd & 0xE0
            index, sub = struct.unpack_from("<HB", data, 1)
            obj = f"{index:04X}:{sub:02X}"
            if ccs == 0x40:
                req = f"r {obj}"
            elif ccs == 0x20:
                if cmd & 0x02:
                    size = 4 - ((cmd >> 2) & 3) if cmd & 0x01 else 4
                    val = int.from_bytes(data[4:4 + size], "little")
                    req = f"w {obj}={val:X}"
                    if not cmd & 0x01:
                        req += " (size not indicated)"
                else:
                    req = f"w {obj} (segmented)"
            else:
                return  # segments, aborts
            if resp is None:
                result = "no answer"
            elif resp[0] == 0x80:
                code = struct.unpack_from("<L", resp, 4)[0]
                result = f"abort 0x{code:08X} ({SdoAbortedError.CODES.get(code, '?')})"
            elif ccs == 0x40:
                size = 4 - ((resp[0] >> 2) & 3) if resp[0] & 0x03 == 0x03 else None
                result = f"ok {int.from_bytes(resp[4:4 + size], 'little'):X}" if size else "ok (segmented)"
            else:
                result = "ok"
            with self.lock:
                self.sdo_log.add({"t": round(t, 4), "req": req, "result": result})
                if self.first_sdo_t is None:
                    self.first_sdo_t = t
                self.last_sdo_t = t
                if ccs == 0x20 and result == "ok":
                    self.writes_per_object[obj] = self.writes_per_object.get(obj, 0) + 1
        except Exception:
            self.host.internal_error()

    def status_line(self):
        with self.lock:
            a = self.after_reset or {}
            emcy_2310 = sum(1 for e in self.emcy_log if e["code"] == "0x2310")
            return (f"node={self.id} nmt={self.node.nmt.state} state={self.state} sw=0x{self.statusword():04X} "
                    f"enabled={self.enabled_cycles} followed={self.followed_cycles} emcy2310={emcy_2310} "
                    f"resets={self.fault_resets} refused={self.fault_resets_refused} "
                    f"after_reset={a.get('enabled_cycles', 0)} sdo={len(self.sdo_log)} syncs={self.syncs}")

    def summary(self):
        with self.lock:
            t_sdo = self.first_sdo_t
            return {
                "node": self.id,
                "csp_supported": bool(self.modes & CSP_BIT),
                "supported_modes": f"0x{self.modes:08X}" if self.csp is not None else None,
                "lag_ms": self.lag_ms,
                "fault_node": self.fault_here,
                "nmt_state": self.node.nmt.state,
                "state": self.state,
                "statusword": f"0x{self.statusword():04X}",
                "mode": self.mode,
                "sdo": list(self.sdo_log),
                "sdo_dropped": self.sdo_log.dropped,
                "sdo_writes": [s["req"][2:] for s in self.sdo_log if s["req"].startswith("w ") and s["result"] == "ok"],
                "sdo_aborts": [s for s in self.sdo_log if s["result"].startswith("abort")],
                "sdo_writes_per_object": self.writes_per_object,
                "mapping": {n: self.describe(p) for n, p in self.pdos.items()
                            if p["valid"] or p["entries"]},
                "mapping_history": list(self.mapping_history),
                "nmt": list(self.nmt_log),
                "heartbeat": {
                    "producer_ms": self.od_raw(0x1017, 0),
                    "consumers": [{"node": k, "ms": v} for k, v in sorted(self.consumers.items())],
                    "frames": self.hb_frames,
                    "max_gap_ms": round(self.hb_max_gap_ms, 1),
                    "timeouts": self.hb_timeouts,
                },
                "syncs_total": self.syncs_total,
                "syncs": self.syncs,
                "rpdo_received": self.rpdo_received,
                "rpdo_overwritten": self.rpdo_overwritten,
                "rpdo_ignored": self.rpdo_ignored,
                "rpdo_length_errors": self.rpdo_length_errors,
                "rpdo_bad_mode": self.rpdo_bad_mode,
                "tpdo_sent": self.tpdo_sent,
                "enabled_cycles": self.enabled_cycles,
                "followed_cycles": self.followed_cycles,
                "max_following_error": self.max_following_error,
                "position": {"final": self.reported, "min": self.pos_min, "max": self.pos_max},
                "enables": list(self.enables),
                "emcy": list(self.emcy_log),
                "faults": list(self.faults),
                "fault_resets": self.fault_resets,
                "fault_resets_refused": self.fault_resets_refused,
                "after_last_reset": self.after_reset,
                "nmt_left_enabled": self.nmt_left_enabled,
                "state_changes": list(self.state_log),
                "controlword_changes": list(self.cw_log),
                "first_sdo_t": t_sdo,
                "commission_s": (self.nmt_start_t - t_sdo) if t_sdo is not None and self.nmt_start_t else None,
                "nmt_start_t": self.nmt_start_t,
                "first_enabled_t": self.first_enabled_t,
                "enable_after_first_sdo_s": (self.first_enabled_t - t_sdo)
                if t_sdo is not None and self.first_enabled_t is not None else None,
                "internal_errors": self.internal_errors,
            }


class Host:
    """The drives on one bus: a canopen.Network, one LocalNode each."""

    def __init__(self, bus, nodes, csp=True, lag_ms=5.0, start_positions=(0,), fault_file=None,
                 fault_nodes=None, status=None, out=None, channel=""):
        self.t0 = time.monotonic()
        self.channel = channel
        self.fault_file = fault_file
        self.status = status
        self.out = out
        self.network = None
        self.stop_event = threading.Event()  # set by another thread (the self-test)
        self.stop_signal = None  # set by the signal handler
        self.errors = 0
        self.drives = []
        starts = list(start_positions) or [0]
        for k, n in enumerate(nodes):
            start = starts[k] if k < len(starts) else starts[-1]
            here = fault_nodes is None or n in fault_nodes
            self.drives.append(Drive(self, n, csp, lag_ms, start, here))
        self.by_id = {d.id: d for d in self.drives}
        self.watched = set()
        self.network = canopen.Network(bus)
        for d in self.drives:
            self.network.add_node(d.node)
            self.network.subscribe(d.node.sdo.rx_cobid, d.on_sdo_request)
            d.resubscribe()
        self.network.subscribe(0x000, self.on_nmt)
        self.network.subscribe(0x080, self.on_sync)
        self.csp = csp

    def t(self):
        return time.monotonic() - self.t0

    def internal_error(self):
        self.errors += 1
        traceback.print_exc()

    def send(self, cob_id, data):
        self.network.send_message(cob_id, data)

    def watch_heartbeat(self, producer):
        if producer not in self.watched:
            self.watched.add(producer)
            self.network.subscribe(0x700 + producer, self.on_heartbeat)

    def on_heartbeat(self, can_id, data, timestamp):
        for d in self.drives:
            d.on_heartbeat(can_id - 0x700, data, timestamp)

    def on_nmt(self, can_id, data, timestamp):
        if len(data) >= 2:
            for d in self.drives:
                d.on_nmt(data[0], data[1])

    def on_sync(self, can_id, data, timestamp):
        try:
            for d in self.drives:
                d.on_sync()
        except Exception:
            self.internal_error()

    def start(self):
        self.network.connect()
        for d in self.drives:
            d.node.nmt.send_command(0x81)  # initialising: boot-up message
            with d.lock:
                d.set_state(SOD, "initialised")
            d.node.nmt.send_command(0x80)  # pre-operational: heartbeat (0x1017) starts
            d.last_nmt = d.node.nmt.state
        return self

    def run(self, duration=None):
        end = None if duration is None else time.monotonic() + duration
        next_status = 0.0
        while not self.stop_event.is_set() and self.stop_signal is None:
            now = time.monotonic()
            if end is not None and now >= end:
                break
            present = bool(self.fault_file) and os.path.exists(self.fault_file)
            for d in self.drives:
                try:
                    d.poll(present)
                except Exception:
                    self.internal_error()
            if self.status and now >= next_status:
                next_status = now + 0.2
                self.write_status()
            time.sleep(0.02)
        if self.stop_signal is not None:
            print(f"canopen_drive: signal {self.stop_signal}: stopping", file=sys.stderr, flush=True)
        self.finish()

    def write_status(self):
        text = "".join(d.status_line() + "\n" for d in self.drives)
        tmp = self.status + ".tmp"
        with open(tmp, "w", encoding="ascii") as f:
            f.write(text)
        os.replace(tmp, self.status)

    def summary(self):
        return {
            "channel": self.channel,
            "csp": self.csp,
            "seconds": round(self.t(), 3),
            "versions": {"canopen": canopen.__version__, "python-can": can.__version__,
                         "python": sys.version.split()[0]},
            "fault_file": self.fault_file,
            "realtime": getattr(self, "realtime", None),
            "internal_errors": self.errors + sum(d.internal_errors for d in self.drives),
            "drives": [d.summary() for d in self.drives],
        }

    def finish(self):
        # Should anything below hang, say where (every thread's stack) and leave.
        def watchdog():
            if not done.wait(10.0):
                print("canopen_drive: exit took over 10 s; the threads:", file=sys.stderr, flush=True)
                faulthandler.dump_traceback(all_threads=True)
                os._exit(3)

        done = threading.Event()
        threading.Thread(target=watchdog, daemon=True).start()
        if self.status:
            self.write_status()
        if self.out:
            tmp = self.out + ".tmp"
            with open(tmp, "w", encoding="utf-8") as f:
                json.dump(self.summary(), f, indent=1)
                f.write("\n")
            os.replace(tmp, self.out)
        for d in self.drives:
            d.node.nmt.stop_heartbeat()
        try:
            self.network.disconnect()
        except Exception:
            traceback.print_exc()
        done.set()


def parse_nodes(values):
    out = []
    for v in values:
        for part in str(v).split(","):
            if part.strip():
                n = int(part, 0)
                if not 1 <= n <= 127:
                    raise SystemExit(f"node id {n} out of 1..127")
                out.append(n)
    return out


def main(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--channel", required=True, help="CAN interface (vcan0) or virtual channel name")
    p.add_argument("--interface", default="socketcan", help="python-can interface (socketcan, virtual)")
    p.add_argument("--node", action="append", required=True, help="node id (repeatable, or a comma list)")
    p.add_argument("--no-csp", action="store_true", help="0x6502 without bit 7 (CSP not supported)")
    p.add_argument("--no-modes-object", action="store_true",
                   help="no 0x6502 at all (a drive that does not say what it supports)")
    p.add_argument("--fault-file", help="while this file exists the drives are in fault (EMCY 0x2310)")
    p.add_argument("--fault-node", action="append", help="nodes the fault file affects (default all)")
    p.add_argument("--lag-ms", type=float, default=5.0, help="CSP first-order lag time constant (0: none)")
    p.add_argument("--start-position", default="0", help="initial position actual in counts, per node (comma list)")
    p.add_argument("--status", help="status file, rewritten every 0.2 s")
    p.add_argument("--out", help="summary JSON, written at exit")
    p.add_argument("--duration", type=float, help="exit after this many seconds")
    p.add_argument("--realtime", type=int, metavar="PRIO",
                   help="run under SCHED_FIFO at this priority (the drive stands for hardware of its own)")
    a = p.parse_args(argv)
    realtime = None
    if a.realtime is not None:
        # Before any thread exists: the notifier thread inherits the policy.
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(a.realtime))
            realtime = f"SCHED_FIFO {a.realtime}"
        except (OSError, AttributeError) as e:
            realtime = f"refused: {e}"
            print(f"canopen_drive: SCHED_FIFO {a.realtime} refused: {e}", file=sys.stderr, flush=True)
    nodes = parse_nodes(a.node)
    if len(set(nodes)) != len(nodes):
        raise SystemExit("a node id is given twice")
    bus = can.Bus(interface=a.interface, channel=a.channel)
    host = Host(bus, nodes, csp=None if a.no_modes_object else not a.no_csp, lag_ms=a.lag_ms,
                start_positions=[int(x, 0) for x in a.start_position.split(",")],
                fault_file=a.fault_file,
                fault_nodes=set(parse_nodes(a.fault_node)) if a.fault_node else None,
                status=a.status, out=a.out, channel=a.channel)
    host.realtime = realtime
    def stop(signum, _frame):
        # Only a flag: Event.set() here could deadlock on the lock the interrupted main
        # thread holds.
        host.stop_signal = signum

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, stop)
    # SIGUSR2: every thread's stack to stderr (the VM script sends it to a drive that hangs).
    faulthandler.register(signal.SIGUSR2, all_threads=True)
    host.start()
    print(f"canopen_drive: nodes {nodes} on {a.interface}:{a.channel}, CSP {'no 0x6502' if a.no_modes_object else 'no' if a.no_csp else 'yes'}, "
          f"canopen {canopen.__version__}, python-can {can.__version__}, scheduling {realtime or 'default'}",
          file=sys.stderr, flush=True)
    host.run(a.duration)
    s = host.summary()
    for d in s["drives"]:
        print(f"canopen_drive: node {d['node']}: {d['state']}, {len(d['sdo'])} SDO, {d['syncs']} SYNC, "
              f"{d['enabled_cycles']} enabled ({d['followed_cycles']} followed), EMCY {len(d['emcy'])}, "
              f"resets {d['fault_resets']}", file=sys.stderr)
    return 0 if s["internal_errors"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
