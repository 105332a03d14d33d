#![cfg_attr(not(any(test, feature = "std")), no_std)]
//! The seam controller core: chunk ring, schedules, alignment, limiter, safety.
