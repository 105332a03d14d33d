//! Closed-loop task evaluation (`seam eval`): determinism, limits on the CAN output for
//! every task and method, scores that can fail, and the outputs.
#![allow(clippy::unwrap_used)]

mod common;
use common::check_well_formed;
use seam_cli::eval::{
    body_from_config, plots, run_all, run_trial, specs, summarise, table, trial_seed, PrefixSource,
    TrialRecord, TrialSpec,
};
use seam_controller::config::RobotConfig;
use seam_controller::Method;
use seam_policy::{Body, TaskKind};

fn setup() -> (RobotConfig, Body) {
    let c = RobotConfig::bimanual();
    let b = body_from_config(&c).unwrap();
    (c, b)
}

fn json(records: &[TrialRecord]) -> String {
    serde_json::to_string(records).unwrap()
}

#[test]
fn the_default_robot_maps_onto_the_task_body() {
    let (_, b) = setup();
    assert_eq!(b, Body::default_robot());
}

#[test]
fn same_seed_gives_identical_results() {
    let (c, b) = setup();
    let run = |seed: u64| {
        let s = specs(
            &[TaskKind::Conveyor, TaskKind::Sequence],
            &[Method::Async, Method::Train],
            1,
            seed,
            Some(4.0),
            4,
            PrefixSource::Controller,
        );
        let t = run_all(&c, &b, &s, 2, &|| {}).unwrap();
        json(&t.iter().map(TrialRecord::of).collect::<Vec<_>>())
    };
    let a = run(7);
    // One worker instead of two: the order of completion does not matter.
    let s = specs(
        &[TaskKind::Conveyor, TaskKind::Sequence],
        &[Method::Async, Method::Train],
        1,
        7,
        Some(4.0),
        4,
        PrefixSource::Controller,
    );
    let one = run_all(&c, &b, &s, 1, &|| {}).unwrap();
    assert_eq!(
        a,
        json(&one.iter().map(TrialRecord::of).collect::<Vec<_>>())
    );
    assert_eq!(a, run(7));
    assert_ne!(a, run(8));
}

#[test]
fn every_method_in_every_task_stays_within_limits() {
    let (c, b) = setup();
    let s = specs(
        &TaskKind::ALL,
        &Method::ALL,
        1,
        3,
        Some(6.0),
        4,
        PrefixSource::Controller,
    );
    let trials = run_all(&c, &b, &s, 2, &|| {}).unwrap();
    assert_eq!(trials.len(), 18);
    for t in &trials {
        let r = &t.report;
        let what = format!("{} {}", t.spec.task, t.spec.method);
        assert_eq!(r.can_violations, 0, "{what}: CAN violations: {r:#?}");
        assert_eq!(r.limits.violations, 0, "{what}: command violations");
        assert!(r.can_quantisation_counts <= 0.5 + 1e-6, "{what}");
        assert_eq!(t.policy_errors, 0, "{what}: policy errors");
        // Only chunks in flight at the end's requested stop are refused.
        assert!(
            r.chunks_rejected <= 2,
            "{what}: {} rejected chunks",
            r.chunks_rejected
        );
        // Sync waits out every chunk's delay; the others switch every s frames.
        let least = if t.spec.method == Method::Sync { 1 } else { 5 };
        assert!(
            r.chunks_executed >= least,
            "{what}: {} chunks",
            r.chunks_executed
        );
        assert!(
            (0.0..=1.0).contains(&t.score.score),
            "{what}: {}",
            t.score.score
        );
    }
}

#[test]
fn a_hopeless_policy_scores_lower() {
    let (c, b) = setup();
    for (task, method) in [
        (TaskKind::Conveyor, Method::AsyncBlend),
        (TaskKind::Placement, Method::Async),
    ] {
        let mut good = TrialSpec::new(task, method, trial_seed(1, task, 0));
        good.seconds = 12.0;
        good.steps = 4;
        let mut bad = good.clone();
        bad.misdirected = true;
        let g = run_trial(&c, &b, &good).unwrap();
        let h = run_trial(&c, &b, &bad).unwrap();
        assert!(
            h.score.score < g.score.score,
            "{task}: hopeless {:?} vs real {:?}",
            h.score,
            g.score
        );
        assert!(g.score.score > 0.0, "{task}: {:?}", g.score);
        assert!(!h.score.completed);
        // The hopeless arm still moves within limits.
        assert_eq!(h.report.can_violations, 0);
    }
}

#[test]
fn table_json_and_figure() {
    let (c, b) = setup();
    let s = specs(
        &[TaskKind::Placement],
        &[Method::Sync, Method::Infer],
        2,
        5,
        Some(3.0),
        4,
        PrefixSource::Latest,
    );
    let mut s = s;
    s[0].trace_dof = Some(8);
    let trials = run_all(&c, &b, &s, 2, &|| {}).unwrap();
    let records: Vec<TrialRecord> = trials.iter().map(TrialRecord::of).collect();
    let sums = summarise(&records);
    assert_eq!(sums.len(), 2);
    assert!(sums.iter().all(|s| s.trials == 2));
    let t = table(&sums);
    assert!(
        t.lines().count() == 3 && t.contains("placement") && t.contains("infer"),
        "{t}"
    );
    let svg = plots::summary_figure("test", &sums).render();
    check_well_formed(&svg).unwrap();
    assert!(svg.contains("data-name=\"infer\""));
    let tr = trials[0].trace.as_ref().unwrap();
    assert_eq!(tr.t.len(), tr.command.len());
    assert!(tr.t.len() > 600, "{} samples", tr.t.len());
    assert!(trials[1].trace.is_none());
    let sw = plots::switch_figure("s", &[&trials[0]], "arm_right_2", 0.0).render();
    check_well_formed(&sw).unwrap();
    let tj = plots::trajectory_figure("t", &[&trials[0]], "arm_right_2").render();
    check_well_formed(&tj).unwrap();
    assert!(tj.contains("data-name=\"sync\""));
}

/// The sweeps' overrides reach the controller and the latency model: a longer execution
/// horizon halves the requests; a delay shifted by 4 frames lengthens the measured median by
/// about 4 frames; infer's inference cost lengthens its own delay only.
#[test]
fn sweep_overrides_take_effect() {
    let (c, b) = setup();
    let trial = |m: Method, f: &dyn Fn(&mut TrialSpec)| {
        let mut s = TrialSpec::new(TaskKind::Conveyor, m, 5);
        s.seconds = 8.0;
        f(&mut s);
        run_trial(&c, &b, &s).unwrap().report
    };
    let base = trial(Method::Async, &|_| {});
    let long = trial(Method::Async, &|s| s.horizon = Some(8));
    assert!(
        2 * long.requests <= base.requests + 2,
        "{} vs {}",
        long.requests,
        base.requests
    );
    let late = trial(Method::Async, &|s| s.latency.offset_frames = 4);
    let shift = late.counters.delay_median.unwrap() - base.counters.delay_median.unwrap();
    assert!((shift - 4.0).abs() < 0.5, "{shift}");
    let cheap = trial(Method::Infer, &|s| s.latency.infer_cost = 1.0);
    let dear = trial(Method::Infer, &|s| s.latency.infer_cost = 1.5);
    let grew = dear.counters.delay_median.unwrap() - cheap.counters.delay_median.unwrap();
    // 760 ms of inference × 0.5 = 3.8 frames.
    assert!((grew - 3.8).abs() < 0.6, "{grew}");
}
