//! Time to answer one 24 × 20 chunk request with the reference policy, N = 10 Euler steps,
//! for each denoising-time method, and how close each lands to the committed plan.
//!
//! Run with `cargo bench -p seam-policy --bench methods`.
#![allow(clippy::indexing_slicing)]

use std::time::Instant;

use seam_policy::{ChunkRequest, DenoiseMethod, ModelConfig, ReferencePolicy};

const REPS: usize = 200;

fn main() {
    let policy = match ReferencePolicy::new(ModelConfig::default_robot(), 10) {
        Ok(p) => p,
        Err(e) => {
            eprintln!("policy: {e}");
            return;
        }
    };
    let dof = policy.config().dof();
    let (h, s, d_est) = (24, 4, 8);
    let state: Vec<f64> = (0..dof)
        .map(|d| 0.3 + 0.1 * (d as f64 * 0.9).sin())
        .collect();
    let first = ChunkRequest {
        request_id: 0,
        t_obs_us: 0,
        state,
        d_est,
        s,
        h,
        prefix: Vec::new(),
        weights: Vec::new(),
        method: DenoiseMethod::None,
    };
    let prev = match policy.respond(&first, 1) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("first chunk: {e}");
            return;
        }
    };
    let prefix = prev.frames[s * dof..h * dof].to_vec();
    let next_state = prev.frame(s).map(<[f64]>::to_vec).unwrap_or_default();
    println!(
        "reference policy: H = {h}, DoF = {dof}, N = {} steps, {REPS} chunks each",
        policy.steps()
    );
    println!(
        "{:<8} {:>10} {:>10} {:>10}   {:>12} {:>12}",
        "method", "median µs", "mean µs", "max µs", "MAE delay", "MAE rest"
    );
    for method in DenoiseMethod::ALL {
        let req = ChunkRequest {
            request_id: 1,
            t_obs_us: (s as u64) * 100_000,
            state: next_state.clone(),
            prefix: prefix.clone(),
            weights: seam_policy::weights::weights(method.default_schedule(), h, s, d_est),
            method,
            ..first.clone()
        };
        let mut times = Vec::with_capacity(REPS);
        let (mut mae_delay, mut mae_rest) = (0.0, 0.0);
        for seed in 0..REPS as u64 {
            let t0 = Instant::now();
            let chunk = match policy.respond(&req, seed) {
                Ok(c) => c,
                Err(e) => {
                    eprintln!("{method:?}: {e}");
                    return;
                }
            };
            times.push(t0.elapsed().as_secs_f64() * 1e6);
            let err = |lo: usize, hi: usize| {
                chunk.frames[lo * dof..hi * dof]
                    .iter()
                    .zip(&prefix[lo * dof..hi * dof])
                    .map(|(a, b)| (a - b).abs())
                    .sum::<f64>()
                    / ((hi - lo) * dof) as f64
            };
            mae_delay += err(0, d_est);
            mae_rest += err(d_est, h - s);
        }
        times.sort_by(f64::total_cmp);
        let mean = times.iter().sum::<f64>() / REPS as f64;
        println!(
            "{:<8} {:>10.0} {:>10.0} {:>10.0}   {:>12.5} {:>12.5}",
            format!("{method:?}")
                .split_whitespace()
                .next()
                .unwrap_or("?"),
            times[REPS / 2],
            mean,
            times[REPS - 1],
            mae_delay / REPS as f64,
            mae_rest / REPS as f64
        );
    }
}
