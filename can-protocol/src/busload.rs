//! Worst-case bus load per servo cycle, and the admission check.
//!
//! Each servo cycle puts on a CiA 402 bus one SYNC and, per node, the frames of its PDO
//! mapping (default CSP: RPDO1 6 bytes, TPDO1 6 bytes, TPDO2 4 bytes); on an MIT bus, per
//! motor a command and its reply of 8 bytes each, and no SYNC. Each frame costs its
//! worst-case length with bit stuffing ([`seam_hal::can::worst_case_bits`]: 135 bits for 8
//! data bytes, 115 for 6, 95 for 4, 55 for an empty SYNC).
//!
//! On a CAN FD bus the frames are FD frames with bit-rate switch, timed in two phases
//! ([`seam_hal::can::fd_worst_case_bits`]: 33 bits at the nominal rate and 114 at the data
//! rate for 8 bytes). The load is the fraction of the servo period the bus is busy; for a
//! classic bus that is the bits per second over the bit rate. A configuration whose load
//! exceeds the allowed fraction (default 70 %) is refused.

use core::fmt;
use core::num::NonZeroU32;
use heapless::Vec;
use seam_hal::can::{fd_worst_case_bits, worst_case_bits, WireBits, MAX_DATA};

/// The default largest allowed bus load, 70 %.
pub const DEFAULT_MAX_LOAD: f64 = 0.70;

/// The most frames per node and cycle [`CycleFrames`] holds.
pub const MAX_FRAMES_PER_NODE: usize = 8;

/// A short printable bus name (at most 15 bytes of UTF-8), e.g. `can0` or `arm_left`.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct BusName {
    len: u8,
    bytes: [u8; 15],
}

impl BusName {
    /// The name `name`, or `None` if it is longer than 15 bytes.
    #[must_use]
    pub fn new(name: &str) -> Option<Self> {
        let src = name.as_bytes();
        let mut bytes = [0u8; 15];
        bytes.get_mut(..src.len())?.copy_from_slice(src);
        Some(BusName {
            len: src.len() as u8,
            bytes,
        })
    }

    /// The name.
    #[must_use]
    pub fn as_str(&self) -> &str {
        let bytes = self.bytes.get(..usize::from(self.len)).unwrap_or(&[]);
        core::str::from_utf8(bytes).unwrap_or("")
    }
}

impl fmt::Display for BusName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl fmt::Debug for BusName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Debug::fmt(self.as_str(), f)
    }
}

/// The frames one servo cycle puts on a bus: an optional SYNC and, per node, a list of
/// standard data frames given by their data lengths, classic or CAN FD.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CycleFrames {
    sync_len: Option<u8>,
    per_node: Vec<u8, MAX_FRAMES_PER_NODE>,
    fd: bool,
}

impl CycleFrames {
    /// The default CSP cycle: SYNC without counter; per node RPDO1 (6), TPDO1 (6), TPDO2 (4).
    #[must_use]
    pub fn csp() -> Self {
        // 3 <= MAX_FRAMES_PER_NODE: never falls back to the empty list.
        let per_node = Vec::from_slice(&[6, 6, 4]).unwrap_or_default();
        CycleFrames {
            sync_len: Some(0),
            per_node,
            fd: false,
        }
    }

    /// The MIT cycle: per motor one 8-byte command and its 8-byte reply, no SYNC; as CAN FD
    /// frames with bit-rate switch if `fd`.
    #[must_use]
    pub fn mit(fd: bool) -> Self {
        let per_node = Vec::from_slice(&[8, 8]).unwrap_or_default();
        CycleFrames {
            sync_len: None,
            per_node,
            fd,
        }
    }

    /// `true` if the per-node frames are CAN FD frames.
    #[must_use]
    pub const fn is_fd(&self) -> bool {
        self.fd
    }

    /// A cycle with a SYNC of `sync_len` bytes (`None`: no SYNC on this bus) and per node
    /// frames of `per_node` data lengths, or `None` if a length exceeds 8 or there are more
    /// than [`MAX_FRAMES_PER_NODE`] frames per node.
    #[must_use]
    pub fn new(sync_len: Option<u8>, per_node: &[u8]) -> Option<Self> {
        Self::with(sync_len, per_node, false)
    }

    /// A cycle like [`new`](Self::new) whose per-node frames are CAN FD frames with bit-rate
    /// switch, of up to 64 bytes (each rounded up to an FD length when timed); the SYNC
    /// stays classic. `None` for a length over 64 or too many frames.
    #[must_use]
    pub fn new_fd(sync_len: Option<u8>, per_node: &[u8]) -> Option<Self> {
        Self::with(sync_len, per_node, true)
    }

    /// [`new`](Self::new) or, with `fd`, [`new_fd`](Self::new_fd): the SYNC is classic (at
    /// most 8 bytes), the per-node frames at most 8 bytes classic or 64 FD.
    fn with(sync_len: Option<u8>, per_node: &[u8], fd: bool) -> Option<Self> {
        let max = if fd { MAX_DATA } else { 8 };
        if sync_len.is_some_and(|n| n > 8) || per_node.iter().any(|&n| usize::from(n) > max) {
            return None;
        }
        Some(CycleFrames {
            sync_len,
            per_node: Vec::from_slice(per_node).ok()?,
            fd,
        })
    }

    /// Frames per cycle for `nodes` nodes.
    #[must_use]
    pub fn frames(&self, nodes: u8) -> u32 {
        u32::from(self.sync_len.is_some()) + u32::from(nodes) * self.per_node.len() as u32
    }

    /// Worst-case bits per cycle for `nodes` nodes, both phases together.
    #[must_use]
    pub fn bits(&self, nodes: u8) -> u32 {
        let w = self.wire_bits(nodes);
        w.nominal + w.data
    }

    /// Worst-case bits per cycle for `nodes` nodes, by phase.
    #[must_use]
    pub fn wire_bits(&self, nodes: u8) -> WireBits {
        let sync = self
            .sync_len
            .map_or(0, |n| worst_case_bits(u32::from(n), false));
        let mut node = WireBits::default();
        for &n in &self.per_node {
            let w = if self.fd {
                let len = (usize::from(n)..=MAX_DATA)
                    .find(|&l| seam_hal::can::dlc_of_len(l).is_some())
                    .unwrap_or(MAX_DATA);
                fd_worst_case_bits(len as u32, false, true)
            } else {
                WireBits::nominal(worst_case_bits(u32::from(n), false))
            };
            node.nominal += w.nominal;
            node.data += w.data;
        }
        let k = u32::from(nodes);
        WireBits {
            nominal: sync + k * node.nominal,
            data: k * node.data,
        }
    }
}

impl Default for CycleFrames {
    fn default() -> Self {
        Self::csp()
    }
}

/// One bus of the configuration.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct BusConfig {
    /// The bus name, used in errors.
    pub name: BusName,
    /// The (nominal) bitrate in bit/s.
    pub bitrate: NonZeroU32,
    /// The data-phase bitrate of a CAN FD bus, or `None` for classic CAN.
    pub data_bitrate: Option<NonZeroU32>,
    /// The servo period (CAN command period δ) in µs.
    pub servo_period_us: NonZeroU32,
    /// The number of nodes on the bus.
    pub nodes: u8,
    /// The frames of one servo cycle.
    pub frames: CycleFrames,
}

/// The worst-case load a configuration puts on its bus.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BusLoad {
    /// Frames per servo cycle.
    pub frames_per_cycle: u32,
    /// Worst-case bits per cycle (both phases).
    pub bits_per_cycle: u32,
    /// Of those, the bits sent at the data bit rate (CAN FD with bit-rate switch).
    pub data_bits_per_cycle: u32,
    /// Worst-case bits per second (both phases).
    pub bits_per_second: f64,
    /// The (nominal) bitrate in bit/s.
    pub bitrate: u32,
    /// The data-phase bitrate in bit/s (0 on a classic bus).
    pub data_bitrate: u32,
    /// Worst-case time the bus is busy per cycle, in µs.
    pub busy_us_per_cycle: f64,
    /// The fraction of the time the bus is busy: `busy_us_per_cycle` over the servo period
    /// (on a classic bus, `bits_per_second / bitrate`).
    pub fraction: f64,
}

impl BusConfig {
    /// A bus of `nodes` CSP drives with the default cycle.
    #[must_use]
    pub fn csp(name: BusName, bitrate: NonZeroU32, servo_period_us: NonZeroU32, nodes: u8) -> Self {
        BusConfig {
            name,
            bitrate,
            data_bitrate: None,
            servo_period_us,
            nodes,
            frames: CycleFrames::csp(),
        }
    }

    /// The worst-case load. FD frames on a bus without a data bitrate are timed at the
    /// nominal rate throughout.
    #[must_use]
    pub fn load(&self) -> BusLoad {
        let w = self.frames.wire_bits(self.nodes);
        let bits_per_cycle = w.nominal + w.data;
        let period_us = f64::from(self.servo_period_us.get());
        let bits_per_second = f64::from(bits_per_cycle) * 1e6 / period_us;
        let nominal = f64::from(self.bitrate.get());
        let data = self.data_bitrate.map_or(nominal, |d| f64::from(d.get()));
        let busy_us_per_cycle = (f64::from(w.nominal) / nominal + f64::from(w.data) / data) * 1e6;
        BusLoad {
            frames_per_cycle: self.frames.frames(self.nodes),
            bits_per_cycle,
            data_bits_per_cycle: w.data,
            bits_per_second,
            bitrate: self.bitrate.get(),
            data_bitrate: self.data_bitrate.map_or(0, NonZeroU32::get),
            busy_us_per_cycle,
            fraction: busy_us_per_cycle / period_us,
        }
    }

    /// The load, if it is at most `max_fraction` of the bitrate.
    ///
    /// # Errors
    ///
    /// [`BusLoadError::Overloaded`] naming the bus if the load is higher,
    /// [`BusLoadError::InvalidLimit`] unless 0 < `max_fraction` <= 1.
    pub fn check(&self, max_fraction: f64) -> Result<BusLoad, BusLoadError> {
        if !(max_fraction > 0.0 && max_fraction <= 1.0) {
            return Err(BusLoadError::InvalidLimit);
        }
        let load = self.load();
        if load.fraction <= max_fraction {
            Ok(load)
        } else {
            Err(BusLoadError::Overloaded {
                bus: self.name,
                load,
                max_fraction,
            })
        }
    }

    /// [`check`](Self::check) with [`DEFAULT_MAX_LOAD`].
    ///
    /// # Errors
    ///
    /// As [`check`](Self::check).
    pub fn check_default(&self) -> Result<BusLoad, BusLoadError> {
        self.check(DEFAULT_MAX_LOAD)
    }
}

/// A bus configuration was refused.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum BusLoadError {
    /// The worst-case load exceeds the allowed fraction.
    Overloaded {
        /// The bus.
        bus: BusName,
        /// Its load.
        load: BusLoad,
        /// The allowed fraction.
        max_fraction: f64,
    },
    /// The allowed fraction is not in (0, 1].
    InvalidLimit,
}

impl fmt::Display for BusLoadError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BusLoadError::Overloaded {
                bus,
                load,
                max_fraction,
            } => write!(
                f,
                "bus {bus}: worst-case load {:.1} % ({} bits in {} frames per cycle, {:.0} of {} bit/s) exceeds {:.1} %",
                load.fraction * 100.0,
                load.bits_per_cycle,
                load.frames_per_cycle,
                load.bits_per_second,
                load.bitrate,
                max_fraction * 100.0
            ),
            BusLoadError::InvalidLimit => f.write_str("allowed bus load must be in (0, 1]"),
        }
    }
}

impl core::error::Error for BusLoadError {}

#[cfg(test)]
mod tests {
    use super::*;
    use std::string::ToString;

    fn bus(nodes: u8, period_us: u32) -> BusConfig {
        BusConfig::csp(
            BusName::new("arm").unwrap(),
            NonZeroU32::new(1_000_000).unwrap(),
            NonZeroU32::new(period_us).unwrap(),
            nodes,
        )
    }

    #[test]
    fn frame_costs() {
        let c = CycleFrames::csp();
        // SYNC 55 + 7 × (115 + 115 + 95) = 2330 bits, 22 frames.
        assert_eq!(c.bits(0), 55);
        assert_eq!(c.bits(1), 55 + 325);
        assert_eq!(c.bits(7), 2330);
        assert_eq!(c.frames(7), 22);
    }

    #[test]
    fn seven_nodes_at_500_hz_refused() {
        let err = bus(7, 2_000).check_default().unwrap_err();
        match err {
            BusLoadError::Overloaded { bus, load, .. } => {
                assert_eq!(bus.as_str(), "arm");
                assert_eq!(load.bits_per_cycle, 2330);
                assert!((load.fraction - 1.165).abs() < 1e-12);
            }
            other => panic!("{other:?}"),
        }
        let text = err.to_string();
        assert!(
            text.starts_with("bus arm: worst-case load 116.5 %"),
            "{text}"
        );
    }

    #[test]
    fn seven_nodes_at_250_hz_about_half() {
        let load = bus(7, 4_000).check_default().unwrap();
        assert_eq!(load.bits_per_cycle, 2330);
        assert!((load.bits_per_second - 582_500.0).abs() < 1e-6);
        assert!((load.fraction - 0.5825).abs() < 1e-12);
        // Refused under a tighter limit.
        assert!(bus(7, 4_000).check(0.5).is_err());
        assert_eq!(bus(7, 4_000).check(0.0), Err(BusLoadError::InvalidLimit));
        assert_eq!(
            bus(7, 4_000).check(f64::NAN),
            Err(BusLoadError::InvalidLimit)
        );
    }

    #[test]
    fn mit_cycles_classic_and_fd() {
        // 8 motors at 1 kHz: 16 frames of 135 bits classic, 2,160 µs per 1,000 µs.
        let mut b = bus(8, 1_000);
        b.frames = CycleFrames::mit(false);
        let l = b.load();
        assert_eq!((l.frames_per_cycle, l.bits_per_cycle), (16, 2_160));
        assert!((l.fraction - 2.16).abs() < 1e-12);
        // FD at 1 / 5 Mbit/s: 16 × (33 µs + 114 / 5 µs) = 892.8 µs.
        b.frames = CycleFrames::mit(true);
        b.data_bitrate = NonZeroU32::new(5_000_000);
        let l = b.load();
        assert_eq!(
            (l.bits_per_cycle, l.data_bits_per_cycle),
            (16 * 147, 16 * 114)
        );
        assert!((l.busy_us_per_cycle - 892.8).abs() < 1e-9, "{l:?}");
        assert!((l.fraction - 0.8928).abs() < 1e-12);
        // Without a data bitrate the FD frames take the nominal rate throughout.
        b.data_bitrate = None;
        assert!((b.load().fraction - 2.352).abs() < 1e-12);
        // FD lengths round up: 9 bytes are sent as 12.
        let c = CycleFrames::new_fd(None, &[9]).unwrap();
        assert_eq!(c.wire_bits(1), fd_worst_case_bits(12, false, true));
        assert!(CycleFrames::new_fd(None, &[65]).is_none());
    }

    #[test]
    fn custom_cycles() {
        assert!(CycleFrames::new(Some(9), &[]).is_none());
        assert!(CycleFrames::new(None, &[8; 9]).is_none());
        let c = CycleFrames::new(None, &[8]).unwrap();
        assert_eq!(c.bits(2), 270);
        assert_eq!(c.frames(2), 2);
        assert_eq!(CycleFrames::default(), CycleFrames::csp());
    }

    #[test]
    fn bus_names() {
        assert_eq!(BusName::new("can0").unwrap().to_string(), "can0");
        assert_eq!(BusName::new("").unwrap().as_str(), "");
        assert!(BusName::new("0123456789abcdef").is_none());
        assert_eq!(BusName::new("0123456789abcde").unwrap().as_str().len(), 15);
    }
}
