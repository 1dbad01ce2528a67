//! The daemon's process lifecycle in-process: `tbac::service` with the
//! simulated servo in real-time mode over the loopback bus, its
//! notifications recorded, its requests set as signals would set them,
//! and its state directory and telemetry in a temporary directory.
//!
//! What it shows: the watchdog keeps coming through a fault and stops
//! when the loop hangs; a fault stays latched across a stop and a crash
//! until a reset with healthy inputs; each start policy; nothing of a run's
//! telemetry is lost.

// Helpers outside #[test] functions unwrap too: a failed unwrap is a failed test.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tbac::bus::{Bus, BusError, Event, Loopback, loopback};
use tbac::config::{DaemonConfig, load_daemon};
use tbac::service::{Notifier, Outcome, Requests, Service, ServiceError, SystemClock};
use tbac::sim::RawScenario;
use tbac::sim::servo::Servo;
use tbac::wire::{Frame, TorqueCommand};

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

/// config/vcan.toml with its telemetry (every 10th cycle) in `dir`, no
/// real-time demands on the test machine, and `start`.
fn config(dir: &Path, start: &str) -> (PathBuf, DaemonConfig) {
    let text = std::fs::read_to_string(Path::new(ROOT).join("config/vcan.toml")).unwrap();
    let text = text
        .replacen(
            "[telemetry]                # optional table",
            &format!(
                "[telemetry]\nfile = {:?}",
                dir.join("telemetry.csv").display().to_string()
            ),
            1,
        )
        // A loaded test machine holds the loop up now and then: deadline
        // misses are not what these tests are about.
        .replacen("deadline_misses_max = 3", "deadline_misses_max = 100000", 1)
        .replacen("cpu = 1 ", "# cpu = 1 ", 1)
        .replacen("priority = 80", "priority = 1", 1)
        .replacen("lock_memory = true", "lock_memory = false", 1)
        .replacen("start = \"on_reset\"", &format!("start = {start:?}"), 1);
    let path = dir.join("tbacd.toml");
    std::fs::write(&path, text).unwrap();
    let cfg = load_daemon(&path).unwrap();
    (path, cfg)
}

/// A joint at rest, nobody pushing, for `duration_s`, with `extra` TOML.
fn scenario(duration_s: f64, extra: &str) -> tbac::sim::Scenario {
    RawScenario::parse(&format!(
        "duration_s = {duration_s}\n[plant]\ninertia = 3.2\ndamping = 2.0\n{extra}"
    ))
    .unwrap()
    .validate()
    .unwrap()
}

/// What a run recorded: notifications and torque commands with the time
/// since the start, in order.
#[derive(Clone, Default)]
struct Seen {
    notes: Arc<Mutex<Vec<(Duration, String)>>>,
    torques: Arc<Mutex<Vec<(Duration, TorqueCommand)>>>,
    /// When the servo started, since the start [s]; the scenario's and
    /// `during`'s times count from there.
    servo_start: Arc<Mutex<Duration>>,
}

impl Seen {
    /// The notifications, their times counted from the servo's start.
    fn notes(&self) -> Vec<(Duration, String)> {
        let t0 = *self.servo_start.lock().unwrap();
        let notes = self.notes.lock().unwrap();
        notes
            .iter()
            .map(|(t, n)| (t.saturating_sub(t0), n.clone()))
            .collect()
    }

    /// The torque commands, their times counted from the servo's start.
    fn torques(&self) -> Vec<(Duration, TorqueCommand)> {
        let t0 = *self.servo_start.lock().unwrap();
        let torques = self.torques.lock().unwrap();
        torques
            .iter()
            .map(|(t, c)| (t.saturating_sub(t0), *c))
            .collect()
    }

    /// The `STATUS=` texts, in order.
    fn statuses(&self) -> Vec<String> {
        self.notes()
            .into_iter()
            .filter_map(|(_, n)| n.strip_prefix("STATUS=").map(str::to_owned))
            .collect()
    }

    fn has_status(&self, text: &str) -> bool {
        self.statuses().iter().any(|s| s.contains(text))
    }
}

/// The notifications as systemd would get them (one line each).
struct Recorder(Seen, Instant);

impl Notifier for Recorder {
    fn notify(&mut self, states: &[sd_notify::NotifyState<'_>]) {
        let mut notes = self.0.notes.lock().unwrap();
        for s in states {
            notes.push((self.1.elapsed(), s.to_string()));
        }
    }
}

/// The daemon's end of the bus: records every torque command it sends,
/// and hangs in receive while `freeze` is set (a loop that stops), and
/// panics in receive once `panic` is set (a loop with a bug).
struct Tap {
    inner: Loopback,
    layouts: tbac::wire::Layouts,
    seen: Seen,
    t0: Instant,
    freeze: Arc<AtomicBool>,
    panic: Arc<AtomicBool>,
}

impl Bus for Tap {
    fn send(&mut self, frame: &Frame) -> Result<(), BusError> {
        if frame.id == self.layouts.torque.msg.id {
            let cmd = self.layouts.torque.decode(frame).unwrap();
            self.seen
                .torques
                .lock()
                .unwrap()
                .push((self.t0.elapsed(), cmd));
        }
        self.inner.send(frame)
    }

    fn recv(&mut self, timeout: Duration) -> Result<Option<Event>, BusError> {
        while self.freeze.load(Ordering::Acquire) {
            std::thread::sleep(Duration::from_millis(5));
        }
        assert!(!self.panic.load(Ordering::Acquire), "a bug in the loop");
        self.inner.recv(timeout)
    }
}

/// One run at a time: the runs' real-time loops and servos side by side on
/// a 2-core machine starved each other's service threads for a second in
/// a CI run.
fn serial() -> std::sync::MutexGuard<'static, ()> {
    static SERIAL: Mutex<()> = Mutex::new(());
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// The run's state file in `dir` (one per configuration, named by its
/// path).
fn state_file(dir: &Path) -> PathBuf {
    let files: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "state"))
        .collect();
    assert_eq!(files.len(), 1, "{files:?}");
    files[0].clone()
}

/// Runs the service on `cfg` against the real-time servo on `scen` until
/// the servo is done, calling `during` every 10 ms with the time since the
/// start; then asks it to stop.
fn run(
    cfg: &(PathBuf, DaemonConfig),
    scen: &tbac::sim::Scenario,
    state_dir: Option<&Path>,
    during: impl FnMut(Duration, &Requests, &Seen, &AtomicBool),
) -> Seen {
    let (seen, result) = run_with(cfg, scen, state_dir, during, None);
    result.unwrap();
    seen
}

/// A configuration whose telemetry goes to a FIFO whose reader never
/// reads (a stalled disk), all but full before the run, so that the
/// service thread blocks in its first writes; and that reader
/// (non-blocking: dropping it makes the writes fail, EPIPE).
fn stalled_telemetry(dir: &Path, start: &str) -> ((PathBuf, DaemonConfig), std::fs::File) {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let fifo = dir.join("telemetry.csv");
    let made = std::process::Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap();
    assert!(made.success());
    let (path, mut cfg) = config(dir, start);
    // A row every cycle: the pipe (64 KiB) is full within a second.
    cfg.telemetry_decimation = 1;
    let open = |write: bool| {
        std::fs::OpenOptions::new()
            .read(!write)
            .write(write)
            .custom_flags(nix::fcntl::OFlag::O_NONBLOCK.bits())
            .open(&fifo)
            .unwrap()
    };
    // The reader first: a non-blocking writer needs one to open.
    let reader = open(false);
    open(true).write_all(&[b'#'; 60 * 1024]).unwrap();
    ((path, cfg), reader)
}

/// [`run`], the loop panicking at `panic_at` if given; what the service
/// returned.
fn run_with(
    (path, cfg): &(PathBuf, DaemonConfig),
    scen: &tbac::sim::Scenario,
    state_dir: Option<&Path>,
    mut during: impl FnMut(Duration, &Requests, &Seen, &AtomicBool),
    panic_at: Option<Duration>,
) -> (Seen, Result<Outcome, ServiceError>) {
    let _serial = serial();
    let seen = Seen::default();
    let t0 = Instant::now();
    let (daemon_end, mut servo_end) = loopback();
    let freeze = Arc::new(AtomicBool::new(false));
    let panic = Arc::new(AtomicBool::new(false));
    let bus = Tap {
        inner: daemon_end,
        layouts: cfg.joints[0].layouts,
        seen: seen.clone(),
        t0,
        freeze: Arc::clone(&freeze),
        panic: Arc::clone(&panic),
    };
    let service = Service {
        config: cfg.clone(),
        path: path.clone(),
        dry_run: false,
        state_dir: state_dir.map(Path::to_owned),
        watchdog_every: Duration::from_millis(50),
    };
    let requests = Requests::default();
    let mut servo = Servo::new(scen, cfg.period_s, cfg.joints[0].layouts).unwrap();
    let result = std::thread::scope(|s| {
        let daemon =
            s.spawn(|| service.run(bus, &requests, Recorder(seen.clone(), t0), SystemClock));
        // The servo starts once the loop runs, as a drive powered after
        // the controller: the scenario's times are then the loop's.
        while !seen.notes().iter().any(|(_, n)| n == "READY=1") {
            assert!(t0.elapsed() < Duration::from_secs(10), "never ready");
            std::thread::sleep(Duration::from_millis(2));
        }
        let servo_start = t0.elapsed();
        *seen.servo_start.lock().unwrap() = servo_start;
        let servo_end = &mut servo_end;
        let sim = s.spawn(move || servo.serve_realtime(servo_end, |_| {}).unwrap());
        while !sim.is_finished() {
            std::thread::sleep(Duration::from_millis(10));
            let t = t0.elapsed() - servo_start;
            during(t, &requests, &seen, &freeze);
            if panic_at.is_some_and(|p| t >= p) {
                panic.store(true, Ordering::Release);
            }
        }
        freeze.store(false, Ordering::Release);
        requests.stop.store(true, Ordering::Release);
        daemon.join().unwrap()
    });
    (seen, result)
}

/// `STOPPING=1` once, and after it only the stopping status.
fn assert_stopping_last(seen: &Seen) {
    let notes = seen.notes();
    let stop: Vec<usize> = (0..notes.len())
        .filter(|&i| notes[i].1 == "STOPPING=1")
        .collect();
    assert_eq!(stop.len(), 1, "{notes:?}");
    assert!(
        notes[stop[0]..]
            .iter()
            .all(|(_, n)| !n.starts_with("STATUS=")
                || n.starts_with("STATUS=stopping")
                || n.starts_with("STATUS=running")
                || n.starts_with("STATUS=fault")),
        "{notes:?}"
    );
    assert!(
        !notes[stop[0]..].iter().any(|(_, n)| n == "READY=1"),
        "{notes:?}"
    );
}

/// The enabled torque commands, from the first on.
fn enabled(seen: &Seen) -> Vec<(Duration, TorqueCommand)> {
    let t = seen.torques();
    let first = t.iter().position(|(_, c)| c.enable).unwrap_or(t.len());
    t[first..].to_vec()
}

/// The torque files in `dir`, sorted.
fn telemetry_files(dir: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            let name = p.file_name().unwrap().to_string_lossy();
            name.starts_with("telemetry") && name.ends_with(".csv")
        })
        .collect();
    files.sort();
    files
}

#[test]
fn a_fault_stays_latched_through_a_stop_and_a_crash_until_a_healthy_reset() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let state = d.join("state");
    let cfg = config(d, "on_reset");

    // The first run: enabled once the inputs are fresh; the sensor
    // saturates at 0.3 s and the joint faults. The watchdog goes on.
    let first = run(
        &cfg,
        &scenario(
            1.0,
            "[[sensor_fault]]\nkind = \"saturate\"\nstart_s = 0.3\nend_s = 0.6\nvalue = 30.0\n",
        ),
        Some(&state),
        |_, _, _, _| {},
    );
    let notes = first.notes();
    let ready: Vec<_> = notes.iter().filter(|(_, n)| n == "READY=1").collect();
    assert_eq!(ready.len(), 1, "{notes:?}");
    assert!(first.has_status("running; "), "{:?}", first.statuses());
    let fault_at = notes
        .iter()
        .find(|(_, n)| {
            n.starts_with("STATUS=fault: joint: the force sensor reports saturation at cycle ")
        })
        .unwrap_or_else(|| panic!("{notes:?}"))
        .0;
    assert!(
        notes
            .iter()
            .find(|(_, n)| n.starts_with("STATUS=fault"))
            .unwrap()
            .1
            .ends_with("cycles"),
        "{notes:?}"
    );
    let watchdogs_after = notes
        .iter()
        .filter(|(t, n)| *t > fault_at && n == "WATCHDOG=1")
        .count();
    assert!(
        watchdogs_after >= 5,
        "{watchdogs_after} WATCHDOG=1 after the fault: {notes:?}"
    );
    assert_stopping_last(&first);
    // Once faulted, nothing but zero torque with enable off.
    let torques = first.torques();
    let faulted = torques.iter().position(|(t, _)| *t > fault_at).unwrap();
    assert!(
        torques[faulted..]
            .iter()
            .all(|(_, c)| c.torque_nm == 0.0 && !c.enable)
    );
    // The repeated zeros at the stop count on, as any command.
    let counters: Vec<u64> = torques.iter().map(|(_, c)| c.counter).collect();
    assert!(
        counters.windows(2).all(|w| w[1] == (w[0] + 1) % 256),
        "{counters:?}"
    );
    // The telemetry holds the fault's record (code 9) and the one before,
    // though only every 10th cycle is written.
    let text = std::fs::read_to_string(d.join("telemetry.csv")).unwrap();
    let rows: Vec<Vec<f64>> = text
        .lines()
        .skip(1)
        // The numbers: the last column names the joint.
        .map(|l| l.split(',').take(11).map(|x| x.parse().unwrap()).collect())
        .collect();
    let k = rows.iter().position(|r| r[9] == 9.0).unwrap();
    assert_eq!(rows[k][8], 2.0, "state fault");
    assert_eq!(rows[k - 1][9], 0.0, "the record before the fault");
    let state_text = std::fs::read_to_string(state_file(&state)).unwrap();
    assert!(
        state_text.contains("stopped = ") && state_text.contains("saturation"),
        "{state_text}"
    );

    // The second run: the previous one stopped while faulted, so the
    // joint comes up latched; zero torque until the reset at 0.5 s, then
    // running, bumplessly. Its state file, copied while it runs, is what a
    // crash would leave.
    let (mut reset_sent, mut snapshot) = (false, None);
    let second = run(
        &cfg,
        &scenario(1.0, ""),
        Some(&state),
        |t, requests, seen, _| {
            if t > Duration::from_millis(500) && !reset_sent {
                reset_sent = true;
                requests.reset.store(true, Ordering::Release);
            }
            if t > Duration::from_millis(800) && snapshot.is_none() && seen.has_status("running") {
                snapshot = Some(std::fs::read_to_string(state_file(&state)).unwrap());
            }
        },
    );
    assert!(
        second.has_status(
            "fault: joint: restarted: the previous run stopped with a fault latched since "
        ),
        "{:?}",
        second.statuses()
    );
    let on = enabled(&second);
    assert!(!on.is_empty(), "never enabled: {:?}", second.statuses());
    assert!(
        on[0].0 > Duration::from_millis(500),
        "enabled before the reset"
    );
    assert!(
        on[0].1.torque_nm.abs() < 0.05,
        "first torque after the reset: {:?}",
        on[0]
    );
    assert!(second.has_status("running; "));

    // A crash: the state file as it was while running.
    let snapshot = snapshot.unwrap();
    assert!(!snapshot.contains("stopped"), "{snapshot}");
    std::fs::write(state_file(&state), snapshot).unwrap();
    // The third run: latched after the unclean end. A reset while the
    // force sensor is still silent is refused and says why; once it is
    // back (0.5 s) a reset is taken (asked every 100 ms from 0.6 s on, so
    // that a loaded machine's late samples cannot make the test fail; 2 s
    // for it, as a loaded machine's simulated sensor lags).
    let (mut first_reset, mut last_reset) = (false, Duration::ZERO);
    let third = run(
        &cfg,
        &scenario(
            2.0,
            "[[sensor_fault]]\nkind = \"silent\"\nstart_s = 0.0\nend_s = 0.5\n",
        ),
        Some(&state),
        |t, requests, seen, _| {
            if t > Duration::from_millis(250) && !first_reset {
                first_reset = true;
                requests.reset.store(true, Ordering::Release);
            }
            if t > Duration::from_millis(600)
                && t - last_reset >= Duration::from_millis(100)
                && !seen.has_status("running")
            {
                last_reset = t;
                requests.reset.store(true, Ordering::Release);
            }
        },
    );
    let statuses = third.statuses();
    assert!(
        third.has_status("fault: joint: restarted: the previous run did not stop cleanly since "),
        "{statuses:?}"
    );
    assert!(
        third.has_status("(reset refused: an input is still bad: no force sample yet)"),
        "{statuses:?}"
    );
    let on = enabled(&third);
    assert!(
        !on.is_empty() && on[0].0 > Duration::from_millis(600),
        "{statuses:?}"
    );
    assert!(on[0].1.torque_nm.abs() < 0.05);

    // Every run's telemetry is still there.
    assert_eq!(telemetry_files(d).len(), 3, "{:?}", telemetry_files(d));
}

#[test]
fn each_start_policy_after_each_ending() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let state = d.join("state");
    let short = scenario(0.4, "");
    let first_status = |seen: &Seen| {
        seen.statuses()
            .into_iter()
            .find(|s| !s.starts_with("starting"))
            .unwrap_or_default()
    };
    // on_reset: the first run and the one after a clean stop are enabled.
    let on_reset = config(d, "on_reset");
    for _ in 0..2 {
        let seen = run(&on_reset, &short, Some(&state), |_, _, _, _| {});
        assert!(
            first_status(&seen).starts_with("running"),
            "{:?}",
            seen.statuses()
        );
        assert!(!enabled(&seen).is_empty());
    }
    // always_reset: even after a clean stop, it waits.
    let always = config(d, "always_reset");
    let seen = run(&always, &short, Some(&state), |_, _, _, _| {});
    assert!(
        first_status(&seen).starts_with("fault: joint: restarted: every start waits for a reset"),
        "{:?}",
        seen.statuses()
    );
    assert!(enabled(&seen).is_empty());
    // That run stopped latched; on_reset keeps it latched.
    let seen = run(&on_reset, &short, Some(&state), |_, _, _, _| {});
    assert!(first_status(&seen).contains("stopped with a fault latched"));
    assert!(enabled(&seen).is_empty());
    // enabled: after a stop while latched, enabled all the same.
    let enabled_cfg = config(d, "enabled");
    assert!(
        enabled_cfg
            .1
            .warnings
            .iter()
            .any(|w| w.contains("realtime.start"))
    );
    let seen = run(&enabled_cfg, &short, Some(&state), |_, _, _, _| {});
    assert!(
        first_status(&seen).starts_with("running"),
        "{:?}",
        seen.statuses()
    );
    // After an unclean end (the file of a run that never stopped):
    // always_reset and on_reset latch, enabled does not.
    let crashed = |state: &Path| {
        let file = state_file(state);
        let text = std::fs::read_to_string(&file).unwrap();
        let running: String = text
            .lines()
            .filter(|l| !l.starts_with("stopped"))
            .map(|l| format!("{l}\n"))
            .collect();
        std::fs::write(&file, running).unwrap();
    };
    for (cfg, latched) in [(&always, true), (&on_reset, true), (&enabled_cfg, false)] {
        crashed(&state);
        let seen = run(cfg, &short, Some(&state), |_, _, _, _| {});
        let first = first_status(&seen);
        assert_eq!(
            first.contains("restarted: "),
            latched,
            "{}: {first}",
            cfg.1.start.name()
        );
        assert_eq!(enabled(&seen).is_empty(), latched);
    }
    // on_reset without a state directory cannot know: latched.
    let seen = run(&on_reset, &short, None, |_, _, _, _| {});
    assert!(
        first_status(&seen).contains("no state directory tells how the previous run ended"),
        "{:?}",
        seen.statuses()
    );
    assert!(enabled(&seen).is_empty());
}

#[test]
fn the_watchdog_stops_while_the_loop_hangs_and_comes_back_with_it() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path(), "enabled");
    let (freeze_at, thaw_at) = (Duration::from_millis(400), Duration::from_millis(900));
    // When the freeze and the thaw really happened.
    let (mut frozen, mut thawed) = (None, None);
    let seen = run(&cfg, &scenario(1.3, ""), None, |t, _, _, freeze| {
        if t >= freeze_at && frozen.is_none() {
            freeze.store(true, Ordering::Release);
            frozen = Some(t);
        }
        if t >= thaw_at && thawed.is_none() {
            freeze.store(false, Ordering::Release);
            thawed = Some(t);
        }
    });
    let (frozen, thawed) = (frozen.unwrap(), thawed.unwrap());
    let watchdogs: Vec<Duration> = seen
        .notes()
        .into_iter()
        .filter(|(_, n)| n == "WATCHDOG=1")
        .map(|(t, _)| t)
        .collect();
    // Some before; none from a while after the freeze (the loop may end
    // the cycle it was in; the notifier looks every 20 ms and sends at
    // most every 50 ms) to the thaw; some after.
    let grace = Duration::from_millis(150);
    assert!(watchdogs.iter().any(|&t| t < frozen), "{watchdogs:?}");
    assert!(
        !watchdogs.iter().any(|&t| t > frozen + grace && t < thawed),
        "{watchdogs:?} frozen {frozen:?} thawed {thawed:?}"
    );
    assert!(watchdogs.iter().any(|&t| t > thawed), "{watchdogs:?}");
}

#[test]
fn a_loop_that_panics_leaves_zero_torque_the_drive_accepts_and_an_unclean_end() {
    let dir = tempfile::tempdir().unwrap();
    let state = dir.path().join("state");
    let cfg = config(dir.path(), "on_reset");
    let (seen, result) = run_with(
        &cfg,
        &scenario(
            0.6,
            "[[sensor_force]]\nstart_s = 0.1\nend_s = 0.6\nvalue = 1.0\n",
        ),
        Some(&state),
        |_, _, _, _| {},
        Some(Duration::from_millis(300)),
    );
    assert!(matches!(result, Err(ServiceError::Panicked)), "{result:?}");
    // Torque until the panic, then zero torque with enable off, the
    // counter going on (a drive that checks it takes every one).
    let t = seen.torques();
    assert!(t.iter().any(|(_, c)| c.enable && c.torque_nm.abs() > 0.1));
    let last_on = t.iter().rposition(|(_, c)| c.enable).unwrap();
    let zeros = &t[last_on + 1..];
    let repeat = cfg.1.joints[0].safety.zero_repeat_cycles as usize;
    assert!(zeros.len() >= repeat, "{} zero frames", zeros.len());
    assert!(zeros.iter().all(|(_, c)| c.torque_nm == 0.0 && !c.enable));
    let counters: Vec<u64> = t.iter().map(|(_, c)| c.counter).collect();
    assert!(
        counters.windows(2).all(|w| w[1] == (w[0] + 1) % 256),
        "{counters:?}"
    );
    // Not a clean stop: the next start comes up latched.
    let text = std::fs::read_to_string(state_file(&state)).unwrap();
    assert!(!text.contains("stopped"), "{text}");
}

#[test]
fn a_reload_tightens_the_torque_bound_live_and_refuses_a_looser_limit() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path(), "enabled");
    let original = std::fs::read_to_string(&cfg.0).unwrap();
    // 𝓕 and the hard limits from ±7.5 / ±8 Nm down to ±2.5 / ±2.6 Nm.
    let tighter = original
        .replacen(
            "torque_min = -7.5\ntorque_max = 7.5",
            "torque_min = -2.5\ntorque_max = 2.5",
            1,
        )
        .replacen("torque_min = -8.0 ", "torque_min = -2.6 ", 1)
        .replacen("torque_max = 8.0", "torque_max = 2.6", 1);
    assert_ne!(tighter, original);
    // Back to the original limits: looser than the running ones.
    let looser = original.clone();
    // A load of −3 Nm on the link from 0.1 s: the joint holds it with +3 Nm.
    let load = "[[link_force]]\nstart_s = 0.1\nend_s = 1.6\nvalue = -3.0\nrise_s = 0.1\n";
    // The second file is written only once the first has been seen taken
    // (a torque on the new bound): a loaded machine may read a reload late,
    // and reading the looser file for both would test nothing.
    let on_new_bound = |c: &TorqueCommand| c.enable && (c.torque_nm.abs() - 2.5).abs() < 1e-12;
    let (mut tightened, mut taken, mut loosened) = (false, None, None);
    let seen = run(&cfg, &scenario(1.6, load), None, |t, requests, seen, _| {
        if t > Duration::from_millis(700) && !tightened {
            tightened = true;
            std::fs::write(&cfg.0, &tighter).unwrap();
            requests.reload.store(true, Ordering::Release);
        }
        if tightened && taken.is_none() {
            taken = seen
                .torques()
                .iter()
                .find(|(_, c)| on_new_bound(c))
                .map(|(t, _)| *t);
        }
        if let Some(taken) = taken
            && t > taken.max(Duration::from_millis(1100))
            && loosened.is_none()
        {
            loosened = Some(t);
            std::fs::write(&cfg.0, &looser).unwrap();
            requests.reload.store(true, Ordering::Release);
        }
    });
    let on = enabled(&seen);
    assert!(!seen.has_status("fault"), "{:?}", seen.statuses());
    let taken = taken.expect("the tightening never taken");
    let loosened = loosened.expect("the looser file never written");
    // Before: the load needs more than the new bound. (The real-time
    // servo on a loaded machine makes the torque's course vary: the claims
    // are bounds, the bumplessness is tests/retune.rs's.)
    let ms = Duration::from_millis;
    assert!(
        on.iter().any(|(t, c)| *t < ms(700) && c.torque_nm > 2.5),
        "{on:?}"
    );
    // After: the first torque on the new bound comes after the reload, and
    // from it on, through the second, refused, reload, every torque is
    // within it to the end.
    let last_outside = on
        .iter()
        .rposition(|(_, c)| c.torque_nm.abs() > 2.5 + 1e-12)
        .map_or(Duration::ZERO, |i| on[i].0);
    assert!(
        taken > ms(700) && last_outside < taken,
        "the last torque outside ±2.5 Nm at {last_outside:?}, the new bound taken at {taken:?}"
    );
    assert!(
        on.iter().any(|(t, c)| *t > loosened && on_new_bound(c)),
        "nothing on the bound after the refused reload at {loosened:?}: {on:?}"
    );
    // No torque command leaves the hard limits the run started with.
    assert!(on.iter().all(|(_, c)| c.torque_nm.abs() <= 8.0));
}

/// The service on `cfg` with the real-time servo on `scen` started at once
/// (not after `READY=1`: a run may never get there), `before` applied to
/// the requests before the run starts; a stop once the servo is done.
/// What the service returned.
fn run_at_once(
    (path, cfg): &(PathBuf, DaemonConfig),
    scen: &tbac::sim::Scenario,
    state_dir: Option<&Path>,
    before: impl FnOnce(&Requests),
) -> (Seen, Result<Outcome, ServiceError>) {
    let _serial = serial();
    let seen = Seen::default();
    let t0 = Instant::now();
    let (daemon_end, mut servo_end) = loopback();
    let bus = Tap {
        inner: daemon_end,
        layouts: cfg.joints[0].layouts,
        seen: seen.clone(),
        t0,
        freeze: Arc::new(AtomicBool::new(false)),
        panic: Arc::new(AtomicBool::new(false)),
    };
    let service = Service {
        config: cfg.clone(),
        path: path.clone(),
        dry_run: false,
        state_dir: state_dir.map(Path::to_owned),
        watchdog_every: Duration::from_millis(50),
    };
    let requests = Requests::default();
    before(&requests);
    let mut servo = Servo::new(scen, cfg.period_s, cfg.joints[0].layouts).unwrap();
    let result = std::thread::scope(|s| {
        let daemon =
            s.spawn(|| service.run(bus, &requests, Recorder(seen.clone(), t0), SystemClock));
        let servo_end = &mut servo_end;
        let sim = s.spawn(move || servo.serve_realtime(servo_end, |_| {}));
        while !sim.is_finished() && !daemon.is_finished() {
            std::thread::sleep(Duration::from_millis(10));
        }
        requests.stop.store(true, Ordering::Release);
        let result = daemon.join().unwrap();
        let _ = sim.join().unwrap();
        result
    });
    (seen, result)
}

/// After the last enabled command (if any), only zero torque with enable
/// off, at least `safety.zero_repeat_cycles` of it: the loop's orderly way
/// out.
fn assert_zeros_last(seen: &Seen, cfg: &DaemonConfig) {
    let t = seen.torques();
    let last_on = t.iter().rposition(|(_, c)| c.enable).map_or(0, |i| i + 1);
    let zeros = &t[last_on..];
    let repeat = cfg.joints[0].safety.zero_repeat_cycles as usize;
    assert!(zeros.len() >= repeat, "{} zero frames: {t:?}", zeros.len());
    assert!(zeros.iter().all(|(_, c)| c.torque_nm == 0.0 && !c.enable));
}

/// Issue 20, item 8: the telemetry file in a directory that does not
/// exist (`--check-config` accepts it), `start = "enabled"`, the servo
/// pushing from the start: the error comes after the loop's thread
/// started; the loop is stopped before `run()` returns it (zero torque,
/// `STOPPING=1`), and nothing is sent after.
#[test]
fn an_error_after_the_loop_started_stops_the_loop_before_it_is_returned() {
    let dir = tempfile::tempdir().unwrap();
    let (path, mut cfg) = config(dir.path(), "enabled");
    cfg.telemetry_file = Some(dir.path().join("no such directory/telemetry.csv"));
    let cfg = (path, cfg);
    let load = "[[link_force]]\nstart_s = 0.0\nend_s = 0.5\nvalue = -3.0\n";
    let (seen, result) = run_at_once(&cfg, &scenario(0.5, load), None, |_| {});
    assert!(
        matches!(
            &result,
            Err(ServiceError::File {
                what: "cannot create",
                ..
            })
        ),
        "{result:?}"
    );
    let sent_at_return = seen.torques().len();
    assert_zeros_last(&seen, &cfg.1);
    let notes = seen.notes();
    assert_eq!(
        notes.iter().filter(|(_, n)| n == "STOPPING=1").count(),
        1,
        "{notes:?}"
    );
    assert!(!notes.iter().any(|(_, n)| n == "READY=1"), "{notes:?}");
    // The loop was joined: its bus is gone with it.
    std::thread::sleep(Duration::from_millis(100));
    assert_eq!(seen.torques().len(), sent_at_return);
}

/// Issue 20, item 9: a stop asked before `run()` (on_reset, the first
/// run, so it would start enabled): no enabled command, `STOPPING=1`
/// without `READY=1` or `WATCHDOG=1` before or after, and the state file
/// says stopped.
#[test]
fn a_stop_before_the_loop_exists_enables_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let state = dir.path().join("state");
    let cfg = config(dir.path(), "on_reset");
    let (seen, result) = run_at_once(
        &cfg,
        &scenario(
            0.4,
            "[[link_force]]\nstart_s = 0.0\nend_s = 0.4\nvalue = -3.0\n",
        ),
        Some(&state),
        |r| r.stop.store(true, Ordering::Release),
    );
    result.unwrap();
    assert!(enabled(&seen).is_empty(), "{:?}", seen.torques());
    let notes = seen.notes();
    assert!(notes.iter().any(|(_, n)| n == "STOPPING=1"), "{notes:?}");
    assert!(
        !notes
            .iter()
            .any(|(_, n)| n == "READY=1" || n == "WATCHDOG=1" || n.starts_with("STATUS=running")),
        "{notes:?}"
    );
    let text = std::fs::read_to_string(state_file(&state)).unwrap();
    assert!(text.contains("stopped = "), "{text}");
}

/// Issue 20, item 10: the telemetry goes to a FIFO whose reader never
/// reads (a stalled disk), all but full: the service thread blocks in its
/// write from the start, the
/// loop runs on, and `WATCHDOG=1` keeps coming from the loop's progress.
/// When the reader goes away the write fails, and that error takes the
/// orderly stop. (The other direction, a stuck loop stopping the pings:
/// `the_watchdog_stops_while_the_loop_hangs_and_comes_back_with_it`.)
#[test]
fn a_stalled_telemetry_writer_holds_up_neither_the_watchdog_nor_the_stop() {
    let dir = tempfile::tempdir().unwrap();
    let (cfg, reader) = stalled_telemetry(dir.path(), "enabled");
    let mut reader = Some(reader);
    let gone_at = Duration::from_millis(1800);
    let (seen, result) = run_with(
        &cfg,
        &scenario(2.2, ""),
        None,
        |t, _, _, _| {
            if t >= gone_at {
                reader = None;
            }
        },
        None,
    );
    assert!(
        matches!(
            &result,
            Err(ServiceError::Telemetry(_) | ServiceError::File { .. })
        ),
        "{result:?}"
    );
    let ms = Duration::from_millis;
    // The service thread was held up (no STATUS= for over a second) ...
    assert!(
        !seen
            .notes()
            .iter()
            .any(|(t, n)| n.starts_with("STATUS=") && *t > ms(300) && *t < ms(1750)),
        "{:?}",
        seen.notes()
    );
    // ... and the loop ran on while it was.
    let on = enabled(&seen);
    assert!(
        on.iter()
            .filter(|(t, _)| *t > ms(1000) && *t < ms(1700))
            .count()
            > 300,
        "{} enabled commands",
        on.len()
    );
    // No gap in the pings while it did (sent at most every 50 ms).
    let pings: Vec<Duration> = seen
        .notes()
        .into_iter()
        .filter(|(t, n)| n == "WATCHDOG=1" && *t > ms(100) && *t < ms(1750))
        .map(|(t, _)| t)
        .collect();
    assert!(pings.len() > 10, "{pings:?}");
    let gap = pings.windows(2).map(|w| w[1] - w[0]).max().unwrap();
    assert!(gap < ms(400), "a {gap:?} gap: {pings:?}");
    // The write's failure stopped the loop in order.
    assert_stopping_last(&seen);
    assert_zeros_last(&seen, &cfg.1);
}

/// A notifier that panics at the first `STATUS=running` (a bug in the
/// service thread).
struct Panicky(Recorder);

impl Notifier for Panicky {
    fn notify(&mut self, states: &[sd_notify::NotifyState<'_>]) {
        self.0.notify(states);
        assert!(
            !states
                .iter()
                .any(|s| s.to_string().starts_with("STATUS=running")),
            "a bug in the service thread"
        );
    }
}

/// Sweep: a panic of the service thread while the loop runs (here in its
/// notifier) unwinds through `run()`: the loop is stopped and joined on the
/// way (zero torque last), not left running on its own.
#[test]
fn a_panic_of_the_service_thread_stops_the_loop_on_its_way_out() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let (path, cfg) = config(dir.path(), "enabled");
    let seen = Seen::default();
    let t0 = Instant::now();
    let (daemon_end, mut servo_end) = loopback();
    let bus = Tap {
        inner: daemon_end,
        layouts: cfg.joints[0].layouts,
        seen: seen.clone(),
        t0,
        freeze: Arc::new(AtomicBool::new(false)),
        panic: Arc::new(AtomicBool::new(false)),
    };
    let service = Service {
        config: cfg.clone(),
        path,
        dry_run: false,
        state_dir: None,
        watchdog_every: Duration::from_millis(50),
    };
    let requests = Requests::default();
    let scen = scenario(
        0.6,
        "[[link_force]]\nstart_s = 0.0\nend_s = 0.6\nvalue = -3.0\n",
    );
    let mut servo = Servo::new(&scen, cfg.period_s, cfg.joints[0].layouts).unwrap();
    let joined = std::thread::scope(|s| {
        let notifier = Panicky(Recorder(seen.clone(), t0));
        let daemon = s.spawn(|| service.run(bus, &requests, notifier, SystemClock));
        let servo_end = &mut servo_end;
        let sim = s.spawn(move || servo.serve_realtime(servo_end, |_| {}));
        let joined = daemon.join();
        let _ = sim.join();
        joined
    });
    assert!(joined.is_err(), "the service thread did not panic");
    assert!(!enabled(&seen).is_empty(), "never enabled");
    let sent = seen.torques().len();
    assert_zeros_last(&seen, &cfg);
    std::thread::sleep(Duration::from_millis(100));
    assert_eq!(seen.torques().len(), sent, "the loop runs on");
}

/// Review: a SIGTERM while the service thread is blocked in a telemetry
/// write (a stalled disk, the FIFO nobody reads) stops the loop all the
/// same: zero torque within a few cycles, not when the write comes back
/// (under systemd, `TimeoutStopSec=` would SIGKILL the process first, and
/// that way out sends no zero torque).
#[test]
fn a_stop_while_the_service_thread_is_blocked_stops_the_loop() {
    let dir = tempfile::tempdir().unwrap();
    let (cfg, reader) = stalled_telemetry(dir.path(), "enabled");
    let mut reader = Some(reader);
    let ms = Duration::from_millis;
    let (stop_at, gone_at) = (ms(800), ms(1800));
    let (seen, _) = run_with(
        &cfg,
        &scenario(2.2, ""),
        None,
        |t, requests, _, _| {
            if t >= stop_at {
                requests.stop.store(true, Ordering::Release);
            }
            if t >= gone_at {
                reader = None;
            }
        },
        None,
    );
    let on = enabled(&seen);
    assert!(
        on.iter().any(|(t, c)| *t < stop_at && c.enable),
        "never enabled"
    );
    let late: Vec<_> = on
        .iter()
        .filter(|(t, c)| *t > stop_at + ms(200) && c.enable)
        .collect();
    assert!(
        late.is_empty(),
        "{} enabled commands after the stop, the last at {:?}",
        late.len(),
        late.last().map(|(t, _)| *t)
    );
    assert_zeros_last(&seen, &cfg.1);
}

/// Review: a reset asked while the daemon starts (SIGUSR1 before its loop
/// exists: meant for the run before, or sent blind), on a start that comes
/// up latched (`on_reset`, no state directory to tell): a reset is weighed
/// on the inputs at the moment it is asked, and then there were none. It
/// is dropped with a warning, not applied once the loop runs: the joint
/// stays latched, nothing is enabled.
#[test]
fn a_reset_asked_before_the_loop_exists_is_not_applied_later() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path(), "on_reset");
    let (seen, result) = run_at_once(&cfg, &scenario(0.6, ""), None, |r| {
        r.reset.store(true, Ordering::Release)
    });
    result.unwrap();
    assert!(enabled(&seen).is_empty(), "{:?}", enabled(&seen).first());
    assert!(seen.has_status("fault: "), "{:?}", seen.statuses());
}

/// Review: a reset asked while the service thread is blocked in a
/// telemetry write (a stalled disk) is weighed when it is asked, on the
/// inputs of that moment; not seconds later, whenever the disk comes back
/// (by then whoever asked may be at the joint).
#[test]
fn a_reset_while_the_service_thread_is_blocked_is_weighed_when_asked() {
    use std::io::Read;
    let dir = tempfile::tempdir().unwrap();
    // Latched from the start: on_reset without a state directory.
    let (cfg, mut reader) = stalled_telemetry(dir.path(), "on_reset");
    let ms = Duration::from_millis;
    let (reset_at, back_at) = (ms(600), ms(1500));
    let mut asked = false;
    let mut buf = vec![0u8; 1 << 16];
    let seen = run(&cfg, &scenario(2.0, ""), None, |t, requests, _, _| {
        if t >= reset_at && !asked {
            asked = true;
            requests.reset.store(true, Ordering::Release);
        }
        if t >= back_at {
            while reader.read(&mut buf).is_ok_and(|n| n > 0) {}
        }
    });
    // The service thread was held up while the reset was asked ...
    assert!(
        !seen
            .notes()
            .iter()
            .any(|(t, n)| n.starts_with("STATUS=") && *t > ms(400) && *t < ms(1400)),
        "{:?}",
        seen.notes()
    );
    // ... and the reset was taken then.
    let first = enabled(&seen).first().map(|(t, _)| *t);
    assert!(
        first.is_some_and(|t| t < reset_at + ms(200)),
        "first enabled command at {first:?}"
    );
}
