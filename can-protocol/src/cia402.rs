//! The CiA 402 power state machine as the master sees it: statusword decoding, controlword
//! commands, and the walk to "operation enabled".

use core::fmt;

/// The CiA 402 statusword (object 0x6041).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub struct Statusword(pub u16);

/// The CiA 402 controlword (object 0x6040).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub struct Controlword(pub u16);

/// A state of the CiA 402 power state machine.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PowerState {
    /// Not ready to switch on (statusword & 0x4F == 0x00): the drive initialises itself.
    NotReadyToSwitchOn,
    /// Switch-on disabled (0x4F, 0x40).
    SwitchOnDisabled,
    /// Ready to switch on (0x6F, 0x21).
    ReadyToSwitchOn,
    /// Switched on (0x6F, 0x23).
    SwitchedOn,
    /// Operation enabled (0x6F, 0x27): the drive follows the target position.
    OperationEnabled,
    /// Quick stop active (0x6F, 0x07).
    QuickStopActive,
    /// Fault reaction active (0x4F, 0x0F).
    FaultReactionActive,
    /// Fault (0x4F, 0x08).
    Fault,
}

/// (mask, value, state), checked in order; no statusword matches two entries.
const STATES: [(u16, u16, PowerState); 8] = [
    (0x4F, 0x00, PowerState::NotReadyToSwitchOn),
    (0x4F, 0x40, PowerState::SwitchOnDisabled),
    (0x6F, 0x21, PowerState::ReadyToSwitchOn),
    (0x6F, 0x23, PowerState::SwitchedOn),
    (0x6F, 0x27, PowerState::OperationEnabled),
    (0x6F, 0x07, PowerState::QuickStopActive),
    (0x4F, 0x0F, PowerState::FaultReactionActive),
    (0x4F, 0x08, PowerState::Fault),
];

impl Statusword {
    /// Bit 7: warning.
    pub const WARNING: u16 = 1 << 7;
    /// Bit 10: target reached.
    pub const TARGET_REACHED: u16 = 1 << 10;
    /// Bit 11: internal limit active.
    pub const INTERNAL_LIMIT_ACTIVE: u16 = 1 << 11;

    /// The power state the statusword reports.
    ///
    /// # Errors
    ///
    /// [`UnknownStatusword`] if the state bits match no state.
    pub fn power_state(self) -> Result<PowerState, UnknownStatusword> {
        STATES
            .iter()
            .find(|(mask, value, _)| self.0 & mask == *value)
            .map(|(_, _, state)| *state)
            .ok_or(UnknownStatusword(self.0))
    }

    /// Whether the warning bit is set.
    #[must_use]
    pub const fn warning(self) -> bool {
        self.0 & Self::WARNING != 0
    }

    /// Whether the target-reached bit is set.
    #[must_use]
    pub const fn target_reached(self) -> bool {
        self.0 & Self::TARGET_REACHED != 0
    }

    /// Whether the internal-limit-active bit is set.
    #[must_use]
    pub const fn internal_limit_active(self) -> bool {
        self.0 & Self::INTERNAL_LIMIT_ACTIVE != 0
    }
}

impl PowerState {
    /// The canonical statusword of the state (state bits only).
    #[must_use]
    pub const fn statusword(self) -> Statusword {
        Statusword(match self {
            PowerState::NotReadyToSwitchOn => 0x00,
            PowerState::SwitchOnDisabled => 0x40,
            PowerState::ReadyToSwitchOn => 0x21,
            PowerState::SwitchedOn => 0x23,
            PowerState::OperationEnabled => 0x27,
            PowerState::QuickStopActive => 0x07,
            PowerState::FaultReactionActive => 0x0F,
            PowerState::Fault => 0x08,
        })
    }

    /// Whether the drive is in fault or fault reaction.
    #[must_use]
    pub const fn is_fault(self) -> bool {
        matches!(self, PowerState::Fault | PowerState::FaultReactionActive)
    }
}

/// The statusword's state bits match no CiA 402 state (the raw statusword).
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("statusword 0x{0:04X} matches no CiA 402 state")]
pub struct UnknownStatusword(pub u16);

impl Controlword {
    /// Shutdown (0x0006): to ready to switch on.
    pub const SHUTDOWN: Controlword = Controlword(0x0006);
    /// Switch on (0x0007): to switched on.
    pub const SWITCH_ON: Controlword = Controlword(0x0007);
    /// Enable operation (0x000F): to operation enabled, and hold it.
    pub const ENABLE_OPERATION: Controlword = Controlword(0x000F);
    /// Disable voltage (0x0000): to switch-on disabled.
    pub const DISABLE_VOLTAGE: Controlword = Controlword(0x0000);
    /// Quick stop (0x0002): from operation enabled to quick stop active.
    pub const QUICK_STOP: Controlword = Controlword(0x0002);
    /// Fault reset (bit 7, 0x0080): acts on its rising edge.
    pub const FAULT_RESET: Controlword = Controlword(0x0080);

    /// Whether the fault-reset bit (7) is set.
    #[must_use]
    pub const fn fault_reset(self) -> bool {
        self.0 & Self::FAULT_RESET.0 != 0
    }
}

/// The controlword that moves a drive in `state` one step toward operation enabled, given
/// the controlword sent last (`last`, needed for the fault reset edge).
///
/// Fault: fault reset, preceded by one controlword with bit 7 clear if `last` had it set,
/// so that the drive sees a rising edge. Fault reaction active and not ready to switch on:
/// disable voltage (wait; the drive moves by itself). Switch-on disabled: shutdown. Ready
/// to switch on: switch on. Switched on and operation enabled: enable operation. Quick
/// stop active: disable voltage, so that leaving a quick stop is a fresh, deliberate walk.
#[must_use]
pub const fn next_command(state: PowerState, last: Controlword) -> Controlword {
    match state {
        PowerState::Fault => {
            if last.fault_reset() {
                Controlword::DISABLE_VOLTAGE
            } else {
                Controlword::FAULT_RESET
            }
        }
        PowerState::FaultReactionActive
        | PowerState::NotReadyToSwitchOn
        | PowerState::QuickStopActive => Controlword::DISABLE_VOLTAGE,
        PowerState::SwitchOnDisabled => Controlword::SHUTDOWN,
        PowerState::ReadyToSwitchOn => Controlword::SWITCH_ON,
        PowerState::SwitchedOn | PowerState::OperationEnabled => Controlword::ENABLE_OPERATION,
    }
}

/// The next controlword of an orderly switch-off from `state`: shutdown (transition 8 from
/// operation enabled, 6 from switched on) to ready to switch on, then disable voltage
/// (transition 7) to switch-on disabled, where the drive stays. In fault it stays too: no
/// fault reset is sent.
#[must_use]
pub const fn disable_command(state: PowerState) -> Controlword {
    match state {
        PowerState::OperationEnabled | PowerState::SwitchedOn => Controlword::SHUTDOWN,
        _ => Controlword::DISABLE_VOLTAGE,
    }
}

/// The controlword that stops a drive in `state`: quick stop, except disable voltage in
/// fault and fault reaction, where the drive ignores motion commands and a quick stop
/// would prepare nothing.
#[must_use]
pub const fn quick_stop(state: PowerState) -> Controlword {
    if state.is_fault() {
        Controlword::DISABLE_VOLTAGE
    } else {
        Controlword::QUICK_STOP
    }
}

impl fmt::Display for PowerState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            PowerState::NotReadyToSwitchOn => "not ready to switch on",
            PowerState::SwitchOnDisabled => "switch-on disabled",
            PowerState::ReadyToSwitchOn => "ready to switch on",
            PowerState::SwitchedOn => "switched on",
            PowerState::OperationEnabled => "operation enabled",
            PowerState::QuickStopActive => "quick stop active",
            PowerState::FaultReactionActive => "fault reaction active",
            PowerState::Fault => "fault",
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decode_statuswords() {
        let cases = [
            (0x0000, PowerState::NotReadyToSwitchOn),
            (0x0250, PowerState::SwitchOnDisabled),
            (0x0231, PowerState::ReadyToSwitchOn),
            (0x0233, PowerState::SwitchedOn),
            (0x0237, PowerState::OperationEnabled),
            (0x1637, PowerState::OperationEnabled),
            (0x0217, PowerState::QuickStopActive),
            (0x021F, PowerState::FaultReactionActive),
            (0x0218, PowerState::Fault),
            (0x0208, PowerState::Fault),
        ];
        for (sw, state) in cases {
            assert_eq!(Statusword(sw).power_state(), Ok(state), "0x{sw:04X}");
        }
        assert_eq!(
            Statusword(0x0001).power_state(),
            Err(UnknownStatusword(0x0001))
        );
        assert_eq!(
            Statusword(0x0061).power_state(),
            Err(UnknownStatusword(0x0061))
        );
    }

    #[test]
    fn canonical_statusword_decodes_to_itself() {
        for (_, _, state) in STATES {
            assert_eq!(state.statusword().power_state(), Ok(state));
        }
    }

    #[test]
    fn statusword_bits() {
        let sw = Statusword(0x0C80);
        assert!(sw.warning() && sw.target_reached() && sw.internal_limit_active());
        assert!(!Statusword(0x0237).target_reached());
    }

    /// A drive model: the CiA 402 transitions the walk relies on.
    fn drive(state: PowerState, last: Controlword, cw: Controlword) -> PowerState {
        use PowerState::*;
        match (state, cw.0) {
            (Fault, 0x80) if !last.fault_reset() => SwitchOnDisabled,
            (FaultReactionActive, _) => Fault,
            (NotReadyToSwitchOn, _) => SwitchOnDisabled,
            (SwitchOnDisabled, 0x06) => ReadyToSwitchOn,
            (ReadyToSwitchOn, 0x07) => SwitchedOn,
            (SwitchedOn, 0x0F) => OperationEnabled,
            (QuickStopActive, 0x00) => SwitchOnDisabled,
            (OperationEnabled, 0x02) => QuickStopActive,
            (s, _) => s,
        }
    }

    #[test]
    fn disable_command_walks_every_state_to_switch_on_disabled() {
        for (_, _, start) in STATES {
            let mut state = start;
            for _ in 0..3 {
                state = match (state, disable_command(state)) {
                    (
                        PowerState::OperationEnabled | PowerState::SwitchedOn,
                        Controlword::SHUTDOWN,
                    ) => PowerState::ReadyToSwitchOn,
                    (PowerState::Fault, Controlword::DISABLE_VOLTAGE) => PowerState::Fault,
                    (_, Controlword::DISABLE_VOLTAGE) => PowerState::SwitchOnDisabled,
                    (s, c) => panic!("{s:?}: {c:?}"),
                };
            }
            let end = if start == PowerState::Fault {
                PowerState::Fault
            } else {
                PowerState::SwitchOnDisabled
            };
            assert_eq!(state, end, "from {start:?}");
            assert!(!disable_command(state).fault_reset());
        }
    }

    #[test]
    fn next_command_walks_every_state_to_operation_enabled() {
        for (_, _, start) in STATES {
            for last in [Controlword::DISABLE_VOLTAGE, Controlword::FAULT_RESET] {
                let (mut state, mut last) = (start, last);
                let mut steps = 0;
                while state != PowerState::OperationEnabled {
                    let cw = next_command(state, last);
                    state = drive(state, last, cw);
                    last = cw;
                    steps += 1;
                    assert!(steps <= 6, "{start} stuck in {state}");
                }
                assert_eq!(next_command(state, last), Controlword::ENABLE_OPERATION);
            }
        }
    }

    #[test]
    fn fault_reset_is_a_rising_edge() {
        assert_eq!(
            next_command(PowerState::Fault, Controlword::ENABLE_OPERATION),
            Controlword::FAULT_RESET
        );
        assert_eq!(
            next_command(PowerState::Fault, Controlword::FAULT_RESET),
            Controlword::DISABLE_VOLTAGE
        );
    }

    #[test]
    fn quick_stop_commands() {
        assert_eq!(quick_stop(PowerState::OperationEnabled).0, 0x0002);
        assert_eq!(quick_stop(PowerState::QuickStopActive).0, 0x0002);
        assert_eq!(quick_stop(PowerState::Fault).0, 0x0000);
        assert_eq!(
            drive(
                PowerState::OperationEnabled,
                Controlword::ENABLE_OPERATION,
                quick_stop(PowerState::OperationEnabled)
            ),
            PowerState::QuickStopActive
        );
    }
}
