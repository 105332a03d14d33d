//! The emergency-stop input.

use embedded_hal::digital::InputPin;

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
