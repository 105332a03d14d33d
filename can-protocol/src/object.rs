//! Object dictionary indices used by the CSP master (CiA 301 / CiA 402).

/// Error register (u8).
pub const ERROR_REGISTER: u16 = 0x1001;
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
/// Interpolation time period: sub 1 = period units (u8), sub 2 = index / exponent of ten
/// seconds (i8); the period is units · 10^exponent s.
pub const INTERPOLATION_PERIOD: u16 = 0x60C2;

/// The mode-of-operation value for cyclic synchronous position.
pub const MODE_CSP: i8 = 8;
