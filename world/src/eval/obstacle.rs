//! The `obstacle` task's own figures: collisions and the reaction time, per method, with
//! and without divergence handling (docs/design.md, "Divergence").
//!
//! The reaction time is measured against the counterfactual: the same trial (same seed,
//! so the same noise, delays and network) run with a world that does not change. Both runs
//! are identical up to the first chunk predicted from an observation that shows the
//! obstacle, so the first servo tick after the change at which the right hand's actual
//! position lies more than [`REACTION_TOL_M`] from where it is in the counterfactual is the
//! first moment the robot left the plan it was on before the change. A trial in which that
//! never happens has no reaction time (it is counted, not averaged).

use super::stats::{bootstrap_mean, paired_difference, seed_of, Estimate};
use super::summary::interval;
use super::trial::Trial;
use crate::table::{Col, Table};
use seam_controller::Method;
use seam_policy::{Divergence, TaskWorld};
use serde::Serialize;

/// Distance from the counterfactual hand position that counts as a reaction, m.
pub const REACTION_TOL_M: f64 = 0.01;

/// What became of one `obstacle` trial.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Outcome {
    /// Task time the obstacle appeared, s (`None`: the carry never started).
    pub change_s: Option<f64>,
    /// The hand hit it.
    pub collided: bool,
    /// From the change to the first tick the hand left the counterfactual by more than
    /// [`REACTION_TOL_M`], s.
    pub reaction_s: Option<f64>,
    /// The obstacle's centre, m.
    pub centre: Option<[f64; 3]>,
}

/// The outcome of `main` (whose world is `world`) against `counterfactual`, the same trial
/// with an unchanging world.
#[must_use]
pub fn outcome(world: &TaskWorld, main: &Trial, counterfactual: &Trial) -> Outcome {
    let change = world.obstacle();
    let change_s = change.map(|e| e.t_s);
    let reaction_s = change_s.and_then(|t_c| {
        main.hand
            .iter()
            .zip(&counterfactual.hand)
            .filter(|((t, _), _)| *t >= t_c)
            .find(|((_, a), (_, b))| {
                let d: f64 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum();
                d.sqrt() > REACTION_TOL_M
            })
            .map(|((t, _), _)| t - t_c)
    });
    Outcome {
        change_s,
        collided: main
            .score
            .failure
            .is_some_and(|f| f.what == "hand hit the obstacle"),
        reaction_s,
        centre: change.map(|e| e.centre),
    }
}

/// A reaction: the right hand's distance from the obstacle's centre against the time since
/// it appeared (s, m), from `from_s` to `to_s`, in the first trial of `method` among
/// `trials` whose obstacle appeared with divergence handling off, in the same trial's
/// unchanged world, and in the trial of the same seed with handling on: `[unchanged, off,
/// on]`.
#[must_use]
pub fn reaction(
    trials: &[Trial],
    method: Method,
    from_s: f64,
    to_s: f64,
) -> Option<[Vec<(f64, f64)>; 3]> {
    let handled = |t: &Trial| t.spec.divergence.is_on();
    let off = trials.iter().find(|t| {
        t.spec.method == method && !handled(t) && t.obstacle.is_some_and(|o| o.change_s.is_some())
    })?;
    let on = trials
        .iter()
        .find(|t| t.spec.method == method && handled(t) && t.spec.seed == off.spec.seed)?;
    let o = off.obstacle?;
    let (t_c, c) = (o.change_s?, o.centre?);
    let trace = |hand: &[(f64, [f64; 3])]| {
        hand.iter()
            .map(|(t, p)| {
                let d: f64 = p.iter().zip(&c).map(|(a, b)| (a - b) * (a - b)).sum();
                (t - t_c, d.sqrt())
            })
            .filter(|(t, _)| (from_s..=to_s).contains(t))
            .collect()
    };
    Some([
        trace(&off.counterfactual_hand),
        trace(&off.hand),
        trace(&on.hand),
    ])
}

/// One method (and handling) over its `obstacle` trials.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Row {
    /// The method, `+div` appended with divergence handling.
    pub method: String,
    /// Trials.
    pub trials: usize,
    /// Trials in which the obstacle appeared.
    pub changed: usize,
    /// Mean reaction time over the trials that reacted, s, with its 95 % interval.
    pub reaction_s: Option<Estimate>,
    /// Trials that reacted.
    pub reacted: usize,
    /// Trials in which the hand hit the obstacle.
    pub collisions: usize,
    /// Mean score with its 95 % interval.
    pub score: Option<Estimate>,
    /// Trials that reached the goal.
    pub completed: usize,
    /// Diverged chunks executed, summed.
    pub chunks_diverged: u64,
    /// Median measured delay over the trials' medians, s.
    pub delay_s: Option<f64>,
    /// Limit violations on the commands and the CAN targets, summed.
    pub violations: u64,
    /// With handling on: the mean of its reaction time minus the one with handling off,
    /// over the seeds both ran and reacted in, s, with its 95 % interval (paired).
    pub reaction_change_s: Option<Estimate>,
}

/// The reaction time of every seed `method` reacted in with `handled` as given.
fn reactions_by_seed(trials: &[Trial], method: Method, handled: bool) -> Vec<(u64, f64)> {
    trials
        .iter()
        .filter(|t| t.spec.method == method && t.spec.divergence.is_on() == handled)
        .filter_map(|t| Some((t.spec.seed, t.obstacle?.reaction_s?)))
        .collect()
}

/// [`Row::reaction_change_s`] of `method` among `trials`.
fn reaction_change(trials: &[Trial], method: Method) -> Option<Estimate> {
    let off = reactions_by_seed(trials, method, false);
    let (on, off): (Vec<f64>, Vec<f64>) = reactions_by_seed(trials, method, true)
        .into_iter()
        .filter_map(|(seed, r)| Some((r, off.iter().find(|(s, _)| *s == seed)?.1)))
        .unzip();
    paired_difference(
        &on,
        &off,
        seed_of(&format!("{}/reaction change", method.as_str())),
    )
}

/// The method label of a trial: the method, `+div` appended when divergence handling is on
/// (`+div:M` with a margin of `M` m other than the default).
#[must_use]
pub fn label(t: &Trial) -> String {
    method_label(t.spec.method, t.spec.divergence)
}

fn method_label(method: Method, divergence: Divergence) -> String {
    let m = method.as_str();
    match divergence {
        Divergence::Off => m.to_string(),
        Divergence::ON => format!("{m}+div"),
        Divergence::On { margin_m } => format!("{m}+div:{margin_m}"),
    }
}

/// One row per method label among `trials`, in order of first appearance; `frame_s` is the
/// frame period.
#[must_use]
pub fn rows(trials: &[Trial], frame_s: f64) -> Vec<Row> {
    let mut labels: Vec<String> = Vec::new();
    for t in trials {
        let l = label(t);
        if !labels.contains(&l) {
            labels.push(l);
        }
    }
    labels
        .into_iter()
        .map(|method| {
            let ts: Vec<&Trial> = trials.iter().filter(|t| label(t) == method).collect();
            let handled = ts.first().filter(|t| t.spec.divergence.is_on());
            let outcomes: Vec<Outcome> = ts.iter().filter_map(|t| t.obstacle).collect();
            let reactions: Vec<f64> = outcomes.iter().filter_map(|o| o.reaction_s).collect();
            let scores: Vec<f64> = ts.iter().map(|t| t.score.score).collect();
            let mut delays: Vec<f64> = ts
                .iter()
                .filter_map(|t| t.report.counters.delay_median)
                .map(|d| f64::from(d) * frame_s)
                .collect();
            delays.sort_by(f64::total_cmp);
            Row {
                trials: ts.len(),
                changed: outcomes.iter().filter(|o| o.change_s.is_some()).count(),
                reaction_s: bootstrap_mean(&reactions, seed_of(&format!("{method}/reaction"))),
                reacted: reactions.len(),
                collisions: outcomes.iter().filter(|o| o.collided).count(),
                score: bootstrap_mean(&scores, seed_of(&format!("{method}/score"))),
                completed: ts.iter().filter(|t| t.score.completed).count(),
                chunks_diverged: ts.iter().map(|t| u64::from(t.report.chunks_diverged)).sum(),
                delay_s: delays.get(delays.len() / 2).copied(),
                violations: ts
                    .iter()
                    .map(|t| t.report.limits.violations + t.report.can_violations)
                    .sum(),
                reaction_change_s: handled.and_then(|t| reaction_change(trials, t.spec.method)),
                method,
            }
        })
        .collect()
}

/// The table of [`rows`].
#[must_use]
pub fn table(rows: &[Row]) -> String {
    const COLUMNS: &[Col] = &[
        Col::Left("method", 16),
        Col::Right("reaction_s [95% CI]", 22),
        Col::Right("vs off, paired [95% CI]", 24),
        Col::Right("reacted", 7),
        Col::Right("collided", 9),
        Col::Right("score [95% CI]", 19),
        Col::Right("done", 5),
        Col::Right("diverged", 8),
        Col::Right("delay_s", 7),
        Col::Right("viol", 4),
    ];
    let mut t = Table::new(COLUMNS);
    for r in rows {
        t.row(&[
            &r.method,
            &interval(r.reaction_s.as_ref(), 3),
            &interval(r.reaction_change_s.as_ref(), 3),
            &format!("{}/{}", r.reacted, r.changed),
            &format!("{}/{}", r.collisions, r.trials),
            &interval(r.score.as_ref(), 3),
            &format!("{}/{}", r.completed, r.trials),
            &r.chunks_diverged,
            &r.delay_s.map_or("-".into(), |d| format!("{d:.2}")),
            &r.violations,
        ]);
    }
    t.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_label_names_the_handling_and_a_margin_other_than_the_default() {
        let label = |d: &str| method_label(Method::Simple, Divergence::from_name(d).unwrap());
        assert_eq!(label("off"), "simple");
        assert_eq!(label("on"), "simple+div");
        assert_eq!(label("on:0.05"), "simple+div:0.05");
    }
}
