//! Golden outputs of the policy-side methods (docs/design.md §2, docs/protocol.md
//! "InferenceRequest") for the Python port in `python/src/seam_client/methods.py`.
//!
//! Two denoisers, each fully described by data in the file so that Python rebuilds them
//! without Rust:
//!
//! - `linear`: `v(x, τ) = (A₀ + τA₁)·x + b₀ + τb₁`, implemented here with its
//!   vector–Jacobian product `g = e + (1 − τ)·(A₀ + τA₁)ᵀe` (a Jacobian that is not
//!   symmetric, so the sampler's second vector–Jacobian product is what is mirrored, not
//!   `J·g`);
//! - `mixture`: the crate's [`TrajectoryMixture`] (component weights, means and per-DoF
//!   temporal covariances), whose prefix-conditioned model is what `train` samples.
//!
//! For each, the Euler sampler runs with fixed noise, plan, weights and steps for `none`,
//! `simple` and `infer` under every weight schedule, and `train` (the mixture only: the
//! delay region is the plan, the rest is sampled from the model conditioned on it, as
//! `ReferencePolicy::respond` does). The file also holds the weight vectors of every
//! schedule (with a committed plan shorter than the overlap, checked against the
//! controller's `Weights::ending_at`), the RTC guidance weight on a grid of τ, and probes
//! of both models' velocity and vector–Jacobian product.
//!
//! `SEAM_WRITE_GOLDEN=1 cargo test -p seam-policy --test golden_methods` (re)writes
//! `tests/golden/methods.json`; without it the test recomputes everything and fails unless
//! every number agrees with the file to 1e-12 (absolute) and every other value exactly.
#![allow(clippy::unwrap_used, clippy::indexing_slicing)]

use std::path::PathBuf;

use nalgebra::DMatrix;
use serde_json::{json, Map, Value};

use seam_controller::weights::Weights;
use seam_policy::noise::{fill_standard_normal, rng_for};
use seam_policy::{
    guidance_weight, integrate, weights, DenoiseError, Denoiser, GaussianComponent, Guidance,
    Prior, Schedule, TrajectoryMixture,
};

/// Frames per chunk.
const H: usize = 8;
/// Values per frame.
const DOF: usize = 2;
/// Execution horizon: the overlap is frames `[0, H − S)`.
const S: usize = 2;
/// Planned delay.
const D_EST: usize = 3;
/// Flattened chunk length.
const DIM: usize = H * DOF;
/// Largest absolute difference allowed between the file and a recomputation.
const TOLERANCE: f64 = 1e-12;

/// `v(x, τ) = (A₀ + τA₁)·x + b₀ + τb₁`, matrices row-major.
struct Linear {
    a0: Vec<f64>,
    a1: Vec<f64>,
    b0: Vec<f64>,
    b1: Vec<f64>,
}

impl Linear {
    fn new() -> Self {
        let scale = 0.8 / (DIM as f64).sqrt();
        let a0 = (0..DIM * DIM)
            .map(|k| {
                let (i, j) = (k / DIM, k % DIM);
                let diag = if i == j { -0.6 } else { 0.0 };
                diag + scale * (1.7 * i as f64 + 0.9 * j as f64 + 0.3).sin()
            })
            .collect();
        let a1 = (0..DIM * DIM)
            .map(|k| {
                let (i, j) = (k / DIM, k % DIM);
                0.5 * scale * (0.6 * i as f64 - 1.1 * j as f64 + 0.7).cos()
            })
            .collect();
        let b0 = (0..DIM).map(|i| 0.4 * (0.8 * i as f64).sin()).collect();
        let b1 = (0..DIM)
            .map(|i| 0.3 * (0.5 * i as f64 + 1.0).cos())
            .collect();
        Linear { a0, a1, b0, b1 }
    }

    fn a(&self, tau: f64, i: usize, j: usize) -> f64 {
        self.a0[i * DIM + j] + tau * self.a1[i * DIM + j]
    }

    /// Component `i` of `(A₀ + τA₁)·x`, or of `(A₀ + τA₁)ᵀ·x` with `transpose`.
    fn a_dot(&self, tau: f64, i: usize, x: &[f64], transpose: bool) -> f64 {
        x.iter()
            .enumerate()
            .map(|(j, xj)| {
                let a = if transpose {
                    self.a(tau, j, i)
                } else {
                    self.a(tau, i, j)
                };
                a * xj
            })
            .sum()
    }

    /// Every vector is `DIM` long and `τ ∈ [0, 1]`.
    fn check(tau: f64, vectors: &[&[f64]]) -> Result<(), DenoiseError> {
        if vectors.iter().any(|v| v.len() != DIM) {
            return Err(DenoiseError::Shape);
        }
        if !(0.0..=1.0).contains(&tau) {
            return Err(DenoiseError::Tau);
        }
        Ok(())
    }

    fn to_json(&self) -> Value {
        json!({
            "kind": "linear",
            "formula": "v(x, tau) = (A0 + tau*A1) x + b0 + tau*b1, matrices row-major dim x dim",
            "dim": DIM,
            "A0": self.a0,
            "A1": self.a1,
            "b0": self.b0,
            "b1": self.b1,
        })
    }
}

impl Denoiser for Linear {
    fn dim(&self) -> usize {
        DIM
    }

    fn velocity(&self, x: &[f64], tau: f64, v: &mut [f64]) -> Result<(), DenoiseError> {
        Linear::check(tau, &[x, v])?;
        for (i, vi) in v.iter_mut().enumerate() {
            *vi = self.a_dot(tau, i, x, false) + self.b0[i] + tau * self.b1[i];
        }
        Ok(())
    }

    /// `x̂₁ = x + (1 − τ)·v`, so `eᵀ∂x̂₁/∂x = e + (1 − τ)·(A₀ + τA₁)ᵀe`.
    fn vjp(&self, x: &[f64], tau: f64, e: &[f64], g: &mut [f64]) -> Result<(), DenoiseError> {
        Linear::check(tau, &[x, e, g])?;
        for (j, gj) in g.iter_mut().enumerate() {
            *gj = e[j] + (1.0 - tau) * self.a_dot(tau, j, e, true);
        }
        Ok(())
    }
}

/// The mixture's components as given: weights (not normalised), means, covariances.
fn mixture_components() -> Vec<GaussianComponent> {
    // Squared-exponential kernels whose spread grows along the chunk, about one unit: wide
    // enough that RTC's least-squares cap N·α takes effect at some steps.
    let kernel = |amp: f64, ell: f64, f0: f64| {
        let sigma = |j: usize| amp * (f0 + (1.0 - f0) * j as f64 / (H - 1) as f64);
        DMatrix::from_fn(H, H, |i, j| {
            let d = i as f64 - j as f64;
            let k = (-0.5 * d * d / (ell * ell)).exp() + if i == j { 1e-3 } else { 0.0 };
            sigma(i) * sigma(j) * k
        })
    };
    let mean = |a: f64, b: f64, slope: f64| -> Vec<f64> {
        (0..H)
            .flat_map(|j| {
                let j = j as f64;
                [a + slope * j, b - 0.5 * slope * j + 0.1 * (0.7 * j).sin()]
            })
            .collect()
    };
    vec![
        GaussianComponent {
            weight: 0.6,
            mean: mean(0.3, -0.2, 0.12),
            cov: vec![kernel(1.3, 2.5, 0.4), kernel(0.8, 2.0, 0.3)],
        },
        GaussianComponent {
            weight: 0.4,
            mean: mean(-0.9, 0.7, -0.08),
            cov: vec![kernel(0.9, 1.5, 0.5), kernel(1.1, 3.0, 0.25)],
        },
    ]
}

fn mixture_json(components: &[GaussianComponent]) -> Value {
    let comps: Vec<Value> = components
        .iter()
        .map(|c| {
            let cov: Vec<Vec<f64>> = c
                .cov
                .iter()
                .map(|m| {
                    (0..H)
                        .flat_map(|i| (0..H).map(move |j| m[(i, j)]))
                        .collect()
                })
                .collect();
            json!({ "weight": c.weight, "mean": c.mean, "cov": cov })
        })
        .collect();
    json!({
        "kind": "mixture",
        "formula": "Gaussian mixture over frames x dof chunks (frame-major); per component: \
                    weight (normalised over components), mean (frames*dof), cov: one \
                    frames x frames row-major temporal covariance per DoF (DoFs independent); \
                    x_tau ~ N(tau*mu, tau^2*Sigma + (1-tau)^2*I), \
                    E[x1|x_tau,k] = mu + tau*Sigma*C^-1 (x_tau - tau*mu), \
                    v = (E[x1|x_tau] - x_tau)/(1 - tau), responsibilities from the \
                    likelihood of x_tau (docs/design.md section 6)",
        "frames": H,
        "dof": DOF,
        "components": comps,
    })
}

/// Rounds to the nearest f32, as plans and weights travel on the wire.
fn f32_round(x: f64) -> f64 {
    f64::from(x as f32)
}

fn noise(seed: u64, n: usize) -> Vec<f64> {
    let mut x = vec![0.0; n];
    fill_standard_normal(&mut rng_for(seed, 0), &mut x);
    x
}

/// The committed plan over frames `[0, p)` (f32-exact values).
fn plan(p: usize) -> Vec<f64> {
    (0..p * DOF)
        .map(|k| {
            let (j, d) = ((k / DOF) as f64, (k % DOF) as f64);
            f32_round(0.6 + 0.15 * j - 1.1 * d + 0.2 * (1.3 * j + 2.0 * d).sin())
        })
        .collect()
}

/// The weights the controller sends with a plan of `p` frames (docs/protocol.md): the
/// schedule with `end = min(H − S, p)` (over the whole overlap, and unused, with no plan),
/// rounded to f32 as on the wire.
fn wire_weights(schedule: Schedule, p: usize) -> Vec<f64> {
    let s = if p > 0 && p < H - S { H - p } else { S };
    weights(schedule, H, s, D_EST)
        .into_iter()
        .map(f32_round)
        .collect()
}

/// One sampler run of the file.
struct Case {
    name: String,
    model: &'static str,
    method: &'static str,
    schedule: Schedule,
    steps: usize,
    beta: f64,
    d_est: usize,
    plan_frames: usize,
    seed: u64,
}

fn run_case(c: &Case, linear: &Linear, mixture: &TrajectoryMixture) -> Value {
    let y = plan(c.plan_frames);
    let w = wire_weights(c.schedule, c.plan_frames);
    let x0 = noise(c.seed, DIM);
    let prior = Prior {
        plan: &y,
        weights: &w,
        dof: DOF,
    };
    let guidance = match c.method {
        "none" => Guidance::None,
        "simple" => Guidance::Simple(prior),
        "infer" => Guidance::Infer {
            prior,
            beta: c.beta,
        },
        _ => Guidance::None,
    };
    let model: &dyn Denoiser = match c.model {
        "linear" => linear,
        _ => mixture,
    };
    let out = if c.method == "train" {
        // ReferencePolicy::respond's train: p = min(d_est, plan frames, H); the first p frames
        // are the plan; the rest is sampled from the model conditioned on them, here from the
        // case's noise over the remaining frames.
        let p = c.d_est.min(c.plan_frames).min(H);
        let mut out = y[..p * DOF].to_vec();
        if p < H {
            let cond = mixture.condition_on_prefix(&y[..p * DOF], p).unwrap();
            let mut rest = x0[p * DOF..].to_vec();
            integrate(&cond, c.steps, &Guidance::None, &mut rest).unwrap();
            out.extend(rest);
        }
        out
    } else {
        let mut x = x0.clone();
        integrate(model, c.steps, &guidance, &mut x).unwrap();
        x
    };
    json!({
        "name": c.name,
        "model": c.model,
        "method": c.method,
        "schedule": c.schedule.as_str(),
        "steps": c.steps,
        "beta": c.beta,
        "h": H,
        "s": S,
        "dof": DOF,
        "d_est": c.d_est,
        "plan_frames": c.plan_frames,
        "plan": y,
        "weights": w,
        "noise": x0,
        "output": out,
    })
}

fn cases() -> Vec<Case> {
    let full = H - S;
    // (model, method, schedule, steps, β, d_est, plan frames, name tag), in the file's order.
    let mut rows = Vec::new();
    for model in ["linear", "mixture"] {
        rows.push((model, "none", Schedule::Ones, 8, 0.0, D_EST, 0, ""));
        for schedule in Schedule::ALL {
            rows.push((model, "simple", schedule, 8, 0.0, D_EST, full, ""));
            rows.push((model, "infer", schedule, 8, 5.0, D_EST, full, ""));
        }
        #[rustfmt::skip]
        let special = [
            // A committed plan shorter than the overlap: the ramp ends with it.
            (model, "simple", Schedule::Linear, 5, 0.0, D_EST, 4, "/short-plan"),
            (model, "infer", Schedule::Exp, 5, 5.0, D_EST, 4, "/short-plan"),
            // β binding, one step (only τ = 0, where r = min(β, N·α)), many steps.
            (model, "infer", Schedule::Exp, 10, 1.0, D_EST, full, "/beta-1"),
            (model, "infer", Schedule::Ones, 1, 5.0, D_EST, full, "/one-step"),
            (model, "infer", Schedule::Exp, 24, 5.0, D_EST, full, "/24-steps"),
        ];
        rows.extend(special);
    }
    // train: p = min(d_est, plan frames).
    #[rustfmt::skip]
    let train = [
        ("mixture", "train", Schedule::Step, 8, 0.0, D_EST, full, ""),
        ("mixture", "train", Schedule::Step, 8, 0.0, 0, full, "/d0"),
        ("mixture", "train", Schedule::Step, 8, 0.0, 7, full, "/d-beyond-plan"),
        ("mixture", "train", Schedule::Step, 8, 0.0, D_EST, 2, "/short-plan"),
        ("mixture", "train", Schedule::Step, 8, 0.0, 5, 4, "/d5-plan4"),
    ];
    rows.extend(train);
    rows.into_iter()
        .zip(101..)
        .map(
            |((model, method, schedule, steps, beta, d_est, plan_frames, tag), seed)| Case {
                name: format!("{model}/{method}/{schedule}{tag}"),
                model,
                method,
                schedule,
                steps,
                beta,
                d_est,
                plan_frames,
                seed,
            },
        )
        .collect()
}

/// Every schedule's weights for a set of `(h, s, d_est, end)`, with `end` the committed
/// plan's length (`null`: the overlap).
fn weights_json() -> Value {
    let combos: [(usize, usize, usize, Option<usize>); 14] = [
        (10, 4, 2, None),
        (24, 4, 8, None),
        (24, 4, 8, Some(12)),
        (24, 4, 8, Some(8)),
        (24, 4, 8, Some(20)),
        (24, 4, 8, Some(24)),
        (24, 4, 8, Some(5)),
        (24, 4, 8, Some(0)),
        (6, 2, 0, None),
        (6, 2, 9, None),
        (8, 2, 3, Some(4)),
        (5, 5, 2, None),
        (4, 6, 1, None),
        (1, 1, 0, None),
    ];
    let mut out = Vec::new();
    for schedule in Schedule::ALL {
        for (h, s, d_est, end) in combos {
            // The controller's rule (controller/src/weights.rs, `ending_at`): a plan ending
            // at `end < h − s` gives the schedule with execution horizon h − end.
            let s_eff = match end {
                Some(e) if e < h.saturating_sub(s) => h - e,
                _ => s,
            };
            let w = weights(schedule, h, s_eff, d_est);
            let mut ctl = Weights::new(schedule, h, s, d_est);
            if let Some(e) = end {
                ctl = ctl.ending_at(e);
            }
            for (i, (a, b)) in w.iter().zip(ctl.as_slice()).enumerate() {
                assert_eq!(
                    *a as f32, *b,
                    "{schedule} h {h} s {s} d {d_est} end {end:?} frame {i}"
                );
            }
            out.push(json!({
                "schedule": schedule.as_str(),
                "h": h,
                "s": s,
                "d_est": d_est,
                "end": end,
                "weights": w,
            }));
        }
    }
    Value::Array(out)
}

fn guidance_json() -> Value {
    let taus = [
        0.0, 1e-300, 0.01, 0.1, 0.125, 0.25, 0.5, 0.75, 0.9, 0.99, 1.0,
    ];
    let rows: Vec<Value> = [5.0, 1.0, 0.0]
        .iter()
        .flat_map(|&beta| {
            taus.iter().map(
                move |&tau| json!({ "tau": tau, "beta": beta, "r": guidance_weight(tau, beta) }),
            )
        })
        .collect();
    Value::Array(rows)
}

/// Velocity and vector–Jacobian product of both models (and of the conditioned mixture) at
/// a few points, to tell a model rebuilt wrongly from a method ported wrongly.
fn probes_json(linear: &Linear, mixture: &TrajectoryMixture) -> Value {
    let mut out = Vec::new();
    for (k, &tau) in [0.0, 0.3, 0.7, 0.95].iter().enumerate() {
        let x = noise(500 + k as u64, DIM);
        let e = noise(600 + k as u64, DIM);
        for (name, model) in [
            ("linear", linear as &dyn Denoiser),
            ("mixture", mixture as &dyn Denoiser),
        ] {
            let mut v = vec![0.0; DIM];
            let mut g = vec![0.0; DIM];
            model.velocity(&x, tau, &mut v).unwrap();
            model.vjp(&x, tau, &e, &mut g).unwrap();
            out.push(json!({
                "model": name, "tau": tau, "prefix_frames": 0,
                "x": x, "e": e, "v": v, "vjp": g,
            }));
        }
        let p = 3;
        let y = plan(p);
        let cond = mixture.condition_on_prefix(&y, p).unwrap();
        let n = (H - p) * DOF;
        let mut v = vec![0.0; n];
        cond.velocity(&x[..n], tau, &mut v).unwrap();
        out.push(json!({
            "model": "mixture", "tau": tau, "prefix_frames": p, "prefix": y,
            "x": x[..n].to_vec(), "v": v,
        }));
    }
    Value::Array(out)
}

fn golden() -> Value {
    let linear = Linear::new();
    let components = mixture_components();
    let mixture = TrajectoryMixture::new(H, DOF, &components).unwrap();
    let cases: Vec<Value> = cases()
        .iter()
        .map(|c| run_case(c, &linear, &mixture))
        .collect();
    json!({
        "about": "Golden inputs and outputs of seam-policy's Euler sampler and its methods \
                  (none, simple, infer, train) and of the weight schedules; written by \
                  policy/tests/golden_methods.rs (SEAM_WRITE_GOLDEN=1), read by \
                  python/tests/test_methods.py. Chunks are flattened frame-major. The \
                  sampler: tau_i = i/steps, x <- x + v/steps (docs/design.md section 2).",
        "h": H,
        "s": S,
        "dof": DOF,
        "d_est": D_EST,
        "models": { "linear": linear.to_json(), "mixture": mixture_json(&components) },
        "weights": weights_json(),
        "guidance_weight": guidance_json(),
        "probes": probes_json(&linear, &mixture),
        "cases": cases,
    })
}

/// JSON with objects indented and arrays of numbers on one line each.
fn render(v: &Value, indent: usize, out: &mut String) {
    match v {
        Value::Object(m) => {
            let entries = m.iter().map(|(key, val)| (Some(key), val));
            render_lines(('{', '}'), entries, indent, out);
        }
        Value::Array(a) if a.iter().all(|x| !x.is_object() && !x.is_array()) => {
            out.push('[');
            for (k, x) in a.iter().enumerate() {
                if k > 0 {
                    out.push_str(", ");
                }
                out.push_str(&x.to_string());
            }
            out.push(']');
        }
        Value::Array(a) => render_lines(('[', ']'), a.iter().map(|x| (None, x)), indent, out),
        other => out.push_str(&other.to_string()),
    }
}

/// An object's entries (key and value) or an array's values, one a line indented by
/// `indent + 2`, between `open` and `close`.
fn render_lines<'a>(
    (open, close): (char, char),
    items: impl ExactSizeIterator<Item = (Option<&'a String>, &'a Value)>,
    indent: usize,
    out: &mut String,
) {
    let n = items.len();
    out.push(open);
    out.push('\n');
    for (k, (key, val)) in items.enumerate() {
        out.push_str(&" ".repeat(indent + 2));
        if let Some(key) = key {
            out.push_str(&Value::String(key.clone()).to_string());
            out.push_str(": ");
        }
        render(val, indent + 2, out);
        out.push_str(if k + 1 < n { ",\n" } else { "\n" });
    }
    out.push_str(&" ".repeat(indent));
    out.push(close);
}

/// Where [`compare`] is: the largest numeric difference so far and the first mismatch.
#[derive(Default)]
struct Diff {
    max: f64,
    first: Option<String>,
}

impl Diff {
    fn fail(&mut self, path: &str, why: String) {
        if self.first.is_none() {
            self.first = Some(format!("{path}: {why}"));
        }
    }
}

/// Compares `got` with `want` (the file): numbers to [`TOLERANCE`], everything else exactly.
fn compare(path: &str, got: &Value, want: &Value, diff: &mut Diff) {
    match (got, want) {
        (Value::Number(a), Value::Number(b)) => {
            let (a, b) = (
                a.as_f64().unwrap_or(f64::NAN),
                b.as_f64().unwrap_or(f64::NAN),
            );
            let d = (a - b).abs();
            if d.is_nan() || d > TOLERANCE {
                diff.fail(path, format!("{a:e} vs {b:e} in the file (|diff| {d:e})"));
            }
            if d.is_finite() {
                diff.max = diff.max.max(d);
            }
        }
        (Value::Array(a), Value::Array(b)) => {
            if a.len() != b.len() {
                diff.fail(
                    path,
                    format!("{} values vs {} in the file", a.len(), b.len()),
                );
                return;
            }
            for (k, (x, y)) in a.iter().zip(b).enumerate() {
                compare(&format!("{path}[{k}]"), x, y, diff);
            }
        }
        (Value::Object(a), Value::Object(b)) => {
            let keys = |m: &Map<String, Value>| m.keys().cloned().collect::<Vec<_>>();
            if keys(a) != keys(b) {
                diff.fail(
                    path,
                    format!("keys {:?} vs {:?} in the file", keys(a), keys(b)),
                );
                return;
            }
            for (k, x) in a {
                compare(&format!("{path}.{k}"), x, &b[k], diff);
            }
        }
        (a, b) if a == b => {}
        (a, b) => diff.fail(path, format!("{a} vs {b} in the file")),
    }
}

#[test]
fn golden_methods() {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/golden/methods.json");
    let got = golden();
    if std::env::var("SEAM_WRITE_GOLDEN").as_deref() == Ok("1") {
        let mut text = String::new();
        render(&got, 0, &mut text);
        text.push('\n');
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, text).unwrap();
        // What was written reads back to what was computed.
        let back: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        assert_eq!(back, got);
        println!("wrote {}", path.display());
        return;
    }
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| {
        panic!(
            "{}: {e} (write it with SEAM_WRITE_GOLDEN=1 cargo test -p seam-policy --test golden_methods)",
            path.display()
        )
    });
    let want: Value = serde_json::from_str(&text).unwrap();
    let mut diff = Diff::default();
    compare("$", &got, &want, &mut diff);
    println!("largest |recomputed - file| {:e}", diff.max);
    if let Some(why) = diff.first {
        panic!("golden file differs (tolerance {TOLERANCE:e}): {why}");
    }
}
