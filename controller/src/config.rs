//! The robot's configuration: buses, actuator groups, joints and their limits, and the timing
//! of the chunk schedule.
//!
//! [`RobotConfig`] is plain fixed-size data, so a board can hold it in a `const` or `static`
//! ([`RobotConfig::bimanual`] is the default robot). On std, `seam-cli` loads it from TOML and
//! calls [`RobotConfig::validate`], which refuses any configuration the controller cannot run
//! safely.

use core::fmt;
use core::num::NonZeroU32;
use seam_can_protocol::busload::{BusConfig as LoadConfig, BusLoad, BusName, CycleFrames};
use seam_can_protocol::{LayoutError, MitModel, PdoLayout};
use seam_limiter::JointLimits;

/// Most degrees of freedom of one robot.
pub const MAX_DOF: usize = 32;
/// Most DoF in one actuator group (one jerk limiter each).
pub const MAX_GROUP_DOF: usize = 8;
/// Most actuator groups.
pub const MAX_GROUPS: usize = 8;
/// Most CAN buses.
pub const MAX_BUSES: usize = 4;
/// Most frames in a chunk.
pub const MAX_H: usize = 32;

/// A short name: at most 23 bytes of UTF-8, stored inline.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct Name {
    len: u8,
    bytes: [u8; 23],
}

impl Name {
    /// The empty name.
    pub const EMPTY: Name = Name {
        len: 0,
        bytes: [0; 23],
    };

    /// `s` as a name, or `None` if it is longer than 23 bytes.
    #[must_use]
    #[allow(clippy::indexing_slicing)] // const fn; every index is below the length checked first
    pub const fn new(s: &str) -> Option<Name> {
        let src = s.as_bytes();
        if src.len() > 23 {
            return None;
        }
        let mut bytes = [0u8; 23];
        let mut i = 0;
        while i < src.len() {
            bytes[i] = src[i];
            i += 1;
        }
        Some(Name {
            len: src.len() as u8,
            bytes,
        })
    }

    /// `s` with a decimal suffix (`arm_left_3`), for generated joint names; `None` if too long.
    #[must_use]
    #[allow(clippy::indexing_slicing)] // const fn; every index is below the length checked first
    pub const fn with_index(s: &str, index: u8) -> Option<Name> {
        let Some(mut n) = Name::new(s) else {
            return None;
        };
        let digits: [u8; 3] = [
            b'0' + index / 100,
            b'0' + (index / 10) % 10,
            b'0' + index % 10,
        ];
        let first = if index >= 100 {
            0
        } else if index >= 10 {
            1
        } else {
            2
        };
        let need = 1 + (3 - first);
        if n.len as usize + need > 23 {
            return None;
        }
        n.bytes[n.len as usize] = b'_';
        n.len += 1;
        let mut i = first;
        while i < 3 {
            n.bytes[n.len as usize] = digits[i];
            n.len += 1;
            i += 1;
        }
        Some(n)
    }

    /// The name as text.
    #[must_use]
    pub fn as_str(&self) -> &str {
        let b = self.bytes.get(..usize::from(self.len)).unwrap_or(&[]);
        core::str::from_utf8(b).unwrap_or("")
    }
}

impl fmt::Debug for Name {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Debug::fmt(self.as_str(), f)
    }
}

impl fmt::Display for Name {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The physical unit of a joint's position.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Unit {
    /// Radians (revolute joints).
    Rad,
    /// Metres (prismatic joints).
    M,
    /// Percent of travel (grippers, 0–100).
    Percent,
}

impl Unit {
    /// The unit's symbol.
    #[must_use]
    pub const fn symbol(self) -> &'static str {
        match self {
            Unit::Rad => "rad",
            Unit::M => "m",
            Unit::Percent => "%",
        }
    }
}

/// What an actuator group is: the offline analysis reports errors per component.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Component {
    /// An arm.
    Arm,
    /// The torso.
    Torso,
    /// The head.
    Head,
    /// A gripper.
    Gripper,
}

impl Component {
    /// Lower-case name.
    #[must_use]
    pub const fn as_str(self) -> &'static str {
        match self {
            Component::Arm => "arm",
            Component::Torso => "torso",
            Component::Head => "head",
            Component::Gripper => "gripper",
        }
    }
}

/// What drives a joint.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum DriveKind {
    /// A CANopen CiA 402 drive in cyclic synchronous position mode; the joint's `node` is
    /// its node id, `counts_per_unit` and `pdo` apply.
    Cia402,
    /// An MIT-mode motor (Damiao and alike); the joint's `node` is its command id, positions
    /// are in the joint's unit as the motor reports them (`counts_per_unit` and `pdo` are
    /// not used).
    Mit(MitJoint),
}

/// An MIT-mode motor: its model, reply id and the gains of every command.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MitJoint {
    /// The model (its value ranges).
    pub model: MitModel,
    /// The id the motor replies on (Damiao's master id; OpenArm: command id + 0x10).
    pub reply_id: u16,
    /// Stiffness kp of every command (N·m/rad), within the model's range.
    pub kp: f32,
    /// Damping kd of every command (N·m·s/rad), within the model's range.
    pub kd: f32,
    /// Feed-forward torque of every command (N·m); 0 unless configured.
    pub torque: f32,
}

/// A fixed-capacity list of `Copy` items that a `const fn` can fill: the joints of a group,
/// the buses and the groups of a robot. (`heapless::Vec::push` is not `const`, and the
/// default robot is built in one.)
#[derive(Clone, Copy, Debug, PartialEq)]
struct Slots<T, const N: usize> {
    len: u8,
    items: [T; N],
}

impl<T: Copy, const N: usize> Slots<T, N> {
    /// No items; `fill` stands in the unused slots.
    const fn new(fill: T) -> Self {
        Slots {
            len: 0,
            items: [fill; N],
        }
    }

    /// Appends `item` and returns its index; gives it back if the list is full.
    const fn push(&mut self, item: T) -> Result<u8, T> {
        let index = self.len;
        if index as usize >= N || index == u8::MAX {
            return Err(item);
        }
        #[allow(clippy::indexing_slicing)] // index < N, checked above
        {
            self.items[index as usize] = item;
        }
        self.len += 1;
        Ok(index)
    }

    const fn len(&self) -> usize {
        self.len as usize
    }

    #[inline]
    fn as_slice(&self) -> &[T] {
        self.items.get(..self.len()).unwrap_or(&[])
    }

    #[inline]
    fn as_mut_slice(&mut self) -> &mut [T] {
        let len = self.len();
        self.items.get_mut(..len).unwrap_or_default()
    }
}

/// One joint: one drive, a CiA 402 drive or an MIT-mode motor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct JointConfig {
    /// The joint's name.
    pub name: Name,
    /// The drive's id on its group's bus (1..=127): the CANopen node id, or the MIT
    /// motor's command id.
    pub node: u8,
    /// The unit of position.
    pub unit: Unit,
    /// Encoder counts per unit of position (CiA 402).
    pub counts_per_unit: f64,
    /// Position, velocity, acceleration and jerk limits, in the joint's unit.
    pub limits: JointLimits,
    /// What the drive's RPDO1, TPDO1 and TPDO2 carry; written to it at commissioning
    /// (CiA 402).
    pub pdo: PdoLayout,
    /// What drives the joint.
    pub drive: DriveKind,
}

impl JointConfig {
    /// The MIT motor's settings, for an MIT joint.
    #[must_use]
    pub const fn mit(&self) -> Option<&MitJoint> {
        match &self.drive {
            DriveKind::Mit(m) => Some(m),
            DriveKind::Cia402 => None,
        }
    }
}

impl JointConfig {
    /// A placeholder: no name, node 0, radians at one count per unit, unit limits, CSP on
    /// a CiA 402 drive.
    pub const UNUSED: JointConfig = JointConfig {
        name: Name::EMPTY,
        node: 0,
        unit: Unit::Rad,
        counts_per_unit: 1.0,
        limits: JointLimits {
            min: -1.0,
            max: 1.0,
            vmax: 1.0,
            amax: 1.0,
            jmax: 1.0,
        },
        pdo: PdoLayout::CSP,
        drive: DriveKind::Cia402,
    };
}

/// An actuator group: joints on one bus sharing one jerk limiter.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GroupConfig {
    /// The group's name (`arm_left`).
    pub name: Name,
    /// What the group is.
    pub component: Component,
    /// Index of the group's bus in [`RobotConfig::buses`].
    pub bus: u8,
    joints: Slots<JointConfig, MAX_GROUP_DOF>,
}

impl GroupConfig {
    /// A group with no joints yet.
    #[must_use]
    pub const fn new(name: Name, component: Component, bus: u8) -> GroupConfig {
        GroupConfig {
            name,
            component,
            bus,
            joints: Slots::new(JointConfig::UNUSED),
        }
    }

    /// Adds a joint and returns its index in the group; gives it back if the group is full.
    #[allow(clippy::result_large_err)] // gives the joint back, as heapless::Vec::push does
    pub const fn push(&mut self, joint: JointConfig) -> Result<u8, JointConfig> {
        self.joints.push(joint)
    }

    /// The joints.
    #[must_use]
    pub fn joints(&self) -> &[JointConfig] {
        self.joints.as_slice()
    }

    /// The joints, to change in place.
    pub fn joints_mut(&mut self) -> &mut [JointConfig] {
        self.joints.as_mut_slice()
    }

    /// Number of joints.
    #[must_use]
    pub const fn dof(&self) -> usize {
        self.joints.len()
    }
}

/// One CAN bus.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BusConfig {
    /// The bus's name: the SocketCAN interface on Linux (`can0`).
    pub name: Name,
    /// Bit rate in bit/s (the nominal, arbitration-phase rate of a CAN FD bus).
    pub bitrate: u32,
    /// The data-phase bit rate of a CAN FD bus in bit/s, or 0 for classic CAN. On an FD bus
    /// the MIT motors' frames are CAN FD frames with bit-rate switch; CANopen frames stay
    /// classic.
    pub data_bitrate: u32,
}

impl BusConfig {
    /// A classic CAN bus.
    #[must_use]
    pub const fn classic(name: Name, bitrate: u32) -> Self {
        BusConfig {
            name,
            bitrate,
            data_bitrate: 0,
        }
    }

    /// `true` for a CAN FD bus.
    #[must_use]
    pub const fn is_fd(&self) -> bool {
        self.data_bitrate > 0
    }
}

/// How the controller chooses the delay `d_est` it plans with.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum DelayMode {
    /// Always the configured `d_est`.
    Fixed,
    /// The windowed median of the measured delay (rounded up), never below 1 nor above
    /// `H − s`; starts at the configured `d_est`.
    Adaptive,
}

/// The whole robot.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RobotConfig {
    buses: Slots<BusConfig, MAX_BUSES>,
    groups: Slots<GroupConfig, MAX_GROUPS>,
    /// Servo (CAN command) rate in Hz.
    pub servo_hz: u32,
    /// Frame (action) rate in Hz; `servo_hz` must be a multiple of it.
    pub frame_hz: u32,
    /// Frames per chunk, H.
    pub h: usize,
    /// Execution horizon s: frames executed before the next request.
    pub s: usize,
    /// The delay in frames the controller plans with, d_est (initial value if adaptive).
    pub d_est: usize,
    /// How `d_est` is chosen.
    pub delay_mode: DelayMode,
    /// Highest bus load accepted, as a fraction of the bit rate.
    pub max_bus_load: f64,
    /// Upstream silence after which the robot is stopped, in milliseconds.
    pub upstream_timeout_ms: u32,
    /// Heartbeat silence after which a drive counts as lost, in milliseconds; also the
    /// consumer time the drives are given for the master's heartbeat (0x1016).
    pub heartbeat_timeout_ms: u32,
    /// The drives' heartbeat producer time (0x1017) in milliseconds.
    pub drive_heartbeat_ms: u32,
    /// The master's CANopen node id: its heartbeat is 0x700 + id on every bus with CiA 402
    /// drives.
    pub master_node: u8,
    /// The master's heartbeat period in milliseconds.
    pub master_heartbeat_ms: u32,
    /// A chunk older than this (arrival − t_obs) is stale whatever its frame, in milliseconds.
    pub max_chunk_age_ms: u32,
    /// How far in the future a chunk's t_obs may lie (clock-sync tolerance), in milliseconds.
    pub future_tolerance_ms: u32,
    /// An MIT motor that has not answered a frame within this many milliseconds counts as
    /// lost.
    pub reply_timeout_ms: u32,
}

impl BusConfig {
    const UNUSED: BusConfig = BusConfig::classic(Name::EMPTY, 0);
}

/// Why a configuration is refused.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ConfigError {
    /// There are no groups or no buses.
    Empty,
    /// A joint's limits are not finite, not positive, or min ≥ max.
    BadLimits {
        /// The joint.
        joint: Name,
    },
    /// Counts per unit is zero or not finite, or the position range does not fit i32 counts.
    BadScale {
        /// The joint.
        joint: Name,
    },
    /// A node id outside 1..=127.
    BadNode {
        /// The joint.
        joint: Name,
        /// The id given.
        node: u8,
    },
    /// Two joints on one bus share a node id.
    DuplicateNode {
        /// The bus.
        bus: Name,
        /// The node id.
        node: u8,
    },
    /// A group names a bus that does not exist.
    UnknownBus {
        /// The group.
        group: Name,
    },
    /// A group has no joints.
    EmptyGroup {
        /// The group.
        group: Name,
    },
    /// Servo or frame rate is zero, or the servo rate is not a multiple of the frame rate.
    BadRates,
    /// H ≤ s + d_est: no frame of a chunk would be left to execute after the delay.
    HorizonTooShort {
        /// H.
        h: usize,
        /// s.
        s: usize,
        /// d_est.
        d_est: usize,
    },
    /// H is larger than the ring holds, or s is zero.
    BadHorizon {
        /// H.
        h: usize,
    },
    /// A bus's worst-case load exceeds the allowed fraction.
    BusOverloaded {
        /// The bus.
        bus: Name,
        /// The computed load (fraction of the bit rate).
        load: f64,
        /// The allowed fraction.
        max: f64,
    },
    /// More DoF than the controller holds.
    TooManyDof,
    /// A joint's PDO layout is one the master cannot use.
    BadPdo {
        /// The joint.
        joint: Name,
        /// What is wrong.
        error: LayoutError,
    },
    /// The drive or master heartbeat period is zero, beyond 65,535 ms, or more than half the
    /// heartbeat timeout.
    BadHeartbeat,
    /// The master's node id is outside 1..=127 or a drive's.
    BadMasterNode {
        /// The id given.
        node: u8,
    },
    /// A bus carries both CiA 402 drives and MIT motors.
    MixedBus {
        /// The bus.
        bus: Name,
    },
    /// A bus's data bit rate is below its nominal bit rate.
    BadDataBitrate {
        /// The bus.
        bus: Name,
    },
    /// An MIT joint's reply id is outside 1..=0x7FF, or is another joint's command or reply
    /// id on its bus.
    BadReplyId {
        /// The joint.
        joint: Name,
        /// The id given.
        id: u16,
    },
    /// An MIT joint's kp, kd or feed-forward torque is outside its model's range, or its
    /// limits exceed the positions or velocities the model can carry.
    MitRange {
        /// The joint.
        joint: Name,
        /// What is out of range.
        what: MitRangeField,
    },
    /// The MIT reply timeout is zero or shorter than two servo periods.
    BadReplyTimeout,
}

/// What of an MIT joint is outside its model's range.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MitRangeField {
    /// kp.
    Kp,
    /// kd.
    Kd,
    /// The feed-forward torque.
    Torque,
    /// The joint's position limits (beyond ±p_max).
    Position,
    /// The joint's velocity limit (beyond v_max).
    Velocity,
}

impl fmt::Display for MitRangeField {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            MitRangeField::Kp => "kp",
            MitRangeField::Kd => "kd",
            MitRangeField::Torque => "feed-forward torque",
            MitRangeField::Position => "position limits",
            MitRangeField::Velocity => "velocity limit",
        })
    }
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ConfigError::Empty => f.write_str("configuration has no bus or no group"),
            ConfigError::BadLimits { joint } => write!(
                f,
                "joint {joint}: limits must be finite, vmax/amax/jmax > 0 and min < max"
            ),
            ConfigError::BadScale { joint } => write!(
                f,
                "joint {joint}: counts_per_unit must be finite and non-zero and the position range must fit i32 counts"
            ),
            ConfigError::BadNode { joint, node } => {
                write!(f, "joint {joint}: node id {node} is outside 1..=127")
            }
            ConfigError::DuplicateNode { bus, node } => {
                write!(f, "bus {bus}: node id {node} is used twice")
            }
            ConfigError::UnknownBus { group } => write!(f, "group {group}: unknown bus"),
            ConfigError::EmptyGroup { group } => write!(f, "group {group}: no joints"),
            ConfigError::BadRates => f.write_str(
                "servo_hz and frame_hz must be positive, servo_hz a multiple of frame_hz, and the servo period a whole number of µs that a drive's interpolation period (0x60C2, units · 10^k s, units ≤ 255) can state",
            ),
            ConfigError::HorizonTooShort { h, s, d_est } => write!(
                f,
                "H = {h} must exceed s + d_est = {s} + {d_est}: nothing would be left to execute"
            ),
            ConfigError::BadHorizon { h } => {
                write!(f, "H = {h} must be in 1..={MAX_H} and s at least 1")
            }
            ConfigError::BusOverloaded { bus, load, max } => write!(
                f,
                "bus {bus}: worst-case load {:.1} % exceeds the allowed {:.1} %",
                load * 100.0,
                max * 100.0
            ),
            ConfigError::TooManyDof => write!(f, "more than {MAX_DOF} joints"),
            ConfigError::BadPdo { joint, error } => write!(f, "joint {joint}: PDO layout: {error}"),
            ConfigError::BadHeartbeat => f.write_str(
                "drive_heartbeat_ms and master_heartbeat_ms must be in 1..=65535 and at most half of heartbeat_timeout_ms",
            ),
            ConfigError::BadMasterNode { node } => write!(
                f,
                "master_node {node} must be in 1..=127 and not a drive's node id"
            ),
            ConfigError::MixedBus { bus } => write!(
                f,
                "bus {bus}: carries both CiA 402 drives and MIT motors; give each family its own bus"
            ),
            ConfigError::BadDataBitrate { bus } => write!(
                f,
                "bus {bus}: data_bitrate must be 0 (classic CAN) or at least the nominal bitrate"
            ),
            ConfigError::BadReplyId { joint, id } => write!(
                f,
                "joint {joint}: reply id 0x{id:03X} must be in 0x001..=0x7FF and differ from every other command and reply id on its bus"
            ),
            ConfigError::MitRange { joint, what } => {
                write!(f, "joint {joint}: {what} outside the motor model's range")
            }
            ConfigError::BadReplyTimeout => f.write_str(
                "reply_timeout_ms must be at least two servo periods",
            ),
        }
    }
}

impl core::error::Error for ConfigError {}

/// A joint with its group and global index, as [`RobotConfig::joints`] yields them.
#[derive(Clone, Copy, Debug)]
pub struct JointRef<'a> {
    /// Index over all joints of the robot (the DoF index in chunks).
    pub index: usize,
    /// The joint's group.
    pub group: &'a GroupConfig,
    /// The joint.
    pub joint: &'a JointConfig,
}

impl RobotConfig {
    /// An empty configuration with the paper's timing: 250 Hz servo, 10 Hz frames, H = 24,
    /// s = 4, d_est = 8, 70 % bus load.
    #[must_use]
    pub const fn new() -> RobotConfig {
        RobotConfig {
            buses: Slots::new(BusConfig::UNUSED),
            groups: Slots::new(GroupConfig::new(Name::EMPTY, Component::Arm, 0)),
            servo_hz: 250,
            frame_hz: 10,
            h: 24,
            s: 4,
            d_est: 8,
            delay_mode: DelayMode::Fixed,
            max_bus_load: 0.70,
            upstream_timeout_ms: 2_000,
            heartbeat_timeout_ms: 350,
            drive_heartbeat_ms: 100,
            master_node: 127,
            master_heartbeat_ms: 100,
            max_chunk_age_ms: 3_000,
            future_tolerance_ms: 5,
            reply_timeout_ms: 50,
        }
    }

    /// Adds a bus and returns its index; gives it back if the table is full.
    pub const fn push_bus(&mut self, bus: BusConfig) -> Result<u8, BusConfig> {
        self.buses.push(bus)
    }

    /// Adds a group and returns its index; gives it back if the table is full
    /// (heapless-style, so it is large).
    #[allow(clippy::result_large_err)]
    pub const fn push_group(&mut self, group: GroupConfig) -> Result<u8, GroupConfig> {
        self.groups.push(group)
    }

    /// The buses.
    #[must_use]
    pub fn buses(&self) -> &[BusConfig] {
        self.buses.as_slice()
    }

    /// The groups.
    #[must_use]
    pub fn groups(&self) -> &[GroupConfig] {
        self.groups.as_slice()
    }

    /// The groups, to change in place.
    pub fn groups_mut(&mut self) -> &mut [GroupConfig] {
        self.groups.as_mut_slice()
    }

    /// Every joint, in DoF order (groups in order, joints in order).
    pub fn joints(&self) -> impl Iterator<Item = JointRef<'_>> {
        self.groups()
            .iter()
            .flat_map(|g| g.joints().iter().map(move |j| (g, j)))
            .enumerate()
            .map(|(index, (group, joint))| JointRef {
                index,
                group,
                joint,
            })
    }

    /// Total DoF.
    #[must_use]
    pub fn dof(&self) -> usize {
        self.groups().iter().map(GroupConfig::dof).sum()
    }

    /// Servo ticks per frame, Δ/δ.
    #[must_use]
    pub const fn ticks_per_frame(&self) -> u32 {
        match self.servo_hz.checked_div(self.frame_hz) {
            Some(n) => n,
            None => 0,
        }
    }

    /// The servo period δ in microseconds.
    #[must_use]
    pub const fn servo_period_us(&self) -> u64 {
        if self.servo_hz == 0 {
            0
        } else {
            1_000_000 / self.servo_hz as u64
        }
    }

    /// The frame period Δ in microseconds.
    #[must_use]
    pub const fn frame_period_us(&self) -> u64 {
        if self.frame_hz == 0 {
            0
        } else {
            1_000_000 / self.frame_hz as u64
        }
    }

    /// `true` if bus `index` carries MIT motors.
    #[must_use]
    pub fn is_mit_bus(&self, index: usize) -> bool {
        self.joints()
            .any(|j| usize::from(j.group.bus) == index && j.joint.mit().is_some())
    }

    /// The worst-case load of bus `index` per servo cycle (`None` for an unknown bus or
    /// zero rates). A CiA 402 bus: one SYNC, and per node its RPDO1 and TPDOs, every node
    /// counted with the longest PDO lengths on the bus; the master's heartbeat, one frame
    /// per `master_heartbeat_ms`, is below a servo cycle's rounding and not counted. An MIT
    /// bus: per motor a command and its reply, CAN FD frames with bit-rate switch on an FD
    /// bus.
    #[must_use]
    pub fn bus_load(&self, index: usize) -> Option<BusLoad> {
        let bus = self.buses().get(index)?;
        let period = NonZeroU32::new(u32::try_from(self.servo_period_us()).ok()?)?;
        let mut nodes = 0usize;
        let mut longest = [0u8; 3];
        for j in self.joints().filter(|j| usize::from(j.group.bus) == index) {
            nodes += 1;
            for (l, (_, m)) in longest.iter_mut().zip(j.joint.pdo.pdos()) {
                *l = (*l).max(m.byte_len() as u8);
            }
        }
        if self.is_mit_bus(index) {
            let mut cfg = LoadConfig::csp(
                BusName::new(bus.name.as_str())?,
                NonZeroU32::new(bus.bitrate)?,
                period,
                u8::try_from(nodes).ok()?,
            );
            cfg.frames = CycleFrames::mit(bus.is_fd());
            cfg.data_bitrate = NonZeroU32::new(bus.data_bitrate);
            return Some(cfg.load());
        }
        let [rpdo, tpdo1, tpdo2] = longest;
        let mut per_node: heapless::Vec<u8, 3> = heapless::Vec::new();
        for (len, used) in [(rpdo, true), (tpdo1, tpdo1 > 0), (tpdo2, tpdo2 > 0)] {
            if used {
                per_node.push(len).ok()?;
            }
        }
        let mut cfg = LoadConfig::csp(
            BusName::new(bus.name.as_str())?,
            NonZeroU32::new(bus.bitrate)?,
            period,
            u8::try_from(nodes).ok()?,
        );
        cfg.frames = CycleFrames::new(Some(0), &per_node)?;
        Some(cfg.load())
    }

    /// Checks everything the controller relies on; the first problem found is returned.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.buses.len() == 0 || self.groups.len() == 0 {
            return Err(ConfigError::Empty);
        }
        if self.servo_hz == 0
            || self.frame_hz == 0
            || !self.servo_hz.is_multiple_of(self.frame_hz)
            || !1_000_000u32.is_multiple_of(self.servo_hz)
            || u32::try_from(self.servo_period_us())
                .ok()
                .and_then(seam_can_protocol::sdo::interpolation_period_for)
                .is_none()
        {
            return Err(ConfigError::BadRates);
        }
        if self.h == 0 || self.h > MAX_H || self.s == 0 {
            return Err(ConfigError::BadHorizon { h: self.h });
        }
        if self.h <= self.s + self.d_est {
            return Err(ConfigError::HorizonTooShort {
                h: self.h,
                s: self.s,
                d_est: self.d_est,
            });
        }
        if self.dof() > MAX_DOF {
            return Err(ConfigError::TooManyDof);
        }
        for g in self.groups() {
            if g.dof() == 0 {
                return Err(ConfigError::EmptyGroup { group: g.name });
            }
            if usize::from(g.bus) >= self.buses().len() {
                return Err(ConfigError::UnknownBus { group: g.name });
            }
        }
        for (i, bus) in self.buses().iter().enumerate() {
            if bus.data_bitrate != 0 && bus.data_bitrate < bus.bitrate {
                return Err(ConfigError::BadDataBitrate { bus: bus.name });
            }
            let on_bus = || self.joints().filter(move |j| usize::from(j.group.bus) == i);
            if on_bus().any(|j| j.joint.mit().is_some())
                && on_bus().any(|j| j.joint.mit().is_none())
            {
                return Err(ConfigError::MixedBus { bus: bus.name });
            }
        }
        for j in self.joints() {
            let joint = j.joint;
            if joint.limits.validate().is_err() {
                return Err(ConfigError::BadLimits { joint: joint.name });
            }
            if let Some(m) = joint.mit() {
                self.validate_mit(j, m)?;
            }
            let c = joint.counts_per_unit;
            let fits = |x: f64| (x * c).abs() < f64::from(i32::MAX);
            if !c.is_finite() || c == 0.0 || !fits(joint.limits.min) || !fits(joint.limits.max) {
                return Err(ConfigError::BadScale { joint: joint.name });
            }
            if let Err(error) = joint.pdo.validate() {
                return Err(ConfigError::BadPdo {
                    joint: joint.name,
                    error,
                });
            }
            if joint.node == 0 || joint.node > 127 {
                return Err(ConfigError::BadNode {
                    joint: joint.name,
                    node: joint.node,
                });
            }
            let dup = self
                .joints()
                .take(j.index)
                .any(|o| o.group.bus == j.group.bus && o.joint.node == joint.node);
            if dup {
                let bus = self
                    .buses()
                    .get(usize::from(j.group.bus))
                    .map_or(Name::EMPTY, |b| b.name);
                return Err(ConfigError::DuplicateNode {
                    bus,
                    node: joint.node,
                });
            }
        }
        // The timeout allows at least one lost beat.
        let beat =
            |ms: u32| ms > 0 && ms <= u32::from(u16::MAX) && 2 * ms <= self.heartbeat_timeout_ms;
        if !beat(self.drive_heartbeat_ms) || !beat(self.master_heartbeat_ms) {
            return Err(ConfigError::BadHeartbeat);
        }
        if u64::from(self.reply_timeout_ms) * 1000 < 2 * self.servo_period_us() {
            return Err(ConfigError::BadReplyTimeout);
        }
        if self.master_node == 0
            || self.master_node > 127
            || self
                .joints()
                .any(|j| j.joint.mit().is_none() && j.joint.node == self.master_node)
        {
            return Err(ConfigError::BadMasterNode {
                node: self.master_node,
            });
        }
        for (i, bus) in self.buses().iter().enumerate() {
            let load = self.bus_load(i).map_or(f64::INFINITY, |l| l.fraction);
            // NaN load or limit counts as over.
            if load.partial_cmp(&self.max_bus_load) != Some(core::cmp::Ordering::Less)
                && load != self.max_bus_load
            {
                return Err(ConfigError::BusOverloaded {
                    bus: bus.name,
                    load,
                    max: self.max_bus_load,
                });
            }
        }
        Ok(())
    }

    /// The checks of an MIT joint: its reply id and its gains and limits against its model.
    fn validate_mit(&self, j: JointRef<'_>, m: &MitJoint) -> Result<(), ConfigError> {
        let joint = j.joint;
        let r = m.model.ranges();
        let range = |what| ConfigError::MitRange {
            joint: joint.name,
            what,
        };
        let within = |x: f32, lo: f32, hi: f32| x.is_finite() && x >= lo && x <= hi;
        if !within(m.kp, 0.0, r.kp_max()) {
            return Err(range(MitRangeField::Kp));
        }
        if !within(m.kd, 0.0, r.kd_max()) {
            return Err(range(MitRangeField::Kd));
        }
        if !within(m.torque, -r.t_max(), r.t_max()) {
            return Err(range(MitRangeField::Torque));
        }
        let p_max = f64::from(r.p_max());
        if joint.limits.min < -p_max || joint.limits.max > p_max {
            return Err(range(MitRangeField::Position));
        }
        if joint.limits.vmax > f64::from(r.v_max()) {
            return Err(range(MitRangeField::Velocity));
        }
        let taken = self
            .joints()
            .filter(|o| o.group.bus == j.group.bus && o.index != j.index)
            .any(|o| {
                u16::from(o.joint.node) == m.reply_id
                    || o.joint.mit().is_some_and(|om| om.reply_id == m.reply_id)
            });
        if m.reply_id == 0 || m.reply_id > 0x7FF || taken || m.reply_id == u16::from(joint.node) {
            return Err(ConfigError::BadReplyId {
                joint: joint.name,
                id: m.reply_id,
            });
        }
        Ok(())
    }

    /// The default robot, like the study's bimanual platform: `arm_left` 7 and `arm_right` 7
    /// (rad), `torso` 2 (lift in m, pitch in rad), `head` 2 (rad), `gripper_left` 1 and
    /// `gripper_right` 1 (0–100 %): 20 DoF on three 1 Mbit/s buses (`can0` left arm, `can1`
    /// right arm, `can2` torso, head and grippers); 250 Hz servo, 10 Hz frames, H = 24, s = 4,
    /// d_est = 8.
    #[must_use]
    pub const fn bimanual() -> RobotConfig {
        const RAD_COUNTS: f64 = 524_288.0 / (2.0 * core::f64::consts::PI); // 19-bit encoder
        const fn lim(min: f64, max: f64, vmax: f64, amax: f64, jmax: f64) -> JointLimits {
            JointLimits {
                min,
                max,
                vmax,
                amax,
                jmax,
            }
        }
        /// A CiA 402 drive in CSP.
        const fn joint(name: Name, node: u8, unit: Unit, cpu: f64, l: JointLimits) -> JointConfig {
            JointConfig {
                name,
                node,
                unit,
                counts_per_unit: cpu,
                limits: l,
                pdo: PdoLayout::CSP,
                drive: DriveKind::Cia402,
            }
        }
        const fn name(s: &str) -> Name {
            match Name::new(s) {
                Some(n) => n,
                None => Name::EMPTY,
            }
        }
        #[allow(clippy::indexing_slicing)] // const fn; i < 7 = ARM.len()
        const fn arm(side: &str, bus: u8) -> GroupConfig {
            // Shoulder joints carry more inertia than the wrist: lower limits.
            const ARM: [JointLimits; 7] = [
                lim(-3.0, 3.0, 2.0, 10.0, 100.0),
                lim(-2.0, 2.0, 2.0, 10.0, 100.0),
                lim(-3.0, 3.0, 2.0, 10.0, 100.0),
                lim(-2.5, 2.5, 2.5, 12.0, 120.0),
                lim(-3.0, 3.0, 3.0, 15.0, 150.0),
                lim(-2.0, 2.0, 3.0, 15.0, 150.0),
                lim(-3.0, 3.0, 3.0, 15.0, 150.0),
            ];
            let mut g = GroupConfig::new(name(side), Component::Arm, bus);
            let mut i = 0;
            while i < 7 {
                let n = i as u8 + 1;
                let name = match Name::with_index(side, n) {
                    Some(name) => name,
                    None => Name::EMPTY,
                };
                let _ = g.push(joint(name, n, Unit::Rad, RAD_COUNTS, ARM[i]));
                i += 1;
            }
            g
        }
        const fn gripper(n: &str, node: u8) -> GroupConfig {
            let mut g = GroupConfig::new(name(n), Component::Gripper, 2);
            let limits = lim(0.0, 100.0, 200.0, 2_000.0, 20_000.0);
            let _ = g.push(joint(name(n), node, Unit::Percent, 100.0, limits));
            g
        }
        let mut r = RobotConfig::new();
        let _ = r.push_bus(BusConfig::classic(name("can0"), 1_000_000));
        let _ = r.push_bus(BusConfig::classic(name("can1"), 1_000_000));
        let _ = r.push_bus(BusConfig::classic(name("can2"), 1_000_000));
        let _ = r.push_group(arm("arm_left", 0));
        let _ = r.push_group(arm("arm_right", 1));
        let mut torso = GroupConfig::new(name("torso"), Component::Torso, 2);
        let lift = lim(0.0, 0.5, 0.2, 1.0, 10.0);
        let _ = torso.push(joint(name("torso_lift"), 1, Unit::M, 1.0e6, lift));
        let pitch = lim(-0.5, 0.5, 0.5, 2.0, 20.0);
        let _ = torso.push(joint(name("torso_pitch"), 2, Unit::Rad, RAD_COUNTS, pitch));
        let _ = r.push_group(torso);
        let mut head = GroupConfig::new(name("head"), Component::Head, 2);
        let pan = lim(-1.5, 1.5, 2.0, 10.0, 100.0);
        let _ = head.push(joint(name("head_pan"), 3, Unit::Rad, RAD_COUNTS, pan));
        let tilt = lim(-1.0, 1.0, 2.0, 10.0, 100.0);
        let _ = head.push(joint(name("head_tilt"), 4, Unit::Rad, RAD_COUNTS, tilt));
        let _ = r.push_group(head);
        let _ = r.push_group(gripper("gripper_left", 5));
        let _ = r.push_group(gripper("gripper_right", 6));
        r
    }
}

impl Default for RobotConfig {
    fn default() -> Self {
        RobotConfig::bimanual()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn full_tables_give_the_item_back_and_keep_what_they_hold() {
        let mut g = GroupConfig::new(Name::EMPTY, Component::Arm, 0);
        for i in 0..MAX_GROUP_DOF {
            let joint = JointConfig {
                node: i as u8 + 1,
                ..JointConfig::UNUSED
            };
            assert_eq!(g.push(joint), Ok(i as u8));
        }
        let extra = JointConfig {
            node: 99,
            ..JointConfig::UNUSED
        };
        assert_eq!(g.push(extra), Err(extra));
        assert_eq!(g.dof(), MAX_GROUP_DOF);
        let nodes: Vec<u8> = g.joints().iter().map(|j| j.node).collect();
        assert_eq!(nodes, (1..=MAX_GROUP_DOF as u8).collect::<Vec<_>>());
        g.joints_mut()[0].node = 42;
        assert_eq!(g.joints()[0].node, 42);

        let mut r = RobotConfig::new();
        assert!(r.buses().is_empty() && r.groups().is_empty());
        for i in 0..MAX_BUSES {
            assert_eq!(
                r.push_bus(BusConfig::classic(Name::EMPTY, 1_000_000)),
                Ok(i as u8)
            );
        }
        assert!(r.push_bus(BusConfig::UNUSED).is_err());
        assert_eq!(r.buses().len(), MAX_BUSES);
        for i in 0..MAX_GROUPS {
            assert_eq!(r.push_group(g), Ok(i as u8));
        }
        assert!(r.push_group(g).is_err());
        assert_eq!(r.groups().len(), MAX_GROUPS);
        assert_eq!(r.dof(), MAX_GROUPS * MAX_GROUP_DOF);
        r.groups_mut()[1].bus = 3;
        assert_eq!(r.groups()[1].bus, 3);
    }
}
