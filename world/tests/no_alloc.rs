//! The control path allocates nothing: a counting global allocator sees zero allocations
//! inside every call into the controller and its uplink (CAN frame intake,
//! `Uplink::on_datagram` — MAC, replay window, reassembly, decode, validation, chunk intake,
//! Hello / time-sync / Reject replies — `Controller::tick`, `Uplink::poll` — request and
//! Status encoding) over more than 10^5 ticks covering all six methods, underruns, upstream
//! timeouts, drive faults, the e-stop, a lossy link and chunks the link refuses.
//! Construction (which sizes the jerk limiters' buffers) is outside the count.
#![allow(clippy::indexing_slicing)]

use seam_controller::config::RobotConfig;
use seam_controller::Method;
use seam_sim_bus::InjectedFault;
use seam_world::linked::NetConfig;
use seam_world::sim::{run, Call, SimOptions};
use seam_world::source::ScriptedChunks;
use std::cell::Cell;

mod common;
use common::counting::{allocs, count, Counting};
use common::{quick_timeout_robot, Broken, Silent, Spoil};

thread_local! {
    /// Completed calls per kind: Frame, Datagram, Chunk, Tick, Poll.
    static CALLS: Cell<[u64; 5]> = const { Cell::new([0; 5]) };
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn scope(call: Call, inside: bool) {
    count(inside);
    if !inside {
        let i = match call {
            Call::Frame => 0,
            Call::Datagram => 1,
            Call::Chunk => 2,
            Call::Tick => 3,
            Call::Poll => 4,
        };
        CALLS.with(|c| {
            let mut v = c.get();
            v[i] += 1;
            c.set(v);
        });
    }
}

#[test]
fn control_path_allocates_nothing() {
    let mut ticks = 0u64;
    let mut paths = 0;
    let (mut incomplete, mut rejects, mut timeouts, mut reopened) = (0u64, 0u64, 0u64, 0u64);
    for m in Method::ALL {
        let c = quick_timeout_robot();
        // Normal running, then no chunks (an underrun; `sync` waits instead), then the
        // link goes down (an upstream timeout where still running).
        let mut o = SimOptions::new(m, 40.0, 21);
        o.control_scope = Some(scope);
        o.link_down = Some((30.0, 40.0));
        let mut src = Silent {
            inner: ScriptedChunks::new(&c, 21),
            until_us: 20_000_000,
        };
        let r = run(&c, &o, &mut src).report;
        assert!(
            r.chunks_executed > 10 && r.counters.timeouts + r.counters.underruns >= 1,
            "{m}: {r:#?}"
        );
        ticks += r.ticks;
        // A drive fault and an e-stop.
        let c = RobotConfig::bimanual();
        let mut o = SimOptions::new(m, 16.0, 22);
        o.control_scope = Some(scope);
        o.drive_fault = Some((5.0, 15, InjectedFault::EncoderLoss));
        o.estop = Some((8.0, 9.0));
        let r = run(&c, &o, &mut ScriptedChunks::new(&c, 22)).report;
        assert_eq!(r.counters.faults, 1, "{m}: {r:#?}");
        ticks += r.ticks;
        let mut o = SimOptions::new(m, 12.0, 23);
        o.control_scope = Some(scope);
        o.estop = Some((5.0, 9.0));
        let r = run(&c, &o, &mut ScriptedChunks::new(&c, 23)).report;
        assert_eq!(r.counters.estops, 1, "{m}: {r:#?}");
        ticks += r.ticks;
        // A lossy link (incomplete reassemblies), refused chunks (Rejects), then the link
        // goes down for longer than the policy's session timeout: upstream timeout, and a
        // new handshake (keys derived on the control path) once it is back.
        let c = quick_timeout_robot();
        let mut o = SimOptions::new(m, 12.0, 24);
        o.control_scope = Some(scope);
        o.net = NetConfig {
            loss: 0.1,
            ..NetConfig::default()
        };
        o.link_down = Some((5.0, 9.0));
        // Every fifth chunk broken, in each of the ways the link refuses in turn.
        let mut src = Broken::new(
            ScriptedChunks::new(&c, 24),
            15,
            &[
                (1, Spoil::Short),
                (6, Spoil::Set(5, f32::NAN)),
                (11, Spoil::Set(2, 99.0)),
            ],
        );
        let r = run(&c, &o, &mut src).report;
        incomplete += r.link.incomplete;
        rejects += u64::from(r.link.rejects_sent);
        timeouts += u64::from(r.counters.timeouts);
        reopened += u64::from(r.link.sessions >= 2);
        ticks += r.ticks;
        paths += 4;
    }
    assert!(ticks >= 100_000, "only {ticks} ticks");
    assert_eq!(paths, 24);
    // The lossy, refusing runs took the paths they are there for. (`sync` waits for its one
    // request in flight, so a lost chunk ends its run early: counted over all methods.)
    assert!(
        incomplete >= 1 && rejects >= 6 && timeouts >= 1 && reopened >= 1,
        "{incomplete} incomplete, {rejects} rejects, {timeouts} timeouts, {reopened} reopened"
    );
    let [frames, datagrams, chunks, tick_calls, polls] = CALLS.with(Cell::get);
    assert_eq!(tick_calls, ticks);
    assert_eq!(polls, ticks);
    assert!(frames > 1_000_000, "{frames} CAN frames");
    assert!(
        datagrams > 1_000 && chunks > 400,
        "{datagrams} datagrams, {chunks} chunks"
    );
    assert_eq!(
        allocs(),
        0,
        "allocations on the control path over {ticks} ticks"
    );
}

#[test]
fn the_mit_control_path_allocates_nothing() {
    // The OpenArm: MIT motors on CAN FD, with a motor error and an e-stop in every run.
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/openarm.toml");
    let c = seam_world::config_file::load(Some(std::path::Path::new(path))).unwrap();
    let before = allocs();
    let mut ticks = 0;
    for m in Method::ALL {
        let mut o = SimOptions::new(m, 10.0, 31);
        o.control_scope = Some(scope);
        o.drive_fault = Some((4.0, 9, InjectedFault::EncoderLoss));
        o.estop = Some((6.0, 7.0));
        let r = run(&c, &o, &mut ScriptedChunks::new(&c, 31)).report;
        assert!(
            r.chunks_executed >= 2 && r.counters.faults == 1,
            "{m}: {r:#?}"
        );
        ticks += r.ticks;
    }
    assert!(ticks >= 10_000, "only {ticks} ticks");
    assert_eq!(
        allocs(),
        before,
        "allocations on the MIT control path over {ticks} ticks"
    );
}

#[test]
fn the_counter_sees_allocations() {
    // The instrument works: an allocation inside the scope is counted.
    let before = allocs();
    scope(Call::Tick, true);
    let v: Vec<u8> = Vec::with_capacity(64);
    scope(Call::Tick, false);
    drop(v);
    assert_eq!(allocs(), before + 1);
}
