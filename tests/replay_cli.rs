//! `tbac replay` on a recorded run: the daemon's loop against the
//! simulated servo over the in-process bus (`tools::demo::demo`), its bus
//! traced to a `candump -l` log with a deterministic clock, then replayed
//! by the binary. With the recording's configuration the recorded and
//! recomputed torques agree bit for bit on every cycle; with another
//! variant the replay says it is open-loop and the torques differ during
//! the saturating push. Bad frames in the log are refused by reason, a
//! malformed line is named, and a hand-made log in candump's own format
//! decodes.

// Helpers outside #[test] functions unwrap too: a failed unwrap is a failed test.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, SystemTime};
use tbac::bus::{Bus, BusError, Event, Tracer, loopback};
use tbac::config::{load_daemon, load_scenario};
use tbac::tools::demo::demo;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

/// The recording's clock advances this much per frame [µs]: four frames
/// a period (force, encoder, torque, status) make 1 ms.
const STEP_US: u64 = 250;

fn path(rel: &str) -> PathBuf {
    Path::new(ROOT).join(rel)
}

fn tbac(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_tbac"))
        .current_dir(ROOT)
        .args(args)
        .output()
        .unwrap()
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// The daemon's side of the bus, its receive times taken from the shared
/// deterministic clock (µs since the epoch), which every frame sent or
/// received advances: the tracer around it logs the very times the loop
/// saw.
struct Stamped<B> {
    inner: B,
    clock: Arc<AtomicU64>,
}

impl<B> Stamped<B> {
    fn tick(&self) -> u64 {
        self.clock.fetch_add(STEP_US, Ordering::SeqCst) + STEP_US
    }
}

impl<B: Bus> Bus for Stamped<B> {
    fn send(&mut self, frame: &tbac::wire::Frame) -> Result<(), BusError> {
        self.inner.send(frame)?;
        self.tick();
        Ok(())
    }

    fn recv(&mut self, timeout: Duration) -> Result<Option<Event>, BusError> {
        Ok(match self.inner.recv(timeout)? {
            Some(Event::Frame(f, _)) => {
                let at = SystemTime::UNIX_EPOCH + Duration::from_micros(self.tick());
                Some(Event::Frame(f, Some(at)))
            }
            other => other,
        })
    }
}

/// config/vcan.toml's joint on Experiment I cut to 5 s (the saturating
/// push on the link is at 4.0 … 4.6 s), recorded into `dir/run.log`: the
/// log and the loop's cycles.
fn record(dir: &Path) -> (PathBuf, u64) {
    let cfg = load_daemon(&path("config/vcan.toml")).unwrap();
    let text = std::fs::read_to_string(path("config/scenarios/exp1.toml")).unwrap();
    let short = dir.join("exp1_5s.toml");
    std::fs::write(
        &short,
        text.replace("duration_s = 10.0", "duration_s = 5.0"),
    )
    .unwrap();
    let scenario = load_scenario(&short).unwrap();
    let log = dir.join("run.log");
    let clock = Arc::new(AtomicU64::new(1_700_000_000_000_000));
    let (a, b) = loopback();
    let stamped = Stamped {
        inner: a,
        clock: clock.clone(),
    };
    let out = std::io::BufWriter::new(std::fs::File::create(&log).unwrap());
    let read = move || Duration::from_micros(clock.load(Ordering::SeqCst));
    let traced = Tracer::new(stamped, out, "vcan0", cfg.fd, read);
    // The tracer, and with it its buffered log, is dropped (flushed) when
    // the loop ends.
    let outcome = demo(&cfg, &[scenario], traced, b, std::io::sink()).unwrap();
    assert!(outcome.faults.iter().all(Option::is_none), "{outcome:?}");
    (log, outcome.stats.cycles)
}

/// One CSV row of `tbac replay --csv`: its cells by column name.
struct Rows {
    header: Vec<String>,
    rows: Vec<Vec<String>>,
}

impl Rows {
    fn read(path: &Path) -> Rows {
        let mut r = csv::Reader::from_path(path).unwrap();
        let header = r.headers().unwrap().iter().map(str::to_owned).collect();
        let rows = r
            .records()
            .map(|x| x.unwrap().iter().map(str::to_owned).collect())
            .collect();
        Rows { header, rows }
    }

    fn col(&self, name: &str) -> usize {
        self.header.iter().position(|h| h == name).unwrap()
    }

    /// Column `name` of every row, `None` for an empty cell.
    fn f64s(&self, name: &str) -> Vec<Option<f64>> {
        let k = self.col(name);
        self.rows
            .iter()
            .map(|r| (!r[k].is_empty()).then(|| r[k].parse().unwrap()))
            .collect()
    }
}

fn replay(log: &Path, csv: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "replay",
        log.to_str().unwrap(),
        "--config",
        "config/vcan.toml",
        "--csv",
        csv.to_str().unwrap(),
    ];
    args.extend(extra);
    tbac(&args)
}

#[test]
fn a_recorded_run_replays_bit_for_bit_and_another_variant_is_open_loop() {
    let dir = tempfile::tempdir().unwrap();
    let (log, cycles) = record(dir.path());
    let csv = dir.path().join("replay.csv");
    let svg = dir.path().join("replay.svg");
    let out = replay(&log, &csv, &["--plot", svg.to_str().unwrap()]);
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains(&format!(
            "joint joint: {cycles} cycles, 0 watchdog ticks; refused: length 0, counter 0, value 0, CRC 0; lost 0; max |τ_recorded − τ_recomputed| 0e0 Nm; the torque frames agree bit for bit on every cycle\n"
        )),
        "{err}"
    );
    assert!(!err.contains("open-loop"), "{err}");
    let rows = Rows::read(&csv);
    let (recorded, recomputed) = (rows.f64s("tau_recorded"), rows.f64s("tau"));
    assert_eq!(rows.rows.len() as u64, cycles);
    assert!(recorded.iter().all(Option::is_some));
    for (k, (a, b)) in recorded.iter().zip(&recomputed).enumerate() {
        assert_eq!(a.unwrap().to_bits(), b.unwrap().to_bits(), "row {k}");
    }
    // The push saturates τ at the bound of 𝓕.
    assert!(recorded.iter().any(|t| t.unwrap() == 7.5), "no saturation");
    assert!(
        std::fs::read_to_string(&svg)
            .unwrap()
            .contains("recomputed")
    );

    // cO instead of cPABC: open-loop, said so; the torques part during
    // the push.
    let out = replay(&log, &csv, &["--variant", "cO"]);
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("open-loop with --variant cO"), "{err}");
    let rows = Rows::read(&csv);
    let t = rows.f64s("t");
    let (recorded, recomputed) = (rows.f64s("tau_recorded"), rows.f64s("tau"));
    let differ_in_push = (0..rows.rows.len()).any(|k| {
        let t = t[k].unwrap();
        (4.0..4.6).contains(&t) && recorded[k] != recomputed[k]
    });
    assert!(differ_in_push, "{err}");
    assert!(err.contains("the torque frames differ in"), "{err}");
}

/// The log's lines, and the indices of its encoder frames' lines.
fn encoder_lines(log: &Path) -> (Vec<String>, Vec<usize>) {
    let lines: Vec<String> = std::fs::read_to_string(log)
        .unwrap()
        .lines()
        .map(str::to_owned)
        .collect();
    let enc = (0..lines.len())
        .filter(|&k| lines[k].contains(" vcan0 110#"))
        .collect();
    (lines, enc)
}

#[test]
fn bad_frames_in_the_log_are_refused_by_reason_and_bad_lines_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let (log, _) = record(dir.path());
    let (mut lines, enc) = encoder_lines(&log);
    // Over 1000 cycles apart (the refusals' window): the daemon counts
    // each and none faults. A corrupted byte (the CRC no longer matches),
    // the same frame twice (a repeated counter), one frame gone (a jump:
    // one lost).
    let corrupt = &mut lines[enc[1000]];
    let at = corrupt.len() - 1;
    let flipped = if &corrupt[at..=at] == "0" { "1" } else { "0" };
    corrupt.replace_range(at..=at, flipped);
    let copy = lines[enc[2500]].clone();
    lines.insert(enc[2500] + 1, copy);
    lines.remove(enc[4000] + 1);
    let bad = dir.path().join("bad.log");
    std::fs::write(&bad, lines.join("\n") + "\n").unwrap();
    let csv = dir.path().join("bad.csv");
    let out = replay(&bad, &csv, &[]);
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("refused: length 0, counter 1, value 0, CRC 1; lost 2;"),
        "{err}"
    );
    // The samples the daemon took and this log spoiled or lost: two
    // cycles without their trigger (the next sample counts the one
    // before it as lost), and from the first on the controller is not
    // the recording's.
    assert!(err.contains("2 watchdog ticks"), "{err}");
    assert!(err.contains("first in cycle 1000 "), "{err}");

    // A malformed line is an error naming it.
    let (mut lines, _) = encoder_lines(&log);
    lines[41] = "(1700000000.010250) vcan0 110##0NOTHEX".to_owned();
    std::fs::write(&bad, lines.join("\n") + "\n").unwrap();
    let out = replay(&bad, &csv, &[]);
    let err = stderr(&out);
    assert!(!out.status.success());
    assert!(
        err.contains("bad.log: line 42: not a candump -l record"),
        "{err}"
    );
}

#[test]
fn a_log_without_the_joints_frames_names_the_ids_it_expected() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("other.log");
    std::fs::write(&log, "(1700000000.000000) vcan0 7FF#0102\n").unwrap();
    let out = replay(&log, &dir.path().join("x.csv"), &[]);
    let err = stderr(&out);
    assert!(!out.status.success());
    assert!(
        err.contains(
            "no frame of joint joint in the log (expected the ids 0x110, 0x120, 0x130, 0x140)"
        ),
        "{err}"
    );
}

#[test]
fn a_log_in_candumps_own_format_decodes() {
    // tests/fixtures/candump_golden.log: the golden frames of the default
    // layout (tests/fixtures/golden_frames.json) as `candump -l` writes
    // them on a CAN FD socket: `##` and a flags nibble for the 16-byte
    // frames, `#` for the 8-byte status frame.
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("golden.csv");
    let out = replay(&path("tests/fixtures/candump_golden.log"), &csv, &[]);
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("4 frames read (0 error frames)"), "{err}");
    let rows = Rows::read(&csv);
    assert_eq!(rows.rows.len(), 1);
    // Encoder: 0.5 rad; force: 2.0 Nm; the torque frame: −7.5 Nm; the
    // status frame: running, no fault, cycle 0x01020304.
    assert_eq!(rows.f64s("qs"), [Some(0.5)]);
    assert_eq!(rows.f64s("f"), [Some(2.0)]);
    assert_eq!(rows.f64s("tau_recorded"), [Some(-7.5)]);
    assert_eq!(rows.f64s("recorded_state"), [Some(1.0)]);
    assert_eq!(rows.f64s("recorded_fault_code"), [Some(0.0)]);
    assert_eq!(rows.f64s("cycle"), [Some(f64::from(0x0102_0304))]);
}
