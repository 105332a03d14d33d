//! CAN FD timing on a virtual bus: a 1 kHz MIT loop over six motors fits 1/5 Mbit/s FD and
//! not 1 Mbit/s classic.
#![allow(clippy::unwrap_used)]

use seam_can_protocol::{DamiaoCommand, MitCommand, MitRanges};
use seam_hal::{CanFrame, Duration, Instant};
use seam_sim_bus::candump::parse_log;
use seam_sim_bus::{BitTiming, BusStats, MitDrive, MitDriveConfig, SimWorld};

const MOTORS: u16 = 6;
const CYCLES: u64 = 200;
const R: MitRanges = MitRanges::DM4310;

/// Runs the loop on `bus` of `world`, with FD frames (and bit-rate switch) if `fd`: the
/// replies received in each cycle, and the bus figures.
fn servo_loop(mut world: SimWorld, fd: bool) -> (Vec<usize>, BusStats, String) {
    let bus = world.add_bus("can0", 1_000_000);
    if fd {
        world.set_data_bitrate(bus, 5_000_000);
    }
    for m in 1..=MOTORS {
        world.attach(bus, MitDrive::new(MitDriveConfig::new(m, 0x010 + m, R)));
    }
    let master = world.port(bus);
    world.enable_log();
    let frame = |id: u16, data: &[u8]| {
        let classic = CanFrame::new_standard(id, data).unwrap();
        classic.with_format(fd, fd).unwrap()
    };
    for m in 1..=MOTORS {
        master
            .send(frame(m, &DamiaoCommand::Enable.data()))
            .unwrap();
    }
    world.run_until(Instant::from_millis(5));
    let _ = master.drain();
    world.reset_stats(bus);
    let hold = MitCommand {
        p: 0.0,
        v: 0.0,
        kp: 10.0,
        kd: 0.5,
        t: 0.0,
    }
    .pack(&R)
    .unwrap();
    let mut per_cycle = Vec::new();
    for k in 1..=CYCLES {
        for m in 1..=MOTORS {
            master.send(frame(m, &hold)).unwrap();
        }
        world.run_until(Instant::from_millis(5) + Duration::from_millis(k as i64));
        per_cycle.push(master.drain().len());
    }
    (per_cycle, world.stats(bus), world.log_text())
}

#[test]
fn a_1_khz_loop_of_six_motors_fits_fd_only() {
    let (fd_cycles, fd, fd_log) = servo_loop(SimWorld::new(0), true);
    // Per cycle 12 frames of 56 µs (33 nominal bits, 114 data bits at 5 Mbit/s).
    assert!(
        fd_cycles.iter().all(|&n| n == usize::from(MOTORS)),
        "{fd_cycles:?}"
    );
    assert_eq!(fd.busy, Duration::from_micros(CYCLES as i64 * 12 * 56));
    assert!((fd.utilisation() - 0.672).abs() < 1e-9, "{fd:?}");
    // The sixth command of a cycle waits for the five before it.
    assert_eq!(fd.max_latency, Duration::from_micros(6 * 56));
    println!(
        "FD 1/5 Mbit/s: utilisation {:.3}, max latency {} µs",
        fd.utilisation(),
        fd.max_latency.as_micros()
    );

    let (classic_cycles, classic, _) = servo_loop(SimWorld::new(0), false);
    // 12 × 135 µs = 1.62 ms of traffic every millisecond: the bus saturates.
    assert!((classic.utilisation() - 1.0).abs() < 1e-2, "{classic:?}");
    let received: usize = classic_cycles.iter().sum();
    assert!(received < usize::from(MOTORS) * CYCLES as usize);
    assert!(
        classic.max_latency > Duration::from_millis(10),
        "{classic:?}"
    );
    println!(
        "classic 1 Mbit/s: utilisation {:.3}, max latency {} µs, {} of {} replies",
        classic.utilisation(),
        classic.max_latency.as_micros(),
        received,
        usize::from(MOTORS) * CYCLES as usize
    );

    // The FD log reads back, frames in FD notation.
    let entries = parse_log(&fd_log).unwrap();
    assert!(entries
        .iter()
        .all(|e| e.frame.is_fd() && e.frame.bit_rate_switch()));
    assert!(fd_log.contains(" can0 001##1"), "{}", &fd_log[..200]);
}

#[test]
fn exact_fd_timing_is_shorter_than_worst_case() {
    let frame = CanFrame::new_fd(
        embedded_can::StandardId::new(0x001).unwrap(),
        &[0x80, 0x00, 0x80, 0x00, 0x00, 0x00, 0x08, 0x00],
        true,
    )
    .unwrap();
    let exact = BitTiming::Exact.wire_bits(&frame);
    let worst = BitTiming::WorstCase.wire_bits(&frame);
    assert!(exact.nominal <= worst.nominal && exact.data <= worst.data);
    assert_eq!(BitTiming::Exact.bits(&frame), exact.nominal + exact.data);

    let mut w = SimWorld::new(0);
    let bus = w.add_fd_bus("can0", 1_000_000, 5_000_000);
    w.set_bit_timing(bus, BitTiming::Exact);
    let p = w.port(bus);
    let r = w.port(bus);
    p.send(frame).unwrap();
    w.run_until(Instant::from_millis(1));
    let (t, got) = r.receive().unwrap();
    assert_eq!(got, frame);
    let ns = exact.nanos(1_000_000, 5_000_000);
    assert_eq!(t.as_micros(), ns.div_ceil(1_000));
    assert!(t < Instant::from_micros(56), "{t}");
    println!("exact {exact:?}: {ns} ns; worst case {worst:?}");
}
