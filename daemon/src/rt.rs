//! Real-time plumbing: the monotonic clock, absolute-deadline sleeping, SCHED_FIFO and
//! locked memory.
//!
//! The loop's clock is `CLOCK_MONOTONIC`, read through `clock_gettime` and slept on with
//! `clock_nanosleep(TIMER_ABSTIME)`: every period's deadline is a point on that clock,
//! `start + n·δ`, so a late wake-up or a long period never shifts the ones after it.

use nix::errno::Errno;
use nix::sys::time::TimeSpec;
use nix::time::{clock_gettime, clock_nanosleep, ClockId, ClockNanosleepFlags};
use seam_hal::{Clock, Duration, Instant};

/// The controller's time at the moment the daemon starts.
///
/// Not zero: the simulated drives boot at zero and are up by then, as in `seam sim`.
pub const START: Instant = Instant::from_millis(1_000);

/// `CLOCK_MONOTONIC` as a hal [`Clock`], counted so that the moment of construction is
/// [`START`].
#[derive(Clone, Copy, Debug)]
pub struct MonoClock {
    /// `CLOCK_MONOTONIC`, ns, at which this clock reads zero.
    origin_ns: i128,
}

fn to_ns(t: TimeSpec) -> i128 {
    i128::from(t.tv_sec()) * 1_000_000_000 + i128::from(t.tv_nsec())
}

fn monotonic_ns() -> i128 {
    // CLOCK_MONOTONIC cannot fail on Linux for a valid clock id; a zero reading would only
    // make the clock stand still, never go back.
    clock_gettime(ClockId::CLOCK_MONOTONIC).map_or(0, to_ns)
}

impl MonoClock {
    /// A clock that reads [`START`] now.
    #[must_use]
    pub fn new() -> Self {
        let start_ns = i128::from(START.as_micros()) * 1_000;
        MonoClock {
            origin_ns: monotonic_ns() - start_ns,
        }
    }

    /// Sleeps until the clock reads `t` (at once if it already has). A signal does not cut
    /// the sleep short.
    ///
    /// # Errors
    /// `clock_nanosleep` failed for a reason other than a signal.
    pub fn sleep_until(&self, t: Instant) -> Result<(), Errno> {
        let ns = self.origin_ns + i128::from(t.as_micros()) * 1_000;
        let sec = i64::try_from(ns.div_euclid(1_000_000_000)).unwrap_or(i64::MAX);
        let nsec = i64::try_from(ns.rem_euclid(1_000_000_000)).unwrap_or(0);
        let ts = TimeSpec::new(sec, nsec);
        loop {
            match clock_nanosleep(
                ClockId::CLOCK_MONOTONIC,
                ClockNanosleepFlags::TIMER_ABSTIME,
                &ts,
            ) {
                Ok(_) => return Ok(()),
                Err(Errno::EINTR) => {}
                Err(e) => return Err(e),
            }
        }
    }
}

impl Default for MonoClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for MonoClock {
    fn now(&self) -> Instant {
        let us = (monotonic_ns() - self.origin_ns).div_euclid(1_000);
        Instant::from_micros(u64::try_from(us).unwrap_or(0))
    }
}

/// One period as [`Pacer::wait`] saw it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Wake {
    /// The deadline slept to.
    pub deadline: Instant,
    /// The clock when the sleep returned.
    pub now: Instant,
}

impl Wake {
    /// How late the wake-up was, µs (0 if on time).
    #[must_use]
    pub fn latency_us(&self) -> u64 {
        (self.now - self.deadline).as_micros().max(0).unsigned_abs()
    }
}

/// Absolute deadlines every `period`; counts overruns.
#[derive(Clone, Debug)]
pub struct Pacer {
    period: Duration,
    next: Instant,
    /// Periods whose work ended after the next deadline.
    pub overruns: u64,
    /// Periods the drives went without a SYNC: each interval between two periods' SYNCs
    /// counts the whole periods it spans (rounded) less one.
    pub skipped: u64,
    /// Times the deadlines re-phased (a late wake or an overrun).
    pub rephased: u64,
    last_sent: Option<Instant>,
    /// Periods started.
    pub periods: u64,
}

impl Pacer {
    /// Deadlines at `first`, `first + period`, ...
    #[must_use]
    pub fn new(first: Instant, period: Duration) -> Self {
        Pacer {
            period,
            next: first,
            overruns: 0,
            skipped: 0,
            rephased: 0,
            last_sent: None,
            periods: 0,
        }
    }

    /// The period.
    #[must_use]
    pub const fn period(&self) -> Duration {
        self.period
    }

    /// The next deadline.
    #[must_use]
    pub const fn next_deadline(&self) -> Instant {
        self.next
    }

    /// Sleeps until the next deadline.
    ///
    /// # Errors
    /// As [`MonoClock::sleep_until`].
    pub fn wait(&mut self, clock: &MonoClock) -> Result<Wake, Errno> {
        clock.sleep_until(self.next)?;
        self.periods += 1;
        Ok(Wake {
            deadline: self.next,
            now: clock.now(),
        })
    }

    /// Ends the period whose last SYNC went out at `sent` and whose work finished at `done`.
    /// The next deadline is one period on, unless that is before `done` or less than
    /// [`MIN_INTERVAL`] of a period after `sent`: then the deadlines re-phase to the first
    /// instant that is neither (a late wake stretches one period a little; an overrun drops
    /// the periods it spoiled and starts the next when it ends). Two periods, two SYNCs on
    /// every bus, are thus never closer than 0.9 of a period and never come in a burst.
    /// Returns `true` on an overrun (the work ended at or past the next deadline).
    pub fn finish(&mut self, sent: Instant, done: Instant) -> bool {
        self.next += self.period;
        let period = self.period.as_micros().max(1);
        let overrun = done >= self.next;
        if overrun {
            self.overruns += 1;
        }
        let spacing = Duration::from_micros(period * MIN_INTERVAL.0 / MIN_INTERVAL.1);
        let earliest = done.max(sent + spacing);
        if earliest > self.next {
            self.next = earliest;
            self.rephased += 1;
        }
        // Whole periods the drives went without a SYNC since the last (a late wake, an
        // overrun, the loop descheduled).
        if let Some(last) = self.last_sent {
            let gap = (sent - last).as_micros();
            self.skipped += ((gap + period / 2) / period - 1).max(0).unsigned_abs();
        }
        self.last_sent = Some(sent);
        overrun
    }
}

/// The shortest interval between two periods' SYNCs, as a fraction of the period
/// (numerator, denominator): 0.9.
pub const MIN_INTERVAL: (i64, i64) = (9, 10);

/// What `--rt` obtained.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RtOutcome {
    /// `Ok(priority)` if the loop thread runs under SCHED_FIFO, else why not.
    pub sched_fifo: Result<i32, String>,
    /// `Ok` if all current and future memory is locked, else why not.
    pub mlockall: Result<(), String>,
}

/// Locks all current and future memory of the process (no page faults in the loop).
///
/// # Errors
/// The kernel refused (`EPERM` without `CAP_IPC_LOCK`, `ENOMEM` over `RLIMIT_MEMLOCK`).
pub fn lock_memory() -> Result<(), Errno> {
    use nix::sys::mman::{mlockall, MlockAllFlags};
    mlockall(MlockAllFlags::MCL_CURRENT | MlockAllFlags::MCL_FUTURE)
}

/// Puts the calling thread under SCHED_FIFO at `priority` (1–99).
///
/// # Errors
/// `EINVAL` for a priority out of range, `EPERM` without `CAP_SYS_NICE` and with
/// `RLIMIT_RTPRIO` below `priority`.
#[allow(unsafe_code)]
pub fn set_fifo(priority: i32) -> Result<(), Errno> {
    use nix::libc;
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: `sched_setscheduler` reads one `sched_param` through the pointer, which points
    // to a live, initialised value for the duration of the call; pid 0 is the calling thread.
    let r = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
    if r == 0 {
        Ok(())
    } else {
        Err(Errno::last())
    }
}

/// Waits up to `timeout` for `fd` to be readable (`ppoll`, nanosecond timeout on the
/// high-resolution timer; socket receive timeouts count in jiffies, too coarse within a
/// servo period). `Ok(false)` when the time is up or a signal came.
///
/// # Errors
/// `ppoll` failed.
pub fn wait_readable(
    fd: &impl std::os::fd::AsRawFd,
    timeout: std::time::Duration,
) -> std::io::Result<bool> {
    wait_any_readable(&[fd.as_raw_fd()], timeout)
}

/// Waits up to `timeout` for any of `fds` (at most 8) to be readable, as
/// [`wait_readable`]. `Ok(false)` when the time is up or a signal came.
///
/// # Errors
/// More than 8 descriptors, or `ppoll` failed.
#[allow(unsafe_code)]
pub fn wait_any_readable(
    fds: &[std::os::fd::RawFd],
    timeout: std::time::Duration,
) -> std::io::Result<bool> {
    use nix::libc;
    const MAX: usize = 8;
    if fds.len() > MAX {
        return Err(std::io::Error::other("too many descriptors"));
    }
    let mut pfds = [libc::pollfd {
        fd: -1,
        events: 0,
        revents: 0,
    }; MAX];
    for (p, fd) in pfds.iter_mut().zip(fds) {
        p.fd = *fd;
        p.events = libc::POLLIN;
    }
    let ts = libc::timespec {
        tv_sec: libc::time_t::try_from(timeout.as_secs()).unwrap_or(libc::time_t::MAX),
        tv_nsec: libc::c_long::from(timeout.subsec_nanos() as i32),
    };
    // SAFETY: `pfds` holds `fds.len()` initialised entries (the count passed) and lives for
    // the call, as does `ts`; a null signal mask keeps the thread's mask. The descriptors
    // are borrowed from sockets the caller holds open.
    let r = unsafe {
        libc::ppoll(
            pfds.as_mut_ptr(),
            fds.len() as libc::nfds_t,
            &ts,
            std::ptr::null(),
        )
    };
    match r {
        0 => Ok(false),
        r if r > 0 => Ok(true),
        _ => {
            let e = std::io::Error::last_os_error();
            if e.kind() == std::io::ErrorKind::Interrupted {
                Ok(false)
            } else {
                Err(e)
            }
        }
    }
}

/// `RLIMIT_RTPRIO` (soft, hard), for the log line when SCHED_FIFO is refused.
#[must_use]
pub fn rtprio_limit() -> Option<(u64, u64)> {
    nix::sys::resource::getrlimit(nix::sys::resource::Resource::RLIMIT_RTPRIO).ok()
}

/// Tries SCHED_FIFO at `priority` and mlockall, and reports what was granted.
#[must_use]
pub fn enter_realtime(priority: i32) -> RtOutcome {
    let mlock = lock_memory().map_err(|e| e.desc().to_string());
    let fifo = set_fifo(priority)
        .map(|()| priority)
        .map_err(|e| e.desc().to_string());
    RtOutcome {
        sched_fifo: fifo,
        mlockall: mlock,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clock_starts_at_start_and_sleeps_to_absolute_deadlines() {
        let c = MonoClock::new();
        let t0 = c.now();
        assert!(
            t0 >= START && t0 < START + Duration::from_millis(50),
            "{t0}"
        );
        let target = t0 + Duration::from_millis(20);
        c.sleep_until(target).unwrap();
        let t1 = c.now();
        assert!(t1 >= target, "woke at {t1} before {target}");
        // A deadline in the past returns at once.
        let before = c.now();
        c.sleep_until(START).unwrap();
        assert!(c.now() - before < Duration::from_millis(20));
    }

    #[test]
    fn pacer_rephases_after_a_late_wake_or_an_overrun() {
        let us = |x: u64| Instant::from_micros(1_000_000 + x);
        let mut p = Pacer::new(us(0), Duration::from_millis(4));
        // On time.
        assert!(!p.finish(us(100), us(500)));
        assert_eq!(p.next_deadline(), us(4_000));
        // Work of the 4 ms period ends at 13 ms: the 8 and 12 ms deadlines are gone; the
        // next period starts when the work ends (8.9 ms after the SYNC), no burst.
        assert!(p.finish(us(4_100), us(13_000)));
        assert_eq!(p.next_deadline(), us(13_000));
        assert_eq!((p.overruns, p.rephased), (1, 1));
        // Then one period on; the 8.95 ms between the two SYNCs count one period skipped.
        assert!(!p.finish(us(13_050), us(13_400)));
        assert_eq!(p.next_deadline(), us(17_000));
        assert_eq!(p.skipped, 1);
        // A wake 0.5 ms late, SYNC out at 17.6 ms: 21 ms would be 3.4 ms on, less than 0.9
        // of a period: the next starts at 21.2 ms, a period stretched, nothing skipped.
        assert!(!p.finish(us(17_600), us(17_700)));
        assert_eq!(p.next_deadline(), us(21_200));
        assert_eq!((p.overruns, p.skipped, p.rephased), (1, 1, 2));
        // 0.3 ms late keeps the grid.
        assert!(!p.finish(us(21_500), us(21_700)));
        assert_eq!(p.next_deadline(), us(25_200));
    }

    #[test]
    fn no_two_periods_closer_than_nine_tenths_whatever_the_lateness() {
        use rand::{Rng, SeedableRng};
        let period = 4_000u64;
        for seed in 0..8u64 {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let start = Instant::from_millis(1_000);
            let mut p = Pacer::new(start, Duration::from_micros(period as i64));
            let mut last: Option<Instant> = None;
            let (mut shortest, mut late_total) = (u64::MAX, 0u64);
            for _ in 0..20_000 {
                // Wake-ups late by up to 3 periods (rarely), work up to 2 periods.
                let late = if rng.gen_bool(0.02) {
                    rng.gen_range(0..3 * period)
                } else {
                    rng.gen_range(0..200)
                };
                let work = if rng.gen_bool(0.01) {
                    rng.gen_range(0..2 * period)
                } else {
                    rng.gen_range(50..900)
                };
                let wake = p.next_deadline() + Duration::from_micros(late as i64);
                if let Some(l) = last {
                    let gap = (wake - l).as_micros().unsigned_abs();
                    shortest = shortest.min(gap);
                }
                last = Some(wake);
                late_total += late;
                p.finish(wake, wake + Duration::from_micros(work as i64));
                assert!(p.next_deadline() > wake, "seed {seed}");
            }
            assert!(shortest * 10 >= period * 9, "seed {seed}: {shortest} µs");
            assert!(
                p.skipped > 0 && p.overruns > 0 && late_total > 0,
                "seed {seed}"
            );
        }
    }

    #[test]
    fn wait_readable_wakes_on_data_and_times_out_finely() {
        let a = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let addr = a.local_addr().unwrap();
        let t = std::time::Instant::now();
        assert!(!wait_readable(&a, std::time::Duration::from_micros(1_500)).unwrap());
        let waited = t.elapsed();
        // Microsecond-scale timeout, not rounded to a scheduler tick.
        assert!(
            waited >= std::time::Duration::from_micros(1_500),
            "{waited:?}"
        );
        assert!(waited < std::time::Duration::from_millis(50), "{waited:?}");
        let b = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let sender = std::thread::spawn(move || {
            std::thread::sleep(std::time::Duration::from_millis(20));
            b.send_to(b"x", addr).unwrap();
        });
        assert!(wait_readable(&a, std::time::Duration::from_secs(5)).unwrap());
        sender.join().unwrap();
        let mut buf = [0u8; 4];
        assert_eq!(a.recv(&mut buf).unwrap(), 1);
    }

    #[test]
    fn wait_any_readable_sees_the_one_that_is_ready() {
        use std::os::fd::AsRawFd;
        let quiet = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let busy = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let fds = [quiet.as_raw_fd(), busy.as_raw_fd()];
        let short = std::time::Duration::from_millis(2);
        assert!(!wait_any_readable(&fds, short).unwrap());
        let tx = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        tx.send_to(b"x", busy.local_addr().unwrap()).unwrap();
        assert!(wait_any_readable(&fds, std::time::Duration::from_secs(5)).unwrap());
        assert!(!wait_any_readable(&fds[..1], short).unwrap());
        assert!(wait_any_readable(&[fds[0]; 9], short).is_err());
    }

    #[test]
    fn wake_latency_is_never_negative() {
        let w = Wake {
            deadline: Instant::from_micros(100),
            now: Instant::from_micros(90),
        };
        assert_eq!(w.latency_us(), 0);
        let w = Wake {
            deadline: Instant::from_micros(100),
            now: Instant::from_micros(157),
        };
        assert_eq!(w.latency_us(), 57);
    }
}
