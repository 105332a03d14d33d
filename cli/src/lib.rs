//! The std edge of seam: configuration files, the closed-loop simulation, chunk sources,
//! and the reports the `seam` binary prints.

pub mod analyze;
pub mod config_file;
pub mod daemon;
pub mod demo;
pub mod drives_host;
pub mod eval;
pub mod figure;
pub mod linked;
pub mod report;
pub mod serve;
pub mod sim;
pub mod source;
