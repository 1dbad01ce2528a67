//! Hardware-in-the-loop: `tbacd` and `tbac-sim` as two processes on vcan0,
//! with the test as a third party on the bus: it watches, injects bad
//! frames, floods, and signals the daemon.
//!
//! These need a vcan interface, so they are ignored by a plain `cargo
//! test`; `tests/hil/run.sh cargo test --test hil -- --ignored` runs them
//! where vcan exists, in a VM where it does not (`.ci/run` does that).
//! Nothing here depends on the wall clock being fast: closed-loop checks
//! run in lock-step, bounds are counted in cycles, and the staleness
//! limits are wide enough for a VM without KVM, where a round trip over
//! vcan can take tens of milliseconds.

// Helpers outside #[test] functions unwrap and panic too: that fails the test.
#![allow(clippy::unwrap_used, clippy::panic)]

use nix::sys::signal::Signal;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use tbac::bus::{Bus, Event, SocketCan};
use tbac::config::{DaemonConfig, load_daemon, load_scenario};
use tbac::control::Variant;
use tbac::sim::servo::WATCHDOG;
use tbac::sim::simulate;
use tbac::wire::{DaemonState, Frame, FrameId, Layouts};

#[path = "hil/common.rs"]
mod common;

use common::*;

/// Runs one of the Python scripts of tests/hil with `args`; its output.
fn python(script: &str, args: &[&Path]) -> String {
    let out = Command::new("python3")
        .arg(Path::new(ROOT).join("tests/hil").join(script))
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("python3 (with cantools and python-can) is needed: {e}"));
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{script}: {text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    text
}

/// The daemon's telemetry equals the offline `tbac sim` run of the same
/// scenario and configuration, cycle by cycle, to 1e-9.
fn assert_offline_equal(dir: &Path, cfg: &DaemonConfig, scen: &Path, what: &str) {
    let offline = simulate(&cfg.joints[0].gains, &load_scenario(scen).unwrap()).unwrap();
    let rows = telemetry(dir);
    assert!(
        rows.len() >= offline.len(),
        "{what}: {} rows for {} steps: {}",
        rows.len(),
        offline.len(),
        log(dir, "tbacd")
    );
    for (k, (r, s)) in rows.iter().zip(&offline).enumerate() {
        let want = [s.measured.q_s, s.q_x, s.tau, s.measured.f];
        for (got, want) in r.iter().zip(want) {
            assert!(
                (got - want).abs() <= 1e-9 * (1.0 + want.abs()),
                "{what} cycle {k}: {r:?} vs {want:?}: {}",
                log(dir, "tbacd")
            );
        }
    }
}

/// One lock-step run of `scen` with `variant`, `during` running beside it
/// with a socket receiving `side_ids` (open before the simulator starts)
/// and a flag set once the simulator is done; the daemon is stopped only
/// after `during` has returned and the daemon has had time to read what
/// it sent. Checks the run against the offline simulation (if
/// `offline`), every torque on the bus against the hard limits and the
/// last one (after SIGTERM) for zero. Returns the directory and the
/// torque commands seen on the bus.
fn lockstep(
    scen: &Path,
    variant: Variant,
    capture: bool,
    offline: bool,
    side_ids: &[FrameId],
    during: impl FnOnce(SocketCan, &AtomicBool) + Send,
) -> (tempfile::TempDir, Vec<tbac::wire::TorqueCommand>) {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let cfg_path = config(d, variant, "frame", WIDE);
    let cfg = load_daemon(&cfg_path).unwrap();
    let layout = cfg.joints[0].layouts.torque;
    let dump = capture.then(|| candump(d));
    let mut sniffer = socket(&[layout.msg.id]);
    let daemon = tbacd(d, &cfg_path);
    let (done, over) = (AtomicBool::new(false), AtomicBool::new(false));
    let commands: Vec<tbac::wire::TorqueCommand> = std::thread::scope(|s| {
        // A failed assertion below ends the threads of the scope too.
        let (_over, _done) = (StopOnDrop(&over), StopOnDrop(&done));
        // Read as the run goes: a socket left unread drops what overflows.
        let watched = s.spawn(|| {
            let mut frames = Vec::new();
            while !over.load(Ordering::Acquire) {
                frames.extend(drain(&mut sniffer, Duration::from_millis(50)));
            }
            frames.extend(drain(&mut sniffer, Duration::from_millis(300)));
            frames
        });
        let side = socket(side_ids);
        let beside = s.spawn(|| during(side, &done));
        let sim = tbac_sim(d, &cfg_path, scen, "lockstep");
        let status = wait(sim, Duration::from_secs(300), "tbac-sim");
        done.store(true, Ordering::Release);
        beside.join().unwrap();
        // What `during` sent must reach the daemon before it stops.
        std::thread::sleep(Duration::from_millis(300));
        assert!(status.success(), "tbac-sim: {}", log(d, "sim"));
        terminate(daemon, d);
        over.store(true, Ordering::Release);
        let frames = watched.join().unwrap();
        frames.iter().map(|f| layout.decode(f).unwrap()).collect()
    });
    let torques: Vec<f64> = commands.iter().map(|c| c.torque_nm).collect();
    let what = format!("{} {variant}", scen.display());
    if offline {
        assert_offline_equal(d, &cfg, scen, &what);
        assert!(
            torques.iter().any(|t| t.abs() > 0.1),
            "{what}: the torque frames were seen"
        );
    }
    let limit = cfg.joints[0].safety.torque_max;
    assert!(torques.iter().all(|t| t.abs() <= limit), "{what}");
    assert_eq!(
        torques.last(),
        Some(&0.0),
        "{what}: zero torque after SIGTERM"
    );
    if let Some(mut dump) = dump {
        signal(&dump, Signal::SIGINT);
        let _ = dump.wait();
    }
    (dir, commands)
}

#[test]
#[ignore = "needs vcan0: tests/hil/run.sh cargo test --test hil -- --ignored"]
fn lockstep_runs_over_vcan_equal_the_offline_simulation() {
    // Each variant once, across the two experiments (cPABC on both runs
    // in the three-joint test below, Experiment I on j1 and III on j2):
    // the VM's time goes to the lock-step periods. Experiment I whole
    // (Period C, where cO's proxy runs away, ends at 8.5 s), III's first
    // 5 s (both its periods).
    let scenarios = tempfile::tempdir().unwrap();
    for (exp, variants, duration_s) in [
        ("exp1", [Variant::CO, Variant::CPABC], 10.0),
        ("exp3", [Variant::CP, Variant::CPB], 5.0),
    ] {
        let scen = cut(scenarios.path(), exp, duration_s, "");
        for v in variants {
            let capture = exp == "exp1" && v == Variant::CPABC;
            let (dir, _) = lockstep(&scen, v, capture, true, &[], |_, _| {});
            if capture {
                // The bus, decoded by cantools with the shipped DBC, is
                // what the daemon recorded.
                let d = dir.path();
                let text = python(
                    "candump_vs_telemetry.py",
                    &[&d.join("candump.log"), &d.join("telemetry.csv")],
                );
                eprintln!("candump vs telemetry: {text}");
            }
        }
    }
}

#[test]
#[ignore = "needs vcan0: tests/hil/run.sh cargo test --test hil -- --ignored"]
fn a_python_can_servo_gets_the_torques_of_the_pure_controller() {
    // A servo written apart from tbac (python-can, cantools, the shipped
    // DBC, its own plant) in lock-step with tbacd; then `tbac step`
    // recomputes the torque from what that servo measured.
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let cfg_path = config(d, Variant::CPABC, "frame", WIDE);
    let daemon = tbacd(d, &cfg_path);
    let csv = d.join("pycan.csv");
    python("pycan_servo.py", &[&csv]);
    terminate(daemon, d);
    let rows = csv_rows(&csv);
    let input: String = std::iter::once("qs,f,fd".to_owned())
        .chain(
            rows.iter()
                .map(|r| format!("{:?},{:?},{:?}", r[0], r[1], r[2])),
        )
        .map(|l| l + "\n")
        .collect();
    let mut step = Command::new(env!("CARGO_BIN_EXE_tbac"))
        .args(["step", "--config", cfg_path.to_str().unwrap()])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    std::io::Write::write_all(&mut step.stdin.take().unwrap(), input.as_bytes()).unwrap();
    let offline = step.wait_with_output().unwrap();
    assert!(offline.status.success());
    let taus: Vec<f64> = String::from_utf8(offline.stdout)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().parse().unwrap())
        .collect();
    assert_eq!(taus.len(), rows.len());
    for (k, (r, want)) in rows.iter().zip(&taus).enumerate() {
        assert!(
            (r[3] - want).abs() <= 1e-9 * (1.0 + want.abs()),
            "period {k}: tbacd sent {} Nm, the controller gives {want} Nm",
            r[3]
        );
    }
    // The load saturated the torque: the interesting regime was covered.
    assert!(rows.iter().any(|r| r[3] == 7.5), "never saturated");
}

#[test]
#[ignore = "needs vcan0: tests/hil/run.sh cargo test --test hil -- --ignored"]
fn garbage_short_and_replayed_frames_fault_at_once_are_counted_and_never_acted_on() {
    let layouts = Layouts::default_fd();
    let ids = [layouts.encoder.msg.id, layouts.force.a.msg.id];
    let (mut replayed, mut short, mut garbage) = (0u64, 0u64, 0u64);
    // Each copied frame's id and counter, to say where any extra came from.
    let mut copied: Vec<(u32, Option<u64>)> = Vec::new();
    // The joint faults in its first cycles: 2 s of Experiment III show
    // that it stays so.
    let scenarios = tempfile::tempdir().unwrap();
    let scen = cut(scenarios.path(), "exp3", 2.0, "");
    let (dir, commands) = lockstep(
        &scen,
        Variant::CPABC,
        false,
        false,
        &ids,
        |mut bus, done| {
            // For every sample the simulator sends: the same frame again, its
            // first 8 bytes, and 16 bytes of 0xFF (NaN values, a wrong CRC);
            // until it is done and every sample has had its copies.
            loop {
                let Ok(Some(Event::Frame(f, _))) = bus.recv(Duration::from_millis(50)) else {
                    if done.load(Ordering::Acquire) {
                        break;
                    }
                    continue;
                };
                let counter = if f.id == layouts.encoder.msg.id {
                    layouts.encoder.decode(&f).ok().and_then(|e| e.counter)
                } else {
                    tbac::wire::ForceAssembler::default()
                        .feed(&layouts.force, &f)
                        .ok()
                        .flatten()
                        .and_then(|s| s.counter)
                };
                copied.push((f.id.id, counter));
                let bad = [
                    f,
                    Frame::new(f.id, &f.payload()[..8]).unwrap(),
                    Frame::new(f.id, &[0xFF; 16]).unwrap(),
                ];
                for (frame, n) in bad.iter().zip([&mut replayed, &mut short, &mut garbage]) {
                    while bus.send(frame).is_err() {
                        std::thread::yield_now();
                    }
                    *n += 1;
                }
            }
        },
    );
    let d = dir.path();
    eprintln!("injected {replayed} replayed, {short} short, {garbage} garbage frames");
    // A copy of each sample of the 2000 periods: the injector missed
    // none. (Once in a CI run it saw one frame more than the simulator
    // sends; where it broke each id's count is printed.)
    for id in ids {
        let counters: Vec<Option<u64>> = copied
            .iter()
            .filter(|(i, _)| *i == id.id)
            .map(|(_, c)| *c)
            .collect();
        let breaks: Vec<(usize, Option<u64>, Option<u64>)> = counters
            .windows(2)
            .enumerate()
            .filter(|(_, w)| w[0].zip(w[1]).is_none_or(|(a, b)| b != (a + 1) % 256))
            .map(|(k, w)| (k, w[0], w[1]))
            .take(10)
            .collect();
        eprintln!(
            "{:#x}: {} frames copied; counter breaks: {breaks:?}",
            id.id,
            counters.len()
        );
        assert!(counters.len() >= 2000, "{:#x}: {}", id.id, counters.len());
    }
    // Counted by reason (the copies are repeats; all 0xFF fails the CRC
    // before any value is read). Not every repeat is counted: after more
    // than max_delta_counter idle cycles (a slow VM) a copy that comes
    // late may start a new-sequence candidate, neither used nor counted
    // as refused; never more than were sent. How many depends on the
    // VM's speed: 2485 to 3638 of 4000 in one session's runs, the fewest
    // on a machine also building; at least half were counted in each.
    let (counter, length, crc) = (stat(d, "counter"), stat(d, "length"), stat(d, "crc"));
    eprintln!("refused: counter {counter}, length {length}, crc {crc}");
    assert_eq!((length, crc), (short, garbage), "{}", log(d, "tbacd"));
    assert!(
        counter <= replayed && counter >= replayed / 2,
        "{counter} repeats refused of {replayed}: {}",
        log(d, "tbacd")
    );
    assert_eq!(stat(d, "value"), 0);
    // A source that keeps sending refused frames is not followed: the
    // joint faults (input invalid, code 15) in the cycle that reads the
    // first sample's copies (cycle 1 when the injector keeps up; up to 8
    // cycles of it held up by the VM are allowed), and from then on every
    // torque frame is zero with enable off.
    let rows = csv_rows(&d.join("telemetry.csv"));
    let fault = rows.iter().position(|r| r[9] == 15.0).unwrap();
    assert!(
        fault <= 8,
        "faulted at cycle {fault}: {:?}",
        &rows[..fault.min(10)]
    );
    assert!(
        log(d, "tbacd").contains("input invalid: 0x1"),
        "{}",
        log(d, "tbacd")
    );
    assert!(commands.len() > 2000, "{}", commands.len());
    assert_not_followed(d, &scen, &rows, &commands, fault);
}

/// Up to the `fault` row the joint of the run in `d` ran on the live
/// samples only (its q_s and f are the offline run's of `scen`), and no
/// torque frame after the fault's is enabled.
fn assert_not_followed(
    d: &Path,
    scen: &Path,
    rows: &[Vec<f64>],
    commands: &[tbac::wire::TorqueCommand],
    fault: usize,
) {
    let cfg = load_daemon(&d.join("tbacd.toml")).unwrap();
    let offline = simulate(&cfg.joints[0].gains, &load_scenario(scen).unwrap()).unwrap();
    for (k, (r, s)) in rows.iter().zip(&offline).take(fault).enumerate() {
        assert!(
            (r[1] - s.measured.q_s).abs() <= 1e-9 && (r[4] - s.measured.f).abs() <= 1e-9,
            "cycle {k}: an injected sample was used: {r:?}"
        );
    }
    let on = commands.iter().rposition(|c| c.enable).unwrap_or(0);
    assert!(
        on <= fault + 1,
        "enabled torque at frame {on}, fault at {fault}"
    );
}

#[test]
#[ignore = "needs vcan0: tests/hil/run.sh cargo test --test hil -- --ignored"]
fn a_second_node_on_the_encoder_id_faults_the_joint_before_it_is_followed() {
    // From 1 s on, a second node sends an encoder frame after each of the
    // simulator's: a plausible position (the live one plus 1 mrad), a
    // valid CRC and its own counter, which advances by one like a real
    // node's but is not the live stream's.
    let layouts = Layouts::default_fd();
    let mut forged = 0u64;
    // 2 s of Experiment III: the fault comes at 1 s.
    let scenarios = tempfile::tempdir().unwrap();
    let scen = cut(scenarios.path(), "exp3", 2.0, "");
    let (dir, commands) = lockstep(
        &scen,
        Variant::CPABC,
        false,
        false,
        &[layouts.encoder.msg.id],
        |mut bus, done| {
            let mut seen = 0u64;
            let mut own = 0u64;
            loop {
                let Ok(Some(Event::Frame(f, _))) = bus.recv(Duration::from_millis(50)) else {
                    if done.load(Ordering::Acquire) {
                        break;
                    }
                    continue;
                };
                seen += 1;
                let Ok(live) = layouts.encoder.decode(&f) else {
                    continue;
                };
                if seen < 1000 || forged >= 20 {
                    continue;
                }
                own += 1;
                let mut fake = live;
                fake.position_rad += 0.001;
                fake.counter = live.counter.map(|c| (c + 128 + own) % 256);
                let frame = layouts.encoder.encode(&fake).unwrap();
                while bus.send(&frame).is_err() {
                    std::thread::yield_now();
                }
                forged += 1;
            }
        },
    );
    let d = dir.path();
    eprintln!("forged {forged} encoder frames; tbacd: {}", log(d, "tbacd"));
    assert_eq!(forged, 20);
    // Refused (counter), and the second refusal faults (code 15); none
    // of its positions was used. The first forged frame follows the live
    // sample of t = 0.999 s, so the fault comes at 1.002 s when the
    // injector keeps up; a VM that holds the injector up for a cycle or
    // two lets the daemon see its frames that much later (a CI run
    // faulted at 1.003 s): the bound allows 8 such cycles.
    let rows = csv_rows(&d.join("telemetry.csv"));
    let fault = rows.iter().position(|r| r[9] == 15.0).unwrap();
    let fault_s = rows[fault][0];
    assert!(
        (0.9995..=1.0105).contains(&fault_s),
        "faulted at t = {fault_s} s: {:?}",
        &rows[fault.saturating_sub(2)..(fault + 2).min(rows.len())]
    );
    assert!(stat(d, "counter") >= 2, "{}", log(d, "tbacd"));
    assert_not_followed(d, &scen, &rows, &commands, fault);
}

#[test]
#[ignore = "needs vcan0: tests/hil/run.sh cargo test --test hil -- --ignored"]
fn a_flood_of_foreign_ids_leaves_the_loop_alone() {
    let mut flooded = 0u64;
    // 3 s of Experiment III, Period A in them, equal to the offline run.
    let scenarios = tempfile::tempdir().unwrap();
    let (dir, _) = lockstep(
        &cut(scenarios.path(), "exp3", 3.0, ""),
        Variant::CPABC,
        false,
        true,
        &[],
        |mut bus, done| {
            // Every other id the default layout leaves free, as fast as the
            // bus takes them.
            let mut id = 0x200;
            while !done.load(Ordering::Acquire) {
                let f = Frame::new(FrameId::standard(id), &flooded.to_le_bytes()).unwrap();
                if bus.send(&f).is_ok() {
                    flooded += 1;
                    id = if id >= 0x7FF { 0x200 } else { id + 1 };
                } else {
                    std::thread::yield_now();
                }
            }
        },
    );
    let d = dir.path();
    eprintln!("flooded {flooded} frames; tbacd: {}", log(d, "tbacd"));
    assert!(flooded > 10_000, "{flooded}");
    // The kernel's filters kept them out of the loop altogether.
    assert_eq!(stat(d, "foreign_frames"), 0);
}

#[test]
#[ignore = "needs vcan0: tests/hil/run.sh cargo test --test hil -- --ignored"]
fn a_silent_sensor_faults_within_the_staleness_bound_and_stays_latched() {
    const STALE: u32 = 100;
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let cfg_path = config(d, Variant::CPABC, "frame", [2000, STALE]);
    let cfg = load_daemon(&cfg_path).unwrap();
    let l = cfg.joints[0].layouts;
    let scen = holding(
        d,
        6.0,
        "[[sensor_fault]]\nkind = \"silent\"\nstart_s = 1.5\nend_s = 3.0\n",
    );
    let mut sniffer = socket(&[l.force.a.msg.id, l.torque.msg.id, l.status.msg.id]);
    let daemon = tbacd(d, &cfg_path);
    // Real time: the silence lasts 1.5 s of wall time however fast the
    // machine, time enough for the daemon to hear the first SIGUSR1.
    let mut sim = tbac_sim(d, &cfg_path, &scen, "realtime");

    // Watch the bus: SIGUSR1 once faulted (the sensor still silent), and
    // again 50 force samples after it has come back.
    #[derive(Debug, PartialEq)]
    enum Seen {
        Force,
        Torque(f64, bool),
        Status(DaemonState),
        Usr1,
    }
    let mut seen = Vec::new();
    let (mut faulted, mut back, mut resets) = (false, 0, 0);
    let t0 = Instant::now();
    while sim.try_wait().unwrap().is_none() {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "tbac-sim never ended"
        );
        let Ok(Some(Event::Frame(f, _))) = sniffer.recv(Duration::from_millis(100)) else {
            continue;
        };
        if f.id == l.force.a.msg.id {
            seen.push(Seen::Force);
            back += usize::from(faulted);
        } else if f.id == l.torque.msg.id {
            let c = l.torque.decode(&f).unwrap();
            seen.push(Seen::Torque(c.torque_nm, c.enable));
        } else {
            let state = l.status.decode(&f).unwrap().state;
            seen.push(Seen::Status(state));
            if state == DaemonState::Fault && !faulted {
                faulted = true;
                signal(&daemon, Signal::SIGUSR1);
                seen.push(Seen::Usr1);
                resets += 1;
            }
        }
        if back == 50 && resets == 1 {
            signal(&daemon, Signal::SIGUSR1);
            seen.push(Seen::Usr1);
            resets += 1;
        }
    }
    let status = sim.wait().unwrap();
    assert!(status.success(), "tbac-sim: {}", log(d, "sim"));
    terminate(daemon, d);
    let text = log(d, "tbacd");
    assert_eq!(resets, 2, "{text}");

    // The bound: the daemon faults at its (STALE + 1)-th cycle without a
    // force sample, by its own count, and that cycle's torque is zero.
    assert!(
        text.contains(&format!("no fresh force sample for {} cycles", STALE + 1)),
        "{text}"
    );
    let fault_at = seen
        .iter()
        .position(|s| *s == Seen::Status(DaemonState::Fault))
        .unwrap();
    let last_force = seen[..fault_at]
        .iter()
        .rposition(|s| *s == Seen::Force)
        .unwrap();
    // On the bus: the cycle that took the last force sample, the STALE
    // cycles without one that may still run, then the fault. One more at
    // most, the cycle under way when the sample came: a daemon held up
    // reads what has queued before its next cycle, so it cannot fall
    // further behind.
    let cycles = seen[last_force..fault_at]
        .iter()
        .filter(|s| matches!(s, Seen::Status(_)))
        .count();
    eprintln!(
        "faulted at the daemon's cycle {} without a force sample; {cycles} status frames after the last one on the bus",
        STALE + 1
    );
    assert!(
        (STALE as usize + 1..=STALE as usize + 2).contains(&cycles),
        "{cycles} cycles on the bus: {text}"
    );
    assert_eq!(seen[fault_at - 1], Seen::Torque(0.0, false));
    // Latched: zero torque through the refused reset, through the
    // sensor's return, until the second reset.
    let second = seen.iter().rposition(|s| *s == Seen::Usr1).unwrap();
    for s in &seen[fault_at..second] {
        assert!(
            matches!(
                s,
                Seen::Torque(0.0, false)
                    | Seen::Status(DaemonState::Fault)
                    | Seen::Force
                    | Seen::Usr1
            ),
            "{s:?} while latched"
        );
    }
    assert!(
        text.contains("reset refused: an input is still bad: no fresh force sample"),
        "{text}"
    );
    assert!(text.contains("fault reset"), "{text}");
    // And then running again, with torque.
    assert!(
        seen[second..]
            .iter()
            .any(|s| matches!(s, Seen::Torque(t, true) if *t > 1.0)),
        "{text}"
    );
}

#[test]
#[ignore = "needs vcan0: tests/hil/run.sh cargo test --test hil -- --ignored"]
fn a_frozen_sensor_faults_at_its_second_repeat() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // The frozen samples leave the force stale for 200 cycles and for
    // every watchdog tick a slow VM adds between them (thousands when the
    // host is busy): staleness, tested on its own, is kept out of the way.
    let cfg_path = config(d, Variant::CPABC, "frame", [WIDE[0], 1_000_000]);
    let scen = holding(
        d,
        1.0,
        "[[sensor_fault]]\nkind = \"freeze\"\nstart_s = 0.5\nend_s = 0.7\n",
    );
    let daemon = tbacd(d, &cfg_path);
    let sim = tbac_sim(d, &cfg_path, &scen, "lockstep");
    let status = wait(sim, Duration::from_secs(120), "tbac-sim");
    assert!(status.success(), "tbac-sim: {}", log(d, "sim"));
    terminate(daemon, d);
    // Lock-step: 200 samples repeat the frame of t = 0.499 s, each
    // refused and counted.
    assert_eq!(stat(d, "counter"), 200, "{}", log(d, "tbacd"));
    // The second repeat (t = 0.501 s) faults its own cycle, to zero
    // torque: the sensor is not followed (safety.refused_max = 2).
    let rows = csv_rows(&d.join("telemetry.csv"));
    let fault = rows
        .iter()
        .find(|r| r[8] == f64::from(DaemonState::Fault as u8))
        .unwrap();
    assert!(
        (fault[0] - 0.501).abs() < 1e-9,
        "faulted at t = {} s: {fault:?}: {}",
        fault[0],
        log(d, "tbacd")
    );
    assert_eq!((fault[3], fault[9]), (0.0, 15.0), "{fault:?}");
    assert!(
        log(d, "tbacd").contains("input invalid: 0x120 (force): its frames keep being refused (the last: repeated or stale counter)"),
        "{}",
        log(d, "tbacd")
    );
}

#[test]
#[ignore = "needs vcan0: tests/hil/run.sh cargo test --test hil -- --ignored"]
fn after_sigkill_of_tbacd_the_drive_watchdog_zeroes_the_torque() {
    const WATCHDOG_S: f64 = 0.5;
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let cfg_path = config(d, Variant::CPABC, "frame", WIDE);
    let cfg = load_daemon(&cfg_path).unwrap();
    let l = cfg.joints[0].layouts;
    let scen = holding(d, 4.0, &format!("[drive]\nwatchdog_s = {WATCHDOG_S}\n"));
    let daemon = tbacd(d, &cfg_path);
    let mut sim = tbac_sim(d, &cfg_path, &scen, "realtime");
    await_log(d, "inputs fresh: running");
    std::thread::sleep(Duration::from_millis(1000));
    signal(&daemon, Signal::SIGKILL);
    let _ = wait(daemon, Duration::from_secs(3), "tbacd after SIGKILL");
    // The drive's status on the bus from then on.
    let mut sniffer = socket(&[l.encoder.msg.id]);
    let mut drive_status = Vec::new();
    while sim.try_wait().unwrap().is_none() {
        if let Ok(Some(Event::Frame(f, _))) = sniffer.recv(Duration::from_millis(100)) {
            drive_status.push(l.encoder.decode(&f).unwrap().status);
        }
    }
    let status = sim.wait().unwrap();
    assert!(status.success(), "tbac-sim: {}", log(d, "sim"));

    // The drive's own record: (t, tau_applied, status, commands).
    let rows: Vec<(f64, f64, u64, u64)> = csv_rows(&d.join("sim.csv"))
        .iter()
        .map(|v| (v[0], v[5], v[7] as u64, v[8] as u64))
        .collect();
    let text = log(d, "tbacd");
    if text.contains("fault:") {
        // What the drive saw before it tripped, every 25 periods.
        let trip = rows.iter().position(|r| r.2 == WATCHDOG).unwrap_or(0);
        let before: Vec<_> = rows[trip.saturating_sub(700)..=trip]
            .iter()
            .step_by(25)
            .collect();
        panic!(
            "not running when killed: {text}; the drive's (t, tau, status, commands): {before:?}"
        );
    }
    let commands = rows.last().unwrap().3;
    let last = rows.iter().position(|r| r.3 == commands).unwrap();
    let held = rows[last].1;
    assert!(held > 1.0, "the joint was not held: {held} Nm");
    // Held for the watchdog's time after the last command, then zero
    // with the status bit to the end.
    let trip = last + rows[last..].iter().position(|r| r.2 == WATCHDOG).unwrap();
    let after_s = rows[trip].0 - rows[last].0;
    eprintln!("torque zeroed {after_s:.4} s after the last command");
    // Never early; later only by the periods a held-up VM made the
    // simulator catch up (its watchdog counts the wake-ups it served, and
    // under TCG one wake-up can stand for tens of periods).
    assert!(
        (WATCHDOG_S - 0.0015..WATCHDOG_S + 1.5).contains(&after_s),
        "zeroed {after_s} s after the last command"
    );
    assert!(rows[last..trip].iter().all(|r| r.1 == held));
    assert!(
        rows[trip..].iter().all(|r| r.1 == 0.0 && r.2 == WATCHDOG),
        "torque or status after the trip"
    );
    // And the drive says so on the bus.
    assert_eq!(drive_status.last(), Some(&WATCHDOG), "{drive_status:?}");
}

#[test]
#[ignore = "needs vcan0: tests/hil/run.sh cargo test --test hil -- --ignored"]
fn timer_mode_runs_end_to_end_and_reports_its_statistics() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let cfg = config(d, Variant::CPABC, "timer", WIDE);
    let daemon = tbacd(d, &cfg);
    let mut sim = tbac_sim(d, &cfg, &scenario("exp3"), "realtime");
    await_log(d, "inputs fresh: running");
    std::thread::sleep(Duration::from_secs(2));
    terminate(daemon, d);
    let text = log(d, "tbacd");
    assert!(
        text.contains("latency p50") && text.contains("wake-up p50"),
        "{text}"
    );
    let _ = sim.kill();
    let _ = sim.wait();
    assert!(!telemetry(d).is_empty());
}

/// A condition for `watch` that holds once `wait` has passed.
fn after<T>(wait: Duration) -> impl FnMut(&[T]) -> bool {
    let t0 = Instant::now();
    move |_| t0.elapsed() >= wait
}

/// systemd's side of the notify protocol: a datagram socket at `path`,
/// each datagram's lines with the time they came, until `over` is set and
/// nothing more is queued.
fn notify_socket<'a>(
    path: &Path,
    over: &'a AtomicBool,
) -> impl FnOnce() -> Vec<(Instant, String)> + Send + use<'a> {
    let sock = std::os::unix::net::UnixDatagram::bind(path).unwrap();
    sock.set_read_timeout(Some(Duration::from_millis(50)))
        .unwrap();
    move || {
        let mut got = Vec::new();
        let mut buf = [0u8; 4096];
        loop {
            let done = over.load(Ordering::Acquire);
            match sock.recv(&mut buf) {
                Ok(n) => {
                    let now = Instant::now();
                    for line in String::from_utf8_lossy(&buf[..n]).lines() {
                        got.push((now, line.to_owned()));
                    }
                }
                Err(_) if done => return got,
                Err(_) => {}
            }
        }
    }
}

#[test]
#[ignore = "needs vcan0: tests/hil/run.sh cargo test --test hil -- --ignored"]
fn a_fault_stays_latched_through_sigkill_and_restart_until_a_healthy_reset() {
    // The joint at rest; the force sensor saturated from 1 s to 20 s of
    // the simulator's (real) time (a slow VM takes seconds to restart a
    // daemon, and the test's own reading of the bus may lag by seconds);
    // a hand on the sensor from 24 s (a CI run whose VM lagged by more
    // than a second asked for the reset with the hand on already, at 21 s).
    // The hand pushes 0.5 Nm: the proxy (0.2 kg m^2, 0.2 Nm s/rad, 0.2 Nm
    // friction) runs at most (0.5 - 0.2) / 0.2 = 1.5 rad/s and 1.7 rad in
    // its 2 s, inside the joint's 2.5 rad and 4 rad/s. (With 1 Nm it ran
    // to 4 rad/s and 4.5 rad: the monitor faulted the joint at its limit
    // when the VM let the run go on for the whole 2 s.)
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let cfg_path = config(d, Variant::CPABC, "frame", WIDE);
    let cfg = load_daemon(&cfg_path).unwrap();
    let l = cfg.joints[0].layouts;
    let scen = d.join("scenario.toml");
    std::fs::write(
        &scen,
        "duration_s = 26.0\n[plant]\ninertia = 3.2\ndamping = 2.0\n\
         [[sensor_fault]]\nkind = \"saturate\"\nstart_s = 1.0\nend_s = 20.0\nvalue = 30.0\n\
         [[sensor_force]]\nstart_s = 24.0\nend_s = 26.0\nvalue = 0.5\nrise_s = 0.2\n",
    )
    .unwrap();
    let over = AtomicBool::new(false);
    let notify_path = d.join("notify.sock");
    let notes = notify_socket(&notify_path, &over);
    let mut sniffer = socket(&[l.torque.msg.id, l.status.msg.id, l.force.a.msg.id]);

    /// What the test saw on the bus, and what it did, in order.
    #[derive(Clone, Copy, Debug, PartialEq)]
    enum Seen {
        Torque(f64, bool),
        Status(DaemonState),
        /// A force sample, saturated or not (its status bit 0).
        Force(bool),
        Killed,
        Reset,
    }
    let mut seen = Vec::new();
    // Reads the bus into `seen` until `until` holds (60 s at most).
    let mut watch = |seen: &mut Vec<Seen>, until: &mut dyn FnMut(&[Seen]) -> bool| {
        let t0 = Instant::now();
        while !until(seen) {
            assert!(t0.elapsed() < Duration::from_secs(60), "{seen:?}");
            if let Ok(Some(Event::Frame(f, _))) = sniffer.recv(Duration::from_millis(20)) {
                seen.push(if f.id == l.torque.msg.id {
                    let c = l.torque.decode(&f).unwrap();
                    Seen::Torque(c.torque_nm, c.enable)
                } else if f.id == l.status.msg.id {
                    Seen::Status(l.status.decode(&f).unwrap().state)
                } else {
                    let s = tbac::wire::ForceAssembler::default()
                        .feed(&l.force, &f)
                        .unwrap()
                        .unwrap();
                    Seen::Force(s.status & 1 != 0)
                });
            }
        }
    };
    // WATCHDOG=1 at least every 100 ms (a quarter of this).
    let watchdog_usec = "400000";
    let (notes, t_fault, t_stop, t_kill) = std::thread::scope(|s| {
        // A failed assertion below ends the notify socket's reader too.
        let _over = StopOnDrop(&over);
        let notes = s.spawn(notes);
        let first = tbacd_as(d, &cfg_path, "first", Some((&notify_path, watchdog_usec)));
        let mut sim = tbac_sim(d, &cfg_path, &scen, "realtime");
        // Running, then the saturated sensor faults it.
        watch(&mut seen, &mut |s| {
            s.contains(&Seen::Status(DaemonState::Fault))
        });
        let t_fault = Instant::now();
        // A healthy loop in a fault: the watchdog keeps coming (checked
        // below); SIGSTOP freezes it, and the watchdog stops with it.
        watch(&mut seen, &mut after(Duration::from_millis(600)));
        signal(&first, Signal::SIGSTOP);
        let t_stop = Instant::now();
        std::thread::sleep(Duration::from_millis(800));
        signal(&first, Signal::SIGCONT);
        watch(&mut seen, &mut after(Duration::from_millis(300)));
        // Killed as systemd's watchdog would, and restarted; what the
        // first one sent before it died is read before the mark.
        signal(&first, Signal::SIGKILL);
        let t_kill = Instant::now();
        let _ = wait(first, Duration::from_secs(3), "tbacd after SIGKILL");
        watch(&mut seen, &mut after(Duration::from_millis(300)));
        seen.push(Seen::Killed);
        let second = tbacd_as(d, &cfg_path, "tbacd", Some((&notify_path, watchdog_usec)));
        await_log(d, "did not stop cleanly");
        // A reset at once, while the sensor still reports saturation (the
        // daemon's log, not the test's lagging view of the bus, says when
        // it runs): refused.
        signal(&second, Signal::SIGUSR1);
        await_log(
            d,
            "reset refused: an input is still bad: the force sensor reports saturation",
        );
        watch(&mut seen, &mut |s| {
            let mine = &s[s.iter().rposition(|x| *x == Seen::Killed).unwrap()..];
            mine.contains(&Seen::Torque(0.0, false))
        });
        // Once the sensor is healthy again (100 samples), a reset is taken.
        watch(&mut seen, &mut |s| {
            let last_bad = s.iter().rposition(|x| *x == Seen::Force(true)).unwrap_or(0);
            s[last_bad..]
                .iter()
                .filter(|x| **x == Seen::Force(false))
                .count()
                >= 100
        });
        seen.push(Seen::Reset);
        signal(&second, Signal::SIGUSR1);
        await_log(d, "joint joint: fault reset");
        watch(&mut seen, &mut |_| sim.try_wait().unwrap().is_some());
        assert!(sim.wait().unwrap().success(), "tbac-sim: {}", log(d, "sim"));
        terminate(second, d);
        watch(&mut seen, &mut after(Duration::from_millis(300)));
        over.store(true, Ordering::Release);
        (notes.join().unwrap(), t_fault, t_stop, t_kill)
    });
    let text = log(d, "tbacd");
    let seen: Vec<Seen> = seen
        .into_iter()
        .filter(|x| !matches!(x, Seen::Force(_)))
        .collect();

    // On the wire: from the fault to the accepted reset, only zero torque
    // with enable off, through the kill, the restart and the refused reset.
    let fault_at = seen
        .iter()
        .position(|x| *x == Seen::Status(DaemonState::Fault))
        .unwrap();
    let reset_at = seen.iter().position(|x| *x == Seen::Reset).unwrap();
    // Running again: its status, or its enabled torque, which goes out
    // before the status frame of the same cycle when the reset is taken in
    // a cycle that steps.
    let running_again = reset_at
        + seen[reset_at..]
            .iter()
            .position(|x| {
                *x == Seen::Status(DaemonState::Running) || matches!(x, Seen::Torque(_, true))
            })
            .unwrap_or_else(|| panic!("never running after the reset: {text}"));
    assert!(
        seen[..fault_at]
            .iter()
            .any(|x| matches!(x, Seen::Torque(_, true)))
    );
    let bad: Vec<&Seen> = seen[fault_at..running_again]
        .iter()
        .filter(|x| matches!(x, Seen::Torque(t, e) if *t != 0.0 || *e))
        .collect();
    assert!(bad.is_empty(), "torque while latched: {bad:?}: {text}");
    let restarted = seen.iter().position(|x| *x == Seen::Killed).unwrap();
    assert!(
        seen[restarted..reset_at].contains(&Seen::Torque(0.0, false)),
        "the restarted daemon sends zero torque"
    );
    // Bumpless: the first torque after the reset is near zero; then the
    // hand on the sensor moves the joint.
    let enabled: Vec<f64> = seen[running_again..]
        .iter()
        .filter_map(|x| match x {
            Seen::Torque(t, true) => Some(*t),
            _ => None,
        })
        .collect();
    assert!(!enabled.is_empty(), "{text}");
    assert!(
        enabled[0].abs() < 0.05,
        "first torque after the reset {} Nm",
        enabled[0]
    );
    assert!(enabled.iter().any(|t| t.abs() > 0.5), "{text}");
    assert_eq!(seen.last(), Some(&Seen::Torque(0.0, false)));

    // The journal: the fault with its reason, code, cycle and inputs; the
    // restarted daemon said what the first left behind, telemetry too.
    let first_log = log(d, "first");
    assert!(
        first_log.contains("fault: the force sensor reports saturation (code 9) at cycle ")
            && first_log.contains("last inputs q_s = "),
        "{first_log}"
    );
    assert!(
        text.contains(
            "did not stop cleanly; latched then: joint: the force sensor reports saturation at cycle"
        ) && text.contains("its telemetry: ")
            && text.contains("the previous telemetry is kept as"),
        "{text}"
    );

    // The notifications, as systemd gets them.
    let by = |from: Instant, to: Instant| -> Vec<&(Instant, String)> {
        notes.iter().filter(|(t, _)| *t > from && *t < to).collect()
    };
    let far = Instant::now() + Duration::from_secs(3600);
    let first_notes = by(t_fault - Duration::from_secs(3600), t_kill);
    let second_notes = by(t_kill, far);
    for ns in [&first_notes, &second_notes] {
        assert_eq!(
            ns.iter().filter(|(_, n)| n == "READY=1").count(),
            1,
            "{notes:?}"
        );
    }
    let watchdogs = |from: Instant, to: Instant| {
        by(from, to)
            .iter()
            .filter(|(_, n)| n == "WATCHDOG=1")
            .count()
    };
    let through_fault = watchdogs(t_fault, t_stop);
    let while_stopped = watchdogs(
        t_stop + Duration::from_millis(200),
        t_stop + Duration::from_millis(800),
    );
    eprintln!("WATCHDOG=1 through 0.6 s of fault: {through_fault}; while stopped: {while_stopped}");
    assert!(through_fault >= 3, "{notes:?}");
    assert_eq!(while_stopped, 0, "{notes:?}");
    let status = |ns: &[&(Instant, String)], text: &str| {
        ns.iter()
            .any(|(_, n)| n.starts_with("STATUS=") && n.contains(text))
    };
    assert!(status(&first_notes, "STATUS=running; "), "{first_notes:?}");
    assert!(
        status(
            &first_notes,
            "fault: joint: the force sensor reports saturation at cycle "
        ),
        "{first_notes:?}"
    );
    assert!(
        status(
            &second_notes,
            "fault: joint: restarted: the previous run did not stop cleanly since "
        ),
        "{second_notes:?}"
    );
    assert!(
        status(&second_notes, "reset refused: an input is still bad"),
        "{second_notes:?}"
    );
    assert_eq!(
        second_notes
            .iter()
            .filter(|(_, n)| n == "STOPPING=1")
            .count(),
        1,
        "{second_notes:?}"
    );

    // Both runs' telemetry is there, and the state file says the second
    // stopped cleanly with nothing latched.
    let kept: Vec<String> = std::fs::read_dir(d)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("telemetry.") && n.ends_with(".csv") && n != "telemetry.csv")
        .collect();
    assert_eq!(kept.len(), 1, "{kept:?}");
    // The state file is named by the configuration's path: the one there.
    let state: Vec<String> = std::fs::read_dir(d.join("state"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "state"))
        .map(|p| std::fs::read_to_string(p).unwrap())
        .collect();
    assert_eq!(state.len(), 1, "{state:?}");
    let state = &state[0];
    assert!(
        state.contains("stopped = ") && state.contains("faults = []"),
        "{state}"
    );
}

/// config/vcan.toml (as [`config`] makes it) with its joint three times as
/// `[[joint]]` entries j1, j2, j3, their identifiers 0x100 apart, under
/// `scope` (`realtime.fault_scope`).
fn arm_config(dir: &Path, scope: &str) -> PathBuf {
    let path = config(dir, Variant::CPABC, "frame", WIDE);
    let text = std::fs::read_to_string(&path).unwrap().replacen(
        "trigger = \"frame\"",
        &format!("fault_scope = {scope:?}\ntrigger = \"frame\""),
        1,
    );
    let (head, tail) = text.split_at(text.find("[controller]").unwrap());
    let joint = |k: u32| {
        tail.replace(
            "[controller]",
            &format!("[[joint]]\nname = \"j{k}\"\n[joint.controller]"),
        )
        .replace("[safety]", "[joint.safety]")
        .replace("[frames]", "[joint.frames]")
        .replace("[plant]", "[joint.plant]")
        .replace("id_offset = 0", &format!("id_offset = {}", 0x100 * (k - 1)))
    };
    std::fs::write(
        &path,
        format!("{head}{}\n{}\n{}", joint(1), joint(2), joint(3)),
    )
    .unwrap();
    path
}

/// A joint held still, nothing acting on it, for `duration_s` [s]; `extra`
/// appended.
fn still(dir: &Path, name: &str, duration_s: f64, extra: &str) -> PathBuf {
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(
        &path,
        format!("duration_s = {duration_s}\n[plant]\ninertia = 3.2\ndamping = 2.0\n{extra}"),
    )
    .unwrap();
    path
}

/// Runs `tbacd` on `cfg_path` against one `tbac-sim` serving its three
/// joints in lock-step on `scenarios` (NAME=FILE each), until the
/// simulator is done; then SIGTERM.
fn arm_run(d: &Path, cfg_path: &Path, scenarios: &[(&str, &Path)]) {
    let daemon = tbacd(d, cfg_path);
    let mut args = vec![
        "--config".to_owned(),
        cfg_path.display().to_string(),
        "--mode".to_owned(),
        "lockstep".to_owned(),
        "--timeout-s".to_owned(),
        "20".to_owned(),
        "--csv".to_owned(),
        d.join("sim.csv").display().to_string(),
    ];
    for (name, path) in scenarios {
        args.push("--scenario".to_owned());
        args.push(format!("{name}={}", path.display()));
    }
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let sim = spawn(TBAC_SIM, &args, &d.join("sim.log"));
    let status = wait(sim, Duration::from_secs(600), "tbac-sim");
    assert!(status.success(), "tbac-sim: {}", log(d, "sim"));
    terminate(daemon, d);
}

/// Three joints on one vcan interface against one `tbac-sim` serving them
/// in lock-step: Experiment I on j1 and III on j2 while j3 holds still,
/// each equal to its offline run; then a saturated sensor on j2 at 0.5 s,
/// under `fault_scope = "arm"` every joint latched in that cycle (j2 code
/// 9, the others code 20; j1 comes before j2, so a cycle later at most)
/// and zero torque from then on, under `"joint"` only j2.
#[test]
#[ignore = "needs vcan0: tests/hil/run.sh cargo test --test hil -- --ignored"]
fn three_joints_on_one_bus_each_equal_their_offline_run_and_fault_as_the_scope_says() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let cfg_path = arm_config(d, "arm");
    let cfg = load_daemon(&cfg_path).unwrap();
    // The first 5 s of each experiment (I's Periods A and B, III's
    // both periods; Experiment I whole is run above).
    let hold = still(d, "hold", 5.0, "");
    let runs = [
        ("j1", cut(d, "exp1", 5.0, "")),
        ("j2", cut(d, "exp3", 5.0, "")),
        ("j3", hold),
    ];
    let scenarios: Vec<(&str, &Path)> = runs.iter().map(|(n, p)| (*n, p.as_path())).collect();
    arm_run(d, &cfg_path, &scenarios);
    // The simulator ran the shortest scenario: 5 s, all three.
    for (k, (name, scen)) in runs.iter().enumerate() {
        let mut offline = simulate(&cfg.joints[k].gains, &load_scenario(scen).unwrap()).unwrap();
        offline.truncate(5000);
        let rows: Vec<Vec<f64>> = csv_rows_of(&d.join("telemetry.csv"), Some(name))
            .into_iter()
            .skip_while(|v| v[8] != f64::from(DaemonState::Running as u8))
            .collect();
        assert!(rows.len() >= offline.len(), "{name}: {} rows", rows.len());
        for (c, (r, s)) in rows.iter().zip(&offline).enumerate() {
            let want = [s.measured.q_s, s.q_x, s.tau, s.measured.f];
            for (got, want) in r[1..5].iter().zip(want) {
                assert!(
                    (got - want).abs() <= 1e-9 * (1.0 + want.abs()),
                    "{name} cycle {c}: {r:?} vs {want}"
                );
            }
        }
        eprintln!("{name}: {} cycles equal the offline run", offline.len());
    }

    for scope in ["arm", "joint"] {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let cfg_path = arm_config(d, scope);
        let pushed = "[[sensor_force]]\nstart_s = 0.0\nend_s = 1.5\nvalue = 0.5\nrise_s = 0.1\n";
        let calm = still(d, "calm", 1.5, pushed);
        let saturated = still(
            d,
            "saturated",
            1.5,
            &format!(
                "{pushed}[[sensor_fault]]\nkind = \"saturate\"\nstart_s = 0.5\nend_s = 1.5\nvalue = 5.0\n"
            ),
        );
        arm_run(
            d,
            &cfg_path,
            &[("j1", &calm), ("j2", &saturated), ("j3", &calm)],
        );
        let telemetry = d.join("telemetry.csv");
        let rows = |name| csv_rows_of(&telemetry, Some(name));
        // Each joint's row where it latched, counted in its rows: one per
        // lock-step period until then (the daemon's cycle count is not
        // the world's period if a slow VM splits a period's frames over
        // two cycles), and the code.
        let latched = |name| {
            let r = rows(name);
            let k = r.iter().position(|r| r[9] != 0.0)?;
            assert!(
                r[k..].iter().all(|r| r[3] == 0.0),
                "{scope}: {name} torque after"
            );
            Some((k, r[k][9]))
        };
        let (k2, code2) = latched("j2").unwrap_or_else(|| panic!("{scope}: j2 never faulted"));
        // The sample of period 500 (t = 0.5 s) is the first saturated.
        assert_eq!((k2, code2), (500, 9.0), "{scope}");
        for name in ["j1", "j3"] {
            match (scope, latched(name)) {
                // In j2's cycle, or the next (j1 is served before j2).
                ("arm", Some((k, code))) => {
                    assert_eq!(code, 20.0, "{name}");
                    assert!((500..=501).contains(&k), "{name} latched at row {k}");
                }
                ("joint", None) => {
                    assert!(rows(name)[501..].iter().any(|r| r[3].abs() > 0.0), "{name}");
                }
                (_, other) => panic!("{scope}: {name}: {other:?}"),
            }
        }
        eprintln!("fault scope {scope}: j2 latched in period 500; j1, j3 as the scope says");
    }
}
