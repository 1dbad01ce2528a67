//! Hardware-in-the-loop: `tbac monitor` watching `tbacd` and `tbac-sim` on
//! vcan0, as a person at the robot would: `--once` printing its snapshot
//! to a pipe, and the live view in a detached tmux session, read back with
//! `tmux capture-pane`.
//!
//! Needs vcan0, so ignored by a plain `cargo test`; `tests/hil/run.sh
//! cargo test --test hil_monitor -- --ignored` runs it where vcan exists,
//! in a VM where it does not. A few seconds of wall time: the simulator in
//! real time on a held joint, the monitor listening beside it, both
//! stopped once the monitor has shown it.

// Helpers outside #[test] functions unwrap and panic too: that fails the test.
#![allow(clippy::unwrap_used, clippy::panic)]

use std::process::Command;
use std::time::{Duration, Instant};
use tbac::bus::{Bus, Event};
use tbac::config::load_daemon;
use tbac::control::Variant;
use tbac::wire::DaemonState;

#[path = "hil/common.rs"]
mod common;

use common::*;

const TBAC: &str = env!("CARGO_BIN_EXE_tbac");

/// The tests' own tmux server (`-L`), killed when dropped: nothing of a
/// failed test is left running, and a person's own tmux is not touched.
struct Tmux(&'static str);

impl Tmux {
    fn run(&self, args: &[&str]) -> std::process::Output {
        // Its socket in the scratch directory: the VM's /tmp is the
        // host's, over 9p, which takes no sockets.
        Command::new("tmux")
            .env("TMUX_TMPDIR", std::env::temp_dir())
            .args(["-L", self.0])
            .args(args)
            .output()
            .unwrap()
    }
}

impl Drop for Tmux {
    fn drop(&mut self) {
        let _ = self.run(&["kill-server"]);
    }
}

#[test]
#[ignore = "needs vcan0: tests/hil/run.sh cargo test --test hil_monitor -- --ignored"]
fn the_monitor_shows_a_running_joint_from_the_bus_as_text_and_live() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let cfg_path = config(d, Variant::CPABC, "frame", WIDE);
    let cfg = load_daemon(&cfg_path).unwrap();
    let l = cfg.joints[0].layouts;
    let mut sniffer = socket(&[l.status.msg.id]);
    let daemon = tbacd(d, &cfg_path);
    let sim = tbac_sim(d, &cfg_path, &holding(d, 30.0, ""), "realtime");
    // Once the daemon says it runs, the monitor has something to show.
    let t0 = Instant::now();
    loop {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the daemon never ran: {}",
            log(d, "tbacd")
        );
        if let Ok(Some(Event::Frame(f, _))) = sniffer.recv(Duration::from_millis(100))
            && l.status.decode(&f).unwrap().state == DaemonState::Running
        {
            break;
        }
    }
    drop(sniffer);
    let cfg_arg = cfg_path.to_str().unwrap();

    // --once, its stdout a pipe.
    let out = Command::new(TBAC)
        .args(["monitor", "--once", "--iface", "vcan0", "--config", cfg_arg])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(text.starts_with("tbac monitor on vcan0: 1.0 s, "), "{text}");
    assert!(
        text.contains("\njoint · cPABC · 𝓕 [-7.500, +7.500] Nm\n  running\n"),
        "{text}"
    );
    // Held against a push on the link: τ on, a rate from the cycles, the
    // frames decoded (a VM may lose some, none is refused).
    assert!(
        text.contains(" Nm [") && text.contains("] enabled"),
        "{text}"
    );
    assert!(text.contains("   refused 0"), "{text}");
    let rate: f64 = text
        .split_once("rate ")
        .and_then(|(_, r)| r.split_once(" Hz"))
        .map(|(r, _)| r.parse().unwrap())
        .unwrap_or_else(|| panic!("no cycle rate: {text}"));
    assert!(rate > 0.0, "{text}");

    // The live view in a detached tmux session.
    if Command::new("tmux").arg("-V").output().is_err() {
        eprintln!("tmux is not installed: the live view is not checked");
    } else {
        let tmux = Tmux("tbac-hil-monitor");
        // Its stderr kept: a view that cannot start says why.
        let err = d.join("monitor.err");
        let cmd = format!(
            "TERM=xterm-256color {TBAC} monitor --iface vcan0 --config {cfg_arg} 2>{}",
            err.display()
        );
        let started = tmux.run(&[
            "new-session",
            "-d",
            "-s",
            "monitor",
            "-x",
            "150",
            "-y",
            "30",
            &cmd,
        ]);
        assert!(started.status.success(), "{started:?}");
        let screen = || {
            String::from_utf8_lossy(&tmux.run(&["capture-pane", "-p", "-t", "monitor"]).stdout)
                .into_owned()
        };
        let t0 = Instant::now();
        // The joint's panel drawn in a real terminal (its state is the
        // snapshot's to check above: a slow VM's real-time run may have
        // faulted the joint by now).
        while !(screen().contains("joint · cPABC") && screen().contains(" Nm [")) {
            assert!(
                t0.elapsed() < Duration::from_secs(20),
                "the live view never showed the joint: {}; its stderr: {}",
                screen(),
                std::fs::read_to_string(&err).unwrap_or_default()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
        let shown = screen();
        assert!(shown.starts_with("tbac monitor on vcan0: "), "{shown}");
        assert!(shown.contains("rate "), "{shown}");
        // q quits, and the session ends with it.
        assert!(
            tmux.run(&["send-keys", "-t", "monitor", "q"])
                .status
                .success()
        );
        let t0 = Instant::now();
        while tmux.run(&["has-session", "-t", "monitor"]).status.success() {
            assert!(
                t0.elapsed() < Duration::from_secs(5),
                "q did not quit: {}",
                screen()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    // The simulator is stopped before its scenario's end (a long one, so
    // that a slow VM still shows the joint running), then the daemon.
    drop(sim);
    terminate(daemon, d);
}
