//! Real-time hygiene: `step`, `step_stop` and `reset` allocate nothing after `new`.
//!
//! A counting global allocator counts allocations made by the current thread while
//! counting is switched on (a thread-local flag and count, so other threads of the test
//! harness do not disturb the count).
#![allow(clippy::expect_used, clippy::indexing_slicing)]

mod common;

use common::*;
use seam_limiter::{JointLimits, Limiter, Mode};

/// The counting allocator of the world's no-allocation tests.
#[path = "../../world/tests/common/counting.rs"]
mod counting;
use counting::{allocs, count, Counting};

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Counts the allocations made by `f` on this thread.
fn allocations_in(f: impl FnOnce()) -> u64 {
    let before = allocs();
    count(true);
    f();
    count(false);
    allocs() - before
}

#[test]
fn no_allocation_in_the_control_loop() {
    // The counter works.
    assert!(allocations_in(|| drop(std::hint::black_box(vec![1u8; 16]))) >= 1);

    let limits: Vec<JointLimits> = (0..7)
        .map(|i| JointLimits {
            vmax: 2.0 + 0.2 * i as f64,
            ..JOINT
        })
        .collect();
    let mut lim = Limiter::<8>::new(&limits, DT).unwrap();
    let mut r = [0.0f64; 7];
    let mut out_sum = 0.0;
    let mut modes = [0usize; 4];
    let n = allocations_in(|| {
        lim.reset(&[0.0; 7]);
        for k in 0..100_000usize {
            let t = k as f64 * DT;
            let phase = k % 2500; // a 10 s cycle
            let o = if (2000..2150).contains(&phase) {
                // Stop for 0.6 s (underrun, e-stop).
                lim.step_stop()
            } else if phase == 2200 {
                // A non-finite reference.
                r[3] = f64::NAN;
                lim.step(&r)
            } else {
                for (i, x) in r.iter_mut().enumerate() {
                    // Seam steps every 2 s of 0.01, 0.1 and 0.5 rad, alternating sign.
                    let step = [0.0, 0.01, 0.1, 0.5, -0.1][(k / 500) % 5];
                    *x = 0.4 * (1.5 * t + i as f64).sin() + step * ((i % 2) as f64 * 2.0 - 1.0);
                }
                lim.step(&r)
            };
            out_sum += o[0];
            let m = match lim.mode() {
                Mode::PassThrough => 0,
                Mode::Rejoin => 1,
                Mode::Stopping => 2,
                Mode::Holding => 3,
            };
            modes[m] += 1;
        }
        lim.reset(&[0.1; 7]);
    });
    let s = lim.stats();
    println!("allocations: {n}; modes (pass, rejoin, stopping, holding) {modes:?}; {s:?}");
    assert!(out_sum.is_finite());
    assert!(
        modes.iter().all(|&m| m > 100),
        "every mode exercised: {modes:?}"
    );
    assert!(s.offsets_planned >= 100);
    assert_eq!(s.ruckig_errors, 0);
    assert_eq!(n, 0, "allocations in step/step_stop/reset");
}
