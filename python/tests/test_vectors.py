"""The golden vectors: the four derived keys, and every vector decodes (under its named key
only) to its JSON fields and re-encodes byte for byte."""

from __future__ import annotations

import unittest

import numpy as np

from seam_client import (
    Chunk, DropReason, Hello, InferenceRequest, Kind, LinkError, Method, Reject, RejectReason,
    RunState, Status, StatusCounters, Telemetry, TimeSyncReply, TimeSyncRequest, decode_body,
    encode_datagrams,
)
from seam_client.constants import NO_SESSION, VERSION
from seam_client.header import Header
from seam_client.mac import hkdf
from seam_client.session import Role, SessionKeys, hello_key, session_key

from .support import KEY, NC, NP, load_vectors, receiver


def role_of(sender: int) -> Role:
    """The golden vectors' sender ids: the controller 0, the policy 1."""
    return Role.CONTROLLER if sender == 0 else Role.POLICY


def from_json(kind: str, m: dict):
    """The message described by a vector's JSON fields, built independently of decoding."""
    f32 = lambda xs: np.asarray(xs, np.float32)  # noqa: E731
    if kind == "Hello":
        return Hello(
            m["protocol_version"], m["dof"], m["h"], m["s"], m["frame_period_us"], m["servo_period_us"],
            bytes(m["nonce"]), bytes(m["echo"]),
        )
    if kind == "InferenceRequest":
        return InferenceRequest(
            m["request_id"], m["t_obs_us"], m["d_est"], m["s"], m["h"], Method[m["method"]],
            f32(m["state"]), f32(m["plan"]), f32(m["weights"]),
        )
    if kind == "Chunk":
        return Chunk(m["request_id"], m["t_obs_us"], m["dof"], m["h"], f32(m["frames"]), m["flags"])
    if kind == "TimeSyncRequest":
        return TimeSyncRequest(m["t1_us"])
    if kind == "TimeSyncReply":
        return TimeSyncReply(m["t1_us"], m["t2_us"], m["t3_us"])
    if kind == "Status":
        return Status(RunState[m["state"]], m["t_us"], StatusCounters(**m["counters"]))
    if kind == "Telemetry":
        return Telemetry(m["t_us"], m["d_est"], m["d_median"], m["d_p95"], m["tracking_error_max"], m["servo_overruns"])
    if kind == "Reject":
        return Reject(RejectReason[m["reason"]], m["counter"], m["request_id"])
    raise AssertionError(f"unknown kind {kind}")


class GoldenVectors(unittest.TestCase):
    @classmethod
    def setUpClass(cls) -> None:
        cls.doc = load_vectors()
        cls.key = bytes.fromhex(cls.doc["key_hex"])
        np_, nc = bytes.fromhex(cls.doc["policy_nonce_hex"]), bytes.fromhex(cls.doc["controller_nonce_hex"])
        cls.keys = {
            "hello_c2p": hello_key(cls.key, Role.CONTROLLER),
            "hello_p2c": hello_key(cls.key, Role.POLICY),
            "session_c2p": session_key(cls.key, Role.CONTROLLER, np_, nc),
            "session_p2c": session_key(cls.key, Role.POLICY, np_, nc),
        }

    def test_key_nonces_and_version(self) -> None:
        self.assertEqual(self.key, KEY)
        self.assertEqual((self.doc["policy_nonce_hex"], self.doc["controller_nonce_hex"]), (NP.hex(), NC.hex()))
        self.assertEqual(self.doc["version"], VERSION)
        self.assertEqual(VERSION, 4)
        self.assertEqual(self.doc["max_datagram"], 1472)

    def test_derived_keys(self) -> None:
        self.assertEqual({k: v.hex() for k, v in self.keys.items()}, self.doc["derived_keys_hex"])
        # Section 4 in full: HKDF-SHA256 of the link key with the labels and salts of its table.
        self.assertEqual(self.keys["hello_c2p"], hkdf(KEY, bytes(32), b"seam v3 hello c2p"))  # empty salt = 32 zeros
        self.assertEqual(self.keys["session_p2c"], hkdf(KEY, NP + NC, b"seam v3 data p2c"))
        self.assertEqual(len(set(self.keys.values()) | {KEY}), 5, "every key differs, and none is the link key")
        policy = SessionKeys.derive(KEY, Role.POLICY, NP, NC)
        controller = SessionKeys.derive(KEY, Role.CONTROLLER, NP, NC)
        self.assertEqual((policy.tx, policy.rx), (controller.rx, controller.tx))
        self.assertEqual(policy.tx, self.keys["session_p2c"])

    def test_every_vector_names_its_direction_key(self) -> None:
        for v in self.doc["vectors"]:
            with self.subTest(v["name"]):
                prefix = "hello_" if v["kind"] == "Hello" else "session_"
                self.assertEqual(v["key"], prefix + role_of(v["sender"]).value)
                if v["kind"] == "Hello":
                    self.assertEqual(v["counter"], 0)

    def test_every_kind_is_covered(self) -> None:
        kinds = {v["kind_byte"] for v in self.doc["vectors"]}
        self.assertEqual(kinds, {k.value for k in Kind})
        self.assertTrue(any(len(v["datagrams_hex"]) > 1 for v in self.doc["vectors"]))

    def test_decode_then_reencode_byte_identical(self) -> None:
        for v in self.doc["vectors"]:
            with self.subTest(v["name"]):
                cfg = v["config"]
                r = receiver(cfg["dof"], cfg["h"], peer=role_of(v["sender"]))
                got = None
                datagrams = [bytes.fromhex(d) for d in v["datagrams_hex"]]
                for i, d in enumerate(datagrams):
                    got = r.receive(1_000 + i, d)
                    if i < len(datagrams) - 1:
                        self.assertIsNone(got)
                self.assertIsNotNone(got)
                assert got is not None
                self.assertEqual(got.header.kind, v["kind_byte"])
                self.assertEqual(got.header.sender, v["sender"])
                self.assertEqual(got.message, from_json(v["kind"], v["message"]))
                self.assertEqual(got.message.encode().hex(), v["body_hex"])
                again = encode_datagrams(self.keys[v["key"]], got.message, v["sender"], v["counter"])
                self.assertEqual([d.hex() for d in again], v["datagrams_hex"])
                self.assertEqual(r.counters.messages, 1)
                self.assertEqual(r.counters.total_dropped(), 0)

    def test_encode_from_fields(self) -> None:
        for v in self.doc["vectors"]:
            with self.subTest(v["name"]):
                msg = from_json(v["kind"], v["message"])
                self.assertEqual(msg.encode().hex(), v["body_hex"])
                self.assertEqual(decode_body(Kind(v["kind_byte"]), bytes.fromhex(v["body_hex"])), msg)
                out = encode_datagrams(self.keys[v["key"]], msg, v["sender"], v["counter"])
                self.assertEqual([d.hex() for d in out], v["datagrams_hex"])

    def test_no_vector_verifies_under_another_key(self) -> None:
        for v in self.doc["vectors"]:
            with self.subTest(v["name"]):
                cfg = v["config"]
                d = bytes.fromhex(v["datagrams_hex"][0])
                # The other direction: a vector reflected back to its sender fails the MAC.
                r = receiver(cfg["dof"], cfg["h"], peer=role_of(v["sender"]).peer)
                with self.assertRaises(LinkError) as cm:
                    r.receive(0, d)
                self.assertEqual(cm.exception.reason, DropReason.BadMac)
                for name, k in list(self.keys.items()) + [("link", KEY)]:
                    if name != v["key"]:
                        self.assertNotEqual(encode_datagrams(k, from_json(v["kind"], v["message"]), v["sender"], v["counter"])[0], d)

    def test_headers_of_vectors(self) -> None:
        for v in self.doc["vectors"]:
            with self.subTest(v["name"]):
                body_len = len(v["body_hex"]) // 2
                for i, d in enumerate(v["datagrams_hex"]):
                    h = Header.parse(bytes.fromhex(d))
                    self.assertEqual((h.counter, h.fragment_index, h.body_len), (v["counter"] + i, i, body_len))
                    self.assertEqual(h.emit().hex(), d[:32])

    def test_fragmented_vector_in_reverse_order(self) -> None:
        v = next(v for v in self.doc["vectors"] if len(v["datagrams_hex"]) > 1)
        r = receiver(v["config"]["dof"], v["config"]["h"], peer=role_of(v["sender"]))
        datagrams = [bytes.fromhex(d) for d in reversed(v["datagrams_hex"])]
        self.assertIsNone(r.receive(0, datagrams[0]))
        got = r.receive(10, datagrams[1])
        assert got is not None
        self.assertEqual(got.message.encode().hex(), v["body_hex"])
        self.assertEqual([len(d) for d in reversed(datagrams)], [1472, 522])
        frames = got.message.frames_2d()
        j, i = np.meshgrid(np.arange(24), np.arange(20), indexing="ij")
        np.testing.assert_array_equal(frames, ((j - i) / 16).astype(np.float32))

    def test_annotated_hello_bytes(self) -> None:
        v = next(v for v in self.doc["vectors"] if v["name"] == "hello")
        d = bytes.fromhex(v["datagrams_hex"][0])
        # docs/protocol.md section 12, the annotated Hello (policy, sender 1, counter 0).
        self.assertEqual(d[:4], bytes([0x53, 4, 1, 1]))
        self.assertEqual(d[4:16], bytes.fromhex("0000000000000000 00012900"))
        self.assertEqual(d[16:25], bytes.fromhex("04020401a08d06a01f"))
        self.assertEqual((d[25:41], d[41:57]), (NP, NO_SESSION))
        self.assertEqual(d[57:].hex(), "67a341ff0e1d01d48f6ff965d876f370")

    def test_controller_hellos(self) -> None:
        answer = next(v for v in self.doc["vectors"] if v["name"] == "hello_answer")
        refused = next(v for v in self.doc["vectors"] if v["name"] == "hello_refused")
        a = from_json("Hello", answer["message"])
        r = from_json("Hello", refused["message"])
        self.assertEqual((a.nonce, a.echo), (NC, NP))
        self.assertEqual((r.nonce, r.echo, r.s), (NO_SESSION, NP, 2))

if __name__ == "__main__":
    unittest.main()
