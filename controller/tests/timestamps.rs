//! Arbitrary timestamps against the scheduler: chunks whose `t_obs` is any u64 (2^63 µs or
//! more ahead, wrapped, the request's ± anything), arriving at any time, neither panic (the
//! test profile checks overflow) nor stall it: a genuine answer to the next request is
//! executed afterwards, whatever came before.
#![allow(clippy::expect_used)]

use proptest::prelude::*;
use seam_controller::config::RobotConfig;
use seam_controller::harness::{mid_range_frames, next_request};
use seam_controller::schedule::{Accepted, ChunkError, Method, Scheduler};
use seam_hal::{Duration, Instant};

/// The next request's id and t_obs, polling from `now` on.
fn request(s: &mut Scheduler, now: &mut Instant, servo: Duration) -> (u32, Instant) {
    next_request(s, now, servo, 10_000).expect("a request in 10,000 ticks")
}

/// Offers the chunk inside every limit (each joint at the middle of its range) at `now`
/// as the answer to request `id` observed at `t_obs`, checked as every chunk is.
fn offer(
    s: &mut Scheduler,
    config: &RobotConfig,
    now: Instant,
    id: u32,
    t_obs: Instant,
) -> Result<Accepted, ChunkError> {
    let chunk = s
        .check_frames(id, t_obs, &mid_range_frames(config), false)
        .expect("mid-range frames pass the check");
    s.on_chunk(now, &chunk)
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
        let mut now = Instant::from_micros(start);
        for (t_obs, shift, answer_request, wait_us) in garbage {
            // Either a t_obs of anything, or the pending request's id with its t_obs shifted
            // by anything (0 included: a genuine answer, at any delay).
            let (id, t) = if answer_request {
                let (id, t) = request(&mut s, &mut now, servo);
                (id, Instant::from_micros(t.as_micros().wrapping_add_signed(shift % (1 << 40))))
            } else {
                (t_obs as u32, Instant::from_micros(t_obs))
            };
            now += Duration::from_micros(wait_us as i64);
            let _ = offer(&mut s, &config, now, id, t);
        }
        // A genuine answer, two frames after its observation, is executed.
        let executed = s.counters().executed;
        let mut last = Err(ChunkError::UnknownRequest);
        for _ in 0..3 {
            let (id, t_obs) = request(&mut s, &mut now, servo);
            let arrive = t_obs + Duration::from_micros(2 * config.frame_period_us() as i64);
            if arrive > now {
                now = arrive;
            }
            last = offer(&mut s, &config, now, id, t_obs).map(|_| ());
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
    let mut now = Instant::from_millis(1_000);
    let (id, t_obs) = request(&mut s, &mut now, servo);
    for t in [
        (1u64 << 63) + now.as_micros(),
        u64::MAX,
        t_obs.as_micros() + 1,
    ] {
        let got = offer(&mut s, &config, now, id, Instant::from_micros(t));
        assert!(got.is_err(), "t_obs {t} accepted");
    }
    now += Duration::from_millis(200);
    assert!(offer(&mut s, &config, now, id, t_obs).is_ok());
    assert_eq!(s.counters().executed, 1);
}
