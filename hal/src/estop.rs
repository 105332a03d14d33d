//! The emergency-stop input.

use embedded_can::{Frame as _, Id};
use embedded_hal::digital::InputPin;

use crate::can::CanFrame;
use crate::time::{Duration, Instant};

/// An emergency-stop input. Any error reading it counts as pressed: a broken wire stops the
/// robot.
pub trait EStop {
    /// `true` while the stop is asserted.
    fn is_asserted(&mut self) -> bool;
}

/// Which pin level asserts the stop.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ActiveLevel {
    /// Low asserts (the usual normally-closed loop pulled up).
    Low,
    /// High asserts.
    High,
}

/// An [`EStop`] read from a digital input pin.
#[derive(Debug)]
pub struct PinEStop<P> {
    pin: P,
    active: ActiveLevel,
}

impl<P: InputPin> PinEStop<P> {
    /// Reads the stop from `pin`, asserted at `active`.
    pub const fn new(pin: P, active: ActiveLevel) -> Self {
        PinEStop { pin, active }
    }

    /// Gives the pin back.
    pub fn release(self) -> P {
        self.pin
    }
}

impl<P: InputPin> EStop for PinEStop<P> {
    fn is_asserted(&mut self) -> bool {
        let level = match self.active {
            ActiveLevel::Low => self.pin.is_low(),
            ActiveLevel::High => self.pin.is_high(),
        };
        level.unwrap_or(true)
    }
}

/// An e-stop that a program sets: for simulation, and for a stop requested in software.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SoftEStop {
    /// `true` while asserted.
    pub asserted: bool,
}

impl EStop for SoftEStop {
    fn is_asserted(&mut self) -> bool {
        self.asserted
    }
}

/// An e-stop read from a file each time: its first character, `1` or `0` (a sysfs GPIO
/// value file such as `/sys/class/gpio/gpio17/value`, or any file a supervisor writes).
/// A read that fails or finds anything else counts as asserted.
#[cfg(feature = "std")]
#[derive(Debug)]
pub struct FileEStop {
    file: std::fs::File,
    active: ActiveLevel,
}

#[cfg(feature = "std")]
impl FileEStop {
    /// Opens `path` for reading.
    ///
    /// # Errors
    /// The file cannot be opened.
    pub fn open(path: &std::path::Path, active: ActiveLevel) -> std::io::Result<Self> {
        Ok(FileEStop {
            file: std::fs::File::open(path)?,
            active,
        })
    }
}

#[cfg(feature = "std")]
impl EStop for FileEStop {
    fn is_asserted(&mut self) -> bool {
        use std::os::unix::fs::FileExt;
        let mut b = [0u8; 1];
        let high = match self.file.read_at(&mut b, 0) {
            Ok(1) if b[0] == b'1' => true,
            Ok(1) if b[0] == b'0' => false,
            _ => return true,
        };
        high == (self.active == ActiveLevel::High)
    }
}

/// An e-stop carried on a CAN bus: a safety relay or PLC broadcasts a frame with standard
/// id `id` at least every `timeout` (`docs/design.md`, CAN). Data byte 0 is `0x00` while the
/// stop is released; any other value, a frame without data, an extended or remote frame with
/// that id, or no frame for longer than `timeout` (counted from when watching began, for the
/// first) is the stop asserted.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CanEStop {
    id: u16,
    timeout: Duration,
    /// The last safety frame, or when watching began: a relay gets `timeout` to speak.
    last: Instant,
    pressed: bool,
    /// Safety frames taken.
    pub frames: u32,
    /// Of those, frames that asserted the stop by their content (pressed or malformed).
    pub pressed_frames: u32,
}

impl CanEStop {
    /// Watches for standard id `id` (0..=0x7FF) from `since` on, asserted after `timeout`
    /// without a frame.
    #[must_use]
    pub const fn new(id: u16, timeout: Duration, since: Instant) -> Self {
        CanEStop {
            id,
            timeout,
            last: since,
            pressed: false,
            frames: 0,
            pressed_frames: 0,
        }
    }

    /// Takes `frame`, received at `now`, if it is the safety frame: `true` then (the caller
    /// need not route it further).
    pub fn on_frame(&mut self, now: Instant, frame: &CanFrame) -> bool {
        if frame.raw_id() != u32::from(self.id) {
            return false;
        }
        let standard = matches!(frame.id(), Id::Standard(_));
        let released = standard && !frame.is_remote_frame() && frame.data().first() == Some(&0);
        self.frames = self.frames.saturating_add(1);
        if !released {
            self.pressed_frames = self.pressed_frames.saturating_add(1);
        }
        self.pressed = !released;
        self.last = now;
        true
    }

    /// Is the stop asserted at `now`?
    #[must_use]
    pub fn asserted(&self, now: Instant) -> bool {
        self.pressed || now.signed_since(self.last) > self.timeout
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::convert::Infallible;

    struct Pin(Result<bool, ()>);
    #[derive(Debug)]
    struct PinErr;
    impl embedded_hal::digital::Error for PinErr {
        fn kind(&self) -> embedded_hal::digital::ErrorKind {
            embedded_hal::digital::ErrorKind::Other
        }
    }
    impl embedded_hal::digital::ErrorType for Pin {
        type Error = PinErr;
    }
    impl InputPin for Pin {
        fn is_high(&mut self) -> Result<bool, PinErr> {
            self.0.map_err(|()| PinErr)
        }
        fn is_low(&mut self) -> Result<bool, PinErr> {
            self.0.map(|h| !h).map_err(|()| PinErr)
        }
    }
    #[allow(dead_code)]
    fn _infallible(_: Infallible) {}

    #[test]
    fn a_can_estop_is_released_only_by_fresh_released_frames() {
        let ms = Instant::from_millis;
        let f = |id: u16, data: &[u8]| CanFrame::new_standard(id, data).unwrap();
        let mut e = CanEStop::new(0x0F0, Duration::from_millis(100), ms(0));
        assert!(!e.asserted(ms(5)), "no frame yet, within the timeout");
        assert!(
            CanEStop::new(0x0F0, Duration::from_millis(100), ms(0)).asserted(ms(101)),
            "none at all"
        );
        assert!(!e.on_frame(ms(1), &f(0x0F1, &[0])), "another id");
        assert!(e.on_frame(ms(10), &f(0x0F0, &[0])));
        assert!(!e.asserted(ms(50)));
        assert!(!e.asserted(ms(110)));
        assert!(e.asserted(ms(111)), "no frame for longer than the timeout");
        assert!(e.on_frame(ms(120), &f(0x0F0, &[0])));
        assert!(!e.asserted(ms(121)));
        for pressed in [&[1u8][..], &[0x80], &[]] {
            assert!(e.on_frame(ms(130), &f(0x0F0, pressed)));
            assert!(e.asserted(ms(131)), "{pressed:?}");
            e.on_frame(ms(140), &f(0x0F0, &[0]));
            assert!(!e.asserted(ms(141)));
        }
        let ext = <CanFrame as embedded_can::Frame>::new(
            embedded_can::ExtendedId::new(0x0F0).unwrap(),
            &[0],
        )
        .unwrap();
        assert!(e.on_frame(ms(150), &ext));
        assert!(
            e.asserted(ms(151)),
            "an extended frame with the id is not the relay's"
        );
        assert_eq!((e.frames, e.pressed_frames), (9, 4));
    }

    #[test]
    fn active_low_loop() {
        assert!(!PinEStop::new(Pin(Ok(true)), ActiveLevel::Low).is_asserted());
        assert!(PinEStop::new(Pin(Ok(false)), ActiveLevel::Low).is_asserted());
        assert!(PinEStop::new(Pin(Ok(true)), ActiveLevel::High).is_asserted());
    }

    #[cfg(feature = "std")]
    #[test]
    fn a_file_estop_reads_its_level_each_time() {
        let path = std::env::temp_dir().join(format!("seam-estop-{}", std::process::id()));
        std::fs::write(&path, "0\n").unwrap();
        let mut high = FileEStop::open(&path, ActiveLevel::High).unwrap();
        let mut low = FileEStop::open(&path, ActiveLevel::Low).unwrap();
        assert!(!high.is_asserted());
        assert!(low.is_asserted());
        std::fs::write(&path, "1\n").unwrap();
        assert!(high.is_asserted());
        assert!(!low.is_asserted());
        std::fs::write(&path, "").unwrap();
        assert!(
            high.is_asserted() && low.is_asserted(),
            "an empty file is asserted"
        );
        std::fs::write(&path, "x").unwrap();
        assert!(
            high.is_asserted() && low.is_asserted(),
            "garbage is asserted"
        );
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn read_error_counts_as_asserted() {
        assert!(PinEStop::new(Pin(Err(())), ActiveLevel::Low).is_asserted());
        assert!(PinEStop::new(Pin(Err(())), ActiveLevel::High).is_asserted());
    }
}
