//! The SocketCAN adapter on a real kernel: two `SocketCanBus` sockets on `vcan1` (a classic
//! interface, mtu 16) exchange frames of every shape; on `vcanfd1` (CAN FD, mtu 72) CAN FD
//! frames with and without bit-rate switch cross unchanged beside classic ones, and on
//! `vcan1` the kernel refuses an FD frame; an interface created over netlink carries frames
//! and reports being down. Run by `bash tests/vcan/run.sh` (the tests are ignored on the
//! host; `tests/vcan/init.sh` creates the interfaces with these MTUs).
#![allow(clippy::unwrap_used, clippy::panic)]

use embedded_can::nb::Can;
use embedded_can::{ExtendedId, Frame, StandardId};
use seam_hal::socketcan::SocketCanBus;
use seam_hal::time::{Clock, SystemClock};
use seam_hal::{BusError, CanFrame, Duration};
use seam_tests::vcan::{
    receive_within, transmit_within, write_and_print_logs, Recording, WaitError,
};
use socketcan::CanInterface;

/// A classic CAN interface (mtu 16, `CAN_MTU`).
const IFACE: &str = "vcan1";
/// A CAN FD interface (mtu 72, `CANFD_MTU`).
const FD_IFACE: &str = "vcanfd1";
const WAIT: Duration = Duration::from_millis(500);
/// The MTU of a classic CAN interface: `sizeof(struct can_frame)`.
const CAN_MTU: u32 = 16;
/// The MTU of a CAN FD interface: `sizeof(struct canfd_frame)`.
const CANFD_MTU: u32 = 72;

fn frame(text: &str) -> CanFrame {
    text.parse().unwrap()
}

/// Frames of every shape seam handles: 8, 6, 2 and 0 data bytes, a remote frame, an
/// extended identifier.
fn shapes() -> Vec<CanFrame> {
    let mut v: Vec<CanFrame> = [
        "201#0F0001020304",
        "7FF#0102030405060708",
        "000#0100",
        "080#",
        "701#R",
    ]
    .iter()
    .map(|t| frame(t))
    .collect();
    v.push(
        CanFrame::new(
            ExtendedId::new(0x1234_5678).unwrap(),
            &[0xDE, 0xAD, 0xBE, 0xEF],
        )
        .unwrap(),
    );
    v
}

/// The MTU of `iface`, from sysfs.
fn mtu(iface: &str) -> u32 {
    let path = format!("/sys/class/net/{iface}/mtu");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    text.trim()
        .parse()
        .unwrap_or_else(|e| panic!("{path}: {text:?}: {e}"))
}

/// CAN FD frames of 8, 12 and 64 data bytes, each with and without bit-rate switch (the
/// 8-byte ones as an MIT command and reply look on the wire), one with an extended
/// identifier.
fn fd_shapes() -> Vec<CanFrame> {
    let mut v: Vec<CanFrame> = [
        "001##17FFF7FF33333A7FF",
        "011##01800080000F0B023",
        "002##00102030405060708090A0B0C",
        "7FF##1F0E1D2C3B4A59687A6B5C4D3",
    ]
    .iter()
    .map(|t| frame(t))
    .collect();
    let ramp: Vec<u8> = (0..64u8).collect();
    let fill: Vec<u8> = (0..64u8).map(|i| 0xFF - i).collect();
    v.push(CanFrame::new_fd(StandardId::new(0x321).unwrap(), &ramp, true).unwrap());
    v.push(CanFrame::new_fd(StandardId::new(0x322).unwrap(), &fill, false).unwrap());
    v.push(CanFrame::new_fd(ExtendedId::new(0x1ABC_DEF0).unwrap(), &ramp, true).unwrap());
    v
}

#[test]
#[ignore = "needs vcan1: run by bash tests/vcan/run.sh"]
fn frames_cross_between_two_sockets_unchanged_and_in_order() {
    let clock = SystemClock::new();
    let mut a = Recording::new(SocketCanBus::open(IFACE).unwrap(), IFACE, clock);
    let mut b = Recording::new(SocketCanBus::open(IFACE).unwrap(), IFACE, clock);

    // Non-blocking: nothing waiting is WouldBlock, not an error and not a hang.
    assert_eq!(a.receive(), Err(nb::Error::WouldBlock));

    let frames = shapes();
    for f in &frames {
        transmit_within(&mut a, f, &clock, WAIT).unwrap();
    }
    for f in &frames {
        let got = receive_within(&mut b, &clock, WAIT).unwrap();
        assert_eq!(&got, f);
        assert_eq!(got.is_remote_frame(), f.is_remote_frame());
        assert_eq!(got.is_extended(), f.is_extended());
        assert_eq!(got.dlc(), f.dlc());
    }
    let reply = frame("181#2706E8030000");
    transmit_within(&mut b, &reply, &clock, WAIT).unwrap();
    assert_eq!(receive_within(&mut a, &clock, WAIT), Ok(reply));

    // A raw socket does not receive its own frames, and nothing else was on the bus.
    assert_eq!(
        receive_within(&mut a, &clock, Duration::from_millis(20)),
        Err(WaitError::Timeout)
    );
    assert_eq!(
        receive_within(&mut b, &clock, Duration::from_millis(20)),
        Err(WaitError::Timeout)
    );
    assert_eq!(a.inner_mut().discarded, 0);
    assert_eq!(b.inner_mut().discarded, 0);

    write_and_print_logs("vcan_bus-shapes", &[("a", &a), ("b", &b)]).unwrap();
}

#[test]
#[ignore = "needs vcan1: run by bash tests/vcan/run.sh"]
fn ping_pong_keeps_every_frame() {
    const N: u32 = 500;
    let clock = SystemClock::new();
    let mut a = Recording::new(SocketCanBus::open(IFACE).unwrap(), IFACE, clock);
    let mut b = Recording::new(SocketCanBus::open(IFACE).unwrap(), IFACE, clock);
    let start = clock.now();
    for i in 0..N {
        let bytes = i.to_le_bytes();
        let ping = CanFrame::new_standard(0x601, &bytes).unwrap();
        transmit_within(&mut a, &ping, &clock, WAIT).unwrap();
        assert_eq!(receive_within(&mut b, &clock, WAIT), Ok(ping), "ping {i}");
        let pong = CanFrame::new_standard(0x581, &[bytes[0], bytes[1], 0xA5]).unwrap();
        transmit_within(&mut b, &pong, &clock, WAIT).unwrap();
        assert_eq!(receive_within(&mut a, &clock, WAIT), Ok(pong), "pong {i}");
    }
    let took = clock.now() - start;
    println!(
        "ping-pong: {} round trips in {:.3} s, {:.0} us per round trip",
        N,
        took.as_secs_f64(),
        took.as_secs_f64() * 1e6 / f64::from(N)
    );
    a.write_log("vcan_bus-pingpong-a").unwrap();
    b.write_log("vcan_bus-pingpong-b").unwrap();
    assert_eq!(a.sent().len() as u32, N);
    assert_eq!(b.sent().len() as u32, N);
}

#[test]
#[ignore = "needs CAN support in the kernel: run by bash tests/vcan/run.sh"]
fn opening_a_missing_interface_fails() {
    let err = SocketCanBus::open("seamnone0").unwrap_err();
    println!("open(seamnone0): {err}");
}

#[test]
#[ignore = "needs root and the vcan module: run by bash tests/vcan/run.sh"]
fn netlink_created_interface_carries_frames_and_reports_down() {
    let name = "seamvcan9";
    let clock = SystemClock::new();
    let iface = CanInterface::create_vcan(name, None).unwrap();
    iface.bring_up().unwrap();
    let mut a = SocketCanBus::open(name).unwrap();
    let mut b = SocketCanBus::open(name).unwrap();
    let f = frame("080#");
    transmit_within(&mut a, &f, &clock, WAIT).unwrap();
    assert_eq!(receive_within(&mut b, &clock, WAIT), Ok(f));

    // Down: transmit reports the interface as not sending (not WouldBlock) for as long as
    // it is down.
    iface.bring_down().unwrap();
    let down = nb::Error::Other(BusError::BusOff);
    assert_eq!(a.transmit(&f), Err(down));
    assert_eq!(a.transmit(&f), Err(down));
    iface.bring_up().unwrap();
    // The kernel also leaves every socket on the interface a pending ENETDOWN, reported
    // once by its next operation, even after the interface is back up. `a` consumed its
    // own with the first failed transmit; `b` reports it on its next receive.
    assert_eq!(a.receive(), Err(nb::Error::WouldBlock));
    transmit_within(&mut a, &f, &clock, WAIT).unwrap();
    assert_eq!(b.receive(), Err(down));
    assert_eq!(receive_within(&mut b, &clock, WAIT), Ok(f));
    assert_eq!(b.receive(), Err(nb::Error::WouldBlock));

    drop(a);
    drop(b);
    iface.delete().map_err(|(_, e)| e).unwrap();
    assert!(SocketCanBus::open(name).is_err(), "{name} still exists");
}

#[test]
#[ignore = "needs vcan1: run by bash tests/vcan/run.sh"]
fn receive_timeout_waits_for_a_frame_or_gives_up() {
    let clock = SystemClock::new();
    let mut a = Recording::new(SocketCanBus::open(IFACE).unwrap(), IFACE, clock);
    let mut b = SocketCanBus::open(IFACE).unwrap();
    let ms = std::time::Duration::from_millis;

    // Nothing comes: WouldBlock after about the timeout, not at once and not much later.
    let t0 = clock.now();
    assert_eq!(b.receive_timeout(ms(30)), Err(nb::Error::WouldBlock));
    let waited = clock.now() - t0;
    assert!(
        waited >= Duration::from_millis(29) && waited < Duration::from_millis(500),
        "waited {waited}"
    );
    // A zero timeout does not wait.
    let t0 = clock.now();
    assert_eq!(b.receive_timeout(ms(0)), Err(nb::Error::WouldBlock));
    assert!(clock.now() - t0 < Duration::from_millis(20));

    // A frame already waiting is returned at once.
    let f = frame("080#");
    transmit_within(&mut a, &f, &clock, WAIT).unwrap();
    assert_eq!(b.receive_timeout(ms(1_000)), Ok(f));

    // A frame sent while the receiver waits ends the wait early.
    let g = frame("201#0F0088130000");
    let sender = std::thread::spawn(move || {
        std::thread::sleep(std::time::Duration::from_millis(20));
        transmit_within(&mut a, &g, &clock, WAIT).unwrap();
        a
    });
    let t0 = clock.now();
    assert_eq!(b.receive_timeout(ms(2_000)), Ok(g));
    let waited = clock.now() - t0;
    assert!(waited < Duration::from_millis(1_500), "waited {waited}");
    let a = sender.join().unwrap();
    println!("receive_timeout: frame sent 20 ms into a 2 s wait came after {waited}");
    a.write_log("vcan_bus-timeout-a").unwrap();
}

#[test]
#[ignore = "needs vcanfd1 (mtu 72): run by bash tests/vcan/run.sh"]
fn fd_frames_cross_an_fd_interface_unchanged_beside_classic_ones() {
    assert_eq!(mtu(FD_IFACE), CANFD_MTU, "{FD_IFACE} is not in CAN FD mode");
    let clock = SystemClock::new();
    let mut a = Recording::new(SocketCanBus::open(FD_IFACE).unwrap(), FD_IFACE, clock);
    let mut b = Recording::new(SocketCanBus::open(FD_IFACE).unwrap(), FD_IFACE, clock);

    // FD frames of every length seam uses, each followed by a classic frame: on an FD
    // interface a classic frame stays classic (and an FD frame of 8 bytes stays FD).
    let classic = shapes();
    let mut frames = Vec::new();
    for (i, f) in fd_shapes().into_iter().enumerate() {
        frames.push(f);
        frames.push(classic[i % classic.len()]);
    }
    for f in &frames {
        transmit_within(&mut a, f, &clock, WAIT).unwrap();
    }
    for f in &frames {
        let got = receive_within(&mut b, &clock, WAIT).unwrap();
        assert_eq!(&got, f);
        assert_eq!(
            (got.is_fd(), got.bit_rate_switch()),
            (f.is_fd(), f.bit_rate_switch()),
            "{f}"
        );
        assert_eq!(
            (got.is_extended(), got.is_remote_frame()),
            (f.is_extended(), f.is_remote_frame()),
            "{f}"
        );
        assert_eq!((got.dlc(), got.data()), (f.dlc(), f.data()), "{f}");
    }
    assert_eq!(frames.iter().filter(|f| f.is_fd()).count(), 7);

    // The other way: an MIT reply as a motor sends it (FD, bit-rate switch), then a classic one.
    let replies = [
        frame("011##1118000800080231E"),
        frame("011#118000800080231E"),
    ];
    for r in &replies {
        transmit_within(&mut b, r, &clock, WAIT).unwrap();
    }
    for r in &replies {
        assert_eq!(receive_within(&mut a, &clock, WAIT).as_ref(), Ok(r));
    }

    // Neither socket hears itself, and nothing else was on the bus.
    for bus in [&mut a, &mut b] {
        assert_eq!(
            receive_within(bus, &clock, Duration::from_millis(20)),
            Err(WaitError::Timeout)
        );
        assert_eq!(bus.inner_mut().discarded, 0);
    }
    write_and_print_logs("vcan_bus-fd", &[("a", &a), ("b", &b)]).unwrap();
}

#[test]
#[ignore = "needs vcan1 (mtu 16): run by bash tests/vcan/run.sh"]
fn an_fd_frame_on_a_classic_interface_is_refused() {
    assert_eq!(
        mtu(IFACE),
        CAN_MTU,
        "{IFACE} is not a classic CAN interface"
    );
    let clock = SystemClock::new();
    let mut a = Recording::new(SocketCanBus::open(IFACE).unwrap(), IFACE, clock);
    let mut b = SocketCanBus::open(IFACE).unwrap();

    // The kernel takes only classic frames on an interface whose MTU is CAN_MTU: EINVAL,
    // which is BusError::Io, every time (not WouldBlock: retrying cannot help).
    for f in fd_shapes() {
        assert_eq!(a.transmit(&f), Err(nb::Error::Other(BusError::Io)), "{f}");
    }
    assert!(a.sent().is_empty());
    assert_eq!(
        receive_within(&mut b, &clock, Duration::from_millis(20)),
        Err(WaitError::Timeout)
    );

    // The socket is not broken by it: the same data as a classic frame crosses.
    let f = fd_shapes()[0].with_format(false, false).unwrap();
    transmit_within(&mut a, &f, &clock, WAIT).unwrap();
    let got = receive_within(&mut b, &clock, WAIT).unwrap();
    assert_eq!(got, f);
    assert!(!got.is_fd());
    assert_eq!(b.try_receive(), Ok(None));
    a.write_log("vcan_bus-classic-refuses-fd-a").unwrap();
    println!(
        "{IFACE} (mtu {CAN_MTU}) refused {} FD frames",
        fd_shapes().len()
    );
}

/// No kernel needed: the FD frames above are what the tests say they are.
#[test]
fn fd_shapes_have_the_lengths_and_flags_the_tests_claim() {
    let got: Vec<(usize, bool, bool)> = fd_shapes()
        .iter()
        .map(|f| (f.data().len(), f.bit_rate_switch(), f.is_extended()))
        .collect();
    let want = [
        (8, true, false),
        (8, false, false),
        (12, false, false),
        (12, true, false),
        (64, true, false),
        (64, false, false),
        (64, true, true),
    ];
    assert_eq!(got, want);
    assert!(fd_shapes().iter().all(CanFrame::is_fd));
    // Display is candump -L's notation, which the host compares with candump's log.
    assert_eq!(fd_shapes()[0].to_string(), "001##17FFF7FF33333A7FF");
    assert_eq!(fd_shapes()[1].to_string(), "011##01800080000F0B023");
}
