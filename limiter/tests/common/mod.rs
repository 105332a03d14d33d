//! Shared helpers of the limiter's integration tests: the finite-difference checker.
#![allow(dead_code)]

use seam_limiter::JointLimits;

/// Servo period of the tests (250 Hz).
pub const DT: f64 = 0.004;

/// The default joint of the tests.
pub const JOINT: JointLimits = JointLimits {
    min: -3.0,
    max: 3.0,
    vmax: 2.0,
    amax: 10.0,
    jmax: 100.0,
};

/// Finite differences of one DoF's position sequence: (v, a, j) per sample from index 3.
pub fn differences(p: &[f64], dt: f64) -> Vec<(f64, f64, f64)> {
    let mut out = Vec::new();
    for k in 3..p.len() {
        let v = |i: usize| (p[i] - p[i - 1]) / dt;
        let a = |i: usize| (v(i) - v(i - 1)) / dt;
        let j = (a(k) - a(k - 1)) / dt;
        out.push((v(k), a(k), j));
    }
    out
}

/// Rounding tolerance of the k-th difference at position magnitude `p` (see the README).
pub fn tol(limit: f64, p: f64, dt: f64, k: i32) -> f64 {
    1e-9 * limit + 16.0 * f64::EPSILON * (p.abs() + 1.0) / dt.powi(k)
}

/// Checks every limit on the backward differences of `p` (which starts with the limiter's
/// three history samples). Returns the first violation.
pub fn check(l: &JointLimits, p: &[f64], dt: f64) -> Result<(), String> {
    for (k, x) in p.iter().enumerate() {
        if !x.is_finite() || *x < l.min || *x > l.max {
            return Err(format!(
                "sample {k}: position {x} outside [{}, {}]",
                l.min, l.max
            ));
        }
    }
    let pm = p.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    for (i, (v, a, j)) in differences(p, dt).into_iter().enumerate() {
        let k = i + 3;
        if v.abs() > l.vmax + tol(l.vmax, pm, dt, 1) {
            return Err(format!("sample {k}: |v| = {v} > {}", l.vmax));
        }
        if a.abs() > l.amax + tol(l.amax, pm, dt, 2) {
            return Err(format!("sample {k}: |a| = {a} > {}", l.amax));
        }
        if j.abs() > l.jmax + tol(l.jmax, pm, dt, 3) {
            return Err(format!("sample {k}: |j| = {j} > {}", l.jmax));
        }
    }
    Ok(())
}

/// RMS of the finite-difference jerk of `p[from..to]` (differences need 3 earlier samples).
pub fn rms_jerk(p: &[f64], dt: f64, from: usize, to: usize) -> f64 {
    let d = differences(p, dt);
    // d[i] belongs to sample i + 3.
    let sel: Vec<f64> = (from.max(3)..to.min(p.len())).map(|k| d[k - 3].2).collect();
    (sel.iter().map(|j| j * j).sum::<f64>() / sel.len() as f64).sqrt()
}

/// Samples of the quadratic through the continuous state (p, v, a) at −2dt, −dt, 0: the
/// history `Limiter::reset_state` starts from.
pub fn state_history(p: f64, v: f64, a: f64, dt: f64) -> [f64; 3] {
    let at = |t: f64| p + t * (v + 0.5 * a * t);
    [at(-2.0 * dt), at(-dt), p]
}

/// Time-optimal rest-to-rest duration for a move of `d` with the given limits (rsruckig).
pub fn rest_to_rest(l: &JointLimits, d: f64) -> f64 {
    use rsruckig::prelude::*;
    let mut otg = Ruckig::<1, ThrowErrorHandler>::new(None, DT);
    let mut input = InputParameter::<1>::new(None);
    let mut traj = Trajectory::<1>::new(None);
    input.current_position[0] = 0.0;
    input.target_position[0] = d;
    input.max_velocity[0] = l.vmax;
    input.max_acceleration[0] = l.amax;
    input.max_jerk[0] = l.jmax;
    otg.calculate(&input, &mut traj)
        .expect("rest-to-rest trajectory");
    traj.get_duration()
}

/// Time-optimal stop duration from (v, a) with the given limits (rsruckig, velocity
/// interface).
pub fn optimal_stop(l: &JointLimits, v: f64, a: f64) -> f64 {
    use rsruckig::prelude::*;
    let mut otg = Ruckig::<1, ThrowErrorHandler>::new(None, DT);
    let mut input = InputParameter::<1>::new(None);
    let mut traj = Trajectory::<1>::new(None);
    input.control_interface = ControlInterface::Velocity;
    input.current_velocity[0] = v;
    input.current_acceleration[0] = a;
    input.max_velocity[0] = l.vmax;
    input.max_acceleration[0] = l.amax;
    input.max_jerk[0] = l.jmax;
    otg.calculate(&input, &mut traj).expect("stop trajectory");
    traj.get_duration()
}
