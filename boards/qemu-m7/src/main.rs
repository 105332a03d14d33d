//! The seam servo node on a Cortex-M7, under QEMU (`mps2-an500`), in virtual time.
//!
//! ```text
//!  Policy (link protocol, policy side) ══ datagrams ══╗
//!                                  Node::servo(now), Node::serve_link(now) ══ CAN ══ Motors (MIT echo)
//! ```
//!
//! For each of the six methods a node is built for the default 20-DoF robot with MIT motors
//! ([`robot`]) and run for [`TICKS_PER_METHOD`] servo periods: the policy opens a session,
//! answers every request with a chunk, a stop is requested and the robot resumed. `now`
//! advances one servo period per tick; there is no real clock. Each period runs
//! `Node::servo` (the tick and its frames) and then `Node::serve_link` (the datagrams), each timed
//! in instructions ([`measure`]); at the end the figures are printed over semihosting and
//! the run exits with success only if every check held, allocations after start included.

#![no_std]
#![no_main]

mod heap;
mod io;
mod measure;
mod motors;
mod policy;
mod robot;
mod stages;

use core::fmt::Write as _;
use core::panic::PanicInfo;

use cortex_m_rt::{entry, exception, ExceptionFrame};
use cortex_m_semihosting::{debug, hprintln};
use rand_chacha::rand_core::{RngCore, SeedableRng};
use rand_chacha::ChaCha20Rng;
use seam_controller::config::{RobotConfig, MAX_GROUP_DOF};
use seam_controller::safety::{FaultReason, StopReason};
use seam_controller::uplink::UplinkConfig;
use seam_controller::{Method, Node, SafetyState};
use seam_hal::{Duration, Instant};
use seam_limiter::{JointLimits, Limiter, LimiterStats, SizedLimiter};
use seam_link_protocol::Key;

use io::{BoardIo, CALLS};
use measure::{Clock, Samples, Summary};
use motors::Motors;
use policy::Policy;

/// Servo periods run per method.
const TICKS_PER_METHOD: u32 = 4_000;
/// Every tick of the run.
const TICKS: usize = Method::ALL.len() * TICKS_PER_METHOD as usize;
/// Room for the samples of switches to a new chunk (one per chunk executed).
const SWITCHES: usize = 1_024;
/// The tick (within a method's run) at which a stop is requested, and at which it resumes.
const STOP_AT: u32 = 2_100;
const RESUME_AT: u32 = 2_350;
/// Periods with the e-stop asserted after the measured ones (not timed).
const ESTOP_TICKS: u32 = 100;
/// Most periods after the e-stop's reset for the robot to run again.
const AFTER_RESET_TICKS: u32 = 1_000;

/// What one method's run showed.
#[derive(Default)]
struct Run {
    ticks: u32,
    /// Sum and maximum of `Node::servo`'s instructions.
    sum: u64,
    max: u32,
    /// Most instructions of one period's `Node::serve_link`.
    link_max: u32,
    running: u32,
    held_requested: bool,
    ran_after_resume: bool,
    fault: Option<SafetyState>,
    executed: u32,
    link_clean: bool,
    init_allocs: usize,
    heap_used: usize,
    allocs: usize,
    /// The state at the first period with the e-stop asserted,
    estop_first: Option<SafetyState>,
    /// ... and whether it was latched as `Fault(EStop)` at the last.
    estop_latched: bool,
    /// Every motor got damping-only commands under the e-stop.
    all_damped: bool,
    /// A reset was refused while the e-stop was held, and taken once it was released.
    reset: bool,
    /// The robot ran again after the reset.
    ran_after_reset: bool,
}

/// Everything measured, over all methods.
struct Totals<'c> {
    clock: &'c Clock,
    /// `Node::servo`, every period: the part whose frames are due.
    servo: Samples<TICKS>,
    /// `Node::servo` in the periods that switched to a new chunk (a seam),
    switch: Samples<SWITCHES>,
    /// ... and in the three periods after them.
    after_switch: [Samples<SWITCHES>; 3],
    /// `Node::servo` in the first period of each requested stop.
    stop: Samples<8>,
    /// `Node::serve_link` in the periods whose datagrams completed a chunk.
    chunk: Samples<TICKS>,
    /// `Node::servo` + `Node::serve_link`: the whole period's work.
    period: Samples<TICKS>,
    /// Stack the loop's calls took below the frame that holds the node, at most.
    stack: usize,
}

/// Builds a node for `method` (the `index`th run) and runs it for [`TICKS_PER_METHOD`]
/// periods against `motors` and a fresh policy, timing every `Node::servo` and
/// `Node::serve_link` into `totals`.
fn run_method(method: Method, index: u32, motors: &mut Motors, totals: &mut Totals) -> Run {
    let config = robot::robot();
    let key = Key::new([0x5e; 32]);
    let period = Duration::from_micros(config.servo_period_us() as i64);
    let start = Instant::from_micros(1_000_000 + u64::from(index) * 100_000_000);
    // No TRNG on this board: the node's entropy is a seeded generator (a real board
    // seeds from its RNG peripheral).
    let mut entropy = ChaCha20Rng::seed_from_u64(0x5ea3 + u64::from(index));
    let mut nonce = [0u8; 16];
    entropy.fill_bytes(&mut nonce);
    let before = heap::allocations();
    let node = Node::new(
        config,
        method,
        key.clone(),
        UplinkConfig::default(),
        start,
        &mut entropy,
    );
    let mut node = match node {
        Ok(n) => n,
        Err(e) => fail(format_args!("{} node: {e}", method.as_str())),
    };
    let mut policy = Policy::new(&config, key, nonce);
    let mut io = BoardIo::new(totals.clock);
    let mut run = Run {
        init_allocs: heap::allocations() - before,
        heap_used: heap::used(),
        ..Run::default()
    };
    let built = heap::allocations();
    let loop_sp = measure::stack::paint();
    let mut since_switch: Option<usize> = None;
    for k in 0..TICKS_PER_METHOD {
        let now = start + Duration::from_micros(period.as_micros() * i64::from(k));
        if k == STOP_AT {
            node.request_stop(now);
        }
        if k == RESUME_AT {
            node.resume(now);
        }
        policy.poll(now, &mut io.downlink);
        io.chunk_taken = false;
        let executed = node.controller().scheduler().counters().executed;
        let t = totals.clock.now();
        let out = node.servo(now, &mut io);
        let servo = totals.clock.insns_since(t);
        // The rest of the period: the link, after the period's frames are out.
        let t = totals.clock.now();
        node.serve_link(now, &mut io);
        let link = totals.clock.insns_since(t);
        totals.servo.push(servo);
        totals.period.push(servo + link);
        if k == STOP_AT {
            totals.stop.push(servo);
        }
        if let Some(a) = since_switch.and_then(|k| totals.after_switch.get_mut(k)) {
            a.push(servo);
        }
        since_switch = since_switch.map(|k| k + 1);
        if node.controller().scheduler().counters().executed != executed {
            totals.switch.push(servo);
            since_switch = Some(0);
        }
        if io.chunk_taken {
            totals.chunk.push(link);
        }
        run.ticks += 1;
        run.sum += u64::from(servo);
        run.max = run.max.max(servo);
        run.link_max = run.link_max.max(link);
        deliver(&mut io, motors, &mut policy, now);
        match out.state {
            SafetyState::Running => {
                run.running += 1;
                run.ran_after_resume |= k > RESUME_AT;
            }
            SafetyState::Holding(StopReason::Requested) => run.held_requested = true,
            SafetyState::Fault(_) => run.fault = run.fault.or(Some(out.state)),
            _ => {}
        }
    }
    run.allocs = heap::allocations() - built;
    run.executed = node.controller().scheduler().counters().executed;
    run.link_clean = node.uplink().link_counters().total_dropped() == 0
        && policy.counters.refused == 0
        && policy.counters.send_errors == 0
        && policy.counters.busy == 0;
    totals.stack = totals
        .stack
        .max(loop_sp.saturating_sub(measure::stack::low_water()));
    report_method(method, &node, &policy, &io, &run);
    if io.can_overflow + io.downlink.overflow + io.uplink.overflow > 0 {
        fail(format_args!("{}: a queue overflowed", method.as_str()));
    }
    estop_and_reset(
        &mut node,
        &mut io,
        motors,
        &mut policy,
        &mut run,
        start,
        period,
    );
    run.allocs = heap::allocations() - built;
    hprintln!(
        "{:<12} e-stop: first period {:?}, latched {}, every motor damped {} ({} damping commands), reset refused while held then taken {}, running again after the reset {} | allocs after, e-stop included={}",
        "",
        run.estop_first,
        run.estop_latched,
        run.all_damped,
        motors.damping,
        run.reset,
        run.ran_after_reset,
        run.allocs
    );
    run
}

/// Frames to the motors and their replies back, datagrams to the policy.
fn deliver(io: &mut BoardIo, motors: &mut Motors, policy: &mut Policy, now: Instant) {
    while let Some((bus, f)) = io.can_tx.pop_front() {
        if let Some(reply) = motors.answer(bus, &f) {
            if io.can_rx.push_back((bus, reply)).is_err() {
                io.can_overflow += 1;
            }
        }
    }
    while let Some(d) = io.uplink.front() {
        policy.on_datagram(now, d);
        io.uplink.pop();
    }
}

/// One period, not timed.
fn period_untimed(
    node: &mut Node,
    io: &mut BoardIo,
    motors: &mut Motors,
    policy: &mut Policy,
    now: Instant,
) -> SafetyState {
    policy.poll(now, &mut io.downlink);
    let out = node.servo(now, io);
    node.serve_link(now, io);
    deliver(io, motors, policy, now);
    out.state
}

/// After the measured periods (not timed): the e-stop asserted for [`ESTOP_TICKS`], then
/// released, the faults reset, and up to [`AFTER_RESET_TICKS`] for the robot to run again.
#[allow(clippy::too_many_arguments)]
fn estop_and_reset(
    node: &mut Node,
    io: &mut BoardIo,
    motors: &mut Motors,
    policy: &mut Policy,
    run: &mut Run,
    start: Instant,
    period: Duration,
) {
    let at = |k: u32| start + Duration::from_micros(period.as_micros() * i64::from(k));
    motors.clear_damped();
    io.estop = true;
    let mut k = TICKS_PER_METHOD;
    let mut first_state = None;
    for _ in 0..ESTOP_TICKS {
        let state = period_untimed(node, io, motors, policy, at(k));
        first_state = first_state.or(Some(state));
        k += 1;
    }
    run.estop_first = first_state;
    run.estop_latched = node.state() == SafetyState::Fault(FaultReason::EStop);
    run.all_damped = motors.all_damped();
    io.estop = false;
    let refused_held = !node.reset_faults(at(k), true);
    run.reset = refused_held && node.reset_faults(at(k), false);
    for _ in 0..AFTER_RESET_TICKS {
        if period_untimed(node, io, motors, policy, at(k)) == SafetyState::Running {
            run.ran_after_reset = true;
            break;
        }
        k += 1;
    }
}

fn report_method(method: Method, node: &Node, policy: &Policy, io: &BoardIo, run: &Run) {
    let s = node.controller().scheduler().counters();
    let u = node.uplink().counters();
    let link = node.uplink().link_counters();
    let p = &policy.counters;
    hprintln!(
        "{:<12} ticks={} servo mean={} max={} link max={} running={} | requests={} chunks sent={} executed={} stale={} skipped={} rejected={} | sessions={} link drops={} policy refused={} rejects={} | init allocs={} allocs after={}",
        method.as_str(),
        run.ticks,
        run.sum / u64::from(run.ticks.max(1)),
        run.max,
        run.link_max,
        run.running,
        u.requests_sent,
        p.chunks,
        s.executed,
        s.stale,
        s.skipped,
        s.rejected,
        u.sessions,
        link.total_dropped(),
        p.refused,
        p.rejects,
        run.init_allocs,
        run.allocs,
    );
    let mut line: heapless::String<256> = heapless::String::new();
    for (i, call) in CALLS.iter().enumerate() {
        let (n, insns, max) = (io.calls[i], io.call_insns[i], io.call_max[i]);
        if n > 0 && insns > 0 {
            let _ = write!(
                line,
                " {call:?} {n}x mean {} max {max};",
                insns / u64::from(n)
            );
        }
    }
    hprintln!("{:<12} calls:{}", "", line);
    let mut l = LimiterStats::default();
    for g in node.controller().limiter_stats() {
        l += g;
    }
    hprintln!(
        "{:<12} limiters (group-ticks, DoF-ticks): pass-through {} rejoin {} stopping {} holding {} | offsets planned {} seams {} linear {} min-time {} clamped {} replans {} fallbacks {} position clamps {} ruckig errors {}",
        "",
        l.pass_through_ticks,
        l.rejoin_ticks,
        l.stopping_ticks,
        l.holding_ticks,
        l.offsets_planned,
        l.jumps,
        l.linear_ticks,
        l.min_time_ticks,
        l.clamped,
        l.replans,
        l.fallbacks,
        l.position_clamps,
        l.ruckig_errors,
    );
}

/// What the node's jerk limiters hold on the heap: the controller sizes each group's limiter
/// to it (`SizedLimiter`: capacity 1, 2, 4 or 8); a `Limiter<MAX_GROUP_DOF>` for every group
/// is measured beside it.
fn report_limiter_heap(config: &RobotConfig) {
    let dt = 1.0 / f64::from(config.servo_hz);
    let mut sized = 0;
    let mut widest = 0;
    for g in config.groups() {
        let limits: heapless::Vec<JointLimits, MAX_GROUP_DOF> =
            g.joints().iter().map(|j| j.limits).collect();
        widest += limiter_heap(|| Limiter::<MAX_GROUP_DOF>::new(&limits, dt));
        sized += limiter_heap(|| SizedLimiter::new(&limits, dt));
    }
    hprintln!(
        "QEMU-M7: jerk limiters' heap: {} B sized to each group (as the controller builds them), {} B with a Limiter<{}> for each of the {} groups",
        sized,
        widest,
        MAX_GROUP_DOF,
        config.groups().len()
    );
}

/// Heap bytes what `build` makes holds.
fn limiter_heap<T>(build: impl FnOnce() -> T) -> usize {
    let before = heap::used();
    let made = build();
    let held = heap::used() - before;
    drop(made);
    held
}

/// Cost of `insns` on a 480 MHz STM32H743 at `cpi`, in µs.
fn h743_us(insns: u32, cpi: f64) -> f64 {
    f64::from(insns) * cpi / 480.0
}

/// The figures as time on a 480 MHz STM32H743 at CPI 1.0, 1.5 and 2.0 (see ../README.md).
fn report_h743(rows: &[(&str, u32)]) {
    hprintln!("STM32H743 @ 480 MHz (us; share of the 4 / 2 / 1 ms servo period):");
    for cpi in [1.0, 1.5, 2.0] {
        for &(name, x) in rows {
            let us = h743_us(x, cpi);
            hprintln!(
                "  CPI {:.1} {:<18} {:>8.1} us  {:>5.1} % / {:>5.1} % / {:>5.1} %",
                cpi,
                name,
                us,
                us / 40.0,
                us / 20.0,
                us / 10.0
            );
        }
    }
}

#[entry]
fn main() -> ! {
    heap::init();
    let Some(mut p) = cortex_m::Peripherals::take() else {
        fail(format_args!("peripherals taken twice"));
    };
    let dwt = measure::dwt_counts(&mut p.DCB, &mut p.DWT);
    let (clock, cal) = Clock::start(p.SYST);
    hprintln!(
        "QEMU-M7: DWT CYCCNT over 200000 instructions: {} ({})",
        dwt,
        if dwt == 0 { "not modelled" } else { "modelled" }
    );
    hprintln!(
        "QEMU-M7: SysTick: {} counts over {} instructions: {} instructions per count (icount shift=0: 1 ns each, SysTick at {} MHz)",
        cal.counts,
        cal.insns,
        clock.insns_per_count,
        1000 / clock.insns_per_count.max(1)
    );
    if clock.insns_per_count == 0 || cal.insns % cal.counts.max(1) != 0 {
        fail(format_args!("SysTick does not count whole instructions"));
    }
    hprintln!(
        "QEMU-M7: sizes: Node {} B (Controller {} B, Uplink {} B), heap {} B",
        core::mem::size_of::<Node>(),
        core::mem::size_of::<seam_controller::Controller>(),
        core::mem::size_of::<seam_controller::Uplink>(),
        heap::HEAP_BYTES
    );
    let mut totals = Totals {
        clock: &clock,
        servo: Samples::new(),
        switch: Samples::new(),
        after_switch: [Samples::new(), Samples::new(), Samples::new()],
        chunk: Samples::new(),
        stop: Samples::new(),
        period: Samples::new(),
        stack: 0,
    };
    stages::report(&clock);
    report_limiter_heap(&robot::robot());
    let mut motors = Motors::new(&robot::robot());
    let mut allocs_after_init = 0;
    let mut init_allocs = 0;
    let mut heap_used = 0;
    let mut ok = true;
    for (i, &method) in Method::ALL.iter().enumerate() {
        let run = run_method(method, i as u32, &mut motors, &mut totals);
        allocs_after_init += run.allocs;
        init_allocs = init_allocs.max(run.init_allocs);
        heap_used = heap_used.max(run.heap_used);
        let checks = [
            (run.fault.is_none(), "no fault"),
            (
                run.running > TICKS_PER_METHOD / 2,
                "running most of the time",
            ),
            (run.held_requested, "held after the requested stop"),
            (run.ran_after_resume, "running again after resume"),
            (run.executed >= 10, "at least 10 chunks executed (seams)"),
            (
                run.link_clean,
                "nothing refused on the link, every request answered",
            ),
            (
                run.estop_first == Some(SafetyState::Fault(FaultReason::EStop))
                    && run.estop_latched,
                "e-stop: Fault(EStop) from its first period on",
            ),
            (
                run.all_damped,
                "e-stop: damping-only commands to every motor",
            ),
            (
                run.reset,
                "e-stop: reset refused while held, taken once released",
            ),
            (run.ran_after_reset, "e-stop: running again after the reset"),
        ];
        for (held, what) in checks {
            if !held {
                hprintln!("QEMU-M7: {}: check failed: {}", method.as_str(), what);
                ok = false;
            }
        }
    }
    hprintln!(
        "QEMU-M7: heap: {} allocations per node built, {} B held by a node, {} B in use at most, largest block {} B; motors answered {} frames",
        init_allocs,
        heap_used,
        heap::peak(),
        heap::largest(),
        motors.replies
    );
    hprintln!(
        "QEMU-M7: stack: the loop's calls (Node::servo, Node::serve_link, the policy, the motors) took {} B at most below the frame holding node, policy and I/O",
        totals.stack
    );
    let dropped = totals.servo.dropped()
        + totals.switch.dropped()
        + totals.after_switch.iter().map(|a| a.dropped()).sum::<u32>()
        + totals.chunk.dropped()
        + totals.stop.dropped()
        + totals.period.dropped();
    let servo = totals.servo.summary();
    let switch = totals.switch.summary();
    let after_switch = totals.after_switch.each_mut().map(|a| a.summary());
    let chunk = totals.chunk.summary();
    let stop = totals.stop.summary();
    let period = totals.period.summary();
    let line = |name: &str, x: &Summary| {
        hprintln!(
            "QEMU-M7: instructions: {:<34} n={} mean={} p99={} max={}",
            name,
            x.n,
            x.mean,
            x.p99,
            x.max
        );
    };
    line("servo tick (Node::servo)", &servo);
    line("servo tick counting a switch (k)", &switch);
    line("servo tick k+1 (the seam: first plans)", &after_switch[0]);
    line("servo tick k+2 (second plans)", &after_switch[1]);
    line("servo tick k+3", &after_switch[2]);
    line("servo tick starting a requested stop", &stop);
    line("link taking a chunk (serve_link)", &chunk);
    line("period (servo + serve_link)", &period);
    report_h743(&[
        ("servo mean", servo.mean),
        ("servo p99", servo.p99),
        ("servo max", servo.max),
        ("seam tick max", after_switch[0].max),
        ("tick after it max", after_switch[1].max),
        ("stop tick max", stop.max),
        ("chunk intake max", chunk.max),
        ("period max", period.max),
    ]);
    if allocs_after_init != 0 {
        hprintln!("QEMU-M7: {} allocations after init", allocs_after_init);
        ok = false;
    }
    if dropped > 0 || servo.n < 10_000 || chunk.n == 0 || switch.n == 0 {
        hprintln!("QEMU-M7: too few samples");
        ok = false;
    }
    hprintln!(
        "QEMU-M7: {} ticks={} servo_mean={} servo_p99={} servo_max={} switch_max={} chunk_mean={} chunk_max={} period_max={} allocs_after_init={}",
        if ok { "PASS" } else { "FAIL" },
        servo.n,
        servo.mean,
        servo.p99,
        servo.max,
        switch.max,
        chunk.mean,
        chunk.max,
        period.max,
        allocs_after_init
    );
    debug::exit(if ok {
        debug::EXIT_SUCCESS
    } else {
        debug::EXIT_FAILURE
    });
    loop {
        cortex_m::asm::wfi();
    }
}

/// Prints `why` and ends the run with failure.
fn fail(why: core::fmt::Arguments) -> ! {
    hprintln!("QEMU-M7: FAIL {}", why);
    debug::exit(debug::EXIT_FAILURE);
    loop {
        cortex_m::asm::wfi();
    }
}

#[panic_handler]
fn panic(info: &PanicInfo) -> ! {
    fail(format_args!("panic: {info}"))
}

#[exception]
unsafe fn HardFault(frame: &ExceptionFrame) -> ! {
    fail(format_args!("hard fault at pc {:#010x}", frame.pc()))
}
