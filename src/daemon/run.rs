//! Running the loop on a bus. The cycle itself is [`JointLoop::cycle`];
//! this module waits for frames, decides when a cycle happens, sends what
//! it produces, and hands the records to a lock-free queue that a non-RT
//! thread drains. Nothing here allocates once the loop runs, but for
//! reopening a failed bus.
//!
//! A bus that fails never ends the loop: a send or receive error that is
//! not transient (the interface down or gone, the socket closed) latches
//! a bus fault in every joint, and the loop keeps running at its period,
//! trying to send zero torque with enable off and its fault status each
//! cycle, reopening the bus every [`REOPEN_EVERY`] until it works again;
//! the fault stays latched until a reset. Only a stop request ends it.

use super::{Accepted, JointLoop, Record, Refused, WARNING_SOURCES};
use crate::bus::{Bus, BusError, ErrorKind, Event};
use crate::canopen::SyncProducer;
use crate::config::daemon::{FaultScope, MAX_JOINTS, TriggerSample};
use crate::safety::{BusFault, Fault, ResetRefused, TareRefused};
use crate::wire::{DaemonState, Frame, Telemetry};
use crossbeam::queue::ArrayQueue;
use hdrhistogram::Histogram;
use nix::sys::time::TimeSpec;
use nix::time::{ClockId, ClockNanosleepFlags, clock_gettime, clock_nanosleep};
use std::sync::atomic::{AtomicBool, AtomicU8, AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// Why the loop ended other than by a stop request.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// A frame could not be encoded (a layout cannot hold zero torque).
    #[error("encoding: {0}")]
    Wire(#[from] crate::wire::WireError),
}

/// What the loop tells the non-RT side, through a lock-free queue.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum LoopEvent {
    /// Joint `joint` latched `fault`.
    Fault {
        /// Index of the joint.
        joint: usize,
        /// Why.
        fault: Fault,
        /// The cycle it latched in.
        cycle: u64,
        /// The inputs of that cycle: q_s [rad] and f [Nm].
        q_s: f64,
        /// [Nm].
        f: f64,
        /// The torque sent in the cycle before [Nm].
        tau_before: f64,
    },
    /// A reset request cleared joint `joint`'s fault.
    ResetDone {
        /// Index of the joint.
        joint: usize,
        /// Who asked.
        by: ResetBy,
    },
    /// Periodic statistics: cycles so far and the latency quantiles [µs].
    Stats {
        /// Cycles run.
        cycles: u64,
        /// Timer ticks missed so far.
        missed_ticks: u64,
        /// p50, p99, p99.9 and max latency [µs].
        latency_us: [f64; 4],
    },
    /// Joint `joint`'s drive or sensor raised warning bits in its status
    /// (`drive.status_warning`, `sensor.status_warning`) or in a watched
    /// message.
    Warning {
        /// Index of the joint.
        joint: usize,
        /// Where: `drive status`, `sensor status` or the watched message.
        from: &'static str,
        /// The warning bits set now.
        bits: u64,
        /// The cycle they rose in.
        cycle: u64,
    },
    /// A live reload's gains and limits reached joint `joint` at the
    /// start of cycle `cycle`, or were refused (the key named: a limit
    /// looser than the running one).
    Retuned {
        /// Index of the joint.
        joint: usize,
        /// The cycle.
        cycle: u64,
        /// Why not, if not.
        refused: Option<&'static str>,
    },
    /// A tare request (SIGUSR2) for joint `joint`: its sensor's `tare`
    /// frames were sent, or why not.
    Tare {
        /// Index of the joint.
        joint: usize,
        /// The cycle.
        cycle: u64,
        /// Why not, if not.
        refused: Option<TareRefused>,
    },
    /// A reset request was refused for joint `joint`.
    ResetRefused {
        /// Index of the joint.
        joint: usize,
        /// Why.
        why: ResetRefused,
        /// Who asked.
        by: ResetBy,
    },
}

/// Where a reset request came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ResetBy {
    /// SIGUSR1 ([`Control::reset`]): the whole arm.
    Signal,
    /// A joint's reset frame (`realtime.reset_by_frame`).
    Frame,
}

impl std::fmt::Display for ResetBy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            ResetBy::Signal => "SIGUSR1",
            ResetBy::Frame => "reset frame",
        })
    }
}

/// Sends every frame of `frames`, on after a failure; the first error.
fn send_all<'f, B: Bus>(
    bus: &mut B,
    frames: impl Iterator<Item = &'f Frame>,
) -> Result<(), BusError> {
    let mut first = Ok(());
    for f in frames {
        if let Err(e) = bus.send(f) {
            first = first.and(Err(e));
        }
    }
    first
}

/// How often a failed bus is reopened while it keeps failing.
pub const REOPEN_EVERY: Duration = Duration::from_millis(100);

/// When a frame event reached the kernel, as an `Instant` (now if the bus
/// does not say): where the latency of the cycle it triggers starts.
fn received_at(event: Option<&Event>) -> Instant {
    let now = Instant::now();
    match event {
        Some(Event::Frame(_, Some(at))) => std::time::SystemTime::now()
            .duration_since(*at)
            .ok()
            .and_then(|ago| now.checked_sub(ago))
            .unwrap_or(now),
        _ => now,
    }
}

/// Timer mode: the ticks after `tick` whose sample deadline had passed at
/// `now` (all on CLOCK_MONOTONIC): those the loop, held up, will skip,
/// counted as the end of its cycle counts them.
fn ticks_passed(now: Duration, tick: Duration, deadline: Duration, period: Duration) -> u64 {
    // Tick k (k >= 1) is skipped once now > tick + k * period + deadline.
    now.checked_sub(tick.saturating_add(deadline))
        .and_then(|late| {
            late.as_nanos()
                .saturating_sub(1)
                .checked_div(period.as_nanos())
        })
        .map_or(0, |k| u64::try_from(k).unwrap_or(u64::MAX))
}

/// Joints as the bits of a mask, bit i for joint i: a loop serves at most
/// [`MAX_JOINTS`].
type JointMask = u64;

/// The mask of the joints whose flag is set.
fn mask(flags: &[bool]) -> JointMask {
    flags
        .iter()
        .take(MAX_JOINTS)
        .enumerate()
        .filter(|(_, f)| **f)
        .fold(0, |m, (i, _)| m | 1 << i)
}

/// The mask of joint `i` alone (none past [`MAX_JOINTS`]).
fn bit(i: usize) -> JointMask {
    u32::try_from(i)
        .ok()
        .and_then(|i| JointMask::from(1u8).checked_shl(i))
        .unwrap_or(0)
}

/// Whether joint `i` is in `mask`.
fn has(mask: JointMask, i: usize) -> bool {
    u32::try_from(i)
        .ok()
        .and_then(|i| mask.checked_shr(i))
        .is_some_and(|m| m & 1 == 1)
}

/// Cycles between two [`LoopEvent::Stats`]: 10 s at 1 kHz.
pub const STATS_EVERY: u64 = 10_000;

/// At most this many frames already queued are read before a cycle
/// ([`BusLoop::run`]): a flood of the loop's own identifiers cannot hold
/// the cycle up.
pub const DRAIN_MAX: usize = 64;

/// Shared between the loop and the rest of the process: requests in,
/// state and events out. Lock-free, fixed size.
#[derive(Debug)]
pub struct Control {
    /// Set to end the loop (SIGTERM, SIGINT).
    pub stop: AtomicBool,
    /// Set to request a fault reset (SIGUSR1); the loop clears it.
    pub reset: AtomicBool,
    /// Set to request a tare of the faulted joints' sensors (SIGUSR2);
    /// the loop clears it.
    pub tare: AtomicBool,
    /// Cycles run so far.
    pub cycles: AtomicU64,
    /// Cycles and watchdog ticks run so far: it advances while the loop
    /// does, whatever the joints' state, and is what the systemd watchdog
    /// watches.
    pub ticks: AtomicU64,
    /// The least healthy joint's state ([`DaemonState`] as u8).
    pub state: AtomicU8,
    /// Events for the log.
    pub events: ArrayQueue<LoopEvent>,
    /// A live reload's new gains and limits, taken at the next cycle.
    pub retune: ArrayQueue<Retune>,
}

/// New gains and limits for one joint, from a live reload (SIGHUP).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Retune {
    /// Index of the joint.
    pub joint: usize,
    /// Its gains.
    pub gains: crate::control::Gains,
    /// Its limits: at least as strict as the running ones.
    pub safety: crate::config::daemon::Safety,
}

impl Default for Control {
    fn default() -> Control {
        Control {
            stop: AtomicBool::new(false),
            reset: AtomicBool::new(false),
            tare: AtomicBool::new(false),
            cycles: AtomicU64::new(0),
            ticks: AtomicU64::new(0),
            state: AtomicU8::new(DaemonState::Starting as u8),
            events: ArrayQueue::new(256),
            retune: ArrayQueue::new(MAX_JOINTS),
        }
    }
}

/// Latency statistics of a run [ns], recorded without allocation.
#[derive(Clone, Debug)]
pub struct Timing {
    /// From the trigger frame's arrival (frame mode) or the tick (timer
    /// mode) to the torque frame's send.
    pub latency_ns: Histogram<u64>,
    /// Timer mode: how late the loop woke after each tick.
    pub wakeup_ns: Histogram<u64>,
    /// Timer mode: from the tick's SYNC (or the wake-up, without one) to
    /// the arrival of the last sample awaited, in cycles that got them all
    /// after it: a CiA 402 drive's SYNC → TPDO.
    pub answer_ns: Histogram<u64>,
    /// Timer mode: from that arrival to the end of the cycle's sends: the
    /// daemon's TPDO → RPDO.
    pub turnaround_ns: Histogram<u64>,
}

impl Default for Timing {
    fn default() -> Timing {
        // 1 ns … 10 s at 3 significant digits: a fixed table, no growth.
        let h = || {
            Histogram::new_with_bounds(1, 10_000_000_000, 3)
                .unwrap_or_else(|_| unreachable!("valid bounds"))
        };
        Timing {
            latency_ns: h(),
            wakeup_ns: h(),
            answer_ns: h(),
            turnaround_ns: h(),
        }
    }
}

impl Timing {
    /// p50, p99, p99.9 and max of a histogram [µs], for the log.
    pub fn summary(h: &Histogram<u64>) -> String {
        if h.is_empty() {
            return "no samples".to_owned();
        }
        let us = |q: f64| h.value_at_quantile(q) as f64 / 1e3;
        format!(
            "p50 {:.1} µs, p99 {:.1} µs, p99.9 {:.1} µs, max {:.1} µs ({} samples)",
            us(0.5),
            us(0.99),
            us(0.999),
            h.max() as f64 / 1e3,
            h.len()
        )
    }
}

/// Counters of a run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RunStats {
    /// Cycles run.
    pub cycles: u64,
    /// Watchdog ticks after silence (frame mode), or cycles run with the
    /// samples late (timer mode).
    pub silent_cycles: u64,
    /// Records the queue had no room for.
    pub dropped_records: u64,
    /// Frames for no joint.
    pub foreign_frames: u64,
    /// Sends that failed and were retried next cycle.
    pub send_retries: u64,
    /// Sends and receives that failed for good (interface down or gone):
    /// each a bus fault.
    pub bus_errors: u64,
    /// Times the bus was opened again after failing.
    pub reopened: u64,
    /// Timer ticks skipped by overrunning cycles.
    pub missed_ticks: u64,
    /// Trigger samples replaced by a newer one before a cycle used them:
    /// the loop had fallen behind its inputs.
    pub superseded: u64,
    /// Frames refused by the joints (wrong length, bad counter, bad
    /// value) and frames lost (counter jumps), all joints together.
    pub refused: Refused,
    /// Times a drive raised warning bits, all joints together.
    pub warnings: u64,
}

/// The loop over a bus, in `frame` mode ([`BusLoop::run`]) or `timer`
/// mode ([`BusLoop::run_timer`]).
pub struct BusLoop<'a, B> {
    /// The bus.
    pub bus: B,
    /// The joints, one loop for all.
    pub joints: Vec<JointLoop>,
    /// Where records go.
    pub records: &'a ArrayQueue<Record>,
    /// Counters.
    pub stats: RunStats,
    /// A send that failed for lack of buffers: the monitor hears of it in
    /// the next cycle.
    pub pending: Option<BusFault>,
    /// Latencies.
    pub timing: Timing,
    /// When the bus was last reopened after a failure.
    last_reopen: Option<Instant>,
    /// The SYNC sent each tick in timer mode: it also follows the
    /// zero-torque frames at the stop (synchronous PDOs act at a SYNC).
    sync: Option<SyncProducer>,
    /// Which joints a fault stops (`realtime.fault_scope`; `arm` unless
    /// set).
    pub fault_scope: FaultScope,
    /// The joints whose reset frame came since the last cycle.
    reset_frames: JointMask,
    /// Every how many cycles a stepping joint sends its telemetry frame
    /// (`telemetry.bus`, at `telemetry.decimation`); none if `None`.
    pub telemetry_every: Option<u64>,
}

impl<'a, B: Bus> BusLoop<'a, B> {
    /// The joints' refused-frame counts, added up.
    pub fn refused(&self) -> Refused {
        self.joints
            .iter()
            .map(JointLoop::refused)
            .fold(Refused::default(), |a, r| Refused {
                length: a.length.saturating_add(r.length),
                counter: a.counter.saturating_add(r.counter),
                value: a.value.saturating_add(r.value),
                crc: a.crc.saturating_add(r.crc),
                lost: a.lost.saturating_add(r.lost),
            })
    }

    /// A loop over `bus` for `joints`, its records going to `records`.
    pub fn new(bus: B, joints: Vec<JointLoop>, records: &'a ArrayQueue<Record>) -> BusLoop<'a, B> {
        BusLoop {
            bus,
            joints,
            records,
            stats: RunStats::default(),
            pending: None,
            timing: Timing::default(),
            last_reopen: None,
            sync: None,
            fault_scope: FaultScope::Arm,
            reset_frames: 0,
            telemetry_every: None,
        }
    }

    /// The loop as `config` says beyond its joints: the fault scope and
    /// the telemetry frames.
    pub fn configured(mut self, config: &crate::config::DaemonConfig) -> Self {
        self.fault_scope = config.fault_scope;
        self.telemetry_every = config
            .telemetry_bus
            .then_some(u64::from(config.telemetry_decimation));
        self
    }

    /// `frame` mode: a cycle runs when every joint's `trigger` sample has
    /// arrived. Before it runs, the frames already queued are read too
    /// (at most [`DRAIN_MAX`]), so a loop held up by its machine acts on
    /// the newest samples instead of working through old ones; a trigger
    /// sample superseded that way is counted and makes the cycle a
    /// deadline miss (the loop is behind its inputs). After `silence` (a
    /// period) without a trigger, a watchdog tick runs instead: the
    /// monitor ages the inputs, so a silent bus faults to zero torque
    /// within the staleness bound, while the controller does not advance
    /// (a slow but live servo stays in lock-step). Runs until `stop` is
    /// set or `max_cycles` cycles have run; on the way out every joint is
    /// stopped and zero torque sent.
    pub fn run(
        &mut self,
        control: &Control,
        silence: Duration,
        trigger: TriggerSample,
        max_cycles: Option<u64>,
    ) -> Result<RunStats, RunError> {
        let stop = &control.stop;
        let mut triggered = vec![false; self.joints.len()];
        let mut bus_fault: Option<BusFault> = None;
        let mut last_cycle = Instant::now();
        let mut trigger_at = last_cycle;
        // The periods since the last cycle already told the joints.
        let mut skipped = 0u64;
        while !stop.load(Ordering::Relaxed) && max_cycles.is_none_or(|m| self.stats.cycles < m) {
            let left = silence.saturating_sub(last_cycle.elapsed());
            let event = self.receive(left);
            // The periods of the monotonic clock that passed without a
            // cycle (a loop held up by its machine), counted before the
            // frames read after them are taken: the kernel's times between
            // the samples may span them, as in timer mode
            // ([`JointLoop::skipped`]), so that a true motion over them is
            // not read as too fast.
            let periods = last_cycle
                .elapsed()
                .as_nanos()
                .checked_div(silence.as_nanos())
                .map_or(0, |p| u64::try_from(p).unwrap_or(u64::MAX));
            self.catch_up(periods.saturating_sub(1), &mut skipped);
            let was = triggered.iter().all(|&t| t);
            let stamp = received_at(event.as_ref());
            self.feed(event, trigger, &mut triggered, &mut bus_fault);
            let all = triggered.iter().all(|&t| t);
            if all && !was {
                trigger_at = stamp;
            }
            let silent = last_cycle.elapsed() >= silence;
            if all || silent {
                // At the deadline the joints whose sample came step, the
                // others miss this period (and their staleness ages).
                let any = triggered.iter().any(|&t| t);
                let behind = any && self.drain(trigger, &mut triggered, &mut bus_fault);
                if !all {
                    self.stats.silent_cycles = self.stats.silent_cycles.saturating_add(1);
                }
                let fault = bus_fault.take().or(self.pending.take());
                let since = all.then_some(trigger_at);
                self.cycle_from(fault, behind, mask(&triggered), false, control, since)
                    .map_err(|e| self.ended_by(control, e))?;
                triggered.iter_mut().for_each(|t| *t = false);
                last_cycle = Instant::now();
                skipped = 0;
            }
        }
        self.finish(control)
    }

    /// The loop in `timer` mode: at every tick of CLOCK_MONOTONIC (absolute
    /// sleeps, so no drift) send SYNC if configured, collect the samples
    /// until `sample_deadline` after the tick (and what is queued beyond
    /// the encoder samples, as in [`Self::run`]), run the cycle. A tick
    /// woken later than the sample deadline counts as a deadline miss, and
    /// so does each tick an overrunning cycle skips; a superseded sample
    /// is counted only (a sensor on its own clock may drift against ours).
    pub fn run_timer(
        &mut self,
        control: &Control,
        period: Duration,
        sample_deadline: Duration,
        sync: Option<SyncProducer>,
        max_cycles: Option<u64>,
    ) -> Result<RunStats, RunError> {
        let mut triggered = vec![false; self.joints.len()];
        let mut bus_fault: Option<BusFault> = None;
        let now = || {
            clock_gettime(ClockId::CLOCK_MONOTONIC)
                .map(Duration::from)
                .unwrap_or_default()
        };
        self.sync = sync;
        let stop = &control.stop;
        let mut tick = now().saturating_add(period);
        let mut missed_ticks = 0u64;
        while !stop.load(Ordering::Relaxed) && max_cycles.is_none_or(|m| self.stats.cycles < m) {
            // The ticks after this one the joints were told were skipped.
            let mut told = 0u64;
            let _ = clock_nanosleep(
                ClockId::CLOCK_MONOTONIC,
                ClockNanosleepFlags::TIMER_ABSTIME,
                &TimeSpec::from(tick),
            );
            let woke = now().saturating_sub(tick);
            let woke_ns = u64::try_from(woke.as_nanos()).unwrap_or(u64::MAX);
            self.timing.wakeup_ns.saturating_record(woke_ns);
            let mut late = woke > sample_deadline;
            if self.joints.iter().any(JointLoop::requests) {
                // An answer already here before this tick's requests go out
                // answered the last tick's, after its deadline: it is used
                // (the newest there is), and the cycle is a deadline miss,
                // so that a device that keeps answering a period late
                // faults the joint instead of adding a period of delay.
                self.catch_up(
                    ticks_passed(now(), tick, sample_deadline, period),
                    &mut told,
                );
                self.drain(TriggerSample::Encoder, &mut triggered, &mut bus_fault);
                late |= self.joints.iter().any(|j| j.requests() && j.sampled());
            }
            if let Some(sync) = &mut self.sync
                && let Err(e) = self.bus.send(&sync.frame())
                && e.kind() == ErrorKind::Fatal
            {
                self.bus_down();
            }
            // The devices' requests (a sensor's sample request, a drive's
            // RTR for its encoder frame), before the samples are awaited.
            let mut down = false;
            for j in &mut self.joints {
                match send_all(&mut self.bus, j.each_cycle()) {
                    // Only requests that went out are owed answers.
                    Ok(()) => j.asked(),
                    Err(e) => down |= e.kind() == ErrorKind::Fatal,
                }
            }
            if down {
                self.bus_down();
            }
            let asked = Instant::now();
            let mut answered_at = None;
            loop {
                let left = tick.saturating_add(sample_deadline).saturating_sub(now());
                if left.is_zero() || triggered.iter().all(|&t| t) {
                    break;
                }
                let event = self.receive(left);
                let stamp = received_at(event.as_ref());
                // A loop held up in its wait skips the ticks it overran:
                // counted before the frames read after them are taken.
                self.catch_up(
                    ticks_passed(now(), tick, sample_deadline, period),
                    &mut told,
                );
                self.feed(
                    event,
                    TriggerSample::Encoder,
                    &mut triggered,
                    &mut bus_fault,
                );
                self.await_answers(&mut triggered);
                if triggered.iter().all(|&t| t) {
                    answered_at = Some(stamp);
                }
            }
            self.catch_up(
                ticks_passed(now(), tick, sample_deadline, period),
                &mut told,
            );
            self.drain(TriggerSample::Encoder, &mut triggered, &mut bus_fault);
            self.await_answers(&mut triggered);
            let all = triggered.iter().all(|&t| t);
            if !all {
                self.stats.silent_cycles = self.stats.silent_cycles.saturating_add(1);
            }
            // A CiA 402 drive's joint steps on the TPDO answering the SYNC:
            // without it in time its cycle is a missed deadline and does
            // not step (the drive holds its last command, as synchronous
            // PDOs do); a streaming sensor on its own clock may just drift.
            // So does a joint whose devices answer requests.
            for (t, j) in triggered.iter_mut().zip(&self.joints) {
                *t |= !j.has_drive() && !j.requests();
            }
            let fault = bus_fault.take().or(self.pending.take());
            // The tick as an Instant, for the latency.
            let since = Instant::now().checked_sub(now().saturating_sub(tick));
            self.cycle_from(
                fault,
                late || missed_ticks > 0,
                mask(&triggered),
                true,
                control,
                since,
            )
            .map_err(|e| self.ended_by(control, e))?;
            // A sample queued before this SYNC went out answered an
            // earlier one, late: not this SYNC's answer.
            if let Some(at) = answered_at.filter(|&at| at >= asked) {
                let ns = |d: Duration| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX);
                let t = &mut self.timing;
                t.answer_ns
                    .saturating_record(ns(at.saturating_duration_since(asked)));
                t.turnaround_ns.saturating_record(ns(at.elapsed()));
            }
            triggered.iter_mut().for_each(|t| *t = false);
            tick = tick.saturating_add(period);
            missed_ticks = 0;
            while now() > tick.saturating_add(sample_deadline) {
                tick = tick.saturating_add(period);
                missed_ticks = missed_ticks.saturating_add(1);
                self.stats.missed_ticks = self.stats.missed_ticks.saturating_add(1);
            }
            self.catch_up(missed_ticks, &mut told);
        }
        self.finish(control)
    }

    /// `passed` periods of the monotonic clock went by without a cycle
    /// (a loop held up), of which `told` the joints know: they hear of the
    /// rest ([`JointLoop::skipped`]), so that the kernel's times of the
    /// samples read next may span them.
    fn catch_up(&mut self, passed: u64, told: &mut u64) {
        let unseen = passed.saturating_sub(*told);
        if unseen > 0 {
            self.joints.iter_mut().for_each(|j| j.skipped(unseen));
            *told = passed;
        }
    }

    /// A joint whose devices are asked each cycle is triggered only by
    /// every answer: the encoder's and the force sensor's.
    fn await_answers(&self, triggered: &mut [bool]) {
        for (t, j) in triggered.iter_mut().zip(&self.joints) {
            if j.requests() {
                *t = j.sampled();
            }
        }
    }

    /// Under "arm", the joint whose fault the arm takes: the first with a
    /// fault of its own, else the first faulted; `None` under "joint".
    fn arm_fault(&self) -> Option<usize> {
        if self.fault_scope != FaultScope::Arm {
            return None;
        }
        let own = |j: &JointLoop| {
            j.monitor()
                .fault()
                .is_some_and(|f| !matches!(f, Fault::Arm(_)))
        };
        self.joints.iter().position(own).or_else(|| {
            self.joints
                .iter()
                .position(|j| j.monitor().state() == DaemonState::Fault)
        })
    }

    /// A tare request (SIGUSR2): each joint's sensor tare frames, sent
    /// only where the monitor allows ([`crate::safety::Monitor::may_tare`]):
    /// faulted, the torque off, a fresh force within `tare_force_max`.
    fn tare_on_request(&mut self, control: &Control, n: u64) {
        if !control.tare.swap(false, Ordering::AcqRel) {
            return;
        }
        // A tare only with the torque off: a joint that may push is not
        // given a new zero under whatever force is on its sensor now.
        for (i, j) in self.joints.iter().enumerate() {
            let refused = if j.tare().next().is_none() {
                Err(TareRefused::NoTareFrames)
            } else {
                j.monitor().may_tare().and_then(|()| {
                    send_all(&mut self.bus, j.tare()).map_err(|_| TareRefused::NotSent)
                })
            }
            .err();
            let _ = control.events.push(LoopEvent::Tare {
                joint: i,
                cycle: n,
                refused,
            });
        }
    }

    /// Waits at most `timeout` for an event. A failed bus is a bus fault
    /// ([`Self::bus_down`]) and the wait is slept out, so that a bus that
    /// fails at once cannot make the loop spin.
    fn receive(&mut self, timeout: Duration) -> Option<Event> {
        match self.bus.recv(timeout) {
            Ok(e) => e,
            Err(e) => {
                if e.kind() == ErrorKind::Fatal {
                    self.bus_down();
                }
                std::thread::sleep(timeout);
                None
            }
        }
    }

    /// The bus failed for good: the joints hear of it next cycle (a bus
    /// fault, zero torque) and the bus is reopened, at most every
    /// [`REOPEN_EVERY`].
    fn bus_down(&mut self) {
        self.pending = Some(BusFault::Down);
        self.stats.bus_errors = self.stats.bus_errors.saturating_add(1);
        if self.last_reopen.is_none_or(|t| t.elapsed() >= REOPEN_EVERY) {
            self.last_reopen = Some(Instant::now());
            if self.bus.reopen().is_ok() {
                self.stats.reopened = self.stats.reopened.saturating_add(1);
            }
        }
    }

    /// The way out: every joint stopped, a last cycle (zero torque, state
    /// stopped), then zero-torque frames until each joint has sent its
    /// `safety.zero_repeat_cycles`, their counters advancing. Best effort:
    /// the other end may be gone.
    fn finish(&mut self, control: &Control) -> Result<RunStats, RunError> {
        for j in &mut self.joints {
            j.stop();
        }
        let _ = self.cycle(None, control);
        self.zeros(1)?;
        self.stats.refused = self.refused();
        Ok(self.stats)
    }

    /// A cycle that failed (a frame its layout could not encode) ends the
    /// loop the orderly way all the same, before its error is returned:
    /// every joint stopped, zero torque, `at_stop` ([`Self::finish`]).
    fn ended_by(&mut self, control: &Control, e: RunError) -> RunError {
        let _ = self.finish(control);
        e
    }

    /// Zero-torque frames with enable off for every joint, until each has
    /// sent its `safety.zero_repeat_cycles` counting `already` sent, their
    /// counters advancing; best effort (a joint whose frame cannot be
    /// encoded does not keep the others' from going out: the first such
    /// error is returned at the end). Also the way out of a loop that
    /// panicked: whatever broke, the drives get zero torque they accept.
    pub fn zeros(&mut self, already: u32) -> Result<(), RunError> {
        let mut first = Ok(());
        let repeat = self
            .joints
            .iter()
            .map(|j| j.monitor().limits().zero_repeat_cycles)
            .max()
            .unwrap_or(1);
        for _ in already..repeat {
            for j in &mut self.joints {
                match j.zero_frame() {
                    Ok(f) => {
                        let _ = self.bus.send(&f);
                    }
                    Err(e) => first = first.and(Err(e.into())),
                }
            }
            if let Some(sync) = &mut self.sync {
                let _ = self.bus.send(&sync.frame());
            }
        }
        // Then the devices' stop frames (an ODrive set idle, a sensor's
        // streaming stopped).
        for j in &self.joints {
            for f in j.at_stop() {
                let _ = self.bus.send(f);
            }
        }
        first
    }

    /// Hands one event to every joint; marks the joints whose `trigger`
    /// sample arrived, and counts a trigger sample that replaces one not
    /// used yet. Whether one was replaced.
    fn feed(
        &mut self,
        event: Option<Event>,
        trigger: TriggerSample,
        triggered: &mut [bool],
        bus_fault: &mut Option<BusFault>,
    ) -> bool {
        let mut superseded = false;
        match event {
            Some(Event::Frame(f, at)) => {
                let mut mine = false;
                for (i, (j, t)) in self.joints.iter_mut().zip(triggered.iter_mut()).enumerate() {
                    let accepted = j.accept(&f, at);
                    if accepted == Ok(Accepted::Reset) {
                        self.reset_frames |= 1 << i.min(MAX_JOINTS - 1);
                    }
                    if let Ok(a) = accepted
                        && matches!(
                            (a, trigger),
                            (Accepted::Encoder, TriggerSample::Encoder)
                                | (Accepted::Force, TriggerSample::Force)
                        )
                    {
                        superseded |= *t;
                        *t = true;
                    }
                    mine |= accepted != Ok(Accepted::NotMine);
                }
                if !mine {
                    self.stats.foreign_frames = self.stats.foreign_frames.saturating_add(1);
                }
            }
            Some(Event::Fault(b)) => *bus_fault = Some(b),
            None => {}
        }
        self.stats.superseded = self.stats.superseded.saturating_add(u64::from(superseded));
        superseded
    }

    /// Feeds the events already queued, at most [`DRAIN_MAX`]; whether a
    /// trigger sample was superseded. An error ends the draining: the
    /// cycle still runs, and the next wait reports the error if it stays.
    fn drain(
        &mut self,
        trigger: TriggerSample,
        triggered: &mut [bool],
        bus_fault: &mut Option<BusFault>,
    ) -> bool {
        let mut superseded = false;
        for _ in 0..DRAIN_MAX {
            let Ok(Some(event)) = self.bus.recv(Duration::ZERO) else {
                break;
            };
            superseded |= self.feed(Some(event), trigger, triggered, bus_fault);
        }
        superseded
    }

    fn cycle(&mut self, bus_fault: Option<BusFault>, control: &Control) -> Result<(), RunError> {
        self.cycle_from(bus_fault, false, u64::MAX, false, control, None)
    }

    /// Runs one cycle for every joint: those of `steps` (bit i for joint
    /// i) step, the others have a watchdog tick (no record, unless their
    /// state changes; a missed sample, counted; a missed deadline too if
    /// `missing_is_late`). Counted as a cycle if any joint steps; the
    /// records' latency is measured from `since`.
    fn cycle_from(
        &mut self,
        bus_fault: Option<BusFault>,
        deadline_missed: bool,
        steps: JointMask,
        missing_is_late: bool,
        control: &Control,
        since: Option<Instant>,
    ) -> Result<(), RunError> {
        let n = self.stats.cycles;
        let mut fatal = false;
        let arm = self.fault_scope == FaultScope::Arm;
        // A reload's gains and limits, at the cycle boundary.
        while let Some(r) = control.retune.pop() {
            if let Some(j) = self.joints.get_mut(r.joint) {
                let refused = j.retune(r.gains, r.safety).err();
                let _ = control.events.push(LoopEvent::Retuned {
                    joint: r.joint,
                    cycle: n,
                    refused,
                });
            }
        }
        // Under "arm" a fault of the last cycle reaches every joint before
        // a reset of this one is weighed: a reset asked at once is refused
        // for the whole arm (it is reset as one) while a joint that took
        // the fault only now has not sent it once: never the faulted joint
        // reset alone while the others run on, nor a fault cleared before
        // its status frame went out.
        let mut latched: JointMask = 0;
        if let Some(first) = self.arm_fault() {
            for (i, j) in self.joints.iter_mut().enumerate() {
                let before = j.monitor().state();
                if i == first || matches!(before, DaemonState::Fault | DaemonState::Stopped) {
                    continue;
                }
                j.latch(Fault::Arm(first));
                latched |= bit(i);
                let (q_s, f) = j.last_inputs();
                let _ = control.events.push(LoopEvent::Fault {
                    joint: i,
                    fault: Fault::Arm(first),
                    cycle: n,
                    q_s,
                    f,
                    tau_before: j.last_tau(),
                });
            }
        }
        let signalled = control.reset.swap(false, Ordering::AcqRel);
        let framed = std::mem::take(&mut self.reset_frames);
        if signalled || framed != 0 {
            let by = if signalled {
                ResetBy::Signal
            } else {
                ResetBy::Frame
            };
            // SIGUSR1 asks for every joint, a reset frame for its own; under
            // "arm" any request is the arm's, reset as one: all, or none
            // while a joint cannot be.
            let asked = if signalled || arm {
                JointMask::MAX
            } else {
                framed
            };
            let blocked = self.joints.iter().enumerate().position(|(i, j)| {
                has(latched, i)
                    || !matches!(
                        j.monitor().may_reset(),
                        Ok(()) | Err(ResetRefused::NotFaulted)
                    )
            });
            for (i, j) in self.joints.iter_mut().enumerate() {
                if !has(asked, i) {
                    continue;
                }
                // The tare after the reset follows the rule of every tare,
                // whatever `reset_with_force` lets the reset do: a soft
                // start enables under a hand, it does not make the hand the
                // sensor's zero.
                let tare = j.monitor().tare_force();
                let result = match blocked {
                    _ if has(latched, i) => Err(ResetRefused::JustLatched),
                    Some(b) if arm && b != i && j.monitor().may_reset().is_ok() => {
                        Err(ResetRefused::Arm(b))
                    }
                    _ => j.reset(),
                };
                if result.is_ok() {
                    // A device taken down on the fault is brought up again
                    // (its start frames; the watched messages say when it
                    // is: the joint waits in Starting), and a sensor tared
                    // if the force allows.
                    let tares = j.tare().filter(|_| tare.is_ok());
                    let _ = send_all(&mut self.bus, j.at_start().chain(tares));
                    if let Err(refused) = tare
                        && j.tare().next().is_some()
                    {
                        let _ = control.events.push(LoopEvent::Tare {
                            joint: i,
                            cycle: n,
                            refused: Some(refused),
                        });
                    }
                }
                let event = match result {
                    Ok(()) => LoopEvent::ResetDone { joint: i, by },
                    Err(why) => LoopEvent::ResetRefused { joint: i, why, by },
                };
                let _ = control.events.push(event);
            }
        }
        // After the resets: the arm's fault as they left it (none once
        // the arm is reset as one).
        let mut arm_fault = self.arm_fault();
        let mut worst = DaemonState::Running;
        control.ticks.fetch_add(1, Ordering::AcqRel);
        let now = Some(std::time::SystemTime::now());
        let step_any = (0..self.joints.len()).any(|i| has(steps, i));
        for (i, j) in self.joints.iter_mut().enumerate() {
            let step = has(steps, i);
            let late = deadline_missed || (missing_is_late && !step);
            let before = j.monitor().state();
            if let Some(first) = arm_fault.filter(|&f| f != i) {
                j.latch(Fault::Arm(first));
            }
            let mut warned = [0u64; WARNING_SOURCES];
            for (k, w) in warned.iter_mut().enumerate() {
                *w = j.warnings(k).map_or(0, |(_, bits)| bits);
            }
            let tau_before = j.last_tau();
            let out = j.cycle(n, now, late, bus_fault, step)?;
            let after = j.monitor().state();
            for (k, was) in warned.iter().enumerate() {
                if let Some((from, bits)) = j.warnings(k)
                    && bits & !was != 0
                {
                    self.stats.warnings = self.stats.warnings.saturating_add(1);
                    let _ = control.events.push(LoopEvent::Warning {
                        joint: i,
                        from,
                        bits,
                        cycle: n,
                    });
                }
            }
            if arm && after == DaemonState::Fault && before != DaemonState::Fault {
                // The joints after it take it in this cycle, those before
                // in the next.
                arm_fault = arm_fault.or(Some(i));
            }
            if after == DaemonState::Fault
                && before != DaemonState::Fault
                && let Some(fault) = j.monitor().fault()
            {
                let _ = control.events.push(LoopEvent::Fault {
                    joint: i,
                    fault,
                    cycle: n,
                    q_s: out.record.q_s,
                    f: out.record.f,
                    tau_before,
                });
            }
            worst = match (worst, after) {
                (DaemonState::Stopped, _) | (_, DaemonState::Stopped) => DaemonState::Stopped,
                (DaemonState::Fault, _) | (_, DaemonState::Fault) => DaemonState::Fault,
                (DaemonState::Starting, _) | (_, DaemonState::Starting) => DaemonState::Starting,
                _ => DaemonState::Running,
            };
            // Telemetry on the bus, decimated, from the cycles that step.
            let telemetry = self
                .telemetry_every
                .filter(|&every| step && n.is_multiple_of(every))
                .and(j.layouts().telemetry)
                .and_then(|t| {
                    t.encode(&Telemetry {
                        q_x: out.record.q_x,
                        tau_star: out.record.tau_star,
                        saturated: out.record.saturated,
                    })
                    .ok()
                });
            // A fault's frames to the devices (an ODrive set idle) follow
            // the first zero torque.
            let on_fault = j.on_fault().filter(|_| out.faulted);
            for frame in out
                .torque
                .iter()
                .chain(on_fault)
                .chain([&out.status])
                .chain(&telemetry)
            {
                match self.bus.send(frame) {
                    Ok(()) => {}
                    Err(e) if e.kind() == ErrorKind::Retry => {
                        self.stats.send_retries = self.stats.send_retries.saturating_add(1);
                        self.pending = self.pending.or(Some(BusFault::NoBuffers));
                    }
                    Err(_) => fatal = true,
                }
            }
            let mut record = out.record;
            record.joint = i;
            if let Some(t0) = since {
                let ns = u64::try_from(t0.elapsed().as_nanos()).unwrap_or(u64::MAX);
                record.latency_ns = ns;
                self.timing.latency_ns.saturating_record(ns);
            }
            // A watchdog tick has no record, unless the joint's state
            // changed in it (a fault after silence): that one is kept.
            if (step || after != before) && self.records.push(record).is_err() {
                self.stats.dropped_records = self.stats.dropped_records.saturating_add(1);
            }
        }
        // After the cycle: what a tare is weighed by is this cycle's
        // state and force.
        self.tare_on_request(control, n);
        if !step_any {
            control.state.store(worst as u8, Ordering::Release);
            if fatal {
                self.bus_down();
            }
            return Ok(());
        }
        self.stats.cycles = self.stats.cycles.saturating_add(1);
        if self.stats.cycles.is_multiple_of(STATS_EVERY) {
            let h = &self.timing.latency_ns;
            let us = |q: f64| h.value_at_quantile(q) as f64 / 1e3;
            let _ = control.events.push(LoopEvent::Stats {
                cycles: self.stats.cycles,
                missed_ticks: self.stats.missed_ticks,
                latency_us: [us(0.5), us(0.99), us(0.999), h.max() as f64 / 1e3],
            });
        }
        control.cycles.store(self.stats.cycles, Ordering::Release);
        control.state.store(worst as u8, Ordering::Release);
        if fatal {
            self.bus_down();
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bus::BusError;
    use crate::config::RawDaemon;
    use crate::config::daemon::Joint;
    use crate::daemon::Record;
    use crate::wire::{EncoderSample, ForceSample, Frame, FrameId, Layouts};
    use std::collections::VecDeque;
    use std::path::Path;

    /// A bus that plays a script: each entry is what one receive gets
    /// (`None`: nothing is queued, as after a timeout, which is waited
    /// out up to 20 ms).
    struct Scripted(VecDeque<Option<Frame>>);

    impl Bus for Scripted {
        fn send(&mut self, _: &Frame) -> Result<(), BusError> {
            Ok(())
        }

        fn recv(&mut self, timeout: Duration) -> Result<Option<Event>, BusError> {
            let next = self.0.pop_front().flatten();
            if next.is_none() {
                std::thread::sleep(timeout.min(Duration::from_millis(20)));
            }
            Ok(next.map(|f| Event::Frame(f, None)))
        }
    }

    fn encoder(l: &Layouts, counter: u64, q_rad: f64) -> Option<Frame> {
        let s = EncoderSample {
            position_rad: q_rad,
            velocity_rad_s: Some(0.0),
            status: 0,
            counter: Some(counter),
        };
        Some(l.encoder.encode(&s).unwrap())
    }

    fn force(l: &Layouts, counter: u64, f_nm: f64) -> Option<Frame> {
        let s = ForceSample {
            force_nm: f_nm,
            status: 0,
            counter: Some(counter),
        };
        Some(l.force.encode(&s).unwrap().0)
    }

    /// Runs `cycles` cycles of config/vcan.toml's joint (3 deadline misses
    /// in a row fault) on the script `f(layouts)`; the counters and records.
    fn play(
        trigger: TriggerSample,
        cycles: u64,
        f: impl Fn(&Layouts) -> Vec<Option<Frame>>,
    ) -> (RunStats, Vec<Record>) {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let text = std::fs::read_to_string(root.join("config/vcan.toml")).unwrap();
        let cfg = RawDaemon::parse(&text).unwrap().validate(root).unwrap();
        let joint = &cfg.joints[0];
        let records = ArrayQueue::new(64);
        let bus = Scripted(f(&joint.layouts).into());
        let mut l = BusLoop::new(bus, vec![JointLoop::new(joint, cfg.period_s)], &records);
        let control = Control::default();
        let stats = l
            .run(&control, Duration::from_secs(10), trigger, Some(cycles))
            .unwrap();
        (stats, std::iter::from_fn(|| records.pop()).collect())
    }

    #[test]
    fn a_loop_behind_its_inputs_acts_on_the_newest_and_misses_its_deadline() {
        // Two samples queued by the time each cycle runs.
        let (stats, records) = play(TriggerSample::Encoder, 4, |l| {
            (1..=4u64)
                .flat_map(|k| {
                    let (a, b) = (2 * k - 1, 2 * k);
                    [
                        force(l, a, 0.0),
                        encoder(l, a, 1e-4 * a as f64),
                        force(l, b, 0.0),
                        encoder(l, b, 1e-4 * b as f64),
                        None,
                    ]
                })
                .collect()
        });
        assert_eq!((stats.superseded, stats.silent_cycles), (4, 0), "{stats:?}");
        let q: Vec<f64> = records.iter().map(|r| r.q_s).collect();
        let newest: Vec<f64> = (1..=4).map(|k| 1e-4 * (2 * k) as f64).collect();
        assert_eq!(q[..4], newest);
        // Three cycles behind in a row: a fault, to zero torque.
        let faults: Vec<u8> = records.iter().map(|r| r.fault_code).collect();
        assert_eq!(faults[..4], [0, 0, 11, 11]);
        assert_eq!(records[2].tau, 0.0);
    }

    #[test]
    fn the_force_sample_can_trigger_the_cycle() {
        // The encoder's frame, nothing, then the force's: the encoder
        // trigger runs without the force, the force trigger with both.
        let script = |l: &Layouts| {
            vec![
                encoder(l, 1, 0.0),
                None,
                force(l, 1, 2.0),
                None,
                encoder(l, 2, 0.0),
                None,
                force(l, 2, 3.0),
                None,
            ]
        };
        let forces = |t| {
            let (stats, records) = play(t, 2, script);
            assert_eq!((stats.superseded, stats.silent_cycles), (0, 0));
            records[..2].iter().map(|r| r.f).collect::<Vec<_>>()
        };
        assert_eq!(forces(TriggerSample::Force), [2.0, 3.0]);
        assert_eq!(forces(TriggerSample::Encoder), [0.0, 2.0]);
    }

    /// config/vcan.toml's joint twice, the second's frames 0x20 above the
    /// first's, reset frames heard: the two joints and their loops.
    /// One cycle of a two-joint arm, both joints' samples numbered `k`,
    /// joint 1 at `qb` [rad] (joint 0 at 0), SIGUSR1 asked or not: the
    /// joints' states and the loop's events after it.
    fn arm_cycle(
        l: &mut BusLoop<'_, Scripted>,
        layouts: [&Layouts; 2],
        (k, qb): (u64, f64),
        reset: bool,
        control: &Control,
    ) -> (Vec<DaemonState>, Vec<LoopEvent>) {
        for (j, (layouts, q)) in layouts.into_iter().zip([0.0, qb]).enumerate() {
            for f in [force(layouts, k, 0.0), encoder(layouts, k, q)] {
                l.joints[j].accept(&f.unwrap(), None).unwrap();
            }
        }
        control.reset.store(reset, Ordering::Release);
        l.cycle_from(None, false, u64::MAX, false, control, None)
            .unwrap();
        let events: Vec<LoopEvent> = std::iter::from_fn(|| control.events.pop()).collect();
        let states: Vec<DaemonState> = l.joints.iter().map(|j| j.monitor().state()).collect();
        (states, events)
    }

    fn two_joints() -> (Joint, Joint, Vec<JointLoop>) {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let text = std::fs::read_to_string(root.join("config/vcan.toml"))
            .unwrap()
            .replacen("[realtime]", "[realtime]\nreset_by_frame = true", 1);
        let cfg = RawDaemon::parse(&text).unwrap().validate(root).unwrap();
        let a = cfg.joints[0].clone();
        let mut b = a.clone();
        b.layouts
            .each_message(|m| m.id = FrameId::standard(m.id.id.saturating_add(0x20)));
        let joints = vec![
            JointLoop::new(&a, cfg.period_s),
            JointLoop::new(&b, cfg.period_s),
        ];
        (a, b, joints)
    }

    /// Two joints of config/vcan.toml, joint 1's frames 0x20 above joint
    /// 0's, in one loop (frame mode, a 10 ms deadline) under `scope`,
    /// stopped after `cycles` stepping cycles (and 2 s at most) on the
    /// script `f(layouts of joint 0, of joint 1)`: the counters, the
    /// records and the loop.
    fn pair(
        scope: FaultScope,
        cycles: u64,
        f: impl Fn(&Layouts, &Layouts) -> Vec<Option<Frame>>,
    ) -> (RunStats, Vec<Record>, Vec<u64>) {
        let (a, b, joints) = two_joints();
        let records = ArrayQueue::new(256);
        let mut l = BusLoop::new(Scripted(f(&a.layouts, &b.layouts).into()), joints, &records);
        l.fault_scope = scope;
        let control = Control::default();
        // Stopped 2 s on, whatever happens: a loop that never steps ends.
        let done = AtomicBool::new(false);
        let stats = std::thread::scope(|s| {
            s.spawn(|| {
                for _ in 0..200 {
                    if done.load(Ordering::Acquire) {
                        return;
                    }
                    std::thread::sleep(Duration::from_millis(10));
                }
                control.stop.store(true, Ordering::Release);
            });
            let silence = Duration::from_millis(10);
            let stats = l.run(&control, silence, TriggerSample::Encoder, Some(cycles));
            done.store(true, Ordering::Release);
            stats.unwrap()
        });
        let missed = l.joints.iter().map(JointLoop::missed).collect();
        (
            stats,
            std::iter::from_fn(|| records.pop()).collect(),
            missed,
        )
    }

    /// Joint `joint`'s records of the first `cycles` cycles.
    fn of(records: &[Record], joint: usize, cycles: u64) -> Vec<Record> {
        records
            .iter()
            .filter(|r| r.joint == joint && r.cycle < cycles)
            .copied()
            .collect()
    }

    #[test]
    fn two_joints_whose_samples_come_a_period_apart_each_step_on_their_own() {
        // Each servo sends force then encoder, and a deadline passes
        // between the two joints (a silence is a receive that times out,
        // then a drain that finds nothing).
        let (stats, records, missed) = pair(FaultScope::Arm, 6, |la, lb| {
            (1..=3u64)
                .flat_map(|k| {
                    let q = 1e-4 * k as f64;
                    [
                        force(la, k, 0.0),
                        encoder(la, k, q),
                        None,
                        None,
                        force(lb, k, 0.0),
                        encoder(lb, k, -q),
                        None,
                        None,
                    ]
                })
                .collect()
        });
        // Six cycles (and the stop's), each stepping the joint whose sample
        // came: every sample used once, each joint missing the other's.
        assert_eq!((stats.cycles, stats.superseded), (7, 0), "{stats:?}");
        let q = |joint| -> Vec<f64> { of(&records, joint, 6).iter().map(|r| r.q_s).collect() };
        let sent: Vec<f64> = (1..=3).map(|k| 1e-4 * k as f64).collect();
        assert_eq!(q(0), sent);
        assert_eq!(q(1), sent.iter().map(|q| -q).collect::<Vec<_>>());
        assert!(missed.iter().all(|&m| m >= 3), "{missed:?}");
    }

    #[test]
    fn a_fault_on_one_joint_stops_the_arm_or_only_itself_as_the_scope_says() {
        // Both joints each period; joint 1's encoder leaves its limits in
        // the fourth.
        let script = |la: &Layouts, lb: &Layouts| -> Vec<Option<Frame>> {
            (1..=8u64)
                .flat_map(|k| {
                    let q = 1e-4 * k as f64;
                    let qb = if k >= 4 { 10.0 } else { -q };
                    [
                        force(la, k, 0.0),
                        encoder(la, k, q),
                        force(lb, k, 0.0),
                        encoder(lb, k, qb),
                        None,
                    ]
                })
                .collect()
        };
        let codes = |scope| {
            let (_, records, _) = pair(scope, 8, script);
            let code = |j| -> Vec<u8> { of(&records, j, 8).iter().map(|r| r.fault_code).collect() };
            (code(0), code(1))
        };
        // Under "arm" joint 0 comes before joint 1: it takes the fault in
        // the next cycle, as code 20, and sends zero torque from then on.
        let (a, b) = codes(FaultScope::Arm);
        assert_eq!(b, [0, 0, 0, 6, 6, 6, 6, 6]);
        assert_eq!(a, [0, 0, 0, 0, 20, 20, 20, 20]);
        // Under "joint" joint 0 runs on.
        let (a, b) = codes(FaultScope::Joint);
        assert_eq!(b, [0, 0, 0, 6, 6, 6, 6, 6]);
        assert_eq!(a, [0; 8]);
    }

    #[test]
    fn an_arm_is_reset_as_one_or_not_at_all() {
        let (a, b, joints) = two_joints();
        let records = ArrayQueue::new(256);
        let mut l = BusLoop::new(Scripted(VecDeque::new()), joints, &records);
        let control = Control::default();
        // One cycle with both joints' samples, joint 1 at `qb` [rad].
        let mut k = 0u64;
        let mut cycle = |l: &mut BusLoop<'_, Scripted>, qb: f64, reset: bool| {
            k += 1;
            arm_cycle(l, [&a.layouts, &b.layouts], (k, qb), reset, &control)
        };
        for _ in 0..3 {
            cycle(&mut l, 0.0, false);
        }
        let (states, _) = cycle(&mut l, 10.0, false);
        assert_eq!(states, [DaemonState::Running, DaemonState::Fault]);
        // A reset asked at once: joint 0 still takes joint 1's fault.
        let (states, _) = cycle(&mut l, 10.0, true);
        assert_eq!(states, [DaemonState::Fault; 2]);
        assert_eq!(l.joints[0].monitor().fault(), Some(Fault::Arm(1)));
        // Joint 1 still out of its limits: neither is reset.
        let (states, events) = cycle(&mut l, 10.0, true);
        assert_eq!(states, [DaemonState::Fault; 2]);
        assert!(
            events.iter().any(|e| matches!(
                e,
                LoopEvent::ResetRefused {
                    joint: 0,
                    why: ResetRefused::Arm(1),
                    by: ResetBy::Signal
                }
            )),
            "{events:?}"
        );
        assert_eq!(
            ResetRefused::Arm(1).to_string(),
            "joint[1] cannot be reset yet, and the arm is reset as one"
        );
        // Back within its limits (the jump back is a speed: two cycles to
        // be healthy): both are reset in one cycle.
        cycle(&mut l, 0.0, false);
        cycle(&mut l, 0.0, false);
        let (states, events) = cycle(&mut l, 0.0, true);
        assert!(
            states.iter().all(|s| *s != DaemonState::Fault),
            "{states:?}"
        );
        let done = events
            .iter()
            .filter(|e| matches!(e, LoopEvent::ResetDone { .. }))
            .count();
        assert_eq!(done, 2, "{events:?}");
    }

    #[test]
    fn an_arm_fault_reaches_every_joint_before_a_reset_of_the_next_cycle_is_weighed() {
        // A torque-side fault (joint 1's torque rate, torque_rate_max =
        // 1000 Nm/s, its joint moved 1 mrad in a period) leaves every
        // input healthy; SIGUSR1 the next cycle. Joint 0 takes the arm's
        // fault (code 20) before the reset is weighed: it never runs on
        // through joint 1's fault, and the reset is the arm's.
        let (a, mut b, _) = two_joints();
        b.safety.torque_rate_max = 1000.0;
        let joints = vec![JointLoop::new(&a, 0.001), JointLoop::new(&b, 0.001)];
        let records = ArrayQueue::new(256);
        let mut l = BusLoop::new(Scripted(VecDeque::new()), joints, &records);
        let control = Control::default();
        let mut k = 0u64;
        let mut cycle = |l: &mut BusLoop<'_, Scripted>, qb: f64, reset: bool| {
            k += 1;
            arm_cycle(l, [&a.layouts, &b.layouts], (k, qb), reset, &control)
        };
        for _ in 0..3 {
            cycle(&mut l, 0.0, false);
        }
        let (states, _) = cycle(&mut l, 0.001, false);
        assert_eq!(states, [DaemonState::Running, DaemonState::Fault]);
        assert!(matches!(
            l.joints[1].monitor().fault(),
            Some(Fault::TorqueRate(_))
        ));
        while records.pop().is_some() {}
        let (states, events) = cycle(&mut l, 0.001, true);
        assert!(
            events.iter().any(|e| matches!(
                e,
                LoopEvent::Fault {
                    joint: 0,
                    fault: Fault::Arm(1),
                    ..
                }
            )),
            "{events:?}"
        );
        // Joint 0's fault goes out once (zero torque, code 20), and the
        // arm's reset waits for it: refused for both.
        assert_eq!(states, [DaemonState::Fault; 2]);
        let refused: Vec<(usize, ResetRefused)> = events
            .iter()
            .filter_map(|e| match e {
                LoopEvent::ResetRefused { joint, why, .. } => Some((*joint, *why)),
                _ => None,
            })
            .collect();
        assert_eq!(
            refused,
            [(0, ResetRefused::JustLatched), (1, ResetRefused::Arm(0))]
        );
        let r0: Vec<Record> = std::iter::from_fn(|| records.pop())
            .filter(|r| r.joint == 0)
            .collect();
        assert!(
            !r0.is_empty() && r0.iter().all(|r| r.fault_code == 20 && r.tau == 0.0),
            "{r0:?}"
        );
        // Asked again: the arm is reset as one.
        let (states, events) = cycle(&mut l, 0.001, true);
        let done = events
            .iter()
            .filter(|e| matches!(e, LoopEvent::ResetDone { .. }))
            .count();
        assert_eq!(done, 2, "{events:?}");
        assert!(
            states.iter().all(|s| *s != DaemonState::Fault),
            "{states:?}"
        );
    }

    #[test]
    fn a_reset_frame_resets_its_joint_or_the_arm_as_the_scope_says() {
        let reset = |l: &Layouts, counter: u64| {
            let r = l.reset.unwrap();
            r.encode(&crate::wire::ResetRequest {
                counter: Some(counter),
            })
            .unwrap()
        };
        for scope in [FaultScope::Joint, FaultScope::Arm] {
            let (a, b, joints) = two_joints();
            let records = ArrayQueue::new(1024);
            let mut l = BusLoop::new(Scripted(VecDeque::new()), joints, &records);
            l.fault_scope = scope;
            let control = Control::default();
            // One cycle: both joints' samples (joint 1 at `qb` [rad]),
            // then `extra` frames, through the loop's own intake.
            let mut k = 0u64;
            let mut cycle = |l: &mut BusLoop<'_, Scripted>, qb: f64, extra: &[Frame]| {
                k += 1;
                let mut triggered = [false; 2];
                let mut fault = None;
                let samples = [(a.layouts, 0.0), (b.layouts, qb)]
                    .into_iter()
                    .flat_map(|(ls, q)| [force(&ls, k, 0.0), encoder(&ls, k, q)])
                    .map(Option::unwrap);
                for f in samples.chain(extra.iter().copied()) {
                    l.feed(
                        Some(Event::Frame(f, None)),
                        TriggerSample::Encoder,
                        &mut triggered,
                        &mut fault,
                    );
                }
                l.cycle_from(None, false, u64::MAX, false, &control, None)
                    .unwrap();
                let _ = std::iter::from_fn(|| control.events.pop()).count();
                l.joints
                    .iter()
                    .map(|j| j.monitor().state())
                    .collect::<Vec<_>>()
            };
            for _ in 0..3 {
                cycle(&mut l, 0.0, &[]);
            }
            let faulted = match scope {
                FaultScope::Joint => [DaemonState::Running, DaemonState::Fault],
                FaultScope::Arm => [DaemonState::Fault; 2],
            };
            // Joint 0 comes before joint 1: under "arm" it takes the fault
            // in the next cycle.
            assert_eq!(cycle(&mut l, 10.0, &[])[1], DaemonState::Fault);
            // Asked while joint 1 is still out of its limits: refused.
            assert_eq!(cycle(&mut l, 10.0, &[reset(&b.layouts, 1)]), faulted);
            // Healthy again (two cycles for the speed).
            cycle(&mut l, 0.0, &[]);
            cycle(&mut l, 0.0, &[]);
            // The same request again is a repeat, not a second press; a
            // request with a bad CRC is no request either, and neither is
            // held against the joint's inputs.
            let good = reset(&b.layouts, 2);
            let mut bytes = good.payload().to_vec();
            bytes[0] ^= 1;
            let corrupt = Frame::new(good.id, &bytes).unwrap();
            let again = [reset(&b.layouts, 1), corrupt, corrupt, corrupt];
            assert_eq!(cycle(&mut l, 0.0, &again), faulted, "{scope:?}");
            let refused = l.joints[1].refused();
            assert_eq!((refused.counter, refused.crc), (1, 3), "{scope:?}");
            if scope == FaultScope::Joint {
                // Joint 0's own frame resets joint 0 only: nothing to do.
                assert_eq!(cycle(&mut l, 0.0, &[reset(&a.layouts, 1)]), faulted);
                assert_eq!(
                    cycle(&mut l, 0.0, &[reset(&b.layouts, 2)]),
                    [DaemonState::Running; 2]
                );
            } else {
                // Under "arm" a joint's frame is the arm's: both are reset.
                let states = cycle(&mut l, 0.0, &[reset(&a.layouts, 1)]);
                assert!(
                    states.iter().all(|s| *s != DaemonState::Fault),
                    "{states:?}"
                );
            }
        }
    }

    #[test]
    fn telemetry_frames_go_out_decimated_from_the_cycles_that_step() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let text = std::fs::read_to_string(root.join("config/vcan.toml"))
            .unwrap()
            .replacen("bus = false ", "bus = true ", 1);
        let cfg = RawDaemon::parse(&text).unwrap().validate(root).unwrap();
        let joint = &cfg.joints[0];
        let l = joint.layouts;
        let telemetry = l.telemetry.unwrap();
        let (daemon, mut drive) = crate::bus::loopback();
        let records = ArrayQueue::new(64);
        let mut bl = BusLoop::new(daemon, vec![JointLoop::new(joint, cfg.period_s)], &records);
        bl.telemetry_every = Some(2);
        let control = Control::default();
        let mut sent = Vec::new();
        for k in 0..6u64 {
            for f in [force(&l, k, 0.5), encoder(&l, k, 1e-3 * k as f64)] {
                bl.joints[0].accept(&f.unwrap(), None).unwrap();
            }
            // The fifth is a watchdog tick (cycle 4 not run): no step, no
            // telemetry; the next, cycle 4, sends it.
            let steps = if k == 4 { 0 } else { u64::MAX };
            bl.cycle_from(None, false, steps, false, &control, None)
                .unwrap();
            while let Ok(Some(Event::Frame(f, _))) = drive.recv(Duration::ZERO) {
                if f.id == telemetry.msg.id {
                    sent.push((k, telemetry.decode(&f).unwrap()));
                }
            }
        }
        let cycles: Vec<u64> = sent.iter().map(|(k, _)| *k).collect();
        assert_eq!(cycles, [0, 2, 5]);
        // Each carries its cycle's q_x: the records of cycles 0, 2 and 4.
        let want: Vec<f64> = std::iter::from_fn(|| records.pop())
            .filter(|r| r.cycle % 2 == 0)
            .map(|r| r.q_x)
            .collect();
        let got: Vec<f64> = sent.iter().map(|(_, t)| t.q_x).collect();
        assert_eq!(got, want);
    }

    #[test]
    fn a_reset_tares_only_under_the_force_rule_of_every_tare() {
        // reset_with_force = "soft_start": a reset under a 5 Nm hand is
        // taken (the force is ramped in), but its tare frames do not go
        // out: the hand would become the sensor's zero. With the hand off
        // (|f| <= tare_force_max, 0.2 Nm here) the next reset tares.
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let text = std::fs::read_to_string(root.join("config/vcan.toml"))
            .unwrap()
            .replacen(
                "reset_with_force = \"refuse\"",
                "reset_with_force = \"soft_start\"\nsoft_start_s = 0.05",
                1,
            );
        let text = format!("{text}\n[[sensor.commands.tare]]\nid = 0x2F0\ndata = [1, 2]\n");
        let cfg = RawDaemon::parse(&text).unwrap().validate(root).unwrap();
        let a = cfg.joints[0].clone();
        let (daemon, mut other) = crate::bus::loopback();
        let records = ArrayQueue::new(256);
        let mut l = BusLoop::new(daemon, vec![JointLoop::new(&a, cfg.period_s)], &records);
        let control = Control::default();
        let tare = FrameId::standard(0x2F0);
        let mut k = 0u64;
        let mut cycle = |l: &mut BusLoop<'_, _>, (q, f): (f64, f64), reset: bool| {
            k += 1;
            for fr in [force(&a.layouts, k, f), encoder(&a.layouts, k, q)] {
                l.joints[0].accept(&fr.unwrap(), None).unwrap();
            }
            control.reset.store(reset, Ordering::Release);
            l.cycle_from(None, false, u64::MAX, false, &control, None)
                .unwrap();
            let mut tares = 0;
            while let Ok(Some(Event::Frame(f, _))) = other.recv(Duration::ZERO) {
                tares += usize::from(f.id == tare);
            }
            let events: Vec<LoopEvent> = std::iter::from_fn(|| control.events.pop()).collect();
            (tares, events)
        };
        for _ in 0..3 {
            cycle(&mut l, (0.0, 0.0), false);
        }
        cycle(&mut l, (10.0, 0.0), false);
        assert_eq!(l.joints[0].monitor().state(), DaemonState::Fault);
        cycle(&mut l, (0.0, 5.0), false);
        cycle(&mut l, (0.0, 5.0), false);
        let (tares, events) = cycle(&mut l, (0.0, 5.0), true);
        assert!(
            events
                .iter()
                .any(|e| matches!(e, LoopEvent::ResetDone { joint: 0, .. })),
            "{events:?}"
        );
        assert_eq!(tares, 0, "tared under a 5 Nm hand");
        assert!(
            events.iter().any(|e| matches!(
                e,
                LoopEvent::Tare {
                    joint: 0,
                    refused: Some(TareRefused::ForceActing { force_nm, .. }),
                    ..
                } if *force_nm == 5.0
            )),
            "{events:?}"
        );
        // Faulted again, the hand off: the reset tares.
        cycle(&mut l, (10.0, 0.0), false);
        assert_eq!(l.joints[0].monitor().state(), DaemonState::Fault);
        cycle(&mut l, (0.0, 0.0), false);
        cycle(&mut l, (0.0, 0.0), false);
        let (tares, events) = cycle(&mut l, (0.0, 0.0), true);
        assert_eq!(tares, 1, "{events:?}");
    }

    #[test]
    fn a_sensor_is_tared_on_request_only_with_the_torque_off() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let plain = std::fs::read_to_string(root.join("config/vcan.toml")).unwrap();
        let tared = format!("{plain}\n[[sensor.commands.tare]]\nid = 0x2F0\ndata = [1, 2]\n");
        let joint = |text: &str| {
            let cfg = RawDaemon::parse(text).unwrap().validate(root).unwrap();
            (cfg.joints[0].clone(), cfg.period_s)
        };
        let ((a, period_s), (b, _)) = (joint(&tared), joint(&plain));
        // Joint 1's frames 0x20 above joint 0's, without tare frames.
        let mut b = b;
        b.layouts
            .each_message(|m| m.id = FrameId::standard(m.id.id + 0x20));
        let (daemon, mut other) = crate::bus::loopback();
        let records = ArrayQueue::new(256);
        let joints = vec![JointLoop::new(&a, period_s), JointLoop::new(&b, period_s)];
        let mut l = BusLoop::new(daemon, joints, &records);
        let control = Control::default();
        let tare = FrameId::standard(0x2F0);
        // One cycle, joint 0 at `q` [rad] with `f` [Nm] on its sensor, a
        // tare asked if `ask`: the tare frames sent and the events.
        let mut k = 0u64;
        let mut cycle = |l: &mut BusLoop<'_, _>, (q, f): (f64, f64), ask: bool| {
            k += 1;
            for (j, layouts) in [(0, a.layouts), (1, b.layouts)] {
                let (q, f) = if j == 0 { (q, f) } else { (0.0, 0.0) };
                for f in [force(&layouts, k, f), encoder(&layouts, k, q)] {
                    l.joints[j].accept(&f.unwrap(), None).unwrap();
                }
            }
            control.tare.store(ask, Ordering::Release);
            l.cycle_from(None, false, u64::MAX, false, &control, None)
                .unwrap();
            let mut sent = Vec::new();
            while let Ok(Some(Event::Frame(f, _))) = other.recv(Duration::ZERO) {
                if f.id == tare {
                    sent.push(f.payload().to_vec());
                }
            }
            let events: Vec<LoopEvent> = std::iter::from_fn(|| control.events.pop())
                .filter(|e| matches!(e, LoopEvent::Tare { .. }))
                .collect();
            (sent, events)
        };
        for _ in 0..3 {
            cycle(&mut l, (0.0, 0.0), false);
        }
        assert_eq!(l.joints[0].monitor().state(), DaemonState::Running);
        // Running: refused, nothing sent; the other joint has no tare.
        let (sent, events) = cycle(&mut l, (0.0, 0.0), true);
        assert!(sent.is_empty());
        let refused = |e: &[LoopEvent]| match e {
            [
                LoopEvent::Tare {
                    joint: 0,
                    refused: r,
                    ..
                },
                LoopEvent::Tare {
                    joint: 1,
                    refused: Some(TareRefused::NoTareFrames),
                    ..
                },
            ] => *r,
            _ => panic!("{e:?}"),
        };
        assert_eq!(refused(&events), Some(TareRefused::NotFaulted));
        // Out of its limits: faulted, then tared, once per request.
        cycle(&mut l, (10.0, 0.0), false);
        assert_eq!(l.joints[0].monitor().state(), DaemonState::Fault);
        // A force over tare_force_max (F_x, 0.2 Nm, here) on the sensor:
        // refused, as a hand there would become its zero.
        let (sent, events) = cycle(&mut l, (10.0, 0.5), true);
        assert!(sent.is_empty());
        assert_eq!(
            refused(&events),
            Some(TareRefused::ForceActing {
                force_nm: 0.5,
                max_nm: a.safety.tare_force_max
            })
        );
        let (sent, events) = cycle(&mut l, (10.0, 0.1), true);
        assert_eq!(sent, [vec![1, 2]]);
        assert_eq!(refused(&events), None);
        assert!(cycle(&mut l, (10.0, 0.0), false).0.is_empty());
    }
}
