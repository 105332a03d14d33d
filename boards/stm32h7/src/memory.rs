//! Where the large parts live (memory.x has the map and the reasons): the stack at the
//! bottom of AXI SRAM, the Node in SRAM1..3, the heap in four pools (the rest of AXI SRAM,
//! of SRAM1..3, SRAM4 and DTCM), `.data`/`.bss` in DTCM.
//!
//! The sizes here and in memory.x must agree; the linker checks that each section fits its
//! region.

use core::mem::{size_of, MaybeUninit};
use core::ptr::addr_of_mut;

use seam_board_common::heap::Counting;
use seam_controller::{Method, Node, NodeError, RobotConfig, UplinkConfig};
use seam_hal::{CryptoRng, Instant, RngCore};
use seam_link_protocol::Key;

/// The node, or why it could not be built: `Node::new`'s result, written in place.
pub type NodeSlot = MaybeUninit<Result<Node, NodeError>>;

const KIB: usize = 1024;
/// AXI SRAM above the stack (memory.x: 512 KiB − STACK).
const AXI_POOL: usize = 512 * KIB - STACK;
/// The stack (memory.x: STACK).
const STACK: usize = 336 * KIB;
/// DTCM beside .data and .bss.
const DTCM_POOL: usize = 64 * KIB;
/// SRAM1..3 beside the Node (a margin of 64 bytes for the section's alignment).
const SRAM123_POOL: usize = (288 * KIB - size_of::<NodeSlot>() - 64) & !7;
/// All of SRAM4.
const SRAM4_POOL: usize = 64 * KIB;

#[link_section = ".axisram.heap"]
static mut AXI_HEAP: MaybeUninit<[u8; AXI_POOL]> = MaybeUninit::uninit();
#[link_section = ".sram123.node"]
static mut NODE: NodeSlot = MaybeUninit::uninit();
#[link_section = ".sram123.heap"]
static mut SRAM123_HEAP: MaybeUninit<[u8; SRAM123_POOL]> = MaybeUninit::uninit();
#[link_section = ".uninit.heap"]
static mut DTCM_HEAP: MaybeUninit<[u8; DTCM_POOL]> = MaybeUninit::uninit();
#[link_section = ".sram4.heap"]
static mut SRAM4_HEAP: MaybeUninit<[u8; SRAM4_POOL]> = MaybeUninit::uninit();

/// Switches SRAM1..3's clocks on (RCC_AHB2ENR; off after reset) before anything touches
/// them. SRAM4 and AXI SRAM are clocked from reset.
pub fn enable_sram123() {
    embassy_stm32::pac::RCC.ahb2enr().modify(|w| {
        w.set_sram1en(true);
        w.set_sram2en(true);
        w.set_sram3en(true);
    });
    cortex_m::asm::dsb();
}

/// Gives `heap` its four pools; returns the bytes it holds. Call once, after
/// [`enable_sram123`] and before anything allocates.
pub fn init_heap(heap: &Counting) -> usize {
    use core::sync::atomic::{AtomicBool, Ordering};
    static DONE: AtomicBool = AtomicBool::new(false);
    if DONE.swap(true, Ordering::AcqRel) {
        return 0;
    }
    // SAFETY: the flag makes this the only use of the four arrays, each handed to the
    // heap for good; they do not overlap (the linker places them).
    unsafe {
        heap.add_region(addr_of_mut!(AXI_HEAP) as usize, AXI_POOL)
            + heap.add_region(addr_of_mut!(SRAM123_HEAP) as usize, SRAM123_POOL)
            + heap.add_region(addr_of_mut!(SRAM4_HEAP) as usize, SRAM4_POOL)
            + heap.add_region(addr_of_mut!(DTCM_HEAP) as usize, DTCM_POOL)
    }
}

/// Builds the node in its place in SRAM1..3 and hands it out for the rest of the run.
///
/// The start-up stack this takes is the reason for the stack's size (memory.x).
///
/// # Errors
/// [`NodeError`] if the node refused the configuration.
///
/// # Panics
/// On a second call (there is one place for one node).
pub fn build_node(
    config: &RobotConfig,
    method: Method,
    key: Key,
    now: Instant,
    entropy: &mut (impl RngCore + CryptoRng),
) -> Result<&'static mut Node, NodeError> {
    use core::sync::atomic::{AtomicBool, Ordering};
    static BUILT: AtomicBool = AtomicBool::new(false);
    assert!(
        !BUILT.swap(true, Ordering::AcqRel),
        "the node is built once"
    );
    // SAFETY: the flag makes this the only access to NODE, ever; SRAM1..3 is clocked
    // (enable_sram123 runs first in main).
    let slot = unsafe { &mut *addr_of_mut!(NODE) };
    write_node(slot, *config, method, key, now, entropy);
    // SAFETY: write_node wrote the slot.
    match unsafe { slot.assume_init_mut() } {
        Ok(node) => Ok(node),
        Err(e) => Err(*e),
    }
}

/// `Node::new` into `slot`, in a frame of its own: the compiler inlines `Node::new` here and
/// builds its 115 KB Controller, its 23 KB Uplink and the 141 KB result on this frame
/// (280 KB; see memory.x for the stack it needs), then moves the result into `slot`.
#[inline(never)]
fn write_node(
    slot: &mut NodeSlot,
    config: RobotConfig,
    method: Method,
    key: Key,
    now: Instant,
    entropy: &mut (impl RngCore + CryptoRng),
) {
    slot.write(Node::new(
        config,
        method,
        key,
        UplinkConfig::default(),
        now,
        entropy,
    ));
}
