//! Fault scripts against the daemon's loop on the in-process bus: the test
//! plays the servo and the sensor frame by frame and reads what the loop
//! sends. Whatever happens, no torque frame leaves the hard limits, and
//! zero torque follows every fault within the staleness bound.

// Helpers outside #[test] functions unwrap and panic too: that fails the test.
#![allow(clippy::unwrap_used, clippy::panic)]

use std::path::Path;
use std::sync::atomic::Ordering;
use std::time::Duration;
use tbac::bus::{Bus, Event, Loopback, loopback};
use tbac::config::daemon::TriggerSample;
use tbac::config::{DaemonConfig, RawDaemon};
use tbac::daemon::run::{BusLoop, Control, LoopEvent, RunStats};
use tbac::daemon::{JointLoop, Record};
use tbac::wire::{DaemonState, EncoderSample, ForceSample, Frame, FrameId, Status, TorqueCommand};

/// config/vcan.toml with the staleness limits of a real joint (3 cycles,
/// as config/tbacd.toml): this script is never slow.
fn config() -> DaemonConfig {
    config_with("")
}

/// [`config`] with `safety` (TOML keys) added to its `[safety]` table.
fn config_with(safety: &str) -> DaemonConfig {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(root.join("config/vcan.toml"))
        .unwrap()
        .replacen("encoder_stale_cycles = 500", "encoder_stale_cycles = 3", 1)
        .replacen("force_stale_cycles = 500", "force_stale_cycles = 3", 1)
        .replacen("[safety] ", &format!("[safety]\n{safety}\n"), 1)
        .replacen(
            "reset_with_force = \"refuse\"",
            if safety.contains("soft_start_s") {
                "reset_with_force = \"soft_start\""
            } else {
                "reset_with_force = \"refuse\""
            },
            1,
        );
    let cfg = RawDaemon::parse(&text).unwrap().validate(root).unwrap();
    assert_eq!(cfg.joints[0].safety.force_stale_cycles, 3);
    assert_eq!(cfg.joints[0].safety.encoder_stale_cycles, 3);
    cfg
}

/// The test's end of the bus, playing servo and sensor.
struct Script {
    bus: Loopback,
    cfg: DaemonConfig,
    counter: u64,
    /// Every torque command and status the loop sent.
    torques: Vec<TorqueCommand>,
    statuses: Vec<Status>,
}

impl Script {
    fn encoder(&self, q: f64, counter: u64) -> Frame {
        let s = EncoderSample {
            position_rad: q,
            velocity_rad_s: Some(0.0),
            status: 0,
            counter: Some(counter),
        };
        self.cfg.joints[0].layouts.encoder.encode(&s).unwrap()
    }

    fn force(&self, f: f64, counter: u64) -> Frame {
        let s = ForceSample {
            force_nm: f,
            status: 0,
            counter: Some(counter),
        };
        self.cfg.joints[0].layouts.force.encode(&s).unwrap().0
    }

    /// Sends `frames` and waits for the cycle's torque and status.
    fn cycle(&mut self, frames: &[Frame]) {
        for f in frames {
            self.bus.send(f).unwrap();
        }
        self.collect(1);
    }

    /// A healthy cycle: force then encoder, with the next counter.
    fn good(&mut self, f: f64) {
        self.counter += 1;
        let frames = [self.force(f, self.counter), self.encoder(0.0, self.counter)];
        self.cycle(&frames);
    }

    /// Reads until `n` more cycles' torque and status frames have come.
    fn collect(&mut self, n: usize) {
        let l = self.cfg.joints[0].layouts;
        let (torques, statuses) = (self.torques.len() + n, self.statuses.len() + n);
        while self.torques.len() < torques || self.statuses.len() < statuses {
            match self.bus.recv(Duration::from_secs(2)).unwrap() {
                Some(Event::Frame(f, _)) if f.id == l.torque.msg.id => {
                    self.torques.push(l.torque.decode(&f).unwrap())
                }
                Some(Event::Frame(f, _)) if f.id == l.status.msg.id => {
                    self.statuses.push(l.status.decode(&f).unwrap())
                }
                Some(_) => {}
                None => panic!("the loop went silent"),
            }
        }
    }

    fn last_state(&self) -> DaemonState {
        self.statuses.last().unwrap().state
    }
}

/// Runs `script` against the loop; returns the script, the records, the
/// loop's events and its counters.
fn against_the_loop(
    script: impl FnOnce(&mut Script, &Control) + Send,
) -> (Script, Vec<Record>, Vec<LoopEvent>, RunStats) {
    against_the_loop_with(config(), script)
}

/// [`against_the_loop`] with another configuration.
fn against_the_loop_with(
    cfg: DaemonConfig,
    script: impl FnOnce(&mut Script, &Control) + Send,
) -> (Script, Vec<Record>, Vec<LoopEvent>, RunStats) {
    let (daemon_end, test_end) = loopback();
    let records = crossbeam::queue::ArrayQueue::new(100_000);
    let control = Control::default();
    let mut s = Script {
        bus: test_end,
        cfg: cfg.clone(),
        counter: 0,
        torques: Vec::new(),
        statuses: Vec::new(),
    };
    let stats = std::thread::scope(|scope| {
        let handle = scope.spawn(|| {
            let mut l = BusLoop::new(
                daemon_end,
                vec![JointLoop::new(&cfg.joints[0], cfg.period_s)],
                &records,
            );
            // A watchdog tick after 50 ms without a trigger: long enough
            // that the script, however slow, never causes one by accident.
            l.run(
                &control,
                Duration::from_millis(50),
                TriggerSample::Encoder,
                None,
            )
            .unwrap()
        });
        // A failed assertion must still stop the loop, or the scope hangs.
        let outcome =
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| script(&mut s, &control)));
        control.stop.store(true, Ordering::Release);
        // Wake the loop so it sees the stop (a frame of no joint's, which
        // no counter check refuses).
        s.bus
            .send(&Frame::new(FrameId::standard(0x7FF), &[]).unwrap())
            .unwrap();
        let stats = handle.join().unwrap();
        if let Err(p) = outcome {
            std::panic::resume_unwind(p);
        }
        stats
    });
    // What is left on the bus, the final zero torque among it.
    while let Ok(Some(Event::Frame(f, _))) = s.bus.recv(Duration::from_millis(50)) {
        let l = s.cfg.joints[0].layouts;
        if f.id == l.torque.msg.id {
            s.torques.push(l.torque.decode(&f).unwrap());
        }
    }
    let safety = s.cfg.joints[0].safety;
    for t in &s.torques {
        assert!(
            t.torque_nm.is_finite()
                && t.torque_nm >= safety.torque_min
                && t.torque_nm <= safety.torque_max
        );
    }
    assert_eq!(
        s.torques.last().unwrap().torque_nm,
        0.0,
        "zero torque on the way out"
    );
    let recs = std::iter::from_fn(|| records.pop()).collect();
    let events = std::iter::from_fn(|| control.events.pop()).collect();
    (s, recs, events, stats)
}

fn running_with_torque(s: &mut Script) {
    // Started hands off, then a push on the sensor.
    for _ in 0..5 {
        s.good(0.0);
    }
    assert_eq!(s.last_state(), DaemonState::Running);
    for _ in 0..200 {
        s.good(1.0);
    }
    assert_eq!(s.last_state(), DaemonState::Running);
    assert!(
        s.torques.last().unwrap().torque_nm != 0.0,
        "a force moves the joint"
    );
}

#[test]
fn a_silent_encoder_faults_to_zero_torque_within_the_staleness_bound() {
    let (s, _, events, _) = against_the_loop(|s, _| {
        running_with_torque(s);
        let before = s.torques.len();
        let stale = s.cfg.joints[0].safety.encoder_stale_cycles as usize;
        // Force frames only: every cycle now runs on silence.
        for _ in 0..stale + 3 {
            s.counter += 1;
            let f = s.force(1.0, s.counter);
            s.bus.send(&f).unwrap();
            s.collect(1);
        }
        let after: Vec<f64> = s.torques[before..].iter().map(|t| t.torque_nm).collect();
        let first_zero = after
            .iter()
            .position(|&t| t == 0.0)
            .unwrap_or_else(|| panic!("{after:?}"));
        assert!(
            first_zero <= stale + 1,
            "zero torque {first_zero} cycles after the encoder stopped: {after:?}"
        );
        assert!(after[first_zero..].iter().all(|&t| t == 0.0));
        assert_eq!(s.last_state(), DaemonState::Fault);
        assert_eq!(s.statuses.last().unwrap().fault_code, 4);
    });
    assert!(
        events.iter().any(|e| matches!(e, LoopEvent::Fault { .. })),
        "{events:?}"
    );
    assert!(s.torques.iter().all(|t| t.torque_nm.abs() <= 8.0));
}

#[test]
fn bad_frames_are_never_acted_on_and_a_source_that_keeps_sending_them_faults() {
    let (s, recs, events, stats) = against_the_loop(|s, _| {
        running_with_torque(s);
        let l = s.cfg.joints[0].layouts;
        // One bad frame of each input, a while apart: refused, counted,
        // and the joint runs on.
        s.counter += 1;
        let c = s.counter;
        // A NaN force under a valid CRC (a sensor that sends NaN).
        let mut bytes = s.force(1.0, c).payload().to_vec();
        bytes[..8].copy_from_slice(&f64::NAN.to_le_bytes());
        l.force
            .a
            .msg
            .e2e
            .unwrap()
            .seal(l.force.a.msg.id, &mut bytes);
        let nan = Frame::new(l.force.a.msg.id, &bytes).unwrap();
        let good = [s.force(1.0, c), s.encoder(0.0, c)];
        s.bus.send(&nan).unwrap();
        s.cycle(&good);
        for _ in 0..10 {
            s.good(1.0);
        }
        s.counter += 1;
        let c = s.counter;
        let replay = s.encoder(0.5, c - 3);
        let good = [s.force(1.0, c), s.encoder(0.0, c)];
        s.bus.send(&replay).unwrap();
        s.cycle(&good);
        assert_eq!(
            s.last_state(),
            DaemonState::Running,
            "{:?}",
            s.statuses.last()
        );
        // A second refused encoder frame within the window (a short one):
        // that input is not followed any more, the joint faults in this
        // very cycle.
        s.counter += 1;
        let c = s.counter;
        let short = Frame::new(l.encoder.msg.id, &[0; 8]).unwrap();
        let good = [s.force(1.0, c), s.encoder(0.0, c)];
        s.bus.send(&short).unwrap();
        s.cycle(&good);
        assert_eq!(s.last_state(), DaemonState::Fault);
        assert_eq!(s.statuses.last().unwrap().fault_code, 15);
        assert_eq!(s.torques.last().unwrap().torque_nm, 0.0);
    });
    // The replayed encoder (0.5 rad) never reached the controller, and
    // every bad frame was counted.
    assert!(
        recs.iter().all(|r| r.q_s == 0.0),
        "a refused frame was used"
    );
    let r = stats.refused;
    assert_eq!((r.value, r.length, r.counter, r.crc), (1, 1, 1, 0), "{r:?}");
    let fault = events
        .iter()
        .find_map(|e| match e {
            LoopEvent::Fault { fault, .. } => Some(fault.to_string()),
            _ => None,
        })
        .unwrap();
    assert_eq!(
        fault,
        "input invalid: 0x110 (encoder): its frames keep being refused (the last: wrong length)"
    );
    assert!(s.torques.iter().all(|t| t.torque_nm.abs() <= 8.0));
}

#[test]
fn a_flood_of_unrelated_ids_does_not_stop_the_loop() {
    against_the_loop(|s, _| {
        running_with_torque(s);
        for _ in 0..50 {
            for id in 0x300..0x340 {
                s.bus
                    .send(&Frame::new(FrameId::standard(id), &[0xFF; 8]).unwrap())
                    .unwrap();
            }
            s.good(1.0);
        }
        assert_eq!(s.last_state(), DaemonState::Running);
    });
}

#[test]
fn reset_is_refused_while_inputs_are_bad_and_restarts_bumplessly_when_good() {
    let (_, _, events, _) = against_the_loop(|s, control| {
        running_with_torque(s);
        // Out of the joint's limits: fault.
        s.counter += 1;
        let frames = [s.force(1.0, s.counter), s.encoder(3.0, s.counter)];
        s.cycle(&frames);
        assert_eq!(s.last_state(), DaemonState::Fault);
        // Still out of limits: the reset is refused and the fault stays.
        control.reset.store(true, Ordering::Release);
        s.counter += 1;
        let frames = [s.force(1.0, s.counter), s.encoder(3.0, s.counter)];
        s.cycle(&frames);
        s.counter += 1;
        let frames = [s.force(1.0, s.counter), s.encoder(3.0, s.counter)];
        s.cycle(&frames);
        assert_eq!(s.last_state(), DaemonState::Fault);
        assert_eq!(s.torques.last().unwrap().torque_nm, 0.0);
        // Inputs good again, still latched until asked.
        for _ in 0..5 {
            s.good(0.0);
        }
        assert_eq!(s.last_state(), DaemonState::Fault);
        control.reset.store(true, Ordering::Release);
        s.good(0.0);
        s.good(0.0);
        assert_eq!(s.last_state(), DaemonState::Running);
        // Bumpless: at rest with no force, zero torque.
        assert_eq!(s.torques.last().unwrap().torque_nm, 0.0);
    });
    assert!(
        events
            .iter()
            .any(|e| matches!(e, LoopEvent::ResetRefused { .. })),
        "{events:?}"
    );
    assert!(
        events
            .iter()
            .any(|e| matches!(e, LoopEvent::ResetDone { .. })),
        "{events:?}"
    );
}

/// A fault (the joint out of its limits), healthy samples with `f_nm` on
/// the sensor, a reset request and two more such cycles.
fn fault_and_reset_with(s: &mut Script, control: &Control, f_nm: f64) {
    s.counter += 1;
    let frames = [s.force(f_nm, s.counter), s.encoder(3.0, s.counter)];
    s.cycle(&frames);
    assert_eq!(s.last_state(), DaemonState::Fault);
    for _ in 0..3 {
        s.good(f_nm);
    }
    control.reset.store(true, Ordering::Release);
    s.good(f_nm);
    s.good(f_nm);
}

#[test]
fn a_hand_on_the_sensor_holds_back_a_start_and_refuses_a_reset() {
    let (_, _, events, _) = against_the_loop(|s, control| {
        // Pushed from the first sample (1 Nm > F_x = 0.2 Nm): not started.
        for _ in 0..20 {
            s.good(1.0);
        }
        assert_eq!(s.last_state(), DaemonState::Starting);
        assert!(s.torques.iter().all(|t| t.torque_nm == 0.0 && !t.enable));
        // Let go: running.
        s.good(0.1);
        assert_eq!(s.last_state(), DaemonState::Running);
        // A fault, a reset while pushing: refused.
        fault_and_reset_with(s, control, 2.0);
        assert_eq!(s.last_state(), DaemonState::Fault);
        // Hands off: taken.
        s.good(0.0);
        control.reset.store(true, Ordering::Release);
        s.good(0.0);
        s.good(0.0);
        assert_eq!(s.last_state(), DaemonState::Running);
    });
    let refused: Vec<String> = events
        .iter()
        .filter_map(|e| match e {
            LoopEvent::ResetRefused { why, .. } => Some(why.to_string()),
            _ => None,
        })
        .collect();
    assert_eq!(
        refused,
        ["hands off the sensor to reset: |f| = 2 Nm > 0.2 Nm"],
        "{events:?}"
    );
}

#[test]
fn a_soft_start_ramps_the_force_in_from_zero() {
    // 2 Nm on the sensor at the reset; the force ramps in over 0.05 s.
    let cfg = config_with("soft_start_s = 0.05");
    let (s, _, _, _) = against_the_loop_with(cfg, |s, control| {
        running_with_torque(s);
        fault_and_reset_with(s, control, 2.0);
        assert_eq!(s.last_state(), DaemonState::Running);
        for _ in 0..100 {
            s.good(2.0);
        }
    });
    // From the reset on: the first torques are tiny and grow, no jump.
    let last_on = s.torques.iter().rposition(|t| t.enable).unwrap();
    let reset = s.torques[..last_on]
        .iter()
        .rposition(|t| !t.enable)
        .unwrap()
        + 1;
    let after: Vec<f64> = s.torques[reset..=last_on]
        .iter()
        .map(|t| t.torque_nm)
        .collect();
    // The ramped force stays inside cPABC's dead band (F_x = 0.2 Nm) for
    // its first 5 cycles (2 Nm × 5 ms / 50 ms): zero torque; then it grows
    // without a jump back.
    assert!(after[..5].iter().all(|x| x.abs() < 1e-9), "{after:?}");
    assert!(after.windows(2).all(|w| w[1] >= w[0]), "{after:?}");
    assert!(
        after.iter().any(|x| x.abs() > 0.5),
        "the push moves it: {after:?}"
    );
}
