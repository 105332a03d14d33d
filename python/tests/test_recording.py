"""A recording of ``seam sim --record``, read with the ``mcap`` package (an independent
reader of the format): every channel present, JSON messages that match their schemas'
fields, and counts that agree with each other."""

from __future__ import annotations

import json
import subprocess
import tempfile
import unittest
from collections import Counter
from pathlib import Path

from .daemon_harness import seam_bin

CHANNELS = ["/seam/io", "/can/rx", "/can/tx", "/link/rx", "/link/tx", "/seam/chunk", "/seam/tick"]


class Recording(unittest.TestCase):
    @classmethod
    def setUpClass(cls) -> None:
        try:
            from mcap.reader import make_reader
        except ImportError as e:  # run_tests.sh installs it
            raise AssertionError("the mcap package is missing (pip install mcap)") from e
        binary = seam_bin()
        cls.tmp = tempfile.TemporaryDirectory()
        path = Path(cls.tmp.name) / "sim.mcap"
        subprocess.run(
            [binary, "sim", "--method", "async-blend", "--seconds", "4", "--seed", "3", "--record", str(path)],
            check=True,
            capture_output=True,
            timeout=120,
        )
        cls.replay = subprocess.run([binary, "replay", str(path)], capture_output=True, text=True, timeout=120)
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            cls.metadata = {m.name: m.metadata for m in reader.iter_metadata()}
            cls.messages = {}
            cls.schemas = {}
            for schema, channel, message in reader.iter_messages():
                cls.messages.setdefault(channel.topic, []).append(message)
                if schema is not None and schema.encoding == "jsonschema":
                    cls.schemas[channel.topic] = json.loads(schema.data)
            cls.statistics = summary.statistics

    @classmethod
    def tearDownClass(cls) -> None:
        cls.tmp.cleanup()

    def json(self, topic: str) -> list[dict]:
        return [json.loads(m.data) for m in self.messages[topic]]

    def test_every_channel_is_there_with_its_schema(self) -> None:
        for topic in CHANNELS:
            self.assertIn(topic, self.messages, topic)
            self.assertGreater(len(self.messages[topic]), 0, topic)
        for topic in CHANNELS[1:]:
            props = set(self.schemas[topic]["properties"])
            for record in self.json(topic)[:50]:
                self.assertEqual(set(record), props, topic)
        self.assertEqual(self.statistics.message_count, sum(len(v) for v in self.messages.values()))

    def test_the_description_names_the_session(self) -> None:
        d = json.loads(self.metadata["seam"]["description"])
        self.assertEqual(d["method"], "async-blend")
        self.assertEqual(d["key"], "sim:3")
        self.assertIn("servo_hz = 250", d["config_toml"])
        self.assertGreater(len(d["entropy"]), 0)

    def test_counts_agree(self) -> None:
        ticks = self.json("/seam/tick")
        period_us = 4000
        # One tick per servo period, in order, and at least the 4 s asked for.
        times = [t["t_us"] for t in ticks]
        self.assertTrue(all(b - a == period_us for a, b in zip(times, times[1:])))
        self.assertGreaterEqual(len(ticks), 4 * 250)
        # A tape message per node call: every period, and the operator's stop at the end.
        self.assertGreaterEqual(len(self.messages["/seam/io"]), len(ticks))
        # Every chunk the scheduler executed was recorded as accepted.
        chunks = self.json("/seam/chunk")
        accepted = sum(1 for c in chunks if c["accepted"])
        self.assertEqual(accepted, ticks[-1]["chunks_executed"])
        self.assertGreaterEqual(accepted, 4)
        # Every received chunk is a datagram on /link/rx that said it was a chunk.
        kinds = Counter(d["kind"] for d in self.json("/link/rx"))
        self.assertGreaterEqual(kinds["Chunk"], len(chunks))
        # One SYNC per bus per period once the drives are running.
        syncs = Counter(f["bus"] for f in self.json("/can/tx") if f["id"] == 0x80)
        for bus in range(3):
            self.assertGreaterEqual(syncs[bus], len(ticks) // 2, bus)
        for f in self.json("/can/tx")[:500]:
            self.assertEqual(len(f["data"]), 2 * f["dlc"])
        # The dimensions are the robot's.
        self.assertEqual(len(ticks[-1]["command"]), 20)

    def test_the_recording_replays_identically(self) -> None:
        self.assertEqual(self.replay.returncode, 0, self.replay.stderr)
        self.assertIn("identical", self.replay.stdout)


if __name__ == "__main__":
    unittest.main()
