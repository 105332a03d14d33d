//! The model interface a sampler drives: a flow-matching velocity field over a flattened chunk.

/// Why a denoiser could not evaluate.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum DenoiseError {
    /// A slice's length differs from [`Denoiser::dim`].
    #[error("slice length differs from the model dimension")]
    Shape,
    /// `tau` is not in `[0, 1]`.
    #[error("tau outside [0, 1]")]
    Tau,
    /// The model has no vector–Jacobian product.
    #[error("model has no vector-Jacobian product")]
    VjpUnsupported,
    /// The model produced a non-finite value.
    #[error("model produced a non-finite value")]
    NonFinite,
}

/// A flow-matching model over flattened chunks (frame-major, `dim()` values).
///
/// Flow time `τ` runs from 0 (noise) to 1 (data): `x_τ = τ·x₁ + (1 − τ)·ε`. The observation
/// is bound when the denoiser is built (one denoiser per request), so `v(x_τ, τ)` here is
/// `v(x_τ, τ, obs)` for that request's observation.
pub trait Denoiser {
    /// Length of a flattened chunk.
    fn dim(&self) -> usize;

    /// The velocity `v(x_τ, τ)` into `v`.
    ///
    /// # Errors
    /// [`DenoiseError::Shape`] or [`DenoiseError::Tau`] on bad input; a model may add its own.
    fn velocity(&self, x: &[f64], tau: f64, v: &mut [f64]) -> Result<(), DenoiseError>;

    /// The vector–Jacobian product `g = eᵀ·∂x̂₁/∂x_τ` with `x̂₁ = x_τ + (1 − τ)·v(x_τ, τ)`.
    ///
    /// # Errors
    /// [`DenoiseError::VjpUnsupported`] unless the model provides it.
    fn vjp(&self, x: &[f64], tau: f64, e: &[f64], g: &mut [f64]) -> Result<(), DenoiseError> {
        let _ = (x, tau, e, g);
        Err(DenoiseError::VjpUnsupported)
    }

    /// The predicted clean chunk `x̂₁ = x_τ + (1 − τ)·v(x_τ, τ)` into `x1`.
    ///
    /// # Errors
    /// As [`Denoiser::velocity`].
    fn denoised(&self, x: &[f64], tau: f64, x1: &mut [f64]) -> Result<(), DenoiseError> {
        self.velocity(x, tau, x1)?;
        for (o, xi) in x1.iter_mut().zip(x) {
            *o = xi + (1.0 - tau) * *o;
        }
        Ok(())
    }
}
