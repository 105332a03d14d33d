//! Policy side of seam: denoising samplers, the reference world action model, chunk sources.
