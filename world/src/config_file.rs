//! The robot configuration as a TOML file, and its JSON view.
//!
//! The file mirrors [`RobotConfig`]: top-level timing, `[[bus]]` tables, and `[[group]]`
//! tables each with `[[group.joint]]` entries. Every value is checked by
//! [`RobotConfig::validate`] after loading; anything it refuses is an error naming the
//! joint, group or bus.

use seam_can_protocol::{MapEntry, PdoLayout, PdoMapping};
use seam_controller::config::{
    BusConfig, Component, DelayMode, GroupConfig, JointConfig, Name, RobotConfig, Unit,
};
use seam_limiter::JointLimits;
use serde::{Deserialize, Serialize};
use std::fmt;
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
    /// The buses.
    pub bus: Vec<BusFile>,
    /// The actuator groups.
    pub group: Vec<GroupFile>,
}

// Every default is the one of `RobotConfig::new`: one set of defaults.
fn default_delay_mode() -> String {
    delay_mode_name(RobotConfig::new().delay_mode).into()
}
fn default_load() -> f64 {
    RobotConfig::new().max_bus_load
}
fn default_upstream_timeout() -> u32 {
    RobotConfig::new().upstream_timeout_ms
}
fn default_heartbeat_timeout() -> u32 {
    RobotConfig::new().heartbeat_timeout_ms
}
fn default_drive_heartbeat() -> u32 {
    RobotConfig::new().drive_heartbeat_ms
}
fn default_master_node() -> u8 {
    RobotConfig::new().master_node
}
fn default_master_heartbeat() -> u32 {
    RobotConfig::new().master_heartbeat_ms
}
fn default_max_age() -> u32 {
    RobotConfig::new().max_chunk_age_ms
}
fn default_future_tolerance() -> u32 {
    RobotConfig::new().future_tolerance_ms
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
    /// Bit rate, bit/s.
    pub bitrate: u32,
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
    /// CANopen node id.
    pub node: u8,
    /// `rad`, `m` or `%`.
    pub unit: String,
    /// Encoder counts per unit.
    pub counts_per_unit: f64,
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
#[derive(Debug)]
pub enum LoadError {
    /// The file could not be read.
    Io(std::io::Error),
    /// The file is not valid TOML of this shape.
    Toml(toml::de::Error),
    /// A value is of the right type but not acceptable (names, units, table sizes).
    Value(String),
    /// The configuration is refused.
    Invalid(seam_controller::config::ConfigError),
}

impl fmt::Display for LoadError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LoadError::Io(e) => write!(f, "cannot read configuration: {e}"),
            LoadError::Toml(e) => write!(f, "configuration is not valid: {e}"),
            LoadError::Value(s) => write!(f, "configuration is not valid: {s}"),
            LoadError::Invalid(e) => write!(f, "configuration refused: {e}"),
        }
    }
}

impl std::error::Error for LoadError {}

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
        for b in &self.bus {
            c.push_bus(BusConfig {
                name: name(&b.name)?,
                bitrate: b.bitrate,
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
                group
                    .push(JointConfig {
                        name: name(&j.name)?,
                        node: j.node,
                        unit,
                        counts_per_unit: j.counts_per_unit,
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
        c.validate().map_err(LoadError::Invalid)?;
        Ok(c)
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
            bus: buses
                .iter()
                .map(|b| BusFile {
                    name: b.name.to_string(),
                    bitrate: b.bitrate,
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
                    joint: g
                        .joints()
                        .iter()
                        .map(|j| JointFile {
                            name: j.name.to_string(),
                            node: j.node,
                            unit: j.unit.symbol().into(),
                            counts_per_unit: j.counts_per_unit,
                            min: j.limits.min,
                            max: j.limits.max,
                            vmax: j.limits.vmax,
                            amax: j.limits.amax,
                            jmax: j.limits.jmax,
                            pdo: PdoFile::from_layout(&j.pdo),
                        })
                        .collect(),
                })
                .collect(),
        }
    }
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
                "nodes": c.joints().filter(|j| usize::from(j.group.bus) == i).count(),
                "bits_per_cycle": load.map(|l| l.bits_per_cycle),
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
