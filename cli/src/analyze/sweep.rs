//! The delay threshold and the execution horizon, swept offline: `seam analyze
//! --sweep-delay` and `--sweep-s`.
//!
//! A chunk that arrives `d` frames after its observation is switched in at its frame `d`
//! (frame `j` is the target for `t_obs + j·Δ`), where it meets frame `s + d` of the chunk
//! before: the seam the robot sees is the inter-chunk difference at overlap step `d + 1`.
//! The methods make that difference small over the delay region they were told about
//! (`d_est` frames); the paper's central offline claim is that it jumps once the true delay
//! exceeds `d_est`.
//!
//! - `--sweep-delay`: the seam at the switch against `d − d_est` for every true delay the
//!   overlap allows, with `d_est` fixed (one analysis, read at every step) and with an
//!   adaptive `d_est = d` (one analysis per `d`).
//! - `--sweep-s`: with `d = d_est`, the seam at the switch and Δ_delay, Δ_rem for every `s`
//!   that leaves the delay region inside the overlap.
//!
//! Both report the arm component (the largest); the CSV files hold every component.

use super::{run_reference, ReferenceSpec};
use crate::figure::{Figure, Panel, Series};
use seam_policy::analysis::Analysis;
use std::fmt::Write as _;

/// The seam at the switch of a chunk arriving `d` frames late: the mean absolute
/// inter-chunk difference at overlap step `d + 1`, per (method, component).
fn at_switch(a: &Analysis, method: &str, component: &str, d: usize) -> Option<f64> {
    a.get(method, component)?.mae.get(d).copied()
}

/// One row of a sweep.
#[derive(Clone, Debug, PartialEq)]
pub struct DelayPoint {
    /// Method.
    pub method: String,
    /// Component.
    pub component: String,
    /// True delay, frames.
    pub d: usize,
    /// `d − d_est` of the fixed estimate.
    pub offset: i64,
    /// Seam at the switch with `d_est` fixed.
    pub fixed: f64,
    /// Seam at the switch with `d_est = d`.
    pub adaptive: f64,
}

/// The delay sweep around `spec.d_est`; `fixed` is the analysis of `spec` itself.
///
/// # Errors
/// A message for the user (an analysis that cannot run).
pub fn delay_sweep(spec: &ReferenceSpec, fixed: &Analysis) -> Result<Vec<DelayPoint>, String> {
    let overlap = fixed.overlap();
    let mut out = Vec::new();
    for d in 1..overlap {
        let adaptive = run_reference(&ReferenceSpec { d_est: d, ..*spec })?;
        for m in &fixed.methods {
            for c in &fixed.components {
                let (Some(f), Some(a)) = (
                    at_switch(fixed, &m.method, c, d),
                    at_switch(&adaptive, &m.method, c, d),
                ) else {
                    continue;
                };
                out.push(DelayPoint {
                    method: m.method.clone(),
                    component: c.clone(),
                    d,
                    offset: d as i64 - spec.d_est as i64,
                    fixed: f,
                    adaptive: a,
                });
            }
        }
    }
    Ok(out)
}

/// One row of the horizon sweep.
#[derive(Clone, Debug, PartialEq)]
pub struct HorizonPoint {
    /// Method.
    pub method: String,
    /// Component.
    pub component: String,
    /// Execution horizon, frames.
    pub s: usize,
    /// Seam at the switch (`d = d_est`).
    pub at_switch: f64,
    /// Δ_delay.
    pub delay: f64,
    /// Δ_rem.
    pub rem: f64,
}

/// The horizon sweep: every `s` from 1 that keeps `d_est` frames and one more inside the
/// overlap.
///
/// # Errors
/// A message for the user.
pub fn horizon_sweep(spec: &ReferenceSpec, h: usize) -> Result<Vec<HorizonPoint>, String> {
    let mut out = Vec::new();
    for s in 1..h.saturating_sub(spec.d_est) {
        let a = run_reference(&ReferenceSpec { s, ..*spec })?;
        for m in &a.methods {
            for c in &m.components {
                let Some(x) = at_switch(&a, &m.method, &c.component, spec.d_est) else {
                    continue;
                };
                out.push(HorizonPoint {
                    method: m.method.clone(),
                    component: c.component.clone(),
                    s,
                    at_switch: x,
                    delay: c.delay_mae,
                    rem: c.rem_mae,
                });
            }
        }
    }
    Ok(out)
}

/// The delay sweep as CSV.
#[must_use]
pub fn delay_csv(points: &[DelayPoint]) -> String {
    let mut s = String::from("method,component,d,d_minus_d_est,fixed,adaptive\n");
    for p in points {
        let _ = writeln!(
            s,
            "{},{},{},{},{},{}",
            p.method, p.component, p.d, p.offset, p.fixed, p.adaptive
        );
    }
    s
}

/// The horizon sweep as CSV.
#[must_use]
pub fn horizon_csv(points: &[HorizonPoint]) -> String {
    let mut s = String::from("method,component,s,at_switch,delay_mae,rem_mae\n");
    for p in points {
        let _ = writeln!(
            s,
            "{},{},{},{},{},{}",
            p.method, p.component, p.s, p.at_switch, p.delay, p.rem
        );
    }
    s
}

/// The distinct `names`, in the order they first appear.
pub(crate) fn methods<'a>(names: impl Iterator<Item = &'a str>) -> Vec<&'a str> {
    let mut v: Vec<&str> = Vec::new();
    for n in names {
        if !v.contains(&n) {
            v.push(n);
        }
    }
    v
}

/// The arm's seam at the switch against `d − d_est`, fixed (solid) and adaptive (dashed).
#[must_use]
pub fn delay_figure(points: &[DelayPoint], d_est: usize) -> Figure {
    let arm: Vec<&DelayPoint> = points.iter().filter(|p| p.component == "arm").collect();
    let mut panel = Panel::lines(&format!(
        "arm: seam at the switch, d_est = {d_est} (dashed: d_est = d)"
    ))
    .x_label("d − d_est, frames")
    .y_label("mean |Δ|, rad")
    .span(
        0.0,
        arm.iter().map(|p| p.offset as f64).fold(0.0, f64::max),
        "d > d_est",
    );
    for m in methods(arm.iter().map(|p| p.method.as_str())) {
        let of = |f: fn(&DelayPoint) -> f64| -> Vec<(f64, f64)> {
            arm.iter()
                .filter(|p| p.method == m)
                .map(|p| (p.offset as f64, f(p)))
                .collect()
        };
        panel = panel
            .series(Series::new(m, &of(|p| p.fixed)).markers())
            .series(Series::new(m, &of(|p| p.adaptive)).dashed());
    }
    Figure::new("seam analyze --sweep-delay").panel(panel)
}

/// The arm's seam at the switch and Δ_delay against s.
#[must_use]
pub fn horizon_figure(points: &[HorizonPoint], d_est: usize) -> Figure {
    let arm: Vec<&HorizonPoint> = points.iter().filter(|p| p.component == "arm").collect();
    let mut at = Panel::lines(&format!("arm: seam at the switch (d = d_est = {d_est})"))
        .x_label("execution horizon s, frames")
        .y_label("mean |Δ|, rad");
    let mut delay = Panel::lines("arm: Δ_delay")
        .x_label("execution horizon s, frames")
        .y_label("mean |Δ|, rad");
    for m in methods(arm.iter().map(|p| p.method.as_str())) {
        let of = |f: fn(&HorizonPoint) -> f64| -> Vec<(f64, f64)> {
            arm.iter()
                .filter(|p| p.method == m)
                .map(|p| (p.s as f64, f(p)))
                .collect()
        };
        at = at.series(Series::new(m, &of(|p| p.at_switch)).markers());
        delay = delay.series(Series::new(m, &of(|p| p.delay)).markers());
    }
    Figure::new("seam analyze --sweep-s")
        .columns(2)
        .shared_legend(true)
        .panel(at)
        .panel(delay)
}
