//! The CiA 402 master of one drive under arbitrary frames: it never panics, sends no PDO
//! before it commissioned the drive, asks only for its plan's transfers, and completes
//! commissioning in plan order whatever noise from other nodes and functions is mixed in.
#![allow(clippy::unwrap_used)]

use proptest::prelude::*;
use seam_can_protocol::{
    accepting_answer, Heartbeat, JointScale, NmtState, NodeId, PdoLayout, SdoRequest,
};
use seam_controller::drives::{DriveMaster, MasterSettings, Stage};
use seam_hal::embedded_can::{Frame as _, StandardId};
use seam_hal::{CanFrame, Duration, Instant};

const NODE: u8 = 9;

fn master() -> DriveMaster {
    let settings = MasterSettings {
        servo_us: 4_000,
        heartbeat_timeout: Duration::from_millis(350),
        drive_heartbeat_ms: 100,
        master: NodeId::new(127).unwrap(),
    };
    DriveMaster::new(
        NodeId::new(NODE).unwrap(),
        JointScale::new(1_000.0).unwrap(),
        PdoLayout::CSP,
        &settings,
        Instant::ZERO,
    )
}

fn frame() -> impl Strategy<Value = CanFrame> {
    (0u16..0x800, proptest::collection::vec(any::<u8>(), 0..=8))
        .prop_map(|(id, data)| CanFrame::new(StandardId::new(id).unwrap(), &data).unwrap())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    #[test]
    fn arbitrary_frames_never_enable_an_uncommissioned_drive(
        frames in proptest::collection::vec((0u16..2_000, frame()), 1..200)
    ) {
        let mut m = master();
        let plan: Vec<SdoRequest> = m.commissioning_plan().iter().map(|s| s.request).collect();
        let mut now = Instant::ZERO;
        for (dt, f) in frames {
            now += Duration::from_micros(i64::from(dt) * 10);
            let _ = m.take_nmt(now);
            if let Some(req) = m.poll_sdo(now) {
                prop_assert!(plan.contains(&SdoRequest::parse(&req).unwrap()));
            }
            m.on_frame(now, &f);
            m.check(now);
            if m.rpdo(0.0, false, true).is_some() {
                // Random frames can only answer a transfer by chance; the plan has 28.
                prop_assert!(matches!(m.stage(), Stage::Enabling | Stage::Enabled));
            }
        }
    }

    #[test]
    fn noise_from_other_nodes_does_not_derail_commissioning(
        noise in proptest::collection::vec(frame(), 0..100)
    ) {
        let mut m = master();
        let plan: Vec<SdoRequest> = m.commissioning_plan().iter().map(|s| s.request).collect();
        let mut asked = Vec::new();
        let mut now = Instant::ZERO;
        let mut noise = noise.into_iter().filter(|f| {
            // Frames this node could have sent are not noise.
            f.standard_id().is_some_and(|id| id & 0x7F != u16::from(NODE))
        });
        let _ = m.take_nmt(now);
        for _ in 0..500 {
            if let Some(f) = noise.next() {
                m.on_frame(now, &f);
            }
            if let Some(f) = m.poll_sdo(now) {
                let req = SdoRequest::parse(&f).unwrap();
                asked.push(req);
                m.on_frame(now, &accepting_answer(&req).emit());
            }
            m.check(now);
            if m.stage() == Stage::Starting {
                break;
            }
            now += Duration::from_millis(4);
        }
        prop_assert_eq!(m.fault(), None);
        prop_assert_eq!(asked, plan);
        let hb = Heartbeat { node: NodeId::new(NODE).unwrap(), state: NmtState::Operational };
        m.on_frame(now, &hb.emit());
        prop_assert_eq!(m.stage(), Stage::Enabling);
    }
}
