//! A joint with a CiA 402 drive, in-process: the daemon's service (the
//! drive's start-up over SDO and NMT, then the loop in timer mode as the
//! SYNC producer) against the simulated CiA 402 drive of `tbac-sim` over
//! the loopback bus, lock-step (a period per RPDO).
//!
//! What it shows: the start-up configures the drive for CST and starts
//! it; the power state machine walks it to Operation enabled before any
//! torque; Experiment III through the drive equals the offline run (the
//! torque quantised to the drive's per mille, as the scenario's
//! `drive.torque_resolution` makes the offline plant apply it); no torque
//! outside Operation enabled; at the stop the drive is shut down; a drive
//! fault (EMCY) latches, zeroes the torque and is reset by SIGUSR1 with a
//! rising edge of controlword bit 7; a refused SDO stops the start naming
//! the object.

// Helpers outside #[test] functions unwrap too: a failed unwrap is a failed test.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tbac::bus::{Bus, BusError, Event, Loopback, loopback};
use tbac::canopen::cia402::PowerState;
use tbac::config::{DaemonConfig, load_daemon};
use tbac::service::{Notifier, Requests, Service, ServiceError, SystemClock};
use tbac::sim::cia402::{Device, DeviceFaults};
use tbac::sim::servo::Servo;
use tbac::sim::{RawScenario, Scenario, simulate};
use tbac::wire::Frame;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

/// config/cia402.toml with its telemetry (every cycle) in `dir`, no
/// real-time demands on the test machine, enabled at start.
fn config(dir: &Path) -> (PathBuf, DaemonConfig) {
    let text = std::fs::read_to_string(Path::new(ROOT).join("config/cia402.toml")).unwrap();
    let text = text
        .replacen(
            "file = \"/var/log/tbac/telemetry.csv\"",
            &format!(
                "file = {:?}",
                dir.join("telemetry.csv").display().to_string()
            ),
            1,
        )
        .replacen("decimation = 10 ", "decimation = 1 ", 1)
        .replacen("deadline_misses_max = 3", "deadline_misses_max = 100000", 1)
        .replacen("cpu = 1 ", "# cpu = 1 ", 1)
        .replacen("priority = 80", "priority = 1", 1)
        .replacen("lock_memory = true", "lock_memory = false", 1)
        .replacen("require_rt = true", "require_rt = false", 1)
        .replacen("start = \"on_reset\"", "start = \"enabled\"", 1)
        // A loaded machine may hold the simulated drive up for a while.
        .replacen("encoder_stale_cycles = 3", "encoder_stale_cycles = 500", 1)
        .replacen("force_stale_cycles = 3", "force_stale_cycles = 500", 1);
    let path = dir.join("tbacd.toml");
    std::fs::write(&path, text).unwrap();
    let cfg = load_daemon(&path).unwrap();
    (path, cfg)
}

/// Experiment III, the drive's resolutions in the plant: position in
/// 4096 increments per revolution, torque in per mille of 1 Nm; `extra`
/// inside `[drive]`.
fn scenario(extra: &str) -> Scenario {
    let text = std::fs::read_to_string(Path::new(ROOT).join("config/scenarios/exp3.toml")).unwrap();
    RawScenario::parse(&format!(
        "{text}\n[encoder]\ncounts_per_rad = {}\n[drive]\ntorque_resolution = 0.001\n{extra}",
        4096.0 / std::f64::consts::TAU
    ))
    .unwrap()
    .validate()
    .unwrap()
}

/// Every frame the daemon sent, with the drive's power state when it
/// went out.
#[derive(Clone, Default)]
struct Seen {
    sent: Arc<Mutex<Vec<Frame>>>,
    notes: Arc<Mutex<Vec<String>>>,
}

struct Tap(Loopback, Seen);

impl Bus for Tap {
    fn send(&mut self, frame: &Frame) -> Result<(), BusError> {
        self.1.sent.lock().unwrap().push(*frame);
        self.0.send(frame)
    }

    fn recv(&mut self, timeout: Duration) -> Result<Option<Event>, BusError> {
        self.0.recv(timeout)
    }
}

struct Recorder(Seen);

impl Notifier for Recorder {
    fn notify(&mut self, states: &[sd_notify::NotifyState<'_>]) {
        let mut notes = self.0.notes.lock().unwrap();
        notes.extend(states.iter().map(ToString::to_string));
    }
}

/// What the simulated drive went through, period by period: its power
/// state and the torque it applied [Nm].
type DriveLog = Vec<(PowerState, f64)>;

/// What a run gives: the service's result, what it sent, the drive's log
/// and the drive itself.
type Run = (Result<(), ServiceError>, Seen, DriveLog, Device);

/// Runs the service on `cfg` against the simulated drive on `scen`
/// (lock-step, with the scenario's `[drive.cia402]` faults) until the
/// drive has served the scenario, or `during` (called every 10 ms) returns
/// false; then stops the service and lets the drive serve what the stop
/// sends.
fn run(
    (path, cfg): &(PathBuf, DaemonConfig),
    scen: &Scenario,
    mut during: impl FnMut(Duration, &Requests, &Seen) -> bool,
) -> Run {
    let seen = Seen::default();
    let (daemon_end, mut drive_end) = loopback();
    let d = cfg.joints[0].drive.unwrap();
    let service = Service {
        config: cfg.clone(),
        path: path.clone(),
        dry_run: false,
        state_dir: None,
        watchdog_every: Duration::from_millis(50),
    };
    let requests = Requests::default();
    let mut servo = Servo::new(scen, cfg.period_s, cfg.joints[0].layouts).unwrap();
    let faults = DeviceFaults::of(scen);
    let (mut device, boot) = Device::new(d.setup.node, d.setup.rated_torque_mnm, 3, 100, faults);
    let mut log = DriveLog::new();
    let result = std::thread::scope(|s| {
        let bus = Tap(daemon_end, seen.clone());
        let daemon = s.spawn(|| {
            service
                .run(bus, &requests, Recorder(seen.clone()), SystemClock)
                .map(|_| ())
        });
        let sim = s.spawn(|| {
            let served = tbac::sim::cia402::serve(
                &mut servo,
                &mut device,
                boot,
                &mut drive_end,
                d.rad_per_increment(),
                d.gear_ratio,
                Duration::from_secs(5),
                None,
                |_, dev| log.push((dev.power(), dev.torque_nm())),
            );
            (served, drive_end, device, log)
        });
        let t0 = Instant::now();
        let mut going = true;
        while going && !sim.is_finished() && !daemon.is_finished() {
            std::thread::sleep(Duration::from_millis(10));
            going = during(t0.elapsed(), &requests, &seen);
        }
        requests.stop.store(true, Ordering::Release);
        let (served, mut drive_end, mut device, log) = sim.join().unwrap();
        // The stop's frames: the drive takes them as a drive on the bus
        // would, every SYNC a period.
        let mut take = |f: Frame| {
            if f.id == tbac::canopen::SYNC {
                device.sync(0.0);
            } else {
                device.handle(&f);
            }
        };
        let stop_until = Instant::now() + Duration::from_secs(2);
        while Instant::now() < stop_until && !daemon.is_finished() {
            if let Ok(Some(Event::Frame(f, _))) = drive_end.recv(Duration::from_millis(5)) {
                take(f);
            }
        }
        while let Ok(Some(Event::Frame(f, _))) = drive_end.recv(Duration::from_millis(50)) {
            take(f);
        }
        let result = daemon.join().unwrap();
        if result.is_ok() && going {
            served.unwrap();
        }
        (result, log, device)
    });
    let (result, log, device) = result;
    (result, seen, log, device)
}

fn csv_rows(path: &Path) -> Vec<Vec<f64>> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .skip(1)
        // The numbers: the last column names the joint.
        .map(|l| l.split(',').take(11).map(|x| x.parse().unwrap()).collect())
        .collect()
}

/// The RPDOs the daemon sent: (controlword, target torque per mille).
fn rpdos(seen: &Seen) -> Vec<(u16, i16)> {
    seen.sent
        .lock()
        .unwrap()
        .iter()
        .filter(|f| f.id.id == 0x205)
        .map(|f| {
            let p = f.payload();
            (
                u16::from_le_bytes([p[0], p[1]]),
                i16::from_le_bytes([p[2], p[3]]),
            )
        })
        .collect()
}

#[test]
fn experiment_iii_through_a_cia402_drive_equals_the_offline_run() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let scen = scenario("");
    let (result, seen, log, device) = run(&cfg, &scen, |_, _, _| true);
    result.unwrap();
    // The start-up: reset communication, SDO configuration, NMT start.
    let sent = seen.sent.lock().unwrap().clone();
    assert_eq!(sent[0].id.id, 0x000);
    assert_eq!(sent[0].payload(), [0x82, 5]);
    let start = sent
        .iter()
        .position(|f| f.id.id == 0 && f.payload() == [0x01, 5])
        .unwrap();
    assert!(sent[..start].iter().filter(|f| f.id.id == 0x605).count() >= 20);
    assert!(
        sent[..start]
            .iter()
            .all(|f| f.id.id != 0x205 && f.id.id != 0x080),
        "no PDO, no SYNC before the NMT start"
    );
    // The drive walked up; torque only in Operation enabled.
    assert!(
        log.iter()
            .all(|(state, tau)| *tau == 0.0 || *state == PowerState::OperationEnabled)
    );
    let words = rpdos(&seen);
    let first_torque = words.iter().position(|&(_, t)| t != 0).unwrap();
    let mut walk: Vec<u16> = words[..first_torque].iter().map(|w| w.0).collect();
    walk.dedup();
    // Disable voltage until the inputs are fresh (if they are not at the
    // first cycle), then Shutdown, Switch on, Enable operation.
    let walk = walk.strip_prefix(&[0x00]).unwrap_or(&walk);
    assert_eq!(walk, [0x06, 0x07, 0x0F], "{walk:?}");

    // Every cycle running equals the offline run of the same scenario.
    let gains = cfg.1.joints[0].gains;
    let offline = simulate(&gains, &scen).unwrap();
    let rows: Vec<Vec<f64>> = csv_rows(&dir.path().join("telemetry.csv"))
        .into_iter()
        .skip_while(|r| r[8] != 1.0)
        .collect();
    let all = csv_rows(&dir.path().join("telemetry.csv"));
    assert!(
        rows.len() >= offline.len(),
        "{} rows running of {}: the first {:?}, the last {:?}",
        rows.len(),
        all.len(),
        &all[..3.min(all.len())],
        all.last()
    );
    for (k, (r, s)) in rows.iter().zip(&offline).enumerate() {
        let want = [s.measured.q_s, s.q_x, s.tau, s.measured.f];
        for (got, want) in r[1..5].iter().zip(want) {
            // The drive's torque is in per mille: the daemon sends the
            // controller's torque rounded to 0.001 Nm, the offline plant
            // applies it so rounded; τ itself is the controller's.
            let tol = 1e-9 * (1.0 + want.abs());
            assert!(
                (got - want).abs() <= tol.max(if want == s.tau { 0.0005 } else { 0.0 }),
                "cycle {k}: {r:?} vs {want}"
            );
        }
    }
    assert!(rows.iter().any(|r| r[3].abs() >= 7.5), "never saturated");
    // At the stop: zero torque, and the drive shut down.
    assert_eq!(words.last().map(|w| w.1), Some(0));
    assert!(
        words.iter().rev().take(5).all(|w| w.0 == 0x06),
        "{:?}",
        &words[words.len() - 5..]
    );
    assert_eq!(device.power(), PowerState::ReadyToSwitchOn);
}

#[test]
fn a_drive_fault_latches_zeroes_the_torque_and_a_reset_clears_it_on_an_edge() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let scen = scenario("[drive.cia402]\nfault_at_s = 1.0\n");
    let mut reset_sent = false;
    let (result, seen, log, device) = run(&cfg, &scen, |t, requests, _| {
        if t > Duration::from_secs(4) && !reset_sent {
            requests.reset.store(true, Ordering::Release);
            reset_sent = true;
        }
        true
    });
    result.unwrap();
    // The drive's own fault: the telemetry says code 18 from the period
    // the daemon saw it.
    let rows = csv_rows(&dir.path().join("telemetry.csv"));
    let fault = rows.iter().position(|r| r[9] == 18.0).unwrap();
    assert!(rows[fault..].iter().take(50).all(|r| r[3] == 0.0));
    // Torque only in Operation enabled, at the drive.
    assert!(
        log.iter()
            .all(|(state, tau)| *tau == 0.0 || *state == PowerState::OperationEnabled)
    );
    // The reset: bit 7 clear while faulted, then its rising edge, then
    // clear again before the walk up.
    let words: Vec<u16> = rpdos(&seen).iter().map(|w| w.0).collect();
    let edge = words.iter().position(|&w| w == 0x80).unwrap();
    assert_eq!(words[edge - 1] & 0x80, 0);
    let after: Vec<u16> = {
        let mut a: Vec<u16> = words[edge..].to_vec();
        a.dedup();
        a
    };
    assert_eq!(after[..5], [0x80, 0x00, 0x06, 0x07, 0x0F], "{after:?}");
    // Running again after the reset, torque applied.
    assert!(
        log.iter()
            .skip_while(|(s, _)| *s == PowerState::OperationEnabled)
            .skip_while(|(s, _)| *s != PowerState::OperationEnabled)
            .any(|(_, tau)| *tau != 0.0)
    );
    let notes = seen.notes.lock().unwrap().clone();
    assert!(
        notes.iter().any(|n| n.contains("drive: EMCY 0x2310")),
        "{notes:?}"
    );
    let _ = device;
}

#[test]
fn a_refused_configuration_stops_the_start_naming_the_object() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let scen = scenario("[drive.cia402]\nsdo_abort = \"0x6060:00\"\n");
    let (result, seen, _, device) = run(&cfg, &scen, |_, _, _| true);
    let e = result.unwrap_err().to_string();
    assert_eq!(
        e,
        "joint joint: start-up of the CiA 402 drive failed: node 5: modes of operation: \
         cyclic synchronous torque: SDO 0x6060:00 aborted, 0x08000022: data cannot be \
         transferred or stored to the application because of the present device state"
    );
    // The failed start stands down: the RPDO carries only zero torque
    // without "enable operation" (controlword bit 3).
    let sent = seen.sent.lock().unwrap().clone();
    let rpdos: Vec<_> = sent.iter().filter(|f| f.id.id == 0x205).collect();
    assert!(
        rpdos
            .iter()
            .all(|f| f.payload()[2..4] == [0, 0] && f.payload()[0] & 0x08 == 0),
        "{rpdos:?}"
    );
    assert_eq!(device.power(), PowerState::SwitchOnDisabled);
}

/// The faults a drive shows by going quiet or by not moving on: each is
/// latched with the cycles the configuration allows (config/cia402.toml:
/// heartbeat 0.3 s, power transitions 0.5 s; here 500 cycles for a stale
/// encoder), the torque is zero from that cycle on and the drive is taken
/// down with `drive.on_fault` (Quick stop, controlword 0x0002).
#[test]
fn a_silent_heartbeat_missing_tpdos_and_a_stuck_transition_latch_and_stop_the_drive() {
    for (fault, message, code) in [
        (
            "heartbeat_stop_at_s = 1.0",
            "drive: no heartbeat for 301 cycles",
            18.0,
        ),
        (
            "tpdo_stop_at_s = 1.0",
            "no fresh encoder sample for 501 cycles",
            4.0,
        ),
        (
            "stuck_before = \"operation_enabled\"",
            "drive: the drive stayed in switched on for 501 cycles on its way to operation enabled",
            18.0,
        ),
    ] {
        let dir = tempfile::tempdir().unwrap();
        let cfg = config(dir.path());
        let scen = scenario(&format!("[drive.cia402]\n{fault}\n"));
        // Until the fault is latched and 0.2 s more (the stuck drive never
        // starts the world).
        let mut latched_at = None;
        let (result, seen, log, _) = run(&cfg, &scen, |t, _, seen| {
            let faulted = seen
                .notes
                .lock()
                .unwrap()
                .iter()
                .any(|n| n.starts_with("STATUS=fault"));
            if faulted && latched_at.is_none() {
                latched_at = Some(t);
            }
            latched_at.is_none_or(|at| t < at + Duration::from_millis(200))
                && t < Duration::from_secs(20)
        });
        result.unwrap();
        let notes = seen.notes.lock().unwrap().clone();
        assert!(
            notes.iter().any(|n| n.contains(message)),
            "{fault}: {message}: {notes:?}"
        );
        let rows = csv_rows(&dir.path().join("telemetry.csv"));
        let at = rows.iter().position(|r| r[9] != 0.0).unwrap();
        assert_eq!(rows[at][9], code, "{fault}: {:?}", rows[at]);
        assert!(rows[at..].iter().all(|r| r[3] == 0.0), "{fault}");
        // The drive: torque only in Operation enabled; taken down by Quick
        // stop, the target torque zero from the RPDO that says so on.
        assert!(
            log.iter()
                .all(|(state, tau)| *tau == 0.0 || *state == PowerState::OperationEnabled)
        );
        let words = rpdos(&seen);
        let stop = words.iter().position(|w| w.0 == 0x02).unwrap();
        assert!(words[stop..].iter().all(|w| w.1 == 0), "{fault}");
    }
}
