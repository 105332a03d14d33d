//! The servo loop, once per servo period on the high-priority interrupt executor:
//! `Node::servo` (CAN frames in, the tick, CAN frames out, the uplink's poll), then
//! `Node::serve_link` (the datagrams that arrived, a chunk's intake among them) once the
//! period's frames are out, so that a chunk's MAC, decoding and alignment never delay them.
//! Both are timed with the DWT cycle counter; a report once a second is logged by a task at
//! thread priority so that the formatting never runs inside the loop.
//!
//! Deadlines are absolute (`start + k·period`). A period that ends after the next deadline
//! skips the deadlines it missed (counted) instead of running a burst of periods to catch
//! up, and every period longer than the period is an overrun, reported upstream
//! (`Node::set_servo_overruns`) as the daemon does.

use cortex_m::peripheral::DWT;
use embassy_stm32::gpio::Input;
use embassy_sync::blocking_mutex::raw::CriticalSectionRawMutex;
use embassy_sync::signal::Signal;
use embassy_time::{Duration, Instant, Timer};
use seam_board_common::period_stats::{PeriodStats, Window};
use seam_controller::{Node, SafetyState};

use crate::clocks::CPU_HZ;
use crate::io::{BoardIo, IoCounters};

/// One second of the loop, for the log.
#[derive(Clone, Copy)]
pub struct Report {
    /// The window's `Node::servo` figures (cycles).
    pub window: Window,
    /// The window's whole-period figures (`Node::servo` + `Node::serve_link`, cycles).
    pub whole: Window,
    /// Deadlines skipped since start.
    pub skipped: u32,
    /// Polls longer than the period since start.
    pub overruns: u32,
    /// The safety state at the window's end.
    pub state: SafetyState,
    /// Chunks executed since start.
    pub executed: u32,
    /// Datagrams the link dropped since start (MAC, replay, decoding, validation).
    pub link_dropped: u64,
    /// The devices' counters.
    pub io: IoCounters,
    /// Allocations after the node was built (0 on a healthy board).
    pub allocs_after_start: usize,
}

/// The latest report, for [`report`].
pub static REPORT: Signal<CriticalSectionRawMutex, Report> = Signal::new();

/// Runs `node` every `period_us` µs against `io`; `reset` is the fault-reset button.
#[embassy_executor::task]
pub async fn run(node: &'static mut Node, mut io: BoardIo, reset: Input<'static>, period_us: u32) {
    let period = Duration::from_micros(u64::from(period_us));
    let period_cycles = CPU_HZ / 1_000_000 * period_us;
    let mut stats = PeriodStats::new(period_cycles);
    let mut whole = PeriodStats::new(period_cycles);
    let (mut overruns, mut skipped) = (0u32, 0u32);
    let mut allocs_seen = 0usize;
    let mut reset_was = reset.is_high();
    let mut next = Instant::now() + period;
    let mut report_at = next + Duration::from_secs(1);
    loop {
        Timer::at(next).await;
        let woke = Instant::now();
        let now = seam_hal::Instant::from_micros(woke.as_micros());

        // The fault-reset button, on its press (refused by the controller under e-stop).
        let pressed = reset.is_high();
        if pressed && !reset_was {
            let cleared = node.reset_faults(now, io.estop_asserted());
            defmt::info!(
                "fault reset: {}",
                if cleared { "cleared" } else { "refused" }
            );
        }
        reset_was = pressed;

        let start = DWT::cycle_count();
        let out = node.servo(now, &mut io);
        let servo = DWT::cycle_count().wrapping_sub(start);
        node.serve_link(now, &mut io);
        let cycles = DWT::cycle_count().wrapping_sub(start);
        stats.record(servo);
        whole.record(cycles);
        if cycles > period_cycles {
            overruns = overruns.saturating_add(1);
            node.set_servo_overruns(overruns);
        }

        let after = crate::HEAP.after_seal();
        if after != allocs_seen {
            defmt::error!("{=usize} allocations after the node was built", after);
            allocs_seen = after;
        }

        next += period;
        let t = Instant::now();
        if t >= next {
            let behind = ((t - next).as_ticks() / period.as_ticks()).saturating_add(1);
            let behind = u32::try_from(behind).unwrap_or(u32::MAX);
            skipped = skipped.saturating_add(behind);
            next += period * behind;
        }

        if woke >= report_at {
            report_at += Duration::from_secs(1);
            REPORT.signal(Report {
                window: stats.take(),
                whole: whole.take(),
                skipped,
                overruns,
                state: out.state,
                executed: node.controller().scheduler().counters().executed,
                link_dropped: node.uplink().link_counters().total_dropped(),
                io: io.counters,
                allocs_after_start: after,
            });
        }
    }
}

/// Cycles as µs.
fn us(cycles: u32) -> u32 {
    cycles / (CPU_HZ / 1_000_000)
}

/// Logs each report.
#[embassy_executor::task]
pub async fn report() {
    loop {
        let r = REPORT.wait().await;
        let w = r.window;
        defmt::info!(
            "servo: {=u32} periods, mean {=u32} us, max {=u32} us ({=u32} cycles), >25 %: {=u32}, >100 %: {=u32} of {=u32} us; with the link: mean {=u32} us, max {=u32} us, >100 %: {=u32}; skipped {=u32}, overruns {=u32}; {}; chunks executed {=u32}, link drops {=u64}",
            w.polls,
            us(w.mean),
            us(w.max),
            w.max,
            w.over_quarter,
            w.over_period,
            us(w.period),
            us(r.whole.mean),
            us(r.whole.max),
            r.whole.over_period,
            r.skipped,
            r.overruns,
            defmt::Debug2Format(&r.state),
            r.executed,
            r.link_dropped
        );
        let l = &crate::link::COUNTERS;
        let load =
            |c: &core::sync::atomic::AtomicU32| c.load(core::sync::atomic::Ordering::Relaxed);
        defmt::info!(
            "io: {}; uart: bad frames {=u32}, downlink full {=u32}, errors {=u32}, send errors {=u32}",
            r.io,
            load(&l.bad_frames),
            load(&l.downlink_full),
            load(&l.uart_errors),
            load(&l.send_errors)
        );
        if r.allocs_after_start != 0 {
            defmt::error!(
                "heap: {=usize} allocations after the node was built",
                r.allocs_after_start
            );
        }
    }
}
