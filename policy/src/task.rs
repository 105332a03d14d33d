//! Closed-loop evaluation tasks: observation-dependent trajectory models and scoring
//! (docs/design.md §6, online evaluation).
//!
//! Three tasks modelled on the paper's: `conveyor` (intercept items moving on a belt with
//! either hand), `placement` (put a held part into a slot within a tight tolerance and hold it
//! there before letting go) and `sequence` (a long chain of milestones: open a microwave
//! door, pick food from the table, put it inside, close the door, press start).
//!
//! A [`TaskWorld`] is the task's physical state and its scorer in one: fed the robot's
//! actual joint positions every servo tick ([`TaskWorld::observe`]), it moves the scene
//! (items on the belt, the door, grasped objects), records milestones with their times and
//! detects failures. From the same state it builds the reference world action model's
//! distribution over the next chunk ([`TaskWorld::mixture`]): a Gaussian mixture over
//! trajectories whose modes are the task's alternatives (which hand intercepts, which way
//! to approach, which sub-task comes first), weighted by how well each fits the observation.
//! Consecutive chunks can land in different modes; that is what the six methods must
//! reconcile. [`TaskPolicy`] samples chunks from it with `simple` / `infer` / `train`
//! guidance exactly as [`ReferencePolicy`](crate::model::ReferencePolicy) does, and can
//! drop a committed plan that runs into an obstacle the observation shows
//! ([`crate::divergence`]).
//!
//! # Kinematics
//! Each arm is a kinematic proxy of three of its seven joints: joint 1 turns the arm about
//! the vertical axis through its shoulder (yaw), joint 2 pitches the upper arm (0 =
//! horizontal, forward), joint 4 bends the elbow relative to it, so the hand lies in the
//! vertical plane at the yaw angle at `r = L₁cos q₂ + L₂cos(q₂ + q₄)`,
//! `z = L₁sin q₂ + L₂sin(q₂ + q₄)` from the shoulder (`L₁` = [`UPPER_ARM_M`], `L₂` =
//! [`FOREARM_M`]). Joint 7 is the hand's roll (the placement task scores it); joints 3, 5
//! and 6 hold their neutral 0. Cartesian goals become joint goals by the closed-form inverse
//! (elbow below the line from shoulder to hand), clamped to reach and joint limits. The
//! torso does not move the shoulders; the head looks at the current target.
//!
//! # Trajectory model
//! For every mode the goal of each DoF at frame `j` is `g(t_obs + j·Δ)` (goals may move:
//! a belt item is led by the arm's time constant, a part is lowered at a steady speed), and
//! the mean is the first-order approach from the observed state `q`:
//! `μ(0) = q`, `μ(j) = μ(j−1) + clip((1 − e^(−Δ/T))·(g(j) − μ(j−1)), ±v_cap·Δ)` (T = 0.7 s
//! for arm joints, 0.25 s for grippers; v_cap = 1 rad/s, a gripper's full range per second).
//! An arm a mode does not use holds where it is. The covariance per DoF is the
//! squared-exponential kernel of [`ModelConfig`](crate::model::ModelConfig) (length 4
//! frames, spread growing from a quarter of the amplitude at frame 0), with the arm
//! amplitude shrinking near a precise goal. Everything is deterministic given the seed.
//!
//! # Tasks, milestones, failures
//! - `conveyor` (20 s): three items enter the belt 0.5–1.5 s, 4–5 s and 7.5–8.5 s into the
//!   trial and cross the robot at about 9 cm/s. An item is caught when a hand stays within
//!   3.5 cm of it for 0.2 s; a hand touching it faster than 0.6 m/s relative to it knocks it
//!   off, and an item reaching the end of the belt is missed (both non-terminal). Milestones:
//!   `catch_1..3`. Modes: which hand, straight or from above; a hand is likelier the closer
//!   it is, and nearly excluded where it cannot reach.
//! - `placement` (20 s): the right hand holds a part; the slot's position (±4 cm) and roll
//!   (±0.5 rad) are seeded. Milestones: `above_slot` (within 3 cm over it), `inserted`
//!   (below the mouth within 12 mm), `settled` (within 12 mm and 0.06 rad of the bottom for
//!   0.5 s), `released` (gripper open while settled). Terminal failures: the part below the
//!   fixture's surface outside the opening (jammed), entering the slot faster than 0.25 m/s,
//!   opening the gripper before it is settled, or out of tolerance. Modes: over the top or
//!   low from the robot's side.
//! - `sequence` (40 s): `grasp_handle`, `open_door` (75°), `release_handle`, `grasp_food`,
//!   `food_inside`, `release_food`, `regrasp_door`, `close_door` (5°), `release_door`,
//!   `press_start`. The door turns with the left hand while held and slips if the hand
//!   strays 6 cm from the handle (non-terminal). Terminal failures: the right hand inside
//!   the microwave with the door under 55°, food let go neither inside nor at table height.
//!   Modes: door first or food first while both are open, and a higher path for the right
//!   hand.
//!
//! The score is the fraction of milestones reached (frozen at a terminal failure); the
//! completion time is the task time of the last milestone when all were reached.

use core::f64::consts::PI;
use core::fmt;

use nalgebra::DMatrix;
use rand::Rng;

use crate::chunk::{Chunk, ChunkRequest, DenoiseMethod};
use crate::mixture::{GaussianComponent, MixtureError, TrajectoryMixture};
use crate::model::{sample_method, ActionNormaliser, RespondError};
use crate::noise::rng_for;

/// Scale of the normalised action space of the tasks as a fraction of each DoF's range
/// ([`TaskWorld::normaliser`]).
pub const TASK_SCALE: f64 = 0.01;

/// Upper-arm length of the kinematic proxy, m.
pub const UPPER_ARM_M: f64 = 0.35;
/// Forearm and hand length of the kinematic proxy, m.
pub const FOREARM_M: f64 = 0.40;

/// Gripper fraction at or above which a gripper holds what it closed on.
pub const GRIP_CLOSED: f64 = 0.7;
/// Gripper fraction below which a held object is let go.
pub const GRIP_RELEASED: f64 = 0.5;
/// Gripper fraction at or below which a gripper counts as open.
pub const GRIP_OPEN: f64 = 0.3;

/// Servo ticks over which the hand velocity is differenced (the scorer's speed checks).
const VEL_WINDOW: usize = 5;

type V3 = [f64; 3];

fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn scale(a: V3, k: f64) -> V3 {
    [a[0] * k, a[1] * k, a[2] * k]
}
fn norm(a: V3) -> f64 {
    (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt()
}
fn dist(a: V3, b: V3) -> f64 {
    norm(sub(a, b))
}
/// Horizontal distance.
fn hdist(a: V3, b: V3) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}
/// `p` moved by a uniform draw in `[−r, r)` along x, then one along y.
fn jitter_xy(rng: &mut impl Rng, p: V3, r: f64) -> V3 {
    add(p, [rng.gen_range(-r..r), rng.gen_range(-r..r), 0.0])
}
/// Element `i` (0 or 1) of a pair.
fn pick(pair: &[V3; 2], i: usize) -> V3 {
    if i == 0 {
        pair[0]
    } else {
        pair[1]
    }
}
fn at(v: &[f64], i: usize) -> f64 {
    v.get(i).copied().unwrap_or(0.0)
}

/// The three tasks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum TaskKind {
    /// Intercept three items moving on a belt, with either hand.
    Conveyor,
    /// Put a held part into a slot within 12 mm and 0.06 rad, hold it, let go.
    Placement,
    /// Open the door, pick the food, put it in, close the door, press start: 10 milestones.
    Sequence,
    /// Carry the hand along a line while an obstacle appears across it at a seeded time:
    /// the world changes under the committed plan ([`obstacle`]). Not one of
    /// [`TaskKind::ALL`].
    Obstacle,
}

impl TaskKind {
    /// All three, in order.
    pub const ALL: [TaskKind; 3] = [TaskKind::Conveyor, TaskKind::Placement, TaskKind::Sequence];

    /// The name on the command line.
    #[must_use]
    pub const fn as_str(self) -> &'static str {
        match self {
            TaskKind::Conveyor => "conveyor",
            TaskKind::Placement => "placement",
            TaskKind::Sequence => "sequence",
            TaskKind::Obstacle => "obstacle",
        }
    }

    /// Parses a command-line name.
    #[must_use]
    pub fn from_name(name: &str) -> Option<Self> {
        TaskKind::ALL
            .into_iter()
            .chain([TaskKind::Obstacle])
            .find(|k| k.as_str() == name)
    }

    /// Length of a trial, virtual seconds: time enough for a smooth method to finish, not
    /// for one that stops while it waits for every chunk.
    #[must_use]
    pub const fn duration_s(self) -> f64 {
        match self {
            TaskKind::Conveyor => 20.0,
            TaskKind::Placement => 20.0,
            TaskKind::Sequence => 40.0,
            TaskKind::Obstacle => obstacle::DURATION_S,
        }
    }
}

/// Margin around a task's scene within which a hand's reference counts as inside the task's
/// workspace ([`TaskKind::workspace`]), m.
pub const WORKSPACE_MARGIN_M: f64 = 0.25;

impl TaskKind {
    /// The box (lower and upper corner, m) the task's hands work in: its scene (belt, slot
    /// with its seeded spread and approach height, door sweep, microwave, food, button,
    /// staging point), the resting hands and the hands at the zero pose the robot starts
    /// in, with [`WORKSPACE_MARGIN_M`] all round. A reference that takes a hand outside it
    /// has left the task, whatever the limiter then makes of it.
    #[must_use]
    pub fn workspace(self) -> ([f64; 3], [f64; 3]) {
        let reach = UPPER_ARM_M + FOREARM_M;
        let mut points: Vec<V3> = vec![
            REST[0],
            REST[1],
            add(SHOULDER_LEFT, [reach, 0.0, 0.0]),
            add(SHOULDER_RIGHT, [reach, 0.0, 0.0]),
        ];
        match self {
            TaskKind::Conveyor => {
                points.push([BELT_X, BELT_Y_IN, BELT_Z]);
                points.push([BELT_X, BELT_Y_OUT, BELT_Z]);
            }
            TaskKind::Placement => {
                for (dx, dy) in [(-0.04, -0.04), (0.04, 0.04)] {
                    points.push(add(SLOT, [dx, dy, PRE_HEIGHT]));
                    points.push(add(SLOT, [dx, dy, -SLOT_DEPTH]));
                }
            }
            TaskKind::Sequence => {
                points.push(add(HINGE, [DOOR_WIDTH, 0.0, 0.0]));
                points.push(add(HINGE, [0.0, -DOOR_WIDTH, 0.0]));
                points.extend([HINGE, INTERIOR, FOOD, BUTTON, STAGING]);
            }
            TaskKind::Obstacle => points.extend(obstacle::workspace_points()),
        }
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in &points {
            for ((l, h), x) in lo.iter_mut().zip(hi.iter_mut()).zip(p) {
                *l = l.min(x - WORKSPACE_MARGIN_M);
                *h = h.max(x + WORKSPACE_MARGIN_M);
            }
        }
        (lo, hi)
    }
}

impl fmt::Display for TaskKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Where an arm's joints and gripper sit in the DoF vector, and where its shoulder is.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ArmLayout {
    /// DoF index of joints 1..7 (yaw, pitch, 3, elbow, 5, 6, roll).
    pub joints: [usize; 7],
    /// DoF index of the gripper.
    pub gripper: usize,
    /// Shoulder position, m (x forward, y left, z up; the robot stands at the origin).
    pub shoulder: [f64; 3],
}

impl ArmLayout {
    /// The hand position for joint positions `q` (the whole DoF vector).
    #[must_use]
    pub fn end_effector(&self, q: &[f64]) -> [f64; 3] {
        let [yaw, pitch, _, elbow, ..] = self.joints;
        let (y, p, e) = (at(q, yaw), at(q, pitch), at(q, elbow));
        let r = UPPER_ARM_M * p.cos() + FOREARM_M * (p + e).cos();
        let z = UPPER_ARM_M * p.sin() + FOREARM_M * (p + e).sin();
        add(self.shoulder, [r * y.cos(), r * y.sin(), z])
    }

    /// `(yaw, pitch, elbow)` placing the hand at `p`, or as close as the arm reaches along
    /// the line from the shoulder.
    #[must_use]
    pub fn inverse(&self, p: [f64; 3]) -> [f64; 3] {
        let d = sub(p, self.shoulder);
        let r = d[0].hypot(d[1]);
        let yaw = if r > 1e-9 { d[1].atan2(d[0]) } else { 0.0 };
        let reach = r.hypot(d[2]);
        let max = UPPER_ARM_M + FOREARM_M - 1e-3;
        // The elbow joint range (±2.5 rad) sets the shortest reach.
        let min = (UPPER_ARM_M * UPPER_ARM_M
            + FOREARM_M * FOREARM_M
            + 2.0 * UPPER_ARM_M * FOREARM_M * (2.45f64).cos())
        .sqrt();
        let k = if reach > 1e-9 {
            reach.clamp(min, max) / reach
        } else {
            1.0
        };
        let (r, z) = if reach > 1e-9 {
            (r * k, d[2] * k)
        } else {
            (min, 0.0)
        };
        let reach = r.hypot(z);
        let l1 = UPPER_ARM_M;
        let l2 = FOREARM_M;
        let c = ((reach * reach - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)).clamp(-1.0, 1.0);
        let elbow = c.acos();
        let pitch = z.atan2(r) - (l2 * elbow.sin()).atan2(l1 + l2 * elbow.cos());
        [yaw, pitch, elbow]
    }
}

/// The robot as the tasks see it: DoF ranges and where the arms, grippers and head are.
#[derive(Clone, Debug, PartialEq)]
pub struct Body {
    ranges: Vec<(f64, f64)>,
    arms: [ArmLayout; 2],
    head: Option<[usize; 2]>,
}

/// Why a [`Body`] or a task could not be built.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum TaskError {
    /// A range is empty or not finite.
    #[error("a DoF range is empty or not finite")]
    Range,
    /// A joint or gripper index is outside the DoF vector, or used twice.
    #[error("an arm, gripper or head index is out of range or repeated")]
    Index,
}

impl Body {
    /// A body with `ranges` (one `(min, max)` per DoF), the left and right arm, and the head
    /// (pan, tilt) if it has one.
    ///
    /// # Errors
    /// See [`TaskError`].
    pub fn new(
        ranges: Vec<(f64, f64)>,
        left: ArmLayout,
        right: ArmLayout,
        head: Option<[usize; 2]>,
    ) -> Result<Self, TaskError> {
        if ranges
            .iter()
            .any(|(lo, hi)| !(lo.is_finite() && hi.is_finite() && lo < hi))
        {
            return Err(TaskError::Range);
        }
        let mut used: Vec<usize> = Vec::new();
        for arm in [&left, &right] {
            used.extend(arm.joints);
            used.push(arm.gripper);
        }
        used.extend(head.iter().flatten());
        let n = used.len();
        used.sort_unstable();
        used.dedup();
        if used.len() != n || used.iter().any(|&i| i >= ranges.len()) {
            return Err(TaskError::Index);
        }
        Ok(Body {
            ranges,
            arms: [left, right],
            head,
        })
    }

    /// The default robot (`configs/bimanual.toml`): arm_left 0..7, arm_right 7..14, torso
    /// 14..16, head 16..18, gripper_left 18, gripper_right 19 (grippers in %).
    #[must_use]
    pub fn default_robot() -> Self {
        let arm = [(-3.0, 3.0), (-2.0, 2.0), (-3.0, 3.0), (-2.5, 2.5)];
        let wrist = [(-3.0, 3.0), (-2.0, 2.0), (-3.0, 3.0)];
        let mut ranges = Vec::new();
        for _ in 0..2 {
            ranges.extend(arm);
            ranges.extend(wrist);
        }
        ranges.extend([(0.0, 0.5), (-0.5, 0.5), (-1.5, 1.5), (-1.0, 1.0)]);
        ranges.extend([(0.0, 100.0), (0.0, 100.0)]);
        let left = ArmLayout {
            joints: [0, 1, 2, 3, 4, 5, 6],
            gripper: 18,
            shoulder: SHOULDER_LEFT,
        };
        let right = ArmLayout {
            joints: [7, 8, 9, 10, 11, 12, 13],
            gripper: 19,
            shoulder: SHOULDER_RIGHT,
        };
        Body {
            ranges,
            arms: [left, right],
            head: Some([16, 17]),
        }
    }

    /// DoF count.
    #[must_use]
    pub fn dof(&self) -> usize {
        self.ranges.len()
    }

    /// `(min, max)` per DoF.
    #[must_use]
    pub fn ranges(&self) -> &[(f64, f64)] {
        &self.ranges
    }

    /// The left and right arm.
    #[must_use]
    pub fn arms(&self) -> &[ArmLayout; 2] {
        &self.arms
    }

    fn range(&self, d: usize) -> (f64, f64) {
        self.ranges.get(d).copied().unwrap_or((-1.0, 1.0))
    }

    /// Gripper opening of arm `a` as a fraction of its range (0 open, 1 closed).
    fn grip(&self, a: usize, q: &[f64]) -> f64 {
        let Some(arm) = self.arms.get(a) else {
            return 0.0;
        };
        let (lo, hi) = self.range(arm.gripper);
        (at(q, arm.gripper) - lo) / (hi - lo)
    }

    /// Clamps `x` into the range of DoF `d` with a margin of 0.1 % of the range.
    fn clamp(&self, d: usize, x: f64) -> f64 {
        let (lo, hi) = self.range(d);
        let m = 1e-3 * (hi - lo);
        x.clamp(lo + m, hi - m)
    }
}

/// Shoulder of the default robot's left arm, m.
pub const SHOULDER_LEFT: [f64; 3] = [0.0, 0.20, 1.20];
/// Shoulder of the default robot's right arm, m.
pub const SHOULDER_RIGHT: [f64; 3] = [0.0, -0.20, 1.20];
/// Where the head looks from, m.
const HEAD: V3 = [0.0, 0.0, 1.45];
/// Resting hand positions (left, right), clear of every task's workspace.
const REST: [V3; 2] = [[0.25, 0.35, 0.85], [0.25, -0.35, 0.85]];

const LEFT: usize = 0;
const RIGHT: usize = 1;

// ---------------------------------------------------------------------------------------
// Scores.

/// One milestone and when it was reached.
#[derive(Clone, Debug, PartialEq)]
pub struct Milestone {
    /// Its name.
    pub name: &'static str,
    /// Task time when it was reached, s.
    pub done_s: Option<f64>,
}

/// Something that went wrong, at a task time.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Incident {
    /// Task time, s.
    pub t_s: f64,
    /// What happened.
    pub what: &'static str,
}

/// The result of a trial so far.
#[derive(Clone, Debug, PartialEq)]
pub struct TaskScore {
    /// Fraction of milestones reached, 0..1 (frozen at a terminal failure).
    pub score: f64,
    /// Every milestone reached.
    pub completed: bool,
    /// Task time of the last milestone when completed, s.
    pub completion_s: Option<f64>,
    /// The failure that ended the trial, if any.
    pub failure: Option<Incident>,
    /// Non-terminal incidents (an item knocked off or missed, a slipped grasp).
    pub incidents: Vec<Incident>,
    /// The milestones in order.
    pub milestones: Vec<Milestone>,
}

// ---------------------------------------------------------------------------------------
// Scenes.

/// Conveyor geometry: the belt runs along −y in front of the robot.
const BELT_X: f64 = 0.45;
const BELT_Z: f64 = 0.85;
const BELT_Y_IN: f64 = 0.55;
const BELT_Y_OUT: f64 = -0.55;
const BELT_SPEED: f64 = 0.09;
const CONVEYOR_ITEMS: usize = 3;
/// A hand this close to an item holds it, if slow enough relative to it…
const CATCH_RADIUS: f64 = 0.035;
/// …for this long.
const CATCH_DWELL_S: f64 = 0.2;
/// A hand faster than this relative to an item it touches knocks it off the belt.
const KNOCK_SPEED: f64 = 0.6;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum ItemState {
    OnBelt,
    Caught,
    Knocked,
    Missed,
}

#[derive(Clone, Debug)]
struct Item {
    spawn_s: f64,
    state: ItemState,
    dwell_s: f64,
}

#[derive(Clone, Debug)]
struct Conveyor {
    x: f64,
    speed: f64,
    items: Vec<Item>,
}

impl Conveyor {
    fn new(seed: u64) -> Self {
        let mut rng = rng_for(seed, 0x7a5c_0001);
        let x = BELT_X + rng.gen_range(-0.03..0.03);
        let speed = BELT_SPEED * rng.gen_range(0.9..1.1);
        let items = (0..CONVEYOR_ITEMS)
            .map(|i| Item {
                spawn_s: 0.5 + 3.5 * i as f64 + rng.gen_range(0.0..1.0),
                state: ItemState::OnBelt,
                dwell_s: 0.0,
            })
            .collect();
        Conveyor { x, speed, items }
    }

    fn pos(&self, item: &Item, t: f64) -> V3 {
        let y = BELT_Y_IN - self.speed * (t - item.spawn_s).max(0.0);
        [self.x, y, BELT_Z]
    }

    fn velocity(&self) -> V3 {
        [0.0, -self.speed, 0.0]
    }
}

/// Placement: the slot's mouth and what counts as in it.
const SLOT: V3 = [0.50, -0.12, 0.85];
const SLOT_DEPTH: f64 = 0.03;
const SLOT_FINE_M: f64 = 0.012;
const SLOT_ROLL_TOL: f64 = 0.06;
const SLOT_DWELL_S: f64 = 0.5;
/// Entering the slot mouth faster than this (downward) is an impact.
const SLOT_ENTRY_SPEED: f64 = 0.25;
const PRE_HEIGHT: f64 = 0.08;
/// Half-width of the fixture the slot is cut into, m.
const SLOT_FIXTURE_M: f64 = 0.10;
/// Speed at which the policy lowers the part into the slot, m/s.
const INSERT_SPEED: f64 = 0.06;

#[derive(Clone, Debug)]
struct Placement {
    slot: V3,
    roll: f64,
    dwell_s: f64,
}

impl Placement {
    fn new(seed: u64) -> Self {
        let mut rng = rng_for(seed, 0x7a5c_0002);
        Placement {
            slot: jitter_xy(&mut rng, SLOT, 0.04),
            roll: rng.gen_range(-0.5..0.5),
            dwell_s: 0.0,
        }
    }

    /// The bottom of the slot: where the part's reference point ends up.
    fn goal(&self) -> V3 {
        add(self.slot, [0.0, 0.0, -SLOT_DEPTH])
    }
}

/// Sequence geometry: a microwave on the table, its door hinged on the left.
const HINGE: V3 = [0.45, 0.22, 1.00];
const DOOR_WIDTH: f64 = 0.22;
const DOOR_OPEN: f64 = 75.0 * PI / 180.0;
const DOOR_MAX: f64 = 85.0 * PI / 180.0;
const DOOR_CLOSED: f64 = 5.0 * PI / 180.0;
/// The door must be open at least this far for a hand to pass.
const DOOR_PASS: f64 = 55.0 * PI / 180.0;
const INTERIOR: V3 = [0.60, 0.11, 0.95];
const FOOD: V3 = [0.38, -0.30, 0.82];
const BUTTON: V3 = [0.44, -0.05, 1.02];
const STAGING: V3 = [0.30, -0.15, 1.00];
const TABLE_Z: f64 = 0.82;
const GRASP_RADIUS: f64 = 0.03;
const SLIP_RADIUS: f64 = 0.06;
const BUTTON_DWELL_S: f64 = 0.3;

const SEQUENCE: [&str; 10] = [
    "grasp_handle",
    "open_door",
    "release_handle",
    "grasp_food",
    "food_inside",
    "release_food",
    "regrasp_door",
    "close_door",
    "release_door",
    "press_start",
];

#[derive(Clone, Copy, Debug, PartialEq)]
enum Food {
    OnTable(V3),
    Held,
    Inside,
    Dropped,
}

#[derive(Clone, Debug)]
struct Sequence {
    door: f64,
    door_held: bool,
    food: Food,
    button_s: f64,
}

impl Sequence {
    fn new(seed: u64) -> Self {
        let mut rng = rng_for(seed, 0x7a5c_0003);
        Sequence {
            door: 0.0,
            door_held: false,
            food: Food::OnTable(jitter_xy(&mut rng, FOOD, 0.03)),
            button_s: 0.0,
        }
    }

    fn handle(angle: f64) -> V3 {
        [
            HINGE[0] - DOOR_WIDTH * angle.sin(),
            HINGE[1] - DOOR_WIDTH * angle.cos(),
            HINGE[2],
        ]
    }

    /// `true` if `p` is inside the microwave (behind the door plane).
    fn inside(p: V3) -> bool {
        p[0] > HINGE[0] + 0.02 && p[1] > HINGE[1] - DOOR_WIDTH && p[1] < HINGE[1]
    }
}

#[derive(Clone, Debug)]
enum Scene {
    Conveyor(Conveyor),
    Placement(Placement),
    Sequence(Sequence),
    Obstacle(obstacle::Obstacle),
}

// ---------------------------------------------------------------------------------------
// The world.

/// Options of a task world.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TaskOptions {
    /// Frame period `Δ` of the chunks, µs.
    pub frame_period_us: u64,
    /// Arm kernel amplitude at the end of a chunk, rad.
    pub arm_amplitude: f64,
    /// Point every Cartesian goal to the mirror image through the shoulder (behind the
    /// robot): a hopeless policy, to check that the scorer fails it.
    pub misdirected: bool,
    /// Denoise in the normalised action space of [`TaskWorld::normaliser`] instead of joint
    /// units (the default).
    pub normalise: bool,
    /// `obstacle`: the world does not change (the obstacle never appears), for the
    /// counterfactual the reaction time is measured against.
    pub unchanged: bool,
}

impl Default for TaskOptions {
    fn default() -> Self {
        TaskOptions {
            frame_period_us: 100_000,
            arm_amplitude: 0.04,
            misdirected: false,
            normalise: true,
            unchanged: false,
        }
    }
}

/// A task's scene and scorer, fed the robot's actual positions every tick.
#[derive(Clone, Debug)]
pub struct TaskWorld {
    kind: TaskKind,
    body: Body,
    options: TaskOptions,
    scene: Scene,
    t0_us: Option<u64>,
    t_s: f64,
    /// Last hand positions, newest last, for the velocity estimate.
    hands: Vec<(f64, [V3; 2])>,
    hand_vel: [V3; 2],
    grip: [f64; 2],
    grip_prev: [f64; 2],
    milestones: Vec<Milestone>,
    failure: Option<Incident>,
    incidents: Vec<Incident>,
}

impl TaskWorld {
    /// A fresh trial of `kind` on `body`; `seed` places the scene (item timing, slot pose,
    /// food position).
    #[must_use]
    pub fn new(kind: TaskKind, body: Body, options: TaskOptions, seed: u64) -> Self {
        let (scene, names): (Scene, Vec<&'static str>) = match kind {
            TaskKind::Conveyor => (
                Scene::Conveyor(Conveyor::new(seed)),
                vec!["catch_1", "catch_2", "catch_3"],
            ),
            TaskKind::Placement => (
                Scene::Placement(Placement::new(seed)),
                vec!["above_slot", "inserted", "settled", "released"],
            ),
            TaskKind::Sequence => (Scene::Sequence(Sequence::new(seed)), SEQUENCE.to_vec()),
            TaskKind::Obstacle => (
                Scene::Obstacle(obstacle::Obstacle::new(seed)),
                obstacle::MILESTONES.to_vec(),
            ),
        };
        TaskWorld {
            kind,
            body,
            options,
            scene,
            t0_us: None,
            t_s: 0.0,
            hands: Vec::with_capacity(VEL_WINDOW + 1),
            hand_vel: [[0.0; 3]; 2],
            grip: [0.0; 2],
            grip_prev: [0.0; 2],
            milestones: names
                .into_iter()
                .map(|name| Milestone { name, done_s: None })
                .collect(),
            failure: None,
            incidents: Vec::new(),
        }
    }

    /// The task.
    #[must_use]
    pub fn kind(&self) -> TaskKind {
        self.kind
    }

    /// The body.
    #[must_use]
    pub fn body(&self) -> &Body {
        &self.body
    }

    /// Controller time of the first observation (task time 0), µs.
    #[must_use]
    pub fn start_us(&self) -> Option<u64> {
        self.t0_us
    }

    /// Task time of the last observation, s.
    #[must_use]
    pub fn time_s(&self) -> f64 {
        self.t_s
    }

    /// Hand positions (left, right) at the last observation, m.
    #[must_use]
    pub fn hands(&self) -> [[f64; 3]; 2] {
        self.hands.last().map_or([[0.0; 3]; 2], |(_, h)| *h)
    }

    fn task_time(&self, t_us: u64) -> f64 {
        let t0 = self.t0_us.unwrap_or(t_us);
        (t_us as f64 - t0 as f64) * 1e-6
    }

    fn done(&self, i: usize) -> bool {
        self.milestones.get(i).is_some_and(|m| m.done_s.is_some())
    }

    fn reach(&mut self, i: usize) {
        let t = self.t_s;
        if let Some(m) = self.milestones.get_mut(i) {
            if m.done_s.is_none() {
                m.done_s = Some(t);
            }
        }
    }

    fn fail(&mut self, what: &'static str) {
        if self.failure.is_none() {
            self.failure = Some(Incident {
                t_s: self.t_s,
                what,
            });
        }
    }

    fn incident(&mut self, what: &'static str) {
        self.incidents.push(Incident {
            t_s: self.t_s,
            what,
        });
    }

    /// The score so far.
    #[must_use]
    pub fn score(&self) -> TaskScore {
        let n = self.milestones.len().max(1);
        let done: Vec<f64> = self.milestones.iter().filter_map(|m| m.done_s).collect();
        let completed = done.len() == self.milestones.len() && self.failure.is_none();
        TaskScore {
            score: done.len() as f64 / n as f64,
            completed,
            completion_s: if completed {
                done.iter().copied().reduce(f64::max)
            } else {
                None
            },
            failure: self.failure,
            incidents: self.incidents.clone(),
            milestones: self.milestones.clone(),
        }
    }

    /// One servo tick: the robot's actual positions `actual` (one per DoF) at `t_us`
    /// (controller clock). Moves the scene and scores it. After a terminal failure the
    /// scene is frozen.
    pub fn observe(&mut self, t_us: u64, actual: &[f64]) {
        if self.t0_us.is_none() {
            self.t0_us = Some(t_us);
        }
        let t = self.task_time(t_us);
        let dt = (t - self.t_s).max(0.0);
        self.t_s = t;
        let [l, r] = self.body.arms;
        let now = [l.end_effector(actual), r.end_effector(actual)];
        if self.hands.last().is_some_and(|(t_last, _)| *t_last >= t) {
            // A repeated observation of the same instant replaces the previous one.
            self.hands.pop();
        }
        if self.hands.len() > VEL_WINDOW {
            self.hands.remove(0);
        }
        self.hands.push((t, now));
        if let Some((t_first, first)) = self.hands.first() {
            let span = t - t_first;
            if span > 0.0 {
                for ((v, p1), p0) in self.hand_vel.iter_mut().zip(now).zip(*first) {
                    *v = scale(sub(p1, p0), 1.0 / span);
                }
            }
        }
        self.grip_prev = self.grip;
        self.grip = [self.body.grip(LEFT, actual), self.body.grip(RIGHT, actual)];
        if self.failure.is_some() {
            return;
        }
        let mut scene = self.scene.clone();
        match &mut scene {
            Scene::Conveyor(c) => self.step_conveyor(c, now, dt),
            Scene::Placement(p) => self.step_placement(p, now, actual, dt),
            Scene::Sequence(s) => self.step_sequence(s, now, dt),
            Scene::Obstacle(o) => self.step_obstacle(o, now, dt),
        }
        self.scene = scene;
    }

    fn step_conveyor(&mut self, c: &mut Conveyor, hands: [V3; 2], dt: f64) {
        let t = self.t_s;
        let item_v = c.velocity();
        for i in 0..c.items.len() {
            let Some(item) = c.items.get(i).cloned() else {
                continue;
            };
            if item.state != ItemState::OnBelt || t < item.spawn_s {
                continue;
            }
            let p = c.pos(&item, t);
            let mut state = ItemState::OnBelt;
            let mut dwell = item.dwell_s;
            if p[1] < BELT_Y_OUT {
                state = ItemState::Missed;
                self.incident("item missed");
            } else {
                let touching: Vec<f64> = (0..2)
                    .filter(|&a| dist(pick(&hands, a), p) < CATCH_RADIUS)
                    .map(|a| norm(sub(pick(&self.hand_vel, a), item_v)))
                    .collect();
                if touching.iter().any(|&v| v > KNOCK_SPEED) {
                    state = ItemState::Knocked;
                    self.incident("item knocked off");
                } else if touching.is_empty() {
                    dwell = 0.0;
                } else {
                    dwell += dt;
                    if dwell >= CATCH_DWELL_S {
                        state = ItemState::Caught;
                        let caught = c
                            .items
                            .iter()
                            .filter(|it| it.state == ItemState::Caught)
                            .count();
                        self.reach(caught);
                    }
                }
            }
            if let Some(it) = c.items.get_mut(i) {
                it.state = state;
                it.dwell_s = dwell;
            }
        }
    }

    fn step_placement(&mut self, p: &mut Placement, hands: [V3; 2], q: &[f64], dt: f64) {
        let hand = hands[RIGHT];
        let roll = at(q, self.body.arms[RIGHT].joints[6]);
        let h_err = hdist(hand, p.slot);
        let grip = self.grip[RIGHT];
        if !self.done(2) && grip < GRIP_OPEN && self.grip_prev[RIGHT] >= GRIP_OPEN {
            self.fail("part dropped before it was settled");
            return;
        }
        // The fixture around the slot: below its surface anywhere but in the opening.
        if hand[2] < p.slot[2] - 0.005 && h_err > 0.02 && h_err < SLOT_FIXTURE_M {
            self.fail("part jammed against the slot's rim");
            return;
        }
        if h_err < 0.03 && hand[2] > p.slot[2] + 0.01 && hand[2] < p.slot[2] + 0.15 {
            self.reach(0);
        }
        if h_err < SLOT_FINE_M && hand[2] < p.slot[2] - 0.015 {
            if !self.done(1) && -self.hand_vel[RIGHT][2] > SLOT_ENTRY_SPEED {
                self.fail("part driven into the slot too fast");
                return;
            }
            self.reach(1);
        }
        let fine = dist(hand, p.goal()) < SLOT_FINE_M && (roll - p.roll).abs() < SLOT_ROLL_TOL;
        if fine && self.done(1) {
            p.dwell_s += dt;
            if p.dwell_s >= SLOT_DWELL_S {
                self.reach(2);
            }
        } else if !self.done(2) {
            p.dwell_s = 0.0;
        }
        if self.done(2) && grip <= GRIP_OPEN {
            if fine {
                self.reach(3);
            } else {
                self.fail("part released out of tolerance");
            }
        }
    }

    fn step_sequence(&mut self, s: &mut Sequence, hands: [V3; 2], dt: f64) {
        let [left, right] = hands;
        let [gl, gr] = self.grip;
        let [gl0, gr0] = self.grip_prev;
        // The door follows the left hand while held.
        if s.door_held {
            if gl < GRIP_RELEASED {
                s.door_held = false;
            } else {
                let a = (HINGE[0] - left[0]).atan2(HINGE[1] - left[1]);
                s.door = a.clamp(0.0, DOOR_MAX);
                if dist(left, Sequence::handle(s.door)) > SLIP_RADIUS {
                    s.door_held = false;
                    self.incident("handle slipped");
                }
            }
        } else if gl >= GRIP_CLOSED
            && gl0 < GRIP_CLOSED
            && dist(left, Sequence::handle(s.door)) < GRASP_RADIUS
        {
            s.door_held = true;
        }
        // The food follows the right hand while held.
        match s.food {
            Food::OnTable(p) => {
                if gr >= GRIP_CLOSED && gr0 < GRIP_CLOSED && dist(right, p) < GRASP_RADIUS {
                    s.food = Food::Held;
                }
            }
            Food::Held => {
                if gr < GRIP_RELEASED {
                    s.food = if dist(right, INTERIOR) < 0.04 && s.door >= DOOR_PASS {
                        Food::Inside
                    } else if right[2] < TABLE_Z + 0.04 && !Sequence::inside(right) {
                        Food::OnTable([right[0], right[1], TABLE_Z])
                    } else {
                        Food::Dropped
                    };
                }
            }
            Food::Inside | Food::Dropped => {}
        }
        if s.food == Food::Dropped {
            self.fail("food dropped");
            return;
        }
        if Sequence::inside(right) && s.door < DOOR_PASS {
            self.fail("hand hit the door");
            return;
        }
        if s.door_held {
            self.reach(0);
            if self.done(5) {
                self.reach(6);
            }
        }
        if s.door >= DOOR_OPEN {
            self.reach(1);
        }
        if self.done(1) && !s.door_held {
            self.reach(2);
        }
        if s.food == Food::Held {
            self.reach(3);
            if dist(right, INTERIOR) < 0.035 && s.door >= DOOR_PASS {
                self.reach(4);
            }
        }
        if s.food == Food::Inside {
            self.reach(3);
            self.reach(4);
            self.reach(5);
        }
        if self.done(6) && s.door <= DOOR_CLOSED {
            self.reach(7);
        }
        if self.done(7) && !s.door_held {
            self.reach(8);
        }
        if self.done(7) && s.door <= DOOR_CLOSED && dist(right, BUTTON) < 0.025 {
            s.button_s += dt;
            if s.button_s >= BUTTON_DWELL_S {
                self.reach(9);
            }
        } else {
            s.button_s = 0.0;
        }
    }

    // -----------------------------------------------------------------------------------
    // The world action model.

    /// The normalised action space the task's model denoises in when
    /// [`TaskOptions::normalise`] is set (the identity otherwise): per DoF,
    /// `c_d` the centre of its range and `s_d = TASK_SCALE·(max − min)`.
    ///
    /// A task's modes are its alternatives (which hand, which approach, which sub-task
    /// first), so the model's spread over modes and frames is the spread of the task's
    /// goals: scene-dependent, while the map must not depend on the observation. A fixed
    /// fraction of the range is the observation-free measure: over a trial of each task, the
    /// model's per-DoF standard deviation over modes and frames ranges from 0.2 % to 6.5 %
    /// of the range (the kernel alone: 0.7 % for the torso and head), root mean square
    /// 0.9 % over the arm joints and 1.4 % over all DoFs, so [`TASK_SCALE`] = 1 % puts the
    /// model at about one unit, the scale of the noise, where RTC guidance acts.
    #[must_use]
    pub fn normaliser(&self) -> ActionNormaliser {
        let dof = self.body.dof();
        if !self.options.normalise {
            return ActionNormaliser::identity(dof);
        }
        let (centre, scale) = self
            .body
            .ranges()
            .iter()
            .map(|&(lo, hi)| (0.5 * (lo + hi), TASK_SCALE * (hi - lo)))
            .unzip();
        // Body::new checks the ranges are finite and non-empty: the map exists.
        ActionNormaliser::new(centre, scale).unwrap_or_else(|| ActionNormaliser::identity(dof))
    }

    /// The reference world action model's distribution over the chunk observed at
    /// `t_obs_us` with the robot at `state`: `frames` frames of `Δ`, joint units.
    ///
    /// # Errors
    /// [`MixtureError`] if the state has the wrong length or is not finite.
    pub fn mixture(
        &self,
        t_obs_us: u64,
        state: &[f64],
        frames: usize,
    ) -> Result<TrajectoryMixture, MixtureError> {
        let components = self.components(t_obs_us, state, frames)?;
        TrajectoryMixture::new(frames, self.body.dof(), &components)
    }

    /// The same distribution in the normalised units of [`TaskWorld::normaliser`]: the
    /// model the sampler integrates.
    ///
    /// # Errors
    /// As [`TaskWorld::mixture`].
    pub fn normalised_mixture(
        &self,
        t_obs_us: u64,
        state: &[f64],
        frames: usize,
    ) -> Result<TrajectoryMixture, MixtureError> {
        let norm = self.normaliser();
        let components: Vec<GaussianComponent> = self
            .components(t_obs_us, state, frames)?
            .into_iter()
            .map(|c| GaussianComponent {
                weight: c.weight,
                mean: norm.to_normalised(&c.mean),
                cov: norm.covariances(&c.cov),
            })
            .collect();
        TrajectoryMixture::new(frames, self.body.dof(), &components)
    }

    fn components(
        &self,
        t_obs_us: u64,
        state: &[f64],
        frames: usize,
    ) -> Result<Vec<GaussianComponent>, MixtureError> {
        if state.len() != self.body.dof() {
            return Err(MixtureError::Shape);
        }
        if state.iter().any(|x| !x.is_finite()) {
            return Err(MixtureError::NonFinite);
        }
        let t = self.task_time(t_obs_us);
        let hands = [
            self.body.arms[LEFT].end_effector(state),
            self.body.arms[RIGHT].end_effector(state),
        ];
        let modes = match &self.scene {
            Scene::Conveyor(c) => self.conveyor_modes(c, t, hands),
            Scene::Placement(p) => self.placement_modes(p, hands),
            Scene::Sequence(s) => self.sequence_modes(s, hands),
            Scene::Obstacle(o) => self.obstacle_modes(o, t, hands),
        };
        Ok(modes
            .iter()
            .map(|m| self.component(m, t, state, hands, frames))
            .collect())
    }

    fn component(
        &self,
        mode: &Mode,
        t_obs: f64,
        state: &[f64],
        hands: [V3; 2],
        frames: usize,
    ) -> GaussianComponent {
        let dof = self.body.dof();
        let dt = self.options.frame_period_us as f64 * 1e-6;
        // Goal per DoF per frame: start from holding still.
        let mut goal: Vec<f64> = Vec::with_capacity(frames * dof);
        for j in 0..frames {
            let tj = t_obs + j as f64 * dt;
            let mut g = state.to_vec();
            for (a, arm) in self.body.arms.iter().enumerate() {
                let Some(intent) = mode.arms.get(a) else {
                    continue;
                };
                let Some(p) = intent.target.at(tj, t_obs, arm) else {
                    continue;
                };
                let p = if self.options.misdirected {
                    let s = arm.shoulder;
                    [2.0 * s[0] - p[0], 2.0 * s[1] - p[1], p[2]]
                } else {
                    p
                };
                let fade = ((dist(pick(&hands, a), p) - 0.03) / 0.15).clamp(0.0, 1.0);
                let [yaw, pitch, elbow] = arm.inverse(add(p, scale(intent.detour, fade)));
                let [j1, j2, j3, j4, j5, j6, j7] = arm.joints;
                for (d, x) in [
                    (j1, yaw),
                    (j2, pitch),
                    (j3, 0.0),
                    (j4, elbow),
                    (j5, 0.0),
                    (j6, 0.0),
                    (j7, intent.roll),
                ] {
                    if let Some(v) = g.get_mut(d) {
                        *v = self.body.clamp(d, x);
                    }
                }
                if let (Some(v), Some(grip)) = (g.get_mut(arm.gripper), intent.grip) {
                    let (lo, hi) = self.body.range(arm.gripper);
                    *v = lo + grip * (hi - lo);
                }
            }
            if let (Some([pan, tilt]), Some(look)) = (self.body.head, mode.look) {
                let d = sub(look, HEAD);
                for (i, x) in [
                    (pan, d[1].atan2(d[0])),
                    (tilt, d[2].atan2(d[0].hypot(d[1]))),
                ] {
                    if let Some(v) = g.get_mut(i) {
                        *v = self.body.clamp(i, x);
                    }
                }
            }
            goal.extend(g);
        }
        // First-order approach from the observed state, per DoF time constant, its speed
        // capped well below the joints' limits (a demonstrator moves at a comfortable pace).
        let tau: Vec<f64> = (0..dof).map(|d| self.time_constant(d)).collect();
        let cap: Vec<f64> = (0..dof).map(|d| self.speed_cap(d) * dt).collect();
        let mut mean = vec![0.0; frames * dof];
        let mut prev = state.to_vec();
        for (j, frame) in mean.chunks_mut(dof).enumerate() {
            for (d, m) in frame.iter_mut().enumerate() {
                let p = at(&prev, d);
                let x = if j == 0 {
                    p
                } else {
                    let alpha = 1.0 - (-dt / at(&tau, d)).exp();
                    let c = at(&cap, d);
                    p + (alpha * (at(&goal, j * dof + d) - p)).clamp(-c, c)
                };
                *m = x;
                if let Some(v) = prev.get_mut(d) {
                    *v = x;
                }
            }
        }
        let cov = (0..dof)
            .map(|d| kernel(frames, self.amplitude(d, mode)))
            .collect();
        GaussianComponent {
            weight: mode.weight,
            mean,
            cov,
        }
    }

    fn is_arm_joint(&self, d: usize) -> Option<usize> {
        self.body.arms.iter().position(|a| a.joints.contains(&d))
    }

    /// Largest speed of the mean, units/s: 1 rad/s for arm and head joints (half the
    /// default robot's slowest arm joint), the full range in 1 s for a gripper.
    fn speed_cap(&self, d: usize) -> f64 {
        if self.body.arms.iter().any(|a| a.gripper == d) {
            let (lo, hi) = self.body.range(d);
            hi - lo
        } else {
            1.0
        }
    }

    fn time_constant(&self, d: usize) -> f64 {
        if self.is_arm_joint(d).is_some() {
            0.7
        } else if self.body.arms.iter().any(|a| a.gripper == d) {
            0.25
        } else {
            0.6
        }
    }

    fn amplitude(&self, d: usize, mode: &Mode) -> f64 {
        if let Some(a) = self.is_arm_joint(d) {
            let s = mode.arms.get(a).map_or(1.0, |i| i.spread);
            self.options.arm_amplitude * s
        } else {
            let (lo, hi) = self.body.range(d);
            0.01 * (hi - lo)
        }
    }

    fn conveyor_modes(&self, c: &Conveyor, t: f64, hands: [V3; 2]) -> Vec<Mode> {
        // The most urgent item still on the belt (spawned or about to be).
        let target = c
            .items
            .iter()
            .filter(|it| it.state == ItemState::OnBelt && it.spawn_s < t + 1.5)
            .min_by(|a, b| a.spawn_s.total_cmp(&b.spawn_s));
        let Some(item) = target else {
            return vec![Mode::idle(1.0)];
        };
        let p = c.pos(item, t);
        let entered = t >= item.spawn_s;
        // Lead the item by the arm's time constant, so the first-order approach meets it.
        let target = if entered {
            Target::Moving {
                at_obs: p,
                velocity: c.velocity(),
                lead_s: 0.7,
                until_s: ((p[1] - BELT_Y_OUT) / c.speed).max(0.0),
            }
        } else {
            Target::Point(add(p, [0.0, -0.08, 0.0]))
        };
        let ahead = add(p, scale(c.velocity(), 1.5));
        let mut modes = Vec::new();
        for (a, arm) in self.body.arms.iter().enumerate() {
            let reach = dist(arm.shoulder, ahead);
            let reachable = if reach < UPPER_ARM_M + FOREARM_M - 0.03 {
                1.0
            } else {
                0.05
            };
            let near = (-dist(pick(&hands, a), p).powi(2) / (2.0 * 0.3 * 0.3)).exp();
            let w = reachable * (0.2 + near);
            for (detour, share) in [([0.0, 0.0, 0.0], 0.6), ([0.0, 0.0, 0.10], 0.4)] {
                let mut m = Mode::idle(w * share);
                m.look = Some(p);
                if let Some(i) = m.arms.get_mut(a) {
                    *i = Intent {
                        target,
                        detour,
                        roll: 0.0,
                        grip: Some(0.05),
                        spread: 1.0,
                    };
                }
                modes.push(m);
            }
        }
        modes
    }

    fn placement_modes(&self, p: &Placement, hands: [V3; 2]) -> Vec<Mode> {
        let hand = hands[RIGHT];
        let h_err = hdist(hand, p.slot);
        let settled = self.done(2);
        let descend = h_err < 0.015 && hand[2] < p.slot[2] + PRE_HEIGHT + 0.04;
        let target = if settled {
            Target::Point(p.goal())
        } else if descend {
            // Lower the part at a steady speed from where it is (the arm's time constant
            // ahead), straight down over the slot.
            let top = hand[2].min(p.slot[2] + PRE_HEIGHT);
            let depth = (top - p.goal()[2]).max(0.0);
            Target::Moving {
                at_obs: [p.slot[0], p.slot[1], top],
                velocity: [0.0, 0.0, -INSERT_SPEED],
                lead_s: 0.7,
                until_s: depth / INSERT_SPEED,
            }
        } else {
            Target::Point(add(p.slot, [0.0, 0.0, PRE_HEIGHT]))
        };
        // The policy is surer of itself close to the slot.
        let spread = (dist(hand, p.slot) / 0.15).clamp(0.15, 1.0);
        let grip = if settled { 0.05 } else { 0.95 };
        // Two ways in: over the top, or low from the robot's side.
        [([0.0, 0.0, 0.12], 0.5), ([-0.10, 0.0, 0.02], 0.5)]
            .into_iter()
            .map(|(detour, w)| {
                let mut m = Mode::idle(w);
                m.look = Some(p.slot);
                m.arms[RIGHT] = Intent {
                    target,
                    detour: if descend || settled { [0.0; 3] } else { detour },
                    roll: p.roll,
                    grip: Some(grip),
                    spread,
                };
                m
            })
            .collect()
    }

    fn sequence_modes(&self, s: &Sequence, hands: [V3; 2]) -> Vec<Mode> {
        let [left, right] = hands;
        let handle = Sequence::handle(s.door);
        let grasp = |hand: V3, p: V3| if dist(hand, p) < 0.025 { 0.95 } else { 0.05 };
        // Left arm: the door.
        let (left_intent, left_busy) = if s.door_held {
            if !self.done(5) && s.door < DOOR_OPEN {
                let to = Sequence::handle((s.door + 0.45).min(DOOR_MAX));
                (Intent::to(Target::Point(to), Some(0.95)), true)
            } else if self.done(5) && s.door > DOOR_CLOSED * 0.6 {
                let to = Sequence::handle((s.door - 0.45).max(0.0));
                (Intent::to(Target::Point(to), Some(0.95)), true)
            } else {
                (Intent::to(Target::Point(handle), Some(0.05)), true)
            }
        } else if s.door < DOOR_OPEN && !self.done(5) {
            let mut i = Intent::to(Target::Point(handle), Some(grasp(left, handle)));
            i.detour = [-0.06, 0.0, 0.0];
            (i, true)
        } else if self.done(5) && s.door > DOOR_CLOSED * 0.6 && !Sequence::inside(right) {
            (
                Intent::to(Target::Point(handle), Some(grasp(left, handle))),
                true,
            )
        } else {
            (Intent::to(Target::Rest, Some(0.05)), false)
        };
        // Right arm: the food, then the button.
        let (right_intent, right_busy) = match s.food {
            Food::OnTable(p) => {
                let mut i = Intent::to(Target::Point(p), Some(grasp(right, p)));
                i.detour = [0.0, 0.0, 0.08];
                (i, true)
            }
            Food::Held if s.door >= DOOR_PASS + 0.1 => {
                let open = dist(right, INTERIOR) < 0.03;
                (
                    Intent::to(
                        Target::Point(INTERIOR),
                        Some(if open { 0.05 } else { 0.95 }),
                    ),
                    true,
                )
            }
            Food::Held => (Intent::to(Target::Point(STAGING), Some(0.95)), false),
            Food::Inside if self.done(7) => {
                let press = add(BUTTON, [0.005, 0.0, 0.0]);
                (Intent::to(Target::Point(press), Some(0.05)), true)
            }
            Food::Inside => (Intent::to(Target::Point(STAGING), Some(0.05)), false),
            Food::Dropped => (Intent::to(Target::Rest, Some(0.05)), false),
        };
        let look = if left_busy { handle } else { INTERIOR };
        let both = |w: f64, l: Intent, r: Intent| {
            let mut m = Mode::idle(w);
            m.look = Some(look);
            m.arms = [l, r];
            m
        };
        let mut modes = Vec::new();
        if left_busy && right_busy && s.food != Food::Held && !self.done(1) {
            // Which comes first: the door or the food. Whichever is under way is likelier.
            let door_first = 0.5 * if s.door_held { 6.0 } else { 1.0 };
            let food_first = 0.5;
            modes.push(both(door_first, left_intent, Intent::hold()));
            modes.push(both(food_first, Intent::hold(), right_intent));
            let mut via = right_intent;
            via.detour = [0.0, -0.05, 0.14];
            modes.push(both(food_first * 0.6, Intent::hold(), via));
        } else {
            modes.push(both(0.6, left_intent, right_intent));
            // A second way there for the right hand: higher over the table.
            let mut via = right_intent;
            via.detour = add(via.detour, [-0.04, 0.0, 0.08]);
            modes.push(both(0.4, left_intent, via));
        }
        modes
    }
}

/// Where a hand should be.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Target {
    /// Keep the arm's joints where they are.
    Hold,
    /// The arm's resting pose.
    Rest,
    /// A fixed point.
    Point(V3),
    /// A point moving at constant velocity from `at_obs` (a belt item, a part being
    /// lowered) for `until_s` after the observation, led by `lead_s`.
    Moving {
        at_obs: V3,
        velocity: V3,
        lead_s: f64,
        until_s: f64,
    },
}

impl Target {
    /// The hand goal at time `t` for a chunk observed at `t_obs`; `None` holds the joints.
    fn at(&self, t: f64, t_obs: f64, arm: &ArmLayout) -> Option<V3> {
        match *self {
            Target::Hold => None,
            Target::Rest => Some(if arm.shoulder[1] >= 0.0 {
                REST[LEFT]
            } else {
                REST[RIGHT]
            }),
            Target::Point(p) => Some(p),
            Target::Moving {
                at_obs,
                velocity,
                lead_s,
                until_s,
            } => {
                let dt = (t - t_obs + lead_s).clamp(0.0, until_s.max(0.0));
                Some(add(at_obs, scale(velocity, dt)))
            }
        }
    }
}

/// What one arm does in a mode.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Intent {
    target: Target,
    /// Offset of the goal while the hand is far from it (a way around), m.
    detour: V3,
    /// Hand roll (joint 7), rad.
    roll: f64,
    /// Gripper goal as a fraction (0 open, 1 closed); `None` holds it.
    grip: Option<f64>,
    /// Scale of the arm's kernel amplitude.
    spread: f64,
}

impl Intent {
    fn to(target: Target, grip: Option<f64>) -> Self {
        Intent {
            target,
            detour: [0.0; 3],
            roll: 0.0,
            grip,
            spread: 1.0,
        }
    }

    fn hold() -> Self {
        Intent {
            target: Target::Hold,
            detour: [0.0; 3],
            roll: 0.0,
            grip: None,
            spread: 0.5,
        }
    }
}

/// One mode of the model.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Mode {
    weight: f64,
    arms: [Intent; 2],
    look: Option<V3>,
}

impl Mode {
    /// Both arms hold where they are.
    fn idle(weight: f64) -> Self {
        Mode {
            weight: weight.max(1e-6),
            arms: [Intent::hold(); 2],
            look: None,
        }
    }
}

mod obstacle;
pub use obstacle::{ObstacleEvent, COLLISION_RADIUS_M};

/// Squared-exponential temporal covariance of [`ModelConfig`](crate::model::ModelConfig)'s
/// default shape (ℓ = 4 frames, spread from ¼ of `amplitude`, jitter 10⁻⁴).
fn kernel(frames: usize, amplitude: f64) -> DMatrix<f64> {
    let span = (frames.max(2) - 1) as f64;
    let f0 = 0.25;
    let sigma = |j: usize| amplitude * (f0 + (1.0 - f0) * j as f64 / span);
    let ell = 4.0;
    DMatrix::from_fn(frames, frames, |i, j| {
        let d = i as f64 - j as f64;
        let k = (-0.5 * d * d / (ell * ell)).exp() + if i == j { 1e-4 } else { 0.0 };
        sigma(i) * sigma(j) * k
    })
}

// ---------------------------------------------------------------------------------------
// The policy.

/// Answers chunk requests from a [`TaskWorld`]'s model with a flow-matching sampler.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TaskPolicy {
    /// Euler steps per chunk.
    pub steps: usize,
    /// Noise seed; each request draws from `(seed, request_id)`.
    pub seed: u64,
    /// Whether the committed plan is checked against the new observation
    /// ([`crate::divergence`]).
    pub divergence: crate::divergence::Divergence,
}

impl TaskPolicy {
    /// Answers `req` from `world`'s distribution at `req.t_obs_us`, applying the request's
    /// method like [`ReferencePolicy::respond`](crate::model::ReferencePolicy::respond), and
    /// clamps every frame into its DoF's range (0.1 % margin). The plan's clearance from
    /// the obstacles the observation shows is reported; with `divergence` on, a plan below
    /// the margin is dropped and the chunk sampled plainly, marked diverged.
    ///
    /// # Errors
    /// See [`RespondError`].
    pub fn respond(&self, world: &TaskWorld, req: &ChunkRequest) -> Result<Chunk, RespondError> {
        let dof = world.body().dof();
        let h = req.h;
        req.validate(h, dof)?;
        let model = world.normalised_mixture(req.t_obs_us, &req.state, h)?;
        let seed = self
            .seed
            .wrapping_mul(0x9e37_79b9_7f4a_7c15)
            .wrapping_add(u64::from(req.request_id));
        let norm = world.normaliser();
        // The plan is checked against what the observation shows whether or not handling
        // is on: the clearance is reported either way.
        let clearance_m = if req.method == DenoiseMethod::None {
            None
        } else {
            let arms = world.body().arms();
            crate::divergence::clearance(
                req.prefix
                    .chunks_exact(dof)
                    .flat_map(|q| arms.iter().map(|a| a.end_effector(q))),
                &world.obstacles_seen(req.t_obs_us),
            )
        };
        let diverged = self.divergence.diverged(clearance_m);
        let mut frames = sample_method(&model, &norm, req, self.steps, seed, diverged)?;
        for (i, x) in frames.iter_mut().enumerate() {
            *x = world.body().clamp(i % dof, *x);
        }
        Ok(Chunk {
            t_obs_us: req.t_obs_us,
            h,
            dof,
            frames,
            diverged,
            clearance_m,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn world(kind: TaskKind, misdirected: bool, seed: u64) -> TaskWorld {
        let options = TaskOptions {
            misdirected,
            ..TaskOptions::default()
        };
        TaskWorld::new(kind, Body::default_robot(), options, seed)
    }

    #[test]
    fn workspaces_hold_the_scene_and_not_a_swinging_arm() {
        let body = Body::default_robot();
        let [left, right] = *body.arms();
        let zero = vec![0.0; body.dof()];
        let inside = |b: &([f64; 3], [f64; 3]), p: [f64; 3]| {
            (0..3).all(|i| p[i] >= b.0[i] && p[i] <= b.1[i])
        };
        for kind in TaskKind::ALL {
            let b = kind.workspace();
            assert!(inside(&b, left.end_effector(&zero)), "{kind}");
            assert!(inside(&b, right.end_effector(&zero)), "{kind}");
            assert!(inside(&b, REST[0]) && inside(&b, REST[1]), "{kind}");
            // The right arm swung back and down (yaw π, pitch −1.2): behind the robot.
            let mut q = zero.clone();
            q[right.joints[0]] = PI;
            q[right.joints[1]] = -1.2;
            assert!(!inside(&b, right.end_effector(&q)), "{kind}");
        }
        let (lo, hi) = TaskKind::Conveyor.workspace();
        assert!(inside(&(lo, hi), [BELT_X, BELT_Y_IN, BELT_Z]));
        assert!((lo[2] - (BELT_Z - WORKSPACE_MARGIN_M)).abs() < 1e-12);
    }

    #[test]
    fn kinematics_round_trip() {
        let body = Body::default_robot();
        for arm in body.arms() {
            for p in [
                [0.45, 0.0, 0.85],
                [0.3, arm.shoulder[1] * 2.0, 1.0],
                [0.6, 0.11, 0.95],
            ] {
                let [yaw, pitch, elbow] = arm.inverse(p);
                let mut q = vec![0.0; body.dof()];
                q[arm.joints[0]] = yaw;
                q[arm.joints[1]] = pitch;
                q[arm.joints[3]] = elbow;
                let e = arm.end_effector(&q);
                assert!(dist(e, p) < 1e-9, "{p:?} -> {e:?}");
                assert!(elbow > 0.0 && elbow < 2.5 && pitch.abs() < 2.0);
            }
            // Out of reach: as far as it goes along the line.
            let far = add(arm.shoulder, [2.0, 0.0, 0.0]);
            let [yaw, pitch, elbow] = arm.inverse(far);
            let mut q = vec![0.0; body.dof()];
            q[arm.joints[0]] = yaw;
            q[arm.joints[1]] = pitch;
            q[arm.joints[3]] = elbow;
            let e = arm.end_effector(&q);
            assert!((dist(e, arm.shoulder) - 0.749).abs() < 1e-6);
        }
    }

    #[test]
    fn body_validation() {
        let b = Body::default_robot();
        let [l, r] = *b.arms();
        assert_eq!(
            Body::new(b.ranges().to_vec(), l, l, None),
            Err(TaskError::Index)
        );
        let mut ranges = b.ranges().to_vec();
        ranges[3] = (1.0, 1.0);
        assert_eq!(Body::new(ranges, l, r, None), Err(TaskError::Range));
        assert!(Body::new(b.ranges().to_vec(), l, r, Some([16, 17])).is_ok());
        assert_eq!(
            Body::new(b.ranges()[..19].to_vec(), l, r, None),
            Err(TaskError::Index)
        );
    }

    /// Initial pose of the simulated drives: every joint at mid-range.
    fn start(body: &Body) -> Vec<f64> {
        body.ranges()
            .iter()
            .map(|(lo, hi)| 0.5 * (lo + hi))
            .collect()
    }

    /// Chunk length and execution horizon of the ideal robot's requests.
    const H: usize = 24;
    const S: usize = 4;

    /// An ideal robot that executes frames 0..s of every chunk, sampled every s frames
    /// (no delay), for `seconds` of task time; `before_request(w, t_us, q)` sees the world
    /// after each observation that a request follows.
    fn drive_ideal(
        w: &mut TaskWorld,
        method: DenoiseMethod,
        seconds: f64,
        mut before_request: impl FnMut(&TaskWorld, u64, &[f64]),
    ) {
        let policy = TaskPolicy {
            steps: 6,
            seed: 3,
            divergence: crate::divergence::Divergence::default(),
        };
        let dof = w.body().dof();
        let mut q = start(w.body());
        let dt_us = 4_000u64;
        let per_frame = 25;
        let mut t_us = 1_000_000u64;
        let mut prev: Option<Chunk> = None;
        let mut id = 0;
        while (t_us - 1_000_000) as f64 * 1e-6 < seconds {
            w.observe(t_us, &q);
            before_request(w, t_us, &q);
            let prefix = prev
                .as_ref()
                .map(|c| c.frames[S * dof..].to_vec())
                .unwrap_or_default();
            let req = ChunkRequest {
                request_id: id,
                t_obs_us: t_us,
                state: q.clone(),
                d_est: 1,
                s: S,
                h: H,
                weights: if prefix.is_empty() {
                    Vec::new()
                } else {
                    crate::weights::weights(method.default_schedule(), H, S, 1)
                },
                prefix,
                method,
            };
            id += 1;
            let chunk = policy.respond(w, &req).unwrap();
            assert!(chunk.is_well_formed());
            for (i, x) in chunk.frames.iter().enumerate() {
                let (lo, hi) = w.body().ranges()[i % dof];
                assert!(*x >= lo && *x <= hi);
            }
            for j in 0..S {
                let (a, b) = (chunk.frame(j).unwrap(), chunk.frame(j + 1).unwrap());
                for k in 0..per_frame {
                    let f = k as f64 / per_frame as f64;
                    for d in 0..dof {
                        q[d] = a[d] + f * (b[d] - a[d]);
                    }
                    t_us += dt_us;
                    w.observe(t_us, &q);
                }
            }
            prev = Some(chunk);
        }
    }

    /// The score of [`drive_ideal`]'s trial: checks that the task can be completed and
    /// scored.
    fn ideal(mut w: TaskWorld, method: DenoiseMethod, seconds: f64) -> TaskScore {
        drive_ideal(&mut w, method, seconds, |_, _, _| {});
        w.score()
    }

    #[test]
    fn every_task_is_completed_by_an_ideal_robot() {
        for kind in TaskKind::ALL {
            let s = ideal(
                world(kind, false, 1),
                DenoiseMethod::Train,
                kind.duration_s(),
            );
            assert!(s.completed, "{kind}: {s:#?}");
            assert!(s.failure.is_none(), "{kind}: {s:#?}");
            assert_eq!(s.score, 1.0);
            let t = s.completion_s.unwrap();
            assert!(t > 1.0 && t < kind.duration_s(), "{kind}: {t}");
            // Milestones are reached in order of their times where the task orders them.
            if kind != TaskKind::Sequence {
                let times: Vec<f64> = s.milestones.iter().map(|m| m.done_s.unwrap()).collect();
                assert!(times.windows(2).all(|w| w[0] <= w[1]), "{kind}: {times:?}");
            }
        }
    }

    #[test]
    fn a_misdirected_policy_fails() {
        for kind in TaskKind::ALL {
            let good = ideal(world(kind, false, 2), DenoiseMethod::Train, 10.0);
            let bad = ideal(world(kind, true, 2), DenoiseMethod::Train, 10.0);
            assert!(!bad.completed, "{kind}: {bad:#?}");
            assert!(
                bad.score < good.score,
                "{kind}: {} vs {}",
                bad.score,
                good.score
            );
            assert!((0.0..=1.0).contains(&bad.score));
        }
    }

    #[test]
    fn scorer_detects_failures() {
        let body = Body::default_robot();
        // Conveyor: an item that nobody touches falls off the end of the belt.
        let mut w = world(TaskKind::Conveyor, false, 4);
        let q = start(&body);
        for k in 0..6_000u64 {
            w.observe(1_000_000 + 4_000 * k, &q);
        }
        let s = w.score();
        assert_eq!(s.score, 0.0);
        assert_eq!(
            s.incidents
                .iter()
                .filter(|i| i.what == "item missed")
                .count(),
            3
        );
        // Placement: opening the gripper at the start drops the part.
        let mut w = world(TaskKind::Placement, false, 4);
        let mut q = start(&body);
        q[19] = 60.0;
        w.observe(1_000_000, &q);
        q[19] = 10.0;
        w.observe(1_004_000, &q);
        assert_eq!(
            w.score().failure.map(|f| f.what),
            Some("part dropped before it was settled")
        );
    }

    #[test]
    fn the_model_is_multimodal_and_observation_dependent() {
        let w = world(TaskKind::Conveyor, false, 5);
        let body = Body::default_robot();
        let q = start(&body);
        // Before the first item enters, only the left hand reaches the belt's entry.
        let early = w.mixture(1_000_000 + 200_000, &q, 24).unwrap();
        assert_eq!(early.len(), 4);
        let wts = early.weights();
        assert!(wts[0] + wts[1] > 0.9, "{wts:?}");
        // In the middle of the belt, both hands are candidates.
        let mut w = w;
        w.observe(1_000_000, &q);
        let later = w.mixture(1_000_000 + 4_000_000, &q, 24).unwrap();
        assert_eq!(later.len(), 4);
        let wts = later.weights();
        assert!(wts[0] + wts[1] > 0.2 && wts[2] + wts[3] > 0.2, "{wts:?}");
        let a = later.component_mean(0).unwrap();
        let b = later.component_mean(2).unwrap();
        let diff = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max);
        assert!(diff > 0.3, "modes differ by {diff}");
        // Frame 0 of every mode is the observed state.
        assert_eq!(&a[..20], &q[..]);
    }

    #[test]
    fn deterministic() {
        for kind in TaskKind::ALL {
            let a = ideal(world(kind, false, 9), DenoiseMethod::INFER, 4.0);
            let b = ideal(world(kind, false, 9), DenoiseMethod::INFER, 4.0);
            assert_eq!(a, b);
        }
    }

    #[test]
    fn the_normalised_model_spreads_about_one_unit() {
        // Over a trial of each task (ideal robot, train), the model's standard deviation over
        // modes and frames per DoF, in normalised units: root mean square over the DoFs and
        // requests of each task within a factor 3 of one unit (measured: 0.8 conveyor, 0.45
        // placement, 2.2 sequence).
        for kind in TaskKind::ALL {
            let mut w = world(kind, false, 1);
            let mut var_u = 0.0;
            let mut n = 0u32;
            drive_ideal(
                &mut w,
                DenoiseMethod::Train,
                kind.duration_s(),
                |w, t_us, q| {
                    let dof = w.body().dof();
                    let cu = w.normalised_mixture(t_us, q, H).unwrap().covariance();
                    let diag = |c: &DMatrix<f64>| (0..H * dof).map(|i| c[(i, i)]).sum::<f64>();
                    var_u += diag(&cu) / (H * dof) as f64;
                    n += 1;
                },
            );
            let rms_u = (var_u / f64::from(n)).sqrt();
            assert!((0.3..3.0).contains(&rms_u), "{kind}: {rms_u}");
        }
    }

    #[test]
    fn normalised_model_is_the_joint_model_mapped() {
        let mut w = world(TaskKind::Sequence, false, 6);
        let q = start(w.body());
        w.observe(1_000_000, &q);
        let n = w.normaliser();
        assert!(!n.is_identity());
        for (d, &(lo, hi)) in w.body().ranges().iter().enumerate() {
            assert_eq!(n.centre()[d], 0.5 * (lo + hi));
            assert!((n.scale()[d] - TASK_SCALE * (hi - lo)).abs() < 1e-15);
        }
        let x = w.mixture(1_500_000, &q, 24).unwrap();
        let u = w.normalised_mixture(1_500_000, &q, 24).unwrap();
        assert_eq!(x.weights(), u.weights());
        for k in 0..x.len() {
            let back = n.to_joint(&u.component_mean(k).unwrap());
            for (a, b) in back.iter().zip(x.component_mean(k).unwrap()) {
                assert!((a - b).abs() < 1e-12, "{a} vs {b}");
            }
        }
        let (cx, cu) = (x.covariance(), u.covariance());
        for i in (0..480).step_by(41) {
            for j in (0..480).step_by(23) {
                let s = n.scale()[i % 20] * n.scale()[j % 20];
                assert!((cu[(i, j)] * s - cx[(i, j)]).abs() < 1e-9 * s);
            }
        }
        // Off: the identity.
        let off = TaskWorld::new(
            TaskKind::Sequence,
            Body::default_robot(),
            TaskOptions {
                normalise: false,
                ..TaskOptions::default()
            },
            6,
        );
        assert!(off.normaliser().is_identity());
    }
}
