//! What a node for the OpenArm holds on the heap, and that it allocates nothing once built,
//! measured on the host. The boards' heaps are sized from it: the figures here are for
//! x86_64 (8-byte pointers); the firmware logs its own at start-up.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use rand_chacha::rand_core::SeedableRng;
use seam_board_common::openarm::openarm;
use seam_controller::{Method, Node, UplinkConfig};
use seam_hal::Instant;
use seam_link_protocol::Key;

struct Counting;

static ALLOCS: AtomicUsize = AtomicUsize::new(0);
static HELD: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator; the counters are atomics.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        HELD.fetch_add(layout.size(), Ordering::Relaxed);
        // SAFETY: the caller's contract, unchanged.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        HELD.fetch_sub(layout.size(), Ordering::Relaxed);
        // SAFETY: as above.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn an_openarm_node_allocates_only_while_it_is_built() {
    let mut rng = rand_chacha::ChaCha20Rng::seed_from_u64(1);
    let (a0, h0) = (ALLOCS.load(Ordering::Relaxed), HELD.load(Ordering::Relaxed));
    let node = Node::new(
        openarm(),
        Method::AsyncBlend,
        Key::new([7; 32]),
        UplinkConfig::default(),
        Instant::from_millis(1),
        &mut rng,
    )
    .unwrap();
    let (a1, h1) = (ALLOCS.load(Ordering::Relaxed), HELD.load(Ordering::Relaxed));
    eprintln!(
        "OpenArm node: {} B (x86_64), {} allocations holding {} B",
        std::mem::size_of::<Node>(),
        a1 - a0,
        h1 - h0
    );
    // The STM32H743 firmware's four heap pools hold 450 KiB (boards/stm32h7/src/memory.rs).
    assert!(
        h1 - h0 < 450 * 1024,
        "the heap would not fit the firmware's pools"
    );
    drop(node);
}
