//! Property tests: every decoder survives arbitrary frames, and parse(emit(x)) == x.
#![allow(clippy::unwrap_used, clippy::indexing_slicing)]

use embedded_can::{ExtendedId, Frame, StandardId};
use proptest::prelude::*;
use seam_can_protocol::*;
use seam_hal::CanFrame;

mod oracle;
use oracle::decode_everything;

fn any_frame() -> impl Strategy<Value = CanFrame> {
    (
        0u32..0x2000_0000,
        any::<bool>(),
        any::<bool>(),
        proptest::collection::vec(any::<u8>(), 0..=8),
    )
        .prop_map(|(raw, extended, remote, data)| {
            let id: embedded_can::Id = if extended {
                ExtendedId::new(raw).unwrap().into()
            } else {
                StandardId::new((raw & 0x7FF) as u16).unwrap().into()
            };
            if remote {
                CanFrame::new_remote(id, data.len()).unwrap()
            } else {
                CanFrame::new(id, &data).unwrap()
            }
        })
}

/// Standard data frames with ids in the predefined connection set are the interesting case;
/// bias toward them.
fn standard_frame() -> impl Strategy<Value = CanFrame> {
    (0u16..0x800, proptest::collection::vec(any::<u8>(), 0..=8))
        .prop_map(|(id, data)| CanFrame::new_standard(id, &data).unwrap())
}

fn node() -> impl Strategy<Value = NodeId> {
    (1u8..=127).prop_map(|n| NodeId::new(n).unwrap())
}

fn sdo_data() -> impl Strategy<Value = SdoData> {
    proptest::collection::vec(any::<u8>(), 1..=4).prop_map(|d| SdoData::new(&d).unwrap())
}

fn message() -> impl Strategy<Value = Message> {
    let nmt_cmd = prop_oneof![
        Just(NmtCommand::Start),
        Just(NmtCommand::Stop),
        Just(NmtCommand::EnterPreOperational),
        Just(NmtCommand::ResetNode),
        Just(NmtCommand::ResetCommunication),
    ];
    let nmt_state = prop_oneof![
        Just(NmtState::BootUp),
        Just(NmtState::Stopped),
        Just(NmtState::Operational),
        Just(NmtState::PreOperational),
    ];
    let req_op = prop_oneof![
        sdo_data().prop_map(SdoRequestOp::Download),
        Just(SdoRequestOp::Upload),
        any::<u32>().prop_map(SdoRequestOp::Abort),
    ];
    let resp_op = prop_oneof![
        Just(SdoResponseOp::Download),
        sdo_data().prop_map(SdoResponseOp::Upload),
        any::<u32>().prop_map(SdoResponseOp::Abort),
    ];
    prop_oneof![
        (nmt_cmd, proptest::option::of(node()))
            .prop_map(|(command, target)| Message::Nmt(Nmt { command, target })),
        proptest::option::of(1u8..=240).prop_map(|c| Message::Sync(SyncFrame {
            counter: c.and_then(SyncCounter::new)
        })),
        (node(), any::<u16>(), any::<i32>()).prop_map(|(node, cw, p)| Message::Rpdo1(Rpdo1 {
            node,
            controlword: Controlword(cw),
            target_position: p
        })),
        (node(), any::<u16>(), any::<i32>()).prop_map(|(node, sw, p)| Message::Tpdo1(Tpdo1 {
            node,
            statusword: Statusword(sw),
            position_actual: p
        })),
        (node(), any::<i32>()).prop_map(|(node, v)| Message::Tpdo2(Tpdo2 {
            node,
            velocity_actual: v
        })),
        (node(), any::<u16>(), any::<u8>(), any::<[u8; 5]>()).prop_map(|(node, c, r, v)| {
            Message::Emcy(Emcy {
                node,
                error_code: c,
                error_register: r,
                vendor: v,
            })
        }),
        (node(), nmt_state).prop_map(|(node, state)| Message::Heartbeat(Heartbeat { node, state })),
        (node(), any::<u16>(), any::<u8>(), req_op).prop_map(|(node, index, subindex, op)| {
            Message::SdoRequest(SdoRequest {
                node,
                index,
                subindex,
                op,
            })
        }),
        (node(), any::<u16>(), any::<u8>(), resp_op).prop_map(|(node, index, subindex, op)| {
            Message::SdoResponse(SdoResponse {
                node,
                index,
                subindex,
                op,
            })
        }),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 4096,
        failure_persistence: Some(Box::new(
            proptest::test_runner::FileFailurePersistence::Off
        )),
        ..ProptestConfig::default()
    })]

    #[test]
    fn arbitrary_frames_never_panic(f in any_frame()) {
        decode_everything(&f);
        if f.is_extended() || f.is_remote_frame() {
            for dir in [Direction::FromNodes, Direction::ToNodes] {
                prop_assert!(Message::parse(&f, dir).is_err());
            }
        }
    }

    #[test]
    fn arbitrary_standard_frames_never_panic(f in standard_frame()) {
        decode_everything(&f);
    }

    #[test]
    fn parse_emit_round_trip(m in message()) {
        let f = m.emit();
        prop_assert_eq!(Message::parse(&f, m.direction()), Ok(m));
    }

    #[test]
    fn mit_pack_is_monotonic_and_bounded(p in -20.0f32..20.0, q in -20.0f32..20.0) {
        let r = MitRanges::DM4310;
        let a = MitCommand { p, ..MitCommand::default() }.pack(&r).unwrap();
        let b = MitCommand { p: q, ..MitCommand::default() }.pack(&r).unwrap();
        let (ua, ub) = (u16::from_be_bytes([a[0], a[1]]), u16::from_be_bytes([b[0], b[1]]));
        prop_assert!(p > q || ua <= ub);
        let back = MitCommand::unpack(&a, &r).unwrap().p;
        prop_assert!((back - p.clamp(-12.5, 12.5)).abs() <= 25.0 / 65535.0);
    }

    #[test]
    fn joint_scale_checked_never_wraps(k in -1e6f64..1e6, x in proptest::num::f64::ANY) {
        prop_assume!(k != 0.0);
        let s = JointScale::new(k).unwrap();
        match s.to_counts(x) {
            Ok(c) => prop_assert!((f64::from(c) - x * k).abs() <= 0.5 + 1e-9 * (x * k).abs()),
            Err(_) => prop_assert!(!x.is_finite() || (x * k).abs() >= 2_147_483_647.0),
        }
        if let Ok(c) = s.to_counts(x) {
            prop_assert_eq!(s.to_counts_saturating(x), Some(c));
        }
    }
}
