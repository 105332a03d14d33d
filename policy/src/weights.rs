//! Weight schedules over the overlap of a new chunk (docs/design.md §2): the policy's side
//! of [`Schedule`], one definition shared with the controller and the link.
//!
//! Over a chunk of `h` frames, `start = d_est`, `end = h − s`, and `start = min(start, end)`.
//! Frame `i` of the new chunk gets the weight of the prior plan at that frame: 1 keeps the
//! committed plan, 0 takes the new chunk.

pub use seam_link_protocol::{Schedule, UnknownSchedule};

/// The weight vector (length `h`) of `schedule` for execution horizon `s` and planned delay
/// `d_est`, exactly per docs/design.md §2.
///
/// Compute it once per `(h, s, d_est, schedule)`, not per denoising step or servo tick.
#[must_use]
pub fn weights(schedule: Schedule, h: usize, s: usize, d_est: usize) -> Vec<f64> {
    (0..h).map(|i| schedule.weight(i, h, s, d_est)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The study's defaults, H 24, s 4, d_est 8: `end = 20`, a ramp over frames 8..20 in 13
    /// steps; the hard mask covers the 8 frames of the delay region.
    #[test]
    fn paper_defaults() {
        let w = weights(Schedule::Linear, 24, 4, 8);
        assert_eq!(w.len(), 24);
        assert!(w[..8].iter().all(|&x| x == 1.0));
        assert!((w[8] - 12.0 / 13.0).abs() < 1e-12);
        assert!((w[19] - 1.0 / 13.0).abs() < 1e-12);
        assert!(w[20..].iter().all(|&x| x == 0.0));
        let step = weights(Schedule::Step, 24, 4, 8);
        assert_eq!(step.iter().filter(|&&x| x == 1.0).count(), 8);
        // With no delay region the ramp starts below 1: (−1 − i)/5 + 1.
        let zero = weights(Schedule::Linear, 6, 2, 0);
        for (g, w) in zero.iter().zip([0.8, 0.6, 0.4, 0.2, 0.0, 0.0]) {
            assert!((g - w).abs() < 1e-12);
        }
    }
}
