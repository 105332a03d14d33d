//! Offline inter-chunk error analysis: `seam analyze`.
//!
//! Without `--input`, pairs of consecutive chunks are drawn from the reference model
//! ([`seam_policy::analysis::reference_pairs`]) for `async`, `simple`, `infer` and `train`;
//! with `--input FILE.jsonl`, recorded pairs are read (format below), and with `--input
//! FILE.mcap` the chunks a recorded session received (`seam sim|run --record`): every two
//! whose observations lie s frames apart. The command prints a
//! table of `Δ_delay` / `Δ_rem` per method and component and writes into `--out`:
//!
//! - `errors.csv`: `method,component,step,region,mae,max,worst`, one row per overlap step
//!   (`region` is `delay` for steps `1..=d_est`, else `rem`);
//! - `summary.csv`: `method,component,dof,pairs,delay_mae,rem_mae,delay_max,rem_max,delay_worst`;
//! - `inter_chunk_error.svg`: error vs overlap step per component (MAE on the top row, max on
//!   the bottom row), one line per method, the delay region shaded;
//! - `analysis.json`: everything above (also printed with `--json`).
//!
//! Recorded pairs, one JSON object per line (blank lines and `#` lines skipped):
//! `{"method":"train","h":24,"dof":20,"s":4,"d_est":8,"groups":[["arm",0,14],["torso",14,2],
//! ["head",16,2],["gripper",18,2]],"a":[[..dof..],..h..],"b":[[..],..]}`; `method` and
//! `groups` are optional, `a`/`b` may also be flat `h·dof` arrays. See
//! [`seam_policy::analysis`] for the full description.

use seam_policy::analysis::Analysis;
pub use seam_world::pairs::{
    analyze_file, pair_to_json, parse_pairs, reference_jsonl, run_reference, ReferenceSpec,
};
use serde_json::{json, Value};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::figure::{Figure, Panel};

pub mod sweep;

const INPUT_HELP: &str = "Recorded chunk pairs instead of the reference model: JSON lines, \
one pair per line, {\"method\":\"train\",\"h\":24,\"dof\":20,\"s\":4,\"d_est\":8,\
\"groups\":[[\"arm\",0,14],[\"torso\",14,2],[\"head\",16,2],[\"gripper\",18,2]],\
\"a\":[[...dof values...],...h frames...],\"b\":[[...],...]}. `a` is chunk n, `b` chunk n+1 \
observed s frames later; `a`/`b` may be flat h*dof arrays; `method` (default \"recorded\") \
and `groups` (default one component \"all\") are optional; blank and # lines are skipped; \
all lines share h, dof, s, d_est and groups.";

/// Arguments of `seam analyze`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Chunk pairs per method drawn from the reference model.
    #[arg(long, default_value_t = 200)]
    pub pairs: usize,
    /// Seed of the trajectory and the sampling noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Recorded chunk pairs (JSON lines), or a session recording (.mcap), instead of the
    /// reference model; see --help.
    #[arg(long, long_help = INPUT_HELP)]
    pub input: Option<PathBuf>,
    /// Output directory for the CSV files, the figure and analysis.json.
    #[arg(long, default_value = "seam-analysis")]
    pub out: PathBuf,
    /// Print the analysis as JSON instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Euler denoising steps of the reference model.
    #[arg(long, default_value_t = 10)]
    pub steps: usize,
    /// Execution horizon s, frames (default: the default robot's).
    #[arg(long)]
    pub s: Option<usize>,
    /// Planned delay d_est, frames (default: the default robot's).
    #[arg(long)]
    pub d_est: Option<usize>,
    /// Also write the reference pairs drawn, in the --input format, to this file.
    #[arg(long)]
    pub write_pairs: Option<PathBuf>,
    /// Multiply the reference model's data spread (every group's kernel amplitude) by this
    /// factor; 1 is the default robot. Shows how the methods behave when the action spread
    /// is comparable to the unit noise scale, as with normalised actions.
    #[arg(long, default_value_t = 1.0)]
    pub spread_scale: f64,
    /// Denoise in raw joint units instead of the normalised action space (per DoF,
    /// `(x − centre)/spread`), to see how weak guidance is when the action spread is far
    /// below the unit noise scale.
    #[arg(long)]
    pub raw_units: bool,
    /// Also sweep the true delay d around d_est (fixed, and adaptive d_est = d): the seam at
    /// the switch against d − d_est; writes delay_sweep.csv and delay_sweep.svg.
    #[arg(long)]
    pub sweep_delay: bool,
    /// Also sweep the execution horizon s (d = d_est): the seam at the switch, Δ_delay and
    /// Δ_rem against s; writes s_sweep.csv and s_sweep.svg.
    #[arg(long)]
    pub sweep_s: bool,
}

/// Where the analysis came from, for headers.
#[derive(Clone, Debug, PartialEq)]
pub enum Source {
    /// The reference model.
    Reference(ReferenceSpec),
    /// A file of recorded pairs.
    File(PathBuf),
}

/// Runs `seam analyze`.
///
/// # Errors
/// A message for the user.
pub fn main(args: Args) -> Result<(), String> {
    let started = Instant::now();
    let (analysis, source) = if let Some(path) = &args.input {
        if args.write_pairs.is_some() {
            return Err(
                "--write-pairs writes reference pairs; it cannot be used with --input".into(),
            );
        }
        (analyze_file(path)?, Source::File(path.clone()))
    } else {
        let robot = seam_world::config_file::load(None).map_err(|e| e.to_string())?;
        let s = args.s.unwrap_or(robot.s);
        let d_est = args.d_est.unwrap_or(robot.d_est);
        if args.pairs == 0 {
            return Err("--pairs must be at least 1".into());
        }
        let spec = ReferenceSpec {
            pairs: args.pairs,
            seed: args.seed,
            steps: args.steps,
            s,
            d_est,
            spread_scale: args.spread_scale,
            raw_units: args.raw_units,
        };
        let analysis = run_reference(&spec)?;
        if let Some(p) = &args.write_pairs {
            let text = reference_jsonl(&spec)?;
            std::fs::write(p, text).map_err(|e| format!("{}: {e}", p.display()))?;
        }
        (analysis, Source::Reference(spec))
    };
    let mut written = write_outputs(&analysis, &source, &args.out)?;
    let mut sweeps = String::new();
    if args.sweep_delay || args.sweep_s {
        let Source::Reference(spec) = &source else {
            return Err("--sweep-delay and --sweep-s draw from the reference model; they cannot be used with --input".into());
        };
        // Each sweep: its table for the terminal, and NAME.csv and NAME.svg.
        let mut add = |name: &str, table: String, csv: String, figure: Figure| {
            sweeps.push_str(&table);
            let (csv_name, svg_name) = (format!("{name}.csv"), format!("{name}.svg"));
            let files = [
                (csv_name.as_str(), csv),
                (svg_name.as_str(), figure.render()),
            ];
            write_files(&args.out, &files).map(|w| written.extend(w))
        };
        if args.sweep_delay {
            let p = sweep::delay_sweep(spec, &analysis)?;
            let figure = sweep::delay_figure(&p, spec.d_est);
            add("delay_sweep", delay_table(&p), sweep::delay_csv(&p), figure)?;
        }
        if args.sweep_s {
            let p = sweep::horizon_sweep(spec, analysis.h)?;
            let figure = sweep::horizon_figure(&p, spec.d_est);
            add("s_sweep", horizon_table(&p), sweep::horizon_csv(&p), figure)?;
        }
    }
    if args.json {
        let json = serde_json::to_string_pretty(&to_json(&analysis, &source));
        crate::report::emit(&(json.map_err(|e| e.to_string())? + "\n"))?;
    } else {
        print!("{}", table(&analysis, &source));
        print!("{sweeps}");
        for w in &written {
            println!("wrote {}", w.display());
        }
    }
    eprintln!("seam analyze: {:.2} s", started.elapsed().as_secs_f64());
    Ok(())
}

/// What sets a reference run apart from the default, for headers and titles.
fn variant(r: &ReferenceSpec) -> String {
    let mut v = String::new();
    if r.spread_scale != 1.0 {
        v.push_str(&format!(", spread x{}", r.spread_scale));
    }
    if r.raw_units {
        v.push_str(", raw joint units");
    }
    v
}

fn header(a: &Analysis, source: &Source) -> String {
    let src = match source {
        Source::Reference(r) => {
            let spread = variant(r);
            format!(
                "reference model, {} pairs per method, seed {}, {} Euler steps{spread}",
                r.pairs, r.seed, r.steps
            )
        }
        Source::File(p) => format!("{}", p.display()),
    };
    format!(
        "seam analyze: {src}; H {}, s {}, d_est {}: delay region = overlap steps 1..{}, remaining = {}..{}",
        a.h,
        a.s,
        a.d_est,
        a.d_est,
        a.d_est + 1,
        a.overlap()
    )
}

/// The table printed by `seam analyze`: Δ_delay and Δ_rem (MAE, then max) per method and
/// component.
#[must_use]
pub fn table(a: &Analysis, source: &Source) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "{}", header(a, source));
    for (title, pick) in [
        (
            "mean absolute difference (joint units), mean over pairs",
            0usize,
        ),
        (
            "max absolute difference over the component's DoFs, mean over pairs",
            1,
        ),
    ] {
        let _ = writeln!(s, "\n{title}");
        let _ = write!(s, "{:<8} {:>6}", "method", "pairs");
        for c in &a.components {
            let _ = write!(s, " {:>21}", c);
        }
        let _ = writeln!(s);
        let _ = write!(s, "{:<8} {:>6}", "", "");
        for _ in &a.components {
            let _ = write!(s, " {:>10} {:>10}", "Δ_delay", "Δ_rem");
        }
        let _ = writeln!(s);
        for m in &a.methods {
            let _ = write!(s, "{:<8} {:>6}", m.method, m.pairs);
            for c in &m.components {
                let (d, r) = if pick == 0 {
                    (c.delay_mae, c.rem_mae)
                } else {
                    (c.delay_max, c.rem_max)
                };
                let _ = write!(s, " {:>10.6} {:>10.6}", d, r);
            }
            let _ = writeln!(s);
        }
    }
    s
}

fn finite(v: f64) -> Value {
    if v.is_finite() {
        json!(v)
    } else {
        Value::Null
    }
}

/// The analysis as JSON.
#[must_use]
pub fn to_json(a: &Analysis, source: &Source) -> Value {
    let src = match source {
        Source::Reference(r) => json!({
            "kind": "reference",
            "pairs": r.pairs,
            "seed": r.seed,
            "steps": r.steps,
            "spread_scale": r.spread_scale,
            "raw_units": r.raw_units,
        }),
        Source::File(p) => json!({"kind": "file", "path": p.display().to_string()}),
    };
    let arr = |v: &[f64]| Value::Array(v.iter().map(|x| finite(*x)).collect());
    let methods: Vec<Value> = a
        .methods
        .iter()
        .map(|m| {
            let comps: Vec<Value> = m
                .components
                .iter()
                .map(|c| {
                    json!({
                        "component": c.component,
                        "dof": c.dof,
                        "delta_delay": finite(c.delay_mae),
                        "delta_rem": finite(c.rem_mae),
                        "delay_max": finite(c.delay_max),
                        "rem_max": finite(c.rem_max),
                        "delay_worst": finite(c.delay_worst),
                        "mae": arr(&c.mae),
                        "max": arr(&c.max),
                        "worst": arr(&c.worst),
                    })
                })
                .collect();
            json!({"method": m.method, "pairs": m.pairs, "components": comps})
        })
        .collect();
    json!({
        "source": src,
        "h": a.h,
        "s": a.s,
        "d_est": a.d_est,
        "overlap_steps": a.overlap(),
        "components": a.components,
        "methods": methods,
    })
}

/// `errors.csv`: one row per method, component and overlap step.
#[must_use]
pub fn errors_csv(a: &Analysis) -> String {
    let mut s = String::from("method,component,step,region,mae,max,worst\n");
    for m in &a.methods {
        for c in &m.components {
            for (i, ((mae, max), worst)) in c.mae.iter().zip(&c.max).zip(&c.worst).enumerate() {
                let step = i + 1;
                let region = if step <= a.d_est { "delay" } else { "rem" };
                let _ = writeln!(
                    s,
                    "{},{},{step},{region},{mae:e},{max:e},{worst:e}",
                    m.method, c.component
                );
            }
        }
    }
    s
}

/// `summary.csv`: Δ_delay / Δ_rem per method and component.
#[must_use]
pub fn summary_csv(a: &Analysis) -> String {
    let mut s = String::from(
        "method,component,dof,pairs,delay_mae,rem_mae,delay_max,rem_max,delay_worst\n",
    );
    for m in &a.methods {
        for c in &m.components {
            let _ = writeln!(
                s,
                "{},{},{},{},{:e},{:e},{:e},{:e},{:e}",
                m.method,
                c.component,
                c.dof,
                m.pairs,
                c.delay_mae,
                c.rem_mae,
                c.delay_max,
                c.rem_max,
                c.delay_worst
            );
        }
    }
    s
}

/// The figure: error vs overlap step per component, one line per method, the delay region
/// shaded; MAE on the first row, max on the second.
#[must_use]
pub fn figure(a: &Analysis, source: &Source) -> Figure {
    let title = match source {
        Source::Reference(r) => format!(
            "Inter-chunk error, reference model ({} pairs, H {}, s {}, d_est {}{})",
            r.pairs,
            a.h,
            a.s,
            a.d_est,
            variant(r)
        ),
        Source::File(p) => format!(
            "Inter-chunk error, {} (H {}, s {}, d_est {})",
            p.file_name().and_then(|n| n.to_str()).unwrap_or("recorded"),
            a.h,
            a.s,
            a.d_est
        ),
    };
    let mut fig = Figure::new(&title)
        .columns(a.components.len().clamp(1, 4))
        .panel_size(330.0, 250.0)
        .shared_legend(true);
    let x_max = a.overlap() as f64 + 0.5;
    for (row, label) in [(0usize, "mean |Δ|"), (1, "max |Δ|")] {
        for (ci, comp) in a.components.iter().enumerate() {
            let mut p = Panel::lines(&format!("{comp}: {}", if row == 0 { "MAE" } else { "max" }))
                .x_label("overlap step")
                .y_label(label)
                .span(0.5, a.d_est as f64 + 0.5, "delay region")
                .x_range(Some(0.5), Some(x_max))
                .y_range(Some(0.0), None);
            for m in &a.methods {
                if let Some(c) = m.components.get(ci) {
                    let ys = if row == 0 { &c.mae } else { &c.max };
                    let pts: Vec<(f64, f64)> = ys
                        .iter()
                        .enumerate()
                        .map(|(i, y)| ((i + 1) as f64, *y))
                        .collect();
                    p = p.line(&m.method, &pts);
                }
            }
            fig = fig.panel(p);
        }
    }
    fig
}

/// Writes `errors.csv`, `summary.csv`, `inter_chunk_error.svg` and `analysis.json` into
/// `dir` (created if needed) and returns their paths.
///
/// # Errors
/// The I/O error with the path.
pub fn write_outputs(a: &Analysis, source: &Source, dir: &Path) -> Result<Vec<PathBuf>, String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let json = serde_json::to_string_pretty(&to_json(a, source)).map_err(|e| e.to_string())?;
    let files = [
        ("errors.csv", errors_csv(a)),
        ("summary.csv", summary_csv(a)),
        ("inter_chunk_error.svg", figure(a, source).render()),
        ("analysis.json", json + "\n"),
    ];
    write_files(dir, &files)
}

/// Writes `(name, text)` files into `dir`; returns their paths.
fn write_files(dir: &Path, files: &[(&str, String)]) -> Result<Vec<PathBuf>, String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let mut out = Vec::new();
    for (name, text) in files {
        let p = dir.join(name);
        std::fs::write(&p, text).map_err(|e| format!("{}: {e}", p.display()))?;
        out.push(p);
    }
    Ok(out)
}

/// The arm rows of the delay sweep: per true delay, each method's seam at the switch with
/// d_est fixed / adaptive.
fn delay_table(points: &[sweep::DelayPoint]) -> String {
    let arm: Vec<&sweep::DelayPoint> = points.iter().filter(|p| p.component == "arm").collect();
    let methods = sweep::methods(arm.iter().map(|p| p.method.as_str()));
    let mut s = String::from(
        "\narm, seam at the switch (mean |Δ|, rad) against the true delay d: d_est fixed / d_est = d\n",
    );
    let _ = write!(s, "{:>3} {:>8}", "d", "d-d_est");
    for m in &methods {
        let _ = write!(s, " {:>17}", m);
    }
    s.push('\n');
    let mut ds: Vec<usize> = arm.iter().map(|p| p.d).collect();
    ds.dedup();
    for d in ds {
        let row: Vec<&&sweep::DelayPoint> = arm.iter().filter(|p| p.d == d).collect();
        let Some(first) = row.first() else { continue };
        let _ = write!(s, "{:>3} {:>8}", d, first.offset);
        for m in &methods {
            match row.iter().find(|p| p.method == *m) {
                Some(p) => {
                    let _ = write!(s, " {:>8.4}/{:<8.4}", p.fixed, p.adaptive);
                }
                None => {
                    let _ = write!(s, " {:>17}", "-");
                }
            }
        }
        s.push('\n');
    }
    s
}

/// The arm rows of the horizon sweep.
fn horizon_table(points: &[sweep::HorizonPoint]) -> String {
    let mut s = String::from(
        "\narm against the execution horizon s (d = d_est): seam at the switch / Δ_delay / Δ_rem\n",
    );
    let mut last = 0;
    for p in points.iter().filter(|p| p.component == "arm") {
        if p.s != last {
            let _ = write!(s, "{}s {:>2}:", if last == 0 { "" } else { "\n" }, p.s);
            last = p.s;
        }
        let _ = write!(
            s,
            "  {} {:.4}/{:.4}/{:.4}",
            p.method, p.at_switch, p.delay, p.rem
        );
    }
    s.push('\n');
    s
}
