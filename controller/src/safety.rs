//! The safety supervisor: the controller's explicit states and what moves it between them.
//!
//! | state | the robot | left when |
//! |---|---|---|
//! | `Enabling` | drives being started and enabled; targets = actual positions | all drives enabled → `Holding` |
//! | `Holding` | at rest, holding position | a new chunk becomes the plan → `Running` |
//! | `Running` | following the plan through the jerk limiter | plan exhausted (underrun) or upstream silent → `Stopping` |
//! | `Stopping` | jerk-limited stop | at rest → `Holding`; a new chunk (after an underrun) → `Running` |
//! | `Fault` | jerk-limited stop, then hold; latched | [`Supervisor::reset`] → `Enabling` |
//!
//! A drive fault, EMCY or lost heartbeat is a `Fault` from any state. The e-stop input is a
//! `Fault` too, and additionally puts every drive into its own quick stop at once.
//!
//! A requested stop ([`Supervisor::request_stop`]) is the operator's orderly stop: `Running`
//! and `Stopping` go to `Stopping(Requested)`, `Holding` to `Holding(Requested)`, and
//! `Stopping(Requested)` ends in `Holding(Requested)` at rest. The drives stay enabled and
//! hold position; nothing latches. While the request stands no chunk becomes the plan and no
//! request goes upstream; [`Supervisor::resume`] clears it, and the next chunk runs again.

use core::fmt;

use crate::drives::DriveFault;

/// Why the robot is stopping or holding.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StopReason {
    /// The plan ran out before a new chunk arrived.
    Underrun,
    /// Nothing valid came from upstream for longer than the timeout.
    UpstreamTimeout,
    /// Start-up: no chunk yet.
    Startup,
    /// A stop was requested ([`Supervisor::request_stop`]).
    Requested,
}

/// Why the controller is in `Fault`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FaultReason {
    /// A drive (by DoF index) reported or showed a fault.
    Drive {
        /// DoF index of the drive.
        dof: u8,
        /// What happened.
        fault: DriveFault,
    },
    /// The e-stop input was asserted.
    EStop,
}

/// The supervisor's state.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SafetyState {
    /// Starting and enabling the drives.
    Enabling,
    /// At rest, holding.
    Holding(StopReason),
    /// Following the plan.
    Running,
    /// Stopping under jerk limits.
    Stopping(StopReason),
    /// Latched fault.
    Fault(FaultReason),
}

impl SafetyState {
    /// Short lower-case name.
    #[must_use]
    pub const fn as_str(&self) -> &'static str {
        match self {
            SafetyState::Enabling => "enabling",
            SafetyState::Holding(_) => "holding",
            SafetyState::Running => "running",
            SafetyState::Stopping(_) => "stopping",
            SafetyState::Fault(_) => "fault",
        }
    }

    /// `true` if targets may follow the plan.
    #[must_use]
    pub const fn follows_plan(&self) -> bool {
        matches!(self, SafetyState::Running)
    }

    /// `true` if requests may be sent upstream.
    #[must_use]
    pub const fn may_request(&self) -> bool {
        matches!(
            self,
            SafetyState::Running | SafetyState::Holding(_) | SafetyState::Stopping(_)
        )
    }
}

impl fmt::Display for SafetyState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SafetyState::Holding(r) | SafetyState::Stopping(r) => {
                write!(f, "{} ({:?})", self.as_str(), r)
            }
            SafetyState::Fault(FaultReason::Drive { dof, fault }) => {
                write!(f, "fault (dof {dof}: {fault})")
            }
            SafetyState::Fault(FaultReason::EStop) => f.write_str("fault (e-stop)"),
            _ => f.write_str(self.as_str()),
        }
    }
}

/// What the supervisor sees this tick.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Observations {
    /// Every drive is enabled and fault-free.
    pub drives_enabled: bool,
    /// The first faulted drive, if any.
    pub drive_fault: Option<(u8, DriveFault)>,
    /// The e-stop input is asserted.
    pub estop: bool,
    /// Upstream has been silent past the timeout.
    pub upstream_silent: bool,
    /// A chunk became the plan since the last tick.
    pub new_plan: bool,
    /// The plan ran out.
    pub plan_exhausted: bool,
    /// Every limiter is at rest.
    pub at_rest: bool,
}

/// Counters of transitions.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SafetyCounters {
    /// Underruns (plan exhausted while running).
    pub underruns: u32,
    /// Upstream timeouts.
    pub timeouts: u32,
    /// Faults latched.
    pub faults: u32,
    /// E-stops.
    pub estops: u32,
    /// Stops requested.
    pub stops_requested: u32,
}

/// The supervisor.
#[derive(Clone, Copy, Debug)]
pub struct Supervisor {
    state: SafetyState,
    counters: SafetyCounters,
    stop_requested: bool,
}

impl Default for Supervisor {
    fn default() -> Self {
        Self::new()
    }
}

impl Supervisor {
    /// Starts in `Enabling`.
    #[must_use]
    pub const fn new() -> Self {
        Supervisor {
            state: SafetyState::Enabling,
            counters: SafetyCounters {
                underruns: 0,
                timeouts: 0,
                faults: 0,
                estops: 0,
                stops_requested: 0,
            },
            stop_requested: false,
        }
    }

    /// The state.
    #[must_use]
    pub const fn state(&self) -> SafetyState {
        self.state
    }

    /// Counters.
    #[must_use]
    pub const fn counters(&self) -> &SafetyCounters {
        &self.counters
    }

    /// `true` while a requested stop stands (from [`Supervisor::request_stop`] until
    /// [`Supervisor::resume`]).
    #[must_use]
    pub const fn stop_requested(&self) -> bool {
        self.stop_requested
    }

    /// `true` if requests may be sent upstream: the state allows it and no requested stop
    /// stands.
    #[must_use]
    pub const fn may_request(&self) -> bool {
        self.state.may_request() && !self.stop_requested
    }

    /// Requests an orderly stop: from the next [`Supervisor::update`] on, a moving robot
    /// stops under jerk limits and holds, and no chunk becomes the plan until
    /// [`Supervisor::resume`]. A fault stays latched; a stop already under way (an upstream
    /// timeout, an underrun) keeps its reason, so the final state says why the robot
    /// stopped first. Returns `true` if the request is new.
    pub fn request_stop(&mut self) -> bool {
        if self.stop_requested {
            return false;
        }
        self.stop_requested = true;
        self.counters.stops_requested = self.counters.stops_requested.saturating_add(1);
        self.state = match self.state {
            SafetyState::Running => SafetyState::Stopping(StopReason::Requested),
            SafetyState::Holding(StopReason::Startup) => {
                SafetyState::Holding(StopReason::Requested)
            }
            s => s,
        };
        true
    }

    /// Clears a requested stop: the state stays as it is (holding, or finishing the stop)
    /// until a new chunk becomes the plan. Returns `true` if a request stood.
    pub fn resume(&mut self) -> bool {
        core::mem::take(&mut self.stop_requested)
    }

    /// Leaves a latched fault (the caller resets the drives); refused while the e-stop is
    /// still asserted. Returns `true` if the state changed.
    pub fn reset(&mut self, estop: bool) -> bool {
        if estop || !matches!(self.state, SafetyState::Fault(_)) {
            return false;
        }
        self.state = SafetyState::Enabling;
        true
    }

    /// One tick; returns the new state.
    pub fn update(&mut self, o: &Observations) -> SafetyState {
        use SafetyState as S;
        if let S::Fault(_) = self.state {
            return self.state;
        }
        if o.estop {
            self.counters.estops = self.counters.estops.saturating_add(1);
            self.state = S::Fault(FaultReason::EStop);
            return self.state;
        }
        if let Some((dof, fault)) = o.drive_fault {
            self.counters.faults = self.counters.faults.saturating_add(1);
            self.state = S::Fault(FaultReason::Drive { dof, fault });
            return self.state;
        }
        if self.stop_requested {
            self.state = match self.state {
                S::Enabling if o.drives_enabled => S::Holding(StopReason::Requested),
                S::Running if o.at_rest => S::Holding(StopReason::Requested),
                S::Running => S::Stopping(StopReason::Requested),
                S::Stopping(r) if o.at_rest => S::Holding(r),
                S::Holding(StopReason::Startup) => S::Holding(StopReason::Requested),
                s => s,
            };
            return self.state;
        }
        self.state = match self.state {
            S::Enabling if o.drives_enabled => S::Holding(StopReason::Startup),
            S::Enabling => S::Enabling,
            S::Holding(_) | S::Stopping(_) if o.new_plan => S::Running,
            S::Running if o.upstream_silent => {
                self.counters.timeouts = self.counters.timeouts.saturating_add(1);
                S::Stopping(StopReason::UpstreamTimeout)
            }
            S::Running if o.plan_exhausted => {
                self.counters.underruns = self.counters.underruns.saturating_add(1);
                S::Stopping(StopReason::Underrun)
            }
            S::Stopping(r) if o.at_rest => S::Holding(r),
            s => s,
        };
        self.state
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs() -> Observations {
        Observations {
            drives_enabled: true,
            at_rest: true,
            ..Observations::default()
        }
    }

    /// A new plan, the drives enabled and at rest.
    fn new_plan() -> Observations {
        Observations {
            new_plan: true,
            ..obs()
        }
    }

    /// The upstream silent past its timeout, the robot moving.
    fn silent() -> Observations {
        Observations {
            upstream_silent: true,
            at_rest: false,
            ..obs()
        }
    }

    /// Drive `dof` lost its heartbeat, and the fault state that latches.
    fn heartbeat_lost(dof: u8) -> (Observations, SafetyState) {
        let fault = DriveFault::HeartbeatLost;
        let o = Observations {
            drive_fault: Some((dof, fault)),
            ..obs()
        };
        (o, SafetyState::Fault(FaultReason::Drive { dof, fault }))
    }

    /// A supervisor that has enabled and runs a plan.
    fn running() -> Supervisor {
        let mut s = Supervisor::new();
        s.update(&obs());
        s.update(&new_plan());
        s
    }

    /// A running supervisor asked to stop.
    fn stop_requested_while_running() -> Supervisor {
        let mut s = running();
        assert!(s.request_stop());
        s
    }

    /// A running supervisor that timed out: stopping for it.
    fn timed_out() -> Supervisor {
        let mut s = running();
        assert_eq!(
            s.update(&silent()),
            SafetyState::Stopping(StopReason::UpstreamTimeout)
        );
        s
    }

    #[test]
    fn start_run_underrun_resume() {
        let mut s = Supervisor::new();
        assert_eq!(s.update(&Observations::default()), SafetyState::Enabling);
        assert_eq!(s.update(&obs()), SafetyState::Holding(StopReason::Startup));
        let run = new_plan();
        assert_eq!(s.update(&run), SafetyState::Running);
        let out = Observations {
            plan_exhausted: true,
            at_rest: false,
            ..obs()
        };
        assert_eq!(s.update(&out), SafetyState::Stopping(StopReason::Underrun));
        assert_eq!(s.update(&obs()), SafetyState::Holding(StopReason::Underrun));
        assert_eq!(s.update(&run), SafetyState::Running);
        assert_eq!(s.counters().underruns, 1);
    }

    #[test]
    fn a_requested_stop_keeps_the_reason_of_a_stop_under_way() {
        let mut s = Supervisor::new();
        s.update(&obs());
        assert!(s.request_stop());
        assert_eq!(
            s.state(),
            SafetyState::Holding(StopReason::Requested),
            "from startup"
        );
        let mut s = timed_out();
        assert!(s.request_stop());
        assert_eq!(
            s.update(&silent()),
            SafetyState::Stopping(StopReason::UpstreamTimeout)
        );
        assert_eq!(
            s.update(&obs()),
            SafetyState::Holding(StopReason::UpstreamTimeout)
        );
        assert_eq!(
            s.update(&new_plan()),
            SafetyState::Holding(StopReason::UpstreamTimeout),
            "no chunk runs while the stop stands"
        );
        // A moving robot stops for the request itself.
        let s = stop_requested_while_running();
        assert_eq!(s.state(), SafetyState::Stopping(StopReason::Requested));
    }

    #[test]
    fn timeout_stops() {
        assert_eq!(timed_out().counters().timeouts, 1);
    }

    #[test]
    fn faults_latch_until_reset() {
        let mut s = Supervisor::new();
        s.update(&obs());
        let (f, want) = heartbeat_lost(3);
        assert_eq!(s.update(&f), want);
        assert_eq!(s.update(&new_plan()), want);
        assert!(s.reset(false));
        assert_eq!(s.state(), SafetyState::Enabling);
    }

    #[test]
    fn estop_wins_and_blocks_reset() {
        let mut s = Supervisor::new();
        s.update(&obs());
        let e = Observations {
            estop: true,
            drive_fault: Some((0, DriveFault::PowerFault)),
            ..obs()
        };
        assert_eq!(s.update(&e), SafetyState::Fault(FaultReason::EStop));
        assert!(!s.reset(true));
        assert!(s.reset(false));
    }

    #[test]
    fn requested_stop_holds_until_resumed() {
        let mut s = Supervisor::new();
        s.update(&obs());
        let run = new_plan();
        let moving = Observations {
            at_rest: false,
            ..obs()
        };
        assert_eq!(s.update(&run), SafetyState::Running);
        assert!(s.may_request());
        assert!(s.request_stop());
        assert!(!s.request_stop(), "a second request is not new");
        assert_eq!(s.state(), SafetyState::Stopping(StopReason::Requested));
        assert!(!s.may_request());
        assert_eq!(
            s.update(&moving),
            SafetyState::Stopping(StopReason::Requested)
        );
        // A new plan does not restart the robot, and an underrun does not rename the stop.
        let replan = Observations {
            new_plan: true,
            plan_exhausted: true,
            at_rest: false,
            ..obs()
        };
        assert_eq!(
            s.update(&replan),
            SafetyState::Stopping(StopReason::Requested)
        );
        assert_eq!(
            s.update(&obs()),
            SafetyState::Holding(StopReason::Requested)
        );
        assert_eq!(s.update(&run), SafetyState::Holding(StopReason::Requested));
        assert!(!s.may_request());
        assert_eq!(s.counters().stops_requested, 1);
        assert_eq!(s.counters().faults + s.counters().estops, 0);
        assert!(s.resume());
        assert!(!s.resume(), "nothing left to resume");
        assert!(s.may_request());
        assert_eq!(
            s.update(&obs()),
            SafetyState::Holding(StopReason::Requested)
        );
        assert_eq!(s.update(&run), SafetyState::Running);
    }

    #[test]
    fn requested_stop_from_holding_enabling_and_fault() {
        let mut s = Supervisor::new();
        assert!(s.request_stop());
        assert_eq!(s.update(&Observations::default()), SafetyState::Enabling);
        assert_eq!(
            s.update(&obs()),
            SafetyState::Holding(StopReason::Requested)
        );

        let mut s = Supervisor::new();
        s.update(&obs());
        assert!(s.request_stop());
        assert_eq!(s.state(), SafetyState::Holding(StopReason::Requested));

        // Faults and the e-stop still win, and latch.
        let (f, want) = heartbeat_lost(1);
        assert_eq!(s.update(&f), want);
        assert!(s.stop_requested());
        assert_eq!(s.update(&obs()), want, "the fault latches");
        assert!(s.reset(false));
        assert_eq!(
            s.update(&obs()),
            SafetyState::Holding(StopReason::Requested),
            "the request outlives the fault"
        );
        let mut s = stop_requested_while_running();
        let e = Observations {
            estop: true,
            at_rest: false,
            ..obs()
        };
        assert_eq!(s.update(&e), SafetyState::Fault(FaultReason::EStop));
        assert_eq!(s.counters().estops, 1);
    }

    #[test]
    fn names() {
        assert_eq!(
            SafetyState::Holding(StopReason::Requested).to_string(),
            "holding (Requested)"
        );
        assert_eq!(
            SafetyState::Stopping(StopReason::Requested).to_string(),
            "stopping (Requested)"
        );
        assert_eq!(
            SafetyState::Holding(StopReason::Requested).as_str(),
            "holding"
        );
    }
}
