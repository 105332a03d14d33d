//! Limit checks on what the daemon commands, tick by tick.
//!
//! As in `seam sim`: backward finite differences of the commanded positions at the servo
//! period (v = Δp/δ, a = Δv/δ, j = Δa/δ), compared with each joint's limits; measurement
//! restarts whenever the controller is enabling (targets then follow the drives).

use seam_controller::config::RobotConfig;
use seam_controller::SafetyState;
use seam_limiter::JointLimits;
use serde::Serialize;

/// Relative tolerance for float rounding.
const REL_TOL: f64 = 1e-6;

/// What the checks found.
#[derive(Clone, Copy, Debug, Default, Serialize, PartialEq)]
pub struct LimitStats {
    /// Samples where a limit (position, v, a or j) was exceeded.
    pub violations: u64,
    /// Largest |v|/vmax.
    pub max_v_ratio: f64,
    /// Largest |a|/amax.
    pub max_a_ratio: f64,
    /// Largest |j|/jmax.
    pub max_j_ratio: f64,
    /// Samples checked (DoF × ticks).
    pub samples: u64,
}

/// The checker: the last four commands per DoF.
#[derive(Clone, Debug)]
pub struct LimitCheck {
    limits: Vec<JointLimits>,
    history: Vec<[f64; 4]>,
    filled: u32,
    dt: f64,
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
            history: vec![[0.0; 4]; limits.len()],
            limits,
            filled: 0,
            dt: config.servo_period_us() as f64 * 1e-6,
            stats: LimitStats::default(),
            last_speed_ratio: 0.0,
        }
    }

    /// Takes the commands of one tick, after which the controller was in `state`.
    pub fn push(&mut self, command: &[f64], state: SafetyState) {
        if state == SafetyState::Enabling {
            self.filled = 0;
            return;
        }
        self.filled = (self.filled + 1).min(4);
        let dt = self.dt;
        let mut speed = 0.0f64;
        for ((h, lim), x) in self.history.iter_mut().zip(&self.limits).zip(command) {
            *h = [h[1], h[2], h[3], *x];
            if self.filled < 4 {
                continue;
            }
            let [p0, p1, p2, p3] = *h;
            let v = (p3 - p2) / dt;
            let a = (p3 - 2.0 * p2 + p1) / (dt * dt);
            let j = (p3 - 3.0 * p2 + 3.0 * p1 - p0) / (dt * dt * dt);
            let (rv, ra, rj) = (v.abs() / lim.vmax, a.abs() / lim.amax, j.abs() / lim.jmax);
            let s = &mut self.stats;
            s.samples += 1;
            s.max_v_ratio = s.max_v_ratio.max(rv);
            s.max_a_ratio = s.max_a_ratio.max(ra);
            s.max_j_ratio = s.max_j_ratio.max(rj);
            let pos_ok = p3 >= lim.min - REL_TOL && p3 <= lim.max + REL_TOL;
            if rv > 1.0 + REL_TOL || ra > 1.0 + REL_TOL || rj > 1.0 + REL_TOL || !pos_ok {
                s.violations += 1;
            }
            speed = speed.max(rv);
        }
        if self.filled >= 4 {
            self.last_speed_ratio = speed;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_jump_is_a_violation_and_a_hold_is_not() {
        let c = RobotConfig::bimanual();
        let mut chk = LimitCheck::new(&c);
        let mid: Vec<f64> = c
            .joints()
            .map(|j| (j.joint.limits.min + j.joint.limits.max) / 2.0)
            .collect();
        for _ in 0..10 {
            chk.push(&mid, SafetyState::Running);
        }
        assert_eq!(chk.stats.violations, 0);
        assert_eq!(chk.stats.samples, 7 * c.dof() as u64);
        assert_eq!(chk.last_speed_ratio, 0.0);
        let mut jumped = mid.clone();
        jumped[0] += 0.01;
        chk.push(&jumped, SafetyState::Running);
        assert!(chk.stats.violations >= 1);
        assert!(chk.stats.max_j_ratio > 1.0);
        // Enabling restarts the differences: a jump across it is not measured.
        let before = chk.stats.violations;
        chk.push(&mid, SafetyState::Enabling);
        for _ in 0..5 {
            chk.push(&jumped, SafetyState::Running);
        }
        assert_eq!(chk.stats.violations, before);
    }
}
