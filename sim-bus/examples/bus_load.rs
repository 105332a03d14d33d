//! Bus load of N CSP drives on one bus, measured in the simulator.
//!
//! `cargo run -p seam-sim-bus --example bus_load` prints, for 7 drives at several servo rates
//! and bitrates, the utilisation, the longest queueing delay and the time from the SYNC to the
//! last TPDO of a cycle: what a bus-load budget predicts, seen on the wire.

use seam_hal::{CanFrame, Duration};
use seam_sim_bus::{Cia402Drive, DriveConfig, SimWorld};

fn frame(id: u16, data: &[u8]) -> CanFrame {
    CanFrame::new_standard(id, data).unwrap_or_else(|| unreachable!("valid frame"))
}

fn main() {
    const DRIVES: u8 = 7;
    println!("{DRIVES} CSP drives, SYNC + RPDO1 + TPDO1 + TPDO2 per node and cycle");
    println!("bitrate   rate    util   max queueing   SYNC -> last TPDO");
    for bitrate in [1_000_000u32, 500_000] {
        for hz in [100u64, 250, 500] {
            let period = Duration::from_micros(1_000_000 / hz as i64);
            let mut w = SimWorld::new(0);
            let bus = w.add_bus("arm", bitrate);
            for n in 1..=DRIVES {
                w.attach(bus, Cia402Drive::new(DriveConfig::new(n)));
            }
            let master = w.port(bus);
            master.set_capacity(10_000, 1_000_000);
            w.run_for(Duration::from_millis(1));
            let _ = master.send(frame(0x000, &[1, 0]));
            w.run_for(Duration::from_millis(1));
            w.reset_stats(bus);
            let mut last_tpdo = Duration::ZERO;
            for _ in 0..hz {
                let sync_at = w.now();
                for n in 1..=u16::from(DRIVES) {
                    let _ = master.send(frame(0x200 + n, &[0; 6]));
                }
                let _ = master.send(frame(0x080, &[]));
                w.run_for(period);
                for (t, f) in master.drain() {
                    if (0x181..0x300).contains(&f.raw_id()) {
                        last_tpdo = last_tpdo.max(t - sync_at);
                    }
                }
            }
            let s = w.stats(bus);
            let last = if s.utilisation() > 0.99 {
                "saturated: TPDOs fall behind".to_string()
            } else {
                format!("{:>10} us", last_tpdo.as_micros())
            };
            println!(
                "{:>5} k  {:>3} Hz  {:>5.3}  {:>10} us   {last}",
                bitrate / 1000,
                hz,
                s.utilisation(),
                s.max_queue_delay.as_micros(),
            );
        }
    }
}
