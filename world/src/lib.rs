//! The virtual-time world around the [`Node`](seam_controller::Node): the closed loop with
//! a simulated network, policy host and CiA 402 drives ([`sim`]), the chunk sources behind
//! the link ([`source`], [`linked`]), the evaluation tasks ([`eval`]), the simulated drives'
//! configuration ([`drives`]), the robot configuration files ([`config_file`]) and the
//! chunk-pairs files of the offline analysis ([`pairs`]), and recording a session to MCAP
//! and replaying it bit for bit ([`record`]).
//!
//! Everything here runs on one virtual clock, so a run is a pure function of its inputs.

pub mod commissioning;
pub mod config_file;
pub mod dbc;
pub mod drive_report;
pub mod drives;
pub mod eval;
pub mod faults;
pub mod linked;
pub mod pairs;
pub mod record;
pub mod sim;
pub mod source;
pub mod table;
