//! The `seam` binary's commands: argument parsing, the tables they print and the figures
//! they draw. The loop lives in `seam-controller` (the `Node`), its virtual-time world in
//! `seam-world` and its Linux daemon in `seam-daemon`.

pub mod analyze;
pub mod demo;
pub mod eval;
pub mod faults;
pub mod figure;
pub mod report;
