//! Divergence: a committed plan that the new observation rules out (docs/design.md,
//! "Divergence").
//!
//! `simple`, `infer` and `train` assume the plan the controller committed is a useful guide
//! for the next chunk. When the world changes between two observations (an obstacle
//! appears across the arm's path), the plan heads where the policy would no longer go, and
//! pulling the chunk onto it is harmful.
//!
//! The reference world action model's chunks never bring a hand into an obstacle it has
//! observed: under the new observation, the likelihood of a plan that does is zero, however
//! well it fits the mixture's Gaussian modes (whose spread, measured, admits the obsolete
//! plan as readily as the normal tasks' own disagreements, docs/design.md). The check is
//! that support: the committed plan's [`clearance`], the smallest distance from either hand
//! to the surface of an obstacle the observation shows, over every frame of the plan. A
//! plan whose clearance falls below the threshold is diverged: the chunk is sampled without
//! it and marked.

use core::fmt;

/// The default threshold on the clearance, m: a plan that brings a hand within this
/// distance of an observed obstacle's contact radius is diverged (0: only a plan that
/// touches it). How it was chosen, on which seeds, is in docs/design.md ("Divergence").
pub const MARGIN_M: f64 = 0.02;

/// Whether a policy checks the committed plan, and against what threshold.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Divergence {
    /// Always follow the plan (the methods as published).
    Off,
    /// Sample without the plan, and mark the chunk, when its clearance is below
    /// `margin_m`.
    On {
        /// Threshold on the clearance, m.
        margin_m: f64,
    },
}

/// Off: the methods as published.
impl Default for Divergence {
    fn default() -> Self {
        Divergence::Off
    }
}

impl Divergence {
    /// On, with [`MARGIN_M`].
    pub const ON: Divergence = Divergence::On { margin_m: MARGIN_M };

    /// `on` ([`MARGIN_M`]), `on:M` (a margin of `M` m, finite and not negative) or `off`.
    #[must_use]
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "on" => Some(Divergence::ON),
            "off" => Some(Divergence::Off),
            _ => {
                let margin_m: f64 = name.strip_prefix("on:")?.parse().ok()?;
                (margin_m.is_finite() && margin_m >= 0.0).then_some(Divergence::On { margin_m })
            }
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

    /// `true` for [`Divergence::On`].
    #[must_use]
    pub const fn is_on(self) -> bool {
        matches!(self, Divergence::On { .. })
    }

    /// `true` if a plan of clearance `clearance_m` is diverged. `None` (the observation
    /// shows nothing the plan could meet) and NaN are no evidence: follow the plan.
    #[must_use]
    pub fn diverged(self, clearance_m: Option<f64>) -> bool {
        match (self, clearance_m) {
            (Divergence::On { margin_m }, Some(c)) => c < margin_m,
            _ => false,
        }
    }
}

impl fmt::Display for Divergence {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// An obstacle as the observation shows it: a sphere the hands must not touch.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sphere {
    /// Centre, m.
    pub centre: [f64; 3],
    /// Contact radius, m: the obstacle's own radius plus the hand's.
    pub radius: f64,
}

/// The clearance of a hand path: the smallest `|hand − centre| − radius` over every point
/// of `hands` and every sphere of `obstacles`, m; negative where a hand enters one; `None`
/// when either is empty.
#[must_use]
pub fn clearance(hands: impl IntoIterator<Item = [f64; 3]>, obstacles: &[Sphere]) -> Option<f64> {
    if obstacles.is_empty() {
        return None;
    }
    hands
        .into_iter()
        .flat_map(|h| {
            obstacles.iter().map(move |o| {
                let d: f64 = h.iter().zip(&o.centre).map(|(a, b)| (a - b).powi(2)).sum();
                d.sqrt() - o.radius
            })
        })
        .reduce(f64::min)
}

#[cfg(test)]
mod tests {
    use super::*;

    const BALL: Sphere = Sphere {
        centre: [0.5, 0.0, 1.0],
        radius: 0.07,
    };

    /// A hand moving along x at 1 cm a frame, from `x0`, `n` frames.
    fn line(x0: f64, n: usize) -> impl Iterator<Item = [f64; 3]> {
        (0..n).map(move |j| [x0 + 0.01 * j as f64, 0.0, 1.0])
    }

    #[test]
    fn a_plan_through_the_obstacle_is_diverged_one_that_stops_short_is_not() {
        let on = Divergence::ON;
        // From 30 cm before the centre, 20 frames: ends 11 cm before it, 4 cm clear.
        let short = clearance(line(0.2, 20), &[BALL]).unwrap();
        assert!((short - 0.04).abs() < 1e-9, "{short}");
        assert!(!on.diverged(Some(short)));
        // 26 frames: reaches 5 cm before the centre, inside the contact radius.
        let into = clearance(line(0.2, 26), &[BALL]).unwrap();
        assert!(into < 0.0, "{into}");
        assert!(on.diverged(Some(into)));
        assert!(!Divergence::Off.diverged(Some(into)));
        // Within the margin but not touching: diverged with the margin, not without.
        let near = clearance(line(0.2, 23), &[BALL]).unwrap();
        assert!(near > 0.0 && near < MARGIN_M, "{near}");
        assert!(on.diverged(Some(near)));
        assert!(!Divergence::On { margin_m: 0.0 }.diverged(Some(near)));
    }

    #[test]
    fn nothing_observed_is_no_evidence() {
        assert_eq!(clearance(line(0.0, 10), &[]), None);
        assert_eq!(clearance(core::iter::empty(), &[BALL]), None);
        assert!(!Divergence::ON.diverged(None));
        assert!(!Divergence::ON.diverged(Some(f64::NAN)));
    }

    #[test]
    fn names() {
        for d in [Divergence::Off, Divergence::ON] {
            assert_eq!(Divergence::from_name(d.as_str()), Some(d));
        }
        assert_eq!(
            Divergence::from_name("on:0.04"),
            Some(Divergence::On { margin_m: 0.04 })
        );
        for bad in ["maybe", "on:", "on:-0.01", "on:NaN", "on:inf", "on0.02"] {
            assert_eq!(Divergence::from_name(bad), None, "{bad}");
        }
    }
}
