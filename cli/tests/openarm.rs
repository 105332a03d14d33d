//! The OpenArm (`configs/openarm.toml`: Damiao motors in MIT mode on two CAN FD buses) as a
//! user runs it: `seam sim --can-log` for every method, its candump logs checked by
//! `tools/can_limits.py` against the limits with the DBC `seam config dbc` prints, that DBC
//! read by cantools (`tools/dbc_check.py`) on the MIT codec's known vectors, and a servo
//! rate the buses cannot carry refused.
//!
//! These tests need python3 with cantools (`pip install cantools`) and fail, saying so,
//! without them: a check that is skipped silently passes for one that ran.
#![allow(clippy::unwrap_used, clippy::panic)]

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn config() -> PathBuf {
    root().join("configs/openarm.toml")
}

fn unique_dir(what: &str) -> PathBuf {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    let dir = std::env::temp_dir().join(format!(
        "seam-openarm-{what}-{}-{nanos}",
        std::process::id()
    ));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn seam(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_seam"))
        .args(args)
        .output()
        .unwrap()
}

/// stdout of a `seam` call that must succeed.
fn seam_ok(args: &[&str]) -> String {
    let out = seam(args);
    assert!(
        out.status.success(),
        "seam {args:?} failed ({}): {}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// stdout of `seam sim --config configs/openarm.toml ARGS PATHS`, which must succeed: `args`
/// split at white space, then `paths` as they are.
fn sim(args: &str, paths: &[&Path]) -> String {
    let cfg = config();
    let mut all = vec!["sim", "--config", cfg.to_str().unwrap()];
    all.extend(args.split_whitespace());
    all.extend(paths.iter().map(|p| p.to_str().unwrap()));
    seam_ok(&all)
}

/// Fails the test, with what to install, unless python3 runs and imports cantools.
fn require_cantools() {
    let out = Command::new("python3")
        .args(["-c", "import cantools; print(cantools.__version__)"])
        .output()
        .unwrap_or_else(|e| {
            panic!("python3 cannot be run ({e}): these tests need python3 with cantools (pip install cantools)")
        });
    assert!(
        out.status.success(),
        "python3 has no cantools: these tests need it (pip install cantools): {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn python(script: &str, args: &[&str]) -> Command {
    let mut c = Command::new("python3");
    c.arg(root().join("tools").join(script)).args(args);
    c
}

fn text(out: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

/// `seam config show --json` and `seam config dbc` of the OpenArm, written to `dir`.
fn config_files(dir: &Path) -> (PathBuf, PathBuf) {
    let cfg = config();
    let cfg = cfg.to_str().unwrap();
    let json = dir.join("config.json");
    std::fs::write(
        &json,
        seam_ok(&["config", "show", "--json", "--config", cfg]),
    )
    .unwrap();
    let dbc = dir.join("openarm.dbc");
    std::fs::write(&dbc, seam_ok(&["config", "dbc", "--config", cfg])).unwrap();
    (json, dbc)
}

/// The log `seam sim --can-log DIR/log` wrote for `method`: the file in `dir` with the
/// method among the dot-separated parts of its name.
fn log_of(dir: &Path, method: &str) -> PathBuf {
    let found: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            let name = p.file_name().unwrap().to_str().unwrap();
            name.starts_with("log.") && name.split('.').any(|part| part == method)
        })
        .collect();
    assert_eq!(
        found.len(),
        1,
        "{method}: logs {found:?} in {}",
        dir.display()
    );
    found.into_iter().next().unwrap()
}

#[test]
fn every_method_s_bus_log_passes_can_limits() {
    require_cantools();
    let dir = unique_dir("sim");
    let (json, dbc) = config_files(&dir);
    let base = dir.join("log");
    let out = sim("--method all --seconds 8 --json --can-log", &[&base]);
    let runs: Vec<Value> = serde_json::from_str(&out).unwrap();
    let methods: Vec<&str> = runs.iter().map(|r| r["method"].as_str().unwrap()).collect();
    assert_eq!(
        methods,
        ["sync", "async", "async-blend", "simple", "infer", "train"]
    );
    for r in &runs {
        assert_eq!(r["can_violations"], 0, "{}", r["method"]);
        assert_eq!(r["limits"]["violations"], 0, "{}", r["method"]);
        assert_eq!(r["faults"], 0, "{}", r["method"]);
    }

    // Every frame on the buses is CAN FD with bit-rate switch: no classic frame.
    let logs: Vec<PathBuf> = methods.iter().map(|m| log_of(&dir, m)).collect();
    for (m, log) in methods.iter().zip(&logs) {
        let text = std::fs::read_to_string(log).unwrap();
        let frames: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
        assert!(frames.len() > 1000, "{m}: {} frames", frames.len());
        let classic: Vec<&&str> = frames
            .iter()
            .filter(|l| {
                !l.split_whitespace()
                    .nth(2)
                    .is_some_and(|f| f.contains("##1"))
            })
            .collect();
        assert!(
            classic.is_empty(),
            "{m}: {} frames not CAN FD with BRS, e.g. {:?}",
            classic.len(),
            classic.first()
        );
    }

    // The checker on each log, all at once.
    let (json, dbc) = (json.to_str().unwrap(), dbc.to_str().unwrap());
    let children: Vec<_> = logs
        .iter()
        .map(|log| {
            python(
                "can_limits.py",
                &["--dbc", dbc, "--config", json, log.to_str().unwrap()],
            )
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
        })
        .collect();
    for (r, child) in runs.iter().zip(children) {
        let m = r["method"].as_str().unwrap();
        let out = child.wait_with_output().unwrap();
        let all = text(&out);
        let summary: Vec<&str> = all
            .lines()
            .filter(|l| {
                l.starts_with("CAN LIMITS")
                    || l.starts_with("[limits] max")
                    || l.starts_with("[limits] beyond")
                    || l.starts_with("[limits] by the")
                    || l.starts_with("[limits] MIT velocity")
                    || l.starts_with("[limits] FAIL")
            })
            .collect();
        println!("{m}:\n  {}", summary.join("\n  "));
        // Every method moves every DoF in 8 s, and its targets pass every check.
        assert!(
            out.status.success() && all.contains("CAN LIMITS: PASS"),
            "{m}: {all}"
        );
        assert!(
            all.contains("on 16 DoFs, 16 moving, 0 violations"),
            "{m}: {all}"
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_checker_passes_its_self_test() {
    require_cantools();
    let cia = root().join("can-protocol/cia402_csp.dbc");
    let out = python(
        "can_limits.py",
        &["--dbc", cia.to_str().unwrap(), "--self-test"],
    )
    .output()
    .unwrap();
    let all = text(&out);
    assert!(
        out.status.success() && all.contains("self-test passed (CiA 402 and MIT)"),
        "{all}"
    );
}

/// One frame of the log, its expected signals (JSON) and, optionally, the physical values
/// cantools must encode to exactly its data.
struct Vector {
    line: &'static str,
    id: u16,
    signals: &'static str,
    encodes: Option<&'static str>,
}

#[test]
fn cantools_reads_the_dbc_as_the_codec_packs() {
    require_cantools();
    let dir = unique_dir("dbc");
    let (_, dbc) = config_files(&dir);
    let shipped = std::fs::read_to_string(root().join("can-protocol/damiao_mit.dbc")).unwrap();
    let bus0 = seam_ok(&[
        "config",
        "dbc",
        "--config",
        config().to_str().unwrap(),
        "--bus",
        "can0",
    ]);
    assert_eq!(bus0, shipped, "can-protocol/damiao_mit.dbc is out of date");

    // Motor 5 is a DM-J4310 (p ±12.5, v ±30, kp 0..500, kd 0..5, τ ±10), motor 1 a
    // DM-J8009 (v ±45, τ ±54). Codes of 2^bits − 1 levels: 0x8000 is +q/2, 0x7FFF −q/2, 0x800 +qv/2.
    let q = 12.5 / 65535.0;
    let vectors = [
        Vector {
            line: "005##18000800000000800",
            id: 5,
            signals: "{\"Position\": Q, \"Velocity\": 0.007326007326007326, \"Kp\": 0, \"Kd\": 0, \"Torque\": 0.002442002442002442}",
            encodes: Some(
                "{\"Position\": 0, \"Velocity\": 0, \"Kp\": 0, \"Kd\": 0, \"Torque\": 0}",
            ),
        },
        Vector {
            line: "005##1FFFF000FFFFFF000",
            id: 5,
            signals: "{\"Position\": 12.5, \"Velocity\": -30, \"Kp\": 500, \"Kd\": 5, \"Torque\": -10}",
            encodes: Some(
                "{\"Position\": 12.5, \"Velocity\": -30, \"Kp\": 500, \"Kd\": 5, \"Torque\": -10}",
            ),
        },
        Vector {
            line: "015##115FFFF800000231E",
            id: 0x15,
            signals: "{\"MotorId\": 5, \"State\": 1, \"Position\": 12.5, \"Velocity\": 0.007326007326007326, \"Torque\": -10, \"MosTemperature\": 35, \"RotorTemperature\": 30}",
            encodes: None,
        },
        Vector {
            line: "011##111FFFF800000231E",
            id: 0x11,
            signals: "{\"MotorId\": 1, \"State\": 1, \"Position\": 12.5, \"Velocity\": 0.01098901098901099, \"Torque\": -54, \"MosTemperature\": 35, \"RotorTemperature\": 30}",
            encodes: None,
        },
        Vector {
            line: "001##1FFFF000FFFFFF000",
            id: 1,
            signals: "{\"Position\": 12.5, \"Velocity\": -45, \"Kp\": 500, \"Kd\": 5, \"Torque\": -54}",
            encodes: Some(
                "{\"Position\": 12.5, \"Velocity\": -45, \"Kp\": 500, \"Kd\": 5, \"Torque\": -54}",
            ),
        },
        Vector {
            line: "018##1D87FFF800800231E",
            id: 0x18,
            signals: "{\"MotorId\": 8, \"State\": 13, \"Position\": -Q, \"Velocity\": 0.007326007326007326, \"Torque\": 0.002442002442002442, \"MosTemperature\": 35, \"RotorTemperature\": 30}",
            encodes: None,
        },
    ];
    let mut log = String::new();
    let mut json = String::from("[\n");
    for (k, v) in vectors.iter().enumerate() {
        log.push_str(&format!("(1.{:06}) can0 {}\n", 4000 * k, v.line));
        let signals = v.signals.replace('Q', &format!("{q:e}"));
        let encodes = v
            .encodes
            .map(|e| format!(", \"encodes\": {e}"))
            .unwrap_or_default();
        let sep = if k + 1 == vectors.len() { "" } else { "," };
        json.push_str(&format!(
            "  {{\"id\": {}, \"signals\": {signals}{encodes}}}{sep}\n",
            v.id
        ));
    }
    json.push_str("]\n");
    let (log_path, json_path) = (dir.join("vectors.log"), dir.join("vectors.json"));
    std::fs::write(&log_path, &log).unwrap();
    std::fs::write(&json_path, &json).unwrap();
    let check = |dbc: &Path, log: &Path| {
        python(
            "dbc_check.py",
            &[
                dbc.to_str().unwrap(),
                log.to_str().unwrap(),
                json_path.to_str().unwrap(),
            ],
        )
        .output()
        .unwrap()
    };
    for dbc in [&dbc, &root().join("can-protocol/damiao_mit.dbc")] {
        let out = check(dbc, &log_path);
        assert!(
            out.status.success(),
            "{}: {}\n{log}\n{json}",
            dbc.display(),
            text(&out)
        );
        assert!(text(&out).contains("6 frames decoded, all match"));
    }
    // The MIT messages are CAN FD messages: a classic frame of one is a mismatch.
    let classic = log.replacen("005##1", "005#", 1);
    std::fs::write(&log_path, classic).unwrap();
    let out = check(&dbc, &log_path);
    assert_eq!(out.status.code(), Some(1), "{}", text(&out));
    assert!(text(&out).contains("a classic frame, but the DBC's MitCommand_Motor5 is CAN FD"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_servo_rate_the_buses_cannot_carry_is_refused() {
    let dir = unique_dir("rate");
    let toml = std::fs::read_to_string(config()).unwrap();
    assert!(toml.contains("\nservo_hz = 250\n"));
    let fast = dir.join("openarm-1000.toml");
    std::fs::write(
        &fast,
        toml.replace("\nservo_hz = 250\n", "\nservo_hz = 1000\n"),
    )
    .unwrap();
    let out = seam(&["config", "show", "--config", fast.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success(),
        "accepted: {}",
        String::from_utf8_lossy(&out.stdout)
    );
    assert!(
        err.contains("bus can0") && err.contains("fastest servo rate"),
        "{err}"
    );
    // The rate it names is accepted.
    let hz: u32 = err
        .split("fastest servo rate that fits it is ")
        .nth(1)
        .and_then(|s| s.split_whitespace().next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no rate in {err}"));
    std::fs::write(
        &fast,
        toml.replace("\nservo_hz = 250\n", &format!("\nservo_hz = {hz}\n")),
    )
    .unwrap();
    seam_ok(&["config", "show", "--config", fast.to_str().unwrap()]);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A fault reset walks only the motor that faulted: the motors that stayed enabled get no
/// clear-error or enable frame and hold their commands through the reset, bit for bit (a
/// re-sync to their reported positions would step each by the holding error).
#[test]
fn a_reset_leaves_the_healthy_motors_holding() {
    let dir = unique_dir("reset");
    let log = dir.join("reset.log");
    sim(
        "--method async --seed 2 --seconds 6 \
         --fault heartbeat-stop@2.5:arm_left_1 --fault reset@3.5 --can-log",
        &[&log],
    );
    let text = std::fs::read_to_string(&log).unwrap();
    // (time, bus, id, data) of every frame.
    let frames: Vec<(f64, &str, &str, &str)> = text
        .lines()
        .filter_map(|l| {
            let mut w = l.split_whitespace();
            let t = w.next()?.trim_matches(['(', ')']).parse().ok()?;
            let bus = w.next()?;
            let (id, data) = w.next()?.split_once("##")?;
            Some((t, bus, id, data.get(1..)?))
        })
        .collect();
    let clear: Vec<_> = frames
        .iter()
        .filter(|f| f.3 == "FFFFFFFFFFFFFFFB")
        .collect();
    // arm_left_1 is motor 0x001 on can1.
    assert!(!clear.is_empty(), "no clear-error frame");
    assert!(
        clear.iter().all(|f| f.1 == "can1" && f.2 == "001"),
        "{clear:?}"
    );
    let reset = clear[0].0;
    // Every command to the right arm (can0) in the 0.4 s around the reset is the one it held.
    for id in ["001", "002", "003", "004", "005", "006", "007", "008"] {
        let near: Vec<&str> = frames
            .iter()
            .filter(|f| f.1 == "can0" && f.2 == id && (f.0 - reset).abs() < 0.2)
            .map(|f| f.3)
            .collect();
        assert!(near.len() > 50, "{id}: {} frames", near.len());
        assert!(near.iter().all(|d| *d == near[0]), "{id}: {near:?}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The run's own limit check counts what the drives follow: a motor still in error after a
/// reset gets no command, and its re-synced target is no motion.
#[test]
fn a_reset_into_a_lasting_motor_error_counts_no_violation() {
    let out = sim(
        "--method async-blend --seed 11 --seconds 10 --json \
         --fault drive-fault@6.3:arm_left_6:over-temperature --fault reset@7.8",
        &[],
    );
    let r: Value = serde_json::from_str(&out).unwrap();
    // The over-temperature outlasts the reset: the motor faults again.
    assert!(r["faults"].as_u64().unwrap() >= 2, "{r}");
    assert_eq!(r["limits"]["violations"], 0, "{}", r["limits"]);
    assert_eq!(r["can_violations"], 0);
}
