//! Per-trial records and per-(task, method) summaries: JSON, the terminal table.

use super::stats::{bootstrap_mean, paired_difference, seed_of, Estimate};
use super::trial::Trial;
use crate::table::{Col, Table};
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
    /// RMS translational jerk of the hands (the larger arm), m/s³.
    pub ee_rms_jerk: f64,
    /// Running ticks at which the reference put a hand outside the task's workspace.
    pub workspace_exits: u64,
    /// Executed chunks the policy had marked diverged.
    pub chunks_diverged: u32,
    /// Committed plans the policy checked against an observed obstacle.
    pub plans_scored: u32,
    /// Of those, the ones it found diverged.
    pub plans_diverged: u32,
    /// `obstacle`: the change, the collision and the reaction.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub obstacle: Option<super::obstacle::Outcome>,
}

impl TrialRecord {
    /// The record of `t`.
    #[must_use]
    pub fn of(t: &Trial) -> Self {
        let r = &t.report;
        TrialRecord {
            task: t.spec.task.as_str().into(),
            method: super::obstacle::label(t),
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
            underruns: r.counters.underruns,
            tracking_rms: r.tracking_rms,
            tracking_max: r.tracking_max,
            follower_max: r.follower_max,
            reference_v_ratio: r.reference_v_ratio,
            reference_a_ratio: r.reference_a_ratio,
            policy_errors: t.policy_errors,
            ee_rms_jerk: t.ee_rms_jerk,
            workspace_exits: t.workspace_exits,
            chunks_diverged: r.chunks_diverged,
            plans_scored: t.plans_scored,
            plans_diverged: t.plans_diverged,
            obstacle: t.obstacle,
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
    /// Mean score with its 95 % bootstrap interval.
    pub score: Estimate,
    /// Lowest score.
    pub score_min: f64,
    /// Trials that reached every milestone.
    pub completed: usize,
    /// Mean completion time over the completed trials, s, with its 95 % bootstrap interval;
    /// `None` when no trial completed.
    pub completion_s: Option<Estimate>,
    /// Trials ended by a failure.
    pub failures: usize,
    /// Non-terminal incidents over all trials.
    pub incidents: usize,
    /// Mean arm RMS jerk, rad/s³, with its 95 % bootstrap interval.
    pub jerk_arm: Estimate,
    /// Mean RMS translational jerk of the hands, m/s³, with its 95 % bootstrap interval.
    pub ee_jerk: Estimate,
    /// Trials in which the reference put a hand outside the task's workspace.
    pub workspace_exit_trials: usize,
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

/// No values.
const EMPTY: Estimate = Estimate {
    mean: f64::NAN,
    lo: f64::NAN,
    hi: f64::NAN,
    n: 0,
};

/// The bootstrap estimate of `f` over the trials of one cell, seeded by the cell and the
/// metric's name.
fn estimate(
    rs: &[&TrialRecord],
    metric: &str,
    f: impl Fn(&TrialRecord) -> Option<f64>,
) -> Option<Estimate> {
    let xs: Vec<f64> = rs.iter().filter_map(|r| f(r)).collect();
    let label = rs.first().map_or(String::new(), |r| {
        format!("{}/{}/{metric}", r.task, r.method)
    });
    bootstrap_mean(&xs, seed_of(&label))
}

fn mean(xs: impl Iterator<Item = f64>) -> Option<f64> {
    let (s, n) = xs.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    (n > 0).then(|| s / n as f64)
}

/// The (task, method) cells of `records`, in order of first appearance.
fn cells(records: &[TrialRecord]) -> Vec<(String, String)> {
    let mut keys: Vec<(String, String)> = Vec::new();
    for r in records {
        let k = (r.task.clone(), r.method.clone());
        if !keys.contains(&k) {
            keys.push(k);
        }
    }
    keys
}

/// Summaries of `records`, one per (task, method) in order of first appearance.
#[must_use]
pub fn summarise(records: &[TrialRecord]) -> Vec<Summary> {
    cells(records)
        .into_iter()
        .map(|(task, method)| {
            let rs: Vec<&TrialRecord> = records
                .iter()
                .filter(|r| r.task == task && r.method == method)
                .collect();
            Summary {
                trials: rs.len(),
                score: estimate(&rs, "score", |r| Some(r.score)).unwrap_or(EMPTY),
                score_min: rs.iter().map(|r| r.score).fold(f64::INFINITY, f64::min),
                completed: rs.iter().filter(|r| r.completed).count(),
                completion_s: estimate(&rs, "time", |r| r.completion_s),
                failures: rs.iter().filter(|r| r.failure.is_some()).count(),
                incidents: rs.iter().map(|r| r.incidents.len()).sum(),
                jerk_arm: estimate(&rs, "jerk", |r| Some(r.rms_jerk_arm)).unwrap_or(EMPTY),
                ee_jerk: estimate(&rs, "ee_jerk", |r| Some(r.ee_rms_jerk)).unwrap_or(EMPTY),
                workspace_exit_trials: rs.iter().filter(|r| r.workspace_exits > 0).count(),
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

/// `mean [lo, hi]` with `d` decimals, `-` without values.
pub(crate) fn interval(e: Option<&Estimate>, d: usize) -> String {
    match e {
        Some(e) if e.n > 0 => format!("{:.d$} [{:.d$},{:.d$}]", e.mean, e.lo, e.hi),
        _ => "-".into(),
    }
}

/// The outcome table: one row per (task, method): mean score with its 95 % bootstrap
/// interval, trials completed, mean completion time of the completed ones with its
/// interval, trials ended by a failure, mean arm RMS jerk (rad/s³) and hand RMS jerk (m/s³)
/// with their intervals, trials whose reference left the workspace, and limit violations on
/// the commands / decoded CAN targets.
#[must_use]
pub fn table(summaries: &[Summary]) -> String {
    const COLUMNS: &[Col] = &[
        Col::Left("task", 10),
        Col::Left("method", 12),
        Col::Right("score [95% CI]", 19),
        Col::Right("done", 5),
        Col::Right("time_s [95% CI]", 19),
        Col::Right("fail", 4),
        Col::Right("jerk_arm [95% CI]", 19),
        Col::Right("ee_jerk [95% CI]", 19),
        Col::Right("out", 4),
        Col::Right("viol c/can", 9),
    ];
    by_task(Table::new(COLUMNS), summaries, |t, r| {
        t.row(&[
            &r.task,
            &r.method,
            &interval(Some(&r.score), 3),
            &format!("{}/{}", r.completed, r.trials),
            &interval(r.completion_s.as_ref(), 2),
            &r.failures,
            &interval(Some(&r.jerk_arm), 1),
            &interval(Some(&r.ee_jerk), 2),
            &r.workspace_exit_trials,
            &format!("{}/{}", r.violations_command, r.violations_can),
        ]);
    })
}

/// Writes one row per summary with `row`, a blank line between tasks.
fn by_task(mut t: Table, summaries: &[Summary], row: impl Fn(&mut Table, &Summary)) -> String {
    let mut last = "";
    for r in summaries {
        if !last.is_empty() && last != r.task {
            t.gap();
        }
        last = &r.task;
        row(&mut t, r);
    }
    t.finish()
}

/// The tracking table: one row per (task, method): mean and largest seam jump, the largest
/// time-optimal rejoin peak, largest |command − reference| over revolute joints and its
/// largest excess over a trial's own rejoin peak, the largest follower error (rad), and the
/// reference's own peak |v|/vmax and |a|/amax.
#[must_use]
pub fn tracking_table(summaries: &[Summary]) -> String {
    const COLUMNS: &[Col] = &[
        Col::Left("task", 10),
        Col::Left("method", 12),
        Col::Right("seam_mean", 9),
        Col::Right("seam_max", 8),
        Col::Right("rejoin", 7),
        Col::Right("trk_max", 7),
        Col::Right("trk_ovr", 7),
        Col::Right("fol_max", 7),
        Col::Right("ref_v", 6),
        Col::Right("ref_a", 6),
    ];
    let fixed = |x: f64, d: usize| format!("{x:.d$}");
    by_task(Table::new(COLUMNS), summaries, |t, r| {
        t.row(&[
            &r.task,
            &r.method,
            &fixed(r.seam_jump_mean, 4),
            &fixed(r.seam_jump_max, 4),
            &fixed(r.rejoin_peak_max, 3),
            &fixed(r.tracking_max, 3),
            &fixed(r.tracking_excess, 3),
            &fixed(r.follower_max, 3),
            &fixed(r.reference_v_ratio, 2),
            &fixed(r.reference_a_ratio, 2),
        ]);
    })
}

/// One method's score against a reference method on the same trial seeds.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Difference {
    /// Task.
    pub task: String,
    /// The method.
    pub method: String,
    /// The method it is compared with.
    pub against: String,
    /// Mean paired score difference (method − against) with its 95 % bootstrap interval.
    pub score: Estimate,
    /// Does the interval exclude 0?
    pub significant: bool,
}

/// Every method's score against `against` per task, paired by trial seed; cells whose
/// trial seeds do not line up are left out.
#[must_use]
pub fn differences(records: &[TrialRecord], against: &str) -> Vec<Difference> {
    let mut out = Vec::new();
    for (task, method) in cells(records) {
        if method == against {
            continue;
        }
        let of = |m: &str| -> Vec<&TrialRecord> {
            records
                .iter()
                .filter(|r| r.task == task && r.method == m)
                .collect()
        };
        let (a, b) = (of(&method), of(against));
        if a.iter().map(|r| r.seed).ne(b.iter().map(|r| r.seed)) {
            continue;
        }
        let xa: Vec<f64> = a.iter().map(|r| r.score).collect();
        let xb: Vec<f64> = b.iter().map(|r| r.score).collect();
        let label = format!("{task}/{method}-{against}");
        if let Some(e) = paired_difference(&xa, &xb, seed_of(&label)) {
            out.push(Difference {
                task: task.clone(),
                method: method.clone(),
                against: against.into(),
                score: e,
                significant: e.excludes(0.0),
            });
        }
    }
    out
}

/// The differences as a table.
#[must_use]
pub fn differences_table(diffs: &[Difference]) -> String {
    let mut s = String::new();
    let Some(first) = diffs.first() else {
        return s;
    };
    let _ = writeln!(
        s,
        "{:<10} {:<12} {:>26} significant",
        "task",
        "method",
        format!("score − {} [95% CI]", first.against),
    );
    for d in diffs {
        let _ = writeln!(
            s,
            "{:<10} {:<12} {:>26} {}",
            d.task,
            d.method,
            interval(Some(&d.score), 3),
            if d.significant { "yes" } else { "no" }
        );
    }
    s
}
