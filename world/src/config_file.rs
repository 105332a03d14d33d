//! The robot configuration as a TOML file, and its JSON view.
//!
//! The file mirrors [`RobotConfig`]: top-level timing, `[[bus]]` tables, and `[[group]]`
//! tables each with `[[group.joint]]` entries. Every value is checked by
//! [`RobotConfig::validate`] after loading; anything it refuses is an error naming the
//! joint, group or bus.

use seam_can_protocol::{MapEntry, MitModel, MitRanges, PdoLayout, PdoMapping};
use seam_controller::config::{
    BusConfig, Component, ConfigError, DelayMode, DriveKind, GroupConfig, JointConfig, MitJoint,
    Name, RobotConfig, Unit,
};
use seam_limiter::JointLimits;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The file's top level.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RobotFile {
    /// Servo rate, Hz.
    pub servo_hz: u32,
    /// Frame rate, Hz.
    pub frame_hz: u32,
    /// Frames per chunk.
    #[serde(rename = "H")]
    pub h: usize,
    /// Execution horizon.
    pub s: usize,
    /// Planned delay, frames.
    pub d_est: usize,
    /// `fixed` or `adaptive`.
    #[serde(default = "default_delay_mode")]
    pub delay_mode: String,
    /// Highest accepted bus load (fraction).
    #[serde(default = "default_load")]
    pub max_bus_load: f64,
    /// Upstream silence before a stop, ms.
    #[serde(default = "default_upstream_timeout")]
    pub upstream_timeout_ms: u32,
    /// Heartbeat silence before a fault, ms.
    #[serde(default = "default_heartbeat_timeout")]
    pub heartbeat_timeout_ms: u32,
    /// The drives' heartbeat producer time (0x1017), ms.
    #[serde(default = "default_drive_heartbeat")]
    pub drive_heartbeat_ms: u32,
    /// The master's CANopen node id (its heartbeat is 0x700 + id).
    #[serde(default = "default_master_node")]
    pub master_node: u8,
    /// The master's heartbeat period, ms.
    #[serde(default = "default_master_heartbeat")]
    pub master_heartbeat_ms: u32,
    /// Oldest acceptable chunk, ms.
    #[serde(default = "default_max_age")]
    pub max_chunk_age_ms: u32,
    /// Clock-sync tolerance for t_obs in the future, ms.
    #[serde(default = "default_future_tolerance")]
    pub future_tolerance_ms: u32,
    /// An MIT motor's reply silence before a fault, ms.
    #[serde(default = "default_reply_timeout")]
    pub reply_timeout_ms: u32,
    /// The buses.
    pub bus: Vec<BusFile>,
    /// The actuator groups.
    pub group: Vec<GroupFile>,
}

// Every default is the one of `RobotConfig::new`: one set of defaults.
fn default_delay_mode() -> String {
    delay_mode_name(RobotConfig::new().delay_mode).into()
}

/// `fn name() -> T` for each `name: T = field`: `RobotConfig::new()`'s value of `field`.
macro_rules! defaults_of_robot_config_new {
    ($($name:ident: $t:ty = $field:ident;)*) => {
        $(fn $name() -> $t {
            RobotConfig::new().$field
        })*
    };
}

defaults_of_robot_config_new! {
    default_load: f64 = max_bus_load;
    default_upstream_timeout: u32 = upstream_timeout_ms;
    default_heartbeat_timeout: u32 = heartbeat_timeout_ms;
    default_drive_heartbeat: u32 = drive_heartbeat_ms;
    default_master_node: u8 = master_node;
    default_master_heartbeat: u32 = master_heartbeat_ms;
    default_max_age: u32 = max_chunk_age_ms;
    default_future_tolerance: u32 = future_tolerance_ms;
    default_reply_timeout: u32 = reply_timeout_ms;
}

const fn delay_mode_name(m: DelayMode) -> &'static str {
    match m {
        DelayMode::Fixed => "fixed",
        DelayMode::Adaptive => "adaptive",
    }
}

/// A `[[bus]]` table.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BusFile {
    /// Interface name.
    pub name: String,
    /// Bit rate, bit/s (the nominal rate of a CAN FD bus).
    pub bitrate: u32,
    /// Data-phase bit rate of a CAN FD bus, bit/s; absent for classic CAN.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub data_bitrate: Option<u32>,
}

/// A `[[group]]` table.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct GroupFile {
    /// Group name.
    pub name: String,
    /// `arm`, `torso`, `head` or `gripper`.
    pub component: String,
    /// Name of the group's bus.
    pub bus: String,
    /// The joints.
    pub joint: Vec<JointFile>,
}

/// A `[[group.joint]]` table.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct JointFile {
    /// Joint name.
    pub name: String,
    /// `cia402` (the default) or `mit`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drive: Option<String>,
    /// CANopen node id, or the MIT motor's command id.
    pub node: u8,
    /// `rad`, `m` or `%`.
    pub unit: String,
    /// Encoder counts per unit (CiA 402 only, required there).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub counts_per_unit: Option<f64>,
    /// MIT: the id the motor replies on.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reply_id: Option<u16>,
    /// MIT: the motor model (`DM-J4310`, `DM-J4340`, `DM-J6006`, `DM-J8009`, or `custom`
    /// with `ranges`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<String>,
    /// MIT: the value ranges of a `custom` model.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ranges: Option<RangesFile>,
    /// MIT: stiffness kp, N·m/rad.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kp: Option<f64>,
    /// MIT: damping kd, N·m·s/rad.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kd: Option<f64>,
    /// MIT: feed-forward torque, N·m (0 when absent).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub torque_ff: Option<f64>,
    /// Lower position limit.
    pub min: f64,
    /// Upper position limit.
    pub max: f64,
    /// Velocity limit.
    pub vmax: f64,
    /// Acceleration limit.
    pub amax: f64,
    /// Jerk limit.
    pub jmax: f64,
    /// The drive's PDO layout; the default one (`PdoLayout::CSP`) when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pdo: Option<PdoFile>,
}

/// The `ranges` of an MIT joint with a custom model: p, v and τ over ±max, kp and kd over
/// 0..max.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RangesFile {
    /// Position, rad.
    pub p_max: f32,
    /// Velocity, rad/s.
    pub v_max: f32,
    /// Stiffness, N·m/rad.
    pub kp_max: f32,
    /// Damping, N·m·s/rad.
    pub kd_max: f32,
    /// Torque, N·m.
    pub t_max: f32,
}

impl JointFile {
    /// What drives the joint, from `drive` and the MIT fields.
    fn drive(&self) -> Result<DriveKind, LoadError> {
        let bad = |what: &str| LoadError::Value(format!("joint {}: {what}", self.name));
        let mit_fields = self.reply_id.is_some()
            || self.model.is_some()
            || self.ranges.is_some()
            || self.kp.is_some()
            || self.kd.is_some()
            || self.torque_ff.is_some();
        match self.drive.as_deref().unwrap_or("cia402") {
            "cia402" if mit_fields => Err(bad(
                "reply_id, model, ranges, kp, kd and torque_ff are for drive = \"mit\"",
            )),
            "cia402" => Ok(DriveKind::Cia402),
            "mit" => {
                let need = |x: Option<f64>, what: &str| {
                    x.map(|x| x as f32)
                        .ok_or_else(|| bad(&format!("an MIT joint needs {what}")))
                };
                let model = match (self.model.as_deref(), self.ranges) {
                    (Some("custom"), Some(r)) => MitModel::Custom(
                        MitRanges::new(r.p_max, r.v_max, r.kp_max, r.kd_max, r.t_max)
                            .ok_or_else(|| bad("every range must be positive and finite"))?,
                    ),
                    (Some("custom"), None) => return Err(bad("model \"custom\" needs ranges")),
                    (Some(name), None) => MitModel::named(name).ok_or_else(|| {
                        let known: Vec<_> = MitModel::NAMED.iter().map(|(n, _)| *n).collect();
                        bad(&format!(
                            "unknown model {name:?} (known: {}, or \"custom\" with ranges)",
                            known.join(", ")
                        ))
                    })?,
                    (Some(_), Some(_)) => return Err(bad("ranges are for model \"custom\"")),
                    (None, _) => return Err(bad("an MIT joint needs model")),
                };
                Ok(DriveKind::Mit(MitJoint {
                    model,
                    reply_id: self
                        .reply_id
                        .ok_or_else(|| bad("an MIT joint needs reply_id"))?,
                    kp: need(self.kp, "kp")?,
                    kd: need(self.kd, "kd")?,
                    torque: self.torque_ff.unwrap_or(0.0) as f32,
                }))
            }
            other => Err(bad(&format!(
                "drive {other:?} is neither \"cia402\" nor \"mit\""
            ))),
        }
    }
}

/// A `[group.joint.pdo]` table: the objects each PDO carries, in order, each written
/// `"0xIIII:SS/BITS"` (index, subindex, length in bits; `:SS` may be left out for 0). A PDO
/// left out keeps the default; an empty list leaves that PDO disabled.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PdoFile {
    /// RPDO1 (master to drive).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rpdo1: Option<Vec<String>>,
    /// TPDO1 (drive to master).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tpdo1: Option<Vec<String>>,
    /// TPDO2 (drive to master).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tpdo2: Option<Vec<String>>,
}

/// Parses `"0x6040:00/16"` or `"0x6040/16"`.
fn map_entry(text: &str) -> Option<MapEntry> {
    let (object, bits) = text.trim().split_once('/')?;
    let (index, sub) = object.split_once(':').unwrap_or((object, "0"));
    let hex = |t: &str| {
        let t = t.trim();
        let t = t
            .strip_prefix("0x")
            .or_else(|| t.strip_prefix("0X"))
            .unwrap_or(t);
        u32::from_str_radix(t, 16).ok()
    };
    Some(MapEntry::new(
        u16::try_from(hex(index)?).ok()?,
        u8::try_from(hex(sub)?).ok()?,
        bits.trim().parse().ok()?,
    ))
}

fn mapping(joint: &str, pdo: &str, entries: &[String]) -> Result<PdoMapping, LoadError> {
    let mut parsed = Vec::with_capacity(entries.len());
    for e in entries {
        parsed.push(map_entry(e).ok_or_else(|| {
            LoadError::Value(format!(
                "joint {joint}: {pdo} entry {e:?} is not \"0xIIII:SS/BITS\""
            ))
        })?);
    }
    PdoMapping::new(&parsed).map_err(|err| LoadError::Value(format!("joint {joint}: {pdo}: {err}")))
}

impl PdoFile {
    fn to_layout(&self, joint: &str) -> Result<PdoLayout, LoadError> {
        let mut layout = PdoLayout::CSP;
        for (pdo, entries, slot) in [
            ("rpdo1", &self.rpdo1, &mut layout.rpdo1),
            ("tpdo1", &self.tpdo1, &mut layout.tpdo1),
            ("tpdo2", &self.tpdo2, &mut layout.tpdo2),
        ] {
            if let Some(entries) = entries {
                *slot = mapping(joint, pdo, entries)?;
            }
        }
        Ok(layout)
    }

    fn from_layout(layout: &PdoLayout) -> Option<Self> {
        if *layout == PdoLayout::CSP {
            return None;
        }
        let list = |m: &PdoMapping| Some(m.entries().iter().map(ToString::to_string).collect());
        Some(PdoFile {
            rpdo1: list(&layout.rpdo1),
            tpdo1: list(&layout.tpdo1),
            tpdo2: list(&layout.tpdo2),
        })
    }
}

/// Why a configuration file could not be used.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// The file could not be read.
    #[error("cannot read configuration: {0}")]
    Io(std::io::Error),
    /// The file is not valid TOML of this shape.
    #[error("configuration is not valid: {0}")]
    Toml(toml::de::Error),
    /// A value is of the right type but not acceptable (names, units, table sizes).
    #[error("configuration is not valid: {0}")]
    Value(String),
    /// The configuration is refused.
    #[error("configuration refused: {0}")]
    Invalid(seam_controller::config::ConfigError),
}

fn name(s: &str) -> Result<Name, LoadError> {
    Name::new(s).ok_or_else(|| LoadError::Value(format!("name {s:?} is longer than 23 bytes")))
}

impl RobotFile {
    /// Parses TOML text.
    pub fn parse(text: &str) -> Result<Self, LoadError> {
        toml::from_str(text).map_err(LoadError::Toml)
    }

    /// Reads a file.
    pub fn read(path: &Path) -> Result<Self, LoadError> {
        let text = std::fs::read_to_string(path).map_err(LoadError::Io)?;
        Self::parse(&text)
    }

    /// Converts to a validated [`RobotConfig`].
    pub fn to_config(&self) -> Result<RobotConfig, LoadError> {
        let mut c = RobotConfig::new();
        c.servo_hz = self.servo_hz;
        c.frame_hz = self.frame_hz;
        c.h = self.h;
        c.s = self.s;
        c.d_est = self.d_est;
        c.delay_mode = match self.delay_mode.as_str() {
            "fixed" => DelayMode::Fixed,
            "adaptive" => DelayMode::Adaptive,
            other => {
                return Err(LoadError::Value(format!(
                    "delay_mode {other:?} is neither \"fixed\" nor \"adaptive\""
                )))
            }
        };
        c.max_bus_load = self.max_bus_load;
        c.upstream_timeout_ms = self.upstream_timeout_ms;
        c.heartbeat_timeout_ms = self.heartbeat_timeout_ms;
        c.drive_heartbeat_ms = self.drive_heartbeat_ms;
        c.master_node = self.master_node;
        c.master_heartbeat_ms = self.master_heartbeat_ms;
        c.max_chunk_age_ms = self.max_chunk_age_ms;
        c.future_tolerance_ms = self.future_tolerance_ms;
        c.reply_timeout_ms = self.reply_timeout_ms;
        for b in &self.bus {
            c.push_bus(BusConfig {
                name: name(&b.name)?,
                bitrate: b.bitrate,
                data_bitrate: b.data_bitrate.unwrap_or(0),
            })
            .map_err(|_| LoadError::Value("too many buses".into()))?;
        }
        for g in &self.group {
            let bus = self
                .bus
                .iter()
                .position(|b| b.name == g.bus)
                .ok_or_else(|| {
                    LoadError::Value(format!("group {}: unknown bus {:?}", g.name, g.bus))
                })?;
            let component = match g.component.as_str() {
                "arm" => Component::Arm,
                "torso" => Component::Torso,
                "head" => Component::Head,
                "gripper" => Component::Gripper,
                other => {
                    return Err(LoadError::Value(format!(
                        "group {}: unknown component {other:?}",
                        g.name
                    )))
                }
            };
            let mut group = GroupConfig::new(name(&g.name)?, component, bus as u8);
            for j in &g.joint {
                let unit = match j.unit.as_str() {
                    "rad" => Unit::Rad,
                    "m" => Unit::M,
                    "%" => Unit::Percent,
                    other => {
                        return Err(LoadError::Value(format!(
                            "joint {}: unknown unit {other:?}",
                            j.name
                        )))
                    }
                };
                let drive = j.drive()?;
                let counts_per_unit = match (drive, j.counts_per_unit) {
                    (DriveKind::Cia402, None) => {
                        return Err(LoadError::Value(format!(
                            "joint {}: a CiA 402 joint needs counts_per_unit",
                            j.name
                        )))
                    }
                    (DriveKind::Mit(_), Some(_)) => {
                        return Err(LoadError::Value(format!(
                            "joint {}: counts_per_unit is for CiA 402 drives (an MIT motor reports its unit)",
                            j.name
                        )))
                    }
                    (_, c) => c.unwrap_or(1.0),
                };
                if matches!(drive, DriveKind::Mit(_)) && j.pdo.is_some() {
                    return Err(LoadError::Value(format!(
                        "joint {}: pdo is for CiA 402 drives",
                        j.name
                    )));
                }
                group
                    .push(JointConfig {
                        name: name(&j.name)?,
                        node: j.node,
                        unit,
                        counts_per_unit,
                        drive,
                        limits: JointLimits {
                            min: j.min,
                            max: j.max,
                            vmax: j.vmax,
                            amax: j.amax,
                            jmax: j.jmax,
                        },
                        pdo: match &j.pdo {
                            Some(p) => p.to_layout(&j.name)?,
                            None => PdoLayout::CSP,
                        },
                    })
                    .map_err(|_| LoadError::Value(format!("group {}: too many joints", g.name)))?;
            }
            c.push_group(group)
                .map_err(|_| LoadError::Value("too many groups".into()))?;
        }
        match c.validate() {
            Err(e @ ConfigError::BusOverloaded { bus, .. }) => {
                let index = c.buses().iter().position(|b| b.name == bus).unwrap_or(0);
                let hint = fastest_servo_hz(&c, index).map_or_else(
                    || "no servo rate fits it: move drives to another bus".to_string(),
                    |hz| format!("the fastest servo rate that fits it is {hz} Hz"),
                );
                Err(LoadError::Value(format!("{e}; {hint}")))
            }
            Err(e) => Err(LoadError::Invalid(e)),
            Ok(()) => Ok(c),
        }
    }

    /// The file form of a configuration.
    #[must_use]
    pub fn from_config(c: &RobotConfig) -> Self {
        let buses = c.buses();
        RobotFile {
            servo_hz: c.servo_hz,
            frame_hz: c.frame_hz,
            h: c.h,
            s: c.s,
            d_est: c.d_est,
            delay_mode: delay_mode_name(c.delay_mode).into(),
            max_bus_load: c.max_bus_load,
            upstream_timeout_ms: c.upstream_timeout_ms,
            heartbeat_timeout_ms: c.heartbeat_timeout_ms,
            drive_heartbeat_ms: c.drive_heartbeat_ms,
            master_node: c.master_node,
            master_heartbeat_ms: c.master_heartbeat_ms,
            max_chunk_age_ms: c.max_chunk_age_ms,
            future_tolerance_ms: c.future_tolerance_ms,
            reply_timeout_ms: c.reply_timeout_ms,
            bus: buses
                .iter()
                .map(|b| BusFile {
                    name: b.name.to_string(),
                    bitrate: b.bitrate,
                    data_bitrate: b.is_fd().then_some(b.data_bitrate),
                })
                .collect(),
            group: c
                .groups()
                .iter()
                .map(|g| GroupFile {
                    name: g.name.to_string(),
                    component: g.component.as_str().into(),
                    bus: buses
                        .get(usize::from(g.bus))
                        .map(|b| b.name.to_string())
                        .unwrap_or_default(),
                    joint: g.joints().iter().map(JointFile::of).collect(),
                })
                .collect(),
        }
    }
}

/// `x` as the f64 its shortest decimal form names (`0.1f32` is `0.1`, not
/// `0.10000000149011612`), so a file written back reads as it was written.
fn shortest(x: f32) -> f64 {
    x.to_string().parse().unwrap_or(f64::from(x))
}

impl JointFile {
    /// The file form of a joint.
    fn of(j: &JointConfig) -> Self {
        let mit = j.mit();
        let ranges = mit.map(|m| m.model.ranges());
        JointFile {
            name: j.name.to_string(),
            drive: mit.map(|_| "mit".into()),
            node: j.node,
            unit: j.unit.symbol().into(),
            counts_per_unit: mit.is_none().then_some(j.counts_per_unit),
            reply_id: mit.map(|m| m.reply_id),
            model: mit.map(|m| m.model.name().into()),
            ranges: match (mit.map(|m| m.model), ranges) {
                (Some(MitModel::Custom(_)), Some(r)) => Some(RangesFile {
                    p_max: r.p_max(),
                    v_max: r.v_max(),
                    kp_max: r.kp_max(),
                    kd_max: r.kd_max(),
                    t_max: r.t_max(),
                }),
                _ => None,
            },
            kp: mit.map(|m| shortest(m.kp)),
            kd: mit.map(|m| shortest(m.kd)),
            torque_ff: mit.map(|m| shortest(m.torque)).filter(|t| *t != 0.0),
            min: j.limits.min,
            max: j.limits.max,
            vmax: j.limits.vmax,
            amax: j.limits.amax,
            jmax: j.limits.jmax,
            pdo: if mit.is_some() {
                None
            } else {
                PdoFile::from_layout(&j.pdo)
            },
        }
    }
}

/// What `seam config show` prints: the configuration as JSON, or as TOML followed by the
/// load of every bus ([`load_summary`]).
///
/// # Errors
/// Serialisation failed (the message says why).
pub fn show(c: &RobotConfig, json: bool) -> Result<String, String> {
    if json {
        serde_json::to_string_pretty(&to_json(c))
            .map(|t| t + "\n")
            .map_err(|e| e.to_string())
    } else {
        toml::to_string(&RobotFile::from_config(c))
            .map(|t| format!("{t}\n{}", load_summary(c)))
            .map_err(|e| e.to_string())
    }
}

/// The worst-case load of every bus, one line each, as `seam config show` prints it under
/// the configuration: the protocol, the bit rates, the frames and bits of one servo cycle,
/// the time they take and the fraction of the period, with the fastest servo rate that
/// keeps the bus within `max_bus_load`.
#[must_use]
pub fn load_summary(c: &RobotConfig) -> String {
    let mut out = format!(
        "# worst-case bus load per servo cycle at {} Hz (allowed {:.0} %):\n",
        c.servo_hz,
        c.max_bus_load * 100.0
    );
    for (i, b) in c.buses().iter().enumerate() {
        let nodes = c.joints().filter(|j| usize::from(j.group.bus) == i).count();
        let (protocol, what) = if c.is_mit_bus(i) {
            ("MIT", "motors")
        } else {
            ("CiA 402", "drives")
        };
        let rates = if b.is_fd() {
            format!(
                "CAN FD {}/{} kbit/s",
                b.bitrate / 1000,
                b.data_bitrate / 1000
            )
        } else {
            format!("CAN {} kbit/s", b.bitrate / 1000)
        };
        let line = match c.bus_load(i) {
            Some(l) => format!(
                "{} frames, {} bits ({} at the data rate), {:.1} of {} µs: {:.1} %; fastest servo rate within {:.0} %: {}",
                l.frames_per_cycle,
                l.bits_per_cycle,
                l.data_bits_per_cycle,
                l.busy_us_per_cycle,
                c.servo_period_us(),
                l.fraction * 100.0,
                c.max_bus_load * 100.0,
                fastest_servo_hz(c, i).map_or("none".into(), |hz| format!("{hz} Hz")),
            ),
            None => "load unknown (zero rates)".into(),
        };
        out += &format!(
            "#   {}: {protocol}, {rates}, {nodes} {what}: {line}\n",
            b.name
        );
    }
    out
}

/// The fastest servo rate the configuration accepts (a multiple of the frame rate, a whole
/// number of µs per period that a drive's interpolation period can state) at which bus
/// `index` stays within `max_bus_load`, up to 10 kHz.
#[must_use]
pub fn fastest_servo_hz(c: &RobotConfig, index: usize) -> Option<u32> {
    let mut probe = *c;
    (1..=10_000u32)
        .rev()
        .filter(|hz| {
            hz % c.frame_hz.max(1) == 0
                && 1_000_000 % hz == 0
                && seam_can_protocol::sdo::interpolation_period_for(1_000_000 / hz).is_some()
        })
        .find(|&hz| {
            probe.servo_hz = hz;
            probe
                .bus_load(index)
                .is_some_and(|l| l.fraction <= c.max_bus_load)
        })
}

/// Loads `path`, or the default robot when `None`.
pub fn load(path: Option<&Path>) -> Result<RobotConfig, LoadError> {
    match path {
        Some(p) => RobotFile::read(p)?.to_config(),
        None => Ok(RobotConfig::bimanual()),
    }
}

/// The resolved configuration as JSON: each DoF an object, the timing, and per-bus load.
#[must_use]
pub fn to_json(c: &RobotConfig) -> serde_json::Value {
    let buses = c.buses();
    let dofs: Vec<_> = c
        .joints()
        .map(|j| {
            let bus = buses.get(usize::from(j.group.bus));
            serde_json::json!({
                "index": j.index,
                "name": j.joint.name.as_str(),
                "group": j.group.name.as_str(),
                "component": j.group.component.as_str(),
                "bus": bus.map(|b| b.name.as_str()).unwrap_or(""),
                "node": j.joint.node,
                "drive": if j.joint.mit().is_some() { "mit" } else { "cia402" },
                "model": j.joint.mit().map(|m| m.model.name()),
                "reply_id": j.joint.mit().map(|m| m.reply_id),
                "kp": j.joint.mit().map(|m| m.kp),
                "kd": j.joint.mit().map(|m| m.kd),
                "ranges": j.joint.mit().map(|m| {
                    let r = m.model.ranges();
                    serde_json::json!({
                        "p_max": r.p_max(), "v_max": r.v_max(), "kp_max": r.kp_max(),
                        "kd_max": r.kd_max(), "t_max": r.t_max(),
                    })
                }),
                "unit": j.joint.unit.symbol(),
                "counts_per_unit": j.joint.counts_per_unit,
                "min": j.joint.limits.min,
                "max": j.joint.limits.max,
                "vmax": j.joint.limits.vmax,
                "amax": j.joint.limits.amax,
                "jmax": j.joint.limits.jmax,
            })
        })
        .collect();
    let loads: Vec<_> = buses
        .iter()
        .enumerate()
        .map(|(i, b)| {
            let load = c.bus_load(i);
            serde_json::json!({
                "name": b.name.as_str(),
                "bitrate": b.bitrate,
                "data_bitrate": b.is_fd().then_some(b.data_bitrate),
                "protocol": if c.is_mit_bus(i) { "mit" } else { "cia402" },
                "nodes": c.joints().filter(|j| usize::from(j.group.bus) == i).count(),
                "bits_per_cycle": load.map(|l| l.bits_per_cycle),
                "data_bits_per_cycle": load.map(|l| l.data_bits_per_cycle),
                "busy_us_per_cycle": load.map(|l| l.busy_us_per_cycle),
                "frames_per_cycle": load.map(|l| l.frames_per_cycle),
                "load": load.map(|l| l.fraction),
            })
        })
        .collect();
    serde_json::json!({
        "servo_hz": c.servo_hz,
        "frame_hz": c.frame_hz,
        "H": c.h,
        "s": c.s,
        "d_est": c.d_est,
        "delay_mode": match c.delay_mode { DelayMode::Fixed => "fixed", DelayMode::Adaptive => "adaptive" },
        "dof": dofs.len(),
        "max_bus_load": c.max_bus_load,
        "dofs": dofs,
        "buses": loads,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_file_is_the_default_robot() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/bimanual.toml");
        let c = load(Some(&path)).unwrap();
        assert_eq!(c, RobotConfig::bimanual());
    }

    #[test]
    fn round_trip_through_toml() {
        let f = RobotFile::from_config(&RobotConfig::bimanual());
        let text = toml::to_string(&f).unwrap();
        assert_eq!(RobotFile::parse(&text).unwrap(), f);
        assert_eq!(f.to_config().unwrap(), RobotConfig::bimanual());
    }

    fn refused(edit: impl Fn(&mut RobotFile)) -> String {
        let mut f = RobotFile::from_config(&RobotConfig::bimanual());
        edit(&mut f);
        f.to_config().unwrap_err().to_string()
    }

    #[test]
    fn invalid_configurations_are_refused_with_a_clear_message() {
        let m = refused(|f| f.group[0].joint[2].vmax = 0.0);
        assert!(m.contains("arm_left_3") && m.contains("vmax"), "{m}");
        let m = refused(|f| f.h = 12);
        assert!(m.contains("H = 12"), "{m}");
        let m = refused(|f| f.group[1].joint[1].node = 1);
        assert!(m.contains("can1") && m.contains("node id 1"), "{m}");
        let m = refused(|f| f.servo_hz = 500);
        assert!(m.contains("can0") && m.contains("load"), "{m}");
        let m = refused(|f| f.group[0].bus = "can9".into());
        assert!(m.contains("can9"), "{m}");
        let m = refused(|f| f.group[2].joint[0].min = f64::NAN);
        assert!(m.contains("torso_lift"), "{m}");
        assert!(RobotFile::parse("servo_hz = 250\nbogus = 1").is_err());
        let m = refused(|f| f.master_node = 3);
        assert!(m.contains("master_node 3"), "{m}");
        let m = refused(|f| f.drive_heartbeat_ms = 350);
        assert!(m.contains("heartbeat"), "{m}");
        let pdo = |rpdo1: &[&str]| {
            Some(PdoFile {
                rpdo1: Some(rpdo1.iter().map(ToString::to_string).collect()),
                tpdo1: None,
                tpdo2: None,
            })
        };
        let m = refused(|f| f.group[0].joint[1].pdo = pdo(&["0x6040/16"]));
        assert!(
            m.contains("arm_left_2") && m.contains("0x607A is in no PDO"),
            "{m}"
        );
        let m = refused(|f| f.group[0].joint[1].pdo = pdo(&["0x6040/16", "607A:00/20"]));
        assert!(
            m.contains("arm_left_2") && m.contains("8, 16 or 32 bits"),
            "{m}"
        );
        let m = refused(|f| f.group[0].joint[1].pdo = pdo(&["controlword"]));
        assert!(m.contains("\"0xIIII:SS/BITS\""), "{m}");
    }

    #[test]
    fn a_joint_gives_its_own_pdo_layout() {
        let text = std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/single-arm.toml"),
        )
        .unwrap();
        let text = text.replacen(
            "[[group.joint]]",
            "[[group.joint]]\npdo.tpdo1 = [\"0x6041/16\", \"0x6061:00/8\"]\npdo.tpdo2 = [\"0x6064/32\", \"0x606C/32\"]",
            1,
        );
        let c = RobotFile::parse(&text).unwrap().to_config().unwrap();
        let first = c.joints().next().unwrap().joint.pdo;
        assert_eq!(
            first.tpdo1,
            PdoMapping::new(&[MapEntry::STATUSWORD, MapEntry::MODE_DISPLAY]).unwrap()
        );
        assert_eq!(first.rpdo1, PdoLayout::CSP.rpdo1, "left out: the default");
        assert_eq!(c.joints().nth(1).unwrap().joint.pdo, PdoLayout::CSP);
        // The file form keeps it, and only where it is not the default.
        let f = RobotFile::from_config(&c);
        assert!(f.group[0].joint[0].pdo.is_some() && f.group[0].joint[1].pdo.is_none());
        assert_eq!(f.to_config().unwrap(), c);
    }

    #[test]
    fn json_has_the_documented_fields() {
        let v = to_json(&RobotConfig::bimanual());
        assert_eq!(v["dof"], 20);
        assert_eq!(v["H"], 24);
        let d = &v["dofs"][14];
        for k in [
            "name",
            "group",
            "bus",
            "node",
            "counts_per_unit",
            "min",
            "max",
            "vmax",
            "amax",
            "jmax",
        ] {
            assert!(!d[k].is_null(), "{k}");
        }
        assert_eq!(d["name"], "torso_lift");
        assert_eq!(v["buses"].as_array().unwrap().len(), 3);
        let load = v["buses"][0]["load"].as_f64().unwrap();
        assert!(load > 0.4 && load < 0.7, "{load}");
    }
}
