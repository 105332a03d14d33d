#!/usr/bin/env python3
"""Independent check of link_vectors.json against docs/protocol.md, standard library only.

Derives the four keys of section 4 from the link key and the session's nonces with
HKDF-SHA256 (written out with HMAC, RFC 5869), checks them against ``derived_keys_hex``,
re-encodes every message from its JSON fields with a from-scratch postcard encoder,
rebuilds header, fragments and HMAC-SHA256/16 under the vector's named key, and compares
with the golden datagrams.
Usage: python3 check_vectors.py [path/to/link_vectors.json]
"""
import hashlib
import hmac
import json
import os
import struct
import sys

VERSION = 4
CHUNK_KNOWN_FLAGS = 0x01  # bit 0 DIVERGED; bits 1-7 reserved (section 8, Chunk)
NONCE_LEN = 16
MAX_DATAGRAM = 1472
FRAG = MAX_DATAGRAM - 32  # body bytes per fragment

# Field order and types of every body (docs/protocol.md, section "Bodies").
SCHEMA = {
    "Hello": [("protocol_version", "u8"), ("dof", "u8"), ("h", "u8"), ("s", "u8"),
              ("frame_period_us", "u32"), ("servo_period_us", "u32"),
              ("nonce", "u8x16"), ("echo", "u8x16")],
    "InferenceRequest": [("request_id", "u32"), ("t_obs_us", "u64"), ("d_est", "u8"),
                         ("s", "u8"), ("h", "u8"), ("method", "enum:Method"),
                         ("state", "[f32]"), ("plan", "[f32]"), ("weights", "[f32]")],
    "Chunk": [("request_id", "u32"), ("t_obs_us", "u64"), ("dof", "u8"), ("h", "u8"),
              ("flags", "u8"), ("frames", "[f32]")],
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
    """Unsigned LEB128: seven bits a byte, the lowest first, the top bit set on all but the last."""
    out = bytearray()
    while n > 0x7F:
        out.append(0x80 | (n & 0x7F))
        n >>= 7
    out.append(n)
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
        elif ty == "u8x16":
            # A fixed-length byte array: no count prefix, one raw byte per element.
            assert len(v) == NONCE_LEN, (name, len(v))
            out += bytes(v)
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


def hkdf(link_key, salt, info):
    """HKDF-SHA256 with one 32-byte output block: PRK = HMAC(salt, K), OKM = HMAC(PRK, info ‖ 1)."""
    prk = hmac.new(salt, link_key, hashlib.sha256).digest()
    return hmac.new(prk, info + b"\x01", hashlib.sha256).digest()


def derived_keys(link_key, policy_nonce, controller_nonce):
    """The four keys of section 4, by the names the vectors use."""
    salt = policy_nonce + controller_nonce
    return {
        "hello_c2p": hkdf(link_key, b"", b"seam v3 hello c2p"),
        "hello_p2c": hkdf(link_key, b"", b"seam v3 hello p2c"),
        "session_c2p": hkdf(link_key, salt, b"seam v3 data c2p"),
        "session_p2c": hkdf(link_key, salt, b"seam v3 data p2c"),
    }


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
    link_key = bytes.fromhex(doc["key_hex"])
    policy_nonce = bytes.fromhex(doc["policy_nonce_hex"])
    controller_nonce = bytes.fromhex(doc["controller_nonce_hex"])
    assert len(link_key) == 32 and len(policy_nonce) == len(controller_nonce) == NONCE_LEN
    keys = derived_keys(link_key, policy_nonce, controller_nonce)
    want = {name: bytes.fromhex(h) for name, h in doc["derived_keys_hex"].items()}
    assert set(want) == set(keys), sorted(want)
    for name, k in sorted(keys.items()):
        assert k == want[name], (name, k.hex(), want[name].hex())
        assert k != link_key, name  # no datagram is authenticated with the link key itself
        print("ok key", name, k.hex())
    assert len(set(keys.values())) == 4, "the four keys differ"
    for v in doc["vectors"]:
        body = encode(v["kind"], v["message"])
        if v["kind"] == "Chunk":
            assert v["message"]["flags"] & ~CHUNK_KNOWN_FLAGS == 0, (v["name"], "reserved flag")
        assert body.hex() == v["body_hex"], (v["name"], body.hex(), v["body_hex"])
        # A Hello under the hello key of its direction with counter 0, every other kind
        # under the session key of its direction (section 4; sender 0 is the controller).
        direction = "c2p" if v["sender"] == 0 else "p2c"
        expected_key = ("hello_" if v["kind"] == "Hello" else "session_") + direction
        assert v["key"] == expected_key, (v["name"], v["key"], expected_key)
        if v["kind"] == "Hello":
            assert v["counter"] == 0, (v["name"], v["counter"])
        got = datagrams(keys[v["key"]], v["kind_byte"], v["sender"], v["counter"], body)
        assert got == v["datagrams_hex"], v["name"]
        # Under any other of the four keys (or the link key) the MAC differs.
        for other, k in list(keys.items()) + [("link", link_key)]:
            if other != v["key"]:
                wrong = datagrams(k, v["kind_byte"], v["sender"], v["counter"], body)
                assert all(a[-32:] != b[-32:] for a, b in zip(wrong, v["datagrams_hex"])), (v["name"], other)
        print("ok", v["name"], "under", v["key"], len(got), "datagram(s)")
    print(f"{len(doc['vectors'])} passed, 0 failed")


if __name__ == "__main__":
    main()
