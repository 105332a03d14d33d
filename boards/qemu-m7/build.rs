//! Puts memory.x where cortex-m-rt's link.x finds it.

#[path = "../common/memory_x.rs"]
mod memory_x;

fn main() {
    memory_x::place();
}
