//! NTP-style clock synchronisation between this side ("local") and a peer ("remote").
//!
//! One exchange: the local side sends at `t1` (local clock), the peer receives at `t2` and
//! replies at `t3` (remote clock), the reply arrives at `t4` (local clock).
//! `offset = ((t2 − t1) + (t3 − t4)) / 2` (remote − local), `delay = (t4 − t1) − (t3 − t2)`.
//! The last `N` samples are kept; the `best` of them with the lowest delay (least
//! exposed to queueing asymmetry) are fitted by least squares, offset against local
//! time, which tracks the drift between the two oscillators.
//!
//! Limitation, inherent to two-way time transfer: a constant asymmetry between the two
//! directions' minimum delays biases the offset by half the asymmetry.

use seam_hal::Instant;

/// One clock-sync exchange, reduced.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Sample {
    /// Local time halfway between `t1` and `t4`.
    pub local_mid: Instant,
    /// Remote minus local clock, µs.
    pub offset_us: i64,
    /// Round-trip network delay (the peer's turnaround excluded), µs.
    pub delay_us: i64,
}

/// Why an exchange was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum SyncError {
    /// `t4` precedes `t1` or `t3` precedes `t2`.
    #[error("timestamps run backwards")]
    Backwards,
    /// The peer's turnaround exceeds the round trip: the timestamps are inconsistent.
    #[error("turnaround longer than the round trip")]
    NegativeDelay,
    /// A timestamp difference does not fit in 63 bits.
    #[error("timestamps out of range")]
    OutOfRange,
}

#[derive(Clone, Copy, Debug, PartialEq)]
struct Fit {
    t_ref: u64,
    offset_ref: f64,
    drift: f64,
}

/// Clock-sync state over a window of `N` samples.
#[derive(Clone, Debug)]
pub struct ClockSync<const N: usize> {
    samples: [Option<Sample>; N],
    next: usize,
    best: usize,
    fit: Option<Fit>,
}

fn round_f64(v: f64) -> Option<i64> {
    if !(-9.0e18..=9.0e18).contains(&v) {
        return None;
    }
    Some(if v >= 0.0 {
        (v + 0.5) as i64
    } else {
        (v - 0.5) as i64
    })
}

impl<const N: usize> ClockSync<N> {
    /// Keeps the last `N` samples and fits the `best` lowest-delay ones (at least 1, at
    /// most `N`).
    #[must_use]
    pub fn new(best: usize) -> Self {
        ClockSync {
            samples: [None; N],
            next: 0,
            best: best.clamp(1, N.max(1)),
            fit: None,
        }
    }

    /// Adds one exchange and refits.
    pub fn add_exchange(
        &mut self,
        t1: Instant,
        t2: u64,
        t3: u64,
        t4: Instant,
    ) -> Result<Sample, SyncError> {
        let (t1, t4) = (t1.as_micros(), t4.as_micros());
        let rtt = t4.checked_sub(t1).ok_or(SyncError::Backwards)?;
        let turnaround = t3.checked_sub(t2).ok_or(SyncError::Backwards)?;
        let delay = rtt
            .checked_sub(turnaround)
            .ok_or(SyncError::NegativeDelay)?;
        let offset2 = (i128::from(t2) - i128::from(t1)) + (i128::from(t3) - i128::from(t4));
        let offset_us = i64::try_from(offset2 / 2).map_err(|_| SyncError::OutOfRange)?;
        let delay_us = i64::try_from(delay).map_err(|_| SyncError::OutOfRange)?;
        let sample = Sample {
            local_mid: Instant::from_micros(t1 + rtt / 2),
            offset_us,
            delay_us,
        };
        if let Some(slot) = self.samples.get_mut(self.next) {
            *slot = Some(sample);
            self.next = (self.next + 1) % N.max(1);
        }
        self.refit();
        Ok(sample)
    }

    fn refit(&mut self) {
        // Pick the `best` lowest-delay samples (selection over a small fixed window).
        let mut chosen = [false; N];
        let mut picked = 0usize;
        while picked < self.best {
            let mut min: Option<(usize, i64)> = None;
            for (i, s) in self.samples.iter().enumerate() {
                if let (Some(s), Some(false)) = (s, chosen.get(i)) {
                    if min.is_none_or(|(_, d)| s.delay_us < d) {
                        min = Some((i, s.delay_us));
                    }
                }
            }
            let Some((i, _)) = min else { break };
            if let Some(c) = chosen.get_mut(i) {
                *c = true;
            }
            picked += 1;
        }
        let selected = || {
            self.samples
                .iter()
                .zip(chosen.iter())
                .filter_map(|(s, c)| if *c { *s } else { None })
        };
        let Some(newest) = selected().map(|s| s.local_mid.as_micros()).max() else {
            self.fit = None;
            return;
        };
        let n = picked as f64;
        let (mut sx, mut sy) = (0.0f64, 0.0f64);
        for s in selected() {
            sx += (s.local_mid.as_micros() as i64 - newest as i64) as f64;
            sy += s.offset_us as f64;
        }
        let (mx, my) = (sx / n, sy / n);
        let (mut sxx, mut sxy) = (0.0f64, 0.0f64);
        for s in selected() {
            let dx = (s.local_mid.as_micros() as i64 - newest as i64) as f64 - mx;
            let dy = s.offset_us as f64 - my;
            sxx += dx * dx;
            sxy += dx * dy;
        }
        // Fit a slope only with three points or more spread over at least a millisecond.
        let drift = if picked >= 3 && sxx > 1.0e6 * n {
            sxy / sxx
        } else {
            0.0
        };
        self.fit = Some(Fit {
            t_ref: newest,
            offset_ref: my - drift * mx,
            drift,
        });
    }

    /// `true` once at least one exchange was added.
    #[must_use]
    pub fn is_synced(&self) -> bool {
        self.fit.is_some()
    }

    /// Estimated drift of the remote clock against the local one, parts per million.
    #[must_use]
    pub fn drift_ppm(&self) -> Option<f64> {
        self.fit.map(|f| f.drift * 1.0e6)
    }

    /// Estimated remote − local offset at local time `local`, µs.
    #[must_use]
    pub fn offset_at(&self, local: Instant) -> Option<i64> {
        let f = self.fit?;
        let dx = (i128::from(local.as_micros()) - i128::from(f.t_ref)) as f64;
        round_f64(f.offset_ref + f.drift * dx)
    }

    /// The remote clock's reading at local time `local`.
    #[must_use]
    pub fn to_remote(&self, local: Instant) -> Option<u64> {
        let off = self.offset_at(local)?;
        u64::try_from(i128::from(local.as_micros()) + i128::from(off)).ok()
    }

    /// The local time at which the remote clock reads `remote_us`.
    #[must_use]
    pub fn to_local(&self, remote_us: u64) -> Option<Instant> {
        let f = self.fit?;
        // remote − t_ref = x + offset_ref + drift·x, with x = local − t_ref.
        let r = (i128::from(remote_us) - i128::from(f.t_ref)) as f64;
        let x = round_f64((r - f.offset_ref) / (1.0 + f.drift))?;
        u64::try_from(i128::from(f.t_ref) + i128::from(x))
            .ok()
            .map(Instant::from_micros)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn one_exchange_formulas() {
        let mut c: ClockSync<4> = ClockSync::new(2);
        // Remote is 1000 µs ahead; 100 µs each way; 50 µs turnaround.
        let s = c
            .add_exchange(
                Instant::from_micros(10_000),
                11_100,
                11_150,
                Instant::from_micros(10_250),
            )
            .unwrap();
        assert_eq!(s.offset_us, 1000);
        assert_eq!(s.delay_us, 200);
        assert_eq!(c.to_remote(Instant::from_micros(20_000)), Some(21_000));
        assert_eq!(c.to_local(21_000), Some(Instant::from_micros(20_000)));
        assert_eq!(
            c.add_exchange(Instant::from_micros(5), 0, 100, Instant::from_micros(50)),
            Err(SyncError::NegativeDelay)
        );
        assert_eq!(
            c.add_exchange(Instant::from_micros(5), 0, 1, Instant::from_micros(4)),
            Err(SyncError::Backwards)
        );
    }

    fn exp(rng: &mut ChaCha8Rng, mean: f64) -> f64 {
        -mean * (1.0 - rng.gen::<f64>()).ln()
    }

    /// Server 5 s ahead, running 100 ppm fast; 150 µs base delay each way plus exponential
    /// jitter of mean 300 µs up and 2 ms down; one exchange every 500 ms for 150 s, a
    /// 64-sample window (32 s) fitted over its 8 lowest-delay samples, judged after 40 s.
    fn simulate(seed: u64) -> (f64, f64, f64) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let remote = |local: f64| 5_000_000.0 + local * (1.0 + 100e-6);
        let mut sync: ClockSync<64> = ClockSync::new(8);
        let (mut max_err, mut sum_sq, mut n) = (0.0f64, 0.0f64, 0u32);
        for k in 0..300u64 {
            let t1 = 1_000_000.0 + k as f64 * 500_000.0;
            let up = 150.0 + exp(&mut rng, 300.0);
            let turn = 40.0 + exp(&mut rng, 20.0);
            let down = 150.0 + exp(&mut rng, 2000.0);
            let t2 = remote(t1 + up);
            let t3 = remote(t1 + up + turn);
            let t4 = t1 + up + turn + down;
            sync.add_exchange(
                Instant::from_micros(t1 as u64),
                t2 as u64,
                t3 as u64,
                Instant::from_micros(t4 as u64),
            )
            .unwrap();
            if k >= 80 {
                // Error now and 100 ms ahead (where a chunk's frames land).
                for probe in [t4, t4 + 100_000.0] {
                    let est = sync.to_remote(Instant::from_micros(probe as u64)).unwrap() as f64;
                    let err = est - remote((probe as u64) as f64);
                    max_err = max_err.max(err.abs());
                    sum_sq += err * err;
                    n += 1;
                    let back = sync.to_local(est as u64).unwrap().as_micros() as f64;
                    assert!((back - probe).abs() <= 2.0, "round trip {back} vs {probe}");
                }
            }
        }
        (
            max_err,
            (sum_sq / f64::from(n)).sqrt(),
            sync.drift_ppm().unwrap(),
        )
    }

    #[test]
    fn converges_under_offset_drift_and_asymmetric_jitter() {
        for seed in [1u64, 2, 3] {
            let (max_err, rms, ppm) = simulate(seed);
            println!(
                "timesync seed {seed}: max offset error {max_err:.1} us, rms {rms:.1} us, drift {ppm:.2} ppm"
            );
            assert!(max_err <= 500.0, "max error {max_err} us");
            assert!((ppm - 100.0).abs() < 10.0, "drift {ppm} ppm");
        }
    }
}
