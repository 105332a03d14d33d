//! Recording and replay: a recorded session replays identically for every method and with
//! faults and operator calls in it, a one-bit change is found and named, and the MCAP file
//! round-trips the tape.
#![allow(clippy::unwrap_used, clippy::indexing_slicing)]

use seam_controller::config::RobotConfig;
use seam_controller::Method;
use seam_world::faults::FaultSpec;
use seam_world::record::{read_mcap, replay, write_mcap, Channel, Io, Session, StepKind};
use seam_world::sim::{run, SimOptions};
use seam_world::source::ScriptedChunks;
use std::io::Cursor;

mod common;
use common::counting::{allocs, count, Counting};

#[global_allocator]
static GLOBAL: Counting = Counting;

fn recorded(method: Method, seconds: f64, seed: u64, faults: &[&str]) -> Session {
    let config = RobotConfig::bimanual();
    let mut opts = SimOptions::new(method, seconds, seed);
    opts.record = true;
    opts.faults = faults
        .iter()
        .map(|f| f.parse::<FaultSpec>().unwrap().resolve(&config).unwrap())
        .collect();
    let mut source = ScriptedChunks::new(&config, seed);
    run(&config, &opts, &mut source).recording.unwrap()
}

#[test]
fn every_method_replays_identically() {
    for (i, m) in Method::ALL.into_iter().enumerate() {
        let s = recorded(m, 3.0, 10 + i as u64, &[]);
        let r = replay(&s, None).unwrap();
        assert_eq!(r.difference, None, "{m}");
        assert_eq!(r.steps, s.steps.len());
        // Every servo period's RPDO1s and SYNCs, the requests, Status and Telemetry.
        assert!(r.outputs > 20 * 700, "{m}: {} outputs", r.outputs);
        let polls = s.steps.iter().filter(|x| x.kind == StepKind::Poll).count();
        assert_eq!(s.count(Channel::Tick), polls, "{m}");
        assert!(s.count(Channel::Chunk) > 0, "{m}: no chunk recorded");
    }
}

#[test]
fn faults_and_operator_calls_replay_identically() {
    let s = recorded(
        Method::AsyncBlend,
        5.0,
        3,
        &[
            "drive-fault@1.5:0:over-temperature",
            "reset@3.0",
            "frame-loss@0.5:0:0.05",
        ],
    );
    assert!(s
        .steps
        .iter()
        .any(|x| matches!(x.kind, StepKind::ResetFaults { .. })));
    assert!(s.steps.iter().any(|x| x.kind == StepKind::RequestStop));
    assert_eq!(replay(&s, None).unwrap().difference, None);
}

#[test]
fn one_bit_changed_is_found_where_it_is() {
    let s = recorded(Method::Infer, 2.0, 5, &[]);
    // Flip the lowest bit of a data byte of the 300th CAN frame sent.
    let mut altered = s.clone();
    let mut seen = 0;
    let mut at = None;
    'find: for (i, step) in altered.steps.iter_mut().enumerate() {
        for (j, io) in step.io.iter_mut().enumerate() {
            if let Io::TxFrame { frame, .. } = io {
                if !frame.data.is_empty() {
                    seen += 1;
                    if seen == 300 {
                        frame.data[0] ^= 1;
                        at = Some((i, j));
                        break 'find;
                    }
                }
            }
        }
    }
    let (i, j) = at.unwrap();
    let d = replay(&altered, None).unwrap().difference.unwrap();
    assert_eq!((d.step, d.io), (i, j), "{d}");
    assert!(d.what.contains("byte 0"), "{d}");
    // An input changed by one bit makes the node's outputs differ somewhere after it.
    let mut altered = s.clone();
    let (i, j, _) = altered
        .steps
        .iter()
        .enumerate()
        .flat_map(|(i, st)| st.io.iter().enumerate().map(move |(j, io)| (i, j, io)))
        .find(|(i, _, io)| *i > 100 && matches!(io, Io::RxDatagram { .. }))
        .map(|(i, j, io)| (i, j, io.clone()))
        .unwrap();
    if let Io::RxDatagram { data, .. } = &mut altered.steps[i].io[j] {
        let n = data.len() - 1;
        data[n] ^= 0x80; // inside the MAC: the datagram is refused
    }
    let d = replay(&altered, None).unwrap().difference;
    assert!(
        d.is_some_and(|d| d.step >= i),
        "a refused datagram changed nothing"
    );
}

#[test]
fn the_mcap_file_round_trips_the_tape() {
    let s = recorded(Method::Train, 2.0, 7, &[]);
    let mut buf = Cursor::new(Vec::new());
    write_mcap(&s, &mut buf).unwrap();
    let back = read_mcap(buf.get_ref()).unwrap();
    assert_eq!(back.description, s.description);
    assert_eq!(back.steps, s.steps);
    assert_eq!(replay(&back, None).unwrap().difference, None);
    // Same run, same tape (the writer's index records may come in another order).
    let mut again = Cursor::new(Vec::new());
    write_mcap(&recorded(Method::Train, 2.0, 7, &[]), &mut again).unwrap();
    assert_eq!(read_mcap(again.get_ref()).unwrap().steps, s.steps);
    // A truncated file is an error, not a panic.
    let cut = &buf.get_ref()[..buf.get_ref().len() / 2];
    assert!(read_mcap(cut).is_err());
}

#[test]
fn the_fixed_buffer_encodes_as_the_tape_does() {
    let s = recorded(Method::Simple, 2.0, 9, &["reset@1.0"]);
    let mut buf = seam_world::record::StepBuf::new(seam_world::record::Recorder::BUFFER_BYTES);
    for step in &s.steps {
        buf.begin(step.kind, seam_hal::Instant::from_micros(step.now_us));
        for io in &step.io {
            seam_world::record::Sink::push(&mut buf, io.as_ref());
        }
        let encoded = step.encode().unwrap();
        assert_eq!(buf.bytes(), Some(&encoded[..]));
        assert_eq!(seam_world::record::Step::decode(&encoded).unwrap(), *step);
    }
    // A step larger than the buffer is refused whole, never cut.
    let mut small = seam_world::record::StepBuf::new(64);
    let big = s.steps.iter().find(|x| x.io.len() > 10).unwrap();
    small.begin(big.kind, seam_hal::Instant::from_micros(big.now_us));
    for io in &big.io {
        seam_world::record::Sink::push(&mut small, io.as_ref());
    }
    assert_eq!(small.bytes(), None);
}

#[test]
fn the_threaded_recorder_writes_what_the_session_holds() {
    let s = recorded(Method::Async, 2.0, 4, &[]);
    let dir = std::env::temp_dir().join(format!("seam-record-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("threaded.mcap");
    let mut rec = seam_world::record::Recorder::create(&path).unwrap();
    for step in &s.steps {
        // The control path's side of the recorder allocates nothing (the writer thread's
        // allocations are not counted: the counter is this thread's).
        count(true);
        if let Some(buf) = rec.begin(step.kind, seam_hal::Instant::from_micros(step.now_us)) {
            for io in &step.io {
                seam_world::record::Sink::push(buf, io.as_ref());
            }
        }
        rec.commit();
        count(false);
        // Give the writer time now and then, as a servo period would.
        if step.now_us % 40_000 == 0 {
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
    }
    assert_eq!(allocs(), 0, "the recorder allocated on the control path");
    let stats = rec.finish(s.description.clone().unwrap()).unwrap();
    assert_eq!(stats.steps + stats.dropped, s.steps.len() as u64);
    let back = seam_world::record::read_file(&path).unwrap();
    assert_eq!(back.description.as_ref().unwrap().dropped, stats.dropped);
    if stats.dropped == 0 {
        assert_eq!(back.steps, s.steps);
        assert_eq!(replay(&back, None).unwrap().difference, None);
    } else {
        assert!(replay(&back, None).is_err());
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The recording kept in the repository (`seam sim --method infer --seconds 2 --seed 1
/// --record tests/recordings/sim-infer-2s.mcap`) is a regression test: the controller of
/// this tree, fed its inputs, must send exactly what the recorded one sent. A change of
/// behaviour on purpose makes it differ; record it again then, and say why in the commit.
#[test]
fn the_recording_in_the_repository_replays_identically() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../tests/recordings/sim-infer-2s.mcap");
    let s = seam_world::record::read_file(&path).unwrap();
    let r = replay(&s, None).unwrap();
    assert_eq!(r.difference, None);
    assert_eq!(r.steps, s.steps.len());
    assert!(r.outputs > 10_000, "{} outputs", r.outputs);
}

/// The chunks of a recording are the ones the controller took whole, with its verdict;
/// consecutive ones s frames apart are the pairs of the offline analysis.
#[test]
fn a_recording_gives_its_chunks_and_their_pairs() {
    let s = recorded(Method::Simple, 6.0, 2, &[]);
    let chunks = seam_world::record::chunks(&s);
    let executed = chunks.iter().filter(|c| c.accepted).count();
    // The last tick note's counters agree with the chunks found on the tape.
    let last = s
        .steps
        .iter()
        .rev()
        .flat_map(|st| st.io.iter().rev())
        .find_map(|io| match io {
            Io::Tick(t) => Some(t.chunks),
            _ => None,
        })
        .unwrap();
    assert_eq!(executed as u32, last[1]);
    assert_eq!(chunks.len() as u32, last[0]);
    assert!(executed >= 5, "{executed} executed");
    let config = RobotConfig::bimanual();
    for c in &chunks {
        assert_eq!((c.h, c.dof), (config.h, config.dof()));
        assert!(c.arrival_us > c.t_obs_us);
    }
    let pairs = seam_world::record::pairs(&s).unwrap();
    assert!(
        pairs.len() + 1 >= chunks.len() - 1,
        "{} pairs of {} chunks",
        pairs.len(),
        chunks.len()
    );
    for p in &pairs {
        p.validate().unwrap();
        assert_eq!(p.method, "simple");
    }
    let a = seam_policy::analysis::analyze_pairs(&pairs).unwrap();
    assert_eq!(a.components, ["arm", "torso", "head", "gripper"]);
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(512))]

    /// Any bytes as a tape message or as a whole file: an error or a value, never a panic.
    #[test]
    fn decoders_take_any_bytes(bytes in proptest::collection::vec(proptest::num::u8::ANY, 0..512)) {
        let _ = seam_world::record::Step::decode(&bytes);
        let _ = read_mcap(&bytes);
    }

    /// A real recording with bytes changed anywhere: an error or a session, never a panic.
    #[test]
    fn a_damaged_file_never_panics(
        changes in proptest::collection::vec((proptest::num::usize::ANY, 1u8..=255), 1..8),
    ) {
        let mut bytes = small_file().clone();
        for (i, x) in changes {
            let n = bytes.len();
            bytes[i % n] ^= x;
        }
        if let Ok(s) = read_mcap(&bytes) {
            let _ = replay(&s, None);
        }
    }
}

fn small_file() -> &'static Vec<u8> {
    static ONCE: std::sync::OnceLock<Vec<u8>> = std::sync::OnceLock::new();
    ONCE.get_or_init(|| {
        let mut buf = Cursor::new(Vec::new());
        write_mcap(&recorded(Method::Infer, 0.5, 11, &[]), &mut buf).unwrap();
        buf.into_inner()
    })
}
