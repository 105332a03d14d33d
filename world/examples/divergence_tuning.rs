//! The divergence statistic on the tuning seeds (docs/design.md, "Divergence"): every plan
//! scored by `simple`, `infer` and `train` with handling off, on the three normal tasks and
//! on `obstacle`, split by whether its observation showed a change the plan predates.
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
    let tasks: Vec<TaskKind> = TaskKind::ALL
        .into_iter()
        .chain([TaskKind::Obstacle])
        .collect();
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
    let frame_s = config.frame_period_us() as f64 * 1e-6;
    let d_est = config.d_est as f64;
    println!("seed {seed}, {trials} trial(s) per task and method, handling off");
    println!(
        "{:<10} {:<7} {:>6} {:>8} {:>8} {:>8} {:>8}",
        "task", "plans", "kind", "p50", "p99", "max", "min"
    );
    if std::env::var_os("SHOW_TOP").is_some() {
        let mut top: Vec<(f64, String)> = Vec::new();
        for t in &done {
            for &(t_obs, stat) in &t.statistics {
                top.push((
                    stat,
                    format!(
                        "{} {} {} t={t_obs:.2} d={:?} plans={}",
                        t.spec.task.as_str(),
                        t.spec.method.as_str(),
                        t.spec.seed % 1000,
                        t.obstacle.and_then(|o| o.change_s),
                        t.plans_scored
                    ),
                ));
            }
        }
        top.sort_by(|a, b| b.0.total_cmp(&a.0));
        for (s, l) in top.iter().take(25) {
            println!("{s:8.2} {l}");
        }
    }
    for task in &tasks {
        let mut before = Vec::new();
        let mut after = Vec::new();
        for t in done.iter().filter(|t| t.spec.task == *task) {
            let change = t.obstacle.and_then(|o| o.change_s);
            for &(t_obs, stat) in &t.statistics {
                // A plan committed before the change, scored under an observation after it:
                // the plan was made at most d_est + s frames before its observation.
                match change {
                    Some(c) if t_obs >= c && t_obs < c + (d_est + 4.0) * frame_s => {
                        after.push(stat)
                    }
                    Some(c) if t_obs >= c => {}
                    _ => before.push(stat),
                }
            }
        }
        for (kind, xs) in [("normal", &mut before), ("change", &mut after)] {
            if xs.is_empty() {
                continue;
            }
            xs.sort_by(f64::total_cmp);
            println!(
                "{:<10} {:<7} {:>6} {:>8.2} {:>8.2} {:>8.2} {:>8.2}",
                task.as_str(),
                xs.len(),
                kind,
                quantile(xs, 0.5),
                quantile(xs, 0.99),
                quantile(xs, 1.0),
                quantile(xs, 0.0)
            );
        }
    }
    Ok(())
}
