//! A scripted node: sends given frames at given times and records what it receives.
//!
//! Useful as a fake master, as a bus monitor, and to replay a recorded log into a fresh world
//! (see [`ScriptNode::replay`]).

use seam_hal::can::CanFrame;
use seam_hal::{Duration, Instant};
use std::collections::VecDeque;
use std::vec::Vec;

use crate::candump::LogEntry;
use crate::node::SimNode;
use crate::wire::{wire_time, BitTiming};

/// Sends frames at scripted times; records every frame delivered to it.
#[derive(Clone, Debug, Default)]
pub struct ScriptNode {
    script: VecDeque<(Instant, CanFrame)>,
    received: Vec<(Instant, CanFrame)>,
}

impl ScriptNode {
    /// A node that sends each `(time, frame)` at its time (sorted by time; frames with equal
    /// times keep their order).
    #[must_use]
    pub fn new(script: impl IntoIterator<Item = (Instant, CanFrame)>) -> Self {
        let mut v: Vec<_> = script.into_iter().collect();
        v.sort_by_key(|(t, _)| *t);
        ScriptNode {
            script: v.into(),
            received: Vec::new(),
        }
    }

    /// A node that puts the frames of `log` from interface `iface` that `select` picks back
    /// on the bus at the instants their transmissions started (delivery time minus wire time
    /// at `bitrate` with `timing`). On a fault-free bus, with the other nodes rebuilt as they
    /// were, the replay reproduces the recorded log exactly: at each of those instants the
    /// recorded frame was the arbitration winner.
    #[must_use]
    pub fn replay(
        log: &[LogEntry],
        iface: &str,
        bitrate: u32,
        timing: BitTiming,
        mut select: impl FnMut(&CanFrame) -> bool,
    ) -> Self {
        Self::new(
            log.iter()
                .filter(|e| e.iface == iface && select(&e.frame))
                .map(|e| {
                    let wire = wire_time(timing.bits(&e.frame), bitrate);
                    let start = e.time + Duration::from_micros(-wire.as_micros());
                    (start, e.frame)
                }),
        )
    }

    /// Frames delivered to this node, in order.
    #[must_use]
    pub fn received(&self) -> &[(Instant, CanFrame)] {
        &self.received
    }

    /// Frames still to be sent.
    #[must_use]
    pub fn remaining(&self) -> usize {
        self.script.len()
    }
}

impl SimNode for ScriptNode {
    fn handle(&mut self, now: Instant, frame: &CanFrame, _tx: &mut dyn FnMut(CanFrame)) {
        self.received.push((now, *frame));
    }

    fn poll(&mut self, now: Instant, tx: &mut dyn FnMut(CanFrame)) {
        while let Some(&(t, f)) = self.script.front() {
            if t > now {
                break;
            }
            self.script.pop_front();
            tx(f);
        }
    }

    fn next_deadline(&self) -> Option<Instant> {
        self.script.front().map(|(t, _)| *t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::SimWorld;
    use embedded_can::Frame;

    fn f(text: &str) -> CanFrame {
        text.parse().unwrap()
    }

    #[test]
    fn sends_on_time_and_records() {
        let mut w = SimWorld::new(0);
        let bus = w.add_bus("can0", 500_000);
        let a = w.attach(
            bus,
            ScriptNode::new([
                (Instant::from_micros(1_000), f("123#01")),
                (Instant::from_micros(10), f("080#")),
            ]),
        );
        let b = w.attach(bus, ScriptNode::default());
        w.run_until(Instant::from_millis(5));
        let got = w.node::<ScriptNode>(b).unwrap().received().to_vec();
        // 500 kbit/s: SYNC 55 bits = 110 µs, one data byte 65 bits = 130 µs.
        assert_eq!(
            got,
            vec![
                (Instant::from_micros(120), f("080#")),
                (Instant::from_micros(1_130), f("123#01"))
            ]
        );
        assert_eq!(w.node::<ScriptNode>(a).unwrap().remaining(), 0);
        assert!(w.node::<ScriptNode>(a).unwrap().received().is_empty());
        assert_eq!(got.first().map(|(_, f)| f.dlc()), Some(0));
    }
}
