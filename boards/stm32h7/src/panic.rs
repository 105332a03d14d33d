//! The panic (and HardFault) handler: every drive to its safe state, then a log line, then a
//! halt.
//!
//! Why register-level writes: a panic can come from anywhere, the servo loop in the middle of
//! a frame included, so the handler trusts nothing that may have been half-updated: not the
//! embassy driver's state (its mutex may be held, its queues half-written), not the
//! executors (no `await` here: nothing would ever poll it), not the heap. It masks every
//! interrupt, then writes the frames [`arm`] stored at start-up ([`SafeFrames`]: damping for
//! MIT motors, the quick-stop controlword for CiA 402 drives) straight into each FDCAN's
//! Tx buffers in message RAM, as the controller's own registers describe them (TXBC,
//! TXESC, TXFQS), and requests their transmission (TXBAR). Pending frames are cancelled first
//! so that the safe frames are not queued behind stale commands. Every wait is bounded, so a
//! dead bus (bus-off, no transceiver) cannot keep the handler from halting. The controllers
//! keep sending what was requested after the CPU halts.
//!
//! Only then the defmt log, which may itself fail (a panic inside a log line); a second
//! panic skips straight to the halt.

use core::mem::MaybeUninit;
use core::panic::PanicInfo;
use core::ptr::addr_of_mut;
use core::sync::atomic::{AtomicBool, AtomicU8, Ordering};

use cortex_m::peripheral::DWT;
use cortex_m_rt::{exception, ExceptionFrame};
use embassy_stm32::pac;
use seam_board_common::safe_state::SafeFrames;
use seam_hal::embedded_can::Frame;
use seam_hal::CanFrame;

use crate::can;

/// The FDCAN message RAM (RM0433: 10 KiB at 0x4000_AC00, shared by FDCAN1 and FDCAN2).
const MESSAGE_RAM: usize = 0x4000_AC00;
/// Longest wait for one frame's Tx buffer, and for the cancellation of pending frames, in
/// CPU cycles (1 ms at 480 MHz: some 20 FD frames at 1/5 Mbit/s).
const WAIT_CYCLES: u32 = 480_000;
/// The same wait in loop iterations, for a cycle counter that does not count.
const WAIT_SPINS: u32 = 200_000;

static mut FRAMES: MaybeUninit<SafeFrames> = MaybeUninit::uninit();
static ARMED: AtomicBool = AtomicBool::new(false);
/// Bit `i`: bus `i`'s FDCAN runs (clocked and configured), so its registers may be written.
static BUSES_UP: AtomicU8 = AtomicU8::new(0);
static PANICKING: AtomicBool = AtomicBool::new(false);

/// Stores the safe-state frames. Call once, before any drive is enabled.
pub fn arm(frames: SafeFrames) {
    if ARMED.load(Ordering::Acquire) {
        return;
    }
    // SAFETY: written once, before ARMED is set; only read after ARMED is seen set.
    unsafe { (*addr_of_mut!(FRAMES)).write(frames) };
    ARMED.store(true, Ordering::Release);
}

/// Marks bus `bus` as started: the handler may write its registers from now on.
pub fn bus_up(bus: u8) {
    BUSES_UP.fetch_or(1 << bus, Ordering::Release);
}

/// A bounded wait until `done`; false if it timed out.
fn wait(mut done: impl FnMut() -> bool) -> bool {
    let start = DWT::cycle_count();
    for _ in 0..WAIT_SPINS {
        if done() {
            return true;
        }
        if DWT::cycle_count().wrapping_sub(start) > WAIT_CYCLES {
            break;
        }
    }
    done()
}

/// Writes `f` into the next free Tx buffer of `r` and requests it; false if none came free.
fn put(r: pac::can::Fdcan, f: &CanFrame) -> bool {
    if !wait(|| !r.txfqs().read().tfqf()) {
        return false;
    }
    let index = usize::from(r.txfqs().read().tfqpi());
    // Tx buffer elements (RM0433, "Tx buffer element"): T0, T1, then the data words; the
    // element's data field is TXESC.TBDS's size.
    let data_bytes = [8usize, 12, 16, 20, 24, 32, 48, 64]
        .get(usize::from(r.txesc().read().tbds()))
        .copied()
        .unwrap_or(64);
    let element_words = 2 + data_bytes / 4;
    let base = MESSAGE_RAM + 4 * (usize::from(r.txbc().read().tbsa()) + index * element_words);
    let extended = f.is_extended();
    let id = if extended {
        f.raw_id() & 0x1FFF_FFFF
    } else {
        (f.raw_id() & 0x7FF) << 18
    };
    let t0 = id | (u32::from(extended) << 30) | (u32::from(f.is_remote_frame()) << 29);
    let t1 = (u32::from(f.dlc_code()) << 16)
        | (u32::from(f.is_fd()) << 21)
        | (u32::from(f.is_fd() && f.bit_rate_switch()) << 20);
    let p = base as *mut u32;
    // SAFETY: `base` is the start of Tx buffer `index` of this controller's Tx section, as
    // its own TXBC/TXESC place it in message RAM; TXFQS says the buffer is free, so the
    // controller does not read it. Volatile word writes, as the message RAM needs.
    unsafe {
        p.write_volatile(t0);
        p.add(1).write_volatile(t1);
        for (i, chunk) in f.data().chunks(4).take(data_bytes / 4).enumerate() {
            let mut w = [0u8; 4];
            w.get_mut(..chunk.len())
                .unwrap_or(&mut [])
                .copy_from_slice(chunk);
            p.add(2 + i).write_volatile(u32::from_le_bytes(w));
        }
    }
    cortex_m::asm::dsb();
    r.txbar().write(|w| w.set_ar(index, true));
    true
}

/// Every safe-state frame onto its bus. Returns (frames requested, frames not placed).
fn send_safe_frames() -> (u32, u32) {
    if !ARMED.load(Ordering::Acquire) {
        return (0, 0);
    }
    // SAFETY: ARMED is set only after FRAMES was written, and FRAMES is never written again.
    let frames = unsafe { (*addr_of_mut!(FRAMES)).assume_init_ref() };
    let up = BUSES_UP.load(Ordering::Acquire);
    let (mut sent, mut lost) = (0u32, 0u32);
    for bus in 0u8..2 {
        let Some(r) = can::regs(bus).filter(|_| up & (1 << bus) != 0) else {
            lost += frames.on_bus(bus).count() as u32;
            continue;
        };
        // Out of bus-off (or a configuration mode left half-way): back to normal operation.
        if r.cccr().read().init() {
            r.cccr().modify(|w| w.set_cce(false));
            r.cccr().modify(|w| w.set_init(false));
            wait(|| !r.cccr().read().init());
        }
        // Cancel whatever is pending: stale commands must not go before the safe frames.
        let pending = r.txbrp().read().0;
        if pending != 0 {
            r.txbcr().write(|w| w.0 = pending);
            wait(|| r.txbrp().read().0 & pending == 0);
        }
        for f in frames.on_bus(bus) {
            if put(r, f) {
                sent += 1;
            } else {
                lost += 1;
            }
        }
        // Give them time to leave before the log line (they leave after the halt too).
        wait(|| r.txbrp().read().0 == 0);
    }
    (sent, lost + u32::from(frames.missing))
}

fn halt() -> ! {
    loop {
        cortex_m::asm::nop();
    }
}

#[panic_handler]
fn panic(info: &PanicInfo) -> ! {
    cortex_m::interrupt::disable();
    let (sent, lost) = send_safe_frames();
    if PANICKING.swap(true, Ordering::AcqRel) {
        halt();
    }
    defmt::error!(
        "PANIC: {}; safe-state frames sent {=u32}, not sent {=u32}; halted",
        defmt::Display2Format(info),
        sent,
        lost
    );
    halt()
}

#[exception]
unsafe fn HardFault(frame: &ExceptionFrame) -> ! {
    cortex_m::interrupt::disable();
    let (sent, lost) = send_safe_frames();
    if !PANICKING.swap(true, Ordering::AcqRel) {
        defmt::error!(
            "HARD FAULT at pc {=u32:#010x}; safe-state frames sent {=u32}, not sent {=u32}; halted",
            frame.pc(),
            sent,
            lost
        );
    }
    halt()
}
