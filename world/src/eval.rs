//! Closed-loop evaluation of the six methods on simulated tasks: `seam eval`.
//!
//! Every trial runs the whole stack in virtual time: the task's reference world action
//! model (`seam_policy::task`) answers each inference request with a chunk sampled for the
//! method (plain, `simple`, `infer` or `train` guidance), the chunk reaches the controller
//! after a seeded end-to-end delay (`seam_policy::DelayModel`: log-normal inference time
//! around 7.6 frames with 3 % stalls of 0.3–1.2 s, two network legs with exponential
//! jitter; the server is warm, so no cold start) and the simulated link, the controller
//! schedules, limits and encodes CAN frames for the simulated CiA 402 drives, and the
//! task's scorer watches the drives' actual positions every tick. Trial `i` of a task has
//! the same seed for every method (same scene, same delays), so methods are compared
//! pairwise on equal terms. Results are a pure function of the seed: trials run in
//! parallel threads but each is independent, and the output is in a fixed order.
// The simulated world indexes the per-DoF arrays it sized itself: a panic here ends a
// simulated run, and never reaches a robot.
#![allow(clippy::indexing_slicing)]

pub mod obstacle;
pub mod stats;
pub mod summary;
pub mod trial;

use seam_controller::config::RobotConfig;
use seam_controller::Method;
use seam_policy::{Body, TaskKind};
use serde::Serialize;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

pub use summary::{
    differences, differences_table, summarise, table, tracking_table, Difference, Summary,
    TrialRecord,
};
pub use trial::{
    body_from_config, run_trial, trial_seed, Latency, PrefixSource, Trace, Trial, TrialSpec,
};

/// Shifts of the median delay, frames, that `--sweep-delay` runs.
pub const SWEEP_OFFSETS: [i32; 8] = [-3, -2, -1, 0, 1, 2, 3, 4];

/// Parses `--task`.
///
/// # Errors
/// A message naming the accepted values.
pub fn tasks(name: &str) -> Result<Vec<TaskKind>, String> {
    if name == "all" {
        return Ok(TaskKind::ALL.to_vec());
    }
    TaskKind::from_name(name).map(|t| vec![t]).ok_or_else(|| {
        format!("unknown task {name:?}: conveyor, placement, sequence, obstacle or all")
    })
}

/// Parses `--d-est`: `adaptive` (`Some(true)`), `fixed` (`Some(false)`) or `config`
/// (`None`: as the robot configuration says).
///
/// # Errors
/// A message naming the accepted values.
pub fn d_est_mode(name: &str) -> Result<Option<bool>, String> {
    match name {
        "config" => Ok(None),
        "fixed" => Ok(Some(false)),
        "adaptive" => Ok(Some(true)),
        other => Err(format!(
            "unknown --d-est {other:?}: fixed, adaptive or config"
        )),
    }
}

/// Parses `--method`.
///
/// # Errors
/// A message naming the accepted values.
pub fn methods(name: &str) -> Result<Vec<Method>, String> {
    if name == "all" {
        return Ok(Method::ALL.to_vec());
    }
    Method::from_name(name).map(|m| vec![m]).ok_or_else(|| {
        format!("unknown method {name:?}: sync, async, async-blend, simple, infer, train or all")
    })
}

/// Every (task, method, trial) spec, tasks outermost, then methods, then trials.
#[must_use]
pub fn specs(
    tasks: &[TaskKind],
    methods: &[Method],
    trials: u32,
    seed: u64,
    seconds: Option<f64>,
    steps: usize,
    prefix: PrefixSource,
) -> Vec<TrialSpec> {
    let mut out = Vec::new();
    for &task in tasks {
        for &method in methods {
            for i in 0..trials {
                let mut s = TrialSpec::new(task, method, trial_seed(seed, task, i));
                if let Some(sec) = seconds {
                    s.seconds = sec;
                }
                s.steps = steps;
                s.prefix = prefix;
                out.push(s);
            }
        }
    }
    out
}

/// Runs `specs` on `jobs` threads (at least one), calling `progress` once per trial done,
/// and returns the trials in the order of `specs`.
///
/// # Errors
/// The first trial's error.
pub fn run_all(
    config: &RobotConfig,
    body: &Body,
    specs: &[TrialSpec],
    jobs: usize,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<Trial>, String> {
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<Result<Trial, String>>>> =
        Mutex::new((0..specs.len()).map(|_| None).collect());
    let workers = jobs.clamp(1, specs.len().max(1));
    std::thread::scope(|s| {
        for _ in 0..workers {
            s.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                let Some(spec) = specs.get(i) else { break };
                let r = run_trial(config, body, spec);
                if let Ok(mut v) = results.lock() {
                    if let Some(slot) = v.get_mut(i) {
                        *slot = Some(r);
                    }
                }
                progress();
            });
        }
    });
    let results = results
        .into_inner()
        .map_err(|_| "a trial thread panicked".to_string())?;
    results
        .into_iter()
        .map(|r| r.unwrap_or_else(|| Err("a trial did not run".into())))
        .collect()
}

/// Default worker count: the machine's parallelism.
#[must_use]
pub fn default_jobs() -> usize {
    std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get)
}

/// What a batch of trials was run with, as [`Results`] records it.
#[derive(Clone, Copy, Debug)]
pub struct RunSpec {
    /// Run seed.
    pub seed: u64,
    /// Trials per (task, method).
    pub trials: u32,
    /// Denoising steps.
    pub steps: usize,
    /// Where simple/infer/train take the committed plan from.
    pub prefix: PrefixSource,
    /// Worker threads.
    pub jobs: usize,
}

/// Runs `specs` on `run.jobs` threads ([`run_all`]), and gathers their records and
/// per-(task, method) summaries; the trials come back too (their traces feed the figures).
///
/// # Errors
/// The first trial's error.
pub fn run_with_results(
    config: &RobotConfig,
    body: &Body,
    specs: &[TrialSpec],
    run: &RunSpec,
    progress: &(dyn Fn() + Sync),
) -> Result<(Vec<Trial>, Results), String> {
    let trials = run_all(config, body, specs, run.jobs, progress)?;
    let runs: Vec<TrialRecord> = trials.iter().map(TrialRecord::of).collect();
    let results = Results {
        seed: run.seed,
        trials: run.trials,
        steps: run.steps,
        prefix: run.prefix.as_str().into(),
        summaries: summarise(&runs),
        differences: differences(&runs, BASELINE),
        runs,
    };
    Ok((trials, results))
}

/// The method every other is compared with in [`Results::differences`]: the controller-side
/// method with the smallest seams.
pub const BASELINE: &str = "async-blend";

/// The three tables of a run: outcome, tracking, and the score differences to [`BASELINE`].
#[must_use]
pub fn report_tables(results: &Results) -> String {
    let mut s = table(&results.summaries);
    s.push('\n');
    s.push_str(&tracking_table(&results.summaries));
    if !results.differences.is_empty() {
        s.push('\n');
        s.push_str(&differences_table(&results.differences));
    }
    s
}

/// The JSON document of `seam eval --json` and `results.json`.
#[derive(Debug, Serialize)]
pub struct Results {
    /// Run seed.
    pub seed: u64,
    /// Trials per (task, method).
    pub trials: u32,
    /// Denoising steps.
    pub steps: usize,
    /// Where simple/infer/train took the committed plan from.
    pub prefix: String,
    /// Per (task, method).
    pub summaries: Vec<Summary>,
    /// Every other method's score against [`BASELINE`], paired by trial seed.
    pub differences: Vec<Difference>,
    /// Every trial.
    pub runs: Vec<TrialRecord>,
}

/// What a sweep varies.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum SweepAxis {
    /// The median delay's shift from d_est, frames ([`SWEEP_OFFSETS`]), with d_est fixed and
    /// adaptive.
    Delay,
    /// The execution horizon s, frames ([`SWEEP_HORIZONS`]), with d_est adaptive.
    Horizon,
}

impl SweepAxis {
    /// The values swept.
    #[must_use]
    pub const fn values(self) -> &'static [i32] {
        match self {
            SweepAxis::Delay => &SWEEP_OFFSETS,
            SweepAxis::Horizon => &SWEEP_HORIZONS,
        }
    }

    /// d_est modes swept (`true`: adaptive).
    #[must_use]
    pub const fn modes(self) -> &'static [bool] {
        match self {
            SweepAxis::Delay => &[false, true],
            SweepAxis::Horizon => &[true],
        }
    }

    /// The axis label.
    #[must_use]
    pub const fn label(self) -> &'static str {
        match self {
            SweepAxis::Delay => "shift of the median delay from d_est, frames",
            SweepAxis::Horizon => "execution horizon s, frames",
        }
    }

    /// The option and file stem.
    #[must_use]
    pub const fn name(self) -> &'static str {
        match self {
            SweepAxis::Delay => "delay",
            SweepAxis::Horizon => "s",
        }
    }
}

/// Execution horizons, frames, that `--sweep-s` runs.
pub const SWEEP_HORIZONS: [i32; 6] = [2, 3, 4, 5, 6, 8];

/// One cell of a sweep.
#[derive(Debug, Serialize)]
pub struct SweepCell {
    /// The swept value: the median delay's shift (frames) or s (frames).
    pub value: i32,
    /// d_est follows the measured delay.
    pub adaptive: bool,
    /// The cell's summary.
    pub summary: Summary,
}

/// Makes the per-trial progress callback of a batch from its label and size.
pub type Progress<'a> = &'a mut dyn FnMut(&str, usize) -> Box<dyn Fn() + Sync>;

/// Every spec at every value of `axis`, in each of its d_est modes, on `jobs` threads;
/// `progress(label, trials)` makes the per-trial callback of each batch.
///
/// # Errors
/// The first trial's error.
pub fn sweep_cells(
    axis: SweepAxis,
    config: &RobotConfig,
    body: &Body,
    specs: &[TrialSpec],
    jobs: usize,
    progress: Progress<'_>,
) -> Result<Vec<SweepCell>, String> {
    let mut cells: Vec<SweepCell> = Vec::new();
    for &adaptive in axis.modes() {
        for &value in axis.values() {
            let run: Vec<TrialSpec> = specs
                .iter()
                .map(|s| {
                    let mut s = s.clone();
                    match axis {
                        SweepAxis::Delay => s.latency.offset_frames = value,
                        SweepAxis::Horizon => s.horizon = usize::try_from(value).ok(),
                    }
                    s.adaptive_d_est = Some(adaptive);
                    s
                })
                .collect();
            let label = format!(
                "seam eval --sweep-{} {value} {}",
                axis.name(),
                if adaptive { "adaptive" } else { "fixed" }
            );
            let tick = progress(&label, run.len());
            let trials = run_all(config, body, &run, jobs, &*tick)?;
            let records: Vec<TrialRecord> = trials.iter().map(TrialRecord::of).collect();
            for summary in summarise(&records) {
                cells.push(SweepCell {
                    value,
                    adaptive,
                    summary,
                });
            }
        }
    }
    Ok(cells)
}
