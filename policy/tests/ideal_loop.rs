//! The policy in a closed loop with an ideal executor: every request observes the state the
//! previous chunk reached s frames on, and commits to the rest of that chunk. Whatever the
//! method, the chunks must stay what the model predicts: inside the joints' ranges and as
//! smooth as plain sampling. RTC guidance with β = 5 and 8 Euler steps used to overshoot the
//! committed plan at every step in the model's high-variance directions; fed back through the
//! plan, the chunks ran away (10⁶ rad within 60 chunks).
#![allow(clippy::unwrap_used, clippy::indexing_slicing)]

use seam_policy::chunk::{ChunkRequest, DenoiseMethod};
use seam_policy::model::{ModelConfig, ReferencePolicy};

/// Every figure is a fraction of the DoF's range.
struct Run {
    /// Largest |frame j − frame j−1| over every chunk and DoF.
    max_step: f64,
    /// Largest distance of a frame outside its DoF's range.
    max_outside: f64,
    /// Largest |frame − committed plan| over the delay region, weighted frames only.
    max_delay_error: f64,
}

fn run(method: DenoiseMethod, steps: usize, seed: u64, chunks: u64) -> Run {
    let config = ModelConfig::default_robot();
    let ranges = config.ranges();
    let p = ReferencePolicy::new(config, steps).unwrap();
    let dof = p.config().dof();
    let (h, s, d) = (24usize, 4usize, 8usize);
    let mut state: Vec<f64> = ranges.iter().map(|(lo, hi)| 0.5 * (lo + hi)).collect();
    let mut prefix: Vec<f64> = Vec::new();
    let mut r = Run {
        max_step: 0.0,
        max_outside: 0.0,
        max_delay_error: 0.0,
    };
    for n in 0..chunks {
        let first = prefix.is_empty();
        let req = ChunkRequest {
            request_id: n as u32 + 1,
            t_obs_us: n * 400_000,
            state: state.clone(),
            d_est: d,
            s,
            h,
            prefix: prefix.clone(),
            weights: if first {
                Vec::new()
            } else {
                seam_policy::weights::weights(method.default_schedule(), h, s, d)
            },
            method: if first { DenoiseMethod::None } else { method },
        };
        let c = p.respond(&req, seed * 1000 + n).unwrap();
        for j in 0..h {
            for (k, &(lo, hi)) in ranges.iter().enumerate() {
                // Every measure is a fraction of the DoF's range (rad or percent).
                let span = hi - lo;
                let x = c.get(j, k).unwrap();
                r.max_outside = r.max_outside.max((lo - x) / span).max((x - hi) / span);
                if j > 0 {
                    let step = (x - c.get(j - 1, k).unwrap()).abs() / span;
                    r.max_step = r.max_step.max(step);
                }
                if !first && j < d {
                    let e = (x - prefix[j * dof + k]).abs() / span;
                    r.max_delay_error = r.max_delay_error.max(e);
                }
            }
        }
        state = c.frame(s).unwrap().to_vec();
        prefix = c.frames[s * dof..].to_vec();
    }
    r
}

#[test]
fn chunks_stay_in_range_and_smooth_in_a_closed_loop() {
    let plain: Vec<Run> = (1..=5)
        .map(|seed| run(DenoiseMethod::None, 8, seed, 60))
        .collect();
    let plain_step = plain.iter().map(|r| r.max_step).fold(0.0, f64::max);
    for method in DenoiseMethod::ALL.into_iter().skip(1) {
        for seed in 1..=5 {
            let r = run(method, 8, seed, 60);
            println!(
                "{method:?} seed {seed}: max frame step {:.3} (plain sampling {plain_step:.3}), \
                 max outside the range {:.3}, max delay-region error {:.4}",
                r.max_step, r.max_outside, r.max_delay_error
            );
            assert!(
                r.max_step <= 1.25 * plain_step,
                "{method:?} seed {seed}: frame step {} against {plain_step}",
                r.max_step
            );
            assert!(
                r.max_outside <= 0.01,
                "{method:?} seed {seed}: {} outside the range",
                r.max_outside
            );
            assert!(
                r.max_delay_error <= 0.02,
                "{method:?} seed {seed}: delay-region error {}",
                r.max_delay_error
            );
        }
    }
}
