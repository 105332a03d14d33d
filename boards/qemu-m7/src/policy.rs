//! The policy, as a stub inside the firmware: the policy side of the link protocol over
//! in-memory datagrams, answering every inference request with a chunk.
//!
//! Like `seam_policy::PolicyEndpoint` it opens a session ([`Initiator`]: its Hello under the
//! hello key, once a second until the controller's Hello answers), sends a time-sync request
//! every 500 ms in the session (the first one takes the controller's offer up and opens the
//! session there; later ones keep the upstream alive through a requested stop), and checks
//! every datagram with a [`Receiver`]. Each request is answered with H frames of a smooth
//! trajectory (two sines per DoF, well inside its limits) sampled at t_obs + j·Δ, with a
//! per-chunk disagreement growing along the chunk so that every switch is a real seam; for
//! the policy-side methods the overlap honours the committed plan (w·plan + (1 − w)·new).
//! The chunk is sent, fragmented by [`Sender::encode`], after a delay that varies from
//! request to request between 250 and 850 ms.

use seam_controller::config::{RobotConfig, MAX_DOF};
use seam_hal::{Duration, Instant};
use seam_link_protocol::session::{hello_key, Initiator, Nonce, Role};
use seam_link_protocol::{
    datagrams, Chunk, Hello, InferenceRequest, Key, LinkConfig, Message, Receiver, Sender,
    TimeSyncRequest, MAX_DATAGRAM, MAX_FRAGMENTS, NO_SESSION, VERSION,
};

use crate::io::Datagrams;

/// Chunks being "inferred" at once.
const IN_FLIGHT: usize = 8;
/// The policy's sender id (the controller's is 0).
const SENDER_ID: u8 = 1;

/// One DoF's trajectory: `center + a1·sin(w1·t + φ) + a2·sin(w2·t + 2φ)`, in [lo, hi].
#[derive(Clone, Copy, Default)]
struct Wave {
    center: f64,
    half: f64,
    a1: f64,
    w1: f64,
    a2: f64,
    w2: f64,
    phase: f64,
    lo: f32,
    hi: f32,
}

impl Wave {
    fn at(&self, t: f64) -> f64 {
        self.center
            + self.a1 * libm::sin(self.w1 * t + self.phase)
            + self.a2 * libm::sin(self.w2 * t + 2.0 * self.phase)
    }
}

struct Pending {
    due: Instant,
    chunk: Chunk,
}

/// What the policy saw and did.
#[derive(Clone, Copy, Debug, Default)]
pub struct PolicyCounters {
    /// Hellos sent.
    pub hellos: u32,
    /// Sessions opened.
    pub sessions: u32,
    /// Requests received.
    pub requests: u32,
    /// Chunks sent.
    pub chunks: u32,
    /// Requests not answered: every inference slot was busy.
    pub busy: u32,
    /// Status messages received.
    pub statuses: u32,
    /// Rejects received.
    pub rejects: u32,
    /// Datagrams the receiver refused.
    pub refused: u32,
    /// Messages that could not be encoded.
    pub send_errors: u32,
}

/// The policy end of the link.
pub struct Policy {
    initiator: Initiator,
    hello: Hello,
    hello_key: Key,
    sender: Option<Sender>,
    receiver: Receiver,
    waves: [Wave; MAX_DOF],
    dof: u8,
    h: u8,
    frame_s: f64,
    pending: [Option<Pending>; IN_FLIGHT],
    next_hello: Option<Instant>,
    next_sync: Option<Instant>,
    buf: [u8; MAX_FRAGMENTS * MAX_DATAGRAM],
    /// Counters.
    pub counters: PolicyCounters,
}

impl Policy {
    /// A policy for `config` on link key `key`, its handshake under `nonce`.
    pub fn new(config: &RobotConfig, key: Key, nonce: Nonce) -> Self {
        let dof = config.dof() as u8;
        let h = config.h as u8;
        let mut waves = [Wave::default(); MAX_DOF];
        for (i, (w, j)) in waves.iter_mut().zip(config.joints()).enumerate() {
            let l = j.joint.limits;
            let half = (l.max - l.min) / 2.0;
            let k = i as f64;
            *w = Wave {
                center: (l.max + l.min) / 2.0,
                half,
                a1: 0.25 * half,
                w1: 2.0 * core::f64::consts::PI * (0.10 + 0.005 * k),
                a2: 0.08 * half,
                w2: 2.0 * core::f64::consts::PI * 0.23,
                phase: 0.7 * k,
                lo: l.min as f32,
                hi: l.max as f32,
            };
        }
        let hello = Hello {
            protocol_version: VERSION,
            dof,
            h,
            s: config.s as u8,
            frame_period_us: config.frame_period_us() as u32,
            servo_period_us: config.servo_period_us() as u32,
            nonce: NO_SESSION,
            echo: NO_SESSION,
        };
        let link = LinkConfig::new(dof, h).unwrap_or_else(|_| panic!("robot fits the link"));
        Policy {
            initiator: Initiator::new(key.clone(), nonce),
            hello,
            hello_key: hello_key(&key, Role::Policy),
            sender: None,
            receiver: Receiver::new(hello_key(&key, Role::Controller), link),
            waves,
            dof,
            h,
            frame_s: config.frame_period_us() as f64 * 1e-6,
            pending: [const { None }; IN_FLIGHT],
            next_hello: None,
            next_sync: None,
            buf: [0; MAX_FRAGMENTS * MAX_DATAGRAM],
            counters: PolicyCounters::default(),
        }
    }

    /// Sends what is due at `now` into `out`: the Hello until a session is open, then a
    /// time-sync request every 500 ms and every chunk whose delay has run out.
    pub fn poll<const N: usize>(&mut self, now: Instant, out: &mut Datagrams<N>) {
        if self.sender.is_none() {
            if self.next_hello.is_none_or(|t| now >= t) {
                let hello = Message::Hello(Hello {
                    nonce: self.initiator.nonce(),
                    ..self.hello
                });
                let mut s = Sender::new(self.hello_key.clone(), SENDER_ID, 0);
                self.emit(Some(&mut s), &hello, out);
                self.counters.hellos += 1;
                self.next_hello = Some(now + Duration::from_secs(1));
            }
            return;
        }
        if self.next_sync.is_none_or(|t| now >= t) {
            let sync = Message::TimeSyncRequest(TimeSyncRequest {
                t1_us: now.as_micros(),
            });
            let mut s = self.sender.take();
            self.emit(s.as_mut(), &sync, out);
            self.sender = s;
            self.next_sync = Some(now + Duration::from_millis(500));
        }
        for i in 0..IN_FLIGHT {
            if self.pending[i].as_ref().is_some_and(|p| p.due <= now) {
                if let Some(p) = self.pending[i].take() {
                    let mut s = self.sender.take();
                    self.emit(s.as_mut(), &Message::Chunk(p.chunk), out);
                    self.sender = s;
                    self.counters.chunks += 1;
                }
            }
        }
    }

    /// Takes one datagram from the controller, received at `now`.
    pub fn on_datagram(&mut self, now: Instant, d: &[u8]) {
        let message = match self.receiver.receive(now, d) {
            Ok(Some(r)) => r.message,
            Ok(None) => return,
            Err(_) => {
                self.counters.refused += 1;
                return;
            }
        };
        match message {
            Message::Hello(h) => {
                if let Ok(Some(keys)) = self.initiator.on_hello(&h.echo, &h.nonce) {
                    self.receiver.open(keys.rx);
                    self.sender = Some(Sender::new(keys.tx, SENDER_ID, 1));
                    self.next_sync = None;
                    self.counters.sessions += 1;
                }
            }
            Message::InferenceRequest(r) => {
                self.counters.requests += 1;
                self.infer(&r);
            }
            Message::Status(_) => self.counters.statuses += 1,
            Message::Reject(_) => self.counters.rejects += 1,
            _ => {}
        }
    }

    /// Starts "inference" on `r`: the chunk is made now and sent when its delay is up.
    fn infer(&mut self, r: &InferenceRequest) {
        let Some(slot) = self.pending.iter_mut().find(|p| p.is_none()) else {
            self.counters.busy += 1;
            return;
        };
        let n = self.counters.requests;
        let t_obs = Instant::from_micros(r.t_obs_us);
        let delay_us = 250_000 + (u64::from(n) * 137_000) % 600_000;
        let (dof, h) = (usize::from(self.dof), usize::from(self.h));
        let plan_frames = r.plan_frames();
        let mut frames = heapless::Vec::new();
        for j in 0..h {
            let t = t_obs.as_secs_f64() + j as f64 * self.frame_s;
            let along = j as f64 / h as f64;
            for (i, w) in self.waves.iter().take(dof).enumerate() {
                let disagreement = 0.04 * w.half * libm::sin(1.7 * f64::from(n) + i as f64);
                let mut x = w.at(t) + disagreement * along;
                if j < plan_frames {
                    let weight = f64::from(r.weights.get(j).copied().unwrap_or(0.0));
                    let plan = f64::from(r.plan.get(j * dof + i).copied().unwrap_or(0.0));
                    x = weight * plan + (1.0 - weight) * x;
                }
                let _ = frames.push((x as f32).clamp(w.lo, w.hi));
            }
        }
        *slot = Some(Pending {
            due: t_obs + Duration::from_micros(delay_us as i64),
            chunk: Chunk {
                request_id: r.request_id,
                t_obs_us: r.t_obs_us,
                dof: self.dof,
                h: self.h,
                flags: 0,
                frames,
            },
        });
    }

    /// Encodes `msg` with `sender` and queues its datagrams.
    fn emit<const N: usize>(
        &mut self,
        sender: Option<&mut Sender>,
        msg: &Message,
        out: &mut Datagrams<N>,
    ) {
        match sender.map(|s| s.encode(msg, &mut self.buf)) {
            Some(Ok(n)) => {
                for d in datagrams(&self.buf[..n]) {
                    out.push(d);
                }
            }
            _ => self.counters.send_errors += 1,
        }
    }
}
