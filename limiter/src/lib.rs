#![cfg_attr(not(any(test, feature = "std")), no_std)]
//! Jerk limiting for seam: pass-through of feasible references, time-optimal rejoin (Ruckig) otherwise.
