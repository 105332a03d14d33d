#![cfg_attr(not(any(test, feature = "std")), no_std)]
#![doc = include_str!("../README.md")]

#[cfg(any(test, feature = "harness"))]
extern crate alloc;

pub mod align;
pub mod config;
pub mod controller;
pub mod delay;
pub mod drives;
#[cfg(any(test, feature = "harness"))]
pub mod harness;
pub mod mit;
pub mod node;
pub mod ring;
pub mod safety;
pub mod schedule;
pub mod uplink;
pub mod weights;

pub use config::RobotConfig;
pub use controller::{Controller, InitError, TickInput};
pub use node::{HalIo, Node, NodeError, NodeIo, Outcome};
pub use safety::SafetyState;
pub use schedule::{Method, ValidChunk};
pub use uplink::{Uplink, UplinkConfig};
