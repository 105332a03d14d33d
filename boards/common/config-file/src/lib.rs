//! The robot-configuration loader of `seam-world` (`world/src/config_file.rs`), compiled
//! here on its own: the file is included as it is, so the boards' host checks read a TOML
//! file exactly as `seam` does, without building seam-world's simulation, recording and
//! policy dependencies. It is compiled as a library, without `cfg(test)`, so the loader's
//! own tests (which find their files relative to `world/`) stay out.

#[path = "../../../../world/src/config_file.rs"]
pub mod config_file;
