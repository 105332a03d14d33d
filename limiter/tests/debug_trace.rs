use seam_limiter::{JointLimits, Limiter};
const DT: f64 = 0.004;
#[test]
fn trace() {
    let limits: Vec<JointLimits> = (0..7)
        .map(|i| JointLimits {
            min: -3.0,
            max: 3.0,
            vmax: 2.0 + 0.1 * i as f64,
            amax: 10.0,
            jmax: 100.0,
        })
        .collect();
    let mut lim = Limiter::<8>::new(&limits, DT).unwrap();
    let v0: Vec<f64> = (0..7).map(|i| 0.6 * (i as f64).cos()).collect();
    let p0: Vec<f64> = (0..7).map(|i| 0.4 * (i as f64).sin()).collect();
    let a0: Vec<f64> = (0..7).map(|i| -0.9 * (i as f64).sin()).collect();
    lim.reset_state(&p0, &v0, &a0);
    let mut r = [0.0; 7];
    for k in 1..=20000 {
        for (i, x) in r.iter_mut().enumerate() {
            let t = k as f64 * DT;
            *x = 0.4 * (1.5 * t + i as f64).sin() + if (k / 250) % 2 == 1 { 0.5 } else { 0.0 };
        }
        lim.step(&r);
    }
    println!("{:?}", lim.stats());
}
