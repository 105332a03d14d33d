//! Per-trial records and per-(task, method) summaries: JSON, the terminal table.

use super::trial::Trial;
use serde::Serialize;
use std::fmt::Write;

/// RMS jerk over the arm groups (groups whose name starts with `arm`), rad/s³: the RMS of
/// the groups' RMS values, which is the RMS over all arm joints when the arms have equal
/// joint counts.
#[must_use]
pub fn arm_jerk(report: &crate::sim::SimReport) -> f64 {
    let arms: Vec<f64> = report
        .groups
        .iter()
        .filter(|g| g.name.starts_with("arm"))
        .map(|g| g.rms_jerk)
        .collect();
    if arms.is_empty() {
        return 0.0;
    }
    (arms.iter().map(|x| x * x).sum::<f64>() / arms.len() as f64).sqrt()
}

/// One trial as written to JSON.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct TrialRecord {
    /// Task.
    pub task: String,
    /// Method.
    pub method: String,
    /// Trial seed.
    pub seed: u64,
    /// Completion score by milestones, 0..1.
    pub score: f64,
    /// Every milestone reached.
    pub completed: bool,
    /// Task time of the last milestone, s.
    pub completion_s: Option<f64>,
    /// The failure that ended the trial.
    pub failure: Option<String>,
    /// Non-terminal incidents (knocked or missed items, slipped grasps).
    pub incidents: Vec<String>,
    /// Milestones with their task times, s.
    pub milestones: Vec<(String, Option<f64>)>,
    /// RMS jerk of the arms' commands, rad/s³.
    pub rms_jerk_arm: f64,
    /// Mean seam jump at a switch, rad.
    pub seam_jump_mean: f64,
    /// Largest seam jump, rad.
    pub seam_jump_max: f64,
    /// Largest peak error of a time-optimal rejoin of a switch, rad (see
    /// [`SimReport::rejoin_peak_max`](crate::sim::SimReport::rejoin_peak_max)).
    pub rejoin_peak_max: f64,
    /// Limit violations on the commanded positions.
    pub violations_command: u64,
    /// Limit violations on the decoded CAN targets.
    pub violations_can: u64,
    /// Chunks executed.
    pub chunks_executed: u32,
    /// Stale chunks.
    pub chunks_stale: u32,
    /// Chunks the scheduler skipped (answers to a plan no longer in force).
    pub chunks_skipped: u32,
    /// Plan underruns.
    pub underruns: u32,
    /// RMS of command − reference over revolute joints while running, rad.
    pub tracking_rms: f64,
    /// Largest |command − reference| over revolute joints while running, rad.
    pub tracking_max: f64,
    /// Largest |command − (reference + the limiter's planned seam offsets)| over revolute
    /// joints while running, rad.
    pub follower_max: f64,
    /// The reference's own peak |v|/vmax (analytic) while running.
    pub reference_v_ratio: f64,
    /// The reference's own peak |a|/amax (analytic) while running.
    pub reference_a_ratio: f64,
    /// Requests the policy failed to answer.
    pub policy_errors: u32,
}

impl TrialRecord {
    /// The record of `t`.
    #[must_use]
    pub fn of(t: &Trial) -> Self {
        let r = &t.report;
        TrialRecord {
            task: t.spec.task.as_str().into(),
            method: t.spec.method.as_str().into(),
            seed: t.spec.seed,
            score: t.score.score,
            completed: t.score.completed,
            completion_s: t.score.completion_s,
            failure: t
                .score
                .failure
                .map(|f| format!("{:.2} s: {}", f.t_s, f.what)),
            incidents: t
                .score
                .incidents
                .iter()
                .map(|i| format!("{:.2} s: {}", i.t_s, i.what))
                .collect(),
            milestones: t
                .score
                .milestones
                .iter()
                .map(|m| (m.name.to_string(), m.done_s))
                .collect(),
            rms_jerk_arm: arm_jerk(r),
            seam_jump_mean: r.seam_jump_mean,
            seam_jump_max: r.seam_jump_max,
            rejoin_peak_max: r.rejoin_peak_max,
            violations_command: r.limits.violations,
            violations_can: r.can_violations,
            chunks_executed: r.chunks_executed,
            chunks_stale: r.chunks_stale,
            chunks_skipped: r.chunks_skipped,
            underruns: r.underruns,
            tracking_rms: r.tracking_rms,
            tracking_max: r.tracking_max,
            follower_max: r.follower_max,
            reference_v_ratio: r.reference_v_ratio,
            reference_a_ratio: r.reference_a_ratio,
            policy_errors: t.policy_errors,
        }
    }
}

/// The trials of one (task, method).
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Summary {
    /// Task.
    pub task: String,
    /// Method.
    pub method: String,
    /// Trials.
    pub trials: usize,
    /// Mean score.
    pub score_mean: f64,
    /// Lowest score.
    pub score_min: f64,
    /// Trials that reached every milestone.
    pub completed: usize,
    /// Mean completion time over the completed trials, s.
    pub completion_s_mean: Option<f64>,
    /// Trials ended by a failure.
    pub failures: usize,
    /// Non-terminal incidents over all trials.
    pub incidents: usize,
    /// Mean arm RMS jerk, rad/s³.
    pub rms_jerk_arm: f64,
    /// Mean seam jump, rad.
    pub seam_jump_mean: f64,
    /// Largest seam jump over the trials, rad.
    pub seam_jump_max: f64,
    /// Largest time-optimal rejoin peak over the trials, rad.
    pub rejoin_peak_max: f64,
    /// Largest excess of a trial's `tracking_max` over its `rejoin_peak_max`, rad: how much
    /// further than a time-optimal rejoin of its worst switch the command strayed.
    pub tracking_excess: f64,
    /// Command limit violations, summed.
    pub violations_command: u64,
    /// CAN limit violations, summed.
    pub violations_can: u64,
    /// Largest |command − reference| over revolute joints over the trials, rad (how far
    /// the jerk limiter strayed from the reference).
    pub tracking_max: f64,
    /// Largest follower error over the trials, rad (see [`TrialRecord::follower_max`]).
    pub follower_max: f64,
    /// The reference's own largest |v|/vmax over the trials.
    pub reference_v_ratio: f64,
    /// The reference's own largest |a|/amax over the trials.
    pub reference_a_ratio: f64,
    /// Stale chunks, summed.
    pub chunks_stale: u64,
    /// Policy errors, summed.
    pub policy_errors: u64,
}

fn mean(xs: impl Iterator<Item = f64>) -> Option<f64> {
    let (s, n) = xs.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    (n > 0).then(|| s / n as f64)
}

/// Summaries of `records`, one per (task, method) in order of first appearance.
#[must_use]
pub fn summarise(records: &[TrialRecord]) -> Vec<Summary> {
    let mut keys: Vec<(String, String)> = Vec::new();
    for r in records {
        let k = (r.task.clone(), r.method.clone());
        if !keys.contains(&k) {
            keys.push(k);
        }
    }
    keys.into_iter()
        .map(|(task, method)| {
            let rs: Vec<&TrialRecord> = records
                .iter()
                .filter(|r| r.task == task && r.method == method)
                .collect();
            Summary {
                trials: rs.len(),
                score_mean: mean(rs.iter().map(|r| r.score)).unwrap_or(0.0),
                score_min: rs.iter().map(|r| r.score).fold(f64::INFINITY, f64::min),
                completed: rs.iter().filter(|r| r.completed).count(),
                completion_s_mean: mean(rs.iter().filter_map(|r| r.completion_s)),
                failures: rs.iter().filter(|r| r.failure.is_some()).count(),
                incidents: rs.iter().map(|r| r.incidents.len()).sum(),
                rms_jerk_arm: mean(rs.iter().map(|r| r.rms_jerk_arm)).unwrap_or(0.0),
                seam_jump_mean: mean(rs.iter().map(|r| r.seam_jump_mean)).unwrap_or(0.0),
                seam_jump_max: rs.iter().map(|r| r.seam_jump_max).fold(0.0, f64::max),
                rejoin_peak_max: rs.iter().map(|r| r.rejoin_peak_max).fold(0.0, f64::max),
                tracking_excess: rs
                    .iter()
                    .map(|r| r.tracking_max - r.rejoin_peak_max)
                    .fold(f64::NEG_INFINITY, f64::max),
                violations_command: rs.iter().map(|r| r.violations_command).sum(),
                violations_can: rs.iter().map(|r| r.violations_can).sum(),
                tracking_max: rs.iter().map(|r| r.tracking_max).fold(0.0, f64::max),
                follower_max: rs.iter().map(|r| r.follower_max).fold(0.0, f64::max),
                reference_v_ratio: rs.iter().map(|r| r.reference_v_ratio).fold(0.0, f64::max),
                reference_a_ratio: rs.iter().map(|r| r.reference_a_ratio).fold(0.0, f64::max),
                chunks_stale: rs.iter().map(|r| u64::from(r.chunks_stale)).sum(),
                policy_errors: rs.iter().map(|r| u64::from(r.policy_errors)).sum(),
                task,
                method,
            }
        })
        .collect()
}

/// The results table: one row per (task, method): mean and lowest score, trials completed,
/// mean completion time of the completed ones, trials ended by a failure, mean arm RMS
/// jerk (rad/s³), mean and largest seam jump (rad), largest |command − reference| on the
/// arms (rad), the largest follower error (rad), the reference's own peak |v|/vmax and
/// |a|/amax, and limit
/// violations on the commands / decoded CAN targets.
#[must_use]
pub fn table(summaries: &[Summary]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:<10} {:<12} {:>6} {:>6} {:>5} {:>7} {:>5} {:>9} {:>9} {:>8} {:>7} {:>7} {:>7} {:>7} {:>6} {:>6} {:>9}",
        "task",
        "method",
        "score",
        "min",
        "done",
        "time_s",
        "fail",
        "jerk_arm",
        "seam_mean",
        "seam_max",
        "rejoin",
        "trk_max",
        "trk_ovr",
        "fol_max",
        "ref_v",
        "ref_a",
        "viol c/can"
    );
    let mut last = String::new();
    for r in summaries {
        if !last.is_empty() && last != r.task {
            s.push('\n');
        }
        last.clone_from(&r.task);
        let _ = writeln!(
            s,
            "{:<10} {:<12} {:>6.3} {:>6.3} {:>5} {:>7} {:>5} {:>9.1} {:>9.4} {:>8.4} {:>7.3} {:>7.3} {:>7.3} {:>7.3} {:>6.2} {:>6.2} {:>9}",
            r.task,
            r.method,
            r.score_mean,
            r.score_min,
            format!("{}/{}", r.completed, r.trials),
            r.completion_s_mean
                .map_or_else(|| "-".to_string(), |t| format!("{t:.2}")),
            r.failures,
            r.rms_jerk_arm,
            r.seam_jump_mean,
            r.seam_jump_max,
            r.rejoin_peak_max,
            r.tracking_max,
            r.tracking_excess,
            r.follower_max,
            r.reference_v_ratio,
            r.reference_a_ratio,
            format!("{}/{}", r.violations_command, r.violations_can),
        );
    }
    s
}
