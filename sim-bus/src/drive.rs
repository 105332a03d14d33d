//! A simulated CiA 402 servo drive in cyclic synchronous position mode.
//!
//! The drive speaks NMT, SYNC, heartbeat (producer 0x1017 and one consumer 0x1016), EMCY,
//! expedited SDO and three PDOs whose mapping a master may change as CiA 301 prescribes:
//! RPDO1 (0x1400 / 0x1600, on `0x200 + node`), TPDO1 (0x1800 / 0x1A00, `0x180 + node`) and
//! TPDO2 (0x1801 / 0x1A01, `0x280 + node`). Out of the box (and after an NMT reset node or
//! reset communication) they carry what [`DriveConfig::pdo_defaults`] says, seam's default
//! layout unless a test ships another: RPDO1 = controlword + target position, TPDO1 =
//! statusword + position actual, TPDO2 = velocity actual. It runs outside a
//! [`crate::SimWorld`] as well: feed it frames with [`Cia402Drive::handle`], call
//! [`Cia402Drive::poll`] at [`Cia402Drive::next_deadline`], and put what it hands to `tx` on
//! any bus.
//!
//! **An independent oracle.** The drive encodes and decodes its frames by hand, from the
//! COB-IDs and byte layouts of `docs/design.md` §4 (`0x180 + node`, `0x600 + node`, the
//! statusword bits) and the object dictionary rules of CiA 301 (PDO mapping, consumer
//! heartbeat), and does not use `seam-can-protocol`, the master's codecs and its
//! commissioning plan: a mistake in those shows up as a drive that refuses or does not
//! follow, instead of being made twice and cancelling out. [`PdoMap`] therefore holds raw
//! CiA 301 mapping values, not the master's `PdoMapping`. The DBC cross-check
//! (`tools/dbc_check.py`) is a third reading of the same layouts.

use embedded_can::Frame;
use seam_hal::can::CanFrame;
use seam_hal::{Duration, Instant};
use std::vec::Vec;

use crate::plant::{Plant, PlantConfig, PositionLoop};

/// EMCY error code: following error.
pub const EMCY_FOLLOWING_ERROR: u16 = 0x8611;
/// EMCY error code: over-temperature of the device.
pub const EMCY_OVER_TEMPERATURE: u16 = 0x4310;
/// EMCY error code: position encoder lost.
pub const EMCY_ENCODER_LOSS: u16 = 0x7305;
/// EMCY error code: heartbeat consumer timed out (CiA 301 "life guard error or heartbeat
/// error").
pub const EMCY_HEARTBEAT: u16 = 0x8130;
/// CiA 301 device type of a CiA 402 servo drive (0x1000): profile 402, servo drive.
pub const DEVICE_TYPE: u32 = 0x0002_0192;
/// Supported drive modes (0x6502) of the simulated drive: cyclic synchronous position
/// (bit 7) only, the one mode 0x6060 accepts.
pub const SUPPORTED_DRIVE_MODES: u32 = 1 << 7;

/// SDO abort: command specifier not valid or unknown.
pub const ABORT_COMMAND: u32 = 0x0504_0001;
/// SDO abort: object does not exist.
pub const ABORT_NO_OBJECT: u32 = 0x0602_0000;
/// SDO abort: sub-index does not exist.
pub const ABORT_NO_SUBINDEX: u32 = 0x0609_0011;
/// SDO abort: attempt to write a read-only object.
pub const ABORT_READ_ONLY: u32 = 0x0601_0002;
/// SDO abort: data type length does not match.
pub const ABORT_LENGTH: u32 = 0x0607_0010;
/// SDO abort: value range exceeded (also: a PDO COB-ID other than the drive's own).
pub const ABORT_VALUE_RANGE: u32 = 0x0609_0030;
/// SDO abort: the object cannot be mapped to the PDO (unknown to the drive's PDOs, the
/// wrong direction, or a length other than the object's).
pub const ABORT_NOT_MAPPABLE: u32 = 0x0604_0041;
/// SDO abort: the number and length of the mapped objects would exceed the PDO length.
pub const ABORT_PDO_LENGTH: u32 = 0x0604_0042;
/// SDO abort: general parameter incompatibility (a mapping entry written while the mapping's
/// count, sub 0, is not zero).
pub const ABORT_INCOMPATIBLE: u32 = 0x0604_0043;
/// SDO abort: data cannot be stored because of the present device state (a mapping written
/// while its PDO is valid, COB-ID bit 31 clear).
pub const ABORT_DEVICE_STATE: u32 = 0x0800_0022;

/// Mapping value (`index << 16 | subindex << 8 | bits`) of the controlword, 16 bits.
pub const MAP_CONTROLWORD: u32 = 0x6040_0010;
/// Mapping value of the target position, 32 bits.
pub const MAP_TARGET_POSITION: u32 = 0x607A_0020;
/// Mapping value of the velocity offset, 32 bits.
pub const MAP_VELOCITY_OFFSET: u32 = 0x60B1_0020;
/// Mapping value of the torque offset, 16 bits.
pub const MAP_TORQUE_OFFSET: u32 = 0x60B2_0010;
/// Mapping value of the statusword, 16 bits.
pub const MAP_STATUSWORD: u32 = 0x6041_0010;
/// Mapping value of the position actual value, 32 bits.
pub const MAP_POSITION_ACTUAL: u32 = 0x6064_0020;
/// Mapping value of the velocity actual value, 32 bits.
pub const MAP_VELOCITY_ACTUAL: u32 = 0x606C_0020;
/// Mapping value of the modes of operation display, 8 bits.
pub const MAP_MODE_DISPLAY: u32 = 0x6061_0008;

/// Entries a PDO mapping holds (subs 1–8).
pub const MAX_MAPPED: usize = 8;

/// Bit 31 of a PDO COB-ID: the PDO is not valid.
const COB_INVALID: u32 = 1 << 31;
/// Bit 30 of a TPDO COB-ID: no remote request answered (this drive answers none).
const COB_NO_RTR: u32 = 1 << 30;
/// Bit 29 of a PDO COB-ID: 29-bit identifier (not supported).
const COB_EXTENDED: u32 = 1 << 29;

/// Interval of the drive's internal monitoring (following error, quick-stop ramp) while the
/// power stage is on.
const MONITOR_PERIOD: Duration = Duration::from_micros(1_000);

/// CANopen NMT state of the drive.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NmtState {
    /// Not yet powered up (before the configured boot time).
    Initialising,
    /// SDO and NMT work, PDOs do not.
    PreOperational,
    /// PDOs exchanged.
    Operational,
    /// Only NMT and heartbeat.
    Stopped,
}

impl NmtState {
    /// The heartbeat byte for this state.
    #[must_use]
    pub fn heartbeat_byte(self) -> u8 {
        match self {
            NmtState::Initialising => 0,
            NmtState::Stopped => 4,
            NmtState::Operational => 5,
            NmtState::PreOperational => 127,
        }
    }
}

/// CiA 402 power state machine state.
///
/// The drive's own model, deliberately not `seam_can_protocol::PowerState` (the master's
/// reading of statuswords), though they name the same states: an independent oracle (see
/// the module documentation).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PowerState {
    /// Initialising; no communication of the state yet.
    NotReadyToSwitchOn,
    /// Power stage off, waiting for shutdown (0x06).
    SwitchOnDisabled,
    /// Waiting for switch on (0x07).
    ReadyToSwitchOn,
    /// Power stage ready, motor not controlled; waiting for enable operation (0x0F).
    SwitchedOn,
    /// The position loop runs.
    OperationEnabled,
    /// Decelerating on the quick-stop ramp; then switch-on disabled.
    QuickStopActive,
    /// A fault stopped the drive; a fault reset (rising bit 7) leaves it once the cause is gone.
    Fault,
}

impl PowerState {
    /// The state bits of the statusword (bits 0–3, 5, 6; bit 4 "voltage enabled").
    #[must_use]
    pub fn statusword_bits(self) -> u16 {
        match self {
            PowerState::NotReadyToSwitchOn => 0x0000,
            PowerState::SwitchOnDisabled => 0x0040,
            PowerState::ReadyToSwitchOn => 0x0021,
            PowerState::SwitchedOn => 0x0033,
            PowerState::OperationEnabled => 0x0037,
            PowerState::QuickStopActive => 0x0017,
            PowerState::Fault => 0x0008,
        }
    }
}

/// One PDO's mapping parameter as the drive stores it (0x1600, 0x1A00, 0x1A01): the number
/// of mapped objects (sub 0) and eight entries (subs 1–8), each a CiA 301 mapping value
/// `index << 16 | subindex << 8 | length in bits` (e.g. [`MAP_STATUSWORD`]).
///
/// The mapped entries are always 8, 16 or 32 bits long and 8 bytes at most in all: [`PdoMap::new`]
/// checks that, and so does a write of sub 0. Which objects the drive can carry is checked
/// when a master maps them; a shipped mapping with an object the drive does not know sends
/// zeros for it and ignores it on reception.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PdoMap {
    entries: [u32; MAX_MAPPED],
    count: u8,
}

impl PdoMap {
    /// Nothing mapped.
    pub const EMPTY: Self = PdoMap {
        entries: [0; MAX_MAPPED],
        count: 0,
    };

    /// The mapping of `entries` (CiA 301 mapping values), or `None` for more than eight, an
    /// entry not 8, 16 or 32 bits long, or more than 8 bytes.
    #[must_use]
    pub fn new(entries: &[u32]) -> Option<Self> {
        if entries.len() > MAX_MAPPED {
            return None;
        }
        let mut map = Self::EMPTY;
        for (slot, &e) in map.entries.iter_mut().zip(entries) {
            *slot = e;
        }
        map.count = u8::try_from(entries.len()).ok()?;
        map.checked_len(map.count).ok()?;
        Some(map)
    }

    /// A mapping known to be valid, for the defaults.
    // Both indices are below their arrays' lengths by the loop's condition, and the defaults
    // are built in const context, where an out-of-range index would not compile.
    #[allow(clippy::indexing_slicing)]
    const fn fixed<const N: usize>(list: [u32; N]) -> Self {
        let mut entries = [0; MAX_MAPPED];
        let mut i = 0;
        while i < N && i < MAX_MAPPED {
            entries[i] = list[i];
            i += 1;
        }
        PdoMap {
            entries,
            count: i as u8,
        }
    }

    /// The mapped entries (subs 1 up to the count).
    #[must_use]
    pub fn entries(&self) -> &[u32] {
        self.entries.get(..usize::from(self.count)).unwrap_or(&[])
    }

    /// `true` when nothing is mapped.
    #[must_use]
    pub const fn is_empty(&self) -> bool {
        self.count == 0
    }

    /// The data length of the PDO in bytes.
    #[must_use]
    pub fn byte_len(&self) -> usize {
        self.entries().iter().map(|&e| entry_bytes(e)).sum()
    }

    /// The data length the first `count` entries would have, or the abort code of a write of
    /// `count` to sub 0 that CiA 301 refuses: more than eight entries or bytes
    /// ([`ABORT_PDO_LENGTH`]), an entry that is not whole bytes ([`ABORT_NOT_MAPPABLE`]).
    fn checked_len(&self, count: u8) -> Result<usize, u32> {
        let entries = self
            .entries
            .get(..usize::from(count))
            .ok_or(ABORT_PDO_LENGTH)?;
        let mut bytes = 0;
        for &e in entries {
            if !matches!(e & 0xFF, 8 | 16 | 32) {
                return Err(ABORT_NOT_MAPPABLE);
            }
            bytes += entry_bytes(e);
        }
        if bytes > 8 {
            return Err(ABORT_PDO_LENGTH);
        }
        Ok(bytes)
    }
}

/// The object index and subindex of a mapping value.
const fn entry_object(e: u32) -> (u16, u8) {
    ((e >> 16) as u16, (e >> 8) as u8)
}

/// The length in bytes of a mapping value's object.
const fn entry_bytes(e: u32) -> usize {
    (e & 0xFF) as usize / 8
}

/// The length in bits of an object the drive maps into RPDO1 (`receive`) or its TPDOs.
const fn mappable_bits(index: u16, sub: u8, receive: bool) -> Option<u8> {
    if sub != 0 {
        return None;
    }
    match (index, receive) {
        (0x6040 | 0x60B2, true) | (0x6041, false) => Some(16),
        (0x607A | 0x60B1, true) | (0x6064 | 0x606C, false) => Some(32),
        (0x6061, false) => Some(8),
        _ => None,
    }
}

/// The PDO mappings a drive ships with, which NMT reset node and reset communication
/// restore.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PdoDefaults {
    /// RPDO1 (0x1600), received on `0x200 + node`.
    pub rpdo1: PdoMap,
    /// TPDO1 (0x1A00), sent on `0x180 + node`.
    pub tpdo1: PdoMap,
    /// TPDO2 (0x1A01), sent on `0x280 + node`.
    pub tpdo2: PdoMap,
}

impl Default for PdoDefaults {
    /// seam's default layout: RPDO1 = controlword + target position; TPDO1 = statusword +
    /// position actual; TPDO2 = velocity actual.
    fn default() -> Self {
        PdoDefaults {
            rpdo1: PdoMap::fixed([MAP_CONTROLWORD, MAP_TARGET_POSITION]),
            tpdo1: PdoMap::fixed([MAP_STATUSWORD, MAP_POSITION_ACTUAL]),
            tpdo2: PdoMap::fixed([MAP_VELOCITY_ACTUAL]),
        }
    }
}

/// Configuration of one simulated drive.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DriveConfig {
    /// CANopen node id, 1–127.
    pub node_id: u8,
    /// Encoder counts per joint unit.
    pub counts_per_unit: f64,
    /// The mechanics.
    pub plant: PlantConfig,
    /// The position loop.
    pub gains: PositionLoop,
    /// Largest allowed |reference − actual| in operation enabled, in units (0x6065); zero or
    /// less disables the check.
    pub following_error_window: f64,
    /// Heartbeat producer period (0x1017); zero disables the heartbeat.
    pub heartbeat_period: Duration,
    /// When the drive powers up and sends its boot-up message.
    pub boot_time: Instant,
    /// Time from receiving a SYNC to sending TPDO1 and TPDO2.
    pub sync_response_delay: Duration,
    /// Plant integration step.
    pub step: Duration,
    /// Deceleration of the quick-stop ramp (unit/s²).
    pub quick_stop_deceleration: f64,
    /// Position of the axis at power-up (unit).
    pub initial_position: f64,
    /// Device type (0x1000).
    pub device_type: u32,
    /// Supported drive modes (0x6502).
    pub supported_drive_modes: u32,
    /// The PDO mappings at power-up and after an NMT reset.
    pub pdo_defaults: PdoDefaults,
    /// Whether RPDO1, TPDO1 and TPDO2 are valid (COB-ID bit 31 clear) at power-up and after
    /// an NMT reset; if not, a master must enable them before they are exchanged.
    pub pdos_valid_at_boot: bool,
}

impl DriveConfig {
    /// Defaults for node `node_id`: 10,000 counts per unit, the default plant and cascade,
    /// following-error window 0.1 unit, heartbeat 100 ms, boot at time zero, SYNC → TPDO
    /// 50 µs, 100 µs plant step, quick stop at 50 unit/s², device type [`DEVICE_TYPE`],
    /// supported modes [`SUPPORTED_DRIVE_MODES`], seam's default PDO layout, valid at boot.
    #[must_use]
    pub fn new(node_id: u8) -> Self {
        DriveConfig {
            node_id,
            counts_per_unit: 10_000.0,
            plant: PlantConfig::default(),
            gains: PositionLoop::default(),
            following_error_window: 0.1,
            heartbeat_period: Duration::from_millis(100),
            boot_time: Instant::ZERO,
            sync_response_delay: Duration::from_micros(50),
            step: Duration::from_micros(100),
            quick_stop_deceleration: 50.0,
            initial_position: 0.0,
            device_type: DEVICE_TYPE,
            supported_drive_modes: SUPPORTED_DRIVE_MODES,
            pdo_defaults: PdoDefaults::default(),
            pdos_valid_at_boot: true,
        }
    }
}

/// A fault condition that can be injected into a drive.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InjectedFault {
    /// The device is too hot (EMCY 0x4310): fault, resettable once cooled down.
    OverTemperature,
    /// The encoder signal is lost (EMCY 0x7305): position actual freezes; fault, resettable
    /// once the encoder is back.
    EncoderLoss,
    /// The heartbeat producer stops while everything else keeps working (a firmware task
    /// hung): only a heartbeat consumer notices. Only restoring it ends this.
    HeartbeatStop,
    /// The node goes silent: it neither sends nor receives (no heartbeat, no PDO, no SDO),
    /// while its power stage keeps doing what it did (its heartbeat consumer does not time
    /// out meanwhile; it starts again with the first heartbeat after). Only restoring it
    /// ends this.
    Silent,
    /// The drive power-cycles (a supply dip, a watchdog): it boots again with its shipped
    /// defaults (PDO mapping, heartbeat, mode), switch-on disabled, and sends its boot-up
    /// message. Nothing to clear.
    Reboot,
}

/// One interpolation segment of the CSP reference.
#[derive(Clone, Copy, Debug)]
struct Segment {
    from: f64,
    to: f64,
    start: Instant,
    duration: Duration,
}

impl Segment {
    fn hold(x: f64, t: Instant) -> Self {
        Segment {
            from: x,
            to: x,
            start: t,
            duration: Duration::from_micros(1),
        }
    }

    fn at(&self, t: Instant) -> (f64, f64) {
        let d = self.duration.as_secs_f64().max(1e-6);
        let s = ((t - self.start).as_secs_f64() / d).clamp(0.0, 1.0);
        let v = if s < 1.0 {
            (self.to - self.from) / d
        } else {
            0.0
        };
        (self.from + (self.to - self.from) * s, v)
    }
}

/// Where a PDO lives: its communication and mapping parameters, its default COB-ID base and
/// its direction.
#[derive(Clone, Copy, Debug)]
struct PdoSlot {
    communication: u16,
    mapping: u16,
    base: u16,
    receive: bool,
}

/// RPDO1, TPDO1 and TPDO2, in the order of [`Cia402Drive::pdos`].
const SLOTS: [PdoSlot; 3] = [
    PdoSlot {
        communication: 0x1400,
        mapping: 0x1600,
        base: 0x200,
        receive: true,
    },
    PdoSlot {
        communication: 0x1800,
        mapping: 0x1A00,
        base: 0x180,
        receive: false,
    },
    PdoSlot {
        communication: 0x1801,
        mapping: 0x1A01,
        base: 0x280,
        receive: false,
    },
];
const RPDO1: usize = 0;

/// The PDO (its position in [`SLOTS`]) whose communication (`false`) or mapping (`true`)
/// parameter is `index`.
fn pdo_object(index: u16) -> Option<(usize, bool)> {
    SLOTS.iter().enumerate().find_map(|(i, s)| {
        if s.communication == index {
            Some((i, false))
        } else if s.mapping == index {
            Some((i, true))
        } else {
            None
        }
    })
}

/// A PDO's communication parameter and mapping.
#[derive(Clone, Copy, Debug)]
struct PdoState {
    /// 0x14xx/0x18xx sub 1.
    cob_id: u32,
    /// Sub 2: 0–240 synchronous (an RPDO applies at the next SYNC; a TPDO goes out every
    /// n-th SYNC).
    transmission: u8,
    /// SYNCs counted towards the next transmission of a TPDO.
    syncs: u8,
    map: PdoMap,
}

impl PdoState {
    fn valid(&self) -> bool {
        self.cob_id & COB_INVALID == 0
    }

    /// Valid and carrying something.
    fn active(&self) -> bool {
        self.valid() && !self.map.is_empty()
    }
}

/// The PDOs of a drive as it ships.
fn shipped_pdos(cfg: &DriveConfig) -> [PdoState; 3] {
    let d = &cfg.pdo_defaults;
    let mut pdos = [d.rpdo1, d.tpdo1, d.tpdo2].map(|map| PdoState {
        cob_id: 0,
        transmission: 1,
        syncs: 0,
        map,
    });
    for (p, slot) in pdos.iter_mut().zip(SLOTS) {
        p.cob_id = u32::from(slot.base + u16::from(cfg.node_id));
        if !slot.receive {
            p.cob_id |= COB_NO_RTR;
        }
        if !cfg.pdos_valid_at_boot {
            p.cob_id |= COB_INVALID;
        }
    }
    pdos
}

/// What the TPDOs of one SYNC report, sampled at the SYNC.
#[derive(Clone, Copy, Debug)]
struct Sample {
    statusword: u16,
    position: i32,
    velocity: i32,
    mode: i8,
}

impl Sample {
    /// The value of a TPDO-mapped object, zero for one the drive does not know.
    fn value(&self, entry: u32) -> u32 {
        match entry_object(entry) {
            (0x6041, 0) => u32::from(self.statusword),
            (0x6064, 0) => self.position as u32,
            (0x606C, 0) => self.velocity as u32,
            (0x6061, 0) => u32::from(self.mode as u8),
            _ => 0,
        }
    }
}

/// The data of a TPDO: each entry's value, its low bytes little-endian.
fn pack(map: &PdoMap, sample: &Sample) -> ([u8; 8], usize) {
    let mut out = [0u8; 8];
    let mut at = 0;
    for &e in map.entries() {
        let n = entry_bytes(e);
        let bytes = sample.value(e).to_le_bytes();
        if let (Some(dst), Some(src)) = (out.get_mut(at..at + n), bytes.get(..n)) {
            dst.copy_from_slice(src);
        }
        at += n;
    }
    (out, at.min(8))
}

/// A simulated CiA 402 drive (CSP) with its plant.
#[derive(Clone, Debug)]
pub struct Cia402Drive {
    cfg: DriveConfig,
    nmt: NmtState,
    power: PowerState,
    controlword: u16,
    mode: i8,
    plant: Plant,
    plant_time: Instant,
    /// Reference in operation enabled (CSP interpolation or quick-stop ramp).
    segment: Segment,
    /// Quick-stop ramp: reference position and velocity.
    ramp: Option<(f64, f64)>,
    latched_target: Option<i32>,
    latched_controlword: Option<u16>,
    last_sync: Option<Instant>,
    sync_period: Duration,
    interpolation: Option<(u8, i8)>,
    heartbeat_period: Duration,
    next_heartbeat: Option<Instant>,
    next_monitor: Option<Instant>,
    /// TPDO1 and TPDO2 due at the instant, with the values sampled at the SYNC.
    tpdo_due: Option<(Instant, Sample, [bool; 2])>,
    /// RPDO1, TPDO1, TPDO2.
    pdos: [PdoState; 3],
    /// Velocity offset (0x60B1, counts/s) and torque offset (0x60B2), stored.
    velocity_offset: i32,
    torque_offset: i16,
    latched_velocity_offset: Option<i32>,
    latched_torque_offset: Option<i16>,
    rpdo_length_errors: u64,
    /// Consumer heartbeat time (0x1016:01): producer node << 16 | ms.
    consumer: u32,
    /// When the consumed heartbeat is overdue; armed by each heartbeat received.
    consumer_deadline: Option<Instant>,
    /// The consumed heartbeat timed out and has not come back.
    heartbeat_lost: bool,
    fault_code: Option<u16>,
    over_temperature: bool,
    encoder_lost: Option<f64>,
    silent: bool,
    heartbeat_stopped: bool,
    outbox: Vec<CanFrame>,
}

fn frame(id: u16, data: &[u8]) -> Option<CanFrame> {
    CanFrame::new_standard(id, data)
}

impl Cia402Drive {
    /// A drive that powers up at `cfg.boot_time`.
    #[must_use]
    pub fn new(cfg: DriveConfig) -> Self {
        Cia402Drive {
            cfg,
            nmt: NmtState::Initialising,
            power: PowerState::NotReadyToSwitchOn,
            controlword: 0,
            mode: 0,
            plant: Plant::at(cfg.initial_position),
            plant_time: cfg.boot_time,
            segment: Segment::hold(cfg.initial_position, cfg.boot_time),
            ramp: None,
            latched_target: None,
            latched_controlword: None,
            last_sync: None,
            sync_period: Duration::from_millis(4),
            interpolation: None,
            heartbeat_period: cfg.heartbeat_period,
            next_heartbeat: None,
            next_monitor: None,
            tpdo_due: None,
            pdos: shipped_pdos(&cfg),
            velocity_offset: 0,
            torque_offset: 0,
            latched_velocity_offset: None,
            latched_torque_offset: None,
            rpdo_length_errors: 0,
            consumer: 0,
            consumer_deadline: None,
            heartbeat_lost: false,
            fault_code: None,
            over_temperature: false,
            encoder_lost: None,
            silent: false,
            heartbeat_stopped: false,
            outbox: Vec::new(),
        }
    }

    /// The configuration.
    #[must_use]
    pub fn config(&self) -> &DriveConfig {
        &self.cfg
    }

    /// True position of the axis (unit).
    #[must_use]
    pub fn position(&self) -> f64 {
        self.plant.position
    }

    /// The full plant state: true velocity (unit/s), and the motor torque in the last plant
    /// step (N·m).
    #[must_use]
    pub fn plant(&self) -> &Plant {
        &self.plant
    }

    /// The power state.
    #[must_use]
    pub fn power_state(&self) -> PowerState {
        self.power
    }

    /// The NMT state.
    #[must_use]
    pub fn nmt_state(&self) -> NmtState {
        self.nmt
    }

    /// Mode of operation (0x6061): 8 once CSP was selected.
    #[must_use]
    pub fn mode(&self) -> i8 {
        self.mode
    }

    /// The error code of the fault in force, if any.
    #[must_use]
    pub fn fault_code(&self) -> Option<u16> {
        self.fault_code
    }

    /// Velocity offset (0x60B1) in counts per second, as last received. The drive stores it
    /// and does not add it to its own feed-forward (the interpolated target's slope).
    #[must_use]
    pub fn velocity_offset(&self) -> i32 {
        self.velocity_offset
    }

    /// Torque offset (0x60B2) as last received; stored, not applied.
    #[must_use]
    pub fn torque_offset(&self) -> i16 {
        self.torque_offset
    }

    /// RPDO1 frames ignored because their length was not the mapping's.
    #[must_use]
    pub fn rpdo_length_errors(&self) -> u64 {
        self.rpdo_length_errors
    }

    /// The position the loop is tracking right now (unit).
    #[must_use]
    pub fn reference_position(&self) -> f64 {
        self.reference(self.plant_time)
            .map_or(self.plant.position, |r| r.0)
    }

    /// Measured interval between the last two SYNCs.
    #[must_use]
    pub fn sync_period(&self) -> Duration {
        self.sync_period
    }

    /// The statusword (0x6041).
    #[must_use]
    pub fn statusword(&self) -> u16 {
        let mut sw = self.power.statusword_bits();
        if self.nmt != NmtState::Initialising {
            sw |= 0x0200; // remote
        }
        if self.power == PowerState::OperationEnabled && self.mode == 8 {
            sw |= 0x1000; // CSP: target position followed
        }
        if self.fault_code == Some(EMCY_FOLLOWING_ERROR) {
            sw |= 0x2000; // following error
        }
        if self.over_temperature {
            sw |= 0x0080; // warning
        }
        sw
    }

    /// Position actual (0x6064) in counts; frozen while the encoder is lost.
    #[must_use]
    pub fn position_actual(&self) -> i32 {
        self.to_counts(self.encoder_lost.unwrap_or(self.plant.position))
    }

    /// Velocity actual (0x606C) in counts per second.
    #[must_use]
    pub fn velocity_actual(&self) -> i32 {
        if self.encoder_lost.is_some() {
            0
        } else {
            self.to_counts(self.plant.velocity)
        }
    }

    /// Applies an external load torque (N·m) to the axis, e.g. to block it.
    pub fn set_external_torque(&mut self, torque: f64) {
        self.plant.external_torque = torque;
    }

    /// Injects a fault condition at `now` (the plant is first brought up to `now`).
    pub fn inject(&mut self, now: Instant, fault: InjectedFault) {
        self.advance(now);
        match fault {
            InjectedFault::OverTemperature => {
                self.over_temperature = true;
                self.enter_fault(EMCY_OVER_TEMPERATURE);
            }
            InjectedFault::EncoderLoss => {
                if self.encoder_lost.is_none() {
                    self.encoder_lost = Some(self.plant.position);
                }
                self.enter_fault(EMCY_ENCODER_LOSS);
            }
            InjectedFault::Silent => self.silent = true,
            InjectedFault::HeartbeatStop => self.heartbeat_stopped = true,
            InjectedFault::Reboot => self.nmt_command(now, &[129, self.cfg.node_id]),
        }
    }

    /// Removes the physical cause of an injected fault (cooled down, encoder reconnected,
    /// communication restored). A latched drive fault still needs a fault reset.
    pub fn clear(&mut self, now: Instant, fault: InjectedFault) {
        self.advance(now);
        match fault {
            InjectedFault::OverTemperature => self.over_temperature = false,
            InjectedFault::EncoderLoss => self.encoder_lost = None,
            InjectedFault::Reboot => {}
            InjectedFault::Silent | InjectedFault::HeartbeatStop => {
                if fault == InjectedFault::Silent {
                    self.silent = false;
                    // Heartbeats missed while silent are not held against the producer:
                    // monitoring starts again with the next one.
                    self.consumer_deadline = None;
                } else {
                    self.heartbeat_stopped = false;
                }
                if self.nmt != NmtState::Initialising && self.heartbeat_period.as_micros() > 0 {
                    self.next_heartbeat = Some(now);
                }
            }
        }
    }

    /// `true` while the node is silent.
    #[must_use]
    pub fn is_silent(&self) -> bool {
        self.silent
    }

    /// Integrates the plant up to `now` (to the last whole step) without communicating, so
    /// that the true state can be read at `now`. Anything this produces (an EMCY after a
    /// following error) goes out at the next [`Cia402Drive::poll`], which
    /// [`Cia402Drive::next_deadline`] then asks for at once.
    pub fn advance_to(&mut self, now: Instant) {
        self.advance(now);
    }

    /// Processes a frame received at `now`; replies go to `tx`.
    pub fn handle(&mut self, now: Instant, frame: &CanFrame, tx: &mut dyn FnMut(CanFrame)) {
        self.advance(now);
        if self.nmt != NmtState::Initialising && !self.silent && !frame.is_remote_frame() {
            if let Some(id) = frame.standard_id() {
                self.dispatch(now, id, frame.data());
            }
        }
        self.flush(tx);
    }

    /// Does what is due at `now` (boot-up, heartbeat, delayed TPDOs, heartbeat consumer,
    /// monitoring).
    pub fn poll(&mut self, now: Instant, tx: &mut dyn FnMut(CanFrame)) {
        self.advance(now);
        if self.nmt == NmtState::Initialising && now >= self.cfg.boot_time {
            self.boot(now);
        }
        if let Some((t, sample, due)) = self.tpdo_due {
            if t <= now {
                self.tpdo_due = None;
                self.send_tpdos(&sample, due);
            }
        }
        if !self.silent && self.consumer_deadline.is_some_and(|t| t <= now) {
            self.consumer_deadline = None;
            self.heartbeat_lost = true;
            if self.power_stage_on() {
                self.enter_fault(EMCY_HEARTBEAT);
            } else {
                self.emcy(EMCY_HEARTBEAT);
            }
        }
        if let Some(t) = self.next_heartbeat {
            if t <= now {
                if !self.heartbeat_stopped {
                    let id = 0x700 + u16::from(self.cfg.node_id);
                    self.send(id, &[self.nmt.heartbeat_byte()]);
                }
                self.next_heartbeat = (self.heartbeat_period.as_micros() > 0)
                    .then(|| t + self.heartbeat_period)
                    .map(|n| {
                        if n <= now {
                            now + self.heartbeat_period
                        } else {
                            n
                        }
                    });
            }
        }
        if self.next_monitor.is_some_and(|t| t <= now) {
            self.next_monitor = None;
        }
        if self.next_monitor.is_none() && self.power_stage_on() {
            self.next_monitor = Some(now + MONITOR_PERIOD);
        }
        self.flush(tx);
    }

    /// When [`Cia402Drive::poll`] is next needed.
    #[must_use]
    pub fn next_deadline(&self) -> Option<Instant> {
        if self.nmt == NmtState::Initialising {
            return Some(self.cfg.boot_time);
        }
        if !self.outbox.is_empty() {
            return Some(self.plant_time);
        }
        let monitor = if self.power_stage_on() {
            Some(self.next_monitor.unwrap_or(self.plant_time))
        } else {
            None
        };
        let comm = if self.silent {
            [None, None, None]
        } else {
            [
                self.next_heartbeat,
                self.tpdo_due.map(|d| d.0),
                self.consumer_deadline,
            ]
        };
        comm.into_iter().chain([monitor]).flatten().min()
    }

    fn power_stage_on(&self) -> bool {
        matches!(
            self.power,
            PowerState::OperationEnabled | PowerState::QuickStopActive
        )
    }

    fn to_counts(&self, units: f64) -> i32 {
        let c = (units * self.cfg.counts_per_unit).round();
        c.clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32
    }

    fn to_units(&self, counts: i32) -> f64 {
        if self.cfg.counts_per_unit == 0.0 {
            0.0
        } else {
            f64::from(counts) / self.cfg.counts_per_unit
        }
    }

    fn send(&mut self, id: u16, data: &[u8]) {
        if self.silent {
            return;
        }
        if let Some(f) = frame(id, data) {
            self.outbox.push(f);
        }
    }

    fn flush(&mut self, tx: &mut dyn FnMut(CanFrame)) {
        for f in self.outbox.drain(..) {
            tx(f);
        }
    }

    fn boot(&mut self, now: Instant) {
        self.nmt = NmtState::PreOperational;
        if self.power == PowerState::NotReadyToSwitchOn {
            self.power = if self.fault_code.is_some() {
                PowerState::Fault
            } else {
                PowerState::SwitchOnDisabled
            };
        }
        self.tpdo_due = None;
        self.latched_target = None;
        self.latched_controlword = None;
        self.latched_velocity_offset = None;
        self.latched_torque_offset = None;
        self.consumer_deadline = None;
        for p in &mut self.pdos {
            p.syncs = 0;
        }
        let id = 0x700 + u16::from(self.cfg.node_id);
        self.send(id, &[0x00]);
        self.next_heartbeat =
            (self.heartbeat_period.as_micros() > 0).then(|| now + self.heartbeat_period);
    }

    /// The reference at `t`, or `None` when the motor is not controlled.
    fn reference(&self, t: Instant) -> Option<(f64, f64)> {
        match self.power {
            PowerState::OperationEnabled => Some(self.segment.at(t)),
            PowerState::QuickStopActive => self.ramp,
            _ => None,
        }
    }

    /// Integrates the plant up to `now` in fixed steps, monitoring as it goes.
    fn advance(&mut self, now: Instant) {
        let step = if self.cfg.step.as_micros() > 0 {
            self.cfg.step
        } else {
            Duration::from_micros(100)
        };
        let dt = step.as_secs_f64();
        while self.plant_time + step <= now {
            // A sampled controller: the reference at the start of the step.
            let reference = self.reference(self.plant_time);
            self.plant
                .step(&self.cfg.plant, &self.cfg.gains, dt, reference);
            self.plant_time += step;
            if self.power == PowerState::QuickStopActive {
                self.ramp_step(dt);
            }
            if self.power == PowerState::OperationEnabled {
                if let Some((x_ref, _)) = self.reference(self.plant_time) {
                    let window = self.cfg.following_error_window;
                    if window > 0.0 && (x_ref - self.plant.position).abs() > window {
                        self.enter_fault(EMCY_FOLLOWING_ERROR);
                    }
                }
            }
        }
    }

    fn ramp_step(&mut self, dt: f64) {
        let a = self.cfg.quick_stop_deceleration.abs().max(1e-9);
        if let Some((x, v)) = self.ramp {
            let dv = a * dt;
            let v_next = if v > dv {
                v - dv
            } else if v < -dv {
                v + dv
            } else {
                0.0
            };
            let x_next = x + 0.5 * (v + v_next) * dt;
            self.ramp = Some((x_next, v_next));
            if v_next == 0.0
                && self.plant.velocity.abs() < 0.01 * self.cfg.plant.velocity_limit.abs().max(1e-6)
            {
                self.ramp = None;
                self.power = PowerState::SwitchOnDisabled;
            }
        }
    }

    fn enter_fault(&mut self, code: u16) {
        if self.power == PowerState::Fault && self.fault_code == Some(code) {
            return;
        }
        self.power = PowerState::Fault;
        self.fault_code = Some(code);
        self.ramp = None;
        self.emcy(code);
    }

    fn emcy(&mut self, code: u16) {
        if !matches!(self.nmt, NmtState::PreOperational | NmtState::Operational) {
            return;
        }
        let register = match code {
            0 => 0x00,
            EMCY_OVER_TEMPERATURE => 0x09,
            EMCY_FOLLOWING_ERROR => 0x21,
            EMCY_HEARTBEAT => 0x11, // generic + communication error
            _ => 0x01,
        };
        let [lo, hi] = code.to_le_bytes();
        let id = 0x080 + u16::from(self.cfg.node_id);
        self.send(id, &[lo, hi, register, 0, 0, 0, 0, 0]);
    }

    fn dispatch(&mut self, now: Instant, id: u16, data: &[u8]) {
        let node = u16::from(self.cfg.node_id);
        match id {
            0x000 => self.nmt_command(now, data),
            0x080 => self.sync(now),
            _ if id == 0x200 + node && self.nmt == NmtState::Operational => self.rpdo1(data),
            0x701..=0x77F => self.heartbeat_received(now, id - 0x700),
            _ if id == 0x600 + node
                && matches!(self.nmt, NmtState::PreOperational | NmtState::Operational) =>
            {
                self.sdo(now, data);
            }
            _ => {}
        }
    }

    /// RPDO1 as mapped: its values are latched and applied at the next SYNC.
    fn rpdo1(&mut self, data: &[u8]) {
        let Some(pdo) = self.pdos.get(RPDO1).copied() else {
            return;
        };
        if !pdo.active() {
            return;
        }
        if data.len() != pdo.map.byte_len() {
            self.rpdo_length_errors += 1;
            return;
        }
        let mut at = 0;
        for &e in pdo.map.entries() {
            let n = entry_bytes(e);
            let mut raw = [0u8; 4];
            if let (Some(dst), Some(src)) = (raw.get_mut(..n), data.get(at..at + n)) {
                dst.copy_from_slice(src);
            }
            at += n;
            // Sign-extended from the mapped length.
            let shift = 32u32.saturating_sub(8 * n as u32).min(31);
            let v = (u32::from_le_bytes(raw) << shift) as i32 >> shift;
            match entry_object(e) {
                (0x6040, 0) => self.latched_controlword = Some(v as u16),
                (0x607A, 0) => self.latched_target = Some(v),
                (0x60B1, 0) => self.latched_velocity_offset = Some(v),
                (0x60B2, 0) => self.latched_torque_offset = Some(v as i16),
                _ => {}
            }
        }
    }

    /// The producer and time of the heartbeat consumer, if it is on.
    fn consumed(&self) -> Option<(u16, Duration)> {
        let node = (self.consumer >> 16) & 0xFF;
        let ms = self.consumer & 0xFFFF;
        (ms > 0 && (1..=127).contains(&node))
            .then(|| (node as u16, Duration::from_millis(i64::from(ms))))
    }

    /// A heartbeat (or boot-up) of node `producer`: the consumer's timer starts again, and
    /// a lost heartbeat is back.
    fn heartbeat_received(&mut self, now: Instant, producer: u16) {
        let Some((node, time)) = self.consumed() else {
            return;
        };
        if producer != node {
            return;
        }
        self.consumer_deadline = Some(now + time);
        if self.heartbeat_lost {
            self.heartbeat_lost = false;
            if self.power != PowerState::Fault {
                self.emcy(0); // error reset; a fault waits for the fault reset
            }
        }
    }

    /// Communication objects (0x1000–0x1FFF) back to their power-on values: PDOs, producer
    /// and consumer heartbeat.
    fn reset_communication(&mut self) {
        self.pdos = shipped_pdos(&self.cfg);
        self.heartbeat_period = self.cfg.heartbeat_period;
        self.consumer = 0;
        self.consumer_deadline = None;
        self.heartbeat_lost = false;
    }

    fn nmt_command(&mut self, now: Instant, data: &[u8]) {
        let (Some(&cmd), Some(&target)) = (data.first(), data.get(1)) else {
            return;
        };
        if target != 0 && target != self.cfg.node_id {
            return;
        }
        match cmd {
            1 => self.nmt = NmtState::Operational,
            2 => self.nmt = NmtState::Stopped,
            128 => self.nmt = NmtState::PreOperational,
            129 => {
                // Reset application: the power stage and the objects come back to defaults.
                self.reset_communication();
                self.power = if self.over_temperature || self.encoder_lost.is_some() {
                    PowerState::Fault
                } else {
                    self.fault_code = None;
                    PowerState::SwitchOnDisabled
                };
                self.controlword = 0;
                self.mode = 0;
                self.interpolation = None;
                self.velocity_offset = 0;
                self.torque_offset = 0;
                self.ramp = None;
                self.boot(now);
            }
            130 => {
                self.reset_communication();
                self.boot(now);
            }
            _ => {}
        }
    }

    fn sync(&mut self, now: Instant) {
        if let Some(prev) = self.last_sync {
            let d = now - prev;
            if d.as_micros() > 0 {
                self.sync_period = d;
            }
        }
        self.last_sync = Some(now);
        if self.nmt != NmtState::Operational {
            return;
        }
        if let Some(cw) = self.latched_controlword.take() {
            self.apply_controlword(now, cw);
        }
        if let Some(v) = self.latched_velocity_offset.take() {
            self.velocity_offset = v;
        }
        if let Some(t) = self.latched_torque_offset.take() {
            self.torque_offset = t;
        }
        let target = self.latched_target.take();
        if self.power == PowerState::OperationEnabled && self.mode == 8 {
            if let Some(target) = target {
                let (from, _) = self.segment.at(now);
                self.segment = Segment {
                    from,
                    to: self.to_units(target),
                    start: now,
                    duration: self.interpolation_period(),
                };
            }
        }
        let mut due = [false; 2]; // TPDO1, TPDO2
        for (d, p) in due.iter_mut().zip(self.pdos.iter_mut().skip(1)) {
            if p.active() {
                p.syncs = p.syncs.saturating_add(1);
                if p.syncs >= p.transmission.max(1) {
                    p.syncs = 0;
                    *d = true;
                }
            }
        }
        if due == [false; 2] {
            return;
        }
        let sample = Sample {
            statusword: self.statusword(),
            position: self.position_actual(),
            velocity: self.velocity_actual(),
            mode: self.mode,
        };
        if self.cfg.sync_response_delay.as_micros() <= 0 {
            self.send_tpdos(&sample, due);
        } else {
            self.tpdo_due = Some((now + self.cfg.sync_response_delay, sample, due));
        }
    }

    fn interpolation_period(&self) -> Duration {
        match self.interpolation {
            Some((value, index)) if value > 0 && (-6..=0).contains(&index) => {
                let scale = 10i64.pow(u32::from((6 + index) as u8));
                Duration::from_micros(i64::from(value) * scale)
            }
            _ => self.sync_period,
        }
    }

    /// TPDO1 and TPDO2 where `due`, packed from `sample` as they are mapped now.
    fn send_tpdos(&mut self, sample: &Sample, due: [bool; 2]) {
        if self.nmt != NmtState::Operational {
            return;
        }
        let pdos = self.pdos;
        for (p, due) in pdos.iter().skip(1).zip(due) {
            if !due || !p.active() {
                continue;
            }
            let (data, n) = pack(&p.map, sample);
            if let Some(bytes) = data.get(..n) {
                self.send((p.cob_id & 0x7FF) as u16, bytes);
            }
        }
    }

    /// The CiA 402 device control state machine.
    fn apply_controlword(&mut self, now: Instant, cw: u16) {
        let previous = self.controlword;
        self.controlword = cw;
        let reset_edge = cw & 0x80 != 0 && previous & 0x80 == 0;
        use PowerState::*;
        if self.power == Fault {
            if reset_edge
                && !self.over_temperature
                && self.encoder_lost.is_none()
                && !self.heartbeat_lost
            {
                self.power = SwitchOnDisabled;
                self.fault_code = None;
                self.emcy(0);
            }
            return;
        }
        if cw & 0x80 != 0 {
            return; // fault reset bit set: no transition command
        }
        let disable_voltage = cw & 0x02 == 0;
        let quick_stop = cw & 0x06 == 0x02;
        let shutdown = cw & 0x07 == 0x06;
        let switch_on = cw & 0x0F == 0x07;
        let enable = cw & 0x0F == 0x0F;
        let next = match self.power {
            NotReadyToSwitchOn => NotReadyToSwitchOn,
            SwitchOnDisabled if shutdown => ReadyToSwitchOn,
            SwitchOnDisabled => SwitchOnDisabled,
            ReadyToSwitchOn if switch_on => SwitchedOn,
            ReadyToSwitchOn if enable => OperationEnabled,
            ReadyToSwitchOn if disable_voltage || quick_stop => SwitchOnDisabled,
            ReadyToSwitchOn => ReadyToSwitchOn,
            SwitchedOn if enable => OperationEnabled,
            SwitchedOn if shutdown => ReadyToSwitchOn,
            SwitchedOn if disable_voltage || quick_stop => SwitchOnDisabled,
            SwitchedOn => SwitchedOn,
            OperationEnabled if switch_on => SwitchedOn,
            OperationEnabled if shutdown => ReadyToSwitchOn,
            OperationEnabled if disable_voltage => SwitchOnDisabled,
            OperationEnabled if quick_stop => QuickStopActive,
            OperationEnabled => OperationEnabled,
            QuickStopActive if disable_voltage => SwitchOnDisabled,
            QuickStopActive => QuickStopActive,
            Fault => Fault,
        };
        if next == OperationEnabled && self.power != OperationEnabled {
            // Take over from where the axis stands: no jump on enable.
            self.segment = Segment::hold(self.plant.position, now);
        }
        if next == QuickStopActive && self.power != QuickStopActive {
            // The ramp starts from the reference position at the actual speed.
            let (x, _) = self.segment.at(now);
            self.ramp = Some((x, self.plant.velocity));
        }
        if next != QuickStopActive {
            self.ramp = None;
        }
        self.power = next;
        if self.power_stage_on() && self.next_monitor.is_none() {
            self.next_monitor = Some(now + MONITOR_PERIOD);
        }
    }

    fn sdo(&mut self, now: Instant, data: &[u8]) {
        let (Some(&cmd), Some(&i0), Some(&i1), Some(&sub)) =
            (data.first(), data.get(1), data.get(2), data.get(3))
        else {
            return;
        };
        let index = u16::from_le_bytes([i0, i1]);
        let mut payload = [0u8; 4];
        for (dst, src) in payload.iter_mut().zip(data.iter().skip(4)) {
            *dst = *src;
        }
        let node = u16::from(self.cfg.node_id);
        let reply = match cmd & 0xE0 {
            0x20 if cmd & 0x02 != 0 => {
                let size = (cmd & 0x01 != 0).then(|| 4 - usize::from((cmd >> 2) & 0x03));
                match self.sdo_write(now, index, sub, payload, size) {
                    Ok(()) => [0x60, i0, i1, sub, 0, 0, 0, 0],
                    Err(code) => abort(i0, i1, sub, code),
                }
            }
            0x40 => match self.sdo_read(index, sub) {
                Ok((value, size)) => {
                    let n = 4 - size.clamp(1, 4);
                    let [v0, v1, v2, v3] = value.to_le_bytes();
                    [0x43 | ((n as u8) << 2), i0, i1, sub, v0, v1, v2, v3]
                }
                Err(code) => abort(i0, i1, sub, code),
            },
            0x80 => return, // abort from the client
            _ => abort(i0, i1, sub, ABORT_COMMAND),
        };
        self.send(0x580 + node, &reply);
    }

    /// Reads an object: (value as u32 little-endian bits, size in bytes).
    fn sdo_read(&self, index: u16, sub: u8) -> Result<(u32, usize), u32> {
        if let Some((i, mapping)) = pdo_object(index) {
            let pdo = self.pdos.get(i).ok_or(ABORT_NO_OBJECT)?;
            return match (mapping, sub) {
                (false, 0) => Ok((2, 1)),
                (false, 1) => Ok((pdo.cob_id, 4)),
                (false, 2) => Ok((u32::from(pdo.transmission), 1)),
                (true, 0) => Ok((u32::from(pdo.map.count), 1)),
                (true, s) => usize::from(s)
                    .checked_sub(1)
                    .and_then(|k| pdo.map.entries.get(k))
                    .map(|&e| (e, 4))
                    .ok_or(ABORT_NO_SUBINDEX),
                _ => Err(ABORT_NO_SUBINDEX),
            };
        }
        let (value, size) = match (index, sub) {
            (0x1000, 0) => (self.cfg.device_type, 4),
            (0x1016, 0) => (1, 1),
            (0x1016, 1) => (self.consumer, 4),
            (0x1017, 0) => {
                let ms = self.heartbeat_period.as_micros() / 1000;
                (u32::from(u16::try_from(ms).unwrap_or(u16::MAX)), 2)
            }
            (0x6040, 0) => (u32::from(self.controlword), 2),
            (0x6041, 0) => (u32::from(self.statusword()), 2),
            (0x6060 | 0x6061, 0) => (u32::from(self.mode as u8), 1),
            (0x6064, 0) => (self.position_actual() as u32, 4),
            (0x606C, 0) => (self.velocity_actual() as u32, 4),
            (0x607A, 0) => (self.to_counts(self.segment.to) as u32, 4),
            (0x6065, 0) => {
                let w = self.cfg.following_error_window * self.cfg.counts_per_unit;
                (w.round().clamp(0.0, f64::from(u32::MAX)) as u32, 4)
            }
            (0x60C2, 0) => (2, 1),
            (0x60C2, 1) => (u32::from(self.interpolation.map_or(0, |i| i.0)), 1),
            (0x60C2, 2) => (u32::from(self.interpolation.map_or(-3i8, |i| i.1) as u8), 1),
            (0x60B1, 0) => (self.velocity_offset as u32, 4),
            (0x60B2, 0) => (u32::from(self.torque_offset as u16), 2),
            (0x6502, 0) => (self.cfg.supported_drive_modes, 4),
            (
                0x1000 | 0x1016 | 0x1017 | 0x6040 | 0x6041 | 0x6060 | 0x6061 | 0x6064 | 0x606C
                | 0x607A | 0x6065 | 0x60B1 | 0x60B2 | 0x60C2 | 0x6502,
                _,
            ) => return Err(ABORT_NO_SUBINDEX),
            _ => return Err(ABORT_NO_OBJECT),
        };
        Ok((value, size))
    }

    fn sdo_write(
        &mut self,
        now: Instant,
        index: u16,
        sub: u8,
        payload: [u8; 4],
        size: Option<usize>,
    ) -> Result<(), u32> {
        let (_, expected) = self.sdo_read(index, sub)?;
        if size.is_some_and(|s| s != expected) {
            return Err(ABORT_LENGTH);
        }
        let [b0, b1, b2, b3] = payload;
        let u16v = u16::from_le_bytes([b0, b1]);
        let u32v = u32::from_le_bytes(payload);
        if let Some((i, mapping)) = pdo_object(index) {
            let value = match expected {
                1 => u32::from(b0),
                2 => u32::from(u16v),
                _ => u32v,
            };
            return if mapping {
                self.write_mapping(i, sub, value)
            } else {
                self.write_communication(i, sub, value)
            };
        }
        match (index, sub) {
            (0x6040, 0) => self.apply_controlword(now, u16v),
            (0x1016, 1) => {
                if u32v >> 24 != 0 {
                    return Err(ABORT_VALUE_RANGE);
                }
                // Monitoring starts with the next heartbeat of the producer.
                self.consumer = u32v;
                self.consumer_deadline = None;
                self.heartbeat_lost = false;
            }
            (0x60B1, 0) => self.velocity_offset = i32::from_le_bytes(payload),
            (0x60B2, 0) => self.torque_offset = i16::from_le_bytes([b0, b1]),
            (0x6060, 0) => {
                if b0 as i8 != 8 {
                    return Err(ABORT_VALUE_RANGE);
                }
                self.mode = 8;
            }
            (0x1017, 0) => {
                self.heartbeat_period = Duration::from_millis(i64::from(u16v));
                self.next_heartbeat = (u16v != 0).then(|| now + self.heartbeat_period);
            }
            (0x607A, 0) => self.latched_target = Some(i32::from_le_bytes([b0, b1, b2, b3])),
            (0x6065, 0) => {
                let counts = u32::from_le_bytes([b0, b1, b2, b3]);
                if self.cfg.counts_per_unit > 0.0 {
                    self.cfg.following_error_window = f64::from(counts) / self.cfg.counts_per_unit;
                }
            }
            (0x60C2, 1) => {
                let index = self.interpolation.map_or(-3, |i| i.1);
                self.interpolation = Some((b0, index));
            }
            (0x60C2, 2) => {
                let idx = b0 as i8;
                if !(-6..=0).contains(&idx) {
                    return Err(ABORT_VALUE_RANGE);
                }
                let value = self.interpolation.map_or(0, |i| i.0);
                self.interpolation = Some((value, idx));
            }
            _ => return Err(ABORT_READ_ONLY),
        }
        Ok(())
    }

    /// A write of PDO `i`'s communication parameter: sub 1 the COB-ID, sub 2 the
    /// transmission type.
    fn write_communication(&mut self, i: usize, sub: u8, value: u32) -> Result<(), u32> {
        let slot = SLOTS.get(i).ok_or(ABORT_NO_OBJECT)?;
        let own = u32::from(slot.base + u16::from(self.cfg.node_id));
        let pdo = self.pdos.get_mut(i).ok_or(ABORT_NO_OBJECT)?;
        match sub {
            1 => {
                // Only the drive's own 11-bit COB-ID, valid or not; bit 30 (RTR) is kept.
                if value & COB_EXTENDED != 0 || value & 0x1FFF_FFFF != own {
                    return Err(ABORT_VALUE_RANGE);
                }
                if pdo.valid() != (value & COB_INVALID == 0) {
                    pdo.syncs = 0;
                }
                pdo.cob_id = value;
            }
            2 => {
                // Synchronous only: an RPDO applied at the next SYNC (0–240), a TPDO sent
                // every n-th SYNC (1–240).
                let ok = if slot.receive {
                    value <= 240
                } else {
                    (1..=240).contains(&value)
                };
                if !ok {
                    return Err(ABORT_VALUE_RANGE);
                }
                pdo.transmission = value as u8;
                pdo.syncs = 0;
            }
            _ => return Err(ABORT_READ_ONLY),
        }
        Ok(())
    }

    /// A write of PDO `i`'s mapping, as CiA 301 prescribes: only while the PDO is not valid;
    /// the entries only while the count (sub 0) is zero; the count only if every entry up to
    /// it is an object the PDO can carry, with its length, and they fit in 8 bytes.
    fn write_mapping(&mut self, i: usize, sub: u8, value: u32) -> Result<(), u32> {
        let receive = SLOTS.get(i).ok_or(ABORT_NO_OBJECT)?.receive;
        let pdo = self.pdos.get_mut(i).ok_or(ABORT_NO_OBJECT)?;
        if pdo.valid() {
            return Err(ABORT_DEVICE_STATE);
        }
        let check = |e: u32| {
            let (index, sub) = entry_object(e);
            if mappable_bits(index, sub, receive) == Some((e & 0xFF) as u8) {
                Ok(())
            } else {
                Err(ABORT_NOT_MAPPABLE)
            }
        };
        if sub == 0 {
            let count = u8::try_from(value).map_err(|_| ABORT_PDO_LENGTH)?;
            pdo.map.checked_len(count)?;
            for &e in pdo.map.entries.iter().take(usize::from(count)) {
                check(e)?;
            }
            pdo.map.count = count;
            return Ok(());
        }
        if pdo.map.count != 0 {
            return Err(ABORT_INCOMPATIBLE);
        }
        if value != 0 {
            check(value)?;
        }
        let slot = usize::from(sub)
            .checked_sub(1)
            .and_then(|k| pdo.map.entries.get_mut(k))
            .ok_or(ABORT_NO_SUBINDEX)?;
        *slot = value;
        Ok(())
    }
}

fn abort(i0: u8, i1: u8, sub: u8, code: u32) -> [u8; 8] {
    let [c0, c1, c2, c3] = code.to_le_bytes();
    [0x80, i0, i1, sub, c0, c1, c2, c3]
}

crate::node::sim_node_by_inherent!(Cia402Drive);

#[cfg(test)]
mod tests {
    use super::*;

    fn fr(text: &str) -> CanFrame {
        text.parse().unwrap()
    }

    fn ms(t: u64) -> Instant {
        Instant::from_millis(t)
    }

    fn handle(d: &mut Cia402Drive, now: Instant, text: &str) -> Vec<String> {
        let mut out = Vec::new();
        d.handle(now, &fr(text), &mut |f| out.push(f.to_string()));
        out
    }

    fn poll(d: &mut Cia402Drive, now: Instant) -> Vec<String> {
        let mut out = Vec::new();
        d.poll(now, &mut |f| out.push(f.to_string()));
        out
    }

    fn booted() -> Cia402Drive {
        let mut d = Cia402Drive::new(DriveConfig::new(1));
        assert_eq!(poll(&mut d, ms(0)), vec!["701#00"]);
        d
    }

    #[test]
    fn boots_and_beats() {
        let mut d = Cia402Drive::new(DriveConfig {
            boot_time: ms(5),
            ..DriveConfig::new(1)
        });
        assert_eq!(d.next_deadline(), Some(ms(5)));
        assert_eq!(d.nmt_state(), NmtState::Initialising);
        // Frames before boot are ignored.
        assert!(handle(&mut d, ms(1), "601#4041600000000000").is_empty());
        assert_eq!(poll(&mut d, ms(5)), vec!["701#00"]);
        assert_eq!(d.nmt_state(), NmtState::PreOperational);
        assert_eq!(d.power_state(), PowerState::SwitchOnDisabled);
        assert_eq!(d.next_deadline(), Some(ms(105)));
        assert!(poll(&mut d, ms(50)).is_empty());
        assert_eq!(poll(&mut d, ms(105)), vec!["701#7F"]);
        handle(&mut d, ms(110), "000#0100");
        assert_eq!(poll(&mut d, ms(205)), vec!["701#05"]);
        handle(&mut d, ms(210), "000#0201");
        assert_eq!(poll(&mut d, ms(305)), vec!["701#04"]);
        // Addressed to another node: ignored.
        handle(&mut d, ms(310), "000#0102");
        assert_eq!(d.nmt_state(), NmtState::Stopped);
        // Reset communication: boot-up again.
        assert_eq!(handle(&mut d, ms(320), "000#8201"), vec!["701#00"]);
        assert_eq!(d.nmt_state(), NmtState::PreOperational);
    }

    #[test]
    fn sdo_server() {
        let mut d = booted();
        let t = ms(1);
        // Statusword: switch-on disabled + remote = 0x0240.
        assert_eq!(
            handle(&mut d, t, "601#4041600000000000"),
            vec!["581#4B41600040020000"]
        );
        assert_eq!(
            handle(&mut d, t, "601#4000100000000000"),
            vec!["581#4300100092010200"]
        );
        // Mode 8 accepted, mode 3 refused.
        assert_eq!(
            handle(&mut d, t, "601#2F60600008000000"),
            vec!["581#6060600000000000"]
        );
        assert_eq!(d.mode(), 8);
        assert_eq!(
            handle(&mut d, t, "601#2F60600003000000"),
            vec!["581#8060600030000906"]
        );
        assert_eq!(
            handle(&mut d, t, "601#4061600000000000"),
            vec!["581#4F61600008000000"]
        );
        // Interpolation period 4 ms: 4 · 10^-3 s.
        assert_eq!(
            handle(&mut d, t, "601#2FC2600104000000"),
            vec!["581#60C2600100000000"]
        );
        assert_eq!(
            handle(&mut d, t, "601#2FC26002FD000000"),
            vec!["581#60C2600200000000"]
        );
        assert_eq!(d.interpolation_period(), Duration::from_millis(4));
        assert_eq!(
            handle(&mut d, t, "601#40C2600200000000"),
            vec!["581#4FC26002FD000000"]
        );
        // Position actual 0, velocity actual 0.
        assert_eq!(
            handle(&mut d, t, "601#4064600000000000"),
            vec!["581#4364600000000000"]
        );
        assert_eq!(
            handle(&mut d, t, "601#406C600000000000"),
            vec!["581#436C600000000000"]
        );
        // Errors: unknown object, unknown sub-index, read-only, wrong length, bad command.
        assert_eq!(
            handle(&mut d, t, "601#4000200000000000"),
            vec!["581#8000200000000206"]
        );
        assert_eq!(
            handle(&mut d, t, "601#4041600100000000"),
            vec!["581#8041600111000906"]
        );
        assert_eq!(
            handle(&mut d, t, "601#2B41600000000000"),
            vec!["581#8041600002000106"]
        );
        assert_eq!(
            handle(&mut d, t, "601#2B60600008000000"),
            vec!["581#8060600010000706"]
        );
        assert_eq!(
            handle(&mut d, t, "601#E041600000000000"),
            vec!["581#8041600001000405"]
        );
        // Not for us.
        assert!(handle(&mut d, t, "602#4041600000000000").is_empty());
        // Controlword by SDO drives the state machine: shutdown.
        assert_eq!(
            handle(&mut d, t, "601#2B40600006000000"),
            vec!["581#6040600000000000"]
        );
        assert_eq!(d.power_state(), PowerState::ReadyToSwitchOn);
        // Heartbeat period 0x1017 = 20 ms.
        assert_eq!(
            handle(&mut d, t, "601#2B17100014000000"),
            vec!["581#6017100000000000"]
        );
        assert_eq!(poll(&mut d, ms(21)), vec!["701#7F"]);
    }

    #[test]
    fn enable_sequence_over_pdos() {
        let mut d = booted();
        handle(&mut d, ms(1), "601#2F60600008000000");
        // PDOs are ignored in pre-operational.
        handle(&mut d, ms(2), "201#060000000000");
        assert_eq!(d.power_state(), PowerState::SwitchOnDisabled);
        assert!(handle(&mut d, ms(3), "080#").is_empty());
        handle(&mut d, ms(4), "000#0100");
        let mut t = 10;
        for (cw, state, sw) in [
            ("0600", PowerState::ReadyToSwitchOn, "2102"),
            ("0700", PowerState::SwitchedOn, "3302"),
            ("0F00", PowerState::OperationEnabled, "3712"),
        ] {
            handle(&mut d, ms(t), &format!("201#{cw}00000000"));
            // Synchronous RPDO: nothing changes before the SYNC.
            assert_ne!(d.power_state(), state);
            assert!(handle(&mut d, ms(t + 1), "080#").is_empty());
            assert_eq!(d.power_state(), state);
            // TPDOs 50 µs after the SYNC.
            let due = ms(t + 1) + Duration::from_micros(50);
            assert!(d.next_deadline().is_some_and(|n| n <= due));
            assert_eq!(
                poll(&mut d, due),
                vec![format!("181#{sw}00000000"), "281#00000000".to_string()]
            );
            t += 4;
        }
        // Disable voltage from operation enabled.
        handle(&mut d, ms(t), "201#000000000000");
        handle(&mut d, ms(t), "080#");
        assert_eq!(d.power_state(), PowerState::SwitchOnDisabled);
    }

    #[test]
    fn csp_target_applies_at_sync() {
        let mut d = booted();
        handle(&mut d, ms(1), "601#2F60600008000000");
        handle(&mut d, ms(1), "000#0101");
        for cw in ["06", "07", "0F"] {
            handle(&mut d, ms(2), &format!("201#{cw}0000000000"));
            handle(&mut d, ms(2), "080#");
        }
        assert_eq!(d.power_state(), PowerState::OperationEnabled);
        // Target 1000 counts (0.1 unit) latched, not applied before the SYNC.
        handle(&mut d, ms(3), "201#0F00E8030000");
        d.poll(ms(4), &mut |_| {});
        assert!(d.position().abs() < 1e-9);
        handle(&mut d, ms(4), "080#");
        handle(&mut d, ms(8), "080#");
        d.poll(ms(400), &mut |_| {});
        assert!((d.position() - 0.1).abs() < 2e-5, "{}", d.position());
        assert_eq!(d.position_actual(), 1000);
        assert!(d.plant().torque.abs() < 1.0);
    }

    #[test]
    fn fault_reset_needs_a_rising_edge_and_a_clear_cause() {
        let mut d = booted();
        handle(&mut d, ms(1), "000#0101");
        d.inject(ms(2), InjectedFault::OverTemperature);
        assert_eq!(poll(&mut d, ms(2)), vec!["081#1043090000000000"]);
        assert_eq!(d.power_state(), PowerState::Fault);
        assert_eq!(d.statusword() & 0x4F, 0x08);
        // Still hot: the reset does nothing.
        handle(&mut d, ms(3), "201#800000000000");
        handle(&mut d, ms(3), "080#");
        assert_eq!(d.power_state(), PowerState::Fault);
        d.clear(ms(4), InjectedFault::OverTemperature);
        // Bit 7 still high: no edge.
        handle(&mut d, ms(5), "201#800000000000");
        handle(&mut d, ms(5), "080#");
        assert_eq!(d.power_state(), PowerState::Fault);
        handle(&mut d, ms(6), "201#000000000000");
        handle(&mut d, ms(6), "080#");
        handle(&mut d, ms(7), "201#800000000000");
        assert_eq!(handle(&mut d, ms(7), "080#"), vec!["081#0000000000000000"]);
        assert_eq!(d.power_state(), PowerState::SwitchOnDisabled);
        assert_eq!(d.fault_code(), None);
    }

    #[test]
    fn encoder_loss_freezes_position_actual() {
        let mut d = booted();
        d.inject(ms(1), InjectedFault::EncoderLoss);
        assert_eq!(poll(&mut d, ms(1)), vec!["081#0573010000000000"]);
        assert_eq!(d.fault_code(), Some(EMCY_ENCODER_LOSS));
        assert_eq!(d.velocity_actual(), 0);
    }

    #[test]
    fn silent_node_says_nothing() {
        let mut d = booted();
        d.inject(ms(1), InjectedFault::Silent);
        assert!(d.is_silent());
        assert!(poll(&mut d, ms(100)).is_empty());
        assert!(handle(&mut d, ms(101), "601#4041600000000000").is_empty());
        d.clear(ms(150), InjectedFault::Silent);
        assert_eq!(poll(&mut d, ms(150)), vec!["701#7F"]);
        assert_eq!(d.next_deadline(), Some(ms(250)));
    }

    #[test]
    fn heartbeat_stop_keeps_the_rest_alive() {
        let mut d = booted();
        d.inject(ms(1), InjectedFault::HeartbeatStop);
        assert!(poll(&mut d, ms(100)).is_empty());
        assert!(poll(&mut d, ms(200)).is_empty());
        assert_eq!(
            handle(&mut d, ms(201), "601#4041600000000000"),
            vec!["581#4B41600040020000"]
        );
        d.clear(ms(210), InjectedFault::HeartbeatStop);
        assert_eq!(poll(&mut d, ms(210)), vec!["701#7F"]);
    }

    #[test]
    fn reset_node_restores_defaults() {
        let mut d = booted();
        handle(&mut d, ms(1), "601#2F60600008000000");
        handle(&mut d, ms(1), "601#2B40600006000000");
        assert_eq!(handle(&mut d, ms(2), "000#8100"), vec!["701#00"]);
        assert_eq!(d.mode(), 0);
        assert_eq!(d.power_state(), PowerState::SwitchOnDisabled);
        assert_eq!(d.nmt_state(), NmtState::PreOperational);
    }

    /// A drive that ships another mapping: RPDO1 = controlword + target + torque offset,
    /// TPDO1 = statusword + mode display, TPDO2 = position actual + velocity actual.
    fn shipped_otherwise(node: u8) -> DriveConfig {
        DriveConfig {
            pdo_defaults: PdoDefaults {
                rpdo1: PdoMap::new(&[MAP_CONTROLWORD, MAP_TARGET_POSITION, MAP_TORQUE_OFFSET])
                    .unwrap(),
                tpdo1: PdoMap::new(&[MAP_STATUSWORD, MAP_MODE_DISPLAY]).unwrap(),
                tpdo2: PdoMap::new(&[MAP_POSITION_ACTUAL, MAP_VELOCITY_ACTUAL]).unwrap(),
            },
            initial_position: 0.5, // 5,000 counts = 0x1388
            ..DriveConfig::new(node)
        }
    }

    /// The download acknowledgement of an SDO request `6nn#cc iiii ss ...`.
    fn ack(request: &str) -> String {
        let id = u16::from_str_radix(&request[..3], 16).unwrap() - 0x80;
        format!("{id:03X}#60{}00000000", &request[6..12])
    }

    /// seam's commissioning of node 3 (`/tmp/commission-spec.md`, the default layout, drive
    /// heartbeat 100 ms, master 127 consumed at 350 ms, 4 ms period), each request with the
    /// answer the master needs (`None`: the download acknowledgement).
    const COMMISSIONING: [(&str, Option<&str>); 28] = [
        ("603#4000100000000000", Some("583#4300100092010200")), // r 1000:00
        ("603#4002650000000000", Some("583#4302650080000000")), // r 6502:00
        ("603#2300140103020080", None),                         // w 1400:01=80000203
        ("603#2F00160000000000", None),                         // w 1600:00=0
        ("603#2300160110004060", None),                         // w 1600:01=60400010
        ("603#2300160220007A60", None),                         // w 1600:02=607A0020
        ("603#2F00160002000000", None),                         // w 1600:00=2
        ("603#2F00140201000000", None),                         // w 1400:02=1
        ("603#2300140103020000", None),                         // w 1400:01=203
        ("603#23001801830100C0", None),                         // w 1800:01=C0000183
        ("603#2F001A0000000000", None),                         // w 1A00:00=0
        ("603#23001A0110004160", None),                         // w 1A00:01=60410010
        ("603#23001A0220006460", None),                         // w 1A00:02=60640020
        ("603#2F001A0002000000", None),                         // w 1A00:00=2
        ("603#2F00180201000000", None),                         // w 1800:02=1
        ("603#2300180183010040", None),                         // w 1800:01=40000183
        ("603#23011801830200C0", None),                         // w 1801:01=C0000283
        ("603#2F011A0000000000", None),                         // w 1A01:00=0
        ("603#23011A0120006C60", None),                         // w 1A01:01=606C0020
        ("603#2F011A0001000000", None),                         // w 1A01:00=1
        ("603#2F01180201000000", None),                         // w 1801:02=1
        ("603#2301180183020040", None),                         // w 1801:01=40000283
        ("603#2B17100064000000", None),                         // w 1017:00=64
        ("603#231610015E017F00", None),                         // w 1016:01=7F015E
        ("603#2F60600008000000", None),                         // w 6060:00=8
        ("603#2FC2600104000000", None),                         // w 60C2:01=4
        ("603#2FC26002FD000000", None),                         // w 60C2:02=FD
        ("603#4061600000000000", Some("583#4F61600008000000")), // r 6061:00
    ];

    #[test]
    fn commissioning_remaps_a_drive_that_ships_another_layout() {
        let mut d = Cia402Drive::new(shipped_otherwise(3));
        assert_eq!(poll(&mut d, ms(0)), vec!["703#00"]);
        // As shipped: TPDO1 = statusword 0x0240 + mode 0, TPDO2 = position 5,000 + velocity 0.
        handle(&mut d, ms(1), "000#0103");
        handle(&mut d, ms(1), "080#");
        assert_eq!(
            poll(&mut d, ms(2)),
            vec!["183#400200", "283#8813000000000000"]
        );
        // seam's master: pre-operational, then the SDO sequence, one transfer at a time.
        handle(&mut d, ms(3), "000#8003");
        assert_eq!(d.nmt_state(), NmtState::PreOperational);
        let mut t = 4;
        for (request, answer) in COMMISSIONING {
            let want = answer.map_or_else(|| ack(request), str::to_string);
            assert_eq!(handle(&mut d, ms(t), request), vec![want], "{request}");
            t += 1;
        }
        assert_eq!(
            handle(&mut d, ms(t), "603#40001A0100000000"),
            vec!["583#43001A0110004160"]
        );
        assert_eq!(
            handle(&mut d, ms(t), "603#4001180100000000"),
            vec!["583#4301180183020040"]
        );
        // Start, the master's heartbeat, then the controlword walk over the new RPDO1 (6
        // bytes: the shipped 8-byte frame is no longer it) with one SYNC per period.
        handle(&mut d, ms(t), "000#0103");
        handle(&mut d, ms(t), "77F#05");
        for (cw, sw) in [("06", "2102"), ("07", "3302"), ("0F", "3712")] {
            t += 4;
            handle(&mut d, ms(t), &format!("203#{cw}0088130000"));
            assert!(handle(&mut d, ms(t), "080#").is_empty());
            let out = poll(&mut d, ms(t) + Duration::from_micros(50));
            assert_eq!(
                out,
                vec![format!("183#{sw}88130000"), "283#00000000".into()]
            );
        }
        assert_eq!(d.power_state(), PowerState::OperationEnabled);
        assert_eq!(d.rpdo_length_errors(), 0);
        // The old 8-byte RPDO1 is now of the wrong length: ignored and counted.
        handle(&mut d, ms(t + 1), "203#0600881300000000");
        handle(&mut d, ms(t + 1), "080#");
        assert_eq!(d.power_state(), PowerState::OperationEnabled);
        assert_eq!(d.rpdo_length_errors(), 1);
    }

    #[test]
    fn a_mapping_is_written_only_while_its_pdo_is_invalid_and_empty() {
        let mut d = booted();
        let t = ms(1);
        // RPDO1 is valid at boot: entry and count refused (present device state).
        assert_eq!(
            handle(&mut d, t, "601#2300160120007A60"),
            vec!["581#8000160122000008"]
        );
        assert_eq!(
            handle(&mut d, t, "601#2F00160000000000"),
            vec!["581#8000160022000008"]
        );
        // Invalid now, but the count is still 2: entries refused (parameter incompatibility).
        assert_eq!(
            handle(&mut d, t, "601#2300140101020080"),
            vec!["581#6000140100000000"]
        );
        assert_eq!(
            handle(&mut d, t, "601#2300160120007A60"),
            vec!["581#8000160143000406"]
        );
        assert_eq!(
            handle(&mut d, t, "601#2F00160000000000"),
            vec!["581#6000160000000000"]
        );
        assert_eq!(
            handle(&mut d, t, "601#230016022000B160"),
            vec!["581#6000160200000000"]
        );
        // Sub 0 and the entries are 1 and 4 bytes; sub 9 does not exist.
        assert_eq!(
            handle(&mut d, t, "601#2B00160002000000"),
            vec!["581#8000160010000706"]
        );
        assert_eq!(
            handle(&mut d, t, "601#2300160920007A60"),
            vec!["581#8000160911000906"]
        );
        // Controlword + velocity offset; then valid again, and the mapping is locked.
        assert_eq!(
            handle(&mut d, t, "601#2F00160002000000"),
            vec!["581#6000160000000000"]
        );
        assert_eq!(
            handle(&mut d, t, "601#2300140101020000"),
            vec!["581#6000140100000000"]
        );
        assert_eq!(
            handle(&mut d, t, "601#2F00160000000000"),
            vec!["581#8000160022000008"]
        );
        assert_eq!(
            handle(&mut d, t, "601#4000160200000000"),
            vec!["581#430016022000B160"]
        );
        // The new RPDO1 carries the velocity offset, applied at the SYNC.
        handle(&mut d, t, "000#0101");
        handle(&mut d, t, "201#0600E8030000");
        assert_eq!(d.velocity_offset(), 0);
        handle(&mut d, t, "080#");
        assert_eq!(d.velocity_offset(), 1000);
        assert_eq!(d.power_state(), PowerState::ReadyToSwitchOn);
        assert_eq!(
            handle(&mut d, t, "601#40B1600000000000"),
            vec!["581#43B16000E8030000"]
        );
    }

    #[test]
    fn a_mapping_the_drive_cannot_carry_is_refused() {
        let mut d = booted();
        let t = ms(1);
        for (request, answer) in [
            // TPDO1 invalid, count 0.
            ("601#23001801810100C0", "581#6000180100000000"),
            ("601#2F001A0000000000", "581#60001A0000000000"),
            // Position actual, velocity actual, statusword: 10 bytes.
            ("601#23001A0120006460", "581#60001A0100000000"),
            ("601#23001A0220006C60", "581#60001A0200000000"),
            ("601#23001A0310004160", "581#60001A0300000000"),
            // Refused at the count: exceeds the PDO length.
            ("601#2F001A0003000000", "581#80001A0042000406"),
            ("601#40001A0000000000", "581#4F001A0000000000"),
            ("601#2F001A0009000000", "581#80001A0042000406"),
            // Two of them fit.
            ("601#2F001A0002000000", "581#60001A0000000000"),
            ("601#2F001A0000000000", "581#60001A0000000000"),
            // Not in a TPDO: the controlword; the statusword with 32 bits; an unknown object.
            ("601#23001A0110004060", "581#80001A0141000406"),
            ("601#23001A0120004160", "581#80001A0141000406"),
            ("601#23001A0120000020", "581#80001A0141000406"),
            // Not in an RPDO: the statusword.
            ("601#2300140101020080", "581#6000140100000000"),
            ("601#2F00160000000000", "581#6000160000000000"),
            ("601#2300160110004160", "581#8000160141000406"),
            // Another node's COB-ID, or a 29-bit one; a TPDO transmission type not synchronous.
            ("601#2300180182010000", "581#8000180130000906"),
            ("601#23001801810100A0", "581#8000180130000906"),
            ("601#2F001802FF000000", "581#8000180230000906"),
            ("601#2F00180200000000", "581#8000180230000906"),
            // Read-only: device type, supported modes, the sub 0 of 0x1016 and 0x1800.
            ("601#2300100000000000", "581#8000100002000106"),
            ("601#2302650000000000", "581#8002650002000106"),
            ("601#2F16100002000000", "581#8016100002000106"),
            ("601#2F00180003000000", "581#8000180002000106"),
            ("601#4000180000000000", "581#4F00180002000000"),
        ] {
            assert_eq!(handle(&mut d, t, request), vec![answer], "{request}");
        }
    }

    #[test]
    fn tpdo_transmission_type_counts_syncs() {
        let mut d = booted();
        let t = ms(1);
        handle(&mut d, t, "601#2F00180202000000"); // TPDO1 every second SYNC
        handle(&mut d, t, "601#2301180181020080"); // TPDO2 invalid
        handle(&mut d, t, "000#0101");
        let mut sent = Vec::new();
        for k in 0..4 {
            let now = ms(2 + 4 * k);
            handle(&mut d, now, "080#");
            sent.push(poll(&mut d, now + Duration::from_micros(50)));
        }
        let tpdo1 = "181#400200000000".to_string();
        assert_eq!(sent, vec![vec![], vec![tpdo1.clone()], vec![], vec![tpdo1]]);
    }

    #[test]
    fn invalid_pdos_are_neither_received_nor_sent() {
        let mut d = Cia402Drive::new(DriveConfig {
            pdos_valid_at_boot: false,
            ..DriveConfig::new(1)
        });
        poll(&mut d, ms(0));
        assert_eq!(
            handle(&mut d, ms(1), "601#4000140100000000"),
            vec!["581#4300140101020080"]
        );
        handle(&mut d, ms(1), "000#0101");
        handle(&mut d, ms(2), "201#060000000000");
        handle(&mut d, ms(2), "080#");
        assert_eq!(d.power_state(), PowerState::SwitchOnDisabled);
        assert!(poll(&mut d, ms(3)).is_empty());
        assert_eq!(
            d.next_deadline(),
            Some(ms(100)),
            "nothing due but the heartbeat"
        );
        // RPDO1 and TPDO2 enabled, TPDO1 left off.
        handle(&mut d, ms(4), "601#2300140101020000");
        handle(&mut d, ms(4), "601#2301180181020040");
        handle(&mut d, ms(5), "201#060000000000");
        handle(&mut d, ms(5), "080#");
        assert_eq!(d.power_state(), PowerState::ReadyToSwitchOn);
        assert_eq!(poll(&mut d, ms(6)), vec!["281#00000000"]);
    }

    #[test]
    fn rpdo1_of_the_wrong_length_is_ignored() {
        let mut d = booted();
        handle(&mut d, ms(1), "000#0101");
        for (k, frame) in ["201#0600000000", "201#0600000000000000", "201#"]
            .into_iter()
            .enumerate()
        {
            handle(&mut d, ms(2), frame);
            handle(&mut d, ms(2), "080#");
            assert_eq!(d.power_state(), PowerState::SwitchOnDisabled);
            assert_eq!(d.rpdo_length_errors(), k as u64 + 1);
        }
        handle(&mut d, ms(3), "201#060000000000");
        handle(&mut d, ms(3), "080#");
        assert_eq!(d.power_state(), PowerState::ReadyToSwitchOn);
    }

    fn without_heartbeat() -> Cia402Drive {
        let mut d = Cia402Drive::new(DriveConfig {
            heartbeat_period: Duration::from_millis(0),
            ..DriveConfig::new(1)
        });
        assert_eq!(poll(&mut d, ms(0)), vec!["701#00"]);
        // Consume node 127's heartbeat with 350 ms.
        assert_eq!(
            handle(&mut d, ms(1), "601#231610015E017F00"),
            vec!["581#6016100100000000"]
        );
        assert_eq!(
            handle(&mut d, ms(1), "601#4016100100000000"),
            vec!["581#431610015E017F00"]
        );
        assert_eq!(
            handle(&mut d, ms(1), "601#4016100000000000"),
            vec!["581#4F16100001000000"]
        );
        d
    }

    fn emcys(frames: Vec<String>) -> Vec<String> {
        frames
            .into_iter()
            .filter(|f| f.starts_with("081#"))
            .collect()
    }

    #[test]
    fn lost_consumer_heartbeat_with_the_power_stage_off_sends_emcy() {
        let mut d = without_heartbeat();
        // Monitoring starts with the first heartbeat; another node's does not count.
        assert_eq!(d.next_deadline(), None);
        handle(&mut d, ms(10), "77E#05");
        assert_eq!(d.next_deadline(), None);
        handle(&mut d, ms(10), "77F#05");
        assert_eq!(d.next_deadline(), Some(ms(360)));
        handle(&mut d, ms(300), "77F#05");
        assert_eq!(d.next_deadline(), Some(ms(650)));
        assert!(poll(&mut d, ms(649)).is_empty());
        assert_eq!(poll(&mut d, ms(650)), vec!["081#3081110000000000"]);
        assert_eq!(d.power_state(), PowerState::SwitchOnDisabled);
        assert_eq!(d.next_deadline(), None);
        // Back: error reset.
        assert_eq!(
            handle(&mut d, ms(700), "77F#05"),
            vec!["081#0000000000000000"]
        );
        // 0 ms switches the consumer off.
        handle(&mut d, ms(701), "601#2316100100007F00");
        handle(&mut d, ms(702), "77F#05");
        assert_eq!(d.next_deadline(), None);
    }

    #[test]
    fn lost_consumer_heartbeat_faults_an_enabled_drive() {
        let mut d = without_heartbeat();
        handle(&mut d, ms(2), "601#2F60600008000000");
        handle(&mut d, ms(2), "000#0101");
        let mut t = 2;
        for cw in ["06", "07", "0F"] {
            t += 4;
            handle(&mut d, ms(t), "77F#05");
            handle(&mut d, ms(t), &format!("201#{cw}0000000000"));
            handle(&mut d, ms(t), "080#");
        }
        assert_eq!(d.power_state(), PowerState::OperationEnabled);
        // The master's heartbeat stops at t; the drive keeps getting its RPDOs and SYNCs.
        let mut out = Vec::new();
        for step in t + 1..t + 400 {
            let now = ms(step);
            let mut frames = Vec::new();
            if (step - t) % 4 == 0 {
                frames.extend(handle(&mut d, now, "201#0F0000000000"));
                frames.extend(handle(&mut d, now, "080#"));
            }
            if d.next_deadline().is_some_and(|n| n <= now) {
                frames.extend(poll(&mut d, now));
            }
            out.extend(emcys(frames).into_iter().map(|f| (step, f)));
        }
        // 350 ms after the last heartbeat.
        assert_eq!(out, vec![(t + 350, "081#3081110000000000".to_string())]);
        assert_eq!(d.power_state(), PowerState::Fault);
        assert_eq!(d.fault_code(), Some(EMCY_HEARTBEAT));
        assert_eq!(d.statusword() & 0x4F, 0x08);
        // No reset while the heartbeat is missing.
        let t = t + 400;
        handle(&mut d, ms(t), "201#800000000000");
        handle(&mut d, ms(t), "080#");
        assert_eq!(d.power_state(), PowerState::Fault);
        // Back: the fault stays latched until a fault reset (rising edge of bit 7).
        assert!(emcys(handle(&mut d, ms(t + 1), "77F#05")).is_empty());
        handle(&mut d, ms(t + 4), "201#800000000000");
        handle(&mut d, ms(t + 4), "080#");
        assert_eq!(d.power_state(), PowerState::Fault);
        handle(&mut d, ms(t + 8), "201#000000000000");
        handle(&mut d, ms(t + 8), "080#");
        handle(&mut d, ms(t + 12), "201#800000000000");
        assert_eq!(
            emcys(handle(&mut d, ms(t + 12), "080#")),
            vec!["081#0000000000000000"]
        );
        assert_eq!(d.power_state(), PowerState::SwitchOnDisabled);
        assert_eq!(d.fault_code(), None);
    }

    #[test]
    fn nmt_resets_restore_the_shipped_mapping() {
        let cfg = DriveConfig {
            pdos_valid_at_boot: false,
            ..shipped_otherwise(1)
        };
        for reset in ["000#8101", "000#8201"] {
            let mut d = Cia402Drive::new(cfg);
            poll(&mut d, ms(0));
            // TPDO1 = position actual, valid; consumer on; heartbeat 20 ms.
            for request in [
                "601#2F001A0000000000",
                "601#23001A0120006460",
                "601#2F001A0001000000",
                "601#2300180181010040",
                "601#231610015E017F00",
                "601#2B17100014000000",
            ] {
                assert_eq!(handle(&mut d, ms(1), request), vec![ack(request)]);
            }
            handle(&mut d, ms(2), "77F#05");
            assert_eq!(handle(&mut d, ms(3), reset), vec!["701#00"], "{reset}");
            for (request, answer) in [
                ("601#4000180100000000", "581#43001801810100C0"),
                ("601#40001A0000000000", "581#4F001A0002000000"),
                ("601#40001A0100000000", "581#43001A0110004160"),
                ("601#40001A0200000000", "581#43001A0208006160"),
                ("601#4000160000000000", "581#4F00160003000000"),
                ("601#4001180100000000", "581#43011801810200C0"),
                ("601#4016100100000000", "581#4316100100000000"),
                ("601#4017100000000000", "581#4B17100064000000"),
            ] {
                assert_eq!(
                    handle(&mut d, ms(4), request),
                    vec![answer],
                    "{reset} {request}"
                );
            }
            assert_eq!(d.next_deadline(), Some(ms(103)), "{reset}: heartbeat only");
        }
    }

    #[test]
    fn device_type_and_supported_modes_come_from_the_configuration() {
        let mut d = Cia402Drive::new(DriveConfig {
            device_type: 0x0042_0192,
            supported_drive_modes: 0x0000_03A5,
            ..DriveConfig::new(1)
        });
        poll(&mut d, ms(0));
        assert_eq!(
            handle(&mut d, ms(1), "601#4000100000000000"),
            vec!["581#4300100092014200"]
        );
        assert_eq!(
            handle(&mut d, ms(1), "601#4002650000000000"),
            vec!["581#43026500A5030000"]
        );
        assert_eq!(DriveConfig::new(1).supported_drive_modes & (1 << 7), 1 << 7);
    }
}
