//! Blend-weight schedules over a chunk (docs/design.md §2).
//!
//! Over a chunk of H frames with start = d_est and end = H − s (start = min(start, end)):
//! - `ones`: 1 for i < end, else 0;
//! - `step` (the hard prefix mask of `train`): 1 for i < start, else 0;
//! - `linear`: clip((start − 1 − i)/(end − start + 1) + 1, 0, 1) for i < end, else 0;
//! - `exp` (RTC): c = linear(i), w = c·(e^c − 1)/(e − 1).
//!
//! A weight is the share of the *prior* plan: 1 keeps the committed plan, 0 takes the new
//! chunk. [`Weights`] is computed once per (H, s, d_est, schedule) and kept with the chunk
//! ring; it is recomputed only when d_est changes.

use crate::config::MAX_H;

pub use seam_link_protocol::Schedule;

/// A weight vector over one chunk, with the parameters it was computed for.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Weights {
    schedule: Schedule,
    h: usize,
    s: usize,
    d_est: usize,
    w: [f32; MAX_H],
}

impl Weights {
    /// Computes the weights. `h` is clamped to [`MAX_H`].
    #[must_use]
    pub fn new(schedule: Schedule, h: usize, s: usize, d_est: usize) -> Weights {
        let h = h.min(MAX_H);
        let mut w = [0.0f32; MAX_H];
        for (i, slot) in w.iter_mut().enumerate().take(h) {
            #[allow(clippy::cast_possible_truncation)]
            let x = schedule.weight(i, h, s, d_est) as f32;
            *slot = x;
        }
        Weights {
            schedule,
            h,
            s,
            d_est,
            w,
        }
    }

    /// Recomputes in place if `d_est` differs from the one these weights were made for;
    /// returns `true` if it did.
    pub fn update_d_est(&mut self, d_est: usize) -> bool {
        if d_est == self.d_est {
            return false;
        }
        *self = Weights::new(self.schedule, self.h, self.s, d_est);
        true
    }

    /// The same schedule over an overlap that ends at frame `end` instead (a committed plan
    /// that reaches only that far): the ramp ends with the plan, so the new chunk leaves the
    /// plan gradually instead of at a drop of the weight to 0 at its end. `self` when `end`
    /// is not shorter than the overlap.
    #[must_use]
    pub fn ending_at(&self, end: usize) -> Weights {
        if end >= self.h.saturating_sub(self.s) {
            return *self;
        }
        Weights::new(self.schedule, self.h, self.h - end, self.d_est)
    }

    /// The weights, H of them.
    #[must_use]
    pub fn as_slice(&self) -> &[f32] {
        self.w.get(..self.h).unwrap_or(&[])
    }

    /// The weight of frame `i` (0 beyond H).
    #[must_use]
    pub fn get(&self, i: usize) -> f32 {
        self.as_slice().get(i).copied().unwrap_or(0.0)
    }

    /// The weight at a fractional frame index, linearly interpolated.
    #[must_use]
    pub fn at(&self, x: f64) -> f32 {
        if x.is_nan() || x < 0.0 {
            return self.get(0);
        }
        let i = x as usize;
        let f = (x - i as f64) as f32;
        self.get(i) * (1.0 - f) + self.get(i + 1) * f
    }

    /// The schedule.
    #[must_use]
    pub const fn schedule(&self) -> Schedule {
        self.schedule
    }

    /// The d_est these weights were made for.
    #[must_use]
    pub const fn d_est(&self) -> usize {
        self.d_est
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6)
    }

    #[test]
    fn the_table_is_the_schedules_formula_in_f32() {
        // The formula's values are link-protocol's tests; here, the table holds them.
        for schedule in Schedule::ALL {
            for d_est in 0..=24 {
                let w = Weights::new(schedule, 24, 4, d_est);
                for i in 0..MAX_H {
                    let want = if i < 24 {
                        schedule.weight(i, 24, 4, d_est) as f32
                    } else {
                        0.0
                    };
                    assert_eq!(w.get(i), want, "{schedule:?} d_est {d_est} frame {i}");
                }
            }
        }
    }

    #[test]
    fn a_short_plan_ends_the_ramp() {
        // H 24, s 4, d_est 8: the full ramp runs to frame 20; a plan of 12 frames ends it at 12.
        let full = Weights::new(Schedule::Linear, 24, 4, 8);
        let short = full.ending_at(12);
        assert!(close(&short.as_slice()[..8], &[1.0; 8]));
        assert!(close(&short.as_slice()[8..13], &[0.8, 0.6, 0.4, 0.2, 0.0]));
        assert!(short.as_slice()[12..].iter().all(|w| *w == 0.0));
        assert_eq!(short.d_est(), 8);
        // As long as the overlap, or longer: unchanged.
        assert_eq!(full.ending_at(20), full);
        assert_eq!(full.ending_at(24), full);
        // The delay region only: the hard mask.
        let mask = full.ending_at(8);
        assert!(close(
            mask.as_slice(),
            &Weights::new(Schedule::Step, 24, 16, 8).w[..24]
        ));
    }

    #[test]
    fn recomputed_only_when_d_est_changes() {
        let mut w = Weights::new(Schedule::Linear, 24, 4, 8);
        assert!(!w.update_d_est(8));
        assert!(w.update_d_est(6));
        assert_eq!(w, Weights::new(Schedule::Linear, 24, 4, 6));
    }

    #[test]
    fn fractional_lookup() {
        let w = Weights::new(Schedule::Linear, 10, 4, 2);
        assert!((w.at(2.5) - 0.7).abs() < 1e-6);
        assert_eq!(w.at(-1.0), 1.0);
        assert_eq!(w.at(f64::NAN), 1.0);
        assert_eq!(w.at(100.0), 0.0);
    }
}
