//! Log output that never blocks the real-time loop: each formatted line is handed to a
//! writer thread through a bounded channel and written to stderr there. If stderr stalls
//! (a pipe nobody reads) and the channel fills, lines are dropped and counted instead of
//! the loop waiting.

use std::io::{self, Write};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, SyncSender, TrySendError};
use std::sync::{Arc, OnceLock};

/// Lines the channel holds.
const CAPACITY: usize = 1_024;

enum Msg {
    Line(Vec<u8>),
    /// Answer once everything queued before has been written.
    Flush(std::sync::mpsc::Sender<()>),
}

struct Shared {
    tx: SyncSender<Msg>,
    dropped: AtomicU64,
}

fn shared() -> &'static Arc<Shared> {
    static SHARED: OnceLock<Arc<Shared>> = OnceLock::new();
    SHARED.get_or_init(|| {
        let (tx, rx) = sync_channel::<Msg>(CAPACITY);
        let _ = std::thread::Builder::new()
            .name("seam-log".into())
            // Small: with --rt all of it is locked in memory.
            .stack_size(256 * 1024)
            .spawn(move || {
                let stderr = io::stderr();
                for msg in rx {
                    match msg {
                        Msg::Line(line) => {
                            let mut out = stderr.lock();
                            let _ = out.write_all(&line);
                            let _ = out.flush();
                        }
                        Msg::Flush(done) => {
                            let _ = done.send(());
                        }
                    }
                }
            });
        Arc::new(Shared {
            tx,
            dropped: AtomicU64::new(0),
        })
    })
}

/// Log lines dropped because stderr did not keep up.
#[must_use]
pub fn dropped() -> u64 {
    shared().dropped.load(Ordering::Relaxed)
}

/// A [`tracing_subscriber::fmt::MakeWriter`] for stderr through the writer thread.
#[derive(Clone, Copy, Debug, Default)]
pub struct NonBlockingStderr;

/// One event's text, sent when dropped.
pub struct Line {
    buf: Vec<u8>,
}

impl Write for Line {
    fn write(&mut self, b: &[u8]) -> io::Result<usize> {
        self.buf.extend_from_slice(b);
        Ok(b.len())
    }
    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

impl Drop for Line {
    fn drop(&mut self) {
        if self.buf.is_empty() {
            return;
        }
        let s = shared();
        match s.tx.try_send(Msg::Line(std::mem::take(&mut self.buf))) {
            Ok(()) => {}
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                s.dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}

impl<'a> tracing_subscriber::fmt::MakeWriter<'a> for NonBlockingStderr {
    type Writer = Line;
    fn make_writer(&'a self) -> Line {
        Line {
            buf: Vec::with_capacity(256),
        }
    }
}

/// Waits until the writer thread has written what was queued (at most about a second, in
/// case stderr is stuck): call before exit.
pub fn drain() {
    let s = shared();
    let (done_tx, done_rx) = std::sync::mpsc::channel();
    let mut msg = Msg::Flush(done_tx);
    for _ in 0..100 {
        match s.tx.try_send(msg) {
            Ok(()) => {
                let _ = done_rx.recv_timeout(std::time::Duration::from_secs(1));
                return;
            }
            Err(TrySendError::Full(m)) => {
                msg = m;
                std::thread::sleep(std::time::Duration::from_millis(10));
            }
            Err(TrySendError::Disconnected(_)) => return,
        }
    }
}
