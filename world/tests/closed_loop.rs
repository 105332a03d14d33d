//! Closed-loop contracts of the whole pipeline (chunk source → authenticated link over a
//! simulated network → controller → CAN → simulated drives): limits hold on the CAN output
//! for every method, for both sources, for adversarial chunks and over a lossy link; every
//! stop path ends at rest within limits; runs are deterministic byte for byte.
#![allow(clippy::expect_used, clippy::indexing_slicing)]

use proptest::prelude::*;
use seam_controller::config::RobotConfig;
use seam_controller::Method;
use seam_policy::ChunkRequest;
use seam_sim_bus::InjectedFault;
use seam_world::linked::NetConfig;
use seam_world::sim::{run, ChunkSource, Response, SimOptions, SimReport};
use seam_world::source::{ReferenceChunks, ScriptedChunks, DEFAULT_STEPS};

mod common;
use common::{quick_timeout_robot, Broken, Silent, Spoil};

fn cfg() -> RobotConfig {
    RobotConfig::bimanual()
}

fn scripted(method: Method, seconds: f64, seed: u64) -> SimReport {
    scripted_with(&cfg(), method, seconds, seed, |_| {})
}

/// A run of `method` on `c` for `seconds` with the scripted source, both of `seed`, and
/// the options `edit` sets.
fn scripted_with(
    c: &RobotConfig,
    method: Method,
    seconds: f64,
    seed: u64,
    edit: impl FnOnce(&mut SimOptions),
) -> SimReport {
    let mut o = SimOptions::new(method, seconds, seed);
    edit(&mut o);
    run(c, &o, &mut ScriptedChunks::new(c, seed)).report
}

fn assert_within_limits(r: &SimReport) {
    assert_eq!(
        r.limits.violations, 0,
        "{}: command violations: {r:#?}",
        r.method
    );
    assert_eq!(r.can_violations, 0, "{}: CAN violations: {r:#?}", r.method);
    assert!(
        r.can_quantisation_counts <= 0.5 + 1e-6,
        "{}: {}",
        r.method,
        r.can_quantisation_counts
    );
    assert!(r.limits.max_v_ratio <= 1.0 + 1e-6);
    assert!(r.limits.max_a_ratio <= 1.0 + 1e-6);
    assert!(r.limits.max_j_ratio <= 1.0 + 1e-6);
}

/// Every request and chunk went over the link, and the link refused nothing.
fn assert_link_carried_everything(r: &SimReport) {
    let l = &r.link;
    assert!(l.host.hello, "{}: no Hello exchange: {l:#?}", r.method);
    // Requests are one datagram each: the policy saw all but those the network lost.
    let seen = l.host.requests as u32;
    assert!(seen <= r.requests, "{}: {l:#?}", r.method);
    assert!(
        r.requests - seen <= l.network.lost as u32,
        "{}: {l:#?}",
        r.method
    );
    assert_eq!(
        l.host.chunks_sent + l.host.in_progress,
        l.host.requests - l.host.unanswered - l.host.unencodable,
        "{}",
        r.method
    );
    assert_eq!(l.host.refused, 0, "{}: {l:#?}", r.method);
    assert_eq!(l.controller_dropped, 0, "{}: {l:#?}", r.method);
    assert!(
        l.host.syncs > 0 && l.host.statuses > 0,
        "{}: {l:#?}",
        r.method
    );
    let e = l.clock_error_us.expect("clock synchronised");
    assert!(e.abs() < 5_000, "{}: clock error {e} us", r.method);
}

#[test]
fn every_method_runs_within_limits() {
    for m in Method::ALL {
        let r = scripted(m, 8.0, 3);
        assert_within_limits(&r);
        assert_link_carried_everything(&r);
        assert!(r.chunks_executed >= 5, "{m}: {r:#?}");
        assert!(r.running_ticks > 1_000, "{m}: {r:#?}");
        // Only the chunks in flight when the end asked for a stop are refused (their
        // requests were given up).
        assert!(r.chunks_rejected <= 2, "{m}: {}", r.chunks_rejected);
        assert_eq!(
            r.chunks_received,
            r.chunks_executed + r.chunks_stale + r.chunks_skipped + r.chunks_rejected,
            "{m}: every chunk accounted for"
        );
        // The run ends with the requested stop, at rest.
        assert_eq!(r.final_state, "holding (Requested)", "{m}");
        assert!(
            r.stop_ms.is_some_and(|ms| ms < 2_000.0),
            "{m}: {:?}",
            r.stop_ms
        );
    }
}

#[test]
fn blending_shrinks_the_seam() {
    let a = scripted(Method::Async, 8.0, 4);
    let b = scripted(Method::AsyncBlend, 8.0, 4);
    assert!(a.switches > 5 && b.switches > 5);
    assert!(
        b.seam_jump_mean < 0.5 * a.seam_jump_mean,
        "async {} vs async-blend {}",
        a.seam_jump_mean,
        b.seam_jump_mean
    );
}

#[test]
fn same_seed_same_can_log_byte_for_byte() {
    let c = cfg();
    let log = |seed: u64, m: Method, reference: bool| {
        let mut scripted = ScriptedChunks::new(&c, seed);
        let mut model = ReferenceChunks::new(&c, seed, DEFAULT_STEPS).expect("model");
        let src: &mut dyn ChunkSource = if reference { &mut model } else { &mut scripted };
        let mut o = SimOptions::new(m, 3.0, seed);
        o.can_log = true;
        o.net.loss = 0.02;
        run(&c, &o, src).can_log.expect("log")
    };
    for (m, reference) in [
        (Method::Sync, false),
        (Method::AsyncBlend, false),
        (Method::Train, false),
        (Method::Infer, true),
    ] {
        let a = log(7, m, reference);
        let b = log(7, m, reference);
        assert!(a.lines().count() > 10_000, "{m}");
        assert_eq!(a, b, "{m}: runs differ");
        assert_ne!(a, log(8, m, reference), "{m}: seed has no effect");
    }
}

fn ends_at_rest(r: &SimReport) {
    assert_within_limits(r);
    assert!(
        r.final_speed_ratio < 1e-6,
        "{}: still moving: {r:#?}",
        r.method
    );
}

/// The run ended in a state whose name starts with `state`, at rest within limits.
fn ends_at_rest_in(r: &SimReport, state: &str) {
    assert!(
        r.final_state.starts_with(state),
        "{}: ends in {}, not {state}",
        r.method,
        r.final_state
    );
    ends_at_rest(r);
}

#[test]
fn a_silent_source_is_an_underrun_not_a_timeout() {
    // The source answers nothing from 4 s on. The policy host keeps syncing its clock, so
    // the link stays alive, even under a short upstream timeout: the plan runs out.
    for (c, method, seed) in [
        (cfg(), Method::Async, 5),
        (quick_timeout_robot(), Method::AsyncBlend, 6),
    ] {
        let mut src = Silent {
            inner: ScriptedChunks::new(&c, seed),
            until_us: 4_000_000,
        };
        let r = run(&c, &SimOptions::new(method, 9.0, seed), &mut src).report;
        let counts = (r.counters.underruns, r.counters.timeouts);
        assert_eq!(counts, (1, 0), "{method}: {r:#?}");
        ends_at_rest_in(&r, "holding (Underrun)");
    }
}

#[test]
fn upstream_timeout_stops_within_limits() {
    // The link goes down at 3 s (the policy host falls silent) and stays down.
    let c = quick_timeout_robot();
    let r = scripted_with(&c, Method::AsyncBlend, 9.0, 6, |o| {
        o.link_down = Some((3.0, 100.0))
    });
    assert_eq!(r.counters.timeouts, 1, "{r:#?}");
    ends_at_rest_in(&r, "holding (UpstreamTimeout)");
}

#[test]
fn a_link_back_after_the_session_timeout_opens_a_new_session_and_runs_again() {
    // Down from 3 s to 7 s: the controller holds (upstream timeout); the policy, silent
    // for 3 s, closes its session and handshakes again once the link is back.
    let c = quick_timeout_robot();
    let mut o = SimOptions::new(Method::AsyncBlend, 14.0, 6);
    o.link_down = Some((3.0, 7.0));
    let before = scripted_with(&c, Method::AsyncBlend, 3.0, 6, |_| {}).chunks_executed;
    let r = run(&c, &o, &mut ScriptedChunks::new(&c, 6)).report;
    assert_eq!(r.counters.timeouts, 1, "{r:#?}");
    assert_eq!(r.link.sessions, 2, "{:#?}", r.link);
    // Chunks ran again after the second session opened (about 5 s of running).
    assert!(
        r.chunks_executed >= before + 8,
        "{} vs {before} by 3 s",
        r.chunks_executed
    );
    assert_eq!(r.final_state, "holding (Requested)", "{}", r.final_state);
    assert!(r.stop_ms.is_some_and(|ms| ms < 2_000.0), "{:?}", r.stop_ms);
}

#[test]
fn drive_fault_stops_all_groups_and_latches() {
    for fault in [
        InjectedFault::OverTemperature,
        InjectedFault::EncoderLoss,
        InjectedFault::Silent,
    ] {
        let r = scripted_with(&cfg(), Method::Infer, 7.0, 9, |o| {
            o.drive_fault = Some((4.0, 3, fault));
        });
        assert_eq!(r.counters.faults, 1, "{fault:?}: {r:#?}");
        ends_at_rest_in(&r, "fault (dof 3");
    }
}

#[test]
fn estop_stops_immediately_within_limits() {
    let r = scripted_with(&cfg(), Method::Async, 7.0, 11, |o| {
        o.estop = Some((4.0, 4.5))
    });
    assert_eq!(r.counters.estops, 1, "{r:#?}");
    ends_at_rest_in(&r, "fault (e-stop)");
}

/// Chunks chosen by the property test: each frame a random point anywhere within limits
/// (the wildest a valid chunk can be), occasionally garbage that must be refused.
struct Adversary {
    frames: Vec<Vec<f32>>,
    delays: Vec<u64>,
    n: usize,
    dof: usize,
    h: usize,
}

impl ChunkSource for Adversary {
    fn respond(&mut self, req: &ChunkRequest) -> Option<Response> {
        let i = self.n;
        self.n += 1;
        let base = &self.frames[i % self.frames.len()];
        let frames: Vec<f32> = (0..self.h * self.dof)
            .map(|k| base[k % base.len()])
            .collect();
        Some(Response {
            request_id: if i % 11 == 10 {
                req.request_id + 1000
            } else {
                req.request_id
            },
            t_obs_us: req.t_obs_us,
            frames,
            delay_us: self.delays[i % self.delays.len()],
            diverged: false,
        })
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 12, .. ProptestConfig::default() })]

    #[test]
    fn limits_hold_for_adversarial_chunks(
        method in prop::sample::select(Method::ALL.to_vec()),
        unit in prop::collection::vec(prop::collection::vec(0.0f32..=1.0, 20..60), 1..6),
        delays in prop::collection::vec(0u64..2_500_000, 1..8),
    ) {
        let c = cfg();
        let dof = c.dof();
        // Scale unit values into each joint's range.
        let lims: Vec<_> = c.joints().map(|j| j.joint.limits).collect();
        let frames: Vec<Vec<f32>> = unit
            .iter()
            .map(|u| u.iter().enumerate().map(|(k, x)| {
                let l = lims[k % dof];
                (l.min + f64::from(*x) * (l.max - l.min)) as f32
            }).collect())
            .collect();
        let mut src = Adversary { frames, delays, n: 0, dof, h: c.h };
        let r = run(&c, &SimOptions::new(method, 3.0, 1), &mut src).report;
        prop_assert_eq!(r.limits.violations, 0, "{:#?}", r);
        prop_assert_eq!(r.can_violations, 0, "{:#?}", r);
        prop_assert!(r.limits.max_j_ratio <= 1.0 + 1e-6);
    }
}

#[test]
fn reference_policy_runs_within_limits_over_the_link() {
    let c = cfg();
    for m in Method::ALL {
        let mut src = ReferenceChunks::new(&c, 12, DEFAULT_STEPS).expect("model");
        let r = run(&c, &SimOptions::new(m, 8.0, 12), &mut src).report;
        assert_within_limits(&r);
        assert_link_carried_everything(&r);
        // Sync waits out every chunk's delay after its s frames; the others run on.
        let want = if m == Method::Sync { 3 } else { 5 };
        assert!(r.chunks_executed >= want, "{m}: {r:#?}");
        // Only chunks in flight at the end's requested stop are refused.
        assert!(r.chunks_rejected <= 2, "{m}: {r:#?}");
        assert_eq!(src.refused, 0, "{m}");
    }
}

#[test]
fn lossy_link_loses_chunks_not_limits() {
    let r = scripted_with(&cfg(), Method::AsyncBlend, 12.0, 13, |o| {
        o.net = NetConfig {
            loss: 0.08,
            jitter_mean_us: 15_000,
            ..NetConfig::default()
        };
    });
    assert_within_limits(&r);
    let l = &r.link;
    assert!(l.network.lost > 10, "{l:#?}");
    assert!(l.incomplete > 0, "a lost fragment drops its chunk: {l:#?}");
    assert!(l.host.chunks_sent as u32 > r.chunks_received, "{r:#?}");
    assert!(r.chunks_executed >= 10, "{r:#?}");
    assert_eq!(l.controller_dropped, 0, "loss is not a refusal: {l:#?}");
}

#[test]
fn broken_chunks_are_refused_at_the_link() {
    let c = cfg();
    // Chunks broken in every way the link checks: wrong length, NaN, out of limits. None
    // of them reaches the scheduler, and every one is answered with a Reject.
    let mut src = Broken::new(
        ScriptedChunks::new(&c, 14),
        4,
        &[
            (1, Spoil::Short),
            (2, Spoil::Set(7, f32::NAN)),
            (3, Spoil::Set(3, 50.0)),
        ],
    );
    let r = run(&c, &SimOptions::new(Method::Async, 10.0, 14), &mut src).report;
    assert_within_limits(&r);
    let l = &r.link;
    let by = |name: &str| {
        l.controller_dropped_by_reason
            .iter()
            .find(|(n, _)| n == name)
            .map_or(0, |(_, k)| *k)
    };
    assert!(
        by("WrongShape") >= 5 && by("NonFinite") >= 5 && by("OutOfLimits") >= 5,
        "{l:#?}"
    );
    // Every refusal of the link is a rejected chunk; beyond them, only the chunks still in
    // flight when the run's end asked for a stop (their requests were given up).
    let at_link = by("WrongShape") + by("NonFinite") + by("OutOfLimits");
    let beyond = u64::from(r.chunks_rejected) - at_link;
    assert!(beyond <= 2, "{beyond} rejected beyond the link's: {r:#?}");
    assert!(l.host.rejects >= 15, "every refusal answered: {l:#?}");
    assert!(
        r.chunks_executed >= 5,
        "the good quarter still runs: {r:#?}"
    );
}

/// A source that notes the ids it is asked for.
struct Numbered {
    inner: ScriptedChunks,
    ids: Vec<u32>,
}

impl ChunkSource for Numbered {
    fn respond(&mut self, req: &ChunkRequest) -> Option<Response> {
        self.ids.push(req.request_id);
        self.inner.respond(req)
    }
}

#[test]
fn the_source_sees_requests_numbered_from_one_whatever_the_wire_ids() {
    // The controller starts each run at a random request id; the policy host numbers the
    // requests it answers 1, 2, 3, ... so that a source's draws follow the run's seed.
    let c = cfg();
    for seed in [3, 4] {
        let mut src = Numbered {
            inner: ScriptedChunks::new(&c, seed),
            ids: Vec::new(),
        };
        let r = run(&c, &SimOptions::new(Method::Async, 5.0, seed), &mut src).report;
        assert!(src.ids.len() >= 10, "{}", src.ids.len());
        let expected: Vec<u32> = (1..=src.ids.len() as u32).collect();
        assert_eq!(src.ids, expected);
        // And the chunks went back under the wire's ids: executed, none unknown.
        assert!(r.chunks_executed >= 8, "{r:#?}");
        assert!(r.chunks_rejected <= 2, "{r:#?}");
    }
}
