//! The daemon: `seam run`, the controller in a real-time loop on SocketCAN or the in-process
//! simulated drives, fed over UDP or serial.
//!
//! One thread runs a periodic loop at the servo period on absolute deadlines of
//! `CLOCK_MONOTONIC`. Each period:
//!
//! 1. sleep to the deadline, read the clock (the controller's `now`), record the wake-up
//!    latency;
//! 2. CAN: advance the simulated buses to `now` (sim), read every waiting frame;
//! 3. one [`Node::poll`]: the frames into the controller, every waiting datagram into the
//!    uplink (chunks reach the scheduler, Hello and time-sync are answered), the e-stop
//!    input (`--estop`), the tick with its frames straight onto the buses, then the
//!    request, Status (with the overrun count) and Telemetry upstream;
//! 4. limit checks, status line, stop logic; then the next deadline, counting an overrun if
//!    the work ran past it;
//! 5. until shortly before that deadline, wait on the upstream transport and serve each
//!    datagram as it arrives ([`Node::serve_link`]: a chunk reaches the scheduler at its
//!    arrival time, a time-sync request is answered at once), then sleep to the deadline
//!    itself.
//!
//! SIGINT, SIGTERM or the end of `--duration` requests the stop ([`Node::request_stop`]):
//! the commanded targets come to rest under the jerk limiter while the drives stay in
//! operation enabled and follow them, the requests in flight are given up and chunks that
//! arrive afterwards are refused (counted as unknown requests). The loop keeps ticking until
//! the robot is at rest (the controller no longer running or stopping, every limiter
//! holding, every drive's reported speed below 0.5 % of its limit) or `--stop-timeout`
//! passes; the controller then holds in `holding (Requested)`, nothing latched. The drives
//! are left enabled, holding the last target: the loop sends no disable command before it
//! exits. An asserted e-stop input latches the e-stop fault (every drive in its own quick
//! stop). Then the summary is printed (text, or JSON with `--json`) on stdout; logs go to
//! stderr (`RUST_LOG`, default `info`).

mod can;
mod canlog;
pub mod drives_host;
mod limits;
mod logwriter;
mod rt;
mod rtt;
pub mod serve;
mod stats;
mod summary;
mod upstream;
pub mod zero;

pub use can::{BusCounters, CanSpec, NO_SOCKETCAN};
pub use rt::{wait_any_readable, MonoClock, Pacer, RtOutcome};
pub use stats::{Histogram, Quantiles};
pub use summary::quantiles_text;
pub use summary::Summary;
pub use upstream::UpstreamSpec;

use can::CanBackend;
use canlog::CanLog;
use limits::LimitCheck;
use rtt::RttTracker;
use seam_can_protocol::Function;
use seam_controller::config::RobotConfig;
use seam_controller::drives::{DriveFault, Stage};
use seam_controller::node::{Node, NodeIo};
use seam_controller::uplink::{Dropped, Event, To, Uplink, UplinkConfig};
use seam_controller::{Controller, Method, SafetyState};
use seam_hal::embedded_can::Frame as _;
use seam_hal::estop::{ActiveLevel, FileEStop};
use seam_hal::{CanEStop, CanFrame, Clock, Duration, EStop, Instant};
use seam_link_protocol::{Key, RejectReason, REJECT_REASONS};
use seam_world::record::{tick_note, Description, Recorder, Recording, StepKind, Taped};
use std::collections::VecDeque;
use std::fmt;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use summary::{ControllerSummary, LinkSummary, RtSummary, StopSummary, TimingSummary};
use tracing::{debug, error, info, warn};
use upstream::Upstream;

/// `--config`, for the commands that run or show a robot.
#[derive(Debug, Clone, clap::Args)]
pub struct ConfigArg {
    /// Robot configuration (TOML); the default robot when omitted.
    #[arg(long)]
    pub config: Option<PathBuf>,
}

impl ConfigArg {
    /// The configuration: the file's, or the default robot.
    ///
    /// # Errors
    /// The file cannot be read or is not a valid configuration.
    pub fn load(&self) -> Result<RobotConfig, String> {
        seam_world::config_file::load(self.config.as_deref()).map_err(|e| e.to_string())
    }
}

/// Arguments of `seam run`.
#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// The robot configuration.
    #[command(flatten)]
    pub config: ConfigArg,
    /// sync, async, async-blend, simple, infer or train.
    #[arg(long)]
    pub method: String,
    /// `sim` (simulated drives in process) or `socketcan:IFACE[,IFACE...]` (one interface
    /// per configured bus, in configuration order).
    #[arg(long, default_value = "sim")]
    pub can: String,
    /// `udp:ADDR:PORT` (bind there) or `serial:DEV:BAUD` (COBS frames).
    #[arg(long)]
    pub upstream: String,
    /// The link key: 64 hex digits on one line.
    #[arg(long)]
    pub key: PathBuf,
    /// Send requests, Status and Telemetry to this address instead of the source of the
    /// datagram that opened the session (UDP only; answers still go to their datagram's
    /// source).
    #[arg(long)]
    pub peer: Option<SocketAddr>,
    /// Stop after this many seconds (then as on SIGTERM).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Write every CAN frame sent and received in candump format.
    #[arg(long)]
    pub can_log: Option<PathBuf>,
    /// Record the session to an MCAP file: every I/O call of the controller, for `seam
    /// replay FILE --key KEYFILE`, and channels for people (Foxglove).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Try SCHED_FIFO and mlockall (a refusal is a warning).
    #[arg(long)]
    pub rt: bool,
    /// SCHED_FIFO priority with `--rt`.
    #[arg(long, default_value_t = 80, value_parser = clap::value_parser!(i32).range(1..=99))]
    pub rt_priority: i32,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
    /// Seconds allowed from the stop request to rest.
    #[arg(long, default_value_t = 5.0)]
    pub stop_timeout: f64,
    /// Seconds between status lines in the log.
    #[arg(long, default_value_t = 1.0)]
    pub status_interval: f64,
    /// The e-stop input, read every period; without it the daemon has none.
    /// `can:BUS:ID:TIMEOUT_MS`: a safety frame with standard id ID (hex with 0x, or
    /// decimal) on bus BUS (a configured bus's name or index) whose byte 0 is 0x00 while
    /// released; any other content, or no frame for TIMEOUT_MS, is the stop.
    /// `gpio:CHIP:LINE[:active-low]`: a GPIO line (chip `gpiochip0` or a path) through the
    /// character device, active = the stop.
    /// `file:PATH` (or a bare PATH): a file whose first character is `1` or `0`, such as a
    /// sysfs GPIO value file (`/sys/class/gpio/gpioN/value`); a read that fails counts as
    /// asserted.
    #[arg(long)]
    pub estop: Option<String>,
    /// Which level of `--estop` asserts the e-stop.
    #[arg(long, value_enum, default_value_t = EstopActive::High)]
    pub estop_active: EstopActive,
    /// What the drives do once the robot is at rest after the stop: `disable` switches
    /// them off in order (CiA 402 shutdown, then disable voltage; brakes engage on drives
    /// that have them), `hold` leaves them enabled, holding position.
    #[arg(long, value_enum, default_value_t = OnExit::Disable)]
    pub on_exit: OnExit,
    /// Seed of the simulated buses' fault injector (`--can sim`).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

/// A drive moving slower than this fraction of its velocity limit counts as at rest.
const REST_SPEED: f64 = 0.005;
/// The idle wait for datagrams ends this long before the next deadline; the loop then
/// sleeps to the deadline itself.
const IDLE_GUARD: Duration = Duration::from_micros(200);

/// The longest the drives are given to report switch-on disabled once asked.
const DISABLE_TIMEOUT: Duration = Duration::from_secs(1);
/// Histogram ceiling, µs.
const HIST_CEILING_US: usize = 100_000;

/// Which level of the e-stop input asserts it.
/// What `seam run` leaves the drives in when it exits.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum OnExit {
    /// Switched off (switch-on disabled).
    Disable,
    /// Enabled, holding position.
    Hold,
}

/// Which level of the e-stop input asserts it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum EstopActive {
    /// `1` asserts (a normally-open button pulling the line high).
    High,
    /// `0` asserts (a normally-closed loop: a cut wire stops the robot).
    Low,
}

impl EstopActive {
    const fn level(self) -> ActiveLevel {
        match self {
            EstopActive::High => ActiveLevel::High,
            EstopActive::Low => ActiveLevel::Low,
        }
    }
}

/// Reads a key file: 64 hex digits on one line, surrounding whitespace ignored.
///
/// # Errors
/// The file cannot be read or does not hold exactly 64 hex digits.
pub fn read_key(path: &Path) -> Result<Key, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    parse_key(&text).map_err(|e| format!("{}: {e}", path.display()))
}

fn parse_key(hex: &str) -> Result<Key, String> {
    Key::from_hex(hex).map_err(|e| e.to_string())
}

/// Installs the log subscriber unless one is set: stderr through a writer thread (the
/// loop never waits for it), `RUST_LOG` filter, default `info`.
pub fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_writer(logwriter::NonBlockingStderr)
        .try_init();
}

/// Writes out the log lines still queued (before the process exits).
pub fn flush_logging() {
    logwriter::drain();
}

/// Prints `value` as pretty JSON on stdout (`--json`).
///
/// # Errors
/// A message if it cannot be encoded.
pub fn print_json(value: &impl serde::Serialize) -> Result<(), String> {
    println!(
        "{}",
        serde_json::to_string_pretty(value).map_err(|e| e.to_string())?
    );
    Ok(())
}

/// A generator seeded from the kernel's (`getrandom`): the entropy of the handshake's
/// nonces and of the first request id.
///
/// # Errors
/// A message if the kernel gives no randomness.
pub fn os_entropy() -> Result<rand_chacha::ChaCha20Rng, String> {
    use rand_chacha::rand_core::{RngCore, SeedableRng};
    let mut seed = [0u8; 32];
    seam_hal::OsRng
        .try_fill_bytes(&mut seed)
        .map_err(|e| format!("no randomness from the kernel: {e}"))?;
    Ok(rand_chacha::ChaCha20Rng::from_seed(seed))
}

/// An e-stop on a GPIO line, through the Linux GPIO character device (`gpiocdev`): the
/// line active is the stop (`active-low` for a normally-closed loop pulled up); a read that
/// fails counts as asserted.
struct GpioEStop {
    request: gpiocdev::Request,
    line: u32,
}

impl fmt::Debug for GpioEStop {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("GpioEStop")
            .field("line", &self.line)
            .finish_non_exhaustive()
    }
}

impl EStop for GpioEStop {
    fn is_asserted(&mut self) -> bool {
        !matches!(
            self.request.value(self.line),
            Ok(gpiocdev::line::Value::Inactive)
        )
    }
}

/// The daemon's e-stop input, behind hal's [`EStop`] (the CAN one also takes frames).
#[derive(Debug)]
enum EStopInput {
    None,
    File(FileEStop),
    Gpio(GpioEStop),
    Can { bus: u8, watch: CanEStop },
}

impl EStopInput {
    /// The input `spec` names (see `--estop`), on `config`'s buses.
    fn open(
        spec: &str,
        active: ActiveLevel,
        config: &RobotConfig,
        now: Instant,
    ) -> Result<Self, String> {
        if let Some(rest) = spec.strip_prefix("can:") {
            let parts: Vec<&str> = rest.split(':').collect();
            let [bus, id, timeout] = parts[..] else {
                return Err(format!("--estop {spec}: expected can:BUS:ID:TIMEOUT_MS"));
            };
            let buses = config.buses();
            let bus = buses
                .iter()
                .position(|b| b.name.as_str() == bus)
                .or_else(|| bus.parse().ok().filter(|i: &usize| *i < buses.len()))
                .ok_or_else(|| format!("--estop {spec}: no bus {bus:?}"))?;
            let id = match id.strip_prefix("0x").or_else(|| id.strip_prefix("0X")) {
                Some(hex) => u16::from_str_radix(hex, 16).ok(),
                None => id.parse().ok(),
            }
            .filter(|id| *id <= 0x7FF)
            .ok_or_else(|| format!("--estop {spec}: the id must be a standard id, 0..=0x7FF"))?;
            let ms: i64 =
                timeout.parse().ok().filter(|ms| *ms > 0).ok_or_else(|| {
                    format!("--estop {spec}: the timeout must be milliseconds > 0")
                })?;
            return Ok(EStopInput::Can {
                bus: u8::try_from(bus).unwrap_or(u8::MAX),
                watch: CanEStop::new(id, Duration::from_millis(ms), now),
            });
        }
        if let Some(rest) = spec.strip_prefix("gpio:") {
            let parts: Vec<&str> = rest.split(':').collect();
            let (chip, line, low) = match parts[..] {
                [chip, line] => (chip, line, false),
                [chip, line, "active-low"] => (chip, line, true),
                _ => {
                    return Err(format!(
                        "--estop {spec}: expected gpio:CHIP:LINE[:active-low]"
                    ))
                }
            };
            let line: u32 = line
                .parse()
                .map_err(|_| format!("--estop {spec}: the line must be an offset"))?;
            let chip = if chip.starts_with('/') {
                chip.to_string()
            } else {
                format!("/dev/{chip}")
            };
            let mut b = gpiocdev::Request::builder();
            b.on_chip(chip.as_str())
                .with_consumer("seam e-stop")
                .with_line(line)
                .as_input();
            if low {
                b.as_active_low();
            }
            let request = b
                .request()
                .map_err(|e| format!("--estop {spec}: {chip} line {line}: {e}"))?;
            return Ok(EStopInput::Gpio(GpioEStop { request, line }));
        }
        let path = Path::new(spec.strip_prefix("file:").unwrap_or(spec));
        FileEStop::open(path, active)
            .map(EStopInput::File)
            .map_err(|e| format!("--estop {}: {e}", path.display()))
    }

    /// Takes `frame` from bus `bus` at `t` if it is the safety frame.
    fn on_frame(&mut self, bus: u8, t: Instant, frame: &CanFrame) -> bool {
        match self {
            EStopInput::Can { bus: b, watch } if *b == bus => watch.on_frame(t, frame),
            _ => false,
        }
    }

    fn summary(&self) -> summary::EStopSummary {
        let (input, frames, pressed_frames) = match self {
            EStopInput::None => ("none", 0, 0),
            EStopInput::File(_) => ("file", 0, 0),
            EStopInput::Gpio(_) => ("gpio", 0, 0),
            EStopInput::Can { watch, .. } => ("can", watch.frames, watch.pressed_frames),
        };
        summary::EStopSummary {
            input: input.to_string(),
            frames,
            pressed_frames,
            first_asserted_s: None,
        }
    }

    fn asserted(&mut self, now: Instant) -> bool {
        match self {
            EStopInput::None => false,
            EStopInput::File(f) => f.is_asserted(),
            EStopInput::Gpio(g) => g.is_asserted(),
            EStopInput::Can { watch, .. } => watch.asserted(now),
        }
    }
}

/// The SIGINT/SIGTERM flag.
fn stop_flag() -> Result<Arc<AtomicBool>, String> {
    let flag = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&flag))
            .map_err(|e| format!("cannot install the signal handler: {e}"))?;
    }
    Ok(flag)
}

/// The speed below which each joint counts as at rest: [`REST_SPEED`] of its vmax, or for an
/// MIT motor at least one step of its 12-bit velocity field (a motor standing still reports
/// up to half a step off 0: ±0.011 rad/s on a DM-J8009).
fn rest_speeds(config: &RobotConfig) -> Vec<f64> {
    config
        .joints()
        .map(|j| {
            let floor = j
                .joint
                .mit()
                .map_or(0.0, |m| m.model.ranges().velocity_step());
            (REST_SPEED * j.joint.limits.vmax).max(floor)
        })
        .collect()
}

fn at_rest(ctl: &Controller, rest_speed: &[f64]) -> bool {
    !matches!(ctl.state(), SafetyState::Running | SafetyState::Stopping(_))
        && ctl
            .limiter_modes()
            .all(|m| matches!(m, seam_limiter::Mode::Holding))
        && ctl
            .drives()
            .zip(rest_speed)
            .all(|(d, r)| d.velocity().is_none_or(|v| v.abs() <= *r))
}

/// `Reason n, Reason m` for the refusals between two snapshots, or `None` if there were none.
fn refusals_since(then: &[u64; REJECT_REASONS], now: &[u64; REJECT_REASONS]) -> Option<String> {
    let parts: Vec<String> = RejectReason::ALL
        .iter()
        .zip(then.iter().zip(now))
        .filter(|(_, (a, b))| b > a)
        .map(|(r, (a, b))| format!("{r:?} {}", b - a))
        .collect();
    (!parts.is_empty()).then(|| parts.join(", "))
}

fn link_summary(up: &Uplink, transport: &Upstream) -> LinkSummary {
    let c = up.counters();
    let l = up.link_counters();
    let refused = RejectReason::ALL
        .iter()
        .zip(up.refused_by_reason())
        .map(|(r, n)| (format!("{r:?}"), n))
        .collect();
    LinkSummary {
        peer: transport.peer().map(|p| p.to_string()),
        uplink: *c,
        datagrams_accepted: l.datagrams_accepted,
        messages: l.messages,
        incomplete_dropped: l.incomplete_dropped,
        refused,
        transport: transport.counters,
    }
}

fn controller_summary(ctl: &Controller, running_ticks: u64) -> ControllerSummary {
    let sc = ctl.scheduler().counters();
    let sv = ctl.supervisor().counters();
    let cc = ctl.can_counters();
    ControllerSummary {
        ticks: cc.ticks,
        running_ticks,
        requests: sc.requests,
        chunks_received: sc.received,
        chunks_executed: sc.executed,
        chunks_stale: sc.stale,
        chunks_rejected: sc.rejected,
        chunks_skipped: sc.skipped,
        chunks_diverged: sc.diverged,
        requests_lost: sc.lost_requests,
        counters: seam_world::sim::LoopCounters::of(ctl),
        stops_requested: sv.stops_requested,
        can_rx: cc.rx,
        can_unrouted: cc.unrouted,
        can_tx: cc.tx,
        limiter: ctl.limiter_stats().sum(),
    }
}

/// The daemon's [`NodeIo`]: the CAN backend (SocketCAN or the in-process simulated drives),
/// the upstream transport, the e-stop input, with the CAN log and the round-trip tracker
/// beside them.
struct DaemonIo<'c> {
    clock: &'c MonoClock,
    bus: CanBackend,
    bus_counters: Vec<BusCounters>,
    /// Frames read from the buses for this period (capacity reserved up front).
    rx: VecDeque<(u8, Instant, CanFrame)>,
    upstream: Upstream,
    estop: EStopInput,
    can_log: Option<CanLog>,
    rtt: RttTracker,
    /// When the latest SYNC of the current period went out (any bus), or on a bus without
    /// SYNC (MIT motors) its latest frame: the next period keeps 0.9 of a period from it, so
    /// two frames to one motor are never closer.
    last_sync: Option<Instant>,
    /// Per bus: it carries MIT motors (no SYNC; every frame is a period's mark).
    mit_bus: Vec<bool>,
    /// When the e-stop input first read asserted.
    estop_first: Option<Instant>,
}

impl DaemonIo<'_> {
    /// Reads every waiting frame of every bus (logged as it is read).
    fn read_buses(&mut self, now: Instant) {
        self.bus.advance(now);
        let (rx, log, estop) = (&mut self.rx, &mut self.can_log, &mut self.estop);
        self.bus
            .receive(now, &mut self.bus_counters, &mut |b, t, f| {
                if let Some(log) = log.as_mut() {
                    log.record(t, b, f);
                }
                // The safety frame is the daemon's, not the drives'.
                if !estop.on_frame(b, t, f) && rx.len() < rx.capacity() {
                    rx.push_back((b, t, *f));
                }
            });
    }
}

impl NodeIo for DaemonIo<'_> {
    fn receive_frame(&mut self, _now: Instant) -> Option<(u8, Instant, CanFrame)> {
        self.rx.pop_front()
    }

    fn transmit_frame(&mut self, _now: Instant, bus: u8, frame: &CanFrame) {
        if self.bus.transmit(bus, frame, &mut self.bus_counters) {
            // When it really went out (the log and the SYNC spacing use this, as a candump
            // of the bus would).
            let sent = self.clock.now();
            let sync = frame.raw_id() == u32::from(Function::Sync.base()) && !frame.is_extended();
            let mit = self.mit_bus.get(usize::from(bus)).copied().unwrap_or(false);
            if sync || mit {
                // The next period keeps its distance from the latest SYNC (or MIT frame).
                self.last_sync = Some(self.last_sync.map_or(sent, |t| t.max(sent)));
            }
            if sync {
                if let Some(c) = self.bus_counters.get_mut(usize::from(bus)) {
                    c.on_sync(sent.as_micros());
                }
            }
            if let Some(log) = self.can_log.as_mut() {
                log.record(sent, bus, frame);
            }
        }
    }

    fn receive_datagram(&mut self, _now: Instant, buf: &mut [u8]) -> Option<(Instant, usize)> {
        // Each datagram at the time it is read.
        let n = self.upstream.receive(buf)?;
        Some((self.clock.now(), n))
    }

    fn send_datagram(&mut self, t: Instant, to: To, datagram: &[u8]) {
        self.rtt.on_sent(t, datagram);
        match to {
            To::Peer => self.upstream.send(datagram),
            To::Source => self.upstream.send_to_source(datagram),
        }
    }

    fn session_opened(&mut self, _t: Instant) {
        // The peer address moves only with a session opened (a fresh handshake), never
        // with a data datagram from a new address.
        if let Some(p) = self.upstream.accept_source() {
            info!(peer = %p, "upstream session open");
        }
    }

    fn estop(&mut self, now: Instant) -> bool {
        let asserted = self.estop.asserted(now);
        if asserted && self.estop_first.is_none() {
            self.estop_first = Some(now);
        }
        asserted
    }

    fn after_datagram(
        &mut self,
        _ctl: &Controller,
        t: Instant,
        d: &[u8],
        r: &Result<Event, Dropped>,
    ) {
        let fresh = match r {
            Ok(_) => true,
            Err(Dropped { fresh, .. }) => *fresh,
        };
        if fresh {
            self.rtt.on_authenticated(d);
        }
        match r {
            Ok(Event::Chunk(a)) => {
                self.rtt.on_chunk_complete(t, d);
                debug!(k = a.k, delay_frames = a.delay_frames, "chunk accepted");
            }
            Ok(Event::Hello(h)) => debug!(?h, "hello from the policy"),
            Ok(Event::Reject(r)) => debug!(?r, "reject from the policy"),
            Ok(_) => {}
            Err(e) => {
                if matches!(
                    e.reason,
                    RejectReason::Stale | RejectReason::FromFuture | RejectReason::UnknownRequest
                ) {
                    self.rtt.on_chunk_complete(t, d);
                }
                debug!(reason = ?e.reason, fresh = e.fresh, answered = e.answered, "datagram dropped");
            }
        }
    }
}

/// Why the loop was asked to stop.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum StopReason {
    Duration,
    Signal,
}

/// Runs the daemon until it stops; returns the summary and whether the robot came to rest.
///
/// # Errors
/// A message for the user: bad arguments, a device that cannot be opened, a failed sleep.
pub fn run(args: &Args, stop: &AtomicBool) -> Result<Summary, String> {
    let config: RobotConfig = args.config.load()?;
    let method = Method::from_name(&args.method).ok_or_else(|| {
        format!(
            "unknown method {:?}: sync, async, async-blend, simple, infer or train",
            args.method
        )
    })?;
    if let Some(d) = args.duration {
        if !(d > 0.0 && d.is_finite()) {
            return Err("--duration must be positive".into());
        }
    }
    if !(args.stop_timeout > 0.0 && args.stop_timeout.is_finite()) {
        return Err("--stop-timeout must be positive".into());
    }
    if !(args.status_interval > 0.0 && args.status_interval.is_finite()) {
        return Err("--status-interval must be positive".into());
    }
    let can_spec = CanSpec::parse(&args.can)?;
    let up_spec = UpstreamSpec::parse(&args.upstream)?;
    let key = read_key(&args.key)?;

    let clock = MonoClock::new();
    let (bus, bus_counters) = CanBackend::open(&can_spec, &config, args.seed)?;
    let upstream = Upstream::open(&up_spec, args.peer)?;
    let estop = match &args.estop {
        Some(spec) => EStopInput::open(spec, args.estop_active.level(), &config, clock.now())?,
        None => EStopInput::None,
    };
    let uplink_config = UplinkConfig::default();
    let mut entropy = Taped::new(os_entropy()?);
    let mut recorder = args.record.as_deref().map(Recorder::create).transpose()?;
    let can_log = match &args.can_log {
        Some(p) => {
            let names = bus_counters.iter().map(|b| b.name.clone()).collect();
            Some(CanLog::create(p, names, &clock).map_err(|e| format!("{}: {e}", p.display()))?)
        }
        None => None,
    };
    let mut io = DaemonIo {
        clock: &clock,
        rx: VecDeque::with_capacity(can::MAX_RX_PER_PERIOD * bus_counters.len().max(1)),
        bus,
        bus_counters,
        upstream,
        estop,
        can_log,
        rtt: RttTracker::new(Duration::from_secs(60)),
        last_sync: None,
        mit_bus: (0..config.buses().len())
            .map(|i| config.is_mit_bus(i))
            .collect(),
        estop_first: None,
    };
    let period = Duration::from_micros(config.servo_period_us() as i64);
    let rest_speed = rest_speeds(&config);
    let mut limits = LimitCheck::new(&config);
    let mut wake_hist = Histogram::new(HIST_CEILING_US);
    let mut period_hist = Histogram::new(HIST_CEILING_US);
    let mut work_hist = Histogram::new(HIST_CEILING_US);

    info!(
        dof = config.dof(),
        servo_hz = config.servo_hz,
        method = method.as_str(),
        can = %args.can,
        upstream = %io.upstream.describe(),
        peer = ?args.peer,
        "seam run starting"
    );

    let rt = if args.rt {
        let o = rt::enter_realtime(args.rt_priority);
        match &o.sched_fifo {
            Ok(p) => info!(priority = p, "SCHED_FIFO granted"),
            Err(e) => {
                let lim = rt::rtprio_limit();
                warn!(error = %e, rtprio_limit = ?lim, "SCHED_FIFO refused: running under the default scheduler");
            }
        }
        match &o.mlockall {
            Ok(()) => info!("mlockall granted: memory locked"),
            Err(e) => warn!(error = %e, "mlockall refused: memory may page"),
        }
        RtSummary {
            requested: true,
            sched_fifo_priority: o.sched_fifo.as_ref().ok().copied(),
            sched_fifo_error: o.sched_fifo.err(),
            mlockall: o.mlockall.is_ok(),
            mlockall_error: o.mlockall.err(),
        }
    } else {
        RtSummary {
            requested: false,
            sched_fifo_priority: None,
            sched_fifo_error: None,
            mlockall: false,
            mlockall_error: None,
        }
    };

    // SIGUSR1 asks for a fault reset (an operator's reset button, through a supervisor).
    let reset = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGUSR1, Arc::clone(&reset))
        .map_err(|e| format!("cannot install the SIGUSR1 handler: {e}"))?;
    let start = clock.now();
    let mut node = Node::new(config, method, key, uplink_config, start, &mut entropy)
        .map_err(|e| e.to_string())?;
    let description = recorder.is_some().then(|| Description {
        entropy: entropy.bytes,
        ..Description::new(&config, method, start, "file".into(), "seam run")
    });
    let mut overruns_recorded = 0u32;
    let mut pacer = Pacer::new(start + period, period);
    let end = args
        .duration
        .map(|d| start + Duration::from_micros((d * 1e6) as i64));
    let stop_timeout = Duration::from_micros((args.stop_timeout * 1e6) as i64);
    let status_every = Duration::from_micros((args.status_interval * 1e6) as i64);
    let mut next_status = start + status_every;
    let mut stop_at: Option<(Instant, StopReason)> = None;
    let mut rest_at: Option<Instant> = None;
    let mut disabled_at: Option<Instant> = None;
    let mut last_wake: Option<Instant> = None;
    let mut last_state = node.state();
    let mut running_ticks = 0u64;
    let mut refused_seen = [0u64; REJECT_REASONS];
    // Per drive: the fault last seen and whether commissioning was seen to finish, so each
    // change is logged once.
    let mut drives_seen: Vec<(Option<DriveFault>, bool)> =
        vec![(None, false); node.controller().drives().count()];
    let mut now;

    loop {
        let wake = pacer
            .wait(&clock)
            .map_err(|e| format!("clock_nanosleep: {e}"))?;
        now = wake.now;
        wake_hist.record(wake.latency_us());
        if let Some(prev) = last_wake {
            let err = ((now - prev) - period).as_micros().unsigned_abs();
            period_hist.record(err);
        }
        last_wake = Some(now);

        // A fault reset asked for (SIGUSR1): refused while the e-stop is asserted.
        if reset.swap(false, Ordering::Relaxed) {
            let asserted = io.estop.asserted(now);
            let done = node.reset_faults(now, asserted);
            if let Some(r) = recorder.as_mut() {
                r.operator(StepKind::ResetFaults { estop: asserted }, now, done);
            }
            if done {
                info!("faults reset: the drives are walked to operation enabled again");
            } else {
                warn!(state = %node.state(), estop = asserted, "fault reset refused (nothing latched, or the e-stop is asserted)");
            }
        }

        // Stop requests.
        if stop_at.is_none() {
            let reason = if stop.load(Ordering::Relaxed) {
                Some(StopReason::Signal)
            } else if end.is_some_and(|e| now >= e) {
                Some(StopReason::Duration)
            } else {
                None
            };
            if let Some(r) = reason {
                let done = node.request_stop(now);
                if let Some(rec) = recorder.as_mut() {
                    rec.operator(StepKind::RequestStop, now, done);
                }
                info!(reason = ?r, state = %node.state(), "stop requested: stopping under jerk limits, drives held enabled");
                stop_at = Some((now, r));
            }
        }

        // One servo period: CAN in, upstream in, e-stop, tick, CAN out, upstream out.
        io.read_buses(now);
        let overruns = u32::try_from(pacer.overruns).unwrap_or(u32::MAX);
        node.set_servo_overruns(overruns);
        match recorder.as_mut() {
            Some(rec) => {
                if overruns != overruns_recorded {
                    overruns_recorded = overruns;
                    let _ = rec.begin(StepKind::ServoOverruns { count: overruns }, now);
                    rec.commit();
                }
                match rec.begin(StepKind::Poll, now) {
                    Some(buf) => {
                        node.poll(now, &mut Recording::new(&mut io, buf));
                        tick_note(node.controller(), buf);
                    }
                    None => {
                        node.poll(now, &mut io);
                    }
                }
                rec.commit();
            }
            None => {
                node.poll(now, &mut io);
            }
        }
        io.upstream.flush();

        let ctl = node.controller();
        let state = ctl.state();
        if state == SafetyState::Running {
            running_ticks += 1;
        }
        limits.push(now, ctl.command(), state);
        if state != last_state {
            info!(from = %last_state, to = %state, "controller state");
            last_state = state;
        }
        let joints = ctl.config().joints();
        for ((seen, d), j) in drives_seen.iter_mut().zip(ctl.drives()).zip(joints) {
            let commissioned = matches!(
                d.stage(),
                Stage::Starting | Stage::Enabling | Stage::Enabled
            );
            if commissioned && !seen.1 {
                info!(joint = %j.joint.name, node = d.id(), sdo = d.counters().sdo, "drive commissioned");
            }
            if d.fault() != seen.0 {
                if let Some(f) = d.fault() {
                    error!(joint = %j.joint.name, node = d.id(), bus = j.group.bus, fault = %f, "drive fault");
                }
            }
            *seen = (d.fault(), commissioned);
        }
        if now >= next_status {
            next_status += status_every;
            // Refused datagrams, summed over the status interval: visible at INFO without a
            // line per datagram, whatever the rate of a flood.
            let refused = node.uplink().refused_by_reason();
            if let Some(text) = refusals_since(&refused_seen, &refused) {
                info!(refused = %text, "datagrams refused since the last status");
            }
            refused_seen = refused;
            let sc = ctl.scheduler().counters();
            let w = wake_hist.summary();
            info!(
                state = %state,
                t = %now,
                requests = sc.requests,
                received = sc.received,
                executed = sc.executed,
                stale = sc.stale,
                rejected = sc.rejected,
                wake_p99_us = w.p99,
                wake_max_us = w.max,
                overruns = pacer.overruns,
                rtt_median_us = io.rtt.summary().median,
                peer = ?io.upstream.peer(),
                "status"
            );
        }

        if let Some((t0, _)) = stop_at {
            if rest_at.is_none() && at_rest(ctl, &rest_speed) {
                rest_at = Some(now);
                if args.on_exit == OnExit::Hold {
                    break;
                }
                info!("at rest: switching the drives off");
                let done = node.disable_drives();
                if let Some(rec) = recorder.as_mut() {
                    rec.operator(StepKind::DisableDrives, now, done);
                }
                if !done {
                    warn!(state = %node.state(), "the drives cannot be switched off in this state");
                    break;
                }
            }
            if let Some(r) = rest_at {
                if node.controller().drives_disabled() {
                    disabled_at = Some(now);
                    info!(ms = (now - r).as_secs_f64() * 1e3, "drives switched off");
                    break;
                }
                if now - r > DISABLE_TIMEOUT {
                    warn!("not every drive reported switch-on disabled in time");
                    break;
                }
            } else if now - t0 > stop_timeout {
                warn!(
                    timeout_s = args.stop_timeout,
                    "not at rest at the stop timeout"
                );
                break;
            }
        }
        let done = clock.now();
        work_hist.record((done - now).as_micros().max(0).unsigned_abs());
        // The next period starts no sooner than 0.9 of a period after this one's last SYNC
        // went out, and on the grid.
        pacer.finish(io.last_sync.take().unwrap_or(now), done);

        // Idle until shortly before the next deadline, serving datagrams as they arrive:
        // chunks are taken at their arrival time and time-sync requests answered at once.
        loop {
            let left = pacer.next_deadline() - clock.now() - IDLE_GUARD;
            if left <= Duration::ZERO {
                break;
            }
            let left = std::time::Duration::from_micros(left.as_micros().unsigned_abs());
            if !io.upstream.wait(left) {
                break;
            }
            let t = clock.now();
            let served = match recorder.as_mut() {
                Some(rec) => {
                    let n = match rec.begin(StepKind::ServeLink, t) {
                        Some(buf) => node.serve_link(t, &mut Recording::new(&mut io, buf)),
                        None => node.serve_link(t, &mut io),
                    };
                    rec.commit();
                    n
                }
                None => node.serve_link(t, &mut io),
            };
            if served == 0 {
                // Woken by something the transport did not deliver (a foreign or broken
                // datagram): do not spin on it.
                break;
            }
        }
    }

    if let (Some(rec), Some(description)) = (recorder, description) {
        let st = rec.finish(description)?;
        info!(
            node_calls = st.steps,
            dropped = st.dropped,
            "session recorded"
        );
    }
    let (t_stop, reason) = stop_at.unwrap_or((now, StopReason::Duration));
    let can_log = match io.can_log.take() {
        Some(l) => Some(l.finish().map_err(|e| format!("CAN log: {e}"))?),
        None => None,
    };
    let ctl = node.controller();
    let sim = io.bus.sim();
    let summary = Summary {
        method: method.as_str().to_string(),
        can: args.can.clone(),
        upstream: io.upstream.describe(),
        dof: config.dof(),
        servo_hz: config.servo_hz,
        seconds: (now - start).as_secs_f64(),
        rt,
        timing: TimingSummary {
            period_us: period.as_micros().unsigned_abs(),
            periods: pacer.periods,
            wake_latency_us: wake_hist.summary(),
            period_error_us: period_hist.summary(),
            work_us: work_hist.summary(),
            overruns: pacer.overruns,
            skipped: pacer.skipped,
            rephased: pacer.rephased,
        },
        stop: StopSummary {
            reason: match reason {
                StopReason::Duration => "duration",
                StopReason::Signal => "signal",
            }
            .to_string(),
            requested_at_s: (t_stop - start).as_secs_f64(),
            at_rest: rest_at.is_some(),
            stop_ms: (rest_at.unwrap_or(now) - t_stop).as_secs_f64() * 1e3,
            final_state: ctl.state().to_string(),
            drives_disabled: disabled_at.is_some(),
            disable_ms: disabled_at
                .zip(rest_at)
                .map(|(d, r)| (d - r).as_secs_f64() * 1e3),
            final_command_speed_ratio: limits.last_speed_ratio,
            final_drive_speed_ratio: sim.map(can::SimBackend::speed_ratio),
        },
        controller: controller_summary(ctl, running_ticks),
        limits: limits.stats,
        link: link_summary(node.uplink(), &io.upstream),
        rtt_us: io.rtt.summary(),
        can_buses: io.bus_counters.clone(),
        drives: seam_world::drive_report::drive_reports(ctl),
        estop: summary::EStopSummary {
            first_asserted_s: io.estop_first.map(|t| (t - start).as_secs_f64()),
            ..io.estop.summary()
        },
        sim_bus_utilisation_max: sim.map(can::SimBackend::utilisation_max),
        can_log,
    };
    info!(
        at_rest = summary.stop.at_rest,
        stop_ms = summary.stop.stop_ms,
        overruns = summary.timing.overruns,
        log_lines_dropped = logwriter::dropped(),
        "seam run stopped"
    );
    Ok(summary)
}

/// Runs `seam run`.
///
/// # Errors
/// A message for the user; also when the robot did not come to rest in time (after the
/// summary is printed).
pub fn main(args: Args) -> Result<(), String> {
    init_logging();
    let stop = stop_flag()?;
    let summary = run(&args, &stop);
    flush_logging();
    let summary = summary?;
    if args.json {
        print_json(&summary)?;
    } else {
        print!("{}", summary.text());
    }
    let refused: Vec<String> = summary
        .drives
        .iter()
        .filter(|d| d.commissioning_failed)
        .filter_map(seam_world::drive_report::DriveReport::fault_line)
        .collect();
    if !refused.is_empty() {
        Err(format!(
            "never ran: {} drive(s) did not commission: {}",
            refused.len(),
            refused.join("; ")
        ))
    } else if summary.stop.at_rest {
        Ok(())
    } else {
        Err(format!(
            "the robot did not come to rest within {} s of the stop request",
            args.stop_timeout
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn key_files() {
        let hex = "00112233445566778899aabbccddeeff00112233445566778899AABBCCDDEEFF";
        assert!(parse_key(hex).is_ok());
        assert!(parse_key(&hex[..62]).is_err());
        assert!(parse_key(&format!("{}zz", &hex[..62])).is_err());
        assert!(parse_key(&format!("{hex}00")).is_err());
        let dir = std::env::temp_dir().join(format!("seam-key-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("key");
        std::fs::write(&p, format!("  {hex}\n\n")).unwrap();
        let k = read_key(&p).unwrap();
        assert_eq!(
            k.tag(b"x"),
            parse_key(hex).unwrap().tag(b"x"),
            "whitespace around the digits is ignored"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn estop_specs_parse_and_a_can_estop_takes_its_frames() {
        let c = RobotConfig::bimanual();
        let bus1 = c.buses()[1].name.as_str().to_string();
        let t = Instant::from_millis;
        let mut e = EStopInput::open(
            &format!("can:{bus1}:0x0F0:200"),
            ActiveLevel::High,
            &c,
            t(0),
        )
        .unwrap();
        let f = |data: &[u8]| CanFrame::new_standard(0x0F0, data).unwrap();
        assert!(
            !e.asserted(t(100)),
            "the relay has the timeout to speak first"
        );
        assert!(!e.on_frame(0, t(1), &f(&[0])), "another bus");
        assert!(e.on_frame(1, t(1), &f(&[0])));
        assert!(!e.on_frame(1, t(1), &CanFrame::new_standard(0x0F1, &[0]).unwrap()));
        assert!(!e.asserted(t(150)));
        assert!(e.asserted(t(202)), "no frame for 200 ms");
        assert!(e.on_frame(1, t(210), &f(&[1])));
        assert!(e.asserted(t(211)), "pressed");
        assert!(matches!(
            EStopInput::open("can:2:2047:5", ActiveLevel::High, &c, t(0)),
            Ok(EStopInput::Can { bus: 2, .. })
        ));
        for bad in [
            "can:9:0x0F0:100",
            "can:0:0x800:100",
            "can:0:0x0F0:0",
            "can:0:0x0F0",
            "file:/nonexistent/estop",
            "gpio:gpiochip0",
            "gpio:gpiochip0:x",
            "gpio:gpiochip0:3:active-high",
            // No such chip here (nor any GPIO chip on the test kernels).
            "gpio:/nonexistent/gpiochip9:3",
        ] {
            let err = EStopInput::open(bad, ActiveLevel::High, &c, t(0)).unwrap_err();
            assert!(err.contains("--estop"), "{bad}: {err}");
        }
    }

    #[test]
    fn every_run_draws_other_entropy() {
        use rand_chacha::rand_core::RngCore;
        let a = os_entropy().unwrap().next_u64();
        let b = os_entropy().unwrap().next_u64();
        assert_ne!(a, b, "two runs would share nonces");
    }
}
