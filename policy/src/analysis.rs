//! Offline inter-chunk error analysis (the study's Figures 4–5).
//!
//! Two chunks are predicted from observations `s` frames apart: chunk A (n) from the
//! observation at `t`, chunk B (n + 1) from the observation at `t + s·Δ`. Frame `s + i − 1`
//! of A and frame `i − 1` of B are targets for the same instant; for every **overlap step**
//! `i = 1 … H − s` and every **component** (a named set of DoFs: arm, torso, head, gripper)
//! the analysis takes the mean absolute difference over the component's DoFs (MAE) and the
//! maximum absolute difference (max), and averages both over many pairs. The **delay
//! region** is steps `1 … d_est` (B's frames `[0, d_est)`, executed from the old plan while
//! B is in flight), the **remaining overlap** steps `d_est + 1 … H − s`:
//! `Δ_delay` is the mean MAE over the delay region, `Δ_rem` the mean MAE beyond it.
//!
//! # Reference pairs
//!
//! [`reference_pairs`] draws pairs from [`ReferencePolicy`] along a seeded trajectory: from a
//! seeded start state and time, chunk A is sampled plainly (`async`), the robot executes its
//! first `s` frames, and B is requested at the new observation (state = A's frame `s`, time
//! `t + s·Δ`) once per method, with the same noise seed for every method:
//!
//! - `async`: no committed plan (the controller sends none).
//! - `simple`, `infer`, `train`: the committed plan is A's frames `[s, H)`, i.e. B's overlap
//!   `[0, H − s)`, with the method's weights (`linear`, `exp`, `step` over `(H, s, d_est)`),
//!   exactly what the controller's scheduler sends with the request when A is the plan in
//!   force.
//!
//! Chunks, the committed plan and the weights travel as `f32` on the link, so A, B, the plan
//! and the weights are rounded to `f32` here as well; A as the controller holds it is then
//! the committed plan itself, and `train`'s delay region equals it exactly. The trajectory
//! then advances by `s` frames (A's frame `s` becomes the next observation).
//!
//! # Recorded pairs (JSON lines)
//!
//! Any recorded chunk pairs can be analysed (`seam analyze --input FILE.jsonl`). One JSON
//! object per line; blank lines and lines starting with `#` are skipped:
//!
//! ```text
//! {"method":"train","h":24,"dof":20,"s":4,"d_est":8,
//!  "groups":[["arm",0,14],["torso",14,2],["head",16,2],["gripper",18,2]],
//!  "a":[[…20 values…], …24 frames…],
//!  "b":[[…], …]}
//! ```
//!
//! - `method`: a label (optional, default `"recorded"`); pairs are aggregated per label.
//! - `h`, `dof`, `s`, `d_est`: chunk frames, values per frame, execution horizon and the
//!   delay the controller planned with; `1 ≤ s < h`, `1 ≤ d_est < h − s`.
//! - `groups`: `[name, first DoF, DoF count]`; several entries with the same name form one
//!   component; optional, default one component `"all"` over every DoF.
//! - `a`, `b`: chunk n and chunk n + 1 (observed `s` frames later), either `h` arrays of
//!   `dof` numbers or one flat frame-major array of `h·dof` numbers.
//!
//! All lines of one file must share `h`, `dof`, `s`, `d_est` and `groups`. The parser lives
//! with the command (`seam_cli::analyze`); this module holds the types ([`ChunkPair`],
//! [`PairLayout`]) and the arithmetic ([`ErrorAccumulator`]).

use core::fmt;

use crate::chunk::{Chunk, ChunkRequest, DenoiseMethod};
use crate::model::{ModelConfig, ReferencePolicy, RespondError};
use crate::noise::rng_for;
use rand::Rng;

/// A named span of DoFs, `[start, start + len)`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct GroupSpan {
    /// Component name; spans with the same name form one component.
    pub name: String,
    /// First DoF.
    pub start: usize,
    /// DoF count.
    pub len: usize,
}

/// Shape shared by the pairs of one analysis.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PairLayout {
    /// Frames per chunk `H`.
    pub h: usize,
    /// Values per frame.
    pub dof: usize,
    /// Execution horizon `s`: chunk B was observed `s` frames after chunk A.
    pub s: usize,
    /// The delay the controller planned with, frames.
    pub d_est: usize,
    /// The DoF spans of the components.
    pub groups: Vec<GroupSpan>,
}

/// One component: its name and its DoF indices (ascending, without repeats).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Component {
    /// Name, e.g. `arm`.
    pub name: String,
    /// DoF indices.
    pub dofs: Vec<usize>,
}

/// Which chunk of a pair a problem is in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Side {
    /// Chunk n.
    A,
    /// Chunk n + 1.
    B,
}

impl fmt::Display for Side {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Side::A => "a",
            Side::B => "b",
        })
    }
}

/// Why a pair or layout cannot be analysed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum PairError {
    /// `h` or `dof` is zero.
    #[error("h and dof must be at least 1")]
    Empty,
    /// `s` is not in `1 .. h`.
    #[error("s = {s} must satisfy 1 <= s < h = {h}")]
    Horizon {
        /// Frames per chunk.
        h: usize,
        /// Execution horizon.
        s: usize,
    },
    /// `d_est` is not in `1 .. h − s`.
    #[error("d_est = {d_est} must satisfy 1 <= d_est < h - s = {overlap}")]
    DelayRegion {
        /// Planned delay.
        d_est: usize,
        /// Overlap length `h − s`.
        overlap: usize,
    },
    /// A group has an empty name, no DoFs, or reaches beyond `dof`.
    #[error("group {index} has an empty name, no DoFs, or reaches beyond dof")]
    Group {
        /// Index of the group in `groups`.
        index: usize,
    },
    /// A chunk does not hold `h·dof` values.
    #[error("chunk {side} has {got} values, expected h*dof = {want}")]
    Length {
        /// Which chunk.
        side: Side,
        /// Values found.
        got: usize,
        /// Values expected.
        want: usize,
    },
    /// A chunk holds a non-finite value.
    #[error("chunk {side} frame {frame} dof {dof} is not finite")]
    NonFinite {
        /// Which chunk.
        side: Side,
        /// Frame of the value.
        frame: usize,
        /// DoF of the value.
        dof: usize,
    },
    /// The pair's layout differs from the analysis' (every pair must share one layout).
    #[error("h, dof, s, d_est or groups differ from the first pair's")]
    LayoutMismatch,
}

impl PairLayout {
    /// Overlap steps `H − s`.
    #[must_use]
    pub fn overlap(&self) -> usize {
        self.h.saturating_sub(self.s)
    }

    /// Checks the shape.
    ///
    /// # Errors
    /// The first [`PairError`] that applies.
    pub fn validate(&self) -> Result<(), PairError> {
        if self.h == 0 || self.dof == 0 {
            return Err(PairError::Empty);
        }
        if self.s == 0 || self.s >= self.h {
            return Err(PairError::Horizon {
                h: self.h,
                s: self.s,
            });
        }
        let overlap = self.overlap();
        if self.d_est == 0 || self.d_est >= overlap {
            return Err(PairError::DelayRegion {
                d_est: self.d_est,
                overlap,
            });
        }
        for (index, g) in self.groups.iter().enumerate() {
            let end = g.start.checked_add(g.len);
            if g.name.is_empty() || g.len == 0 || end.is_none_or(|e| e > self.dof) {
                return Err(PairError::Group { index });
            }
        }
        Ok(())
    }

    /// The components in order of first appearance; one `"all"` component when there are
    /// no groups.
    #[must_use]
    pub fn components(&self) -> Vec<Component> {
        if self.groups.is_empty() {
            return vec![Component {
                name: "all".to_owned(),
                dofs: (0..self.dof).collect(),
            }];
        }
        let mut out: Vec<Component> = Vec::new();
        for g in &self.groups {
            let range = g.start..g.start.saturating_add(g.len).min(self.dof);
            match out.iter_mut().find(|c| c.name == g.name) {
                Some(c) => c.dofs.extend(range),
                None => out.push(Component {
                    name: g.name.clone(),
                    dofs: range.collect(),
                }),
            }
        }
        for c in &mut out {
            c.dofs.sort_unstable();
            c.dofs.dedup();
        }
        out
    }

    /// Checks one chunk of a pair against the layout.
    ///
    /// # Errors
    /// [`PairError::Length`] or [`PairError::NonFinite`].
    pub fn check_chunk(&self, side: Side, values: &[f64]) -> Result<(), PairError> {
        let want = self.h.saturating_mul(self.dof);
        if values.len() != want {
            return Err(PairError::Length {
                side,
                got: values.len(),
                want,
            });
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(PairError::NonFinite {
                side,
                frame: i / self.dof.max(1),
                dof: i % self.dof.max(1),
            });
        }
        Ok(())
    }
}

/// Chunk n (`a`) and chunk n + 1 (`b`), observed `s` frames apart.
#[derive(Clone, Debug, PartialEq)]
pub struct ChunkPair {
    /// Method label the pair is aggregated under.
    pub method: String,
    /// Shape.
    pub layout: PairLayout,
    /// Chunk n, `h·dof` values frame-major.
    pub a: Vec<f64>,
    /// Chunk n + 1, `h·dof` values frame-major.
    pub b: Vec<f64>,
}

impl ChunkPair {
    /// Checks the layout and both chunks.
    ///
    /// # Errors
    /// The first [`PairError`] that applies.
    pub fn validate(&self) -> Result<(), PairError> {
        self.layout.validate()?;
        self.layout.check_chunk(Side::A, &self.a)?;
        self.layout.check_chunk(Side::B, &self.b)
    }
}

/// Errors of one (method, component) over the overlap, averaged over pairs.
#[derive(Clone, Debug, PartialEq)]
pub struct ComponentErrors {
    /// Component name.
    pub component: String,
    /// DoFs in the component.
    pub dof: usize,
    /// Mean absolute difference per overlap step (`mae[i − 1]` is step `i`), mean over
    /// pairs.
    pub mae: Vec<f64>,
    /// Maximum absolute difference over the component's DoFs per step, mean over pairs.
    pub max: Vec<f64>,
    /// Maximum absolute difference per step over every pair.
    pub worst: Vec<f64>,
    /// `Δ_delay`: mean of `mae` over steps `1 … d_est`.
    pub delay_mae: f64,
    /// `Δ_rem`: mean of `mae` over steps `d_est + 1 … H − s`.
    pub rem_mae: f64,
    /// Mean of `max` over the delay region.
    pub delay_max: f64,
    /// Mean of `max` over the remaining overlap.
    pub rem_max: f64,
    /// Largest `worst` over the delay region.
    pub delay_worst: f64,
}

/// All components of one method.
#[derive(Clone, Debug, PartialEq)]
pub struct MethodErrors {
    /// Method label.
    pub method: String,
    /// Pairs averaged.
    pub pairs: usize,
    /// Per component, in layout order.
    pub components: Vec<ComponentErrors>,
}

/// The result of an analysis.
#[derive(Clone, Debug, PartialEq)]
pub struct Analysis {
    /// Frames per chunk.
    pub h: usize,
    /// Execution horizon.
    pub s: usize,
    /// Planned delay (the delay region is steps `1 … d_est`).
    pub d_est: usize,
    /// Component names in order.
    pub components: Vec<String>,
    /// Per method, in order of first appearance.
    pub methods: Vec<MethodErrors>,
}

impl Analysis {
    /// Overlap steps `H − s`.
    #[must_use]
    pub fn overlap(&self) -> usize {
        self.h.saturating_sub(self.s)
    }

    /// The errors of `method` on `component`.
    #[must_use]
    pub fn get(&self, method: &str, component: &str) -> Option<&ComponentErrors> {
        self.methods
            .iter()
            .find(|m| m.method == method)?
            .components
            .iter()
            .find(|c| c.component == component)
    }
}

#[derive(Clone, Debug)]
struct MethodSums {
    method: String,
    pairs: usize,
    /// `component·overlap + (step − 1)`.
    mae: Vec<f64>,
    max: Vec<f64>,
    worst: Vec<f64>,
}

/// Sums per-step errors of pairs that share one [`PairLayout`].
#[derive(Clone, Debug)]
pub struct ErrorAccumulator {
    layout: PairLayout,
    components: Vec<Component>,
    methods: Vec<MethodSums>,
}

impl ErrorAccumulator {
    /// An empty accumulator for `layout`.
    ///
    /// # Errors
    /// [`PairLayout::validate`]'s.
    pub fn new(layout: PairLayout) -> Result<Self, PairError> {
        layout.validate()?;
        let components = layout.components();
        Ok(ErrorAccumulator {
            layout,
            components,
            methods: Vec::new(),
        })
    }

    /// The layout.
    #[must_use]
    pub fn layout(&self) -> &PairLayout {
        &self.layout
    }

    /// Pairs added so far, over all methods.
    #[must_use]
    pub fn pairs(&self) -> usize {
        self.methods.iter().map(|m| m.pairs).sum()
    }

    /// Adds a pair, checking its layout.
    ///
    /// # Errors
    /// [`PairError::LayoutMismatch`], or the pair's own [`ChunkPair::validate`] error.
    pub fn add_pair(&mut self, pair: &ChunkPair) -> Result<(), PairError> {
        if pair.layout != self.layout {
            pair.layout.validate()?;
            return Err(PairError::LayoutMismatch);
        }
        self.add(&pair.method, &pair.a, &pair.b)
    }

    /// Adds chunk `a` (n) and chunk `b` (n + 1) under `method`.
    ///
    /// # Errors
    /// [`PairError::Length`] or [`PairError::NonFinite`]; nothing is added then.
    pub fn add(&mut self, method: &str, a: &[f64], b: &[f64]) -> Result<(), PairError> {
        self.layout.check_chunk(Side::A, a)?;
        self.layout.check_chunk(Side::B, b)?;
        let overlap = self.layout.overlap();
        let cells = self.components.len() * overlap;
        let idx = match self.methods.iter().position(|m| m.method == method) {
            Some(i) => i,
            None => {
                self.methods.push(MethodSums {
                    method: method.to_owned(),
                    pairs: 0,
                    mae: vec![0.0; cells],
                    max: vec![0.0; cells],
                    worst: vec![0.0; cells],
                });
                self.methods.len() - 1
            }
        };
        let Some(sums) = self.methods.get_mut(idx) else {
            return Ok(());
        };
        let (dof, s) = (self.layout.dof, self.layout.s);
        for (ci, comp) in self.components.iter().enumerate() {
            let n = comp.dofs.len().max(1) as f64;
            for step in 1..=overlap {
                let fa = s + step - 1;
                let fb = step - 1;
                let mut sum = 0.0;
                let mut mx = 0.0f64;
                for &d in &comp.dofs {
                    let va = a.get(fa * dof + d).copied().unwrap_or(0.0);
                    let vb = b.get(fb * dof + d).copied().unwrap_or(0.0);
                    let e = (va - vb).abs();
                    sum += e;
                    mx = mx.max(e);
                }
                let cell = ci * overlap + step - 1;
                if let Some(v) = sums.mae.get_mut(cell) {
                    *v += sum / n;
                }
                if let Some(v) = sums.max.get_mut(cell) {
                    *v += mx;
                }
                if let Some(v) = sums.worst.get_mut(cell) {
                    *v = v.max(mx);
                }
            }
        }
        sums.pairs += 1;
        Ok(())
    }

    /// The averages.
    #[must_use]
    pub fn finish(&self) -> Analysis {
        let overlap = self.layout.overlap();
        let d = self.layout.d_est.min(overlap);
        let mean = |v: &[f64]| {
            if v.is_empty() {
                f64::NAN
            } else {
                v.iter().sum::<f64>() / v.len() as f64
            }
        };
        let methods = self
            .methods
            .iter()
            .map(|m| {
                let np = m.pairs.max(1) as f64;
                let components = self
                    .components
                    .iter()
                    .enumerate()
                    .map(|(ci, c)| {
                        let range = ci * overlap..(ci + 1) * overlap;
                        let per = |v: &[f64], scale: f64| -> Vec<f64> {
                            v.get(range.clone())
                                .unwrap_or(&[])
                                .iter()
                                .map(|x| x / scale)
                                .collect()
                        };
                        let mae = per(&m.mae, np);
                        let max = per(&m.max, np);
                        let worst = per(&m.worst, 1.0);
                        let split = |v: &[f64]| -> (f64, f64) {
                            (
                                mean(v.get(..d).unwrap_or(&[])),
                                mean(v.get(d..).unwrap_or(&[])),
                            )
                        };
                        let (delay_mae, rem_mae) = split(&mae);
                        let (delay_max, rem_max) = split(&max);
                        let delay_worst = worst
                            .get(..d)
                            .unwrap_or(&[])
                            .iter()
                            .fold(0.0f64, |a, &b| a.max(b));
                        ComponentErrors {
                            component: c.name.clone(),
                            dof: c.dofs.len(),
                            mae,
                            max,
                            worst,
                            delay_mae,
                            rem_mae,
                            delay_max,
                            rem_max,
                            delay_worst,
                        }
                    })
                    .collect();
                MethodErrors {
                    method: m.method.clone(),
                    pairs: m.pairs,
                    components,
                }
            })
            .collect();
        Analysis {
            h: self.layout.h,
            s: self.layout.s,
            d_est: self.layout.d_est,
            components: self.components.iter().map(|c| c.name.clone()).collect(),
            methods,
        }
    }
}

/// The component a model group belongs to: its name up to the first `_`
/// (`arm_left` → `arm`, `gripper_right` → `gripper`, `torso` → `torso`).
#[must_use]
pub fn component_of(group: &str) -> &str {
    group.split('_').next().unwrap_or(group)
}

/// The pair layout of the reference model's configuration, components by
/// [`component_of`].
#[must_use]
pub fn reference_layout(config: &ModelConfig, s: usize, d_est: usize) -> PairLayout {
    let mut start = 0;
    let groups = config
        .groups
        .iter()
        .map(|g| {
            let span = GroupSpan {
                name: component_of(&g.name).to_owned(),
                start,
                len: g.dof,
            };
            start += g.dof;
            span
        })
        .collect();
    PairLayout {
        h: config.frames,
        dof: config.dof(),
        s,
        d_est,
        groups,
    }
}

/// The methods compared by default, with their labels: `async` (no committed plan),
/// `simple`, `infer` (β = 5) and `train`.
#[must_use]
pub fn default_methods() -> Vec<(String, DenoiseMethod)> {
    ["async", "simple", "infer", "train"]
        .into_iter()
        .map(str::to_owned)
        .zip(DenoiseMethod::ALL)
        .collect()
}

/// How [`reference_pairs`] draws pairs.
#[derive(Clone, Debug, PartialEq)]
pub struct ReferenceOptions {
    /// Pairs per method.
    pub pairs: usize,
    /// Seed of the trajectory and of every chunk's noise.
    pub seed: u64,
    /// Execution horizon (frames between the two observations).
    pub s: usize,
    /// Planned delay (frames) the weights are computed for.
    pub d_est: usize,
    /// Chunks executed along the trajectory before the first pair.
    pub warmup: usize,
    /// Methods for chunk B, with their labels.
    pub methods: Vec<(String, DenoiseMethod)>,
}

impl ReferenceOptions {
    /// `pairs` pairs with seed `seed`, the [`default_methods`], 3 warm-up chunks.
    #[must_use]
    pub fn new(pairs: usize, seed: u64, s: usize, d_est: usize) -> Self {
        ReferenceOptions {
            pairs,
            seed,
            s,
            d_est,
            warmup: 3,
            methods: default_methods(),
        }
    }
}

/// Why a reference analysis failed.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
pub enum AnalysisError {
    /// The shape is unusable.
    #[error("pair: {0}")]
    Pair(PairError),
    /// The policy refused a request.
    #[error("policy: {0}")]
    Respond(RespondError),
}

impl From<PairError> for AnalysisError {
    fn from(e: PairError) -> Self {
        AnalysisError::Pair(e)
    }
}

impl From<RespondError> for AnalysisError {
    fn from(e: RespondError) -> Self {
        AnalysisError::Respond(e)
    }
}

/// SplitMix64 finaliser: independent-looking seeds from `(seed, index)`.
fn mix(seed: u64, index: u64) -> u64 {
    let mut z = seed
        .wrapping_add(index.wrapping_mul(0x9E37_79B9_7F4A_7C15))
        .wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Rounds through `f32`, as values travel on the link.
fn wire(values: &mut [f64]) {
    for v in values {
        *v = f64::from(*v as f32);
    }
}

/// Draws `opts.pairs` pairs per method from `policy` (see the module documentation) and
/// hands each to `f`, in order: pair 0 for every method in `opts.methods` order, then pair 1,
/// and so on. Deterministic per `opts.seed`.
///
/// # Errors
/// [`AnalysisError::Pair`] for an unusable `(s, d_est)`; [`AnalysisError::Respond`] if the
/// policy refuses a request.
pub fn reference_pairs(
    policy: &ReferencePolicy,
    opts: &ReferenceOptions,
    mut f: impl FnMut(ChunkPair),
) -> Result<(), AnalysisError> {
    let config = policy.config();
    let layout = reference_layout(config, opts.s, opts.d_est);
    layout.validate()?;
    let (h, dof, s) = (layout.h, layout.dof, layout.s);
    let step_us = config.frame_period_us.saturating_mul(s as u64);

    // Start of the trajectory: a seeded state in the middle of every range, a seeded time
    // within one period of the moving target.
    let mut rng = rng_for(opts.seed, u64::MAX);
    let mut state: Vec<f64> = config
        .ranges()
        .iter()
        .map(|&(lo, hi)| lo + (hi - lo) * rng.gen_range(0.35..0.65))
        .collect();
    wire(&mut state);
    let period_frames =
        ((config.target_period_s * 1e6) / config.frame_period_us as f64).max(1.0) as u64;
    let mut t_obs = config.frame_period_us * rng.gen_range(0..period_frames);

    let plain = |state: &[f64], t_obs: u64, seed: u64| -> Result<Chunk, RespondError> {
        let req = ChunkRequest {
            request_id: 0,
            t_obs_us: t_obs,
            state: state.to_vec(),
            d_est: opts.d_est,
            s,
            h,
            prefix: Vec::new(),
            weights: Vec::new(),
            method: DenoiseMethod::None,
        };
        let mut c = policy.respond(&req, seed)?;
        wire(&mut c.frames);
        Ok(c)
    };
    let next_state =
        |c: &Chunk| -> Vec<f64> { c.frame(s).map(<[f64]>::to_vec).unwrap_or_default() };

    for w in 0..opts.warmup {
        let c = plain(&state, t_obs, mix(opts.seed, (1 << 40) + w as u64))?;
        state = next_state(&c);
        t_obs = t_obs.saturating_add(step_us);
    }

    for p in 0..opts.pairs {
        let a = plain(&state, t_obs, mix(opts.seed, 2 * p as u64))?;
        let seed_b = mix(opts.seed, 2 * p as u64 + 1);
        let state_b = next_state(&a);
        let t_b = t_obs.saturating_add(step_us);
        let committed = a.frames.get(s * dof..).unwrap_or(&[]).to_vec();
        for (label, method) in &opts.methods {
            let (prefix, weights) = match method {
                DenoiseMethod::None => (Vec::new(), Vec::new()),
                m => {
                    let mut w = crate::weights::weights(m.default_schedule(), h, s, opts.d_est);
                    wire(&mut w);
                    (committed.clone(), w)
                }
            };
            let req = ChunkRequest {
                request_id: 1,
                t_obs_us: t_b,
                state: state_b.clone(),
                d_est: opts.d_est,
                s,
                h,
                prefix,
                weights,
                method: *method,
            };
            let mut b = policy.respond(&req, seed_b)?;
            wire(&mut b.frames);
            f(ChunkPair {
                method: label.clone(),
                layout: layout.clone(),
                a: a.frames.clone(),
                b: b.frames,
            });
        }
        state = state_b;
        t_obs = t_b;
    }
    Ok(())
}

/// [`reference_pairs`] aggregated: the analysis of the reference model.
///
/// # Errors
/// See [`reference_pairs`].
pub fn analyze_reference(
    policy: &ReferencePolicy,
    opts: &ReferenceOptions,
) -> Result<Analysis, AnalysisError> {
    let layout = reference_layout(policy.config(), opts.s, opts.d_est);
    let mut acc = ErrorAccumulator::new(layout)?;
    let mut err = None;
    reference_pairs(policy, opts, |pair| {
        if err.is_none() {
            err = acc.add_pair(&pair).err();
        }
    })?;
    if let Some(e) = err {
        return Err(e.into());
    }
    Ok(acc.finish())
}

/// Analyses recorded pairs; all must share the first pair's layout.
///
/// # Errors
/// `(index, error)` of the first pair that is malformed or does not match; `None` as index
/// when there is no pair at all (reported as [`PairError::Empty`]).
pub fn analyze_pairs(pairs: &[ChunkPair]) -> Result<Analysis, (Option<usize>, PairError)> {
    let first = pairs.first().ok_or((None, PairError::Empty))?;
    let mut acc = ErrorAccumulator::new(first.layout.clone()).map_err(|e| (Some(0), e))?;
    for (i, p) in pairs.iter().enumerate() {
        acc.add_pair(p).map_err(|e| (Some(i), e))?;
    }
    Ok(acc.finish())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layout() -> PairLayout {
        PairLayout {
            h: 4,
            dof: 2,
            s: 1,
            d_est: 1,
            groups: vec![GroupSpan {
                name: "x".into(),
                start: 0,
                len: 2,
            }],
        }
    }

    #[test]
    fn component_names() {
        assert_eq!(component_of("arm_left"), "arm");
        assert_eq!(component_of("torso"), "torso");
        let l = reference_layout(&ModelConfig::default_robot(), 4, 8);
        let names: Vec<String> = l.components().into_iter().map(|c| c.name).collect();
        assert_eq!(names, ["arm", "torso", "head", "gripper"]);
        let arm = &l.components()[0];
        assert_eq!(arm.dofs, (0..14).collect::<Vec<_>>());
        assert_eq!(l.components()[3].dofs, vec![18, 19]);
    }

    #[test]
    fn validation() {
        assert_eq!(layout().validate(), Ok(()));
        let mut l = layout();
        l.s = 4;
        assert_eq!(l.validate(), Err(PairError::Horizon { h: 4, s: 4 }));
        let mut l = layout();
        l.d_est = 3;
        assert_eq!(
            l.validate(),
            Err(PairError::DelayRegion {
                d_est: 3,
                overlap: 3
            })
        );
        let mut l = layout();
        l.groups[0].len = 3;
        assert_eq!(l.validate(), Err(PairError::Group { index: 0 }));
        let acc = ErrorAccumulator::new(layout());
        assert!(acc.is_ok());
        let mut acc = acc.unwrap();
        assert_eq!(
            acc.add("m", &[0.0; 7], &[0.0; 8]),
            Err(PairError::Length {
                side: Side::A,
                got: 7,
                want: 8
            })
        );
        let mut b = [0.0; 8];
        b[5] = f64::NAN;
        assert_eq!(
            acc.add("m", &[0.0; 8], &b),
            Err(PairError::NonFinite {
                side: Side::B,
                frame: 2,
                dof: 1
            })
        );
        assert_eq!(acc.pairs(), 0);
    }
}
