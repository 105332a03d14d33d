//! Seeded Gaussian noise: the only randomness in the crate, from ChaCha8.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A ChaCha8 generator for `seed` on stream `stream` (e.g. a request id), so that draws for
/// one request never depend on how many other requests came before it.
#[must_use]
pub fn rng_for(seed: u64, stream: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(stream);
    rng
}

/// One standard normal draw (Box–Muller, cosine branch).
pub fn standard_normal<R: Rng + ?Sized>(rng: &mut R) -> f64 {
    // 1 − U with U ∈ [0, 1) lies in (0, 1], so the logarithm is finite.
    let u1 = 1.0 - rng.gen::<f64>();
    let u2 = rng.gen::<f64>();
    (-2.0 * u1.ln()).sqrt() * (core::f64::consts::TAU * u2).cos()
}

/// Fills `out` with independent standard normal draws (Box–Muller, both branches).
pub fn fill_standard_normal<R: Rng + ?Sized>(rng: &mut R, out: &mut [f64]) {
    for pair in out.chunks_mut(2) {
        let u1 = 1.0 - rng.gen::<f64>();
        let u2 = rng.gen::<f64>();
        let r = (-2.0 * u1.ln()).sqrt();
        let (s, c) = (core::f64::consts::TAU * u2).sin_cos();
        let mut vals = [r * c, r * s].into_iter();
        for slot in pair {
            *slot = vals.next().unwrap_or(0.0);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moments_of_standard_normal() {
        let mut rng = rng_for(1, 0);
        let mut xs = vec![0.0; 20_000];
        fill_standard_normal(&mut rng, &mut xs);
        let n = xs.len() as f64;
        let mean = xs.iter().sum::<f64>() / n;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
        assert!(mean.abs() < 0.03, "mean {mean}");
        assert!((var - 1.0).abs() < 0.04, "var {var}");
        let single: Vec<f64> = (0..5000).map(|_| standard_normal(&mut rng)).collect();
        let m1 = single.iter().sum::<f64>() / 5000.0;
        assert!(m1.abs() < 0.06, "mean {m1}");
    }

    #[test]
    fn streams_are_deterministic_and_distinct() {
        let mut a = [0.0; 3];
        let mut b = [0.0; 3];
        let mut c = [0.0; 3];
        fill_standard_normal(&mut rng_for(9, 4), &mut a);
        fill_standard_normal(&mut rng_for(9, 4), &mut b);
        fill_standard_normal(&mut rng_for(9, 5), &mut c);
        assert_eq!(a, b);
        assert_ne!(a, c);
    }
}
