#![cfg_attr(not(any(test, feature = "std")), no_std)]
#![doc = include_str!("../README.md")]
#![cfg_attr(
    not(test),
    deny(
        clippy::unwrap_used,
        clippy::expect_used,
        clippy::panic,
        clippy::indexing_slicing
    )
)]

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
