//! The servo loop's figures per reporting window: how many periods, the mean and largest
//! cost of one `Node::poll` (in CPU cycles, from a cycle counter), and how many polls took
//! more than a quarter of the servo period and more than all of it.
//!
//! Recording is a handful of integer operations, cheap enough for the servo loop itself;
//! [`PeriodStats::take`] hands the window over (to a logger at lower priority) and starts
//! the next.

/// One reporting window's summary.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Window {
    /// Polls recorded.
    pub polls: u32,
    /// Mean cycles per poll (0 without polls).
    pub mean: u32,
    /// Most cycles one poll took.
    pub max: u32,
    /// Polls that took more than 25 % of the servo period.
    pub over_quarter: u32,
    /// Polls that took more than the whole servo period (an overrun).
    pub over_period: u32,
    /// The servo period in cycles, for scale.
    pub period: u32,
}

/// Accumulates one window.
#[derive(Clone, Copy, Debug)]
pub struct PeriodStats {
    period: u32,
    polls: u32,
    sum: u64,
    max: u32,
    over_quarter: u32,
    over_period: u32,
}

impl PeriodStats {
    /// An empty window for a servo period of `period` cycles.
    #[must_use]
    pub const fn new(period: u32) -> Self {
        PeriodStats {
            period,
            polls: 0,
            sum: 0,
            max: 0,
            over_quarter: 0,
            over_period: 0,
        }
    }

    /// Records one poll that took `cycles`.
    pub fn record(&mut self, cycles: u32) {
        self.polls = self.polls.saturating_add(1);
        self.sum = self.sum.saturating_add(u64::from(cycles));
        self.max = self.max.max(cycles);
        if cycles > self.period / 4 {
            self.over_quarter = self.over_quarter.saturating_add(1);
        }
        if cycles > self.period {
            self.over_period = self.over_period.saturating_add(1);
        }
    }

    /// The window so far; the next starts empty.
    pub fn take(&mut self) -> Window {
        let w = Window {
            polls: self.polls,
            mean: self
                .sum
                .checked_div(u64::from(self.polls))
                .map_or(0, |m| u32::try_from(m).unwrap_or(u32::MAX)),
            max: self.max,
            over_quarter: self.over_quarter,
            over_period: self.over_period,
            period: self.period,
        };
        *self = PeriodStats::new(self.period);
        w
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_max_and_the_two_thresholds() {
        // 4 ms at 480 MHz.
        let mut s = PeriodStats::new(1_920_000);
        for c in [100_000, 480_000, 480_001, 1_920_000, 1_920_001] {
            s.record(c);
        }
        let w = s.take();
        assert_eq!(
            w,
            Window {
                polls: 5,
                mean: 980_000,
                max: 1_920_001,
                over_quarter: 3,
                over_period: 1,
                period: 1_920_000,
            }
        );
        assert_eq!(
            s.take(),
            Window {
                period: 1_920_000,
                ..Window::default()
            }
        );
    }
}
