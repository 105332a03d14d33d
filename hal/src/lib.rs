#![cfg_attr(not(any(test, feature = "std")), no_std)]
#![doc = include_str!("../README.md")]

pub mod can;
pub mod estop;
pub mod link;
pub mod time;

#[cfg(feature = "socketcan")]
pub mod socketcan;
#[cfg(feature = "std")]
pub mod udp;

pub use can::{BusError, CanBus, CanFrame};
pub use embedded_can;
pub use estop::EStop;
pub use link::DatagramLink;
pub use nb;
pub use time::{Clock, Duration, Instant};
