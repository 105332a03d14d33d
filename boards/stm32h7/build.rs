//! Puts memory.x where cortex-m-rt's link.x finds it, and the link key into the firmware.
//!
//! The key: `SEAM_LINK_KEY_FILE` names a file with the 32-byte link key as 64 hex digits
//! (the format of the daemon's `--key` file). Without it the firmware gets the development
//! key (32 zero bytes), says so at every start (a defmt warning) and the build prints a
//! cargo warning: it is for a bench, never for a robot anyone can reach.

use std::{env, fs, path::PathBuf};

#[path = "../common/memory_x.rs"]
mod memory_x;

fn main() {
    let out = memory_x::place();
    println!("cargo:rerun-if-env-changed=SEAM_LINK_KEY_FILE");

    let (key, development) = match env::var_os("SEAM_LINK_KEY_FILE") {
        Some(path) => {
            println!("cargo:rerun-if-changed={}", PathBuf::from(&path).display());
            let text = fs::read_to_string(&path)
                .unwrap_or_else(|e| panic!("SEAM_LINK_KEY_FILE {path:?}: {e}"));
            (
                parse_key(text.trim()).unwrap_or_else(|| {
                    panic!("SEAM_LINK_KEY_FILE {path:?}: expected 64 hex digits (32 bytes)")
                }),
                false,
            )
        }
        None => {
            println!(
                "cargo:warning=SEAM_LINK_KEY_FILE is not set: the firmware uses the development link key (32 zero bytes)"
            );
            ([0u8; 32], true)
        }
    };
    let bytes: Vec<String> = key.iter().map(|b| format!("0x{b:02x}")).collect();
    fs::write(
        out.join("link_key.rs"),
        format!(
            "/// The link key compiled in.\npub const LINK_KEY: [u8; 32] = [{}];\n/// The key is the development key.\npub const DEVELOPMENT_KEY: bool = {development};\n",
            bytes.join(", ")
        ),
    )
    .expect("OUT_DIR is writable");
}

fn parse_key(hex: &str) -> Option<[u8; 32]> {
    if hex.len() != 64 {
        return None;
    }
    let mut key = [0u8; 32];
    for (i, b) in key.iter_mut().enumerate() {
        *b = u8::from_str_radix(hex.get(2 * i..2 * i + 2)?, 16).ok()?;
    }
    Some(key)
}
