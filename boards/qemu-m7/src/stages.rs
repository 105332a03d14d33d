//! The building blocks of a seam's cost, timed one by one: libm's `sqrt` and `cbrt` (in
//! software: libm has no ARM code), one Ruckig plan of a seam offset (one DoF, position
//! interface, to rest at zero) and one group stop (seven DoF, velocity interface).

use cortex_m_semihosting::hprintln;
use rsruckig::prelude::*;

use crate::measure::Clock;

/// A deterministic sequence in [-1, 1) (xorshift32).
struct Xs(u32);

impl Xs {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 17;
        self.0 ^= self.0 << 5;
        f64::from(self.0) / f64::from(u32::MAX) * 2.0 - 1.0
    }
}

/// Mean and max instructions of `n` calls of `f`.
fn time(clock: &Clock, n: u32, mut f: impl FnMut(u32)) -> (u32, u32) {
    let mut sum = 0u64;
    let mut max = 0;
    for i in 0..n {
        let t = clock.now();
        f(i);
        let x = clock.insns_since(t);
        sum += u64::from(x);
        max = max.max(x);
    }
    ((sum / u64::from(n.max(1))) as u32, max)
}

pub fn report(clock: &Clock) {
    let mut xs = Xs(0x2545_f491);
    let mut acc = 0.0;
    let (sqrt, _) = time(clock, 1000, |_| acc += libm::sqrt(xs.next() + 1.5));
    let (cbrt, _) = time(clock, 1000, |_| acc += libm::cbrt(xs.next()));
    let (empty, _) = time(clock, 1000, |_| acc += xs.next());
    hprintln!(
        "QEMU-M7: stage: libm sqrt {} insns, cbrt {} insns (less {} of the loop) [{}]",
        sqrt.saturating_sub(empty),
        cbrt.saturating_sub(empty),
        empty,
        acc > 0.0
    );

    let dt = 0.004;
    let mut otg = Ruckig::<1, ThrowErrorHandler>::new(None, dt);
    let mut inp = InputParameter::<1>::new(None);
    let mut traj = Trajectory::<1>::new(None);
    let mut fails = 0u32;
    let (mean, max) = time(clock, 200, |_| {
        inp.current_position[0] = 0.05 * xs.next();
        inp.current_velocity[0] = 0.5 * xs.next();
        inp.current_acceleration[0] = 4.0 * xs.next();
        inp.target_position[0] = 0.0;
        inp.target_velocity[0] = 0.0;
        inp.target_acceleration[0] = 0.0;
        inp.max_velocity[0] = 1.5;
        inp.max_acceleration[0] = 8.0;
        inp.max_jerk[0] = 80.0;
        if !matches!(otg.calculate(&inp, &mut traj), Ok(RuckigResult::Working)) {
            fails += 1;
        }
    });
    hprintln!(
        "QEMU-M7: stage: Ruckig<1> offset plan mean {} max {} insns ({} failed)",
        mean,
        max,
        fails
    );

    let (m7, x7) = velocity_stop::<7>(clock, &mut xs, 7);
    let (m8, x8) = velocity_stop::<8>(clock, &mut xs, 7);
    let (m81, x81) = velocity_stop::<8>(clock, &mut xs, 1);
    let (m1, x1) = velocity_stop::<1>(clock, &mut xs, 1);
    hprintln!(
        "QEMU-M7: stage: velocity stop Ruckig<7> 7 DoF {}/{}; Ruckig<8> 7 DoF {}/{}; Ruckig<8> 1 DoF {}/{}; Ruckig<1> {}/{} (mean/max insns)",
        m7, x7, m8, x8, m81, x81, m1, x1
    );
}

/// A group's stop (velocity interface, to rest) with `dof` of the `N` slots enabled.
fn velocity_stop<const N: usize>(clock: &Clock, xs: &mut Xs, dof: usize) -> (u32, u32) {
    let mut otg = Ruckig::<N, ThrowErrorHandler>::new(None, 0.004);
    let mut inp = InputParameter::<N>::new(None);
    inp.synchronization = Synchronization::None;
    inp.control_interface = ControlInterface::Velocity;
    let mut traj = Trajectory::<N>::new(None);
    time(clock, 200, |_| {
        for i in 0..N {
            inp.enabled[i] = i < dof;
            inp.current_position[i] = xs.next();
            inp.current_velocity[i] = 1.2 * xs.next();
            inp.current_acceleration[i] = 6.0 * xs.next();
            inp.target_velocity[i] = 0.0;
            inp.target_acceleration[i] = 0.0;
            inp.max_velocity[i] = 1.5;
            inp.max_acceleration[i] = 8.0;
            inp.max_jerk[i] = 80.0;
        }
        let _ = otg.calculate(&inp, &mut traj);
    })
}
