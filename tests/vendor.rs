//! A joint of vendor devices, in-process: the daemon's service with the
//! shipped `config/examples/odrive.toml` (an ODrive driven from its DBC and
//! the configured start-up, request and stop frames; an ATI Net F/T
//! answering a request each period with two frames) against `tbac-sim`'s
//! simulated ODrive axis and Net F/T over the loopback bus, lock-step (a
//! period per Set_Input_Torque).
//!
//! What it shows: the start (errors cleared, torque mode, closed loop, the
//! heartbeat awaited, the sensor tared once a sample says it is unloaded)
//! before any torque; Experiment I through the devices'
//! encodings (float32 turns, float32 Nm, int16 mNm) follows the offline
//! run to within what those encodings resolve; the stop leaves the axis
//! idle; an axis that never reaches closed loop stops the start with a
//! message naming the reply it awaited.

// Helpers outside #[test] functions unwrap too: a failed unwrap is a failed test.
#![allow(clippy::unwrap_used)]

#[path = "support/examples.rs"]
mod examples;

use examples::odrive_example;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tbac::bus::{Bus, BusError, Event, Loopback, loopback};
use tbac::config::{DaemonConfig, load_daemon};
use tbac::service::{Notifier, Requests, Service, ServiceError, SystemClock};
use tbac::sim::ati::Sensor;
use tbac::sim::odrive::{self, Axis, AxisFaults};
use tbac::sim::servo::Servo;
use tbac::sim::{RawScenario, Scenario, simulate};
use tbac::wire::Frame;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

/// config/examples/odrive.toml copied into `dir` with its DBCs, telemetry
/// every cycle there, no real-time demands, enabled at start.
fn config(dir: &Path) -> (PathBuf, DaemonConfig) {
    let text = odrive_example(dir)
        .replacen("priority = 80", "priority = 1", 1)
        .replacen("lock_memory = true", "lock_memory = false", 1)
        .replacen("state_dir = \"state\"", "start = \"enabled\"", 1)
        .replacen("deadline_misses_max = 3", "deadline_misses_max = 100000", 1)
        .replacen(
            "[logging]",
            &format!(
                "[telemetry]\nfile = {:?}\ndecimation = 1\n\n[logging]",
                dir.join("telemetry.csv").display().to_string()
            ),
            1,
        );
    let path = dir.join("odrive.toml");
    std::fs::write(&path, text).unwrap();
    let cfg = load_daemon(&path).unwrap();
    (path, cfg)
}

/// Experiment I, shortened to `duration_s`, with `extra` tables.
fn scenario(duration_s: f64, extra: &str) -> Scenario {
    let text = std::fs::read_to_string(Path::new(ROOT).join("config/scenarios/exp1.toml")).unwrap();
    let text = text.replacen(
        "duration_s = 10.0",
        &format!("duration_s = {duration_s}"),
        1,
    );
    RawScenario::parse(&format!("{text}\n{extra}"))
        .unwrap()
        .validate()
        .unwrap()
}

#[derive(Clone, Default)]
struct Seen(Arc<Mutex<Vec<Frame>>>);

struct Tap(Loopback, Seen);

impl Bus for Tap {
    fn send(&mut self, frame: &Frame) -> Result<(), BusError> {
        self.1.0.lock().unwrap().push(*frame);
        self.0.send(frame)
    }

    fn recv(&mut self, timeout: Duration) -> Result<Option<Event>, BusError> {
        self.0.recv(timeout)
    }
}

struct Quiet;

impl Notifier for Quiet {
    fn notify(&mut self, _: &[sd_notify::NotifyState<'_>]) {}
}

/// The service's result, what it sent, the axis, and how many periods the
/// simulator served (or why it stopped).
type Run = (
    Result<(), ServiceError>,
    Vec<Frame>,
    Axis,
    Result<u64, String>,
);

/// Runs the service against the simulated axis and sensor until the
/// scenario is served (or the service ends), then stops it and lets the
/// axis take what the stop sends. The service's result, what it sent,
/// and the axis.
fn run(cfg: &(PathBuf, DaemonConfig), scen: &Scenario) -> Run {
    run_during(cfg, scen, |_, _| {})
}

/// [`run`], calling `during` with the requests and what the service has
/// sent so far every 10 ms while it runs.
fn run_during(
    (path, cfg): &(PathBuf, DaemonConfig),
    scen: &Scenario,
    mut during: impl FnMut(&Requests, &[Frame]),
) -> Run {
    let seen = Seen::default();
    let (daemon_end, mut device_end) = loopback();
    let service = Service {
        config: cfg.clone(),
        path: path.clone(),
        dry_run: false,
        state_dir: None,
        watchdog_every: Duration::from_millis(50),
    };
    let requests = Requests::default();
    let mut servo = Servo::new(scen, cfg.period_s, cfg.joints[0].layouts).unwrap();
    let mut axis = Axis::new(0, 0.1, AxisFaults::of(scen));
    let mut sensor = Sensor::new(0x200, 100.0, 1000.0);
    let (result, axis, served) = std::thread::scope(|s| {
        let bus = Tap(daemon_end, seen.clone());
        let daemon = s.spawn(|| service.run(bus, &requests, Quiet, SystemClock).map(|_| ()));
        let sim = s.spawn(|| {
            let served = odrive::serve(
                &mut servo,
                &mut axis,
                Some(&mut sensor),
                &mut device_end,
                Duration::from_secs(3),
                false,
                |_, _| {},
            );
            (served, device_end, axis)
        });
        while !sim.is_finished() && !daemon.is_finished() {
            std::thread::sleep(Duration::from_millis(10));
            during(&requests, &seen.0.lock().unwrap());
        }
        requests.stop.store(true, Ordering::Release);
        let (served, mut device_end, mut axis) = sim.join().unwrap();
        let until = Instant::now() + Duration::from_secs(2);
        while Instant::now() < until && !daemon.is_finished() {
            if let Ok(Some(Event::Frame(f, _))) = device_end.recv(Duration::from_millis(5)) {
                axis.handle(&f);
            }
        }
        while let Ok(Some(Event::Frame(f, _))) = device_end.recv(Duration::from_millis(50)) {
            axis.handle(&f);
        }
        (
            daemon.join().unwrap(),
            axis,
            served.map_err(|e| e.to_string()),
        )
    });
    let sent = seen.0.lock().unwrap().clone();
    (result, sent, axis, served)
}

fn csv_rows(path: &Path) -> Vec<Vec<f64>> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').take(11).map(|x| x.parse().unwrap()).collect())
        .collect()
}

#[test]
fn experiment_i_through_an_odrive_and_a_net_ft_follows_the_offline_run() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let scen = scenario(4.8, "");
    let (result, sent, axis, served) = run(&cfg, &scen);
    result.unwrap();
    assert_eq!(served, Ok(2400));
    // The start, in order, before any torque or request.
    let ids: Vec<u32> = sent.iter().map(|f| f.id.id).collect();
    assert_eq!(&ids[..3], [0x018, 0x00B, 0x007], "{:?}", &ids[..8]);
    assert_eq!(sent[1].payload(), [1, 0, 0, 0, 1, 0, 0, 0]);
    assert_eq!(sent[2].payload(), [8, 0, 0, 0, 0, 0, 0, 0]);
    // The tare, once a sample (asked for) says the sensor is unloaded.
    let tare = sent
        .iter()
        .position(|f| (f.id.id, f.payload()) == (0x200, &[4u8][..]))
        .unwrap();
    assert!(tare > 3, "no sample asked for before the tare");
    assert!(
        sent[3..tare]
            .iter()
            .all(|f| (f.id.id, f.payload()) == (0x200, &[2u8][..])),
        "{:?}",
        &sent[3..tare]
    );
    // Each period: the RTR for the estimates and the sample request.
    assert!(sent[tare + 1].is_remote() && sent[tare + 1].id.id == 0x009);
    assert_eq!(
        (sent[tare + 2].id.id, sent[tare + 2].payload()),
        (0x200, &[2u8][..])
    );
    // Every running cycle follows the offline run, to the encodings'
    // resolution: positions in float32 turns, the force in 1 mNm counts.
    let gains = cfg.1.joints[0].gains;
    let offline = simulate(&gains, &scen).unwrap();
    let rows: Vec<Vec<f64>> = csv_rows(&dir.path().join("telemetry.csv"))
        .into_iter()
        .skip_while(|r| r[8] != 1.0)
        .collect();
    assert!(
        rows.len() >= offline.len(),
        "{} of {}",
        rows.len(),
        offline.len()
    );
    let (mut dq, mut dtau, mut df) = (0.0f64, 0.0f64, 0.0f64);
    for (r, s) in rows.iter().zip(&offline) {
        dq = dq.max((r[1] - s.measured.q_s).abs());
        dtau = dtau.max((r[3] - s.tau).abs());
        df = df.max((r[4] - s.measured.f).abs());
    }
    eprintln!("largest differences: q_s {dq:e} rad, tau {dtau:e} Nm, f {df:e} Nm");
    // Measured: 2.3e-8 rad, 9.6e-4 Nm, 4e-16 Nm (the scenario's sensor
    // resolves 1 mNm too).
    assert!(dq < 1e-6, "q_s off by {dq} rad");
    assert!(df < 1e-9, "f off by {df} Nm");
    assert!(dtau < 0.01, "tau off by {dtau} Nm");
    assert!(rows.iter().all(|r| r[3].abs() <= 7.5), "torque beyond F");
    assert!(rows.iter().any(|r| r[3].abs() >= 7.5), "never saturated");
    // At the stop: zero torque, then the axis set idle.
    let torque = sent.iter().rev().find(|f| f.id.id == 0x00E).unwrap();
    assert_eq!(torque.payload()[..4], 0f32.to_le_bytes());
    assert_eq!(
        sent.last().map(|f| (f.id.id, f.payload()[0])),
        Some((0x007, 1))
    );
    assert_eq!(axis.state(), odrive::IDLE);
}

#[test]
fn an_axis_that_never_reaches_closed_loop_stops_the_start_naming_the_reply() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let scen = scenario(1.0, "[drive.odrive]\nrefuse_closed_loop = true");
    let (result, sent, _, _) = run(&cfg, &scen);
    let e = result.unwrap_err().to_string();
    assert!(
        e.contains("drive at_start[2]")
            && e.contains("no Axis0_Heartbeat with Axis_Error = 0, Axis_State = 8 within 1 s")
            && e.contains("the last one said Axis_Error = 1, Axis_State = 1"),
        "{e}"
    );
    // No torque but zero, and the axis left idle (at_stop) after the
    // closed loop it was asked for.
    assert!(
        sent.iter()
            .filter(|f| f.id.id == 0x00E)
            .all(|f| f.payload()[..4] == [0; 4]),
        "no torque frame but zero"
    );
    let closed = |f: &Frame| f.id.id == 0x007 && f.payload()[..4] == 8u32.to_le_bytes();
    let idle = |f: &Frame| f.id.id == 0x007 && f.payload()[..4] == 1u32.to_le_bytes();
    let asked = sent.iter().position(closed).unwrap();
    assert!(sent[asked..].iter().any(idle));
}

/// The service on `cfg` over a bus nobody answers on, stopped after
/// `stop_after` if it still runs: what it returned and sent.
fn run_silent(
    (path, cfg): &(PathBuf, DaemonConfig),
    dry_run: bool,
    stop_after: Duration,
) -> (Result<(), ServiceError>, Vec<Frame>) {
    let seen = Seen::default();
    // The other end is kept, and never read: nobody answers.
    let (daemon_end, _silent) = loopback();
    let service = Service {
        config: cfg.clone(),
        path: path.clone(),
        dry_run,
        state_dir: None,
        watchdog_every: Duration::from_millis(50),
    };
    let requests = Requests::default();
    let result = std::thread::scope(|s| {
        let bus = Tap(daemon_end, seen.clone());
        let daemon = s.spawn(|| service.run(bus, &requests, Quiet, SystemClock).map(|_| ()));
        let t0 = Instant::now();
        while !daemon.is_finished() && t0.elapsed() < stop_after {
            std::thread::sleep(Duration::from_millis(10));
        }
        requests.stop.store(true, Ordering::Release);
        daemon.join().unwrap()
    });
    let sent = seen.0.lock().unwrap().clone();
    (result, sent)
}

/// Issue 20, item 14: config/examples/odrive.toml on a silent bus. The
/// start asks for closed loop and awaits the heartbeat that says so, in
/// vain: before the error is returned, zero torque and the axis's
/// `at_stop` (idle) go out, after every start frame.
#[test]
fn a_failed_start_on_a_silent_bus_sends_zero_torque_and_idles_the_axis() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let (result, sent) = run_silent(&cfg, false, Duration::from_secs(5));
    assert!(
        matches!(&result, Err(ServiceError::DeviceStart(e)) if e.step == 2),
        "{result:?}"
    );
    let closed = |f: &Frame| f.id.id == 0x007 && f.payload()[..4] == 8u32.to_le_bytes();
    let asked = sent.iter().position(closed).unwrap();
    let after = &sent[asked..];
    let zero = after
        .iter()
        .position(|f| f.id.id == 0x00E && f.payload()[..4] == 0f32.to_le_bytes())
        .unwrap_or_else(|| panic!("no zero torque after closed loop: {after:?}"));
    assert!(
        after[zero..]
            .iter()
            .any(|f| f.id.id == 0x007 && f.payload()[..4] == 1u32.to_le_bytes()),
        "no idle after the zero torque: {after:?}"
    );
    assert!(
        sent.iter()
            .filter(|f| f.id.id == 0x00E)
            .all(|f| f.payload()[..4] == [0; 4])
    );
}

/// Issue 20, item 11: a dry run sends none of the frames that act on a
/// device (at_start, tare, and on the silent bus's fault and the stop,
/// on_fault and at_stop: an axis another run drives is not idled), and
/// while another run holds the configuration's lock (no state directory
/// here) it is refused before it sends anything.
#[test]
fn a_dry_run_sends_no_start_frames_and_is_refused_beside_a_running_one() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let j = &cfg.1.joints[0];
    let start_frames: Vec<Frame> = [&j.drive_device, &j.sensor_device]
        .iter()
        .flat_map(|d| {
            let c = &d.commands;
            c.at_start
                .iter()
                .map(|s| &s.command)
                .chain(&c.tare)
                .chain(&c.on_fault)
                .chain(&c.at_stop)
                .map(|c| c.frame)
        })
        .collect();
    assert!(!j.drive_device.commands.at_stop.is_empty());
    assert!(!start_frames.is_empty());
    let (result, sent) = run_silent(&cfg, true, Duration::from_millis(300));
    result.unwrap();
    assert!(!sent.is_empty(), "the dry run ran");
    assert!(
        !sent.iter().any(|f| start_frames.contains(f)),
        "start frames in the dry run: {sent:?}"
    );
    // Beside a run holding the lock: refused, nothing sent.
    let held = tbac::service::state::RunLock::take(&cfg.0).unwrap();
    let (result, sent) = run_silent(&cfg, true, Duration::from_millis(300));
    assert!(
        matches!(&result, Err(ServiceError::File { what: "cannot lock", error, .. })
            if error.kind() == std::io::ErrorKind::WouldBlock),
        "{result:?}"
    );
    assert!(sent.is_empty(), "{sent:?}");
    drop(held);
}

/// Issue 20, item 6(b): a hand on the sensor at the start (5 Nm, over
/// `safety.tare_force_max`): the start's tare is refused with a message
/// naming the joint and the force, no bias goes out, the devices are
/// stood down and nothing is enabled. Without the hand (every other test
/// here) the bias follows a fresh sample within the bound.
#[test]
fn a_start_under_a_force_refuses_the_tare_and_enables_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let scen = scenario(
        1.0,
        "[[sensor_force]]
start_s = 0.0
end_s = 1.0
value = 5.0
",
    );
    let (result, sent, axis, _) = run(&cfg, &scen);
    let e = result.unwrap_err();
    assert!(
        matches!(
            &e,
            ServiceError::StartTare {
                why: tbac::safety::TareRefused::ForceActing { .. },
                ..
            }
        ),
        "{e:?}"
    );
    assert!(e.to_string().contains("joint"), "{e}");
    let bias = |f: &Frame| f.id.id == 0x200 && f.payload() == [4];
    assert!(!sent.iter().any(bias), "a bias under the hand");
    assert!(
        sent.iter()
            .filter(|f| f.id.id == 0x00E)
            .all(|f| f.payload()[..4] == [0; 4])
    );
    assert_eq!(axis.state(), odrive::IDLE);
}

#[test]
fn a_sensor_that_stops_answering_faults_within_its_staleness_bound_and_idles_the_axis() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let scen = scenario(
        2.0,
        "[[sensor_fault]]\nkind = \"silent\"\nstart_s = 0.5\nend_s = 2.0\nvalue = 0.0",
    );
    let (result, sent, axis, _) = run(&cfg, &scen);
    result.unwrap();
    // Faulted by the force's staleness (code 5), not the encoder's: the
    // encoder answered, its sample waited for the force.
    let rows = csv_rows(&dir.path().join("telemetry.csv"));
    let fault = rows.iter().find(|r| r[8] == 2.0).unwrap();
    assert_eq!(fault[9], 5.0, "{fault:?}");
    // After the first zero torque of the fault, the axis set idle.
    let idle = sent
        .iter()
        .position(|f| f.id.id == 0x007 && f.payload()[0] == 1)
        .unwrap();
    let before = sent[..idle]
        .iter()
        .rev()
        .find(|f| f.id.id == 0x00E)
        .unwrap();
    assert_eq!(before.payload()[..4], 0f32.to_le_bytes());
    assert!(
        sent[idle..]
            .iter()
            .filter(|f| f.id.id == 0x00E)
            .all(|f| f.payload()[..4] == 0f32.to_le_bytes())
    );
    assert_eq!(axis.state(), odrive::IDLE);
}

#[test]
fn an_axis_error_in_the_heartbeat_faults_the_joint_and_idles_the_axis() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let scen = scenario(2.0, "[drive.odrive]\nerror_at_s = 1.0");
    let (result, sent, axis, _) = run(&cfg, &scen);
    result.unwrap();
    // The watched heartbeat's fault bits (code 22), within the heartbeat
    // that carries them (100 ms) of the error.
    let rows = csv_rows(&dir.path().join("telemetry.csv"));
    let fault = rows.iter().position(|r| r[8] == 2.0).unwrap();
    assert_eq!(rows[fault][9], 22.0, "{:?}", rows[fault]);
    let running = rows.iter().position(|r| r[8] == 1.0).unwrap();
    let after_s = (fault - running) as f64 * 0.002 - 1.0;
    assert!(
        (0.0..=0.11).contains(&after_s),
        "{after_s} s after the error"
    );
    assert!(rows[fault..].iter().all(|r| r[3] == 0.0));
    let idle = sent
        .iter()
        .position(|f| f.id.id == 0x007 && f.payload()[0] == 1)
        .unwrap();
    assert!(
        sent[idle..]
            .iter()
            .filter(|f| f.id.id == 0x00E)
            .all(|f| f.payload()[..4] == [0; 4])
    );
    assert_eq!((axis.state(), axis.error()), (odrive::IDLE, 0x40));
}

#[test]
fn a_tare_on_request_is_taken_only_while_the_joint_is_faulted() {
    let dir = tempfile::tempdir().unwrap();
    let (path, _) = config(dir.path());
    // The hand of Experiment I's Period A (0.3 Nm) is still on the sensor
    // at the fault: a tare within 1 Nm may zero it (the monitor's refusal
    // over the bound is the loop's unit test's).
    let text = std::fs::read_to_string(&path).unwrap().replacen(
        "[safety]\n",
        "[safety]\ntare_force_max = 1.0\n",
        1,
    );
    std::fs::write(&path, text).unwrap();
    let cfg = (path.clone(), load_daemon(&path).unwrap());
    assert_eq!(cfg.1.joints[0].safety.tare_force_max, 1.0);
    let scen = scenario(2.0, "[drive.odrive]\nerror_at_s = 1.0");
    // The Net F/T's bias: a request frame with command 4.
    let biases = |sent: &[Frame]| {
        sent.iter()
            .filter(|f| f.id.id == 0x200 && f.payload() == [4])
            .count()
    };
    let torque_on = |f: &Frame| f.id.id == 0x00E && f.payload()[..4] != [0; 4];
    let idle = |f: &Frame| f.id.id == 0x007 && f.payload()[0] == 1;
    // SIGUSR2 once the torque is on; again once the axis is set idle on
    // the fault (code 22, as in the test above).
    let (mut running, mut taken, mut faulted) = (false, false, false);
    let (result, sent, ..) = run_during(&cfg, &scen, |requests, sent| {
        if !running && sent.iter().any(torque_on) {
            running = true;
            requests.tare.store(true, Ordering::Release);
        }
        // The service took the request while the torque was on.
        taken |= running && !faulted && !requests.tare.load(Ordering::Acquire);
        if !faulted && sent.iter().any(idle) {
            faulted = true;
            requests.tare.store(true, Ordering::Release);
        }
    });
    result.unwrap();
    assert!(running && taken && faulted);
    // The start's bias only, until the fault's: the request while the
    // torque was on was refused.
    let first_idle = sent.iter().position(idle).unwrap();
    assert_eq!(biases(&sent[..first_idle]), 1);
    assert_eq!(biases(&sent), 2);
}

/// A sensor whose status says saturation at the start gives no force the
/// tare may zero: the start's tare is refused (no fresh sample), no bias
/// goes out.
#[test]
fn a_start_with_the_sensor_saturated_refuses_the_tare() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let scen = scenario(
        1.0,
        "[[sensor_fault]]\nkind = \"saturate\"\nstart_s = 0.0\nend_s = 1.0\nvalue = 0.1\n",
    );
    let (result, sent, _, _) = run(&cfg, &scen);
    let e = result.unwrap_err();
    assert!(
        matches!(
            &e,
            ServiceError::StartTare {
                why: tbac::safety::TareRefused::ForceStale,
                ..
            }
        ),
        "{e:?}"
    );
    assert!(!sent.iter().any(|f| f.id.id == 0x200 && f.payload() == [4]));
}

/// Review: `realtime.require_rt` and real time refused (here a CPU that
/// does not exist) after a finished start: the ODrive was put in closed
/// loop by `at_start`, and the loop's thread gives up before its loop
/// exists. The way out stands the devices down all the same: zero torque,
/// then the axis's `at_stop` (idle); it is not left in closed loop.
#[test]
fn a_refused_real_time_after_the_start_idles_the_axis() {
    let dir = tempfile::tempdir().unwrap();
    let (path, mut cfg) = config(dir.path());
    cfg.require_rt = true;
    cfg.cpu = Some(1000);
    let (result, sent, axis, _) = run(&(path, cfg), &scenario(1.0, ""));
    assert!(
        matches!(&result, Err(ServiceError::RealTime(_))),
        "{result:?}"
    );
    let closed = |f: &Frame| f.id.id == 0x007 && f.payload()[..4] == 8u32.to_le_bytes();
    let asked = sent.iter().position(closed).unwrap();
    assert!(
        sent[asked..]
            .iter()
            .any(|f| f.id.id == 0x007 && f.payload()[..4] == 1u32.to_le_bytes()),
        "no idle after closed loop: {:?}",
        &sent[asked..]
    );
    assert!(
        sent.iter()
            .filter(|f| f.id.id == 0x00E)
            .all(|f| f.payload()[..4] == [0; 4])
    );
    assert_eq!(axis.state(), odrive::IDLE);
}
