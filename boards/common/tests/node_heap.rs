//! What a node for the OpenArm holds on the heap, and that it allocates nothing once built,
//! measured on the host. The boards' heaps are sized from it: the figures here are for
//! x86_64 (8-byte pointers); the firmware logs its own at start-up.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use rand_chacha::rand_core::SeedableRng;
use seam_board_common::openarm::openarm;
use seam_controller::node::NodeIo;
use seam_controller::uplink::To;
use seam_controller::{Method, Node, UplinkConfig};
use seam_hal::{CanFrame, Duration, Instant};
use seam_link_protocol::Key;

/// Nothing on the buses, nothing on the link: the node enables, times its drives out and
/// faults, every path of which must allocate nothing.
struct Quiet;

impl NodeIo for Quiet {
    fn receive_frame(&mut self, _now: Instant) -> Option<(u8, Instant, CanFrame)> {
        None
    }
    fn transmit_frame(&mut self, _now: Instant, _bus: u8, _frame: &CanFrame) {}
    fn receive_datagram(&mut self, _now: Instant, _buf: &mut [u8]) -> Option<(Instant, usize)> {
        None
    }
    fn send_datagram(&mut self, _t: Instant, _to: To, _datagram: &[u8]) {}
    fn estop(&mut self, _now: Instant) -> bool {
        false
    }
}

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
    // `Node::new` builds the node on the stack; an unoptimised build needs more than the
    // test thread's 2 MiB.
    std::thread::Builder::new()
        .stack_size(64 << 20)
        .spawn(build_and_run)
        .unwrap()
        .join()
        .unwrap();
}

fn build_and_run() {
    let mut rng = rand_chacha::ChaCha20Rng::seed_from_u64(1);
    let (a0, h0) = (ALLOCS.load(Ordering::Relaxed), HELD.load(Ordering::Relaxed));
    let start = Instant::from_millis(1);
    let mut node = Node::new(
        openarm(),
        Method::AsyncBlend,
        Key::new([7; 32]),
        UplinkConfig::default(),
        start,
        &mut rng,
    )
    .unwrap();
    let (a1, h1) = (ALLOCS.load(Ordering::Relaxed), HELD.load(Ordering::Relaxed));
    // Two seconds of periods with nothing answering: enabling, the reply timeout, the fault.
    let mut io = Quiet;
    for k in 0..500 {
        let now = start + Duration::from_micros(4_000 * k);
        node.servo(now, &mut io);
        node.serve_link(now, &mut io);
    }
    assert!(
        matches!(node.state(), seam_controller::SafetyState::Fault(_)),
        "{:?}",
        node.state()
    );
    assert_eq!(
        ALLOCS.load(Ordering::Relaxed),
        a1,
        "the node allocated after it was built"
    );
    // Printed last: a captured test's output is itself allocated.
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
