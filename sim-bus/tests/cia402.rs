//! CiA 402 drives on a virtual bus, driven by a master written with `seam-can-protocol`.
#![allow(clippy::unwrap_used, clippy::expect_used)]
#![allow(clippy::panic, clippy::indexing_slicing)]

use seam_can_protocol::nmt::Nmt;
use seam_can_protocol::{
    next_command, Controlword, Direction, Emcy, Message, NmtCommand, NodeId, PowerState, Rpdo1,
    SdoRequest, SdoResponseOp, SyncFrame,
};
use seam_hal::{CanFrame, Duration, Instant};
use seam_sim_bus::candump::{format_log, parse_log};
use seam_sim_bus::drive::{EMCY_ENCODER_LOSS, EMCY_FOLLOWING_ERROR, EMCY_OVER_TEMPERATURE};
use seam_sim_bus::{
    BitTiming, BusId, Cia402Drive, DriveConfig, FaultConfig, InjectedFault, NmtState, NodeHandle,
    ScriptNode, SimPort, SimWorld,
};

const PERIOD: Duration = Duration::from_micros(4_000);

fn node(n: u8) -> NodeId {
    NodeId::new(n).unwrap()
}

/// A minimal CSP master: one RPDO1 per node and a SYNC every period.
struct Master {
    port: SimPort,
    nodes: Vec<u8>,
    controlword: Vec<Controlword>,
    target: Vec<i32>,
    state: Vec<Option<PowerState>>,
    position: Vec<i32>,
    emcy: Vec<Emcy>,
    heartbeats: Vec<(Instant, u8)>,
}

impl Master {
    fn new(port: SimPort, nodes: Vec<u8>) -> Self {
        let n = nodes.len();
        Master {
            port,
            nodes,
            controlword: vec![Controlword::DISABLE_VOLTAGE; n],
            target: vec![0; n],
            state: vec![None; n],
            position: vec![0; n],
            emcy: Vec::new(),
            heartbeats: Vec::new(),
        }
    }

    fn send(&self, f: CanFrame) {
        self.port.send(f).unwrap();
    }

    /// Boot: NMT start all, CSP mode and a 4 ms interpolation period by SDO.
    fn configure(&mut self, w: &mut SimWorld) {
        for n in self.nodes.clone() {
            let [a, b] = SdoRequest::interpolation_period(node(n), 4, -3);
            for req in [SdoRequest::mode_csp(node(n)), a, b] {
                self.send(req.emit());
                w.run_for(Duration::from_millis(1));
                let answer = self.collect();
                let resp = answer
                    .iter()
                    .find_map(|m| match m {
                        Message::SdoResponse(r) if r.answers(&req) => Some(*r),
                        _ => None,
                    })
                    .expect("SDO answer");
                assert_eq!(resp.op, SdoResponseOp::Download);
            }
        }
        self.send(
            Nmt {
                command: NmtCommand::Start,
                target: None,
            }
            .emit(),
        );
        w.run_for(Duration::from_millis(1));
        self.collect();
    }

    fn collect(&mut self) -> Vec<Message> {
        let mut out = Vec::new();
        for (t, f) in self.port.drain() {
            let Ok(m) = Message::parse(&f, Direction::FromNodes) else {
                continue;
            };
            match m {
                Message::Tpdo1(p) => {
                    if let Some(i) = self.nodes.iter().position(|&n| n == p.node.get()) {
                        self.state[i] = p.statusword.power_state().ok();
                        self.position[i] = p.position_actual;
                    }
                }
                Message::Emcy(e) => self.emcy.push(e),
                Message::Heartbeat(h) => self.heartbeats.push((t, h.node.get())),
                _ => {}
            }
            out.push(m);
        }
        out
    }

    /// One servo cycle: RPDO1s, SYNC, run one period, read the TPDOs.
    fn cycle(&mut self, w: &mut SimWorld) {
        for (i, &n) in self.nodes.iter().enumerate() {
            self.send(
                Rpdo1 {
                    node: node(n),
                    controlword: self.controlword[i],
                    target_position: self.target[i],
                }
                .emit(),
            );
        }
        self.send(SyncFrame { counter: None }.emit());
        w.run_for(PERIOD);
        self.collect();
    }

    /// Walks every drive to operation enabled with `next_command`, holding position.
    fn enable(&mut self, w: &mut SimWorld) -> Vec<PowerState> {
        let mut seen = Vec::new();
        for _ in 0..20 {
            self.cycle(w);
            if let Some(s) = self.state[0] {
                if seen.last() != Some(&s) {
                    seen.push(s);
                }
            }
            if self
                .state
                .iter()
                .all(|s| *s == Some(PowerState::OperationEnabled))
            {
                return seen;
            }
            for i in 0..self.nodes.len() {
                if let Some(s) = self.state[i] {
                    self.controlword[i] = next_command(s, self.controlword[i]);
                    self.target[i] = self.position[i];
                }
            }
        }
        panic!("drives did not enable: {:?}", self.state);
    }
}

fn world(drives: u8, bitrate: u32) -> (SimWorld, BusId, Master, Vec<NodeHandle>) {
    let mut w = SimWorld::new(42);
    w.enable_log();
    let bus = w.add_bus("arm", bitrate);
    let handles = (1..=drives)
        .map(|n| w.attach(bus, Cia402Drive::new(DriveConfig::new(n))))
        .collect();
    let port = w.port(bus);
    let mut m = Master::new(port, (1..=drives).collect());
    w.run_for(Duration::from_millis(1));
    m.collect();
    m.configure(&mut w);
    (w, bus, m, handles)
}

fn drive(w: &SimWorld, h: NodeHandle) -> &Cia402Drive {
    w.node::<Cia402Drive>(h).unwrap()
}

fn drive_mut(w: &mut SimWorld, h: NodeHandle) -> &mut Cia402Drive {
    w.node_mut::<Cia402Drive>(h).unwrap()
}

#[test]
fn enable_sequence_follows_the_controlwords() {
    let (mut w, _, mut m, h) = world(2, 1_000_000);
    assert_eq!(drive(&w, h[0]).nmt_state(), NmtState::Operational);
    assert_eq!(drive(&w, h[0]).mode(), 8);
    let seen = m.enable(&mut w);
    assert_eq!(
        seen,
        vec![
            PowerState::SwitchOnDisabled,
            PowerState::ReadyToSwitchOn,
            PowerState::SwitchedOn,
            PowerState::OperationEnabled
        ]
    );
    assert_eq!(
        drive(&w, h[1]).power_state(),
        seam_sim_bus::PowerState::OperationEnabled
    );
}

#[test]
fn csp_tracks_a_ramp() {
    let (mut w, _, mut m, h) = world(1, 1_000_000);
    m.enable(&mut w);
    let cpu = drive(&w, h[0]).config().counts_per_unit;
    let speed = 0.5; // unit/s
    let start = w.now();
    // Pipeline: the RPDO1 sent with SYNC k arrives after it, is applied at SYNC k+1 (55 µs
    // into the cycle) and interpolated over one period.
    let pipeline = PERIOD.as_secs_f64() + 55e-6;
    let mut worst: f64 = 0.0;
    let mut worst_ref: f64 = 0.0;
    for k in 0..250 {
        let t = (w.now() - start).as_secs_f64();
        m.target[0] = ((speed * (t + PERIOD.as_secs_f64())) * cpu).round() as i32;
        m.cycle(&mut w);
        let d = drive(&w, h[0]);
        let delayed = speed * ((w.now() - start).as_secs_f64() - pipeline);
        if k > 50 {
            worst = worst.max((d.position() - delayed).abs());
            worst_ref = worst_ref.max((d.position() - d.reference_position()).abs());
        }
    }
    println!(
        "ramp tracking: worst |x - delayed ramp| {worst:.2e}, |x - reference| {worst_ref:.2e} unit"
    );
    assert!(worst < 2e-5, "{worst}");
    assert!(worst_ref < 1e-5, "{worst_ref}");
    assert!((drive(&w, h[0]).position() - 0.5).abs() < 0.01);
    assert_eq!(m.state[0], Some(PowerState::OperationEnabled));
}

#[test]
fn following_error_faults_and_resets() {
    let (mut w, _, mut m, h) = world(1, 1_000_000);
    m.enable(&mut w);
    // Block the axis harder than the motor can push.
    drive_mut(&mut w, h[0]).set_external_torque(-50.0);
    for _ in 0..50 {
        m.cycle(&mut w);
    }
    assert_eq!(m.state[0], Some(PowerState::Fault));
    let e = m.emcy.last().copied().unwrap();
    assert_eq!(e.error_code, EMCY_FOLLOWING_ERROR);
    assert_eq!(e.node, node(1));
    let d = drive(&w, h[0]);
    assert_eq!(d.fault_code(), Some(EMCY_FOLLOWING_ERROR));
    assert_ne!(d.statusword() & 0x2000, 0);
    assert_eq!(d.plant().torque, 0.0);
    // Remove the load; fault reset then enable again.
    drive_mut(&mut w, h[0]).set_external_torque(0.0);
    for _ in 0..100 {
        m.cycle(&mut w); // coast to rest
    }
    m.enable(&mut w);
    assert!(m.emcy.iter().any(|e| e.is_reset()));
    assert_eq!(drive(&w, h[0]).fault_code(), None);
}

#[test]
fn injected_faults_send_their_emcy() {
    let (mut w, _, mut m, h) = world(2, 1_000_000);
    m.enable(&mut w);
    let now = w.now();
    drive_mut(&mut w, h[0]).inject(now, InjectedFault::OverTemperature);
    drive_mut(&mut w, h[1]).inject(now, InjectedFault::EncoderLoss);
    for _ in 0..3 {
        m.cycle(&mut w);
    }
    let codes: Vec<(u8, u16)> = m
        .emcy
        .iter()
        .map(|e| (e.node.get(), e.error_code))
        .collect();
    assert!(codes.contains(&(1, EMCY_OVER_TEMPERATURE)), "{codes:?}");
    assert!(codes.contains(&(2, EMCY_ENCODER_LOSS)), "{codes:?}");
    assert_eq!(m.state, vec![Some(PowerState::Fault); 2]);
    // Resets are refused while the causes persist.
    m.controlword = vec![Controlword::FAULT_RESET; 2];
    m.cycle(&mut w);
    m.cycle(&mut w);
    assert_eq!(m.state, vec![Some(PowerState::Fault); 2]);
    let now = w.now();
    drive_mut(&mut w, h[0]).clear(now, InjectedFault::OverTemperature);
    drive_mut(&mut w, h[1]).clear(now, InjectedFault::EncoderLoss);
    m.enable(&mut w);
}

#[test]
fn heartbeat_stops_when_a_node_goes_silent() {
    let (mut w, _, mut m, h) = world(2, 1_000_000);
    m.heartbeats.clear();
    let t0 = w.now();
    for _ in 0..50 {
        m.cycle(&mut w); // 200 ms
    }
    let count = |m: &Master, n: u8, from: Instant| {
        m.heartbeats
            .iter()
            .filter(|&&(t, id)| id == n && t >= from)
            .count()
    };
    assert_eq!(count(&m, 1, t0), 2);
    let t1 = w.now();
    drive_mut(&mut w, h[0]).inject(t1, InjectedFault::Silent);
    for _ in 0..125 {
        m.cycle(&mut w); // 500 ms
    }
    assert_eq!(count(&m, 1, t1), 0);
    assert_eq!(count(&m, 2, t1), 5);
    // Silent also means no TPDOs.
    m.state[0] = None;
    m.cycle(&mut w);
    assert_eq!(m.state[0], None);
    assert!(m.state[1].is_some());
    let t2 = w.now();
    drive_mut(&mut w, h[0]).clear(t2, InjectedFault::Silent);
    m.cycle(&mut w);
    assert_eq!(count(&m, 1, t2), 1);
}

#[test]
fn quick_stop_decelerates_then_disables() {
    let (mut w, _, mut m, h) = world(1, 1_000_000);
    m.enable(&mut w);
    let cpu = drive(&w, h[0]).config().counts_per_unit;
    let speed = 2.0;
    let start = w.now();
    for _ in 0..100 {
        let t = (w.now() - start).as_secs_f64() + PERIOD.as_secs_f64();
        m.target[0] = (speed * t * cpu).round() as i32;
        m.cycle(&mut w);
    }
    let v0 = drive(&w, h[0]).plant().velocity;
    assert!((v0 - speed).abs() < 0.05, "{v0}");
    let x0 = drive(&w, h[0]).position();
    m.controlword[0] = Controlword::QUICK_STOP;
    // The RPDO1 is applied at the next SYNC, whose TPDO1 reports the new state.
    m.cycle(&mut w);
    m.cycle(&mut w);
    assert_eq!(m.state[0], Some(PowerState::QuickStopActive));
    for _ in 0..50 {
        m.cycle(&mut w);
    }
    let d = drive(&w, h[0]);
    assert_eq!(m.state[0], Some(PowerState::SwitchOnDisabled));
    // Stopping distance v²/2a = 4/100 = 0.04 unit (plus the period before the ramp).
    let travelled = d.position() - x0;
    assert!(travelled > 0.03 && travelled < 0.06, "{travelled}");
    assert!(d.plant().velocity.abs() < 0.05);
}

/// Seven drives at 250 Hz on 1 Mbit/s, with the figures the bus-load budget predicts:
/// SYNC 55 µs + 7 × (RPDO1 115 + TPDO1 115 + TPDO2 95) µs = 2330 µs per 4 ms cycle.
#[test]
fn seven_drives_at_250_hz_use_about_sixty_percent() {
    let (mut w, bus, mut m, _) = world(7, 1_000_000);
    m.enable(&mut w);
    w.reset_stats(bus);
    for _ in 0..250 {
        m.cycle(&mut w);
    }
    let s = w.stats(bus);
    println!(
        "7 drives @ 250 Hz, 1 Mbit/s: utilisation {:.3}, max queueing {} , max latency {}",
        s.utilisation(),
        s.max_queue_delay,
        s.max_latency
    );
    assert!(s.utilisation() > 0.58 && s.utilisation() < 0.60, "{s:?}");
    // All 14 TPDOs of a cycle are in before the next cycle starts.
    assert_eq!(s.lost, 0);
    assert!(s.max_latency < PERIOD);
}

/// At 500 Hz the same traffic needs 2330 µs every 2 ms: the bus saturates and queues grow.
#[test]
fn seven_drives_at_500_hz_do_not_fit() {
    let mut w = SimWorld::new(1);
    let bus = w.add_bus("arm", 1_000_000);
    for n in 1..=7 {
        w.attach(bus, Cia402Drive::new(DriveConfig::new(n)));
    }
    let port = w.port(bus);
    port.set_capacity(1_000, 100_000);
    w.run_for(Duration::from_millis(1));
    port.send(
        Nmt {
            command: NmtCommand::Start,
            target: None,
        }
        .emit(),
    )
    .unwrap();
    w.run_for(Duration::from_millis(1));
    w.reset_stats(bus);
    for _ in 0..100 {
        for n in 1..=7 {
            let r = Rpdo1 {
                node: node(n),
                controlword: Controlword::DISABLE_VOLTAGE,
                target_position: 0,
            };
            port.send(r.emit()).unwrap();
        }
        port.send(SyncFrame { counter: None }.emit()).unwrap();
        w.run_for(Duration::from_millis(2));
    }
    let s = w.stats(bus);
    println!(
        "7 drives @ 500 Hz, 1 Mbit/s: utilisation {:.3}, max queueing {}",
        s.utilisation(),
        s.max_queue_delay
    );
    assert!(s.utilisation() > 0.99, "{s:?}");
    assert!(s.max_queue_delay > Duration::from_millis(10), "{s:?}");
}

fn faulty_drive_run(seed: u64) -> String {
    let mut w = SimWorld::new(seed);
    w.enable_log();
    let bus = w.add_bus("arm", 1_000_000);
    w.set_faults(
        bus,
        FaultConfig {
            drop_probability: 0.02,
            corrupt_probability: 0.02,
            delay_probability: 0.1,
            max_extra_delay: Duration::from_micros(200),
            ..FaultConfig::NONE
        },
    );
    for n in 1..=3 {
        w.attach(bus, Cia402Drive::new(DriveConfig::new(n)));
    }
    let mut m = Master::new(w.port(bus), vec![1, 2, 3]);
    w.run_for(Duration::from_millis(1));
    for k in 0..100 {
        // A lossy bus may eat the NMT start: repeat it while some drive is silent.
        if k % 10 == 0 && m.state.iter().any(Option::is_none) {
            m.send(
                Nmt {
                    command: NmtCommand::Start,
                    target: None,
                }
                .emit(),
            );
        }
        for i in 0..3 {
            if let Some(s) = m.state[i] {
                m.controlword[i] = next_command(s, m.controlword[i]);
            }
        }
        m.cycle(&mut w);
    }
    let text = w.log_text();
    assert_eq!(parse_log(&text).unwrap(), w.log());
    text
}

#[test]
fn whole_run_is_deterministic_per_seed() {
    let a = faulty_drive_run(11);
    let b = faulty_drive_run(11);
    let c = faulty_drive_run(12);
    assert_eq!(a, b);
    assert_ne!(a, c);
    assert!(a.lines().count() > 900, "{}", a.lines().count());
    assert!(a.starts_with("(0.000065) arm 701#00\n"), "{}", &a[..40]);
}

/// Record == replay(record): the master's frames, put back on the bus at the instants they
/// started, reproduce the whole log byte for byte.
#[test]
fn replaying_the_masters_frames_reproduces_the_log() {
    let (mut w, _, mut m, _) = world(3, 1_000_000);
    m.enable(&mut w);
    for k in 0..50 {
        m.target = vec![k * 40, -k * 20, k * 10];
        m.cycle(&mut w);
    }
    let end = w.now();
    let record = w.take_log();
    assert!(record.len() > 500, "{}", record.len());

    let is_master = |f: &CanFrame| {
        let id = f.raw_id();
        id == 0x000 || id == 0x080 || (0x200..0x280).contains(&id) || (0x600..0x680).contains(&id)
    };
    let mut replay = SimWorld::new(42);
    replay.enable_log();
    let bus = replay.add_bus("arm", 1_000_000);
    for n in 1..=3 {
        replay.attach(bus, Cia402Drive::new(DriveConfig::new(n)));
    }
    let script = ScriptNode::replay(&record, "arm", 1_000_000, BitTiming::WorstCase, is_master);
    let master = replay.attach(bus, script);
    replay.run_until(end);
    assert_eq!(replay.node::<ScriptNode>(master).unwrap().remaining(), 0);
    assert_eq!(format_log(replay.log()), format_log(&record));
}
