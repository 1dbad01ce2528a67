//! The daemon's cycle, sans I/O: frames in, frames and a record out.
//!
//! [`JointLoop`] holds everything one joint needs between cycles: its
//! layouts and counter checks, the safety monitor, the controller state.
//! Frames are fed to [`JointLoop::accept`] as they arrive (bad ones are
//! refused and counted, never acted on); [`JointLoop::cycle`] then runs
//! one control cycle: the monitor checks the inputs, the controller steps
//! if the monitor allows it, the monitor checks the torque, and the torque
//! command and status frames come out with a [`Record`] for telemetry.
//! No allocation, no clock, no I/O: the runner owns those.
//!
//! No integer arithmetic that can overflow, wrap or panic on a counter
//! or a cycle number (the lint below keeps it so, here and in the
//! runner): checked, saturating or wider.
#![warn(clippy::arithmetic_side_effects)]

pub mod rt;
pub mod run;
pub mod telemetry;

use crate::canopen::drive::{Cia402, DriveFrame};
use crate::config::daemon::{ForceAtReset, Joint, REFUSED_MAX, Safety};
use crate::config::device::Device;
use crate::control::{Gains, Input, State};
use crate::safety::watch::Watch;
use crate::safety::{BusFault, Fault, InputKind, Monitor, Refusal};
use crate::wire::{
    DaemonState, EncoderSample, ForceAssembler, ForceSample, Frame, FrameId, Layouts, Sequence,
    Status, TorqueCommand, WireError,
};
use std::time::SystemTime;

/// What an accepted frame was.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Accepted {
    /// A fresh encoder sample.
    Encoder,
    /// A fresh, whole force sample.
    Force,
    /// Half of a split force sample.
    Partial,
    /// Another of the joint's frames: a CiA 402 drive's velocity PDO,
    /// heartbeat or emergency; a watched status message.
    Other,
    /// A reset request (`realtime.reset_by_frame`): the loop decides.
    Reset,
    /// Not one of this joint's input frames.
    NotMine,
}

/// Counts of refused frames, by reason.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Refused {
    /// Wrong payload length.
    pub length: u64,
    /// Repeated or stale counter, or unmatched halves.
    pub counter: u64,
    /// Non-finite or out-of-range values.
    pub value: u64,
    /// CRCs that did not match (end-to-end protection).
    pub crc: u64,
    /// Frames lost, from counter jumps.
    pub lost: u64,
}

/// The cycles of one input's latest refusals, in a fixed ring: a source
/// that keeps sending frames the daemon refuses (a replay, a second node
/// on the id, a broken sensor) faults the joint instead of being
/// refused for ever while its good-looking frames slip through.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
struct Refusals {
    at: [u64; REFUSED_MAX as usize],
    /// How many are recorded (at most the ring's size).
    n: usize,
    next: usize,
    /// The last one's identifier and reason.
    last: Option<(FrameId, Refusal)>,
}

impl Refusals {
    /// The ring's size.
    const RING: usize = REFUSED_MAX as usize;

    fn push(&mut self, cycle: u64, id: FrameId, reason: Refusal) {
        if let Some(slot) = self.at.get_mut(self.next) {
            *slot = cycle;
        }
        self.next = self
            .next
            .checked_add(1)
            .filter(|&next| next < Self::RING)
            .unwrap_or(0);
        self.n = self.n.saturating_add(1).min(Self::RING);
        self.last = Some((id, reason));
    }

    /// Whether the latest `max` refusals all fall within the last
    /// `window` cycles before `now`.
    fn tripped(&self, now: u64, max: u32, window: u32) -> bool {
        let max = (max as usize).clamp(1, Self::RING);
        if self.n < max {
            return false;
        }
        // The max-th latest: `max` slots back from the next, round the
        // ring.
        let oldest = self
            .next
            .checked_sub(max)
            .or_else(|| self.next.checked_add(Self::RING)?.checked_sub(max))
            .and_then(|i| self.at.get(i));
        // (Always there: a ring that had lost it would fault, not pass.)
        oldest.is_none_or(|&oldest| now.saturating_sub(oldest) < u64::from(window))
    }
}

/// The longest a sample may have waited in the socket before the loop
/// read it, as the bound on the kernel's times allows for it [s]
/// ([`Received::speed_s`]): a loop held up on a loaded machine reads a
/// sample late, and the next one promptly; without it the time between
/// them would be cut short and a true motion read as too fast (seen in
/// a qemu VM: 0.5 rad/s read as 4 rad/s). A jump over a wall-clock step
/// is still taken over at most this more than the periods between.
const QUEUED_MAX_S: f64 = 0.1;

/// When a sample came: the kernel's receive time (`SO_TIMESTAMPNS`, if
/// the bus says) and the loop's tick count then. The kernel's times are
/// CLOCK_REALTIME, which NTP or a hand may step either way at any moment,
/// so a decision never rests on their difference alone: the periods
/// that passed on the runner's monotonic clock bound it
/// ([`Received::speed_s`], [`Received::age_s`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Received {
    at: Option<SystemTime>,
    /// [`JointLoop::periods`] when it was accepted: the periods that had
    /// passed before it.
    tick: u64,
}

impl Received {
    /// The kernel's time from `self` to `later` [s]; a wall clock stepped
    /// back reads 0.
    fn kernel_s(&self, later: Option<SystemTime>) -> Option<f64> {
        let (later, at) = later.zip(self.at)?;
        Some(later.duration_since(at).map_or(0.0, |d| d.as_secs_f64()))
    }

    /// The time over which the jump from the sample of `self` to that of
    /// `next` is taken [s]: the longer of the kernel's time between them
    /// and `counter_s` (the periods the counter steps claim), but never
    /// longer than the periods between the cycles that took them could
    /// hold (each came within the period before its cycle, and a cycle
    /// may run up to a period late without the runner skipping a tick),
    /// plus [`QUEUED_MAX_S`] (the earlier sample may have waited in the
    /// socket before the loop read it), so that a wall clock stepped
    /// forward (an NTP step of 10 s) cannot make a jump look slow: the
    /// pair of samples that straddles the step is taken over at most
    /// that; `None` when neither time is known.
    fn speed_s(&self, next: &Received, counter_s: Option<f64>, period_s: f64) -> Option<f64> {
        let by_kernel = self.kernel_s(next.at);
        let since = match (by_kernel, counter_s) {
            (Some(k), Some(c)) => k.max(c),
            (k, c) => k.or(c)?,
        };
        let periods = next.tick.saturating_sub(self.tick).saturating_add(2);
        Some(since.min(periods as f64 * period_s + QUEUED_MAX_S))
    }

    /// Its age at period `tick`, when the runner's clock says `now` [s]:
    /// the kernel's, but at least the periods that passed since, so that a
    /// wall clock stepped back cannot make an old sample look new.
    fn age_s(&self, now: Option<SystemTime>, tick: u64, period_s: f64) -> f64 {
        let by_cycles = tick.saturating_sub(self.tick) as f64 * period_s;
        self.kernel_s(now).map_or(by_cycles, |k| k.max(by_cycles))
    }
}

/// One cycle's telemetry: the leading columns are those of `tbac sim`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Record {
    /// Cycle number.
    pub cycle: u64,
    /// Index of the joint (set by the loop, which knows it).
    pub joint: usize,
    /// q_s [rad] (the last encoder sample).
    pub q_s: f64,
    /// q_x [rad].
    pub q_x: f64,
    /// τ sent [Nm], as the frame carries it (what a decoder reads back).
    pub tau: f64,
    /// f [Nm] (the last force sample).
    pub f: f64,
    /// f_d [Nm].
    pub f_d: f64,
    /// τ* [Nm].
    pub tau_star: f64,
    /// Whether τ was saturated.
    pub saturated: bool,
    /// The monitor's state after the cycle.
    pub state: DaemonState,
    /// Its fault code (0: none).
    pub fault_code: u8,
    /// From the trigger (frame mode) or the tick (timer mode) to the torque
    /// frame's send [ns]; set by the runner, which has the clock.
    pub latency_ns: u64,
}

/// The frames one cycle sends.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Output {
    /// Torque command; none on a watchdog tick while running or starting
    /// (a lock-step servo must see one command per measurement), zero
    /// torque on every tick once faulted or stopped.
    pub torque: Option<Frame>,
    /// Status / heartbeat.
    pub status: Frame,
    /// Telemetry.
    pub record: Record,
    /// The joint faulted in this cycle: its devices' `on_fault` frames
    /// follow the torque frame ([`JointLoop::on_fault`]).
    pub faulted: bool,
}

/// The most sources of warnings one joint has: the drive's and the
/// sensor's status, and their watched messages.
pub const WARNING_SOURCES: usize = 2 + 2 * crate::config::device::WATCHES_MAX;

/// One joint's loop state.
#[derive(Clone, Debug)]
pub struct JointLoop {
    layouts: Layouts,
    /// A CiA 402 drive in place of the layouts' encoder and torque frames.
    drive: Option<Cia402>,
    /// The drive's and the sensor's frames besides the samples and the
    /// torque.
    devices: [Device; 2],
    /// Their watched status messages, drive's first.
    watches: Vec<Watch>,
    /// Whether the last cycle ended faulted (a latch before a cycle, by
    /// the start policy or the arm, counts at that cycle).
    faulted: bool,
    gains: Gains,
    monitor: Monitor,
    encoder_seq: Sequence,
    force_seq: Sequence,
    force_asm: ForceAssembler,
    /// The fresh encoder sample, when it came, and the sample periods
    /// since the one the monitor saw before, by the counter: each
    /// accepted step is at most `frames.max_delta_counter`, so a forged
    /// counter cannot claim more.
    fresh_encoder: Option<(EncoderSample, Received, u64)>,
    /// When the encoder sample the monitor saw last came.
    last_encoder: Option<Received>,
    /// When the last whole force sample came.
    last_force: Option<Received>,
    fresh_force: Option<ForceSample>,
    last_q: f64,
    last_f: f64,
    controller: Option<State>,
    /// The force command f_d [Nm]: 0, as the configuration has no source
    /// for it yet (an upper-level command frame would set it).
    f_d: f64,
    /// The torque last sent [Nm], held on watchdog ticks.
    last_tau: f64,
    /// Cycles stepped since the joint last started running, for a soft
    /// start's ramp.
    running_cycles: u32,
    /// The period [s].
    period_s: f64,
    counter: u64,
    refused: Refused,
    /// Cycles and ticks run, the refusals' clock.
    ticks: u64,
    /// Periods of the runner's monotonic clock that passed: the cycles run
    /// plus the ticks a late timer loop skipped ([`JointLoop::skipped`]).
    /// What bounds the times taken from the kernel's stamps.
    periods: u64,
    /// Per input: encoder, force.
    refusals: [Refusals; 2],
    /// Per input (encoder, force): whether its device is asked for it
    /// each cycle (the drive by a remote frame for the encoder's id, the
    /// sensor by any `each_cycle` frame); the requests not answered yet,
    /// at most the input's staleness bound in cycles (a device further
    /// behind has faulted the joint by staleness). An answer to no
    /// request is refused.
    asked: [bool; 2],
    unanswered: [u32; 2],
    unanswered_max: [u32; 2],
    /// Watchdog ticks: cycles in which it did not step for want of its
    /// trigger sample.
    missed: u64,
    /// The last reset request's counter: the same again is a repeat.
    last_reset_counter: Option<u64>,
    /// Gains and limits a live reload gave, taken together at the next
    /// step (bumpless): a watchdog tick before it still holds the last
    /// torque, which the new limits might not.
    pending: Option<(Gains, Safety)>,
}

impl JointLoop {
    /// The loop for `joint` at period `period_s` [s].
    pub fn new(joint: &Joint, period_s: f64) -> JointLoop {
        JointLoop {
            layouts: joint.layouts,
            drive: joint.drive.map(Cia402::new),
            devices: [joint.drive_device.clone(), joint.sensor_device.clone()],
            watches: joint
                .drive_device
                .watch
                .iter()
                .chain(&joint.sensor_device.watch)
                .cloned()
                .collect(),
            faulted: false,
            gains: joint.gains,
            monitor: Monitor::new(joint.safety, period_s),
            encoder_seq: Sequence::new(joint.layouts.max_delta_counter),
            force_seq: Sequence::new(joint.layouts.max_delta_counter),
            force_asm: ForceAssembler::default(),
            fresh_encoder: None,
            last_encoder: None,
            last_force: None,
            fresh_force: None,
            last_q: 0.0,
            last_f: 0.0,
            controller: None,
            f_d: 0.0,
            last_tau: 0.0,
            running_cycles: 0,
            period_s,
            counter: 0,
            refused: Refused::default(),
            ticks: 0,
            periods: 0,
            refusals: [Refusals::default(); 2],
            asked: [
                joint.drive.is_none()
                    && joint
                        .drive_device
                        .commands
                        .each_cycle
                        .iter()
                        .any(|c| c.frame.is_remote() && c.frame.id == joint.layouts.encoder.msg.id),
                !joint.sensor_device.commands.each_cycle.is_empty(),
            ],
            unanswered: [0; 2],
            unanswered_max: [
                joint.safety.encoder_stale_cycles,
                joint.safety.force_stale_cycles,
            ],
            missed: 0,
            last_reset_counter: None,
            pending: None,
        }
    }

    /// Whether its drive is a CiA 402 one (PDOs, not the stream frames).
    pub fn has_drive(&self) -> bool {
        self.drive.is_some()
    }

    /// The frames its devices get at each tick, before the samples are
    /// awaited (requests).
    pub fn each_cycle(&self) -> impl Iterator<Item = &Frame> {
        self.devices
            .iter()
            .flat_map(|d| d.commands.each_cycle.iter().map(|c| &c.frame))
    }

    /// Whether its devices are asked for their samples each cycle
    /// (`each_cycle` frames).
    pub fn requests(&self) -> bool {
        self.devices
            .iter()
            .any(|d| !d.commands.each_cycle.is_empty())
    }

    /// Its `each_cycle` requests went out: each asked input owes one more
    /// answer.
    pub fn asked(&mut self) {
        for (n, (&asked, &max)) in self
            .unanswered
            .iter_mut()
            .zip(self.asked.iter().zip(&self.unanswered_max))
        {
            if asked {
                *n = n.saturating_add(1).min(max);
            }
        }
    }

    /// Whether a sample of input `input` (0 encoder, 1 force) answers a
    /// request (`false`: the input is not asked for); one that would answer
    /// none is refused. Never more answers than requests: a device that
    /// answers late still has its requests open, but one that also sends
    /// the sample unasked, or another node on its id, runs out of them.
    /// On a protocol without counters or CRCs (an ODrive's estimates)
    /// nothing else tells such frames from the device's.
    fn answers(&self, input: usize, id: FrameId) -> Result<bool, WireError> {
        if !self.asked[input] {
            return Ok(false);
        }
        if self.unanswered[input] == 0 {
            return Err(WireError::Unasked { id });
        }
        Ok(true)
    }

    /// A sample of `input` was taken; one request fewer is open if it
    /// answered one ([`Self::answers`]).
    fn answered(&mut self, input: usize, answers: bool) {
        if answers {
            self.unanswered[input] = self.unanswered[input].saturating_sub(1);
        }
    }

    /// Whether this cycle's samples are in (timer mode): the encoder's,
    /// and the force sensor's too when it is asked for one each cycle (a
    /// request-response sensor answers after the encoder may have).
    pub fn sampled(&self) -> bool {
        self.fresh_encoder.is_some()
            && (self.devices[1].commands.each_cycle.is_empty() || self.fresh_force.is_some())
    }

    /// The frames its devices get at the start, in order (without the
    /// replies the start awaits): sent again after an accepted reset.
    pub fn at_start(&self) -> impl Iterator<Item = &Frame> {
        self.devices
            .iter()
            .flat_map(|d| d.commands.at_start.iter().map(|s| &s.command.frame))
    }

    /// The frames its devices get when it faults.
    pub fn on_fault(&self) -> impl Iterator<Item = &Frame> {
        self.devices
            .iter()
            .flat_map(|d| d.commands.on_fault.iter().map(|c| &c.frame))
    }

    /// The frames its devices get at the stop.
    pub fn at_stop(&self) -> impl Iterator<Item = &Frame> {
        self.devices
            .iter()
            .flat_map(|d| d.commands.at_stop.iter().map(|c| &c.frame))
    }

    /// The sensor's tare frames, sent after each accepted reset.
    pub fn tare(&self) -> impl Iterator<Item = &Frame> {
        self.devices
            .iter()
            .flat_map(|d| d.commands.tare.iter().map(|c| &c.frame))
    }

    /// The warning bits of source `k` < [`WARNING_SOURCES`]: the drive's
    /// status, the sensor's, then each watched message; `None` past the
    /// last.
    pub fn warnings(&self, k: usize) -> Option<(&'static str, u64)> {
        match k {
            0 => Some(("drive status", self.monitor.drive_warnings())),
            1 => Some(("sensor status", self.monitor.sensor_warnings())),
            _ => k
                .checked_sub(2)
                .and_then(|w| self.watches.get(w))
                .map(|w| (w.name, w.warnings())),
        }
    }

    /// The layouts.
    pub fn layouts(&self) -> &Layouts {
        &self.layouts
    }

    /// The monitor (state, fault).
    pub fn monitor(&self) -> &Monitor {
        &self.monitor
    }

    /// Refused frames so far.
    pub fn refused(&self) -> Refused {
        self.refused
    }

    /// Cycles so far in which it did not step for want of its trigger
    /// sample (frame mode at the deadline; a CiA 402 drive's TPDO late).
    pub fn missed(&self) -> u64 {
        self.missed
    }

    /// Feeds one received frame and when the kernel received it (if the
    /// bus says). Frames of other ids are `NotMine`; bad frames are
    /// refused, counted, and leave no trace in the inputs.
    pub fn accept(&mut self, frame: &Frame, at: Option<SystemTime>) -> Result<Accepted, WireError> {
        let r = self.accept_inner(frame, at);
        if let Err(e) = r {
            let reason = match e {
                WireError::WrongLength { .. } => {
                    self.refused.length = self.refused.length.saturating_add(1);
                    Refusal::Length
                }
                WireError::Repeated { .. }
                | WireError::Stale { .. }
                | WireError::Jump { .. }
                | WireError::Unmatched { .. }
                | WireError::Unpaired { .. } => {
                    self.refused.counter = self.refused.counter.saturating_add(1);
                    Refusal::Counter
                }
                WireError::Unasked { .. } => {
                    self.refused.counter = self.refused.counter.saturating_add(1);
                    Refusal::Unasked
                }
                WireError::NonFinite { .. } | WireError::OutOfRange { .. } => {
                    self.refused.value = self.refused.value.saturating_add(1);
                    Refusal::Value
                }
                WireError::Crc { .. } => {
                    self.refused.crc = self.refused.crc.saturating_add(1);
                    Refusal::Crc
                }
                // Not a refusal: another id, or the first frames of a new
                // sequence after a silence.
                WireError::UnknownId(_) | WireError::Resyncing { .. } => return r,
            };
            // A bad reset request is counted, not held against an input:
            // the controller never sees it.
            let reset = self.layouts.reset.is_some_and(|l| l.msg.id == frame.id);
            let input = usize::from(self.layouts.force.ids().any(|id| id == frame.id));
            if !reset {
                self.refusals[input].push(self.ticks, frame.id, reason);
            }
        }
        r
    }

    fn accept_inner(
        &mut self,
        frame: &Frame,
        at: Option<SystemTime>,
    ) -> Result<Accepted, WireError> {
        let l = &self.layouts;
        if frame.is_remote() {
            // A request for a frame, someone's: never a sample.
            return Ok(Accepted::NotMine);
        }
        for w in &mut self.watches {
            if let Some(r) = w.feed(frame) {
                return r.map(|()| Accepted::Other);
            }
        }
        if let Some(d) = &mut self.drive {
            match d.accept(frame)? {
                DriveFrame::Sample(s) => {
                    // No counter: one period since the sample before.
                    let before = self.fresh_encoder.map_or(0, |(_, _, p)| p);
                    let got = Received {
                        at,
                        tick: self.periods,
                    };
                    self.fresh_encoder = Some((s, got, before.saturating_add(1)));
                    return Ok(Accepted::Encoder);
                }
                DriveFrame::Other => return Ok(Accepted::Other),
                DriveFrame::NotMine => {}
            }
        } else if frame.id == l.encoder.msg.id {
            let s = l.encoder.decode(frame)?;
            let answers = self.answers(0, frame.id)?;
            let mut periods = 1u64;
            if let (Some(c), Some(sig)) = (s.counter, l.encoder.counter) {
                let lost = self.encoder_seq.accept(frame.id, c, sig.length)?;
                self.refused.lost = self.refused.lost.saturating_add(lost);
                periods = periods.saturating_add(lost);
            }
            self.answered(0, answers);
            // Two samples in one cycle: the newer counts, the periods add
            // up from the one the monitor saw before.
            let before = self.fresh_encoder.map_or(0, |(_, _, p)| p);
            let got = Received {
                at,
                tick: self.periods,
            };
            self.fresh_encoder = Some((s, got, before.saturating_add(periods)));
            return Ok(Accepted::Encoder);
        }
        if l.force.ids().any(|id| id == frame.id) {
            // An answer to no request is refused at its first half.
            let answers = self.answers(1, frame.id)?;
            let Some(s) = self.force_asm.feed(&l.force, frame)? else {
                return Ok(Accepted::Partial);
            };
            let counter = l.force.a.counter.or(l.force.b.and_then(|b| b.counter));
            let bits = counter.map_or(8, |c| c.length);
            if let Some(c) = s.counter {
                let lost = self.force_seq.accept(frame.id, c, bits)?;
                self.refused.lost = self.refused.lost.saturating_add(lost);
            }
            self.answered(1, answers);
            self.fresh_force = Some(s);
            self.last_force = Some(Received {
                at,
                tick: self.periods,
            });
            return Ok(Accepted::Force);
        }
        if let Some(r) = l.reset
            && frame.id == r.msg.id
        {
            let counter = r.decode(frame)?.counter;
            if counter.is_some() && counter == self.last_reset_counter {
                return Err(WireError::Repeated {
                    id: frame.id,
                    counter: counter.unwrap_or_default(),
                });
            }
            self.last_reset_counter = counter;
            return Ok(Accepted::Reset);
        }
        Ok(Accepted::NotMine)
    }

    /// A live reload: new gains and limits, between cycles. The limits
    /// must be at least as strict as the running ones, and the period the
    /// same, or nothing changes and the key is named. A running joint
    /// takes both at its next step, from a state re-seated so that τ does
    /// not jump ([`State::reseated`]); one that is not running takes them
    /// at once (it starts at rest anyway).
    pub fn retune(&mut self, gains: Gains, safety: Safety) -> Result<(), &'static str> {
        if gains.period_s() != self.gains.period_s() {
            return Err("controller.period_s");
        }
        if let Some(key) = self.monitor.limits().loosened_by(&safety).next() {
            return Err(key);
        }
        self.pending = Some((gains, safety));
        if self.controller.is_none() {
            self.take_pending(None);
        }
        Ok(())
    }

    /// Takes a reload's gains and limits, re-seating `state` for the step
    /// `input` if the joint runs; the state to step from.
    fn take_pending(&mut self, stepping: Option<(State, Input)>) -> Option<State> {
        let Some((gains, safety)) = self.pending.take() else {
            return stepping.map(|(s, _)| s);
        };
        // Checked when it was asked for: tighter or equal.
        let _ = self.monitor.tighten(safety);
        let seated = stepping.map(|(s, input)| s.reseated(&self.gains, &gains, input));
        self.gains = gains;
        seated
    }

    /// Asks the monitor to clear its fault; see [`Monitor::reset`].
    pub fn reset(&mut self) -> Result<(), crate::safety::ResetRefused> {
        self.monitor.reset()?;
        if let Some(d) = &mut self.drive {
            // The drive's own fault too, by the edge of controlword bit 7.
            d.reset();
        }
        // Restart bumplessly at the next measured position, a soft start
        // ramping in from zero again (a reset in the cycle after a
        // torque-side fault comes before any cycle that would restart the
        // ramp); a split force sample's first half is of before.
        self.controller = None;
        self.running_cycles = 0;
        self.force_asm = ForceAssembler::default();
        self.encoder_seq.reset();
        self.force_seq.reset();
        // (The requests still open stay so: their answers are owed.)
        Ok(())
    }

    /// Shutdown: zero torque from now on.
    pub fn stop(&mut self) {
        self.monitor.stop();
        if let Some(d) = &mut self.drive {
            d.stop(false);
        }
    }

    /// Latches `fault` before any cycle has run: the start policy's way of
    /// making a joint wait for a reset ([`Fault::Start`]).
    pub fn latch(&mut self, fault: Fault) {
        self.monitor.latch(fault);
    }

    /// The last samples' q_s [rad] and f [Nm].
    pub fn last_inputs(&self) -> (f64, f64) {
        (self.last_q, self.last_f)
    }

    /// The torque last sent [Nm].
    pub fn last_tau(&self) -> f64 {
        self.last_tau
    }

    /// One more zero-torque frame with enable off, its counter advancing
    /// like any command's (a drive that checks counters takes it): what
    /// the loop repeats after its last cycle.
    pub fn zero_frame(&mut self) -> Result<Frame, WireError> {
        self.torque_frame(0.0, false)
    }

    /// `torque_nm` as the drive's frame carries it (what a decoder of the
    /// frame reads back): rounded to its resolution, saturated at its raw
    /// range.
    fn on_wire(&self, torque_nm: f64) -> f64 {
        match &self.drive {
            Some(d) => d.on_wire(torque_nm),
            None => self.layouts.torque.torque.on_wire(torque_nm),
        }
    }

    /// The torque [Nm] the command frame carries for `cmd`: on the wire
    /// ([`Self::on_wire`]); for a CiA 402 drive 0 unless the drive may be
    /// given torque ([`Cia402::carries`]), a fault's ramp included.
    fn carried(&self, cmd: crate::safety::Command) -> f64 {
        match &self.drive {
            Some(d) => d.carries(cmd.torque_nm, cmd.enable),
            None => self.on_wire(cmd.torque_nm),
        }
    }

    /// The command frame: the torque frame with its counter advancing (a
    /// drive that checks it sees a gap only where a frame was lost), or
    /// the CiA 402 drive's RPDO with the controlword its state machine
    /// wants.
    fn torque_frame(&mut self, torque_nm: f64, enable: bool) -> Result<Frame, WireError> {
        if let Some(d) = &mut self.drive {
            return Ok(d.command(torque_nm, enable));
        }
        self.counter = self.counter.wrapping_add(1);
        self.layouts.torque.encode(&TorqueCommand {
            torque_nm,
            enable,
            counter: self.counter,
        })
    }

    /// `periods` ticks of the runner's clock passed without a cycle (a
    /// timer loop woke late and skipped them): the times taken from the
    /// kernel's stamps may span them ([`Received::speed_s`]), so that a
    /// late loop does not read a true motion as too fast.
    pub fn skipped(&mut self, periods: u64) {
        self.periods = self.periods.saturating_add(periods);
    }

    /// One control cycle with the inputs that arrived since the last. With
    /// `step` false it is a watchdog tick: the monitor ages and checks the
    /// inputs (so a silent bus faults to zero torque in time) but the
    /// controller does not advance; no command is sent unless the monitor
    /// has faulted, when zero torque goes out.
    pub fn cycle(
        &mut self,
        cycle: u64,
        now: Option<SystemTime>,
        deadline_missed: bool,
        bus: Option<BusFault>,
        step: bool,
    ) -> Result<Output, WireError> {
        // A joint whose devices answer requests keeps half an answer for
        // the cycle that steps on it (the other half is late): the monitor
        // sees the samples then, and ages the inputs meanwhile.
        let (enc, force) = if !step && self.requests() {
            self.monitor
                .hold(self.fresh_encoder.is_some(), self.fresh_force.is_some());
            (None, None)
        } else {
            (self.fresh_encoder.take(), self.fresh_force.take())
        };
        let s = self.monitor.limits();
        let invalid = [InputKind::Encoder, InputKind::Force]
            .into_iter()
            .zip(&self.refusals)
            .find_map(|(input, r)| {
                let (id, reason) = r.last?;
                r.tripped(self.ticks, s.refused_max, s.refused_window_cycles)
                    .then_some(Fault::InputInvalid { id, input, reason })
            });
        let tick = self.periods;
        self.ticks = self.ticks.saturating_add(1);
        self.periods = self.periods.saturating_add(1);
        // The time the jump took: the kernel's between the samples, or the
        // sample periods the (bounded) counter steps account for, which
        // ever is longer: a burst of frames that arrived together still
        // took their periods, and a frame sent right after a live one
        // took no more than its counter may claim. Neither more than the
        // cycles between them hold ([`Received::speed_s`]).
        let period_s = self.period_s;
        let enc = enc.map(|(e, got, periods)| {
            let by_counter = e.counter.map(|_| periods as f64 * period_s);
            let since = self
                .last_encoder
                .and_then(|before| before.speed_s(&got, by_counter, period_s));
            self.last_encoder = Some(got);
            (e, since)
        });
        // Staleness in time, where configured: `now` is the runner's (the
        // core reads no clock), the age at least the cycles since the
        // sample ([`Received::age_s`]).
        let stale_for = [
            (InputKind::Encoder, s.encoder_stale_s, self.last_encoder),
            (InputKind::Force, s.force_stale_s, self.last_force),
        ]
        .into_iter()
        .find_map(|(input, limit, got)| {
            let age_s = got?.age_s(now, tick, period_s);
            (age_s > limit?).then_some(Fault::StaleFor { input, age_s })
        });
        // The drive's own word on itself (CiA 402): its state machine, an
        // emergency, its heartbeat; and whether it may be given torque.
        let drive_fault = self.drive.as_mut().and_then(Cia402::observe);
        // The watched status messages: what they last said, and whether
        // they keep coming.
        let running = self.monitor.state() == DaemonState::Running;
        let watch_fault = self.watches.iter().find_map(|w| w.fault(running));
        let watches_ready = self.watches.iter().all(Watch::ready);
        self.watches.iter_mut().for_each(Watch::tick);
        let invalid = invalid
            .or(stale_for)
            .or(drive_fault.map(Fault::Drive))
            .or(watch_fault.map(Fault::Watch));

        self.monitor
            .set_drive_ready(self.drive.is_none_or(|d| d.ready()) && watches_ready);
        self.monitor.observe(
            enc.as_ref().map(|(e, t)| (e, *t)),
            force.as_ref(),
            deadline_missed,
            bus,
            invalid,
        );
        if let Some(d) = &mut self.drive {
            // The drive follows the monitor: powered up once the joint may
            // start, taken down on a fault or at the stop.
            match self.monitor.state() {
                DaemonState::Starting if self.monitor.may_start() => d.enable(),
                DaemonState::Starting | DaemonState::Running => {}
                DaemonState::Fault => d.stop(true),
                DaemonState::Stopped => d.stop(false),
            }
        }
        self.encoder_seq.tick();
        self.force_seq.tick();
        if !self.requests() {
            // A streamed sample's halves come in one period. An answer's
            // may straddle a cycle (a late answer, read half before the
            // cycle and half after): its first half waits for its second,
            // and only the next answer's first half replaces it.
            self.force_asm.tick(&self.layouts.force);
        }
        if let Some((e, _)) = enc {
            self.last_q = e.position_rad;
        }
        if let Some(f) = force {
            self.last_f = f.force_nm;
        }
        let mut diag = None;
        if !step {
            // A watchdog tick: the controller keeps its state.
            self.missed = self.missed.saturating_add(1);
        } else if self.monitor.may_step() {
            // A soft start ramps the force in from zero: whatever pushes
            // at a start or a reset, the torque starts at zero.
            let ramp = match self.monitor.limits().force_at_reset {
                ForceAtReset::SoftStart(t) => {
                    (f64::from(self.running_cycles) * self.period_s / t).min(1.0)
                }
                ForceAtReset::Refuse(_) => 1.0,
            };
            self.running_cycles = self.running_cycles.saturating_add(1);
            let input = Input {
                q_s: self.last_q,
                f: self.last_f * ramp,
                f_d: self.f_d * ramp,
            };
            let state = self.controller.or_else(|| State::at_rest(self.last_q));
            let state = self.take_pending(state.map(|s| (s, input)));
            if let Some(Ok((next, d))) = state.map(|s| s.step(&self.gains, input)) {
                self.controller = Some(next);
                diag = Some(d);
            }
        } else {
            // Not running: the controller restarts at rest when it may,
            // with the gains a reload gave.
            self.controller = None;
            self.take_pending(None);
            self.running_cycles = 0;
        }
        let proposed = if step {
            diag.map(|d| d.tau)
        } else {
            Some(self.last_tau)
        };
        // The monitor checks, the frame carries and the record says what a
        // decoder of the frame reads back: the controller's float rounded
        // to the signal's resolution and saturated at its raw range.
        let cmd = self.monitor.command(proposed.map(|t| self.on_wire(t)));
        let sent = self.carried(cmd);
        self.last_tau = sent;
        let send = step
            || matches!(
                self.monitor.state(),
                DaemonState::Fault | DaemonState::Stopped
            );
        let torque = send
            .then(|| self.torque_frame(sent, cmd.enable))
            .transpose()?;
        let fault_code = self.monitor.fault().map_or(0, |f| f.code());
        let status = self.layouts.status.encode(&Status {
            state: self.monitor.state(),
            fault_code,
            cycle: cycle as u32,
        })?;
        Ok(Output {
            torque,
            status,
            record: Record {
                cycle,
                joint: 0,
                q_s: self.last_q,
                q_x: diag.map_or(self.controller.map_or(self.last_q, |c| c.q_x()), |d| d.q_x),
                tau: sent,
                f: self.last_f,
                f_d: self.f_d,
                tau_star: diag.map_or(0.0, |d| d.tau_star),
                saturated: diag.is_some_and(|d| d.saturated),
                state: self.monitor.state(),
                fault_code,
                latency_ns: 0,
            },
            faulted: {
                let faulted = self.monitor.state() == DaemonState::Fault && !self.faulted;
                self.faulted = self.monitor.state() == DaemonState::Fault;
                faulted
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::canopen::drive::DriveConfig;
    use crate::config::RawDaemon;
    use std::path::Path;

    const T: f64 = 0.001;

    fn joint() -> JointLoop {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let text = std::fs::read_to_string(root.join("config/vcan.toml")).unwrap();
        let cfg = RawDaemon::parse(&text).unwrap().validate(root).unwrap();
        JointLoop::new(&cfg.joints[0], T)
    }

    /// Feeds an encoder sample at `q_rad` and a zero force sample, both
    /// with `counter`.
    fn samples(j: &mut JointLoop, q_rad: f64, counter: u64) {
        samples_at(j, q_rad, counter, None);
    }

    /// [`samples`], received at `at`.
    fn samples_at(j: &mut JointLoop, q_rad: f64, counter: u64, at: Option<SystemTime>) {
        let l = *j.layouts();
        let enc = l.encoder.encode(&EncoderSample {
            position_rad: q_rad,
            velocity_rad_s: Some(0.0),
            status: 0,
            counter: Some(counter),
        });
        let (force, _) = l
            .force
            .encode(&ForceSample {
                force_nm: 0.0,
                status: 0,
                counter: Some(counter),
            })
            .unwrap();
        assert_eq!(j.accept(&force, at), Ok(Accepted::Force));
        assert_eq!(j.accept(&enc.unwrap(), at), Ok(Accepted::Encoder));
    }

    fn torque_counter(j: &JointLoop, out: &Output) -> u64 {
        j.layouts()
            .torque
            .decode(&out.torque.unwrap())
            .unwrap()
            .counter
    }

    /// config/examples/odrive.toml's joint: the ODrive's estimates (no
    /// counter, no CRC) asked by an RTR, the Net F/T's sample (two frames,
    /// its number in the second) by a request.
    fn odrive() -> JointLoop {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/examples");
        let text = std::fs::read_to_string(dir.join("odrive.toml")).unwrap();
        let cfg = RawDaemon::parse(&text).unwrap().validate(&dir).unwrap();
        JointLoop::new(&cfg.joints[0], cfg.period_s)
    }

    /// The ODrive's estimates at `q_rad`, at rest.
    fn estimates(l: &Layouts, q_rad: f64) -> Frame {
        l.encoder
            .encode(&EncoderSample {
                position_rad: q_rad,
                velocity_rad_s: Some(0.0),
                status: 0,
                counter: None,
            })
            .unwrap()
    }

    /// The Net F/T's two frames of sample `counter`, 0.5 Nm.
    fn net_ft(l: &Layouts, counter: u64) -> [Frame; 2] {
        let (a, b) = l
            .force
            .encode(&ForceSample {
                force_nm: 0.5,
                status: 0,
                counter: Some(counter),
            })
            .unwrap();
        [a, b.unwrap()]
    }

    /// config/cia402.toml's joint, its drive's fault reaction `reaction`.
    fn cia402(reaction: &str) -> (JointLoop, DriveConfig) {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let text = std::fs::read_to_string(root.join("config/cia402.toml")).unwrap();
        let text = text.replacen("fault_reaction = \"zero\"", reaction, 1);
        let cfg = RawDaemon::parse(&text).unwrap().validate(root).unwrap();
        let d = cfg.joints[0].drive.unwrap();
        (JointLoop::new(&cfg.joints[0], cfg.period_s), d)
    }

    /// One cycle `k` of a CiA 402 joint whose drive is in `state` at 0 rad
    /// (its TPDO, its heartbeat, a zero force sample): the output and the
    /// RPDO's controlword and target torque.
    fn cia402_cycle(
        jd: (&mut JointLoop, &DriveConfig),
        k: u64,
        state: crate::canopen::cia402::PowerState,
    ) -> (Output, u16, i16) {
        cia402_cycle_at(jd, k, state, 0)
    }

    /// [`cia402_cycle`] with the drive at `increments`.
    fn cia402_cycle_at(
        (j, d): (&mut JointLoop, &DriveConfig),
        k: u64,
        state: crate::canopen::cia402::PowerState,
        increments: i32,
    ) -> (Output, u16, i16) {
        let node = d.setup.node;
        let [s0, s1] = crate::sim::cia402::statusword(state).to_le_bytes();
        let [q0, q1, q2, q3] = increments.to_le_bytes();
        let tpdo = Frame::fixed(
            node.tpdo(d.setup.tpdo_state),
            [s0, s1, q0, q1, q2, q3, 0, 0],
        );
        let beat = Frame::fixed(node.heartbeat(), [0x05]);
        let (force, _) = j
            .layouts()
            .force
            .encode(&ForceSample {
                force_nm: 0.0,
                status: 0,
                counter: Some(k),
            })
            .unwrap();
        for f in [force, beat, tpdo] {
            j.accept(&f, None).unwrap();
        }
        let out = j.cycle(k, None, false, None, true).unwrap();
        let p = out.torque.unwrap();
        let p = p.payload();
        let cw = u16::from_le_bytes([p[0], p[1]]);
        (out, cw, i16::from_le_bytes([p[2], p[3]]))
    }

    /// Walks a CiA 402 joint's drive, obeying its controlwords, up to
    /// Operation enabled and the joint to Running, from cycle `k`; the
    /// next cycle.
    fn cia402_up(j: &mut JointLoop, d: &DriveConfig, mut k: u64) -> u64 {
        use crate::canopen::cia402::PowerState;
        let mut state = PowerState::SwitchOnDisabled;
        let mut last = 0u16;
        while j.monitor().state() != DaemonState::Running {
            assert!(k < 100, "{:?}", j.monitor().fault());
            let (_, cw, _) = cia402_cycle((j, d), k, state);
            let edge = cw & 0x80 != 0 && last & 0x80 == 0;
            state = crate::sim::cia402::next_state(state, cw, edge).unwrap_or(state);
            last = cw;
            k = k.saturating_add(1);
        }
        k
    }

    #[test]
    fn a_cia402_joints_record_carries_the_rpdos_torque_during_a_ramp() {
        use crate::canopen::cia402::PowerState::{FaultReactionActive, OperationEnabled};
        // fault_reaction = "ramp": the monitor ramps, but a CiA 402
        // drive is given 0 once faulted (its own stop brakes it): the
        // record says 0 as the RPDO does, never the ramp.
        let (mut j, d) = cia402("fault_reaction = \"ramp\"\nramp_s = 0.01");
        let mut k = cia402_up(&mut j, &d, 0);
        let mut pushed = false;
        for n in 0..3 {
            let (out, _, t) = cia402_cycle_at((&mut j, &d), k, OperationEnabled, n);
            k += 1;
            assert_eq!(out.record.tau, f64::from(t) * d.nm_per_unit());
            pushed |= t != 0;
        }
        assert!(pushed, "the torque is not zero before the fault");
        for _ in 0..20 {
            let (out, _, t) = cia402_cycle_at((&mut j, &d), k, FaultReactionActive, 2);
            k += 1;
            assert_eq!(out.record.fault_code, 18);
            assert_eq!((t, out.record.tau), (0, 0.0));
        }
    }

    #[test]
    fn a_reset_in_the_drives_fault_reaction_sends_the_edge_once_in_fault_or_faults() {
        use crate::canopen::cia402::PowerState::{Fault as InFault, FaultReactionActive};
        // The drive reacts to a fault of its own; a reset is accepted
        // meanwhile. Then (a) Fault, the edge taken: up and running
        // again; (b) Fault for good: code 18 within the transition time
        // (state_change_timeout_s = 0.5 s, 500 cycles), and a second
        // reset is not "nothing to reset".
        for takes_the_edge in [true, false] {
            let (mut j, d) = cia402("fault_reaction = \"zero\"");
            let mut k = cia402_up(&mut j, &d, 0);
            for _ in 0..2 {
                cia402_cycle((&mut j, &d), k, FaultReactionActive);
                k += 1;
            }
            assert_eq!(j.monitor().fault().map(|f| f.code()), Some(18));
            assert_eq!(j.reset(), Ok(()));
            for _ in 0..3 {
                let (_, cw, t) = cia402_cycle((&mut j, &d), k, FaultReactionActive);
                assert_eq!((cw & 0x80, t), (0, 0));
                k += 1;
            }
            let mut edges = 0;
            let mut faulted_after = None;
            for n in 0..3000 {
                let (_, cw, _) = cia402_cycle((&mut j, &d), k, InFault);
                k += 1;
                edges += usize::from(cw & 0x80 != 0);
                if edges > 0 && takes_the_edge {
                    break;
                }
                if j.monitor().state() == DaemonState::Fault {
                    faulted_after = Some(n);
                    break;
                }
            }
            assert!(edges > 0, "no fault-reset edge");
            if takes_the_edge {
                cia402_up(&mut j, &d, k);
                assert_eq!(j.monitor().fault(), None);
            } else {
                assert!(faulted_after.is_some_and(|n| n <= 500), "{faulted_after:?}");
                assert_eq!(j.monitor().fault().map(|f| f.code()), Some(18));
                assert_ne!(j.reset(), Err(crate::safety::ResetRefused::NotFaulted));
            }
        }
    }

    #[test]
    fn an_answers_halves_may_straddle_a_cycle() {
        let mut j = odrive();
        let l = *j.layouts();
        j.asked();
        let [a, b] = net_ft(&l, 1);
        assert_eq!(j.accept(&estimates(&l, 0.0), None), Ok(Accepted::Encoder));
        assert_eq!(j.accept(&a, None), Ok(Accepted::Partial));
        assert_eq!(j.accept(&b, None), Ok(Accepted::Force));
        j.cycle(0, None, false, None, true).unwrap();
        // The next answer's first half before the cycle, its second after.
        j.asked();
        let [a, b] = net_ft(&l, 2);
        assert_eq!(j.accept(&estimates(&l, 0.0), None), Ok(Accepted::Encoder));
        assert_eq!(j.accept(&a, None), Ok(Accepted::Partial));
        j.cycle(1, None, false, None, true).unwrap();
        assert_eq!(j.accept(&b, None), Ok(Accepted::Force));
        assert_eq!(j.refused(), Refused::default());
    }

    #[test]
    fn more_answers_than_requests_are_refused_and_a_few_fault_the_joint() {
        let mut j = odrive();
        let l = *j.layouts();
        let enc = |q_rad| estimates(&l, q_rad);
        let force = |counter| net_ft(&l, counter);
        let unasked = |id| Err(WireError::Unasked { id });
        let q = |j: &JointLoop| j.fresh_encoder.map(|(e, _, _)| e.position_rad);
        // Nothing asked yet: an answer to nothing.
        assert_eq!(j.accept(&enc(0.1), None), unasked(l.encoder.msg.id));
        j.asked();
        assert_eq!(j.accept(&enc(0.1), None), Ok(Accepted::Encoder));
        let [a, b] = force(1);
        assert_eq!(j.accept(&a, None), Ok(Accepted::Partial));
        assert_eq!(j.accept(&b, None), Ok(Accepted::Force));
        let out = j.cycle(0, None, false, None, true).unwrap();
        assert_eq!((out.record.fault_code, j.refused().counter), (0, 1));
        // Two requests out before their answers (a device a period late):
        // both answers are taken, the newer is the sample; a third is
        // refused, the force's at its first half.
        j.asked();
        j.asked();
        assert_eq!(j.accept(&enc(0.1001), None), Ok(Accepted::Encoder));
        assert_eq!(j.accept(&enc(0.1002), None), Ok(Accepted::Encoder));
        assert!(q(&j).is_some_and(|q| (q - 0.1002).abs() < 1e-6)); // float32 turns
        for k in [2, 3] {
            let [a, b] = force(k);
            assert_eq!(j.accept(&a, None), Ok(Accepted::Partial));
            assert_eq!(j.accept(&b, None), Ok(Accepted::Force));
        }
        let [a, _] = force(4);
        assert_eq!(j.accept(&a, None), unasked(a.id));
        assert_eq!(j.accept(&enc(0.1003), None), unasked(l.encoder.msg.id));
        // The encoder's second refusal within the window faults the joint.
        let out = j.cycle(1, None, false, None, true).unwrap();
        assert_eq!(out.record.fault_code, 15);
        let fault = j.monitor().fault().unwrap().to_string();
        assert!(fault.contains("more answers than requests"), "{fault}");
    }

    #[test]
    fn watchdog_ticks_send_nothing_and_leave_the_torque_counter_alone() {
        let mut j = joint();
        samples(&mut j, 0.0, 1);
        let out = j.cycle(0, None, false, None, true).unwrap();
        assert_eq!(torque_counter(&j, &out), 1);
        // Within the staleness limit: running, and silent.
        for _ in 0..3 {
            assert_eq!(j.cycle(1, None, false, None, false).unwrap().torque, None);
        }
        // A drive checking the counter sees the next frame, not a jump.
        samples(&mut j, 0.0, 2);
        let out = j.cycle(1, None, false, None, true).unwrap();
        assert_eq!(torque_counter(&j, &out), 2);
    }

    #[test]
    fn the_torque_checked_and_recorded_is_the_one_on_the_wire() {
        // A drive taking int16 mNm: the record and the frame agree, at
        // the signal's resolution.
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let text = std::fs::read_to_string(root.join("config/vcan.toml")).unwrap();
        let cfg = RawDaemon::parse(&text).unwrap().validate(root).unwrap();
        let mut joint = cfg.joints[0].clone();
        joint.layouts.torque.torque = crate::wire::Signal {
            scale: 0.001,
            ..crate::wire::Signal::plain(0, 16, crate::wire::Kind::Signed)
        };
        let mut j = JointLoop::new(&joint, T);
        let mut taus = Vec::new();
        for k in 1..20u64 {
            samples(&mut j, 1e-5 * k as f64, k);
            let out = j.cycle(k, None, false, None, true).unwrap();
            let sent = j.layouts().torque.decode(&out.torque.unwrap()).unwrap();
            assert_eq!(out.record.tau, sent.torque_nm);
            assert_eq!(j.last_tau(), sent.torque_nm);
            taus.push(out.record.tau);
        }
        assert!(taus.iter().any(|t| t.abs() > 0.01), "{taus:?}");
        assert!(
            taus.iter()
                .all(|t| ((t * 1000.0).round() - t * 1000.0).abs() < 1e-9)
        );
    }

    #[test]
    fn staleness_in_time_by_the_kernels_clock() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let text = std::fs::read_to_string(root.join("config/vcan.toml")).unwrap();
        let cfg = RawDaemon::parse(&text).unwrap().validate(root).unwrap();
        let mut joint = cfg.joints[0].clone();
        joint.safety.encoder_stale_s = Some(0.005);
        let mut j = JointLoop::new(&joint, T);
        let t0 = SystemTime::UNIX_EPOCH + std::time::Duration::from_secs(1_700_000_000);
        let at = |ms: u64| Some(t0 + std::time::Duration::from_millis(ms));
        samples_at(&mut j, 0.0, 1, at(0));
        j.cycle(0, at(1), false, None, true).unwrap();
        assert_eq!(j.monitor().state(), DaemonState::Running);
        // 4 ms without an encoder sample: still fresh; 6 ms: a fault,
        // though only 2 cycles (of the 500 allowed) have passed.
        j.cycle(1, at(4), false, None, false).unwrap();
        assert_eq!(j.monitor().state(), DaemonState::Running);
        j.cycle(1, at(6), false, None, false).unwrap();
        let fault = j.monitor().fault().unwrap();
        assert_eq!(
            (fault.code(), fault.to_string()),
            (4, "no fresh encoder sample for 0.006 s".to_owned())
        );
    }

    #[test]
    fn a_wall_clock_step_cannot_switch_the_speed_check_off() {
        // Sample 1 at 0 rad, the next cycle sample 2 (counter + 1) at
        // 1.5 rad, stamped 10 s later (an NTP or manual step of
        // CLOCK_REALTIME) or 1 ms later: a jump in one cycle either way.
        let t0 = SystemTime::UNIX_EPOCH + std::time::Duration::from_secs(1_700_000_000);
        for later in [
            std::time::Duration::from_secs(10),
            std::time::Duration::from_millis(1),
        ] {
            let mut j = joint();
            samples_at(&mut j, 0.0, 1, Some(t0));
            j.cycle(0, Some(t0), false, None, true).unwrap();
            assert_eq!(j.monitor().state(), DaemonState::Running);
            samples_at(&mut j, 1.5, 2, Some(t0 + later));
            let out = j.cycle(1, Some(t0 + later), false, None, true).unwrap();
            assert!(
                // 1.5 rad over at most 3 periods and the time a sample
                // may have queued (QUEUED_MAX_S): over 14 rad/s.
                matches!(j.monitor().fault(), Some(Fault::VelocityLimit(v)) if v >= 14.0),
                "{later:?}: {:?}",
                j.monitor().fault()
            );
            let sent = j.layouts().torque.decode(&out.torque.unwrap()).unwrap();
            assert_eq!((sent.torque_nm, sent.enable), (0.0, false));
        }
        // Stepped back: the jump is taken over one period, a fault too.
        let mut j = joint();
        samples_at(&mut j, 0.0, 1, Some(t0));
        j.cycle(0, Some(t0), false, None, true).unwrap();
        let back = t0 - std::time::Duration::from_secs(10);
        samples_at(&mut j, 0.01, 2, Some(back));
        j.cycle(1, Some(back), false, None, true).unwrap();
        assert_eq!(j.monitor().fault(), Some(Fault::VelocityLimit(10.0)));
    }

    #[test]
    fn a_late_timer_loop_does_not_read_a_true_motion_as_too_fast() {
        // The loop woke 199 periods late and skipped them: the encoder
        // moved 0.2 rad at 1 rad/s meanwhile (a slow simulator: its
        // counter + 1, 200 ms on the kernel's clock). Bounded by the
        // cycles alone (2 + 1 of them, and QUEUED_MAX_S) that would read
        // 1.9 rad/s, over velocity_max = 1.5.
        let t0 = SystemTime::UNIX_EPOCH + std::time::Duration::from_secs(1_700_000_000);
        for skipped in [199, 0] {
            let mut j = joint();
            let mut limits = *j.monitor().limits();
            limits.velocity_max = 1.5;
            j.monitor = Monitor::new(limits, j.period_s);
            samples_at(&mut j, 0.0, 1, Some(t0));
            j.cycle(0, Some(t0), false, None, true).unwrap();
            j.skipped(skipped);
            let later = t0 + std::time::Duration::from_millis(200);
            samples_at(&mut j, 0.2, 2, Some(later));
            j.cycle(1, Some(later), true, None, true).unwrap();
            let fault = j.monitor().fault();
            if skipped > 0 {
                assert_eq!(fault, None);
            } else {
                assert!(matches!(fault, Some(Fault::VelocityLimit(_))), "{fault:?}");
            }
        }
    }

    #[test]
    fn a_wall_clock_step_back_cannot_skip_the_staleness_in_time() {
        // encoder_stale_s = 5 ms (500 cycles by count): the wall clock
        // stepped back 10 s after the last sample; the encoder then
        // falls silent. The cycles that passed age it: a fault at the
        // sixth, not 10 s later.
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let text = std::fs::read_to_string(root.join("config/vcan.toml")).unwrap();
        let cfg = RawDaemon::parse(&text).unwrap().validate(root).unwrap();
        let mut joint = cfg.joints[0].clone();
        joint.safety.encoder_stale_s = Some(0.005);
        joint.safety.force_stale_s = Some(0.005);
        let mut j = JointLoop::new(&joint, T);
        let t0 = SystemTime::UNIX_EPOCH + std::time::Duration::from_secs(1_700_000_000);
        samples_at(&mut j, 0.0, 1, Some(t0));
        j.cycle(0, Some(t0), false, None, true).unwrap();
        assert_eq!(j.monitor().state(), DaemonState::Running);
        let back = t0 - std::time::Duration::from_secs(10);
        let mut faulted_at = None;
        for k in 1..=20u64 {
            let now = back + std::time::Duration::from_millis(k);
            j.cycle(k, Some(now), false, None, false).unwrap();
            if faulted_at.is_none() && j.monitor().state() == DaemonState::Fault {
                faulted_at = Some(k);
            }
        }
        assert_eq!(faulted_at, Some(6), "{:?}", j.monitor().fault());
        assert!(matches!(
            j.monitor().fault(),
            Some(Fault::StaleFor {
                input: InputKind::Encoder,
                age_s
            }) if (age_s - 0.006).abs() < 1e-9
        ));
    }

    #[test]
    fn the_speed_check_takes_the_kernels_time_or_the_bounded_counter_steps() {
        // 6 mm between samples 1 and 3, received 2 ms apart: 3 rad/s,
        // under the 4 rad/s limit.
        let t0 = SystemTime::UNIX_EPOCH + std::time::Duration::from_secs(1_700_000_000);
        let ms = |n: u64| Some(t0 + std::time::Duration::from_millis(n));
        let mut j = joint();
        samples_at(&mut j, 0.0, 1, ms(0));
        j.cycle(0, None, false, None, true).unwrap();
        samples_at(&mut j, 0.006, 3, ms(2));
        j.cycle(1, None, false, None, true).unwrap();
        assert_eq!(j.monitor().state(), DaemonState::Running);
        assert_eq!(j.refused().lost, 2, "one encoder and one force sample");
        // A forged sample 0.3 rad on with a consistent counter, received
        // right after the live one: a jump in one period, 300 rad/s, a
        // fault, whatever its counter could have claimed.
        samples_at(&mut j, 0.006, 4, ms(3));
        j.cycle(2, None, false, None, true).unwrap();
        samples_at(&mut j, 0.306, 5, ms(3));
        j.cycle(3, None, false, None, true).unwrap();
        assert_eq!(
            j.monitor().fault().map(|f| f.code()),
            Some(7),
            "{:?}",
            j.monitor().fault()
        );
        // A burst: samples 1 … 3 received 10 µs apart, the loop taking
        // the first and then the newest: 2 mm over the two periods the
        // counter steps account for, 1 rad/s, not a jump.
        let mut j = joint();
        let us = |n: u64| Some(t0 + std::time::Duration::from_micros(n));
        samples_at(&mut j, 0.0, 1, us(0));
        j.cycle(0, None, false, None, true).unwrap();
        samples_at(&mut j, 0.001, 2, us(10));
        samples_at(&mut j, 0.002, 3, us(20));
        j.cycle(1, None, false, None, true).unwrap();
        assert_eq!(j.monitor().state(), DaemonState::Running);
    }
}
