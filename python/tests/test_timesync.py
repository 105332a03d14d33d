"""Clock sync: the formulas of one exchange and convergence under offset, drift and jitter."""

from __future__ import annotations

import math
import random
import unittest

from seam_client import ClockSync
from seam_client.timesync import SyncError


class OneExchange(unittest.TestCase):
    def test_formulas(self) -> None:
        c = ClockSync(4, 2)
        # Remote 1000 µs ahead; 100 µs each way; 50 µs turnaround.
        s = c.add_exchange(10_000, 11_100, 11_150, 10_250)
        self.assertEqual((s.offset_us, s.delay_us, s.rtt_us), (1000, 200, 250))
        self.assertEqual(c.to_remote(20_000), 21_000)
        self.assertEqual(c.to_local(21_000), 20_000)
        with self.assertRaises(SyncError):
            c.add_exchange(5, 0, 100, 50)  # turnaround longer than the round trip
        with self.assertRaises(SyncError):
            c.add_exchange(5, 0, 1, 4)  # t4 before t1

    def test_offset_truncates_toward_zero(self) -> None:
        c = ClockSync()
        self.assertEqual(c.add_exchange(0, 0, 0, 1).offset_us, 0)  # −1/2 → 0, not −1
        self.assertEqual(c.add_exchange(0, 100, 100, 1).offset_us, 99)  # 199/2 → 99

    def test_lowest_delay_samples_win(self) -> None:
        c = ClockSync(64, 1)
        c.add_exchange(0, 10_500, 10_500, 2_000)  # delay 2000, offset 9,500
        c.add_exchange(5_000, 15_050, 15_050, 5_100)  # delay 100, offset 10,000
        c.add_exchange(9_000, 22_000, 22_000, 9_300)  # delay 300, offset 12,850
        self.assertEqual(c.offset_at(10_000), 10_000)
        self.assertEqual([s.delay_us for s in c.samples], [2000, 100, 300])
        c2 = ClockSync(64, 2)  # the two best, fewer than 3 points: mean offset, no drift
        for t1, t2, t4 in ((0, 10_500, 2_000), (5_000, 15_050, 5_100), (9_000, 22_000, 9_300)):
            c2.add_exchange(t1, t2, t2, t4)
        self.assertEqual(c2.offset_at(0), (10_000 + 12_850) // 2)
        self.assertEqual(c2.drift_ppm(), 0.0)

    def test_unsynced(self) -> None:
        c = ClockSync()
        self.assertFalse(c.is_synced())
        self.assertIsNone(c.to_remote(5))
        self.assertIsNone(c.drift_ppm())


class Burst(unittest.TestCase):
    def test_burst_with_one_jittery_sample_fits_no_slope(self) -> None:
        # Five exchanges within 4 ms, one with 2.5 ms of asymmetric delay: no drift is fitted
        # from so short a baseline, so extrapolating 1 s ahead stays near the true offset.
        c = ClockSync()
        for t1, off, up, down in ((0, 5_000_000, 100, 100), (500, 5_000_000, 100, 100),
                                  (2_000, 5_000_000, 2_600, 100), (3_500, 5_000_000, 100, 100),
                                  (4_000, 5_000_000, 90, 100)):
            t2 = t1 + up + off
            c.add_exchange(t1, t2, t2, t1 + up + down)
        self.assertEqual(c.drift_ppm(), 0.0)
        self.assertLess(abs(c.offset_at(1_000_000) - 5_000_000), 400)

    def test_implausible_slope_refused(self) -> None:
        c = ClockSync(max_drift_ppm=1000)
        for k in range(10):  # 1% drift: 10,000 ppm
            t1 = k * 1_000_000
            t2 = t1 + 5_000_000 + k * 10_000
            c.add_exchange(t1, t2, t2, t1)
        self.assertEqual(c.drift_ppm(), 0.0)


class Convergence(unittest.TestCase):
    """The reference's scenario: remote 5 s ahead and 100 ppm fast; 150 µs base delay
    each way, exponential jitter of mean 300 µs up and 2 ms down; an exchange every
    500 ms for 150 s; judged after 40 s."""

    def simulate(self, seed: int) -> tuple[float, float, float]:
        rng = random.Random(seed)
        remote = lambda local: 5_000_000.0 + local * (1.0 + 100e-6)  # noqa: E731
        sync = ClockSync(64, 8)
        max_err, sq, n = 0.0, 0.0, 0
        for k in range(300):
            t1 = 1_000_000.0 + k * 500_000.0
            up = 150.0 + rng.expovariate(1 / 300)
            turn = 40.0 + rng.expovariate(1 / 20)
            down = 150.0 + rng.expovariate(1 / 2000)
            t2, t3 = remote(t1 + up), remote(t1 + up + turn)
            t4 = t1 + up + turn + down
            sync.add_exchange(int(t1), int(t2), int(t3), int(t4))
            if k >= 80:
                for probe in (t4, t4 + 100_000):
                    est = sync.to_remote(int(probe))
                    err = est - remote(float(int(probe)))
                    max_err = max(max_err, abs(err))
                    sq += err * err
                    n += 1
                    self.assertLessEqual(abs(sync.to_local(est) - int(probe)), 2)
        return max_err, math.sqrt(sq / n), sync.drift_ppm()

    def test_converges(self) -> None:
        for seed in (1, 2, 3):
            max_err, rms, ppm = self.simulate(seed)
            self.assertLessEqual(max_err, 500.0, f"seed {seed}: max error {max_err:.1f} µs")
            self.assertLess(abs(ppm - 100.0), 10.0, f"seed {seed}: drift {ppm:.2f} ppm")
            self.assertLess(rms, 200.0)


if __name__ == "__main__":
    unittest.main()
