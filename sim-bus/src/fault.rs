//! Seeded fault injection on a virtual bus.
//!
//! Every random decision is drawn from the bus's own ChaCha stream, seeded from the world's
//! seed and the bus index, in event order: the same seed and the same configuration give the
//! same faults, frame for frame.
//!
//! The models:
//! - **drop**: the frame is sent and occupies the bus for its full time, but no receiver gets
//!   it (a receiver overrun or a frame lost behind a gateway). It is not retransmitted.
//! - **corrupt**, by default [`CorruptModel::Retransmit`]: what a real CAN bus does with a
//!   corrupted frame. Receivers see a CRC error and signal an error frame; the bus is
//!   occupied for the frame plus the error frame ([`crate::wire::ERROR_FRAME_BITS`]) and the
//!   sender's controller retransmits it automatically, entering arbitration again. After
//!   [`FaultConfig::max_attempts`] attempts the frame is counted lost. With
//!   [`CorruptModel::DeliverFlipped`] the frame is instead delivered with one data bit
//!   flipped, as if the corruption had slipped past the CRC (only for testing decoders).
//! - **delay**: the frame reaches its sender's transmit queue late (driver or software
//!   latency), by a uniformly drawn extra delay.
//! - **bus-off** of a port or node for a time window and a **babbling** node flooding one
//!   identifier are scheduled on the world ([`crate::SimWorld::bus_off_port`],
//!   [`crate::SimWorld::add_babbler`]).

use seam_hal::Duration;

/// What a corrupted frame turns into.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum CorruptModel {
    /// CRC error, error frame, automatic retransmission (the physical behaviour).
    #[default]
    Retransmit,
    /// Delivered with one data bit flipped (frames without data are retransmitted instead).
    DeliverFlipped,
}

/// Per-bus fault probabilities. All default to zero: a perfect bus.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FaultConfig {
    /// Probability that a transmitted frame reaches no receiver.
    pub drop_probability: f64,
    /// Probability that a transmission attempt is corrupted.
    pub corrupt_probability: f64,
    /// What a corrupted frame turns into.
    pub corrupt_model: CorruptModel,
    /// Transmission attempts before a repeatedly corrupted frame is given up.
    pub max_attempts: u32,
    /// Probability that a frame enters its transmit queue late.
    pub delay_probability: f64,
    /// Upper bound of the extra delay, drawn uniformly from `[0, max_extra_delay]`.
    pub max_extra_delay: Duration,
}

impl FaultConfig {
    /// No faults.
    pub const NONE: FaultConfig = FaultConfig {
        drop_probability: 0.0,
        corrupt_probability: 0.0,
        corrupt_model: CorruptModel::Retransmit,
        max_attempts: 16,
        delay_probability: 0.0,
        max_extra_delay: Duration::ZERO,
    };

    /// `true` if any random fault is enabled.
    #[must_use]
    pub fn is_active(&self) -> bool {
        self.drop_probability > 0.0
            || self.corrupt_probability > 0.0
            || self.delay_probability > 0.0
    }
}

impl Default for FaultConfig {
    fn default() -> Self {
        Self::NONE
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_is_a_perfect_bus() {
        let f = FaultConfig::default();
        assert!(!f.is_active());
        assert_eq!(f.corrupt_model, CorruptModel::Retransmit);
        let g = FaultConfig {
            drop_probability: 0.1,
            ..f
        };
        assert!(g.is_active());
    }
}
