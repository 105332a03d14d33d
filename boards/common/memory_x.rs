//! The part of every board's build script that puts its `memory.x` where cortex-m-rt's
//! `link.x` finds it (each board includes this file with `#[path]`).

use std::{env, fs, path::PathBuf};

/// Copies `memory.x` (next to the board's `build.rs`) into `OUT_DIR`, puts `OUT_DIR` on the
/// link search path, and returns it.
pub fn place() -> PathBuf {
    let out = PathBuf::from(env::var_os("OUT_DIR").expect("cargo sets OUT_DIR"));
    fs::copy("memory.x", out.join("memory.x")).expect("memory.x is next to build.rs");
    println!("cargo:rustc-link-search={}", out.display());
    println!("cargo:rerun-if-changed=memory.x");
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-changed=../common/memory_x.rs");
    out
}
