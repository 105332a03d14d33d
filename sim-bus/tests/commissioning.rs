//! The simulated drive against seam's commissioning as the master plans it
//! (`seam_can_protocol::commission::Plan`): every transfer accepted, then the PDOs follow the
//! layout the master wrote, read back with the master's own `PdoMapping`.
#![allow(clippy::unwrap_used)]
#![allow(clippy::panic, clippy::indexing_slicing)]

use seam_can_protocol::commission::{MapEntry, PdoLayout, PdoMapping, Plan, Settings};
use seam_can_protocol::{NodeId, SdoResponse, SdoResponseOp};
use seam_hal::{CanFrame, Duration, Instant};
use seam_sim_bus::drive::{
    PdoDefaults, PdoMap, EMCY_HEARTBEAT, MAP_CONTROLWORD, MAP_MODE_DISPLAY, MAP_POSITION_ACTUAL,
    MAP_STATUSWORD, MAP_TARGET_POSITION, MAP_TORQUE_OFFSET, MAP_VELOCITY_ACTUAL,
};
use seam_sim_bus::{Cia402Drive, DriveConfig, PowerState, SimWorld};

const NODE: u8 = 3;

fn ms(t: u64) -> Instant {
    Instant::from_millis(t)
}

fn fr(text: &str) -> CanFrame {
    text.parse().unwrap()
}

fn settings() -> Settings {
    Settings {
        heartbeat_ms: 100,
        master: NodeId::new(127).unwrap(),
        consumer_ms: 350,
        interpolation: (4, -3),
    }
}

/// A drive that ships another layout than seam's: RPDO1 = controlword + target + torque
/// offset, TPDO1 = statusword + mode display, TPDO2 = position actual + velocity actual.
fn shipped_otherwise() -> DriveConfig {
    DriveConfig {
        pdo_defaults: PdoDefaults {
            rpdo1: PdoMap::new(&[MAP_CONTROLWORD, MAP_TARGET_POSITION, MAP_TORQUE_OFFSET]).unwrap(),
            tpdo1: PdoMap::new(&[MAP_STATUSWORD, MAP_MODE_DISPLAY]).unwrap(),
            tpdo2: PdoMap::new(&[MAP_POSITION_ACTUAL, MAP_VELOCITY_ACTUAL]).unwrap(),
        },
        initial_position: 0.25,
        ..DriveConfig::new(NODE)
    }
}

fn exchange(d: &mut Cia402Drive, now: Instant, f: &CanFrame) -> Vec<CanFrame> {
    let mut out = Vec::new();
    d.handle(now, f, &mut |f| out.push(f));
    out
}

/// Runs the master's plan for `layout` on `d`, one transfer per millisecond from `t`.
fn commission(d: &mut Cia402Drive, t: &mut u64, layout: &PdoLayout) {
    let node = NodeId::new(NODE).unwrap();
    let plan = Plan::new(node, layout, &settings());
    for step in plan.steps() {
        let request = step.request;
        let out = exchange(d, ms(*t), &request.emit());
        let [answer] = out.as_slice() else {
            panic!("{request:?}: {out:?}")
        };
        let r = SdoResponse::parse(answer).unwrap();
        assert!(r.answers(&request), "{request:?}: {r:?}");
        match r.op {
            SdoResponseOp::Download => {}
            SdoResponseOp::Upload(data) => assert!(step.accepts(Some(data)), "{r:?}"),
            SdoResponseOp::Abort(code) => panic!("{request:?} aborted with 0x{code:08X}"),
        }
        *t += 1;
    }
}

/// The data of the frame with `id` among `out`.
fn data_of(out: &[CanFrame], id: u16) -> Option<Vec<u8>> {
    use embedded_can::Frame;
    out.iter()
        .find(|f| f.standard_id() == Some(id))
        .map(|f| f.data().to_vec())
}

/// The master's RPDO1 under `m`.
fn rpdo1(m: &PdoMapping, controlword: u16, target: i32) -> CanFrame {
    let (data, n) = m.pack(|e| match e.index {
        0x6040 => u32::from(controlword),
        0x607A => target as u32,
        _ => 0,
    });
    CanFrame::new_standard(0x200 + u16::from(NODE), &data[..n]).unwrap()
}

/// Commissions a drive shipping another layout with `layout`, starts it and walks it to
/// operation enabled; checks at every SYNC that the TPDOs are what the master's mapping
/// packs from the drive's values, and where the master reads them.
fn commission_and_enable(layout: PdoLayout) -> Cia402Drive {
    assert_eq!(layout.validate(), Ok(()));
    let mut d = Cia402Drive::new(shipped_otherwise());
    let mut sink = |_| {};
    d.poll(ms(0), &mut sink);
    let mut t = 1;
    commission(&mut d, &mut t, &layout);
    exchange(&mut d, ms(t), &fr("000#0103"));
    exchange(&mut d, ms(t), &fr("77F#05"));
    for cw in [0x06, 0x07, 0x0F] {
        t += 4;
        let target = d.position_actual();
        exchange(&mut d, ms(t), &rpdo1(&layout.rpdo1, cw, target));
        exchange(&mut d, ms(t), &fr("080#"));
        let mut out = Vec::new();
        d.poll(ms(t) + Duration::from_micros(50), &mut |f| out.push(f));
        let values = |e: MapEntry| match e.index {
            0x6041 => u32::from(d.statusword()),
            0x6064 => d.position_actual() as u32,
            0x606C => d.velocity_actual() as u32,
            0x6061 => u32::from(d.mode() as u8),
            _ => 0,
        };
        for (id, m) in [(0x180, &layout.tpdo1), (0x280, &layout.tpdo2)] {
            let got = data_of(&out, id + u16::from(NODE));
            if m.is_empty() {
                assert_eq!(got, None, "0x{id:03X}: disabled");
                continue;
            }
            let (want, n) = m.pack(values);
            assert_eq!(got.as_deref(), Some(&want[..n]), "0x{id:03X}");
        }
        let read = |index| {
            [(0x180, &layout.tpdo1), (0x280, &layout.tpdo2)]
                .into_iter()
                .find_map(|(id, m)| m.read_signed(&data_of(&out, id + u16::from(NODE))?, index))
        };
        assert_eq!(read(0x6064), Some(2_500));
        assert_eq!(read(0x6041).map(|s| s as u16), Some(d.statusword()));
    }
    assert_eq!(d.power_state(), PowerState::OperationEnabled);
    assert_eq!(d.mode(), 8);
    assert_eq!(d.rpdo_length_errors(), 0);
    d
}

#[test]
fn seams_default_layout_replaces_the_shipped_one() {
    commission_and_enable(PdoLayout::default());
}

#[test]
fn another_layout_the_master_may_configure() {
    // Every object somewhere other than the default puts it, and a torque offset.
    use MapEntry as E;
    let layout = PdoLayout::new(
        &[E::TARGET_POSITION, E::TORQUE_OFFSET, E::CONTROLWORD],
        &[E::MODE_DISPLAY, E::POSITION_ACTUAL],
        &[E::VELOCITY_ACTUAL, E::STATUSWORD],
    );
    commission_and_enable(layout.unwrap());
}

#[test]
fn the_simulator_wakes_the_drive_when_the_masters_heartbeat_is_overdue() {
    let mut w = SimWorld::new(1);
    let bus = w.add_bus("arm", 1_000_000);
    let h = w.attach(bus, Cia402Drive::new(shipped_otherwise()));
    let master = w.port(bus);
    w.enable_log();
    w.run_until(ms(1));
    let node = NodeId::new(NODE).unwrap();
    let layout = PdoLayout::default();
    for step in Plan::new(node, &layout, &settings()).steps() {
        master.send(step.request.emit()).unwrap();
        w.run_for(Duration::from_millis(1));
    }
    master.send(fr("000#0103")).unwrap();
    // The master's heartbeat every 100 ms, and the walk to operation enabled, until 0.5 s.
    let mut cw = 0x06;
    let mut t = w.now();
    while t < ms(500) {
        if t.as_micros() % 100_000 < 4_000 {
            master.send(fr("77F#05")).unwrap();
        }
        master.send(rpdo1(&layout.rpdo1, cw, 2_500)).unwrap();
        master.send(fr("080#")).unwrap();
        w.run_for(Duration::from_millis(4));
        t = w.now();
        cw = match cw {
            0x06 => 0x07,
            _ => 0x0F,
        };
    }
    let last_heartbeat = w
        .log()
        .iter()
        .rev()
        .find(|e| e.frame.to_string() == "77F#05")
        .map(|e| e.time);
    let d = w.node::<Cia402Drive>(h).unwrap();
    assert_eq!(
        (d.power_state(), d.fault_code()),
        (PowerState::OperationEnabled, None)
    );
    // Silence from the master, not even a SYNC: only the consumer's timer can wake the drive.
    let _ = master.drain();
    w.run_until(ms(1_500));
    let emcy: Vec<(Instant, String)> = master
        .drain()
        .into_iter()
        .filter(|(_, f)| f.to_string().starts_with("083#"))
        .map(|(t, f)| (t, f.to_string()))
        .collect();
    let d = w.node::<Cia402Drive>(h).unwrap();
    assert_eq!(d.power_state(), PowerState::Fault);
    assert_eq!(d.fault_code(), Some(EMCY_HEARTBEAT));
    let [(at, frame)] = emcy.as_slice() else {
        panic!("{emcy:?}")
    };
    assert_eq!(frame, "083#3081110000000000");
    let due = last_heartbeat.unwrap() + Duration::from_millis(350);
    assert!(
        *at >= due && *at < due + Duration::from_millis(1),
        "{at:?} vs {due:?}"
    );
}
