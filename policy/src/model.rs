//! The reference world action model: an observation-dependent Gaussian mixture over chunks,
//! and the policy that answers [`ChunkRequest`]s with it (docs/design.md §6).
//!
//! Given the observation (robot state `q` at `t_obs`), component `k` has the mean
//!
//! `μₖ,d(j) = q_d + (gₖ,d(t_obs) − q_d)·(1 − exp(−j·Δ/T))`,
//!
//! a smooth motion from the observed state toward goal `gₖ,d`, and the covariance
//! `Σ_d(i, j) = σ_d(i)·σ_d(j)·(exp(−(i − j)²/(2ℓ²)) + ε·[i = j])` with
//! `σ_d(j) = a_d·(f₀ + (1 − f₀)·j/(H − 1))`: a squared-exponential kernel over the frame
//! index whose spread grows along the chunk. The goals share a slowly moving target
//! `g_d(t) = lo_d + (hi_d − lo_d)·(½ + A·sin(2πt/P + φ_d))` and differ by per-mode offsets;
//! the modes are what makes consecutive chunks disagree.
//!
//! # Normalised action space
//! Joint units (rad; a gripper's 0–1) put a mode's spread at a few hundredths of a unit,
//! far below the unit scale of the flow's noise, where the posterior mean barely depends on
//! `x_τ` and RTC guidance has little to act on. Like a trained policy, which denoises actions
//! normalised per DoF, the model can denoise in `u_d = (x_d − c_d)/s_d` with `c_d`, `s_d`
//! fixed by the configuration ([`ModelConfig::normaliser`], on when
//! [`ModelConfig::normalise`] is set): the Gaussian components, the velocity field, its
//! vector–Jacobian product and the prefix-conditioned model live in `u`, the committed plan
//! and the prefix are mapped into `u`, and the chunk is mapped back to joint units. The
//! data distribution in joint units is unchanged.

use nalgebra::DMatrix;

use crate::chunk::{Chunk, ChunkRequest, DenoiseMethod, RequestError};
use crate::mixture::{GaussianComponent, MixtureError, TrajectoryMixture};
use crate::sampler::{sample, Guidance, Prior, SampleError};
use seam_controller::config::RobotConfig;

/// A named group of DoFs sharing range and spread (an arm, the torso, a gripper).
#[derive(Clone, Debug, PartialEq)]
pub struct DofGroup {
    /// Group name, e.g. `arm_left`.
    pub name: String,
    /// DoFs in the group.
    pub dof: usize,
    /// Lower end of the position range (units of the joint: rad, or 0..1 for grippers).
    pub lower: f64,
    /// Upper end of the position range.
    pub upper: f64,
    /// Kernel amplitude `a_d` at the end of the chunk, units.
    pub amplitude: f64,
}

/// One mode of the mixture.
#[derive(Clone, Debug, PartialEq)]
pub struct ModeConfig {
    /// Mixture weight (positive, normalised over modes).
    pub weight: f64,
    /// Goal offset per DoF as a fraction of that DoF's range (empty: 0 for all).
    pub goal_offset: Vec<f64>,
}

impl ModeConfig {
    /// The three modes of the default robot for `dof` DoFs: weights 0.5, 0.3 and 0.2, goal
    /// offsets of up to 4 % of each range, spread over DoFs and modes by a fixed sine.
    #[must_use]
    pub fn default_modes(dof: usize) -> Vec<ModeConfig> {
        [0.5, 0.3, 0.2]
            .iter()
            .enumerate()
            .map(|(k, &weight)| ModeConfig {
                weight,
                goal_offset: (0..dof)
                    .map(|d| 0.04 * (1.7 * d as f64 + 2.1 * k as f64 + 0.4).sin())
                    .collect(),
            })
            .collect()
    }
}

/// Configuration of the reference model.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelConfig {
    /// Frames per chunk `H`.
    pub frames: usize,
    /// Frame period `Δ`, µs.
    pub frame_period_us: u64,
    /// DoF groups in order; the DoF index runs through them.
    pub groups: Vec<DofGroup>,
    /// Mixture modes.
    pub modes: Vec<ModeConfig>,
    /// Kernel length scale `ℓ`, frames.
    pub length_scale_frames: f64,
    /// Spread at frame 0 as a fraction `f₀` of the amplitude.
    pub initial_spread: f64,
    /// Relative diagonal jitter `ε` keeping the kernel well conditioned.
    pub jitter: f64,
    /// Time constant `T` of the motion toward the goal, s.
    pub approach_time_s: f64,
    /// Amplitude `A` of the moving target, fraction of the range.
    pub target_sway: f64,
    /// Period `P` of the moving target, s.
    pub target_period_s: f64,
    /// Denoise in the normalised action space of [`ModelConfig::normaliser`] instead of
    /// joint units (the default).
    pub normalise: bool,
}

/// A per-DoF affine map between joint units `x` and the normalised units `u` a model
/// denoises in: `u_d = (x_d − c_d)/s_d`, `x_d = c_d + s_d·u_d`.
///
/// Chunks and plans are frame-major (`dof` values per frame); a trailing partial frame maps
/// DoF by DoF like a whole one.
#[derive(Clone, Debug, PartialEq)]
pub struct ActionNormaliser {
    centre: Vec<f64>,
    scale: Vec<f64>,
}

impl ActionNormaliser {
    /// The map with centres `centre` and scales `scale`, one per DoF; `None` if the lengths
    /// differ, there are no DoFs, a centre is not finite or a scale is not positive and
    /// finite.
    #[must_use]
    pub fn new(centre: Vec<f64>, scale: Vec<f64>) -> Option<Self> {
        let ok = !centre.is_empty()
            && centre.len() == scale.len()
            && centre.iter().all(|c| c.is_finite())
            && scale.iter().all(|s| s.is_finite() && *s > 0.0);
        ok.then_some(ActionNormaliser { centre, scale })
    }

    /// The identity over `dof` DoFs (`c_d = 0`, `s_d = 1`): denoising in joint units.
    #[must_use]
    pub fn identity(dof: usize) -> Self {
        ActionNormaliser {
            centre: vec![0.0; dof],
            scale: vec![1.0; dof],
        }
    }

    /// DoFs per frame.
    #[must_use]
    pub fn dof(&self) -> usize {
        self.centre.len()
    }

    /// `c_d` per DoF, joint units.
    #[must_use]
    pub fn centre(&self) -> &[f64] {
        &self.centre
    }

    /// `s_d` per DoF, joint units per normalised unit.
    #[must_use]
    pub fn scale(&self) -> &[f64] {
        &self.scale
    }

    /// `true` if the map is the identity (the values pass through unchanged).
    #[must_use]
    pub fn is_identity(&self) -> bool {
        self.centre.iter().all(|c| *c == 0.0) && self.scale.iter().all(|s| *s == 1.0)
    }

    /// Frame-major joint-unit values mapped to normalised units.
    #[must_use]
    pub fn to_normalised(&self, x: &[f64]) -> Vec<f64> {
        let mut out = x.to_vec();
        if !self.is_identity() {
            for frame in out.chunks_mut(self.dof().max(1)) {
                for ((v, c), s) in frame.iter_mut().zip(&self.centre).zip(&self.scale) {
                    *v = (*v - c) / s;
                }
            }
        }
        out
    }

    /// Frame-major normalised values mapped back to joint units, in place.
    pub fn to_joint_in_place(&self, u: &mut [f64]) {
        if self.is_identity() {
            return;
        }
        for frame in u.chunks_mut(self.dof().max(1)) {
            for ((v, c), s) in frame.iter_mut().zip(&self.centre).zip(&self.scale) {
                *v = c + s * *v;
            }
        }
    }

    /// Frame-major normalised values mapped back to joint units.
    #[must_use]
    pub fn to_joint(&self, u: &[f64]) -> Vec<f64> {
        let mut out = u.to_vec();
        self.to_joint_in_place(&mut out);
        out
    }

    /// Per-DoF temporal covariances (joint units²) in normalised units: `Σ_d/s_d²`.
    #[must_use]
    pub fn covariances(&self, cov: &[DMatrix<f64>]) -> Vec<DMatrix<f64>> {
        cov.iter()
            .zip(&self.scale)
            .map(|(c, s)| c / (s * s))
            .collect()
    }
}

/// Why a [`ModelConfig`] is unusable.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ConfigError {
    /// No frames, no DoFs or no modes.
    #[error("model has no frames, DoFs or modes")]
    Empty,
    /// A range is empty or not finite, or an amplitude is not positive.
    #[error("DoF group with a bad range or amplitude")]
    Group,
    /// A mode's weight is not positive or its offsets do not match the DoF count.
    #[error("mode with a bad weight or offset count")]
    Mode,
    /// A kernel, timing or target parameter is out of range.
    #[error("kernel, timing or target parameter out of range")]
    Parameter,
    /// The mixture could not be built.
    #[error("mixture: {0}")]
    Mixture(MixtureError),
}

impl ModelConfig {
    /// The model of [`RobotConfig::bimanual`], seam's default robot: see
    /// [`ModelConfig::for_robot`].
    #[must_use]
    pub fn default_robot() -> Self {
        ModelConfig::for_robot(&RobotConfig::bimanual())
    }

    /// The reference model for `robot`: one DoF group per joint, with the joint's position
    /// range in its own unit (so the model's goals and samples lie within its limits), a
    /// kernel amplitude of 1.5 % of the range, the robot's H and frame period, three modes,
    /// and the motion parameters below.
    #[must_use]
    pub fn for_robot(robot: &RobotConfig) -> Self {
        let groups: Vec<DofGroup> = robot
            .joints()
            .map(|j| {
                let l = j.joint.limits;
                DofGroup {
                    name: j.joint.name.as_str().to_owned(),
                    dof: 1,
                    lower: l.min,
                    upper: l.max,
                    amplitude: 0.015 * (l.max - l.min),
                }
            })
            .collect();
        let modes = ModeConfig::default_modes(groups.len());
        ModelConfig {
            frames: robot.h,
            frame_period_us: robot.frame_period_us(),
            groups,
            modes,
            length_scale_frames: 4.0,
            initial_spread: 0.25,
            jitter: 1e-4,
            approach_time_s: 1.5,
            target_sway: 0.3,
            target_period_s: 12.0,
            normalise: true,
        }
    }

    /// Total DoF count.
    #[must_use]
    pub fn dof(&self) -> usize {
        self.groups.iter().map(|g| g.dof).sum()
    }

    /// `(lower, upper)` of every DoF in order.
    #[must_use]
    pub fn ranges(&self) -> Vec<(f64, f64)> {
        self.groups
            .iter()
            .flat_map(|g| core::iter::repeat_n((g.lower, g.upper), g.dof))
            .collect()
    }

    /// Group index of every DoF in order.
    #[must_use]
    pub fn group_of_dof(&self) -> Vec<usize> {
        self.groups
            .iter()
            .enumerate()
            .flat_map(|(i, g)| core::iter::repeat_n(i, g.dof))
            .collect()
    }

    fn validate(&self) -> Result<(), ConfigError> {
        let dof = self.dof();
        if self.frames == 0 || dof == 0 || self.modes.is_empty() {
            return Err(ConfigError::Empty);
        }
        for g in &self.groups {
            let range_ok = g.lower.is_finite() && g.upper.is_finite() && g.lower < g.upper;
            let amplitude_ok = g.amplitude.is_finite() && g.amplitude > 0.0;
            if !(range_ok && amplitude_ok) {
                return Err(ConfigError::Group);
            }
        }
        for m in &self.modes {
            if !(m.weight.is_finite() && m.weight > 0.0)
                || !(m.goal_offset.is_empty() || m.goal_offset.len() == dof)
                || m.goal_offset.iter().any(|o| !o.is_finite())
            {
                return Err(ConfigError::Mode);
            }
        }
        let positive = |x: f64| x.is_finite() && x > 0.0;
        if !(positive(self.length_scale_frames)
            && positive(self.initial_spread)
            && self.initial_spread <= 1.0
            && positive(self.jitter)
            && positive(self.approach_time_s)
            && self.target_sway.is_finite()
            && positive(self.target_period_s)
            && self.frame_period_us > 0)
        {
            return Err(ConfigError::Parameter);
        }
        Ok(())
    }

    /// The normalised action space the model denoises in when [`ModelConfig::normalise`] is
    /// set (the identity otherwise).
    ///
    /// - `c_d`: the centre of the DoF's range. The centre only shifts the means, and the flow
    ///   and its Euler steps carry a common shift exactly; the range is the choice that does
    ///   not depend on the observation.
    /// - `s_d`: the mixture's standard deviation in that DoF, root mean square over the
    ///   frames, `s_d² = (1/H)·Σ_j (Σ_d(j, j) + R_d²·r(j)²·Var_k(o_k,d))`: the kernel's own
    ///   spread plus the spread of the modes' means, whose goals differ by `R_d·o_k,d`
    ///   (range `R_d`, goal offsets `o_k,d` weighted by the mode weights) and are approached
    ///   along `r(j) = 1 − exp(−j·Δ/T)`. With it the data fill about one unit in every DoF,
    ///   the scale of the noise, as per-DoF mean/std normalisation does for a trained policy;
    ///   unlike a range-based scale it measures what a chunk is uncertain about, which is
    ///   what the guidance acts on. The mixture's spread does not depend on the observation
    ///   (goals clamped to the range aside), so `s_d` is fixed by the configuration and costs
    ///   `O(H·(DoF + modes))` once.
    ///
    /// # Errors
    /// [`ConfigError`] for an unusable configuration.
    pub fn normaliser(&self) -> Result<ActionNormaliser, ConfigError> {
        self.validate()?;
        let dof = self.dof();
        if !self.normalise {
            return Ok(ActionNormaliser::identity(dof));
        }
        let total: f64 = self.modes.iter().map(|m| m.weight).sum();
        let h = self.frames;
        let span = (h.max(2) - 1) as f64;
        let dt = self.frame_period_us as f64 * 1e-6;
        let f0 = self.initial_spread;
        let amplitudes = self
            .groups
            .iter()
            .flat_map(|g| core::iter::repeat_n(g.amplitude, g.dof));
        let (centre, scale): (Vec<f64>, Vec<f64>) = self
            .ranges()
            .into_iter()
            .zip(amplitudes)
            .enumerate()
            .map(|(d, ((lo, hi), a))| {
                let offset = |m: &ModeConfig| m.goal_offset.get(d).copied().unwrap_or(0.0);
                let mean: f64 =
                    self.modes.iter().map(|m| m.weight * offset(m)).sum::<f64>() / total;
                let var_off = self
                    .modes
                    .iter()
                    .map(|m| m.weight * (offset(m) - mean).powi(2))
                    .sum::<f64>()
                    / total;
                let range = hi - lo;
                let sum: f64 = (0..h)
                    .map(|j| {
                        let sigma = a * (f0 + (1.0 - f0) * j as f64 / span);
                        let ramp = 1.0 - (-(j as f64) * dt / self.approach_time_s).exp();
                        sigma * sigma * (1.0 + self.jitter) + range * range * ramp * ramp * var_off
                    })
                    .sum();
                (0.5 * (lo + hi), (sum / h as f64).sqrt())
            })
            .unzip();
        ActionNormaliser::new(centre, scale).ok_or(ConfigError::Parameter)
    }

    /// The temporal covariance of one DoF with kernel amplitude `amplitude`.
    fn covariance(&self, amplitude: f64) -> DMatrix<f64> {
        let h = self.frames;
        let span = (h.max(2) - 1) as f64;
        let sigma = |j: usize| {
            amplitude * (self.initial_spread + (1.0 - self.initial_spread) * j as f64 / span)
        };
        let ell = self.length_scale_frames;
        DMatrix::from_fn(h, h, |i, j| {
            let d = i as f64 - j as f64;
            let k = (-0.5 * d * d / (ell * ell)).exp() + if i == j { self.jitter } else { 0.0 };
            sigma(i) * sigma(j) * k
        })
    }

    /// Mean trajectory of every mode for the observation `(state, t_obs_us)`.
    fn means(&self, state: &[f64], t_obs_us: u64) -> Vec<Vec<f64>> {
        let dof = self.dof();
        let ranges = self.ranges();
        let t = t_obs_us as f64 * 1e-6;
        let dt = self.frame_period_us as f64 * 1e-6;
        let omega = core::f64::consts::TAU / self.target_period_s;
        self.modes
            .iter()
            .map(|m| {
                let goals: Vec<f64> = ranges
                    .iter()
                    .enumerate()
                    .map(|(d, &(lo, hi))| {
                        let phase = 1.3 * d as f64;
                        let off = m.goal_offset.get(d).copied().unwrap_or(0.0);
                        let frac = 0.5 + self.target_sway * (omega * t + phase).sin() + off;
                        lo + (hi - lo) * frac.clamp(0.0, 1.0)
                    })
                    .collect();
                let mut mean = vec![0.0; self.frames * dof];
                for (j, frame) in mean.chunks_mut(dof).enumerate() {
                    let ramp = 1.0 - (-(j as f64) * dt / self.approach_time_s).exp();
                    for ((o, q), g) in frame.iter_mut().zip(state).zip(&goals) {
                        *o = q + (g - q) * ramp;
                    }
                }
                mean
            })
            .collect()
    }
}

/// Why a request could not be answered.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum RespondError {
    /// The request is malformed for this policy.
    #[error("request: {0}")]
    Request(RequestError),
    /// Conditioning the model on the prefix failed.
    #[error("model: {0}")]
    Mixture(MixtureError),
    /// The sampler failed.
    #[error("sampler: {0}")]
    Sample(SampleError),
}

impl From<RequestError> for RespondError {
    fn from(e: RequestError) -> Self {
        RespondError::Request(e)
    }
}

impl From<MixtureError> for RespondError {
    fn from(e: MixtureError) -> Self {
        RespondError::Mixture(e)
    }
}

impl From<SampleError> for RespondError {
    fn from(e: SampleError) -> Self {
        RespondError::Sample(e)
    }
}

/// The reference policy: the mixture of [`ModelConfig`] sampled with a flow-matching Euler
/// sampler, applying the request's [`DenoiseMethod`], in the normalised action space of
/// [`ModelConfig::normaliser`].
#[derive(Clone, Debug)]
pub struct ReferencePolicy {
    config: ModelConfig,
    steps: usize,
    /// The mixture with all means zero, joint units: covariances decomposed once.
    template: TrajectoryMixture,
    /// The same in normalised units.
    normalised: TrajectoryMixture,
    norm: ActionNormaliser,
}

impl ReferencePolicy {
    /// A policy sampling with `steps` Euler steps.
    ///
    /// # Errors
    /// [`ConfigError`] for an unusable configuration or `steps == 0`.
    pub fn new(config: ModelConfig, steps: usize) -> Result<Self, ConfigError> {
        let norm = config.normaliser()?;
        if steps == 0 {
            return Err(ConfigError::Parameter);
        }
        let dof = config.dof();
        let cov: Vec<DMatrix<f64>> = config
            .groups
            .iter()
            .flat_map(|g| core::iter::repeat_n(g.amplitude, g.dof))
            .map(|a| config.covariance(a))
            .collect();
        let build = |cov: &[DMatrix<f64>]| {
            let components: Vec<GaussianComponent> = config
                .modes
                .iter()
                .map(|m| GaussianComponent {
                    weight: m.weight,
                    mean: vec![0.0; config.frames * dof],
                    cov: cov.to_vec(),
                })
                .collect();
            TrajectoryMixture::new(config.frames, dof, &components).map_err(ConfigError::Mixture)
        };
        let template = build(&cov)?;
        let normalised = if norm.is_identity() {
            template.clone()
        } else {
            build(&norm.covariances(&cov))?
        };
        Ok(ReferencePolicy {
            config,
            steps,
            template,
            normalised,
            norm,
        })
    }

    /// The configuration.
    #[must_use]
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// Euler steps per chunk.
    #[must_use]
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// The map between joint units and the units the model denoises in.
    #[must_use]
    pub fn normaliser(&self) -> &ActionNormaliser {
        &self.norm
    }

    fn means(&self, state: &[f64], t_obs_us: u64) -> Result<Vec<Vec<f64>>, RespondError> {
        if state.len() != self.config.dof() {
            return Err(RequestError::StateLength.into());
        }
        if state.iter().any(|s| !s.is_finite()) {
            return Err(RequestError::NonFinite.into());
        }
        Ok(self.config.means(state, t_obs_us))
    }

    /// The data distribution over chunks for the observation `(state, t_obs_us)`, joint
    /// units.
    ///
    /// # Errors
    /// [`RespondError::Request`] if `state` has the wrong length or is not finite.
    pub fn mixture(&self, state: &[f64], t_obs_us: u64) -> Result<TrajectoryMixture, RespondError> {
        Ok(self.template.with_means(&self.means(state, t_obs_us)?)?)
    }

    /// The same distribution in the normalised units of [`ReferencePolicy::normaliser`]:
    /// the model the sampler integrates.
    ///
    /// # Errors
    /// As [`ReferencePolicy::mixture`].
    pub fn normalised_mixture(
        &self,
        state: &[f64],
        t_obs_us: u64,
    ) -> Result<TrajectoryMixture, RespondError> {
        let means: Vec<Vec<f64>> = self
            .means(state, t_obs_us)?
            .iter()
            .map(|m| self.norm.to_normalised(m))
            .collect();
        Ok(self.normalised.with_means(&means)?)
    }

    /// Answers `req` with one chunk drawn with noise seed `seed`.
    ///
    /// - `None`: plain sampling.
    /// - `Simple`, `Infer`: guidance toward `req.prefix` weighted by `req.weights`.
    /// - `Train`: frames `[0, p)` with `p = min(d_est, prefix frames)` are the prefix itself;
    ///   the rest is sampled from the mixture conditioned on them.
    ///
    /// All in normalised units; the plan comes in and the chunk goes out in joint units.
    ///
    /// # Errors
    /// See [`RespondError`].
    pub fn respond(&self, req: &ChunkRequest, seed: u64) -> Result<Chunk, RespondError> {
        let h = self.config.frames;
        let dof = self.config.dof();
        req.validate(h, dof)?;
        let model = self.normalised_mixture(&req.state, req.t_obs_us)?;
        let frames = sample_method(&model, &self.norm, req, self.steps, seed, false)?;
        Ok(Chunk {
            t_obs_us: req.t_obs_us,
            h,
            dof,
            frames,
            diverged: false,
            clearance_m: None,
        })
    }
}

/// Draws the chunk `req` asks for from `model`, a mixture over chunks in the normalised
/// units of `norm`, with `steps` Euler steps and noise seed `seed`: the prefix is mapped
/// into those units for the guidance and the conditioning, and the chunk (joint units) is
/// mapped back. `Train`'s fixed frames are the prefix itself, bit for bit. A `diverged`
/// plan is ignored: the chunk is sampled plainly (as `Async` would, with the same noise).
pub(crate) fn sample_method(
    model: &TrajectoryMixture,
    norm: &ActionNormaliser,
    req: &ChunkRequest,
    steps: usize,
    seed: u64,
    diverged: bool,
) -> Result<Vec<f64>, RespondError> {
    let h = model.frames();
    let dof = model.dof();
    let plan = norm.to_normalised(&req.prefix);
    let prior = Prior {
        plan: &plan,
        weights: &req.weights,
        dof,
    };
    let method = if diverged {
        DenoiseMethod::None
    } else {
        req.method
    };
    let mut frames = match method {
        DenoiseMethod::None => sample(model, steps, &Guidance::None, seed)?,
        DenoiseMethod::Simple => sample(model, steps, &Guidance::Simple(prior), seed)?,
        DenoiseMethod::Infer { beta } => {
            sample(model, steps, &Guidance::Infer { prior, beta }, seed)?
        }
        DenoiseMethod::Train => {
            // The delay region: frames [0, p) are the prefix itself.
            let p = req.d_est.min(req.prefix_frames()).min(h);
            let mut out = req.prefix.get(..p * dof).unwrap_or(&[]).to_vec();
            if p < h {
                let fixed = plan.get(..p * dof).unwrap_or(&[]);
                let cond = model.condition_on_prefix(fixed, p)?;
                out.extend(norm.to_joint(&sample(&cond, steps, &Guidance::None, seed)?));
            }
            return Ok(out);
        }
    };
    norm.to_joint_in_place(&mut frames);
    Ok(frames)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::denoiser::Denoiser;
    use crate::weights::Schedule;

    fn policy() -> ReferencePolicy {
        ReferencePolicy::new(ModelConfig::default_robot(), 10).unwrap()
    }

    fn state(dof: usize) -> Vec<f64> {
        (0..dof)
            .map(|d| 0.1 * (d as f64 * 0.9).sin() + 0.3)
            .collect()
    }

    /// A request with no committed plan (`d_est` 8, `s` 4, `H` 24, method `none`).
    fn unplanned(request_id: u32, t_obs_us: u64, state: Vec<f64>) -> ChunkRequest {
        ChunkRequest {
            request_id,
            t_obs_us,
            state,
            d_est: 8,
            s: 4,
            h: 24,
            prefix: Vec::new(),
            weights: Vec::new(),
            method: DenoiseMethod::None,
        }
    }

    /// A request whose prefix is the previous chunk's frames `[s, H)`: the overlap.
    fn request(p: &ReferencePolicy, method: DenoiseMethod) -> ChunkRequest {
        let dof = p.config().dof();
        let prev = unplanned(1, 0, state(dof));
        let chunk = p.respond(&prev, 99).unwrap();
        let prefix = chunk.frames[4 * dof..24 * dof].to_vec();
        ChunkRequest {
            request_id: 2,
            t_obs_us: 400_000,
            state: chunk.frame(4).unwrap().to_vec(),
            prefix,
            weights: crate::weights::weights(method.default_schedule(), 24, 4, 8),
            method,
            ..prev
        }
    }

    #[test]
    fn default_robot_shape() {
        let c = ModelConfig::default_robot();
        assert_eq!(c.dof(), 20);
        assert_eq!(c.frames, 24);
        assert_eq!(c.group_of_dof()[14], 14);
        // The gripper in the robot's own unit, percent open.
        assert_eq!(c.ranges()[19], (0.0, 100.0));
        let p = policy();
        let m = p.mixture(&state(20), 0).unwrap();
        assert_eq!(m.dim(), 480);
        // Frame 0 of every mode is the observed state.
        let mean = m.component_mean(1).unwrap();
        assert_eq!(&mean[..20], &state(20)[..]);
    }

    #[test]
    fn train_matches_prefix_in_delay_region() {
        let p = policy();
        let req = request(&p, DenoiseMethod::Train);
        let chunk = p.respond(&req, 5).unwrap();
        assert!(chunk.is_well_formed());
        assert_eq!(&chunk.frames[..8 * 20], &req.prefix[..8 * 20]);
        // The remainder continues smoothly from the prefix: the second difference across
        // the seam is as small as inside a smooth trajectory, not a step.
        let second = |c: &Chunk, j: usize, d: usize| {
            c.get(j + 1, d).unwrap() - 2.0 * c.get(j, d).unwrap() + c.get(j - 1, d).unwrap()
        };
        for (d, (lo, hi)) in p.config().ranges().into_iter().enumerate() {
            let seam = second(&chunk, 7, d).abs();
            assert!(
                seam < 0.004 * (hi - lo),
                "dof {d}: second difference {seam}"
            );
        }
    }

    #[test]
    fn simple_matches_prefix_in_delay_region() {
        let p = policy();
        let req = request(&p, DenoiseMethod::Simple);
        assert_eq!(req.weights[7], 1.0);
        let chunk = p.respond(&req, 5).unwrap();
        for (i, (a, b)) in chunk.frames[..8 * 20].iter().zip(&req.prefix).enumerate() {
            assert!((a - b).abs() < 1e-6, "index {i}: {a} vs {b}");
        }
    }

    #[test]
    fn infer_with_zero_beta_equals_none() {
        let p = policy();
        let none = p.respond(&request(&p, DenoiseMethod::None), 3).unwrap();
        let zero = p
            .respond(&request(&p, DenoiseMethod::Infer { beta: 0.0 }), 3)
            .unwrap();
        assert_eq!(none.frames, zero.frames);
        let tiny = p
            .respond(&request(&p, DenoiseMethod::Infer { beta: 1e-9 }), 3)
            .unwrap();
        for (a, b) in none.frames.iter().zip(&tiny.frames) {
            assert!((a - b).abs() < 1e-9 * a.abs().max(1.0), "{a} vs {b}");
        }
    }

    #[test]
    fn methods_pull_toward_the_committed_plan() {
        let p = policy();
        let dist = |c: &Chunk, req: &ChunkRequest| -> f64 {
            c.frames[..8 * 20]
                .iter()
                .zip(&req.prefix)
                .map(|(a, b)| (a - b).abs())
                .sum::<f64>()
                / 160.0
        };
        let mut none = 0.0;
        let mut infer = 0.0;
        for seed in 0..4 {
            let rn = request(&p, DenoiseMethod::None);
            none += dist(&p.respond(&rn, seed).unwrap(), &rn);
            let ri = request(&p, DenoiseMethod::INFER);
            infer += dist(&p.respond(&ri, seed).unwrap(), &ri);
        }
        assert!(infer < 0.9 * none, "infer {infer} none {none}");
    }

    #[test]
    fn deterministic_per_seed() {
        let p = policy();
        for method in DenoiseMethod::ALL {
            let req = request(&p, method);
            let a = p.respond(&req, 42).unwrap();
            let b = p.respond(&req, 42).unwrap();
            let c = p.respond(&req, 43).unwrap();
            let bits = |c: &Chunk| c.frames.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&a), bits(&b), "{method:?}");
            assert_ne!(bits(&a), bits(&c), "{method:?}");
        }
    }

    #[test]
    fn empty_prefix_train_is_unconditional() {
        let p = policy();
        let mut req = request(&p, DenoiseMethod::Train);
        req.prefix.clear();
        req.weights = crate::weights::weights(Schedule::Step, 24, 4, 8);
        let t = p.respond(&req, 8).unwrap();
        req.method = DenoiseMethod::None;
        let n = p.respond(&req, 8).unwrap();
        assert_eq!(t, n);
    }

    #[test]
    fn rejects_bad_requests_and_configs() {
        let p = policy();
        let mut req = request(&p, DenoiseMethod::Simple);
        req.state.pop();
        assert_eq!(
            p.respond(&req, 0),
            Err(RespondError::Request(RequestError::StateLength))
        );
        let mut cfg = ModelConfig::default_robot();
        cfg.groups[0].upper = -3.0;
        assert_eq!(
            ReferencePolicy::new(cfg, 10).unwrap_err(),
            ConfigError::Group
        );
        let mut cfg = ModelConfig::default_robot();
        cfg.modes[0].goal_offset.pop();
        assert_eq!(
            ReferencePolicy::new(cfg, 10).unwrap_err(),
            ConfigError::Mode
        );
        assert_eq!(
            ReferencePolicy::new(ModelConfig::default_robot(), 0).unwrap_err(),
            ConfigError::Parameter
        );
    }

    #[test]
    fn normaliser_round_trips() {
        let c = ModelConfig::default_robot();
        let n = c.normaliser().unwrap();
        assert_eq!(n.dof(), 20);
        assert!(!n.is_identity());
        // Centre of the range; the scale a positive fraction of it.
        for (d, (lo, hi)) in c.ranges().into_iter().enumerate() {
            assert_eq!(n.centre()[d], 0.5 * (lo + hi));
            assert!(n.scale()[d] > 0.0 && n.scale()[d] < hi - lo, "dof {d}");
        }
        // Two and a half frames of arbitrary values: x → u → x within rounding.
        let x: Vec<f64> = (0..50).map(|i| 2.0 * (i as f64 * 0.77).sin()).collect();
        let u = n.to_normalised(&x);
        assert_eq!(u.len(), 50);
        for (i, (a, b)) in x.iter().zip(&u).enumerate() {
            let d = i % 20;
            assert!(
                (b - (a - n.centre()[d]) / n.scale()[d]).abs() < 1e-12,
                "index {i}"
            );
        }
        let back = n.to_joint(&u);
        for (i, (a, b)) in x.iter().zip(&back).enumerate() {
            assert!((a - b).abs() < 1e-12, "index {i}: {a} vs {b}");
        }
        // u → x → u too, and the centre and centre + scale land on 0 and 1.
        let again = n.to_normalised(&n.to_joint(&x));
        for (a, b) in x.iter().zip(&again) {
            assert!((a - b).abs() < 1e-9 * a.abs().max(1.0), "{a} vs {b}");
        }
        let ones: Vec<f64> = n
            .centre()
            .iter()
            .zip(n.scale())
            .map(|(c, s)| c + s)
            .collect();
        for v in n.to_normalised(&ones) {
            assert!((v - 1.0).abs() < 1e-12, "{v}");
        }
        // Covariances scale by 1/s².
        let cov = vec![DMatrix::from_element(2, 2, 0.5); 20];
        let cu = n.covariances(&cov);
        assert!((cu[3][(1, 0)] * n.scale()[3].powi(2) - 0.5).abs() < 1e-12);
        // Off: the identity, bit for bit.
        let off = ModelConfig {
            normalise: false,
            ..c
        };
        let id = off.normaliser().unwrap();
        assert!(id.is_identity());
        assert_eq!(id.to_normalised(&x), x);
        assert_eq!(id.to_joint(&x), x);
        assert_eq!(ActionNormaliser::new(vec![0.0], vec![0.0]), None);
        assert_eq!(ActionNormaliser::new(vec![0.0, 1.0], vec![1.0]), None);
        assert_eq!(ActionNormaliser::new(vec![f64::NAN], vec![1.0]), None);
    }

    #[test]
    fn normalised_mixture_has_unit_spread() {
        // s_d is the mixture's standard deviation in DoF d, root mean square over the frames:
        // in normalised units the per-DoF variance averaged over frames is 1.
        let p = policy();
        let obs = state(20);
        for t_obs_us in [0, 3_700_000] {
            let m = p.normalised_mixture(&obs, t_obs_us).unwrap();
            let cov = m.covariance();
            for d in 0..20 {
                let var = (0..24).map(|j| cov[(j * 20 + d, j * 20 + d)]).sum::<f64>() / 24.0;
                assert!((var - 1.0).abs() < 1e-9, "dof {d}: {var}");
            }
            // It is the joint-unit mixture under the affine map.
            let x = p.mixture(&obs, t_obs_us).unwrap();
            let n = p.normaliser();
            let mean = n.to_joint(&m.mean());
            for (a, b) in mean.iter().zip(x.mean()) {
                assert!((a - b).abs() < 1e-12, "{a} vs {b}");
            }
            let xc = x.covariance();
            for i in (0..480).step_by(37) {
                for j in (0..480).step_by(29) {
                    let s = n.scale()[i % 20] * n.scale()[j % 20];
                    assert!((cov[(i, j)] * s - xc[(i, j)]).abs() < 1e-12);
                }
            }
        }
    }

    #[test]
    fn sampled_chunks_reproduce_the_mixture_in_joint_units() {
        // Chunks drawn through the normalised space, mapped back: their mean and covariance
        // over a few DoFs (arm, torso, head, gripper) and frames match the joint-unit mixture
        // (4 σ of the sample mean plus 5 % of σ for Euler's bias; covariance within 15 % of
        // √(σᵢ²σⱼ²), as the mixture's own sampling test; 100 Euler steps, whose shrinkage of
        // a normalised kernel's variance is about 5 %, worst in its narrowest directions).
        let p = ReferencePolicy::new(ModelConfig::default_robot(), 100).unwrap();
        let obs = state(20);
        let m = p.mixture(&obs, 2_000_000).unwrap();
        let idx: Vec<usize> = [3usize, 12, 23]
            .iter()
            .flat_map(|&j| [0usize, 9, 15, 16, 19].map(|d| j * 20 + d))
            .collect();
        let want_mean = m.mean();
        let want_cov = m.covariance();
        let samples = 600;
        let n = idx.len();
        let mut sum = vec![0.0; n];
        let mut outer = DMatrix::<f64>::zeros(n, n);
        for seed in 0..samples {
            let c = p
                .respond(&unplanned(0, 2_000_000, obs.clone()), seed)
                .unwrap();
            let v: Vec<f64> = idx.iter().map(|&i| c.frames[i]).collect();
            for (a, b) in sum.iter_mut().zip(&v) {
                *a += b;
            }
            for a in 0..n {
                for b in 0..n {
                    outer[(a, b)] += v[a] * v[b];
                }
            }
        }
        let k = samples as f64;
        let mean: Vec<f64> = sum.iter().map(|s| s / k).collect();
        for a in 0..n {
            let ia = idx[a];
            let sd = want_cov[(ia, ia)].sqrt();
            assert!(
                (mean[a] - want_mean[ia]).abs() < 4.0 * sd / k.sqrt() + 0.05 * sd,
                "mean {ia}: {} vs {} (sd {sd})",
                mean[a],
                want_mean[ia]
            );
            for b in 0..n {
                let ib = idx[b];
                let got = outer[(a, b)] / k - mean[a] * mean[b];
                let tol = 0.15 * (want_cov[(ia, ia)] * want_cov[(ib, ib)]).sqrt();
                assert!(
                    (got - want_cov[(ia, ib)]).abs() < tol,
                    "cov {ia},{ib}: {got} vs {}",
                    want_cov[(ia, ib)]
                );
            }
        }
    }

    #[test]
    fn normalisation_off_denoises_in_joint_units() {
        // Off, the sampler integrates the joint-unit mixture itself: `respond` is `sample` on
        // `mixture`, bit for bit; on, the same seed gives a different draw.
        let cfg = ModelConfig {
            normalise: false,
            ..ModelConfig::default_robot()
        };
        let raw = ReferencePolicy::new(cfg, 10).unwrap();
        let req = request(&raw, DenoiseMethod::None);
        let m = raw.mixture(&req.state, req.t_obs_us).unwrap();
        let want = sample(&m, 10, &Guidance::None, 7).unwrap();
        assert_eq!(raw.respond(&req, 7).unwrap().frames, want);
        assert_ne!(policy().respond(&req, 7).unwrap().frames, want);
    }

    #[test]
    fn normalisation_strengthens_infer_guidance() {
        // The point of the normalised space: RTC guidance acts on a model whose spread is
        // near the noise scale, so `infer` lands much closer to the committed plan over the
        // delay region than in joint units.
        let raw = ReferencePolicy::new(
            ModelConfig {
                normalise: false,
                ..ModelConfig::default_robot()
            },
            10,
        )
        .unwrap();
        let norm = policy();
        let dist = |p: &ReferencePolicy, method| {
            let req = request(p, method);
            (0..4)
                .map(|seed| {
                    p.respond(&req, seed).unwrap().frames[..8 * 20]
                        .iter()
                        .zip(&req.prefix)
                        .map(|(a, b)| (a - b).abs())
                        .sum::<f64>()
                })
                .sum::<f64>()
        };
        let (raw_none, raw_infer) = (
            dist(&raw, DenoiseMethod::None),
            dist(&raw, DenoiseMethod::INFER),
        );
        let (norm_none, norm_infer) = (
            dist(&norm, DenoiseMethod::None),
            dist(&norm, DenoiseMethod::INFER),
        );
        // Measured: infer/none 0.34 in joint units, 0.13 normalised.
        assert!(
            norm_infer / norm_none < 0.5 * raw_infer / raw_none,
            "joint units {raw_infer}/{raw_none}, normalised {norm_infer}/{norm_none}"
        );
    }
}
