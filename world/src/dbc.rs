//! A DBC database for a configuration's frames, so cantools (or any DBC tool) decodes what
//! a run puts on a bus: `seam config dbc`.
//!
//! CiA 402 drives: their PDO layouts; for the default layout on nodes 1–8 it is
//! `can-protocol/cia402_csp.dbc`'s messages (a test holds them equal).
//!
//! MIT-mode motors (Damiao DM-J, see `can-protocol/src/mit.rs`): per motor a command message
//! on its command id and a reply message on its reply id, big-endian (Motorola) bit fields
//! whose factor and offset give the physical value the codec decodes. The Damiao special
//! commands (enable, disable, set zero, clear error) share the command id: a comment says
//! that a frame of seven `FF` bytes and a code is one of those, not an MIT command. On a
//! CAN FD bus the MIT messages carry `VFrameFormat` = `StandardCAN_FD` (cantools reads it as
//! `is_fd`). `can-protocol/damiao_mit.dbc` is the OpenArm's bus can0
//! (`configs/openarm.toml`; a test holds it equal).

use std::collections::BTreeMap;
use std::fmt::Write as _;

use seam_can_protocol::{
    object, DamiaoCommand, DamiaoState, MapEntry, MitRanges, PdoLayout, PdoMapping,
};
use seam_controller::config::RobotConfig;

/// The signal name and unit of a mapped object: its name for the objects the master
/// knows (at subindex 0), `ObjIIIIsubSS` for any other.
fn signal(e: &MapEntry) -> (String, &'static str) {
    let known = match (e.index, e.subindex) {
        (object::CONTROLWORD, 0) => Some(("Controlword", "")),
        (object::TARGET_POSITION, 0) => Some(("TargetPosition", "counts")),
        (object::TORQUE_OFFSET, 0) => Some(("TorqueOffset", "")),
        (object::STATUSWORD, 0) => Some(("Statusword", "")),
        (object::POSITION_ACTUAL, 0) => Some(("PositionActual", "counts")),
        (object::VELOCITY_ACTUAL, 0) => Some(("VelocityActual", "counts/s")),
        (object::MODES_OF_OPERATION_DISPLAY, 0) => Some(("ModeDisplay", "")),
        _ => None,
    };
    match known {
        Some((name, unit)) => (name.to_string(), unit),
        None => (format!("Obj{:04X}sub{:02X}", e.index, e.subindex), ""),
    }
}

/// The signed objects among those (CiA 402 types INTEGER8/16/32); any other is unsigned.
fn signed(e: &MapEntry) -> bool {
    e.subindex == 0
        && matches!(
            e.index,
            object::TARGET_POSITION
                | object::POSITION_ACTUAL
                | object::VELOCITY_ACTUAL
                | object::TORQUE_OFFSET
                | object::MODES_OF_OPERATION_DISPLAY
        )
}

fn message(s: &mut String, id: u16, name: &str, sender: &str, receiver: &str, m: &PdoMapping) {
    let _ = writeln!(s, "BO_ {id} {name}: {} {sender}", m.byte_len());
    let mut at = 0;
    for e in m.entries() {
        let (sig, unit) = signal(e);
        let bits = u32::from(e.bits);
        let (sign, lo, hi) = if signed(e) {
            let half = 1i64 << (bits - 1);
            ('-', -half, half - 1)
        } else {
            ('+', 0, (1i64 << bits) - 1)
        };
        let _ = writeln!(
            s,
            " SG_ {sig} : {at}|{bits}@1{sign} (1,0) [{lo}|{hi}] \"{unit}\" {receiver}"
        );
        at += bits;
    }
    s.push('\n');
}

/// The [lo, hi] a field maps onto, for a motor's ranges.
type Range = fn(&MitRanges) -> (f32, f32);

/// A field of an MIT frame: its signal name, the DBC start bit of a big-endian (Motorola)
/// signal, which is the position of its most significant bit (byte · 8 + bit in the byte,
/// bit 7 the byte's most significant), its width, and its range and unit (`None`: a raw
/// unsigned integer).
struct MitSignal {
    name: &'static str,
    msb: u32,
    bits: u32,
    range: Option<Range>,
    unit: &'static str,
}

fn symmetric(x: f32) -> (f32, f32) {
    (-x, x)
}

/// The command, as `MitCommand::pack` lays it out: p 16 bits in bytes 0–1, v 12 in byte 2
/// and the high nibble of byte 3, kp 12 in the low nibble of byte 3 and byte 4, kd 12 in
/// byte 5 and the high nibble of byte 6, τ 12 in the low nibble of byte 6 and byte 7.
const MIT_COMMAND: [MitSignal; 5] = [
    MitSignal {
        name: "Position",
        msb: 7,
        bits: 16,
        range: Some(|r| symmetric(r.p_max())),
        unit: "rad",
    },
    MitSignal {
        name: "Velocity",
        msb: 23,
        bits: 12,
        range: Some(|r| symmetric(r.v_max())),
        unit: "rad/s",
    },
    MitSignal {
        name: "Kp",
        msb: 27,
        bits: 12,
        range: Some(|r| (0.0, r.kp_max())),
        unit: "Nm/rad",
    },
    MitSignal {
        name: "Kd",
        msb: 47,
        bits: 12,
        range: Some(|r| (0.0, r.kd_max())),
        unit: "Nm.s/rad",
    },
    MitSignal {
        name: "Torque",
        msb: 51,
        bits: 12,
        range: Some(|r| symmetric(r.t_max())),
        unit: "Nm",
    },
];

/// The reply, as `MitReply::encode` lays it out: byte 0 the state (high nibble) and the
/// command id's low nibble, p 16 bits in bytes 1–2, v 12 in byte 3 and the high nibble of
/// byte 4, τ 12 in the low nibble of byte 4 and byte 5, byte 6 MOSFET °C, byte 7 rotor °C.
const MIT_REPLY: [MitSignal; 7] = [
    MitSignal {
        name: "MotorId",
        msb: 3,
        bits: 4,
        range: None,
        unit: "",
    },
    MitSignal {
        name: "State",
        msb: 7,
        bits: 4,
        range: None,
        unit: "",
    },
    MitSignal {
        name: "Position",
        msb: 15,
        bits: 16,
        range: Some(|r| symmetric(r.p_max())),
        unit: "rad",
    },
    MitSignal {
        name: "Velocity",
        msb: 31,
        bits: 12,
        range: Some(|r| symmetric(r.v_max())),
        unit: "rad/s",
    },
    MitSignal {
        name: "Torque",
        msb: 35,
        bits: 12,
        range: Some(|r| symmetric(r.t_max())),
        unit: "Nm",
    },
    MitSignal {
        name: "MosTemperature",
        msb: 55,
        bits: 8,
        range: None,
        unit: "degC",
    },
    MitSignal {
        name: "RotorTemperature",
        msb: 63,
        bits: 8,
        range: None,
        unit: "degC",
    },
];

fn mit_message(
    s: &mut String,
    id: u16,
    name: &str,
    sender: &str,
    receiver: &str,
    signals: &[MitSignal],
    r: &MitRanges,
) {
    let _ = writeln!(s, "BO_ {id} {name}: 8 {sender}");
    for sig in signals {
        let (msb, bits, unit) = (sig.msb, sig.bits, sig.unit);
        let top = (1u32 << bits) - 1;
        // The codec's mapping, u = round((x − lo)/(hi − lo) · top): x = u · (hi − lo)/top + lo.
        let (factor, lo, hi) = match sig.range {
            Some(range) => {
                let (lo, hi) = range(r);
                let (lo, hi) = (f64::from(lo), f64::from(hi));
                ((hi - lo) / f64::from(top), lo, hi)
            }
            None => (1.0, 0.0, f64::from(top)),
        };
        let _ = writeln!(
            s,
            " SG_ {} : {msb}|{bits}@0+ ({factor},{lo}) [{lo}|{hi}] \"{unit}\" {receiver}",
            sig.name
        );
    }
    s.push('\n');
}

/// One MIT motor as the DBC describes it (one command id on the buses considered).
struct Motor {
    /// The id it replies on.
    reply_id: u16,
    /// Its model's value ranges.
    ranges: MitRanges,
    /// Its model's name.
    model: &'static str,
    /// Its frames are CAN FD frames (its bus is an FD bus).
    fd: bool,
    /// "joint (bus)" of every joint on this command id.
    joints: Vec<String>,
}

/// The frame ids in use and what each is, to refuse a DBC that gives one id two meanings.
#[derive(Default)]
struct Ids(BTreeMap<u16, String>);

impl Ids {
    fn claim(&mut self, id: u16, what: String) -> Result<(), String> {
        if let Some(other) = self.0.get(&id) {
            return Err(format!(
                "frame id 0x{id:03X} is both {other} and {what}: give --bus"
            ));
        }
        self.0.insert(id, what);
        Ok(())
    }
}

/// `x` as a DBC number: integers without a fraction, others as Rust prints them (the
/// shortest text that reads back to the same `f64`).
fn num(x: f32) -> String {
    format!("{}", f64::from(x))
}

/// The `VFrameFormat` choices as Vector defines them (cantools reads index 14,
/// `StandardCAN_FD`, as `is_fd`).
const VFRAMEFORMAT: &str = "\"StandardCAN\",\"ExtendedCAN\",\"reserved\",\"J1939PG\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"reserved\",\"StandardCAN_FD\",\"ExtendedCAN_FD\"";
/// The index of `StandardCAN_FD` among them.
const STANDARD_CAN_FD: u8 = 14;

/// The DBC text for `config`'s drives and motors, or why one DBC cannot describe them (one
/// DBC describes one bus; give `bus` then).
///
/// # Errors
///
/// A node id has two PDO layouts, or a command id two different motors, across the buses
/// considered; one frame id has two meanings; or `bus` names no bus.
pub fn text(config: &RobotConfig, bus: Option<&str>) -> Result<String, String> {
    let wanted = match bus {
        Some(name) => Some(
            config
                .buses()
                .iter()
                .position(|b| b.name.as_str() == name)
                .ok_or_else(|| format!("no bus named {name:?}"))?,
        ),
        None => None,
    };
    let mut nodes: BTreeMap<u8, PdoLayout> = BTreeMap::new();
    let mut motors: BTreeMap<u8, Motor> = BTreeMap::new();
    for j in config.joints() {
        if wanted.is_some_and(|w| usize::from(j.group.bus) != w) {
            continue;
        }
        let n = j.joint.node;
        let Some(m) = j.joint.mit() else {
            if let Some(other) = nodes.insert(n, j.joint.pdo) {
                if other != j.joint.pdo {
                    return Err(format!(
                        "node {n} has two PDO layouts on different buses: give --bus"
                    ));
                }
            }
            continue;
        };
        let b = config.buses().get(usize::from(j.group.bus));
        let here = format!("{} ({})", j.joint.name, b.map_or("?", |b| b.name.as_str()));
        let motor = Motor {
            reply_id: m.reply_id,
            ranges: m.model.ranges(),
            model: m.model.name(),
            fd: b.is_some_and(|b| b.is_fd()),
            joints: vec![here],
        };
        match motors.get_mut(&n) {
            Some(o) => {
                if (o.reply_id, o.ranges, o.fd) != (motor.reply_id, motor.ranges, motor.fd) {
                    return Err(format!(
                        "MIT command id 0x{n:02X} is two different motors ({} and {}: reply id, model ranges or CAN FD differ): give --bus",
                        o.joints.join(", "),
                        motor.joints.join(", ")
                    ));
                }
                o.joints.extend(motor.joints);
            }
            None => {
                motors.insert(n, motor);
            }
        }
    }
    let mut ids = Ids::default();
    if !nodes.is_empty() {
        ids.claim(0x080, "SYNC".into())?;
    }
    for (&n, layout) in &nodes {
        let n16 = u16::from(n);
        ids.claim(0x200 + n16, format!("RPDO1 of node {n}"))?;
        for (base, pdo, m) in [
            (0x180, "TPDO1", &layout.tpdo1),
            (0x280, "TPDO2", &layout.tpdo2),
        ] {
            if !m.is_empty() {
                ids.claim(base + n16, format!("{pdo} of node {n}"))?;
            }
        }
    }
    for (&n, m) in &motors {
        ids.claim(
            u16::from(n),
            format!("the MIT command of {}", m.joints.join(", ")),
        )?;
        ids.claim(
            m.reply_id,
            format!("the MIT reply of {}", m.joints.join(", ")),
        )?;
    }

    let mut s = String::from("VERSION \"\"\n\nNS_ :\n    CM_\n    BA_DEF_\n    BA_\n    VAL_\n    BA_DEF_DEF_\n\nBS_:\n\n");
    let names: Vec<String> = nodes
        .keys()
        .map(|n| format!("Node{n}"))
        .chain(motors.keys().map(|n| format!("Motor{n}")))
        .collect();
    let _ = writeln!(s, "BU_: Master {}\n", names.join(" "));
    if !nodes.is_empty() {
        s.push_str("BO_ 128 SYNC: 0 Master\n\n");
    }
    for (&n, layout) in &nodes {
        let node = format!("Node{n}");
        let n = u16::from(n);
        message(
            &mut s,
            0x200 + n,
            &format!("RPDO1_{node}"),
            "Master",
            &node,
            &layout.rpdo1,
        );
        for (base, pdo, m) in [
            (0x180, "TPDO1", &layout.tpdo1),
            (0x280, "TPDO2", &layout.tpdo2),
        ] {
            if !m.is_empty() {
                message(
                    &mut s,
                    base + n,
                    &format!("{pdo}_{node}"),
                    &node,
                    "Master",
                    m,
                );
            }
        }
    }
    for (&n, m) in &motors {
        let motor = format!("Motor{n}");
        let r = &m.ranges;
        let id = u16::from(n);
        mit_message(
            &mut s,
            id,
            &format!("MitCommand_{motor}"),
            "Master",
            &motor,
            &MIT_COMMAND,
            r,
        );
        mit_message(
            &mut s,
            m.reply_id,
            &format!("MitReply_{motor}"),
            &motor,
            "Master",
            &MIT_REPLY,
            r,
        );
    }
    let on_bus = bus.map(|b| format!(", bus {b}")).unwrap_or_default();
    let cia = format!(
        "seam CiA 402 cyclic synchronous position (CSP), the PDO layouts of a configuration{on_bus}: RPDO1 = 0x200+node, TPDO1 = 0x180+node, TPDO2 = 0x280+node, SYNC = 0x080 without counter; generated by seam config dbc."
    );
    let specials: Vec<String> = DamiaoCommand::ALL
        .iter()
        .map(|c| format!("{:02X} {c:?}", c.code()))
        .collect();
    let special = format!(
        "A frame to the command id whose first seven bytes are FF is a Damiao special command, not an MIT command (last byte {})",
        specials.join(", ")
    );
    let mit = format!(
        "seam MIT mode (Damiao DM-J), the motors of a configuration{on_bus}: MitCommand on the command id, 8 bytes big-endian bit-packed (Position 16 bits, Velocity 12, Kp 12, Kd 12, Torque 12, each linear over the model's range); MitReply on the reply id (byte 0 State << 4 | command id & 0xF, Position 16, Velocity 12, Torque 12, MOSFET and rotor degC). {special}. On a CAN FD bus every MIT frame is a CAN FD frame with bit-rate switch. Generated by seam config dbc."
    );
    let comment = match (nodes.is_empty(), motors.is_empty()) {
        (_, true) => cia,
        (true, false) => mit,
        (false, false) => format!("{cia} {mit}"),
    };
    let _ = writeln!(s, "\nCM_ \"{comment}\";");
    if motors.is_empty() {
        return Ok(s);
    }
    for (&n, m) in &motors {
        let r = &m.ranges;
        let ranges = format!(
            "{}: Position +-{} rad, Velocity +-{} rad/s, Kp 0..{}, Kd 0..{}, Torque +-{} Nm",
            m.model,
            num(r.p_max()),
            num(r.v_max()),
            num(r.kp_max()),
            num(r.kd_max()),
            num(r.t_max())
        );
        let joints = m.joints.join(", ");
        let _ = writeln!(
            s,
            "CM_ BO_ {n} \"MIT command to {joints}, {ranges}. {special}.\";"
        );
        let _ = writeln!(
            s,
            "CM_ BO_ {} \"MIT reply of {joints}, {ranges}; MotorId is the command id's low nibble.\";",
            m.reply_id
        );
    }
    if motors.values().any(|m| m.fd) {
        let _ = writeln!(s, "BA_DEF_ BO_ \"VFrameFormat\" ENUM {VFRAMEFORMAT};");
        s.push_str("BA_DEF_ BO_ \"CANFD_BRS\" ENUM \"0\",\"1\";\n");
        s.push_str("BA_DEF_ \"BusType\" STRING ;\n");
        s.push_str("BA_DEF_DEF_ \"VFrameFormat\" \"StandardCAN\";\n");
        s.push_str("BA_DEF_DEF_ \"CANFD_BRS\" \"1\";\n");
        s.push_str("BA_DEF_DEF_ \"BusType\" \"CAN\";\n");
        s.push_str("BA_ \"BusType\" \"CAN FD\";\n");
        for (&n, m) in motors.iter().filter(|(_, m)| m.fd) {
            let _ = writeln!(s, "BA_ \"VFrameFormat\" BO_ {n} {STANDARD_CAN_FD};");
            let _ = writeln!(
                s,
                "BA_ \"VFrameFormat\" BO_ {} {STANDARD_CAN_FD};",
                m.reply_id
            );
        }
    }
    let states: Vec<String> = (0..16u8)
        .map(DamiaoState::of_nibble)
        .filter(|st| !matches!(st, DamiaoState::Unknown(_)))
        .map(|st| format!("{} \"{st}\"", st.nibble()))
        .collect();
    for m in motors.values() {
        let _ = writeln!(s, "VAL_ {} State {} ;", m.reply_id, states.join(" "));
    }
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config_file::RobotFile;
    use seam_can_protocol::{MitCommand, MitModel, MitReply};
    use seam_controller::config::{
        BusConfig, Component, DriveKind, GroupConfig, JointConfig, MitJoint, Name,
    };

    fn joint(name: &str, n: u8, layout: PdoLayout, drive: DriveKind) -> JointConfig {
        JointConfig {
            name: Name::with_index(name, n).unwrap(),
            node: n,
            counts_per_unit: 1000.0,
            pdo: layout,
            drive,
            ..JointConfig::UNUSED
        }
    }

    fn mit(model: MitModel, reply_id: u16) -> DriveKind {
        DriveKind::Mit(MitJoint {
            model,
            reply_id,
            kp: 10.0,
            kd: 1.0,
            torque: 0.0,
        })
    }

    fn robot(layout: PdoLayout) -> RobotConfig {
        let mut c = RobotConfig::new();
        c.push_bus(BusConfig::classic(Name::new("vcan0").unwrap(), 1_000_000))
            .unwrap();
        let mut g = GroupConfig::new(Name::new("arm").unwrap(), Component::Arm, 0);
        for n in 1..=8u8 {
            g.push(joint("arm", n, layout, DriveKind::Cia402)).unwrap();
        }
        c.push_group(g).unwrap();
        c.servo_hz = 100;
        c.validate().unwrap();
        c
    }

    /// A CiA 402 bus `vcan0` with nodes 1–8 and an MIT bus `can1` (CAN FD when `fd`) with
    /// motors 1–`motors` of `model`, replying on `reply_base` + id.
    fn mixed(fd: bool, motors: u8, model: MitModel, reply_base: u16) -> RobotConfig {
        let mut c = robot(PdoLayout::CSP);
        let mut bus = BusConfig::classic(Name::new("can1").unwrap(), 1_000_000);
        if fd {
            bus.data_bitrate = 5_000_000;
        }
        c.push_bus(bus).unwrap();
        let mut g = GroupConfig::new(Name::new("mit").unwrap(), Component::Arm, 1);
        for n in 1..=motors {
            let drive = mit(model, reply_base + u16::from(n));
            let mut j = joint("mit", n, PdoLayout::CSP, drive);
            j.counts_per_unit = 1.0;
            g.push(j).unwrap();
        }
        c.push_group(g).unwrap();
        c.validate().unwrap();
        c
    }

    fn openarm() -> RobotConfig {
        RobotFile::parse(include_str!("../../configs/openarm.toml"))
            .unwrap()
            .to_config()
            .unwrap()
    }

    /// The `BO_`/`SG_` lines of a DBC, in order.
    fn messages(dbc: &str) -> Vec<&str> {
        dbc.lines()
            .filter(|l| l.starts_with("BO_") || l.starts_with(" SG_") || l.starts_with("BU_"))
            .collect()
    }

    /// A signal as a DBC states it: name, start bit, width, big-endian, factor, offset.
    #[derive(Debug)]
    struct Sig {
        name: String,
        start: u32,
        bits: u32,
        motorola: bool,
        factor: f64,
        offset: f64,
    }

    /// The signals of message `id`, read from the DBC text (an independent reading of
    /// the `SG_` syntax: `NAME : START|BITS@ORDER+ (FACTOR,OFFSET) [MIN|MAX] "UNIT" RX`).
    fn sigs(dbc: &str, id: u16) -> Vec<Sig> {
        let head = format!("BO_ {id} ");
        let mut out = Vec::new();
        let mut inside = false;
        for l in dbc.lines() {
            if l.starts_with("BO_") {
                inside = l.starts_with(&head);
                continue;
            }
            let Some(rest) = l.strip_prefix(" SG_ ").filter(|_| inside) else {
                continue;
            };
            let (name, rest) = rest.split_once(" : ").unwrap();
            let (start, rest) = rest.split_once('|').unwrap();
            let (bits, rest) = rest.split_once('@').unwrap();
            let motorola = rest.starts_with('0');
            assert_eq!(&rest[1..2], "+", "{l}");
            let (fo, _) = rest.split_once('(').unwrap().1.split_once(')').unwrap();
            let (f, o) = fo.split_once(',').unwrap();
            out.push(Sig {
                name: name.to_string(),
                start: start.parse().unwrap(),
                bits: bits.parse().unwrap(),
                motorola,
                factor: f.parse().unwrap(),
                offset: o.parse().unwrap(),
            });
        }
        assert!(!out.is_empty(), "no message {id}");
        out
    }

    /// The data bits of a big-endian DBC signal, most significant first: from the start
    /// bit down within its byte, then on at bit 7 of the next byte.
    fn motorola_bits(s: &Sig) -> Vec<u32> {
        assert!(s.motorola, "{s:?}");
        let mut at = s.start;
        let mut out = Vec::new();
        for _ in 0..s.bits {
            out.push(at);
            at = if at.is_multiple_of(8) {
                at + 15
            } else {
                at - 1
            };
        }
        out
    }

    fn raw(s: &Sig, data: &[u8; 8]) -> u64 {
        motorola_bits(s).iter().fold(0u64, |acc, &b| {
            (acc << 1) | u64::from(data[(b / 8) as usize] >> (b % 8) & 1)
        })
    }

    fn decode(dbc: &str, id: u16, data: &[u8; 8]) -> BTreeMap<String, f64> {
        sigs(dbc, id)
            .iter()
            .map(|s| (s.name.clone(), raw(s, data) as f64 * s.factor + s.offset))
            .collect()
    }

    /// Encodes physical values as cantools does: raw = round((x − offset)/factor).
    fn encode(dbc: &str, id: u16, values: &[(&str, f64)]) -> [u8; 8] {
        let mut data = [0u8; 8];
        let sigs = sigs(dbc, id);
        assert_eq!(sigs.len(), values.len());
        for (name, x) in values {
            let s = sigs.iter().find(|s| s.name == *name).unwrap();
            let u = ((x - s.offset) / s.factor).round_ties_even() as u64;
            assert!(u < 1 << s.bits, "{name} = {x}");
            for (k, b) in motorola_bits(s).iter().enumerate() {
                let bit = (u >> (s.bits as usize - 1 - k)) & 1;
                data[(b / 8) as usize] |= (bit as u8) << (b % 8);
            }
        }
        data
    }

    #[test]
    fn the_default_layout_gives_the_shipped_dbc() {
        let shipped = include_str!("../../can-protocol/cia402_csp.dbc");
        let made = text(&robot(PdoLayout::CSP), None).unwrap();
        assert_eq!(messages(&made), messages(shipped));
    }

    #[test]
    fn the_cia402_text_is_unchanged_by_mit_support() {
        // Byte for byte what `seam config dbc` gave before MIT motors: the shipped file's
        // header and messages (with its blank lines), then one comment.
        let shipped = include_str!("../../can-protocol/cia402_csp.dbc");
        let head = &shipped[..shipped.find("CM_ \"").unwrap()];
        let want = format!("{head}CM_ \"seam CiA 402 cyclic synchronous position (CSP), the PDO layouts of a configuration: RPDO1 = 0x200+node, TPDO1 = 0x180+node, TPDO2 = 0x280+node, SYNC = 0x080 without counter; generated by seam config dbc.\";\n");
        assert_eq!(text(&robot(PdoLayout::CSP), None).unwrap(), want);
    }

    #[test]
    fn another_layout_gives_its_own_signals() {
        let layout = PdoLayout {
            tpdo1: PdoMapping::new(&[MapEntry::STATUSWORD, MapEntry::MODE_DISPLAY]).unwrap(),
            tpdo2: PdoMapping::new(&[MapEntry::POSITION_ACTUAL, MapEntry::VELOCITY_ACTUAL])
                .unwrap(),
            ..PdoLayout::CSP
        };
        let made = text(&robot(layout), Some("vcan0")).unwrap();
        assert!(made.contains("BO_ 385 TPDO1_Node1: 3 Node1\n SG_ Statusword : 0|16@1+ (1,0) [0|65535] \"\" Master\n SG_ ModeDisplay : 16|8@1- (1,0) [-128|127] \"\" Master\n"), "{made}");
        assert!(made.contains("BO_ 641 TPDO2_Node1: 8 Node1\n SG_ PositionActual : 0|32@1-"));
        assert!(made.contains(" SG_ VelocityActual : 32|32@1- "));
        assert!(text(&robot(layout), Some("can9")).is_err());
    }

    #[test]
    fn the_openarm_bus_gives_the_shipped_mit_dbc() {
        let shipped = include_str!("../../can-protocol/damiao_mit.dbc");
        assert_eq!(text(&openarm(), Some("can0")).unwrap(), shipped);
    }

    #[test]
    fn mit_messages_on_the_dm4310_ranges() {
        let c = mixed(true, 1, MitModel::Dm4310, 0x10);
        let dbc = text(&c, Some("can1")).unwrap();
        assert!(dbc.contains("BU_: Master Motor1\n"), "{dbc}");
        assert!(!dbc.contains("SYNC"), "no SYNC on an MIT bus");
        assert!(dbc.contains(
            "BO_ 1 MitCommand_Motor1: 8 Master\n SG_ Position : 7|16@0+ (0.00038147554741741054,-12.5) [-12.5|12.5] \"rad\" Motor1\n SG_ Velocity : 23|12@0+ (0.014652014652014652,-30) [-30|30] \"rad/s\" Motor1\n SG_ Kp : 27|12@0+ (0.1221001221001221,0) [0|500] \"Nm/rad\" Motor1\n SG_ Kd : 47|12@0+ (0.001221001221001221,0) [0|5] \"Nm.s/rad\" Motor1\n SG_ Torque : 51|12@0+ (0.004884004884004884,-10) [-10|10] \"Nm\" Motor1\n"
        ), "{dbc}");
        assert!(dbc.contains("BO_ 17 MitReply_Motor1: 8 Motor1\n SG_ MotorId : 3|4@0+ (1,0) [0|15] \"\" Master\n SG_ State : 7|4@0+ (1,0) [0|15] \"\" Master\n SG_ Position : 15|16@0+"), "{dbc}");

        // Packing, as cantools encodes: the known vectors of the codec.
        let zero = [
            ("Position", 0.0),
            ("Velocity", 0.0),
            ("Kp", 0.0),
            ("Kd", 0.0),
            ("Torque", 0.0),
        ];
        assert_eq!(
            encode(&dbc, 1, &zero),
            [0x80, 0x00, 0x80, 0x00, 0x00, 0x00, 0x08, 0x00]
        );
        let ends = [
            ("Position", 12.5),
            ("Velocity", -30.0),
            ("Kp", 500.0),
            ("Kd", 5.0),
            ("Torque", -10.0),
        ];
        let bytes = [0xFF, 0xFF, 0x00, 0x0F, 0xFF, 0xFF, 0xF0, 0x00];
        assert_eq!(encode(&dbc, 1, &ends), bytes);
        let got = decode(&dbc, 1, &bytes);
        for (name, x) in ends {
            assert!((got[name] - x).abs() < 1e-9, "{name}: {got:?}");
        }
        // The zero command decodes to half a quantum above zero (2^bits − 1 levels).
        let got = decode(&dbc, 1, &[0x80, 0x00, 0x80, 0x00, 0x00, 0x00, 0x08, 0x00]);
        assert!((got["Position"] - 12.5 / 65_535.0).abs() < 1e-12, "{got:?}");
        assert!((got["Velocity"] - 30.0 / 4095.0).abs() < 1e-12, "{got:?}");
        assert_eq!((got["Kp"], got["Kd"]), (0.0, 0.0));

        // The reply: id 1, enabled, p 12.5, v ≈ 0, τ −10, 35 °C, 30 °C.
        let got = decode(
            &dbc,
            0x11,
            &[0x11, 0xFF, 0xFF, 0x80, 0x00, 0x00, 0x23, 0x1E],
        );
        assert_eq!((got["MotorId"], got["State"]), (1.0, 1.0));
        assert!((got["Position"] - 12.5).abs() < 1e-9);
        assert!(got["Velocity"].abs() < 0.01);
        assert!((got["Torque"] + 10.0).abs() < 1e-9);
        assert_eq!(
            (got["MosTemperature"], got["RotorTemperature"]),
            (35.0, 30.0)
        );
    }

    #[test]
    fn every_model_decodes_as_the_codec_does() {
        let custom = MitModel::Custom(MitRanges::new(3.0, 7.5, 100.0, 2.5, 1.25).unwrap());
        let models = [
            MitModel::Dm4310,
            MitModel::Dm4340,
            MitModel::Dm6006,
            MitModel::Dm8009,
            custom,
        ];
        // A fixed pseudo-random sequence of data fields (xorshift), and the edges.
        let mut x = 0x2545_F491_4F6C_DD1Du64;
        let mut datas = vec![[0u8; 8], [0xFF; 8], [0x5A; 8], [0xA5; 8]];
        for _ in 0..200 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            datas.push(x.to_be_bytes());
        }
        for model in models {
            let c = mixed(false, 1, model, 0x20);
            let dbc = text(&c, Some("can1")).unwrap();
            let r = model.ranges();
            let tol = |span: f32| f64::from(span) * 1e-6;
            for d in &datas {
                let cmd = MitCommand::unpack(d, &r).unwrap();
                let got = decode(&dbc, 1, d);
                for (name, want, span) in [
                    ("Position", cmd.p, 2.0 * r.p_max()),
                    ("Velocity", cmd.v, 2.0 * r.v_max()),
                    ("Kp", cmd.kp, r.kp_max()),
                    ("Kd", cmd.kd, r.kd_max()),
                    ("Torque", cmd.t, 2.0 * r.t_max()),
                ] {
                    assert!(
                        (got[name] - f64::from(want)).abs() <= tol(span),
                        "{model:?} {d:02X?} {name}: {got:?} {cmd:?}"
                    );
                }
                let rep = MitReply::decode(d, &r).unwrap();
                let got = decode(&dbc, 0x21, d);
                assert_eq!(got["MotorId"], f64::from(rep.id & 0xF));
                assert_eq!(
                    got["State"],
                    f64::from(DamiaoState::of_byte0(rep.id).nibble())
                );
                for (name, want, span) in [
                    ("Position", rep.p, 2.0 * r.p_max()),
                    ("Velocity", rep.v, 2.0 * r.v_max()),
                    ("Torque", rep.t, 2.0 * r.t_max()),
                ] {
                    assert!(
                        (got[name] - f64::from(want)).abs() <= tol(span),
                        "{model:?} {d:02X?} {name}"
                    );
                }
                assert_eq!(got["MosTemperature"], f64::from(rep.temperature.unwrap()));
                assert_eq!(got["RotorTemperature"], f64::from(rep.status.unwrap()));
                // And packing back gives the same bytes, field by field.
                let values: Vec<(&str, f64)> = ["Position", "Velocity", "Kp", "Kd", "Torque"]
                    .iter()
                    .map(|&n| (n, decode(&dbc, 1, d)[n]))
                    .collect();
                assert_eq!(&encode(&dbc, 1, &values), d, "{model:?}");
            }
        }
    }

    #[test]
    fn special_commands_states_and_can_fd_are_described() {
        let fd = text(&mixed(true, 2, MitModel::Dm4310, 0x10), Some("can1")).unwrap();
        assert!(fd.contains("CM_ BO_ 1 \"MIT command to mit_1 (can1), DM-J4310: Position +-12.5 rad, Velocity +-30 rad/s, Kp 0..500, Kd 0..5, Torque +-10 Nm. A frame to the command id whose first seven bytes are FF is a Damiao special command, not an MIT command (last byte FC Enable, FD Disable, FE SetZero, FB ClearError).\";"), "{fd}");
        assert!(fd.contains("CM_ BO_ 18 \"MIT reply of mit_2 (can1)"));
        assert!(fd.contains("BA_DEF_ BO_ \"VFrameFormat\" ENUM \"StandardCAN\","));
        assert!(fd.contains("BA_DEF_DEF_ \"VFrameFormat\" \"StandardCAN\";"));
        for id in [1, 2, 17, 18] {
            assert!(
                fd.contains(&format!("BA_ \"VFrameFormat\" BO_ {id} 14;\n")),
                "{id}"
            );
        }
        assert!(fd.contains("VAL_ 17 State 0 \"disabled\" 1 \"enabled\" 8 \"over-voltage\" 9 \"under-voltage\" 10 \"over-current\" 11 \"MOSFET over-temperature\" 12 \"rotor over-temperature\" 13 \"communication lost\" 14 \"overload\" ;\n"), "{fd}");
        assert!(fd.contains("VAL_ 18 State "));
        assert!(fd.is_ascii());
        // A classic bus: the same messages, no frame format.
        let classic = text(&mixed(false, 2, MitModel::Dm4310, 0x10), Some("can1")).unwrap();
        assert_eq!(messages(&classic), messages(&fd));
        assert!(!classic.contains("VFrameFormat") && classic.contains("VAL_ 17 State "));
    }

    #[test]
    fn both_kinds_in_one_configuration() {
        let c = mixed(true, 3, MitModel::Dm4340, 0x10);
        // Each bus alone: its own kind only.
        let cia = text(&c, Some("vcan0")).unwrap();
        let expected = text(&robot(PdoLayout::CSP), None).unwrap();
        assert_eq!(
            cia,
            expected.replace("configuration:", "configuration, bus vcan0:")
        );
        let mit = text(&c, Some("can1")).unwrap();
        assert!(mit.contains("BU_: Master Motor1 Motor2 Motor3\n") && !mit.contains("RPDO1"));
        // Both: every message once, CiA 402 frames classic, MIT frames FD.
        let both = text(&c, None).unwrap();
        assert!(both.contains("BU_: Master Node1 Node2 Node3 Node4 Node5 Node6 Node7 Node8 Motor1 Motor2 Motor3\n"), "{both}");
        let mut want = messages(&cia);
        want.remove(0);
        for l in messages(&both).iter().filter(|l| !l.starts_with("BU_")) {
            assert!(want.contains(l) || messages(&mit).contains(l), "{l}");
        }
        assert_eq!(
            messages(&both).len(),
            messages(&cia).len() + messages(&mit).len() - 1
        );
        assert!(both.contains("BA_ \"VFrameFormat\" BO_ 19 14;") && !both.contains("BO_ 513 14"));
        assert!(
            both.contains("CM_ \"seam CiA 402 ") && both.contains(" seam MIT mode (Damiao DM-J)")
        );
    }

    #[test]
    fn conflicts_need_a_bus() {
        // A reply id that is a CiA 402 TPDO1 on the other bus.
        let c = mixed(false, 1, MitModel::Dm4310, 0x180);
        let e = text(&c, None).unwrap_err();
        assert!(e.contains("0x181") && e.contains("give --bus"), "{e}");
        assert!(text(&c, Some("can1"))
            .unwrap()
            .contains("BO_ 385 MitReply_Motor1: 8 Motor1"));
        // One command id, two different motors on two buses.
        let mut c = RobotConfig::new();
        for (name, model) in [("can0", MitModel::Dm4310), ("can1", MitModel::Dm8009)] {
            let b = c
                .push_bus(BusConfig::classic(Name::new(name).unwrap(), 1_000_000))
                .unwrap();
            let mut g = GroupConfig::new(Name::new(name).unwrap(), Component::Arm, b);
            let mut j = joint(name, 1, PdoLayout::CSP, mit(model, 0x11));
            j.counts_per_unit = 1.0;
            g.push(j).unwrap();
            c.push_group(g).unwrap();
        }
        c.validate().unwrap();
        let e = text(&c, None).unwrap_err();
        assert!(
            e.contains("0x01") && e.contains("can0_1 (can0)") && e.contains("give --bus"),
            "{e}"
        );
        assert!(text(&c, Some("can1")).unwrap().contains("DM-J8009"));
        // The OpenArm's two arms are the same motors: one DBC for both buses.
        let both = text(&openarm(), None).unwrap();
        assert_eq!(
            messages(&both),
            messages(&text(&openarm(), Some("can1")).unwrap())
        );
        assert!(
            both.contains("MIT command to arm_right_1 (can0), arm_left_1 (can1), DM-J8009"),
            "{both}"
        );
    }
}
