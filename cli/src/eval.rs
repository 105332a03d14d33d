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

pub mod plots;
pub mod stats;
pub mod summary;
pub mod trial;

use crate::config_file;
use indicatif::{ProgressBar, ProgressStyle};
use seam_controller::config::RobotConfig;
use seam_controller::Method;
use seam_policy::{Body, LatencyShape, TaskKind};
use serde::Serialize;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

pub use summary::{
    differences, differences_table, summarise, table, tracking_table, Difference, Summary,
    TrialRecord,
};
pub use trial::{
    body_from_config, run_trial, trial_seed, Latency, PrefixSource, Trace, Trial, TrialSpec,
};

/// Arguments of `seam eval`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// conveyor, placement, sequence, or all.
    #[arg(long, default_value = "all")]
    pub task: String,
    /// sync, async, async-blend, simple, infer, train, or all.
    #[arg(long, default_value = "all")]
    pub method: String,
    /// Trials per (task, method).
    #[arg(long, default_value_t = 20)]
    pub trials: u32,
    /// Run seed; trial seeds derive from it.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Virtual seconds per trial (default: the task's own length).
    #[arg(long)]
    pub seconds: Option<f64>,
    /// Denoising (Euler) steps per chunk.
    #[arg(long, default_value_t = 8)]
    pub steps: usize,
    /// Robot configuration (TOML); the default robot when omitted.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Print JSON (summaries and every trial) instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Write results.json and eval.svg into this folder.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Worker threads (default: the machine's parallelism).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Committed plan for simple/infer/train: `controller` (sent with the request) or
    /// `latest` (the policy's own previous chunk; an idealisation, see the docs).
    #[arg(long, default_value = "controller")]
    pub prefix: String,
    /// Shape of the inference time: lognormal (with 3 % stalls), fixed, normal, heavy
    /// (three times the spread and the stalls) or spike (requests 20–29 take 1.2 s longer).
    #[arg(long, default_value = "lognormal")]
    pub latency: String,
    /// Factor on infer's inference time, the cost of its guidance (default: see the docs of
    /// `eval::trial::INFER_COST`).
    #[arg(long, default_value_t = trial::INFER_COST)]
    pub infer_cost: f64,
    /// d_est: `adaptive` (following the measured delay's median, as a robot would, so each
    /// method plans with its own latency), `fixed` at the configuration's value, or `config`
    /// (as the robot configuration says).
    #[arg(long, default_value = "adaptive")]
    pub d_est: String,
    /// Sweep the median delay from 3 frames below d_est to 4 above, with d_est fixed and
    /// adaptive: score and jerk against the shift (delay_sweep.svg and .json in --out).
    /// Runs 16 times the trials: use --task, --method and --trials to size it.
    #[arg(long)]
    pub sweep_delay: bool,
    /// Sweep the execution horizon s over 2, 3, 4, 5, 6, 8 frames (d_est adaptive): score and
    /// jerk against s (s_sweep.svg and .json in --out).
    #[arg(long)]
    pub sweep_s: bool,
}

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
    TaskKind::from_name(name)
        .map(|t| vec![t])
        .ok_or_else(|| format!("unknown task {name:?}: conveyor, placement, sequence or all"))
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

/// Runs `specs` on `jobs` threads (at least one), ticking `progress` once per trial, and
/// returns the trials in the order of `specs`.
///
/// # Errors
/// The first trial's error.
pub fn run_all(
    config: &RobotConfig,
    body: &Body,
    specs: &[TrialSpec],
    jobs: usize,
    progress: Option<&ProgressBar>,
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
                if let Some(p) = progress {
                    p.inc(1);
                }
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

/// A progress bar on stderr for `n` trials (hidden when stderr is not a terminal).
#[must_use]
pub fn progress_bar(n: usize, what: &str) -> ProgressBar {
    let p = ProgressBar::new(n as u64);
    if let Ok(style) = ProgressStyle::with_template(
        "{prefix} [{bar:40}] {pos}/{len} trials, {elapsed} (eta {eta})",
    ) {
        p.set_style(style.progress_chars("=> "));
    }
    p.set_prefix(what.to_string());
    p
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

/// Runs `specs` on `run.jobs` threads behind a progress bar labelled `what`, and gathers
/// their records and per-(task, method) summaries; the trials come back too (their traces
/// feed the figures).
///
/// # Errors
/// The first trial's error.
pub fn run_with_results(
    config: &RobotConfig,
    body: &Body,
    specs: &[TrialSpec],
    run: &RunSpec,
    what: &str,
) -> Result<(Vec<Trial>, Results), String> {
    let bar = progress_bar(specs.len(), what);
    let trials = run_all(config, body, specs, run.jobs, Some(&bar))?;
    bar.finish_and_clear();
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

/// Runs `seam eval`.
///
/// # Errors
/// A message for the user.
pub fn main(args: Args) -> Result<(), String> {
    let config = config_file::load(args.config.as_deref()).map_err(|e| e.to_string())?;
    let body = body_from_config(&config)?;
    let ts = tasks(&args.task)?;
    let ms = methods(&args.method)?;
    if args.trials == 0 {
        return Err("--trials must be at least 1".into());
    }
    if let Some(s) = args.seconds {
        if !(s > 0.0 && s.is_finite()) {
            return Err("--seconds must be positive".into());
        }
    }
    if args.steps == 0 {
        return Err("--steps must be at least 1".into());
    }
    let prefix = PrefixSource::from_name(&args.prefix)
        .ok_or_else(|| format!("unknown --prefix {:?}: controller or latest", args.prefix))?;
    let all = specs(
        &ts,
        &ms,
        args.trials,
        args.seed,
        args.seconds,
        args.steps,
        prefix,
    );
    let shape = LatencyShape::from_name(&args.latency).ok_or_else(|| {
        format!(
            "unknown --latency {:?}: lognormal, fixed, normal, heavy or spike",
            args.latency
        )
    })?;
    if !(args.infer_cost.is_finite() && args.infer_cost > 0.0) {
        return Err("--infer-cost must be positive".into());
    }
    let adaptive = match args.d_est.as_str() {
        "config" => None,
        "fixed" => Some(false),
        "adaptive" => Some(true),
        other => {
            return Err(format!(
                "unknown --d-est {other:?}: fixed, adaptive or config"
            ))
        }
    };
    let latency = Latency {
        shape,
        infer_cost: args.infer_cost,
        offset_frames: 0,
    };
    let mut all = all;
    for s in &mut all {
        s.latency = latency;
        s.adaptive_d_est = adaptive;
    }
    let started = std::time::Instant::now();
    if args.sweep_delay {
        return sweep(SweepAxis::Delay, &args, &config, &body, &all, started);
    }
    if args.sweep_s {
        return sweep(SweepAxis::Horizon, &args, &config, &body, &all, started);
    }
    let run = RunSpec {
        seed: args.seed,
        trials: args.trials,
        steps: args.steps,
        prefix,
        jobs: args.jobs.unwrap_or_else(default_jobs),
    };
    let (_, results) = run_with_results(&config, &body, &all, &run, "seam eval")?;
    let json = serde_json::to_string_pretty(&results).map_err(|e| e.to_string())?;
    if args.json {
        println!("{json}");
    } else {
        println!(
            "seam eval: {} trial(s) per task and method, seed {}, {} denoising steps, H {}, s {}, d_est {} ({}), latency {}, infer cost ×{}, plan from {}",
            args.trials, args.seed, args.steps, config.h, config.s, config.d_est, args.d_est, shape.as_str(), args.infer_cost, prefix.as_str()
        );
        print!("{}", report_tables(&results));
    }
    if let Some(dir) = &args.out {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        let p = dir.join("results.json");
        std::fs::write(&p, &json).map_err(|e| format!("{}: {e}", p.display()))?;
        let fig = plots::summary_figure("seam eval: closed-loop tasks", &results.summaries);
        fig.write(&dir.join("eval.svg"))?;
        eprintln!(
            "wrote {} and {}",
            p.display(),
            dir.join("eval.svg").display()
        );
    }
    eprintln!(
        "seam eval: {} trials in {:.1} s",
        all.len(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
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

/// `seam eval --sweep-delay` / `--sweep-s`: every spec at every value of the axis, in each of
/// its d_est modes; a table, and `<axis>_sweep.svg` / `.json` in `--out`.
fn sweep(
    axis: SweepAxis,
    args: &Args,
    config: &RobotConfig,
    body: &Body,
    specs: &[TrialSpec],
    started: std::time::Instant,
) -> Result<(), String> {
    let mut cells: Vec<SweepCell> = Vec::new();
    let jobs = args.jobs.unwrap_or_else(default_jobs);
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
            let bar = progress_bar(run.len(), &label);
            let trials = run_all(config, body, &run, jobs, Some(&bar))?;
            bar.finish_and_clear();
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
    println!(
        "seam eval --sweep-{}: {} trial(s) per cell, seed {}, d_est {}; x = {}",
        axis.name(),
        args.trials,
        args.seed,
        config.d_est,
        axis.label()
    );
    print!("{}", plots::sweep_table(axis, &cells));
    if let Some(dir) = &args.out {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        let stem = format!("{}_sweep", axis.name());
        let p = dir.join(format!("{stem}.json"));
        let json = serde_json::to_string_pretty(&cells).map_err(|e| e.to_string())?;
        std::fs::write(&p, json).map_err(|e| format!("{}: {e}", p.display()))?;
        plots::sweep_figure(axis, &cells, config.d_est).write(&dir.join(format!("{stem}.svg")))?;
        eprintln!("wrote {} and {stem}.svg", p.display());
    }
    eprintln!(
        "seam eval --sweep-{}: {} trials in {:.1} s",
        axis.name(),
        specs.len() * axis.values().len() * axis.modes().len(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}
