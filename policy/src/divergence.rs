//! Divergence: a committed plan that the new observation makes implausible
//! (docs/design.md, "Divergence").
//!
//! `simple`, `infer` and `train` assume the plan the controller committed is a useful guide
//! for the next chunk. When the world changes between two observations (an obstacle
//! appears across the arm's path, the target jumps), the plan heads where the policy would
//! no longer go, and pulling the chunk onto it is harmful. The reference model knows the
//! exact distribution of the new chunk: the delay region of the plan (`p = min(d_est, plan
//! frames)` frames, the part `train` imposes bit for bit) is scored against every component
//! of the new mixture by its squared Mahalanobis distance per value, over the arms' joints
//! (the hands' path, which an obstacle or a moved target changes; grippers, head and torso
//! follow the task's timing, about which consecutive chunks disagree with no change in the
//! world), each arm on its own, with [`FLOOR`] added to every variance (the robot's actual
//! state, which the new chunk starts from, lags the plan by the tracking error and the
//! limiter's rejoin, which the model's tight first frames do not allow for). The statistic
//! is the worse arm under the component that fits best ([`statistic`]); above the threshold
//! the chunk is sampled without the plan and marked diverged.

use core::fmt;

use crate::mixture::{MixtureError, TrajectoryMixture};

/// The default threshold on [`statistic`]: a plan whose delay region lies farther than this
/// (squared Mahalanobis distance per value, under the component that fits it best) from
/// everything the new observation predicts is diverged. How it was chosen, on which seeds,
/// is in docs/design.md ("Divergence").
pub const THRESHOLD: f64 = 25.0;

/// Variance added to every frame of every scored DoF, in the model's (normalised) units
/// squared: one unit, 1 % of a joint's range for the tasks.
pub const FLOOR: f64 = 1.0;

/// Whether a policy checks the committed plan, and against what threshold.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Divergence {
    /// Always follow the plan (the methods as published).
    Off,
    /// Sample without the plan, and mark the chunk, when [`statistic`] exceeds `threshold`.
    On {
        /// Threshold on the statistic.
        threshold: f64,
    },
}

/// Off: the threshold does not yet separate a changed world from the normal tasks' own
/// transitions (docs/design.md, "Divergence").
impl Default for Divergence {
    fn default() -> Self {
        Divergence::Off
    }
}

impl Divergence {
    /// On, with [`THRESHOLD`].
    pub const ON: Divergence = Divergence::On {
        threshold: THRESHOLD,
    };

    /// `on` ([`THRESHOLD`]) or `off`.
    #[must_use]
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "on" => Some(Divergence::ON),
            "off" => Some(Divergence::Off),
            _ => None,
        }
    }

    /// `on` or `off`.
    #[must_use]
    pub const fn as_str(self) -> &'static str {
        match self {
            Divergence::Off => "off",
            Divergence::On { .. } => "on",
        }
    }

    /// `true` if a plan with statistic `stat` is diverged.
    #[must_use]
    pub fn diverged(self, stat: f64) -> bool {
        match self {
            Divergence::Off => false,
            // A NaN statistic (it cannot be computed) is no evidence: follow the plan.
            Divergence::On { threshold } => stat > threshold,
        }
    }
}

impl fmt::Display for Divergence {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The statistic of a plan: the first `p` frames of `plan` (same units as `model`, the
/// distribution of the new chunk) scored against every component of `model`
/// ([`TrajectoryMixture::prefix_distances`] with [`FLOOR`]); per component, the largest
/// over `groups` (sets of DoF indices; every DoF as one group when empty) of the group's
/// squared distance per value; the smallest over the components. Below 1 for a plan that
/// follows one of the components to within its spread; 0 for an empty prefix.
///
/// # Errors
/// As [`TrajectoryMixture::prefix_distances`].
pub fn statistic(
    model: &TrajectoryMixture,
    plan: &[f64],
    p: usize,
    groups: &[Vec<usize>],
) -> Result<f64, MixtureError> {
    if p == 0 {
        return Ok(0.0);
    }
    let all: Vec<Vec<usize>> = vec![(0..model.dof()).collect()];
    let groups = if groups.is_empty() { &all[..] } else { groups };
    let fit = model.prefix_distances(plan, p, FLOOR)?;
    Ok(fit
        .iter()
        .map(|per_dof| {
            groups
                .iter()
                .filter(|g| !g.is_empty())
                .map(|g| {
                    let sum: f64 = g.iter().filter_map(|d| per_dof.get(*d)).sum();
                    sum / (p * g.len()) as f64
                })
                .fold(0.0, f64::max)
        })
        .fold(f64::INFINITY, f64::min))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mixture::GaussianComponent;
    use nalgebra::DMatrix;

    /// Two modes of a 1-DoF, 6-frame trajectory: up or down from 0.
    fn model(frames: usize) -> TrajectoryMixture {
        let kernel = DMatrix::from_fn(frames, frames, |i, j| {
            let d = i as f64 - j as f64;
            0.01 * (-0.5 * d * d / 4.0).exp() + if i == j { 1e-4 } else { 0.0 }
        });
        let mode = |slope: f64| GaussianComponent {
            weight: 0.5,
            mean: (0..frames).map(|j| slope * j as f64).collect(),
            cov: vec![kernel.clone()],
        };
        TrajectoryMixture::new(frames, 1, &[mode(0.1), mode(-0.1)]).unwrap()
    }

    #[test]
    fn a_plan_of_either_mode_is_plausible_one_of_neither_is_not() {
        let m = model(6);
        let up: Vec<f64> = (0..3).map(|j| 0.1 * j as f64).collect();
        let down: Vec<f64> = up.iter().map(|x| -x).collect();
        // Far from both modes: a third way the new observation no longer allows.
        let away: Vec<f64> = (0..3).map(|j| 5.0 + 4.0 * j as f64).collect();
        let on = Divergence::ON;
        for plan in [&up, &down] {
            let s = statistic(&m, plan, 3, &[]).unwrap();
            assert!(s < 1e-9, "{s}");
            assert!(!on.diverged(s));
        }
        let s = statistic(&m, &away, 3, &[vec![0]]).unwrap();
        assert!(s > THRESHOLD, "{s}");
        assert!(on.diverged(s));
        assert!(!Divergence::Off.diverged(s));
        assert_eq!(statistic(&m, &[], 0, &[]).unwrap(), 0.0);
        assert!(!on.diverged(f64::NAN));
    }

    #[test]
    fn names() {
        for d in [Divergence::Off, Divergence::ON] {
            assert_eq!(Divergence::from_name(d.as_str()), Some(d));
        }
        assert_eq!(Divergence::from_name("maybe"), None);
    }
}
