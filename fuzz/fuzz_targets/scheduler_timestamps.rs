#![no_main]
//! The scheduler on chunks with arbitrary timestamps (`seam_controller::schedule`): any
//! `t_obs`, any request id, any arrival time, with overflow checks on. Nothing panics, and
//! afterwards a genuine answer to the next request is executed (no stall).
//!
//! Input: records of 13 bytes, `t_obs` u64 LE, the wait before arrival u32 LE (µs, capped at
//! 2 s), and a flag byte: bit 0 answers the pending request (its id, its `t_obs` plus the
//! record's `t_obs` as a signed shift), bit 1 skips to the next request first.

use libfuzzer_sys::fuzz_target;
use seam_controller::config::RobotConfig;
use seam_controller::harness::{mid_range_frames, next_request};
use seam_controller::schedule::{Method, Scheduler, ValidChunk};
use seam_hal::{Duration, Instant};

fuzz_target!(|data: &[u8]| {
    let config = RobotConfig::bimanual();
    let method = Method::ALL[usize::from(data.first().copied().unwrap_or(0)) % 6];
    let mut s = Scheduler::new(&config, method);
    let servo = Duration::from_micros(config.servo_period_us() as i64);
    let frames = mid_range_frames(&config);
    // Every chunk goes through the one check, as a chunk from the link does.
    let chunk = |s: &Scheduler, id, t_obs| -> ValidChunk {
        s.check_frames(id, t_obs, &frames, false)
            .expect("mid-range frames pass the check")
    };
    let request = |s: &mut Scheduler, now: &mut Instant| {
        next_request(s, now, servo, 10_000).expect("a request in 10,000 ticks")
    };
    let mut now = Instant::from_millis(1_000);
    let mut pending = None;
    for r in data.get(1..).unwrap_or(&[]).chunks_exact(13) {
        let t = u64::from_le_bytes(r[0..8].try_into().unwrap());
        let wait = u32::from_le_bytes(r[8..12].try_into().unwrap()).min(2_000_000);
        let flag = r[12];
        if flag & 2 != 0 || pending.is_none() {
            pending = Some(request(&mut s, &mut now));
        }
        let (id, t_obs) = if flag & 1 != 0 {
            let (id, t_obs) = pending.unwrap();
            (id, Instant::from_micros(t_obs.as_micros().wrapping_add(t)))
        } else {
            (t as u32, Instant::from_micros(t))
        };
        now += Duration::from_micros(i64::from(wait));
        let c = chunk(&s, id, t_obs);
        let _ = s.on_chunk(now, &c);
    }
    let executed = s.counters().executed;
    let mut ok = false;
    for _ in 0..3 {
        let (id, t_obs) = request(&mut s, &mut now);
        let arrive = t_obs + Duration::from_micros(2 * config.frame_period_us() as i64);
        if arrive > now {
            now = arrive;
        }
        let c = chunk(&s, id, t_obs);
        if s.on_chunk(now, &c).is_ok() {
            ok = true;
            break;
        }
    }
    assert!(ok, "a genuine answer was refused after the input");
    assert_eq!(s.counters().executed, executed + 1);
});
