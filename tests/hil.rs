//! Hardware-in-the-loop: `tbacd` and `tbac-sim` as two processes on vcan0.
//!
//! These need a vcan interface, so they are ignored by a plain `cargo
//! test`; `tests/hil/run.sh cargo test --test hil -- --ignored` runs them
//! where vcan exists, in a VM where it does not (`.ci/run` does that).

// Helpers outside #[test] functions unwrap and panic too: that fails the test.
#![allow(clippy::unwrap_used, clippy::panic)]

use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use tbac::bus::{Bus, Event, SocketCan};
use tbac::config::{load_daemon, load_scenario};
use tbac::control::Variant;
use tbac::sim::simulate;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

/// config/vcan.toml for `variant`, its telemetry (every cycle) to `dir`,
/// with staleness limits generous enough for a VM without KVM, where a
/// round trip over vcan can take tens of milliseconds.
fn config(dir: &Path, variant: Variant, trigger: &str) -> PathBuf {
    let text = std::fs::read_to_string(Path::new(ROOT).join("config/vcan.toml")).unwrap();
    let telemetry = dir.join("telemetry.csv");
    let text = text
        .replacen(
            "variant = \"cPABC\"",
            &format!("variant = \"{}\"", variant.name()),
            1,
        )
        .replacen(
            "[telemetry]                # optional table",
            &format!("[telemetry]\nfile = {:?}", telemetry.display().to_string()),
            1,
        )
        .replacen("decimation = 10 ", "decimation = 1 ", 1)
        .replacen("encoder_stale_cycles = 3", "encoder_stale_cycles = 2000", 1)
        .replacen("force_stale_cycles = 3", "force_stale_cycles = 2000", 1)
        .replacen("deadline_misses_max = 3", "deadline_misses_max = 100000", 1)
        .replacen("trigger = \"frame\"", &format!("trigger = {trigger:?}"), 1)
        .replacen(
            "sample_deadline_s = 0.0006",
            "sample_deadline_s = 0.0009",
            1,
        );
    let path = dir.join("tbacd.toml");
    std::fs::write(&path, text).unwrap();
    path
}

fn spawn(bin: &str, args: &[&str], log: &Path) -> Child {
    Command::new(bin)
        .args(args)
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(log).unwrap())
        .spawn()
        .unwrap()
}

/// Waits for `path` to appear (the daemon creates its telemetry file once
/// its socket is open).
fn wait_for(path: &Path) {
    let t0 = Instant::now();
    while !path.exists() {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "{} never appeared",
            path.display()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(200));
}

/// SIGTERM, and the exit status within `limit`.
fn terminate(mut child: Child, limit: Duration) -> std::process::ExitStatus {
    kill(Pid::from_raw(child.id() as i32), Signal::SIGTERM).unwrap();
    let t0 = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        assert!(
            t0.elapsed() < limit,
            "tbacd still running {limit:?} after SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// The telemetry rows from the first cycle in state running: (qs, qx, tau, f).
fn telemetry(dir: &Path) -> Vec<[f64; 4]> {
    let text = std::fs::read_to_string(dir.join("telemetry.csv")).unwrap();
    text.lines()
        .skip(1)
        .map(|l| {
            l.split(',')
                .map(|x| x.parse::<f64>().unwrap())
                .collect::<Vec<_>>()
        })
        .skip_while(|v| v[8] != 1.0)
        .map(|v| [v[1], v[2], v[3], v[4]])
        .collect()
}

#[test]
#[ignore = "needs vcan0: tests/hil/run.sh cargo test --test hil -- --ignored"]
fn lockstep_runs_over_vcan_equal_the_offline_simulation() {
    let tbacd = env!("CARGO_BIN_EXE_tbacd");
    let sim = env!("CARGO_BIN_EXE_tbac-sim");
    for exp in [1, 3] {
        for v in [Variant::CO, Variant::CP, Variant::CPB, Variant::CPABC] {
            let dir = tempfile::tempdir().unwrap();
            let cfg = config(dir.path(), v, "frame");
            let scenario = Path::new(ROOT).join(format!("config/scenarios/exp{exp}.toml"));
            let daemon_cfg = load_daemon(&cfg).unwrap();
            let offline = simulate(
                &daemon_cfg.joints[0].gains,
                &load_scenario(&scenario).unwrap(),
            )
            .unwrap();

            // A third socket watches the torque commands on the bus.
            let torque_id = daemon_cfg.joints[0].layouts.torque.msg.id;
            let layout = daemon_cfg.joints[0].layouts.torque;
            let mut sniffer = SocketCan::open("vcan0", true, &[torque_id]).unwrap();

            let daemon = spawn(
                tbacd,
                &["--config", cfg.to_str().unwrap()],
                &dir.path().join("tbacd.log"),
            );
            wait_for(&dir.path().join("telemetry.csv"));
            let status = Command::new(sim)
                .args([
                    "--config",
                    cfg.to_str().unwrap(),
                    "--scenario",
                    scenario.to_str().unwrap(),
                ])
                .args(["--timeout-s", "20"])
                .status()
                .unwrap();
            assert!(status.success(), "tbac-sim failed: exp{exp} {v}");
            let status = terminate(daemon, Duration::from_secs(3));
            let log = std::fs::read_to_string(dir.path().join("tbacd.log")).unwrap();
            assert!(status.success(), "tbacd exit {status:?}: {log}");

            let rows = telemetry(dir.path());
            assert!(
                rows.len() >= offline.len(),
                "exp{exp} {v}: {} rows: {log}",
                rows.len()
            );
            for (k, (r, s)) in rows.iter().zip(&offline).enumerate() {
                let want = [s.measured.q_s, s.q_x, s.tau, s.measured.f];
                for (got, want) in r.iter().zip(want) {
                    assert!(
                        (got - want).abs() <= 1e-9 * (1.0 + want.abs()),
                        "exp{exp} {v} cycle {k}: {r:?} vs {want:?}"
                    );
                }
            }
            // Every torque on the bus was within the hard limits, and the
            // last one, after SIGTERM, was zero.
            let mut last = None;
            while let Ok(Some(Event::Frame(f))) = sniffer.recv(Duration::from_millis(100)) {
                let c = layout.decode(&f).unwrap();
                assert!(c.torque_nm.abs() <= daemon_cfg.joints[0].safety.torque_max);
                last = Some(c.torque_nm);
            }
            assert_eq!(last, Some(0.0), "exp{exp} {v}: zero torque after SIGTERM");
        }
    }
}

#[test]
#[ignore = "needs vcan0: tests/hil/run.sh cargo test --test hil -- --ignored"]
fn timer_mode_runs_end_to_end_and_reports_its_statistics() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path(), Variant::CPABC, "timer");
    let daemon = spawn(
        env!("CARGO_BIN_EXE_tbacd"),
        &["--config", cfg.to_str().unwrap()],
        &dir.path().join("tbacd.log"),
    );
    wait_for(&dir.path().join("telemetry.csv"));
    let scenario = Path::new(ROOT).join("config/scenarios/exp3.toml");
    let sim_log = dir.path().join("sim.log");
    let mut sim = spawn(
        env!("CARGO_BIN_EXE_tbac-sim"),
        &[
            "--config",
            cfg.to_str().unwrap(),
            "--scenario",
            scenario.to_str().unwrap(),
            "--timeout-s",
            "20",
        ],
        &sim_log,
    );
    // Running once both inputs are fresh; then a while in timer mode.
    let log_path = dir.path().join("tbacd.log");
    let t0 = Instant::now();
    while !std::fs::read_to_string(&log_path)
        .unwrap()
        .contains("inputs fresh: running")
    {
        let sim_says = std::fs::read_to_string(&sim_log).unwrap_or_default();
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "never running; tbac-sim: {sim_says}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_secs(2));
    let status = terminate(daemon, Duration::from_secs(3));
    let log = std::fs::read_to_string(&log_path).unwrap();
    assert!(status.success(), "{log}");
    assert!(
        log.contains("latency p50") && log.contains("wake-up p50"),
        "{log}"
    );
    let _ = sim.kill();
    let _ = sim.wait();
    assert!(!telemetry(dir.path()).is_empty());
}
