//! The exact flow-matching model of a Gaussian mixture over trajectories (docs/design.md §6).
//!
//! Chunks are `frames × dof`, flattened frame-major. Each component is Gaussian with a
//! block-diagonal covariance: the DoFs are independent, each with a `frames × frames` temporal
//! covariance `Σ_d`. For a component `(μ, Σ)` and flow time `τ`,
//!
//! - `x_τ ~ N(τμ, C)` with `C = τ²Σ + (1 − τ)²I`,
//! - `E[x₁ | x_τ] = μ + τΣC⁻¹(x_τ − τμ)`,
//! - `v = (E[x₁ | x_τ] − x_τ)/(1 − τ) = μ + (τΣ − (1 − τ)I)C⁻¹(x_τ − τμ)`.
//!
//! The last form has no division by `1 − τ`, so `v` is exact up to and including `τ = 1`.
//! Every `Σ_d = QΛQᵀ` is diagonalised once at construction (nalgebra's symmetric eigensolver;
//! prefix conditioning uses its Cholesky); at any `τ`, `C` shares the eigenvectors, so an
//! evaluation costs two or three `frames × frames` matrix–vector products per block, and
//! blocks equal element for element (same kernel on several DoFs or modes) are stored once.
//! The mixture weighs components by their responsibilities for `x_τ`, computed in log space.

use std::sync::Arc;

use nalgebra::{Cholesky, DMatrix, DVector, Dyn, SymmetricEigen};

use crate::denoiser::{DenoiseError, Denoiser};
use crate::noise::{fill_standard_normal, rng_for};

/// Smallest eigenvalue a covariance block keeps (units²), so that `C` stays invertible at
/// `τ = 1`.
const LAMBDA_FLOOR: f64 = 1e-12;

/// One Gaussian component as given by the caller.
#[derive(Clone, Debug, PartialEq)]
pub struct GaussianComponent {
    /// Mixture weight (positive; the weights are normalised).
    pub weight: f64,
    /// Mean trajectory, `frames·dof` values, frame-major.
    pub mean: Vec<f64>,
    /// Temporal covariance per DoF, `dof` symmetric positive definite `frames × frames`
    /// matrices.
    pub cov: Vec<DMatrix<f64>>,
}

/// Why a mixture could not be built or conditioned.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum MixtureError {
    /// No components, or zero frames or DoFs.
    #[error("mixture has no components, frames or DoFs")]
    Empty,
    /// A mean, covariance or prefix has the wrong size.
    #[error("mean, covariance or prefix has the wrong size")]
    Shape,
    /// A weight is not positive and finite.
    #[error("component weight not positive and finite")]
    Weight,
    /// A covariance block is not symmetric positive definite.
    #[error("covariance block not positive definite")]
    NotPositiveDefinite,
    /// A mean, covariance or prefix value is not finite.
    #[error("non-finite mean, covariance or prefix value")]
    NonFinite,
    /// The prefix covers every frame, so nothing is left to sample.
    #[error("prefix covers every frame")]
    NothingLeft,
}

/// A temporal covariance block with its eigendecomposition.
#[derive(Clone, Debug)]
struct CovBlock {
    /// The (symmetrised) covariance.
    cov: DMatrix<f64>,
    /// Eigenvectors, column-major `n × n` (column `i` at `q[i·n..(i+1)·n]`).
    q: Vec<f64>,
    /// Eigenvalues, floored at [`LAMBDA_FLOOR`].
    lambda: Vec<f64>,
}

impl CovBlock {
    fn new(cov: DMatrix<f64>) -> Result<Self, MixtureError> {
        if !cov.is_square() {
            return Err(MixtureError::Shape);
        }
        if cov.iter().any(|c| !c.is_finite()) {
            return Err(MixtureError::NonFinite);
        }
        let scale = cov.diagonal().amax().max(1.0);
        let asym = (&cov - cov.transpose()).amax();
        if asym > 1e-9 * scale {
            return Err(MixtureError::NotPositiveDefinite);
        }
        let sym = (&cov + cov.transpose()) * 0.5;
        let eig = SymmetricEigen::new(sym.clone());
        if eig.eigenvalues.iter().any(|&l| l < -1e-9 * scale) {
            return Err(MixtureError::NotPositiveDefinite);
        }
        Ok(CovBlock {
            cov: sym,
            q: eig.eigenvectors.as_slice().to_vec(),
            lambda: eig
                .eigenvalues
                .iter()
                .map(|l| l.max(LAMBDA_FLOOR))
                .collect(),
        })
    }

    fn n(&self) -> usize {
        self.lambda.len()
    }

    /// `out = Qᵀ·r`.
    fn qt_mul(&self, r: &[f64], out: &mut [f64]) {
        let n = self.n();
        for (o, col) in out.iter_mut().zip(self.q.chunks_exact(n)) {
            *o = col.iter().zip(r).map(|(a, b)| a * b).sum();
        }
    }

    /// `out += Q·s`.
    fn q_mul_add(&self, s: &[f64], out: &mut [f64]) {
        let n = self.n();
        for (si, col) in s.iter().zip(self.q.chunks_exact(n)) {
            for (o, c) in out.iter_mut().zip(col) {
                *o += si * c;
            }
        }
    }
}

/// Keeps one copy of equal covariance blocks, keyed by the matrix as given.
#[derive(Default)]
struct BlockCache {
    blocks: Vec<(DMatrix<f64>, Arc<CovBlock>)>,
}

impl BlockCache {
    fn get(&mut self, cov: &DMatrix<f64>) -> Result<Arc<CovBlock>, MixtureError> {
        if let Some((_, b)) = self.blocks.iter().find(|(k, _)| k == cov) {
            return Ok(Arc::clone(b));
        }
        let b = Arc::new(CovBlock::new(cov.clone())?);
        self.blocks.push((cov.clone(), Arc::clone(&b)));
        Ok(b)
    }
}

/// One component: log weight, mean per DoF, covariance block per DoF.
#[derive(Clone, Debug)]
struct Component {
    log_weight: f64,
    /// Per DoF, `frames` values.
    mean: Vec<Vec<f64>>,
    /// Per DoF.
    cov: Vec<Arc<CovBlock>>,
}

/// An exact flow-matching model whose data distribution is a Gaussian mixture over
/// `frames × dof` trajectories with per-DoF temporal covariances.
#[derive(Clone, Debug)]
pub struct TrajectoryMixture {
    frames: usize,
    dof: usize,
    components: Vec<Component>,
}

/// Per-component quantities at one `(x_τ, τ)`.
struct Posterior {
    /// Responsibilities, summing to 1.
    resp: Vec<f64>,
    /// `z = Qᵀ(x_d − τμ_d)`, flat: component `k`, DoF `d` at `(k·dof + d)·frames`.
    z: Vec<f64>,
}

impl TrajectoryMixture {
    /// Builds the mixture, normalising the weights.
    ///
    /// # Errors
    /// See [`MixtureError`].
    pub fn new(
        frames: usize,
        dof: usize,
        components: &[GaussianComponent],
    ) -> Result<Self, MixtureError> {
        if frames == 0 || dof == 0 || components.is_empty() {
            return Err(MixtureError::Empty);
        }
        let mut cache = BlockCache::default();
        let mut built: Vec<Component> = Vec::with_capacity(components.len());
        for c in components {
            if !(c.weight.is_finite() && c.weight > 0.0) {
                return Err(MixtureError::Weight);
            }
            if c.mean.len() != frames * dof || c.cov.len() != dof {
                return Err(MixtureError::Shape);
            }
            if c.mean.iter().any(|m| !m.is_finite()) {
                return Err(MixtureError::NonFinite);
            }
            if c.cov
                .iter()
                .any(|m| m.nrows() != frames || m.ncols() != frames)
            {
                return Err(MixtureError::Shape);
            }
            let cov = c
                .cov
                .iter()
                .map(|m| cache.get(m))
                .collect::<Result<Vec<_>, _>>()?;
            built.push(Component {
                log_weight: c.weight.ln(),
                mean: split_dofs(&c.mean, frames, dof),
                cov,
            });
        }
        normalise(&mut built);
        Ok(TrajectoryMixture {
            frames,
            dof,
            components: built,
        })
    }

    /// The same mixture with new mean trajectories (one per component, `frames·dof` values
    /// each, frame-major), keeping the weights and the decomposed covariances.
    ///
    /// # Errors
    /// [`MixtureError::Shape`] or [`MixtureError::NonFinite`].
    pub fn with_means(&self, means: &[Vec<f64>]) -> Result<Self, MixtureError> {
        if means.len() != self.components.len() {
            return Err(MixtureError::Shape);
        }
        let mut out = self.clone();
        for (c, m) in out.components.iter_mut().zip(means) {
            if m.len() != self.frames * self.dof {
                return Err(MixtureError::Shape);
            }
            if m.iter().any(|v| !v.is_finite()) {
                return Err(MixtureError::NonFinite);
            }
            c.mean = split_dofs(m, self.frames, self.dof);
        }
        Ok(out)
    }

    /// Frames per trajectory.
    #[must_use]
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// DoFs per frame.
    #[must_use]
    pub fn dof(&self) -> usize {
        self.dof
    }

    /// Number of components.
    #[must_use]
    pub fn len(&self) -> usize {
        self.components.len()
    }

    /// Always `false`: a mixture has at least one component.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.components.is_empty()
    }

    /// Normalised mixture weights.
    #[must_use]
    pub fn weights(&self) -> Vec<f64> {
        self.components.iter().map(|c| c.log_weight.exp()).collect()
    }

    /// Mean trajectory of component `k` (frame-major), or `None` if there is no such
    /// component.
    #[must_use]
    pub fn component_mean(&self, k: usize) -> Option<Vec<f64>> {
        self.components.get(k).map(|c| self.join_dofs(&c.mean))
    }

    /// The mixture mean `Σ πₖμₖ` (frame-major).
    #[must_use]
    pub fn mean(&self) -> Vec<f64> {
        let mut out = vec![0.0; self.frames * self.dof];
        for c in &self.components {
            let w = c.log_weight.exp();
            for (o, m) in out.iter_mut().zip(self.join_dofs(&c.mean)) {
                *o += w * m;
            }
        }
        out
    }

    /// The full mixture covariance `Σ πₖ(Σₖ + μₖμₖᵀ) − μμᵀ` over the flattened chunk.
    #[must_use]
    pub fn covariance(&self) -> DMatrix<f64> {
        let n = self.frames * self.dof;
        let mut second = DMatrix::<f64>::zeros(n, n);
        for c in &self.components {
            let w = c.log_weight.exp();
            let m = DVector::from_vec(self.join_dofs(&c.mean));
            second += (&m * m.transpose()) * w;
            for (d, blk) in c.cov.iter().enumerate() {
                for i in 0..self.frames {
                    for j in 0..self.frames {
                        let add = blk.cov.get((i, j)).copied().unwrap_or(0.0);
                        if let Some(o) = second.get_mut((i * self.dof + d, j * self.dof + d)) {
                            *o += w * add;
                        }
                    }
                }
            }
        }
        let mu = DVector::from_vec(self.mean());
        second - &mu * mu.transpose()
    }

    /// One exact draw from the mixture (ancestral sampling), for reference and tests.
    #[must_use]
    pub fn sample_exact(&self, seed: u64) -> Vec<f64> {
        let mut rng = rng_for(seed, 1);
        let pick: f64 = rand::Rng::gen(&mut rng);
        let mut acc = 0.0;
        let mut chosen = self.components.len().saturating_sub(1);
        for (k, c) in self.components.iter().enumerate() {
            acc += c.log_weight.exp();
            if pick < acc {
                chosen = k;
                break;
            }
        }
        let mut out = vec![0.0; self.frames * self.dof];
        let Some(c) = self.components.get(chosen) else {
            return out;
        };
        let mut eps = vec![0.0; self.frames];
        for (d, (mu, blk)) in c.mean.iter().zip(&c.cov).enumerate() {
            fill_standard_normal(&mut rng, &mut eps);
            for (e, l) in eps.iter_mut().zip(&blk.lambda) {
                *e *= l.sqrt();
            }
            let mut xd = mu.clone();
            blk.q_mul_add(&eps, &mut xd);
            self.scatter(&xd, d, 1.0, &mut out);
        }
        out
    }

    /// The mixture conditioned on its first `p` frames being `prefix` (at least `p·dof`
    /// values, frame-major; values beyond `p` frames are ignored): a mixture over the
    /// remaining `frames − p` frames.
    ///
    /// Each component is conditioned exactly (`μ_b + Σ_ba Σ_aa⁻¹(y − μ_a)`,
    /// `Σ_bb − Σ_ba Σ_aa⁻¹ Σ_ab` per DoF) and reweighted by the prefix's likelihood under it.
    /// This is a perfectly trained prefix-conditioned model, as `train` assumes.
    ///
    /// # Errors
    /// [`MixtureError::Shape`] if the prefix is too short, [`MixtureError::NothingLeft`] if
    /// `p ≥ frames`, [`MixtureError::NotPositiveDefinite`] on a singular prefix block,
    /// [`MixtureError::NonFinite`] on a non-finite prefix.
    pub fn condition_on_prefix(&self, prefix: &[f64], p: usize) -> Result<Self, MixtureError> {
        if p >= self.frames {
            return Err(MixtureError::NothingLeft);
        }
        let Some(prefix) = prefix.get(..p * self.dof) else {
            return Err(MixtureError::Shape);
        };
        if p == 0 {
            return Ok(self.clone());
        }
        if prefix.iter().any(|v| !v.is_finite()) {
            return Err(MixtureError::NonFinite);
        }
        let rest = self.frames - p;
        let ya = split_dofs(prefix, p, self.dof);
        // The conditioned covariance depends on Σ and p only: once per distinct block.
        struct Conditioned {
            source: *const CovBlock,
            chol: Cholesky<f64, Dyn>,
            logdet: f64,
            block: Arc<CovBlock>,
        }
        let mut done: Vec<Conditioned> = Vec::new();
        let mut out = Vec::with_capacity(self.components.len());
        for c in &self.components {
            let mut loglik = 0.0;
            let mut mean = Vec::with_capacity(self.dof);
            let mut cov = Vec::with_capacity(self.dof);
            for ((mu, blk), y) in c.mean.iter().zip(&c.cov).zip(&ya) {
                let key = Arc::as_ptr(blk);
                let idx = match done.iter().position(|k| k.source == key) {
                    Some(i) => i,
                    None => {
                        let saa = blk.cov.view((0, 0), (p, p)).into_owned();
                        let sab = blk.cov.view((0, p), (p, rest)).into_owned();
                        let sbb = blk.cov.view((p, p), (rest, rest));
                        let chol = Cholesky::new(saa).ok_or(MixtureError::NotPositiveDefinite)?;
                        let k = chol.solve(&sab);
                        let cond = sbb - sab.transpose() * k;
                        let logdet = chol.l_dirty().diagonal().iter().map(|l| 2.0 * l.ln()).sum();
                        done.push(Conditioned {
                            source: key,
                            chol,
                            logdet,
                            block: Arc::new(CovBlock::new((&cond + cond.transpose()) * 0.5)?),
                        });
                        done.len() - 1
                    }
                };
                let Some(cd) = done.get(idx) else {
                    return Err(MixtureError::Shape);
                };
                let diff = DVector::from_iterator(p, y.iter().zip(mu).map(|(a, b)| a - b));
                let alpha = cd.chol.solve(&diff);
                let sba = blk.cov.view((p, 0), (rest, p));
                let shift = sba * &alpha;
                mean.push(
                    mu.get(p..)
                        .unwrap_or(&[])
                        .iter()
                        .zip(shift.iter())
                        .map(|(m, s)| m + s)
                        .collect(),
                );
                cov.push(Arc::clone(&cd.block));
                loglik += -0.5 * (diff.dot(&alpha) + cd.logdet);
            }
            out.push(Component {
                log_weight: c.log_weight + loglik,
                mean,
                cov,
            });
        }
        if out.iter().any(|c| !c.log_weight.is_finite()) {
            return Err(MixtureError::NonFinite);
        }
        normalise(&mut out);
        Ok(TrajectoryMixture {
            frames: rest,
            dof: self.dof,
            components: out,
        })
    }

    /// Column `d` of a flattened chunk into `out` (`frames` values).
    fn gather(&self, x: &[f64], d: usize, out: &mut [f64]) {
        for (o, frame) in out.iter_mut().zip(x.chunks_exact(self.dof)) {
            *o = frame.get(d).copied().unwrap_or(0.0);
        }
    }

    /// `x[j·dof + d] += a·col[j]`.
    fn scatter(&self, col: &[f64], d: usize, a: f64, x: &mut [f64]) {
        for (c, frame) in col.iter().zip(x.chunks_exact_mut(self.dof)) {
            if let Some(o) = frame.get_mut(d) {
                *o += a * c;
            }
        }
    }

    fn join_dofs(&self, cols: &[Vec<f64>]) -> Vec<f64> {
        let mut out = vec![0.0; self.frames * self.dof];
        for (d, col) in cols.iter().enumerate() {
            self.scatter(col, d, 1.0, &mut out);
        }
        out
    }

    fn check(&self, x: &[f64], tau: f64, out: &[f64]) -> Result<(), DenoiseError> {
        let dim = self.frames * self.dof;
        if x.len() != dim || out.len() != dim {
            return Err(DenoiseError::Shape);
        }
        if !(0.0..=1.0).contains(&tau) {
            return Err(DenoiseError::Tau);
        }
        Ok(())
    }

    /// Responsibilities and eigen-coordinates of `x_τ` for every component.
    fn posterior(&self, x: &[f64], tau: f64) -> Result<Posterior, DenoiseError> {
        let n = self.frames;
        let one_m = 1.0 - tau;
        let mut cols = vec![0.0; n * self.dof];
        for (d, col) in cols.chunks_exact_mut(n).enumerate() {
            self.gather(x, d, col);
        }
        let mut logl = Vec::with_capacity(self.components.len());
        let mut z = vec![0.0; self.components.len() * self.dof * n];
        let mut r = vec![0.0; n];
        let mut zc = z.chunks_exact_mut(n);
        for c in &self.components {
            let mut acc = 0.0;
            for ((xd, mu), blk) in cols.chunks_exact(n).zip(&c.mean).zip(&c.cov) {
                for ((ri, xi), mi) in r.iter_mut().zip(xd).zip(mu) {
                    *ri = xi - tau * mi;
                }
                let Some(zd) = zc.next() else {
                    return Err(DenoiseError::Shape);
                };
                blk.qt_mul(&r, zd);
                for (zi, li) in zd.iter().zip(&blk.lambda) {
                    let ci = tau * tau * li + one_m * one_m;
                    acc += ci.ln() + zi * zi / ci;
                }
            }
            logl.push(c.log_weight - 0.5 * acc);
        }
        let max = logl.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        if !max.is_finite() {
            return Err(DenoiseError::NonFinite);
        }
        let mut resp: Vec<f64> = logl.iter().map(|l| (l - max).exp()).collect();
        let sum: f64 = resp.iter().sum();
        for r in &mut resp {
            *r /= sum;
        }
        Ok(Posterior { resp, z })
    }
}

fn split_dofs(flat: &[f64], frames: usize, dof: usize) -> Vec<Vec<f64>> {
    (0..dof)
        .map(|d| {
            (0..frames)
                .map(|j| flat.get(j * dof + d).copied().unwrap_or(0.0))
                .collect()
        })
        .collect()
}

fn normalise(components: &mut [Component]) {
    let max = components
        .iter()
        .map(|c| c.log_weight)
        .fold(f64::NEG_INFINITY, f64::max);
    let lse = max
        + components
            .iter()
            .map(|c| (c.log_weight - max).exp())
            .sum::<f64>()
            .ln();
    for c in components {
        c.log_weight -= lse;
    }
}

impl Denoiser for TrajectoryMixture {
    fn dim(&self) -> usize {
        self.frames * self.dof
    }

    fn velocity(&self, x: &[f64], tau: f64, v: &mut [f64]) -> Result<(), DenoiseError> {
        self.check(x, tau, v)?;
        let n = self.frames;
        let post = self.posterior(x, tau)?;
        let one_m = 1.0 - tau;
        v.fill(0.0);
        let mut s = vec![0.0; n];
        let mut col = vec![0.0; n];
        let mut zc = post.z.chunks_exact(n);
        for (c, r) in self.components.iter().zip(&post.resp) {
            for (d, (mu, blk)) in c.mean.iter().zip(&c.cov).enumerate() {
                let Some(z) = zc.next() else {
                    return Err(DenoiseError::Shape);
                };
                // v_k = μ + Q diag((τλ − (1−τ))/c) z.
                for ((si, zi), li) in s.iter_mut().zip(z).zip(&blk.lambda) {
                    *si = zi * (tau * li - one_m) / (tau * tau * li + one_m * one_m);
                }
                col.copy_from_slice(mu);
                blk.q_mul_add(&s, &mut col);
                self.scatter(&col, d, *r, v);
            }
        }
        if v.iter().all(|x| x.is_finite()) {
            Ok(())
        } else {
            Err(DenoiseError::NonFinite)
        }
    }

    /// Exact `eᵀ·∂x̂₁/∂x_τ`, responsibility terms included:
    /// `g = Σₖ rₖAₖᵀe − Σₖ rₖ(eᵀmₖ − Σⱼ rⱼeᵀmⱼ)·bₖ` with `mₖ = E[x₁ | x_τ, k]`,
    /// `Aₖ = τΣₖCₖ⁻¹` and `bₖ = Cₖ⁻¹(x_τ − τμₖ)`. In the eigenbasis,
    /// `eᵀmₖ = eᵀμₖ + (Qᵀe)·(τλ/c ⊙ z)`, so each block costs one product with `Q` beyond
    /// the posterior's.
    fn vjp(&self, x: &[f64], tau: f64, e: &[f64], g: &mut [f64]) -> Result<(), DenoiseError> {
        self.check(x, tau, g)?;
        if e.len() != g.len() {
            return Err(DenoiseError::Shape);
        }
        let n = self.frames;
        let post = self.posterior(x, tau)?;
        let one_m = 1.0 - tau;
        let kc = self.components.len();
        let mut ecols = vec![0.0; n * self.dof];
        for (d, col) in ecols.chunks_exact_mut(n).enumerate() {
            self.gather(e, d, col);
        }
        // Qᵀe per (component, DoF) and eᵀmₖ per component.
        let mut qe = vec![0.0; kc * self.dof * n];
        let mut em = vec![0.0; kc];
        {
            let mut qc = qe.chunks_exact_mut(n);
            let mut zc = post.z.chunks_exact(n);
            for (c, emk) in self.components.iter().zip(em.iter_mut()) {
                for ((mu, blk), ed) in c.mean.iter().zip(&c.cov).zip(ecols.chunks_exact(n)) {
                    let (Some(q), Some(z)) = (qc.next(), zc.next()) else {
                        return Err(DenoiseError::Shape);
                    };
                    blk.qt_mul(ed, q);
                    let mut acc: f64 = ed.iter().zip(mu).map(|(a, b)| a * b).sum();
                    for ((qi, zi), li) in q.iter().zip(z).zip(&blk.lambda) {
                        acc += qi * zi * tau * li / (tau * tau * li + one_m * one_m);
                    }
                    *emk += acc;
                }
            }
        }
        let em_bar: f64 = em.iter().zip(&post.resp).map(|(a, r)| a * r).sum();
        g.fill(0.0);
        let mut s = vec![0.0; n];
        let mut col = vec![0.0; n];
        let mut qc = qe.chunks_exact(n);
        let mut zc = post.z.chunks_exact(n);
        for ((c, r), emk) in self.components.iter().zip(&post.resp).zip(&em) {
            let coef = r * (emk - em_bar);
            for (d, blk) in c.cov.iter().enumerate() {
                let (Some(q), Some(z)) = (qc.next(), zc.next()) else {
                    return Err(DenoiseError::Shape);
                };
                // rₖ·Q diag(τλ/c) Qᵀe − coefₖ·Q diag(1/c) z.
                for (((si, qi), zi), li) in s.iter_mut().zip(q).zip(z).zip(&blk.lambda) {
                    let ci = tau * tau * li + one_m * one_m;
                    *si = (r * qi * tau * li - coef * zi) / ci;
                }
                col.fill(0.0);
                blk.q_mul_add(&s, &mut col);
                self.scatter(&col, d, 1.0, g);
            }
        }
        if g.iter().all(|x| x.is_finite()) {
            Ok(())
        } else {
            Err(DenoiseError::NonFinite)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sampler::{integrate, sample, Guidance};

    fn kernel(n: usize, amp: f64, ell: f64) -> DMatrix<f64> {
        DMatrix::from_fn(n, n, |i, j| {
            let d = i as f64 - j as f64;
            amp * amp * ((-0.5 * d * d / (ell * ell)).exp() + if i == j { 1e-3 } else { 0.0 })
        })
    }

    /// frames 5, dof 2; components 0 and 2 share covariances, 1 has its own.
    fn model() -> TrajectoryMixture {
        let n = 5;
        let mean = |a: f64, b: f64| -> Vec<f64> {
            (0..n)
                .flat_map(|j| [a + 0.1 * j as f64, b - 0.05 * j as f64])
                .collect()
        };
        let cov_a = vec![kernel(n, 0.6, 2.0), kernel(n, 0.3, 1.5)];
        let cov_b = vec![kernel(n, 0.4, 1.0), kernel(n, 0.5, 2.5)];
        TrajectoryMixture::new(
            n,
            2,
            &[
                GaussianComponent {
                    weight: 0.5,
                    mean: mean(0.0, 0.0),
                    cov: cov_a.clone(),
                },
                GaussianComponent {
                    weight: 0.3,
                    mean: mean(1.0, -0.8),
                    cov: cov_b,
                },
                GaussianComponent {
                    weight: 0.2,
                    mean: mean(-0.7, 0.9),
                    cov: cov_a,
                },
            ],
        )
        .unwrap()
    }

    /// Dense per-component mean and covariance over the flattened chunk.
    fn dense(m: &TrajectoryMixture) -> Vec<(f64, DVector<f64>, DMatrix<f64>)> {
        let n = m.frames * m.dof;
        m.components
            .iter()
            .map(|c| {
                let mut s = DMatrix::zeros(n, n);
                for (d, blk) in c.cov.iter().enumerate() {
                    for i in 0..m.frames {
                        for j in 0..m.frames {
                            s[(i * m.dof + d, j * m.dof + d)] = blk.cov[(i, j)];
                        }
                    }
                }
                (c.log_weight, DVector::from_vec(m.join_dofs(&c.mean)), s)
            })
            .collect()
    }

    fn log_gauss(x: &DVector<f64>, mu: &DVector<f64>, s: &DMatrix<f64>) -> f64 {
        let chol = Cholesky::new(s.clone()).unwrap();
        let diff = x - mu;
        let alpha = chol.solve(&diff);
        let logdet: f64 = chol.l().diagonal().iter().map(|l| 2.0 * l.ln()).sum();
        -0.5 * (diff.dot(&alpha) + logdet + x.len() as f64 * (2.0 * core::f64::consts::PI).ln())
    }

    /// log p_τ(x) of the mixture, computed densely with Cholesky.
    fn log_p_tau(comps: &[(f64, DVector<f64>, DMatrix<f64>)], x: &[f64], tau: f64) -> f64 {
        let x = DVector::from_column_slice(x);
        let n = x.len();
        let terms: Vec<f64> = comps
            .iter()
            .map(|(lw, mu, s)| {
                let c = s * (tau * tau) + DMatrix::identity(n, n) * (1.0 - tau).powi(2);
                lw + log_gauss(&x, &(mu * tau), &c)
            })
            .collect();
        let max = terms.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        max + terms.iter().map(|t| (t - max).exp()).sum::<f64>().ln()
    }

    /// Every entry of `got` within `rel·√(σᵢ²σⱼ²)` of `want`'s, the σ² from `want`'s
    /// diagonal.
    fn assert_cov_close(got: &DMatrix<f64>, want: &DMatrix<f64>, rel: f64) {
        assert_eq!(got.shape(), want.shape());
        for i in 0..want.nrows() {
            for j in 0..want.ncols() {
                let tol = rel * (want[(i, i)] * want[(j, j)]).sqrt();
                assert!(
                    (got[(i, j)] - want[(i, j)]).abs() < tol,
                    "cov {i},{j}: {} vs {}",
                    got[(i, j)],
                    want[(i, j)]
                );
            }
        }
    }

    fn probe_point(m: &TrajectoryMixture, tau: f64) -> Vec<f64> {
        let mu0 = m.component_mean(0).unwrap();
        let mu1 = m.component_mean(1).unwrap();
        mu0.iter()
            .zip(&mu1)
            .enumerate()
            .map(|(i, (a, b))| tau * 0.5 * (a + b) + 0.2 * ((i as f64) * 1.3).sin())
            .collect()
    }

    #[test]
    fn velocity_matches_tweedie_of_dense_density() {
        // Tweedie: τ·E[x₁|x_τ] = x_τ + (1−τ)²∇log p_τ(x_τ); gradient by central differences
        // of an independent dense computation of p_τ.
        let m = model();
        let comps = dense(&m);
        for &tau in &[0.1, 0.4, 0.7, 0.95] {
            let x = probe_point(&m, tau);
            let mut x1 = vec![0.0; x.len()];
            m.denoised(&x, tau, &mut x1).unwrap();
            let h = 1e-5;
            for i in 0..x.len() {
                let mut xp = x.clone();
                let mut xm = x.clone();
                xp[i] += h;
                xm[i] -= h;
                let grad = (log_p_tau(&comps, &xp, tau) - log_p_tau(&comps, &xm, tau)) / (2.0 * h);
                let want = (x[i] + (1.0 - tau).powi(2) * grad) / tau;
                assert!(
                    (x1[i] - want).abs() < 1e-5,
                    "tau {tau} i {i}: {} vs {want}",
                    x1[i]
                );
            }
            // v = (x̂₁ − x)/(1−τ) is what velocity returns.
            let mut v = vec![0.0; x.len()];
            m.velocity(&x, tau, &mut v).unwrap();
            for i in 0..x.len() {
                assert!((v[i] - (x1[i] - x[i]) / (1.0 - tau)).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn responsibilities_are_mixed_at_probe() {
        // The probe sits between modes, so the Jacobian test exercises responsibility terms.
        let m = model();
        let x = probe_point(&m, 0.7);
        let post = m.posterior(&x, 0.7).unwrap();
        let active = post.resp.iter().filter(|&&r| r > 0.02).count();
        assert!(active >= 2, "{:?}", post.resp);
    }

    #[test]
    fn endpoints() {
        let m = model();
        let x: Vec<f64> = (0..10).map(|i| 0.3 * i as f64 - 1.0).collect();
        let mut v = vec![0.0; 10];
        // τ = 0: responsibilities equal the weights, v = E[x₁] − x.
        m.velocity(&x, 0.0, &mut v).unwrap();
        let mean = m.mean();
        for i in 0..10 {
            assert!((v[i] - (mean[i] - x[i])).abs() < 1e-12);
        }
        // τ = 1: C = Σ, v = x exactly, finite.
        m.velocity(&x, 1.0, &mut v).unwrap();
        for i in 0..10 {
            assert!((v[i] - x[i]).abs() < 1e-8, "{} vs {}", v[i], x[i]);
        }
        assert_eq!(m.velocity(&x, 1.5, &mut v), Err(DenoiseError::Tau));
        assert_eq!(m.velocity(&x[..9], 0.5, &mut v), Err(DenoiseError::Shape));
    }

    #[test]
    fn vjp_matches_finite_differences() {
        let m = model();
        let dim = m.dim();
        let e: Vec<f64> = (0..dim).map(|i| ((i as f64) * 0.7).cos()).collect();
        for &tau in &[0.0, 0.3, 0.7, 0.9] {
            let x = probe_point(&m, tau);
            let mut g = vec![0.0; dim];
            m.vjp(&x, tau, &e, &mut g).unwrap();
            let h = 1e-6;
            let mut xp1 = vec![0.0; dim];
            let mut xm1 = vec![0.0; dim];
            for i in 0..dim {
                let mut xp = x.clone();
                let mut xm = x.clone();
                xp[i] += h;
                xm[i] -= h;
                m.denoised(&xp, tau, &mut xp1).unwrap();
                m.denoised(&xm, tau, &mut xm1).unwrap();
                let fd: f64 = e
                    .iter()
                    .zip(xp1.iter().zip(&xm1))
                    .map(|(ej, (p, q))| ej * (p - q) / (2.0 * h))
                    .sum();
                assert!(
                    (g[i] - fd).abs() < 1e-6,
                    "tau {tau} i {i}: {} vs {fd}",
                    g[i]
                );
            }
        }
    }

    #[test]
    fn euler_flow_transports_a_gaussian() {
        // For one Gaussian the Euler map is affine, x₁ = A·x₀ + b, so its output law is
        // N(b, AAᵀ) exactly: probe it with the origin and the unit vectors. Euler's error is
        // O(1/N): at N = 400 the variance comes out 0.7 % low (measured).
        let n = 2;
        let cov = vec![kernel(n, 0.5, 1.5), kernel(n, 1.2, 1.0)];
        let mean = vec![0.5, -0.5, 0.6, -0.4];
        let m = TrajectoryMixture::new(
            n,
            2,
            &[GaussianComponent {
                weight: 1.0,
                mean: mean.clone(),
                cov,
            }],
        )
        .unwrap();
        let dim = m.dim();
        let flow = |x0: Vec<f64>| {
            let mut x = x0;
            integrate(&m, 400, &Guidance::None, &mut x).unwrap();
            x
        };
        let b = flow(vec![0.0; dim]);
        let mut a = DMatrix::<f64>::zeros(dim, dim);
        for i in 0..dim {
            let mut e = vec![0.0; dim];
            e[i] = 1.0;
            let col = flow(e);
            for j in 0..dim {
                a[(j, i)] = col[j] - b[j];
            }
        }
        for (got, want) in b.iter().zip(&mean) {
            assert!((got - want).abs() < 1e-9, "{got} vs {want}");
        }
        assert_cov_close(&(&a * a.transpose()), &m.covariance(), 1e-2);
    }

    #[test]
    fn flow_samples_reproduce_mixture_moments() {
        // Two well-separated modes: the share of samples near each mode matches its weight,
        // and the mean and covariance match the mixture's (4 σ of 600 draws, plus Euler's
        // O(1/N) shrinkage, about 4 % of the variance at N = 50, measured).
        let n = 2;
        let m = TrajectoryMixture::new(
            n,
            2,
            &[
                GaussianComponent {
                    weight: 0.6,
                    mean: vec![0.5, -0.5, 0.6, -0.4],
                    cov: vec![kernel(n, 0.5, 1.5), kernel(n, 0.3, 1.0)],
                },
                GaussianComponent {
                    weight: 0.4,
                    mean: vec![-1.5, 1.5, -1.6, 1.7],
                    cov: vec![kernel(n, 0.4, 1.0), kernel(n, 0.6, 2.0)],
                },
            ],
        )
        .unwrap();
        let samples = 600;
        let dim = m.dim();
        let mut sum = vec![0.0; dim];
        let mut outer = DMatrix::<f64>::zeros(dim, dim);
        let mut first_mode = 0usize;
        for s in 0..samples {
            let x = sample(&m, 50, &Guidance::None, s).unwrap();
            if x[0] > -0.5 {
                first_mode += 1;
            }
            let xv = DVector::from_vec(x);
            for (a, b) in sum.iter_mut().zip(xv.iter()) {
                *a += b;
            }
            outer += &xv * xv.transpose();
        }
        let share = first_mode as f64 / samples as f64;
        assert!(
            (share - 0.6).abs() < 4.0 * (0.24f64 / samples as f64).sqrt(),
            "{share}"
        );
        let mean: Vec<f64> = sum.iter().map(|s| s / samples as f64).collect();
        let mv = DVector::from_vec(mean.clone());
        let cov = outer / samples as f64 - &mv * mv.transpose();
        let want_mean = m.mean();
        let want_cov = m.covariance();
        for i in 0..dim {
            let sd = want_cov[(i, i)].sqrt();
            assert!(
                (mean[i] - want_mean[i]).abs() < 4.0 * sd / (samples as f64).sqrt() + 0.01,
                "mean {i}: {} vs {}",
                mean[i],
                want_mean[i]
            );
        }
        assert_cov_close(&cov, &want_cov, 0.15);
    }

    #[test]
    fn infer_guidance_pulls_a_wide_model_onto_the_plan() {
        // With Σ ≫ I the Jacobian of x̂₁ is near I/τ, so RTC guidance dominates and the
        // weighted frames land near the plan; unweighted frames stay free.
        use crate::sampler::Prior;
        let n = 4;
        let m = TrajectoryMixture::new(
            n,
            1,
            &[GaussianComponent {
                weight: 1.0,
                mean: vec![0.0; n],
                cov: vec![kernel(n, 3.0, 1.0)],
            }],
        )
        .unwrap();
        let plan = [2.0, 2.5];
        let weights = [1.0, 1.0, 0.0, 0.0];
        let infer = Guidance::Infer {
            prior: Prior {
                plan: &plan,
                weights: &weights,
                dof: 1,
            },
            beta: 5.0,
        };
        let (mut err_none, mut err_infer) = (0.0, 0.0);
        for seed in 0..20 {
            let a = sample(&m, 10, &Guidance::None, seed).unwrap();
            let b = sample(&m, 10, &infer, seed).unwrap();
            err_none += (a[0] - plan[0]).abs() + (a[1] - plan[1]).abs();
            err_infer += (b[0] - plan[0]).abs() + (b[1] - plan[1]).abs();
        }
        assert!(
            err_infer < 0.1 * err_none,
            "infer {err_infer} none {err_none}"
        );
    }

    #[test]
    fn exact_samples_reproduce_mean() {
        let m = model();
        let samples = 4000;
        let mut sum = vec![0.0; m.dim()];
        for s in 0..samples {
            for (a, b) in sum.iter_mut().zip(m.sample_exact(s)) {
                *a += b;
            }
        }
        let cov = m.covariance();
        for (i, (s, w)) in sum.iter().zip(m.mean()).enumerate() {
            let got = s / samples as f64;
            assert!((got - w).abs() < 4.0 * (cov[(i, i)] / samples as f64).sqrt());
        }
    }

    #[test]
    fn conditioning_matches_dense_formulas() {
        let m = model();
        let p = 2;
        let prefix = vec![0.3, -0.1, 0.35, -0.15];
        let cond = m.condition_on_prefix(&prefix, p).unwrap();
        assert_eq!(cond.frames(), 3);
        let comps = dense(&m);
        // Indices of the prefix (frames 0..p, both DoFs) and of the rest, flattened.
        let a: Vec<usize> = (0..p * 2).collect();
        let b: Vec<usize> = (p * 2..10).collect();
        let ya = DVector::from_vec(prefix.clone());
        let mut logw = Vec::new();
        for (k, (lw, mu, s)) in comps.iter().enumerate() {
            let saa = s.select_rows(&a).select_columns(&a);
            let sba = s.select_rows(&b).select_columns(&a);
            let sbb = s.select_rows(&b).select_columns(&b);
            let mua = mu.select_rows(&a);
            let mub = mu.select_rows(&b);
            let inv = saa.clone().try_inverse().unwrap();
            let want_mean = mub + &sba * &inv * (&ya - &mua);
            let got = cond.component_mean(k).unwrap();
            for (g, w) in got.iter().zip(want_mean.iter()) {
                assert!((g - w).abs() < 1e-9, "component {k}: {g} vs {w}");
            }
            let want_cov = sbb - &sba * &inv * sba.transpose();
            let got_cov = dense(&cond)[k].2.clone();
            assert!((got_cov - want_cov).amax() < 1e-9);
            logw.push(lw + log_gauss(&ya, &mua, &saa));
        }
        let max = logw.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let z: f64 = logw.iter().map(|l| (l - max).exp()).sum();
        for (got, l) in cond.weights().iter().zip(&logw) {
            let want = (l - max).exp() / z;
            assert!((got - want).abs() < 1e-9, "{got} vs {want}");
        }
    }

    #[test]
    fn conditioning_picks_the_mode_of_the_prefix() {
        let m = model();
        let mu1 = m.component_mean(1).unwrap();
        let cond = m.condition_on_prefix(&mu1, 3).unwrap();
        let w = cond.weights();
        assert!(w[1] > 0.99, "{w:?}");
        assert_eq!(
            m.condition_on_prefix(&mu1, 5).unwrap_err(),
            MixtureError::NothingLeft
        );
        assert_eq!(
            m.condition_on_prefix(&mu1[..3], 2).unwrap_err(),
            MixtureError::Shape
        );
    }

    #[test]
    fn construction_errors() {
        let good = GaussianComponent {
            weight: 1.0,
            mean: vec![0.0; 4],
            cov: vec![kernel(2, 1.0, 1.0); 2],
        };
        assert!(TrajectoryMixture::new(2, 2, core::slice::from_ref(&good)).is_ok());
        assert_eq!(
            TrajectoryMixture::new(2, 2, &[]).unwrap_err(),
            MixtureError::Empty
        );
        let mut w = good.clone();
        w.weight = 0.0;
        assert_eq!(
            TrajectoryMixture::new(2, 2, &[w]).unwrap_err(),
            MixtureError::Weight
        );
        let mut s = good.clone();
        s.mean.pop();
        assert_eq!(
            TrajectoryMixture::new(2, 2, &[s]).unwrap_err(),
            MixtureError::Shape
        );
        let mut npd = good.clone();
        npd.cov[0] = DMatrix::from_row_slice(2, 2, &[1.0, 2.0, 2.0, 1.0]);
        assert_eq!(
            TrajectoryMixture::new(2, 2, &[npd]).unwrap_err(),
            MixtureError::NotPositiveDefinite
        );
        let mut nf = good;
        nf.mean[1] = f64::NAN;
        assert_eq!(
            TrajectoryMixture::new(2, 2, &[nf]).unwrap_err(),
            MixtureError::NonFinite
        );
    }
}
