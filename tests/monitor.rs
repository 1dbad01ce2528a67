//! `tbac monitor`, headless: the frames of a real in-process run (the
//! daemon's loop against the simulated servos of `config/arm3.toml` over
//! the loopback bus, `tools::demo::demo`) fed to the monitor, its screen
//! drawn on ratatui's `TestBackend` and read back as text, its `--once`
//! snapshot from a replay of the same frames, and the binary's answers
//! where no CAN interface is needed. The binary on vcan is
//! `tests/hil_monitor.rs`.

// Helpers outside #[test] functions unwrap and panic too: that fails the test.
#![allow(clippy::unwrap_used, clippy::panic)]

use ratatui::Terminal;
use ratatui::backend::TestBackend;
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tbac::bus::{Bus, BusError, Event};
use tbac::config::{DaemonConfig, load_daemon, load_scenario};
use tbac::tools::demo::demo;
use tbac::tools::monitor::{
    self, BAR_CELLS, Monitor, MonitorError, Receive, Request, SaturationSource, bar,
};
use tbac::wire::{DaemonState, Frame};

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

/// A bus that keeps a copy of every frame sent through it, in order.
struct Tap<B> {
    inner: B,
    sent: Arc<Mutex<Vec<Frame>>>,
}

impl<B: Bus> Bus for Tap<B> {
    fn send(&mut self, frame: &Frame) -> Result<(), BusError> {
        self.sent.lock().unwrap().push(*frame);
        self.inner.send(frame)
    }

    fn recv(&mut self, timeout: Duration) -> Result<Option<Event>, BusError> {
        self.inner.recv(timeout)
    }
}

/// Every frame of a lock-step run of config/arm3.toml, each joint on a
/// scenario whose last 0.8 s push the link harder than any joint's 𝓕,
/// with its time on the bus: one period per status frame of the first
/// joint (the daemon sends one each cycle).
fn recorded(dir: &Path) -> (DaemonConfig, Vec<(Frame, Duration)>) {
    let cfg = load_daemon(&Path::new(ROOT).join("config/arm3.toml")).unwrap();
    let scen = dir.join("push.toml");
    std::fs::write(
        &scen,
        "duration_s = 1.5\n[plant]\ninertia = 3.2\ndamping = 2.0\ncoulomb_friction = 1.0\n\
         [[sensor_force]]\nstart_s = 0.1\nend_s = 0.6\nvalue = 0.3\nrise_s = 0.1\n\
         [[link_force]]\nstart_s = 0.7\nend_s = 1.5\nvalue = -10.0\nrise_s = 0.05\n",
    )
    .unwrap();
    let scenarios = vec![load_scenario(&scen).unwrap(); cfg.joints.len()];
    let sent = Arc::new(Mutex::new(Vec::new()));
    let (a, b) = tbac::bus::loopback();
    let tap = |inner| Tap {
        inner,
        sent: Arc::clone(&sent),
    };
    let outcome = demo(&cfg, &scenarios, tap(a), tap(b), std::io::sink()).unwrap();
    assert!(outcome.faults.iter().all(Option::is_none), "{outcome:?}");
    let frames = sent.lock().unwrap().clone();
    let first_status = cfg.joints[0].layouts.status.msg.id;
    let mut cycles = 0u32;
    let timed = frames
        .into_iter()
        .map(|f| {
            if f.id == first_status {
                cycles += 1;
            }
            (f, Duration::from_secs_f64(cfg.period_s) * cycles)
        })
        .collect();
    (cfg, timed)
}

/// The monitor after every frame of `frames`.
fn fed(cfg: &DaemonConfig, label: &str, frames: &[(Frame, Duration)]) -> Monitor {
    let mut m = Monitor::new(cfg, label);
    for (f, at) in frames {
        m.feed(&Event::Frame(*f, None), *at);
    }
    m
}

/// The screen's rows as text.
fn screen(m: &Monitor, width: u16, height: u16) -> Vec<String> {
    let mut terminal = Terminal::new(TestBackend::new(width, height)).unwrap();
    terminal.draw(|f| monitor::render(m, f)).unwrap();
    let buffer = terminal.backend().buffer();
    (0..height)
        .map(|y| (0..width).map(|x| buffer[(x, y)].symbol()).collect())
        .collect()
}

/// The last torque command of joint `j` on the bus, decoded on its own.
fn last_tau(cfg: &DaemonConfig, frames: &[(Frame, Duration)], j: usize) -> f64 {
    let torque = cfg.joints[j].layouts.torque;
    let (f, _) = frames
        .iter()
        .rev()
        .find(|(f, _)| f.id == torque.msg.id)
        .unwrap();
    torque.decode(f).unwrap().torque_nm
}

#[test]
fn the_screen_shows_every_joint_of_a_real_run_its_state_torque_and_bar() {
    let dir = tempfile::tempdir().unwrap();
    let (cfg, frames) = recorded(dir.path());
    // While the link is pushed, 0.1 s before the run's end.
    let pushed = frames.partition_point(|(_, at)| *at <= Duration::from_millis(1400));
    let (during, _) = frames.split_at(pushed);
    let m = fed(&cfg, "loopback", during);
    let rows = screen(&m, 150, 24);
    let text = rows.join("\n");
    assert!(
        rows[0].starts_with(&format!(
            "tbac monitor on loopback: 1.4 s, {} frames of 3 joints, 0 of other ids",
            during.len()
        )),
        "{text}"
    );
    for (i, joint) in cfg.joints.iter().enumerate() {
        let v = &m.joints()[i];
        let (lo, hi) = joint.gains.torque_bounds();
        assert!(
            text.contains(&format!(
                "{} · {} · 𝓕 [{lo:+.3}, {hi:+.3}] Nm",
                joint.name,
                joint.gains.variant().name()
            )),
            "{text}"
        );
        assert_eq!(v.status.unwrap().0.state, DaemonState::Running);
        assert!(text.contains("│running "), "{text}");
        // The link pushed past 𝓕: τ holds at its upper bound, the bar full
        // to the right edge, and did so for most of the last second.
        let tau = last_tau(&cfg, during, i);
        assert_eq!(tau, hi, "{}", joint.name);
        let shown = format!(
            "τ   {tau:+9.3} Nm [{}] enabled",
            bar(tau, (lo, hi), BAR_CELLS)
        );
        assert!(shown.contains("[··········│██████████]"), "{shown}");
        assert!(text.contains(&shown), "{}: {shown} in\n{text}", joint.name);
        let (share, source) = v.saturation().unwrap();
        assert!(share > 0.5, "{}: {share}", joint.name);
        // config/arm3.toml sends telemetry frames: their flag says.
        assert_eq!(source, SaturationSource::Telemetry);
        // Every frame of the run seen once, in order, a cycle a period.
        assert_eq!((v.lost_total(), v.refused), (0, 0), "{}", joint.name);
        assert!((v.rate_hz().unwrap() - 1000.0).abs() < 1e-6);
        // Each of its lines, as the snapshot has them too.
        for line in v.lines(m.now()) {
            assert!(text.contains(&line), "{}: {line:?} in\n{text}", joint.name);
        }
    }
    assert_eq!(
        text.matches("rate 1000.0 Hz   lost 0   refused 0").count(),
        3
    );
    // The chart's axis and legend.
    assert!(text.contains("-5 s") && text.contains("τ f"), "{text}");
    // A terminal too small for every joint says so.
    let small = screen(&m, 150, 10).join("\n");
    assert!(
        small.contains("2 joints not shown: enlarge the terminal"),
        "{small}"
    );
    // At the run's end the daemon stops every joint with zero torque.
    let end = screen(&fed(&cfg, "loopback", &frames), 150, 24).join("\n");
    assert_eq!(end.matches("│stopped ").count(), 3, "{end}");
    let zero = format!(
        "τ      +0.000 Nm [{}] disabled",
        bar(0.0, (-1.0, 1.0), BAR_CELLS)
    );
    assert_eq!(end.matches(&zero).count(), 3, "{end}");
}

/// A bus replaying recorded frames at their times, on a clock of its own:
/// a receive that finds nothing lets the clock run to its timeout.
struct Replay {
    frames: VecDeque<(Frame, Duration)>,
    now: Arc<Mutex<Duration>>,
}

impl Receive for Replay {
    fn recv(&mut self, timeout: Duration) -> Result<Option<Event>, BusError> {
        let mut now = self.now.lock().unwrap();
        let until = *now + timeout;
        match self.frames.front() {
            Some(&(f, at)) if at <= until => {
                self.frames.pop_front();
                *now = at.max(*now);
                Ok(Some(Event::Frame(f, None)))
            }
            _ => {
                *now = until;
                Ok(None)
            }
        }
    }

    fn reopen(&mut self) -> Result<(), BusError> {
        Ok(())
    }
}

fn replay(frames: &[(Frame, Duration)]) -> (Replay, impl FnMut() -> Duration) {
    let now = Arc::new(Mutex::new(Duration::ZERO));
    let clock = {
        let now = Arc::clone(&now);
        move || *now.lock().unwrap()
    };
    let frames = frames.iter().copied().collect();
    (Replay { frames, now }, clock)
}

#[test]
fn once_prints_a_snapshot_of_the_first_second_or_names_the_ids_it_heard_nothing_of() {
    let dir = tempfile::tempdir().unwrap();
    let (cfg, frames) = recorded(dir.path());
    let config = PathBuf::from("config/arm3.toml");
    let req = Request {
        iface: "vcan0",
        config: &config,
    };
    let (mut source, clock) = replay(&frames);
    let mut m = Monitor::new(&cfg, "vcan0");
    let mut out = Vec::new();
    monitor::snapshot_once(&mut source, &mut m, clock, &req, &mut out).unwrap();
    let text = String::from_utf8(out).unwrap();
    // The frames of the first second, as fed by hand.
    let heard = usize::try_from(m.frames()).unwrap();
    assert_eq!(frames[heard - 1].1, monitor::ONCE_LISTEN);
    assert_eq!(text, fed(&cfg, "vcan0", &frames[..heard]).snapshot());
    assert!(text.starts_with("tbac monitor on vcan0: 1.0 s, "), "{text}");
    for joint in &cfg.joints {
        assert!(text.contains(&format!("\n{} · ", joint.name)), "{text}");
    }
    assert_eq!(text.matches("\n  running\n").count(), 3, "{text}");
    assert_eq!(
        text.matches("lost by stream: encoder 0, force 0, torque 0, status 0")
            .count(),
        3
    );
    // Nothing heard: an error naming every identifier listened to.
    let (mut silent, clock) = replay(&[]);
    let mut m = Monitor::new(&cfg, "vcan0");
    let err = monitor::snapshot_once(&mut silent, &mut m, clock, &req, Vec::new()).unwrap_err();
    assert!(matches!(err, MonitorError::Silent { .. }));
    let said = err.to_string();
    assert!(
        said.starts_with("no frame of config/arm3.toml's joints came on vcan0 in 1 s (listened to 0x110, 0x120, 0x130, 0x140, 0x150, "),
        "{said}"
    );
    assert_eq!(said.matches("0x").count(), 15, "{said}");
}

fn tbac(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_tbac"))
        .current_dir(ROOT)
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn the_binary_wants_a_terminal_for_the_live_view_and_says_what_it_cannot_open() {
    // Piped, as in a script: the live view refuses before touching the bus.
    let out = tbac(&[
        "monitor",
        "--iface",
        "vcan0",
        "--config",
        "config/arm3.toml",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("stdout is not a terminal") && err.contains("--once"),
        "{err}"
    );
    assert!(out.stdout.is_empty());
    let out = tbac(&[
        "monitor",
        "--once",
        "--iface",
        "nosuchcan0",
        "--config",
        "config/arm3.toml",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("cannot open nosuchcan0"), "{err}");
    let out = tbac(&[
        "monitor",
        "--once",
        "--iface",
        "vcan0",
        "--config",
        "nosuch.toml",
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("nosuch.toml"));
}
