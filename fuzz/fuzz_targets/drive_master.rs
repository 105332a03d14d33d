#![no_main]
//! A drive's master fed arbitrary frames, with arbitrary time steps, between its own
//! commissioning transfers, RPDOs and timeout checks: it never panics, never sends a PDO
//! before commissioning finished, and never asks for an SDO outside its plan.

use libfuzzer_sys::fuzz_target;
use seam_can_protocol::{JointScale, NodeId, PdoLayout, SdoRequest};
use seam_controller::drives::{DriveMaster, MasterSettings, Stage};
use seam_hal::{Duration, Instant};

fuzz_target!(|data: &[u8]| {
    let Some((&first, mut rest)) = data.split_first() else {
        return;
    };
    let node = NodeId::new(first % 127 + 1).unwrap();
    let settings = MasterSettings {
        servo_us: 4_000,
        heartbeat_timeout: Duration::from_millis(350),
        drive_heartbeat_ms: 100,
        master: NodeId::new(127).unwrap(),
    };
    let scale = JointScale::new(1_000.0).unwrap();
    let mut m = DriveMaster::new(node, scale, PdoLayout::CSP, &settings, Instant::ZERO);
    let plan: Vec<SdoRequest> = m.commissioning_plan().iter().map(|s| s.request).collect();
    let mut now = Instant::ZERO;
    while let Some((&step, tail)) = rest.split_first() {
        now += Duration::from_micros(i64::from(step) * 500);
        let _ = m.take_nmt(now);
        if let Some(f) = m.poll_sdo(now) {
            let req = SdoRequest::parse(&f).expect("the master's own request decodes");
            assert!(plan.contains(&req));
        }
        let Some((frame, tail)) = seam_fuzz::can_frame(tail) else {
            break;
        };
        m.on_frame(now, &frame);
        m.check(now);
        let pdo = m.rpdo(0.1, false, true);
        if pdo.is_some() {
            assert!(matches!(m.stage(), Stage::Enabling | Stage::Enabled));
        }
        rest = tail;
    }
});
