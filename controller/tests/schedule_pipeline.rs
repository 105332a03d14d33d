//! Requests in flight and the seam of the policy-side methods, measured on the scheduler
//! alone in virtual time.
//!
//! The source mirrors `seam sim`'s scripted source: every DoF follows a sum of sines; a chunk
//! samples it at t_obs + j·Δ plus a per-chunk offset that grows along the chunk (five times
//! larger in 10 % of the chunks); the policy-side methods honour the committed plan as an
//! ideal policy would (w·plan + (1 − w)·prediction over the plan); delays are log-normal
//! around d_est − 0.6 frames with a heavy tail (5 %: + Exp(300 ms); 2 %: + 1.5 s, stale) and
//! 0–10 ms of jitter. A second truth adds a component the chunks cannot foresee (they hold
//! its value at t_obs), so that executing older predictions costs tracking error.
//!
//! The seam is measured as `seam sim` does: the largest change over revolute joints of the
//! reference at the tick a chunk is switched in. `Exhausted` counts the times the plan ran
//! out (an underrun in the controller). `cargo test -p seam-controller --test
//! schedule_pipeline -- --nocapture` prints the comparison.
#![allow(clippy::indexing_slicing)]

use seam_controller::config::{RobotConfig, Unit, MAX_DOF};
use seam_controller::schedule::{Method, Pipeline, PlanStatus, Scheduler};
use seam_hal::{Duration, Instant};

/// SplitMix64: small, seeded, portable.
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }
    fn bernoulli(&mut self, p: f64) -> bool {
        self.uniform() < p
    }
    fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.uniform();
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

#[derive(Clone, Debug)]
struct Wave {
    center: f64,
    terms: [(f64, f64, f64); 3],
    /// The part chunks cannot foresee: amplitude, angular frequency, phase.
    surprise: (f64, f64, f64),
    min: f64,
    max: f64,
    range: f64,
}

/// `a·sin(w·t + p)` of one (amplitude, angular frequency, phase) term.
fn sine((a, w, p): (f64, f64, f64), t: f64) -> f64 {
    a * (w * t + p).sin()
}

impl Wave {
    fn known(&self, t: f64) -> f64 {
        self.center + self.terms.iter().map(|term| sine(*term, t)).sum::<f64>()
    }
    fn truth(&self, t: f64) -> f64 {
        self.known(t) + sine(self.surprise, t)
    }
}

/// Median delay, frames: `seam sim`'s d_est − 0.6 for the default d_est = 8, whatever d_est
/// the case plans with.
const MEDIAN_DELAY_FRAMES: f64 = 7.4;

/// What the source does with the committed plan.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Policy {
    /// Honours the plan it is sent (what `seam sim`'s source does).
    Plain,
    /// Also knows the chunks it sent before and when they reach the controller, and puts
    /// them over the plan from their arrival on: the plan as it will stand.
    Composing,
}

struct Sent {
    t_obs: f64,
    arrival: f64,
    frames: Vec<f32>,
}

struct Source {
    waves: Vec<Wave>,
    rng: Rng,
    h: usize,
    s: usize,
    frame_s: f64,
    median_delay_s: f64,
    policy: Policy,
    sent: Vec<Sent>,
}

impl Source {
    fn new(cfg: &RobotConfig, seed: u64, surprise: bool, policy: Policy) -> Source {
        let mut rng = Rng(seed ^ 0x5ea3_c0de);
        let waves = cfg
            .joints()
            .map(|j| {
                let l = j.joint.limits;
                let range = l.max - l.min;
                let mut terms = [(0.0, 0.0, 0.0); 3];
                for (k, t) in terms.iter_mut().enumerate() {
                    let w = rng.range(0.3, 1.2) / (k as f64 + 1.0).sqrt();
                    let a = (0.12 * range)
                        .min(l.vmax / (6.0 * w))
                        .min(l.amax / (6.0 * w * w))
                        .min(l.jmax / (6.0 * w * w * w));
                    *t = (a, w, rng.range(0.0, std::f64::consts::TAU));
                }
                let w = rng.range(1.0, 2.0);
                let a = if surprise {
                    (0.02 * range).min(l.vmax / (6.0 * w))
                } else {
                    0.0
                };
                Wave {
                    center: (l.min + l.max) / 2.0,
                    terms,
                    surprise: (a, w, rng.range(0.0, std::f64::consts::TAU)),
                    min: l.min,
                    max: l.max,
                    range,
                }
            })
            .collect();
        Source {
            waves,
            rng,
            h: cfg.h,
            s: cfg.s,
            frame_s: 1.0 / f64::from(cfg.frame_hz),
            median_delay_s: MEDIAN_DELAY_FRAMES / f64::from(cfg.frame_hz),
            policy,
            sent: Vec::new(),
        }
    }

    fn delay_s(&mut self) -> f64 {
        let mut d = self.median_delay_s * (0.08 * self.rng.normal()).exp();
        if self.rng.bernoulli(0.05) {
            d += -0.3 * (1.0 - self.rng.uniform()).ln();
        }
        if self.rng.bernoulli(0.02) {
            d += 1.5;
        }
        d + self.rng.range(0.0, 0.010)
    }

    /// The prior the chunk honours: the controller's plan, or the plan as it will stand.
    fn prior(&self, t_obs: f64, plan: &[f32], plan_frames: usize) -> Vec<f32> {
        let dof = self.waves.len();
        let mut y = plan.to_vec();
        if self.policy == Policy::Composing {
            let stale_s = (self.h - self.s) as f64 * self.frame_s;
            // In observation order: each chunk is executed from its arrival until a newer one
            // arrives; one that arrives after a newer one is superseded, never executed.
            for (n, c) in self.sent.iter().enumerate() {
                let overtaken = self.sent[n + 1..].iter().any(|o| o.arrival < c.arrival);
                if c.arrival <= t_obs || c.arrival - c.t_obs >= stale_s || overtaken {
                    continue;
                }
                for j in 0..plan_frames {
                    let t = t_obs + j as f64 * self.frame_s;
                    if t < c.arrival {
                        continue;
                    }
                    let x = (t - c.t_obs) / self.frame_s;
                    let i = x.round() as usize;
                    if (x - i as f64).abs() > 1e-6 || i >= self.h {
                        continue;
                    }
                    y[j * dof..(j + 1) * dof].copy_from_slice(&c.frames[i * dof..(i + 1) * dof]);
                }
            }
        }
        y
    }

    fn respond(&mut self, t_obs: f64, plan: &[f32], weights: &[f32]) -> (Vec<f32>, f64) {
        let dof = self.waves.len();
        let plan_frames = plan.len() / dof.max(1);
        let prior = self.prior(t_obs, plan, plan_frames);
        let big = self.rng.bernoulli(0.1);
        let scale = if big { 5.0 } else { 1.0 } * 0.01;
        let offsets: Vec<f64> = (0..dof)
            .map(|d| scale * self.waves[d].range * self.rng.normal())
            .collect();
        let mut frames = Vec::with_capacity(self.h * dof);
        for j in 0..self.h {
            let grow = 0.3 + 0.7 * j as f64 / self.h as f64;
            let t = t_obs + j as f64 * self.frame_s;
            for (d, w) in self.waves.iter().enumerate() {
                let mut x = w.known(t) + sine(w.surprise, t_obs) + offsets[d] * grow;
                if j < plan_frames {
                    let wt = f64::from(weights.get(j).copied().unwrap_or(0.0));
                    x = wt * f64::from(prior[j * dof + d]) + (1.0 - wt) * x;
                }
                frames.push(x.clamp(w.min, w.max) as f32);
            }
        }
        let delay = self.delay_s();
        if self.policy == Policy::Composing {
            self.sent.push(Sent {
                t_obs,
                arrival: t_obs + delay,
                frames: frames.clone(),
            });
            if self.sent.len() > 8 {
                self.sent.remove(0);
            }
        }
        (frames, delay)
    }
}

#[derive(Clone, Copy, Debug, Default)]
struct Stats {
    switches: u64,
    jump_sum: f64,
    jump_max: f64,
    executed: u64,
    skipped: u64,
    stale: u64,
    exhausted: u64,
    track_sq: f64,
    track_n: u64,
    jerk_sq: f64,
    jerk_n: u64,
}

impl Stats {
    fn add(&mut self, o: &Stats) {
        self.switches += o.switches;
        self.jump_sum += o.jump_sum;
        self.jump_max = self.jump_max.max(o.jump_max);
        self.executed += o.executed;
        self.skipped += o.skipped;
        self.stale += o.stale;
        self.exhausted += o.exhausted;
        self.track_sq += o.track_sq;
        self.track_n += o.track_n;
        self.jerk_sq += o.jerk_sq;
        self.jerk_n += o.jerk_n;
    }
    fn seam_mean(&self) -> f64 {
        self.jump_sum / self.switches.max(1) as f64
    }
    fn tracking(&self) -> f64 {
        (self.track_sq / self.track_n.max(1) as f64).sqrt()
    }
    fn jerk(&self) -> f64 {
        (self.jerk_sq / self.jerk_n.max(1) as f64).sqrt()
    }
}

#[derive(Clone, Copy, Debug)]
struct Case {
    method: Method,
    pipeline: Pipeline,
    policy: Policy,
    s: usize,
    d_est: usize,
    surprise: bool,
}

impl Case {
    fn new(method: Method, pipeline: Pipeline) -> Case {
        Case {
            method,
            pipeline,
            policy: Policy::Plain,
            s: 4,
            d_est: 8,
            surprise: false,
        }
    }
}

fn run(case: Case, seed: u64, seconds: f64) -> Stats {
    let mut cfg = RobotConfig::bimanual();
    cfg.s = case.s;
    cfg.d_est = case.d_est;
    assert!(cfg.validate().is_ok());
    let dof = cfg.dof();
    let revolute: Vec<bool> = cfg.joints().map(|j| j.joint.unit == Unit::Rad).collect();
    let mut sched = Scheduler::with_pipeline(&cfg, case.method, case.pipeline);
    let mut src = Source::new(&cfg, seed, case.surprise, case.policy);
    let dt = Duration::from_micros(cfg.servo_period_us() as i64);
    let dt_s = dt.as_micros() as f64 * 1e-6;
    let start = Instant::from_millis(1_000);
    let end = start + Duration::from_micros((seconds * 1e6) as i64);
    let mut pending: Vec<(Instant, u32, Instant, Vec<f32>)> = Vec::new();
    let mut st = Stats::default();
    let hold = [0.0f64; MAX_DOF];
    let (mut before, mut after, mut out) = ([0.0; MAX_DOF], [0.0; MAX_DOF], [0.0; MAX_DOF]);
    // Reference history per DoF for the jerk (third difference), reset around switches.
    let mut hist: Vec<[f64; 4]> = vec![[0.0; 4]; dof];
    let mut valid = 0u32;
    let mut was_exhausted = false;
    let mut now = start;
    while now < end {
        pending.sort_by_key(|(t, id, _, _)| (*t, *id));
        let mut switched = false;
        while pending.first().is_some_and(|(t, ..)| *t <= now) {
            let (t_arr, id, t_obs, frames) = pending.remove(0);
            let had_plan = sched.plan().is_some();
            let _ = sched.reference(now, &hold, &mut before);
            let ok = sched
                .check_frames(id, t_obs, &frames, false)
                .and_then(|chunk| sched.on_chunk(t_arr, &chunk))
                .is_ok();
            // The reference jumps when the first plan replaces the hold: not a jerk sample.
            switched |= ok;
            if ok && had_plan {
                let _ = sched.reference(now, &hold, &mut after);
                let jump = (0..dof)
                    .filter(|d| revolute[*d])
                    .map(|d| (after[d] - before[d]).abs())
                    .fold(0.0, f64::max);
                st.switches += 1;
                st.jump_sum += jump;
                st.jump_max = st.jump_max.max(jump);
            }
        }
        let status = sched.reference(now, &hold, &mut out);
        let exhausted = status == PlanStatus::Exhausted;
        if exhausted && !was_exhausted {
            st.exhausted += 1;
        }
        was_exhausted = exhausted;
        if switched {
            valid = 0;
        }
        let t = (now.as_micros() as f64) * 1e-6;
        if status == PlanStatus::Active {
            for d in (0..dof).filter(|d| revolute[*d]) {
                st.track_sq += (out[d] - src.waves[d].truth(t)).powi(2);
                st.track_n += 1;
            }
        }
        for (d, h) in hist.iter_mut().enumerate() {
            *h = [h[1], h[2], h[3], out[d]];
        }
        valid += 1;
        if valid >= 4 && status == PlanStatus::Active {
            for (d, h) in hist.iter().enumerate().filter(|(d, _)| revolute[*d]) {
                let _ = d;
                let j = (h[3] - 3.0 * h[2] + 3.0 * h[1] - h[0]) / (dt_s * dt_s * dt_s);
                st.jerk_sq += j * j;
                st.jerk_n += 1;
            }
        }
        sched.poll(now, true);
        if let Some(r) = sched.take_request() {
            let (id, t_obs) = (r.id, r.t_obs);
            let plan = r.plan.to_vec();
            let weights = r.weights.to_vec();
            let (frames, delay) = src.respond(t_obs.as_micros() as f64 * 1e-6, &plan, &weights);
            let t_arr = t_obs + Duration::from_micros((delay * 1e6) as i64);
            pending.push((t_arr, id, t_obs, frames));
        }
        now += dt;
    }
    let c = sched.counters();
    st.executed = u64::from(c.executed);
    st.skipped = u64::from(c.skipped);
    st.stale = u64::from(c.stale);
    st
}

const SEEDS: u64 = 6;
const SECONDS: f64 = 40.0;

fn measure(case: Case) -> Stats {
    let mut total = Stats::default();
    for seed in 1..=SEEDS {
        total.add(&run(case, seed, SECONDS));
    }
    total
}

fn row(out: &mut String, label: &str, case: Case, st: &Stats) {
    out.push_str(&format!(
        "{:<12} {:<12} {:<10} {:>2} {:>2} {:>5} {:>5} {:>5} {:>5} {:>4} {:>9.4} {:>9.4} {:>9.4} {:>9.2}\n",
        label,
        case.method.as_str(),
        if case.policy == Policy::Composing {
            "composing"
        } else {
            "plain"
        },
        case.s,
        case.d_est,
        st.switches,
        st.executed,
        st.skipped,
        st.stale,
        st.exhausted,
        st.seam_mean(),
        st.jump_max,
        st.tracking(),
        st.jerk(),
    ));
}

fn header(title: &str) -> String {
    format!(
        "\n{title} ({SEEDS} seeds × {SECONDS} s)\n{:<12} {:<12} {:<10} {:>2} {:>2} {:>5} {:>5} {:>5} {:>5} {:>4} {:>9} {:>9} {:>9} {:>9}\n",
        "pipeline",
        "method",
        "source",
        "s",
        "d",
        "swtch",
        "exec",
        "skip",
        "stale",
        "exh",
        "seam_mean",
        "seam_max",
        "track",
        "ref_jerk"
    )
}

const POLICY_SIDE: [Method; 3] = [Method::Simple, Method::Infer, Method::Train];

/// Measures `cases`, prints the table, returns the figures in order.
fn table(title: &str, cases: &[(&str, Case)]) -> Vec<Stats> {
    let mut out = header(title);
    let stats: Vec<Stats> = cases
        .iter()
        .map(|(label, c)| {
            let st = measure(*c);
            row(&mut out, label, *c, &st);
            st
        })
        .collect();
    println!("{out}");
    stats
}

/// The finding: with two requests in flight the policy-side methods commit to a plan that
/// is replaced before their chunk is executed, and their seam is that of `async`. With one
/// in flight (s = d_est = 8) the seam shrinks, but a single lost chunk lets the plan run out.
#[test]
fn two_in_flight_undo_the_committed_plan() {
    let mut cases = vec![
        ("-", Case::new(Method::Async, Pipeline::InForce)),
        ("-", Case::new(Method::AsyncBlend, Pipeline::InForce)),
    ];
    for m in POLICY_SIDE {
        let c = Case::new(m, Pipeline::InForce);
        cases.push(("in-force", c));
        cases.push(("in-force", Case { s: 8, ..c }));
    }
    let st = table(
        "in-force plan, s = 4 (two in flight) and s = 8 (one)",
        &cases,
    );
    let asy = st[0];
    for (i, m) in POLICY_SIDE.iter().enumerate() {
        let (two, one) = (st[2 + 2 * i], st[3 + 2 * i]);
        assert!(
            two.seam_mean() > 0.8 * asy.seam_mean(),
            "{m}: {} vs async {}",
            two.seam_mean(),
            asy.seam_mean()
        );
        if *m != Method::Train {
            assert!(one.seam_mean() < 0.6 * two.seam_mean(), "{m}");
        }
        assert_eq!(two.exhausted, 0, "{m}");
        assert!(one.exhausted > 0, "{m}: one in flight never ran out");
    }
}

/// Every pipeline for the policy-side methods at s = 4, and a policy that composes the plan
/// itself from the chunks it sent.
#[test]
fn pipelines_compared() {
    let mut cases = Vec::new();
    for m in POLICY_SIDE {
        for p in Pipeline::ALL {
            cases.push((p.as_str(), Case::new(m, p)));
        }
        for p in Pipeline::ALL {
            let c = Case {
                policy: Policy::Composing,
                ..Case::new(m, p)
            };
            cases.push((p.as_str(), c));
        }
    }
    let st = table("pipelines, s = 4", &cases);
    let per = Pipeline::ALL.len() + 2;
    for (i, m) in POLICY_SIDE.iter().enumerate() {
        let get = |p: Pipeline| {
            let j = Pipeline::ALL.iter().position(|q| *q == p).unwrap();
            st[i * per + j]
        };
        let in_force = get(Pipeline::InForce);
        let cond = get(Pipeline::Conditioned);
        let factor = if *m == Method::Train { 0.8 } else { 0.4 };
        assert!(
            cond.seam_mean() < factor * in_force.seam_mean(),
            "{m}: conditioned {} vs in-force {}",
            cond.seam_mean(),
            in_force.seam_mean()
        );
        assert!(cond.jump_max < 0.8 * in_force.jump_max, "{m}");
        assert!(cond.skipped > 0, "{m}: nothing skipped");
        assert_eq!(cond.exhausted, in_force.exhausted, "{m}: the plan ran out");
    }
}

/// What executing older predictions costs when the truth holds something the chunks cannot
/// foresee: tracking error against the truth, per pipeline.
#[test]
fn pipelines_against_an_unforeseen_truth() {
    let surprise = |c: Case| Case {
        surprise: true,
        ..c
    };
    let mut cases = vec![
        ("-", surprise(Case::new(Method::Async, Pipeline::InForce))),
        (
            "-",
            surprise(Case::new(Method::AsyncBlend, Pipeline::InForce)),
        ),
    ];
    for m in POLICY_SIDE {
        for p in Pipeline::ALL {
            cases.push((p.as_str(), surprise(Case::new(m, p))));
        }
        let c = surprise(Case::new(m, Pipeline::InForce));
        cases.push(("in-force", Case { s: 8, ..c }));
        let c = Case {
            policy: Policy::Composing,
            ..c
        };
        cases.push(("in-force", c));
    }
    let st = table(
        "pipelines, s = 4, truth with an unforeseen component",
        &cases,
    );
    let per = Pipeline::ALL.len() + 2;
    for i in 0..POLICY_SIDE.len() {
        let get = |p: Pipeline| {
            let j = Pipeline::ALL.iter().position(|q| *q == p).unwrap();
            st[2 + i * per + j]
        };
        // Executing each chunk for 2s frames instead of s costs some tracking, boundedly.
        assert!(get(Pipeline::Conditioned).tracking() < 1.15 * get(Pipeline::InForce).tracking());
    }
}

/// `train` fixes frames [0, d_est) only; a switch at k ∈ [7, 8] falls in the spline segment
/// that ends on frame 8, which the prefix does not fix. A d_est above the delay leaves the
/// switch inside the prefix.
#[test]
fn train_prefix_must_cover_the_switch_segment() {
    let mut cases = Vec::new();
    for d_est in [8, 9, 10] {
        for p in [Pipeline::InForce, Pipeline::Conditioned] {
            cases.push((
                p.as_str(),
                Case {
                    d_est,
                    ..Case::new(Method::Train, p)
                },
            ));
        }
    }
    let st = table("train, median delay 7.4 frames, d_est 8..10", &cases);
    let (d8, d9) = (st[1], st[3]);
    assert!(
        d9.seam_mean() < 0.7 * d8.seam_mean(),
        "{} vs {}",
        d9.seam_mean(),
        d8.seam_mean()
    );
}
