//! The policy server: `seam serve`, the reference model answering a controller over the link.
//!
//! `seam serve --upstream udp:DAEMON_ADDR:PORT --key FILE [--config FILE] [--steps N]
//! [--seed S] [--chunks N]` binds an ephemeral UDP port, introduces itself to the daemon
//! (Hello, then a time-sync request every 500 ms), and answers every inference request with
//! a chunk from the reference world action model ([`seam_world::source::ReferenceChunks`], built
//! for the robot so that its chunks lie within the joint limits) using the request's method
//! (`simple`, `infer`, `train` while denoising; plain sampling otherwise). Chunks carry the
//! request's observation time, which is controller time. It runs until Ctrl-C, or until `N`
//! chunks were sent with `--chunks`, then prints a summary on stdout; logs go to stderr
//! (`RUST_LOG`, default `info`).

use std::net::{SocketAddr, ToSocketAddrs};
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use seam_hal::time::SystemClock;
use seam_hal::udp::UdpLink;
use seam_link_protocol::{DecodeError, InferenceRequest, Key, RejectReason};
use seam_policy::server::{
    chunk_request, serve_udp, wire_chunk, EndpointConfig, EndpointError, PolicyEndpoint,
    PolicyEvent, ServeOptions,
};
use tracing::{debug, error, info, warn};

use seam_world::config_file;
use seam_world::linked::{robot_hello, robot_link};
use seam_world::source::{ReferenceChunks, DEFAULT_STEPS};

/// Arguments of `seam serve`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// `udp:DAEMON_ADDR:PORT`: where the daemon (`seam run --upstream udp:...`) listens.
    #[arg(long)]
    pub upstream: String,
    /// The link key: 64 hex digits on one line.
    #[arg(long)]
    pub key: PathBuf,
    /// Robot configuration (TOML); the default robot when omitted. Must match the daemon's.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Euler steps per chunk of the reference model.
    #[arg(long, default_value_t = DEFAULT_STEPS)]
    pub steps: usize,
    /// Seed of the model's noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Exit after sending this many chunks.
    #[arg(long)]
    pub chunks: Option<u64>,
    /// Guidance cap β for `infer`.
    #[arg(long, default_value_t = seam_policy::DEFAULT_BETA)]
    pub beta: f64,
    /// Local address to bind.
    #[arg(long, default_value = "0.0.0.0:0")]
    pub bind: String,
}

/// The daemon's address from `udp:ADDR:PORT`.
///
/// # Errors
/// A message naming what is wrong.
pub fn parse_upstream(spec: &str) -> Result<SocketAddr, String> {
    let rest = spec
        .strip_prefix("udp:")
        .ok_or_else(|| format!("--upstream {spec:?}: expected udp:ADDR:PORT"))?;
    rest.to_socket_addrs()
        .map_err(|e| format!("--upstream {spec:?}: {e}"))?
        .next()
        .ok_or_else(|| format!("--upstream {spec:?}: no address"))
}

/// Reads a key file (64 hex digits).
///
/// # Errors
/// A message naming the file.
pub fn read_key(path: &std::path::Path) -> Result<Key, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    Key::from_hex(&text).map_err(|e| format!("{}: {e}", path.display()))
}

fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

/// Runs `seam serve`.
///
/// # Errors
/// A message for the user.
pub fn main(args: Args) -> Result<(), String> {
    init_logging();
    let robot = config_file::load(args.config.as_deref()).map_err(|e| e.to_string())?;
    let daemon = parse_upstream(&args.upstream)?;
    let key = read_key(&args.key)?;
    if args.steps == 0 {
        return Err("--steps must be at least 1".into());
    }
    if !(args.beta.is_finite() && args.beta >= 0.0) {
        return Err("--beta must be finite and non-negative".into());
    }
    let mut model = ReferenceChunks::new(&robot, args.seed, args.steps)?;
    let hello = robot_hello(&robot).ok_or("robot does not fit the link protocol")?;
    let link_cfg = robot_link(&robot).ok_or("robot does not fit the link protocol")?;
    let mut endpoint = PolicyEndpoint::new(
        key,
        link_cfg,
        hello,
        EndpointConfig::default(),
        &mut crate::os_entropy()?,
    );
    let mut link = UdpLink::bind(args.bind.as_str(), daemon)
        .map_err(|e| format!("cannot bind {}: {e}", args.bind))?;
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&stop)).map_err(|e| e.to_string())?;
    }
    info!(
        local = %link.local_addr().map_or("?".into(), |a| a.to_string()),
        %daemon,
        dof = hello.dof,
        h = hello.h,
        steps = args.steps,
        "seam serve: reference policy ready"
    );
    let beta = args.beta;
    let mut answer = |r: &InferenceRequest| {
        let t0 = std::time::Instant::now();
        let req = chunk_request(r, beta);
        match model.chunk(&req) {
            Ok(c) => match wire_chunk(r.request_id, &c) {
                Ok(w) => {
                    debug!(
                        id = r.request_id,
                        method = ?r.method,
                        us = t0.elapsed().as_micros() as u64,
                        "chunk"
                    );
                    Some(w)
                }
                Err(e) => {
                    warn!(id = r.request_id, "chunk not sent: {e}");
                    None
                }
            },
            Err(e) => {
                warn!(id = r.request_id, "request refused by the model: {e}");
                None
            }
        }
    };
    let options = ServeOptions {
        max_chunks: args.chunks,
        ..ServeOptions::default()
    };
    let clock = SystemClock::new();
    // A robot of another shape (DoF, H, frame period) can never be served: stop and say so
    // instead of refusing its datagrams forever.
    let mismatch = std::cell::Cell::new(None::<&'static str>);
    let shape_error = |what: &'static str| {
        mismatch.set(Some(what));
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
    };
    let mut log = |_t, r: &Result<PolicyEvent, EndpointError>| match r {
        Ok(PolicyEvent::Hello(h)) => info!(?h, "controller hello"),
        Ok(PolicyEvent::Reject(j)) if j.reason == RejectReason::WrongShape => {
            shape_error("the controller refused this policy's shape (Reject WrongShape)")
        }
        Err(EndpointError::Decode(DecodeError::WrongShape)) => {
            shape_error("the controller's messages are of another shape (DoF or H)")
        }
        Err(e @ EndpointError::HelloMismatch(_)) => {
            error!("{e}");
            shape_error("the controller's robot is of another shape (its Hello says so)")
        }
        Ok(PolicyEvent::Reject(j)) => {
            warn!(reason = %j.reason, id = j.request_id, "rejected by the controller")
        }
        Ok(PolicyEvent::Status(s)) => {
            debug!(state = ?s.state, exec = s.counters.chunks_executed, "status")
        }
        Ok(_) => {}
        Err(e) => warn!("datagram refused: {e}"),
    };
    let report = serve_udp(
        &mut link,
        &mut endpoint,
        &clock,
        &mut answer,
        &stop,
        options,
        &mut log,
    )
    .map_err(|e| format!("udp: {e}"))?;
    if let Some(what) = mismatch.get() {
        return Err(format!(
            "{what}: the robot is not the one configured here (dof {}, h {}, frame period {} us); \
             pass its configuration with --config",
            hello.dof, hello.h, hello.frame_period_us
        ));
    }
    println!(
        "seam serve: {} requests, {} chunks, {} unanswered, {} refused datagrams, {} send failures, clock offset {}, {} positions clamped",
        report.requests,
        report.chunks,
        report.unanswered,
        report.refused,
        report.send_failures,
        report
            .offset_us
            .map_or("unknown".to_string(), |o| format!("{o} us")),
        model.clamped,
    );
    if let Some(s) = endpoint.last_status() {
        println!(
            "controller: {:?}, {} requests, {} executed, {} stale, {} skipped, {} rejected",
            s.state,
            s.counters.requests_sent,
            s.counters.chunks_executed,
            s.counters.chunks_stale,
            s.counters.chunks_skipped,
            s.counters.chunks_rejected
        );
    }
    Ok(())
}
