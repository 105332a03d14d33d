#![cfg_attr(not(any(test, feature = "std")), no_std)]
//! The authenticated upstream link protocol between seam and a policy server.
