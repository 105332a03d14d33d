//! `--can-log FILE`: every frame the daemon sends and receives, in `candump -L` format.
//!
//! The loop hands frames to a writer thread through a bounded channel (no allocation and no
//! file I/O in the loop); if the writer falls behind by more than the channel holds, frames
//! are dropped from the log and counted, never waited for. Timestamps are wall-clock
//! seconds (as `candump -L` writes them), derived from the loop's monotonic clock and the
//! wall clock read once at start, so the daemon's log lines up with a `candump` of the
//! same interfaces.

use crate::rt::MonoClock;
use seam_hal::{CanFrame, Clock, Instant};
use seam_sim_bus::LogEntry;
use serde::Serialize;
use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::Path;
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::thread::JoinHandle;

/// Frames the channel holds.
pub const CHANNEL_CAPACITY: usize = 1 << 16;

/// What was logged.
#[derive(Clone, Debug, Default, Serialize, PartialEq, Eq)]
pub struct CanLogStats {
    /// The file.
    pub file: String,
    /// Lines written.
    pub lines: u64,
    /// Frames dropped because the writer fell behind.
    pub dropped: u64,
}

/// The log writer.
pub struct CanLog {
    tx: Option<SyncSender<(Instant, u8, CanFrame)>>,
    thread: Option<JoinHandle<io::Result<u64>>>,
    dropped: u64,
    file: String,
}

impl CanLog {
    /// Creates `path`; `names[bus]` is each bus's interface name in the lines.
    ///
    /// # Errors
    /// The file cannot be created.
    pub fn create(path: &Path, names: Vec<String>, clock: &MonoClock) -> io::Result<Self> {
        let file = File::create(path)?;
        let wall_us = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_micros() as i128);
        let wall_offset_us = wall_us - i128::from(clock.now().as_micros());
        let (tx, rx) = sync_channel(CHANNEL_CAPACITY);
        let thread = std::thread::Builder::new()
            .name("seam-can-log".into())
            // Small: with --rt all of it is locked in memory.
            .stack_size(256 * 1024)
            .spawn(move || write_lines(rx, BufWriter::new(file), &names, wall_offset_us))?;
        Ok(CanLog {
            tx: Some(tx),
            thread: Some(thread),
            dropped: 0,
            file: path.display().to_string(),
        })
    }

    /// Logs `frame` on `bus` at `t` (the loop's clock).
    pub fn record(&mut self, t: Instant, bus: u8, frame: &CanFrame) {
        if let Some(tx) = &self.tx {
            match tx.try_send((t, bus, *frame)) {
                Ok(()) => {}
                Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => self.dropped += 1,
            }
        }
    }

    /// Flushes and closes the file.
    ///
    /// # Errors
    /// Writing failed.
    pub fn finish(mut self) -> io::Result<CanLogStats> {
        drop(self.tx.take());
        let lines = match self.thread.take().map(JoinHandle::join) {
            Some(Ok(r)) => r?,
            Some(Err(_)) => return Err(io::Error::other("CAN log writer panicked")),
            None => 0,
        };
        Ok(CanLogStats {
            file: self.file.clone(),
            lines,
            dropped: self.dropped,
        })
    }
}

fn wall(offset_us: i128, t: Instant) -> Instant {
    let us = offset_us + i128::from(t.as_micros());
    Instant::from_micros(u64::try_from(us).unwrap_or(0))
}

fn write_lines(
    rx: Receiver<(Instant, u8, CanFrame)>,
    mut out: BufWriter<File>,
    names: &[String],
    offset_us: i128,
) -> io::Result<u64> {
    let mut lines = 0u64;
    for (t, bus, frame) in rx {
        let iface = names
            .get(usize::from(bus))
            .cloned()
            .unwrap_or_else(|| format!("bus{bus}"));
        let entry = LogEntry {
            time: wall(offset_us, t),
            iface,
            frame,
        };
        writeln!(out, "{entry}")?;
        lines += 1;
    }
    out.flush()?;
    Ok(lines)
}

#[cfg(test)]
mod tests {
    use super::*;
    use seam_sim_bus::candump::parse_log;

    #[test]
    fn lines_are_candump_and_in_order() {
        let dir = std::env::temp_dir().join(format!("seam-canlog-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("log.txt");
        let clock = MonoClock::new();
        let mut log = CanLog::create(&path, vec!["can0".into(), "can1".into()], &clock).unwrap();
        let t0 = clock.now();
        let a: CanFrame = "201#0F00E8030000".parse().unwrap();
        let b: CanFrame = "080#".parse().unwrap();
        log.record(t0, 0, &a);
        log.record(t0 + seam_hal::Duration::from_micros(250), 1, &b);
        let stats = log.finish().unwrap();
        assert_eq!((stats.lines, stats.dropped), (2, 0));
        let text = std::fs::read_to_string(&path).unwrap();
        let entries = parse_log(&text).unwrap();
        assert_eq!(entries.len(), 2);
        assert_eq!((entries[0].iface.as_str(), entries[0].frame), ("can0", a));
        assert_eq!((entries[1].iface.as_str(), entries[1].frame), ("can1", b));
        assert_eq!((entries[1].time - entries[0].time).as_micros(), 250);
        // Wall-clock seconds, within a second of now.
        let wall_now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_secs_f64();
        assert!((entries[0].time.as_secs_f64() - wall_now).abs() < 1.0);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
