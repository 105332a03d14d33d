//! Frames emitted by this crate against `cia402_csp.dbc`.
//!
//! Always: writes a candump -L log and the expected signal values (JSON) of frames emitted
//! by the encoders, and parses the log back. With `SEAM_DBC_CHECK=1` (CI): also decodes the
//! log with `python3 tools/dbc_check.py` (cantools) and requires a match, and requires the
//! checker to refuse a corrupted expectation.
#![allow(clippy::unwrap_used)]
#![allow(clippy::panic, clippy::indexing_slicing)]

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;

use seam_can_protocol::*;
use seam_hal::CanFrame;

fn node(n: u8) -> NodeId {
    NodeId::new(n).unwrap()
}

/// The messages, and the JSON signals object cantools must decode from each.
fn messages() -> Vec<(Message, String)> {
    let mut out = vec![(Message::Sync(SyncFrame::default()), "{}".to_string())];
    let cws = [
        0x0006u16, 0x0007, 0x000F, 0x0000, 0x0002, 0x0080, 0xFFFF, 0x010F,
    ];
    let positions = [0i32, 1, -1, -1000, 123_456_789, i32::MIN, i32::MAX, -65_536];
    for n in 1..=8u8 {
        let i = usize::from(n - 1);
        let rpdo = Rpdo1 {
            node: node(n),
            controlword: Controlword(cws[i]),
            target_position: positions[i],
        };
        out.push((
            Message::Rpdo1(rpdo),
            format!(
                r#"{{"Controlword": {}, "TargetPosition": {}}}"#,
                cws[i], positions[i]
            ),
        ));
        let sw = [
            0x0250u16, 0x0231, 0x0233, 0x0237, 0x0217, 0x021F, 0x0218, 0x8000,
        ][i];
        let pos = positions[7 - i].wrapping_neg();
        out.push((
            Message::Tpdo1(Tpdo1 {
                node: node(n),
                statusword: Statusword(sw),
                position_actual: pos,
            }),
            format!(r#"{{"Statusword": {sw}, "PositionActual": {pos}}}"#),
        ));
        let vel = -(i32::from(n) * 100_003);
        out.push((
            Message::Tpdo2(Tpdo2 {
                node: node(n),
                velocity_actual: vel,
            }),
            format!(r#"{{"VelocityActual": {vel}}}"#),
        ));
    }
    out
}

fn unique_dir() -> PathBuf {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    let dir = std::env::temp_dir().join(format!("seam-dbc-{}-{nanos}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn write_files(dir: &Path, msgs: &[(Message, String)]) -> (PathBuf, PathBuf) {
    let mut log = String::new();
    let mut json = String::from("[\n");
    for (i, (m, signals)) in msgs.iter().enumerate() {
        let f = m.emit();
        // 4 ms apart, as at 250 Hz.
        let us = 1_797_148_432_000_000u64 + 4_000 * i as u64;
        writeln!(log, "({}.{:06}) vcan0 {f}", us / 1_000_000, us % 1_000_000).unwrap();
        let sep = if i + 1 == msgs.len() { "" } else { "," };
        writeln!(
            json,
            r#"  {{"id": {}, "signals": {signals}}}{sep}"#,
            f.raw_id()
        )
        .unwrap();
    }
    json.push_str("]\n");
    let (log_path, json_path) = (dir.join("frames.log"), dir.join("expected.json"));
    std::fs::write(&log_path, log).unwrap();
    std::fs::write(&json_path, json).unwrap();
    (log_path, json_path)
}

fn run_checker(dbc: &Path, log: &Path, json: &Path) -> std::process::Output {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tools/dbc_check.py");
    Command::new("python3")
        .arg(&script)
        .arg(dbc)
        .arg(log)
        .arg(json)
        .output()
        .unwrap_or_else(|e| {
            panic!("SEAM_DBC_CHECK=1 but python3 cannot be run ({e}); install python3 and cantools")
        })
}

#[test]
fn emitted_frames_match_the_dbc() {
    let msgs = messages();
    let dir = unique_dir();
    let (log_path, json_path) = write_files(&dir, &msgs);

    // Rust side: the log parses back to the same messages.
    let log = std::fs::read_to_string(&log_path).unwrap();
    let lines: Vec<&str> = log.lines().collect();
    assert_eq!(lines.len(), msgs.len());
    for (line, (m, _)) in lines.iter().zip(&msgs) {
        let mut parts = line.split_whitespace();
        let stamp = parts.next().unwrap();
        assert!(stamp.starts_with('(') && stamp.ends_with(')'), "{line}");
        assert_eq!(parts.next(), Some("vcan0"));
        let frame: CanFrame = parts.next().unwrap().parse().unwrap();
        assert_eq!(parts.next(), None);
        assert_eq!(Message::parse(&frame, m.direction()), Ok(*m), "{line}");
    }
    assert!(lines.contains(&"(1797148432.004000) vcan0 201#060000000000"));
    let json = std::fs::read_to_string(&json_path).unwrap();
    assert_eq!(json.matches("\"id\"").count(), msgs.len());
    assert!(json.contains(
        r#"{"id": 518, "signals": {"Controlword": 128, "TargetPosition": -2147483648}}"#
    ));

    if std::env::var("SEAM_DBC_CHECK").as_deref() == Ok("1") {
        let dbc = Path::new(env!("CARGO_MANIFEST_DIR")).join("cia402_csp.dbc");
        let out = run_checker(&dbc, &log_path, &json_path);
        let stdout = String::from_utf8_lossy(&out.stdout);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            out.status.success(),
            "dbc_check failed ({}):\n{stdout}\n{stderr}",
            out.status
        );
        let want = format!("dbc_check: {} frames decoded, all match", msgs.len());
        assert!(stdout.contains(&want), "{stdout}");
        println!("{}", stdout.trim_end());

        // The checker must notice a wrong expectation.
        let bad = json.replace("-2147483648", "-2147483647");
        std::fs::write(&json_path, bad).unwrap();
        let out = run_checker(&dbc, &log_path, &json_path);
        assert_eq!(out.status.code(), Some(1), "{:?}", out);
        assert!(String::from_utf8_lossy(&out.stderr).contains("MISMATCH"));
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
