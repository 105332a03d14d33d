//! The fixed heap, for the jerk limiters' buffers that `Node::new` allocates (rsruckig),
//! behind the boards' counting allocator (`seam_board_common::heap`): the run fails if
//! anything allocates after the node is built.

use core::mem::MaybeUninit;

use seam_board_common::heap::Counting;

/// Bytes of the heap.
pub const HEAP_BYTES: usize = 1024 * 1024;

#[global_allocator]
static HEAP: Counting = Counting::new();

/// Gives the heap its memory. Call once, first thing in `main`.
pub fn init() {
    static mut MEMORY: [MaybeUninit<u8>; HEAP_BYTES] = [MaybeUninit::uninit(); HEAP_BYTES];
    // SAFETY: called once from `main` before anything allocates; MEMORY is the heap's alone.
    unsafe {
        HEAP.add_region(core::ptr::addr_of_mut!(MEMORY) as usize, HEAP_BYTES);
    }
}

/// Allocations (and reallocations) so far.
pub fn allocations() -> usize {
    HEAP.allocations()
}

/// Bytes in use now (the sum of the sizes requested).
pub fn used() -> usize {
    HEAP.used()
}

/// Most bytes in use at once.
pub fn peak() -> usize {
    HEAP.stats().peak
}

/// The largest block handed out.
pub fn largest() -> usize {
    HEAP.stats().largest
}
