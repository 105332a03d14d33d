#![cfg_attr(not(any(test, feature = "std")), no_std)]
#![doc = include_str!("../README.md")]

extern crate alloc;

pub mod check;
mod follower;
pub mod limiter;
pub mod limits;
mod offset;
mod reference;
mod sample;
pub mod sized;

pub use limiter::{Limiter, LimiterError, LimiterStats, Mode};
pub use limits::{JointLimits, LimitsError};
pub use offset::{Lookahead, State, Usage};
pub use sized::SizedLimiter;
