//! Running the loop on a bus. The cycle itself is [`JointLoop::cycle`];
//! this module waits for frames, decides when a cycle happens, sends what
//! it produces, and hands the records to a lock-free queue that a non-RT
//! thread drains. Nothing here allocates once the loop runs.

use super::{Accepted, JointLoop, Record};
use crate::bus::{Bus, BusError, ErrorKind, Event};
use crate::safety::BusFault;
use crossbeam::queue::ArrayQueue;
use std::sync::atomic::{AtomicBool, Ordering};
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

/// Counters of a run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RunStats {
    /// Cycles run.
    pub cycles: u64,
    /// Cycles run without their trigger, after silence.
    pub silent_cycles: u64,
    /// Records the queue had no room for.
    pub dropped_records: u64,
    /// Frames for no joint.
    pub foreign_frames: u64,
    /// Sends that failed and were retried next cycle.
    pub send_retries: u64,
}

/// The loop in `frame` mode: a cycle runs when every joint's encoder sample
/// has arrived, or after `silence` without one, so that a silent bus still
/// ages the inputs and the monitor faults to zero torque.
pub struct FrameLoop<'a, B> {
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
}

impl<B: Bus> FrameLoop<'_, B> {
    /// Runs until `stop` is set or `max_cycles` cycles have run; on the way
    /// out every joint is stopped and zero torque sent.
    pub fn run(
        &mut self,
        stop: &AtomicBool,
        silence: Duration,
        max_cycles: Option<u64>,
    ) -> Result<RunStats, RunError> {
        let mut triggered = vec![false; self.joints.len()];
        let mut bus_fault: Option<BusFault> = None;
        let mut last_cycle = Instant::now();
        while !stop.load(Ordering::Relaxed) && max_cycles.is_none_or(|m| self.stats.cycles < m) {
            let waited = last_cycle.elapsed();
            let event = match self.bus.recv(silence.saturating_sub(waited)) {
                Ok(e) => e,
                Err(e) if e.kind() == ErrorKind::Retry => None,
                Err(e) => return Err(e.into()),
            };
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
                Some(Event::Fault(b)) => bus_fault = Some(b),
                None => {}
            }
            let all = triggered.iter().all(|&t| t);
            let silent = last_cycle.elapsed() >= silence;
            if all || silent {
                if !all {
                    self.stats.silent_cycles += 1;
                }
                let fault = bus_fault.take().or(self.pending.take());
                self.cycle(fault)?;
                triggered.iter_mut().for_each(|t| *t = false);
                last_cycle = Instant::now();
            }
        }
        for j in &mut self.joints {
            j.stop();
        }
        self.cycle(None)?;
        Ok(self.stats)
    }

    fn cycle(&mut self, bus_fault: Option<BusFault>) -> Result<(), RunError> {
        let n = self.stats.cycles;
        for j in &mut self.joints {
            let out = j.cycle(n, false, bus_fault)?;
            for frame in [out.torque, out.status] {
                match self.bus.send(&frame) {
                    Ok(()) => {}
                    Err(e) if e.kind() == ErrorKind::Retry => {
                        self.stats.send_retries += 1;
                        self.pending = Some(BusFault::NoBuffers);
                    }
                    Err(e) => return Err(e.into()),
                }
            }
            if self.records.push(out.record).is_err() {
                self.stats.dropped_records += 1;
            }
        }
        self.stats.cycles += 1;
        Ok(())
    }
}
