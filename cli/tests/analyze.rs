//! `seam analyze`: the JSON-lines pair format (round trip, clear errors), the files and the
//! figure it writes, determinism per seed.
#![allow(clippy::unwrap_used)]

mod common;
use common::check_well_formed;
use seam_cli::analyze::{
    errors_csv, figure, pair_to_json, parse_pairs, reference_jsonl, run_reference, summary_csv,
    table, to_json, ReferenceSpec, Source,
};
use seam_policy::analysis::analyze_pairs;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("seam-analyze-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// H = 3, dof 2, s = 1, d_est = 1: overlap steps 1..2.
const HAND: &str = r#"
# a hand-made pair; b's frame i meets a's frame i + 1
{"method":"m","h":3,"dof":2,"s":1,"d_est":1,"groups":[["arm",0,1],["gripper",1,1]],"a":[[0,0],[1,2],[3,4]],"b":[[1.5,2],[3,3]]}
{"h":3,"dof":2,"s":1,"d_est":1,"groups":[["arm",0,1],["gripper",1,1]],"a":[0,0,1,2,3,4],"b":[1,2,3,4,9,9]}
"#;

#[test]
fn parses_the_documented_format() {
    // b has only 2 frames in the first line: refused with the line number.
    let err = parse_pairs(HAND).unwrap_err();
    assert!(
        err.contains("line 3") && err.contains("\"b\" has 2 frames"),
        "{err}"
    );
    let fixed = HAND.replace(r#""b":[[1.5,2],[3,3]]"#, r#""b":[[1.5,2],[3,3],[0,0]]"#);
    let pairs = parse_pairs(&fixed).unwrap();
    assert_eq!(pairs.len(), 2);
    assert_eq!(pairs[0].method, "m");
    assert_eq!(pairs[1].method, "recorded");
    assert_eq!(pairs[1].b, vec![1.0, 2.0, 3.0, 4.0, 9.0, 9.0]);
    let an = analyze_pairs(&pairs).unwrap();
    let arm = an.get("m", "arm").unwrap();
    assert_eq!(arm.mae, vec![0.5, 0.0]);
    let grip = an.get("m", "gripper").unwrap();
    assert_eq!(grip.mae, vec![0.0, 1.0]);
    assert_eq!(grip.delay_mae, 0.0);
    assert_eq!(grip.rem_mae, 1.0);
    assert_eq!(an.get("recorded", "arm").unwrap().mae, vec![0.0, 0.0]);
}

#[test]
fn malformed_input_gets_a_clear_message() {
    let ok = r#"{"h":3,"dof":1,"s":1,"d_est":1,"a":[1,2,3],"b":[1,2,3]}"#;
    assert!(parse_pairs(ok).is_ok());
    let cases: &[(&str, &str)] = &[
        ("", "no chunk pairs"),
        ("# only a comment\n\n", "no chunk pairs"),
        ("{not json", "line 1: not JSON"),
        ("[1,2]", "line 1: not a JSON object but an array"),
        (
            "{\"h\":3,}",
            "line 1: not JSON: trailing comma at line 1 column 8",
        ),
        ("{\"h\":\"3", "EOF while parsing a string"),
        (&"[".repeat(200), "recursion limit exceeded"),
        ("{\"h\":01}", "invalid number"),
        ("{} {}", "trailing characters"),
        (
            r#"{"dof":1,"s":1,"d_est":1,"a":[1,2,3],"b":[1,2,3]}"#,
            "missing \"h\"",
        ),
        (
            r#"{"h":-3,"dof":1,"s":1,"d_est":1,"a":[1,2,3],"b":[1,2,3]}"#,
            "\"h\" must be a non-negative integer",
        ),
        (
            r#"{"h":3,"dof":1,"s":3,"d_est":1,"a":[1,2,3],"b":[1,2,3]}"#,
            "s = 3",
        ),
        (
            r#"{"h":3,"dof":1,"s":1,"d_est":2,"a":[1,2,3],"b":[1,2,3]}"#,
            "d_est = 2",
        ),
        (
            r#"{"h":3,"dof":1,"s":1,"d_est":1,"a":[1,2],"b":[1,2,3]}"#,
            "\"a\" has 2 values",
        ),
        (
            r#"{"h":3,"dof":1,"s":1,"d_est":1,"a":[1,"x",3],"b":[1,2,3]}"#,
            "\"a\"[1] must be a number",
        ),
        (
            r#"{"h":3,"dof":1,"s":1,"d_est":1,"a":[1,2,3]}"#,
            "missing \"b\"",
        ),
        (
            r#"{"h":3,"dof":1,"s":1,"d_est":1,"a":[1,2,3],"b":[1,2,3],"groups":[["arm",0,2]]}"#,
            "group 0",
        ),
        (
            r#"{"h":3,"dof":1,"s":1,"d_est":1,"a":[1,2,3],"b":[1,2,3],"groups":[["arm",0]]}"#,
            "groups[0] must be [name, start, length]",
        ),
        (
            r#"{"h":3,"dof":1,"s":1,"d_est":1,"a":[1,2,3],"b":[1,2,3],"method":7}"#,
            "\"method\" must be a non-empty string",
        ),
        (
            r#"{"h":3,"dof":2,"s":1,"d_est":1,"a":[[1,2],[3],[5,6]],"b":[1,2,3,4,5,6]}"#,
            "\"a\"[1] has 1 values",
        ),
        (
            r#"{"h":3,"dof":1,"s":1,"d_est":1,"a":[1,2,1e999],"b":[1,2,3]}"#,
            "number out of range at line 1 column 45",
        ),
    ];
    for (text, want) in cases {
        let err = parse_pairs(text).unwrap_err();
        assert!(err.contains(want), "{text:?}: {err:?} lacks {want:?}");
    }
    // Lines with different layouts do not mix.
    let two = format!(
        "{ok}\n{}",
        ok.replace(r#""d_est":1"#, r#""d_est":1,"groups":[["x",0,1]]"#)
    );
    let err = parse_pairs(&two).unwrap_err();
    assert!(err.contains("line 2") && err.contains("differ"), "{err}");
}

#[test]
fn reference_pairs_round_trip_through_the_file_format() {
    let text = reference_jsonl(&ReferenceSpec::new(3, 5)).unwrap();
    assert_eq!(text.lines().count(), 12);
    let pairs = parse_pairs(&text).unwrap();
    // Writing the parsed pairs again gives the same text, byte for byte.
    let again: String = pairs.iter().map(|p| pair_to_json(p) + "\n").collect();
    assert_eq!(again, text);
    // And the analysis of the file equals the direct analysis.
    let direct = run_reference(&ReferenceSpec::new(3, 5)).unwrap();
    let from_file = analyze_pairs(&pairs).unwrap();
    assert_eq!(direct, from_file);
}

#[test]
fn outputs_are_complete_and_the_figure_is_well_formed() {
    let an = run_reference(&ReferenceSpec::new(4, 2)).unwrap();
    let src = Source::Reference(ReferenceSpec::new(4, 2));
    let csv = errors_csv(&an);
    let mut lines = csv.lines();
    assert_eq!(
        lines.next(),
        Some("method,component,step,region,mae,max,worst")
    );
    // 4 methods × 4 components × 20 steps.
    assert_eq!(lines.clone().count(), 320);
    assert!(lines
        .clone()
        .any(|l| l.starts_with("train,arm,8,delay,0e0,0e0,0e0")));
    assert!(lines.any(|l| l.starts_with("async,gripper,9,rem,")));
    assert_eq!(summary_csv(&an).lines().count(), 1 + 16);

    let t = table(&an, &src);
    for m in ["async", "simple", "infer", "train"] {
        assert!(t.lines().any(|l| l.starts_with(m)), "{t}");
    }
    let j = to_json(&an, &src);
    assert_eq!(j["overlap_steps"], 20);
    assert_eq!(j["methods"][3]["method"], "train");
    assert_eq!(j["methods"][3]["components"][0]["delta_delay"], 0.0);

    let svg = figure(&an, &src).render();
    let names = check_well_formed(&svg).unwrap();
    assert_eq!(names[0], "svg");
    // 8 panels (MAE and max × 4 components), each with one line per method and the
    // shaded delay region.
    assert_eq!(svg.matches(r#"class="panel""#).count(), 8);
    assert_eq!(svg.matches(r#"class="span""#).count(), 8);
    for m in ["async", "simple", "infer", "train"] {
        assert_eq!(
            svg.matches(&format!(r#"class="series" data-name="{m}""#))
                .count(),
            8,
            "{m}"
        );
    }
    assert!(svg.contains("delay region"));
    assert!(svg.contains("arm: MAE") && svg.contains("gripper: max"));
}

/// Runs `seam analyze` with `args`, writing its files into `dir`.
fn analyze(dir: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_seam"))
        .arg("analyze")
        .args(args)
        .arg("--out")
        .arg(dir)
        .output()
        .unwrap()
}

/// The stdout of a run that succeeded (its stderr shown if it did not).
fn succeeded(out: Output) -> String {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

#[test]
fn the_command_writes_its_files_and_is_deterministic() {
    let run =
        |dir: &PathBuf, seed: &str| succeeded(analyze(dir, &["--pairs", "3", "--seed", seed]));
    let d1 = scratch("a");
    let d2 = scratch("b");
    let d3 = scratch("c");
    let s1 = run(&d1, "9");
    let s2 = run(&d2, "9");
    run(&d3, "10");
    assert!(s1.contains("Δ_delay") && s1.contains("train"), "{s1}");
    // The table differs only in the output paths it names.
    assert_eq!(
        s1.replace(&d1.display().to_string(), "DIR"),
        s2.replace(&d2.display().to_string(), "DIR")
    );
    for f in [
        "errors.csv",
        "summary.csv",
        "inter_chunk_error.svg",
        "analysis.json",
    ] {
        let a = std::fs::read(d1.join(f)).unwrap();
        let b = std::fs::read(d2.join(f)).unwrap();
        assert!(!a.is_empty(), "{f}");
        assert_eq!(a, b, "{f} differs between identical runs");
    }
    assert_ne!(
        std::fs::read(d1.join("errors.csv")).unwrap(),
        std::fs::read(d3.join("errors.csv")).unwrap()
    );
    // --json prints the analysis.
    let json = succeeded(analyze(&d3, &["--pairs", "2", "--json"]));
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(v["methods"].as_array().map(Vec::len), Some(4));

    // --write-pairs then --input gives the same numbers as the model run.
    let pairs = d1.join("pairs.jsonl");
    let pairs = pairs.to_str().unwrap();
    succeeded(analyze(
        &d3,
        &["--pairs", "3", "--seed", "9", "--write-pairs", pairs],
    ));
    succeeded(analyze(&d3, &["--input", pairs]));
    assert_eq!(
        std::fs::read(d3.join("errors.csv")).unwrap(),
        std::fs::read(d1.join("errors.csv")).unwrap()
    );

    // A malformed file: a message, exit status 1, no panic.
    let bad = d1.join("bad.jsonl");
    std::fs::write(&bad, "{\"h\":3}\n").unwrap();
    let out = analyze(&d3, &["--input", bad.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.jsonl: line 1: missing \"dof\""), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    for d in [d1, d2, d3] {
        let _ = std::fs::remove_dir_all(d);
    }
}

#[test]
fn infer_pulls_hard_once_the_spread_matches_the_noise_scale() {
    let ratio = |an: &seam_policy::analysis::Analysis| {
        an.get("infer", "arm").unwrap().delay_mae / an.get("async", "arm").unwrap().delay_mae
    };
    // The default model denoises normalised actions: guidance pulls hard.
    let base = run_reference(&ReferenceSpec::new(6, 4)).unwrap();
    assert!(ratio(&base) < 0.3, "default (normalised): {}", ratio(&base));
    // In raw joint units σ ≤ 0.05 against unit noise: infer's guidance is weak ...
    let raw = run_reference(&ReferenceSpec {
        raw_units: true,
        ..ReferenceSpec::new(6, 4)
    })
    .unwrap();
    assert!(ratio(&raw) > 0.5, "raw units: {}", ratio(&raw));
    // ... unless the spread is brought near the noise scale.
    let wide = run_reference(&ReferenceSpec {
        spread_scale: 20.0,
        raw_units: true,
        ..ReferenceSpec::new(6, 4)
    })
    .unwrap();
    assert!(
        ratio(&wide) < 0.3,
        "raw units, spread x20: {}",
        ratio(&wide)
    );
    assert_eq!(wide.get("train", "arm").unwrap().delay_worst, 0.0);
    let err = run_reference(&ReferenceSpec {
        spread_scale: 0.0,
        ..ReferenceSpec::new(1, 1)
    })
    .unwrap_err();
    assert!(err.contains("--spread-scale"), "{err}");
}

/// The paper's delay threshold, offline: with d_est fixed, train's seam at the switch is 0
/// (the frames it was told about are the plan, bit for bit) until the true delay passes
/// d_est, then grows toward async's; with d_est following the delay it stays small. async
/// does not care about d_est. The horizon sweep keeps train's delay region exact for every s.
#[test]
fn the_delay_threshold_shows_in_the_sweeps() {
    use seam_cli::analyze::sweep::{delay_figure, delay_sweep, horizon_sweep};
    let spec = ReferenceSpec::new(12, 3);
    let points = delay_sweep(&spec, &run_reference(&spec).unwrap()).unwrap();
    let at = |m: &str, d: usize| {
        points
            .iter()
            .find(|p| p.method == m && p.component == "arm" && p.d == d)
            .unwrap()
            .clone()
    };
    for d in 1..spec.d_est {
        assert_eq!(at("train", d).fixed, 0.0, "d {d}");
        assert!(at("async", d).fixed > 0.0);
    }
    let over = at("train", spec.d_est + 4);
    assert!(
        over.fixed > 10.0 * at("train", spec.d_est).fixed.max(1e-4),
        "{over:?}"
    );
    assert!(over.adaptive < 0.2 * over.fixed, "{over:?}");
    for d in 1..spec.d_est + 6 {
        let a = at("async", d);
        assert_eq!(a.fixed, a.adaptive, "async ignores d_est (d {d})");
    }
    check_well_formed(&delay_figure(&points, spec.d_est).render()).unwrap();
    let hs = horizon_sweep(&ReferenceSpec::new(6, 3), 24).unwrap();
    let train: Vec<_> = hs
        .iter()
        .filter(|p| p.method == "train" && p.component == "arm")
        .collect();
    assert_eq!(train.len(), 15);
    assert!(train.iter().all(|p| p.delay == 0.0));
}
