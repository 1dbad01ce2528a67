//! The non-RT side of telemetry: a thread drains the loop's lock-free
//! queue into CSV whose leading columns are those of `tbac sim`
//! (`t,qs,qx,tau,f,fd`), so the same plots work on a daemon's run.

use super::Record;
use crossbeam::queue::ArrayQueue;
use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// The CSV columns.
pub const HEADER: [&str; 11] = [
    "t",
    "qs",
    "qx",
    "tau",
    "f",
    "fd",
    "tau_star",
    "saturated",
    "state",
    "fault_code",
    "latency_us",
];

/// A record as a CSV row of [`HEADER`]; `period_s` [s] turns the cycle
/// into time.
pub fn row(r: &Record, period_s: f64) -> (f64, f64, f64, f64, f64, f64, f64, u8, u8, u8, f64) {
    (
        r.cycle as f64 * period_s,
        r.q_s,
        r.q_x,
        r.tau,
        r.f,
        r.f_d,
        r.tau_star,
        u8::from(r.saturated),
        r.state as u8,
        r.fault_code,
        r.latency_ns as f64 / 1e3,
    )
}

/// Drains `queue` into `out` until `done` is set and the queue is empty;
/// `period_s` [s] turns cycles into time. Returns the records written.
pub fn drain(
    queue: &ArrayQueue<Record>,
    done: &AtomicBool,
    out: impl Write,
    period_s: f64,
    mut each: impl FnMut(&Record),
) -> Result<u64, csv::Error> {
    let mut w = csv::Writer::from_writer(out);
    w.write_record(HEADER)?;
    let mut n = 0;
    loop {
        let finished = done.load(Ordering::Acquire);
        let mut got = false;
        while let Some(r) = queue.pop() {
            w.serialize(row(&r, period_s))?;
            each(&r);
            n += 1;
            got = true;
        }
        if finished && !got {
            break;
        }
        if !got {
            std::thread::sleep(Duration::from_millis(2));
        }
    }
    w.flush()?;
    Ok(n)
}
