//! The controller's servo tick for the default 20-DoF robot, timed inside the closed loop,
//! beside a bare rsruckig `update` of the same groups in the same run.
//!
//! Run with `cargo bench -p seam-world --bench tick`. Prints mean, p99, p99.99 and max of
//! `Controller::tick` (plan lookup, spline interpolation, the jerk limiter of every group,
//! RPDO1 + SYNC encoding for every node) over all six methods, the same for chunk arrival
//! through the link (`Uplink::on_datagram` of the datagram that completes a chunk: MAC,
//! replay window, reassembly, decode, validation, then `on_chunk`: align, blend, weights,
//! spline), for every other datagram (fragments, time sync, Hello), for `Uplink::poll`
//! (request and Status encoding), and a bare rsruckig update of the six groups
//! (7, 7, 2, 2, 1, 1 DoF) re-targeted every tick.
#![allow(clippy::indexing_slicing)]

use rsruckig::prelude::*;
use seam_controller::config::RobotConfig;
use seam_controller::Method;
use seam_world::record::{Recorder, Sink as _, StepKind};
use seam_world::sim::{run, Call, SimOptions};
use seam_world::source::ScriptedChunks;
use std::cell::RefCell;
use std::hint::black_box;
use std::time::Instant;

const SECONDS_PER_METHOD: f64 = 70.0;

thread_local! {
    static START: RefCell<Option<Instant>> = const { RefCell::new(None) };
    static TICK: RefCell<Vec<u64>> = RefCell::new(Vec::with_capacity(200_000));
    static CHUNK: RefCell<Vec<u64>> = RefCell::new(Vec::with_capacity(10_000));
    static DATAGRAM: RefCell<Vec<u64>> = RefCell::new(Vec::with_capacity(20_000));
    static POLL: RefCell<Vec<u64>> = RefCell::new(Vec::with_capacity(200_000));
}

fn hook(call: Call, inside: bool) {
    if inside {
        START.with(|s| *s.borrow_mut() = Some(Instant::now()));
        return;
    }
    let ns = START.with(|s| s.borrow().map(|t| t.elapsed().as_nanos() as u64));
    let Some(ns) = ns else { return };
    match call {
        Call::Tick => TICK.with(|v| v.borrow_mut().push(ns)),
        Call::Chunk => CHUNK.with(|v| v.borrow_mut().push(ns)),
        Call::Datagram => DATAGRAM.with(|v| v.borrow_mut().push(ns)),
        Call::Poll => POLL.with(|v| v.borrow_mut().push(ns)),
        Call::Frame => {}
    }
}

struct Stats {
    n: usize,
    mean: f64,
    p99: f64,
    p9999: f64,
    max: f64,
}

fn stats(ns: &mut [u64]) -> Stats {
    ns.sort_unstable();
    let q =
        |p: f64| ns[((ns.len() as f64 * p).ceil() as usize).clamp(1, ns.len()) - 1] as f64 / 1e3;
    Stats {
        n: ns.len(),
        mean: ns.iter().sum::<u64>() as f64 / ns.len() as f64 / 1e3,
        p99: q(0.99),
        p9999: q(0.9999),
        max: *ns.last().unwrap_or(&0) as f64 / 1e3,
    }
}

fn print(name: &str, s: &Stats) {
    println!(
        "{name:<44} n={:>7}  mean {:>7.2} us  p99 {:>7.2} us  p99.99 {:>7.2} us  max {:>8.2} us",
        s.n, s.mean, s.p99, s.p9999, s.max
    );
}

fn bare_ruckig<const N: usize>(ticks: usize, dt: f64, phase: f64, out: &mut [u64]) {
    let mut otg = Ruckig::<N, ThrowErrorHandler>::new(None, dt);
    let mut input = InputParameter::<N>::new(None);
    let mut output = OutputParameter::<N>::new(None);
    for i in 0..N {
        input.max_velocity[i] = 2.0;
        input.max_acceleration[i] = 10.0;
        input.max_jerk[i] = 100.0;
    }
    for (k, slot) in out.iter_mut().enumerate().take(ticks) {
        let t = k as f64 * dt;
        for i in 0..N {
            // A feasible moving reference, re-targeted every tick: the naive limiter.
            input.target_position[i] = 0.5 * (2.0 * (t + 0.02) + phase + i as f64).sin();
        }
        let t0 = Instant::now();
        let r = otg.update(black_box(&input), &mut output);
        *slot += t0.elapsed().as_nanos() as u64;
        black_box(&r);
        output.pass_to_input(&mut input);
    }
}

fn main() {
    let c = RobotConfig::bimanual();
    println!(
        "seam tick bench: {} DoF, {} groups, {} Hz, {} s per method, all six methods",
        c.dof(),
        c.groups().len(),
        c.servo_hz,
        SECONDS_PER_METHOD
    );
    for m in Method::ALL {
        let mut o = SimOptions::new(m, SECONDS_PER_METHOD, 5);
        o.control_scope = Some(hook);
        let mut src = ScriptedChunks::new(&c, 5);
        let r = run(&c, &o, &mut src).report;
        assert_eq!(r.limits.violations, 0);
    }
    let mut tick = TICK.with(|v| v.borrow().clone());
    let mut chunk = CHUNK.with(|v| v.borrow().clone());
    let mut datagram = DATAGRAM.with(|v| v.borrow().clone());
    let mut poll = POLL.with(|v| v.borrow().clone());
    let ticks = tick.len();
    let dt = 1.0 / f64::from(c.servo_hz);
    // Same groups as the robot: 7, 7, 2, 2, 1, 1 DoF, one update each per tick.
    let mut bare = vec![0u64; ticks];
    bare_ruckig::<7>(ticks, dt, 0.0, &mut bare);
    bare_ruckig::<7>(ticks, dt, 1.0, &mut bare);
    bare_ruckig::<2>(ticks, dt, 2.0, &mut bare);
    bare_ruckig::<2>(ticks, dt, 3.0, &mut bare);
    bare_ruckig::<1>(ticks, dt, 4.0, &mut bare);
    bare_ruckig::<1>(ticks, dt, 5.0, &mut bare);
    let t = stats(&mut tick);
    let b = stats(&mut bare);
    let a = stats(&mut chunk);
    print("Controller::tick (20 DoF, 6 groups, 3 buses)", &t);
    print("bare rsruckig update, same 6 groups", &b);
    print("Uplink::on_datagram completing a chunk", &a);
    print(
        "Uplink::on_datagram, other datagrams",
        &stats(&mut datagram),
    );
    print("Uplink::poll (request, Status)", &stats(&mut poll));
    println!(
        "ratio tick/bare: mean {:.3}  p99 {:.3}  p99.99 {:.3}",
        t.mean / b.mean,
        t.p99 / b.p99,
        t.p9999 / b.p9999
    );
    recording(&c);
}

/// Periods of the recording part.
const RECORDED_PERIODS: usize = 5_000;

/// What recording adds to a servo period on the control path: encoding the node's I/O
/// calls of one period into a recorder buffer and handing it to the writer thread
/// (`Recorder::begin`, one push per call, `commit`), on the calls of a recorded run.
fn recording(c: &RobotConfig) {
    let mut o = SimOptions::new(Method::AsyncBlend, SECONDS_PER_METHOD, 5);
    o.record = true;
    let mut src = ScriptedChunks::new(c, 5);
    let Some(session) = run(c, &o, &mut src).recording else {
        println!("recording: nothing recorded");
        return;
    };
    let path = std::env::temp_dir().join(format!("seam-tick-bench-{}.mcap", std::process::id()));
    let Ok(mut rec) = Recorder::create(&path) else {
        println!("recording: cannot create {}", path.display());
        return;
    };
    let mut ns = Vec::with_capacity(RECORDED_PERIODS);
    let mut encode = Vec::with_capacity(RECORDED_PERIODS);
    // Paced as a servo loop is, though faster (0.5 ms a period instead of 4): the writer
    // thread decodes each period and writes the file while the next one is made.
    for step in session
        .steps
        .iter()
        .filter(|s| s.kind == StepKind::Poll)
        .take(RECORDED_PERIODS)
    {
        std::thread::sleep(std::time::Duration::from_micros(500));
        let t0 = std::time::Instant::now();
        if let Some(buf) = rec.begin(step.kind, seam_hal::Instant::from_micros(step.now_us)) {
            for io in &step.io {
                buf.push(io.as_ref());
            }
        }
        let t1 = std::time::Instant::now();
        rec.commit();
        let t2 = std::time::Instant::now();
        let n = |d: std::time::Duration| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX);
        encode.push(n(t1 - t0));
        ns.push(n(t2 - t0));
    }
    let Some(description) = session.description.clone() else {
        return;
    };
    let kept = rec.finish(description);
    let _ = std::fs::remove_file(&path);
    print("recording one period: encoding", &stats(&mut encode));
    print("recording one period: encoding + handoff", &stats(&mut ns));
    if let Ok(k) = kept {
        println!("recording: {} periods kept, {} dropped", k.steps, k.dropped);
    }
}
