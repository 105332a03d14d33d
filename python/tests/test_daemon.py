"""The client against the real daemon: `seam run --can sim --method async-blend` on
loopback UDP, answered with smooth chunks for about 5 s; the RTT figures are printed."""

from __future__ import annotations

import unittest

import numpy as np

from seam_client import Client, Request, RunState, serve

from .daemon_harness import Daemon, OneDaemonCase, Robot, connect, quantile, robot_shape, sine_policy

DURATION_S = 7.0
# Chunks until 1 s before the end of --duration: the last one covers the plan past the
# stop, so the stop is the requested one and not an underrun already under way.
SERVE_S = DURATION_S - 1.0


def figures(name: str, values_us: list[float]) -> str:
    """``name: median X µs, p99 Y µs (n N)``."""
    return f"{name}: median {quantile(values_us, 0.5):.0f} µs, p99 {quantile(values_us, 0.99):.0f} µs, max {max(values_us):.0f} µs (n {len(values_us)})"


class ClosedLoop(OneDaemonCase):
    """Hello, clock sync, ~5 s of async-blend with a slow sine around the start position."""

    DURATION_S = DURATION_S  # the module's (SERVE_S is counted from it)
    EXTRA = ["--rt"]

    @classmethod
    def _run(cls, r: Robot, d: Daemon) -> None:
        cls.shape = robot_shape(r)
        client = Client(d.addr, d.key, shape=cls.shape, bind=("127.0.0.1", 0))
        cls.client = client
        cls.connect_ok = connect(client, d.port)
        cls.ages: list[int] = []
        cls.chunks: list[np.ndarray] = []
        sine = sine_policy(r)

        def policy(req: Request) -> np.ndarray:
            if req.age_us is not None:
                cls.ages.append(req.age_us)
            frames = sine(req)
            cls.chunks.append(frames)
            return frames

        n_connect = len(client.sync_log)
        cls.serve_stats = serve(client, policy, duration_s=SERVE_S, resync_interval_s=0.01)
        cls.rtts_connect = [s.rtt_us for s in list(client.sync_log)[:n_connect]]
        cls.rtts_serve = [s.rtt_us for s in list(client.sync_log)[n_connect:]]
        cls.status = client.latest_status
        cls.telemetry = client.latest_telemetry
        cls.telemetry_received = client.stats.telemetry_received
        cls.rejects = list(client.rejects)
        cls.summary = d.wait(timeout=DURATION_S + 30)
        # Status messages sent after the end of serving (the stop) are read now.
        client.poll(0.2)
        cls.final_status = client.latest_status
        client.close()

    def test_connect_and_sync(self) -> None:
        self.assertGreaterEqual(self.connect_ok, 24)
        self.assertEqual(self.client.peer_hello.shape(), self.shape.hello().shape())
        self.assertEqual(self.client.peer_hello.echo, self.client.nonce)
        self.assertEqual((self.client.stats.sessions, self.client.stats.sessions_lost), (1, 0))
        link = self.summary["link"]
        self.assertEqual((link["sessions"], link["hellos"], link["hellos_suppressed"]), (1, 1, 0), link)
        self.assertTrue(self.client.is_synced())

    def test_chunks_executed_none_rejected(self) -> None:
        st = self.status
        self.assertIsNotNone(st)
        # One request every s frames (0.4 s with the defaults).
        self.assertGreaterEqual(self.serve_stats.chunks_sent, int(0.8 * SERVE_S * self.robot.frame_hz / self.robot.s))
        self.assertEqual(self.serve_stats.policy_errors, 0)
        self.assertGreater(st.counters.chunks_executed, 0)
        self.assertEqual(self.rejects, [], [(r.reason.name, r.request_id) for r in self.rejects])
        self.assertEqual(st.counters.chunks_rejected, 0)
        self.assertEqual(sum(st.counters.dropped), 0, st.counters.dropped)
        c = self.summary["controller"]
        self.assertGreater(c["chunks_executed"], 0)
        self.assertEqual(c["chunks_rejected"], 0)
        # Every chunk sent was delivered by the link and offered to the scheduler.
        self.assertEqual(self.summary["link"]["chunks"], self.serve_stats.chunks_sent)
        self.assertEqual(c["chunks_received"], self.serve_stats.chunks_sent)
        self.assertEqual(c["chunks_executed"] + c["chunks_stale"], c["chunks_received"])
        self.assertEqual(sum(self.summary["link"]["refused"].values()), 0, self.summary["link"]["refused"])

    def test_telemetry_every_frame(self) -> None:
        # One Telemetry per frame period (100 ms) while serving.
        self.assertGreaterEqual(self.telemetry_received, int(0.8 * SERVE_S * 10))
        t = self.telemetry
        self.assertIsNotNone(t)
        self.assertGreater(t.d_est, 0)
        self.assertTrue(np.isfinite([t.d_median, t.d_p95, t.tracking_error_max]).all())
        self.assertGreater(t.d_median, 0.0)
        # The drives lag the moving command a little (a few servo periods of travel), in
        # each DoF's own unit: more than nothing, well under 5 % of the widest range.
        span = float(np.max(self.robot.upper - self.robot.lower))
        self.assertGreater(t.tracking_error_max, 0.0)
        self.assertLess(t.tracking_error_max, 0.05 * span)

    def test_status_reports_running(self) -> None:
        self.assertIn(self.status.state, (RunState.Running, RunState.Holding))
        self.assertGreater(self.summary["controller"]["running_ticks"], 0)

    def test_no_limit_violation(self) -> None:
        lim = self.summary["limits"]
        self.assertGreater(lim["samples"], 0)
        self.assertEqual(lim["violations"], 0, lim)
        self.assertTrue(self.summary["stop"]["at_rest"])

    def test_stop_is_the_requested_one(self) -> None:
        # The end of --duration asks for an orderly stop: at rest, holding with the drives
        # enabled, nothing latched, the e-stop never asserted.
        st, c = self.summary["stop"], self.summary["controller"]
        self.assertEqual(st["reason"], "duration")
        self.assertTrue(st["at_rest"], st)
        self.assertEqual(st["final_state"], "holding (Requested)", st)
        self.assertEqual((c["stops_requested"], c["estops"], c["faults"]), (1, 0, 0), c)
        self.assertIsNotNone(self.final_status)
        self.assertNotIn(self.final_status.state, (RunState.EStop, RunState.Fault))

    def test_report_round_trip_times(self) -> None:
        rtts = [float(x) for x in self.rtts_serve]
        self.assertGreater(len(rtts), 100)
        # The first request arrives while connect() waits for the Hello and is queued until
        # serve() starts: the client-side figures leave it out.
        wait = [float(x) for x in self.serve_stats.wait_us[1:]]
        policy = [float(x) for x in self.serve_stats.policy_us[1:]]
        ages = [float(x) for x in self.ages[1:]]
        t = self.summary["timing"]
        lines = [
            figures("time-sync RTT t4−t1 while serving (TimeSyncRequest sent → its reply read, loopback)", rtts),
            figures("time-sync RTT t4−t1 of connect() (32 back to back, daemon starting)", [float(x) for x in self.rtts_connect]),
            figures("request age at the client (controller t_obs → request read, controller clock via sync)", ages),
            figures("client queueing (request read → handed to the policy)", wait),
            figures("client policy + encode + send (handed to the policy → chunk sent)", policy),
            "daemon rtt_us (request sent → chunk complete at the daemon, first request included): "
            f"median {self.summary['rtt_us']['median']} µs, p99 {self.summary['rtt_us']['p99']} µs, n {self.summary['rtt_us']['count']}",
            f"daemon loop (SCHED_FIFO {self.summary['rt']['sched_fifo_priority']}): {t['periods']} periods, overruns {t['overruns']}, wake latency p99 {t['wake_latency_us']['p99']} µs, "
            f"period error p99 {t['period_error_us']['p99']} µs",
            f"controller: {self.summary['controller']['chunks_executed']} executed, {self.summary['controller']['chunks_stale']} stale, "
            f"delay median {self.summary['controller']['delay_median']} frames",
        ]
        print("\n" + "\n".join("  " + x for x in lines))
        self.assertGreater(self.summary["rtt_us"]["count"], 0)


if __name__ == "__main__":
    unittest.main()
