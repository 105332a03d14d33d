//! Replay protection: a sliding 64-counter window per sender (as in IPsec and WireGuard).

/// Width of the replay window in counters.
pub const WINDOW: u64 = 64;

/// Why a counter was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ReplayError {
    /// The counter lies inside the window and was already accepted.
    #[error("counter already seen")]
    Duplicate,
    /// The counter is older than the window (64 or more below the highest accepted).
    #[error("counter older than the replay window")]
    TooOld,
    /// The table has no room for another sender id.
    #[error("no room for another sender")]
    TooManySenders,
}

/// The window of one sender: the highest counter accepted and a bitmap of the 64 counters
/// at and below it (bit `i` set: `highest − i` was accepted).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ReplayWindow {
    highest: u64,
    bitmap: u64,
}

impl ReplayWindow {
    /// A window that has accepted nothing yet.
    #[must_use]
    pub const fn new() -> Self {
        ReplayWindow {
            highest: 0,
            bitmap: 0,
        }
    }

    /// Checks `counter` without changing the window.
    pub fn check(&self, counter: u64) -> Result<(), ReplayError> {
        if self.bitmap == 0 || counter > self.highest {
            return Ok(());
        }
        let age = self.highest - counter;
        if age >= WINDOW {
            return Err(ReplayError::TooOld);
        }
        if self.bitmap & (1u64 << age) != 0 {
            return Err(ReplayError::Duplicate);
        }
        Ok(())
    }

    /// Checks `counter` and, if it passes, marks it accepted. Call only after the MAC of
    /// the datagram verified.
    pub fn accept(&mut self, counter: u64) -> Result<(), ReplayError> {
        self.check(counter)?;
        if self.bitmap == 0 {
            self.highest = counter;
            self.bitmap = 1;
        } else if counter > self.highest {
            let shift = counter - self.highest;
            self.bitmap = if shift >= WINDOW {
                0
            } else {
                self.bitmap << shift
            };
            self.bitmap |= 1;
            self.highest = counter;
        } else {
            self.bitmap |= 1u64 << (self.highest - counter);
        }
        Ok(())
    }

    /// The highest counter accepted, if any.
    #[must_use]
    pub fn highest(&self) -> Option<u64> {
        (self.bitmap != 0).then_some(self.highest)
    }
}

/// Replay windows for up to `N` sender ids, assigned on first authenticated datagram.
#[derive(Clone, Debug)]
pub struct ReplayTable<const N: usize> {
    entries: heapless::Vec<(u8, ReplayWindow), N>,
}

impl<const N: usize> Default for ReplayTable<N> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const N: usize> ReplayTable<N> {
    /// An empty table.
    #[must_use]
    pub const fn new() -> Self {
        ReplayTable {
            entries: heapless::Vec::new(),
        }
    }

    /// Checks and records `counter` for `sender`.
    pub fn accept(&mut self, sender: u8, counter: u64) -> Result<(), ReplayError> {
        if let Some((_, w)) = self.entries.iter_mut().find(|(s, _)| *s == sender) {
            return w.accept(counter);
        }
        let mut w = ReplayWindow::new();
        w.accept(counter)?;
        self.entries
            .push((sender, w))
            .map_err(|_| ReplayError::TooManySenders)
    }

    /// Checks `counter` for `sender` without recording it.
    pub fn check(&self, sender: u8, counter: u64) -> Result<(), ReplayError> {
        match self.entries.iter().find(|(s, _)| *s == sender) {
            Some((_, w)) => w.check(counter),
            None if self.entries.is_full() => Err(ReplayError::TooManySenders),
            None => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accepts_reordering_within_window() {
        let mut w = ReplayWindow::new();
        for c in [10u64, 12, 11, 9, 73] {
            assert_eq!(w.accept(c), Ok(()), "counter {c}");
        }
        assert_eq!(w.highest(), Some(73));
        // 73 − 63 = 10 is the oldest in the window, seen; 9 fell out.
        assert_eq!(w.accept(10), Err(ReplayError::Duplicate));
        assert_eq!(w.accept(9), Err(ReplayError::TooOld));
        assert_eq!(w.accept(72), Ok(()));
        assert_eq!(w.accept(72), Err(ReplayError::Duplicate));
        assert_eq!(w.accept(73), Err(ReplayError::Duplicate));
    }

    #[test]
    fn large_jump_clears_window() {
        let mut w = ReplayWindow::new();
        assert_eq!(w.accept(0), Ok(()));
        assert_eq!(w.accept(0), Err(ReplayError::Duplicate));
        assert_eq!(w.accept(1000), Ok(()));
        assert_eq!(w.accept(999), Ok(()));
        assert_eq!(w.accept(1), Err(ReplayError::TooOld));
        assert_eq!(w.accept(u64::MAX), Ok(()));
        assert_eq!(w.accept(u64::MAX), Err(ReplayError::Duplicate));
    }

    #[test]
    fn check_does_not_record() {
        let mut t: ReplayTable<2> = ReplayTable::new();
        assert_eq!(t.check(1, 5), Ok(()));
        assert_eq!(t.check(1, 5), Ok(()));
        assert_eq!(t.accept(1, 5), Ok(()));
        assert_eq!(t.check(1, 5), Err(ReplayError::Duplicate));
        assert_eq!(t.accept(2, 5), Ok(()));
        assert_eq!(t.accept(3, 5), Err(ReplayError::TooManySenders));
        assert_eq!(t.check(3, 5), Err(ReplayError::TooManySenders));
    }
}
