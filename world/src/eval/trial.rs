//! One trial: a task world, the reference world action model answering the controller's
//! requests through a seeded delay, and the closed loop against simulated drives.

use crate::sim::{run_observed, ChunkSource, Response, SimOptions, SimReport, TickView};
use seam_controller::config::RobotConfig;
use seam_controller::config::{Component, DelayMode, GroupConfig};
use seam_controller::{Method, SafetyState};
use seam_limiter::check::Differences;
use seam_policy::task::{ArmLayout, SHOULDER_LEFT, SHOULDER_RIGHT};
use seam_policy::{
    Body, ChunkRequest, DelayConfig, DelayModel, DenoiseMethod, Divergence, LatencyShape, TaskKind,
    TaskOptions, TaskPolicy, TaskScore, TaskWorld,
};
use std::cell::RefCell;
use std::rc::Rc;

/// The tasks' view of a robot configuration: the first two arm groups (at least 7 joints
/// each) are the left and right arm, the first two gripper groups their grippers, the first
/// head group with two joints the head (pan, tilt).
///
/// # Errors
/// A message naming what is missing.
pub fn body_from_config(config: &RobotConfig) -> Result<Body, String> {
    let mut start = 0usize;
    let mut arms: Vec<[usize; 7]> = Vec::new();
    let mut grippers: Vec<usize> = Vec::new();
    let mut head = None;
    let groups: &[GroupConfig] = config.groups();
    for g in groups {
        match g.component {
            Component::Arm if g.dof() >= 7 && arms.len() < 2 => {
                arms.push(std::array::from_fn(|i| start + i));
            }
            Component::Gripper if grippers.len() < 2 => grippers.push(start),
            Component::Head if g.dof() >= 2 && head.is_none() => head = Some([start, start + 1]),
            _ => {}
        }
        start += g.dof();
    }
    let (Some(&l), Some(&r)) = (arms.first(), arms.get(1)) else {
        return Err("the tasks need two arm groups of at least 7 joints".into());
    };
    let (Some(&gl), Some(&gr)) = (grippers.first(), grippers.get(1)) else {
        return Err("the tasks need two gripper groups".into());
    };
    let ranges = config
        .joints()
        .map(|j| (j.joint.limits.min, j.joint.limits.max))
        .collect();
    Body::new(
        ranges,
        ArmLayout {
            joints: l,
            gripper: gl,
            shoulder: SHOULDER_LEFT,
        },
        ArmLayout {
            joints: r,
            gripper: gr,
            shoulder: SHOULDER_RIGHT,
        },
        head,
    )
    .map_err(|e| format!("task body: {e}"))
}

/// The seed of trial `trial` of `task` under the run seed `seed`; the same for every
/// method, so methods are compared on the same scenes and the same delays.
#[must_use]
pub fn trial_seed(seed: u64, task: TaskKind, trial: u32) -> u64 {
    let k = match task {
        TaskKind::Conveyor => 1u64,
        TaskKind::Placement => 2,
        TaskKind::Sequence => 3,
        TaskKind::Obstacle => 4,
    };
    // SplitMix64 of the three.
    let mut z = seed
        .wrapping_mul(0x9e37_79b9_7f4a_7c15)
        .wrapping_add(k << 32)
        .wrapping_add(u64::from(trial));
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Where the policy-side methods (`simple`, `infer`, `train`) take the committed plan from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum PrefixSource {
    /// The plan the controller sends with the request (the contract): the plan in force
    /// at the request's observation, which with two requests in flight is the chunk before
    /// the one that will run during the delay.
    #[default]
    Controller,
    /// The policy's own latest chunk, shifted to the request's observation time: what a
    /// policy server that finishes each chunk before starting the next inference would
    /// use. An idealisation with this delay model (inference takes longer than s frames),
    /// kept to measure what the two-in-flight plan costs.
    Latest,
}

impl PrefixSource {
    /// The name on the command line.
    #[must_use]
    pub const fn as_str(self) -> &'static str {
        match self {
            PrefixSource::Controller => "controller",
            PrefixSource::Latest => "latest",
        }
    }

    /// Parses a command-line name.
    #[must_use]
    pub fn from_name(s: &str) -> Option<Self> {
        [PrefixSource::Controller, PrefixSource::Latest]
            .into_iter()
            .find(|p| p.as_str() == s)
    }
}

/// What to run.
#[derive(Clone, Debug)]
pub struct TrialSpec {
    /// The task.
    pub task: TaskKind,
    /// The method.
    pub method: Method,
    /// Trial seed (scene, noise, delays, bus).
    pub seed: u64,
    /// Virtual seconds.
    pub seconds: f64,
    /// Euler steps per chunk.
    pub steps: usize,
    /// The hopeless policy of [`TaskOptions::misdirected`].
    pub misdirected: bool,
    /// Record this DoF's reference, command and actual position every tick.
    pub trace_dof: Option<usize>,
    /// Where `simple`, `infer` and `train` take the committed plan from.
    pub prefix: PrefixSource,
    /// The latency model.
    pub latency: Latency,
    /// `Some(true)`: d_est follows the measured delay; `Some(false)`: fixed; `None`: as
    /// the robot configuration says.
    pub adaptive_d_est: Option<bool>,
    /// The execution horizon s, frames, instead of the configuration's.
    pub horizon: Option<usize>,
    /// Faults injected with the controller in the loop ([`crate::faults`]).
    pub faults: Vec<crate::faults::Fault>,
    /// Record the trial to this MCAP file ([`crate::record`]).
    pub record: Option<std::path::PathBuf>,
    /// Whether the policy checks the committed plan against each new observation
    /// ([`seam_policy::divergence`]).
    pub divergence: Divergence,
    /// `obstacle`: run the world without its change (the counterfactual of
    /// [`super::obstacle`]).
    pub unchanged: bool,
}

/// What the latency model charges a trial.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Latency {
    /// Shape of the inference time's distribution.
    pub shape: LatencyShape,
    /// Factor on `infer`'s inference time (the guidance's cost; see [`INFER_COST`]).
    pub infer_cost: f64,
    /// Frames added to the median inference time (negative: removed), to move the true
    /// delay against a fixed d_est.
    pub offset_frames: i32,
}

/// The default factor on `infer`'s inference time: `1 + share·(c − 1)` with `c = 5`, the
/// denoising work of an RTC step against a plain one (the velocity, then a vector–Jacobian
/// product for the guidance and a second one for its gain cap, each about two forward
/// passes by the cheap-gradient principle of reverse-mode differentiation; the reference
/// model's own sampler measures 3.4×), and `share = 1/8`, the part of a chunk's inference
/// time spent denoising rather than encoding the observation. The share depends on the
/// policy; `seam eval --infer-cost` sets the factor.
pub const INFER_COST: f64 = 1.5;

impl Default for Latency {
    fn default() -> Self {
        Latency {
            shape: LatencyShape::LogNormal,
            infer_cost: INFER_COST,
            offset_frames: 0,
        }
    }
}

impl TrialSpec {
    /// A trial of the task's full length with 8 denoising steps, the default latency model
    /// and an adaptive d_est.
    #[must_use]
    pub fn new(task: TaskKind, method: Method, seed: u64) -> Self {
        TrialSpec {
            task,
            method,
            seed,
            seconds: task.duration_s(),
            steps: 8,
            misdirected: false,
            trace_dof: None,
            prefix: PrefixSource::Controller,
            latency: Latency::default(),
            // As on a robot: d_est follows the measured delay.
            adaptive_d_est: Some(true),
            horizon: None,
            faults: Vec::new(),
            record: None,
            divergence: Divergence::default(),
            unchanged: false,
        }
    }
}

/// One DoF over a trial, sampled every servo tick, with the chunk arrivals.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Trace {
    /// The DoF.
    pub dof: usize,
    /// Task time, s.
    pub t: Vec<f64>,
    /// Reference before the limiter.
    pub reference: Vec<f64>,
    /// Commanded position.
    pub command: Vec<f64>,
    /// The drive's position.
    pub actual: Vec<f64>,
    /// Task times at which chunks reached the controller, s.
    pub arrivals: Vec<f64>,
}

/// The result of one trial.
#[derive(Clone, Debug)]
pub struct Trial {
    /// What ran.
    pub spec: TrialSpec,
    /// The task's score.
    pub score: TaskScore,
    /// The closed loop's summary (limits on command and CAN, seams, jerk).
    pub report: SimReport,
    /// Requests the policy could not answer (always 0 unless the model failed).
    pub policy_errors: u32,
    /// RMS translational jerk of the hands (forward kinematics of the commanded joint
    /// positions, third backward difference at the servo period) while running, m/s³, the
    /// larger of the two arms: the paper's smoothness metric.
    pub ee_rms_jerk: f64,
    /// Running ticks at which the reference put a hand outside the task's workspace
    /// ([`TaskKind::workspace`]).
    pub workspace_exits: u64,
    /// The trace, if asked for.
    pub trace: Option<Trace>,
    /// Requests whose committed plan the policy checked against an observed obstacle.
    pub plans_scored: u32,
    /// Of those, the ones it found diverged (answered without the plan, marked).
    pub plans_diverged: u32,
    /// The clearance of every plan checked (m), with the task time of its observation, s.
    pub clearances: Vec<(f64, f64)>,
    /// `obstacle`: the change, the collision and the reaction ([`super::obstacle`]).
    pub obstacle: Option<super::obstacle::Outcome>,
    /// `obstacle`: the right hand's actual position every servo tick (task time, s; m).
    pub hand: Vec<(f64, [f64; 3])>,
    /// `obstacle`: the same in the counterfactual run, whose world does not change.
    pub counterfactual_hand: Vec<(f64, [f64; 3])>,
}

/// The RMS translational jerk of one hand from its positions at the servo period.
#[derive(Clone, Copy, Debug, Default)]
struct HandJerk {
    axes: [Differences; 3],
    sum_sq: f64,
    n: u64,
}

impl HandJerk {
    fn push(&mut self, p: [f64; 3], dt: f64) {
        let mut sum_sq = 0.0;
        let mut known = true;
        for (axis, x) in self.axes.iter_mut().zip(p) {
            match axis.push(x, dt) {
                Some(d) => sum_sq += d.j.powi(2),
                None => known = false,
            }
        }
        if known {
            self.sum_sq += sum_sq;
            self.n += 1;
        }
    }

    /// Differences do not span a stop or a fault.
    fn restart(&mut self) {
        self.axes.iter_mut().for_each(Differences::restart);
    }

    fn rms(&self) -> f64 {
        if self.n == 0 {
            0.0
        } else {
            (self.sum_sq / self.n as f64).sqrt()
        }
    }
}

struct TaskSource {
    world: Rc<RefCell<TaskWorld>>,
    policy: TaskPolicy,
    delay: DelayModel,
    arrivals_us: Vec<u64>,
    errors: u32,
    prefix: PrefixSource,
    frame_us: u64,
    /// The latest chunk produced: observation time and frames.
    last: Option<(u64, Vec<f64>)>,
    /// The plans checked for divergence: (t_obs µs, clearance m, diverged).
    checked: Vec<(u64, f64, bool)>,
}

impl TaskSource {
    /// The latest chunk's frames at `t_obs_us + i·Δ` for `i < frames`, linearly
    /// interpolated, as far as the chunk reaches.
    fn latest_prefix(&self, t_obs_us: u64, frames: usize, dof: usize) -> Vec<f64> {
        let Some((t0, last)) = &self.last else {
            return Vec::new();
        };
        let h = last.len() / dof.max(1);
        let x0 = (t_obs_us as f64 - *t0 as f64) / self.frame_us.max(1) as f64;
        let mut out = Vec::with_capacity(frames * dof);
        for i in 0..frames {
            let x = x0 + i as f64;
            if x < 0.0 || x > (h.saturating_sub(1)) as f64 {
                break;
            }
            let j = (x.floor() as usize).min(h.saturating_sub(2));
            let f = x - j as f64;
            for d in 0..dof {
                let a = last.get(j * dof + d).copied().unwrap_or(0.0);
                let b = last.get((j + 1) * dof + d).copied().unwrap_or(a);
                out.push(a + f * (b - a));
            }
        }
        out
    }
}

impl ChunkSource for TaskSource {
    fn respond(&mut self, req: &ChunkRequest) -> Option<Response> {
        let mut creq = req.clone();
        if creq.method == DenoiseMethod::None {
            // A controller-side method: no plan and no weights for the policy.
            creq.prefix = Vec::new();
            creq.weights = Vec::new();
        } else if matches!(self.prefix, PrefixSource::Latest) {
            let dof = req.state.len();
            creq.prefix = self.latest_prefix(req.t_obs_us, req.h.saturating_sub(req.s), dof);
        }
        let chunk = match self.policy.respond(&self.world.borrow(), &creq) {
            Ok(c) => c,
            Err(_) => {
                self.errors += 1;
                return None;
            }
        };
        self.last = Some((chunk.t_obs_us, chunk.frames.clone()));
        if let Some(c) = chunk.clearance_m {
            self.checked.push((chunk.t_obs_us, c, chunk.diverged));
        }
        let delay_us = self.delay.delay_us(req.request_id);
        self.arrivals_us.push(req.t_obs_us.saturating_add(delay_us));
        Some(Response {
            request_id: req.request_id,
            t_obs_us: req.t_obs_us,
            frames: chunk.frames.iter().map(|x| *x as f32).collect(),
            delay_us,
            diverged: chunk.diverged,
        })
    }
}

/// Runs one trial through the whole stack: task model → delay → controller → simulated
/// CAN buses and drives → the task's scorer.
///
/// # Errors
/// A message if the delay model cannot be built.
pub fn run_trial(config: &RobotConfig, body: &Body, spec: &TrialSpec) -> Result<Trial, String> {
    let options = TaskOptions {
        frame_period_us: 1_000_000 / u64::from(config.frame_hz.max(1)),
        misdirected: spec.misdirected,
        unchanged: spec.unchanged,
        ..TaskOptions::default()
    };
    let world = Rc::new(RefCell::new(TaskWorld::new(
        spec.task,
        body.clone(),
        options,
        spec.seed,
    )));
    // The policy server is warm when a trial starts: no cold-start requests. Stalls and
    // network jitter stay.
    let base = DelayConfig::default();
    let shift = i64::from(spec.latency.offset_frames) * options.frame_period_us as i64;
    let delay_config = DelayConfig {
        cold_start_requests: 0,
        shape: spec.latency.shape,
        inference_factor: if spec.method == Method::Infer {
            spec.latency.infer_cost
        } else {
            1.0
        },
        inference_median_us: (base.inference_median_us as i64 + shift).max(1_000) as u64,
        ..base
    };
    let mut config = *config;
    if let Some(adaptive) = spec.adaptive_d_est {
        config.delay_mode = if adaptive {
            DelayMode::Adaptive
        } else {
            DelayMode::Fixed
        };
    }
    if let Some(s) = spec.horizon {
        config.s = s;
    }
    let config = &config;
    let delay =
        DelayModel::new(delay_config, spec.seed).map_err(|e| format!("delay model: {e}"))?;
    let mut source = TaskSource {
        world: Rc::clone(&world),
        policy: TaskPolicy {
            steps: spec.steps.max(1),
            seed: spec.seed,
            divergence: spec.divergence,
        },
        delay,
        arrivals_us: Vec::new(),
        errors: 0,
        prefix: spec.prefix,
        frame_us: options.frame_period_us,
        last: None,
        checked: Vec::new(),
    };
    let mut hand_trace: Vec<(f64, [f64; 3])> = Vec::new();
    let track_hand = spec.task == TaskKind::Obstacle;
    let mut trace = spec.trace_dof.map(|dof| Trace {
        dof,
        ..Trace::default()
    });
    let mut opts = SimOptions::new(spec.method, spec.seconds, spec.seed);
    opts.faults.clone_from(&spec.faults);
    opts.record = spec.record.is_some();
    let observer_world = Rc::clone(&world);
    let arms = *body.arms();
    let (lo, hi) = spec.task.workspace();
    let dt = config.servo_period_us() as f64 * 1e-6;
    let mut hands: [HandJerk; 2] = Default::default();
    let mut workspace_exits = 0u64;
    let mut observer = |v: &TickView<'_>| {
        let mut w = observer_world.borrow_mut();
        w.observe(v.t.as_micros(), v.actual);
        if track_hand {
            hand_trace.push((w.time_s(), arms[1].end_effector(v.actual)));
        }
        if v.state == SafetyState::Running {
            for (arm, hand) in arms.iter().zip(hands.iter_mut()) {
                hand.push(arm.end_effector(v.command), dt);
                let r = arm.end_effector(v.reference);
                if (0..3).any(|i| r[i] < lo[i] || r[i] > hi[i]) {
                    workspace_exits += 1;
                }
            }
        } else {
            for hand in &mut hands {
                hand.restart();
            }
        }
        if let Some(tr) = trace.as_mut() {
            let d = tr.dof;
            tr.t.push(w.time_s());
            tr.reference
                .push(v.reference.get(d).copied().unwrap_or(f64::NAN));
            tr.command
                .push(v.command.get(d).copied().unwrap_or(f64::NAN));
            tr.actual.push(v.actual.get(d).copied().unwrap_or(f64::NAN));
        }
    };
    let outcome = run_observed(config, &opts, &mut source, &mut observer);
    if let (Some(path), Some(session)) = (&spec.record, &outcome.recording) {
        crate::record::write_file(session, path)?;
    }
    let w = world.borrow();
    if let (Some(tr), Some(t0)) = (trace.as_mut(), w.start_us()) {
        tr.arrivals = source
            .arrivals_us
            .iter()
            .map(|t| (*t as f64 - t0 as f64) * 1e-6)
            .filter(|t| *t <= spec.seconds)
            .collect();
    }
    let t0 = w.start_us().unwrap_or(0);
    let mut trial = Trial {
        spec: spec.clone(),
        score: w.score(),
        report: outcome.report,
        policy_errors: source.errors,
        ee_rms_jerk: hands.iter().map(HandJerk::rms).fold(0.0, f64::max),
        workspace_exits,
        trace,
        plans_scored: source.checked.len() as u32,
        plans_diverged: source.checked.iter().filter(|s| s.2).count() as u32,
        clearances: source
            .checked
            .iter()
            .map(|(t, clearance, _)| ((*t as f64 - t0 as f64) * 1e-6, *clearance))
            .collect(),
        obstacle: None,
        hand: hand_trace,
        counterfactual_hand: Vec::new(),
    };
    drop(w);
    if spec.task == TaskKind::Obstacle && !spec.unchanged {
        let mut cf = spec.clone();
        cf.unchanged = true;
        cf.record = None;
        cf.trace_dof = None;
        let counterfactual = run_trial(config, body, &cf)?;
        trial.obstacle = Some(super::obstacle::outcome(
            &world.borrow(),
            &trial,
            &counterfactual,
        ));
        trial.counterfactual_hand = counterfactual.hand;
    }
    Ok(trial)
}
