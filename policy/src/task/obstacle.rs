//! `obstacle`: the world changes under the committed plan.
//!
//! The right hand goes to a start point `A`, then carries along the straight line to a goal
//! `B` at a steady 10 cm/s. At a seeded time after the carry started (1.2–2 s, when chunks
//! observed during the carry run), an obstacle (a sphere) appears on the line 30 cm ahead of
//! the hand. Every observation from then on shows it, and the model's modes go around it:
//! over the top, or in front of it (toward the robot), first out to a point 17 or 16 cm off
//! the line 8 cm before the obstacle, then, once the hand is 70 % of the way out, to the
//! point as far off 8 cm past it; once the hand is past it and 10 cm clear, on to `B`. A
//! chunk committed to the plan from before the change heads straight into it: the hand
//! touching the obstacle (its centre within [`COLLISION_RADIUS_M`]: the sphere's 5 cm and
//! the hand's 2 cm) is a terminal failure. Milestones: `at_start` (within 3 cm of `A`),
//! `at_goal` (within 3 cm of `B` for 0.3 s). Only the hand is checked against the obstacle, not the links of the arm.

use rand::Rng;

use super::{add, dist, scale, sub, Intent, Mode, Target, TaskWorld, RIGHT, V3};
use crate::divergence::Sphere;
use crate::noise::rng_for;

/// Length of a trial, s.
pub const DURATION_S: f64 = 14.0;
/// The milestones.
pub const MILESTONES: [&str; 2] = ["at_start", "at_goal"];
/// The hand touches the obstacle when the obstacle's centre is this close, m.
pub const COLLISION_RADIUS_M: f64 = 0.07;

/// Where the carry starts and ends, m.
const START: V3 = [0.55, 0.10, 0.95];
/// The goal: the end of the line, m.
const GOAL: V3 = [0.40, -0.55, 0.95];
/// Speed of the carry along the line, m/s.
const CARRY_SPEED: f64 = 0.10;
/// A point counts as reached this close, m…
const REACHED_M: f64 = 0.03;
/// …and the goal once the hand has stayed there this long, s.
const GOAL_DWELL_S: f64 = 0.3;
/// How far ahead of the hand, along the line, the obstacle appears, m.
const AHEAD_M: f64 = 0.30;
/// The way over the obstacle, and the way in front of it, from its centre, m…
const OVER_M: f64 = 0.17;
const FRONT_M: f64 = 0.16;
/// …first this far before it along the line, then, once the hand is this share of the
/// way out, this far past it, m.
const NEAR_M: f64 = 0.08;
const OUT_SHARE: f64 = 0.7;
const PAST_M: f64 = 0.08;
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
            delay_s: rng.gen_range(1.2..2.0),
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
    /// The obstacles the observation at `t_obs_us` (controller clock) shows: the spheres
    /// the model's chunks keep the hands out of ([`crate::divergence`]). None but in
    /// `obstacle`, once it has appeared.
    #[must_use]
    pub fn obstacles_seen(&self, t_obs_us: u64) -> Vec<Sphere> {
        let t = self.task_time(t_obs_us);
        self.obstacle()
            .filter(|e| t >= e.t_s)
            .map(|e| Sphere {
                centre: e.centre,
                radius: COLLISION_RADIUS_M,
            })
            .into_iter()
            .collect()
    }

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
            Some(e) if along(hand) < along(e.centre) || dist(hand, e.centre) < CLEAR_M => {
                // Around it: over the top, or in front of it. First to the offset point on
                // its near side, then, once the hand is most of the way out, to the one past
                // it.
                let (u, _) = line();
                let off = sub(hand, add(START, scale(u, along(hand))));
                let way = |offset: V3| {
                    let out = (off[0] * offset[0] + off[1] * offset[1] + off[2] * offset[2])
                        / (offset[0].powi(2) + offset[1].powi(2) + offset[2].powi(2));
                    let side = if out < OUT_SHARE { -NEAR_M } else { PAST_M };
                    Target::Point(add(add(e.centre, scale(u, side)), offset))
                };
                vec![
                    mode(0.5, way([0.0, 0.0, OVER_M]), [0.0; 3]),
                    mode(0.5, way(scale(front_dir(), FRONT_M)), [0.0; 3]),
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::chunk::{ChunkRequest, DenoiseMethod};
    use crate::divergence::{Divergence, MARGIN_M};
    use crate::task::{Body, TaskKind, TaskOptions, TaskPolicy};

    /// Joint positions with the right hand at `p` (every other DoF mid-range).
    fn reach(body: &Body, p: V3) -> Vec<f64> {
        let mut q: Vec<f64> = body
            .ranges()
            .iter()
            .map(|(lo, hi)| 0.5 * (lo + hi))
            .collect();
        let arm = body.arms()[RIGHT];
        let [yaw, pitch, elbow] = arm.inverse(p);
        for (j, x) in [
            (0, yaw),
            (1, pitch),
            (2, 0.0),
            (3, elbow),
            (4, 0.0),
            (5, 0.0),
        ] {
            q[arm.joints[j]] = x;
        }
        q
    }

    /// A world whose obstacle has appeared: the hand reached `A`, then stood at the point
    /// `at` m along the line until the obstacle showed. Returns the world, the time of the
    /// last observation (µs) and the joint positions there.
    fn changed(seed: u64, at: f64) -> (TaskWorld, u64, Vec<f64>) {
        let mut w = TaskWorld::new(
            TaskKind::Obstacle,
            Body::default_robot(),
            TaskOptions::default(),
            seed,
        );
        let (u, _) = line();
        let start = reach(w.body(), START);
        w.observe(0, &start);
        let q = reach(w.body(), add(START, scale(u, at)));
        let mut t = 0;
        while w.obstacle().is_none() {
            t += 100_000;
            w.observe(t, &q);
            assert!(t < 5_000_000, "the obstacle never appeared");
        }
        (w, t, q)
    }

    /// A request of `method` whose committed plan is the hand's path through `points`.
    fn request(
        w: &TaskWorld,
        t: u64,
        q: &[f64],
        points: &[V3],
        method: DenoiseMethod,
    ) -> ChunkRequest {
        let (h, s) = (24, 4);
        ChunkRequest {
            request_id: 9,
            t_obs_us: t,
            state: q.to_vec(),
            d_est: 8,
            s,
            h,
            prefix: points.iter().flat_map(|p| reach(w.body(), *p)).collect(),
            weights: crate::weights::weights(method.default_schedule(), h, s, 8),
            method,
        }
    }

    #[test]
    fn a_plan_into_the_obstacle_is_dropped_and_one_around_it_is_kept() {
        let policy = |divergence| TaskPolicy {
            steps: 4,
            seed: 5,
            divergence,
        };
        for seed in [1, 2, 3] {
            let (w, t, q) = changed(seed, 0.10);
            let e = w.obstacle().unwrap();
            let (u, _) = line();
            let hand = add(START, scale(u, 0.10));
            assert!((dist(hand, e.centre) - AHEAD_M).abs() < 1e-9);
            // The obsolete plan: on along the line, into the obstacle's centre by its 20th
            // frame.
            let carry: Vec<V3> = (0..20)
                .map(|j| add(hand, scale(u, AHEAD_M * f64::from(j) / 19.0)))
                .collect();
            // A plan around it: up 17 cm while on along the line.
            let over: Vec<V3> = (0..20)
                .map(|j| {
                    let f = f64::from(j) / 19.0;
                    add(add(hand, scale(u, 0.30 * f)), [0.0, 0.0, OVER_M * f.sqrt()])
                })
                .collect();
            for method in [
                DenoiseMethod::Simple,
                DenoiseMethod::INFER,
                DenoiseMethod::Train,
            ] {
                let into = request(&w, t, &q, &carry, method);
                let dropped = policy(Divergence::ON).respond(&w, &into).unwrap();
                assert!(dropped.diverged, "{seed} {method:?}");
                let c = dropped.clearance_m.unwrap();
                assert!(c < MARGIN_M, "{c}");
                // Sampled as if no plan had been committed, with the same noise.
                let plain = ChunkRequest {
                    method: DenoiseMethod::None,
                    ..into.clone()
                };
                let none = policy(Divergence::ON).respond(&w, &plain).unwrap();
                assert_eq!(dropped.frames, none.frames);
                assert!(!none.diverged && none.clearance_m.is_none());
                // Handling off: the plan is followed, its clearance still reported.
                let kept = policy(Divergence::Off).respond(&w, &into).unwrap();
                assert!(!kept.diverged);
                assert_eq!(kept.clearance_m, Some(c));
                assert_ne!(kept.frames, dropped.frames);

                let around = request(&w, t, &q, &over, method);
                let followed = policy(Divergence::ON).respond(&w, &around).unwrap();
                assert!(!followed.diverged, "{seed} {method:?}");
                assert!(followed.clearance_m.unwrap() > MARGIN_M);
            }
        }
    }

    #[test]
    fn before_the_change_and_in_the_normal_tasks_there_is_nothing_to_check() {
        let (w, t, _) = changed(4, 0.05);
        let e = w.obstacle().unwrap();
        assert_eq!(w.obstacles_seen(t).len(), 1);
        // An observation from before the obstacle appeared does not show it.
        let before = w.t0_us.unwrap() + ((e.t_s - 0.05) * 1e6) as u64;
        assert!(w.obstacles_seen(before).is_empty());
        for kind in TaskKind::ALL {
            let w = TaskWorld::new(kind, Body::default_robot(), TaskOptions::default(), 4);
            assert!(w.obstacles_seen(t).is_empty(), "{kind}");
        }
    }
}
