//! `seam eval`: the closed-loop evaluation of [`seam_world::eval`], its tables and figures.

pub mod plots;

use indicatif::{ProgressBar, ProgressStyle};
use seam_controller::config::RobotConfig;
use seam_policy::{Body, Divergence, LatencyShape};
pub use seam_world::eval::*;
use std::path::PathBuf;

/// Arguments of `seam eval`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// conveyor, placement, sequence, all (the three), or obstacle.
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
    /// The robot configuration.
    #[command(flatten)]
    pub config: seam_daemon::ConfigArg,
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
    /// A fault injected into every trial with the controller in the loop,
    /// `KIND@SECONDS[:ARG...]` as `seam sim --fault` takes it (repeatable).
    #[arg(long)]
    pub fault: Vec<String>,
    /// Record every trial to DIR/TASK-METHOD-SEED.mcap (`seam replay` reads them).
    #[arg(long)]
    pub record_dir: Option<PathBuf>,
    /// Divergence handling of the policy (docs/design.md): off, on, on:MARGIN_M, or both
    /// (every trial with and without).
    #[arg(long, default_value = "off")]
    pub divergence: String,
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

/// [`run_with_results`] behind a progress bar labelled `what`.
///
/// # Errors
/// The first trial's error.
pub fn run_with_bar(
    config: &RobotConfig,
    body: &Body,
    specs: &[TrialSpec],
    run: &RunSpec,
    what: &str,
) -> Result<(Vec<Trial>, Results), String> {
    let bar = progress_bar(specs.len(), what);
    let r = run_with_results(config, body, specs, run, &|| bar.inc(1));
    bar.finish_and_clear();
    r
}

/// Runs `seam eval`.
///
/// # Errors
/// A message for the user.
pub fn main(args: Args) -> Result<(), String> {
    let config = args.config.load()?;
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
    let adaptive = d_est_mode(&args.d_est)?;
    let latency = Latency {
        shape,
        infer_cost: args.infer_cost,
        offset_frames: 0,
    };
    let faults = seam_world::faults::resolve_all(&args.fault, &config)?;
    let handling = match args.divergence.as_str() {
        "both" => vec![Divergence::Off, Divergence::ON],
        d => vec![Divergence::from_name(d).ok_or("--divergence: off, on, on:MARGIN_M or both")?],
    };
    let mut all: Vec<TrialSpec> = handling
        .iter()
        .flat_map(|d| {
            all.iter().map(|s| TrialSpec {
                divergence: *d,
                ..s.clone()
            })
        })
        .collect();
    for s in &mut all {
        s.latency = latency;
        s.faults.clone_from(&faults);
        s.adaptive_d_est = adaptive;
        if let Some(dir) = &args.record_dir {
            let name = format!("{}-{}-{}.mcap", s.task.as_str(), s.method.as_str(), s.seed);
            s.record = Some(dir.join(name));
        }
    }
    if let Some(dir) = &args.record_dir {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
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
    let (trials, results) = run_with_bar(&config, &body, &all, &run, "seam eval")?;
    let json = serde_json::to_string_pretty(&results).map_err(|e| e.to_string())?;
    if args.json {
        println!("{json}");
    } else {
        println!(
            "seam eval: {} trial(s) per task and method, seed {}, {} denoising steps, H {}, s {}, d_est {} ({}), latency {}, infer cost ×{}, plan from {}",
            args.trials, args.seed, args.steps, config.h, config.s, config.d_est, args.d_est, shape.as_str(), args.infer_cost, prefix.as_str()
        );
        print!("{}", report_tables(&results));
        if ts.contains(&seam_policy::TaskKind::Obstacle) {
            let frame_s = config.frame_period_us() as f64 * 1e-6;
            print!("\n{}", obstacle::table(&obstacle::rows(&trials, frame_s)));
        }
    }
    if let Some(dir) = &args.out {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        let p = dir.join("results.json");
        std::fs::write(&p, &json).map_err(|e| format!("{}: {e}", p.display()))?;
        let fig = plots::summary_figure("seam eval: closed-loop tasks", &results.summaries);
        fig.write(&dir.join("eval.svg"))?;
        if ts.contains(&seam_policy::TaskKind::Obstacle) {
            let frame_s = config.frame_period_us() as f64 * 1e-6;
            let rows = obstacle::rows(&trials, frame_s);
            plots::obstacle_figure(&rows, &trials).write(&dir.join("obstacle.svg"))?;
        }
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
    let jobs = args.jobs.unwrap_or_else(default_jobs);
    let mut bars: Vec<ProgressBar> = Vec::new();
    let cells = sweep_cells(axis, config, body, specs, jobs, &mut |label, n| {
        if let Some(b) = bars.last() {
            b.finish_and_clear();
        }
        let bar = progress_bar(n, label);
        bars.push(bar.clone());
        Box::new(move || bar.inc(1))
    })?;
    if let Some(b) = bars.last() {
        b.finish_and_clear();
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
