#![cfg_attr(not(any(test, feature = "std")), no_std)]
//! CANopen CiA 402 (CSP) master-side codecs and bus-load accounting.
