//! Weight schedules over the overlap of a new chunk (DESIGN.md section 2).
//!
//! Over a chunk of `h` frames, `start = d_est`, `end = h − s`, and `start = min(start, end)`.
//! Frame `i` of the new chunk gets the weight of the prior plan at that frame: 1 keeps the
//! committed plan, 0 takes the new chunk.

use core::fmt;

/// How the prior plan's weight falls off over the new chunk's overlap.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum WeightSchedule {
    /// 1 over the whole overlap (`i < end`), 0 beyond.
    Ones,
    /// Hard mask, as `train` uses: 1 in the delay region (`i < start`), 0 beyond.
    Step,
    /// 1 in the delay region, then a linear ramp down to 0 at `end`.
    #[default]
    Linear,
    /// The RTC schedule: `c = linear(i)`, `w = c·(e^c − 1)/(e − 1)`.
    Exp,
}

impl WeightSchedule {
    /// The weight of frame `i` in a chunk of `h` frames with execution horizon `s` and
    /// planned delay `d_est` (frames). Frames at or beyond `h` get 0.
    #[must_use]
    pub fn weight(self, i: usize, h: usize, s: usize, d_est: usize) -> f64 {
        let end = h.saturating_sub(s);
        let start = d_est.min(end);
        if i >= end {
            return 0.0;
        }
        match self {
            WeightSchedule::Ones => 1.0,
            WeightSchedule::Step => {
                if i < start {
                    1.0
                } else {
                    0.0
                }
            }
            WeightSchedule::Linear => linear(i, start, end),
            WeightSchedule::Exp => {
                let c = linear(i, start, end);
                c * (c.exp() - 1.0) / (core::f64::consts::E - 1.0)
            }
        }
    }

    /// The weights of all `h` frames, see [`weights`].
    #[must_use]
    pub fn weights(self, h: usize, s: usize, d_est: usize) -> Vec<f64> {
        weights(self, h, s, d_est)
    }
}

/// `clip((start − 1 − i)/(end − start + 1) + 1, 0, 1)`, valid for `start ≤ end`, `i < end`.
fn linear(i: usize, start: usize, end: usize) -> f64 {
    let num = start as f64 - 1.0 - i as f64;
    let den = (end - start) as f64 + 1.0;
    (num / den + 1.0).clamp(0.0, 1.0)
}

/// The weight vector (length `h`) of `schedule` for execution horizon `s` and planned delay
/// `d_est`, exactly per DESIGN.md section 2.
///
/// Compute it once per `(h, s, d_est, schedule)`, not per denoising step or servo tick.
#[must_use]
pub fn weights(schedule: WeightSchedule, h: usize, s: usize, d_est: usize) -> Vec<f64> {
    (0..h).map(|i| schedule.weight(i, h, s, d_est)).collect()
}

/// A schedule name that [`WeightSchedule::from_str`](core::str::FromStr) does not know.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct UnknownSchedule;

impl fmt::Display for UnknownSchedule {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("unknown weight schedule (expected ones, step, linear or exp)")
    }
}

impl core::error::Error for UnknownSchedule {}

impl core::str::FromStr for WeightSchedule {
    type Err = UnknownSchedule;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "ones" => Ok(WeightSchedule::Ones),
            "step" => Ok(WeightSchedule::Step),
            "linear" => Ok(WeightSchedule::Linear),
            "exp" => Ok(WeightSchedule::Exp),
            _ => Err(UnknownSchedule),
        }
    }
}

impl fmt::Display for WeightSchedule {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            WeightSchedule::Ones => "ones",
            WeightSchedule::Step => "step",
            WeightSchedule::Linear => "linear",
            WeightSchedule::Exp => "exp",
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn assert_close(got: &[f64], want: &[f64]) {
        assert_eq!(got.len(), want.len());
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!((g - w).abs() < 1e-12, "frame {i}: got {g}, want {w}");
        }
    }

    #[test]
    fn linear_worked_example() {
        // start = 2, end = 6, H = 10 → s = 4.
        let w = weights(WeightSchedule::Linear, 10, 4, 2);
        assert_close(&w, &[1.0, 1.0, 0.8, 0.6, 0.4, 0.2, 0.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn ones_and_step() {
        assert_close(
            &weights(WeightSchedule::Ones, 10, 4, 2),
            &[1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0],
        );
        assert_close(
            &weights(WeightSchedule::Step, 10, 4, 2),
            &[1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        );
    }

    #[test]
    fn exp_follows_formula() {
        let e = core::f64::consts::E;
        let f = |c: f64| c * (c.exp() - 1.0) / (e - 1.0);
        let w = weights(WeightSchedule::Exp, 10, 4, 2);
        let want = [1.0, 1.0, f(0.8), f(0.6), f(0.4), f(0.2), 0.0, 0.0, 0.0, 0.0];
        assert_close(&w, &want);
        assert!((w[2] - 0.8 * (0.8f64.exp() - 1.0) / (e - 1.0)).abs() < 1e-15);
    }

    #[test]
    fn paper_defaults() {
        // H = 24, s = 4, d_est = 8: end = 20, ramp over frames 8..20 with 13 steps.
        let w = weights(WeightSchedule::Linear, 24, 4, 8);
        assert_eq!(w.len(), 24);
        assert!(w[..8].iter().all(|&x| x == 1.0));
        assert!((w[8] - 12.0 / 13.0).abs() < 1e-12);
        assert!((w[19] - 1.0 / 13.0).abs() < 1e-12);
        assert!(w[20..].iter().all(|&x| x == 0.0));
        let step = weights(WeightSchedule::Step, 24, 4, 8);
        assert_eq!(step.iter().filter(|&&x| x == 1.0).count(), 8);
    }

    #[test]
    fn start_clamped_to_end() {
        // d_est = 9 > end = 6: start = 6, the whole overlap is delay region.
        assert_close(
            &weights(WeightSchedule::Linear, 10, 4, 9),
            &[1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0],
        );
        assert_close(
            &weights(WeightSchedule::Step, 10, 4, 9),
            &[1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0],
        );
        // s > h: no overlap at all.
        assert_close(&weights(WeightSchedule::Ones, 3, 5, 1), &[0.0, 0.0, 0.0]);
    }

    #[test]
    fn zero_delay_linear() {
        // start = 0, end = 4: (−1 − i)/5 + 1.
        assert_close(
            &weights(WeightSchedule::Linear, 6, 2, 0),
            &[0.8, 0.6, 0.4, 0.2, 0.0, 0.0],
        );
    }

    #[test]
    fn parse_round_trip() {
        for s in [
            WeightSchedule::Ones,
            WeightSchedule::Step,
            WeightSchedule::Linear,
            WeightSchedule::Exp,
        ] {
            assert_eq!(s.to_string().parse::<WeightSchedule>(), Ok(s));
        }
        assert_eq!("cubic".parse::<WeightSchedule>(), Err(UnknownSchedule));
    }
}
