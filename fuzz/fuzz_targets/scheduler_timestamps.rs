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
use seam_controller::schedule::{ChunkIn, Method, Scheduler};
use seam_hal::{Duration, Instant};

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

fuzz_target!(|data: &[u8]| {
    let config = RobotConfig::bimanual();
    let method = Method::ALL[usize::from(data.first().copied().unwrap_or(0)) % 6];
    let mut s = Scheduler::new(&config, method);
    let servo = Duration::from_micros(config.servo_period_us() as i64);
    let mid: Vec<f32> = config
        .joints()
        .map(|j| (0.5 * (j.joint.limits.min + j.joint.limits.max)) as f32)
        .collect();
    let frames: Vec<f32> = (0..config.h).flat_map(|_| mid.iter().copied()).collect();
    let chunk = |id, t_obs| ChunkIn {
        request_id: id,
        t_obs,
        h: config.h,
        dof: config.dof(),
        frames: &frames,
        diverged: false,
    };
    let mut now = Instant::from_millis(1_000);
    let mut pending = None;
    for r in data.get(1..).unwrap_or(&[]).chunks_exact(13) {
        let t = u64::from_le_bytes(r[0..8].try_into().unwrap());
        let wait = u32::from_le_bytes(r[8..12].try_into().unwrap()).min(2_000_000);
        let flag = r[12];
        if flag & 2 != 0 || pending.is_none() {
            pending = Some(next_request(&mut s, &mut now, servo));
        }
        let (id, t_obs) = if flag & 1 != 0 {
            let (id, t_obs) = pending.unwrap();
            (id, Instant::from_micros(t_obs.as_micros().wrapping_add(t)))
        } else {
            (t as u32, Instant::from_micros(t))
        };
        now += Duration::from_micros(i64::from(wait));
        let _ = s.on_chunk(now, &chunk(id, t_obs));
    }
    let executed = s.counters().executed;
    let mut ok = false;
    for _ in 0..3 {
        let (id, t_obs) = next_request(&mut s, &mut now, servo);
        let arrive = t_obs + Duration::from_micros(2 * config.frame_period_us() as i64);
        if arrive > now {
            now = arrive;
        }
        if s.on_chunk(now, &chunk(id, t_obs)).is_ok() {
            ok = true;
            break;
        }
    }
    assert!(ok, "a genuine answer was refused after the input");
    assert_eq!(s.counters().executed, executed + 1);
});
