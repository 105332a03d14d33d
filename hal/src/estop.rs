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

    #[test]
    fn read_error_counts_as_asserted() {
        assert!(PinEStop::new(Pin(Err(())), ActiveLevel::Low).is_asserted());
        assert!(PinEStop::new(Pin(Err(())), ActiveLevel::High).is_asserted());
    }
}
