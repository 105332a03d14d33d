//! Divergence handling in the closed loop (docs/design.md, "Divergence"): in `obstacle` the
//! plans that run into the obstacle are dropped, the diverged chunks run, the runs with and
//! without handling agree until then, and every limit holds. (The normal tasks show no
//! obstacle: `policy/src/task/obstacle.rs` tests that.)
#![allow(clippy::unwrap_used)]

use seam_controller::config::RobotConfig;
use seam_controller::Method;
use seam_policy::{Divergence, TaskKind};
use seam_world::eval::{body_from_config, run_all, specs, PrefixSource, Trial};

const POLICY_SIDE: [Method; 3] = [Method::Simple, Method::Infer, Method::Train];

fn run(tasks: &[TaskKind], trials: u32, seed: u64, divergence: Divergence) -> Vec<Trial> {
    let config = RobotConfig::bimanual();
    let body = body_from_config(&config).unwrap();
    let mut all = specs(
        tasks,
        &POLICY_SIDE,
        trials,
        seed,
        None,
        6,
        PrefixSource::Controller,
    );
    for s in &mut all {
        s.divergence = divergence;
    }
    run_all(&config, &body, &all, 1, &|| {}).unwrap()
}

#[test]
fn plans_into_the_obstacle_are_dropped_and_nothing_else_changes() {
    let on = run(&[TaskKind::Obstacle], 2, 41, Divergence::ON);
    let off = run(&[TaskKind::Obstacle], 2, 41, Divergence::Off);
    let mut dropped = 0;
    let mut ran = 0;
    for (a, b) in on.iter().zip(&off) {
        let what = format!("{} seed {}", a.spec.method.as_str(), a.spec.seed);
        assert!(a.obstacle.and_then(|o| o.change_s).is_some(), "{what}");
        assert!(a.plans_scored > 0 && b.plans_scored > 0, "{what}");
        // Without handling no plan is dropped and no diverged chunk runs.
        assert_eq!(b.plans_diverged, 0, "{what}");
        assert_eq!(b.report.chunks_diverged, 0, "{what}");
        // The runs are the same up to the first plan dropped: same plans checked.
        let first = a
            .clearances
            .iter()
            .position(|(_, c)| Divergence::ON.diverged(Some(*c)))
            .unwrap_or(a.clearances.len());
        assert_eq!(a.clearances[..first], b.clearances[..first], "{what}");
        if first == a.clearances.len() {
            assert_eq!(a.clearances, b.clearances, "{what}");
            assert_eq!(a.score, b.score, "{what}");
        }
        dropped += a.plans_diverged;
        ran += a.report.chunks_diverged;
        for t in [a, b] {
            assert_eq!(t.report.limits.violations, 0, "{what}");
            assert_eq!(t.report.can_violations, 0, "{what}");
        }
    }
    // The table pairs each trial with handling with the same seed's without.
    let both: Vec<Trial> = on.iter().chain(&off).cloned().collect();
    for r in seam_world::eval::obstacle::rows(&both, 0.1) {
        let paired = r.reaction_change_s;
        assert_eq!(r.method.ends_with("+div"), paired.is_some(), "{}", r.method);
        assert!(
            paired.is_none_or(|e| e.n > 0 && e.n <= r.reacted),
            "{}",
            r.method
        );
    }
    // The scene does what it is for: some committed plans run into the obstacle, and the
    // chunks sampled without them run.
    assert!(
        dropped > 0 && ran > 0,
        "{dropped} dropped, {ran} diverged chunks ran"
    );
}
