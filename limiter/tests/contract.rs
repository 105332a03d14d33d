//! The limiter's contract (docs/limiter.md) at 250 Hz with limits v 2, a 10, j 100.
#![allow(clippy::unwrap_used, clippy::expect_used)]
#![allow(clippy::panic, clippy::indexing_slicing)]

mod common;

use common::*;
use seam_limiter::{JointLimits, Limiter, Lookahead, Mode, State, Usage};

fn sine(t: f64) -> (f64, f64, f64) {
    (
        0.5 * (2.0 * t).sin(),
        (2.0 * t).cos(),
        -2.0 * (2.0 * t).sin(),
    )
}

/// Runs one DoF on `reference(k)` (the reference for tick k, k ≥ 1) for `ticks` ticks,
/// started at the reference's continuous state at tick 0. Returns (output, reference)
/// sequences including the three history samples.
fn run_1dof(
    l: JointLimits,
    ticks: usize,
    reference: impl Fn(usize) -> f64,
) -> (Vec<f64>, Vec<f64>, Vec<Mode>, Limiter<8>) {
    let (out, refs, modes, _, lim) = run_1dof_from(l, ticks, sine(0.0), reference);
    (out, refs, modes, lim)
}

/// [`run_1dof`] started at the continuous state `(p0, v0, a0)`; also returns the duration of
/// the plan in force after each tick.
#[allow(clippy::type_complexity)]
fn run_1dof_from(
    l: JointLimits,
    ticks: usize,
    (p0, v0, a0): (f64, f64, f64),
    reference: impl Fn(usize) -> f64,
) -> (Vec<f64>, Vec<f64>, Vec<Mode>, Vec<Option<f64>>, Limiter<8>) {
    let mut lim = Limiter::<8>::new(&[l], DT).unwrap();
    lim.reset_state(&[p0], &[v0], &[a0]);
    let h = state_history(p0, v0, a0, DT);
    let mut out = h.to_vec();
    let mut refs = h.to_vec();
    let mut modes = vec![Mode::PassThrough; 3];
    let mut plans = vec![None; 3];
    for k in 1..=ticks {
        let r = reference(k);
        out.push(lim.step(&[r])[0]);
        refs.push(r);
        modes.push(lim.mode());
        plans.push(lim.plan_duration());
    }
    (out, refs, modes, plans, lim)
}

#[test]
fn pass_through_equals_a_feasible_reference() {
    let ticks = 2500; // 10 s
    let (out, refs, _, lim) = run_1dof(JOINT, ticks, |k| sine(k as f64 * DT).0);
    check(&JOINT, &out, DT).unwrap();
    let err = out
        .iter()
        .zip(&refs)
        .map(|(o, r)| (o - r).abs())
        .fold(0.0, f64::max);
    assert!(err <= 1e-6, "max |out - ref| = {err}");
    let rj_out = rms_jerk(&out, DT, 3, out.len());
    let rj_ref = rms_jerk(&refs, DT, 3, refs.len());
    println!("pass-through: max error {err:.3e}, RMS jerk out {rj_out:.4} ref {rj_ref:.4}");
    assert!((rj_out / rj_ref - 1.0).abs() <= 0.05);
    let s = lim.stats();
    assert_eq!(s.pass_through_ticks, ticks as u64);
    assert_eq!(s.fallbacks, 0);
    assert_eq!(lim.mode(), Mode::PassThrough);
}

struct StepReport {
    within_s: f64,
    plan_s: f64,
    rejoin_s: f64,
    rest_to_rest_s: f64,
    rms_out: f64,
    rms_ref: f64,
    flips: usize,
}

fn seam_step(d: f64, at_s: f64) -> StepReport {
    let ticks = 1500;
    let k_step = (at_s / DT) as usize;
    let reference = |k: usize| sine(k as f64 * DT).0 + if k >= k_step { d } else { 0.0 };
    let (out, refs, modes, plans, lim) = run_1dof_from(JOINT, ticks, sine(0.0), reference);
    check(&JOINT, &out, DT).unwrap_or_else(|e| panic!("step {d}: {e}"));
    // Sample index of tick k is k + 2.
    let idx_step = k_step + 2;
    // The seam offset's plan, made at the step: its own rest-to-rest time at the limits it
    // was planned with (what the reference leaves free).
    let plan_s = plans[idx_step].expect("the step must plan an offset");
    let last_bad = (0..out.len())
        .rev()
        .find(|&i| (out[i] - refs[i]).abs() > 1e-6)
        .expect("the step must cause an error");
    assert!(last_bad >= idx_step);
    let within_s = (last_bad + 1 - idx_step) as f64 * DT;
    // Hand-back: the first sample of the final pass-through run, where out == ref exactly.
    let last_rejoin = (0..modes.len())
        .rev()
        .find(|&i| modes[i] != Mode::PassThrough)
        .expect("the step must cause a rejoin");
    let handback = last_rejoin + 1;
    assert!(out[handback..]
        .iter()
        .zip(&refs[handback..])
        .all(|(o, r)| o == r));
    let rejoin_s = (handback - idx_step) as f64 * DT;
    let rest_to_rest_s = rest_to_rest(&JOINT, d.abs());
    // One second after the rejoin (from the first fully rejoined jerk sample).
    let from = handback + 3;
    let to = from + 250;
    let rms_out = rms_jerk(&out, DT, from, to);
    let rms_ref = rms_jerk(&refs, DT, from, to);
    let d_out = differences(&out, DT);
    let mut flips = 0;
    let mut last_sign = 0.0;
    for &(_, _, j) in d_out.iter().skip(last_bad.saturating_sub(2)) {
        if j.abs() >= 0.9 * JOINT.jmax {
            if last_sign != 0.0 && j.signum() != last_sign {
                flips += 1;
            }
            last_sign = j.signum();
        }
    }
    let s = lim.stats();
    println!(
        "step {d:>5} rad at {at_s} s: within 1e-6 after {within_s:.3} s, handed back after {rejoin_s:.3} s, offset plan {plan_s:.3} s, \
         time-optimal rest-to-rest at the full limits {rest_to_rest_s:.3} s (ratio {:.2}); RMS jerk next 1 s out {rms_out:.4} ref {rms_ref:.4}; chatter flips {flips}; \
         offsets {} linear {} min-time {} clamped {}",
        rejoin_s / rest_to_rest_s,
        s.offsets_planned,
        s.linear_ticks, s.min_time_ticks,
        s.clamped
    );
    StepReport {
        within_s,
        plan_s,
        rejoin_s,
        rest_to_rest_s,
        rms_out,
        rms_ref,
        flips,
    }
}

#[test]
fn seam_steps_rejoin_in_bounded_time_without_chatter() {
    for d in [0.01, 0.1, 0.5, -0.01, -0.1, -0.5] {
        for at in [0.3, 1.0, 2.1] {
            let r = seam_step(d, at);
            assert!(r.within_s <= r.rejoin_s);
            // The offset plan is within 1.3× the time-optimal rest-to-rest time at the full
            // limits, and so is the rejoin. Up to 0.1 rad the rejoin ends with the plan
            // (+3 ticks); a 0.5 rad plan outlasts the peak-held headroom on this sine (its
            // velocity grows into it), and the follower finishes the rejoin.
            assert!(
                r.plan_s <= 1.3 * r.rest_to_rest_s,
                "step {d} at {at}: plan {} s vs rest-to-rest {} s",
                r.plan_s,
                r.rest_to_rest_s
            );
            assert!(
                r.rejoin_s <= 1.3 * r.rest_to_rest_s,
                "step {d} at {at}: rejoin {} s vs rest-to-rest {} s",
                r.rejoin_s,
                r.rest_to_rest_s
            );
            if d.abs() <= 0.1 {
                assert!(
                    r.rejoin_s <= r.plan_s + 3.0 * DT,
                    "step {d} at {at}: rejoin {} s vs its plan {} s",
                    r.rejoin_s,
                    r.plan_s
                );
            }
            assert!(
                (r.rms_out / r.rms_ref - 1.0).abs() <= 0.05,
                "step {d} at {at}: RMS jerk {} vs {}",
                r.rms_out,
                r.rms_ref
            );
            assert_eq!(r.flips, 0, "step {d} at {at}: chatter");
        }
    }
}

/// The sine's future from tick `k0`, as the controller gives it at a seam: its peak |v|, |a|,
/// |j| over the horizon (sampled every tick; the sine's jerk is `−4·cos 2t`).
struct SineAhead {
    k0: usize,
}

impl Lookahead for SineAhead {
    fn usage(&self, _dof: usize, horizon: f64) -> Usage {
        let n = (horizon / DT).ceil() as usize;
        (self.k0..=self.k0 + n).fold(Usage::default(), |u, k| {
            let t = k as f64 * DT;
            let (_, v, a) = sine(t);
            u.max(Usage {
                v: v.abs(),
                a: a.abs(),
                j: (4.0 * (2.0 * t).cos()).abs(),
            })
        })
    }
}

/// A step of `d` at tick `k_step` on the sine, through the controller's path (analytic state,
/// the seam declared; with `future`, its future known too). Returns the output and reference
/// samples (with the three history samples), the offset plan's duration and the limiter.
fn track_step(
    d: f64,
    k_step: usize,
    future: bool,
) -> (Vec<f64>, Vec<f64>, Option<f64>, Limiter<8>) {
    let state = |k: usize| {
        let (p, v, a) = sine(k as f64 * DT);
        State {
            p: p + if k >= k_step { d } else { 0.0 },
            v,
            a,
        }
    };
    let mut lim = Limiter::<8>::new(&[JOINT], DT).unwrap();
    let (p0, v0, a0) = sine(0.0);
    lim.reset_state(&[p0], &[v0], &[a0]);
    let mut out = state_history(p0, v0, a0, DT).to_vec();
    let mut refs = out.clone();
    let mut plan = None;
    for k in 1..=1000 {
        let r = state(k);
        let o = if k == k_step && future {
            lim.track_seam(&[r], &SineAhead { k0: k })[0]
        } else {
            lim.track(&[r], k == k_step)[0]
        };
        out.push(o);
        refs.push(r.p);
        if k == k_step {
            plan = lim.plan_duration();
        }
    }
    (out, refs, plan, lim)
}

/// The controller's path for every step of the table: analytic state, an explicit seam and
/// the reference's future known at it. The offset is planned with the headroom the sine will
/// leave, so every step, 0.5 rad included, is rejoined when its plan ends (+3 ticks), bit for
/// bit, with no follower correction at all.
#[test]
fn seam_steps_with_a_known_future_rejoin_with_their_plan() {
    for d in [0.01, 0.1, 0.5, -0.01, -0.1, -0.5] {
        for at in [0.3, 1.0, 2.1] {
            let k_step = (at / DT) as usize;
            let (out, refs, plan, lim) = track_step(d, k_step, true);
            check(&JOINT, &out, DT).unwrap_or_else(|e| panic!("step {d} at {at}: {e}"));
            let plan = plan.expect("the seam plans an offset");
            let idx = k_step + 2;
            let last_bad = (0..out.len()).rev().find(|&i| out[i] != refs[i]).unwrap();
            let rejoin = (last_bad + 1 - idx) as f64 * DT;
            let r2r = rest_to_rest(&JOINT, d.abs());
            // The plan is no slower than rest-to-rest at the headroom the sine leaves at
            // worst (its peaks |v| 1, |a| 2, |j| 4 off the shared limits).
            let headroom = JointLimits {
                vmax: 0.98 * JOINT.vmax - 1.0,
                amax: 0.98 * JOINT.amax - 2.0,
                jmax: 0.95 * JOINT.jmax - 4.0,
                ..JOINT
            };
            let r2r_headroom = rest_to_rest(&headroom, d.abs());
            let s = lim.stats();
            println!(
                "known future, step {d:>5} rad at {at} s: rejoined exactly after {rejoin:.3} s, \
                 offset plan {plan:.3} s, rest-to-rest at the full limits {r2r:.3} s, at the worst headroom {r2r_headroom:.3} s; \
                 linear {} min-time {} clamped {}",
                s.linear_ticks, s.min_time_ticks, s.clamped
            );
            assert!(
                rejoin <= plan + 3.0 * DT,
                "step {d} at {at}: {rejoin} vs {plan}"
            );
            assert!(
                plan <= r2r_headroom + 3.0 * DT,
                "step {d} at {at}: plan {plan} vs {r2r_headroom}"
            );
            assert_eq!(
                (s.linear_ticks, s.min_time_ticks, s.clamped),
                (0, 0, 0),
                "step {d} at {at}: the follower had to correct"
            );
        }
    }
}

/// Seven joints with different limits, each on its own feasible reference; steps of
/// different sizes hit joints 1, 3 and 5 at different times. The other joints never leave
/// pass-through values, every joint keeps its own limits, and every stepped joint rejoins.
#[test]
fn seven_dof_group_with_per_dof_limits() {
    let limits: Vec<JointLimits> = (0..7)
        .map(|i| {
            let f = 1.0 + 0.25 * i as f64;
            JointLimits {
                min: -2.0 - 0.1 * i as f64,
                max: 2.0 + 0.1 * i as f64,
                vmax: 1.5 * f,
                amax: 8.0 * f,
                jmax: 60.0 * f,
            }
        })
        .collect();
    let amp: Vec<f64> = (0..7).map(|i| 0.2 + 0.05 * i as f64).collect();
    let w: Vec<f64> = (0..7).map(|i| 1.0 + 0.2 * i as f64).collect();
    let steps = [(1usize, 0.3, 250usize), (3, -0.2, 400), (5, 0.05, 600)];
    let reference = |i: usize, k: usize| {
        let t = k as f64 * DT;
        let mut r = amp[i] * (w[i] * t).sin();
        for &(j, d, ks) in &steps {
            if j == i && k >= ks {
                r += d;
            }
        }
        r
    };
    let mut lim = Limiter::<8>::new(&limits, DT).unwrap();
    assert_eq!(lim.dof(), 7);
    let p0: Vec<f64> = (0..7).map(|_| 0.0).collect();
    let v0: Vec<f64> = (0..7).map(|i| amp[i] * w[i]).collect();
    lim.reset_state(&p0, &v0, &[0.0; 7]);
    let mut out: Vec<Vec<f64>> = (0..7)
        .map(|i| state_history(0.0, v0[i], 0.0, DT).to_vec())
        .collect();
    let mut refs = out.clone();
    let ticks = 1500;
    let mut r = vec![0.0; 7];
    for k in 1..=ticks {
        for (i, x) in r.iter_mut().enumerate() {
            *x = reference(i, k);
        }
        let o = lim.step(&r);
        assert_eq!(o.len(), 7);
        for i in 0..7 {
            out[i].push(o[i]);
            refs[i].push(r[i]);
        }
    }
    for i in 0..7 {
        check(&limits[i], &out[i], DT).unwrap_or_else(|e| panic!("dof {i}: {e}"));
        let stepped = steps.iter().find(|s| s.0 == i);
        let max_err = |from: usize| {
            out[i][from..]
                .iter()
                .zip(&refs[i][from..])
                .map(|(o, r)| (o - r).abs())
                .fold(0.0, f64::max)
        };
        match stepped {
            None => assert_eq!(max_err(0), 0.0, "dof {i} must pass through"),
            Some(&(_, d, ks)) => {
                let idx = ks + 2;
                let bad = (0..out[i].len())
                    .rev()
                    .find(|&n| (out[i][n] - refs[i][n]).abs() > 1e-6)
                    .unwrap();
                let t = (bad + 1 - idx) as f64 * DT;
                let opt = rest_to_rest(&limits[i], d.abs());
                println!(
                    "7-DoF group, dof {i}: step {d} rejoined in {t:.3} s (rest-to-rest {opt:.3} s)"
                );
                assert!(t <= 3.0 * opt, "dof {i}: {t} vs {opt}");
                assert_eq!(out[i][..idx], refs[i][..idx], "dof {i} before its step");
                assert!(max_err(bad + 1) <= 1e-6);
            }
        }
    }
    assert_eq!(lim.mode(), Mode::PassThrough);
    // Three steps; the group's rejoin of the first may still run when the second comes.
    assert_eq!(lim.stats().offsets_planned, 3);
    assert_eq!(lim.stats().fallbacks, 0);
}

/// From full speed, `step_stop` comes to rest within the limits, close to the time-optimal
/// stop.
#[test]
fn stop_from_full_speed_is_close_to_time_optimal() {
    for (v0, a0) in [(1.95, 0.0), (-1.95, 0.0), (1.5, 8.0), (1.0, -9.0)] {
        let mut lim = Limiter::<8>::new(&[JOINT], DT).unwrap();
        lim.reset_state(&[0.0], &[v0], &[a0]);
        let mut out = state_history(0.0, v0, a0, DT).to_vec();
        let mut ticks = 0;
        while lim.mode() != Mode::Holding {
            out.push(lim.step_stop()[0]);
            ticks += 1;
            assert!(ticks < 1000, "no rest after {ticks} ticks");
        }
        for _ in 0..10 {
            out.push(lim.step_stop()[0]);
        }
        check(&JOINT, &out, DT).unwrap();
        // Moving until the last change of position.
        let n = out.len();
        let last_move = (1..n).rev().find(|&i| out[i] != out[i - 1]).unwrap();
        let t_stop = (last_move - 2) as f64 * DT;
        let t_opt = optimal_stop(&JOINT, v0 + 0.5 * a0 * DT, a0);
        println!(
            "stop from v {v0} a {a0}: {t_stop:.3} s (time-optimal {t_opt:.3} s), rest at {:.4}",
            out[n - 1]
        );
        assert!(t_stop <= 1.03 * t_opt + 3.0 * DT, "{t_stop} vs {t_opt}");
        assert_eq!(lim.velocity()[0], 0.0);
        assert_eq!(lim.acceleration()[0], 0.0);
        assert_eq!(lim.stats().fallbacks, 0);
    }
}

/// A non-finite reference stops the group and holds; a valid reference afterwards is
/// rejoined and passed through again.
#[test]
fn non_finite_reference_stops_then_rejoins() {
    let mut lim = Limiter::<8>::new(&[JOINT, JOINT], DT).unwrap();
    lim.reset_state(&[0.0, 0.0], &[1.0, -1.0], &[0.0, 0.0]);
    let mut out: Vec<Vec<f64>> = vec![
        state_history(0.0, 1.0, 0.0, DT).to_vec(),
        state_history(0.0, -1.0, 0.0, DT).to_vec(),
    ];
    let mut push = |o: &[f64]| {
        out[0].push(o[0]);
        out[1].push(o[1]);
    };
    let o = lim.step(&[f64::NAN, 0.0]).to_vec();
    push(&o);
    assert_eq!(lim.mode(), Mode::Stopping);
    for _ in 0..200 {
        let o = lim.step(&[f64::INFINITY, 0.0]).to_vec();
        push(&o);
    }
    assert_eq!(lim.mode(), Mode::Holding);
    assert_eq!(lim.stats().invalid_references, 201);
    let held = lim.position().to_vec();
    // A short reference is refused too.
    let o = lim.step(&[0.0]).to_vec();
    push(&o);
    assert_eq!(lim.position(), &held[..]);
    for _ in 0..500 {
        let o = lim.step(&[0.3, -0.3]).to_vec();
        push(&o);
    }
    assert_eq!(lim.mode(), Mode::PassThrough);
    assert_eq!(lim.position(), &[0.3, -0.3]);
    for o in &out {
        check(&JOINT, o, DT).unwrap();
    }
}

/// A reference that runs through the position limit at speed is followed up to the
/// limit: the output brakes in time, never leaves the range and settles at the limit.
#[test]
fn reference_beyond_the_position_limit() {
    let l = JointLimits {
        min: -0.5,
        max: 0.5,
        ..JOINT
    };
    let mut lim = Limiter::<8>::new(&[l], DT).unwrap();
    lim.reset_state(&[0.0], &[1.9], &[0.0]);
    let mut out = state_history(0.0, 1.9, 0.0, DT).to_vec();
    for k in 1..=750 {
        out.push(lim.step(&[1.9 * k as f64 * DT])[0]);
    }
    check(&l, &out, DT).unwrap();
    let last = *out.last().unwrap();
    println!(
        "ramp into the limit: settled at {last}, stats {:?}",
        lim.stats()
    );
    assert!((last - 0.5).abs() <= 1e-6, "settled at {last}");
    assert_eq!(lim.stats().position_clamps, 0);
}

/// A continuous reference whose own jerk exceeds the limit at every tick (a fast ripple on
/// a slow motion, as a spline through noisy frames gives). Returns the output, the
/// reference and the limiter after 10 s, with `seam(k)` added to the reference at tick k.
fn jerky_run(seam: impl Fn(usize) -> f64) -> (Vec<f64>, Vec<f64>, Limiter<8>) {
    let reference = |k: usize| {
        let t = k as f64 * DT;
        // Ripple jerk amplitude 0.002·40³ = 128 > jmax = 100.
        0.3 * (2.0 * t).sin() + 0.002 * (40.0 * t).sin() + seam(k)
    };
    // Started at the reference's own state (velocity 0.3·2 + 0.002·40).
    let (out, refs, _, _, lim) = run_1dof_from(JOINT, 2500, (0.0, 0.68, 0.0), reference);
    check(&JOINT, &out, DT).unwrap();
    (out, refs, lim)
}

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// Jerk sign changes per second over samples `from..` (|j| above 1 % of jmax counted).
fn jerk_flips_per_s(p: &[f64], from: usize) -> f64 {
    let d = differences(p, DT);
    let signs: Vec<f64> = d[from - 3..]
        .iter()
        .filter(|(_, _, j)| j.abs() > 0.01 * JOINT.jmax)
        .map(|(_, _, j)| j.signum())
        .collect();
    let flips = signs.windows(2).filter(|w| w[0] != w[1]).count();
    flips as f64 / ((p.len() - from) as f64 * DT)
}

/// The jerky reference alone (its jerk 128 against jmax 100) is followed within 1.5 mm, the
/// error does not grow, and the output's jerk changes sign no more often than the
/// reference's own (+1 per second).
#[test]
fn a_jerky_reference_is_tracked_closely() {
    let (out, refs, lim) = jerky_run(|_| 0.0);
    let worst = max_abs_diff(&out, &refs);
    let first = max_abs_diff(&out[3..503], &refs[3..503]);
    let last = max_abs_diff(&out[out.len() - 500..], &refs[refs.len() - 500..]);
    let from = out.len() - 1250;
    let (f_out, f_ref) = (jerk_flips_per_s(&out, from), jerk_flips_per_s(&refs, from));
    println!(
        "jerky reference: worst error {worst:.3e} (first 2 s {first:.3e}, last 2 s {last:.3e}); \
         jerk sign changes per s in the last 5 s: out {f_out:.1}, reference {f_ref:.1}; stats {:?}",
        lim.stats()
    );
    assert!(worst <= 1.5e-3, "worst error {worst}");
    assert!(last <= first, "error grows: {first} then {last}");
    assert!(f_out <= f_ref + 1.0, "jerk sign changes {f_out} vs {f_ref}");
    assert_eq!(lim.stats().position_clamps, 0);
    assert_eq!(lim.stats().ruckig_errors, 0);
}

/// The jerky reference with seam steps of ±0.1 rad once a second: the output never strays
/// further from the reference than the step it rejoins and is back within 5 mm half a second
/// after each step.
#[test]
fn a_jerky_reference_with_seams_is_tracked_closely() {
    let seam = |k: usize| if (k / 250) % 2 == 1 { 0.1 } else { 0.0 };
    let (out, refs, lim) = jerky_run(seam);
    let worst = max_abs_diff(&out, &refs);
    // Half a second after each step (sample index k + 2 is tick k).
    let settled = (1..10)
        .map(|n| {
            let from = n * 250 + 125 + 2;
            max_abs_diff(&out[from..from + 125], &refs[from..from + 125])
        })
        .fold(0.0, f64::max);
    println!(
        "jerky reference with seams: worst error {worst:.4}, 0.5 s after each step \
         {settled:.5}; stats {:?}",
        lim.stats()
    );
    assert!(worst <= 0.11, "worst error {worst}");
    assert!(settled <= 0.005, "0.5 s after a step: {settled}");
}

/// The controller's path: the reference's analytic state and an explicit seam flag. A 0.1 rad
/// seam on the sine is rejoined when the offset plan ends (+3 ticks) and the output is the
/// reference bit for bit afterwards; without the flag the same samples are rejoined too,
/// the seam being found in them.
#[test]
fn an_explicit_seam_with_analytic_state_rejoins_with_its_plan() {
    let k_step = 250;
    let (out, refs, plan, lim) = track_step(0.1, k_step, false);
    check(&JOINT, &out, DT).unwrap();
    let plan = plan.expect("the seam plans an offset");
    let idx = k_step + 2;
    let last_bad = (0..out.len()).rev().find(|&i| out[i] != refs[i]).unwrap();
    let rejoin = (last_bad + 1 - idx) as f64 * DT;
    println!(
        "explicit seam 0.1 rad: rejoined exactly after {rejoin:.3} s, offset plan {plan:.3} s"
    );
    assert!(rejoin <= plan + 3.0 * DT, "{rejoin} vs {plan}");
    assert!(out[..idx].iter().zip(&refs[..idx]).all(|(o, r)| o == r));
    let s = lim.stats();
    assert_eq!((s.jumps, s.offsets_planned, s.clamped), (1, 1, 0));
    assert_eq!(lim.mode(), Mode::PassThrough);
}

/// A reference beyond the limits (a sine up to 3.2× amax and 2× vmax) with seams of up to
/// ±0.5 rad every 0.4 s (and without them), over several seeds: the output stays inside
/// the range the reference itself spans, widened by a tenth of its span. An offset braked with the headroom's floor alone once carried it to the
/// position limit (3.0 rad against a reference within ±0.8).
#[test]
fn an_infeasible_reference_with_seams_keeps_the_output_near_it() {
    for seed in 1..=4u64 {
        for seam_on in [0.0, 1.0] {
            for (amp, w, seam) in [
                (1.0, 4.0, 0.2),
                (0.8, 6.0, 0.3),
                (1.2, 3.0, 0.5),
                (0.5, 8.0, 0.3),
            ] {
                let reference = |k: usize| {
                    let n = (k / 100) as u64 + 1000 * seed;
                    let h =
                        (n.wrapping_mul(0x9e37_79b9_7f4a_7c15) >> 40) as f64 / (1u64 << 24) as f64;
                    amp * (w * k as f64 * DT).sin() + seam_on * seam * (2.0 * h - 1.0)
                };
                let (out, refs, _, _, lim) = run_1dof_from(JOINT, 5000, (0.0, 0.0, 0.0), reference);
                check(&JOINT, &out, DT).unwrap();
                let worst = max_abs_diff(&out, &refs);
                let (lo, hi) = refs
                    .iter()
                    .fold((f64::MAX, f64::MIN), |(l, h), &r| (l.min(r), h.max(r)));
                let (olo, ohi) = out
                    .iter()
                    .fold((f64::MAX, f64::MIN), |(l, h), &r| (l.min(r), h.max(r)));
                println!(
                    "seed {seed} amp {amp} ω {w} seams ±{}: reference [{lo:.3}, {hi:.3}], \
                 output [{olo:.3}, {ohi:.3}], worst |output − reference| {worst:.3}",
                    seam_on * seam
                );
                let m = 0.1 * (hi - lo);
                assert!(
                    olo >= lo - m && ohi <= hi + m,
                    "output [{olo}, {ohi}] beyond [{lo}, {hi}]"
                );
                assert_eq!(lim.stats().ruckig_errors, 0);
            }
        }
    }
}
