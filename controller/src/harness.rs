//! Driving the controller without a policy server or devices: what the tests and the fuzz
//! targets share (feature `harness`, never in a firmware build). The controller itself uses
//! none of it.
//!
//! - [`next_request`] polls a [`Scheduler`] until it hands out a request;
//! - [`mid_range_frames`] is a chunk inside every limit, for [`Scheduler::check_frames`];
//! - [`MemoryIo`] is a [`NodeIo`] in memory: frames and datagrams queued for the node, and
//!   what it sent and made of every datagram. It allocates (on the heap, as it queues), so
//!   it is for tests and tools, never a control loop.

use alloc::collections::VecDeque;
use alloc::vec::Vec;

use seam_hal::{CanFrame, Duration, Instant};
use seam_link_protocol::MAX_PLAN;

use crate::config::RobotConfig;
use crate::controller::Controller;
use crate::node::NodeIo;
use crate::schedule::Scheduler;
use crate::uplink::{Dropped, Event, To};

/// Polls `s` from `*now` on, `step` apart, until it hands out a request (at most
/// `max_polls` polls); its id and observation time. `*now` is left at the poll that made
/// it (or after the last poll).
pub fn next_request(
    s: &mut Scheduler,
    now: &mut Instant,
    step: Duration,
    max_polls: usize,
) -> Option<(u32, Instant)> {
    for _ in 0..max_polls {
        s.poll(*now, true);
        if let Some(r) = s.take_request() {
            return Some((r.id, r.t_obs));
        }
        *now += step;
    }
    None
}

/// H frames of `config`'s joints, each at the middle of its position range, frame-major.
#[must_use]
pub fn mid_range_frames(config: &RobotConfig) -> heapless::Vec<f32, MAX_PLAN> {
    let mut frames = heapless::Vec::new();
    for _ in 0..config.h {
        for j in config.joints() {
            let mid = 0.5 * (j.joint.limits.min + j.joint.limits.max);
            if frames.push(mid as f32).is_err() {
                return frames;
            }
        }
    }
    frames
}

/// A [`NodeIo`] in memory. Frames and datagrams pushed into the queues are received at the
/// period's start; a datagram longer than the node's receive buffer is cut to it, as a
/// transport does.
#[derive(Debug, Default)]
pub struct MemoryIo {
    /// CAN frames to receive, with their bus.
    pub frames_in: VecDeque<(u8, CanFrame)>,
    /// CAN frames the node sent, with their bus.
    pub can_out: Vec<(u8, CanFrame)>,
    /// Datagrams to receive.
    pub datagrams_in: VecDeque<Vec<u8>>,
    /// Datagrams the node sent.
    pub sent: Vec<Vec<u8>>,
    /// What became of every datagram handled, in order.
    pub results: Vec<Result<Event, Dropped>>,
    /// Sessions opened.
    pub opened: u32,
    /// The e-stop input.
    pub estop: bool,
}

impl NodeIo for MemoryIo {
    fn receive_frame(&mut self, now: Instant) -> Option<(u8, Instant, CanFrame)> {
        self.frames_in.pop_front().map(|(b, f)| (b, now, f))
    }

    fn transmit_frame(&mut self, _now: Instant, bus: u8, frame: &CanFrame) {
        self.can_out.push((bus, *frame));
    }

    fn receive_datagram(&mut self, now: Instant, buf: &mut [u8]) -> Option<(Instant, usize)> {
        let d = self.datagrams_in.pop_front()?;
        let n = d.len().min(buf.len());
        let (dst, src) = (buf.get_mut(..n)?, d.get(..n)?);
        dst.copy_from_slice(src);
        Some((now, n))
    }

    fn send_datagram(&mut self, _t: Instant, _to: To, datagram: &[u8]) {
        self.sent.push(datagram.to_vec());
    }

    fn estop(&mut self, _now: Instant) -> bool {
        self.estop
    }

    fn session_opened(&mut self, _t: Instant) {
        self.opened = self.opened.saturating_add(1);
    }

    fn after_datagram(
        &mut self,
        _ctl: &Controller,
        _t: Instant,
        _datagram: &[u8],
        result: &Result<Event, Dropped>,
    ) {
        self.results.push(*result);
    }
}
