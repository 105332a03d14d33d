//! Monotonic time in microseconds.
//!
//! The controller never reads a clock: the caller passes `now` into every `tick`, which keeps
//! runs deterministic in virtual time (simulation) and in real time (the daemon) alike.

use core::fmt;
use core::ops::{Add, AddAssign, Sub};

/// A point on a monotonic clock, in microseconds since an arbitrary epoch.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Instant(u64);

/// A signed span of time in microseconds.
///
/// Signed because the controller compares timestamps from two clocks (an observation time
/// stamped by the policy host, an arrival time on the controller) whose difference can be
/// negative when the chunk claims to come from the future.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Duration(i64);

impl Instant {
    /// The epoch.
    pub const ZERO: Instant = Instant(0);

    /// An instant `us` microseconds after the epoch.
    #[must_use]
    pub const fn from_micros(us: u64) -> Self {
        Instant(us)
    }

    /// An instant `ms` milliseconds after the epoch, saturating.
    #[must_use]
    pub const fn from_millis(ms: u64) -> Self {
        Instant(ms.saturating_mul(1000))
    }

    /// Microseconds since the epoch.
    #[must_use]
    pub const fn as_micros(self) -> u64 {
        self.0
    }

    /// Seconds since the epoch as `f64`.
    #[must_use]
    pub fn as_secs_f64(self) -> f64 {
        self.0 as f64 * 1e-6
    }

    /// `self - earlier` as a signed duration (negative if `earlier` is later), saturating.
    #[must_use]
    pub const fn signed_since(self, earlier: Instant) -> Duration {
        let d = self.0 as i128 - earlier.0 as i128;
        Duration(if d > i64::MAX as i128 {
            i64::MAX
        } else if d < i64::MIN as i128 {
            i64::MIN
        } else {
            d as i64
        })
    }

    /// `self + d`, or `None` if it would leave the representable range.
    #[must_use]
    pub const fn checked_add(self, d: Duration) -> Option<Instant> {
        if d.0 >= 0 {
            match self.0.checked_add(d.0 as u64) {
                Some(v) => Some(Instant(v)),
                None => None,
            }
        } else {
            match self.0.checked_sub(d.0.unsigned_abs()) {
                Some(v) => Some(Instant(v)),
                None => None,
            }
        }
    }

    /// `self + d`, clamped to the representable range.
    #[must_use]
    pub const fn saturating_add(self, d: Duration) -> Instant {
        if d.0 >= 0 {
            Instant(self.0.saturating_add(d.0 as u64))
        } else {
            Instant(self.0.saturating_sub(d.0.unsigned_abs()))
        }
    }
}

impl Duration {
    /// No time.
    pub const ZERO: Duration = Duration(0);

    /// A duration of `us` microseconds.
    #[must_use]
    pub const fn from_micros(us: i64) -> Self {
        Duration(us)
    }

    /// A duration of `ms` milliseconds, saturating.
    #[must_use]
    pub const fn from_millis(ms: i64) -> Self {
        Duration(ms.saturating_mul(1000))
    }

    /// A duration of `s` seconds, saturating.
    #[must_use]
    pub const fn from_secs(s: i64) -> Self {
        Duration(s.saturating_mul(1_000_000))
    }

    /// Microseconds.
    #[must_use]
    pub const fn as_micros(self) -> i64 {
        self.0
    }

    /// Seconds as `f64`.
    #[must_use]
    pub fn as_secs_f64(self) -> f64 {
        self.0 as f64 * 1e-6
    }

    /// `true` if negative.
    #[must_use]
    pub const fn is_negative(self) -> bool {
        self.0 < 0
    }
}

impl Add<Duration> for Instant {
    type Output = Instant;
    /// Saturating: time never wraps.
    fn add(self, rhs: Duration) -> Instant {
        self.saturating_add(rhs)
    }
}

impl AddAssign<Duration> for Instant {
    fn add_assign(&mut self, rhs: Duration) {
        *self = self.saturating_add(rhs);
    }
}

impl Sub<Instant> for Instant {
    type Output = Duration;
    fn sub(self, rhs: Instant) -> Duration {
        self.signed_since(rhs)
    }
}

impl Add for Duration {
    type Output = Duration;
    fn add(self, rhs: Duration) -> Duration {
        Duration(self.0.saturating_add(rhs.0))
    }
}

impl Sub for Duration {
    type Output = Duration;
    fn sub(self, rhs: Duration) -> Duration {
        Duration(self.0.saturating_sub(rhs.0))
    }
}

impl fmt::Display for Instant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}.{:06}", self.0 / 1_000_000, self.0 % 1_000_000)
    }
}

impl fmt::Display for Duration {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}us", self.0)
    }
}

/// A monotonic clock.
pub trait Clock {
    /// The current time. Must never go backwards.
    fn now(&self) -> Instant;
}

/// A clock that only moves when told to: for tests and virtual-time simulation.
#[derive(Debug, Default)]
pub struct MockClock {
    now: core::cell::Cell<u64>,
}

impl MockClock {
    /// A clock standing at `start`.
    #[must_use]
    pub const fn new(start: Instant) -> Self {
        MockClock {
            now: core::cell::Cell::new(start.0),
        }
    }

    /// Moves the clock forward by `d` (a negative `d` is ignored: the clock is monotonic).
    pub fn advance(&self, d: Duration) {
        if d.0 > 0 {
            self.now.set(self.now.get().saturating_add(d.0 as u64));
        }
    }

    /// Sets the clock to `t` if `t` is not earlier than now.
    pub fn set(&self, t: Instant) {
        if t.0 > self.now.get() {
            self.now.set(t.0);
        }
    }
}

impl Clock for MockClock {
    fn now(&self) -> Instant {
        Instant(self.now.get())
    }
}

/// The operating system's monotonic clock, counted from the moment the value was made.
#[cfg(feature = "std")]
#[derive(Debug, Clone, Copy)]
pub struct SystemClock {
    origin: std::time::Instant,
}

#[cfg(feature = "std")]
impl SystemClock {
    /// A clock whose epoch is now.
    #[must_use]
    pub fn new() -> Self {
        SystemClock {
            origin: std::time::Instant::now(),
        }
    }

    /// The `std` instant that corresponds to `t` on this clock.
    #[must_use]
    pub fn to_std(&self, t: Instant) -> std::time::Instant {
        self.origin + std::time::Duration::from_micros(t.0)
    }
}

#[cfg(feature = "std")]
impl Default for SystemClock {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(feature = "std")]
impl Clock for SystemClock {
    fn now(&self) -> Instant {
        let us = self.origin.elapsed().as_micros();
        Instant(u64::try_from(us).unwrap_or(u64::MAX))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn signed_difference() {
        let a = Instant::from_micros(1_000);
        let b = Instant::from_micros(4_000);
        assert_eq!(b - a, Duration::from_micros(3_000));
        assert_eq!(a - b, Duration::from_micros(-3_000));
        assert_eq!(
            Instant::from_micros(u64::MAX) - Instant::ZERO,
            Duration::from_micros(i64::MAX)
        );
    }

    #[test]
    fn saturating_add() {
        assert_eq!(
            Instant::from_micros(5) + Duration::from_micros(-10),
            Instant::ZERO
        );
        assert_eq!(
            Instant::from_micros(u64::MAX - 1) + Duration::from_micros(10),
            Instant::from_micros(u64::MAX)
        );
        assert_eq!(
            Instant::from_micros(5).checked_add(Duration::from_micros(-10)),
            None
        );
        assert_eq!(
            Instant::from_micros(5).checked_add(Duration::from_micros(-5)),
            Some(Instant::ZERO)
        );
    }

    #[test]
    fn mock_clock_is_monotonic() {
        let c = MockClock::new(Instant::from_micros(10));
        c.advance(Duration::from_micros(-5));
        assert_eq!(c.now(), Instant::from_micros(10));
        c.set(Instant::from_micros(3));
        assert_eq!(c.now(), Instant::from_micros(10));
        c.advance(Duration::from_millis(1));
        assert_eq!(c.now(), Instant::from_micros(1_010));
    }

    #[test]
    fn display() {
        extern crate std;
        use std::string::ToString;
        assert_eq!(Instant::from_micros(1_500_042).to_string(), "1.500042");
    }
}
