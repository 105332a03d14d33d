//! Property test: whatever the reference (random jumps, noise, NaN/Inf, huge values,
//! values beyond the position limits, stop requests), the commanded positions are finite,
//! inside `[min, max]`, and keep every finite-difference limit.
#![allow(clippy::expect_used, clippy::indexing_slicing)]

mod common;

use common::*;
use proptest::prelude::*;
use seam_limiter::{JointLimits, Limiter, Lookahead, State, Usage};

/// One tick of input for the whole group.
#[derive(Clone, Debug)]
enum Tick {
    /// The smooth reference plus a per-DoF offset (jumps accumulate in the offset).
    Smooth,
    /// A jump of the offset of one DoF.
    Jump(usize, f64),
    /// Noise added to every DoF for this tick only.
    Noise(f64),
    /// A special value for one DoF: NaN, ±Inf, huge.
    Special(usize, f64),
    /// A reference far beyond the position limits for one DoF.
    Beyond(usize, f64),
    /// `step_stop` instead of `step`.
    Stop,
}

fn tick() -> impl Strategy<Value = Tick> {
    prop_oneof![
        10 => Just(Tick::Smooth),
        2 => (0usize..3, -2.0f64..2.0).prop_map(|(i, d)| Tick::Jump(i, d)),
        2 => (0.0f64..0.5).prop_map(Tick::Noise),
        1 => (0usize..3, prop_oneof![
            Just(f64::NAN),
            Just(f64::INFINITY),
            Just(f64::NEG_INFINITY),
            Just(1e300),
            Just(-1e12),
        ])
        .prop_map(|(i, x)| Tick::Special(i, x)),
        1 => (0usize..3, prop_oneof![Just(-50.0), Just(50.0), -5.0f64..5.0])
            .prop_map(|(i, x)| Tick::Beyond(i, x)),
        1 => Just(Tick::Stop),
    ]
}

/// A run: a sequence of segments, each repeating one tick kind for a number of ticks.
fn run() -> impl Strategy<Value = Vec<(Tick, usize)>> {
    prop::collection::vec((tick(), 1usize..40), 1..30)
}

const LIMITS: [JointLimits; 3] = [
    JointLimits {
        min: -1.0,
        max: 1.0,
        vmax: 2.0,
        amax: 10.0,
        jmax: 100.0,
    },
    JointLimits {
        min: -0.3,
        max: 0.6,
        vmax: 0.5,
        amax: 3.0,
        jmax: 20.0,
    },
    JointLimits {
        min: -3.0,
        max: 3.0,
        vmax: 5.0,
        amax: 40.0,
        jmax: 800.0,
    },
];

proptest! {
    #![proptest_config(ProptestConfig { cases: 96, ..ProptestConfig::default() })]

    #[test]
    fn limits_hold_for_any_reference(run in run(), seed in 0.0f64..100.0) {
        let mut lim = Limiter::<8>::new(&LIMITS, DT).unwrap();
        lim.reset(&[0.0, 0.0, 0.0]);
        let mut out: Vec<Vec<f64>> = vec![vec![0.0; 3]; 3];
        let mut offset = [0.0f64; 3];
        let mut k = 0usize;
        // Deterministic pseudo-noise from the seed.
        let mut noise_state = seed;
        let mut noise = move || {
            noise_state = (noise_state * 997.0 + 0.123).fract();
            2.0 * noise_state - 1.0
        };
        for (kind, len) in &run {
            for _ in 0..*len {
                k += 1;
                let t = k as f64 * DT;
                let mut r = [
                    0.8 * (1.3 * t + seed).sin() + offset[0],
                    0.2 + 0.3 * (0.7 * t).sin() + offset[1],
                    2.0 * (3.0 * t).cos() + offset[2],
                ];
                let o = match kind {
                    Tick::Stop => lim.step_stop().to_vec(),
                    other => {
                        match other {
                            Tick::Jump(i, d) => {
                                offset[*i] += d;
                                r[*i] += d;
                            }
                            Tick::Noise(a) => {
                                for x in &mut r {
                                    *x += a * noise();
                                }
                            }
                            Tick::Special(i, x) | Tick::Beyond(i, x) => r[*i] = *x,
                            _ => {}
                        }
                        lim.step(&r).to_vec()
                    }
                };
                prop_assert_eq!(o.len(), 3);
                for i in 0..3 {
                    out[i].push(o[i]);
                }
            }
        }
        limits_held(&out, &lim)?;
    }

    /// The controller's path: analytic states whatever their values (jumps, velocities and
    /// accelerations far beyond the limits, non-finite), seams declared at random, and a
    /// future at the seams that may lie (any usage, negative, huge or NaN). The limits hold
    /// just the same.
    #[test]
    fn limits_hold_for_any_state_and_any_declared_future(
        ticks in prop::collection::vec((state_tick(), 0u8..4, usage()), 1..300),
    ) {
        let mut lim = Limiter::<8>::new(&LIMITS, DT).unwrap();
        lim.reset(&[0.0, 0.0, 0.0]);
        let mut out: Vec<Vec<f64>> = vec![vec![0.0; 3]; 3];
        for (k, (states, seam, future)) in ticks.iter().enumerate() {
            let t = k as f64 * DT;
            let r: Vec<State> = states
                .iter()
                .enumerate()
                .map(|(i, s)| State {
                    p: s.p + 0.5 * (t + i as f64).sin(),
                    ..*s
                })
                .collect();
            let o = match seam {
                0 | 1 => lim.track(&r, *seam == 1).to_vec(),
                2 => lim.track_seam(&r, &Claimed(*future)).to_vec(),
                _ => lim.step_stop().to_vec(),
            };
            prop_assert_eq!(o.len(), 3);
            for i in 0..3 {
                out[i].push(o[i]);
            }
        }
        limits_held(&out, &lim)?;
    }
}

/// Every DoF's output keeps its limits, and the last-resort position clamp never acted.
fn limits_held(out: &[Vec<f64>], lim: &Limiter<8>) -> Result<(), TestCaseError> {
    for (i, o) in out.iter().enumerate() {
        if let Err(e) = check(&LIMITS[i], o, DT) {
            prop_assert!(false, "dof {}: {} (stats {:?})", i, e, lim.stats());
        }
    }
    prop_assert_eq!(lim.stats().position_clamps, 0);
    Ok(())
}

/// A future that says whatever it was given.
struct Claimed(Usage);

impl Lookahead for Claimed {
    fn usage(&self, _dof: usize, _horizon: f64) -> Usage {
        self.0
    }
}

fn value() -> impl Strategy<Value = f64> {
    prop_oneof![
        8 => -1.0f64..1.0,
        2 => -100.0f64..100.0,
        1 => prop_oneof![Just(f64::NAN), Just(f64::INFINITY), Just(-1e300), Just(0.0)],
    ]
}

fn state() -> impl Strategy<Value = State> {
    (value(), value(), value()).prop_map(|(p, v, a)| State {
        p,
        v: v * 3.0,
        a: a * 20.0,
    })
}

fn state_tick() -> impl Strategy<Value = [State; 3]> {
    [state(), state(), state()]
}

fn usage() -> impl Strategy<Value = Usage> {
    (value(), value(), value()).prop_map(|(v, a, j)| Usage { v, a, j: j * 100.0 })
}
