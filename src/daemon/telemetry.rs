//! The non-RT side of telemetry: a thread drains the loop's lock-free
//! queue into CSV whose leading columns are those of `tbac sim`
//! (`t,qs,qx,tau,f,fd`), so the same plots work on a daemon's run; the
//! last column names the joint (several joints' rows interleave).

use super::Record;
use crossbeam::queue::ArrayQueue;
use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// The CSV columns.
pub const HEADER: [&str; 12] = [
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
    "joint",
];

/// A CSV row of [`HEADER`].
type Row<'a> = (f64, f64, f64, f64, f64, f64, f64, u8, u8, u8, f64, &'a str);

/// A record as a CSV row of [`HEADER`]; `period_s` [s] turns the cycle
/// into time; `names` are the joints' names, by index.
pub fn row<'a>(r: &Record, period_s: f64, names: &'a [String]) -> Row<'a> {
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
        names.get(r.joint).map_or("", String::as_str),
    )
}

/// Drains `queue` into `out` until `done` is set and the queue is empty;
/// `period_s` [s] turns cycles into time, `names` name the joints.
/// Returns the records written.
pub fn drain(
    queue: &ArrayQueue<Record>,
    done: &AtomicBool,
    out: impl Write,
    period_s: f64,
    names: &[String],
    mut each: impl FnMut(&Record),
) -> Result<u64, csv::Error> {
    let mut w = csv::Writer::from_writer(out);
    w.write_record(HEADER)?;
    let mut n = 0u64;
    loop {
        let finished = done.load(Ordering::Acquire);
        let mut got = false;
        while let Some(r) = queue.pop() {
            w.serialize(row(&r, period_s, names))?;
            each(&r);
            n = n.saturating_add(1);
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::DaemonState;

    #[test]
    fn each_row_names_its_joint() {
        let record = |cycle, joint| Record {
            cycle,
            joint,
            q_s: 0.5,
            q_x: 0.25,
            tau: -1.0,
            f: 2.0,
            f_d: 0.0,
            tau_star: -1.5,
            saturated: true,
            state: DaemonState::Running,
            fault_code: 0,
            latency_ns: 1500,
        };
        let queue = ArrayQueue::new(4);
        for r in [record(0, 0), record(0, 1), record(1, 0)] {
            queue.push(r).unwrap();
        }
        let mut out = Vec::new();
        let names = ["shoulder".to_owned(), "elbow".to_owned()];
        let n = drain(
            &queue,
            &AtomicBool::new(true),
            &mut out,
            0.001,
            &names,
            |_| {},
        )
        .unwrap();
        assert_eq!(n, 3);
        let text = String::from_utf8(out).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], HEADER.join(","));
        assert_eq!(
            lines[1],
            "0.0,0.5,0.25,-1.0,2.0,0.0,-1.5,1,1,0,1.5,shoulder"
        );
        assert_eq!(lines[2], "0.0,0.5,0.25,-1.0,2.0,0.0,-1.5,1,1,0,1.5,elbow");
        assert_eq!(
            lines[3],
            "0.001,0.5,0.25,-1.0,2.0,0.0,-1.5,1,1,0,1.5,shoulder"
        );
    }
}
