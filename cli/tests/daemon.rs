//! `seam run` as a process: the real-time loop on the in-process simulated drives, its stop
//! on `--duration` and on SIGTERM, and a small policy over UDP speaking
//! `seam-link-protocol` directly.
#![allow(clippy::unwrap_used)]
#![allow(clippy::panic, clippy::indexing_slicing)]

use seam_controller::RobotConfig;
use seam_hal::Instant;
use seam_link_protocol::serial::{encode_frame, FrameDecoder, MAX_ENCODED, MAX_FRAME};
use seam_link_protocol::session::{hello_key, Initiator, Role};
use seam_link_protocol::{
    datagrams, Chunk, Hello, Key, LinkConfig, Message, Receiver, Sender, TimeSyncRequest,
    MAX_DATAGRAM, NO_SESSION, VERSION,
};
use serde_json::Value;
use std::io::{Read, Write};
use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::Duration;

const KEY_HEX: &str = "5e5e5e5e5e5e5e5e5e5e5e5e5e5e5e5e5e5e5e5e5e5e5e5e5e5e5e5e5e5e5e5e";

/// A scratch directory with a key file, removed on drop.
struct Scratch(PathBuf);

impl Scratch {
    fn new(name: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("seam-daemon-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("key"), format!("{KEY_HEX}\n")).unwrap();
        Scratch(dir)
    }
    fn key(&self) -> PathBuf {
        self.0.join("key")
    }
    /// The e-stop input file, written with `asserted`'s state.
    fn estop(&self, asserted: bool) -> PathBuf {
        let path = self.0.join("estop");
        set_estop(&path, asserted);
        path
    }
}

/// A UDP port on the loopback interface that nothing listens on (free when asked).
fn free_udp_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// Writes the e-stop input file `path`: `1` asserted, `0` released.
fn set_estop(path: &Path, asserted: bool) {
    std::fs::write(path, if asserted { "1\n" } else { "0\n" }).unwrap();
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn seam_run(scratch: &Scratch, upstream: &str, extra: &[&str]) -> Child {
    seam_run_logging(scratch, upstream, extra, "warn")
}

fn seam_run_logging(scratch: &Scratch, upstream: &str, extra: &[&str], log: &str) -> Child {
    Command::new(env!("CARGO_BIN_EXE_seam"))
        .args([
            "run",
            "--method",
            "async",
            "--can",
            "sim",
            "--upstream",
            upstream,
        ])
        .arg("--key")
        .arg(scratch.key())
        .args(["--json", "--rt"])
        .args(extra)
        .env("RUST_LOG", log)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn summary(out: &Output) -> Value {
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "status {}\n{stdout}\n{stderr}",
        out.status
    );
    serde_json::from_str(&stdout).unwrap_or_else(|e| panic!("{e}: {stdout}\n{stderr}"))
}

fn u(v: &Value, path: &str) -> u64 {
    v.pointer(path)
        .and_then(Value::as_u64)
        .unwrap_or_else(|| panic!("{path} missing in {v}"))
}

fn f(v: &Value, path: &str) -> f64 {
    v.pointer(path)
        .and_then(Value::as_f64)
        .unwrap_or_else(|| panic!("{path} missing in {v}"))
}

/// What every run must show: the period kept, the stop completed at rest, nothing over a
/// limit.
fn check_loop_and_stop(s: &Value, seconds: Option<f64>, reason: &str) {
    let hz = u(s, "/servo_hz") as f64;
    let periods = u(s, "/timing/periods") as f64;
    let elapsed = f(s, "/seconds");
    if let Some(seconds) = seconds {
        // The run's length is counted from the loop's start.
        assert!(
            (elapsed - seconds).abs() < 0.5,
            "ran {elapsed} s, expected about {seconds} s"
        );
    }
    // Deadlines: one period apart, re-phased only to keep two periods (two SYNCs on a bus)
    // at least 0.9 of a period apart. So no more periods than the time allows, and an
    // interval longer than a period only where the deadlines re-phased (at most half a
    // period more than the periods it skipped).
    let skipped = u(s, "/timing/skipped") as f64;
    let rephased = u(s, "/timing/rephased") as f64;
    let period_s = 1.0 / hz;
    let max_latency_s = u(s, "/timing/wake_latency_us/max") as f64 * 1e-6;
    assert!(periods <= elapsed / period_s + 1.0, "{}", s["timing"]);
    assert!(
        elapsed <= (periods + skipped + 0.5 * rephased + 1.0) * period_s + max_latency_s,
        "{periods} periods, {skipped} skipped, {rephased} re-phased in {elapsed} s at {hz} Hz\n{}",
        s["timing"]
    );
    for b in s["can_buses"].as_array().unwrap() {
        let shortest = b["sync_interval_min_us"].as_u64().unwrap() as f64 * 1e-6;
        assert!(
            shortest >= 0.9 * period_s,
            "two SYNCs {shortest} s apart: {b}"
        );
        assert_eq!(b["syncs"].as_u64().unwrap() as f64, periods, "{b}");
    }
    assert_eq!(u(s, "/controller/ticks"), u(s, "/timing/periods"));
    assert_eq!(u(s, "/timing/wake_latency_us/count") as f64, periods);
    // Overruns depend on the machine: other processes (and, in a VM, the host taking the
    // CPU away) delay wake-ups by milliseconds even under SCHED_FIFO. Only a loop that
    // cannot keep up at all is caught here; the median wake-up shows that it sleeps to its
    // deadlines.
    let overruns = u(s, "/timing/overruns") as f64;
    assert!(overruns <= 0.5 * periods, "{}", s["timing"]);
    let median = u(s, "/timing/wake_latency_us/median");
    let bound = if s["rt"]["sched_fifo_priority"].is_u64() {
        200
    } else {
        1_000
    };
    assert!(median < bound, "{}", s["timing"]);
    assert_eq!(s["stop"]["reason"], reason);
    assert_eq!(s["stop"]["at_rest"], true, "{}", s["stop"]);
    assert!(
        f(s, "/stop/final_drive_speed_ratio") < 0.01,
        "{}",
        s["stop"]
    );
    assert!(
        f(s, "/stop/final_command_speed_ratio") < 1e-9,
        "{}",
        s["stop"]
    );
    // The stop was the requested one: held, then the drives switched off in order (the
    // default `--on-exit disable`), nothing latched.
    assert_eq!(
        s["stop"]["final_state"], "holding (Requested)",
        "{}",
        s["stop"]
    );
    assert_eq!(s["stop"]["drives_disabled"], true, "{}", s["stop"]);
    assert!(f(s, "/stop/disable_ms") < 200.0, "{}", s["stop"]);
    assert_eq!(u(s, "/controller/stops_requested"), 1);
    assert_eq!(u(s, "/controller/estops"), 0);
    assert_eq!(u(s, "/controller/faults"), 0);
    assert_eq!(u(s, "/limits/violations"), 0, "{}", s["limits"]);
    assert!(u(s, "/limits/samples") > 0);
    // The drives came up: the controller heard them on every bus and they heard it.
    for b in s["can_buses"].as_array().unwrap() {
        assert!(
            b["rx"].as_u64().unwrap() > 0 && b["tx"].as_u64().unwrap() > 0,
            "{b}"
        );
        assert_eq!(b["tx_errors"], 0, "{b}");
    }
    assert_eq!(u(s, "/controller/can_unrouted"), 0);
}

#[test]
fn sim_run_keeps_its_period_and_stops_at_rest_after_its_duration() {
    let scratch = Scratch::new("duration");
    let log = scratch.0.join("can.log");
    let child = seam_run(
        &scratch,
        "udp:127.0.0.1:0",
        &["--duration", "3", "--can-log", log.to_str().unwrap()],
    );
    let s = summary(&child.wait_with_output().unwrap());
    check_loop_and_stop(&s, Some(3.0), "duration");
    // No policy: the robot held after enabling; no session opened, so nothing went
    // upstream and every Status and Telemetry was counted as not sent.
    assert_eq!(u(&s, "/controller/chunks_received"), 0);
    assert_eq!(u(&s, "/link/sessions"), 0);
    assert_eq!(u(&s, "/link/statuses_sent"), 0);
    assert!(
        u(&s, "/link/no_session") >= 3 + 30,
        "3 Status, 30 Telemetry"
    );
    assert_eq!(u(&s, "/link/transport/tx"), 0);
    // The CAN log holds every frame sent and received, in candump format.
    let text = std::fs::read_to_string(&log).unwrap();
    let entries = seam_sim_bus::candump::parse_log(&text).unwrap();
    let frames: u64 = s["can_buses"]
        .as_array()
        .unwrap()
        .iter()
        .map(|b| b["rx"].as_u64().unwrap() + b["tx"].as_u64().unwrap())
        .sum();
    assert_eq!(entries.len() as u64, frames);
    assert_eq!(u(&s, "/can_log/lines"), frames);
    assert_eq!(u(&s, "/can_log/dropped"), 0);
    let config = RobotConfig::bimanual();
    for b in config.buses() {
        assert!(entries
            .iter()
            .any(|e| e.iface == b.name.as_str() && e.frame.raw_id() == 0x080));
    }
}

#[test]
fn sigterm_stops_the_robot_and_exits_zero() {
    let scratch = Scratch::new("sigterm");
    let mut child = seam_run_logging(&scratch, "udp:127.0.0.1:0", &["--duration", "60"], "info");
    // Wait for the drives to be enabled (the log says so), let it hold for a second, then
    // send SIGTERM.
    let stderr = child.stderr.take().unwrap();
    let (seen_tx, seen_rx) = std::sync::mpsc::channel();
    let reader = std::thread::spawn(move || {
        use std::io::BufRead;
        let mut log = String::new();
        for line in std::io::BufReader::new(stderr).lines() {
            let line = line.unwrap();
            if line.contains("controller state") && line.contains("to=holding") {
                let _ = seen_tx.send(());
            }
            log.push_str(&line);
            log.push('\n');
        }
        log
    });
    seen_rx
        .recv_timeout(Duration::from_secs(30))
        .expect("the drives never came up");
    std::thread::sleep(Duration::from_secs(1));
    let status = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let s = summary(&child.wait_with_output().unwrap());
    let log = reader.join().unwrap();
    check_loop_and_stop(&s, None, "signal");
    let at = f(&s, "/stop/requested_at_s");
    assert!(at > 1.0 && at < 3.0, "stop requested at {at} s\n{log}");
    assert!(log.contains("stop requested"), "{log}");
    assert!(
        log.contains("SCHED_FIFO"),
        "the --rt outcome is logged either way\n{log}"
    );
}

/// The reference trajectory of the little policy: every joint sways by ±10 % of its range
/// around where it started, at 0.5 Hz, a function of time alone, so consecutive chunks
/// agree.
fn sway<'a>(mid: &'a [f32], amp: &'a [f32], t_s: f64) -> impl Iterator<Item = f32> + 'a {
    let s = (2.0 * std::f64::consts::PI * 0.5 * t_s).sin() as f32;
    mid.iter().zip(amp).map(move |(m, a)| m + a * s)
}

/// The policy's end of the upstream: a UDP socket or the master side of a pty.
enum PolicyEnd {
    Udp {
        sock: UdpSocket,
        daemon: String,
    },
    Pty {
        master: serialport::TTYPort,
        decoder: Box<FrameDecoder<MAX_ENCODED>>,
        frames: std::collections::VecDeque<Vec<u8>>,
    },
}

impl PolicyEnd {
    fn send(&mut self, datagram: &[u8]) {
        match self {
            PolicyEnd::Udp { sock, daemon } => {
                let _ = sock.send_to(datagram, daemon.as_str());
            }
            PolicyEnd::Pty { master, .. } => {
                let mut f = [0u8; MAX_FRAME];
                let n = encode_frame(datagram, &mut f).unwrap();
                master.write_all(&f[..n]).unwrap();
            }
        }
    }

    /// The next datagram, waiting up to about 2 ms.
    fn recv(&mut self) -> Option<Vec<u8>> {
        match self {
            PolicyEnd::Udp { sock, .. } => {
                let mut buf = [0u8; 2048];
                let n = sock.recv(&mut buf).ok()?;
                Some(buf[..n].to_vec())
            }
            PolicyEnd::Pty {
                master,
                decoder,
                frames,
            } => {
                if frames.is_empty() {
                    let mut buf = [0u8; 4096];
                    let n = master.read(&mut buf).ok()?;
                    decoder.feed_all(&buf[..n], |f| {
                        if let Ok(datagram) = f {
                            frames.push_back(datagram.to_vec());
                        }
                    });
                }
                frames.pop_front()
            }
        }
    }
}

/// What the policy saw.
#[derive(Debug, Default)]
struct PolicyRun {
    hello_back: bool,
    syncs_back: u64,
    statuses: u64,
    requests: u64,
    chunks_sent: u64,
}

/// A small policy: Hello until a session is open, then a time-sync request every 0.5 s and a
/// chunk of the sway for every request, stamped with the request's t_obs; until the daemon
/// exits.
fn run_policy(child: &mut Child, end: &mut PolicyEnd, config: &RobotConfig) -> PolicyRun {
    let (dof, h) = (config.dof(), config.h);
    let frame_s = config.frame_period_us() as f64 * 1e-6;
    let amp: Vec<f32> = config
        .joints()
        .map(|j| (0.1 * (j.joint.limits.max - j.joint.limits.min)) as f32)
        .collect();
    let key = Key::new([0x5e; 32]);
    let mut initiator = Initiator::new(key.clone(), [0x11; 16]);
    let hello_tx = hello_key(&key, Role::Policy);
    let mut tx: Option<Sender> = None;
    let mut rx = Receiver::new(
        hello_key(&key, Role::Controller),
        LinkConfig::new(dof as u8, h as u8).unwrap(),
    );
    let clock = std::time::Instant::now();
    let now = || Instant::from_micros(clock.elapsed().as_micros() as u64);
    let mut out = vec![0u8; 8 * MAX_DATAGRAM];
    let mut send = |msg: &Message, tx: &mut Sender, end: &mut PolicyEnd| {
        let n = tx.encode(msg, &mut out).unwrap();
        for d in datagrams(&out[..n]) {
            end.send(d);
        }
    };
    let hello = Message::Hello(Hello {
        protocol_version: VERSION,
        dof: dof as u8,
        h: h as u8,
        s: config.s as u8,
        frame_period_us: config.frame_period_us() as u32,
        servo_period_us: config.servo_period_us() as u32,
        nonce: initiator.nonce(),
        echo: NO_SESSION,
    });
    let mut run = PolicyRun::default();
    let mut mid: Option<Vec<f32>> = None;
    let mut last_sync = std::time::Instant::now() - Duration::from_secs(1);
    let mut last_hello = last_sync;
    while child.try_wait().unwrap().is_none() {
        match tx.as_mut() {
            None if last_hello.elapsed() > Duration::from_millis(200) => {
                send(&hello, &mut Sender::new(hello_tx.clone(), 1, 0), end);
                last_hello = std::time::Instant::now();
            }
            Some(tx) if last_sync.elapsed() > Duration::from_millis(500) => {
                let t1_us = now().as_micros();
                send(
                    &Message::TimeSyncRequest(TimeSyncRequest { t1_us }),
                    tx,
                    end,
                );
                last_sync = std::time::Instant::now();
            }
            _ => {}
        }
        let Some(d) = end.recv() else { continue };
        let Ok(Some(got)) = rx.receive(now(), &d) else {
            continue;
        };
        match got.message {
            Message::Hello(hb) => {
                assert_eq!((usize::from(hb.dof), usize::from(hb.h)), (dof, h));
                if let Ok(Some(keys)) = initiator.on_hello(&hb.echo, &hb.nonce) {
                    rx.open(keys.rx);
                    tx = Some(Sender::new(keys.tx, 1, 1));
                    last_sync = std::time::Instant::now() - Duration::from_secs(1);
                    run.hello_back = true;
                }
            }
            Message::TimeSyncReply(_) => run.syncs_back += 1,
            Message::Status(_) => run.statuses += 1,
            Message::InferenceRequest(r) => {
                run.requests += 1;
                let mid = mid.get_or_insert_with(|| r.state.to_vec());
                let t0 = r.t_obs_us as f64 * 1e-6;
                let mut frames = seam_link_protocol::heapless::Vec::new();
                for j in 0..h {
                    frames.extend(sway(mid, &amp, t0 + j as f64 * frame_s));
                }
                let chunk = Message::Chunk(Chunk {
                    request_id: r.request_id,
                    t_obs_us: r.t_obs_us,
                    dof: dof as u8,
                    h: h as u8,
                    flags: 0,
                    frames,
                });
                if let Some(tx) = tx.as_mut() {
                    send(&chunk, tx, end);
                    run.chunks_sent += 1;
                }
            }
            _ => {}
        }
    }
    run
}

/// What a run with the policy must show, whatever the transport.
fn check_policy_run(s: &Value, run: &PolicyRun) {
    check_loop_and_stop(s, Some(5.0), "duration");
    assert!(
        run.hello_back && run.syncs_back >= 3 && run.statuses >= 3,
        "{run:?}"
    );
    // A request every s = 4 frames (0.4 s) from the first hold on: about 12 in 5 s.
    assert!(run.requests >= 8, "{run:?}");
    // The first Hello may go out before the daemon reads its input: answered once each.
    assert!(u(s, "/link/hellos") >= 1);
    let answered = u(s, "/link/time_syncs");
    assert!(answered == run.syncs_back || answered == run.syncs_back + 1);
    assert_eq!(u(s, "/link/requests_sent"), run.requests);
    assert_eq!(u(s, "/controller/chunks_received"), run.chunks_sent);
    let executed = u(s, "/controller/chunks_executed");
    assert!(
        executed + 1 >= run.chunks_sent && executed >= 8,
        "{executed} chunks executed\n{}",
        s["controller"]
    );
    assert!(
        u(s, "/controller/running_ticks") > 250,
        "{}",
        s["controller"]
    );
    // At most one chunk (answering the last request) can arrive after the stop cleared the
    // requests in flight; nothing else is refused.
    let refused = &s["link"]["refused"];
    let late = u(s, "/link/refused/UnknownRequest");
    assert!(late <= 1, "{refused}");
    assert_eq!(u(s, "/controller/chunks_rejected"), late, "{refused}");
    let total: u64 = refused
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_u64().unwrap())
        .sum();
    assert_eq!(total, late, "{refused}");
    assert_eq!(u(s, "/limits/violations"), 0);
    // The limiters' counters: each of the 6 groups is stepped in every running tick (not
    // before the drives are enabled), seams are met by offsets, the last-resort clamp is
    // unused.
    let limiter = &s["controller"]["limiter"];
    let modes: u64 = ["pass_through", "rejoin", "stopping", "holding"]
        .iter()
        .map(|m| limiter[format!("{m}_ticks")].as_u64().unwrap())
        .sum();
    assert_eq!(modes % 6, 0, "{limiter}");
    assert!(modes >= 6 * u(s, "/controller/running_ticks"), "{limiter}");
    assert!(modes <= 6 * u(s, "/controller/ticks"), "{limiter}");
    assert!(u(s, "/controller/limiter/offsets_planned") > 0);
    assert_eq!(u(s, "/controller/limiter/position_clamps"), 0);
    assert_eq!(u(s, "/controller/limiter/ruckig_errors"), 0);
    // The joints really moved (the sway), within their limits.
    assert!(f(s, "/limits/max_v_ratio") > 0.01, "{}", s["limits"]);
    // Every chunk's round trip was measured.
    assert_eq!(u(s, "/rtt_us/count"), run.chunks_sent);
    assert!(u(s, "/rtt_us/median") < 20_000, "{}", s["rtt_us"]);
    // Everything the policy heard was sent.
    let heard = 1 + run.syncs_back + run.statuses + run.requests;
    assert!(
        u(s, "/link/transport/tx") >= heard,
        "{}",
        s["link"]["transport"]
    );
}

/// `seam run --can sim` for 5 s with `extra` arguments, a policy answering it over UDP
/// from a socket of its own, checked as every policy run is: the summary and the policy's
/// address.
fn run_with_a_udp_policy(scratch: &Scratch, extra: &[&str]) -> (Value, SocketAddr) {
    // A free port for the daemon.
    let port = free_udp_port();
    let daemon = format!("127.0.0.1:{port}");
    let args: Vec<&str> = ["--duration", "5"].iter().chain(extra).copied().collect();
    let mut child = seam_run(scratch, &format!("udp:{daemon}"), &args);
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    sock.set_read_timeout(Some(Duration::from_millis(2)))
        .unwrap();
    let local = sock.local_addr().unwrap();
    let mut end = PolicyEnd::Udp { sock, daemon };
    let run = run_policy(&mut child, &mut end, &RobotConfig::bimanual());
    let s = summary(&child.wait_with_output().unwrap());
    check_policy_run(&s, &run);
    (s, local)
}

#[test]
fn a_policy_over_udp_gets_its_chunks_executed_within_limits() {
    let scratch = Scratch::new("policy-udp");
    let (s, local) = run_with_a_udp_policy(&scratch, &[]);
    // Replies went to the policy's address, learnt from its datagrams.
    assert_eq!(s["link"]["peer"].as_str(), Some(local.to_string().as_str()));
    assert_eq!(u(&s, "/link/transport/peer_changes"), 1);
}

/// A session of the daemon recorded with `--record` (a policy over UDP, the requested stop
/// and the drives switched off at the end) replays into a new controller identically, frame
/// for frame and datagram for datagram; without the key file it cannot be replayed.
#[test]
fn a_recorded_session_replays_identically() {
    let scratch = Scratch::new("record");
    let path_s = scratch.0.join("session.mcap").display().to_string();
    let _ = run_with_a_udp_policy(&scratch, &["--record", &path_s]);
    let replay = |key: bool| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_seam"));
        c.args(["replay", &path_s]);
        if key {
            c.arg("--key").arg(scratch.key());
        }
        c.output().unwrap()
    };
    let out = replay(true);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && text.contains("identical"),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = replay(false);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--key"));
}

#[test]
fn a_policy_over_serial_gets_its_chunks_executed_within_limits() {
    use serialport::{SerialPort, TTYPort};
    let config = RobotConfig::bimanual();
    let scratch = Scratch::new("policy-serial");
    let (mut master, slave) = TTYPort::pair().unwrap();
    master.set_timeout(Duration::from_millis(2)).unwrap();
    let device = slave.name().unwrap();
    let mut child = seam_run(
        &scratch,
        &format!("serial:{device}:921600"),
        &["--duration", "5"],
    );
    let mut end = PolicyEnd::Pty {
        master,
        decoder: Box::new(FrameDecoder::new()),
        frames: std::collections::VecDeque::new(),
    };
    let run = run_policy(&mut child, &mut end, &config);
    let s = summary(&child.wait_with_output().unwrap());
    drop(slave);
    check_policy_run(&s, &run);
    assert!(s["link"]["peer"].is_null());
    assert_eq!(u(&s, "/link/transport/rx_errors"), 0);
}

/// `--estop FILE`: the daemon reads the input every period; asserted mid-run it latches the
/// e-stop fault, and the run still ends at rest, its summary saying why.
#[test]
fn the_estop_input_latches_the_fault() {
    let scratch = Scratch::new("estop");
    let estop = scratch.estop(false);
    let child = seam_run(
        &scratch,
        "udp:127.0.0.1:0",
        &["--duration", "3", "--estop", estop.to_str().unwrap()],
    );
    std::thread::sleep(std::time::Duration::from_millis(1500));
    set_estop(&estop, true);
    let s = summary(&child.wait_with_output().unwrap());
    assert_eq!(u(&s, "/controller/estops"), 1, "{s}");
    assert_eq!(s["stop"]["final_state"], "fault (e-stop)", "{s}");
    assert_eq!(s["stop"]["at_rest"], true, "{s}");
    assert_eq!(u(&s, "/limits/violations"), 0, "{s}");
}

/// A latched e-stop is cleared only by a reset (SIGUSR1) once released: refused while still
/// asserted, then the drives are walked up again and the run ends as a requested stop.
#[test]
fn a_released_estop_is_reset_by_sigusr1() {
    let scratch = Scratch::new("estop-reset");
    let estop = scratch.estop(true);
    let child = seam_run_logging(
        &scratch,
        "udp:127.0.0.1:0",
        &[
            "--duration",
            "5",
            "--estop",
            &format!("file:{}", estop.display()),
        ],
        "info",
    );
    let usr1 = |pid: u32| {
        let ok = Command::new("kill")
            .args(["-USR1", &pid.to_string()])
            .status()
            .unwrap()
            .success();
        assert!(ok, "kill -USR1");
    };
    std::thread::sleep(std::time::Duration::from_millis(1500));
    usr1(child.id()); // still asserted: refused
    std::thread::sleep(std::time::Duration::from_millis(500));
    set_estop(&estop, false);
    std::thread::sleep(std::time::Duration::from_millis(300));
    usr1(child.id()); // released: reset
    let out = child.wait_with_output().unwrap();
    let log = String::from_utf8_lossy(&out.stderr).into_owned();
    let s = summary(&out);
    assert_eq!(u(&s, "/controller/estops"), 1, "{s}");
    assert!(log.contains("fault reset refused"), "{log}");
    assert!(log.contains("faults reset"), "{log}");
    assert_eq!(s["stop"]["final_state"], "holding (Requested)", "{s}");
    assert_eq!(s["stop"]["drives_disabled"], true, "{s}");
    assert_eq!(u(&s, "/limits/violations"), 0, "{s}");
}

/// `seam serve` against a robot of another shape (the daemon runs the 8-DoF single arm, the
/// server the default 20-DoF robot) stops with a clear error instead of refusing the robot's
/// datagrams forever: the daemon answers the refused Hello at its source with its own, which
/// offers no session and names the robot.
#[test]
fn serve_against_a_robot_of_another_shape_exits_with_an_error() {
    let scratch = Scratch::new("serve-shape");
    let port = free_udp_port();
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/single-arm.toml");
    let daemon = seam_run(
        &scratch,
        &format!("udp:127.0.0.1:{port}"),
        &["--duration", "5", "--config", config],
    );
    let started = std::time::Instant::now();
    let serve = Command::new(env!("CARGO_BIN_EXE_seam"))
        .args(["serve", "--upstream", &format!("udp:127.0.0.1:{port}")])
        .arg("--key")
        .arg(scratch.key())
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&serve.stderr);
    assert!(!serve.status.success(), "{err}");
    assert!(err.contains("shape"), "{err}");
    assert!(
        started.elapsed() < Duration::from_secs(4),
        "{:?}",
        started.elapsed()
    );
    let s = summary(&daemon.wait_with_output().unwrap());
    assert!(u(&s, "/link/refused/WrongShape") >= 1, "{}", s["link"]);
    assert_eq!(u(&s, "/link/transport/peer_changes"), 0);
}

/// The policy's very first datagram, a Hello sent once, is answered at its source with a
/// session offered (no repeat needed).
#[test]
fn the_first_hello_is_answered() {
    let config = RobotConfig::bimanual();
    let scratch = Scratch::new("first-hello");
    let port = free_udp_port();
    let child = seam_run(
        &scratch,
        &format!("udp:127.0.0.1:{port}"),
        &["--duration", "3"],
    );
    // Wait for the daemon's socket, then send one Hello, once.
    let bound = |p: u16| {
        std::fs::read_to_string("/proc/net/udp")
            .unwrap()
            .lines()
            .skip(1)
            .any(|l| {
                l.split_whitespace()
                    .nth(1)
                    .is_some_and(|a| a.ends_with(&format!(":{p:04X}")))
            })
    };
    let t0 = std::time::Instant::now();
    while !bound(port) {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "daemon did not bind"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    let key = Key::new([0x5e; 32]);
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    sock.set_read_timeout(Some(Duration::from_millis(50)))
        .unwrap();
    let mut tx = Sender::new(hello_key(&key, Role::Policy), 1, 0);
    let mut out = vec![0u8; MAX_DATAGRAM];
    let hello = Hello {
        protocol_version: VERSION,
        dof: config.dof() as u8,
        h: config.h as u8,
        s: config.s as u8,
        frame_period_us: config.frame_period_us() as u32,
        servo_period_us: config.servo_period_us() as u32,
        nonce: [0x22; 16],
        echo: NO_SESSION,
    };
    let n = tx.encode(&Message::Hello(hello), &mut out).unwrap();
    let sent = std::time::Instant::now();
    sock.send_to(&out[..n], ("127.0.0.1", port)).unwrap();
    let mut rx = Receiver::new(
        hello_key(&key, Role::Controller),
        LinkConfig::new(hello.dof, hello.h).unwrap(),
    );
    let mut buf = [0u8; 2048];
    let mut answered = None;
    // Sent once: any answer is the answer to this Hello.
    while sent.elapsed() < Duration::from_secs(2) && answered.is_none() {
        let Ok(n) = sock.recv(&mut buf) else { continue };
        if let Ok(Some(r)) = rx.receive(Instant::ZERO, &buf[..n]) {
            if matches!(r.message, Message::Hello(h) if h.echo == [0x22; 16] && h.nonce != NO_SESSION)
            {
                answered = Some(sent.elapsed());
            }
        }
    }
    let s = summary(&child.wait_with_output().unwrap());
    assert!(answered.is_some(), "no Hello back in 2 s: {}", s["link"]);
    assert_eq!(u(&s, "/link/hellos"), 1);
}
