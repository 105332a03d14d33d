//! End-to-end tests of seam.
//!
//! The tests live in `tests/*.rs`; this library holds what they share. The `vcan_*` tests
//! need a Linux kernel with CAN support and the interfaces `vcan0` and `vcan1` (classic,
//! mtu 16) and `vcanfd1` (CAN FD, mtu 72) up, so they are `#[ignore]`d: `bash tests/vcan/run.sh` boots such a kernel under qemu, runs them
//! with `--ignored`, and checks on the host that `candump` saw exactly the frames they sent.

pub mod vcan {
    //! Helpers for tests on real SocketCAN interfaces.
    //!
    //! [`Recording`] wraps a bus and remembers every frame it transmitted, with its time;
    //! [`Recording::write_log`] writes them in `candump -L` format to
    //! `$SEAM_VCAN_LOG_DIR/sent-<name>.log`, which the host compares with candump's log.

    use embedded_can::nb::Can;
    use seam_hal::time::{Clock, SystemClock};
    use seam_hal::{BusError, CanBus, CanFrame, Duration, Instant};
    use std::fmt::Write as _;
    use std::path::PathBuf;

    /// The environment variable naming the directory the sent-frame logs go to.
    pub const LOG_DIR_ENV: &str = "SEAM_VCAN_LOG_DIR";

    /// The directory the sent-frame logs go to: `$SEAM_VCAN_LOG_DIR`, else the system's
    /// temporary directory.
    #[must_use]
    pub fn log_dir() -> PathBuf {
        std::env::var_os(LOG_DIR_ENV).map_or_else(std::env::temp_dir, PathBuf::from)
    }

    /// One line of `candump -L` output: `(0000000001.500042) vcan0 201#0F00`.
    #[must_use]
    pub fn candump_line(t: Instant, iface: &str, frame: &CanFrame) -> String {
        let us = t.as_micros();
        format!(
            "({:010}.{:06}) {iface} {frame}",
            us / 1_000_000,
            us % 1_000_000
        )
    }

    /// A bus that remembers every frame it transmitted successfully, stamped by `clock`.
    #[derive(Debug)]
    pub struct Recording<B> {
        bus: B,
        iface: String,
        clock: SystemClock,
        sent: Vec<(Instant, CanFrame)>,
    }

    impl<B: CanBus> Recording<B> {
        /// Wraps `bus`, which is attached to interface `iface` (used in the log lines).
        #[must_use]
        pub fn new(bus: B, iface: &str, clock: SystemClock) -> Self {
            Recording {
                bus,
                iface: iface.to_owned(),
                clock,
                sent: Vec::new(),
            }
        }

        /// The frames sent so far, with the time each was handed to the bus.
        #[must_use]
        pub fn sent(&self) -> &[(Instant, CanFrame)] {
            &self.sent
        }

        /// The wrapped bus.
        pub fn inner_mut(&mut self) -> &mut B {
            &mut self.bus
        }

        /// The frames sent so far in `candump -L` format, one per line.
        #[must_use]
        pub fn candump_log(&self) -> String {
            let mut out = String::new();
            for (t, f) in &self.sent {
                let _ = writeln!(out, "{}", candump_line(*t, &self.iface, f));
            }
            out
        }

        /// Writes [`candump_log`](Self::candump_log) to `<log_dir()>/sent-<name>.log` and
        /// returns the path.
        ///
        /// # Errors
        ///
        /// The file could not be written.
        pub fn write_log(&self, name: &str) -> std::io::Result<PathBuf> {
            let path = log_dir().join(format!("sent-{name}.log"));
            std::fs::write(&path, self.candump_log())?;
            Ok(path)
        }
    }

    /// Writes each sender's log as `<test>-<who>` ([`Recording::write_log`]) and prints it
    /// under `sent by <who> (<path>):`.
    ///
    /// # Errors
    ///
    /// A file could not be written.
    pub fn write_and_print_logs<B: CanBus>(
        test: &str,
        senders: &[(&str, &Recording<B>)],
    ) -> std::io::Result<()> {
        for (who, sender) in senders {
            let path = sender.write_log(&format!("{test}-{who}"))?;
            println!(
                "sent by {who} ({}):\n{}",
                path.display(),
                sender.candump_log()
            );
        }
        Ok(())
    }

    impl<B: CanBus> Can for Recording<B> {
        type Frame = CanFrame;
        type Error = BusError;

        fn transmit(&mut self, frame: &CanFrame) -> nb::Result<Option<CanFrame>, BusError> {
            let t = self.clock.now();
            let replaced = self.bus.transmit(frame)?;
            self.sent.push((t, *frame));
            Ok(replaced)
        }

        fn receive(&mut self) -> nb::Result<CanFrame, BusError> {
            self.bus.receive()
        }
    }

    /// Why a blocking wait on a bus ended without success.
    #[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
    pub enum WaitError {
        /// Nothing happened before the deadline.
        #[error("timed out")]
        Timeout,
        /// The bus reported an error.
        #[error("bus error: {0}")]
        Bus(BusError),
    }

    /// Transmits `frame`, retrying while the transmit queue is full, for at most `timeout`.
    ///
    /// # Errors
    ///
    /// [`WaitError::Timeout`] if the queue stayed full, [`WaitError::Bus`] on a bus error.
    pub fn transmit_within<B: CanBus>(
        bus: &mut B,
        frame: &CanFrame,
        clock: &SystemClock,
        timeout: Duration,
    ) -> Result<(), WaitError> {
        let deadline = clock.now() + timeout;
        loop {
            match bus.transmit(frame) {
                Ok(_) => return Ok(()),
                Err(nb::Error::Other(e)) => return Err(WaitError::Bus(e)),
                Err(nb::Error::WouldBlock) if clock.now() >= deadline => {
                    return Err(WaitError::Timeout)
                }
                Err(nb::Error::WouldBlock) => std::thread::yield_now(),
            }
        }
    }

    /// Receives the next frame, waiting for at most `timeout`.
    ///
    /// # Errors
    ///
    /// [`WaitError::Timeout`] if no frame came, [`WaitError::Bus`] on a bus error.
    pub fn receive_within<B: CanBus>(
        bus: &mut B,
        clock: &SystemClock,
        timeout: Duration,
    ) -> Result<CanFrame, WaitError> {
        let deadline = clock.now() + timeout;
        loop {
            match bus.receive() {
                Ok(f) => return Ok(f),
                Err(nb::Error::Other(e)) => return Err(WaitError::Bus(e)),
                Err(nb::Error::WouldBlock) if clock.now() >= deadline => {
                    return Err(WaitError::Timeout)
                }
                Err(nb::Error::WouldBlock) => {
                    std::thread::sleep(std::time::Duration::from_micros(50));
                }
            }
        }
    }

    #[cfg(test)]
    mod tests {
        use super::*;

        /// A bus that accepts `accept` frames, then reports a full queue.
        struct Sink {
            accept: usize,
        }

        impl Can for Sink {
            type Frame = CanFrame;
            type Error = BusError;
            fn transmit(&mut self, _: &CanFrame) -> nb::Result<Option<CanFrame>, BusError> {
                if self.accept == 0 {
                    return Err(nb::Error::WouldBlock);
                }
                self.accept -= 1;
                Ok(None)
            }
            fn receive(&mut self) -> nb::Result<CanFrame, BusError> {
                Err(nb::Error::Other(BusError::Overrun))
            }
        }

        #[test]
        fn candump_line_format() {
            let f = CanFrame::new_standard(0x201, &[0x0F, 0x00, 0x01, 0x02, 0x03, 0x04]).unwrap();
            assert_eq!(
                candump_line(Instant::from_micros(1_797_148_432_792_715), "vcan0", &f),
                "(1797148432.792715) vcan0 201#0F0001020304"
            );
            let sync = CanFrame::new_standard(0x080, &[]).unwrap();
            assert_eq!(
                candump_line(Instant::from_micros(42), "vcan1", &sync),
                "(0000000000.000042) vcan1 080#"
            );
        }

        #[test]
        fn recording_keeps_only_accepted_frames() {
            let clock = SystemClock::new();
            let mut bus = Recording::new(Sink { accept: 1 }, "vcan9", clock);
            let a = CanFrame::new_standard(0x000, &[0x01, 0x00]).unwrap();
            let b = CanFrame::new_standard(0x080, &[]).unwrap();
            assert_eq!(bus.transmit(&a), Ok(None));
            assert_eq!(bus.transmit(&b), Err(nb::Error::WouldBlock));
            assert_eq!(bus.sent().len(), 1);
            assert_eq!(bus.sent()[0].1, a);
            let log = bus.candump_log();
            assert!(log.ends_with(" vcan9 000#0100\n"), "{log}");
            assert_eq!(log.lines().count(), 1);
        }

        #[test]
        fn waits_time_out_or_report_the_bus_error() {
            let clock = SystemClock::new();
            let f = CanFrame::new_standard(0x080, &[]).unwrap();
            let mut full = Sink { accept: 0 };
            assert_eq!(
                transmit_within(&mut full, &f, &clock, Duration::from_millis(2)),
                Err(WaitError::Timeout)
            );
            assert_eq!(
                receive_within(&mut full, &clock, Duration::from_millis(2)),
                Err(WaitError::Bus(BusError::Overrun))
            );
        }
    }
}
