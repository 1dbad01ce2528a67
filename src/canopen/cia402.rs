//! The CiA 402 power state machine (CiA 402-2, 402 state machine), seen
//! from the master: the statusword decoded into the drive's state, and
//! the controlword that moves the drive toward what the daemon wants, one
//! transition at a time, each within a bounded number of cycles.
//!
//! [`PowerMachine`] is pure and counts control cycles; the loop gives it
//! each cycle's statusword ([`PowerMachine::observe`]) and sends the
//! controlword it then returns ([`PowerMachine::controlword`]). Torque
//! may be commanded only while [`PowerMachine::torque_allowed`]. Whatever
//! takes the drive out of Operation enabled unasked, a drive fault, a
//! statusword that is no state, or a transition that does not complete in
//! time, is reported once as a [`DriveFault`], and the machine turns to
//! its configured stop by itself: the caller latches the fault, it does
//! not have to steer the drive down.
//!
//! Fault reset is a rising edge of controlword bit 7 (a level held high
//! resets nothing more): the machine sends bit 7 clear in Fault, so that
//! the request's word with bit 7 set is an edge, and clears it again once
//! the drive has left Fault. A reset asked in Fault reaction active waits
//! (bit 7 clear) for Fault and then sends the edge. Either way the drive
//! has the transition time from the request to leave its fault, or the
//! machine reports it ([`DriveFault::ResetRefused`],
//! [`DriveFault::Stuck`]): a reset never leaves the drive stuck without
//! a word. So does a drive that stays in a fault while the daemon wants
//! it enabled.

#![warn(clippy::arithmetic_side_effects)]

/// The drive's state, from the statusword (CiA 402-2 table 30).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PowerState {
    /// Initialising; goes to Switch on disabled by itself.
    NotReadyToSwitchOn,
    /// Power stage off, may not be switched on.
    SwitchOnDisabled,
    /// Ready to switch on: power stage off.
    ReadyToSwitchOn,
    /// Switched on: power stage on, no torque.
    SwitchedOn,
    /// Operation enabled: the drive follows its target.
    OperationEnabled,
    /// Quick stop active: the drive brakes the motion.
    QuickStopActive,
    /// Fault reaction active: the drive reacts to a fault.
    FaultReactionActive,
    /// Fault: power stage off until a fault reset.
    Fault,
}

impl PowerState {
    /// The state `statusword` reports; `None` for a bit pattern that is
    /// none (a drive that does not follow CiA 402, or a broken frame).
    pub fn from_statusword(statusword: u16) -> Option<PowerState> {
        use PowerState::*;
        Some(match (statusword & 0x4F, statusword & 0x6F) {
            (0x00, _) => NotReadyToSwitchOn,
            (0x40, _) => SwitchOnDisabled,
            (0x0F, _) => FaultReactionActive,
            (0x08, _) => Fault,
            (_, 0x21) => ReadyToSwitchOn,
            (_, 0x23) => SwitchedOn,
            (_, 0x27) => OperationEnabled,
            (_, 0x07) => QuickStopActive,
            _ => return None,
        })
    }

    fn faulted(self) -> bool {
        matches!(self, PowerState::Fault | PowerState::FaultReactionActive)
    }
}

impl std::fmt::Display for PowerState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            PowerState::NotReadyToSwitchOn => "not ready to switch on",
            PowerState::SwitchOnDisabled => "switch on disabled",
            PowerState::ReadyToSwitchOn => "ready to switch on",
            PowerState::SwitchedOn => "switched on",
            PowerState::OperationEnabled => "operation enabled",
            PowerState::QuickStopActive => "quick stop active",
            PowerState::FaultReactionActive => "fault reaction active",
            PowerState::Fault => "fault",
        })
    }
}

/// Controlword commands (CiA 402-2 table 28; bits 0–3 and 7).
pub mod controlword {
    /// Shutdown: to Ready to switch on.
    pub const SHUTDOWN: u16 = 0x06;
    /// Switch on: Ready to switch on → Switched on.
    pub const SWITCH_ON: u16 = 0x07;
    /// Enable operation: Switched on → Operation enabled.
    pub const ENABLE_OPERATION: u16 = 0x0F;
    /// Disable operation: Operation enabled → Switched on (the same bits
    /// as Switch on).
    pub const DISABLE_OPERATION: u16 = 0x07;
    /// Disable voltage: to Switch on disabled.
    pub const DISABLE_VOLTAGE: u16 = 0x00;
    /// Quick stop: Operation enabled → Quick stop active; elsewhere to
    /// Switch on disabled.
    pub const QUICK_STOP: u16 = 0x02;
    /// Fault reset: its rising edge, Fault → Switch on disabled.
    pub const FAULT_RESET: u16 = 0x80;
}

/// How the drive is taken out of Operation enabled: on a fault, or at
/// the daemon's stop.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stop {
    /// Quick stop: the drive brakes by its own quick-stop option (0x605A)
    /// and, for codes 1–4, then disables.
    QuickStop,
    /// Disable operation: to Switched on, power stage on, no torque.
    DisableOperation,
    /// Shutdown: to Ready to switch on, power stage off.
    Shutdown,
    /// Disable voltage: to Switch on disabled, at once.
    DisableVoltage,
}

impl Stop {
    /// Whether the drive, in `state`, is where this stop leaves it.
    fn reached(self, state: PowerState) -> bool {
        use PowerState::*;
        state.faulted()
            || match self {
                Stop::QuickStop => matches!(state, QuickStopActive | SwitchOnDisabled),
                Stop::DisableOperation => !matches!(state, OperationEnabled | QuickStopActive),
                Stop::Shutdown => !matches!(state, OperationEnabled | QuickStopActive | SwitchedOn),
                Stop::DisableVoltage => matches!(state, SwitchOnDisabled | NotReadyToSwitchOn),
            }
    }

    /// The word that moves `state` toward the stop and never up.
    fn controlword(self, state: PowerState) -> u16 {
        use PowerState::*;
        use controlword::*;
        match (self, state) {
            (_, Fault | FaultReactionActive) => DISABLE_VOLTAGE,
            (Stop::QuickStop, _) | (_, QuickStopActive) => QUICK_STOP,
            (Stop::DisableOperation, OperationEnabled | SwitchedOn) => DISABLE_OPERATION,
            (Stop::DisableOperation | Stop::Shutdown, ReadyToSwitchOn) => SHUTDOWN,
            (Stop::Shutdown, OperationEnabled | SwitchedOn) => SHUTDOWN,
            _ => DISABLE_VOLTAGE,
        }
    }
}

impl std::fmt::Display for Stop {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Stop::QuickStop => "quick stop",
            Stop::DisableOperation => "disable operation",
            Stop::Shutdown => "shutdown",
            Stop::DisableVoltage => "disable voltage",
        })
    }
}

/// Why the master stops trusting the drive.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum DriveFault {
    /// The drive reports a fault (or its fault reaction).
    #[error("the drive reports {state} (statusword {statusword:#06x})")]
    Faulted {
        /// Fault or Fault reaction active.
        state: PowerState,
        /// Its statusword.
        statusword: u16,
    },
    /// The drive left Operation enabled without being asked to.
    #[error("the drive left operation enabled for {to} (statusword {statusword:#06x})")]
    Left {
        /// Where it went.
        to: PowerState,
        /// Its statusword.
        statusword: u16,
    },
    /// A statusword that is no CiA 402 state.
    #[error("statusword {0:#06x} is no CiA 402 state")]
    Undefined(u16),
    /// A transition did not complete in time.
    #[error("the drive stayed in {stuck_in} for {cycles} cycles on its way to {towards}")]
    Stuck {
        /// Where it stayed.
        stuck_in: PowerState,
        /// Where it was to go.
        towards: &'static str,
        /// How long.
        cycles: u32,
    },
    /// A fault reset was not taken within the transition time.
    #[error("the drive stayed in fault for {cycles} cycles after a fault reset")]
    ResetRefused {
        /// How long.
        cycles: u32,
    },
}

/// What the daemon wants of the drive.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Goal {
    Enabled,
    Stopped(Stop),
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Reset {
    Idle,
    /// Asked so many cycles ago: bit 7 clear while the drive is in Fault
    /// reaction active, then (once in Fault) set, held until the drive
    /// leaves Fault; `edge` once the word with bit 7 set went out.
    Asked {
        cycles: u32,
        edge: bool,
    },
}

/// The master's side of the power state machine. See the module doc.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PowerMachine {
    goal: Goal,
    reaction: Stop,
    state: Option<PowerState>,
    statusword: u16,
    /// Cycles since the state last changed.
    waited: u32,
    /// The most cycles one transition may take.
    limit: u32,
    reset: Reset,
    /// Whether Operation enabled was reached under the current goal.
    enabled: bool,
    /// Whether the drive's fault was reported (once, on the way in).
    in_fault: bool,
    /// Whether a stuck stop was reported (once per stop).
    stuck_reported: bool,
    last_controlword: u16,
}

impl PowerMachine {
    /// A machine that stops the drive (`Disable voltage`) until
    /// [`PowerMachine::enable`]; `limit_cycles` for each transition, and
    /// `reaction` to a fault.
    pub fn new(limit_cycles: u32, reaction: Stop) -> PowerMachine {
        PowerMachine {
            goal: Goal::Stopped(Stop::DisableVoltage),
            reaction,
            state: None,
            statusword: 0,
            waited: 0,
            limit: limit_cycles.max(1),
            reset: Reset::Idle,
            enabled: false,
            in_fault: false,
            stuck_reported: false,
            last_controlword: controlword::DISABLE_VOLTAGE,
        }
    }

    /// Walks the drive up to Operation enabled.
    pub fn enable(&mut self) {
        if self.goal != Goal::Enabled {
            (self.goal, self.enabled, self.waited) = (Goal::Enabled, false, 0);
        }
    }

    /// Takes the drive down with `stop`.
    pub fn stop(&mut self, stop: Stop) {
        if self.goal != Goal::Stopped(stop) {
            (self.goal, self.enabled, self.stuck_reported, self.waited) =
                (Goal::Stopped(stop), false, false, 0);
        }
    }

    /// Asks for a fault reset if the drive is in Fault or in Fault
    /// reaction active (a rising edge of bit 7, once it is in Fault);
    /// nothing otherwise.
    pub fn reset_fault(&mut self) {
        if self.state.is_some_and(PowerState::faulted) && self.reset == Reset::Idle {
            self.reset = Reset::Asked {
                cycles: 0,
                edge: false,
            };
        }
    }

    /// Whether torque may be commanded: the drive is in Operation enabled
    /// and the daemon wants it there.
    pub fn torque_allowed(&self) -> bool {
        self.goal == Goal::Enabled && self.state == Some(PowerState::OperationEnabled)
    }

    /// Takes this cycle's statusword (if one came): the drive's state,
    /// and a fault to latch, reported once; on a fault the machine is
    /// already turning to its reaction. Call once per cycle, before
    /// [`PowerMachine::controlword`].
    pub fn observe(&mut self, statusword: Option<u16>) -> Option<DriveFault> {
        let mut fault = None;
        if let Some(sw) = statusword {
            match PowerState::from_statusword(sw) {
                Some(s) => {
                    if self.state != Some(s) {
                        self.waited = 0;
                    }
                    (self.state, self.statusword) = (Some(s), sw);
                }
                None => fault = Some(DriveFault::Undefined(sw)),
            }
        }
        self.waited = self.waited.saturating_add(1);
        if fault.is_none()
            && let Some(s) = self.state
        {
            fault = self.check(s);
        }
        if let (Reset::Asked { cycles, .. }, Some(s)) = (self.reset, self.state)
            && cycles > self.limit
            && s.faulted()
        {
            self.reset = Reset::Idle;
            fault = fault.or(Some(if s == PowerState::Fault {
                DriveFault::ResetRefused { cycles }
            } else {
                DriveFault::Stuck {
                    stuck_in: s,
                    towards: "fault, for its fault reset",
                    cycles,
                }
            }));
        }
        if fault.is_some() && self.goal == Goal::Enabled {
            self.stop(self.reaction);
        }
        fault
    }

    /// The controlword to send this cycle, after
    /// [`PowerMachine::observe`] and any [`PowerMachine::enable`] or
    /// [`PowerMachine::stop`] the cycle decided.
    pub fn controlword(&mut self) -> u16 {
        let controlword = match (self.reset, self.state) {
            (Reset::Asked { cycles, edge }, Some(s)) if s.faulted() => {
                // The edge: in Fault (a drive reacting to its fault takes
                // none), after a word with bit 7 clear.
                let cycles = cycles.saturating_add(1);
                let edge = s == PowerState::Fault
                    && (edge || self.last_controlword & controlword::FAULT_RESET == 0);
                self.reset = Reset::Asked { cycles, edge };
                if edge {
                    controlword::FAULT_RESET
                } else {
                    controlword::DISABLE_VOLTAGE
                }
            }
            (Reset::Asked { .. }, _) => {
                // Out of Fault: bit 7 clear again, ready for a next edge.
                self.reset = Reset::Idle;
                controlword::DISABLE_VOLTAGE
            }
            (Reset::Idle, None) => controlword::DISABLE_VOLTAGE,
            (Reset::Idle, Some(s)) => match self.goal {
                Goal::Enabled => Self::upward(s),
                Goal::Stopped(stop) => stop.controlword(s),
            },
        };
        self.last_controlword = controlword;
        controlword
    }

    /// What this cycle's state says, given the goal: a fault, a drive
    /// gone out of Operation enabled, or a transition that takes too long.
    fn check(&mut self, s: PowerState) -> Option<DriveFault> {
        let sw = self.statusword;
        if s.faulted() {
            // Reported once per fault: on the way in. A drive that stays
            // in it while the daemon wants it enabled (after a reset the
            // drive did not take) did not reach Operation enabled in time;
            // while a reset is under way, its own time is what counts.
            let new = !self.in_fault;
            self.in_fault = true;
            let stuck =
                self.goal == Goal::Enabled && self.reset == Reset::Idle && self.waited > self.limit;
            return new
                .then_some(DriveFault::Faulted {
                    state: s,
                    statusword: sw,
                })
                .or(stuck.then_some(DriveFault::Stuck {
                    stuck_in: s,
                    towards: "operation enabled",
                    cycles: self.waited,
                }));
        }
        self.in_fault = false;
        match self.goal {
            Goal::Enabled if s == PowerState::OperationEnabled => {
                self.enabled = true;
                None
            }
            Goal::Enabled if self.enabled => Some(DriveFault::Left {
                to: s,
                statusword: sw,
            }),
            Goal::Enabled => (self.waited > self.limit).then_some(DriveFault::Stuck {
                stuck_in: s,
                towards: "operation enabled",
                cycles: self.waited,
            }),
            Goal::Stopped(stop) => {
                if stop.reached(s) {
                    self.stuck_reported = false;
                    return None;
                }
                let late = self.waited > self.limit && !self.stuck_reported;
                self.stuck_reported |= late;
                late.then_some(DriveFault::Stuck {
                    stuck_in: s,
                    towards: match stop {
                        Stop::QuickStop => "quick stop",
                        Stop::DisableOperation => "switched on",
                        Stop::Shutdown => "ready to switch on",
                        Stop::DisableVoltage => "switch on disabled",
                    },
                    cycles: self.waited,
                })
            }
        }
    }

    /// The word that walks `s` one transition up toward Operation enabled
    /// (CiA 402 transitions 2, 3, 4); a drive in Quick stop active or a
    /// fault is not taken up from there.
    fn upward(s: PowerState) -> u16 {
        use PowerState::*;
        use controlword::*;
        match s {
            NotReadyToSwitchOn | SwitchOnDisabled => SHUTDOWN,
            ReadyToSwitchOn => SWITCH_ON,
            SwitchedOn | OperationEnabled => ENABLE_OPERATION,
            QuickStopActive => QUICK_STOP,
            Fault | FaultReactionActive => DISABLE_VOLTAGE,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::PowerState::*;
    use super::*;
    use controlword::*;

    /// Statuswords a drive sends.
    fn sw(s: PowerState) -> u16 {
        crate::sim::cia402::statusword(s)
    }

    #[test]
    fn statuswords_decode_by_their_masks() {
        for s in [
            NotReadyToSwitchOn,
            SwitchOnDisabled,
            ReadyToSwitchOn,
            SwitchedOn,
            OperationEnabled,
            QuickStopActive,
            FaultReactionActive,
            Fault,
        ] {
            assert_eq!(PowerState::from_statusword(sw(s)), Some(s), "{s}");
            // Bits outside the masks (warning, remote, target reached,
            // following the command) change nothing.
            assert_eq!(PowerState::from_statusword(sw(s) | 0x1680), Some(s), "{s}");
        }
        assert_eq!(PowerState::from_statusword(0x0001), None);
        assert_eq!(PowerState::from_statusword(0x0061), None);
    }

    /// A drive that does what it is told (the simulated drive's
    /// transitions), `delay` cycles later.
    struct Drive {
        state: PowerState,
        pending: Option<(PowerState, u32)>,
        delay: u32,
        last: u16,
    }

    impl Drive {
        fn new(delay: u32) -> Drive {
            Drive {
                state: SwitchOnDisabled,
                pending: None,
                delay,
                last: 0,
            }
        }

        fn take(&mut self, cw: u16) {
            let edge = cw & 0x80 != 0 && self.last & 0x80 == 0;
            self.last = cw;
            if let Some(n) = crate::sim::cia402::next_state(self.state, cw, edge)
                && self.pending.is_none_or(|(p, _)| p != n)
            {
                self.pending = Some((n, self.delay));
            }
        }

        fn advance(&mut self) -> u16 {
            if let Some((n, left)) = self.pending {
                if left == 0 {
                    (self.state, self.pending) = (n, None);
                } else {
                    self.pending = Some((n, left.saturating_sub(1)));
                }
            }
            sw(self.state)
        }
    }

    /// One cycle of the machine alone.
    fn cycle(m: &mut PowerMachine, statusword: Option<u16>) -> (u16, Option<DriveFault>) {
        let fault = m.observe(statusword);
        (m.controlword(), fault)
    }

    /// Runs `cycles` of machine and drive; the controlwords sent and the
    /// faults reported.
    fn run(m: &mut PowerMachine, d: &mut Drive, cycles: usize) -> (Vec<u16>, Vec<DriveFault>) {
        let (mut words, mut faults) = (Vec::new(), Vec::new());
        for _ in 0..cycles {
            let (word, fault) = cycle(m, Some(d.advance()));
            d.take(word);
            words.push(word);
            faults.extend(fault);
        }
        (words, faults)
    }

    fn dedup(words: &[u16]) -> Vec<u16> {
        let mut w = words.to_vec();
        w.dedup();
        w
    }

    #[test]
    fn the_drive_is_walked_up_one_transition_at_a_time_and_torque_waits_for_it() {
        let mut m = PowerMachine::new(10, Stop::QuickStop);
        let mut d = Drive::new(3);
        // Stopped until asked.
        let (words, faults) = run(&mut m, &mut d, 5);
        assert!(words.iter().all(|&w| w == DISABLE_VOLTAGE) && faults.is_empty());
        assert!(!m.torque_allowed());
        m.enable();
        let mut allowed_at = None;
        let mut words = Vec::new();
        for k in 0..30 {
            let (word, fault) = cycle(&mut m, Some(d.advance()));
            d.take(word);
            words.push(word);
            assert_eq!(fault, None);
            if m.torque_allowed() && allowed_at.is_none() {
                allowed_at = Some(k);
            }
            // Never allowed outside Operation enabled.
            assert!(!m.torque_allowed() || d.state == OperationEnabled);
        }
        assert_eq!(dedup(&words), [SHUTDOWN, SWITCH_ON, ENABLE_OPERATION]);
        // Three transitions of 3 cycles' delay and the cycle each takes to
        // be seen.
        assert!(
            allowed_at.is_some_and(|k| (9..=13).contains(&k)),
            "{allowed_at:?}"
        );
    }

    #[test]
    fn a_stuck_transition_is_reported_once_and_the_drive_taken_down() {
        let mut m = PowerMachine::new(10, Stop::DisableVoltage);
        let mut d = Drive::new(1000);
        m.enable();
        let (words, faults) = run(&mut m, &mut d, 40);
        assert_eq!(
            faults,
            [DriveFault::Stuck {
                stuck_in: SwitchOnDisabled,
                towards: "operation enabled",
                cycles: 11
            }]
        );
        // The cycle that finds it sends the stop.
        assert_eq!(words[..10], [SHUTDOWN; 10]);
        assert!(words[10..].iter().all(|&w| w == DISABLE_VOLTAGE));
        assert!(!m.torque_allowed());
    }

    #[test]
    fn a_drive_that_leaves_operation_enabled_is_a_fault_and_is_quick_stopped() {
        let mut m = PowerMachine::new(10, Stop::QuickStop);
        let mut d = Drive::new(0);
        m.enable();
        run(&mut m, &mut d, 10);
        assert!(m.torque_allowed());
        // The drive drops to Switched on by itself.
        d.state = SwitchedOn;
        let (word, fault) = cycle(&mut m, Some(d.advance()));
        assert_eq!(
            fault,
            Some(DriveFault::Left {
                to: SwitchedOn,
                statusword: sw(SwitchedOn)
            })
        );
        assert_eq!(word, QUICK_STOP);
        assert!(!m.torque_allowed());
        // And is not walked up again by itself.
        d.take(word);
        let (words, faults) = run(&mut m, &mut d, 20);
        assert!(words.iter().all(|&w| w == QUICK_STOP), "{words:?}");
        assert!(faults.is_empty());
        assert_eq!(d.state, SwitchOnDisabled);
    }

    #[test]
    fn a_drive_fault_is_reset_by_a_rising_edge_of_bit_7_only_when_asked() {
        let mut m = PowerMachine::new(10, Stop::QuickStop);
        let mut d = Drive::new(2);
        m.enable();
        run(&mut m, &mut d, 20);
        assert!(m.torque_allowed());
        d.state = Fault;
        let (words, faults) = run(&mut m, &mut d, 20);
        assert_eq!(
            faults,
            [DriveFault::Faulted {
                state: Fault,
                statusword: sw(Fault)
            }]
        );
        // Bit 7 clear while faulted, nothing else asked.
        assert!(words.iter().all(|&w| w == DISABLE_VOLTAGE), "{words:?}");
        assert_eq!(d.state, Fault);
        m.reset_fault();
        let (words, faults) = run(&mut m, &mut d, 10);
        assert!(faults.is_empty(), "{faults:?}");
        // 0x80 held until the drive leaves Fault, then bit 7 clear again.
        assert_eq!(dedup(&words), [FAULT_RESET, DISABLE_VOLTAGE, QUICK_STOP]);
        assert_eq!(d.state, SwitchOnDisabled);
        // A new enable walks it up again.
        m.enable();
        run(&mut m, &mut d, 20);
        assert!(m.torque_allowed());
    }

    #[test]
    fn a_reset_after_a_word_with_bit_7_set_first_clears_it() {
        let mut m = PowerMachine::new(10, Stop::QuickStop);
        cycle(&mut m, Some(sw(Fault)));
        m.last_controlword = FAULT_RESET;
        m.reset_fault();
        assert_eq!(cycle(&mut m, Some(sw(Fault))).0, DISABLE_VOLTAGE);
        assert_eq!(cycle(&mut m, Some(sw(Fault))).0, FAULT_RESET);
    }

    #[test]
    fn a_reset_the_drive_refuses_is_reported() {
        let mut m = PowerMachine::new(5, Stop::QuickStop);
        cycle(&mut m, Some(sw(Fault)));
        m.reset_fault();
        let faults: Vec<_> = (0..10)
            .filter_map(|_| cycle(&mut m, Some(sw(Fault))).1)
            .collect();
        assert_eq!(faults, [DriveFault::ResetRefused { cycles: 6 }]);
        assert_eq!(cycle(&mut m, Some(sw(Fault))).0, DISABLE_VOLTAGE);
    }

    #[test]
    fn a_reset_in_fault_reaction_active_waits_for_fault_then_sends_the_edge() {
        // Operation enabled, then the drive's own fault reaction: the
        // fault is reported; a reset asked now sends bit 7 clear until
        // the drive is in Fault, then the edge, and the drive leaves it.
        let mut m = PowerMachine::new(10, Stop::QuickStop);
        let mut d = Drive::new(0);
        m.enable();
        run(&mut m, &mut d, 10);
        assert!(m.torque_allowed());
        let (_, fault) = cycle(&mut m, Some(sw(FaultReactionActive)));
        assert!(matches!(fault, Some(DriveFault::Faulted { .. })));
        m.reset_fault();
        let (words, faults) = (0..3)
            .map(|_| cycle(&mut m, Some(sw(FaultReactionActive))))
            .unzip::<_, _, Vec<_>, Vec<_>>();
        assert!(words.iter().all(|&w| w == DISABLE_VOLTAGE), "{words:?}");
        assert!(faults.iter().all(Option::is_none));
        d.state = Fault;
        m.enable();
        let (words, faults) = run(&mut m, &mut d, 20);
        assert!(faults.is_empty(), "{faults:?}");
        assert_eq!(
            dedup(&words)[..4],
            [FAULT_RESET, DISABLE_VOLTAGE, SHUTDOWN, SWITCH_ON],
            "{words:?}"
        );
        assert!(m.torque_allowed());
    }

    #[test]
    fn a_reset_that_does_not_get_the_drive_out_of_its_fault_in_time_is_a_fault() {
        // Held in Fault reaction active past the transition time: a fault.
        let mut m = PowerMachine::new(10, Stop::QuickStop);
        m.enable();
        cycle(&mut m, Some(sw(FaultReactionActive)));
        m.reset_fault();
        m.enable();
        let faults: Vec<_> = (0..3000)
            .filter_map(|_| cycle(&mut m, Some(sw(FaultReactionActive))).1)
            .collect();
        assert_eq!(
            faults[0],
            DriveFault::Stuck {
                stuck_in: FaultReactionActive,
                towards: "fault, for its fault reset",
                cycles: 11
            },
            "{faults:?}"
        );
        // In Fault after the reaction, the edge not taken: a fault too,
        // and a second reset is taken (and sends its edge again).
        let mut m = PowerMachine::new(10, Stop::QuickStop);
        m.enable();
        cycle(&mut m, Some(sw(FaultReactionActive)));
        m.reset_fault();
        m.enable();
        let mut words = Vec::new();
        let mut faults = Vec::new();
        for _ in 0..3000 {
            let (w, f) = cycle(&mut m, Some(sw(Fault)));
            words.push(w);
            faults.extend(f);
        }
        assert!(words.contains(&FAULT_RESET));
        assert!(
            matches!(faults[..], [DriveFault::ResetRefused { cycles: 11 }, ..]),
            "{faults:?}"
        );
        m.reset_fault();
        assert_eq!(cycle(&mut m, Some(sw(Fault))).0, FAULT_RESET);
        // No reset at all, the daemon wanting the drive up: a fault
        // within the transition time too.
        let mut m = PowerMachine::new(10, Stop::QuickStop);
        cycle(&mut m, Some(sw(Fault)));
        m.enable();
        let faults: Vec<_> = (0..30)
            .filter_map(|_| cycle(&mut m, Some(sw(Fault))).1)
            .collect();
        assert_eq!(
            faults,
            [DriveFault::Stuck {
                stuck_in: Fault,
                towards: "operation enabled",
                cycles: 11
            }]
        );
    }

    #[test]
    fn each_stop_takes_the_drive_down_and_never_up() {
        for (stop, rest) in [
            (Stop::QuickStop, SwitchOnDisabled),
            (Stop::DisableOperation, SwitchedOn),
            (Stop::Shutdown, ReadyToSwitchOn),
            (Stop::DisableVoltage, SwitchOnDisabled),
        ] {
            let mut m = PowerMachine::new(10, Stop::QuickStop);
            let mut d = Drive::new(1);
            m.enable();
            run(&mut m, &mut d, 20);
            assert!(m.torque_allowed());
            m.stop(stop);
            assert!(!m.torque_allowed(), "{stop}");
            let (_, faults) = run(&mut m, &mut d, 20);
            assert!(faults.is_empty(), "{stop}: {faults:?}");
            assert_eq!(d.state, rest, "{stop}");
        }
        // From below, a stop leaves the drive where it is or lower.
        let mut m = PowerMachine::new(10, Stop::QuickStop);
        let mut d = Drive::new(1);
        m.stop(Stop::DisableOperation);
        run(&mut m, &mut d, 10);
        assert_eq!(d.state, SwitchOnDisabled);
    }

    #[test]
    fn an_undefined_statusword_is_a_fault() {
        let mut m = PowerMachine::new(10, Stop::QuickStop);
        m.enable();
        let (word, fault) = cycle(&mut m, Some(0x0001));
        assert_eq!(fault, Some(DriveFault::Undefined(0x0001)));
        assert_eq!(word, DISABLE_VOLTAGE);
    }
}
