//! Commissioning in the closed loop, the master against sim-bus's drives: drives that ship
//! other PDO mappings are remapped and run; a drive without CSP, or one that aborts a
//! mapping write, is named and nothing moves; how long commissioning takes.
#![allow(clippy::unwrap_used, clippy::indexing_slicing)]

use seam_controller::config::RobotConfig;
use seam_controller::drives::{CommissionFailure, DriveFault, Refusal};
use seam_controller::{Method, SafetyState};
use seam_sim_bus::drive::DriveConfig;
use seam_world::drive_report::drive_reports;
use seam_world::sim::{run_observed, SimOptions, TickView};
use seam_world::source::ScriptedChunks;

struct Seen {
    /// First tick every drive was enabled, s from start.
    all_enabled_s: Option<f64>,
    /// Largest |actual − actual at the second tick| over the run, per DoF.
    travel: Vec<f64>,
    first: Option<Vec<f64>>,
    reports: Vec<seam_world::drive_report::DriveReport>,
    last_state: Option<SafetyState>,
    t0: Option<seam_hal::Instant>,
}

fn run(setup: Option<fn(usize, &mut DriveConfig)>, seconds: f64) -> Seen {
    let c = RobotConfig::bimanual();
    let mut opts = SimOptions::new(Method::AsyncBlend, seconds, 3);
    opts.drive_setup = setup;
    let mut src = ScriptedChunks::new(&c, 3);
    let mut seen = Seen {
        all_enabled_s: None,
        travel: vec![0.0; c.dof()],
        first: None,
        reports: Vec::new(),
        last_state: None,
        t0: None,
    };
    run_observed(&c, &opts, &mut src, &mut |v: &TickView<'_>| {
        let t0 = *seen.t0.get_or_insert(v.t);
        if v.t == t0 {
            return; // the true positions are read after the first tick
        }
        let first = seen.first.get_or_insert_with(|| v.actual.to_vec());
        for ((m, a), f) in seen.travel.iter_mut().zip(v.actual).zip(first.iter()) {
            *m = m.max((a - f).abs());
        }
        if seen.all_enabled_s.is_none() && v.controller.drives().all(|d| d.is_enabled()) {
            seen.all_enabled_s = Some((v.t - t0).as_secs_f64());
        }
        seen.last_state = Some(v.state);
        seen.reports = drive_reports(v.controller);
    });
    seen
}

#[test]
fn drives_shipping_other_mappings_are_remapped_and_follow() {
    let s = run(None, 4.0);
    let t = s.all_enabled_s.expect("every drive enabled");
    // 28 transfers, one per 4 ms period, then the first operational heartbeat (100 ms) and
    // the walk: well under half a second.
    assert!(t > 0.112 && t < 0.5, "all enabled after {t} s");
    println!(
        "all 20 drives commissioned and enabled {:.0} ms after start",
        t * 1e3
    );
    for r in &s.reports {
        assert!(
            r.commissioned && r.fault.is_none() && r.stage == "enabled",
            "{r:?}"
        );
        assert_eq!(r.sdo_transfers, 28, "{r:?}");
        assert_eq!(r.commissionings, 1, "{r:?}");
        assert_eq!(r.tpdo_late, 0, "{r:?}");
    }
    assert!(
        s.travel.iter().any(|&m| m > 0.05),
        "the robot moved: {:?}",
        s.travel
    );
}

fn no_csp(dof: usize, cfg: &mut DriveConfig) {
    if dof == 2 {
        cfg.supported_drive_modes = 0x0000_0005; // profile position and velocity only
    }
}

fn unmappable(dof: usize, cfg: &mut DriveConfig) {
    if dof == 9 {
        cfg.device_type = 0x0002_0191; // a CiA 401 I/O module where a drive should be
    }
}

fn refused(setup: fn(usize, &mut DriveConfig), dof: usize, want: CommissionFailure) {
    let s = run(Some(setup), 2.0);
    let r = &s.reports[dof];
    assert!(r.commissioning_failed && !r.commissioned, "{r:?}");
    assert_eq!(r.fault, Some(DriveFault::Commissioning(want).to_string()));
    assert_eq!(r.stage, "commissioning");
    println!("{}", r.fault_line().unwrap());
    assert!(
        matches!(s.last_state, Some(SafetyState::Fault(_))),
        "{:?}",
        s.last_state
    );
    // Nothing moved: the drives that did commission hold where they stood.
    let moved = s.travel.iter().cloned().fold(0.0, f64::max);
    assert!(moved < 1e-3, "largest travel {moved}");
    for (i, r) in s.reports.iter().enumerate() {
        if i != dof {
            assert!(r.commissioned && r.fault.is_none(), "{r:?}");
        }
    }
}

#[test]
fn a_drive_without_csp_is_named_and_nothing_moves() {
    refused(
        no_csp,
        2,
        CommissionFailure {
            index: 0x6502,
            subindex: 0,
            refusal: Refusal::NoCsp(5),
        },
    );
}

#[test]
fn a_drive_of_another_profile_is_named_and_nothing_moves() {
    refused(
        unmappable,
        9,
        CommissionFailure {
            index: 0x1000,
            subindex: 0,
            refusal: Refusal::NotCia402(0x0002_0191),
        },
    );
}

#[test]
fn a_rebooted_drive_is_commissioned_again_at_the_reset_and_the_robot_runs_on() {
    use seam_world::faults::FaultSpec;
    let c = RobotConfig::bimanual();
    let mut opts = SimOptions::new(Method::AsyncBlend, 8.0, 4);
    for spec in ["drive-fault@3:arm_left_2:reboot", "reset@4.5"] {
        let f: FaultSpec = spec.parse().unwrap();
        opts.faults.push(f.resolve(&c).unwrap());
    }
    let mut src = ScriptedChunks::new(&c, 4);
    let mut states = Vec::new();
    let mut reports = Vec::new();
    let mut t0 = None;
    let out = run_observed(&c, &opts, &mut src, &mut |v: &TickView<'_>| {
        let t0 = *t0.get_or_insert(v.t);
        let t = (v.t - t0).as_secs_f64();
        if states.last().map(|(_, s)| *s) != Some(v.state) {
            states.push((t, v.state));
        }
        if (t - 4.4).abs() < 0.002 || (t - 7.9).abs() < 0.002 {
            reports.push((t, drive_reports(v.controller)));
        }
    });
    let rep = &out.report;
    assert_eq!(
        (rep.limits.violations, rep.can_violations),
        (0, 0),
        "{rep:#?}"
    );
    println!("{states:?}");
    // Latched as a drive fault by the boot-up, then running again after the reset.
    let fault_at = states
        .iter()
        .find(|(_, s)| matches!(s, SafetyState::Fault(_)))
        .map(|(t, _)| *t)
        .expect("latched");
    assert!((3.0..3.1).contains(&fault_at), "{states:?}");
    let ran_again = states
        .iter()
        .any(|(t, s)| *t > 4.5 && *s == SafetyState::Running);
    assert!(ran_again, "{states:?}");
    let (_, before) = &reports[0];
    assert_eq!(
        before[1].fault.as_deref(),
        Some("drive left the operational state")
    );
    let (_, after) = &reports[1];
    assert_eq!(after[1].commissionings, 2, "{:?}", after[1]);
    assert!(
        after
            .iter()
            .all(|r| r.fault.is_none() && r.stage == "enabled"),
        "{after:?}"
    );
    assert!(after
        .iter()
        .enumerate()
        .all(|(i, r)| i == 1 || r.commissionings == 1));
}

#[test]
fn joints_with_their_own_pdo_layouts_run_within_limits_on_the_wire() {
    use seam_can_protocol::{MapEntry as E, PdoLayout};
    // The first arm's drives: RPDO1 with a torque offset (8 bytes), TPDO1 with the mode
    // display and the position (7 bytes), TPDO2 off: no velocity actual.
    let layout = PdoLayout::new(
        &[E::CONTROLWORD, E::TARGET_POSITION, E::TORQUE_OFFSET],
        &[E::STATUSWORD, E::MODE_DISPLAY, E::POSITION_ACTUAL],
        &[],
    )
    .unwrap();
    let mut c = RobotConfig::bimanual();
    for j in c.groups_mut()[0].joints_mut() {
        j.pdo = layout;
    }
    c.validate().unwrap();
    let mut src = ScriptedChunks::new(&c, 5);
    let mut reports = Vec::new();
    let out = run_observed(
        &c,
        &SimOptions::new(Method::AsyncBlend, 4.0, 5),
        &mut src,
        &mut |v: &TickView<'_>| reports = drive_reports(v.controller),
    );
    let rep = &out.report;
    assert_eq!(
        (rep.limits.violations, rep.can_violations),
        (0, 0),
        "{rep:#?}"
    );
    assert!(rep.chunks_executed >= 5, "{rep:#?}");
    for r in &reports {
        assert!(
            r.commissioned && r.fault.is_none() && r.stage == "enabled",
            "{r:?}"
        );
    }
    // 7 transfers for RPDO1 + 1 more entry, TPDO1 + 1, TPDO2 only disabled (−5).
    assert_eq!(reports[0].sdo_transfers, 28 + 1 + 1 - 5, "{:?}", reports[0]);
    assert_eq!(reports[7].sdo_transfers, 28, "{:?}", reports[7]);
}
