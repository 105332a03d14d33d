#!/usr/bin/env python3
"""Independent check of link_vectors.json against docs/protocol.md, standard library only.

Re-encodes every message from its JSON fields with a from-scratch postcard encoder,
rebuilds header, fragments and HMAC-SHA256/16, and compares with the golden datagrams.
Usage: python3 check_vectors.py [path/to/link_vectors.json]
"""
import hashlib
import hmac
import json
import os
import struct
import sys

VERSION = 2
MAX_DATAGRAM = 1472
FRAG = MAX_DATAGRAM - 32  # body bytes per fragment

# Field order and types of every body (docs/protocol.md, section "Bodies").
SCHEMA = {
    "Hello": [("protocol_version", "u8"), ("dof", "u8"), ("h", "u8"), ("s", "u8"),
              ("frame_period_us", "u32"), ("servo_period_us", "u32")],
    "InferenceRequest": [("request_id", "u32"), ("t_obs_us", "u64"), ("d_est", "u8"),
                         ("s", "u8"), ("h", "u8"), ("method", "enum:Method"),
                         ("state", "[f32]"), ("plan", "[f32]"), ("weights", "[f32]")],
    "Chunk": [("request_id", "u32"), ("t_obs_us", "u64"), ("dof", "u8"), ("h", "u8"),
              ("frames", "[f32]")],
    "TimeSyncRequest": [("t1_us", "u64")],
    "TimeSyncReply": [("t1_us", "u64"), ("t2_us", "u64"), ("t3_us", "u64")],
    "Status": [("state", "enum:RunState"), ("t_us", "u64"),
               ("counters", "struct:StatusCounters")],
    "StatusCounters": [("requests_sent", "u32"), ("chunks_received", "u32"),
                       ("chunks_executed", "u32"), ("chunks_stale", "u32"),
                       ("chunks_skipped", "u32"), ("chunks_rejected", "u32"), ("requests_lost", "u32"),
                       ("underruns", "u32"), ("timeouts", "u32"), ("faults", "u32"),
                       ("estops", "u32"), ("servo_overruns", "u32"),
                       ("datagrams_accepted", "u32"), ("messages", "u32"),
                       ("incomplete_dropped", "u32"), ("rejects_sent", "u32"),
                       ("rejects_suppressed", "u32"), ("rejects_received", "u32"),
                       ("dropped", "u32x18")],
    "Telemetry": [("t_us", "u64"), ("d_est", "u8"), ("d_median", "f32"), ("d_p95", "f32"),
                  ("tracking_error_max", "f32"), ("servo_overruns", "u32")],
    "Reject": [("reason", "enum:RejectReason"), ("counter", "u64"), ("request_id", "u32")],
}
ENUMS = {
    "Method": ["Sync", "Async", "AsyncBlend", "Simple", "Infer", "Train"],
    "RunState": ["Idle", "Running", "Holding", "Fault", "EStop"],
    "RejectReason": ["Truncated", "Oversized", "BadMagic", "BadVersion", "UnknownKind",
                     "BadFragment", "BadMac", "Duplicate", "TooOld", "TooManySenders",
                     "FragmentMismatch", "Malformed", "WrongShape", "NonFinite",
                     "OutOfLimits", "Stale", "FromFuture", "UnknownRequest"],
}


def varint(n):
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def encode(kind, fields):
    out = bytearray()
    for name, ty in SCHEMA[kind]:
        v = fields[name]
        if ty == "u8":
            out.append(v)
        elif ty in ("u32", "u64"):
            out += varint(v)
        elif ty == "f32":
            out += struct.pack("<f", v)
        elif ty == "u32x18":
            # A fixed-length array: no count prefix, one varint per element.
            assert len(v) == 18, (name, len(v))
            out += b"".join(varint(x) for x in v)
        elif ty == "[f32]":
            out += varint(len(v)) + b"".join(struct.pack("<f", x) for x in v)
        elif ty.startswith("enum:"):
            out += varint(ENUMS[ty[5:]].index(v))
        elif ty.startswith("struct:"):
            out += encode(ty[7:], v)
    return bytes(out)


def datagrams(key, kind_byte, sender, counter, body):
    count = max(1, -(-len(body) // FRAG))
    out = []
    for i in range(count):
        payload = body[i * FRAG:(i + 1) * FRAG]
        header = struct.pack("<BBBBQBBH", 0x53, VERSION, kind_byte, sender, counter + i, i, count,
                             len(body))
        tag = hmac.new(key, header + payload, hashlib.sha256).digest()[:16]
        out.append((header + payload + tag).hex())
    return out


def main():
    path = sys.argv[1] if len(sys.argv) > 1 else os.path.join(
        os.path.dirname(__file__), "link_vectors.json")
    doc = json.load(open(path))
    assert doc["version"] == VERSION, doc["version"]
    key = bytes.fromhex(doc["key_hex"])
    for v in doc["vectors"]:
        body = encode(v["kind"], v["message"])
        assert body.hex() == v["body_hex"], (v["name"], body.hex(), v["body_hex"])
        got = datagrams(key, v["kind_byte"], v["sender"], v["counter"], body)
        assert got == v["datagrams_hex"], v["name"]
        print("ok", v["name"], len(got), "datagram(s)")
    print(f"{len(doc['vectors'])} passed, 0 failed")


if __name__ == "__main__":
    main()
