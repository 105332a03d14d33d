//! CiA 402 cyclic synchronous position over real SocketCAN.
//!
//! A master and a simulated drive ([`seam_sim_bus::Cia402Drive`], node 1, in its own
//! thread) each own a `SocketCanBus` on `vcan0` and run on wall-clock time. The master
//! selects CSP by SDO, starts the node by NMT, walks the power state machine to operation
//! enabled with RPDO1 + SYNC at 250 Hz, drives a smooth 1.5 s move and checks the drive
//! tracked it from the TPDO1s, starts a move back and quick-stops it half way, and checks the
//! drive stopped and fell to switch-on disabled. The cycles are scheduled at 250 Hz but run
//! in lock step with the drive's answers (see `Master::cycle`): an emulated machine too slow
//! for the rate slows the exchange down instead of changing it; the achieved rate, overruns
//! and SYNC → TPDO1 latency are printed. Every frame each side sent is written to
//! `$SEAM_VCAN_LOG_DIR/sent-vcan_csp-{master,drive}.log`; `tests/vcan/run.sh` checks that
//! candump saw exactly those. Run by `bash tests/vcan/run.sh` (ignored on the host).
#![allow(clippy::unwrap_used, clippy::panic)]

use embedded_can::nb::Can;
use embedded_can::Frame;
use seam_can_protocol::sdo::interpolation_period_for;
use seam_can_protocol::{
    next_command, quick_stop, Controlword, Nmt, NmtCommand, NodeId, PowerState, Rpdo1, SdoData,
    SdoRequest, SdoRequestOp, SdoResponse, SdoResponseOp, SyncFrame, Tpdo1,
};
use seam_hal::socketcan::SocketCanBus;
use seam_hal::time::{Clock, SystemClock};
use seam_hal::{CanFrame, Duration, Instant};
use seam_sim_bus::{Cia402Drive, DriveConfig};
use seam_tests::vcan::{receive_within, transmit_within, Recording, WaitError};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

const IFACE: &str = "vcan0";
const PERIOD: Duration = Duration::from_millis(4);
const WAIT: Duration = Duration::from_millis(500);
/// How long the master waits for the drive's answer to a SYNC.
const ANSWER: Duration = Duration::from_millis(200);
/// Counts per joint unit, as the simulated drive is configured.
const COUNTS: f64 = 10_000.0;
/// The smooth move: +0.5 unit in 1.5 s (375 cycles), minimum jerk.
const MOVE_COUNTS: f64 = 5_000.0;
const MOVE_CYCLES: u32 = 375;

type Bus = Recording<SocketCanBus>;

fn node() -> NodeId {
    NodeId::new(1).unwrap()
}

/// Minimum-jerk profile from 0 to 1 over s in [0, 1].
fn min_jerk(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
}

/// Runs the drive on its own socket until `stop`, then hands back the drive and its bus.
fn run_drive(mut bus: Bus, clock: SystemClock, stop: Arc<AtomicBool>) -> (Cia402Drive, Bus, u64) {
    let mut cfg = DriveConfig::new(1);
    cfg.counts_per_unit = COUNTS;
    cfg.boot_time = clock.now();
    let mut drive = Cia402Drive::new(cfg);
    let mut tx_failures = 0u64;
    while !stop.load(Ordering::Relaxed) {
        // Sleep until the next frame or the drive's next deadline (at most 1 ms). The
        // socket wait has millisecond resolution, so a shorter deadline is slept out.
        let now = clock.now();
        let wait = drive
            .next_deadline()
            .map_or(1_000, |t| (t - now).as_micros().clamp(0, 1_000))
            .unsigned_abs();
        let mut out = Vec::new();
        let first = if wait < 1_000 {
            std::thread::sleep(std::time::Duration::from_micros(wait));
            bus.receive()
        } else {
            bus.inner_mut()
                .receive_timeout(std::time::Duration::from_micros(wait))
        };
        let mut next = first;
        loop {
            match next {
                Ok(f) => drive.handle(clock.now(), &f, &mut |reply| out.push(reply)),
                Err(nb::Error::WouldBlock) => break,
                Err(nb::Error::Other(e)) => panic!("drive receive: {e}"),
            }
            next = bus.receive();
        }
        drive.poll(clock.now(), &mut |f| out.push(f));
        for f in &out {
            if transmit_within(&mut bus, f, &clock, WAIT).is_err() {
                tx_failures += 1;
            }
        }
    }
    (drive, bus, tx_failures)
}

/// What the master last heard from the drive.
#[derive(Default)]
struct Seen {
    boot_up: bool,
    state: Option<PowerState>,
    position: Option<i32>,
    tpdo1: u32,
    sdo: Vec<SdoResponse>,
    emcy: Vec<CanFrame>,
    other: Vec<CanFrame>,
}

impl Seen {
    fn take(&mut self, f: CanFrame) {
        let id = f.raw_id();
        if id == 0x181 {
            let t = Tpdo1::parse(&f).unwrap();
            self.state = Some(t.statusword.power_state().unwrap());
            self.position = Some(t.position_actual);
            self.tpdo1 += 1;
        } else if id == 0x581 {
            self.sdo.push(SdoResponse::parse(&f).unwrap());
        } else if id == 0x701 {
            if f.data() == [0x00] {
                self.boot_up = true;
            }
        } else if id == 0x281 {
            // TPDO2, velocity actual: not needed here.
        } else if id == 0x081 {
            self.emcy.push(f);
        } else {
            self.other.push(f);
        }
    }
}

struct Master {
    bus: Bus,
    clock: SystemClock,
    seen: Seen,
    last_cw: Controlword,
    /// Scheduled time of the next cycle.
    next: Instant,
    /// Largest lateness of a cycle against its schedule.
    worst_late: Duration,
    /// Cycles that started more than a period late.
    overruns: u32,
    /// SYNC to TPDO1, per cycle.
    latencies: Vec<Duration>,
    cycles: u32,
}

impl Master {
    fn drain(&mut self) {
        loop {
            match self.bus.receive() {
                Ok(f) => self.seen.take(f),
                Err(nb::Error::WouldBlock) => return,
                Err(nb::Error::Other(e)) => panic!("master receive: {e}"),
            }
        }
    }

    fn send(&mut self, f: &CanFrame) {
        transmit_within(&mut self.bus, f, &self.clock, WAIT).unwrap();
    }

    /// An expedited SDO download, waiting for the drive's confirmation.
    fn sdo_write(&mut self, index: u16, subindex: u8, data: &[u8]) {
        let request = SdoRequest {
            node: node(),
            index,
            subindex,
            op: SdoRequestOp::Download(SdoData::new(data).unwrap()),
        };
        self.send(&request.emit());
        let deadline = self.clock.now() + WAIT;
        while self.clock.now() < deadline {
            match receive_within(&mut self.bus, &self.clock, WAIT) {
                Ok(f) => self.seen.take(f),
                Err(WaitError::Timeout) => break,
                Err(e) => panic!("{e}"),
            }
            if let Some(r) = self.seen.sdo.iter().find(|r| r.answers(&request)) {
                assert_eq!(r.op, SdoResponseOp::Download, "SDO {index:04X}:{subindex}");
                return;
            }
        }
        panic!("no SDO answer for {index:04X}:{subindex}");
    }

    /// One servo cycle: waits for its slot, sends RPDO1 (`cw`, `target`) then SYNC, and
    /// waits for the drive's TPDO1 answer. Returns the state and position it reported.
    ///
    /// The master runs in lock step: the next SYNC never goes out before the answer to the
    /// last one, so the exchange is the same however slowly an emulated machine runs; a
    /// slot missed because an answer came late is counted as an overrun and skipped.
    ///
    /// # Panics
    ///
    /// If the drive does not answer within [`ANSWER`].
    fn cycle(&mut self, cw: Controlword, target: i32) -> (PowerState, i32) {
        let now = self.clock.now();
        if now < self.next {
            std::thread::sleep(std::time::Duration::from_micros(
                (self.next - now).as_micros().unsigned_abs(),
            ));
        }
        let now = self.clock.now();
        let late = now - self.next;
        if late > self.worst_late {
            self.worst_late = late;
        }
        self.next += PERIOD;
        if late > PERIOD {
            // Overran a whole period: keep the rate, drop the missed slots.
            self.overruns += 1;
            self.next = now + PERIOD;
        }
        self.send(
            &Rpdo1 {
                node: node(),
                controlword: cw,
                target_position: target,
            }
            .emit(),
        );
        let sync_at = self.clock.now();
        self.send(&SyncFrame { counter: None }.emit());
        self.last_cw = cw;
        self.cycles += 1;
        let deadline = sync_at + ANSWER;
        while self.seen.tpdo1 < self.cycles && self.clock.now() < deadline {
            match self
                .bus
                .inner_mut()
                .receive_timeout(std::time::Duration::from_millis(1))
            {
                Ok(f) => self.seen.take(f),
                Err(nb::Error::WouldBlock) => {}
                Err(nb::Error::Other(e)) => panic!("master receive: {e}"),
            }
        }
        assert_eq!(
            self.seen.tpdo1, self.cycles,
            "no TPDO1 for SYNC {}",
            self.cycles
        );
        self.latencies.push(self.clock.now() - sync_at);
        self.drain();
        (self.seen.state.unwrap(), self.seen.position.unwrap())
    }
}

#[test]
#[ignore = "needs vcan0: run by bash tests/vcan/run.sh"]
fn csp_enable_move_and_quick_stop_on_vcan0() {
    let clock = SystemClock::new();
    // Both sockets exist before the drive boots, so that nothing it sends is missed.
    let master_bus = Recording::new(SocketCanBus::open(IFACE).unwrap(), IFACE, clock);
    let drive_bus = Recording::new(SocketCanBus::open(IFACE).unwrap(), IFACE, clock);
    let stop = Arc::new(AtomicBool::new(false));
    let drive = {
        let stop = Arc::clone(&stop);
        std::thread::spawn(move || run_drive(drive_bus, clock, stop))
    };
    let mut m = Master {
        bus: master_bus,
        clock,
        seen: Seen::default(),
        last_cw: Controlword::DISABLE_VOLTAGE,
        next: Instant::ZERO,
        worst_late: Duration::ZERO,
        overruns: 0,
        latencies: Vec::new(),
        cycles: 0,
    };

    // Boot-up, then CSP and a 4 ms interpolation period by SDO, then NMT start.
    let deadline = clock.now() + WAIT;
    while !m.seen.boot_up && clock.now() < deadline {
        if let Ok(f) = receive_within(&mut m.bus, &clock, Duration::from_millis(10)) {
            m.seen.take(f);
        }
    }
    assert!(m.seen.boot_up, "no boot-up heartbeat from node 1");
    m.sdo_write(0x6060, 0, &[8]);
    let (units, exponent) = interpolation_period_for(4_000).unwrap();
    m.sdo_write(0x60C2, 1, &[units]);
    m.sdo_write(0x60C2, 2, &[exponent as u8]);
    m.send(
        &Nmt {
            command: NmtCommand::Start,
            target: Some(node()),
        }
        .emit(),
    );

    // Enable: walk the power state machine, holding the position the drive reports. The
    // master decides on the latest TPDO1 it has; the checks use only cycles whose TPDO1
    // came in time (`Some`).
    m.next = clock.now() + PERIOD;
    let t_enable = clock.now();
    let mut hold = 0i32;
    let mut enabled_after = None;
    for k in 0..100u32 {
        let state = m.seen.state.unwrap_or(PowerState::NotReadyToSwitchOn);
        if state == PowerState::OperationEnabled {
            enabled_after = Some(k);
            break;
        }
        hold = m.seen.position.unwrap_or(0);
        let cw = next_command(state, m.last_cw);
        m.cycle(cw, hold);
    }
    let enabled_after = enabled_after.expect("drive never reached operation enabled");
    println!(
        "operation enabled after {enabled_after} cycles ({:.1} ms)",
        (clock.now() - t_enable).as_secs_f64() * 1e3
    );
    for _ in 0..25 {
        let (state, _) = m.cycle(Controlword::ENABLE_OPERATION, hold);
        assert_eq!(state, PowerState::OperationEnabled);
    }

    // The smooth move. The drive interpolates each target over the next period, so the
    // position it reports at SYNC k is compared with the target sent at cycle k − 1.
    let start = f64::from(hold);
    let target_at = |k: u32| {
        (start + MOVE_COUNTS * min_jerk(f64::from(k) / f64::from(MOVE_CYCLES))).round() as i32
    };
    let mut errors = Vec::new();
    let t_move = clock.now();
    for k in 1..=MOVE_CYCLES + 50 {
        let (state, pos) = m.cycle(Controlword::ENABLE_OPERATION, target_at(k));
        assert_eq!(state, PowerState::OperationEnabled, "cycle {k}");
        errors.push(f64::from(pos - target_at(k - 1)));
    }
    let worst = errors.iter().fold(0.0f64, |a, e| a.max(e.abs()));
    let rms = (errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt();
    let end = target_at(MOVE_CYCLES);
    let settled = m.seen.position.unwrap();
    let move_s = (clock.now() - t_move).as_secs_f64();
    println!(
        "move {} -> {end} counts, {} cycles in {move_s:.3} s ({:.0} Hz): error vs previous \
         target worst {worst:.0}, RMS {rms:.1} counts; settled at {settled}",
        start as i32,
        errors.len(),
        errors.len() as f64 / move_s
    );
    assert!(worst < 200.0, "tracking error {worst} counts");
    assert!(
        (settled - end).abs() <= 10,
        "settled at {settled}, target {end}"
    );

    // A move back, quick-stopped half way.
    let back = |k: u32| {
        (f64::from(end) - MOVE_COUNTS * min_jerk(f64::from(k) / f64::from(MOVE_CYCLES))).round()
            as i32
    };
    for k in 1..=MOVE_CYCLES / 2 {
        m.cycle(Controlword::ENABLE_OPERATION, back(k));
    }
    let at_stop = m.seen.position.unwrap();
    let commanded_stop = back(MOVE_CYCLES / 2);
    let mut states = Vec::new();
    let mut positions = Vec::new();
    for _ in 0..50 {
        // Quick stop until the drive has ramped down by itself, then disable voltage.
        let state = m.seen.state.unwrap();
        let cw = if state == PowerState::SwitchOnDisabled && !states.is_empty() {
            Controlword::DISABLE_VOLTAGE
        } else {
            quick_stop(PowerState::OperationEnabled)
        };
        let (s, p) = m.cycle(cw, commanded_stop);
        states.push(s);
        positions.push(p);
    }
    let final_state = m.seen.state.unwrap();
    let final_pos = m.seen.position.unwrap();
    println!(
        "quick stop at {at_stop} counts (moving back): states {:?}, ended {final_state} at {final_pos}",
        dedup(&states)
    );
    assert!(
        states.iter().all(|s| matches!(
            s,
            PowerState::QuickStopActive | PowerState::SwitchOnDisabled
        )),
        "after the quick stop: {states:?}"
    );
    assert_eq!(final_state, PowerState::SwitchOnDisabled);
    // Stopped: with the power stage off the axis coasts out the last of its speed on the
    // damping (time constant J/b = 0.1 s, a few tens of counts), so "at rest" is: never
    // moving forward again, and less than 10 counts over the last 10 answers; all of it
    // well short of where the move back was going.
    assert!(
        positions.windows(2).all(|w| w[1] <= w[0]),
        "moved forward after the quick stop: {positions:?}"
    );
    let tail = &positions[positions.len() - 10..];
    assert!(tail[0] - tail[9] < 10, "not at rest: {tail:?}");
    assert!(
        final_pos > back(MOVE_CYCLES) + 1_000,
        "did not stop: {final_pos}"
    );
    assert!(
        (final_pos - at_stop).abs() < 400,
        "stopped {final_pos}, from {at_stop}"
    );

    // Let the drive's last frames through, then stop it.
    std::thread::sleep(std::time::Duration::from_millis(20));
    m.drain();
    stop.store(true, Ordering::Relaxed);
    let (drive, drive_bus, tx_failures) = drive.join().unwrap();
    m.drain();
    m.bus.write_log("vcan_csp-master").unwrap();
    drive_bus.write_log("vcan_csp-drive").unwrap();

    let mut lat: Vec<i64> = m.latencies.iter().map(|d| d.as_micros()).collect();
    lat.sort_unstable();
    let pct = |q: f64| lat[((lat.len() - 1) as f64 * q).round() as usize];
    println!(
        "{} cycles, period {} us: worst lateness {:.3} ms, {} overruns; SYNC -> TPDO1 median \
         {} us, p99 {} us, max {} us; master sent {} frames, drive sent {} ({} TPDO1 seen)",
        m.cycles,
        PERIOD.as_micros(),
        m.worst_late.as_secs_f64() * 1e3,
        m.overruns,
        pct(0.5),
        pct(0.99),
        pct(1.0),
        m.bus.sent().len(),
        drive_bus.sent().len(),
        m.seen.tpdo1
    );
    assert_eq!(tx_failures, 0);
    assert!(m.seen.emcy.is_empty(), "EMCY: {:?}", m.seen.emcy);
    assert!(
        m.seen.other.is_empty(),
        "unexpected frames: {:?}",
        m.seen.other
    );
    assert_eq!(m.seen.tpdo1, m.cycles, "one TPDO1 per SYNC");
    assert_eq!(
        drive.power_state(),
        seam_sim_bus::PowerState::SwitchOnDisabled
    );
    assert_eq!(drive.mode(), 8);
    // The axis may have crept on a little since the last TPDO1.
    assert!(
        (drive.position_actual() - final_pos).abs() < 10,
        "drive at {}, last reported {final_pos}",
        drive.position_actual()
    );
    // Three SDO writes, NMT start, then RPDO1 + SYNC per cycle.
    assert_eq!(m.bus.sent().len() as u32, 4 + 2 * m.cycles);
}

fn dedup(states: &[PowerState]) -> Vec<PowerState> {
    let mut v: Vec<PowerState> = Vec::new();
    for s in states {
        if v.last() != Some(s) {
            v.push(*s);
        }
    }
    v
}
