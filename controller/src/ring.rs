//! The chunk ring: a fixed number of chunk slots, each H frames × DoF, with the timing it was
//! predicted and received at and the interpolant that turns its frames into a servo-rate
//! reference.
//!
//! # Interpolant
//! Frames are knots of a natural cubic spline in the frame index (one spline per DoF,
//! computed once when the chunk becomes the plan). The spline passes through every frame,
//! is C² (continuous position, velocity and acceleration, so the reference's jerk is
//! bounded and piecewise constant), and has zero curvature at both ends. Past the last frame
//! the plan holds the last frame; the plan is then exhausted.

use crate::config::{MAX_DOF, MAX_H};
use seam_hal::Instant;

/// One chunk and its spline.
#[derive(Clone, Debug)]
pub struct Chunk {
    /// The request this chunk answers.
    pub request_id: u32,
    /// When the observation it was predicted from was taken (controller clock).
    pub t_obs: Instant,
    /// When it arrived.
    pub arrival: Instant,
    /// The time of frame 0 of this chunk as executed (t_obs for aligned methods, the switch
    /// time for `sync`).
    pub t0: Instant,
    h: usize,
    dof: usize,
    frames: [[f32; MAX_DOF]; MAX_H],
    /// Spline second derivatives at the knots, per frame per DoF (unit: per frame²).
    curv: [[f32; MAX_DOF]; MAX_H],
}

impl Chunk {
    const EMPTY: Chunk = Chunk {
        request_id: 0,
        t_obs: Instant::ZERO,
        arrival: Instant::ZERO,
        t0: Instant::ZERO,
        h: 0,
        dof: 0,
        frames: [[0.0; MAX_DOF]; MAX_H],
        curv: [[0.0; MAX_DOF]; MAX_H],
    };

    /// Frames in the chunk.
    #[must_use]
    pub const fn h(&self) -> usize {
        self.h
    }

    /// DoF per frame.
    #[must_use]
    pub const fn dof(&self) -> usize {
        self.dof
    }

    /// Frame `i`, or `None` beyond H.
    #[must_use]
    pub fn frame(&self, i: usize) -> Option<&[f32]> {
        if i >= self.h {
            return None;
        }
        self.frames.get(i).and_then(|f| f.get(..self.dof))
    }

    /// Frame `i` for writing, or `None` beyond H.
    pub fn frame_mut(&mut self, i: usize) -> Option<&mut [f32]> {
        if i >= self.h {
            return None;
        }
        let dof = self.dof;
        self.frames.get_mut(i).and_then(|f| f.get_mut(..dof))
    }

    /// Fills the chunk from `frames` (H × DoF, frame-major) and clears its spline.
    /// Returns `false` (and leaves the chunk empty) if the shape does not fit.
    pub fn fill(&mut self, h: usize, dof: usize, frames: &[f32]) -> bool {
        if h == 0 || h > MAX_H || dof == 0 || dof > MAX_DOF || frames.len() != h * dof {
            self.h = 0;
            return false;
        }
        self.h = h;
        self.dof = dof;
        for (row, src) in self.frames.iter_mut().zip(frames.chunks_exact(dof)) {
            if let Some(dst) = row.get_mut(..dof) {
                dst.copy_from_slice(src);
            }
        }
        self.fit_spline();
        true
    }

    /// Recomputes the spline after the frames changed (blending).
    ///
    /// Natural cubic spline with unit knot spacing: M₀ = M_{H−1} = 0 and
    /// M_{i−1} + 4M_i + M_{i+1} = 6(y_{i+1} − 2y_i + y_{i−1}), solved by the Thomas algorithm.
    pub fn fit_spline(&mut self) {
        let (h, dof) = (self.h, self.dof);
        for row in self.curv.iter_mut() {
            *row = [0.0; MAX_DOF];
        }
        if h < 3 {
            return;
        }
        let n = h - 2; // interior unknowns M_1..M_{h-2}
        for d in 0..dof {
            // Each lookup here and in `sample*` is its own closure: one shared function
            // measured 1.5 % more instructions per chunk intake on the Cortex-M7 (qemu-m7).
            let y = |i: usize| -> f64 {
                f64::from(
                    self.frames
                        .get(i)
                        .and_then(|r| r.get(d))
                        .copied()
                        .unwrap_or(0.0),
                )
            };
            // Forward sweep over the interior: diagonal 4, off-diagonals 1.
            let mut c = [0.0f64; MAX_H];
            let mut r = [0.0f64; MAX_H];
            for k in 0..n {
                let i = k + 1;
                let rhs = 6.0 * (y(i + 1) - 2.0 * y(i) + y(i - 1));
                let (cp, rp) = if k == 0 {
                    (0.0, 0.0)
                } else {
                    (
                        c.get(k - 1).copied().unwrap_or(0.0),
                        r.get(k - 1).copied().unwrap_or(0.0),
                    )
                };
                let denom = 4.0 - cp;
                if let (Some(ck), Some(rk)) = (c.get_mut(k), r.get_mut(k)) {
                    *ck = 1.0 / denom;
                    *rk = (rhs - rp) / denom;
                }
            }
            // Back substitution.
            let mut next = 0.0f64;
            for k in (0..n).rev() {
                let m = r.get(k).copied().unwrap_or(0.0) - c.get(k).copied().unwrap_or(0.0) * next;
                if let Some(slot) = self.curv.get_mut(k + 1).and_then(|row| row.get_mut(d)) {
                    *slot = m as f32;
                }
                next = m;
            }
        }
    }

    /// The last frame index as a position on the spline (H − 1).
    #[must_use]
    pub fn last_index(&self) -> f64 {
        self.h.saturating_sub(1) as f64
    }

    /// Samples DoF `d` at fractional frame index `x`, clamped to [0, H − 1].
    #[must_use]
    pub fn sample(&self, d: usize, x: f64) -> f64 {
        if self.h == 0 {
            return 0.0;
        }
        let x = if x.is_nan() {
            0.0
        } else {
            x.clamp(0.0, self.last_index())
        };
        let i = (x as usize).min(self.h.saturating_sub(2));
        let t = x - i as f64;
        let get = |a: &[[f32; MAX_DOF]; MAX_H], i: usize| -> f64 {
            f64::from(a.get(i).and_then(|r| r.get(d)).copied().unwrap_or(0.0))
        };
        let (y0, y1) = (get(&self.frames, i), get(&self.frames, i + 1));
        if self.h == 1 {
            return y0;
        }
        let (m0, m1) = (get(&self.curv, i), get(&self.curv, i + 1));
        let u = 1.0 - t;
        m0 * u * u * u / 6.0 + m1 * t * t * t / 6.0 + (y0 - m0 / 6.0) * u + (y1 - m1 / 6.0) * t
    }

    /// DoF `d` at fractional frame index `x` with the spline's first and second derivatives
    /// in frames (per frame, per frame²), clamped to [0, H − 1]; beyond either end the plan
    /// holds, so both derivatives are zero there.
    #[must_use]
    pub fn sample_derivatives(&self, d: usize, x: f64) -> (f64, f64, f64) {
        let inside = !x.is_nan() && x >= 0.0 && x <= self.last_index();
        if self.h < 2 || !inside {
            return (self.sample(d, x), 0.0, 0.0);
        }
        let i = (x as usize).min(self.h.saturating_sub(2));
        let t = x - i as f64;
        let get = |a: &[[f32; MAX_DOF]; MAX_H], i: usize| -> f64 {
            f64::from(a.get(i).and_then(|r| r.get(d)).copied().unwrap_or(0.0))
        };
        let (y0, y1) = (get(&self.frames, i), get(&self.frames, i + 1));
        let (m0, m1) = (get(&self.curv, i), get(&self.curv, i + 1));
        let u = 1.0 - t;
        let p =
            m0 * u * u * u / 6.0 + m1 * t * t * t / 6.0 + (y0 - m0 / 6.0) * u + (y1 - m1 / 6.0) * t;
        let v = -m0 * u * u / 2.0 + m1 * t * t / 2.0 - (y0 - m0 / 6.0) + (y1 - m1 / 6.0);
        let a = m0 * u + m1 * t;
        (p, v, a)
    }

    /// The peak |first|, |second| and |third| derivative of DoF `d`'s spline over frame
    /// indices [`x0`, `x1`] (per frame, frame², frame³), exact: per segment the second
    /// derivative is linear (its peak at an end), the third constant, and the first has its
    /// extremum where the second crosses zero. Beyond the frames the plan holds (zero).
    #[must_use]
    pub fn usage(&self, d: usize, x0: f64, x1: f64) -> (f64, f64, f64) {
        let last = self.last_index();
        let (x0, x1) = (x0.max(0.0), x1.min(last));
        // NaN bounds compare false: no span.
        if self.h < 2 || x0.is_nan() || x1.is_nan() || x0 > x1 {
            return (0.0, 0.0, 0.0);
        }
        let curv = |i: usize| -> f64 {
            f64::from(
                self.curv
                    .get(i)
                    .and_then(|r| r.get(d))
                    .copied()
                    .unwrap_or(0.0),
            )
        };
        let (mut v, mut a, mut j) = (0.0f64, 0.0f64, 0.0f64);
        let mut peak = |x: f64| {
            let (_, dv, da) = self.sample_derivatives(d, x);
            v = v.max(libm::fabs(dv));
            a = a.max(libm::fabs(da));
        };
        let first = (x0 as usize).min(self.h - 2);
        let end = (libm::ceil(x1) as usize).clamp(first + 1, self.h - 1);
        for i in first..end {
            let (lo, hi) = (x0.max(i as f64), x1.min((i + 1) as f64));
            let (m0, m1) = (curv(i), curv(i + 1));
            peak(lo);
            peak(hi);
            if m0 != m1 {
                let zero = i as f64 + m0 / (m0 - m1);
                if zero > lo && zero < hi {
                    peak(zero);
                }
            }
            j = j.max(libm::fabs(m1 - m0));
        }
        (v, a, j)
    }

    /// Samples every DoF at `x` into `out` (its length bounds the DoF written).
    pub fn sample_all(&self, x: f64, out: &mut [f64]) {
        for (d, o) in out.iter_mut().enumerate().take(self.dof) {
            *o = self.sample(d, x);
        }
    }
}

/// A fixed ring of chunk slots. One slot is the plan being executed; a received chunk is
/// written into the oldest other slot, so the plan and its predecessor stay readable.
#[derive(Debug)]
pub struct ChunkRing<const SLOTS: usize> {
    slots: [Chunk; SLOTS],
    active: Option<usize>,
    next: usize,
}

impl<const SLOTS: usize> Default for ChunkRing<SLOTS> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const SLOTS: usize> ChunkRing<SLOTS> {
    /// An empty ring.
    #[must_use]
    pub const fn new() -> Self {
        ChunkRing {
            slots: [Chunk::EMPTY; SLOTS],
            active: None,
            next: 0,
        }
    }

    /// The plan being executed.
    #[must_use]
    pub fn active(&self) -> Option<&Chunk> {
        self.slots.get(self.active?)
    }

    /// The slot the next chunk will be written into (never the active one).
    pub fn staging(&mut self) -> Option<&mut Chunk> {
        if SLOTS < 2 {
            return None;
        }
        if Some(self.next) == self.active {
            self.next = (self.next + 1) % SLOTS;
        }
        self.slots.get_mut(self.next)
    }

    /// The staging slot and the active plan at once (for blending the new chunk with it).
    pub fn staging_and_active(&mut self) -> (Option<&mut Chunk>, Option<&Chunk>) {
        if SLOTS < 2 {
            return (None, None);
        }
        if Some(self.next) == self.active {
            self.next = (self.next + 1) % SLOTS;
        }
        let (next, active) = (self.next, self.active);
        match active {
            None => (self.slots.get_mut(next), None),
            Some(a) => {
                // Split the array so both borrows are disjoint.
                let (lo, hi) = self.slots.split_at_mut(next.max(a));
                if next < a {
                    (lo.get_mut(next), hi.first())
                } else {
                    (hi.first_mut(), lo.get(a))
                }
            }
        }
    }

    /// Makes the staging slot the plan.
    pub fn commit(&mut self) {
        self.active = Some(self.next);
        self.next = (self.next + 1) % SLOTS;
    }

    /// Forgets the plan (after a stop).
    pub fn clear(&mut self) {
        self.active = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(h: usize, f: impl Fn(usize) -> f32) -> Chunk {
        let mut c = Chunk::EMPTY;
        let frames: heapless::Vec<f32, MAX_H> = (0..h).map(f).collect();
        assert!(c.fill(h, 1, &frames));
        c
    }

    #[test]
    fn spline_interpolates_the_frames() {
        let c = chunk(24, |i| (i as f32 * 0.3).sin());
        for i in 0..24 {
            assert!((c.sample(0, i as f64) - f64::from((i as f32 * 0.3).sin())).abs() < 1e-6);
        }
    }

    #[test]
    fn spline_of_a_line_is_the_line() {
        let c = chunk(10, |i| 2.0 * i as f32 - 1.0);
        for k in 0..=90 {
            let x = f64::from(k) / 10.0;
            assert!((c.sample(0, x) - (2.0 * x - 1.0)).abs() < 1e-5, "x = {x}");
        }
    }

    #[test]
    fn spline_is_c2_at_the_knots() {
        let c = chunk(12, |i| ((i * i) as f32 * 0.05).cos());
        let e = 1e-4;
        for i in 1..11 {
            let x = i as f64;
            let acc =
                |x: f64| (c.sample(0, x + e) - 2.0 * c.sample(0, x) + c.sample(0, x - e)) / (e * e);
            let left = acc(x - 2.0 * e);
            let right = acc(x + 2.0 * e);
            assert!((left - right).abs() < 2e-2, "knot {i}: {left} vs {right}");
        }
    }

    #[test]
    fn derivatives_match_finite_differences() {
        let c = chunk(12, |i| ((i * i) as f32 * 0.05).cos());
        let e = 1e-5;
        for k in 0..=110 {
            let x = 0.05 + f64::from(k) * 0.1;
            let (p, v, a) = c.sample_derivatives(0, x);
            assert!((p - c.sample(0, x)).abs() < 1e-12);
            let fv = (c.sample(0, x + e) - c.sample(0, x - e)) / (2.0 * e);
            let fa = (c.sample(0, x + e) - 2.0 * p + c.sample(0, x - e)) / (e * e);
            assert!((v - fv).abs() < 1e-6, "x = {x}: v {v} vs {fv}");
            assert!((a - fa).abs() < 1e-3, "x = {x}: a {a} vs {fa}");
        }
        // Beyond the ends the plan holds.
        assert_eq!(c.sample_derivatives(0, 20.0).1, 0.0);
        assert_eq!(c.sample_derivatives(0, -1.0).2, 0.0);
    }

    #[test]
    fn usage_is_the_peak_of_the_derivatives() {
        let c = chunk(24, |i| {
            (i as f32 * 0.4).sin() + 0.02 * (i as f32 * 2.1).cos()
        });
        for (x0, x1) in [(0.0, 23.0), (2.3, 7.9), (10.5, 10.6), (20.2, 30.0)] {
            let (v, a, j) = c.usage(0, x0, x1);
            // Dense sampling of the same interval never exceeds the exact peaks, and comes
            // within a whisker of them.
            let (mut sv, mut sa) = (0.0f64, 0.0f64);
            let n = 20_000;
            for k in 0..=n {
                let x = x0 + (x1.min(23.0) - x0) * k as f64 / n as f64;
                let (_, dv, da) = c.sample_derivatives(0, x);
                sv = sv.max(dv.abs());
                sa = sa.max(da.abs());
            }
            assert!(
                sv <= v + 1e-9 && v - sv <= 1e-4,
                "{x0}..{x1}: v {v} vs sampled {sv}"
            );
            assert!(
                sa <= a + 1e-9 && a - sa <= 1e-4,
                "{x0}..{x1}: a {a} vs sampled {sa}"
            );
            let first = x0 as usize;
            let last = (x1.min(23.0).ceil() as usize).max(first + 1);
            let jerk = (first..last)
                .map(|i| (f64::from(c.curv[i + 1][0]) - f64::from(c.curv[i][0])).abs())
                .fold(0.0, f64::max);
            assert_eq!(j, jerk);
        }
        assert_eq!(c.usage(0, 30.0, 40.0), (0.0, 0.0, 0.0));
    }

    /// The interpolant bounds what frame noise does to the reference's jerk: a natural
    /// cubic spline through frames 0.1 s apart turns white noise of 1 mm per frame into a
    /// jerk of a few rad/s³, a fraction of any arm joint's limit (100–120 rad/s³ on the
    /// default robot), so the limiter passes such a reference through.
    #[test]
    fn frame_noise_of_one_millimetre_gives_a_small_jerk() {
        let frame_s = 0.1f64;
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut worst = 0.0f64;
        for _ in 0..2000 {
            let mut noise = [0.0f32; 24];
            for n in noise.iter_mut() {
                // xorshift64: uniform in [−1, 1] mm.
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                *n = ((state >> 11) as f64 / (1u64 << 53) as f64 * 2e-3 - 1e-3) as f32;
            }
            let c = chunk(24, |i| 0.3 * (i as f32 * 0.05).sin() + noise[i]);
            let (_, _, j) = c.usage(0, 0.0, 23.0);
            worst = worst.max(j / (frame_s * frame_s * frame_s));
        }
        println!("1 mm of frame noise: worst spline jerk {worst:.2} rad/s³ over 2000 chunks");
        assert!(worst > 1.0, "the noise must show: {worst}");
        assert!(
            worst < 25.0,
            "1 mm of frame noise gave a jerk of {worst} rad/s³"
        );
    }

    #[test]
    fn sampling_clamps_and_holds() {
        let c = chunk(5, |i| i as f32);
        assert_eq!(c.sample(0, -3.0), 0.0);
        assert!((c.sample(0, 10.0) - 4.0).abs() < 1e-9);
        assert_eq!(c.sample(0, f64::NAN), 0.0);
    }

    #[test]
    fn bad_shapes_are_refused() {
        let mut c = Chunk::EMPTY;
        assert!(!c.fill(0, 1, &[]));
        assert!(!c.fill(2, 2, &[0.0; 3]));
        assert!(!c.fill(MAX_H + 1, 1, &[0.0; MAX_H + 1]));
    }

    #[test]
    fn ring_never_overwrites_the_plan() {
        let mut r: ChunkRing<2> = ChunkRing::new();
        for id in 0..5u32 {
            let (staging, active) = r.staging_and_active();
            let s = staging.unwrap();
            assert!(s.fill(1, 1, &[id as f32]));
            s.request_id = id;
            if id > 0 {
                assert_eq!(active.unwrap().request_id, id - 1);
            }
            r.commit();
            assert_eq!(r.active().unwrap().request_id, id);
        }
    }
}
