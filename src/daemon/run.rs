//! Running the loop on a bus. The cycle itself is [`JointLoop::cycle`];
//! this module waits for frames, decides when a cycle happens, sends what
//! it produces, and hands the records to a lock-free queue that a non-RT
//! thread drains. Nothing here allocates once the loop runs.

use super::{Accepted, JointLoop, Record, Refused};
use crate::bus::{Bus, BusError, ErrorKind, Event};
use crate::safety::{BusFault, Fault, ResetRefused};
use crate::wire::{DaemonState, Frame, FrameId};
use crossbeam::queue::ArrayQueue;
use hdrhistogram::Histogram;
use nix::sys::time::TimeSpec;
use nix::time::{ClockId, ClockNanosleepFlags, clock_gettime, clock_nanosleep};
use std::sync::atomic::{AtomicBool, AtomicU8, AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// Why the loop ended.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The bus failed for good.
    #[error("bus: {0}")]
    Bus(#[from] BusError),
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
    },
    /// A reset request cleared joint `joint`'s fault.
    ResetDone {
        /// Index of the joint.
        joint: usize,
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
    /// A reset request was refused for joint `joint`.
    ResetRefused {
        /// Index of the joint.
        joint: usize,
        /// Why.
        why: ResetRefused,
    },
}

/// Cycles between two [`LoopEvent::Stats`]: 10 s at 1 kHz.
pub const STATS_EVERY: u64 = 10_000;

/// Shared between the loop and the rest of the process: requests in,
/// state and events out. Lock-free, fixed size.
#[derive(Debug)]
pub struct Control {
    /// Set to end the loop (SIGTERM, SIGINT).
    pub stop: AtomicBool,
    /// Set to request a fault reset (SIGUSR1); the loop clears it.
    pub reset: AtomicBool,
    /// Cycles run so far.
    pub cycles: AtomicU64,
    /// The least healthy joint's state ([`DaemonState`] as u8).
    pub state: AtomicU8,
    /// Events for the log.
    pub events: ArrayQueue<LoopEvent>,
}

impl Default for Control {
    fn default() -> Control {
        Control {
            stop: AtomicBool::new(false),
            reset: AtomicBool::new(false),
            cycles: AtomicU64::new(0),
            state: AtomicU8::new(DaemonState::Starting as u8),
            events: ArrayQueue::new(256),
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
    /// Timer ticks skipped by overrunning cycles.
    pub missed_ticks: u64,
    /// Frames refused by the joints (wrong length, bad counter, bad
    /// value) and frames lost (counter jumps), all joints together.
    pub refused: Refused,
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
}

impl<'a, B: Bus> BusLoop<'a, B> {
    /// The joints' refused-frame counts, added up.
    pub fn refused(&self) -> Refused {
        self.joints
            .iter()
            .map(JointLoop::refused)
            .fold(Refused::default(), |a, r| Refused {
                length: a.length + r.length,
                counter: a.counter + r.counter,
                value: a.value + r.value,
                lost: a.lost + r.lost,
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
        }
    }

    /// `frame` mode: a cycle runs when every joint's encoder sample has
    /// arrived. After `silence` (a period) without one, a watchdog tick
    /// runs instead: the monitor ages the inputs, so a silent bus faults
    /// to zero torque within the staleness bound, while the controller
    /// does not advance (a slow but live servo stays in lock-step). Runs
    /// until `stop` is set or `max_cycles` cycles have run; on the way out
    /// every joint is stopped and zero torque sent.
    pub fn run(
        &mut self,
        control: &Control,
        silence: Duration,
        max_cycles: Option<u64>,
    ) -> Result<RunStats, RunError> {
        let stop = &control.stop;
        let mut triggered = vec![false; self.joints.len()];
        let mut bus_fault: Option<BusFault> = None;
        let mut last_cycle = Instant::now();
        let mut trigger_at = last_cycle;
        while !stop.load(Ordering::Relaxed) && max_cycles.is_none_or(|m| self.stats.cycles < m) {
            let waited = last_cycle.elapsed();
            let event = match self.bus.recv(silence.saturating_sub(waited)) {
                Ok(e) => e,
                Err(e) if e.kind() == ErrorKind::Retry => None,
                Err(e) => return Err(e.into()),
            };
            let was = triggered.iter().all(|&t| t);
            self.feed(event, &mut triggered, &mut bus_fault);
            let all = triggered.iter().all(|&t| t);
            if all && !was {
                trigger_at = Instant::now();
            }
            let silent = last_cycle.elapsed() >= silence;
            if all || silent {
                if !all {
                    self.stats.silent_cycles += 1;
                }
                let fault = bus_fault.take().or(self.pending.take());
                self.cycle_from(fault, false, all, control, all.then_some(trigger_at))?;
                triggered.iter_mut().for_each(|t| *t = false);
                last_cycle = Instant::now();
            }
        }
        for j in &mut self.joints {
            j.stop();
        }
        // Zero torque on the way out, best effort: the other end may be gone.
        let _ = self.cycle(None, control);
        self.stats.refused = self.refused();
        Ok(self.stats)
    }

    /// The loop in `timer` mode: at every tick of CLOCK_MONOTONIC (absolute
    /// sleeps, so no drift) send SYNC if configured, collect the samples
    /// until `sample_deadline` after the tick, run the cycle. A tick woken
    /// later than the sample deadline counts as a deadline miss, and so
    /// does each tick an overrunning cycle skips.
    pub fn run_timer(
        &mut self,
        control: &Control,
        period: Duration,
        sample_deadline: Duration,
        sync: Option<FrameId>,
        max_cycles: Option<u64>,
    ) -> Result<RunStats, RunError> {
        let mut triggered = vec![false; self.joints.len()];
        let mut bus_fault: Option<BusFault> = None;
        let now = || {
            clock_gettime(ClockId::CLOCK_MONOTONIC)
                .map(Duration::from)
                .unwrap_or_default()
        };
        let stop = &control.stop;
        let mut tick = now() + period;
        let mut missed_ticks = 0u64;
        while !stop.load(Ordering::Relaxed) && max_cycles.is_none_or(|m| self.stats.cycles < m) {
            let _ = clock_nanosleep(
                ClockId::CLOCK_MONOTONIC,
                ClockNanosleepFlags::TIMER_ABSTIME,
                &TimeSpec::from(tick),
            );
            let woke = now().saturating_sub(tick);
            let woke_ns = u64::try_from(woke.as_nanos()).unwrap_or(u64::MAX);
            self.timing.wakeup_ns.saturating_record(woke_ns);
            let late = woke > sample_deadline;
            if let Some(id) = sync
                && let Some(f) = Frame::new(id, &[])
                && let Err(e) = self.bus.send(&f)
                && e.kind() == ErrorKind::Fatal
            {
                return Err(e.into());
            }
            loop {
                let left = (tick + sample_deadline).saturating_sub(now());
                if left.is_zero() || triggered.iter().all(|&t| t) {
                    break;
                }
                let event = match self.bus.recv(left) {
                    Ok(e) => e,
                    Err(e) if e.kind() == ErrorKind::Retry => None,
                    Err(e) => return Err(e.into()),
                };
                self.feed(event, &mut triggered, &mut bus_fault);
            }
            if !triggered.iter().all(|&t| t) {
                self.stats.silent_cycles += 1;
            }
            let fault = bus_fault.take().or(self.pending.take());
            // The tick as an Instant, for the latency.
            let since = Instant::now().checked_sub(now().saturating_sub(tick));
            self.cycle_from(fault, late || missed_ticks > 0, true, control, since)?;
            triggered.iter_mut().for_each(|t| *t = false);
            tick += period;
            missed_ticks = 0;
            while now() > tick + sample_deadline {
                tick += period;
                missed_ticks += 1;
                self.stats.missed_ticks += 1;
            }
        }
        for j in &mut self.joints {
            j.stop();
        }
        // Zero torque on the way out, best effort: the other end may be gone.
        let _ = self.cycle(None, control);
        self.stats.refused = self.refused();
        Ok(self.stats)
    }

    /// Hands one event to every joint; marks the joints whose encoder
    /// sample (the trigger) arrived.
    fn feed(
        &mut self,
        event: Option<Event>,
        triggered: &mut [bool],
        bus_fault: &mut Option<BusFault>,
    ) {
        match event {
            Some(Event::Frame(f)) => {
                let mut mine = false;
                for (j, t) in self.joints.iter_mut().zip(triggered.iter_mut()) {
                    match j.accept(&f) {
                        Ok(Accepted::Encoder) => {
                            *t = true;
                            mine = true;
                        }
                        Ok(Accepted::NotMine) => {}
                        Ok(_) | Err(_) => mine = true,
                    }
                }
                if !mine {
                    self.stats.foreign_frames += 1;
                }
            }
            Some(Event::Fault(b)) => *bus_fault = Some(b),
            None => {}
        }
    }

    fn cycle(&mut self, bus_fault: Option<BusFault>, control: &Control) -> Result<(), RunError> {
        self.cycle_with(bus_fault, false, true, control)
    }

    /// Runs one cycle for every joint (a watchdog tick when not `step`:
    /// no record, not counted as a cycle).
    fn cycle_with(
        &mut self,
        bus_fault: Option<BusFault>,
        deadline_missed: bool,
        step: bool,
        control: &Control,
    ) -> Result<(), RunError> {
        self.cycle_from(bus_fault, deadline_missed, step, control, None)
    }

    /// [`Self::cycle_with`], the records' latency measured from `since`.
    fn cycle_from(
        &mut self,
        bus_fault: Option<BusFault>,
        deadline_missed: bool,
        step: bool,
        control: &Control,
        since: Option<Instant>,
    ) -> Result<(), RunError> {
        let n = self.stats.cycles;
        if control.reset.swap(false, Ordering::AcqRel) {
            for (i, j) in self.joints.iter_mut().enumerate() {
                let event = match j.reset() {
                    Ok(()) => LoopEvent::ResetDone { joint: i },
                    Err(why) => LoopEvent::ResetRefused { joint: i, why },
                };
                let _ = control.events.push(event);
            }
        }
        let mut worst = DaemonState::Running;
        let mut fatal: Option<BusError> = None;
        for (i, j) in self.joints.iter_mut().enumerate() {
            let before = j.monitor().state();
            let out = j.cycle(n, deadline_missed, bus_fault, step)?;
            let after = j.monitor().state();
            if after == DaemonState::Fault
                && before != DaemonState::Fault
                && let Some(fault) = j.monitor().fault()
            {
                let _ = control.events.push(LoopEvent::Fault { joint: i, fault });
            }
            worst = match (worst, after) {
                (DaemonState::Stopped, _) | (_, DaemonState::Stopped) => DaemonState::Stopped,
                (DaemonState::Fault, _) | (_, DaemonState::Fault) => DaemonState::Fault,
                (DaemonState::Starting, _) | (_, DaemonState::Starting) => DaemonState::Starting,
                _ => DaemonState::Running,
            };
            for frame in out.torque.iter().chain([&out.status]) {
                match self.bus.send(frame) {
                    Ok(()) => {}
                    Err(e) if e.kind() == ErrorKind::Retry => {
                        self.stats.send_retries += 1;
                        self.pending = Some(BusFault::NoBuffers);
                    }
                    // Reported after the cycle is recorded and counted.
                    Err(e) => fatal = fatal.or(Some(e)),
                }
            }
            let mut record = out.record;
            if let Some(t0) = since {
                let ns = u64::try_from(t0.elapsed().as_nanos()).unwrap_or(u64::MAX);
                record.latency_ns = ns;
                self.timing.latency_ns.saturating_record(ns);
            }
            if step && self.records.push(record).is_err() {
                self.stats.dropped_records += 1;
            }
        }
        if !step {
            control.state.store(worst as u8, Ordering::Release);
            return fatal.map_or(Ok(()), |e| Err(e.into()));
        }
        self.stats.cycles += 1;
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
        fatal.map_or(Ok(()), |e| Err(e.into()))
    }
}
