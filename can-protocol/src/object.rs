//! Object dictionary indices used by the CSP master (CiA 301 / CiA 402).

/// Device type (u32): the low 16 bits are the device profile (402 for a drive).
pub const DEVICE_TYPE: u16 = 0x1000;
/// Error register (u8).
pub const ERROR_REGISTER: u16 = 0x1001;
/// Consumer heartbeat time (u32 per sub): node id << 16 | time in ms.
pub const CONSUMER_HEARTBEAT_TIME: u16 = 0x1016;
/// Producer heartbeat time in ms (u16).
pub const PRODUCER_HEARTBEAT_TIME: u16 = 0x1017;
/// Controlword (u16).
pub const CONTROLWORD: u16 = 0x6040;
/// Statusword (u16).
pub const STATUSWORD: u16 = 0x6041;
/// Modes of operation (i8); 8 = cyclic synchronous position.
pub const MODES_OF_OPERATION: u16 = 0x6060;
/// Modes of operation display (i8).
pub const MODES_OF_OPERATION_DISPLAY: u16 = 0x6061;
/// Position actual value (i32, counts).
pub const POSITION_ACTUAL: u16 = 0x6064;
/// Velocity actual value (i32).
pub const VELOCITY_ACTUAL: u16 = 0x606C;
/// Target position (i32, counts).
pub const TARGET_POSITION: u16 = 0x607A;
/// Torque offset (i16, per mille of rated torque).
pub const TORQUE_OFFSET: u16 = 0x60B2;
/// Supported drive modes (u32): bit 7 is cyclic synchronous position.
pub const SUPPORTED_DRIVE_MODES: u16 = 0x6502;
/// Interpolation time period: sub 1 = period units (u8), sub 2 = index / exponent of ten
/// seconds (i8); the period is units · 10^exponent s.
pub const INTERPOLATION_PERIOD: u16 = 0x60C2;

/// The mode-of-operation value for cyclic synchronous position.
pub const MODE_CSP: i8 = 8;

/// The CiA 301 / CiA 402 name of an object the master reads or writes, if it is one.
#[must_use]
pub const fn name(index: u16) -> Option<&'static str> {
    Some(match index {
        DEVICE_TYPE => "device type",
        ERROR_REGISTER => "error register",
        CONSUMER_HEARTBEAT_TIME => "consumer heartbeat time",
        PRODUCER_HEARTBEAT_TIME => "producer heartbeat time",
        0x1400..=0x15FF => "RPDO communication parameter",
        0x1600..=0x17FF => "RPDO mapping parameter",
        0x1800..=0x19FF => "TPDO communication parameter",
        0x1A00..=0x1BFF => "TPDO mapping parameter",
        CONTROLWORD => "controlword",
        STATUSWORD => "statusword",
        MODES_OF_OPERATION => "modes of operation",
        MODES_OF_OPERATION_DISPLAY => "modes of operation display",
        POSITION_ACTUAL => "position actual value",
        VELOCITY_ACTUAL => "velocity actual value",
        TARGET_POSITION => "target position",
        TORQUE_OFFSET => "torque offset",
        INTERPOLATION_PERIOD => "interpolation time period",
        SUPPORTED_DRIVE_MODES => "supported drive modes",
        _ => return None,
    })
}
