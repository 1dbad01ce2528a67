//! The independent safety monitor: a pure state machine between the
//! controller and the bus.
//!
//! It trusts nothing upstream. Each cycle it is shown the fresh samples
//! (if any), whether the cycle missed its deadline and what the bus
//! reported ([`Monitor::observe`]); then every torque the controller
//! proposes passes through [`Monitor::command`], which checks it against
//! the hard limits and the rate limit on its own and returns the torque to
//! send. Any breach latches a [`Fault`]: from then on only zero torque (or
//! a bounded ramp to zero) leaves, every cycle, while the loop keeps
//! running and reporting. A fault is cleared only by an explicit reset
//! request, and only when every input is healthy again; the daemon then
//! restarts the controller at rest at the measured position.
//!
//! No I/O, no clock (time is the cycle count), no allocation.

#![warn(clippy::arithmetic_side_effects)]

pub mod watch;

use crate::config::daemon::{FaultReaction, ForceAtReset, Safety};
use crate::wire::{DaemonState, EncoderSample, ForceSample};
use std::fmt;

/// What the bus reported this cycle.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BusFault {
    /// An error frame was received.
    ErrorFrame,
    /// The controller went error-passive.
    ErrorPassive,
    /// The controller went bus-off.
    BusOff,
    /// Sending failed: no buffer space (ENOBUFS).
    NoBuffers,
    /// A send or receive failed for good: the interface is down or gone,
    /// or the socket closed.
    Down,
}

impl fmt::Display for BusFault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            BusFault::ErrorFrame => "an error frame was received",
            BusFault::ErrorPassive => "the CAN controller is error-passive",
            BusFault::BusOff => "the CAN controller is bus-off",
            BusFault::NoBuffers => "no buffer space to send (ENOBUFS)",
            BusFault::Down => "the interface is down or gone",
        })
    }
}

/// Why the monitor latched a fault. Each has a code for the status frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Fault {
    /// The controller proposed NaN or ∞.
    TorqueNotFinite,
    /// The proposed torque is outside the hard limits [Nm].
    TorqueLimit(f64),
    /// The proposed torque changed faster than the limit [Nm/s].
    TorqueRate(f64),
    /// No fresh encoder sample for this many cycles.
    EncoderStale(u32),
    /// No fresh force sample for this many cycles.
    ForceStale(u32),
    /// No fresh sample of `input` for this long, by the kernel's receive
    /// times [s] (`safety.encoder_stale_s`, `force_stale_s`).
    StaleFor {
        /// Which input.
        input: InputKind,
        /// Since its last sample [s].
        age_s: f64,
    },
    /// The joint is outside its limits [rad].
    PositionLimit(f64),
    /// Consecutive encoder samples imply this speed [rad/s].
    VelocityLimit(f64),
    /// Consecutive speed estimates imply this acceleration [rad/s²].
    AccelerationLimit(f64),
    /// The drive's velocity and the one its positions imply disagree
    /// [rad/s]: (reported, from the positions).
    VelocityMismatch(f64, f64),
    /// The force is outside the sensor's range [Nm].
    ForceRange(f64),
    /// The force sensor reports these fault bits (`sensor.status_fault`;
    /// bit 0, saturation, by default).
    SensorStatus(u64),
    /// The force sensor's status lacks these required bits
    /// (`sensor.status_required`).
    SensorStatusMissing(u64),
    /// A watched status message (`drive.watch`, `sensor.watch`) says the
    /// device may not be given torque, or has stopped coming.
    Watch(watch::WatchFault),
    /// The drive reports these fault bits (`drive.status_fault`).
    DriveStatus(u64),
    /// The drive's status lacks these required bits
    /// (`drive.status_required`).
    DriveStatusMissing(u64),
    /// Deadlines missed in a row.
    DeadlineMisses(u32),
    /// The bus.
    Bus(BusFault),
    /// The controller refused a step (non-finite input or overflow).
    Controller,
    /// Latched at start by the start policy (`realtime.start`): the joint
    /// waits for a reset.
    Start(StartLatch),
    /// An input's frames were refused `safety.refused_max` times within
    /// `safety.refused_window_cycles`: a babbling, duplicated, replayed or
    /// broken source is not followed.
    InputInvalid {
        /// Its identifier.
        id: crate::wire::FrameId,
        /// Which input.
        input: InputKind,
        /// Why its last frame was refused.
        reason: Refusal,
    },
    /// The CiA 402 drive: its state machine, an emergency, its heartbeat.
    Drive(crate::canopen::drive::DriveError),
    /// Another joint of the arm faulted (`realtime.fault_scope = "arm"`):
    /// its index in the configuration.
    Arm(usize),
}

/// The daemon's inputs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InputKind {
    /// The encoder.
    Encoder,
    /// The force sensor.
    Force,
}

/// Why a frame was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Refusal {
    /// Wrong payload length.
    Length,
    /// A repeated or stale counter, or unmatched halves.
    Counter,
    /// A non-finite or out-of-range value.
    Value,
    /// A CRC that did not match.
    Crc,
    /// An answer to no request ([`crate::wire::WireError::Unasked`]).
    Unasked,
}

/// Why a tare request was not carried out for a joint.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum TareRefused {
    /// Its sensor has no `tare` frames.
    NoTareFrames,
    /// It is not faulted: it may apply torque.
    NotFaulted,
    /// Faulted, but its torque is still ramping down.
    TorqueOn,
    /// No fresh force sample (or a newer one waits unchecked for its
    /// cycle): the force the tare would zero is not known.
    ForceStale,
    /// |f| over `safety.tare_force_max`: a hand or a load may be on the
    /// sensor, and would become its zero.
    ForceActing {
        /// |f| [Nm].
        force_nm: f64,
        /// The bound [Nm].
        max_nm: f64,
    },
    /// A tare frame could not be sent.
    NotSent,
}

impl fmt::Display for TareRefused {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            TareRefused::NoTareFrames => {
                f.write_str("its sensor has no tare frames ([sensor.commands] tare)")
            }
            TareRefused::NotFaulted => f.write_str(
                "it is not faulted: a tare is taken only with the torque off, as a force on the sensor would become its zero",
            ),
            TareRefused::TorqueOn => f.write_str("its torque is still ramping to zero"),
            TareRefused::ForceStale => {
                f.write_str("no fresh force sample: the force it would zero is not known")
            }
            TareRefused::ForceActing { force_nm, max_nm } => write!(
                f,
                "hands off the sensor to tare: |f| = {force_nm} Nm > {max_nm} Nm (safety.tare_force_max)"
            ),
            TareRefused::NotSent => f.write_str("a tare frame could not be sent"),
        }
    }
}

/// The force rule of every tare (on request, after a reset, at the
/// start): a fresh force sample, `force_nm` (`None` when there is none
/// fresh), with |f| ≤ `max_nm` (`safety.tare_force_max`). A tare makes
/// whatever force acts the sensor's zero, so a hand on it would become
/// the zero and the joint push once the hand is gone: the bound is the
/// most such an error can be. A NaN force allows none.
pub fn tare_force(force_nm: Option<f64>, max_nm: f64) -> Result<(), TareRefused> {
    match force_nm {
        None => Err(TareRefused::ForceStale),
        Some(f) if f.abs() <= max_nm => Ok(()),
        Some(f) => Err(TareRefused::ForceActing {
            force_nm: f.abs(),
            max_nm,
        }),
    }
}

/// Why a joint came up latched ([`Fault::Start`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StartLatch {
    /// The previous run did not stop cleanly (crash, kill, watchdog
    /// abort, power loss, error exit).
    UncleanEnd,
    /// The previous run stopped with a fault latched: a restart does not
    /// clear it.
    FaultAtStop,
    /// There is no state directory to tell how the previous run ended.
    Unknown,
    /// `realtime.start = "always_reset"`: every start waits for a reset.
    Policy,
}

impl Fault {
    /// The fault code sent in the status frame (0 is "no fault").
    pub fn code(&self) -> u8 {
        match self {
            Fault::TorqueNotFinite => 1,
            Fault::TorqueLimit(_) => 2,
            Fault::TorqueRate(_) => 3,
            Fault::EncoderStale(_) => 4,
            Fault::ForceStale(_) => 5,
            Fault::StaleFor {
                input: InputKind::Encoder,
                ..
            } => 4,
            Fault::StaleFor {
                input: InputKind::Force,
                ..
            } => 5,
            Fault::PositionLimit(_) => 6,
            Fault::VelocityLimit(_) => 7,
            Fault::ForceRange(_) => 8,
            Fault::SensorStatus(_) => 9,
            Fault::DriveStatus(_) => 10,
            Fault::DeadlineMisses(_) => 11,
            Fault::Bus(_) => 12,
            Fault::Controller => 13,
            Fault::Start(_) => 14,
            Fault::InputInvalid { .. } => 15,
            Fault::AccelerationLimit(_) => 16,
            Fault::VelocityMismatch(..) => 17,
            Fault::Drive(_) => 18,
            Fault::DriveStatusMissing(_) => 19,
            Fault::Arm(_) => 20,
            Fault::SensorStatusMissing(_) => 21,
            Fault::Watch(_) => 22,
        }
    }

    /// What a status frame's fault code means, as docs/safety.md lists
    /// them, for a reader of the bus that has the code and not the fault
    /// (`tbac monitor`); `None` for 0 (no fault) and codes not in use.
    pub fn meaning(code: u8) -> Option<&'static str> {
        Some(match code {
            1 => "commanded torque not finite",
            2 => "commanded torque outside the hard limits",
            3 => "commanded torque changing faster than torque_rate_max",
            4 => "no fresh encoder sample",
            5 => "no fresh force sample",
            6 => "the joint outside its limits",
            7 => "a speed over velocity_max",
            8 => "the force outside the sensor's range",
            9 => "the force sensor's status: bits sensor.status_fault calls faults (saturation)",
            10 => "drive status bits that drive.status_fault calls faults",
            11 => "deadline_misses_max deadlines missed in a row",
            12 => "the bus: error frame, error-passive, bus-off, no buffers, down or gone",
            13 => "the controller refused a step",
            14 => "latched at start by the start policy",
            15 => "input invalid: its frames keep being refused",
            16 => "an acceleration over acceleration_max",
            17 => "the drive's velocity disagrees with its positions",
            18 => "the CiA 402 drive: its fault, an EMCY, its state or its heartbeat",
            19 => "the drive's status lacks a bit of drive.status_required",
            20 => "another joint of the arm faulted",
            21 => "the force sensor's status lacks a bit of sensor.status_required",
            22 => "a watched status message (drive.watch, sensor.watch) says no, or is silent",
            _ => return None,
        })
    }
}

impl fmt::Display for Fault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Fault::TorqueNotFinite => write!(f, "commanded torque is not finite"),
            Fault::TorqueLimit(t) => write!(f, "commanded torque {t} Nm outside the hard limits"),
            Fault::TorqueRate(r) => {
                write!(f, "commanded torque changes at {r} Nm/s, over the limit")
            }
            Fault::EncoderStale(u32::MAX) => write!(f, "no encoder sample yet"),
            Fault::ForceStale(u32::MAX) => write!(f, "no force sample yet"),
            Fault::EncoderStale(n) => write!(f, "no fresh encoder sample for {n} cycles"),
            Fault::ForceStale(n) => write!(f, "no fresh force sample for {n} cycles"),
            Fault::StaleFor { input, age_s } => write!(
                f,
                "no fresh {} sample for {age_s} s",
                match input {
                    InputKind::Encoder => "encoder",
                    InputKind::Force => "force",
                }
            ),
            Fault::PositionLimit(q) => write!(f, "joint at {q} rad, outside its limits"),
            Fault::VelocityLimit(v) => write!(f, "encoder jump implies {v} rad/s, over the limit"),
            Fault::AccelerationLimit(a) => {
                write!(f, "encoder samples imply {a} rad/s^2, over the limit")
            }
            Fault::VelocityMismatch(reported, implied) => write!(
                f,
                "the drive says {reported} rad/s, its positions {implied} rad/s"
            ),
            Fault::ForceRange(x) => write!(f, "force {x} Nm outside the sensor's range"),
            Fault::SensorStatus(1) => write!(f, "the force sensor reports saturation"),
            Fault::SensorStatus(b) => write!(f, "the force sensor reports status bits {b:#x}"),
            Fault::SensorStatusMissing(b) => {
                write!(
                    f,
                    "the force sensor's status lacks the required bits {b:#x}"
                )
            }
            Fault::Watch(w) => write!(f, "{w}"),
            Fault::DriveStatus(b) => write!(f, "the drive reports status bits {b:#x}"),
            Fault::DriveStatusMissing(b) => {
                write!(f, "the drive's status lacks the required bits {b:#x}")
            }
            Fault::Drive(e) => write!(f, "drive: {e}"),
            Fault::Arm(i) => write!(f, "another joint of the arm faulted: joint[{i}]"),
            Fault::DeadlineMisses(n) => write!(f, "{n} deadline misses in a row"),
            Fault::Bus(b) => write!(f, "bus: {b}"),
            Fault::Controller => write!(f, "the controller refused the inputs"),
            Fault::InputInvalid { id, input, reason } => write!(
                f,
                "input invalid: {id} ({}): its frames keep being refused (the last: {})",
                match input {
                    InputKind::Encoder => "encoder",
                    InputKind::Force => "force",
                },
                match reason {
                    Refusal::Length => "wrong length",
                    Refusal::Counter => "repeated or stale counter",
                    Refusal::Value => "non-finite or out-of-range value",
                    Refusal::Crc => "CRC mismatch",
                    Refusal::Unasked =>
                        "more answers than requests: another node on its id, or the device also sends it unasked",
                }
            ),
            Fault::Start(why) => write!(
                f,
                "restarted: {}",
                match why {
                    StartLatch::UncleanEnd => "the previous run did not stop cleanly",
                    StartLatch::FaultAtStop => "the previous run stopped with a fault latched",
                    StartLatch::Unknown => "no state directory tells how the previous run ended",
                    StartLatch::Policy => "every start waits for a reset (realtime.start)",
                }
            ),
        }
    }
}

/// What the monitor lets out this cycle.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Command {
    /// Torque to send [Nm].
    pub torque_nm: f64,
    /// Drive enable bit.
    pub enable: bool,
}

/// Why a reset request was refused.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ResetRefused {
    /// Nothing to reset.
    NotFaulted,
    /// Another joint of the arm (its index) cannot be reset yet, and the
    /// arm is reset as one (`realtime.fault_scope = "arm"`).
    Arm(usize),
    /// An input is still unhealthy.
    Unhealthy(Fault),
    /// Its fault (the arm's, `realtime.fault_scope = "arm"`) latched in
    /// this very cycle: it goes out once, zero torque and its code in the
    /// status frame, before a reset can clear it.
    JustLatched,
    /// A force acts on the sensor (`safety.reset_with_force = "refuse"`).
    ForceActing {
        /// |f| [Nm].
        force_nm: f64,
        /// `safety.reset_force_max` [Nm].
        max_nm: f64,
    },
}

impl fmt::Display for ResetRefused {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ResetRefused::NotFaulted => write!(f, "no fault to reset"),
            ResetRefused::Arm(i) => write!(
                f,
                "joint[{i}] cannot be reset yet, and the arm is reset as one"
            ),
            ResetRefused::Unhealthy(fault) => write!(f, "an input is still bad: {fault}"),
            ResetRefused::JustLatched => write!(
                f,
                "the arm's fault reached it only in this cycle: it is sent once before a reset clears it"
            ),
            ResetRefused::ForceActing { force_nm, max_nm } => write!(
                f,
                "hands off the sensor to reset: |f| = {force_nm} Nm > {max_nm} Nm"
            ),
        }
    }
}

/// What the bits of a drive's status mean (`drive.status_fault`,
/// `status_warning`, `status_required`): the same for every profile, a
/// streaming drive's status signal as a CiA 402 statusword.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StatusMasks {
    /// Any of these set is a fault.
    pub fault: u64,
    /// These are warnings: logged when they rise, counted, not fatal.
    pub warning: u64,
    /// All of these must be set while the drive may be given torque (a
    /// CiA 402 drive in Operation enabled; a streaming drive always), or
    /// the sample is not valid: e.g. CST's "drive follows the command
    /// value" (statusword bit 12).
    pub required: u64,
}

/// What is wrong with a status, by its [`StatusMasks`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StatusProblem {
    /// These fault bits are set.
    Fault(u64),
    /// These required bits are clear.
    Missing(u64),
}

impl StatusMasks {
    /// What is wrong with `status`, if anything; `ready` says whether the
    /// device may be given torque (the required bits count only then).
    pub fn problem(&self, status: u64, ready: bool) -> Option<StatusProblem> {
        let missing = if ready { self.required & !status } else { 0 };
        if status & self.fault != 0 {
            Some(StatusProblem::Fault(status & self.fault))
        } else if missing != 0 {
            Some(StatusProblem::Missing(missing))
        } else {
            None
        }
    }
}

/// The monitor's state.
#[derive(Clone, Debug, PartialEq)]
pub struct Monitor {
    limits: Safety,
    period_s: f64,
    state: DaemonState,
    fault: Option<Fault>,
    /// Cycles since the last fresh sample; `None` before the first.
    encoder_age: Option<u32>,
    force_age: Option<u32>,
    last_position: Option<f64>,
    misses: u32,
    /// The torque last let out [Nm], for the rate check and the ramp.
    last_torque: f64,
    /// Zero-torque (or ramp) cycles sent since the fault.
    fault_cycles: u32,
    /// Torque at the moment of the fault, where a ramp starts [Nm].
    ramp_from: f64,
    /// The worst current input problem, even when no fault is latched.
    unhealthy: Option<Fault>,
    /// The last force sample [Nm] and its status bits.
    last_force: Option<f64>,
    last_force_status: u64,
    /// The last encoder sample's drive status bits.
    last_drive_status: u64,
    /// Its warning bits.
    drive_warnings: u64,
    /// The warning bits of the sensor's last status.
    sensor_warnings: u64,
    /// Samples waiting for their cycle ([`Monitor::hold`]).
    held: [bool; 2],
    /// A newer force sample than the last checked one waits for its cycle
    /// (held at the last [`Monitor::observe`]): the force now is not the
    /// one the monitor knows, and no tare is weighed by the older one.
    force_held: bool,
    /// The speed the last two encoder samples implied [rad/s].
    last_speed: Option<f64>,
    /// Whether the drive may be given torque (a CiA 402 drive in
    /// Operation enabled; a streaming drive always): Starting waits for it.
    drive_ready: bool,
}

impl Monitor {
    /// A monitor for one joint at period `period_s` [s], in state Starting.
    pub fn new(limits: Safety, period_s: f64) -> Monitor {
        Monitor {
            limits,
            period_s,
            state: DaemonState::Starting,
            fault: None,
            encoder_age: None,
            force_age: None,
            last_position: None,
            misses: 0,
            last_torque: 0.0,
            fault_cycles: 0,
            ramp_from: 0.0,
            unhealthy: None,
            last_force: None,
            last_force_status: 0,
            last_drive_status: 0,
            drive_warnings: 0,
            sensor_warnings: 0,
            held: [false; 2],
            force_held: false,
            last_speed: None,
            drive_ready: true,
        }
    }

    /// Takes `new` limits if none is looser than the ones it checks (a
    /// live reload tightens only); else keeps its own and names the first
    /// looser key.
    pub fn tighten(&mut self, new: Safety) -> Result<(), &'static str> {
        match self.limits.loosened_by(&new).next() {
            Some(key) => Err(key),
            None => {
                self.limits = new;
                Ok(())
            }
        }
    }

    /// Says whether the drive may be given torque, before
    /// [`Monitor::observe`]: Starting goes to Running only once it may.
    pub fn set_drive_ready(&mut self, ready: bool) {
        self.drive_ready = ready;
    }

    /// Whether Starting would go to Running if the drive were ready: the
    /// inputs are fresh and healthy, and no force acts (the cue for a
    /// drive's power-up).
    pub fn may_start(&self) -> bool {
        self.state == DaemonState::Starting
            && self.unhealthy.is_none()
            && self.fresh()
            && self.hands_off().is_ok()
    }

    /// Starting (inputs not yet fresh), Running, Fault or Stopped.
    pub fn state(&self) -> DaemonState {
        self.state
    }

    /// The limits it checks.
    pub fn limits(&self) -> &Safety {
        &self.limits
    }

    /// The warning bits of the drive's last status (`drive.status_warning`).
    pub fn drive_warnings(&self) -> u64 {
        self.drive_warnings
    }

    /// The warning bits of the sensor's last status
    /// (`sensor.status_warning`).
    pub fn sensor_warnings(&self) -> u64 {
        self.sensor_warnings
    }

    /// Samples of the encoder and the force sensor that arrived and wait
    /// for the cycle that uses them (half of a request's answers): at the
    /// next [`Self::observe`] their inputs are not stale, though they are
    /// not yet checked.
    pub fn hold(&mut self, encoder: bool, force: bool) {
        self.held = [encoder, force];
    }

    /// The latched fault, if any.
    pub fn fault(&self) -> Option<Fault> {
        self.fault
    }

    /// Whether the controller may step this cycle: only while Running.
    pub fn may_step(&self) -> bool {
        self.state == DaemonState::Running
    }

    /// Checks this cycle's inputs: the samples that arrived fresh (already
    /// decoded and counter-checked by the wire layer), the encoder's with
    /// the time since the previous one the daemon accepted, as the
    /// kernel's receive times tell [s] (`None` where the bus has no
    /// times), whether the cycle missed its deadline, what the bus
    /// reported and whether an input is not followed any more. Latches a
    /// fault on any breach; moves Starting to Running once both inputs
    /// are fresh (and, with `reset_with_force = "refuse"`, no force acts).
    ///
    /// The speed between two encoder samples is taken over the real time
    /// between them, never less than one period, and never over a gap a
    /// counter claims: a frame sent right after a live one with a jump
    /// and a counter far ahead is a jump in one period. Without times,
    /// over the cycles between them. (The daemon bounds the kernel's
    /// CLOCK_REALTIME times by the cycles that passed before they get
    /// here: a wall clock step cannot make a jump look slow.)
    pub fn observe(
        &mut self,
        encoder: Option<(&EncoderSample, Option<f64>)>,
        force: Option<&ForceSample>,
        deadline_missed: bool,
        bus: Option<BusFault>,
        input: Option<Fault>,
    ) {
        let l = &self.limits;
        let mut problem = None;
        let mut note = |f: Fault| {
            problem.get_or_insert(f);
        };

        // Cycles since the previous encoder sample, for the jump check.
        let gap = self.encoder_age.map(|a| a.saturating_add(1));
        if let Some((e, since_s)) = encoder {
            let q = e.position_rad;
            if !(l.position_min..=l.position_max).contains(&q) {
                note(Fault::PositionLimit(q));
            }
            let mut speed = None;
            if let (Some(q0), Some(gap)) = (self.last_position, gap) {
                let dt = since_s.map_or(f64::from(gap) * self.period_s, |t| t.max(self.period_s));
                let v = (q - q0) / dt;
                if v.abs() > l.velocity_max {
                    note(Fault::VelocityLimit(v));
                }
                if let (Some(a_max), Some(v0)) = (l.acceleration_max, self.last_speed) {
                    let a = (v - v0) / dt;
                    if a.abs() > a_max {
                        note(Fault::AccelerationLimit(a));
                    }
                }
                if let (Some(bound), Some(reported)) = (l.velocity_agreement, e.velocity_rad_s)
                    && (reported - v).abs() > bound
                {
                    note(Fault::VelocityMismatch(reported, v));
                }
                speed = Some(v);
            }
            self.last_speed = speed;
            if let Some(v) = e.velocity_rad_s
                && v.abs() > l.velocity_max
            {
                note(Fault::VelocityLimit(v));
            }
            self.last_position = Some(q);
            self.last_drive_status = e.status;
            self.drive_warnings = e.status & l.drive_status.warning;
        } else if let Some(q) = self.last_position {
            // No fresh sample: the last one's state stands until a new
            // one says otherwise (a reset in between is refused for it).
            if !(l.position_min..=l.position_max).contains(&q) {
                note(Fault::PositionLimit(q));
            }
        }
        if self.last_position.is_some()
            && let Some(p) = l
                .drive_status
                .problem(self.last_drive_status, self.drive_ready)
        {
            note(match p {
                StatusProblem::Fault(b) => Fault::DriveStatus(b),
                StatusProblem::Missing(b) => Fault::DriveStatusMissing(b),
            });
        }
        if let Some(f) = force {
            self.last_force = Some(f.force_nm);
            self.last_force_status = f.status;
            self.sensor_warnings = f.status & l.sensor_status.warning;
        }
        // The fresh sample's state, or the last one's until a new one.
        if let Some(f_nm) = self.last_force {
            if f_nm.is_nan() || f_nm.abs() > l.force_max {
                note(Fault::ForceRange(f_nm));
            }
            if let Some(p) = l.sensor_status.problem(self.last_force_status, true) {
                note(match p {
                    StatusProblem::Fault(b) => Fault::SensorStatus(b),
                    StatusProblem::Missing(b) => Fault::SensorStatusMissing(b),
                });
            }
        }
        let age = |fresh: bool, age: Option<u32>| {
            if fresh {
                Some(0)
            } else {
                age.map(|a| a.saturating_add(1))
            }
        };
        let held = std::mem::take(&mut self.held);
        self.force_held = held[1] && force.is_none();
        self.encoder_age = age(encoder.is_some() || held[0], self.encoder_age);
        self.force_age = age(force.is_some() || held[1], self.force_age);
        if let Some(a) = self.encoder_age
            && a > l.encoder_stale_cycles
        {
            note(Fault::EncoderStale(a));
        }
        if let Some(a) = self.force_age
            && a > l.force_stale_cycles
        {
            note(Fault::ForceStale(a));
        }
        self.misses = if deadline_missed {
            self.misses.saturating_add(1)
        } else {
            0
        };
        if self.misses >= l.deadline_misses_max {
            note(Fault::DeadlineMisses(self.misses));
        }
        if let Some(b) = bus {
            note(Fault::Bus(b));
        }
        if let Some(f) = input {
            note(f);
        }
        self.unhealthy = problem;

        match (self.state, problem) {
            (DaemonState::Running, Some(f)) => self.latch(f),
            // Starting waits for both inputs: staleness is not yet a
            // fault, anything else is.
            (DaemonState::Starting, Some(f))
                if !matches!(
                    f,
                    Fault::EncoderStale(_) | Fault::ForceStale(_) | Fault::StaleFor { .. }
                ) =>
            {
                self.latch(f)
            }
            // Not on samples held unchecked for their cycle: the force
            // that would hold the start back may be in them.
            (DaemonState::Starting, None)
                if self.drive_ready
                    && self.fresh()
                    && self.hands_off().is_ok()
                    && !held.contains(&true) =>
            {
                self.state = DaemonState::Running
            }
            _ => {}
        }
    }

    /// Whether the force lets a start or a reset enable the joint: always
    /// with a soft start; with `refuse`, only while |f| is within the
    /// bound.
    fn hands_off(&self) -> Result<(), ResetRefused> {
        match (self.limits.force_at_reset, self.last_force) {
            (ForceAtReset::Refuse(max_nm), Some(f)) if f.abs() <= max_nm => Ok(()),
            // (A NaN force is no hands-off either.)
            (ForceAtReset::Refuse(max_nm), Some(f)) => Err(ResetRefused::ForceActing {
                force_nm: f.abs(),
                max_nm,
            }),
            _ => Ok(()),
        }
    }

    /// Whether both inputs are fresh within their staleness limits.
    fn fresh(&self) -> bool {
        self.encoder_age
            .is_some_and(|a| a <= self.limits.encoder_stale_cycles)
            && self
                .force_age
                .is_some_and(|a| a <= self.limits.force_stale_cycles)
    }

    /// Latches `fault` (the first one stays) and starts the reaction.
    pub fn latch(&mut self, fault: Fault) {
        if self.state == DaemonState::Fault || self.state == DaemonState::Stopped {
            return;
        }
        self.state = DaemonState::Fault;
        self.fault = Some(fault);
        self.fault_cycles = 0;
        self.ramp_from = self.last_torque;
    }

    /// Passes the controller's proposed torque (or `None` when it did not
    /// step) through the checks and returns what to send. While not
    /// Running, the proposal is ignored.
    pub fn command(&mut self, proposed: Option<f64>) -> Command {
        let l = &self.limits;
        if self.state == DaemonState::Running {
            match proposed {
                None => self.latch(Fault::Controller),
                Some(t) if !t.is_finite() => self.latch(Fault::TorqueNotFinite),
                Some(t) if t < l.torque_min || t > l.torque_max => {
                    self.latch(Fault::TorqueLimit(t))
                }
                Some(t) => {
                    let rate = (t - self.last_torque) / self.period_s;
                    if rate.abs() > l.torque_rate_max {
                        self.latch(Fault::TorqueRate(rate));
                    } else {
                        self.last_torque = t;
                        return Command {
                            torque_nm: t,
                            enable: true,
                        };
                    }
                }
            }
        }
        let out = match (self.state, self.limits.fault_reaction) {
            (DaemonState::Fault, FaultReaction::Ramp(ramp_s)) => {
                // Linear to zero over ramp_s, never above the hard limits.
                // The cycle count is taken in f64 (no overflow at 2^32
                // cycles latched), and once the ramp is at zero its start
                // is forgotten: zero for ever, whatever the count does.
                let cycles = (ramp_s / self.period_s).ceil().max(1.0);
                let left = (1.0 - (f64::from(self.fault_cycles) + 1.0) / cycles).max(0.0);
                if left == 0.0 {
                    self.ramp_from = 0.0;
                }
                let t =
                    (self.ramp_from * left).clamp(self.limits.torque_min, self.limits.torque_max);
                Command {
                    torque_nm: t,
                    enable: t != 0.0,
                }
            }
            _ => Command {
                torque_nm: 0.0,
                enable: false,
            },
        };
        if self.state == DaemonState::Fault {
            self.fault_cycles = self.fault_cycles.saturating_add(1);
        }
        self.last_torque = out.torque_nm;
        out
    }

    /// Clears the fault if every input is healthy now ([`Self::may_reset`]).
    /// The monitor goes back to Starting; the caller must restart the
    /// controller at rest at the measured position (bumpless: τ starts at
    /// 0).
    pub fn reset(&mut self) -> Result<(), ResetRefused> {
        self.may_reset()?;
        self.state = DaemonState::Starting;
        self.fault = None;
        self.misses = 0;
        self.last_torque = 0.0;
        Ok(())
    }

    /// Whether [`Self::reset`] would clear the fault now, and why not.
    pub fn may_reset(&self) -> Result<(), ResetRefused> {
        if self.state != DaemonState::Fault {
            return Err(ResetRefused::NotFaulted);
        }
        if let Some(f) = self.unhealthy {
            return Err(ResetRefused::Unhealthy(f));
        }
        if !self.fresh() {
            let stale = if self
                .encoder_age
                .is_none_or(|a| a > self.limits.encoder_stale_cycles)
            {
                Fault::EncoderStale(self.encoder_age.unwrap_or(u32::MAX))
            } else {
                Fault::ForceStale(self.force_age.unwrap_or(u32::MAX))
            };
            return Err(ResetRefused::Unhealthy(stale));
        }
        self.hands_off()
    }

    /// Whether the sensor may be tared on request: only with the joint
    /// faulted and its torque at zero, and only while the force allows it
    /// ([`Self::tare_force`]).
    pub fn may_tare(&self) -> Result<(), TareRefused> {
        if self.state != DaemonState::Fault {
            return Err(TareRefused::NotFaulted);
        }
        if self.last_torque != 0.0 {
            return Err(TareRefused::TorqueOn);
        }
        self.tare_force()
    }

    /// Whether the force allows a tare, on request or after an accepted
    /// reset: [`tare_force`] on the last force sample if it is fresh and
    /// no newer one waits unchecked for its cycle ([`Self::hold`]: a hand
    /// may have come in it).
    pub fn tare_force(&self) -> Result<(), TareRefused> {
        let fresh = !self.force_held
            && self
                .force_age
                .is_some_and(|a| a <= self.limits.force_stale_cycles);
        tare_force(
            self.last_force.filter(|_| fresh),
            self.limits.tare_force_max,
        )
    }

    /// Shutdown: zero torque from now on, whatever happens.
    pub fn stop(&mut self) {
        self.state = DaemonState::Stopped;
        self.last_torque = 0.0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const T: f64 = 0.001;

    #[test]
    fn every_code_a_fault_sends_has_a_meaning() {
        use crate::canopen::drive::DriveError;
        let id = crate::wire::FrameId::standard(0x110);
        let faults = [
            Fault::TorqueNotFinite,
            Fault::TorqueLimit(9.0),
            Fault::TorqueRate(1e5),
            Fault::EncoderStale(3),
            Fault::ForceStale(3),
            Fault::StaleFor {
                input: InputKind::Force,
                age_s: 0.1,
            },
            Fault::PositionLimit(3.0),
            Fault::VelocityLimit(9.0),
            Fault::AccelerationLimit(1e4),
            Fault::VelocityMismatch(1.0, 2.0),
            Fault::ForceRange(50.0),
            Fault::SensorStatus(1),
            Fault::SensorStatusMissing(1),
            Fault::Watch(watch::WatchFault {
                message: "Heartbeat",
                signal: "",
                raw: 0,
                why: watch::WatchWhy::Silent(3),
            }),
            Fault::DriveStatus(1),
            Fault::DriveStatusMissing(2),
            Fault::DeadlineMisses(3),
            Fault::Bus(BusFault::BusOff),
            Fault::Controller,
            Fault::Start(StartLatch::Policy),
            Fault::InputInvalid {
                id,
                input: InputKind::Encoder,
                reason: Refusal::Crc,
            },
            Fault::Drive(DriveError::HeartbeatLost(3)),
            Fault::Arm(1),
        ];
        let mut codes: Vec<u8> = faults.iter().map(Fault::code).collect();
        codes.sort_unstable();
        codes.dedup();
        assert_eq!(codes, (1..=22).collect::<Vec<u8>>());
        assert!(codes.iter().all(|&c| Fault::meaning(c).is_some()));
        assert_eq!(Fault::meaning(0), None);
        assert_eq!(Fault::meaning(23), None);
    }

    fn limits(reaction: FaultReaction) -> Safety {
        Safety {
            torque_min: -8.0,
            torque_max: 8.0,
            torque_rate_max: 3000.0,
            position_min: -2.0,
            position_max: 2.0,
            velocity_max: 4.0,
            force_max: 40.0,
            encoder_stale_cycles: 3,
            force_stale_cycles: 3,
            deadline_misses_max: 3,
            fault_reaction: reaction,
            zero_repeat_cycles: 10,
            force_at_reset: ForceAtReset::Refuse(0.5),
            tare_force_max: 0.5,
            refused_max: 2,
            refused_window_cycles: 1000,
            encoder_stale_s: None,
            force_stale_s: None,
            acceleration_max: None,
            velocity_agreement: None,
            drive_status: StatusMasks {
                fault: u64::MAX,
                warning: 0,
                required: 0,
            },
            sensor_status: StatusMasks {
                fault: 1,
                warning: 0,
                required: 0,
            },
        }
    }

    fn enc(q: f64) -> EncoderSample {
        EncoderSample {
            position_rad: q,
            velocity_rad_s: None,
            status: 0,
            counter: None,
        }
    }

    fn force(f: f64) -> ForceSample {
        ForceSample {
            force_nm: f,
            status: 0,
            counter: None,
        }
    }

    /// A monitor that has seen healthy inputs and is Running.
    fn running() -> Monitor {
        let mut m = Monitor::new(limits(FaultReaction::Zero), T);
        assert_eq!(m.command(Some(1.0)).torque_nm, 0.0, "zero while starting");
        m.observe(
            Some((&enc(0.0), None)),
            Some(&force(0.0)),
            false,
            None,
            None,
        );
        assert_eq!(m.state(), DaemonState::Running);
        m
    }

    fn healthy_cycle(m: &mut Monitor, q: f64) {
        m.observe(Some((&enc(q), None)), Some(&force(0.0)), false, None, None);
    }

    fn assert_fault(m: &mut Monitor, code: u8) {
        assert_eq!(m.state(), DaemonState::Fault, "{:?}", m.fault());
        assert_eq!(m.fault().map(|f| f.code()), Some(code), "{:?}", m.fault());
        for _ in 0..20 {
            let c = m.command(Some(5.0));
            assert_eq!((c.torque_nm, c.enable), (0.0, false));
        }
    }

    #[test]
    fn healthy_commands_pass() {
        let mut m = running();
        let c = m.command(Some(2.0));
        assert_eq!((c.torque_nm, c.enable), (2.0, true));
        healthy_cycle(&mut m, 0.001);
        assert_eq!(m.command(Some(-0.5)).torque_nm, -0.5);
    }

    #[test]
    fn each_torque_fault() {
        let mut m = running();
        m.command(Some(f64::NAN));
        assert_fault(&mut m, 1);
        let mut m = running();
        m.command(Some(8.5));
        assert_fault(&mut m, 2);
        let mut m = running();
        m.command(Some(2.0));
        healthy_cycle(&mut m, 0.0);
        m.command(Some(6.0)); // 4 Nm in 1 ms = 4000 Nm/s
        assert_fault(&mut m, 3);
        let mut m = running();
        m.command(None);
        assert_fault(&mut m, 13);
    }

    #[test]
    fn each_input_fault() {
        let mut m = running();
        for _ in 0..4 {
            m.observe(None, Some(&force(0.0)), false, None, None);
        }
        assert_fault(&mut m, 4);
        let mut m = running();
        for _ in 0..3 {
            m.observe(Some((&enc(0.0), None)), None, false, None, None);
        }
        assert_eq!(m.state(), DaemonState::Running, "3 cycles is still fresh");
        m.observe(Some((&enc(0.0), None)), None, false, None, None);
        assert_fault(&mut m, 5);

        let mut m = running();
        healthy_cycle(&mut m, 2.5);
        assert_fault(&mut m, 6);
        let mut m = running();
        healthy_cycle(&mut m, 0.005); // 5 rad/s over one cycle
        assert_fault(&mut m, 7);
        let mut m = running();
        m.observe(None, Some(&force(0.0)), false, None, None);
        healthy_cycle(&mut m, 0.007); // 3.5 rad/s over the two-cycle gap
        assert_eq!(m.state(), DaemonState::Running);
        let mut m = running();
        // 7 mm in one cycle, but 2 ms by the kernel's clock: 3.5 rad/s.
        m.observe(
            Some((&enc(0.007), Some(0.002))),
            Some(&force(0.0)),
            false,
            None,
            None,
        );
        assert_eq!(m.state(), DaemonState::Running);
        // 7 mm 0.1 ms after the previous sample: taken over one period,
        // 7 rad/s, whatever a counter may claim.
        let mut m = running();
        m.observe(
            Some((&enc(0.007), Some(0.0001))),
            Some(&force(0.0)),
            false,
            None,
            None,
        );
        assert_fault(&mut m, 7);
        let mut m = running();
        let mut e = enc(0.0);
        e.velocity_rad_s = Some(-4.5);
        m.observe(Some((&e, None)), Some(&force(0.0)), false, None, None);
        assert_fault(&mut m, 7);
        let mut m = running();
        e = enc(0.0);
        e.status = 0x4;
        m.observe(Some((&e, None)), Some(&force(0.0)), false, None, None);
        assert_fault(&mut m, 10);

        let mut m = running();
        m.observe(
            Some((&enc(0.0), None)),
            Some(&force(41.0)),
            false,
            None,
            None,
        );
        assert_fault(&mut m, 8);
        let mut m = running();
        let mut f = force(1.0);
        f.status = 1;
        m.observe(Some((&enc(0.0), None)), Some(&f), false, None, None);
        assert_fault(&mut m, 9);
    }

    #[test]
    fn status_bits_are_faults_warnings_or_required_as_their_masks_say() {
        let mut l = limits(FaultReaction::Zero);
        l.drive_status = StatusMasks {
            fault: 0x0008,
            warning: 0x0080,
            required: 0x1000,
        };
        let status = |bits: u64| EncoderSample {
            status: bits,
            ..enc(0.0)
        };
        let cycle = |m: &mut Monitor, bits: u64| {
            m.observe(
                Some((&status(bits), None)),
                Some(&force(0.0)),
                false,
                None,
                None,
            );
        };
        // Not ready (a CiA 402 drive before Operation enabled): the
        // required bit is not asked for yet, and no start.
        let mut m = Monitor::new(l, T);
        m.set_drive_ready(false);
        cycle(&mut m, 0x0040);
        assert_eq!((m.state(), m.may_start()), (DaemonState::Starting, true));
        // Ready, following, with a warning: running, the warning seen.
        m.set_drive_ready(true);
        cycle(&mut m, 0x1080 | 0x0037);
        assert_eq!(
            (m.state(), m.drive_warnings()),
            (DaemonState::Running, 0x80)
        );
        cycle(&mut m, 0x1037);
        assert_eq!((m.state(), m.drive_warnings()), (DaemonState::Running, 0));
        // It stops following: a fault, code 19, and the missing bit named.
        cycle(&mut m, 0x0037);
        assert_eq!(m.fault(), Some(Fault::DriveStatusMissing(0x1000)));
        assert_fault(&mut m, 19);
        // A fault bit: code 10, only the fault bits named.
        let mut m = Monitor::new(l, T);
        cycle(&mut m, 0x1037);
        assert_eq!(m.state(), DaemonState::Running);
        cycle(&mut m, 0x10BF);
        assert_eq!(m.fault(), Some(Fault::DriveStatus(0x8)));
        assert_fault(&mut m, 10);
    }

    #[test]
    fn acceleration_and_the_drives_own_velocity_are_checked_when_asked() {
        let mut l = limits(FaultReaction::Zero);
        l.acceleration_max = Some(1000.0);
        l.velocity_agreement = Some(0.5);
        let moving = |q: f64, v: f64| EncoderSample {
            velocity_rad_s: Some(v),
            ..enc(q)
        };
        let start = |l: &Safety| {
            let mut m = Monitor::new(*l, T);
            for k in 0..3 {
                let e = moving(0.001 * f64::from(k), 1.0);
                m.observe(Some((&e, None)), Some(&force(0.0)), false, None, None);
            }
            assert_eq!(m.state(), DaemonState::Running, "{:?}", m.fault());
            m
        };
        // 1 rad/s to 2.5 rad/s in one period: 1500 rad/s^2.
        let mut m = start(&l);
        let e = moving(0.002 + 0.0025, 2.5);
        m.observe(Some((&e, None)), Some(&force(0.0)), false, None, None);
        assert_fault(&mut m, 16);
        // The drive says 0 rad/s while its positions move at 1 rad/s.
        let mut m = start(&l);
        let e = moving(0.003, 0.0);
        m.observe(Some((&e, None)), Some(&force(0.0)), false, None, None);
        assert_fault(&mut m, 17);
        // Neither is checked unless configured.
        let mut m = start(&limits(FaultReaction::Zero));
        let e = moving(0.002 + 0.0025, 0.0);
        m.observe(Some((&e, None)), Some(&force(0.0)), false, None, None);
        assert_eq!(m.state(), DaemonState::Running);
    }

    #[test]
    fn deadline_misses_must_be_consecutive() {
        let mut m = running();
        for missed in [true, true, false, true, true] {
            m.observe(
                Some((&enc(0.0), None)),
                Some(&force(0.0)),
                missed,
                None,
                None,
            );
        }
        assert_eq!(m.state(), DaemonState::Running);
        m.observe(Some((&enc(0.0), None)), Some(&force(0.0)), true, None, None);
        assert_fault(&mut m, 11);
    }

    #[test]
    fn bus_faults() {
        for b in [
            BusFault::ErrorFrame,
            BusFault::ErrorPassive,
            BusFault::BusOff,
            BusFault::NoBuffers,
            BusFault::Down,
        ] {
            let mut m = running();
            m.observe(
                Some((&enc(0.0), None)),
                Some(&force(0.0)),
                false,
                Some(b),
                None,
            );
            assert_fault(&mut m, 12);
        }
    }

    #[test]
    fn a_fault_stays_latched_until_a_healthy_reset() {
        let mut m = running();
        m.observe(None, None, false, None, None);
        m.observe(None, None, false, None, None);
        m.observe(None, None, false, None, None);
        m.observe(None, None, false, None, None);
        assert_eq!(m.fault(), Some(Fault::EncoderStale(4)));
        // Still stale: refused, and the fault stays.
        assert!(matches!(
            m.reset(),
            Err(ResetRefused::Unhealthy(Fault::EncoderStale(_)))
        ));
        assert_fault(&mut m, 4);
        // Inputs come back: still latched until asked.
        healthy_cycle(&mut m, 0.0);
        assert_eq!(m.state(), DaemonState::Fault);
        assert_eq!(m.reset(), Ok(()));
        assert_eq!(m.state(), DaemonState::Starting);
        assert_eq!(m.command(Some(1.0)).torque_nm, 0.0);
        healthy_cycle(&mut m, 0.0);
        assert_eq!(m.state(), DaemonState::Running);
        // Bumpless: the rate check starts again from 0 Nm.
        assert_eq!(m.command(Some(2.9)).torque_nm, 2.9);
        assert_eq!(m.reset(), Err(ResetRefused::NotFaulted));
    }

    #[test]
    fn the_last_samples_state_stands_between_samples() {
        // Saturated, then a cycle without a force sample (a watchdog
        // tick): a reset is refused for the saturation, not let through.
        let mut m = running();
        let mut f = force(30.0);
        f.status = 1;
        m.observe(Some((&enc(0.0), None)), Some(&f), false, None, None);
        assert_fault(&mut m, 9);
        m.observe(None, None, false, None, None);
        assert_eq!(
            m.reset(),
            Err(ResetRefused::Unhealthy(Fault::SensorStatus(1)))
        );
        // Out of the joint's limits, then no encoder sample: refused too.
        let mut m = running();
        m.observe(
            Some((&enc(2.5), None)),
            Some(&force(0.0)),
            false,
            None,
            None,
        );
        m.observe(None, Some(&force(0.0)), false, None, None);
        assert_eq!(
            m.reset(),
            Err(ResetRefused::Unhealthy(Fault::PositionLimit(2.5)))
        );
    }

    #[test]
    fn ramp_reaction_goes_to_zero_within_its_time() {
        let mut m = Monitor::new(limits(FaultReaction::Ramp(0.01)), T);
        m.observe(
            Some((&enc(0.0), None)),
            Some(&force(0.0)),
            false,
            None,
            None,
        );
        let mut t = 0.0;
        for _ in 0..4 {
            t += 2.0;
            m.command(Some(t));
            healthy_cycle(&mut m, 0.0);
        }
        m.command(Some(f64::INFINITY));
        let mut last = 8.0f64;
        let mut out = Vec::new();
        for _ in 0..15 {
            let c = m.command(Some(8.0));
            assert!(c.torque_nm.abs() <= last.abs() && c.torque_nm >= 0.0);
            last = c.torque_nm;
            out.push(c.torque_nm);
        }
        assert!(out[0] > 0.0 && out[0] < 8.0, "{out:?}");
        assert_eq!(out[9], 0.0, "zero after ramp_s / T cycles: {out:?}");
        assert!(out[10..].iter().all(|&t| t == 0.0));
    }

    #[test]
    fn the_ramp_stays_at_zero_for_ever_once_there() {
        // A fault while sending 6 Nm, the ramp run down, then 2^32
        // cycles latched (49.7 days at 1 kHz): still zero, enable off.
        let mut m = Monitor::new(limits(FaultReaction::Ramp(0.01)), T);
        healthy_cycle(&mut m, 0.0);
        for t in [2.0, 4.0, 6.0] {
            assert_eq!(m.command(Some(t)).torque_nm, t);
            healthy_cycle(&mut m, 0.0);
        }
        m.latch(Fault::Controller);
        let ramp: Vec<f64> = (0..20).map(|_| m.command(Some(6.0)).torque_nm).collect();
        assert!(ramp[0] > 0.0 && ramp[19] == 0.0, "{ramp:?}");
        m.fault_cycles = u32::MAX - 1;
        for _ in 0..3 {
            let c = m.command(Some(6.0));
            assert_eq!((c.torque_nm, c.enable), (0.0, false));
        }
        assert_eq!(m.fault_cycles, u32::MAX);
    }

    #[test]
    fn the_tare_rule_wants_a_fresh_known_small_force() {
        assert_eq!(tare_force(Some(0.2), 0.2), Ok(()));
        assert_eq!(tare_force(None, 0.2), Err(TareRefused::ForceStale));
        assert_eq!(
            tare_force(Some(-5.0), 0.2),
            Err(TareRefused::ForceActing {
                force_nm: 5.0,
                max_nm: 0.2
            })
        );
        assert!(matches!(
            tare_force(Some(f64::NAN), 0.2),
            Err(TareRefused::ForceActing { .. })
        ));
        // The monitor's: the last force sample only while it is fresh.
        let mut m = running();
        assert_eq!(m.tare_force(), Ok(()));
        for _ in 0..4 {
            m.observe(Some((&enc(0.0), None)), None, false, None, None);
        }
        assert_eq!(m.tare_force(), Err(TareRefused::ForceStale));
        m.observe(
            Some((&enc(0.0), None)),
            Some(&force(0.6)),
            false,
            None,
            None,
        );
        assert!(matches!(
            m.tare_force(),
            Err(TareRefused::ForceActing { .. })
        ));
    }

    #[test]
    fn stop_means_zero() {
        let mut m = running();
        m.stop();
        healthy_cycle(&mut m, 0.0);
        assert_eq!(m.command(Some(3.0)).torque_nm, 0.0);
        assert_eq!(m.state(), DaemonState::Stopped);
    }

    proptest! {
        #![proptest_config(ProptestConfig {
            cases: 500,
            rng_seed: proptest::test_runner::RngSeed::Fixed(0x7bac_0006),
            failure_persistence: None,
            ..ProptestConfig::default()
        })]

        /// Whatever the inputs and proposals, what leaves is finite, inside
        /// the hard limits, within the rate limit while Running, and zero
        /// on every cycle after a fault until a reset succeeds.
        #[test]
        fn nothing_unsafe_ever_leaves(cycles in prop::collection::vec((
            prop::option::of(-3.0..3.0f64), prop::option::of(-50.0..50.0f64),
            any::<bool>(), prop::option::of(prop_oneof![Just(f64::NAN), Just(f64::INFINITY), -20.0..20.0f64]),
            0..20u8,
        ), 1..300)) {
            let l = limits(FaultReaction::Zero);
            let mut m = Monitor::new(l, T);
            let mut prev = 0.0;
            for (q, f, missed, tau, action) in cycles {
                m.observe(q.map(enc).as_ref().map(|e| (e, None)), f.map(force).as_ref(), missed && action < 4, None, None);
                if action == 19 {
                    let _ = m.reset();
                }
                let was_faulted = m.state() == DaemonState::Fault;
                let c = m.command(tau);
                prop_assert!(c.torque_nm.is_finite());
                prop_assert!(c.torque_nm >= l.torque_min && c.torque_nm <= l.torque_max);
                if was_faulted || m.state() != DaemonState::Running {
                    prop_assert_eq!(c.torque_nm, 0.0);
                } else {
                    prop_assert!(((c.torque_nm - prev) / T).abs() <= l.torque_rate_max);
                }
                prev = c.torque_nm;
            }
        }
    }
}
