//! The demonstration: `seam demo`, the default robot, one task, all six methods.
//!
//! Runs a few trials of one task (default `placement`, where the methods differ most in
//! both time and smoothness) for every method through the whole
//! stack (see [`crate::eval`]), prints the results table, and writes into a folder
//! (default `seam-demo/`): `summary.svg` (score, completion time, arm RMS jerk and seam
//! jump per method), `switch.svg` (one joint's reference, command and actual position
//! around a chunk switch, one panel per method), `trajectory.svg` (that joint's commanded
//! position and velocity over the first trial, every method) and `results.json`.

use crate::eval::{
    body_from_config, default_jobs, plots, report_tables, run_with_bar, specs, PrefixSource,
    RunSpec, Trial,
};
use seam_controller::Method;
use seam_policy::TaskKind;
use std::path::PathBuf;

/// Arguments of `seam demo`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// conveyor, placement or sequence.
    #[arg(long, default_value = "placement")]
    pub task: String,
    /// Folder for the figures and results.
    #[arg(long, default_value = "seam-demo")]
    pub out: PathBuf,
    /// Virtual seconds per trial (default: the task's own length).
    #[arg(long)]
    pub seconds: Option<f64>,
    /// Trials per method.
    #[arg(long, default_value_t = 6)]
    pub trials: u32,
    /// Run seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// The robot configuration.
    #[command(flatten)]
    pub config: seam_daemon::ConfigArg,
    /// Worker threads (default: the machine's parallelism).
    #[arg(long)]
    pub jobs: Option<usize>,
}

/// The joint the figures follow for a task: (arm index 0 left / 1 right, joint index 0..7).
#[must_use]
pub fn traced_joint(task: TaskKind) -> (usize, usize) {
    match task {
        // The left hand takes the first items as they enter: its yaw follows the belt.
        TaskKind::Conveyor => (0, 0),
        // The right arm's shoulder pitch carries the descent into the slot.
        TaskKind::Placement => (1, 1),
        TaskKind::Sequence | TaskKind::Obstacle => (1, 0),
    }
}

/// Runs `seam demo`.
///
/// # Errors
/// A message for the user.
pub fn main(args: Args) -> Result<(), String> {
    let started = std::time::Instant::now();
    let config = args.config.load()?;
    let body = body_from_config(&config)?;
    let task = TaskKind::from_name(&args.task).ok_or_else(|| {
        format!(
            "unknown task {:?}: conveyor, placement or sequence",
            args.task
        )
    })?;
    if args.trials == 0 {
        return Err("--trials must be at least 1".into());
    }
    if let Some(s) = args.seconds {
        if !(s > 0.0 && s.is_finite()) {
            return Err("--seconds must be positive".into());
        }
    }
    let (arm, joint) = traced_joint(task);
    let dof = body
        .arms()
        .get(arm)
        .and_then(|a| a.joints.get(joint).copied())
        .unwrap_or(0);
    let joint_name = config
        .joints()
        .nth(dof)
        .map_or_else(|| format!("dof {dof}"), |j| j.joint.name.to_string());
    let steps = 8;
    let mut all = specs(
        &[task],
        &Method::ALL,
        args.trials,
        args.seed,
        args.seconds,
        steps,
        crate::eval::PrefixSource::Controller,
    );
    for s in all.iter_mut() {
        if s.seed == crate::eval::trial_seed(args.seed, task, 0) {
            s.trace_dof = Some(dof);
        }
    }
    let seconds = all.first().map_or(0.0, |s| s.seconds);
    eprintln!(
        "seam demo: {task}, {} methods × {} trials × {seconds} s virtual, {} DoF, H {} s {} d_est {}",
        Method::ALL.len(),
        args.trials,
        config.dof(),
        config.h,
        config.s,
        config.d_est
    );
    let run = RunSpec {
        seed: args.seed,
        trials: args.trials,
        steps,
        prefix: PrefixSource::Controller,
        jobs: args.jobs.unwrap_or_else(default_jobs),
    };
    let (trials, results) = run_with_bar(&config, &body, &all, &run, "seam demo")?;
    println!(
        "seam demo: task {task}, {} trial(s) of {seconds} s per method, seed {}",
        args.trials, args.seed
    );
    print!("{}", report_tables(&results));

    let dir = &args.out;
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let traced: Vec<&Trial> = trials.iter().filter(|t| t.trace.is_some()).collect();
    let title = format!("seam demo: {task}");
    let files = [
        (
            "summary.svg",
            plots::summary_figure(
                &format!("{title}, {} trials", args.trials),
                &results.summaries,
            ),
        ),
        (
            "switch.svg",
            plots::switch_figure(
                &format!("{title}: {joint_name} around a chunk switch (first trial)"),
                &traced,
                &joint_name,
                5.0,
            ),
        ),
        (
            "trajectory.svg",
            plots::trajectory_figure(&format!("{title}: first trial"), &traced, &joint_name),
        ),
    ];
    let mut written = Vec::new();
    for (name, fig) in files {
        let p = dir.join(name);
        fig.write(&p)?;
        written.push(p);
    }
    let p = dir.join("results.json");
    let json = serde_json::to_string_pretty(&results).map_err(|e| e.to_string())?;
    std::fs::write(&p, json).map_err(|e| format!("{}: {e}", p.display()))?;
    written.push(p);
    println!();
    for p in &written {
        println!("wrote {}", p.display());
    }
    println!(
        "seam demo: {} trials in {:.1} s",
        all.len(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}
