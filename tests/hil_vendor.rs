//! Vendor devices on vcan0, two processes: `tbacd` with the shipped
//! `config/examples/odrive.toml` (an ODrive driven from its DBC and the
//! configured frames, an ATI Net F/T asked for a sample each period)
//! against `tbac-sim --profile odrive --sensor ati` (lock-step), and
//! against `tests/hil/vendor_devices.py`, an ODrive and a Net F/T written
//! apart from tbac from the vendors' documents, which checks every frame
//! it gets.
//!
//! Run with `tests/hil/run.sh cargo test --test hil_vendor -- --ignored
//! --test-threads=1` (the VM runner when this kernel has no vcan).

// Helpers outside #[test] functions unwrap too: a failed unwrap is a failed test.
#![allow(clippy::unwrap_used, clippy::panic)]

#[path = "hil/common.rs"]
mod common;

#[path = "support/examples.rs"]
mod examples;

use common::*;
use examples::odrive_example;
use nix::sys::signal::Signal;
use std::path::{Path, PathBuf};
use std::time::Duration;
use tbac::config::{load_daemon, load_scenario};
use tbac::sim::simulate;

/// config/examples/odrive.toml on vcan0 in `dir` (with its DBCs), at
/// `period_s`, its telemetry every cycle there, enabled at start; the
/// staleness (`stale` cycles), deadline and heartbeat limits out of the
/// way of a slow VM unless a test is about them.
fn config(dir: &Path, period_s: f64, stale: u32) -> PathBuf {
    let text = odrive_example(dir)
        .replace("period_s = 0.002", &format!("period_s = {period_s}"))
        .replacen(
            "sample_deadline_s = 0.0015",
            &format!("sample_deadline_s = {}", 0.75 * period_s),
            1,
        )
        .replacen("state_dir = \"state\"", "start = \"enabled\"", 1)
        .replacen("deadline_misses_max = 3", "deadline_misses_max = 100000", 1)
        .replacen(
            "encoder_stale_cycles = 250",
            &format!("encoder_stale_cycles = {stale}"),
            1,
        )
        .replacen(
            "force_stale_cycles = 250",
            &format!("force_stale_cycles = {stale}"),
            1,
        )
        // A slow VM: the heartbeat (100 ms) may come late.
        .replacen("timeout_s = 0.35", "timeout_s = 3.0", 1)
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
    path
}

/// The example at 2 ms with staleness bounds of `stale` cycles and
/// Experiment I cut to `duration_s` with `extra`, in `dir`; candump, then
/// `tbac-sim` as the ODrive and the Net F/T, lock-step, once its axis beats
/// on the bus: (configuration, scenario, candump, tbac-sim).
fn devices(dir: &Path, stale: u32, duration_s: f64, extra: &str) -> (PathBuf, PathBuf, Proc, Proc) {
    let cfg = config(dir, 0.002, stale);
    let scen = cut(dir, "exp1", duration_s, extra);
    let dump = candump(dir);
    let sim = spawn(
        TBAC_SIM,
        &[
            "--config",
            cfg.to_str().unwrap(),
            "--scenario",
            scen.to_str().unwrap(),
            "--profile",
            "odrive",
            "--sensor",
            "ati",
            "--timeout-s",
            "20",
        ],
        &dir.join("sim.log"),
    );
    await_axis(dir, "tbac-sim", Duration::from_secs(120));
    (cfg, scen, dump, sim)
}

/// Waits until the axis beats on the bus (its heartbeat, 0x001): a
/// device that is not listening yet would miss the start's frames.
fn await_axis(dir: &Path, what: &str, limit: Duration) {
    use tbac::bus::{Bus, Event};
    let mut bus = socket(&[tbac::wire::FrameId::standard(0x001)]);
    let t0 = std::time::Instant::now();
    while t0.elapsed() < limit {
        if let Ok(Some(Event::Frame(..))) = bus.recv(Duration::from_millis(100)) {
            return;
        }
    }
    panic!("{what}: no heartbeat in {limit:?}: {}", log(dir, "sim"));
}

/// A frame as `candump -L` logged it: id, payload, and whether it is a
/// remote frame (`009#R`).
type Dumped = (u32, Vec<u8>, bool);

fn dumped(dir: &Path) -> Vec<Dumped> {
    std::fs::read_to_string(dir.join("candump.log"))
        .unwrap()
        .lines()
        .filter_map(|l| {
            let (id, data) = l.split_whitespace().nth(2)?.split_once('#')?;
            let id = u32::from_str_radix(id, 16).ok()?;
            if data.starts_with('R') {
                return Some((id, Vec::new(), true));
            }
            let bytes = (0..data.len() / 2)
                .map(|i| u8::from_str_radix(&data[2 * i..2 * i + 2], 16).unwrap())
                .collect();
            Some((id, bytes, false))
        })
        .collect()
}

fn stop_dump(dump: Proc) {
    std::thread::sleep(Duration::from_millis(300));
    signal(&dump.0, Signal::SIGINT);
    drop(dump);
}

#[test]
#[ignore = "needs vcan0: tests/hil/run.sh cargo test --test hil_vendor -- --ignored"]
fn experiment_i_through_an_odrive_and_a_net_ft_follows_the_offline_run() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (cfg_path, scen, dump, sim) = devices(d, 2000, 4.8, "");
    let daemon = tbacd(d, &cfg_path);
    let status = wait(sim, Duration::from_secs(300), "tbac-sim");
    assert!(
        status.success(),
        "tbac-sim: {}; tbacd: {}",
        log(d, "sim"),
        log(d, "tbacd")
    );
    terminate(daemon, d);
    stop_dump(dump);
    let text = log(d, "tbacd");
    assert!(
        text.contains("Axis0_Heartbeat with Axis_Error = 0, Axis_State = 8 after"),
        "{text}"
    );
    // On the wire, as the ODrive's and ATI's documents give it: errors
    // cleared, torque control with passthrough, closed loop, the bias; then
    // each period the RTR for the estimates, the sample request, the
    // torque as float32; at the stop zero torque and the axis idle.
    let frames = dumped(d);
    let ours: Vec<&Dumped> = frames
        .iter()
        .filter(|f| {
            matches!(f.0, 0x007 | 0x009 | 0x00B | 0x00E | 0x018 | 0x200) && (f.0 != 0x009 || f.2)
        })
        .collect();
    assert_eq!(ours[0].0, 0x018);
    assert_eq!(
        (ours[1].0, &ours[1].1[..]),
        (0x00B, &[1, 0, 0, 0, 1, 0, 0, 0][..])
    );
    assert_eq!(
        (ours[2].0, &ours[2].1[..]),
        (0x007, &[8, 0, 0, 0, 0, 0, 0, 0][..])
    );
    // The start's tare asks for a sample once and weighs it first.
    assert_eq!(
        (ours[3].0, &ours[3].1[..]),
        (0x200, &[2][..]),
        "the start's sample request"
    );
    assert_eq!((ours[4].0, &ours[4].1[..]), (0x200, &[4][..]), "the bias");
    assert!(ours[5].0 == 0x009 && ours[5].2, "the RTR: {:?}", ours[5]);
    assert_eq!((ours[6].0, &ours[6].1[..]), (0x200, &[2][..]));
    let torques: Vec<f32> = ours
        .iter()
        .filter(|f| f.0 == 0x00E)
        .map(|f| f32::from_le_bytes([f.1[0], f.1[1], f.1[2], f.1[3]]))
        .collect();
    assert!(torques.iter().all(|t| t.is_finite() && t.abs() <= 7.5));
    assert_eq!(torques.last(), Some(&0.0));
    let last = ours.last().unwrap();
    assert_eq!(
        (last.0, &last.1[..]),
        (0x007, &[1, 0, 0, 0, 0, 0, 0, 0][..]),
        "idle at the stop"
    );
    let requests = ours.iter().filter(|f| f.0 == 0x200 && f.1 == [2]).count();
    let rtrs = ours.iter().filter(|f| f.2).count();
    eprintln!(
        "{} torque frames, {rtrs} RTRs, {requests} sample requests",
        torques.len()
    );

    // Every running cycle follows the offline run, to the encodings'
    // resolution (float32 turns, 1 mNm counts).
    let cfg = load_daemon(&cfg_path).unwrap();
    let offline = simulate(&cfg.joints[0].gains, &load_scenario(&scen).unwrap()).unwrap();
    let rows: Vec<Vec<f64>> = csv_rows(&d.join("telemetry.csv"))
        .into_iter()
        .skip_while(|r| r[8] != 1.0)
        .collect();
    assert!(rows.len() >= offline.len(), "{} rows: {text}", rows.len());
    let (mut dq, mut dtau, mut df) = (0.0f64, 0.0f64, 0.0f64);
    for (r, s) in rows.iter().zip(&offline) {
        dq = dq.max((r[1] - s.measured.q_s).abs());
        dtau = dtau.max((r[3] - s.tau).abs());
        df = df.max((r[4] - s.measured.f).abs());
    }
    eprintln!(
        "largest differences from the offline run: q_s {dq:e} rad, tau {dtau:e} Nm, f {df:e} Nm"
    );
    assert!(dq < 1e-6 && dtau < 0.01 && df < 1e-9);
    assert!(rows.iter().any(|r| r[3].abs() >= 7.5), "never saturated");
}

#[test]
#[ignore = "needs vcan0: tests/hil/run.sh cargo test --test hil_vendor -- --ignored"]
fn an_axis_that_never_reaches_closed_loop_stops_the_start_naming_the_reply() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (cfg_path, _, dump, sim) =
        devices(d, 2000, 2.0, "[drive.odrive]\nrefuse_closed_loop = true");
    let daemon = spawn(
        TBACD,
        &["--config", cfg_path.to_str().unwrap()],
        &d.join("tbacd.log"),
    );
    let status = wait(daemon, Duration::from_secs(60), "tbacd");
    drop(sim);
    stop_dump(dump);
    let text = log(d, "tbacd");
    assert!(!status.success(), "{text}");
    // The last heartbeat is idle (with INVALID_STATE once the refusal is
    // said; a slow VM may have dropped the simulator's first frames).
    assert!(
        text.contains("drive at_start[2] (Axis0_Set_Axis_State (Axis_Requested_State = 8)): no Axis0_Heartbeat with Axis_Error = 0, Axis_State = 8 within 1 s; the last one said Axis_Error = ")
            && text.contains(", Axis_State = 1\n"),
        "{text}"
    );
    // The failed start stands the axis down: zero torque, never another.
    let torques: Vec<f32> = dumped(d)
        .iter()
        .filter(|f| f.0 == 0x00E)
        .map(|f| f32::from_le_bytes([f.1[0], f.1[1], f.1[2], f.1[3]]))
        .collect();
    assert!(
        !torques.is_empty() && torques.iter().all(|&t| t == 0.0),
        "torque frames: {torques:?}"
    );
}

#[test]
#[ignore = "needs vcan0: tests/hil/run.sh cargo test --test hil_vendor -- --ignored"]
fn a_sensor_that_stops_answering_faults_the_joint_within_its_staleness_bound() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // 500 cycles (1 s): a silence of the sensor, not of a slow VM.
    let (cfg_path, _, dump, sim) = devices(
        d,
        500,
        4.0,
        "[[sensor_fault]]\nkind = \"silent\"\nstart_s = 1.0\nend_s = 4.0\nvalue = 0.0",
    );
    let daemon = tbacd(d, &cfg_path);
    await_log(d, "no fresh force sample for 501 cycles");
    // A tare asked of the faulted joint (SIGUSR2): refused, the force it
    // would zero is not known.
    signal(&daemon.0, Signal::SIGUSR2);
    await_log(d, "tare refused: no fresh force sample");
    terminate(daemon, d);
    drop(sim);
    stop_dump(dump);
    // After the status frame that says fault: zero torque, and the axis
    // set idle (drive.commands.on_fault), before the stop's.
    let frames = dumped(d);
    let fault = frames
        .iter()
        .position(|f| f.0 == 0x140 && f.1[0] == 2)
        .unwrap_or_else(|| panic!("no fault status: {}", log(d, "tbacd")));
    let idle = frames[..fault]
        .iter()
        .rposition(|f| f.0 == 0x007 && f.1[0] == 1)
        .unwrap_or_else(|| panic!("no idle before the fault status frame"));
    assert!(
        frames[..idle]
            .iter()
            .rev()
            .find(|f| f.0 == 0x00E)
            .is_some_and(|f| f.1[..4] == [0; 4])
    );
    assert!(
        frames[fault..]
            .iter()
            .filter(|f| f.0 == 0x00E)
            .all(|f| f.1[..4] == [0; 4]),
        "torque after the fault"
    );
    // The start's bias only.
    assert_eq!(biases(&frames).len(), 1);
}

/// Where the Net F/T's bias (`200#04`) went out.
fn biases(frames: &[Dumped]) -> Vec<usize> {
    (0..frames.len())
        .filter(|&i| frames[i].0 == 0x200 && frames[i].1 == [4])
        .collect()
}

#[test]
#[ignore = "needs vcan0: tests/hil/run.sh cargo test --test hil_vendor -- --ignored"]
fn an_independent_odrive_and_net_ft_get_only_frames_their_protocols_allow() {
    // 10 ms periods: python under TCG does not answer 500 Hz in time.
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let cfg_path = config(d, 0.01, 2000);
    // Its heartbeat may take a while to answer the closed loop.
    let text = std::fs::read_to_string(&cfg_path).unwrap();
    std::fs::write(
        &cfg_path,
        text.replacen("timeout_s = 1.0", "timeout_s = 20.0", 1),
    )
    .unwrap();
    let report = d.join("report.json");
    let partner = spawn(
        "python3",
        &[
            &format!("{ROOT}/tests/hil/vendor_devices.py"),
            report.to_str().unwrap(),
            "--period-s",
            "0.01",
            "--duration-s",
            "60",
            "--quiet-s",
            "3",
            // The VM takes about a second from the start-up's last frame
            // to the loop's first (the loop's thread, mlockall): more
            // than a 0.1 s watchdog allows.
            "--watchdog-s",
            "5",
        ],
        &d.join("partner.log"),
    );
    // python under TCG takes a minute or more to import python-can.
    await_log_within(
        d,
        "partner",
        "vendor_devices: listening",
        Duration::from_secs(300),
    );
    await_axis(d, "vendor_devices.py", Duration::from_secs(120));
    let daemon = tbacd(d, &cfg_path);
    await_log(d, "inputs fresh: running");
    std::thread::sleep(Duration::from_secs(4));
    terminate(daemon, d);
    let status = wait(partner, Duration::from_secs(120), "vendor_devices.py");
    assert!(status.success(), "{}", log(d, "partner"));
    let text = std::fs::read_to_string(&report).unwrap();
    eprintln!("{text}");
    let r: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(r["violation_count"], 0, "{text}");
    // The start as the ODrive's documents give it, then requests (asked
    // again each tick a slow partner has not answered yet), then torque.
    let startup: Vec<&str> = r["startup"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_str().unwrap())
        .collect();
    assert_eq!(
        startup[..4],
        [
            "Clear_Errors",
            "Set_Controller_Mode(1,1)",
            "Set_Axis_State(8)",
            "Bias"
        ],
        "{text}"
    );
    let (last, requests) = startup[4..].split_last().unwrap();
    assert_eq!(*last, "Set_Input_Torque", "{text}");
    assert!(
        requests
            .iter()
            .all(|x| matches!(*x, "Get_Encoder_Estimates(RTR)" | "Request")),
        "{text}"
    );
    assert_eq!(r["tares"], 1, "{text}");
    assert!(r["periods"].as_u64().unwrap() > 100, "{text}");
    assert!(r["max_abs_torque"].as_f64().unwrap() <= 7.5, "{text}");
    assert_eq!(r["final_axis_state"], 1, "{text}");
    assert_eq!(r["watchdog_tripped"], false, "{text}");
    // The daemon took the partner's answers: no fault, nothing refused.
    let daemon_log = log(d, "tbacd");
    assert!(!daemon_log.contains("fault:"), "{daemon_log}");
    assert_eq!(stat(d, "counter"), 0, "{daemon_log}");
}

#[test]
#[ignore = "needs vcan0: tests/hil/run.sh cargo test --test hil_vendor -- --ignored"]
fn a_second_node_answering_the_estimates_faults_the_joint() {
    use tbac::bus::{Bus, Event};
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (cfg_path, _, dump, sim) = devices(d, 500, 4.0, "");
    let daemon = tbacd(d, &cfg_path);
    await_log(d, "inputs fresh: running");
    // A second node on the estimates' id: copies of the axis's last
    // answer (plausible, and no counter or CRC to tell), more than there
    // are requests. The daemon asks each tick and the lock-step axis
    // answers once a period, leaving requests open (at most the staleness
    // bound, 500) that copies may answer; the rest are refused.
    let mut bus = socket(&[tbac::wire::FrameId::standard(0x009)]);
    let until = std::time::Instant::now() + Duration::from_secs(60);
    let answer = loop {
        assert!(
            std::time::Instant::now() < until,
            "no estimates: {}",
            log(d, "tbacd")
        );
        if let Ok(Some(Event::Frame(f, _))) = bus.recv(Duration::from_millis(100))
            && !f.is_remote()
        {
            break f;
        }
    };
    for _ in 0..600 {
        while bus.send(&answer).is_err() {
            std::thread::yield_now();
        }
    }
    await_log(d, "more answers than requests");
    // A tare asked of the faulted joint (SIGUSR2), the torque off and no
    // force on the sensor: taken.
    signal(&daemon.0, Signal::SIGUSR2);
    await_log(d, "sensor tared at cycle");
    terminate(daemon, d);
    drop(sim);
    stop_dump(dump);
    let text = log(d, "tbacd");
    assert!(
        text.contains("fault: input invalid: 0x009 (encoder)"),
        "{text}"
    );
    // From the status frame that says fault: zero torque only.
    let frames = dumped(d);
    let fault = frames
        .iter()
        .position(|f| f.0 == 0x140 && f.1[0] == 2)
        .unwrap_or_else(|| panic!("no fault status: {text}"));
    assert!(
        frames[fault..]
            .iter()
            .filter(|f| f.0 == 0x00E)
            .all(|f| f.1[..4] == [0; 4]),
        "torque after the fault"
    ); // Two biases: the start's and the faulted joint's.
    let b = biases(&frames);
    assert!(b.len() == 2 && b[1] > fault, "{b:?}");
}
