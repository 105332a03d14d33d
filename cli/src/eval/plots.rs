//! The figures of `seam eval` and `seam demo`.

use super::trial::Trial;
use crate::figure::{Figure, Panel, Series};
use seam_world::eval::stats::Estimate;
use seam_world::eval::summary::Summary;

/// Fixed colours per method, the same in every figure.
pub const METHOD_COLORS: [(&str, &str); 6] = [
    ("sync", "#7f7f7f"),
    ("async", "#d62728"),
    ("async-blend", "#ff7f0e"),
    ("simple", "#1f77b4"),
    ("infer", "#9467bd"),
    ("train", "#2ca02c"),
];

fn with_colors(mut f: Figure) -> Figure {
    for (m, c) in METHOD_COLORS {
        f = f.color(m, c);
    }
    f
}

/// One figure of a summary: its value with the 95 % interval (NaN ends: none).
type Metric = fn(&Summary) -> Option<Estimate>;

/// Score, completion time, arm and hand RMS jerk (each with its 95 % bootstrap interval as a
/// whisker) and mean seam jump per task (groups) and method (bars).
#[must_use]
pub fn summary_figure(title: &str, summaries: &[Summary]) -> Figure {
    let mut tasks: Vec<&str> = Vec::new();
    let mut methods: Vec<&str> = Vec::new();
    for s in summaries {
        if !tasks.contains(&s.task.as_str()) {
            tasks.push(&s.task);
        }
        if !methods.contains(&s.method.as_str()) {
            methods.push(&s.method);
        }
    }
    let find = |t: &str, m: &str| summaries.iter().find(|s| s.task == t && s.method == m);
    let metrics: [(&str, &str, Metric); 5] = [
        ("completion score", "fraction of milestones", |s| {
            Some(s.score)
        }),
        ("completion time (completed trials)", "s", |s| {
            s.completion_s
        }),
        ("RMS jerk, arms", "rad/s³", |s| Some(s.jerk_arm)),
        ("RMS jerk, hands (translational)", "m/s³", |s| {
            Some(s.ee_jerk)
        }),
        ("seam jump, mean", "rad", |s| {
            Some(Estimate {
                mean: s.seam_jump_mean,
                lo: f64::NAN,
                hi: f64::NAN,
                n: s.trials,
            })
        }),
    ];
    let mut fig = with_colors(Figure::new(title))
        .columns(2)
        .shared_legend(true);
    for (name, unit, f) in metrics {
        let mut p = Panel::bars(name, &tasks).y_label(unit);
        for m in &methods {
            let est: Vec<Option<Estimate>> = tasks.iter().map(|t| find(t, m).and_then(f)).collect();
            p = estimate_bars(p, m, &est);
        }
        fig = fig.panel(p);
    }
    fig
}

/// The first chunk arrival at or after `after_s` in `trial`'s trace.
#[must_use]
pub fn switch_time(trial: &Trial, after_s: f64) -> Option<f64> {
    let tr = trial.trace.as_ref()?;
    tr.arrivals.iter().copied().find(|t| *t >= after_s)
}

fn window(trial: &Trial, t0: f64, before: f64, after: f64) -> [Vec<(f64, f64)>; 3] {
    let mut out: [Vec<(f64, f64)>; 3] = [Vec::new(), Vec::new(), Vec::new()];
    if let Some(tr) = &trial.trace {
        for (i, t) in tr.t.iter().enumerate() {
            let x = t - t0;
            if x < -before || x > after {
                continue;
            }
            let get = |v: &Vec<f64>| v.get(i).copied().unwrap_or(f64::NAN);
            out[0].push((x, get(&tr.reference)));
            out[1].push((x, get(&tr.command)));
            out[2].push((x, get(&tr.actual)));
        }
    }
    out
}

/// One panel per trial: the traced joint's reference, command and actual position around
/// the first chunk switch after `after_s` (x = time from the switch).
#[must_use]
pub fn switch_figure(title: &str, trials: &[&Trial], joint: &str, after_s: f64) -> Figure {
    let mut fig = Figure::new(title)
        .columns(3)
        .panel_size(360.0, 260.0)
        .shared_legend(true)
        .color("reference", "#7f7f7f")
        .color("command", "#1f77b4")
        .color("actual", "#d62728");
    for t in trials {
        let method = t.spec.method.as_str();
        let Some(t0) = switch_time(t, after_s) else {
            fig = fig.panel(Panel::lines(&format!("{method}: no switch")));
            continue;
        };
        let [r, c, a] = window(t, t0, 0.6, 1.2);
        fig = fig.panel(
            Panel::lines(&format!("{method} (switch at {t0:.2} s)"))
                .x_label("time from chunk arrival (s)")
                .y_label(&format!("{joint} (rad)"))
                .span(-0.004, 0.004, "")
                .series(Series::new("reference", &r).dashed())
                .series(Series::new("command", &c).width(2.0))
                .series(Series::new("actual", &a)),
        );
    }
    fig
}

/// The traced joint's commanded position over whole trials, one line per method.
#[must_use]
pub fn trajectory_figure(title: &str, trials: &[&Trial], joint: &str) -> Figure {
    let mut p = Panel::lines(&format!("{joint}: commanded position"))
        .x_label("task time (s)")
        .y_label("rad");
    let mut v = Panel::lines(&format!("{joint}: commanded velocity"))
        .x_label("task time (s)")
        .y_label("rad/s");
    for t in trials {
        let Some(tr) = &t.trace else { continue };
        // Every 5th tick (20 ms) keeps the file small; velocity over the same 20 ms.
        let pts: Vec<(f64, f64)> =
            tr.t.iter()
                .zip(&tr.command)
                .step_by(5)
                .map(|(t, x)| (*t, *x))
                .collect();
        let vel: Vec<(f64, f64)> = pts
            .iter()
            .zip(pts.iter().skip(1))
            .map(|((t0, x0), (t1, x1))| (*t1, (x1 - x0) / (t1 - t0)))
            .collect();
        let m = t.spec.method.as_str();
        p = p.line(m, &pts);
        v = v.line(m, &vel);
    }
    with_colors(Figure::new(title))
        .columns(1)
        .panel_size(900.0, 260.0)
        .shared_legend(true)
        .panel(p)
        .panel(v)
}

/// A sweep as text: per task and method, the score with its interval at every value of the
/// axis, in each of its d_est modes.
#[must_use]
pub fn sweep_table(axis: super::SweepAxis, cells: &[super::SweepCell]) -> String {
    use std::fmt::Write as _;
    let mut keys: Vec<(&str, &str)> = Vec::new();
    for c in cells {
        let k = (c.summary.task.as_str(), c.summary.method.as_str());
        if !keys.contains(&k) {
            keys.push(k);
        }
    }
    let mut s = String::new();
    for &adaptive in axis.modes() {
        let _ = writeln!(
            s,
            "score (mean [95% CI]) against the {}; d_est {}",
            axis.label(),
            if adaptive { "adaptive" } else { "fixed" }
        );
        let _ = write!(s, "{:<10} {:<12}", "task", "method");
        for o in axis.values() {
            let _ = write!(s, " {o:>19}");
        }
        s.push('\n');
        for (task, method) in &keys {
            let _ = write!(s, "{task:<10} {method:<12}");
            for &o in axis.values() {
                let e = cells.iter().find(|c| {
                    c.adaptive == adaptive
                        && c.value == o
                        && c.summary.task == *task
                        && c.summary.method == *method
                });
                let text = e.map_or("-".to_string(), |c| {
                    let e = c.summary.score;
                    format!("{:.2} [{:.2},{:.2}]", e.mean, e.lo, e.hi)
                });
                let _ = write!(s, " {text:>19}");
            }
            s.push('\n');
        }
        s.push('\n');
    }
    s
}

/// A summary's plotted value.
type Value = fn(&Summary) -> f64;

/// Score and hand jerk against the swept value, per task: solid d_est fixed, dashed
/// adaptive.
#[must_use]
pub fn sweep_figure(axis: super::SweepAxis, cells: &[super::SweepCell], d_est: usize) -> Figure {
    let mut tasks: Vec<&str> = Vec::new();
    let mut methods: Vec<&str> = Vec::new();
    for c in cells {
        if !tasks.contains(&c.summary.task.as_str()) {
            tasks.push(&c.summary.task);
        }
        if !methods.contains(&c.summary.method.as_str()) {
            methods.push(&c.summary.method);
        }
    }
    let mut fig = with_colors(Figure::new(&format!(
        "seam eval --sweep-{} (d_est {d_est}; dashed: adaptive)",
        axis.name()
    )))
    .columns(2)
    .shared_legend(true);
    let metrics: [(&str, &str, Value); 2] = [
        ("score", "fraction of milestones", |s| s.score.mean),
        ("RMS jerk, hands", "m/s³", |s| s.ee_jerk.mean),
    ];
    for task in &tasks {
        for (name, unit, f) in metrics {
            let mut p = Panel::lines(&format!("{task}: {name}"))
                .x_label(axis.label())
                .y_label(unit);
            for m in &methods {
                for &adaptive in axis.modes() {
                    let pts: Vec<(f64, f64)> = cells
                        .iter()
                        .filter(|c| {
                            c.adaptive == adaptive
                                && c.summary.task == *task
                                && c.summary.method == *m
                        })
                        .map(|c| (f64::from(c.value), f(&c.summary)))
                        .collect();
                    let se = Series::new(m, &pts).markers();
                    p = p.series(if adaptive { se.dashed() } else { se });
                }
            }
            fig = fig.panel(p);
        }
    }
    fig
}

/// Adds the bars of `name`, one per category, each with its 95 % interval (none: 0).
fn estimate_bars(p: Panel, name: &str, est: &[Option<Estimate>]) -> Panel {
    let est: Vec<Option<&Estimate>> = est
        .iter()
        .map(|e| e.as_ref().filter(|e| e.mean.is_finite()))
        .collect();
    let vals: Vec<f64> = est.iter().map(|e| e.map_or(0.0, |e| e.mean)).collect();
    let ranges: Vec<(f64, f64)> = est
        .iter()
        .map(|e| e.map_or((f64::NAN, f64::NAN), |e| (e.lo, e.hi)))
        .collect();
    p.bar_series_with_intervals(name, &vals, &ranges)
}

/// `obstacle`: reaction time, score (95 % intervals as whiskers) and the share of trials
/// that collided per method, without and with divergence handling; then a reaction of
/// `train` ([`super::obstacle::reaction`]).
#[must_use]
pub fn obstacle_figure(rows: &[super::obstacle::Row], trials: &[Trial]) -> Figure {
    let methods: Vec<&str> = METHOD_COLORS.iter().map(|(m, _)| *m).collect();
    let collided = |r: &super::obstacle::Row| {
        let mean = r.collisions as f64 / r.trials.max(1) as f64;
        let (lo, hi, n) = (f64::NAN, f64::NAN, r.trials);
        Some(Estimate { mean, lo, hi, n })
    };
    type RowMetric = fn(&super::obstacle::Row) -> Option<Estimate>;
    let metrics: [(&str, &str, RowMetric); 3] = [
        ("reaction time", "s", |r| r.reaction_s),
        ("score", "fraction of milestones", |r| r.score),
        ("collided", "share of trials", collided),
    ];
    let handling = [("handling off", ""), ("handling on", "+div")];
    let mut fig = Figure::new("seam eval --task obstacle: the world changes under the plan")
        .columns(2)
        .color("handling off", "#aec7e8")
        .color("handling on", "#1f77b4")
        .color("unchanged world", "#7f7f7f");
    for (name, unit, f) in metrics {
        let mut p = Panel::bars(name, &methods).y_label(unit);
        for (series, suffix) in handling {
            let find = |m: &&str| rows.iter().find(|r| r.method == format!("{m}{suffix}"));
            let est: Vec<Option<Estimate>> = methods.iter().map(|m| find(m).and_then(f)).collect();
            p = estimate_bars(p, series, &est);
        }
        fig = fig.panel(p);
    }
    let mut p = Panel::lines("train: the hand and the obstacle")
        .x_label("time since the obstacle appeared (s)")
        .y_label("hand to the obstacle's centre (m)")
        .hline(seam_policy::task::COLLISION_RADIUS_M, "contact", "#d62728");
    let train = seam_controller::Method::Train;
    if let Some([unchanged, off, on]) = super::obstacle::reaction(trials, train, -0.5, 4.0) {
        p = p
            .series(Series::new("unchanged world", &unchanged).dashed())
            .series(Series::new("handling off", &off))
            .series(Series::new("handling on", &on).width(2.0));
    }
    fig.panel(p)
}
