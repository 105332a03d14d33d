//! The requested stop on the whole node (controller and uplink, run by `Node::poll`), with
//! fake CiA 402 drives on the bus side and a chunk source answering every request over the
//! authenticated link: a running robot asked to stop comes to rest
//! under the jerk limits, holds with its drives still in operation enabled, latches no
//! fault, refuses chunks until resumed, and runs again afterwards.
//!
//! `cargo test -p seam-controller --test requested_stop -- --nocapture` prints the stop.
#![allow(clippy::unwrap_used, clippy::expect_used)]
#![allow(clippy::panic, clippy::indexing_slicing)]

use rand_chacha::rand_core::SeedableRng;
use seam_can_protocol::{
    accepting_answer, Controlword, Direction, Heartbeat, Message, NmtState, NodeId, PowerState,
    Tpdo1,
};
use seam_controller::config::RobotConfig;
use seam_controller::harness::MemoryIo;
use seam_controller::node::Node;
use seam_controller::safety::{SafetyState, StopReason};
use seam_controller::uplink::{Dropped, Event};
use seam_controller::{Controller, Method, UplinkConfig};
use seam_hal::{Duration, Instant};
use seam_limiter::check::first_violation;
use seam_limiter::JointLimits;
use seam_link_protocol::session::{hello_key, Initiator, Role};
use seam_link_protocol::{
    datagrams, Chunk, Hello, Key, LinkConfig, Message as Link, Receiver, RejectReason, Sender,
    TimeSyncRequest, NO_SESSION,
};

const KEY: [u8; 32] = [0x3c; 32];

/// What the node made of a chunk delivered, `None` for any other datagram: executed, or
/// refused by the scheduler (unknown request, stale, from the future).
fn chunk_outcome(r: &Result<Event, Dropped>) -> Option<Result<(), RejectReason>> {
    match r {
        Ok(Event::Chunk(_)) => Some(Ok(())),
        Err(d)
            if matches!(
                d.reason,
                RejectReason::UnknownRequest | RejectReason::Stale | RejectReason::FromFuture
            ) =>
        {
            Some(Err(d.reason))
        }
        _ => None,
    }
}

/// A drive that answers SDOs, walks the CiA 402 power state machine on the controlword,
/// follows the target exactly while operation is enabled and reports every cycle.
struct FakeDrive {
    bus: u8,
    node: NodeId,
    power: PowerState,
    position: i32,
}

impl FakeDrive {
    /// The CiA 402 transitions a controlword causes (the subset a master uses).
    fn apply(&mut self, cw: Controlword) {
        use PowerState as P;
        self.power = match (self.power, cw) {
            (_, Controlword::DISABLE_VOLTAGE) => P::SwitchOnDisabled,
            (P::SwitchOnDisabled | P::SwitchedOn | P::OperationEnabled, Controlword::SHUTDOWN) => {
                P::ReadyToSwitchOn
            }
            (P::ReadyToSwitchOn | P::OperationEnabled, Controlword::SWITCH_ON) => P::SwitchedOn,
            (P::SwitchedOn | P::OperationEnabled, Controlword::ENABLE_OPERATION) => {
                P::OperationEnabled
            }
            (P::OperationEnabled, Controlword::QUICK_STOP) => P::QuickStopActive,
            (s, _) => s,
        };
    }
}

/// A chunk on its way: arrives at `at`.
struct InFlight {
    at: Instant,
    id: u32,
    t_obs: Instant,
    frames: Vec<f32>,
}

/// One sine per DoF, well inside every limit: peak speed 60 % of the velocity limit.
struct Wave {
    center: f64,
    amp: f64,
    w: f64,
    phase: f64,
}

impl Wave {
    fn at(&self, t: f64) -> f64 {
        self.center + self.amp * (self.w * t + self.phase).sin()
    }
}

struct Rig {
    node: Node,
    io: MemoryIo,
    policy: Sender,
    policy_rx: Receiver,
    cfg: RobotConfig,
    drives: Vec<FakeDrive>,
    waves: Vec<Wave>,
    now: Instant,
    dt: Duration,
    in_flight: Vec<InFlight>,
    /// Controlwords of every RPDO1, per tick.
    controlwords: Vec<Vec<Controlword>>,
    /// Commanded positions, per tick.
    commands: Vec<Vec<f64>>,
    states: Vec<SafetyState>,
    /// What the node made of every chunk delivered.
    results: Vec<Result<(), RejectReason>>,
    /// Answer requests (off: they stay unanswered).
    answer: bool,
}

/// The policy's half of the handshake with `node` (`docs/protocol.md`, section 13): its
/// Hello, the controller's answer, then the first datagram of the session, which opens it.
/// Returns the policy's sender and receiver in the session.
fn open_session(
    node: &mut Node,
    io: &mut MemoryIo,
    now: Instant,
    link: LinkConfig,
) -> (Sender, Receiver) {
    let key = Key::new(KEY);
    let mut initiator = Initiator::new(key.clone(), [0x77; 16]);
    let hello = Link::Hello(Hello {
        nonce: initiator.nonce(),
        echo: NO_SESSION,
        ..node.uplink().hello()
    });
    let mut buf = vec![0u8; 8 * seam_link_protocol::MAX_DATAGRAM];
    let n = Sender::new(hello_key(&key, Role::Policy), 1, 0)
        .encode(&hello, &mut buf)
        .unwrap();
    io.datagrams_in.push_back(buf[..n].to_vec());
    node.serve_link(now, io);
    let mut rx = Receiver::new(hello_key(&key, Role::Controller), link);
    let answer = std::mem::take(&mut io.sent)
        .iter()
        .find_map(|d| match rx.receive(now, d) {
            Ok(Some(r)) => match r.message {
                Link::Hello(h) => Some(h),
                _ => None,
            },
            _ => None,
        })
        .expect("the controller answers the Hello");
    let keys = initiator
        .on_hello(&answer.echo, &answer.nonce)
        .unwrap()
        .unwrap();
    rx.open(keys.rx);
    let mut tx = Sender::new(keys.tx, 1, 1);
    let n = tx
        .encode(
            &Link::TimeSyncRequest(TimeSyncRequest { t1_us: 0 }),
            &mut buf,
        )
        .unwrap();
    io.datagrams_in.push_back(buf[..n].to_vec());
    node.serve_link(now, io);
    assert!(node.uplink().has_session());
    io.sent.clear();
    (tx, rx)
}

/// Chunk latency: two frames.
const DELAY: Duration = Duration::from_millis(200);

impl Rig {
    fn new() -> Rig {
        let cfg = RobotConfig::bimanual();
        let now = Instant::from_millis(1_000);
        let mut node = Node::new(
            cfg,
            Method::Async,
            Key::new(KEY),
            UplinkConfig::default(),
            now,
            &mut rand_chacha::ChaCha20Rng::seed_from_u64(5),
        )
        .unwrap();
        let link = LinkConfig::new(cfg.dof() as u8, cfg.h as u8).unwrap();
        let mut io = MemoryIo::default();
        let (policy, policy_rx) = open_session(&mut node, &mut io, now, link);
        let drives = cfg
            .joints()
            .map(|j| FakeDrive {
                bus: j.group.bus,
                node: NodeId::new(j.joint.node).unwrap(),
                power: PowerState::SwitchOnDisabled,
                position: 0,
            })
            .collect();
        let waves = cfg
            .joints()
            .map(|j| {
                let l = j.joint.limits;
                let w = 1.5 + 0.1 * j.index as f64;
                let amp = (0.3 * (l.max - l.min))
                    .min(0.6 * l.vmax / w)
                    .min(0.6 * l.amax / (w * w))
                    .min(0.6 * l.jmax / (w * w * w));
                Wave {
                    center: (l.min + l.max) / 2.0,
                    amp,
                    w,
                    phase: 0.7 * j.index as f64,
                }
            })
            .collect();
        Rig {
            node,
            io,
            policy,
            policy_rx,
            cfg,
            drives,
            waves,
            now,
            dt: Duration::from_micros(cfg.servo_period_us() as i64),
            in_flight: Vec::new(),
            controlwords: Vec::new(),
            commands: Vec::new(),
            states: Vec::new(),
            results: Vec::new(),
            answer: true,
        }
    }

    fn secs(t: Instant) -> f64 {
        t.as_micros() as f64 * 1e-6
    }

    fn ctl(&self) -> &Controller {
        self.node.controller()
    }

    /// Queues the chunks due by now as the policy's datagrams.
    fn deliver_due(&mut self) {
        let dof = self.cfg.dof();
        let mut buf = vec![0u8; 8 * seam_link_protocol::MAX_DATAGRAM];
        while let Some(i) = self.in_flight.iter().position(|c| c.at <= self.now) {
            let c = self.in_flight.remove(i);
            let chunk = Link::Chunk(Chunk {
                request_id: c.id,
                t_obs_us: c.t_obs.as_micros(),
                dof: dof as u8,
                h: self.cfg.h as u8,
                flags: 0,
                frames: heapless::Vec::from_slice(&c.frames).unwrap(),
            });
            let n = self.policy.encode(&chunk, &mut buf).unwrap();
            for d in datagrams(&buf[..n]) {
                self.io.datagrams_in.push_back(d.to_vec());
            }
        }
    }

    /// The requests the node sent since the last call.
    fn requests(&mut self) -> Vec<(u32, Instant)> {
        let mut out = Vec::new();
        for d in std::mem::take(&mut self.io.sent) {
            if let Ok(Some(r)) = self.policy_rx.receive(self.now, &d) {
                if let Link::InferenceRequest(q) = r.message {
                    out.push((q.request_id, Instant::from_micros(q.t_obs_us)));
                }
            }
        }
        out
    }

    /// One servo tick: drive replies in, chunks in, tick, request out.
    fn tick(&mut self) -> Vec<Result<(), RejectReason>> {
        let mut replies = Vec::new();
        let mut cws = Vec::new();
        for (bus, f) in std::mem::take(&mut self.io.can_out) {
            match Message::parse(&f, Direction::ToNodes) {
                Ok(Message::SdoRequest(r)) => replies.push((bus, accepting_answer(&r).emit())),
                Ok(Message::Rpdo1(p)) => {
                    cws.push(p.controlword);
                    if let Some(d) = self
                        .drives
                        .iter_mut()
                        .find(|d| d.bus == bus && d.node == p.node)
                    {
                        d.apply(p.controlword);
                        if d.power == PowerState::OperationEnabled {
                            d.position = p.target_position;
                        }
                    }
                }
                _ => {}
            }
        }
        for d in &self.drives {
            replies.push((
                d.bus,
                Tpdo1 {
                    node: d.node,
                    statusword: d.power.statusword(),
                    position_actual: d.position,
                }
                .emit(),
            ));
            let hb = Heartbeat {
                node: d.node,
                state: NmtState::Operational,
            };
            replies.push((d.bus, hb.emit()));
        }
        self.io.frames_in.extend(replies);
        self.deliver_due();
        self.node.poll(self.now, &mut self.io);
        let results: Vec<_> = std::mem::take(&mut self.io.results)
            .iter()
            .filter_map(chunk_outcome)
            .collect();
        self.results.extend_from_slice(&results);
        for (id, t_obs) in self.requests() {
            if self.answer {
                let frame_s = 1.0 / f64::from(self.cfg.frame_hz);
                let t0 = Rig::secs(t_obs);
                let frames = (0..self.cfg.h)
                    .flat_map(|j| {
                        let t = t0 + j as f64 * frame_s;
                        self.waves.iter().map(move |w| w.at(t) as f32)
                    })
                    .collect();
                self.in_flight.push(InFlight {
                    at: t_obs + DELAY,
                    id,
                    t_obs,
                    frames,
                });
            }
        }
        self.controlwords.push(cws);
        self.commands.push(self.ctl().command().to_vec());
        self.states.push(self.ctl().state());
        self.now += self.dt;
        results
    }

    /// Ticks until `f` holds; the number of ticks it took.
    fn until(&mut self, max_ticks: usize, f: impl Fn(&Rig) -> bool) -> usize {
        for n in 1..=max_ticks {
            self.tick();
            if f(self) {
                return n;
            }
        }
        panic!(
            "condition not met in {max_ticks} ticks; state {}",
            self.ctl().state()
        );
    }

    fn column(&self, dof: usize, from: usize) -> Vec<f64> {
        self.commands[from..].iter().map(|c| c[dof]).collect()
    }
}

/// A rig running the wave: enabled, holding, then `secs` of execution.
fn running(secs: f64) -> Rig {
    let mut rig = Rig::new();
    rig.until(1_000, |r| {
        r.ctl().state() == SafetyState::Holding(StopReason::Startup)
    });
    rig.until(1_000, |r| r.ctl().state() == SafetyState::Running);
    let ticks = (secs * f64::from(rig.cfg.servo_hz)) as usize;
    for _ in 0..ticks {
        rig.tick();
        assert_eq!(
            rig.ctl().state(),
            SafetyState::Running,
            "the run must not stop"
        );
    }
    rig
}

#[test]
fn a_requested_stop_comes_to_rest_within_limits_and_holds_enabled() {
    let mut rig = running(3.0);
    let dt = rig.dt.as_micros() as f64 * 1e-6;
    let limits: Vec<JointLimits> = rig.cfg.joints().map(|j| j.joint.limits).collect();
    let dof = limits.len();
    let at = rig.commands.len();
    // The robot is moving when the stop is asked for.
    let speed_ratio = (0..dof)
        .map(|d| (rig.commands[at - 1][d] - rig.commands[at - 2][d]).abs() / dt / limits[d].vmax)
        .fold(0.0, f64::max);
    assert!(
        speed_ratio > 0.3,
        "largest |v|/vmax at the request {speed_ratio}"
    );
    let in_flight_before = rig.in_flight.len();
    let results_before = rig.results.len();
    let requests_before = rig.ctl().scheduler().counters().requests;
    let executed_before = rig.ctl().scheduler().counters().executed;
    let rejected_before = rig.ctl().scheduler().counters().rejected;

    assert!(rig.node.request_stop(rig.now));
    assert!(!rig.node.request_stop(rig.now), "asked twice, counted once");
    assert!(rig.ctl().stop_requested());
    assert_eq!(
        rig.ctl().state(),
        SafetyState::Stopping(StopReason::Requested)
    );
    let ticks = rig.until(2_500, |r| {
        r.ctl().state() == SafetyState::Holding(StopReason::Requested)
    });
    let stop_ms = ticks as f64 * dt * 1e3;
    println!(
        "requested stop at |v|/vmax {speed_ratio:.3}: Holding(Requested) after {ticks} ticks ({stop_ms:.0} ms)"
    );
    // Time-optimal stop from 60 % of vmax is a few hundred ms for these limits.
    assert!(stop_ms < 1_000.0, "{stop_ms} ms");
    assert!(rig.states[at..].iter().all(|s| matches!(
        s,
        SafetyState::Stopping(StopReason::Requested) | SafetyState::Holding(StopReason::Requested)
    )));

    // Within every limit from three samples before the request to rest, and at rest.
    for (d, l) in limits.iter().enumerate() {
        let p = rig.column(d, at - 3);
        if let Some(v) = first_violation(l, &p, dt) {
            panic!("dof {d}: {v}");
        }
        let n = p.len();
        let v = (p[n - 1] - p[n - 2]) / dt;
        assert!(v.abs() <= 1e-9, "dof {d}: commanded |v| {v} at rest");
    }
    assert!(rig
        .ctl()
        .limiter_modes()
        .all(|m| m == seam_limiter::Mode::Holding));

    // The drives stayed enabled: every controlword since the request is enable operation.
    for (k, cws) in rig.controlwords[at..].iter().enumerate() {
        assert_eq!(cws.len(), dof, "tick {k}: one RPDO1 per drive");
        assert!(
            cws.iter().all(|c| *c == Controlword::ENABLE_OPERATION),
            "tick {k}: {cws:?}"
        );
    }
    assert!(rig
        .ctl()
        .drives()
        .all(|d| d.is_enabled() && d.fault().is_none()));
    assert!(rig
        .drives
        .iter()
        .all(|d| d.power == PowerState::OperationEnabled));
    let sv = rig.ctl().supervisor().counters();
    assert_eq!((sv.faults, sv.estops, sv.stops_requested), (0, 0, 1));

    // Holding: nothing moves, no request goes out, the chunks still on their way are
    // refused and counted.
    assert!(in_flight_before > 0, "no chunk in flight at the stop");
    let rest = rig.commands.last().unwrap().clone();
    for _ in 0..500 {
        rig.tick();
        assert_eq!(
            rig.ctl().state(),
            SafetyState::Holding(StopReason::Requested)
        );
        assert_eq!(rig.commands.last().unwrap(), &rest);
    }
    let after = &rig.results[results_before..];
    assert!(
        after
            .iter()
            .all(|r| *r == Err(RejectReason::UnknownRequest)),
        "{after:?}"
    );
    let refused = after.len();
    println!("{refused} chunks refused after the stop");
    assert_eq!(refused, in_flight_before);
    let c = rig.ctl().scheduler().counters();
    assert_eq!(
        c.requests, requests_before,
        "a request went out while stopped"
    );
    assert_eq!(
        c.executed, executed_before,
        "a chunk was executed while stopped"
    );
    assert_eq!(c.rejected, rejected_before + refused as u32);
    assert!(rig.ctl().drives().all(|d| d.is_enabled()));

    // Resumed: requests again, the next chunk runs the robot.
    assert!(rig.node.resume(rig.now));
    assert!(!rig.node.resume(rig.now));
    let ticks = rig.until(500, |r| r.ctl().state() == SafetyState::Running);
    println!("running again {ticks} ticks after resume");
    let c = rig.ctl().scheduler().counters();
    assert!(c.requests > requests_before && c.executed > executed_before);
}

#[test]
fn after_a_stop_the_drives_are_switched_off_in_order() {
    let mut rig = running(2.0);
    // Not while moving: a drive switched off no longer holds its axis.
    assert!(!rig.node.disable_drives());
    assert!(rig.node.request_stop(rig.now));
    rig.until(2_500, |r| {
        r.ctl().state() == SafetyState::Holding(StopReason::Requested)
    });
    // The controlwords of a tick are recorded as the next tick reads its frames.
    let at = rig.controlwords.len() + 1;
    assert!(rig.node.disable_drives());
    let ticks = rig.until(100, |r| r.ctl().drives_disabled());
    println!("switched off {ticks} ticks after the request");
    assert!(rig
        .drives
        .iter()
        .all(|d| d.power == PowerState::SwitchOnDisabled));
    // Shutdown, then disable voltage, on every drive; never a fault reset, no fault.
    for cws in &rig.controlwords[at..] {
        assert!(
            cws.iter()
                .all(|c| *c == Controlword::SHUTDOWN || *c == Controlword::DISABLE_VOLTAGE),
            "{cws:?}"
        );
    }
    assert!(rig.controlwords[at]
        .iter()
        .all(|c| *c == Controlword::SHUTDOWN));
    assert!(rig
        .controlwords
        .last()
        .unwrap()
        .iter()
        .all(|c| *c == Controlword::DISABLE_VOLTAGE));
    assert!(rig
        .ctl()
        .drives()
        .all(|d| d.fault().is_none() && !d.is_enabled()));
    assert_eq!(
        rig.ctl().state(),
        SafetyState::Holding(StopReason::Requested)
    );
    assert_eq!(rig.ctl().supervisor().counters().faults, 0);
    // And they stay off.
    for _ in 0..50 {
        rig.tick();
    }
    assert!(rig.ctl().drives_disabled());
    assert_eq!(
        rig.ctl().state(),
        SafetyState::Holding(StopReason::Requested)
    );
}

#[test]
fn chunks_are_refused_from_the_request_on_even_before_rest() {
    let mut rig = running(2.0);
    rig.until(250, |r| !r.in_flight.is_empty());
    let executed = rig.ctl().scheduler().counters().executed;
    // A chunk answers a request in flight; the stop comes before it arrives.
    let pending = rig.in_flight.len();
    assert!(rig.node.request_stop(rig.now));
    for c in &mut rig.in_flight {
        c.at = rig.now;
    }
    let results = rig.tick();
    assert_eq!(results.len(), pending);
    assert!(results
        .iter()
        .all(|r| *r == Err(RejectReason::UnknownRequest)));
    assert_eq!(rig.ctl().scheduler().counters().executed, executed);
    assert_eq!(
        rig.ctl().state(),
        SafetyState::Stopping(StopReason::Requested)
    );
}

#[test]
fn a_stop_requested_while_enabling_holds_once_enabled() {
    let mut rig = Rig::new();
    assert!(rig.node.request_stop(rig.now));
    assert_eq!(rig.ctl().state(), SafetyState::Enabling);
    rig.until(1_000, |r| r.ctl().state() != SafetyState::Enabling);
    assert_eq!(
        rig.ctl().state(),
        SafetyState::Holding(StopReason::Requested)
    );
    for _ in 0..250 {
        rig.tick();
    }
    assert_eq!(rig.ctl().scheduler().counters().requests, 0);
    assert_eq!(
        rig.ctl().state(),
        SafetyState::Holding(StopReason::Requested)
    );
    assert!(rig.node.resume(rig.now));
    rig.until(500, |r| r.ctl().state() == SafetyState::Running);
}

#[test]
fn the_estop_still_faults_and_quick_stops() {
    let mut rig = running(1.0);
    rig.answer = false;
    rig.io.can_out.clear();
    rig.io.estop = true;
    let now = rig.now;
    rig.node.poll(now, &mut rig.io);
    assert!(matches!(rig.ctl().state(), SafetyState::Fault(_)));
    let quick: Vec<Controlword> = rig
        .io
        .can_out
        .iter()
        .filter_map(|(_, f)| match Message::parse(f, Direction::ToNodes) {
            Ok(Message::Rpdo1(p)) => Some(p.controlword),
            _ => None,
        })
        .collect();
    assert!(!quick.is_empty() && quick.iter().all(|c| *c == Controlword::QUICK_STOP));
}
