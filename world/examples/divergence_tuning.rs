//! The divergence check on the tuning seeds (docs/design.md, "Divergence"): every plan that
//! `simple`, `infer` and `train` checked against an observed obstacle in `obstacle`, with
//! handling off, split by whether it was committed before the hand reacted (and so is
//! obsolete) or after, and the share of each a margin flags. The normal tasks show no
//! obstacle, so they have nothing to check (`TaskWorld::obstacles_seen`).
//!
//! `cargo run --release -p seam-world --example divergence_tuning -- [SEED] [TRIALS]`

use seam_controller::config::RobotConfig;
use seam_controller::Method;
use seam_policy::{Divergence, TaskKind};
use seam_world::eval::{body_from_config, run_all, specs, PrefixSource};

fn quantile(xs: &[f64], q: f64) -> f64 {
    xs.get(((xs.len().max(1) - 1) as f64 * q).round() as usize)
        .copied()
        .unwrap_or(f64::NAN)
}

fn main() -> Result<(), String> {
    let args: Vec<String> = std::env::args().collect();
    let seed: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(101);
    let trials: u32 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(4);
    let config = RobotConfig::bimanual();
    let body = body_from_config(&config)?;
    let methods = [Method::Simple, Method::Infer, Method::Train];
    let tasks = [TaskKind::Obstacle];
    let mut all = specs(
        &tasks,
        &methods,
        trials,
        seed,
        None,
        8,
        PrefixSource::Controller,
    );
    for s in &mut all {
        s.divergence = Divergence::Off;
    }
    let done = run_all(
        &config,
        &body,
        &all,
        seam_world::eval::default_jobs(),
        &|| {},
    )?;
    println!("seed {seed}, {trials} trial(s) per task and method, handling off");
    for task in &tasks {
        let ts: Vec<_> = done.iter().filter(|t| t.spec.task == *task).collect();
        let mut obsolete = Vec::new();
        let mut fresh = Vec::new();
        for t in &ts {
            // Until the hand leaves the path of the unchanged world, the controller still
            // runs chunks observed before the change: the plans it commits are obsolete.
            let o = t.obstacle;
            let until = o.and_then(|o| Some(o.change_s? + o.reaction_s?));
            for &(t_obs, c) in &t.clearances {
                if until.is_none_or(|u| t_obs < u) {
                    obsolete.push(c);
                } else {
                    fresh.push(c);
                }
            }
        }
        println!(
            "{:<10} {} trials, {} plans checked against an obstacle",
            task.as_str(),
            ts.len(),
            obsolete.len() + fresh.len()
        );
        for (kind, xs) in [
            ("before the reaction", &mut obsolete),
            ("after it", &mut fresh),
        ] {
            if xs.is_empty() {
                continue;
            }
            xs.sort_by(f64::total_cmp);
            let below = |m: f64| xs.iter().filter(|c| **c < m).count();
            println!(
                "  {kind:<23} {:>4} plans, clearance cm min {:.1} p10 {:.1} p50 {:.1} max {:.1}; below 0/1/2/3/4 cm: {}/{}/{}/{}/{}",
                xs.len(),
                100.0 * quantile(xs, 0.0),
                100.0 * quantile(xs, 0.1),
                100.0 * quantile(xs, 0.5),
                100.0 * quantile(xs, 1.0),
                below(0.0),
                below(0.01),
                below(0.02),
                below(0.03),
                below(0.04),
            );
        }
    }
    Ok(())
}
