//! Timing of `Limiter::step` for a 7-DoF group at 250 Hz, beside a bare rsruckig `update`
//! of the same 7 DoF in the same run. Run with `cargo bench -p seam-limiter`.
#![allow(clippy::unwrap_used, clippy::indexing_slicing)]

use rsruckig::prelude::*;
use seam_limiter::{JointLimits, Limiter, Mode};
use std::hint::black_box;
use std::time::Instant;

const DT: f64 = 0.004;
const TICKS: usize = 200_000;

fn limits() -> Vec<JointLimits> {
    (0..7)
        .map(|i| JointLimits {
            min: -3.0,
            max: 3.0,
            vmax: 2.0 + 0.1 * i as f64,
            amax: 10.0,
            jmax: 100.0,
        })
        .collect()
}

struct Figures {
    ns: Vec<u64>,
}

impl Figures {
    fn new() -> Self {
        Self {
            ns: Vec::with_capacity(TICKS),
        }
    }
    fn print(&mut self, name: &str) {
        if self.ns.is_empty() {
            println!("{name:<44} (no samples)");
            return;
        }
        self.ns.sort_unstable();
        let n = self.ns.len();
        let mean = self.ns.iter().sum::<u64>() as f64 / n as f64;
        let p99 = self.ns[(n * 99 / 100).min(n - 1)];
        let max = self.ns[n - 1];
        println!(
            "{name:<44} n {n:>7}  mean {:>8.2} µs  p99 {:>8.2} µs  max {:>8.2} µs",
            mean / 1e3,
            p99 as f64 / 1e3,
            max as f64 / 1e3
        );
    }
}

fn reference(k: usize, i: usize, step_every: Option<usize>) -> f64 {
    let t = k as f64 * DT;
    let base = 0.4 * (1.5 * t + i as f64).sin();
    match step_every {
        Some(n) => base + if (k / n) % 2 == 1 { 0.5 } else { 0.0 },
        None => base,
    }
}

fn bench_limiter(
    step_every: Option<usize>,
    pass: &mut Figures,
    rejoin: &mut Figures,
    plan: &mut Figures,
) {
    let mut lim = Limiter::<8>::new(&limits(), DT).unwrap();
    let v0: Vec<f64> = (0..7).map(|i| 0.6 * (i as f64).cos()).collect();
    let p0: Vec<f64> = (0..7).map(|i| 0.4 * (i as f64).sin()).collect();
    let a0: Vec<f64> = (0..7).map(|i| -0.9 * (i as f64).sin()).collect();
    lim.reset_state(&p0, &v0, &a0);
    let mut r = [0.0; 7];
    let mut planned = 0;
    for k in 1..=TICKS {
        for (i, x) in r.iter_mut().enumerate() {
            *x = reference(k, i, step_every);
        }
        let t0 = Instant::now();
        let o = lim.step(black_box(&r));
        black_box(o);
        let ns = t0.elapsed().as_nanos() as u64;
        let s = lim.stats();
        let plans = s.offsets_planned + s.replans;
        if plans != planned {
            planned = plans;
            plan.ns.push(ns);
        } else if lim.mode() == Mode::Rejoin {
            rejoin.ns.push(ns);
        } else {
            pass.ns.push(ns);
        }
    }
    assert_eq!(lim.stats().ruckig_errors, 0);
    println!("  stats: {:?}", lim.stats());
}

fn bench_ruckig(retarget: bool, f: &mut Figures) {
    let mut otg = Ruckig::<7, ThrowErrorHandler>::new(None, DT);
    let mut input = InputParameter::<7>::new(None);
    let mut output = OutputParameter::<7>::new(None);
    for (i, l) in limits().iter().enumerate() {
        input.max_velocity[i] = l.vmax;
        input.max_acceleration[i] = l.amax;
        input.max_jerk[i] = l.jmax;
        input.target_position[i] = 0.5;
    }
    for k in 1..=TICKS {
        if retarget {
            // Re-target every tick toward the moving reference (the naive limiter).
            for i in 0..7 {
                input.target_position[i] = reference(k + 5, i, None);
            }
        } else if k % 500 == 0 {
            for i in 0..7 {
                input.target_position[i] = -input.target_position[i];
            }
        }
        let t0 = Instant::now();
        let res = otg.update(black_box(&input), &mut output);
        let ns = t0.elapsed().as_nanos() as u64;
        black_box(&res);
        f.ns.push(ns);
        output.pass_to_input(&mut input);
    }
}

fn main() {
    println!("seam-limiter: 7 DoF, dt = {DT} s, {TICKS} ticks per run");
    let mut pass = Figures::new();
    let mut rejoin = Figures::new();
    let mut plan = Figures::new();
    bench_limiter(None, &mut pass, &mut rejoin, &mut plan);
    pass.print("Limiter::step, pass-through (sine)");
    let mut pass2 = Figures::new();
    let mut rejoin2 = Figures::new();
    let mut plan2 = Figures::new();
    bench_limiter(Some(250), &mut pass2, &mut rejoin2, &mut plan2);
    pass2.print("Limiter::step, pass-through ticks (steps)");
    rejoin2.print("Limiter::step, rejoin ticks (following plan)");
    plan2.print("Limiter::step, rejoin start / replan ticks");
    let mut all = Figures::new();
    all.ns
        .extend(pass2.ns.iter().chain(&rejoin2.ns).chain(&plan2.ns));
    all.print("Limiter::step, all ticks (0.5 rad steps 1/s)");
    let mut steady = Figures::new();
    bench_ruckig(false, &mut steady);
    steady.print("rsruckig update, 7 DoF, new target every 2 s");
    let mut retarget = Figures::new();
    bench_ruckig(true, &mut retarget);
    retarget.print("rsruckig update, 7 DoF, re-target every tick");
}
