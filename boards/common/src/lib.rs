//! What the seam firmware boards share, so that each board keeps only its own devices:
//!
//! - [`bit_timing`]: exact CAN (FD) bit timings for a kernel clock, nominal and data phase;
//! - [`heap`]: the fixed heap for the jerk limiters' start-up allocations (rsruckig), behind
//!   a counting allocator that also counts every allocation after the node was built;
//! - [`openarm`]: the OpenArm of `configs/openarm.toml`, built in code (a host test checks
//!   it against the file through the repository's own loader);
//! - [`safe_state`]: the frames that put every drive of a [`RobotConfig`] into a safe state,
//!   computed at start-up so that a panic handler only has to write them out;
//! - [`period_stats`]: the servo loop's per-period figures (mean, max, overruns of 25 % and
//!   100 % of the period), summed over a reporting window.
//!
//! It is `no_std` and allocates nothing itself.
//!
//! [`RobotConfig`]: seam_controller::RobotConfig

#![no_std]
#![deny(unsafe_op_in_unsafe_fn)]
#![warn(missing_docs)]

pub mod bit_timing;
pub mod heap;
pub mod openarm;
pub mod period_stats;
pub mod safe_state;
