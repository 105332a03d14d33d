//! What the world's integration tests share: the counting global allocator of the tests
//! that prove a path allocates nothing, and chunk sources that misbehave on purpose.
#![allow(dead_code)]

pub mod counting;

use seam_controller::config::RobotConfig;
use seam_policy::ChunkRequest;
use seam_world::sim::{ChunkSource, Response};
use seam_world::source::ScriptedChunks;

/// The default robot with a 600 ms upstream timeout: a silent link stops it soon.
pub fn quick_timeout_robot() -> RobotConfig {
    let mut c = RobotConfig::bimanual();
    c.upstream_timeout_ms = 600;
    c
}

/// Answers as `inner` for requests observed before `until_us`, then never again.
pub struct Silent {
    /// The source answering until then.
    pub inner: ScriptedChunks,
    /// Observation time from which it falls silent, µs.
    pub until_us: u64,
}

impl ChunkSource for Silent {
    fn respond(&mut self, req: &ChunkRequest) -> Option<Response> {
        (req.t_obs_us < self.until_us)
            .then(|| self.inner.respond(req))
            .flatten()
    }
}

/// How [`Broken`] spoils a chunk in one of the ways the link refuses.
#[derive(Clone, Copy, Debug)]
pub enum Spoil {
    /// One value short: the wrong shape.
    Short,
    /// Value `.0` (frame-major) set to `.1`: NaN is not finite, a value far beyond every
    /// joint's range is outside the limits.
    Set(usize, f32),
}

/// Answers as `inner`, but spoils its `n`-th chunk (counted from 1) as `spoils` says for
/// `n % period`; chunks at the other remainders go out as they are.
pub struct Broken {
    inner: ScriptedChunks,
    period: usize,
    spoils: Vec<(usize, Spoil)>,
    n: usize,
}

impl Broken {
    /// `inner`'s chunks, spoiled at the remainders of `spoils`.
    pub fn new(inner: ScriptedChunks, period: usize, spoils: &[(usize, Spoil)]) -> Self {
        Broken {
            inner,
            period,
            spoils: spoils.to_vec(),
            n: 0,
        }
    }
}

impl ChunkSource for Broken {
    fn respond(&mut self, req: &ChunkRequest) -> Option<Response> {
        let mut r = self.inner.respond(req)?;
        self.n += 1;
        let at = self.n % self.period;
        match self.spoils.iter().find(|(k, _)| *k == at) {
            Some((_, Spoil::Short)) => {
                r.frames.pop();
            }
            Some(&(_, Spoil::Set(i, x))) => r.frames[i] = x,
            None => {}
        }
        Some(r)
    }
}
