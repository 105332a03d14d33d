//! Every fault kind with the controller in the loop (virtual time, two seeds): each ends in
//! its documented reaction (the README's fault table), within every limit on the commands
//! and on the decoded CAN targets, and comes to rest where it stops.
//!
//! `cargo test -p seam-world --test faults -- --nocapture` prints what each did.
#![allow(clippy::unwrap_used, clippy::panic)]

use seam_controller::config::RobotConfig;
use seam_controller::Method;
use seam_world::faults::{catalogue, run_fault, FaultRun};
use seam_world::source::ScriptedChunks;

const AT: f64 = 4.0;

/// The robots: the default one (CiA 402 on classic CAN) and the OpenArm (MIT motors on
/// CAN FD).
fn robots() -> Vec<RobotConfig> {
    let openarm = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/openarm.toml");
    vec![
        RobotConfig::bimanual(),
        seam_world::config_file::load(Some(std::path::Path::new(openarm))).unwrap(),
    ]
}

fn runs(c: &RobotConfig, seed: u64) -> Vec<FaultRun> {
    catalogue(c, AT)
        .iter()
        .map(|spec| {
            let mut src = ScriptedChunks::new(c, seed);
            run_fault(c, Method::AsyncBlend, seed, 9.0, spec, &mut src).unwrap()
        })
        .collect()
}

/// The reaction documented for a fault spec: the state it ends in (a prefix), whether it
/// comes to rest, whether it may instead keep running (a probabilistic fault that did not
/// bite on this seed), and whether it runs again by itself.
fn expected(spec: &str) -> (&'static str, bool, bool) {
    let kind = spec.split('@').next().unwrap_or("");
    match kind {
        "bus-off" | "babble" | "heartbeat-stop" => ("fault (dof", false, false),
        "frame-loss" => ("fault (dof", true, false),
        "drive-fault" if spec.ends_with("silent") => ("fault (dof", false, false),
        "drive-fault" => ("fault (dof", false, false),
        "estop" => ("fault (e-stop)", false, false),
        "policy-crash" => ("stopping (", false, false),
        "link-down" => ("stopping (", false, true),
        "frame-corrupt" | "clock-step" => ("", true, false),
        other => panic!("no documented reaction for {other}"),
    }
}

#[test]
fn every_fault_ends_in_its_reaction_within_limits() {
    for (c, seed) in robots().iter().flat_map(|c| [(c, 1), (c, 2)]) {
        for r in runs(c, seed) {
            let rep = &r.report;
            println!(
                "{} DoF, seed {seed} {:<42} reaction {:<38} after {:>6} ms, at rest after {:>6} ms, recovered {:<5}, final {}, violations {}/{}",
                c.dof(),
                r.spec,
                r.reaction.clone().unwrap_or_else(|| "none".into()),
                r.reaction_ms.map_or("-".into(), |x| format!("{x:.0}")),
                r.rest_ms.map_or("-".into(), |x| format!("{x:.0}")),
                r.recovered,
                rep.final_state,
                rep.limits.violations,
                rep.can_violations
            );
            assert_eq!(rep.limits.violations, 0, "{}: {rep:#?}", r.spec);
            assert_eq!(rep.can_violations, 0, "{}: {rep:#?}", r.spec);
            let (state, may_run_on, recovers) = expected(&r.spec);
            match &r.reaction {
                None => {
                    assert!(may_run_on, "{}: no reaction", r.spec);
                    assert_eq!(rep.final_state, "holding (Requested)", "{}", r.spec);
                }
                Some(first) => {
                    assert!(!state.is_empty(), "{}: reacted with {first}", r.spec);
                    assert!(first.starts_with(state), "{}: {first}", r.spec);
                    assert!(
                        r.rest_ms
                            .is_some_and(|ms| ms < 2_000.0 + r.reaction_ms.unwrap_or(0.0)),
                        "{}: {:?}",
                        r.spec,
                        r.rest_ms
                    );
                    assert_eq!(r.recovered, recovers, "{}", r.spec);
                    if state.starts_with("fault") {
                        // Latched: the final state is the fault itself.
                        assert_eq!(&rep.final_state, first, "{}", r.spec);
                    }
                }
            }
        }
    }
}
