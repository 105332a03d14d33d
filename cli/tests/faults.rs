//! `seam sim --fault` and `seam faults` as a user calls them: a fault given on the command
//! line reaches the run, a bad one is refused with its reason, and the table has a row per
//! fault kind with no violation.
#![allow(clippy::unwrap_used)]

use serde_json::Value;
use std::process::Command;

fn seam(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_seam"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn a_fault_on_the_command_line_reaches_the_run() {
    let (ok, out, err) = seam(&[
        "sim",
        "--method",
        "async-blend",
        "--seconds",
        "6",
        "--source",
        "scripted",
        "--json",
        "--fault",
        "estop@3",
        "--fault",
        "link-down@1:0.5",
    ]);
    assert!(ok, "{err}");
    let r: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(r["estops"], 1, "{r}");
    assert_eq!(r["final_state"], "fault (e-stop)");
    assert_eq!(r["limits"]["violations"], 0);
    assert_eq!(r["can_violations"], 0);
    for bad in [
        "estop",
        "bus-off@1:can9",
        "drive-fault@1:0:melted",
        "frame-loss@1:0:2",
    ] {
        let (ok, _, err) = seam(&["sim", "--method", "async", "--seconds", "1", "--fault", bad]);
        assert!(!ok && err.contains("--fault"), "{bad}: {err}");
    }
}

#[test]
fn the_fault_table_has_every_kind_and_no_violation() {
    let (ok, out, err) = seam(&["faults", "--json", "--seconds", "7"]);
    assert!(ok, "{err}");
    let runs: Vec<Value> = serde_json::from_str(&out).unwrap();
    let kinds: std::collections::BTreeSet<&str> = runs
        .iter()
        .map(|r| r["spec"].as_str().unwrap().split('@').next().unwrap())
        .collect();
    // Every kind but `reset`, the operator's fault reset, which is not a fault.
    let faults = seam_world::faults::KINDS
        .iter()
        .filter(|k| **k != "reset")
        .count();
    assert_eq!(kinds.len(), faults, "{kinds:?}");
    for r in &runs {
        assert_eq!(r["report"]["limits"]["violations"], 0, "{}", r["spec"]);
        assert_eq!(r["report"]["can_violations"], 0, "{}", r["spec"]);
    }
}

#[test]
fn a_fault_reaches_every_eval_trial() {
    fn args(fault: Option<&'static str>) -> Vec<&'static str> {
        let mut a = vec![
            "eval",
            "--task",
            "conveyor",
            "--method",
            "async-blend",
            "--trials",
            "2",
            "--json",
        ];
        if let Some(f) = fault {
            a.extend(["--fault", f]);
        }
        a
    }
    let score = |out: &str| -> (f64, u64) {
        let v: Value = serde_json::from_str(out).unwrap();
        let s = &v["summaries"][0];
        let viol =
            s["violations_command"].as_u64().unwrap() + s["violations_can"].as_u64().unwrap();
        (
            s["score"]["mean"].as_f64().or(s["score"].as_f64()).unwrap(),
            viol,
        )
    };
    let (ok, plain, err) = seam(&args(None));
    assert!(ok, "{err}");
    let (ok, stopped, err) = seam(&args(Some("estop@3")));
    assert!(ok, "{err}");
    let ((a, va), (b, vb)) = (score(&plain), score(&stopped));
    assert_eq!((va, vb), (0, 0));
    assert!(b < a, "an e-stop 3 s in scores {b} against {a}");
}
