//! The upstream link over USART3 (the NUCLEO's ST-LINK virtual COM port, PD8 TX / PD9 RX):
//! each datagram COBS-framed (seam's serial transport, docs/protocol.md section 9).
//!
//! Two tasks in thread mode move datagrams between the UART and two bounded channels: the
//! reader decodes the byte stream into datagrams (stamped with their arrival time) for the
//! servo loop, the writer frames the servo loop's datagrams onto the line, each after a
//! `0x00` that flushes line noise at the receiver. The servo loop only calls `try_send` and
//! `try_receive`: a full channel drops the datagram and counts it ([`LinkCounters`]).

use core::sync::atomic::{AtomicU32, Ordering};

use embassy_stm32::usart::{BufferedUartRx, BufferedUartTx};
use embassy_sync::blocking_mutex::raw::CriticalSectionRawMutex;
use embassy_sync::channel::Channel;
use embedded_io_async::{Read, Write};
use seam_link_protocol::serial::{encode_frame, FrameDecoder, MAX_ENCODED, MAX_FRAME};
use seam_link_protocol::MAX_DATAGRAM;

/// The line's baud rate; the host opens the port at the same (`serial:DEV:921600`).
pub const BAUD: u32 = 921_600;
/// Datagrams queued in each direction.
pub const QUEUE: usize = 8;

/// One datagram and when its last byte arrived (µs on the embassy clock; 0 for outgoing).
pub struct Datagram {
    /// Arrival time, µs.
    pub t_us: u64,
    /// The bytes.
    pub bytes: heapless::Vec<u8, MAX_DATAGRAM>,
}

/// Datagrams from the policy, for the servo loop.
pub static DOWNLINK: Channel<CriticalSectionRawMutex, Datagram, QUEUE> = Channel::new();
/// Datagrams from the servo loop, for the policy.
pub static UPLINK: Channel<CriticalSectionRawMutex, Datagram, QUEUE> = Channel::new();

/// What went wrong on the line, since start.
pub struct LinkCounters {
    /// Frames dropped by the decoder (bad COBS or overlong).
    pub bad_frames: AtomicU32,
    /// Datagrams dropped: the downlink channel was full.
    pub downlink_full: AtomicU32,
    /// UART receive errors (overrun, framing, noise, parity).
    pub uart_errors: AtomicU32,
    /// Datagrams that could not be framed or written.
    pub send_errors: AtomicU32,
}

/// The counters.
pub static COUNTERS: LinkCounters = LinkCounters {
    bad_frames: AtomicU32::new(0),
    downlink_full: AtomicU32::new(0),
    uart_errors: AtomicU32::new(0),
    send_errors: AtomicU32::new(0),
};

fn bump(c: &AtomicU32) {
    c.fetch_add(1, Ordering::Relaxed);
}

/// Reads the line, decodes COBS frames and queues their datagrams.
#[embassy_executor::task]
pub async fn reader(mut rx: BufferedUartRx<'static>) {
    let mut decoder: FrameDecoder<MAX_ENCODED> = FrameDecoder::new();
    let mut buf = [0u8; 256];
    loop {
        let n = match rx.read(&mut buf).await {
            Ok(n) => n,
            Err(_) => {
                bump(&COUNTERS.uart_errors);
                continue;
            }
        };
        decoder.feed_all(buf.get(..n).unwrap_or(&[]), |f| match f {
            Ok(datagram) => {
                let d = Datagram {
                    t_us: embassy_time::Instant::now().as_micros(),
                    bytes: heapless::Vec::from_slice(datagram).unwrap_or_default(),
                };
                if DOWNLINK.try_send(d).is_err() {
                    bump(&COUNTERS.downlink_full);
                }
            }
            Err(_) => bump(&COUNTERS.bad_frames),
        });
    }
}

/// Frames the servo loop's datagrams onto the line.
#[embassy_executor::task]
pub async fn writer(mut tx: BufferedUartTx<'static>) {
    let mut frame = [0u8; MAX_FRAME + 1];
    loop {
        let d = UPLINK.receive().await;
        let Some((delimiter, body)) = frame.split_first_mut() else {
            continue;
        };
        *delimiter = 0;
        let ok = match encode_frame(&d.bytes, body) {
            Ok(n) => tx
                .write_all(frame.get(..n + 1).unwrap_or(&[]))
                .await
                .is_ok(),
            Err(_) => false,
        };
        if !ok {
            bump(&COUNTERS.send_errors);
        }
    }
}
