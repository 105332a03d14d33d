//! Limit checks on what the daemon sent, tick by tick, two ways:
//!
//! - at the nominal period, as in `seam sim`: backward finite differences of the commanded
//!   positions at the servo period (v = Δp/δ, a = Δv/δ, j = Δa/δ), compared with each
//!   joint's limits: what a drive interpolating over its own cycle executes;
//! - at the times the commands were sent (the clock at each period's start, when its
//!   RPDO1s and SYNC went out), with the differences over the real intervals: what an
//!   observer of the wire sees. Periods are never closer than 0.9 of a period, so the speed
//!   may exceed vmax by at most 1/0.9: that is checked. Acceleration and jerk are reported
//!   only: any jitter of the send times (a wake 0.5 ms late changes one interval by an
//!   eighth) shows in them as large values although the drive, which interpolates over its
//!   own cycle, never sees it.
//!
//! Measurement restarts whenever the controller is enabling (targets then follow the
//! drives).

use seam_controller::config::RobotConfig;
use seam_controller::SafetyState;
use seam_hal::Instant;
use seam_limiter::check::{Differences, Tally, REL_TOL};
use seam_limiter::JointLimits;
use serde::Serialize;

/// The shortest interval between two periods, as a fraction of the period.
const SPACING: f64 = crate::rt::MIN_INTERVAL.0 as f64 / crate::rt::MIN_INTERVAL.1 as f64;

/// What the checks found.
#[derive(Clone, Copy, Debug, Default, Serialize, PartialEq)]
pub struct LimitStats {
    /// At the nominal period, as `seam sim` reports them: violations (position, v, a or j)
    /// and the largest ratios (their fields stand at this level in the JSON).
    #[serde(flatten)]
    pub at_period: seam_world::sim::LimitStats,
    /// Samples checked (DoF × ticks).
    pub samples: u64,
    /// The same ratios at the times the commands were sent.
    pub by_send_time: SendTimeStats,
}

/// Limit ratios at the times the commands were sent.
#[derive(Clone, Copy, Debug, Default, Serialize, PartialEq)]
pub struct SendTimeStats {
    /// Largest |v|/vmax.
    pub max_v_ratio: f64,
    /// Largest |a|/amax.
    pub max_a_ratio: f64,
    /// Largest |j|/jmax.
    pub max_j_ratio: f64,
    /// Samples faster than vmax/0.9, the most the 0.9-period spacing allows.
    pub speed_beyond: u64,
}

/// The checker: the last four commands per DoF, and when they were sent.
#[derive(Clone, Debug)]
pub struct LimitCheck {
    limits: Vec<JointLimits>,
    diffs: Vec<Differences>,
    times: [f64; 4],
    filled: u32,
    dt: f64,
    tally: Tally,
    /// Findings so far.
    pub stats: LimitStats,
    /// Largest |v|/vmax of the last tick.
    pub last_speed_ratio: f64,
}

impl LimitCheck {
    /// For `config`'s joints at its servo period.
    #[must_use]
    pub fn new(config: &RobotConfig) -> Self {
        let limits: Vec<JointLimits> = config.joints().map(|j| j.joint.limits).collect();
        LimitCheck {
            diffs: vec![Differences::new(); limits.len()],
            times: [0.0; 4],
            limits,
            filled: 0,
            dt: config.servo_period_us() as f64 * 1e-6,
            tally: Tally::default(),
            stats: LimitStats::default(),
            last_speed_ratio: 0.0,
        }
    }

    /// Takes the commands of one tick, sent at `sent`, after which the controller was in
    /// `state`.
    pub fn push(&mut self, sent: Instant, command: &[f64], state: SafetyState) {
        if state == SafetyState::Enabling {
            self.filled = 0;
            self.diffs.iter_mut().for_each(Differences::restart);
            return;
        }
        self.filled = (self.filled + 1).min(4);
        let dt = self.dt;
        let t = &mut self.times;
        *t = [t[1], t[2], t[3], sent.as_micros() as f64 * 1e-6];
        let [t0, t1, t2, t3] = *t;
        // Non-uniform differences: v at interval midpoints, a and j between them.
        let (d3, d2, d1) = (t3 - t2, t2 - t1, t1 - t0);
        let (da3, da2, dj) = ((t3 - t1) / 2.0, (t2 - t0) / 2.0, (t3 + t2 - t1 - t0) / 4.0);
        let timed = d3 > 0.0 && d2 > 0.0 && d1 > 0.0;
        let mut speed = 0.0f64;
        for ((diff, lim), x) in self.diffs.iter_mut().zip(&self.limits).zip(command) {
            let Some(d) = diff.push(*x, dt) else {
                continue;
            };
            let [p0, p1, p2, p3] = diff.window();
            let rv = self.tally.record(lim, p3, d).v;
            let s = &mut self.stats;
            (s.samples, s.at_period) = (self.tally.samples, self.tally.into());
            speed = speed.max(rv);
            if timed {
                let (v3, v2, v1) = ((p3 - p2) / d3, (p2 - p1) / d2, (p1 - p0) / d1);
                let (a3, a2) = ((v3 - v2) / da3, (v2 - v1) / da2);
                let j = (a3 - a2) / dj;
                let w = &mut s.by_send_time;
                let (rv, ra, rj) = (v3.abs() / lim.vmax, a3.abs() / lim.amax, j.abs() / lim.jmax);
                w.max_v_ratio = w.max_v_ratio.max(rv);
                w.max_a_ratio = w.max_a_ratio.max(ra);
                w.max_j_ratio = w.max_j_ratio.max(rj);
                if rv > (1.0 + REL_TOL) / SPACING {
                    w.speed_beyond += 1;
                }
            }
        }
        if self.filled >= 4 {
            self.last_speed_ratio = speed;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(k: u64, period_us: u64) -> Instant {
        Instant::from_micros(1_000_000 + k * period_us)
    }

    #[test]
    fn a_jump_is_a_violation_and_a_hold_is_not() {
        let c = RobotConfig::bimanual();
        let p = c.servo_period_us();
        let mut chk = LimitCheck::new(&c);
        let mid: Vec<f64> = c
            .joints()
            .map(|j| (j.joint.limits.min + j.joint.limits.max) / 2.0)
            .collect();
        for k in 0..10 {
            chk.push(at(k, p), &mid, SafetyState::Running);
        }
        assert_eq!(chk.stats.at_period.violations, 0);
        assert_eq!(chk.stats.samples, 7 * c.dof() as u64);
        assert_eq!(chk.last_speed_ratio, 0.0);
        let mut jumped = mid.clone();
        jumped[0] += 0.01;
        chk.push(at(10, p), &jumped, SafetyState::Running);
        assert!(chk.stats.at_period.violations >= 1);
        assert!(chk.stats.at_period.max_j_ratio > 1.0);
        assert!(chk.stats.by_send_time.speed_beyond >= 1);
        // Enabling restarts the differences: a jump across it is not measured.
        let before = chk.stats.at_period.violations;
        chk.push(at(11, p), &mid, SafetyState::Enabling);
        for k in 12..17 {
            chk.push(at(k, p), &jumped, SafetyState::Running);
        }
        assert_eq!(chk.stats.at_period.violations, before);
    }

    /// A ramp at the speed limit: fine at the nominal period whatever the send times;
    /// by send time, within the allowance at 0.9 of a period, beyond it at half.
    #[test]
    fn send_times_are_checked_with_their_intervals() {
        let c = RobotConfig::bimanual();
        let p = c.servo_period_us();
        let vmax: Vec<f64> = c.joints().map(|j| j.joint.limits.vmax).collect();
        let ramp = |k: u64| -> Vec<f64> {
            vmax.iter()
                .map(|v| v * 0.999 * (k as f64) * p as f64 * 1e-6)
                .collect()
        };
        for (spacing_permille, beyond) in [(1000u64, false), (900, false), (500, true)] {
            let mut chk = LimitCheck::new(&c);
            for k in 0..50 {
                let t = Instant::from_micros(1_000_000 + k * p * spacing_permille / 1000);
                chk.push(t, &ramp(k), SafetyState::Running);
            }
            assert_eq!(chk.stats.at_period.violations, 0, "{spacing_permille}");
            let w = chk.stats.by_send_time;
            assert_eq!(w.speed_beyond > 0, beyond, "{spacing_permille}: {w:?}");
            let expected = 0.999 * 1000.0 / spacing_permille as f64;
            assert!((w.max_v_ratio - expected).abs() < 1e-6, "{w:?}");
        }
    }
}
