//! The summary `seam run` prints when it ends: timing of the loop, how the stop went, and
//! every counter of the controller, the link, the transport and the buses.

use crate::can::BusCounters;
use crate::canlog::CanLogStats;
use crate::limits::LimitStats;
use crate::stats::Quantiles;
use crate::upstream::TransportCounters;
use serde::Serialize;
use std::collections::BTreeMap;
use std::fmt::Write;

/// The whole summary.
#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    /// Method.
    pub method: String,
    /// `--can` as given.
    pub can: String,
    /// The upstream transport and where it listened.
    pub upstream: String,
    /// DoF.
    pub dof: usize,
    /// Servo rate, Hz.
    pub servo_hz: u32,
    /// Seconds from the first period to the last.
    pub seconds: f64,
    /// Real-time settings.
    pub rt: RtSummary,
    /// The loop's timing.
    pub timing: TimingSummary,
    /// The stop.
    pub stop: StopSummary,
    /// Controller counters.
    pub controller: ControllerSummary,
    /// Limit checks on the commanded positions.
    pub limits: LimitStats,
    /// The link.
    pub link: LinkSummary,
    /// Inference round trip, request sent → chunk received, µs.
    pub rtt_us: Quantiles,
    /// Per bus.
    pub can_buses: Vec<BusCounters>,
    /// Per drive: commissioning, fault, counters.
    pub drives: Vec<seam_world::drive_report::DriveReport>,
    /// The e-stop input.
    pub estop: EStopSummary,
    /// Simulated drives: highest bus utilisation (fraction).
    pub sim_bus_utilisation_max: Option<f64>,
    /// `--can-log`.
    pub can_log: Option<CanLogStats>,
}

/// What `--rt` asked for and got.
#[derive(Clone, Debug, Serialize)]
pub struct RtSummary {
    /// `--rt` was given.
    pub requested: bool,
    /// SCHED_FIFO priority granted, if any.
    pub sched_fifo_priority: Option<i32>,
    /// Why SCHED_FIFO was refused.
    pub sched_fifo_error: Option<String>,
    /// All memory locked.
    pub mlockall: bool,
    /// Why mlockall was refused.
    pub mlockall_error: Option<String>,
}

/// The loop's timing.
#[derive(Clone, Debug, Serialize)]
pub struct TimingSummary {
    /// The servo period, µs.
    pub period_us: u64,
    /// Periods run.
    pub periods: u64,
    /// Wake-up latency against the absolute deadline, µs.
    pub wake_latency_us: Quantiles,
    /// |interval between consecutive wake-ups − period|, µs.
    pub period_error_us: Quantiles,
    /// Work per period (wake-up to done), µs.
    pub work_us: Quantiles,
    /// Periods whose work ended after the next deadline.
    pub overruns: u64,
    /// Periods the drives went without a SYNC (overruns, very late wakes).
    pub skipped: u64,
    /// Times the deadlines re-phased to keep 0.9 of a period between two SYNCs.
    pub rephased: u64,
}

/// How the run ended.
#[derive(Clone, Debug, Serialize)]
pub struct StopSummary {
    /// `duration` or `signal`.
    pub reason: String,
    /// Seconds from start to the stop request.
    pub requested_at_s: f64,
    /// The robot was at rest at the end.
    pub at_rest: bool,
    /// From the stop request to rest (or to the timeout), ms.
    pub stop_ms: f64,
    /// Supervisor state at the end.
    pub final_state: String,
    /// Every drive reported switch-on disabled at the end (`--on-exit disable`).
    pub drives_disabled: bool,
    /// From rest to the drives switched off, ms.
    pub disable_ms: Option<f64>,
    /// Largest |v|/vmax of the commanded positions in the last tick.
    pub final_command_speed_ratio: f64,
    /// Simulated drives: their true largest |v|/vmax at the end.
    pub final_drive_speed_ratio: Option<f64>,
}

/// Controller counters.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ControllerSummary {
    /// Ticks.
    pub ticks: u64,
    /// Ticks in the running state.
    pub running_ticks: u64,
    /// Requests made by the scheduler.
    pub requests: u32,
    /// Chunks offered to the scheduler.
    pub chunks_received: u32,
    /// Chunks executed.
    pub chunks_executed: u32,
    /// Stale chunks.
    pub chunks_stale: u32,
    /// Rejected chunks.
    pub chunks_rejected: u32,
    /// Chunks skipped: committed to a plan no longer in force (policy-side methods).
    pub chunks_skipped: u32,
    /// Chunks executed that the policy marked diverged.
    pub chunks_diverged: u32,
    /// Requests given up unanswered.
    pub requests_lost: u32,
    /// The measured delay and the supervisor's counters.
    #[serde(flatten)]
    pub counters: seam_world::sim::LoopCounters,
    /// Stops requested (SIGINT, SIGTERM, end of `--duration`).
    pub stops_requested: u32,
    /// CAN frames routed to a drive.
    pub can_rx: u32,
    /// CAN frames no drive sent.
    pub can_unrouted: u32,
    /// CAN frames emitted.
    pub can_tx: u32,
    /// The jerk limiters' counters, summed over the groups (ticks are group-ticks, the
    /// follower's counters DoF-ticks).
    pub limiter: seam_limiter::LimiterStats,
}

/// The e-stop input and what it saw.
#[derive(Clone, Debug, Default, Serialize)]
pub struct EStopSummary {
    /// `none`, `file` or `can`.
    pub input: String,
    /// CAN: safety frames taken.
    pub frames: u32,
    /// CAN: of those, frames that asserted the stop by their content.
    pub pressed_frames: u32,
    /// Seconds from the start to the first period the input read asserted.
    pub first_asserted_s: Option<f64>,
}

/// The link's counters.
#[derive(Clone, Debug, Default, Serialize)]
pub struct LinkSummary {
    /// The reply address at the end.
    pub peer: Option<String>,
    /// The uplink's counters.
    #[serde(flatten)]
    pub uplink: seam_controller::uplink::UplinkCounters,
    /// Datagrams past MAC and replay window.
    pub datagrams_accepted: u64,
    /// Messages delivered.
    pub messages: u64,
    /// Fragmented messages dropped incomplete.
    pub incomplete_dropped: u64,
    /// Refusals by reason (link drops and scheduler refusals).
    pub refused: BTreeMap<String, u64>,
    /// The transport.
    pub transport: TransportCounters,
}

/// `median … / p99 … / p99.9 … / max … µs (n …)`.
#[must_use]
pub fn quantiles_text(x: &Quantiles) -> String {
    format!(
        "median {} / p99 {} / p99.9 {} / max {} µs (n {})",
        x.median, x.p99, x.p999, x.max, x.count
    )
}

impl Summary {
    /// The summary as text.
    #[must_use]
    pub fn text(&self) -> String {
        let mut s = String::new();
        let t = &self.timing;
        let _ = writeln!(
            s,
            "seam run: {} DoF, {} Hz, method {}, can {}, upstream {}, {:.3} s",
            self.dof, self.servo_hz, self.method, self.can, self.upstream, self.seconds
        );
        let rt = &self.rt;
        let _ = writeln!(
            s,
            "rt:            requested {}, SCHED_FIFO {}, mlockall {}",
            rt.requested,
            match (&rt.sched_fifo_priority, &rt.sched_fifo_error) {
                (Some(p), _) => format!("priority {p}"),
                (None, Some(e)) => format!("refused ({e})"),
                (None, None) => "not asked".into(),
            },
            match (rt.mlockall, &rt.mlockall_error) {
                (true, _) => "granted".to_string(),
                (false, Some(e)) => format!("refused ({e})"),
                (false, None) => "not asked".into(),
            }
        );
        let _ = writeln!(s, "wake latency:  {}", quantiles_text(&t.wake_latency_us));
        let _ = writeln!(s, "period error:  {}", quantiles_text(&t.period_error_us));
        let _ = writeln!(s, "work:          {}", quantiles_text(&t.work_us));
        let _ = writeln!(
            s,
            "periods:       {} of {} µs, overruns {}, skipped {}, re-phased {}",
            t.periods, t.period_us, t.overruns, t.skipped, t.rephased
        );
        let st = &self.stop;
        let _ = writeln!(
            s,
            "stop:          {} at {:.3} s, {} after {:.1} ms, state {}, drives {}, command |v|/vmax {:.4}{}",
            st.reason,
            st.requested_at_s,
            if st.at_rest { "at rest" } else { "NOT at rest" },
            st.stop_ms,
            st.final_state,
            match st.disable_ms {
                Some(ms) if st.drives_disabled => format!("switched off {ms:.1} ms later"),
                _ => "left enabled".to_string(),
            },
            st.final_command_speed_ratio,
            st.final_drive_speed_ratio
                .map(|r| format!(", drives |v|/vmax {r:.4}"))
                .unwrap_or_default()
        );
        let c = &self.controller;
        let _ = writeln!(
            s,
            "chunks:        requests {} received {} executed {} (diverged {}) stale {} skipped {} rejected {} lost {}",
            c.requests,
            c.chunks_received,
            c.chunks_executed,
            c.chunks_diverged,
            c.chunks_stale,
            c.chunks_skipped,
            c.chunks_rejected,
            c.requests_lost
        );
        let seam_limiter::LimiterStats {
            offsets_planned: offsets,
            linear_ticks: linear,
            min_time_ticks: min_time,
            clamped,
            fallbacks,
            position_clamps,
            ruckig_errors,
            ..
        } = c.limiter;
        let _ = writeln!(
            s,
            "limiters:      offsets planned {offsets} follower linear {linear} min-time {min_time} clamped {clamped} fallbacks {fallbacks} position clamps {position_clamps} ruckig errors {ruckig_errors}"
        );
        let _ = writeln!(
            s,
            "delay:         median {} p95 {} max {:.2} frames",
            c.counters
                .delay_median
                .map_or("-".into(), |d| format!("{d:.2}")),
            c.counters
                .delay_p95
                .map_or("-".into(), |d| format!("{d:.2}")),
            c.counters.delay_max
        );
        let _ = writeln!(
            s,
            "supervisor:    ticks {} running {} underruns {} timeouts {} faults {} estops {} stops requested {}",
            c.ticks,
            c.running_ticks,
            c.counters.underruns,
            c.counters.timeouts,
            c.counters.faults,
            c.counters.estops,
            c.stops_requested
        );
        let l = &self.limits;
        let _ = writeln!(
            s,
            "limits:        violations {} in {} samples, max |v|/vmax {:.3} |a|/amax {:.3} |j|/jmax {:.3} at the period; by send time {:.3} {:.3} {:.3}, {} faster than vmax/0.9",
            l.at_period.violations,
            l.samples,
            l.at_period.max_v_ratio,
            l.at_period.max_a_ratio,
            l.at_period.max_j_ratio,
            l.by_send_time.max_v_ratio,
            l.by_send_time.max_a_ratio,
            l.by_send_time.max_j_ratio,
            l.by_send_time.speed_beyond
        );
        let _ = writeln!(s, "rtt:           {}", quantiles_text(&self.rtt_us));
        let k = &self.link;
        let u = &k.uplink;
        let _ = writeln!(
            s,
            "link:          peer {} sessions {} hellos {} time-syncs {} chunks {} requests {} statuses {} accepted {} messages {} incomplete {}",
            k.peer.as_deref().unwrap_or("-"),
            u.sessions,
            u.hellos,
            u.time_syncs,
            u.chunks,
            u.requests_sent,
            u.statuses_sent,
            k.datagrams_accepted,
            k.messages,
            k.incomplete_dropped
        );
        let _ = writeln!(
            s,
            "rejects:       sent {} suppressed {} received {}; send errors {}; ignored {}",
            u.rejects_sent, u.rejects_suppressed, u.rejects_received, u.send_errors, u.ignored
        );
        let refused: Vec<String> = k
            .refused
            .iter()
            .filter(|(_, n)| **n > 0)
            .map(|(r, n)| format!("{r} {n}"))
            .collect();
        let _ = writeln!(
            s,
            "refused:       {}",
            if refused.is_empty() {
                "none".to_string()
            } else {
                refused.join(", ")
            }
        );
        let tr = &k.transport;
        let _ = writeln!(
            s,
            "transport:     rx {} tx {} tx failed {} rx errors {} peer changes {}",
            tr.rx, tr.tx, tr.tx_failed, tr.rx_errors, tr.peer_changes
        );
        let _ = writeln!(
            s,
            "can:           controller rx {} tx {} unrouted {}{}",
            c.can_rx,
            c.can_tx,
            c.can_unrouted,
            self.sim_bus_utilisation_max
                .map(|u| format!(", simulated bus utilisation max {:.1} %", 100.0 * u))
                .unwrap_or_default()
        );
        for b in &self.can_buses {
            let _ = writeln!(
                s,
                "  {:<10}   rx {} tx {} tx dropped {} tx errors {} rx errors {} rx capped {}; {} SYNCs, interval {}–{} µs",
                b.name,
                b.rx,
                b.tx,
                b.tx_dropped,
                b.tx_errors,
                b.rx_errors,
                b.rx_capped,
                b.syncs,
                b.sync_interval_min_us.map_or("-".into(), |x| x.to_string()),
                b.sync_interval_max_us.map_or("-".into(), |x| x.to_string()),
            );
        }
        let d = &self.drives;
        let _ = writeln!(
            s,
            "drives:        {} of {} commissioned ({} SDO transfers), {} enabled; TPDOs {} late {}, heartbeats {}, EMCY {}, bad frames {}",
            d.iter().filter(|d| d.commissioned).count(),
            d.len(),
            d.iter().map(|d| d.sdo_transfers).sum::<u32>(),
            d.iter().filter(|d| d.stage == "enabled").count(),
            d.iter().map(|d| d.tpdo).sum::<u32>(),
            d.iter().map(|d| d.tpdo_late).sum::<u32>(),
            d.iter().map(|d| d.heartbeats).sum::<u32>(),
            d.iter().map(|d| d.emcy).sum::<u32>(),
            d.iter().map(|d| d.bad_frames).sum::<u32>(),
        );
        for line in d
            .iter()
            .filter_map(seam_world::drive_report::DriveReport::fault_line)
        {
            let _ = writeln!(s, "  fault       {line}");
        }
        if let Some(log) = &self.can_log {
            let _ = writeln!(
                s,
                "can log:       {} lines to {} ({} dropped)",
                log.lines, log.file, log.dropped
            );
        }
        s
    }
}
