//! The flow-matching Euler sampler and the denoising-time methods `simple` and `infer`
//! (docs/design.md §2). `train` changes the model, not the sampler: see
//! [`TrajectoryMixture::condition_on_prefix`](crate::mixture::TrajectoryMixture::condition_on_prefix).

use crate::denoiser::{DenoiseError, Denoiser};
use crate::noise::{fill_standard_normal, rng_for};

/// The committed plan a method pulls the new chunk toward.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Prior<'a> {
    /// Committed plan `Y` over the first `plan.len() / dof` frames, frame-major.
    pub plan: &'a [f64],
    /// Weight `W` per frame; frames beyond the plan or beyond `weights` weigh 0.
    pub weights: &'a [f64],
    /// Values per frame.
    pub dof: usize,
}

/// What the sampler does at every step besides following the model.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Guidance<'a> {
    /// Follow the model.
    None,
    /// `x̂₁' = w·Y + (1 − w)·x̂₁` over the plan, velocity re-derived from `x̂₁'`.
    Simple(Prior<'a>),
    /// RTC: `v ← v + r(τ)·eᵀ∂x̂₁/∂x_τ` with `e = (Y − x̂₁) ⊙ W`, `r(τ)` the RTC weight
    /// capped by `β` and by the least-squares step along the guidance (see
    /// [`optimal_step`]).
    Infer {
        /// The committed plan and its weights.
        prior: Prior<'a>,
        /// Guidance cap β.
        beta: f64,
    },
}

/// Why sampling failed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum SampleError {
    /// Zero denoising steps.
    #[error("zero denoising steps")]
    NoSteps,
    /// The prior's `dof` is zero or does not divide the model dimension, or its plan is not
    /// a whole number of frames within the chunk.
    #[error("prior plan does not fit the chunk")]
    PriorShape,
    /// `beta` is negative or not finite.
    #[error("guidance cap beta negative or not finite")]
    Beta,
    /// The model failed.
    #[error("model: {0}")]
    Model(DenoiseError),
}

impl From<DenoiseError> for SampleError {
    fn from(e: DenoiseError) -> Self {
        SampleError::Model(e)
    }
}

/// RTC guidance weight `r(τ) = min(β, ((1 − τ)/τ)·(τ² + (1 − τ)²)/(1 − τ)²)`.
///
/// The unclipped term grows without bound at both ends (τ → 0 and τ → 1), so there, and for
/// a non-finite τ, the weight is β.
#[must_use]
pub fn guidance_weight(tau: f64, beta: f64) -> f64 {
    if !(tau > 0.0 && tau < 1.0) {
        return beta;
    }
    let one_m = 1.0 - tau;
    // ((1−τ)/τ)·(τ²+(1−τ)²)/(1−τ)² = (τ²+(1−τ)²)/(τ·(1−τ)).
    let q = (tau * tau + one_m * one_m) / (tau * one_m);
    if q.is_finite() {
        q.min(beta)
    } else {
        beta
    }
}

/// The step `α` along the guidance direction `g = Jᵀe` (with `e = W ⊙ (Y − x̂₁)`) that
/// minimises the linearised weighted error: `x̂₁` moves by `αJg`, and
/// `½‖Y − x̂₁ − αJg‖²_W` is least at `α = ‖g‖² / (Jg)ᵀW(Jg)`. Infinite when the weighted
/// error does not depend on the step (nothing to overshoot).
///
/// RTC's Euler step moves `x_τ` by `r(τ)/N · g`. Where `J` has eigenvalues above 1, which a
/// model with spread about one unit in normalised space has early in the flow
/// (`τλ/(τ²λ + (1−τ)²)` reaches `√λ/2`), `r/N·‖J‖²` exceeds 2 with β = 5 and few steps: each
/// step overshoots the plan by more than it corrects, the error grows from step to step, and
/// in the closed loop, where the next committed plan is this chunk, the chunks run away.
/// Capping `r` at `N·α` keeps every step at or below the least-squares step.
fn optimal_step(g: &[f64], jg: &[f64], w: &[f64]) -> f64 {
    let num: f64 = g.iter().map(|x| x * x).sum();
    let den: f64 = jg.iter().zip(w).map(|(x, wi)| wi * x * x).sum();
    if den > 0.0 && num.is_finite() {
        num / den
    } else {
        f64::INFINITY
    }
}

/// Expands a prior into per-element weight and target vectors of length `dim`.
fn expand(prior: &Prior<'_>, dim: usize) -> Result<(Vec<f64>, Vec<f64>), SampleError> {
    let dof = prior.dof;
    if dof == 0
        || !dim.is_multiple_of(dof)
        || !prior.plan.len().is_multiple_of(dof)
        || prior.plan.len() > dim
    {
        return Err(SampleError::PriorShape);
    }
    let mut w = vec![0.0; dim];
    let mut y = vec![0.0; dim];
    for (idx, (wi, yi)) in w.iter_mut().zip(y.iter_mut()).enumerate() {
        if let Some(&p) = prior.plan.get(idx) {
            *wi = prior.weights.get(idx / dof).copied().unwrap_or(0.0);
            *yi = p;
        }
    }
    Ok((w, y))
}

/// Draws one chunk from `model` with `steps` Euler steps of `x ← x + v/N` from `τ = 0`
/// (standard normal noise from `seed`) to `τ = 1`, applying `guidance` at every step.
///
/// The velocity is evaluated at `τ_i = i/N`, `i = 0..N`, so never at `τ = 1`.
///
/// # Errors
/// See [`SampleError`].
pub fn sample<D: Denoiser + ?Sized>(
    model: &D,
    steps: usize,
    guidance: &Guidance<'_>,
    seed: u64,
) -> Result<Vec<f64>, SampleError> {
    let dim = model.dim();
    let mut x = vec![0.0; dim];
    fill_standard_normal(&mut rng_for(seed, 0), &mut x);
    integrate(model, steps, guidance, &mut x)?;
    Ok(x)
}

/// Runs the Euler sampler from the given initial noise `x` (overwritten with the sample).
///
/// # Errors
/// See [`SampleError`].
pub fn integrate<D: Denoiser + ?Sized>(
    model: &D,
    steps: usize,
    guidance: &Guidance<'_>,
    x: &mut [f64],
) -> Result<(), SampleError> {
    if steps == 0 {
        return Err(SampleError::NoSteps);
    }
    let dim = model.dim();
    if x.len() != dim {
        return Err(SampleError::Model(DenoiseError::Shape));
    }
    let (wy, beta) = match guidance {
        Guidance::None => (None, 0.0),
        Guidance::Simple(p) => (Some(expand(p, dim)?), 0.0),
        Guidance::Infer { prior, beta } => {
            if !(beta.is_finite() && *beta >= 0.0) {
                return Err(SampleError::Beta);
            }
            (Some(expand(prior, dim)?), *beta)
        }
    };
    let n = steps as f64;
    let mut v = vec![0.0; dim];
    let mut e = vec![0.0; dim];
    let mut g = vec![0.0; dim];
    let mut jg = vec![0.0; dim];
    for i in 0..steps {
        let tau = i as f64 / n;
        let one_m = 1.0 - tau;
        model.velocity(x, tau, &mut v)?;
        match (guidance, &wy) {
            (Guidance::Simple(_), Some((w, y))) => {
                // x̂₁' = w·y + (1−w)·x̂₁, v' = (x̂₁' − x)/(1−τ) = (1−w)·v + w·(y − x)/(1−τ).
                for (((vi, xi), wi), yi) in v.iter_mut().zip(x.iter()).zip(w).zip(y) {
                    if *wi != 0.0 {
                        *vi = (1.0 - wi) * *vi + wi * (yi - xi) / one_m;
                    }
                }
            }
            (Guidance::Infer { .. }, Some((w, y))) => {
                for ((((ei, vi), xi), wi), yi) in e.iter_mut().zip(&v).zip(x.iter()).zip(w).zip(y) {
                    let x1 = xi + one_m * vi;
                    *ei = (yi - x1) * wi;
                }
                model.vjp(x, tau, &e, &mut g)?;
                // ∂x̂₁/∂x_τ is symmetric (Tweedie: (τ/(1−τ)²)·Cov[x₁ | x_τ]), so a second
                // vector–Jacobian product gives Jg, and with it the gain that minimises the
                // linearised weighted error ½(Y − x̂₁)ᵀW(Y − x̂₁) along g.
                model.vjp(x, tau, &g, &mut jg)?;
                let r = guidance_weight(tau, beta).min(n * optimal_step(&g, &jg, w));
                for (vi, gi) in v.iter_mut().zip(&g) {
                    *vi += r * gi;
                }
            }
            _ => {}
        }
        for (xi, vi) in x.iter_mut().zip(&v) {
            *xi += vi / n;
        }
    }
    if x.iter().all(|xi| xi.is_finite()) {
        Ok(())
    } else {
        Err(SampleError::Model(DenoiseError::NonFinite))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A point mass at `target`: x̂₁ = target for all x_τ, so v = (target − x)/(1 − τ).
    struct PointMass {
        target: Vec<f64>,
    }

    impl Denoiser for PointMass {
        fn dim(&self) -> usize {
            self.target.len()
        }
        fn velocity(&self, x: &[f64], tau: f64, v: &mut [f64]) -> Result<(), DenoiseError> {
            for ((vi, xi), ti) in v.iter_mut().zip(x).zip(&self.target) {
                *vi = (ti - xi) / (1.0 - tau);
            }
            Ok(())
        }
    }

    #[test]
    fn guidance_weight_values() {
        assert_eq!(guidance_weight(0.0, 5.0), 5.0);
        assert_eq!(guidance_weight(1.0, 5.0), 5.0);
        assert_eq!(guidance_weight(f64::NAN, 5.0), 5.0);
        // τ = 0.5: (0.25 + 0.25)/0.25 = 2.
        assert!((guidance_weight(0.5, 5.0) - 2.0).abs() < 1e-12);
        // τ = 0.25: (1/16 + 9/16)/(3/16) = 10/3.
        assert!((guidance_weight(0.25, 5.0) - 10.0 / 3.0).abs() < 1e-12);
        assert!((guidance_weight(0.25, 3.0) - 3.0).abs() < 1e-12);
        assert_eq!(guidance_weight(0.5, 0.0), 0.0);
        assert_eq!(guidance_weight(1e-300, 5.0), 5.0);
    }

    #[test]
    fn euler_reaches_point_mass() {
        let m = PointMass {
            target: vec![1.0, -2.0, 0.5, 3.0],
        };
        let x = sample(&m, 7, &Guidance::None, 3).unwrap();
        for (a, b) in x.iter().zip(&m.target) {
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
    }

    #[test]
    fn simple_full_weight_lands_on_plan() {
        let m = PointMass {
            target: vec![1.0, -2.0, 0.5, 3.0],
        };
        let plan = [7.0, 8.0];
        let weights = [1.0, 0.0];
        let g = Guidance::Simple(Prior {
            plan: &plan,
            weights: &weights,
            dof: 2,
        });
        let x = sample(&m, 5, &g, 11).unwrap();
        assert!(
            (x[0] - 7.0).abs() < 1e-9 && (x[1] - 8.0).abs() < 1e-9,
            "{x:?}"
        );
        assert!(
            (x[2] - 0.5).abs() < 1e-9 && (x[3] - 3.0).abs() < 1e-9,
            "{x:?}"
        );
    }

    #[test]
    fn errors() {
        let m = PointMass {
            target: vec![0.0; 4],
        };
        assert_eq!(sample(&m, 0, &Guidance::None, 0), Err(SampleError::NoSteps));
        let plan = [1.0; 3];
        let bad = Guidance::Simple(Prior {
            plan: &plan,
            weights: &[1.0],
            dof: 2,
        });
        assert_eq!(sample(&m, 2, &bad, 0), Err(SampleError::PriorShape));
        let plan2 = [1.0; 2];
        let infer = Guidance::Infer {
            prior: Prior {
                plan: &plan2,
                weights: &[1.0],
                dof: 2,
            },
            beta: 5.0,
        };
        assert_eq!(
            sample(&m, 2, &infer, 0),
            Err(SampleError::Model(DenoiseError::VjpUnsupported))
        );
        let nan_beta = Guidance::Infer {
            prior: Prior {
                plan: &plan2,
                weights: &[1.0],
                dof: 2,
            },
            beta: f64::NAN,
        };
        assert_eq!(sample(&m, 2, &nan_beta, 0), Err(SampleError::Beta));
    }
}
