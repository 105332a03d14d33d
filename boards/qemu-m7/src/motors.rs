//! A minimal MIT motor per joint: it answers every frame on its command id with a reply on
//! its reply id, as a Damiao motor does.
//!
//! Enable (`FF … FC`) sets its state to enabled, disable (`… FD`) and clear error (`… FB`)
//! to disabled, set zero (`… FE`) zeroes its position; an MIT command, while enabled, moves
//! it to the commanded position and velocity at once (a perfect servo). The reply carries
//! byte 0 = state << 4 | command id & 0xF, the position, velocity, no torque, and MOSFET
//! and rotor temperatures ([`MitReply::encode`]).

use seam_can_protocol::{DamiaoCommand, DamiaoState, MitCommand, MitRanges, MitReply};
use seam_controller::config::{RobotConfig, MAX_DOF};
use seam_hal::embedded_can::Frame as _;
use seam_hal::CanFrame;

struct Motor {
    bus: u8,
    command_id: u16,
    reply_id: u16,
    ranges: MitRanges,
    state: DamiaoState,
    p: f32,
    v: f32,
    /// A damping-only command (kp 0) came since [`Motors::clear_damped`].
    damped: bool,
}

/// Every joint's motor.
pub struct Motors {
    motors: heapless::Vec<Motor, MAX_DOF>,
    /// Frames answered.
    pub replies: u32,
    /// Frames no motor took (another id, or not 8 bytes).
    pub ignored: u32,
    /// Damping-only commands (kp 0: what an e-stop sends) taken since [`Motors::clear_damped`].
    pub damping: u32,
}

impl Motors {
    /// One disabled motor at position 0 per MIT joint of `config`.
    pub fn new(config: &RobotConfig) -> Self {
        let mut motors = heapless::Vec::new();
        for j in config.joints() {
            if let Some(m) = j.joint.mit() {
                let _ = motors.push(Motor {
                    bus: j.group.bus,
                    command_id: u16::from(j.joint.node),
                    reply_id: m.reply_id,
                    ranges: m.model.ranges(),
                    state: DamiaoState::Disabled,
                    p: 0.0,
                    v: 0.0,
                    damped: false,
                });
            }
        }
        Motors {
            motors,
            replies: 0,
            ignored: 0,
            damping: 0,
        }
    }

    /// Forgets which motors got a damping-only command, and how many came.
    pub fn clear_damped(&mut self) {
        self.damping = 0;
        for m in self.motors.iter_mut() {
            m.damped = false;
        }
    }

    /// Did every motor get a damping-only command since [`Motors::clear_damped`]?
    pub fn all_damped(&self) -> bool {
        self.motors.iter().all(|m| m.damped)
    }

    /// The reply to `frame`, sent on bus `bus`, if a motor takes it.
    pub fn answer(&mut self, bus: u8, frame: &CanFrame) -> Option<CanFrame> {
        let id = frame.standard_id();
        let Some(m) = self
            .motors
            .iter_mut()
            .find(|m| m.bus == bus && Some(m.command_id) == id)
        else {
            self.ignored += 1;
            return None;
        };
        let data = frame.data();
        if data.len() != 8 {
            self.ignored += 1;
            return None;
        }
        match DamiaoCommand::of(data) {
            Some(DamiaoCommand::Enable) => m.state = DamiaoState::Enabled,
            Some(DamiaoCommand::Disable | DamiaoCommand::ClearError) => {
                m.state = DamiaoState::Disabled;
            }
            Some(DamiaoCommand::SetZero) => m.p = 0.0,
            None => {
                if let (Ok(c), DamiaoState::Enabled) =
                    (MitCommand::unpack(data, &m.ranges), m.state)
                {
                    m.p = c.p;
                    m.v = c.v;
                    if c.kp == 0.0 {
                        m.damped = true;
                        self.damping += 1;
                    }
                }
            }
        }
        let reply = MitReply {
            id: (m.state.nibble() << 4) | (m.command_id & 0xF) as u8,
            p: m.p,
            v: m.v,
            t: 0.0,
            temperature: Some(35),
            status: Some(30),
        };
        let mut buf = [0u8; 8];
        let n = reply.encode(&m.ranges, &mut buf).ok()?;
        let f = CanFrame::new_standard(m.reply_id, buf.get(..n)?)?;
        let f = f.with_format(frame.is_fd(), frame.bit_rate_switch())?;
        self.replies += 1;
        Some(f)
    }
}
