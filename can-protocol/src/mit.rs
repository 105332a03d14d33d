//! The "MIT mode" codec of Damiao, CubeMars and MyActuator motors.
//!
//! Command (8 bytes, big-endian bit-packed): position p 16 bit | velocity v 12 | kp 12 |
//! kd 12 | torque τ 12. Reply (6 to 8 bytes): byte 0 id (Damiao: id in the low nibble, error
//! in the high nibble), p 16 | v 12 | τ 12, then byte 6 temperature (Damiao: MOSFET °C,
//! CubeMars: motor °C) and byte 7 a second status byte (Damiao: rotor °C, CubeMars: error
//! code) when present. Each value maps linearly onto its range: p, v and τ over
//! [−max, max], kp and kd over [0, max], per motor model. Out-of-range values are clamped;
//! NaN is refused. Quantisation rounds to nearest.
//!
//! Damiao's life cycle rides on the same ids: [`DamiaoCommand`] (enable, disable, set zero,
//! clear error) and [`DamiaoState`] (the reply's high nibble: disabled, enabled, or an error).

use core::fmt;
use seam_hal::CanFrame;

use crate::id::CobId;
use crate::wire::frame;

/// The value ranges of one motor model (all finite and positive).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MitRanges {
    p_max: f32,
    v_max: f32,
    kp_max: f32,
    kd_max: f32,
    t_max: f32,
}

impl MitRanges {
    /// Largest position magnitude (rad).
    #[must_use]
    pub const fn p_max(&self) -> f32 {
        self.p_max
    }

    /// Largest velocity magnitude (rad/s).
    #[must_use]
    pub const fn v_max(&self) -> f32 {
        self.v_max
    }

    /// Largest stiffness (N·m/rad).
    #[must_use]
    pub const fn kp_max(&self) -> f32 {
        self.kp_max
    }

    /// Largest damping (N·m·s/rad).
    #[must_use]
    pub const fn kd_max(&self) -> f32 {
        self.kd_max
    }

    /// Largest torque magnitude (N·m).
    #[must_use]
    pub const fn t_max(&self) -> f32 {
        self.t_max
    }

    /// The quantum of a position: 2·p_max / 65,535.
    #[must_use]
    pub fn position_step(&self) -> f64 {
        2.0 * f64::from(self.p_max) / 65_535.0
    }

    /// The quantum of a velocity: 2·v_max / 4,095 (a motor at rest reports up to half of
    /// it, since 0 falls between two codes).
    #[must_use]
    pub fn velocity_step(&self) -> f64 {
        2.0 * f64::from(self.v_max) / 4_095.0
    }

    /// Damiao DM-J4310 defaults: p ±12.5 rad, v ±30 rad/s, kp 0..500, kd 0..5, τ ±10 N·m.
    pub const DM4310: MitRanges = MitRanges {
        p_max: 12.5,
        v_max: 30.0,
        kp_max: 500.0,
        kd_max: 5.0,
        t_max: 10.0,
    };

    /// Ranges p ±`p_max`, v ±`v_max`, kp 0..`kp_max`, kd 0..`kd_max`, τ ±`t_max`, or
    /// `None` unless all are positive and twice each is finite (the span of a symmetric
    /// range must be representable).
    #[must_use]
    pub fn new(p_max: f32, v_max: f32, kp_max: f32, kd_max: f32, t_max: f32) -> Option<Self> {
        let ok = |x: f32| x > 0.0 && (2.0 * x).is_finite();
        (ok(p_max) && ok(v_max) && ok(kp_max) && ok(kd_max) && ok(t_max)).then_some(MitRanges {
            p_max,
            v_max,
            kp_max,
            kd_max,
            t_max,
        })
    }
}

/// A motor model with known MIT value ranges, or a custom range.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum MitModel {
    /// Damiao DM-J4310-2EC: p ±12.5 rad, v ±30 rad/s, τ ±10 N·m.
    Dm4310,
    /// Damiao DM-J4340: p ±12.5 rad, v ±10 rad/s, τ ±28 N·m (the ranges of OpenArm's
    /// `openarm_can`; some tables give v ±8: the motor's own PMAX/VMAX/TMAX registers
    /// decide, and a motor set otherwise is configured as a custom range).
    Dm4340,
    /// Damiao DM-J6006: p ±12.5 rad, v ±45 rad/s, τ ±20 N·m.
    Dm6006,
    /// Damiao DM-J8009: p ±12.5 rad, v ±45 rad/s, τ ±54 N·m.
    Dm8009,
    /// Ranges given by the user.
    Custom(MitRanges),
}

impl MitModel {
    /// The models with names, as configuration files spell them.
    pub const NAMED: [(&'static str, MitModel); 4] = [
        ("DM-J4310", MitModel::Dm4310),
        ("DM-J4340", MitModel::Dm4340),
        ("DM-J6006", MitModel::Dm6006),
        ("DM-J8009", MitModel::Dm8009),
    ];

    /// The model named `name` (`DM-J4310`, ...), or `None`.
    #[must_use]
    pub fn named(name: &str) -> Option<Self> {
        MitModel::NAMED
            .iter()
            .find(|(n, _)| *n == name)
            .map(|&(_, m)| m)
    }

    /// The model's name (`custom` for ranges given by the user).
    #[must_use]
    pub fn name(&self) -> &'static str {
        MitModel::NAMED
            .iter()
            .find(|(_, m)| m == self)
            .map_or("custom", |&(n, _)| n)
    }

    /// The value ranges; kp 0..500 and kd 0..5 on every Damiao model.
    #[must_use]
    pub const fn ranges(&self) -> MitRanges {
        const fn damiao(v_max: f32, t_max: f32) -> MitRanges {
            MitRanges {
                p_max: 12.5,
                v_max,
                kp_max: 500.0,
                kd_max: 5.0,
                t_max,
            }
        }
        match self {
            MitModel::Dm4310 => damiao(30.0, 10.0),
            MitModel::Dm4340 => damiao(10.0, 28.0),
            MitModel::Dm6006 => damiao(45.0, 20.0),
            MitModel::Dm8009 => damiao(45.0, 54.0),
            MitModel::Custom(r) => *r,
        }
    }
}

/// A field of an MIT frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MitField {
    /// Position.
    Position,
    /// Velocity.
    Velocity,
    /// Stiffness kp.
    Kp,
    /// Damping kd.
    Kd,
    /// Torque.
    Torque,
}

/// A command could not be packed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum MitPackError {
    /// The field is NaN.
    #[error("MIT {0:?} is NaN")]
    NotANumber(MitField),
}

/// A frame could not be decoded as an MIT command or reply.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum MitDecodeError {
    /// The data length is wrong (commands: 8 bytes, replies: 6 to 8); the length given.
    #[error("MIT frame of {0} bytes")]
    BadLength(u8),
}

/// `x` clamped to [`min`, `max`] as a `bits`-bit unsigned integer.
fn to_uint(x: f32, min: f32, max: f32, bits: u32, field: MitField) -> Result<u16, MitPackError> {
    if x.is_nan() {
        return Err(MitPackError::NotANumber(field));
    }
    let top = ((1u32 << bits) - 1) as f32;
    let u = libm::roundf((x.clamp(min, max) - min) / (max - min) * top);
    // `as` saturates; u is already within 0..=top.
    Ok(u as u16)
}

fn to_float(u: u16, min: f32, max: f32, bits: u32) -> f32 {
    let top = ((1u32 << bits) - 1) as f32;
    // Scale last: u · span could overflow for spans near f32::MAX.
    f32::from(u) / top * (max - min) + min
}

/// An MIT-mode command.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct MitCommand {
    /// Target position (rad).
    pub p: f32,
    /// Target velocity (rad/s).
    pub v: f32,
    /// Stiffness (N·m/rad).
    pub kp: f32,
    /// Damping (N·m·s/rad).
    pub kd: f32,
    /// Feed-forward torque (N·m).
    pub t: f32,
}

impl MitCommand {
    /// Packs the command for a motor with ranges `r`.
    ///
    /// # Errors
    ///
    /// [`MitPackError::NotANumber`] for a NaN field; other values are clamped to `r`.
    pub fn pack(&self, r: &MitRanges) -> Result<[u8; 8], MitPackError> {
        let p = to_uint(self.p, -r.p_max, r.p_max, 16, MitField::Position)?;
        let v = to_uint(self.v, -r.v_max, r.v_max, 12, MitField::Velocity)?;
        let kp = to_uint(self.kp, 0.0, r.kp_max, 12, MitField::Kp)?;
        let kd = to_uint(self.kd, 0.0, r.kd_max, 12, MitField::Kd)?;
        let t = to_uint(self.t, -r.t_max, r.t_max, 12, MitField::Torque)?;
        let [p0, p1] = p.to_be_bytes();
        Ok([
            p0,
            p1,
            (v >> 4) as u8,
            (((v & 0xF) << 4) | (kp >> 8)) as u8,
            kp as u8,
            (kd >> 4) as u8,
            (((kd & 0xF) << 4) | (t >> 8)) as u8,
            t as u8,
        ])
    }

    /// Unpacks a command packed for ranges `r`.
    ///
    /// # Errors
    ///
    /// [`MitDecodeError::BadLength`] unless `data` has 8 bytes.
    pub fn unpack(data: &[u8], r: &MitRanges) -> Result<Self, MitDecodeError> {
        let [d0, d1, d2, d3, d4, d5, d6, d7] =
            <[u8; 8]>::try_from(data).map_err(|_| MitDecodeError::BadLength(data.len() as u8))?;
        let (d2, d3, d4, d5, d6, d7) = (
            u16::from(d2),
            u16::from(d3),
            u16::from(d4),
            u16::from(d5),
            u16::from(d6),
            u16::from(d7),
        );
        let p = u16::from_be_bytes([d0, d1]);
        let v = (d2 << 4) | (d3 >> 4);
        let kp = ((d3 & 0xF) << 8) | d4;
        let kd = (d5 << 4) | (d6 >> 4);
        let t = ((d6 & 0xF) << 8) | d7;
        Ok(MitCommand {
            p: to_float(p, -r.p_max, r.p_max, 16),
            v: to_float(v, -r.v_max, r.v_max, 12),
            kp: to_float(kp, 0.0, r.kp_max, 12),
            kd: to_float(kd, 0.0, r.kd_max, 12),
            t: to_float(t, -r.t_max, r.t_max, 12),
        })
    }

    /// The command as a frame on `id` (the motor's command id).
    ///
    /// # Errors
    ///
    /// As [`pack`](Self::pack).
    pub fn emit(&self, id: CobId, r: &MitRanges) -> Result<CanFrame, MitPackError> {
        Ok(frame(id, &self.pack(r)?))
    }
}

/// An MIT-mode reply (motor state).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct MitReply {
    /// Byte 0 as sent (Damiao: id low nibble, error code high nibble; CubeMars: id).
    pub id: u8,
    /// Position (rad).
    pub p: f32,
    /// Velocity (rad/s).
    pub v: f32,
    /// Torque (N·m).
    pub t: f32,
    /// Byte 6 if present: temperature (°C; Damiao MOSFET, CubeMars motor).
    pub temperature: Option<u8>,
    /// Byte 7 if present (Damiao: rotor °C; CubeMars: error code).
    pub status: Option<u8>,
}

impl MitReply {
    /// Decodes a reply for ranges `r`.
    ///
    /// # Errors
    ///
    /// [`MitDecodeError::BadLength`] unless `data` has 6 to 8 bytes.
    pub fn decode(data: &[u8], r: &MitRanges) -> Result<Self, MitDecodeError> {
        let bad = MitDecodeError::BadLength(data.len() as u8);
        if data.len() > 8 {
            return Err(bad);
        }
        let head: [u8; 6] = data.get(..6).and_then(|h| h.try_into().ok()).ok_or(bad)?;
        let [id, p0, p1, d3, d4, d5] = head;
        let (d3, d4, d5) = (u16::from(d3), u16::from(d4), u16::from(d5));
        let v = (d3 << 4) | (d4 >> 4);
        let t = ((d4 & 0xF) << 8) | d5;
        Ok(MitReply {
            id,
            p: to_float(u16::from_be_bytes([p0, p1]), -r.p_max, r.p_max, 16),
            v: to_float(v, -r.v_max, r.v_max, 12),
            t: to_float(t, -r.t_max, r.t_max, 12),
            temperature: data.get(6).copied(),
            status: data.get(7).copied(),
        })
    }

    /// Encodes the reply (as a motor would) into `buf`, returning the length: 6, 7 with a
    /// temperature, 8 with a temperature and a status byte (a status without a temperature
    /// is sent as temperature 0).
    ///
    /// # Errors
    ///
    /// [`MitPackError::NotANumber`] for a NaN field.
    pub fn encode(&self, r: &MitRanges, buf: &mut [u8; 8]) -> Result<usize, MitPackError> {
        let p = to_uint(self.p, -r.p_max, r.p_max, 16, MitField::Position)?;
        let v = to_uint(self.v, -r.v_max, r.v_max, 12, MitField::Velocity)?;
        let t = to_uint(self.t, -r.t_max, r.t_max, 12, MitField::Torque)?;
        let [p0, p1] = p.to_be_bytes();
        *buf = [
            self.id,
            p0,
            p1,
            (v >> 4) as u8,
            (((v & 0xF) << 4) | (t >> 8)) as u8,
            t as u8,
            self.temperature.unwrap_or(0),
            self.status.unwrap_or(0),
        ];
        Ok(match (self.temperature, self.status) {
            (None, None) => 6,
            (Some(_), None) => 7,
            (_, Some(_)) => 8,
        })
    }
}

/// The Damiao special commands, sent to the motor's command id: seven `0xFF` bytes and a
/// code.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DamiaoCommand {
    /// Enable the motor (`… FC`): from now on it follows MIT commands.
    Enable,
    /// Disable the motor (`… FD`): no torque.
    Disable,
    /// Take the current position as zero (`… FE`). The zero is kept in the motor's flash:
    /// seam sends it only on an explicit command, never by itself.
    SetZero,
    /// Clear a latched error (`… FB`).
    ClearError,
}

impl DamiaoCommand {
    /// Every command.
    pub const ALL: [DamiaoCommand; 4] = [
        DamiaoCommand::Enable,
        DamiaoCommand::Disable,
        DamiaoCommand::SetZero,
        DamiaoCommand::ClearError,
    ];

    /// The last byte.
    #[must_use]
    pub const fn code(self) -> u8 {
        match self {
            DamiaoCommand::Enable => 0xFC,
            DamiaoCommand::Disable => 0xFD,
            DamiaoCommand::SetZero => 0xFE,
            DamiaoCommand::ClearError => 0xFB,
        }
    }

    /// The data field.
    #[must_use]
    pub const fn data(self) -> [u8; 8] {
        [0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, self.code()]
    }

    /// The command an 8-byte data field is, if it is one. No MIT command packs to these
    /// bytes in practice (p, v, kp at their maxima, kd at its maximum, τ near its maximum)
    /// but the motor takes them as special commands all the same.
    #[must_use]
    pub fn of(data: &[u8]) -> Option<Self> {
        let [0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, code] = *data else {
            return None;
        };
        DamiaoCommand::ALL.into_iter().find(|c| c.code() == code)
    }
}

/// A Damiao motor's state, the high nibble of its reply's byte 0.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DamiaoState {
    /// 0: disabled.
    Disabled,
    /// 1: enabled.
    Enabled,
    /// 8: over-voltage.
    OverVoltage,
    /// 9: under-voltage.
    UnderVoltage,
    /// 0xA: over-current.
    OverCurrent,
    /// 0xB: MOSFET over-temperature.
    MosOverTemperature,
    /// 0xC: rotor (coil) over-temperature.
    RotorOverTemperature,
    /// 0xD: communication lost (the motor's own command timeout ran out).
    CommunicationLost,
    /// 0xE: overload.
    Overload,
    /// Any other nibble (2–7, 0xF): not in the protocol.
    Unknown(u8),
}

impl DamiaoState {
    /// The state of nibble `n` (the low four bits are used).
    #[must_use]
    pub const fn of_nibble(n: u8) -> Self {
        match n & 0xF {
            0x0 => DamiaoState::Disabled,
            0x1 => DamiaoState::Enabled,
            0x8 => DamiaoState::OverVoltage,
            0x9 => DamiaoState::UnderVoltage,
            0xA => DamiaoState::OverCurrent,
            0xB => DamiaoState::MosOverTemperature,
            0xC => DamiaoState::RotorOverTemperature,
            0xD => DamiaoState::CommunicationLost,
            0xE => DamiaoState::Overload,
            other => DamiaoState::Unknown(other),
        }
    }

    /// The state of a reply's byte 0 (its high nibble).
    #[must_use]
    pub const fn of_byte0(b: u8) -> Self {
        DamiaoState::of_nibble(b >> 4)
    }

    /// The nibble.
    #[must_use]
    pub const fn nibble(self) -> u8 {
        match self {
            DamiaoState::Disabled => 0x0,
            DamiaoState::Enabled => 0x1,
            DamiaoState::OverVoltage => 0x8,
            DamiaoState::UnderVoltage => 0x9,
            DamiaoState::OverCurrent => 0xA,
            DamiaoState::MosOverTemperature => 0xB,
            DamiaoState::RotorOverTemperature => 0xC,
            DamiaoState::CommunicationLost => 0xD,
            DamiaoState::Overload => 0xE,
            DamiaoState::Unknown(n) => n & 0xF,
        }
    }

    /// `true` for an error state (every state but disabled and enabled).
    #[must_use]
    pub const fn is_error(self) -> bool {
        !matches!(self, DamiaoState::Disabled | DamiaoState::Enabled)
    }
}

impl fmt::Display for DamiaoState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DamiaoState::Disabled => f.write_str("disabled"),
            DamiaoState::Enabled => f.write_str("enabled"),
            DamiaoState::OverVoltage => f.write_str("over-voltage"),
            DamiaoState::UnderVoltage => f.write_str("under-voltage"),
            DamiaoState::OverCurrent => f.write_str("over-current"),
            DamiaoState::MosOverTemperature => f.write_str("MOSFET over-temperature"),
            DamiaoState::RotorOverTemperature => f.write_str("rotor over-temperature"),
            DamiaoState::CommunicationLost => f.write_str("communication lost"),
            DamiaoState::Overload => f.write_str("overload"),
            DamiaoState::Unknown(n) => write!(f, "unknown state 0x{n:X}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const R: MitRanges = MitRanges::DM4310;

    #[test]
    fn pack_zero_and_extremes() {
        assert_eq!(
            MitCommand::default().pack(&R),
            Ok([0x80, 0x00, 0x80, 0x00, 0x00, 0x00, 0x08, 0x00])
        );
        let max = MitCommand {
            p: 12.5,
            v: -30.0,
            kp: 500.0,
            kd: 5.0,
            t: -10.0,
        };
        assert_eq!(
            max.pack(&R),
            Ok([0xFF, 0xFF, 0x00, 0x0F, 0xFF, 0xFF, 0xF0, 0x00])
        );
        let clamped = MitCommand {
            p: 1e9,
            v: f32::NEG_INFINITY,
            kp: 1e6,
            kd: 99.0,
            t: -11.0,
        };
        assert_eq!(clamped.pack(&R), max.pack(&R));
        let neg = MitCommand {
            kp: -1.0,
            kd: -1.0,
            ..MitCommand::default()
        };
        assert_eq!(neg.pack(&R), MitCommand::default().pack(&R));
    }

    #[test]
    fn pack_rejects_nan() {
        let c = MitCommand {
            kd: f32::NAN,
            ..MitCommand::default()
        };
        assert_eq!(c.pack(&R), Err(MitPackError::NotANumber(MitField::Kd)));
    }

    #[test]
    fn unpack_known_bytes() {
        let c = MitCommand::unpack(&[0xFF, 0xFF, 0x00, 0x0F, 0xFF, 0xFF, 0xF0, 0x00], &R).unwrap();
        assert_eq!(
            (c.p, c.v, c.kp, c.kd, c.t),
            (12.5, -30.0, 500.0, 5.0, -10.0)
        );
        assert_eq!(
            MitCommand::unpack(&[0; 7], &R),
            Err(MitDecodeError::BadLength(7))
        );
    }

    #[test]
    fn round_trip_within_half_a_step() {
        let c = MitCommand {
            p: 1.234,
            v: -3.21,
            kp: 42.0,
            kd: 1.5,
            t: 0.77,
        };
        let back = MitCommand::unpack(&c.pack(&R).unwrap(), &R).unwrap();
        assert!((back.p - c.p).abs() <= 25.0 / 65535.0 / 2.0 + 1e-6);
        assert!((back.v - c.v).abs() <= 60.0 / 4095.0 / 2.0 + 1e-5);
        assert!((back.kp - c.kp).abs() <= 500.0 / 4095.0 / 2.0 + 1e-4);
        assert!((back.kd - c.kd).abs() <= 5.0 / 4095.0 / 2.0 + 1e-6);
        assert!((back.t - c.t).abs() <= 20.0 / 4095.0 / 2.0 + 1e-6);
    }

    #[test]
    fn reply_bytes() {
        // Damiao: id 1, error 1 (enabled); p = max, v = 0 (0x800), t = min, MOS 35 °C,
        // rotor 30 °C.
        let bytes = [0x11, 0xFF, 0xFF, 0x80, 0x00, 0x00, 35, 30];
        let r = MitReply::decode(&bytes, &R).unwrap();
        assert_eq!(r.id, 0x11);
        assert_eq!(r.p, 12.5);
        assert!(r.v.abs() < 0.01);
        assert_eq!(r.t, -10.0);
        assert_eq!((r.temperature, r.status), (Some(35), Some(30)));
        let mut buf = [0; 8];
        assert_eq!(r.encode(&R, &mut buf), Ok(8));
        assert_eq!(buf, bytes);
        let short = MitReply::decode(&bytes[..6], &R).unwrap();
        assert_eq!((short.temperature, short.status), (None, None));
        assert_eq!(short.encode(&R, &mut buf), Ok(6));
        assert_eq!(
            MitReply::decode(&bytes[..5], &R),
            Err(MitDecodeError::BadLength(5))
        );
    }

    #[test]
    fn ranges_validated() {
        assert!(MitRanges::new(12.5, 30.0, 500.0, 5.0, 10.0).is_some());
        assert!(MitRanges::new(0.0, 30.0, 500.0, 5.0, 10.0).is_none());
        assert!(MitRanges::new(12.5, f32::NAN, 500.0, 5.0, 10.0).is_none());
        assert!(MitRanges::new(12.5, 30.0, 500.0, f32::INFINITY, 10.0).is_none());
        assert!(MitRanges::new(f32::MAX, 30.0, 500.0, 5.0, 10.0).is_none());
    }

    #[test]
    fn huge_ranges_decode_finite() {
        // Found by fuzzing: u · span overflowed for spans near f32::MAX.
        let r = MitRanges::new(12.5, 6.2e-39, 1.0, 1.0, 1.4e38).unwrap();
        let reply = MitReply::decode(&[0x00, 0x80, 0x01, 0x00, 0x00, 0x48], &r).unwrap();
        assert!(reply.t.is_finite() && reply.p.is_finite() && reply.v.is_finite());
        let c = MitCommand::unpack(&[0xFF; 8], &r).unwrap();
        assert!((c.t - 1.4e38).abs() <= 1e32);
        assert!(c.pack(&r).is_ok());
    }

    #[test]
    fn damiao_commands_and_states() {
        for c in DamiaoCommand::ALL {
            assert_eq!(DamiaoCommand::of(&c.data()), Some(c));
        }
        assert_eq!(DamiaoCommand::Enable.data()[7], 0xFC);
        assert_eq!(DamiaoCommand::of(&[0xFF; 8]), None);
        assert_eq!(DamiaoCommand::of(&[0xFF; 7]), None);
        for n in 0..16u8 {
            let s = DamiaoState::of_nibble(n);
            assert_eq!(s.nibble(), n);
            assert_eq!(s.is_error(), n > 1, "{s}");
            assert_eq!(DamiaoState::of_byte0(n << 4 | 0x3), s);
        }
        assert_eq!(DamiaoState::of_byte0(0xB1), DamiaoState::MosOverTemperature);
    }

    #[test]
    fn emit_uses_the_motor_id() {
        let f = MitCommand::default()
            .emit(CobId::new(0x001).unwrap(), &R)
            .unwrap();
        assert_eq!(f.to_string(), "001#8000800000000800");
    }
}
