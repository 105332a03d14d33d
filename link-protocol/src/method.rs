//! The six methods and the weight schedules of the committed plan (docs/design.md §2).
//!
//! One definition for the controller, the link and the policy: the controller switches and
//! blends by [`Method`], the request carries it, and the policy denoises by it. A weight is
//! the share of the *prior* plan at a frame of the new chunk: 1 keeps the committed plan, 0
//! takes the new chunk.

use core::fmt;
use serde::{Deserialize, Serialize};

/// How the policy and the controller reconcile consecutive chunks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Method {
    /// Execute, hold the last action while inference runs, switch at frame 0.
    Sync,
    /// Switch at the measured frame k, no blending.
    Async,
    /// Switch at k and blend over the overlap on the controller.
    AsyncBlend,
    /// Blend with the committed plan at every denoising step (policy side).
    Simple,
    /// Guided diffusion toward the committed plan (real-time chunking, policy side).
    Infer,
    /// Prefix-conditioned model: the delay region is fixed to the committed plan.
    Train,
}

impl Method {
    /// All six, in the study's order.
    pub const ALL: [Method; 6] = [
        Method::Sync,
        Method::Async,
        Method::AsyncBlend,
        Method::Simple,
        Method::Infer,
        Method::Train,
    ];

    /// The name on the command line (`async-blend`).
    #[must_use]
    pub const fn as_str(self) -> &'static str {
        match self {
            Method::Sync => "sync",
            Method::Async => "async",
            Method::AsyncBlend => "async-blend",
            Method::Simple => "simple",
            Method::Infer => "infer",
            Method::Train => "train",
        }
    }

    /// Parses a command-line name.
    #[must_use]
    pub fn from_name(s: &str) -> Option<Method> {
        Method::ALL.into_iter().find(|m| m.as_str() == s)
    }

    /// `true` for every method that switches at the frame its chunk's observation time
    /// gives (all but `sync`, which starts each chunk at frame 0).
    #[must_use]
    pub const fn is_aligned(self) -> bool {
        !matches!(self, Method::Sync)
    }

    /// The schedule of the weights sent upstream with the committed plan, for the
    /// policy-side methods.
    #[must_use]
    pub const fn schedule(self) -> Option<Schedule> {
        match self {
            Method::Simple => Some(Schedule::Linear),
            Method::Infer => Some(Schedule::Exp),
            Method::Train => Some(Schedule::Step),
            Method::Sync | Method::Async | Method::AsyncBlend => None,
        }
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// How the prior plan's weight falls off over the new chunk's overlap.
///
/// Over a chunk of `h` frames, `start = d_est`, `end = h − s`, `start = min(start, end)`,
/// every weight 0 from `end` on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum Schedule {
    /// 1 over the whole overlap.
    Ones,
    /// The hard mask of `train`: 1 in the delay region (`i < start`), 0 beyond.
    Step,
    /// 1 in the delay region, then `clip((start − 1 − i)/(end − start + 1) + 1, 0, 1)`.
    #[default]
    Linear,
    /// RTC's decay of the linear ramp: `c = linear(i)`, `w = c·(e^c − 1)/(e − 1)`.
    Exp,
}

impl Schedule {
    /// All four.
    pub const ALL: [Schedule; 4] = [
        Schedule::Ones,
        Schedule::Step,
        Schedule::Linear,
        Schedule::Exp,
    ];

    /// Lower-case name.
    #[must_use]
    pub const fn as_str(self) -> &'static str {
        match self {
            Schedule::Ones => "ones",
            Schedule::Step => "step",
            Schedule::Linear => "linear",
            Schedule::Exp => "exp",
        }
    }

    /// The weight of frame `i` in a chunk of `h` frames with execution horizon `s` and
    /// planned delay `d_est` (frames); 0 from `h − s` on.
    #[must_use]
    pub fn weight(self, i: usize, h: usize, s: usize, d_est: usize) -> f64 {
        let end = h.saturating_sub(s);
        let start = d_est.min(end);
        if i >= end {
            return 0.0;
        }
        match self {
            Schedule::Ones => 1.0,
            Schedule::Step => {
                if i < start {
                    1.0
                } else {
                    0.0
                }
            }
            Schedule::Linear => linear(i, start, end),
            Schedule::Exp => {
                // At most 1; the clamp keeps the rounding of `exp(1)` from making it 1 + ε.
                let c = linear(i, start, end);
                (c * (libm::exp(c) - 1.0) / (core::f64::consts::E - 1.0)).min(1.0)
            }
        }
    }
}

/// `clip((start − 1 − i)/(end − start + 1) + 1, 0, 1)`, for `start ≤ end`, `i < end`.
fn linear(i: usize, start: usize, end: usize) -> f64 {
    let num = start as f64 - 1.0 - i as f64;
    let den = end.saturating_sub(start) as f64 + 1.0;
    (num / den + 1.0).clamp(0.0, 1.0)
}

/// A schedule name that [`Schedule::from_str`](core::str::FromStr) does not know.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("unknown weight schedule (expected ones, step, linear or exp)")]
pub struct UnknownSchedule;

impl core::str::FromStr for Schedule {
    type Err = UnknownSchedule;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Schedule::ALL
            .into_iter()
            .find(|x| x.as_str() == s)
            .ok_or(UnknownSchedule)
    }
}

impl fmt::Display for Schedule {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn all(s: Schedule, h: usize, sh: usize, d: usize) -> std::vec::Vec<f64> {
        (0..h).map(|i| s.weight(i, h, sh, d)).collect()
    }

    fn close(a: &[f64], b: &[f64]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12)
    }

    #[test]
    fn worked_values() {
        // (schedule, h, s, d_est, weights): the linear ramp of the worked example (start 2,
        // end 6), the others, and d_est beyond h − s, where the delay region covers the
        // overlap.
        let cases: [(Schedule, usize, usize, usize, &[f64]); 5] = [
            (
                Schedule::Linear,
                10,
                4,
                2,
                &[1.0, 1.0, 0.8, 0.6, 0.4, 0.2, 0.0, 0.0, 0.0, 0.0],
            ),
            (Schedule::Ones, 6, 2, 1, &[1.0, 1.0, 1.0, 1.0, 0.0, 0.0]),
            (Schedule::Step, 6, 2, 2, &[1.0, 1.0, 0.0, 0.0, 0.0, 0.0]),
            (Schedule::Step, 6, 2, 9, &[1.0, 1.0, 1.0, 1.0, 0.0, 0.0]),
            (Schedule::Linear, 6, 2, 9, &[1.0, 1.0, 1.0, 1.0, 0.0, 0.0]),
        ];
        for (schedule, h, sh, d, want) in cases {
            let w = all(schedule, h, sh, d);
            assert!(close(&w, want), "{schedule} h {h} s {sh} d_est {d}: {w:?}");
        }
    }

    #[test]
    fn exp_is_rtc_decay_of_linear() {
        let lin = all(Schedule::Linear, 24, 4, 8);
        let exp = all(Schedule::Exp, 24, 4, 8);
        for (c, w) in lin.iter().zip(&exp) {
            let want = c * (c.exp() - 1.0) / (core::f64::consts::E - 1.0);
            assert!((w - want).abs() < 1e-12);
        }
        assert_eq!(exp.first(), Some(&1.0));
        assert_eq!(exp.get(20), Some(&0.0));
    }

    #[test]
    fn every_weight_is_within_0_and_1() {
        for sc in Schedule::ALL {
            for h in 1..=32 {
                for sh in 1..=h {
                    for d in 0..=h {
                        for i in 0..h {
                            let w = sc.weight(i, h, sh, d);
                            assert!((0.0..=1.0).contains(&w), "{sc} {i} {h} {sh} {d}: {w}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn names_round_trip() {
        for m in Method::ALL {
            assert_eq!(Method::from_name(m.as_str()), Some(m));
        }
        for s in Schedule::ALL {
            assert_eq!(s.as_str().parse::<Schedule>(), Ok(s));
        }
        assert_eq!(Method::from_name("blend"), None);
        assert_eq!("cosine".parse::<Schedule>(), Err(UnknownSchedule));
        assert_eq!(Method::Infer.schedule(), Some(Schedule::Exp));
        assert_eq!(Method::AsyncBlend.schedule(), None);
    }
}
