//! CAN bit timings that divide a kernel clock exactly: the prescaler, the time segments and
//! the synchronisation jump width for a bit rate and a sample point.
//!
//! A bit is `prescaler × (1 + seg1 + seg2)` kernel clock cycles; the sample point lies after
//! `1 + seg1` time quanta. [`BitTiming::exact`] takes the smallest prescaler (the most time
//! quanta per bit, the finest sample point and resynchronisation) whose time quanta fit the
//! controller's [`Limits`], and the jump width as wide as seg2, as the CiA 601-3
//! recommendations for CAN FD have it. Nothing is rounded: a bit rate the clock does not
//! divide is refused, not approximated.

/// What one phase of a controller accepts (all ranges inclusive, counts in time quanta).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Limits {
    /// Largest prescaler.
    pub prescaler_max: u16,
    /// Largest seg1 (propagation and phase segment 1).
    pub seg1_max: u16,
    /// Largest seg2.
    pub seg2_max: u16,
    /// Largest jump width.
    pub sjw_max: u16,
}

impl Limits {
    /// The STM32 FDCAN's (Bosch M_CAN) nominal phase: NBRP 1..512, NTSEG1 1..256, NTSEG2
    /// 1..128, NSJW 1..128.
    pub const FDCAN_NOMINAL: Limits = Limits {
        prescaler_max: 512,
        seg1_max: 256,
        seg2_max: 128,
        sjw_max: 128,
    };
    /// Its data phase as embassy-stm32's `DataBitTiming` takes it: DBRP 1..31, DTSEG1
    /// 1..31, DTSEG2 1..15, DSJW 1..15.
    pub const FDCAN_DATA: Limits = Limits {
        prescaler_max: 31,
        seg1_max: 31,
        seg2_max: 15,
        sjw_max: 15,
    };
}

/// One phase's bit timing.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BitTiming {
    /// Kernel clock cycles per time quantum.
    pub prescaler: u16,
    /// Time quanta from the end of the sync segment to the sample point.
    pub seg1: u16,
    /// Time quanta from the sample point to the end of the bit.
    pub seg2: u16,
    /// Synchronisation jump width.
    pub sjw: u16,
}

impl BitTiming {
    /// The timing for `bitrate` from a `clock` Hz kernel clock with the sample point nearest
    /// `sample_permille` (‰ of the bit), or `None` if no prescaler within `limits` divides
    /// the clock into whole time quanta (at least 8 per bit) that the segments can hold.
    #[must_use]
    pub fn exact(clock: u32, bitrate: u32, sample_permille: u32, limits: &Limits) -> Option<Self> {
        if bitrate == 0 || sample_permille == 0 || sample_permille >= 1000 {
            return None;
        }
        (1..=u32::from(limits.prescaler_max)).find_map(|prescaler| {
            let per_bit = prescaler.checked_mul(bitrate)?;
            if !clock.is_multiple_of(per_bit) {
                return None;
            }
            let tq = clock / per_bit;
            if tq < 8 {
                return None;
            }
            // 1 + seg1 = round(tq · sp), seg2 at least 1.
            let before = ((tq * sample_permille + 500) / 1000).clamp(2, tq - 1);
            let seg1 = u16::try_from(before - 1).ok()?;
            let seg2 = u16::try_from(tq - before).ok()?;
            (seg1 <= limits.seg1_max && seg2 <= limits.seg2_max).then_some(BitTiming {
                prescaler: u16::try_from(prescaler).ok()?,
                seg1,
                seg2,
                sjw: seg2.min(limits.sjw_max),
            })
        })
    }

    /// Time quanta per bit.
    #[must_use]
    pub const fn quanta(&self) -> u32 {
        1 + self.seg1 as u32 + self.seg2 as u32
    }

    /// The bit rate it gives from a `clock` Hz kernel clock.
    #[must_use]
    pub const fn bitrate(&self, clock: u32) -> u32 {
        clock / (self.prescaler as u32 * self.quanta())
    }

    /// The sample point, ‰ of the bit.
    #[must_use]
    pub const fn sample_permille(&self) -> u32 {
        1000 * (1 + self.seg1 as u32) / self.quanta()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn openarm_rates_from_80_mhz() {
        let n = BitTiming::exact(80_000_000, 1_000_000, 800, &Limits::FDCAN_NOMINAL).unwrap();
        assert_eq!(
            n,
            BitTiming {
                prescaler: 1,
                seg1: 63,
                seg2: 16,
                sjw: 16
            }
        );
        assert_eq!(
            (n.bitrate(80_000_000), n.sample_permille()),
            (1_000_000, 800)
        );
        let d = BitTiming::exact(80_000_000, 5_000_000, 750, &Limits::FDCAN_DATA).unwrap();
        assert_eq!(
            d,
            BitTiming {
                prescaler: 1,
                seg1: 11,
                seg2: 4,
                sjw: 4
            }
        );
        assert_eq!(
            (d.bitrate(80_000_000), d.sample_permille()),
            (5_000_000, 750)
        );
    }

    #[test]
    fn inexact_rates_are_refused_and_large_quanta_use_a_prescaler() {
        // 80 MHz / 3 Mbit/s is not whole.
        assert_eq!(
            BitTiming::exact(80_000_000, 3_000_000, 750, &Limits::FDCAN_DATA),
            None
        );
        // 125 kbit/s at 87.5 %: 640 quanta (prescaler 1) and 320 (prescaler 2) put seg1
        // beyond 256; 3 does not divide; prescaler 4 gives 160.
        let t = BitTiming::exact(80_000_000, 125_000, 875, &Limits::FDCAN_NOMINAL).unwrap();
        assert_eq!(t.bitrate(80_000_000), 125_000);
        assert_eq!((t.prescaler, t.quanta(), t.seg1), (4, 160, 139));
    }
}
