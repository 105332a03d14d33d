//! The fixed heap, for the buffers that `Node::new` allocates (the jerk limiters' rsruckig
//! planners) and nothing else, and a counting wrapper around it.
//!
//! The heap may be made of several memory regions ([`Counting::add_region`]): on an
//! STM32H743 the node's heap (about 410 KB for the OpenArm) and its start-up stack do not
//! fit one SRAM together, so the heap takes what the other SRAMs leave. It is a TLSF heap
//! (rlsf, the allocator behind embedded-alloc's `TlsfHeap`, used directly because
//! embedded-alloc takes one region only): constant-time allocation, any number of pools.
//!
//! A board declares the allocator and gives it memory first thing:
//!
//! ```ignore
//! #[global_allocator]
//! static HEAP: Counting = Counting::new();
//! // in main, before anything allocates (once per region):
//! unsafe { HEAP.add_region(start, bytes) };
//! // ... build the node ...
//! HEAP.seal();
//! // from then on, every allocation is counted in `HEAP.after_seal()`.
//! ```
//!
//! The counters are atomics (32-bit `fetch_*`, which thumbv7em has); the heap itself sits
//! behind a critical section.

use core::alloc::{GlobalAlloc, Layout};
use core::cell::RefCell;
use core::ptr::{self, NonNull};
use core::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use critical_section::Mutex;
use rlsf::Tlsf;

type Pools = Tlsf<'static, usize, usize, { usize::BITS as usize }, { usize::BITS as usize }>;

/// A TLSF heap over one or more regions that counts allocations (and reallocations), the
/// bytes in use (as the callers' layouts give them) and their peak, its largest block, and
/// separately what is allocated after [`Counting::seal`].
pub struct Counting {
    pools: Mutex<RefCell<Pools>>,
    size: AtomicUsize,
    used: AtomicUsize,
    allocs: AtomicUsize,
    failed: AtomicUsize,
    peak: AtomicUsize,
    largest: AtomicUsize,
    sealed: AtomicBool,
    after_seal: AtomicUsize,
}

impl Counting {
    /// An empty heap: every allocation fails until [`Counting::add_region`].
    #[must_use]
    pub const fn new() -> Self {
        Counting {
            pools: Mutex::new(RefCell::new(Pools::new())),
            size: AtomicUsize::new(0),
            used: AtomicUsize::new(0),
            allocs: AtomicUsize::new(0),
            failed: AtomicUsize::new(0),
            peak: AtomicUsize::new(0),
            largest: AtomicUsize::new(0),
            sealed: AtomicBool::new(false),
            after_seal: AtomicUsize::new(0),
        }
    }

    /// Gives the heap the `size` bytes at `start`; returns the bytes it could use (a
    /// region too small for a pool gives 0).
    ///
    /// # Safety
    /// The memory must be valid for reads and writes for the rest of the program, used by
    /// nothing else from here on, and not overlap a region given before.
    pub unsafe fn add_region(&self, start: usize, size: usize) -> usize {
        let Some(start) = NonNull::new(start as *mut u8) else {
            return 0;
        };
        let block = NonNull::slice_from_raw_parts(start, size);
        let added = critical_section::with(|cs| {
            // SAFETY: the caller hands the block over for good.
            unsafe {
                self.pools
                    .borrow(cs)
                    .borrow_mut()
                    .insert_free_block_ptr(block)
            }
        })
        .map_or(0, |n| n.get());
        self.size.fetch_add(added, Ordering::Relaxed);
        added
    }

    /// From now on every allocation is one too many: it still succeeds (a refused allocation
    /// would abort through the allocation error handler), and [`Counting::after_seal`]
    /// counts it. Call once the node is built.
    pub fn seal(&self) {
        self.sealed.store(true, Ordering::Release);
    }

    fn note(&self, size: usize, ok: bool) {
        self.allocs.fetch_add(1, Ordering::Relaxed);
        if ok {
            let used = self.used.fetch_add(size, Ordering::Relaxed) + size;
            self.peak.fetch_max(used, Ordering::Relaxed);
        } else {
            self.failed.fetch_add(1, Ordering::Relaxed);
        }
        self.largest.fetch_max(size, Ordering::Relaxed);
        if self.sealed.load(Ordering::Acquire) {
            self.after_seal.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Figures of the heap now.
    pub fn stats(&self) -> HeapStats {
        HeapStats {
            size: self.size.load(Ordering::Relaxed),
            used: self.used.load(Ordering::Relaxed),
            peak: self.peak.load(Ordering::Relaxed),
            largest: self.largest.load(Ordering::Relaxed),
            allocations: self.allocs.load(Ordering::Relaxed),
            failed: self.failed.load(Ordering::Relaxed),
            after_seal: self.after_seal.load(Ordering::Relaxed),
        }
    }

    /// Allocations (and reallocations) since [`Counting::seal`]: 0 on a healthy board.
    pub fn after_seal(&self) -> usize {
        self.after_seal.load(Ordering::Relaxed)
    }

    /// Allocations (and reallocations) since start.
    pub fn allocations(&self) -> usize {
        self.allocs.load(Ordering::Relaxed)
    }

    /// Bytes in use now (the sum of the live allocations' sizes).
    pub fn used(&self) -> usize {
        self.used.load(Ordering::Relaxed)
    }
}

impl Default for Counting {
    fn default() -> Self {
        Self::new()
    }
}

/// What [`Counting::stats`] reports.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct HeapStats {
    /// Bytes the heap's pools hold.
    pub size: usize,
    /// Bytes in use (live allocations' sizes, without the allocator's headers).
    pub used: usize,
    /// Most bytes ever in use.
    pub peak: usize,
    /// The largest single allocation.
    pub largest: usize,
    /// Allocations and reallocations since start.
    pub allocations: usize,
    /// Of those, the ones the heap could not serve.
    pub failed: usize,
    /// Allocations and reallocations after [`Counting::seal`].
    pub after_seal: usize,
}

// SAFETY: every call goes to rlsf's `Tlsf` behind a critical section (one caller at a
// time); blocks are handed out once and taken back with the layout they were made with.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = critical_section::with(|cs| self.pools.borrow(cs).borrow_mut().allocate(layout));
        self.note(layout.size(), p.is_some());
        p.map_or(ptr::null_mut(), NonNull::as_ptr)
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        let Some(p) = NonNull::new(ptr) else {
            return;
        };
        critical_section::with(|cs| {
            // SAFETY: `ptr` came from `alloc`/`realloc` with `layout`'s alignment (the
            // caller's contract).
            unsafe {
                self.pools
                    .borrow(cs)
                    .borrow_mut()
                    .deallocate(p, layout.align())
            }
        });
        self.used.fetch_sub(layout.size(), Ordering::Relaxed);
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let Some(p) = NonNull::new(ptr) else {
            return ptr::null_mut();
        };
        let Ok(new_layout) = Layout::from_size_align(new_size, layout.align()) else {
            return ptr::null_mut();
        };
        let q = critical_section::with(|cs| {
            // SAFETY: as in `dealloc`; on failure the old block stays valid.
            unsafe { self.pools.borrow(cs).borrow_mut().reallocate(p, new_layout) }
        });
        if q.is_some() {
            self.used.fetch_sub(layout.size(), Ordering::Relaxed);
        }
        self.note(new_size, q.is_some());
        q.map_or(ptr::null_mut(), NonNull::as_ptr)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_regions_and_the_counts_before_and_after_the_seal() {
        static mut A: [u64; 512] = [0; 512];
        static mut B: [u64; 512] = [0; 512];
        let heap = Counting::new();
        // SAFETY: each arena is used by this heap alone.
        let (a, b) = unsafe {
            (
                heap.add_region(core::ptr::addr_of_mut!(A) as usize, 4096),
                heap.add_region(core::ptr::addr_of_mut!(B) as usize, 4096),
            )
        };
        assert!(a > 3000 && b > 3000, "{a} {b}");
        assert_eq!(heap.stats().size, a + b);
        // Larger than either half of what one region holds, twice: needs both regions.
        let big = Layout::from_size_align(2500, 8).unwrap();
        // SAFETY: valid layouts; each block is freed with its own.
        let (x, y) = unsafe { (heap.alloc(big), heap.alloc(big)) };
        assert!(!x.is_null() && !y.is_null());
        assert_eq!(
            (heap.allocations(), heap.after_seal(), heap.used()),
            (2, 0, 5000)
        );
        heap.seal();
        let small = Layout::from_size_align(100, 8).unwrap();
        // SAFETY: as above.
        unsafe {
            let z = heap.alloc(small);
            heap.dealloc(z, small);
            heap.dealloc(x, big);
            heap.dealloc(y, big);
        }
        let s = heap.stats();
        assert_eq!((s.allocations, s.after_seal, s.failed), (3, 1, 0));
        assert_eq!((s.used, s.peak, s.largest), (0, 5100, 2500));
        // Too large for any region: refused, and counted.
        let huge = Layout::from_size_align(8192, 8).unwrap();
        // SAFETY: a valid layout; a null result is not freed.
        assert!(unsafe { heap.alloc(huge) }.is_null());
        assert_eq!(heap.stats().failed, 1);
    }
}
