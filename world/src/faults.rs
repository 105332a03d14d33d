//! Faults injected into a closed-loop run at a virtual time, with the controller in the
//! loop: `KIND@SECONDS[:ARG[:ARG]]`, as `seam sim --fault` takes them.
//!
//! | spec | what happens from then on |
//! |---|---|
//! | `bus-off@T:BUS` | the controller's port on `BUS` is bus-off (sends and hears nothing) |
//! | `frame-loss@T:BUS:P` | every frame on `BUS` reaches no receiver with probability `P` |
//! | `frame-corrupt@T:BUS:P` | every transmission on `BUS` is corrupted with probability `P` (retransmitted, up to 16 attempts) |
//! | `babble@T:BUS` | a node floods `BUS` with the highest-priority id (0x001) |
//! | `heartbeat-stop@T:JOINT` | the drive of `JOINT` stops its heartbeat, everything else working |
//! | `drive-fault@T:JOINT:KIND` | the drive of `JOINT` faults: `over-temperature`, `encoder-loss`, `silent`, or `reboot` (it power-cycles and boots with its shipped defaults) |
//! | `estop@T` | the e-stop input is asserted (and stays) |
//! | `policy-crash@T` | the policy host stops: it neither reads nor sends |
//! | `link-down@T:SECONDS` | every datagram is lost for `SECONDS` |
//! | `clock-step@T:MS` | the policy host's clock jumps by `MS` milliseconds (may be negative) |
//! | `reset@T` | not a fault: the operator's fault reset (`Controller::reset_faults`) |
//!
//! `BUS` is a bus's name or index, `JOINT` a joint's name or index (`seam config show`).
//! The reaction to each is documented in the README's fault table; `seam faults` runs them.

use core::str::FromStr;

use seam_controller::config::RobotConfig;
use seam_controller::{Method, SafetyState};
use seam_sim_bus::drive::InjectedFault;
use serde::Serialize;

use crate::sim::{run_observed, ChunkSource, SimOptions, SimReport};

/// What goes wrong.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum FaultKind {
    /// The controller's port on bus `bus` goes bus-off.
    BusOff {
        /// Bus index.
        bus: usize,
    },
    /// Frames on `bus` are lost with probability `p`.
    FrameLoss {
        /// Bus index.
        bus: usize,
        /// Drop probability.
        p: f64,
    },
    /// Transmissions on `bus` are corrupted with probability `p`.
    FrameCorrupt {
        /// Bus index.
        bus: usize,
        /// Corruption probability.
        p: f64,
    },
    /// A node floods `bus` with the highest-priority id.
    Babble {
        /// Bus index.
        bus: usize,
    },
    /// The drive of `joint` stops its heartbeat.
    HeartbeatStop {
        /// Joint index.
        joint: usize,
    },
    /// The drive of `joint` faults.
    DriveFault {
        /// Joint index.
        joint: usize,
        /// How.
        fault: InjectedFault,
    },
    /// The e-stop input is asserted.
    EStop,
    /// The policy host stops.
    PolicyCrash,
    /// Not a fault: the operator's fault reset (`Controller::reset_faults`; SIGUSR1 to
    /// `seam run`), refused while the e-stop is asserted.
    Reset,
    /// Every datagram is lost for `seconds`.
    LinkDown {
        /// Duration, s.
        seconds: f64,
    },
    /// The policy host's clock jumps by `ms`.
    ClockStep {
        /// The jump, ms.
        ms: i64,
    },
}

/// One fault at a virtual time.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Fault {
    /// Seconds from the start of the run.
    pub at: f64,
    /// What.
    pub kind: FaultKind,
}

/// A fault as written, its targets not yet resolved against a robot.
#[derive(Clone, Debug, PartialEq)]
pub struct FaultSpec {
    kind: String,
    at: f64,
    args: Vec<String>,
}

/// Why a fault spec was refused.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct FaultError(String);

fn err(s: impl Into<String>) -> FaultError {
    FaultError(s.into())
}

/// The kinds, as written.
pub const KINDS: [&str; 11] = [
    "bus-off",
    "frame-loss",
    "frame-corrupt",
    "babble",
    "heartbeat-stop",
    "drive-fault",
    "estop",
    "policy-crash",
    "link-down",
    "clock-step",
    "reset",
];

/// Every `--fault` argument of `specs` parsed and resolved against `config`.
///
/// # Errors
/// The first one that does not parse or resolve, with what is wrong.
pub fn resolve_all(specs: &[String], config: &RobotConfig) -> Result<Vec<Fault>, String> {
    specs
        .iter()
        .map(|f| {
            f.parse::<FaultSpec>()
                .and_then(|s| s.resolve(config))
                .map_err(|e| format!("--fault {f}: {e}"))
        })
        .collect()
}

impl FromStr for FaultSpec {
    type Err = FaultError;

    fn from_str(s: &str) -> Result<Self, FaultError> {
        let (kind, rest) = s
            .split_once('@')
            .ok_or_else(|| err(format!("{s:?}: expected KIND@SECONDS[:ARG...]")))?;
        if !KINDS.contains(&kind) {
            return Err(err(format!(
                "{s:?}: unknown fault {kind:?} (one of {})",
                KINDS.join(", ")
            )));
        }
        let mut parts = rest.split(':');
        let at: f64 = parts
            .next()
            .and_then(|t| t.parse().ok())
            .filter(|t: &f64| t.is_finite() && *t >= 0.0)
            .ok_or_else(|| err(format!("{s:?}: the time must be seconds ≥ 0")))?;
        Ok(FaultSpec {
            kind: kind.to_string(),
            at,
            args: parts.map(str::to_string).collect(),
        })
    }
}

impl FaultSpec {
    /// The fault for `config`: bus and joint names resolved, arguments checked.
    ///
    /// # Errors
    /// [`FaultError`] naming what is wrong.
    pub fn resolve(&self, config: &RobotConfig) -> Result<Fault, FaultError> {
        let want = |n: usize| -> Result<(), FaultError> {
            if self.args.len() == n {
                Ok(())
            } else {
                Err(err(format!(
                    "{}: takes {n} argument(s) after the time, got {}",
                    self.kind,
                    self.args.len()
                )))
            }
        };
        let arg = |i: usize| self.args.get(i).map_or("", String::as_str);
        let bus = |s: &str| -> Result<usize, FaultError> {
            let buses = config.buses();
            buses
                .iter()
                .position(|b| b.name.as_str() == s)
                .or_else(|| s.parse().ok().filter(|i| *i < buses.len()))
                .ok_or_else(|| err(format!("{}: no bus {s:?}", self.kind)))
        };
        let joint = |s: &str| -> Result<usize, FaultError> {
            config
                .joints()
                .position(|j| j.joint.name.as_str() == s)
                .or_else(|| s.parse().ok().filter(|i| *i < config.dof()))
                .ok_or_else(|| err(format!("{}: no joint {s:?}", self.kind)))
        };
        let probability = |s: &str| -> Result<f64, FaultError> {
            s.parse()
                .ok()
                .filter(|p: &f64| (0.0..=1.0).contains(p))
                .ok_or_else(|| err(format!("{}: {s:?} is not a probability", self.kind)))
        };
        let kind = match self.kind.as_str() {
            "bus-off" => {
                want(1)?;
                FaultKind::BusOff { bus: bus(arg(0))? }
            }
            "frame-loss" => {
                want(2)?;
                FaultKind::FrameLoss {
                    bus: bus(arg(0))?,
                    p: probability(arg(1))?,
                }
            }
            "frame-corrupt" => {
                want(2)?;
                FaultKind::FrameCorrupt {
                    bus: bus(arg(0))?,
                    p: probability(arg(1))?,
                }
            }
            "babble" => {
                want(1)?;
                FaultKind::Babble { bus: bus(arg(0))? }
            }
            "heartbeat-stop" => {
                want(1)?;
                FaultKind::HeartbeatStop {
                    joint: joint(arg(0))?,
                }
            }
            "drive-fault" => {
                want(2)?;
                let fault = match arg(1) {
                    "over-temperature" => InjectedFault::OverTemperature,
                    "encoder-loss" => InjectedFault::EncoderLoss,
                    "silent" => InjectedFault::Silent,
                    "reboot" => InjectedFault::Reboot,
                    other => {
                        return Err(err(format!(
                            "drive-fault: {other:?} is not over-temperature, encoder-loss, silent or reboot"
                        )))
                    }
                };
                FaultKind::DriveFault {
                    joint: joint(arg(0))?,
                    fault,
                }
            }
            "estop" => {
                want(0)?;
                FaultKind::EStop
            }
            "policy-crash" => {
                want(0)?;
                FaultKind::PolicyCrash
            }
            "reset" => {
                want(0)?;
                FaultKind::Reset
            }
            "link-down" => {
                want(1)?;
                let seconds = arg(0)
                    .parse()
                    .ok()
                    .filter(|s: &f64| s.is_finite() && *s > 0.0)
                    .ok_or_else(|| err("link-down: the duration must be seconds > 0"))?;
                FaultKind::LinkDown { seconds }
            }
            "clock-step" => {
                want(1)?;
                let ms = arg(0)
                    .parse()
                    .map_err(|_| err("clock-step: the step must be whole milliseconds"))?;
                FaultKind::ClockStep { ms }
            }
            other => return Err(err(format!("unknown fault {other:?}"))),
        };
        Ok(Fault { at: self.at, kind })
    }
}

/// What a run with one fault did.
#[derive(Clone, Debug, Serialize)]
pub struct FaultRun {
    /// The fault as written.
    pub spec: String,
    /// The first state the supervisor entered after the fault (if it left running).
    pub reaction: Option<String>,
    /// From the fault to that state, ms.
    pub reaction_ms: Option<f64>,
    /// From the fault to the first tick at rest (holding or latched, the commands still),
    /// ms; `None` if the robot kept moving.
    pub rest_ms: Option<f64>,
    /// Running again after the reaction (recovered).
    pub recovered: bool,
    /// The run's report (its end: the requested stop).
    pub report: SimReport,
}

/// One fault of every kind on `config`, with targets it has: the catalogue `seam faults`
/// runs, at `at` seconds.
#[must_use]
pub fn catalogue(config: &RobotConfig, at: f64) -> Vec<String> {
    let bus = |i: usize| {
        config
            .buses()
            .get(i.min(config.buses().len().saturating_sub(1)))
            .map_or_else(|| "0".to_string(), |b| b.name.as_str().to_string())
    };
    let joint = |i: usize| {
        config
            .joints()
            .nth(i.min(config.dof().saturating_sub(1)))
            .map_or_else(|| "0".to_string(), |j| j.joint.name.as_str().to_string())
    };
    vec![
        format!("bus-off@{at}:{}", bus(1)),
        format!("frame-loss@{at}:{}:0.2", bus(0)),
        format!("frame-corrupt@{at}:{}:0.2", bus(0)),
        format!("babble@{at}:{}", bus(0)),
        format!("heartbeat-stop@{at}:{}", joint(3)),
        format!("drive-fault@{at}:{}:over-temperature", joint(3)),
        format!("drive-fault@{at}:{}:encoder-loss", joint(5)),
        format!("drive-fault@{at}:{}:silent", joint(1)),
        format!("drive-fault@{at}:{}:reboot", joint(2)),
        format!("estop@{at}"),
        format!("policy-crash@{at}"),
        format!("link-down@{at}:2"),
        format!("clock-step@{at}:250"),
        format!("clock-step@{at}:-250"),
    ]
}

/// Runs `method` on `config` for `seconds` with the fault `spec`, chunks from `source`.
///
/// # Errors
/// [`FaultError`] if the spec does not parse or names what `config` lacks.
pub fn run_fault(
    config: &RobotConfig,
    method: Method,
    seed: u64,
    seconds: f64,
    spec: &str,
    source: &mut dyn ChunkSource,
) -> Result<FaultRun, FaultError> {
    let fault = spec.parse::<FaultSpec>()?.resolve(config)?;
    let mut opts = SimOptions::new(method, seconds, seed);
    opts.faults = vec![fault];
    let mut prev: Option<Vec<f64>> = None;
    let (mut reaction, mut reaction_t, mut rest_t) = (None, None, None);
    let mut recovered = false;
    let mut start = None;
    let out = run_observed(config, &opts, source, &mut |v| {
        let t0 = *start.get_or_insert(v.t);
        let since = (v.t - t0).as_secs_f64();
        let still = prev.as_deref() == Some(v.command);
        prev = Some(v.command.to_vec());
        if since < fault.at {
            return;
        }
        if since >= seconds {
            // The run's own end: the requested stop is no reaction to the fault.
            return;
        }
        if reaction.is_none() && v.state != SafetyState::Running {
            reaction = Some(v.state);
            reaction_t = Some(since);
        }
        let at_rest = matches!(v.state, SafetyState::Holding(_) | SafetyState::Fault(_));
        if rest_t.is_none() && at_rest && still {
            rest_t = Some(since);
        }
        if reaction.is_some() && v.state == SafetyState::Running {
            recovered = true;
        }
    });
    let ms = |t: Option<f64>| t.map(|t| (t - fault.at) * 1e3);
    Ok(FaultRun {
        spec: spec.to_string(),
        reaction: reaction.map(|s| s.to_string()),
        reaction_ms: ms(reaction_t),
        rest_ms: ms(rest_t),
        recovered,
        report: out.report,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn resolve(s: &str) -> Result<Fault, FaultError> {
        s.parse::<FaultSpec>()?.resolve(&RobotConfig::bimanual())
    }

    #[test]
    fn every_kind_parses_and_bad_ones_say_why() {
        let c = RobotConfig::bimanual();
        let bus1 = c.buses()[1].name.as_str().to_string();
        let j3 = c.joints().nth(3).unwrap().joint.name.as_str().to_string();
        assert_eq!(
            resolve(&format!("bus-off@2.5:{bus1}")),
            Ok(Fault {
                at: 2.5,
                kind: FaultKind::BusOff { bus: 1 }
            })
        );
        assert_eq!(
            resolve("frame-loss@1:0:0.25").unwrap().kind,
            FaultKind::FrameLoss { bus: 0, p: 0.25 }
        );
        assert_eq!(
            resolve(&format!("drive-fault@4:{j3}:encoder-loss"))
                .unwrap()
                .kind,
            FaultKind::DriveFault {
                joint: 3,
                fault: InjectedFault::EncoderLoss
            }
        );
        assert_eq!(resolve("estop@3").unwrap().kind, FaultKind::EStop);
        assert_eq!(
            resolve("clock-step@3:-250").unwrap().kind,
            FaultKind::ClockStep { ms: -250 }
        );
        for bad in [
            "bus-off",
            "bus-off@x:0",
            "bus-off@-1:0",
            "bus-off@1",
            "bus-off@1:nope",
            "frame-loss@1:0:1.5",
            "drive-fault@1:0:melted",
            "estop@1:extra",
            "link-down@1:0",
            "meteor@1",
            "heartbeat-stop@1:99",
        ] {
            let e = resolve(bad).unwrap_err();
            assert!(!e.0.is_empty(), "{bad}");
        }
    }
}
