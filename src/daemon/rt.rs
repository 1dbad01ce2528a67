//! Entering real time: memory locked and the stack pre-faulted (no page
//! faults later), the thread pinned to its CPU and scheduled SCHED_FIFO.
//! Each step is reported on its own, so the daemon can refuse to start
//! when real time is required or start with a loud warning when not.

use nix::sched::{CpuSet, sched_setaffinity};
use nix::sys::mman::{MlockAllFlags, mlockall};
use nix::unistd::Pid;
use std::hint::black_box;
use thread_priority::{
    RealtimeThreadSchedulePolicy, ThreadPriority, ThreadPriorityValue, ThreadSchedulePolicy,
    set_thread_priority_and_policy, thread_native_id,
};

/// Stack the loop may use, touched once so that it is resident [bytes].
const STACK_PREFAULT: usize = 256 * 1024;

/// What entering real time achieved; `Err` holds why a step failed.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RtReport {
    /// mlockall(MCL_CURRENT | MCL_FUTURE); `None` when not asked for.
    pub memory_locked: Option<Result<(), String>>,
    /// Pinned to the CPU; `None` when no CPU was configured.
    pub pinned: Option<Result<(), String>>,
    /// SCHED_FIFO at the priority.
    pub fifo: Result<(), String>,
}

impl RtReport {
    /// The failures, as sentences.
    pub fn failures(&self) -> Vec<String> {
        [
            self.memory_locked
                .clone()
                .and_then(Result::err)
                .map(|e| format!("mlockall: {e}")),
            self.pinned
                .clone()
                .and_then(Result::err)
                .map(|e| format!("CPU affinity: {e}")),
            self.fifo.clone().err().map(|e| format!("SCHED_FIFO: {e}")),
        ]
        .into_iter()
        .flatten()
        .collect()
    }
}

/// Puts the calling thread into real time. Call it on the loop's thread,
/// before the loop.
pub fn enter(priority: u32, cpu: Option<usize>, lock_memory: bool) -> RtReport {
    let memory_locked = lock_memory.then(|| {
        let r = mlockall(MlockAllFlags::MCL_CURRENT | MlockAllFlags::MCL_FUTURE)
            .map_err(|e| e.to_string());
        prefault_stack();
        r
    });
    let pinned = cpu.map(|c| {
        let mut set = CpuSet::new();
        set.set(c)
            .and_then(|()| sched_setaffinity(Pid::from_raw(0), &set))
            .map_err(|e| e.to_string())
    });
    let fifo = u8::try_from(priority)
        .map_err(|e| e.to_string())
        .and_then(ThreadPriorityValue::try_from)
        .and_then(|p| {
            set_thread_priority_and_policy(
                thread_native_id(),
                ThreadPriority::Crossplatform(p),
                ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
            )
            .map_err(|e| format!("{e:?}"))
        });
    RtReport {
        memory_locked,
        pinned,
        fifo,
    }
}

/// Touches every page of a stack-sized buffer so the pages are resident
/// (and, after mlockall, locked) before the loop needs them.
#[inline(never)]
fn prefault_stack() {
    let mut buf = [0u8; STACK_PREFAULT];
    for page in buf.chunks_mut(4096) {
        page[0] = 1;
    }
    black_box(&buf);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reports_each_step_without_panicking() {
        // Whether this machine allows SCHED_FIFO or not, the report says so.
        let r = std::thread::spawn(|| enter(10, Some(0), false))
            .join()
            .unwrap();
        assert!(r.memory_locked.is_none());
        assert!(r.pinned.is_some());
        assert_eq!(
            r.failures().len(),
            [r.pinned.as_ref().unwrap().is_err(), r.fifo.is_err()]
                .iter()
                .filter(|&&b| b)
                .count()
        );
        let r = std::thread::spawn(|| enter(200, None, false))
            .join()
            .unwrap();
        assert!(r.fifo.is_err(), "priority 200 is refused");
    }
}
