//! Shared helpers of the limiter's integration tests: the finite-difference checker.
#![allow(dead_code)]

use seam_limiter::check::{first_violation, Differences};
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
    let mut diff = Differences::new();
    p.iter()
        .filter_map(|x| diff.push(*x, dt))
        .map(|d| (d.v, d.a, d.j))
        .collect()
}

/// Checks every limit on the backward differences of `p` (which starts with the limiter's
/// three history samples). Returns the first violation.
pub fn check(l: &JointLimits, p: &[f64], dt: f64) -> Result<(), String> {
    first_violation(l, p, dt).map_or(Ok(()), |v| Err(v.to_string()))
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
