//! Arbitrary timestamps against the scheduler: chunks whose `t_obs` is any u64 (2^63 µs or
//! more ahead, wrapped, the request's ± anything), arriving at any time, neither panic (the
//! test profile checks overflow) nor stall it: a genuine answer to the next request is
//! executed afterwards, whatever came before.

use proptest::prelude::*;
use seam_controller::config::RobotConfig;
use seam_controller::schedule::{ChunkError, ChunkIn, Method, Scheduler};
use seam_hal::{Duration, Instant};

/// A chunk inside every limit: each joint at the middle of its range.
fn frames(config: &RobotConfig) -> Vec<f32> {
    let mid: Vec<f32> = config
        .joints()
        .map(|j| (0.5 * (j.joint.limits.min + j.joint.limits.max)) as f32)
        .collect();
    (0..config.h).flat_map(|_| mid.iter().copied()).collect()
}

/// Polls until the scheduler has a request ready; its id and t_obs.
fn next_request(s: &mut Scheduler, now: &mut Instant, servo: Duration) -> (u32, Instant) {
    for _ in 0..10_000 {
        s.poll(*now, true);
        if let Some(r) = s.take_request() {
            return (r.id, r.t_obs);
        }
        *now += servo;
    }
    panic!("no request in 10,000 ticks");
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(128))]

    #[test]
    fn any_timestamps_neither_panic_nor_stall(
        method in 0..6usize,
        start in 0u64..(1 << 62),
        garbage in prop::collection::vec((any::<u64>(), any::<i64>(), any::<bool>(), 0u64..2_000_000), 1..24),
    ) {
        let config = RobotConfig::bimanual();
        let method = Method::ALL[method];
        let mut s = Scheduler::new(&config, method);
        let servo = Duration::from_micros(config.servo_period_us() as i64);
        let frames = frames(&config);
        let dof = config.dof();
        let mut now = Instant::from_micros(start);
        for (t_obs, shift, answer_request, wait_us) in garbage {
            // Either a t_obs of anything, or the pending request's id with its t_obs shifted
            // by anything (0 included: a genuine answer, at any delay).
            let (id, t) = if answer_request {
                let (id, t) = next_request(&mut s, &mut now, servo);
                (id, Instant::from_micros(t.as_micros().wrapping_add_signed(shift % (1 << 40))))
            } else {
                (t_obs as u32, Instant::from_micros(t_obs))
            };
            now += Duration::from_micros(wait_us as i64);
            let chunk = ChunkIn { request_id: id, t_obs: t, h: config.h, dof, frames: &frames, diverged: false };
            let _ = s.on_chunk(now, &chunk);
        }
        // A genuine answer, two frames after its observation, is executed.
        let executed = s.counters().executed;
        let mut last = Err(ChunkError::UnknownRequest);
        for _ in 0..3 {
            let (id, t_obs) = next_request(&mut s, &mut now, servo);
            let arrive = t_obs + Duration::from_micros(2 * config.frame_period_us() as i64);
            if arrive > now {
                now = arrive;
            }
            let chunk = ChunkIn { request_id: id, t_obs, h: config.h, dof, frames: &frames, diverged: false };
            last = s.on_chunk(now, &chunk).map(|_| ());
            if last.is_ok() {
                break;
            }
        }
        prop_assert!(last.is_ok(), "a genuine answer was refused: {last:?}");
        prop_assert_eq!(s.counters().executed, executed + 1);
    }
}

/// The case the issue found: a chunk 2^63 µs ahead of now was executed and every later
/// chunk refused as stale.
#[test]
fn a_t_obs_2_pow_63_ahead_is_refused_and_the_next_answer_runs() {
    let config = RobotConfig::bimanual();
    let mut s = Scheduler::new(&config, Method::Async);
    let servo = Duration::from_micros(config.servo_period_us() as i64);
    let frames = frames(&config);
    let mut now = Instant::from_millis(1_000);
    let (id, t_obs) = next_request(&mut s, &mut now, servo);
    for t in [
        (1u64 << 63) + now.as_micros(),
        u64::MAX,
        t_obs.as_micros() + 1,
    ] {
        let c = ChunkIn {
            request_id: id,
            t_obs: Instant::from_micros(t),
            h: config.h,
            dof: config.dof(),
            frames: &frames,
            diverged: false,
        };
        assert!(s.on_chunk(now, &c).is_err(), "t_obs {t} accepted");
    }
    now += Duration::from_millis(200);
    let c = ChunkIn {
        request_id: id,
        t_obs,
        h: config.h,
        dof: config.dof(),
        frames: &frames,
        diverged: false,
    };
    assert!(s.on_chunk(now, &c).is_ok());
    assert_eq!(s.counters().executed, 1);
}
