//! A chunk source behind the link: requests and chunks cross `seam-link-protocol` through a
//! simulated network.
//!
//! ```text
//! Controller ⇄ Uplink ══ Network (latency, jitter, loss) ══ PolicyEndpoint ⇄ PolicyHost ⇄ ChunkSource
//! ```
//!
//! Every request, chunk, time-sync exchange, Hello, Status and Reject is a real
//! authenticated datagram: encoded, fragmented, MAC'd, carried by the [`Network`] with a
//! seeded per-datagram latency and loss, reassembled and checked on the other side. The
//! policy host runs on its own clock (a fixed offset and a drift from the controller's) and
//! learns the controller's time only through the time-sync exchanges.
//!
//! A [`ChunkSource`]'s `delay_us` is the end-to-end delay it intends, from the request's
//! observation to the chunk's arrival. The host starts its "inference" when the request
//! arrives and sends the chunk at `t_obs + delay_us − (mean downlink latency)`, or at once if
//! that has passed; the network then adds the downlink's own latency and jitter, so arrivals
//! scatter around `t_obs + delay_us` as they would on a real link.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use seam_controller::config::RobotConfig;
use seam_hal::{Duration, Instant};
use seam_link_protocol::{Chunk, Hello, InferenceRequest, Key, LinkConfig, NO_SESSION, VERSION};
use seam_policy::server::{EndpointConfig, PolicyEndpoint, PolicyEvent};
use seam_policy::DelayConfig;
use serde::Serialize;

use crate::sim::ChunkSource;

/// The simulated network and the policy host's clock.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NetConfig {
    /// Fixed one-way latency of every datagram, µs.
    pub latency_us: u64,
    /// Mean of the exponential jitter added to every datagram, µs.
    pub jitter_mean_us: u64,
    /// Probability that a datagram is lost, each direction.
    pub loss: f64,
    /// Policy host clock − controller clock at the start, µs.
    pub clock_offset_us: i64,
    /// Policy host clock rate error, parts per million.
    pub clock_drift_ppm: f64,
}

impl NetConfig {
    /// Latency and jitter of one network leg of `delay` (the policy's delay model), no loss,
    /// the default offset and drift.
    #[must_use]
    pub fn from_delay(delay: &DelayConfig) -> Self {
        NetConfig {
            latency_us: delay.network_latency_us,
            jitter_mean_us: delay.network_jitter_mean_us,
            ..NetConfig::default()
        }
    }
}

impl Default for NetConfig {
    /// One leg of [`DelayConfig::default`] (15 ms + 4 ms mean jitter), no loss (the delay
    /// model has none; set `loss` to study it), the policy host's clock 7.3 s ahead and
    /// 40 ppm fast.
    fn default() -> Self {
        let d = DelayConfig::default();
        NetConfig {
            latency_us: d.network_latency_us,
            jitter_mean_us: d.network_jitter_mean_us,
            loss: 0.0,
            clock_offset_us: 7_300_000,
            clock_drift_ppm: 40.0,
        }
    }
}

/// Which way a datagram travels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Toward {
    /// Controller → policy.
    Policy,
    /// Policy → controller.
    Controller,
}

#[derive(Debug, PartialEq, Eq, PartialOrd, Ord)]
struct Packet {
    at_us: u64,
    seq: u64,
    data: Vec<u8>,
}

/// What the network did.
#[derive(Clone, Copy, Debug, Default, Serialize, PartialEq, Eq)]
pub struct NetStats {
    /// Datagrams sent controller → policy.
    pub to_policy: u64,
    /// Datagrams sent policy → controller.
    pub to_controller: u64,
    /// Datagrams lost (either way), including while the link was down.
    pub lost: u64,
}

/// A seeded datagram network: per-datagram latency `latency + Exp(jitter)`, independent
/// loss, and an optional window during which everything is lost.
#[derive(Debug)]
pub struct Network {
    config: NetConfig,
    rng: ChaCha8Rng,
    seq: u64,
    to_policy: BinaryHeap<Reverse<Packet>>,
    to_controller: BinaryHeap<Reverse<Packet>>,
    down: Option<(Instant, Instant)>,
    stats: NetStats,
}

impl Network {
    /// A network with `config`, seeded.
    #[must_use]
    pub fn new(config: NetConfig, seed: u64) -> Self {
        Network {
            config,
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x6e65_7477_6f72_6b00),
            seq: 0,
            to_policy: BinaryHeap::new(),
            to_controller: BinaryHeap::new(),
            down: None,
            stats: NetStats::default(),
        }
    }

    /// Loses every datagram sent in `[from, to)`.
    pub fn set_down(&mut self, from: Instant, to: Instant) {
        self.down = Some((from, to));
    }

    /// Counters.
    #[must_use]
    pub fn stats(&self) -> NetStats {
        self.stats
    }

    /// Sends `data` at `t` (controller time).
    pub fn send(&mut self, dir: Toward, t: Instant, data: &[u8]) {
        match dir {
            Toward::Policy => self.stats.to_policy += 1,
            Toward::Controller => self.stats.to_controller += 1,
        }
        // Both draws every time, so one datagram's fate does not shift the next one's.
        let lose = self.rng.gen::<f64>() < self.config.loss;
        let u: f64 = self.rng.gen();
        let jitter = -(self.config.jitter_mean_us as f64) * (1.0 - u).ln();
        let down = self.down.is_some_and(|(a, b)| t >= a && t < b);
        if lose || down {
            self.stats.lost += 1;
            return;
        }
        let at_us = t.as_micros() + self.config.latency_us + jitter.round().max(0.0) as u64;
        self.seq += 1;
        let p = Reverse(Packet {
            at_us,
            seq: self.seq,
            data: data.to_vec(),
        });
        match dir {
            Toward::Policy => self.to_policy.push(p),
            Toward::Controller => self.to_controller.push(p),
        }
    }

    /// The next datagram travelling `dir` that has arrived by `now`, with its arrival time.
    pub fn receive(&mut self, dir: Toward, now: Instant) -> Option<(Instant, Vec<u8>)> {
        let q = match dir {
            Toward::Policy => &mut self.to_policy,
            Toward::Controller => &mut self.to_controller,
        };
        if q.peek().is_some_and(|p| p.0.at_us <= now.as_micros()) {
            q.pop().map(|p| (Instant::from_micros(p.0.at_us), p.0.data))
        } else {
            None
        }
    }
}

/// The policy host's clock: `local = t + offset + drift·(t − origin)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HostClock {
    origin_us: u64,
    offset_us: i64,
    rate: f64,
    step_us: i64,
}

impl HostClock {
    /// The clock of `config`, its offset measured at controller time `origin`.
    #[must_use]
    pub fn new(config: &NetConfig, origin: Instant) -> Self {
        HostClock {
            origin_us: origin.as_micros(),
            offset_us: config.clock_offset_us,
            rate: config.clock_drift_ppm * 1e-6,
            step_us: 0,
        }
    }

    /// The clock jumps by `us` (a host whose time was set).
    pub fn step(&mut self, us: i64) {
        self.step_us = self.step_us.saturating_add(us);
    }

    /// The host's reading at controller time `t`.
    #[must_use]
    pub fn local(&self, t: Instant) -> Instant {
        let since = t.as_micros() as f64 - self.origin_us as f64;
        let v = t.as_micros() as f64 + (self.offset_us + self.step_us) as f64 + self.rate * since;
        Instant::from_micros(v.round().max(0.0) as u64)
    }
}

/// What the policy host did.
#[derive(Clone, Copy, Debug, Default, Serialize, PartialEq)]
pub struct HostStats {
    /// Requests decoded.
    pub requests: u64,
    /// Requests the source declined.
    pub unanswered: u64,
    /// Chunks sent.
    pub chunks_sent: u64,
    /// Chunks still being inferred when the run ended.
    pub in_progress: u64,
    /// Responses that could not be put on the wire (too many frames).
    pub unencodable: u64,
    /// Datagrams the endpoint refused.
    pub refused: u64,
    /// Status messages from the controller.
    pub statuses: u64,
    /// Reject messages from the controller.
    pub rejects: u64,
    /// Time-sync exchanges used.
    pub syncs: u64,
    /// Hello received from the controller.
    pub hello: bool,
}

/// The link key of a simulation run, derived from its seed.
#[must_use]
pub fn sim_key(seed: u64) -> Key {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x006b_6579);
    Key::new(rng.gen())
}

/// The controller's Hello for `config` (what the policy announces too), or `None` if the
/// robot does not fit the protocol.
#[must_use]
pub fn robot_hello(config: &RobotConfig) -> Option<Hello> {
    Some(Hello {
        protocol_version: VERSION,
        dof: u8::try_from(config.dof()).ok()?,
        h: u8::try_from(config.h).ok()?,
        s: u8::try_from(config.s).ok()?,
        frame_period_us: u32::try_from(config.frame_period_us()).ok()?,
        servo_period_us: u32::try_from(config.servo_period_us()).ok()?,
        nonce: NO_SESSION,
        echo: NO_SESSION,
    })
}

/// The policy side's checks for `config`: DoF and H (a policy trusts the controller's
/// request values, which it checks for shape and finiteness only).
#[must_use]
pub fn robot_link(config: &RobotConfig) -> Option<LinkConfig> {
    LinkConfig::new(
        u8::try_from(config.dof()).ok()?,
        u8::try_from(config.h).ok()?,
    )
    .ok()
}

struct Inference {
    done: Instant,
    seq: u64,
    chunk: Chunk,
}

/// The policy host: a [`PolicyEndpoint`] on its own clock, answering requests with a
/// [`ChunkSource`].
pub struct PolicyHost {
    endpoint: PolicyEndpoint,
    clock: HostClock,
    running: Vec<Inference>,
    seq: u64,
    downlink_mean: Duration,
    dof: u8,
    h: u8,
    stats: HostStats,
    crashed: bool,
    first_id: Option<u32>,
}

impl PolicyHost {
    /// A host for `config` with the link key `key`, its handshake nonces seeded from
    /// `entropy`; `start` is the controller time at which the host's clock offset is
    /// `net.clock_offset_us`.
    ///
    /// # Errors
    /// A message if the robot does not fit the protocol.
    pub fn new(
        config: &RobotConfig,
        key: Key,
        net: &NetConfig,
        start: Instant,
        entropy: &mut (impl rand::RngCore + rand::CryptoRng),
    ) -> Result<Self, String> {
        let hello = robot_hello(config).ok_or("robot does not fit the link protocol")?;
        let link = robot_link(config).ok_or("robot does not fit the link protocol")?;
        Ok(PolicyHost {
            endpoint: PolicyEndpoint::new(key, link, hello, EndpointConfig::default(), entropy),
            clock: HostClock::new(net, start),
            running: Vec::new(),
            seq: 0,
            downlink_mean: Duration::from_micros((net.latency_us + net.jitter_mean_us) as i64),
            dof: hello.dof,
            h: hello.h,
            stats: HostStats::default(),
            crashed: false,
            first_id: None,
        })
    }

    /// The host stops for good: it neither reads nor sends (its chunks in progress are
    /// lost).
    pub fn crash(&mut self) {
        self.crashed = true;
        self.running.clear();
    }

    /// The host's clock jumps by `ms` milliseconds.
    pub fn step_clock(&mut self, ms: i64) {
        self.clock.step(ms.saturating_mul(1000));
    }

    /// Counters.
    #[must_use]
    pub fn stats(&self) -> HostStats {
        let mut s = self.stats;
        s.hello = self.endpoint.peer_hello().is_some();
        s.in_progress = self.running.len() as u64;
        s
    }

    /// The endpoint.
    #[must_use]
    pub fn endpoint(&self) -> &PolicyEndpoint {
        &self.endpoint
    }

    /// Error of the host's estimate of the controller's clock at controller time `t`, µs.
    #[must_use]
    pub fn clock_error_us(&self, t: Instant) -> Option<i64> {
        let est = self.endpoint.to_controller(self.clock.local(t))?;
        Some(est as i64 - t.as_micros() as i64)
    }

    /// Runs the host up to controller time `now`: takes the datagrams that arrived, starts
    /// inference on requests, sends the chunks whose inference is done, and whatever the
    /// endpoint has due (Hello, time sync).
    pub fn advance(&mut self, now: Instant, net: &mut Network, source: &mut dyn ChunkSource) {
        if self.crashed {
            // Nobody reads: what arrives is lost.
            while net.receive(Toward::Policy, now).is_some() {}
            return;
        }
        while let Some((t, d)) = net.receive(Toward::Policy, now) {
            match self.endpoint.on_datagram(self.clock.local(t), &d) {
                Ok(PolicyEvent::Request(r)) => {
                    self.stats.requests += 1;
                    self.start(t, &r, source);
                }
                Ok(PolicyEvent::Status(_)) => self.stats.statuses += 1,
                Ok(PolicyEvent::Reject(_)) => self.stats.rejects += 1,
                Ok(PolicyEvent::TimeSync(_)) => self.stats.syncs += 1,
                Ok(_) => {}
                Err(_) => self.stats.refused += 1,
            }
        }
        self.running.sort_by_key(|i| (i.done, i.seq));
        let due = self.running.partition_point(|i| i.done <= now);
        for i in self.running.drain(..due) {
            let mut tx = |d: &[u8]| net.send(Toward::Controller, i.done, d);
            if self.endpoint.send_chunk(i.chunk, &mut tx).is_ok() {
                self.stats.chunks_sent += 1;
            }
        }
        let local = self.clock.local(now);
        let _ = self
            .endpoint
            .poll(local, &mut |d| net.send(Toward::Controller, now, d));
    }

    fn start(&mut self, arrived: Instant, r: &InferenceRequest, source: &mut dyn ChunkSource) {
        // Request ids are opaque (the controller starts each run at a random one); the
        // source sees them numbered from 1 in the order they come, so what it draws per
        // request (its noise, its delay, "requests 20–29" of the spike) is a function of the
        // run's seed alone.
        let first = *self.first_id.get_or_insert(r.request_id);
        let mut req = seam_policy::server::chunk_request(r, seam_policy::DEFAULT_BETA);
        req.request_id = r.request_id.wrapping_sub(first).wrapping_add(1);
        let Some(resp) = source.respond(&req) else {
            self.stats.unanswered += 1;
            return;
        };
        let Ok(frames) = seam_link_protocol::heapless::Vec::from_slice(&resp.frames) else {
            self.stats.unencodable += 1;
            return;
        };
        let target = Instant::from_micros(resp.t_obs_us)
            + Duration::from_micros(i64::try_from(resp.delay_us).unwrap_or(i64::MAX));
        let done = (target + Duration::from_micros(-self.downlink_mean.as_micros())).max(arrived);
        self.seq += 1;
        self.running.push(Inference {
            done,
            seq: self.seq,
            chunk: Chunk {
                // Back to the wire's numbering (a source that answers another id keeps the
                // difference).
                request_id: resp
                    .request_id
                    .wrapping_sub(req.request_id)
                    .wrapping_add(r.request_id),
                t_obs_us: resp.t_obs_us,
                dof: self.dof,
                h: self.h,
                flags: if resp.diverged { Chunk::DIVERGED } else { 0 },
                frames,
            },
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn network_delays_and_loses_deterministically() {
        let cfg = NetConfig {
            loss: 0.1,
            ..NetConfig::default()
        };
        let run = |seed| {
            let mut n = Network::new(cfg, seed);
            let mut got = Vec::new();
            for k in 0..1_000u64 {
                n.send(Toward::Policy, Instant::from_millis(k), &k.to_le_bytes());
            }
            while let Some((t, d)) = n.receive(Toward::Policy, Instant::from_secs_for_test(10)) {
                got.push((t, d));
            }
            (got, n.stats())
        };
        let (a, sa) = run(1);
        let (b, _) = run(1);
        assert_eq!(a, b);
        assert_ne!(a, run(2).0);
        assert_eq!(sa.to_policy, 1_000);
        assert_eq!(sa.lost as usize + a.len(), 1_000);
        assert!((60..=140).contains(&sa.lost), "lost {}", sa.lost);
        // Arrival order, every one at least the fixed latency late.
        assert!(a.windows(2).all(|w| w[0].0 <= w[1].0));
        let mean: f64 = a
            .iter()
            .map(|(t, d)| {
                let sent = u64::from_le_bytes(d[..8].try_into().unwrap()) * 1_000;
                assert!(t.as_micros() >= sent + cfg.latency_us);
                (t.as_micros() - sent - cfg.latency_us) as f64
            })
            .sum::<f64>()
            / a.len() as f64;
        assert!((3_000.0..5_000.0).contains(&mean), "jitter mean {mean}");
    }

    #[test]
    fn host_clock_offset_and_drift() {
        let cfg = NetConfig::default();
        let c = HostClock::new(&cfg, Instant::from_secs_for_test(1));
        assert_eq!(
            c.local(Instant::from_secs_for_test(1)).as_micros(),
            8_300_000
        );
        // 100 s later the host has gained 40 ppm · 100 s = 4 ms.
        assert_eq!(
            c.local(Instant::from_secs_for_test(101)).as_micros(),
            108_304_000
        );
    }

    trait Secs {
        fn from_secs_for_test(s: u64) -> Instant;
    }
    impl Secs for Instant {
        fn from_secs_for_test(s: u64) -> Instant {
            Instant::from_millis(s * 1_000)
        }
    }
}
