//! Terminal tables.

use seam_world::sim::SimReport;
use std::fmt::Write;

/// One row per method.
#[must_use]
pub fn sim_table(reports: &[SimReport]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:<12} {:>5} {:>5} {:>5} {:>5} {:>6} {:>6} {:>5} {:>5} {:>6} {:>6} {:>6} {:>9} {:>9} {:>8} {:>9} {:>8} {:>8} {:>8} {:>8} {:>8}",
        "method", "recv", "exec", "stale", "rej", "d_med", "d_p95", "undr", "viol", "v/vmx", "a/amx", "j/jmx", "jump_mean", "jump_max", "rejoin", "jerk_arm", "trk_rms", "trk_max", "fol_max", "ref_v/vm", "ref_a/am"
    );
    for r in reports {
        let arm = r
            .groups
            .iter()
            .filter(|g| g.name.starts_with("arm"))
            .map(|g| g.rms_jerk)
            .fold(0.0, f64::max);
        let _ = writeln!(
            s,
            "{:<12} {:>5} {:>5} {:>5} {:>5} {:>6} {:>6} {:>5} {:>5} {:>6.3} {:>6.3} {:>6.3} {:>9.4} {:>9.4} {:>8.4} {:>9.2} {:>8.4} {:>8.4} {:>8.4} {:>8.2} {:>8.2}",
            r.method,
            r.chunks_received,
            r.chunks_executed,
            r.chunks_stale,
            r.chunks_rejected,
            r.counters.delay_median.map_or("-".into(), |d| format!("{d:.2}")),
            r.counters.delay_p95.map_or("-".into(), |d| format!("{d:.2}")),
            r.counters.underruns,
            r.limits.violations + r.can_violations,
            r.limits.max_v_ratio,
            r.limits.max_a_ratio,
            r.limits.max_j_ratio,
            r.seam_jump_mean,
            r.seam_jump_max,
            r.rejoin_peak_max,
            arm,
            r.tracking_rms,
            r.tracking_max,
            r.follower_max,
            r.reference_v_ratio,
            r.reference_a_ratio,
        );
    }
    s
}

/// Writes `text` to standard output. A reader that closed the pipe (`seam ... | head`) ends
/// the output quietly instead of failing the command.
///
/// # Errors
/// Any other write error, as a message.
pub fn emit(text: &str) -> Result<(), String> {
    use std::io::Write as _;
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|()| out.flush()) {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(format!("stdout: {e}")),
        _ => Ok(()),
    }
}
