//! `obstacle`: the world changes under the committed plan.
//!
//! The right hand goes to a start point `A`, then carries along the straight line to a goal
//! `B` at a steady 10 cm/s. At a seeded time after the carry started (0.5–2 s), an obstacle
//! (a sphere) appears on the line 25 cm ahead of the hand. Every observation from then on
//! shows it, and the model's modes go around it: over the top, or in front of it (toward
//! the robot); once the hand is beside or above it, on to `B`. A chunk committed to the plan
//! from before the change heads straight into it: the hand touching the obstacle (its centre
//! within [`COLLISION_RADIUS_M`]: the sphere's 5 cm and the hand's 2 cm) is a terminal
//! failure. Milestones: `at_start` (within 3 cm of `A`), `at_goal` (within 3 cm of `B` for
//! 0.3 s). Only the hand is checked against the obstacle, not the links of the arm.

use rand::Rng;

use super::{add, dist, scale, sub, Intent, Mode, Target, TaskWorld, RIGHT, V3};
use crate::noise::rng_for;

/// Length of a trial, s.
pub const DURATION_S: f64 = 12.0;
/// The milestones.
pub const MILESTONES: [&str; 2] = ["at_start", "at_goal"];
/// The hand touches the obstacle when the obstacle's centre is this close, m.
pub const COLLISION_RADIUS_M: f64 = 0.07;

/// Where the carry starts and ends, m.
const START: V3 = [0.55, -0.05, 0.95];
/// The goal: the end of the line, m.
const GOAL: V3 = [0.40, -0.50, 0.95];
/// Speed of the carry along the line, m/s.
const CARRY_SPEED: f64 = 0.10;
/// A point counts as reached this close, m…
const REACHED_M: f64 = 0.03;
/// …and the goal once the hand has stayed there this long, s.
const GOAL_DWELL_S: f64 = 0.3;
/// How far ahead of the hand, along the line, the obstacle appears, m.
const AHEAD_M: f64 = 0.25;
/// The way over the obstacle, and the way in front of it, from its centre, m.
const OVER_M: f64 = 0.15;
const FRONT_M: f64 = 0.14;
/// Beside or above the obstacle by this much, and no longer before it: on to the goal.
const CLEAR_M: f64 = 0.10;

/// When the world changed, and where the obstacle is.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ObstacleEvent {
    /// Task time it appeared, s.
    pub t_s: f64,
    /// Its centre, m.
    pub centre: [f64; 3],
}

#[derive(Clone, Debug)]
pub(super) struct Obstacle {
    /// Seconds after the carry starts at which the obstacle appears.
    delay_s: f64,
    appeared: Option<ObstacleEvent>,
    dwell_s: f64,
}

impl Obstacle {
    pub(super) fn new(seed: u64) -> Self {
        let mut rng = rng_for(seed, 0x7a5c_0004);
        Obstacle {
            delay_s: rng.gen_range(0.5..2.0),
            appeared: None,
            dwell_s: 0.0,
        }
    }
}

/// Unit vector along the line and its length.
fn line() -> (V3, f64) {
    let d = sub(GOAL, START);
    let l = super::norm(d);
    (scale(d, 1.0 / l), l)
}

/// Distance of `p` along the line from `START`.
fn along(p: V3) -> f64 {
    let (u, _) = line();
    let d = sub(p, START);
    d[0] * u[0] + d[1] * u[1] + d[2] * u[2]
}

/// The points the workspace must hold: the line, and the ways around any obstacle on it.
pub(super) fn workspace_points() -> Vec<V3> {
    let (u, l) = line();
    let front = front_dir();
    let mut pts = vec![START, GOAL];
    for k in 0..=4 {
        let c = add(START, scale(u, l * f64::from(k) / 4.0));
        pts.push(add(c, [0.0, 0.0, OVER_M]));
        pts.push(add(c, scale(front, FRONT_M)));
    }
    pts
}

/// Horizontal unit vector across the line, toward the robot.
fn front_dir() -> V3 {
    let (u, _) = line();
    let h = u[0].hypot(u[1]);
    // Perpendicular to (ux, uy) in the plane, the one with negative x (toward the robot).
    let (px, py) = (-u[1] / h, u[0] / h);
    if px <= 0.0 {
        [px, py, 0.0]
    } else {
        [-px, -py, 0.0]
    }
}

impl TaskWorld {
    /// `obstacle`: when the world changed and where the obstacle is, once it has.
    #[must_use]
    pub fn obstacle(&self) -> Option<ObstacleEvent> {
        match &self.scene {
            super::Scene::Obstacle(o) => o.appeared,
            _ => None,
        }
    }

    pub(super) fn step_obstacle(&mut self, o: &mut Obstacle, hands: [V3; 2], dt: f64) {
        let hand = hands[RIGHT];
        if dist(hand, START) < REACHED_M {
            self.reach(0);
        }
        let started = self.milestones.first().and_then(|m| m.done_s);
        if let Some(t0) = started {
            if o.appeared.is_none() && !self.options.unchanged && self.t_s >= t0 + o.delay_s {
                let (u, l) = line();
                let at = (along(hand).max(0.0) + AHEAD_M).min(l - 0.08);
                o.appeared = Some(ObstacleEvent {
                    t_s: self.t_s,
                    centre: add(START, scale(u, at)),
                });
            }
        }
        if let Some(e) = o.appeared {
            if dist(hand, e.centre) < COLLISION_RADIUS_M {
                self.fail("hand hit the obstacle");
                return;
            }
        }
        if self.done(0) && dist(hand, GOAL) < REACHED_M {
            o.dwell_s += dt;
            if o.dwell_s >= GOAL_DWELL_S {
                self.reach(1);
            }
        } else {
            o.dwell_s = 0.0;
        }
    }

    pub(super) fn obstacle_modes(&self, o: &Obstacle, t: f64, hands: [V3; 2]) -> Vec<Mode> {
        let hand = hands[RIGHT];
        let seen = o.appeared.filter(|e| t >= e.t_s);
        let started = self.milestones.first().and_then(|m| m.done_s);
        let mode = |w: f64, target: Target, detour: V3| {
            let mut m = Mode::idle(w);
            m.look = Some(GOAL);
            let mut i = Intent::to(target, None);
            i.detour = detour;
            m.arms[RIGHT] = i;
            m
        };
        let higher = [0.0, 0.0, 0.04];
        let Some(t0) = started else {
            return vec![
                mode(0.7, Target::Point(START), [0.0; 3]),
                mode(0.3, Target::Point(START), higher),
            ];
        };
        match seen {
            Some(e) if along(hand) < along(e.centre) - 0.02 || dist(hand, e.centre) < CLEAR_M => {
                // Around it: over the top, or in front of it.
                vec![
                    mode(
                        0.5,
                        Target::Point(add(e.centre, [0.0, 0.0, OVER_M])),
                        [0.0; 3],
                    ),
                    mode(
                        0.5,
                        Target::Point(add(e.centre, scale(front_dir(), FRONT_M))),
                        [0.0; 3],
                    ),
                ]
            }
            Some(_) => vec![
                mode(0.7, Target::Point(GOAL), [0.0; 3]),
                mode(0.3, Target::Point(GOAL), higher),
            ],
            None => {
                let (u, l) = line();
                let s = (CARRY_SPEED * (t - t0)).clamp(0.0, l);
                let carry = Target::Moving {
                    at_obs: add(START, scale(u, s)),
                    velocity: scale(u, CARRY_SPEED),
                    lead_s: 0.7,
                    until_s: (l - s) / CARRY_SPEED,
                };
                vec![mode(0.7, carry, [0.0; 3]), mode(0.3, carry, higher)]
            }
        }
    }
}
