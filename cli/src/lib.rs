//! The std edge of seam: configuration files, the closed-loop simulation, chunk sources,
//! and the reports the `seam` binary prints.

pub mod config_file;
pub mod report;
pub mod sim;
pub mod source;
