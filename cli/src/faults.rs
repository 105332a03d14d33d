//! `seam faults`: every fault kind once, with the controller in the loop, and what came of
//! it: the table in the README.
//!
//! Each fault of [`seam_world::faults::catalogue`] is injected at `--at` seconds into its
//! own run of `--seconds` (the reference policy behind the link, the default method
//! async-blend); the table gives the supervisor's reaction, how long it took, when the
//! robot was at rest, whether it ran again by itself, the final state, and the limit
//! violations on the commands and on the decoded CAN targets.

use crate::report::emit;
use seam_controller::Method;
use seam_world::faults::{catalogue, run_fault, FaultRun};
use seam_world::source::SourceKind;
use std::fmt::Write as _;

/// Arguments of `seam faults`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The method the robot runs.
    #[arg(long, default_value = "async-blend")]
    pub method: String,
    /// Seconds into each run at which its fault comes.
    #[arg(long, default_value_t = 4.0)]
    pub at: f64,
    /// Virtual seconds per run (then the requested stop).
    #[arg(long, default_value_t = 9.0)]
    pub seconds: f64,
    /// Run seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// The robot configuration.
    #[command(flatten)]
    pub config: seam_daemon::ConfigArg,
    /// Print JSON instead of the table.
    #[arg(long)]
    pub json: bool,
}

fn ms(x: Option<f64>) -> String {
    x.map_or_else(|| "-".to_string(), |v| format!("{v:.0}"))
}

/// The table of `runs`.
#[must_use]
pub fn table(runs: &[FaultRun]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:<42} {:<48} {:>8} {:>8} {:>9} {:<48} {:>9}",
        "fault", "reaction", "after_ms", "rest_ms", "recovered", "final state", "viol c/can"
    );
    for r in runs {
        let _ = writeln!(
            s,
            "{:<42} {:<48} {:>8} {:>8} {:>9} {:<48} {:>5}/{}",
            r.spec,
            r.reaction.as_deref().unwrap_or("none (keeps running)"),
            ms(r.reaction_ms),
            ms(r.rest_ms),
            if r.recovered { "yes" } else { "no" },
            r.report.final_state,
            r.report.limits.violations,
            r.report.can_violations
        );
    }
    s
}

/// Runs `seam faults`.
///
/// # Errors
/// A message for a bad argument or configuration.
pub fn main(a: Args) -> Result<(), String> {
    let c = a.config.load()?;
    let method =
        Method::from_name(&a.method).ok_or_else(|| format!("unknown method {:?}", a.method))?;
    if !(a.seconds > 0.0 && a.seconds.is_finite() && a.at >= 0.0 && a.at < a.seconds) {
        return Err("--at must lie within the run of --seconds".to_string());
    }
    let mut runs = Vec::new();
    for spec in catalogue(&c, a.at) {
        let mut source = SourceKind::Reference.build(&c, a.seed)?;
        runs.push(
            run_fault(&c, method, a.seed, a.seconds, &spec, source.as_mut())
                .map_err(|e| e.to_string())?,
        );
    }
    if a.json {
        emit(&(serde_json::to_string_pretty(&runs).map_err(|e| e.to_string())? + "\n"))
    } else {
        emit(&format!(
            "seam faults: {} DoF, {}, seed {}, each fault at {} s of a {} s run (then the requested stop)\n{}",
            c.dof(),
            method.as_str(),
            a.seed,
            a.at,
            a.seconds,
            table(&runs)
        ))
    }
}
